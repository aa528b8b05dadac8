"""The operators' rules on the baselines (agent/core/planners/baselines.py): a fixed reserve of p % of the pack
and a go/no-go launch wind limit; without a rule every baseline decides exactly as before."""

from __future__ import annotations

import numpy as np
import pytest

from agent.core.abstract_sim import fly_sortie
from agent.core.graph import EdgeWind
from agent.core.params import ModelParams
from agent.core.planners import make_planner
from agent.core.planners.baselines import BASELINES, make_variant, parse_variant, variant_name
from agent.core.scenario import generate_scenario
from agent.core.step import StepContext, UavObservation, graph_and_windows

P = ModelParams()


def world(seed=3):
    sc = generate_scenario(20, 4, seed=seed)
    g, win = graph_and_windows(sc)
    return sc, g, win


def test_names_parse_and_refuse():
    assert parse_variant("Online-Replan R30") == ("Online-Replan", 0.3, None)
    assert parse_variant("D* Lite W0.4") == ("D* Lite", None, 0.4)
    for bad in ("Online-Replan", "EWR R30", "Online-Replan X3", "Online-Replan R", "SP-NoWind W0", "SP-NoWind R100"):
        assert parse_variant(bad) is None
    assert variant_name("SP-NoWind", reserve_pct=20) == "SP-NoWind R20"
    assert variant_name("SP-NoWind", launch_wind_frac=0.5) == "SP-NoWind W0.5"
    with pytest.raises(ValueError, match="unknown planner"):
        make_planner("SP-NoWind Q3")


@pytest.mark.parametrize("name", list(BASELINES))
def test_no_rule_is_the_baseline_and_r10_is_the_default_reserve(name):
    sc, g, win = world()
    true_w = np.tile([2.0, -4.0], (g.n_edges, 1))

    def est(step, t):
        r = np.random.default_rng([5, step])
        return EdgeWind(true_w + r.normal(0, 0.5, true_w.shape), np.full(g.n_edges, 1.0), np.full(g.n_edges, 3.0),
                        true_w)

    runs = [fly_sortie(g, P, p, uav_id=0, customer=int(sc.assignment[0][0]), launch_node=sc.depot, t0_s=0.0,
                       energy_wh=60.0, windows=win, true_wind_ne_m_s=true_w, estimate=est)
            for p in (make_planner(name), make_variant(f"{name} R10"), make_variant(f"{name} W2"))]
    assert P.uav.reserve_wh == 0.1 * P.uav.battery_capacity_wh        # R10 is the model's E_res
    for r in runs[1:]:
        assert (r.path, r.reasons, r.energy_left_wh) == (runs[0].path, runs[0].reasons, runs[0].energy_left_wh)


def test_fixed_reserve_refuses_what_the_default_flies():
    sc, g, win = world(7)
    wind = EdgeWind.uniform(g.n_edges, (1.0, 1.0), eps_m_s=0.5, tau_s=5.0)
    goal = int(sc.assignment[0][0])
    ctx = StepContext(g, P, 0.0, wind, win)
    # the energy at which the default (10 Wh) check just passes the first edge
    lo, hi = 0.0, 100.0
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        d = make_planner("Online-Replan").decide(ctx, UavObservation(0, 0.0, sc.depot, goal, "outbound_loaded",
                                                                     0.5, mid, 2.0))
        lo, hi = (lo, mid) if not d.returning else (mid, hi)
    e = hi + 1.0
    obs = UavObservation(0, 0.0, sc.depot, goal, "outbound_loaded", 0.5, e, 2.0)
    assert not make_planner("Online-Replan").decide(ctx, obs).returning
    d = make_planner("Online-Replan R20").decide(ctx, obs)
    assert d.returning and d.edge is None               # refused at the truck: stays there
    obs = UavObservation(0, 0.0, sc.depot, goal, "outbound_loaded", 0.5, e + 10.0, 2.0)
    assert not make_planner("Online-Replan R20").decide(ctx, obs).returning


def test_launch_wind_limit_only_at_the_launch_decision():
    sc, g, win = world(7)
    goal = int(sc.assignment[0][0])
    va = P.uav.airspeed_m_s
    obs = UavObservation(0, 0.0, sc.depot, goal, "outbound_loaded", 0.5, 100.0, 2.0)
    for w, refused in ((0.39 * va, False), (0.41 * va, True)):
        ctx = StepContext(g, P, 0.0, EdgeWind.uniform(g.n_edges, (0.0, w), eps_m_s=0.5, tau_s=5.0), win)
        p = make_planner("SP-NoWind W0.4")
        p.start_leg(0)
        d = p.decide(ctx, obs)
        assert (d.edge is None and d.returning) == refused, w
        if refused:
            assert "launch wind limit" in d.reason and d.target == sc.depot
    # en route (no fresh leg) the limit does not apply: the rule is a go/no-go at launch
    ctx = StepContext(g, P, 0.0, EdgeWind.uniform(g.n_edges, (0.0, 0.45 * va), eps_m_s=0.5, tau_s=5.0), win)
    p = make_planner("SP-NoWind W0.4")
    assert p.decide(ctx, obs).edge is not None
    p.start_leg(0)           # after a delivery the leg restarts, but the UAV is returning (no goal)
    back = UavObservation(0, 0.0, sc.depot, None, "return_unloaded", 0.0, 80.0, 2.0)
    assert "launch wind limit" not in p.decide(ctx, back).reason
