"""The pipeline's configuration: one typed `PipelineConfig` with a section per stage.

A workspace stores only the overrides a user gave (`every9d init --set SECTION.FIELD=VALUE`, `--config
FILE`), as JSON; `PipelineConfig.from_dict` turns them into the dataclasses, so a default changed in a
later every9d applies to fields nobody set. Unknown sections or fields, and invalid values, are errors
naming the field (before anything runs).
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from every9d.alignment.config import AlignConfig
from every9d.alignment.consistency import ConsistencyConfig
from every9d.alignment.multi import MultiConfig
from every9d.clustering.kmeans import KMeansConfig
from every9d.clustering.references import ReferenceConfig
from every9d.data.options import LoaderOptions
from every9d.errors import InputError
from every9d.features.config import FeatureConfig
from every9d.reconstruction.alpha_shape import SurfaceConfig
from every9d.reconstruction.config import ReconstructionConfig

# Fields renamed since workspaces began storing their overrides: (section, old name) -> new name. A
# workspace's stored overrides are migrated when it is opened (schema 7, `migrate_overrides`); a user's
# --set or --config naming an old field is told the new name.
RENAMED: dict[tuple[str, str], str] = {
    ("alignment", "alpha"): "appearance_weight",  # the alpha shape's radius is surface.alpha
    # five settings counted frames under three names; each now says which frames it counts
    ("data", "frame_stride"): "load_stride",
    ("data", "max_frames"): "load_frames",
    ("reconstruction", "n_frames"): "sample_frames",
    ("features", "max_frames"): "projection_frames",
}


def migrate_overrides(overrides: dict) -> dict:
    """`overrides` ({section: {field: value}}) with every renamed field under its new name (a copy)."""
    out = json.loads(json.dumps(overrides or {}))
    for (section, old), new in RENAMED.items():
        fields = out.get(section)
        if isinstance(fields, dict) and old in fields:
            value = fields.pop(old)
            fields.setdefault(new, value)
    return out


@dataclass(frozen=True)
class PipelineConfig:
    """Every stage's settings. Sections: data (what the loaders read), reconstruction, surface, features,
    alignment, multi (references tried per video), consistency (the cluster cycle checks), kmeans,
    references (how a cluster's medoid is refined into its reference by alignment)."""

    data: LoaderOptions = field(default_factory=LoaderOptions)
    reconstruction: ReconstructionConfig = field(default_factory=ReconstructionConfig)
    surface: SurfaceConfig = field(default_factory=SurfaceConfig)
    features: FeatureConfig = field(default_factory=FeatureConfig)
    alignment: AlignConfig = field(default_factory=AlignConfig)
    multi: MultiConfig = field(default_factory=MultiConfig)
    consistency: ConsistencyConfig = field(default_factory=ConsistencyConfig)
    kmeans: KMeansConfig = field(default_factory=KMeansConfig)
    references: ReferenceConfig = field(default_factory=ReferenceConfig)

    def __post_init__(self):
        if self.alignment.visibility and self.surface.seen_resolution is None:
            raise InputError(
                "alignment.visibility=true needs the surfaces' seen volumes: set surface.seen_resolution (e.g. 32)"
            )

    @classmethod
    def sections(cls) -> list[str]:
        return [f.name for f in dataclasses.fields(cls)]

    @classmethod
    def from_dict(cls, overrides: dict | None, where: str = "--config") -> PipelineConfig:
        """The defaults with `overrides` ({section: {field: value}}; nested dicts build nested dataclasses)."""
        overrides = overrides or {}
        if not isinstance(overrides, dict):
            raise InputError(f"{where}: expected a JSON object of sections, got {type(overrides).__name__}")
        unknown = sorted(set(overrides) - set(cls.sections()))
        if unknown:
            raise InputError(f"{where}: unknown section(s) {', '.join(unknown)}; expected {', '.join(cls.sections())}")
        for (section, old), new in RENAMED.items():
            if isinstance(overrides.get(section), dict) and old in overrides[section]:
                raise InputError(f"{where} {section}.{old}: renamed to {section}.{new}")
        types = {f.name: f.default_factory for f in dataclasses.fields(cls)}  # type: ignore[misc]
        built = {name: build_config(type(types[name]()), overrides.get(name, {}), f"{where} {name}") for name in types}  # type: ignore[operator]
        return cls(**built)


_SCALARS = (bool, int, float, str)


def _scalar_types(tp: Any) -> tuple[type, ...] | None:
    """The scalar types a field annotated `tp` accepts (bool, int, float, str, optionally `| None`);
    None for every other annotation (Literal, tuples, dicts, dataclasses: checked where they are built)."""
    if tp in _SCALARS:
        return (int, float) if tp is float else (tp,)
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        rest = [a for a in args if a is not type(None)]
        if len(rest) == 1 and rest[0] in _SCALARS:
            inner = _scalar_types(rest[0])
            return None if inner is None else (*inner, type(None))
    return None


def _check_scalar(cls: type, name: str, tp: Any, value: Any, where: str) -> None:
    """A JSON scalar of the wrong type (`"maybe"` for a bool, `0.5` for an int) is an error naming the field,
    not a truthy string that a stage reads later."""
    want = _scalar_types(tp)
    if want is None:
        return
    ok = isinstance(value, want) and not (isinstance(value, bool) and bool not in want)
    if not ok:
        names = " or ".join("null" if t is type(None) else t.__name__ for t in want if not (t is int and float in want))
        raise InputError(f"{where}.{name}: {cls.__name__}.{name} expects {names}, got {value!r}")


def build_config(cls: type, overrides: dict, where: str) -> Any:
    """An instance of dataclass `cls` with `overrides` (nested dicts build nested dataclasses); an unknown
    field is an error naming `where`."""
    if not isinstance(overrides, dict):
        raise InputError(f"{where}: expected a JSON object of {cls.__name__} fields, got {type(overrides).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(overrides) - set(fields))
    if unknown:
        raise InputError(f"{where}: unknown {cls.__name__} field(s) {', '.join(unknown)}; known: {', '.join(fields)}")
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for name, value in overrides.items():
        f = fields[name]
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default  # type: ignore[misc]
        if dataclasses.is_dataclass(default) and isinstance(value, dict):
            value = build_config(type(default), value, f"{where}.{name}")
        else:
            _check_scalar(cls, name, hints.get(name), value, where)
        kwargs[name] = value
    try:
        return cls(**kwargs)
    except TypeError as exc:
        raise InputError(f"{where}: {exc}") from exc


def load_config_file(path: str | Path | None) -> dict:
    """The overrides in a `--config` JSON file (validated now, not in the middle of a stage)."""
    if path is None:
        return {}
    p = Path(path)
    try:
        config = json.loads(p.read_text())
    except OSError as exc:
        raise InputError(f"--config {p}: cannot read ({exc})") from exc
    except json.JSONDecodeError as exc:
        raise InputError(f"--config {p}: line {exc.lineno}: not valid JSON ({exc.msg})") from exc
    PipelineConfig.from_dict(config, f"--config {p}")
    return config


def parse_overrides(settings: list[str], base: dict | None = None) -> dict:
    """Merge `SECTION.FIELD[.SUBFIELD]=VALUE` settings into an overrides dict (values parsed as JSON where
    they parse, e.g. `32`, `true`, `null`, `{"path": "/models/dinov3"}`, else strings)."""
    config = json.loads(json.dumps(base or {}))
    for item in settings:
        key, sep, raw = item.partition("=")
        parts = key.strip().split(".")
        if not sep or len(parts) < 2 or not all(parts):
            raise InputError(f"--set {item!r}: expected SECTION.FIELD=VALUE, e.g. reconstruction.backend=colmap")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        node = config
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise InputError(f"--set {item!r}: {part} is not a section")
        node[parts[-1]] = value
    PipelineConfig.from_dict(config, "--set")
    return config
