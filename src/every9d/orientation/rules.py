"""The paper's cross-category orientation rules as data (supplementary section "Orientations").

`rules.json` (package data, generated once by `scripts/extract_rules.py` from the paper) holds the 43
direction names with their definition sentences and kinds, and the 95 rules `LEFT a, BACK b, TOP c`
with their LVIS categories. Each of a, b, c is undefined, a signed **direction** (e.g. "stand upward")
or an unsigned **axis** (e.g. "winding axis"); the object frame is +x LEFT, +y BACK, +z TOP.

Category names are matched ignoring case, spaces, underscores, hyphens, parentheses and apostrophes,
so the LVIS spelling "mouse_(computer_equipment)" finds the paper's "mouse computer equipment".
"""

from __future__ import annotations

import difflib
import json
import re
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources

from every9d.errors import InputError

AXES = ("left", "back", "top")
KINDS = ("undefined", "direction", "axis")

_SEPARATORS = re.compile(r"[\s_\-()'.,]+")


def normalize_name(name: str) -> str:
    """Matching key of a category or direction name: lower case without separators."""
    return _SEPARATORS.sub("", str(name).lower())


@dataclass(frozen=True)
class Direction:
    """One of the paper's 43 named directions.

    `group` is "intrinsic", "object-user" or "object-user-object"; `kind` is "direction" (signed) or
    "axis" (unsigned: both signs are the same orientation).
    """

    name: str
    group: str
    kind: str
    definition: str


@dataclass(frozen=True)
class AxisSpec:
    """What a rule says about one object axis: `kind` in KINDS; `name`/`definition` None if undefined."""

    kind: str
    name: str | None = None
    definition: str | None = None

    @property
    def defined(self) -> bool:
        return self.kind != "undefined"

    def label(self) -> str:
        """The direction name, or "-" if undefined (the paper's notation)."""
        return self.name if self.name is not None else "-"


@dataclass(frozen=True)
class Rule:
    """A rule `LEFT a, BACK b, TOP c` (`index` = 0-based position in the paper) and its categories."""

    index: int
    left: AxisSpec
    back: AxisSpec
    top: AxisSpec
    categories: tuple[str, ...]

    @property
    def axes(self) -> tuple[AxisSpec, AxisSpec, AxisSpec]:
        """(left, back, top), matching object-frame columns x, y, z."""
        return (self.left, self.back, self.top)

    def text(self) -> str:
        return f"LEFT {self.left.label()}, BACK {self.back.label()}, TOP {self.top.label()}"


@lru_cache(maxsize=1)
def _data() -> dict:
    raw = resources.files("every9d.orientation").joinpath("rules.json").read_text(encoding="utf-8")
    return json.loads(raw)


@lru_cache(maxsize=1)
def _directions() -> dict[str, Direction]:
    return {d["name"]: Direction(d["name"], d["group"], d["kind"], d["definition"]) for d in _data()["directions"]}


def directions() -> list[Direction]:
    """The 43 directions in the paper's order."""
    return list(_directions().values())


def direction(name: str) -> Direction:
    """Look up a direction by name (or a listed alias); unknown -> InputError with suggestions."""
    table = _directions()
    by_key = {normalize_name(n): n for n in table}
    by_key.update({normalize_name(a): canon for a, canon in _data()["aliases"].items()})
    key = normalize_name(name)
    if key in by_key:
        return table[by_key[key]]
    close = difflib.get_close_matches(str(name), list(table), n=5, cutoff=0.5)
    raise InputError(f"unknown direction {name!r}; closest: {', '.join(close) or 'none'}")


def _axis_spec(name: str | None) -> AxisSpec:
    if name is None:
        return AxisSpec("undefined")
    d = direction(name)
    return AxisSpec(d.kind, d.name, d.definition)


@lru_cache(maxsize=1)
def _rules() -> tuple[Rule, ...]:
    return tuple(
        Rule(r["index"], _axis_spec(r["left"]), _axis_spec(r["back"]), _axis_spec(r["top"]), tuple(r["categories"]))
        for r in _data()["rules"]
    )


@lru_cache(maxsize=1)
def _category_index() -> dict[str, tuple[str, Rule]]:
    index: dict[str, tuple[str, Rule]] = {}
    for rule in _rules():
        for cat in rule.categories:
            key = normalize_name(cat)
            if key in index:  # the extraction script guarantees this never happens; fail loudly if edited
                raise RuntimeError(f"rules.json: category {cat!r} is in rules {index[key][1].index} and {rule.index}")
            index[key] = (cat, rule)
    return index


def all_rules() -> list[Rule]:
    """The 95 rules in the paper's order."""
    return list(_rules())


def all_categories() -> list[str]:
    """Every category name (the paper's spelling), in rule order."""
    return [c for r in _rules() for c in r.categories]


def canonical_category(category: str) -> str:
    """The paper's spelling of `category` (see `rule_for` for the matching)."""
    return _lookup(category)[0]


def _singular_forms(word: str) -> list[str]:
    """English singulars a plural folder name may stand for: mugs -> mug, boxes -> box, cherries -> cherry,
    knives -> knife (each tried in turn; the first that is a category wins)."""
    w = word.lower()
    out = []
    if w.endswith("ies") and len(w) > 4:
        out.append(w[:-3] + "y")
    if w.endswith("ves") and len(w) > 4:
        out += [w[:-3] + "fe", w[:-3] + "f"]
    if w.endswith("es") and len(w) > 3:
        out.append(w[:-2])
    if w.endswith("s") and not w.endswith("ss") and len(w) > 2:
        out.append(w[:-1])
    return out


def match_category(name: str) -> str | None:
    """The paper's category a free-form name (a folder of clips) means, or None: matched ignoring case,
    spaces, underscores, hyphens and brackets, then as a plural of its last word ("coffee_mugs")."""
    index = _category_index()
    key = normalize_name(name)
    if key in index:
        return index[key][0]
    words = [w for w in re.split(r"[\s_\-()]+", str(name).lower()) if w]
    if words:
        for single in _singular_forms(words[-1]):
            k = normalize_name("".join([*words[:-1], single]))
            if k in index:
                return index[k][0]
    return None


def rule_for(category: str) -> Rule:
    """The rule of an LVIS category, matched ignoring case, spaces, underscores, hyphens and brackets.

    Raises InputError naming the closest known categories when the name is unknown.
    """
    return _lookup(category)[1]


def _lookup(category: str) -> tuple[str, Rule]:
    index = _category_index()
    key = normalize_name(category)
    if key in index:
        return index[key]
    # Suggest on the readable spelling: underscores/brackets become spaces.
    readable = " ".join(re.sub(r"[_\-()]+", " ", str(category).lower()).split())
    close = difflib.get_close_matches(readable, all_categories(), n=5, cutoff=0.6)
    hint = f"; closest: {', '.join(close)}" if close else ""
    raise InputError(f"unknown category {category!r} (not in the paper's orientation rules){hint}")
