"""Stage 1: register a dataset's videos (`init_workspace`) and reconstruct + featurize each one."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from every9d.errors import InputError
from every9d.pipeline.config import PipelineConfig
from every9d.pipeline.driver import StageReport, drive, progress_bar
from every9d.pipeline.executors import Outcome
from every9d.pipeline.tasks import ReconstructResult, ReconstructTask, reconstruct_video
from every9d.pipeline.workspace import Workspace


@dataclass
class InitReport:
    """What `init_workspace` did: videos added, load failures (messages) and what the dataset lacked,
    said once per pass (e.g. "depth_maps.h5: absent in 12 of 12 sequences -> ...")."""

    added: int = 0
    failures: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def init_workspace(
    path, data_root, fmt: str, config: dict | None = None, artifacts=None, progress: bool = False
) -> tuple[Workspace, int, list[str]]:
    """Create/reopen a workspace and register the dataset's videos (rerunnable: adds new ones only).

    Returns (workspace, number of newly added videos, load failures as messages); a video that cannot be
    loaded is registered with its reconstruct stage failed (the loader's message). `register_videos`
    gives the notes about missing files too.
    """
    ws, report = register_videos(path, data_root, fmt, config, artifacts, progress)
    return ws, report.added, report.failures


def register_videos(
    path, data_root, fmt: str, config: dict | None = None, artifacts=None, progress: bool = False
) -> tuple[Workspace, InitReport]:
    """`init_workspace` with its full report."""
    from every9d.data.loaders import format_module, iter_sequences
    from every9d.data.options import PassSummary
    from every9d.data.sequence import LoadFailure

    format_module(fmt)  # unknown format: error before creating anything
    data_root = Path(data_root)
    if not data_root.is_dir():
        raise InputError(f"--data {data_root}: no such directory")
    options = PipelineConfig.from_dict(config).data
    ws = Workspace.create(path, data_root, fmt, config=config, artifacts=artifacts)
    known = {v.video_id for v in ws.videos()}
    report = InitReport()
    failures = report.failures
    summary = PassSummary()
    bar = progress_bar(0, "init", progress)
    for item in iter_sequences(data_root, fmt, options=options, summary=summary):
        if isinstance(item, LoadFailure):
            if item.video_id == "*":
                raise InputError(str(item))
            failures.append(str(item))
            if item.video_id not in known:
                with ws.transaction():
                    ws.add_video(item.video_id, "", item.path, None)
                    ws.set_status("reconstruct", 0, item.video_id, "failed", f"cannot load: {item.message}")
                report.added += 1
        elif item.video_id not in known:
            with ws.transaction():
                ws.add_video(item.video_id, item.category, str(item.meta.get("source", data_root)), len(item))
            report.added += 1
        bar.update()
    bar.close()
    if not ws.videos():
        raise InputError(
            f"--data {data_root}: no {fmt} sequences found there (`every9d init WS --data {data_root} --format {fmt} "
            "--check` says what it looked for); the workspace stays empty"
        )
    report.notes = [line for line in summary.lines()[1:] if not line.startswith("failed")]
    return ws, report


def run_reconstruct(
    ws: Workspace,
    executor=None,
    video_ids: Iterable[str] | None = None,
    retry_failed: bool = False,
    rebuild: bool = False,
    progress: bool = False,
) -> StageReport:
    """Stage 1 for every registered video that is not done yet (failed ones only with `retry_failed`;
    `rebuild` redoes done ones too, e.g. after an upgrade changed the artifact format)."""
    config = PipelineConfig.from_dict(ws.config)
    rows = ws.stage_rows("reconstruct")
    wanted = [v.video_id for v in ws.videos()] if video_ids is None else list(video_ids)
    report = StageReport("reconstruct")
    tasks = []
    for vid in wanted:
        row = rows.get(vid)
        status = row.status if row else "pending"
        if not rebuild and (status == "done" or (status == "failed" and not retry_failed)):
            report.already += status == "done"
            continue
        tasks.append(ReconstructTask(vid, str(ws.data_root), ws.format, str(ws.video_dir(vid)), config))
    n_failed_before = sum(1 for r in rows.values() if r.status == "failed")
    if n_failed_before and not (retry_failed or rebuild):
        report.notes.append(f"{n_failed_before} videos failed earlier and were left alone (--retry-failed reruns them)")

    unregistered: dict[str, int] = {}

    def record(out: Outcome) -> None:
        vid = out.task.video_id
        if out.ok:
            result: ReconstructResult = out.value
            ws.set_status("reconstruct", 0, vid, "done", None, result.artifacts.to_dict())
            if result.unregistered:
                unregistered[vid] = result.unregistered
        else:
            ws.set_status("reconstruct", 0, vid, "failed", out.error)

    drive(ws, "reconstruct", reconstruct_video, tasks, record, executor, progress, report)
    if unregistered:
        worst = max(unregistered, key=lambda v: unregistered[v])
        report.notes.append(
            f"{sum(unregistered.values())} frames of {len(unregistered)} videos could not be registered to their "
            f"reconstruction and have no camera (most: {worst}, {unregistered[worst]}); they are left out of the "
            "poses and the export (the reconstruction's stats.other_frames lists them)"
        )
    return report
