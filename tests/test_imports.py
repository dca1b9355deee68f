"""The package's module-level import graph has no cycle.

Every ``import`` and ``from ... import`` of an ``emfusion`` module anywhere in a module's
source counts (top level, inside functions, under ``TYPE_CHECKING``): a function-level
import is a dependency too, only a deferred one. ``from emfusion.a import b`` is an edge to
the module ``emfusion.a.b`` when that is a module, else to ``emfusion.a``; importing a
package's submodule does not count as importing the package's other modules.
"""

from __future__ import annotations

import ast
from pathlib import Path

import emfusion

ROOT = Path(emfusion.__file__).parent


def _modules() -> dict[str, Path]:
    out = {}
    for p in ROOT.rglob("*.py"):
        parts = ("emfusion",) + p.relative_to(ROOT).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


def import_graph() -> dict[str, set[str]]:
    """module -> the emfusion modules it imports (ast over emfusion/**/*.py)."""
    mods = _modules()

    def owner(name: str) -> str | None:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    graph = {}
    for m, p in mods.items():
        pkg = m if p.name == "__init__.py" else m.rpartition(".")[0]
        deps = set()
        for node in ast.walk(ast.parse(p.read_text(), str(p))):
            if isinstance(node, ast.Import):
                deps.update(owner(a.name) for a in node.names if a.name.startswith("emfusion"))
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:  # relative import
                    up = pkg.split(".")[:len(pkg.split(".")) - node.level + 1]
                    base = ".".join(up + ([base] if base else []))
                if base == "emfusion" or base.startswith("emfusion."):
                    for a in node.names:
                        full = f"{base}.{a.name}"
                        deps.add(full if full in mods else owner(base))
        graph[m] = deps - {m, None}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_graph_is_read():
    g = import_graph()
    # known edges, one top-level and one function-level, so an empty graph cannot pass
    assert "emfusion.smoother.graph" in g["emfusion.smoother.online"]
    assert "emfusion.frontend.pipeline" in g["emfusion.smoother.batch"]
    assert len(g) > 100


def test_cycles_are_found():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycles():
    found = cycles(import_graph())
    assert not found, "import cycles: " + "; ".join(" <-> ".join(c) for c in found)
