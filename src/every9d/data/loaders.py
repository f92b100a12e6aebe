"""One entry point for every dataset format: list, load, and iterate sequences.

Each format module (`FORMATS.get(name)`) has `list_sequences(root, options=None) -> list[str]` (the
sequences on disk) and `load_sequence(root, video_id, options=None, **extra) -> Sequence`;
`load_sequence` raises `InputError` naming the sequence and the file at fault. A module whose
index can list sequences that were never downloaded also has `not_downloaded(root) -> list[str]`.
`iter_sequences` turns load errors into `LoadFailure` records and goes on with the next sequence,
so one broken video never stops a dataset pass.

Options (`every9d.data.options.LoaderOptions`, the workspace's config section `data`) go to every
format module; the frame choice (`load_stride`, `load_frames`) is applied here, the same way for
every format. What a loader went without is in each sequence's `meta["notes"]`; pass a
`PassSummary` to `iter_sequences` to have it said once per pass (`summary.lines()`).
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Iterator
from pathlib import Path
from types import ModuleType

from every9d.choices import Registry
from every9d.data.options import LoaderOptions, PassSummary, resolve_options, select_frames
from every9d.data.sequence import LoadFailure, Sequence
from every9d.errors import Every9DError, InputError

FORMATS = Registry("dataset format", "--format")
FORMATS.add("synth", "every9d.data.synthetic.layout", "the built-in synthetic world (`every9d synth`)")
FORMATS.add("co3d", "every9d.data.co3d", "CO3Dv2 (category/sequence folders, *.jgz annotations)")
FORMATS.add("uco3d", "every9d.data.uco3d", "uCO3D (metadata.sqlite, per-sequence videos)")
FORMATS.add("video", "every9d.data.video", "a folder of plain videos or image folders")


def format_module(fmt: str) -> ModuleType:
    """The module implementing dataset format `fmt` (a name of FORMATS)."""
    return FORMATS.get(fmt)


def list_sequences(root: Path | str, fmt: str, options: LoaderOptions | dict | None = None) -> list[str]:
    """Video ids of the sequences under `root` in format `fmt` (downloaded ones only)."""
    return list(format_module(fmt).list_sequences(Path(root), options=resolve_options(options)))


def not_downloaded(root: Path | str, fmt: str) -> list[str]:
    """Video ids the dataset's index names whose files are not on disk ([] for formats without an
    index of their own)."""
    module = format_module(fmt)
    fn = getattr(module, "not_downloaded", None)
    return list(fn(Path(root))) if fn is not None else []


def load_sequence(
    root: Path | str, fmt: str, video_id: str, options: LoaderOptions | dict | None = None, **extra
) -> Sequence:
    """Load one sequence (raises InputError naming the sequence and file on malformed data).

    `options`: LoaderOptions (None = defaults, which work on a default download). `extra` goes to
    the format's loader (e.g. `category=` for plain videos)."""
    opts = resolve_options(options)
    seq = format_module(fmt).load_sequence(Path(root), video_id, options=opts, **extra)
    return _select(seq, opts)


def _select(seq: Sequence, options: LoaderOptions) -> Sequence:
    """The options every format shares, applied after loading: which frames, no depth / cloud."""
    if options.depths == "off":
        seq.depths = None
    if options.point_cloud == "none":
        seq.points = seq.point_colors = None
    fmt = seq.meta.get("format", "this")
    if options.depths == "on" and seq.depths is None:
        raise InputError(f"sequence {seq.video_id}: data.depths is 'on' but {fmt} sequences have no depth maps")
    if options.point_cloud in ("dense", "segmented", "sparse") and seq.points is None:
        raise InputError(
            f"sequence {seq.video_id}: data.point_cloud is {options.point_cloud!r} but the {fmt} sequence has no point cloud"
        )
    keep = select_frames(len(seq), options)
    if len(keep) != len(seq):
        seq.meta["frames_before_selection"] = len(seq)
        seq = seq.subset(keep)
    seq.meta["loader_options"] = options.to_dict()
    return seq


def iter_sequences(
    root: Path | str,
    fmt: str,
    video_ids: Iterable[str] | None = None,
    options: LoaderOptions | dict | None = None,
    summary: PassSummary | None = None,
    **extra,
) -> Iterator[Sequence | LoadFailure]:
    """Yield each sequence, or a `LoadFailure(video_id, path, message)` for one that cannot be loaded,
    and go on. If the dataset index itself cannot be read, yields one LoadFailure with video_id "*".

    `options` go to every sequence's loader (see `load_sequence`). `summary`, if given, counts every
    item yielded and, when the ids are listed here, the sequences that were never downloaded; print
    `summary.lines()` after the pass to say once what was missing and what it costs."""
    root = Path(root)
    opts = resolve_options(options)
    module = format_module(fmt)
    if video_ids is None:
        try:
            video_ids = module.list_sequences(root, options=opts)
            if summary is not None:
                summary.not_downloaded.extend(not_downloaded(root, fmt))
        except Every9DError as exc:
            yield LoadFailure("*", _path_in(str(exc), root), str(exc))
            return
    for vid in video_ids:
        try:
            item = _select(module.load_sequence(root, vid, options=opts, **extra), opts)
        except Every9DError as exc:
            item = LoadFailure(vid, _path_in(str(exc), root), str(exc))
        if summary is not None:
            summary.add(item)
        yield item


def _path_in(message: str, root: Path) -> str:
    """The file an error message names: the first path under `root` it mentions (messages put ": "
    after a path, so paths with spaces survive), else `root` itself."""
    root_s = str(root)
    m = re.search(re.escape(root_s) + r"[^:\n]*", message)
    if not m:
        return root_s
    return m.group(0).rstrip(" .,;)'\"")


# ----------------------------------------------------------------------------------------------
# Category names shared by the dataset loaders


def readable_category(name: str) -> str:
    """An LVIS-style identifier as the paper spells categories: "car_(automobile)" -> "car automobile"."""
    return " ".join(re.sub(r"[_()]+", " ", str(name)).lower().split())


def resolve_category(raw: str, explicit: dict[str, str] | None = None) -> tuple[str, str]:
    """Map a dataset's category name to the orientation rules' spelling.

    Returns (name, source): source is "map" if `explicit` renamed it, "rules" if the name (or its
    mapped name) is a category of the paper's orientation rules, "unknown" if not (the readable
    name is kept so the video is still usable, but no rule applies to it).
    """
    name = (explicit or {}).get(raw, raw)
    mapped = name != raw
    try:
        from every9d.orientation.rules import canonical_category

        return canonical_category(name), "map" if mapped else "rules"
    except InputError:
        return readable_category(name), "unknown"
