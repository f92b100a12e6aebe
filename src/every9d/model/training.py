"""Training of the pose model over an iterable of batches (the batch dicts of docs/export-format.md).

    train(data, out=RUN, model_cfg=ModelConfig(), train_cfg=TrainConfig(), second_data=None)

`data` is a data source: a callable `data(epoch, rank, world_size) -> iterable of batches` (the export
loader's `every9d.model.data.ExportData`) or a list of batches (re-used every epoch, sharded by index
under DDP). Epochs follow each other until `steps` optimiser steps are done.

- Resumable: RUN/checkpoint.pt holds the weights, AdamW and StepLR states, the step, the data position
  (epoch, batch within it) and the RNG states; `train` on an existing run continues from it with the
  run's stored model config (a different one is an error). Point sampling depends only on (sample
  key, seed, step), so a resumed run from a deterministic data source repeats the uninterrupted one.
- Mixed batches (the paper's ImageNet3D setting): with `second_data`, every step concatenates one batch
  of each; with `second_orientation_only` the second's samples get only the rotation loss
  (has_translation False).
- DDP: inside a process group (torchrun, or `distributed.launch`) each rank draws its shard, the model
  is wrapped in DistributedDataParallel, rank 0 logs and checkpoints.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace
from pathlib import Path

from every9d.errors import InputError, require
from every9d.model import distributed
from every9d.model.config import ModelConfig, TrainConfig, to_dict
from every9d.model.logs import LossLog, plot_log
from every9d.model.losses import pose_loss
from every9d.model.network import BATCH_TENSORS, PoseNet, count_parameters, format_parameters
from every9d.model.runs import CHECKPOINT_FILE, read_checkpoint, read_config, restore, save_checkpoint, write_config

torch = require("torch", "neural", "training the pose model")

DataSource = Callable[[int, int, int], Iterable[dict]]
RESUMABLE_CHANGES = ("steps", "progress", "device", "checkpoint_every")


def _diff(a, b) -> str:
    """Names of the fields where two configs differ (nested as a.b)."""

    def flat(d, prefix=""):
        out = {}
        for k, v in d.items():
            out.update(flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {prefix + k: v})
        return out

    fa, fb = flat(to_dict(a)), flat(to_dict(b))
    return "differs in " + ", ".join(sorted(k for k in fa if fa[k] != fb.get(k)))


@dataclass
class InMemoryBatches:
    """A list of batches as a data source: every epoch the same order; rank r of w takes batches r, r+w, ..."""

    batches: list

    def __call__(self, epoch: int, rank: int = 0, world_size: int = 1):
        return self.batches[rank::world_size]


def as_source(data) -> DataSource:
    if callable(data):
        return data
    if isinstance(data, (list, tuple)):
        if not data:
            raise InputError("training data: the list of batches is empty")
        return InMemoryBatches(list(data))
    raise InputError("training data: expected a callable (epoch, rank, world_size) -> batches, or a list of batches")


def resolve_device(device: str, local_rank: int = 0) -> str:
    if device == "auto":
        return f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise InputError(f"--device {device}: CUDA is not available on this machine (use cpu or auto)")
    if device == "cuda":
        return f"cuda:{local_rank}"
    return device


def to_device(batch: dict, device) -> dict:
    return {
        k: (v.to(device, non_blocking=True) if hasattr(v, "to") and k in BATCH_TENSORS else v) for k, v in batch.items()
    }


def concat_batches(a: dict, b: dict, orientation_only_b: bool) -> dict:
    """One batch of a's samples then b's; b's has_translation forced False when orientation-only."""
    if a["rgb"].shape[-1] != b["rgb"].shape[-1]:
        raise InputError(
            f"mixed batches: crop sizes differ ({a['rgb'].shape[-1]} vs {b['rgb'].shape[-1]}); "
            "collate both datasets to the same size"
        )
    b = dict(b)
    if orientation_only_b:
        b["has_translation"] = torch.zeros_like(b["has_translation"], dtype=torch.bool)
    out = {}
    for k in set(a) & set(b):
        va, vb = a[k], b[k]
        if hasattr(va, "shape") and hasattr(vb, "shape"):
            out[k] = torch.cat([va.to(vb.device) if hasattr(va, "to") else va, vb])
        elif isinstance(va, (list, tuple)):
            out[k] = list(va) + list(vb)
    return out


class _Stream:
    """Batches of a data source across epochs, with the position needed to resume."""

    def __init__(
        self, source: DataSource, rank: int, world: int, epoch: int = 0, position: int = 0, name: str = "data"
    ):
        self.source, self.rank, self.world, self.name = source, rank, world, name
        self.epoch, self.position = epoch, 0
        self._it = iter(self.source(self.epoch, rank, world))
        for _ in range(position):  # skip what the checkpointed run already consumed in this epoch
            self.next()

    def next(self) -> dict:
        try:
            batch = next(self._it)
        except StopIteration:
            if self.position == 0:
                raise InputError(
                    f"{self.name}: epoch {self.epoch} gave no batch for rank {self.rank} of {self.world}"
                ) from None
            self.epoch, self.position = self.epoch + 1, 0
            self._it = iter(self.source(self.epoch, self.rank, self.world))
            try:
                batch = next(self._it)
            except StopIteration:
                raise InputError(
                    f"{self.name}: epoch {self.epoch} gave no batch for rank {self.rank} of {self.world}"
                ) from None
        self.position += 1
        return batch


@dataclass
class TrainResult:
    run: Path
    step: int
    last: dict
    parameters: dict


def train(
    data,
    out: str | Path,
    model_cfg: ModelConfig | None = None,
    train_cfg: TrainConfig | None = None,
    second_data=None,
    encoder_model=None,
    resume: bool = True,
) -> TrainResult:
    """Train (or resume) the pose model into the run folder `out`; see the module docstring."""
    out = Path(out)
    created_group = distributed.init_from_env()
    rank, world, local_rank = distributed.current()
    try:
        return _train(
            as_source(data),
            out,
            model_cfg,
            train_cfg,
            None if second_data is None else as_source(second_data),
            encoder_model,
            resume,
            rank,
            world,
            local_rank,
        )
    finally:
        if created_group:
            torch.distributed.destroy_process_group()


def _train(source, out, model_cfg, train_cfg, second, encoder_model, resume, rank, world, local_rank) -> TrainResult:
    has_ckpt = resume and (out / CHECKPOINT_FILE).exists()
    if has_ckpt:
        stored_model, stored_train, _ = read_config(out)
        if model_cfg is not None and to_dict(model_cfg) != to_dict(stored_model):
            raise InputError(
                f"{out}: the run was started with another model config ({_diff(model_cfg, stored_model)}); "
                "resume with the same one or use a new --out folder"
            )
        if train_cfg is not None:
            given = replace(train_cfg, **{k: getattr(stored_train, k) for k in RESUMABLE_CHANGES})
            if to_dict(given) != to_dict(stored_train):
                raise InputError(
                    f"{out}: the run was started with another training config "
                    f"({_diff(given, stored_train)}); only {', '.join(RESUMABLE_CHANGES)} may change "
                    "on resume"
                )
            stored_train = replace(stored_train, **{k: getattr(train_cfg, k) for k in RESUMABLE_CHANGES})
        model_cfg, train_cfg = stored_model, stored_train
    train_cfg = train_cfg or TrainConfig()
    model_cfg = model_cfg or ModelConfig()
    model_cfg.validate()
    train_cfg.validate()
    device = resolve_device(train_cfg.device, local_rank)
    if device.startswith("cuda"):
        torch.cuda.set_device(torch.device(device))
    torch.manual_seed(train_cfg.seed)  # same initial weights on every rank
    model = PoseNet(model_cfg, encoder_model=encoder_model).to(device)
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=train_cfg.lr, weight_decay=train_cfg.weight_decay)
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=train_cfg.decay_every, gamma=train_cfg.lr_decay)
    counts = count_parameters(model)
    step, epoch, position, second_pos = 0, 0, 0, (0, 0)
    if has_ckpt:
        state = read_checkpoint(out, map_location=device)
        restore(model, state, str(out / CHECKPOINT_FILE), optimizer, scheduler)
        step, epoch, position = state["step"], state["epoch"], state["batch_in_epoch"]
        second_pos = (state.get("second_epoch", 0), state.get("second_batch", 0))
    if rank == 0:
        write_config(out, model_cfg, train_cfg, counts)
        print(format_parameters(counts), flush=True)
    net = model
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[local_rank] if device.startswith("cuda") else None
        )
    stream = _Stream(source, rank, world, epoch, position)
    second_stream = None if second is None else _Stream(second, rank, world, *second_pos, name="second dataset")
    log = LossLog(out / "losses.jsonl", resume_step=step) if rank == 0 else None
    from tqdm import tqdm

    bar = tqdm(
        total=train_cfg.steps,
        initial=min(step, train_cfg.steps),
        desc="train",
        unit="step",
        disable=not train_cfg.progress or rank != 0,
        dynamic_ncols=True,
    )
    last: dict = {}
    net.train()
    try:
        while step < train_cfg.steps:
            t0 = time.perf_counter()
            batch = stream.next()
            if second_stream is not None:
                batch = concat_batches(batch, second_stream.next(), train_cfg.second_orientation_only)
            batch = to_device(batch, device)
            step += 1
            pred = net(batch, seed=train_cfg.seed, step=step)
            loss, terms = pose_loss(pred, batch, train_cfg.loss)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if train_cfg.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(params, train_cfg.grad_clip)
            optimizer.step()
            lr = optimizer.param_groups[0]["lr"]
            scheduler.step()
            terms = distributed.mean_over_ranks({"loss": loss.detach(), **terms})
            last = {
                "step": step,
                "epoch": stream.epoch,
                **{k: float(v) for k, v in terms.items()},
                "lr": lr,
                "seconds": round(time.perf_counter() - t0, 4),
            }
            if log is not None:
                log.write(last)
            bar.update(1)
            bar.set_postfix(loss=f"{last['loss']:.3f}", rot=f"{last['rotation_deg']:.0f}deg")
            if step % train_cfg.checkpoint_every == 0 or step == train_cfg.steps:
                _checkpoint(out, rank, world, model, optimizer, scheduler, step, stream, second_stream, log)
    finally:
        bar.close()
        if log is not None:
            log.close()
    return TrainResult(out, step, last, counts)


def _checkpoint(out, rank, world, model, optimizer, scheduler, step, stream, second_stream, log) -> None:
    if rank == 0:
        second_pos = None if second_stream is None else (second_stream.epoch, second_stream.position)
        save_checkpoint(out, model, optimizer, scheduler, step, stream.epoch, stream.position, second_pos)
        plot_log(log.path, out / "losses.png")
    if world > 1:
        torch.distributed.barrier()
