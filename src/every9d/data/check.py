"""Check a dataset before anything runs: which files are present, missing or malformed.

`check_dataset(root, fmt, options)` goes once over the dataset's index and files (headers only: no
frame is decoded, no vertex of a point cloud read) and returns a `DatasetCheck`, whose `lines()` are
what `every9d init --check` prints: one line per kind of file with its counts over the whole dataset
and what a missing one costs under the given `LoaderOptions`, the sequences that were never
downloaded in one line, and the sequences that will fail to load. `ok` is False when anything
blocks loading (the index, or any sequence).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from every9d.data.options import LoaderOptions, not_downloaded_line, plural, resolve_options
from every9d.errors import Every9DError, InputError

INDEX_NAMES = {"uco3d": "metadata.sqlite", "co3d": "sequence_annotations.jgz"}
FORMAT_NAMES = {"co3d": "CO3Dv2", "uco3d": "uCO3D", "video": "plain videos", "synth": "synthetic world"}


@dataclass
class FileCount:
    """One kind of file over the dataset.

    Attributes:
        kind: the file's name or pattern, e.g. "depth_maps.h5", "images/*.jpg".
        unit: what is counted: "sequences" (one file per sequence) or "files".
        present, missing, malformed: counts (malformed ones are also present).
        cost: what a missing file costs under the options ("" = nothing: it is not used);
            `required` kinds fail their sequence instead.
        required: a missing one fails its sequence.
        examples: up to 3 "path: reason" of malformed (else missing) files.
    """

    kind: str
    unit: str = "sequences"
    present: int = 0
    missing: int = 0
    malformed: int = 0
    cost: str = ""
    required: bool = False
    examples: list[str] = field(default_factory=list)

    def add(self, ok: bool | None, where: str = "", reason: str = "") -> None:
        """Count one file: True present, None missing, False present but malformed."""
        if ok is None:
            self.missing += 1
            if len(self.examples) < 3 and not self.malformed and where:
                self.examples.append(f"{where}: missing")
            return
        self.present += 1
        if ok is False:
            if self.malformed == 0:
                self.examples = [e for e in self.examples if not e.endswith(": missing")]
            self.malformed += 1
            if len(self.examples) < 3:
                self.examples.append(f"{where}: {reason}")

    def line(self) -> str:
        total = self.present + self.missing
        s = f"{self.kind}: {self.present} of {total} {self.unit} present"
        if self.malformed:
            s += f", {self.malformed} malformed (e.g. {self.examples[0]})"
        if self.missing:
            s += " -> " + ("the sequence fails" if self.required else (self.cost or "not used"))
        return s


@dataclass
class DatasetCheck:
    """What `check_dataset` found.

    Attributes:
        root, fmt: the dataset and its format.
        options: the LoaderOptions the check assumed.
        sequences: number of sequences on disk.
        files: kind -> FileCount, in report order.
        facts: other per-dataset lines (frames without camera, rotation tags, distortion, categories).
        not_downloaded: video ids the index names whose files are not on disk.
        blocking: problems that stop the whole dataset (no index, unreadable index, nothing on disk).
        failing: video_id -> why that sequence will not load.
    """

    root: str
    fmt: str
    options: LoaderOptions
    sequences: int = 0
    files: dict[str, FileCount] = field(default_factory=dict)
    facts: list[str] = field(default_factory=list)
    not_downloaded: list[str] = field(default_factory=list)
    blocking: list[str] = field(default_factory=list)
    failing: dict[str, str] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """True when nothing blocks loading: the index is readable and every sequence on disk loads."""
        return not self.blocking and not self.failing and self.sequences > 0

    def count(self, kind: str, **kw) -> FileCount:
        if kind not in self.files:
            self.files[kind] = FileCount(kind, **kw)
        return self.files[kind]

    def fail(self, video_id: str, reason: str) -> None:
        self.failing.setdefault(video_id, reason)

    def lines(self) -> list[str]:
        """The report `every9d init --check` prints."""
        o = self.options
        opts = (
            f"depths={o.depths}, point_cloud={o.point_cloud}, "
            f"undistort={'default' if o.undistort is None else str(o.undistort).lower()}, "
            f"load_stride={o.load_stride}, load_frames={o.load_frames if o.load_frames is not None else 'all'}"
        )
        out = [
            f"{FORMAT_NAMES.get(self.fmt, self.fmt)} at {self.root}: {plural(self.sequences, 'sequence')} on disk ({opts})"
        ]
        out += [f"BLOCKING: {b}" for b in self.blocking]
        out += [fc.line() for fc in self.files.values()]
        out += self.facts
        if self.not_downloaded:
            out.append(not_downloaded_line(self.not_downloaded, INDEX_NAMES.get(self.fmt, "the annotations")))
        if self.failing:
            items = list(self.failing.items())
            out.append(f"will fail: {len(items)} of {self.sequences} sequences")
            out += [f"  {vid}: {why}" for vid, why in items[:5]]
            if len(items) > 5:
                out.append(f"  ... and {len(items) - 5} more")
        if self.ok:
            out.append(
                f"ok: {'the' if self.sequences == 1 else 'all'} {plural(self.sequences, 'sequence')} load{'s' if self.sequences == 1 else ''}"
            )
        elif not self.blocking and self.sequences == 0:
            out.append("NOT OK: no sequences on disk")
        else:
            out.append("NOT OK: see above")
        return out


def check_dataset(
    root: Path | str, fmt: str, options: LoaderOptions | dict | None = None, progress: bool = False
) -> DatasetCheck:
    """Check every file of the dataset at `root` in format `fmt` under `options` (see the module
    docstring). Linear in the number of sequences and frames; reads headers only."""
    from every9d.data.loaders import format_module

    format_module(fmt)  # unknown format: InputError
    root = Path(root)
    check = DatasetCheck(str(root), fmt, resolve_options(options))
    fn = {"uco3d": _check_uco3d, "co3d": _check_co3d, "video": _check_video, "synth": _check_synth}[fmt]
    try:
        fn(root, check, progress)
    except Every9DError as exc:
        check.blocking.append(str(exc))
    return check


def _bar(items, desc: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(items, desc=desc, unit="seq", disable=None if enabled else True, dynamic_ncols=True)


def _probe(path: Path):
    """(header or None, reason): None header with reason "" = missing."""
    from every9d.data.frame_sources import probe_video

    if not path.is_file():
        return None, ""
    try:
        return probe_video(path), ""
    except InputError as exc:
        return None, str(exc).replace(f"{path}: ", "")


def _ply(path: Path) -> tuple[bool | None, str]:
    from every9d.data.ply import ply_header_check

    if not path.is_file():
        return None, ""
    try:
        ply_header_check(path)
        return True, ""
    except InputError as exc:
        return False, str(exc).replace(f"{path}: ", "")


# ----------------------------------------------------------------------------------------------
# uCO3D


def _check_uco3d(root: Path, check: DatasetCheck, progress: bool) -> None:
    from every9d.data import uco3d
    from every9d.data.loaders import resolve_category

    o = check.options
    db = root / uco3d.METADATA
    rows = uco3d._sequence_rows(root)  # InputError (missing / corrupt database) -> blocking
    on_disk = [r for r in rows if uco3d._downloaded(root, r)]
    check.not_downloaded = [
        f"{r['category'] or ''}/{r['sequence_name']}" for r in rows if not uco3d._downloaded(root, r)
    ]
    check.sequences = len(on_disk)
    frames_total = frames_nocam = seq_nocam = distorted = rotated = unknown_cat = 0
    other_formats: set[str] = set()
    undistort = o.undistort_for(True)
    con = uco3d.connect(root)
    rgb = check.count("rgb_video.mp4", required=True)
    mask = check.count("mask_video.mkv", required=True)
    depth = check.count(uco3d.DEPTH_FILE, required=o.depths == "on")
    clouds = {k: check.count(f"{stem}.ply", required=o.point_cloud == k) for k, stem in uco3d.POINT_CLOUDS.items()}
    try:
        for seq in _bar(on_disk, "check uco3d", progress):
            vid = f"{seq['category'] or ''}/{seq['sequence_name']}"
            frames = uco3d._query(
                con, db, "SELECT * FROM frame_annots WHERE sequence_name = ?", (seq["sequence_name"],)
            )
            if not seq["category"]:
                check.fail(vid, f"{db}: sequence_annots.category is empty")
            elif resolve_category(seq["category"])[1] == "unknown":
                unknown_cat += 1
            with_cam = [f for f in frames if uco3d.has_camera(f)]
            frames_total += len(frames)
            if len(with_cam) < len(frames):
                frames_nocam += len(frames) - len(with_cam)
                seq_nocam += 1
            if not with_cam:
                check.fail(vid, f"{db}: no frame has a camera")
                continue
            size_hw = None
            try:
                hw = uco3d.unpack_tuple(with_cam[0]["_image_size"], 2, "i", "_image_size", f"{db}: {vid}")
                size_hw = None if hw is None else (int(hw[0]), int(hw[1]))
                dists = [
                    uco3d.unpack_tuple(
                        uco3d._column(f, "_viewpoint_colmap_distortion_coeffs"),
                        12,
                        "f",
                        "_viewpoint_colmap_distortion_coeffs",
                        f"{db}: {vid}",
                    )
                    for f in with_cam
                ]
            except InputError as exc:
                check.fail(vid, str(exc))
                dists = []
            if any(d is not None and np.any(d != 0) for d in dists):
                distorted += 1
            other_formats |= {str(uco3d._column(f, "_viewpoint_intrinsics_format")) for f in with_cam} - {
                "None",
                "ndc_isotropic",
            }
            t_max = max(
                (float(f["frame_timestamp"]) for f in with_cam if f["frame_timestamp"] is not None), default=0.0
            )
            for fc, rel in ((rgb, seq["_video_path"]), (mask, seq["_mask_video_path"])):
                path = root / rel if rel else None
                head, reason = _probe(path) if path is not None else (None, "")
                if head is None:
                    fc.add(None if not reason else False, str(path), reason)
                    check.fail(vid, f"{path}: {reason or 'missing'}")
                    continue
                bad = ""
                if size_hw is not None and (head.height, head.width) != size_hw:
                    bad = f"frames are {head.width}x{head.height} (WxH), metadata says {size_hw[1]}x{size_hw[0]}"
                elif int(t_max * head.fps + 0.5) >= head.total_frames:
                    bad = f"timestamp {t_max:.3f} s is past its {head.total_frames} frames at {head.fps:.3f} fps"
                fc.add(False if bad else True, str(path), bad)
                if bad:
                    check.fail(vid, f"{path}: {bad}")
                if fc is rgb and head.rotation:
                    rotated += 1
            # depth maps: what "auto" / "on" would do
            dpath = uco3d.depth_path(root, seq)
            have_depth = False
            if dpath.is_file():
                ok, reason = _h5_check(dpath, [str(int(f["frame_number"]) + 1) for f in with_cam])
                depth.add(ok, str(dpath), reason)
                have_depth = ok and o.depths != "off"
                if not ok and o.depths != "off":
                    check.fail(vid, f"{dpath}: {reason}")
            else:
                depth.add(None, str(dpath))
                if o.depths == "on":
                    check.fail(vid, f"{dpath}: missing (data.depths is 'on')")
            # point clouds: all kinds counted; the chosen one must parse
            paths = uco3d.cloud_paths(root, seq)
            for k, path in paths.items():
                ok, reason = _ply(path)
                clouds[k].add(ok, str(path), reason)
            kind = uco3d.choose_cloud(paths, o)
            if kind is not None:
                ok, reason = _ply(paths[kind])
                if ok is not True:
                    check.fail(vid, f"{paths[kind]}: {reason or 'missing'}")
            for note in uco3d.cloud_notes(kind, o, have_depth):
                fc = depth if note.kind == uco3d.DEPTH_FILE else clouds["dense"]
                fc.cost = fc.cost or note.cost or note.what
    finally:
        con.close()
    if o.depths == "off":
        depth.cost = "not used (data.depths is 'off')"
    if o.point_cloud == "auto":
        clouds["segmented"].cost = clouds["segmented"].cost or "not used when point_cloud.ply is present"
        clouds["sparse"].cost = clouds["sparse"].cost or "not used when a denser cloud is present"
    elif o.point_cloud != "none":
        for k, fc in clouds.items():
            if k != o.point_cloud:
                fc.cost = f"not used (data.point_cloud is {o.point_cloud!r})"
    if frames_nocam:
        check.facts.append(
            f"frames without camera: {frames_nocam} of {frames_total} frames in {plural(seq_nocam, 'sequence')} -> skipped"
        )
    if other_formats:
        check.facts.append(
            f"_viewpoint_intrinsics_format: {', '.join(sorted(other_formats))} -> read as ndc_isotropic, as uCO3D does"
        )
    if distorted:
        what = "images and masks undistorted, K adjusted" if undistort else "kept distorted (data.undistort is false)"
        check.facts.append(f"lens distortion: {distorted} of {check.sequences} sequences -> {what}")
    if rotated:
        check.facts.append(f"rotation tag: {rotated} of {check.sequences} rgb videos -> frames rotated as OpenCV does")
    if unknown_cat:
        check.facts.append(f"category: {unknown_cat} of {check.sequences} sequences have no orientation rule")


def _h5_check(path: Path, keys: list[str]) -> tuple[bool, str]:
    from every9d.errors import require

    h5py = require("h5py", "io", "Reading HDF5 depth maps")
    try:
        with h5py.File(path, "r") as f:
            present = set(f.keys())
    except OSError as exc:
        return False, f"cannot open HDF5 file ({exc})"
    missing = [k for k in keys if k not in present]
    if missing:
        return False, f"{len(missing)} of {len(keys)} depth maps missing (e.g. key {missing[0]!r})"
    return True, ""


# ----------------------------------------------------------------------------------------------
# CO3Dv2


def _check_co3d(root: Path, check: DatasetCheck, progress: bool) -> None:
    from every9d.data import co3d
    from every9d.data.frame_sources import image_size_hw

    o = check.options
    if o.point_cloud in ("segmented", "sparse"):
        check.blocking.append(f"data.point_cloud: CO3Dv2 has only 'dense' (pointcloud.ply), not {o.point_cloud!r}")
        return
    cats = co3d._categories(root)
    if not cats:
        check.blocking.append(f"{root}: no category folder with a {co3d.FRAME_ANNOTATIONS}")
        return
    fa_count = check.count(co3d.FRAME_ANNOTATIONS, unit="categories", required=True)
    sa_count = check.count(co3d.SEQUENCE_ANNOTATIONS, unit="categories", cost="no point cloud paths or quality scores")
    kinds = {
        "images": check.count("images/*.jpg", unit="files", required=True),
        "masks": check.count("masks/*.png", unit="files", required=True),
        "depths": check.count("depths/*.png", unit="files", required=o.depths == "on"),
    }
    pcl = check.count("pointcloud.ply", required=o.point_cloud == "dense")
    frames_total = frames_nocam = seq_nocam = 0
    for cat_dir in _bar(cats, "check co3d", progress):
        folders = co3d._folders(cat_dir)
        try:
            by_seq = co3d.frames_by_sequence(cat_dir / co3d.FRAME_ANNOTATIONS)
            fa_count.add(True)
        except InputError as exc:
            fa_count.add(False, str(cat_dir / co3d.FRAME_ANNOTATIONS), str(exc).split(": ", 1)[-1])
            for name in folders:
                check.fail(f"{cat_dir.name}/{name}", str(exc))
            check.sequences += len(folders)
            continue
        seq_ann: dict = {}
        sa_path = cat_dir / co3d.SEQUENCE_ANNOTATIONS
        if sa_path.exists():
            try:
                seq_ann = co3d.sequence_annotations(sa_path)
                sa_count.add(True)
            except InputError as exc:
                sa_count.add(False, str(sa_path), str(exc).split(": ", 1)[-1])
                for name in folders:
                    check.fail(f"{cat_dir.name}/{name}", str(exc))
        else:
            sa_count.add(None, str(sa_path))
        check.not_downloaded += [f"{cat_dir.name}/{n}" for n in sorted(seq_ann) if n not in folders]
        check.sequences += len(folders)
        for name in sorted(folders):
            vid = f"{cat_dir.name}/{name}"
            frames = by_seq.get(name) or []
            if not frames:
                check.fail(vid, f"{cat_dir / co3d.FRAME_ANNOTATIONS}: no frame annotations for sequence {name!r}")
                continue
            nocam = sum(fa.get("viewpoint") is None for fa in frames)
            frames_total += len(frames)
            if 0 < nocam < len(frames):
                frames_nocam += nocam
                seq_nocam += 1
            listing: dict[str, set[str]] = {}
            for what, fc in kinds.items():
                entries = [
                    fa.get("depth" if what == "depths" else "mask" if what == "masks" else "image") for fa in frames
                ]
                paths = [e.get("path") for e in entries if isinstance(e, dict) and e.get("path")]
                n_missing_ann = len(frames) - len(paths)
                found = 0
                for rel in paths:
                    p = root / rel
                    names = listing.setdefault(str(p.parent), _names(p.parent))
                    found += p.name in names
                fc.present += found
                fc.missing += len(paths) - found + n_missing_ann
                if found < len(paths) + n_missing_ann:
                    if len(fc.examples) < 3:
                        fc.examples.append(f"{vid}: {len(paths) - found + n_missing_ann} of {len(frames)} missing")
                    if fc.required:
                        check.fail(vid, f"{what}: {len(paths) - found + n_missing_ann} of {len(frames)} files missing")
                if what == "images" and paths and found:
                    p0 = root / paths[0]
                    size = (frames[0].get("image") or {}).get("size")
                    try:
                        if p0.name in listing[str(p0.parent)] and list(image_size_hw(p0)) != list(size or []):
                            fc.malformed += 1
                            check.fail(vid, f"{p0}: image size differs from {co3d.FRAME_ANNOTATIONS}")
                    except InputError as exc:
                        fc.malformed += 1
                        check.fail(vid, str(exc))
            pc = (seq_ann.get(name) or {}).get("point_cloud") or {}
            ppath = root / pc["path"] if pc.get("path") else cat_dir / name / "pointcloud.ply"
            ok, reason = _ply(ppath)
            pcl.add(ok, str(ppath), reason)
            if (ok is False and o.point_cloud != "none") or (ok is None and o.point_cloud == "dense"):
                check.fail(vid, f"{ppath}: {reason or 'missing'}")
    have_depth = kinds["depths"].present > 0 and o.depths != "off"
    kinds["depths"].cost = (
        "not used (data.depths is 'off')"
        if o.depths == "off"
        else "surfaces from the point cloud only (for those sequences)"
    )
    pcl.cost = (
        "not used (data.point_cloud is 'none')"
        if o.point_cloud == "none"
        else (
            "surfaces from the depth maps only"
            if have_depth
            else "no depth and no point cloud: use reconstruction.backend=colmap"
        )
    )
    if frames_nocam:
        check.facts.append(
            f"frames without camera: {frames_nocam} of {frames_total} frames in {plural(seq_nocam, 'sequence')} -> skipped"
        )


def _names(folder: Path) -> set[str]:
    try:
        return {e.name for e in os.scandir(folder)}
    except OSError:
        return set()


# ----------------------------------------------------------------------------------------------
# Plain videos and the synthetic world


def _check_video(root: Path, check: DatasetCheck, progress: bool) -> None:
    from every9d.data import video
    from every9d.data.frame_sources import image_size_hw, list_image_files

    o = check.options
    entries = video._entries(root)
    check.sequences = len(entries)
    vids = check.count("video files", unit="videos", required=True)
    folders = check.count("image folders", unit="folders", required=True)
    sidecars = check.count(
        "<name>.json", unit="sequences", cost="category from the clip's folder, else unknown (no orientation rule)"
    )
    rotated, fps = 0, []
    folder_names: dict[str, int] = {}  # the category folders of clips without a sidecar -> clips
    for vid, paths in _bar(sorted(entries.items()), "check videos", progress):
        if len(paths) > 1:
            check.fail(vid, f"ambiguous, several files match: {', '.join(map(str, paths))}")
            continue
        path = paths[0]
        folder = video.folder_category(root, path)
        if path.is_file():
            head, reason = _probe(path)
            vids.add(True if head is not None else (False if reason else None), str(path), reason)
            if head is None:
                check.fail(vid, f"{path}: {reason}")
            else:
                rotated += bool(head.rotation)
                fps.append(head.fps)
        else:
            files = list_image_files(path)
            try:
                image_size_hw(files[0])
                folders.add(True)
            except InputError as exc:
                folders.add(False, str(files[0]), str(exc))
                check.fail(vid, str(exc))
        side = path.parent / f"{path.stem if path.is_file() else path.name}.json"
        if side.is_file():
            try:
                data = json.loads(side.read_text())
                ok = isinstance(data, dict) and isinstance(data.get("category"), str)
            except (OSError, UnicodeDecodeError, json.JSONDecodeError):
                ok = False
            sidecars.add(ok, str(side), "" if ok else "expected a JSON object with a string 'category'")
            if not ok:
                check.fail(vid, f"{side}: not a JSON object with a string 'category'")
        else:
            sidecars.add(None, str(side))
            if folder:
                folder_names[folder] = folder_names.get(folder, 0) + 1
    if folder_names:
        from every9d.orientation.rules import match_category

        matched = {f: match_category(f) for f in folder_names}
        good = sorted(f for f, m in matched.items() if m is not None)
        bad = sorted(f for f, m in matched.items() if m is None)
        shown = ", ".join(f"{f} -> {matched[f]}" if matched[f] != f else f for f in good[:8])
        check.facts.append(
            f"category folders: {len(good)} of {len(folder_names)} match the orientation rules"
            + (f" ({shown}{', ...' if len(good) > 8 else ''})" if good else "")
        )
        if bad:
            check.facts.append(
                f"category folders matching no rule: {', '.join(f'{f} ({folder_names[f]} clips)' for f in bad)} -> "
                "their clips get no orientation rule: rename the folder to a category (`every9d rules NAME`) or add "
                "a <name>.json sidecar"
            )
    if not vids.present + vids.missing:
        del check.files["video files"]
    if not folders.present + folders.missing:
        del check.files["image folders"]
    if rotated:
        check.facts.append(f"rotation tag: {rotated} of {len(fps)} videos -> frames turned upright as OpenCV does")
    if fps:
        check.facts.append(f"frame rate: {min(fps):.2f}-{max(fps):.2f} fps; frames taken by index")
    check.facts.append("cameras, depth maps, point clouds: none in plain videos -> reconstruction.backend=colmap")
    if o.depths == "on" or o.point_cloud in ("dense", "segmented", "sparse"):
        check.blocking.append(
            f"data.depths={o.depths!r} / data.point_cloud={o.point_cloud!r} ask for files plain videos do not have"
        )


def _check_synth(root: Path, check: DatasetCheck, progress: bool) -> None:
    from every9d.data.synthetic import layout

    ids = layout.list_sequences(root)
    check.sequences = len(ids)
    for name in ("cameras.json", "object.json"):
        fc = check.count(name, required=True)
        for vid in ids:
            p = root / vid / name
            if not p.is_file():
                fc.add(None, str(p))
                check.fail(vid, f"{p}: missing")
                continue
            try:
                json.loads(p.read_text())
                fc.add(True)
            except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
                fc.add(False, str(p), f"not valid JSON ({exc})")
                check.fail(vid, f"{p}: not valid JSON")
