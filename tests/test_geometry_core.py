"""Core geometry: rotations, named similarities, cameras, poses, box fitting."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from every9d.errors import InputError
from every9d.geometry import (
    Box3D,
    Camera,
    Pose9D,
    Similarity,
    check_rotation,
    fit_box,
    geodesic_angle,
    random_rotations,
    rotation_from_6d,
    rotation_to_6d,
    umeyama,
)
from every9d.geometry.box import CORNER_SIGNS
from every9d.geometry.rotations import rotation_about
from every9d.geometry.transforms import FrameMismatchError

seeds = st.integers(0, 2**31 - 1)


@given(seeds)
def test_6d_roundtrip(seed):
    R = random_rotations(5, seed)
    np.testing.assert_allclose(rotation_from_6d(rotation_to_6d(R)), R, atol=1e-12)


def test_6d_gram_schmidt_of_perturbed_columns_is_rotation():
    d6 = np.array([2.0, 0.1, 0.0, 0.3, 1.5, 0.2])
    R = rotation_from_6d(d6)
    check_rotation(R)
    np.testing.assert_allclose(R[:, 0], d6[:3] / np.linalg.norm(d6[:3]))


@given(seeds, st.floats(0.0, np.pi))
def test_geodesic_angle_of_known_rotation(seed, angle):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    R0 = random_rotations(1, rng)[0]
    R1 = R0 @ rotation_about(axis, angle)
    assert abs(geodesic_angle(R0, R1) - angle) < 1e-7


def test_random_rotations_are_uniform():
    R = random_rotations(20000, 0)
    # Haar measure: the angle density is (1 - cos t) / pi, mean angle pi/2 + 2/pi.
    ang = geodesic_angle(np.eye(3), R)
    assert abs(ang.mean() - (np.pi / 2 + 2 / np.pi)) < 0.02
    assert np.abs(R.mean(axis=0)).max() < 0.02


def test_check_rotation_rejects_reflection_and_nan():
    with pytest.raises(InputError, match="not a rotation"):
        check_rotation(np.diag([1.0, 1.0, -1.0]), what="R")
    with pytest.raises(InputError, match="NaN"):
        check_rotation(np.full((3, 3), np.nan))
    near = np.eye(3) + 1e-3
    with pytest.raises(InputError):
        check_rotation(near)
    check_rotation(check_rotation(near, project=True))


@given(seeds)
@settings(max_examples=50)
def test_umeyama_recovers_similarity(seed):
    rng = np.random.default_rng(seed)
    R = random_rotations(1, rng)[0]
    s = float(rng.uniform(0.2, 5))
    t = rng.normal(size=3)
    src = rng.normal(size=(30, 3))
    dst = s * src @ R.T + t
    w = rng.uniform(0.1, 1.0, size=30)
    R2, t2, s2 = umeyama(src, dst, w)
    np.testing.assert_allclose(R2, R, atol=1e-8)
    np.testing.assert_allclose(t2, t, atol=1e-8)
    assert abs(s2 - s) < 1e-8


def test_umeyama_weights_ignore_outliers():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(20, 3))
    dst = src.copy()
    dst[:5] += 10.0  # outliers
    w = np.r_[np.zeros(5), np.ones(15)]
    R, t, s = umeyama(src, dst, w)
    np.testing.assert_allclose(R, np.eye(3), atol=1e-9)
    assert abs(s - 1) < 1e-9


@given(seeds)
def test_similarity_compose_inverse(seed):
    rng = np.random.default_rng(seed)
    a_from_b = Similarity(random_rotations(1, rng)[0], rng.normal(size=3), rng.uniform(0.5, 2), "a", "b")
    b_from_c = Similarity(random_rotations(1, rng)[0], rng.normal(size=3), rng.uniform(0.5, 2), "b", "c")
    p = rng.normal(size=(7, 3))
    a_from_c = a_from_b @ b_from_c
    assert (a_from_c.dst, a_from_c.src) == ("a", "c")
    np.testing.assert_allclose(a_from_c.apply(p), a_from_b.apply(b_from_c.apply(p)), atol=1e-10)
    np.testing.assert_allclose(a_from_c.matrix, a_from_b.matrix @ b_from_c.matrix, atol=1e-10)
    np.testing.assert_allclose((a_from_c.inverse() @ a_from_c).matrix, np.eye(4), atol=1e-10)
    back = Similarity.from_matrix(a_from_c.matrix)
    np.testing.assert_allclose(back.R, a_from_c.R, atol=1e-10)
    assert abs(back.scale - a_from_c.scale) < 1e-10


def test_similarity_frame_mismatch():
    with pytest.raises(FrameMismatchError, match="'b' and 'x'"):
        Similarity(dst="a", src="b") @ Similarity(dst="x", src="c")


def test_camera_projection_opencv():
    K = np.array([[100.0, 0, 50], [0, 100, 40], [0, 0, 1]])
    cam = Camera.look_at(eye=[0, -5, 0], target=[0, 0, 0], up=[0, 0, 1], K=K, width=100, height=80)
    uv, z = cam.project(np.array([[0.0, 0, 0], [1.0, 0, 0], [0, 0, 1.0]]))
    assert z[0] == pytest.approx(5)
    np.testing.assert_allclose(uv[0], [50, 40])
    # world +x appears to the right (+u), world up (+z) appears up (-v)
    assert uv[1, 0] > 50 and abs(uv[1, 1] - 40) < 1e-9
    assert uv[2, 1] < 40
    back = cam.unproject(uv, z)
    np.testing.assert_allclose(back, [[0, 0, 0], [1, 0, 0], [0, 0, 1]], atol=1e-9)
    np.testing.assert_allclose(cam.center, [0, -5, 0], atol=1e-12)


def test_pose_composition_and_corners():
    rng = np.random.default_rng(0)
    world_from_obj = Similarity(random_rotations(1, rng)[0], rng.normal(size=3), 2.0, "world", "obj")
    cam = Similarity(random_rotations(1, rng)[0], rng.normal(size=3), 1.0, "cam", "world")
    pose = Pose9D.from_transforms(cam, world_from_obj, [1.0, 2.0, 3.0])
    np.testing.assert_allclose(pose.extent, [2, 4, 6])
    c = pose.corners()
    # corner 1 differs from corner 0 only along +LEFT, by the full left extent.
    np.testing.assert_allclose(c[1] - c[0], pose.R[:, 0] * 2.0, atol=1e-12)
    np.testing.assert_allclose(c[4] - c[0], pose.R[:, 2] * 6.0, atol=1e-12)
    assert CORNER_SIGNS[3].tolist() == [1, 1, -1]


def test_fit_box_in_frame_is_robust():
    rng = np.random.default_rng(3)
    R = random_rotations(1, rng)[0]
    local = rng.uniform(-0.5, 0.5, size=(5000, 3)) * [2, 1, 0.5]
    pts = local @ R.T + [1, 2, 3]
    pts = np.vstack([pts, [[100, 100, 100]]])  # one far outlier
    frame_from_points = Similarity(R, [1, 2, 3], 1.0).inverse()
    box = fit_box(pts, frame_from_points, quantile=0.001)
    np.testing.assert_allclose(box.R, R, atol=1e-12)
    np.testing.assert_allclose(box.extent, [2, 1, 0.5], atol=0.02)
    np.testing.assert_allclose(box.center, [1, 2, 3], atol=0.02)
    assert box.contains(pts[:-1], margin=1e-3).mean() > 0.99
    with pytest.raises(InputError, match="at least 4"):
        fit_box(np.zeros((2, 3)))


def test_box_transformed_scales_extent():
    box = Box3D(np.eye(3), [0, 0, 0], [1, 2, 3], frame="src")
    T = Similarity(rotation_about([0, 0, 1], np.pi / 2), [1, 0, 0], 2.0, "ref", "src")
    b2 = box.transformed(T)
    np.testing.assert_allclose(b2.extent, [2, 4, 6])
    np.testing.assert_allclose(np.sort(b2.corners(), axis=0), np.sort(T.apply(box.corners()), axis=0), atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1])
def test_world_up_of_an_orbit_looking_down_is_the_up_it_was_filmed_with(seed):
    """A tilted orbit (cameras 20-45 deg above the object, each held upright) gives back its up (exactly at
    one elevation, within 5 deg at varying ones), in any world frame; a half orbit is biased towards the object but stays within 25 deg;
    cameras whose up directions cancel are refused."""
    from every9d.errors import InputError
    from every9d.geometry import random_rotations
    from every9d.geometry.camera import Camera, world_up

    rng = np.random.default_rng(seed)
    W = random_rotations(1, rng)[0]  # the dataset's world frame, unrelated to gravity
    up = W @ np.array([0.0, 0.0, 1.0])
    K = np.array([[100.0, 0, 64], [0, 100.0, 64], [0, 0, 1]])

    def orbit(angles, elevation=None):
        cams = []
        for a in angles:
            el = np.radians(rng.uniform(20, 45) if elevation is None else elevation)
            eye = 2.0 * np.array([np.cos(a) * np.cos(el), np.sin(a) * np.cos(el), np.sin(el)])
            cams.append(Camera.look_at(W @ eye, np.zeros(3), up, K, 128, 128))
        return cams

    even = world_up(orbit(np.linspace(0, 2 * np.pi, 24, endpoint=False), elevation=30.0))
    assert np.degrees(np.arccos(np.clip(even @ up, -1, 1))) < 1e-3  # the tilts cancel exactly
    full = world_up(orbit(np.linspace(0, 2 * np.pi, 24, endpoint=False)))
    assert np.degrees(np.arccos(np.clip(full @ up, -1, 1))) < 5.0  # elevations vary: nearly
    half = world_up(orbit(np.linspace(0, np.pi, 12)))
    assert np.degrees(np.arccos(np.clip(half @ up, -1, 1))) < 25.0
    cams = orbit([0.0])
    flipped = Camera.look_at(cams[0].center, np.zeros(3), -up, K, 128, 128)
    with pytest.raises(InputError, match="cancel"):
        world_up([cams[0], flipped])
    with pytest.raises(InputError, match="no cameras"):
        world_up([])
