"""The campaign's physics mission: the clairvoyant reference row and the truck-assisted launch."""

from __future__ import annotations

import numpy as np
import pytest

from agent.adapters.toml_config import load_model_params
from agent.core.estimation.params import EstimatorParams
from agent.core.scenario import generate_scenario
from sim_bridge.experiments import fast_mission as fm
from sim_bridge.params import load_sim_config
from sim_bridge.wind.logs import read_wind_log
from tests.paths import wind_log


@pytest.fixture(scope="module")
def world():
    series = read_wind_log(wind_log("iem_asos_CLE_2010-10-23_28_storm.csv"))
    return load_model_params(None), load_sim_config(None), EstimatorParams(), series


def test_truth_edge_wind_is_the_field_mean_over_each_edge(world):
    params, sim, _, series = world
    sc = generate_scenario(10, 2, seed=4)
    setup = fm.MissionSetup(sc, series, 7200.0, 1.0, 9, "px4", 100.0)
    field = fm.make_field(setup, sim)
    from agent.core.step import graph_and_windows

    g, _ = graph_and_windows(sc)
    w = fm.truth_edge_wind(field, g, 600.0, 30.0)
    e = 5
    a, b = g.ne_m[g.src[e]], g.ne_m[g.dst[e]]
    ref = np.mean([field.mean_at(*p, 30.0, 600.0) for p in (a, 0.5 * (a + b), b)], axis=0)
    assert np.allclose(w.mean_ne_m_s[e], ref, atol=1e-9)
    assert not w.eps_m_s.any() and not w.tau_s.any()


def test_clairvoyant_row_flies_ewr_on_the_truth(world):
    """Same world, same planner: told the true wind with eps 0, EWR delivers at least as many parcels on
    this seeded storm world as with its own estimate (whose eps_W only adds to every bound)."""
    params, sim, est, series = world
    sc = generate_scenario(10, 2, seed=5)
    setup = fm.MissionSetup(sc, series, 3600.0 * 20, 1.0, 17, "px4", 100.0)
    fid = fm.FidelityParams()
    r_c = fm.run_mission(setup, fm.CLAIRVOYANT, params, sim, est, fid, trace=True)
    r_e = fm.run_mission(setup, "EWR", params, sim, est, fid, trace=True)
    assert r_c.method == fm.CLAIRVOYANT and r_c.decisions > 0
    assert r_c.deliveries >= r_e.deliveries
    assert r_c.outcome in ("success", "safe_abort", "return_failure")


def test_truck_launch_starts_sorties_at_truck_stops(world):
    params, sim, est, series = world
    sc = generate_scenario(10, 2, seed=6)
    setup = fm.MissionSetup(sc, series, 3600.0 * 30, 1.0, 23, "ardupilot", 100.0)
    on = fm.run_mission(setup, "Online-Replan", params, sim, est, fm.FidelityParams(truck_launch=True))
    off = fm.run_mission(setup, "Online-Replan", params, sim, est, fm.FidelityParams(truck_launch=False))
    stops = set(int(x) for x in sc.truck_stops)
    first_on = [u.paths[0][0] for u in on.uavs if u.paths]
    first_off = [u.paths[0][0] for u in off.uavs if u.paths]
    assert all(n == int(sc.depot) for n in first_off)
    assert any(n in stops for n in first_on)


def test_reference_views_change_only_what_they_name():
    """EWR-TrueMean: the truth's means, EWR's own radii and staleness; EWR-NoRadius: EWR's own means and
    staleness, every radius 0 (shared part too); every other method decides on its own wind unchanged."""
    from agent.core.graph import EdgeWind

    rng = np.random.default_rng(3)
    m = rng.normal(0, 4, (7, 2))
    own = EdgeWind(m, rng.uniform(1, 3, 7), rng.uniform(0, 9, 7), m * 0.9, eps_shared_m_s=0.8)
    tm = rng.normal(0, 4, (7, 2))
    truth = EdgeWind(tm, np.zeros(7), np.zeros(7), tm.copy())
    a = fm.reference_view(fm.TRUE_MEAN, own, truth)
    assert np.array_equal(a.mean_ne_m_s, tm) and np.array_equal(a.eps_m_s, own.eps_m_s)
    assert np.array_equal(a.tau_s, own.tau_s) and a.eps_shared_m_s == 0.8
    b = fm.reference_view(fm.NO_RADIUS, own)
    assert np.array_equal(b.mean_ne_m_s, m) and not b.eps_m_s.any() and b.eps_shared_m_s == 0.0
    assert np.array_equal(b.tau_s, own.tau_s)
    assert fm.reference_view("", own) is own
    with pytest.raises(ValueError, match="true per-edge wind"):
        fm.reference_view(fm.TRUE_MEAN, own)


def test_ablation_references_fly_their_views(world):
    """Flown end to end: with no radius the truth is never inside a claimed disk (a zero radius holds only an
    exact estimate), while the true means with EWR's radii keep it inside at least as often as EWR's own."""
    params, sim, est, series = world
    sc = generate_scenario(10, 2, seed=5)
    setup = fm.MissionSetup(sc, series, 3600.0 * 20, 1.0, 17, "px4", 100.0)
    fid = fm.FidelityParams()
    r_e = fm.run_mission(setup, "EWR", params, sim, est, fid)
    r_t = fm.run_mission(setup, fm.TRUE_MEAN, params, sim, est, fid)
    r_n = fm.run_mission(setup, fm.NO_RADIUS, params, sim, est, fid)
    assert r_t.method == fm.TRUE_MEAN and r_n.method == fm.NO_RADIUS
    assert r_n.edges_flown > 0 and r_n.edges_outside == r_n.edges_flown
    assert r_t.edges_flown > 0 and r_e.edges_flown > 0
    assert r_t.edges_outside / r_t.edges_flown <= r_e.edges_outside / r_e.edges_flown
