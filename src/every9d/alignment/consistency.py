"""Cycle consistency inside a cluster: member-to-member alignments checked against composed poses.

Every member `a` of a cluster has an alignment to the reference, `ref_from_a`. Aligning `a` to
another member `b` gives `b_from_a`; if both members are aligned right, `ref_from_b @ b_from_a`
puts `a` where `ref_from_a` does (the cycle a -> b -> ref -> a closes, as C3PO checks across
instances). A member whose cycles do not close with most of its partners is likely misaligned:
the verification queue shows it first, or marks it as a likely skip.

Two placements of `a` in the reference frame are compared by
- the rotation angle between them, and
- the symmetric Chamfer distance between the two placed copies of a's surface, in units of the
  reference's diameter: zero for two poses that differ by a symmetry of the surface (a bottle
  turned about its axis), so symmetric objects are not flagged for their arbitrary roll.
A check is inconsistent when the angle exceeds `angle_deg` AND the Chamfer distance exceeds
`chamfer`. A flip of a nearly symmetric surface moves it by little and passes the Chamfer test;
such cases are left to the confidence.

The cycles also vote (`ConsistencyConfig.vote`). Every check that `a` takes part in proposes a
placement of `a` through the partner: `ref_from_b @ b_from_a` (or, with `a` as the partner,
`ref_from_b @ a_from_b^-1`), weighted by the product of the two alignments' confidences; `a`'s own
alignment proposes `ref_from_a` with its confidence. The placement that the most weight agrees with
(the same agreement rule as the checks) wins, `a`'s own on a tie. So a member whose direct alignment
flipped, but which aligns right to members that are right, takes the composed placement (an
instance-level cycle correction, as C3PO's consistency across instances); a member whose cycles
disagree among themselves keeps its own. One pass on the alignments as they were: a corrected member
proposes its old placement to the others.

The pipeline runs it after the align stage of an iteration, once per cluster whose members are all
aligned (`every9d.pipeline.stages.align`; `PipelineConfig.consistency`), records each member's checks
with its alignment, and the verification queue marks flagged members as likely skips.

Partners are chosen deterministically (the most confident other members first), so the result
does not depend on the order of the inputs.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from every9d.alignment.align import align_many
from every9d.alignment.config import AlignConfig
from every9d.errors import InputError
from every9d.geometry import Similarity, geodesic_angle


@dataclass(frozen=True)
class ConsistencyConfig:
    """n_partners: member-to-member alignments per member (its most confident other members; 0 turns
    the checks off); angle_deg, chamfer: a check is inconsistent when the two placements differ by more
    than both; flag_share: a member is flagged when at least this share of its checks is inconsistent
    (with the placement it ends with); vote: a member takes the placement its cycles agree on when
    they outweigh its own alignment (module docstring)."""

    # 4 with the vote, by measurement (benchmarks/RESULTS.md, "The cycle checks vote"): on nine demo
    # worlds 2 partners gained nothing on the medoid row and lost on the held-out world, 6 lost there too
    n_partners: int = 4
    angle_deg: float = 30.0
    chamfer: float = 0.03
    flag_share: float = 0.5
    vote: bool = True

    def __post_init__(self):
        if self.n_partners < 0 or not 0 < self.angle_deg <= 180 or self.chamfer < 0 or not 0 < self.flag_share <= 1:
            raise InputError(f"ConsistencyConfig: invalid values ({self})")


@dataclass(frozen=True)
class CycleCheck:
    """One cycle a -> b -> ref: angle_deg and chamfer between ref_from_a and ref_from_b @ b_from_a;
    ok False when the member-to-member alignment failed (the check then counts as inconsistent)."""

    a: str
    b: str
    ok: bool
    angle_deg: float
    chamfer: float
    consistent: bool


@dataclass(frozen=True)
class MemberConsistency:
    """video_id; n_checks and n_inconsistent over the checks it takes part in (as a or b), against the
    placement it ends with; flagged: at least `flag_share` of them inconsistent (likely misaligned).
    When the vote overturned its own alignment: `via`, the partner whose cycle won, and `ref_from_src`,
    the placement it proposed (world:<reference>_from_world:<video>); otherwise "" and None."""

    video_id: str
    n_checks: int
    n_inconsistent: int
    flagged: bool
    via: str = ""
    ref_from_src: Similarity | None = None

    @property
    def corrected(self) -> bool:
        return self.ref_from_src is not None

    @property
    def inconsistent_share(self) -> float:
        return self.n_inconsistent / self.n_checks if self.n_checks else 0.0


@dataclass(frozen=True)
class ClusterConsistency:
    reference_id: str
    members: tuple[MemberConsistency, ...]
    checks: tuple[CycleCheck, ...]

    def flagged(self) -> list[str]:
        return [m.video_id for m in self.members if m.flagged]

    def corrected(self) -> list[str]:
        return [m.video_id for m in self.members if m.corrected]

    def member(self, video_id: str) -> MemberConsistency:
        for m in self.members:
            if m.video_id == video_id:
                return m
        raise KeyError(video_id)


def plan_checks(confidences: Mapping[str, float], n_partners: int) -> list[tuple[str, str]]:
    """Pairs (a, b): every member a with its `n_partners` most confident other members b (by
    confidence, ties by id); a pair already planned the other way round is not repeated."""
    order = sorted(confidences, key=lambda v: (-float(confidences[v]), v))
    pairs, seen = [], set()
    for a in sorted(confidences):
        for b in [v for v in order if v != a][:n_partners]:
            key = frozenset((a, b))
            if key not in seen:
                seen.add(key)
                pairs.append((a, b))
    return pairs


def chamfer(P: np.ndarray, Q: np.ndarray) -> float:
    """Symmetric mean nearest-neighbour distance between two point sets (N, 3), (M, 3)."""
    from scipy.spatial import cKDTree

    return 0.5 * (float(cKDTree(Q).query(P)[0].mean()) + float(cKDTree(P).query(Q)[0].mean()))


def compare_placements(
    first: Similarity, second: Similarity, points: np.ndarray, diameter: float
) -> tuple[float, float]:
    """(rotation angle in degrees, Chamfer distance / diameter) between two placements of `points`."""
    angle = math.degrees(float(geodesic_angle(first.R, second.R)))
    return angle, chamfer(first.apply(points), second.apply(points)) / max(diameter, 1e-12)


def vote(weights, agree: np.ndarray) -> int:
    """Index of the proposal with the largest support: the summed weight of the proposals that agree
    with it (itself included; `agree` is a symmetric boolean matrix). Proposal 0 (the member's own
    alignment) wins ties, then the earliest."""
    w = np.asarray(weights, dtype=np.float64)
    A = np.asarray(agree, dtype=bool)
    if A.shape != (len(w), len(w)) or not len(w):
        raise InputError(f"vote: expected {len(w)} x {len(w)} agreements, got {A.shape}")
    support = (A | np.eye(len(w), dtype=bool)) @ w
    best = int(np.argmax(support))  # the earliest maximum
    return 0 if support[0] >= support[best] - 1e-12 else best


def _diameter(points: np.ndarray) -> float:
    from scipy.spatial.distance import pdist

    P = np.asarray(points, np.float64)
    if len(P) > 600:
        P = P[np.linspace(0, len(P) - 1, 600).astype(int)]
    return float(pdist(P).max()) if len(P) > 1 else 0.0


def check_cluster(
    reference_id: str,
    surfaces: Mapping,
    ref_from: Mapping[str, Similarity],
    confidences: Mapping[str, float],
    config: ConsistencyConfig | None = None,
    align_config: AlignConfig | None = None,
    reference_surface=None,
    align_fn=align_many,
) -> ClusterConsistency:
    """Cycle checks of a cluster's members (see the module docstring).

    Args:
        reference_id: the cluster's reference video.
        surfaces: member id -> FeaturedSurface (the members whose alignment to the reference is ok).
        ref_from: member id -> its `ref_from_src` Similarity (member world -> reference world).
        confidences: member id -> alignment confidence (chooses the partners).
        reference_surface: the reference's surface, for the diameter (default: the members').
        align_fn: aligns a list of surfaces to one (`align_many`'s signature; a benchmark passes one
            that reads its cache of pair alignments).
    """
    config = config or ConsistencyConfig()
    align_config = align_config or AlignConfig()
    ids = sorted(surfaces)
    missing = [v for v in ids if v not in ref_from or v not in confidences]
    if missing:
        raise InputError(f"check_cluster {reference_id!r}: no alignment or confidence for member {missing[0]!r}")
    if reference_surface is not None:
        diameter = _diameter(reference_surface.vertices)
    else:
        diameter = (
            float(np.median([_diameter(ref_from[v].apply(np.asarray(surfaces[v].vertices, np.float64))) for v in ids]))
            if ids
            else 0.0
        )
    checks = []
    pairs = plan_checks({v: confidences[v] for v in ids}, config.n_partners) if len(ids) > 1 else []
    by_partner: dict[str, list[str]] = {}
    for a, b in pairs:
        by_partner.setdefault(b, []).append(a)
    placed = {v: ref_from[v].renamed(dst=f"world:{reference_id}", src=f"world:{v}") for v in ids}
    # member -> the placements its cycles propose: (placement, weight, partner)
    proposals: dict[str, list[tuple[Similarity, float, str]]] = {v: [] for v in ids}
    for b in sorted(by_partner):  # one reference preparation per partner
        srcs = by_partner[b]
        results = align_fn([surfaces[a] for a in srcs], surfaces[b], align_config)
        for a, res in zip(srcs, results):
            if not res.ok:
                checks.append(CycleCheck(a, b, False, math.nan, math.nan, False))
                continue
            b_a = res.ref_from_src.renamed(dst=f"world:{b}", src=f"world:{a}")
            via_b = placed[b] @ b_a
            angle, dist = compare_placements(placed[a], via_b, np.asarray(surfaces[a].vertices, np.float64), diameter)
            consistent = angle <= config.angle_deg or dist <= config.chamfer
            checks.append(CycleCheck(a, b, True, angle, dist, consistent))
            c = max(float(res.confidence), 0.0)
            proposals[a].append((via_b, max(float(confidences[b]), 0.0) * c, b))
            proposals[b].append((placed[a] @ b_a.inverse(), max(float(confidences[a]), 0.0) * c, a))
    checks.sort(key=lambda c: (c.a, c.b))
    members = []
    for v in ids:
        mine = [c for c in checks if v in (c.a, c.b)]
        bad = sum(1 for c in mine if not c.consistent)
        via, corrected = "", None
        if config.vote and proposals[v]:
            pts = np.asarray(surfaces[v].vertices, np.float64)
            cand = [(placed[v], max(float(confidences[v]), 0.0), "")] + sorted(proposals[v], key=lambda p: p[2])
            agree = _agreement([p[0] for p in cand], pts, diameter, config)
            win = vote([p[1] for p in cand], agree)
            if win:
                via, corrected = cand[win][2], cand[win][0]
                bad = int(len(mine) - agree[win, 1:].sum())  # failed checks count as inconsistent, as before
        flagged = bool(mine) and bad / len(mine) >= config.flag_share
        members.append(MemberConsistency(v, len(mine), bad, flagged, via, corrected))
    return ClusterConsistency(reference_id, tuple(members), tuple(checks))


def _agreement(placements: list[Similarity], points: np.ndarray, diameter: float, config: ConsistencyConfig):
    """(n, n) booleans: placements i and j of `points` agree by the checks' rule (angle or Chamfer)."""
    from scipy.spatial import cKDTree

    n = len(placements)
    A = np.eye(n, dtype=bool)
    copies = [p.apply(points) for p in placements]
    trees: dict[int, cKDTree] = {}  # built once per copy: a member with many proposals compares O(n^2) pairs
    for i in range(n):
        for j in range(i + 1, n):
            if math.degrees(float(geodesic_angle(placements[i].R, placements[j].R))) <= config.angle_deg:
                A[i, j] = A[j, i] = True
                continue
            for k in (i, j):
                if k not in trees:
                    trees[k] = cKDTree(copies[k])
            d = 0.5 * (float(trees[j].query(copies[i])[0].mean()) + float(trees[i].query(copies[j])[0].mean()))
            A[i, j] = A[j, i] = d / max(diameter, 1e-12) <= config.chamfer  # chamfer(), compare_placements' rule
    return A
