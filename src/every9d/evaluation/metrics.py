"""Per-image metrics and their per-category summaries (pure functions on arrays).

Angles are radians in the arrays and degrees in the summaries. IoU arrays use NaN for "not
computable" (a rotation-only prediction or ground truth); such images are left out of the IoU means.
"""

from __future__ import annotations

import numpy as np

from every9d.orientation.symmetry import DEFAULT_N_CONTINUOUS, SymmetryGroup

DEFAULT_THRESHOLDS = (30.0,)


def threshold_key(threshold_deg: float) -> str:
    """Report key of Acc@T: 30 -> "acc30", 7.5 -> "acc7.5"."""
    return f"acc{float(threshold_deg):g}"


def rotation_errors(group: SymmetryGroup, R_gt: np.ndarray, R_pred: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(plain, symmetry-aware) geodesic errors in radians for R (N, 3, 3): two (N,) arrays."""
    plain = SymmetryGroup("identity").error(R_gt, R_pred)
    return plain, group.error(R_gt, R_pred)


def box_ious(
    group: SymmetryGroup,
    R_gt: np.ndarray,
    t_gt: np.ndarray,
    e_gt: np.ndarray,
    R_pred: np.ndarray,
    t_pred: np.ndarray,
    e_pred: np.ndarray,
    n_continuous: int = DEFAULT_N_CONTINUOUS,
) -> tuple[np.ndarray, np.ndarray]:
    """(plain, symmetry-aware) 3D IoU of box pairs: R (N, 3, 3), t (N, 3), full extents (N, 3) -> two (N,)."""
    from every9d.geometry.iou import box_iou_pairs  # exact oriented-box kernel

    if len(R_gt) == 0:
        return np.zeros(0), np.zeros(0)
    plain = np.asarray(box_iou_pairs(R_gt, t_gt, e_gt, R_pred, t_pred, e_pred), dtype=np.float64)
    sym = group.iou(R_gt, t_gt, e_gt, R_pred, t_pred, e_pred, n_continuous=n_continuous)
    return plain, np.maximum(sym, plain)  # the identity is a candidate; max guards rounding only


def _mean_or_none(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return float(x.mean()) if len(x) else None


def summarize(
    err: np.ndarray,
    err_sym: np.ndarray,
    iou: np.ndarray,
    iou_sym: np.ndarray,
    thresholds=DEFAULT_THRESHOLDS,
) -> dict:
    """One category's metrics from per-image arrays (N,): errors in radians, IoU with NaN = not computable.

    Acc@T is the fraction of images with error < T degrees; IoUs are means over the images whose IoU is
    computable (None if none is); medians are in degrees.
    """
    err_deg, sym_deg = np.degrees(err), np.degrees(err_sym)
    out: dict = {}
    for T in sorted({float(t) for t in thresholds} | {30.0}):
        key = threshold_key(T)
        out[key] = float(np.mean(err_deg < T)) if len(err) else None
        out[key + "_sym"] = float(np.mean(sym_deg < T)) if len(err) else None
    out["iou3d"] = _mean_or_none(iou)
    out["iou3d_sym"] = _mean_or_none(iou_sym)
    out["median_err_deg"] = float(np.median(err_deg)) if len(err) else None
    out["median_err_sym_deg"] = float(np.median(sym_deg)) if len(err) else None
    out["n_iou"] = int(np.isfinite(iou).sum())
    return out


def mean_over_categories(per_category: dict[str, dict], keys) -> dict:
    """Mean of each key over the categories where it is not None (None if it is None everywhere)."""
    out = {}
    for key in keys:
        vals = [m[key] for m in per_category.values() if m.get(key) is not None]
        out[key] = float(np.mean(vals)) if vals else None
    return out
