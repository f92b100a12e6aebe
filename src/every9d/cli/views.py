"""`every9d views WS [VIDEO_ID ...] --out DIR_OR_PNG`: front/top/right views of canonicalized videos."""

from __future__ import annotations

from pathlib import Path

import typer

from every9d.errors import InputError


def register(app: typer.Typer) -> None:
    @app.command("views")
    def views_cmd(
        ws: Path = typer.Argument(..., help="Workspace directory (created by `every9d init`)."),
        video_ids: list[str] | None = typer.Argument(
            None, help="Videos to show (default: the verification queue, or the accepted videos when it is empty)."
        ),
        out: Path = typer.Option(
            ..., "--out", help="A folder (one PNG per video plus gallery.png) or a .png path (the gallery only)."
        ),
        iteration: int | None = typer.Option(
            None, "--iteration", help="Show this iteration's poses (default: each video's latest)."
        ),
        limit: int = typer.Option(24, "--max", help="Show at most this many videos."),
        size: int = typer.Option(256, "--size", help="Pixels of each square view."),
        columns: int = typer.Option(2, "--columns", help="Videos per row of the gallery."),
    ):
        """Front, top and right views of each video's object cloud in its canonical frame (LEFT red,
        BACK green, TOP blue), with its box, for verification."""
        from tqdm import tqdm

        from every9d.pipeline.workspace import Workspace, safe_id
        from every9d.tools.views import compose_gallery, default_videos, save_png, video_views_info

        if limit < 1:
            raise InputError(f"--max: expected a positive number, got {limit}")
        w = Workspace.open(ws)
        if video_ids:
            ids, what = list(video_ids)[:limit], "given"
        else:
            ids, what = default_videos(w, limit)
            if not ids:
                raise InputError(f"{ws}: no video awaits verification or is accepted yet; name videos to show")
        gallery_only = out.suffix.lower() == ".png"
        items = []
        for vid in tqdm(ids, desc="views", unit="video", disable=None, dynamic_ncols=True):
            info, img = video_views_info(w, vid, iteration, size)
            items.append((info.caption, img))
            if not gallery_only:
                save_png(img, out / f"{safe_id(vid)}.png")
        path = save_png(compose_gallery(items, columns), out if gallery_only else out / "gallery.png")
        where = f"{len(ids)} PNGs in {out} and " if not gallery_only else ""
        print(f"views of {len(ids)} videos ({what}): {where}gallery {path}")
