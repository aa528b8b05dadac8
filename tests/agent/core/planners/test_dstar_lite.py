"""Tests of agent.core.planners.dstar_lite: D* Lite against a plain Dijkstra oracle.

Every random thing is seeded (numpy Generators with fixed seeds; hypothesis derandomized).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agent.core.planners.dstar_lite import DStarLite, dijkstra_to_goal
from agent.core.errors import GraphError

REL = 1e-9


def close(a: float, b: float, rel: float = REL) -> bool:
    if math.isinf(a) or math.isinf(b):
        return a == b
    return abs(a - b) <= rel * max(1.0, abs(a), abs(b))


def edge_index(src, dst) -> dict[tuple[int, int], int]:
    return {(int(u), int(v)): e for e, (u, v) in enumerate(zip(src, dst))}


def path_cost(p: list[int], eid: dict, cost: np.ndarray) -> float:
    return float(sum(cost[eid[(a, b)]] for a, b in zip(p[:-1], p[1:])))


def check_against_oracle(ds: DStarLite, src, dst, eid) -> np.ndarray:
    """The checks made after every compute(); returns the oracle vector."""
    cost = ds.cost
    oracle = dijkstra_to_goal(ds.n_nodes, src, dst, cost, ds.goal)
    s = ds.start
    assert close(ds.cost_to_goal(s), oracle[s]), (ds.cost_to_goal(s), oracle[s])
    p = ds.path()
    if math.isinf(oracle[s]):
        assert p == [] and ds.next_edge() is None
        return oracle
    assert p[0] == s and p[-1] == ds.goal and len(set(p)) == len(p)
    assert close(path_cost(p, eid, cost), ds.cost_to_goal(s))
    if len(p) == 1:
        assert ds.next_edge() is None
    else:
        assert ds.next_edge() == eid[(p[0], p[1])]
    for x in p:                                   # every node on the path is exact too
        assert close(ds.cost_to_goal(x), oracle[x])
    for x in range(ds.n_nodes):                   # and every node D* Lite claims is settled
        if ds.is_exact(x):
            assert close(ds.cost_to_goal(x), oracle[x]), (x, ds.cost_to_goal(x), oracle[x])
    return oracle


# --------------------------------------------------------------------------- hand-made graphs

def diamond():
    #   0 -1-> 1 -5-> 3       shortest 0->1->2->3 = 3
    #   0 -4-> 2 -1-> 3
    #          1 -1-> 2
    src = np.array([0, 0, 1, 2, 1])
    dst = np.array([1, 2, 3, 3, 2])
    cost = np.array([1.0, 4.0, 5.0, 1.0, 1.0])
    return src, dst, cost


def test_hand_graph_shortest_path():
    src, dst, cost = diamond()
    ds = DStarLite(4, src, dst, cost, 0, 3)
    ds.compute()
    assert ds.cost_to_goal(0) == 3.0
    assert ds.path() == [0, 1, 2, 3]
    assert ds.path(max_len=2) == [0, 1]
    assert ds.next_edge() == 0
    assert ds.expansions_last == ds.expansions_total > 0
    assert dijkstra_to_goal(4, src, dst, cost, 3).tolist() == [3.0, 2.0, 1.0, 0.0]

    # 1 -> 2 becomes unusable: 0->1->3 (6) vs 0->2->3 (5)
    ds.set_edge_cost(4, math.inf)
    ds.compute()
    assert ds.cost_to_goal(0) == 5.0 and ds.path() == [0, 2, 3] and ds.next_edge() == 1
    # the vehicle flies 0 -> 2
    ds.move_start(2)
    ds.compute()
    assert ds.start == 2 and ds.cost_to_goal(2) == 1.0 and ds.path() == [2, 3]
    ds.move_start(3)
    assert ds.path() == [3] and ds.next_edge() is None and ds.cost_to_goal(3) == 0.0


def test_start_is_goal_and_unreachable():
    src, dst, cost = diamond()
    ds = DStarLite(4, src, dst, cost, 3, 3)
    ds.compute()
    assert ds.path() == [3] and ds.next_edge() is None and ds.cost_to_goal(3) == 0.0

    cost2 = cost.copy()
    cost2[[2, 3]] = math.inf                      # nothing reaches 3
    ds = DStarLite(4, src, dst, cost2, 0, 3)
    ds.compute()
    assert ds.cost_to_goal(0) == math.inf and ds.path() == [] and ds.next_edge() is None
    assert ds.update_costs(cost) == 2            # both edges usable again
    ds.compute()
    assert ds.cost_to_goal(0) == 3.0 and ds.path() == [0, 1, 2, 3]

    # the goal has no incoming edges at all
    ds = DStarLite(3, np.array([1]), np.array([2]), np.array([1.0]), 1, 0)
    assert ds.path() == [] and ds.cost_to_goal(1) == math.inf


def test_update_costs_counts_changes_inf_aware_and_queries_autocompute():
    src, dst, cost = diamond()
    cost[2] = math.inf
    ds = DStarLite(4, src, dst, cost, 0, 3)
    ds.compute()
    assert ds.update_costs(cost.copy()) == 0      # inf -> inf is not a change
    new = cost.copy()
    new[2] = math.inf
    new[0] = 1.0
    assert ds.update_costs(new) == 0
    new[3] = 10.0                                 # 2 -> 3 now expensive
    new[2] = 0.5                                  # inf -> finite
    assert ds.update_costs(new) == 2
    # no explicit compute(): the query brings the search up to date first
    assert ds.cost_to_goal(0) == 1.5 and ds.path() == [0, 1, 3]
    assert np.array_equal(ds.cost, new)
    ds.set_edge_cost(2, 0.5)                      # same value: no-op
    assert ds.path() == [0, 1, 3]


def test_self_loops_are_ignored_and_zero_costs_allowed_without_zero_cycles():
    src = np.array([0, 0, 1, 2, 1, 2])
    dst = np.array([0, 1, 2, 3, 1, 2])             # edges 0, 4, 5 are self-loops
    cost = np.array([0.0, 0.0, 0.0, 2.0, 0.0, 7.0])
    ds = DStarLite(4, src, dst, cost, 0, 3)
    assert ds.cost_to_goal(0) == 2.0 and ds.path() == [0, 1, 2, 3]
    assert ds.update_costs(np.array([5.0, 0.0, 0.0, 2.0, 1.0, 0.0])) == 3
    assert ds.cost_to_goal(0) == 2.0 and ds.path() == [0, 1, 2, 3]


def test_zero_cost_tie_case_is_exact():
    # a zero-cost edge ties the keys of 0 and 1; the optimized termination test of Fig. 4 would
    # stop with the stale g(1); D* Lite uses the non-strict test while zero costs are present
    src = np.array([0, 1, 1, 2, 0])
    dst = np.array([1, 3, 2, 3, 3])
    cost = np.array([0.0, 1.0, 1.0, 1.0, 9.0])
    ds = DStarLite(4, src, dst, cost, 0, 3)
    assert ds.cost_to_goal(0) == 1.0
    ds.set_edge_cost(1, 6.0)
    assert ds.cost_to_goal(0) == 2.0 and ds.path() == [0, 1, 2, 3]
    ds.set_edge_cost(3, math.inf)
    assert ds.cost_to_goal(0) == 6.0 and ds.path() == [0, 1, 3]
    ds.set_edge_cost(0, 1.0)
    assert ds.cost_to_goal(0) == 7.0


def test_heuristic_moves_update_km_and_stay_exact():
    # 5 x 5 grid, 4-neighbour, 10 m spacing, cost = length * factor >= 1 per metre
    rng = np.random.default_rng(7)
    xy = np.array([(10.0 * i, 10.0 * j) for i in range(5) for j in range(5)])
    pairs = [(a, b) for a in range(25) for b in range(25)
             if a != b and abs(np.hypot(*(xy[a] - xy[b])) - 10.0) < 1e-9]
    src = np.array([p[0] for p in pairs])
    dst = np.array([p[1] for p in pairs])
    cost = 10.0 * rng.uniform(1.0, 3.0, len(pairs))
    eid = edge_index(src, dst)
    ds = DStarLite(25, src, dst, cost, 0, 24, coords_m=xy, min_cost_per_m=1.0)
    ds.compute()
    check_against_oracle(ds, src, dst, eid)
    assert ds.km == 0.0
    p = ds.path()
    ds.move_start(p[2])
    ds.set_edge_cost(int(rng.integers(len(pairs))), 50.0)
    ds.compute()
    h = (1.0 - 1e-9) * np.hypot(*(xy[p[2]] - xy[0]))
    assert ds.km == pytest.approx(h, rel=1e-12)
    check_against_oracle(ds, src, dst, eid)
    free = DStarLite(25, src, dst, ds.cost, p[2], 24)
    free.compute()
    guided = DStarLite(25, src, dst, ds.cost, p[2], 24, coords_m=xy, min_cost_per_m=1.0)
    guided.compute()
    assert guided.expansions_last <= free.expansions_last
    assert guided.cost_to_goal(p[2]) == pytest.approx(free.cost_to_goal(p[2]), rel=1e-12)


# --------------------------------------------------------------------------- property test

OPS = ("batch", "single", "move_path", "teleport", "compute")


def random_costs(rng, src, dst, idx, zero_frac, inf_frac, elen=None, m=0.0):
    """Costs for edges ``idx``: mostly uniform, some small integers (ties), some inf, and some
    zero -- zero only on edges u < v, so the zero-cost edges never form a cycle."""
    k = len(idx)
    r = rng.random(k)
    c = rng.uniform(0.1, 10.0, k)
    c = np.where(r < 0.3, rng.integers(1, 4, k).astype(float), c)
    c = np.where(r > 1.0 - inf_frac, math.inf, c)
    zero = (r >= 0.3) & (r < 0.3 + zero_frac) & (src[idx] < dst[idx])
    c = np.where(zero, 0.0, c)
    if elen is not None:
        # heuristic-consistent: cost >= m * length (a zero extra only where the length is 0 or
        # on u < v edges, which keeps the zero-cost subgraph acyclic)
        c = m * elen[idx] + c
    return c


@st.composite
def scenarios(draw):
    return dict(
        n=draw(st.integers(2, 40)),
        density=draw(st.floats(0.02, 0.5)),
        self_loops=draw(st.booleans()),
        zero_frac=draw(st.sampled_from([0.0, 0.1, 0.4])),
        inf_frac=draw(st.sampled_from([0.0, 0.1, 0.3])),
        heuristic=draw(st.booleans()),
        seed=draw(st.integers(0, 2**32 - 1)),
        ops=draw(st.lists(st.sampled_from(OPS), min_size=1, max_size=25)),
    )


@settings(max_examples=200, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(scenarios())
def test_property_matches_dijkstra_under_changes_and_moves(sc):
    """Random graph (2..40 nodes, some inf / zero / tied costs, optional heuristic), random
    start and goal, then a random sequence of batch and single cost changes (up, down, to and
    from inf), moves along the path and teleports; checked against Dijkstra at every compute()."""
    run_scenario(sc)


@pytest.mark.soak
@settings(max_examples=5000, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(scenarios())
def test_property_matches_dijkstra_soak(sc):
    run_scenario(sc)


def run_scenario(sc) -> None:
    rng = np.random.default_rng(sc["seed"])
    n = sc["n"]
    mask = rng.random((n, n)) < sc["density"]
    np.fill_diagonal(mask, False)
    if sc["self_loops"]:
        mask[np.diag_indices(n)] = rng.random(n) < 0.2
    src, dst = (a.astype(np.int64) for a in np.nonzero(mask))
    E = src.size
    eid = edge_index(src, dst)
    kw, elen, m = {}, None, 0.0
    if sc["heuristic"]:
        xy = rng.uniform(0.0, 20.0, (n, 2))
        m = 0.25
        elen = np.hypot(xy[dst, 0] - xy[src, 0], xy[dst, 1] - xy[src, 1])
        kw = dict(coords_m=xy, min_cost_per_m=m)

    def draw_costs(idx):
        return random_costs(rng, src, dst, idx, sc["zero_frac"], sc["inf_frac"], elen, m)

    cost = draw_costs(np.arange(E))
    ds = DStarLite(n, src, dst, cost, int(rng.integers(n)), int(rng.integers(n)), **kw)
    ds.compute()
    check_against_oracle(ds, src, dst, eid)
    for op in sc["ops"]:
        if op == "batch" and E:
            idx = rng.choice(E, size=int(rng.integers(1, E + 1)), replace=False)
            new = ds.cost
            new[idx] = draw_costs(idx)
            assert ds.update_costs(new) == int(np.count_nonzero(new != cost))
            cost = new
        elif op == "single" and E:
            e = int(rng.integers(E))
            ds.set_edge_cost(e, float(draw_costs(np.array([e]))[0]))
            cost = ds.cost
        elif op == "move_path":
            p = ds.path()
            if len(p) > 1:
                ds.move_start(p[int(rng.integers(1, len(p)))])
        elif op == "teleport":
            ds.move_start(int(rng.integers(n)))
        else:
            ds.compute()
            check_against_oracle(ds, src, dst, eid)
    ds.compute()
    check_against_oracle(ds, src, dst, eid)


def test_mission_loop_follows_next_edge_to_goal():
    """The planners' loop: fly next_edge(), costs change every step, repair, repeat."""
    xy, src, dst, length = random_geometric_graph(300, 130.0, seed=11)
    rng = np.random.default_rng(12)
    cost = length * rng.uniform(1.0, 2.0, length.size)
    eid = edge_index(src, dst)
    start, goal = int(np.argmin(xy.sum(1))), int(np.argmax(xy.sum(1)))
    ds = DStarLite(len(xy), src, dst, cost, start, goal, coords_m=xy, min_cost_per_m=1.0)
    ds.compute()
    steps = 0
    while ds.start != goal:
        e = ds.next_edge()
        assert e is not None
        ds.move_start(int(dst[e]))
        idx = rng.choice(length.size, size=length.size // 50, replace=False)
        new = ds.cost
        new[idx] = length[idx] * rng.uniform(1.0, 2.0, idx.size)
        ds.update_costs(new)
        ds.compute()
        check_against_oracle(ds, src, dst, eid)
        steps += 1
        assert steps < len(xy)
    assert steps > 3


# --------------------------------------------------------------------------- incrementality

def random_geometric_graph(n: int, radius: float, seed: int, side: float = 1000.0):
    """n uniform points in a side x side square; both directions of every pair within radius."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0.0, side, (n, 2))
    d2 = ((xy[:, None, :] - xy[None, :, :]) ** 2).sum(-1)
    a, b = np.nonzero(np.triu(d2 < radius * radius, k=1))
    src = np.concatenate([a, b]).astype(np.int64)
    dst = np.concatenate([b, a]).astype(np.int64)
    length = np.hypot(xy[dst, 0] - xy[src, 0], xy[dst, 1] - xy[src, 1])
    return xy, src, dst, length


def _repair_vs_scratch(seed: int, mode: str, rounds: int) -> tuple[int, int]:
    """Rounds of: fly 3 edges, change 1% of the edge costs by x U(0.7, 1.3) (>= length), repair.
    Returns (sum of repair expansions, sum of from-scratch expansions) over the rounds."""
    xy, src, dst, length = random_geometric_graph(2000, 40.0, seed)
    rng = np.random.default_rng(1000 + seed)
    cost = length * rng.uniform(1.0, 2.0, length.size)
    n, E = len(xy), length.size
    goal = int(np.argmax(xy.sum(1)))
    reach = np.isfinite(dijkstra_to_goal(n, src, dst, cost, goal))
    start = int(np.argmin(np.where(reach, xy.sum(1), np.inf)))     # opposite corner
    kw = dict(coords_m=xy, min_cost_per_m=1.0)
    ds = DStarLite(n, src, dst, cost, start, goal, **kw)
    ds.compute()
    mid = 0.5 * (xy[src] + xy[dst])
    repair = scratch = 0
    for _ in range(rounds):
        p = ds.path()
        ds.move_start(p[min(3, len(p) - 1)])
        if mode == "scattered":     # 1% of the edges, uniformly at random over the whole graph
            idx = rng.choice(E, size=E // 100, replace=False)
        else:                       # a gust cell: the 1% of edges nearest a point
            c = xy[ds.start] if mode == "near_start" else rng.uniform(0.0, 1000.0, 2)
            idx = np.argsort(np.hypot(mid[:, 0] - c[0], mid[:, 1] - c[1]), kind="stable")[:E // 100]
        old = ds.cost
        new = old.copy()
        new[idx] = np.maximum(length[idx], old[idx] * rng.uniform(0.7, 1.3, idx.size))
        assert ds.update_costs(new) == int(np.count_nonzero(new != old)) > 0
        ds.compute()
        fresh = DStarLite(n, src, dst, new, ds.start, goal, **kw)
        fresh.compute()
        assert close(ds.cost_to_goal(ds.start), fresh.cost_to_goal(ds.start))
        oracle = dijkstra_to_goal(n, src, dst, new, goal)
        assert close(ds.cost_to_goal(ds.start), oracle[ds.start])
        repair += ds.expansions_last
        scratch += fresh.expansions_last
    return repair, scratch


def _report(label: str, seeds, rounds: int) -> tuple[int, int]:
    total_r = total_s = 0
    for seed in seeds:
        repair, scratch = _repair_vs_scratch(seed, label, rounds)
        print(f"{label} 1% change, graph {seed}, {rounds} rounds: repair {repair} vs from-scratch "
              f"{scratch} expansions ({repair / scratch:.1%})")
        total_r += repair
        total_s += scratch
    print(f"{label} total: repair {total_r} vs from-scratch {total_s} ({total_r / total_s:.1%})")
    return total_r, total_s


def test_incremental_repair_after_change_around_the_vehicle():
    # D* Lite's design case: the changes are near the vehicle, i.e. near the leaves of the
    # backward search tree, so the repair touches almost nothing.
    for seed in range(3):
        repair, scratch = _report("near_start", [seed], rounds=3)
        assert repair < 0.1 * scratch


def test_incremental_repair_after_gust_cell_anywhere():
    # A cell at a random place: cheap unless it sits near the goal, where it changes the
    # cost-to-goal of most of the graph.
    repair, scratch = _report("cell", range(3), rounds=3)
    assert repair < 0.5 * scratch


def test_incremental_repair_after_scattered_change():
    # 1% of the edges uniformly over the graph: some land near the goal and their repair
    # re-expands their whole subtree (twice where costs rise), so single rounds vary from about
    # 0.1x to 1x of a fresh search; the sum over rounds and graphs is asserted.
    repair, scratch = _report("scattered", range(5), rounds=4)
    assert repair < 0.5 * scratch


def test_repair_work_is_bounded_by_two_expansions_per_vertex():
    xy, src, dst, length = random_geometric_graph(2000, 40.0, 5)
    rng = np.random.default_rng(5)
    ds = DStarLite(len(xy), src, dst, length * 1.5, 0, 1999)
    ds.compute()
    first = ds.expansions_last
    assert first <= len(xy)
    ds.update_costs(length * rng.uniform(1.0, 2.0, length.size))    # every edge changes
    ds.compute()
    assert ds.expansions_last <= 2 * len(xy)
    assert ds.expansions_total == first + ds.expansions_last


# --------------------------------------------------------------------------- bad input

def test_bad_graph_input_raises_value_error_naming_the_problem():
    src, dst, cost = diamond()
    c = cost.copy()
    c[2] = math.nan
    with pytest.raises(GraphError, match="edge 2 is NaN"):
        DStarLite(4, src, dst, c, 0, 3)
    c[2] = -1.0
    with pytest.raises(ValueError, match="edge 2 is negative"):
        DStarLite(4, src, dst, c, 0, 3)
    c[2] = -math.inf
    with pytest.raises(ValueError, match="edge 2 is negative"):
        DStarLite(4, src, dst, c, 0, 3)
    with pytest.raises(ValueError, match=r"dst\[3\] = 4 is out of range"):
        DStarLite(4, src, np.array([1, 2, 3, 4, 2]), cost, 0, 3)
    with pytest.raises(ValueError, match=r"src\[0\] = -1 is out of range"):
        DStarLite(4, np.array([-1, 0, 1, 2, 1]), dst, cost, 0, 3)
    with pytest.raises(ValueError, match="dst has 4 entries"):
        DStarLite(4, src, dst[:4], cost, 0, 3)
    with pytest.raises(ValueError, match=r"cost must have shape \(5,\)"):
        DStarLite(4, src, dst, cost[:3], 0, 3)
    with pytest.raises(ValueError, match="must hold integers"):
        DStarLite(4, src.astype(float), dst, cost, 0, 3)
    with pytest.raises(ValueError, match="1-D"):
        DStarLite(4, src[None, :], dst, cost, 0, 3)
    with pytest.raises(ValueError, match="start=4 is out of range"):
        DStarLite(4, src, dst, cost, 4, 3)
    with pytest.raises(ValueError, match="goal=-1 is out of range"):
        DStarLite(4, src, dst, cost, 0, -1)
    with pytest.raises(ValueError, match="n_nodes must be >= 1"):
        DStarLite(0, src[:0], dst[:0], cost[:0], 0, 0)
    with pytest.raises(ValueError, match=r"parallel edges 0 and 5 both go 0 -> 1"):
        DStarLite(4, np.append(src, 0), np.append(dst, 1), np.append(cost, 2.0), 0, 3)
    with pytest.raises(ValueError, match="zero-cost cycle"):
        DStarLite(3, np.array([0, 1, 2]), np.array([1, 2, 0]), np.zeros(3), 0, 2)
    with pytest.raises(ValueError, match="edge 2 is NaN"):
        dijkstra_to_goal(4, src, dst, np.array([1.0, 1.0, math.nan, 1.0, 1.0]), 3)
    with pytest.raises(ValueError, match="goal=9"):
        dijkstra_to_goal(4, src, dst, cost, 9)


def test_bad_heuristic_input():
    src, dst, cost = diamond()
    xy = np.array([[0.0, 0.0], [1.0, 0.0], [1.5, 0.0], [2.5, 0.0]])   # edge lengths 1, 1.5, 1.5, 1, .5
    with pytest.raises(ValueError, match="needs coords_m"):
        DStarLite(4, src, dst, cost, 0, 3, min_cost_per_m=1.0)
    with pytest.raises(ValueError, match=r"coords_m must have shape \(4, 2\)"):
        DStarLite(4, src, dst, cost, 0, 3, coords_m=xy[:3], min_cost_per_m=1.0)
    with pytest.raises(ValueError, match="min_cost_per_m must be finite and >= 0"):
        DStarLite(4, src, dst, cost, 0, 3, coords_m=xy, min_cost_per_m=-1.0)
    bad_xy = xy.copy()
    bad_xy[2, 1] = math.inf
    with pytest.raises(ValueError, match="coords_m of node 2"):
        DStarLite(4, src, dst, cost, 0, 3, coords_m=bad_xy, min_cost_per_m=1.0)
    # every edge costs >= 1 per metre; edge 0 (1 m for 1) is inconsistent with 5 per metre
    DStarLite(4, src, dst, cost, 0, 3, coords_m=xy, min_cost_per_m=1.0)
    with pytest.raises(ValueError, match="cost of edge 0 .* below min_cost_per_m"):
        DStarLite(4, src, dst, cost, 0, 3, coords_m=xy, min_cost_per_m=5.0)
    ds = DStarLite(4, src, dst, cost, 0, 3, coords_m=xy, min_cost_per_m=1.0)
    with pytest.raises(ValueError, match="cost of edge 3 .* below min_cost_per_m"):
        ds.set_edge_cost(3, 0.5)
    new = cost.copy()
    new[4] = 0.25
    with pytest.raises(ValueError, match="cost of edge 4 .* below min_cost_per_m"):
        ds.update_costs(new)
    assert ds.cost_to_goal(0) == 3.0


def test_bad_updates_raise_and_leave_the_state_untouched():
    src, dst, cost = diamond()
    ds = DStarLite(4, src, dst, cost, 0, 3)
    ds.compute()
    new = cost.copy()
    new[[0, 3]] = [0.5, math.nan]
    with pytest.raises(ValueError, match="new_cost of edge 3 is NaN"):
        ds.update_costs(new)
    new[3] = -2.0
    with pytest.raises(ValueError, match="new_cost of edge 3 is negative"):
        ds.update_costs(new)
    with pytest.raises(ValueError, match=r"new_cost must have shape \(5,\)"):
        ds.update_costs(cost[:4])
    with pytest.raises(ValueError, match="edge_id=5 is out of range"):
        ds.set_edge_cost(5, 1.0)
    with pytest.raises(ValueError, match="edge 1 is NaN"):
        ds.set_edge_cost(1, math.nan)
    with pytest.raises(ValueError, match="edge 1 is negative"):
        ds.set_edge_cost(1, -0.5)
    with pytest.raises(ValueError, match="s=7 is out of range"):
        ds.move_start(7)
    with pytest.raises(ValueError, match="max_len must be >= 1"):
        ds.path(max_len=0)
    assert np.array_equal(ds.cost, cost)
    assert ds.cost_to_goal(0) == 3.0 and ds.path() == [0, 1, 2, 3]

    # a change that would close a zero-cost cycle is refused, also atomically
    src3, dst3 = np.array([0, 1, 2, 1]), np.array([1, 2, 0, 3])
    cost3 = np.array([0.0, 0.0, 1.0, 1.0])
    ds = DStarLite(4, src3, dst3, cost3, 0, 3)
    with pytest.raises(ValueError, match=r"zero-cost cycle .*nodes 0 -> 1 -> 2 -> 0"):
        ds.set_edge_cost(2, 0.0)
    with pytest.raises(ValueError, match="zero-cost cycle"):
        ds.update_costs(np.array([0.0, 0.0, 0.0, 5.0]))
    assert np.array_equal(ds.cost, cost3) and ds.cost_to_goal(0) == 1.0
