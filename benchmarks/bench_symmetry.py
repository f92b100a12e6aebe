"""Closed-form symmetric rotation error vs the sampled minimum (Objectron-style, 100 angles), and the
cost of the symmetric 3D IoU per group.

    .venv/bin/python benchmarks/bench_symmetry.py [--n 2000]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from every9d.geometry.rotations import geodesic_angle, random_rotations
from every9d.orientation.symmetry import SymmetryGroup


def sampled_error(g: SymmetryGroup, R_gt, R_pred, n: int) -> np.ndarray:
    E = g.elements(n)
    return geodesic_angle(R_gt[:, None] @ E[None], R_pred[:, None]).min(axis=1)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=2000, help="random (R_gt, R_pred) pairs")
    ap.add_argument("--n-iou", type=int, default=200, help="box pairs for the IoU timing")
    args = ap.parse_args()
    R_gt, R_pred = random_rotations(args.n, 0), random_rotations(args.n, 1)
    print(f"rotation error, {args.n} random pairs: closed form vs min over 100 sampled elements (baseline)")
    print(
        f"{'group':16s} {'closed ms':>9s} {'sampled ms':>10s} {'speed-up':>8s} {'mean gap deg':>12s} {'max gap deg':>11s}"
    )
    for g in (SymmetryGroup("Cinf", 2), SymmetryGroup("Cinf+flip", 2)):
        t0 = time.perf_counter()
        exact = g.error(R_gt, R_pred)
        t1 = time.perf_counter()
        sampled = sampled_error(g, R_gt, R_pred, 100)
        t2 = time.perf_counter()
        gap = np.degrees(sampled - exact)
        print(
            f"{g.name:16s} {1e3 * (t1 - t0):9.2f} {1e3 * (t2 - t1):10.1f} {(t2 - t1) / (t1 - t0):8.0f} "
            f"{gap.mean():12.4f} {gap.max():11.4f}"
        )
        assert gap.min() > -1e-9  # the closed form is never above a sampled minimum

    try:
        from every9d.geometry.iou import box_iou_pairs
    except ImportError:
        print("every9d.geometry.iou not available: IoU timing skipped")
        return
    rng = np.random.default_rng(2)
    n = args.n_iou
    R1, R2 = random_rotations(n, 3), random_rotations(n, 4)
    t1, t2 = rng.normal(scale=0.2, size=(n, 3)), rng.normal(scale=0.2, size=(n, 3))
    e1, e2 = rng.uniform(0.5, 2, (n, 3)), rng.uniform(0.5, 2, (n, 3))
    t0 = time.perf_counter()
    plain = box_iou_pairs(R1, t1, e1, R2, t2, e2)
    base = time.perf_counter() - t0
    print(f"\n3D IoU, {n} random box pairs; plain IoU (baseline): {1e3 * base:.1f} ms, mean {plain.mean():.3f}")
    print(f"{'group':16s} {'candidates':>10s} {'ms':>8s} {'x plain':>8s} {'mean sym IoU':>12s}")
    for g in (
        SymmetryGroup("C2", 2),
        SymmetryGroup("D2"),
        SymmetryGroup("Cinf", 2),
        SymmetryGroup("Cinf+flip", 2),
        SymmetryGroup("SO3"),
    ):
        k = g.iou_candidates(R1[:1], R2[:1]).shape[1]
        t0 = time.perf_counter()
        sym = g.iou(R1, t1, e1, R2, t2, e2)
        dt = time.perf_counter() - t0
        print(f"{g.name:16s} {k:10d} {1e3 * dt:8.1f} {dt / base:8.1f} {sym.mean():12.3f}")


if __name__ == "__main__":
    main()
