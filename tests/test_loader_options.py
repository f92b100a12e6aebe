"""Loader options, default downloads, notes said once per pass, and check_dataset, on tiny datasets in the
exact layouts (tests/dataset_fixtures.py)."""

from __future__ import annotations

import dataclasses
import fractions
import gzip
import json
import shutil
import sqlite3

import dataset_fixtures as fx
import numpy as np
import pytest

from every9d.data import LoadFailure, Sequence
from every9d.data.check import check_dataset
from every9d.data.loaders import iter_sequences, list_sequences, load_sequence, not_downloaded
from every9d.data.options import LoaderOptions, PassSummary, notes_of, select_frames
from every9d.errors import InputError

TEDDY, CAR = "teddy_bear/1-234-567", "car_(automobile)/9-876-543"


# ----------------------------------------------------------------------------------------------
# LoaderOptions


def test_options_defaults_roundtrip_and_frozen():
    o = LoaderOptions()
    assert o.to_dict() == {
        "depths": "auto",
        "point_cloud": "auto",
        "undistort": None,
        "load_stride": 1,
        "load_frames": None,
    }
    o2 = LoaderOptions.from_dict(json.loads(json.dumps({"depths": "off", "undistort": False, "load_frames": 30})))
    assert o2 == LoaderOptions(depths="off", undistort=False, load_frames=30)
    assert LoaderOptions.from_dict(o2.to_dict()) == o2
    with pytest.raises(dataclasses.FrozenInstanceError):
        o.depths = "on"
    assert o.undistort_for(True) is True and LoaderOptions(undistort=False).undistort_for(True) is False


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"depths": "yes"}, "data.depths"),
        ({"point_cloud": "full"}, "data.point_cloud"),
        ({"undistort": "auto"}, "data.undistort"),
        ({"load_stride": 0}, "data.load_stride"),
        ({"load_stride": 1.5}, "data.load_stride"),
        ({"load_stride": True}, "data.load_stride"),
        ({"load_frames": 0}, "data.load_frames"),
        ({"load_frames": "all"}, "data.load_frames"),
    ],
)
def test_bad_options_name_the_field(kwargs, field):
    with pytest.raises(InputError, match=field.replace(".", r"\.")):
        LoaderOptions(**kwargs)


def test_from_dict_rejects_unknown_fields():
    with pytest.raises(InputError, match="unknown field.*depth_maps.*known: depths"):
        LoaderOptions.from_dict({"depth_maps": "off"})


def test_select_frames_stride_then_uniform_cap():
    np.testing.assert_array_equal(select_frames(10, LoaderOptions()), np.arange(10))
    np.testing.assert_array_equal(select_frames(10, LoaderOptions(load_stride=3)), [0, 3, 6, 9])
    np.testing.assert_array_equal(select_frames(10, LoaderOptions(load_stride=2, load_frames=3)), [0, 4, 8])


# ----------------------------------------------------------------------------------------------
# uCO3D as the official downloader leaves it


@pytest.fixture
def default_download(tmp_path):
    """uCO3D with the downloader's defaults: no depth_maps.h5; the dense clouds skipped too."""
    root = tmp_path / "uco3d"
    spec = fx.write_uco3d(root)
    for p in list(root.rglob("depth_maps.h5")) + list(root.rglob("point_cloud.ply")):
        p.unlink()
    return root, spec


def test_default_download_loads_every_sequence_and_says_once_what_is_missing(default_download):
    root, spec = default_download
    summary = PassSummary()
    items = list(iter_sequences(root, "uco3d", summary=summary))
    assert all(isinstance(x, Sequence) for x in items) and len(items) == 2
    for seq in items:
        fs = spec[seq.video_id]
        assert seq.depths is None
        # the densest cloud present: the segmented one (the first 5 points of the fixture cloud)
        np.testing.assert_allclose(seq.points, fs.align_s * (fs.points[:5] @ fs.align_R + fs.align_T), atol=1e-5)
        kinds = {n.kind: n for n in notes_of(seq.meta)}
        assert kinds["depth_maps.h5"].cost == "surfaces from the point cloud only"
        assert "segmented_point_cloud.ply used" in kinds["point_cloud.ply"].cost
    lines = summary.lines()
    assert lines[0] == "2 sequences loaded, 0 failed"
    assert "depth_maps.h5: absent in 2 of 2 sequences -> surfaces from the point cloud only" in lines
    assert sum("depth_maps.h5" in line for line in lines) == 1  # said once, not per sequence


def test_required_files_fail_each_sequence_naming_the_file(default_download):
    root, _ = default_download
    items = list(iter_sequences(root, "uco3d", options=LoaderOptions(depths="on")))
    assert all(isinstance(x, LoadFailure) for x in items)
    assert all(x.path.endswith("depth_maps.h5") and "not found" in x.message for x in items)
    items = list(iter_sequences(root, "uco3d", options={"point_cloud": "dense"}))
    assert all(isinstance(x, LoadFailure) and x.path.endswith("/point_cloud.ply") for x in items)
    seq = load_sequence(root, "uco3d", TEDDY, options=LoaderOptions(point_cloud="none", depths="off"))
    assert seq.points is None and seq.depths is None and notes_of(seq.meta) == []


def test_nothing_at_all_says_what_to_use_instead(default_download):
    root, _ = default_download
    for p in list(root.rglob("*point_cloud.ply")):
        p.unlink()
    seq = load_sequence(root, "uco3d", TEDDY)
    costs = {n.kind: n.cost for n in notes_of(seq.meta)}
    assert costs["depth_maps.h5"] == "no depth and no point cloud: use reconstruction.backend=colmap"


def test_frame_stride_and_max_frames_apply_to_every_format(tmp_path):
    root = tmp_path / "uco3d"
    fx.write_uco3d(root)
    full = load_sequence(root, "uco3d", CAR)
    sub = load_sequence(root, "uco3d", CAR, options=LoaderOptions(load_stride=2))
    assert sub.frame_numbers.tolist() == [0, 2, 4] and sub.meta["frames_before_selection"] == 5
    np.testing.assert_array_equal(sub.image(1), full.image(2))
    assert sub.cameras[2] is not None and np.allclose(sub.cameras[2].R, full.cameras[4].R)
    co3d = tmp_path / "co3d"
    fx.write_co3d(co3d)
    assert len(load_sequence(co3d, "co3d", "hydrant/101_1_1", options=LoaderOptions(load_frames=2))) == 2


def _sql(root, *statements):
    con = sqlite3.connect(root / "metadata.sqlite")
    for st in statements:
        con.execute(*st) if isinstance(st, tuple) else con.execute(st)
    con.commit()
    con.close()


def test_uco3d_frames_without_camera_are_skipped_and_counted(tmp_path):
    root = tmp_path / "uco3d"
    spec = fx.write_uco3d(root)
    _sql(
        root,
        "UPDATE frame_annots SET _viewpoint_R = NULL, _viewpoint_T = NULL, _viewpoint_focal_length = NULL, "
        "_viewpoint_principal_point = NULL WHERE sequence_name = '1-234-567' AND frame_number IN (1, 3)",
    )
    seq = load_sequence(root, "uco3d", TEDDY)
    fs = spec[TEDDY]
    assert seq.frame_numbers.tolist() == [0, 2, 4] and seq.meta["frames_without_camera"] == 2
    dot = fs.align_s * (fx.DOT_WORLD @ fs.align_R + fs.align_T)
    for i, k in enumerate([0, 2, 4]):  # the frames kept are the right ones: dot where the camera projects
        uv = seq.cameras[i].project(dot[None])[0][0]
        np.testing.assert_allclose(uv, fs.dot_uv[k], atol=2e-4)
        assert np.abs(fx.dot_centre(seq.image(i)) - uv).max() < 1.0
    summary = PassSummary()
    list(iter_sequences(root, "uco3d", summary=summary))
    assert "frames without camera: skipped in 1 of 2 sequences (2 in all) -> fewer views" in summary.lines()


def test_uco3d_intrinsics_are_isotropic_whatever_the_column_says(tmp_path):
    root = tmp_path / "uco3d"
    fx.write_uco3d(root)
    _sql(root, "UPDATE frame_annots SET _viewpoint_intrinsics_format = 'ndc_norm_image_bounds'")
    seq = load_sequence(root, "uco3d", TEDDY)
    for cam in seq.cameras:
        np.testing.assert_allclose(cam.K, fx.K_CV, atol=1e-4)  # the legacy reading would scale fx by W/H
    assert any(n.kind == "_viewpoint_intrinsics_format" for n in notes_of(seq.meta))


def test_uco3d_variable_rate_rotated_video_gives_opencvs_frames(tmp_path):
    """A phone-like rgb video (90 degree tag, variable rate) behind real annotations: the loaded frames
    are the ones OpenCV reads at the annotated timestamps."""
    cv2 = pytest.importorskip("cv2")
    root = tmp_path / "uco3d"
    fx.write_uco3d(root, names=[("apple", "fruit", "s0")], n_video=12, positions=(0, 3, 6, 8, 11))
    sdir = root / "fruit/apple/s0"
    n = 12
    pts = np.concatenate([[0], np.cumsum(np.random.default_rng(5).choice([2000, 3000, 4500, 6000], n - 1))])
    frames = [fx.pattern_frame(k, fx.H, fx.W) for k in range(n)]  # coded portrait-as-landscape: W and H swapped
    fx.write_video(
        sdir / "rgb_video.mp4", frames, fps=30, gop=4, pts=pts, time_base=fractions.Fraction(1, 90000), rotation=90
    )
    times = [float(p) / 90000 for p in pts[[0, 3, 6, 8, 11]]]
    _sql(
        root,
        *[("UPDATE frame_annots SET frame_timestamp = ? WHERE frame_number = ?", (t, k)) for k, t in enumerate(times)],
    )
    seq = load_sequence(root, "uco3d", "apple/s0", options=LoaderOptions(undistort=False))
    assert seq.meta["video_rotation"] == 90 and seq.image(0).shape == (fx.H, fx.W, 3)
    cap = cv2.VideoCapture(str(sdir / "rgb_video.mp4"))
    for i, t in enumerate(times):
        cap.set(cv2.CAP_PROP_POS_MSEC, t * 1000)
        ok, ref = cap.read()
        np.testing.assert_array_equal(seq.image(i), ref[..., ::-1])


def test_uco3d_rotation_tag_against_wrong_size_is_named(tmp_path):
    root = tmp_path / "uco3d"
    fx.write_uco3d(root, names=[("apple", "fruit", "s0")], n_video=4, positions=(0, 3))
    sdir = root / "fruit/apple/s0"
    fx.write_video(sdir / "rgb_video.mp4", [fx.pattern_frame(k) for k in range(4)], rotation=90)
    with pytest.raises(InputError, match=r"rgb_video.mp4: frames are 48x64 \(WxH\) after its 90 degree rotation tag"):
        load_sequence(root, "uco3d", "apple/s0")


# ----------------------------------------------------------------------------------------------
# CO3Dv2 partial downloads


def test_co3d_sequences_without_folders_are_one_summary_line(tmp_path):
    root = tmp_path / "co3d"
    fx.write_co3d(root, n_frames=2, spec={"hydrant": [(f"{i}_{i}_{i}", "ndc_isotropic") for i in range(1, 5)]})
    for i in (2, 3, 4):
        shutil.rmtree(root / f"hydrant/{i}_{i}_{i}")
    assert list_sequences(root, "co3d") == ["hydrant/1_1_1"]
    assert not_downloaded(root, "co3d") == ["hydrant/2_2_2", "hydrant/3_3_3", "hydrant/4_4_4"]
    summary = PassSummary()
    items = list(iter_sequences(root, "co3d", summary=summary))
    assert [type(x) for x in items] == [Sequence]
    nd = [line for line in summary.lines() if line.startswith("not downloaded")]
    assert nd == [
        "not downloaded: 3 sequences listed in the annotations have no files on disk "
        "(e.g. hydrant/2_2_2, hydrant/3_3_3, hydrant/4_4_4)"
    ]


def test_co3d_partial_viewpoints_and_missing_depth_files(tmp_path):
    root = tmp_path / "co3d"
    fx.write_co3d(root, n_frames=4, spec={"bench": [("1_1_1", "ndc_isotropic")]})
    path = root / "bench/frame_annotations.jgz"
    fas = json.loads(gzip.open(path).read())
    fas[1]["viewpoint"] = None
    fx._jgz(path, fas)
    (root / "bench/1_1_1/depths/frame000003.jpg.geometric.png").unlink()
    seq = load_sequence(root, "co3d", "bench/1_1_1")
    assert seq.frame_numbers.tolist() == [1, 3, 4] and seq.meta["frames_without_camera"] == 1
    assert seq.depths is None and seq.points is not None
    kinds = {n.kind: n for n in notes_of(seq.meta)}
    assert kinds["depths/*.png"].cost == "surfaces from the point cloud only"
    with pytest.raises(InputError, match="frame000003.jpg.geometric.png: file not found"):
        load_sequence(root, "co3d", "bench/1_1_1", options=LoaderOptions(depths="on"))
    with pytest.raises(InputError, match="CO3Dv2 has one point cloud"):
        load_sequence(root, "co3d", "bench/1_1_1", options=LoaderOptions(point_cloud="sparse"))


# ----------------------------------------------------------------------------------------------
# check_dataset


def test_check_default_uco3d_download(default_download):
    root, _ = default_download
    _sql(
        root,
        "INSERT INTO sequence_annots (sequence_name, category, super_category, _video_path) "
        "VALUES ('5-555-555', 'apple', 'fruit', 'fruit/apple/5-555-555/rgb_video.mp4')",
    )
    check = check_dataset(root, "uco3d")
    lines = check.lines()
    assert check.ok and check.sequences == 2
    assert lines[0].startswith(f"uCO3D at {root}: 2 sequences on disk (depths=auto, point_cloud=auto")
    assert "rgb_video.mp4: 2 of 2 sequences present" in lines
    assert "depth_maps.h5: 0 of 2 sequences present -> surfaces from the point cloud only" in lines
    assert (
        "point_cloud.ply: 0 of 2 sequences present -> segmented_point_cloud.ply used: object points only, no scene points"
        in lines
    )
    assert "not downloaded: 1 sequence listed in metadata.sqlite has no files on disk (e.g. apple/5-555-555)" in lines
    assert lines[-1] == "ok: all 2 sequences load"
    strict = check_dataset(root, "uco3d", LoaderOptions(depths="on"))
    assert not strict.ok and set(strict.failing) == {TEDDY, CAR}
    assert "depth_maps.h5: 0 of 2 sequences present -> the sequence fails" in strict.lines()


def test_check_finds_malformed_files_without_loading(tmp_path):
    root = tmp_path / "uco3d"
    fx.write_uco3d(root)
    sdir = root / "vehicle/car_(automobile)/9-876-543"
    (sdir / "point_cloud.ply").write_bytes((sdir / "point_cloud.ply").read_bytes()[:30])  # truncated header
    (sdir / "mask_video.mkv").write_bytes(b"not a video")
    _sql(root, "UPDATE frame_annots SET frame_timestamp = 9.0 WHERE sequence_name = '1-234-567' AND frame_number = 4")
    check = check_dataset(root, "uco3d")
    assert not check.ok
    lines = check.lines()
    # the mask video: unreadable in one sequence, too short for the bad timestamp in the other
    assert check.files["point_cloud.ply"].malformed == 1 and check.files["mask_video.mkv"].malformed == 2
    assert any(
        line.startswith("rgb_video.mp4: 2 of 2 sequences present, 1 malformed (e.g.") and "past its 12 frames" in line
        for line in lines
    )
    assert set(check.failing) == {TEDDY, CAR}
    # the loader agrees with the check: both sequences fail
    assert all(isinstance(x, LoadFailure) for x in iter_sequences(root, "uco3d"))


def test_check_co3d_and_videos(
    tmp_path,
):
    root = tmp_path / "co3d"
    fx.write_co3d(root, n_frames=3)
    shutil.rmtree(root / "hydrant/102_2_2")
    (root / "hydrant/101_1_1/masks/frame000002.png").unlink()
    check = check_dataset(root, "co3d")
    lines = check.lines()
    assert "masks/*.png: 2 of 3 files present -> the sequence fails" in lines
    assert "images/*.jpg: 3 of 3 files present" in lines
    assert any(line.startswith("not downloaded: 1 sequence") for line in lines)
    assert not check.ok and list(check.failing) == ["hydrant/101_1_1"]

    videos = tmp_path / "videos"
    videos.mkdir()
    fx.write_video(videos / "mug.mp4", [fx.pattern_frame(k) for k in range(6)], rotation=90)
    (videos / "mug.json").write_text('{"category": "mug"}')
    fx.write_video(videos / "cup.mp4", [fx.pattern_frame(k) for k in range(6)])
    check = check_dataset(videos, "video")
    lines = check.lines()
    assert check.ok and "video files: 2 of 2 videos present" in lines
    assert (
        "<name>.json: 1 of 2 sequences present -> category from the clip's folder, else unknown (no orientation rule)"
        in lines
    )
    assert not any(line.startswith("category folders") for line in lines)  # the flat layout has none
    assert "rotation tag: 1 of 2 videos -> frames turned upright as OpenCV does" in lines
    assert not check_dataset(videos, "video", LoaderOptions(depths="on")).ok


def test_check_unreadable_index_blocks(tmp_path):
    root = tmp_path / "uco3d"
    root.mkdir()
    (root / "metadata.sqlite").write_bytes(b"garbage" * 100)
    check = check_dataset(root, "uco3d")
    assert not check.ok and "metadata.sqlite" in check.blocking[0]
    assert check.lines()[1].startswith("BLOCKING: ")


def test_check_videos_in_category_folders_says_which_folders_match_no_rule(tmp_path):
    clips = tmp_path / "clips"
    for rel in ("mug/IMG_0412.mp4", "kitchen/Mugs/IMG_0413.mp4", "Teddy_Bears/IMG_1.mp4", "stuff/IMG_2.mp4"):
        (clips / rel).parent.mkdir(parents=True, exist_ok=True)
        fx.write_video(clips / rel, [fx.pattern_frame(k) for k in range(4)])
    check = check_dataset(clips, "video")
    lines = check.lines()
    assert check.ok and check.sequences == 4 and "video files: 4 of 4 videos present" in lines
    assert "category folders: 3 of 4 match the orientation rules (Mugs -> mug, Teddy_Bears -> teddy bear, mug)" in lines
    assert any(line.startswith("category folders matching no rule: stuff (1 clips) -> ") for line in lines), lines


def test_bad_clips_get_one_line_each_and_the_others_go_on(tmp_path):
    from every9d.pipeline.stages.reconstruct import register_videos
    from every9d.reconstruction import ReconstructionConfig, ReconstructionFailed, reconstruct

    clips = tmp_path / "clips"
    (clips / "mug").mkdir(parents=True)
    fx.write_video(clips / "mug" / "good.mp4", [fx.pattern_frame(k) for k in range(4)])
    fx.write_video(clips / "mug" / "one.mp4", [fx.pattern_frame(0)])
    (clips / "mug" / "broken.mp4").write_bytes(b"not a video")
    ws, report = register_videos(tmp_path / "ws", clips, "video")
    assert report.added == 3 and len(report.failures) == 1
    line = report.failures[0]  # the sequence and the file once each, then why
    assert line.startswith("sequence mug/broken: ") and line.count("sequence mug/broken") == 1, line
    assert line.count(str(clips / "mug" / "broken.mp4")) <= 2 and "cannot open video" in line
    assert ws.stage_rows("reconstruct")["mug/broken"].status == "failed"
    one = load_sequence(clips, "video", "mug/one")
    with pytest.raises(ReconstructionFailed, match=r"mug/one: 1 frame\(s\); structure from motion needs at least 3"):
        reconstruct(one, ReconstructionConfig(backend="colmap"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no video sequences found there"):
        register_videos(tmp_path / "ws2", tmp_path / "empty", "video")
    assert str(LoadFailure("a/b", "/d/x.mp4", "sequence a/b: /d/x.mp4: bad")) == "sequence a/b: /d/x.mp4: bad"
