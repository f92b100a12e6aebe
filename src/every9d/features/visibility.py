"""Which mesh vertices a camera sees: a z-buffer of the mesh rasterised in numpy.

The depth buffer is rendered at a reduced resolution (the camera scaled so its longer side is `size`
pixels). Pixel (x, y) samples the image point (x + 0.5, y + 0.5) (every9d's pixel convention);
depth is the camera z (OpenCV, +z forward), interpolated perspective-correctly (1/z is linear in the
image). Triangles with a corner behind the near plane are skipped: object-centric cameras look at the
object from outside, so this only drops triangles the camera could not see whole anyway.
A vertex is visible if it is in front of the camera, projects inside the image and, at one of the
2x2 buffer pixels around its projection, its depth is <= z-buffer + eps or the nearest triangle is
one of its own (see `visible_vertices`).
"""

from __future__ import annotations

import numpy as np

from every9d.errors import InputError
from every9d.geometry import Camera

_CHUNK = 2_000_000  # candidate pixels rasterised at once (bounds the memory to ~100 MB)


def _check_mesh(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise InputError(f"visibility: vertices must be (V, 3), got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise InputError(f"visibility: faces must be (F, 3), got {faces.shape}")
    if len(faces) and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise InputError(
            f"visibility: face indices must lie in [0, {len(vertices)}), got [{faces.min()}, {faces.max()}]"
        )
    return vertices, faces


def buffer_scale(camera: Camera, size: int) -> float:
    """Factor from full-image pixels to z-buffer pixels."""
    return float(size) / max(camera.width, camera.height)


def rasterize_depth(
    uv: np.ndarray,
    z: np.ndarray,
    faces: np.ndarray,
    width: int,
    height: int,
    near: float = 1e-6,
    return_faces: bool = False,
):
    """Z-buffer of triangles given projected vertices.

    Args:
        uv: (V, 2) vertex positions in buffer pixels; z: (V,) camera depths.
        faces: (F, 3) vertex indices; width, height: buffer size.
        near: triangles with a corner at z <= near are skipped.
    Returns:
        (height, width) float64 nearest depth per pixel, +inf where no triangle covers the pixel centre;
        with return_faces also (height, width) int64 index of that nearest triangle (-1 = empty).
    """
    zbuf = np.full(height * width, np.inf)
    fbuf = np.full(height * width, -1, dtype=np.int64)
    if len(faces) == 0:
        return (
            (zbuf.reshape(height, width), fbuf.reshape(height, width)) if return_faces else zbuf.reshape(height, width)
        )
    P = uv[faces]  # (F, 3, 2)
    Z = z[faces]  # (F, 3)
    with np.errstate(invalid="ignore"):
        area = (P[:, 1, 0] - P[:, 0, 0]) * (P[:, 2, 1] - P[:, 0, 1]) - (P[:, 1, 1] - P[:, 0, 1]) * (
            P[:, 2, 0] - P[:, 0, 0]
        )
    ok = np.all(Z > near, axis=1) & np.all(np.isfinite(P), axis=(1, 2)) & (np.abs(area) > 1e-12)
    x0 = np.clip(np.ceil(P[..., 0].min(1) - 0.5), 0, width).astype(np.int64)
    x1 = np.clip(np.floor(P[..., 0].max(1) - 0.5), -1, width - 1).astype(np.int64)
    y0 = np.clip(np.ceil(P[..., 1].min(1) - 0.5), 0, height).astype(np.int64)
    y1 = np.clip(np.floor(P[..., 1].max(1) - 0.5), -1, height - 1).astype(np.int64)
    bw, bh = x1 - x0 + 1, y1 - y0 + 1
    ok &= (bw > 0) & (bh > 0)
    ids = np.flatnonzero(ok)
    ends = np.cumsum((bw * bh)[ids])
    start = 0
    while start < len(ids):  # chunks of at most ~_CHUNK candidate pixels (at least one triangle)
        done = ends[start - 1] if start else 0
        stop = max(start + 1, int(np.searchsorted(ends, done + _CHUNK, side="right")))
        sel = ids[start:stop]
        start = stop
        cnt = (bw * bh)[sel]
        t = np.repeat(np.arange(len(sel)), cnt)
        local = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        w_t = bw[sel][t]
        px = x0[sel][t] + local % w_t
        py = y0[sel][t] + local // w_t
        cx, cy = px + 0.5, py + 0.5
        p = P[sel][t]
        a = area[sel][t]
        # Barycentric weights from edge functions (sign-agnostic: divide by the signed area).
        l0 = ((p[:, 1, 0] - cx) * (p[:, 2, 1] - cy) - (p[:, 1, 1] - cy) * (p[:, 2, 0] - cx)) / a
        l1 = ((p[:, 2, 0] - cx) * (p[:, 0, 1] - cy) - (p[:, 2, 1] - cy) * (p[:, 0, 0] - cx)) / a
        l2 = 1.0 - l0 - l1
        inside = (l0 >= -1e-9) & (l1 >= -1e-9) & (l2 >= -1e-9)
        zt = Z[sel][t]
        inv_z = l0 / zt[:, 0] + l1 / zt[:, 1] + l2 / zt[:, 2]
        inside &= inv_z > 0
        pix, depth = (py * width + px)[inside], 1.0 / inv_z[inside]
        np.minimum.at(zbuf, pix, depth)
        if return_faces:
            win = depth <= zbuf[pix]
            fbuf[pix[win]] = sel[t[inside][win]]
    if return_faces:
        return zbuf.reshape(height, width), fbuf.reshape(height, width)
    return zbuf.reshape(height, width)


def render_depth(camera: Camera, vertices: np.ndarray, faces: np.ndarray, size: int, return_faces: bool = False):
    """Z-buffer of the mesh seen by `camera` at reduced resolution.

    Returns:
        depth (h, w) float64 (+inf = empty) with max(h, w) ~= size, [face ids (h, w) int64 (-1 = empty)],
        and the scale from image to buffer pixels.
    """
    vertices, faces = _check_mesh(vertices, faces)
    s = buffer_scale(camera, size)
    w, h = max(1, round(camera.width * s)), max(1, round(camera.height * s))
    uv, z = camera.project(vertices)
    out = rasterize_depth(uv * s, z, faces, w, h, return_faces=return_faces)
    return (*out, s) if return_faces else (out, s)


def visible_vertices(
    camera: Camera, vertices: np.ndarray, faces: np.ndarray, size: int = 192, eps: float = 0.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Visibility of every vertex from `camera` by a z-buffer test.

    The vertex is tested against the 2x2 buffer pixels whose centres surround its projection (its
    bilinear footprint); it is visible if it is in front of the camera, inside the image, and in at
    least one of them either nothing is nearer than its depth - eps, or the nearest triangle is one
    of its own (so a vertex on a silhouette, seen only at a grazing angle, is not hidden by its own
    triangles).

    Args:
        camera: the view; vertices (V, 3) world; faces (F, 3); size: z-buffer's longer side in pixels;
        eps: depth tolerance in world units.
    Returns:
        visible (V,) bool, uv (V, 2) full-image pixel coordinates, z (V,) camera depths.
    """
    vertices, faces = _check_mesh(vertices, faces)
    zbuf, fbuf, s = render_depth(camera, vertices, faces, size, return_faces=True)
    uv, z = camera.project(vertices)
    h, w = zbuf.shape
    inside = (z > 1e-6) & camera.in_image(uv)
    zp = np.pad(zbuf, 1, constant_values=np.inf)
    fp = np.pad(fbuf, 1, constant_values=-1)
    x0 = np.clip(np.floor(np.nan_to_num(uv[:, 0]) * s - 0.5).astype(np.int64), -1, w - 1) + 1
    y0 = np.clip(np.floor(np.nan_to_num(uv[:, 1]) * s - 0.5).astype(np.int64), -1, h - 1) + 1
    ids = np.arange(len(vertices))
    seen = np.zeros(len(vertices), bool)
    for dy in (0, 1):
        for dx in (0, 1):
            zn = zp[y0 + dy, x0 + dx]
            fn = fp[y0 + dy, x0 + dx]
            own = (fn >= 0) & np.any(faces[np.maximum(fn, 0)] == ids[:, None], axis=1) if len(faces) else False
            seen |= (z <= zn + eps) | own
    return inside & seen, uv, z
