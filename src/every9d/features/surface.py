"""A coarse object surface with multi-view features on its vertices (the paper's S = {V, F})."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from every9d.errors import InputError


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
        meta: backend names, config hash, ...
    """

    video_id: str
    vertices: np.ndarray
    faces: np.ndarray
    features: np.ndarray
    valid: np.ndarray
    object_points: np.ndarray
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        V = len(self.vertices)
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3:
            raise InputError(f"surface {self.video_id}: vertices must be (V, 3), got {self.vertices.shape}")
        if self.features.ndim != 3 or self.features.shape[0] != V:
            raise InputError(f"surface {self.video_id}: features must be (V={V}, K, D), got {self.features.shape}")
        if self.valid.shape != self.features.shape[:2]:
            raise InputError(f"surface {self.video_id}: valid must be {self.features.shape[:2]}, got {self.valid.shape}")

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

    def save(self, path: str | Path) -> None:
        np.savez_compressed(
            path,
            video_id=self.video_id,
            vertices=self.vertices.astype(np.float32),
            faces=self.faces.astype(np.int64),
            features=self.features.astype(np.float16),
            valid=self.valid,
            object_points=self.object_points.astype(np.float32),
            meta=np.array(repr(self.meta)),
        )

    @classmethod
    def load(cls, path: str | Path) -> "FeaturedSurface":
        import ast

        try:
            d = np.load(path, allow_pickle=False)
            return cls(
                video_id=str(d["video_id"]),
                vertices=d["vertices"],
                faces=d["faces"],
                features=d["features"].astype(np.float32),
                valid=d["valid"],
                object_points=d["object_points"],
                meta=ast.literal_eval(str(d["meta"])),
            )
        except (OSError, KeyError, ValueError) as exc:
            raise InputError(f"{path}: not a readable featured-surface file ({exc})") from exc
