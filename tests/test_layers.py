"""The layers (README "Layout"): no import cycle anywhere, and dependencies point down.

Every import is read from the source (module level and inside functions alike: a lazy import is still a
dependency), so a cycle or an upward import fails here whatever the import order at run time.
"""

from __future__ import annotations

import ast
from functools import cache
from pathlib import Path

import networkx as nx

from tests.paths import REPO

PACKAGES = ("agent", "sim_bridge", "bench")


def _module_of(path: Path) -> str:
    rel = path.relative_to(REPO).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _walk_runtime(tree):
    """Every node but the bodies of ``if TYPE_CHECKING:`` (annotations only, never imported at run time)."""
    todo = [tree]
    while todo:
        node = todo.pop()
        yield node
        if isinstance(node, ast.If) and getattr(node.test, "id", getattr(node.test, "attr", None)) == "TYPE_CHECKING":
            todo.extend(node.orelse)
            continue
        todo.extend(ast.iter_child_nodes(node))


@cache
def _imports() -> nx.DiGraph:
    """The import graph of the packages, read once on first use (not at collection: every xdist worker
    collects this file, one runs it)."""
    g = nx.DiGraph()
    mods = {_module_of(p): p for pkg in PACKAGES for p in (REPO / pkg).rglob("*.py")}
    for mod, path in mods.items():
        g.add_node(mod)
        is_pkg = path.name == "__init__.py"
        for node in _walk_runtime(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = mod.split(".") if is_pkg else mod.split(".")[:-1]
                    base = base[:len(base) - node.level + 1]
                    stem = ".".join(base + ([node.module] if node.module else []))
                else:
                    stem = node.module or ""
                names = [stem] + [f"{stem}.{a.name}" for a in node.names]
            else:
                continue
            for n in names:
                # the longest known module that the name is, or is inside
                parts = n.split(".")
                for k in range(len(parts), 0, -1):
                    cand = ".".join(parts[:k])
                    if cand in mods and cand != mod:
                        if not mods[cand].name == "__init__.py" or k == len(parts):
                            g.add_edge(mod, cand)
                        break
    return g


def test_no_import_cycles():
    cycles = list(nx.simple_cycles(_imports()))
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c + [c[0]]) for c in cycles[:5])


def _edges_from(prefix: str, to: tuple[str, ...]):
    return sorted((a, b) for a, b in _imports().edges if a.startswith(prefix) and b.startswith(to))


def test_the_core_imports_nothing_above_it():
    assert not _edges_from("agent.core", ("agent.adapters", "agent.runtime", "agent.fleet", "agent.cli",
                                          "sim_bridge", "bench"))


def test_the_simulator_imports_no_agent_runtime_cli_or_fleet():
    assert not _edges_from("sim_bridge", ("agent.runtime", "agent.cli", "agent.fleet"))


def test_the_agent_imports_no_simulator_or_bench_outside_the_cli():
    assert not [e for e in _edges_from("agent", ("sim_bridge", "bench")) if not e[0].startswith("agent.cli")]
