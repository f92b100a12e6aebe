"""A coarse object surface with multi-view features on its vertices (the paper's S = {V, F})."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np

from every9d.cache import load_arrays, save_arrays
from every9d.errors import InputError
from every9d.geometry import world_frame


@dataclass
class FeaturedSurface:
    """Surface vertices with their per-view feature sets f_i^k, padded to K views.

    Attributes:
        video_id: the sequence's id.
        vertices: (V, 3) float32, the video's world frame.
        faces: (F, 3) int64 triangles of the coarse mesh.
        features: (V, K, D) float32 feature observations (rows beyond a vertex's views are zero).
        valid: (V, K) bool, True where `features[i, k]` is a real observation.
        object_points: (M, 3) float32 masked object cloud (world frame), used to refit the box.
        meta: JSON-serialisable description (backend, projection settings, per-video PCA basis...).
        seen: (G, G, G) bool, where the video's cameras saw (`reconstruction.seen_volume.seen_volume`),
            over `seen_box` (2, 3) = [lo, hi] in the world frame; None when not computed.

    File format (`save`/`load`, owned here): `every9d.cache.save_arrays` with schema
    "every9d.featured-surface" version 1: arrays vertices (V, 3) float32, faces (F, 3) int64,
    features (V, K, D) float16, valid (V, K) bool, object_points (M, 3) float32; metadata video_id, meta.
    Version 2 adds the optional arrays seen (G, G, G) bool and seen_box (2, 3) float64 (absent when
    `seen` is None); version 1 files load with `seen` None.
    """

    SCHEMA: ClassVar[str] = "every9d.featured-surface"
    VERSION: ClassVar[int] = 2

    video_id: str
    vertices: np.ndarray
    faces: np.ndarray
    features: np.ndarray
    valid: np.ndarray
    object_points: np.ndarray
    meta: dict = field(default_factory=dict)
    seen: np.ndarray | None = None
    seen_box: np.ndarray | None = None

    def __post_init__(self):
        V = len(self.vertices)
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3:
            raise InputError(f"surface {self.video_id}: vertices must be (V, 3), got {self.vertices.shape}")
        if self.features.ndim != 3 or self.features.shape[0] != V:
            raise InputError(f"surface {self.video_id}: features must be (V={V}, K, D), got {self.features.shape}")
        if self.valid.shape != self.features.shape[:2]:
            raise InputError(
                f"surface {self.video_id}: valid must be {self.features.shape[:2]}, got {self.valid.shape}"
            )
        if (self.seen is None) != (self.seen_box is None):
            raise InputError(f"surface {self.video_id}: seen and seen_box come together")
        if self.seen is not None:
            g = self.seen.shape
            if self.seen.ndim != 3 or g[0] < 2 or len(set(g)) != 1:
                raise InputError(f"surface {self.video_id}: seen must be (G, G, G) with G >= 2, got {g}")
            box = np.asarray(self.seen_box, np.float64)
            if box.shape != (2, 3) or not np.all(box[1] > box[0]):
                raise InputError(f"surface {self.video_id}: seen_box must be (2, 3) [lo, hi] with hi > lo")

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    @property
    def feature_dim(self) -> int:
        return self.features.shape[2]

    @property
    def observed(self) -> np.ndarray:
        """(V,) bool: vertices with at least one feature observation."""
        return self.valid.any(axis=1)

    @property
    def world(self) -> str:
        """The name of the frame `vertices` and `object_points` are in: the video's reconstruction world."""
        return world_frame(self.video_id)

    def save(self, path: str | Path) -> None:
        save_arrays(
            path,
            self.SCHEMA,
            self.VERSION,
            {
                "vertices": self.vertices.astype(np.float32),
                "faces": self.faces.astype(np.int64),
                "features": self.features.astype(np.float16),
                "valid": self.valid,
                "object_points": self.object_points.astype(np.float32),
                **(
                    {}
                    if self.seen is None
                    else {"seen": self.seen.astype(bool), "seen_box": np.asarray(self.seen_box, np.float64)}
                ),
            },
            {"video_id": self.video_id, "meta": self.meta},
        )

    @classmethod
    def load(cls, path: str | Path) -> FeaturedSurface:
        d, meta = load_arrays(path, cls.SCHEMA, (1, cls.VERSION))
        return cls(
            video_id=str(meta["video_id"]),
            vertices=d["vertices"],
            faces=d["faces"],
            features=d["features"].astype(np.float32),
            valid=d["valid"],
            object_points=d["object_points"],
            meta=dict(meta.get("meta", {})),
            seen=d["seen"].astype(bool) if "seen" in d else None,
            seen_box=d["seen_box"] if "seen_box" in d else None,
        )
