"""The annotation tool's math, as small pure functions (no workspace, no browser).

An annotation is a rotation `R` whose columns are the object's LEFT, BACK and TOP axes in the
reconstruction's world (CONVENTIONS.md), plus the box refitted in that frame. The tool moves `R` with:

- the 24 axis-aligned frames of the cloud's principal axes (`principal_axes`, `axis_aligned_frames`),
- TOP set to the cameras' mean up (`mean_up`, `align_axis`), or any axis set from two clicked points
  (`two_point_direction`, `nearest_on_ray`),
- turns about the object's own axes (`turn`: 1 deg fine, 15 deg coarse, 90 deg, 180 deg flip),
- exact typed angles (`rotation_from_euler_deg`, extrinsic x-y-z about the world axes, degrees),

and keeps an undo/redo `History`. `rule_summary` says which axes a category's rule leaves free.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from every9d.errors import InputError
from every9d.geometry import Similarity, check_rotation, fit_box, geodesic_angle
from every9d.orientation.symmetry import SymmetryGroup, axis_rotation, cube_rotations

AXIS_NAMES = ("LEFT", "BACK", "TOP")
FINE_DEG = 1.0
COARSE_DEG = 15.0


def as_rotation(R, what: str = "rotation") -> np.ndarray:
    """R as a float64 (3, 3) rotation, or an InputError saying why it is not one."""
    return check_rotation(R, what=what)


def angle_deg(R1, R2) -> float:
    """Angle (degrees) of the rotation between R1 and R2."""
    return float(np.degrees(geodesic_angle(np.asarray(R1, float), np.asarray(R2, float))))


def principal_axes(points: np.ndarray) -> np.ndarray:
    """Right-handed (3, 3) rotation whose columns are the cloud's principal directions, largest
    variance first. Signs are fixed by the data so that the same cloud always gives the same frame:
    the first two axes point towards the side with the longer tail (positive third moment), the third
    completes a right-handed frame."""
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or len(P) < 4:
        raise InputError(f"principal_axes: expected at least 4 points (N, 3), got shape {P.shape}")
    X = P - P.mean(axis=0)
    w, V = np.linalg.eigh(X.T @ X)
    V = V[:, np.argsort(-w)]
    for k in range(2):
        proj = X @ V[:, k]
        m3 = float(np.mean(proj**3))
        if abs(m3) > 1e-9 * float(np.mean(proj**2)) ** 1.5:
            V[:, k] *= np.sign(m3)
        elif V[np.argmax(np.abs(V[:, k])), k] < 0:  # a symmetric cloud: largest component positive
            V[:, k] *= -1.0
    V[:, 2] = np.cross(V[:, 0], V[:, 1])
    return V


def axis_aligned_frames(base: np.ndarray) -> np.ndarray:
    """The 24 frames whose axes are the axes of `base` in any order and sign (det +1): (24, 3, 3),
    `base` itself first."""
    return np.asarray(base, dtype=np.float64)[None] @ cube_rotations()


def turn(R: np.ndarray, axis: int, deg: float) -> np.ndarray:
    """R turned by `deg` degrees about its own axis `axis` (0 LEFT, 1 BACK, 2 TOP): that axis stays
    put, the other two turn right-handedly about it."""
    if axis not in (0, 1, 2):
        raise InputError(f"turn: axis must be 0 (LEFT), 1 (BACK) or 2 (TOP), got {axis!r}")
    return np.asarray(R, dtype=np.float64) @ axis_rotation(axis, np.radians(float(deg)))


def _unit(v, what: str) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64).reshape(-1)
    n = float(np.linalg.norm(v)) if v.shape == (3,) and np.all(np.isfinite(v)) else 0.0
    if n < 1e-12:
        raise InputError(f"{what}: expected a non-zero finite 3-vector, got {v.tolist()}")
    return v / n


def align_axis(R: np.ndarray, axis: int, direction) -> np.ndarray:
    """R rotated by the smallest rotation that makes its axis `axis` point along `direction` (the other
    two axes move as little as possible)."""
    R = np.asarray(R, dtype=np.float64)
    a = R[:, axis]
    b = _unit(direction, f"direction of {AXIS_NAMES[axis]}")
    c = float(np.clip(a @ b, -1.0, 1.0))
    v = np.cross(a, b)
    s = float(np.linalg.norm(v))
    if s < 1e-12:
        if c > 0:
            return R.copy()
        # opposite: half a turn about the frame's next axis (perpendicular to a)
        return turn(R, (axis + 1) % 3, 180.0)
    k = v / s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    Q = np.eye(3) + s * K + (1 - c) * (K @ K)  # Rodrigues: rotation by acos(c) about k
    return Q @ R


def mean_up(cameras_R: np.ndarray) -> np.ndarray:
    """The cameras' mean up direction in the world: (3,) unit vector. OpenCV cameras look along +z with
    +y down, so a camera's up in the world is minus the second row of its cam_from_world rotation."""
    Rs = np.asarray(cameras_R, dtype=np.float64).reshape(-1, 3, 3)
    if len(Rs) == 0:
        raise InputError("mean_up: no cameras")
    return _unit(-Rs[:, 1, :].mean(axis=0), "the cameras' mean up (the cameras disagree completely)")


def two_point_direction(p_from, p_to) -> np.ndarray:
    """Unit direction from the first clicked point to the second."""
    return _unit(np.asarray(p_to, float) - np.asarray(p_from, float), "two-point axis (the two points coincide)")


def nearest_on_ray(points: np.ndarray, origin, direction, max_distance: float) -> int | None:
    """Index of the point closest to a click's ray (perpendicular distance), among points in front of
    the ray's origin and at most `max_distance` from the ray; None if there is none. Near the ray the
    frontmost point wins (what the person sees), not a point behind it."""
    P = np.asarray(points, dtype=np.float64)
    o = np.asarray(origin, dtype=np.float64)
    d = _unit(direction, "click ray")
    rel = P - o
    along = rel @ d
    perp = np.linalg.norm(rel - along[:, None] * d, axis=1)
    ok = (along > 0) & (perp <= max_distance)
    if not ok.any():
        return None
    idx = np.flatnonzero(ok)
    # frontmost among those within 1.5x the best perpendicular distance (a hit, not a point behind)
    near = idx[perp[idx] <= 1.5 * perp[idx].min() + 1e-12]
    return int(near[np.argmin(along[near])])


def refit_box(points: np.ndarray, R: np.ndarray, quantile: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """(centre (3,), extent (3,)) of the box aligned with R's axes fitted to the cloud, as the
    alignment stage refits propagated boxes (`every9d.geometry.fit_box`, robust quantile)."""
    R = as_rotation(R)
    box = fit_box(points, Similarity(R=R.T), quantile=quantile)
    return box.center, box.extent


def euler_deg(R: np.ndarray) -> np.ndarray:
    """Extrinsic x-y-z Euler angles (degrees) of R: R = Rz(c) Ry(b) Rx(a) -> (a, b, c)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(as_rotation(R)).as_euler("xyz", degrees=True)


def rotation_from_euler_deg(angles) -> np.ndarray:
    """The rotation of typed extrinsic x-y-z angles (degrees), inverse of `euler_deg`."""
    from scipy.spatial.transform import Rotation

    a = np.asarray(angles, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise InputError(f"typed angles: expected 3 finite numbers (degrees), got {np.asarray(angles).tolist()}")
    return Rotation.from_euler("xyz", a, degrees=True).as_matrix()


@dataclass
class History:
    """Undo/redo over the frames a person went through (each state a (3, 3) rotation)."""

    states: list[np.ndarray] = field(default_factory=list)
    position: int = -1

    def push(self, R: np.ndarray) -> None:
        """Record a new current frame; anything undone before is dropped (no redo after a new move)."""
        del self.states[self.position + 1 :]
        self.states.append(np.array(R, dtype=np.float64))
        self.position = len(self.states) - 1

    @property
    def current(self) -> np.ndarray:
        if self.position < 0:
            raise InputError("history is empty")
        return self.states[self.position]

    def undo(self) -> np.ndarray | None:
        if self.position <= 0:
            return None
        self.position -= 1
        return self.current

    def redo(self) -> np.ndarray | None:
        if self.position >= len(self.states) - 1:
            return None
        self.position += 1
        return self.current


@dataclass(frozen=True)
class RuleSummary:
    """What the tool shows about a category's orientation rule."""

    text: str  # "LEFT -, BACK user backward, TOP stand upward"
    definitions: tuple[str, ...]  # one line per defined axis
    free: str  # which axes the rule leaves free, in words
    needed: tuple[int, ...]  # the axes worth placing (0 LEFT, 1 BACK, 2 TOP)


def free_axes(group: SymmetryGroup) -> tuple[str, tuple[int, ...]]:
    """(sentence, axes worth placing) for a symmetry group: what the rule leaves free."""
    names = AXIS_NAMES
    if group.kind == "identity":
        return "every axis matters (LEFT, BACK and TOP)", (0, 1, 2)
    a = group.axis
    if group.kind == "Cinf":
        return f"only {names[a]} matters: any turn about {names[a]} is as good", (a,)
    if group.kind == "Cinf+flip":
        return f"only the {names[a]} axis matters, in either direction", (a,)
    if group.kind == "C2":
        others = [names[k] for k in range(3) if k != a]
        return f"{names[a]} matters; {others[0]} and {others[1]} only up to a half turn about {names[a]}", (0, 1, 2)
    if group.kind == "D2":
        return "the three axes matter, not their signs", (0, 1, 2)
    return "nothing to place: the rule defines no axis (any frame is right)", ()


def rule_summary(category: str) -> RuleSummary:
    """The category's rule in words and its free axes; a category without a rule is told so and
    treated as needing all three axes (the strictest)."""
    from every9d.orientation.rules import rule_for
    from every9d.orientation.symmetry import group_from_rule

    try:
        rule = rule_for(category)
    except InputError:
        return RuleSummary(
            f"no orientation rule for category {category!r}", (), "every axis matters (no rule)", (0, 1, 2)
        )
    free, needed = free_axes(group_from_rule(rule))
    defs = tuple(f"{AXIS_NAMES[k]}: {a.name} ({a.kind}) - {a.definition}" for k, a in enumerate(rule.axes) if a.defined)
    return RuleSummary(rule.text(), defs, free, needed)


def start_frame(frames: np.ndarray, up) -> tuple[int, np.ndarray]:
    """Where a fresh reference starts: the first of the axis-aligned `frames` whose TOP is nearest to
    `up` (the cameras' mean up: object-centric videos are filmed around an upright object), with TOP
    then turned exactly onto `up`. Returns (that frame's index, the start rotation)."""
    u = _unit(up, "up")
    k = int(np.argmax(np.round(frames[:, :, 2] @ u, 9)))
    return k, align_axis(frames[k], 2, u)
