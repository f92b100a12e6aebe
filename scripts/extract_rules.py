#!/usr/bin/env python
"""Generate src/every9d/orientation/rules.json from the paper's supplementary section "Orientations".

Run once, then check the JSON in; the package never reads the paper at runtime:

    .venv/bin/python scripts/extract_rules.py /work/shared/seed/000_b14fee034fb07af7.txt

The section has lines `\\noindent "name": definition` (43 directions under three subsection headings)
and lines `\\noindent LEFT a, BACK b, TOP c: cat1, cat2, ...` (95 rules). Whether a direction is signed
("direction") or unsigned ("axis") is not marked up in the paper; KINDS below records the decision
taken from each definition sentence, and the script fails if a name is missing from it.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections import Counter
from pathlib import Path

from every9d.orientation.rules import normalize_name  # the same matching key as at runtime

SECTION_START = r"\section{Orientations}"
SECTION_END = r"\section{Manual Labor}"

GROUPS = {
    "Intrinsic directions.": "intrinsic",
    "Extrinsic object-user directions.": "object-user",
    "Extrinsic object-user-object directions.": "object-user-object",
}

AXIS, DIRECTION = "axis", "direction"
# Decided from the definitions: "Axis of ...", "... and downward/forward/backward", "... axis ...",
# and the two-sided relations (left/right hands, squeezing, toward-and-away) are unsigned.
KINDS = {
    # intrinsic
    "move backward": DIRECTION,
    "move upward": DIRECTION,
    "move backward and forward": AXIS,
    "contain or support upward": DIRECTION,
    # The paper's sentence says "Direction upwards ..." but the name and the example (hourglass) are
    # two-sided: an axis.
    "contain or support upward and downward": AXIS,
    "cover upward": DIRECTION,
    "cover upward and downward": AXIS,
    "entry backward": DIRECTION,
    "stand upward": DIRECTION,
    "stand upward downward": AXIS,
    "face backward": DIRECTION,
    "sprout upward": DIRECTION,
    "sprout upward and downward": AXIS,
    "stem upward": DIRECTION,
    "winding axis": AXIS,
    "flow backward": DIRECTION,
    "flow backward and forward": AXIS,
    "unwinding extension backward": DIRECTION,
    "eyelet axis": AXIS,
    "toward mount backward": DIRECTION,
    "toward and away from mount backward": AXIS,
    "toward mount upward": DIRECTION,
    # object-user
    "away from user": DIRECTION,
    "away from user fingers": DIRECTION,
    "toward and away from user": AXIS,
    "user upward": DIRECTION,
    "user backward": DIRECTION,
    "user upward and downward": AXIS,
    "user lying axis head feet": AXIS,
    "user forward and backward": AXIS,
    "along grab two hands left right": AXIS,
    "along grab two hands away from function": DIRECTION,
    "along grab one hand": AXIS,
    "along grab one hand toward function": DIRECTION,
    "along stand grab one hand grab away from function": DIRECTION,
    "along grab two fingers toward function": DIRECTION,
    "hand fingers": DIRECTION,
    "hand back": DIRECTION,
    # object-user-object
    "away from object": DIRECTION,
    # "Direction of point away and toward another object" (racket): both faces, so an axis.
    "toward and away from object": AXIS,
    "object upward": DIRECTION,
    "object squeeze": AXIS,
    "object squeeze back": DIRECTION,
}

# Spellings a rule (or a user) may use for a defined name. The paper's rule lines all use the
# defined names verbatim; the one irregular name ("stand upward downward", without "and") gets the
# regular spelling as an alias so both resolve.
ALIASES = {
    "stand upward and downward": "stand upward downward",
}

DEF_RE = re.compile(r'^\\noindent\s+"([^"]+)":\s*(.+?)\s*$')
RULE_RE = re.compile(r"^\\noindent\s+LEFT\s+(.+?),\s*BACK\s+(.+?),\s*TOP\s+(.+?):\s*(.+?)\s*$")
SUB_RE = re.compile(r"^\\subsection\{(.+)\}\s*$")


def resolve(name: str, defined: set[str]) -> str | None:
    name = " ".join(name.split())
    if name == "-":
        return None
    name = ALIASES.get(name, name)
    if name not in defined:
        raise SystemExit(f"rule direction {name!r} is not one of the defined directions")
    return name


def extract(text: str) -> dict:
    start = text.index(SECTION_START)
    end = text.index(SECTION_END, start)
    lines = text[start:end].splitlines()
    group = None
    directions, rules = [], []
    for line in lines:
        m = SUB_RE.match(line.strip())
        if m:
            # The paper writes en dashes in prose only; headings use ASCII hyphens.
            group = GROUPS.get(m.group(1).replace("\u2013", "-"))
            continue
        m = DEF_RE.match(line.strip())
        if m:
            if group is None:
                raise SystemExit(f"direction {m.group(1)!r} outside a direction subsection")
            name = " ".join(m.group(1).split())
            if name not in KINDS:
                raise SystemExit(f"no kind decided for direction {name!r}")
            directions.append({"name": name, "group": group, "kind": KINDS[name], "definition": m.group(2)})
            continue
        m = RULE_RE.match(line.strip())
        if m:
            rules.append(m.groups())
    defined = {d["name"] for d in directions}
    if set(KINDS) != defined:
        raise SystemExit(f"KINDS and the paper disagree: {sorted(set(KINDS) ^ defined)}")
    out_rules = []
    for index, (left, back, top, cats) in enumerate(rules):
        categories = [" ".join(c.split()) for c in cats.split(",") if c.strip()]
        out_rules.append(
            {
                "index": index,
                "left": resolve(left, defined),
                "back": resolve(back, defined),
                "top": resolve(top, defined),
                "categories": categories,
            }
        )
    all_cats = [c for r in out_rules for c in r["categories"]]
    counts = Counter(normalize_name(c) for c in all_cats)
    dup = sorted({c for c in all_cats if counts[normalize_name(c)] > 1})
    if dup:  # rule_for must be a function: a category in two rules would need a decision here
        raise SystemExit(f"categories in more than one rule (after name normalisation): {dup}")
    return {
        "source": "Every9D paper, supplementary section 'Orientations' (generated by scripts/extract_rules.py)",
        "notes": [
            "Rule 'index' is the 0-based position of the rule in the paper.",
            f"The paper says 1067 categories; its 95 lists hold {len(all_cats)} names, "
            f"{len(counts)} distinct after name normalisation; no category is in two rules "
            "(checked by the script, which refuses to write the file otherwise).",
            "Category names are the paper's spelling of LVIS names (underscores and parentheses "
            "dropped, e.g. 'mouse computer equipment' for LVIS 'mouse_(computer_equipment)').",
            "'kind' (direction = signed, axis = unsigned) was decided from each definition sentence.",
        ],
        "directions": directions,
        "aliases": ALIASES,
        "rules": out_rules,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("paper", type=Path, help="the paper's text (LaTeX source)")
    default_out = Path(__file__).resolve().parents[1] / "src/every9d/orientation/rules.json"
    ap.add_argument("--out", type=Path, default=default_out)
    args = ap.parse_args(argv)
    data = extract(args.paper.read_text(encoding="utf-8"))
    args.out.write_text(json.dumps(data, indent=1, ensure_ascii=False) + "\n", encoding="utf-8")
    n_cat = sum(len(r["categories"]) for r in data["rules"])
    print(f"{len(data['directions'])} directions, {len(data['rules'])} rules, {n_cat} category names -> {args.out}")
    print(data["notes"][1])
    return 0


if __name__ == "__main__":
    sys.exit(main())
