import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from every9d.clustering import (
    KMeansConfig,
    ReferenceConfig,
    group_labels,
    k_for_budget,
    medoids,
    pick_reference,
    random_references,
    ranked_members,
    reference_plan,
    select_references,
    spherical_kmeans,
)
from every9d.errors import InputError


def separated(n_clusters=6, per=20, d=32, noise=0.05, seed=0):
    rng = np.random.default_rng(seed)
    centres = np.linalg.qr(rng.normal(size=(d, d)))[0][:n_clusters]  # orthonormal: well separated
    truth = np.repeat(np.arange(n_clusters), per)
    X = centres[truth] + noise * rng.normal(size=(len(truth), d))
    perm = rng.permutation(len(truth))
    return X[perm], truth[perm]


def numpy_spherical_lloyd(X, k, iters=50):
    """Independent reference: farthest-point init, then Lloyd with renormalised means."""
    X = X / np.linalg.norm(X, axis=1, keepdims=True)
    C = [X[0]]
    for _ in range(1, k):
        C.append(X[np.argmin(np.max(X @ np.array(C).T, axis=1))])
    C = np.array(C)
    for _ in range(iters):
        lab = np.argmax(X @ C.T, axis=1)
        C = np.array([X[lab == j].sum(0) for j in range(k)])
        C /= np.linalg.norm(C, axis=1, keepdims=True)
    return np.argmax(X @ C.T, axis=1)


def same_partition(a, b):
    pairs = set(zip(a.tolist(), b.tolist()))
    return len(pairs) == len(set(a.tolist())) == len(set(b.tolist()))


def test_faiss_partition_matches_numpy_lloyd_and_truth():
    X, truth = separated()
    res = spherical_kmeans(X, 6, KMeansConfig(seed=3))
    assert res.k == 6
    assert same_partition(res.labels, truth)
    assert same_partition(res.labels, numpy_spherical_lloyd(X, 6))
    # similarity is the cosine to the (unit) centroid of the own cluster
    Xn = X / np.linalg.norm(X, axis=1, keepdims=True)
    np.testing.assert_allclose(np.linalg.norm(res.centroids, axis=1), 1, atol=1e-5)
    np.testing.assert_allclose(res.similarity, np.sum(Xn * res.centroids[res.labels], axis=1), atol=1e-5)
    assert np.all(res.similarity > 0.9)


def test_scale_of_embeddings_does_not_matter():
    X, truth = separated(seed=1)
    scaled = X * np.random.default_rng(0).uniform(0.1, 10, size=(len(X), 1))
    assert same_partition(spherical_kmeans(scaled, 6).labels, truth)


def test_k_edge_cases_and_errors():
    X, _ = separated(n_clusters=3, per=4)
    assert sorted(spherical_kmeans(X, len(X)).labels.tolist()) == list(range(len(X)))
    assert set(spherical_kmeans(X, 1).labels.tolist()) == {0}
    with pytest.raises(InputError, match="k must be"):
        spherical_kmeans(X, len(X) + 1)
    bad = X.copy()
    bad[5] = 0
    with pytest.raises(InputError, match="row 5"):
        spherical_kmeans(bad, 2)
    bad[5] = np.nan
    with pytest.raises(InputError, match="row 5"):
        spherical_kmeans(bad, 2)
    assert k_for_budget(10, 4) == 4 and k_for_budget(3, 40) == 3
    with pytest.raises(InputError, match="budget"):
        k_for_budget(0, 4)


def test_labels_are_contiguous_even_with_duplicate_points():
    # 10 copies of 2 distinct points cannot fill 5 clusters: empty ones are dropped
    X = np.repeat(np.eye(4)[:2], 10, axis=0)
    res = spherical_kmeans(X, 5)
    assert set(res.labels.tolist()) == set(range(res.k))
    assert same_partition(res.labels, np.repeat([0, 1], 10))


def brute_force_medoid(X, labels, c):
    Xn = X / np.linalg.norm(X, axis=1, keepdims=True)
    idx = np.flatnonzero(labels == c)
    D = 1 - Xn[idx] @ Xn[idx].T
    return int(idx[np.argmin(D.mean(axis=1))])


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 5), st.integers(5, 40))
def test_medoid_matches_brute_force(seed, k, n):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, 8)) + rng.normal(size=8)  # not centred: distances differ
    labels = rng.integers(0, k, size=n)
    got = medoids(X, labels)
    assert set(got) == set(labels.tolist())
    for c, i in got.items():
        assert labels[i] == c
        want = brute_force_medoid(X, labels, c)
        Xn = X / np.linalg.norm(X, axis=1, keepdims=True)
        idx = np.flatnonzero(labels == c)
        # equal up to float ties: the mean distances agree
        assert np.isclose((1 - Xn[idx] @ Xn[i]).mean(), (1 - Xn[idx] @ Xn[want]).mean(), atol=1e-12)


def test_medoid_is_the_central_member_not_the_first():
    a = np.radians([40.0, 0.0, 10.0, -20.0])  # mean cosine distance is smallest at 10 degrees
    X = np.stack([np.cos(a), np.sin(a)], axis=1) * [[1.0], [3.0], [0.5], [2.0]]
    assert medoids(X, np.zeros(4, int)) == {0: 2}


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 4), st.integers(3, 30))
def test_ranked_members_order_by_mean_distance_and_start_with_the_medoid(seed, k, n):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, 6)) + rng.normal(size=6)
    labels = rng.integers(0, k, size=n)
    ranked = ranked_members(X, labels)
    assert {c: int(r[0]) for c, r in ranked.items()} == medoids(X, labels)
    Xn = X / np.linalg.norm(X, axis=1, keepdims=True)
    for c, r in ranked.items():
        idx = np.flatnonzero(labels == c)
        assert sorted(r.tolist()) == idx.tolist()
        mean_dist = [(1 - Xn[idx] @ Xn[i]).mean() for i in r]
        assert np.all(np.diff(mean_dist) >= -1e-12)  # most central first


def test_reference_plan_candidates_and_samples():
    ranked = np.array([7, 3, 9, 1, 4])
    plan = reference_plan(ranked, ReferenceConfig(candidates=3, sample=2))
    assert plan == [(7, [3, 9]), (3, [7, 9]), (9, [7, 3])]
    # more candidates or sample than members: every member, each with all the others
    plan = reference_plan(ranked[:3], ReferenceConfig(candidates=8, sample=8))
    assert plan == [(7, [3, 9]), (3, [7, 9]), (9, [7, 3])]
    assert reference_plan(ranked, ReferenceConfig(candidates=1)) == []  # the plain medoid
    assert reference_plan(np.array([5]), ReferenceConfig()) == []  # a cluster of one
    with pytest.raises(InputError, match="ReferenceConfig.candidates"):
        ReferenceConfig(candidates=0)
    with pytest.raises(InputError, match="ReferenceConfig.sample"):
        ReferenceConfig(sample=0)


def test_pick_reference_best_score_ties_keep_the_more_central():
    assert pick_reference(["a", "b", "c"], [0.2, 0.7, 0.4]) == "b"
    assert pick_reference(["a", "b", "c"], [0.5, 0.5, 0.1]) == "a"
    assert pick_reference(["a", "b"], [float("nan"), 0.0]) == "b"
    with pytest.raises(InputError, match="one score per candidate"):
        pick_reference(["a", "b"], [0.1])


def test_random_references_are_members_and_depend_on_seed():
    labels = np.repeat(np.arange(4), 25)
    picks = [random_references(labels, seed=s) for s in range(5)]
    for p in picks:
        assert all(labels[i] == c for c, i in p.items())
    assert len({tuple(sorted(p.items())) for p in picks}) > 1
    X = np.random.default_rng(0).normal(size=(100, 5))
    assert select_references(X, labels, "random", seed=2) == random_references(labels, 2)
    with pytest.raises(InputError, match="reference method: expected one of medoid, random"):
        select_references(X, labels, "centroid")


def test_group_labels():
    assert group_labels(["mug", "chair", "mug", "bowl"]).tolist() == [2, 1, 2, 0]


def _potential(X, seeds):
    return float(np.mean(1.0 - np.max(X @ seeds.T, axis=1)))


def test_batched_seeding_is_deterministic_and_as_good_as_one_centroid_per_step():
    from every9d.clustering.kmeans import batched_kmeans_plus_plus, kmeans_plus_plus, normalize_rows

    X, truth = separated(n_clusters=30, per=40, d=48, noise=0.08, seed=4)
    X = normalize_rows(X)
    a = batched_kmeans_plus_plus(X, 30, np.random.default_rng(7))
    b = batched_kmeans_plus_plus(X, 30, np.random.default_rng(7))
    assert a.shape == (30, 48) and np.array_equal(a, b)  # same generator state, same seeds
    assert not np.array_equal(a, batched_kmeans_plus_plus(X, 30, np.random.default_rng(8)))
    assert len(np.unique(a, axis=0)) == 30
    rows = [int(np.argmax(np.all(np.isclose(X, s), axis=1))) for s in a]  # seeds are data points

    batched = [_potential(X, batched_kmeans_plus_plus(X, 30, np.random.default_rng(s))) for s in range(6)]
    sequential = [_potential(X, kmeans_plus_plus(X, 30, np.random.default_rng(s))) for s in range(6)]
    uniform = [_potential(X, X[np.random.default_rng(s).choice(len(X), 30, replace=False)]) for s in range(6)]
    assert np.mean(batched) <= 1.1 * np.mean(sequential)
    assert np.mean(batched) < 0.7 * np.mean(uniform)  # D^2 sampling, not a uniform draw (0.25 vs 0.42)
    assert len(set(truth[rows])) >= 27  # nearly every true cluster gets a seed


def test_batched_seeding_degenerate_inputs():
    from every9d.clustering.kmeans import batched_kmeans_plus_plus

    rng = np.random.default_rng(0)
    base = np.linalg.qr(rng.normal(size=(8, 8)))[0][:5]
    X = np.repeat(base, 4, axis=0)  # 5 distinct points, each 4 times
    seeds = batched_kmeans_plus_plus(X, 8, np.random.default_rng(1))
    assert seeds.shape == (8, 8)
    assert len(np.unique(np.round(seeds, 9), axis=0)) == 5  # every distinct point is a seed, then duplicates
    full = batched_kmeans_plus_plus(X[::4], 5, np.random.default_rng(2), rounds=100, trials=1)
    assert sorted(map(tuple, np.round(full, 9))) == sorted(map(tuple, np.round(X[::4], 9)))
    one = batched_kmeans_plus_plus(X, 1, np.random.default_rng(3))
    assert one.shape == (1, 8)
    with pytest.raises(InputError):
        batched_kmeans_plus_plus(X, 21, np.random.default_rng(3))


def test_kmeans_init_choices_give_the_same_partition_on_separated_data():
    X, truth = separated()
    for init in ("kmeans++", "sequential", "random"):
        res = spherical_kmeans(X, 6, KMeansConfig(init=init, seed=1))
        assert same_partition(res.labels, truth), init
    with pytest.raises(InputError):
        KMeansConfig(seed_rounds=0)


def test_restarts_never_lower_the_objective_and_are_deterministic():
    # unequal spreads: one seeding often merges two tight groups and splits the loose one
    rng = np.random.default_rng(4)
    d = 16
    centres = np.linalg.qr(rng.normal(size=(d, d)))[0][:5]
    spread = np.array([0.02, 0.02, 0.6, 0.05, 0.4])
    truth = np.repeat(np.arange(5), 12)
    X = centres[truth] + spread[truth, None] * rng.normal(size=(len(truth), d))
    objective = lambda r: float(np.sum(r.similarity))  # noqa: E731
    one = [spherical_kmeans(X, 5, KMeansConfig(seed=s, n_init=1)) for s in range(6)]
    many = [spherical_kmeans(X, 5, KMeansConfig(seed=s, n_init=10)) for s in range(6)]
    for a, b in zip(one, many):
        assert objective(b) >= objective(a) - 1e-4  # restart 0 is the single seeding
    assert min(map(objective, many)) >= max(map(objective, one)) - 1e-3 or max(map(objective, many)) > max(
        map(objective, one)
    )
    again = spherical_kmeans(X, 5, KMeansConfig(seed=2, n_init=10))
    np.testing.assert_array_equal(again.labels, many[2].labels)


def test_auto_restarts_shrink_with_the_problem_size():
    from every9d.clustering.kmeans import restarts

    assert restarts(100, 12, KMeansConfig()) == 10
    assert restarts(109_000, 1000, KMeansConfig()) == 1
    assert restarts(109_000, 1000, KMeansConfig(n_init=3)) == 3
    with pytest.raises(InputError, match="n_init"):
        restarts(10, 2, KMeansConfig(n_init=0))


def test_center_embeddings_removes_the_pools_mean_direction():
    from every9d.clustering import center_embeddings

    rng = np.random.default_rng(0)
    common = rng.normal(size=32)
    X = 5.0 * common + rng.normal(size=(20, 32))  # every pair has a high cosine: one shared direction
    U = X / np.linalg.norm(X, axis=1, keepdims=True)
    C = center_embeddings(X * rng.uniform(0.5, 3.0, size=(20, 1)))  # the rows' scale does not matter
    np.testing.assert_allclose(C, U - U.mean(0), atol=1e-6)
    np.testing.assert_allclose(C.mean(0), 0.0, atol=1e-6)
    cos = lambda A: (A / np.linalg.norm(A, axis=1, keepdims=True)) @ (A / np.linalg.norm(A, axis=1, keepdims=True)).T  # noqa: E731
    off = ~np.eye(20, dtype=bool)
    assert cos(U)[off].min() > 0.8 and abs(cos(C)[off].mean()) < 0.1  # centred cosines spread around 0
    # nothing to centre on: one video, or identical ones, come back as unit rows
    np.testing.assert_allclose(center_embeddings(X[:1]), U[:1], atol=1e-6)
    np.testing.assert_allclose(center_embeddings(np.repeat(X[:1], 3, axis=0)), np.repeat(U[:1], 3, axis=0), atol=1e-6)


def _tight_pair_and_wide_pair(seed: int):
    """Four categories of 10 videos: two tight ones close to each other (cosine ~0.95 between their
    centres) and two whose videos vary widely along a direction of their own (a laptop's opening)."""
    rng = np.random.default_rng(seed)
    identity = np.eye(32)
    centres = [identity[0], identity[0] * np.sqrt(1 - 0.3**2) + 0.3 * identity[1], identity[2], identity[3]]
    rows, cats = [], []
    for c, centre in enumerate(centres):
        X = centre + 0.03 * rng.normal(size=(10, 32))
        if c >= 2:
            X += 0.8 * rng.normal(size=(10, 1)) * identity[2 + c]
        rows.append(X)
        cats += [c] * 10
    return np.concatenate(rows), cats


def test_whiten_embeddings_equalises_the_leading_directions_by_the_shrunk_variances():
    from every9d.clustering import whiten_embeddings

    rng = np.random.default_rng(1)
    scales = np.array([5.0, 3.0, 2.0, 1.0, 0.5, 0.1])

    def expected_covariance(X):  # independent reference: numpy's covariance eigenvalues, not an SVD
        lam = np.sort(np.linalg.eigvalsh(np.cov(X.T, bias=True)))[::-1][:3]
        return np.diag(lam / (lam + 0.5 * lam.mean()))

    # N <= D goes through the SVD of the rows, N > D through the D x D covariance: both must whiten
    for n in (5, 6, 40, 400):
        X = rng.normal(size=(n, 6)) * scales + 7.0
        W = whiten_embeddings(X, 3, shrink=0.5).astype(np.float64)
        assert W.shape == (n, 3)
        np.testing.assert_allclose(W.mean(0), 0.0, atol=1e-5)
        np.testing.assert_allclose(np.cov(W.T, bias=True), expected_covariance(X), atol=1e-5)
    # fewer directions than asked for: the rank; identical rows: returned as they are
    assert whiten_embeddings(X[:3], 10).shape == (3, 2)
    np.testing.assert_allclose(whiten_embeddings(np.ones((4, 6)), 3), np.ones((4, 6)))
    with pytest.raises(InputError, match="dims"):
        whiten_embeddings(X, 0)


def test_whitening_separates_two_tight_categories_that_centred_kmeans_merges():
    from every9d.clustering import clustering_space
    from every9d.clustering.purity import ari

    for seed in range(4):
        X, cats = _tight_pair_and_wide_pair(seed)
        centred = spherical_kmeans(clustering_space(X, 4, KMeansConfig()), 4, KMeansConfig()).labels
        whitened_cfg = KMeansConfig(whiten="all", whiten_dims=1.25)
        E = clustering_space(X, 4, whitened_cfg)
        assert E.shape == (40, 5)  # ceil(1.25 * 4) directions
        whitened = spherical_kmeans(E, 4, whitened_cfg).labels
        # centred, k-means splits a wide category and merges the tight pair; whitened, it finds the four
        assert ari(cats, centred) < 0.9
        assert ari(cats, whitened) == pytest.approx(1.0)


def test_kmeans_config_checks_the_whitening_settings():
    from every9d.clustering.kmeans import whitens

    with pytest.raises(InputError, match="whiten_dims"):
        KMeansConfig(whiten_dims=0.0)
    with pytest.raises(InputError, match="whiten"):
        KMeansConfig(whiten="second")  # type: ignore[arg-type]
    assert [whitens(KMeansConfig(whiten=w), i) for w in ("off", "first", "all") for i in (1, 2)] == [
        False,
        False,
        True,
        False,
        True,
        True,
    ]
    with pytest.raises(InputError, match="whiten_shrink"):
        KMeansConfig(whiten_shrink=0.0)
