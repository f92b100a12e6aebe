"""`every9d convert ...`: the paper's comparison benchmarks as evaluator JSONL (ground truth or predictions)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from every9d.errors import InputError

convert_app = typer.Typer(
    help="Convert benchmark annotations (ImageNet3D, PASCAL3D+, HANDAL/BOP, Objectron) and "
    "Orient Anything outputs to the evaluator's JSONL.",
    no_args_is_help=True,
)

OUT = typer.Option(..., "--out", help="Evaluator .jsonl to write (image_id, category, R cam_from_obj[, t, extent]).")
CATEGORY_MAP = typer.Option(
    None,
    "--category-map",
    help="JSON {benchmark category: rule category} for names the built-in tables and the rules do not know.",
)


def _finish(conv, out: Path) -> None:
    conv.write(out)
    print(f"{out}: {conv.summary()}")


def _map(path):
    from every9d.formats.conversion import load_category_map

    return load_category_map(path)


@convert_app.command("imagenet3d")
def imagenet3d_cmd(
    root: Path = typer.Argument(..., help="ImageNet3D root (annotations/, lists/)."),
    out: Path = OUT,
    split: str | None = typer.Option(None, "--split", help="train or val: images of lists/<c>_imagenet_<split>.txt."),
    category: list[str] | None = typer.Option(None, "--category", help="Only these categories (repeat)."),
    category_map: Path | None = CATEGORY_MAP,
) -> None:
    """ImageNet3D azimuth/elevation/theta -> rotation-only ground truth (the CAD frame as LEFT/BACK/TOP)."""
    from every9d.formats.imagenet3d import read_imagenet3d

    _finish(read_imagenet3d(root, split, category or None, _map(category_map)), out)


@convert_app.command("pascal3d")
def pascal3d_cmd(
    root: Path = typer.Argument(..., help="PASCAL3D+ root (Annotations/<class>_<subset>/*.mat)."),
    out: Path = OUT,
    subset: list[str] | None = typer.Option(None, "--subset", help="pascal and/or imagenet (default both)."),
    category_map: Path | None = CATEGORY_MAP,
) -> None:
    """PASCAL3D+ viewpoints (degrees) -> rotation-only ground truth."""
    from every9d.formats.imagenet3d import read_pascal3d

    _finish(read_pascal3d(root, tuple(subset or ("pascal", "imagenet")), None, _map(category_map)), out)


@convert_app.command("handal")
def handal_cmd(
    root: Path = typer.Argument(..., help="A BOP dataset folder, e.g. handal_dataset_mugs (models/, test/)."),
    out: Path = OUT,
    split: str = typer.Option("test", "--split", help="Split folder."),
    category: str | None = typer.Option(
        None, "--category", help="Category of the objects (default: from the handal_dataset_<category> folder name)."
    ),
    axes: Path | None = typer.Option(
        None,
        "--axes",
        help="JSON {category: 3x3 obj_from_model} signed "
        "permutation giving LEFT/BACK/TOP in model axes (default identity).",
    ),
    category_map: Path | None = CATEGORY_MAP,
) -> None:
    """HANDAL / BOP scene_gt + models_info -> ground truth with boxes (metres)."""
    from every9d.formats.bop import read_bop

    axes_map = None
    if axes is not None:
        try:
            axes_map = json.loads(axes.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise InputError(f"--axes {axes}: cannot read JSON ({exc})") from None
        if not isinstance(axes_map, dict):
            raise InputError(f"--axes {axes}: expected {{category: [[3 numbers] x 3]}}")
    _finish(read_bop(root, split, category, axes_map, _map(category_map)), out)


@convert_app.command("objectron")
def objectron_cmd(
    paths: list[Path] = typer.Argument(..., help="Objectron annotation .pbdata files or folders."),
    out: Path = OUT,
    orientation: str = typer.Option(
        "auto",
        "--orientation",
        help="Camera of the portrait frames, the landscape sensor, or auto (from the 2D keypoints).",
    ),
    root: Path | None = typer.Option(None, "--root", help="Folder the video ids are relative to."),
    category_map: Path | None = CATEGORY_MAP,
) -> None:
    """Objectron per-frame 9-keypoint boxes -> ground truth with boxes (metres)."""
    from every9d.formats.objectron import read_objectron

    _finish(read_objectron(paths, root, orientation, _map(category_map)), out)


@convert_app.command("orient-anything")
def orient_anything_cmd(
    pred: Path = typer.Argument(..., help="Orient Anything v1/v2 outputs (.jsonl, .json or .csv)."),
    out: Path = OUT,
    category: str | None = typer.Option(None, "--category", help="Category of rows without one."),
    category_map: Path | None = CATEGORY_MAP,
) -> None:
    """Orient Anything azimuth/polar/rotation (degrees) -> rotation-only predictions."""
    from every9d.formats.orient_anything import read_predictions

    _finish(read_predictions(pred, category, _map(category_map)), out)


def register(app: typer.Typer) -> None:
    app.add_typer(convert_app, name="convert")
