"""The planning and estimation core is pure: no I/O, clocks, sockets, asyncio, env or logging setup.

It imports only itself (``agent.core.*``), the standard library's pure modules and its declared
third-party numerics; never the adapters, the runtime, the fleet, the CLIs or the simulator.
"""

from __future__ import annotations

import ast

from tests.paths import REPO

CORE = REPO / "agent" / "core"
ALLOWED = {"__future__", "dataclasses", "math", "typing", "enum", "heapq", "collections", "itertools",
           "functools", "operator", "numba", "filterpy", "numpy", "scipy", "networkx"}


def core_import_violations(root=CORE) -> list[str]:
    bad = []
    for path in sorted(root.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:  # relative import: stays inside the core only if it does not climb out
                    depth = len(path.relative_to(root).parts) - 1
                    if node.level > depth + 1:
                        bad.append(f"{path.relative_to(root)}: relative import climbs out of agent/core")
                    continue
                names = [node.module or ""]
            for n in names:
                top = n.split(".")[0]
                if n == "agent.core" or n.startswith("agent.core."):
                    continue
                if top not in ALLOWED:
                    bad.append(f"{path.relative_to(root)}: import {n}")
    return bad


def test_core_imports_only_the_core_and_pure_dependencies():
    bad = core_import_violations()
    assert not bad, bad


def test_purity_check_catches_an_import_of_the_runtime(tmp_path):
    """The check itself can fail: a core module importing the SQLite ledger or asyncio is reported."""
    (tmp_path / "sub").mkdir()
    (tmp_path / "ok.py").write_text("import numpy\nfrom agent.core.params import ModelParams\n")
    (tmp_path / "sub" / "bad.py").write_text("from agent.adapters.ledger import Ledger\nimport asyncio\n")
    bad = core_import_violations(tmp_path)
    assert bad == ["sub/bad.py: import agent.adapters.ledger", "sub/bad.py: import asyncio"]
