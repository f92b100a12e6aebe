"""Objectron boxes <-> every9d.

Objectron annotates 9 keypoints: the centre, then 8 corners whose signs along the box's own
(x, y, z) axes are 1(-,-,-), 2(-,-,+), 3(-,+,-), 4(-,+,+), 5(+,-,-), 6(+,-,+), 7(+,+,-), 8(+,+,+);
its +y is the box top and +z its front. In every9d's object frame (LEFT, BACK, TOP) that is
y_o = TOP, z_o = front = -BACK and, right-handed, x_o = y_o x z_o = LEFT.
"""

from __future__ import annotations

import numpy as np

from every9d.geometry.box import CORNER_SIGNS

# p_objectron = OBJECTRON_FROM_EVERY9D @ p_every9d (rows: x_o = LEFT, y_o = TOP, z_o = -BACK).
OBJECTRON_FROM_EVERY9D = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])

# Signs of Objectron corners 1..8 in Objectron's own axes.
OBJECTRON_CORNER_SIGNS = np.array(
    [[-1, -1, -1], [-1, -1, 1], [-1, 1, -1], [-1, 1, 1], [1, -1, -1], [1, -1, 1], [1, 1, -1], [1, 1, 1]], dtype=np.float64
)


def _every9d_index(signs_every9d: np.ndarray) -> int:
    return int(np.flatnonzero(np.all(CORNER_SIGNS == signs_every9d, axis=1))[0])


# OBJECTRON_TO_EVERY9D_CORNER[k] = every9d corner index of Objectron corner k+1.
OBJECTRON_TO_EVERY9D_CORNER = np.array(
    [_every9d_index(OBJECTRON_FROM_EVERY9D.T @ s) for s in OBJECTRON_CORNER_SIGNS]
)


def rotation_from_objectron(R_cam_from_objectron: np.ndarray) -> np.ndarray:
    """Objectron's box rotation (columns = its x, y, z axes) -> every9d cam_from_obj rotation."""
    return np.asarray(R_cam_from_objectron, dtype=np.float64) @ OBJECTRON_FROM_EVERY9D


def rotation_to_objectron(R_cam_from_obj: np.ndarray) -> np.ndarray:
    return np.asarray(R_cam_from_obj, dtype=np.float64) @ OBJECTRON_FROM_EVERY9D.T


def extent_from_objectron(scale_xyz) -> np.ndarray:
    """Objectron's (x, y, z) = (LEFT, TOP, front) sizes -> every9d (left, back, top)."""
    sx, sy, sz = np.asarray(scale_xyz, dtype=np.float64)
    return np.array([sx, sz, sy])


def keypoints_to_corners(keypoints_9: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Objectron's (9, D) keypoints (centre first) -> (centre (D,), every9d-ordered corners (8, D))."""
    kp = np.asarray(keypoints_9)
    corners = np.empty_like(kp[1:])
    corners[OBJECTRON_TO_EVERY9D_CORNER] = kp[1:]
    return kp[0], corners


def corners_to_keypoints(center: np.ndarray, corners_every9d: np.ndarray) -> np.ndarray:
    """Inverse of `keypoints_to_corners`: (9, D) Objectron keypoints."""
    c = np.asarray(corners_every9d)
    return np.concatenate([np.asarray(center)[None], c[OBJECTRON_TO_EVERY9D_CORNER]], axis=0)
