"""The trivial baseline the pose model must beat: per category, the mean pose of the training split.

R is the chordal mean of the category's cam_from_obj rotations (the rotation nearest, in Frobenius
norm, to their arithmetic mean), t the mean translation and extent the mean extent. Every test image
of the category gets that pose, whatever it shows. Categories unseen in training get the mean over all
training records.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from every9d.errors import InputError
from every9d.evaluation.evaluator import Record, parse_record
from every9d.geometry.rotations import project_to_rotation


def _records(records, label: str) -> list[Record]:
    return [r if isinstance(r, Record) else parse_record(r, f"{label}[{i}]") for i, r in enumerate(records)]


@dataclass
class MeanPoseBaseline:
    per_category: dict[str, tuple] = field(default_factory=dict)
    overall: tuple | None = None

    @classmethod
    def fit(cls, train_records) -> MeanPoseBaseline:
        recs = _records(train_records, "train")
        if not recs:
            raise InputError("mean-pose baseline: no training records")

        def mean_pose(rs: list[Record]) -> tuple:
            R = project_to_rotation(np.mean([r.R for r in rs], axis=0))
            boxed = [r for r in rs if r.has_box]
            if not boxed:
                return R, None, None
            return R, np.mean([r.t for r in boxed], axis=0), np.mean([r.extent for r in boxed], axis=0)

        by_cat: dict[str, list[Record]] = {}
        for r in recs:
            by_cat.setdefault(r.category, []).append(r)
        return cls({c: mean_pose(rs) for c, rs in by_cat.items()}, mean_pose(recs))

    def predict(self, records) -> list[dict]:
        """One prediction per (ground-truth or query) record: its category's mean pose."""
        out = []
        for r in _records(records, "query"):
            R, t, e = self.per_category.get(r.category, self.overall)
            rec = {"image_id": r.image_id, "category": r.category, "R": R.tolist()}
            if t is not None:
                rec["t"], rec["extent"] = t.tolist(), e.tolist()
            out.append(rec)
        return out
