"""Configuration of cross-instance alignment (every constant of the method is a field here)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from every9d.choices import check_literals
from every9d.errors import InputError

# Logistic confidence model, fitted on the demo world of seed 0 (see `every9d.alignment.confidence`):
# bias then one weight per entry of CONFIDENCE_FEATURES. AUROC on pairs it was not fitted on: benchmarks/RESULTS.md.
DEFAULT_CONFIDENCE_WEIGHTS = (-17.266, -16.809, -0.349, -4.416, 22.263, -0.445, 19.807, 2.903)

# The confidence of a propagated pose (`confidence.POSE_CONFIDENCE_FEATURES`: the pair's seven and how much
# worse its TOP reversal scores), fitted on mixed poses: 150 pairs of five categories of real meshes
# (benchmarks/real_meshes.py, seed 300) and 184 of the demo world of seed 0, each set weighing the same.
# Chosen and judged by a rule written first: AUROC on heldout-dev 0.713 -> 0.791, benchmarks/RESULTS.md.
DEFAULT_POSE_CONFIDENCE_WEIGHTS = (-6.3218, -84.5461, 3.2812, -5.7802, 20.1312, 4.2674, 9.6973, 1.642, 52.0826)

# The appearance weight when AlignConfig.appearance_weight is None, by the surfaces' feature backend. The paper's 0.2 is for
# DINO features, whose feature nearest neighbours are mostly right; with the offline
# efficientnet-lite0 features the appearance distances are ~0.3 diameters even at the right pose,
# and at 0.2 their sum moves more between hypotheses than the geometric term (the chosen flips
# of benchmarks/RESULTS.md, "Within-category failures"): 0.1 measured better on the demo world
# and on the held-out one. Backends not listed get the paper's value.
PAPER_APPEARANCE_WEIGHT = 0.2  # the paper's alpha
APPEARANCE_WEIGHT_BY_BACKEND = {"efficientnet-lite0": 0.1}


@dataclass(frozen=True)
class AlignConfig:
    """How `align(src, ref, config)` estimates `ref_from_src`.

    All distances are in units of the surfaces' diameters (each surface is centred and scaled to
    unit diameter before RANSAC), so the thresholds are unit-free.

    Features:
        max_views: at most this many views per vertex enter the set-to-set distance (spread evenly
            over the vertex's valid views); the cost of the distance grows with its square.
        pca_dim: project features onto the reference's first `pca_dim` principal components
            (0 = keep the raw dimension).
        normalize_features: L2-normalise every view feature before PCA (scale-free distances).
        chunk_rows: source vertices per block of the vertex-to-vertex distance (bounds memory).
    Correspondences:
        tau: temperature of the cycle-consistency weight w = exp(-c / tau), c = cycle distance /
            diameter (UOP3D: 0.9).
        sample_tau: temperature of the RANSAC sampling probability exp(-c / sample_tau); sharper
            than `tau` so that cycle-consistent correspondences are drawn far more often.
        use_cycle_weights: False weights every correspondence 1 (ablation).
    RANSAC:
        n_hypotheses: similarity hypotheses drawn (UOP3D: 1000).
        sample_size: correspondences per hypothesis (4).
        max_scale_ratio: hypotheses whose (diameter-normalised) scale is outside
            [1 / max_scale_ratio, max_scale_ratio] are discarded.
        axis_hypotheses: also score the 24 rotations mapping the principal axes of src onto
            those of ref (geometric alternatives that feature correspondences may never propose).
        field_resolution: nodes per axis of the distance fields that score every hypothesis
            (Chamfer terms by trilinear lookup instead of nearest-neighbour search).
        rescore_top: best coarse hypotheses re-scored with exact nearest neighbours.
    Objective:
        appearance_weight: the paper's alpha, the weight of the appearance term, total = (1 - w) * geo +
            w * app; None (the default) = by the reference surface's feature backend
            (`APPEARANCE_WEIGHT_BY_BACKEND`, else the paper's 0.2). Called `alpha` before schema 7 of
            the workspace (`pipeline.config.RENAMED`; not the alpha shape's `surface.alpha`).
        app_cap: truncate every appearance distance at this many diameters (None = plain mean).
        geo_cap: truncate every geometric (Chamfer) distance at this many diameters (None = plain mean):
            a part of one surface the other video never observed then costs a constant.
        unobserved_weight: the geometric weight of a vertex no view observed (an alpha-shape cap over a
            side the camera orbit never saw), relative to the mean weight of the observed ones. 1 (the
            default) counts the whole closed surface; 0 scores only what each video observed.
        visibility: score with where each video's cameras saw (the surfaces' seen volumes,
            `reconstruction.seen_volume`): a vertex carried to a place the other video never saw costs its
            geometric distance truncated at `unseen_cap`. Surfaces without a seen volume are scored as
            if everything was seen.
        unseen_cap: that truncation, in diameters.
    Verification:
        second_opinion: the align stage also places each video with its TOP reversed (`top_reversed`,
            refined) and the verification page offers that pose beside the shown one (one key takes
            it). Changes no alignment, so it is in no pair's key. The reversal is placed whether or not it
            is offered, since the pose confidence reads its gap (`pose_confidence_weights`).
        pooled_choice: where both surfaces carry plain and rotation-pooled channels
            (`features.rotation_keep_plain`, meta "channels"), align with each set alone and keep one;
            the other one's placement is kept as its alternative (the second opinion where it differs).
            "inliers": the one with the higher inlier fraction. "up-gated": the same, except where the
            pooled alignment carries the source's up (meta "up", `geometry.camera.world_up`) within
            `same_pose_deg` of the reference's: it then claims both videos show the object in the same
            pose, where the plain channels' in-plane cue is right, and the plain one is kept. "off": all
            channels together. Surfaces without the two sets are aligned on all their channels. Costs two
            alignments per pair. Measured in benchmarks/RESULTS.md ("Both channel sets"): real meshes in
            any pose 83.3 -> 90.0 %; not the default, since the held-out procedural world loses 1.8 points.
        same_pose_deg: that angle, in degrees.
    Refinement:
        refine_steps: Adam steps on (axis-angle rotation, translation, log-scale) (UOP3D: 20 of SGD).
        lr: Adam learning rate (diameter units / radians per step).
        top_k: refinement restarts from the best hypotheses that are pairwise at least
            `distinct_deg` apart in rotation.
        distinct_deg: two rotations closer than this are "the same hypothesis" (restarts, margin).
    Confidence:
        inlier_threshold: a feature correspondence is an inlier when its two ends are this close
            after the alignment.
        cycle_threshold: a vertex is cycle-consistent when its cycle distance is below this.
        margin_cap: the margin feature is clipped to [0, margin_cap] (also its value when no
            hypothesis differs by `distinct_deg` from the best).
        confidence_weights: logistic model (bias, weights) over the confidence features: the pair's
            confidence (`Alignment.confidence`; it picks among candidate references).
        pose_confidence_weights: logistic model (bias, weights) over POSE_CONFIDENCE_FEATURES: the
            confidence of a propagated pose (`AlignResult.confidence`: the queue, the audit, the cycle
            checks). It adds the TOP reversal's gap, which needs the reference's annotation. Not in the
            pairs' keys (a pair does not depend on it); the align artifacts name it.
    Validation:
        min_vertices: fewer vertices (or observed vertices) than this on either side -> ok=False.
    Execution:
        device: torch device string ("cpu", "cuda", ...); does not change results, so it is left
            out of the cache key.
        pair_cache: keep each pair's alignment as a file beside the source's artifacts and read it back
            instead of aligning the pair again (`pipeline.tasks.PairCache`); False is
            `benchmarks/bench_pair_cache.py`'s baseline. Does not change results, so not in any key.
        seed: seeds the RANSAC draws (results are deterministic for a given seed and device).
    """

    max_views: int = 8
    pca_dim: int = 32
    normalize_features: bool = True
    chunk_rows: int = 64
    tau: float = 0.9
    sample_tau: float = 0.05
    use_cycle_weights: bool = True
    n_hypotheses: int = 1000
    sample_size: int = 4
    max_scale_ratio: float = 3.0
    axis_hypotheses: bool = True
    field_resolution: int = 40
    rescore_top: int = 16
    appearance_weight: float | None = None
    app_cap: float | None = None
    geo_cap: float | None = field(default=None, metadata={"omit_default": True})
    unobserved_weight: float = field(default=1.0, metadata={"omit_default": True})
    visibility: bool = field(default=False, metadata={"omit_default": True})
    unseen_cap: float = field(default=0.05, metadata={"omit_default": True})
    second_opinion: bool = field(default=True, metadata={"omit_default": True})
    pooled_choice: Literal["off", "inliers", "up-gated"] = field(default="off", metadata={"omit_default": True})
    same_pose_deg: float = field(default=30.0, metadata={"omit_default": True})
    refine_steps: int = 40
    lr: float = 0.01
    top_k: int = 3
    distinct_deg: float = 30.0
    inlier_threshold: float = 0.05
    cycle_threshold: float = 0.05
    margin_cap: float = 0.1
    confidence_weights: tuple = DEFAULT_CONFIDENCE_WEIGHTS
    pose_confidence_weights: tuple = field(default=DEFAULT_POSE_CONFIDENCE_WEIGHTS, metadata={"cache": False})
    min_vertices: int = 16
    device: str = field(default="cpu", metadata={"cache": False})
    pair_cache: bool = field(default=True, metadata={"cache": False})
    seed: int = 0

    def __post_init__(self):
        checks = [
            ("max_views", self.max_views >= 1),
            ("pca_dim", self.pca_dim >= 0),
            ("chunk_rows", self.chunk_rows >= 1),
            ("tau", self.tau > 0),
            ("sample_tau", self.sample_tau > 0),
            ("n_hypotheses", self.n_hypotheses >= 1),
            ("sample_size", self.sample_size >= 3),
            ("max_scale_ratio", self.max_scale_ratio > 1),
            ("field_resolution", self.field_resolution >= 4),
            ("rescore_top", self.rescore_top >= 1),
            ("appearance_weight", self.appearance_weight is None or 0.0 <= self.appearance_weight <= 1.0),
            ("app_cap", self.app_cap is None or self.app_cap > 0),
            ("geo_cap", self.geo_cap is None or self.geo_cap > 0),
            ("unobserved_weight", 0.0 <= self.unobserved_weight <= 1.0),
            ("unseen_cap", self.unseen_cap >= 0),
            ("same_pose_deg", 0 < self.same_pose_deg < 180),
            ("refine_steps", self.refine_steps >= 0),
            ("lr", self.lr > 0),
            ("top_k", self.top_k >= 1),
            ("distinct_deg", 0 < self.distinct_deg <= 180),
            ("inlier_threshold", self.inlier_threshold > 0),
            ("cycle_threshold", self.cycle_threshold > 0),
            ("margin_cap", self.margin_cap > 0),
            ("min_vertices", self.min_vertices >= self.sample_size),
        ]
        bad = [name for name, ok in checks if not ok]
        if bad:
            raise InputError(f"AlignConfig: invalid value for {', '.join(bad)} ({self})")
        check_literals(self)
        object.__setattr__(self, "confidence_weights", tuple(float(w) for w in self.confidence_weights))
        object.__setattr__(self, "pose_confidence_weights", tuple(float(w) for w in self.pose_confidence_weights))
        from every9d.alignment.confidence import CONFIDENCE_FEATURES, POSE_CONFIDENCE_FEATURES

        for name, feats in (
            ("confidence_weights", CONFIDENCE_FEATURES),
            ("pose_confidence_weights", POSE_CONFIDENCE_FEATURES),
        ):
            if len(getattr(self, name)) != len(feats) + 1:
                raise InputError(
                    f"AlignConfig.{name}: expected {len(feats) + 1} numbers (bias + one per feature of {feats}), "
                    f"got {len(getattr(self, name))}"
                )

    def resolved_defaults(self) -> dict:
        """What the artifact keys add to this config's fields (`cache.key_form`): with `appearance_weight`
        None, the table `appearance_weight_for` resolves it from, so a changed default never reuses a pair
        aligned with the old."""
        if self.appearance_weight is not None:
            return {}
        return {
            "appearance_weight_by_backend": dict(APPEARANCE_WEIGHT_BY_BACKEND),
            "otherwise": PAPER_APPEARANCE_WEIGHT,
        }

    def appearance_weight_for(self, meta: dict | None) -> float:
        """The appearance weight for surfaces whose meta is `meta` (see `appearance_weight`)."""
        if self.appearance_weight is not None:
            return float(self.appearance_weight)
        backend = ((meta or {}).get("feature_backend") or {}).get("backend")
        return float(APPEARANCE_WEIGHT_BY_BACKEND.get(backend, PAPER_APPEARANCE_WEIGHT))
