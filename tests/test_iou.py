"""Exact 3D IoU of oriented boxes (geometry/iou.py) against closed forms and a scipy Qhull reference."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from every9d.errors import InputError
from every9d.geometry import Box3D, box_iou_pairs
from every9d.geometry.iou import (
    box_intersection_volume_pairs,
    box_iou,
    intersection_volume_qhull,
    iou,
)
from every9d.geometry.rotations import random_rotations, rotation_about

KINDS = ("random", "touching", "coplanar", "nested", "identical", "aligned", "edge")
seeds = st.integers(0, 2**31 - 1)
kinds = st.sampled_from(KINDS)


def _signed_perm(rng):
    P = np.eye(3)[rng.permutation(3)] * rng.choice([-1.0, 1.0], 3)
    if np.linalg.det(P) < 0:
        P[:, 0] *= -1
    return P


def make_pair(rng, kind, far=0.0):
    """One box pair (RA, cA, eA, RB, cB, eB) of the given configuration kind."""
    RA = random_rotations(1, rng)[0]
    eA = np.exp(rng.uniform(np.log(0.2), np.log(3), 3))
    cA = rng.normal(size=3) + far * rng.choice([-1.0, 1.0], 3)
    eB = np.exp(rng.uniform(np.log(0.2), np.log(3), 3))
    if kind == "random":
        RB = random_rotations(1, rng)[0]
        cB = cA + rng.normal(size=3) * 0.7 * eA.mean()
    elif kind in ("touching", "coplanar"):
        # A face of B on the plane of A's face (k, s): outside A (touching) or inside (coplanar).
        k = rng.integers(3)
        s = rng.choice([-1.0, 1.0])
        P = _signed_perm(rng)
        kk = int(np.argmax(np.abs(P[k])))  # B's axis kk lies along A's axis k
        RB = RA @ rotation_about(np.eye(3)[k], rng.uniform(0, 2 * np.pi)) @ P
        off = eA[k] / 2 + eB[kk] / 2 if kind == "touching" else eA[k] / 2 - eB[kk] / 2
        inplane = rng.normal(size=3) * 0.5 * eA
        inplane[k] = 0
        cB = cA + RA @ (inplane + s * off * np.eye(3)[k])
    elif kind == "nested":
        RB = random_rotations(1, rng)[0]
        eB = np.full(3, eA.min() / 2) * rng.uniform(0.2, 1.0, 3) / np.sqrt(3)
        room = eA / 2 - np.linalg.norm(eB) / 2
        cB = cA + RA @ (rng.uniform(-1, 1, 3) * room)
    elif kind == "identical":
        return RA, cA, eA, RA.copy(), cA.copy(), eA.copy()
    elif kind == "aligned":
        # Axes along each other's; offsets on a grid of quarter extents, so faces often share planes.
        P = _signed_perm(rng)
        RB = RA @ P
        if rng.random() < 0.5:
            eB = eA[np.argmax(np.abs(P), axis=0)] * rng.choice([0.5, 1.0, 1.0, 2.0], 3)
        cB = cA + RA @ (rng.integers(-2, 3, 3) * 0.25 * eA)
    elif kind == "edge":
        # B is A turned about one of A's edges: the boxes share that edge line.
        k = rng.integers(3)
        corner = RA @ (np.sign(rng.normal(size=3)) * eA / 2) + cA
        Rt = rotation_about(RA[:, k], rng.uniform(-np.pi, np.pi))
        RB, eB, cB = Rt @ RA, eA.copy(), Rt @ (cA - corner) + corner
    else:
        raise ValueError(kind)
    return RA, cA, eA, RB, cB, eB


def make_pairs(seed, kind, n, far=0.0):
    rng = np.random.default_rng(seed)
    return [np.array(x) for x in zip(*(make_pair(rng, kind, far) for _ in range(n)))]


def reference_iou(pairs):
    v = np.array([intersection_volume_qhull(*p) for p in zip(*pairs)])
    return v / (np.prod(pairs[2], axis=1) + np.prod(pairs[5], axis=1) - v), v


# ----------------------------------------------------------------------------- the reference


@pytest.mark.parametrize("far", [0.0, 1e6])
@pytest.mark.parametrize("kind", KINDS)
def test_matches_qhull_reference(kind, far):
    pairs = make_pairs(2 * KINDS.index(kind) + (far > 0), kind, 30, far)
    ref, vref = reference_iou(pairs)
    got = box_iou_pairs(*pairs)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-9)
    vol = box_intersection_volume_pairs(*pairs)
    np.testing.assert_allclose(vol, vref, rtol=1e-9, atol=1e-9)
    # The generated configurations are what they claim to be.
    if kind == "touching" and far == 0:
        assert np.all(got == 0)
    if kind == "identical":
        np.testing.assert_allclose(got, 1.0, atol=1e-12)
    if kind == "nested":
        np.testing.assert_allclose(got, np.prod(pairs[5], 1) / np.prod(pairs[2], 1), rtol=1e-12)
    if kind in ("coplanar", "aligned", "edge", "random"):
        assert (got > 0.01).mean() > 0.2


# ----------------------------------------------------------------------------- closed forms


def test_axis_aligned_offset_along_x():
    dx = np.array([0.0, 0.1, 0.5, 0.99, 1.0, 1.5])
    I = np.eye(3)
    c2 = np.stack([dx, np.zeros_like(dx), np.zeros_like(dx)], axis=1)
    got = box_iou_pairs(I, np.zeros(3), np.ones(3), I, c2, np.ones(3))
    expected = np.clip(1 - dx, 0, None) / (1 + np.clip(dx, None, 1))
    np.testing.assert_allclose(got, expected, atol=1e-15)
    # Unequal boxes: a 2x1x1 box and a 1x1x1 cube shifted by 0.75 along x overlap in 0.75 x 1 x 1.
    got = box_iou_pairs(I, np.zeros(3), [2.0, 1, 1], I, [0.75, 0, 0], np.ones(3))
    np.testing.assert_allclose(got, 0.75 / (2 + 1 - 0.75), atol=1e-15)


def test_cube_and_cube_turned_45_degrees_is_octagon_prism():
    # Square of side 1 and the same square turned 45 deg: a regular octagon with apothem 1/2,
    # area 8 * (1/2)^2 * tan(pi/8) = 2 (sqrt 2 - 1); height 1.
    inter = 2 * (np.sqrt(2) - 1)
    Rz = rotation_about([0, 0, 1], np.pi / 4)
    vol = box_intersection_volume_pairs(np.eye(3), np.zeros(3), np.ones(3), Rz, np.zeros(3), np.ones(3))
    np.testing.assert_allclose(vol, inter, rtol=1e-14)
    got = box_iou_pairs(np.eye(3), np.zeros(3), np.ones(3), Rz, np.zeros(3), np.ones(3))
    np.testing.assert_allclose(got, inter / (2 - inter), rtol=1e-14)


def test_quarter_turn_with_permuted_extent_is_the_same_box():
    R = rotation_about([0, 0, 1], np.pi / 2)  # new x = old y
    got = box_iou_pairs(np.eye(3), [1e6, 2e6, -3e6], [1.0, 2.0, 3.0], R, [1e6, 2e6, -3e6], [2.0, 1.0, 3.0])
    np.testing.assert_allclose(got, 1.0, atol=1e-12)


def test_nested_and_tiny_in_huge():
    R = random_rotations(2, 7)
    vol = box_intersection_volume_pairs(R[0], [5.0, 0, 0], [1e6, 2e6, 3e6], R[1], [5.0, 1e-3, 0], [1e-6, 2e-6, 3e-6])
    np.testing.assert_allclose(vol, 6e-18, rtol=1e-9)
    got = box_iou_pairs(R[0], [5.0, 0, 0], [1e6, 2e6, 3e6], R[1], [5.0, 1e-3, 0], [1e-6, 2e-6, 3e-6])
    np.testing.assert_allclose(got, 1e-36, rtol=1e-9)


def test_disjoint_is_exactly_zero():
    rng = np.random.default_rng(3)
    n = 200
    R1, R2 = random_rotations(n, rng), random_rotations(n, rng)
    e1, e2 = rng.uniform(0.1, 2, (n, 3)), rng.uniform(0.1, 2, (n, 3))
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    gap = (np.linalg.norm(e1, axis=1) + np.linalg.norm(e2, axis=1)) / 2 * 1.0001  # beyond both spheres
    c1 = rng.normal(size=(n, 3)) * 10
    got = box_iou_pairs(R1, c1, e1, R2, c1 + gap[:, None] * d, e2)
    assert np.all(got == 0.0)


@pytest.mark.parametrize("kind", ["touching", "identical", "coplanar"])
def test_nearly_coplanar_faces_are_smooth_in_the_tilt(kind):
    # Tilt B by theta about an axis through a point of A: for small theta the overlap change is
    # linear in theta, so (IoU(theta) - IoU(0)) / theta must not depend on theta. Per-face clipping
    # that breaks coplanar ties by a tolerance fails this by up to 1e-6 absolute near theta ~ 1e-9.
    rng = np.random.default_rng({"touching": 1, "identical": 2, "coplanar": 3}[kind])
    thetas = np.array([1e-11, 1e-10, 1e-9, 1e-8, 1e-7, 1e-6])
    for _ in range(10):
        RA, cA, eA, RB, cB, eB = make_pair(rng, kind)
        axis = rng.normal(size=3)
        pivot = cA + RA @ (rng.uniform(-0.5, 0.5, 3) * eA)
        Rt = rotation_about(axis, thetas)
        RB2 = Rt @ RB
        cB2 = np.einsum("nij,j->ni", Rt, cB - pivot) + pivot
        base = box_iou_pairs(RA, cA, eA, RB, cB, eB)[0]
        got = box_iou_pairs(RA, cA, eA, RB2, cB2, eB)
        slope = (got - base) / thetas
        linear = base + slope[-2] * thetas
        assert np.all(np.abs(got - linear) <= 1e-13 + 1e-4 * np.abs(slope[-2]) * thetas), (got - linear, slope)
        # ... and agrees with the reference at a tilt Qhull resolves well.
        th = 1e-4
        Rt = rotation_about(axis, th)
        ref_v = intersection_volume_qhull(RA, cA, eA, Rt @ RB, Rt @ (cB - pivot) + pivot, eB)
        ref = ref_v / (np.prod(eA) + np.prod(eB) - ref_v)
        assert abs((ref - base) / th - slope[-1]) <= 1e-3 * max(1.0, abs(slope[-1]))


# ----------------------------------------------------------------------------- properties


def _rigid(seed):
    rng = np.random.default_rng(seed)
    return random_rotations(1, rng)[0], rng.normal(size=3) * 10 ** rng.uniform(-3, 3)


@settings(max_examples=60, deadline=None)
@given(seeds, kinds)
def test_symmetric_exactly(seed, kind):
    p = make_pairs(seed, kind, 8)
    assert np.array_equal(box_iou_pairs(*p), box_iou_pairs(*p[3:], *p[:3]))


@settings(max_examples=60, deadline=None)
@given(seeds, kinds, seeds)
def test_invariant_to_shared_rigid_motion(seed, kind, mseed):
    p = make_pairs(seed, kind, 8)
    Rt, t = _rigid(mseed)
    moved = [Rt @ p[0], p[1] @ Rt.T + t, p[2], Rt @ p[3], p[4] @ Rt.T + t, p[5]]
    np.testing.assert_allclose(box_iou_pairs(*moved), box_iou_pairs(*p), rtol=0, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(seeds, kinds, st.floats(1e-3, 1e3))
def test_invariant_to_shared_scaling(seed, kind, s):
    p = make_pairs(seed, kind, 8)
    scaled = [p[0], p[1] * s, p[2] * s, p[3], p[4] * s, p[5] * s]
    np.testing.assert_allclose(box_iou_pairs(*scaled), box_iou_pairs(*p), rtol=0, atol=1e-9)
    vol = box_intersection_volume_pairs(*p)
    np.testing.assert_allclose(box_intersection_volume_pairs(*scaled), vol * s**3, rtol=1e-9, atol=1e-12 * s**3)


@settings(max_examples=60, deadline=None)
@given(seeds, st.floats(-6, 6))
def test_self_iou_is_one(seed, log_far):
    rng = np.random.default_rng(seed)
    R = random_rotations(16, rng)
    c = rng.normal(size=(16, 3)) * 10**log_far
    e = np.exp(rng.uniform(np.log(1e-3), np.log(1e3), (16, 3)))
    got = box_iou_pairs(R, c, e, R, c, e)
    assert np.all(np.abs(got - 1) <= 1e-9), got


@settings(max_examples=60, deadline=None)
@given(seeds, kinds)
def test_in_unit_interval_and_bounded_by_the_smaller_box(seed, kind):
    p = make_pairs(seed, kind, 16)
    got = box_iou_pairs(*p)
    assert np.all((got >= 0) & (got <= 1))
    vol = box_intersection_volume_pairs(*p)
    vmin = np.minimum(np.prod(p[2], 1), np.prod(p[5], 1))
    assert np.all(vol <= vmin) and np.all(got <= vmin / np.maximum(np.prod(p[2], 1), np.prod(p[5], 1)) + 1e-15)


# ----------------------------------------------------------------------------- API


def test_matrix_broadcast_and_box3d_agree_with_pairs():
    rng = np.random.default_rng(11)
    n, m = 7, 5
    R1, R2 = random_rotations(n, rng), random_rotations(m, rng)
    c1, c2 = rng.normal(size=(n, 3)) * 0.5, rng.normal(size=(m, 3)) * 0.5
    e1, e2 = rng.uniform(0.3, 2, (n, 3)), rng.uniform(0.3, 2, (m, 3))
    mat = box_iou(R1, c1, e1, R2, c2, e2, chunk_pairs=6)  # several chunks, ragged last one
    assert mat.shape == (n, m)
    i, j = np.meshgrid(np.arange(n), np.arange(m), indexing="ij")
    pairs = box_iou_pairs(R1[i.ravel()], c1[i.ravel()], e1[i.ravel()], R2[j.ravel()], c2[j.ravel()], e2[j.ravel()])
    np.testing.assert_array_equal(mat, pairs.reshape(n, m))
    assert (mat > 0).mean() > 0.5
    # A single box broadcasts against a batch, on either side.
    np.testing.assert_array_equal(box_iou_pairs(R1[2], c1[2], e1[2], R2, c2, e2), mat[2])
    np.testing.assert_array_equal(box_iou_pairs(R2, c2, e2, R1[2], c1[2], e1[2]), mat[2])
    a = Box3D(R1[3], c1[3], e1[3], frame="world")
    b = Box3D(R2[4], c2[4], e2[4], frame="world")
    assert iou(a, b) == mat[3, 4]
    assert box_iou(R1[:0], c1[:0], e1[:0], R2, c2, e2).shape == (0, m)


def test_errors_name_the_box_and_the_field():
    I, z, one = np.eye(3), np.zeros((4, 3)), np.ones((4, 3))
    R = np.broadcast_to(I, (4, 3, 3)).copy()
    bad_e = one.copy()
    bad_e[2, 1] = 0.0
    with pytest.raises(InputError, match=r"box2\[2\]\.extent"):
        box_iou_pairs(R, z, one, R, z, bad_e)
    bad_e[2, 1] = np.nan
    with pytest.raises(InputError, match=r"box1\[2\]\.extent"):
        box_iou_pairs(R, z, bad_e, R, z, one)
    bad_e[2, 1] = -1.0
    with pytest.raises(InputError, match=r"boxes2\[2\]\.extent"):
        box_iou(R, z, one, R, z, bad_e)
    reflect = R.copy()
    reflect[3] = np.diag([1.0, 1.0, -1.0])
    with pytest.raises(InputError, match=r"box1\[3\]\.R: not a rotation.*det = -1"):
        box_iou_pairs(reflect, z, one, R, z, one)
    scaled = R.copy()
    scaled[1] *= 1.01
    with pytest.raises(InputError, match=r"box2\[1\]\.R: not a rotation"):
        box_intersection_volume_pairs(R, z, one, scaled, z, one)
    nan_c = z.copy()
    nan_c[0, 0] = np.inf
    with pytest.raises(InputError, match=r"box1\[0\]\.center"):
        box_iou_pairs(R, nan_c, one, R, z, one)
    nan_R = R.copy()
    nan_R[1, 0, 0] = np.nan
    with pytest.raises(InputError, match=r"box2\[1\]\.R: contains NaN"):
        box_iou_pairs(R, z, one, nan_R, z, one)
    with pytest.raises(InputError, match="different lengths 4 and 3"):
        box_iou_pairs(R, z, one, R[:3], z[:3], one[:3])
    with pytest.raises(InputError, match="expected R"):
        box_iou_pairs(R[:, :2], z, one, R, z, one)
    with pytest.raises(InputError, match=r"box_a\[0\]\.extent"):
        iou(Box3D(I, np.zeros(3), [1.0, 0.0, 1.0]), Box3D(I, np.zeros(3), np.ones(3)))
    with pytest.raises(InputError, match="different frames"):
        iou(Box3D(I, np.zeros(3), np.ones(3), frame="cam"), Box3D(I, np.zeros(3), np.ones(3), frame="world"))


def test_nearly_orthonormal_rotation_is_accepted_and_snapped():
    R = rotation_about([1.0, 2.0, 3.0], 0.7)
    noisy = R + 2e-5 * np.random.default_rng(0).normal(size=(3, 3))
    got = box_iou_pairs(noisy, np.zeros(3), np.ones(3), R, np.zeros(3), np.ones(3))
    assert 0.999 < got[0] <= 1.0
