"""Data commands: `every9d synth` writes a synthetic world with exact ground truth."""

from __future__ import annotations

from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    @app.command("synth")
    def synth(
        out: Path = typer.Option(..., "--out", help="Output folder (created; must be empty unless --overwrite)."),
        categories: list[str] | None = typer.Option(
            None, "--categories", help="Category names (repeat the option or comma-separate); default: all families."
        ),
        videos_per_category: int = typer.Option(2, "--videos-per-category", help="Videos per category."),
        frames: int = typer.Option(32, "--frames", help="Frames per video."),
        size: int = typer.Option(192, "--size", help="Image width = height in pixels."),
        seed: int = typer.Option(0, "--seed", help="World seed (video i uses seed sequence (seed, i))."),
        n_bad: int = typer.Option(
            3, "--n-bad", help="Deliberately bad videos (multiple_objects, moving_object, heavy_noise, cycling)."
        ),
        workers: int = typer.Option(1, "--workers", help="Parallel processes."),
        image_format: str = typer.Option("jpg", "--image-format", help="jpg or png."),
        supersample: int = typer.Option(1, "--supersample", help="Anti-aliasing rays per pixel side (1 = off)."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing synthetic world in --out."),
        list_categories: bool = typer.Option(
            False, "--list-categories", help="Print the available categories and exit."
        ),
    ) -> None:
        """Generate synthetic object-centric videos with exact 9D ground truth (see docs/data-layout.md)."""
        from every9d.data.synthetic import CATEGORIES, SynthConfig, generate_world

        if list_categories:
            for c in CATEGORIES:
                print(c)
            return
        cats = tuple(CATEGORIES)
        if categories:
            cats = tuple(c.strip() for item in categories for c in item.split(",") if c.strip())
        cfg = SynthConfig(
            categories=cats,
            videos_per_category=videos_per_category,
            frames=frames,
            size=size,
            seed=seed,
            n_bad=n_bad,
            workers=workers,
            image_format=image_format,
            supersample=supersample,
            overwrite=overwrite,
        )
        ids = generate_world(out, cfg)
        print(f"wrote {len(ids)} videos to {out} ({out / 'world.json'}, {out / 'gt.jsonl'})")
