"""PyTorch3D / CO3Dv2 / uCO3D cameras <-> every9d `Camera` (OpenCV).

PyTorch3D uses row vectors, `X_cam = X_world @ R + T`, with camera axes +x left, +y up, +z forward,
and intrinsics in normalised device coordinates (NDC), where +-1 are the image borders of the
shorter side ("ndc_isotropic") or of each side ("ndc_norm_image_bounds", CO3Dv2's legacy format):

    x_ndc = f_x * X / Z + p_x,   y_ndc = f_y * Y / Z + p_y   (PyTorch3D camera coordinates)

Conversion to OpenCV (every9d): `R_cv = diag(-1,-1,1) @ R.T`, `t_cv = diag(-1,-1,1) @ T`,
`f_px = f_ndc * rescale`, `c_px = (W/2, H/2) - p_ndc * rescale`, where `rescale = min(W, H) / 2`
(isotropic) or `(W/2, H/2)` (norm_image_bounds).
"""

from __future__ import annotations

import numpy as np

from every9d.errors import InputError
from every9d.geometry import Camera

FLIP_XY = np.diag([-1.0, -1.0, 1.0])
INTRINSICS_FORMATS = ("ndc_isotropic", "ndc_norm_image_bounds")


def _rescale(width: int, height: int, intrinsics_format: str) -> np.ndarray:
    if intrinsics_format == "ndc_isotropic":
        return np.full(2, min(width, height) / 2.0)
    if intrinsics_format == "ndc_norm_image_bounds":
        return np.array([width / 2.0, height / 2.0])
    raise InputError(f"intrinsics_format: expected one of {INTRINSICS_FORMATS}, got {intrinsics_format!r}")


def camera_from_pytorch3d(
    R,
    T,
    focal_length,
    principal_point,
    image_size_hw,
    intrinsics_format: str = "ndc_isotropic",
) -> Camera:
    """A PyTorch3D camera (R (3,3) row-vector convention, T (3,), NDC focal length (scalar or (2,)),
    NDC principal point (2,), image size (H, W)) as an OpenCV `Camera`."""
    R = np.asarray(R, dtype=np.float64)
    T = np.asarray(T, dtype=np.float64).reshape(3)
    f = np.broadcast_to(np.asarray(focal_length, dtype=np.float64).reshape(-1), (2,))
    p = np.asarray(principal_point, dtype=np.float64).reshape(2)
    height, width = (int(v) for v in image_size_hw)
    s = _rescale(width, height, intrinsics_format)
    fx, fy = f * s
    cx, cy = np.array([width / 2.0, height / 2.0]) - p * s
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return Camera.from_Rt(K, FLIP_XY @ R.T, FLIP_XY @ T, width, height)


def camera_to_pytorch3d(camera: Camera, intrinsics_format: str = "ndc_isotropic") -> dict:
    """Inverse of `camera_from_pytorch3d`: dict with R (3,3), T (3,), focal_length (2,),
    principal_point (2,), image_size_hw (2,). Skew must be zero."""
    K = camera.K
    if abs(K[0, 1]) > 1e-9:
        raise InputError("camera_to_pytorch3d: PyTorch3D cameras have no skew")
    s = _rescale(camera.width, camera.height, intrinsics_format)
    f = np.array([K[0, 0], K[1, 1]]) / s
    p = (np.array([camera.width / 2.0, camera.height / 2.0]) - K[:2, 2]) / s
    R = (FLIP_XY @ camera.R).T
    T = FLIP_XY @ camera.t
    return {
        "R": R,
        "T": T,
        "focal_length": f,
        "principal_point": p,
        "image_size_hw": np.array([camera.height, camera.width]),
    }


def points_from_pytorch3d_alignment(points: np.ndarray, R_a, T_a, scale: float) -> np.ndarray:
    """uCO3D per-sequence alignment of row-vector points: X' = s * (X @ R_a + T_a)."""
    return float(scale) * (
        np.asarray(points, dtype=np.float64) @ np.asarray(R_a, dtype=np.float64) + np.asarray(T_a, dtype=np.float64)
    )


# PyTorch3D's `box3d_overlap` corner order: its unit box is
# [0,0,0],[1,0,0],[1,1,0],[0,1,0],[0,0,1],[1,0,1],[1,1,1],[0,1,1] (x, y, z).
PYTORCH3D_UNIT_BOX = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]])
# every9d corner index (bit0 x, bit1 y, bit2 z) of each PyTorch3D corner.
PYTORCH3D_TO_EVERY9D_CORNER = PYTORCH3D_UNIT_BOX @ np.array([1, 2, 4])
EVERY9D_TO_PYTORCH3D_CORNER = np.argsort(PYTORCH3D_TO_EVERY9D_CORNER)


def corners_to_pytorch3d(corners: np.ndarray) -> np.ndarray:
    """(..., 8, 3) every9d-ordered corners -> PyTorch3D box3d_overlap order."""
    return np.asarray(corners)[..., PYTORCH3D_TO_EVERY9D_CORNER, :]


def corners_from_pytorch3d(corners: np.ndarray) -> np.ndarray:
    """(..., 8, 3) PyTorch3D-ordered corners -> every9d order."""
    return np.asarray(corners)[..., EVERY9D_TO_PYTORCH3D_CORNER, :]
