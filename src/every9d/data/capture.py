"""What OpenCV's `cv2.VideoCapture` (FFmpeg backend) returns, computed from a video's headers.

uCO3D's own loader reads its videos with OpenCV (`capture.set(cv2.CAP_PROP_POS_MSEC, t * 1000);
capture.read()`), so its frames are defined by two OpenCV behaviours that every9d reproduces
without OpenCV (and without decoding):

1. **Rotation.** OpenCV rotates every frame by the container's display matrix
   (`CAP_PROP_ORIENTATION_AUTO`, on by default): multiples of 90 degrees only, flips ignored.
   `display_rotation(path)` reads that matrix from the MP4/MOV track header (`tkhd`, times the
   movie header `mvhd`, as FFmpeg's mov demuxer does) and returns the counter-clockwise
   rotation in {0, 90, 180, 270} that OpenCV applies (`np.rot90(frame, rotation // 90)`).
   Other containers carry no rotation here (0).

2. **Seeking by time.** `CAP_PROP_POS_MSEC` does not pick the frame nearest the timestamp. OpenCV
   (`CvCapture_FFMPEG::seek`) turns the time into a frame number `N = int(t * fps + 0.5)` with
   `fps` the stream's average frame rate, seeks the demuxer (`AVSEEK_FLAG_BACKWARD`) to the
   keyframe at or before frame `N - 16` (measured in `N / fps` seconds), numbers the keyframe it
   lands on from its timestamp (`int(fps * seconds + 0.5)`) and then counts decoded frames up to
   `N`. On a constant-rate video that is frame `N`; on a variable-rate one it is the keyframe plus
   (`N` minus the keyframe's number) frames, which can be several frames away from the frame whose
   timestamp is `t`. `opencv_seek_positions` replays that algorithm on the packet index.

   Where the demuxer lands: FFmpeg's mov demuxer seeks on the sample table, whose times are the
   decode timestamps shifted so that the first sample's equals its presentation time; matroska
   (no decode timestamps) seeks on presentation times. Both were checked against OpenCV 4.14 on
   constant, odd (29.58 fps) and variable-rate H.264 videos with B-frames (tests/test_video_decoding.py).
   The keyframe is assumed to be the first frame decoded after a seek (closed GOPs, which H.264
   and HEVC encoders write by default).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence as Seq
from pathlib import Path
from typing import Protocol

import numpy as np


class PacketIndex(Protocol):
    """What the seek replay reads of a video's packet index (`data.frame_sources.VideoIndex` has it; named
    here so that this module needs nothing of `frame_sources`, which imports it)."""

    @property
    def pts(self) -> np.ndarray: ...

    @property
    def keyframe_pts(self) -> np.ndarray: ...

    @property
    def keyframe_seek_ts(self) -> np.ndarray | None: ...

    @property
    def time_base(self) -> float: ...

    @property
    def fps(self) -> float: ...

    @property
    def total_frames(self) -> int: ...

    @property
    def start_pts(self) -> int: ...


# top-level ISO-BMFF boxes a MP4/MOV file can start with (anything else: not a MOV-family file)
_BMFF_FIRST_BOXES = {b"ftyp", b"moov", b"mdat", b"wide", b"free", b"skip", b"pnot", b"uuid"}
# OpenCV's delta (frames before the target it seeks to) and its growth rule
_SEEK_DELTA = 16


# ----------------------------------------------------------------------------------------------
# Rotation from the MP4/MOV headers


def _boxes(f, start: int, end: int):
    """(type, payload start, payload end) of the ISO-BMFF boxes in [start, end)."""
    pos = start
    while pos + 8 <= end:
        f.seek(pos)
        head = f.read(8)
        if len(head) < 8:
            return
        size, kind = struct.unpack(">I4s", head)
        hdr = 8
        if size == 1:
            big = f.read(8)
            if len(big) < 8:
                return
            size = struct.unpack(">Q", big)[0]
            hdr = 16
        elif size == 0:
            size = end - pos
        if size < hdr:
            return  # corrupt box: stop (FFmpeg would reject the file when decoding)
        yield kind, pos + hdr, min(pos + size, end)
        pos += size


def _matrix(f, at: int) -> np.ndarray | None:
    """The 3x3 display matrix (a, b, u / c, d, v / x, y, w) stored at `at`, as floats."""
    f.seek(at)
    raw = f.read(36)
    if len(raw) < 36:
        return None
    v = struct.unpack(">9i", raw)
    m = np.array(v, dtype=np.float64).reshape(3, 3)
    m[:, :2] /= 65536.0  # 16.16 fixed point
    m[:, 2] /= float(1 << 30)  # 2.30 fixed point
    return m


def _mvhd_matrix(f, start: int, end: int) -> np.ndarray | None:
    f.seek(start)
    version = f.read(1)
    if not version:
        return None
    # version/flags, 4 times (v1: 3 x 8 + 4 bytes), rate, volume, reserved 10 bytes
    off = 4 + (28 if version[0] == 1 else 16) + 4 + 2 + 10
    return _matrix(f, start + off) if start + off + 36 <= end else None


def _tkhd_matrix(f, start: int, end: int) -> np.ndarray | None:
    f.seek(start)
    version = f.read(1)
    if not version:
        return None
    # version/flags, times and track id (v1: 8 + 8 + 4 + 4 + 8), reserved 8, layer, group, volume, reserved
    off = 4 + (32 if version[0] == 1 else 20) + 8 + 2 + 2 + 2 + 2
    return _matrix(f, start + off) if start + off + 36 <= end else None


def _is_video_trak(f, start: int, end: int) -> bool:
    for kind, s, e in _boxes(f, start, end):
        if kind == b"mdia":
            for k2, s2, e2 in _boxes(f, s, e):
                if k2 == b"hdlr" and e2 - s2 >= 12:
                    f.seek(s2 + 8)
                    return f.read(4) == b"vide"
    return False


def display_matrix(path: Path | str) -> np.ndarray | None:
    """The display matrix of the first video track of a MP4/MOV file (track header times movie
    header, FFmpeg's `res_display_matrix`), or None if the file is not MOV-family or has none."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(8)
            if len(head) < 8 or head[4:8] not in _BMFF_FIRST_BOXES:
                return None
            size = path.stat().st_size
            for kind, s, e in _boxes(f, 0, size):
                if kind != b"moov":
                    continue
                movie = None
                for k2, s2, e2 in _boxes(f, s, e):
                    if k2 == b"mvhd":
                        movie = _mvhd_matrix(f, s2, e2)
                    elif k2 == b"trak" and _is_video_trak(f, s2, e2):
                        track = next(
                            (_tkhd_matrix(f, s3, e3) for k3, s3, e3 in _boxes(f, s2, e2) if k3 == b"tkhd"), None
                        )
                        if track is None:
                            return None
                        return track @ movie if movie is not None else track
                return None
    except OSError:
        return None
    return None


def rotation_from_matrix(m: np.ndarray | None) -> int:
    """Counter-clockwise degrees in {0, 90, 180, 270} that OpenCV rotates frames by for display
    matrix `m` (OpenCV: `-round(av_display_rotation_get)`, applied only at multiples of 90)."""
    if m is None:
        return 0
    s0, s1 = math.hypot(m[0, 0], m[1, 0]), math.hypot(m[0, 1], m[1, 1])
    if s0 == 0 or s1 == 0:
        return 0
    cw = round(math.degrees(math.atan2(m[0, 1] / s1, m[0, 0] / s0))) % 360  # OpenCV's rotation_angle
    return (-cw) % 360 if cw in (90, 180, 270) else 0


def display_rotation(path: Path | str) -> int:
    """Counter-clockwise rotation (0, 90, 180, 270) that OpenCV applies to the frames of `path`."""
    return rotation_from_matrix(display_matrix(path))


def rotate_frame(frame: np.ndarray, rotation: int) -> np.ndarray:
    """A decoded (coded-orientation) frame as OpenCV returns it: rotated counter-clockwise."""
    k = (rotation // 90) % 4
    return frame if k == 0 else np.ascontiguousarray(np.rot90(frame, k))


# ----------------------------------------------------------------------------------------------
# CAP_PROP_POS_MSEC seeking


def _c_round(x: float) -> int:
    """C's `(int64_t)(x + 0.5)`: truncation toward zero after adding a half."""
    return int(math.trunc(x + 0.5))


def opencv_seek_positions(index: PacketIndex, timestamps: Seq[float]) -> np.ndarray:
    """For each time `t` (seconds), the position (into `index.pts`, presentation order) of the frame
    `capture.set(cv2.CAP_PROP_POS_MSEC, t * 1000); capture.read()` returns, or -1 where that read
    fails (past the end). See the module docstring for the algorithm."""
    t_all = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    pts = index.pts
    n = len(pts)
    fps, tb, start = index.fps, index.time_base, index.start_pts
    total = index.total_frames
    keys = index.keyframe_pts if index.keyframe_seek_ts is None else index.keyframe_seek_ts
    key_pos = np.searchsorted(pts, index.keyframe_pts)

    def frame_number(p: int) -> int:  # CvCapture_FFMPEG::dts_to_frame_number
        return _c_round(fps * (p - start) * tb)

    first = frame_number(int(pts[0]))
    out = np.full(len(t_all), -1, dtype=np.int64)
    for j, t in enumerate(t_all):
        if not np.isfinite(t) or t < 0:
            continue
        target = min(_c_round(t * 1000.0 / 1000.0 * fps), total)
        delta = _SEEK_DELTA
        while True:
            tmp = max(target - delta, 0)
            ts = start + _c_round(tmp / fps / tb)
            # av_seek_frame(BACKWARD): the last keyframe whose seek time is <= ts (else the first)
            k = max(int(np.searchsorted(keys, ts, side="right")) - 1, 0) if n > 1 else 0
            kpos = int(key_pos[k])
            if target == 0:
                pos = kpos
                break
            if target == 1:
                pos = kpos + 1
                break
            f0 = frame_number(int(pts[kpos])) - first
            if f0 < 0 or f0 > target - 1:
                if tmp == 0 or delta >= (2**31 - 1) // 4:
                    pos = kpos + 1
                    break
                delta = delta * 2 if delta < 16 else delta * 3 // 2
                continue
            pos = kpos + target - f0
            break
        out[j] = pos if 0 <= pos < n else -1
    return out
