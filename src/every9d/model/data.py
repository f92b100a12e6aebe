"""Batches from the exported dataset's WebDataset shards (`every9d.export`, issue 12).

The export owns the shard format and its loader (`every9d.export.loader`, imported lazily here);
this module only groups its samples into batches for the model and adds each sample's evaluator id
`image_id = "<video_id>/<frame>"` (the ids of `gt/*.jsonl`). `export_samples` is the one place that
calls the loader.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

from every9d.errors import Every9DError, InputError


class ExportLoaderMissing(Every9DError):
    """The shard loader (`every9d.export.loader`) is not part of this installation."""


def _loader():
    import importlib

    try:
        return importlib.import_module("every9d.export.loader")
    except ModuleNotFoundError as exc:
        if exc.name not in ("every9d.export", "every9d.export.loader"):
            raise
        raise ExportLoaderMissing(
            "reading exported shards needs every9d.export.loader (the dataset export), which is not in this "
            "checkout; train from Python with your own batches (every9d.model.training.train) meanwhile"
        ) from None


def image_id(sample: dict) -> str:
    """The evaluator id of a sample: "<video_id>/<frame>" (as every9d's pose exports write it)."""
    try:
        return f"{sample['video_id']}/{int(sample['frame'])}"
    except (KeyError, TypeError, ValueError):
        raise InputError(
            f"sample {sample.get('key', '?')}: pose.json needs 'video_id' and an integer 'frame'"
        ) from None


def export_samples(
    root: str | Path, split: str, shuffle: bool, seed: int, epoch: int, rank: int, world_size: int
) -> Iterator[dict]:
    """The loader's per-sample dicts (SAMPLES.md) of `split`, this rank's share, in this epoch's order."""
    loader = _loader()
    root = Path(root)
    if not (root / "shards").is_dir():
        raise InputError(f"{root}: no shards/ folder (expected an `every9d export` output directory)")
    return iter(
        loader.iter_samples(root, split, shuffle=shuffle, seed=seed, epoch=epoch, rank=rank, world_size=world_size)
    )


def export_batches(
    root: str | Path,
    split: str,
    batch_size: int,
    size: int,
    shuffle: bool = False,
    seed: int = 0,
    epoch: int = 0,
    rank: int = 0,
    world_size: int = 1,
    drop_last: bool = False,
) -> Iterator[dict]:
    """Batch dicts of `loader.collate(samples, size)` plus "image_id"; `drop_last` for training."""
    loader = _loader()
    chunk: list[dict] = []
    for sample in export_samples(root, split, shuffle, seed, epoch, rank, world_size):
        chunk.append(sample)
        if len(chunk) == batch_size:
            yield _collate(loader, chunk, size)
            chunk = []
    if chunk and not drop_last:
        yield _collate(loader, chunk, size)


def _collate(loader, samples: list[dict], size: int) -> dict:
    batch = loader.collate(samples, size=size)
    batch["image_id"] = [image_id(s) for s in samples]
    return batch


@dataclass
class ExportData:
    """A training data source over exported shards: shuffled per epoch, sharded per DDP rank (picklable)."""

    root: str
    split: str = "train"
    batch_size: int = 32
    size: int = 224
    seed: int = 0

    def __call__(self, epoch: int, rank: int = 0, world_size: int = 1) -> Iterator[dict]:
        return export_batches(
            self.root,
            self.split,
            self.batch_size,
            self.size,
            shuffle=True,
            seed=self.seed,
            epoch=epoch,
            rank=rank,
            world_size=world_size,
            drop_last=True,
        )
