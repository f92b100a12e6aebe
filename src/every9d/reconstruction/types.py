"""Outputs of per-video reconstruction, in the video's world frame (every9d conventions)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from every9d.errors import InputError
from every9d.geometry import Camera


@dataclass
class ObjectReconstruction:
    """Cameras and the masked object point cloud of one video.

    Attributes:
        video_id: the sequence's id.
        frame_numbers: (F,) frames the cameras belong to (a subset of the video's frames).
        cameras: F OpenCV cameras, `cam_from_world`, in the reconstruction's world frame/units.
        points: (N, 3) all reconstructed points (scene), world frame.
        object_points: (M, 3) the multi-view-masked object cloud, world frame.
        object_colors: (M, 3) uint8 colours, or None.
        backend: name of the reconstruction backend that produced it.
        stats: numbers worth logging (registered frames, reprojection error, kept fraction...).
    """

    video_id: str
    frame_numbers: np.ndarray
    cameras: list[Camera]
    points: np.ndarray
    object_points: np.ndarray
    object_colors: np.ndarray | None = None
    backend: str = ""
    stats: dict = field(default_factory=dict)

    def save(self, path: str | Path) -> None:
        np.savez_compressed(
            path,
            video_id=self.video_id,
            frame_numbers=self.frame_numbers,
            K=np.stack([c.K for c in self.cameras]) if self.cameras else np.zeros((0, 3, 3)),
            R=np.stack([c.R for c in self.cameras]) if self.cameras else np.zeros((0, 3, 3)),
            t=np.stack([c.t for c in self.cameras]) if self.cameras else np.zeros((0, 3)),
            size=np.array([[c.width, c.height] for c in self.cameras]).reshape(-1, 2),
            points=self.points,
            object_points=self.object_points,
            object_colors=self.object_colors if self.object_colors is not None else np.zeros((0, 3), np.uint8),
            backend=self.backend,
            stats=np.array(repr(self.stats)),
        )

    @classmethod
    def load(cls, path: str | Path) -> "ObjectReconstruction":
        import ast

        try:
            d = np.load(path, allow_pickle=False)
            cams = [Camera.from_Rt(K, R, t, int(w), int(h)) for K, R, t, (w, h) in zip(d["K"], d["R"], d["t"], d["size"])]
            colors = d["object_colors"]
            return cls(
                video_id=str(d["video_id"]),
                frame_numbers=d["frame_numbers"],
                cameras=cams,
                points=d["points"],
                object_points=d["object_points"],
                object_colors=colors if len(colors) else None,
                backend=str(d["backend"]),
                stats=ast.literal_eval(str(d["stats"])),
            )
        except (OSError, KeyError, ValueError) as exc:
            raise InputError(f"{path}: not a readable reconstruction file ({exc})") from exc


@dataclass
class SurfaceMesh:
    """A triangle mesh: vertices (V, 3) float64 in the world frame, faces (F, 3) int64.

    `meta` holds how it was built (e.g. the alpha of the alpha shape, whether it is watertight)."""

    vertices: np.ndarray
    faces: np.ndarray
    meta: dict = field(default_factory=dict)
