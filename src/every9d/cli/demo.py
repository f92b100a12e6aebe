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
        categories: int | None = typer.Option(
            None, "--categories", help="Categories of the synthetic world (12; with --phone 6)."
        ),
        videos: int | None = typer.Option(None, "--videos", help="Videos per category (8; with --phone 3)."),
        frames: int | None = typer.Option(None, "--frames", help="Frames per video (16; with --phone 48)."),
        size: int | None = typer.Option(None, "--size", help="Image size in pixels (112; with --phone 192)."),
        bad: int = typer.Option(4, "--bad", help="Deliberately bad videos (none with --phone)."),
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
        phone: bool = typer.Option(
            False,
            "--phone",
            help="Own-clips demo instead: the world's videos as plain mp4 files in category folders (no cameras, "
            "masks or depth) through the loop offline, beside the same videos with the dataset's cameras and masks.",
        ),
    ):
        """Generate a synthetic world, run 2 iterations of the loop with the simulated annotator and
        verifier, and print verification statistics, accuracy and the design-validation table
        (with --seeds N: N worlds, mean ± spread, OUT/demo_report.json). With --phone: the same world as
        phone clips, SfM and masks without a model, against the dataset's cameras (OUT/phone_report.json)."""
        from every9d.demo import DemoConfig, run_demos

        for name, value in (("--categories", categories), ("--videos", videos), ("--frames", frames), ("--size", size)):
            if value is not None and value < 1:
                raise InputError(f"{name}: expected a positive number, got {value}")
        if phone:
            from every9d.data.synthetic import CATEGORIES
            from every9d.demo.phone import PHONE_CATEGORIES, PhoneDemoConfig, run_phone_demo

            if seeds != 1:
                raise InputError("--phone runs one world: leave out --seeds")
            names = PHONE_CATEGORIES + tuple(c for c in CATEGORIES if c not in PHONE_CATEGORIES)
            n = categories or len(PHONE_CATEGORIES)
            if n > len(names):
                raise InputError(f"--categories: at most {len(names)} categories exist, asked for {n}")
            if (size or 192) % 2:
                raise InputError(f"--size: clips are H.264 (4:2:0) and need an even size, got {size}")
            pc = PhoneDemoConfig(
                categories=names[:n],
                videos_per_category=videos or 3,
                frames=frames or 48,
                size=size or 192,
                seed=seed,
                workers=workers,
            )
            run_phone_demo(out, pc, log=lambda s: print(s, flush=True), progress=progress)
            return
        categories, videos, frames, size = categories or 12, videos or 8, frames or 16, size or 112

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
