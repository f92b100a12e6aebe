"""`every9d rules`: show a category's orientation rule and symmetry group, or list them all."""

from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    @app.command("rules")
    def rules_command(
        category: str | None = typer.Argument(None, help="LVIS category name (case, spaces, underscores ignored)."),
        list_all: bool = typer.Option(
            False, "--list", help="Print every category, tab-separated: name, LEFT, BACK, TOP, symmetry group."
        ),
    ) -> None:
        """Print the orientation rule of CATEGORY: each axis's kind and definition, and its symmetry group."""
        from every9d.errors import InputError
        from every9d.orientation.rules import all_rules, canonical_category, rule_for
        from every9d.orientation.symmetry import group_from_rule

        if list_all:
            if category is not None:
                raise InputError("give either a CATEGORY or --list, not both")
            for rule in all_rules():
                group = group_from_rule(rule).name
                for cat in rule.categories:
                    print("\t".join([cat, rule.left.label(), rule.back.label(), rule.top.label(), group]))
            return
        if category is None:
            raise InputError("give a CATEGORY (e.g. `every9d rules mug`) or --list")
        rule = rule_for(category)
        group = group_from_rule(rule)
        print(f"{canonical_category(category)}: rule {rule.index} of 95: {rule.text()}")
        for axis, spec in zip(("LEFT", "BACK", "TOP"), rule.axes):
            if spec.defined:
                print(f"  {axis:4s} {spec.kind:9s} {spec.name!r}: {spec.definition}")
            else:
                print(f"  {axis:4s} undefined")
        print(f"  symmetry group: {group.name}")
        print(f"  categories with this rule: {len(rule.categories)}")
