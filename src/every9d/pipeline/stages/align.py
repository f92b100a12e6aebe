"""Stage 4: align every video of the iteration to its cluster's annotated reference and propagate the
reference's pose (`world:<video>_from_obj = ref_from_src.inverse() @ world:<ref>_from_obj`, box refit)."""

from __future__ import annotations

import os

from every9d.cache import key_form
from every9d.errors import InputError
from every9d.pipeline.artifacts import AlignResult, VideoArtifacts
from every9d.pipeline.config import PipelineConfig
from every9d.pipeline.driver import StageReport, drive
from every9d.pipeline.executors import Outcome
from every9d.pipeline.records import AlignmentRecord, PoseRecord
from every9d.pipeline.tasks import AlignTask, align_artifact, align_video
from every9d.pipeline.workspace import Workspace


def run_align(ws: Workspace, executor=None, progress: bool = False, retry_failed: bool = False) -> StageReport:
    """Stage 4 for every video of the current iteration whose reference is annotated."""
    iteration = ws.current_iteration()
    if iteration is None or not ws.clusters(iteration):
        raise InputError("align: nothing is clustered yet (run `every9d cluster`)")
    report = StageReport("align", iteration)
    ac = PipelineConfig.from_dict(ws.config).alignment
    ac_key = key_form(ac)  # once, not once per video
    statuses = ws.stage_statuses("align", iteration)  # no artifact JSON parsed: a rerun reads 100K of these
    decided = ws.decisions(iteration)
    ref_of = ws.references_by_video(iteration)
    annotations = ws.annotations(iteration)
    unreviewed = set(ws.unreviewed_annotations(iteration)) if ws.review_required() else set()
    recon_rows = ws.stage_rows("reconstruct")
    waiting, tasks, orphans, cached, for_review = 0, [], [], [], 0
    for vid in ws.assignments(iteration):
        ref = ref_of[vid]
        if vid == ref or vid in decided:
            continue
        status = statuses.get(vid, ("pending", None))[0]
        if status == "done" or (status == "failed" and not retry_failed):
            report.already += status == "done"
            continue
        ann = annotations.get(ref)
        if ann is None:
            if ref in decided and decided[ref].decision in ("filter", "skip"):
                orphans.append((vid, ref, decided[ref].decision))
            else:
                waiting += 1
            continue
        if ref in unreviewed:  # the workspace requires a second person's review before alignment
            for_review += 1
            continue
        src_art = VideoArtifacts.from_dict(recon_rows[vid].artifacts, vid)
        ref_art = VideoArtifacts.from_dict(recon_rows[ref].artifacts, ref)
        src_dir, ref_dir = ws.video_dir(vid), ws.video_dir(ref)
        name = align_artifact(ac_key, src_art.surface, ref, ref_art.surface, ann.world_from_obj, ann.extent)
        task = AlignTask(vid, ref, str(src_dir / name), str(src_dir / src_art.surface), str(src_dir / src_art.recon),
                         str(ref_dir / ref_art.surface), ann.world_from_obj, ac)
        # computed before (a rerun, a crash, a workspace sharing the artifacts): loaded by the driver
        (cached if os.path.isfile(task.artifact) else tasks).append(task)
    if orphans:
        with ws.transaction():
            for vid, ref, what in orphans:
                ws.write_decision(iteration, vid, "skip", f"reference {ref} was {what}ed", "pipeline")
        report.notes.append(f"{len(orphans)} videos skipped: their reference was filtered or skipped")
    if waiting:
        report.notes.append(f"{waiting} videos wait for their reference's annotation (`every9d references`)")
    if for_review:
        report.notes.append(f"refused to align {for_review} videos: the workspace requires a review of their reference's "
                            f"annotation ({len(unreviewed)} unreviewed; `every9d annotate {ws.path} --review`)")

    def record(out: Outcome) -> None:
        vid = out.task.video_id
        if not out.ok:
            ws.set_status("align", iteration, vid, "failed", out.error)
            return
        r: AlignResult = out.value
        ws.write_alignment(AlignmentRecord(vid, iteration, r.reference, r.ok, r.reason or None, r.ref_from_src, r.scores,
                                           r.confidence))
        if r.ok and r.world_from_obj is not None and r.extent is not None:
            ws.write_pose(PoseRecord(vid, iteration, "aligned", r.world_from_obj, r.extent, r.n_frames))
        ws.set_status("align", iteration, vid, "done", None, {"alignment": out.task.artifact.rsplit("/", 1)[-1]})

    drive(ws, "align", align_video, tasks, record, executor, progress, report, cached)
    return report
