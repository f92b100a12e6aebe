"""Feeding an export from a workspace: its accepted videos, their poses and where they came from, streamed
from the workspace in pages of indexed queries (never one whole-workspace read per video, never every
video's poses in memory at once), one video at a time.

    from every9d.export.from_workspace import export_workspace
    report = export_workspace(ws, "out/", ExportOptions(seed=0))
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from every9d.data.loaders import load_sequence
from every9d.data.options import LoaderOptions
from every9d.errors import Every9DError, InputError
from every9d.export.dataset import ExportReport, export_dataset
from every9d.export.inputs import (
    DatasetInfo,
    DeferredVideo,
    ExportFailure,
    ExportInput,
    ExportOptions,
    ExportVideo,
    VideoDecision,
)
from every9d.export.worlds import world_alignment
from every9d.geometry import Similarity, dataset_frame, world_frame
from every9d.pipeline.config import PipelineConfig
from every9d.pipeline.effort import effort_summary
from every9d.pipeline.export import accepted_videos
from every9d.pipeline.poses import recon_file
from every9d.pipeline.workspace import Workspace
from every9d.pipeline.workspace.stored import AcceptedVideo

if TYPE_CHECKING:
    from every9d.export.stats import StatsData

# What each format's world frame is, for the sidecar (a user can name another release with --dataset-*).
DATASETS = {
    "synth": DatasetInfo("synth", "1", units="metres", up=(0.0, 0.0, 1.0)),
    "co3d": DatasetInfo("co3d", "v2", units="per-sequence SfM scale"),
    "uco3d": DatasetInfo(
        "uco3d", "v1", units="per-sequence scale (uCO3D's aligned, gravity-up world)", up=(0.0, 0.0, 1.0)
    ),
    "video": DatasetInfo("video", "1", units="per-video reconstruction scale"),
}


def dataset_info(ws: Workspace, name: str | None = None, version: str | None = None) -> DatasetInfo:
    base = DATASETS.get(ws.format, DatasetInfo(ws.format, "1"))
    return DatasetInfo(name or base.name, version or base.version, base.units, base.up)


def export_input(ws: Workspace, dataset: DatasetInfo | None = None) -> ExportInput:
    """The `ExportInput` of a workspace's accepted videos (their latest decision is accept).

    What is held for the whole export is one short row per video (ids and categories for the split,
    the not-accepted decisions for the sidecar, counts); the accepted videos' poses, alignments and
    artifacts are streamed from the workspace page by page while the export writes."""
    options = PipelineConfig.from_dict(ws.config)
    accepted = ws.accepted_categories()
    missing = ws.accepted_without_pose()
    if missing is not None:
        raise InputError(
            f"video '{missing[0]}' was accepted in iteration {missing[1]} but has no pose there; "
            "the workspace is inconsistent (rerun `every9d align`)"
        )

    def videos() -> Iterator[DeferredVideo | ExportFailure]:
        for v in accepted_videos(ws):
            try:
                yield _WorkspaceVideo(
                    v.video_id,
                    v.category,
                    v,
                    recon_file(ws, v.video_id, v.recon_artifacts),
                    Path(ws.data_root),
                    ws.format,
                    options.data,
                    options.reconstruction.backend,
                )
            except Every9DError as exc:  # one video's data gone or unreadable: the others are exported
                yield ExportFailure(v.video_id, str(exc))

    decisions = [
        VideoDecision(vid, cat, d.iteration, d.decision, d.reason, d.who)
        for vid, cat, d in ws.final_decisions_except("accept")
    ]
    verification = {it: ws.decision_counts(it) for it in ws.iterations()}
    tried = ws.alignment_counts()
    references = {vid: max(1, tried.get(vid, 0)) for vid, _ in accepted}
    del tried
    return ExportInput(
        Path(ws.data_root),
        ws.format,
        dataset or dataset_info(ws),
        accepted,
        videos(),
        decisions,
        verification,
        references,
        effort=effort_summary(ws).to_dict(),
    )


@dataclass(frozen=True)
class _WorkspaceVideo(DeferredVideo):
    """An accepted video of a workspace, its record built where it is exported (a worker of the export):
    reading its sequence and its reconstruction's cameras is most of what feeding the export costs."""

    video_id: str
    category: str
    accepted: AcceptedVideo
    recon: Path  # its reconstruction's file
    data_root: Path
    format: str
    data: LoaderOptions
    backend: str

    def build(self) -> ExportVideo:
        from every9d.reconstruction.types import ObjectReconstruction

        v, vid = self.accepted, self.video_id
        assert v.pose is not None
        seq = load_sequence(self.data_root, self.format, vid, self.data)
        world = world_frame(vid)
        if self.backend == "dataset" and seq.cameras is not None:
            # the reconstruction world is the dataset's: every frame of the video has a camera and a
            # pose, not only the reconstruction's subset
            numbers, cameras = seq.frame_numbers, [c.in_world(world) for c in seq.cameras]
            data_from_world: Similarity | None = Similarity.identity(dataset_frame(vid), world)
        else:
            numbers, cameras = ObjectReconstruction.load_cameras(self.recon)
            data_from_world = None
            if seq.cameras is not None:
                pos = {int(f): i for i, f in enumerate(seq.frame_numbers)}
                if all(int(f) in pos for f in numbers):
                    data_from_world = world_alignment(
                        cameras, [seq.cameras[pos[int(f)]] for f in numbers], data_frame=dataset_frame(vid)
                    )
        aligned = v.pose.kind == "aligned"
        depth_points = None
        if seq.depths is None:  # no dataset depth: the reconstruction's masked cloud gives a sparse one
            depth_points = np.asarray(ObjectReconstruction.load(self.recon).object_points, np.float64)
        return ExportVideo(
            video_id=vid,
            category=v.category,
            iteration=v.decision.iteration,
            reference=v.reference if aligned else vid,
            confidence=v.confidence if aligned else None,
            accepted_by=v.decision.who,
            reason=v.decision.reason,
            auto_accepted=v.decision.auto,
            world_from_obj=v.pose.world_from_obj,
            extent=v.pose.extent,
            frame_numbers=numbers,
            cameras=cameras,
            data_world_from_world=data_from_world,
            super_category=seq.meta.get("super_category"),
            sequence=seq,
            depth_points=depth_points,
        )


def export_workspace(
    ws: Workspace, out_dir: str | Path, options: ExportOptions = ExportOptions(), dataset: DatasetInfo | None = None
) -> ExportReport:
    """Export every accepted video of the workspace (see `every9d.export.dataset`)."""
    inp = export_input(ws, dataset)
    if not inp.accepted:
        raise InputError(f"workspace {ws.path}: no accepted video to export yet (run `every9d verify`)")
    return export_dataset(inp, out_dir, options)


def stats_from_workspace(ws: Workspace) -> StatsData:
    """The figures' data straight from a workspace (no export needed): the accepted videos' reconstructed
    frames' viewpoints, their categories, the verification per iteration and references per video."""
    from every9d.export.categories import DERIVED_SOURCE, super_category
    from every9d.export.stats import StatsData, ViewHistogram, directions_in_object
    from every9d.pipeline.poses import frame_poses

    views = ViewHistogram()
    per_cat: dict[str, ViewHistogram] = {}
    categories: dict[str, dict] = {}
    tried = ws.alignment_counts()
    references: Counter = Counter()
    for v in accepted_videos(ws):
        references[max(1, tried.get(v.video_id, 0))] += 1
        try:
            assert v.pose is not None  # accepted_videos raises for an accepted video without a pose
            fp = frame_poses(ws, v.pose, v.recon_artifacts)
        except Every9DError:
            continue  # a video whose reconstruction is gone shows in the counts only
        dirs = directions_in_object(fp.R, fp.t)
        views.add(dirs)
        per_cat.setdefault(v.category, ViewHistogram()).add(dirs)
        c = categories.setdefault(v.category, {"videos": 0, "frames": 0, "super_category": super_category(v.category)})
        c["videos"] += 1
        c["frames"] += len(fp)
    verification = {it: ws.decision_counts(it) for it in ws.iterations()}
    return StatsData(
        f"workspace {ws.path.name}",
        views,
        per_cat,
        categories,
        [DERIVED_SOURCE],
        verification,
        dict(references),
        effort_summary(ws).to_dict(),
    )
