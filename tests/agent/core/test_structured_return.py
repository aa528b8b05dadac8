"""E_ret under the structured claim (agent.core.kernels.structured_return_bound, used by StepContext.return_plan
and the fleet kernel): sound against dense sampling of the claimed set, never above the per-edge sum, and
the sampling catches a weakened bound."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from agent.core.energy import power_terms
from agent.core.graph import EdgeWind, follow
from agent.core.params import ModelParams
from agent.core.step import ReturnWindows, StepContext
from tests.agent.core.graphs import knn_graph

PAYLOAD_KG = 0.5


def _case(seed: int):
    rng = np.random.default_rng(seed)
    g = knn_graph(int(rng.integers(20, 45)), seed, half_m=float(rng.uniform(1500, 3500)))
    speed = float(rng.uniform(0.0, 8.0))
    th = rng.uniform(0, 2 * np.pi)
    mean = speed * np.array([np.cos(th), np.sin(th)])[None, :] + rng.normal(0, 0.6, (g.n_edges, 2))
    eps_shared = float(rng.uniform(0.3, 2.5))
    eps = eps_shared + rng.uniform(0.0, 1.5, g.n_edges)
    w = EdgeWind(mean, eps, np.full(g.n_edges, 2.0), mean.copy(), eps_shared_m_s=eps_shared)
    win = ReturnWindows(np.full(g.targets.size, -np.inf), np.full(g.targets.size, np.inf))
    return g, w, win


def _true_energy_wh(g, truth_ne, params, edges) -> float:
    """Energy of the edges under a true wind (one vector per edge), the model's E_t(e) (eq. edge_energy)."""
    t = power_terms(params, PAYLOAD_KG)
    va = params.uav.airspeed_m_s
    total = 0.0
    for k in edges:
        u = g.unit_ne[k]
        wp = truth_ne[k, 0] * u[0] + truth_ne[k, 1] * u[1]
        wq = -truth_ne[k, 0] * u[1] + truth_ne[k, 1] * u[0]
        rad = va * va - wq * wq
        vg = math.sqrt(rad) + wp if rad > 0 else -1.0
        if vg <= 0.0:
            return math.inf
        total += g.length_m[k] / 3600.0 * (t.p_nominal_w + t.a_par_w_per_m2s2 * wp * wp
                                           + t.a_perp_w_per_m2s2 * wq * wq) / vg
    return total


def _worst_own(g, centre, radius, params, n_angles=360):
    """Per edge, the own deviation on its circle that maximizes the edge's energy (adversarial)."""
    from tests.agent.core.test_return_safety import worst_direction

    return worst_direction(g, centre, radius, payload_kg=PAYLOAD_KG, params=params, n_angles=n_angles) \
        * np.asarray(radius)[:, None]


def _violations(g, w, win, params, backend, n_shared=48, weaken=None):
    ctx = StepContext(g, params, 0.0, w, win, backend=backend)
    st = ctx.state(PAYLOAD_KG)
    rp = ctx.return_plan("robust", st.robust_energy_wh, st.duration_max_s, PAYLOAD_KG, sigma_wh=st.sigma_e_wh)
    e_cert = rp.e_ret_wh.copy()
    if weaken == "shared_at_centre":      # the shared error ignored: only the own deviations
        w0 = dataclasses.replace(w, eps_m_s=w.eps_m_s - w.eps_shared_m_s, eps_shared_m_s=0.0)
        c0 = StepContext(g, params, 0.0, w0, win, backend=backend)
        s0 = c0.state(PAYLOAD_KG)
        e_cert = c0.return_plan("robust", s0.robust_energy_wh, s0.duration_max_s, PAYLOAD_KG).e_ret_wh
    assert np.all(e_cert[np.isfinite(rp.e_sum_wh)] <= rp.e_sum_wh[np.isfinite(rp.e_sum_wh)] + 1e-9) or weaken
    own = w.eps_m_s - w.eps_shared_m_s
    bad = []
    for j in range(n_shared):                # the shared error on its boundary, densely
        a = 2 * math.pi * j / n_shared
        d = w.eps_shared_m_s * np.array([math.cos(a), math.sin(a)])
        centre = w.mean_ne_m_s + d[None, :]
        truth = centre + _worst_own(g, centre, own, params)
        for v in range(g.n_nodes):
            if not math.isfinite(rp.e_ret_wh[v]) or v in set(g.targets.tolist()):
                continue
            path = follow(rp.next_hop, v, g.n_nodes)
            edges = [g.edge_id(x, y) for x, y in zip(path[:-1], path[1:])]
            tail = rp.e_sum_wh[v] - sum(float(st.robust_energy_wh[k]) for k in edges)
            true_wh = _true_energy_wh(g, truth, params, edges) + tail
            if true_wh > e_cert[v] + 1e-9:
                bad.append((v, j, true_wh, float(e_cert[v])))
    return bad, rp


@pytest.mark.parametrize("backend", ["kernel", "reference"])
@pytest.mark.parametrize("seed", range(6))
def test_structured_e_ret_is_sound_and_never_above_the_sum(seed, backend):
    params = ModelParams()
    g, w, win = _case(seed)
    bad, rp = _violations(g, w, win, params, backend)
    assert bad == [], f"seed {seed}: true return energy above the structured E_ret: {bad[:3]}"
    fin = np.isfinite(rp.e_sum_wh)
    assert np.all(rp.e_ret_wh[fin] <= rp.e_sum_wh[fin] + 1e-9)
    assert np.any(rp.e_ret_wh[fin] < rp.e_sum_wh[fin] - 1e-6), "the structure never tightened anything"


def test_kernel_and_reference_give_the_same_structured_e_ret():
    params = ModelParams()
    for seed in range(4):
        g, w, win = _case(seed)
        out = []
        for backend in ("kernel", "reference"):
            ctx = StepContext(g, params, 0.0, w, win, backend=backend)
            st = ctx.state(PAYLOAD_KG)
            out.append(ctx.return_plan("robust", st.robust_energy_wh, st.duration_max_s, PAYLOAD_KG).e_ret_wh)
        np.testing.assert_allclose(out[0], out[1], rtol=1e-9, atol=1e-9)


def test_the_sampling_catches_a_bound_that_ignores_the_shared_error():
    params = ModelParams()
    caught = 0
    for seed in range(6):
        g, w, win = _case(seed)
        bad, _ = _violations(g, w, win, params, "kernel", n_shared=24, weaken="shared_at_centre")
        caught += bool(bad)
    assert caught >= 4, f"a bound without the shared error went unnoticed in {6 - caught} of 6 cases"
