"""Symmetry-aware evaluation of 9D pose predictions against ground truth.

Input records (one JSON object per line in a .jsonl file):
    {"image_id": str, "category": str, "R": [[3],[3],[3]], "t": [3], "extent": [3]}
`R` is cam_from_obj (its columns the object's LEFT/BACK/TOP axes in the camera frame), `t` the box
centre in the camera frame and `extent` the full side lengths (LEFT, BACK, TOP), all in one unit.
`t` and `extent` come together or not at all (rotation-only methods); then IoU is "missing".

Metrics are computed per category (the category of the ground-truth record), then averaged over
categories (the headline). A ground-truth image with no prediction is a failure (error 180 degrees,
IoU 0) and counted in `n_missing`; predictions for unknown image ids are reported and ignored.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from every9d.errors import InputError
from every9d.evaluation import metrics
from every9d.geometry.rotations import check_rotation
from every9d.orientation.rules import canonical_category
from every9d.orientation.symmetry import DEFAULT_N_CONTINUOUS, group_for

OVERALL_KEYS = ("acc30", "acc30_sym", "iou3d", "iou3d_sym", "median_err_deg", "median_err_sym_deg")
_MAX_LISTED_IDS = 20


@dataclass(frozen=True)
class Record:
    """One image's pose: R (3, 3) cam_from_obj, t (3,) or None, extent (3,) or None.

    `category` is the paper's spelling (see `orientation.rules.canonical_category`); `where` is
    "file:line" (or a caller-given label) for messages; `projected` is True when R was
    re-orthonormalised by `project_rotations`.
    """

    image_id: str
    category: str
    R: np.ndarray
    t: np.ndarray | None = None
    extent: np.ndarray | None = None
    where: str = ""
    projected: bool = False

    @property
    def has_box(self) -> bool:
        return self.t is not None and self.extent is not None


def _vector(value, what: str, positive: bool = False) -> np.ndarray:
    try:
        v = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{what}: expected a list of 3 numbers, got {value!r}") from None
    if v.shape != (3,):
        raise InputError(f"{what}: expected a list of 3 numbers, got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise InputError(f"{what}: contains NaN or infinite values: {value!r}")
    if positive and np.any(v <= 0):
        raise InputError(f"{what}: extents must be > 0, got {value!r}")
    return v


def parse_record(obj, where: str, project_rotations: bool = False) -> Record:
    """Validate one JSON object into a Record; every error names `where` and the field."""
    if not isinstance(obj, Mapping):
        raise InputError(f"{where}: expected a JSON object, got {type(obj).__name__}")
    for key in ("image_id", "category", "R"):
        if key not in obj:
            raise InputError(f"{where}: missing key {key!r} (expected image_id, category, R[, t, extent])")
    image_id = obj["image_id"]
    if isinstance(image_id, bool) or not isinstance(image_id, (str, int)) or str(image_id) == "":
        raise InputError(f"{where}: image_id must be a non-empty string, got {image_id!r}")
    if not isinstance(obj["category"], str):
        raise InputError(f"{where}: category must be a string, got {obj['category']!r}")
    try:
        category = canonical_category(obj["category"])
    except InputError as exc:
        raise InputError(f"{where}: {exc}") from None
    try:
        R_raw = np.asarray(obj["R"], dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{where}: R: expected a 3x3 list of numbers, got {obj['R']!r}") from None
    R = check_rotation(R_raw, what=f"{where}: R (cam_from_obj)", project=project_rotations)
    has_t, has_e = obj.get("t") is not None, obj.get("extent") is not None
    if has_t != has_e:
        missing = "extent" if has_t else "t"
        raise InputError(f"{where}: {missing!r} is missing; give both t and extent, or neither (rotation only)")
    t = _vector(obj["t"], f"{where}: t") if has_t else None
    e = _vector(obj["extent"], f"{where}: extent", positive=True) if has_e else None
    projected = bool(project_rotations and np.abs(R - R_raw).max() > 1e-12)
    return Record(str(image_id), category, R, t, e, where, projected)


def load_records(path: str | Path, project_rotations: bool = False) -> list[Record]:
    """Read a .jsonl file of records (blank lines skipped); errors name the file and line.

    Raises InputError for an unreadable file, bad JSON, a missing key, a wrong shape, NaN, a matrix
    that is not a rotation (unless `project_rotations`), an unknown category or a duplicate image_id.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror or exc})") from None
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: not UTF-8 text ({exc})") from None
    records: list[Record] = []
    first_line: dict[str, int] = {}
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        where = f"{path}:{lineno}"
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as exc:
            raise InputError(f"{where}: invalid JSON ({exc.msg} at column {exc.colno})") from None
        rec = parse_record(obj, where, project_rotations)
        if rec.image_id in first_line:
            raise InputError(f"{where}: duplicate image_id {rec.image_id!r} (first on line {first_line[rec.image_id]})")
        first_line[rec.image_id] = lineno
        records.append(rec)
    return records


def _as_records(records: Iterable, label: str, project_rotations: bool) -> list[Record]:
    out: list[Record] = []
    seen: dict[str, str] = {}
    for i, r in enumerate(records):
        if not isinstance(r, Record):
            r = parse_record(r, f"{label}[{i}]", project_rotations)
        if r.image_id in seen:
            raise InputError(
                f"{r.where or f'{label}[{i}]'}: duplicate image_id {r.image_id!r} (first at {seen[r.image_id]})"
            )
        seen[r.image_id] = r.where or f"{label}[{i}]"
        out.append(r)
    return out


@dataclass
class Report:
    """Evaluation result. `overall`: means over categories of the per-category metrics (fractions in
    [0, 1] for Acc@T and IoU, degrees for medians) plus counts; `per_category`: category -> metrics."""

    overall: dict
    per_category: dict[str, dict]
    thresholds: tuple[float, ...]
    ignored_ids: list[str] = field(default_factory=list)
    category_mismatches: list[str] = field(default_factory=list)
    n_projected: int = 0
    n_continuous: int = DEFAULT_N_CONTINUOUS

    def to_dict(self) -> dict:
        return {
            "overall": self.overall,
            "per_category": self.per_category,
            "thresholds_deg": list(self.thresholds),
            "ignored_predictions": {"count": len(self.ignored_ids), "image_ids": self.ignored_ids[:_MAX_LISTED_IDS]},
            "category_mismatches": {
                "count": len(self.category_mismatches),
                "image_ids": self.category_mismatches[:_MAX_LISTED_IDS],
            },
            "n_projected_rotations": self.n_projected,
            "symmetric_iou_resolution": (
                f"continuous groups sampled at {self.n_continuous} angles about the axis "
                f"(SO3: 24 cube rotations + {self.n_continuous} Super-Fibonacci samples), "
                "plus the exact closest symmetric pose and its quarter turns"
            ),
        }

    def table(self) -> str:
        """The per-category table and the headline, as printed by `every9d eval`."""
        acc_keys = [metrics.threshold_key(T) for T in self.thresholds]
        head = ["category", "group", "n", "miss"]
        for k in acc_keys:
            head += [k, k + "s"]
        head += ["iou", "ious", "med", "meds"]
        rows = []
        for cat in sorted(self.per_category):
            m = self.per_category[cat]
            row = [cat, m["group"], str(m["n_images"]), str(m["n_missing"])]
            for k in acc_keys:
                row += [_pct(m[k]), _pct(m[k + "_sym"])]
            row += [_pct(m["iou3d"]), _pct(m["iou3d_sym"]), _deg(m["median_err_deg"]), _deg(m["median_err_sym_deg"])]
            rows.append(row)
        widths = [max(len(r[i]) for r in rows + [head]) for i in range(len(head))]
        fmt = lambda r: "  ".join(c.ljust(w) if i < 2 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))  # noqa: E731
        lines = [fmt(head), "  ".join("-" * w for w in widths)] + [fmt(r) for r in rows]
        o = self.overall
        lines += [
            "",
            f"mean over {o['n_categories']} categories ({o['n_images']} images, {o['n_missing']} without prediction; "
            "accuracies and IoU in %, 's' = symmetry-aware):",
            f"  Acc@30 {_pct(o['acc30'])}  Acc@30 sym {_pct(o['acc30_sym'])}",
            f"  3D IoU {_pct(o['iou3d'])}  3D IoU sym {_pct(o['iou3d_sym'])}",
            f"  median rotation error {_deg(o['median_err_deg'])} deg  sym {_deg(o['median_err_sym_deg'])} deg",
        ]
        if self.ignored_ids:
            lines.append(f"  ignored {len(self.ignored_ids)} predictions for image ids not in the ground truth")
        if self.category_mismatches:
            lines.append(f"  {len(self.category_mismatches)} predictions name another category (ground truth used)")
        if self.n_projected:
            lines.append(f"  re-orthonormalised {self.n_projected} rotation matrices (--project-rotations)")
        return "\n".join(lines)


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.1f}"


def _deg(x) -> str:
    return "-" if x is None else f"{x:.1f}"


def evaluate(
    gt_records: Iterable,
    pred_records: Iterable,
    thresholds=metrics.DEFAULT_THRESHOLDS,
    n_continuous: int = DEFAULT_N_CONTINUOUS,
    project_rotations: bool = False,
) -> Report:
    """Evaluate predictions against ground truth, per category then averaged over categories.

    Records are `Record`s (from `load_records`) or dicts in the JSONL format. `thresholds` are Acc@T
    thresholds in degrees (30 is always included). `n_continuous` is the sampling resolution of
    continuous symmetry groups for the symmetric IoU.
    """
    gt = _as_records(gt_records, "gt", project_rotations)
    pred = _as_records(pred_records, "pred", project_rotations)
    if not gt:
        raise InputError("ground truth: no records to evaluate")
    thresholds = tuple(sorted({float(t) for t in thresholds} | {30.0}))
    for T in thresholds:
        if not (math.isfinite(T) and 0 < T <= 180):
            raise InputError(f"threshold {T:g}: expected degrees in (0, 180]")
    gt_ids = {r.image_id for r in gt}
    by_id = {r.image_id: r for r in pred}
    ignored = [r.image_id for r in pred if r.image_id not in gt_ids]
    mismatches = [g.image_id for g in gt if g.image_id in by_id and by_id[g.image_id].category != g.category]

    by_cat: dict[str, list[Record]] = {}
    for g in gt:
        by_cat.setdefault(g.category, []).append(g)
    per_category = {}
    for cat, gts in by_cat.items():
        per_category[cat] = _category_metrics(cat, gts, by_id, thresholds, n_continuous)

    keys = [k for T in thresholds for k in (metrics.threshold_key(T), metrics.threshold_key(T) + "_sym")]
    keys += ["iou3d", "iou3d_sym", "median_err_deg", "median_err_sym_deg"]
    overall = metrics.mean_over_categories(per_category, keys)
    overall.update(
        n_images=len(gt),
        n_missing=sum(m["n_missing"] for m in per_category.values()),
        n_categories=len(per_category),
        n_iou=sum(m["n_iou"] for m in per_category.values()),
    )
    n_projected = sum(r.projected for r in gt) + sum(r.projected for r in pred)
    return Report(overall, per_category, thresholds, ignored, mismatches, n_projected, n_continuous)


def _category_metrics(cat, gts: list[Record], by_id, thresholds, n_continuous) -> dict:
    group = group_for(cat)
    n = len(gts)
    err = np.full(n, np.pi)  # a missing prediction is a failure
    err_sym = np.full(n, np.pi)
    iou = np.full(n, np.nan)
    iou_sym = np.full(n, np.nan)
    found = [i for i, g in enumerate(gts) if g.image_id in by_id]
    missing = [i for i, g in enumerate(gts) if g.image_id not in by_id]
    iou[missing] = 0.0
    iou_sym[missing] = 0.0
    if found:
        R_gt = np.stack([gts[i].R for i in found])
        R_pr = np.stack([by_id[gts[i].image_id].R for i in found])
        err[found], err_sym[found] = metrics.rotation_errors(group, R_gt, R_pr)
        boxed = [i for i in found if gts[i].has_box and by_id[gts[i].image_id].has_box]
        if boxed:
            g_recs = [gts[i] for i in boxed]
            p_recs = [by_id[gts[i].image_id] for i in boxed]
            stack = lambda recs, a: np.stack([getattr(r, a) for r in recs])  # noqa: E731
            iou[boxed], iou_sym[boxed] = metrics.box_ious(
                group,
                stack(g_recs, "R"),
                stack(g_recs, "t"),
                stack(g_recs, "extent"),
                stack(p_recs, "R"),
                stack(p_recs, "t"),
                stack(p_recs, "extent"),
                n_continuous=n_continuous,
            )
    out = {"group": group.name, "n_images": n, "n_missing": len(missing)}
    out.update(metrics.summarize(err, err_sym, iou, iou_sym, thresholds))
    return out
