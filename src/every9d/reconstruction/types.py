"""Outputs of per-video reconstruction, in the video's world frame (every9d conventions)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np

from every9d.cache import load_arrays, save_arrays
from every9d.geometry import Camera, world_frame


@dataclass
class ObjectReconstruction:
    """Cameras and the masked object point cloud of one video.

    Attributes:
        video_id: the sequence's id.
        frame_numbers: (F,) frames the cameras belong to (a subset of the video's frames).
        cameras: F OpenCV cameras, `cam_from_world`, in the reconstruction's world frame/units; their
            world is named `world:<video_id>` (`every9d.geometry.frame_names`).
        points: (N, 3) all reconstructed points (scene), world frame.
        object_points: (M, 3) the multi-view-masked object cloud, world frame.
        object_colors: (M, 3) uint8 colours, or None.
        backend: name of the reconstruction backend that produced it.
        stats: JSON-serialisable numbers worth logging (registered frames, reprojection error...).

    File format (`save`/`load`, owned here): `every9d.cache.save_arrays` with schema
    "every9d.reconstruction" version 1: arrays frame_numbers (F,) int64, K/R (F, 3, 3), t (F, 3),
    size (F, 2) [width, height], points (N, 3), object_points (M, 3), object_colors (M, 3) uint8 (M = 0
    when absent); metadata video_id, backend, stats.
    """

    video_id: str
    frame_numbers: np.ndarray
    cameras: list[Camera]
    points: np.ndarray
    object_points: np.ndarray
    object_colors: np.ndarray | None = None
    backend: str = ""
    stats: dict = field(default_factory=dict)

    SCHEMA: ClassVar[str] = "every9d.reconstruction"
    VERSION: ClassVar[int] = 1

    def __post_init__(self):
        world = world_frame(self.video_id)
        self.cameras = [c if c.world == world else c.in_world(world) for c in self.cameras]
        self.frame_numbers = np.asarray(self.frame_numbers, dtype=np.int64)

    @property
    def world(self) -> str:
        return world_frame(self.video_id)

    def save(self, path: str | Path) -> None:
        cams = self.cameras
        save_arrays(
            path,
            self.SCHEMA,
            self.VERSION,
            {
                "frame_numbers": self.frame_numbers,
                "K": np.stack([c.K for c in cams]) if cams else np.zeros((0, 3, 3)),
                "R": np.stack([c.R for c in cams]) if cams else np.zeros((0, 3, 3)),
                "t": np.stack([c.t for c in cams]) if cams else np.zeros((0, 3)),
                "size": np.array([[c.width, c.height] for c in cams], dtype=np.int64).reshape(-1, 2),
                "points": self.points,
                "object_points": self.object_points,
                "object_colors": self.object_colors if self.object_colors is not None else np.zeros((0, 3), np.uint8),
            },
            {"video_id": self.video_id, "backend": self.backend, "stats": self.stats},
        )

    @classmethod
    def load(cls, path: str | Path) -> ObjectReconstruction:
        d, meta = load_arrays(path, cls.SCHEMA, (cls.VERSION,))
        colors = d["object_colors"]
        return cls(
            video_id=str(meta["video_id"]),
            frame_numbers=d["frame_numbers"],
            cameras=_cameras(d, str(meta["video_id"])),
            points=d["points"],
            object_points=d["object_points"],
            object_colors=colors if len(colors) else None,
            backend=str(meta.get("backend", "")),
            stats=dict(meta.get("stats", {})),
        )

    @classmethod
    def load_cameras(cls, path: str | Path) -> tuple[np.ndarray, list[Camera]]:
        """(frame_numbers, cameras) only: reads none of the point arrays (fast for big clouds)."""
        d, meta = load_arrays(path, cls.SCHEMA, (cls.VERSION,), keys=("frame_numbers", "K", "R", "t", "size"))
        return d["frame_numbers"].astype(np.int64), _cameras(d, str(meta["video_id"]))


def _cameras(d: dict, video_id: str) -> list[Camera]:
    world = world_frame(video_id)
    return [
        Camera.from_Rt(K, R, t, int(w), int(h), world=world)
        for K, R, t, (w, h) in zip(d["K"], d["R"], d["t"], d["size"])
    ]


@dataclass
class SurfaceMesh:
    """A triangle mesh: vertices (V, 3) float64 in the world frame, faces (F, 3) int64.

    `meta` holds how it was built (e.g. the alpha of the alpha shape, whether it is watertight)."""

    vertices: np.ndarray
    faces: np.ndarray
    meta: dict = field(default_factory=dict)
