"""The training loss log (`losses.jsonl`, one JSON object per step) and its plot (`losses.png`).

Line fields: step (1-based), epoch, loss (weighted total), rotation (radians), translation and size
(normalised-frame L1), rotation_deg (mean angle of the batch), lr, seconds (wall time of the step).
On resume the lines after the checkpoint's step are dropped, so the log matches the weights.
"""

from __future__ import annotations

import json
from pathlib import Path

TERMS = ("loss", "rotation", "translation", "size")


class LossLog:
    def __init__(self, path: Path, resume_step: int = 0):
        self.path = Path(path)
        kept = []
        if resume_step > 0 and self.path.exists():
            for line in self.path.read_text().splitlines():
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError:
                    continue  # a line cut by an interruption
                if isinstance(rec, dict) and int(rec.get("step", 0)) <= resume_step:
                    kept.append(line)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.path.write_text("".join(k + "\n" for k in kept))
        self._fh = self.path.open("a")

    def write(self, record: dict) -> None:
        self._fh.write(json.dumps(record) + "\n")
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()


def read_log(path: Path) -> list[dict]:
    out = []
    for line in Path(path).read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def _smooth(values, window: int):
    import numpy as np

    v = np.asarray(values, dtype=float)
    if len(v) < 3 or window <= 1:
        return v
    window = min(window, len(v))
    kernel = np.ones(window) / window
    pad = np.concatenate([np.full(window - 1, v[0]), v])
    return np.convolve(pad, kernel, mode="valid")


def plot_log(log_path: Path, png_path: Path) -> Path:
    """Two panels: the loss terms (log scale, raw and a moving average) and the mean rotation error."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    recs = read_log(log_path)
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    if recs:
        steps = [r["step"] for r in recs]
        window = max(1, len(recs) // 50)
        for key, color in zip(TERMS, ("k", "tab:red", "tab:blue", "tab:green")):
            vals = [max(float(r[key]), 1e-8) for r in recs]
            a.plot(steps, vals, color=color, alpha=0.25, lw=0.8)
            a.plot(steps, _smooth(vals, window), color=color, lw=1.6, label=key)
        a.set_yscale("log")
        deg = [float(r["rotation_deg"]) for r in recs]
        b.plot(steps, deg, color="tab:red", alpha=0.25, lw=0.8)
        b.plot(steps, _smooth(deg, window), color="tab:red", lw=1.6)
    a.set_xlabel("step")
    a.set_title("loss terms (total weighted; rotation in rad, L1 in normalised units)")
    a.legend(loc="upper right", fontsize=8)
    b.set_xlabel("step")
    b.set_ylabel("degrees")
    b.set_title("mean rotation error of the training batch (the loss's)")
    fig.tight_layout()
    png_path = Path(png_path)
    fig.savefig(png_path, dpi=100)
    plt.close(fig)
    return png_path
