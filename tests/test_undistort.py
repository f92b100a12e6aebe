"""Undistortion (every9d.data.undistort, numpy) against OpenCV's calls in uCO3D's loader, and through the
uCO3D loader: a dot drawn where a camera with a known k1 sees a 3D point lands, after undistortion, on
the pixel where the loaded (adjusted) camera projects that point."""

from __future__ import annotations

import dataset_fixtures as fx
import numpy as np
import pytest

from every9d.data.loaders import load_sequence
from every9d.data.options import LoaderOptions, notes_of
from every9d.data.undistort import (
    distortion_coeffs,
    optimal_new_camera_matrix,
    remap_bilinear,
    undistort_map,
    undistort_points,
)
from every9d.errors import InputError

cv2 = pytest.importorskip("cv2", reason="opencv-python-headless (the test extra) is the reference")

K = np.array([[100.0, 0.0, 81.5], [0.0, 98.0, 58.0], [0.0, 0.0, 1.0]])
SIZE = (160, 120)
DOT = (0.84, -0.12, 0.65)  # a world point seen >= 3.7 px away from where k1 = -0.15 moves it, in every frame
DISTORTIONS = {
    "k1": [-0.15, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0],
    "pincushion": [0.18, 0.02, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0],
    "full12": [-0.2, 0.05, 0.002, -0.001, 0.01, 0.03, -0.01, 0.004, 0.001, 0.0005, -0.001, 0.0003],
    "opencv5": [-0.1, 0.01, 0.001, 0.0, 0.002],
}


@pytest.mark.parametrize("name", DISTORTIONS)
def test_new_camera_matrix_and_map_equal_opencv(name):
    dist = np.array(DISTORTIONS[name], float)
    ref_K, _ = cv2.getOptimalNewCameraMatrix(K.astype(np.float32), dist.astype(np.float32), SIZE, 0.0, SIZE)
    ours = optimal_new_camera_matrix(
        K.astype(np.float32).astype(float), distortion_coeffs(dist.astype(np.float32)), SIZE
    )
    np.testing.assert_allclose(ours, ref_K, atol=2e-4)  # OpenCV returns float32
    assert np.abs(ours - K).max() > 0.5  # the adjustment is not a no-op
    m1, m2 = cv2.initUndistortRectifyMap(K, dist, None, ref_K.astype(float), SIZE, cv2.CV_16SC2)
    m = undistort_map(K, dist, ref_K.astype(float), SIZE)
    np.testing.assert_array_equal(m.x0, m1[..., 0])
    np.testing.assert_array_equal(m.y0, m1[..., 1])
    np.testing.assert_array_equal((m.fx * 32).astype(int), m2 & 31)
    np.testing.assert_array_equal((m.fy * 32).astype(int), m2 >> 5)


def test_remap_equals_opencv_on_images_and_masks():
    dist = np.array(DISTORTIONS["full12"])
    new_K, _ = cv2.getOptimalNewCameraMatrix(K, dist, SIZE, 0.0, SIZE)
    m1, m2 = cv2.initUndistortRectifyMap(K, dist, None, new_K, SIZE, cv2.CV_16SC2)
    m = undistort_map(K, dist, new_K, SIZE)
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (SIZE[1], SIZE[0], 3)).astype(np.uint8)
    mask = rng.random((SIZE[1], SIZE[0])).astype(np.float32)
    # the same samples and weights; float32 sums in another order differ in the last bit only
    np.testing.assert_allclose(remap_bilinear(mask, m), cv2.remap(mask, m1, m2, cv2.INTER_LINEAR), rtol=0, atol=1e-6)
    np.testing.assert_allclose(
        remap_bilinear(img.astype(np.float32), m),
        cv2.remap(img.astype(np.float32), m1, m2, cv2.INTER_LINEAR),
        rtol=0,
        atol=1e-4,
    )
    # uint8: sampled as uCO3D does ([0, 1] floats), rounded back: within one grey level of OpenCV
    ref = np.rint(cv2.remap(img.astype(np.float32) / 255, m1, m2, cv2.INTER_LINEAR) * 255)
    out = remap_bilinear(img, m)
    assert out.dtype == np.uint8 and np.abs(out - ref).max() <= 1 and np.mean(out != ref) < 0.01


def test_undistort_points_equals_opencv():
    dist = np.array(DISTORTIONS["full12"])
    uv = np.random.default_rng(1).uniform(0, SIZE, (200, 2))
    ref = cv2.undistortPoints(uv.reshape(-1, 1, 2), K, dist).reshape(-1, 2)
    np.testing.assert_allclose(undistort_points(uv, K, dist), ref, atol=1e-12)


def test_bad_coefficient_count_is_named():
    with pytest.raises(InputError, match="expected 4, 5, 8, 12 or 14"):
        distortion_coeffs([0.1, 0.2, 0.3])


@pytest.fixture
def distorted_uco3d(tmp_path):
    root = tmp_path / "uco3d"
    dist = np.array(DISTORTIONS["k1"])
    spec = fx.write_uco3d(
        root, names=[("apple", "fruit", "s0")], n_video=6, positions=(0, 2, 5), distortion=dist, size=SIZE, K=K, dot=DOT
    )
    return root, spec["apple/s0"], dist


def test_uco3d_undistorts_by_default_and_the_dot_lands_on_the_projection(distorted_uco3d):
    root, fs, dist = distorted_uco3d
    dot = fs.align_s * (np.array(DOT) @ fs.align_R + fs.align_T)  # aligned frame
    seq = load_sequence(root, "uco3d", "apple/s0")
    raw = load_sequence(root, "uco3d", "apple/s0", options=LoaderOptions(undistort=False))
    assert seq.meta["undistorted"] and not raw.meta["undistorted"]
    assert any(n.kind == "lens distortion" for n in notes_of(raw.meta))
    ref_K, _ = cv2.getOptimalNewCameraMatrix(K.astype(np.float32), dist.astype(np.float32), SIZE, 0.0, SIZE)
    for i in range(len(seq)):
        cam, cam_raw = seq.cameras[i], raw.cameras[i]
        np.testing.assert_allclose(cam.K, ref_K, atol=1e-3)  # K from uCO3D's float32 blobs
        np.testing.assert_allclose(cam_raw.K, K, atol=1e-3)
        np.testing.assert_allclose(cam.R, cam_raw.R)
        uv = cam.project(dot[None])[0][0]
        uv_raw = cam_raw.project(dot[None])[0][0]
        # undistorted frame: the dot is where the adjusted pinhole camera projects the point ...
        assert np.abs(fx.dot_centre(seq.image(i)) - uv).max() < 1.0  # the dot is drawn on whole pixels
        # ... while on the distorted frame the pinhole projection misses it by pixels (k1 = -0.15)
        assert np.linalg.norm(fx.dot_centre(raw.image(i)) - uv_raw) > 2.0
        # the mask went through the same remap as OpenCV's
        m1, m2 = cv2.initUndistortRectifyMap(
            cam_raw.K, dist.astype(np.float32).astype(float), None, cam.K, SIZE, cv2.CV_16SC2
        )
        np.testing.assert_allclose(seq.mask(i), cv2.remap(raw.mask(i), m1, m2, cv2.INTER_LINEAR), atol=1e-6)
        # depth maps are left as stored, as uCO3D's loader leaves them
        np.testing.assert_array_equal(seq.depth(i), raw.depth(i))


def test_zero_distortion_is_left_alone(tmp_path):
    root = tmp_path / "uco3d"
    fx.write_uco3d(root, names=[("apple", "fruit", "s0")], n_video=4, positions=(0, 3))
    seq = load_sequence(root, "uco3d", "apple/s0")
    assert not seq.meta["undistorted"]
    np.testing.assert_allclose(seq.cameras[0].K, fx.K_CV, atol=1e-4)


def test_undistorted_source_pickles_without_its_cache(distorted_uco3d):
    import pickle

    root, _, _ = distorted_uco3d
    seq = load_sequence(root, "uco3d", "apple/s0")
    first = seq.image(1)
    assert seq.images.maps[0]._cache  # taps built by the read
    clone = pickle.loads(pickle.dumps(seq.images))
    assert not clone.maps[0]._cache
    np.testing.assert_array_equal(clone.read(1), first)
