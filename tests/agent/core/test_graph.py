"""Energy graph: compiled searches against networkx, vectorized tree sums, bad input."""

from __future__ import annotations

import math

import networkx as nx
import numpy as np
import pytest

from agent.core.planners.fleet import check_assignment, fleet_step
from agent.core.graph import (EdgeWind, compile_graph, cost_to_goal, follow, next_edges, nominal_edge_energy_wh,
                              return_search, tree_accumulate, update_edges)
from agent.core.params import ModelParams
from agent.core.planners import EWRPlanner
from agent.core.step import ReturnWindows, UavObservation
from agent.core.errors import GraphError, InputError, ScenarioError
from tests.agent.core.graphs import knn_graph

P = ModelParams()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_update_searches_match_networkx(seed):
    g = knn_graph(60, seed)
    rng = np.random.default_rng(seed)
    wind = EdgeWind(rng.normal(0, 4, (g.n_edges, 2)), rng.uniform(0, 2, g.n_edges), rng.uniform(0, 30, g.n_edges),
                    rng.normal(0, 4, (g.n_edges, 2)))
    st = update_edges(g, wind, P, 0.5)
    w = st.robust_energy_wh
    dist, hop = return_search(g, w, np.zeros(g.targets.size))
    nxg = g.to_networkx({"w": w})
    finite = [(a, b) for a, b, d in nxg.edges(data=True) if not math.isfinite(d["w"])]
    nxg.remove_edges_from(finite)
    ref = nx.multi_source_dijkstra_path_length(nxg.reverse(copy=True), set(g.targets.tolist()), weight="w")
    for v in range(g.n_nodes):
        assert dist[v] == pytest.approx(ref.get(v, math.inf), rel=1e-12)
        if math.isfinite(dist[v]):
            p = follow(hop, v, g.n_nodes)
            assert p[-1] in set(g.targets.tolist())
            assert sum(w[g.edge_id(a, b)] for a, b in zip(p[:-1], p[1:])) == pytest.approx(dist[v], rel=1e-12)
    goal = int(rng.integers(g.n_nodes))
    d2, _ = cost_to_goal(g, st.cost, goal)
    nxc = g.to_networkx({"c": st.cost})
    nxc.remove_edges_from([(a, b) for a, b, d in nxc.edges(data=True) if not math.isfinite(d["c"])])
    ref2 = nx.single_source_dijkstra_path_length(nxc.reverse(copy=True), goal, weight="c")
    for v in range(g.n_nodes):
        assert d2[v] == pytest.approx(ref2.get(v, math.inf), rel=1e-12)


def test_target_offsets_shift_the_multi_source_search():
    g = knn_graph(40, 5)
    w = nominal_edge_energy_wh(g, P, 0.0)
    off = np.zeros(g.targets.size)
    off[1:] = 1e6  # only the depot is affordable
    dist, hop = return_search(g, w, off)
    for v in range(g.n_nodes):
        assert follow(hop, v, g.n_nodes)[-1] == 0


def test_tree_accumulate_equals_walking_the_paths():
    g = knn_graph(80, 3)
    w = nominal_edge_energy_wh(g, P, 0.0)
    dist, hop = return_search(g, w, np.zeros(g.targets.size))
    vals = np.stack([w, g.length_m], axis=1)
    sums, root = tree_accumulate(hop, next_edges(g, hop), vals)
    for v in range(g.n_nodes):
        p = follow(hop, v, g.n_nodes)
        assert root[v] == p[-1]
        assert sums[v, 0] == pytest.approx(dist[v], rel=1e-12)
        assert sums[v, 1] == pytest.approx(sum(g.length_m[g.edge_id(a, b)] for a, b in zip(p[:-1], p[1:])))


def test_zero_wind_update_is_nominal_and_exports():
    g = knn_graph(30, 1)
    st = update_edges(g, EdgeWind.uniform(g.n_edges), P, 0.0)
    assert np.allclose(st.energy_wh, nominal_edge_energy_wh(g, P, 0.0))
    assert np.all(st.de_w_wh == 0) and np.all(st.robust_ok)
    nxg = g.to_networkx({"energy_wh": st.energy_wh})
    assert nxg.number_of_edges() == g.n_edges and nxg.number_of_nodes() == g.n_nodes


def test_compiled_graph_is_compact():
    g = knn_graph(2000, 0, half_m=20000, k=10)
    assert g.nbytes() / g.n_edges <= 200


def test_bad_inputs_say_what_is_wrong():
    g = knn_graph(20, 0)
    wind = EdgeWind.uniform(g.n_edges)
    wind.mean_ne_m_s[7, 1] = np.nan
    with pytest.raises(InputError, match="edge 7"):
        update_edges(g, wind, P, 0.0)
    wind = EdgeWind.uniform(g.n_edges, eps_m_s=1.0)
    wind.eps_m_s[3] = -1.0
    with pytest.raises(InputError, match="eps_m_s: edge 3 is negative"):
        update_edges(g, wind, P, 0.0)
    wind = EdgeWind.uniform(g.n_edges)
    wind.tau_s[2] = np.inf
    with pytest.raises(InputError, match="tau_s: edge 2"):
        update_edges(g, wind, P, 0.0)
    ne = np.array([[0.0, 0.0], [0.0, 0.0], [100.0, 0.0]])
    with pytest.raises(GraphError, match="length 0.0 m must be positive"):
        compile_graph(ne, [0, 1], [1, 2], [0])
    with pytest.raises(GraphError, match="not a node id"):
        compile_graph(ne, [0, 5], [1, 2], [0])
    with pytest.raises(GraphError, match="duplicate edge 0 -> 2"):
        compile_graph(ne, [0, 0], [2, 2], [0])
    with pytest.raises(GraphError, match="not finite"):
        compile_graph(np.array([[0.0, np.nan], [1.0, 1.0]]), [0], [1], [0])


def test_unreachable_return_target_and_empty_assignment():
    ne = np.array([[0.0, 0.0], [500.0, 0.0], [1000.0, 0.0], [1500.0, 0.0]])
    # 3 can be reached but has no way back: 0 <-> 1 -> 2 -> 3
    g = compile_graph(ne, [0, 1, 1, 2], [1, 0, 2, 3], [0])
    with pytest.raises(GraphError, match="customer 3: no return target"):
        check_assignment(g, ((3,),), 0)
    with pytest.raises(ScenarioError, match="empty assignment"):
        check_assignment(g, ((), ()), 0)
    check_assignment(g, ((1,),), 0)


def test_observation_with_nan_energy_is_rejected():
    g = knn_graph(20, 0)
    win = ReturnWindows.depot_only(g.targets.size)
    obs = UavObservation(0, 0.0, 0, 5, "outbound_loaded", 0.5, math.nan, 2.0)
    with pytest.raises(InputError, match="energy_rem_wh is nan"):
        fleet_step(g, P, 0.0, EdgeWind.uniform(g.n_edges), win, {0: EWRPlanner()}, [obs])
