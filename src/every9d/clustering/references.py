"""Choosing each cluster's reference video: the medoid (the paper's choice) or a random member.

The medoid of a cluster is the member with the smallest mean cosine distance to the cluster's
members. For unit vectors the mean cosine distance of x_i to members {x_j} is 1 - x_i . mean_j x_j,
so the medoid is the member with the largest inner product with the members' sum: O(n D) per
cluster instead of the O(n^2 D) pairwise matrix, and exactly the same argmin.
"""

from __future__ import annotations

import numpy as np

from every9d.clustering.kmeans import normalize_rows
from every9d.errors import InputError

REFERENCE_METHODS = ("medoid", "random")


def _members(labels: np.ndarray) -> dict[int, np.ndarray]:
    labels = np.asarray(labels, dtype=np.int64)
    order = np.argsort(labels, kind="stable")
    uniq, starts = np.unique(labels[order], return_index=True)
    return {int(c): order[s:e] for c, s, e in zip(uniq, starts, list(starts[1:]) + [len(order)])}


def medoids(X: np.ndarray, labels: np.ndarray) -> dict[int, int]:
    """cluster -> row index of its medoid. X (N, D) embeddings (normalised here), labels (N,).
    Ties go to the lowest row index."""
    X = normalize_rows(X).astype(np.float64)
    labels = np.asarray(labels)
    if labels.shape != (len(X),):
        raise InputError(f"medoids: expected {len(X)} labels, got shape {labels.shape}")
    out = {}
    for c, idx in _members(labels).items():
        score = X[idx] @ X[idx].sum(axis=0)  # n * mean cosine similarity
        out[c] = int(idx[int(np.argmax(score))])
    return out


def mean_cosine_distance(X: np.ndarray, i: int, members: np.ndarray) -> float:
    """Mean of 1 - cos(x_i, x_j) over j in members (X normalised here)."""
    Xn = normalize_rows(X).astype(np.float64)
    return float(np.mean(1.0 - Xn[members] @ Xn[i]))


def random_references(labels: np.ndarray, seed: int = 0) -> dict[int, int]:
    """cluster -> a uniformly drawn member (the UOP3D-style baseline)."""
    rng = np.random.default_rng(seed)
    return {c: int(rng.choice(idx)) for c, idx in sorted(_members(labels).items())}


def select_references(X: np.ndarray, labels: np.ndarray, method: str = "medoid", seed: int = 0) -> dict[int, int]:
    if method == "medoid":
        return medoids(X, labels)
    if method == "random":
        return random_references(labels, seed)
    raise InputError(f"--reference: expected one of {', '.join(REFERENCE_METHODS)}, got {method!r}")


def group_labels(keys: list[str]) -> np.ndarray:
    """Labels (N,) grouping equal keys (e.g. ground-truth categories), numbered in sorted key order."""
    uniq = sorted(set(keys))
    lookup = {k: i for i, k in enumerate(uniq)}
    return np.array([lookup[k] for k in keys], dtype=np.int64)
