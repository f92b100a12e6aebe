"""Exceptions shared by every stage."""


class Every9DError(Exception):
    """Base class for errors that the CLI reports as one line (exit code 2)."""


class InputError(Every9DError, ValueError):
    """Bad user input: names the file/field and what was expected."""


class MissingDependencyError(Every9DError, ImportError):
    """An optional dependency is missing; the message says what to install."""


BASE = "base"  # `require(..., extra=BASE)`: a dependency of every install, missing only from a broken one


def require(module: str, extra: str, purpose: str):
    """Import an optional module or fail with one sentence saying what to install."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:  # pragma: no cover - depends on the environment
        package = module.split(".")[0]
        how = (
            "reinstall every9d (`pip install every9d`), it is a base dependency"
            if extra == BASE
            else f"install it with `pip install 'every9d[{extra}]'`"
        )
        raise MissingDependencyError(f"{purpose} needs the Python package '{package}': {how} ({exc}).") from exc
