"""Simulated annotator and verifier, for synthetic worlds (and any data with ground truth).

They stand in for the two manual steps of the loop and are named as simulation everywhere
(`who = "simulation"` in the workspace):

- the **annotator** gives a reference exactly its ground-truth pose (`seq.gt`: world_from_obj and
  extent), carried into the reference's reconstruction world; a deliberately bad video
  (`seq.meta["bad"]`) offered as a reference is filtered instead (a person would not annotate a
  broken reconstruction);
- the **verifier** filters the deliberately bad videos, accepts an alignment whose propagated
  per-frame rotations are within 30 degrees (median over frames, symmetry-aware for the category)
  of the ground truth, and skips the rest (to be re-clustered next iteration).

Per-frame rotations (cam_from_obj) do not depend on the world frame, so the verifier compares
them directly; the annotation, which lives in the world frame, is mapped from the dataset's world
into the reconstruction's with the similarity that the two camera sets agree on.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from every9d.data.sequence import GroundTruth
from every9d.errors import InputError
from every9d.geometry import OBJ, Pose9D, Similarity, dataset_frame, project_to_rotation, world_frame
from every9d.loop import simulated_verdict
from every9d.loop.policy import DecisionKind
from every9d.pipeline.artifacts import FramePoses
from every9d.pipeline.driver import progress_bar
from every9d.pipeline.poses import frame_poses, recon_cameras
from every9d.pipeline.stages import (
    annotate_reference,
    decide,
    pending_references,
    pending_verification,
    record_decision,
    take_second_opinion,
)
from every9d.pipeline.workspace import Workspace
from every9d.pipeline.workspace.stored import PoseRecord

WHO = "simulation"


Truth = Mapping[str, GroundTruth]  # video id -> its ground truth in the dataset's world, kept outside the data


def load_truth_file(path: str | Path) -> dict[str, GroundTruth]:
    """Ground truth kept outside a dataset, in one of three layouts:
    - JSON lines {"video_id", "R" (3x3 world_from_obj), "t" (3,), "extent" (3,)} in the data's world
      (`benchmarks/heldout.py`);
    - one JSON object {video_id: {"world_from_obj" (4x4, rotation block = R * scale), "scale", "extent",
      ...}} in the data's world (the real-mesh sets' `gt/sequences.json`; extent already scaled, further
      fields ignored);
    - the evaluator's per-frame records, JSON lines {"image_id": "<video_id>/<frame>", "category", "R"
      (cam_from_obj), "t", "extent"} (`every9d eval --gt`): truth for data without cameras, such as phone
      clips, whatever gauge their reconstruction has (`GroundTruth.cameras_by_frame`).
    Malformed content is an InputError naming the file (and the line or video)."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise InputError(f"{p}: cannot read the ground truth ({exc.strerror or exc})") from exc
    try:
        whole = json.loads(text)
    except json.JSONDecodeError:
        whole = None
    if isinstance(whole, dict) and "video_id" not in whole and "image_id" not in whole:
        return _truth_by_video(whole, p)
    first = next((line for line in text.splitlines() if line.strip()), "")
    try:
        per_frame = "image_id" in json.loads(first)
    except (json.JSONDecodeError, TypeError):
        per_frame = False
    if per_frame:
        return _truth_by_frame(p)
    out: dict[str, GroundTruth] = {}
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            d = json.loads(line)
            vid = str(d["video_id"])
            R, t, extent = (np.asarray(d[k], dtype=np.float64) for k in ("R", "t", "extent"))
            if R.shape != (3, 3) or t.shape != (3,) or extent.shape != (3,):
                raise ValueError("R must be 3x3, t and extent 3 numbers")
            out[vid] = _truth(R, t, extent)
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
            raise InputError(f"{p}:{n}: expected {{video_id, R, t, extent}} ({exc})") from exc
    return out


def _truth(R: np.ndarray, t: np.ndarray, extent: np.ndarray) -> GroundTruth:
    # in the frame the loaders give ground truth and cameras in ("world"), as if the data carried it
    return GroundTruth(Similarity(R, t, 1.0, dst="world", src=OBJ), extent)


def _truth_by_video(whole: dict, p: Path) -> dict[str, GroundTruth]:
    out: dict[str, GroundTruth] = {}
    for vid, d in whole.items():
        try:
            M = np.asarray(d["world_from_obj"], dtype=np.float64)
            scale, extent = float(d["scale"]), np.asarray(d["extent"], dtype=np.float64)
            if M.shape != (4, 4) or extent.shape != (3,) or not scale > 0:
                raise ValueError("world_from_obj must be 4x4, extent 3 numbers, scale > 0")
            R = M[:3, :3] / scale
            if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
                raise ValueError("the rotation block divided by scale is not a rotation")
            out[str(vid)] = _truth(R, M[:3, 3], extent)
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"{p}: video {vid!r}: expected {{world_from_obj (4x4), scale, extent}} ({exc})") from exc
    return out


def _truth_by_frame(p: Path) -> dict[str, GroundTruth]:
    """Evaluator records grouped by video: the object's frame is the truth's world, so each frame's
    cam_from_obj is that frame's true camera and world_from_obj is the identity."""
    from every9d.evaluation.evaluator import load_records

    cams: dict[str, dict[int, Similarity]] = {}
    extents: dict[str, np.ndarray] = {}
    for r in load_records(p):
        vid, _, frame = r.image_id.rpartition("/")
        if not vid or not frame.lstrip("-").isdigit():
            raise InputError(f"{r.where}: image_id must be <video_id>/<frame number>, got {r.image_id!r}")
        if r.t is None or r.extent is None:
            raise InputError(f"{r.where}: the simulation needs t and extent, not a rotation alone")
        if vid in extents and not np.allclose(extents[vid], r.extent, rtol=1e-6):
            raise InputError(
                f"{r.where}: video {vid!r}: extent differs from its earlier frames' (one object per video)"
            )
        extents.setdefault(vid, r.extent)
        cams.setdefault(vid, {})[int(frame)] = Similarity(r.R, r.t, 1.0, dst="cam", src="world")
    identity = Similarity(np.eye(3), np.zeros(3), 1.0, dst="world", src=OBJ)
    return {v: GroundTruth(identity, extents[v], cameras_by_frame=cams[v]) for v in cams}


def load_ground_truth_sequence(ws: Workspace, video_id: str, truth: Truth | None = None):
    """The video's Sequence, checked to carry what the simulation needs (gt and cameras); `truth`
    gives the ground truth of data that carries none (`load_truth_file`)."""
    from every9d.data.loaders import load_sequence
    from every9d.pipeline.config import PipelineConfig

    seq = load_sequence(ws.data_root, ws.format, video_id, PipelineConfig.from_dict(ws.config).data)
    if seq.gt is None and truth is not None and video_id in truth:
        seq.gt = truth[video_id]
    if seq.gt is None or (seq.cameras is None and seq.gt.cameras_by_frame is None):
        raise InputError(
            f"simulation needs ground truth: sequence {video_id} has no {'gt' if seq.gt is None else 'cameras'}"
        )
    return seq


def truth_cameras(seq, frame_numbers) -> list[Similarity]:
    """The true cam_from_world of the given frames, in the ground truth's world: the data's cameras, or for
    data without cameras the ones its truth came with (error naming the first frame missing)."""
    if seq.cameras is not None:
        return [seq.cameras[int(p)].cam_from_world for p in frame_positions(seq, frame_numbers)]
    by_frame = seq.gt.cameras_by_frame
    missing = [int(f) for f in frame_numbers if int(f) not in by_frame]
    if missing:
        raise InputError(f"sequence {seq.video_id}: the ground truth has no frame {missing[0]}")
    return [by_frame[int(f)] for f in frame_numbers]


def frame_positions(seq, frame_numbers) -> np.ndarray:
    """Positions in `seq` of the given frame numbers (error naming the first one missing)."""
    pos_of = {int(f): i for i, f in enumerate(seq.frame_numbers)}
    missing = [int(f) for f in frame_numbers if int(f) not in pos_of]
    if missing:
        raise InputError(f"sequence {seq.video_id}: frame {missing[0]} of the reconstruction is not in the video")
    return np.array([pos_of[int(f)] for f in frame_numbers], dtype=np.int64)


def recon_from_data(seq, frame_numbers, recon_cameras) -> Similarity:
    """Similarity X_recon = s A X_data + t agreed on by the dataset's and the reconstruction's cameras.

    A camera seen in both worlds satisfies R_recon A = R_data, so A = proj(sum_i R_recon_i^T R_data_i);
    s and t then fit the camera centres by least squares (s = 1 if the centres do not spread).
    Identity when the reconstruction kept the dataset's cameras.
    """
    data = truth_cameras(seq, frame_numbers)
    Rd = np.stack([c.R for c in data])
    Rr = np.stack([c.R for c in recon_cameras])
    A = project_to_rotation(np.einsum("nji,njk->ik", Rr, Rd))
    cd = np.stack([-c.R.T @ c.t for c in data])  # the centres, as Camera.center computes them
    cr = np.stack([c.center for c in recon_cameras])
    xd, xr = cd - cd.mean(0), cr - cr.mean(0)
    denom = float(np.sum(xd * xd))
    s = float(np.sum((xd @ A.T) * xr) / denom) if denom > 1e-12 else 1.0
    if not s > 0:
        raise InputError(f"sequence {seq.video_id}: the reconstruction's cameras do not match the dataset's")
    return Similarity(
        A, cr.mean(0) - s * A @ cd.mean(0), s, dst=world_frame(seq.video_id), src=dataset_frame(seq.video_id)
    )


def simulated_annotation(seq, frame_numbers, recon_cameras) -> tuple[Similarity, np.ndarray]:
    """The exact annotation of a reference in its reconstruction world: (world:<video>_from_obj rigid, extent (3,))."""
    T = recon_from_data(seq, frame_numbers, recon_cameras)
    # the loader gives the ground truth in the dataset's world: name it so (a statement, not a transform)
    W = T @ seq.gt.world_from_obj.renamed(dst=dataset_frame(seq.video_id), src=OBJ)
    return W.rigid(), np.asarray(seq.gt.extent, dtype=np.float64) * W.scale


def symmetry_group(category: str):
    """The category's symmetry group; identity (the strictest) for a category without a rule."""
    from every9d.orientation.symmetry import SymmetryGroup, group_for

    try:
        return group_for(category)
    except InputError:
        return SymmetryGroup("identity")


def gt_rotations(seq, frame_numbers) -> np.ndarray:
    """(F, 3, 3) ground-truth cam_from_obj rotations of the given frames."""
    R_obj = seq.gt.world_from_obj.R
    return np.stack([c.R @ R_obj for c in truth_cameras(seq, frame_numbers)])


def rotation_errors_deg(seq, poses: FramePoses) -> np.ndarray:
    """(F,) symmetry-aware rotation errors (degrees) of a video's per-frame rotations."""
    R_gt = gt_rotations(seq, poses.frame_numbers)
    return np.degrees(symmetry_group(seq.category).error(R_gt, poses.R))


@dataclass
class SimulationReport:
    applied: dict = field(default_factory=dict)  # decision/annotation kind -> count
    notes: list[str] = field(default_factory=list)

    def summary(self, what: str) -> str:
        counts = ", ".join(f"{v} {k}" for k, v in sorted(self.applied.items())) or "nothing to do"
        return "\n".join([f"simulated {what}: {counts}"] + [f"  {n}" for n in self.notes])


def simulate_annotations(ws: Workspace, progress: bool = False, truth: Truth | None = None) -> SimulationReport:
    """Annotate every pending reference of the current iteration from ground truth."""
    rep = SimulationReport()
    pending = pending_references(ws)
    bar = progress_bar(len(pending), "annotate (simulation)", progress)
    it = ws.current_iteration()
    for r in pending:
        vid = r.video_id
        seq = load_ground_truth_sequence(ws, vid, truth)
        assert it is not None  # a pending reference belongs to the current iteration
        if seq.meta.get("bad"):
            with ws.transaction():
                record_decision(ws, it, vid, "filter", f"bad reference: {seq.meta['bad']}", WHO, "simulated")
            rep.applied["filtered (bad reference)"] = rep.applied.get("filtered (bad reference)", 0) + 1
        else:
            frames, cameras = recon_cameras(ws, vid)
            T, extent = simulated_annotation(seq, frames, cameras)
            annotate_reference(
                ws, vid, T, extent, WHO, "simulation (ground truth)", n_frames=len(frames), mode="simulated"
            )
            rep.applied["annotated"] = rep.applied.get("annotated", 0) + 1
        bar.update()
    bar.close()
    return rep


def simulated_decision(
    ws: Workspace, iteration: int, video_id: str, truth: Truth | None = None
) -> tuple[DecisionKind, str]:
    """(decision, reason) the simulated verifier gives one video (`loop.simulated_verdict`)."""
    seq = load_ground_truth_sequence(ws, video_id, truth)
    if seq.meta.get("bad"):
        return simulated_verdict(seq.meta["bad"], None)
    pose = ws.pose(iteration, video_id)
    if pose is None:
        a = ws.alignment(iteration, video_id)
        row = ws.stage_row("align", video_id, iteration)
        return simulated_verdict(None, None, (a.reason if a else None) or (row.error if row else None) or "")
    return simulated_verdict(None, float(np.median(rotation_errors_deg(seq, frame_poses(ws, pose)))))


def second_opinion_right(ws: Workspace, iteration: int, video_id: str, truth: Truth | None = None) -> bool:
    """Whether the simulated verifier would accept the video's second opinion (its pose within the bound)."""
    alt = ws.second_opinion(iteration, video_id)
    pose = ws.pose(iteration, video_id)
    if alt is None or pose is None:
        return False
    seq = load_ground_truth_sequence(ws, video_id, truth)
    as_pose = PoseRecord(video_id, iteration, pose.kind, alt.world_from_obj, alt.extent, pose.n_frames)
    verdict = simulated_verdict(None, float(np.median(rotation_errors_deg(seq, frame_poses(ws, as_pose)))))
    return verdict[0] == "accept"


def simulate_verification(
    ws: Workspace, progress: bool = False, truth: Truth | None = None, second_opinion: bool = False
) -> SimulationReport:
    """Decide every video of the current iteration that has an alignment attempt and no decision.

    With `second_opinion`, a verifier who would skip a video for its pose looks at its second opinion
    too (the verification page's O key) and accepts that where it is within the verdict's bound
    (counted as "accept (second opinion)"). Off, the verifier sees the shown pose only, as the paper's."""
    rep = SimulationReport()
    it = ws.current_iteration()
    pending = pending_verification(ws, it)
    if it is None:
        return rep
    with_second = ws.second_opinion_videos(it) if second_opinion else set()
    bar = progress_bar(len(pending), "verify (simulation)", progress)
    for vid in pending:
        decision, reason = simulated_decision(ws, it, vid, truth)
        if decision == "skip" and vid in with_second and second_opinion_right(ws, it, vid, truth):
            problem = take_second_opinion(ws, vid, WHO, mode="simulated")
            if problem:
                rep.notes.append(problem)
            else:
                rep.applied["accept (second opinion)"] = rep.applied.get("accept (second opinion)", 0) + 1
            bar.update()
            continue
        _record_simulated(ws, rep, vid, decision, reason)
        bar.update()
    bar.close()
    return rep


def _record_simulated(ws: Workspace, rep: SimulationReport, vid: str, decision: DecisionKind, reason: str) -> None:
    """One simulated decision, counted in the report (or its refusal noted)."""
    problem = decide(ws, vid, decision, reason, WHO, mode="simulated")
    if problem:
        rep.notes.append(problem)
    else:
        rep.applied[decision] = rep.applied.get(decision, 0) + 1


def simulate_audit(ws: Workspace, progress: bool = False, truth: Truth | None = None) -> SimulationReport:
    """The simulated verifier's verdicts on the current iteration's undecided audit items (`every9d audit`),
    in draw order; recorded as simulated (never human time), and counted by the audit as any verdict."""
    rep = SimulationReport()
    it = ws.current_iteration()
    if it is None:
        return rep
    items = [v for v, _ in ws.audit_sample(it) if ws.decision(it, v) is None]
    bar = progress_bar(len(items), "audit (simulation)", progress)
    for vid in items:
        decision, reason = simulated_decision(ws, it, vid, truth)
        _record_simulated(ws, rep, vid, decision, reason)
        bar.update()
    bar.close()
    return rep


def gt_records(
    ws: Workspace, video_ids, frames: dict[str, np.ndarray] | None = None, truth: Truth | None = None
) -> list[dict]:
    """Ground-truth records in the evaluator's format for the given videos' reconstructed frames
    (or the frames given per video), in the dataset's world units."""
    out = []
    for vid in video_ids:
        seq = load_ground_truth_sequence(ws, vid, truth)
        fns = frames[vid] if frames is not None and vid in frames else recon_cameras(ws, vid)[0]
        for f, cam_from_world in zip(fns, truth_cameras(seq, fns)):
            pose = Pose9D.from_transforms(cam_from_world, seq.gt.world_from_obj, seq.gt.extent)
            out.append(
                {
                    "image_id": f"{vid}/{int(f)}",
                    "category": seq.category,
                    "R": pose.R.tolist(),
                    "t": pose.t.tolist(),
                    "extent": pose.extent.tolist(),
                }
            )
    return out
