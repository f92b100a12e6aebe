"""Pairs per second: vectorised exact box IoU (geometry/iou.py) vs the scipy Qhull reference.

Both run in the same process on the same random pairs (the reference on the first --ref pairs);
the script also reports the largest IoU difference on those pairs.

    .venv/bin/python benchmarks/bench_iou.py --pairs 20000 --ref 500
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from every9d.geometry.iou import box_iou_pairs, intersection_volume_qhull
from every9d.geometry.rotations import random_rotations


def random_pairs(n: int, seed: int = 0):
    """Random overlapping-ish pairs: extents 0.3..2, centre offsets ~N(0, 0.5) per axis."""
    rng = np.random.default_rng(seed)
    R1, R2 = random_rotations(n, rng), random_rotations(n, rng)
    c1 = rng.normal(size=(n, 3)) * 100
    c2 = c1 + rng.normal(size=(n, 3)) * 0.5
    e1, e2 = rng.uniform(0.3, 2, (n, 3)), rng.uniform(0.3, 2, (n, 3))
    return R1, c1, e1, R2, c2, e2


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=20000, help="pairs for the vectorised kernel")
    ap.add_argument("--ref", type=int, default=500, help="pairs for the scipy reference")
    ap.add_argument("--repeats", type=int, default=3, help="best of this many vectorised runs")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    pairs = random_pairs(args.pairs, args.seed)
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        got = box_iou_pairs(*pairs)
        times.append(time.perf_counter() - t0)
    vec_rate = args.pairs / min(times)

    m = min(args.ref, args.pairs)
    t0 = time.perf_counter()
    ref_v = np.array([intersection_volume_qhull(*(x[i] for x in pairs)) for i in range(m)])
    ref_rate = m / (time.perf_counter() - t0)
    ref = ref_v / (np.prod(pairs[2][:m], 1) + np.prod(pairs[5][:m], 1) - ref_v)

    print(f"pairs: {args.pairs} vectorised, {m} reference; overlapping: {(got > 0).mean():.1%}")
    print(f"vectorised box_iou_pairs : {vec_rate:12,.0f} pairs/s (best of {args.repeats})")
    print(f"scipy Qhull reference    : {ref_rate:12,.0f} pairs/s")
    print(f"speed-up                 : {vec_rate / ref_rate:12,.0f} x")
    print(f"max |IoU - reference|    : {np.abs(got[:m] - ref).max():.2e}")


if __name__ == "__main__":
    main()
