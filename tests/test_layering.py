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
        if layer not in ("blender", "ui") and top in BLENDER_MODULES:
            bad.append(f"line {line}: {layer} imports {name} (only blender/ and ui/ know Blender's data)")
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


def _module_of(name: str) -> str | None:
    """The package's own module (dotted) a dotted import name lands in: the longest prefix that
    is a file (a name imported from a module is that module)."""
    parts = name.split(".")
    while parts:
        path = PACKAGE.parent.joinpath(*parts)
        if path.with_suffix(".py").is_file() or (path / "__init__.py").is_file():
            return ".".join(parts)
        parts = parts[:-1]
    return None


def import_graph() -> dict[str, set[str]]:
    """module -> the package's modules it imports (at module level or inside functions)."""
    graph = {}
    for path in FILES:
        rel = path.relative_to(PACKAGE.parent).with_suffix("")
        me = ".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)
        targets = {_module_of(n) for _, n in imported_modules(path) if n.split(".")[0] == "shert_addon"}
        graph[me] = {t for t in targets if t and t != me and not me.startswith(t + ".")}  # not its own packages
    return graph


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected groups of more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                on.discard(w)
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                out.append(sorted(group))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_circles():
    """No two modules import each other, directly or around a loop (lazy imports included)."""
    assert circles(import_graph()) == []


def test_the_circle_finder_finds_one():
    assert circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


@pytest.mark.parametrize("layer", ["services", "ui", "cli"])
def test_front_and_orchestration_functions_are_short(layer):
    """No function of services/, ui/ or cli.py is longer than about 60 lines: one that is
    does several jobs (split it into named steps)."""
    long = []
    for path in FILES:
        if layer_of(path) != layer:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.end_lineno - node.lineno >= 65:
                long.append(f"{path.relative_to(PACKAGE)}:{node.name} ({node.end_lineno - node.lineno + 1} lines)")
    assert not long, long
