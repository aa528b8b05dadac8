"""The lean companion install: `ewr agent` needs none of the extras, and a missing extra is one line naming it.

The extras' packages are hidden from a subprocess by a meta-path finder that refuses them (a real
`pip install .` in a fresh venv is checked by hand; see the commit): what the agent imports is what a
companion computer without [fleet], [sim], [campaign] or [mavsdk] can import.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap

from tests.paths import REPO

EXTRAS_ONLY = ("matplotlib", "distributed", "dask", "zenoh", "mavsdk", "cryptography")

BLOCKER = textwrap.dedent(f"""
    import sys
    class _Lean:
        def find_spec(self, name, path=None, target=None):
            if name.split('.')[0] in {EXTRAS_ONLY!r}:
                raise ImportError(f"lean install: no module named {{name!r}}")
            return None
    sys.meta_path.insert(0, _Lean())
    from agent.cli.main import main
    try:
        rc = main(sys.argv[1:])
    except SystemExit as exc:
        rc = exc.code or 0
    bad = sorted(m for m in sys.modules if m.split('.')[0] in {EXTRAS_ONLY!r} + ('sim_bridge', 'bench'))
    print('IMPORTED', bad)
    sys.exit(rc)
""")


def _ewr(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", BLOCKER, *argv], cwd=REPO, capture_output=True, text=True,
                          timeout=120)


def test_agent_help_needs_no_extra_and_imports_no_simulator():
    r = _ewr("agent", "--help")
    assert r.returncode == 0, r.stderr
    assert "--mavlink" in r.stdout
    assert "IMPORTED []" in r.stdout, r.stdout.splitlines()[-1]


LEAN_IMPORTS = BLOCKER[:BLOCKER.index("from agent.cli.main")] + textwrap.dedent("""
    import agent.runtime.agent, agent.cli.replay, agent.cli.agent, agent.core.planners
    bad = sorted(m for m in sys.modules if m.split('.')[0] in %r + ('sim_bridge', 'bench'))
    print('IMPORTED', bad)
""") % (EXTRAS_ONLY,)


def test_agent_core_and_runtime_import_without_extras():
    r = subprocess.run([sys.executable, "-c", LEAN_IMPORTS],
                       cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "IMPORTED []" in r.stdout, r.stdout


def test_a_missing_extra_is_one_line_naming_it():
    r = _ewr("coordinator", "--config", "configs/fleet.toml")
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = [x for x in r.stderr.splitlines() if x.strip()]
    assert len(lines) == 1 and "pip install 'ewr[fleet]'" in lines[0], r.stderr
