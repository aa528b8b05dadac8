"""Tests for agent.core.scenario: sizes, determinism, graph structure, truck schedule, assignment,
validation."""

from __future__ import annotations

import dataclasses
import math
import time

import networkx as nx
import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from agent.core.scenario import (
    KIND_CUSTOMER,
    KIND_DEPOT,
    KIND_TRUCK_STOP,
    KIND_WAYPOINT,
    PAPER_SIZES,
    Scenario,
    default_area_m,
    generate_large_graph,
    generate_scenario,
    paper_size,
    validate_scenario,
)
from agent.core.errors import ScenarioError

ARRAY_FIELDS = ("ne_m", "edge_src", "edge_dst", "kind", "customers", "uav_customers",
                "truck_customers", "truck_stops", "truck_arrive_s", "truck_depart_s")


def _strongly_connected_scipy(s: Scenario) -> bool:
    g = coo_matrix((np.ones(s.n_edges), (s.edge_src, s.edge_dst)), shape=(s.n_nodes, s.n_nodes))
    n_comp, _ = connected_components(g, directed=True, connection="strong")
    return n_comp == 1


def _same(a: Scenario, b: Scenario) -> bool:
    return (all(np.array_equal(getattr(a, f), getattr(b, f)) for f in ARRAY_FIELDS)
            and a.assignment == b.assignment and a.truck_return_s == b.truck_return_s
            and a.area_m == b.area_m and a.depot == b.depot and a.n_uavs == b.n_uavs)


def _dist_to_polyline(p: np.ndarray, line: np.ndarray) -> np.ndarray:
    out = np.full(p.shape[0], np.inf)
    for a, b in zip(line[:-1], line[1:]):
        ab = b - a
        t = np.clip(((p - a) @ ab) / max(ab @ ab, 1e-12), 0.0, 1.0)
        out = np.minimum(out, np.linalg.norm(p - (a + t[:, None] * ab), axis=1))
    return out


@pytest.fixture(scope="module")
def paper_scenarios() -> dict[int, Scenario]:
    return {c: generate_scenario(c, u, seed=7) for c, u, _, _ in PAPER_SIZES}


# ------------------------------------------------------------------------------------ sizes


def test_paper_size_table_is_exact() -> None:
    for c, u, n, e in PAPER_SIZES:
        assert paper_size(c) == (u, n, e)


def test_paper_size_interpolates_between_rows() -> None:
    u, n, e = paper_size(40)
    assert 6 <= u <= 8 and 116 < n < 184 and 728 < e < 1326 and e % 2 == 0
    assert paper_size(200)[1] > paper_size(100)[1]
    with pytest.raises(ScenarioError, match="n_customers"):
        paper_size(0)


def test_default_area_grows_gently() -> None:
    assert default_area_m(10) == pytest.approx(6000.0)
    assert default_area_m(100) == pytest.approx(10000.0)
    assert default_area_m(30) < default_area_m(50)


@pytest.mark.parametrize("row", PAPER_SIZES, ids=lambda r: f"C{r[0]}")
def test_paper_sizes_match_table(row: tuple[int, int, int, int],
                                 paper_scenarios: dict[int, Scenario]) -> None:
    c, u, n_want, e_want = row
    s = paper_scenarios[c]
    print(f"customers={c} uavs={u}: nodes {s.n_nodes} (paper {n_want}), "
          f"edges {s.n_edges} (paper {e_want}), stops {s.truck_stops.size}")
    assert abs(s.n_nodes - n_want) <= 0.1 * n_want
    assert abs(s.n_edges - e_want) <= 0.1 * e_want
    assert s.n_uavs == u and s.customers.size == c
    assert nx.is_strongly_connected(s.to_networkx())
    validate_scenario(s)


@pytest.mark.parametrize("c", [10, 100])
def test_sizes_exact_across_seeds(c: int) -> None:
    u, n, e = paper_size(c)
    for seed in range(8):
        s = generate_scenario(c, u, seed=seed)
        assert (s.n_nodes, s.n_edges) == (n, e)


def test_explicit_targets() -> None:
    s = generate_scenario(20, 4, seed=1, target_nodes=100, target_edges=600)
    assert (s.n_nodes, s.n_edges) == (100, 600)
    assert generate_scenario(10, 2, seed=1, target_edges=187).n_edges == 186  # pairs: even
    s = generate_scenario(10, 2, seed=1, target_nodes=60)  # edges from the paper's out-degree
    assert s.n_nodes == 60 and abs(s.n_edges / 60 - 186 / 42) < 0.1


# ------------------------------------------------------------------------------ determinism


@pytest.mark.parametrize("c,u", [(10, 2), (50, 8), (100, 12)])
def test_same_seed_identical_different_seed_differs(c: int, u: int) -> None:
    a = generate_scenario(c, u, seed=11)
    b = generate_scenario(c, u, seed=11)
    d = generate_scenario(c, u, seed=12)
    assert _same(a, b)
    assert not np.array_equal(a.ne_m, d.ne_m)
    assert not _same(a, d)


def test_large_graph_deterministic() -> None:
    a = generate_large_graph(2000, seed=3)
    b = generate_large_graph(2000, seed=3)
    d = generate_large_graph(2000, seed=4)
    assert _same(a, b) and not _same(a, d)


def test_arrays_are_read_only(paper_scenarios: dict[int, Scenario]) -> None:
    s = paper_scenarios[10]
    with pytest.raises(ValueError):
        s.ne_m[0, 0] = 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.seed = 3  # type: ignore[misc]


# ------------------------------------------------------------------------------ graph shape


@pytest.mark.parametrize("c", [10, 50, 100])
def test_graph_structure(c: int, paper_scenarios: dict[int, Scenario]) -> None:
    s = paper_scenarios[c]
    assert s.ne_m.dtype == np.float64 and s.ne_m.shape == (s.n_nodes, 2)
    assert s.edge_src.dtype == np.int32 and s.edge_dst.dtype == np.int32
    assert s.kind.dtype == np.int8
    assert np.all(s.ne_m[s.depot] == 0.0) and s.kind[s.depot] == KIND_DEPOT
    assert np.all(np.abs(s.ne_m) <= 0.5 * s.area_m)
    key = s.edge_src.astype(np.int64) * s.n_nodes + s.edge_dst
    assert np.all(np.diff(key) > 0)  # sorted by (src, dst) and unique
    assert not np.any(s.edge_src == s.edge_dst)
    rev = np.sort(s.edge_dst.astype(np.int64) * s.n_nodes + s.edge_src)
    assert np.array_equal(rev, key)  # both directions of every link
    length = s.edge_length_m()
    assert length.min() >= 50.0
    assert length.max() <= 0.35 * s.area_m
    # Paths have several hops: the typical edge is much shorter than the area.
    assert np.median(length) < 0.2 * s.area_m
    counts = np.bincount(s.kind, minlength=4)
    assert counts[KIND_DEPOT] == 1 and counts[KIND_CUSTOMER] == c
    assert counts[KIND_TRUCK_STOP] == s.truck_stops.size > 0
    assert counts[KIND_WAYPOINT] == s.n_nodes - 1 - c - s.truck_stops.size > 0


def test_to_networkx_attributes(paper_scenarios: dict[int, Scenario]) -> None:
    s = paper_scenarios[20]
    g = s.to_networkx()
    assert g.number_of_nodes() == s.n_nodes and g.number_of_edges() == s.n_edges
    u, v = int(s.edge_src[5]), int(s.edge_dst[5])
    assert g.edges[u, v]["length_m"] == pytest.approx(s.edge_length_m()[5])
    c = int(s.customers[0])
    assert g.nodes[c]["kind"] == KIND_CUSTOMER
    assert (g.nodes[c]["north_m"], g.nodes[c]["east_m"]) == tuple(s.ne_m[c])


# ---------------------------------------------------------------------------- large graphs


@pytest.mark.parametrize("n", [1_000, 10_000])
def test_large_graph_sizes(n: int) -> None:
    t0 = time.perf_counter()
    s = generate_large_graph(n, seed=0)
    dt = time.perf_counter() - t0
    print(f"large graph: {s.n_nodes} nodes, {s.n_edges} edges in {dt:.2f} s")
    assert s.n_nodes == n
    assert abs(s.n_edges - 10 * n) <= 0.1 * 10 * n
    assert _strongly_connected_scipy(s)
    assert s.edge_length_m().min() >= 50.0
    assert s.n_uavs == 12 and all(1 <= len(a) <= 2 for a in s.assignment)
    assert dt < 5.0


def test_large_graph_edges_per_node() -> None:
    s = generate_large_graph(1_000, seed=1, edges_per_node=6.0)
    assert s.n_edges == 6_000
    with pytest.raises(ScenarioError, match="n_nodes"):
        generate_large_graph(20, seed=0)
    with pytest.raises(ScenarioError, match="edges_per_node"):
        generate_large_graph(1_000, seed=0, edges_per_node=0.0)


@pytest.mark.soak
def test_large_graph_100k() -> None:
    t0 = time.perf_counter()
    s = generate_large_graph(100_000, seed=0)
    dt = time.perf_counter() - t0
    print(f"large graph: {s.n_nodes} nodes, {s.n_edges} edges in {dt:.2f} s")
    assert s.n_nodes == 100_000
    assert abs(s.n_edges - 1_000_000) <= 100_000
    assert _strongly_connected_scipy(s)
    assert dt < 15.0


# ---------------------------------------------------------------------------- truck schedule


@pytest.mark.parametrize("speed,dwell", [(8.0, 240.0), (12.5, 0.0), (5.0, 600.0)])
@pytest.mark.parametrize("waits", [False, True])
def test_truck_schedule_consistent(speed: float, dwell: float, waits: bool) -> None:
    s = generate_scenario(30, 6, seed=5, truck_speed_m_s=speed, dwell_s=dwell, truck_waits=waits)
    arr, dep = s.truck_arrive_s, s.truck_depart_s
    assert arr.shape == dep.shape == s.truck_stops.shape
    assert np.all(np.diff(arr) > 0)
    assert np.all(dep >= arr)
    if not waits:
        np.testing.assert_allclose(dep - arr, dwell)
    else:
        # the truck waits at each stop for the busiest UAV's sorties from it (out-and-back at 8 m/s + 300 s)
        homes = np.concatenate([[s.depot], s.truck_stops])
        need = np.zeros((len(s.assignment), s.truck_stops.size))
        for i, lst in enumerate(s.assignment):
            for c in lst:
                d = np.linalg.norm(s.ne_m[homes] - s.ne_m[c], axis=1)
                h = int(np.argmin(d))
                if h > 0:
                    need[i, h - 1] += 2.0 * d[h] / 8.0 + 300.0
        np.testing.assert_allclose(dep - arr, np.maximum(dwell, need.max(axis=0)))
        assert np.any(dep - arr > dwell + 1.0)
    route = np.vstack([s.ne_m[s.depot], s.ne_m[s.truck_stops], s.ne_m[s.depot]])
    legs = np.linalg.norm(np.diff(route, axis=0), axis=1)
    starts = np.concatenate([[0.0], dep])
    np.testing.assert_allclose(arr - starts[:-1], legs[:-1] / speed, rtol=1e-12, atol=1e-9)
    assert s.truck_return_s == pytest.approx(dep[-1] + legs[-1] / speed)
    # Stops every ~800-1500 m of road (launch stops, with the truck waiting, leave the loop).
    if not waits:
        assert np.all(legs[1:-1] <= 1500.0 + 1e-6) and np.all(legs[1:-1] >= 300.0)
    else:
        assert s.truck_stops.size > generate_scenario(30, 6, seed=5, truck_waits=False).truck_stops.size


def test_launch_stops_bring_every_uav_customer_within_reach() -> None:
    for seed in range(8):
        s = generate_scenario(10, 2, seed=seed)
        homes = np.concatenate([[s.depot], s.truck_stops])
        d = np.array([np.min(np.linalg.norm(s.ne_m[homes] - s.ne_m[c], axis=1)) for c in s.uav_customers])
        # within reach (a launch point that would crowd another node moves closer or turns off the line)
        assert np.all(d <= 1000.0 + 1e-6), (seed, d.max())
        plain = generate_scenario(10, 2, seed=seed, truck_waits=False)
        assert np.array_equal(plain.uav_customers, s.uav_customers)     # the same customers, the same split


# -------------------------------------------------------------------------------- customers


@pytest.mark.parametrize("c,u", [(10, 2), (30, 6), (100, 12)])
def test_customer_partition_and_assignment(c: int, u: int,
                                           paper_scenarios: dict[int, Scenario]) -> None:
    s = paper_scenarios[c]
    cust, uc, tc = set(s.customers.tolist()), set(s.uav_customers.tolist()), \
        set(s.truck_customers.tolist())
    assert uc | tc == cust and not (uc & tc)
    assert len(uc) == round(0.7 * c)
    flat = [x for lst in s.assignment for x in lst]
    assert sorted(flat) == sorted(uc) and len(flat) == len(set(flat))
    sizes = [len(a) for a in s.assignment]
    assert len(sizes) == u and min(sizes) >= 1 and max(sizes) - min(sizes) <= 1
    # Each UAV's list is in the truck's route order: customers by their home (the closest stop, the depot
    # last), the nearest first at a home.
    homes = np.concatenate([[s.depot], s.truck_stops])
    for lst in s.assignment:
        keys = []
        for x in lst:
            d = np.linalg.norm(s.ne_m[homes] - s.ne_m[x], axis=1)
            h = int(np.argmin(d))
            keys.append((h - 1 if h > 0 else homes.size, float(d[h])))
        assert keys == sorted(keys)
    # Without the truck-assisted geometry, each UAV's list is a nearest-neighbour tour from the depot.
    s = generate_scenario(c, u, seed=s.seed, truck_waits=False)
    for lst in s.assignment:
        pos, left = s.ne_m[s.depot], list(lst)
        for x in lst:
            d = np.linalg.norm(s.ne_m[left] - pos, axis=1)
            assert left[int(np.argmin(d))] == x
            left.remove(x)
            pos = s.ne_m[x]
    # Truck customers are the ones nearest the truck's route.
    route = np.vstack([s.ne_m[s.depot], s.ne_m[s.truck_stops], s.ne_m[s.depot]])
    d_t = _dist_to_polyline(s.ne_m[s.truck_customers], route)
    d_u = _dist_to_polyline(s.ne_m[s.uav_customers], route)
    assert d_t.max() <= d_u.min() + 1e-9


def test_more_uavs_than_uav_customers_gives_empty_lists() -> None:
    s = generate_scenario(4, 6, seed=2)
    sizes = [len(a) for a in s.assignment]
    assert len(sizes) == 6 and sum(sizes) == s.uav_customers.size
    assert sizes.count(0) == 6 - s.uav_customers.size and max(sizes) == 1
    validate_scenario(s)


def test_uav_fraction_and_small_sizes() -> None:
    s = generate_scenario(10, 2, seed=0, uav_fraction=1.0)
    assert s.truck_customers.size == 0 and s.uav_customers.size == 10
    s = generate_scenario(1, 1, seed=0)
    assert s.assignment == ((int(s.customers[0]),),)
    assert _strongly_connected_scipy(s)


# ------------------------------------------------------------------------------ input errors


@pytest.mark.parametrize("kwargs,match", [
    (dict(n_customers=0, n_uavs=1), "n_customers"),
    (dict(n_customers=10, n_uavs=0), "n_uavs"),
    (dict(n_customers=10, n_uavs=2, area_m=0.0), "area_m"),
    (dict(n_customers=10, n_uavs=2, area_m=-100.0), "area_m"),
    (dict(n_customers=10, n_uavs=2, area_m=math.nan), "area_m"),
    (dict(n_customers=10, n_uavs=2, area_m=40.0), "area_m"),
    (dict(n_customers=10, n_uavs=2, target_nodes=15), "target_nodes"),
    (dict(n_customers=10, n_uavs=2, target_edges=40), "target_edges"),
    (dict(n_customers=10, n_uavs=2, target_edges=10_000), "target_edges"),
    (dict(n_customers=10, n_uavs=2, uav_fraction=0.0), "uav_fraction"),
    (dict(n_customers=10, n_uavs=2, truck_speed_m_s=0.0), "truck_speed"),
    (dict(n_customers=10, n_uavs=2, dwell_s=-1.0), "dwell_s"),
])
def test_generate_rejects_impossible_inputs(kwargs: dict, match: str) -> None:
    with pytest.raises(ScenarioError, match=match):
        generate_scenario(seed=0, **kwargs)


def test_generate_rejects_bad_seed() -> None:
    with pytest.raises(ScenarioError, match="seed"):
        generate_scenario(10, 2, seed=-1)
    with pytest.raises(ScenarioError, match="seed"):
        generate_scenario(10, 2, seed=1.5)  # type: ignore[arg-type]


# -------------------------------------------------------------------------------- validation


def _edit(s: Scenario, **changes: object) -> Scenario:
    return dataclasses.replace(s, **changes)


def _waypoint_edge(s: Scenario) -> int:
    both = (s.kind[s.edge_src] == KIND_WAYPOINT) & (s.kind[s.edge_dst] == KIND_WAYPOINT)
    return int(np.flatnonzero(both)[0])


def test_validate_rejects_nan_coordinates(paper_scenarios: dict[int, Scenario]) -> None:
    s = paper_scenarios[10]
    ne = s.ne_m.copy()
    ne[5, 1] = np.nan
    with pytest.raises(ScenarioError, match="non-finite"):
        validate_scenario(_edit(s, ne_m=ne))


def test_validate_rejects_zero_length_edge(paper_scenarios: dict[int, Scenario]) -> None:
    s = paper_scenarios[10]
    i = _waypoint_edge(s)
    ne = s.ne_m.copy()
    ne[s.edge_dst[i]] = ne[s.edge_src[i]]
    with pytest.raises(ScenarioError, match="length"):
        validate_scenario(_edit(s, ne_m=ne))


def test_validate_rejects_duplicate_edge(paper_scenarios: dict[int, Scenario]) -> None:
    s = paper_scenarios[10]
    src = np.insert(s.edge_src, 3, s.edge_src[3])
    dst = np.insert(s.edge_dst, 3, s.edge_dst[3])
    with pytest.raises(ScenarioError, match="duplicate edge"):
        validate_scenario(_edit(s, edge_src=src, edge_dst=dst))


def test_validate_rejects_self_loop_and_unsorted(paper_scenarios: dict[int, Scenario]) -> None:
    s = paper_scenarios[10]
    dst = s.edge_dst.copy()
    dst[0] = s.edge_src[0]
    with pytest.raises(ScenarioError, match="self loop"):
        validate_scenario(_edit(s, edge_dst=dst))
    with pytest.raises(ScenarioError, match="sorted"):
        validate_scenario(_edit(s, edge_src=s.edge_src[::-1].copy(),
                                edge_dst=s.edge_dst[::-1].copy()))


def test_validate_rejects_out_of_range_ids(paper_scenarios: dict[int, Scenario]) -> None:
    s = paper_scenarios[10]
    dst = s.edge_dst.copy()
    dst[-1] = s.n_nodes
    with pytest.raises(ScenarioError, match="out of range"):
        validate_scenario(_edit(s, edge_dst=dst))
    stops = s.truck_stops.copy()
    stops[0] = -1
    with pytest.raises(ScenarioError, match="truck_stops.*out of range"):
        validate_scenario(_edit(s, truck_stops=stops))
    with pytest.raises(ScenarioError, match="depot"):
        validate_scenario(_edit(s, depot=s.n_nodes + 3))


def test_validate_rejects_unreachable_return_target(paper_scenarios: dict[int, Scenario]) -> None:
    s = paper_scenarios[10]
    targets = np.concatenate([[s.depot], s.truck_stops])
    keep = ~np.isin(s.edge_dst, targets)  # nothing can fly into the truck or the depot
    with pytest.raises(ScenarioError, match="cannot reach"):
        validate_scenario(_edit(s, edge_src=s.edge_src[keep], edge_dst=s.edge_dst[keep]))


def test_validate_rejects_empty_assignment(paper_scenarios: dict[int, Scenario]) -> None:
    s = paper_scenarios[10]
    with pytest.raises(ScenarioError, match="empty"):
        validate_scenario(_edit(s, assignment=((),) * s.n_uavs))
    dup = (s.assignment[0] + s.assignment[0][:1],) + s.assignment[1:]
    with pytest.raises(ScenarioError, match="exactly once"):
        validate_scenario(_edit(s, assignment=dup))


def test_validate_rejects_inverted_window(paper_scenarios: dict[int, Scenario]) -> None:
    s = paper_scenarios[10]
    dep = s.truck_depart_s.copy()
    dep[2] = s.truck_arrive_s[2] - 1.0
    with pytest.raises(ScenarioError, match="departs"):
        validate_scenario(_edit(s, truck_depart_s=dep))


def test_validate_rejects_bad_partition(paper_scenarios: dict[int, Scenario]) -> None:
    s = paper_scenarios[10]
    with pytest.raises(ScenarioError, match="partition"):
        validate_scenario(_edit(s, truck_customers=s.truck_customers[1:].copy()))
