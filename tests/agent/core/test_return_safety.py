"""Property (b): if every edge's true energy stays within E + dE_W, EWR never strands a UAV.

Truth: a fixed per-edge wind the planner never sees. Estimates: at every decision, each edge's mean
lies inside an eps_W ball around the truth (so the true energy is inside E_t(e) +- dE_W by property
(a)). Scenarios are drawn from a seed: the paper-size generator and random kNN graphs, calm to storm
winds, spatially varying, full and half batteries, and adversarial estimators that sit at the edge of
the ball on the optimistic side (more tailwind, less crosswind than the truth) or jump around inside it.
"""

from __future__ import annotations

import numpy as np
import pytest

from agent.core.abstract_sim import fly_sortie
from agent.core.planners.fleet import FleetEWR
from agent.core.graph import EdgeWind
from agent.core.mission import Outcome
from agent.core.params import ModelParams, UavParams
from agent.core.planners import EWRPlanner, OnlineReplanPlanner
from agent.core.scenario import generate_scenario
from agent.core.step import ReturnWindows, graph_and_windows
from tests.agent.core.graphs import knn_graph

MODES = ("random", "optimistic", "jitter", "optimistic_jitter", "stale_big_eps")


def make_case(seed: int):
    rng = np.random.default_rng(seed)
    if seed % 2 == 0:
        sc = generate_scenario(10, 2, seed=seed)
        g, win = graph_and_windows(sc)
        customer = int(rng.choice(sc.uav_customers))
        launch = sc.depot
    else:
        g = knn_graph(int(rng.integers(25, 70)), seed, half_m=float(rng.uniform(1500, 4500)))
        lo = rng.uniform(0, 1500, g.targets.size - 1)
        win = ReturnWindows(np.concatenate([[-np.inf], lo]),
                            np.concatenate([[np.inf], lo + rng.uniform(60, 1200, lo.size)]))
        customer = int(rng.choice(np.setdiff1d(np.arange(g.n_nodes), g.targets)))
        launch = 0
    speed = float(rng.choice([0.0, 3.0, 6.0, 9.0, 12.0])) + rng.uniform(0, 2)
    th = rng.uniform(0, 2 * np.pi)
    base = speed * np.array([np.cos(th), np.sin(th)])
    # spatial structure: a gust zone and per-edge variation
    mid = 0.5 * (g.ne_m[g.src] + g.ne_m[g.dst])
    centre = rng.uniform(-2000, 2000, 2)
    zone = np.exp(-np.sum((mid - centre) ** 2, axis=1) / (2 * 1200.0**2))[:, None]
    true_w = base[None, :] * (1 + 0.6 * zone) + rng.normal(0, 0.5 + 0.1 * speed, (g.n_edges, 2))
    mode = MODES[seed % len(MODES)]
    eps0 = rng.uniform(0.2, 3.0, g.n_edges)
    battery = float(rng.choice([100.0, 50.0, 35.0]))
    return g, win, customer, launch, true_w, mode, eps0, battery, rng


def estimator(g, true_w, mode, eps0, rng):
    """Estimates whose eps ball always contains the truth (adversarially placed)."""
    u = g.unit_ne
    normal = np.stack([-u[:, 1], u[:, 0]], axis=1)

    def est(step: int, t_s: float) -> EdgeWind:
        r = np.random.default_rng([int(rng.integers(2**31)), step])
        eps = eps0 * (r.uniform(0.3, 1.0, eps0.size) if "jitter" in mode else 1.0)
        if mode == "stale_big_eps":
            eps = eps0 * 2.0
        if mode.startswith("optimistic"):
            # push the estimate toward tailwind and away from the crosswind the truth has
            w_perp = np.sum(true_w * normal, axis=1)
            d = u - 0.5 * np.sign(w_perp)[:, None] * normal
            d /= np.linalg.norm(d, axis=1, keepdims=True)
        else:
            ang = r.uniform(0, 2 * np.pi, eps0.size)
            d = np.stack([np.cos(ang), np.sin(ang)], axis=1)
        frac = r.uniform(0.0, 1.0, eps0.size) if mode in ("random", "jitter") else np.full(eps0.size, 0.999)
        mean = true_w + d * (frac * eps)[:, None]
        return EdgeWind(mean, eps, np.full(eps0.size, 2.0), mean)

    return est


def run_cases(n: int, start: int = 0):
    counts = {name: {o: 0 for o in Outcome} for name in ("EWR", "EWR-fleet", "Online-Replan")}
    for seed in range(start, start + n):
        g, win, customer, launch, true_w, mode, eps0, battery, rng = make_case(seed)
        params = ModelParams(uav=UavParams(battery_capacity_wh=battery))
        # EWR-fleet: the same method through the fused fleet step (agent.core.planners.fleet.FleetEWR)
        for name, planner in (("EWR", EWRPlanner()), ("EWR-fleet", FleetEWR(g, params, max_uavs=1)),
                              ("Online-Replan", OnlineReplanPlanner())):
            est = estimator(g, true_w, mode, eps0, np.random.default_rng(seed))
            soc_bias = float(np.random.default_rng(seed + 7).uniform(-1, 1)) * params.margin.soc_error_frac * battery
            r = fly_sortie(g, params, planner, uav_id=0, customer=customer, launch_node=launch, t0_s=0.0,
                           energy_wh=battery, windows=win, true_wind_ne_m_s=true_w, estimate=est,
                           soc_bias_wh=soc_bias)
            counts[name][r.outcome] += 1
            if name.startswith("EWR"):
                assert r.outcome is not Outcome.RETURN_FAILURE, (
                    f"seed {seed} mode {mode}: EWR stranded the UAV (left {r.energy_left_wh:.2f} Wh); "
                    f"path {r.path}; reasons {r.reasons}")
                assert r.outcome is not Outcome.IN_PROGRESS
    return counts


def test_ewr_never_strands_a_uav_2000_scenarios():
    counts = run_cases(2000)
    ewr, base = counts["EWR"], counts["Online-Replan"]
    print("EWR", {k.value: v for k, v in ewr.items()}, "Online-Replan", {k.value: v for k, v in base.items()})
    assert ewr[Outcome.RETURN_FAILURE] == 0
    assert counts["EWR-fleet"] == ewr  # the fused fleet step flies the same sorties
    # the scenarios are hard enough to matter: EWR delivers in many, and a margin-free planner fails in some
    assert ewr[Outcome.SUCCESS] > 300
    assert base[Outcome.RETURN_FAILURE] > 20


@pytest.mark.soak
def test_ewr_never_strands_a_uav_soak():
    counts = run_cases(20000, start=100_000)
    assert counts["EWR"][Outcome.RETURN_FAILURE] == 0
    assert counts["EWR-fleet"][Outcome.RETURN_FAILURE] == 0
