"""Every refusal explained (issue 20 item 5): the check that decided, by how much, and the energy that
flips it (adding it to E_rem makes the same decision fly)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from agent.core.explain import decision_terms, flip_wind_scale
from agent.core.graph import EdgeWind, compile_graph
from agent.core.params import ModelParams
from agent.core.planners import EWRPlanner
from agent.core.step import ReturnWindows, StepContext, UavObservation


def _line():
    ne = np.array([[0.0, 0.0], [0.0, 1000.0], [0.0, 2500.0]])
    pairs = [(0, 1), (1, 0), (1, 2), (2, 1)]
    src, dst = np.array(pairs).T
    return compile_graph(ne, src, dst, np.array([0]))


def _ctx(g, wind_ne, eps):
    n = g.n_edges
    w = EdgeWind(np.tile(wind_ne, (n, 1)), np.full(n, eps), np.zeros(n), np.tile(wind_ne, (n, 1)))
    return StepContext(g, ModelParams(), 0.0, w, ReturnWindows.depot_only(1))


def _obs(e_rem):
    return UavObservation(0, 0.0, 0, 2, "outbound_loaded", 0.5, e_rem, 2.0)


def test_a_filter_refusal_names_the_edge_and_the_excess():
    g = _line()
    ctx = _ctx(g, [9.2, 0.0], 0.3)          # crosswind 9.2 + 0.3 against rho_perp V_A = 9.0
    d = EWRPlanner().decide(ctx, _obs(100.0))
    t = decision_terms(ctx, _obs(100.0), d, {"eps_m_s": 0.3, "variability_m_s": 0.0, "converged": True})
    assert d.returning and t["check"] == "filter"
    assert t["edge"]["edge"] == g.edge_id(0, 1) and t["filter_excess_m_s"] == pytest.approx(0.5, abs=1e-6)
    assert t["wind"]["eps_estimator_m_s"] == 0.3


@pytest.mark.parametrize("e_rem", [18.0, 26.0, 30.0])
def test_the_flip_energy_flips_an_energy_refusal(e_rem):
    g = _line()
    ctx = _ctx(g, [0.0, -5.0], 1.0)         # a 5 m/s headwind out
    obs = _obs(e_rem)
    d = EWRPlanner().decide(ctx, obs)
    t = decision_terms(ctx, obs, d)
    assert d.returning and t["check"] in ("margin", "lookahead") and t["flip_energy_wh"] > 0
    e = t["edge"]
    parts = (e["E_edge_wh"] + e["dE_W_wh"] + e["E_ret_wh"] + e["drop_wh"] + e["E_res_wh"] + e["reading_resolution_wh"]
             + e["alpha_w_sigma_E_wh"] + e["alpha_b_dE_soc_wh"] + e["alpha_p_rho_phase_wh"])
    assert e["E_rem_wh"] - parts == pytest.approx(e["margin_wh"], abs=1e-3)     # the terms add up to the margin
    more = dataclasses.replace(obs, energy_rem_wh=e_rem + t["flip_energy_wh"] + 0.01)
    less = dataclasses.replace(obs, energy_rem_wh=e_rem + t["flip_energy_wh"] - 0.01)
    assert not EWRPlanner().decide(ctx, more).returning
    assert EWRPlanner().decide(ctx, less).returning


def test_flip_wind_scale_bisects_to_the_threshold():
    assert flip_wind_scale(lambda s: s < 0.37, admitted=False) == pytest.approx(0.37, abs=1e-3)
    assert flip_wind_scale(lambda s: s < 1.8, admitted=True) == pytest.approx(1.8, abs=1e-3)
    assert flip_wind_scale(lambda s: True, admitted=True) is None


def test_ewr_replay_explain_rebuilds_a_logged_refusal(tmp_path, capsys):
    """A flight log with one launch decision in a strong wind (refused): ``ewr replay --explain`` reproduces it
    with the core and prints which check decided and the wind factor and energy that would flip it."""
    import json

    from agent.cli.replay import main, replay
    from agent.core.pipeline import WindMapParams, decision_inputs, step_context
    from agent.core.scenario import generate_scenario
    from agent.core.step import graph_and_windows
    from agent.adapters.toml_config import load_model_params

    sc = generate_scenario(10, 2, seed=0)
    g, win = graph_and_windows(sc)
    p = load_model_params()
    est = {"t_s": 50.0, "north_m_s": -9.0, "east_m_s": -3.0, "eps_m_s": 1.5, "tau_s": 1.0, "converged": True,
           "variability_m_s": 1.0}
    ne = [float(x) for x in g.ne_m[int(sc.depot)]]
    wind = decision_inputs(g, p, est, ne, WindMapParams(), None)
    obs = UavObservation(1, 50.0, int(sc.depot), int(sc.assignment[1][0]), "outbound_loaded", 0.5, 98.0, 2.0)
    d = EWRPlanner().decide(step_context(g, p, 50.0, wind, win, 98.0), obs)
    assert d.returning, "the case must be a refusal"
    log = tmp_path / "flight.jsonl"
    recs = [{"event": "start", "scenario": {"customers": 10, "uavs": 2, "seed": 0}},
            {"event": "sortie_start", "uav": 1},
            {"event": "decision", "uav": 1, "t_s": 50.0, "obs": dataclasses.asdict(obs), "estimate": est,
             "uav_ne_m": ne, "fleet_obs": None, "prev_mean": None,
             "decision": {"edge": d.edge, "returning": d.returning, "target": d.target, "path": list(d.path),
                          "reason": d.reason}, "airspeed_m_s": p.uav.airspeed_m_s}]
    log.write_text("".join(json.dumps(r) + "\n" for r in recs))
    seen = []
    n, diffs = replay(log, explain=lambda lineno, rec, t: seen.append(t))
    assert n == 1 and not diffs
    t = seen[0]
    assert t["check"] in ("filter", "margin", "lookahead") and t["wind"]["variability_m_s"] == 1.0
    assert t["flip_wind_scale"] is not None and 0.0 < t["flip_wind_scale"] < 1.0
    assert main(["--explain", str(log)]) == 0
    out = capsys.readouterr().out
    assert f"check {t['check']}" in out and "flip_wind_scale" in out and "all 1 decisions reproduced" in out


def test_the_2_7_km_sortie_in_a_steady_6_m_s_wind_is_certified_and_the_old_stack_refused_it():
    """Issue 20's sortie: UAV 1's first customer (node 9, 2.7 km) in a steady 6 m/s from 200 deg, 12 m/s
    airframe, at the launch decision the agent logged on sim_bridge (estimate 5.53 m/s, eps_W 1.79 m/s, measured
    variability 1.06 m/s, E_rem 94.7 Wh). One budget: admitted. The old stack (a 0.2 |W| turbulence proxy on
    top of eps_W, a wind sigma on top of dE_W, an unsourced phase term) refuses the same decision."""
    from agent.adapters.toml_config import load_model_params
    from agent.core.pipeline import WindMapParams, decision_inputs, step_context
    from agent.core.planners.fleet import local_edge_wind
    from agent.core.scenario import generate_scenario
    from agent.core.step import graph_and_windows
    from agent.core.wind import StructureFunction

    sc = generate_scenario(10, 2, seed=0)
    g, win = graph_and_windows(sc)
    p = load_model_params()
    est = {"t_s": 65.34, "north_m_s": 5.2133, "east_m_s": 1.8529, "eps_m_s": 1.7899, "tau_s": 3.8, "converged": True,
           "variability_m_s": 1.0570}
    ne = (-0.356, -0.317)
    obs = UavObservation(1, 65.34, 0, 9, "outbound_loaded", 0.5, 94.737, 2.028)
    wind = decision_inputs(g, p, est, ne, WindMapParams(), (5.2133, 1.8529))
    d = EWRPlanner().decide(step_context(g, p, 65.34, wind, win, obs.energy_rem_wh), obs)
    assert not d.returning and d.path[-1] == 9
    old = dataclasses.replace(p, margin=dataclasses.replace(p.margin, alpha_w=2.0, alpha_p_wh=2.0))
    shared_old = 1.7899 + 0.2 * float(np.hypot(5.2133, 1.8529))
    # the old stack's own radius: the speed-blind structure function (a = 0.5 m/s per km to 1 km, p = 0.6) and
    # the age term ADDED to the shared radius (not in quadrature)
    sf_old = StructureFunction(near_m_s_per_km=0.5, near_km=1.0, exponent=0.6, speed_frac=0.0,
                               confidence=p.planner.confidence)
    w_old = local_edge_wind(g, (5.2133, 1.8529), 1.7899, 3.8, ne, (5.2133, 1.8529))
    mid = 0.5 * (g.ne_m[g.src] + g.ne_m[g.dst])
    d_km = np.hypot(mid[:, 0] - ne[0], mid[:, 1] - ne[1]) / 1000.0
    own_old = sf_old.space_radius_m_s(d_km) + sf_old.age_radius_m_s(d_km)
    w_old = dataclasses.replace(w_old, eps_m_s=shared_old + own_old, eps_shared_m_s=shared_old)
    d_old = EWRPlanner().decide(step_context(g, old, 65.34, w_old, win, obs.energy_rem_wh), obs)
    assert d_old.returning


def test_check_summary_names_the_check_the_edge_and_by_how_much():
    from agent.core.explain import check_summary

    g = _line()
    ctx = _ctx(g, [9.2, 0.0], 0.3)
    obs = _obs(100.0)
    t = decision_terms(ctx, obs, EWRPlanner().decide(ctx, obs))
    assert check_summary(t) == f"filter: edge {g.edge_id(0, 1)} (to 1) +0.5 m/s"
    ctx = _ctx(g, [0.0, -5.0], 1.0)
    for e_rem in (18.0, 30.0):
        obs = _obs(e_rem)
        t = decision_terms(ctx, obs, EWRPlanner().decide(ctx, obs))
        s = check_summary(t)
        if t["check"] == "margin":
            assert s == f"margin: {t['edge']['margin_wh']:.1f} Wh on edge {t['edge']['edge']} (to 1)"
        else:
            assert t["check"] == "lookahead"
            assert s == f"lookahead: need {t['lookahead_need_wh']:.1f} Wh > E_rem {e_rem:.1f} Wh"
    obs = _obs(100.0)
    t = decision_terms(ctx, obs, EWRPlanner().decide(ctx, obs))
    assert t["check"] == "admissible" and check_summary(t) == "" and check_summary(None) == ""
