"""The demo's design table (the paper's Table 2) driven through the library, for variants the
pipeline does not run yet: other video embeddings (appearance + shape), multi-reference
alignment (m nearest references, most confident kept) and the cluster consistency checks.

It reads a finished demo workspace (`every9d demo --out OUT` -> OUT/ws) for the per-video
artifacts (featured surface, embedding), the categories and the bad-video flags, and the world's
ground truth for the simulated annotator and verifier, then reruns the loop of each design row in
memory with the same rules as `every9d.pipeline.simulation`:

- iteration i clusters its pool (all reconstructed videos, then the skipped ones) with
  `spherical_kmeans(k = budget, seed = demo seed + i - 1)` of the centred embeddings
  (`--center 1`, `KMeansConfig.center`) or groups it by category, and picks each cluster's
  medoid or a random member (`select_references`, same seed); a medoid is then refined by
  alignment as the cluster stage does (`--alignable C:S`; default: the workspace's
  `PipelineConfig.references`, or the plain medoid for workspaces made before that existed);
- a bad reference is filtered; every other reference is annotated with its ground truth;
- every other video is aligned to its cluster's reference (m = 1) or to its m nearest annotated
  references, keeping the most confident (`alignment.multi`); a video whose own reference was
  filtered is skipped (m = 1) or uses its m nearest others; from iteration 2 on, also to its
  `--verified` nearest videos accepted earlier (their accepted poses; `MultiConfig.verified`),
  the own reference kept at `--keep-own` confidence as `alignment.multi.choose` does;
- the verifier filters bad videos, accepts errors <= 30 deg (symmetry-aware) and skips the rest.
Acc@30 is the mean over categories of the share of non-bad videos whose final pose is within 30
deg (a video without a pose counts as wrong), which is what the demo's evaluator computes when
every frame of a video has the same error (rigid propagation).

Two further rules of the later iterations, measured here (benchmarks/RESULTS.md, "Two rules for the
second iteration's candidates"): `--closer-compete 1` (`MultiConfig.closer_compete`: the own reference
is kept at `--keep-own` only over candidates less similar to the video than it) and `--exclude-skipped D`
(not in the pipeline: a placement within D degrees of one a person skipped before is not proposed again;
the row also counts the videos skipped again with the placement skipped before). `--whiten off first
all` (`KMeansConfig.whiten`, RESULTS "Whitened embeddings for k-means"): k-means and the medoids of the
first (or every) iteration see the centred embeddings whitened on their leading directions.

With the pipeline's settings (m = 1, its embedding, centring, verified count and reference choice) it reproduces the demo's rows (checked on every run:
`--check` compares with OUT/demo_results.json). Alignments are cached per (source, reference,
AlignConfig) under OUT/bench_design/, so variants rerun only what changed.

    .venv/bin/python benchmarks/bench_design.py OUT --multi 1 2 3 --embedding appearance appearance+shape
    .venv/bin/python benchmarks/bench_design.py OUT1 OUT2 --center 0 1 --verified 0 1
    .venv/bin/python benchmarks/bench_design.py OUT --alignable 1:1 8:8 --reference-quality
    .venv/bin/python benchmarks/bench_design.py OUT --draws 10   # each row's spread over its random draws
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

ACCEPT_DEG = 30.0
DRAW_STRIDE = 1000  # `--draws`: draw d runs with the demo seed + DRAW_STRIDE * d
# alignment statistics kept per pair (candidate confidence features, see alignment/confidence.py)
STATS = ("total", "geo", "app", "inlier_fraction", "cycle_fraction", "mean_cycle_weight", "margin", "shape_similarity")
CACHE_VERSION = "2"


@dataclass
class Video:
    vid: str
    category: str
    bad: bool
    surface_path: Path
    appearance: np.ndarray
    gt_R: np.ndarray  # world_from_obj rotation in the reconstruction's world
    surface: object = None
    shape: np.ndarray | None = None


@dataclass
class World:
    videos: dict[str, Video]
    demo_seed: int
    align_config: object
    kmeans_config: object
    feature_config: object
    multi_config: object
    cache_dir: Path
    reference_config: object = None
    consistency_config: object = None
    stored_embedding: str = "appearance"
    pairs: dict = field(default_factory=dict)
    votes: dict = field(default_factory=dict)  # cluster -> the members its cycle vote moved (this run only)
    new_pairs: int = 0
    read_pairs: int = 0  # read from the pipeline's pair files
    _pipeline_key: object = None

    def surface(self, vid):
        from every9d.features.surface import FeaturedSurface

        v = self.videos[vid]
        if v.surface is None:
            v.surface = FeaturedSurface.load(v.surface_path)
        return v.surface

    def embedding(self, vid, kind: str, shape_weight: float):
        from every9d.features.embedding import combine_embeddings, surface_shape_descriptor

        v = self.videos[vid]
        if kind == "appearance":
            return v.appearance
        if v.shape is None:
            v.shape = surface_shape_descriptor(self.surface(vid), self.feature_config)
        if kind == "shape":
            return v.shape
        return combine_embeddings(v.appearance, v.shape, shape_weight)

    def align(self, src: str, ref: str) -> dict:
        """{"ok", "confidence", "R" (ref_from_src rotation), "features"} of align(src, ref), cached. A
        pair the pipeline aligned under this config (its `pair-*.json`, e.g. the demo's) is read, not
        recomputed."""
        key = f"{src}|{ref}"
        if key not in self.pairs:
            from every9d.alignment import align

            a = self.pipeline_pair(src, ref)
            if a is None:
                a = align(self.surface(src), self.surface(ref), self.align_config)
                self.new_pairs += 1
            else:
                self.read_pairs += 1
            d = a.to_dict()
            self.pairs[key] = {
                "ok": bool(a.ok),
                "confidence": float(a.confidence),
                "R": a.ref_from_src.R.tolist() if a.ok else None,
                "t": a.ref_from_src.t.tolist() if a.ok else None,
                "s": float(a.ref_from_src.scale) if a.ok else None,
                "stats": {k: d[k] for k in STATS} if a.ok else None,
            }
        return self.pairs[key]

    def pipeline_pair(self, src: str, ref: str):
        """The pipeline's `Alignment` of (src, ref) under `align_config`, when its pair file exists."""
        from every9d.cache import key_form
        from every9d.pipeline.artifacts import PairAlignment
        from every9d.pipeline.tasks import pair_path

        if self._pipeline_key is None:
            self._pipeline_key = key_form(self.align_config)
        path = pair_path(self._pipeline_key, self.videos[src].surface_path, ref, self.videos[ref].surface_path)
        return PairAlignment.load(path).alignment if path.is_file() else None

    def ref_from(self, src: str, ref: str):
        """The cached alignment's ref_from_src (world:<ref>_from_world:<src>); the pair must be ok."""
        from every9d.geometry import Similarity

        p = self.align(src, ref)
        return Similarity(np.asarray(p["R"]), np.asarray(p["t"]), p["s"], dst=f"world:{ref}", src=f"world:{src}")

    def align_many(self, srcs, ref, config=None) -> list:
        """`alignment.align_many` for `check_cluster`, from the pair cache (`align` of each source)."""
        from types import SimpleNamespace

        from every9d.geometry import Similarity

        out = []
        for s in srcs:
            p = self.align(s.video_id, ref.video_id)
            T = Similarity(np.asarray(p["R"]), np.asarray(p["t"]), p["s"]) if p["ok"] else None
            out.append(SimpleNamespace(ok=p["ok"], ref_from_src=T, confidence=self.confidence(p)))
        return out

    def confidence(self, pair: dict) -> float:
        """The pair's confidence under the current `AlignConfig.confidence_weights`."""
        from every9d.alignment.confidence import CONFIDENCE_FEATURES, confidence_from_features

        if not pair["ok"]:
            return 0.0
        x = np.array([pair["stats"][f] for f in CONFIDENCE_FEATURES], dtype=np.float64)
        return float(confidence_from_features(x, self.align_config.confidence_weights))

    def save(self):
        self.cache_dir.mkdir(parents=True, exist_ok=True)
        (self.cache_dir / "pairs.json").write_text(json.dumps(self.pairs))


def appearance_part(e: np.ndarray, fc) -> np.ndarray:
    """The appearance embedding of a stored video embedding: the stored vector itself, or, where the
    workspace stored "appearance+shape" (`combine_embeddings`: its last `shape.dim` entries are a
    non-negative block of norm sqrt(shape_weight)), its first part renormalised. Checked on the
    vector, not the config: a workspace made before the default changed holds appearance only."""
    ds = fc.shape.dim
    if len(e) > ds:
        tail = e[-ds:]
        if np.all(tail >= -1e-6) and abs(float(np.linalg.norm(tail)) - np.sqrt(fc.shape_weight)) < 1e-4:
            a = e[:-ds].astype(np.float64)
            return (a / np.linalg.norm(a)).astype(np.float32)
    return e


def stored_kind(ws, world_videos, fc) -> str:
    """What the workspace's embeddings hold ("appearance" or "appearance+shape"), from one vector."""
    vid = next(iter(world_videos))
    e = np.load(ws.video_dir(vid) / ws.artifacts("reconstruct", vid)["embedding"]).astype(np.float32)
    return "appearance+shape" if len(appearance_part(e, fc)) < len(e) else "appearance"


def legacy_medoids(ws) -> bool:
    """Whether the workspace's medoid iterations were clustered before the reference choice existed."""
    infos = [ws.iteration_info(i) for i in ws.iterations()]
    return any(i.reference_method == "medoid" for i in infos) and not any(
        i.reference_method == "medoid+alignment" for i in infos
    )


def legacy_cycle_checks(ws, videos) -> bool:
    """Whether the workspace's cycle checks ran before they voted: its cycle-check files are all version 1
    (then they changed no pose, and the demo's other rows ran without them)."""
    versions = {json.loads(f.read_text()).get("version") for v in videos for f in ws.video_dir(v).glob("cycles-*.json")}
    return bool(versions) and versions == {1}


def load_world(out: Path, overrides: dict | None = None) -> World:
    """A demo output folder (OUT/ws, OUT/demo_results.json) or a workspace folder; ground truth
    from the sequences (synthetic worlds) or, for a held-out world (benchmarks/heldout.py), from
    the annotations file beside its data: <data>/../gt/annotations.jsonl."""
    from every9d.alignment.config import AlignConfig  # noqa: F401
    from every9d.cache import config_key
    from every9d.data.loaders import load_sequence
    from every9d.pipeline.config import PipelineConfig
    from every9d.pipeline.poses import recon_cameras
    from every9d.pipeline.simulation import simulated_annotation
    from every9d.pipeline.workspace import Workspace

    ws = Workspace.open(out / "ws" if (out / "ws").is_dir() else out)
    pc = PipelineConfig.from_dict(ws.config)
    cfgs = {"alignment": pc.alignment, "kmeans": pc.kmeans, "features": pc.features, "multi": pc.multi}
    # artifacts of a workspace made before references were refined by alignment: its plain medoids
    refs_cfg = (
        pc.references if "references" in ws.config or not legacy_medoids(ws) else replace(pc.references, candidates=1)
    )
    gt_file = Path(ws.data_root).parent / "gt" / "annotations.jsonl"
    external = {}
    if gt_file.is_file():
        external = {d["video_id"]: d for d in map(json.loads, gt_file.read_text().splitlines()) if d}
    ac = replace(cfgs["alignment"], **(overrides or {}))
    # the confidence weights only re-score cached statistics: they are not part of the cache key
    cache = (
        ws.path.parent
        / "bench_design"
        / ws.path.name
        / f"{config_key(replace(ac, confidence_weights=()))}-v{CACHE_VERSION}"
    )
    videos = {}
    for vid in ws.done_videos("reconstruct"):
        art = ws.artifacts("reconstruct", vid)
        seq = load_sequence(ws.data_root, ws.format, vid)
        if seq.gt is None and vid in external:
            from every9d.data.sequence import GroundTruth
            from every9d.geometry import Similarity, dataset_frame

            e = external[vid]
            seq.gt = GroundTruth(
                Similarity(np.asarray(e["R"]), np.asarray(e["t"]), 1.0, dst=dataset_frame(vid), src="obj"),
                np.asarray(e["extent"]),
            )
        W, _ = simulated_annotation(seq, *recon_cameras(ws, vid, art))
        videos[vid] = Video(
            vid,
            seq.category,
            bool(seq.meta.get("bad")),
            ws.video_dir(vid) / art["surface"],
            appearance_part(np.load(ws.video_dir(vid) / art["embedding"]).astype(np.float32), cfgs["features"]),
            W.R,
        )
    results = json.loads((out / "demo_results.json").read_text()) if (out / "demo_results.json").exists() else {}
    seed = int(results.get("seed", 0))
    cons = pc.consistency
    if legacy_cycle_checks(ws, videos):
        cons = replace(cons, vote=False)
    world = World(videos, seed, ac, cfgs["kmeans"], cfgs["features"], cfgs["multi"], cache, refs_cfg, cons)
    world.stored_embedding = stored_kind(ws, videos, cfgs["features"])
    if (cache / "pairs.json").exists():
        world.pairs = json.loads((cache / "pairs.json").read_text())
    return world


@dataclass
class RowResult:
    acc: float
    per_category: dict
    references: int
    purity: list
    winners_other_cluster: int
    decisions: dict  # video -> (iteration, decision, error, reference, confidence)
    repeats: int = 0  # videos skipped again with a placement within 15 deg of one skipped before
    anchored: int = 0  # experiment `anchor`: videos anchored to an accepted one
    anchored_same: int = 0  # of which to one of their own category
    # per iteration: (videos skipped, of which with a computed placement other than the one shown (what a
    # page could offer as a second opinion), of which one such placement was right: what a verifier
    # shown it could accept instead of skipping)
    second_opinion: list = field(default_factory=list)


@dataclass(frozen=True)
class Variant:
    """The settings of one line of the design table: the pipeline's where a flag is not given, an
    experiment's otherwise. `cycle_vote` is the cycle checks' partners (0 = no vote)."""

    embedding: str = "appearance"
    m: int = 1  # references tried per video (multi.n_references)
    keep_own: float = 1.0  # multi.keep_own_above
    closer: int = 0  # multi.closer_than_own
    center: bool = True  # kmeans.center
    verified: int = 0  # multi.verified
    alignable: tuple[int, int] = (1, 1)  # references: (candidates, sample)
    cycle_vote: int = 0
    candidate_vote: bool = False  # experiment
    exclude_skipped: float = 0.0  # experiment
    closer_compete: bool = False  # multi.closer_compete
    whiten: str = "off"  # kmeans.whiten
    whiten_medoids: bool = True
    anchor: bool = False  # experiment (anchored_labels)

    def label(self) -> str:
        """The line's name as printed."""
        return (
            f"{'anchor ' if self.anchor else ''}{'candidate-vote ' if self.candidate_vote else ''}"
            f"{f'exclude-skipped={self.exclude_skipped:g} ' if self.exclude_skipped else ''}whiten={self.whiten}"
            f"{'' if self.whiten_medoids else ' (k-means only)'} closer-compete={int(self.closer_compete)} "
            f"vote={self.cycle_vote} center={int(self.center)} verified={self.verified} "
            f"references={self.alignable[0]}:{self.alignable[1]} {self.embedding:17s} m={self.m} "
            f"keep_own={self.keep_own:.2f} closer={self.closer}"
        )

    def key(self) -> str:
        """The line's key in the --json report."""
        key = f"center={int(self.center)},verified={self.verified},m={self.m},keep_own={self.keep_own},closer={self.closer}"
        key += f",references={self.alignable[0]}:{self.alignable[1]}"
        key += f",vote={self.cycle_vote}" if self.cycle_vote else ""
        key += ",candidate_vote" if self.candidate_vote else ""
        key += f",whiten={self.whiten}" if self.whiten != "off" else ""
        key += ",medoids_centred" if not self.whiten_medoids else ""
        key += ",anchor" if self.anchor else ""
        return key

    def pipeline_like(self, world: World) -> bool:
        """Whether the line runs the world's pipeline config (then it must reproduce the demo's rows)."""
        rc, kc, mc, cc = world.reference_config, world.kmeans_config, world.multi_config, world.consistency_config
        return (
            ((self.alignable[0] <= 1 and rc.candidates <= 1) or self.alignable == (rc.candidates, rc.sample))
            and (self.center, self.verified) == (kc.center, mc.verified)
            and (self.verified == 0 or self.keep_own == mc.keep_own_above)
            and self.cycle_vote == (cc.n_partners if cc.vote else 0)
            and not (self.candidate_vote or self.exclude_skipped or self.anchor)
            and self.closer_compete == mc.closer_compete
            and self.whiten == kc.whiten
        )


def run_row(
    world: World,
    grouping: str,
    reference: str,
    budgets: list[int],
    variant: Variant,
    shape_weight: float,
) -> RowResult:
    from every9d.alignment.multi import cosine_similarities, nearest_references, nearest_rows
    from every9d.clustering import (
        center_embeddings,
        clustering_space,
        group_labels,
        select_references,
        spherical_kmeans,
    )
    from every9d.clustering.purity import purity
    from every9d.geometry import geodesic_angle
    from every9d.pipeline.simulation import symmetry_group

    v_ = variant  # its settings by the names the row's steps use
    m, embedding, keep_own, closer = v_.m, v_.embedding, v_.keep_own, bool(v_.closer)
    center, verified, alignable, closer_compete = v_.center, v_.verified, v_.alignable, v_.closer_compete
    candidate_vote, exclude_skipped = v_.candidate_vote, v_.exclude_skipped
    whiten, whiten_medoids, anchor = v_.whiten, v_.whiten_medoids, v_.anchor
    consistency = replace(world.consistency_config, n_partners=v_.cycle_vote, vote=True) if v_.cycle_vote > 0 else None
    vids = sorted(world.videos)
    pool = list(vids)
    final: dict[str, tuple] = {}
    n_refs, purities, other = 0, [], 0
    # the accepted videos of earlier iterations -> their world_from_obj rotation (a reference: its
    # annotation, the ground truth; an aligned video: its propagated pose), the pipeline's verified bank
    accepted_R: dict[str, np.ndarray] = {}
    # experiment: the world_from_obj rotations a person skipped, per video; with exclude_skipped > 0
    # a later placement within that many degrees of one is not proposed again
    rejected_R: dict[str, list[np.ndarray]] = {}
    repeats = 0  # skipped again with a placement within 15 deg of one skipped before
    n_anchored = same_anchored = 0
    second_opinion: list[tuple[int, int, int]] = []

    def skipped_before(v: str, R_pred, deg: float) -> bool:
        return any(np.degrees(geodesic_angle(R_pred, Q)) <= deg for Q in rejected_R.get(v, []))

    def rejected(v: str, R_pred) -> bool:
        return exclude_skipped > 0 and skipped_before(v, R_pred, exclude_skipped)

    for i, budget in enumerate(budgets, start=1):
        if not pool:
            break
        seed = world.demo_seed + i - 1
        anchored: dict[str, str] = {}  # experiment `anchor`: video -> the accepted video it is anchored to
        E_raw = np.stack([world.embedding(v, embedding, shape_weight) for v in pool])
        E = center_embeddings(E_raw) if center else E_raw
        E_c = E  # what k-means and the medoids see (the cluster stage's clustering_space)
        # the accepted videos of earlier iterations (video-id order, as the workspace lists them) and
        # their embeddings: the verified candidates' bank, and the experiment `anchor`'s anchors
        bank = sorted(accepted_R)
        B = np.stack([world.embedding(a, embedding, shape_weight) for a in bank]) if bank else None
        if grouping == "category":
            labels = group_labels([world.videos[v].category for v in pool])
        else:
            k = min(budget, len(pool))
            kc = replace(world.kmeans_config, center=center, whiten=whiten)
            E_c = clustering_space(E_raw, k, kc, i)
            labels = spherical_kmeans(E_c, k, replace(kc, seed=kc.seed + seed)).labels
            if not whiten_medoids:
                E_c = E
            if anchor and i > 1 and B is not None:
                labels, to = anchored_labels(E_raw, B, labels)
                anchored = {pool[j]: bank[int(a)] for j, a in enumerate(to) if a >= 0}
        # the videos that choose references: all but the anchored ones (experiment `anchor`)
        free = [j for j, v in enumerate(pool) if v not in anchored]
        E_f, labels_f, pool_f = E_c[free], labels[free], [pool[j] for j in free]
        refs = {c: pool_f[j] for c, j in select_references(E_f, labels_f, reference, seed=seed).items()}
        if reference == "medoid" and alignable[0] > 1:
            refs = alignable_references(world, E_f, labels_f, pool_f, *alignable)
        cats = [world.videos[v].category for v in pool_f]
        purities.append(purity(cats, labels_f, [pool_f.index(r) for r in refs.values()]).to_dict())
        n_anchored += len(anchored)
        same_anchored += sum(world.videos[v].category == world.videos[a].category for v, a in anchored.items())
        annotated = {c: r for c, r in refs.items() if not world.videos[r].bad}
        n_refs += len(annotated)
        emb = {v: E[j] for j, v in enumerate(pool)}
        near = {}
        if verified and i > 1 and B is not None:
            near = {v: [bank[int(x)] for x in row] for v, row in zip(pool, nearest_rows(E_raw, B, verified))}
        new_accepted: dict[str, np.ndarray] = {}
        skipped = []
        # video -> (winning reference, confidence, ref_from_src rotation, the winner's world_from_obj rotation)
        placed: dict[str, tuple] = {}
        alternatives: dict[str, list] = {}  # video -> every ok candidate's world_from_obj rotation
        for j, v in enumerate(pool):
            c = int(labels[j])
            if v not in anchored and v == refs[c]:
                final[v] = (i, "filter" if world.videos[v].bad else "accept", 0.0, v, 1.0)
                if not world.videos[v].bad:
                    new_accepted[v] = world.videos[v].gt_R
                continue
            own = anchored.get(v, annotated.get(c))
            if own is None and m == 1:
                final[v] = (i, "filter" if world.videos[v].bad else "skip", 180.0, "", 0.0)
                if not world.videos[v].bad:
                    skipped.append(v)
                continue
            cand = (
                [own]
                if v in anchored
                else nearest_references(
                    emb[v], {r: emb[r] for r in annotated.values()}, m, own=own, closer_than_own=closer
                )
            )
            cand += [a for a in near.get(v, []) if a not in cand]
            results = [world.align(v, r) for r in cand]
            # the candidate's pose: an annotation (ground truth) or a verified (accepted) pose
            pose_R = [accepted_R.get(r, world.videos[r].gt_R) for r in cand]
            okc = [
                (world.confidence(res), -n, n)
                for n, res in enumerate(results)
                if res["ok"] and not rejected(v, np.asarray(res["R"]).T @ pose_R[n])
            ]
            # every ok candidate, before the choice narrows them
            alternatives[v] = [np.asarray(results[n]["R"]).T @ pose_R[n] for _, _, n in okc]
            if candidate_vote and len(okc) > 1:
                okc = vote_candidates(results, pose_R, [world.confidence(r) for r in results])
            elif own is not None and okc and okc[0][2] == 0 and world.confidence(results[0]) >= keep_own:
                if closer_compete:  # alignment.multi.choose with similarities
                    sim = cosine_similarities(
                        world.embedding(v, embedding, shape_weight),
                        [world.embedding(r, embedding, shape_weight) for r in cand],
                    )
                    okc = [x for x in okc if sim[x[2]] >= sim[0]]
                else:
                    okc = [(world.confidence(results[0]), 0, 0)]  # alignment.multi.choose
            if not okc:
                placed[v] = ("", 0.0, None, None)
            else:
                conf, _, n = max(okc)
                placed[v] = (cand[n], conf, np.asarray(results[n]["R"]), pose_R[n])
                other += cand[n] != own
        if consistency is not None and consistency.n_partners > 0:
            before = dict(placed)
            cycle_vote(world, i, placed, {v: annotated.get(int(labels[j])) for j, v in enumerate(pool)}, consistency)
            for v, (won, conf, R_ref_src, R_pose) in placed.items():
                if R_ref_src is not None and R_ref_src is not before[v][2] and rejected(v, R_ref_src.T @ R_pose):
                    placed[v] = before[v]  # the vote may not bring back a skipped placement
        n_skipped = n_offered = n_rescued = 0
        for v, (won, conf, R_ref_src, R_pose) in placed.items():
            err = 180.0
            group = symmetry_group(world.videos[v].category)
            R_pred = R_ref_src.T @ R_pose if R_ref_src is not None else None  # the placement shown
            if R_pred is not None:
                err = float(np.degrees(group.error(world.videos[v].gt_R, R_pred)))
                if err <= ACCEPT_DEG and not world.videos[v].bad:
                    new_accepted[v] = R_pred
            if world.videos[v].bad:
                final[v] = (i, "filter", err, won, conf)
            elif err <= ACCEPT_DEG:
                final[v] = (i, "accept", err, won, conf)
            else:
                final[v] = (i, "skip", err, won, conf)
                skipped.append(v)
                n_skipped += 1
                # what a page could offer: the computed placements other than the one shown (the tool
                # knows no category, so "other" is the plain rotation distance, not symmetry-aware)
                offers = [
                    R
                    for R in alternatives.get(v, [])
                    if R_pred is None or np.degrees(geodesic_angle(R_pred, R)) > ACCEPT_DEG
                ]
                n_offered += bool(offers)
                n_rescued += any(np.degrees(group.error(world.videos[v].gt_R, R)) <= ACCEPT_DEG for R in offers)
                if R_pred is not None:
                    repeats += skipped_before(v, R_pred, 15.0)
                    rejected_R.setdefault(v, []).append(R_pred)
        accepted_R.update(new_accepted)
        second_opinion.append((n_skipped, n_offered, n_rescued))
        pool = sorted(skipped)
    per_cat: dict[str, list] = {}
    for v in vids:
        if world.videos[v].bad:
            continue
        per_cat.setdefault(world.videos[v].category, []).append(final.get(v, (0, "", 180.0))[2] <= ACCEPT_DEG)
    acc = {c: float(np.mean(x)) for c, x in sorted(per_cat.items())}
    return RowResult(
        float(np.mean(list(acc.values()))),
        acc,
        n_refs,
        purities,
        other,
        final,
        repeats,
        n_anchored,
        same_anchored,
        second_opinion,
    )


def reference_quality(world: World, embedding: str, shape_weight: float, n_candidates: int, n_sample: int) -> dict:
    """Within each category (no clustering): the share of the other non-bad videos aligned right
    (<= 30 deg, symmetry-aware) to a reference, for the category's medoid (centred embeddings, a bad
    medoid scores 0 as the pipeline then has no reference), the reference chosen by alignment
    (`alignable_references` with the category as the cluster), a random non-bad member (the
    expectation over members) and the best member. Means over categories, in [0, 1]."""
    from every9d.clustering import center_embeddings, medoids
    from every9d.pipeline.simulation import symmetry_group

    vids = sorted(world.videos)
    E = center_embeddings(np.stack([world.embedding(v, embedding, shape_weight) for v in vids]))
    cats = sorted({world.videos[v].category for v in vids})
    labels = np.array([cats.index(world.videos[v].category) for v in vids])
    medoid = {c: vids[i] for c, i in medoids(E, labels).items()}
    chosen = alignable_references(world, E, labels, vids, n_candidates, n_sample)

    def acc(ref: str) -> float:
        if world.videos[ref].bad:
            return 0.0
        c = world.videos[ref].category
        ok = []
        for v in vids:
            if v == ref or world.videos[v].bad or world.videos[v].category != c:
                continue
            p = world.align(v, ref)
            err = 180.0
            if p["ok"]:
                R = np.asarray(p["R"]).T @ world.videos[ref].gt_R
                err = float(np.degrees(symmetry_group(c).error(world.videos[v].gt_R, R)))
            ok.append(err <= ACCEPT_DEG)
        return float(np.mean(ok))

    out = {"medoid": [], "chosen": [], "random": [], "best": []}
    for ci, c in enumerate(cats):
        good = [v for v in vids if world.videos[v].category == c and not world.videos[v].bad]
        accs = {v: acc(v) for v in good}
        out["medoid"].append(acc(medoid[ci]))
        out["chosen"].append(acc(chosen[ci]))
        out["random"].append(float(np.mean(list(accs.values()))))
        out["best"].append(max(accs.values()))
    return {k: float(np.mean(v)) for k, v in out.items()}


def alignable_references(world: World, E, labels, pool, n_candidates: int, n_sample: int) -> dict:
    """cluster -> its reference as the pipeline's cluster stage chooses it (`PipelineConfig.references`):
    of the n_candidates members most central by embedding (the medoid first), the one the n_sample
    most central other members align to most confidently on average (a failed alignment counts 0)."""
    from every9d.clustering import ReferenceConfig, pick_reference, ranked_members, reference_plan

    rc = ReferenceConfig(n_candidates, n_sample)
    out = {}
    for c, ranked in sorted(ranked_members(E, labels).items()):
        plan = reference_plan(ranked, rc)
        if not plan:
            out[c] = pool[int(ranked[0])]
            continue
        scores = [
            float(np.mean([world.confidence(world.align(pool[m], pool[r])) for m in sample])) for r, sample in plan
        ]
        out[c] = pool[int(pick_reference([r for r, _ in plan], scores))]
    return out


ROWS = {
    "gt_category_random": ("category", "random", "b"),
    "clustering_random": ("kmeans", "random", "b"),
    "clustering_medoid": ("kmeans", "medoid", "b"),
    "clustering_medoid_2iter": ("kmeans", "medoid", "half"),
}


def vote_candidates(results: list, pose_R: list, conf: list, agree_deg: float = ACCEPT_DEG) -> list[tuple]:
    """Experiment (not in the pipeline): the candidates vote like the cycle checks. Each ok
    candidate proposes the source's world_from_obj rotation; its support is the confidence of every
    ok candidate whose proposal is within agree_deg of it (plain rotation angle); the most supported
    wins, the earliest (the own reference) on a tie. Returns [(confidence, -index, index)] of the winner."""
    from every9d.alignment.consistency import vote
    from every9d.geometry import geodesic_angle

    ok = [n for n, r in enumerate(results) if r["ok"]]
    if not ok:
        return []
    prop = [np.asarray(results[n]["R"]).T @ pose_R[n] for n in ok]
    agree = np.array([[np.degrees(geodesic_angle(p, q)) <= agree_deg for q in prop] for p in prop], bool)
    n = ok[vote([conf[i] for i in ok], agree)]
    return [(conf[n], -n, n)]  # the winner keeps its own confidence (the cycle checks weigh it)


def cycle_vote(world: World, iteration: int, placed: dict, own_ref: dict, config) -> None:
    """The align stage's cycle checks and their vote (`alignment.consistency.check_cluster`), in place on
    `placed`: per cluster, the members aligned ok to their own (annotated) reference, as
    `pipeline.stages.align.run_cycle_checks` groups them; a corrected member takes the voted placement."""
    from every9d.alignment.consistency import check_cluster

    by_ref: dict[str, list[str]] = {}
    for v, (won, _, R, _) in placed.items():
        if R is not None and won and won == own_ref.get(v):
            by_ref.setdefault(won, []).append(v)
    for ref, members in sorted(by_ref.items()):
        if len(members) < 2:
            continue
        ref_from = {v: world.ref_from(v, ref) for v in members}
        key = f"{ref}|{config}|" + "|".join(f"{v}:{placed[v][1]:.12g}" for v in sorted(members))
        if key not in world.votes:
            cons = check_cluster(
                ref,
                {v: world.surface(v) for v in members},
                ref_from,
                {v: placed[v][1] for v in members},
                config,
                world.align_config,
                reference_surface=world.surface(ref),
                align_fn=world.align_many,
            )
            world.votes[key] = {
                m.video_id: m.ref_from_src.R.tolist() for m in cons.members if m.ref_from_src is not None
            }
        for v, R in world.votes[key].items():
            won, conf, _, R_pose = placed[v]
            placed[v] = (won, conf, np.asarray(R), R_pose)


def anchored_labels(E_pool: np.ndarray, E_bank: np.ndarray, labels: np.ndarray, steps: int = 20):
    """Experiment (not in the pipeline): anchored re-clustering of a later iteration's pool. The k free
    centroids of `labels` (the pool's k-means) and every accepted video (rows of E_bank) as a fixed
    anchor, all centred with the pool's mean unit embedding; Lloyd steps move the free centroids
    over the videos nearer to one of them than to every anchor. Returns (labels, anchor): a video
    with anchor[j] >= 0 is nearer (cosine) to accepted video anchor[j] than to every free centroid
    and takes it as its own reference (no annotation spent), the others keep their free cluster."""

    def unit(X):
        return X / np.maximum(np.linalg.norm(X, axis=1, keepdims=True), 1e-12)

    U = unit(np.asarray(E_pool, np.float64))
    mu = U.mean(axis=0, keepdims=True)
    X, Y = unit(U - mu), unit(unit(np.asarray(E_bank, np.float64)) - mu)
    S_anchor = X @ Y.T
    k = int(labels.max()) + 1
    lab, to_anchor = np.asarray(labels).copy(), np.zeros(len(X), bool)
    for _ in range(steps):
        C = np.stack([X[(lab == c) & ~to_anchor].sum(axis=0) for c in range(k)])
        live = np.linalg.norm(C, axis=1) > 0
        S_free = unit(C) @ X.T
        S_free[~live] = -np.inf
        new_lab, new_to = S_free.argmax(axis=0), S_anchor.max(axis=1) > S_free.max(axis=0)
        if np.array_equal(new_lab, lab) and np.array_equal(new_to, to_anchor):
            break
        lab, to_anchor = new_lab, new_to
    return lab, np.where(to_anchor, S_anchor.argmax(axis=1), -1)


def budgets_for(kind: str, b: int) -> list[int]:
    return [b] if kind == "b" else [max(1, b // 2), b - max(1, b // 2)]


def consistency_report(world: World, row: RowResult, embedding: str, shape_weight: float, n_partners: int) -> dict:
    """Cycle checks of every first-iteration cluster of a row, against which members were wrong."""
    from every9d.alignment.consistency import ConsistencyConfig, check_cluster

    by_ref: dict[str, list[str]] = {}
    for v, (it, dec, err, ref, conf) in row.decisions.items():
        if it == 1 and ref and ref != v and dec in ("accept", "skip") and not world.videos[v].bad:
            by_ref.setdefault(ref, []).append(v)
    flags, wrong, conf = [], [], []
    for ref, members in sorted(by_ref.items()):
        if len(members) < 2:
            continue
        ref_from = {v: world.ref_from(v, ref) for v in members}
        cons = check_cluster(
            ref,
            {v: world.surface(v) for v in members},
            ref_from,
            {v: row.decisions[v][4] for v in members},
            ConsistencyConfig(n_partners=n_partners),
            world.align_config,
            reference_surface=world.surface(ref),
        )
        for mc in cons.members:
            flags.append(mc.flagged)
            wrong.append(row.decisions[mc.video_id][2] > ACCEPT_DEG)
            conf.append(row.decisions[mc.video_id][4])
    f, w = np.array(flags, bool), np.array(wrong, bool)
    return {
        "members": int(len(f)),
        "wrong": int(w.sum()),
        "flagged": int(f.sum()),
        "flagged_and_wrong": int((f & w).sum()),
        "precision": float((f & w).sum() / max(f.sum(), 1)),
        "recall": float((f & w).sum() / max(w.sum(), 1)),
        "wrong_share_unflagged": float(w[~f].mean()) if (~f).any() else float("nan"),
    }


def parse_sets(items: list[str]) -> dict:
    out = {}
    for item in items:
        k, _, v = item.partition("=")
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out", nargs="+", help="demo output folders (one per world seed)")
    ap.add_argument("--multi", type=int, nargs="+", default=[1], help="references per video (m)")
    ap.add_argument(
        "--embedding",
        nargs="+",
        default=None,
        choices=["appearance", "appearance+shape", "shape"],
        help="video embeddings to cluster by (default: what the workspace stored)",
    )
    ap.add_argument("--shape-weight", type=float, default=0.2)
    ap.add_argument(
        "--closer", type=int, nargs="+", default=[0], help="1: other references only when closer than the own"
    )
    ap.add_argument(
        "--keep-own",
        type=float,
        nargs="+",
        default=[0.5],
        help="MultiConfig.keep_own_above values (the own reference wins at or above this confidence)",
    )
    ap.add_argument(
        "--center", type=int, nargs="+", default=[1], help="1: centred embeddings (KMeansConfig.center), 0: raw"
    )
    ap.add_argument(
        "--verified",
        type=int,
        nargs="+",
        default=None,
        help="accepted videos of earlier iterations tried per video (MultiConfig.verified; 0 = off; default: the "
        "workspace's)",
    )
    ap.add_argument(
        "--alignable",
        nargs="+",
        default=None,
        help="C:S - the medoid rows' reference is, of the C most central members, the one the S most central others "
        "align to most confidently (PipelineConfig.references; 1:1 = the plain medoid; default: the workspace's)",
    )
    ap.add_argument(
        "--cycle-vote",
        type=int,
        nargs="+",
        default=None,
        help="N: the cycle checks with N partners per member vote on each member's placement "
        "(ConsistencyConfig.n_partners, vote); 0: no vote (default: the workspace's; 0 for one made before the vote)",
    )
    ap.add_argument(
        "--candidate-vote",
        type=int,
        nargs="+",
        default=[0],
        help="experiment, not in the pipeline: 1 = a video's candidates (own reference, accepted neighbours) vote "
        "on its placement (vote_candidates) instead of alignment.multi.choose",
    )
    ap.add_argument(
        "--exclude-skipped",
        type=float,
        nargs="+",
        default=[0.0],
        help="experiment, not in the pipeline: D > 0 = a candidate (or a cycle vote's correction) whose placement is "
        "within D degrees of one a person skipped before is not proposed again",
    )
    ap.add_argument(
        "--closer-compete",
        type=int,
        nargs="+",
        default=None,
        help="MultiConfig.closer_compete: 1 = keep_own protects the own reference only from candidates farther "
        "from the video (embedding cosine) than it, the closer ones compete on confidence; 0 = from all "
        "(default: the workspace's config)",
    )
    ap.add_argument(
        "--whiten",
        choices=["off", "first", "all"],
        nargs="+",
        default=None,
        help="KMeansConfig.whiten: k-means and the medoids of the first iteration (or of all) see the centred "
        "embeddings whitened on ceil(whiten_dims * k) leading directions (default: the workspace's config)",
    )
    ap.add_argument(
        "--whiten-medoids",
        type=int,
        nargs="+",
        default=[1],
        help="with --whiten: 1 = the medoids (and the references' candidates) are ranked in the whitened space "
        "too, 0 = in the centred space (k-means alone sees the whitened one)",
    )
    ap.add_argument(
        "--anchor",
        type=int,
        nargs="+",
        default=[0],
        help="experiment, not in the pipeline: 1 = later iterations re-cluster with every accepted video as a fixed "
        "anchor (anchored_labels); a skipped video nearer to an accepted video than to every free centroid takes it "
        "as its own reference",
    )
    ap.add_argument(
        "--draws",
        type=int,
        default=1,
        help=f"N > 1: also rerun every row with its seeds shifted by {DRAW_STRIDE} d for d < N (other k-means and "
        "random-reference draws; d = 0 is the demo's own) and print each row's mean and spread over the draws",
    )
    ap.add_argument("--budget", type=int, default=12)
    ap.add_argument(
        "--consistency",
        type=int,
        default=0,
        help="partners per member for the cycle checks (0 = off; run on the first embedding, m = 1)",
    )
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument(
        "--align-set",
        nargs="*",
        default=[],
        metavar="FIELD=VALUE",
        help="AlignConfig overrides (JSON values), e.g. alpha=0.1",
    )
    ap.add_argument(
        "--reference-quality",
        action="store_true",
        help="also: within each category, how good a reference the medoid, the one chosen by alignment, a random "
        "member and the best member are (all within-category pairs are aligned)",
    )
    ap.add_argument("--json", default="")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    report = {}
    for out in args.out:
        out = Path(out)
        world = load_world(out, parse_sets(args.align_set))
        demo = json.loads((out / "demo_results.json").read_text()) if (out / "demo_results.json").exists() else {}
        print(f"== {out}: {len(world.videos)} videos, demo seed {world.demo_seed}", flush=True)
        embeddings = args.embedding or [world.stored_embedding]
        if args.reference_quality:
            rc = world.reference_config
            al = (
                [tuple(int(x) for x in a.split(":")) for a in args.alignable]
                if args.alignable
                else [(rc.candidates, rc.sample)]
            )
            for emb in embeddings:
                q = reference_quality(world, emb, args.shape_weight, *max(al))
                world.save()
                print(
                    f"reference quality within categories ({emb}): medoid {100 * q['medoid']:.1f}%  chosen by "
                    f"alignment ({max(al)[0]}:{max(al)[1]}) {100 * q['chosen']:.1f}%  random member {100 * q['random']:.1f}%  "
                    f"best member {100 * q['best']:.1f}%",
                    flush=True,
                )
                report.setdefault(str(out), {}).setdefault(emb, {})["reference_quality"] = q
        variants = [
            Variant(emb, m, ko, cl, bool(ce), ve, al, cv, bool(vc), xs, bool(cc), wd, bool(wm), bool(an))
            for an in args.anchor
            for wd in (args.whiten if args.whiten is not None else [world.kmeans_config.whiten])
            for wm in (args.whiten_medoids if wd != "off" else [1])
            for cc in (
                args.closer_compete if args.closer_compete is not None else [int(world.multi_config.closer_compete)]
            )
            for xs in args.exclude_skipped
            for vc in args.candidate_vote
            for cv in (
                args.cycle_vote
                if args.cycle_vote is not None
                else [world.consistency_config.n_partners if world.consistency_config.vote else 0]
            )
            for ce in args.center
            for ve in (args.verified if args.verified is not None else [world.multi_config.verified])
            for al in (
                [tuple(int(x) for x in a.split(":")) for a in args.alignable]
                if args.alignable
                else [(world.reference_config.candidates, world.reference_config.sample)]
            )
            for emb in embeddings
            for m in args.multi
            for ko in (args.keep_own if m > 1 or ve > 0 else [1.0])
            for cl in (args.closer if m > 1 else [0])
        ]
        for v in variants:
            t = time.perf_counter()
            line: dict[str, RowResult] = {}
            seed0 = world.demo_seed
            drawn: dict[str, list[float]] = {name: [] for name in ROWS}
            for d in range(max(1, args.draws)):
                # draw d shifts every seed of the rows (k-means, random references); draw 0 is the demo's own
                world.demo_seed = seed0 + DRAW_STRIDE * d
                for name, (grouping, ref, bk) in ROWS.items():
                    r = run_row(world, grouping, ref, budgets_for(bk, args.budget), v, args.shape_weight)
                    line.setdefault(name, r)
                    drawn[name].append(r.acc)
                world.save()
            world.demo_seed = seed0
            accs = "  ".join(f"{n} {100 * r.acc:5.1f}%" for n, r in line.items())
            p = line["clustering_medoid"].purity[0]
            print(
                f"{v.label()}: {accs}  | medoid it1 NMI {p['nmi']:.3f} ARI {p['ari']:.3f} "
                f"no-ref {len(p['categories_without_reference'])}; winners from another cluster "
                f"{line['clustering_medoid'].winners_other_cluster}; skipped again as before "
                f"{line['clustering_medoid_2iter'].repeats}"
                + (
                    f"; anchored {line['clustering_medoid_2iter'].anchored} "
                    f"({line['clustering_medoid_2iter'].anchored_same} to their own category)"
                    if v.anchor
                    else ""
                )
                + "; skips with a second opinion to offer, right/offered/skipped, two iterations: "
                + ", ".join(
                    f"it{k} {r}/{o}/{n}"
                    for k, (n, o, r) in enumerate(line["clustering_medoid_2iter"].second_opinion, 1)
                )
                + f"  ({time.perf_counter() - t:.0f} s, "
                f"{world.new_pairs} new pairs, {world.read_pairs} read from the pipeline's)",
                flush=True,
            )
            if args.draws > 1:
                print(
                    f"   over {args.draws} draws (seeds + {DRAW_STRIDE} d; mean ± sample std [min, max]): "
                    + "  ".join(
                        f"{n} {100 * np.mean(a):.1f} ± {100 * np.std(a, ddof=1):.1f} [{100 * min(a):.1f}, {100 * max(a):.1f}]"
                        for n, a in drawn.items()
                    ),
                    flush=True,
                )
            if v.embedding == world.stored_embedding and v.m == 1 and v.pipeline_like(world) and demo.get("design"):
                pipe = [100 * d["acc30_sym"] for d in demo["design"]]
                mine = [100 * r.acc for r in line.values()]
                print(
                    f"   pipeline's demo rows: {' '.join(f'{x:5.1f}%' for x in pipe)}  "
                    f"(max difference {max(abs(a - b) for a, b in zip(pipe, mine)):.1f} points)"
                )
            entry = {
                n: {
                    "acc": r.acc,
                    "per_category": r.per_category,
                    "purity": r.purity,
                    "references": r.references,
                    "winners_other_cluster": r.winners_other_cluster,
                    "second_opinion": r.second_opinion,
                }
                | ({"draws": drawn[n]} if args.draws > 1 else {})
                for n, r in line.items()
            }
            if args.consistency and v.m == 1 and v.embedding == embeddings[0]:
                entry["consistency"] = consistency_report(
                    world, line["clustering_medoid"], v.embedding, args.shape_weight, args.consistency
                )
                world.save()
                print(f"   consistency (medoid row, iteration 1): {entry['consistency']}")
            report.setdefault(str(out), {}).setdefault(v.embedding, {})[v.key()] = entry
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    sys.exit(main())
