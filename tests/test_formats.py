"""Converters to and from external conventions, checked against each format's own definition."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from every9d.formats import imagenet3d, objectron, pytorch3d
from every9d.geometry import Camera, random_rotations
from every9d.geometry.box import box_corners

seeds = st.integers(0, 2**31 - 1)


def p3d_project(X_world, R, T, f, p, W, H, fmt):
    """PyTorch3D's own definition: row vectors, NDC with +x left / +y up, +-1 at the borders of
    the shorter side (isotropic) or of each side (norm_image_bounds)."""
    Xc = X_world @ R + T
    ndc = f * Xc[:, :2] / Xc[:, 2:3] + p
    if fmt == "ndc_isotropic":
        half = np.array([min(W, H) / 2.0] * 2)
    else:
        half = np.array([W / 2.0, H / 2.0])
    # NDC +x is the image's left, +y its top: pixel u grows to the right, v downwards.
    u = W / 2.0 - ndc[:, 0] * half[0]
    v = H / 2.0 - ndc[:, 1] * half[1]
    return np.stack([u, v], 1), Xc[:, 2]


@pytest.mark.parametrize("fmt", ["ndc_isotropic", "ndc_norm_image_bounds"])
@given(seed=seeds)
def test_pytorch3d_camera_projects_like_pytorch3d(fmt, seed):
    rng = np.random.default_rng(seed)
    W, H = 160, 90  # non-square, where the two NDC formats differ
    R = random_rotations(1, rng)[0]
    X = rng.normal(size=(20, 3))
    T = np.array([0.1, -0.2, 8.0]) - (X.mean(0) @ R)  # keep points in front
    f = rng.uniform(1.0, 3.0, size=2)
    p = rng.uniform(-0.2, 0.2, size=2)
    cam = pytorch3d.camera_from_pytorch3d(R, T, f, p, (H, W), fmt)
    uv, z = cam.project(X)
    uv_ref, z_ref = p3d_project(X, R, T, f, p, W, H, fmt)
    np.testing.assert_allclose(uv, uv_ref, atol=1e-8)
    np.testing.assert_allclose(z, z_ref, atol=1e-9)
    back = pytorch3d.camera_to_pytorch3d(cam, fmt)
    np.testing.assert_allclose(back["R"], R, atol=1e-12)
    np.testing.assert_allclose(back["T"], T, atol=1e-12)
    np.testing.assert_allclose(back["focal_length"], f, atol=1e-12)
    np.testing.assert_allclose(back["principal_point"], p, atol=1e-12)


def test_pytorch3d_camera_left_is_left():
    # PyTorch3D camera at the origin looking down +z: a point at +x (PyTorch3D's left) must appear
    # in the left half of the image, and +y (up) in the upper half.
    cam = pytorch3d.camera_from_pytorch3d(np.eye(3), [0, 0, 5], 2.0, [0, 0], (100, 100))
    uv, _ = cam.project(np.array([[1.0, 0, 0], [0, 1.0, 0]]))
    assert uv[0, 0] < 50 and abs(uv[0, 1] - 50) < 1e-9
    assert uv[1, 1] < 50 and abs(uv[1, 0] - 50) < 1e-9
    assert cam.K[0, 0] == pytest.approx(100.0)


def test_legacy_and_isotropic_agree_on_the_same_pixel():
    W, H = 200, 100
    cam_cv = Camera.from_Rt(np.array([[120.0, 0, 90], [0, 120, 55], [0, 0, 1]]), np.eye(3), [0, 0, 3], W, H)
    X = np.array([[0.3, -0.2, 1.0]])
    a = pytorch3d.camera_to_pytorch3d(cam_cv, "ndc_isotropic")
    b = pytorch3d.camera_to_pytorch3d(cam_cv, "ndc_norm_image_bounds")
    assert not np.allclose(a["focal_length"], b["focal_length"])
    ca = pytorch3d.camera_from_pytorch3d(
        a["R"], a["T"], a["focal_length"], a["principal_point"], (H, W), "ndc_isotropic"
    )
    cb = pytorch3d.camera_from_pytorch3d(
        b["R"], b["T"], b["focal_length"], b["principal_point"], (H, W), "ndc_norm_image_bounds"
    )
    np.testing.assert_allclose(ca.project(X)[0], cam_cv.project(X)[0], atol=1e-9)
    np.testing.assert_allclose(cb.project(X)[0], cam_cv.project(X)[0], atol=1e-9)


def test_pytorch3d_corner_order_roundtrip():
    c = box_corners(np.eye(3), np.zeros(3), np.array([2.0, 4.0, 6.0]))
    p3 = pytorch3d.corners_to_pytorch3d(c)
    # PyTorch3D corner j sits at its unit-box vertex, scaled to the box.
    np.testing.assert_allclose(p3, (pytorch3d.PYTORCH3D_UNIT_BOX - 0.5) * [2, 4, 6])
    np.testing.assert_allclose(pytorch3d.corners_from_pytorch3d(p3), c)


def test_objectron_corner_map():
    R = random_rotations(1, 3)[0]
    ext = np.array([1.0, 2.0, 3.0])  # left, back, top
    corners = box_corners(R, np.zeros(3), ext)
    kp = objectron.corners_to_keypoints(np.zeros(3), corners)
    R_o = objectron.rotation_to_objectron(R)
    ext_o = np.array([ext[0], ext[2], ext[1]])  # Objectron (x, y=top, z=front)
    # Objectron keypoint k sits at its listed signs along its own axes.
    expected = (objectron.OBJECTRON_CORNER_SIGNS * ext_o / 2) @ R_o.T
    np.testing.assert_allclose(kp[1:], expected, atol=1e-12)
    # +y of Objectron is TOP, +z is the front (= -BACK)
    np.testing.assert_allclose(R_o[:, 1], R[:, 2])
    np.testing.assert_allclose(R_o[:, 2], -R[:, 1])
    np.testing.assert_allclose(objectron.rotation_from_objectron(R_o), R, atol=1e-12)
    np.testing.assert_allclose(objectron.extent_from_objectron(ext_o), ext)
    c2 = objectron.keypoints_to_corners(kp)[1]
    np.testing.assert_allclose(c2, corners)


@given(st.floats(-np.pi, np.pi), st.floats(-1.5, 1.5), st.floats(-np.pi, np.pi))
def test_imagenet3d_roundtrip(a, e, t):
    R = imagenet3d.rotation_from_viewpoint(a, e, t)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    a2, e2, t2 = imagenet3d.viewpoint_from_rotation(R)
    np.testing.assert_allclose(imagenet3d.rotation_from_viewpoint(a2, e2, t2), R, atol=1e-9)
    assert abs(e2 - e) < 1e-6


def test_imagenet3d_known_values():
    # azimuth 0, elevation 0, theta 0: Rx(-pi/2) maps the CAD +y axis to camera -z... by the formula.
    R = imagenet3d.rotation_from_viewpoint(0.0, 0.0, 0.0)
    np.testing.assert_allclose(R, [[1, 0, 0], [0, 0, 1], [0, -1, 0]], atol=1e-12)
    R = imagenet3d.rotation_from_viewpoint(np.pi / 2, np.pi / 2, 0.0)  # elevation 90: Rx(0)
    np.testing.assert_allclose(R, [[0, 1, 0], [-1, 0, 0], [0, 0, 1]], atol=1e-12)
