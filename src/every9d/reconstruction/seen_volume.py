"""Which places a video's cameras saw: the seen volume of one reconstruction.

A place is *seen* when some camera looked at it and either saw through it (it lies in front of the
observed object surface along that camera's ray, or the ray misses the object: free space) or saw the
surface at it (within `tolerance` of the observed depth). A place behind the observed surface in every
view (inside the object, under it on the table, the far side a camera orbit never faced) is *unseen*:
the video says nothing about whether surface is there. Alignment uses this so that a part one video
never saw costs nothing for being absent from it (`alignment.AlignConfig.visibility`).

The observed surface is the masked object cloud, z-buffered per camera at a reduced resolution (each
point splatted into its pixel, holes closed by a 3 x 3 minimum), so the volume needs only what the
reconstruction keeps: cameras and the masked cloud.
"""

from __future__ import annotations

import numpy as np


def seen_volume(
    cameras,
    object_points: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    resolution: int = 32,
    tolerance: float = 0.03,
    buffer_px: int = 48,
) -> np.ndarray:
    """(G, G, G) bool, indexed [ix, iy, iz] over the nodes of np.linspace(lo[a], hi[a], G) per axis:
    True where some camera saw the node (free space in front of the observed cloud, or the cloud itself
    within `tolerance`, a fraction of the box's diagonal). `buffer_px`: the z-buffer's longer side."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    axes = [np.linspace(lo[a], hi[a], resolution) for a in range(3)]
    X, Y, Z = np.meshgrid(*axes, indexing="ij")
    nodes = np.stack([X, Y, Z], -1).reshape(-1, 3)
    P = np.asarray(object_points, np.float64).reshape(-1, 3)
    tol = float(tolerance) * float(np.linalg.norm(hi - lo))
    seen = np.zeros(len(nodes), dtype=bool)
    for cam in cameras:
        f = buffer_px / max(cam.width, cam.height)
        w, h = max(1, round(cam.width * f)), max(1, round(cam.height * f))
        zbuf = _zbuffer(cam, P, f, w, h)
        uv, z = cam.project(nodes)
        px = np.floor(uv * f).astype(np.int64)
        inside = (z > 0) & (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
        idx = np.flatnonzero(inside & ~seen)
        if len(idx):
            d = zbuf[px[idx, 1], px[idx, 0]]
            seen[idx[z[idx] <= d + tol]] = True
    return seen.reshape(resolution, resolution, resolution)


def _zbuffer(cam, P: np.ndarray, f: float, w: int, h: int) -> np.ndarray:
    """(h, w) nearest depth of the points per pixel (inf where none), holes closed by a 3 x 3 minimum."""
    zbuf = np.full((h, w), np.inf)
    if len(P):
        uv, z = cam.project(P)
        px = np.floor(uv * f).astype(np.int64)
        ok = (z > 0) & (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
        np.minimum.at(zbuf, (px[ok, 1], px[ok, 0]), z[ok])
    pad = np.pad(zbuf, 1, constant_values=np.inf)
    shifted = [pad[1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w] for dy in (-1, 0, 1) for dx in (-1, 0, 1)]
    closed = np.min(shifted, axis=0)
    # close only holes (a pixel with no point but points around it), never push the silhouette outwards
    # by more than the one pixel the 3 x 3 neighbourhood reaches
    return np.where(np.isfinite(zbuf), zbuf, closed)
