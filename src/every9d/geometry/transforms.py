"""Named similarity transforms.

Convention (written once, here): a transform named `<dst>_from_<src>` maps points expressed in
frame `src` to frame `dst`, acting on column vectors:

    X_dst = scale * R @ X_src + t

As a 4x4 matrix the top-left block is `scale * R` and the last column is `t`. Composition reads
right to left, `a_from_c = a_from_b @ b_from_c`, and checks that the inner frames agree when both
are named. A rigid transform is a similarity with scale 1. Rotations are reported with the scale
removed (`.R`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from every9d.errors import InputError
from every9d.geometry.rotations import check_rotation


class FrameMismatchError(ValueError):
    """Composition of transforms whose inner frames differ (a_from_b @ c_from_d with b != c). A programmer's
    error, not bad input: it is no `InputError`, so the CLI shows its traceback instead of one line."""


@dataclass(frozen=True)
class Similarity:
    """`dst_from_src`: X_dst = scale * R @ X_src + t.

    Attributes:
        R: (3, 3) rotation, det +1.
        t: (3,) translation, in `dst` units.
        scale: positive scalar.
        dst, src: frame names ("" = unnamed; unnamed frames match anything).
    """

    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))
    scale: float = 1.0
    dst: str = ""
    src: str = ""

    def __post_init__(self):
        R = np.asarray(self.R, dtype=np.float64)
        t = np.asarray(self.t, dtype=np.float64).reshape(-1)
        if R.shape != (3, 3):
            raise InputError(f"Similarity {self.name}: R must be (3, 3), got {R.shape}")
        if t.shape != (3,):
            raise InputError(f"Similarity {self.name}: t must have 3 entries, got {t.shape}")
        if not (np.isfinite(self.scale) and self.scale > 0):
            raise InputError(f"Similarity {self.name}: scale must be positive and finite, got {self.scale}")
        if not np.all(np.isfinite(t)):
            raise InputError(f"Similarity {self.name}: t contains NaN/inf")
        check_rotation(R, what=f"Similarity {self.name}.R")
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "scale", float(self.scale))

    @property
    def name(self) -> str:
        return f"{self.dst or '?'}_from_{self.src or '?'}"

    @classmethod
    def identity(cls, dst: str = "", src: str = "") -> Similarity:
        return cls(dst=dst, src=src)

    @classmethod
    def from_matrix(cls, M: np.ndarray, dst: str = "", src: str = "") -> Similarity:
        """From a 4x4 whose top-left block is scale * R (scale = cube root of its determinant)."""
        M = np.asarray(M, dtype=np.float64)
        if M.shape != (4, 4):
            raise InputError(f"Similarity {dst or '?'}_from_{src or '?'}: expected a 4x4 matrix, got {M.shape}")
        A = M[:3, :3]
        det = np.linalg.det(A)
        if not det > 0:
            raise InputError(f"Similarity {dst or '?'}_from_{src or '?'}: top-left block has det {det:.3g} <= 0")
        scale = det ** (1.0 / 3.0)
        return cls(R=A / scale, t=M[:3, 3], scale=scale, dst=dst, src=src)

    @property
    def matrix(self) -> np.ndarray:
        M = np.eye(4)
        M[:3, :3] = self.scale * self.R
        M[:3, 3] = self.t
        return M

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Map points (..., 3) from `src` to `dst`."""
        p = np.asarray(points, dtype=np.float64)
        return self.scale * (p @ self.R.T) + self.t

    def apply_direction(self, vectors: np.ndarray) -> np.ndarray:
        """Rotate (no translation, no scale) directions (..., 3)."""
        return np.asarray(vectors, dtype=np.float64) @ self.R.T

    @classmethod
    def _checked(cls, R: np.ndarray, t: np.ndarray, scale: float, dst: str, src: str) -> Similarity:
        """A Similarity made from parts of one that passed `__post_init__` (the same or the transposed
        rotation, a finite translation): not checked again."""
        out = object.__new__(cls)
        for name, value in (("R", R), ("t", t), ("scale", float(scale)), ("dst", dst), ("src", src)):
            object.__setattr__(out, name, value)
        return out

    def inverse(self) -> Similarity:
        Rinv = self.R.T
        s = 1.0 / self.scale
        t = -s * (Rinv @ self.t)
        if not (np.isfinite(s) and np.all(np.isfinite(t))):
            raise InputError(f"Similarity {self.name}: its inverse is not finite (scale {self.scale:g})")
        return Similarity._checked(np.ascontiguousarray(Rinv), t, s, self.src, self.dst)

    def __matmul__(self, other: Similarity) -> Similarity:
        if not isinstance(other, Similarity):
            return NotImplemented
        if self.src and other.dst and self.src != other.dst:
            raise FrameMismatchError(
                f"cannot compose {self.name} @ {other.name}: inner frames '{self.src}' and '{other.dst}' differ"
            )
        return Similarity(
            R=self.R @ other.R,
            t=self.scale * (self.R @ other.t) + self.t,
            scale=self.scale * other.scale,
            dst=self.dst,
            src=other.src,
        )

    def renamed(self, dst: str | None = None, src: str | None = None) -> Similarity:
        return Similarity._checked(
            self.R, self.t, self.scale, self.dst if dst is None else dst, self.src if src is None else src
        )

    def rigid(self) -> Similarity:
        """The same rotation and translation with scale 1."""
        return Similarity._checked(self.R, self.t, 1.0, self.dst, self.src)

    def to_dict(self) -> dict:
        return {"R": self.R.tolist(), "t": self.t.tolist(), "scale": self.scale, "dst": self.dst, "src": self.src}

    @classmethod
    def from_dict(cls, d: dict) -> Similarity:
        return cls(
            R=np.asarray(d["R"]),
            t=np.asarray(d["t"]),
            scale=float(d.get("scale", 1.0)),
            dst=d.get("dst", ""),
            src=d.get("src", ""),
        )


def umeyama(
    src: np.ndarray,
    dst: np.ndarray,
    weights: np.ndarray | None = None,
    with_scale: bool = True,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Weighted least-squares similarity dst ~ s R src + t (Umeyama 1991).

    Args:
        src, dst: (N, 3) corresponding points, N >= 3 (non-collinear for a unique rotation).
        weights: (N,) non-negative; None means uniform.
        with_scale: estimate the scale (else s = 1).
    Returns:
        (R (3, 3), t (3,), s) minimising sum_i w_i |dst_i - (s R src_i + t)|^2.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise InputError(f"umeyama: expected two (N, 3) arrays, got {src.shape} and {dst.shape}")
    n = src.shape[0]
    w = np.ones(n) if weights is None else np.asarray(weights, dtype=np.float64).reshape(n)
    if np.any(w < 0) or w.sum() <= 0:
        raise InputError("umeyama: weights must be non-negative with a positive sum")
    w = w / w.sum()
    mu_s = w @ src
    mu_d = w @ dst
    xs = src - mu_s
    xd = dst - mu_d
    cov = (xd * w[:, None]).T @ xs
    U, S, Vt = np.linalg.svd(cov)
    D = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2] = -1.0
    R = (U * D) @ Vt
    if with_scale:
        var_s = float(w @ np.sum(xs * xs, axis=1))
        s = float((S * D).sum() / var_s) if var_s > 0 else 1.0
    else:
        s = 1.0
    t = mu_d - s * R @ mu_s
    return R, t, s
