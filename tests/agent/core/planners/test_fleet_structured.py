"""FleetEWR = EWRPlanner under the structured claim (winds with a shared error, as the agent's and the
campaign's, agent.core.planners.fleet.local_edge_wind), and the pieces the fleet kernel's structured E_ret
is made of:

- whole fleet missions with eps_shared > 0 decide exactly as one EWRPlanner per UAV (decisions, margins,
  certificates): the fleet kernel tightens E_ret only at the nodes its decisions read, StepContext on every
  node, and the two must agree wherever a decision looks;
- :func:`agent.core.kernels.structured_return_bound` with a focus gives, at the focus nodes, exactly the
  values of the whole-tree pass (bit for bit), over random trees with ties;
- the vectorized per-edge worst case (:func:`agent.core.kernels._edge_max_polygon`) is bit-identical to the
  scalar one (:func:`agent.core.kernels._edge_max_e`) at every shared vertex, unflyable vertices included.
"""

from __future__ import annotations

import numpy as np

from agent.core import kernels as kn
from agent.core.graph import EdgeWind, pay_coef_array
from agent.core.params import ModelParams
from tests.agent.core.graphs import knn_graph
from tests.agent.core.planners import test_fleet_kernel as tfk

P = ModelParams()


def _structured_wind(g, rng, scale):
    """Like the fleet test's wind, with one shared error under every edge's own deviation."""
    base = rng.normal(0, scale, 2)
    mean = base + rng.normal(0, 0.3 * scale + 0.2, (g.n_edges, 2))
    shared = float(rng.uniform(0.1, 1.2))
    eps = shared + rng.uniform(0.0, 1.5, g.n_edges)
    eps[rng.random(g.n_edges) < 0.1] = shared   # edges with no own deviation
    return EdgeWind(mean, eps, rng.uniform(0, 40, g.n_edges), mean + rng.normal(0, 0.5, (g.n_edges, 2)),
                    eps_shared_m_s=shared)


def test_fleet_missions_with_a_shared_error_decide_exactly_as_the_per_uav_planners(monkeypatch):
    monkeypatch.setattr(tfk, "_wind", _structured_wind)
    reasons = tfk.Counter()
    for seed in range(8):
        reasons += tfk._fly_fleet(seed, 30)
    assert reasons["admissible"] > 150, reasons     # the missions exercise the forward rule and the returns
    assert sum(v for k, v in reasons.items() if k.startswith("returning")) > 50, reasons


def _tree_case(seed):
    rng = np.random.default_rng(seed)
    g = knn_graph(int(rng.integers(15, 90)), seed, half_m=float(rng.uniform(1500, 5000)))
    speed = float(rng.uniform(0.0, 12.0))            # strong winds: some vertices unflyable
    th = rng.uniform(0, 2 * np.pi)
    mean = speed * np.array([np.cos(th), np.sin(th)])[None, :] + rng.normal(0, 1.0, (g.n_edges, 2))
    shared = float(rng.uniform(0.05, 3.0))
    eps = shared + rng.uniform(0.0, 2.0, g.n_edges)
    pay = np.vstack([pay_coef_array(P, 0.5), pay_coef_array(P, 0.0)])
    va = P.uav.airspeed_m_s
    # edge bounds: each edge's worst case over its whole disk, independent of the others (the per-edge sum)
    robust = np.array([kn._edge_max_e(k, 0.0, 0.0, eps[k] * kn.POLY_R, g.length_m, g.unit_ne, mean, pay, seed % 2, va)
                       for k in range(g.n_edges)])
    if seed % 3 == 0:
        robust = np.ceil(robust * 2.0) / 2.0         # ties in E_ret
    ka = g.kernel_arrays()
    n = g.n_nodes
    dist, t_ret, s_ret = np.empty(n), np.empty(n), np.empty(n)
    hop, nedge, root = np.empty(n, np.int64), np.empty(n, np.int64), np.empty(n, np.int64)
    settled = np.empty(n, np.bool_)
    hk, hn = np.empty(g.n_edges + n + 10), np.empty(g.n_edges + n + 10, np.int64)
    offsets = rng.uniform(0.0, 4.0, ka["targets"].size)
    stops = rng.choice(n, size=int(rng.integers(1, n)), replace=False).astype(np.int64) if seed % 2 \
        else np.zeros(0, np.int64)
    kn.reverse_search(ka["rev_ptr"], ka["rev_src"], ka["rev_eid"], robust, ka["targets"], offsets, robust, robust,
                      float(rng.uniform(10.0, 200.0)), stops, dist, hop, nedge, root, t_ret, s_ret, settled, hk, hn)
    return rng, g, mean, eps, shared, pay, va, robust, dist, hop, nedge


def test_structured_bound_on_the_focus_equals_the_whole_tree_pass():
    tightened = 0
    for seed in range(60):
        rng, g, mean, eps, shared, pay, va, robust, dist, hop, nedge = _tree_case(seed)
        p = seed % 2
        whole, e_whole = dist.copy(), np.empty_like(dist)
        kn.structured_return_bound(whole, hop, nedge, robust, g.length_m, g.unit_ne, mean, eps, shared, pay, p, va,
                                   e_whole, np.zeros(0, np.bool_))
        focus = rng.random(g.n_nodes) < rng.uniform(0.05, 0.6)
        part, e_part = dist.copy(), np.empty_like(dist)
        kn.structured_return_bound(part, hop, nedge, robust, g.length_m, g.unit_ne, mean, eps, shared, pay, p, va,
                                   e_part, focus)
        assert np.array_equal(part[focus], whole[focus]), seed
        assert np.array_equal(e_part, e_whole) and np.array_equal(e_whole, dist), seed
        assert np.all((part == whole) | (part == dist)), seed   # elsewhere: tightened as well, or the sum
        tightened += int(np.sum(whole[focus] < dist[focus]))
    assert tightened > 100   # the comparison is not vacuous: the shared error does tighten E_ret


def test_vectorized_edge_worst_case_is_bit_identical_to_the_scalar_one():
    n_inf = 0
    for seed in range(40):
        _, g, mean, eps, shared, pay, va, *_ = _tree_case(seed)
        vert = kn.structured_workspace(0, shared)[0]
        dn, de, pc, ps, tmp, out = vert[0], vert[1], vert[2], vert[3], vert[4], vert[5]
        for k in range(g.n_edges):
            rr = max(eps[k] - shared, 0.0) * kn.POLY_R
            p = k % 2
            kn._edge_max_polygon(k, dn, de, rr, g.length_m, g.unit_ne, mean, pay, p, va, pc, ps, tmp, out)
            want = [kn._edge_max_e(k, dn[j], de[j], rr, g.length_m, g.unit_ne, mean, pay, p, va)
                    for j in range(kn.POLY_N)]
            assert out.tolist() == want, (seed, k)
            n_inf += int(np.isinf(out).sum())
    assert n_inf > 0   # unflyable vertices were exercised
