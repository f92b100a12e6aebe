"""Refit the alignment confidence (`alignment.confidence`) on pairs `bench_real_pairs.py --json` wrote, and
report its AUROC on pairs it was not fitted on, beside the shipped weights'.

Each JSON holds every pair's confidence features (CONFIDENCE_FEATURES), whether it was right (within 30
degrees, symmetry-aware) and its pose mix. The fit is `fit_logistic` on standardised features (ridge
`--l2`), mapped back to raw features, with every `--fit` set weighted to the same total (a set of 180
real-mesh pairs counts as much as one of 184 demo pairs, whatever their sizes). Reported:
- every `--test` set (never fitted): AUROC of the shipped weights and of the refit, per pose mix;
- every `--fit` set leave-one-category-out: its pairs of one category scored by a fit without them (and
  the other sets), pooled over categories, per pose mix;
- the refit weights, in the order of `DEFAULT_CONFIDENCE_WEIGHTS`.

    .venv/bin/python benchmarks/bench_confidence_fit.py --fit /tmp/e9d/pairs_demo0.json /tmp/e9d/rp.json \\
        --test /tmp/e9d/pairs_seed_1.json /tmp/e9d/pairs_seed_2.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_real_pairs import MIXES, auroc  # noqa: E402


def load(path: Path) -> dict:
    """The pairs of one JSON with features: X (N, F), y (N,), category, mix, shipped confidence."""
    from every9d.alignment.confidence import CONFIDENCE_FEATURES

    pairs = [p for p in json.loads(path.read_text())["pairs"] if p.get("features")]
    if not pairs:
        raise SystemExit(f"{path}: no pair with confidence features (rerun bench_real_pairs.py with this code)")
    return {
        "name": path.stem,
        "X": np.array([[p["features"][k] for k in CONFIDENCE_FEATURES] for p in pairs], float),
        "y": np.array([p["err"] <= 30 for p in pairs], bool),
        "category": np.array([p["category"] for p in pairs]),
        "mix": np.array([p["mix"] for p in pairs]),
        "shipped": np.array([p["confidence"] for p in pairs], float),
    }


def fit(sets: list[dict], masks: list[np.ndarray], l2: float) -> np.ndarray:
    """Raw-feature weights (bias first) of a logistic fit on the masked pairs of `sets`, each set's
    pairs repeated (cyclically) to the size of the largest, so every set weighs the same."""
    from every9d.alignment.confidence import fit_logistic

    X = np.concatenate([s["X"][m] for s, m in zip(sets, masks)])
    y = np.concatenate([s["y"][m] for s, m in zip(sets, masks)])
    n = [int(m.sum()) for m in masks]
    mu, sd = X.mean(0), X.std(0) + 1e-9
    Z = (X - mu) / sd
    # equal total weight per set: resample each set to the size of the largest (deterministic repeat)
    big = max(n)
    rows, start = [], 0
    for k in n:
        idx = np.arange(start, start + k)
        rows.append(np.resize(idx, big))
        start += k
    rows = np.concatenate(rows)
    w = fit_logistic(Z[rows], y[rows], l2=l2)
    raw = np.empty_like(w)
    raw[1:] = w[1:] / sd
    raw[0] = w[0] - float(np.sum(w[1:] * mu / sd))
    return raw


def by_mix(score: np.ndarray, s: dict) -> str:
    parts = [f"all {auroc(score, s['y']):.3f}"]
    for m in (*MIXES, "unknown"):
        sel = s["mix"] == m
        if sel.any() and m != "unknown":
            a = auroc(score[sel], s["y"][sel])
            parts.append(f"{m} {'-' if a is None else f'{a:.2f}'}")
    return ", ".join(parts)


def main() -> None:
    from every9d.alignment.confidence import confidence_from_features

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--fit", type=Path, nargs="+", required=True)
    ap.add_argument("--test", type=Path, nargs="*", default=[])
    ap.add_argument("--l2", type=float, default=1.0)
    args = ap.parse_args()
    fits = [load(p) for p in args.fit]
    tests = [load(p) for p in args.test]
    w = fit(fits, [np.ones(len(s["y"]), bool) for s in fits], args.l2)
    for s in fits:
        print(f"fit {s['name']}: {len(s['y'])} pairs, {int(s['y'].sum())} right")
    for s in tests:
        print(f"test {s['name']} ({len(s['y'])} pairs, {int(s['y'].sum())} right)")
        print(f"    shipped: {by_mix(s['shipped'], s)}")
        print(f"    refit:   {by_mix(confidence_from_features(s['X'], w), s)}")
    for i, s in enumerate(fits):
        loco = np.zeros(len(s["y"]))
        for c in sorted(set(s["category"])):
            out = s["category"] == c
            masks = [np.ones(len(t["y"]), bool) if j != i else ~out for j, t in enumerate(fits)]
            loco[out] = confidence_from_features(s["X"][out], fit(fits, masks, args.l2))
        print(f"leave-one-category-out {s['name']}:")
        print(f"    shipped: {by_mix(s['shipped'], s)}")
        print(f"    refit:   {by_mix(loco, s)}")
    print("refit weights = (" + ", ".join(f"{v:.3f}" for v in w) + ")")


if __name__ == "__main__":
    main()
