"""An `ExportInput` whose accepted poses are the ground truth of a dataset with known poses (the
synthetic world): a dataset product without running the pipeline, for tests, benchmarks and for
training a model on the synthetic world.

`world_from_data` optionally puts each video in a "reconstruction world" that differs from the
dataset's by a known similarity (as an SfM reconstruction would), to exercise the unit conversion:
the export must then give back the dataset's own poses.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from every9d.data.loaders import list_sequences, load_sequence
from every9d.errors import InputError
from every9d.export.inputs import DatasetInfo, ExportInput, ExportVideo
from every9d.geometry import Camera, Similarity

SYNTH_DATASET = DatasetInfo(name="synth", version="1", units="metres", up=(0.0, 0.0, 1.0))


def ground_truth_video(
    seq,
    world_from_data: Similarity | None = None,
    iteration: int = 0,
    reference: str | None = None,
    accepted_by: str = "ground truth",
) -> ExportVideo:
    """An ExportVideo with the sequence's ground-truth pose; in a reconstruction world
    `world = world_from_data(data)` when given (cameras and pose re-expressed, units scaled)."""
    if seq.gt is None or seq.cameras is None:
        raise InputError(f"sequence {seq.video_id}: no ground truth or no cameras to export")
    cameras = list(seq.cameras)
    world_from_obj = seq.gt.world_from_obj.renamed(dst="world", src="obj")
    extent = np.asarray(seq.gt.extent, float)
    data_world_from_world = Similarity.identity("data", "world")
    if world_from_data is not None:
        W = world_from_data.renamed(dst="", src="")
        D = W.inverse()  # data_from_world, scale s = 1 / W.scale
        s = D.scale
        # a camera rigid in dataset units: X_cam = R X_data + t; in reconstruction units X_cam / s
        cameras = []
        for c in seq.cameras:
            M = Similarity(scale=1.0 / s) @ c.cam_from_world.renamed(dst="", src="") @ D
            cameras.append(Camera.from_Rt(c.K, M.R, M.t, c.width, c.height))
        T = W @ seq.gt.world_from_obj.renamed(dst="", src="")  # scale 1/s
        world_from_obj = Similarity(T.R, T.t, 1.0, "world", "obj")
        extent = extent / s
        data_world_from_world = D.renamed(dst="data", src="world")
    return ExportVideo(
        video_id=seq.video_id,
        category=seq.category,
        iteration=iteration,
        reference=reference or seq.video_id,
        confidence=None,
        accepted_by=accepted_by,
        world_from_obj=world_from_obj,
        extent=extent,
        frame_numbers=seq.frame_numbers,
        cameras=cameras,
        data_world_from_world=data_world_from_world,
        reason="ground truth",
    )


def ground_truth_input(
    root: Path,
    fmt: str = "synth",
    video_ids: list[str] | None = None,
    dataset: DatasetInfo = SYNTH_DATASET,
    world_from_data: Callable[[str], Similarity] | None = None,
    skip_bad: bool = True,
) -> ExportInput:
    """ExportInput accepting every video of `root` (except deliberately bad ones) with its ground truth.

    `world_from_data(video_id)` gives a per-video reconstruction world (None: the dataset's own)."""
    root = Path(root)
    ids = list(video_ids) if video_ids is not None else list_sequences(root, fmt)
    accepted = []
    for vid in ids:
        seq = load_sequence(root, fmt, vid)
        if skip_bad and seq.meta.get("bad"):
            continue
        accepted.append((vid, seq.category))

    def videos() -> Iterator[ExportVideo]:
        for vid, _ in accepted:
            seq = load_sequence(root, fmt, vid)
            yield ground_truth_video(seq, None if world_from_data is None else world_from_data(vid))

    return ExportInput(
        data_root=root,
        format=fmt,
        dataset=dataset,
        accepted=accepted,
        videos=videos(),
        verification={0: {"accept": len(accepted), "filter": len(ids) - len(accepted)}},
        references_per_video={vid: 1 for vid, _ in accepted},
    )
