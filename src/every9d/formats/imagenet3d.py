"""ImageNet3D / PASCAL3D+ viewpoints (azimuth, elevation, theta; radians) <-> rotation matrices.

    R = Rz(theta) @ Rx(elevation - pi/2) @ Rz(-azimuth)

These datasets' object frames are per-category CAD frames, not every9d's LEFT/BACK/TOP frame, so
compare rotations from them in their own frame (both sides converted with these functions).
"""

from __future__ import annotations

import numpy as np


def _rz(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def _rx(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def rotation_from_viewpoint(azimuth, elevation, theta) -> np.ndarray:
    """(...,) angles -> (..., 3, 3) rotations."""
    a, e, t = (np.asarray(v, dtype=np.float64) for v in (azimuth, elevation, theta))
    return _rz(t) @ _rx(e - np.pi / 2) @ _rz(-a)


def viewpoint_from_rotation(R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of `rotation_from_viewpoint` for elevation in [-pi/2, pi/2]: (azimuth, elevation, theta).

    Z-X-Z Euler angles with the middle angle beta = elevation - pi/2 in [-pi, 0]; at the poles
    (beta = 0 or -pi) azimuth and theta are not separable and azimuth is set to 0.
    """
    R = np.asarray(R, dtype=np.float64)
    beta = -np.arccos(np.clip(R[..., 2, 2], -1.0, 1.0))
    sb = np.sin(beta)
    pole = np.abs(sb) < 1e-9
    safe = np.where(pole, -1.0, sb)
    alpha = np.where(pole, np.arctan2(R[..., 1, 0], R[..., 0, 0]), np.arctan2(R[..., 0, 2] / safe, -R[..., 1, 2] / safe))
    gamma = np.where(pole, 0.0, np.arctan2(R[..., 2, 0] / safe, R[..., 2, 1] / safe))
    # At beta = -pi, Rz(a) Rx(-pi) Rz(g) depends on a - g; with g = 0 recover a from the matrix.
    alpha = np.where(pole & (R[..., 2, 2] < 0), np.arctan2(R[..., 1, 0], R[..., 0, 0]), alpha)
    return -gamma, beta + np.pi / 2, alpha
