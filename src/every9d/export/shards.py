"""The per-frame WebDataset sample (the contract shared with `every9d.model`, docs/export-format.md) and
the shard files that hold them.

Shards are `DIR/shards/{train,test}-%06d.tar`, plain (ustar) tar files as WebDataset reads them. One
sample per frame, key `<escaped video id>/<frame:06d>`; its files:
- `rgb.jpg`: the square mask crop (see `every9d.export.crops`), JPEG;
- `depth.png`: 16-bit PNG, depth (camera z, the units of `t`) = value * depth_scale, 0 = unknown; absent
  when the frame has no depth (`has_depth` false);
- `mask.png`: 8-bit, 255 = object;
- `pose.json`: video_id, frame, category, rule, symmetry, K (3x3 of the stored crop, in its pixels),
  R (3x3 cam_from_obj), t (3), extent (3), crop_box [x0, y0, x1, y1] (original pixels), image_size
  [W, H] (original frame), depth_scale (None without depth), has_depth, split, schema_version; and
  depth_kind: "dense" (the dataset's depth), "sparse" (the reconstruction's masked cloud projected by
  the frame's camera, where the dataset has no depth: most pixels 0 = unknown) or None (absent in older
  samples).

Video ids are escaped so that the key holds no ".": WebDataset splits a file name into key and
extension at the first dot of its last path component. "%" becomes "%25" and "." becomes "%2E"
(percent-encoding, reversed by `unescape_video_id`); "/" stays (CO3D ids are `<category>/<sequence>`).

`shards/index.json` lists every shard with its sample count; the loader needs the counts to split an
epoch exactly across ranks and workers without reading the tars first.
"""

from __future__ import annotations

import io
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from every9d.errors import BASE, InputError, require

SAMPLE_SCHEMA_VERSION = 1
INDEX_FILE = "index.json"
SHARD_PATTERN = "{split}-{index:06d}.tar"
POSE_FIELDS = (
    "video_id",
    "frame",
    "category",
    "rule",
    "symmetry",
    "K",
    "R",
    "t",
    "extent",
    "crop_box",
    "image_size",
    "depth_scale",
    "has_depth",
    "split",
    "schema_version",
)


def escape_video_id(video_id: str) -> str:
    """Percent-encode '%' and '.' so that a sample key has no dot (reversible)."""
    return video_id.replace("%", "%25").replace(".", "%2E")


def unescape_video_id(escaped: str) -> str:
    return escaped.replace("%2E", ".").replace("%2e", ".").replace("%25", "%")


def sample_key(video_id: str, frame: int) -> str:
    return f"{escape_video_id(video_id)}/{int(frame):06d}"


def parse_key(key: str) -> tuple[str, int]:
    """(video_id, frame) of a sample key."""
    head, _, tail = key.rpartition("/")
    if not head or not tail.isdigit():
        raise InputError(f"sample key {key!r}: expected '<video id>/<frame number>'")
    return unescape_video_id(head), int(tail)


def _webdataset():
    return require("webdataset", BASE, "Writing and reading WebDataset shards")


# ----------------------------------------------------------------------------------------------
# Encoding and decoding one sample


def encode_sample(
    key: str,
    rgb: np.ndarray,
    mask: np.ndarray,
    depth_values: np.ndarray | None,
    pose: dict,
    jpeg_quality: int = 90,
    png_compression: int = 1,
) -> dict:
    """The files of one sample as bytes: rgb (S, S, 3) uint8, mask (S, S) bool, depth uint16 or None."""
    from PIL import Image

    missing = [k for k in POSE_FIELDS if k not in pose]
    if missing:
        raise InputError(f"sample {key}: pose is missing {missing}")
    out: dict[str, str | bytes] = {"__key__": key}
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb, dtype=np.uint8)).save(buf, format="JPEG", quality=int(jpeg_quality))
    out["rgb.jpg"] = buf.getvalue()
    buf = io.BytesIO()
    Image.fromarray(np.where(np.asarray(mask, bool), 255, 0).astype(np.uint8)).save(
        buf, format="PNG", compress_level=int(png_compression)
    )
    out["mask.png"] = buf.getvalue()
    if depth_values is not None:
        buf = io.BytesIO()
        Image.fromarray(np.ascontiguousarray(depth_values, dtype=np.uint16)).save(
            buf, format="PNG", compress_level=int(png_compression)
        )
        out["depth.png"] = buf.getvalue()
    out["pose.json"] = json.dumps(pose).encode()
    return out


def decode_sample(raw: dict, where: str = "") -> dict:
    """A raw sample (file suffix -> bytes, `__key__`) -> {"key", "rgb" (H, W, 3) uint8, "depth" (H, W)
    float32 (0 = unknown, zeros without depth), "mask" (H, W) bool, and every pose.json field}."""
    from PIL import Image

    key = raw.get("__key__", "?")
    where = where or f"sample {key}"
    for part in ("rgb.jpg", "mask.png", "pose.json"):
        if part not in raw:
            raise InputError(f"{where}: missing {part} (has {sorted(k for k in raw if not k.startswith('__'))})")
    try:
        pose = json.loads(raw["pose.json"])
        with Image.open(io.BytesIO(raw["rgb.jpg"])) as im:
            rgb = np.array(im.convert("RGB"), dtype=np.uint8)
        with Image.open(io.BytesIO(raw["mask.png"])) as im:
            mask = np.asarray(im) > 127
        depth = np.zeros(rgb.shape[:2], np.float32)
        if pose.get("has_depth"):
            if "depth.png" not in raw:
                raise InputError(f"{where}: pose.json says has_depth but depth.png is missing")
            with Image.open(io.BytesIO(raw["depth.png"])) as im:
                values = np.asarray(im).astype(np.float64)
            depth = (values * float(pose["depth_scale"])).astype(np.float32)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"{where}: cannot decode ({exc})") from None
    if mask.shape != rgb.shape[:2] or depth.shape != rgb.shape[:2]:
        raise InputError(f"{where}: rgb {rgb.shape[:2]}, mask {mask.shape} and depth {depth.shape} differ in size")
    out = {"key": key, "rgb": rgb, "depth": depth, "mask": mask}
    out.update(pose)
    return out


# ----------------------------------------------------------------------------------------------
# Writing shards


_TAR_BLOCK = 512
_TAR_RECORD = 20 * _TAR_BLOCK  # tarfile.RECORDSIZE: a finished archive is padded to whole records
_TAR_OWNER = b"every9d"


def _tar_header(name: str, size: int) -> bytes:
    """The ustar header of a regular file (mode 0444, mtime 0, owner every9d), as `tarfile` writes it;
    names longer than ustar's 100-byte field go through `tarfile` (a prefix or a pax header)."""
    raw = name.encode("utf-8")
    if len(raw) > 100 or size >= 8**11:
        import tarfile

        info = tarfile.TarInfo(name)
        info.size, info.mtime, info.mode = size, 0, 0o444
        info.uname = info.gname = _TAR_OWNER.decode()
        try:
            return info.tobuf(tarfile.USTAR_FORMAT, "utf-8", "surrogateescape")
        except ValueError:  # too long even with a prefix
            return info.tobuf(tarfile.PAX_FORMAT, "utf-8", "surrogateescape")
    h = bytearray(_TAR_BLOCK)
    h[0 : len(raw)] = raw
    h[100:148] = b"0000444\x000000000\x000000000\x00%011o\x0000000000000\x00" % size
    h[148:156] = b"        "  # the checksum counts its own field as spaces
    h[156:157] = b"0"
    h[257:265] = b"ustar\x0000"
    h[265 : 265 + len(_TAR_OWNER)] = _TAR_OWNER
    h[297 : 297 + len(_TAR_OWNER)] = _TAR_OWNER
    # devmajor/devminor stay NUL: tarfile leaves them empty for a regular file
    h[148:155] = b"%06o\x00" % sum(h)
    return bytes(h)


def serialize_sample(sample: dict) -> bytes:
    """One sample's tar members `<key>.<suffix>`, in sorted order (as `webdataset.TarWriter` writes them)."""
    key = sample.get("__key__")
    if not isinstance(key, str) or not key:
        raise InputError(f"shard sample: expected a '__key__' string, got {key!r}")
    parts = []
    for suffix in sorted(k for k in sample if not k.startswith("_")):
        data = sample[suffix]
        if isinstance(data, str):
            data = data.encode("utf-8")
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise InputError(f"shard sample {key}: {suffix} is {type(data).__name__}, expected bytes")
        parts += [_tar_header(f"{key}.{suffix}", len(data)), bytes(data), b"\0" * (-len(data) % _TAR_BLOCK)]
    return b"".join(parts)


class ShardSink:
    """Writes the samples of one split into `folder/<split>-%06d.tar`, `shard_size` samples each.

    `write` (a sample's files) or `write_serialized` (its `serialize_sample` bytes, made in a worker)
    returns the file name the sample went to; `close` returns [(file name, count)]. Members have mtime 0, so
    the same samples give the same bytes. Headers are ustar: `webdataset.TarWriter` wrote a pax header before
    every member (its float mtime), which doubled the headers and was a fifth of the export's time.
    """

    def __init__(self, folder: Path, split: str, shard_size: int):
        self.folder = Path(folder)
        self.split = split
        self.shard_size = int(shard_size)
        self.shards: list[tuple[str, int]] = []
        self._file: Any = None
        self._written = 0

    def write(self, sample: dict) -> str:
        return self.write_serialized(serialize_sample(sample))

    def write_serialized(self, members: bytes) -> str:
        if self._file is None or self.shards[-1][1] >= self.shard_size:
            self._open_next()
        self._file.write(members)
        self._written += len(members)
        name, n = self.shards[-1]
        self.shards[-1] = (name, n + 1)
        return name

    def _open_next(self) -> None:
        self._finish()
        name = SHARD_PATTERN.format(split=self.split, index=len(self.shards))
        self._file = open(self.folder / name, "wb")
        self._written = 0
        self.shards.append((name, 0))

    def _finish(self) -> None:
        if self._file is not None:
            end = 2 * _TAR_BLOCK  # two zero blocks end the archive
            end += -(self._written + end) % _TAR_RECORD
            self._file.write(b"\0" * end)
            self._file.close()
            self._file = None

    def close(self) -> list[tuple[str, int]]:
        self._finish()
        return list(self.shards)


def write_index(folder: Path, shards: dict[str, list[tuple[str, int]]]) -> Path:
    doc = {
        "schema_version": SAMPLE_SCHEMA_VERSION,
        "sample_files": ["rgb.jpg", "depth.png", "mask.png", "pose.json"],
        "shards": {split: [{"file": f, "n": int(n)} for f, n in items] for split, items in shards.items()},
    }
    path = Path(folder) / INDEX_FILE
    path.write_text(json.dumps(doc, indent=1) + "\n")
    return path


def read_index(shard_dir: Path, split: str) -> list[tuple[Path, int]]:
    """[(shard path, sample count)] of one split from `shard_dir/index.json` (InputError if unusable)."""
    shard_dir = Path(shard_dir)
    path = shard_dir / INDEX_FILE
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: shard index not found (is {shard_dir} the shards/ folder of an export?)") from None
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: not a readable JSON file ({exc})") from None
    shards = doc.get("shards") if isinstance(doc, dict) else None
    if not isinstance(shards, dict) or split not in shards:
        have = sorted(shards) if isinstance(shards, dict) else []
        raise InputError(f"{path}: no split {split!r} (has {have})")
    out = []
    for k, item in enumerate(shards[split]):
        ok = isinstance(item, dict) and isinstance(item.get("file"), str) and isinstance(item.get("n"), int)
        if not ok or item["n"] < 0:
            raise InputError(f"{path}: shards.{split}[{k}]: expected {{'file': name, 'n': count}}")
        p = shard_dir / item["file"]
        if not p.is_file():
            raise InputError(f"{path}: shards.{split}[{k}]: {p} not found")
        out.append((p, item["n"]))
    return out


def iter_raw_samples(path: Path) -> Iterator[dict]:
    """The raw samples of one shard, in file order (tar reading and grouping by webdataset)."""
    _webdataset()
    from webdataset.tariterators import group_by_keys, tar_file_expander

    with open(path, "rb") as f:
        try:
            yield from group_by_keys(tar_file_expander([{"url": str(path), "stream": f}]))
        except Exception as exc:  # webdataset re-raises tarfile/grouping errors with the url appended
            if isinstance(exc, InputError):
                raise
            what = exc.args[0] if exc.args else exc
            raise InputError(f"{path}: unreadable shard ({type(exc).__name__}: {what})") from None
