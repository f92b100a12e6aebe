"""From a batch of crops to fused points: pixel sampling, back-projection, point normalisation.

Each sampled pixel (u, v) of the S x S crop (inside the mask, with depth) becomes the camera-frame point
    X = depth(u, v) * K^-1 [u + 0.5, v + 0.5, 1]^T
(pixel centres; K is the crop's intrinsics, principal point from the top-left pixel corner) and carries
the patch feature of the encoder cell it falls in, as DenseFusion-style methods do.

Normalisation (the paper's fix for unstable LitePT training on raw clouds): per crop, subtract the
per-axis median `center` and divide by one isotropic `scale`, the mean over x, y, z of the interquartile
ranges, then pull points farther than `clamp` from the origin onto that sphere. A single scale keeps the
shape (a per-axis scale would shear it and change the rotation to predict). The network predicts
translation and size in this frame; `denormalize` maps them back: t = center + scale * t_n,
extent = scale * e_n.
"""

from __future__ import annotations

import zlib

from every9d.errors import require

torch = require("torch", "neural", "the pose model")

MIN_POINTS = 16  # fewer valid depth pixels than this: the crop is treated as having no geometry


def _generator(key: str, seed: int, step: int):
    g = torch.Generator()
    g.manual_seed((zlib.crc32(key.encode()) * 1_000_003 + seed * 7919 + step * 104_729) % (2**63 - 1))
    return g


def sample_pixels(mask, depth, has_depth, keys, n: int, seed: int = 0, step: int = -1):
    """Pick n pixels per crop: (index (B, n) into the flattened S*S grid, geometry (B,) bool).

    Pixels are drawn with replacement, uniformly among mask pixels with depth > 0. A crop with fewer
    than MIN_POINTS such pixels (or has_depth False) has no geometry: its pixels are drawn from the mask
    (or, if the mask is empty, the whole crop). The draw depends only on (key, seed, step), not on the
    other samples of the batch, so DDP shards and resumed runs see the same points; prediction uses
    step -1.
    """
    B = mask.shape[0]
    m = mask.reshape(B, -1) > 0.5
    d = depth.reshape(B, -1) > 0
    with_depth = m & d
    counts = with_depth.sum(1)
    geometry = has_depth.to(torch.bool).cpu() & (counts.cpu() >= MIN_POINTS)
    out = torch.empty(B, n, dtype=torch.int64)
    for i in range(B):
        w = with_depth[i] if geometry[i] else m[i]
        if not bool(w.any()):
            w = torch.ones_like(w)
        out[i] = torch.multinomial(w.float().cpu(), n, replacement=True, generator=_generator(keys[i], seed, step))
    return out.to(mask.device), geometry.to(mask.device)


def backproject(index, depth, K, geometry):
    """Camera-frame points (B, n, 3) of flat pixel indices; crops without geometry use depth 1 (a plane)."""
    B, _, H, W = depth.shape
    u = (index % W).to(depth.dtype) + 0.5
    v = torch.div(index, W, rounding_mode="floor").to(depth.dtype) + 0.5
    z = torch.gather(depth.reshape(B, -1), 1, index)
    z = torch.where(geometry[:, None], z, torch.ones_like(z))
    rays = torch.stack([u, v, torch.ones_like(u)], dim=-1) @ torch.linalg.inv(K).transpose(1, 2)
    return rays * z[..., None]


def normalize_points(points, clamp: float, min_scale: float = 1e-6):
    """(B, n, 3) -> (normalised points, center (B, 3), scale (B,)) as in the module docstring."""
    center = points.median(dim=1).values
    q = torch.quantile(points, torch.tensor([0.25, 0.75], dtype=points.dtype, device=points.device), dim=1)
    scale = (q[1] - q[0]).mean(dim=-1).clamp(min=min_scale)
    p = (points - center[:, None]) / scale[:, None, None]
    r = p.norm(dim=-1, keepdim=True)
    p = torch.where(r > clamp, p * (clamp / r.clamp(min=1e-12)), p)
    return p, center, scale


def denormalize(t_n, e_n, center, scale):
    """Translation and extent from the normalised frame back to camera units."""
    return center + scale[:, None] * t_n, scale[:, None] * e_n


def gather_cells(dense, index, size: int):
    """Patch feature (B, n, D) of the encoder cell that contains each pixel of an S x S crop."""
    B, D, h, w = dense.shape
    u, v = index % size, torch.div(index, size, rounding_mode="floor")
    cell = torch.div(v * h, size, rounding_mode="floor") * w + torch.div(u * w, size, rounding_mode="floor")
    return torch.gather(dense.reshape(B, D, h * w), 2, cell[:, None, :].expand(B, D, -1)).transpose(1, 2)


def pixel_position(index, size: int):
    """(B, n, 2) pixel centres of flat indices in [-1, 1] crop coordinates (x right, y down)."""
    u = (index % size).float() + 0.5
    v = torch.div(index, size, rounding_mode="floor").float() + 0.5
    return torch.stack([u, v], dim=-1) * (2.0 / size) - 1.0


def rgb_at(rgb, index):
    """Colour (B, n, 3) of each sampled pixel."""
    B = rgb.shape[0]
    return torch.gather(rgb.reshape(B, 3, -1), 2, index[:, None, :].expand(B, 3, -1)).transpose(1, 2)
