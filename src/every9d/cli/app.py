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
    "every9d.cli.views",
    "every9d.cli.stats",
    "every9d.cli.model",
    "every9d.cli.convert",
]

for _name in COMMAND_MODULES:
    try:
        _module = importlib.import_module(_name)
    except ModuleNotFoundError as exc:  # a command module not written yet in this checkout
        if exc.name != _name:
            raise
        continue
    _module.register(app)


# Options that take several space-separated values (`--thresholds 15 30 45`); click options take a
# fixed number of values, so these are rewritten to repeated options before parsing.
MULTI_VALUE_OPTIONS = ("--thresholds",)


def expand_multi_value_options(argv: list[str]) -> list[str]:
    """`--thresholds 15 30 45` -> `--thresholds 15 --thresholds 30 --thresholds 45`: the values are
    the following tokens that do not start with "-" (a negative number is not a threshold)."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        token = argv[i]
        out.append(token)
        i += 1
        if token in MULTI_VALUE_OPTIONS:
            first = True
            while i < len(argv) and not argv[i].startswith("-"):
                if not first:
                    out.append(token)
                out.append(argv[i])
                first = False
                i += 1
                if not _looks_numeric(argv[i - 1]):
                    break  # a positional argument after one non-numeric value stays positional
    return out


def _looks_numeric(token: str) -> bool:
    try:
        for part in token.split(","):
            float(part)
        return True
    except ValueError:
        return False


def main(argv: list[str] | None = None) -> None:
    """Entry point: user errors (Every9DError) become one line on stderr and exit code 2."""
    argv = expand_multi_value_options(list(sys.argv[1:] if argv is None else argv))
    try:
        app(args=argv)
    except Every9DError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
