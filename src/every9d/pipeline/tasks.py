"""The work items of the per-video stages, as frozen task/result dataclasses, and the worker functions
that run them (in this process, a pool worker or a Ray task: tasks pickle; results carry `Similarity`
and arrays, never lists).

Workers write their artifacts atomically into the video's folder and return what the driver records;
they never touch the workspace database.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from every9d.alignment.config import AlignConfig
from every9d.alignment.consistency import ConsistencyConfig
from every9d.alignment.multi import MultiConfig
from every9d.errors import InputError
from every9d.geometry import Similarity
from every9d.pipeline.artifacts import ARTIFACT_VERSION, AlignResult, PairAlignment, VideoArtifacts, artifact_name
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
    posed: int = 0  # frames with a camera: the reconstruction's and those registered to it afterwards
    unregistered: int = 0  # frames an SfM backend tried to register afterwards and could not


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
    recon, hit_r = cached(
        vdir,
        "recon",
        recon_key,
        lambda: reconstruct(seq, cfg.reconstruction),
        lambda r, p: r.save(p),
        ObjectReconstruction.load,
        version=ARTIFACT_VERSION,
    )
    feats = featurize_video(seq, recon, cfg.features, vdir, surface=cfg.surface)
    emb = feats.embedding
    if not np.all(np.isfinite(emb)) or not np.linalg.norm(emb) > 0:
        raise InputError(f"sequence {seq.video_id}: its video embedding is zero or not finite")
    assert feats.surface_file is not None and feats.embedding_file is not None
    return ReconstructResult(
        video_id=task.video_id,
        artifacts=VideoArtifacts(
            artifact_name("recon", recon_key, "npz"), feats.surface_file.name, feats.embedding_file.name
        ),
        category=seq.category,
        n_frames=len(seq),
        registered=len(recon.frame_numbers),
        vertices=feats.surface.n_vertices,
        cached=(hit_r, bool(feats.hits["surface"]), bool(feats.hits["embedding"])),
        posed=len(recon.frame_numbers) + len(recon.extra_frame_numbers),
        unregistered=len(recon.stats.get("other_frames", {}).get("without_camera", [])),
    )


def pair_artifact(config: AlignConfig | dict, src_surface: str, reference: str, ref_surface: str) -> str:
    """Cache file name (in the source's folder) of one pair's alignment: the config and the two surface
    files (`config` may be given as `every9d.cache.key_form(config)`: the same name)."""
    key = {"alignment": config, "src": Path(src_surface).name, "ref": reference, "ref_surface": Path(ref_surface).name}
    return artifact_name("pair", key, "json")


def pair_path(config: AlignConfig | dict, src_surface: str | Path, reference: str, ref_surface: str | Path) -> Path:
    """Where one pair's alignment file is: `pair_artifact` in the source's folder."""
    return Path(src_surface).parent / pair_artifact(config, str(src_surface), reference, str(ref_surface))


class PairCache:
    """`alignment.align_many` with every pair's result kept as a `PairAlignment` file in the source's
    folder. The steps share pairs: the reference choice aligns a sample of the cluster to each candidate
    and the align stage the same members to the chosen one; the cycle checks align members to one
    another, as the reference choice did to its candidates; workspaces sharing artifacts (the demo's
    design rows, a rerun with other settings) align the same pairs. Each is computed once. Alignment is
    deterministic per pair (its RANSAC draws are seeded per call), so a cached pair is the pair
    recomputed. `surfaces` maps each video id to its surface file; a surface it does not name
    is aligned uncached. `hits` and `computed` count pairs. `AlignConfig.pair_cache` False turns it into
    plain `align_many` (`benchmarks/bench_pair_cache.py`'s baseline)."""

    def __init__(self, surfaces: Mapping[str, str], config: AlignConfig):
        from every9d.cache import key_form

        self.surfaces = dict(surfaces) if config.pair_cache else {}
        self.config = config
        self._key = key_form(config)
        self.hits = 0
        self.computed = 0

    @property
    def counts(self) -> tuple[int, int]:
        """(pairs read from their files, pairs computed) so far."""
        return self.hits, self.computed

    def path(self, src_id: str, ref_id: str) -> Path | None:
        src, ref = self.surfaces.get(src_id), self.surfaces.get(ref_id)
        if src is None or ref is None:
            return None
        return pair_path(self._key, src, ref_id, ref)

    def __call__(self, srcs, ref, config: AlignConfig | None = None) -> list:
        """`align_many(srcs, ref, config)`, each pair read from its file when there is one."""
        from every9d.alignment.align import align_many

        if config is not None and config != self.config:
            return align_many(srcs, ref, config)  # another config: not this cache's pairs
        srcs = list(srcs)
        paths = [self.path(getattr(s, "video_id", ""), ref.video_id) for s in srcs]
        out: list = [None] * len(srcs)
        for i, p in enumerate(paths):
            if p is not None and p.is_file():
                try:
                    out[i] = PairAlignment.load(p).alignment
                    self.hits += 1
                except InputError:  # unreadable: stays None, recomputed and rewritten below
                    pass
        todo = [i for i, a in enumerate(out) if a is None]
        for i, a in zip(todo, align_many([srcs[i] for i in todo], ref, self.config) if todo else []):
            out[i] = a
            self.computed += 1
            p = paths[i]
            if p is not None:
                PairAlignment(a).save(p)
        return out


@dataclass(frozen=True)
class OtherReference:
    """A further candidate reference of a video (multi-reference alignment): its surface and its pose,
    annotated (another cluster's reference) or verified (a video accepted in an earlier iteration)."""

    reference: str
    ref_surface: str
    ref_world_from_obj: Similarity


@dataclass(frozen=True)
class AlignTask:
    """Align `video_id` to `reference` and propagate the reference's annotation `ref_world_from_obj`
    (world:<reference>_from_obj). With `others` (multi-reference alignment) the video is aligned to its
    own reference and to each of them, and `multi` picks the winner, whose annotation is propagated;
    `similarities` are the video's embedding similarities to `reference` and to each of `others`
    (`MultiConfig.closer_compete`; empty when unused). Paths are absolute; `artifact` is the result's
    cache file."""

    video_id: str
    reference: str
    artifact: str
    src_surface: str
    src_recon: str
    ref_surface: str
    ref_world_from_obj: Similarity
    config: AlignConfig
    others: tuple[OtherReference, ...] = ()
    multi: MultiConfig = MultiConfig()
    similarities: tuple[float, ...] = ()
    category: str = ""  # the video's, for a symmetry-aware second opinion ("" = no symmetry)


def align_video(task: AlignTask) -> AlignResult:
    """Worker: align, propagate, cache the result as JSON next to the source's artifacts."""
    path = Path(task.artifact)
    if path.exists():
        return AlignResult.load(path)
    from every9d.alignment.propagate import propagate
    from every9d.features.featured_surface import FeaturedSurface
    from every9d.reconstruction.types import ObjectReconstruction

    src = FeaturedSurface.load(task.src_surface)
    ref = FeaturedSurface.load(task.ref_surface)
    files = {src.video_id: task.src_surface, ref.video_id: task.ref_surface}
    files.update((o.reference, o.ref_surface) for o in task.others)
    pairs = PairCache(files, task.config)
    reference, annotation = task.reference, task.ref_world_from_obj
    refs = [ref]
    if not task.others:
        a = pairs([src], ref)[0]
        scores = a.scores()
    else:
        from every9d.alignment.multi import align_to_references

        refs = [ref] + [FeaturedSurface.load(o.ref_surface) for o in task.others]
        poses = [task.ref_world_from_obj, *(o.ref_world_from_obj for o in task.others)]
        multi = align_to_references(src, refs, task.config, task.multi, task.similarities or None, pairs, poses)
        a = multi.best
        if multi.ok:
            reference = multi.reference_id
            annotation = next((o.ref_world_from_obj for o in task.others if o.reference == reference), annotation)
        scores = {**a.scores(), "candidates": multi.to_dict()["candidates"]}
    if not a.ok or a.ref_from_src is None:
        result = AlignResult(task.video_id, reference, False, a.reason or "not ok", float(a.confidence), scores)
    else:
        _, cameras = ObjectReconstruction.load_cameras(task.src_recon)
        prop = propagate(src, cameras, a, annotation)
        chosen = next(r for r in refs if r.video_id == reference)
        reversal, confidence = pose_confidence_of(src, chosen, a, annotation, task.config)
        second = None
        if task.config.second_opinion:
            second = second_opinion(src, chosen, cameras, a, annotation, task.config, task.category, reversal)
        scores = {**scores, "pair_confidence": float(a.confidence)}
        if reversal is not None:
            scores["reversal_gap"] = float(reversal.total - a.total)
        result = AlignResult(
            task.video_id,
            reference,
            True,
            "",
            confidence,
            scores,
            a.ref_from_src,
            prop.world_from_obj,
            prop.extent,
            len(cameras),
            second=second,
        )
    result.save(path)
    return replace(result, pairs=pairs.counts)


def pose_confidence_of(src, ref, alignment, annotation, config: AlignConfig):
    """(the TOP reversal of the alignment, `align.reversal_of`, or None where it cannot be placed; the
    confidence of the propagated pose, `confidence.pose_confidence`, or the pair's where there is no reversal)."""
    from every9d.alignment.align import AlignmentFailure, reversal_of
    from every9d.alignment.confidence import pose_confidence

    try:
        reversal = reversal_of(src, ref, alignment, annotation.R, config)
    except AlignmentFailure:
        return None, float(alignment.confidence)
    c = pose_confidence(
        alignment.confidence_features(), reversal.total - alignment.total, config.pose_confidence_weights
    )
    return reversal, (float(alignment.confidence) if math.isnan(c) else c)


def second_opinion(
    src, ref, cameras, alignment, annotation, config: AlignConfig, category: str = "", reversal=None
) -> dict | None:
    """The second placement of `src` (`alignment.second_placement`: another channel set's, or the TOP
    reversal, `reversal` where it was placed already) propagated like the chosen one: {"kind",
    "world_from_obj", "extent", "total"}, or None where it cannot be placed."""
    from every9d.alignment.align import AlignmentFailure, second_placement
    from every9d.alignment.propagate import propagate
    from every9d.orientation.symmetry import group_for

    try:
        group = group_for(category) if category else None
    except InputError:  # a category without a rule: compared as if it had no symmetry
        group = None
    try:
        alt = second_placement(src, ref, alignment, annotation.R, config, group, reversal=reversal)
        prop = propagate(src, cameras, alt, annotation)
    except (AlignmentFailure, InputError):
        return None
    total = None if math.isnan(alt.total) else float(alt.total)
    return {"kind": alt.kind, "world_from_obj": prop.world_from_obj, "extent": prop.extent, "total": total}


def align_artifact(
    config: AlignConfig | dict,
    src_surface: str,
    reference: str,
    ref_surface: str,
    annotation: Similarity,
    extent: np.ndarray,
    others: tuple[OtherReference, ...] = (),
    multi: MultiConfig | None = None,
    similarities: tuple[float, ...] = (),
    pose_confidence_weights: tuple[float, ...] | None = None,
) -> str:
    """The cache file name of one alignment: every input that changes its result is in the key. `config`
    may be given as `every9d.cache.key_form(config)` (the same name; a stage naming many pairs computes
    that once), and then `pose_confidence_weights` (in no pair's key) must be given beside it.
    Single-reference alignments keep the key they had before multi-reference existed."""
    if pose_confidence_weights is None:
        if not isinstance(config, AlignConfig):
            raise TypeError("align_artifact: a key form needs pose_confidence_weights beside it")
        pose_confidence_weights = config.pose_confidence_weights
    key = {
        "alignment": config,
        "src": src_surface,
        "ref": reference,
        "ref_surface": ref_surface,
        "annotation": annotation.to_dict(),
        "extent": np.asarray(extent, float).tolist(),
        "pose_confidence": [float(w) for w in pose_confidence_weights],
    }
    if others:
        key["others"] = [[o.reference, Path(o.ref_surface).name, o.ref_world_from_obj.to_dict()] for o in others]
        key["multi"] = multi or MultiConfig()
    if similarities:
        key["similarities"] = list(similarities)
    return artifact_name("align", key, "json")


@dataclass(frozen=True)
class ConsistencyTask:
    """The cycle checks of one cluster (`video_id` is its reference): `members` are the aligned videos
    with their surface files, `ref_from_src` transforms and confidences; `artifact` caches the result.
    `ref_world_from_obj` (the reference's annotation) propagates the placements the cycles vote for."""

    video_id: str
    artifact: str
    members: tuple[str, ...]
    surfaces: tuple[str, ...]
    ref_from: tuple[Similarity, ...]
    confidences: tuple[float, ...]
    ref_surface: str
    config: ConsistencyConfig
    align_config: AlignConfig
    ref_world_from_obj: Similarity | None = None


@dataclass(frozen=True)
class CycleCorrection:
    """A member whose cycles outvoted its own alignment (`alignment.consistency`): the placement they
    agree on, `ref_from_src` (world:<reference>_from_world:<video>), the partner it came through, and
    the reference's pose propagated with it (world:<video>_from_obj, extent)."""

    video_id: str
    via: str
    ref_from_src: Similarity
    world_from_obj: Similarity
    extent: np.ndarray

    def to_dict(self) -> dict:
        return {
            "video_id": self.video_id,
            "via": self.via,
            "ref_from_src": self.ref_from_src.to_dict(),
            "world_from_obj": self.world_from_obj.to_dict(),
            "extent": np.asarray(self.extent, float).tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict) -> CycleCorrection:
        return cls(
            str(d["video_id"]),
            str(d["via"]),
            Similarity.from_dict(d["ref_from_src"]),
            Similarity.from_dict(d["world_from_obj"]),
            np.asarray(d["extent"], float),
        )


@dataclass(frozen=True)
class ConsistencyResult:
    """(video_id, checks, inconsistent, flagged) per member of the cluster of reference `video_id`,
    and the members whose placement the cycles' vote changed."""

    video_id: str
    members: tuple[tuple[str, int, int, bool], ...]
    corrections: tuple[CycleCorrection, ...] = ()
    pairs: tuple[int, int] = field(default=(0, 0), compare=False)  # as `AlignResult.pairs`: not saved

    SCHEMA = "every9d.cycle_checks"
    VERSION = 2

    def save(self, path: str | Path) -> None:
        from every9d.cache import save_json

        save_json(
            path,
            self.SCHEMA,
            self.VERSION,
            {
                "reference": self.video_id,
                "members": [list(m) for m in self.members],
                "corrections": [c.to_dict() for c in self.corrections],
            },
        )

    @classmethod
    def load(cls, path: str | Path) -> ConsistencyResult:
        from every9d.cache import load_json

        d = load_json(path, cls.SCHEMA, (1, cls.VERSION))  # version 1: no vote, no corrections
        return cls(
            d["reference"],
            tuple((str(v), int(n), int(b), bool(f)) for v, n, b, f in d["members"]),
            tuple(CycleCorrection.from_dict(c) for c in d.get("corrections", [])),
        )


def check_consistency(task: ConsistencyTask) -> ConsistencyResult:
    """Worker: `alignment.consistency.check_cluster` of one cluster, cached as JSON."""
    path = Path(task.artifact)
    if path.exists():
        return ConsistencyResult.load(path)
    from every9d.alignment.consistency import check_cluster
    from every9d.features.featured_surface import FeaturedSurface

    surfaces = {v: FeaturedSurface.load(p) for v, p in zip(task.members, task.surfaces)}
    pairs = PairCache(dict(zip(task.members, task.surfaces)), task.align_config)
    cons = check_cluster(
        task.video_id,
        surfaces,
        dict(zip(task.members, task.ref_from)),
        dict(zip(task.members, task.confidences)),
        task.config,
        task.align_config,
        reference_surface=FeaturedSurface.load(task.ref_surface),
        align_fn=pairs,
    )
    corrections = []
    if task.ref_world_from_obj is not None:
        from every9d.alignment.propagate import propagate

        for m in cons.members:
            if m.ref_from_src is not None:
                # the box is refit from the member's points; the per-frame poses are not stored here
                prop = propagate(surfaces[m.video_id], [], m, task.ref_world_from_obj)
                corrections.append(CycleCorrection(m.video_id, m.via, m.ref_from_src, prop.world_from_obj, prop.extent))
    result = ConsistencyResult(
        task.video_id,
        tuple((m.video_id, m.n_checks, m.n_inconsistent, m.flagged) for m in cons.members),
        tuple(corrections),
    )
    result.save(path)
    return replace(result, pairs=pairs.counts)


def consistency_artifact(config: ConsistencyConfig, align_config: AlignConfig | dict, members: list[tuple]) -> str:
    """Cache file name of a cluster's cycle checks: the configs and, per member, what the checks read."""
    return artifact_name("cycles", {"consistency": config, "alignment": align_config, "members": members}, "json")


@dataclass(frozen=True)
class ReferenceChoiceTask:
    """The reference choice of one cluster (`video_id` is its medoid): align every member of
    `samples[i]` to `candidates[i]` (`clustering.reference_plan`); `surfaces` maps every video named
    to its surface file; `artifact` caches the result."""

    video_id: str
    artifact: str
    candidates: tuple[str, ...]
    samples: tuple[tuple[str, ...], ...]
    surfaces: tuple[tuple[str, str], ...]
    align_config: AlignConfig


@dataclass(frozen=True)
class ReferenceChoice:
    """Each candidate's score (mean confidence of the alignments of its sample to it; a failed one
    counts 0) and the chosen reference (`clustering.pick_reference`)."""

    video_id: str
    candidates: tuple[str, ...]
    scores: tuple[float, ...]
    chosen: str
    pairs: tuple[int, int] = field(default=(0, 0), compare=False)  # as `AlignResult.pairs`: not saved

    SCHEMA = "every9d.reference_choice"
    VERSION = 1

    def save(self, path: str | Path) -> None:
        from every9d.cache import save_json

        save_json(
            path,
            self.SCHEMA,
            self.VERSION,
            {
                "medoid": self.video_id,
                "candidates": list(self.candidates),
                "scores": list(self.scores),
                "chosen": self.chosen,
            },
        )

    @classmethod
    def load(cls, path: str | Path) -> ReferenceChoice:
        from every9d.cache import load_json

        d = load_json(path, cls.SCHEMA, (cls.VERSION,))
        return cls(str(d["medoid"]), tuple(map(str, d["candidates"])), tuple(map(float, d["scores"])), str(d["chosen"]))


def choose_reference(task: ReferenceChoiceTask) -> ReferenceChoice:
    """Worker: run a cluster's reference-choice alignments (each surface loaded once), cached as JSON."""
    path = Path(task.artifact)
    if path.exists():
        return ReferenceChoice.load(path)
    from every9d.clustering import pick_reference
    from every9d.features.featured_surface import FeaturedSurface

    files = dict(task.surfaces)
    loaded: dict[str, FeaturedSurface] = {}

    def surface(vid: str) -> FeaturedSurface:
        if vid not in loaded:
            loaded[vid] = FeaturedSurface.load(files[vid])
        return loaded[vid]

    pairs = PairCache(files, task.align_config)  # the align stage reads the chosen one's sample back
    scores = []
    for cand, sample in zip(task.candidates, task.samples):
        conf = [float(a.confidence) if a.ok else 0.0 for a in pairs([surface(m) for m in sample], surface(cand))]
        scores.append(float(np.mean(conf)) if conf else 0.0)
    result = ReferenceChoice(
        task.video_id, task.candidates, tuple(scores), str(pick_reference(list(task.candidates), scores))
    )
    result.save(path)
    return replace(result, pairs=pairs.counts)


def reference_choice_artifact(align_config: AlignConfig | dict, plan: list, surfaces: list) -> str:
    """Cache file name of a cluster's reference choice: the alignment config, the plan and the surfaces."""
    return artifact_name("refchoice", {"alignment": align_config, "plan": plan, "surfaces": surfaces}, "json")
