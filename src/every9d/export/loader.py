"""A PyTorch `IterableDataset` over the exported shards, and `collate` (the batch of docs/export-format.md).

    from torch.utils.data import DataLoader
    from every9d.export.loader import ShardDataset

    ds = ShardDataset("DIR", "train", batch_size=32, image_size=224, rank=rank, world_size=world_size)
    loader = DataLoader(ds, batch_size=None, num_workers=4)   # the dataset batches; DataLoader must not
    for epoch in range(n_epochs):
        ds.set_epoch(epoch)                                   # new shard and within-shard order
        for batch in loader: ...

Each epoch every sample is yielded exactly once over all ranks and workers, and every rank yields
`len(ds)` batches (see `every9d.export.sampling` for how, and why WebDataset's shard-level splitting,
`resampled=True` and `with_epoch` do not give that). Shard counts need not be divisible by ranks or
workers: the split is on samples. `set_epoch` reaches the workers because DataLoader hands each
worker a fresh copy of the dataset at every `iter(loader)`; with `persistent_workers=True` the copies
keep the epoch they started with, so do not combine it with `set_epoch`.

Without `batch_size` the dataset yields single samples (dicts, see `every9d.export.shards.decode_sample`);
ranks then get floor or ceil of N / world_size samples each.

Memory: a worker holds the selected samples of the one shard it is reading (encoded bytes), so at most
about shard_size encoded samples.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from every9d.errors import InputError, require
from every9d.export import sampling
from every9d.export.shards import decode_sample, iter_raw_samples, read_index

torch = require("torch", "neural", "The every9d.export PyTorch loader")


def _dist_rank_world() -> tuple[int, int]:
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


class ShardDataset(torch.utils.data.IterableDataset):  # type: ignore[name-defined]  # torch is loaded lazily
    """The samples of one split of an export.

    Args:
        root: the export folder DIR (or its shards/ folder).
        split: "train" or "test".
        seed: seed of the per-epoch orders.
        shuffle: shuffle shards and samples within shards every epoch (False: file order).
        batch_size: yield batches of this many samples (equal batch counts on every rank), else samples.
        image_size: with batch_size, collate batches to this square size (`collate`); without it a batch
            is the list of sample dicts.
        rank, world_size: this process's DDP rank; default from torch.distributed (0 / 1 if not initialised).
        transform: applied to every decoded sample before batching (e.g. augmentation).
    """

    def __init__(
        self,
        root: str | Path,
        split: str = "train",
        seed: int = 0,
        shuffle: bool = True,
        batch_size: int | None = None,
        image_size: int | None = None,
        rank: int | None = None,
        world_size: int | None = None,
        transform: Callable[[dict], dict] | None = None,
    ):
        super().__init__()
        root = Path(root)
        shard_dir = root / "shards" if (root / "shards").is_dir() else root
        self.shards = read_index(shard_dir, split)
        self.counts = np.array([n for _, n in self.shards], dtype=np.int64)
        if self.counts.sum() == 0:
            raise InputError(f"{shard_dir}: split {split!r} has no samples")
        if batch_size is not None and (isinstance(batch_size, bool) or int(batch_size) < 1):
            raise InputError(f"ShardDataset: batch_size must be a positive integer or None, got {batch_size!r}")
        if image_size is not None and batch_size is None:
            raise InputError("ShardDataset: image_size needs batch_size (or call collate on your own batches)")
        r0, w0 = _dist_rank_world()
        self.rank = r0 if rank is None else int(rank)
        self.world_size = w0 if world_size is None else int(world_size)
        if not 0 <= self.rank < self.world_size:
            raise InputError(f"ShardDataset: rank {self.rank} out of range for world size {self.world_size}")
        self.split, self.seed, self.shuffle = split, int(seed), bool(shuffle)
        self.batch_size = None if batch_size is None else int(batch_size)
        self.image_size = image_size
        self.transform = transform
        self.epoch = 0
        # fail now, not in a worker, when the counts cannot give every rank the same batch count
        sampling.plan(self.counts, self.seed, 0, self.rank, self.world_size, batch_size=self.batch_size)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        """Batches (or samples) this rank yields per epoch, over all its workers."""
        n = int(self.counts.sum())
        if self.batch_size is None:
            return int(sampling.rank_counts(n, self.world_size)[self.rank])
        return sampling.batches_per_rank(n, self.world_size, self.batch_size)

    def _worker(self) -> tuple[int, int]:
        info = torch.utils.data.get_worker_info()
        return (0, 1) if info is None else (info.id, info.num_workers)

    def samples(self, runs) -> Iterator[dict]:
        """Decoded samples of the given shard runs, in plan order."""
        for run in runs:
            path, n = self.shards[run.shard]
            order = sampling.within_shard_order(n, self.seed, self.epoch, run.shard, self.shuffle)[run.lo : run.hi]
            wanted = set(int(i) for i in order)
            last = max(wanted)
            raw: dict[int, dict] = {}
            count = 0
            for i, sample in enumerate(iter_raw_samples(path)):
                count = i + 1
                if i in wanted:
                    raw[i] = sample
                if i >= last:
                    break
            if count <= last:
                raise InputError(f"{path}: has {count} samples, shards/index.json says {n} (truncated shard?)")
            for i in order:
                s = decode_sample(raw.pop(int(i)), f"{path.name}: sample {int(i)}")
                yield self.transform(s) if self.transform is not None else s

    def __iter__(self):
        worker, n_workers = self._worker()
        p = sampling.plan(
            self.counts,
            self.seed,
            self.epoch,
            self.rank,
            self.world_size,
            worker,
            n_workers,
            self.batch_size,
            self.shuffle,
        )
        stream = self.samples(p.runs)
        if p.batches is None:
            yield from stream
            return
        for size in p.batches:
            batch = [next(stream) for _ in range(size)]
            yield collate(batch, self.image_size) if self.image_size is not None else batch


def _resize(x, size: int, mode: str):
    """x (C, h, w) float -> (C, size, size); bilinear antialiased for images, nearest at pixel centres else."""
    if x.shape[-2:] == (size, size):
        return x
    F = torch.nn.functional
    if mode == "bilinear":
        return F.interpolate(x[None], size=(size, size), mode="bilinear", align_corners=False, antialias=True)[0]
    return F.interpolate(x[None], size=(size, size), mode="nearest-exact")[0]


def collate(samples: list[dict], size: int) -> dict:
    """A batch of square samples resized to size x size (docs/export-format.md):
    rgb (B, 3, S, S) in [0, 1], depth (B, 1, S, S) (0 = unknown), mask (B, 1, S, S) in {0, 1}, K (B, 3, 3) of
    the S x S image (the crop's K scaled by S / side: exact with the pixel-corner convention, as
    `interpolate(align_corners=False)` samples at pixel centres), R (B, 3, 3), t (B, 3), extent (B, 3),
    has_depth, has_translation (B,) bool, and lists category, symmetry, key.

    A sample may have t (and extent) None: orientation-only data (has_translation False, zeros in t).
    """
    if not samples:
        raise InputError("collate: empty batch")
    size = int(size)
    rgb, depth, mask, K = [], [], [], []
    for s in samples:
        h, w = s["rgb"].shape[:2]
        if h != w:
            raise InputError(f"collate: sample {s.get('key')} is {w}x{h}, expected a square crop")
        img = torch.from_numpy(np.ascontiguousarray(s["rgb"])).permute(2, 0, 1).float().div_(255.0)
        rgb.append(_resize(img, size, "bilinear").clamp_(0.0, 1.0))
        depth.append(_resize(torch.from_numpy(np.asarray(s["depth"], np.float32))[None], size, "nearest"))
        mask.append(_resize(torch.from_numpy(np.asarray(s["mask"], np.float32))[None], size, "nearest"))
        f = size / float(w)
        K.append(np.diag([f, f, 1.0]) @ np.asarray(s["K"], np.float64))
    has_t = [s.get("t") is not None for s in samples]
    t = [np.asarray(s["t"], np.float64) if ok else np.zeros(3) for s, ok in zip(samples, has_t)]
    extent = [np.asarray(s["extent"], np.float64) if s.get("extent") is not None else np.zeros(3) for s in samples]
    return {
        "rgb": torch.stack(rgb),
        "depth": torch.stack(depth),
        "mask": torch.stack(mask),
        "K": torch.from_numpy(np.stack(K)).float(),
        "R": torch.from_numpy(np.stack([np.asarray(s["R"], np.float64) for s in samples])).float(),
        "t": torch.from_numpy(np.stack(t)).float(),
        "extent": torch.from_numpy(np.stack(extent)).float(),
        "has_depth": torch.tensor([bool(s.get("has_depth")) for s in samples]),
        "has_translation": torch.tensor(has_t),
        "category": [s["category"] for s in samples],
        "symmetry": [s.get("symmetry") for s in samples],
        "key": [s["key"] for s in samples],
    }
