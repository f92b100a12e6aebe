"""Symmetry-aware evaluation of 9D pose predictions (Acc@T, 3D IoU), per category then averaged.

`evaluate(gt_records, pred_records, thresholds) -> Report`; `load_records(path)` reads a .jsonl file.
"""

from every9d.evaluation.evaluator import Record, Report, evaluate, load_records, parse_record

__all__ = ["Record", "Report", "evaluate", "load_records", "parse_record"]
