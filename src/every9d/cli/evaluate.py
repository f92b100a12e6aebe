"""`every9d eval`: symmetry-aware evaluation of pose predictions (JSONL) against ground truth."""

from __future__ import annotations

from pathlib import Path

import typer


def parse_thresholds(values: list[str] | None) -> list[float]:
    """`--thresholds 15 --thresholds 30` or `--thresholds 15,30` -> [15.0, 30.0] (degrees)."""
    from every9d.errors import InputError

    out = []
    for value in values or []:
        for part in value.replace(",", " ").split():
            try:
                out.append(float(part))
            except ValueError:
                raise InputError(f"--thresholds: {part!r} is not a number of degrees") from None
    return out


def register(app: typer.Typer) -> None:
    @app.command("eval")
    def eval_command(
        gt: Path = typer.Option(
            ..., "--gt", help="Ground truth .jsonl: image_id, category, R (cam_from_obj), t, extent."
        ),
        pred: Path = typer.Option(..., "--pred", help="Predictions .jsonl, same format; t/extent optional."),
        out: Path | None = typer.Option(None, "--out", help="Write the full report (overall + per category) as JSON."),
        thresholds: list[str] | None = typer.Option(
            None, "--thresholds", help="Extra Acc@T thresholds in degrees (repeat or comma-separate); 30 is always in."
        ),
        project_rotations: bool = typer.Option(
            False, "--project-rotations", help="Re-orthonormalise near-rotation matrices instead of rejecting them."
        ),
        n_continuous: int = typer.Option(
            100, "--n-continuous", min=1, help="Angles sampled per continuous symmetry for the symmetric 3D IoU."
        ),
    ) -> None:
        """Per-category Acc@T and 3D IoU, without and with the categories' symmetries, and their means."""
        import json
        import sys

        from every9d.errors import InputError
        from every9d.evaluation.evaluator import evaluate, load_records

        gt_records = load_records(gt, project_rotations)
        if not gt_records:
            raise InputError(f"{gt}: no records")
        pred_records = load_records(pred, project_rotations)
        report = evaluate(gt_records, pred_records, parse_thresholds(thresholds), n_continuous=n_continuous)
        print(report.table())
        if report.ignored_ids:
            shown = ", ".join(report.ignored_ids[:5])
            print(
                f"warning: {pred}: {len(report.ignored_ids)} predictions for image ids not in {gt} were ignored "
                f"({shown}{', ...' if len(report.ignored_ids) > 5 else ''})",
                file=sys.stderr,
            )
        if out is not None:
            try:
                out.parent.mkdir(parents=True, exist_ok=True)
                out.write_text(json.dumps(report.to_dict(), indent=1) + "\n")
            except OSError as exc:
                raise InputError(f"--out {out}: cannot write ({exc.strerror or exc})") from None
            print(f"report written to {out}")
