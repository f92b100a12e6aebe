"""Feature-space distances between two featured surfaces, and the alignment objective.

The vertex-to-vertex feature distance is the symmetric set-to-set nearest-neighbour distance of
the paper (and UOP3D's "min-avg" reduction): for vertex i of A with views {f_i^l} and vertex j of B
with views {f_j^k},

    d(i, j) = ( sum_l min_k |f_i^l - f_j^k| + sum_k min_l |f_i^l - f_j^k| ) / (n_i + n_j),

the mean over both sets of each view's distance to the nearest view of the other set. It is the
dominant cost (V_a V_b K^2 D); it is computed as blocks of one matrix product
|a|^2 + |b|^2 - 2 a.b over (rows of A x all of B), float32, after view subsampling and PCA.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from every9d.errors import BASE, require


def _torch():
    return require("torch", BASE, "cross-instance alignment")


# --------------------------------------------------------------------------------------------
# Feature preprocessing


def comparable_features(surface) -> np.ndarray:
    """(V, K, D) features of a `FeaturedSurface` in a space shared by all videos.

    Surfaces reduced by a per-video PCA (`meta["pca_mode"] == "video"`, with `pca_mean` (D,) and
    `pca_basis` (d, D)) are mapped back to the backend's space, f @ basis + mean; others (raw or a
    fixed projection shared by every video) are comparable as they are.
    """
    f = np.asarray(surface.features, dtype=np.float32)
    meta = surface.meta or {}
    if meta.get("pca_mode") == "video" and "pca_basis" in meta and "pca_mean" in meta:
        basis = np.asarray(meta["pca_basis"], dtype=np.float32)
        mean = np.asarray(meta["pca_mean"], dtype=np.float32)
        if basis.ndim != 2 or basis.shape[0] != f.shape[2] or mean.shape != (basis.shape[1],):
            raise ValueError(
                f"surface {surface.video_id}: pca_basis {basis.shape} / pca_mean {mean.shape} do not match features {f.shape}"
            )
        f = f @ basis + mean
    return f


def subsample_views(features: np.ndarray, valid: np.ndarray, max_views: int) -> tuple[np.ndarray, np.ndarray]:
    """Keep at most `max_views` valid views per vertex, spread evenly over its valid views.

    Args:
        features: (V, K, D) per-view features (rows beyond a vertex's views are padding).
        valid: (V, K) bool.
    Returns:
        (V, K', D) float32 features and (V, K') bool validity, K' = min(K, max_views), valid views
        first.
    """
    V, K, D = features.shape
    valid = np.asarray(valid, dtype=bool)
    order = np.argsort(~valid, axis=1, kind="stable")  # valid view indices first, original order
    n = valid.sum(axis=1)  # (V,)
    Kp = min(K, max_views)
    m = np.minimum(n, Kp)  # views kept per vertex
    j = np.arange(Kp)[None, :]
    # rank of the j-th kept view among the vertex's valid views: floor(j * n / m) spreads evenly
    rank = np.where(j < m[:, None], (j * n[:, None]) // np.maximum(m[:, None], 1), 0)
    idx = np.take_along_axis(order, rank, axis=1)
    out = np.take_along_axis(features, idx[:, :, None], axis=1).astype(np.float32)
    keep = j < m[:, None]
    out[~keep] = 0.0
    return out, keep


@dataclass(frozen=True)
class FeatureBasis:
    """Feature map x (..., in_dim) -> (normalise(x) - mean) @ components, components (D, d);
    None = no projection (only the optional L2 normalisation)."""

    normalize: bool
    in_dim: int
    mean: np.ndarray | None = None
    components: np.ndarray | None = None

    @property
    def out_dim(self) -> int | None:
        return None if self.components is None else self.components.shape[1]

    def apply(self, feats: np.ndarray) -> np.ndarray:
        """Map (..., D) features to (..., d), float32."""
        x = np.asarray(feats, dtype=np.float32)
        if self.normalize:
            x = x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)
        if self.components is not None:
            x = (x - self.mean) @ self.components
        return x.astype(np.float32)


def fit_basis(
    features: np.ndarray, valid: np.ndarray, pca_dim: int, normalize: bool = True, max_rows: int = 4096
) -> FeatureBasis:
    """PCA basis of the valid views of one surface (the reference's, reused for every source).

    Exact (eigen-decomposition of the smaller Gram/covariance matrix) on at most `max_rows`
    evenly spaced views, so it is deterministic. `pca_dim` = 0 or >= D keeps the raw features.
    """
    X = np.asarray(features, dtype=np.float32)[np.asarray(valid, dtype=bool)]
    D = X.shape[1]
    if pca_dim <= 0 or pca_dim >= D or len(X) <= pca_dim:
        return FeatureBasis(normalize=normalize, in_dim=D)
    if len(X) > max_rows:
        X = X[np.linspace(0, len(X) - 1, max_rows).astype(int)]
    if normalize:
        X = X / np.maximum(np.linalg.norm(X, axis=1, keepdims=True), 1e-12)
    X64 = X.astype(np.float64)
    mean = X64.mean(axis=0)
    Xc = X64 - mean
    if len(Xc) < D:  # Gram trick: eigenvectors of Xc Xc^T map to principal axes
        evals, evecs = np.linalg.eigh(Xc @ Xc.T)
        top = np.argsort(evals)[::-1][:pca_dim]
        comps = Xc.T @ evecs[:, top]
        comps /= np.maximum(np.linalg.norm(comps, axis=0, keepdims=True), 1e-12)
    else:
        evals, evecs = np.linalg.eigh(Xc.T @ Xc)
        comps = evecs[:, np.argsort(evals)[::-1][:pca_dim]]
    return FeatureBasis(
        normalize=normalize, in_dim=D, mean=mean.astype(np.float32), components=comps.astype(np.float32)
    )


# --------------------------------------------------------------------------------------------
# Set-to-set feature distance


def set_distance(fa, va, fb, vb, chunk_rows: int = 64):
    """Symmetric set-to-set nearest-neighbour feature distance between all vertex pairs.

    Args:
        fa: (Va, Ka, d) float32 torch tensor, va: (Va, Ka) bool; fb, vb likewise for B.
        chunk_rows: A vertices per block; a block holds (chunk_rows * Ka) x (Vb * Kb) floats.
    Returns:
        (Va, Vb) float32 tensor; +inf where either vertex has no valid view.
    """
    torch = _torch()
    Va, Ka, d = fa.shape
    Vb, Kb, _ = fb.shape
    inf = torch.tensor(float("inf"), device=fa.device)
    B = fb.reshape(Vb * Kb, d)
    b2 = (B * B).sum(-1) + torch.where(vb.reshape(-1), 0.0, inf)  # invalid views never nearest
    nb = vb.sum(1).to(fa.dtype)  # (Vb,)
    out = torch.empty((Va, Vb), dtype=torch.float32, device=fa.device)
    for s in range(0, Va, chunk_rows):
        e = min(s + chunk_rows, Va)
        A = fa[s:e].reshape(-1, d)
        vA = va[s:e]
        a2 = (A * A).sum(-1) + torch.where(vA.reshape(-1), 0.0, inf)
        d2 = torch.addmm(b2[None, :], A, B.T, beta=1.0, alpha=-2.0).add_(a2[:, None])
        d2 = d2.view(e - s, Ka, Vb, Kb)
        # each A view to its nearest B view (e-s, Ka, Vb) and each B view to its nearest A view
        m_ab = d2.amin(dim=3).clamp_min_(0).sqrt_()
        m_ba = d2.amin(dim=1).clamp_min_(0).sqrt_()
        s_ab = torch.where(vA[:, :, None], m_ab, 0.0).sum(1)  # (e-s, Vb); inf if B has no views
        s_ba = torch.where(vb[None, :, :], m_ba, 0.0).sum(2)
        na = vA.sum(1).to(fa.dtype)
        denom = na[:, None] + nb[None, :]
        dist = (s_ab + s_ba) / denom.clamp_min(1)
        empty = (na[:, None] == 0) | (nb[None, :] == 0)
        out[s:e] = torch.where(empty, inf, dist)
    return out


# --------------------------------------------------------------------------------------------
# Distance field: cheap approximate nearest-vertex distances for scoring many hypotheses


class DistanceField:
    """Distance to the nearest of a point set, sampled on a G^3 grid over [-L, L]^3 and
    trilinearly interpolated (exact at the nodes; the distance is 1-Lipschitz, so the error is
    at most sqrt(3) node spacings, 2L / (G - 1), and typically a small fraction of one). Queries
    outside the grid get the value at the nearest grid point plus their distance to the grid (an
    upper bound, which is all a far-off hypothesis needs).

    Built once per surface (normalised coordinates) and reused for every hypothesis and, for the
    reference, every source of a batch.
    """

    def __init__(self, points, resolution: int = 40, margin: float = 0.1):
        from scipy.spatial import cKDTree

        torch = _torch()
        P = points.detach().cpu().double().numpy()
        self.L = float(np.abs(P).max()) + margin
        g = np.linspace(-self.L, self.L, resolution)
        X, Y, Z = np.meshgrid(g, g, g, indexing="ij")
        nodes = np.stack([X, Y, Z], -1).reshape(-1, 3)
        vals = cKDTree(P).query(nodes)[0].reshape(resolution, resolution, resolution)
        # grid_sample's 5D input is (N, C, D, H, W) with grid coordinates (x->W, y->H, z->D)
        self.values = torch.as_tensor(vals.transpose(2, 1, 0).copy(), dtype=torch.float32, device=points.device)[
            None, None
        ]

    def __call__(self, q):
        """Distances (H, N) of query points q (H, N, 3)."""
        torch = _torch()
        qc = q.clamp(-self.L, self.L)
        outside = (q - qc).norm(dim=-1)
        grid = (qc / self.L)[:, :, None, None, :]  # (H, N, 1, 1, 3)
        vals = self.values.expand(q.shape[0], -1, -1, -1, -1)
        d = torch.nn.functional.grid_sample(vals, grid, mode="bilinear", padding_mode="border", align_corners=True)
        return d[:, 0, :, 0, 0] + outside


class SeenField:
    """Where a video's cameras saw (`reconstruction.seen_volume.seen_volume`), queried in a prepared
    surface's normalised coordinates: 1 where seen, 0 where never seen, trilinear in between; outside the
    volume's box 1 (its box covers the object with a margin, and the cameras see the space around it).

    `volume` (G, G, G) bool indexed [ix, iy, iz] over `box` = [lo, hi] in the video's world; `centroid`
    and `diameter`: the prepared surface's normalisation x = (X - centroid) / diameter."""

    def __init__(self, volume: np.ndarray, box: np.ndarray, centroid: np.ndarray, diameter: float, device=None):
        torch = _torch()
        box = np.asarray(box, np.float64)
        lo_n = (box[0] - centroid) / diameter
        hi_n = (box[1] - centroid) / diameter
        self.lo = torch.as_tensor(lo_n, dtype=torch.float32, device=device)
        self.hi = torch.as_tensor(hi_n, dtype=torch.float32, device=device)
        vol = np.asarray(volume, np.float32).transpose(2, 1, 0).copy()  # grid_sample: (D=z, H=y, W=x)
        self.values = torch.as_tensor(vol, device=device)[None, None]

    def __call__(self, q):
        """Seen-ness (H, N) in [0, 1] of query points q (H, N, 3), without gradient."""
        torch = _torch()
        with torch.no_grad():
            g = 2.0 * (q.detach() - self.lo) / (self.hi - self.lo) - 1.0
            outside = (g.abs() > 1.0).any(-1)
            vals = self.values.expand(q.shape[0], -1, -1, -1, -1)
            v = torch.nn.functional.grid_sample(
                vals, g[:, :, None, None, :], mode="bilinear", padding_mode="border", align_corners=True
            )[:, 0, :, 0, 0]
            return torch.where(outside, torch.ones_like(v), v)


# --------------------------------------------------------------------------------------------
# Alignment objective


@dataclass
class Objective:
    """The score of a similarity `ref_from_src` (both surfaces centred, unit diameter).

    total = (1 - w) * geo + w * app (w = `appearance_weight`, the paper's alpha), with
      geo: weighted bidirectional Chamfer distance, mean over src vertices of the distance from
           T(x_i) to the nearest ref vertex and over ref vertices of the distance to the nearest
           T(x_i), weighted by the vertices' geometric weights;
      app: the same two directions but to the FEATURE nearest neighbour: |T(x_i) - y_a(i)| and
           |y_j - T(x_b(j))|, weighted by the cycle-consistency weights (0 for unobserved vertices);
           with `app_cap` each distance is truncated at app_cap (a robust loss: a wrong
           correspondence costs a constant instead of pulling the pose towards it); `geo_cap` truncates
           the geometric distances the same way.
    With `seen_src`/`seen_ref` (`SeenField`s), a vertex carried to a place the other video never saw
    (inside or under its object, a side its cameras never faced) costs its geometric distance truncated
    at `unseen_cap`: the other video's missing surface there is no evidence against the placement, and
    the truncation still keeps a placement from hiding in unseen space.

    Attributes (torch tensors on one device):
        xs: (Vs, 3) source vertices; yr: (Vr, 3) reference vertices.
        a: (Vs,) long, feature NN in ref of each src vertex (-1 = unobserved); b: (Vr,) likewise.
        ws_geo, wr_geo: (Vs,), (Vr,) geometric weights; ws_app, wr_app: appearance weights.
        appearance_weight: the weight of the appearance term (the paper's alpha).
        field_src, field_ref: distance fields of xs and yr for `coarse` scoring.
    """

    xs: object
    yr: object
    a: object
    b: object
    ws_geo: object
    wr_geo: object
    ws_app: object
    wr_app: object
    appearance_weight: float
    field_src: DistanceField | None = None
    field_ref: DistanceField | None = None
    app_cap: float | None = None
    geo_cap: float | None = None
    seen_src: SeenField | None = None
    seen_ref: SeenField | None = None
    unseen_cap: float = 0.05
    _yr_tree: object = field(default=None, init=False, repr=False, compare=False)

    @staticmethod
    def transform(R, t, s, x):
        """s * R @ x + t for a batch of similarities: R (H, 3, 3), t (H, 3), s (H,), x (N, 3) -> (H, N, 3)."""
        return s[:, None, None] * (x[None] @ R.transpose(1, 2)) + t[:, None, :]

    @staticmethod
    def inverse_transform(R, t, s, y):
        """R^T (y - t) / s, the inverse of `transform`: reference points y (N, 3) in source coordinates."""
        return ((y[None] - t[:, None, :]) @ R) / s[:, None, None]

    def evaluate(self, R, t, s, coarse: bool = False, chunk: int | None = None):
        """(total, geo, app), each (H,), for H hypotheses R (H, 3, 3), t (H, 3), s (H,).

        coarse=True takes the Chamfer distances from the distance fields (approximate, O(H V));
        otherwise exact nearest neighbours (O(H Vs Vr), chunked over hypotheses).
        """
        torch = _torch()
        if chunk is None:
            # exact: about 2M distances (8 MB) per block
            chunk = 1024 if coarse else max(1, int(2e6 // max(1, len(self.xs) * len(self.yr))))
        totals, geos, apps = [], [], []
        for h0 in range(0, R.shape[0], chunk):
            sl = slice(h0, h0 + chunk)
            tot, geo, app = self._evaluate(R[sl], t[sl], s[sl], coarse)
            totals.append(tot)
            geos.append(geo)
            apps.append(app)
        return torch.cat(totals), torch.cat(geos), torch.cat(apps)

    def _evaluate(self, R, t, s, coarse):
        Tx = self.transform(R, t, s, self.xs)  # (H, Vs, 3)
        yr = self.yr
        if coarse:
            fwd = self.field_ref(Tx)
            # ref vertices taken into src coordinates: distance in ref units = s * src distance
            y_in_src = self.inverse_transform(R, t, s, yr)
            bwd = s[:, None] * self.field_src(y_in_src)
        elif Tx.requires_grad:
            # nearest neighbours chosen without autograd, distances of the chosen pairs with it:
            # the same (sub)gradient as through the min, without a dense (H, Vs, Vr) backward
            torch = _torch()
            with torch.no_grad():
                nn_f, nn_b = self._nearest(Tx.detach(), yr)  # (H, Vs), (H, Vr)
            fwd = (Tx - yr[nn_f]).square().sum(-1).clamp_min(1e-12).sqrt()
            bwd = (
                (yr[None] - torch.gather(Tx, 1, nn_b[..., None].expand(-1, -1, 3)))
                .square()
                .sum(-1)
                .clamp_min(1e-12)
                .sqrt()
            )
        else:
            d2 = _sqdist(Tx, yr[None].expand(Tx.shape[0], -1, -1))  # (H, Vs, Vr)
            fwd = d2.amin(2).clamp_min(1e-12).sqrt()
            bwd = d2.amin(1).clamp_min(1e-12).sqrt()
        if self.geo_cap is not None:  # a part the other video never saw costs at most geo_cap
            fwd, bwd = fwd.clamp(max=self.geo_cap), bwd.clamp(max=self.geo_cap)
        if self.seen_ref is not None:
            v = self.seen_ref(Tx)
            fwd = v * fwd + (1.0 - v) * fwd.clamp(max=self.unseen_cap)
        if self.seen_src is not None:
            v = self.seen_src(self.inverse_transform(R, t, s, yr))
            bwd = v * bwd + (1.0 - v) * bwd.clamp(max=self.unseen_cap)
        ws, wr = self.ws_geo, self.wr_geo
        geo = (fwd @ ws + bwd @ wr) / (ws.sum() + wr.sum()).clamp_min(1e-12)

        obs_s = self.a >= 0
        obs_r = self.b >= 0
        app_f = (Tx[:, obs_s] - yr[self.a[obs_s]][None]).norm(dim=-1)  # (H, n_obs_s)
        app_b = (yr[obs_r][None] - Tx[:, self.b[obs_r]]).norm(dim=-1)
        if self.app_cap is not None:
            app_f, app_b = app_f.clamp(max=self.app_cap), app_b.clamp(max=self.app_cap)
        wsa, wra = self.ws_app[obs_s], self.wr_app[obs_r]
        app = (app_f @ wsa + app_b @ wra) / (wsa.sum() + wra.sum()).clamp_min(1e-12)
        total = (1.0 - self.appearance_weight) * geo + self.appearance_weight * app
        return total, geo, app

    def _nearest(self, Tx, yr):
        """Nearest neighbours both ways, (H, Vs) indices into yr and (H, Vr) into each Tx[h].

        On the CPU by k-d trees (the reference's built once per objective): a dense (H, Vs, Vr) argmin
        was a quarter of an alignment's time, and the trees give the exact neighbours in float64 where
        the float32 expansion |p|^2 - 2pq + |q|^2 can swap two nearly equidistant ones."""
        torch = _torch()
        if Tx.device.type != "cpu":
            d2 = _sqdist(Tx, yr[None].expand(Tx.shape[0], -1, -1))
            return d2.argmin(2), d2.argmin(1)
        from scipy.spatial import cKDTree

        if self._yr_tree is None:
            self._yr_tree = cKDTree(yr.double().numpy())
        x = Tx.double().numpy()
        fwd = self._yr_tree.query(x.reshape(-1, 3))[1].reshape(x.shape[:2])
        y = self._yr_tree.data
        bwd = np.stack([cKDTree(x[h]).query(y)[1] for h in range(len(x))])
        return torch.from_numpy(fwd.astype(np.int64)), torch.from_numpy(bwd.astype(np.int64))

    def correspondence_residuals(self, R, t, s):
        """Distances (n_obs_s + n_obs_r,) of the feature correspondences' two ends under one
        similarity (R (3, 3), t (3,), s scalar tensors), src->ref then ref->src."""
        torch = _torch()
        Tx = self.transform(R[None], t[None], s.reshape(1), self.xs)[0]
        obs_s = self.a >= 0
        obs_r = self.b >= 0
        f = (Tx[obs_s] - self.yr[self.a[obs_s]]).norm(dim=-1)
        b = (self.yr[obs_r] - Tx[self.b[obs_r]]).norm(dim=-1)
        return torch.cat([f, b])


def _sqdist(p, q):
    """Squared distances (H, N, M) between batched point sets p (H, N, 3) and q (H, M, 3).

    In place on one (H, N, M) buffer (callers never differentiate through it), so the peak
    memory is one distance block."""
    d = p @ q.transpose(1, 2)
    d.mul_(-2.0).add_((p * p).sum(-1, keepdim=True)).add_((q * q).sum(-1)[:, None, :])
    return d.clamp_min_(0.0)
