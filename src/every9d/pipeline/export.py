"""Export of the accepted videos' per-frame 9D poses in the evaluator's JSONL format.

`DIR/poses.jsonl`: one record per frame of every accepted video,
    {"image_id": "<video_id>/<frame_number>", "category", "R" (cam_from_obj 3x3), "t" (3), "extent" (3)}
(`every9d.evaluation` reads it). `DIR/videos.jsonl`: one line per accepted video with its
world_from_obj (4x4, the video's reconstruction world), extent, iteration, reference, who accepted
it and the alignment confidence. Both files are written atomically, streaming one video at a time.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

from every9d.cache import atomic_write
from every9d.errors import InputError
from every9d.pipeline.poses import frame_poses
from every9d.pipeline.records import AcceptedVideo
from every9d.pipeline.workspace import Workspace


@dataclass
class ExportReport:
    n_videos: int
    n_frames: int
    poses_path: Path
    videos_path: Path

    def summary(self) -> str:
        return f"exported {self.n_frames} frames of {self.n_videos} accepted videos to {self.poses_path} (per video: {self.videos_path})"


def accepted_videos(ws: Workspace) -> Iterator[AcceptedVideo]:
    """Every video whose latest decision is accept, with its pose of that iteration, in video-id order,
    streamed from the workspace in pages (memory bounded whatever the number of videos). A workspace that
    accepted a video without a pose is an error, raised before anything is yielded."""
    missing = ws.accepted_without_pose()
    if missing is not None:
        vid, it = missing
        raise InputError(f"video '{vid}' was accepted in iteration {it} but has no pose there; "
                         "the workspace is inconsistent (rerun `every9d align`)")
    for v in ws.accepted_videos():
        if v.pose is None:  # written between the check and this page
            raise InputError(f"video '{v.video_id}' was accepted in iteration {v.decision.iteration} but has no pose "
                             "there; the workspace is inconsistent (rerun `every9d align`)")
        yield v


def export(ws: Workspace, out_dir: str | Path) -> ExportReport:
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: exists and is not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"--out {out}: cannot create the directory ({exc.strerror or exc})") from exc
    poses_path, videos_path = out / "poses.jsonl", out / "videos.jsonl"
    counts = {"videos": 0, "frames": 0}

    def write(poses_tmp: Path) -> None:
        def write_videos(videos_tmp: Path) -> None:
            with open(poses_tmp, "w") as pf, open(videos_tmp, "w") as vf:
                for v in accepted_videos(ws):
                    assert v.pose is not None
                    fp = frame_poses(ws, v.pose, v.recon_artifacts)
                    for rec in fp.records(v.category):
                        pf.write(json.dumps(rec) + "\n")
                    aligned = v.pose.kind == "aligned"
                    vf.write(json.dumps({
                        "video_id": v.video_id, "category": v.category, "iteration": v.decision.iteration,
                        "kind": v.pose.kind, "reference": v.reference if aligned else v.video_id,
                        "world_from_obj": v.pose.world_from_obj.matrix.tolist(), "extent": v.pose.extent.tolist(),
                        "n_frames": len(fp), "confidence": v.confidence if aligned else None,
                        "accepted_by": v.decision.who, "reason": v.decision.reason,
                    }) + "\n")
                    counts["videos"] += 1
                    counts["frames"] += len(fp)
        atomic_write(videos_path, write_videos)

    atomic_write(poses_path, write)
    return ExportReport(counts["videos"], counts["frames"], poses_path, videos_path)
