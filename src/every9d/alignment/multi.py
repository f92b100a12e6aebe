"""Alignment of one video to several references, keeping the most confident result.

A cluster that mixes categories has one reference, and its members of the other categories rarely
align to it. Aligning each video to its `m` nearest references (by video embedding) and keeping
the most confident alignment lets such a member use a reference of its own category from another
cluster. Its cluster's own reference is always among the candidates, so with m = 1 this is the
paper's single-reference alignment.

The pipeline's align stage does this when `PipelineConfig.multi.n_references` > 1: the candidates are
the iteration's annotated references nearest to the video by embedding (`nearest_references`), the
winner's annotation is propagated and the winner is recorded as the video's alignment reference.

`AlignConfig` is shared by every candidate; m and the rule that picks the winner are `MultiConfig`.
A video whose own reference was filtered (a bad video chosen as reference) passes own=None and
gets the m nearest others.

From the second iteration on, the videos a person accepted in earlier iterations are references too:
their poses are verified. Each video of the iteration is also aligned to its `verified` nearest
accepted videos (`nearest_rows`, by embedding; annotated references included), and the same rule
picks the winner. A video skipped in iteration 1 was put with a reference it did not resemble;
its nearest accepted videos are more often of its own kind (1-NN agreement of the embeddings ~98% on
the demo worlds, against the ~90% purity of a cluster of skipped videos).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from every9d.alignment.align import Alignment, align_many
from every9d.alignment.config import AlignConfig
from every9d.alignment.consistency import vote
from every9d.choices import check_literals
from every9d.errors import InputError
from every9d.geometry import Similarity, geodesic_angle

Rule = Literal["keep_own", "vote"]

# Chosen by measurement (benchmarks/RESULTS.md, "Multi-reference alignment"): on the demo worlds and
# the held-out one no m > 1 setting beat one reference on average. An alignment to another
# category's reference can fit, and be as confident, as the right one while it carries that
# category's canonical frame (a spatula aligned to a knife is 90 degrees off about its long axis);
# a confidence AUROC of ~0.82 cannot tell them apart often enough. With m > 1, keep_own_above=0.5
# and closer_than_own=True were the settings that cost least where clusters are pure.
DEFAULT_REFERENCES = 1


# likewise; and always the most confident (1.0) loses 0.7 points in expectation over ten draws of 14 demo
# worlds and 0.2 on 4 held-out ones (benchmarks/RESULTS.md, "Always the most confident candidate").
DEFAULT_KEEP_OWN = 0.5

# Measured on the demo worlds and the held-out one (benchmarks/RESULTS.md, "Two rules for the second
# iteration's candidates"): it places seed 1's chopping boards through accepted boards instead of a
# book reference (+1.8 on seeds 0-2) but loses 0.6 on the unseen worlds 3-8, and on the held-out world
# it places a spatula through an accepted knife that is as similar and as confident (-1.0).
DEFAULT_CLOSER_COMPETE = False

# Measured on the demo worlds (seeds 0-5) and the held-out one (benchmarks/RESULTS.md, "Verified
# videos as references", then "Two accepted neighbours"): two accepted neighbours as further
# candidates in later iterations (a board skipped with the books finds a board among them; three
# change nothing more, and the own reference still wins at keep_own_above).
DEFAULT_VERIFIED = 2


@dataclass(frozen=True)
class MultiConfig:
    """n_references: m, the candidates per video (its cluster's reference + the m - 1 nearest
    others by cosine similarity of the video embeddings); m = 1 is single-reference alignment.
    keep_own_above: the video's own (first) reference wins whenever its alignment is ok with at
    least this confidence; below it the most confident candidate wins. 1.0 = always the most
    confident (an alignment to another category's reference can fit as well as the right one and
    land on another category's canonical frame, benchmarks/RESULTS.md); 0.0 = always the own one.
    closer_than_own: other references are candidates only when the video's embedding is at least
    as similar to them as to its own reference (`nearest_references`).
    verified: in iterations after the first, the videos accepted in earlier iterations (annotated
    references included) nearest to the video by embedding that are candidates too, with their
    verified poses; 0 = only annotated references of the iteration.
    closer_compete: keep_own_above keeps the own reference only over the candidates less similar to
    the video (cosine of the video embeddings) than it; a candidate at least as similar competes with
    it on confidence alone (k-means put the video with a reference it resembles less than that one).
    False (the default) = over every candidate.
    rule: how the winner is chosen. "keep_own" (the default): `choose` (keep_own_above, closer_compete).
    "vote" (experimental, measured and not adopted: benchmarks/RESULTS.md, "Two accepted neighbours as
    candidates"): the candidates vote like the cycle checks (`vote_candidates`): each ok candidate proposes
    the video's placement, supported by the confidence of every candidate that proposes one within
    `vote_deg`."""

    n_references: int = DEFAULT_REFERENCES
    keep_own_above: float = DEFAULT_KEEP_OWN
    closer_than_own: bool = True
    verified: int = DEFAULT_VERIFIED
    closer_compete: bool = DEFAULT_CLOSER_COMPETE
    rule: Rule = "keep_own"
    vote_deg: float = 30.0

    def __post_init__(self):
        check_literals(self)
        if not 0.0 < self.vote_deg <= 180.0:
            raise InputError(f"MultiConfig.vote_deg: expected a value in (0, 180], got {self.vote_deg}")
        if int(self.n_references) < 1:
            raise InputError(f"MultiConfig.n_references: expected >= 1, got {self.n_references}")
        if int(self.verified) < 0:
            raise InputError(f"MultiConfig.verified: expected >= 0, got {self.verified}")
        if not 0.0 <= self.keep_own_above <= 1.0:
            raise InputError(f"MultiConfig.keep_own_above: expected a value in [0, 1], got {self.keep_own_above}")


@dataclass(frozen=True)
class MultiAlignment:
    """The result of aligning one source to several references.

    Attributes:
        src_id: the source video.
        reference_id: the reference whose alignment won ("" when none was ok).
        best: that alignment (or, when none was ok, the first candidate's failure).
        candidates: every candidate's alignment, in the order tried (nearest reference first).
        similarities: the video's embedding similarity to each candidate's reference, when `choose`
            used them (else empty).
    """

    src_id: str
    reference_id: str
    best: Alignment
    candidates: tuple[Alignment, ...]
    similarities: tuple[float, ...] = ()

    @property
    def ok(self) -> bool:
        return self.best.ok

    @property
    def confidence(self) -> float:
        return float(self.best.confidence) if self.best.ok else 0.0

    def runner_up(self) -> Alignment | None:
        """The most confident ok candidate other than the winner (for a verifier: "the second opinion")."""
        rest = [a for a in self.candidates if a.ok and a.ref_id != self.reference_id]
        return max(rest, key=lambda a: a.confidence) if rest else None

    def to_dict(self) -> dict:
        return {
            "src_id": self.src_id,
            "reference_id": self.reference_id,
            "best": self.best.to_dict(),
            "candidates": [
                {"ref_id": a.ref_id, "ok": a.ok, "confidence": a.confidence, "reason": a.reason}
                | ({"similarity": self.similarities[n]} if self.similarities else {})
                for n, a in enumerate(self.candidates)
            ],
        }


def nearest_references(
    embedding: np.ndarray,
    references: Mapping[str, np.ndarray],
    m: int,
    own: str | None = None,
    closer_than_own: bool = False,
) -> list[str]:
    """Up to m reference ids: `own` first (when given), then the most similar others by cosine
    similarity of the embeddings (`cosine_similarities`); ties by id, so the order never depends on
    dict order.
    closer_than_own: only others at least as similar to the video as its own reference (a video
    that k-means put with a reference it does not resemble most)."""
    if m < 1:
        raise InputError(f"nearest_references: m must be >= 1, got {m}")
    if own is not None and own not in references:
        raise InputError(f"nearest_references: the video's own reference {own!r} has no embedding")
    others = [rid for rid in sorted(references) if rid != own]
    try:  # rounded as `choose` sees them: a near-tie stays a tie on every BLAS kernel, broken by id
        sims = cosine_similarities(embedding, [references[rid] for rid in others])
    except InputError as exc:
        raise InputError(f"nearest_references: {exc}") from exc
    scored = sorted(zip((-x for x in sims), others))
    if closer_than_own and own is not None:
        own_score = -cosine_similarities(embedding, [references[own]])[0]
        scored = [x for x in scored if x[0] <= own_score]
    out = [own] if own is not None else []
    return out + [rid for _, rid in scored[: m - len(out)]]


def nearest_rows(Q: np.ndarray, B: np.ndarray, n: int, block: int = 256) -> np.ndarray:
    """(len(Q), min(n, len(B))) indices of the rows of B with the largest cosine similarity to each row
    of Q, most similar first; ties (to 1e-9) go to the lower index. Blocks of `block` queries keep the
    memory at block x len(B) similarities (30K queries against 100K accepted videos stay under 1 GB)."""
    if n < 1:
        raise InputError(f"nearest_rows: n must be >= 1, got {n}")
    Q = np.asarray(Q, dtype=np.float64)
    B = np.asarray(B, dtype=np.float64)
    if Q.ndim != 2 or B.ndim != 2 or Q.shape[1] != B.shape[1] or len(B) == 0:
        raise InputError(f"nearest_rows: expected (N, D) queries and a non-empty (M, D) bank, got {Q.shape}, {B.shape}")
    Qn = Q / np.maximum(np.linalg.norm(Q, axis=1, keepdims=True), 1e-12)
    Bn = B / np.maximum(np.linalg.norm(B, axis=1, keepdims=True), 1e-12)
    n = min(int(n), len(B))
    out = np.empty((len(Q), n), dtype=np.int64)
    for s in range(0, len(Q), block):
        # rounded: a product's last bits depend on the BLAS kernel, and a tie must stay a tie
        S = np.round(Qn[s : s + block] @ Bn.T, 9)
        kth = -np.partition(-S, n - 1, axis=1)[:, n - 1]  # each row's n-th largest similarity
        for r in range(len(S)):
            cand = np.flatnonzero(S[r] >= kth[r])  # every row tied at the boundary, in index order
            out[s + r] = cand[np.argsort(-S[r, cand], kind="stable")[:n]]
    return out


def choose(
    candidates: Sequence[Alignment], keep_own_above: float = 1.0, similarities: Sequence[float] | None = None
) -> int:
    """Index of the winner. candidates[0] is the video's own reference: when ok with a confidence
    >= keep_own_above it wins over every other candidate, or, given `similarities` (the video's
    embedding similarity to each candidate's reference, same order), over those less similar than
    it, and the most confident of it and the others competes. Otherwise the ok candidate of highest
    confidence wins. The earliest wins a tie; the first candidate when none is ok."""
    if similarities is not None and len(similarities) != len(candidates):
        raise InputError(f"choose: {len(similarities)} similarities for {len(candidates)} candidates")
    allowed: Sequence[int] = range(len(candidates))
    if candidates and candidates[0].ok and candidates[0].confidence >= keep_own_above:
        if similarities is None:
            return 0
        allowed = [i for i in allowed if i == 0 or similarities[i] >= similarities[0]]
    best, best_c = 0, -1.0
    for i in allowed:
        a = candidates[i]
        if a.ok and a.confidence > best_c:
            best, best_c = i, float(a.confidence)
    return best


def placement(alignment: Alignment, reference_pose: Similarity) -> np.ndarray:
    """The rotation of world:<src>_from_obj that an ok alignment to a reference with pose
    world:<ref>_from_obj proposes for the source (what propagating that reference's pose gives)."""
    assert alignment.ref_from_src is not None
    return alignment.ref_from_src.R.T @ reference_pose.R


def vote_candidates(candidates: Sequence[Alignment], poses: Sequence[Similarity], agree_deg: float = 30.0) -> int:
    """Index of the winner when the candidates vote (`MultiConfig.rule` "vote", experimental): each ok
    candidate proposes the source's placement (`placement`); its support is the summed confidence of the
    ok candidates whose proposals lie within `agree_deg` of it (plain rotation angle), and the most
    supported wins, the earliest (the own reference first) on a tie, as the cycle checks' `vote` does.
    The first candidate when none is ok."""
    if len(poses) != len(candidates):
        raise InputError(f"vote_candidates: {len(poses)} poses for {len(candidates)} candidates")
    ok = [i for i, a in enumerate(candidates) if a.ok and a.ref_from_src is not None]
    if not ok:
        return 0
    proposed = [placement(candidates[i], poses[i]) for i in ok]
    agree = np.array([[np.degrees(geodesic_angle(p, q)) <= agree_deg for q in proposed] for p in proposed], bool)
    return ok[vote([float(candidates[i].confidence) for i in ok], agree)]


def cosine_similarities(embedding: np.ndarray, others: Sequence[np.ndarray]) -> tuple[float, ...]:
    """Cosine similarity of `embedding` to each of `others`, rounded to 9 digits (a product's last
    bits depend on the BLAS kernel, and `choose` compares them)."""
    e = np.asarray(embedding, dtype=np.float64).reshape(-1)
    e = e / max(float(np.linalg.norm(e)), 1e-12)
    out = []
    for o in others:
        r = np.asarray(o, dtype=np.float64).reshape(-1)
        if r.shape != e.shape:
            raise InputError(f"cosine_similarities: a {r.size}-d embedding against a {e.size}-d one")
        out.append(round(float(e @ r) / max(float(np.linalg.norm(r)), 1e-12), 9))
    return tuple(out)


def align_to_references(
    src,
    references,
    config: AlignConfig | None = None,
    multi: MultiConfig | None = None,
    similarities: Sequence[float] | None = None,
    align_fn=align_many,
    poses: Sequence[Similarity] | None = None,
) -> MultiAlignment:
    """Align `src` (FeaturedSurface) to every reference (a sequence of FeaturedSurfaces, or a
    mapping id -> surface, in the order to try: the video's own reference first, as
    `nearest_references` orders them) and keep the winner of `choose`. `similarities` (the video's
    embedding similarity to each reference) are used when `multi.closer_compete`; `poses` (each
    reference's world:<ref>_from_obj) when `multi.rule` is "vote". `align_fn` aligns a list of surfaces
    to one (`align_many`'s signature; the pipeline passes its cache of pairs)."""
    config = config or AlignConfig()
    multi = multi or MultiConfig()
    refs = list(references.values()) if isinstance(references, Mapping) else list(references)
    if not refs:
        raise InputError(f"align_to_references {getattr(src, 'video_id', '')!r}: no reference given")
    cands = tuple(align_fn([src], ref, config)[0] for ref in refs)
    sims = tuple(similarities) if multi.closer_compete and similarities is not None else None
    if multi.rule == "vote":
        if poses is None:
            raise InputError("align_to_references: MultiConfig.rule 'vote' needs each reference's pose")
        i = vote_candidates(cands, poses, multi.vote_deg)
    else:
        i = choose(cands, multi.keep_own_above, sims)
    winner = cands[i]
    return MultiAlignment(
        src_id=getattr(src, "video_id", ""),
        reference_id=winner.ref_id if winner.ok else "",
        best=winner,
        candidates=cands,
        similarities=sims or (),
    )
