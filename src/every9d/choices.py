"""Named choices: the one registry type behind every "pick an implementation by name" option, and the
check of `Literal`-typed config fields.

A `Registry` maps names to lazily imported implementations ("module:attribute", imported on first
use, so heavy dependencies load only when chosen). An entry can be marked **experimental**: code
that exists but has never run end to end (e.g. a backend whose package or weights were never
available); it stays selectable, and `--help` and error messages list it apart from the others.
"""

from __future__ import annotations

import dataclasses
import importlib
import types
import typing
from dataclasses import dataclass
from typing import Any, Literal, get_args, get_origin

from every9d.errors import InputError


@dataclass(frozen=True)
class Entry:
    name: str
    target: str  # "module:attribute", or "module" for the module itself
    summary: str
    experimental: bool = False


class Registry:
    """Implementations of one kind by name (`what` names the kind in messages, e.g. "feature backend")."""

    def __init__(self, what: str, option: str):
        self.what = what
        self.option = option  # the config field / CLI option that selects it, for messages
        self._entries: dict[str, Entry] = {}

    def add(self, name: str, target: str, summary: str, experimental: bool = False) -> None:
        self._entries[name] = Entry(name, target, summary, experimental)

    def names(self, experimental: bool = True) -> list[str]:
        return [n for n, e in self._entries.items() if experimental or not e.experimental]

    def entry(self, name: str) -> Entry:
        if name not in self._entries:
            raise InputError(f"{self.option}: unknown {self.what} {name!r}; expected {self.describe()}")
        return self._entries[name]

    def __contains__(self, name: object) -> bool:
        return name in self._entries

    def get(self, name: str) -> Any:
        """The implementation registered under `name` (imports its module)."""
        module, _, attr = self.entry(name).target.partition(":")
        loaded = importlib.import_module(module)
        return getattr(loaded, attr) if attr else loaded

    def describe(self) -> str:
        """ "a, b or c (experimental, never run end to end: d, e)" for help texts and errors."""
        stable = self.names(experimental=False)
        text = " or ".join([", ".join(stable[:-1]), stable[-1]] if len(stable) > 1 else stable)
        exp = [n for n in self._entries if self._entries[n].experimental]
        return text + (f" (experimental, never run end to end: {', '.join(exp)})" if exp else "")


def check_literals(obj: Any) -> None:
    """Check every `Literal[...]`-typed field of a dataclass instance (also inside `X | None`);
    a value outside the choices is an InputError naming `Class.field` and the choices."""
    cls = type(obj)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(obj):
        choices = _literal_choices(hints.get(f.name))
        if choices is None:
            continue
        value = getattr(obj, f.name)
        if value not in choices:
            raise InputError(f"{cls.__name__}.{f.name}: expected one of {', '.join(map(repr, choices))}, got {value!r}")


def _literal_choices(tp: Any) -> tuple | None:
    if tp is None:
        return None
    if get_origin(tp) is Literal:
        return get_args(tp)
    if get_origin(tp) not in (typing.Union, types.UnionType):
        return None
    args = get_args(tp)
    lits = [a for a in args if get_origin(a) is Literal]
    if not lits:
        return None
    out = [v for a in lits for v in get_args(a)]
    return tuple(out + ([None] if type(None) in args else []))
