"""Square crops around the object's mask and the intrinsics of the stored crop.

Pixel boxes are [x0, y0, x1, y1] in pixel-edge coordinates, half-open: pixel (u, v) is inside when
x0 <= u < x1 and y0 <= v < y1 (pixel (0, 0) covers [0, 1)^2, as `every9d.geometry.camera` says). A crop
box may reach outside the image; the outside is padded with zeros. A crop of side `side` stored at
`out` pixels maps an original pixel coordinate u to (u - x0) * out / side, so its intrinsics are
`diag(s, s, 1) @ [[1, 0, -x0], [0, 1, -y0], [0, 0, 1]] @ K` with s = out / side: exact with this pixel
convention, and resizing images with PIL (which samples at pixel centres) agrees with it.
"""

from __future__ import annotations

import math

import numpy as np

DEPTH_MAX_VALUE = 65535


def mask_bbox(mask: np.ndarray, threshold: float = 0.5) -> tuple[int, int, int, int] | None:
    """Tight box [x0, y0, x1, y1) of the pixels with mask > threshold, or None if there are none."""
    m = np.asarray(mask) > threshold
    rows, cols = np.flatnonzero(m.any(axis=1)), np.flatnonzero(m.any(axis=0))
    if rows.size == 0:
        return None
    return int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1


def square_box(bbox, margin: float) -> tuple[int, int, int, int]:
    """The integer square box centred on `bbox` whose side is its longer side times (1 + 2 margin)."""
    x0, y0, x1, y1 = bbox
    side = max(1, math.ceil(max(x1 - x0, y1 - y0) * (1.0 + 2.0 * margin) - 1e-9))
    left = math.floor((x0 + x1) / 2.0 - side / 2.0 + 0.5)
    top = math.floor((y0 + y1) / 2.0 - side / 2.0 + 0.5)
    return left, top, left + side, top + side


def crop_padded(image: np.ndarray, box) -> np.ndarray:
    """image[y0:y1, x0:x1] with the part outside the image filled with zeros (any trailing channels)."""
    x0, y0, x1, y1 = box
    h, w = image.shape[:2]
    out = np.zeros((y1 - y0, x1 - x0) + image.shape[2:], dtype=image.dtype)
    sx0, sy0, sx1, sy1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    if sx1 > sx0 and sy1 > sy0:
        out[sy0 - y0 : sy1 - y0, sx0 - x0 : sx1 - x0] = image[sy0:sy1, sx0:sx1]
    return out


def stored_side(side: int, max_side: int | None) -> int:
    """The side a crop is stored at: its own, or `max_side` if it is larger."""
    return side if max_side is None or side <= max_side else int(max_side)


def crop_intrinsics(K: np.ndarray, box, out_side: int) -> np.ndarray:
    """Intrinsics of the crop `box` stored as out_side x out_side pixels (see the module docstring)."""
    x0, y0, x1, _ = box
    s = out_side / float(x1 - x0)
    shift = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])
    return np.diag([s, s, 1.0]) @ shift @ np.asarray(K, dtype=np.float64)


def resize_rgb(image: np.ndarray, out_side: int) -> np.ndarray:
    """Resize a square uint8 RGB crop (antialiased bilinear); a no-op at its own size."""
    if image.shape[0] == out_side and image.shape[1] == out_side:
        return image
    from PIL import Image

    return np.asarray(Image.fromarray(image).resize((out_side, out_side), Image.Resampling.BILINEAR))


def resize_nearest(image: np.ndarray, out_side: int) -> np.ndarray:
    """Nearest-neighbour resize of a square crop, sampling at pixel centres (for depth and masks)."""
    side = image.shape[0]
    if side == out_side and image.shape[1] == out_side:
        return image
    idx = np.minimum(((np.arange(out_side) + 0.5) * side / out_side).astype(np.int64), side - 1)
    return image[idx][:, idx]


def depth_scale_for(max_depth: float) -> float:
    """The smallest power of ten `scale` with max_depth / scale <= 65535 (depth = value * scale)."""
    if not (max_depth > 0 and math.isfinite(max_depth)):
        return 1.0
    return 10.0 ** math.ceil(math.log10(max_depth / DEPTH_MAX_VALUE))


def quantize_depth(depth: np.ndarray) -> tuple[np.ndarray, float]:
    """Depth (0 or non-finite = unknown) -> (uint16 values, depth_scale) with depth ~ value * depth_scale.

    The error is at most depth_scale / 2; a known depth never becomes 0 (unknown)."""
    d = np.asarray(depth, dtype=np.float64)
    known = np.isfinite(d) & (d > 0)
    scale = depth_scale_for(float(d[known].max()) if known.any() else 0.0)
    values = np.zeros(d.shape, dtype=np.uint16)
    values[known] = np.clip(np.round(d[known] / scale), 1, DEPTH_MAX_VALUE).astype(np.uint16)
    return values, scale


def splat_depth(points_cam: np.ndarray, K: np.ndarray, side: int) -> np.ndarray:
    """A sparse depth map (side, side) float32 of camera-frame points (N, 3) seen through intrinsics K
    (of the stored crop): each point in front of the camera lands in the pixel holding its projection,
    and the nearest one wins; 0 = no point (unknown)."""
    X = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
    out = np.full(side * side, np.inf)
    z = X[:, 2]
    front = np.isfinite(X).all(axis=1) & (z > 1e-9)
    X, z = X[front], z[front]
    if len(X):
        uvw = X @ np.asarray(K, dtype=np.float64).T
        u = np.floor(uvw[:, 0] / z).astype(np.int64)
        v = np.floor(uvw[:, 1] / z).astype(np.int64)
        inside = (u >= 0) & (u < side) & (v >= 0) & (v < side)
        np.minimum.at(out, v[inside] * side + u[inside], z[inside])
    out[~np.isfinite(out)] = 0.0
    return out.reshape(side, side).astype(np.float32)
