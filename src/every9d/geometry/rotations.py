"""Rotation utilities. Rotations are 3x3 matrices acting on column vectors; angles in radians.

Shapes: `R` is (..., 3, 3); batched functions broadcast over the leading dimensions.
"""

from __future__ import annotations

import numpy as np

from every9d.errors import InputError

ORTHONORMAL_TOL = 1e-4
_EYE = np.eye(3)


def _det3(M: np.ndarray) -> float:
    """Determinant of one 3x3 matrix by cofactors (np.linalg.det's LU costs ~10 us per call, and every
    `Similarity` checks its rotation: ~30 per exported video)."""
    a, b, c = M
    return float(
        a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0]) + a[2] * (b[0] * c[1] - b[1] * c[0])
    )


def geodesic_angle(R1: np.ndarray, R2: np.ndarray) -> np.ndarray:
    """Angle (radians, in [0, pi]) of the relative rotation R1^T R2, batched over (..., 3, 3)."""
    R1 = np.asarray(R1, dtype=np.float64)
    R2 = np.asarray(R2, dtype=np.float64)
    trace = np.einsum("...ji,...ji->...", R1, R2)  # trace(R1^T R2)
    cos = np.clip((trace - 1.0) / 2.0, -1.0, 1.0)
    # arccos loses precision near 0 and pi; use the stable atan2 form with the skew part.
    rel = np.swapaxes(R1, -1, -2) @ R2
    skew = np.stack(
        [rel[..., 2, 1] - rel[..., 1, 2], rel[..., 0, 2] - rel[..., 2, 0], rel[..., 1, 0] - rel[..., 0, 1]],
        axis=-1,
    )
    sin = np.linalg.norm(skew, axis=-1) / 2.0
    return np.arctan2(sin, cos)


def is_rotation(R: np.ndarray, tol: float = ORTHONORMAL_TOL) -> bool:
    """True if R is 3x3, finite, orthonormal within `tol` and has det +1."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        return False
    return bool(np.abs(R.T @ R - np.eye(3)).max() <= tol and abs(np.linalg.det(R) - 1.0) <= tol)


def check_rotation(R, what: str = "rotation", tol: float = ORTHONORMAL_TOL, project: bool = False) -> np.ndarray:
    """Return R as float64 (3, 3) or raise InputError naming `what`.

    With `project=True` a matrix that is close to but not exactly a rotation is re-orthonormalised
    (the nearest rotation in Frobenius norm); a reflection or a singular matrix is still an error.
    """
    try:
        R = np.asarray(R, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{what}: expected a 3x3 array of numbers ({exc})") from exc
    if R.shape != (3, 3):
        raise InputError(f"{what}: expected shape (3, 3), got {R.shape}")
    if not np.all(np.isfinite(R)):
        raise InputError(f"{what}: contains NaN or infinite values")
    if project:
        det = np.linalg.det(R)
        if det <= 1e-6:
            raise InputError(f"{what}: determinant {det:.4g} is not positive; cannot project to a rotation")
        return project_to_rotation(R)
    err = np.abs(R.T @ R - _EYE).max()
    det = _det3(R)
    if err > tol or abs(det - 1.0) > tol:
        raise InputError(
            f"{what}: not a rotation matrix (max |R^T R - I| = {err:.2e}, det = {det:.6f}; "
            f"expected orthonormal within {tol:g} and det +1)"
        )
    return R


def project_to_rotation(M: np.ndarray) -> np.ndarray:
    """Nearest rotation (Frobenius) to M via SVD, batched over (..., 3, 3)."""
    U, _, Vt = np.linalg.svd(np.asarray(M, dtype=np.float64))
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.zeros(U.shape[:-2] + (3,))
    D[..., 0] = 1.0
    D[..., 1] = 1.0
    D[..., 2] = d
    return (U * D[..., None, :]) @ Vt


def random_rotations(n: int, rng: np.random.Generator | int | None = None) -> np.ndarray:
    """n rotations drawn uniformly (Haar measure) from SO(3): (n, 3, 3)."""
    rng = np.random.default_rng(rng)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return quaternion_to_matrix(q)


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) in (w, x, y, z) order to rotation matrices (..., 3, 3)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    R = np.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return R.reshape(q.shape[:-1] + (3, 3))


def axis_angle_to_matrix(axis_angle: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation vectors (..., 3) (axis * angle) to matrices (..., 3, 3)."""
    v = np.asarray(axis_angle, dtype=np.float64)
    theta = np.linalg.norm(v, axis=-1, keepdims=True)
    safe = np.where(theta > 1e-12, theta, 1.0)
    k = v / safe
    K = np.zeros(v.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2] = -k[..., 2], k[..., 1]
    K[..., 1, 0], K[..., 1, 2] = k[..., 2], -k[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -k[..., 1], k[..., 0]
    s = np.sin(theta)[..., None]
    c = np.cos(theta)[..., None]
    return np.eye(3) + s * K + (1 - c) * (K @ K)


def rotation_about(axis: np.ndarray, angle: float | np.ndarray) -> np.ndarray:
    """Rotation(s) by `angle` (radians, scalar or (N,)) about a unit `axis` (3,)."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    angle = np.asarray(angle, dtype=np.float64)
    return axis_angle_to_matrix(angle[..., None] * axis)


def rotation_to_6d(R: np.ndarray) -> np.ndarray:
    """Zhou et al. 6D representation: the first two columns of R, (..., 6) = [c0, c1]."""
    R = np.asarray(R, dtype=np.float64)
    return np.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1)


def rotation_from_6d(d6: np.ndarray) -> np.ndarray:
    """Inverse of `rotation_to_6d` by Gram-Schmidt; accepts any non-degenerate (..., 6)."""
    d6 = np.asarray(d6, dtype=np.float64)
    a1, a2 = d6[..., :3], d6[..., 3:]
    n1 = np.linalg.norm(a1, axis=-1, keepdims=True)
    if np.any(n1 < 1e-12):
        raise InputError("6D rotation: first column has zero length")
    b1 = a1 / n1
    a2p = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    n2 = np.linalg.norm(a2p, axis=-1, keepdims=True)
    if np.any(n2 < 1e-12):
        raise InputError("6D rotation: the two columns are parallel")
    b2 = a2p / n2
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], axis=-1)
