"""The plain typed input of an export and its options.

An export is fed by whoever owns the accepted poses (the pipeline's workspace; see
docs/export-format.md, "Feeding an export"). It needs two things about the accepted videos:
- `ExportInput.accepted`: (video_id, category) of every accepted video, cheap, read first to draw the
  split before anything is written (the split needs the per-category counts);
- `ExportInput.videos`: one `ExportVideo` per accepted video, iterated once and lazily, so that the
  cameras of 100k videos never sit in memory together.

Frames are read from the dataset itself (`every9d.data.loaders.load_sequence(data_root, format,
video_id)`), one video at a time.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from every9d.errors import InputError
from every9d.geometry import Camera, Similarity

SCHEMA_VERSION = 1
SPLITS = ("train", "test")


@dataclass(frozen=True)
class ExportVideo:
    """One accepted video: its canonical pose in its reconstruction world and where it came from.

    Attributes:
        video_id: the dataset's video id (as `every9d.data.loaders` names it).
        category: LVIS category, as the orientation rules spell it.
        iteration: the iteration whose decision accepted it.
        reference: video id of the reference it was aligned to (itself for an annotated reference).
        confidence: the alignment's confidence, or None (annotated references, imported poses).
        accepted_by: who accepted it (an annotator's name, "simulation", ...).
        world_from_obj: rigid `Similarity`, the canonical object frame (LEFT/BACK/TOP, box centre) in the
            video's reconstruction world (named like the cameras' world, e.g. "world:<video>"), in
            reconstruction units.
        extent: (3,) full box side lengths (LEFT, BACK, TOP) in reconstruction units.
        frame_numbers: (F,) the dataset frame numbers that have cameras (and hence poses).
        cameras: F OpenCV cameras (`cam_from_world`) in the reconstruction world, one per frame number.
        data_world_from_world: reconstruction world -> the dataset's own world frame (a similarity: its
            scale is dataset units per reconstruction unit); identity when the reconstruction used the
            dataset's cameras; None if unknown (then translations stay in reconstruction units, the depth
            is not exported and the sidecar has no pose for this video).
        reason: the decision's free-text reason, or None.
        super_category: the dataset's own super-category (uCO3D's `sequence_annots.super_category`), or
            None to use the grouping derived from the orientation rules (`categories.super_category`).
        sequence: the video's `every9d.data.sequence.Sequence` if the feeder has already loaded it (its
            frames are read lazily), so that the export does not load it a second time; None: loaded here.
        depth_points: (M, 3) points in the reconstruction world (its masked object cloud) whose projection
            gives every frame a sparse depth where the dataset has none (pose.json `depth_kind`
            "sparse"); None: such frames have no depth.
    """

    video_id: str
    category: str
    iteration: int
    reference: str | None
    confidence: float | None
    accepted_by: str
    world_from_obj: Similarity
    extent: np.ndarray
    frame_numbers: np.ndarray
    cameras: Sequence[Camera]
    data_world_from_world: Similarity | None = None
    reason: str | None = None
    super_category: str | None = None
    sequence: Any = field(default=None, compare=False, repr=False)
    auto_accepted: bool = False  # accepted by the audited fast lane, not by a person (`every9d verify --auto-accept`)
    depth_points: np.ndarray | None = field(default=None, compare=False, repr=False)

    def __post_init__(self):
        who = f"export video {self.video_id!r}"
        if not isinstance(self.video_id, str) or not self.video_id:
            raise InputError(f"export video: video_id must be a non-empty string, got {self.video_id!r}")
        if not isinstance(self.category, str) or not self.category:
            raise InputError(f"{who}: category must be a non-empty string, got {self.category!r}")
        if not isinstance(self.world_from_obj, Similarity):
            raise InputError(f"{who}: world_from_obj must be an every9d.geometry.Similarity")
        if abs(self.world_from_obj.scale - 1.0) > 1e-6:
            raise InputError(
                f"{who}: world_from_obj must be rigid (scale 1), got scale {self.world_from_obj.scale:.6g}"
            )
        extent = np.asarray(self.extent, dtype=np.float64).reshape(-1)
        if extent.shape != (3,) or not np.all(np.isfinite(extent)) or np.any(extent <= 0):
            raise InputError(f"{who}: extent must be 3 positive finite numbers, got {np.asarray(self.extent).tolist()}")
        numbers = np.asarray(self.frame_numbers).reshape(-1)
        if numbers.size == 0:
            raise InputError(f"{who}: frame_numbers is empty (an accepted video needs posed frames)")
        if not np.issubdtype(numbers.dtype, np.integer):
            raise InputError(f"{who}: frame_numbers must be integers, got dtype {numbers.dtype}")
        if len(np.unique(numbers)) != len(numbers) or numbers.min() < 0:
            raise InputError(f"{who}: frame_numbers must be distinct non-negative integers")
        cameras = list(self.cameras)
        if len(cameras) != len(numbers):
            raise InputError(f"{who}: {len(cameras)} cameras for {len(numbers)} frame numbers")
        if not all(isinstance(c, Camera) for c in cameras):
            raise InputError(f"{who}: cameras must be every9d.geometry.Camera objects")
        worlds = {c.world for c in cameras}
        if worlds != {self.world_from_obj.dst}:
            raise InputError(
                f"{who}: cameras are posed in {sorted(worlds)} but world_from_obj is {self.world_from_obj.name} "
                "(both must be in the video's reconstruction world)"
            )
        if self.data_world_from_world is not None and not isinstance(self.data_world_from_world, Similarity):
            raise InputError(f"{who}: data_world_from_world must be a Similarity or None")
        if self.data_world_from_world is not None and self.data_world_from_world.src not in (
            "",
            self.world_from_obj.dst,
        ):
            raise InputError(
                f"{who}: data_world_from_world is {self.data_world_from_world.name}, expected a "
                f"transform from {self.world_from_obj.dst}"
            )
        if self.confidence is not None and not np.isfinite(float(self.confidence)):
            raise InputError(f"{who}: confidence must be finite or None, got {self.confidence!r}")
        if self.depth_points is not None:
            pts = np.asarray(self.depth_points, dtype=np.float64)
            if pts.ndim != 2 or pts.shape[1] != 3:
                raise InputError(f"{who}: depth_points must be (M, 3), got shape {pts.shape}")
            object.__setattr__(self, "depth_points", pts)
        object.__setattr__(self, "extent", extent)
        object.__setattr__(self, "frame_numbers", numbers.astype(np.int64))
        object.__setattr__(self, "cameras", tuple(cameras))
        object.__setattr__(self, "iteration", int(self.iteration))
        object.__setattr__(self, "confidence", None if self.confidence is None else float(self.confidence))

    @property
    def units_scale(self) -> float | None:
        """Dataset units per reconstruction unit (the scale of data_world_from_world), None if unknown."""
        return None if self.data_world_from_world is None else self.data_world_from_world.scale

    def cam_from_obj(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(R, t) of frame position `i` in reconstruction units: cam_from_world @ world_from_obj."""
        T = self.cameras[i].cam_from_world @ self.world_from_obj
        return T.R, T.t


class DeferredVideo:
    """An accepted video whose `ExportVideo` is built where it is exported: in a worker process when the
    export has several (`ExportOptions.workers`), so that reading its sequence and cameras is not the
    feeding process's work. A subclass is picklable, has `video_id` and `category`, and `build()` returns
    the record or raises an `Every9DError` (the video is then reported failed, as an `ExportFailure`)."""

    video_id: str
    category: str

    def build(self) -> ExportVideo:  # pragma: no cover - abstract
        raise NotImplementedError


@dataclass(frozen=True)
class ExportFailure:
    """What `ExportInput.videos` yields for an accepted video whose record could not be built (its data
    is gone, its reconstruction unreadable...): the export reports it and goes on with the others."""

    video_id: str
    reason: str


@dataclass(frozen=True)
class DatasetInfo:
    """The dataset an export applies to, recorded in the sidecar and the manifest.

    Attributes:
        name: file name of the sidecar, e.g. "co3d", "uco3d", "synth" (letters, digits, '-', '_', '.').
        version: the release the video ids and frames belong to ("v2" for CO3Dv2: CO3Dv1 frames differ).
        units: what one unit of the dataset's world frame is ("metres", "arbitrary per-sequence scale", ...).
        up: the dataset world's up direction (opposite to gravity) as 3 numbers, or None when the world
            frame is not gravity-aligned (CO3D's per-sequence SfM worlds).
    """

    name: str
    version: str
    units: str = "unknown"
    up: tuple[float, float, float] | None = None

    def __post_init__(self):
        import re

        if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]*", str(self.name)):
            raise InputError(
                f"dataset name {self.name!r}: expected letters, digits, '.', '-' or '_' (it names sidecar/<name>.json)"
            )
        if not str(self.version):
            raise InputError(f"dataset {self.name!r}: version must not be empty (CO3Dv1 and v2 frames differ)")
        if self.up is not None:
            up = np.asarray(self.up, dtype=np.float64).reshape(-1)
            if up.shape != (3,) or not np.isfinite(up).all() or np.linalg.norm(up) < 1e-9:
                raise InputError(f"dataset {self.name!r}: up must be a non-zero 3-vector or None, got {self.up!r}")
            object.__setattr__(self, "up", tuple((up / np.linalg.norm(up)).tolist()))


@dataclass(frozen=True)
class VideoDecision:
    """A video that was decided but not accepted (for the sidecar's verification status)."""

    video_id: str
    category: str
    iteration: int
    decision: str
    reason: str | None = None
    who: str = ""


@dataclass
class ExportInput:
    """Everything an export reads, as plain data.

    Attributes:
        data_root: the dataset folder the workspace was made from.
        format: its format (a key of `every9d.data.loaders.FORMATS`).
        dataset: name, version, units and up direction of the dataset (for the sidecar).
        accepted: (video_id, category) of every accepted video; the split is drawn from it first.
        videos: one `ExportVideo` (or `DeferredVideo`, or `ExportFailure`) per entry of `accepted`, in any
            order, iterated once.
        decisions: the decided but not accepted videos (skip, filter, ...), for the sidecar.
        verification: iteration -> decision -> number of videos (the verification statistics figure).
        references_per_video: accepted video id -> how many references it was aligned to, over all
            iterations, before it was accepted (1 = accepted against its first reference).
        load_options: keyword options for `load_sequence` (e.g. {"category": "mug"} for plain videos).
        effort: what the loop cost people (`every9d.pipeline.effort.EffortSummary.to_dict()`), for stats.json
            and the report; None when unknown (an export from ground truth).
    """

    data_root: Path
    format: str
    dataset: DatasetInfo
    accepted: Sequence[tuple[str, str]]
    videos: Iterable[ExportVideo | DeferredVideo | ExportFailure]
    decisions: Sequence[VideoDecision] = ()
    verification: Mapping[int, Mapping[str, int]] = field(default_factory=dict)
    references_per_video: Mapping[str, int] = field(default_factory=dict)
    load_options: Mapping[str, object] = field(default_factory=dict)
    effort: Mapping[str, Any] | None = None

    def validate(self) -> dict[str, str]:
        """Check the cheap parts; returns accepted video id -> category. Raises InputError naming the field."""
        from every9d.data.loaders import FORMATS

        root = Path(self.data_root)
        if not root.is_dir():
            raise InputError(f"export input: data_root {root}: not a folder")
        if self.format not in FORMATS:
            raise InputError(f"export input: format {self.format!r}: expected {FORMATS.describe()}")
        if not isinstance(self.dataset, DatasetInfo):
            raise InputError("export input: dataset must be a DatasetInfo(name, version, ...)")
        catalog: dict[str, str] = {}
        for k, entry in enumerate(self.accepted):
            try:
                vid, cat = entry
            except (TypeError, ValueError):
                raise InputError(f"export input: accepted[{k}]: expected (video_id, category), got {entry!r}") from None
            if not isinstance(vid, str) or not vid or not isinstance(cat, str) or not cat:
                raise InputError(
                    f"export input: accepted[{k}]: video id and category must be non-empty strings, got {entry!r}"
                )
            if vid in catalog:
                raise InputError(f"export input: accepted[{k}]: video {vid!r} listed twice")
            catalog[vid] = cat
        if not catalog:
            raise InputError("export input: no accepted videos to export")
        for it, counts in self.verification.items():
            ok = isinstance(counts, Mapping) and all(
                isinstance(v, (int, np.integer)) and v >= 0 for v in counts.values()
            )
            if not ok:
                raise InputError(
                    f"export input: verification[{it}]: expected decision -> count (non-negative integers)"
                )
        for vid, n in self.references_per_video.items():
            if not isinstance(n, (int, np.integer)) or n < 0:
                raise InputError(
                    f"export input: references_per_video[{vid!r}]: expected a non-negative integer, got {n!r}"
                )
        return catalog


@dataclass(frozen=True)
class ExportOptions:
    """How to export.

    Attributes:
        min_videos: categories with at least this many accepted videos are evaluated (paper: 10).
        test_videos: test videos drawn per evaluated category (paper: 5).
        test_frames: frames per test video, uniformly sampled among frames with a non-empty mask (paper: 16).
        seed: seed of the split (see `every9d.export.split`).
        resplit: draw a new split even if DIR/split.json exists (default: keep its test videos).
        shard_size: samples per WebDataset shard.
        crop_margin: the square crop's side is the mask box's longer side times (1 + 2 * crop_margin).
        max_side: stored crops larger than this are resized to it (None: keep the crop's pixels).
        jpeg_quality: quality of the stored RGB crops.
        png_compression: zlib level (0-9) of the depth and mask PNGs (1: fast, a little larger).
        row_group_rows: rows per Parquet row group (and rows buffered before a write).
        progress: show a tqdm bar.
        workers: processes that read, crop and encode the videos while this one feeds them and writes the
            files (the output is the same for any number); None: the cores this process may use, or one
            below `dataset.POOL_FROM_VIDEOS` accepted videos.
    """

    min_videos: int = 10
    test_videos: int = 5
    test_frames: int = 16
    seed: int = 0
    resplit: bool = False
    shard_size: int = 256
    crop_margin: float = 0.1
    max_side: int | None = 512
    jpeg_quality: int = 90
    png_compression: int = 1
    row_group_rows: int = 8192
    progress: bool = True
    workers: int | None = None

    def validate(self) -> None:
        if self.workers is not None and (
            not isinstance(self.workers, (int, np.integer)) or isinstance(self.workers, bool) or self.workers < 1
        ):
            raise InputError(f"export option workers: expected a positive integer or None, got {self.workers!r}")
        for name in ("min_videos", "test_videos", "test_frames", "shard_size", "row_group_rows"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise InputError(f"export option {name}: expected a positive integer, got {v!r}")
        if self.test_videos >= self.min_videos:
            raise InputError(
                f"export options: test_videos ({self.test_videos}) must be smaller than min_videos ({self.min_videos}) "
                "so that every evaluated category keeps training videos"
            )
        if not (0 <= float(self.crop_margin) <= 2):
            raise InputError(f"export option crop_margin: expected a fraction in [0, 2], got {self.crop_margin!r}")
        if self.max_side is not None and (not isinstance(self.max_side, int) or self.max_side < 8):
            raise InputError(f"export option max_side: expected an integer >= 8 or None, got {self.max_side!r}")
        if not (1 <= int(self.jpeg_quality) <= 100):
            raise InputError(f"export option jpeg_quality: expected 1..100, got {self.jpeg_quality!r}")
        if not (0 <= int(self.png_compression) <= 9):
            raise InputError(f"export option png_compression: expected 0..9, got {self.png_compression!r}")


Split = Literal["train", "test"]
