"""Artifact files and the caches of one process.

- **Artifacts**: a per-video file lives at `<dir>/<stage>-<key>.<ext>` where `key` hashes the stage's
  config (and a version). Writes go to a temporary file first and are renamed into place, so a
  process killed mid-write never leaves a half-written artifact that a rerun would trust.
- **Array files** (`save_arrays` / `load_arrays`): an `.npz` of plain arrays plus one `__meta__` entry,
  the JSON object `{"schema": <kind>, "version": <int>, ...metadata}`. Each artifact class (e.g.
  `ObjectReconstruction`, `FeaturedSurface`) owns its schema name, version and fields; a file of another
  kind, an unknown version or a file without `__meta__` (written before artifacts were versioned) is an
  `ArtifactError` that says how to rebuild it. Nothing is pickled or `eval`ed.
- **Models** (`shared_model`): one cache per process of loaded networks, keyed by what identifies
  them, so a worker loads a model once and not once per video.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from every9d.errors import InputError

T = TypeVar("T")
META_KEY = "__meta__"
REBUILD_HINT = "rebuild it with `every9d reconstruct WS --rebuild` (annotations and decisions are kept)"


class ArtifactError(InputError):
    """An artifact file that cannot be used: missing, unreadable, another kind or an unknown version."""


def _jsonable(obj: Any) -> Any:
    if obj is None or type(obj) in _PLAIN:  # the common leaves first (a key walks every field of a config)
        return obj
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        out = {
            # a renamed field keeps its old spelling in keys (metadata key_name), and a field added later
            # enters them only when set (metadata omit_default): neither a rename nor a new option rebuilds.
            # It is left out at the value the artifacts before it were made with (metadata omit_value,
            # else the default), so a later change of its default cannot pass old artifacts off as new.
            f.metadata.get("key_name", f.name): _jsonable(getattr(obj, f.name))
            for f in dataclasses.fields(obj)
            if f.metadata.get("cache", True)
            and not (f.metadata.get("omit_default") and getattr(obj, f.name) == f.metadata.get("omit_value", f.default))
        }
        resolved = getattr(obj, "resolved_defaults", None)
        if callable(resolved):  # defaults a config resolves late, by what it meets: their values are the key's too
            extra = resolved()
            if extra:
                out["resolved"] = _jsonable(extra)
        return out
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in sorted(obj.items())}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, (str, int, float, bool)):
        return obj
    return repr(obj)


_PLAIN = (str, int, float, bool)


def key_form(config: Any) -> Any:
    """`config` as `config_key` hashes it (plain JSON values; fields with metadata cache=False left out).
    Keys that embed one config in many items can compute this once: `config_key` of a structure holding
    `key_form(c)` equals that of the structure holding `c`."""
    return _jsonable(config)


def config_key(config: Any, version: str = "1") -> str:
    """A short stable hash of a config dataclass (fields with metadata cache=False are left out,
    e.g. the torch device, which does not change results)."""
    blob = json.dumps({"v": version, "config": _jsonable(config)}, sort_keys=True)
    return hashlib.sha1(blob.encode()).hexdigest()[:12]


def atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """Call `write(tmp_path)` then rename tmp_path onto `path` (atomic on POSIX). A file-system failure
    (no such folder, read-only, disk full) is an InputError naming `path`; the old file stays intact
    and no temporary is left behind."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}{path.suffix}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write(tmp)
        os.replace(tmp, path)
    except OSError as exc:
        raise InputError(f"{path}: cannot write ({exc.strerror or exc})") from exc
    finally:
        with contextlib.suppress(OSError):
            if tmp.exists():
                tmp.unlink()


def cached(
    directory: Path,
    stage: str,
    config: Any,
    compute: Callable[[], T],
    save: Callable[[T, Path], None],
    load: Callable[[Path], T],
    ext: str = "npz",
    version: str = "1",
) -> tuple[T, bool]:
    """Load `<directory>/<stage>-<key>.<ext>` if present, else compute, save atomically and return.

    Returns (value, hit) where hit says whether the cache was used.
    """
    path = Path(directory) / f"{stage}-{config_key(config, version)}.{ext}"
    if path.exists():
        return load(path), True
    value = compute()
    atomic_write(path, lambda tmp: save(value, tmp))
    return value, False


def json_default(obj: Any) -> Any:
    """`json.dumps(default=...)` for NumPy scalars and arrays (NumPy 2 scalars are not JSON numbers)."""
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def save_arrays(
    path: str | Path,
    schema: str,
    version: int,
    arrays: dict[str, np.ndarray],
    meta: dict | None = None,
    compress: bool = True,
) -> None:
    """Write `arrays` and the JSON metadata `{"schema", "version", **meta}` to an .npz at `path`
    (the caller makes it atomic, e.g. through `atomic_write` or `cached`)."""
    blob = json.dumps({"schema": schema, "version": int(version), **(meta or {})}, sort_keys=True, default=json_default)
    out = {k: np.asarray(v) for k, v in arrays.items()}
    out[META_KEY] = np.frombuffer(blob.encode(), dtype=np.uint8)
    save = np.savez_compressed if compress else np.savez
    save(path, **out)  # type: ignore[arg-type]  # numpy stubs type **arrays as its allow_pickle flag


def load_arrays(
    path: str | Path,
    schema: str,
    versions: tuple[int, ...],
    keys: tuple[str, ...] | None = None,
    optional: tuple[str, ...] = (),
) -> tuple[dict[str, np.ndarray], dict]:
    """(arrays, metadata) of a file written by `save_arrays` with `schema` and one of `versions`.
    `keys` reads only those arrays (an .npz member is decompressed only when read), and `optional`
    those of them an older version may lack (left out of the result where absent)."""
    try:
        with np.load(path, allow_pickle=False) as d:
            if META_KEY not in d.files:
                raise ArtifactError(f"{path}: unversioned {schema} artifact (written by every9d < 0.2); {REBUILD_HINT}")
            meta = json.loads(d[META_KEY].tobytes().decode())
            if meta.get("schema") != schema:
                raise ArtifactError(f"{path}: a {meta.get('schema')!r} artifact, expected {schema!r}")
            if meta.get("version") not in versions:
                raise ArtifactError(
                    f"{path}: {schema} version {meta.get('version')} is not one this every9d reads "
                    f"({', '.join(map(str, versions))}); {REBUILD_HINT}"
                )
            names = [k for k in d.files if k != META_KEY] if keys is None else list(keys)
            missing = [k for k in names if k not in d.files and k not in optional]
            if missing:
                raise ArtifactError(f"{path}: {schema} artifact lacks {', '.join(missing)}; {REBUILD_HINT}")
            return {k: d[k] for k in names if k in d.files}, meta
    except ArtifactError:
        raise
    except (OSError, ValueError, KeyError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ArtifactError(f"{path}: not a readable {schema} artifact ({exc}); {REBUILD_HINT}") from exc


def save_json(path: str | Path, schema: str, version: int, payload: dict) -> None:
    """Write `{"schema", "version", **payload}` as JSON to `path`, atomically."""
    blob = json.dumps({"schema": schema, "version": int(version), **payload}, sort_keys=True, default=json_default)
    atomic_write(Path(path), lambda tmp: None if tmp.write_text(blob) is None else None)


def load_json(path: str | Path, schema: str, versions: tuple[int, ...]) -> dict:
    """The payload of a file written by `save_json` with `schema` and one of `versions`."""
    try:
        d = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ArtifactError(f"{path}: not a readable {schema} file ({exc})") from exc
    if not isinstance(d, dict) or d.get("schema") != schema:
        raise ArtifactError(f"{path}: not a {schema!r} file")
    if d.get("version") not in versions:
        raise ArtifactError(f"{path}: {schema} version {d.get('version')} is not one this every9d reads ({versions})")
    return d


# ---- models: one cache per process ---------------------------------------------------------------
_MODELS: dict[str, Any] = {}


def shared_model(kind: str, key: Any, load: Callable[[], T]) -> T:
    """The model `load()` returns, loaded once per process for (kind, key).

    `key` is anything `config_key` can hash (names, paths, options, device). Workers keep their models
    between tasks, so a pool of N workers loads each network N times in all, not once per video.
    """
    k = f"{kind}:{config_key(key)}"
    if k not in _MODELS:
        _MODELS[k] = load()
    return _MODELS[k]


def loaded_models() -> list[str]:
    """Keys of the models this process holds (for tests and diagnostics)."""
    return sorted(_MODELS)


def clear_models() -> None:
    _MODELS.clear()
