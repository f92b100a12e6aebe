"""The design benchmark's experiment helpers (benchmarks/bench_design.py) that are pure math."""

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from bench_design import anchored_labels  # noqa: E402


def _toy(rng):
    """Two tight groups of 6 pool videos along e0 and e1, and a third group of 3 along e2."""
    D = 8
    groups = [np.eye(D)[0], np.eye(D)[1], np.eye(D)[2]]
    pool = np.stack([groups[g] + 0.05 * rng.standard_normal(D) for g in (0,) * 6 + (1,) * 6 + (2,) * 3])
    return pool, groups


def test_a_video_nearer_to_an_accepted_one_than_to_every_free_centroid_is_anchored():
    rng = np.random.default_rng(0)
    pool, groups = _toy(rng)
    # k-means put the third group with the second; an accepted video sits right on the third group
    labels = np.array([0] * 6 + [1] * 9)
    bank = np.stack([groups[2] + 0.01 * rng.standard_normal(8), -groups[0]])
    lab, anchor = anchored_labels(pool, bank, labels)
    assert list(anchor[12:]) == [0, 0, 0]  # the third group: anchored to accepted video 0
    assert (anchor[:12] == -1).all()  # the others keep a free cluster
    # the free centroid of cluster 1 moved to the second group alone
    assert (lab[:6] == 0).all() and (lab[6:12] == 1).all()


def test_nothing_is_anchored_when_the_accepted_videos_are_far():
    rng = np.random.default_rng(1)
    pool, groups = _toy(rng)
    labels = np.array([0] * 6 + [1] * 6 + [2] * 3)
    bank = np.stack([np.eye(8)[5], np.eye(8)[6]])
    lab, anchor = anchored_labels(pool, bank, labels)
    assert (anchor == -1).all()
    assert np.array_equal(lab, labels)


def test_a_variant_keeps_the_report_keys_of_the_lines_measured_before():
    from bench_design import Variant

    assert Variant().key() == "center=1,verified=0,m=1,keep_own=1.0,closer=0,references=1:1"
    v = Variant(verified=2, alignable=(8, 8), cycle_vote=4, whiten="first", whiten_medoids=False, anchor=True)
    assert v.key() == (
        "center=1,verified=2,m=1,keep_own=1.0,closer=0,references=8:8,vote=4,whiten=first,medoids_centred,anchor"
    )
    assert v.label().startswith("anchor whiten=first (k-means only) closer-compete=0 vote=4 center=1 verified=2")
