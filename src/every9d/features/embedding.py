"""One embedding per video for clustering (paper, "Clustering Videos"): the mean of the
L2-normalised global features of `embedding_frames` uniformly sampled frames, renormalised."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from every9d.errors import InputError
from every9d.features.backends import Extractor, get_extractor
from every9d.features.config import FeatureConfig
from every9d.features.featured_surface import FeaturedSurface
from every9d.features.projection import crop_mask, crop_resize, fill_background, square_box
from every9d.reconstruction.alpha_shape import SurfaceConfig


def mask_crop(
    image: np.ndarray,
    mask: np.ndarray | None,
    margin: float,
    size: int,
    threshold: float = 0.5,
    background: str = "keep",
    dilation: float = 0.0,
) -> np.ndarray:
    """The image cropped to the square around its mask's bounding box (enlarged by `margin`) and
    resized to (size, size, 3); the whole image (padded to a square) if the mask is absent or empty.
    background "fill": outside the mask (grown by `dilation` of the side) the crop is the ImageNet
    mean colour (`projection.fill_background`)."""
    H, W = image.shape[:2]
    on = None if mask is None else np.asarray(mask) >= threshold
    if on is not None and on.shape != (H, W):
        raise InputError(f"embedding: mask shape {on.shape} does not match the image {(H, W)}")
    if on is None or not on.any():
        box = square_box(0, 0, W, H, 0.0)
    else:
        ys, xs = np.nonzero(on)
        box = square_box(xs.min(), ys.min(), xs.max() + 1, ys.max() + 1, margin)
        if background == "fill":
            return fill_background(crop_resize(image, box, size), crop_mask(mask, box, size), dilation)
    return crop_resize(image, box, size)


def embedding_frames(seq, config: FeatureConfig, size: int) -> np.ndarray:
    """(N, size, size, 3) uint8: the sampled frames as the embedding sees them."""
    sub = seq.sample(config.embedding_frames)
    crop = config.embedding_crop and sub.masks is not None
    out = []
    for i in range(len(sub)):
        out.append(
            mask_crop(
                sub.image(i),
                sub.mask(i) if crop else None,
                config.crop_margin,
                size,
                background=config.background,
                dilation=config.background_dilation,
            )
        )
    return np.stack(out)


def pool_embedding(global_features: np.ndarray) -> np.ndarray:
    """(N, D) per-frame descriptors -> (D,) mean of the normalised rows, renormalised."""
    g = np.asarray(global_features, dtype=np.float64)
    g = g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)
    m = g.mean(axis=0)
    return (m / max(np.linalg.norm(m), 1e-12)).astype(np.float32)


def video_embedding(seq, config: FeatureConfig | None = None, extractor: Extractor | None = None) -> np.ndarray:
    """(D,) float32 unit-norm embedding of a video (see the module docstring).

    Frames are cropped to their mask's bounding box when the video has masks and
    config.embedding_crop is set (the default), else used whole (padded to a square).
    """
    config = config or FeatureConfig(embedding="appearance")
    if config.embedding != "appearance":
        # never silently the appearance part alone when the config asks for more
        raise InputError(
            f"sequence {seq.video_id}: FeatureConfig.embedding={config.embedding!r} needs the reconstructed "
            "surface: call features.embed_video(seq, mesh, config) (video_embedding is the appearance part)"
        )
    if len(seq) == 0:
        raise InputError(f"sequence {seq.video_id}: no frames to embed")
    ext = extractor or get_extractor(config.backend, **config.extractor_options())
    S = ext.input_size(config.image_size, config.image_size)[0]
    return pool_embedding(ext.global_features(embedding_frames(seq, config, S)))


def combine_embeddings(appearance: np.ndarray | None, shape: np.ndarray | None, shape_weight: float) -> np.ndarray:
    """(Da + Ds,) unit vector [sqrt(1 - w) a / |a|, sqrt(w) s / |s|]: the cosine similarity of two
    such vectors is (1 - w) cos(a, a') + w cos(s, s'). Either part may be None (then it is the other
    part alone, normalised)."""
    parts = []
    for v, wt in ((appearance, 1.0 - shape_weight), (shape, shape_weight)):
        if v is None:
            continue
        v = np.asarray(v, dtype=np.float64).reshape(-1)
        n = np.linalg.norm(v)
        if not np.isfinite(n) or n == 0:
            raise InputError("embedding: a part of the video embedding is zero or not finite")
        parts.append((v / n) * (np.sqrt(wt) if appearance is not None and shape is not None else 1.0))
    if not parts:
        raise InputError("embedding: nothing to combine (no appearance and no shape part)")
    out = np.concatenate(parts)
    return (out / np.linalg.norm(out)).astype(np.float32)


def surface_shape_descriptor(mesh, config: FeatureConfig) -> np.ndarray:
    """The shape part of the embedding: `features.shape.shape_descriptor` of the surface mesh
    (any object with `vertices` and `faces`, e.g. a SurfaceMesh or a FeaturedSurface)."""
    from every9d.features.shape import shape_descriptor

    return shape_descriptor(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64), config.shape)


def embed_video(
    seq,
    mesh,
    config: FeatureConfig | None = None,
    extractor: Extractor | None = None,
    appearance: np.ndarray | None = None,
) -> np.ndarray:
    """The video embedding that `FeatureConfig.embedding` asks for (the one clustering should use).

    "appearance": `video_embedding(seq)`; "shape": the shape descriptor of `mesh` (the video's
    reconstructed surface); "appearance+shape": both, combined by `combine_embeddings` with
    `config.shape_weight`. `appearance` reuses an already computed appearance embedding.

    `featurize_video` calls it (so the pipeline honours the choice) and keys the cached embedding on the
    surface too when `config.embedding != "appearance"`.
    """
    import dataclasses

    config = config or FeatureConfig()
    app = None
    if config.embedding != "shape":
        app = (
            appearance
            if appearance is not None
            else video_embedding(seq, dataclasses.replace(config, embedding="appearance"), extractor)
        )
    if config.embedding == "appearance":
        return np.asarray(app, dtype=np.float32)
    if mesh is None:
        raise InputError(
            f"sequence {seq.video_id}: FeatureConfig.embedding={config.embedding!r} needs the "
            "reconstructed surface, none was given"
        )
    shp = surface_shape_descriptor(mesh, config)
    return combine_embeddings(app, shp, config.shape_weight)


# ---- cached per-video features --------------------------------------------------------------------
def _digest(*arrays) -> str:
    import hashlib

    h = hashlib.sha1()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str((a.dtype.str, a.shape)).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def recon_inputs_key(seq, recon) -> dict:
    """What a video's features depend on besides the configs: its frames' content and its reconstruction
    (cameras and masked cloud), so that an upstream change recomputes."""
    from every9d.data.sequence import sequence_fingerprint

    cams = [np.concatenate([c.K.ravel(), c.R.ravel(), c.t.ravel(), [c.width, c.height]]) for c in recon.cameras]
    return {
        "video_id": seq.video_id,
        "data": sequence_fingerprint(seq),
        "cameras": _digest(np.asarray(recon.frame_numbers), np.asarray(cams, dtype=np.float64).reshape(-1)),
        "object_points": _digest(np.asarray(recon.object_points, np.float32)),
    }


def embedding_key(seq, config: FeatureConfig) -> dict:
    """A "frames" embedding depends on the frames, backend, input size and crop only (not on the
    reconstruction or projection settings): changing those reuses it."""
    from every9d.data.sequence import sequence_fingerprint

    return {
        "video_id": seq.video_id,
        "data": sequence_fingerprint(seq),
        "frames": _digest(seq.frame_numbers),
        "backend": config.backend,
        "backend_options": config.backend_options,
        "image_size": config.image_size,
        "embedding_frames": config.embedding_frames,
        "embedding_crop": config.embedding_crop and seq.masks is not None,
        "crop_margin": config.crop_margin,
        "background": [config.background, config.background_dilation]
        if config.embedding_crop and seq.masks is not None
        else None,
    }


@dataclass(frozen=True)
class VideoFeatures:
    """A video's featured surface and its embedding (D,), with the artifact files they were read from or
    written to (None without a cache folder) and whether each came from the cache."""

    surface: FeaturedSurface
    embedding: np.ndarray
    surface_file: Path | None = None
    embedding_file: Path | None = None
    hits: dict = field(default_factory=dict)


def surface_seen_volume(recon, vertices, resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """(seen (G, G, G), box (2, 3)): where the reconstruction's cameras saw, over the surface's vertex box
    grown by 15% of its diagonal on every side (room for a placement's overhang)."""
    from every9d.reconstruction.seen_volume import seen_volume

    V = np.asarray(vertices, np.float64)
    lo, hi = V.min(0), V.max(0)
    grow = 0.15 * float(np.linalg.norm(hi - lo))
    lo, hi = lo - grow, hi + grow
    points = recon.object_points if recon.object_points is not None else np.zeros((0, 3))
    return seen_volume(recon.cameras, points, lo, hi, resolution), np.stack([lo, hi])


def featurize_video(
    seq,
    recon,
    config: FeatureConfig | None = None,
    cache_dir: str | Path | None = None,
    *,
    surface: SurfaceConfig | None = None,
    mesh=None,
    extractor: Extractor | None = None,
) -> VideoFeatures:
    """The one featurization path (the pipeline, the benchmarks and the API all call this):
    reconstruction -> coarse surface (`build_surface` of the masked cloud with `surface`, unless `mesh`
    is given) -> multi-view features on its vertices (`project_features`) and the video embedding
    (`video_embedding`, or pooled from the projection's own forward pass when
    `config.embedding_source == "projection"`: one network pass per video instead of two).

    With `cache_dir`, both are artifacts there (`features_<video>-<key>.npz`, `embedding_<video>-<key>.npy`)
    keyed by the configs and digests of the inputs (frames, cameras, masked cloud, mesh), so a config or
    an upstream change recomputes and a rerun loads; on a hit nothing is built (not even the mesh).
    The network is `extractor`, else the process' shared one for `config` (`get_extractor`).
    """
    import dataclasses

    from every9d.cache import cached, config_key
    from every9d.features.projection import project_features
    from every9d.reconstruction.alpha_shape import build_surface

    config = config or FeatureConfig()
    surface_config = surface or SurfaceConfig()
    ext = (
        (lambda: extractor)
        if extractor is not None
        else (lambda: get_extractor(config.backend, **config.extractor_options()))
    )
    inputs = recon_inputs_key(seq, recon)
    inputs["mesh"] = (
        _digest(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64))
        if mesh is not None
        else {"surface": config_key(surface_config)}
    )
    if mesh is not None and surface_config.seen_resolution is not None:  # else in the surface config's key
        inputs["seen_resolution"] = surface_config.seen_resolution
    shared = config.embedding_source == "projection"
    pooled: list[np.ndarray] = []

    def compute_surface() -> FeaturedSurface:
        m = the_mesh()
        if not shared:
            surf = project_features(seq, recon, m, config, extractor=ext())
        else:
            surf, glob = project_features(seq, recon, m, config, extractor=ext(), with_global=True)
            pooled.append(pool_from_projection(glob, config))
        if surface_config.seen_resolution is not None:
            surf.seen, surf.seen_box = surface_seen_volume(recon, surf.vertices, surface_config.seen_resolution)
        return surf

    meshes: list = []

    def the_mesh():
        if mesh is not None:
            return mesh
        if not meshes:
            meshes.append(build_surface(recon.object_points, surface_config))
        return meshes[0]

    def appearance_embedding() -> np.ndarray:
        if not shared:
            return video_embedding(seq, dataclasses.replace(config, embedding="appearance"), extractor=ext())
        if not pooled:  # surface came from the cache: one projection pass for the descriptors
            pooled.append(
                pool_from_projection(
                    project_features(seq, recon, the_mesh(), config, extractor=ext(), with_global=True)[1], config
                )
            )
        return pooled[0]

    def compute_embedding() -> np.ndarray:
        # FeatureConfig.embedding: appearance, the surface's shape descriptor, or both (embed_video)
        app = None if config.embedding == "shape" else appearance_embedding()
        if config.embedding == "appearance":
            return app
        return embed_video(seq, the_mesh(), config, appearance=app)

    name = _safe(seq.video_id)
    surface_key = {"config": config, "inputs": inputs}
    emb_key = surface_key if shared else embedding_key(seq, config)
    if config.embedding != "appearance" and not shared:  # the shape part depends on the surface too
        emb_key = {
            **emb_key,
            "embedding": config.embedding,
            "shape_weight": config.shape_weight,
            "shape": config.shape,
            "mesh": inputs["mesh"],
            "inputs": inputs,
        }
    if cache_dir is None:
        surf, emb = compute_surface(), compute_embedding()
        return VideoFeatures(surf, np.asarray(emb, np.float32), hits={"surface": False, "embedding": False})
    cache_dir = Path(cache_dir)
    surf, hit_s = cached(
        cache_dir,
        f"features_{name}",
        surface_key,
        compute_surface,
        save=lambda x, p: x.save(p),
        load=FeaturedSurface.load,
        ext="npz",
        version=FEATURES_VERSION,
    )
    emb, hit_e = cached(
        cache_dir,
        f"embedding_{name}",
        emb_key,
        lambda: np.asarray(compute_embedding(), np.float32),
        save=lambda e, p: np.save(p, e),
        load=_load_embedding,
        ext="npy",
        version=FEATURES_VERSION,
    )
    return VideoFeatures(
        surf,
        emb,
        surface_file=cache_dir / f"features_{name}-{config_key(surface_key, FEATURES_VERSION)}.npz",
        embedding_file=cache_dir / f"embedding_{name}-{config_key(emb_key, FEATURES_VERSION)}.npy",
        hits={"surface": hit_s, "embedding": hit_e},
    )


# Part of every feature artifact's key: bump when what featurize_video computes changes.
FEATURES_VERSION = "2"


def _load_embedding(path: Path) -> np.ndarray:
    from every9d.cache import ArtifactError

    try:
        return np.load(path, allow_pickle=False).astype(np.float32).reshape(-1)
    except (OSError, ValueError) as exc:
        raise ArtifactError(f"{path}: not a readable embedding ({exc})") from exc


def load_embedding(path: Path) -> np.ndarray:
    """A video embedding artifact (D,) float32."""
    return _load_embedding(Path(path))


def _safe(video_id: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in video_id)


def pool_from_projection(globals_: np.ndarray, config: FeatureConfig) -> np.ndarray:
    """Embedding from the projection crops' global descriptors (`embedding_frames` of them, uniformly)."""
    from every9d.data.sequence import uniform_indices

    if len(globals_) == 0:
        raise InputError("embedding: no projection crops to pool (no vertex was visible in any frame)")
    return pool_embedding(globals_[uniform_indices(len(globals_), config.embedding_frames)])
