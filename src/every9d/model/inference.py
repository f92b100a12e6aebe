"""Predictions of a trained pose model as evaluator JSONL (`every9d eval --pred` reads it directly).

One record per sample (format in `every9d.evaluation.evaluator`): {"image_id", "category", "R"
(cam_from_obj), "t", "extent"}. `image_id` is the batch's "image_id" entry when present (the
`every9d.model.data` batches carry `<video_id>/<frame>`, the ground truth's ids), else its "key".
A crop without usable depth gets a rotation-only record (no t/extent): the evaluator then reports its
IoU as missing instead of scoring a box at an arbitrary scale.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from every9d.errors import InputError, require
from every9d.model.training import resolve_device, to_device

torch = require("torch", "neural", "pose prediction")


def predict(model, batches: Iterable[dict], device: str = "cpu", progress: bool = False) -> list[dict]:
    """Evaluator records for every sample of `batches` (the model is put in eval mode on `device`)."""
    from tqdm import tqdm

    device = resolve_device(device)
    model = model.to(device).eval()
    records: list[dict] = []
    with torch.no_grad():
        for batch in tqdm(batches, desc="predict", unit="batch", disable=not progress):
            pred = model(to_device(batch, device), step=-1)
            ids = batch.get("image_id", batch["key"])
            R = pred["R"].double().cpu().numpy()
            t, e = pred["t"].double().cpu().numpy(), pred["extent"].double().cpu().numpy()
            geometry = pred["geometry"].cpu().numpy()
            for i in range(len(ids)):
                rec = {"image_id": str(ids[i]), "category": str(batch["category"][i]), "R": R[i].tolist()}
                if geometry[i] and np.all(np.isfinite(t[i])) and np.all(e[i] > 0):
                    rec["t"], rec["extent"] = t[i].tolist(), e[i].tolist()
                records.append(rec)
    return records


def write_records(records: list[dict], path: str | Path) -> Path:
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text("".join(json.dumps(r) + "\n" for r in records))
        tmp.replace(path)
    except OSError as exc:
        raise InputError(f"{path}: cannot write predictions ({exc.strerror or exc})") from None
    return path
