"""Cluster purity measures against hand-computed values and their defining properties."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from every9d.clustering.purity import ari, categories_without_reference, contingency, nmi, purity
from every9d.errors import InputError


def test_identical_partitions_up_to_renaming():
    t = ["a", "a", "b", "b", "c"]
    p = [7, 7, 3, 3, 9]
    assert nmi(t, p) == pytest.approx(1.0)
    assert ari(t, p) == pytest.approx(1.0)


def test_hand_computed_nmi_and_ari():
    # truth {0,1,2 | 3,4,5}, prediction {0,1 | 2,3,4,5}; contingency [[2, 1], [0, 3]]
    t = [0, 0, 0, 1, 1, 1]
    p = [0, 0, 1, 1, 1, 1]
    n = 6.0
    # MI = sum n_ij/n log(n n_ij / (a_i b_j)), a = (3, 3), b = (2, 4)
    mi = 2 / n * math.log(n * 2 / (3 * 2)) + 1 / n * math.log(n * 1 / (3 * 4)) + 3 / n * math.log(n * 3 / (3 * 4))
    hu = -2 * 0.5 * math.log(0.5)
    hv = -(2 / 6 * math.log(2 / 6) + 4 / 6 * math.log(4 / 6))
    assert nmi(t, p) == pytest.approx(mi / (0.5 * (hu + hv)), rel=1e-12)
    # ARI: index = C(2,2)+C(1,2)+C(0,2)+C(3,2) = 1 + 3 = 4; a = 3 + 3 = 6; b = 1 + 6 = 7; C(6,2) = 15
    expected = (4 - 6 * 7 / 15) / (0.5 * (6 + 7) - 6 * 7 / 15)
    assert ari(t, p) == pytest.approx(expected, rel=1e-12)


def test_independent_partitions_score_near_zero():
    rng = np.random.default_rng(0)
    t = rng.integers(0, 5, 4000)
    p = rng.integers(0, 5, 4000)
    assert abs(ari(t, p)) < 0.01
    assert nmi(t, p) < 0.01


def test_one_cluster_for_all_categories():
    t = [0, 0, 1, 1, 2, 2]
    assert nmi(t, [0] * 6) == 0.0
    assert ari(t, [0] * 6) == pytest.approx(0.0)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.integers(0, 4), min_size=2, max_size=40), st.integers(0, 1000))
def test_symmetric_and_bounded(labels, seed):
    t = np.asarray(labels)
    p = np.random.default_rng(seed).permutation(t)  # same class sizes, shuffled
    assert nmi(t, p) == pytest.approx(nmi(p, t), abs=1e-12)
    assert ari(t, p) == pytest.approx(ari(p, t), abs=1e-12)
    assert 0.0 <= nmi(t, p) <= 1.0 + 1e-12
    assert ari(t, p) <= 1.0 + 1e-12


def test_categories_without_reference_and_summary():
    cats = ["mug", "mug", "car", "car", "book"]
    assert categories_without_reference(cats, [0, 2]) == ["book"]
    assert categories_without_reference(cats, [0, 1]) == ["book", "car"]
    p = purity(cats, [0, 0, 1, 1, 1], [0, 2])
    assert p.without_reference == ("book",)
    assert p.majority == pytest.approx(4 / 5)
    assert p.n_clusters == 2 and p.n_categories == 3
    assert "book" in p.summary() and p.to_dict()["categories_without_reference"] == ["book"]
    with pytest.raises(InputError, match="outside"):
        categories_without_reference(cats, [9])


def test_contingency_counts_and_errors():
    C = contingency(["b", "a", "a"], [1, 1, 0])
    np.testing.assert_array_equal(C, [[1, 1], [0, 1]])
    with pytest.raises(InputError, match="same length"):
        contingency([0, 1], [0])
