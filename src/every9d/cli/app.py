"""The `every9d` command. Each sub-module of `every9d.cli` listed in COMMAND_MODULES adds its
commands through `register(app)`; heavy imports happen inside the commands."""

from __future__ import annotations

import importlib
import sys

import typer

from every9d.errors import Every9DError

app = typer.Typer(
    name="every9d",
    help="Consistent 9D object poses from object-centric videos: rules, evaluation, data, "
    "reconstruction, alignment and the canonicalization pipeline.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

@app.callback()
def _root() -> None:
    """every9d: consistent 9D object poses from object-centric videos."""


@app.command("version")
def version() -> None:
    """Print the every9d version and which optional backends are importable."""
    import importlib.util

    from every9d import __version__

    print(f"every9d {__version__}")
    for module in ("torch", "transformers", "pycolmap", "faiss", "ray", "trimesh", "embreex", "av", "h5py"):
        print(f"  {module:13s} {'yes' if importlib.util.find_spec(module) else 'no'}")


COMMAND_MODULES = [
    "every9d.cli.rules",
    "every9d.cli.evaluate",
    "every9d.cli.data",
    "every9d.cli.pipeline",
    "every9d.cli.demo",
]

for _name in COMMAND_MODULES:
    try:
        _module = importlib.import_module(_name)
    except ModuleNotFoundError as exc:  # a command module not written yet in this checkout
        if exc.name != _name:
            raise
        continue
    _module.register(app)


def main(argv: list[str] | None = None) -> None:
    """Entry point: user errors (Every9DError) become one line on stderr and exit code 2."""
    try:
        app(args=argv)
    except Every9DError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
