"""Shared pytest options: ``--soak`` runs the large property / fuzz sizes (marked ``soak``); under xdist the
test files go to the workers longest first (``tests/file_durations.json``)."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import pytest

FILE_DURATIONS = Path(__file__).with_name("file_durations.json")
UNKNOWN_FILE_S_PER_TEST = 0.3   # a file not in FILE_DURATIONS (a new one): its weight per collected test


def pytest_addoption(parser):
    parser.addoption("--soak", action="store_true", default=False,
                     help="run soak-size property, fuzz and scaling tests (slow)")
    parser.addoption("--record-file-durations", metavar="PATH", default=None,
                     help="write each test file's summed setup+call+teardown seconds to PATH (JSON), the "
                          "format of tests/file_durations.json")


def _longest_files_first(items) -> None:
    """Order the items by their file's recorded duration, longest first, each file's own order kept.

    pyproject runs ``-n 3 --dist loadfile --no-loadscope-reorder``: xdist hands whole files to the workers in
    collection order, so this is longest-processing-time-first scheduling and no 40 s file starts last to
    make the tail (xdist's own reorder sorts by test count, which put the one-test browser flight last).
    The durations only steer the order: a stale or missing entry costs time, never a result."""
    try:
        known = json.loads(FILE_DURATIONS.read_text())
    except (OSError, ValueError):
        return
    per_file: dict[str, list] = defaultdict(list)
    for it in items:
        per_file[it.nodeid.split("::")[0]].append(it)
    first = {f: i for i, f in enumerate(per_file)}

    def weight(f: str) -> float:
        s = known.get(f)
        return float(s) if isinstance(s, (int, float)) else UNKNOWN_FILE_S_PER_TEST * len(per_file[f])
    items[:] = [it for f in sorted(per_file, key=lambda f: (-weight(f), first[f])) for it in per_file[f]]


def pytest_collection_modifyitems(config, items):
    if hasattr(config, "workerinput"):      # the workers' collection is what xdist's scheduler distributes
        _longest_files_first(items)
    if config.getoption("--soak"):
        return
    skip = pytest.mark.skip(reason="soak size: run with --soak")
    for item in items:
        if "soak" in item.keywords:
            item.add_marker(skip)


@pytest.fixture
def soak(request) -> bool:
    return bool(request.config.getoption("--soak"))


def pytest_configure(config):
    """With xdist workers (pyproject's ``-n 3``): compile the numba kernels once, in the controller, before
    the workers start. On a clean clone the on-disk cache is empty and every worker (and every ``ewr agent``
    subprocess started before a cache file exists) would compile the same kernels at once: about 24 s of CPU
    each on this 2-core machine. The workers then load them from the cache (about a second). Meanwhile the
    bytecode is written once (:func:`_start_bytecode_pass`)."""
    if hasattr(config, "workerinput") or not config.getoption("numprocesses", None):
        return
    if config.getoption("help", False) or config.getoption("version", False) or config.getoption("collectonly", False):
        return
    import time

    t0 = time.perf_counter()
    bytecode = _start_bytecode_pass(config)
    _compile_kernels()
    config._ewr_kernels_s = time.perf_counter() - t0
    config._ewr_bytecode = _finish_bytecode_pass(bytecode)


BYTECODE_PASS_TIMEOUT_S = 180.0


def _run_dir(config) -> Path:
    """Where the run's paths are relative to: the rootdir for pyproject's testpaths, else the invocation dir."""
    if config.args_source == pytest.Config.ArgsSource.TESTPATHS:
        return Path(config.rootpath)
    return Path(config.invocation_params.dir)


def _stale_test_bytecode(config) -> bool:
    """True when a module under the run's paths has no bytecode newer than its source (pytest's
    assertion-rewritten one for test modules and conftests, the interpreter's for the others)."""
    import importlib.util

    try:
        from _pytest.assertion.rewrite import PYC_TAIL
    except ImportError:                       # another pytest: let the pass decide
        return True
    for arg in config.args:
        root = _run_dir(config) / arg.split("::")[0]
        for src in ([root] if root.is_file() else root.rglob("*.py")):
            if src.name.startswith("test_") or src.name == "conftest.py":
                pyc = src.parent / "__pycache__" / (src.name[:-3] + PYC_TAIL)
            else:
                pyc = Path(importlib.util.cache_from_source(str(src)))
            try:
                if pyc.stat().st_mtime < src.stat().st_mtime:
                    return True
            except (OSError, ValueError):
                return True
    return False


def _start_bytecode_pass(config):
    """Write the bytecode once, on the core the kernel compilation leaves idle, before the workers start.

    Without it (a clean clone, or PYTHONDONTWRITEBYTECODE=1 as on this machine's CI, where a clean clone
    never gets a .pyc) every worker rewrites and compiles all test modules at collection (about 15 s of
    CPU each, 6 s with the bytecode) and every ``ewr agent`` / ``python -m sim_bridge`` subprocess compiles
    the packages it imports. A ``pytest --collect-only`` of the same arguments writes pytest's
    assertion-rewritten bytecode of the test modules and conftests, ``compileall`` that of the packages;
    next to the numba cache files in the same ``__pycache__`` folders (git-ignored). Only a speed-up:
    if it fails or is late, the workers compile as before."""
    import os
    import subprocess
    import sys

    if not _stale_test_bytecode(config):
        return None
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    pkgs = [str(Path(config.rootpath, p)) for p in ("agent", "sim_bridge", "bench")]
    code = ("import compileall, sys, pytest; "
            f"[compileall.compile_dir(p, quiet=1) for p in {pkgs!r}]; "
            "sys.exit(pytest.main(sys.argv[1:]))")
    args = ["--collect-only", "-q", "-p", "no:cacheprovider", "-o", "addopts=", *config.args]
    try:
        return subprocess.Popen([sys.executable, "-c", code, *args], cwd=_run_dir(config), env=env,
                                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    except OSError:
        return None


def _finish_bytecode_pass(proc) -> str:
    import subprocess

    if proc is None:
        return "up to date"
    try:
        proc.wait(timeout=BYTECODE_PASS_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        return "timed out"
    return "written" if proc.returncode == 0 else f"pass exited {proc.returncode}"


def _compile_kernels() -> None:
    """The agent's warm-up (every kernel signature a flight uses), then one decision and margin re-check per
    planner on a fleet context, as the campaign's workers warm up, and the campaign's compiled fly loop."""
    import numpy as np

    from sim_bridge.vehicle.flight_kernel import warm_up as warm_flight

    warm_flight()

    from agent.adapters.toml_config import load_model_params
    from agent.core.planners import PLANNERS, make_planner
    from agent.core.planners.fleet import fleet_context, local_edge_wind
    from agent.core.scenario import generate_scenario
    from agent.core.step import UavObservation, graph_and_windows
    from agent.runtime.warmup import prewarm

    params = load_model_params()
    prewarm(params=params)
    sc = generate_scenario(10, 2, seed=1)
    g, win = graph_and_windows(sc)
    wind = local_edge_wind(g, (3.0, 1.0), 1.0, 2.0, g.ne_m[0], None)
    for m in PLANNERS:
        obs = UavObservation(0, 1.0, int(sc.depot), int(sc.assignment[0][0]), "outbound_loaded",
                             params.uav.payload_kg, 90.0, 2.0)
        ctx = fleet_context(g, params, 1.0, wind, win, [obs])
        d = make_planner(m).decide(ctx, obs)
        if d.edge is not None:
            ctx.margin_terms(obs, np.array([d.edge]))


_file_s: dict[str, float] = defaultdict(float)


def pytest_runtest_logreport(report):
    _file_s[report.nodeid.split("::")[0]] += report.duration


def pytest_sessionfinish(session):
    path = session.config.getoption("--record-file-durations")
    if path and not hasattr(session.config, "workerinput") and _file_s:
        Path(path).write_text(json.dumps({f: round(s, 1) for f, s in sorted(_file_s.items(), key=lambda x: -x[1])},
                                         indent=0) + "\n")


def pytest_report_header(config):
    s = getattr(config, "_ewr_kernels_s", None)
    return None if s is None else (f"numba kernels compiled or loaded in the controller: {s:.1f} s; "
                                   f"bytecode {config._ewr_bytecode}")
