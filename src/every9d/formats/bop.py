"""BOP-layout datasets (HANDAL) -> evaluator ground truth.

BOP's files (github.com/thodan/bop_toolkit, docs/bop_datasets_format.md), per scene folder
`<split>/<scene_id:06d>/`:
- `scene_gt.json`: {im_id: [{"obj_id", "cam_R_m2c" (9 numbers, row-major 3x3), "cam_t_m2c" (3, mm)}]},
  mapping model coordinates to the OpenCV camera: X_cam = R X_model + t;
- `scene_camera.json`: {im_id: {"cam_K" (9, row-major), "depth_scale", ...}};
- `models/models_info.json` (dataset root): {obj_id: {"min_x", "min_y", "min_z", "size_x", "size_y",
  "size_z", "diameter", ...}} in mm, the model's axis-aligned box.
HANDAL (github.com/NVlabs/HANDAL) ships one BOP dataset per category, `handal_dataset_<category>/`
(models/, train/, test/), with NeRF depth and the image size in the info files.

The every9d pose of an object: R = cam_R_m2c @ model_from_obj, where `obj_from_model` is a per-category
signed permutation giving the LEFT/BACK/TOP axes in the model's axes (`axes`; identity by default,
i.e. the model's x, y, z are taken as LEFT, BACK, TOP: a HANDAL user should give the category's map);
t = the model box's centre in the camera, extent = the model box's sizes along LEFT/BACK/TOP. Units
become metres.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from every9d.errors import InputError
from every9d.formats.conversion import Conversion, rule_category

MM = 1e-3

# HANDAL's 17 category folders in the rules' spelling (chosen here: ratchets are socket wrenches, a whisk
# and the "utensils" are cooking utensils, "pots_pans" are pans for cooking).
HANDAL_CATEGORIES = {
    "hammers": "hammer",
    "fixed_joint_pliers": "pliers",
    "slip_joint_pliers": "pliers",
    "locking_pliers": "pliers",
    "power_drills": "drill",
    "ratchets": "wrench",
    "screwdrivers": "screwdriver",
    "adjustable_wrenches": "wrench",
    "combinational_wrenches": "wrench",
    "ladles": "ladle",
    "measuring_cups": "measuring cup",
    "mugs": "mug",
    "pots_pans": "pan (for cooking)",
    "spatulas": "spatula",
    "strainers": "strainer",
    "utensils": "cooking utensil",
    "whisks": "cooking utensil",
}


def _json(path: Path):
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(
            f"{path}: not found (expected a BOP dataset: models/models_info.json, <split>/<scene>/scene_gt.json)"
        ) from None
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: cannot read JSON ({exc})") from None


def _matrix(values, shape, what: str) -> np.ndarray:
    try:
        a = np.asarray(values, dtype=np.float64).reshape(shape)
    except (TypeError, ValueError):
        raise InputError(f"{what}: expected {int(np.prod(shape))} numbers, got {values!r}") from None
    if not np.all(np.isfinite(a)):
        raise InputError(f"{what}: not finite: {values!r}")
    return a


def check_axes(A, what: str) -> np.ndarray:
    """A signed permutation with det +1 (the object axes are model axes, possibly negated)."""
    A = _matrix(A, (3, 3), what)
    if not (
        np.all(np.isin(A, (-1.0, 0.0, 1.0)))
        and np.all(np.abs(A).sum(0) == 1)
        and np.all(np.abs(A).sum(1) == 1)
        and np.linalg.det(A) > 0
    ):
        raise InputError(f"{what}: obj_from_model must be a signed permutation with determinant +1, got {A.tolist()}")
    return A


def pose_from_bop(R_m2c, t_m2c_mm, info: dict, obj_from_model=np.eye(3)) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(R cam_from_obj, t box centre (m), extent (m, LEFT/BACK/TOP)) of one BOP ground-truth entry."""
    lo = np.array([info["min_x"], info["min_y"], info["min_z"]], dtype=np.float64)
    size = np.array([info["size_x"], info["size_y"], info["size_z"]], dtype=np.float64)
    A = np.asarray(obj_from_model, dtype=np.float64)
    R = np.asarray(R_m2c, dtype=np.float64) @ A.T
    centre_model = lo + size / 2
    t = (np.asarray(R_m2c, dtype=np.float64) @ centre_model + np.asarray(t_m2c_mm, dtype=np.float64)) * MM
    return R, t, np.abs(A) @ size * MM


def read_bop(
    root,
    split: str = "test",
    category: str | None = None,
    axes: dict | None = None,
    category_map: dict | None = None,
    scenes=None,
) -> Conversion:
    """A BOP dataset's ground truth of one split -> evaluator records with boxes (metres).

    `category` names the objects' category (default: from a `handal_dataset_<category>` folder name);
    `axes` maps a category (the dataset's or the rules' name) to its obj_from_model 3x3.
    Image ids are `<dataset folder>/<split>/<scene>/<im_id:06d>` (plus `_<k>` when an image shows
    several objects).
    """
    root = Path(root)
    name = category or (root.name[len("handal_dataset_") :] if root.name.startswith("handal_dataset_") else None)
    if name is None:
        raise InputError(f"{root}: give the category of its objects (the folder is not handal_dataset_<category>)")
    info_path = root / "models" / "models_info.json"
    if not info_path.exists() and (root / "models_eval" / "models_info.json").exists():
        info_path = root / "models_eval" / "models_info.json"
    models = _json(info_path)
    cat = rule_category(name, category_map or {}, HANDAL_CATEGORIES)
    axes = axes or {}
    A = np.eye(3)
    for key in (name, cat):
        if key in axes:
            A = check_axes(axes[key], f"axes[{key!r}]")
    conv = Conversion()
    split_dir = root / split
    if not split_dir.is_dir():
        raise InputError(f"{split_dir}: no such split folder")
    for scene in sorted(p for p in split_dir.iterdir() if (p / "scene_gt.json").exists()):
        if scenes is not None and scene.name not in scenes:
            continue
        gt = _json(scene / "scene_gt.json")
        if not isinstance(gt, dict):
            raise InputError(f"{scene / 'scene_gt.json'}: expected an object {{im_id: [annotations]}}")
        for im_id in sorted(gt, key=lambda k: int(k)):
            entries = gt[im_id]
            for k, e in enumerate(entries):
                where = f"{scene / 'scene_gt.json'}: image {im_id} object {k}"
                if cat is None:
                    conv.unmapped[name] += 1
                    continue
                try:
                    info = models[str(e["obj_id"])]
                except KeyError:
                    raise InputError(f"{where}: obj_id {e.get('obj_id')!r} not in {info_path}") from None
                R_m2c = _matrix(e.get("cam_R_m2c"), (3, 3), f"{where}: cam_R_m2c")
                t_m2c = _matrix(e.get("cam_t_m2c"), (3,), f"{where}: cam_t_m2c")
                R, t, extent = pose_from_bop(R_m2c, t_m2c, info, A)
                suffix = f"_{k}" if len(entries) > 1 else ""
                conv.records.append(
                    {
                        "image_id": f"{root.name}/{split}/{scene.name}/{int(im_id):06d}{suffix}",
                        "category": cat,
                        "R": R.tolist(),
                        "t": t.tolist(),
                        "extent": extent.tolist(),
                    }
                )
    return conv


def read_cameras(scene: str | Path) -> dict[int, np.ndarray]:
    """{im_id: K (3, 3)} of a BOP scene (scene_camera.json's row-major cam_K)."""
    data = _json(Path(scene) / "scene_camera.json")
    return {
        int(k): _matrix(v.get("cam_K"), (3, 3), f"{scene}/scene_camera.json: image {k}: cam_K") for k, v in data.items()
    }
