"""The annotation tool's math (every9d.tools.annotation_math), against independent references."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from every9d.errors import InputError
from every9d.geometry import random_rotations
from every9d.tools import annotation_math as F


def _rot(seed):
    return random_rotations(1, seed)[0]


def _cloud(seed=0, n=400):
    """An anisotropic, skewed cloud (distinct variances, non-zero third moments)."""
    rng = np.random.default_rng(seed)
    P = rng.normal(size=(n, 3)) * [3.0, 1.5, 0.5]
    P[:, 0] += 0.8 * rng.exponential(size=n)
    P[:, 1] += 0.4 * rng.exponential(size=n)
    return P


def test_turn_about_own_axis_keeps_that_axis_and_matches_rodrigues():
    R = _rot(1)
    for k in range(3):
        T = F.turn(R, k, 30.0)
        np.testing.assert_allclose(T[:, k], R[:, k], atol=1e-12)
        # an independent reference: Rodrigues about the world direction of axis k, applied on the left
        a = R[:, k]
        K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
        Q = np.eye(3) + np.sin(np.radians(30)) * K + (1 - np.cos(np.radians(30))) * K @ K
        np.testing.assert_allclose(T, Q @ R, atol=1e-12)
        assert F.angle_deg(R, T) == pytest.approx(30.0, abs=1e-9)
    np.testing.assert_allclose(F.turn(F.turn(R, 2, 90), 2, -90), R, atol=1e-12)
    with pytest.raises(InputError, match="axis"):
        F.turn(R, 3, 1.0)


def test_axis_aligned_frames_are_24_distinct_signed_permutations_of_the_base():
    base = _rot(2)
    frames = F.axis_aligned_frames(base)
    assert frames.shape == (24, 3, 3)
    np.testing.assert_allclose(frames[0], base, atol=1e-12)
    rel = np.einsum("ji,njk->nik", base, frames)  # base^T @ frame: a signed permutation
    assert np.allclose(np.abs(rel).sum(axis=1), 1) and np.allclose(np.linalg.det(frames), 1)
    assert len({tuple(np.round(r).astype(int).ravel()) for r in rel}) == 24


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000))
def test_principal_axes_are_equivariant_under_rotation(seed):
    """Rotating the cloud rotates its principal frame the same way (signs included): the 24 frames a
    person cycles through do not depend on the reconstruction's world orientation."""
    P = _cloud(seed % 7)
    Q = _rot(seed)
    A = F.principal_axes(P)
    B = F.principal_axes(P @ Q.T + [1.0, -2.0, 3.0])
    np.testing.assert_allclose(B, Q @ A, atol=1e-8)
    assert np.linalg.det(A) == pytest.approx(1.0)
    var = np.var((P - P.mean(0)) @ A, axis=0)
    assert var[0] >= var[1] >= var[2]


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 10_000), st.integers(0, 2))
def test_align_axis_points_the_axis_and_is_the_smallest_such_rotation(seed, k):
    R = _rot(seed)
    d = _rot(seed + 1)[:, 0]
    A = F.align_axis(R, k, 2.5 * d)
    np.testing.assert_allclose(A[:, k], d, atol=1e-10)
    assert np.allclose(A.T @ A, np.eye(3), atol=1e-10) and np.linalg.det(A) == pytest.approx(1.0)
    # the smallest rotation moves R by exactly the angle between the old axis and the new direction
    angle = np.degrees(np.arccos(np.clip(R[:, k] @ d, -1, 1)))
    assert F.angle_deg(R, A) == pytest.approx(angle, abs=1e-6)


def test_align_axis_opposite_direction_and_zero_vector():
    R = np.eye(3)
    A = F.align_axis(R, 2, [0, 0, -1])
    np.testing.assert_allclose(A[:, 2], [0, 0, -1], atol=1e-12)
    with pytest.raises(InputError, match="non-zero"):
        F.align_axis(R, 2, [0, 0, 0])


def test_mean_up_of_opencv_cameras():
    from every9d.geometry import Camera

    K = np.array([[50.0, 0, 32], [0, 50, 32], [0, 0, 1]])
    up = np.array([0.2, -0.1, 1.0]) / np.linalg.norm([0.2, -0.1, 1.0])
    cams = [Camera.look_at([2 * np.cos(a), 2 * np.sin(a), 0.7], [0, 0, 0], up, K, 64, 64) for a in np.linspace(0, 6, 8)]
    got = F.mean_up(np.stack([c.R for c in cams]))
    # every camera's up (image -y) is in the plane of the scene up and its view direction, on the scene up's side
    assert got @ up > 0.9
    with pytest.raises(InputError):
        F.mean_up(np.zeros((0, 3, 3)))


def test_two_points_and_click_ray_picking():
    np.testing.assert_allclose(F.two_point_direction([0, 0, 0], [0, 0, 2]), [0, 0, 1])
    with pytest.raises(InputError, match="coincide"):
        F.two_point_direction([1, 1, 1], [1, 1, 1])
    P = np.array([[0.0, 0, 5], [0, 0, 2], [0.3, 0, 1], [0, 0, -1]])
    # the ray along +z from the origin passes through points 0 and 1 (and 3 behind it): the frontmost hit wins
    assert F.nearest_on_ray(P, [0, 0, 0], [0, 0, 1], 0.1) == 1
    assert F.nearest_on_ray(P, [0, 0, 0], [0, 0, 1], 0.5) == 1
    assert F.nearest_on_ray(P, [0, 0, 0], [1, 0, 0], 0.1) is None


def test_refit_box_in_a_rotated_frame_recovers_the_box():
    rng = np.random.default_rng(0)
    R = _rot(5)
    ext = np.array([2.0, 1.0, 0.5])
    local = (rng.uniform(-0.5, 0.5, size=(5000, 3))) * ext
    P = local @ R.T + [1, 2, 3]
    c, e = F.refit_box(P, R, quantile=0.0)
    np.testing.assert_allclose(c, [1, 2, 3], atol=0.01)
    np.testing.assert_allclose(e, ext, atol=0.01)
    # a frame turned by 45 deg about TOP gives a larger footprint
    _, e45 = F.refit_box(P, F.turn(R, 2, 45), quantile=0.0)
    assert e45[0] > ext[0] and e45[2] == pytest.approx(ext[2], abs=0.01)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000))
def test_typed_euler_angles_round_trip(seed):
    R = _rot(seed)
    np.testing.assert_allclose(F.rotation_from_euler_deg(F.euler_deg(R)), R, atol=1e-9)


def test_typed_euler_angles_convention_and_errors():
    # extrinsic x then z: R = Rz(90) Rx(90)
    Rx = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]])
    Rz = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    np.testing.assert_allclose(F.rotation_from_euler_deg([90, 0, 90]), Rz @ Rx, atol=1e-12)
    with pytest.raises(InputError, match="3 finite"):
        F.rotation_from_euler_deg([1, 2])
    with pytest.raises(InputError, match="not a rotation"):
        F.as_rotation(np.diag([1.0, 1.0, -1.0]))


def test_history_undo_redo():
    h = F.History()
    a, b, c = np.eye(3), _rot(1), _rot(2)
    h.push(a)
    h.push(b)
    assert h.undo() is not None and np.allclose(h.current, a)
    assert h.undo() is None  # nothing before the first frame
    assert np.allclose(h.redo(), b) and h.redo() is None
    h.undo()
    h.push(c)  # a new move drops the redo branch
    assert h.redo() is None and np.allclose(h.current, c)
    assert np.allclose(h.undo(), a)


def test_rule_summary_says_which_axes_are_free():
    bottle = F.rule_summary("bottle")
    assert bottle.needed == (2,) and "only TOP" in bottle.free and "TOP" in bottle.text
    mug = F.rule_summary("mug")
    assert mug.needed == (0, 1, 2) and len(mug.definitions) >= 2
    assert F.rule_summary("rolling pin").needed == (0,)
    assert F.rule_summary("ball").needed == ()
    unknown = F.rule_summary("not a category")
    assert "no orientation rule" in unknown.text and unknown.needed == (0, 1, 2)


def test_start_frame_puts_top_on_the_mean_up_from_the_nearest_axis_aligned_frame():
    frames = F.axis_aligned_frames(_rot(3))
    up = np.array([0.1, 0.2, 1.0])
    k, R = F.start_frame(frames, up)
    np.testing.assert_allclose(R[:, 2], up / np.linalg.norm(up), atol=1e-12)
    dots = frames[:, :, 2] @ (up / np.linalg.norm(up))
    assert dots[k] == pytest.approx(dots.max()) and k == int(np.flatnonzero(np.isclose(dots, dots.max()))[0])
    # only a small turn from that frame (the other axes stay near principal axes)
    assert F.angle_deg(frames[k], R) == pytest.approx(np.degrees(np.arccos(dots[k])), abs=1e-6)
