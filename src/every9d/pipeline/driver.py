"""Driving a stage: run typed tasks on an executor and record each result as it arrives.

Each finished item is recorded in one transaction, after its artifacts were written atomically by the
worker, so a driver killed at any point leaves every item either fully recorded or not at all, and a
rerun picks up exactly the items that are not done. One item's failure marks it failed with its error
message and the stage goes on.

Test hook: `EVERY9D_CRASH_AFTER="<stage>:<n>[:before-commit|after-commit]"` SIGKILLs the driver when
the n-th result of that stage is (about to be) recorded.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from every9d.pipeline.executors import Outcome, SerialExecutor, safe_call
from every9d.pipeline.workspace import Workspace


@dataclass
class StageReport:
    """What one stage run did: items recorded done / failed, items it had nothing to do for, and the
    pair alignments its workers read from earlier steps' pair files or computed (`tasks.PairCache`; a
    sub-stage's are added with `add_pairs`)."""

    stage: str
    iteration: int = 0
    done: int = 0
    failed: int = 0
    already: int = 0
    failures: list[tuple[str, str]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    pairs_read: int = 0
    pairs_computed: int = 0

    def add_pairs(self, other: StageReport) -> None:
        self.pairs_read += other.pairs_read
        self.pairs_computed += other.pairs_computed

    def summary(self) -> str:
        it = f" (iteration {self.iteration})" if self.iteration else ""
        s = f"{self.stage}{it}: {self.done} done, {self.failed} failed, {self.already} already done"
        lines = [s] + [f"  failed {vid}: {err}" for vid, err in self.failures[:20]]
        if len(self.failures) > 20:
            lines.append(f"  ... and {len(self.failures) - 20} more failures (see `every9d status`)")
        if self.pairs_read or self.pairs_computed:
            lines.append(
                f"  pair alignments: {self.pairs_computed} computed, {self.pairs_read} read from the files of earlier steps"
            )
        return "\n".join(lines + [f"  {n}" for n in self.notes])


def commit_hook(stage: str, n: int, point: str) -> None:
    """Called right before ("before-commit") and right after ("after-commit") the transaction that records
    a stage's n-th outcome; does nothing. It is the seam where the crash tests kill the process
    (tests/crash_cli.py replaces it), to show that nothing is lost or duplicated at either point."""


def progress_bar(total: int, desc: str, enabled: bool, unit: str = "video"):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, disable=None if enabled else True, dynamic_ncols=True)


CACHED_BATCH = 500  # cached items recorded per transaction


def drive(
    ws: Workspace,
    stage: str,
    fn: Callable[[Any], Any],
    tasks: Sequence[Any],
    record: Callable[[Outcome], None],
    executor,
    progress: bool,
    report: StageReport,
    cached: Sequence[Any] = (),
) -> None:
    """Run `fn` over `tasks` (each with a `video_id`) and `record` every outcome in its own transaction.

    `cached` are tasks whose result an earlier run left on disk (the stage checked that its file exists),
    so `fn` only loads it: they run first, here, without a worker (no pickling, no task on a cluster), and
    are recorded in transactions of at most CACHED_BATCH (a crash loses only the recording, which a rerun
    redoes from the same files; one chunk's results are the most held in memory). They are numbered before
    the tasks for `commit_hook`, which is called for the transaction that holds the n-th outcome."""
    bar = progress_bar(len(cached) + len(tasks), stage, progress)
    n = 0
    try:
        for start in range(0, len(cached), CACHED_BATCH):
            chunk = [Outcome(task, *safe_call(fn, task)) for task in cached[start : start + CACHED_BATCH]]
            with ws.transaction():
                for out in chunk:
                    record(out)
                for k in range(n + 1, n + len(chunk) + 1):
                    commit_hook(stage, k, "before-commit")
            for k in range(n + 1, n + len(chunk) + 1):
                commit_hook(stage, k, "after-commit")
            n += len(chunk)
            for out in chunk:
                _count(report, out)
            bar.update(len(chunk))
        for i, out in enumerate((executor or SerialExecutor()).run(fn, tasks), n + 1):
            commit_hook(stage, i, "before-commit")
            with ws.transaction():
                record(out)
            commit_hook(stage, i, "after-commit")
            _count(report, out)
            bar.update()
    finally:
        bar.close()


def _count(report: StageReport, out: Outcome) -> None:
    read, computed = getattr(out.value, "pairs", (0, 0))
    report.pairs_read += int(read)
    report.pairs_computed += int(computed)
    if out.ok:
        report.done += 1
    else:
        report.failed += 1
        report.failures.append((out.task.video_id, out.error or "failed"))
