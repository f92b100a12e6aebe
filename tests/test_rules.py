"""The orientation rules data: counts, resolution of names, lookup and suggestions."""

import json
import re
from collections import Counter
from importlib import resources
from pathlib import Path

import pytest

from every9d.errors import InputError
from every9d.orientation import rules as R

# The paper's supplementary section "Orientations" (verbatim from shared/seed/000_b14fee034fb07af7.txt,
# from \section{Orientations} to the next \section), so the test runs on any machine.
PAPER = Path(__file__).parent / "fixtures" / "orientations_section.tex"


def test_direction_counts_per_group():
    ds = R.directions()
    assert len(ds) == 43
    assert len({d.name for d in ds}) == 43
    assert Counter(d.group for d in ds) == {"intrinsic": 22, "object-user": 16, "object-user-object": 5}
    assert all(d.definition.strip() for d in ds)


def test_direction_kinds_decided_from_definitions():
    kinds = {d.name: d.kind for d in R.directions()}
    axes = {n for n, k in kinds.items() if k == "axis"}
    assert axes == {
        "move backward and forward",
        "contain or support upward and downward",
        "cover upward and downward",
        "stand upward downward",
        "sprout upward and downward",
        "winding axis",
        "flow backward and forward",
        "eyelet axis",
        "toward and away from mount backward",
        "toward and away from user",
        "user upward and downward",
        "user lying axis head feet",
        "user forward and backward",
        "along grab two hands left right",
        "along grab one hand",
        "toward and away from object",
        "object squeeze",
    }
    # Every definition that starts with "Axis" is an axis; every name with "and" (two senses) too.
    for d in R.directions():
        if d.definition.startswith("Axis") or " and " in d.name:
            assert d.kind == "axis", d.name
    assert Counter(kinds.values()) == {"direction": 26, "axis": 17}


def test_rule_and_category_counts():
    rules = R.all_rules()
    assert len(rules) == 95
    assert [r.index for r in rules] == list(range(95))
    cats = R.all_categories()
    # The paper says 1067; its lists hold 1069 distinct names.
    assert len(cats) == 1069
    assert len({R.normalize_name(c) for c in cats}) == 1069
    assert all(len(r.categories) >= 1 for r in rules)


def test_every_category_resolves_to_its_rule():
    for rule in R.all_rules():
        for cat in rule.categories:
            assert R.rule_for(cat) is rule
            assert R.rule_for(cat.upper().replace(" ", "_")) is rule


def test_every_rule_direction_is_defined_and_spec_matches():
    by_name = {d.name: d for d in R.directions()}
    for rule in R.all_rules():
        for spec in rule.axes:
            if spec.kind == "undefined":
                assert spec.name is None and spec.definition is None
            else:
                d = by_name[spec.name]
                assert (spec.kind, spec.definition) == (d.kind, d.definition)
    # Only "cover upward and downward" is defined but used by no rule.
    used = {s.name for r in R.all_rules() for s in r.axes if s.name}
    assert set(by_name) - used == {"cover upward and downward"}


def test_direction_aliases_resolve():
    assert R.direction("stand upward and downward").name == "stand upward downward"
    assert R.direction("Stand_Upward-Downward").name == "stand upward downward"
    with pytest.raises(InputError, match="closest: .*stand upward"):
        R.direction("stand upwards")


def test_known_rules():
    mug = R.rule_for("mug")
    assert mug.text() == "LEFT -, BACK along stand grab one hand grab away from function, TOP stand upward"
    assert (mug.left.kind, mug.back.kind, mug.top.kind) == ("undefined", "direction", "direction")
    board = R.rule_for("chopping board")
    assert (board.left.name, board.back.name, board.top.name) == (
        "along grab two hands left right",
        None,
        "contain or support upward and downward",
    )
    assert R.rule_for("ball").text() == "LEFT -, BACK -, TOP -"
    assert R.rule_for("crawfish").index == 94 and R.rule_for("bench").index == 0


def test_name_normalisation_lvis_spellings():
    assert R.canonical_category("mouse_(computer_equipment)") == "mouse computer equipment"
    assert R.canonical_category("Ping-Pong_Ball") == "ping pong ball"
    assert R.canonical_category("  BUS (vehicle) ") == "bus vehicle"
    assert R.rule_for("tape_(sticky_cloth_or_paper)").top.name == "winding axis"


def test_unknown_category_suggests_closest():
    with pytest.raises(InputError, match=r"unknown category 'bottel'.*closest: bottle"):
        R.rule_for("bottel")
    with pytest.raises(InputError, match=r"closest: .*teddy bear"):
        R.rule_for("tedy_bear")
    with pytest.raises(InputError, match="unknown category 'zzzzqqq'"):
        R.rule_for("zzzzqqq")


def test_package_data_is_self_contained_and_matches_paper():
    raw = json.loads(resources.files("every9d.orientation").joinpath("rules.json").read_text())
    assert len(raw["directions"]) == 43 and len(raw["rules"]) == 95
    text = PAPER.read_text()
    # Independent count from the raw rule lines.
    lines = re.findall(r"^\\noindent LEFT .*?: (.*)$", text, flags=re.M)
    assert len(lines) == 95
    assert sum(len(l.split(",")) for l in lines) == 1069
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "extract_rules", Path(__file__).parents[1] / "scripts/extract_rules.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.extract(text) == raw  # the checked-in file is exactly what the script generates


def test_a_folder_name_matches_its_category_by_case_separators_and_plural():
    from every9d.orientation.rules import canonical_category, match_category

    cases = {
        "mug": "mug",
        "Mugs": "mug",
        "Teddy-Bears": "teddy bear",
        "teddy_bear": "teddy bear",
        "Boxes": "box",
        "cherries": "cherry",
        "knives": "knife",
        "chairs": "chair",
    }
    for folder, category in cases.items():
        assert match_category(folder) == category == canonical_category(category), folder
    assert match_category("stuff") is None and match_category("IMG_0412") is None
    assert match_category("ss") is None  # too short to be a plural of anything
