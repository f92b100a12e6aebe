"""Cross-instance alignment: the similarity `ref_from_src` between two videos' featured surfaces.

Pipeline (paper "Alignment to Reference", after UOP3D):
1. centre each surface on its vertex centroid and scale it to unit diameter (max vertex distance);
2. features: at most `max_views` views per vertex, L2-normalised, projected on the reference's PCA
   basis; vertex-to-vertex symmetric set-to-set NN distance (`distances.set_distance`);
3. feature NN both ways and cycle-consistency weights (`correspondences`);
4. RANSAC: `n_hypotheses` Umeyama similarities of 4 correspondences sampled by cycle consistency
   (plus the 24 principal-axes alignments, so geometric alternatives are always considered),
   scored with distance fields (Chamfer by grid lookup), the best `rescore_top` re-scored exactly;
5. Adam refinement from the `top_k` best hypotheses that differ by >= `distinct_deg`;
6. confidence from the final score terms, inliers, cycle consistency and the margin to the best
   different rotation.

Every failure (too few vertices, no observed features, NaN, collinear vertices, no valid
hypothesis) is an `Alignment` with ok=False and a reason, never an exception that stops a batch.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from every9d.alignment.confidence import CONFIDENCE_FEATURES, confidence_from_features
from every9d.alignment.config import AlignConfig
from every9d.alignment.correspondences import correspondences, cycle_weights
from every9d.alignment.distances import (
    DistanceField,
    FeatureBasis,
    Objective,
    SeenField,
    _torch,
    comparable_features,
    fit_basis,
    set_distance,
    subsample_views,
)
from every9d.alignment.ransac import axis_hypotheses, distinct_top, rotation_angles, sample_hypotheses
from every9d.alignment.refine import refine
from every9d.features.featured_surface import FeaturedSurface
from every9d.geometry import Similarity, project_to_rotation, world_frame


class AlignmentFailure(Exception):
    """Internal: a pair that cannot be aligned; becomes `Alignment(ok=False, reason=...)`."""


# the objective's terms and the statistics of a finished alignment (`Alignment.scores`, its file form)
SCORE_TERMS = ("total", "geo", "app", "inlier_fraction", "cycle_fraction", "mean_cycle_weight", "margin")


@dataclass
class Alignment:
    """Result of aligning a source surface to a reference surface.

    Attributes:
        ok: False when the pair could not be aligned (then `reason` says why and the numbers are NaN).
        reason: "" when ok.
        src_id, ref_id: the surfaces' video ids.
        ref_from_src: `Similarity` world:<ref>_from_world:<src> (`every9d.geometry.frame_names`) mapping
            the source's world coordinates to the reference's; None when not ok.
        total, geo, app: final objective terms, in units of the reference diameter.
        inlier_fraction: share of feature correspondences within `inlier_threshold` after alignment.
        cycle_fraction: share of observed vertices whose feature cycle closes within `cycle_threshold`.
        mean_cycle_weight: mean cycle-consistency weight of the observed vertices (both surfaces).
        margin: objective gap to the best hypothesis >= `distinct_deg` away in rotation (clipped).
        shape_similarity: cosine of the two surfaces' shape descriptors (`features.shape`; 1 = the
            same distributions of distances, angles and extents, i.e. the same kind of shape).
        n_hypotheses: valid RANSAC hypotheses (of `n_hypotheses` drawn).
        confidence: probability-like score in [0, 1] that the alignment is right.
        timings: seconds per step (prepare, features, ransac, refine, total).
        channels: the surfaces' channel set it was aligned on (`AlignConfig.pooled_choice`: "plain" or
            "pooled"); "" = all of them.
        alternative: with `pooled_choice`, the other channel set's `ref_from_src` (None otherwise, or
            where that one failed).
    """

    ok: bool
    reason: str = ""
    src_id: str = ""
    ref_id: str = ""
    ref_from_src: Similarity | None = None
    total: float = math.nan
    geo: float = math.nan
    app: float = math.nan
    inlier_fraction: float = math.nan
    cycle_fraction: float = math.nan
    mean_cycle_weight: float = math.nan
    margin: float = math.nan
    shape_similarity: float = math.nan
    n_hypotheses: int = 0
    confidence: float = 0.0
    timings: dict = field(default_factory=dict)
    channels: str = ""
    alternative: Similarity | None = None

    def confidence_features(self) -> np.ndarray:
        """The features of `CONFIDENCE_FEATURES`, in that order (for calibration)."""
        return np.array([getattr(self, name) for name in CONFIDENCE_FEATURES], dtype=np.float64)

    def scores(self) -> dict:
        """The finite score terms by name (what the workspace records next to the confidence)."""
        keys = (*SCORE_TERMS, "n_hypotheses")
        return {k: float(getattr(self, k)) for k in keys if np.isfinite(getattr(self, k))}

    def to_dict(self) -> dict:
        keys = ("ok", "reason", "src_id", "ref_id", *SCORE_TERMS, "shape_similarity", "n_hypotheses", "confidence")
        d = {k: getattr(self, k) for k in keys}
        d["ref_from_src"] = None if self.ref_from_src is None else self.ref_from_src.to_dict()
        d["timings"] = dict(self.timings)
        if self.channels:  # absent in pair files written before `pooled_choice`
            d["channels"] = self.channels
            d["alternative"] = None if self.alternative is None else self.alternative.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> Alignment:
        """The inverse of `to_dict` (exact: JSON keeps every float's digits, NaN included)."""
        return cls(
            ok=bool(d["ok"]),
            reason=str(d["reason"]),
            src_id=str(d["src_id"]),
            ref_id=str(d["ref_id"]),
            ref_from_src=None if d["ref_from_src"] is None else Similarity.from_dict(d["ref_from_src"]),
            **{k: float(d[k]) for k in (*SCORE_TERMS, "shape_similarity", "confidence")},
            n_hypotheses=int(d["n_hypotheses"]),
            timings={str(k): float(v) for k, v in dict(d["timings"]).items()},
            channels=str(d.get("channels", "")),
            alternative=None if d.get("alternative") is None else Similarity.from_dict(d["alternative"]),
        )


@dataclass
class PreparedSurface:
    """A surface ready for alignment (torch tensors on the config's device).

    centroid (3,) and diameter (float) map world to normalised coordinates x = (X - centroid) / diameter;
    points (V, 3) normalised; feats (V, K', d) mapped features; valid (V, K') bool; field: the
    distance field of `points` for coarse hypothesis scoring; shape: the surface's rotation-invariant
    shape descriptor (`features.shape`), for the confidence.
    """

    video_id: str
    centroid: np.ndarray
    diameter: float
    points: object
    feats: object
    valid: object
    feature_dim: int
    n_observed: int
    field: DistanceField
    shape: np.ndarray | None = None
    meta: dict | None = None
    seen: SeenField | None = None


@dataclass
class PreparedReference:
    """The reference's precomputation, reused by every source of `align_many`."""

    surface: PreparedSurface
    basis: FeatureBasis


def _check_surface(surface: FeaturedSurface, role: str, config: AlignConfig) -> None:
    name = f"{role} {surface.video_id!r}"
    V = np.asarray(surface.vertices, dtype=np.float64)
    if len(V) < config.min_vertices:
        raise AlignmentFailure(f"{name}: too few vertices ({len(V)} < min_vertices={config.min_vertices})")
    if not np.all(np.isfinite(V)):
        raise AlignmentFailure(f"{name}: vertices contain NaN/inf ({int((~np.isfinite(V).all(1)).sum())} of {len(V)})")
    valid = np.asarray(surface.valid, dtype=bool)
    n_obs = int(valid.any(1).sum())
    if n_obs == 0:
        raise AlignmentFailure(f"{name}: no observed features (valid is all False)")
    if n_obs < config.min_vertices:
        raise AlignmentFailure(f"{name}: too few observed vertices ({n_obs} < min_vertices={config.min_vertices})")
    try:
        feats = comparable_features(surface)
    except ValueError as exc:
        raise AlignmentFailure(str(exc)) from exc
    if not np.all(np.isfinite(feats[valid])):
        raise AlignmentFailure(f"{name}: features contain NaN/inf")
    sv = np.linalg.svd(V - V.mean(0), compute_uv=False)
    if sv[0] <= 1e-12:
        raise AlignmentFailure(f"{name}: degenerate, all vertices coincide")
    if sv[1] <= 1e-6 * sv[0]:
        raise AlignmentFailure(f"{name}: degenerate, all vertices are collinear")


def _diameter(points) -> float:
    torch = _torch()
    d = torch.cdist(points, points)
    return float(d.max())


def prepare_surface(
    surface: FeaturedSurface, config: AlignConfig, basis: FeatureBasis, role: str = "surface"
) -> PreparedSurface:
    """Validate, normalise and map the features of one surface (raises AlignmentFailure)."""
    torch = _torch()
    _check_surface(surface, role, config)
    raw = comparable_features(surface)
    if raw.shape[2] != basis.in_dim:
        raise AlignmentFailure(
            f"{role} {surface.video_id!r}: feature dimension {raw.shape[2]} differs from the reference's {basis.in_dim}"
        )
    dev = torch.device(config.device)
    V = np.asarray(surface.vertices, dtype=np.float64)
    centroid, diameter, pts, dfield, shape = _geometry(surface, V, config, dev)
    f, keep = subsample_views(raw, np.asarray(surface.valid), config.max_views)
    f = basis.apply(f)
    f[~keep] = 0.0
    return PreparedSurface(
        video_id=surface.video_id,
        centroid=centroid,
        diameter=diameter,
        points=pts,
        feats=torch.as_tensor(f, device=dev),
        valid=torch.as_tensor(keep, device=dev),
        feature_dim=raw.shape[2],
        n_observed=int(keep.any(1).sum()),
        field=dfield,
        shape=shape,
        meta=surface.meta,
        seen=None
        if surface.seen is None
        else SeenField(surface.seen, surface.seen_box, centroid, diameter, device=dev),
    )


# What `prepare_surface` computes from a surface's geometry alone (normalisation, distance field, shape
# descriptor), kept for the surfaces alive in this process: the cycle checks and the reference choice align
# one surface to several partners, and the field alone was ~8 % of an alignment. Keyed by the object and a
# digest of its vertices (a surface changed in place is recomputed); an entry goes with its surface.
_GEOMETRY: dict[int, tuple] = {}


def _geometry(surface: FeaturedSurface, V: np.ndarray, config: AlignConfig, dev):
    import hashlib
    import weakref

    torch = _torch()
    key = (hashlib.blake2b(V.tobytes(), digest_size=16).digest(), config.field_resolution, str(dev))
    hit = _GEOMETRY.get(id(surface))
    if hit is not None and hit[0]() is surface and hit[1] == key:
        return hit[2]
    centroid = V.mean(0)
    pts = torch.as_tensor((V - centroid), dtype=torch.float32, device=dev)
    diameter = _diameter(pts)
    pts = pts / diameter
    out = (centroid, diameter, pts, DistanceField(pts, config.field_resolution), _shape(surface))
    try:
        ref = weakref.ref(surface)
    except TypeError:  # an object without weak references is not cached
        return out
    _GEOMETRY[id(surface)] = (ref, key, out)
    weakref.finalize(surface, _GEOMETRY.pop, id(surface), None)
    return out


def _shape(surface: FeaturedSurface) -> np.ndarray:
    from every9d.features.shape import shape_descriptor

    faces = np.asarray(surface.faces, dtype=np.int64)
    return shape_descriptor(np.asarray(surface.vertices, dtype=np.float64), faces if len(faces) else None)


def prepare_reference(ref: FeaturedSurface, config: AlignConfig) -> PreparedReference:
    """Feature basis (normalisation + PCA of the reference's views) and the prepared reference."""
    _check_surface(ref, "reference", config)
    f, keep = subsample_views(comparable_features(ref), np.asarray(ref.valid), config.max_views)
    basis = fit_basis(f, keep, config.pca_dim, config.normalize_features)
    return PreparedReference(prepare_surface(ref, config, basis, role="reference"), basis)


def _world_similarity(R, t, s, src: PreparedSurface, ref: PreparedSurface) -> Similarity:
    """Normalised y = s R x + t to world: Y = d_r (s R (X - c_s) / d_s + t) + c_r."""
    R = project_to_rotation(R.detach().cpu().double().numpy())  # float32 round-off
    s = float(s)
    t = t.detach().cpu().double().numpy()
    scale = ref.diameter * s / src.diameter
    tw = ref.diameter * t + ref.centroid - scale * (R @ src.centroid)
    return Similarity(R=R, t=tw, scale=scale, dst=world_frame(ref.video_id), src=world_frame(src.video_id))


@dataclass
class PairObjective:
    """What scores one pair: the objective, the feature correspondences, which vertices have
    observations (`obs_s`, `obs_r`) and the mean cycle weight of the observed ones."""

    objective: Objective
    corr: object
    obs_s: object
    obs_r: object
    mean_w: float


def pair_objective(src: PreparedSurface, ref: PreparedSurface, config: AlignConfig) -> PairObjective:
    """The objective of a prepared pair (feature distances, correspondences, cycle weights)."""
    torch = _torch()
    with torch.no_grad():
        dist = set_distance(src.feats, src.valid, ref.feats, ref.valid, config.chunk_rows)
        corr = correspondences(dist, src.points, ref.points)
        del dist
    obs_s, obs_r = corr.a >= 0, corr.b >= 0
    if config.use_cycle_weights:
        ws = cycle_weights(corr.c_src, config.tau)
        wr = cycle_weights(corr.c_ref, config.tau)
    else:
        ws, wr = obs_s.float(), obs_r.float()
    mean_w = float(torch.cat([ws[obs_s], wr[obs_r]]).mean())
    # unobserved vertices count for geometry with `unobserved_weight` times the typical observed weight
    u = float(config.unobserved_weight)
    ws_geo = torch.where(obs_s, ws, u * float(ws[obs_s].mean()))
    wr_geo = torch.where(obs_r, wr, u * float(wr[obs_r].mean()))
    objective = Objective(
        src.points,
        ref.points,
        corr.a,
        corr.b,
        ws_geo,
        wr_geo,
        ws,
        wr,
        config.appearance_weight_for(ref.meta),
        src.field,
        ref.field,
        app_cap=config.app_cap,
        geo_cap=config.geo_cap,
        seen_src=src.seen if config.visibility else None,
        seen_ref=ref.seen if config.visibility else None,
        unseen_cap=config.unseen_cap,
    )
    return PairObjective(objective, corr, obs_s, obs_r, mean_w)


def align_prepared(src: PreparedSurface, ref: PreparedSurface, config: AlignConfig) -> Alignment:
    """Align a prepared source to a prepared reference (raises AlignmentFailure)."""
    torch = _torch()
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    dev = torch.device(config.device)
    gen = torch.Generator(device=dev)
    gen.manual_seed(int(config.seed))

    pair = pair_objective(src, ref, config)
    objective, corr, obs_s, obs_r, mean_w = pair.objective, pair.corr, pair.obs_s, pair.obs_r, pair.mean_w
    timings["features"] = time.perf_counter() - t0
    t1 = time.perf_counter()

    with torch.no_grad():
        hyp = sample_hypotheses(
            src.points,
            ref.points,
            corr,
            config.sample_tau,
            config.n_hypotheses,
            config.sample_size,
            config.max_scale_ratio,
            gen,
        )
        if hyp is None or len(hyp[0]) == 0:
            raise AlignmentFailure("no valid RANSAC hypothesis (degenerate or inconsistent correspondences)")
        R, t, s = hyp
        if config.axis_hypotheses:
            Ra, ta, sa = axis_hypotheses(src.points, ref.points)
            R, t, s = torch.cat([R, Ra]), torch.cat([t, ta]), torch.cat([s, sa])
        coarse = objective.evaluate(R, t, s, coarse=True)[0]
        top = torch.argsort(coarse)[: config.rescore_top]
        R, t, s = R[top], t[top], s[top]
        full = objective.evaluate(R, t, s)[0]
        starts = distinct_top(R, full, config.top_k, config.distinct_deg)
    timings["ransac"] = time.perf_counter() - t1

    t2 = time.perf_counter()
    Rr, tr, sr, tot = refine(objective, R[starts], t[starts], s[starts], config.refine_steps, config.lr)
    timings["refine"] = time.perf_counter() - t2

    with torch.no_grad():
        i = int(torch.argmin(tot))
        Rb, tb, sb = Rr[i], tr[i], sr[i]
        total, geo, app = (float(v[0]) for v in objective.evaluate(Rb[None], tb[None], sb[None]))
        # margin: best objective among hypotheses (refined or not) of a clearly different rotation
        cand_R = torch.cat([Rr, R])
        cand_tot = torch.cat([tot, full])
        far = rotation_angles(cand_R, Rb[None]) >= math.radians(config.distinct_deg)
        margin = float(cand_tot[far].min()) - total if bool(far.any()) else config.margin_cap
        margin = float(np.clip(margin, 0.0, config.margin_cap))
        res = objective.correspondence_residuals(Rb, tb, sb)
        inlier_fraction = float((res < config.inlier_threshold).float().mean())
        c_all = torch.cat([corr.c_src[obs_s], corr.c_ref[obs_r]])
        cycle_fraction = float((c_all < config.cycle_threshold).float().mean())

    alignment = Alignment(
        ok=True,
        src_id=src.video_id,
        ref_id=ref.video_id,
        ref_from_src=_world_similarity(Rb, tb, sb, src, ref),
        total=total,
        geo=geo,
        app=app,
        inlier_fraction=inlier_fraction,
        cycle_fraction=cycle_fraction,
        mean_cycle_weight=mean_w,
        margin=margin,
        shape_similarity=float(np.dot(src.shape, ref.shape))
        if src.shape is not None and ref.shape is not None
        else math.nan,
        n_hypotheses=int(len(hyp[0])),
    )
    alignment.confidence = float(confidence_from_features(alignment.confidence_features(), config.confidence_weights))
    timings["total"] = time.perf_counter() - t0
    alignment.timings = timings
    return alignment


@dataclass(frozen=True)
class Placement:
    """A placement scored by a pair's objective: `ref_from_src` and its objective terms (lower is better)."""

    ref_from_src: Similarity
    total: float
    geo: float
    app: float


def place_rotations(
    src: FeaturedSurface, ref: FeaturedSurface, rotations, config: AlignConfig | None = None
) -> list[Placement]:
    """Score given rotations of `ref_from_src` by the objective `align` minimises: each starts with the
    surfaces' centroids and diameters matched and is refined (`refine_steps`) around that rotation. For
    asking how a rotation the search did not choose compares (the truth in a benchmark, a TOP-reversed
    alternative) under the same score. Raises AlignmentFailure where `align` would fail."""
    torch = _torch()
    config = config or AlignConfig()
    prepared_ref = prepare_reference(ref, config)
    p_src = prepare_surface(src, config, prepared_ref.basis, role="source")
    p_ref = prepared_ref.surface
    objective = pair_objective(p_src, p_ref, config).objective
    dev = torch.device(config.device)
    R0 = torch.as_tensor(np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3), dtype=torch.float32, device=dev)
    k = R0.shape[0]
    t0, s0 = torch.zeros(k, 3, device=dev), torch.ones(k, device=dev)
    Rr, tr, sr, _ = refine(objective, R0, t0, s0, config.refine_steps, config.lr)
    out = []
    with torch.no_grad():
        for i in range(k):
            total, geo, app = (float(v[0]) for v in objective.evaluate(Rr[i][None], tr[i][None], sr[i][None]))
            out.append(Placement(_world_similarity(Rr[i], tr[i], sr[i], p_src, p_ref), total, geo, app))
    return out


# the two half turns that reverse an object's TOP: about its LEFT (x) and about its BACK (y) axis
TOP_REVERSING = (np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]))


def top_reversed(
    src: FeaturedSurface,
    ref: FeaturedSurface,
    ref_from_src: Similarity,
    ref_R_obj: np.ndarray,
    config: AlignConfig | None = None,
) -> Placement:
    """The second opinion for an alignment whose propagated pose may have its TOP reversed (the
    ends of a can, a carton or a bottle look alike): the chosen rotation followed by a half turn about
    the reference object's LEFT or BACK axis, each refined by the pair's objective
    (`place_rotations`), the better of the two. `ref_R_obj`: the rotation of the reference's
    annotation, world:<ref>_from_obj. A pose P = world:<src>_from_obj propagated through `ref_from_src`
    becomes P F for the flip F, i.e. ref_from_src's rotation A becomes (Q F Q^T) A, Q = `ref_R_obj`."""
    Q = np.asarray(ref_R_obj, dtype=np.float64)
    A = np.asarray(ref_from_src.R, dtype=np.float64)
    candidates = [Q @ F @ Q.T @ A for F in TOP_REVERSING]
    placed = place_rotations(src, ref, candidates, config)
    return min(placed, key=lambda p: p.total)


@dataclass(frozen=True)
class SecondPlacement:
    """What the verification page offers beside an alignment: `kind` ("other channels": the other
    channel set's alignment, `AlignConfig.pooled_choice`; "top reversed": `top_reversed`),
    `ref_from_src`, and its objective (NaN for the other channel set's, scored by other features)."""

    kind: str
    ref_from_src: Similarity
    total: float


def second_placement(
    src: FeaturedSurface,
    ref: FeaturedSurface,
    alignment: Alignment,
    ref_R_obj: np.ndarray,
    config: AlignConfig,
    group=None,
    distinct_deg: float = 30.0,
    reversal: Placement | None = None,
) -> SecondPlacement:
    """The second opinion of an alignment: the other channel set's placement where the pose it propagates
    differs from the chosen one's by more than `distinct_deg` (`Alignment.alternative`; symmetry-aware
    under `group`, an `orientation.symmetry.SymmetryGroup` of the video's category, so a bottle turned
    about its axis is not offered), else the TOP reversal on the chosen channel set (`reversal` where the
    caller has it already, `reversal_of`; raises AlignmentFailure where it cannot be placed)."""
    if alignment.ref_from_src is None:
        raise AlignmentFailure("no placement to give a second opinion on")
    alt = alignment.alternative
    if alt is not None:
        Q = np.asarray(ref_R_obj, dtype=np.float64)
        P, P_alt = np.asarray(alignment.ref_from_src.R).T @ Q, np.asarray(alt.R).T @ Q  # world:<src>_from_obj
        if group is not None:
            apart = math.degrees(float(group.error(P, P_alt)))
        else:
            c = (np.trace(P.T @ P_alt) - 1.0) / 2.0
            apart = math.degrees(math.acos(float(np.clip(c, -1.0, 1.0))))
        if apart > distinct_deg:
            return SecondPlacement("other channels", alt, math.nan)
    placed = reversal if reversal is not None else reversal_of(src, ref, alignment, ref_R_obj, config)
    return SecondPlacement("top reversed", placed.ref_from_src, placed.total)


def reversal_of(
    src: FeaturedSurface, ref: FeaturedSurface, alignment: Alignment, ref_R_obj: np.ndarray, config: AlignConfig
) -> Placement:
    """`top_reversed` of an alignment on the channel set it was made with (raises AlignmentFailure)."""
    if alignment.ref_from_src is None:
        raise AlignmentFailure("no placement to reverse")
    view = alignment.channels
    return top_reversed(channel_view(src, view), channel_view(ref, view), alignment.ref_from_src, ref_R_obj, config)


def _failed(reason: str, src_id: str, ref_id: str, t0: float) -> Alignment:
    return Alignment(ok=False, reason=reason, src_id=src_id, ref_id=ref_id, timings={"total": time.perf_counter() - t0})


def align(src: FeaturedSurface, ref: FeaturedSurface, config: AlignConfig | None = None) -> Alignment:
    """Estimate `ref_from_src` (src world -> ref world) between two featured surfaces.

    Returns an `Alignment`; ok=False with a reason for inputs that cannot be aligned.
    """
    return align_many([src], ref, config)[0]


CHANNEL_SETS = ("plain", "pooled")


def channel_view(surface: FeaturedSurface, name: str) -> FeaturedSurface:
    """`surface` with only its channel set `name` (meta "channels": {name: [lo, hi]}); `surface` itself
    where it has no such set ("" = all channels)."""
    from dataclasses import replace

    span = ((surface.meta or {}).get("channels") or {}).get(name)
    if not name or span is None:
        return surface
    lo, hi = int(span[0]), int(span[1])
    return replace(surface, features=np.asarray(surface.features)[..., lo:hi])


def _has_channel_sets(surface) -> bool:
    return all(n in ((getattr(surface, "meta", None) or {}).get("channels") or {}) for n in CHANNEL_SETS)


def _up(surface) -> np.ndarray | None:
    u = (getattr(surface, "meta", None) or {}).get("up")
    return None if u is None else np.asarray(u, dtype=np.float64)


def choose_by_channels(
    by_set: dict[str, Alignment],
    up_src: np.ndarray | None = None,
    up_ref: np.ndarray | None = None,
    same_pose_deg: float | None = None,
) -> Alignment:
    """`AlignConfig.pooled_choice`: of one pair's alignments on each channel set, the one with the higher
    inlier fraction (ties: the first set), the other's placement as its alternative. With both videos'
    up (`up_src`, `up_ref`, world:<src> and world:<ref>) and `same_pose_deg` ("up-gated"), the plain
    one is kept wherever the pooled one carries the source's up within `same_pose_deg` of the reference's."""
    ok = {n: a for n, a in by_set.items() if a.ok}
    if not ok:
        return next(iter(by_set.values()))
    name = max(ok, key=lambda n: (ok[n].inlier_fraction, -CHANNEL_SETS.index(n)))
    pooled = ok.get("pooled")
    if (
        name == "pooled"
        and "plain" in ok
        and pooled is not None
        and pooled.ref_from_src is not None
        and same_pose_deg is not None
        and up_src is not None
        and up_ref is not None
    ):
        carried = np.asarray(pooled.ref_from_src.R) @ up_src
        c = float(np.clip(carried @ up_ref / max(np.linalg.norm(carried) * np.linalg.norm(up_ref), 1e-12), -1, 1))
        if math.degrees(math.acos(c)) < same_pose_deg:
            name = "plain"
    best = ok[name]
    other = next((a for n, a in ok.items() if n != name), None)
    best.channels = name
    best.alternative = None if other is None else other.ref_from_src
    return best


def align_many(srcs, ref: FeaturedSurface, config: AlignConfig | None = None) -> list[Alignment]:
    """Align every source surface to one reference, reusing the reference's precomputation
    (feature basis, normalised vertices and features, diameter). A failing item (bad input or an
    unexpected error) becomes ok=False with its reason; the batch always completes. With
    `config.pooled_choice` and surfaces carrying both channel sets, each set is aligned alone and
    `choose_by_channels` keeps one."""
    config = config or AlignConfig()
    srcs = list(srcs)
    if config.pooled_choice != "off" and _has_channel_sets(ref) and srcs and all(_has_channel_sets(s) for s in srcs):
        runs = {n: _align_many([channel_view(s, n) for s in srcs], channel_view(ref, n), config) for n in CHANNEL_SETS}
        gate = config.same_pose_deg if config.pooled_choice == "up-gated" else None
        return [
            choose_by_channels({n: runs[n][i] for n in CHANNEL_SETS}, _up(s), _up(ref), gate)
            for i, s in enumerate(srcs)
        ]
    return _align_many(srcs, ref, config)


def _align_many(srcs: list, ref: FeaturedSurface, config: AlignConfig) -> list[Alignment]:
    t0 = time.perf_counter()
    try:
        prepared_ref = prepare_reference(ref, config)
    except AlignmentFailure as exc:
        return [_failed(str(exc), getattr(s, "video_id", ""), ref.video_id, t0) for s in srcs]
    t_ref = time.perf_counter() - t0
    out = []
    for src in srcs:
        t1 = time.perf_counter()
        sid = getattr(src, "video_id", "")
        try:
            p = prepare_surface(src, config, prepared_ref.basis, role="source")
            t_prep = time.perf_counter() - t1
            a = align_prepared(p, prepared_ref.surface, config)
            a.timings["prepare"] = t_prep
            a.timings["prepare_reference"] = t_ref
            a.timings["total"] = time.perf_counter() - t1
        except AlignmentFailure as exc:
            a = _failed(str(exc), sid, ref.video_id, t1)
        except Exception as exc:  # never let one bad item stop a batch; keep the reason
            a = _failed(f"unexpected {type(exc).__name__}: {exc}", sid, ref.video_id, t1)
        out.append(a)
    return out
