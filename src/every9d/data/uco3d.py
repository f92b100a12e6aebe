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

What is loaded follows uCO3D's own loader (`UCO3DFrameDataBuilder`):
- frames: the RGB and mask video frames that OpenCV returns for `frame_timestamp` (rotation tag
  applied, `CAP_PROP_POS_MSEC` seeking; `every9d.data.capture`), not the nearest timestamp;
- cameras: always isotropic NDC (uCO3D's `Cameras` ignore `_viewpoint_intrinsics_format`), converted
  to OpenCV (`every9d.formats.pytorch3d`); a frame whose viewpoint columns are NULL has no camera
  and is skipped (counted in `meta["frames_without_camera"]` and a note);
- undistortion (on by default, `LoaderOptions.undistort`): images and masks undistorted and K
  replaced as uCO3D's getOptimalNewCameraMatrix path does (`every9d.data.undistort`); depth maps
  are left as stored, as uCO3D leaves them; `meta["distortion_coeffs"]` keeps COLMAP's coefficients;
- alignment (default): everything moved into the aligned frame (cameras, points, depth scaled by s).

A default download (no depth_maps.h5, maybe no dense cloud) loads: `LoaderOptions` "auto" uses the
depth maps and the densest point cloud present and leaves a note for what is absent.
"""

from __future__ import annotations

import sqlite3
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from every9d.data.capture import opencv_seek_positions
from every9d.data.frame_sources import H5DepthSource, VideoSource, frames_at_timestamps, index_video
from every9d.data.loaders import resolve_category
from every9d.data.options import LoaderOptions, Note, add_note, resolve_options
from every9d.data.ply import read_ply_points
from every9d.data.sequence import Sequence
from every9d.errors import InputError
from every9d.geometry import Camera, Similarity

METADATA = "metadata.sqlite"
POINT_CLOUDS = {"dense": "point_cloud", "segmented": "segmented_point_cloud", "sparse": "sparse_point_cloud"}
DEPTH_FILE = "depth_maps.h5"
VIEWPOINT_COLUMNS = ("_viewpoint_R", "_viewpoint_T", "_viewpoint_focal_length", "_viewpoint_principal_point")
# what going without a point cloud kind costs (when it is the one used)
CLOUD_COST = {"segmented": "object points only, no scene points", "sparse": "sparse SfM points only"}


@dataclass(frozen=True)
class UCO3DConfig:
    """uCO3D-only choices (what every format shares is in `every9d.data.options.LoaderOptions`).

    Attributes:
        load_masks: foreground masks from mask_video.mkv.
        apply_alignment: express everything in the sequence's aligned frame (uCO3D's default).
    """

    load_masks: bool = True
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
            raise InputError(
                f"{where}: column {column} holds {len(value)} bytes, expected {n} packed {code}32 values ({4 * n} bytes)"
            )
        return np.array(struct.unpack(f"<{n}{code}", value), dtype=np.float64)
    raise InputError(f"{where}: column {column} must be a blob of {n} packed values, got {type(value).__name__}")


def _split_id(video_id: str) -> tuple[str, str]:
    if "/" not in video_id:
        raise InputError(f"uCO3D video id must be '<category>/<sequence_name>', got {video_id!r}")
    category, name = video_id.rsplit("/", 1)
    if not name:
        raise InputError(f"uCO3D video id must be '<category>/<sequence_name>', got {video_id!r}")
    return category, name


def _sequence_rows(root: Path) -> list[sqlite3.Row]:
    con = connect(root)
    try:
        return _query(con, root / METADATA, "SELECT * FROM sequence_annots ORDER BY category, sequence_name")
    finally:
        con.close()


def _downloaded(root: Path, row: sqlite3.Row) -> bool:
    video = row["_video_path"]
    return video is None or (root / video).parent.is_dir()


def list_sequences(root: Path, options: LoaderOptions | None = None) -> list[str]:
    """ "<category>/<sequence_name>" of every sequence in metadata.sqlite whose folder is on disk
    (metadata.sqlite lists the whole dataset; a partial download lists only what was downloaded)."""
    root = Path(root)
    return [f"{r['category'] or ''}/{r['sequence_name']}" for r in _sequence_rows(root) if _downloaded(root, r)]


def not_downloaded(root: Path) -> list[str]:
    """Sequences metadata.sqlite lists whose folder is not on disk."""
    root = Path(root)
    return [f"{r['category'] or ''}/{r['sequence_name']}" for r in _sequence_rows(root) if not _downloaded(root, r)]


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


def depth_path(root: Path, seq: sqlite3.Row) -> Path:
    """The sequence's depth_maps.h5 (named by `_depth_video_path`, else beside the video)."""
    rel = seq["_depth_video_path"] or f"{str(seq['_video_path']).rsplit('/', 1)[0]}/{DEPTH_FILE}"
    return Path(root) / rel


def cloud_paths(root: Path, seq: sqlite3.Row) -> dict[str, Path]:
    """kind ("dense", "segmented", "sparse") -> the sequence's PLY file of that kind."""
    seq_dir = (Path(root) / str(seq["_video_path"])).parent
    out = {}
    for kind, stem in POINT_CLOUDS.items():
        rel = _column(seq, f"_{stem}_path")
        out[kind] = Path(root) / rel if rel else seq_dir / f"{stem}.ply"
    return out


def choose_cloud(paths: dict[str, Path], options: LoaderOptions) -> str | None:
    """Which cloud the options load: "auto" = the densest present (None if none), a named kind
    whether present or not (absent fails the sequence), "none" = None."""
    if options.point_cloud == "none":
        return None
    if options.point_cloud != "auto":
        return options.point_cloud
    return next((k for k in POINT_CLOUDS if paths[k].is_file()), None)


def cloud_notes(kind: str | None, options: LoaderOptions, have_depths: bool) -> list[Note]:
    """What the cloud choice and the absence of depth maps cost (the notes load_sequence leaves)."""
    notes = []
    if options.point_cloud == "auto" and kind != "dense":
        if kind is None:
            notes.append(
                Note("point clouds", "none present", "surfaces from the depth maps only" if have_depths else "")
            )
        else:
            notes.append(Note("point_cloud.ply", "absent", f"{POINT_CLOUDS[kind]}.ply used: {CLOUD_COST[kind]}"))
    if not have_depths and options.depths == "auto":
        cost = (
            "surfaces from the point cloud only"
            if kind is not None
            else "no depth and no point cloud: use reconstruction.backend=colmap"
        )
        notes.append(Note(DEPTH_FILE, "absent", cost))
    return notes


def has_camera(fr: sqlite3.Row) -> bool:
    """Whether a frame_annots row has a viewpoint (uCO3D's ORM gives `viewpoint = None` otherwise)."""
    return all(fr[c] is not None for c in VIEWPOINT_COLUMNS)


def _camera(fr: sqlite3.Row, size_hw, where: str) -> Camera:
    """The frame's camera; intrinsics are read as isotropic NDC whatever `_viewpoint_intrinsics_format`
    says, as uCO3D's `Cameras` do."""
    from every9d.formats.pytorch3d import camera_from_pytorch3d

    R = unpack_tuple(fr["_viewpoint_R"], 9, "f", "_viewpoint_R", where)
    T = unpack_tuple(fr["_viewpoint_T"], 3, "f", "_viewpoint_T", where)
    f = unpack_tuple(fr["_viewpoint_focal_length"], 2, "f", "_viewpoint_focal_length", where)
    p = unpack_tuple(fr["_viewpoint_principal_point"], 2, "f", "_viewpoint_principal_point", where)
    if R is None or T is None or f is None or p is None:
        raise InputError(f"{where}: viewpoint columns are NULL")
    U, _, Vt = np.linalg.svd(R.reshape(3, 3))  # float32 storage, see _alignment
    try:
        return camera_from_pytorch3d(U @ Vt, T, f, p, size_hw, intrinsics_format="ndc_isotropic")
    except InputError as exc:
        raise InputError(f"{where}: viewpoint: {exc}") from exc


def load_sequence(
    root: Path, video_id: str, options: LoaderOptions | None = None, config: UCO3DConfig | None = None
) -> Sequence:
    """Load a uCO3D sequence; raises InputError naming the sequence and the file at fault.

    `options`: see `every9d.data.options.LoaderOptions` (depths, point_cloud, undistort);
    `config`: uCO3D-only choices (masks, alignment)."""
    options = resolve_options(options)
    config = config or UCO3DConfig()
    root = Path(root)
    db = root / METADATA
    category, name = _split_id(video_id)
    try:
        con = connect(root)
    except InputError as exc:
        raise InputError(f"sequence {video_id}: {exc}") from exc
    try:
        seqs = _query(con, db, "SELECT * FROM sequence_annots WHERE sequence_name = ?", (name,))
        all_rows = _query(con, db, "SELECT * FROM frame_annots WHERE sequence_name = ? ORDER BY frame_number", (name,))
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
    if not all_rows:
        raise InputError(f"{prefix}: no rows in frame_annots")
    meta: dict = {}

    numbers = np.array([int(r["frame_number"]) for r in all_rows], dtype=np.int64)
    if len(np.unique(numbers)) != len(numbers):
        raise InputError(f"{prefix}: frame_annots has duplicate frame numbers")
    # uCO3D skips frames without a viewpoint; so do we, and count them
    rows = [r for r in all_rows if has_camera(r)]
    skipped = len(all_rows) - len(rows)
    if not rows:
        raise InputError(
            f"{prefix}: none of the {len(all_rows)} frames in frame_annots has a camera (viewpoint columns NULL)"
        )
    if skipped:
        add_note(meta, Note("frames without camera", "skipped", "fewer views", count=skipped))
    numbers = np.array([int(r["frame_number"]) for r in rows], dtype=np.int64)
    where = lambda r: f"{prefix}: frame_annots frame {r['frame_number']}"
    if any(r["frame_timestamp"] is None for r in rows):
        raise InputError(f"{where(next(r for r in rows if r['frame_timestamp'] is None))}: frame_timestamp is NULL")
    timestamps = np.array([float(r["frame_timestamp"]) for r in rows])
    if np.any(timestamps < 0):
        raise InputError(f"{where(rows[int(np.argmax(timestamps < 0))])}: frame_timestamp is negative")
    sizes = []
    for r in rows:
        hw = unpack_tuple(r["_image_size"], 2, "i", "_image_size", where(r))
        if hw is None or np.any(hw <= 0):
            raise InputError(f"{where(r)}: _image_size must be two positive integers (H, W)")
        sizes.append((int(hw[0]), int(hw[1])))
    if len(set(sizes)) != 1:
        raise InputError(f"{prefix}: frames have different _image_size values {sorted(set(sizes))} in one video")
    size_hw = sizes[0]

    if not seq["_video_path"]:
        raise InputError(f"{prefix}: sequence_annots._video_path is NULL")
    video_path = root / seq["_video_path"]
    describe = f"sequence {video_id}"

    def open_video(path: Path, kind: str) -> VideoSource:
        try:
            index = index_video(path)
            if (index.height, index.width) != size_hw:
                rot = f" after its {index.rotation} degree rotation tag" if index.rotation else ""
                raise InputError(
                    f"{path}: frames are {index.width}x{index.height} (WxH){rot}, {db} says {size_hw[1]}x{size_hw[0]}"
                )
            positions = opencv_seek_positions(index, timestamps)
            if np.any(positions < 0):
                j = int(np.argmax(positions < 0))
                raise InputError(
                    f"{path}: no video frame at timestamp {timestamps[j]:.4f} s (OpenCV's seek there reads past the end; "
                    f"video has {len(index)} frames over {index.seconds[-1]:.3f} s at {index.fps:.3f} fps)"
                )
        except InputError as exc:
            raise InputError(f"{describe}: {exc}") from exc
        if kind == "rgb":
            nearest = frames_at_timestamps(index, timestamps) if len(index) > 1 else positions
            meta["frames_off_nearest_timestamp"] = int(np.sum(nearest != positions))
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
    formats = sorted({str(_column(r, "_viewpoint_intrinsics_format")) for r in rows} - {"None", "ndc_isotropic"})
    if formats:
        add_note(
            meta,
            Note("_viewpoint_intrinsics_format", f"says {', '.join(formats)}", "read as ndc_isotropic, as uCO3D does"),
        )

    distortion = []
    for r in rows:
        d = unpack_tuple(
            _column(r, "_viewpoint_colmap_distortion_coeffs"), 12, "f", "_viewpoint_colmap_distortion_coeffs", where(r)
        )
        distortion.append(np.zeros(12) if d is None else d)
    distorted = any(np.any(d != 0) for d in distortion)
    undistort = options.undistort_for(True) and distorted
    if undistort:
        from every9d.data.undistort import UndistortedSource, undistortion_maps

        maps, which = undistortion_maps([c.K for c in cameras], distortion, (size_hw[1], size_hw[0]))
        images = UndistortedSource(images, maps, which)
        if masks is not None:
            masks = UndistortedSource(masks, maps, which)
        cameras = [Camera.from_Rt(maps[int(k)].new_K, c.R, c.t, c.width, c.height) for c, k in zip(cameras, which)]
    elif distorted:
        add_note(
            meta,
            Note(
                "lens distortion", "kept (data.undistort is false)", "pinhole cameras are off towards the image borders"
            ),
        )

    if align is not None:
        orig_from_aligned = align.inverse()
        cameras = [_aligned_camera(c, orig_from_aligned, s) for c in cameras]

    depths = None
    if options.depths != "off":
        dpath = depth_path(root, seq)
        if dpath.is_file() or options.depths == "on":
            adj = np.array(
                [1.0 if r["_depth_scale_adjustment"] is None else float(r["_depth_scale_adjustment"]) for r in rows]
            )
            depths = H5DepthSource(dpath, [str(n + 1) for n in numbers], adj * s, describe=f"{describe} depths")
            depths.check()  # a missing file ("on") or a broken one fails here, naming the file

    points = colors = None
    pcl_path = None
    paths = cloud_paths(root, seq)
    kind = choose_cloud(paths, options)
    if kind is not None:
        pcl_path = paths[kind]
        try:
            points, colors = read_ply_points(pcl_path)
        except InputError as exc:
            raise InputError(f"{describe}: {exc}") from exc
        if align is not None:
            points = align.apply(points)
    for note in cloud_notes(kind, options, depths is not None):
        add_note(meta, note)

    cat_name, source = resolve_category(seq["category"])
    meta.update(
        {
            "format": "uco3d",
            "root": str(root),
            "category_raw": seq["category"],
            "category_source": source,
            "super_category": seq["super_category"],
            "frame_timestamps": timestamps,
            "video_path": str(video_path),
            "video_rotation": images.index.rotation if isinstance(images, VideoSource) else images.base.index.rotation,
            "distortion_coeffs": np.array(distortion),
            "undistorted": bool(undistort),
            "frames_without_camera": skipped,
            "aligned_from_orig": align,
        }
    )
    if pcl_path is not None:
        meta["point_cloud_path"] = str(pcl_path)
    return Sequence(
        video_id=video_id,
        category=cat_name,
        frame_numbers=numbers,
        images=images,
        cameras=cameras,
        masks=masks,
        depths=depths,
        points=points,
        point_colors=colors,
        meta=meta,
    )


def _aligned_camera(camera: Camera, orig_from_aligned: Similarity, s: float) -> Camera:
    """The camera in the aligned frame, its coordinates scaled by `s` so that it stays rigid
    (depth in aligned units is s times the original depth)."""
    M = Similarity(scale=s) @ camera.cam_from_world.renamed(dst="", src="") @ orig_from_aligned.renamed(dst="", src="")
    return Camera.from_Rt(camera.K, M.R, M.t, camera.width, camera.height)
