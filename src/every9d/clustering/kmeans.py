"""Spherical k-means of video embeddings (cosine distance) with faiss.

Embeddings are rows of X (N, D); they are L2-normalised here, so that the inner product is the
cosine similarity and faiss' spherical k-means (centroids renormalised after each update, points
assigned by largest inner product) minimises the mean cosine distance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from every9d.errors import InputError, require


@dataclass
class KMeansConfig:
    """faiss k-means settings.

    `init` "kmeans++" seeds the centroids by D^2 sampling (cosine distance) on a random subsample of
    at most `seed_points_per_centroid * k` points, which avoids the local minima of faiss' default
    "random" seeding (k distinct random points). `max_points_per_centroid` caps the training sample
    (faiss subsamples to k * that many points; 64 per centroid keeps 109K x 1000 clusters under a
    minute on 2 cores, and every point is still assigned to its nearest final centroid);
    `threads` None leaves faiss' OpenMP default.

    `n_init` restarts from independent k-means++ seedings and keeps the partition with the largest
    total cosine similarity to the centroids (the k-means objective). One seeding often lands in a
    local optimum that merges two categories and splits a third: on the demo world the true
    categories score higher than every single-seeding result (benchmarks/RESULTS.md, "Video
    embeddings"). None = "auto": 10 restarts while n * k <= 1e6 (all small and medium pools),
    fewer above, down to 1 at n * k >= 1e7 (109K videos x 1000 clusters takes ~40 s per run).
    """

    niter: int = 25
    nredo: int = 1
    n_init: int | None = None
    seed: int = 0
    init: str = "kmeans++"
    seed_points_per_centroid: int = 8
    max_points_per_centroid: int = 64
    threads: int | None = None


@dataclass
class KMeansResult:
    """labels (N,) in [0, k') with every cluster non-empty; centroids (k', D) unit rows;
    similarity (N,) cosine of each point to its centroid; k' <= the k asked for (empty clusters dropped)."""

    labels: np.ndarray
    centroids: np.ndarray
    similarity: np.ndarray

    @property
    def k(self) -> int:
        return len(self.centroids)


def normalize_rows(X: np.ndarray, what: str = "embeddings") -> np.ndarray:
    """(N, D) float32 unit rows; a zero or non-finite row is an error naming its index."""
    X = np.asarray(X, dtype=np.float32)
    if X.ndim != 2 or X.shape[0] == 0:
        raise InputError(f"{what}: expected a non-empty (N, D) array, got shape {X.shape}")
    bad = ~np.all(np.isfinite(X), axis=1)
    if bad.any():
        raise InputError(f"{what}: row {int(np.argmax(bad))} contains NaN or infinite values")
    n = np.linalg.norm(X, axis=1, keepdims=True)
    if np.any(n[:, 0] == 0):
        raise InputError(f"{what}: row {int(np.argmax(n[:, 0] == 0))} is all zeros (no direction)")
    return np.ascontiguousarray(X / n)


def k_for_budget(budget: int, n: int) -> int:
    """Clusters for an annotation budget: one reference per cluster, never more clusters than videos."""
    if budget < 1:
        raise InputError(f"--budget: expected a positive number of references, got {budget}")
    return min(int(budget), int(n))


def assign(X: np.ndarray, centroids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest centroid by inner product: labels (N,), similarity (N,). X, centroids unit rows."""
    faiss = require("faiss", "cluster", "clustering")
    index = faiss.IndexFlatIP(centroids.shape[1])
    index.add(np.ascontiguousarray(centroids, dtype=np.float32))
    sim, idx = index.search(np.ascontiguousarray(X, dtype=np.float32), 1)
    return idx[:, 0].astype(np.int64), sim[:, 0].astype(np.float64)


def kmeans_plus_plus(X: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """k seeds (k, D) from unit rows X (N, D) by D^2 sampling; |x - c|^2 = 2 (1 - cos) for unit vectors."""
    n = len(X)
    chosen = [int(rng.integers(n))]
    dist = np.maximum(1.0 - X @ X[chosen[0]], 0.0).astype(np.float64)
    for _ in range(1, k):
        total = dist.sum()
        i = int(rng.choice(n, p=dist / total)) if total > 0 else int(rng.integers(n))
        chosen.append(i)
        dist = np.minimum(dist, np.maximum(1.0 - X @ X[i], 0.0))
    return X[chosen].copy()


def restarts(n: int, k: int, config: KMeansConfig) -> int:
    """Number of k-means++ restarts for n points and k clusters (see `KMeansConfig.n_init`)."""
    if config.n_init is not None:
        if int(config.n_init) < 1:
            raise InputError(f"KMeansConfig.n_init: expected >= 1 or None, got {config.n_init}")
        return int(config.n_init)
    return int(np.clip(np.floor(1e7 / max(n * k, 1)), 1, 10))


def spherical_kmeans(X: np.ndarray, k: int, config: KMeansConfig | None = None) -> KMeansResult:
    """Cluster the rows of X (N, D) into at most k clusters by cosine distance."""
    config = config or KMeansConfig()
    X = normalize_rows(X)
    n, d = X.shape
    if not 1 <= k <= n:
        raise InputError(f"k-means: k must be in [1, {n}] for {n} videos, got {k}")
    faiss = require("faiss", "cluster", "clustering")
    if config.threads:
        faiss.omp_set_num_threads(int(config.threads))
    if k == n:  # every video its own cluster; faiss refuses k == n training sets
        centroids = X.copy()
    elif k == 1:
        c = X.sum(axis=0, dtype=np.float64)
        centroids = (c / max(np.linalg.norm(c), 1e-12)).astype(np.float32)[None]
    else:
        if config.init not in ("kmeans++", "random"):
            raise InputError(f"k-means init: expected 'kmeans++' or 'random', got {config.init!r}")
        best = None
        for r in range(restarts(n, k, config)):
            # restart 0 is the single-seeding result; each later one has its own seed sequence
            rng = np.random.default_rng(config.seed if r == 0 else [config.seed, r])
            init = None
            if config.init == "kmeans++":
                m = min(n, max(k, config.seed_points_per_centroid * k))
                sample = X if m == n else X[rng.choice(n, m, replace=False)]
                init = kmeans_plus_plus(sample, int(k), rng)
            km = faiss.Kmeans(
                d, int(k), niter=config.niter, nredo=config.nredo, spherical=True, seed=config.seed + r, verbose=False,
                min_points_per_centroid=1, max_points_per_centroid=config.max_points_per_centroid,
            )
            km.train(X, init_centroids=init)
            cand = np.asarray(km.centroids, dtype=np.float32)
            objective = float(np.sum(assign(X, cand)[1], dtype=np.float64))
            # a later restart must win clearly: float noise alone never switches the partition
            if best is None or objective > best[0] + 1e-6 * n:
                best = (objective, cand)
        centroids = best[1]
    labels, sim = assign(X, centroids)
    used = np.unique(labels)  # sorted; a centroid that won no point is dropped
    remap = np.full(len(centroids), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return KMeansResult(labels=remap[labels], centroids=centroids[used], similarity=sim)
