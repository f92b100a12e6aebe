"""Orient Anything v1/v2 outputs (azimuth, polar, in-plane rotation) -> every9d predictions.

Orient Anything predicts, in degrees, the camera's azimuth and polar (elevation) angle around the
object and the in-plane rotation (v1: `get_3angle` returns [azimuth in [0, 360), polar in [-90, 90),
rotation, confidence]; v2's `inf_single_batch` gives ref_az_pred, ref_el_pred, ref_ro_pred). Both use
the rotation of v2's `azi_ele_rot_to_Obj_Rmatrix_batch` (github.com/SpatialVision/Orient-Anything-V2,
utils/app_utils.py): object -> camera
    R_oa = Rx(rotation) @ Ry(polar) @ Rz(-azimuth)
in Orient Anything's frames, where at (0, 0, 0) the object's front faces the camera:
- its object frame: +x front, +y the object's left, +z up;
- its camera frame: +x towards the viewer, +y image right, +z image up.
Hence in every9d's conventions (LEFT = +y_oa, BACK = -x_oa, TOP = +z_oa; OpenCV camera x = +y_oa,
y = -z_oa, z = -x_oa):
    cam_from_obj = CV_FROM_OA_CAMERA @ R_oa @ OA_FROM_OBJ.
Orient Anything gives no translation or size: the predictions are rotation-only records.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from every9d.errors import InputError
from every9d.formats.conversion import Conversion, rule_category

CV_FROM_OA_CAMERA = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]])
OA_FROM_OBJ = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # columns: LEFT, BACK, TOP in OA axes
POLAR_KEYS = ("polar", "elevation")


def _rot(axis: int, angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    o = np.ones_like(angle)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    M = np.zeros(angle.shape + (3, 3))
    M[..., axis, axis] = o
    M[..., i, i], M[..., i, j], M[..., j, i], M[..., j, j] = c, -s, s, c
    return M


def rotation_oa(azimuth_deg, polar_deg, rotation_deg) -> np.ndarray:
    """Orient Anything's object -> camera rotation in its own frames (see the module docstring)."""
    a, p, r = (np.radians(np.asarray(v, dtype=np.float64)) for v in (azimuth_deg, polar_deg, rotation_deg))
    return _rot(0, r) @ _rot(1, p) @ _rot(2, -a)


def cam_from_obj(azimuth_deg, polar_deg, rotation_deg) -> np.ndarray:
    """every9d cam_from_obj (OpenCV camera, LEFT/BACK/TOP) of Orient Anything angles in degrees."""
    return CV_FROM_OA_CAMERA @ rotation_oa(azimuth_deg, polar_deg, rotation_deg) @ OA_FROM_OBJ


def angles_from_cam_from_obj(R) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of `cam_from_obj`: (azimuth in [0, 360), polar in [-90, 90], rotation in (-180, 180]) degrees."""
    R_oa = CV_FROM_OA_CAMERA.T @ np.asarray(R, dtype=np.float64) @ OA_FROM_OBJ.T
    v = np.swapaxes(R_oa, -1, -2)[..., :, 0]  # the direction towards the camera in object coordinates
    polar = np.degrees(np.arcsin(np.clip(v[..., 2], -1.0, 1.0)))
    azimuth = np.degrees(np.arctan2(v[..., 1], v[..., 0])) % 360.0
    # R_oa = Rx(r) M with M = Ry(p) Rz(-a): the rotation about x is what is left of R_oa M^T
    rest = R_oa @ np.swapaxes(rotation_oa(azimuth, polar, np.zeros_like(polar)), -1, -2)
    rotation = np.degrees(np.arctan2(rest[..., 2, 1], rest[..., 1, 1]))
    return azimuth, polar, rotation


def _rows(path: Path) -> list[dict]:
    text = path.read_text()
    if path.suffix.lower() == ".csv":
        return list(csv.DictReader(text.splitlines()))
    if path.suffix.lower() == ".json":
        data = json.loads(text)
        if isinstance(data, dict):  # {image_id: {...}}
            return [{"image_id": k, **v} for k, v in data.items()]
        return list(data)
    return [json.loads(line) for line in text.splitlines() if line.strip()]


def read_predictions(path, category: str | None = None, category_map: dict | None = None) -> Conversion:
    """Orient Anything outputs -> rotation-only prediction records.

    Input: .jsonl (one object per line), .json (a list, or {image_id: {...}}) or .csv with image_id,
    category (or the `category` argument for all rows), azimuth, polar (or elevation), rotation, in
    degrees; other fields (confidence, alpha) are ignored.
    """
    path = Path(path)
    try:
        rows = _rows(path)
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read Orient Anything outputs ({exc})") from None
    conv = Conversion()
    for i, row in enumerate(rows):
        where = f"{path}: row {i + 1}"
        if not isinstance(row, dict):
            raise InputError(f"{where}: expected an object with image_id, azimuth, polar, rotation")
        name = row.get("category", category)
        if "image_id" not in row or name is None:
            raise InputError(f"{where}: needs image_id and category (or pass the category for all rows)")
        polar_key = next((k for k in POLAR_KEYS if k in row), None)
        try:
            az, po, ro = float(row["azimuth"]), float(row[polar_key]), float(row["rotation"])
        except (KeyError, TypeError, ValueError):
            raise InputError(
                f"{where}: azimuth, polar (or elevation) and rotation must be numbers in degrees"
            ) from None
        cat = rule_category(str(name), category_map or {}, {})
        if cat is None:
            conv.unmapped[str(name)] += 1
            continue
        conv.records.append({"image_id": str(row["image_id"]), "category": cat, "R": cam_from_obj(az, po, ro).tolist()})
    return conv
