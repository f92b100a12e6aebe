"""Loaders for CO3Dv2, uCO3D and plain videos, on tiny datasets written in each exact layout
(tests/dataset_fixtures.py). The cameras are written from known OpenCV cameras with PyTorch3D's own
definitions; each frame has a dot where a known 3D point projects, so sign/transpose errors show."""

from __future__ import annotations

import gzip
import pickle
import sqlite3

import dataset_fixtures as fx
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from every9d.data import LoadFailure, Sequence
from every9d.data.frame_sources import (
    VideoSource,
    decode_all_frames,
    frames_at_timestamps,
    index_video,
)
from every9d.data.loaders import FORMATS, iter_sequences, list_sequences, load_sequence
from every9d.data.options import LoaderOptions
from every9d.data.ply import read_ply_points
from every9d.errors import InputError
from every9d.geometry import Similarity


def _failures(items):
    return {x.video_id: x for x in items if isinstance(x, LoadFailure)}


def _loaded(items):
    return {x.video_id: x for x in items if isinstance(x, Sequence)}


# ----------------------------------------------------------------------------------------------
# CO3Dv2


@pytest.fixture
def co3d_root(tmp_path):
    root = tmp_path / "co3d"
    spec = fx.write_co3d(root)
    return root, spec


def test_co3d_cameras_project_known_point_onto_the_dot(co3d_root):
    root, spec = co3d_root
    assert list_sequences(root, "co3d") == sorted(spec)
    for vid, fs in spec.items():
        seq = load_sequence(root, "co3d", vid)
        assert seq.video_id == vid and len(seq) == 5
        assert seq.frame_numbers.tolist() == fs.frame_numbers
        for i in range(len(seq)):
            cam = seq.cameras[i]
            assert (cam.width, cam.height) == (fx.W, fx.H)
            uv, z = cam.project(fx.DOT_WORLD[None])
            # the pixel PyTorch3D's own formulas give, and the dot drawn in the image
            np.testing.assert_allclose(uv[0], fs.dot_uv[i], atol=1e-6)
            np.testing.assert_allclose(z[0], fs.dot_z[i], rtol=1e-9)
            img = seq.image(i)
            assert img.shape == (fx.H, fx.W, 3) and img.dtype == np.uint8
            assert np.abs(fx.dot_centre(img) - uv[0]).max() < 1.0
            # OpenCV ground truth: the camera the fixture started from
            R_cv, t_cv = fs.cameras_cv[i]
            np.testing.assert_allclose(cam.R, R_cv, atol=1e-9)
            np.testing.assert_allclose(cam.t, t_cv, atol=1e-9)
            np.testing.assert_allclose(cam.K, fx.K_CV, atol=1e-9)


def test_co3d_legacy_and_isotropic_intrinsics_give_the_same_pixel(co3d_root):
    root, spec = co3d_root
    iso = load_sequence(root, "co3d", "hydrant/101_1_1")
    legacy = load_sequence(root, "co3d", "hydrant/102_2_2")
    assert spec["hydrant/101_1_1"].p3d[0]["intrinsics_format"] == "ndc_isotropic"
    assert spec["hydrant/102_2_2"].p3d[0]["intrinsics_format"] == "ndc_norm_image_bounds"
    # the two formats store different numbers for one camera (image is not square) ...
    f_iso = spec["hydrant/101_1_1"].p3d[0]["focal_length"]
    f_leg = spec["hydrant/102_2_2"].p3d[0]["focal_length"]
    assert not np.allclose(f_iso, f_leg)
    # ... and both decode to the same pixel intrinsics
    for seq in (iso, legacy):
        for cam in seq.cameras:
            np.testing.assert_allclose(cam.K, fx.K_CV, atol=1e-9)
    assert legacy.meta["intrinsics_format"] == ["ndc_norm_image_bounds"]


def test_co3d_absent_intrinsics_format_means_legacy(co3d_root):
    import json

    root, spec = co3d_root
    path = root / "hydrant/frame_annotations.jgz"
    fas = json.loads(gzip.open(path).read())
    for fa in fas:
        if fa["sequence_name"] == "102_2_2":
            del fa["viewpoint"]["intrinsics_format"]  # data_types.py's default is the legacy format
    fx._jgz(path, fas)
    seq = load_sequence(root, "co3d", "hydrant/102_2_2")
    for cam in seq.cameras:
        np.testing.assert_allclose(cam.K, fx.K_CV, atol=1e-9)


def test_co3d_masks_depths_points_and_category(co3d_root):
    root, spec = co3d_root
    seq = load_sequence(root, "co3d", "hydrant/101_1_1")
    fs = spec["hydrant/101_1_1"]
    assert seq.category == "fireplug" and seq.meta["category_source"] == "map" and seq.meta["category_raw"] == "hydrant"
    for i in range(len(seq)):
        m = seq.mask(i)
        assert m.dtype == np.float32 and m.shape == (fx.H, fx.W)
        np.testing.assert_array_equal(m, fs.masks[i].astype(np.float32) / 255)
        d = seq.depth(i)
        np.testing.assert_array_equal(d, fs.depths[i])
        assert d[0, 0] == 0.0
        # the depth at the dot is the dot's camera depth (float16 storage: ~1e-3 relative)
        uv, z = seq.cameras[i].project(fx.DOT_WORLD[None])
        c, r = np.floor(uv[0]).astype(int)
        assert abs(d[r, c] - z[0]) < 2e-3 * z[0]
    np.testing.assert_allclose(seq.points, fs.points)
    assert seq.point_colors.shape == (21, 3) and seq.point_colors.dtype == np.uint8
    assert seq.meta["viewpoint_quality_score"] == 2.5


def test_co3d_depth_masks_applied_on_request(co3d_root):
    from every9d.data.co3d import CO3DConfig

    root, spec = co3d_root
    seq = load_sequence(
        root,
        "co3d",
        "hydrant/101_1_1",
        options=LoaderOptions(point_cloud="none"),
        config=CO3DConfig(apply_depth_masks=True),
    )
    d = seq.depth(2)
    assert np.all(d[1, :] == 0) and np.all(d[2:, :] == spec["hydrant/101_1_1"].depths[2][2:, :])
    assert seq.points is None


def test_co3d_unknown_category_is_kept_and_flagged(tmp_path):
    root = tmp_path / "co3d"
    fx.write_co3d(root, n_frames=2, spec={"hotdog": [("7_7_7", "ndc_isotropic")]})
    seq = load_sequence(root, "co3d", "hotdog/7_7_7")
    assert seq.category == "hotdog" and seq.meta["category_source"] == "unknown"


def test_co3d_sampling_is_lazy_and_uniform(co3d_root):
    root, spec = co3d_root
    seq = load_sequence(root, "co3d", "hydrant/102_2_2")
    sub = seq.sample(3)
    assert sub.frame_numbers.tolist() == [1, 3, 5]
    np.testing.assert_array_equal(sub.image(1), seq.image(2))
    assert sub.cameras[2] is seq.cameras[4]


def _corrupt(path):
    path.write_bytes(b"\x1f\x8b\x08\x00garbage-not-gzip")


def test_co3d_malformed_sequences_fail_alone(tmp_path):
    root = tmp_path / "co3d"
    spec = {
        "hydrant": [
            ("1_1_1", "ndc_isotropic"),
            ("2_2_2", "ndc_isotropic"),
            ("3_3_3", "ndc_isotropic"),
            ("4_4_4", "ndc_isotropic"),
        ],
        "teddybear": [("5_5_5", "ndc_isotropic")],
        "toytruck": [("6_6_6", "ndc_isotropic")],
    }
    fx.write_co3d(root, n_frames=3, spec=spec)
    # 1: a missing frame file
    missing = root / "hydrant/2_2_2/images/frame000002.jpg"
    missing.unlink()
    # 2: image size in the annotations disagrees with the file
    fa_path = root / "hydrant/frame_annotations.jgz"
    import json

    fas = json.loads(gzip.open(fa_path).read())
    for fa in fas:
        if fa["sequence_name"] == "3_3_3":
            fa["image"]["size"] = [fx.H + 2, fx.W]
    # 3: a sequence whose annotations name another category
    sas_path = root / "hydrant/sequence_annotations.jgz"
    sas = json.loads(gzip.open(sas_path).read())
    for sa in sas:
        if sa["sequence_name"] == "4_4_4":
            sa["category"] = "banana"
    fx._jgz(fa_path, fas)
    fx._jgz(sas_path, sas)
    # 4: a corrupt frame_annotations.jgz for a whole category
    _corrupt(root / "teddybear/frame_annotations.jgz")

    items = list(iter_sequences(root, "co3d"))
    assert len(items) == 6
    fails, ok = _failures(items), _loaded(items)
    assert set(ok) == {"hydrant/1_1_1", "toytruck/6_6_6"}
    assert ok["toytruck/6_6_6"].category == "truck"
    assert fails["hydrant/2_2_2"].path == str(missing) and "not found" in fails["hydrant/2_2_2"].message
    assert fails["hydrant/3_3_3"].path == str(root / "hydrant/3_3_3/images/frame000001.jpg")
    assert fails["hydrant/4_4_4"].path == str(sas_path) and "banana" in fails["hydrant/4_4_4"].message
    assert fails["teddybear/5_5_5"].path == str(root / "teddybear/frame_annotations.jgz")
    for vid, f in fails.items():
        assert f"sequence {vid}" in f.message
    with pytest.raises(InputError, match="hydrant/2_2_2"):
        load_sequence(root, "co3d", "hydrant/2_2_2")


def test_co3d_missing_viewpoint_field_is_named(tmp_path):
    import json

    root = tmp_path / "co3d"
    fx.write_co3d(root, n_frames=2, spec={"bench": [("1_1_1", "ndc_isotropic")]})
    path = root / "bench/frame_annotations.jgz"
    fas = json.loads(gzip.open(path).read())
    del fas[1]["viewpoint"]["T"]
    fx._jgz(path, fas)
    with pytest.raises(InputError, match=r"bench/1_1_1.*frame_annotations.jgz.*viewpoint.T"):
        load_sequence(root, "co3d", "bench/1_1_1")


@settings(max_examples=30, deadline=None)
@given(
    st.floats(-np.pi, np.pi),
    st.floats(-1.2, 1.2),
    st.floats(-np.pi, np.pi),
    st.floats(20, 200),
    st.floats(20, 200),
    st.floats(-15, 15),
    st.floats(-15, 15),
    st.sampled_from([(48, 64), (64, 48), (50, 50), (31, 97)]),
    st.sampled_from(["ndc_isotropic", "ndc_norm_image_bounds"]),
)
def test_viewpoint_conversion_matches_pytorch3d_projection(a, b, c, fxp, fyp, dcx, dcy, hw, fmt):
    from every9d.data.co3d import camera_from_viewpoint

    h, w = hw
    R_cv = fx.rotation_xyz(a, b, c)
    t_cv = np.array([0.1, -0.2, 3.0])
    K = np.array([[fxp, 0, w / 2 + dcx], [0, fyp, h / 2 + dcy], [0, 0, 1.0]])
    p3d = fx.to_pytorch3d(R_cv, t_cv, K, w, h, fmt)
    vp = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in p3d.items()}
    cam = camera_from_viewpoint(vp, (h, w), "test")
    rng = np.random.default_rng(0)
    X = rng.normal(size=(6, 3)) * 0.5
    uv, z = cam.project(X)
    for j in range(len(X)):
        uv_p3d, z_p3d = fx.project_pytorch3d(p3d, X[j], w, h)
        np.testing.assert_allclose(uv[j], uv_p3d, atol=1e-6)
        np.testing.assert_allclose(z[j], z_p3d, rtol=1e-9)


# ----------------------------------------------------------------------------------------------
# uCO3D


@pytest.fixture
def uco3d_root(tmp_path):
    root = tmp_path / "uco3d"
    spec = fx.write_uco3d(root)
    return root, spec


def _aligned(fs, X):
    return fs.align_s * (X @ fs.align_R + fs.align_T)


def test_uco3d_frames_cameras_alignment(uco3d_root):
    root, spec = uco3d_root
    assert list_sequences(root, "uco3d") == sorted(spec)
    seq = load_sequence(root, "uco3d", "car_(automobile)/9-876-543")
    fs = spec["car_(automobile)/9-876-543"]
    assert seq.category == "car automobile" and seq.meta["category_source"] == "rules"
    assert seq.frame_numbers.tolist() == [0, 1, 2, 3, 4]
    dot = _aligned(fs, fx.DOT_WORLD)
    for i in range(len(seq)):
        cam = seq.cameras[i]
        uv, z = cam.project(dot[None])
        np.testing.assert_allclose(uv[0], fs.dot_uv[i], atol=2e-4)  # float32 storage
        np.testing.assert_allclose(z[0], fs.align_s * fs.dot_z[i], rtol=1e-5)
        img = seq.image(i)
        # the frame at the annotation's timestamp: a dot there, not the unannotated frames' corner dot
        assert np.abs(fx.dot_centre(img) - uv[0]).max() < 1.0
        m = seq.mask(i)
        np.testing.assert_array_equal(m, fs.masks[i].astype(np.float32) / 255)
        d = seq.depth(i)
        np.testing.assert_allclose(d, fs.depths[i] * fs.align_s, rtol=1e-6)
        c, r = np.floor(uv[0]).astype(int)
        assert abs(d[r, c] - z[0]) < 1e-4 * z[0]
    np.testing.assert_allclose(seq.points, _aligned(fs, fs.points), atol=1e-5)
    assert isinstance(seq.meta["aligned_from_orig"], Similarity)


def test_uco3d_without_alignment_keeps_the_original_frame(uco3d_root):
    from every9d.data.uco3d import UCO3DConfig

    root, spec = uco3d_root
    fs = spec["teddy_bear/1-234-567"]
    seq = load_sequence(
        root,
        "uco3d",
        "teddy_bear/1-234-567",
        options=LoaderOptions(point_cloud="segmented"),
        config=UCO3DConfig(apply_alignment=False),
    )
    assert seq.category == "teddy bear"
    for i in range(len(seq)):
        uv, z = seq.cameras[i].project(fx.DOT_WORLD[None])
        np.testing.assert_allclose(uv[0], fs.dot_uv[i], atol=2e-4)
        np.testing.assert_allclose(seq.depth(i), fs.depths[i], rtol=1e-6)
        R_cv, t_cv = fs.cameras_cv[i]
        np.testing.assert_allclose(seq.cameras[i].R, R_cv, atol=1e-6)
    np.testing.assert_allclose(seq.points, fs.points[:5], atol=1e-6)


def test_uco3d_lazy_frames_equal_full_decode(uco3d_root):
    root, spec = uco3d_root
    fs = spec["teddy_bear/1-234-567"]
    seq = load_sequence(root, "uco3d", "teddy_bear/1-234-567")
    full = decode_all_frames(seq.meta["video_path"])
    assert len(full) == len(fs.video_frames)
    for i in [4, 0, 2, 2, 3, 1]:
        np.testing.assert_array_equal(seq.image(i), full[fs.annotated_positions[i]])


def _truncate(path, keep=0.5):
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def test_uco3d_malformed_sequences_fail_alone(tmp_path):
    import h5py

    root = tmp_path / "uco3d"
    names = [("apple", "fruit", f"s{i}") for i in range(7)]
    fx.write_uco3d(root, names=names, n_video=8, positions=(0, 2, 4, 7))
    seq_dir = lambda i: root / f"fruit/apple/s{i}"
    # s1: truncated rgb video
    _truncate(seq_dir(1) / "rgb_video.mp4")
    # s2: the mask video has fewer frames than the rgb video
    fx.write_video(seq_dir(2) / "mask_video.mkv", [np.zeros((fx.H, fx.W, 3), np.uint8)] * 5, lossless=True)
    # s3: a depth map missing from the h5
    with h5py.File(seq_dir(3) / "depth_maps.h5", "a") as h5:
        del h5["3"]
    # s6: a corrupt h5
    (seq_dir(6) / "depth_maps.h5").write_bytes(b"\x89HDF\r\n\x1a\n" + b"junk" * 50)
    # s4: an annotation timestamp past the end of the video
    con = sqlite3.connect(root / "metadata.sqlite")
    con.execute("UPDATE frame_annots SET frame_timestamp = 5.0 WHERE sequence_name = 's4' AND frame_number = 3")
    # s5: unknown (NULL) category
    con.execute("UPDATE sequence_annots SET category = NULL WHERE sequence_name = 's5'")
    con.commit()
    con.close()

    items = list(iter_sequences(root, "uco3d"))
    assert len(items) == 7
    fails, ok = _failures(items), _loaded(items)
    assert set(ok) == {"apple/s0"}
    assert fails["apple/s1"].path == str(seq_dir(1) / "rgb_video.mp4")
    assert fails["apple/s2"].path == str(seq_dir(2) / "mask_video.mkv") and "5 frames" in fails["apple/s2"].message
    assert fails["apple/s3"].path == str(seq_dir(3) / "depth_maps.h5") and "'3'" in fails["apple/s3"].message
    assert fails["apple/s4"].path == str(seq_dir(4) / "rgb_video.mp4") and "timestamp 5.0" in fails["apple/s4"].message
    assert fails["apple/s6"].path == str(seq_dir(6) / "depth_maps.h5") and "HDF5" in fails["apple/s6"].message
    assert fails["/s5"].path == str(root / "metadata.sqlite") and "category" in fails["/s5"].message
    for vid, f in fails.items():
        assert f"sequence {vid}" in f.message


def test_uco3d_corrupt_database_is_one_failure(tmp_path):
    root = tmp_path / "uco3d"
    fx.write_uco3d(root, names=[("apple", "fruit", "s0")], n_video=4, positions=(0, 3))
    (root / "metadata.sqlite").write_bytes(b"this is not an sqlite database" * 100)
    items = list(iter_sequences(root, "uco3d"))
    assert len(items) == 1 and isinstance(items[0], LoadFailure)
    assert items[0].video_id == "*" and items[0].path == str(root / "metadata.sqlite")
    with pytest.raises(InputError, match="metadata.sqlite"):
        load_sequence(root, "uco3d", "apple/s0")


def test_uco3d_bad_blob_is_named(tmp_path):
    root = tmp_path / "uco3d"
    fx.write_uco3d(root, names=[("apple", "fruit", "s0")], n_video=4, positions=(0, 3))
    con = sqlite3.connect(root / "metadata.sqlite")
    con.execute("UPDATE frame_annots SET _viewpoint_R = ? WHERE frame_number = 1", (b"\x00" * 12,))
    con.commit()
    con.close()
    with pytest.raises(InputError, match=r"apple/s0.*frame 1.*_viewpoint_R.*12 bytes"):
        load_sequence(root, "uco3d", "apple/s0")


# ----------------------------------------------------------------------------------------------
# Lazy video decoding


@pytest.fixture(scope="module")
def long_video(tmp_path_factory):
    path = tmp_path_factory.mktemp("vid") / "clip.mp4"
    frames = [fx.draw_frame(np.array([3.5 + (k % 50), 4.5 + (k % 37)]), shade=(5 * k) % 200) for k in range(60)]
    fx.write_video(path, frames, fps=30, gop=12)
    return path


def test_lazy_random_access_equals_full_decode(long_video):
    full = decode_all_frames(long_video)
    assert len(full) == 60
    src = VideoSource(long_video)
    assert len(src) == 60
    rng = np.random.default_rng(3)
    order = rng.integers(0, 60, 30)
    for k in order:
        np.testing.assert_array_equal(src.read(int(k)), full[int(k)])
    # a seek lands on a keyframe at most a GOP (12 frames) before the target
    assert src.decoded_frames <= 13 * len(order)


def test_sequential_reads_decode_each_frame_once(long_video):
    full = decode_all_frames(long_video)
    src = VideoSource(long_video)
    for k in range(60):
        np.testing.assert_array_equal(src.read(k), full[k])
    assert src.decoded_frames == 60 and src.seeks == 1


def test_video_source_subset_and_pickle(long_video):
    full = decode_all_frames(long_video)
    src = VideoSource(long_video, positions=[50, 10, 30])
    src.read(0)
    clone = pickle.loads(pickle.dumps(src))
    assert clone._container is None
    for i, k in enumerate([50, 10, 30]):
        np.testing.assert_array_equal(clone.read(i), full[k])


def test_frames_at_timestamps_maps_nearest_and_rejects_gaps(long_video):
    index = index_video(long_video)
    np.testing.assert_array_equal(frames_at_timestamps(index, [0.0, 1 / 30 + 0.004, 59 / 30]), [0, 1, 59])
    with pytest.raises(InputError, match="no video frame at timestamp"):
        frames_at_timestamps(index, [2.5], long_video)


# ----------------------------------------------------------------------------------------------
# Plain videos and image folders


def test_plain_video_file_and_folder(tmp_path, long_video):
    import shutil

    root = tmp_path / "videos"
    root.mkdir()
    shutil.copy(long_video, root / "mug_turn.mp4")
    (root / "mug_turn.json").write_text('{"category": "mug"}')
    folder = root / "shoe_walk"
    folder.mkdir()
    frames = [fx.draw_frame(np.array([10.5 + k, 20.5]), shade=30) for k in range(11)]
    for k, img in enumerate(frames):  # natural order: frame2 before frame10
        fx.Image.fromarray(img).save(folder / f"frame{k}.png")
    assert list_sequences(root, "video") == ["mug_turn", "shoe_walk"]

    seq = load_sequence(root, "video", "mug_turn")
    assert seq.cameras is None and len(seq) == 60 and seq.category == "mug" and seq.meta["category_source"] == "rules"
    assert seq.frame_numbers.tolist() == list(range(60))
    full = decode_all_frames(long_video)
    sub = seq.sample(7)
    assert sub.frame_numbers.tolist() == [0, 10, 20, 30, 39, 49, 59]
    for i, k in enumerate(sub.frame_numbers):
        np.testing.assert_array_equal(sub.image(i), full[k])

    seq2 = load_sequence(root, "video", "shoe_walk", category="shoe")
    assert seq2.category == "shoe" and len(seq2) == 11
    for k in (2, 10):
        np.testing.assert_array_equal(seq2.image(k), frames[k])
    # a single file given as the root
    single = load_sequence(root / "mug_turn.mp4", "video", "mug_turn")
    assert len(single) == 60 and single.category == "mug"
    assert load_sequence(root, "video", "shoe_walk").category == ""


def test_plain_video_truncated_fails_alone(tmp_path, long_video):
    import shutil

    root = tmp_path / "my videos"  # a space in the path: LoadFailure.path must still be the whole path
    root.mkdir()
    shutil.copy(long_video, root / "good.mp4")
    shutil.copy(long_video, root / "bad.mp4")
    _truncate(root / "bad.mp4", 0.6)
    (root / "good.json").write_text("{not json")
    items = list(iter_sequences(root, "video"))
    fails = _failures(items)
    assert set(fails) == {"bad", "good"}
    assert fails["bad"].path == str(root / "bad.mp4")
    assert fails["good"].path == str(root / "good.json")
    items = list(iter_sequences(root, "video", video_ids=["good"], category="cup"))
    assert isinstance(items[0], Sequence) and items[0].category == "cup"


# ----------------------------------------------------------------------------------------------
# Loader registry and PLY reader


def test_formats_registry_and_unknown_format(tmp_path):
    assert FORMATS.names() == ["synth", "co3d", "uco3d", "video"]
    from every9d.data import co3d

    assert FORMATS.get("co3d") is co3d
    with pytest.raises(InputError, match="unknown dataset format 'kitti'; expected synth, co3d, uco3d or video"):
        list_sequences(tmp_path, "kitti")


@pytest.mark.parametrize("binary", [True, False])
def test_ply_reader_roundtrip(tmp_path, binary):
    pts = np.random.default_rng(1).normal(size=(9, 3)).astype(np.float32)
    cols = np.random.default_rng(2).integers(0, 256, (9, 3))
    fx.write_ply(tmp_path / "p.ply", pts, cols, binary=binary)
    P, C = read_ply_points(tmp_path / "p.ply")
    np.testing.assert_allclose(P, pts, rtol=1e-6)
    np.testing.assert_array_equal(C, cols)
    data = (tmp_path / "p.ply").read_bytes()
    (tmp_path / "t.ply").write_bytes(data[: len(data) - 20])
    with pytest.raises(InputError, match="t.ply"):
        read_ply_points(tmp_path / "t.ply")


def test_plain_videos_in_category_folders_at_any_depth(tmp_path, long_video):
    import shutil

    root = tmp_path / "clips"
    for rel in ("mug/IMG_0412.MOV", "mug/IMG_0414.mp4", "kitchen/mugs/IMG_0413.mp4", "stuff/IMG_2.mp4", "top.mp4"):
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(long_video, root / rel)
    (root / "mug" / "IMG_0414.json").write_text('{"category": "cup"}')  # a sidecar wins over the folder
    frames = root / "Teddy_Bears" / "take one"
    frames.mkdir(parents=True)
    for k in range(5):
        fx.Image.fromarray(fx.draw_frame(np.array([10.5 + k, 20.5]), shade=30)).save(frames / f"f{k}.png")
    (root / ".thumbnails").mkdir()
    shutil.copy(long_video, root / ".thumbnails" / "x.mp4")  # hidden: no clip
    ids = list_sequences(root, "video")
    assert ids == [
        "Teddy_Bears/take one",
        "kitchen/mugs/IMG_0413",
        "mug/IMG_0412",
        "mug/IMG_0414",
        "stuff/IMG_2",
        "top",
    ]
    got = {v: load_sequence(root, "video", v) for v in ids}
    cats = {v: (s.category, s.meta["category_source"]) for v, s in got.items()}
    assert cats == {
        "Teddy_Bears/take one": ("teddy bear", "folder"),
        "kitchen/mugs/IMG_0413": ("mug", "folder"),  # the folder next to the clip, a plural
        "mug/IMG_0412": ("mug", "folder"),
        "mug/IMG_0414": ("cup", "rules"),
        "stuff/IMG_2": ("stuff", "unknown"),
        "top": ("", "none"),
    }
    assert len(got["mug/IMG_0412"]) == 60 and len(got["Teddy_Bears/take one"]) == 5
    assert any("matches no orientation rule" in n["what"] for n in got["stuff/IMG_2"].meta["notes"])
