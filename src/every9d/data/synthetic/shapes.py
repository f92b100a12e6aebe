"""Mesh primitives, materials and procedural textures for the synthetic world.

All primitives return `trimesh.Trimesh` in metres. Textures are functions of a point in the *local*
frame of the surface they belong to (object frame for objects, world frame for the ground), so they
stick to the surface when the camera moves: that is what lets SIFT match them across views.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from every9d.errors import require

Color = tuple[float, float, float]


def _trimesh():
    return require("trimesh", "render", "the synthetic world")


# ----------------------------------------------------------------------------------------------
# Procedural noise


_TABLE_BITS = 12
_TABLE_MASK = (1 << _TABLE_BITS) - 1
_table_rng = np.random.default_rng(0x9D)
# the permutation repeated 3 times so that sums of two entries (+1) index it without masking
_PERM = np.tile(_table_rng.permutation(1 << _TABLE_BITS).astype(np.int32), 3)
_VALUES = _table_rng.uniform(size=1 << _TABLE_BITS).astype(np.float32)


def value_noise(p: np.ndarray, seed: int) -> np.ndarray:
    """Smooth 3D value noise in [0, 1]: (N, 3) points in lattice units -> (N,) float32.

    Lattice values come from a hashed permutation table (Perlin's scheme, period 4096 lattice cells,
    far larger than any scene) with `seed` shifting the lattice, interpolated trilinearly with
    smoothstep weights.
    """
    p = np.asarray(p, dtype=np.float64)
    i = np.floor(p)
    f = (p - i).astype(np.float32)
    w = f * f * (3.0 - 2.0 * f)
    shift = (
        np.array([(seed * 1103515245 + 12345), (seed * 22695477 + 1), (seed * 134775813 + 7)], dtype=np.int64) & 0xFFFF
    )
    i = ((i.astype(np.int64) + shift) & _TABLE_MASK).astype(np.int32)
    ix, iy, iz = i[:, 0], i[:, 1], i[:, 2]
    wx, wy, wz = w[:, 0], w[:, 1], w[:, 2]
    out = np.zeros(len(p), dtype=np.float32)
    for px, fx in ((_PERM[ix], 1 - wx), (_PERM[ix + 1], wx)):
        for dy, fy in ((0, 1 - wy), (1, wy)):
            a = _PERM[px + iy + dy] + iz
            v0 = _VALUES[_PERM[a]]
            v1 = _VALUES[_PERM[a + 1]]
            out += fx * fy * (v0 + wz * (v1 - v0))
    return out


def fbm(p: np.ndarray, seed: int, octaves: int = 2) -> np.ndarray:
    """Fractal sum of `octaves` value noises, normalised to [0, 1]: (N, 3) -> (N,)."""
    total = np.zeros(len(p), dtype=np.float32)
    amp, norm = 1.0, 0.0
    for k in range(octaves):
        total += amp * value_noise(p * (2.0**k) + 17.0 * k, seed + 101 * k)
        norm += amp
        amp *= 0.5
    return total / norm


# ----------------------------------------------------------------------------------------------
# Materials


@dataclass(frozen=True)
class Decal:
    """An axis-aligned box region `lo`..`hi` (local frame, metres) painted with its own pattern."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    color: Color
    pattern: str = "plain"
    color2: Color = (1.0, 1.0, 1.0)
    scale: float = 0.01
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)

    def shifted(self, offset: np.ndarray) -> Decal:
        return replace(self, lo=tuple(np.add(self.lo, offset)), hi=tuple(np.add(self.hi, offset)))


PATTERNS = ("plain", "noise", "speckle", "stripes", "checker", "wood", "grid", "dots")


@dataclass(frozen=True, eq=False)
class SampledTexture:
    """Colours known at points of a surface (local frame): an image texture sampled off its UVs.

    A hit takes the colour of its nearest sample, so a mesh with an image texture renders with the
    same code path as the procedural materials, and a deformed instance carries its texture along by
    deforming the sample points with its vertices. `points` (N, 3), `colors` (N, 3) in [0, 1].
    """

    points: np.ndarray
    colors: np.ndarray
    _tree: list = field(default_factory=list, repr=False)

    def __post_init__(self):
        if self.points.ndim != 2 or self.points.shape[1] != 3 or self.colors.shape != self.points.shape:
            raise ValueError(
                f"SampledTexture: expected points and colors of shape (N, 3), got {self.points.shape} and "
                f"{self.colors.shape}"
            )

    def at(self, p: np.ndarray) -> np.ndarray:
        """Colours (M, 3) of the nearest samples to local points p (M, 3)."""
        if not self._tree:
            from scipy.spatial import cKDTree

            self._tree.append(cKDTree(self.points))
        _, idx = self._tree[0].query(p, workers=1)
        return self.colors[idx]


@dataclass(frozen=True)
class Material:
    """Base colour and pattern of a surface, plus fine grain noise (period `grain` metres) for SIFT.

    Patterns: plain (colour + grain), noise (blotchy), speckle (spots of color2), stripes (along `axis`
    with period `scale`), checker (period `scale`), wood (rings around `axis`), grid (lines of color2,
    e.g. keys), dots (regular dots of color2). `grain=None` is resolved from the object's size.
    With a `texture` (a real mesh's image texture), its colours times `color` replace the pattern.
    """

    color: Color
    pattern: str = "noise"
    color2: Color = (0.1, 0.1, 0.1)
    scale: float = 0.02
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    contrast: float = 0.3
    grain: float | None = None
    seed: int = 0
    decals: tuple[Decal, ...] = ()
    texture: SampledTexture | None = None

    def __post_init__(self):
        if self.pattern not in PATTERNS:
            raise ValueError(f"Material.pattern: expected one of {PATTERNS}, got {self.pattern!r}")

    def shifted(self, offset: np.ndarray) -> Material:
        return replace(self, decals=tuple(d.shifted(offset) for d in self.decals))


def _pattern(kind: str, p: np.ndarray, c1: np.ndarray, c2: np.ndarray, scale: float, axis, seed: int) -> np.ndarray:
    """Colours (N, 3) of pattern `kind` at local points p (N, 3)."""
    n = len(p)
    if kind == "plain":
        return np.broadcast_to(c1, (n, 3)).copy()
    if kind == "noise":
        v = fbm(p / scale, seed)[:, None]
        return c1 * (0.6 + 0.8 * v)
    if kind == "speckle":
        v = value_noise(p / (0.35 * scale), seed)[:, None]
        return np.where(v > 0.72, c2, c1 * (0.85 + 0.3 * fbm(p / scale, seed + 1)[:, None]))
    if kind == "stripes":
        s = np.sin(2 * np.pi * (p @ np.asarray(axis, dtype=np.float64)) / scale)[:, None]
        return np.where(s > 0.0, c1, c2)
    if kind == "checker":
        k = np.floor(p / scale).astype(np.int64).sum(axis=1) % 2
        return np.where(k[:, None] == 0, c1, c2)
    if kind == "wood":
        a = np.asarray(axis, dtype=np.float64)
        r = np.linalg.norm(p - np.outer(p @ a, a), axis=1)
        ring = (r / scale + 1.5 * fbm(p / (3 * scale), seed)) % 1.0
        t = np.clip((ring - 0.75) * 4, 0, 1)[:, None]
        return c1 * (1 - t) + c2 * t
    if kind == "grid":
        g = (p / scale) % 1.0
        lines = np.any(np.minimum(g, 1 - g) < 0.12, axis=1, keepdims=True)
        return np.where(lines, c2, c1)
    if kind == "dots":
        g = (p / scale) % 1.0 - 0.5
        return np.where(np.linalg.norm(g, axis=1, keepdims=True) < 0.3, c2, c1)
    raise ValueError(f"unknown pattern {kind!r}")


def shade_material(m: Material, p: np.ndarray, grain_default: float) -> np.ndarray:
    """Albedo (N, 3) in [0, 1] of material `m` at local points p (N, 3)."""
    p = np.asarray(p, dtype=np.float64)
    c1 = np.asarray(m.color, dtype=np.float64)
    c2 = np.asarray(m.color2, dtype=np.float64)
    col = m.texture.at(p) * c1 if m.texture is not None else _pattern(m.pattern, p, c1, c2, m.scale, m.axis, m.seed)
    for k, d in enumerate(m.decals):
        inside = np.all((p >= np.asarray(d.lo)) & (p <= np.asarray(d.hi)), axis=1)
        if inside.any():
            col[inside] = _pattern(
                d.pattern, p[inside], np.asarray(d.color), np.asarray(d.color2), d.scale, d.axis, m.seed + 7 + k
            )
    grain = m.grain if m.grain is not None else grain_default
    g = value_noise(p / grain, m.seed + 999)[:, None]
    col = col * (1.0 - m.contrast + 2.0 * m.contrast * g)
    return np.clip(col, 0.0, 1.0)


# ----------------------------------------------------------------------------------------------
# Primitives (metres; each returns a Trimesh)


def _transform(R: np.ndarray | None = None, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    T[:3, 3] = t
    return T


def box(size, center=(0.0, 0.0, 0.0), R: np.ndarray | None = None):
    """Box of full side lengths `size` (3,), centred at `center`, optionally rotated by R."""
    return _trimesh().creation.box(extents=np.asarray(size, dtype=np.float64), transform=_transform(R, center))


def cylinder(radius: float, p0, p1, sections: int = 24):
    """Closed cylinder between points p0 and p1."""
    return _trimesh().creation.cylinder(radius=radius, segment=np.array([p0, p1], dtype=np.float64), sections=sections)


def ellipsoid(radii, center=(0.0, 0.0, 0.0), subdivisions: int = 3):
    m = _trimesh().creation.icosphere(subdivisions=subdivisions, radius=1.0)
    m.apply_scale(np.asarray(radii, dtype=np.float64))
    m.apply_translation(center)
    return m


def lathe(profile, sections: int = 32, axis: str = "z", center=(0.0, 0.0, 0.0)):
    """Surface of revolution about the z axis from a (radius, height) polyline (K, 2), then the z axis
    is turned onto `axis` ("x", "y" or "z") and the result moved to `center`."""
    tm = _trimesh()
    prof = np.asarray(profile, dtype=np.float64)
    m = tm.creation.revolve(prof, sections=sections)
    if axis == "x":
        m.apply_transform(_transform(np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], dtype=float)))
    elif axis == "y":
        m.apply_transform(_transform(np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], dtype=float)))
    m.apply_translation(center)
    return m


def tube(path, radii, sections: int = 12, closed_ends: bool = True, scale_xy=(1.0, 1.0)):
    """Tube along a polyline `path` (K, 3) with per-point radius `radii` (K,) (or a scalar).

    The cross-section is an ellipse with semi-axes radius*scale_xy in a frame transported along
    the path (parallel transport), so bent tubes (handles, bananas) do not twist.
    """
    tm = _trimesh()
    P = np.asarray(path, dtype=np.float64)
    K = len(P)
    r = np.broadcast_to(np.asarray(radii, dtype=np.float64), (K,))
    T = np.gradient(P, axis=0)
    T /= np.linalg.norm(T, axis=1, keepdims=True)
    ref = np.array([0.0, 0.0, 1.0]) if abs(T[0, 2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    N = np.cross(T[0], ref)
    N /= np.linalg.norm(N)
    normals = [N]
    for k in range(1, K):
        n = normals[-1] - T[k] * (normals[-1] @ T[k])
        normals.append(n / np.linalg.norm(n))
    N = np.array(normals)
    B = np.cross(T, N)
    ang = 2 * np.pi * np.arange(sections) / sections
    ring = (
        np.cos(ang)[None, :, None] * N[:, None, :] * scale_xy[0]
        + np.sin(ang)[None, :, None] * B[:, None, :] * scale_xy[1]
    )
    V = P[:, None, :] + r[:, None, None] * ring  # (K, S, 3)
    verts = V.reshape(-1, 3)
    faces = []
    for k in range(K - 1):
        for s in range(sections):
            a, b = k * sections + s, k * sections + (s + 1) % sections
            c, d = a + sections, b + sections
            faces += [[a, b, d], [a, d, c]]
    if closed_ends:
        c0, c1 = len(verts), len(verts) + 1
        verts = np.vstack([verts, P[0], P[-1]])
        last = (K - 1) * sections
        for s in range(sections):
            faces.append([c0, (s + 1) % sections, s])
            faces.append([c1, last + s, last + (s + 1) % sections])
    return tm.Trimesh(vertices=verts, faces=np.array(faces), process=False)


def prism(polygon, thickness: float, axis: str = "z", offset: float = 0.0):
    """Extrusion of a convex polygon (K, 2) by `thickness` along `axis`, centred at `offset` on that
    axis. The polygon's two coordinates map to the other two axes in cyclic order (z: x,y; x: y,z; y: z,x)."""
    tm = _trimesh()
    poly = np.asarray(polygon, dtype=np.float64)
    K = len(poly)
    tri = np.array([[0, i, i + 1] for i in range(1, K - 1)])
    m = tm.creation.extrude_triangulation(poly, tri, height=thickness)
    m.apply_translation([0, 0, offset - thickness / 2])
    perm = {"z": [0, 1, 2], "x": [1, 2, 0], "y": [2, 0, 1]}[axis]
    # columns: where local x, y, z go
    P = np.zeros((3, 3))
    for src, dst in enumerate(perm):
        P[dst, src] = 1.0
    m.apply_transform(_transform(P))
    return m


def rounded_rect(w: float, h: float, r: float, n: int = 6) -> np.ndarray:
    """Convex outline (K, 2) of a w x h rectangle with corner radius r, centred at the origin."""
    r = min(r, w / 2 * 0.999, h / 2 * 0.999)
    pts = []
    for cx, cy, a0 in (
        (w / 2 - r, h / 2 - r, 0),
        (-w / 2 + r, h / 2 - r, 90),
        (-w / 2 + r, -h / 2 + r, 180),
        (w / 2 - r, -h / 2 + r, 270),
    ):
        for a in np.radians(np.linspace(a0, a0 + 90, n)):
            pts.append((cx + r * np.cos(a), cy + r * np.sin(a)))
    return np.array(pts)


def rot(axis: str, deg: float) -> np.ndarray:
    """Rotation matrix about a coordinate axis by `deg` degrees (right-handed)."""
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


@dataclass
class PartsBuilder:
    """Accumulates (mesh, material) parts of one object and produces a single mesh with per-face
    material indices. `finish` recentres everything on the axis-aligned box centre."""

    parts: list = field(default_factory=list)
    materials: list = field(default_factory=list)

    def material(self, m: Material) -> int:
        self.materials.append(m)
        return len(self.materials) - 1

    def add(self, mesh, material: int) -> None:
        self.parts.append((mesh, material))

    def build(self):
        """(mesh, face_material (F,), materials, offset) with the mesh recentred on its box centre;
        `offset` (3,) is the translation that was applied."""
        tm = _trimesh()
        meshes = [m for m, _ in self.parts]
        fm = np.concatenate([np.full(len(m.faces), k, dtype=np.int32) for m, k in self.parts])
        mesh = tm.util.concatenate(meshes)
        lo, hi = mesh.vertices.min(axis=0), mesh.vertices.max(axis=0)
        offset = -(lo + hi) / 2
        mesh = tm.Trimesh(vertices=mesh.vertices + offset, faces=mesh.faces, process=False)
        mats = [m.shifted(offset) for m in self.materials]
        return mesh, fm, mats, offset
