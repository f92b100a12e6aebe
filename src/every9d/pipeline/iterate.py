"""Iterations of the loop: filtered videos leave, skipped ones are re-clustered with new references.

`next_iteration` closes the current iteration and opens the next one with its skipped videos;
`run_simulated_loop` runs the whole loop (cluster, annotate, align, verify, iterate) with the
simulated annotator and verifier, resuming wherever a previous run stopped.
"""

from __future__ import annotations

from collections.abc import Callable

from every9d.errors import InputError
from every9d.loop import Grouping, ReferenceMethod, undecided_at_close
from every9d.pipeline.stages import iteration_pool, run_align, run_cluster
from every9d.pipeline.workspace import Workspace


def next_iteration(ws: Workspace, force: bool = False) -> tuple[int | None, list[str]]:
    """Close the current iteration and open the next with its skipped videos.

    Videos without a decision block this unless `force` (then the pipeline skips them).
    Returns (the new iteration, or None if no skipped video is left, notes).
    """
    iteration = ws.current_iteration()
    if iteration is None or not ws.clusters(iteration):
        raise InputError("iterate: the current iteration is not clustered yet (run `every9d cluster`)")
    if ws.iteration_info(iteration).status == "closed":
        return None, [f"iteration {iteration} is closed and nothing was left to iterate on"]
    undecided = undecided_at_close(ws.assignments(iteration), ws.decisions(iteration))
    if undecided and not force:
        raise InputError(
            f"iteration {iteration}: {len(undecided)} videos have no decision yet (e.g. {undecided[0]}); "
            "verify them, or pass --force to skip them into the next iteration"
        )
    notes = []
    with ws.transaction():
        for vid in undecided:
            ws.write_decision(
                iteration, vid, "skip", f"undecided at the end of iteration {iteration}", "pipeline", mode="pipeline"
            )
        ws.close_iteration(iteration)
        if undecided:
            notes.append(f"{len(undecided)} undecided videos skipped into the next iteration")
        pool = iteration_pool(ws, iteration + 1)
        if not pool:
            notes.append(f"iteration {iteration} closed; no skipped videos are left")
            return None, notes
        ws.open_iteration(iteration + 1)
    notes.append(f"iteration {iteration + 1} opened with the {len(pool)} skipped videos of iteration {iteration}")
    return iteration + 1, notes


def run_simulated_loop(
    ws: Workspace,
    budgets: list[int],
    executor=None,
    grouping: Grouping = "kmeans",
    reference: ReferenceMethod = "medoid",
    seed: int = 0,
    progress: bool = False,
    log: Callable[[str], None] = lambda s: None,
    truth=None,
    second_opinion: bool = False,
) -> int:
    """len(budgets) iterations of cluster -> annotate -> align -> verify with the simulations.

    `budgets[i]` references are annotated in iteration i + 1 (ignored with grouping "category").
    Rerunning continues where the workspace stands. Returns the number of iterations run. `truth`
    (`simulation.load_truth_file`) is the ground truth of data that carries none. `second_opinion`: the
    simulated verifier takes a right second opinion instead of skipping (`simulate_verification`).
    """
    from every9d.pipeline.simulation import simulate_annotations, simulate_verification

    done = 0
    for i, budget in enumerate(budgets, start=1):
        current = ws.current_iteration() or 1
        if current < i:
            new, notes = next_iteration(ws, force=True)
            for n in notes:
                log(n)
            if new is None:
                break
        elif current > i:
            done += 1
            continue
        elif ws.clusters(i) and ws.iteration_info(i).status == "closed":
            break  # an earlier run found nothing left to iterate on
        log(
            run_cluster(
                ws,
                budget=budget,
                grouping=grouping,
                reference=reference,
                seed=seed,  # run_cluster draws with seed + i - 1
                executor=executor,
                progress=progress,
            ).summary()
        )
        log(simulate_annotations(ws, progress, truth).summary("annotation"))
        log(run_align(ws, executor, progress).summary())
        log(simulate_verification(ws, progress, truth, second_opinion).summary("verification"))
        done += 1
    return done
