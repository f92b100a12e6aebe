"""Multi-view masking of a point cloud, statistical outlier removal, voxel downsampling, unprojection.

Multi-view masking follows UOP3D (Sommer et al. 2024): a point belongs to the object if it falls
inside the object mask in enough of the views it is seen in. UOP3D divides the mask votes by the
number of frames; here the denominator is the number of frames the point *projects into* (in front of
the camera and inside the image), so points near the image border are not penalised for leaving the
frame. All functions are pure (numpy in, numpy out).
"""

from __future__ import annotations

from collections.abc import Sequence as Seq

import numpy as np

from every9d.errors import InputError
from every9d.geometry import Camera


def _check_points(points: np.ndarray, what: str) -> np.ndarray:
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise InputError(f"{what}: expected (N, 3) points, got shape {P.shape}")
    return P


def sample_mask(mask: np.ndarray, camera: Camera, uv: np.ndarray) -> np.ndarray:
    """Mask values (N,) at pixel coordinates uv (N, 2) of `camera`, nearest pixel.

    The mask (h, w) may have another resolution than the camera image (W, H); coordinates are scaled.
    Pixel (0, 0) covers [0, 1) x [0, 1) (every9d convention), hence floor. Outside the image: 0.
    """
    h, w = mask.shape[:2]
    x = np.floor(uv[:, 0] * (w / camera.width)).astype(np.int64)
    y = np.floor(uv[:, 1] * (h / camera.height)).astype(np.int64)
    ok = (x >= 0) & (x < w) & (y >= 0) & (y < h)
    out = np.zeros(len(uv), dtype=np.float64)
    out[ok] = mask[y[ok], x[ok]]
    return out


def multiview_votes(
    points: np.ndarray,
    cameras: Seq[Camera],
    masks: Seq[np.ndarray],
    threshold: float = 0.5,
) -> tuple[np.ndarray, np.ndarray]:
    """Count, per point, the views it projects into and the views whose mask contains it.

    Args:
        points: (N, 3) world points.
        cameras: F cameras; masks: F arrays (h, w) of object probability in [0, 1].
        threshold: a pixel is object where mask > threshold.
    Returns:
        (inside (N,) int, visible (N,) int): inside <= visible.
    """
    P = _check_points(points, "multi-view masking")
    if len(cameras) != len(masks):
        raise InputError(f"multi-view masking: {len(cameras)} cameras but {len(masks)} masks")
    inside = np.zeros(len(P), dtype=np.int64)
    visible = np.zeros(len(P), dtype=np.int64)
    for cam, mask in zip(cameras, masks):
        uv, z = cam.project(P)
        vis = (z > 0) & cam.in_image(np.nan_to_num(uv, nan=-1.0))
        visible += vis
        vals = np.zeros(len(P))
        vals[vis] = sample_mask(np.asarray(mask), cam, uv[vis])
        inside += vis & (vals > threshold)
    return inside, visible


def multiview_mask(
    points: np.ndarray,
    cameras: Seq[Camera],
    masks: Seq[np.ndarray],
    fraction: float = 0.6,
    threshold: float = 0.5,
    min_views: int = 1,
) -> np.ndarray:
    """Boolean keep-mask (N,): inside the mask in >= `fraction` of the >= `min_views` views it projects into."""
    inside, visible = multiview_votes(points, cameras, masks, threshold)
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = np.where(visible > 0, inside / np.maximum(visible, 1), 0.0)
    return (visible >= max(min_views, 1)) & (frac >= fraction - 1e-12)


def statistical_outlier_mask(points: np.ndarray, k: int = 16, std_ratio: float = 2.0) -> np.ndarray:
    """Keep-mask (N,): a point is an outlier if its mean distance to its k nearest neighbours exceeds
    mean + std_ratio * std of that statistic over the cloud (as Open3D's remove_statistical_outlier)."""
    from scipy.spatial import cKDTree

    P = _check_points(points, "outlier removal")
    n = len(P)
    if n <= k + 1:
        return np.ones(n, dtype=bool)
    d, _ = cKDTree(P).query(P, k=k + 1)  # the first neighbour is the point itself
    mean_d = d[:, 1:].mean(axis=1)
    return mean_d <= mean_d.mean() + std_ratio * mean_d.std()


def voxel_downsample(
    points: np.ndarray, voxel: float, colors: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray | None]:
    """Centroid (and mean colour) of the points in each occupied voxel of side `voxel`.

    Returns (M, 3) points and (M, 3) uint8 colours (or None), in order of first voxel index.
    """
    P = _check_points(points, "voxel downsampling")
    if voxel <= 0 or not np.isfinite(voxel):
        raise InputError(f"voxel downsampling: voxel size must be positive, got {voxel}")
    if len(P) == 0:
        return P.copy(), None if colors is None else np.zeros((0, 3), np.uint8)
    keys = np.floor((P - P.min(axis=0)) / voxel).astype(np.int64)
    _, inv, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    out = np.zeros((len(counts), 3))
    np.add.at(out, inv, P)
    out /= counts[:, None]
    col = None
    if colors is not None:
        c = np.zeros((len(counts), 3))
        np.add.at(c, inv, np.asarray(colors, dtype=np.float64))
        col = np.clip(np.round(c / counts[:, None]), 0, 255).astype(np.uint8)
    return out, col


def robust_diagonal(points: np.ndarray, quantile: float = 0.02) -> float:
    """Diagonal of the [q, 1-q] per-axis range of the points (a size that ignores a few outliers)."""
    P = _check_points(points, "robust diagonal")
    if len(P) == 0:
        return 0.0
    lo, hi = np.quantile(P, [quantile, 1 - quantile], axis=0)
    return float(np.linalg.norm(hi - lo))


def pixel_grid(width: int, height: int, stride: int) -> np.ndarray:
    """Pixel-centre coordinates (N, 2) of every `stride`-th pixel, row-major."""
    xs = np.arange(stride // 2, width, stride) + 0.5
    ys = np.arange(stride // 2, height, stride) + 0.5
    gx, gy = np.meshgrid(xs, ys)
    return np.stack([gx.ravel(), gy.ravel()], axis=1)


def unproject_depth(
    depth: np.ndarray,
    camera: Camera,
    stride: int = 1,
    mask: np.ndarray | None = None,
    threshold: float = 0.5,
    image: np.ndarray | None = None,
    scale: float = 1.0,
) -> tuple[np.ndarray, np.ndarray | None]:
    """World points from a z-depth map (h, w) (0 = unknown), optionally only where mask > threshold.

    The depth map (and mask, image) may have another resolution than the camera; pixel centres are
    mapped to camera pixels. `scale` multiplies the depth (e.g. a sensor-to-SfM scale).
    Returns (N, 3) points and (N, 3) uint8 colours (or None without an image).
    """
    depth = np.asarray(depth)
    h, w = depth.shape[:2]
    grid = pixel_grid(w, h, stride)
    ix = np.floor(grid[:, 0]).astype(np.int64)
    iy = np.floor(grid[:, 1]).astype(np.int64)
    z = depth[iy, ix].astype(np.float64) * scale
    keep = np.isfinite(z) & (z > 0)
    if mask is not None:
        mask = np.asarray(mask)
        mh, mw = mask.shape[:2]
        mx = np.minimum((grid[:, 0] * mw / w).astype(np.int64), mw - 1)
        my = np.minimum((grid[:, 1] * mh / h).astype(np.int64), mh - 1)
        keep &= mask[my, mx] > threshold
    uv_cam = grid[keep] * np.array([camera.width / w, camera.height / h])
    pts = camera.unproject(uv_cam, z[keep])
    col = None
    if image is not None:
        image = np.asarray(image)
        ih, iw = image.shape[:2]
        cx = np.minimum((uv_cam[:, 0] * iw / camera.width).astype(np.int64), iw - 1)
        cy = np.minimum((uv_cam[:, 1] * ih / camera.height).astype(np.int64), ih - 1)
        col = image[cy, cx, :3].astype(np.uint8)
    return pts, col


def subsample(n: int, max_n: int, seed: int = 0) -> np.ndarray:
    """Sorted indices of a seeded random subset of size min(n, max_n)."""
    if n <= max_n:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, size=max_n, replace=False))
