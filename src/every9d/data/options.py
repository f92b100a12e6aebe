"""What to load from a dataset, and the notes a loader leaves about what was not there.

`LoaderOptions` is the workspace's config section `data` (JSON: `LoaderOptions.to_dict()`), set at
`every9d init` with `--set data.FIELD=VALUE`. Its defaults work on a default download of every
format: use what is present, and say what is missing.

A loader that goes without something records a `Note` in `Sequence.meta["notes"]` (a list of
`Note.to_dict()`): what was absent and what that costs. `PassSummary` adds up the notes of a dataset
pass so that each is said once ("depth_maps.h5 absent in 12 of 12 sequences: ..."), together with
the failures and the sequences that were never downloaded.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal, get_args

import numpy as np

from every9d.errors import InputError

Depths = Literal["auto", "on", "off"]
PointCloud = Literal["auto", "dense", "segmented", "sparse", "none"]


@dataclass(frozen=True)
class LoaderOptions:
    """What `every9d.data.loaders` loads (the workspace config section `data`).

    Attributes:
        depths: depth maps: "auto" = load them where present (say once where not), "on" = required
            (a sequence without them fails), "off" = never load them.
        point_cloud: which cloud goes to `Sequence.points`: "auto" = the densest present (uCO3D:
            point_cloud.ply, else segmented_point_cloud.ply, else sparse_point_cloud.ply; CO3Dv2:
            pointcloud.ply), "dense" / "segmented" / "sparse" = that one, required (CO3Dv2 has
            only "dense"), "none" = no cloud.
        undistort: undistort images and masks and adjust K (uCO3D's getOptimalNewCameraMatrix path):
            None = the format's default (True for uCO3D; CO3Dv2 images are already undistorted and
            plain videos have no distortion coefficients, so nothing changes there).
        load_stride: keep every `load_stride`-th annotated frame (1 = all).
        load_frames: then keep at most this many, spread uniformly over the video (None = all).
    """

    depths: Depths = "auto"
    point_cloud: PointCloud = "auto"
    undistort: bool | None = None
    # artifact keys keep the old names (`every9d.cache`): the rename does not invalidate them
    load_stride: int = field(default=1, metadata={"key_name": "frame_stride"})
    load_frames: int | None = field(default=None, metadata={"key_name": "max_frames"})

    def __post_init__(self):
        for name, choices in (("depths", get_args(Depths)), ("point_cloud", get_args(PointCloud))):
            value = getattr(self, name)
            if value not in choices:
                raise InputError(f"data.{name}: expected one of {', '.join(choices)}, got {value!r}")
        if self.undistort is not None and not isinstance(self.undistort, bool):
            raise InputError(
                f"data.undistort: expected true, false or null (the format's default), got {self.undistort!r}"
            )
        if isinstance(self.load_stride, bool) or not isinstance(self.load_stride, int) or self.load_stride < 1:
            raise InputError(f"data.load_stride: expected an integer >= 1, got {self.load_stride!r}")
        if self.load_frames is not None and (
            isinstance(self.load_frames, bool) or not isinstance(self.load_frames, int) or self.load_frames < 1
        ):
            raise InputError(
                f"data.load_frames: expected an integer >= 1 or null (all frames), got {self.load_frames!r}"
            )

    def to_dict(self) -> dict:
        """JSON-serialisable fields (the workspace's `data` section)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict | None) -> LoaderOptions:
        """Options from a `data` section; unknown fields raise InputError naming them."""
        if data is None:
            return cls()
        if not isinstance(data, dict):
            raise InputError(f"data: expected a JSON object of LoaderOptions fields, got {type(data).__name__}")
        known = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise InputError(f"data: unknown field(s) {', '.join(unknown)}; known: {', '.join(known)}")
        return cls(**data)

    def undistort_for(self, format_default: bool) -> bool:
        return format_default if self.undistort is None else self.undistort


def resolve_options(options: LoaderOptions | dict | None) -> LoaderOptions:
    """`options` as LoaderOptions (None = defaults; a dict is a `data` section)."""
    if options is None:
        return LoaderOptions()
    if isinstance(options, LoaderOptions):
        return options
    if isinstance(options, dict):
        return LoaderOptions.from_dict(options)
    raise InputError(f"loader options must be LoaderOptions or a dict, got {type(options).__name__}")


def select_frames(n: int, options: LoaderOptions) -> np.ndarray:
    """Positions kept out of `n` annotated frames: every `load_stride`-th, then at most `load_frames`
    spread uniformly (as `Sequence.sample`)."""
    from every9d.data.sequence import uniform_indices

    strided = np.arange(0, n, options.load_stride)
    return strided[uniform_indices(len(strided), options.load_frames)]


# ----------------------------------------------------------------------------------------------
# Notes: what a loader went without


@dataclass(frozen=True)
class Note:
    """Something a sequence lacks (or a loader changed), and what it costs.

    Attributes:
        kind: what it is about, a stable key (e.g. "depth_maps.h5", "frames without camera").
        what: what happened, e.g. "absent", "3 of 120 frames skipped".
        cost: what that means downstream, e.g. "surfaces from the point cloud only".
        count: how many items it concerns within the sequence (frames, files), 1 if not countable.
    """

    kind: str
    what: str
    cost: str = ""
    count: int = 1

    def __str__(self) -> str:
        return f"{self.kind}: {self.what}" + (f" -> {self.cost}" if self.cost else "")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> Note:
        return cls(**d)


def add_note(meta: dict, note: Note) -> None:
    """Record `note` in a sequence's meta["notes"] (a list of JSON-ready dicts)."""
    meta.setdefault("notes", []).append(note.to_dict())


def notes_of(meta: dict) -> list[Note]:
    return [Note.from_dict(d) for d in meta.get("notes", [])]


@dataclass
class PassSummary:
    """What a pass over a dataset loaded and went without, to be said once.

    Pass one to `every9d.data.loaders.iter_sequences(..., summary=s)` (or call `add` on each item),
    then print `s.lines()`.

    Attributes:
        loaded: sequences loaded.
        failed: (video_id, message) of the sequences that could not be loaded.
        not_downloaded: video ids the dataset's index lists but whose files are not on disk.
        notes: (kind, what, cost) -> [number of sequences, total count] over the loaded sequences.
    """

    loaded: int = 0
    failed: list[tuple[str, str]] = field(default_factory=list)
    not_downloaded: list[str] = field(default_factory=list)
    notes: dict[tuple[str, str, str], list[int]] = field(default_factory=dict)

    def add(self, item) -> None:
        """Count one item of `iter_sequences`: a Sequence or a LoadFailure."""
        from every9d.data.sequence import LoadFailure

        if isinstance(item, LoadFailure):
            self.failed.append((item.video_id, item.message))
            return
        self.loaded += 1
        for note in notes_of(item.meta):
            entry = self.notes.setdefault((note.kind, note.what, note.cost), [0, 0])
            entry[0] += 1
            entry[1] += note.count

    def lines(self) -> list[str]:
        """One line per distinct note (how many sequences it concerns), then failures and the
        not-downloaded sequences, each summed up once."""
        total = self.loaded
        out = [f"{plural(self.loaded, 'sequence')} loaded, {len(self.failed)} failed"]
        for (kind, what, cost), (n_seq, count) in sorted(self.notes.items(), key=lambda kv: (-kv[1][0], kv[0])):
            counted = f" ({count} in all)" if count != n_seq else ""
            out.append(f"{kind}: {what} in {n_seq} of {total} sequences{counted}" + (f" -> {cost}" if cost else ""))
        for vid, message in self.failed[:5]:
            out.append(f"failed: {message}")
        if len(self.failed) > 5:
            out.append(f"failed: ... and {len(self.failed) - 5} more")
        if self.not_downloaded:
            out.append(not_downloaded_line(self.not_downloaded))
        return out


def not_downloaded_line(ids: list[str], index: str = "the annotations") -> str:
    """The one line that reports sequences listed in a dataset's index but absent from disk."""
    eg = ", ".join(ids[:3]) + (", ..." if len(ids) > 3 else "")
    return f"not downloaded: {plural(len(ids), 'sequence')} listed in {index} {'has' if len(ids) == 1 else 'have'} no files on disk (e.g. {eg})"


def plural(n: int, word: str) -> str:
    return f"{n} {word}" + ("" if n == 1 else "s")
