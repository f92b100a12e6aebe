"""A tiny synthetic world and its ground truth exported as a dataset, shared by the export tests.

The accepted poses are the world's ground truth, expressed in a per-video "reconstruction world" that
differs from the dataset's by a known similarity (random rotation, translation and scale 1/2.5), as an
SfM reconstruction would: the export must convert back to the dataset's units and frame, so comparing
its output with the world's own gt.jsonl (written by the generator, independently) checks the chain.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from every9d.export.from_ground_truth import ground_truth_input
from every9d.export.inputs import ExportOptions
from every9d.geometry import Similarity, random_rotations

CATS = ("mug", "bottle", "chair")
VIDEOS_PER_CATEGORY = 4
FRAMES = 8
OPTIONS = ExportOptions(min_videos=3, test_videos=2, test_frames=4, shard_size=7, progress=False, max_side=40)
RECON_SCALE = 0.4  # reconstruction units per metre: dataset units per reconstruction unit = 2.5


def make_world(root: Path) -> list[str]:
    from every9d.data.synthetic import SynthConfig, generate_world

    return generate_world(
        root,
        SynthConfig(
            categories=CATS,
            videos_per_category=VIDEOS_PER_CATEGORY,
            frames=FRAMES,
            size=64,
            n_bad=0,
            clutter=False,
            shadows=False,
            overwrite=True,
            progress=False,
        ),
    )


def world_from_data(video_id: str) -> Similarity:
    seed = int.from_bytes(hashlib.sha256(video_id.encode()).digest()[:4], "big")
    rng = np.random.default_rng(seed)
    R = random_rotations(1, rng)[0]
    return Similarity(R=R, t=rng.normal(size=3), scale=RECON_SCALE, dst="world", src="data")


def gt_input(root: Path, video_ids=None, reconstruction_world: bool = True):
    return ground_truth_input(
        root, video_ids=video_ids, world_from_data=world_from_data if reconstruction_world else None
    )


def world_gt(root: Path) -> dict[str, dict]:
    """image_id -> record of the generator's own gt.jsonl (metres, dataset cameras)."""
    out = {}
    for line in (Path(root) / "gt.jsonl").read_text().splitlines():
        r = json.loads(line)
        out[r["image_id"]] = r
    return out
