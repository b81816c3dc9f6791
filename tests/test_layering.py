"""The dependency rule of the README's Layout section, checked on every import statement
(module level and inside functions) of the package."""
import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "shert_addon"
BLENDER_MODULES = {"bpy", "mathutils", "bpy_extras", "bmesh", "gpu"}
# layer -> the package's own layers it may import (besides itself)
ALLOWED = {
    "core": set(),
    "blender": {"core"},
    "services": {"core", "blender"},
    "devkit": {"core", "blender", "services"},
    "ui": {"services"},
    "cli": {"services", "devkit"},
    "__init__": {"ui", "cli"},
    "__main__": {"cli"},
}


def layer_of(path: Path) -> str:
    rel = path.relative_to(PACKAGE)
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def imported_modules(path: Path, source: str | None = None):
    """(line, absolute dotted name) of every import in ``path`` (or in ``source`` as if it
    were that file)."""
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    package = list(rel.parts[:-1])  # a module's package; __init__ is its own package
    for node in ast.walk(ast.parse(path.read_text() if source is None else source)):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                stem = ".".join(base + ([node.module] if node.module else []))
                if node.module:
                    yield node.lineno, stem
                else:
                    for alias in node.names:
                        yield node.lineno, f"{stem}.{alias.name}"
            else:
                yield node.lineno, node.module


FILES = sorted(PACKAGE.rglob("*.py"))


@pytest.mark.parametrize("path", FILES, ids=[str(p.relative_to(PACKAGE)) for p in FILES])
def test_imports_follow_the_layers(path):
    layer = layer_of(path)
    allowed = ALLOWED[layer] | {layer}
    bad = []
    for line, name in imported_modules(path):
        top = name.split(".")[0]
        if layer == "core" and top in BLENDER_MODULES:
            bad.append(f"line {line}: core imports {name}")
        if top == "shert_addon":
            parts = name.split(".")
            target = parts[1] if len(parts) > 1 else "__init__"
            if target not in allowed:
                bad.append(f"line {line}: {layer} imports {name}")
    assert not bad, "; ".join(bad)


def test_every_layer_is_known():
    assert {layer_of(p) for p in FILES} <= set(ALLOWED)


def test_the_checker_resolves_relative_imports():
    """A nested relative import is resolved to the module it names (so a violation shows)."""
    source = "def f():\n    from ..blender.io import export_objects\n    from . import common\n"
    names = [n for _, n in imported_modules(PACKAGE / "ui" / "op_register.py", source)]
    assert names == ["shert_addon.blender.io", "shert_addon.ui.common"]
