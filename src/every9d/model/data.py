"""Batches from the exported dataset's WebDataset shards (`every9d export`).

The export owns the shard format and its loader (`every9d.export.loader`); this module only asks it for
this rank's batches and adds each sample's evaluator id `image_id = "<video_id>/<frame>"` (the ids of
`gt/*.jsonl`). `_dataset` is the one place that builds the loader.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from every9d.errors import InputError


def _loader():
    from every9d.export import loader

    return loader


def image_id(sample: dict) -> str:
    """The evaluator id of a sample: "<video_id>/<frame>" (as every9d's pose exports write it)."""
    try:
        return f"{sample['video_id']}/{int(sample['frame'])}"
    except (KeyError, TypeError, ValueError):
        raise InputError(
            f"sample {sample.get('key', '?')}: pose.json needs 'video_id' and an integer 'frame'"
        ) from None


def _dataset(
    root: str | Path,
    split: str,
    shuffle: bool,
    seed: int,
    epoch: int,
    rank: int,
    world_size: int,
    batch_size: int | None = None,
):
    loader = _loader()
    root = Path(root)
    if not (root / "shards").is_dir():
        raise InputError(f"{root}: no shards/ folder (expected an `every9d export` output directory)")
    ds = loader.ShardDataset(
        root, split, seed=seed, shuffle=shuffle, batch_size=batch_size, rank=rank, world_size=world_size
    )
    ds.set_epoch(epoch)
    return ds


def export_samples(
    root: str | Path, split: str, shuffle: bool, seed: int, epoch: int, rank: int, world_size: int
) -> Iterator[dict]:
    """The loader's per-sample dicts (docs/export-format.md) of `split`, this rank's share, in this epoch's order."""
    return iter(_dataset(root, split, shuffle, seed, epoch, rank, world_size))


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
    """Batch dicts of `loader.collate(samples, size)` plus "image_id". Every rank gets the same number of
    batches (the loader's plan: full batches first, the last few of an epoch smaller); `drop_last` leaves
    out those smaller ones (training keeps equal batch sizes)."""
    loader = _loader()
    for chunk in _dataset(root, split, shuffle, seed, epoch, rank, world_size, batch_size=batch_size):
        if drop_last and len(chunk) < batch_size:
            continue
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
            # keep the smaller last batches: dropping them on one rank only would desynchronise DDP
            drop_last=False,
        )
