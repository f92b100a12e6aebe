"""Video frames as OpenCV returns them (the reference uCO3D's own loader uses): rotation tags applied and
`CAP_PROP_POS_MSEC` seeking, on constant, odd (29.58 fps) and variable-rate fixture videos written
with PyAV. Every comparison is pixel-exact against cv2 decoding the same file."""

from __future__ import annotations

import fractions

import dataset_fixtures as fx
import numpy as np
import pytest

from every9d.data.capture import display_rotation, opencv_seek_positions, rotation_from_matrix
from every9d.data.frame_sources import VideoSource, decode_all_frames, frames_at_timestamps, index_video, probe_video

cv2 = pytest.importorskip("cv2", reason="opencv-python-headless (the test extra) is the reference")

N = 36
TB = fractions.Fraction(1, 90000)


def _vfr_pts(n, seed=0):
    d = np.random.default_rng(seed).choice([2000, 3000, 4500, 6000], size=n)  # 15-45 fps, uneven
    return np.concatenate([[0], np.cumsum(d[:-1])])


VIDEOS = {
    "constant": dict(pts=[k * 9000 for k in range(N)], fps=10),
    "odd_29.58": dict(pts=[round(k * 90000 / 29.58) for k in range(N)], fps=fractions.Fraction(2958, 100)),
    "variable": dict(pts=_vfr_pts(N), fps=30),
    "variable_no_bframes": dict(pts=_vfr_pts(N, 1), fps=30, bframes=0),
}


@pytest.fixture(scope="module")
def videos(tmp_path_factory):
    root = tmp_path_factory.mktemp("videos")
    frames = [fx.pattern_frame(k) for k in range(N)]
    out = {}
    for name, spec in VIDEOS.items():
        path = root / f"{name}.mp4"
        fx.write_video(path, frames, fps=spec["fps"], gop=6, pts=spec["pts"], time_base=TB, bframes=spec.get("bframes"))
        out[name] = path
    mkv = root / "variable.mkv"
    fx.write_video(mkv, frames, fps=30, gop=6, pts=_vfr_pts(N, 2), time_base=TB)
    out["variable_mkv"] = mkv
    return out


def _cv_read_at(path, times):
    cap = cv2.VideoCapture(str(path))
    out = []
    for t in times:
        cap.set(cv2.CAP_PROP_POS_MSEC, t * 1000)
        ok, img = cap.read()
        out.append(img[..., ::-1].copy() if ok else None)
    cap.release()
    return out


def _times(index, seed):
    sec = (index.pts - index.start_pts) * index.time_base
    rng = np.random.default_rng(seed)
    # every frame's own timestamp, times between frames, and times past the end
    return np.concatenate([sec, rng.uniform(0, sec[-1], 25), [sec[-1] + 0.2, sec[-1] + 2.0]])


@pytest.mark.parametrize("name", [*VIDEOS, "variable_mkv"])
def test_seek_by_timestamp_matches_opencv_pixel_for_pixel(videos, name):
    path = videos[name]
    index = index_video(path)
    cap = cv2.VideoCapture(str(path))
    assert index.fps == pytest.approx(cap.get(cv2.CAP_PROP_FPS), rel=1e-12)
    assert index.total_frames == int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    times = _times(index, seed=len(name))
    positions = opencv_seek_positions(index, times)
    src = VideoSource(path, positions=np.clip(positions, 0, None), index=index)
    for i, (t, ref) in enumerate(zip(times, _cv_read_at(path, times))):
        if ref is None:
            assert positions[i] == -1, f"t={t}: OpenCV reads nothing, we chose frame {positions[i]}"
            continue
        assert positions[i] >= 0, f"t={t}: OpenCV reads a frame, we chose none"
        np.testing.assert_array_equal(src.read(i), ref, err_msg=f"{name}: t={t:.4f} s")


def test_variable_rate_seek_is_not_the_nearest_timestamp(videos):
    """On variable-rate video OpenCV's choice differs from the nearest frame (the issue's 7 of 25);
    we follow OpenCV, and a nearest-timestamp choice would not agree with it."""
    index = index_video(videos["variable"])
    sec = index.seconds
    ours = opencv_seek_positions(index, sec)
    nearest = frames_at_timestamps(index, sec)
    assert np.array_equal(nearest, np.arange(len(sec)))
    assert np.sum(ours != nearest) >= 5
    # frames are distinct: the wrong choice would show in the pixels
    full = decode_all_frames(videos["variable"])
    j = int(np.flatnonzero(ours != nearest)[0])
    assert np.abs(full[ours[j]].astype(int) - full[nearest[j]].astype(int)).mean() > 20


def test_constant_and_odd_rate_seek_returns_the_frame_at_the_timestamp(videos):
    for name in ("constant", "odd_29.58"):
        index = index_video(videos[name])
        np.testing.assert_array_equal(opencv_seek_positions(index, index.seconds), np.arange(len(index)))
        # timestamps computed as index / fps (what failed before) are fine too
        np.testing.assert_array_equal(
            opencv_seek_positions(index, np.arange(len(index)) / index.fps), np.arange(len(index))
        )


@pytest.fixture(scope="module")
def rotated(tmp_path_factory):
    root = tmp_path_factory.mktemp("rotated")
    frames = [fx.pattern_frame(k) for k in range(8)]
    out = {}
    for rot in (0, 90, 180, -90):
        path = root / f"rot{rot}.mp4"
        fx.write_video(path, frames, fps=10, gop=4, rotation=rot)
        out[rot] = path
    return out, frames


@pytest.mark.parametrize("rot", [0, 90, 180, -90])
def test_rotation_tag_applied_as_opencv_does(rotated, rot):
    paths, frames = rotated
    path = paths[rot]
    index = index_video(path)
    cap = cv2.VideoCapture(str(path))
    assert index.rotation == rot % 360
    # OpenCV's own reading of the tag (clockwise) is the same rotation
    assert (-int(cap.get(cv2.CAP_PROP_ORIENTATION_META))) % 360 == index.rotation
    assert display_rotation(path) == index.rotation
    h, w = frames[0].shape[:2]
    assert (index.height, index.width) == ((w, h) if rot in (90, -90) else (h, w))
    head = probe_video(path)
    assert (head.height, head.width, head.rotation) == (index.height, index.width, index.rotation)
    src = VideoSource(path, index=index)
    for k in [0, 5, 2, 7]:
        cap.set(cv2.CAP_PROP_POS_FRAMES, k)
        ok, ref = cap.read()
        got = src.read(k)
        np.testing.assert_array_equal(got, ref[..., ::-1])
        if rot:  # the tag is not a no-op: the unrotated frame differs
            assert got.shape != frames[k].shape or np.abs(got.astype(int) - frames[k].astype(int)).mean() > 20
    np.testing.assert_array_equal(decode_all_frames(path)[3], src.read(3))


def test_rotation_from_matrix_reads_ffmpeg_display_matrices():
    def tag(ccw_degrees):  # the tkhd matrix (a, b / c, d) a phone writes for a frame shown turned by ccw
        r = np.radians(ccw_degrees)
        return np.array([[np.cos(r), -np.sin(r), 0], [np.sin(r), np.cos(r), 0], [0, 0, 1.0]])

    for deg in (0, 90, 180, 270):
        assert rotation_from_matrix(tag(deg)) == deg
    assert rotation_from_matrix(tag(45)) == 0  # OpenCV only applies multiples of 90
    assert rotation_from_matrix(None) == 0


def test_not_mov_family_has_no_rotation(tmp_path):
    (tmp_path / "x.mkv").write_bytes(b"\x1aE\xdf\xa3" + b"\x00" * 40)
    assert display_rotation(tmp_path / "x.mkv") == 0
    assert display_rotation(tmp_path / "missing.mp4") == 0
