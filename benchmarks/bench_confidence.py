"""How well the alignment confidence orders the verification queue, on a finished workspace.

Reads every verified alignment (references excluded) of a workspace whose decisions are known to be
right or wrong (e.g. the demo's, decided by the simulated verifier: accept = within 30 deg
symmetry-aware of ground truth, skip = farther) and reports the AUROC of the confidence, the share
of right alignments in each half of the queue (the baseline: the overall share, which a queue in
random order gives in both halves), and accuracy above confidence thresholds.

    .venv/bin/every9d demo --out /tmp/demo3
    .venv/bin/python benchmarks/bench_confidence.py /tmp/demo3/ws
"""

from __future__ import annotations

import argparse

import numpy as np


def auroc(pos: np.ndarray, neg: np.ndarray) -> float:
    """P(confidence of a right alignment > that of a wrong one), ties counting half."""
    diff = pos[:, None] - neg[None, :]
    return float(((diff > 0) + 0.5 * (diff == 0)).mean())


def main() -> None:
    from every9d.pipeline.workspace import Workspace

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("workspace")
    args = ap.parse_args()
    ws = Workspace.open(args.workspace)
    conf, right = [], []
    for it in ws.iterations():
        alignments = ws.alignments(it)  # references have none
        for vid, d in ws.decisions(it).items():
            a = alignments.get(vid)
            if d.decision == "filter" or a is None or a.confidence is None:
                continue
            conf.append(a.confidence)
            right.append(d.decision == "accept")
    c, y = np.array(conf, float), np.array(right, bool)
    if not y.any() or y.all():
        raise SystemExit("need both accepted and skipped alignments")
    order = np.argsort(-c, kind="stable")
    half = len(y) // 2
    print(f"{len(y)} verified alignments: {y.sum()} right, {(~y).sum()} wrong (share right {y.mean():.2f})")
    print(
        f"confidence: mean {c[y].mean():.2f} when right, {c[~y].mean():.2f} when wrong; AUROC {auroc(c[y], c[~y]):.3f}"
    )
    print(
        f"queue by confidence: share right {y[order[:half]].mean():.2f} in the first half, {y[order[half:]].mean():.2f} "
        f"in the second (random order: {y.mean():.2f} in both)"
    )
    for t in (0.5, 0.7, 0.9):
        sel = c >= t
        print(
            f"confidence >= {t}: {sel.sum():3d} videos, {y[sel].mean():.2f} right; below: {(~sel).sum():3d} videos, "
            f"{y[~sel].mean() if (~sel).any() else float('nan'):.2f} right"
        )


if __name__ == "__main__":
    main()
