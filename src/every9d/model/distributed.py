"""torch.distributed (DDP) for training: torchrun-compatible, or spawned here.

- Under `torchrun --nproc-per-node N ... every9d train ...` the environment has RANK, WORLD_SIZE,
  LOCAL_RANK, MASTER_ADDR and MASTER_PORT; `init_from_env` joins that process group (NCCL on GPUs,
  gloo on CPUs).
- `launch(fn, world_size, args)` starts `world_size` processes on this machine (spawn), each with that
  environment set, and runs `fn(*args)` in each: how `every9d train` uses several GPUs when started
  as one process. The tests run it on CPU with gloo.
Each rank trains on its own shard of the data (the data source is called with rank and world size);
DDP averages the gradients, so a global batch of B is B / world_size samples per rank.
"""

from __future__ import annotations

import os
import socket

from every9d.errors import require

torch = require("torch", "neural", "distributed training")
dist = torch.distributed


def current() -> tuple[int, int, int]:
    """(rank, world size, local rank) of this process (0, 1, 0 without a process group)."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", dist.get_rank()))
    return 0, 1, 0


def init_from_env(backend: str | None = None) -> bool:
    """Join the process group described by torchrun's environment; True if this call created it."""
    if not dist.is_available() or dist.is_initialized() or int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return False
    if backend is None:
        backend = "nccl" if torch.cuda.is_available() else "gloo"
    dist.init_process_group(backend=backend)
    return True


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _worker(local_rank: int, world_size: int, port: int, backend: str, fn, args) -> None:
    os.environ.update(
        {
            "RANK": str(local_rank),
            "WORLD_SIZE": str(world_size),
            "LOCAL_RANK": str(local_rank),
            "MASTER_ADDR": "127.0.0.1",
            "MASTER_PORT": str(port),
        }
    )
    dist.init_process_group(backend=backend, rank=local_rank, world_size=world_size)
    try:
        fn(*args)
    finally:
        dist.destroy_process_group()


def launch(fn, world_size: int, args: tuple = (), backend: str | None = None) -> None:
    """Run fn(*args) in `world_size` spawned processes forming one process group (loopback only).

    `fn` and `args` must be picklable (a module-level function and plain data or picklable objects)."""
    if backend is None:
        backend = "nccl" if torch.cuda.is_available() else "gloo"
    torch.multiprocessing.start_processes(
        _worker, args=(world_size, free_port(), backend, fn, args), nprocs=world_size, start_method="spawn", join=True
    )


def mean_over_ranks(values: dict) -> dict:
    """Average scalar tensors over the ranks (for logging; a no-op without a process group)."""
    if not (dist.is_available() and dist.is_initialized()):
        return values
    keys = sorted(values)
    t = torch.stack([values[k].detach().float().reshape(()) for k in keys])
    dist.all_reduce(t)
    t /= dist.get_world_size()
    return dict(zip(keys, t))
