"""Per-frame 9D poses of a video in the workspace: its reconstruction's cameras composed with the pose
the workspace records for it (`FramePoses`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from every9d.errors import InputError
from every9d.pipeline.artifacts import FramePoses, VideoArtifacts
from every9d.pipeline.workspace import Workspace
from every9d.pipeline.workspace.stored import PoseRecord


def recon_file(ws: Workspace, video_id: str, recon_artifacts: dict | None = None) -> Path:
    """The file of a video's reconstruction (`recon_artifacts`: its reconstruct stage's artifacts, if read)."""
    art = VideoArtifacts.from_dict(
        recon_artifacts if recon_artifacts is not None else ws.artifacts("reconstruct", video_id), video_id
    )
    return ws.video_dir(video_id) / art.recon


def recon_cameras(ws: Workspace, video_id: str, recon_artifacts: dict | None = None):
    """(frame_numbers, cameras) of a video's reconstruction (reads none of its point arrays)."""
    from every9d.reconstruction.types import ObjectReconstruction

    return ObjectReconstruction.load_cameras(recon_file(ws, video_id, recon_artifacts))


def recon_object_points(ws: Workspace, video_id: str, recon_artifacts: dict | None = None) -> np.ndarray:
    """(M, 3) the masked object cloud of a video's reconstruction, in its world."""
    from every9d.reconstruction.types import ObjectReconstruction

    return np.asarray(ObjectReconstruction.load(recon_file(ws, video_id, recon_artifacts)).object_points, np.float64)


def frame_poses(ws: Workspace, pose: PoseRecord, recon_artifacts: dict | None = None) -> FramePoses:
    """The per-frame poses of `pose`'s video (`recon_artifacts`: its reconstruct stage's artifacts, if
    already read)."""
    vid = pose.video_id
    frames, cameras = recon_cameras(ws, vid, recon_artifacts)
    if len(frames) != pose.n_frames:
        raise InputError(
            f"video '{vid}': its reconstruction has {len(frames)} frames but its pose was made for "
            f"{pose.n_frames}; rerun `every9d align`"
        )
    return FramePoses.compose(vid, frames, cameras, pose.world_from_obj, pose.extent)


def video_frame_poses(ws: Workspace, video_id: str, iteration: int) -> FramePoses | None:
    """`frame_poses` of the video's pose in `iteration`, or None if it has none."""
    pose = ws.pose(iteration, video_id)
    return None if pose is None else frame_poses(ws, pose)


def pose_records(ws: Workspace, video_id: str, iteration: int) -> list[dict]:
    """Evaluator records (one per frame) of the video's pose in `iteration` ([] if it has none)."""
    fp = video_frame_poses(ws, video_id, iteration)
    return [] if fp is None else fp.records(ws.video(video_id).category)
