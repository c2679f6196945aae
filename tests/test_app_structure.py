"""The layering rules, read from the source: the app's modules import each other without a
cycle (lazy imports inside functions included: a lazy import only hides a cycle), and the
library never imports the app.

Only ``if TYPE_CHECKING:`` blocks are left out: they never run.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def imported_names(path: Path, module: str) -> dict[str, int]:
    """Every module name an ``import`` in the file can load (anywhere in it, but for
    ``if TYPE_CHECKING:`` bodies), with the first line that imports it. ``from a import b``
    gives both ``a`` and ``a.b`` (``b`` may be a submodule)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found: dict[str, int] = {}

    def add(name: str, line: int) -> None:
        found.setdefault(name, line)

    class Visitor(ast.NodeVisitor):
        def visit_If(self, node: ast.If) -> None:
            if _is_type_checking(node.test):
                for stmt in node.orelse:
                    self.visit(stmt)
                return
            self.generic_visit(node)

        def visit_Import(self, node: ast.Import) -> None:
            for alias in node.names:
                add(alias.name, node.lineno)

        def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
            if node.level:
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            add(target, node.lineno)
            for alias in node.names:
                add(f"{target}.{alias.name}", node.lineno)

    Visitor().visit(tree)
    return found


def import_graph(root: Path, package: str) -> dict[str, dict[str, int]]:
    """``{module: {imported module of the same package: line}}`` for every module under ``root/package``."""
    files = {_module_name(p, root): p for p in sorted((root / package).rglob("*.py"))}
    graph: dict[str, dict[str, int]] = {}
    for mod, path in files.items():
        graph[mod] = {m: line for m, line in imported_names(path, mod).items() if m in files and m != mod}
    return graph


def find_cycle(graph: dict[str, dict[str, int]]) -> list[str] | None:
    """One cycle of the graph as ``[a, b, …, a]`` (None: there is none); depth-first, colours."""
    colour: dict[str, int] = {}  # 1: on the current path, 2: finished
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        colour[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, {})):
            if colour.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in colour and (cycle := visit(nxt)) is not None:
                return cycle
        path.pop()
        colour[node] = 2
        return None

    for node in sorted(graph):
        if node not in colour and (cycle := visit(node)) is not None:
            return cycle
    return None


def _describe(cycle: list[str], graph: dict[str, dict[str, int]]) -> str:
    return " → ".join(f"{a} (line {graph[a][b]})" for a, b in zip(cycle, cycle[1:])) + f" → {cycle[-1]}"


def test_find_cycle_reports_a_lazy_cycle(tmp_path: Path) -> None:
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from .sub import b\n")
    (pkg / "sub" / "b.py").write_text("def f():\n    from ..c import g\n")
    (pkg / "c.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from pkg import a\n"
                              "else:\n    x = 1\n\ndef g():\n    import pkg.a\n")
    graph = import_graph(tmp_path, "pkg")
    assert graph["pkg.sub.b"] == {"pkg.c": 2}
    cycle = find_cycle(graph)
    assert cycle == ["pkg.a", "pkg.sub.b", "pkg.c", "pkg.a"]
    assert "pkg.c (line 8)" in _describe(cycle, graph)
    (pkg / "c.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from pkg import a\n")
    assert find_cycle(import_graph(tmp_path, "pkg")) is None  # a type-only import is no cycle


def test_app_imports_have_no_cycle() -> None:
    graph = import_graph(ROOT, "app")
    assert len(graph) > 30 and "app.session" in graph and "app.panels.review" in graph
    assert "app.panels.base" in graph["app.panels.review"]  # the walk sees the real imports
    cycle = find_cycle(graph)
    assert cycle is None, f"import cycle in app/: {_describe(cycle, graph)}"


def test_library_never_imports_the_app() -> None:
    bad = []
    for path in sorted((ROOT / "dfpe").rglob("*.py")):
        mod = _module_name(path, ROOT)
        for name, line in imported_names(path, mod).items():
            if name == "app" or name.startswith("app."):
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {name}")
    assert len(list((ROOT / "dfpe").rglob("*.py"))) > 20
    assert not bad, "dfpe/ imports the app: " + "; ".join(bad)
