"""Planners: determinism, D* Lite against Online-Replan, EWR's admissibility, the baselines' definitions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.core.abstract_sim import fly_sortie
from agent.core.graph import EdgeWind, cost_to_goal, follow
from agent.core.mission import Outcome
from agent.core.params import ModelParams
from agent.core.planners import PLANNERS, DStarLitePlanner, EWRPlanner, OnlineReplanPlanner, make_planner
from agent.core.scenario import generate_scenario
from agent.core.step import StepContext, UavObservation, graph_and_windows

P = ModelParams()


def scenario(seed=3):
    sc = generate_scenario(20, 4, seed=seed)
    g, win = graph_and_windows(sc)
    return sc, g, win


def noisy_estimates(g, true_w, seed):
    def est(step, t):
        r = np.random.default_rng([seed, step])
        return EdgeWind(true_w + r.normal(0, 0.7, true_w.shape), np.full(g.n_edges, 1.5), np.full(g.n_edges, 3.0),
                        true_w)
    return est


@pytest.mark.parametrize("name", list(PLANNERS))
def test_same_seed_same_decisions(name):
    sc, g, win = scenario()
    true_w = np.tile([3.0, -5.0], (g.n_edges, 1))
    runs = []
    for _ in range(2):
        r = fly_sortie(g, P, make_planner(name), uav_id=0, customer=int(sc.assignment[0][0]), launch_node=sc.depot,
                       t0_s=0.0, energy_wh=100.0, windows=win, true_wind_ne_m_s=true_w,
                       estimate=noisy_estimates(g, true_w, 11))
        runs.append(r)
    assert runs[0].path == runs[1].path and runs[0].reasons == runs[1].reasons
    assert runs[0].energy_left_wh == runs[1].energy_left_wh
    assert runs[0].outcome is not Outcome.IN_PROGRESS


def test_dstar_lite_planner_matches_online_replan_costs():
    sc, g, win = scenario(5)
    true_w = np.tile([-4.0, 2.0], (g.n_edges, 1))
    est = noisy_estimates(g, true_w, 2)
    ds, on = DStarLitePlanner(), OnlineReplanPlanner()
    goal = int(sc.assignment[1][0])
    v = sc.depot
    for step in range(6):
        ctx = StepContext(g, P, 60.0 * step, est(step, 0.0), win)
        obs = UavObservation(1, ctx.t_s, v, goal, "outbound_loaded", 0.5, 100.0, 2.0)
        d1, d2 = ds.decide(ctx, obs), on.decide(ctx, obs)
        w = ctx.state(0.5).energy_wh
        cost = lambda p: sum(w[g.edge_id(a, b)] for a, b in zip(p[:-1], p[1:]))  # noqa: E731
        assert cost(d1.path) == pytest.approx(cost(d2.path), rel=1e-9)
        if d1.edge is None or d1.returning or v == goal:
            break
        v = int(g.dst[d1.edge])
    assert ds.expansions_total > 0


def test_ewr_takes_only_admissible_edges_and_prefers_cost_to_go():
    sc, g, win = scenario(7)
    wind = EdgeWind.uniform(g.n_edges, (2.0, 6.0), eps_m_s=1.0, tau_s=5.0)
    ctx = StepContext(g, P, 0.0, wind, win)
    goal = int(sc.assignment[0][0])
    obs = UavObservation(0, 0.0, sc.depot, goal, "outbound_loaded", 0.5, 100.0, 2.0)
    d = EWRPlanner().decide(ctx, obs)
    assert d.edge is not None and not d.returning
    m, _ = ctx.margin_terms(obs, np.array([d.edge]))
    assert m[0] >= 0
    st = ctx.state(0.5)
    h, _ = cost_to_goal(g, st.cost, goal)
    out = g.out_edges(sc.depot)
    ms, _ = ctx.margin_terms(obs, out)
    ok = (ms >= 0) & st.robust_ok[out]
    best = out[ok][np.argmin((st.cost[out] + h[g.dst[out]])[ok])]
    assert d.edge == best
    # with too little energy nothing is admissible: safe abort at the truck
    low = UavObservation(0, 0.0, sc.depot, goal, "outbound_loaded", 0.5, 12.0, 2.0)
    d = EWRPlanner().decide(StepContext(g, P, 0.0, wind, win), low)
    assert d.returning and d.edge is None and d.reason == "at return target"


def test_sp_nowind_follows_the_geometric_shortest_path():
    sc, g, win = scenario(9)
    goal = int(sc.assignment[2][0])
    ctx = StepContext(g, P, 0.0, EdgeWind.uniform(g.n_edges, (0.0, 8.0)), win)
    d = make_planner("SP-NoWind").decide(ctx, UavObservation(2, 0.0, sc.depot, goal, "outbound_loaded", 0.5,
                                                              100.0, 2.0))
    dist, hop = cost_to_goal(g, g.length_m, goal)
    assert list(d.path) == follow(hop, sc.depot, g.n_nodes)
    assert sum(g.length_m[g.edge_id(a, b)] for a, b in zip(d.path[:-1], d.path[1:])) == pytest.approx(dist[sc.depot])


def test_greedy_makes_progress_toward_the_goal():
    sc, g, win = scenario(4)
    goal = int(sc.assignment[0][-1])
    ctx = StepContext(g, P, 0.0, EdgeWind.uniform(g.n_edges, (1.0, 1.0)), win)
    d = make_planner("Greedy-Energy").decide(ctx, UavObservation(0, 0.0, sc.depot, goal, "outbound_loaded", 0.5,
                                                                  100.0, 2.0))
    u = int(g.dst[d.edge])
    assert math.dist(g.ne_m[u], g.ne_m[goal]) < math.dist(g.ne_m[sc.depot], g.ne_m[goal])
    with pytest.raises(ValueError, match="unknown planner"):
        make_planner("A*")


def test_ewr_outbound_never_revisits_a_waypoint():
    """The per-edge rule alone can ping-pong between two admissible edges; EWR's leg memory prevents it."""
    from tests.agent.core.test_return_safety import case_params, fly, make_case

    for seed in range(200):
        case = make_case(seed)
        r = fly(case, case_params(case), EWRPlanner())
        k = 0
        while k < len(r.reasons) and r.reasons[k] == "admissible":
            k += 1
        outbound = r.path[: k + 1]
        assert len(outbound) == len(set(outbound)), f"seed {seed}: {outbound}"
