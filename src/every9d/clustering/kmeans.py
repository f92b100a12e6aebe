"""Spherical k-means of video embeddings (cosine distance) with faiss.

Embeddings are rows of X (N, D); they are L2-normalised here, so that the inner product is the
cosine similarity and faiss' spherical k-means (centroids renormalised after each update, points
assigned by largest inner product) minimises the mean cosine distance.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from every9d.choices import check_literals
from every9d.errors import BASE, InputError, require


@dataclass(frozen=True)
class KMeansConfig:
    """faiss k-means settings.

    `init` "kmeans++" seeds the centroids by greedy D^2 sampling (cosine distance) in `seed_rounds`
    batches (`batched_kmeans_plus_plus`: no step per centroid, so it stays cheap when k grows with the
    number of videos), on a random subsample of at most `seed_points_per_centroid * k` points, which
    avoids the local minima of faiss' default "random" seeding (k distinct random points);
    "sequential" is the classic one-centroid-per-step k-means++ (the reference: a Python step per
    centroid). `seed_trials` candidates compete for each seed (None: 2 + ln k, scikit-learn's greedy
    k-means++). `max_points_per_centroid` caps the training sample (faiss subsamples to k * that many
    points; every point is still assigned to its nearest final centroid); `threads` None leaves faiss'
    OpenMP default.

    `n_init` restarts from independent seedings and keeps the partition with the largest total cosine
    similarity to the centroids (the k-means objective). One seeding often lands in a local optimum that
    merges two categories and splits a third: on the demo world the true categories score higher than
    every single-seeding result (benchmarks/RESULTS.md, "Video embeddings"). None = "auto": 10 restarts
    while n * k <= 1e6 (all small and medium pools), fewer above, down to 1 at n * k >= 1e7 (109K videos
    x 1000 clusters keeps its single run).

    `center` subtracts the pool's mean unit embedding before clustering and before choosing the
    medoids (`center_embeddings`). Pooled network features of one collection share a large common
    direction (two demo videos of any categories: cosine 0.47 on average), which decides much of
    each cosine; centred, the directions that tell videos apart do (as retrieval centres or whitens
    descriptors). Measured on six demo worlds and the held-out one (benchmarks/RESULTS.md,
    "Centred embeddings and verified videos as references").

    `whiten` "first" / "all" then projects the centred embeddings of the first iteration's pool (or of
    every iteration's) on their ceil(whiten_dims * k) leading principal directions and whitens them
    with shrinkage `whiten_shrink` (`whiten_embeddings`), for the clusters and their medoids alike.
    Centred, a few categories whose videos vary a lot (laptops open at any angle) still hold most of
    the variance, so k-means splits them and merges two tight neighbours (knives and spatulas);
    equalising the leading directions, where the between-category structure of k clusters lies,
    weighs every category's direction alike. Measured over ten draws of the seeds on 14 demo worlds
    and 4 held-out ones (benchmarks/RESULTS.md, "Whitened embeddings for k-means" and "... over ten
    draws"): "first" gains 3.8 and 3.6 points in one iteration at k = the number of categories
    (better on every world, and steadier between draws), but two iterations at half the budget
    (fewer clusters than categories, then a small pool of skipped videos) lose 0.4 and 0.8, so "off"
    is the default by the rule written before the measurement; "first" suits a single iteration whose
    k is at least the number of categories expected. Memory: two float64 copies of the (N, D)
    embeddings (2 GB for 109K x 1280).
    """

    niter: int = 25
    nredo: int = 1
    n_init: int | None = None
    seed: int = 0
    init: Literal["kmeans++", "sequential", "random"] = "kmeans++"
    seed_points_per_centroid: int = 8
    seed_rounds: int = 16
    seed_trials: int | None = None
    max_points_per_centroid: int = 64
    threads: int | None = None
    center: bool = True
    whiten: Literal["off", "first", "all"] = "off"
    whiten_dims: float = 1.25
    whiten_shrink: float = 0.5

    def __post_init__(self):
        check_literals(self)
        if not (np.isfinite(self.whiten_dims) and self.whiten_dims > 0):
            raise InputError(f"KMeansConfig.whiten_dims: expected a number > 0, got {self.whiten_dims}")
        if not (np.isfinite(self.whiten_shrink) and self.whiten_shrink > 0):
            raise InputError(f"KMeansConfig.whiten_shrink: expected a number > 0, got {self.whiten_shrink}")
        if self.seed_rounds < 1 or (self.seed_trials is not None and self.seed_trials < 1):
            raise InputError(
                f"k-means: seed_rounds and seed_trials must be positive, got {self.seed_rounds}, {self.seed_trials}"
            )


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


def center_embeddings(X: np.ndarray) -> np.ndarray:
    """(N, D) float32: the unit rows of X minus their mean (the pool's common direction removed).

    Unchanged unit rows when that leaves a row without a direction (fewer than two videos, or
    identical embeddings): there is nothing to centre on then."""
    U = normalize_rows(X).astype(np.float64)
    C = U - U.mean(axis=0, keepdims=True)
    if len(U) < 2 or np.any(np.linalg.norm(C, axis=1) < 1e-6):
        return U.astype(np.float32)
    return np.ascontiguousarray(C, dtype=np.float32)


def whiten_embeddings(X: np.ndarray, dims: int, shrink: float = 0.5) -> np.ndarray:
    """(N, d) float32: the rows of X (N, D), minus their mean, on their d = min(dims, rank) leading
    principal directions, each scaled by 1 / sqrt(lambda_i + shrink * mean(lambda)) (lambda: the
    variances along the d directions). shrink -> infinity is the plain projection; shrink -> 0 full
    whitening, which amplifies the weakest kept directions most. Rows are not normalised here (the
    k-means and the medoids do that). Deterministic up to the signs of the directions, which change
    no inner product."""
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or len(X) == 0:
        raise InputError(f"whiten_embeddings: expected a non-empty (N, D) array, got shape {X.shape}")
    if int(dims) < 1 or not shrink > 0:
        raise InputError(f"whiten_embeddings: expected dims >= 1 and shrink > 0, got {dims}, {shrink}")
    C = X - X.mean(axis=0, keepdims=True)
    if len(C) <= C.shape[1]:  # few videos: the SVD of the rows is the cheaper route to the same directions
        _, s, Vt = np.linalg.svd(C, full_matrices=False)
        lam, V = s**2 / len(C), Vt.T
    else:  # many videos: the D x D covariance
        lam, V = np.linalg.eigh(C.T @ C / len(C))
        lam, V = lam[::-1], V[:, ::-1]
    keep = int(min(int(dims), np.sum(lam > 1e-12 * max(float(lam[0]), 1e-300))))
    if keep < 1:  # every row the same point: nothing to whiten
        return np.ascontiguousarray(X, dtype=np.float32)
    lam, V = lam[:keep], V[:, :keep]
    return np.ascontiguousarray((C @ V) / np.sqrt(lam + shrink * lam.mean()), dtype=np.float32)


def whitens(config: KMeansConfig, iteration: int) -> bool:
    """Whether iteration `iteration` (1 = the first) clusters whitened embeddings."""
    return config.whiten == "all" or (config.whiten == "first" and int(iteration) <= 1)


def clustering_space(X: np.ndarray, k: int, config: KMeansConfig, iteration: int = 1) -> np.ndarray:
    """The embeddings k-means and the medoids see for k clusters in iteration `iteration`: centred
    (`config.center`), then whitened on ceil(whiten_dims * k) directions when `whitens`."""
    E = center_embeddings(X) if config.center else np.asarray(X)
    if whitens(config, iteration) and len(E) > 1:
        E = whiten_embeddings(E, int(np.ceil(config.whiten_dims * int(k))), config.whiten_shrink)
    return E


def k_for_budget(budget: int, n: int) -> int:
    """Clusters for an annotation budget: one reference per cluster, never more clusters than videos."""
    if budget < 1:
        raise InputError(f"--budget: expected a positive number of references, got {budget}")
    return min(int(budget), int(n))


def assign(X: np.ndarray, centroids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest centroid by inner product: labels (N,), similarity (N,). X, centroids unit rows."""
    faiss = require("faiss", BASE, "clustering")
    index = faiss.IndexFlatIP(centroids.shape[1])
    index.add(np.ascontiguousarray(centroids, dtype=np.float32))
    sim, idx = index.search(np.ascontiguousarray(X, dtype=np.float32), 1)
    return idx[:, 0].astype(np.int64), sim[:, 0].astype(np.float64)


def kmeans_plus_plus(X: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """k seeds (k, D) from unit rows X (N, D) by D^2 sampling, one centroid per step (the classic
    k-means++; k Python steps of an (N, D) product); |x - c|^2 = 2 (1 - cos) for unit vectors."""
    n = len(X)
    chosen = [int(rng.integers(n))]
    dist = np.maximum(1.0 - X @ X[chosen[0]], 0.0).astype(np.float64)
    for _ in range(1, k):
        total = dist.sum()
        i = int(rng.choice(n, p=dist / total)) if total > 0 else int(rng.integers(n))
        chosen.append(i)
        dist = np.minimum(dist, np.maximum(1.0 - X @ X[i], 0.0))
    return X[chosen].copy()


_BLOCK = 1 << 22  # elements of one (points x candidates) distance block (32 MB in float64)


def _cosine_distance(X: np.ndarray, C: np.ndarray) -> np.ndarray:
    """(N, M) 1 - cos between unit rows of X (N, D) and C (M, D), clipped at 0."""
    return np.maximum(1.0 - X @ C.T, 0.0)


def batched_kmeans_plus_plus(
    X: np.ndarray, k: int, rng: np.random.Generator, rounds: int = 16, trials: int | None = None
) -> np.ndarray:
    """k seeds (k, D) from unit rows X (N, D) by greedy D^2 sampling in `rounds` batches.

    After a uniformly drawn first seed, each round adds b = (seeds left) / (rounds left) seeds at once:
    it draws b * L distinct candidates with probability proportional to D^2 (the cosine distance to the
    nearest seed; one vectorised weighted draw without replacement, Efraimidis-Spirakis), splits them into
    b groups of L and keeps from each group the candidate that would lower the potential sum(D^2) most
    (scikit-learn's greedy k-means++ rule, L = `trials`, default 2 + ln k). One (N, b * L) matrix product
    per round prices every candidate, so the cost is `rounds` BLAS calls instead of k Python steps.
    rounds = k - 1 and trials = 1 is plain k-means++. Deterministic for a given `rng` state.
    """
    n = len(X)
    k = int(k)
    if not 1 <= k <= n:
        raise InputError(f"k-means++: k must be in [1, {n}], got {k}")
    L = int(trials) if trials else 2 + int(np.log(k))
    chosen = np.empty(k, dtype=np.int64)
    chosen[0] = rng.integers(n)
    d2 = np.maximum(1.0 - X @ X[chosen[0]], 0.0).astype(np.float64)
    d2[chosen[0]] = 0.0
    have, rounds_left = 1, max(1, min(int(rounds), k - 1))
    while have < k:
        b = -(-(k - have) // rounds_left)
        rounds_left = max(1, rounds_left - 1)
        live = np.flatnonzero(d2 > 0)  # a point at distance 0 from a seed is a seed (or its duplicate)
        if len(live) < b:  # fewer distinct points left than seeds wanted: take them, then any others
            rest = np.setdiff1d(np.arange(n), np.concatenate([chosen[:have], live]))
            fill = np.concatenate([live, rng.permutation(rest)])[: k - have]
            chosen[have:] = fill
            break
        m = min(len(live), b * L)
        keys = rng.exponential(size=len(live)) / d2[live]  # the m smallest: a weighted draw without replacement
        cand = live[np.argpartition(keys, m - 1)[:m]] if m < len(live) else live
        cand = cand[rng.permutation(len(cand))]
        per = max(1, len(cand) // b)
        cand = cand[: b * per].reshape(b, per)
        flat = cand.ravel()
        potential = np.empty(len(flat))
        step = max(1, _BLOCK // n)  # candidates priced per product: bounded memory whatever k
        for j in range(0, len(flat), step):
            potential[j : j + step] = np.minimum(d2[:, None], _cosine_distance(X, X[flat[j : j + step]])).sum(axis=0)
        best = potential.reshape(b, per).argmin(axis=1)
        win = cand[np.arange(b), best]
        chosen[have : have + b] = win
        for j in range(0, b, step):
            d2 = np.minimum(d2, _cosine_distance(X, X[win[j : j + step]]).min(axis=1))
        d2[win] = 0.0
        have += b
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
    faiss = require("faiss", BASE, "clustering")
    if config.threads:
        faiss.omp_set_num_threads(int(config.threads))
    if k == n:  # every video its own cluster; faiss refuses k == n training sets
        centroids = X.copy()
    elif k == 1:
        c = X.sum(axis=0, dtype=np.float64)
        centroids = (c / max(np.linalg.norm(c), 1e-12)).astype(np.float32)[None]
    else:
        best = None
        for r in range(restarts(n, k, config)):
            # restart 0 is the single-seeding result; each later one has its own seed sequence
            rng = np.random.default_rng(config.seed if r == 0 else [config.seed, r])
            init = None
            if config.init in ("kmeans++", "sequential"):
                m = min(n, max(k, config.seed_points_per_centroid * k))
                sample = X if m == n else X[rng.choice(n, m, replace=False)]
                if config.init == "sequential":
                    init = kmeans_plus_plus(sample, int(k), rng)
                else:
                    init = batched_kmeans_plus_plus(sample, int(k), rng, config.seed_rounds, config.seed_trials)
            elif config.init != "random":
                raise InputError(f"k-means init: expected 'kmeans++', 'sequential' or 'random', got {config.init!r}")
            km = faiss.Kmeans(
                d,
                int(k),
                niter=config.niter,
                nredo=config.nredo,
                spherical=True,
                seed=config.seed + r,
                verbose=False,
                min_points_per_centroid=1,
                max_points_per_centroid=config.max_points_per_centroid,
            )
            km.train(X, init_centroids=init)
            cand = np.asarray(km.centroids, dtype=np.float32)
            if restarts(n, k, config) == 1:
                best = (0.0, cand)
                break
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
