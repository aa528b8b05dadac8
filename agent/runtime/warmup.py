"""Warm start: run the decision path once off the event loop so no JIT compilation happens in flight.

The planning kernels are numba functions compiled with ``cache=True``: the first call in a process
compiles them (tens of seconds on a fresh install) or loads them from the on-disk cache (about a
second). :func:`warm_planner` makes exactly the calls a real decision and a margin re-check make, on
the agent's own graph with a calm, unconverged wind, so that every type signature the flight needs is
ready. The agent runs it in a worker thread before it opens the link.
"""

from __future__ import annotations

import threading

from agent.core.planners import EWRPlanner
from agent.core.step import StepContext, UavObservation

_lock = threading.Lock()


def warm_planner(graph, windows, params, scenario, cfg) -> None:
    """One EWR decision and one margin re-check on ``graph`` (results discarded)."""
    from agent.core.pipeline import decision_inputs

    with _lock:   # several agents in one process: one compiles, the others then find it done
        depot = int(scenario.depot)
        goal = next((int(c) for a in scenario.assignment for c in a), None)
        est = {"t_s": 1.0, "north_m_s": 0.0, "east_m_s": 0.0, "eps_m_s": 1.0, "tau_s": 0.0, "converged": False,
               "variability_m_s": 1.0}
        wind = decision_inputs(graph, params, est, graph.ne_m[depot], cfg.wind_map, None)
        e_max = params.uav.battery_capacity_wh
        planner = EWRPlanner()
        _warm_estimator(params, cfg)
        for phase, payload_kg, g in (("outbound_loaded", params.uav.payload_kg, goal), ("return_unloaded", 0.0, None)):
            obs = UavObservation(0, 1.0, depot, g, phase, payload_kg, e_max, params.margin.soc_error_frac * e_max)
            ctx = StepContext(graph, params, 1.0, wind, windows, energy_limit_wh=2 * e_max)
            planner.start_leg(0)
            d = planner.decide(ctx, obs)
            if int(graph.out_ptr[depot + 1]) > int(graph.out_ptr[depot]):
                ctx.margin_terms(obs, [d.edge if d.edge is not None else int(graph.out_ptr[depot])])


def _warm_estimator(params, cfg) -> None:
    """Feed a throwaway estimator a few seconds of hovering telemetry (lazy imports, scipy set-up)."""
    from agent.config import estimator_params
    from agent.core.estimation.estimator import WindEstimator

    est = WindEstimator(estimator_params(params, cfg.link.vehicle_sysid))
    sysid = cfg.link.vehicle_sysid
    for k in range(1, 60):
        t = 0.1 * k
        est.position(t, 0.5, -0.5, 30.0, sysid=sysid)
        est.attitude(t, 0.01, -0.02, 0.3, sysid=sysid)
        if k % 5 == 0:
            est.wind(t, 90.0, 5.0, sysid=sysid)
            est.estimate(t)


def prewarm(cfg=None, params=None) -> float:
    """Warm the kernels for this process synchronously, before any event loop runs (``ewr agent``, the
    benchmark); the kernels' type signatures do not depend on the graph, so one scenario warms them all.
    Returns the wall seconds it took."""
    import time

    from agent.adapters.toml_config import load_model_params
    from agent.core.scenario import generate_scenario
    from agent.core.step import graph_and_windows
    from agent.config import AgentConfig

    import gc

    t0 = time.perf_counter()
    cfg = cfg or AgentConfig()
    params = params or load_model_params()
    sc = generate_scenario(cfg.scenario.customers, cfg.scenario.uavs, seed=cfg.scenario.seed)
    graph, windows = graph_and_windows(sc)
    warm_planner(graph, windows, params, sc, cfg)
    # a compile leaves millions of objects behind: collect them now, and move the survivors out of the
    # collector's reach, so that no full collection walks them later inside the event loop
    gc.collect()
    gc.freeze()
    return time.perf_counter() - t0
