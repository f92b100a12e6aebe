"""Monocular depth (Depth Anything via transformers) aligned to SfM points, and the robust fits.

Depth Anything's relative models predict *relative inverse depth* (disparity, up to scale and shift):
for them we fit `1 / z_sfm ~ s * pred + b` in inverse depth and return `z = 1 / (s * pred + b)`;
metric models (`kind="depth"`) are fitted as `z_sfm ~ s * pred + b`. The fit is RANSAC over
2-point samples followed by a least-squares refit on the inliers, so wrong SfM points (and the
occluded ones) do not bend it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from every9d.errors import InputError, require


def fit_scale(x: np.ndarray, y: np.ndarray) -> float:
    """Robust s in y ~ s * x (x, y > 0): the median of y / x, refined as the mean ratio over the
    ratios within 3 MADs of it."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    ok = np.isfinite(x) & np.isfinite(y) & (x > 0) & (y > 0)
    if ok.sum() < 3:
        raise InputError(f"scale fit: need at least 3 positive pairs, got {int(ok.sum())}")
    r = np.log(y[ok] / x[ok])  # ratios in log space: symmetric for over- and under-estimates
    med = np.median(r)
    mad = np.median(np.abs(r - med)) * 1.4826 + 1e-12
    inl = np.abs(r - med) <= 3 * mad
    return float(np.exp(r[inl].mean()))


def fit_scale_shift(
    x: np.ndarray, y: np.ndarray, iters: int = 200, threshold: float | None = None, seed: int = 0
) -> tuple[float, float, np.ndarray]:
    """Robust (s, b) in y ~ s * x + b by RANSAC (2-point samples) and a least-squares refit on inliers.

    threshold: inlier residual; None = 2.5 * (1.4826 * MAD of y) * 0.1, i.e. a tenth of y's spread.
    Returns (s, b, inlier mask (N,)).
    """
    x = np.asarray(x, dtype=np.float64).ravel()
    y = np.asarray(y, dtype=np.float64).ravel()
    ok = np.isfinite(x) & np.isfinite(y)
    if ok.sum() < 3:
        raise InputError(f"scale/shift fit: need at least 3 finite pairs, got {int(ok.sum())}")
    xs, ys = x[ok], y[ok]
    if threshold is None:
        spread = 1.4826 * np.median(np.abs(ys - np.median(ys))) + 1e-12
        threshold = 0.25 * spread
    rng = np.random.default_rng(seed)
    best = (0, 1.0, 0.0)
    for _ in range(iters):
        i, j = rng.choice(len(xs), 2, replace=False)
        if abs(xs[i] - xs[j]) < 1e-12:
            continue
        s = (ys[i] - ys[j]) / (xs[i] - xs[j])
        b = ys[i] - s * xs[i]
        n = int((np.abs(s * xs + b - ys) < threshold).sum())
        if n > best[0]:
            best = (n, s, b)
    _, s, b = best
    for _ in range(3):  # refit on inliers, re-select
        inl = np.abs(s * xs + b - ys) < threshold
        if inl.sum() < 2:
            break
        A = np.stack([xs[inl], np.ones(inl.sum())], 1)
        s, b = np.linalg.lstsq(A, ys[inl], rcond=None)[0]
    mask = np.zeros(len(x), dtype=bool)
    mask[np.nonzero(ok)[0]] = np.abs(s * xs + b - ys) < threshold
    return float(s), float(b), mask


def align_depth(pred: np.ndarray, uv: np.ndarray, z: np.ndarray, kind: str = "disparity", seed: int = 0) -> np.ndarray:
    """Metric-in-SfM-units z-depth (H, W) from a relative prediction (H, W) and sparse anchors.

    Args:
        pred: model output resized to the image, (H, W).
        uv: (N, 2) pixel coordinates of SfM observations in this image; z: (N,) their SfM z-depth.
        kind: "disparity" (fit in inverse depth) or "depth".
    Returns depth (H, W) float32, 0 where the fit gives no positive depth.
    """
    pred = np.asarray(pred, dtype=np.float64)
    H, W = pred.shape
    ix = np.clip(np.floor(uv[:, 0]).astype(int), 0, W - 1)
    iy = np.clip(np.floor(uv[:, 1]).astype(int), 0, H - 1)
    p = pred[iy, ix]
    z = np.asarray(z, dtype=np.float64)
    if kind == "disparity":
        s, b, _ = fit_scale_shift(p, 1.0 / np.maximum(z, 1e-12), seed=seed)
        inv = s * pred + b
        with np.errstate(divide="ignore"):
            depth = np.where(inv > 1e-12, 1.0 / inv, 0.0)
    elif kind == "depth":
        s, b, _ = fit_scale_shift(p, z, seed=seed)
        depth = np.maximum(s * pred + b, 0.0)
    else:
        raise InputError(f"align_depth: kind must be 'disparity' or 'depth', got {kind!r}")
    return depth.astype(np.float32)


@dataclass
class MonoDepth:
    """A depth-estimation model (transformers) and its image processor; `kind` says what it outputs."""

    model: Any
    processor: Any
    kind: str = "disparity"
    device: str = "cpu"

    @classmethod
    def from_pretrained(cls, name_or_path: str, device: str = "cpu", kind: str | None = None) -> MonoDepth:
        from every9d.reconstruction.masks import load_pretrained

        tr = require("transformers", "neural", "monocular depth")
        model = load_pretrained(tr.AutoModelForDepthEstimation, name_or_path, "Depth Anything")
        proc = load_pretrained(tr.AutoImageProcessor, name_or_path, "Depth Anything image processor")
        if kind is None:  # metric checkpoints say so in their name/config; relative ones predict disparity
            depth_type = getattr(model.config, "depth_estimation_type", "relative")
            kind = "depth" if depth_type == "metric" or "metric" in str(name_or_path).lower() else "disparity"
        return cls(model.to(device).eval(), proc, kind, device)

    def predict(self, image: np.ndarray) -> np.ndarray:
        """Raw model output resized (bilinear) to the image, (H, W) float32."""
        import torch
        import torch.nn.functional as F
        from PIL import Image

        inputs = self.processor(images=Image.fromarray(image), return_tensors="pt").to(self.device)
        with torch.no_grad():
            out = self.model(**inputs).predicted_depth  # (1, h, w)
        out = F.interpolate(out[:, None].float(), size=image.shape[:2], mode="bilinear", align_corners=False)
        return out[0, 0].cpu().numpy().astype(np.float32)
