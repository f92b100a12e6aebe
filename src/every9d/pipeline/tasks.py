"""The work items of the per-video stages, as frozen task/result dataclasses, and the worker functions
that run them (in this process, a pool worker or a Ray task: tasks pickle; results carry `Similarity`
and arrays, never lists).

Workers write their artifacts atomically into the video's folder and return what the driver records;
they never touch the workspace database.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from every9d.alignment.config import AlignConfig
from every9d.errors import InputError
from every9d.geometry import Similarity
from every9d.pipeline.artifacts import ARTIFACT_VERSION, AlignResult, VideoArtifacts, artifact_name
from every9d.pipeline.config import PipelineConfig


@dataclass(frozen=True)
class ReconstructTask:
    video_id: str
    data_root: str
    format: str
    video_dir: str
    config: PipelineConfig


@dataclass(frozen=True)
class ReconstructResult:
    video_id: str
    artifacts: VideoArtifacts
    category: str
    n_frames: int
    registered: int
    vertices: int
    cached: tuple[bool, bool, bool]  # (reconstruction, surface, embedding) came from the cache


def reconstruct_video(task: ReconstructTask) -> ReconstructResult:
    """Reconstruct one video, then featurize it (`every9d.features.featurize_video`); all cached."""
    from every9d.cache import cached
    from every9d.data.loaders import load_sequence
    from every9d.data.sequence import sequence_fingerprint
    from every9d.features import featurize_video
    from every9d.reconstruction.run import reconstruct
    from every9d.reconstruction.types import ObjectReconstruction

    cfg = task.config
    vdir = Path(task.video_dir)
    seq = load_sequence(task.data_root, task.format, task.video_id, cfg.data)
    recon_key = {"reconstruction": cfg.reconstruction, "loader": cfg.data, "data": sequence_fingerprint(seq)}
    recon, hit_r = cached(vdir, "recon", recon_key, lambda: reconstruct(seq, cfg.reconstruction),
                          lambda r, p: r.save(p), ObjectReconstruction.load, version=ARTIFACT_VERSION)
    feats = featurize_video(seq, recon, cfg.features, vdir, surface=cfg.surface)
    emb = feats.embedding
    if not np.all(np.isfinite(emb)) or not np.linalg.norm(emb) > 0:
        raise InputError(f"sequence {seq.video_id}: its video embedding is zero or not finite")
    assert feats.surface_file is not None and feats.embedding_file is not None
    return ReconstructResult(
        video_id=task.video_id,
        artifacts=VideoArtifacts(artifact_name("recon", recon_key, "npz"), feats.surface_file.name, feats.embedding_file.name),
        category=seq.category,
        n_frames=len(seq),
        registered=len(recon.frame_numbers),
        vertices=feats.surface.n_vertices,
        cached=(hit_r, bool(feats.hits["surface"]), bool(feats.hits["embedding"])),
    )


@dataclass(frozen=True)
class AlignTask:
    """Align `video_id` to `reference` and propagate the reference's annotation `ref_world_from_obj`
    (world:<reference>_from_obj). Paths are absolute; `artifact` is the result's cache file."""

    video_id: str
    reference: str
    artifact: str
    src_surface: str
    src_recon: str
    ref_surface: str
    ref_world_from_obj: Similarity
    config: AlignConfig


def align_video(task: AlignTask) -> AlignResult:
    """Worker: align, propagate, cache the result as JSON next to the source's artifacts."""
    path = Path(task.artifact)
    if path.exists():
        return AlignResult.load(path)
    from every9d.alignment.align import align
    from every9d.alignment.propagate import propagate
    from every9d.features.surface import FeaturedSurface
    from every9d.reconstruction.types import ObjectReconstruction

    src = FeaturedSurface.load(task.src_surface)
    ref = FeaturedSurface.load(task.ref_surface)
    a = align(src, ref, task.config)
    if not a.ok or a.ref_from_src is None:
        result = AlignResult(task.video_id, task.reference, False, a.reason or "not ok", float(a.confidence), a.scores())
    else:
        _, cameras = ObjectReconstruction.load_cameras(task.src_recon)
        prop = propagate(src, cameras, a, task.ref_world_from_obj)
        result = AlignResult(task.video_id, task.reference, True, "", float(a.confidence), a.scores(), a.ref_from_src,
                             prop.world_from_obj, prop.extent, len(cameras))
    result.save(path)
    return result


def align_artifact(config: AlignConfig | dict, src_surface: str, reference: str, ref_surface: str,
                   annotation: Similarity, extent: np.ndarray) -> str:
    """The cache file name of one alignment: every input that changes its result is in the key. `config`
    may be given as `every9d.cache.key_form(config)` (the same name; a stage naming many pairs computes
    that once)."""
    key = {"alignment": config, "src": src_surface, "ref": reference, "ref_surface": ref_surface,
           "annotation": annotation.to_dict(), "extent": np.asarray(extent, float).tolist()}
    return artifact_name("align", key, "json")
