"""Stage 4: align every video of the iteration to its cluster's annotated reference and propagate the
reference's pose (`world:<video>_from_obj = ref_from_src.inverse() @ world:<ref>_from_obj`, box refit).

With `multi.n_references` > 1 each video is also aligned to the nearest other annotated references (by
embedding), and from the second iteration on to its `multi.verified` nearest videos accepted in earlier
iterations (their verified poses); the winner is recorded as its alignment's reference. Once every
member of a cluster is aligned, the cluster's cycle checks (`consistency`) run and flag inconsistent
members for the verifier. Each aligned video also gets a second opinion (`AlignConfig.second_opinion`:
its pose with TOP reversed), which the verification page offers beside the shown pose."""

from __future__ import annotations

import os

import numpy as np

from every9d.cache import key_form
from every9d.errors import InputError
from every9d.loop import align_gate, candidate_order, verified_bank
from every9d.loop.policy import OWN_ALIGNMENT
from every9d.pipeline.artifacts import AlignResult, VideoArtifacts
from every9d.pipeline.config import PipelineConfig
from every9d.pipeline.driver import StageReport, drive
from every9d.pipeline.executors import Outcome
from every9d.pipeline.tasks import (
    AlignTask,
    ConsistencyResult,
    ConsistencyTask,
    OtherReference,
    align_artifact,
    align_video,
    check_consistency,
    consistency_artifact,
)
from every9d.pipeline.workspace import Workspace
from every9d.pipeline.workspace.stored import AlignmentRecord, PoseRecord, SecondOpinion


def run_align(ws: Workspace, executor=None, progress: bool = False, retry_failed: bool = False) -> StageReport:
    """Stage 4 for every video of the current iteration whose reference is annotated."""
    iteration = ws.current_iteration()
    if iteration is None or not ws.clusters(iteration):
        raise InputError("align: nothing is clustered yet (run `every9d cluster`)")
    report = StageReport("align", iteration)
    pc = PipelineConfig.from_dict(ws.config)
    ac, mc = pc.alignment, pc.multi
    ac_key = key_form(ac)  # once, not once per video
    statuses = ws.stage_statuses("align", iteration)  # no artifact JSON parsed: a rerun reads 100K of these
    decided = ws.decisions(iteration)
    ref_of = ws.references_by_video(iteration)
    annotations = ws.annotations(iteration)
    unreviewed = set(ws.unreviewed_annotations(iteration)) if ws.review_required() else set()
    recon_rows = ws.stage_rows("reconstruct")
    categories = ws.categories()  # for a symmetry-aware second opinion
    waiting, for_review = 0, 0
    tasks: list[AlignTask] = []
    cached: list[AlignTask] = []
    orphans: list[tuple[str, str, str]] = []
    embeddings: dict = {}  # video id -> embedding, each loaded once, on first use (the candidates need them)
    to_align = []  # members without a decision whose alignment is not done (or failed, unless retried)
    for vid in ws.assignments(iteration):
        if vid == ref_of[vid] or vid in decided:
            continue
        status = statuses.get(vid, ("pending", None))[0]
        if status == "done" or (status == "failed" and not retry_failed):
            report.already += status == "done"
        else:
            to_align.append(vid)
    verified = verified_references(ws, iteration, to_align, mc.verified, recon_rows, embeddings)
    if mc.closer_compete and verified:  # the own references too, in one pass (`candidate_similarities`)
        cached_embeddings(ws, [ref_of[v] for v in to_align], embeddings)
    for vid in to_align:
        ref = ref_of[vid]
        ann = annotations.get(ref)
        gate, why = align_gate(
            ref, ann is not None, decided[ref].decision if ref in decided else None, ref in unreviewed
        )
        if gate == "orphan":
            orphans.append((vid, ref, why))
        waiting += gate == "wait"
        for_review += gate == "review"  # the workspace requires a second person's review before alignment
        if gate != "align":
            continue
        assert ann is not None
        src_art = VideoArtifacts.from_dict(recon_rows[vid].artifacts, vid)
        ref_art = VideoArtifacts.from_dict(recon_rows[ref].artifacts, ref)
        src_dir, ref_dir = ws.video_dir(vid), ws.video_dir(ref)
        nearest = other_references(ws, vid, ref, annotations, recon_rows, mc, embeddings) if mc.n_references > 1 else ()
        by_id = {o.reference: o for o in (*verified.get(vid, ()), *nearest)}  # an annotation wins over a pose
        order = candidate_order(ref, [o.reference for o in nearest], [o.reference for o in verified.get(vid, ())])
        others = tuple(by_id[r] for r in order[1:])
        sims = candidate_similarities(vid, ref, others, embeddings) if others and mc.closer_compete else ()
        name = align_artifact(
            ac_key,
            src_art.surface,
            ref,
            ref_art.surface,
            ann.world_from_obj,
            ann.extent,
            others,
            mc,
            sims,
            ac.pose_confidence_weights,
        )
        task = AlignTask(
            vid,
            ref,
            str(src_dir / name),
            str(src_dir / src_art.surface),
            str(src_dir / src_art.recon),
            str(ref_dir / ref_art.surface),
            ann.world_from_obj,
            ac,
            others,
            mc,
            sims,
            categories.get(vid, ""),
        )
        # computed before (a rerun, a crash, a workspace sharing the artifacts): loaded by the driver
        (cached if os.path.isfile(task.artifact) else tasks).append(task)
    if orphans:
        with ws.transaction():
            for vid, ref, why in orphans:
                ws.write_decision(iteration, vid, "skip", why, "pipeline", mode="pipeline")
        report.notes.append(f"{len(orphans)} videos skipped: their reference was filtered or skipped")
    if waiting:
        report.notes.append(f"{waiting} videos wait for their reference's annotation (`every9d references`)")
    if for_review:
        report.notes.append(
            f"refused to align {for_review} videos: the workspace requires a review of their reference's "
            f"annotation ({len(unreviewed)} unreviewed; `every9d annotate {ws.path} --review`)"
        )

    def record(out: Outcome) -> None:
        vid = out.task.video_id
        if not out.ok:
            ws.set_status("align", iteration, vid, "failed", out.error)
            return
        r: AlignResult = out.value
        ws.write_alignment(
            AlignmentRecord(vid, iteration, r.reference, r.ok, r.reason or None, r.ref_from_src, r.scores, r.confidence)
        )
        if r.ok and r.world_from_obj is not None and r.extent is not None:
            ws.write_pose(PoseRecord(vid, iteration, "aligned", r.world_from_obj, r.extent, r.n_frames))
        if r.ok and r.second is not None:
            sec = r.second
            ws.write_second_opinion(
                SecondOpinion(vid, iteration, sec["kind"], sec["world_from_obj"], sec["extent"], sec["total"])
            )
        else:
            ws.delete_second_opinion(iteration, vid)
        ws.set_status("align", iteration, vid, "done", None, {"alignment": out.task.artifact.rsplit("/", 1)[-1]})

    drive(ws, "align", align_video, tasks, record, executor, progress, report, cached)
    if pc.consistency.n_partners > 0:
        run_cycle_checks(ws, iteration, pc, executor, progress, report)
    return report


def other_references(
    ws: Workspace, vid: str, own: str, annotations: dict, recon_rows: dict, mc, embeddings: dict
) -> tuple[OtherReference, ...]:
    """The annotated references nearest to `vid` by embedding, besides its own (`alignment.multi`)."""
    from every9d.alignment.multi import nearest_references

    cached_embeddings(ws, [vid, *sorted(annotations)], embeddings)
    refs = {r: embeddings[r] for r in annotations}
    chosen = nearest_references(embeddings[vid], refs, mc.n_references, own=own, closer_than_own=mc.closer_than_own)
    out = []
    for r in chosen[1:]:
        art = VideoArtifacts.from_dict(recon_rows[r].artifacts, r)
        out.append(OtherReference(r, str(ws.video_dir(r) / art.surface), annotations[r].world_from_obj))
    return tuple(out)


def cached_embeddings(ws: Workspace, video_ids: list[str], cache: dict) -> None:
    """Load into `cache` (video id -> embedding) those of `video_ids` it lacks, in one pass."""
    from every9d.pipeline.stages.cluster import load_embeddings

    want = [v for v in dict.fromkeys(video_ids) if v not in cache]
    if want:
        cache.update(zip(want, load_embeddings(ws, want)))


def candidate_similarities(
    vid: str, own: str, others: tuple[OtherReference, ...], embeddings: dict
) -> tuple[float, ...]:
    """The video's embedding similarity to its own reference and to each other candidate, in the
    task's order (`MultiConfig.closer_compete`); `embeddings` holds every one of them."""
    from every9d.alignment.multi import cosine_similarities

    return cosine_similarities(embeddings[vid], [embeddings[r] for r in (own, *(o.reference for o in others))])


def verified_references(
    ws: Workspace, iteration: int, todo: list[str], n: int, recon_rows: dict, embeddings: dict | None = None
) -> dict[str, tuple[OtherReference, ...]]:
    """video of `todo` -> its `n` nearest (by embedding) videos accepted in earlier iterations, annotated
    references included, as candidate references carrying their verified poses (`alignment.multi`);
    nothing in the first iteration or with n = 0. `embeddings` (video id -> embedding) is a cache that
    the stage's other steps share: what is loaded here is not loaded again."""
    from every9d.alignment.multi import nearest_rows

    if iteration < 2 or n < 1 or not todo:
        return {}
    accepted = {a.video_id: a for a in ws.accepted_videos()}
    usable = verified_bank(((v, a.decision.iteration, a.pose is not None) for v, a in accepted.items()), iteration)
    bank = [(v, accepted[v].pose.world_from_obj) for v in usable]  # type: ignore[union-attr]
    if not bank:
        return {}
    cache = embeddings if embeddings is not None else {}
    cached_embeddings(ws, [*todo, *(b for b, _ in bank)], cache)
    near = nearest_rows(np.stack([cache[v] for v in todo]), np.stack([cache[b] for b, _ in bank]), n)
    out = {}
    for vid, row in zip(todo, near):
        refs = []
        for j in row:
            bid, world_from_obj = bank[int(j)]
            art = VideoArtifacts.from_dict(recon_rows[bid].artifacts, bid)
            refs.append(OtherReference(bid, str(ws.video_dir(bid) / art.surface), world_from_obj))
        out[vid] = tuple(refs)
    return out


def run_cycle_checks(
    ws: Workspace, iteration: int, pc: PipelineConfig, executor, progress: bool, report: StageReport
) -> None:
    """The cycle checks of every cluster whose members are all aligned and not yet checked; each
    member's result is recorded with its alignment (the verification queue reads the flag)."""
    statuses = ws.stage_statuses("align", iteration)
    checked = ws.cycle_checked(iteration)
    alignments = ws.alignments(iteration)  # one query, not one per member
    decided = ws.decisions(iteration)
    recon_rows = ws.stage_rows("reconstruct")
    members: dict[str, list[str]] = {}
    for vid, ref in ws.references_by_video(iteration).items():
        if vid != ref and vid not in decided:
            members.setdefault(ref, []).append(vid)
    ac_key = key_form(pc.alignment)
    annotations = ws.annotations(iteration)
    tasks: list[ConsistencyTask] = []
    cached: list[ConsistencyTask] = []
    for ref, vids in sorted(members.items()):
        if any(statuses.get(v, ("pending", None))[0] == "pending" for v in vids):
            continue  # not every member is aligned yet: checked by a later run
        aligned = [
            a
            for a in (alignments.get(v) for v in sorted(vids))
            if a is not None and a.ok and a.reference == ref and a.ref_from_src is not None
        ]
        if len(aligned) < 2 or all(a.video_id in checked for a in aligned):
            continue
        arts = [VideoArtifacts.from_dict(recon_rows[a.video_id].artifacts, a.video_id) for a in aligned]
        # keyed by what the checks read of each alignment: a realignment rechecks its cluster
        alignment_files = [
            (a.video_id, art.surface, a.ref_from_src.to_dict(), a.confidence)
            for a, art in zip(aligned, arts)
            if a.ref_from_src is not None
        ]
        ref_art = VideoArtifacts.from_dict(recon_rows[ref].artifacts, ref)
        annotation = annotations[ref].world_from_obj if ref in annotations else None
        name = consistency_artifact(
            pc.consistency, ac_key, alignment_files + [("annotation", annotation.to_dict() if annotation else None)]
        )
        task = ConsistencyTask(
            ref,
            str(ws.video_dir(ref) / name),
            tuple(a.video_id for a in aligned),
            tuple(str(ws.video_dir(a.video_id) / art.surface) for a, art in zip(aligned, arts)),
            tuple(a.ref_from_src for a in aligned if a.ref_from_src is not None),
            tuple(float(a.confidence or 0.0) for a in aligned),
            str(ws.video_dir(ref) / ref_art.surface),
            pc.consistency,
            pc.alignment,
            annotation,
        )
        (cached if os.path.isfile(task.artifact) else tasks).append(task)
    if not tasks and not cached:
        return
    flagged = [0, 0, 0]

    def record(out: Outcome) -> None:
        if not out.ok:
            report.notes.append(f"cycle checks of the cluster of {out.task.video_id} failed: {out.error}")
            return
        r: ConsistencyResult = out.value
        for c in r.corrections:  # the placement the cycles agree on replaces the member's own
            old = alignments[c.video_id]
            pose = ws.pose(iteration, c.video_id)
            vote = {"via": c.via, "own_ref_from_src": old.ref_from_src.to_dict() if old.ref_from_src else None}
            ws.write_alignment(
                AlignmentRecord(
                    c.video_id,
                    iteration,
                    old.reference,
                    True,
                    None,
                    c.ref_from_src,
                    {**old.scores, "cycle_vote": vote},
                    old.confidence,
                )
            )
            n_frames = pose.n_frames if pose is not None else 0
            ws.write_pose(PoseRecord(c.video_id, iteration, "aligned", c.world_from_obj, c.extent, n_frames))
            # the member's own placement, which the cycles overruled, is the second opinion now (a TOP
            # reversal of it would reverse the wrong placement)
            if pose is not None:
                ws.write_second_opinion(
                    SecondOpinion(c.video_id, iteration, OWN_ALIGNMENT, pose.world_from_obj, pose.extent, None)
                )
            else:
                ws.delete_second_opinion(iteration, c.video_id)
        ws.write_cycle_checks(iteration, r.members)
        flagged[0] += sum(1 for m in r.members if m[3])
        flagged[1] += len(r.members)
        flagged[2] += len(r.corrections)

    sub = StageReport("cycle checks", iteration)
    drive(ws, "cycle checks", check_consistency, tasks, record, executor, progress, sub, cached)
    report.add_pairs(sub)
    report.notes.append(
        f"cycle checks of {sub.done} clusters: {flagged[0]} of {flagged[1]} members flagged as likely "
        f"skips (their alignment disagrees with their cluster's); {flagged[2]} placed as their cycles "
        "agree instead of by their own alignment"
    )
