"""The package's imports point one way: no module of hvd_adapters/ imports, through any chain of
the package's own modules, the module it is imported from.

The graph is read from the source (`ast`), nothing is imported. Two graphs: the imports a module
runs when it is imported (module level, class bodies, top-level `if`/`try`), and those plus the
imports inside its functions (a lazy import closes a circle as soon as the function runs).
Imports under `if TYPE_CHECKING:` count too: they never run, but a module that names another's
type for its annotations depends on it as much as one that calls it (a shared type belongs in a
module below both, or in a Protocol).
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "hvd_adapters"


def _module_names(package: Path) -> dict[str, Path]:
    names = {}
    for path in sorted(package.rglob("*.py")):
        parts = list(path.relative_to(package.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        names[".".join(parts)] = path
    return names


def _import_statements(body: list[ast.stmt], in_functions: bool) -> list[ast.stmt]:
    found: list[ast.stmt] = []
    for node in body:
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            found.append(node)
        elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            if in_functions:
                found += [n for n in ast.walk(node) if isinstance(n, (ast.Import, ast.ImportFrom))]
        else:
            for block in ("body", "orelse", "finalbody", "handlers"):
                found += _import_statements(getattr(node, block, []), in_functions)
    return found


def import_graph(package: Path, in_functions: bool) -> dict[str, set[str]]:
    """{module: the package's modules it imports}. `from a import b` is an edge to a.b when that
    is a module, to a otherwise."""
    modules = _module_names(package)
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        here = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
        targets: set[str] = set()
        for node in _import_statements(tree.body, in_functions):
            if isinstance(node, ast.Import):
                targets |= {alias.name for alias in node.names if alias.name in modules}
                continue
            base = node.module or ""
            if node.level:  # relative: from .x import y
                parent = here[: len(here) - (node.level - 1)]
                base = ".".join(parent + ([node.module] if node.module else []))
            for alias in node.names:
                if f"{base}.{alias.name}" in modules:
                    targets.add(f"{base}.{alias.name}")
                elif base in modules:
                    targets.add(base)
        targets.discard(name)
        graph[name] = targets
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The circles (a -> b -> ... -> a): for every module in one, the shortest circle through it,
    each circle written once, from its first module in sorted order."""
    found: list[list[str]] = []
    for start in sorted(graph):
        # the modules `start` reaches that also reach `start` share its circles
        group = {m for m in _reachable(graph, start) if start in _reachable(graph, m)}
        if not group:
            continue
        circle = _circle_through(graph, start, group | {start})[:-1]
        first = circle.index(min(circle))
        circle = circle[first:] + circle[:first]
        if [*circle, circle[0]] not in found:
            found.append([*circle, circle[0]])
    return found


def _reachable(graph: dict[str, set[str]], start: str) -> set[str]:
    out: set[str] = set()
    todo = list(graph[start])
    while todo:
        m = todo.pop()
        if m not in out:
            out.add(m)
            todo += graph.get(m, ())
    return out


def _circle_through(graph: dict[str, set[str]], start: str, group: set[str]) -> list[str]:
    """The shortest path start -> ... -> start inside `group` (breadth first)."""
    paths = [[start]]
    while paths:
        path = paths.pop(0)
        for nxt in sorted(graph[path[-1]] & group):
            if nxt == start:
                return [*path, start]
            if nxt not in path:
                paths.append([*path, nxt])
    raise AssertionError(f"{start} is in no circle of {sorted(group)}")


def _report(found: list[list[str]]) -> str:
    return "import circles:\n" + "\n".join("  " + " -> ".join(c) for c in found)


def test_the_package_module_level_imports_form_no_cycle():
    found = cycles(import_graph(PACKAGE, in_functions=False))
    assert not found, _report(found)


def test_imports_inside_functions_form_no_cycle_either():
    found = cycles(import_graph(PACKAGE, in_functions=True))
    assert not found, _report(found)


def test_a_lazy_import_that_closes_a_circle_is_found(tmp_path):
    """The checker itself: `a` imports `b` at module level, `b` imports `a` inside a function,
    `c` imports `a` only for type checking, and `a` imports `c` for type checking too."""
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from typing import TYPE_CHECKING\n"
                              "from pkg import b\n"
                              "if TYPE_CHECKING:\n    from pkg import c\n")
    (pkg / "b.py").write_text("def f():\n    from pkg.a import x\n    return x\n")
    (pkg / "c.py").write_text("from typing import TYPE_CHECKING\n"
                              "if TYPE_CHECKING:\n    from pkg import a\n"
                              "from . import b\n")
    # the type-only imports a <-> c close a circle at module level already
    assert cycles(import_graph(pkg, in_functions=False)) == [["pkg.a", "pkg.c", "pkg.a"]]
    assert cycles(import_graph(pkg, in_functions=True)) == [["pkg.a", "pkg.b", "pkg.a"],
                                                            ["pkg.a", "pkg.c", "pkg.a"]]
    assert import_graph(pkg, in_functions=True)["pkg.c"] == {"pkg.a", "pkg.b"}
