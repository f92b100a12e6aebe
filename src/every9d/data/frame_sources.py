"""Lazy frame sources: one image file per frame, or frames decoded on demand from a video file.

Every source here is a `FrameSource` (see `every9d.data.sequence`): `len(src)` frames, `src.read(i)`
decodes frame `i` only. Video sources never hold more than one decoded frame: they index the
packets once (no decoding), then seek to the nearest keyframe at or before the wanted frame and
decode forward, keeping the decoder's position so that reading frames in order costs one decode
per frame. Unreadable files raise `InputError` naming the file.

Value conventions (what `read` returns):
- "rgb": (H, W, 3) uint8 RGB.
- "mask": (H, W) float32 in [0, 1], the first channel / 255 (CO3D PNG masks store P(fg) * 255; uCO3D's
  mask video carries the mask in its first channel).
- "depth_f16png": (H, W) float32, a 16-bit PNG whose bits are a float16, times a per-frame scale
  (CO3Dv2's `depth.scale_adjustment`); non-finite values become 0 (unknown).
- "binary": (H, W) float32 in {0, 1}, pixel > 0 (CO3Dv2 depth masks).
"""

from __future__ import annotations

import bisect
import re
from collections.abc import Iterator
from collections.abc import Sequence as Seq
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from every9d.errors import InputError, require

IMAGE_KINDS = ("rgb", "mask", "depth_f16png", "binary")
IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
# Forward decoding is preferred over a seek unless the seek skips more frames than this.
SEEK_COST_FRAMES = 4
VIDEO_EXTENSIONS = (".mp4", ".mov", ".m4v", ".mkv", ".avi", ".webm", ".mpg", ".mpeg")


# ----------------------------------------------------------------------------------------------
# Image files


def decode_image_file(path: Path, kind: str = "rgb", scale: float = 1.0) -> np.ndarray:
    """Decode one image file as `kind` (see the module docstring). Raises InputError naming the file."""
    from PIL import Image, UnidentifiedImageError

    if kind not in IMAGE_KINDS:
        raise InputError(f"image kind must be one of {IMAGE_KINDS}, got {kind!r}")
    try:
        with Image.open(path) as im:
            if kind == "rgb":
                return np.asarray(im.convert("RGB"), dtype=np.uint8)
            if kind == "depth_f16png":
                if im.mode not in ("I;16", "I;16B", "I;16L", "I"):
                    raise InputError(f"{path}: expected a 16-bit depth PNG, got image mode {im.mode}")
                bits = np.asarray(im).astype(np.uint16)
                depth = bits.view(np.float16).astype(np.float32) * np.float32(scale)
                depth[~np.isfinite(depth)] = 0.0
                return depth
            arr = np.asarray(im)
    except FileNotFoundError as exc:
        raise InputError(f"{path}: file not found") from exc
    except (UnidentifiedImageError, OSError, SyntaxError) as exc:
        raise InputError(f"{path}: cannot decode image ({exc})") from exc
    if arr.ndim == 3:
        arr = arr[..., 0]
    if kind == "binary":
        return (arr > 0).astype(np.float32)
    # mask: 8-bit P(fg) * 255 (16-bit masks are scaled by their own range)
    top = 65535.0 if arr.dtype == np.uint16 or arr.max(initial=0) > 255 else 255.0
    return arr.astype(np.float32) / np.float32(top)


@dataclass
class ImageFileSource:
    """One image file per frame, decoded on `read`.

    Attributes:
        paths: F file paths.
        kind: one of IMAGE_KINDS.
        scales: (F,) per-frame value scale (depth only), or None for 1.
        expected_hw: (H, W) every frame must have, or None to accept any size.
        describe: who owns these frames, used in error messages (e.g. "sequence hydrant/1_2_3 images").
    """

    paths: list[Path]
    kind: str = "rgb"
    scales: np.ndarray | None = None
    expected_hw: tuple[int, int] | None = None
    describe: str = ""

    def __post_init__(self):
        self.paths = [Path(p) for p in self.paths]
        if self.kind not in IMAGE_KINDS:
            raise InputError(f"{self.describe}: image kind must be one of {IMAGE_KINDS}, got {self.kind!r}")
        if self.scales is not None:
            self.scales = np.asarray(self.scales, dtype=np.float64).reshape(-1)
            if len(self.scales) != len(self.paths):
                raise InputError(f"{self.describe}: {len(self.scales)} scales for {len(self.paths)} files")

    def __len__(self) -> int:
        return len(self.paths)

    def missing(self) -> list[Path]:
        """The paths that do not exist (a cheap check done at load time)."""
        return [p for p in self.paths if not p.is_file()]

    def read(self, i: int) -> np.ndarray:
        if not 0 <= i < len(self.paths):
            raise IndexError(f"{self.describe or 'image files'}: frame {i} out of range [0, {len(self.paths)})")
        scale = 1.0 if self.scales is None else float(self.scales[i])
        try:
            arr = decode_image_file(self.paths[i], self.kind, scale)
        except InputError as exc:
            raise InputError(f"{self.describe}: frame {i}: {exc}") from exc
        if self.expected_hw is not None and arr.shape[:2] != tuple(self.expected_hw):
            raise InputError(
                f"{self.describe}: {self.paths[i]}: image is {arr.shape[1]}x{arr.shape[0]} (WxH), "
                f"annotations say {self.expected_hw[1]}x{self.expected_hw[0]}"
            )
        return arr


def image_size_hw(path: Path) -> tuple[int, int]:
    """(H, W) of an image file from its header (no decoding)."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            return im.size[1], im.size[0]
    except FileNotFoundError as exc:
        raise InputError(f"{path}: file not found") from exc
    except (UnidentifiedImageError, OSError) as exc:
        raise InputError(f"{path}: cannot read image header ({exc})") from exc


def natural_key(name: str) -> list:
    """Sort key that orders "frame2" before "frame10"."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def list_image_files(folder: Path) -> list[Path]:
    """Image files directly inside `folder`, in natural filename order."""
    files = [p for p in Path(folder).iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS]
    return sorted(files, key=lambda p: natural_key(p.name))


# ----------------------------------------------------------------------------------------------
# Video files


@dataclass(frozen=True)
class VideoIndex:
    """What a video file holds, from its headers and packets (nothing decoded).

    Attributes:
        pts: (N,) presentation timestamps of the frames, sorted, in `time_base` units.
        keyframe_pts: sorted pts of the keyframes (where decoding can start).
        time_base: seconds per pts unit.
        width, height: size of the frames as `VideoSource` returns them (after `rotation`).
        stream_index: index of the video stream in the container.
        rotation: counter-clockwise degrees (0, 90, 180, 270) the frames are rotated by for display,
            from the container's display matrix, as OpenCV applies it (`every9d.data.capture`).
        fps: the frame rate OpenCV reports and seeks with (the stream's average rate).
        total_frames: the frame count OpenCV reports (the container's, else duration * fps).
        start_pts: the stream's start time in `time_base` units (OpenCV counts seconds from it).
        keyframe_seek_ts: (len(keyframe_pts),) the time the demuxer seeks on for each keyframe
            (decode timestamps shifted to the first frame's pts in MP4/MOV, else the pts).
    """

    pts: np.ndarray
    keyframe_pts: np.ndarray
    time_base: float
    width: int
    height: int
    stream_index: int
    rotation: int = 0
    fps: float = 0.0
    total_frames: int = 0
    start_pts: int = 0
    keyframe_seek_ts: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.pts)

    @property
    def seconds(self) -> np.ndarray:
        """(N,) frame times in seconds from the first frame."""
        return (self.pts - self.pts[0]) * self.time_base

    @property
    def coded_hw(self) -> tuple[int, int]:
        """(H, W) of the frames as stored, before rotation."""
        return (self.width, self.height) if self.rotation in (90, 270) else (self.height, self.width)


def _av():
    return require("av", "io", "Video decoding")


def _open_video(path: Path):
    av = _av()
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: video file not found")
    try:
        container = av.open(str(path), mode="r")
    except (av.FFmpegError, OSError, ValueError) as exc:
        raise InputError(f"{path}: cannot open video ({exc})") from exc
    if not container.streams.video:
        container.close()
        raise InputError(f"{path}: has no video stream")
    return container


def index_video(path: Path) -> VideoIndex:
    """Read the headers and packet table of a video (demux only, no decoding) and check it is not
    truncated."""
    from every9d.data.capture import display_rotation

    av = _av()
    path = Path(path)
    container = _open_video(path)
    try:
        stream = container.streams.video[0]
        pts, keys, key_dts, ends = [], [], [], []
        first_pkt: tuple | None = None  # (pts, dts) of the first packet in decode order
        try:
            for packet in container.demux(stream):
                if packet.pts is None or packet.size == 0:
                    continue  # the flush packet at the end
                if first_pkt is None:
                    first_pkt = (int(packet.pts), None if packet.dts is None else int(packet.dts))
                pts.append(int(packet.pts))
                if packet.is_keyframe:
                    keys.append(int(packet.pts))
                    key_dts.append(None if packet.dts is None else int(packet.dts))
                if packet.pos is not None and packet.pos >= 0:
                    ends.append(packet.pos + packet.size)
        except (av.FFmpegError, OSError) as exc:
            raise InputError(f"{path}: video is corrupt or truncated ({exc})") from exc
        if not pts:
            raise InputError(f"{path}: video has no frames")
        if ends and max(ends) > path.stat().st_size:
            raise InputError(
                f"{path}: video is truncated (packets end at byte {max(ends)}, file has {path.stat().st_size})"
            )
        if stream.time_base is None:
            raise InputError(f"{path}: video stream has no time base")
        pts_arr = np.array(sorted(pts), dtype=np.int64)
        if len(np.unique(pts_arr)) != len(pts_arr):
            raise InputError(f"{path}: video has duplicate frame timestamps")
        if not keys:
            keys, key_dts = [int(pts_arr[0])], [None]
        # where av_seek_frame lands: MP4/MOV seek on decode times shifted to the first pts (see capture)
        if first_pkt[1] is not None and all(d is not None for d in key_dts):
            shift = first_pkt[0] - first_pkt[1]
            seek_ts = [d + shift for d in key_dts]
        else:
            seek_ts = list(keys)
        order = np.argsort(keys, kind="stable")
        key_arr = np.array(keys, dtype=np.int64)[order]
        seek_arr = np.array(seek_ts, dtype=np.int64)[order]
        tb = float(stream.time_base)
        fps = float(stream.average_rate or 0) or float(stream.guessed_rate or 0) or 1.0 / tb  # OpenCV's get_fps
        total = int(stream.frames or 0)
        if total == 0:  # OpenCV: duration * fps when the container has no frame count
            dur = container.duration / 1e6 if container.duration else (stream.duration or 0) * tb
            total = int(np.floor(dur * fps + 0.5))
        rotation = display_rotation(path)
        w, h = int(stream.codec_context.width), int(stream.codec_context.height)
        if rotation in (90, 270):
            w, h = h, w
        return VideoIndex(
            pts=pts_arr,
            keyframe_pts=key_arr,
            time_base=tb,
            width=w,
            height=h,
            stream_index=int(stream.index),
            rotation=rotation,
            fps=fps,
            total_frames=total,
            start_pts=int(stream.start_time if stream.start_time is not None else pts_arr[0]),
            keyframe_seek_ts=seek_arr,
        )
    finally:
        container.close()


@dataclass(frozen=True)
class VideoHeader:
    """What a video's headers say (no packet scan, no decoding): frame size after `rotation`
    (counter-clockwise degrees, as OpenCV applies it), OpenCV's fps and frame count."""

    width: int
    height: int
    rotation: int
    fps: float
    total_frames: int


def probe_video(path: Path) -> VideoHeader:
    """Open a video's container headers only (for dataset checks). Raises InputError naming the file."""
    from every9d.data.capture import display_rotation

    path = Path(path)
    container = _open_video(path)
    try:
        stream = container.streams.video[0]
        tb = float(stream.time_base) if stream.time_base else 0.0
        fps = float(stream.average_rate or 0) or float(stream.guessed_rate or 0) or (1.0 / tb if tb else 0.0)
        total = int(stream.frames or 0)
        if total == 0:
            dur = container.duration / 1e6 if container.duration else (stream.duration or 0) * tb
            total = int(np.floor(dur * fps + 0.5))
        w, h = int(stream.codec_context.width), int(stream.codec_context.height)
    finally:
        container.close()
    rotation = display_rotation(path)
    if rotation in (90, 270):
        w, h = h, w
    return VideoHeader(w, h, rotation, fps, total)


def frames_at_timestamps(index: VideoIndex, timestamps: Seq[float], path: Path | str = "") -> np.ndarray:
    """Positions (into `index.pts`) of the frames nearest to `timestamps` (seconds); a timestamp farther
    than half a frame interval from every frame raises InputError (annotations and video disagree)."""
    t = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    sec = index.seconds
    pos = np.clip(np.searchsorted(sec, t), 1, max(len(sec) - 1, 1)) if len(sec) > 1 else np.zeros(len(t), int)
    if len(sec) > 1:
        left = sec[pos - 1]
        right = sec[pos]
        pos = np.where(np.abs(t - left) <= np.abs(right - t), pos - 1, pos)
    step = float(np.median(np.diff(sec))) if len(sec) > 1 else np.inf
    err = np.abs(sec[pos] - t)
    bad = np.flatnonzero(err > 0.5 * step + 1e-6)
    if len(bad):
        j = int(bad[0])
        raise InputError(
            f"{path}: no video frame at timestamp {t[j]:.4f} s (nearest {sec[pos[j]]:.4f} s; video has "
            f"{len(sec)} frames spanning {sec[0]:.3f}-{sec[-1]:.3f} s)"
        )
    return pos.astype(np.int64)


class VideoSource:
    """Lazy random access to (some of) the frames of a video file.

    `positions[i]` is the index (in presentation order) of the video frame returned by `read(i)`; by
    default every frame. The decoder state is kept between reads: reading forward within a group of
    pictures continues decoding, anything else seeks to the nearest keyframe at or before the target.
    The container is opened on first read and dropped when pickled (sources travel to worker processes).
    """

    def __init__(
        self,
        path: Path | str,
        positions: Seq[int] | np.ndarray | None = None,
        kind: str = "rgb",
        index: VideoIndex | None = None,
        describe: str = "",
    ):
        if kind not in ("rgb", "mask"):
            raise InputError(f"{describe}: video frame kind must be 'rgb' or 'mask', got {kind!r}")
        self.path = Path(path)
        self.kind = kind
        self.describe = describe or str(self.path)
        self.index = index if index is not None else index_video(self.path)
        n = len(self.index)
        self.positions = (
            np.arange(n, dtype=np.int64) if positions is None else np.asarray(positions, dtype=np.int64).reshape(-1)
        )
        if len(self.positions) and (self.positions.min() < 0 or self.positions.max() >= n):
            raise InputError(
                f"{self.describe}: {self.path}: frame positions must lie in [0, {n}), got {self.positions.min()}..{self.positions.max()}"
            )
        self.decoded_frames = 0  # how many frames the decoder produced (for tests and benchmarks)
        self.seeks = 0
        self._reset()

    def _reset(self) -> None:
        self._container = None
        self._frames: Iterator | None = None
        self._pos_pts: int | None = None  # pts of the last frame the decoder produced
        self._cached: tuple[int, np.ndarray] | None = None

    def __getstate__(self):
        state = self.__dict__.copy()
        for k in ("_container", "_frames", "_pos_pts", "_cached"):
            state[k] = None
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)

    def __len__(self) -> int:
        return len(self.positions)

    def close(self) -> None:
        if self._container is not None:
            self._container.close()
        self._reset()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    def read(self, i: int) -> np.ndarray:
        if not 0 <= i < len(self.positions):
            raise IndexError(f"{self.describe}: frame {i} out of range [0, {len(self.positions)})")
        return self.read_position(int(self.positions[i]))

    def read_position(self, k: int) -> np.ndarray:
        """The k-th frame of the video (presentation order), regardless of `positions`."""
        if self._cached is not None and self._cached[0] == k:
            return self._cached[1]
        av = _av()
        target = int(self.index.pts[k])
        try:
            frame = self._decode_to(target, av)
        except (av.FFmpegError, OSError) as exc:
            self.close()
            raise InputError(f"{self.describe}: {self.path}: cannot decode frame {k} ({exc})") from exc
        arr = self._convert(frame)
        self._cached = (k, arr)
        return arr

    def _needs_seek(self, target: int) -> bool:
        if self._frames is None or self._pos_pts is None or target <= self._pos_pts:
            return True
        # a keyframe after the decoder position and at or before the target: jumping there is cheaper
        # when it skips more frames than a seek costs (a decoder flush and refill)
        keys = self.index.keyframe_pts
        j = bisect.bisect_right(keys, target) - 1
        if j < 0 or keys[j] <= self._pos_pts:
            return False
        pts = self.index.pts
        skipped = int(np.searchsorted(pts, keys[j])) - int(np.searchsorted(pts, self._pos_pts)) - 1
        return skipped > SEEK_COST_FRAMES

    def _decode_to(self, target: int, av):
        if self._container is None:
            self._container = _open_video(self.path)
        stream = self._container.streams.video[0]
        if self._needs_seek(target):
            # backward=True lands on the last keyframe at or before `target` (seek flushes the decoder)
            self._container.seek(target, backward=True, any_frame=False, stream=stream)
            self._frames = self._container.decode(stream)
            self._pos_pts = None
            self.seeks += 1
        for frame in self._frames:
            self.decoded_frames += 1
            if frame.pts is None:
                continue
            self._pos_pts = int(frame.pts)
            if frame.pts == target:
                return frame
            if frame.pts > target:
                break
        self._frames = None
        raise InputError(
            f"{self.describe}: {self.path}: decoding did not reach frame pts {target} (truncated or corrupt video)"
        )

    def _convert(self, frame) -> np.ndarray:
        return _frame_array(frame, self.kind, self.index.rotation)


def _frame_array(frame, kind: str, rotation: int) -> np.ndarray:
    """A decoded frame as `read` returns it: rotated as OpenCV does, RGB uint8 or mask float32."""
    from every9d.data.capture import rotate_frame

    rgb = rotate_frame(frame.to_ndarray(format="rgb24"), rotation)
    if kind == "rgb":
        return rgb
    return rgb[..., 0].astype(np.float32) / np.float32(255.0)


def decode_all_frames(path: Path | str, kind: str = "rgb") -> list[np.ndarray]:
    """Every frame of a video decoded in one pass, rotated like `VideoSource` frames (the baseline
    lazy decoding is checked against)."""
    from every9d.data.capture import display_rotation

    path = Path(path)
    rotation = display_rotation(path)
    container = _open_video(path)
    try:
        return [_frame_array(frame, kind, rotation) for frame in container.decode(container.streams.video[0])]
    finally:
        container.close()


# ----------------------------------------------------------------------------------------------
# HDF5 depth maps (uCO3D)


@dataclass
class H5DepthSource:
    """Depth maps stored as datasets of one HDF5 file, one key per frame, times a per-frame scale.

    Attributes:
        path: the .h5 file.
        keys: F dataset names.
        scales: (F,) multipliers (e.g. depth scale adjustment times an alignment scale).
        describe: owner for error messages.
    """

    path: Path
    keys: list[str]
    scales: np.ndarray
    describe: str = ""
    _file: object = field(default=None, repr=False)

    def __post_init__(self):
        self.path = Path(self.path)
        self.scales = np.asarray(self.scales, dtype=np.float64).reshape(-1)
        if len(self.scales) != len(self.keys):
            raise InputError(f"{self.describe}: {len(self.scales)} scales for {len(self.keys)} depth keys")

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_file"] = None
        return state

    def __len__(self) -> int:
        return len(self.keys)

    def check(self) -> None:
        """Open the file and check that every key is there (raises InputError naming the file)."""
        h5py = require("h5py", "io", "Reading HDF5 depth maps")
        try:
            with h5py.File(self.path, "r") as f:
                present = set(f.keys())
        except FileNotFoundError as exc:
            raise InputError(f"{self.describe}: {self.path}: file not found") from exc
        except OSError as exc:
            raise InputError(f"{self.describe}: {self.path}: cannot open HDF5 file ({exc})") from exc
        missing = [k for k in self.keys if k not in present]
        if missing:
            raise InputError(
                f"{self.describe}: {self.path}: {len(missing)} depth maps missing, e.g. key {missing[0]!r}"
            )

    def read(self, i: int) -> np.ndarray:
        if not 0 <= i < len(self.keys):
            raise IndexError(f"{self.describe}: frame {i} out of range [0, {len(self.keys)})")
        h5py = require("h5py", "io", "Reading HDF5 depth maps")
        try:
            if self._file is None:
                self._file = h5py.File(self.path, "r")
            depth = np.asarray(self._file[self.keys[i]][()], dtype=np.float32)
        except (OSError, KeyError) as exc:
            raise InputError(f"{self.describe}: {self.path}: cannot read depth map {self.keys[i]!r} ({exc})") from exc
        depth = np.squeeze(depth)
        if depth.ndim != 2:
            raise InputError(
                f"{self.describe}: {self.path}: depth map {self.keys[i]!r} has shape {depth.shape}, expected (H, W)"
            )
        depth = depth * np.float32(self.scales[i])
        depth[~np.isfinite(depth)] = 0.0
        return depth
