"""`every9d train` and `every9d predict`: the monocular 9D pose baseline on an exported dataset."""

from __future__ import annotations

from pathlib import Path

import typer

from every9d.errors import InputError

ENCODERS = ("efficientnet-lite0", "dinov2", "dinov3")


def _train_worker(data_dir: str, second_dir: str | None, out: str, model_cfg, train_cfg) -> None:
    """One training process (also the body of every spawned DDP rank): data from the export's shards."""
    from every9d.model import distributed
    from every9d.model.data import ExportData
    from every9d.model.training import train

    distributed.init_from_env()
    _, world, _ = distributed.current()
    per_rank = max(1, train_cfg.batch_size // world)
    share = per_rank // 2 if second_dir else per_rank  # mixed batches: half from each dataset
    if share < 1:
        raise InputError(f"--batch-size {train_cfg.batch_size}: too small for {world} ranks with mixed batches")
    data = ExportData(data_dir, "train", share, train_cfg.crop_size, train_cfg.seed)
    second = (
        ExportData(second_dir, "train", per_rank - share, train_cfg.crop_size, train_cfg.seed) if second_dir else None
    )
    train(data, out, model_cfg, train_cfg, second_data=second)


def register(app: typer.Typer) -> None:
    @app.command("train")
    def train_command(
        data: Path = typer.Option(..., "--data", help="Export directory (with shards/ from `every9d export`)."),
        out: Path = typer.Option(
            ..., "--out", help="Run folder: config.json, checkpoint.pt, losses.jsonl/.png. An existing run is resumed."
        ),
        steps: int = typer.Option(1000, "--steps", help="Total optimiser steps (a resumed run continues to this)."),
        batch_size: int = typer.Option(
            32, "--batch-size", help="Global batch size (split over DDP ranks; the paper: 128)."
        ),
        device: str = typer.Option("auto", "--device", help="auto, cpu, cuda or cuda:N."),
        size: int = typer.Option(224, "--size", help="Side the crops are collated to."),
        second_data: Path | None = typer.Option(
            None,
            "--second-data",
            help="Mixed batches: half of every batch from this export, with the rotation "
            "loss only (the paper's ImageNet3D setting).",
        ),
        encoder: str = typer.Option("efficientnet-lite0", "--encoder", help=f"Image encoder: {', '.join(ENCODERS)}."),
        encoder_path: str | None = typer.Option(
            None,
            "--encoder-path",
            help="DINO weights folder (save_pretrained) or, for efficientnet-lite0, a "
            "checkpoint file; nothing is downloaded.",
        ),
        image_size: int = typer.Option(224, "--image-size", help="Side the encoder sees."),
        finetune_encoder: bool = typer.Option(
            False, "--finetune-encoder", help="Train the encoder too (default: frozen)."
        ),
        image_only: bool = typer.Option(False, "--image-only", help="No point backbone (the ablation)."),
        symmetric_loss: bool = typer.Option(
            True,
            "--symmetric-loss/--plain-loss",
            help="Rotation loss to the nearest symmetric equivalent, or the paper's plain loss.",
        ),
        tiny: bool = typer.Option(False, "--tiny", help="The small network of the tests and CPU benchmarks."),
        lr: float = typer.Option(1e-4, "--lr", help="AdamW learning rate (decayed by 0.98 every --decay-every steps)."),
        decay_every: int = typer.Option(1000, "--decay-every", help="Steps between learning-rate decays."),
        checkpoint_every: int = typer.Option(500, "--checkpoint-every", help="Steps between checkpoints."),
        seed: int = typer.Option(0, "--seed", help="Seed of initialisation, data order and point sampling."),
        ddp: bool = typer.Option(
            True,
            "--ddp/--no-ddp",
            help="With several visible GPUs, train on all of them "
            "(DDP); under torchrun the launcher's processes are used.",
        ),
        threads: int | None = typer.Option(None, "--threads", help="CPU threads of torch."),
        progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
    ) -> None:
        """Train the pose model (image + depth-point fusion) on an export's train split; resumable."""
        import os

        from every9d.errors import require
        from every9d.model.config import EncoderConfig, LossConfig, ModelConfig, TrainConfig, tiny_model_config

        torch = require("torch", "neural", "training the pose model")
        if encoder not in ENCODERS:
            raise InputError(f"--encoder {encoder!r}: expected one of {', '.join(ENCODERS)}")
        if threads:
            torch.set_num_threads(threads)
        enc = {"backend": encoder, "image_size": image_size, "freeze": not finetune_encoder}
        if encoder_path:
            enc["weights" if encoder == "efficientnet-lite0" else "path"] = encoder_path
        model_cfg = tiny_model_config(**enc) if tiny else ModelConfig(encoder=EncoderConfig(**enc))
        model_cfg.points.enabled = not image_only
        train_cfg = TrainConfig(
            steps=steps,
            batch_size=batch_size,
            lr=lr,
            decay_every=decay_every,
            checkpoint_every=checkpoint_every,
            seed=seed,
            device=device,
            crop_size=size,
            loss=LossConfig(symmetry_aware=symmetric_loss),
            progress=progress,
        )
        train_cfg.validate()
        model_cfg.validate()
        args = (str(data), str(second_data) if second_data else None, str(out), model_cfg, train_cfg)
        n_gpus = torch.cuda.device_count() if device in ("auto", "cuda") and torch.cuda.is_available() else 0
        if ddp and n_gpus > 1 and int(os.environ.get("WORLD_SIZE", "1")) <= 1:
            from every9d.model.distributed import launch

            print(f"training on {n_gpus} GPUs with DDP ({batch_size // n_gpus} samples per GPU)")
            launch(_train_worker, n_gpus, args)
        else:
            _train_worker(*args)
        print(f"run written to {out} (checkpoint.pt, losses.jsonl, losses.png)")

    @app.command("predict")
    def predict_command(
        model: Path = typer.Option(..., "--model", help="Run folder written by `every9d train`."),
        data: Path = typer.Option(..., "--data", help="Export directory (with shards/)."),
        split: str = typer.Option("test", "--split", help="Split of the export to predict."),
        out: Path = typer.Option(..., "--out", help="Predictions .jsonl (the format `every9d eval --pred` reads)."),
        batch_size: int = typer.Option(32, "--batch-size", help="Crops per forward pass."),
        size: int | None = typer.Option(None, "--size", help="Collate size (default: the run's)."),
        device: str = typer.Option("auto", "--device", help="auto, cpu, cuda or cuda:N."),
    ) -> None:
        """Predict R, t and extent for every crop of a split and write evaluator JSONL."""
        from every9d.model.data import export_batches
        from every9d.model.inference import predict, write_records
        from every9d.model.runs import load_model, read_config
        from every9d.model.training import resolve_device

        if batch_size < 1:
            raise InputError(f"--batch-size: expected a positive number, got {batch_size}")
        _, train_cfg, _ = read_config(model)
        dev = resolve_device(device)
        net = load_model(model, dev)
        batches = export_batches(data, split, batch_size, size or train_cfg.crop_size)
        records = write_records(predict(net, batches, dev, progress=True), out)
        n = sum(1 for line in records.read_text().splitlines() if line.strip())
        print(
            f"wrote {n} predictions to {out}; score them with "
            f"`every9d eval --gt {data / 'gt' / (split + '.jsonl')} --pred {out}`"
        )
