"""Choosing each cluster's reference video: the medoid (the paper's choice) or a random member.

The medoid of a cluster is the member with the smallest mean cosine distance to the cluster's
members. For unit vectors the mean cosine distance of x_i to members {x_j} is 1 - x_i . mean_j x_j,
so the medoid is the member with the largest inner product with the members' sum: O(n D) per
cluster instead of the O(n^2 D) pairwise matrix, and exactly the same argmin.

`ReferenceConfig` refines the medoid by alignment: of the `candidates` members most central by
embedding (`ranked_members`, the medoid first), the one the `sample` most central other members
align to most confidently becomes the reference (`reference_plan` lists those alignments; the
pipeline's cluster stage runs them). What makes a good reference is that the others align to it,
which the alignment measures directly and the embedding only suggests: within the categories of
nine demo worlds the medoid is a reference for 91.8% of the others, a random member for 90.9%, the
member chosen by alignment for 92.5%; on the held-out world with perturbed captures (mask errors
make some reconstructions poor) 84.5%, 82.3% and 91.7% (benchmarks/RESULTS.md, "References chosen
by alignment").
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from every9d.clustering.kmeans import normalize_rows
from every9d.errors import InputError

ReferenceMethod = Literal["medoid", "random"]
REFERENCE_METHODS: tuple[ReferenceMethod, ...] = ("medoid", "random")


def _members(labels: np.ndarray) -> dict[int, np.ndarray]:
    labels = np.asarray(labels, dtype=np.int64)
    order = np.argsort(labels, kind="stable")
    uniq, starts = np.unique(labels[order], return_index=True)
    return {int(c): order[s:e] for c, s, e in zip(uniq, starts, list(starts[1:]) + [len(order)])}


def ranked_members(X: np.ndarray, labels: np.ndarray) -> dict[int, np.ndarray]:
    """cluster -> its members' row indices, most central first (largest mean cosine similarity to
    the cluster's members; ties to the lower row index). X (N, D) embeddings (normalised here)."""
    X = normalize_rows(X).astype(np.float64)
    labels = np.asarray(labels)
    if labels.shape != (len(X),):
        raise InputError(f"medoids: expected {len(X)} labels, got shape {labels.shape}")
    out = {}
    for c, idx in _members(labels).items():
        score = X[idx] @ X[idx].sum(axis=0)  # n * mean cosine similarity
        out[c] = idx[np.lexsort((idx, -score))]
    return out


def medoids(X: np.ndarray, labels: np.ndarray) -> dict[int, int]:
    """cluster -> row index of its medoid. X (N, D) embeddings (normalised here), labels (N,).
    Ties go to the lowest row index."""
    return {c: int(r[0]) for c, r in ranked_members(X, labels).items()}


@dataclass(frozen=True)
class ReferenceConfig:
    """How the cluster stage refines a cluster's medoid into its reference (method "medoid" only).

    candidates: members tried as the reference, the most central by embedding first (1 = the plain
    medoid, no alignment). sample: the most central other members aligned to each candidate; the
    candidate with the highest mean alignment confidence wins (a failed alignment counts 0, ties
    keep the more central). Cost: up to candidates x sample alignments per cluster, once per
    iteration (64 by default: for 109K videos in 1000 clusters, 64K alignments, ~60% of one
    iteration's own alignments); no person's time.
    """

    candidates: int = 8
    sample: int = 8

    def __post_init__(self):
        if int(self.candidates) < 1:
            raise InputError(f"ReferenceConfig.candidates: expected >= 1, got {self.candidates}")
        if int(self.sample) < 1:
            raise InputError(f"ReferenceConfig.sample: expected >= 1, got {self.sample}")


def reference_plan(ranked: np.ndarray, config: ReferenceConfig) -> list[tuple[int, list[int]]]:
    """[(candidate, the members aligned to it)] for one cluster's `ranked_members` row indices: the
    `candidates` most central members, each with the `sample` most central others. Empty when there
    is nothing to choose (one candidate, or a cluster of one)."""
    ranked = [int(i) for i in ranked]
    cands = ranked[: int(config.candidates)]
    if len(cands) < 2:
        return []
    return [(c, [m for m in ranked if m != c][: int(config.sample)]) for c in cands]


def pick_reference(candidates: list, scores: list[float]) -> object:
    """The candidate with the highest score; ties (and non-finite scores, as -inf) keep the earlier,
    more central one."""
    if not candidates or len(candidates) != len(scores):
        raise InputError(f"pick_reference: expected one score per candidate, got {len(scores)} for {len(candidates)}")
    s = [float(x) if np.isfinite(x) else -np.inf for x in scores]
    return candidates[int(np.argmax(s))]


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
    raise InputError(f"reference method: expected one of {', '.join(REFERENCE_METHODS)}, got {method!r}")


def group_labels(keys: list[str]) -> np.ndarray:
    """Labels (N,) grouping equal keys (e.g. ground-truth categories), numbered in sorted key order."""
    uniq = sorted(set(keys))
    lookup = {k: i for i, k in enumerate(uniq)}
    return np.array([lookup[k] for k in keys], dtype=np.int64)
