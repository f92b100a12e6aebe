"""RANSAC hypotheses of `ref_from_src` from sampled feature correspondences (batched, torch).

Each hypothesis is the least-squares similarity (Umeyama) of `sample_size` correspondences drawn
without replacement from the pooled src->ref and ref->src feature nearest neighbours, with
probability proportional to exp(-cycle distance / sample_tau).
"""

from __future__ import annotations

import math

from every9d.alignment.distances import _torch


def umeyama_batch(src, dst, weights=None):
    """Batched weighted Umeyama: dst ~ s R src + t.

    Args:
        src, dst: (H, n, 3) corresponding points; weights: (H, n) non-negative or None.
    Returns:
        R (H, 3, 3), t (H, 3), s (H,), ok (H,) bool (False where src is degenerate: all points
        (nearly) coincident or collinear, so the rotation is not determined).
    """
    torch = _torch()
    H, n, _ = src.shape
    w = torch.ones((H, n), dtype=src.dtype, device=src.device) if weights is None else weights
    w = w / w.sum(1, keepdim=True).clamp_min(1e-12)
    mu_s = (w[..., None] * src).sum(1)
    mu_d = (w[..., None] * dst).sum(1)
    xs = src - mu_s[:, None]
    xd = dst - mu_d[:, None]
    cov = (xd * w[..., None]).transpose(1, 2) @ xs  # (H, 3, 3) = sum w xd xs^T
    U, S, Vh = torch.linalg.svd(cov)
    d = torch.sign(torch.linalg.det(U) * torch.linalg.det(Vh))
    d = torch.where(d == 0, torch.ones_like(d), d)
    D = torch.ones((H, 3), dtype=src.dtype, device=src.device)
    D[:, 2] = d
    R = (U * D[:, None, :]) @ Vh
    var_s = (w * (xs * xs).sum(-1)).sum(1)
    s = (S * D).sum(1) / var_s.clamp_min(1e-12)
    t = mu_d - s[:, None] * (R @ mu_s[..., None])[..., 0]
    # the second singular value of the src spread tells collinear (and coincident) samples apart
    spread = torch.linalg.svdvals(xs * w[..., None].sqrt())
    ok = (spread[:, 1] > 1e-3 * spread[:, 0].clamp_min(1e-12)) & (spread[:, 0] > 1e-9) & torch.isfinite(s) & (s > 0)
    return R, t, s, ok


def sample_hypotheses(
    xs, yr, corr, sample_tau: float, n_hypotheses: int, sample_size: int, max_scale_ratio: float, generator
):
    """Draw similarity hypotheses from feature correspondences.

    Args:
        xs (Vs, 3), yr (Vr, 3): normalised vertices; corr: `Correspondences`.
        generator: torch.Generator seeding the draws.
    Returns:
        R (H, 3, 3), t (H, 3), s (H,) of the valid hypotheses (degenerate ones and those with a
        scale outside [1/max_scale_ratio, max_scale_ratio] dropped), and the number drawn.
    """
    torch = _torch()
    obs_s = torch.nonzero(corr.a >= 0).flatten()
    obs_r = torch.nonzero(corr.b >= 0).flatten()
    src_idx = torch.cat([obs_s, corr.b[obs_r]])
    ref_idx = torch.cat([corr.a[obs_s], obs_r])
    c = torch.cat([corr.c_src[obs_s], corr.c_ref[obs_r]])
    n_corr = len(src_idx)
    if n_corr < sample_size:
        return None
    # Gumbel top-k: `sample_size` distinct correspondences per hypothesis, drawn with
    # probability proportional to exp(-c / sample_tau), all hypotheses at once
    logits = -c / sample_tau
    u = torch.rand((n_hypotheses, n_corr), generator=generator, device=xs.device).clamp_(1e-12, 1 - 1e-7)
    draws = torch.topk(logits[None] - torch.log(-torch.log(u)), sample_size, dim=1).indices
    P = xs[src_idx[draws]]  # (H, n, 3)
    Q = yr[ref_idx[draws]]
    R, t, s, ok = umeyama_batch(P, Q)
    ok = ok & (s > 1.0 / max_scale_ratio) & (s < max_scale_ratio)
    return R[ok], t[ok], s[ok]


def _proper_signed_permutations():
    """The 24 rotation matrices that map coordinate axes onto coordinate axes, (24, 3, 3)."""
    import itertools

    import numpy as np

    mats = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1, -1), repeat=3):
            M = np.zeros((3, 3))
            M[range(3), perm] = signs
            if np.linalg.det(M) > 0:
                mats.append(M)
    return np.stack(mats)


def axis_hypotheses(xs, yr):
    """24 hypotheses that map the principal axes of xs onto those of yr in every proper way.

    Feature correspondences alone can miss a geometrically good but far-away rotation (and miss
    everything when the features are poor); these make the geometric alternatives available to
    the scoring. Both point sets are centred at their centroid; scale = ratio of RMS radii.
    Returns R (24, 3, 3), t (24, 3), s (24,).
    """
    torch = _torch()

    def frame(P):
        C = (P - P.mean(0)).T @ (P - P.mean(0)) / len(P)
        _, E = torch.linalg.eigh(C)
        E = E.flip(-1)  # major axis first
        if torch.linalg.det(E) < 0:
            E = E * torch.tensor([1.0, 1.0, -1.0], device=P.device)
        return E, C.trace()

    Es, vs = frame(xs)
    Er, vr = frame(yr)
    M = torch.as_tensor(_proper_signed_permutations(), dtype=xs.dtype, device=xs.device)
    R = Er[None] @ M @ Es.T[None]
    s = torch.full((len(M),), float(torch.sqrt(vr / vs.clamp_min(1e-12))), dtype=xs.dtype, device=xs.device)
    t = yr.mean(0)[None] - s[:, None] * (R @ xs.mean(0)[:, None])[..., 0]
    return R, t, s


def rotation_angles(Ra, Rb):
    """Geodesic angles (radians) between rotations Ra (..., 3, 3) and Rb (broadcastable)."""
    torch = _torch()
    tr = (Ra.transpose(-1, -2) @ Rb).diagonal(dim1=-2, dim2=-1).sum(-1)
    return torch.arccos(((tr - 1.0) / 2.0).clamp(-1.0, 1.0))


def distinct_top(R, scores, k: int, min_angle_deg: float):
    """Indices of up to k best-scoring (lowest) hypotheses pairwise >= min_angle_deg apart (greedy NMS)."""
    torch = _torch()
    order = torch.argsort(scores)
    chosen: list[int] = []
    thr = math.radians(min_angle_deg)
    for i in order.tolist():
        if not chosen or bool((rotation_angles(R[chosen], R[i][None]) >= thr).all()):
            chosen.append(i)
            if len(chosen) == k:
                break
    return chosen
