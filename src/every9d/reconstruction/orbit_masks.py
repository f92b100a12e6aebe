"""Object masks without a model (mask_source "orbit"): the object is what the cameras orbit.

A casual object-centric video circles one object on a support (a table, the floor). From the scene's
points and the cameras alone:
1. the look-at point: the least-squares intersection of the cameras' optical axes;
2. the support: the plane with the most points (RANSAC); its points and those beyond it, on the side
   away from the cameras, are not the object;
3. the object: of the points within `radius_fraction` of the cameras' distance to the look-at point,
   the connected component (points closer than a few times their spacing) nearest to it;
4. its mask in each frame: the object's points projected by the frame's camera, splatted, closed and
   filled.
No weights and no GPU: what `every9d init --format video` needs when a clip has no masks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from every9d.errors import InputError
from every9d.geometry import Camera
from every9d.reconstruction.config import OrbitMaskConfig


@dataclass(frozen=True)
class SupportPlane:
    """The plane normal . x = offset the object stands on (the normal towards the cameras), the cameras'
    look-at point `target`, and `reach`: the cameras' median distance to it (the scene's scale)."""

    normal: np.ndarray
    offset: float
    target: np.ndarray
    reach: float


def look_at_point(centers: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """The point nearest to every ray (centre + s * direction) in the least-squares sense: the solution of
    sum_i (I - d_i d_i^T) p = sum_i (I - d_i d_i^T) c_i. InputError when the rays are (nearly) parallel."""
    c = np.asarray(centers, np.float64).reshape(-1, 3)
    d = np.asarray(directions, np.float64).reshape(-1, 3)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    P = np.eye(3)[None] - d[:, :, None] * d[:, None, :]  # (F, 3, 3) projections orthogonal to each ray
    A, b = P.sum(axis=0), np.einsum("fij,fj->i", P, c)
    if np.linalg.cond(A) > 1e8:
        raise InputError("orbit masks: the cameras' optical axes are parallel (no orbit to find the object in)")
    return np.linalg.solve(A, b)


def support_plane(
    points: np.ndarray, threshold: float, iterations: int = 256, seed: int = 0
) -> tuple[np.ndarray, float, np.ndarray]:
    """(unit normal n, offset o, inlier mask) of the plane n . x = o with the most points within
    `threshold` (RANSAC on point triples, refined by least squares on the inliers)."""
    P = np.asarray(points, np.float64)
    if len(P) < 3:
        raise InputError(f"orbit masks: need at least 3 scene points for a support plane, got {len(P)}")
    rng = np.random.default_rng(seed)
    best, best_n, best_o = -1, np.array([0.0, 0.0, 1.0]), 0.0
    for _ in range(iterations):
        a, b, c = P[rng.choice(len(P), 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n)
        if norm < 1e-12:
            continue
        n /= norm
        count = int((np.abs(P @ n - n @ a) < threshold).sum())
        if count > best:
            best, best_n, best_o = count, n, float(n @ a)
    inl = np.abs(P @ best_n - best_o) < threshold
    if inl.sum() >= 3:  # refine: the best-fitting plane through the inliers
        Q = P[inl]
        mu = Q.mean(axis=0)
        n = np.linalg.svd(Q - mu, full_matrices=False)[2][-1]
        best_n, best_o = n, float(n @ mu)
        inl = np.abs(P @ best_n - best_o) < threshold
    return best_n, best_o, inl


def _components(points: np.ndarray, eps: float) -> np.ndarray:
    """Labels of the connected components of the graph joining points closer than eps."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    pairs = cKDTree(points).query_pairs(eps, output_type="ndarray")
    n = len(points)
    graph = (
        coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
        if len(pairs)
        else coo_matrix((n, n))
    )
    return connected_components(graph, directed=False)[1]


def orbit_object(points: np.ndarray, cameras: list[Camera], config: OrbitMaskConfig = OrbitMaskConfig()) -> np.ndarray:
    """(N,) bool: the scene points that are the orbited object (module doc, steps 1-3)."""
    from scipy.spatial import cKDTree

    P = np.asarray(points, np.float64)
    support = orbit_support(P, cameras, config)
    n, o, target, reach = support.normal, support.offset, support.target, support.reach
    keep = np.linalg.norm(P - target, axis=1) < config.radius_fraction * reach
    plane = np.abs(P[keep] @ n - o) < config.plane_fraction * reach
    above = P[keep] @ n - o > config.plane_fraction * reach  # off the support, on the cameras' side
    cand = np.flatnonzero(keep)[above & ~plane]
    if len(cand) < 10:
        raise InputError("orbit masks: nothing stands on the support plane near the look-at point")
    spacing = float(np.median(cKDTree(P[cand]).query(P[cand], k=2)[0][:, 1]))
    labels = _components(P[cand], config.cluster_spacing * spacing)
    # the largest component that comes near the look-at point (the object, not clutter at the edge)
    dist = np.linalg.norm(P[cand] - target, axis=1)
    near = {int(k) for k in np.unique(labels) if dist[labels == k].min() < config.core_fraction * reach}
    pool = near or {int(labels[int(np.argmin(dist))])}
    best = max(pool, key=lambda k: int((labels == k).sum()))
    out = np.zeros(len(P), dtype=bool)
    out[cand[labels == best]] = True
    return out


def orbit_support(
    points: np.ndarray, cameras: list[Camera], config: OrbitMaskConfig = OrbitMaskConfig()
) -> SupportPlane:
    """The cameras' look-at point and the support plane of the scene points near it (module doc, steps 1-2)."""
    P = np.asarray(points, np.float64)
    if len(cameras) < 3:
        raise InputError(f"orbit masks: need at least 3 cameras around the object, got {len(cameras)}")
    centers = np.stack([c.center for c in cameras])
    axes = np.stack([c.cam_from_world.R[2] for c in cameras])  # the optical axis (+z of the camera) in the world
    target = look_at_point(centers, axes)
    reach = float(np.median(np.linalg.norm(centers - target, axis=1)))
    keep = np.linalg.norm(P - target, axis=1) < config.radius_fraction * reach
    if keep.sum() < 10:
        raise InputError(f"orbit masks: only {int(keep.sum())} scene points near the cameras' look-at point")
    n, o, _ = support_plane(P[keep], config.plane_fraction * reach, config.ransac_iterations, config.seed)
    if float(np.median(centers @ n)) < o:  # the normal towards the cameras
        n, o = -n, -o
    return SupportPlane(n, float(o), target, reach)


def project_masks(
    object_points: np.ndarray,
    cameras: list[Camera],
    sizes: list[tuple[int, int]],
    config: OrbitMaskConfig = OrbitMaskConfig(),
) -> list[np.ndarray]:
    """(H, W) float32 masks in {0, 1}: the object's points projected by each camera (frames of size (H, W)),
    splatted with disks as large as the points' spacing there, then closed and filled (step 4)."""
    from scipy import ndimage
    from scipy.spatial import cKDTree

    X = np.asarray(object_points, np.float64)
    spacing = float(np.median(cKDTree(X).query(X, k=2)[0][:, 1])) if len(X) > 1 else 0.0
    out = []
    for cam, (H, W) in zip(cameras, sizes):
        T = cam.cam_from_world
        Xc = X @ T.R.T + T.t
        front = Xc[:, 2] > 1e-6
        uv = (Xc[front] @ cam.K.T)[:, :2] / Xc[front, 2:3] * np.array([W / cam.width, H / cam.height])
        mask = np.zeros((H, W), dtype=bool)
        ok = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
        px = np.floor(uv[ok]).astype(int)
        mask[px[:, 1], px[:, 0]] = True
        f = float(cam.K[0, 0]) * W / cam.width
        z = float(np.median(Xc[front, 2])) if front.any() else 1.0
        r = int(np.clip(round(config.splat * spacing * f / z), 1, max(1, min(H, W) // 8)))
        disk = np.hypot(*np.mgrid[-r : r + 1, -r : r + 1]) <= r
        mask = ndimage.binary_dilation(mask, structure=disk)
        mask = ndimage.binary_closing(mask, structure=disk, iterations=2)
        mask = ndimage.binary_fill_holes(mask)
        out.append(mask.astype(np.float32))
    return out
