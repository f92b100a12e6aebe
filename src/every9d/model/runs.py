"""A training run's folder: its config, resumable checkpoint and the model it holds.

    RUN/config.json     {"schema": "every9d.model.run", "version": 1, "model": ModelConfig, "train": TrainConfig,
                         "parameters": counts}
    RUN/checkpoint.pt   torch file: {"schema", "version", "step", "epoch", "batch_in_epoch", "model" (state
                         without a frozen encoder), "encoder_digest", "optimizer", "scheduler", "rng"}
    RUN/losses.jsonl    one line per step (see `logs`), RUN/losses.png its plot

The checkpoint is written to a temporary file and renamed, so an interrupted save leaves the previous
one intact. It is read with `torch.load(weights_only=True)`: tensors and plain data only.
"""

from __future__ import annotations

import json
import os
import random
from pathlib import Path

import numpy as np

from every9d.errors import InputError, require
from every9d.model.config import ModelConfig, TrainConfig, model_config_from_dict, to_dict, train_config_from_dict

torch = require("torch", "neural", "the pose model")

SCHEMA = "every9d.model.run"
VERSION = 1
CONFIG_FILE, CHECKPOINT_FILE = "config.json", "checkpoint.pt"


def write_config(run: Path, model_cfg: ModelConfig, train_cfg: TrainConfig, parameters: dict) -> None:
    run.mkdir(parents=True, exist_ok=True)
    data = {
        "schema": SCHEMA,
        "version": VERSION,
        "model": to_dict(model_cfg),
        "train": to_dict(train_cfg),
        "parameters": parameters,
    }
    tmp = run / (CONFIG_FILE + ".tmp")
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    os.replace(tmp, run / CONFIG_FILE)


def read_config(run: Path) -> tuple[ModelConfig, TrainConfig, dict]:
    path = Path(run) / CONFIG_FILE
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: not found (is {run} a training run folder written by `every9d train`?)") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: cannot read the run config ({exc})") from None
    if not isinstance(data, dict) or data.get("schema") != SCHEMA or data.get("version") != VERSION:
        raise InputError(f"{path}: expected schema {SCHEMA!r} version {VERSION}")
    return (
        model_config_from_dict(data.get("model", {}), f"{path}: model"),
        train_config_from_dict(data.get("train", {}), f"{path}: train"),
        data.get("parameters", {}),
    )


def _rng_state() -> dict:
    np_state = np.random.get_state()
    state = {
        "torch": torch.get_rng_state(),
        "python": list(random.getstate()[1]),
        "python_pos": random.getstate()[2],
        "numpy_keys": torch.from_numpy(np_state[1].astype(np.int64)),
        "numpy_pos": int(np_state[2]),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    random.setstate((3, tuple(state["python"]), state["python_pos"]))
    np.random.set_state(("MT19937", state["numpy_keys"].numpy().astype(np.uint32), state["numpy_pos"], 0, 0.0))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(
    run: Path,
    model,
    optimizer,
    scheduler,
    step: int,
    epoch: int,
    batch_in_epoch: int,
    second_position: tuple[int, int] | None = None,
) -> Path:
    path = Path(run) / CHECKPOINT_FILE
    state = {
        "schema": SCHEMA,
        "version": VERSION,
        "step": int(step),
        "epoch": int(epoch),
        "batch_in_epoch": int(batch_in_epoch),
        "model": model.trainable_state_dict(),
        "encoder_digest": model.encoder.digest() if model.encoder.frozen else "",
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "rng": _rng_state(),
    }
    if second_position is not None:
        state["second_epoch"], state["second_batch"] = (int(x) for x in second_position)
    tmp = path.with_suffix(".pt.tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)
    return path


def read_checkpoint(run: Path, map_location="cpu") -> dict:
    path = Path(run) / CHECKPOINT_FILE
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except FileNotFoundError:
        raise InputError(f"{path}: no checkpoint (train first with `every9d train --out {run}`)") from None
    except (RuntimeError, OSError, EOFError) as exc:
        raise InputError(f"{path}: cannot read the checkpoint ({exc})") from None
    if not isinstance(state, dict) or state.get("schema") != SCHEMA or state.get("version") != VERSION:
        raise InputError(f"{path}: not an every9d model checkpoint (schema {SCHEMA!r} version {VERSION})")
    return state


def restore(model, state: dict, where: str, optimizer=None, scheduler=None) -> None:
    """Load a checkpoint's weights (and optimiser, scheduler and RNG states when given)."""
    model.load_trainable_state_dict(state["model"], where)
    if state.get("encoder_digest") and model.encoder.frozen and model.encoder.digest() != state["encoder_digest"]:
        raise InputError(
            f"{where}: the image encoder weights ({model.encoder.cfg.backend}) differ from those the "
            "model was trained with; point the encoder config at the same weights"
        )
    if optimizer is not None:
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        _set_rng_state(state["rng"])


def load_model(run: str | Path, device: str = "cpu", encoder_model=None):
    """The trained network of a run folder, in eval mode on `device`."""
    from every9d.model.network import PoseNet

    run = Path(run)
    model_cfg, _, _ = read_config(run)
    model = PoseNet(model_cfg, encoder_model=encoder_model)
    restore(model, read_checkpoint(run), str(run / CHECKPOINT_FILE))
    return model.to(device).eval()
