"""Losses of the pose model: geodesic rotation (plain or symmetry-aware), L1 translation and size.

    loss = w_t * L1(t_n, (t - center) / scale) + w_r * angle + w_s * L1(e_n, extent / scale)

L1 terms are in the crop's normalised point frame (camera-unit errors divided by the crop's scale, so
near and far, large and small objects weigh alike); they count only samples with `has_translation`
and usable depth (the paper's mixed batches give orientation-only samples no translation or size
loss). The rotation term is the geodesic angle (radians) between the predicted and the target rotation.

Symmetry-aware: the target is R_gt @ S* with S* the element of the category's group (`symmetry` name
of each sample, `orientation.symmetry`) closest to the prediction, found exactly (closed-form fits
about the axis for continuous groups, `SymmetryGroup.closest`). S* is found without gradient; by
Danskin's theorem the gradient of min_S angle(R_gt S, R) is the gradient at S*, so the loss equals the
symmetry-aware error of the evaluator and trains towards the nearest equivalent. SO3 (a ball) gives a
zero rotation loss.
"""

from __future__ import annotations

import numpy as np

from every9d.errors import require
from every9d.model.config import LossConfig
from every9d.orientation.symmetry import group_from_name

torch = require("torch", "neural", "the pose model")

_EPS = 1e-6


def geodesic(R1, R2):
    """Angle (B,) in radians between rotation batches; acos of the clamped trace (finite gradient)."""
    cos = (torch.einsum("bij,bij->b", R1, R2) - 1.0) / 2.0
    return torch.acos(cos.clamp(-1.0 + _EPS, 1.0 - _EPS))


def symmetric_targets(R_gt, R_pred, symmetry: list[str]):
    """R_gt @ S* per sample (B, 3, 3), S* the group element nearest to R_pred (no gradient)."""
    gt = R_gt.detach().double().cpu().numpy()
    pr = R_pred.detach().double().cpu().numpy()
    S = np.tile(np.eye(3), (len(symmetry), 1, 1))
    names = np.asarray(symmetry)
    for name in sorted(set(symmetry)):
        rows = np.flatnonzero(names == name)
        S[rows] = group_from_name(name).closest(gt[rows], pr[rows])
    return R_gt @ torch.as_tensor(S, dtype=R_gt.dtype, device=R_gt.device)


def rotation_angles(R_gt, R_pred, symmetry: list[str] | None):
    target = R_gt if symmetry is None else symmetric_targets(R_gt, R_pred, symmetry)
    return geodesic(target, R_pred)


def pose_loss(pred: dict, batch: dict, cfg: LossConfig) -> tuple:
    """(total loss, {"rotation", "translation", "size": weighted-free term values, "rotation_deg"})."""
    R_gt = batch["R"].to(pred["R"].dtype)
    angle = rotation_angles(R_gt, pred["R"], list(batch["symmetry"]) if cfg.symmetry_aware else None)
    l_rot = angle.mean()
    use = batch["has_translation"].to(torch.bool) & pred["geometry"]
    if bool(use.any()):
        scale = pred["scale"][use][:, None]
        t_target = (batch["t"][use].to(scale.dtype) - pred["center"][use]) / scale
        e_target = batch["extent"][use].to(scale.dtype) / scale
        l_t = (pred["t_n"][use] - t_target).abs().mean()
        l_s = (pred["e_n"][use] - e_target).abs().mean()
    else:
        l_t = l_s = pred["t_n"].sum() * 0.0
    total = cfg.w_translation * l_t + cfg.w_rotation * l_rot + cfg.w_size * l_s
    terms = {
        "rotation": l_rot.detach(),
        "translation": l_t.detach(),
        "size": l_s.detach(),
        "rotation_deg": torch.rad2deg(angle.detach()).mean(),
    }
    return total, terms
