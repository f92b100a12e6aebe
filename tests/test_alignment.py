"""Cross-instance alignment: math pieces against independent references, end-to-end recovery of
known similarities on synthetic featured surfaces, ablations that must fail, failure modes."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from every9d.alignment import AlignConfig, align, align_many
from every9d.alignment.confidence import confidence_from_features, fit_logistic
from every9d.alignment.correspondences import correspondences, cycle_weights
from every9d.alignment.distances import DistanceField, Objective, fit_basis, set_distance, subsample_views
from every9d.alignment.ransac import axis_hypotheses, distinct_top, umeyama_batch
from every9d.alignment.refine import refine
from every9d.alignment.synthetic_surfaces import make_instance, true_ref_from_src
from every9d.errors import InputError
from every9d.features.featured_surface import FeaturedSurface
from every9d.geometry import Similarity, geodesic_angle, random_rotations, umeyama

seeds = st.integers(0, 2**31 - 1)
FAST = dict(n_hypotheses=300)


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread():
    # the test machine is shared: intra-op threads only add contention for these small problems
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def rot_err_deg(a, gt):
    return float(np.degrees(geodesic_angle(a.ref_from_src.R, gt.R)))


# ---------------------------------------------------------------- math pieces


@settings(max_examples=25, deadline=None)
@given(seeds)
def test_umeyama_batch_matches_numpy_reference(seed):
    rng = np.random.default_rng(seed)
    H, n = 4, 6
    src = rng.normal(size=(H, n, 3))
    dst = rng.normal(size=(H, n, 3))
    w = rng.uniform(0.1, 1.0, size=(H, n))
    R, t, s, ok = umeyama_batch(torch.tensor(src), torch.tensor(dst), torch.tensor(w))
    assert ok.all()
    for h in range(H):
        R0, t0, s0 = umeyama(src[h], dst[h], w[h])
        np.testing.assert_allclose(R[h].numpy(), R0, atol=1e-8)
        np.testing.assert_allclose(t[h].numpy(), t0, atol=1e-8)
        assert abs(float(s[h]) - s0) < 1e-8


def test_umeyama_batch_flags_collinear_samples():
    line = torch.tensor([[[0.0, 0, 0], [1, 1, 1], [2, 2, 2], [3, 3, 3]]], dtype=torch.float64)
    _, _, _, ok = umeyama_batch(line, line + 1)
    assert not ok.any()


def test_select_views_spreads_evenly_and_keeps_validity():
    V, K, D = 3, 10, 2
    f = np.arange(V * K * D, dtype=np.float32).reshape(V, K, D)
    valid = np.zeros((V, K), bool)
    valid[0, :] = True  # 10 valid -> 4 kept at ranks 0, 2, 5, 7
    valid[1, [1, 4]] = True  # 2 valid -> both kept
    out, keep = subsample_views(f, valid, 4)
    assert out.shape == (V, 4, D)
    np.testing.assert_array_equal(out[0, :, 0], f[0, [0, 2, 5, 7], 0])
    np.testing.assert_array_equal(keep[1], [True, True, False, False])
    np.testing.assert_array_equal(out[1, :2, 0], f[1, [1, 4], 0])
    assert not keep[2].any() and np.all(out[2] == 0)


@settings(max_examples=20, deadline=None)
@given(seeds)
def test_set_distance_matches_bruteforce_formula(seed):
    rng = np.random.default_rng(seed)
    Va, Vb, K, D = 5, 4, 3, 6
    fa, fb = rng.normal(size=(Va, K, D)), rng.normal(size=(Vb, K, D))
    va, vb = rng.random((Va, K)) < 0.7, rng.random((Vb, K)) < 0.7
    va[0] = False  # an unobserved vertex
    got = set_distance(
        torch.tensor(fa, dtype=torch.float32),
        torch.tensor(va),
        torch.tensor(fb, dtype=torch.float32),
        torch.tensor(vb),
        chunk_rows=2,
    ).numpy()
    for i in range(Va):
        for j in range(Vb):
            A, B = fa[i][va[i]], fb[j][vb[j]]
            if len(A) == 0 or len(B) == 0:
                assert np.isinf(got[i, j])
                continue
            d = np.linalg.norm(A[:, None] - B[None], axis=-1)
            want = (d.min(1).sum() + d.min(0).sum()) / (len(A) + len(B))
            assert abs(got[i, j] - want) < 1e-4 * max(1, want)


def test_pca_basis_keeps_distances_within_the_spanned_subspace():
    rng = np.random.default_rng(0)
    low = rng.normal(size=(200, 5)) @ rng.normal(size=(5, 40))  # rank 5 in 40 dims
    f = low[:, None, :].astype(np.float32)
    basis = fit_basis(f, np.ones((200, 1), bool), pca_dim=5, normalize=False)
    y = basis.apply(low)
    d_in = np.linalg.norm(low[:20, None] - low[None, :20], axis=-1)
    d_out = np.linalg.norm(y[:20, None] - y[None, :20], axis=-1)
    np.testing.assert_allclose(d_out, d_in, rtol=1e-3, atol=1e-3)
    assert fit_basis(f, np.ones((200, 1), bool), pca_dim=0).components is None


def test_distance_field_is_within_node_spacing_of_exact():
    rng = np.random.default_rng(1)
    P = torch.tensor(rng.uniform(-0.5, 0.5, size=(300, 3)), dtype=torch.float32)
    field = DistanceField(P, resolution=32)
    q = torch.tensor(rng.uniform(-1.2, 1.2, size=(1, 500, 3)), dtype=torch.float32)
    exact = torch.cdist(q[0], P).min(1).values
    approx = field(q)[0]
    spacing = 2 * field.L / 31
    inside = (q[0].abs() <= field.L).all(1)
    err = (approx - exact).abs()
    # trilinear interpolation of a 1-Lipschitz function: error <= distance to the cell's farthest node
    assert float(err[inside].max()) <= np.sqrt(3) * spacing
    assert float(err[inside].mean()) < 0.25 * spacing
    # outside: distance to the grid plus the field there, an upper bound of the exact distance
    out = ~inside
    outside = (q[0] - q[0].clamp(-field.L, field.L)).norm(dim=1)
    assert out.sum() > 50
    assert bool((approx[out] >= exact[out] - np.sqrt(3) * spacing).all())
    assert bool((approx[out] <= exact[out] + 2 * outside[out] + np.sqrt(3) * spacing).all())


def _toy_objective(rng, n=80, noise=0.0):
    x = torch.tensor(rng.uniform(-0.4, 0.4, size=(n, 3)), dtype=torch.float32)
    R = torch.tensor(random_rotations(1, rng)[0], dtype=torch.float32)
    y = (
        1.3 * x @ R.T
        + torch.tensor([0.1, -0.2, 0.05])
        + noise * torch.randn(n, 3, generator=torch.Generator().manual_seed(0))
    )
    idx = torch.arange(n)
    w = torch.ones(n)
    obj = Objective(x, y, idx, idx, w, w, w, w, 0.2, DistanceField(x), DistanceField(y))
    return obj, R, torch.tensor([0.1, -0.2, 0.05]), torch.tensor(1.3)


def test_objective_is_zero_at_the_truth_and_coarse_agrees_with_exact():
    obj, R, t, s = _toy_objective(np.random.default_rng(2))
    tot, geo, app = obj.evaluate(R[None], t[None], s[None])
    assert float(tot) < 1e-4 and float(app) < 1e-4
    Rs = torch.tensor(random_rotations(20, 3), dtype=torch.float32)
    ts, ss = torch.zeros(20, 3), torch.ones(20)
    exact = obj.evaluate(Rs, ts, ss)[0]
    coarse = obj.evaluate(Rs, ts, ss, coarse=True)[0]
    assert float((exact - coarse).abs().max()) < 0.05
    assert float(exact.min()) > 0.05  # random rotations are far from the truth


def test_refinement_recovers_from_a_perturbed_start_and_never_worsens():
    obj, R, t, s = _toy_objective(np.random.default_rng(4))
    # a 10-degree perturbation about a random axis
    ax = torch.tensor([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    from every9d.alignment.refine import skew

    R0 = torch.linalg.matrix_exp(skew(ax * np.radians(10.0))) @ R
    start = obj.evaluate(R0[None], (t + 0.03)[None], (s * 1.05)[None])[0]
    Rr, tr, sr, tot = refine(obj, R0[None], (t + 0.03)[None], (s * 1.05)[None], steps=150, lr=0.01)
    assert float(tot[0]) <= float(start[0])
    assert np.degrees(geodesic_angle(Rr[0].double().numpy(), R.double().numpy())) < 1.0
    assert abs(float(sr[0]) / 1.3 - 1) < 0.01


def test_axis_hypotheses_contain_the_true_rotation_for_a_generic_cloud():
    rng = np.random.default_rng(6)
    x = torch.tensor(rng.normal(size=(400, 3)) * [3.0, 2.0, 1.0], dtype=torch.float64)
    Rt = torch.tensor(random_rotations(1, rng)[0])
    y = 0.5 * x @ Rt.T + 1.0
    R, t, s = axis_hypotheses(x, y)
    errs = [np.degrees(geodesic_angle(R[i].numpy(), Rt.numpy())) for i in range(24)]
    assert min(errs) < 1.0 and abs(float(s[0]) - 0.5) < 1e-6


def test_distinct_top_skips_near_duplicates():
    R = torch.tensor(np.stack([np.eye(3), np.eye(3), random_rotations(1, 7)[0]]), dtype=torch.float32)
    chosen = distinct_top(R, torch.tensor([0.1, 0.2, 0.3]), k=3, min_angle_deg=30)
    assert chosen == [0, 2]


def test_fit_logistic_recovers_known_coefficients():
    rng = np.random.default_rng(8)
    X = rng.normal(size=(4000, 2))
    w = np.array([0.5, 2.0, -1.0])
    y = rng.random(4000) < 1 / (1 + np.exp(-(w[0] + X @ w[1:])))
    got = fit_logistic(X, y, l2=0.0)
    np.testing.assert_allclose(got, w, atol=0.25)
    p = confidence_from_features(np.zeros(4), (0.0, 1, 1, 1, 1))
    assert abs(float(p) - 0.5) < 1e-12


def test_config_rejects_bad_values():
    with pytest.raises(InputError, match="appearance_weight"):
        AlignConfig(appearance_weight=1.5)
    with pytest.raises(InputError, match="n_hypotheses"):
        AlignConfig(n_hypotheses=0)


# ---------------------------------------------------------------- cycle weights


def test_cycle_weights_downweight_wrong_correspondences():
    ref = make_instance("lshape", 11, random_pose=False)
    src = make_instance("lshape", 12, random_pose=False, unobserved_fraction=0.0)
    # corrupt a third of the source's features: those vertices get arbitrary feature NNs
    rng = np.random.default_rng(0)
    bad = rng.random(src.surface.n_vertices) < 0.33
    src.surface.features[bad] = rng.normal(size=src.surface.features[bad].shape) * 0.7
    cfg = AlignConfig()
    from every9d.alignment.align import prepare_reference, prepare_surface

    pr = prepare_reference(ref.surface, cfg)
    ps = prepare_surface(src.surface, cfg, pr.basis)
    dist = set_distance(ps.feats, ps.valid, pr.surface.feats, pr.surface.valid)
    corr = correspondences(dist, ps.points, pr.surface.points)
    w = cycle_weights(corr.c_src, cfg.tau).numpy()
    # a correspondence is wrong if a(i) is far from i's true counterpart (same canonical frame here)
    X = src.surface.vertices.astype(np.float64)
    Y = ref.surface.vertices.astype(np.float64)
    wrong = np.linalg.norm(X - Y[corr.a.numpy()], axis=1) > 0.2 * np.linalg.norm(ref.extent)
    assert wrong[bad].mean() > 0.5 and (~wrong[~bad]).mean() > 0.6
    assert w[wrong].mean() < w[~wrong].mean() - 0.05
    # the sharper sampling weights separate them much more
    ws = np.exp(-corr.c_src.numpy() / cfg.sample_tau)
    assert ws[wrong].mean() < 0.5 * ws[~wrong].mean()


# ---------------------------------------------------------------- end to end


@pytest.mark.parametrize("family,seed", [("mug", 0), ("lshape", 1), ("chair", 2)])
def test_align_recovers_a_random_similarity_on_a_partial_noisy_instance(family, seed):
    ref = make_instance(family, 100 + seed)
    src = make_instance(family, 200 + seed, drop_side=(2, -1, 0.12), unit_range=(0.5, 2.0))
    gt = true_ref_from_src(src, ref)
    a = align(src.surface, ref.surface, AlignConfig(**FAST))
    assert a.ok, a.reason
    assert a.ref_from_src.name == f"world:{ref.surface.video_id}_from_world:{src.surface.video_id}" == gt.name
    assert rot_err_deg(a, gt) < 4.0
    assert abs(a.ref_from_src.scale / gt.scale - 1) < 0.04
    # the mapped source box centre lands on the reference's box centre (within 5% of its size)
    c_src = src.world_from_obj.t
    assert np.linalg.norm(a.ref_from_src.apply(c_src) - ref.world_from_obj.t) < 0.05 * np.linalg.norm(ref.extent)
    assert 0 <= a.confidence <= 1 and a.timings["total"] > 0


def test_appearance_disambiguates_what_geometry_gets_wrong():
    """A box whose source proportions make a 90-degree turn the best geometric fit: geometry only
    (alpha=0) takes the turn, the default objective keeps the appearance-consistent alignment."""
    ref = make_instance("box", 10, proportions=np.array([1.0, 1.0, 1.0]))
    src = make_instance("box", 20, proportions=np.array([0.8, 1.25, 1.0]), drop_side=(2, -1, 0.1))
    gt = true_ref_from_src(src, ref)
    geo_only = align(src.surface, ref.surface, AlignConfig(appearance_weight=0.0, **FAST))
    default = align(src.surface, ref.surface, AlignConfig(**FAST))
    assert rot_err_deg(geo_only, gt) > 60.0
    assert rot_err_deg(default, gt) < 5.0
    assert geo_only.geo < default.geo  # geometry alone really prefers the wrong answer


def test_place_rotations_scores_a_given_rotation_as_align_would():
    """The truth's rotation, placed and refined, scores no worse than the chosen alignment (it is the
    truth) and close to it, lands on the true similarity, and a 180-degree turn about the reference's
    LEFT axis scores worse: the objective, not the search, would have to be at fault for a flip."""
    from every9d.alignment.align import place_rotations

    ref = make_instance("mug", 101)
    src = make_instance("mug", 201, drop_side=(2, -1, 0.12), unit_range=(0.5, 2.0))
    gt = true_ref_from_src(src, ref)
    cfg = AlignConfig(**FAST)
    a = align(src.surface, ref.surface, cfg)
    left = ref.world_from_obj.R[:, 0]
    flip = 2 * np.outer(left, left) - np.eye(3)  # 180 degrees about LEFT, in the reference's world
    truth, flipped = place_rotations(src.surface, ref.surface, [gt.R, flip @ gt.R], cfg)
    assert truth.ref_from_src.name == gt.name
    c = np.clip((np.trace(truth.ref_from_src.R.T @ gt.R) - 1) / 2, -1, 1)
    assert np.degrees(np.arccos(c)) < 4.0 and abs(truth.ref_from_src.scale / gt.scale - 1) < 0.05
    assert truth.total <= a.total * 1.05 + 1e-6
    assert flipped.total > 1.5 * truth.total


def test_top_reversed_turns_the_pose_about_a_horizontal_object_axis_and_back():
    """From the true alignment, the second opinion is the pose with its TOP reversed (a half turn about
    the object's LEFT or BACK axis, refined: within a few degrees of one); from that flipped alignment,
    it comes back to the truth. So a verifier offered it takes a TOP-reversed result back in one key."""
    from every9d.alignment.align import top_reversed

    ref = make_instance("mug", 103)
    src = make_instance("mug", 203)
    gt = true_ref_from_src(src, ref)
    Q = ref.world_from_obj.R
    cfg = AlignConfig(**FAST)
    alt = top_reversed(src.surface, ref.surface, gt, Q, cfg)
    # the propagated object frames: P = A^T Q (world:<src>_from_obj), the residual obj_from_obj is P^T P'
    P, P_alt = gt.R.T @ Q, alt.ref_from_src.R.T @ Q
    resid = P.T @ P_alt
    assert np.degrees(geodesic_angle(resid, np.eye(3))) > 170
    assert resid[2, 2] < -0.98  # TOP reversed: a half turn about a horizontal object axis
    back = top_reversed(src.surface, ref.surface, alt.ref_from_src, Q, cfg)
    assert np.degrees(geodesic_angle(back.ref_from_src.R, gt.R)) < 5
    assert back.total < alt.total


def test_geo_cap_bounds_every_geometric_distance():
    from every9d.alignment.align import place_rotations

    ref = make_instance("mug", 102)
    src = make_instance("mug", 202)
    flip = np.diag([1.0, -1.0, -1.0])
    plain, capped = (
        place_rotations(src.surface, ref.surface, [flip], AlignConfig(geo_cap=cap, refine_steps=0))[0]
        for cap in (None, 0.01)
    )
    assert plain.geo > 0.02 and capped.geo <= 0.01 + 1e-7
    with pytest.raises(InputError, match="geo_cap"):
        AlignConfig(geo_cap=0.0)


def test_align_many_reuses_the_reference_and_matches_align():
    ref = make_instance("lshape", 31)
    srcs = [make_instance("lshape", 32 + i).surface for i in range(2)]
    cfg = AlignConfig(**FAST)
    many = align_many(srcs, ref.surface, cfg)
    single = align(srcs[1], ref.surface, cfg)
    np.testing.assert_allclose(many[1].ref_from_src.matrix, single.ref_from_src.matrix, atol=1e-5)
    assert many[0].src_id == srcs[0].video_id


def _surface(vertices, features=None, valid=None, vid="s"):
    V = len(vertices)
    f = np.ones((V, 2, 4), np.float32) if features is None else features
    v = np.ones((V, 2), bool) if valid is None else valid
    return FeaturedSurface(
        vid, np.asarray(vertices, np.float32), np.zeros((0, 3), np.int64), f, v, np.zeros((0, 3), np.float32)
    )


def test_failure_modes_are_reported_not_raised():
    ref = make_instance("lshape", 41).surface
    good = make_instance("lshape", 42).surface
    rng = np.random.default_rng(0)
    nan_v = make_instance("lshape", 43).surface
    nan_v.vertices[3] = np.nan
    nan_f = make_instance("lshape", 44).surface
    i, k = np.argwhere(nan_f.valid)[0]
    nan_f.features[i, k, 0] = np.nan
    t = np.linspace(0, 1, 100)[:, None]
    collinear = _surface(t * np.array([[1.0, 2.0, 3.0]]), vid="line")
    few = _surface(rng.normal(size=(5, 3)), vid="few")
    unobserved = _surface(rng.normal(size=(100, 3)), valid=np.zeros((100, 2), bool), vid="dark")
    wrong_dim = _surface(rng.normal(size=(100, 3)), features=np.ones((100, 2, 7), np.float32), vid="dim")
    out = align_many([good, nan_v, nan_f, collinear, few, unobserved, wrong_dim], ref, AlignConfig(**FAST))
    assert out[0].ok
    expect = ["NaN", "NaN", "collinear", "too few vertices", "no observed features", "feature dimension"]
    for a, word in zip(out[1:], expect):
        assert not a.ok and word in a.reason, (a.reason, word)
        assert a.ref_from_src is None and a.confidence == 0.0
    bad_ref = align(good, collinear, AlignConfig(**FAST))
    assert not bad_ref.ok and "reference" in bad_ref.reason


def test_confidence_is_higher_for_correct_than_for_wrong_alignments():
    cfg = AlignConfig(**FAST)
    right, wrong = [], []
    for k in range(3):
        ref = make_instance("chair", 300 + k)
        src = make_instance("chair", 400 + k, drop_side=(2, -1, 0.1))
        a = align(src.surface, ref.surface, cfg)
        assert rot_err_deg(a, true_ref_from_src(src, ref)) < 10
        right.append(a.confidence)
        # a box with proportions that favour a turn and a feature field unrelated to the reference's
        refb = make_instance("box", 500 + k, proportions=np.array([1.0, 1.0, 1.0]))
        srcb = make_instance("box", 600 + k, proportions=np.array([0.8, 1.25, 1.0]), feature_seed=99)
        b = align(srcb.surface, refb.surface, cfg)
        assert rot_err_deg(b, true_ref_from_src(srcb, refb)) > 30
        wrong.append(b.confidence)
    assert np.mean(right) > np.mean(wrong) + 0.2
    assert min(right) > max(wrong)


def test_alignment_is_deterministic_for_a_seed():
    ref = make_instance("mug", 51)
    src = make_instance("mug", 52)
    a1 = align(src.surface, ref.surface, AlignConfig(seed=3, **FAST))
    a2 = align(src.surface, ref.surface, AlignConfig(seed=3, **FAST))
    np.testing.assert_array_equal(a1.ref_from_src.matrix, a2.ref_from_src.matrix)
    d = a1.to_dict()
    assert (
        d["ok"]
        and Similarity.from_dict(d["ref_from_src"]).name
        == a1.ref_from_src.name
        == f"world:{ref.surface.video_id}_from_world:{src.surface.video_id}"
    )


def test_surfaces_reduced_by_a_per_video_pca_are_mapped_back_before_aligning():
    ref = make_instance("lshape", 61)
    src = make_instance("lshape", 62)
    gt = true_ref_from_src(src, ref)
    s = src.surface
    obs = s.features[s.valid]
    mean = obs.mean(0)
    basis = np.linalg.svd(obs - mean, full_matrices=False)[2][:24]  # (d, D), as features.projection stores it
    reduced = np.zeros(s.features.shape[:2] + (24,), np.float32)
    reduced[s.valid] = (obs - mean) @ basis.T
    video_pca = FeaturedSurface(
        s.video_id,
        s.vertices,
        s.faces,
        reduced,
        s.valid,
        s.object_points,
        {"pca_mode": "video", "pca_mean": mean.tolist(), "pca_basis": basis.tolist()},
    )
    a = align(video_pca, ref.surface, AlignConfig(**FAST))
    assert a.ok, a.reason
    assert rot_err_deg(a, gt) < 5
    # without the basis the 24-dim features cannot be compared with the reference's 64
    bare = FeaturedSurface(s.video_id, s.vertices, s.faces, reduced, s.valid, s.object_points, {})
    b = align(bare, ref.surface, AlignConfig(**FAST))
    assert not b.ok and "feature dimension" in b.reason


def test_the_mug_of_the_alignment_surfaces_is_the_synthetic_worlds_mug():
    """One name, one meaning: both synthetic mugs put the handle at +BACK (the rule's grab side)."""
    from every9d.alignment.synthetic_surfaces import family_mesh
    from every9d.data.synthetic import make_object

    def handle_side(mesh):
        # the box reaches further out on the handle's side than the body's mass does: the box centre
        # sits between the body and the handle
        c = (mesh.bounds[0] + mesh.bounds[1]) / 2 - np.asarray(mesh.center_mass)
        return int(np.argmax(np.abs(c))), float(np.sign(c[np.argmax(np.abs(c))]))

    assert handle_side(family_mesh("mug")) == (1, 1.0)
    assert handle_side(make_object("mug", np.random.default_rng(0)).mesh) == (1, 1.0)


def _with_channel_sets(surface, informative: str, seed: int):
    """`surface` with two channel sets (meta "channels"): its own features in `informative`, noise of the
    same shape (no correspondence to find) in the other."""
    from dataclasses import replace

    f = np.asarray(surface.features, np.float32)
    noise = np.random.default_rng(seed).standard_normal(f.shape).astype(np.float32) * (f != 0).any(-1, keepdims=True)
    sets = {"plain": f, "pooled": noise} if informative == "plain" else {"plain": noise, "pooled": f}
    D = f.shape[2]
    meta = dict(surface.meta or {}, channels={"plain": [0, D], "pooled": [D, 2 * D]})
    return replace(surface, features=np.concatenate([sets["plain"], sets["pooled"]], axis=2), meta=meta)


@pytest.mark.parametrize("informative", ["plain", "pooled"])
def test_pooled_choice_keeps_the_channel_set_whose_correspondences_hold(informative):
    """Of the two channel sets' alignments the one with more inliers is kept (here the set carrying
    the features; the other is noise), the other's placement is its alternative, and the result
    survives the pair file's round trip. Without the option the same surfaces align on all channels."""
    from every9d.alignment.align import Alignment, channel_view

    ref, src = make_instance("mug", 104), make_instance("mug", 204)
    gt = true_ref_from_src(src, ref)
    r2, s2 = _with_channel_sets(ref.surface, informative, 1), _with_channel_sets(src.surface, informative, 2)
    assert channel_view(r2, informative).features.shape == ref.surface.features.shape
    assert channel_view(ref.surface, "plain") is ref.surface  # no channel sets: the surface itself
    a = align(s2, r2, AlignConfig(**FAST, pooled_choice="inliers"))
    assert a.ok and a.channels == informative and a.alternative is not None
    assert rot_err_deg(a, gt) < 10
    alone = align(channel_view(s2, informative), channel_view(r2, informative), AlignConfig(**FAST))
    assert np.allclose(alone.ref_from_src.R, a.ref_from_src.R) and alone.inlier_fraction == a.inlier_fraction
    back = Alignment.from_dict(a.to_dict())
    assert back.channels == informative and np.allclose(back.alternative.R, a.alternative.R)
    old = {k: v for k, v in a.to_dict().items() if k not in ("channels", "alternative")}
    assert Alignment.from_dict(old).channels == "" and Alignment.from_dict(old).alternative is None
    plain_cfg = align(s2, r2, AlignConfig(**FAST))
    assert plain_cfg.channels == "" and plain_cfg.alternative is None


def test_second_placement_offers_the_other_channel_set_only_where_it_differs():
    from dataclasses import replace

    from every9d.alignment.align import second_placement

    ref, src = make_instance("mug", 105), make_instance("mug", 205)
    gt = true_ref_from_src(src, ref)
    Q = ref.world_from_obj.R
    cfg = AlignConfig(**FAST)
    a = align(src.surface, ref.surface, cfg)
    turned = replace(gt, R=gt.R @ np.diag([-1.0, -1.0, 1.0]))  # 180 degrees off
    other = second_placement(src.surface, ref.surface, replace(a, alternative=turned, channels="plain"), Q, cfg)
    assert other.kind == "other channels" and np.allclose(other.ref_from_src.R, turned.R) and np.isnan(other.total)
    close = replace(a, alternative=a.ref_from_src)  # the same placement: the TOP reversal instead
    top = second_placement(src.surface, ref.surface, close, Q, cfg)
    assert top.kind == "top reversed" and np.isfinite(top.total)
    P, P_alt = a.ref_from_src.R.T @ Q, top.ref_from_src.R.T @ Q
    assert (P.T @ P_alt)[2, 2] < -0.9


def test_up_gate_keeps_the_plain_alignment_where_the_pooled_one_claims_the_same_pose():
    """ "up-gated": the pooled alignment wins on inliers only where it turns the source's up away from the
    reference's (the videos show the object in different poses); where it keeps up as up, the plain one,
    whose in-plane cue is right for two videos in the same pose, is kept. Without ups it is the inlier rule."""
    from every9d.alignment.align import Alignment, choose_by_channels
    from every9d.geometry.rotations import rotation_about

    def alignment(R, inliers):
        T = Similarity(R=R, t=np.zeros(3), scale=1.0, dst="world:r", src="world:s")
        return Alignment(ok=True, ref_from_src=T, inlier_fraction=inliers)

    up = np.array([0.0, 0.0, 1.0])
    spin = rotation_about(up, np.radians(90))  # keeps up as up: the same pose, turned on the table
    tilt = rotation_about(np.array([1.0, 0.0, 0.0]), np.radians(90))  # lays the object down
    for pooled_R, expected in ((spin, "plain"), (tilt, "pooled")):
        by = {"plain": alignment(np.eye(3), 0.4), "pooled": alignment(pooled_R, 0.6)}
        chosen = choose_by_channels(by, up, up, 30.0)
        assert chosen.channels == expected
        other = by["pooled" if expected == "plain" else "plain"]
        assert np.allclose(chosen.alternative.R, other.ref_from_src.R)
    ungated = choose_by_channels({"plain": alignment(np.eye(3), 0.4), "pooled": alignment(spin, 0.6)}, up, up, None)
    assert ungated.channels == "pooled"
    no_up = choose_by_channels({"plain": alignment(np.eye(3), 0.4), "pooled": alignment(spin, 0.6)}, None, up, 30.0)
    assert no_up.channels == "pooled"
    plain_wins = choose_by_channels({"plain": alignment(np.eye(3), 0.7), "pooled": alignment(tilt, 0.6)}, up, up, 30.0)
    assert plain_wins.channels == "plain"
    with pytest.raises(InputError, match="pooled_choice"):
        AlignConfig(pooled_choice="yes")


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_objective_nearest_neighbours_are_the_brute_force_ones(seed):
    """The k-d tree neighbours of the refinement equal the argmin of exact float64 distances."""
    rng = np.random.default_rng(seed)
    xs = torch.as_tensor(rng.normal(size=(90, 3)), dtype=torch.float32)
    yr = torch.as_tensor(rng.normal(size=(70, 3)), dtype=torch.float32)
    Tx = torch.as_tensor(rng.normal(size=(4, 90, 3)), dtype=torch.float32)
    ones = torch.ones(90)
    obj = Objective(
        xs,
        yr,
        -torch.ones(90, dtype=torch.long),
        -torch.ones(70, dtype=torch.long),
        ones,
        ones[:70],
        ones,
        ones[:70],
        0.0,
    )
    fwd, bwd = obj._nearest(Tx, yr)
    d = ((Tx.double()[:, :, None] - yr.double()[None, None]) ** 2).sum(-1)  # (H, Vs, Vr)
    assert torch.equal(fwd, d.argmin(2)) and torch.equal(bwd, d.argmin(1))
    assert fwd.shape == (4, 90) and bwd.shape == (4, 70)


def test_a_surface_aligned_again_reuses_its_geometry_and_gets_the_same_result():
    """`prepare_surface` keeps a surface's distance field and shape for its next partner; a changed
    surface is recomputed, and nothing about the alignment depends on the reuse."""
    import importlib

    align_module = importlib.import_module("every9d.alignment.align")
    ref = make_instance("mug", 101).surface
    src = make_instance("mug", 201, drop_side=(2, -1, 0.12)).surface
    cfg = AlignConfig(n_hypotheses=200, refine_steps=10)
    align_module._GEOMETRY.clear()
    first = align(src, ref, cfg)
    assert id(src) in align_module._GEOMETRY and id(ref) in align_module._GEOMETRY
    field = align_module._GEOMETRY[id(src)][2][3]
    second = align(src, ref, cfg)
    assert align_module._GEOMETRY[id(src)][2][3] is field  # reused, not rebuilt
    align_module._GEOMETRY.clear()
    fresh = align(src, ref, cfg)
    for a in (second, fresh):
        assert np.array_equal(a.ref_from_src.R, first.ref_from_src.R) and a.total == first.total
    src.vertices = src.vertices * 1.5  # changed in place: recomputed
    align(src, ref, cfg)
    assert align_module._GEOMETRY[id(src)][2][3] is not field
    del src
    import gc

    gc.collect()
    assert len(align_module._GEOMETRY) == 1  # only the reference's entry is left


def test_pose_confidence_is_the_pose_model_over_the_pair_statistics_and_the_reversal_gap():
    """`pose_confidence_of` (the align stage's): the TOP reversal of the chosen alignment, and the pose model
    on the pair's seven statistics plus its gap; a mug, whose handle tells its ends apart, has a clear gap,
    and the same statistics with a zero gap (a reversal as good as the choice) are less confident."""
    from every9d.alignment.confidence import confidence_from_features, pose_confidence
    from every9d.pipeline.tasks import pose_confidence_of

    ref = make_instance("mug", 103)
    src = make_instance("mug", 203)
    cfg = AlignConfig(**FAST)
    a = align(src.surface, ref.surface, cfg)
    reversal, conf = pose_confidence_of(src.surface, ref.surface, a, ref.world_from_obj, cfg)
    gap = reversal.total - a.total
    assert gap > 0.01  # the reversal fits clearly worse
    x = np.append(a.confidence_features(), gap)
    assert conf == pytest.approx(float(confidence_from_features(x, cfg.pose_confidence_weights)))
    assert pose_confidence(a.confidence_features(), 0.0, cfg.pose_confidence_weights) < conf
    assert np.isnan(pose_confidence(a.confidence_features(), float("nan"), cfg.pose_confidence_weights))
