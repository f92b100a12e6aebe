"""Super-categories for the dataset's category distribution figure.

LVIS itself has no super-categories. uCO3D groups its LVIS categories into super-categories
(`sequence_annots.super_category`); an export uses that grouping when the data has it
(`ExportVideo.super_category`). For every other dataset the grouping is derived from the paper's
orientation rules: a category's group is named after the TOP direction of its rule, the direction
that says how the object is normally held or placed, with related directions merged:

| super-category            | TOP direction(s) of the rule                                            |
|---------------------------|-------------------------------------------------------------------------|
| standing objects          | stand upward, stand upward downward                                      |
| user-facing objects       | user upward, user upward and downward                                    |
| containers and supports   | contain or support upward, contain or support upward and downward       |
| vehicles and animals      | move upward                                                              |
| hand tools                | along grab one hand [toward function], along grab two fingers toward function,  |
|                           | along grab two hands away from function, hand fingers                    |
| plants and produce        | stem upward, sprout upward, sprout upward and downward                   |
| hanging and mounted       | toward mount upward, toward and away from mount backward                 |
| covers and caps           | cover upward, object upward                                              |
| rings and rolls           | winding axis, eyelet axis                                                |
| no defined top            | (TOP undefined: balls, cubes, wheels, blankets, ...)                     |

A category not in the rules is "unknown". The table is data (`TOP_GROUPS`); a TOP direction missing
from it falls back to "TOP: <direction>" so a new rule never breaks the figure.
"""

from __future__ import annotations

from every9d.errors import InputError

TOP_GROUPS: dict[str | None, str] = {
    "stand upward": "standing objects",
    "stand upward downward": "standing objects",
    "user upward": "user-facing objects",
    "user upward and downward": "user-facing objects",
    "contain or support upward": "containers and supports",
    "contain or support upward and downward": "containers and supports",
    "move upward": "vehicles and animals",
    "along grab one hand toward function": "hand tools",
    "along grab one hand": "hand tools",
    "along grab two fingers toward function": "hand tools",
    "along grab two hands away from function": "hand tools",
    "hand fingers": "hand tools",
    "stem upward": "plants and produce",
    "sprout upward": "plants and produce",
    "sprout upward and downward": "plants and produce",
    "toward mount upward": "hanging and mounted",
    "toward and away from mount backward": "hanging and mounted",
    "cover upward": "covers and caps",
    "object upward": "covers and caps",
    "winding axis": "rings and rolls",
    "eyelet axis": "rings and rolls",
    None: "no defined top",
}
UNKNOWN = "unknown"
DERIVED_SOURCE = "orientation rules (TOP direction)"


def super_category(category: str) -> str:
    """The rule-derived super-category of an LVIS category (see the module table)."""
    from every9d.orientation.rules import rule_for

    try:
        top = rule_for(category).top.name
    except InputError:
        return UNKNOWN
    return TOP_GROUPS.get(top, f"TOP: {top}")
