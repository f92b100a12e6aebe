"""uCO3D loader.

Layout (facebookresearch/uco3d: README, `uco3d/dataset_utils/orm_types.py`,
`uco3d/uco3d_frame_data_builder.py`; paths in the database are relative to the root)::

    root/metadata.sqlite           tables frame_annots, sequence_annots
    root/<super_category>/<category>/<sequence>/rgb_video.mp4
                                               mask_video.mkv     mask in the first channel
                                               depth_maps.h5      one dataset per annotated frame, key str(frame_number + 1)
                                               point_cloud.ply, segmented_point_cloud.ply, sparse_point_cloud.ply

frame_annots columns: sequence_name, frame_number, frame_timestamp (seconds into the video: the
RGB and mask frames are the video frames at that time), _image_path, _image_size (H, W),
_depth_path, _depth_scale_adjustment, _mask_path, _viewpoint_R, _viewpoint_T,
_viewpoint_focal_length, _viewpoint_principal_point, _viewpoint_colmap_distortion_coeffs,
_viewpoint_intrinsics_format. Tuple columns are blobs of packed float32/int32 (the ORM's
TupleTypeFactory). sequence_annots: sequence_name, category, super_category, _video_path,
_mask_video_path, _depth_video_path (the .h5), _point_cloud_path, _segmented_point_cloud_path,
_sparse_point_cloud_path and the alignment _alignment_R, _alignment_T, _alignment_scale
(older exports: alignment_rotation, alignment_translation, alignment_scale), in PyTorch3D row
form `X_aligned = s * (X @ R_a + T_a)`.

Conversion here: cameras to OpenCV (`every9d.formats.pytorch3d`), and, by default, everything is
moved into the aligned frame as uCO3D's own loader does (cameras, points, and depth scaled by s).
Frames are not undistorted: `meta["distortion_coeffs"]` keeps COLMAP's 12 OpenCV coefficients.
"""

from __future__ import annotations

import sqlite3
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from every9d.data.frames import H5DepthSource, VideoSource, frames_at_timestamps, index_video, read_ply_points
from every9d.data.loaders import resolve_category
from every9d.data.sequence import Sequence
from every9d.errors import InputError
from every9d.geometry import Camera, Similarity

METADATA = "metadata.sqlite"
POINT_CLOUDS = {"dense": "point_cloud", "segmented": "segmented_point_cloud", "sparse": "sparse_point_cloud"}


@dataclass(frozen=True)
class UCO3DConfig:
    """What to load and how.

    Attributes:
        load_masks: foreground masks from mask_video.mkv.
        load_depths: depth maps from depth_maps.h5.
        point_cloud: which cloud goes to `Sequence.points`: "dense", "segmented", "sparse" or None.
        apply_alignment: express everything in the sequence's aligned frame (uCO3D's default).
    """

    load_masks: bool = True
    load_depths: bool = True
    point_cloud: str | None = "dense"
    apply_alignment: bool = True


# ----------------------------------------------------------------------------------------------
# Database access


def connect(root: Path) -> sqlite3.Connection:
    """Open root/metadata.sqlite read-only; InputError naming the file if missing or not a database."""
    path = Path(root) / METADATA
    if not path.is_file():
        raise InputError(f"{path}: uCO3D metadata database not found")
    try:
        con = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
        con.row_factory = sqlite3.Row
        con.execute("SELECT count(*) FROM sqlite_master").fetchone()
    except sqlite3.DatabaseError as exc:
        raise InputError(f"{path}: corrupt SQLite database ({exc})") from exc
    return con


def _query(con: sqlite3.Connection, path: Path, sql: str, args: tuple = ()) -> list[sqlite3.Row]:
    try:
        return con.execute(sql, args).fetchall()
    except sqlite3.DatabaseError as exc:
        raise InputError(f"{path}: cannot query ({exc}): {sql}") from exc


def unpack_tuple(value, n: int, code: str, column: str, where: str) -> np.ndarray | None:
    """A TupleTypeFactory column: `n` packed float32 ('f') or int32 ('i'), or None for NULL."""
    if value is None:
        return None
    if isinstance(value, (bytes, memoryview)):
        value = bytes(value)
        if len(value) != 4 * n:
            raise InputError(f"{where}: column {column} holds {len(value)} bytes, expected {n} packed {code}32 values ({4 * n} bytes)")
        return np.array(struct.unpack(f"<{n}{code}", value), dtype=np.float64)
    raise InputError(f"{where}: column {column} must be a blob of {n} packed values, got {type(value).__name__}")


def _split_id(video_id: str) -> tuple[str, str]:
    if "/" not in video_id:
        raise InputError(f"uCO3D video id must be '<category>/<sequence_name>', got {video_id!r}")
    category, name = video_id.rsplit("/", 1)
    if not name:
        raise InputError(f"uCO3D video id must be '<category>/<sequence_name>', got {video_id!r}")
    return category, name


def list_sequences(root: Path) -> list[str]:
    """"<category>/<sequence_name>" of every sequence in metadata.sqlite whose folder is on disk
    (a partial download lists only what was downloaded)."""
    root = Path(root)
    path = root / METADATA
    con = connect(root)
    try:
        rows = _query(con, path, "SELECT sequence_name, category, _video_path FROM sequence_annots ORDER BY category, sequence_name")
    finally:
        con.close()
    ids = []
    for r in rows:
        video = r["_video_path"]
        if video is None or (root / video).parent.is_dir():
            ids.append(f"{r['category'] or ''}/{r['sequence_name']}")
    return ids


# ----------------------------------------------------------------------------------------------
# Loading


def _column(row: sqlite3.Row, *names: str):
    keys = row.keys()
    for n in names:
        if n in keys:
            return row[n]
    return None


def _alignment(seq: sqlite3.Row, where: str) -> Similarity | None:
    """`aligned_from_orig` for column vectors: X' = s * (R_a^T X + T_a)."""
    Ra = unpack_tuple(_column(seq, "_alignment_R", "alignment_rotation"), 9, "f", "_alignment_R", where)
    Ta = unpack_tuple(_column(seq, "_alignment_T", "alignment_translation"), 3, "f", "_alignment_T", where)
    if Ra is None or Ta is None:
        return None
    s = _column(seq, "_alignment_scale", "alignment_scale")
    s = 1.0 if s is None else float(s)
    Ra = Ra.reshape(3, 3)
    try:
        # float32 storage: re-orthonormalise (the error is ~1e-7, far inside the 1e-4 check)
        U, _, Vt = np.linalg.svd(Ra)
        return Similarity(R=(U @ Vt).T, t=s * Ta, scale=s, dst="aligned", src="orig")
    except InputError as exc:
        raise InputError(f"{where}: alignment: {exc}") from exc


def _camera(fr: sqlite3.Row, size_hw, where: str) -> Camera:
    from every9d.formats.pytorch3d import camera_from_pytorch3d

    R = unpack_tuple(fr["_viewpoint_R"], 9, "f", "_viewpoint_R", where)
    T = unpack_tuple(fr["_viewpoint_T"], 3, "f", "_viewpoint_T", where)
    f = unpack_tuple(fr["_viewpoint_focal_length"], 2, "f", "_viewpoint_focal_length", where)
    p = unpack_tuple(fr["_viewpoint_principal_point"], 2, "f", "_viewpoint_principal_point", where)
    if R is None or T is None or f is None or p is None:
        raise InputError(f"{where}: viewpoint columns are NULL")
    U, _, Vt = np.linalg.svd(R.reshape(3, 3))  # float32 storage, see _alignment
    fmt = _column(fr, "_viewpoint_intrinsics_format") or "ndc_isotropic"
    try:
        return camera_from_pytorch3d(U @ Vt, T, f, p, size_hw, intrinsics_format=fmt)
    except InputError as exc:
        raise InputError(f"{where}: viewpoint: {exc}") from exc


def load_sequence(root: Path, video_id: str, config: UCO3DConfig | None = None) -> Sequence:
    """Load a uCO3D sequence; raises InputError naming the sequence and the file at fault."""
    config = config or UCO3DConfig()
    if config.point_cloud is not None and config.point_cloud not in POINT_CLOUDS:
        raise InputError(f"UCO3DConfig.point_cloud must be one of {list(POINT_CLOUDS)} or None, got {config.point_cloud!r}")
    root = Path(root)
    db = root / METADATA
    category, name = _split_id(video_id)
    try:
        con = connect(root)
    except InputError as exc:
        raise InputError(f"sequence {video_id}: {exc}") from exc
    try:
        seqs = _query(con, db, "SELECT * FROM sequence_annots WHERE sequence_name = ?", (name,))
        rows = _query(con, db, "SELECT * FROM frame_annots WHERE sequence_name = ? ORDER BY frame_number", (name,))
    finally:
        con.close()
    prefix = f"sequence {video_id}: {db}"
    if not seqs:
        raise InputError(f"{prefix}: no row in sequence_annots for {name!r}")
    seq = seqs[0]
    if not seq["category"]:
        raise InputError(f"{prefix}: sequence_annots.category is empty (unknown category)")
    if seq["category"] != category:
        raise InputError(f"{prefix}: sequence_annots.category is {seq['category']!r}, the video id says {category!r}")
    if not rows:
        raise InputError(f"{prefix}: no rows in frame_annots")

    numbers = np.array([int(r["frame_number"]) for r in rows], dtype=np.int64)
    if len(np.unique(numbers)) != len(numbers):
        raise InputError(f"{prefix}: frame_annots has duplicate frame numbers")
    where = lambda r: f"{prefix}: frame_annots frame {r['frame_number']}"
    if any(r["frame_timestamp"] is None for r in rows):
        raise InputError(f"{where(next(r for r in rows if r['frame_timestamp'] is None))}: frame_timestamp is NULL")
    timestamps = np.array([float(r["frame_timestamp"]) for r in rows])
    sizes = []
    for r in rows:
        hw = unpack_tuple(r["_image_size"], 2, "i", "_image_size", where(r))
        if hw is None or np.any(hw <= 0):
            raise InputError(f"{where(r)}: _image_size must be two positive integers (H, W)")
        sizes.append((int(hw[0]), int(hw[1])))
    if len(set(sizes)) != 1:
        raise InputError(f"{prefix}: frames have different _image_size values {sorted(set(sizes))} in one video")
    size_hw = sizes[0]

    seq_dir = root / str(seq["_video_path"]).rsplit("/", 1)[0] if seq["_video_path"] else None
    video_path = root / seq["_video_path"] if seq["_video_path"] else None
    if video_path is None:
        raise InputError(f"{prefix}: sequence_annots._video_path is NULL")
    describe = f"sequence {video_id}"

    def open_video(path: Path, kind: str) -> VideoSource:
        try:
            index = index_video(path)
            if (index.height, index.width) != size_hw:
                raise InputError(f"{path}: frames are {index.width}x{index.height} (WxH), {db} says {size_hw[1]}x{size_hw[0]}")
            positions = frames_at_timestamps(index, timestamps, path)
        except InputError as exc:
            raise InputError(f"{describe}: {exc}") from exc
        return VideoSource(path, positions, kind=kind, index=index, describe=f"{describe} {kind}")

    images = open_video(video_path, "rgb")

    masks = None
    if config.load_masks:
        if not seq["_mask_video_path"]:
            raise InputError(f"{prefix}: sequence_annots._mask_video_path is NULL")
        masks = open_video(root / seq["_mask_video_path"], "mask")
        if len(masks.index) != len(images.index):
            raise InputError(
                f"{describe}: {masks.path}: mask video has {len(masks.index)} frames, {video_path} has {len(images.index)}"
            )

    align = _alignment(seq, prefix) if config.apply_alignment else None
    s = align.scale if align is not None else 1.0

    cameras = [_camera(r, size_hw, where(r)) for r in rows]
    if align is not None:
        orig_from_aligned = align.inverse()
        cameras = [_aligned_camera(c, orig_from_aligned, s) for c in cameras]

    depths = None
    if config.load_depths:
        depth_rel = seq["_depth_video_path"] or (f"{seq['_video_path'].rsplit('/', 1)[0]}/depth_maps.h5")
        adj = np.array([1.0 if r["_depth_scale_adjustment"] is None else float(r["_depth_scale_adjustment"]) for r in rows])
        depths = H5DepthSource(root / depth_rel, [str(n + 1) for n in numbers], adj * s, describe=f"{describe} depths")
        depths.check()

    points = colors = None
    pcl_path = None
    if config.point_cloud is not None:
        col = f"_{POINT_CLOUDS[config.point_cloud]}_path"
        rel = _column(seq, col)
        pcl_path = root / rel if rel else (seq_dir / f"{POINT_CLOUDS[config.point_cloud]}.ply")
        try:
            points, colors = read_ply_points(pcl_path)
        except InputError as exc:
            raise InputError(f"{describe}: {exc}") from exc
        if align is not None:
            points = align.apply(points)

    distortion = []
    for r in rows:
        d = unpack_tuple(_column(r, "_viewpoint_colmap_distortion_coeffs"), 12, "f", "_viewpoint_colmap_distortion_coeffs", where(r))
        distortion.append(np.zeros(12) if d is None else d)
    cat_name, source = resolve_category(seq["category"])
    meta = {
        "format": "uco3d",
        "root": str(root),
        "category_raw": seq["category"],
        "category_source": source,
        "super_category": seq["super_category"],
        "frame_timestamps": timestamps,
        "video_path": str(video_path),
        "distortion_coeffs": np.array(distortion),
        "aligned_from_orig": align,
    }
    if pcl_path is not None:
        meta["point_cloud_path"] = str(pcl_path)
    return Sequence(
        video_id=video_id, category=cat_name, frame_numbers=numbers, images=images, cameras=cameras,
        masks=masks, depths=depths, points=points, point_colors=colors, meta=meta,
    )


def _aligned_camera(camera: Camera, orig_from_aligned: Similarity, s: float) -> Camera:
    """The camera in the aligned frame, its coordinates scaled by `s` so that it stays rigid
    (depth in aligned units is s times the original depth)."""
    M = Similarity(scale=s) @ camera.cam_from_world.renamed(dst="", src="") @ orig_from_aligned.renamed(dst="", src="")
    return Camera.from_Rt(camera.K, M.R, M.t, camera.width, camera.height)
