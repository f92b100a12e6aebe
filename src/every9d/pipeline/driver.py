"""Driving a stage: run typed tasks on an executor and record each result as it arrives.

Each finished item is recorded in one transaction, after its artifacts were written atomically by the
worker, so a driver killed at any point leaves every item either fully recorded or not at all, and a
rerun picks up exactly the items that are not done. One item's failure marks it failed with its error
message and the stage goes on.

Test hook: `EVERY9D_CRASH_AFTER="<stage>:<n>[:before-commit|after-commit]"` SIGKILLs the driver when
the n-th result of that stage is (about to be) recorded.
"""

from __future__ import annotations

import os
import signal
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

from every9d.pipeline.executors import Outcome, SerialExecutor
from every9d.pipeline.workspace import Workspace


@dataclass
class StageReport:
    """What one stage run did: items recorded done / failed, items it had nothing to do for."""

    stage: str
    iteration: int = 0
    done: int = 0
    failed: int = 0
    already: int = 0
    failures: list[tuple[str, str]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def summary(self) -> str:
        it = f" (iteration {self.iteration})" if self.iteration else ""
        s = f"{self.stage}{it}: {self.done} done, {self.failed} failed, {self.already} already done"
        lines = [s] + [f"  failed {vid}: {err}" for vid, err in self.failures[:20]]
        if len(self.failures) > 20:
            lines.append(f"  ... and {len(self.failures) - 20} more failures (see `every9d status`)")
        return "\n".join(lines + [f"  {n}" for n in self.notes])


def crash_hook(stage: str, n: int, point: str) -> None:
    spec = os.environ.get("EVERY9D_CRASH_AFTER")
    if not spec:
        return
    parts = spec.split(":")
    want_point = parts[2] if len(parts) > 2 else "after-commit"
    if parts[0] == stage and int(parts[1]) == n and want_point == point:
        os.kill(os.getpid(), signal.SIGKILL)


def progress_bar(total: int, desc: str, enabled: bool, unit: str = "video"):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, disable=None if enabled else True, dynamic_ncols=True)


READY_BATCH = 500  # outcomes known without running anything, recorded per transaction


def drive(ws: Workspace, stage: str, fn: Callable[[Any], Any], tasks: Sequence[Any], record: Callable[[Outcome], None],
          executor, progress: bool, report: StageReport, ready: Sequence[Outcome] = ()) -> None:
    """Run `fn` over `tasks` (each with a `video_id`) and `record` every outcome in its own transaction.

    `ready` are outcomes known without running anything (cache hits found by the stage): they are
    recorded first, in transactions of at most READY_BATCH (nothing to lose but the recording, which a
    rerun redoes), and numbered before the tasks for the crash hook (which fires for the transaction that
    holds the n-th outcome)."""
    bar = progress_bar(len(ready) + len(tasks), stage, progress)
    n = 0
    try:
        for start in range(0, len(ready), READY_BATCH):
            chunk = ready[start:start + READY_BATCH]
            with ws.transaction():
                for out in chunk:
                    record(out)
                for k in range(n + 1, n + len(chunk) + 1):
                    crash_hook(stage, k, "before-commit")
            for k in range(n + 1, n + len(chunk) + 1):
                crash_hook(stage, k, "after-commit")
            n += len(chunk)
            for out in chunk:
                _count(report, out)
            bar.update(len(chunk))
        for n, out in enumerate((executor or SerialExecutor()).run(fn, tasks), n + 1):
            crash_hook(stage, n, "before-commit")
            with ws.transaction():
                record(out)
            crash_hook(stage, n, "after-commit")
            _count(report, out)
            bar.update()
    finally:
        bar.close()


def _count(report: StageReport, out: Outcome) -> None:
    if out.ok:
        report.done += 1
    else:
        report.failed += 1
        report.failures.append((out.task.video_id, out.error or "failed"))
