"""Loader for the synthetic world's folder layout (docs/data-layout.md).

`list_sequences(root)` lists the video ids of `root/world.json`; `load_sequence(root, video_id)`
returns a lazy `Sequence` (frames are read from their files only on `.read(i)`) with exact ground
truth. Any malformed input raises `InputError` naming the sequence and the file.
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import numpy as np

from every9d.data.sequence import CallableSource, GroundTruth, Sequence
from every9d.data.synthetic.families import CATEGORIES
from every9d.data.synthetic.world import FORMAT_NAME
from every9d.errors import InputError
from every9d.geometry import Camera, Similarity
from every9d.orientation.rules import all_categories


def _read_json(path: Path, video_id: str | None = None):
    who = f"sequence {video_id}: " if video_id else "synthetic world: "
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{who}{path}: file not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{who}{path}: not valid JSON ({exc})") from None


def _world(root: Path) -> dict:
    return _indexed_world(root)[0]


def _parse_world(path: Path) -> dict:
    world = _read_json(path)
    if not isinstance(world, dict) or world.get("format") != FORMAT_NAME or not isinstance(world.get("videos"), list):
        raise InputError(f"synthetic world: {path}: expected an object with format '{FORMAT_NAME}' and a 'videos' list")
    return world


def _indexed_world(root: Path) -> tuple[dict, dict[str, dict]]:
    """world.json and its entries by video id, parsed once per file version: loading one video must not
    re-read an index of every video (that made a pass over a dataset O(N^2))."""
    path = Path(root) / "world.json"
    try:
        st = path.stat()
    except OSError:
        return _index(_parse_world(path))  # the parse names the missing file
    return _world_cached((str(path), st.st_mtime_ns, st.st_size))


@lru_cache(maxsize=4)
def _world_cached(key: tuple) -> tuple[dict, dict[str, dict]]:
    return _index(_parse_world(Path(key[0])))


def _index(world: dict) -> tuple[dict, dict[str, dict]]:
    by_id: dict[str, dict] = {}
    for v in world["videos"]:
        if isinstance(v, dict) and "video_id" in v:
            by_id.setdefault(str(v["video_id"]), v)
    return world, by_id


def list_sequences(root: Path, options=None) -> list[str]:
    """Video ids of the world at `root`, in generation order (`options`: see load_sequence)."""
    world = _world(root)
    try:
        return [str(v["video_id"]) for v in world["videos"]]
    except (KeyError, TypeError):
        raise InputError(
            f"synthetic world: {Path(root) / 'world.json'}: every entry of 'videos' needs a 'video_id'"
        ) from None


def _field(d: dict, key: str, video_id: str, path: Path, shape: tuple | None = None):
    if not isinstance(d, dict) or key not in d:
        raise InputError(f"sequence {video_id}: {path}: missing field '{key}'")
    if shape is None:
        return d[key]
    try:
        a = np.asarray(d[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"sequence {video_id}: {path}: field '{key}' must be numbers of shape {shape}") from None
    if a.shape != shape or not np.all(np.isfinite(a)):
        raise InputError(
            f"sequence {video_id}: {path}: field '{key}' must be finite numbers of shape {shape}, got shape {a.shape}"
        )
    return a


def _reader(video_id: str, path: Path, kind: str, depth_scale: float = 1.0):
    def read() -> np.ndarray:
        from PIL import Image

        try:
            with Image.open(path) as im:
                a = np.asarray(im)
        except FileNotFoundError:
            raise InputError(f"sequence {video_id}: {path}: frame file not found") from None
        except OSError as exc:
            raise InputError(f"sequence {video_id}: {path}: cannot decode image ({exc})") from None
        if kind == "image":
            if a.ndim == 2:
                a = np.repeat(a[..., None], 3, axis=2)
            return np.ascontiguousarray(a[..., :3], dtype=np.uint8)
        if kind == "mask":
            return (a > 127).astype(np.float32) if a.dtype == np.uint8 else (a > 0).astype(np.float32)
        return a.astype(np.float32) / np.float32(depth_scale)

    return read


def load_sequence(root: Path, video_id: str, options=None) -> Sequence:
    """The video `video_id` of the world at `root` as a lazy `Sequence` with ground truth.

    `options` (`every9d.data.options.LoaderOptions`): a synthetic world has every file, so only
    the choices that `every9d.data.loaders` applies to every format (frames, depths "off") matter.

    meta: "object_mesh" (path of the canonical mesh, metres), "image_paths" (the frames' image files),
    "bad" (only for deliberately bad videos), "params" (the object's shape parameters),
    "world_from_obj_per_frame" (moving objects).
    """
    root = Path(root)
    entry = _indexed_world(root)[1].get(video_id)
    if entry is None:
        raise InputError(f"sequence {video_id}: not listed in {root / 'world.json'}")
    vdir = root / video_id
    cam_path, obj_path = vdir / "cameras.json", vdir / "object.json"
    cams_json = _read_json(cam_path, video_id)
    obj = _read_json(obj_path, video_id)

    category = _field(obj, "category", video_id, obj_path)
    if category not in CATEGORIES and category not in all_categories():
        raise InputError(
            f"sequence {video_id}: {obj_path}: unknown category {category!r}; expected a category of the "
            f"orientation rules (`every9d rules --list`), such as {list(CATEGORIES)}"
        )
    wfo = _field(obj, "world_from_obj", video_id, obj_path)
    try:
        world_from_obj = Similarity(
            R=_field(wfo, "R", video_id, obj_path, (3, 3)),
            t=_field(wfo, "t", video_id, obj_path, (3,)),
            dst="world",
            src="obj",
        )
    except InputError as exc:
        if str(exc).startswith(f"sequence {video_id}"):
            raise
        raise InputError(f"sequence {video_id}: {obj_path}: world_from_obj: {exc}") from None
    extent = _field(obj, "extent", video_id, obj_path, (3,))
    if np.any(extent <= 0):
        raise InputError(f"sequence {video_id}: {obj_path}: extent must be positive, got {extent.tolist()}")

    frames = _field(cams_json, "frames", video_id, cam_path)
    width, height = (
        int(_field(cams_json, "width", video_id, cam_path)),
        int(_field(cams_json, "height", video_id, cam_path)),
    )
    depth_scale = float(_field(cams_json, "depth_scale", video_id, cam_path))
    if not isinstance(frames, list) or not frames:
        raise InputError(f"sequence {video_id}: {cam_path}: 'frames' must be a non-empty list")
    n_expected = entry.get("n_frames")
    if n_expected is not None and int(n_expected) != len(frames):
        raise InputError(
            f"sequence {video_id}: {cam_path}: {len(frames)} frames, but {root / 'world.json'} says {n_expected}"
        )
    if "world_from_obj_per_frame" in obj and len(obj["world_from_obj_per_frame"]) != len(frames):
        raise InputError(
            f"sequence {video_id}: {obj_path}: world_from_obj_per_frame has {len(obj['world_from_obj_per_frame'])} poses for {len(frames)} frames in {cam_path}"
        )

    cameras, numbers, files = [], [], {"image": [], "mask": [], "depth": []}
    for k, fr in enumerate(frames):
        where = f"{cam_path} frame {k}"
        try:
            cameras.append(
                Camera.from_Rt(
                    _field(fr, "K", video_id, cam_path, (3, 3)),
                    _field(fr, "R", video_id, cam_path, (3, 3)),
                    _field(fr, "t", video_id, cam_path, (3,)),
                    width,
                    height,
                )
            )
        except InputError as exc:
            if str(exc).startswith(f"sequence {video_id}"):
                raise
            raise InputError(f"sequence {video_id}: {where}: {exc}") from None
        numbers.append(int(_field(fr, "frame_number", video_id, cam_path)))
        for kind in files:
            p = vdir / str(_field(fr, kind, video_id, cam_path))
            if not p.is_file():
                raise InputError(f"sequence {video_id}: {p}: {kind} file of frame {numbers[-1]} not found")
            files[kind].append(p)
    if len(set(numbers)) != len(numbers):
        raise InputError(f"sequence {video_id}: {cam_path}: duplicate frame numbers")

    n = len(frames)
    src = {
        kind: CallableSource(
            n,
            (lambda i, ps=ps, kind=kind: _reader(video_id, ps[i], kind, depth_scale)()),
            describe=f"{video_id} {kind}s",
        )
        for kind, ps in files.items()
    }
    meta = {
        "object_mesh": str(vdir / str(obj.get("mesh", "object.ply"))),
        "params": obj.get("params", {}),
        "root": str(root),
        "image_paths": [str(p) for p in files["image"]],
    }
    if not Path(meta["object_mesh"]).is_file():
        raise InputError(f"sequence {video_id}: {meta['object_mesh']}: object mesh not found")
    if obj.get("bad"):
        meta["bad"] = str(obj["bad"])
    if "world_from_obj_per_frame" in obj:
        meta["world_from_obj_per_frame"] = [
            Similarity(R=np.asarray(p["R"]), t=np.asarray(p["t"]), dst="world", src="obj")
            for p in obj["world_from_obj_per_frame"]
        ]
    return Sequence(
        video_id=video_id,
        category=category,
        frame_numbers=np.asarray(numbers),
        images=src["image"],
        cameras=cameras,
        masks=src["mask"],
        depths=src["depth"],
        gt=GroundTruth(world_from_obj, extent),
        meta=meta,
    )
