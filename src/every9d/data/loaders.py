"""One entry point for every dataset format: list, load, and iterate sequences.

Each format module (`FORMATS[name]`) has `list_sequences(root) -> list[str]` and
`load_sequence(root, video_id) -> Sequence`; `load_sequence` raises `InputError` naming the
sequence and the file at fault. `iter_sequences` turns such errors into `LoadFailure` records and
goes on with the next sequence, so one broken video never stops a dataset pass.
"""

from __future__ import annotations

import importlib
import re
from pathlib import Path
from types import ModuleType
from typing import Iterable, Iterator

from every9d.data.sequence import LoadFailure, Sequence
from every9d.errors import Every9DError, InputError

FORMATS = {
    "synth": "every9d.data.synthetic.layout",
    "co3d": "every9d.data.co3d",
    "uco3d": "every9d.data.uco3d",
    "video": "every9d.data.video",
}


def format_module(fmt: str) -> ModuleType:
    """The module implementing dataset format `fmt` (one of FORMATS)."""
    if fmt not in FORMATS:
        raise InputError(f"unknown dataset format {fmt!r}; expected one of {', '.join(FORMATS)}")
    return importlib.import_module(FORMATS[fmt])


def list_sequences(root: Path | str, fmt: str) -> list[str]:
    """Video ids of the sequences under `root` in format `fmt`."""
    return list(format_module(fmt).list_sequences(Path(root)))


def load_sequence(root: Path | str, fmt: str, video_id: str, **options) -> Sequence:
    """Load one sequence (raises InputError naming the sequence and file on malformed data).
    `options` go to the format's loader (e.g. `category=` for plain videos)."""
    return format_module(fmt).load_sequence(Path(root), video_id, **options)


def iter_sequences(
    root: Path | str, fmt: str, video_ids: Iterable[str] | None = None, **options
) -> Iterator[Sequence | LoadFailure]:
    """Yield each sequence, or a `LoadFailure(video_id, path, message)` for one that cannot be loaded,
    and go on. If the dataset index itself cannot be read, yields one LoadFailure with video_id "*"."""
    root = Path(root)
    module = format_module(fmt)
    if video_ids is None:
        try:
            video_ids = module.list_sequences(root)
        except Every9DError as exc:
            yield LoadFailure("*", _path_in(str(exc), root), str(exc))
            return
    for vid in video_ids:
        try:
            yield module.load_sequence(root, vid, **options)
        except Every9DError as exc:
            yield LoadFailure(vid, _path_in(str(exc), root), str(exc))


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
