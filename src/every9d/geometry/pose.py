"""9D object pose.

Convention (written once, here): the object (canonical) frame has +x = LEFT, +y = BACK, +z = TOP,
origin at the centre of the object's box, right-handed (LEFT x BACK = TOP). A 9D pose is
`cam_from_obj`: rotation `R` (3x3; its columns are the LEFT/BACK/TOP axes in OpenCV camera
coordinates), translation `t` (box centre in camera coordinates, in the units of the reconstruction
or depth) and `extent` (full side lengths along LEFT, BACK, TOP).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from every9d.errors import InputError
from every9d.geometry.rotations import check_rotation
from every9d.geometry.transforms import Similarity


@dataclass(frozen=True)
class Pose9D:
    """`cam_from_obj` rotation R (3, 3), translation t (3,), extent (3,) = (s_left, s_back, s_top)."""

    R: np.ndarray
    t: np.ndarray
    extent: np.ndarray

    def __post_init__(self):
        R = check_rotation(self.R, what="Pose9D.R")
        t = np.asarray(self.t, dtype=np.float64).reshape(-1)
        e = np.asarray(self.extent, dtype=np.float64).reshape(-1)
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise InputError(f"Pose9D.t: expected 3 finite numbers, got {t}")
        if e.shape != (3,) or not np.all(np.isfinite(e)) or np.any(e < 0):
            raise InputError(f"Pose9D.extent: expected 3 non-negative finite numbers, got {e}")
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "extent", e)

    @property
    def cam_from_obj(self) -> Similarity:
        return Similarity(self.R, self.t, 1.0, dst="cam", src="obj")

    @classmethod
    def from_transforms(cls, cam_from_world: Similarity, world_from_obj: Similarity, extent) -> Pose9D:
        """Compose `cam_from_world @ world_from_obj` (their world frames must agree, see
        `every9d.geometry.frame_names`); a scaled world_from_obj scales the extent instead."""
        T = cam_from_world @ world_from_obj
        return cls(T.R, T.t, np.asarray(extent, dtype=np.float64) * T.scale)

    def corners(self) -> np.ndarray:
        """(8, 3) box corners in camera coordinates, in the order of `Box3D.corners`."""
        from every9d.geometry.box import box_corners

        return box_corners(self.R, self.t, self.extent)

    def to_dict(self) -> dict:
        return {"R": self.R.tolist(), "t": self.t.tolist(), "extent": self.extent.tolist()}
