"""Confidence that an alignment is right: a logistic model over seven alignment statistics.

Features (CONFIDENCE_FEATURES, all unit-free):
  geo:               the final geometric (weighted Chamfer) term, in diameters (lower = better fit);
  app:               the final appearance term (feature-NN correspondences), in diameters;
  inlier_fraction:   share of the feature correspondences (both directions) whose two ends lie within
                     `inlier_threshold` diameters after the alignment;
  margin:            objective of the best hypothesis at least `distinct_deg` away in rotation minus
                     the best objective, clipped to [0, margin_cap] (a near-tie between two different
                     rotations means the pair is ambiguous);
  cycle_fraction:    share of observed vertices (both surfaces) whose feature cycle closes within
                     `cycle_threshold` diameters (how well the two feature fields match at all);
  mean_cycle_weight: mean cycle-consistency weight exp(-c / tau) of the observed vertices;
  shape_similarity:  cosine of the two surfaces' rotation-invariant shape descriptors (an alignment
                     between objects of different shapes is rarely right even when it fits).

The confidence of a propagated pose (POSE_CONFIDENCE_FEATURES, `pose_confidence`) adds one feature:
  reversal_gap:      objective of the best TOP-reversed placement (`align.top_reversed`, refined) minus
                     the chosen one's. The reversal is about the reference's annotated axes, so it exists
                     once a pose is propagated, not for a bare pair. Where the reversal scores about as
                     well, the ends of the object do not tell the placements apart and the pose is a coin
                     toss (cans, cartons), whatever the fit; the seven pair statistics cannot see it, since
                     both placements match the same features equally well.

confidence = sigmoid(w0 + sum_k w_k * feature_k). The weights are fitted by logistic regression
(`fit_logistic`) on the demo's own pairs, not on synthetic surfaces: every video of a demo world
(seed 0) against two others of its category and against its three nearest videos of OTHER
categories (the mis-clustered pairs a cluster that mixes categories produces), labelled right when
the propagated rotation is within 30 degrees, symmetry-aware. The script that fitted them predates the
one-loop redesign and is gone; `benchmarks/bench_real_pairs.py --json` (a demo output or a real-mesh
set) and `benchmarks/bench_confidence_fit.py` refit them on the product's pairs (within-category only)
and report the AUROC on sets not fitted, see benchmarks/RESULTS.md.
"""

from __future__ import annotations

import numpy as np

CONFIDENCE_FEATURES = (
    "geo",
    "app",
    "inlier_fraction",
    "margin",
    "cycle_fraction",
    "mean_cycle_weight",
    "shape_similarity",
)


POSE_CONFIDENCE_FEATURES = (*CONFIDENCE_FEATURES, "reversal_gap")


def pose_confidence(pair_features: np.ndarray, reversal_gap: float, weights) -> float:
    """The confidence that a propagated pose is right: the pose model (`AlignConfig.pose_confidence_weights`)
    over the pair's CONFIDENCE_FEATURES and `reversal_gap`. NaN where the gap is not finite (no reversal could
    be placed): the caller keeps the pair's confidence then."""
    if not np.isfinite(reversal_gap):
        return float("nan")
    x = np.append(np.asarray(pair_features, dtype=np.float64), float(reversal_gap))
    return float(confidence_from_features(x, weights))


def confidence_from_features(features: np.ndarray, weights) -> np.ndarray:
    """sigmoid(w0 + features @ w[1:]) for features (..., F) -> (...,) in (0, 1)."""
    w = np.asarray(weights, dtype=np.float64)
    x = np.asarray(features, dtype=np.float64)
    if w.shape != (x.shape[-1] + 1,):
        raise ValueError(
            f"confidence weights: expected {x.shape[-1] + 1} numbers (bias + one per feature, "
            f"{CONFIDENCE_FEATURES}), got {w.shape}"
        )
    z = w[0] + x @ w[1:]
    return 1.0 / (1.0 + np.exp(-np.clip(z, -50, 50)))


def fit_logistic(X: np.ndarray, y: np.ndarray, l2: float = 1e-3, iters: int = 100) -> np.ndarray:
    """L2-regularised logistic regression by Newton's method (IRLS).

    Args:
        X: (N, F) features; y: (N,) labels in {0, 1}; l2: ridge on the weights (not the bias).
    Returns:
        (F + 1,) weights, bias first.
    """
    X = np.asarray(X, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    A = np.concatenate([np.ones((len(X), 1)), X], axis=1)
    w = np.zeros(A.shape[1])
    reg = np.full(A.shape[1], l2)
    reg[0] = 0.0
    for _ in range(iters):
        p = 1.0 / (1.0 + np.exp(-np.clip(A @ w, -50, 50)))
        g = A.T @ (p - y) + reg * w
        Hm = (A * (p * (1 - p))[:, None]).T @ A + np.diag(reg) + 1e-9 * np.eye(len(w))
        step = np.linalg.solve(Hm, g)
        w -= step
        if np.abs(step).max() < 1e-8:
            break
    return w
