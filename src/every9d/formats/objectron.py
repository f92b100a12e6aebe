"""Objectron boxes <-> every9d.

Objectron annotates 9 keypoints: the centre, then 8 corners whose signs along the box's own
(x, y, z) axes are 1(-,-,-), 2(-,-,+), 3(-,+,-), 4(-,+,+), 5(+,-,-), 6(+,-,+), 7(+,+,-), 8(+,+,+);
its +y is the box top and +z its front. In every9d's object frame (LEFT, BACK, TOP) that is
y_o = TOP, z_o = front = -BACK and, right-handed, x_o = y_o x z_o = LEFT.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

import numpy as np

from every9d.geometry.box import CORNER_SIGNS

# p_objectron = OBJECTRON_FROM_EVERY9D @ p_every9d (rows: x_o = LEFT, y_o = TOP, z_o = -BACK).
OBJECTRON_FROM_EVERY9D = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])

# Signs of Objectron corners 1..8 in Objectron's own axes.
OBJECTRON_CORNER_SIGNS = np.array(
    [[-1, -1, -1], [-1, -1, 1], [-1, 1, -1], [-1, 1, 1], [1, -1, -1], [1, -1, 1], [1, 1, -1], [1, 1, 1]],
    dtype=np.float64,
)


def _every9d_index(signs_every9d: np.ndarray) -> int:
    return int(np.flatnonzero(np.all(CORNER_SIGNS == signs_every9d, axis=1))[0])


# OBJECTRON_TO_EVERY9D_CORNER[k] = every9d corner index of Objectron corner k+1.
OBJECTRON_TO_EVERY9D_CORNER = np.array([_every9d_index(OBJECTRON_FROM_EVERY9D.T @ s) for s in OBJECTRON_CORNER_SIGNS])


def rotation_from_objectron(R_cam_from_objectron: np.ndarray) -> np.ndarray:
    """Objectron's box rotation (columns = its x, y, z axes) -> every9d cam_from_obj rotation."""
    return np.asarray(R_cam_from_objectron, dtype=np.float64) @ OBJECTRON_FROM_EVERY9D


def rotation_to_objectron(R_cam_from_obj: np.ndarray) -> np.ndarray:
    return np.asarray(R_cam_from_obj, dtype=np.float64) @ OBJECTRON_FROM_EVERY9D.T


def extent_from_objectron(scale_xyz) -> np.ndarray:
    """Objectron's (x, y, z) = (LEFT, TOP, front) sizes -> every9d (left, back, top)."""
    sx, sy, sz = np.asarray(scale_xyz, dtype=np.float64)
    return np.array([sx, sz, sy])


def keypoints_to_corners(keypoints_9: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Objectron's (9, D) keypoints (centre first) -> (centre (D,), every9d-ordered corners (8, D))."""
    kp = np.asarray(keypoints_9)
    corners = np.empty_like(kp[1:])
    corners[OBJECTRON_TO_EVERY9D_CORNER] = kp[1:]
    return kp[0], corners


def corners_to_keypoints(center: np.ndarray, corners_every9d: np.ndarray) -> np.ndarray:
    """Inverse of `keypoints_to_corners`: (9, D) Objectron keypoints."""
    c = np.asarray(corners_every9d)
    return np.concatenate([np.asarray(center)[None], c[OBJECTRON_TO_EVERY9D_CORNER]], axis=0)


# ---- Objectron annotation files (.pbdata) -> every9d poses ------------------------------------------
#
# Per-frame keypoints (`FrameAnnotation.annotations[k].keypoints[i].point_3d`) are in the ARKit
# camera frame of the frame: +x right, +y up, +z towards the viewer (objects have z < 0, which is what
# Objectron's evaluation checks), in metres. The camera frame belongs to the landscape sensor; the
# dataset's frames are portrait, where (Objectron's geometry tutorial, `project_points`) the pixel
# column grows with the sensor's +y and the row with its +x. OpenCV cameras:
CV_FROM_ARKIT = np.diag([1.0, -1.0, -1.0])  # the landscape sensor image
CV_PORTRAIT_FROM_ARKIT = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # the portrait frames
ORIENTATIONS = ("auto", "portrait", "landscape")
MIN_VISIBILITY = 0.1  # Objectron's evaluation ignores annotations at or below this visibility

OBJECTRON_CATEGORIES = {
    "bike": "bicycle",
    "book": "book",
    "bottle": "bottle",
    "camera": "camera",
    "cereal_box": "box",
    "chair": "chair",
    "cup": "cup",
    "laptop": "laptop computer",
    "shoe": "shoe",
}


def box_from_keypoints(keypoints_9) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Objectron's 9 keypoints (centre, corners 1..8) -> (R cam_from_box with columns = its x, y, z axes,
    centre, scale (3,) full sizes). The axes are least-squares edge directions, re-orthonormalised."""
    from every9d.errors import InputError
    from every9d.geometry.rotations import project_to_rotation

    kp = np.asarray(keypoints_9, dtype=np.float64)
    if kp.shape != (9, 3) or not np.all(np.isfinite(kp)):
        raise InputError(f"Objectron box: expected 9 finite 3D keypoints, got shape {kp.shape}")
    edges = (OBJECTRON_CORNER_SIGNS.T @ kp[1:]) / 4.0  # row a: mean(+a corners) - mean(-a corners)
    scale = np.linalg.norm(edges, axis=1)
    if np.any(scale <= 0) or np.linalg.det(edges.T) <= 0:
        raise InputError("Objectron box: the 8 corners do not form a right-handed box in Objectron's order")
    return project_to_rotation((edges / scale[:, None]).T), kp[0], scale


def pose_from_keypoints(keypoints_9, orientation: str = "portrait") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """every9d (R cam_from_obj, t, extent) in the OpenCV camera of the portrait frames or landscape sensor."""
    C = CV_PORTRAIT_FROM_ARKIT if orientation == "portrait" else CV_FROM_ARKIT
    R_box, centre, scale = box_from_keypoints(keypoints_9)
    return C @ rotation_from_objectron(R_box), C @ centre, extent_from_objectron(scale)


def detect_orientation(points_3d: np.ndarray, points_2d: np.ndarray) -> str:
    """Which image the normalised 2D keypoints belong to: "portrait" or "landscape", from how u and v
    follow the camera-frame directions (portrait: u with +y, v with +x; landscape: u with +x, v with -y)."""
    p3, p2 = np.asarray(points_3d, float), np.asarray(points_2d, float)
    n = p3[:, :2] / -p3[:, 2:3]
    corr = lambda a, b: float(np.corrcoef(a, b)[0, 1]) if np.std(a) > 0 and np.std(b) > 0 else 0.0  # noqa: E731
    portrait = corr(p2[:, 0], n[:, 1]) + corr(p2[:, 1], n[:, 0])
    landscape = corr(p2[:, 0], n[:, 0]) - corr(p2[:, 1], n[:, 1])
    return "portrait" if portrait >= landscape else "landscape"


@lru_cache(maxsize=1)
def _schema():
    """Message classes for the parts of Objectron's annotation_data.proto / object.proto /
    a_r_capture_metadata.proto that the conversion reads (field numbers as in those files)."""
    from every9d.errors import require

    require("google.protobuf", "io", "reading Objectron annotation files")
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    F = descriptor_pb2.FieldDescriptorProto
    fdp = descriptor_pb2.FileDescriptorProto(
        name="every9d_objectron_subset.proto", package="every9d.objectron", syntax="proto3"
    )
    types = {"f": F.TYPE_FLOAT, "d": F.TYPE_DOUBLE, "i": F.TYPE_INT32, "s": F.TYPE_STRING, "b": F.TYPE_BOOL}

    def message(name, *fields):
        m = fdp.message_type.add(name=name)
        for fname, number, kind, repeated in fields:
            f = m.field.add(name=fname, number=number, label=F.LABEL_REPEATED if repeated else F.LABEL_OPTIONAL)
            if kind in types:
                f.type = types[kind]
            else:
                f.type, f.type_name = F.TYPE_MESSAGE, f".every9d.objectron.{kind}"

    message("Point3D", ("x", 1, "f", 0), ("y", 2, "f", 0), ("z", 3, "f", 0))
    message("NormalizedPoint2D", ("x", 1, "f", 0), ("y", 2, "f", 0), ("depth", 3, "f", 0))
    message(
        "AnnotatedKeyPoint", ("id", 1, "i", 0), ("point_3d", 2, "Point3D", 0), ("point_2d", 3, "NormalizedPoint2D", 0)
    )
    message(
        "ObjectAnnotation",
        ("object_id", 1, "i", 0),
        ("keypoints", 2, "AnnotatedKeyPoint", 1),
        ("visibility", 3, "f", 0),
    )
    message(
        "ARCamera",
        ("transform", 3, "f", 1),
        ("image_resolution_width", 5, "i", 0),
        ("image_resolution_height", 6, "i", 0),
        ("intrinsics", 7, "f", 1),
        ("projection_matrix", 8, "f", 1),
        ("view_matrix", 9, "f", 1),
    )
    message(
        "FrameAnnotation",
        ("frame_id", 1, "i", 0),
        ("annotations", 2, "ObjectAnnotation", 1),
        ("camera", 3, "ARCamera", 0),
        ("timestamp", 4, "d", 0),
    )
    message(
        "KeyPoint",
        ("x", 1, "f", 0),
        ("y", 2, "f", 0),
        ("z", 3, "f", 0),
        ("confidence_radius", 4, "f", 0),
        ("name", 5, "s", 0),
        ("hidden", 6, "b", 0),
    )
    message(
        "Object",
        ("id", 1, "i", 0),
        ("category", 2, "s", 0),
        ("type", 3, "i", 0),
        ("rotation", 4, "f", 1),
        ("translation", 5, "f", 1),
        ("scale", 6, "f", 1),
        ("keypoints", 7, "KeyPoint", 1),
        ("method", 8, "i", 0),
    )
    message("Sequence", ("objects", 1, "Object", 1), ("frame_annotations", 2, "FrameAnnotation", 1))
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fdp)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("every9d.objectron.Sequence"))


def read_sequence(path) -> Any:
    """Parse one Objectron annotation file (`annotations/<class>/<batch>/<n>.pbdata`, a `Sequence`)."""
    from pathlib import Path

    from google.protobuf.message import DecodeError

    from every9d.errors import InputError

    path = Path(path)
    seq = _schema()()
    try:
        seq.ParseFromString(path.read_bytes())
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror or exc})") from None
    except DecodeError as exc:
        raise InputError(f"{path}: not an Objectron annotation Sequence protobuf ({exc})") from None
    return seq


def read_objectron(
    paths,
    root=None,
    orientation: str = "auto",
    category_map: dict | None = None,
    min_visibility: float = MIN_VISIBILITY,
):
    """Objectron .pbdata annotation files (or folders of them) -> evaluator records with boxes (metres).

    Video ids are the paths relative to `root` (default: each given folder) without `.pbdata`, e.g.
    `chair/batch-24/33`; image ids `<video id>/<frame_id>` (`#<object_id>` appended when a frame has
    several objects). `orientation` picks the camera of the portrait frames or of the landscape
    sensor ("auto": decided per file from the 2D keypoints). Annotations with visibility <=
    `min_visibility` or a centre behind the camera are skipped, as Objectron's evaluation does.
    """
    from pathlib import Path

    from every9d.errors import InputError
    from every9d.formats.conversion import Conversion, rule_category

    if orientation not in ORIENTATIONS:
        raise InputError(f"orientation {orientation!r}: expected one of {ORIENTATIONS}")
    files = []
    for p in [Path(p) for p in ([paths] if isinstance(paths, (str, Path)) else paths)]:
        if p.is_dir():
            files += [(f, Path(root) if root else p) for f in sorted(p.rglob("*.pbdata"))]
        elif p.exists():
            files.append((p, Path(root) if root else p.parent))
        else:
            raise InputError(f"{p}: no such file or folder")
    conv = Conversion()
    for path, base in files:
        seq = read_sequence(path)
        try:
            video_id = str(path.with_suffix("").relative_to(base))
        except ValueError:
            video_id = path.stem
        cats = {o.id: o.category for o in seq.objects}
        frames = [(fa.frame_id, a) for fa in seq.frame_annotations for a in fa.annotations]
        orient = orientation
        if orient == "auto":
            p3 = [(k.point_3d.x, k.point_3d.y, k.point_3d.z) for _, a in frames for k in a.keypoints]
            p2 = [(k.point_2d.x, k.point_2d.y) for _, a in frames for k in a.keypoints]
            orient = detect_orientation(np.array(p3), np.array(p2)) if len(p3) >= 9 and np.ptp(p2) > 0 else "portrait"
        per_frame: dict[int, int] = {}
        for fid, _ in frames:
            per_frame[fid] = per_frame.get(fid, 0) + 1
        for fid, a in frames:
            name = cats.get(a.object_id)
            if name is None:
                raise InputError(
                    f"{path}: frame {fid}: annotation of object {a.object_id}, not among the sequence's objects"
                )
            category = rule_category(name, category_map or {}, OBJECTRON_CATEGORIES)
            if category is None:
                conv.unmapped[name] += 1
                continue
            if len(a.keypoints) != 9:
                conv.skipped["not a 9-keypoint box"] += 1
                continue
            kp = np.array([(k.point_3d.x, k.point_3d.y, k.point_3d.z) for k in a.keypoints])
            if a.visibility <= min_visibility or kp[0, 2] >= 0:
                conv.skipped["not visible or behind the camera"] += 1
                continue
            try:
                R, t, e = pose_from_keypoints(kp, orient)
            except InputError as exc:
                raise InputError(f"{path}: frame {fid}: {exc}") from None
            suffix = f"#{a.object_id}" if per_frame[fid] > 1 else ""
            conv.records.append(
                {
                    "image_id": f"{video_id}/{fid}{suffix}",
                    "category": category,
                    "R": R.tolist(),
                    "t": t.tolist(),
                    "extent": e.tolist(),
                }
            )
    return conv
