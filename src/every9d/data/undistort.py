"""Undistortion as uCO3D's loader does it, in numpy (no OpenCV at run time).

uCO3D (`uco3d/dataset_utils/utils.py: undistort_frame_data_opencv`) undistorts every image and mask
with OpenCV and replaces the camera's K:

    new_K, _ = cv2.getOptimalNewCameraMatrix(K, dist, (W, H), 0.0, (W, H))
    map1, map2 = cv2.initUndistortRectifyMap(K, dist, None, new_K, (W, H), cv2.CV_16SC2)
    image = cv2.remap(image, map1, map2, cv2.INTER_LINEAR)        # float image in [0, 1]

with `dist` COLMAP's 12 OpenCV coefficients (k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4) and K in
pixels. The functions below are those three calls:

- `optimal_new_camera_matrix(K, dist, (W, H))`: alpha = 0 (every output pixel valid): the inner
  rectangle of a 9x9 grid over the image corners undistorted with OpenCV's 5-iteration
  `undistortPoints` is mapped onto the output image.
- `undistort_map(K, dist, new_K, (W, H))`: for each output pixel, the input pixel it samples, rounded
  to 1/32 pixel as a CV_16SC2 map stores it (`INTER_TAB_SIZE` = 32).
- `remap_bilinear(image, UndistortMap)`: bilinear sampling with a constant 0 border.

K is passed to these formulas as uCO3D passes it (every9d's pixel-corner principal point given
to OpenCV, whose pixel centres are integers). That treats the distortion centre as half a pixel
off, which moves a pixel by 0.5 * |1 - d(r)'| (0.04 px for k1 = 0.1 at r = 0.5): identical to
uCO3D's images, and far below a pixel. Depth maps are not undistorted (uCO3D's loader does not).
Tests compare every step with OpenCV (tests/test_undistort.py).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from every9d.errors import InputError

N_COEFFS = 12
INTER_TAB_SIZE = 32  # OpenCV's fixed-point map resolution (1/32 pixel)


def distortion_coeffs(dist) -> np.ndarray:
    """OpenCV's 4, 5, 8, 12 (or 14 with zero tilt) distortion coefficients as a (12,) array."""
    d = np.asarray(dist, dtype=np.float64).reshape(-1)
    if len(d) not in (4, 5, 8, 12, 14):
        raise InputError(f"distortion coefficients: expected 4, 5, 8, 12 or 14 values (OpenCV order), got {len(d)}")
    if len(d) == 14 and np.any(d[12:] != 0):
        raise InputError("distortion coefficients: the tilted-sensor terms (tauX, tauY) are not supported")
    out = np.zeros(N_COEFFS)
    out[: min(len(d), N_COEFFS)] = d[:N_COEFFS]
    return out


def has_distortion(dist) -> bool:
    return bool(np.any(distortion_coeffs(dist) != 0))


def distort_normalized(x: np.ndarray, y: np.ndarray, dist) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's distortion model on normalized image coordinates (the forward model of
    `initUndistortRectifyMap` and `projectPoints`)."""
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = distortion_coeffs(dist)
    r2 = x * x + y * y
    kr = (1 + ((k3 * r2 + k2) * r2 + k1) * r2) / (1 + ((k6 * r2 + k5) * r2 + k4) * r2)
    xd = x * kr + p1 * 2 * x * y + p2 * (r2 + 2 * x * x) + s1 * r2 + s2 * r2 * r2
    yd = y * kr + p1 * (r2 + 2 * y * y) + p2 * 2 * x * y + s3 * r2 + s4 * r2 * r2
    return xd, yd


def undistort_points(
    uv: np.ndarray, K: np.ndarray, dist, new_K: np.ndarray | None = None, iterations: int = 5
) -> np.ndarray:
    """`cv2.undistortPoints(uv, K, dist, P=new_K)` with OpenCV's default criteria (5 fixed-point
    iterations): (N, 2) distorted pixels -> undistorted pixels of `new_K` (normalized coordinates
    if new_K is None)."""
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = distortion_coeffs(dist)
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    x0 = (uv[:, 0] - cx) / fx
    y0 = (uv[:, 1] - cy) / fy
    x, y = x0.copy(), y0.copy()
    done = np.zeros(len(x), bool)
    for _ in range(iterations):
        r2 = x * x + y * y
        icdist = (1 + ((k6 * r2 + k5) * r2 + k4) * r2) / (1 + ((k3 * r2 + k2) * r2 + k1) * r2)
        # OpenCV gives up on a point whose model folds over (icdist < 0) and keeps it undistorted
        fold = ~done & (icdist < 0)
        x[fold], y[fold] = x0[fold], y0[fold]
        done |= fold
        dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x) + s1 * r2 + s2 * r2 * r2
        dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y + s3 * r2 + s4 * r2 * r2
        nx, ny = (x0 - dx) * icdist, (y0 - dy) * icdist
        x = np.where(done, x, nx)
        y = np.where(done, y, ny)
    if new_K is None:
        return np.stack([x, y], axis=1)
    return np.stack([new_K[0, 0] * x + new_K[0, 1] * y + new_K[0, 2], new_K[1, 1] * y + new_K[1, 2]], axis=1)


def optimal_new_camera_matrix(K: np.ndarray, dist, size_wh: tuple[int, int]) -> np.ndarray:
    """`cv2.getOptimalNewCameraMatrix(K, dist, size_wh, alpha=0, newImgSize=size_wh)`: the K whose
    image holds only valid pixels (skew and the last row of K are kept, as OpenCV does)."""
    K = np.asarray(K, dtype=np.float64)
    w, h = int(size_wh[0]), int(size_wh[1])
    n = 9
    gy, gx = np.mgrid[0:n, 0:n]
    grid = np.stack([gx.ravel() * (w - 1) / (n - 1), gy.ravel() * (h - 1) / (n - 1)], axis=1)
    p = undistort_points(grid, K, dist).reshape(n, n, 2)  # normalized coordinates
    x0, x1 = p[:, 0, 0].max(), p[:, n - 1, 0].min()  # inner rectangle: left/right columns
    y0, y1 = p[0, :, 1].max(), p[n - 1, :, 1].min()  # top/bottom rows
    new = K.copy()
    new[0, 0] = (w - 1) / (x1 - x0)
    new[1, 1] = (h - 1) / (y1 - y0)
    new[0, 2] = -new[0, 0] * x0
    new[1, 2] = -new[1, 1] * y0
    return new


@dataclass(frozen=True)
class UndistortMap:
    """Where each output pixel samples the input, ready for bilinear sampling.

    Attributes:
        x0, y0: (H, W) int32 top-left input pixel of each output pixel's 2x2 neighbourhood.
        fx, fy: (H, W) float32 fractional offsets in [0, 1), multiples of 1/32 (CV_16SC2 precision).
        new_K: the camera matrix of the undistorted image.
    """

    x0: np.ndarray
    y0: np.ndarray
    fx: np.ndarray
    fy: np.ndarray
    new_K: np.ndarray
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def shape(self) -> tuple[int, int]:
        return self.x0.shape

    def __getstate__(self):
        # sources travel to worker processes: the per-size taps are rebuilt there, not shipped
        state = self.__dict__.copy()
        state["_cache"] = {}
        return state


def undistort_map(K: np.ndarray, dist, new_K: np.ndarray, size_wh: tuple[int, int]) -> UndistortMap:
    """`cv2.initUndistortRectifyMap(K, dist, None, new_K, size_wh, cv2.CV_16SC2)`."""
    K = np.asarray(K, dtype=np.float64)
    new_K = np.asarray(new_K, dtype=np.float64)
    w, h = int(size_wh[0]), int(size_wh[1])
    inv = np.linalg.inv(new_K)
    jj, ii = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    X = inv[0, 0] * jj + inv[0, 1] * ii + inv[0, 2]
    Y = inv[1, 0] * jj + inv[1, 1] * ii + inv[1, 2]
    Wh = inv[2, 0] * jj + inv[2, 1] * ii + inv[2, 2]
    x, y = X / Wh, Y / Wh
    xd, yd = distort_normalized(x, y, dist)
    u = K[0, 0] * xd + K[0, 2]  # OpenCV ignores the skew of K here
    v = K[1, 1] * yd + K[1, 2]
    # CV_16SC2: cvRound(u * 32) split into integer pixel and 1/32 fraction
    iu = np.rint(u * INTER_TAB_SIZE).astype(np.int64)
    iv = np.rint(v * INTER_TAB_SIZE).astype(np.int64)
    return UndistortMap(
        x0=(iu >> 5).astype(np.int32),
        y0=(iv >> 5).astype(np.int32),
        fx=((iu & (INTER_TAB_SIZE - 1)) / INTER_TAB_SIZE).astype(np.float32),
        fy=((iv & (INTER_TAB_SIZE - 1)) / INTER_TAB_SIZE).astype(np.float32),
        new_K=new_K,
    )


def _taps(m: UndistortMap, h_in: int, w_in: int) -> tuple[np.ndarray, np.ndarray]:
    """(4, H*W) flat input indices of each output pixel's 2x2 neighbourhood (h_in * w_in, a zero
    pixel, where a neighbour is outside: the constant border) and their (4, H*W) bilinear weights.
    Computed once per map and input size."""
    key = (h_in, w_in)
    cached = m._cache.get(key)
    if cached is not None:
        return cached
    idx, wts = [], []
    for dy in (0, 1):
        yy = m.y0.ravel().astype(np.int64) + dy
        wy = m.fy.ravel() if dy else 1 - m.fy.ravel()
        for dx in (0, 1):
            xx = m.x0.ravel().astype(np.int64) + dx
            wx = m.fx.ravel() if dx else 1 - m.fx.ravel()
            ok = (yy >= 0) & (yy < h_in) & (xx >= 0) & (xx < w_in)
            idx.append(np.where(ok, yy * w_in + xx, h_in * w_in))
            wts.append((wx * wy).astype(np.float32))
    m._cache[key] = (np.stack(idx).astype(np.intp), np.stack(wts))
    return m._cache[key]


def remap_bilinear(image: np.ndarray, m: UndistortMap) -> np.ndarray:
    """`cv2.remap(image, map1, map2, cv2.INTER_LINEAR)` with a constant 0 border: (H, W) or (H, W, C)
    float -> float32; uint8 images are sampled as floats (as uCO3D samples its [0, 1] images) and
    rounded back to uint8."""
    img = np.asarray(image)
    h_in, w_in = img.shape[:2]
    idx, wts = _taps(m, h_in, w_in)
    planes = [img] if img.ndim == 2 else [img[..., c] for c in range(img.shape[2])]
    out = []
    for plane in planes:  # one channel at a time: 1-D gathers are twice as fast as gathering rows
        flat = np.zeros(h_in * w_in + 1, dtype=np.float32)
        flat[:-1] = plane.ravel()
        acc = np.take(flat, idx[0]) * wts[0]
        for k in (1, 2, 3):
            acc += np.take(flat, idx[k]) * wts[k]
        out.append(acc.reshape(m.shape))
    out = out[0] if img.ndim == 2 else np.stack(out, axis=-1)
    if img.dtype == np.uint8:
        return np.clip(np.rint(out), 0, 255).astype(np.uint8)
    return out


@dataclass
class UndistortedSource:
    """A FrameSource whose frames are another's undistorted (images or masks), one map per camera.

    Attributes:
        base: the distorted frames.
        maps: the distinct undistortion maps of the video (usually one: one COLMAP camera).
        map_of_frame: (F,) index into `maps` for each frame.
    """

    base: object
    maps: list[UndistortMap]
    map_of_frame: np.ndarray

    def __len__(self) -> int:
        return len(self.base)

    def read(self, i: int) -> np.ndarray:
        return remap_bilinear(self.base.read(i), self.maps[int(self.map_of_frame[i])])


def undistortion_maps(
    Ks: list[np.ndarray], dists: list[np.ndarray], size_wh: tuple[int, int]
) -> tuple[list[UndistortMap], np.ndarray]:
    """One map per distinct (K, distortion) pair over the frames of a video, and each frame's map."""
    maps: list[UndistortMap] = []
    keys: dict[bytes, int] = {}
    which = np.zeros(len(Ks), dtype=np.int64)
    for i, (K, d) in enumerate(zip(Ks, dists)):
        d = distortion_coeffs(d)
        key = np.asarray(K, np.float64).tobytes() + d.tobytes()
        if key not in keys:
            new_K = optimal_new_camera_matrix(K, d, size_wh)
            keys[key] = len(maps)
            maps.append(undistort_map(K, d, new_K, size_wh))
        which[i] = keys[key]
    return maps, which
