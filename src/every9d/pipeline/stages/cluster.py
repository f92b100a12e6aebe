"""Stages 2-3 per iteration: cluster the iteration's videos by their embeddings (or group them by their
true categories, the baseline) and choose one reference per cluster (medoid or random). A medoid is
then refined by alignment (`PipelineConfig.references`, `clustering.reference_plan`): of its cluster's
most central members, the one the others align to most confidently becomes the reference."""

from __future__ import annotations

import os

import numpy as np

from every9d.errors import InputError
from every9d.loop import Grouping, ReferenceMethod, loop_draw, partition_pool
from every9d.loop import iteration_pool as pool_rule
from every9d.loop.policy import check_partition
from every9d.pipeline.artifacts import VideoArtifacts
from every9d.pipeline.config import PipelineConfig
from every9d.pipeline.driver import StageReport, drive
from every9d.pipeline.executors import Outcome
from every9d.pipeline.workspace import Workspace


def iteration_pool(ws: Workspace, iteration: int) -> list[str]:
    """Videos to cluster in `iteration` (`loop.iteration_pool`): all reconstructed ones in the first,
    the skipped ones after."""
    if iteration == 1:
        return pool_rule(1, ws.done_videos("reconstruct"), {})
    prev = ws.decisions(iteration - 1)
    assigned = {v: (prev[v].decision if v in prev else None) for v in ws.assignments(iteration - 1)}
    return pool_rule(iteration, (), assigned)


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
    grouping: Grouping = "kmeans",
    reference: ReferenceMethod = "medoid",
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
    from every9d.clustering import k_for_budget

    check_partition(grouping, reference)  # the choices, before any work
    iteration = ws.current_iteration() or 1
    draw = loop_draw(seed, iteration)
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
            raise InputError("cluster: give exactly one of k or budget")
        k = int(k) if k is not None else k_for_budget(int(budget), len(pool))  # type: ignore[arg-type]
        check_partition(grouping, reference, k, len(pool))
    pc = PipelineConfig.from_dict(ws.config)
    E = load_embeddings(ws, pool)
    categories = ws.categories() if grouping == "category" else {}
    part = partition_pool(
        E, grouping, reference, pc.kmeans, iteration, draw, k=k, categories=[categories.get(v, "") for v in pool]
    )
    labels = part.labels
    refs = {c: pool[i] for c, i in part.references.items()}
    meta: dict = {
        "k": int(labels.max() + 1),
        "budget": budget,
        "grouping": grouping,
        "reference_method": reference,
        "seed": draw,  # what this iteration drew with
    }
    if reference == "medoid" and pc.references.candidates > 1:
        refs = refine_medoids(ws, pool, part.space, labels, refs, pc, executor, progress, report)
        meta["reference_method"] = "medoid+alignment"
    ws.write_clustering(iteration, pool, labels, part.similarity, refs, meta)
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
