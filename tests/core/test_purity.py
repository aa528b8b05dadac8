"""The planning and estimation core is pure: no I/O, clocks, sockets, asyncio, env or logging setup."""

from __future__ import annotations

import ast
from pathlib import Path

CORE = Path(__file__).resolve().parents[2] / "agent" / "core"
ALLOWED = {"__future__", "dataclasses", "math", "typing", "enum", "heapq", "collections", "itertools",
           "functools", "operator", "numba", "filterpy", "numpy", "scipy", "networkx", "agent"}


def test_core_imports_only_pure_modules():
    bad = []
    for path in sorted(CORE.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                names = [node.module or ""]
            for n in names:
                top = n.split(".")[0]
                if top not in ALLOWED or n.startswith(("agent.config", "agent.cli")):
                    bad.append(f"{path.name}: import {n}")
    assert not bad, bad
