"""Parsers of the two human-stage files: reference annotations and verification decisions (JSONL).

Every line is validated before anything is written; a malformed line is one error naming `file:line`
and what was expected.

    annotations: {"video_id", "R" (3x3 world_from_obj, columns LEFT/BACK/TOP, in the video's
                  reconstruction world), "t" (3, the box centre), "extent" (3, positive)}, or in one
                  frame's camera: {"video_id", "image_id" ("<video_id>/<frame number>"), "R" (3x3
                  cam_from_obj), "t"? and "extent"? (together, in the reconstruction's units; without
                  them the box is fitted to the masked cloud in that orientation)}
    decisions:   {"video_id", "decision": "accept" | "skip" | "filter", "reason"?: str,
                  "seconds"?: number >= 0 (what the decision took the person), "who"?: str (the person)}
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from every9d.errors import InputError
from every9d.geometry import OBJ, Similarity, check_rotation, world_frame
from every9d.loop.policy import DECISIONS, DecisionKind

IMPORT_BATCH = 500  # lines per transaction of an import: bounded, and a crash keeps what was committed


@dataclass(frozen=True)
class AnnotationLine:
    """One annotation: in the reconstruction world (`world_from_obj`, `extent`), or in a frame's camera
    (`frame`, `cam_from_obj`; `extent` and the centre `cam_t` optional) until the stage resolves it."""

    where: str  # "file:line"
    video_id: str
    world_from_obj: Similarity | None  # world:<video>_from_obj (None: given in a frame's camera)
    extent: np.ndarray | None
    frame: int | None = None  # the frame number of `image_id`
    cam_from_obj: Similarity | None = None  # cam_from_obj, its t the box centre when given


@dataclass(frozen=True)
class DecisionLine:
    where: str
    video_id: str
    decision: DecisionKind
    reason: str | None
    seconds: float | None = None
    who: str | None = None


def read_jsonl(path: str | Path) -> list[tuple[int, dict]]:
    """(line number, object) for every non-empty line; a malformed line is an error naming file:line."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror or exc})") from exc
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: not a UTF-8 text file ({exc.reason})") from exc
    out = []
    for i, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as exc:
            raise InputError(f"{path}:{i}: not valid JSON ({exc.msg})") from exc
        if not isinstance(obj, dict):
            raise InputError(f"{path}:{i}: expected a JSON object, got {type(obj).__name__}")
        out.append((i, obj))
    return out


def _array(value, shape, what: str) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{what}: expected numbers of shape {shape}, got {value!r}") from None
    if a.shape != shape or not np.all(np.isfinite(a)):
        raise InputError(f"{what}: expected finite numbers of shape {shape}, got shape {a.shape}")
    return a


def parse_annotation(obj: dict, where: str) -> AnnotationLine:
    vid = obj.get("video_id")
    if "video_id" not in obj or "R" not in obj:
        raise InputError(
            f"{where}: missing key {'video_id' if 'video_id' not in obj else 'R'!r} (expected video_id, R, t, extent; or video_id, image_id, R, t?, extent?)"
        )
    if not isinstance(vid, str) or not vid:
        raise InputError(f"{where}: video_id must be a non-empty string, got {vid!r}")
    R = check_rotation(_array(obj["R"], (3, 3), f"{where}: R"), what=f"{where}: R")
    if "image_id" in obj:  # the pose in one frame's camera (a photo annotated elsewhere, a monocular model)
        image_id = obj["image_id"]
        head, _, frame = str(image_id).rpartition("/")
        if not isinstance(image_id, str) or head != vid or not frame.isdigit():
            raise InputError(f"{where}: image_id must be '{vid}/<frame number>', got {image_id!r}")
        if ("t" in obj) != ("extent" in obj):
            raise InputError(
                f"{where}: give both t and extent (the box in that camera), or neither (the box is fitted)"
            )
        t = _array(obj["t"], (3,), f"{where}: t") if "t" in obj else np.zeros(3)
        extent = _array(obj["extent"], (3,), f"{where}: extent") if "extent" in obj else None
        if extent is not None and np.any(extent <= 0):
            raise InputError(f"{where}: extent must be positive, got {extent.tolist()}")
        cam_from_obj = Similarity(R, t, 1.0, dst="cam", src=OBJ)
        return AnnotationLine(where, vid, None, extent, int(frame), cam_from_obj)
    for key in ("t", "extent"):
        if key not in obj:
            raise InputError(
                f"{where}: missing key {key!r} (expected video_id, R, t, extent; or video_id, image_id, R)"
            )
    t = _array(obj["t"], (3,), f"{where}: t")
    extent = _array(obj["extent"], (3,), f"{where}: extent")
    if np.any(extent <= 0):
        raise InputError(f"{where}: extent must be positive, got {extent.tolist()}")
    return AnnotationLine(where, vid, Similarity(R, t, 1.0, dst=world_frame(vid), src=OBJ), extent)


def parse_decision(obj: dict, where: str) -> DecisionLine:
    for key in ("video_id", "decision"):
        if key not in obj:
            raise InputError(f"{where}: missing key {key!r} (expected video_id, decision, reason?, seconds?, who?)")
    if obj["decision"] not in DECISIONS:
        raise InputError(f"{where}: decision must be one of {', '.join(DECISIONS)}, got {obj['decision']!r}")
    reason = obj.get("reason")
    if reason is not None and not isinstance(reason, str):
        raise InputError(f"{where}: reason must be a string, got {reason!r}")
    seconds = obj.get("seconds")
    if seconds is not None and (
        isinstance(seconds, bool) or not isinstance(seconds, int | float) or not 0 <= seconds < float("inf")
    ):
        raise InputError(f"{where}: seconds must be a number >= 0 (what the decision took), got {seconds!r}")
    who = obj.get("who")
    if who is not None and (not isinstance(who, str) or not who.strip() or len(who) > 64 or not who.isprintable()):
        raise InputError(f"{where}: who must be a person's name (1 to 64 printable characters), got {who!r}")
    return DecisionLine(
        where, str(obj["video_id"]), obj["decision"], reason, None if seconds is None else float(seconds), who
    )


def read_annotations(path: str | Path) -> list[AnnotationLine]:
    return [parse_annotation(obj, f"{path}:{i}") for i, obj in read_jsonl(path)]


def read_decisions(path: str | Path) -> list[DecisionLine]:
    return [parse_decision(obj, f"{path}:{i}") for i, obj in read_jsonl(path)]
