"""The exact per-epoch order of the shard samples and its split across DDP ranks and DataLoader workers.

Why not WebDataset's own splitting: `split_by_node`/`split_by_worker` deal out whole shards, so with a
shard count not divisible by ranks x workers some ranks get more samples (DDP then hangs at the end of
an epoch or, with `with_epoch`, cuts samples); `resampled=True` samples shards with replacement, so
samples repeat and others are missed within an epoch. Here the split is made on samples, using the
per-shard counts of shards/index.json:

1. Epoch order: the shards in a random order (seed, epoch), each shard's samples in a random order
   (seed, epoch, shard). Concatenated, that is one stream of all N samples.
2. Ranks: rank r gets a contiguous slice of the stream, of floor(N / W) or ceil(N / W) samples. Shard
   counts need not be divisible by anything: a shard at a slice boundary is shared by two ranks.
3. Batches (when the dataset batches): every rank yields the same number of batches,
   b = ceil(N / (W * B)); its batches are full (B samples) except the last few, which are smaller so that
   the rank's samples fill exactly b batches (each non-empty). So no sample is repeated or dropped and DDP
   ranks step together. Without batching, ranks yield floor or ceil of N / W samples.
4. Workers: worker w of a rank takes a contiguous run of that rank's batches (or samples), so it reads
   each shard it touches once, sequentially, holding at most one shard's selected samples in memory.

All functions here are pure and cheap: nothing of size N is materialised.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from every9d.errors import InputError


def shard_order(n_shards: int, seed: int, epoch: int, shuffle: bool) -> np.ndarray:
    """The shards' order in this epoch."""
    if not shuffle:
        return np.arange(n_shards)
    return np.random.default_rng([int(seed), int(epoch), 0]).permutation(n_shards)


def within_shard_order(n: int, seed: int, epoch: int, shard: int, shuffle: bool) -> np.ndarray:
    """The order of one shard's samples (positions in the tar) in this epoch."""
    if not shuffle:
        return np.arange(n)
    return np.random.default_rng([int(seed), int(epoch), 1, int(shard)]).permutation(n)


def rank_counts(n_total: int, world_size: int) -> np.ndarray:
    """Samples per rank: floor or ceil of n_total / world_size, the larger ones first."""
    base, extra = divmod(int(n_total), int(world_size))
    return np.array([base + (r < extra) for r in range(world_size)], dtype=np.int64)


def batches_per_rank(n_total: int, world_size: int, batch_size: int) -> int:
    """b = ceil(N / (W B)): the batches every rank yields."""
    return -(-int(n_total) // (int(world_size) * int(batch_size)))


def batch_sizes(n: int, n_batches: int, batch_size: int) -> list[int]:
    """`n` samples in exactly `n_batches` non-empty batches of at most `batch_size`: full batches first,
    the shortfall taken from the last batches (each keeps at least one sample)."""
    if not (n_batches <= n <= n_batches * batch_size):
        raise InputError(f"{n} samples cannot fill {n_batches} batches of 1..{batch_size}")
    sizes = [batch_size] * n_batches
    deficit = n_batches * batch_size - n
    i = n_batches - 1
    while deficit > 0:
        take = min(deficit, batch_size - 1)
        sizes[i] -= take
        deficit -= take
        i -= 1
    return sizes


@dataclass(frozen=True)
class Run:
    """Samples of one shard for one worker: positions `order[lo:hi]` of the shard's epoch order."""

    shard: int
    lo: int
    hi: int


@dataclass(frozen=True)
class WorkerPlan:
    """What one (rank, worker) reads and yields in one epoch.

    `runs`: the shard runs in stream order; `batches`: sizes of the batches it yields (None when the
    dataset yields samples); `n_samples`: their total.
    """

    runs: tuple[Run, ...]
    batches: tuple[int, ...] | None
    n_samples: int


def plan(
    counts,
    seed: int,
    epoch: int,
    rank: int,
    world_size: int,
    worker: int = 0,
    num_workers: int = 1,
    batch_size: int | None = None,
    shuffle: bool = True,
) -> WorkerPlan:
    """The plan of one (rank, worker) for one epoch (see the module docstring)."""
    counts = np.asarray(counts, dtype=np.int64)
    if not (0 <= rank < world_size) or not (0 <= worker < num_workers):
        raise InputError(f"rank {rank} of {world_size}, worker {worker} of {num_workers}: out of range")
    n_total = int(counts.sum())
    per_rank = rank_counts(n_total, world_size)
    rank_start = int(per_rank[:rank].sum())
    n_rank = int(per_rank[rank])
    if batch_size is None:
        base, extra = divmod(n_rank, num_workers)
        sizes = [base + (w < extra) for w in range(num_workers)]
        lo = rank_start + sum(sizes[:worker])
        hi = lo + sizes[worker]
        batches = None
    else:
        b = batches_per_rank(n_total, world_size, batch_size)
        if int(per_rank.min()) < b:
            raise InputError(
                f"{n_total} samples cannot give {world_size} ranks {b} non-empty batches each "
                f"(batch size {batch_size}): use fewer ranks or a smaller batch size"
            )
        sizes = batch_sizes(n_rank, b, batch_size)
        first, last = worker * b // num_workers, (worker + 1) * b // num_workers
        lo = rank_start + sum(sizes[:first])
        hi = lo + sum(sizes[first:last])
        batches = tuple(sizes[first:last])
    order = shard_order(len(counts), seed, epoch, shuffle)
    ends = np.cumsum(counts[order])
    starts = ends - counts[order]
    runs = []
    for j in range(int(np.searchsorted(ends, lo, side="right")), len(order)):
        if starts[j] >= hi:
            break
        a, z = max(lo, int(starts[j])), min(hi, int(ends[j]))
        if z > a:
            runs.append(Run(int(order[j]), a - int(starts[j]), z - int(starts[j])))
    return WorkerPlan(tuple(runs), batches, hi - lo)
