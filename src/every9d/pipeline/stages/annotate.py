"""Stage 3: a person (or the simulation) annotates each reference's 9D pose; the reference is accepted
with it. World frame of an annotation: the reference's reconstruction (world:<reference>)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from every9d.errors import InputError
from every9d.geometry import OBJ, Similarity, world_frame
from every9d.pipeline.imports import IMPORT_BATCH, AnnotationLine, read_annotations
from every9d.pipeline.poses import recon_cameras
from every9d.pipeline.workspace import Workspace
from every9d.pipeline.workspace.stored import (
    REVIEW_VERDICTS,
    Annotation,
    EffortMode,
    PoseRecord,
    Review,
    ReviewVerdict,
)

ANNOTATED_REASON = "reference (annotated)"  # the reason of the acceptance that comes with an annotation


@dataclass(frozen=True)
class PendingReference:
    video_id: str
    cluster: int
    category: str


def pending_references(ws: Workspace, iteration: int | None = None) -> list[PendingReference]:
    """References of the iteration that have neither an annotation of that iteration nor a decision
    (what `every9d references --json` prints). An annotation from an earlier iteration (a reference
    whose verifier skipped it) does not count for a re-chosen reference."""
    iteration = iteration or ws.current_iteration()
    if iteration is None:
        return []
    return [PendingReference(c.reference_video, c.cluster, c.category) for c in ws.pending_reference_rows(iteration)]


def check_annotation(
    video_id: str, world_from_obj: Similarity, extent, what: str = "annotation"
) -> tuple[Similarity, np.ndarray]:
    """The annotation as stored (world:<video>_from_obj, rigid; extent 3 positive numbers) or an error
    naming `what` ("annotation", "review") of the video."""
    where = f"{what} of '{video_id}'"
    if world_from_obj.src not in ("", OBJ) or world_from_obj.dst not in ("", world_frame(video_id)):
        raise InputError(f"{where}: expected world:{video_id}_from_obj, got {world_from_obj.name}")
    if abs(world_from_obj.scale - 1) > 1e-6:
        raise InputError(f"{where}: world_from_obj must be rigid (scale 1), got scale {world_from_obj.scale:.4g}")
    extent = np.asarray(extent, dtype=np.float64).reshape(-1)
    if extent.shape != (3,) or not np.all(np.isfinite(extent)) or np.any(extent <= 0):
        raise InputError(f"{where}: extent must be 3 positive numbers, got {extent.tolist()}")
    return world_from_obj.renamed(dst=world_frame(video_id), src=OBJ).rigid(), extent


def review_refusal(
    original: Annotation,
    verdict: ReviewVerdict,
    world_from_obj: Similarity,
    extent: np.ndarray,
    reviewed: bool,
    decided_members: int,
) -> str | None:
    """Why a review of `original` cannot be recorded, or None. A confirmation repeats the annotation (a
    changed one is a correction); an annotation is reviewed once per iteration; a correction must come
    before any video aligned to the annotation was verified (the pose a person accepted came from the
    old one). Alignments not verified yet are redone: `review_reference` marks them stale."""
    if verdict not in REVIEW_VERDICTS:
        return f"verdict must be one of {', '.join(REVIEW_VERDICTS)}, got {verdict!r}"
    if verdict == "confirm":
        O = original.world_from_obj
        same = (
            np.allclose(O.R, world_from_obj.R, atol=1e-9)
            and np.allclose(O.t, world_from_obj.t, atol=1e-9)
            and np.allclose(original.extent, extent, atol=1e-9)
        )
        if not same:
            return "a confirmation must repeat the annotation; a changed one is a correction"
    if reviewed:
        return f"its annotation of iteration {original.iteration} is already reviewed"
    if verdict == "correct" and decided_members:
        return (
            f"{decided_members} videos aligned to its annotation were already verified, with poses made from it; "
            "a correction must come before their verification (undo those decisions first)"
        )
    return None


def review_reference(
    ws: Workspace,
    video_id: str,
    verdict: ReviewVerdict,
    world_from_obj: Similarity,
    extent,
    who: str,
    seconds: float | None = None,
) -> Review:
    """Record a second person's review of a reference's current annotation in one transaction, keeping
    the original. A "correct" verdict also replaces the annotation and the reference pose with the
    reviewer's record, and marks the alignments made from the old one stale (`every9d align` redoes
    them). Refused (an InputError naming the video) where `review_refusal` says why."""
    where = f"review of '{video_id}'"
    T, extent = check_annotation(video_id, world_from_obj, extent, what="review")
    with ws.transaction():
        original = ws.annotation(video_id)
        if original is None:
            raise InputError(f"{where}: it has no annotation to review")
        it = original.iteration
        why = review_refusal(
            original, verdict, T, extent, ws.review(video_id, it) is not None, ws.decided_aligned_to(it, video_id)
        )
        if why is not None:
            raise InputError(f"{where}: {why}")
        if verdict == "correct":
            ws.write_annotation(it, video_id, T, extent, who, f"review correction of {original.who}", seconds)
            ws.replace_reference_pose(it, video_id, T, extent)
            ws.mark_alignments_stale(it, video_id)  # made from the old annotation: `every9d align` redoes them
        ws.write_review(original, verdict, T, extent, who, seconds)
        ws.record_effort("review", "review", who, it, video_id, verdict, seconds)
    rev = ws.review(video_id, it)
    assert rev is not None
    return rev


def annotate_reference(
    ws: Workspace,
    video_id: str,
    world_from_obj: Similarity,
    extent,
    who: str,
    source: str,
    seconds: float | None = None,
    n_frames: int | None = None,
    *,
    mode: EffortMode,
) -> None:
    """Record a reference's annotation (and its line in the effort ledger) and accept the reference with
    it (its pose in every frame is the annotation), in one transaction. `n_frames` saves reading the
    reconstruction when the caller knows it; `mode` says how the person annotated it."""
    iteration = ws.current_iteration()
    if iteration is None or ws.reference_of(iteration, video_id) != video_id:
        raise InputError(f"video '{video_id}' is not a reference of the current iteration ({iteration})")
    decided = ws.decision(iteration, video_id)
    if decided is not None and decided.decision in ("filter", "skip"):
        raise InputError(f"reference '{video_id}' was already {decided.decision}ed in iteration {iteration}")
    T, extent = check_annotation(video_id, world_from_obj, extent)
    if n_frames is None:
        n_frames = len(recon_cameras(ws, video_id)[0])
    with ws.transaction():
        ws.write_annotation(iteration, video_id, T, extent, who, source, seconds)
        ws.write_pose(PoseRecord(video_id, iteration, "reference", T, extent, n_frames))
        # the acceptance is part of the annotation: its time is the annotation's, not a second action
        ws.write_decision(iteration, video_id, "accept", ANNOTATED_REASON, who, mode=mode)
        ws.record_effort("annotation", mode, who, iteration, video_id, source, seconds)


def unannotate_reference(ws: Workspace, video_id: str, who: str, mode: EffortMode) -> Annotation:
    """Take back a reference's annotation (a save made by mistake) in one transaction: the annotation,
    its reference pose and the acceptance that came with it are deleted, so that the reference awaits
    annotation again, and the effort ledger gets an 'undo' line (the annotation's time stays spent).
    Refused (an InputError naming the video and why) once something was built on it: a review, videos
    aligned to it, a later iteration. Returns the annotation taken back."""
    where = f"cannot take back the annotation of '{video_id}'"
    with ws.transaction():
        ann = ws.annotation(video_id)
        if ann is None:
            raise InputError(f"{where}: it has no annotation")
        it, current = ann.iteration, ws.current_iteration()
        if it != current:
            raise InputError(f"{where}: it is of iteration {it}, and iteration {current} has begun")
        review = ws.review(video_id, it)
        if review is not None:
            raise InputError(f"{where}: {review.who} already reviewed it ({review.verdict})")
        aligned = ws.aligned_to_count(it, video_id)
        if aligned:
            raise InputError(f"{where}: {aligned} videos were already aligned to it (their poses come from it)")
        d = ws.decision(it, video_id)
        if d is not None and (d.decision, d.reason) != ("accept", ANNOTATED_REASON):
            raise InputError(
                f"{where}: its decision is no longer the annotation's acceptance ({d.decision}: {d.reason})"
            )
        ws.delete_annotation(it, video_id)
        ws.delete_pose(it, video_id, "reference")
        ws.delete_decision(it, video_id)
        ws.record_effort("undo", mode, who, it, video_id, "annotation", None)
    return ann


def undoable_annotation(ws: Workspace, iteration: int, who: str) -> str | None:
    """The reference of the person's latest annotation in the annotation tool that still stands (theirs,
    of this iteration, not reviewed, still accepted with it), read from the effort ledger: what their undo
    takes back after a reload or a restart of the tool. None when there is none."""
    for e in ws.last_actions_of(who, iteration, "annotation", ("single",)):
        ann = None if e.video_id is None else ws.annotation(e.video_id)
        if ann is None or ann.who != who or ann.iteration != iteration or ws.review(e.video_id or "", iteration):
            continue
        d = ws.decision(iteration, ann.video_id)
        if d is not None and (d.decision, d.reason) == ("accept", ANNOTATED_REASON):
            return ann.video_id
    return None


def import_annotations(ws: Workspace, path: str | Path, who: str = "annotator") -> tuple[int, list[str]]:
    """Apply an annotations JSONL file (every line is validated before anything is written), in
    transactions of at most IMPORT_BATCH lines. Returns (number applied, notes about lines that were skipped)."""
    path = Path(path)
    lines = read_annotations(path)
    pending = {r.video_id for r in pending_references(ws)}
    applied, notes = 0, []
    for start in range(0, len(lines), IMPORT_BATCH):
        with ws.transaction():  # each annotate_reference joins it
            for line in lines[start : start + IMPORT_BATCH]:
                if line.video_id not in pending:
                    annotated = ws.annotation(line.video_id) is not None
                    why = "already annotated" if annotated else "not a reference awaiting annotation"
                    notes.append(f"{line.where}: skipped '{line.video_id}' ({why})")
                    continue
                T, extent = line.world_from_obj, line.extent
                if T is None:  # given in a frame's camera: into the reconstruction world, whatever its gauge
                    try:
                        T, extent = annotation_from_camera(ws, line)
                    except InputError as exc:
                        notes.append(f"{line.where}: skipped '{line.video_id}' ({exc})")
                        continue
                annotate_reference(ws, line.video_id, T, extent, who, f"file:{path.name}", mode="file")
                pending.discard(line.video_id)
                applied += 1
    return applied, notes


BOX_QUANTILE = 0.02  # the robust box of a fitted annotation, as the annotation tool and the alignment fit it


def annotation_from_camera(ws: Workspace, line: AnnotationLine) -> tuple[Similarity, np.ndarray]:
    """(world:<video>_from_obj, extent) of an annotation given in one frame's camera (`cam_from_obj`):
    composed with that frame's reconstruction camera; without a centre and extent, the box aligned with
    the orientation is fitted to the video's masked cloud. InputError when the frame has no camera."""
    from every9d.geometry import fit_box
    from every9d.pipeline.artifacts import VideoArtifacts
    from every9d.reconstruction.types import ObjectReconstruction

    assert line.cam_from_obj is not None and line.frame is not None
    vid = line.video_id
    frames, cameras = recon_cameras(ws, vid)
    where = {int(f): k for k, f in enumerate(frames)}
    if line.frame not in where:
        shown = ", ".join(str(int(f)) for f in frames[:6])
        raise InputError(f"frame {line.frame} has no camera in its reconstruction ({len(frames)} frames: {shown}, ...)")
    cam = cameras[where[line.frame]]
    world_from_cam = cam.cam_from_world.inverse()
    T = world_from_cam @ line.cam_from_obj
    if line.extent is not None:
        return T, line.extent
    art = VideoArtifacts.from_dict(ws.artifacts("reconstruct", vid), vid)
    points = ObjectReconstruction.load(ws.video_dir(vid) / art.recon).object_points
    box = fit_box(points, Similarity(R=T.R.T), quantile=BOX_QUANTILE)
    return Similarity(T.R, box.center, 1.0, dst=world_frame(vid), src=OBJ), box.extent
