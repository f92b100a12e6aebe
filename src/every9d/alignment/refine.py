"""Gradient refinement of similarity hypotheses on the alignment objective (torch autograd).

Parameters per restart: an axis-angle update w (R = exp([w]x) R0), the translation t and the
log-scale, optimised jointly by Adam for all restarts at once (one batched objective). The best
iterate of each restart (lowest total) is returned, so refinement never makes a hypothesis worse.
"""

from __future__ import annotations

from every9d.alignment.distances import Objective, _torch


def skew(w):
    """(..., 3) -> (..., 3, 3) cross-product matrices."""
    torch = _torch()
    z = torch.zeros_like(w[..., 0])
    return torch.stack(
        [
            torch.stack([z, -w[..., 2], w[..., 1]], -1),
            torch.stack([w[..., 2], z, -w[..., 0]], -1),
            torch.stack([-w[..., 1], w[..., 0], z], -1),
        ],
        -2,
    )


def refine(objective: Objective, R0, t0, s0, steps: int, lr: float):
    """Refine k hypotheses: R0 (k, 3, 3), t0 (k, 3), s0 (k,) -> (R, t, s, total) of the best iterates."""
    torch = _torch()
    R0, t0, s0 = R0.detach(), t0.detach(), s0.detach()
    with torch.no_grad():
        best_total = objective.evaluate(R0, t0, s0)[0]
    best = (R0.clone(), t0.clone(), s0.clone())
    if steps <= 0:
        return (*best, best_total)
    w = torch.zeros_like(t0, requires_grad=True)
    t = t0.clone().requires_grad_(True)
    logs = torch.log(s0).clone().requires_grad_(True)
    opt = torch.optim.Adam([w, t, logs], lr=lr)
    for _ in range(steps):
        R = torch.linalg.matrix_exp(skew(w)) @ R0
        total = objective.evaluate(R, t, torch.exp(logs), chunk=len(R0))[0]
        with torch.no_grad():
            better = total < best_total
            if bool(better.any()):
                best_total = torch.where(better, total, best_total)
                best[0][better] = R[better]
                best[1][better] = t[better]
                best[2][better] = torch.exp(logs)[better]
        opt.zero_grad(set_to_none=True)
        total.sum().backward()
        opt.step()
    with torch.no_grad():  # the last step's result is not scored inside the loop
        R = torch.linalg.matrix_exp(skew(w)) @ R0
        total = objective.evaluate(R, t, torch.exp(logs))[0]
        better = total < best_total
        best_total = torch.where(better, total, best_total)
        best[0][better] = R[better]
        best[1][better] = t[better]
        best[2][better] = torch.exp(logs)[better]
    return (*best, best_total)
