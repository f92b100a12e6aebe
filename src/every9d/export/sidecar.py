"""`DIR/sidecar/<dataset>.json`: the canonical pose of every sequence, for people who already have
CO3D/uCO3D (or any dataset every9d loads) and want our poses without our images.

Per sequence (keyed by the video id every9d's loaders use, `<category>/<sequence_name>` for CO3D and
uCO3D): the canonical `world_from_obj` in that dataset's own world frame, extent, scale, symmetry group,
verification status, reference id, and the dataset camera of one frame (`check`) so that
`apply_sidecar` can tell frames of another release apart (CO3Dv1 and v2 frames differ). The file
records the dataset name, version, format and loader options it applies to, and spells out the
conventions (OmniNOCS-style: axis names, gravity, units).

    from every9d.data.loaders import load_sequence
    from every9d.export.sidecar import load_sidecar, apply_sidecar
    sidecar = load_sidecar("DIR/sidecar/co3d.json")
    seq = apply_sidecar(load_sequence(root, "co3d", "hydrant/106_12648_23157"), sidecar, version="v2")
    pose = seq.gt_pose(0)   # Pose9D: cam_from_obj of frame 0, extent

The writer is streaming (one entry at a time), so it does not hold the dataset in memory.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from every9d.data.sequence import GroundTruth, Sequence
from every9d.errors import InputError
from every9d.geometry import Similarity, geodesic_angle

SIDECAR_FORMAT = "every9d-sidecar"
SIDECAR_SCHEMA_VERSION = 1
# a dataset camera that moved by more than this (radians, fraction of the camera-object distance) is
# from another release or processing of the dataset
CHECK_ANGLE = 1e-3
CHECK_DISTANCE = 1e-3


def conventions(dataset, fmt: str) -> dict:
    """The conventions block, written out for people who do not read our code."""
    up = dataset.up
    return {
        "object_frame": {
            "x": "LEFT: the object's own left",
            "y": "BACK: the object's back",
            "z": "TOP: the object's top",
            "origin": "centre of the object's tight box in this frame",
            "handedness": "right-handed (LEFT x BACK = TOP, e.g. a person in a chair: their left, their back, up)",
            "definition": "the paper's cross-category orientation rules 'LEFT a, BACK b, TOP c' (field 'rule')",
        },
        "world_from_obj": "X_world = R @ X_obj + t for column vectors; R is row-major (R[i][j]), its columns are the "
        "LEFT/BACK/TOP axes in world coordinates; rigid (no scale)",
        "world_frame": f"the dataset's own world frame, as every9d.data.loaders.load_sequence(root, '{fmt}', video_id) "
        "returns it with the loader options below (CO3Dv2/uCO3D: the PyTorch3D world of the dataset, "
        "cameras converted to OpenCV; points untouched)",
        "camera": "OpenCV: +x right, +y down, +z forward; cam_from_world X_cam = R @ X_world + t; K in pixels, "
        "principal point from the top-left pixel corner",
        "units": f"t and extent in the dataset's world units: {dataset.units}",
        "extent": "full side lengths of the box along LEFT, BACK, TOP",
        "scale": "dataset world units per unit of the reconstruction the pose was made in (1: the dataset's cameras)",
        "gravity": (
            f"the world's up (against gravity) is {list(up)}; 'up_in_obj' gives it in object coordinates"
            if up is not None
            else "the world frame is not gravity-aligned; for rules whose TOP is 'stand upward' (or 'move upward', "
            "'contain or support upward') TOP points against gravity when the object rests normally"
        ),
        "symmetry": "R @ S is as correct as R for every S in the category's group (every9d.orientation.symmetry): "
        "identity, C2(axis), D2, Cinf(axis), Cinf+flip(axis), SO3",
        "status": "accepted (pose given) or the decision that excluded the video (skip, filter, ...; no pose)",
        "check": "the dataset camera (cam_from_world) of one frame, as this export saw it; apply_sidecar refuses a "
        "sequence whose camera differs (another dataset release)",
    }


def _jsonable(value):
    """A loader option as JSON: config dataclasses as their fields, anything else JSON can hold as is."""
    import dataclasses

    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {"type": type(value).__name__, **{k: _jsonable(v) for k, v in dataclasses.asdict(value).items()}}
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise InputError(f"sidecar: loader option of type {type(value).__name__} cannot be recorded as JSON")


class SidecarWriter:
    """Streams `{"format", "schema_version", "dataset", "conventions", "sequences": {id: entry, ...}}`."""

    def __init__(self, path: Path, dataset, fmt: str, load_options: Mapping):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        head = {
            "format": SIDECAR_FORMAT,
            "schema_version": SIDECAR_SCHEMA_VERSION,
            "dataset": {
                "name": dataset.name,
                "version": dataset.version,
                "format": fmt,
                "units": dataset.units,
                "up": None if dataset.up is None else list(dataset.up),
                "load_options": {k: _jsonable(v) for k, v in dict(load_options).items()},
            },
            "conventions": conventions(dataset, fmt),
        }
        self._f = open(self.path, "w", encoding="utf-8")
        self._f.write(json.dumps(head, indent=1)[:-2] + ',\n "sequences": {')
        self._first = True
        self.n = 0

    def add(self, video_id: str, entry: dict) -> None:
        self._f.write(("\n  " if self._first else ",\n  ") + json.dumps(video_id) + ": " + json.dumps(entry))
        self._first = False
        self.n += 1

    def close(self) -> None:
        self._f.write("\n }\n}\n")
        self._f.close()


def accepted_entry(video, group: str | None, rule: str | None, super_category: str, up) -> dict:
    """The sidecar entry of an accepted `ExportVideo`."""
    entry = {
        "category": video.category,
        "super_category": super_category,
        "status": "accepted",
        "iteration": video.iteration,
        "accepted_by": video.accepted_by,
        "reason": video.reason,
        "reference": video.reference,
        "confidence": video.confidence,
        "symmetry": group,
        "rule": rule,
        "world_from_obj": None,
        "extent": None,
        "scale": None,
        "up_in_obj": None,
        "check": None,
    }
    D = video.data_world_from_world
    if D is None:
        return entry
    T = D @ video.world_from_obj  # data_from_obj, scale s
    entry["world_from_obj"] = {"R": T.R.tolist(), "t": T.t.tolist()}
    entry["extent"] = (video.extent * T.scale).tolist()
    entry["scale"] = float(D.scale)
    if up is not None:
        entry["up_in_obj"] = (T.R.T @ np.asarray(up, float)).tolist()
    cam = video.cameras[0]
    # the dataset camera in dataset units: X_cam_data = s * X_cam, X_world = D^-1 X_data
    C = Similarity(scale=D.scale) @ cam.cam_from_world.renamed(dst="", src="") @ D.inverse().renamed(dst="", src="")
    entry["check"] = {"frame_number": int(video.frame_numbers[0]), "R": C.R.tolist(), "t": C.t.tolist()}
    return entry


def decided_entry(decision) -> dict:
    """The entry of a video that was decided but not accepted (no pose)."""
    return {
        "category": decision.category,
        "status": decision.decision,
        "iteration": int(decision.iteration),
        "reason": decision.reason,
        "decided_by": decision.who,
        "world_from_obj": None,
        "extent": None,
    }


@dataclass(frozen=True)
class Sidecar:
    """A loaded sidecar: `dataset` block, `conventions`, `sequences` (video id -> entry), its path."""

    dataset: dict
    conventions: dict
    sequences: dict
    path: Path

    def entry(self, video_id: str) -> dict:
        if video_id not in self.sequences:
            raise InputError(f"{self.path}: no sequence {video_id!r} ({len(self.sequences)} sequences)")
        return self.sequences[video_id]


def load_sidecar(path: str | Path) -> Sidecar:
    """Read a sidecar file (InputError naming the file and field if it is not one)."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{path}: sidecar file not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: not a readable JSON file ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != SIDECAR_FORMAT:
        raise InputError(f"{path}: not an every9d sidecar (expected format {SIDECAR_FORMAT!r})")
    if doc.get("schema_version") != SIDECAR_SCHEMA_VERSION:
        raise InputError(
            f"{path}: schema_version {doc.get('schema_version')!r}, this every9d reads {SIDECAR_SCHEMA_VERSION}"
        )
    for key in ("dataset", "conventions", "sequences"):
        if not isinstance(doc.get(key), dict):
            raise InputError(f"{path}: field {key!r} must be an object")
    return Sidecar(doc["dataset"], doc["conventions"], doc["sequences"], path)


def apply_sidecar(seq: Sequence, sidecar: Sidecar | str | Path, version: str | None = None) -> Sequence:
    """A copy of `seq` (loaded with every9d's loaders) whose `gt` is the sidecar's canonical pose.

    Raises InputError when the sidecar is for another dataset format or `version`, when it has no pose
    for the sequence (not accepted, or its world is unknown), or when the sequence's camera of the
    check frame differs from the one the sidecar was made with (another release of the dataset).
    """
    sc = sidecar if isinstance(sidecar, Sidecar) else load_sidecar(sidecar)
    ds = sc.dataset
    fmt = seq.meta.get("format")
    if fmt is not None and ds.get("format") != fmt:
        raise InputError(f"{sc.path}: made for dataset format {ds.get('format')!r}, sequence {seq.video_id} is {fmt!r}")
    if version is not None and str(version) != str(ds.get("version")):
        raise InputError(f"{sc.path}: made for {ds.get('name')} version {ds.get('version')!r}, not {version!r}")
    e = sc.entry(seq.video_id)
    if e.get("status") != "accepted":
        raise InputError(
            f"{sc.path}: sequence {seq.video_id} has no pose (status {e.get('status')!r}: {e.get('reason')})"
        )
    if e.get("world_from_obj") is None:
        raise InputError(
            f"{sc.path}: sequence {seq.video_id} was accepted but its pose in the dataset's world is unknown"
        )
    try:
        world_from_obj = Similarity(
            R=np.asarray(e["world_from_obj"]["R"]), t=np.asarray(e["world_from_obj"]["t"]), dst="world", src="obj"
        )
        extent = np.asarray(e["extent"], dtype=np.float64).reshape(3)
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"{sc.path}: sequence {seq.video_id}: malformed pose ({exc})") from None
    check = e.get("check")
    if check is not None and seq.cameras is not None:
        _check_camera(seq, check, world_from_obj, sc.path)
    meta = dict(seq.meta)
    meta["every9d_sidecar"] = {
        k: e.get(k)
        for k in (
            "category",
            "status",
            "iteration",
            "reference",
            "confidence",
            "symmetry",
            "rule",
            "scale",
            "accepted_by",
        )
    }
    return replace(seq, gt=GroundTruth(world_from_obj, extent), meta=meta)


def _check_camera(seq: Sequence, check: dict, world_from_obj: Similarity, where: Path) -> None:
    f = int(check["frame_number"])
    hits = np.flatnonzero(seq.frame_numbers == f)
    if hits.size == 0:
        raise InputError(
            f"{where}: sequence {seq.video_id} has no frame {f} (the sidecar's check frame): "
            "another release of the dataset?"
        )
    assert seq.cameras is not None  # the loaders of the sidecar formats always give cameras
    cam = seq.cameras[int(hits[0])]
    R_ref, t_ref = np.asarray(check["R"], float), np.asarray(check["t"], float)
    angle = float(geodesic_angle(cam.R, R_ref))
    c_ref = -R_ref.T @ t_ref
    scale = max(float(np.linalg.norm(world_from_obj.t - c_ref)), 1e-12)
    dist = float(np.linalg.norm(cam.center - c_ref)) / scale
    if angle > CHECK_ANGLE or dist > CHECK_DISTANCE:
        raise InputError(
            f"{where}: sequence {seq.video_id} frame {f}: its camera differs from the one this sidecar was made with "
            f"({np.degrees(angle):.3f} deg, {dist:.2%} of the object distance): another release of the dataset?"
        )
