"""Feature nearest-neighbour correspondences and their cycle-consistency weights (UOP3D).

For src vertex i, a(i) is the ref vertex with the smallest feature distance and b(a(i)) the src
vertex nearest in features to a(i); the cycle distance c_i = |x_i - x_b(a(i))| / diameter_src is 0
for mutual nearest neighbours and grows as the correspondence becomes less consistent.
Symmetrically for ref vertices with diameter_ref. The weight is w = exp(-c / tau).
"""

from __future__ import annotations

from dataclasses import dataclass

from every9d.alignment.distances import _torch


@dataclass
class Correspondences:
    """Feature NN in both directions with cycle distances (all torch tensors).

    a: (Vs,) long, ref index of each src vertex's feature NN, -1 if the vertex is unobserved.
    b: (Vr,) long, likewise from ref to src.
    c_src: (Vs,) cycle distance / diameter of src (inf where unobserved); c_ref: (Vr,).
    """

    a: object
    b: object
    c_src: object
    c_ref: object


def feature_nn(dist):
    """Nearest neighbours both ways of a (Vs, Vr) distance matrix: a (Vs,), b (Vr,), -1 on inf rows/cols."""
    torch = _torch()
    da, a = dist.min(dim=1)
    db, b = dist.min(dim=0)
    a = torch.where(torch.isfinite(da), a, -1)
    b = torch.where(torch.isfinite(db), b, -1)
    return a, b


def cycle_distances(xs, yr, a, b, diameter_src: float = 1.0, diameter_ref: float = 1.0):
    """Cycle distances c_src (Vs,) and c_ref (Vr,); inf where a vertex has no feature NN."""
    torch = _torch()
    inf = torch.tensor(float("inf"), device=xs.device)
    ok_s = a >= 0
    back_s = b[a.clamp_min(0)]  # src index reached by src -> ref -> src
    ok_s = ok_s & (back_s >= 0)
    c_src = torch.where(ok_s, (xs - xs[back_s.clamp_min(0)]).norm(dim=-1) / diameter_src, inf)
    ok_r = b >= 0
    back_r = a[b.clamp_min(0)]
    ok_r = ok_r & (back_r >= 0)
    c_ref = torch.where(ok_r, (yr - yr[back_r.clamp_min(0)]).norm(dim=-1) / diameter_ref, inf)
    return c_src, c_ref


def correspondences(dist, xs, yr, diameter_src: float = 1.0, diameter_ref: float = 1.0) -> Correspondences:
    a, b = feature_nn(dist)
    c_src, c_ref = cycle_distances(xs, yr, a, b, diameter_src, diameter_ref)
    return Correspondences(a, b, c_src, c_ref)


def cycle_weights(c, tau: float):
    """w = exp(-c / tau) (0 where c is inf, i.e. unobserved)."""
    torch = _torch()
    return torch.exp(-c / tau)
