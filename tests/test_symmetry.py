"""Symmetry groups from the rules, exact symmetry-aware rotation errors, and symmetric 3D IoU."""

import sys
import types

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from every9d.geometry.rotations import geodesic_angle, random_rotations, rotation_about
from every9d.orientation.rules import AxisSpec, Rule, all_rules
from every9d.orientation.symmetry import (
    SymmetryGroup,
    axis_rotation,
    cube_rotations,
    group_for,
    group_from_name,
    group_from_rule,
)

ALL_GROUPS = [SymmetryGroup("identity"), SymmetryGroup("D2"), SymmetryGroup("SO3")] + [
    SymmetryGroup(kind, k) for kind in ("C2", "Cinf", "Cinf+flip") for k in range(3)
]
seeds = st.integers(0, 2**32 - 1)


# --- an independent exact IoU of two oriented boxes (scipy half-space intersection) -------------------
def _halfspaces(R, c, e):
    n = np.concatenate([R.T, -R.T])  # outward normals (6, 3)
    off = np.concatenate([R.T @ c + e / 2, -(R.T @ c) + e / 2])
    return np.hstack([n, -off[:, None]])  # scipy form: A x + b <= 0


def reference_box_iou(R1, c1, e1, R2, c2, e2):
    from scipy.optimize import linprog
    from scipy.spatial import ConvexHull, HalfspaceIntersection

    hs = np.vstack([_halfspaces(R1, c1, e1), _halfspaces(R2, c2, e2)])
    A, b = hs[:, :3], -hs[:, 3]
    norm = np.linalg.norm(A, axis=1)
    # Chebyshev centre: the most interior point of the intersection (radius <= 0: empty / flat).
    res = linprog([0, 0, 0, -1], A_ub=np.hstack([A, norm[:, None]]), b_ub=b, bounds=[(None, None)] * 3 + [(0, None)])
    v1, v2 = np.prod(e1), np.prod(e2)
    if not res.success or res.x[3] < 1e-9:
        return 0.0
    inter = ConvexHull(HalfspaceIntersection(hs, res.x[:3]).intersections).volume
    return inter / (v1 + v2 - inter)


def reference_box_iou_pairs(R1, c1, e1, R2, c2, e2):
    return np.array([reference_box_iou(*args) for args in zip(R1, c1, e1, R2, c2, e2)])


@pytest.fixture
def box_iou_pairs(monkeypatch):
    """The project's exact kernel if it exists, else the reference above installed in its place."""
    try:
        from every9d.geometry.iou import box_iou_pairs as kernel
    except ImportError:
        mod = types.ModuleType("every9d.geometry.iou")
        mod.box_iou_pairs = reference_box_iou_pairs
        monkeypatch.setitem(sys.modules, "every9d.geometry.iou", mod)
        kernel = reference_box_iou_pairs
    return kernel


# --- groups from rules --------------------------------------------------------------------------------
def _rule(*kinds):
    spec = lambda k: AxisSpec(k, None if k == "undefined" else k, None)  # noqa: E731
    return Rule(0, *(spec(k) for k in kinds), ("x",))


@pytest.mark.parametrize(
    "kinds, name",
    [
        (("undefined", "direction", "direction"), "identity"),
        (("direction", "direction", "direction"), "identity"),
        (("axis", "direction", "direction"), "identity"),
        (("undefined", "undefined", "direction"), "Cinf(top)"),
        (("undefined", "direction", "undefined"), "Cinf(back)"),
        (("undefined", "axis", "direction"), "C2(top)"),
        (("axis", "undefined", "direction"), "C2(top)"),
        (("axis", "axis", "direction"), "C2(top)"),
        (("undefined", "direction", "axis"), "C2(back)"),
        (("axis", "undefined", "axis"), "D2"),
        (("axis", "axis", "axis"), "D2"),
        (("undefined", "axis", "undefined"), "Cinf+flip(back)"),
        (("axis", "undefined", "undefined"), "Cinf+flip(left)"),
        (("undefined", "undefined", "undefined"), "SO3"),
    ],
)
def test_group_from_rule_kinds(kinds, name):
    assert group_from_rule(_rule(*kinds)).name == name


@pytest.mark.parametrize(
    "category, name",
    [
        ("mug", "identity"),
        ("chair", "identity"),
        ("crock pot", "identity"),
        ("bottle", "Cinf(top)"),
        ("cup", "identity"),
        ("vase", "Cinf(top)"),
        ("spatula", "C2(top)"),
        ("grocery bag", "C2(top)"),
        ("tape measure", "C2(back)"),
        ("ball", "SO3"),
        ("towel", "Cinf+flip(back)"),
        ("rolling pin", "Cinf+flip(left)"),
        ("pipe", "Cinf+flip(top)"),
        ("chopping board", "D2"),
        ("handcuff", "D2"),
        ("shield", "Cinf(back)"),
    ],
)
def test_group_names_for_known_categories(category, name):
    assert group_for(category).name == name


def test_group_names_parse_back():
    for g in ALL_GROUPS:
        assert group_from_name(g.name) == g
    for bad in ("C2", "Cinf(up)", "C3(top)", "identity(top)", ""):
        with pytest.raises(Exception, match="symmetry group"):
            group_from_name(bad)


def test_group_census_over_all_rules():
    names = [group_from_rule(r).name for r in all_rules()]
    assert len(names) == 95
    assert names.count("SO3") == 1 and names.count("D2") == 4 and names.count("identity") == 36


@pytest.mark.parametrize("rule", all_rules(), ids=lambda r: str(r.index))
def test_elements_respect_the_rule(rule):
    """Every element fixes each signed direction and maps each axis to +-itself; nothing more."""
    g = group_from_rule(rule)
    for S in g.elements(12):
        assert abs(np.linalg.det(S) - 1) < 1e-9 and np.allclose(S.T @ S, np.eye(3))
        for k, spec in enumerate(rule.axes):
            col = S @ np.eye(3)[k]
            if spec.kind == "direction":
                assert np.allclose(col, np.eye(3)[k])
            elif spec.kind == "axis":
                assert np.allclose(np.abs(col[k]), 1.0)
    # maximality: a random rotation in the group (exact closest) still respects the rule
    S = g.closest(np.eye(3)[None], random_rotations(1, 0))[0]
    for k, spec in enumerate(rule.axes):
        if spec.kind == "direction":
            assert np.allclose(S[:, k], np.eye(3)[k])
        elif spec.kind == "axis":
            assert np.isclose(abs(S[k, k]), 1.0)


@pytest.mark.parametrize("g", [g for g in ALL_GROUPS if not g.continuous], ids=lambda g: g.name)
def test_discrete_groups_are_closed(g):
    E = g.elements()
    assert len(E) == {"identity": 1, "C2": 2, "D2": 4}[g.kind]
    for A in E:
        for B in E:
            assert np.min(np.abs(E - A @ B).reshape(len(E), -1).max(1)) < 1e-12


def test_element_counts_and_identity_first():
    assert SymmetryGroup("Cinf", 2).elements(100).shape == (100, 3, 3)
    assert SymmetryGroup("Cinf+flip", 2).elements(100).shape == (200, 3, 3)
    assert SymmetryGroup("SO3").elements(100).shape == (124, 3, 3)
    for g in ALL_GROUPS:
        assert np.allclose(g.elements(8)[0], np.eye(3))
    assert len(cube_rotations()) == 24 and len({tuple(np.round(m).ravel()) for m in cube_rotations()}) == 24


# --- errors -------------------------------------------------------------------------------------------
@pytest.mark.parametrize("g", ALL_GROUPS, ids=lambda g: g.name)
@settings(max_examples=15, deadline=None)
@given(seed=seeds)
def test_error_zero_for_every_element(g, seed):
    R_gt = random_rotations(1, seed)[0]
    E = g.elements(24)
    err = g.error(np.broadcast_to(R_gt, E.shape), R_gt @ E)
    assert np.all(err < 1e-6)
    if g.continuous and g.kind != "SO3":  # an arbitrary angle, not a sample
        theta = np.random.default_rng(seed).uniform(0, 2 * np.pi)
        S = axis_rotation(g.axis, theta)
        assert g.error(R_gt, R_gt @ S) < 1e-6
        if g.kind == "Cinf+flip":
            assert g.error(R_gt, R_gt @ S @ axis_rotation((g.axis + 2) % 3, np.pi)) < 1e-6


@pytest.mark.parametrize("g", [g for g in ALL_GROUPS if g.kind != "SO3"], ids=lambda g: g.name)
@settings(max_examples=15, deadline=None)
@given(seed=seeds)
def test_error_matches_brute_force_over_the_group(g, seed):
    R_gt, R_pred = random_rotations(2, seed)
    closed = g.error(R_gt, R_pred)
    E = g.elements(3600)  # 0.1 degree steps for the continuous groups
    brute = geodesic_angle(R_gt @ E, R_pred).min()
    assert closed <= brute + 1e-9  # the closed form is the exact minimum
    assert brute - closed < (np.pi / 3600 if g.continuous else 1e-9)
    S = g.closest(R_gt[None], R_pred[None])[0]
    assert abs(geodesic_angle(R_gt @ S, R_pred) - closed) < 1e-7


@settings(max_examples=20, deadline=None)
@given(seed=seeds)
def test_so3_error_is_zero_and_closest_is_exact(seed):
    R_gt, R_pred = random_rotations(2, seed)
    g = SymmetryGroup("SO3")
    assert g.error(R_gt, R_pred) == 0.0
    assert np.allclose(R_gt @ g.closest(R_gt[None], R_pred[None])[0], R_pred)


@pytest.mark.parametrize(
    "g, perturb_axis",
    [
        (SymmetryGroup("identity"), [1, 2, 3]),
        (SymmetryGroup("C2", 2), [1, 0, 0]),
        (SymmetryGroup("C2", 2), [0, 0, 1]),
        (SymmetryGroup("D2"), [1, 1, 0]),
        (SymmetryGroup("Cinf", 2), [1, 0, 0]),
        (SymmetryGroup("Cinf+flip", 1), [0, 0, 1]),
    ],
    ids=str,
)
@settings(max_examples=10, deadline=None)
@given(seed=seeds, angle=st.floats(0.05, 0.6))
def test_non_symmetric_perturbation_is_penalised(g, perturb_axis, seed, angle):
    """A small rotation that is not a symmetry, after any symmetry, costs exactly its angle."""
    R_gt = random_rotations(1, seed)[0]
    S = g.elements(7)[np.random.default_rng(seed).integers(len(g.elements(7)))]
    P = rotation_about(np.asarray(perturb_axis, float), angle)
    err = float(g.error(R_gt, R_gt @ S @ P))
    if g.kind in ("Cinf", "Cinf+flip"):  # only the tilt of the symmetry axis counts
        tilt = np.arccos(np.clip(P[g.axis, g.axis], -1, 1))
        assert err == pytest.approx(tilt, abs=1e-7) and err > 0.04
    else:
        assert err == pytest.approx(angle, abs=1e-7)


def test_error_known_values():
    Rx90 = axis_rotation(0, np.pi / 2)
    # bottle: the top axis tilted 90 degrees; turned upside down (180); spin about top is free
    assert np.degrees(SymmetryGroup("Cinf", 2).error(np.eye(3), Rx90)) == pytest.approx(90)
    assert np.degrees(SymmetryGroup("Cinf", 2).error(np.eye(3), axis_rotation(0, np.pi))) == pytest.approx(180)
    assert np.degrees(SymmetryGroup("Cinf+flip", 2).error(np.eye(3), axis_rotation(0, np.pi))) == pytest.approx(
        0, abs=1e-6
    )
    assert np.degrees(SymmetryGroup("Cinf+flip", 2).error(np.eye(3), axis_rotation(0, 2.0))) == pytest.approx(
        180 - np.degrees(2.0)
    )
    assert np.degrees(SymmetryGroup("C2", 2).error(np.eye(3), axis_rotation(2, 2.0))) == pytest.approx(
        180 - np.degrees(2.0)
    )
    assert np.degrees(SymmetryGroup("identity").error(np.eye(3), axis_rotation(2, 2.0))) == pytest.approx(
        np.degrees(2.0)
    )


def test_error_is_batched():
    R_gt, R_pred = random_rotations(5, 1), random_rotations(5, 2)
    for g in ALL_GROUPS:
        batch = g.error(R_gt, R_pred)
        assert batch.shape == (5,)
        assert np.allclose(batch, [g.error(a, b) for a, b in zip(R_gt, R_pred)])


# --- symmetric IoU ------------------------------------------------------------------------------------
def test_reference_iou_sanity():
    I = np.eye(3)
    assert reference_box_iou(I, np.zeros(3), np.ones(3), I, np.zeros(3), np.ones(3)) == pytest.approx(1)
    assert reference_box_iou(I, np.zeros(3), np.ones(3), I, np.array([0.5, 0, 0]), np.ones(3)) == pytest.approx(1 / 3)
    assert reference_box_iou(I, np.zeros(3), np.ones(3), I, np.array([2.0, 0, 0]), np.ones(3)) == 0.0


@pytest.mark.parametrize("g", ALL_GROUPS, ids=lambda g: g.name)
def test_sym_iou_at_least_plain_and_one_for_equivalent(g, box_iou_pairs):
    rng = np.random.default_rng(3)
    n = 3
    R_gt = random_rotations(n, 4)
    t_gt = rng.normal(size=(n, 3))
    e_gt = rng.uniform(0.5, 2.0, size=(n, 3))
    R_pred = random_rotations(n, 5)
    t_pred = t_gt + rng.normal(scale=0.2, size=(n, 3))
    e_pred = e_gt * rng.uniform(0.8, 1.2, size=(n, 3))
    plain = box_iou_pairs(R_gt, t_gt, e_gt, R_pred, t_pred, e_pred)
    sym = g.iou(R_gt, t_gt, e_gt, R_pred, t_pred, e_pred, n_continuous=16)
    assert np.all(sym >= plain - 1e-9)
    if g.continuous:
        assert np.any(sym > plain + 1e-3)  # random rotations: some symmetric copy overlaps better
    else:
        assert np.allclose(sym, plain)  # 180-degree turns map a box onto itself ...
        S = g.iou_candidates(R_gt, R_pred)  # ... so the max over all candidates is the plain IoU
        k = S.shape[1]
        rep = lambda x: np.repeat(x, k, axis=0)  # noqa: E731
        brute = box_iou_pairs(
            (R_gt[:, None] @ S).reshape(-1, 3, 3), rep(t_gt), rep(e_gt), rep(R_pred), rep(t_pred), rep(e_pred)
        ).reshape(n, k)
        assert k == len(g.elements()) and np.allclose(brute, plain[:, None])
    # a symmetric equivalent of the ground truth (an element off the sampling grid for continuous groups)
    S = g.closest(np.eye(3)[None].repeat(n, 0), random_rotations(n, 6))
    eq = g.iou(R_gt, t_gt, e_gt, R_gt @ S, t_gt, e_gt, n_continuous=16)
    assert np.allclose(eq, 1.0, atol=1e-6)


def test_sym_iou_c2_turn_is_same_solid(box_iou_pairs):
    """A 180-degree turn maps a box onto itself, so plain IoU already gives 1 and sym IoU agrees."""
    g = SymmetryGroup("C2", 2)
    e = np.array([[1.0, 2.0, 3.0]])
    R_pred = axis_rotation(2, np.pi)[None]
    assert box_iou_pairs(np.eye(3)[None], np.zeros((1, 3)), e, R_pred, np.zeros((1, 3)), e)[0] == pytest.approx(1)
    # A quarter turn about top is no C2 symmetry: a 1x2 and a 2x1 footprint share 1x1, IoU 3 / (6 + 6 - 3);
    # under Cinf(top) the quarter-turned ground truth matches exactly.
    Rq = axis_rotation(2, np.pi / 2)[None]
    args = (np.eye(3)[None], np.zeros((1, 3)), e, Rq, np.zeros((1, 3)), e)
    assert g.iou(*args)[0] == pytest.approx(1 / 3, abs=1e-6)
    assert SymmetryGroup("Cinf", 2).iou(*args)[0] == pytest.approx(1, abs=1e-6)
    assert SymmetryGroup("identity").iou(*args)[0] == pytest.approx(1 / 3, abs=1e-6)


def test_sym_iou_chunking_does_not_change_results(box_iou_pairs, monkeypatch):
    import every9d.orientation.symmetry as sym

    rng = np.random.default_rng(0)
    n = 5
    args = (
        random_rotations(n, 1),
        rng.normal(size=(n, 3)) * 0.3,
        rng.uniform(0.5, 2, (n, 3)),
        random_rotations(n, 2),
        rng.normal(size=(n, 3)) * 0.3,
        rng.uniform(0.5, 2, (n, 3)),
    )
    g = SymmetryGroup("Cinf+flip", 0)
    whole = g.iou(*args, n_continuous=8)
    monkeypatch.setattr(sym, "_MAX_PAIRS_PER_CALL", 30)  # 20 candidates per pair -> one pair per call
    assert np.array_equal(g.iou(*args, n_continuous=8), whole)
    assert np.all(whole > 0) and np.all(whole <= 1)
