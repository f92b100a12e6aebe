"""The loop's rules, once: pure functions over plain data (video ids, embeddings, decisions), no
workspace and no files.

The pipeline's stages are adapters around these: they read the state from the `Workspace`, call the
rule, build the tasks, run them and record what comes back. `benchmarks/bench_design.py` measures the
loop by running those same stages (`run_simulated_loop`), so a design figure is a figure of the product.

    iteration_pool        which videos an iteration clusters
    loop_draw             the seed an iteration draws k-means and random references with
    partition_pool        clusters and their first references (medoid or random) of a pool
    align_gate            whether a video can be aligned now, waits, or is skipped with its reference
    candidate_order       a video's candidate references: its own, the nearest other references, the
                          nearest videos accepted earlier (the winner: `alignment.multi.choose`)
    verified_bank         the accepted videos a later iteration may use as references
    queue_key             the verification queue's order
    simulated_verdict     the simulated verifier's decision from a video's error
    undecided_at_close    the videos an iteration's close skips into the next
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from every9d.clustering.references import REFERENCE_METHODS, ReferenceMethod
from every9d.errors import InputError

Grouping = Literal["kmeans", "category"]
GROUPINGS: tuple[Grouping, ...] = ("kmeans", "category")
# what a verifier decides about one video (the workspace stores it; the loop acts on it)
DecisionKind = Literal["accept", "skip", "filter"]
DECISIONS: tuple[DecisionKind, ...] = ("accept", "skip", "filter")
Gate = Literal["align", "orphan", "wait", "review"]

# the reason an acceptance of the second opinion records (undo swaps the two placements back by it;
# an audit counts it as an error of the shown pose)
SECOND_OPINION_REASON = "second opinion"
# the second opinion of a video its cluster's cycle vote placed: the placement of its own alignment, which
# the vote overruled (the page offers it; one key goes back to it)
OWN_ALIGNMENT = "own alignment"

# The simulated verifier accepts a pose whose median per-frame rotation error (symmetry-aware) is at
# most this; the evaluator's Acc@30 uses the same threshold.
ACCEPT_DEG = 30.0


def iteration_pool(iteration: int, reconstructed: Iterable[str], previous: Mapping[str, str | None]) -> list[str]:
    """The videos `iteration` clusters: every reconstructed video in the first (in the order given), then
    the videos of the previous iteration that were skipped, in id order. `previous` maps each video
    assigned in the previous iteration to its decision there (None: undecided)."""
    if iteration == 1:
        return list(reconstructed)
    return sorted(v for v, d in previous.items() if d == "skip")


def loop_draw(seed: int, iteration: int) -> int:
    """The seed iteration `iteration` draws its k-means and random references with: another draw per
    iteration, the same for every caller (CLI, demo, benchmarks)."""
    return int(seed) + int(iteration) - 1


@dataclass(frozen=True)
class Partition:
    """An iteration's clusters over its pool (rows of the pool's embedding matrix).

    labels: (N,) cluster of each row; similarity: (N,) each row's cosine to its cluster's centre;
    references: cluster -> row of its first reference (medoid or random); space: (N, D) the embeddings
    the clusters and medoids were computed in (the reference choice ranks members in it)."""

    labels: np.ndarray
    similarity: np.ndarray
    references: dict[int, int]
    space: np.ndarray

    @property
    def k(self) -> int:
        return int(self.labels.max()) + 1 if len(self.labels) else 0


def check_partition(grouping: str, reference: str, k: int | None = None, n: int | None = None) -> None:
    """The one check of a partition's arguments (InputError naming the argument): a known grouping and
    reference method, and, once the pool's size `n` is known, for k-means 1 <= k <= n."""
    if grouping not in GROUPINGS:
        raise InputError(f"grouping: expected one of {', '.join(GROUPINGS)}, got {grouping!r}")
    if reference not in REFERENCE_METHODS:
        raise InputError(f"reference: expected one of {', '.join(REFERENCE_METHODS)}, got {reference!r}")
    if n is not None and grouping == "kmeans" and (k is None or not 1 <= int(k) <= n):
        raise InputError(f"k {k}: expected 1..{n} (the pool has {n} videos)")


def partition_pool(
    E: np.ndarray,
    grouping: Grouping,
    reference: ReferenceMethod,
    kmeans,
    iteration: int,
    draw: int,
    k: int | None = None,
    categories: Sequence[str] | None = None,
) -> Partition:
    """Cluster a pool's (N, D) embeddings `E` and pick each cluster's first reference.

    grouping "kmeans": spherical k-means with k clusters in `clustering_space` (centred, whitened per
    `kmeans.whiten` and the iteration), seeded `kmeans.seed + draw`; "category": the videos' true
    `categories` (the ground-truth baseline; the embeddings centred when `kmeans.center`). The
    references are each cluster's medoid in that space, or a random member drawn with `draw`."""
    from every9d.clustering import (
        center_embeddings,
        clustering_space,
        group_labels,
        select_references,
        spherical_kmeans,
    )

    check_partition(grouping, reference, k, len(E))
    if grouping == "kmeans" and k is not None:  # (check_partition required k)
        # the pool's common direction removed (and, per `kmeans.whiten`, its leading directions whitened),
        # for the clusters and their medoids alike
        space = clustering_space(E, int(k), kmeans, iteration)
        res = spherical_kmeans(space, int(k), dataclasses.replace(kmeans, seed=kmeans.seed + int(draw)))
        labels, sim = res.labels, res.similarity
    else:
        if categories is None or len(categories) != len(E):
            raise InputError("grouping 'category' needs one category per video of the pool")
        space = center_embeddings(E) if kmeans.center else E
        labels = group_labels(list(categories))
        unit = space / np.linalg.norm(space, axis=1, keepdims=True)
        centre = np.stack([unit[labels == c].sum(0) for c in range(labels.max() + 1)])
        sim = np.sum(unit * (centre / np.linalg.norm(centre, axis=1, keepdims=True))[labels], axis=1)
    refs = select_references(space, labels, reference, seed=int(draw))
    return Partition(labels, sim, {int(c): int(i) for c, i in refs.items()}, space)


def align_gate(
    reference: str, annotated: bool, reference_decision: str | None = None, reference_unreviewed: bool = False
) -> tuple[Gate, str]:
    """Whether a member can be aligned to its cluster's `reference` now: ("align", ""), ("review", "")
    (the workspace requires a second person's review of the annotation first), ("wait", "") (the
    reference is not annotated yet) or ("orphan", reason): its reference was filtered or skipped, so
    the member is skipped into the next iteration with that reason."""
    if not annotated:
        if reference_decision in ("filter", "skip"):
            what = "filtered" if reference_decision == "filter" else "skipped"
            return "orphan", f"reference {reference} was {what}"
        return "wait", ""
    if reference_unreviewed:
        return "review", ""
    return "align", ""


def candidate_order(own: str, nearest_references: Sequence[str], verified: Sequence[str]) -> list[str]:
    """A video's candidate references in the order they are tried (the order `alignment.multi.choose`
    reads: the own reference first and protected by `keep_own_above`): its cluster's reference, the
    other annotated references nearest to it (`multi.n_references` > 1), then its nearest videos accepted
    in earlier iterations (`multi.verified`) that are not already among them."""
    out = [own]
    for r in (*nearest_references, *verified):
        if r not in out:
            out.append(r)
    return out


def verified_bank(accepted: Iterable[tuple[str, int, bool]], iteration: int) -> list[str]:
    """The videos iteration `iteration` may use as verified references: those of (video, iteration
    accepted, has a pose) accepted in an earlier iteration with a pose, in the order given."""
    return [v for v, it, posed in accepted if it < iteration and posed]


def queue_key(ok: bool, flagged: bool, confidence: float | None, video_id: str) -> tuple:
    """Verification order: most confident alignment first (a verifier accepts long runs of those at a
    glance), then the ones the cycle checks flagged (likely skips, worth a careful look), failed
    alignments last; ties by video id."""
    return (not ok, bool(flagged), -(confidence if confidence is not None else -1.0), video_id)


def simulated_verdict(
    bad: str | None, median_error_deg: float | None, why_no_pose: str = ""
) -> tuple[DecisionKind, str]:
    """(decision, reason) of the simulated verifier: a deliberately bad video (`bad` says why) is
    filtered; a video without a pose is skipped; otherwise accepted when its median rotation error
    is at most ACCEPT_DEG, skipped above."""
    if bad:
        return "filter", f"bad video: {bad}"
    if median_error_deg is None:
        return "skip", f"no propagated pose ({why_no_pose or 'no alignment'})"
    err = float(median_error_deg)
    if err <= ACCEPT_DEG:
        return "accept", f"median rotation error {err:.1f} deg <= {ACCEPT_DEG:g}"
    return "skip", f"median rotation error {err:.1f} deg > {ACCEPT_DEG:g}"


def undecided_at_close(assigned: Iterable[str], decided: Iterable[str]) -> list[str]:
    """The assigned videos without a decision when their iteration closes (skipped into the next), in
    the order given."""
    done = set(decided)
    return [v for v in assigned if v not in done]
