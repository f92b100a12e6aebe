"""Coarse object surface: the alpha shape of the masked cloud, made watertight, decimated to ~500 vertices.

Alpha shape (Edelsbrunner & Muecke 1994) from the Delaunay tetrahedralisation: tetrahedra with
circumradius < alpha form the solid. Object clouds from SfM or depth lie on the object's *surface*,
so a small alpha leaves an inner and an outer shell around an empty interior; we therefore fill every
cavity that the outside cannot reach (flood fill of the non-solid tetrahedra from the convex hull)
and keep only the outer boundary. Alpha starts at a multiple of the median k-NN spacing and grows
until the largest component is watertight and consistently wound (specks are dropped); the mesh is
then decimated (quadric edge collapse, fast-simplification) to the target vertex count, as UOP3D
does with 500 vertices. Faces are wound counter-clockwise seen from outside (normals point out).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from every9d.choices import check_literals
from every9d.errors import BASE, InputError, require
from every9d.reconstruction.types import SurfaceMesh


@dataclass(frozen=True)
class SurfaceConfig:
    """How `build_surface` turns a point cloud into a coarse closed mesh.

    Attributes:
        target_vertices: vertex count after decimation (UOP3D: 500); no decimation below it.
        alpha_policy: "spacing" (alpha = alpha_factor * median k-NN distance, grown by alpha_growth
            until watertight) or "fixed" (alpha as given, no growth).
        alpha: the circumradius bound for the "fixed" policy (world units).
        alpha_factor: initial alpha as a multiple of the median distance to the `spacing_k`-th neighbour.
        spacing_k: neighbour used for the spacing statistic.
        alpha_growth: factor per attempt; max_attempts: attempts before falling back.
        max_points: the cloud is randomly subsampled (seeded) to this many points before Delaunay.
        speck_fraction: components with fewer faces than this fraction of the largest are dropped.
        fallback: "convex_hull" (always closed) or "error" when no alpha gives a watertight mesh.
        seed: subsampling seed.
        seen_resolution: nodes per axis of the seen volume stored with the featured surface (where the
            video's cameras saw, `reconstruction.seen_volume.seen_volume`, over the surface's box grown by
            15% of its diagonal); None (the default): none. `alignment.visibility` scores with it.
    """

    target_vertices: int = 500
    alpha_policy: Literal["spacing", "fixed"] = "spacing"
    alpha: float | None = None
    alpha_factor: float = 2.5
    spacing_k: int = 8
    alpha_growth: float = 1.4
    max_attempts: int = 14
    max_points: int = 20000
    speck_fraction: float = 0.05
    fallback: Literal["convex_hull", "error"] = "convex_hull"
    seed: int = 0
    seen_resolution: int | None = field(default=None, metadata={"omit_default": True})

    def __post_init__(self):
        check_literals(self)
        if self.seen_resolution is not None and self.seen_resolution < 2:
            raise InputError(f"SurfaceConfig.seen_resolution: expected >= 2 or None, got {self.seen_resolution}")
        if self.alpha_policy == "fixed" and not (self.alpha and self.alpha > 0):
            raise InputError("SurfaceConfig.alpha: the 'fixed' policy needs a positive alpha")
        if self.target_vertices < 4:
            raise InputError(f"SurfaceConfig.target_vertices: expected >= 4, got {self.target_vertices}")


def circumradii(tets: np.ndarray) -> np.ndarray:
    """Circumradius (T,) of tetrahedra given by vertex positions (T, 4, 3); inf for flat ones."""
    a = tets[:, 0]
    u, v, w = tets[:, 1] - a, tets[:, 2] - a, tets[:, 3] - a
    vw, wu, uv = np.cross(v, w), np.cross(w, u), np.cross(u, v)
    det = np.einsum("ij,ij->i", u, vw)
    num = np.sum(u * u, 1)[:, None] * vw + np.sum(v * v, 1)[:, None] * wu + np.sum(w * w, 1)[:, None] * uv
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.linalg.norm(num, axis=1) / np.abs(2.0 * det)
    scale = np.maximum(np.linalg.norm(u, axis=1), 1e-300) ** 3
    r[~np.isfinite(r) | (np.abs(det) < 1e-12 * scale)] = np.inf
    return r


def _fill_cavities(solid: np.ndarray, neighbors: np.ndarray) -> np.ndarray:
    """Mark as solid every non-solid tetrahedron that is not connected to the outside (T,) bool."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    T = len(solid)
    outside = T  # a virtual node for the unbounded region
    rows, cols = [], []
    for j in range(4):
        nb = neighbors[:, j]
        free = ~solid
        hull = free & (nb < 0)
        rows.append(np.nonzero(hull)[0])
        cols.append(np.full(hull.sum(), outside))
        link = free & (nb >= 0)
        link[link] &= ~solid[nb[link]]
        rows.append(np.nonzero(link)[0])
        cols.append(nb[link])
    r = np.concatenate(rows)
    c = np.concatenate(cols)
    g = coo_matrix((np.ones(len(r)), (r, c)), shape=(T + 1, T + 1))
    _, labels = connected_components(g, directed=False)
    exterior = labels[:T] == labels[outside]
    return ~exterior


def alpha_shape(
    points: np.ndarray, alpha: float, fill_cavities: bool = True, delaunay=None, radii: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Boundary triangles of the alpha complex of (N, 3) points (`delaunay` and its tetrahedra's
    `circumradii` may be given, as `build_surface` does for its attempts at growing alpha).

    Returns (vertices (V, 3), faces (F, 3) int64) with outward (counter-clockwise from outside)
    winding; vertices not on the boundary are dropped.
    """
    from scipy.spatial import Delaunay

    P = np.asarray(points, dtype=np.float64)
    tri = delaunay if delaunay is not None else Delaunay(P)
    simp = tri.simplices
    solid = (circumradii(P[simp]) if radii is None else radii) < alpha
    if fill_cavities and solid.any():
        solid = _fill_cavities(solid, tri.neighbors)
    faces = []
    for j in range(4):
        nb = tri.neighbors[:, j]
        boundary = solid & ((nb < 0) | ~solid[np.maximum(nb, 0)])
        others = [k for k in range(4) if k != j]
        f = simp[boundary][:, others]
        opp = P[simp[boundary, j]]
        a, b, c = P[f[:, 0]], P[f[:, 1]], P[f[:, 2]]
        n = np.cross(b - a, c - a)
        inward = np.einsum("ij,ij->i", n, opp - a) > 0  # normal towards the tet's own 4th vertex
        f[inward] = f[inward][:, [0, 2, 1]]
        faces.append(f)
    F = np.concatenate(faces) if faces else np.zeros((0, 3), np.int64)
    used, inv = np.unique(F.ravel(), return_inverse=True)
    return P[used], inv.reshape(-1, 3).astype(np.int64)


def median_spacing(points: np.ndarray, k: int = 8) -> float:
    """Median distance of a point to its k-th nearest neighbour."""
    from scipy.spatial import cKDTree

    k = min(k, len(points) - 1)
    d, _ = cKDTree(points).query(points, k=k + 1)
    return float(np.median(d[:, k]))


def _main_component(vertices: np.ndarray, faces: np.ndarray, speck_fraction: float):
    """The mesh without specks: (trimesh.Trimesh, number of remaining big components).

    The alpha complex of a sparse cloud has thousands of one-face components. Only the largest
    becomes a mesh (with trimesh's repair of one-triangle and one-quad holes, as `Trimesh.split`
    does); the others are counted by their face count before that repair. `Trimesh.split` built all
    of them, which was 70 % of the surface's time.
    """
    trimesh = require("trimesh", BASE, "alpha-shape surface checks")
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    if len(faces) == 0:
        return mesh, 0
    components = trimesh.graph.connected_components(mesh.face_adjacency, nodes=np.arange(len(faces)), min_len=1)
    sizes = np.array([len(c) for c in components])
    main = mesh.submesh([components[int(np.argmax(sizes))]], only_watertight=False, repair=True)[0]
    return main, int(np.sum(sizes >= speck_fraction * sizes.max()))


def is_closed_manifold(mesh) -> bool:
    """Watertight (every edge in exactly two faces), consistently wound, one component."""
    return bool(len(mesh.faces) >= 4 and mesh.is_watertight and mesh.is_winding_consistent and mesh.body_count == 1)


def decimate(vertices: np.ndarray, faces: np.ndarray, target_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """Quadric decimation to about `target_vertices` vertices (no-op if already at or below)."""
    if len(vertices) <= target_vertices:
        return vertices, faces
    fs = require("fast_simplification", BASE, "surface decimation")
    # A closed genus-0 triangle mesh has F = 2V - 4 faces.
    target_faces = max(2 * target_vertices - 4, 4)
    reduction = float(np.clip(1.0 - target_faces / len(faces), 0.0, 0.999))
    v, f = fs.simplify(vertices.astype(np.float64), faces.astype(np.int64), target_reduction=reduction)
    return np.asarray(v, dtype=np.float64), np.asarray(f, dtype=np.int64)


def drop_duplicate_faces(faces: np.ndarray) -> np.ndarray:
    """Faces (F, 3) without any face whose vertex set occurs more than once (all copies removed)."""
    key = np.sort(faces, axis=1)
    _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return faces[counts[inv.reshape(-1)] == 1]


def _outward(mesh):
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def build_surface(object_points: np.ndarray, config: SurfaceConfig | None = None) -> SurfaceMesh:
    """Closed coarse mesh of a masked object cloud.

    Args:
        object_points: (N, 3) world points, N >= 4, not all coplanar.
        config: SurfaceConfig (defaults: ~500 vertices, alpha grown from the point spacing).
    Returns:
        SurfaceMesh with vertices (V, 3), faces (F, 3), outward winding; `meta` records the alpha
        used, the number of attempts, whether the result is watertight and whether it fell back to
        the convex hull.
    """
    from scipy.spatial import ConvexHull, Delaunay, QhullError

    cfg = config or SurfaceConfig()
    trimesh = require("trimesh", BASE, "alpha-shape surface")
    P = np.asarray(object_points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise InputError(f"build_surface: expected (N, 3) points, got shape {P.shape}")
    P = P[np.all(np.isfinite(P), axis=1)]
    P = np.unique(P, axis=0)
    if len(P) < 4:
        raise InputError(f"build_surface: need at least 4 distinct finite points, got {len(P)}")
    if len(P) > cfg.max_points:
        P = P[np.random.default_rng(cfg.seed).choice(len(P), cfg.max_points, replace=False)]
    try:
        tri = Delaunay(P)
    except QhullError as exc:
        raise InputError(f"build_surface: the points are degenerate (coplanar or collinear): {exc}") from exc

    spacing = median_spacing(P, cfg.spacing_k)
    alpha = cfg.alpha if cfg.alpha_policy == "fixed" else cfg.alpha_factor * spacing
    attempts = 1 if cfg.alpha_policy == "fixed" else cfg.max_attempts
    found = None
    radii = circumradii(P[tri.simplices])
    for attempt in range(1, attempts + 1):
        V, F = alpha_shape(P, alpha, delaunay=tri, radii=radii)
        if len(F) >= 4:
            main, n_big = _main_component(V, F, cfg.speck_fraction)
            if n_big == 1 and is_closed_manifold(main):
                found = main
                break
        alpha *= cfg.alpha_growth
    meta = {"alpha": float(alpha), "attempts": attempt, "spacing": spacing, "n_points": len(P), "fallback": False}
    if found is None:
        if cfg.fallback == "error":
            raise InputError(f"build_surface: no alpha up to {alpha:.4g} gave a watertight surface ({len(P)} points)")
        hull = ConvexHull(P)
        found = trimesh.Trimesh(P, hull.simplices, process=True)
        trimesh.repair.fix_normals(found)
        meta["fallback"] = True
    found.remove_unreferenced_vertices()
    meta["vertices_before_decimation"] = len(found.vertices)
    mesh = None
    # Edge collapse now and then leaves a two-face flap; drop it, and if the result is still not a
    # closed manifold, retry with a slightly different target.
    for target in cfg.target_vertices * np.array([1.0, 1.02, 0.98, 1.04, 0.96]):
        v, f = decimate(np.asarray(found.vertices), np.asarray(found.faces), int(round(target)))
        candidate = trimesh.Trimesh(v, drop_duplicate_faces(f), process=True)
        candidate.remove_unreferenced_vertices()
        if mesh is None or is_closed_manifold(candidate):
            mesh = candidate
        if is_closed_manifold(candidate):
            break
    if not mesh.is_winding_consistent:
        trimesh.repair.fix_winding(mesh)
    mesh = _outward(mesh)
    meta["watertight"] = bool(mesh.is_watertight)
    return SurfaceMesh(
        vertices=np.asarray(mesh.vertices, dtype=np.float64), faces=np.asarray(mesh.faces, dtype=np.int64), meta=meta
    )
