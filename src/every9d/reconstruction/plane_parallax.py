"""Silhouettes from the support plane's parallax, and the visual hull they carve (mask_source "orbit" on SfM).

SfM on a small clip leaves few points on the object (they sit where the texture is: the table), so the
orbit's points alone make poor masks and no surface. What SfM does give is the cameras and the support
plane, and that is enough to tell what stands on the plane:
1. a pixel of frame k is carried along its ray to the plane and into a neighbouring frame j. Where the
   pixel shows the plane, frame j shows the same spot of it (the same colour); where it shows something
   standing on the plane, frame j shows the plane behind it from elsewhere. The residual is the
   `parallax_agree`-th smallest over the neighbours on both sides (a plane pixel the object hides in one
   neighbour is seen in others; an object pixel may meet a look-alike part of itself in one),
   box-smoothed. Above `parallax_threshold` and above `parallax_contrast` times the frame's median residual
   (the plane's own level, which grows with its texture's contrast), the pixel is off the plane. Only pixels whose plane
   point lies within `parallax_near` camera distances of the look-at point count: the table far away, seen
   at grazing angles, differs between frames by resampling alone;
2. the off-plane component at the look-at point's image, filled, is the object's silhouette;
   then, `refine_rounds` times, its colours against the rest of the frames' (`colour_refined`): the object
   keeps its colours from frame to frame, so a colour histogram of the silhouettes' cores over the whole
   video, against one of what lies well outside them, says of each pixel near a silhouette whether it is
   the object. That recovers what the parallax cannot see (a uniform face whose neighbours show the same
   colour, the top of a tall object whose plane point lies far away) and drops the table that shading or
   a coarse plane made look off it;
3. the visual hull: voxels of a cube about the look-at point, on the cameras' side of the plane and in view
   of at least half the frames, kept where they fall inside the silhouette in at least `hull_fraction` of
   the frames they project into, then the connected part nearest the look-at point; a second, finer grid
   over that part's box. Its surface voxels are dense object points, each coloured from the
   frame whose camera is nearest to it. The silhouettes stay the masks (multi-view masking then keeps the
   hull points most of them agree on).
No weights, no GPU: what a folder of phone clips needs when it has neither masks nor depth.
"""

from __future__ import annotations

import numpy as np

from every9d.errors import InputError
from every9d.geometry import Camera
from every9d.reconstruction.config import OrbitMaskConfig
from every9d.reconstruction.orbit_masks import SupportPlane


def _pixel_rays(cam: Camera, H: int, W: int) -> np.ndarray:
    """(H * W, 3) world directions of the pixel centres of an (H, W) image of `cam` (its K for width x height)."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64) + 0.5
    uv1 = np.stack([u.ravel() * cam.width / W, v.ravel() * cam.height / H, np.ones(H * W)], axis=1)
    return (uv1 @ np.linalg.inv(cam.K).T) @ cam.cam_from_world.R  # cam -> world: R^T d, row form


def _project(cam: Camera, X: np.ndarray, H: int, W: int) -> tuple[np.ndarray, np.ndarray]:
    """(uv (N, 2) in the (H, W) image's pixels, in front and inside (N,) bool)."""
    T = cam.cam_from_world
    Xc = X @ T.R.T + T.t
    z = Xc[:, 2]
    safe = np.where(z > 1e-9, z, 1.0)
    uv = (Xc @ cam.K.T)[:, :2] / safe[:, None] * np.array([W / cam.width, H / cam.height])
    ok = (z > 1e-9) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    return uv, ok


def _bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(N, C) colours of `image` (H, W, C) at pixel coordinates uv (pixel centres at +0.5)."""
    from scipy import ndimage

    rows, cols = uv[:, 1] - 0.5, uv[:, 0] - 0.5
    return np.stack(
        [ndimage.map_coordinates(image[..., c], [rows, cols], order=1, mode="nearest") for c in range(image.shape[2])],
        axis=1,
    )


def plane_residual(
    images: list[np.ndarray],
    cameras: list[Camera],
    k: int,
    plane: SupportPlane,
    offsets,
    near: float = 1.0,
    agree: int = 1,
) -> np.ndarray:
    """(H, W) float32: frame k's `agree`-th smallest colour difference (sum of |dRGB|, RGB in [0, 1]) to the
    frames k + d (d in `offsets`, those that exist) after carrying each pixel through the support plane
    (module step 1: a pixel is plane where `agree` neighbours see the same colour there);
    0 where no neighbour sees the pixel's plane point, where its ray misses the plane, and where that point
    lies farther than `near` times the cameras' distance from the look-at point's foot on the plane."""
    img = images[k]
    H, W = img.shape[:2]
    cam = cameras[k]
    d = _pixel_rays(cam, H, W)
    c = cam.center
    denom = d @ plane.normal
    s = (plane.offset - plane.normal @ c) / np.where(np.abs(denom) > 1e-12, denom, np.nan)
    X = c + np.nan_to_num(s, nan=0.0)[:, None] * d
    hits = np.isfinite(s) & (s > 0)
    residuals = []
    for off in offsets:
        j = k + int(off)
        if not 0 <= j < len(images):
            continue
        other = images[j]
        uv, ok = _project(cameras[j], X, other.shape[0], other.shape[1])
        ok &= hits
        if not ok.any():
            continue
        r = np.full(H * W, np.inf)
        r[ok] = np.abs(_bilinear(other, uv[ok]) - img.reshape(-1, img.shape[2])[ok]).sum(axis=1)
        residuals.append(r)
    if not residuals:
        return np.zeros((H, W), np.float32)
    ranked = np.sort(np.stack(residuals), axis=0)
    best = ranked[min(agree, len(ranked)) - 1]
    # where no neighbour sees the plane point, or it lies farther than `near` from the look-at point's foot
    # (the table far away, seen at grazing angles, where resampling alone differs), nothing is claimed
    foot = plane.target - (plane.normal @ plane.target - plane.offset) * plane.normal
    far = ~hits | (np.linalg.norm(X - foot, axis=1) > near * plane.reach)
    best[~np.isfinite(best) | far] = 0.0
    return best.reshape(H, W).astype(np.float32)


def parallax_silhouettes(
    images: list[np.ndarray], cameras: list[Camera], plane: SupportPlane, config: OrbitMaskConfig = OrbitMaskConfig()
) -> list[np.ndarray]:
    """(H, W) float32 masks in {0, 1} (module steps 1-2), one per frame (`images` in video order, uint8 RGB).
    A frame where nothing off the plane is found gets an empty mask."""
    from scipy import ndimage

    rgb = [np.asarray(im, np.float32)[..., :3] / 255.0 for im in images]
    offsets = [o for d in config.parallax_neighbours for o in (-d, d)]
    out = []
    for k, cam in enumerate(cameras):
        H, W = rgb[k].shape[:2]
        residual = plane_residual(rgb, cameras, k, plane, offsets, config.parallax_near, config.parallax_agree)
        r = ndimage.uniform_filter(residual, config.parallax_smooth)
        # the plane's own residual (resampling, shading) grows with its texture's contrast: most of the
        # near field is plane, so its median sets the level the object must stand out from
        claimed = residual > 0
        level = float(np.median(r[claimed])) if claimed.any() else 0.0
        off = ndimage.binary_opening(r > max(config.parallax_threshold, config.parallax_contrast * level))
        labels, n = ndimage.label(off)
        mask = np.zeros((H, W), bool)
        if n:
            uv, _ = _project(cam, plane.target[None], H, W)
            ys, xs = np.nonzero(labels)
            nearest = int(np.argmin(np.hypot(xs + 0.5 - uv[0, 0], ys + 0.5 - uv[0, 1])))
            mask = ndimage.binary_fill_holes(labels == labels[ys[nearest], xs[nearest]])
        out.append(mask.astype(np.float32))
    for _ in range(config.refine_rounds):
        out = colour_refined(images, out, config)
    return out


# colour_refined's pixel sizes at a 192-pixel frame side (the demo's frames), scaled with the frame
_CORE_PX, _CLEAR_PX, _SMOOTH_PX, _REF_SIDE = 2, 6, 3, 192.0


def _px(n: int, shape) -> int:
    return max(1, int(round(n * min(shape[:2]) / _REF_SIDE)))


def _colour_bins(image: np.ndarray, bins: int) -> np.ndarray:
    """(H, W) int: the joint RGB histogram bin of each pixel, `bins` per channel."""
    q = np.asarray(image)[..., :3].astype(np.int32) * bins // 256
    return (q[..., 0] * bins + q[..., 1]) * bins + q[..., 2]


def colour_refined(
    images: list[np.ndarray], masks: list[np.ndarray], config: OrbitMaskConfig = OrbitMaskConfig()
) -> list[np.ndarray]:
    """(H, W) float32 masks in {0, 1}: one round of module step 2's colour refinement of `masks` (one per
    frame of `images`, uint8 RGB). The object's colours are those of the masks' cores (eroded), the
    background's those of what lies well outside them (dilated), each a histogram pooled over every frame,
    so one frame's miss is outvoted by the others. A pixel is the object where its colour's share of the
    object histogram exceeds its share of the background's (after a small box filter), within
    `refine_grow` times the square root of the mask's area of the mask; the parts that overlap the mask's
    core are kept, filled. An empty mask stays empty."""
    from scipy import ndimage

    bins = config.refine_bins
    n = bins**3
    fg, bg = np.zeros(n), np.zeros(n)
    cores = []  # kept (1 byte a pixel); the bins are computed again below rather than held for every frame
    for im, m in zip(images, masks):
        ix = _colour_bins(im, bins)
        m = np.asarray(m) > 0.5
        core = ndimage.binary_erosion(m, iterations=_px(_CORE_PX, m.shape)) if m.any() else m
        cores.append(core)
        if m.any():
            fg += np.bincount(ix[core], minlength=n)
            bg += np.bincount(ix[~ndimage.binary_dilation(m, iterations=_px(_CLEAR_PX, m.shape))], minlength=n)
    if fg.sum() == 0 or bg.sum() == 0:
        return [(np.asarray(m) > 0.5).astype(np.float32) for m in masks]
    # a half-bin blur: neighbouring shades of one colour are one colour, without merging the object's into the table's
    fg = ndimage.gaussian_filter(fg.reshape(bins, bins, bins), 0.5).ravel() / fg.sum()
    bg = ndimage.gaussian_filter(bg.reshape(bins, bins, bins), 0.5).ravel() / bg.sum()
    share = fg / np.maximum(fg + bg, 1e-12)
    out = []
    for im, core, m in zip(images, cores, masks):
        m = np.asarray(m) > 0.5
        if not m.any():
            out.append(m.astype(np.float32))
            continue
        p = ndimage.uniform_filter(share[_colour_bins(im, bins)], _px(_SMOOTH_PX, m.shape))
        near = ndimage.binary_dilation(m, iterations=max(1, int(config.refine_grow * np.sqrt(m.sum()))))
        obj = ndimage.binary_opening((p > 0.5) & near)
        labels, k = ndimage.label(obj)
        if k:
            hits = np.bincount(labels[core], minlength=k + 1)
            hits[0] = 0
            # the parts the mask's core vouches for; a sliver it barely touches is the table's look-alike
            obj = (hits > 0.1 * max(1, hits.max()))[labels]
        out.append(ndimage.binary_fill_holes(obj).astype(np.float32))
    return out


def _carve(
    masks: list[np.ndarray],
    cameras: list[Camera],
    lo: np.ndarray,
    hi: np.ndarray,
    n: int,
    plane: SupportPlane,
    fraction: float,
) -> tuple[np.ndarray, np.ndarray]:
    """(kept (n, n, n) bool, voxel centres (n, n, n, 3)) of the grid over the box [lo, hi]."""
    axes = [np.linspace(lo[i], hi[i], n) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    X = grid.reshape(-1, 3)
    above = X @ plane.normal - plane.offset > 0
    seen = np.zeros(len(X), np.int32)
    inside = np.zeros(len(X), np.int32)
    for mask, cam in zip(masks, cameras):
        H, W = mask.shape
        uv, ok = _project(cam, X, H, W)
        px = np.floor(uv[ok]).astype(int)
        seen[ok] += 1
        inside[np.flatnonzero(ok)[mask[px[:, 1], px[:, 0]] > 0.5]] += 1
    # the orbited object is in view of most frames; a voxel only a few frames see is not it
    kept = above & (seen >= max(3, len(masks) // 2)) & (inside >= fraction * np.maximum(seen, 1))
    return _nearest_component(kept.reshape(n, n, n), grid, plane.target), grid


def _nearest_component(kept: np.ndarray, grid: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The connected part of `kept` (26-connected voxels) that comes nearest to `target`: the object, one piece."""
    from scipy import ndimage

    labels, n = ndimage.label(kept, structure=np.ones((3, 3, 3), bool))
    if n <= 1:
        return kept
    idx = np.argwhere(kept)
    dist = np.linalg.norm(grid[tuple(idx.T)] - target, axis=1)
    nearest = labels[tuple(idx[int(np.argmin(dist))])]
    return labels == nearest


def visual_hull(
    masks: list[np.ndarray],
    cameras: list[Camera],
    images: list[np.ndarray],
    plane: SupportPlane,
    config: OrbitMaskConfig = OrbitMaskConfig(),
) -> tuple[np.ndarray, np.ndarray]:
    """((M, 3) surface points of the silhouettes' visual hull, (M, 3) uint8 colours) (module step 3).
    InputError when the silhouettes agree on nothing."""
    from scipy import ndimage

    half = config.radius_fraction * plane.reach
    lo, hi = plane.target - half, plane.target + half
    kept, grid = _carve(masks, cameras, lo, hi, config.hull_resolution, plane, config.hull_fraction)
    if not kept.any():
        raise InputError("orbit masks: the frames' silhouettes share no volume above the support plane")
    idx = np.argwhere(kept)
    step = (hi - lo) / (config.hull_resolution - 1)
    lo2 = grid[tuple(idx.min(0))] - step
    hi2 = grid[tuple(idx.max(0))] + step
    kept, grid = _carve(masks, cameras, lo2, hi2, config.hull_resolution, plane, config.hull_fraction)
    if not kept.any():
        raise InputError("orbit masks: the frames' silhouettes share no volume above the support plane")
    surface = kept & ~ndimage.binary_erosion(kept)
    X = grid[surface]
    centres = np.stack([c.center for c in cameras])
    nearest = np.argmin(((X[:, None, :] - centres[None]) ** 2).sum(-1), axis=1)
    colours = np.zeros((len(X), 3), np.uint8)
    for k in np.unique(nearest):
        sel = nearest == k
        im = np.asarray(images[int(k)])[..., :3]
        uv, ok = _project(cameras[int(k)], X[sel], im.shape[0], im.shape[1])
        px = np.clip(np.floor(uv).astype(int), 0, [im.shape[1] - 1, im.shape[0] - 1])
        colours[sel] = im[px[:, 1], px[:, 0]]
    return X, colours
