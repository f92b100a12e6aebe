"""CO3Dv2 loader.

Layout (facebookresearch/co3d, `co3d/dataset/data_types.py`; all paths in the annotations are
relative to the dataset root)::

    root/<category>/frame_annotations.jgz      gzipped JSON list of FrameAnnotation
    root/<category>/sequence_annotations.jgz   gzipped JSON list of SequenceAnnotation
    root/<category>/<sequence>/images/frameXXXXXX.jpg
    root/<category>/<sequence>/masks/frameXXXXXX.png          P(fg) * 255
    root/<category>/<sequence>/depths/frameXXXXXX.jpg.geometric.png   float16 bits in a 16-bit PNG
    root/<category>/<sequence>/depth_masks/frameXXXXXX.png    binary
    root/<category>/<sequence>/pointcloud.ply

FrameAnnotation: sequence_name, frame_number, frame_timestamp, image {path, size [H, W]},
depth {path, scale_adjustment, mask_path} | null, mask {path, mass} | null,
viewpoint {R, T, focal_length, principal_point, intrinsics_format} | null (PyTorch3D: row vectors,
X_cam = X_world @ R + T; intrinsics_format defaults to the legacy "ndc_norm_image_bounds" when absent).
SequenceAnnotation: sequence_name, category, video, point_cloud {path, quality_score, n_points},
viewpoint_quality_score.

Conversion to every9d conventions happens here (`every9d.formats.pytorch3d.camera_from_pytorch3d`):
OpenCV cameras in pixels, depth = png-as-float16 * scale_adjustment. The video id is
"<category>/<sequence_name>"; the category is mapped to the orientation rules' LVIS spelling with
`CO3D_TO_LVIS` (`meta["category_source"]`: "map", "rules", or "unknown" when no rule covers it).

Tolerance (`every9d.data.options.LoaderOptions`): sequences named in the annotations whose folder was
never downloaded are not listed (`not_downloaded` names them, for one summary line); frames without a
viewpoint are skipped and counted; depth maps and the point cloud are used where present ("auto")
and a note says what was absent. CO3Dv2 images are already undistorted (`undistort` changes nothing).
"""

from __future__ import annotations

import gzip
import json
import zlib
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from every9d.data.frame_sources import ImageFileSource, image_size_hw
from every9d.data.loaders import resolve_category
from every9d.data.options import LoaderOptions, Note, add_note, resolve_options
from every9d.data.ply import read_ply_points
from every9d.data.sequence import Sequence
from every9d.errors import InputError

FRAME_ANNOTATIONS = "frame_annotations.jgz"
SEQUENCE_ANNOTATIONS = "sequence_annotations.jgz"
NOT_SEQUENCE_DIRS = {"set_lists", "eval_batches"}

# CO3Dv2's 51 category folder names -> the LVIS names of the paper's orientation rules. Toys take
# the rule of what they depict (a toy truck has a truck's front and top). "hotdog" has no rule.
CO3D_TO_LVIS = {
    "apple": "apple",
    "backpack": "backpack",
    "ball": "ball",
    "banana": "banana",
    "baseballbat": "baseball bat",
    "baseballglove": "baseball glove",
    "bench": "bench",
    "bicycle": "bicycle",
    "book": "book",
    "bottle": "bottle",
    "bowl": "bowl",
    "broccoli": "broccoli",
    "cake": "cake",
    "car": "car automobile",
    "carrot": "carrot",
    "cellphone": "cellular telephone",
    "chair": "chair",
    "couch": "sofa",
    "cup": "cup",
    "donut": "doughnut",
    "frisbee": "frisbee",
    "hairdryer": "hair dryer",
    "handbag": "handbag",
    "hotdog": "hotdog",
    "hydrant": "fireplug",
    "keyboard": "computer keyboard",
    "kite": "kite",
    "laptop": "laptop computer",
    "microwave": "microwave oven",
    "motorcycle": "motorcycle",
    "mouse": "mouse computer equipment",
    "orange": "orange fruit",
    "parkingmeter": "parking meter",
    "pizza": "pizza",
    "plant": "flowerpot",
    "remote": "remote control",
    "sandwich": "sandwich",
    "skateboard": "skateboard",
    "stopsign": "stop sign",
    "suitcase": "suitcase",
    "teddybear": "teddy bear",
    "toaster": "toaster",
    "toilet": "toilet",
    "toybus": "bus vehicle",
    "toyplane": "airplane",
    "toytrain": "train railroad vehicle",
    "toytruck": "truck",
    "tv": "television set",
    "umbrella": "umbrella",
    "vase": "vase",
    "wineglass": "wineglass",
}


@dataclass(frozen=True)
class CO3DConfig:
    """CO3Dv2-only choices (depths and the point cloud are `every9d.data.options.LoaderOptions`).

    Attributes:
        load_masks: foreground masks (masks/*.png).
        apply_depth_masks: zero the depth outside CO3D's depth masks (the depths consistent across views).
    """

    load_masks: bool = True
    apply_depth_masks: bool = False


# ----------------------------------------------------------------------------------------------
# Annotation files


def read_jgz(path: Path) -> list:
    """A gzipped JSON list (CO3D's .jgz). Raises InputError naming the file when missing or corrupt."""
    try:
        with gzip.open(path, "rb") as f:
            data = json.loads(f.read().decode("utf8"))
    except FileNotFoundError as exc:
        raise InputError(f"{path}: file not found") from exc
    except (OSError, EOFError, zlib.error, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: corrupt gzipped JSON ({exc})") from exc
    if not isinstance(data, list):
        raise InputError(f"{path}: expected a JSON list of annotations, got {type(data).__name__}")
    return data


def _file_key(path: Path) -> tuple:
    st = path.stat()
    return (str(path), st.st_mtime_ns, st.st_size)


@lru_cache(maxsize=2)
def _frames_by_sequence_cached(key: tuple) -> dict[str, list[dict]]:
    path = Path(key[0])
    out: dict[str, list[dict]] = {}
    for j, fa in enumerate(read_jgz(path)):
        if not isinstance(fa, dict) or not isinstance(fa.get("sequence_name"), str):
            raise InputError(f"{path}: entry {j}: expected an object with a string 'sequence_name'")
        out.setdefault(fa["sequence_name"], []).append(fa)
    return out


def frames_by_sequence(path: Path) -> dict[str, list[dict]]:
    """Frame annotations of a category grouped by sequence (parsed once per file version: the real
    files hold a whole category, so they are not re-read for every sequence)."""
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    return _frames_by_sequence_cached(_file_key(path))


@lru_cache(maxsize=4)
def _sequences_cached(key: tuple) -> dict[str, dict]:
    path = Path(key[0])
    out = {}
    for j, sa in enumerate(read_jgz(path)):
        if not isinstance(sa, dict) or not isinstance(sa.get("sequence_name"), str):
            raise InputError(f"{path}: entry {j}: expected an object with a string 'sequence_name'")
        out[sa["sequence_name"]] = sa
    return out


def sequence_annotations(path: Path) -> dict[str, dict]:
    """Sequence annotations of a category by sequence name."""
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    return _sequences_cached(_file_key(path))


# ----------------------------------------------------------------------------------------------
# Listing


def _categories(root: Path) -> list[Path]:
    if not root.is_dir():
        raise InputError(f"{root}: CO3Dv2 root must be a directory")
    return sorted(p for p in root.iterdir() if p.is_dir() and (p / FRAME_ANNOTATIONS).exists())


def _folders(cat_dir: Path) -> set[str]:
    return {d.name for d in cat_dir.iterdir() if d.is_dir() and d.name not in NOT_SEQUENCE_DIRS}


def list_sequences(root: Path, options: LoaderOptions | None = None) -> list[str]:
    """ "<category>/<sequence_name>" for every sequence folder on disk under a category that has frame
    annotations (a folder whose files are broken fails at `load_sequence`, not here). Sequences the
    annotations name without a folder were not downloaded: see `not_downloaded`."""
    root = Path(root)
    return sorted(f"{cat_dir.name}/{name}" for cat_dir in _categories(root) for name in _folders(cat_dir))


def not_downloaded(root: Path) -> list[str]:
    """Sequences named in a category's sequence_annotations.jgz that have no folder on disk."""
    root = Path(root)
    out = []
    for cat_dir in _categories(root):
        try:
            names = sequence_annotations(cat_dir / SEQUENCE_ANNOTATIONS)
        except InputError:
            continue  # an unreadable file is reported by load_sequence / check_dataset
        present = _folders(cat_dir)
        out.extend(f"{cat_dir.name}/{n}" for n in sorted(names) if n not in present)
    return out


# ----------------------------------------------------------------------------------------------
# Loading


def _field(fa: dict, dotted: str, where: str):
    cur = fa
    for part in dotted.split("."):
        if not isinstance(cur, dict) or part not in cur:
            raise InputError(f"{where}: missing field '{dotted}'")
        cur = cur[part]
    return cur


def _array(value, shape: tuple, name: str, where: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{where}: field '{name}' is not numeric ({exc})") from exc
    if arr.shape != shape or not np.all(np.isfinite(arr)):
        raise InputError(f"{where}: field '{name}' must be a finite array of shape {shape}, got shape {arr.shape}")
    return arr


def camera_from_viewpoint(vp: dict, size_hw: tuple[int, int], where: str):
    """A CO3D ViewpointAnnotation as an every9d (OpenCV) Camera."""
    from every9d.formats.pytorch3d import camera_from_pytorch3d

    R = _array(vp.get("R"), (3, 3), "viewpoint.R", where)
    T = _array(vp.get("T"), (3,), "viewpoint.T", where)
    f = np.asarray(vp.get("focal_length"), dtype=np.float64).reshape(-1)
    if f.shape not in ((1,), (2,)) or not np.all(np.isfinite(f)) or np.any(f <= 0):
        raise InputError(
            f"{where}: field 'viewpoint.focal_length' must be 1 or 2 positive numbers, got {vp.get('focal_length')}"
        )
    p = _array(vp.get("principal_point"), (2,), "viewpoint.principal_point", where)
    fmt = vp.get("intrinsics_format") or "ndc_norm_image_bounds"  # the dataclass default
    try:
        return camera_from_pytorch3d(R, T, f, p, size_hw, intrinsics_format=fmt)
    except InputError as exc:
        raise InputError(f"{where}: viewpoint: {exc}") from exc


def _split_id(video_id: str) -> tuple[str, str]:
    if "/" not in video_id:
        raise InputError(f"CO3Dv2 video id must be '<category>/<sequence_name>', got {video_id!r}")
    category, name = video_id.split("/", 1)
    if not category or not name or "/" in name:
        raise InputError(f"CO3Dv2 video id must be '<category>/<sequence_name>', got {video_id!r}")
    return category, name


def _all_or_none(entries: list, what: str, path: Path, video_id: str) -> bool:
    present = [e is not None for e in entries]
    if any(present) and not all(present):
        j = present.index(False)
        raise InputError(
            f"sequence {video_id}: {path}: {what} annotation missing for {len(present) - sum(present)} of {len(present)} frames (e.g. position {j})"
        )
    return all(present) and len(present) > 0


def load_sequence(
    root: Path, video_id: str, options: LoaderOptions | None = None, config: CO3DConfig | None = None
) -> Sequence:
    """Load a CO3Dv2 sequence; raises InputError naming the sequence and the file at fault.

    `options`: see `every9d.data.options.LoaderOptions` (depths, point_cloud); `config`: CO3Dv2-only
    choices (masks, depth masks)."""
    options = resolve_options(options)
    config = config or CO3DConfig()
    if options.point_cloud in ("segmented", "sparse"):
        raise InputError(
            f"sequence {video_id}: data.point_cloud: CO3Dv2 has one point cloud per sequence ('dense', pointcloud.ply), not {options.point_cloud!r}"
        )
    root = Path(root)
    category, name = _split_id(video_id)
    cat_dir = root / category
    fa_path = cat_dir / FRAME_ANNOTATIONS
    try:
        frames = frames_by_sequence(fa_path).get(name)
    except InputError as exc:
        raise InputError(f"sequence {video_id}: {exc}") from exc
    if not frames:
        raise InputError(f"sequence {video_id}: {fa_path}: no frame annotations for sequence {name!r}")

    sa_path = cat_dir / SEQUENCE_ANNOTATIONS
    seq_ann: dict | None = None
    if sa_path.exists():
        try:
            seq_ann = sequence_annotations(sa_path).get(name)
        except InputError as exc:
            raise InputError(f"sequence {video_id}: {exc}") from exc
        if seq_ann is None:
            raise InputError(f"sequence {video_id}: {sa_path}: no sequence annotation for {name!r}")
        if seq_ann.get("category") != category:
            raise InputError(
                f"sequence {video_id}: {sa_path}: category {seq_ann.get('category')!r} does not match the folder {category!r}"
            )

    where = lambda fa: f"sequence {video_id}: {fa_path}: frame {fa.get('frame_number', '?')}"
    meta: dict = {}
    # as uCO3D does: frames without a viewpoint are skipped (all without: a sequence without cameras)
    with_camera = [fa for fa in frames if fa.get("viewpoint") is not None]
    skipped = 0
    if with_camera and len(with_camera) < len(frames):
        skipped = len(frames) - len(with_camera)
        frames = with_camera
        add_note(meta, Note("frames without camera", "skipped", "fewer views", count=skipped))
    try:
        numbers = np.array([int(_field(fa, "frame_number", where(fa))) for fa in frames], dtype=np.int64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"sequence {video_id}: {fa_path}: frame_number must be an integer ({exc})") from exc
    order = np.argsort(numbers, kind="stable")
    frames = [frames[i] for i in order]
    numbers = numbers[order]
    if len(np.unique(numbers)) != len(numbers):
        dup = numbers[np.flatnonzero(np.diff(numbers) == 0)[0]]
        raise InputError(f"sequence {video_id}: {fa_path}: frame_number {dup} appears more than once")

    sizes = []
    for fa in frames:
        size = _field(fa, "image.size", where(fa))
        if not (isinstance(size, (list, tuple)) and len(size) == 2 and all(isinstance(v, int) and v > 0 for v in size)):
            raise InputError(f"{where(fa)}: field 'image.size' must be [H, W] positive integers, got {size!r}")
        sizes.append((int(size[0]), int(size[1])))
    image_paths = [root / str(_field(fa, "image.path", where(fa))) for fa in frames]
    same_size = len(set(sizes)) == 1
    images = ImageFileSource(
        image_paths, "rgb", expected_hw=sizes[0] if same_size else None, describe=f"sequence {video_id} images"
    )
    _check_files(images, video_id)
    actual = image_size_hw(image_paths[0])
    if actual != sizes[0]:
        raise InputError(
            f"sequence {video_id}: {image_paths[0]}: image is {actual[1]}x{actual[0]} (WxH) but {fa_path} says {sizes[0][1]}x{sizes[0][0]}"
        )

    cameras = None
    if _all_or_none([fa.get("viewpoint") for fa in frames], "viewpoint", fa_path, video_id):
        cameras = [camera_from_viewpoint(fa["viewpoint"], hw, where(fa)) for fa, hw in zip(frames, sizes)]

    masks = None
    if config.load_masks and _all_or_none([fa.get("mask") for fa in frames], "mask", fa_path, video_id):
        masks = ImageFileSource(
            [root / str(_field(fa, "mask.path", where(fa))) for fa in frames],
            "mask",
            expected_hw=sizes[0] if same_size else None,
            describe=f"sequence {video_id} masks",
        )
        _check_files(masks, video_id)

    depths = None
    depth_absent = ""  # why there are no depth maps under "auto" (noted with its cost below)
    if options.depths != "off":
        annotated = [fa.get("depth") is not None for fa in frames]
        if options.depths == "on" or all(annotated):
            if not all(annotated):
                j = annotated.index(False)
                raise InputError(
                    f"sequence {video_id}: {fa_path}: depth annotation missing for {len(annotated) - sum(annotated)} "
                    f"of {len(annotated)} frames (e.g. position {j}); data.depths is 'on'"
                )
            depths = _depth_source(
                root,
                frames,
                video_id,
                where,
                sizes[0] if same_size else None,
                config.apply_depth_masks,
                required=options.depths == "on",
            )
            if depths is None:
                depth_absent = "some files missing, depths not used"
        else:
            depth_absent = "not annotated"

    points = colors = None
    pcl_path = None
    if options.point_cloud != "none":
        pc = (seq_ann or {}).get("point_cloud") or {}
        pcl_path = root / pc["path"] if pc.get("path") else cat_dir / name / "pointcloud.ply"
        if pcl_path.exists() or options.point_cloud == "dense":
            try:
                points, colors = read_ply_points(pcl_path)
            except InputError as exc:
                raise InputError(f"sequence {video_id}: {exc}") from exc
        else:
            add_note(
                meta,
                Note("pointcloud.ply", "absent", "surfaces from the depth maps only" if depths is not None else ""),
            )
    if depth_absent:
        add_note(
            meta,
            Note(
                "depths/*.png",
                depth_absent,
                "surfaces from the point cloud only"
                if points is not None
                else "no depth and no point cloud: use reconstruction.backend=colmap",
            ),
        )

    cat_name, source = resolve_category(category, CO3D_TO_LVIS)
    meta.update(
        {
            "format": "co3d",
            "frames_without_camera": skipped,
            "root": str(root),
            "category_raw": category,
            "category_source": source,
            "frame_timestamps": np.array([float(fa.get("frame_timestamp") or 0.0) for fa in frames]),
            "image_paths": [str(p) for p in image_paths],
            "intrinsics_format": sorted(
                {(fa.get("viewpoint") or {}).get("intrinsics_format") or "ndc_norm_image_bounds" for fa in frames}
            ),
        }
    )
    if pcl_path is not None and points is not None:
        meta["point_cloud_path"] = str(pcl_path)
    if seq_ann is not None:
        meta["viewpoint_quality_score"] = seq_ann.get("viewpoint_quality_score")
        meta["point_cloud_quality_score"] = (seq_ann.get("point_cloud") or {}).get("quality_score")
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


def _check_files(src: ImageFileSource, video_id: str) -> None:
    missing = src.missing()
    if missing:
        raise InputError(
            f"sequence {video_id}: {missing[0]}: file not found ({len(missing)} of {len(src)} {src.describe.split()[-1]} missing)"
        )


@dataclass
class _MaskedDepth:
    """Depth times a binary mask, both lazy."""

    depth: ImageFileSource
    mask: ImageFileSource

    def __len__(self) -> int:
        return len(self.depth)

    def read(self, i: int) -> np.ndarray:
        return self.depth.read(i) * self.mask.read(i)


def _depth_source(root, frames, video_id, where, expected_hw, apply_masks, required: bool = True):
    """The depth frames, or None when some files are missing and they are not `required`."""
    paths, scales, mask_paths = [], [], []
    for fa in frames:
        paths.append(root / str(_field(fa, "depth.path", where(fa))))
        s = _field(fa, "depth.scale_adjustment", where(fa))
        if not isinstance(s, (int, float)) or not np.isfinite(s) or s <= 0:
            raise InputError(f"{where(fa)}: field 'depth.scale_adjustment' must be a positive number, got {s!r}")
        scales.append(float(s))
        mask_paths.append(fa["depth"].get("mask_path"))
    depth = ImageFileSource(
        paths, "depth_f16png", np.array(scales), expected_hw, describe=f"sequence {video_id} depths"
    )
    if not required and depth.missing():
        return None
    _check_files(depth, video_id)
    if not apply_masks:
        return depth
    if any(m is None for m in mask_paths):
        raise InputError(f"sequence {video_id}: depth masks requested but 'depth.mask_path' is null for some frames")
    mask = ImageFileSource(
        [root / m for m in mask_paths], "binary", expected_hw=expected_hw, describe=f"sequence {video_id} depth_masks"
    )
    _check_files(mask, video_id)
    return _MaskedDepth(depth, mask)
