"""Clustering throughput: spherical k-means of N x D video embeddings into k clusters (+ medoids).

The paper's scale is 109K videos; the embeddings here are synthetic (k random directions plus
noise, so that the partition's agreement with the truth can be reported too). Baselines, measured
in the same run: the sequential k-means++ seeding (one centroid per step, `init="sequential"`)
against the batched greedy seeding (`init="kmeans++"`, the default), each with its seeding time, its
seeds' potential and the final inertia (mean cosine distance to the assigned centroid); and a plain
numpy Lloyd iteration (assignment by matrix product + mean update), timed for `--baseline-iters`
iterations and extrapolated to the same number of iterations.

    .venv/bin/python benchmarks/bench_clustering.py                 # 109K x 1024 -> 1000, 2 threads
    .venv/bin/python benchmarks/bench_clustering.py --n 20000 --k 200
    .venv/bin/python benchmarks/bench_clustering.py --inits kmeans++ --baseline-iters 1
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np


def synthetic_embeddings(n: int, d: int, k: int, noise: float, seed: int = 0):
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(k, d)).astype(np.float32)
    centres /= np.linalg.norm(centres, axis=1, keepdims=True)
    truth = rng.integers(0, k, size=n)
    X = centres[truth] + (noise / np.sqrt(d)) * rng.normal(size=(n, d)).astype(np.float32)
    return X / np.linalg.norm(X, axis=1, keepdims=True), truth


def numpy_lloyd_iteration(X: np.ndarray, C: np.ndarray, block: int = 8192) -> np.ndarray:
    """One spherical Lloyd iteration in numpy: blocked argmax assignment, renormalised sums."""
    labels = np.empty(len(X), dtype=np.int64)
    for s in range(0, len(X), block):
        labels[s : s + block] = np.argmax(X[s : s + block] @ C.T, axis=1)
    S = np.zeros_like(C)
    np.add.at(S, labels, X)
    n = np.linalg.norm(S, axis=1, keepdims=True)
    return np.where(n > 0, S / np.maximum(n, 1e-12), C)


def agreement(labels: np.ndarray, truth: np.ndarray) -> float:
    """Purity: share of points whose cluster's majority true label is their own."""
    pairs = labels.astype(np.int64) * (truth.max() + 1) + truth
    counts = np.bincount(pairs)
    best = np.zeros(labels.max() + 1, dtype=np.int64)
    nz = np.flatnonzero(counts)
    np.maximum.at(best, nz // (truth.max() + 1), counts[nz])
    return float(best.sum() / len(labels))


def seeding_only(X: np.ndarray, k: int, config) -> tuple[float, float]:
    """(seconds, potential = mean cosine distance of every point to its nearest seed) of the seeding
    `spherical_kmeans` does with `config` (same subsample, same generator)."""
    from every9d.clustering.kmeans import assign, batched_kmeans_plus_plus, kmeans_plus_plus

    rng = np.random.default_rng(config.seed)
    n = len(X)
    m = min(n, max(k, config.seed_points_per_centroid * k))
    t0 = time.perf_counter()
    sample = X if m == n else X[rng.choice(n, m, replace=False)]
    if config.init == "sequential":
        seeds = kmeans_plus_plus(sample, k, rng)
    else:
        seeds = batched_kmeans_plus_plus(sample, k, rng, config.seed_rounds, config.seed_trials)
    seconds = time.perf_counter() - t0
    _, sim = assign(X, seeds)
    return seconds, float(np.mean(1.0 - sim))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=109_000)
    ap.add_argument("--dim", type=int, default=1024)
    ap.add_argument("--k", type=int, default=1000)
    ap.add_argument("--niter", type=int, default=25)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--noise", type=float, default=1.0)
    ap.add_argument("--baseline-iters", type=int, default=2)
    ap.add_argument("--max-points-per-centroid", type=int, default=64)
    ap.add_argument(
        "--inits",
        nargs="+",
        default=["sequential", "kmeans++"],
        help="seedings to compare (the last one is timed against the numpy baseline)",
    )
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))

    import faiss

    from every9d.clustering import KMeansConfig, medoids, spherical_kmeans

    faiss.omp_set_num_threads(args.threads)
    X, truth = synthetic_embeddings(args.n, args.dim, args.k, args.noise)
    print(f"{args.n} x {args.dim} embeddings -> {args.k} clusters, {args.niter} iterations, {args.threads} threads")

    inits = {"sequential": "sequential k-means++ (one centroid per step)", "kmeans++": "batched greedy k-means++"}
    results = {}
    for init in args.inits:
        config = KMeansConfig(
            niter=args.niter, threads=args.threads, init=init, max_points_per_centroid=args.max_points_per_centroid
        )
        t_seed, potential = seeding_only(X, args.k, config)
        t0 = time.perf_counter()
        res = spherical_kmeans(X, args.k, config)
        t_km = time.perf_counter() - t0
        inertia = float(np.mean(1.0 - res.similarity))
        results[init] = (t_km, inertia)
        print(
            f"{inits.get(init, init):45s} seeding {t_seed:6.2f} s (potential {potential:.4f})  "
            f"k-means total {t_km:6.1f} s  inertia {inertia:.4f}  {res.k} clusters  "
            f"purity {agreement(res.labels, truth):.3f}"
        )
    t0 = time.perf_counter()
    refs = medoids(X, res.labels)
    t_med = time.perf_counter() - t0
    print(f"medoids of all {len(refs)} clusters: {t_med:.2f} s")
    if {"sequential", "kmeans++"} <= set(results):
        (ts, is_), (tb, ib) = results["sequential"], results["kmeans++"]
        print(f"batched vs sequential seeding: k-means {ts / tb:.2f}x faster, inertia {100 * (ib / is_ - 1):+.2f} %")
    t_km = results[args.inits[-1]][0]

    rng = np.random.default_rng(1)
    C = X[rng.choice(len(X), args.k, replace=False)].copy()
    t0 = time.perf_counter()
    for _ in range(args.baseline_iters):
        C = numpy_lloyd_iteration(X, C)
    per_iter = (time.perf_counter() - t0) / args.baseline_iters
    base = per_iter * (args.niter + 1)  # + the final assignment
    print(
        f"baseline numpy Lloyd: {per_iter:.2f} s / iteration -> {base:.1f} s for {args.niter} iterations "
        f"(extrapolated from {args.baseline_iters})"
    )
    print(f"speed-up {base / (t_km + t_med):.2f}x; total every9d {t_km + t_med:.1f} s (target < 30 s)")


if __name__ == "__main__":
    main()
