"""The compiled kernels equal their vectorized references (equivalence tests)."""

from __future__ import annotations

import numpy as np
import pytest

from agent.core.graph import EdgeWind, update_edges, update_edges_kernel
from agent.core.params import ModelParams
from agent.core.planners import EWRPlanner
from agent.core.step import ReturnWindows, StepContext, UavObservation
from tests.agent.core.graphs import knn_graph
from tests.agent.core.test_return_safety import case_params, fly, make_case

P = ModelParams()


def random_wind(g, rng, scale):
    mean = rng.normal(0, scale, (g.n_edges, 2))
    eps = rng.uniform(0, 3, g.n_edges)
    eps[::7] = 0.0
    return EdgeWind(mean, eps, rng.uniform(0, 60, g.n_edges), mean + rng.normal(0, 1, (g.n_edges, 2)))


@pytest.mark.parametrize("seed", range(6))
def test_edge_update_kernel_equals_numpy(seed):
    rng = np.random.default_rng(seed)
    g = knn_graph(80, seed)
    for scale in (0.0, 4.0, 9.0, 14.0):
        w = random_wind(g, rng, scale)
        for payload in (0.0, 0.5):
            a, b = update_edges(g, w, P, payload), update_edges_kernel(g, w, P, payload)
            for name in ("energy_wh", "de_w_wh", "sigma_e_wh", "penalty_wh", "cost", "duration_s", "duration_max_s",
                         "robust_energy_wh"):
                x, y = getattr(a, name), getattr(b, name)
                assert np.array_equal(np.isinf(x), np.isinf(y)), name
                f = np.isfinite(x)
                np.testing.assert_allclose(y[f], x[f], rtol=1e-12, atol=1e-12, err_msg=name)
            assert np.array_equal(a.robust_ok, b.robust_ok)


@pytest.mark.parametrize("seed", range(6))
def test_kernel_return_plan_equals_scipy(seed):
    rng = np.random.default_rng(seed)
    g = knn_graph(120, seed, n_targets=4)
    lo = np.concatenate([[-np.inf], rng.uniform(0, 600, 3)])
    win = ReturnWindows(lo, np.concatenate([[np.inf], lo[1:] + 300]))
    w = random_wind(g, rng, 6.0)
    ref = StepContext(g, P, 100.0, w, win, backend="reference")
    ker = StepContext(g, P, 100.0, w, win, backend="kernel")
    for payload in (0.0, 0.5):
        st = ref.state(payload)
        for depot_only in (False, True):
            a = ref.return_plan("robust", st.robust_energy_wh, st.duration_max_s, payload, depot_only, st.sigma_e_wh)
            b = ker.return_plan("robust", st.robust_energy_wh, st.duration_max_s, payload, depot_only, st.sigma_e_wh)
            assert np.array_equal(np.isinf(a.e_ret_wh), np.isinf(b.e_ret_wh))
            f = np.isfinite(a.e_ret_wh)
            np.testing.assert_allclose(b.e_ret_wh[f], a.e_ret_wh[f], rtol=1e-12)
            np.testing.assert_allclose(b.t_ret_s[f], a.t_ret_s[f], rtol=1e-9)
            np.testing.assert_allclose(b.sigma_ret_wh[f], a.sigma_ret_wh[f], rtol=1e-9, atol=1e-12)
            assert np.array_equal(a.target[f], b.target[f])


def test_ewr_decisions_equal_between_backends():
    """300 seeded sorties of the return-safety generator: identical paths and outcomes."""
    for seed in range(300):
        case = make_case(seed)
        params = case_params(case)
        runs = [fly(case, params, EWRPlanner(), backend=backend) for backend in ("reference", "kernel")]
        a, b = runs
        assert a.path == b.path, f"seed {seed}"
        assert a.outcome == b.outcome and a.energy_left_wh == pytest.approx(b.energy_left_wh, rel=1e-12)
        assert a.m_min_wh == pytest.approx(b.m_min_wh, rel=1e-9, abs=1e-9)


def test_kernel_margins_equal_reference_margins():
    rng = np.random.default_rng(3)
    g = knn_graph(60, 3)
    win = ReturnWindows.depot_only(g.targets.size)
    w = random_wind(g, rng, 5.0)
    obs = UavObservation(0, 0.0, 7, 31, "outbound_loaded", 0.5, 70.0, 2.0)
    pl_k, pl_r = EWRPlanner(), EWRPlanner()
    dk = pl_k.decide(StepContext(g, P, 0.0, w, win, backend="kernel"), obs)
    dr = pl_r.decide(StepContext(g, P, 0.0, w, win, backend="reference"), obs)
    assert dk.edge == dr.edge and dk.path == dr.path
    out = g.out_edges(7)
    ref = StepContext(g, P, 0.0, w, win, backend="reference")
    m_ref, _ = ref.margin_terms(obs, out)
    st = ref.state(0.5)
    mk = pl_k.last_margins[0]
    f = st.robust_ok[out]
    np.testing.assert_allclose(mk[f], m_ref[f], rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("seed", range(8))
def test_fleet_context_decisions_equal_the_reference(seed):
    """The pruned, compiled fleet step decides exactly as the numpy/scipy reference with full searches and
    the same energy limit (a node whose E_ret exceeds it has no return path in both: seed 6 has a UAV whose
    own return needs 212 Wh against the 200 Wh limit, once a disagreement)."""
    from agent.core.planners.fleet import fleet_context
    from agent.core.graph import cost_to_goal, follow
    from agent.core.scenario import generate_scenario
    from agent.core.step import graph_and_windows

    sc = generate_scenario(20, 4, seed=seed)
    g, win = graph_and_windows(sc)
    rng = np.random.default_rng(seed)
    w = random_wind(g, rng, 3.0 + seed)
    obs = []
    for uav, custs in enumerate(sc.assignment):
        goal = int(custs[0])
        route = follow(cost_to_goal(g, g.length_m, goal)[1], sc.depot, g.n_nodes)
        node = int(route[int(rng.integers(0, max(len(route) - 1, 1)))])
        obs.append(UavObservation(uav, 0.0, node, goal, "outbound_loaded", 0.5 * (uav % 2), 100.0, 2.0))
    fast = fleet_context(g, P, 0.0, w, win, obs)
    ref = StepContext(g, P, 0.0, w, win, backend="reference", energy_limit_wh=fast.energy_limit_wh)
    pk, pr = EWRPlanner(), EWRPlanner()
    n_forward = 0
    for o in obs:
        dk, dr = pk.decide(fast, o), pr.decide(ref, o)
        assert (dk.edge, dk.returning, dk.path, dk.reason) == (dr.edge, dr.returning, dr.path, dr.reason)
        n_forward += not dk.returning
    assert seed > 4 or n_forward > 0  # calm-ish seeds must include real forward decisions
