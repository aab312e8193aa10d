"""The package's import structure: no import cycle (imports inside functions count too), the library
never imports the command line, and the planner never imports Pyro."""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "delip_pyro"


def module_files(root: Path = PACKAGE) -> dict[str, Path]:
    """Every module of the package by dotted name (a package by its own name, for its ``__init__``)."""
    out = {}
    for path in sorted(root.rglob("*.py")):
        parts = list(path.relative_to(root.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = path
    return out


def imported_names(name: str, path: Path) -> list[tuple[str, int]]:
    """``(absolute dotted name, line)`` of everything ``path`` imports, at any depth of its code; a
    ``from X import Y`` yields ``X.Y`` (resolved to ``X`` later when ``Y`` is not a module)."""
    is_package = path.name == "__init__.py"
    package = name if is_package else name.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[: len(anchor) - (node.level - 1)]
                base = ".".join(anchor + ([node.module] if node.module else []))
            found += [(f"{base}.{alias.name}", node.lineno) for alias in node.names]
    return found


def import_graph(modules: dict[str, Path]) -> dict[str, dict[str, int]]:
    """``{module: {imported module of the package: line}}``; importing a package counts as importing
    its ``__init__``, and ``from X import name`` of a non-module as importing ``X``."""
    graph = {}
    for name, path in modules.items():
        edges = {}
        for target, line in imported_names(name, path):
            while target and target not in modules:
                target = target.rpartition(".")[0]
            if target and target != name:
                edges.setdefault(target, line)
        graph[name] = edges
    return graph


def find_cycle(graph: dict[str, dict[str, int]]) -> list[str] | None:
    """One cycle of ``graph`` as ``[a, b, ..., a]``, or None (depth-first search)."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in graph[node]:
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        path.pop()
        state[node] = 2
        return None

    for node in graph:
        if node not in state and (cycle := visit(node)):
            return cycle
    return None


@pytest.fixture(scope="module")
def graph():
    return import_graph(module_files())


def test_the_graph_sees_the_package_and_its_imports(graph):
    assert {"delip_pyro", "delip_pyro.cli", "delip_pyro.inference.training", "delip_pyro.planning.pomcp"} <= set(graph)
    # a module-level relative import, and one inside a function
    assert "delip_pyro.planning.simulator" in graph["delip_pyro.planning.pomcp"]
    assert "delip_pyro.inference.guide" in graph["delip_pyro.inference.loading"]


def test_find_cycle_names_a_cycle_and_accepts_a_tree():
    assert find_cycle({"a": {"b": 1}, "b": {"c": 1}, "c": {"a": 1}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b": 1, "c": 1}, "b": {"c": 1}, "c": {}}) is None


def test_relative_imports_resolve_and_a_package_import_is_its_init(tmp_path):
    pkg = tmp_path / "p"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("from .sub import thing\n")
    (pkg / "sub" / "__init__.py").write_text("thing = 1\n")
    (pkg / "sub" / "leaf.py").write_text("def f():\n    from .. import sub\n    from ..sub import leaf\n")
    graph = import_graph(module_files(pkg))
    assert graph == {"p": {"p.sub": 1}, "p.sub": {}, "p.sub.leaf": {"p.sub": 2}}


def test_no_import_cycles(graph):
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_only_the_command_line_imports_the_command_line(graph):
    bad = [(m, line) for m, edges in graph.items() if not m.startswith("delip_pyro.cli") and m != "delip_pyro.__main__"
           for t, line in edges.items() if t == "delip_pyro.cli" or t.startswith("delip_pyro.cli.")]
    assert not bad, f"library modules import delip_pyro.cli: {bad}"


def test_the_planner_never_imports_pyro():
    modules = module_files()
    bad = [(name, line) for name, path in modules.items() if name.startswith("delip_pyro.planning")
           for target, line in imported_names(name, path) if target == "pyro" or target.startswith("pyro.")]
    assert not bad, f"planning modules import pyro: {bad}"
