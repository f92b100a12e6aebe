"""Cross-category orientation rules (paper supplementary "Orientations") and their symmetry groups.

`rules.rule_for(category)` gives a category's `Rule` (LEFT/BACK/TOP `AxisSpec`s);
`symmetry.group_for(category)` its `SymmetryGroup` (identity, C2, D2, Cinf, Cinf+flip or SO3).
"""

from every9d.orientation.rules import (
    AxisSpec,
    Direction,
    Rule,
    all_categories,
    all_rules,
    canonical_category,
    directions,
    rule_for,
)
from every9d.orientation.symmetry import SymmetryGroup, group_for, group_from_rule

__all__ = [
    "AxisSpec",
    "Direction",
    "Rule",
    "SymmetryGroup",
    "all_categories",
    "all_rules",
    "canonical_category",
    "directions",
    "group_for",
    "group_from_rule",
    "rule_for",
]
