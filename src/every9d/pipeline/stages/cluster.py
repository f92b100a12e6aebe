"""Stages 2-3 per iteration: cluster the iteration's videos by their embeddings (or group them by their
true categories, the baseline) and choose one reference per cluster (medoid or random). A medoid is
then refined by alignment (`PipelineConfig.references`, `clustering.reference_plan`): of its cluster's
most central members, the one the others align to most confidently becomes the reference."""

from __future__ import annotations

import dataclasses
import os
from typing import Literal

import numpy as np

from every9d.errors import InputError
from every9d.pipeline.artifacts import VideoArtifacts
from every9d.pipeline.config import PipelineConfig
from every9d.pipeline.driver import StageReport, drive
from every9d.pipeline.executors import Outcome
from every9d.pipeline.workspace import Workspace

Grouping = Literal["kmeans", "category"]
GROUPINGS: tuple[Grouping, ...] = ("kmeans", "category")


def iteration_pool(ws: Workspace, iteration: int) -> list[str]:
    """Videos to cluster in `iteration`: all reconstructed ones in the first, the skipped ones after."""
    if iteration == 1:
        return ws.done_videos("reconstruct")
    prev = ws.decisions(iteration - 1)
    return sorted(v for v in ws.assignments(iteration - 1) if v in prev and prev[v].decision == "skip")


def load_embeddings(ws: Workspace, video_ids: list[str]) -> np.ndarray:
    """(N, D) float32 embeddings of reconstructed videos, in the given order."""
    from every9d.features.embedding import load_embedding

    rows = ws.stage_rows("reconstruct")
    out = []
    for vid in video_ids:
        row = rows.get(vid)
        if row is None or not row.done:
            raise InputError(f"video '{vid}' is not reconstructed (run `every9d reconstruct`)")
        out.append(load_embedding(ws.video_dir(vid) / VideoArtifacts.from_dict(row.artifacts, vid).embedding))
    dims = {len(e) for e in out}
    if len(dims) > 1:
        raise InputError(
            f"embeddings have different dimensions {sorted(dims)}; were they made with different feature configs?"
        )
    return np.stack(out)


def run_cluster(
    ws: Workspace,
    k: int | None = None,
    budget: int | None = None,
    grouping: str = "kmeans",
    reference: str = "medoid",
    seed: int = 0,
    redo: bool = False,
    executor=None,
    progress: bool = False,
) -> StageReport:
    """Cluster the current iteration's pool and choose references (one transaction).

    `k` clusters directly, or `budget` references (k = min(budget, pool size)); grouping "category"
    groups by the videos' categories instead (the ground-truth baseline) and ignores k/budget. With
    reference "medoid", each medoid is refined by the alignments of `PipelineConfig.references`
    (run on `executor`, cached per cluster); a cluster whose alignments fail keeps its medoid.
    `seed` is the loop's: iteration i draws k-means and random references with seed + i - 1, so the
    CLI (`cluster`, then `iterate`) clusters every iteration as the demo and its benchmarks do.
    """
    from every9d.clustering import (
        center_embeddings,
        clustering_space,
        group_labels,
        k_for_budget,
        select_references,
        spherical_kmeans,
    )

    if grouping not in GROUPINGS:
        raise InputError(f"--grouping: expected one of {', '.join(GROUPINGS)}, got {grouping!r}")
    if reference not in ("medoid", "random"):
        raise InputError(f"--reference: expected medoid or random, got {reference!r}")
    iteration = ws.current_iteration() or 1
    draw = int(seed) + iteration - 1  # another draw per iteration, the same for every caller
    report = StageReport("cluster", iteration)
    if ws.current_iteration() and ws.iteration_info(iteration).status == "closed":
        raise InputError(f"iteration {iteration} is closed and nothing was left to iterate on")
    clusters = ws.clusters(iteration)
    if clusters:
        if not redo:
            report.already = len(ws.assignments(iteration))
            report.notes.append(
                f"iteration {iteration} is already clustered ({len(clusters)} clusters); --redo reclusters it"
            )
            return report
        if ws.iteration_started(iteration):
            raise InputError(
                f"iteration {iteration} already has annotations, alignments or decisions; it cannot be reclustered"
            )
    pool = iteration_pool(ws, iteration)
    if not pool:
        raise InputError(
            f"iteration {iteration}: no videos to cluster (run `every9d reconstruct` first, or nothing was skipped)"
        )
    if grouping == "kmeans":
        if (k is None) == (budget is None):
            raise InputError("cluster: give exactly one of --k N or --budget N")
        k = int(k) if k is not None else k_for_budget(int(budget), len(pool))  # type: ignore[arg-type]
        if not 1 <= k <= len(pool):
            raise InputError(f"--k {k}: expected 1..{len(pool)} (the iteration has {len(pool)} videos)")
    pc = PipelineConfig.from_dict(ws.config)
    kc = pc.kmeans
    E = load_embeddings(ws, pool)
    # the pool's common direction removed (for k-means also its leading directions whitened), for the
    # clusters and their medoids alike
    if grouping == "kmeans":
        assert k is not None
        E = clustering_space(E, k, kc, iteration)
    elif kc.center:
        E = center_embeddings(E)
    if grouping == "category":
        categories = ws.categories()
        labels = group_labels([categories[v] for v in pool])
        E_n = E / np.linalg.norm(E, axis=1, keepdims=True)
        cent = np.stack([E_n[labels == c].sum(0) for c in range(labels.max() + 1)])
        sim = np.sum(E_n * (cent / np.linalg.norm(cent, axis=1, keepdims=True))[labels], axis=1)
    else:
        assert k is not None
        res = spherical_kmeans(E, k, dataclasses.replace(kc, seed=kc.seed + draw))
        labels, sim = res.labels, res.similarity
    refs = {c: pool[i] for c, i in select_references(E, labels, reference, seed=draw).items()}
    meta: dict = {
        "k": int(labels.max() + 1),
        "budget": budget,
        "grouping": grouping,
        "reference_method": reference,
        "seed": draw,  # what this iteration drew with
    }
    if reference == "medoid" and pc.references.candidates > 1:
        refs = refine_medoids(ws, pool, E, labels, refs, pc, executor, progress, report)
        meta["reference_method"] = "medoid+alignment"
    ws.write_clustering(iteration, pool, labels, sim, refs, meta)
    report.done = len(pool)
    report.notes.append(f"{len(refs)} clusters over {len(pool)} videos; {len(refs)} references to annotate")
    return report


def refine_medoids(
    ws: Workspace,
    pool: list[str],
    E: np.ndarray,
    labels: np.ndarray,
    medoid_of: dict[int, str],
    pc: PipelineConfig,
    executor,
    progress: bool,
    report: StageReport,
) -> dict[int, str]:
    """cluster -> its reference: the medoid, or the candidate of `reference_plan` whose sample aligns
    to it most confidently (one task per cluster with something to choose)."""
    from every9d.cache import key_form
    from every9d.clustering import ranked_members, reference_plan
    from every9d.pipeline.tasks import ReferenceChoice, ReferenceChoiceTask, choose_reference, reference_choice_artifact

    recon_rows = ws.stage_rows("reconstruct")
    ac_key = key_form(pc.alignment)
    tasks: list[ReferenceChoiceTask] = []
    cached: list[ReferenceChoiceTask] = []
    cluster_of: dict[str, int] = {}
    for c, ranked in sorted(ranked_members(E, labels).items()):
        plan = [(pool[r], tuple(pool[m] for m in sample)) for r, sample in reference_plan(ranked, pc.references)]
        if not plan:
            continue
        assert plan[0][0] == medoid_of[c]  # the plan starts with the medoid
        named = sorted({v for r, sample in plan for v in (r, *sample)})
        files = [(v, VideoArtifacts.from_dict(recon_rows[v].artifacts, v).surface) for v in named]
        name = reference_choice_artifact(ac_key, [[r, list(s)] for r, s in plan], files)
        task = ReferenceChoiceTask(
            medoid_of[c],
            str(ws.video_dir(medoid_of[c]) / name),
            tuple(r for r, _ in plan),
            tuple(s for _, s in plan),
            tuple((v, str(ws.video_dir(v) / f)) for v, f in files),
            pc.alignment,
        )
        cluster_of[task.video_id] = c
        (cached if os.path.isfile(task.artifact) else tasks).append(task)
    out = dict(medoid_of)
    changed = [0]

    def record(o: Outcome) -> None:
        if not o.ok:
            report.notes.append(
                f"reference choice of the cluster of {o.task.video_id} failed (its medoid kept): {o.error}"
            )
            return
        r: ReferenceChoice = o.value
        out[cluster_of[r.video_id]] = r.chosen
        changed[0] += r.chosen != r.video_id

    sub = StageReport("reference choice", report.iteration)
    drive(ws, "reference choice", choose_reference, tasks, record, executor, progress, sub, cached)
    report.add_pairs(sub)
    if tasks or cached:
        report.notes.append(
            f"references chosen by alignment in {len(tasks) + len(cached)} clusters: {changed[0]} differ from the medoid"
            + (f" ({sub.failed} failed)" if sub.failed else "")
        )
    return out
