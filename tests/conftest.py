"""Shared pytest options: ``--soak`` runs the large property / fuzz sizes (marked ``soak``)."""

from __future__ import annotations

import pytest


def pytest_addoption(parser):
    parser.addoption("--soak", action="store_true", default=False,
                     help="run soak-size property, fuzz and scaling tests (slow)")


def pytest_collection_modifyitems(config, items):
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
    each on this 2-core machine. The workers then load them from the cache (about a second)."""
    if hasattr(config, "workerinput") or not config.getoption("numprocesses", None):
        return
    if config.getoption("help", False) or config.getoption("version", False) or config.getoption("collectonly", False):
        return
    import time

    t0 = time.perf_counter()
    _compile_kernels()
    config._ewr_kernels_s = time.perf_counter() - t0


def _compile_kernels() -> None:
    """The agent's warm-up (every kernel signature a flight uses), then one decision and margin re-check per
    planner on a fleet context, as the campaign's workers warm up (the fleet kernel, the threaded edges), and
    the campaign's compiled fly loop."""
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


def pytest_report_header(config):
    s = getattr(config, "_ewr_kernels_s", None)
    return None if s is None else f"numba kernels compiled or loaded in the controller: {s:.1f} s"
