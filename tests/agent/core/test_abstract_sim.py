"""The energy-ledger simulator flies the one sortie driver: its effects are bookkeeping on the ledger."""

from __future__ import annotations

import numpy as np
import pytest

from agent.core import abstract_sim
from agent.core.abstract_sim import LEDGER_POLICY, fly_sortie
from agent.core.energy import hover_coefficients, hover_power_wind_w
from agent.core.errors import ConfigError
from agent.core.graph import EdgeWind
from agent.core.mission import Outcome
from agent.core.params import ModelParams
from agent.core.planners import EWRPlanner, OnlineReplanPlanner
from agent.core.sortie import Goto, Hold, Land, Sense, Takeoff
from agent.core.step import ReturnWindows
from tests.agent.core.graphs import knn_graph

P = ModelParams()


def _world(seed=4, wind=(2.0, -3.0)):
    g = knn_graph(30, seed, half_m=2000.0)
    true_w = np.tile(np.asarray(wind, float), (g.n_edges, 1))
    est = lambda step, t: EdgeWind(true_w.copy(), np.full(g.n_edges, 0.5), np.full(g.n_edges, 2.0), true_w.copy())
    customer = int(np.setdiff1d(np.arange(g.n_nodes), g.targets)[3])
    return g, true_w, est, customer


def _fly(g, true_w, est, customer, windows, **kw):
    return fly_sortie(g, P, kw.pop("planner", EWRPlanner()), uav_id=0, customer=customer, launch_node=0, t0_s=0.0,
                      energy_wh=100.0, windows=windows, true_wind_ne_m_s=true_w, estimate=est, **kw)


def test_the_ledger_flies_the_driver_and_spends_what_the_model_says(monkeypatch):
    g, true_w, est, customer = _world()
    win = ReturnWindows(np.r_[-np.inf, np.zeros(g.targets.size - 1)], np.full(g.targets.size, np.inf))
    seen = []
    orig = abstract_sim.LedgerHost.perform
    monkeypatch.setattr(abstract_sim.LedgerHost, "perform", lambda self, eff: seen.append(eff) or orig(self, eff))
    r = _fly(g, true_w, est, customer, win)
    assert r.outcome is Outcome.SUCCESS and r.delivered and r.path[0] == 0 and customer in r.path
    kinds = [type(e) for e in seen if type(e).__name__ != "Event"]
    assert kinds[:2] == [Sense, Takeoff] and kinds[-1] is Land
    gotos = [e for e in seen if isinstance(e, Goto)]
    assert [int(g.dst[e.edge]) for e in gotos] == r.path[1:]
    # the ledger: every edge's true energy at payload (loaded until the drop) plus the drop's hover
    loaded, unloaded = (abstract_sim.true_edge_energy(g, P, true_w, p)[0] for p in (P.uav.payload_kg, 0.0))
    k = r.path.index(customer)
    spent = sum(loaded[e.edge] for e in gotos[:k]) + sum(unloaded[e.edge] for e in gotos[k:])
    drop = [e for e in seen if isinstance(e, Hold)]
    assert len(drop) == 1
    hover = hover_power_wind_w(hover_coefficients(P, P.uav.payload_kg), float(np.hypot(*true_w[0])))
    spent += hover * P.uav.delivery_hover_s / 3600.0
    assert r.energy_left_wh == pytest.approx(100.0 - spent, rel=1e-12)
    assert r.steps == sum(isinstance(e, Sense) for e in seen) and np.isfinite(r.launch_margin_wh)


def test_an_early_truck_stop_costs_the_hover_until_its_window_opens():
    g, true_w, est, _ = _world()
    customer = 12                      # next to truck stop 15; the depot is closed, so the UAV must use a stop
    hov = hover_power_wind_w(hover_coefficients(P, 0.0), float(np.hypot(*true_w[0])))
    runs = {}
    for opens in (0.0, 600.0):
        win = ReturnWindows(np.array([1e9, opens, opens]), np.full(3, np.inf))
        runs[opens] = _fly(g, true_w, est, customer, win)
    early, late = runs[0.0], runs[600.0]
    assert early.path == late.path and late.path[-1] in g.targets[1:] and late.outcome is Outcome.SUCCESS
    assert early.t_end_s < 600.0 and late.t_end_s == 600.0
    assert early.energy_left_wh - late.energy_left_wh == pytest.approx(hov * (600.0 - early.t_end_s) / 3600.0)


def test_step_limit_policy_and_truth_errors():
    g, true_w, est, customer = _world()
    win = ReturnWindows(np.r_[-np.inf, np.zeros(g.targets.size - 1)], np.full(g.targets.size, np.inf))
    r = _fly(g, true_w, est, customer, win, max_steps=2, planner=OnlineReplanPlanner())
    assert r.outcome is Outcome.IN_PROGRESS and r.steps == 2 and len(r.reasons) == 2
    import dataclasses

    with pytest.raises(ConfigError, match="policy.recheck_period_s"):
        _fly(g, true_w, est, customer, win, policy=dataclasses.replace(LEDGER_POLICY, recheck_period_s=5.0))
    with pytest.raises(ConfigError, match="policy.launch"):
        _fly(g, true_w, est, customer, win, policy=dataclasses.replace(LEDGER_POLICY, launch="airborne"))
    with pytest.raises(ConfigError, match="exactly one of"):
        _fly(g, true_w, est, customer, win, truth=lambda e, t, p: (1.0, 1.0))


def test_a_planner_that_gives_up_in_the_air_is_charged_with_the_stranding():
    g, true_w, est, customer = _world()
    win = ReturnWindows(np.r_[-np.inf, np.zeros(g.targets.size - 1)], np.full(g.targets.size, np.inf))

    class GiveUp(OnlineReplanPlanner):
        def decide(self, ctx, obs):
            d = super().decide(ctx, obs)
            if obs.node != 0 and obs.phase == "outbound_loaded":
                import dataclasses
                return dataclasses.replace(d, edge=None, target=None, returning=True)
            return d

    r = _fly(g, true_w, est, customer, win, planner=GiveUp())
    assert r.outcome is Outcome.RETURN_FAILURE and not r.delivered
