"""`every9d stats WS|DIR --out FIG`: the dataset's figures (viewpoints, categories, verification) and a report,
from a workspace or from an export."""

from __future__ import annotations

from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    @app.command("stats")
    def stats_command(
        source: Path = typer.Argument(
            ..., help="A workspace (every9d init) or an export folder (every9d export WS --out DIR)."
        ),
        out: Path = typer.Option(..., "--out", help="Folder for the PNGs and report.md."),
        max_categories: int = typer.Option(
            12, "--max-categories", min=1, help="Categories shown in the per-category viewpoint figure."
        ),
    ) -> None:
        """Mollweide histograms of camera directions in the canonical object frame (overall and per category),
        the category and super-category distribution, verification per iteration and references per video."""
        from every9d.export.stats import stats_from_export, write_report

        if (source / "workspace.sqlite").is_file():
            from every9d.export.from_workspace import stats_from_workspace
            from every9d.pipeline.workspace import Workspace

            data = stats_from_workspace(Workspace.open(source))
        else:
            data = stats_from_export(source)
        pngs = write_report(data, out, max_categories)
        for p in pngs:
            print(f"wrote {p}")
        print(f"wrote {out / 'report.md'}")
