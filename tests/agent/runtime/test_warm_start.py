"""Warm start (issue 13.6): the warm-up compiles every kernel signature a flight uses, and the loop-stall
monitor sees a blocked loop and tells computing from waiting."""

from __future__ import annotations

import asyncio
import time

from numba.core.registry import CPUDispatcher

import agent.core.kernels as K
import agent.core.planners.fleet_kernel as FK
from agent.adapters.toml_config import load_model_params
from agent.core.planners import EWRPlanner
from agent.core.scenario import generate_scenario
from agent.core.step import StepContext, UavObservation, graph_and_windows
from agent.core.pipeline import decision_inputs
from agent.config import AgentConfig
from agent.runtime.loop_monitor import LoopStallMonitor
from agent.runtime.warmup import warm_planner


def _signatures() -> dict:
    return {f"{m.__name__}.{n}": set(map(str, getattr(m, n).signatures)) for m in (K, FK) for n in dir(m)
            if isinstance(getattr(m, n), CPUDispatcher)}


def test_the_warm_up_covers_every_kernel_signature_of_a_sortie():
    cfg, params = AgentConfig(), load_model_params()
    sc = generate_scenario(cfg.scenario.customers, cfg.scenario.uavs, seed=cfg.scenario.seed)
    graph, windows = graph_and_windows(sc)
    warm_planner(graph, windows, params, sc, cfg)
    before = _signatures()
    assert sum(map(len, before.values())) > 0
    # decisions the agent takes: every phase, converged and not, another scenario size, a real wind
    sc2 = generate_scenario(20, 3, seed=4)
    g2, w2 = graph_and_windows(sc2)
    planner = EWRPlanner()
    e_max = params.uav.battery_capacity_wh
    for g, w, s in ((graph, windows, sc), (g2, w2, sc2)):
        goal = int(s.assignment[0][0])
        for phase, payload, gl in (("outbound_loaded", 0.5, goal), ("return_loaded", 0.5, None),
                                   ("return_unloaded", 0.0, None), ("final_approach", 0.0, None)):
            for conv, eps in ((True, 0.7), (False, 6.0)):
                est = {"t_s": 50.0, "north_m_s": 3.0, "east_m_s": -4.0, "eps_m_s": eps, "tau_s": 2.0, "converged": conv}
                wind = decision_inputs(g, params, est, g.ne_m[int(s.depot)], cfg.wind_map, (2.5, -3.5))
                obs = UavObservation(0, 50.0, int(s.depot), gl, phase, payload, 0.8 * e_max, 2.0)
                ctx = StepContext(g, params, 50.0, wind, w, energy_limit_wh=obs.energy_rem_wh + e_max)
                planner.start_leg(0)
                d = planner.decide(ctx, obs)
                if d.edge is not None:
                    ctx.margin_terms(obs, [d.edge])
    after = _signatures()
    new = {k: after[k] - before.get(k, set()) for k in after if after[k] - before.get(k, set())}
    assert not new, f"compiled after the warm-up (would run in the event loop): {new}"


def test_the_stall_monitor_sees_a_blocked_loop_and_tells_computing_from_waiting():
    async def go():
        m = LoopStallMonitor().start()
        await asyncio.sleep(0.05)
        time.sleep(0.06)                      # blocked, not computing
        await asyncio.sleep(0.02)
        waiting = (m.max_stall_ms, m.max_busy_ms)
        m.new_phase("busy")
        c_end = time.thread_time() + 0.06     # blocked and computing: 60 ms of this thread's CPU time
        while time.thread_time() < c_end:
            pass
        await asyncio.sleep(0.02)
        r = m.report()
        m.stop()
        return waiting, r

    (stall, busy), r = asyncio.run(go())
    assert stall >= 50.0 and busy < 20.0
    assert r["max_stall_ms"] >= 50.0 and r["max_busy_stall_ms"] >= 50.0 and r["busy_stalls_over_limit"] == 1
    assert r["earlier_phases_max_stall_ms"]["start"] >= 50.0
