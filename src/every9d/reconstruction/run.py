"""`reconstruct(seq, config)`: cameras + multi-view-masked object cloud of one video.

Steps: sample `sample_frames` frames uniformly -> object masks (dataset or text-prompted) -> backend
(cameras, scene points, object candidates; an SfM backend then registers the other frames to its model,
cameras only) -> multi-view masking -> voxel downsampling -> statistical outlier removal -> cap at
`max_points`. Seconds per step go to `stats["seconds"]`.

With mask_source "orbit", or "dataset" on data without masks (a folder of phone clips), the backend
sees whole frames and the masks come from its result (`orbit_masks`: the object the cameras orbit; on an
SfM cloud without depth, `plane_parallax`: silhouettes from the support plane's parallax and their visual
hull as the object's points), so no segmentation model is needed; `stats["mask_source"]` and
`stats["orbit_silhouettes"]` say which masks were used.
"""

from __future__ import annotations

import inspect
import time

import numpy as np

from every9d.data.sequence import Sequence, uniform_indices
from every9d.errors import InputError
from every9d.geometry import umeyama
from every9d.reconstruction.backends import ReconstructionFailed, get_backend
from every9d.reconstruction.config import ReconstructionConfig
from every9d.reconstruction.masking import (
    multiview_mask,
    robust_diagonal,
    statistical_outlier_mask,
    subsample,
    voxel_downsample,
)
from every9d.reconstruction.masks import get_masks
from every9d.reconstruction.orbit_masks import orbit_object, orbit_support, project_masks
from every9d.reconstruction.plane_parallax import parallax_silhouettes, visual_hull
from every9d.reconstruction.types import ObjectReconstruction


def _dataset_from_recon(seq: Sequence, positions: np.ndarray, cameras) -> dict | None:
    """Similarity (as a dict) mapping the reconstruction's world onto the dataset's, by Umeyama on
    camera centres, when the sequence has its own cameras (for evaluation / ground truth)."""
    if seq.cameras is None or len(positions) < 3:
        return None
    src = np.stack([c.center for c in cameras])
    dst = np.stack([seq.cameras[int(p)].center for p in positions])
    if np.linalg.matrix_rank(src - src.mean(0), tol=1e-9) < 2:
        return None
    R, t, s = umeyama(src, dst)
    return {"R": R.tolist(), "t": t.tolist(), "scale": float(s)}


def orbit_silhouettes(config: ReconstructionConfig, backend_stats: dict) -> str:
    """The orbit masks' kind `OrbitMaskConfig.silhouettes` resolves to: "auto" is "parallax" on an SfM cloud
    that had no depth to densify it (few of its points lie on the object; benchmarks/RESULTS.md "SfM clips
    end to end"), else "points"."""
    kind = config.orbit_masks.silhouettes
    if kind != "auto":
        return kind
    return "parallax" if config.backend != "dataset" and "densified_from" not in backend_stats else "points"


def _hull_added(masks, images, support, result, cand, colors, cfg: ReconstructionConfig):
    """(candidates, colours, hull points): the scene candidates with the surface points of the masks' visual hull
    (`plane_parallax.visual_hull`; InputError when the masks share no volume)."""
    hull, hull_colors = visual_hull(masks, result.cameras, images, support, cfg.orbit_masks)
    if colors is not None:
        colors = np.concatenate([np.asarray(colors, np.uint8), hull_colors])
    return np.concatenate([cand, hull]), colors, len(hull)


def _parallax_masks(sampled, result, cand, colors, cfg: ReconstructionConfig):
    """(masks, candidates, colours): the parallax silhouettes, and the candidates with their hull (`plane_parallax`)."""
    images = [sampled.image(int(p)) for p in result.positions]
    support = orbit_support(cand, result.cameras, cfg.orbit_masks)
    masks = parallax_silhouettes(images, result.cameras, support, cfg.orbit_masks)
    cand, colors, _ = _hull_added(masks, images, support, result, cand, colors, cfg)
    return masks, cand, colors


def _with_mask_hull(sampled, result, masks, cand, colors, cfg: ReconstructionConfig):
    """The candidates with the hull of given masks (`ReconstructionConfig.mask_hull`). A hull that cannot be
    carved (no support plane, masks that share no volume) leaves the SfM points alone: those masks still give
    the cloud they gave before, so the video does not fail for it."""
    try:
        images = [sampled.image(int(p)) for p in result.positions]
        support = orbit_support(cand, result.cameras, cfg.orbit_masks)
        cand, colors, n = _hull_added(masks, images, support, result, cand, colors, cfg)
    except InputError as exc:
        result.stats["mask_hull"] = f"none: {exc}"
        return cand, colors
    result.stats["mask_hull"] = int(n)
    return cand, colors


def reconstruct(seq: Sequence, config: ReconstructionConfig | None = None) -> ObjectReconstruction:
    """Reconstruct one video (see module docstring).

    Returns an ObjectReconstruction whose `frame_numbers`/`cameras` are the sampled frames that got
    a camera, `extra_frame_numbers`/`extra_cameras` the other frames the backend registered afterwards,
    `points` the scene, `object_points` (M, 3) the masked cloud in the backend's world frame.
    Raises ReconstructionFailed (one line) when the video cannot be reconstructed.
    """
    cfg = config or ReconstructionConfig()
    seconds: dict[str, float] = {}
    t = time.perf_counter()
    sample = uniform_indices(len(seq), cfg.sample_frames)
    sampled = seq.subset(sample)
    others = np.setdiff1d(np.arange(len(seq)), sample)
    rest = seq.subset(others) if len(others) else None
    source = cfg.mask_source
    if source == "dataset" and sampled.masks is None:
        source = "orbit"  # no masks in the data and no model asked for: find the object the cameras orbit
    if source == "orbit":  # the backend sees the whole frames; the object is found in what it returns
        h, w = sampled.image(0).shape[:2]
        masks = [np.ones((h, w), np.float32)] * len(sampled)
    else:
        masks = get_masks(sampled, cfg)
    seconds["masks"] = time.perf_counter() - t

    t = time.perf_counter()
    backend = get_backend(cfg.backend)
    # a backend written before `rest` existed (BACKENDS.add) still runs: it is given no other frames
    takes_rest = "rest" in inspect.signature(backend).parameters
    result = backend(sampled, masks, cfg, rest=rest) if takes_rest else backend(sampled, masks, cfg)
    seconds["backend"] = time.perf_counter() - t

    t = time.perf_counter()
    cand = np.asarray(result.candidates, dtype=np.float64)
    colors = result.candidate_colors
    silhouettes = None
    if source == "orbit":
        silhouettes = orbit_silhouettes(cfg, result.stats)
        try:
            if silhouettes == "parallax":
                try:
                    used_masks, cand, colors = _parallax_masks(sampled, result, cand, colors, cfg)
                except InputError as exc:
                    if cfg.orbit_masks.silhouettes != "auto":
                        raise
                    # "auto": silhouettes that carve nothing leave the orbit's points, a poorer cloud that a
                    # person can still verify or filter, rather than a video that never reaches them
                    result.stats["orbit_fallback"] = f"points: {exc}"
                    silhouettes = "points"
            if silhouettes == "points":
                on_object = orbit_object(cand, result.cameras, cfg.orbit_masks)
                sizes = [(c.height, c.width) for c in result.cameras]
                used_masks = project_masks(cand[on_object], result.cameras, sizes, cfg.orbit_masks)
        except InputError as exc:
            raise ReconstructionFailed(f"sequence {seq.video_id}: {exc}") from exc
        seconds["orbit_masks"] = time.perf_counter() - t
        t = time.perf_counter()
    else:
        used_masks = [masks[int(p)] for p in result.positions]
        if cfg.mask_hull == "auto" and cfg.backend != "dataset" and "densified_from" not in result.stats:
            cand, colors = _with_mask_hull(sampled, result, used_masks, cand, colors, cfg)
            seconds["mask_hull"] = time.perf_counter() - t
            t = time.perf_counter()
    keep = multiview_mask(cand, result.cameras, used_masks, cfg.mask_fraction, cfg.mask_threshold, cfg.min_views)
    obj = cand[keep]
    obj_colors = None if colors is None else np.asarray(colors)[keep]
    n_masked = len(obj)
    seconds["multiview_mask"] = time.perf_counter() - t
    if n_masked < 4:
        raise ReconstructionFailed(
            f"sequence {seq.video_id}: only {n_masked} of {len(cand)} points survive multi-view masking "
            f"(fraction {cfg.mask_fraction}); the masks and cameras disagree"
        )

    t = time.perf_counter()
    voxel = cfg.voxel_size or cfg.voxel_fraction * robust_diagonal(obj)
    if voxel > 0:
        obj, obj_colors = voxel_downsample(obj, voxel, obj_colors)
    inl = statistical_outlier_mask(obj, cfg.outlier_k, cfg.outlier_std)
    obj = obj[inl]
    obj_colors = None if obj_colors is None else obj_colors[inl]
    idx = subsample(len(obj), cfg.max_points, cfg.seed)
    obj = obj[idx]
    obj_colors = None if obj_colors is None else obj_colors[idx]
    seconds["filter"] = time.perf_counter() - t

    stats = dict(result.stats)
    if silhouettes is not None:
        stats["orbit_silhouettes"] = silhouettes
    stats.update(
        {
            "mask_source": source,
            "sampled_frames": len(sampled),
            "registered_frames": len(result.positions),
            "posed_frames": len(result.positions) + len(result.extra_positions),
            "candidates": len(cand),
            "after_multiview_mask": n_masked,
            "voxel_size": float(voxel),
            "object_points": len(obj),
            "seconds": {k: round(v, 4) for k, v in seconds.items()},
        }
    )
    sim = _dataset_from_recon(sampled, result.positions, result.cameras) if cfg.backend != "dataset" else None
    if sim is not None:
        stats["dataset_from_recon"] = sim
    return ObjectReconstruction(
        video_id=seq.video_id,
        frame_numbers=sampled.frame_numbers[np.asarray(result.positions, dtype=np.int64)],
        cameras=list(result.cameras),
        points=np.asarray(result.points, dtype=np.float64),
        object_points=obj,
        object_colors=obj_colors,
        backend=cfg.backend,
        stats=stats,
        extra_frame_numbers=(
            rest.frame_numbers[np.asarray(result.extra_positions, np.int64)]
            if rest is not None
            else np.zeros(0, np.int64)
        ),
        extra_cameras=list(result.extra_cameras),
    )
