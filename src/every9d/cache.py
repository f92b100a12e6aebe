"""Per-video artifact cache keyed by a stage's config: a config change recomputes, a rerun doesn't.

An artifact lives at `<dir>/<stage>-<key>.<ext>` where `key` hashes the stage's config dataclass
(and a stage version). Writes go to a temporary file first and are renamed into place, so a
process killed mid-write never leaves a half-written artifact that a rerun would trust.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path
from typing import Any, Callable, TypeVar

T = TypeVar("T")


def _jsonable(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj) if f.metadata.get("cache", True)}
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in sorted(obj.items())}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, (str, int, float, bool)) or obj is None:
        return obj
    return repr(obj)


def config_key(config: Any, version: str = "1") -> str:
    """A short stable hash of a config dataclass (fields with metadata cache=False are left out,
    e.g. the torch device, which does not change results)."""
    blob = json.dumps({"v": version, "config": _jsonable(config)}, sort_keys=True)
    return hashlib.sha1(blob.encode()).hexdigest()[:12]


def atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """Call `write(tmp_path)` then rename tmp_path onto `path` (atomic on POSIX)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}{path.suffix}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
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
