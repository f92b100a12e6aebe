"""Each module imports only downward: geometry knows nothing of the pipeline (docs/architecture.md)."""

import ast
from pathlib import Path

import every9d

# Bottom to top; a module may import from its own layer and the ones before it.
LAYERS = [
    "errors",
    "choices",
    "cache",
    "geometry",
    "orientation",
    "formats",
    "evaluation",
    "data",
    "reconstruction",
    "features",
    "alignment",
    "clustering",
    "loop",
    "pipeline",
    "tools",
    "export",
    "model",
    "demo",
    "cli",
]


def upward_imports(root: Path) -> list[str]:
    rank = {name: i for i, name in enumerate(LAYERS)}
    found = []
    for path in sorted(root.rglob("*.py")):
        layer = path.relative_to(root).parts[0].removesuffix(".py")
        if layer not in rank:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                continue
            for name in names:
                parts = name.split(".")
                if parts[0] == "every9d" and len(parts) > 1 and rank.get(parts[1], -1) > rank[layer]:
                    found.append(f"{path.relative_to(root)}:{node.lineno}: {layer} imports {name}")
    return found


def test_every_layer_is_known_and_imports_only_downward():
    root = Path(every9d.__file__).parent
    tops = {
        p.name.removesuffix(".py")
        for p in root.iterdir()
        if p.suffix == ".py" or (p.is_dir() and (p / "__init__.py").exists())
    }
    assert tops - {"__init__"} <= set(LAYERS), f"add new top-level modules to LAYERS: {sorted(tops - set(LAYERS))}"
    assert upward_imports(root) == []


def test_checker_sees_an_upward_import(tmp_path):
    (tmp_path / "geometry").mkdir()
    (tmp_path / "geometry" / "x.py").write_text("from every9d.pipeline.stages import run_align\n")
    assert upward_imports(tmp_path) == ["geometry/x.py:1: geometry imports every9d.pipeline.stages"]


def module_imports(root: Path) -> dict[str, set[str]]:
    """Module name -> the every9d modules (and module.attribute names) it imports anywhere, lazily too."""
    out = {}
    for path in root.rglob("*.py"):
        name = ".".join(path.relative_to(root.parent).with_suffix("").parts).removesuffix(".__init__")
        found = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("every9d"):
                found |= {node.module} | {f"{node.module}.{a.name}" for a in node.names}
            elif isinstance(node, ast.Import):
                found |= {a.name for a in node.names if a.name.startswith("every9d")}
        out[name] = found
    return out


def test_no_two_modules_import_each_other():
    """Within a layer too: two modules that import each other (even in a function or for type checking)
    are one concern split in two, or a lower one reaching up."""
    mods = module_imports(Path(every9d.__file__).parent)
    pairs = {
        tuple(sorted((a, b)))
        for a, imported in mods.items()
        for b in imported
        if b in mods and b != a and a in mods[b] and not (a.startswith(b + ".") or b.startswith(a + "."))
    }
    assert pairs == set()


# Names one module per layer may share by convention: each stage's config and backend registry.
PER_LAYER_NAMES = {"config.py", "backends.py"}


def shared_module_names(root: Path) -> dict[str, list[str]]:
    """Module file names used by more than one module, except the per-layer conventions and the CLI's
    and the pipeline stages' modules, which are named after what they drive (cli/views.py shows
    tools/views.py; pipeline/stages/align.py runs alignment/align.py)."""
    seen: dict[str, list[str]] = {}
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root)
        if path.name == "__init__.py" or path.name in PER_LAYER_NAMES or rel.parts[0] == "cli":
            continue
        if rel.parts[:2] == ("pipeline", "stages"):
            continue
        seen.setdefault(path.name, []).append(str(rel))
    return {name: paths for name, paths in seen.items() if len(paths) > 1}


def test_modules_are_named_by_what_they_hold(tmp_path):
    assert shared_module_names(Path(every9d.__file__).parent) == {}
    (tmp_path / "data").mkdir()
    (tmp_path / "tools").mkdir()
    (tmp_path / "data" / "frames.py").write_text("")
    (tmp_path / "tools" / "frames.py").write_text("")
    (tmp_path / "tools" / "config.py").write_text("")
    (tmp_path / "data" / "config.py").write_text("")
    assert shared_module_names(tmp_path) == {"frames.py": ["data/frames.py", "tools/frames.py"]}
