"""`DIR/frames.parquet`: one row per posed frame of every exported video.

Matrices and vectors are (nested) fixed-size lists of float64, so the Hugging Face dataset viewer shows
them as lists, pandas reads them as arrays of arrays and DuckDB as `DOUBLE[3][3]` / `DOUBLE[3]`. Every
column carries its description in the Parquet field metadata (key "description"), and the file's
metadata (key "every9d") holds the schema version and the conventions. The writer is streaming: rows are
buffered up to `row_group_rows` and written as one row group, so memory does not grow with the dataset.
docs/export-format.md lists the columns (the same text as `COLUMNS`).
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from every9d.errors import BASE, InputError, require

TABLE_SCHEMA_VERSION = 1
CONVENTIONS = (
    "R, t: cam_from_obj (X_cam = R @ X_obj + t), OpenCV camera (+x right, +y down, +z forward); object frame "
    "+x LEFT, +y BACK, +z TOP, origin at the box centre; extent = full side lengths (LEFT, BACK, TOP); t and "
    "extent in the dataset's world units when units == 'dataset', in the video's reconstruction units when "
    "units == 'reconstruction'. K in pixels, principal point from the top-left pixel corner; boxes "
    "[x0, y0, x1, y1] in pixel-edge coordinates, half-open."
)

# name -> (kind, nullable, description). Kinds: string, int32, int64, float64, bool, vec3, vec4i, mat3.
COLUMNS: dict[str, tuple[str, bool, str]] = {
    "video_id": ("string", False, "the dataset's video id"),
    "frame_number": ("int64", False, "the dataset's frame number; image id = <video_id>/<frame_number>"),
    "image_path": ("string", False, "the frame's image (or video) file, relative to the data root (POSIX)"),
    "image_frame_index": ("int64", True, "frame index inside image_path when it is a video file, else null"),
    "image_width": ("int32", False, "original frame width in pixels"),
    "image_height": ("int32", False, "original frame height in pixels"),
    "K": ("mat3", False, "intrinsics of the original frame (pixels)"),
    "R": ("mat3", False, "cam_from_obj rotation; its columns are LEFT/BACK/TOP in camera coordinates"),
    "t": ("vec3", False, "cam_from_obj translation: the box centre in camera coordinates"),
    "extent": ("vec3", False, "full box side lengths (LEFT, BACK, TOP)"),
    "units": ("string", False, "'dataset' (t, extent, depth in the dataset's world units) or 'reconstruction'"),
    "category": ("string", False, "LVIS category as the orientation rules spell it"),
    "super_category": ("string", False, "the dataset's super-category, or the one derived from the rule's TOP"),
    "rule": ("string", True, "the category's orientation rule, 'LEFT a, BACK b, TOP c' (null: no rule)"),
    "rule_index": ("int32", True, "0-based index of the rule in the paper's list"),
    "symmetry": ("string", True, "symmetry group induced by the rule (every9d.orientation.symmetry)"),
    "mask_bbox": ("vec4i", True, "tight box [x0, y0, x1, y1] of the mask > 0.5 (null: empty mask)"),
    "crop_box": ("vec4i", True, "square crop box [x0, y0, x1, y1] in original pixels (may leave the image)"),
    "crop_K": ("mat3", True, "intrinsics of the stored crop in its pixels"),
    "crop_side": ("int32", True, "side of the stored crop in pixels"),
    "split": ("string", False, "'train' or 'test' (the video's split)"),
    "eval_frame": ("bool", False, "true for the sampled test frames (gt/test.jsonl and the test shards)"),
    "shard": ("string", True, "shards/<file> holding this frame's sample (null: not in the shards)"),
    "sample_key": ("string", True, "the sample's key in its shard"),
    "has_depth": ("bool", False, "the sample has a depth.png"),
    "depth_kind": (
        "string",
        True,
        "'dense' (the dataset's depth) or 'sparse' (the reconstruction's points; null: none)",
    ),
    "iteration": ("int32", False, "iteration whose decision accepted the video"),
    "reference": ("string", True, "reference video the video was aligned to"),
    "confidence": (
        "float64",
        True,
        "confidence of the propagated pose (`alignment.confidence.pose_confidence`; null: annotated reference or imported pose)",
    ),
    "accepted_by": ("string", False, "who accepted the video"),
    "auto_accepted": ("bool", False, "accepted by the audited fast lane, not by a person (report.md: its bound)"),
}


def _pa():
    return require("pyarrow", BASE, "Writing and reading frames.parquet")


def schema():
    pa = _pa()
    types = {
        "string": pa.string(),
        "int32": pa.int32(),
        "int64": pa.int64(),
        "float64": pa.float64(),
        "bool": pa.bool_(),
        "vec3": pa.list_(pa.float64(), 3),
        "vec4i": pa.list_(pa.int32(), 4),
        "mat3": pa.list_(pa.list_(pa.float64(), 3), 3),
    }
    fields = [
        pa.field(name, types[kind], nullable=nullable, metadata={"description": doc})
        for name, (kind, nullable, doc) in COLUMNS.items()
    ]
    meta = {"schema_version": TABLE_SCHEMA_VERSION, "conventions": CONVENTIONS}
    return pa.schema(fields, metadata={"every9d": json.dumps(meta)})


def _column(pa, kind: str, values: list, nullable: bool):
    valid = np.array([v is not None for v in values], dtype=bool)
    if kind in ("vec3", "vec4i", "mat3"):
        shape = {"vec3": (3,), "vec4i": (4,), "mat3": (3, 3)}[kind]
        dtype = np.int32 if kind == "vec4i" else np.float64
        dense = np.zeros((len(values),) + shape, dtype=dtype)
        for i, v in enumerate(values):
            if v is not None:
                dense[i] = v
        leaf = pa.array(dense.reshape(-1), type=pa.int32() if kind == "vec4i" else pa.float64())
        mask = pa.array(~valid) if nullable and not valid.all() else None
        if kind == "mat3":
            rows = pa.FixedSizeListArray.from_arrays(leaf, 3)
            return pa.FixedSizeListArray.from_arrays(rows, 3, mask=mask)
        return pa.FixedSizeListArray.from_arrays(leaf, shape[0], mask=mask)
    types = {
        "string": pa.string(),
        "int32": pa.int32(),
        "int64": pa.int64(),
        "float64": pa.float64(),
        "bool": pa.bool_(),
    }
    return pa.array(values, type=types[kind])


class FrameTableWriter:
    """Streaming writer of frames.parquet; `add(row)` takes a dict with every column of `COLUMNS`."""

    def __init__(self, path: Path, row_group_rows: int = 8192):
        pa = _pa()
        import pyarrow.parquet as pq

        self.path = Path(path)
        self.row_group_rows = int(row_group_rows)
        self._schema = schema()
        self._writer = pq.ParquetWriter(str(self.path), self._schema, compression="zstd")
        self._rows: list[dict] = []
        self.n_rows = 0
        self._pa = pa

    def add(self, row: dict) -> None:
        self._rows.append(row)
        if len(self._rows) >= self.row_group_rows:
            self.flush()

    def flush(self) -> None:
        if not self._rows:
            return
        pa = self._pa
        arrays = []
        for name, (kind, nullable, _) in COLUMNS.items():
            values = [r[name] for r in self._rows]
            if not nullable and any(v is None for v in values):
                raise InputError(
                    f"frames.parquet: column {name!r} got a null value (video {self._rows[0]['video_id']!r})"
                )
            arrays.append(_column(pa, kind, values, nullable))
        self._writer.write_table(pa.Table.from_arrays(arrays, schema=self._schema), row_group_size=len(self._rows))
        self.n_rows += len(self._rows)
        self._rows = []

    def close(self) -> None:
        self.flush()
        self._writer.close()


def iter_frame_batches(path: Path, columns: list[str] | None = None, batch_rows: int = 65536) -> Iterator[dict]:
    """Column-name -> numpy/list batches of frames.parquet, streaming (fixed-size lists become arrays)."""
    _pa()
    import pyarrow.parquet as pq

    path = Path(path)
    try:
        pf = pq.ParquetFile(str(path))
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: not a readable Parquet file ({exc})") from None
    names = set(pf.schema_arrow.names)
    for c in columns or []:
        if c not in names:
            raise InputError(f"{path}: column {c!r} missing (has {sorted(names)})")
    for batch in pf.iter_batches(batch_size=batch_rows, columns=columns):
        out = {}
        for name in batch.schema.names:
            kind = COLUMNS.get(name, ("string",))[0]
            col = batch.column(name)
            if kind in ("vec3", "vec4i", "mat3") and col.null_count == 0:
                flat = col.flatten().flatten() if kind == "mat3" else col.flatten()
                shape = {"vec3": (3,), "vec4i": (4,), "mat3": (3, 3)}[kind]
                out[name] = flat.to_numpy(zero_copy_only=False).reshape((len(col),) + shape)
            else:
                out[name] = col.to_pylist()
        yield out
