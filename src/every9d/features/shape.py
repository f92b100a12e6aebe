"""A rotation-, translation- and scale-invariant shape descriptor of a video's reconstructed surface.

Appearance embeddings group videos by what the object looks like; two instances of a category
with different textures can land far apart, and two categories with similar colours close
together. The shape of the reconstructed surface is a second, independent cue that no texture
changes. It must not depend on the arbitrary world frame (SfM fixes neither rotation nor scale),
so it is built from distributions that are invariant to similarities (Osada et al. 2002,
"Shape distributions"):

- **D2**: distances between random pairs of surface points, divided by the RMS radius;
- **A3**: the angle at the middle point of random point triplets;
- **radial**: distances of surface points to the centroid, divided by the RMS radius;
- **extents**: the square roots of the covariance eigenvalues, sorted and divided by the largest
  (thin / flat / round), encoded as soft histograms so that they combine like the others.

Points are drawn uniformly by area on the surface mesh (so the descriptor does not depend on where
the reconstruction happened to have more points), with a fixed seed, then each distribution is a
soft (linearly interpolated) histogram: a small change of the points moves the descriptor a little
and never flips a count between bins. Every part is square-rooted (Hellinger: the cosine of two
square-rooted histograms is their Bhattacharyya coefficient) and L2-normalised, and the parts are
concatenated with equal weights, so the descriptor has unit norm.

The descriptor is only as good as the surface: it sees the reconstructed (visible) part, so a
bowl seen only from above and a plate can look alike.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from every9d.errors import InputError

PARTS = ("d2", "a3", "radial", "extents")


@dataclass(frozen=True)
class ShapeConfig:
    """Settings of `shape_descriptor` (the defaults are what FeatureConfig uses).

    n_points: surface points drawn (by area); n_pairs / n_triplets: random pairs (D2) and
    triplets (A3) drawn among them; bins: histogram bins of D2, A3 and radial; extent_bins: bins
    of each of the two extent ratios over [0, 1]; seed: fixes every draw.
    """

    n_points: int = 2048
    n_pairs: int = 20000
    n_triplets: int = 20000
    bins: int = 24
    extent_bins: int = 10
    seed: int = 0

    def __post_init__(self):
        for name, lo in (("n_points", 16), ("n_pairs", 16), ("n_triplets", 16), ("bins", 2), ("extent_bins", 2)):
            if int(getattr(self, name)) < lo:
                raise InputError(f"ShapeConfig.{name}: expected an integer >= {lo}, got {getattr(self, name)}")

    @property
    def dim(self) -> int:
        return 3 * self.bins + 2 * self.extent_bins


def sample_surface(vertices: np.ndarray, faces: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) points uniformly distributed by area on a triangle mesh (the vertices if it has no area)."""
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(F):
        a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
        area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
        total = area.sum()
        if total > 0 and np.isfinite(total):
            # inverse CDF on the cumulative areas: deterministic for the rng, no float-sum order issue
            cdf = np.cumsum(area) / total
            f = np.minimum(np.searchsorted(cdf, rng.random(n), side="right"), len(F) - 1)
            u, v = rng.random(n), rng.random(n)
            flip = u + v > 1.0
            u[flip], v[flip] = 1.0 - u[flip], 1.0 - v[flip]
            return a[f] + u[:, None] * (b[f] - a[f]) + v[:, None] * (c[f] - a[f])
    return V[rng.integers(len(V), size=n)] if len(V) else np.zeros((0, 3))


def soft_histogram(values: np.ndarray, lo: float, hi: float, bins: int) -> np.ndarray:
    """(bins,) histogram with linear interpolation between bin centres (values clipped to [lo, hi]),
    normalised to sum 1: continuous in the values."""
    x = (np.clip(np.asarray(values, dtype=np.float64), lo, hi) - lo) / (hi - lo) * bins - 0.5
    x = np.clip(x, 0.0, bins - 1.0)
    i0 = np.floor(x).astype(np.int64)
    i1 = np.minimum(i0 + 1, bins - 1)
    w1 = x - i0
    h = np.bincount(i0, weights=1.0 - w1, minlength=bins) + np.bincount(i1, weights=w1, minlength=bins)
    return h / max(h.sum(), 1e-12)


def _unit(x: np.ndarray) -> np.ndarray:
    return x / max(float(np.linalg.norm(x)), 1e-12)


def shape_parts(points: np.ndarray, config: ShapeConfig | None = None, rng: np.random.Generator | None = None) -> dict:
    """The four distributions (normalised histograms) of a point set, see the module docstring."""
    cfg = config or ShapeConfig()
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or len(P) < 4 or not np.all(np.isfinite(P)):
        raise InputError(f"shape descriptor: expected (N >= 4, 3) finite points, got shape {P.shape}")
    rng = rng if rng is not None else np.random.default_rng(cfg.seed)
    P = P - P.mean(axis=0)
    r = np.linalg.norm(P, axis=1)
    rms = float(np.sqrt(np.mean(r * r)))
    if not rms > 0:
        raise InputError("shape descriptor: all points coincide")
    P, r = P / rms, r / rms
    n = len(P)
    i, j = rng.integers(n, size=cfg.n_pairs), rng.integers(n, size=cfg.n_pairs)
    d2 = np.linalg.norm(P[i] - P[j], axis=1)
    a, b, c = (rng.integers(n, size=cfg.n_triplets) for _ in range(3))
    u, v = P[a] - P[b], P[c] - P[b]
    nu, nv = np.linalg.norm(u, axis=1), np.linalg.norm(v, axis=1)
    ok = (nu > 1e-9) & (nv > 1e-9)
    cos = np.sum(u[ok] * v[ok], axis=1) / (nu[ok] * nv[ok])
    a3 = np.arccos(np.clip(cos, -1.0, 1.0))
    evals = np.sort(np.clip(np.linalg.eigvalsh(P.T @ P / n), 0.0, None))[::-1]
    ratios = np.sqrt(evals[1:] / max(evals[0], 1e-12))  # (2,) in [0, 1]
    ext = np.concatenate([soft_histogram(ratios[k : k + 1], 0.0, 1.0, cfg.extent_bins) for k in range(2)]) / 2.0
    return {
        "d2": soft_histogram(d2, 0.0, 4.0, cfg.bins),
        "a3": soft_histogram(a3, 0.0, np.pi, cfg.bins),
        "radial": soft_histogram(r, 0.0, 3.0, cfg.bins),
        "extents": ext,
        "extent_ratios": ratios,
    }


def shape_descriptor(
    vertices: np.ndarray, faces: np.ndarray | None = None, config: ShapeConfig | None = None
) -> np.ndarray:
    """(config.dim,) float32 unit-norm shape descriptor of a surface mesh (or, without faces, of a
    point cloud used as it is). Invariant to rotation, translation and scale of the input, up to the
    sampling noise of `n_pairs` / `n_triplets` draws (the same draws for every video)."""
    cfg = config or ShapeConfig()
    rng = np.random.default_rng(cfg.seed)
    V = np.asarray(vertices, dtype=np.float64)
    if faces is not None and len(faces):
        pts = sample_surface(V, faces, cfg.n_points, rng)
    else:
        pts = V if len(V) <= cfg.n_points else V[rng.choice(len(V), cfg.n_points, replace=False)]
    parts = shape_parts(pts, cfg, rng)
    desc = np.concatenate([_unit(np.sqrt(parts[p])) for p in PARTS]) / np.sqrt(len(PARTS))
    return desc.astype(np.float32)
