"""How well a clustering of videos separates their true categories (for benchmarks and the demo).

All three measures compare predicted cluster labels with ground-truth category labels:

- `nmi`: normalised mutual information, I(U; V) / mean(H(U), H(V)) (the arithmetic mean, as
  scikit-learn's default), 1 for identical partitions up to renaming, ~0 for independent ones;
- `ari`: the adjusted Rand index (Hubert and Arabie 1985): the Rand index of pair agreements
  corrected for chance, 1 for identical partitions, ~0 in expectation for random ones (it can be
  negative);
- `categories_without_reference`: the true categories none of whose videos is a cluster's
  reference. Every video of such a category is aligned to a reference of another category, which
  rarely works (the reason clustering lost to grouping by category in the demo).

Pure functions of label arrays; no dependency beyond numpy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from every9d.errors import InputError


def contingency(labels_true, labels_pred) -> np.ndarray:
    """(n_true_classes, n_pred_clusters) counts; labels of any hashable kind, numbered by sorted value."""
    t = np.asarray(labels_true)
    p = np.asarray(labels_pred)
    if t.shape != p.shape or t.ndim != 1:
        raise InputError(f"purity: expected two label arrays of the same length, got shapes {t.shape} and {p.shape}")
    _, ti = np.unique(t, return_inverse=True)
    _, pi = np.unique(p, return_inverse=True)
    C = np.zeros((ti.max(initial=-1) + 1, pi.max(initial=-1) + 1), dtype=np.int64)
    np.add.at(C, (ti, pi), 1)
    return C


def _entropy(counts: np.ndarray) -> float:
    n = counts.sum()
    p = counts[counts > 0] / n
    return float(-(p * np.log(p)).sum())


def nmi(labels_true, labels_pred) -> float:
    """Normalised mutual information with the arithmetic-mean normaliser (1.0 when both
    partitions are a single class, as scikit-learn does)."""
    C = contingency(labels_true, labels_pred).astype(np.float64)
    n = C.sum()
    if n == 0:
        raise InputError("purity: no labels")
    hu, hv = _entropy(C.sum(1)), _entropy(C.sum(0))
    if hu == 0.0 and hv == 0.0:
        return 1.0
    outer = np.outer(C.sum(1), C.sum(0))
    nz = C > 0
    mi = float((C[nz] / n * np.log(C[nz] * n / outer[nz])).sum())
    denom = 0.5 * (hu + hv)
    return float(np.clip(mi / denom, 0.0, 1.0)) if denom > 0 else 0.0


def ari(labels_true, labels_pred) -> float:
    """Adjusted Rand index (1.0 for identical partitions, including the all-one-class case)."""
    C = contingency(labels_true, labels_pred).astype(np.float64)
    n = C.sum()
    comb = lambda x: x * (x - 1.0) / 2.0  # noqa: E731
    index = comb(C).sum()
    a, b = comb(C.sum(1)).sum(), comb(C.sum(0)).sum()
    total = comb(n)
    if total == 0:
        return 1.0
    expected = a * b / total
    max_index = 0.5 * (a + b)
    if max_index == expected:  # both partitions trivial in the same way
        return 1.0
    return float((index - expected) / (max_index - expected))


def categories_without_reference(categories, reference_indices) -> list:
    """Sorted categories (values of `categories`, one per video) that no reference video has.

    Args:
        categories: (N,) ground-truth category of every clustered video.
        reference_indices: row indices (into `categories`) of the clusters' references.
    """
    cats = list(np.asarray(categories).tolist())
    idx = [int(i) for i in reference_indices]
    bad = [i for i in idx if not 0 <= i < len(cats)]
    if bad:
        raise InputError(f"purity: reference index {bad[0]} is outside the {len(cats)} videos")
    covered = {cats[i] for i in idx}
    return sorted(set(cats) - covered)


@dataclass(frozen=True)
class Purity:
    """Cluster purity against the true categories.

    nmi, ari: see the module docstring; n_clusters, n_categories: sizes of the two partitions;
    majority: share of videos whose cluster's majority category is their own (classic purity);
    without_reference: categories that have no reference of their own (empty when the references
    are not known).
    """

    nmi: float
    ari: float
    majority: float
    n_clusters: int
    n_categories: int
    without_reference: tuple = ()

    def to_dict(self) -> dict:
        return {
            "nmi": self.nmi,
            "ari": self.ari,
            "majority": self.majority,
            "n_clusters": self.n_clusters,
            "n_categories": self.n_categories,
            "categories_without_reference": list(self.without_reference),
        }

    def summary(self) -> str:
        w = ", ".join(self.without_reference) if self.without_reference else "none"
        return (
            f"NMI {self.nmi:.3f}  ARI {self.ari:.3f}  majority purity {100 * self.majority:.1f}%  "
            f"{self.n_clusters} clusters / {self.n_categories} categories; "
            f"categories without a reference: {len(self.without_reference)} ({w})"
        )


def purity(categories, labels, reference_indices=None) -> Purity:
    """All the measures for one clustering (`reference_indices` optional, rows of the references)."""
    C = contingency(categories, labels)
    return Purity(
        nmi=nmi(categories, labels),
        ari=ari(categories, labels),
        majority=float(C.max(axis=0).sum() / max(C.sum(), 1)),
        n_clusters=int(C.shape[1]),
        n_categories=int(C.shape[0]),
        without_reference=tuple(categories_without_reference(categories, reference_indices))
        if reference_indices is not None
        else (),
    )
