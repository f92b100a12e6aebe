"""Plain videos: a video file (mp4, mov, mkv, ...) or a folder of images, without cameras.

`root` is either one video file / image folder, or a folder holding them at any depth, sorted the way
people sort clips: `clips/mug/IMG_0412.MOV`, `clips/kitchen/mugs/IMG_0413.MOV`, or flat with sidecars.
Every video file and every folder with images is one sequence (an image folder is not searched further).
The video id is the path below `root` without its extension (`mug/IMG_0412`; a clip at the top is its
stem); frame numbers are the decoded frame indices (positions in filename order for image folders).

The category comes from the `category` argument, else from a sidecar JSON next to the video
(`<name>.json` with {"category": ...}: a sidecar wins), else from the folder the clip is in, matched to
the orientation rules' categories (`every9d.orientation.rules.match_category`: case, `_`/`-`/space,
plurals), else "" (unknown). A folder name that matches no rule keeps its readable name, without a rule.

Frames are chosen by index (every decoded frame, in presentation order) and turned upright by the
container's rotation tag, as OpenCV returns them (phones record portrait video as landscape frames
with a 90 degree tag). There are no cameras, depths or point clouds: `LoaderOptions.depths = "on"`
or a named point cloud makes every sequence fail, and `undistort` changes nothing.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from every9d.data.frame_sources import (
    IMAGE_EXTENSIONS,
    VIDEO_EXTENSIONS,
    ImageFileSource,
    VideoSource,
    image_size_hw,
    list_image_files,
)
from every9d.data.loaders import readable_category, resolve_category
from every9d.data.options import LoaderOptions, Note, add_note
from every9d.data.sequence import Sequence
from every9d.errors import InputError
from every9d.orientation.rules import match_category


def _is_video(p: Path) -> bool:
    return p.is_file() and p.suffix.lower() in VIDEO_EXTENSIONS


def _is_image_folder(p: Path) -> bool:
    return p.is_dir() and any(c.is_file() and c.suffix.lower() in IMAGE_EXTENSIONS for c in p.iterdir())


def _entries(root: Path) -> dict[str, list[Path]]:
    """video id -> candidate paths under `root` (more than one means an ambiguous id)."""
    root = Path(root)
    if not root.exists():
        raise InputError(f"{root}: no such video file or folder")
    if root.is_file():
        if not _is_video(root):
            raise InputError(f"{root}: not a video file (expected one of {', '.join(VIDEO_EXTENSIONS)})")
        return {root.stem: [root]}
    out: dict[str, list[Path]] = {}

    def walk(folder: Path) -> None:
        for p in sorted(folder.iterdir()):
            if p.name.startswith("."):  # hidden files and folders (.DS_Store, .thumbnails) are no clips
                continue
            if _is_video(p):
                out.setdefault(p.relative_to(root).with_suffix("").as_posix(), []).append(p)
            elif p.is_dir():
                if _is_image_folder(p):
                    out.setdefault(p.relative_to(root).as_posix(), []).append(p)
                else:
                    walk(p)

    walk(root)
    if not out and _is_image_folder(root):
        out[root.name] = [root]
    return out


def folder_category(root: Path, path: Path) -> str | None:
    """The name of the folder a clip is in, when that is below `root` (the flat layout has none)."""
    parent = Path(path).parent
    return None if Path(root).is_file() or parent == Path(root) else parent.name


def list_sequences(root: Path, options: LoaderOptions | None = None) -> list[str]:
    """Video ids under `root` (see the module docstring)."""
    return sorted(_entries(Path(root)))


def _sidecar_category(path: Path) -> tuple[str | None, Path]:
    side = path.parent / f"{path.stem if path.is_file() else path.name}.json"
    if not side.is_file():
        return None, side
    try:
        data = json.loads(side.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{side}: cannot read sidecar JSON ({exc})") from exc
    if not isinstance(data, dict) or ("category" in data and not isinstance(data["category"], str)):
        raise InputError(f"{side}: sidecar must be a JSON object with a string 'category'")
    return data.get("category"), side


def load_sequence(
    root: Path, video_id: str, options: LoaderOptions | None = None, category: str | None = None
) -> Sequence:
    """Load a plain video or image folder as a Sequence with cameras=None (`options`: see the module
    docstring; the frame choice is applied by `every9d.data.loaders`)."""
    root = Path(root)
    candidates = _entries(root).get(video_id)
    if not candidates:
        raise InputError(f"sequence {video_id}: {root}: no video file or image folder named {video_id!r}")
    if len(candidates) > 1:
        raise InputError(f"sequence {video_id}: ambiguous, several files match: {', '.join(map(str, candidates))}")
    path = candidates[0]
    meta: dict = {"format": "video", "path": str(path)}
    folder = None
    if category is None:
        category, side = _sidecar_category(path)
        if category is not None:
            meta["sidecar"] = str(side)
        else:
            folder = folder_category(root, path)
    if category:
        name, source = resolve_category(category)
        meta["category_raw"] = category
        meta["category_source"] = source
    elif folder:
        matched = match_category(folder)
        name = matched if matched is not None else readable_category(folder)
        meta["category_raw"] = folder
        meta["category_source"] = "folder" if matched is not None else "unknown"
        if matched is None:
            add_note(
                meta, Note("category", f"folder {folder!r} matches no orientation rule", "no orientation rule applies")
            )
    else:
        name = ""
        meta["category_source"] = "none"
        add_note(
            meta,
            Note("category", "unknown (no sidecar <name>.json, no category folder)", "no orientation rule applies"),
        )
    describe = f"sequence {video_id}"
    if path.is_file():
        try:
            images = VideoSource(path, kind="rgb", describe=f"{describe} frames")
        except InputError as exc:
            raise InputError(f"{describe}: {exc}") from exc
        meta["fps"] = images.index.fps
        meta["video_rotation"] = images.index.rotation
    else:
        files = list_image_files(path)
        # every frame of one video has the first frame's size (checked as frames are read)
        images = ImageFileSource(files, "rgb", expected_hw=image_size_hw(files[0]), describe=f"{describe} frames")
        meta["image_paths"] = [str(p) for p in files]
    add_note(
        meta,
        Note("cameras", "none in plain videos", "cameras from structure from motion (reconstruction.backend=colmap)"),
    )
    return Sequence(
        video_id=video_id, category=name, frame_numbers=np.arange(len(images)), images=images, cameras=None, meta=meta
    )


def write_clip(path: Path | str, frames, fps: int = 30, crf: int = 18) -> Path:
    """Encode RGB frames ((H, W, 3) uint8, even H and W) as an H.264 mp4, as a phone would store a clip:
    no cameras, masks or depth, lossy frames (x264 at `crf`). For demos and tests of the plain-video path.
    The same frames give the same file on every run and machine: x264 runs one thread and without its
    macroblock-tree rate control (with it, writes of the same frames in one process differed from one to the
    next, and COLMAP then saw other frames; benchmarks/RESULTS.md "The demo's clips were not the same")."""
    from every9d.cache import atomic_write
    from every9d.errors import require

    av = require("av", "io", "Writing clips")
    path = Path(path)
    frames = list(frames)
    if not frames:
        raise InputError(f"{path}: no frames to write")
    h, w = frames[0].shape[:2]
    if h % 2 or w % 2 or frames[0].ndim != 3 or frames[0].shape[2] != 3:
        raise InputError(f"{path}: expected (H, W, 3) frames with even H and W (H.264 4:2:0), got {frames[0].shape}")

    def encode(tmp: Path) -> None:
        with av.open(str(tmp), mode="w", format="mp4") as container:
            options = {"crf": str(crf), "threads": "1", "x264-params": "mbtree=0"}
            stream = container.add_stream("libx264", rate=fps, options=options)
            stream.pix_fmt = "yuv420p"
            stream.width, stream.height = w, h
            for i, img in enumerate(frames):
                if img.shape != (h, w, 3):
                    raise InputError(f"{path}: every frame must be {h}x{w}x3, got {img.shape}")
                frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img, dtype=np.uint8), format="rgb24")
                frame.pts = i
                for packet in stream.encode(frame):
                    container.mux(packet)
            for packet in stream.encode():
                container.mux(packet)

    atomic_write(path, encode)  # a clip half written is never left where the loader would take it for one
    return path
