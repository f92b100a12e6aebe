"""Export of the accepted videos' per-frame 9D poses in the evaluator's JSONL format.

`DIR/poses.jsonl`: one record per frame of every accepted video,
    {"image_id": "<video_id>/<frame_number>", "category", "R" (cam_from_obj 3x3), "t" (3), "extent" (3)}
(`every9d.evaluation` reads it). `DIR/videos.jsonl`: one line per accepted video with its
world_from_obj (4x4, the video's reconstruction world), extent, iteration, reference, who accepted
it and the alignment confidence. Both files are written atomically.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from every9d.cache import atomic_write
from every9d.pipeline.stages import load_poses
from every9d.pipeline.workspace import Workspace


@dataclass
class ExportReport:
    n_videos: int
    n_frames: int
    poses_path: Path
    videos_path: Path

    def summary(self) -> str:
        return f"exported {self.n_frames} frames of {self.n_videos} accepted videos to {self.poses_path} (per video: {self.videos_path})"


def accepted(ws: Workspace) -> list[tuple[str, int]]:
    """(video_id, iteration) of every video whose latest decision is accept."""
    return sorted((v, it) for v, (it, d) in ws.final_decisions().items() if d == "accept")


def pose_records(ws: Workspace, video_id: str, iteration: int) -> Iterator[dict]:
    """The per-frame records of one accepted video."""
    pose = ws.pose(iteration, video_id)
    if pose is None:
        return
    category = ws.video(video_id).category
    d = load_poses(ws.video_dir(video_id) / pose["artifact"])
    extent = np.asarray(d["extent"], float).tolist()
    for f, R, t in zip(d["frame_numbers"], d["R"], d["t"]):
        yield {"image_id": f"{video_id}/{int(f)}", "category": category, "R": np.asarray(R).tolist(),
               "t": np.asarray(t).tolist(), "extent": extent}


def all_pose_records(ws: Workspace) -> list[dict]:
    return [r for vid, it in accepted(ws) for r in pose_records(ws, vid, it)]


def export(ws: Workspace, out_dir: str | Path) -> ExportReport:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    lines, videos = [], []
    for vid, it in accepted(ws):
        recs = list(pose_records(ws, vid, it))
        lines += [json.dumps(r) for r in recs]
        pose = ws.pose(it, vid)
        align = ws.alignment(it, vid) or {}
        decision = ws.decisions(it)[vid]
        videos.append(json.dumps({
            "video_id": vid, "category": ws.video(vid).category, "iteration": it,
            "reference": align.get("reference"), "world_from_obj": pose["world_from_obj"].matrix.tolist(),
            "extent": pose["extent"].tolist(), "n_frames": len(recs), "confidence": align.get("confidence"),
            "accepted_by": decision[2], "reason": decision[1],
        }))
    poses_path, videos_path = out / "poses.jsonl", out / "videos.jsonl"
    atomic_write(poses_path, lambda tmp: tmp.write_text("".join(l + "\n" for l in lines)))
    atomic_write(videos_path, lambda tmp: tmp.write_text("".join(l + "\n" for l in videos)))
    return ExportReport(len(videos), len(lines), poses_path, videos_path)
