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
        extra_frame_numbers: (E,) frames outside the reconstruction's sample that were registered to the
            finished model afterwards (`ColmapConfig.register_every`); disjoint from `frame_numbers`.
        extra_cameras: their E cameras. They pose those frames (the propagated 9D pose, the export) but
            took no part in the cloud, the masks or the features.

    `posed()` (and `load_cameras`) gives every frame with a camera: both sets, in frame order.

    File format (`save`/`load`, owned here): `every9d.cache.save_arrays` with schema
    "every9d.reconstruction" version 2: arrays frame_numbers (F,) int64, K/R (F, 3, 3), t (F, 3),
    size (F, 2) [width, height], points (N, 3), object_points (M, 3), object_colors (M, 3) uint8 (M = 0
    when absent), and extra_frame_numbers / extra_K / extra_R / extra_t / extra_size like the first
    five (absent when there are none); metadata video_id, backend, stats. Version 1 (never extra_
    arrays) loads with no extra frames.
    """

    video_id: str
    frame_numbers: np.ndarray
    cameras: list[Camera]
    points: np.ndarray
    object_points: np.ndarray
    object_colors: np.ndarray | None = None
    backend: str = ""
    stats: dict = field(default_factory=dict)
    extra_frame_numbers: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    extra_cameras: list[Camera] = field(default_factory=list)

    SCHEMA: ClassVar[str] = "every9d.reconstruction"
    VERSION: ClassVar[int] = 2
    _CAMERA_KEYS: ClassVar[tuple[str, ...]] = ("frame_numbers", "K", "R", "t", "size")

    def __post_init__(self):
        world = world_frame(self.video_id)
        self.cameras = [c if c.world == world else c.in_world(world) for c in self.cameras]
        self.extra_cameras = [c if c.world == world else c.in_world(world) for c in self.extra_cameras]
        self.frame_numbers = np.asarray(self.frame_numbers, dtype=np.int64)
        self.extra_frame_numbers = np.asarray(self.extra_frame_numbers, dtype=np.int64).reshape(-1)
        if len(self.extra_cameras) != len(self.extra_frame_numbers):
            raise ValueError(
                f"{self.video_id}: {len(self.extra_cameras)} extra cameras for {len(self.extra_frame_numbers)} frames"
            )
        if np.intersect1d(self.frame_numbers, self.extra_frame_numbers).size:
            raise ValueError(f"{self.video_id}: a frame is both reconstructed and registered afterwards")

    def posed(self) -> tuple[np.ndarray, list[Camera]]:
        """(frame_numbers, cameras) of every frame with a camera: the reconstruction's and the extra ones."""
        return _union(self.frame_numbers, self.cameras, self.extra_frame_numbers, self.extra_cameras)

    @property
    def world(self) -> str:
        return world_frame(self.video_id)

    def save(self, path: str | Path) -> None:
        save_arrays(
            path,
            self.SCHEMA,
            self.VERSION,
            {
                **_camera_arrays(self.frame_numbers, self.cameras),
                "points": self.points,
                "object_points": self.object_points,
                "object_colors": self.object_colors if self.object_colors is not None else np.zeros((0, 3), np.uint8),
                # written only where there are some: a reader of the cameras then opens no empty member
                **(
                    {f"extra_{k}": v for k, v in _camera_arrays(self.extra_frame_numbers, self.extra_cameras).items()}
                    if len(self.extra_frame_numbers)
                    else {}
                ),
            },
            {"video_id": self.video_id, "backend": self.backend, "stats": self.stats},
        )

    @classmethod
    def load(cls, path: str | Path) -> ObjectReconstruction:
        d, meta = load_arrays(path, cls.SCHEMA, (1, cls.VERSION))
        colors = d["object_colors"]
        extra = {k[len("extra_") :]: v for k, v in d.items() if k.startswith("extra_")}
        return cls(
            video_id=str(meta["video_id"]),
            frame_numbers=d["frame_numbers"],
            cameras=_cameras(d, str(meta["video_id"])),
            points=d["points"],
            object_points=d["object_points"],
            object_colors=colors if len(colors) else None,
            backend=str(meta.get("backend", "")),
            stats=dict(meta.get("stats", {})),
            extra_frame_numbers=extra.get("frame_numbers", np.zeros(0, np.int64)),
            extra_cameras=_cameras(extra, str(meta["video_id"])) if extra else [],
        )

    @classmethod
    def load_cameras(cls, path: str | Path) -> tuple[np.ndarray, list[Camera]]:
        """`posed()` of the file: every frame with a camera, in frame order; reads none of the point
        arrays (fast for big clouds)."""
        extra_keys = tuple(f"extra_{k}" for k in cls._CAMERA_KEYS)
        d, meta = load_arrays(
            path, cls.SCHEMA, (1, cls.VERSION), keys=cls._CAMERA_KEYS + extra_keys, optional=extra_keys
        )
        vid = str(meta["video_id"])
        extra = {k[len("extra_") :]: v for k, v in d.items() if k.startswith("extra_")}
        if not extra:
            return d["frame_numbers"].astype(np.int64), _cameras(d, vid)
        return _union(d["frame_numbers"], _cameras(d, vid), extra["frame_numbers"], _cameras(extra, vid))


def _camera_arrays(frame_numbers: np.ndarray, cams: list[Camera]) -> dict[str, np.ndarray]:
    return {
        "frame_numbers": np.asarray(frame_numbers, np.int64),
        "K": np.stack([c.K for c in cams]) if cams else np.zeros((0, 3, 3)),
        "R": np.stack([c.R for c in cams]) if cams else np.zeros((0, 3, 3)),
        "t": np.stack([c.t for c in cams]) if cams else np.zeros((0, 3)),
        "size": np.array([[c.width, c.height] for c in cams], dtype=np.int64).reshape(-1, 2),
    }


def _union(
    numbers: np.ndarray, cameras: list[Camera], extra_numbers: np.ndarray, extra_cameras: list[Camera]
) -> tuple[np.ndarray, list[Camera]]:
    if len(extra_numbers) == 0:
        return np.asarray(numbers, np.int64), list(cameras)
    allnum = np.concatenate([np.asarray(numbers, np.int64), np.asarray(extra_numbers, np.int64)])
    allcam = [*cameras, *extra_cameras]
    order = np.argsort(allnum, kind="stable")
    return allnum[order], [allcam[int(i)] for i in order]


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
