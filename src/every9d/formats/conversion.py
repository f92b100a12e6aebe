"""What the dataset adapters share: category names mapped onto the paper's rules, and their output.

Every adapter of `every9d.formats` turns a benchmark's own files into evaluator records (the JSONL of
`every9d.evaluation.evaluator`: image_id, category, R cam_from_obj in the OpenCV camera with the
LEFT/BACK/TOP object frame, optional t and extent) and a `Conversion` report. A benchmark's category
name is looked up in (1) the user's mapping, (2) the adapter's built-in table, (3) the rules themselves
(`orientation.rules.canonical_category`); objects of categories without a rule are skipped and
counted by category, never silently dropped.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from every9d.errors import InputError
from every9d.orientation.rules import canonical_category


@dataclass
class Conversion:
    """Records plus what was left out and why (`skipped`: reason -> count; `unmapped`: category -> count)."""

    records: list[dict] = field(default_factory=list)
    skipped: Counter = field(default_factory=Counter)
    unmapped: Counter = field(default_factory=Counter)

    def summary(self) -> str:
        parts = [f"{len(self.records)} records"]
        for reason, n in sorted(self.skipped.items()):
            parts.append(f"{n} skipped ({reason})")
        if self.unmapped:
            cats = ", ".join(f"{c} ({n})" for c, n in self.unmapped.most_common(10))
            parts.append(
                f"{sum(self.unmapped.values())} skipped: no orientation rule for {cats}"
                f"{' ...' if len(self.unmapped) > 10 else ''} (give --category-map)"
            )
        return "; ".join(parts)

    def write(self, path: str | Path) -> Path:
        path = Path(path)
        if not self.records:
            raise InputError(f"{path}: nothing to write ({self.summary()})")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text("".join(json.dumps(r) + "\n" for r in self.records))
        except OSError as exc:
            raise InputError(f"{path}: cannot write ({exc.strerror or exc})") from None
        return path


def load_category_map(path: str | Path | None) -> dict[str, str]:
    """A JSON object {benchmark category: rule category} (None -> {})."""
    if path is None:
        return {}
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(f"--category-map {path}: cannot read a JSON object ({exc})") from None
    if not isinstance(data, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in data.items()):
        raise InputError(f'--category-map {path}: expected {{"benchmark name": "rule category", ...}}')
    return data


def rule_category(name: str, user: dict[str, str], builtin: dict[str, str]) -> str | None:
    """The rule spelling of a benchmark's category, or None if no rule covers it."""
    for candidate in (user.get(name), builtin.get(name), name, name.replace("_", " ")):
        if candidate is None:
            continue
        try:
            return canonical_category(candidate)
        except InputError:
            if candidate == user.get(name):
                raise InputError(f"--category-map: {name!r} -> {candidate!r} is not a category of the rules") from None
    return None
