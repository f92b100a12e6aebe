"""ImageNet3D / PASCAL3D+ viewpoints (azimuth, elevation, theta; radians) <-> rotation matrices.

    R = Rz(theta) @ Rx(elevation - pi/2) @ Rz(-azimuth)

These datasets' object frames are per-category CAD frames, not every9d's LEFT/BACK/TOP frame, so
compare rotations from them in their own frame (both sides converted with these functions).
"""

from __future__ import annotations

import numpy as np


def _rz(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def _rx(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def rotation_from_viewpoint(azimuth, elevation, theta) -> np.ndarray:
    """(...,) angles -> (..., 3, 3) rotations."""
    a, e, t = (np.asarray(v, dtype=np.float64) for v in (azimuth, elevation, theta))
    return _rz(t) @ _rx(e - np.pi / 2) @ _rz(-a)


def viewpoint_from_rotation(R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of `rotation_from_viewpoint` for elevation in [-pi/2, pi/2]: (azimuth, elevation, theta).

    Z-X-Z Euler angles with the middle angle beta = elevation - pi/2 in [-pi, 0]; at the poles
    (beta = 0 or -pi) azimuth and theta are not separable and azimuth is set to 0.
    """
    R = np.asarray(R, dtype=np.float64)
    beta = -np.arccos(np.clip(R[..., 2, 2], -1.0, 1.0))
    sb = np.sin(beta)
    pole = np.abs(sb) < 1e-9
    safe = np.where(pole, -1.0, sb)
    alpha = np.where(
        pole, np.arctan2(R[..., 1, 0], R[..., 0, 0]), np.arctan2(R[..., 0, 2] / safe, -R[..., 1, 2] / safe)
    )
    gamma = np.where(pole, 0.0, np.arctan2(R[..., 2, 0] / safe, R[..., 2, 1] / safe))
    # At beta = -pi, Rz(a) Rx(-pi) Rz(g) depends on a - g; with g = 0 recover a from the matrix.
    alpha = np.where(pole & (R[..., 2, 2] < 0), np.arctan2(R[..., 1, 0], R[..., 0, 0]), alpha)
    return -gamma, beta + np.pi / 2, alpha


# ---- poses in every9d's convention, and the benchmarks' annotation files ----------------------------
#
# The matrix above maps CAD coordinates into PASCAL3D+'s camera frame: the camera sits at
#   C = d (cos(el) sin(az), -cos(el) cos(az), sin(el))
# looking at the CAD origin with +x right, +y up and +z towards the viewer (OpenGL-like; the object is
# at z = -d), then turned by theta about the optical axis. Hence:
#   cam_from_cad (OpenCV) = diag(1, -1, -1) @ rotation_from_viewpoint(az, el, theta),
# and the object centre is at (0, 0, d) on the optical axis, projecting to the principal point.
# The CAD frames put the object's front towards -y (azimuth 0 looks at the front), its top at +z, so
# the object's own left (the viewer's right, seen from the front) is +x: the CAD axes are LEFT, BACK,
# TOP. That holds per category as far as the category's "front" is the rules' opposite of BACK
# (chair, car, sofa, monitor: yes); `--axes` style overrides are not needed for the paper's classes.
CV_FROM_PASCAL_CAMERA = np.diag([1.0, -1.0, -1.0])

# PASCAL3D+'s 12 classes in the rules' spelling (the 200 ImageNet3D classes mostly match by name).
PASCAL3D_CATEGORIES = {
    "aeroplane": "airplane",
    "bicycle": "bicycle",
    "boat": "boat",
    "bottle": "bottle",
    "bus": "bus (vehicle)",
    "car": "car (automobile)",
    "chair": "chair",
    "diningtable": "dining table",
    "motorbike": "motorcycle",
    "sofa": "sofa",
    "train": "train (railroad vehicle)",
    "tvmonitor": "television set",
}


def cam_from_obj(azimuth, elevation, theta) -> np.ndarray:
    """every9d cam_from_obj rotation(s) (OpenCV camera, LEFT/BACK/TOP = CAD x, y, z) from radians."""
    return CV_FROM_PASCAL_CAMERA @ rotation_from_viewpoint(azimuth, elevation, theta)


def viewpoint_from_cam_from_obj(R) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of `cam_from_obj`: (azimuth, elevation, theta) in radians."""
    return viewpoint_from_rotation(CV_FROM_PASCAL_CAMERA @ np.asarray(R, dtype=np.float64))


def _record(image_id: str, category: str, az: float, el: float, th: float) -> dict:
    return {"image_id": image_id, "category": category, "R": cam_from_obj(az, el, th).tolist()}


def read_imagenet3d(root, split: str | None = None, categories=None, category_map: dict | None = None):
    """ImageNet3D annotations -> rotation-only evaluator records (`formats.records.Conversion`).

    Layout (github.com/wufeim/imagenet3d): `annotations/<category>/<image>.npz` whose "annotations" entry
    is a list of per-object dicts with azimuth, elevation, theta (radians), distance, object_status, ...;
    `lists/<category>_imagenet_<split>.txt` names a split's images. The per-object .npz files of its
    preprocessing script (scalar azimuth/elevation/theta, named `<image>_<obj:02d>`) are read too.
    Objects marked `status_bad` or with distance <= 0 are skipped, as its preprocessing does. Image ids
    are `<image>_<obj:02d>`. The .npz object arrays are pickles: convert only files you trust.
    """
    from pathlib import Path

    from every9d.errors import InputError
    from every9d.formats.conversion import Conversion, rule_category

    root = Path(root)
    ann = root / "annotations"
    if not ann.is_dir():
        raise InputError(f"{root}: no annotations/ folder (expected an ImageNet3D root)")
    conv = Conversion()
    cats = sorted(p.name for p in ann.iterdir() if p.is_dir()) if categories is None else list(categories)
    lists_found = 0
    for cate in cats:
        names = None
        if split is not None:
            lst = root / "lists" / f"{cate}_imagenet_{split}.txt"
            if not lst.exists():
                conv.skipped[f"categories without lists/<category>_imagenet_{split}.txt"] += 1
                continue
            lists_found += 1
            names = [n for n in lst.read_text().split() if n]
        files = [ann / cate / f"{n}.npz" for n in names] if names is not None else sorted((ann / cate).glob("*.npz"))
        category = rule_category(cate, category_map or {}, PASCAL3D_CATEGORIES)
        for path in files:
            try:
                data = dict(np.load(path, allow_pickle=True))
            except (OSError, ValueError) as exc:
                raise InputError(f"{path}: cannot read ImageNet3D annotation ({exc})") from None
            objects = (
                [(path.stem, data)]
                if "annotations" not in data
                else [(f"{path.stem}_{i:02d}", o) for i, o in enumerate(data["annotations"])]
            )
            for image_id, obj in objects:
                if obj.get("object_status", "") == "status_bad" or float(obj.get("distance", 1.0)) <= 0:
                    conv.skipped["bad status or no distance"] += 1
                    continue
                if category is None:
                    conv.unmapped[cate] += 1
                    continue
                try:
                    az, el, th = (float(obj[k]) for k in ("azimuth", "elevation", "theta"))
                except (KeyError, TypeError, ValueError):
                    raise InputError(f"{path}: object {image_id}: expected azimuth, elevation, theta numbers") from None
                conv.records.append(_record(image_id, category, az, el, th))
    if split is not None and not lists_found:
        raise InputError(f"{root / 'lists'}: no split list for {split!r} (expected <category>_imagenet_{split}.txt)")
    return conv


def _mat_field(obj, name):
    value = getattr(obj, name, None)
    if value is None or (isinstance(value, np.ndarray) and value.size == 0):
        return None
    return value


def read_pascal3d(root, subsets=("pascal", "imagenet"), categories=None, category_map: dict | None = None):
    """PASCAL3D+ annotations -> rotation-only evaluator records.

    Layout: `Annotations/<class>_<subset>/<image>.mat`, each with a `record` struct whose `objects`
    carry `class` and `viewpoint` (azimuth, elevation, theta in DEGREES, distance, focal, px, py, ...).
    Objects without a viewpoint or with distance 0 (only the coarse azimuth was annotated) are skipped.
    Image ids are `<image>_<obj:02d>` (0-based object index, as ImageNet3D's).
    """
    from pathlib import Path

    import scipy.io

    from every9d.errors import InputError
    from every9d.formats.conversion import Conversion, rule_category

    root = Path(root)
    ann = root / "Annotations"
    if not ann.is_dir():
        raise InputError(f"{root}: no Annotations/ folder (expected a PASCAL3D+ root)")
    conv = Conversion()
    for folder in sorted(p for p in ann.iterdir() if p.is_dir()):
        cls, _, subset = folder.name.rpartition("_")
        if subset not in subsets or (categories is not None and cls not in categories):
            continue
        category = rule_category(cls, category_map or {}, PASCAL3D_CATEGORIES)
        for path in sorted(folder.glob("*.mat")):
            try:
                record = scipy.io.loadmat(path, squeeze_me=True, struct_as_record=False)["record"]
            except (OSError, ValueError, KeyError) as exc:
                raise InputError(f"{path}: cannot read a PASCAL3D+ record ({exc})") from None
            objects = np.atleast_1d(getattr(record, "objects", np.array([])))
            for i, obj in enumerate(objects):
                if str(_mat_field(obj, "class") or cls) != cls:
                    conv.skipped["object of another class"] += 1
                    continue
                vp = _mat_field(obj, "viewpoint")
                if vp is None or _mat_field(vp, "distance") is None or float(vp.distance) == 0:
                    conv.skipped["no fine viewpoint"] += 1
                    continue
                if category is None:
                    conv.unmapped[cls] += 1
                    continue
                az, el, th = (np.radians(float(getattr(vp, k))) for k in ("azimuth", "elevation", "theta"))
                conv.records.append(_record(f"{path.stem}_{i:02d}", category, az, el, th))
    return conv
