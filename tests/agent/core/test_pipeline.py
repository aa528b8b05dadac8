"""The one decision pipeline (agent.core.pipeline): pure, configuration as data, the fleet map updated
incrementally, and the paper's beta_g term fed with the previous decision's per-edge mean."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import types

import numpy as np
import pytest

from agent.adapters.toml_config import load_fleet_wind_params, load_model_params
from agent.core.estimation.fleet_wind import WindObservation
from agent.core.pipeline import WindMapParams, decision_inputs, fleet_map, merge_observations


def _graph():
    rng = np.random.default_rng(4)
    a = rng.uniform(-3000, 3000, (10, 2))
    n = a.shape[0]
    return types.SimpleNamespace(ne_m=np.concatenate([a, a + 400.0]), src=np.arange(n), dst=np.arange(n) + n,
                                 n_edges=n)


def _obs(t_s, wind_n):
    return [dataclasses.asdict(WindObservation(f"uav{i}", t_s, 300.0 * i, -200.0 * i, wind_n - i, 1.0, 0.04, 1.0))
            for i in range(3)]


def test_the_core_pipeline_loads_no_config_and_imports_no_runtime():
    code = ("import sys, agent.core.pipeline; bad = [m for m in sys.modules if m.startswith(('agent.runtime', "
            "'agent.adapters', 'agent.cli', 'sim_bridge', 'bench', 'tomllib'))]; print(bad); sys.exit(bool(bad))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr


def test_fleet_beta_g_sees_the_previous_decisions_mean():
    """Two fleet decisions on changing observations: W_hat_t- is the first decision's per-edge mean, so
    |W_hat_t - W_hat_t-| > 0 (rebuilding the map at each decision made it 0: prev == mean)."""
    mp, fp, g = load_model_params(), load_fleet_wind_params(), _graph()
    m = fleet_map(fp, mp.planner.confidence, WindMapParams())
    w1 = decision_inputs(g, mp, {"t_s": 100.0}, (0.0, 0.0), WindMapParams(), None, _obs(100.0, 6.0), fmap=m)
    w2 = decision_inputs(g, mp, {"t_s": 110.0}, (0.0, 0.0), WindMapParams(), w1.mean_ne_m_s, _obs(110.0, 3.0), fmap=m)
    np.testing.assert_array_equal(w2.prev_mean_ne_m_s, w1.mean_ne_m_s)
    assert np.abs(w2.mean_ne_m_s - w2.prev_mean_ne_m_s).max() > 0.5
    # the same through a map rebuilt from the logged observations (ewr replay): prev is the argument
    w2r = decision_inputs(g, mp, {"t_s": 110.0}, (0.0, 0.0), WindMapParams(), w1.mean_ne_m_s,
                          [dataclasses.asdict(o) for o in m.observations()], fp)
    np.testing.assert_allclose(w2r.mean_ne_m_s, w2.mean_ne_m_s, rtol=1e-12)
    np.testing.assert_allclose(w2r.eps_m_s, w2.eps_m_s, rtol=1e-12)
    np.testing.assert_array_equal(w2r.prev_mean_ne_m_s, w1.mean_ne_m_s)


def test_merge_is_incremental():
    mp, fp = load_model_params(), load_fleet_wind_params()
    m = fleet_map(fp, mp.planner.confidence)
    assert merge_observations(m, _obs(100.0, 6.0)) == 3
    assert merge_observations(m, _obs(100.0, 6.0)) == 0          # nothing newer: nothing added
    assert merge_observations(m, _obs(90.0, 2.0)) == 0           # older: ignored
    assert merge_observations(m, _obs(120.0, 7.0)[:1]) == 1
    assert m.latest_t_s("uav0") == 120.0 and m.latest_t_s("uav1") == 100.0


def test_single_uav_prev_mean_vector_or_per_edge():
    mp, g = load_model_params(), _graph()
    est = {"t_s": 5.0, "north_m_s": 3.0, "east_m_s": -1.0, "eps_m_s": 0.5, "tau_s": 1.0, "converged": True}
    a = decision_inputs(g, mp, est, (0.0, 0.0), WindMapParams(), (1.0, 1.0))
    b = decision_inputs(g, mp, est, (0.0, 0.0), WindMapParams(), np.tile([1.0, 1.0], (g.n_edges, 1)))
    np.testing.assert_array_equal(a.prev_mean_ne_m_s, b.prev_mean_ne_m_s)
    np.testing.assert_array_equal(a.prev_mean_ne_m_s[0], [1.0, 1.0])


def test_fleet_decision_without_params_is_an_error():
    from agent.core.errors import InputError

    with pytest.raises(InputError, match="fleet_params"):
        decision_inputs(_graph(), load_model_params(), {"t_s": 1.0}, (0.0, 0.0), WindMapParams(), None, _obs(1.0, 5.0))
