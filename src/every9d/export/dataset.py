"""`export_dataset(inp, out_dir, options) -> ExportReport`: the dataset as a product (docs/export-format.md).

DIR gets:
- `poses.jsonl`, `videos.jsonl`: every posed frame / every accepted video in the evaluator's format and the
  pipeline's per-video record (unchanged from the pipeline's first export; reconstruction units);
- `frames.parquet`: one row per posed frame (schema in `every9d.export.table`);
- `gt/train.jsonl`, `gt/test.jsonl`: the splits' ground truth in the evaluator's format (test: the sampled
  test frames only); `split.json` (`every9d.export.split`);
- `shards/{train,test}-%06d.tar` + `shards/index.json` (`every9d.export.shards`);
- `sidecar/<dataset>.json` (`every9d.export.sidecar`); `stats.json` (what the figures need that the frames
  do not say: verification per iteration, references per accepted video, counts); `export.json` (manifest).

Streaming: videos are processed one at a time (one video's encoded samples are the most held in memory);
Parquet rows are flushed every `row_group_rows`. Atomic: everything is written to a hidden folder beside
DIR (`.DIR.partial-<pid>-<random>`), then swapped in with one rename (an exchange on Linux), so an
interrupted export leaves no half-written DIR and an existing export stays intact until the new one is
complete. A video that fails (unreadable frames, mismatched cameras) is reported and left out; the others go on.
"""

from __future__ import annotations

import ctypes
import dataclasses
import json
import os
import re
import secrets
import shutil
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np

from every9d.data.frame_sources import ImageFileSource, VideoSource
from every9d.data.loaders import load_sequence
from every9d.data.sequence import Sequence, uniform_indices
from every9d.errors import Every9DError, InputError
from every9d.export import categories, crops
from every9d.export.inputs import (
    SCHEMA_VERSION,
    DeferredVideo,
    ExportFailure,
    ExportInput,
    ExportOptions,
    ExportVideo,
)
from every9d.export.shards import (
    SAMPLE_SCHEMA_VERSION,
    ShardSink,
    encode_sample,
    sample_key,
    serialize_sample,
    write_index,
)
from every9d.export.sidecar import SidecarWriter, accepted_entry, decided_entry
from every9d.export.split import SPLIT_FILE, draw_split, read_split, split_document
from every9d.export.table import FrameTableWriter

EXPORT_FORMAT = "every9d-export"
MANIFEST = "export.json"
STATS_FILE = "stats.json"

__all__ = ["ExportOptions", "ExportReport", "export_dataset", "read_manifest"]


@dataclass
class ExportReport:
    """What an export wrote. `failures`: (video id, one-line reason) of the videos left out."""

    out_dir: Path
    n_videos: int = 0
    n_frames: int = 0
    n_train_videos: int = 0
    n_test_videos: int = 0
    n_train_samples: int = 0
    n_test_samples: int = 0
    n_frames_without_mask: int = 0
    evaluated_categories: list[str] = field(default_factory=list)
    not_evaluable_categories: list[str] = field(default_factory=list)
    failures: list[tuple[str, str]] = field(default_factory=list)
    split_history: dict = field(default_factory=dict)
    seconds: float = 0.0

    def summary(self) -> str:
        lines = [
            f"exported {self.n_frames} frames of {self.n_videos} accepted videos to {self.out_dir} "
            f"({self.seconds:.1f} s)",
            f"  train: {self.n_train_videos} videos, {self.n_train_samples} samples; "
            f"test: {self.n_test_videos} videos, {self.n_test_samples} frames in "
            f"{len(self.evaluated_categories)} evaluated categories",
        ]
        h = self.split_history
        if h.get("kept") or h.get("moved_from_train") or h.get("released_to_train"):
            n = {k: len(h.get(k, [])) for k in ("kept", "drawn", "moved_from_train", "released_to_train")}
            lines.append(
                f"  split: kept {n['kept']} test videos of {SPLIT_FILE}, drew {n['drawn']} new, moved "
                f"{n['moved_from_train']} from train, released {n['released_to_train']} to train"
            )
        if self.n_frames_without_mask:
            lines.append(
                f"  {self.n_frames_without_mask} frames have an empty mask: in frames.parquet, not in the shards"
            )
        if self.not_evaluable_categories:
            lines.append(
                f"  {len(self.not_evaluable_categories)} categories have no orientation rule: they train, "
                "but are not in gt/*.jsonl"
            )
        for vid, msg in self.failures[:10]:
            lines.append(f"  failed {vid}: {msg}")
        if len(self.failures) > 10:
            lines.append(f"  ... and {len(self.failures) - 10} more failures (export.json lists them all)")
        return "\n".join(lines)


# ----------------------------------------------------------------------------------------------
# The target folder


def read_manifest(out_dir: Path) -> dict:
    """DIR/export.json of an export (InputError if DIR is not one)."""
    path = Path(out_dir) / MANIFEST
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{out_dir}: not an every9d export folder ({MANIFEST} not found)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: not a readable JSON file ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != EXPORT_FORMAT:
        raise InputError(f"{path}: not an every9d export manifest (expected format {EXPORT_FORMAT!r})")
    return doc


def _check_target(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not (out / MANIFEST).is_file():
        raise InputError(
            f"--out {out}: exists, is not empty and is not an every9d export ({MANIFEST} missing); "
            "choose a new or empty folder"
        )
    if out.is_dir() and (out / MANIFEST).is_file():
        read_manifest(out)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _temp_dir(out: Path) -> Path:
    """A fresh hidden folder beside `out`; stale ones of dead exports are removed first."""
    parent = out.parent
    parent.mkdir(parents=True, exist_ok=True)
    pattern = re.compile(re.escape(f".{out.name}.partial-") + r"(\d+)-[0-9a-f]+$")
    for p in parent.iterdir():
        m = pattern.match(p.name)
        if m and p.is_dir() and not _pid_alive(int(m.group(1))):
            shutil.rmtree(p, ignore_errors=True)
    tmp = parent / f".{out.name}.partial-{os.getpid()}-{secrets.token_hex(4)}"
    tmp.mkdir()
    return tmp


def _rename_exchange(a: Path, b: Path) -> bool:
    """Atomically swap two paths (Linux renameat2 RENAME_EXCHANGE); False where unsupported."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    AT_FDCWD, RENAME_EXCHANGE = -100, 2
    rc = fn(AT_FDCWD, os.fsencode(str(a)), AT_FDCWD, os.fsencode(str(b)), RENAME_EXCHANGE)
    return rc == 0


def _swap_in(tmp: Path, out: Path) -> None:
    """Put the finished export `tmp` at `out`, replacing a previous export in one step where possible."""
    if not out.exists():
        os.rename(tmp, out)
        return
    if _rename_exchange(tmp, out):
        shutil.rmtree(tmp)  # now the previous export
        return
    old = out.with_name(f".{out.name}.old-{os.getpid()}-{secrets.token_hex(4)}")
    os.rename(out, old)
    os.rename(tmp, out)
    shutil.rmtree(old)


# ----------------------------------------------------------------------------------------------
# One video


@dataclass
class _CategoryInfo:
    rule: str | None
    rule_index: int | None
    symmetry: str | None


def _category_info(category: str, cache: dict) -> _CategoryInfo:
    if category not in cache:
        from every9d.orientation.rules import rule_for
        from every9d.orientation.symmetry import group_from_rule

        try:
            rule = rule_for(category)
            cache[category] = _CategoryInfo(rule.text(), rule.index, group_from_rule(rule).name)
        except InputError:
            cache[category] = _CategoryInfo(None, None, None)
    return cache[category]


def _image_locations(seq: Sequence, data_root: Path) -> list[tuple[str, int | None]]:
    """(path relative to the data root, frame index in a video file or None) per frame position."""
    src = seq.images
    if isinstance(src, ImageFileSource):
        items: list[tuple[Path, int | None]] = [(Path(p), None) for p in src.paths]
    elif isinstance(src, VideoSource):
        items = [(Path(src.path), int(k)) for k in src.positions]
    elif "image_paths" in seq.meta and len(seq.meta["image_paths"]) == len(seq):
        items = [(Path(p), None) for p in seq.meta["image_paths"]]
    else:
        raise InputError(f"sequence {seq.video_id}: its loader does not say which file each frame comes from")
    root = os.path.abspath(data_root)
    out: list[tuple[str, int | None]] = []
    for p, k in items:
        ap = os.path.abspath(p)
        rel = os.path.relpath(ap, root) if ap.startswith(root + os.sep) else ap
        out.append((Path(rel).as_posix(), k))
    return out


@dataclass
class _VideoOutput:
    rows: list[dict]
    samples: list[bytes]  # each sample's tar members (`shards.serialize_sample`), aligned with `sample_rows`
    sample_rows: list[int]  # index into rows of each sample
    pose_lines: list[str]
    gt_lines: list[str]
    video_line: str
    sidecar_entry: dict
    n_without_mask: int
    super_category_source: str


def _mask(seq: Sequence, position: int) -> np.ndarray:
    m = seq.mask(position)
    if m is None:  # checked before: a sequence without masks is not exported
        raise InputError(f"sequence {seq.video_id}: frame position {position} has no mask")
    return m


@dataclass(frozen=True)
class _Job:
    """What one video's export needs besides its record: all of it picklable, for a worker process (the
    split is the video's own, not the whole plan; the data are read again from `data_root`)."""

    data_root: Path
    format: str
    load_options: tuple
    up: Any
    split: str
    options: ExportOptions


_CATEGORY_CACHE: dict = {}  # per process: `_category_info` of the categories seen


def _export_job(task: tuple[ExportVideo | DeferredVideo, _Job]) -> _VideoOutput | ExportFailure:
    """A worker's task: one video's rows and encoded samples, or why it could not be exported."""
    video, job = task
    try:
        if isinstance(video, DeferredVideo):
            video = video.build()
            if not isinstance(video, ExportVideo):
                raise InputError(
                    f"export input: DeferredVideo.build must give an ExportVideo, got {type(video).__name__}"
                )
        return _export_video(video, job, _CATEGORY_CACHE)
    except Every9DError as exc:
        return ExportFailure(video.video_id, str(exc))


def _export_video(video: ExportVideo, job: _Job, cat_cache: dict) -> _VideoOutput:
    vid = video.video_id
    options = job.options
    seq = (
        video.sequence
        if video.sequence is not None
        else load_sequence(job.data_root, job.format, vid, **cast(dict[str, Any], dict(job.load_options)))
    )
    if seq.masks is None:
        raise InputError(f"sequence {vid}: has no masks (the crops and mask boxes need them)")
    pos_of = {int(f): i for i, f in enumerate(seq.frame_numbers)}
    missing = [int(f) for f in video.frame_numbers if int(f) not in pos_of]
    if missing:
        raise InputError(
            f"sequence {vid}: the export names frame {missing[0]}, which the dataset does not have "
            f"({len(missing)} missing frames)"
        )
    positions = [pos_of[int(f)] for f in video.frame_numbers]
    locations = _image_locations(seq, job.data_root)
    split = job.split
    info = _category_info(video.category, cat_cache)
    super_cat = video.super_category or categories.super_category(video.category)
    s = video.units_scale
    units = "reconstruction" if s is None else "dataset"
    scale = 1.0 if s is None else s
    with_depth = seq.depths is not None and s is not None
    # no dataset depth: the reconstruction's cloud seen by each frame's camera, in the units of t
    sparse_points = video.depth_points if not with_depth and video.depth_points is not None else None
    extent_out = video.extent * scale

    # test videos: a first pass over the masks finds the frames with a non-empty mask to sample from;
    # training videos read each mask once, in the main loop
    bboxes: list = [None] * len(positions)
    chosen = None
    if split == "test":
        bboxes = [crops.mask_bbox(_mask(seq, p)) for p in positions]
        valid = [k for k, b in enumerate(bboxes) if b is not None]
        if not valid:
            raise InputError(f"sequence {vid}: test video without any frame with a non-empty mask")
        chosen = {valid[j] for j in uniform_indices(len(valid), options.test_frames)}
    # the size of the frames as decoded (the cameras may come from a reconstruction on resized frames)
    first = seq.image(positions[0])  # kept for its frame's sample: no frame is decoded twice
    h, w = first.shape[:2]

    rows: list[dict] = []
    samples: list[bytes] = []
    sample_rows: list = []
    pose_lines: list[str] = []
    gt_lines: list[str] = []
    for k, (f, p) in enumerate(zip(video.frame_numbers, positions)):
        f = int(f)
        R, t_recon = video.cam_from_obj(k)
        t = t_recon * scale
        K = _image_intrinsics(video.cameras[k], w, h, vid, f)
        mask: np.ndarray | None = None
        if chosen is None:
            mask = _mask(seq, p)
            bboxes[k] = crops.mask_bbox(mask)
        elif k in chosen:
            mask = _mask(seq, p)
        in_split = chosen is None or k in chosen
        row = {
            "video_id": vid,
            "frame_number": f,
            "image_path": locations[p][0],
            "image_frame_index": locations[p][1],
            "image_width": w,
            "image_height": h,
            "K": K,
            "R": R,
            "t": t,
            "extent": extent_out,
            "units": units,
            "category": video.category,
            "super_category": super_cat,
            "rule": info.rule,
            "rule_index": info.rule_index,
            "symmetry": info.symmetry,
            "mask_bbox": bboxes[k],
            "crop_box": None,
            "crop_K": None,
            "crop_side": None,
            "split": split,
            "eval_frame": chosen is not None and k in chosen,
            "shard": None,
            "sample_key": None,
            "has_depth": False,
            "depth_kind": None,
            "iteration": video.iteration,
            "reference": video.reference,
            "confidence": video.confidence,
            "accepted_by": video.accepted_by,
            "auto_accepted": video.auto_accepted,
        }
        pose_lines.append(
            json.dumps(
                {
                    "image_id": f"{vid}/{f}",
                    "category": video.category,
                    "R": R.tolist(),
                    "t": t_recon.tolist(),
                    "extent": video.extent.tolist(),
                }
            )
        )
        if info.rule is not None and in_split:
            gt_lines.append(
                json.dumps(
                    {
                        "image_id": f"{vid}/{f}",
                        "category": video.category,
                        "R": R.tolist(),
                        "t": t.tolist(),
                        "extent": extent_out.tolist(),
                    }
                )
            )
        if in_split and bboxes[k] is not None:
            image = first if k == 0 else seq.image(p)
            depth = seq.depth(p) if with_depth else None
            for name, arr in (("image", image), ("mask", mask), ("depth", depth)):
                if arr is not None and arr.shape[:2] != (h, w):
                    raise InputError(
                        f"sequence {vid} frame {f}: {name} is {arr.shape[1]}x{arr.shape[0]}, "
                        f"frame {int(video.frame_numbers[0])} {w}x{h}"
                    )
            box = crops.square_box(bboxes[k], options.crop_margin)
            side = crops.stored_side(box[2] - box[0], options.max_side)
            K_crop = crops.crop_intrinsics(K, box, side)
            rgb_c = crops.resize_rgb(crops.crop_padded(image, box), side)
            assert mask is not None  # read above for every frame in the split
            mask_c = crops.resize_nearest(crops.crop_padded(np.asarray(mask) > 0.5, box), side)
            values, depth_scale, depth_kind = None, None, None
            if depth is not None:
                depth_c = crops.resize_nearest(crops.crop_padded(np.asarray(depth, np.float32), box), side)
                values, depth_scale = crops.quantize_depth(depth_c)
                depth_kind = "dense"
            elif sparse_points is not None and len(sparse_points):
                cam = video.cameras[k]
                splat = crops.splat_depth((sparse_points @ cam.R.T + cam.t) * scale, K_crop, side)
                if splat.any():
                    values, depth_scale = crops.quantize_depth(splat)
                    depth_kind = "sparse"
            key = sample_key(vid, f)
            pose = {
                "video_id": vid,
                "frame": f,
                "category": video.category,
                "rule": info.rule,
                "symmetry": info.symmetry,
                "K": K_crop.tolist(),
                "R": R.tolist(),
                "t": t.tolist(),
                "extent": extent_out.tolist(),
                "crop_box": list(box),
                "image_size": [w, h],
                "depth_scale": depth_scale,
                "has_depth": values is not None,
                "depth_kind": depth_kind,
                "split": split,
                "schema_version": SAMPLE_SCHEMA_VERSION,
            }
            sample = encode_sample(key, rgb_c, mask_c, values, pose, options.jpeg_quality, options.png_compression)
            samples.append(serialize_sample(sample))  # the tar members, made here (in a worker with a pool)
            sample_rows.append(len(rows))
            row.update(
                crop_box=list(box),
                crop_K=K_crop,
                crop_side=side,
                sample_key=key,
                has_depth=values is not None,
                depth_kind=depth_kind,
            )
        rows.append(row)

    video_line = json.dumps(
        {
            "video_id": vid,
            "category": video.category,
            "iteration": video.iteration,
            "reference": video.reference,
            "world_from_obj": video.world_from_obj.matrix.tolist(),
            "extent": video.extent.tolist(),
            "n_frames": len(rows),
            "confidence": video.confidence,
            "accepted_by": video.accepted_by,
            "auto_accepted": video.auto_accepted,
            "reason": video.reason,
        }
    )
    entry = accepted_entry(video, info.symmetry, info.rule, super_cat, job.up)
    return _VideoOutput(
        rows,
        samples,
        sample_rows,
        pose_lines,
        gt_lines,
        video_line,
        entry,
        sum(b is None for b in bboxes),
        "dataset" if video.super_category else categories.DERIVED_SOURCE,
    )


def _image_intrinsics(cam, w: int, h: int, vid: str, f: int) -> np.ndarray:
    """The camera's K for the image as decoded (a reconstruction may have run on resized frames)."""
    if (w, h) == (cam.width, cam.height):
        return cam.K
    sx, sy = w / cam.width, h / cam.height
    if abs(sx - sy) > 0.01 * max(sx, sy):
        raise InputError(
            f"sequence {vid} frame {f}: image is {w}x{h}, its camera {cam.width}x{cam.height} "
            "(a different aspect ratio)"
        )
    return np.diag([sx, sy, 1.0]) @ cam.K


# ----------------------------------------------------------------------------------------------
# The whole export


class _Outputs:
    """The open files of one export in its temporary folder."""

    def __init__(self, tmp: Path, inp: ExportInput, options: ExportOptions):
        (tmp / "gt").mkdir()
        (tmp / "shards").mkdir()
        self.files = {
            name: open(tmp / name, "w", encoding="utf-8")
            for name in ("poses.jsonl", "videos.jsonl", "gt/train.jsonl", "gt/test.jsonl")
        }
        self.table = FrameTableWriter(tmp / "frames.parquet", options.row_group_rows)
        self.sinks = {s: ShardSink(tmp / "shards", s, options.shard_size) for s in ("train", "test")}
        self.sidecar = SidecarWriter(
            tmp / "sidecar" / f"{inp.dataset.name}.json", inp.dataset, inp.format, inp.load_options
        )
        self.shards: dict[str, list[tuple[str, int]]] = {}

    def commit(self, out: _VideoOutput, split: str) -> None:
        sink = self.sinks[split]
        for sample, r in zip(out.samples, out.sample_rows):
            out.rows[r]["shard"] = sink.write_serialized(sample)
        for row in out.rows:
            self.table.add(row)
        self.files["poses.jsonl"].write("".join(line + "\n" for line in out.pose_lines))
        self.files["videos.jsonl"].write(out.video_line + "\n")
        self.files[f"gt/{split}.jsonl"].write("".join(line + "\n" for line in out.gt_lines))
        self.sidecar.add(out.rows[0]["video_id"], out.sidecar_entry)

    def close(self) -> None:
        for f in self.files.values():
            f.close()
        self.table.close()
        self.shards = {s: sink.close() for s, sink in self.sinks.items()}
        self.sidecar.close()

    def abort(self) -> None:
        for closer in (
            [f.close for f in self.files.values()]
            + [self.table.close, self.sidecar.close]
            + [s.close for s in self.sinks.values()]
        ):
            try:
                closer()
            except Exception:  # the folder is deleted next; a second error must not hide the first
                pass


def export_dataset(inp: ExportInput, out_dir: str | Path, options: ExportOptions = ExportOptions()) -> ExportReport:
    """Write the dataset of the accepted videos to `out_dir` (see the module docstring)."""
    from tqdm import tqdm

    from every9d import __version__

    start = time.perf_counter()
    options.validate()
    catalog = inp.validate()
    out = Path(out_dir)
    _check_target(out)
    previous = None
    if (out / SPLIT_FILE).is_file() and not options.resplit:
        previous = read_split(out / SPLIT_FILE)
    cat_cache: dict = {}
    evaluable = lambda c: _category_info(c, cat_cache).rule is not None  # noqa: E731
    plan = draw_split(catalog, options.seed, options.min_videos, options.test_videos, previous, evaluable)
    report = ExportReport(out_dir=out, evaluated_categories=list(plan.evaluated_categories))
    report.not_evaluable_categories = sorted({c for c in catalog.values() if not evaluable(c)})

    try:
        tmp = _temp_dir(out)
    except OSError as exc:
        raise InputError(f"--out {out}: cannot create the export beside it ({exc.strerror or exc})") from exc
    outputs = None
    try:
        outputs = _Outputs(tmp, inp, options)
        seen: set[str] = set()
        exported: dict[str, list] = {"train": [], "test": []}
        per_cat: dict[str, dict] = {}
        bar = tqdm(total=len(catalog), desc="export", unit="video", disable=not options.progress)
        load_options = tuple(dict(inp.load_options).items())

        def jobs() -> Iterator[tuple[ExportVideo | DeferredVideo, _Job] | ExportFailure]:
            """The feeder's records checked against the catalog, as jobs (or the reason there is none)."""
            for video in inp.videos:
                if isinstance(video, ExportFailure):  # the feeder could not build this video's record
                    seen.add(video.video_id)
                    yield video
                    continue
                if not isinstance(video, (ExportVideo, DeferredVideo)):
                    raise InputError(f"export input: videos must yield ExportVideo records, got {type(video).__name__}")
                vid = video.video_id
                if vid not in catalog:
                    yield ExportFailure(vid, "not in ExportInput.accepted (the split was drawn without it)")
                    continue
                if vid in seen:
                    raise InputError(f"export input: video {vid!r} yielded twice by ExportInput.videos")
                seen.add(vid)
                if video.category != catalog[vid]:
                    yield ExportFailure(vid, f"category {video.category!r}, ExportInput.accepted says {catalog[vid]!r}")
                    continue
                job = _Job(inp.data_root, inp.format, load_options, inp.dataset.up, plan.split_of(vid), options)
                yield video, job

        for item in _run_jobs(jobs(), _workers(options.workers, len(catalog))):
            bar.update(1)
            if isinstance(item[1], ExportFailure):
                report.failures.append((item[1].video_id, item[1].reason))
                continue
            video, job, result = item
            vid, split = video.video_id, job.split
            outputs.commit(result, split)
            exported[split].append(vid)
            n_samples = len(result.samples)
            report.n_videos += 1
            report.n_frames += len(result.rows)
            report.n_frames_without_mask += result.n_without_mask
            if split == "train":
                report.n_train_samples += n_samples
            else:
                report.n_test_samples += n_samples
            c = per_cat.setdefault(
                video.category,
                {
                    "videos": 0,
                    "frames": 0,
                    "train_videos": 0,
                    "test_videos": 0,
                    "super_category": result.rows[0]["super_category"],
                    "super_category_source": result.super_category_source,
                },
            )
            c["videos"] += 1
            c["frames"] += len(result.rows)
            c[f"{split}_videos"] += 1
        bar.close()
        for vid in sorted(set(catalog) - seen):
            report.failures.append((vid, "accepted, but ExportInput.videos did not yield it"))
        decided = [d for d in inp.decisions if d.video_id not in catalog]
        for d in decided:
            outputs.sidecar.add(d.video_id, decided_entry(d))
        outputs.close()
        report.n_train_videos, report.n_test_videos = len(exported["train"]), len(exported["test"])

        doc = split_document(plan, exported["train"], exported["test"], options.test_frames)
        report.split_history = doc["history"]
        (tmp / SPLIT_FILE).write_text(json.dumps(doc, indent=1) + "\n")
        write_index(tmp / "shards", outputs.shards)
        (tmp / STATS_FILE).write_text(json.dumps(_stats(inp, per_cat, decided), indent=1) + "\n")
        report.seconds = time.perf_counter() - start
        manifest = {
            "format": EXPORT_FORMAT,
            "schema_version": SCHEMA_VERSION,
            "every9d_version": __version__,
            "dataset": asdict(inp.dataset),
            "data_root": str(inp.data_root),
            "data_format": inp.format,
            "options": asdict(options),
            "counts": {
                k: getattr(report, k)
                for k in (
                    "n_videos",
                    "n_frames",
                    "n_train_videos",
                    "n_test_videos",
                    "n_train_samples",
                    "n_test_samples",
                    "n_frames_without_mask",
                )
            },
            "evaluated_categories": report.evaluated_categories,
            "not_evaluable_categories": report.not_evaluable_categories,
            "failures": [{"video_id": v, "message": m} for v, m in report.failures],
        }
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n")
        _swap_in(tmp, out)
    except BaseException as exc:
        if outputs is not None:
            outputs.abort()
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(exc, OSError):  # disk full, read-only folder...: nothing half-written is left
            raise InputError(
                f"--out {out}: cannot write the export ({exc.strerror or exc}); nothing was changed"
            ) from exc
        raise
    return report


# Below this many accepted videos `ExportOptions.workers=None` exports in one process: starting a pool (each
# worker imports the export's libraries) costs more than it saves on a small export.
POOL_FROM_VIDEOS = 64
POOL_CHUNK = 8  # videos per worker task: with one per task, the pool's messages cost about as much as a small video


def _workers(workers: int | None, n_videos: int) -> int:
    """`ExportOptions.workers`, None resolved to the cores this process may use (one for a small export)."""
    if workers is not None:
        return workers
    if n_videos < POOL_FROM_VIDEOS:
        return 1
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def _run_jobs(items: Iterator, workers: int) -> Iterator[tuple]:
    """Each job's outcome in the feeder's order: (video, job, _VideoOutput), or (video id, ExportFailure).

    One worker: in this process, the feeder's loaded sequence reused. More: a process pool encodes while
    this process feeds and writes; the outputs wait in order (at most the pool's in-flight jobs), so the
    export is the same file for file whatever the number of workers."""
    if workers <= 1:
        for item in items:
            if isinstance(item, ExportFailure):
                yield item.video_id, item
                continue
            video, job = item
            out = _export_job((video, job))
            yield (video.video_id, out) if isinstance(out, ExportFailure) else (video, job, out)
        return
    from every9d.pipeline.executors import ProcessExecutor

    pool = ProcessExecutor(workers, threads_per_worker=1, max_in_flight=3 * workers)
    order: list = []  # submitted or failed items, in the feeder's order
    done: dict[int, Any] = {}

    def tasks() -> Iterator[list[tuple[int, ExportVideo | DeferredVideo, _Job]]]:
        chunk: list = []
        for item in items:
            if isinstance(item, ExportFailure):
                order.append(item)
                continue
            video, job = item
            order.append(None)
            # the worker reads the sequence itself: a loaded one holds readers that do not pickle
            if isinstance(video, ExportVideo):
                video = dataclasses.replace(video, sequence=None)
            chunk.append((len(order) - 1, video, job))
            if len(chunk) == POOL_CHUNK:
                yield chunk
                chunk = []
        if chunk:
            yield chunk

    next_out = 0
    try:
        for outcome in pool.run(_job_chunk, tasks()):
            if not outcome.ok:  # a bug, not bad data (that is an ExportFailure): stop as in one process
                raise RuntimeError(f"export of videos {outcome.task[0][1].video_id}...: {outcome.error}")
            for (index, video, job), out in zip(outcome.task, outcome.value):
                done[index] = (video, job, out)
            while next_out < len(order) and (order[next_out] is not None or next_out in done):
                item = order[next_out]
                if item is not None:
                    yield item.video_id, item
                else:
                    video, job, out = done.pop(next_out)
                    yield (video.video_id, out) if isinstance(out, ExportFailure) else (video, job, out)
                next_out += 1
        for item in order[next_out:]:  # failures fed after the last job
            assert item is not None
            yield item.video_id, item
    finally:
        pool.close()


def _job_chunk(chunk: list[tuple[int, ExportVideo | DeferredVideo, _Job]]) -> list[_VideoOutput | ExportFailure]:
    return [_export_job((video, job)) for _, video, job in chunk]


def _stats(inp: ExportInput, per_cat: dict, decided) -> dict:
    refs: dict[str, int] = {}
    for vid, n in inp.references_per_video.items():
        refs[str(int(n))] = refs.get(str(int(n)), 0) + 1
    supers: dict[str, dict] = {}
    for cat, c in per_cat.items():
        s = supers.setdefault(c["super_category"], {"videos": 0, "frames": 0, "categories": 0})
        s["videos"] += c["videos"]
        s["frames"] += c["frames"]
        s["categories"] += 1
    not_accepted: dict[str, int] = {}
    for d in decided:
        not_accepted[d.decision] = not_accepted.get(d.decision, 0) + 1
    return {
        "schema_version": 1,
        "verification": {
            str(int(it)): {str(k): int(v) for k, v in counts.items()} for it, counts in sorted(inp.verification.items())
        },
        "references_per_accepted_video": dict(sorted(refs.items(), key=lambda kv: int(kv[0]))),
        "categories": dict(sorted(per_cat.items())),
        "super_categories": dict(sorted(supers.items())),
        "super_category_sources": sorted({c["super_category_source"] for c in per_cat.values()}),
        "not_accepted": not_accepted,
        "effort": None if inp.effort is None else dict(inp.effort),
    }
