"""Oriented 3D boxes.

Corner order (written once, here): corner `i` has signs (bit0, bit1, bit2) of `i` along the box's
(x, y, z) = (LEFT, BACK, TOP) axes, 0 meaning the negative half-extent:
0 = (-,-,-), 1 = (+,-,-), 2 = (-,+,-), 3 = (+,+,-), 4 = (-,-,+), 5 = (+,-,+), 6 = (-,+,+), 7 = (+,+,+).
Index maps to other orders (PyTorch3D, Objectron) live in `every9d.formats`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from every9d.errors import InputError
from every9d.geometry.rotations import check_rotation
from every9d.geometry.transforms import Similarity

# (8, 3) signs in {-1, +1} of the unit-cube corners, in the convention above.
CORNER_SIGNS = np.array([[(i >> b) & 1 for b in range(3)] for i in range(8)], dtype=np.float64) * 2 - 1


def box_corners(R: np.ndarray, center: np.ndarray, extent: np.ndarray) -> np.ndarray:
    """Corners (..., 8, 3) of boxes with rotation R (..., 3, 3), centre (..., 3), extent (..., 3)."""
    R = np.asarray(R, dtype=np.float64)
    half = np.asarray(extent, dtype=np.float64)[..., None, :] / 2
    local = CORNER_SIGNS * half  # (..., 8, 3)
    return np.einsum("...ij,...kj->...ki", R, local) + np.asarray(center, dtype=np.float64)[..., None, :]


@dataclass(frozen=True)
class Box3D:
    """An oriented box: `frame_from_box` rotation R (3, 3), centre (3,), extent (3,) full side lengths.

    `frame` names the frame the box is expressed in (e.g. "world", "cam").
    """

    R: np.ndarray
    center: np.ndarray
    extent: np.ndarray
    frame: str = ""

    def __post_init__(self):
        object.__setattr__(self, "R", check_rotation(self.R, what="Box3D.R"))
        c = np.asarray(self.center, dtype=np.float64).reshape(-1)
        e = np.asarray(self.extent, dtype=np.float64).reshape(-1)
        if c.shape != (3,) or not np.all(np.isfinite(c)):
            raise InputError(f"Box3D.center: expected 3 finite numbers, got {c}")
        if e.shape != (3,) or not np.all(np.isfinite(e)) or np.any(e < 0):
            raise InputError(f"Box3D.extent: expected 3 non-negative finite numbers, got {e}")
        object.__setattr__(self, "center", c)
        object.__setattr__(self, "extent", e)

    def corners(self) -> np.ndarray:
        return box_corners(self.R, self.center, self.extent)

    @property
    def frame_from_box(self) -> Similarity:
        return Similarity(self.R, self.center, 1.0, dst=self.frame, src="obj")

    def transformed(self, dst_from_frame: Similarity) -> Box3D:
        """The box in another frame; a similarity scales the extent."""
        T = dst_from_frame @ self.frame_from_box
        return Box3D(T.R, T.t, self.extent * T.scale, frame=dst_from_frame.dst)

    def contains(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        local = (np.asarray(points, dtype=np.float64) - self.center) @ self.R
        return np.all(np.abs(local) <= self.extent / 2 + margin, axis=-1)

    @property
    def volume(self) -> float:
        return float(np.prod(self.extent))


def fit_box(
    points: np.ndarray,
    frame_from_points: Similarity | None = None,
    quantile: float = 0.02,
    frame: str = "",
) -> Box3D:
    """Fit the box aligned with a given frame's axes to a point cloud.

    The points (N, 3) are mapped into the frame (by `frame_from_points`, identity if None); on each
    axis the box spans the [quantile, 1 - quantile] range of the coordinates (robust to outliers)
    and is centred on the mid-point of that range. Returns the box in the *points'* frame, so its
    rotation is the frame's axes (scale removed) and its extent is in the points' units.
    """
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise InputError(f"fit_box: expected (N, 3) points, got {P.shape}")
    P = P[np.all(np.isfinite(P), axis=1)]
    if len(P) < 4:
        raise InputError(f"fit_box: need at least 4 finite points, got {len(P)}")
    if not 0 <= quantile < 0.5:
        raise InputError(f"fit_box: quantile must be in [0, 0.5), got {quantile}")
    T = frame_from_points or Similarity()
    local = T.apply(P)
    lo = np.quantile(local, quantile, axis=0)
    hi = np.quantile(local, 1 - quantile, axis=0)
    center_local = (lo + hi) / 2
    extent_local = hi - lo
    Tinv = T.inverse()
    return Box3D(R=Tinv.R, center=Tinv.apply(center_local), extent=extent_local * Tinv.scale, frame=frame)
