"""Category symmetry groups induced by the orientation rules, and symmetry-aware metrics.

A symmetry `S` acts in the object frame: the pose `R @ S` is as correct as `R` (shapes: `R` is
(N, 3, 3) cam_from_obj, its columns the LEFT/BACK/TOP axes). The group of a rule is the set of
rotations that fix every defined signed direction and map every defined axis onto itself (either sign):

| rule defines                          | group                                  | name            |
|---------------------------------------|----------------------------------------|-----------------|
| two or more signed directions         | identity                               | `identity`      |
| one signed direction d, no axis       | rotations about d                      | `Cinf(d)`       |
| one signed direction d + axis/axes    | identity, 180° about d                 | `C2(d)`         |
| two or three axes, no direction       | identity, 180° about left, back, top   | `D2`            |
| one axis a only                       | rotations about a + 180° turns about any perpendicular axis | `Cinf+flip(a)` |
| nothing                               | all rotations                          | `SO3`           |

Errors are exact: min over the discrete elements, or closed forms for the continuous groups (the
angle between the defined axis columns of `R_gt` and `R_pred`, folded to [0, pi/2] for an unsigned
axis; 0 for SO3). The symmetry-aware 3D IoU is a max over a *sampled* group for continuous groups:
`n_continuous` (default 100) equally spaced angles about the axis, as Objectron's evaluation does for
bottles and cups, plus exact extra candidates (see `SymmetryGroup.iou_candidates`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from itertools import permutations, product

import numpy as np

from every9d.errors import InputError
from every9d.geometry.rotations import geodesic_angle, quaternion_to_matrix, rotation_about
from every9d.orientation.rules import AXES, Rule, rule_for

DEFAULT_N_CONTINUOUS = 100
_MAX_PAIRS_PER_CALL = 200_000
GROUP_KINDS = ("identity", "C2", "D2", "Cinf", "Cinf+flip", "SO3")
_AXIAL = ("C2", "Cinf", "Cinf+flip")  # kinds that name an object axis


def axis_rotation(k: int, angle) -> np.ndarray:
    """Rotation(s) about object axis k (0 left, 1 back, 2 top) by `angle` (scalar or (N,)): (..., 3, 3)."""
    return rotation_about(np.eye(3)[k], angle)


@lru_cache(maxsize=1)
def cube_rotations() -> np.ndarray:
    """The 24 rotations mapping the coordinate axes onto themselves (signed permutations, det +1): (24, 3, 3)."""
    mats = []
    for perm in permutations(range(3)):
        for signs in product((1.0, -1.0), repeat=3):
            M = np.zeros((3, 3))
            M[list(perm), range(3)] = signs
            if np.linalg.det(M) > 0:
                mats.append(M)
    out = np.stack(mats)
    out.setflags(write=False)
    return out


def super_fibonacci_rotations(n: int) -> np.ndarray:
    """n near-uniform deterministic rotations (Alexa 2022, "Super-Fibonacci spirals"): (n, 3, 3)."""
    s = np.arange(n) + 0.5
    r, R = np.sqrt(s / n), np.sqrt(1.0 - s / n)
    alpha = 2 * np.pi * s / np.sqrt(2.0)
    beta = 2 * np.pi * s / 1.533751168755204288118041
    q = np.stack([r * np.sin(alpha), r * np.cos(alpha), R * np.sin(beta), R * np.cos(beta)], axis=-1)
    return quaternion_to_matrix(q)


def _as_batch(R, what: str) -> np.ndarray:
    R = np.asarray(R, dtype=np.float64)
    if R.shape[-2:] != (3, 3):
        raise InputError(f"{what}: expected (..., 3, 3) rotations, got shape {R.shape}")
    return R


def _best_angle_about(M: np.ndarray, k: int) -> np.ndarray:
    """theta maximising trace(R_k(theta)^T M) for M (N, 3, 3): (N,). Closed form of a 1-D fit."""
    i, j = (k + 1) % 3, (k + 2) % 3
    return np.arctan2(M[:, j, i] - M[:, i, j], M[:, i, i] + M[:, j, j])


@dataclass(frozen=True)
class SymmetryGroup:
    """A category's rotational symmetry group in the object frame.

    `kind` is one of GROUP_KINDS; `axis` (0 left, 1 back, 2 top) for C2, Cinf, Cinf+flip, else None.
    """

    kind: str
    axis: int | None = None

    def __post_init__(self):
        if self.kind not in GROUP_KINDS:
            raise InputError(f"symmetry group kind {self.kind!r}: expected one of {GROUP_KINDS}")
        if (self.kind in _AXIAL) != (self.axis is not None) or (self.axis is not None and self.axis not in (0, 1, 2)):
            raise InputError(f"symmetry group {self.kind!r}: axis {self.axis!r} invalid for this kind")

    @property
    def name(self) -> str:
        """E.g. "identity", "C2(top)", "D2", "Cinf(top)", "Cinf+flip(back)", "SO3"."""
        return f"{self.kind}({AXES[self.axis]})" if self.axis is not None else self.kind

    @property
    def continuous(self) -> bool:
        return self.kind in ("Cinf", "Cinf+flip", "SO3")

    @property
    def _axis(self) -> int:
        """`axis` of an axial group (C2, Cinf, Cinf+flip); calling it on another kind is a bug."""
        if self.axis is None:
            raise ValueError(f"symmetry group {self.kind!r} has no axis")
        return self.axis

    def _flip(self) -> np.ndarray:
        """A 180° turn about the axis after `self.axis` (perpendicular to it)."""
        return axis_rotation((self._axis + 1) % 3, np.pi)

    def cube_elements(self) -> np.ndarray:
        """The group's elements that map the coordinate axes onto themselves: (K, 3, 3), K in {1,2,4,8,24}."""
        if self.kind == "identity":
            return np.eye(3)[None]
        if self.kind == "C2":
            return np.stack([np.eye(3), axis_rotation(self._axis, np.pi)])
        if self.kind == "D2":
            return np.stack([np.eye(3)] + [axis_rotation(k, np.pi) for k in range(3)])
        if self.kind == "SO3":
            return cube_rotations().copy()
        quarter = axis_rotation(self._axis, np.arange(4) * np.pi / 2)
        if self.kind == "Cinf":
            return quarter
        return np.concatenate([quarter, self._flip() @ quarter])

    def elements(self, n_continuous: int = DEFAULT_N_CONTINUOUS) -> np.ndarray:
        """The discrete group's elements, or a sampling of a continuous one: (K, 3, 3).

        Cinf: n_continuous rotations at angles 2*pi*m/n; Cinf+flip: those and the same composed with a
        180° turn (2n); SO3: the 24 cube rotations, then n_continuous Super-Fibonacci samples.
        The identity is always the first element.
        """
        if not self.continuous:
            return self.cube_elements()
        if n_continuous < 1:
            raise InputError(f"n_continuous must be >= 1, got {n_continuous}")
        if self.kind == "SO3":
            return np.concatenate([cube_rotations(), super_fibonacci_rotations(n_continuous)])
        ring = axis_rotation(self._axis, 2 * np.pi * np.arange(n_continuous) / n_continuous)
        if self.kind == "Cinf":
            return ring
        return np.concatenate([ring, self._flip() @ ring])

    def closest(self, R_gt, R_pred) -> np.ndarray:
        """Per pair, the element S minimising the angle between R_gt @ S and R_pred: (N, 3, 3).

        Exact for every group (closed-form 1-D fits for the continuous ones).
        """
        R_gt = _as_batch(R_gt, "R_gt").reshape(-1, 3, 3)
        R_pred = _as_batch(R_pred, "R_pred").reshape(-1, 3, 3)
        M = np.swapaxes(R_gt, -1, -2) @ R_pred  # S* is the group element nearest to M
        n = len(M)
        if self.kind == "SO3":
            return M
        if not self.continuous:
            E = self.cube_elements()
            err = geodesic_angle(E[None], M[:, None])  # (N, K)
            return E[np.argmin(err, axis=1)]
        S = axis_rotation(self._axis, _best_angle_about(M, self._axis))
        if self.kind == "Cinf":
            return S.reshape(n, 3, 3)
        F = self._flip()
        S_flip = F @ axis_rotation(self._axis, _best_angle_about(F.T @ M, self._axis))
        better = geodesic_angle(S_flip, M) < geodesic_angle(S, M)
        return np.where(better[:, None, None], S_flip, S).reshape(n, 3, 3)

    def error(self, R_gt, R_pred) -> np.ndarray:
        """Symmetry-aware rotation error (radians) min_S angle(R_gt @ S, R_pred), batched: (...,).

        Closed form for continuous groups: the angle between the symmetry-axis columns (Cinf), the
        same folded with the flipped axis (Cinf+flip), 0 for SO3; min over elements otherwise.
        """
        R_gt = _as_batch(R_gt, "R_gt")
        R_pred = _as_batch(R_pred, "R_pred")
        shape = np.broadcast_shapes(R_gt.shape, R_pred.shape)[:-2]
        if self.kind == "SO3":
            return np.zeros(shape)
        if self.continuous:
            a, b = R_gt[..., :, self.axis], R_pred[..., :, self.axis]
            dot = np.sum(a * b, axis=-1)
            cross = np.linalg.norm(np.cross(a, b), axis=-1)
            if self.kind == "Cinf+flip":
                dot = np.abs(dot)
            return np.broadcast_to(np.arctan2(cross, dot), shape).copy()
        E = self.cube_elements()
        return geodesic_angle(R_gt[..., None, :, :] @ E, R_pred[..., None, :, :]).min(axis=-1)

    def iou_candidates(self, R_gt, R_pred, n_continuous: int = DEFAULT_N_CONTINUOUS) -> np.ndarray:
        """Elements S tried by `iou`, per pair: (N, K, 3, 3).

        Discrete groups: all elements. Continuous groups: the sampling `elements(n_continuous)` plus
        `closest(R_gt, R_pred) @ C` for every C in `cube_elements()`, so a prediction that is exactly a
        symmetric equivalent (at any angle, with its extents permuted by a quarter turn) is found.
        """
        R_gt = _as_batch(R_gt, "R_gt").reshape(-1, 3, 3)
        R_pred = _as_batch(R_pred, "R_pred").reshape(-1, 3, 3)
        E = self.elements(n_continuous)
        cand = np.broadcast_to(E, (len(R_gt),) + E.shape)
        if not self.continuous:
            return cand
        extra = self.closest(R_gt, R_pred)[:, None] @ self.cube_elements()[None]
        return np.concatenate([cand, extra], axis=1)

    def iou(self, R_gt, t_gt, e_gt, R_pred, t_pred, e_pred, n_continuous: int = DEFAULT_N_CONTINUOUS) -> np.ndarray:
        """Symmetry-aware 3D IoU: max over S of IoU(box(R_gt @ S, t_gt, e_gt), box_pred): (N,).

        The equivalent ground-truth box keeps its extents along the *new* axes: if the object is
        invariant under S, its tight box in the frame R_gt @ S has the same side lengths, so this is the
        box a correct prediction in that frame would give. For the 180° turns of C2/D2 it is the same
        solid as the original box (IoU unchanged); quarter turns and continuous samples rotate it.
        Shapes: R (N, 3, 3), t (N, 3), e (N, 3) full side lengths.
        """
        from every9d.geometry.iou import box_iou_pairs  # written in parallel; imported when needed

        R_gt = _as_batch(R_gt, "R_gt").reshape(-1, 3, 3)
        R_pred = _as_batch(R_pred, "R_pred").reshape(-1, 3, 3)
        t_gt, e_gt, t_pred, e_pred = (
            np.asarray(x, dtype=np.float64).reshape(-1, 3) for x in (t_gt, e_gt, t_pred, e_pred)
        )
        n = len(R_gt)
        out = np.zeros(n)
        if n == 0:
            return out
        if not self.continuous:
            # Every element is a 180-degree turn about a box axis, which maps the box onto itself:
            # all candidates are the same solid as the identity (tests check this on the candidates).
            return np.asarray(box_iou_pairs(R_gt, t_gt, e_gt, R_pred, t_pred, e_pred), dtype=np.float64)
        k = self.iou_candidates(R_gt[:1], R_pred[:1], n_continuous).shape[1]
        step = max(1, _MAX_PAIRS_PER_CALL // k)  # bounds memory: N * K pairs at once could be gigabytes
        for lo in range(0, n, step):
            sl = slice(lo, min(n, lo + step))
            S = self.iou_candidates(R_gt[sl], R_pred[sl], n_continuous)  # (n_chunk, K, 3, 3)
            m = len(S)
            R_eq = (R_gt[sl, None] @ S).reshape(m * k, 3, 3)
            rep = lambda x: np.repeat(x[sl], k, axis=0)  # noqa: E731 - pair every candidate with its prediction
            ious = box_iou_pairs(R_eq, rep(t_gt), rep(e_gt), rep(R_pred), rep(t_pred), rep(e_pred))
            out[sl] = np.asarray(ious, dtype=np.float64).reshape(m, k).max(axis=1)
        return out


def group_from_rule(rule: Rule) -> SymmetryGroup:
    """The symmetry group a rule induces (see the module table)."""
    directions = [i for i, a in enumerate(rule.axes) if a.kind == "direction"]
    axes = [i for i, a in enumerate(rule.axes) if a.kind == "axis"]
    if len(directions) >= 2:
        return SymmetryGroup("identity")
    if len(directions) == 1:
        return SymmetryGroup("C2", directions[0]) if axes else SymmetryGroup("Cinf", directions[0])
    if len(axes) >= 2:
        return SymmetryGroup("D2")
    if len(axes) == 1:
        return SymmetryGroup("Cinf+flip", axes[0])
    return SymmetryGroup("SO3")


def group_for(category: str) -> SymmetryGroup:
    """The symmetry group of an LVIS category (InputError with suggestions if unknown)."""
    return group_from_rule(rule_for(category))


def group_from_name(name: str) -> SymmetryGroup:
    """Inverse of `SymmetryGroup.name`: "identity", "C2(top)", "D2", "Cinf(back)", "Cinf+flip(left)", "SO3"."""
    text = str(name).strip()
    kind, axis = text, None
    if text.endswith(")") and "(" in text:
        kind, _, rest = text[:-1].partition("(")
        if rest not in AXES:
            raise InputError(f"symmetry group {name!r}: axis {rest!r} is not one of {AXES}")
        axis = AXES.index(rest)
    if kind not in GROUP_KINDS:
        raise InputError(f"symmetry group {name!r}: expected one of {GROUP_KINDS}, with '(left|back|top)' for {_AXIAL}")
    return SymmetryGroup(kind, axis)
