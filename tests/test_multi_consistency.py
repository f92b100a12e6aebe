"""Multi-reference alignment and the cluster cycle-consistency checks, on synthetic featured surfaces."""

import numpy as np
import pytest

from every9d.alignment import AlignConfig
from every9d.alignment.align import Alignment
from every9d.alignment.consistency import ConsistencyConfig, check_cluster, compare_placements, plan_checks
from every9d.alignment.multi import MultiConfig, align_to_references, choose, nearest_references, nearest_rows
from every9d.alignment.synthetic_surfaces import make_instance, true_ref_from_src
from every9d.errors import InputError
from every9d.geometry import Similarity, geodesic_angle

pytest.importorskip("torch")
pytest.importorskip("trimesh")

FAST = dict(n_hypotheses=200, refine_steps=15, rescore_top=8, top_k=2, field_resolution=24)


def _a(ref_id, conf, ok=True):
    return Alignment(ok=ok, ref_id=ref_id, confidence=conf, reason="" if ok else "failed")


def test_nearest_references_own_first_then_by_cosine():
    refs = {
        "a": np.array([1.0, 0, 0]),
        "b": np.array([0.0, 1, 0]),
        "c": np.array([0.7, 0.7, 0]),
        "d": np.array([0.7, 0.7, 0]),
    }
    e = np.array([1.0, 0.9, 0.0])
    assert nearest_references(e, refs, 3) == ["c", "d", "a"]  # c and d tie: by id
    assert nearest_references(e, refs, 2, own="a") == ["a", "c"]
    assert nearest_references(e, refs, 1, own="b") == ["b"]
    assert nearest_references(e, refs, 10) == ["c", "d", "a", "b"]
    with pytest.raises(InputError, match="own reference"):
        nearest_references(e, refs, 2, own="zz")
    with pytest.raises(InputError, match="m must be"):
        nearest_references(e, refs, 0)
    # a difference below the 9 digits `choose` compares is a tie, broken by id on every BLAS kernel
    near = {"b": np.array([1.0, 0.0]), "a": np.array([1.0, 2e-5])}  # cosines 1 and 1 - 2e-10
    assert nearest_references(np.array([1.0, 0.0]), near, 2) == ["a", "b"]
    with pytest.raises(InputError, match="nearest_references: cosine_similarities: a 2-d embedding against a 3-d"):
        nearest_references(e, {"x": np.array([1.0, 0.0])}, 1)


def test_nearest_rows_matches_a_full_sort_across_blocks_and_breaks_ties_by_index():
    rng = np.random.default_rng(3)
    Q, B = rng.normal(size=(37, 16)), rng.normal(size=(50, 16)) * rng.uniform(0.1, 5.0, size=(50, 1))
    Qn, Bn = Q / np.linalg.norm(Q, axis=1, keepdims=True), B / np.linalg.norm(B, axis=1, keepdims=True)
    want = np.argsort(-(Qn @ Bn.T), axis=1, kind="stable")[:, :4]  # cosine, not the inner product
    np.testing.assert_array_equal(nearest_rows(Q, B, 4, block=8), want)
    np.testing.assert_array_equal(nearest_rows(Q, B, 4, block=1000), want)
    assert nearest_rows(Q, B[:3], 10).shape == (37, 3)  # n capped by the bank
    dup = np.repeat(B[:1], 5, axis=0) * np.arange(1, 6)[:, None]  # five rows of one direction
    np.testing.assert_array_equal(nearest_rows(B[:1], dup, 3), [[0, 1, 2]])
    with pytest.raises(InputError, match="n must be"):
        nearest_rows(Q, B, 0)
    with pytest.raises(InputError, match="bank"):
        nearest_rows(Q, B[:, :5], 1)
    with pytest.raises(InputError, match="verified"):
        MultiConfig(verified=-1)


def test_choose_keeps_the_own_reference_above_the_threshold():
    c = [_a("own", 0.6), _a("x", 0.9), _a("y", 0.95, ok=False)]
    assert choose(c, keep_own_above=1.0) == 1  # the most confident ok candidate (y failed)
    assert choose(c, keep_own_above=0.5) == 0  # the own one is confident enough
    assert choose(c, keep_own_above=0.7) == 1
    assert choose([_a("own", 0.2, ok=False), _a("x", 0.1)], 0.5) == 1
    assert choose([_a("own", 0.0, ok=False), _a("x", 0.0, ok=False)], 0.5) == 0  # none ok: the first failure
    assert choose([_a("own", 0.3), _a("x", 0.3)], 1.0) == 0  # a tie goes to the earlier


def test_choose_keeps_the_own_reference_only_over_candidates_less_similar_than_it():
    # a board put with a book reference: the accepted board nearest to it is more similar than the book
    c = [_a("book", 0.79), _a("board", 0.89), _a("knife", 0.95)]
    sims = [0.74, 0.78, 0.70]
    assert choose(c, 0.5) == 0  # without similarities the own reference wins above the threshold
    assert choose(c, 0.5, sims) == 1  # the closer board competes; the farther knife does not
    assert choose(c, 0.5, [0.74, 0.70, 0.70]) == 0  # none closer: the own reference, as before
    assert choose(c, 0.5, [0.74, 0.74, 0.70]) == 1  # as similar as the own reference: competes
    assert choose(c, 0.9, sims) == 2  # below the threshold every ok candidate competes
    assert choose([_a("own", 0.8), _a("x", 0.8)], 0.5, [0.1, 0.9]) == 0  # a tie goes to the own one
    assert choose([_a("own", 0.8), _a("x", 0.9, ok=False)], 0.5, [0.1, 0.9]) == 0  # a failed one never wins
    with pytest.raises(InputError, match="similarities"):
        choose(c, 0.5, [0.1, 0.2])


def test_cosine_similarities_are_scale_free_and_rounded():
    from every9d.alignment.multi import cosine_similarities

    rng = np.random.default_rng(0)
    e, others = rng.normal(size=16), rng.normal(size=(3, 16))
    s = cosine_similarities(3.0 * e, [o * (i + 1) for i, o in enumerate(others)])
    ref = others @ e / np.linalg.norm(others, axis=1) / np.linalg.norm(e)
    assert np.allclose(s, ref, atol=1e-9) and all(round(x, 9) == x for x in s)
    assert cosine_similarities(e, [e])[0] == 1.0
    with pytest.raises(InputError, match="16-d"):
        cosine_similarities(e, [others[0, :5]])


def test_multi_reference_alignment_lets_a_misclustered_video_use_its_own_family():
    """A chair clustered with an L-shape: its own (cluster) reference is the L-shape; the nearest
    other reference is a chair. The alignment to the chair is right and more confident, and wins."""
    chair_ref = make_instance("chair", 1, video_id="chair_ref")
    l_ref = make_instance("lshape", 2, video_id="l_ref")
    src = make_instance("chair", 3, video_id="chair_src", drop_side=(2, -1, 0.1))
    cfg = AlignConfig(**FAST)
    m = align_to_references(
        src.surface,
        {"l_ref": l_ref.surface, "chair_ref": chair_ref.surface},
        cfg,
        MultiConfig(n_references=2, keep_own_above=1.0),
    )
    assert [a.ref_id for a in m.candidates] == ["l_ref", "chair_ref"]
    assert m.ok and m.reference_id == "chair_ref" and m.best is m.candidates[1]
    gt = true_ref_from_src(src, chair_ref)
    assert np.degrees(geodesic_angle(m.best.ref_from_src.R, gt.R)) < 10
    assert m.runner_up() is m.candidates[0]
    assert m.to_dict()["reference_id"] == "chair_ref"
    single = align_to_references(src.surface, [l_ref.surface], cfg)
    assert single.reference_id == "l_ref" and len(single.candidates) == 1


def test_plan_checks_is_deterministic_and_covers_every_member():
    conf = {"a": 0.9, "b": 0.5, "c": 0.7, "d": 0.1}
    pairs = plan_checks(conf, 2)
    assert pairs == plan_checks(dict(reversed(list(conf.items()))), 2)
    assert all(any(v in p for p in pairs) for v in conf)
    assert ("a", "c") in pairs and ("d", "a") in pairs and ("d", "c") in pairs
    assert len({frozenset(p) for p in pairs}) == len(pairs)


def test_placements_differing_by_a_symmetry_of_the_surface_agree():
    rng = np.random.default_rng(0)
    th = rng.uniform(0, 2 * np.pi, 3000)
    cyl = np.stack([0.2 * np.cos(th), 0.2 * np.sin(th), rng.uniform(-1, 1, 3000)], 1)  # a tube along z
    ident = Similarity()
    turn_z = Similarity(R=np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]))  # a symmetry of the tube
    flip_x = Similarity(R=np.diag([1.0, -1.0, -1.0]))  # also one (the tube is symmetric end to end)
    tip = Similarity(R=np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]))  # lays the tube down: not one
    for T, far in ((turn_z, False), (flip_x, False), (tip, True)):
        angle, dist = compare_placements(ident, T, cyl, diameter=2.0)
        assert angle == pytest.approx(90.0 if T is not flip_x else 180.0, abs=1e-6)
        assert (dist > 0.1) == far, (angle, dist)


def _chairs_with_one_turned():
    ref = make_instance("chair", 10, video_id="ref")
    members = {f"m{i}": make_instance("chair", 20 + i, video_id=f"m{i}") for i in range(4)}
    truth = {k: true_ref_from_src(m, ref) for k, m in members.items()}
    ref_from = dict(truth)
    half_turn = Similarity(R=np.diag([-1.0, -1.0, 1.0]))  # 180 degrees about the reference's up
    ref_from["m2"] = Similarity(half_turn.R @ ref_from["m2"].R, half_turn.R @ ref_from["m2"].t, ref_from["m2"].scale)
    return ref, members, truth, ref_from


def _check_chairs(ref, members, ref_from, vote: bool):
    """check_cluster on the chairs with two partners per member, the turned one in the middle of the confidences."""
    conf = {"m0": 0.9, "m1": 0.8, "m2": 0.7, "m3": 0.6}
    return check_cluster(
        "ref",
        {k: m.surface for k, m in members.items()},
        ref_from,
        conf,
        ConsistencyConfig(n_partners=2, vote=vote),
        AlignConfig(**FAST),
        reference_surface=ref.surface,
    )


def test_check_cluster_flags_the_member_whose_cycles_do_not_close():
    ref, members, _, ref_from = _chairs_with_one_turned()
    cons = _check_chairs(ref, members, ref_from, vote=False)
    assert cons.flagged() == ["m2"] and cons.corrected() == []
    m2 = cons.member("m2")
    assert m2.n_checks >= 2 and m2.inconsistent_share == 1.0
    for c in cons.checks:
        assert c.ok
        assert c.consistent == ("m2" not in (c.a, c.b)), c
    with pytest.raises(InputError, match="no alignment"):
        check_cluster("ref", {"m0": members["m0"].surface}, {}, {}, ConsistencyConfig())


def test_the_cycles_vote_a_turned_member_back_and_leave_the_others():
    """The turned chair aligns right to its right partners: their composed placements outweigh its own
    alignment, it takes one (within a few degrees of the truth, not its turned placement) and is then
    consistent; the right members keep theirs, even though their checks with m2 disagreed."""
    ref, members, truth, ref_from = _chairs_with_one_turned()
    cons = _check_chairs(ref, members, ref_from, vote=True)
    assert cons.corrected() == ["m2"] and cons.flagged() == []
    m2 = cons.member("m2")
    assert m2.via in {"m0", "m1", "m3"}
    assert np.degrees(geodesic_angle(m2.ref_from_src.R, truth["m2"].R)) < 15.0
    assert np.degrees(geodesic_angle(m2.ref_from_src.R, ref_from["m2"].R)) > 150.0
    assert (m2.ref_from_src.dst, m2.ref_from_src.src) == ("world:ref", "world:m2")
    assert m2.n_inconsistent == 0 and m2.n_checks >= 2
    for k in ("m0", "m1", "m3"):
        assert cons.member(k).ref_from_src is None and cons.member(k).via == ""


def test_vote_counts_the_weight_that_agrees_and_prefers_the_own_alignment_on_a_tie():
    from every9d.alignment.consistency import vote

    agree = np.array([[1, 0, 0], [0, 1, 1], [0, 1, 1]], bool)  # two proposals agree with each other
    assert vote([0.9, 0.5, 0.5], agree) == 1  # 1.0 against the own 0.9
    assert vote([1.0, 0.5, 0.5], agree) == 0  # a tie: the own alignment
    assert vote([0.2, 0.9, 0.1], np.eye(3, dtype=bool)) == 1  # nothing agrees: the heaviest
    assert vote([0.5], np.ones((1, 1), bool)) == 0
    # the own alignment agreeing with one of two disagreeing proposals keeps it
    agree = np.array([[1, 1, 0], [1, 1, 0], [0, 0, 1]], bool)
    assert vote([0.3, 0.4, 0.6], agree) == 0
    with pytest.raises(InputError, match="agreements"):
        vote([0.5, 0.5], np.eye(3, dtype=bool))


def test_agreement_matrix_is_the_checks_rule_for_every_pair():
    """`_agreement` (trees built once per copy) equals `compare_placements` + the checks' OR rule."""
    from every9d.alignment.consistency import _agreement
    from every9d.geometry import random_rotations

    rng = np.random.default_rng(3)
    pts = rng.normal(size=(300, 3)) * [0.5, 0.2, 0.1]
    Rs = random_rotations(7, 5)
    # a few near-duplicates so that both branches (angle, Chamfer) decide some pairs
    placements = [Similarity(R=R) for R in Rs] + [Similarity(R=Rs[0] @ np.diag([1.0, -1.0, -1.0]))]
    placements += [Similarity(R=Rs[1], t=np.array([0.01, 0, 0]))]
    cfg = ConsistencyConfig(angle_deg=30.0, chamfer=0.05)
    A = _agreement(placements, pts, 1.0, cfg)
    for i, p in enumerate(placements):
        for j, q in enumerate(placements):
            angle, dist = compare_placements(p, q, pts, 1.0)
            assert A[i, j] == (i == j or angle <= cfg.angle_deg or dist <= cfg.chamfer), (i, j, angle, dist)
    assert A.sum() > len(placements) and not A.all()


def _placed(ref_id: str, conf: float, R_ref_src: np.ndarray) -> Alignment:
    T = Similarity(R_ref_src, np.zeros(3), 1.0, dst=f"world:{ref_id}", src="world:v")
    return Alignment(ok=True, ref_id=ref_id, confidence=conf, reason="", ref_from_src=T)


def test_the_candidates_vote_for_the_placement_most_of_their_confidence_agrees_on():
    """MultiConfig.rule 'vote' (experimental): two less confident candidates that agree outvote a more
    confident own reference; the own one wins a tie; failed candidates have no vote."""
    from every9d.alignment.multi import placement, vote_candidates
    from every9d.geometry.rotations import rotation_about

    I, flip = np.eye(3), rotation_about(np.array([0.0, 0.0, 1.0]), np.pi)
    poses = [Similarity(I, np.zeros(3), 1.0, dst=f"world:{r}", src="obj") for r in "abc"]
    own_flipped = [_placed("a", 0.9, flip), _placed("b", 0.5, I), _placed("c", 0.5, I)]
    assert vote_candidates(own_flipped, poses) == 1  # 1.0 of support against 0.9: the earliest of the two
    assert vote_candidates([_placed("a", 0.9, flip), _placed("b", 0.9, I)], poses[:2]) == 0  # a tie
    assert vote_candidates([_placed("a", 0.9, flip), _a("b", 0.0, ok=False), _placed("c", 0.5, I)], poses) == 0
    assert vote_candidates([_a("a", 0.0, ok=False), _a("b", 0.0, ok=False)], poses[:2]) == 0
    # a candidate's placement is what propagating its pose gives: R_ref_src^T R_pose
    turned = Similarity(flip, np.zeros(3), 1.0, dst="world:b", src="obj")
    np.testing.assert_allclose(placement(_placed("b", 0.5, flip), turned), I, atol=1e-12)
    with pytest.raises(InputError, match="2 poses for 3 candidates"):
        vote_candidates(own_flipped, poses[:2])


def test_an_unknown_rule_is_refused():
    with pytest.raises(InputError, match="MultiConfig.rule"):
        MultiConfig(rule="loudest")  # type: ignore[arg-type]
    with pytest.raises(InputError, match="vote_deg"):
        MultiConfig(vote_deg=0.0)
