"""`every9d demo --out DIR`: the whole loop on a generated synthetic world, with the paper's tables."""

from __future__ import annotations

from pathlib import Path

import typer

from every9d.errors import InputError


def register(app: typer.Typer) -> None:
    @app.command("demo")
    def demo_cmd(
        out: Path = typer.Option(
            Path("demo_out"), "--out", help="Output folder (world, workspaces, export); reused when rerun."
        ),
        categories: int = typer.Option(12, "--categories", help="Categories of the synthetic world."),
        videos: int = typer.Option(8, "--videos", help="Videos per category."),
        frames: int = typer.Option(16, "--frames", help="Frames per video."),
        size: int = typer.Option(112, "--size", help="Image size in pixels."),
        bad: int = typer.Option(4, "--bad", help="Deliberately bad videos."),
        budgets: str = typer.Option("12,6", "--budgets", help="References annotated per iteration, comma-separated."),
        workers: int = typer.Option(2, "--workers", help="Worker processes."),
        seed: int = typer.Option(0, "--seed", help="World and clustering seed (of the first world)."),
        seeds: int = typer.Option(
            1,
            "--seeds",
            help="Worlds to run (seeds SEED, SEED+1, ...; each in OUT/seed_<s> when > 1); "
            "tables are printed as mean ± spread and OUT/demo_report.json is written.",
        ),
        progress: bool = typer.Option(False, "--progress", help="Show per-stage progress bars."),
    ):
        """Generate a synthetic world, run 2 iterations of the loop with the simulated annotator and
        verifier, and print verification statistics, accuracy and the design-validation table
        (with --seeds N: N worlds, mean ± spread, OUT/demo_report.json)."""
        from every9d.demo import DemoConfig, run_demos

        try:
            b = tuple(int(x) for x in budgets.split(",") if x.strip())
        except ValueError:
            raise InputError(f"--budgets: expected comma-separated integers, got {budgets!r}") from None
        if not b or min(b) < 1:
            raise InputError(f"--budgets: expected positive integers, got {budgets!r}")
        if seeds < 1:
            raise InputError(f"--seeds: expected a positive number of worlds, got {seeds}")
        cfg = DemoConfig(
            categories=categories,
            videos_per_category=videos,
            frames=frames,
            size=size,
            n_bad=bad,
            budgets=b,
            workers=workers,
            seed=seed,
            seeds=seeds,
        )
        run_demos(out, cfg, log=lambda s: print(s, flush=True), progress=progress)
        from every9d.pipeline.workspace import Workspace
        from every9d.tools.views import gallery, showcase_videos

        ws = Workspace.open(out / "ws" if seeds == 1 else out / f"seed_{seed}" / "ws")
        shown = showcase_videos(ws, 12)  # accepted, one per category first
        if shown:
            print(
                f"front/top/right views of {len(shown)} accepted videos (seed {seed}): "
                f"{gallery(ws, shown, out / 'gallery.png', columns=2)}"
            )
