"""Multi-view features on the surface's vertices (the paper's S = {V, F}, f_i^k).

For every frame the reconstruction has a camera for:
1. a z-buffer visibility test of the mesh (`visibility.visible_vertices`) AND the object mask (the
   vertex counts only where the mask, sampled bilinearly at its projection, is >= mask_threshold);
2. the frame is cropped to a square around the mesh's projection (+ crop_margin) and resized to the
   backend's input size, so the object fills the network input;
3. the backend's dense map is sampled bilinearly at each visible vertex's projection: one
   observation f_i^k per (vertex, view).
Each vertex keeps at most `max_views` observations, chosen by farthest-point sampling of its viewing
directions (unit vectors vertex -> camera centre), so they spread over the directions it was seen from.
Observations are L2-normalised (`normalize`) and optionally reduced (`pca_dim`, see `FeatureConfig`).
"""

from __future__ import annotations

import numpy as np

from every9d.cache import config_key
from every9d.errors import InputError
from every9d.features.backends import Extractor, get_extractor
from every9d.features.config import FeatureConfig
from every9d.features.featured_surface import FeaturedSurface
from every9d.features.visibility import visible_vertices
from every9d.geometry.camera import world_up


# ---- image helpers (shared with embedding.py) ------------------------------------------------------
def square_box(x_min: float, y_min: float, x_max: float, y_max: float, margin: float) -> tuple[int, int, int]:
    """Integer square (x0, y0, side) centred on a box, each side enlarged by `margin` of the box's size."""
    cx, cy = (x_min + x_max) / 2.0, (y_min + y_max) / 2.0
    side = max(x_max - x_min, y_max - y_min, 1.0) * (1.0 + 2.0 * margin)
    side_i = max(2, int(np.ceil(side)))
    return int(np.floor(cx - side_i / 2.0)), int(np.floor(cy - side_i / 2.0)), side_i


def crop_resize(image: np.ndarray, box: tuple[int, int, int], size: int) -> np.ndarray:
    """Crop the square `box` = (x0, y0, side) out of an (H, W, 3) uint8 image (outside = black) and
    resize it to (size, size, 3); image point p maps to (p - (x0, y0)) * size / side."""
    from PIL import Image

    x0, y0, side = box
    crop = Image.fromarray(image).crop((x0, y0, x0 + side, y0 + side))
    if side != size:
        crop = crop.resize((size, size), Image.BILINEAR)
    return np.asarray(crop)


# ImageNet mean colour: after the backends' normalisation it is the zero input, i.e. "nothing there".
FILL_RGB = (124, 116, 104)


def fill_background(crop: np.ndarray, mask_crop: np.ndarray, dilation: float = 0.0) -> np.ndarray:
    """The crop with everything outside the object mask replaced by the ImageNet mean colour.

    Args:
        crop: (S, S, 3) uint8; mask_crop: (S, S) object probability in [0, 1] (soft masks blend).
        dilation: the mask is first grown by this fraction of the crop side (a max filter), so a
            slightly too tight mask keeps the object's rim.
    Without this the features of every vertex near the silhouette, and the global descriptor,
    describe the ground and the clutter around the object as much as the object itself.
    """
    m = np.clip(np.asarray(mask_crop, dtype=np.float32), 0.0, 1.0)
    r = int(round(dilation * crop.shape[0]))
    if r > 0:
        from scipy.ndimage import maximum_filter

        m = maximum_filter(m, size=2 * r + 1, mode="nearest")
    out = crop.astype(np.float32) * m[..., None] + np.asarray(FILL_RGB, np.float32) * (1.0 - m[..., None])
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def crop_mask(mask: np.ndarray, box: tuple[int, int, int], size: int) -> np.ndarray:
    """The (H, W) mask cropped like `crop_resize` crops its image -> (size, size) float32 in [0, 1]."""
    m8 = np.clip(np.rint(np.asarray(mask, dtype=np.float32) * 255.0), 0, 255).astype(np.uint8)
    from PIL import Image

    x0, y0, side = box
    c = Image.fromarray(m8).crop((x0, y0, x0 + side, y0 + side))
    if side != size:
        c = c.resize((size, size), Image.BILINEAR)
    return np.asarray(c, dtype=np.float32) / 255.0


def sample_bilinear(maps: np.ndarray, uv: np.ndarray, width: float, height: float) -> np.ndarray:
    """Sample (B, D, h, w) maps that cover an image of (width, height) pixels at points uv (B, N, 2)
    in that image's pixel coordinates (cell centres at ((c + 0.5) * width / w, ...)); -> (B, N, D)."""
    import torch
    import torch.nn.functional as F

    grid = np.stack([2.0 * uv[..., 0] / width - 1.0, 2.0 * uv[..., 1] / height - 1.0], axis=-1)
    out = F.grid_sample(
        torch.from_numpy(np.ascontiguousarray(maps, dtype=np.float32)),
        torch.from_numpy(grid[:, :, None].astype(np.float32)),
        mode="bilinear",
        padding_mode="border",
        align_corners=False,
    )
    return out[..., 0].permute(0, 2, 1).numpy()


def sample_mask(mask: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear mask value (N,) at pixel coordinates uv (N, 2) of an (H, W) mask (0 outside)."""
    H, W = mask.shape
    x = np.nan_to_num(uv[:, 0]) - 0.5
    y = np.nan_to_num(uv[:, 1]) - 0.5
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = x - x0, y - y0
    padded = np.pad(np.asarray(mask, dtype=np.float32), 1)

    def at(xi, yi):
        return padded[np.clip(yi + 1, 0, H + 1), np.clip(xi + 1, 0, W + 1)]

    return (
        (1 - fx) * (1 - fy) * at(x0, y0)
        + fx * (1 - fy) * at(x0 + 1, y0)
        + (1 - fx) * fy * at(x0, y0 + 1)
        + fx * fy * at(x0 + 1, y0 + 1)
    )


# ---- view selection and reduction ------------------------------------------------------------------
def spread_views(directions: np.ndarray, valid: np.ndarray, k: int | None) -> np.ndarray:
    """Keep at most k views per vertex by farthest-point sampling of their viewing directions.

    Args:
        directions: (V, F, 3) unit vectors from each vertex to each camera; valid: (V, F) bool.
    Returns:
        (V, F) bool, a subset of `valid` with at most k True per row (starting from the first valid view).
    """
    if k is None or valid.sum(axis=1).max(initial=0) <= k:
        return valid.copy()
    V = len(valid)
    rows = np.arange(V)
    chosen = np.zeros_like(valid)
    mind = np.where(valid, np.inf, -np.inf)
    idx = np.argmax(valid, axis=1)
    for _ in range(k):
        ok = mind[rows, idx] > -np.inf
        chosen[rows[ok], idx[ok]] = True
        d = np.linalg.norm(directions - directions[rows, idx][:, None], axis=2)
        mind = np.minimum(mind, d)
        mind[chosen | ~valid] = -np.inf
        idx = np.argmax(mind, axis=1)
    return chosen


def fixed_projection(dim_in: int, dim_out: int, seed: int = 0) -> np.ndarray:
    """A (dim_in, dim_out) matrix with orthonormal columns, the same in every process for (dim_in, dim_out, seed)."""
    rng = np.random.default_rng([seed, dim_in, dim_out])
    q, r = np.linalg.qr(rng.standard_normal((dim_in, dim_out)))
    return (q * np.sign(np.diag(r))).astype(np.float32)


def _l2n(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


def reduce_features(obs: np.ndarray, config: FeatureConfig) -> tuple[np.ndarray, dict]:
    """Reduce (N, D) observations to config.pca_dim; returns (reduced (N, d), meta additions)."""
    d = config.pca_dim
    if d is None or d >= obs.shape[1]:
        return obs, {}
    if config.pca_mode == "fixed":
        out = obs @ fixed_projection(obs.shape[1], d)
        return (_l2n(out) if config.normalize else out), {"pca_mode": "fixed", "pca_dim": d}
    mean = obs.mean(axis=0)
    _, _, vt = np.linalg.svd(obs - mean, full_matrices=False)
    basis = vt[:d]
    if basis.shape[0] < d:  # fewer observations than d: pad the basis with zeros
        basis = np.vstack([basis, np.zeros((d - basis.shape[0], obs.shape[1]), basis.dtype)])
    return (obs - mean) @ basis.T, {
        "pca_mode": "video",
        "pca_dim": d,
        "pca_mean": mean.astype(float).tolist(),
        "pca_basis": basis.astype(float).tolist(),
    }


# ---- the stage ----------------------------------------------------------------------------------
def _frame_positions(seq, recon) -> list[tuple[int, object]]:
    pos_of = {int(fn): i for i, fn in enumerate(seq.frame_numbers)}
    missing = [int(fn) for fn in recon.frame_numbers if int(fn) not in pos_of]
    if missing:
        raise InputError(
            f"sequence {seq.video_id}: reconstruction has cameras for frame numbers {missing[:5]} "
            f"that the sequence does not have"
        )
    if len(recon.cameras) != len(recon.frame_numbers):
        raise InputError(
            f"sequence {seq.video_id}: reconstruction has {len(recon.cameras)} cameras for "
            f"{len(recon.frame_numbers)} frame numbers"
        )
    return [(pos_of[int(fn)], cam) for fn, cam in zip(recon.frame_numbers, recon.cameras)]


def project_features(
    seq, recon, mesh, config: FeatureConfig | None = None, extractor: Extractor | None = None, with_global: bool = False
):
    """Per-vertex, per-view features of the video's surface.

    Args:
        seq: the `Sequence` (frames, optional masks).
        recon: its `ObjectReconstruction` (cameras for `recon.frame_numbers`, object points).
        mesh: the `SurfaceMesh` (vertices (V, 3) in the reconstruction's world frame, faces (F, 3)).
        config: `FeatureConfig`; extractor: an already built backend (default: `config.backend`).
        with_global: also return the global descriptors (n, Dg) of the n crops the dense maps came
            from (same forward pass), e.g. for `embedding_source="projection"`.
    Returns:
        FeaturedSurface with features (V, K, D) float32 and valid (V, K), K = the most views any
        vertex kept (<= max_views); meta has the backend description, frames used, config key.
        With with_global: (surface, globals).
    """
    from every9d.data.sequence import uniform_indices

    config = config or FeatureConfig()
    ext = extractor or get_extractor(config.backend, **config.extractor_options())
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if verts.ndim != 2 or verts.shape[1] != 3 or len(verts) == 0:
        raise InputError(f"sequence {seq.video_id}: surface mesh must have (V > 0, 3) vertices, got {verts.shape}")
    frames = _frame_positions(seq, recon)
    frames = [frames[i] for i in uniform_indices(len(frames), config.projection_frames)] if frames else []
    eps = config.depth_eps * float(np.linalg.norm(np.ptp(verts, axis=0)))
    S = ext.input_size(config.image_size, config.image_size)[0]

    V, n = len(verts), len(frames)
    dim = ext.dim * (2 if config.rotation_keep_plain else 1)  # the plain channels, then the pooled ones
    obs = np.zeros((n, V, dim), np.float32)
    valid = np.zeros((n, V), bool)
    dirs = np.zeros((V, n, 3))
    globs = []
    for start in range(0, n, ext.batch_size):
        crops, uvs, rows = [], [], []
        for j in range(start, min(n, start + ext.batch_size)):
            pos, cam = frames[j]
            image = seq.image(pos)
            vis, uv, z = visible_vertices(cam, verts, faces, size=config.zbuffer_size, eps=eps)
            H, W = image.shape[:2]
            sx, sy = W / cam.width, H / cam.height
            if abs(sx - sy) > 0.01 * max(sx, sy):
                raise InputError(
                    f"sequence {seq.video_id}: frame {seq.frame_numbers[pos]} is {W}x{H} but its camera "
                    f"is {cam.width}x{cam.height} (different aspect ratio)"
                )
            uv = uv * np.array([sx, sy])
            mask = seq.mask(pos)
            if mask is not None:
                if mask.shape != (H, W):
                    raise InputError(
                        f"sequence {seq.video_id}: mask of frame {seq.frame_numbers[pos]} is "
                        f"{mask.shape}, expected {(H, W)}"
                    )
                vis &= sample_mask(mask, uv) >= config.mask_threshold
            dirs[:, j] = _l2n(cam.center[None] - verts)
            if not vis.any():
                continue
            front = (z > 0) & cam.in_image(uv / np.array([sx, sy]))
            lo, hi = uv[front].min(axis=0), uv[front].max(axis=0)
            box = square_box(lo[0], lo[1], hi[0], hi[1], config.crop_margin)
            crop = crop_resize(image, box, S)
            if config.background == "fill" and mask is not None:
                crop = fill_background(crop, crop_mask(mask, box, S), config.background_dilation)
            crops.append(crop)
            uvs.append((uv - np.array(box[:2], float)) * (S / box[2]))
            valid[j] = vis
            rows.append(j)
        if rows:
            if with_global:
                maps, g = ext.extract(np.stack(crops), config.rotation_pooling, config.rotation_keep_plain)
                globs.append(g)
            else:
                maps = ext.dense(np.stack(crops), config.rotation_pooling, config.rotation_keep_plain)
            obs[rows] = sample_bilinear(maps, np.stack(uvs), S, S)

    sel = spread_views(dirs, valid.T, config.max_views)  # (V, n)
    K = max(1, int(sel.sum(axis=1).max(initial=0)))
    order = np.argsort(~sel, axis=1, kind="stable")[:, :K]  # kept views first, in frame order
    vmask = np.take_along_axis(sel, order, axis=1)
    feats = obs.transpose(1, 0, 2)[np.arange(V)[:, None], order]  # (V, K, D)
    if config.normalize:
        feats = _l2n(feats)
    meta_extra: dict = {}
    if vmask.any():
        reduced, meta_extra = reduce_features(feats[vmask], config)
        out = np.zeros((V, K, reduced.shape[1]), np.float32)
        out[vmask] = reduced
        feats = out
    elif config.pca_dim is not None and config.pca_dim < feats.shape[2]:
        feats = np.zeros((V, K, config.pca_dim), np.float32)  # nothing seen: keep the promised dimension
    feats[~vmask] = 0.0
    used = [int(seq.frame_numbers[p]) for p, _ in frames]
    meta = {
        "feature_backend": ext.describe(),
        "frames": used,
        "feature_config_key": config_key(config),
        "n_views_mean": float(vmask.sum(axis=1).mean()),
        "observed_fraction": float(vmask.any(axis=1).mean()),
        **meta_extra,
    }
    if config.rotation_keep_plain and "pca_mode" not in meta_extra:  # a reduction mixes the two sets
        meta["channels"] = {"plain": [0, ext.dim], "pooled": [ext.dim, 2 * ext.dim]}
        try:  # which way is up for the person filming (`AlignConfig.pooled_choice` "up-gated")
            meta["up"] = world_up(recon.cameras).tolist()
        except InputError:
            pass
    obj = recon.object_points if recon.object_points is not None else np.zeros((0, 3))
    surface = FeaturedSurface(
        video_id=seq.video_id,
        vertices=verts.astype(np.float32),
        faces=faces,
        features=feats.astype(np.float32),
        valid=vmask,
        object_points=np.asarray(obj, dtype=np.float32),
        meta=meta,
    )
    if with_global:
        return surface, (np.concatenate(globs) if globs else np.zeros((0, ext.global_dim), np.float32))
    return surface
