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

A set may be restricted to categories (`PATH:bottle,can`) or exclude them (`PATH:-mug,drill`), so one
real-mesh set gives a fit part and a kept-out part. `--extra a,b` adds a candidate with those pair
fields beside the shipped features; `--choose` picks the candidate by the fit sets' pooled
leave-one-category-out AUROC before any test set is scored, as a rule written first requires.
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

EXTRAS = ("second_opinion_gap", "up_angle")


def load(spec: str, extras: tuple[str, ...] = ()) -> dict:
    """The pairs of one JSON with features: X (N, F), y (N,), category, mix, shipped confidence.

    `spec` is PATH, PATH:CAT,CAT (those categories only) or PATH:-CAT,CAT (all but those). `extras`: pair
    fields appended to the shipped features (EXTRAS; a pair without one, such as a failed second opinion,
    gets the set's median)."""
    from every9d.alignment.confidence import CONFIDENCE_FEATURES

    path, _, cats = spec.partition(":")
    pairs = [p for p in json.loads(Path(path).read_text())["pairs"] if p.get("features")]
    if cats:
        drop = cats.startswith("-")
        names = set(cats.lstrip("-").split(","))
        pairs = [p for p in pairs if (p["category"] in names) != drop]
    if not pairs:
        raise SystemExit(f"{spec}: no pair with confidence features (rerun bench_real_pairs.py with this code)")
    X = np.array([[p["features"][k] for k in CONFIDENCE_FEATURES] for p in pairs], float)
    for name in extras:
        col = np.array([np.nan if p.get(name) is None else float(p[name]) for p in pairs])
        if np.isnan(col).all():
            raise SystemExit(f"{spec}: no pair has {name!r} (rerun bench_real_pairs.py with --second-opinion)")
        col[np.isnan(col)] = np.nanmedian(col)
        X = np.concatenate([X, col[:, None]], axis=1)
    return {
        "name": Path(path).stem + (f":{cats}" if cats else ""),
        "X": X,
        "y": np.array([p["err"] <= 30 for p in pairs], bool),
        "category": np.array([p["category"] for p in pairs]),
        "mix": np.array([p["mix"] for p in pairs]),
        "shipped": np.array([p["confidence"] for p in pairs], float),
    }


def score(X: np.ndarray, w: np.ndarray) -> np.ndarray:
    from every9d.alignment.confidence import confidence_from_features

    return confidence_from_features(X, w)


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


def loco(fits: list[dict], i: int, l2: float) -> np.ndarray:
    """Set i's pairs, each category scored by a fit without that category's pairs (other sets whole)."""
    s = fits[i]
    out_score = np.zeros(len(s["y"]))
    for c in sorted(set(s["category"])):
        out = s["category"] == c
        masks = [np.ones(len(t["y"]), bool) if j != i else ~out for j, t in enumerate(fits)]
        out_score[out] = score(s["X"][out], fit(fits, masks, l2))
    return out_score


def candidate_report(specs_fit, specs_test, extras: tuple[str, ...], l2: float, show_tests: bool) -> float:
    fits = [load(p, extras) for p in specs_fit]
    w = fit(fits, [np.ones(len(s["y"]), bool) for s in fits], l2)
    label = "shipped 7" + "".join(f" + {e}" for e in extras)
    print(f"== candidate: {label}")
    pooled_y, pooled_s = [], []
    for i, s in enumerate(fits):
        lo = loco(fits, i, l2)
        pooled_y.append(s["y"])
        pooled_s.append(lo)
        print(f"  leave-one-category-out {s['name']} ({len(s['y'])} pairs, {int(s['y'].sum())} right):")
        print(f"      shipped: {by_mix(s['shipped'], s)}")
        print(f"      refit:   {by_mix(lo, s)}")
    pooled = auroc(np.concatenate(pooled_s), np.concatenate(pooled_y))
    print(f"  pooled leave-one-category-out AUROC of the fit sets: {pooled:.3f}")
    if show_tests:
        for spec in specs_test:
            t = load(spec, extras)
            print(f"  test {t['name']} ({len(t['y'])} pairs, {int(t['y'].sum())} right)")
            print(f"      shipped: {by_mix(t['shipped'], t)}")
            print(f"      refit:   {by_mix(score(t['X'], w), t)}")
    print("  refit weights = (" + ", ".join(f"{v:.4g}" for v in w) + ")")
    return pooled


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--fit", nargs="+", required=True, help="PATH[:CATS | :-CATS] of bench_real_pairs.py --json")
    ap.add_argument("--test", nargs="*", default=[], help="the same, never fitted")
    ap.add_argument("--l2", type=float, default=1.0)
    ap.add_argument(
        "--extra",
        action="append",
        default=[],
        help=f"a candidate: comma-separated pair fields added to the shipped features ({', '.join(EXTRAS)}); "
        "repeat for several candidates (the shipped 7 alone is always one)",
    )
    ap.add_argument(
        "--choose",
        action="store_true",
        help="score the test sets only for the candidate with the best pooled leave-one-category-out AUROC "
        "(a tie within 0.005 goes to the fewer features)",
    )
    args = ap.parse_args()
    candidates = [()] + [tuple(e for e in x.split(",") if e) for x in args.extra]
    for c in candidates:
        bad = [e for e in c if e not in EXTRAS]
        if bad:
            raise SystemExit(f"--extra: unknown {bad}; expected names from {EXTRAS}")
    loco_of = {c: candidate_report(args.fit, args.test, c, args.l2, show_tests=not args.choose) for c in candidates}
    if args.choose:
        best = max(loco_of.values())
        chosen = min((c for c in candidates if loco_of[c] >= best - 0.005), key=len)
        print(f"chosen by the fit sets alone: shipped 7 + {list(chosen)} (pooled LOCO {loco_of[chosen]:.3f})")
        candidate_report(args.fit, args.test, chosen, args.l2, show_tests=True)


if __name__ == "__main__":
    main()
