"""The per-edge wind claim's structure function (agent/core/wind.py StructureFunction) and the eps_W a decision
hands it (agent/core/pipeline.py WindMapParams.decision_eps_m_s): each source once, independent sources in
quadrature (issue 20 items 1-2)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.core.errors import ConfigError
from agent.core.pipeline import WindMapParams
from agent.core.wind import StructureFunction


def test_the_edge_disk_is_the_quadrature_sum_of_its_sources():
    sf = StructureFunction()
    d = np.array([0.0, 0.3, 1.0, 2.5, 5.0])
    for shared in (0.0, 0.4, 1.7):
        for speed in (0.0, 6.0, 14.0):
            own = sf.radius_m_s(d, shared, speed)
            want = np.sqrt(shared ** 2 + sf.space_radius_m_s(d, speed) ** 2 + sf.age_radius_m_s(d) ** 2)
            assert np.allclose(shared + own, want, rtol=0, atol=1e-12)
            assert np.all(own >= 0.0)
    assert sf.radius_m_s([0.0], 1.0, 10.0)[0] == 0.0          # no nugget: at the UAV only the shared error


def test_the_spatial_part_has_an_absolute_and_a_speed_proportional_source():
    sf = StructureFunction(near_m_s_per_km=0.8, near_km=2.0, exponent=0.5, speed_frac=0.14, speed_km=0.5)
    d = np.array([0.25, 0.5, 1.0, 2.0, 4.0])
    absolute = sf.space_radius_m_s(d, 0.0)
    assert np.allclose(absolute, [0.2, 0.4, 0.8, 1.6, 1.6 * math.sqrt(2.0)])
    fast = sf.space_radius_m_s(d, 10.0)
    rel = 0.14 * 10.0 * np.minimum(d / 0.5, 1.0)
    assert np.allclose(fast, np.hypot(absolute, rel))
    assert np.all(np.diff(sf.space_radius_m_s(np.linspace(0, 5, 50), 8.0)) >= 0.0)   # grows with distance
    assert np.all(sf.space_radius_m_s(d, np.nan) == absolute)                     # no speed: absolute only
    for key, bad in (("speed_frac", -0.1), ("speed_km", 0.0), ("near_km", 0.0), ("exponent", 1.5)):
        with pytest.raises(ConfigError, match=key):
            StructureFunction(**{key: bad})
        with pytest.raises(ConfigError, match=key):
            WindMapParams(**{key: bad})


def test_the_shipped_wind_map_is_the_calibrated_structure_function():
    from agent.config import load_agent_config

    wm = load_agent_config().wind_map
    sf = wm.structure_function(0.95)
    assert (sf.near_m_s_per_km, sf.near_km, sf.exponent, sf.speed_frac, sf.speed_km, sf.turbulence_length_m) == \
        (0.8, 2.0, 0.5, 0.14, 0.5, 150.0)
    assert sf == StructureFunction(confidence=0.95)      # the code's defaults are the shipped config's


def _rec(**kw):
    base = {"t_s": 10.0, "north_m_s": 1.0, "east_m_s": 2.0, "eps_m_s": 1.2, "tau_s": 1.0, "converged": True,
            "variability_m_s": 0.9, "mean_north_m_s": 1.1, "mean_east_m_s": 2.1, "mean_variability_m_s": 0.4,
            "mean_eps_m_s": 0.3}
    base.update(kw)
    return base


def test_a_decision_uses_the_error_of_the_estimate_it_uses():
    wm = WindMapParams()
    assert wm.decision_eps_m_s(_rec()) == 0.3                                  # the window mean's own error
    assert wm.decision_eps_m_s(_rec(mean_eps_m_s=None)) == 1.2                 # an older record: eps_W
    assert wm.decision_eps_m_s(_rec(mean_north_m_s=None)) == 1.2               # no window mean: the latest's
    rec = _rec()
    del rec["mean_eps_m_s"]
    assert wm.decision_eps_m_s(rec) == 1.2
    assert wm.decision_eps_m_s(_rec(converged=False)) == wm.unconverged_eps_m_s   # floored until converged


def test_local_edge_wind_uses_the_measured_speed():
    from agent.core.planners.fleet import local_edge_wind
    from tests.agent.core.graphs import knn_graph

    g = knn_graph(30, 1)
    sf = StructureFunction()
    calm = local_edge_wind(g, (0.3, 0.4), 0.3, 1.0, (0.0, 0.0), structure=sf, variability_m_s=0.4)
    gale = local_edge_wind(g, (9.0, 12.0), 0.3, 1.0, (0.0, 0.0), structure=sf, variability_m_s=0.4)
    assert calm.eps_shared_m_s == gale.eps_shared_m_s == pytest.approx(0.5)
    mid = 0.5 * (g.ne_m[g.src] + g.ne_m[g.dst])
    d_km = np.hypot(mid[:, 0], mid[:, 1]) / 1000.0
    assert np.allclose(gale.eps_m_s, 0.5 + sf.radius_m_s(d_km, 0.5, 15.0))        # no spread: no edge turbulence
    gusty = local_edge_wind(g, (9.0, 12.0), 0.3, 1.0, (0.0, 0.0), structure=sf, variability_m_s=0.4, spread_m_s=2.0)
    ln = np.hypot(*(g.ne_m[g.dst] - g.ne_m[g.src]).T)
    assert np.allclose(ln, g.length_m)
    assert np.allclose(gusty.eps_m_s, 0.5 + sf.radius_m_s(d_km, 0.5, 15.0, sf.edge_turbulence_m_s(2.0, ln)))
    assert np.all(gusty.eps_m_s > gale.eps_m_s)
    track = local_edge_wind(g, (9.0, 12.0), 0.3, 1.0, (0.0, 0.0), structure=sf, variability_m_s=0.4, track_km=0.3)
    assert track.eps_shared_m_s == pytest.approx(math.hypot(0.5, float(sf.space_radius_m_s(0.3, 15.0))))
    assert np.all(gale.eps_m_s[d_km > 0.05] > calm.eps_m_s[d_km > 0.05])
    gale.validate(g.n_edges)


def test_the_edge_turbulence_is_the_standard_error_of_the_edges_own_mean():
    sf = StructureFunction(turbulence_length_m=150.0)
    ln = np.array([100.0, 300.0, 1200.0, 4800.0])
    r = sf.edge_turbulence_m_s(2.0, ln)
    assert np.allclose(r, 2.0 * np.minimum(1.0, np.sqrt(300.0 / ln)))     # full on a short edge, 1/sqrt(L) beyond
    assert np.all(sf.edge_turbulence_m_s(math.nan, ln) == 0.0) and np.all(sf.edge_turbulence_m_s(0.0, ln) == 0.0)
    own = sf.radius_m_s(np.array([1.0]), 1.0, 5.0, r[2:3])
    assert 1.0 + own[0] == pytest.approx(math.sqrt(1.0 + sf.space_radius_m_s(1.0, 5.0) ** 2
                                                   + sf.age_radius_m_s(1.0) ** 2 + r[2] ** 2))
    with pytest.raises(ConfigError, match="turbulence_length_m"):
        StructureFunction(turbulence_length_m=-1.0)


def test_decision_inputs_name_every_term_of_the_record():
    """The record's window mean (its own error, the turbulence left in it, where it was measured) and the
    spread reach the per-edge disk: shared = quadrature of the three, each edge adds space, age, turbulence."""
    from agent.adapters.toml_config import load_model_params
    from agent.core.pipeline import decision_inputs
    from tests.agent.core.graphs import knn_graph

    g = knn_graph(30, 1)
    p = load_model_params()
    wm = WindMapParams()
    sf = wm.structure_function(p.planner.confidence)
    rec = _rec(mean_offset_m=250.0, variability_m_s=1.5)
    w = decision_inputs(g, p, rec, (0.0, 0.0), wm, None)
    speed = math.hypot(1.1, 2.1)
    want_shared = math.sqrt(0.3 ** 2 + 0.4 ** 2 + float(sf.space_radius_m_s(0.25, speed)) ** 2)
    assert w.eps_shared_m_s == pytest.approx(want_shared)
    mid = 0.5 * (g.ne_m[g.src] + g.ne_m[g.dst])
    d_km = np.hypot(mid[:, 0], mid[:, 1]) / 1000.0
    want = want_shared + sf.radius_m_s(d_km, want_shared, speed, sf.edge_turbulence_m_s(1.5, g.length_m))
    assert np.allclose(w.eps_m_s, want) and np.allclose(w.mean_ne_m_s, (1.1, 2.1))


def test_the_fleet_map_holds_the_deciding_uavs_edge_turbulence_too():
    from agent.adapters.toml_config import load_fleet_wind_params, load_model_params
    from agent.core.pipeline import decision_inputs
    from tests.agent.core.graphs import knn_graph

    g = knn_graph(30, 1)
    p = load_model_params()
    wm = WindMapParams()
    obs = [{"source": "uav1", "t_s": 9.0, "north_m": 100.0, "east_m": 0.0, "wind_n_m_s": 3.0,
            "wind_e_m_s": 4.0, "var_m2_s2": 0.25, "tau_s": 1.0}]
    calm = decision_inputs(g, p, {"t_s": 10.0}, (0.0, 0.0), wm, None, obs, load_fleet_wind_params())
    gust = decision_inputs(g, p, {"t_s": 10.0, "variability_m_s": 2.0}, (0.0, 0.0), wm, None, obs,
                           load_fleet_wind_params())
    ln = np.hypot(*(g.ne_m[g.dst] - g.ne_m[g.src]).T)
    turb = wm.structure_function(p.planner.confidence).edge_turbulence_m_s(2.0, ln)
    assert np.allclose(gust.eps_m_s, np.sqrt(calm.eps_m_s ** 2 + turb ** 2))
    assert gust.eps_shared_m_s == calm.eps_shared_m_s
    gust.validate(g.n_edges)
