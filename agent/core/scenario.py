"""Seeded synthetic delivery scenarios: the flyable graph, the truck's schedule, the UAV assignment.

Pure module: numpy + scipy only (``scipy.spatial`` KD-tree / Delaunay, ``scipy.sparse.csgraph``);
no I/O, no clock, and all randomness comes from one ``numpy.random.default_rng(seed)``, so a seed
(and the arguments) fix every array bit for bit. networkx is imported lazily by
:meth:`Scenario.to_networkx` only.

What is generated (frame: metres north/east of the depot, the depot at (0, 0) in the middle of a
square delivery area of side ``area_m``):

1. **Truck road.** A closed delivery loop: 5-7 road corners around the depot at 24-36 % of the side
   (jittered angles), driven depot -> corners -> depot. Rendezvous stops are dropped along it every
   800-1500 m (uniform), none within 600 m of the end. The truck's route *is* the polyline
   depot -> stop_1 -> ... -> stop_K -> depot: it drives each straight segment at
   ``truck_speed_m_s`` and dwells ``dwell_s`` at each stop, so
   ``arrive_k = depart_{k-1} + |p_k - p_{k-1}| / v`` (depart_0 = 0 at the depot),
   ``depart_k = arrive_k + dwell_s``, ``truck_return_s = depart_K + |p_K| / v``. The stop's
   rendezvous window is ``[arrive_k, depart_k]``; the depot is always a valid return target.
   Truck-assisted (``truck_waits``, the default; the paper's geometry: UAVs launch from the truck near
   their customers): each UAV customer is served from the stop (or depot) closest to it, every UAV
   flies its list in the truck's route order, and the truck dwells at a stop at least as long as the
   busiest UAV's sorties from it (out-and-back at ``uav_ground_speed_m_s`` + ``sortie_overhead_s`` each).
   A UAV customer farther than ``launch_reach_m`` (1 km) from every stop gets a *launch stop*: the truck
   leaves the loop after the stop closest to it, toward it, to ``launch_reach_m`` short of it. Why: with
   UAV customers 1-3 km from the loop (the truck serves the nearest 30 %), a half battery (B = 50) could
   not fly most sorties even knowing the wind (1 % of missions for the clairvoyant planner); with launch
   stops it flies 73 % (B = 100: 83 %) on the campaign's first 30 worlds, so the budgets tell the planners
   apart. ``truck_waits=False`` gives the plain loop (stops every 800-1500 m, ``dwell_s`` each).
2. **Customers** uniform over the square (for :func:`generate_large_graph`, over a central
   mission region of at most 7 km x 7 km). The ``C - round(uav_fraction * C)`` customers closest
   to the truck polyline are truck-served (their service is assumed to fit in the dwell at the
   nearest stop); the rest (at least one) are UAV-served.
3. **Assignment** (made before routing, as in the paper): UAV customers are sorted by bearing
   around the depot, starting after the widest angular gap, and cut into ``n_uavs`` contiguous
   sectors of balanced count (sizes differ by at most one). Each UAV's list is ordered as a
   nearest-neighbour tour from the depot. If there are fewer UAV customers than UAVs, the last
   UAVs get an empty tuple (allowed; :func:`validate_scenario` only rejects *all* empty). With the
   truck-assisted geometry (1.) each list is then reordered into the truck's route order.
4. **Free-air waypoints** uniform over the whole square fill up to the target node count. All
   points (depot, stops, customers, waypoints) are placed by dart throwing with a minimum spacing
   ``d_min = max(50 m, 0.2 * area / sqrt(n))``, so no two nodes (hence no edge) are closer than
   50 m.
5. **Edges.** Undirected links = the exact Euclidean minimum spanning tree (dense for n <= 500,
   on the Delaunay triangulation above) plus k-nearest-neighbour links added in order of
   ``(min mutual neighbour rank, length)`` -- i.e. a symmetric kNN graph with a *fractional* k
   -- until the requested link count is reached exactly. kNN links longer than
   ``0.35 * area`` are never added; if the MST itself needs a longer link (an isolated node), the
   waypoints are redrawn (up to 20 times, after which the MST link is kept: connectivity wins). Each
   link yields both directed edges (wind makes their energies differ), so the graph is strongly
   connected by construction (also verified). Edges are unique, loop-free and sorted by
   (src, dst); length is the Euclidean distance.

Sizes. :func:`paper_size` returns the paper's scalability table (customers, UAVs, nodes, directed
edges) = (10, 2, 42, 186), (20, 4, 78, 412), (30, 6, 116, 728), (50, 8, 184, 1326),
(75, 10, 268, 2244), (100, 12, 352, 3486); other customer counts are interpolated piecewise
linearly (nodes and mean out-degree; extrapolated from the end segments / clamped degree). With
default arguments :func:`generate_scenario` hits those node and edge counts *exactly* (an odd edge
target is rounded down to even, since links come in pairs). The default side is
``area_m = 6000 * (C / 10) ** log10(10 / 6)``: 6 km at 10 customers, 10 km at 100. If the default
node target cannot hold depot + customers + stops + a few waypoints (only possible well below 10
customers), it is raised to fit; an explicit ``target_nodes`` that cannot is a ScenarioError.

Node ids: depot 0, then customers, then truck stops (route order), then waypoints. Consumers
should use the id arrays and ``kind`` rather than rely on this layout.
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING, Sequence

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree
from scipy.spatial import Delaunay, cKDTree
from scipy.spatial.distance import pdist, squareform

from agent.core.errors import ScenarioError

if TYPE_CHECKING:  # pragma: no cover
    import networkx as nx

__all__ = [
    "KIND_WAYPOINT",
    "KIND_DEPOT",
    "KIND_CUSTOMER",
    "KIND_TRUCK_STOP",
    "PAPER_SIZES",
    "Scenario",
    "default_area_m",
    "generate_large_graph",
    "generate_scenario",
    "paper_size",
    "validate_scenario",
]

KIND_WAYPOINT = 0
KIND_DEPOT = 1
KIND_CUSTOMER = 2
KIND_TRUCK_STOP = 3

#: The paper's scalability table: (customers, UAVs, nodes, directed edges).
PAPER_SIZES: tuple[tuple[int, int, int, int], ...] = (
    (10, 2, 42, 186),
    (20, 4, 78, 412),
    (30, 6, 116, 728),
    (50, 8, 184, 1326),
    (75, 10, 268, 2244),
    (100, 12, 352, 3486),
)

_MIN_SPACING_M = 50.0
_EDGE_CAP_FRAC = 0.35
_STOP_GAP_M = (800.0, 1500.0)
_STOP_END_CLEARANCE_M = 600.0
_DENSE_MST_MAX_N = 500
_CAP_RETRIES = 20


# --------------------------------------------------------------------------------------------
# Scenario
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class Scenario:
    """One delivery scenario. Arrays are read-only; compare with ``np.array_equal`` per field.

    ``eq=False``: numpy fields make a field-wise ``==`` ambiguous, so equality is identity.
    """

    seed: int
    ne_m: np.ndarray  # (n, 2) float64, metres north/east of the depot
    edge_src: np.ndarray  # (E,) int32
    edge_dst: np.ndarray  # (E,) int32
    kind: np.ndarray  # (n,) int8: 0 waypoint, 1 depot, 2 customer, 3 truck stop
    depot: int
    customers: np.ndarray  # int32 node ids
    uav_customers: np.ndarray  # int32
    truck_customers: np.ndarray  # int32
    truck_stops: np.ndarray  # int32, route order, depot excluded
    truck_arrive_s: np.ndarray  # float64 (K,)
    truck_depart_s: np.ndarray  # float64 (K,)
    truck_return_s: float
    assignment: tuple[tuple[int, ...], ...]
    n_uavs: int
    area_m: float

    def __repr__(self) -> str:
        return (f"Scenario(seed={self.seed}, nodes={self.n_nodes}, edges={self.n_edges}, "
                f"customers={self.customers.size} (uav {self.uav_customers.size}, truck "
                f"{self.truck_customers.size}), stops={self.truck_stops.size}, "
                f"n_uavs={self.n_uavs}, area_m={self.area_m:.0f})")

    @property
    def n_nodes(self) -> int:
        return int(self.ne_m.shape[0])

    @property
    def n_edges(self) -> int:
        return int(self.edge_src.shape[0])

    @property
    def return_targets(self) -> np.ndarray:
        """Depot followed by the truck stops (int32 node ids)."""
        return np.concatenate([np.array([self.depot], dtype=np.int32), self.truck_stops])

    def edge_length_m(self) -> np.ndarray:
        """(E,) float64 Euclidean edge lengths."""
        d = self.ne_m[self.edge_dst] - self.ne_m[self.edge_src]
        return np.hypot(d[:, 0], d[:, 1])

    def to_networkx(self) -> nx.DiGraph:
        """DiGraph with node attrs ``kind``, ``north_m``, ``east_m`` and edge attr ``length_m``."""
        import networkx as nx

        g = nx.DiGraph()
        g.add_nodes_from(
            (i, {"kind": int(k), "north_m": float(p[0]), "east_m": float(p[1])})
            for i, (k, p) in enumerate(zip(self.kind.tolist(), self.ne_m.tolist()))
        )
        g.add_edges_from(
            (int(u), int(v), {"length_m": float(length)})
            for u, v, length in zip(self.edge_src.tolist(), self.edge_dst.tolist(),
                                    self.edge_length_m().tolist())
        )
        return g


# --------------------------------------------------------------------------------------------
# Sizes
# --------------------------------------------------------------------------------------------


def default_area_m(n_customers: int) -> float:
    """Default side of the square area: 6 km at 10 customers, 10 km at 100 (power law)."""
    return 6000.0 * (n_customers / 10.0) ** math.log10(10.0 / 6.0)


def paper_size(n_customers: int) -> tuple[int, int, int]:
    """``(n_uavs, nodes, directed edges)`` of the paper's scalability table.

    Exact for the six table rows; otherwise piecewise-linear in customers (nodes and mean
    out-degree, extrapolated from the end segments, out-degree clamped to the table's range),
    edges rounded to even. (For tiny interpolated sizes the default edge count is a soft target:
    :func:`generate_scenario` settles for all links the length cap allows if that is fewer.)
    """
    _check_int("n_customers", n_customers, 1)
    for c, u, n, e in PAPER_SIZES:
        if c == n_customers:
            return u, n, e
    cs = np.array([r[0] for r in PAPER_SIZES], dtype=float)
    us = np.array([r[1] for r in PAPER_SIZES], dtype=float)
    ns = np.array([r[2] for r in PAPER_SIZES], dtype=float)
    deg = np.array([r[3] / r[2] for r in PAPER_SIZES], dtype=float)
    x = float(n_customers)
    nodes = _interp_extrap(x, cs, ns)
    uavs = _interp_extrap(x, cs, us)
    d = float(np.interp(x, cs, deg))
    n_nodes = max(3, int(round(nodes)))
    n_uavs = max(1, int(round(uavs)))
    return n_uavs, n_nodes, 2 * int(round(d * n_nodes / 2.0))


def _interp_extrap(x: float, xs: np.ndarray, ys: np.ndarray) -> float:
    if x < xs[0]:
        return float(ys[0] + (x - xs[0]) * (ys[1] - ys[0]) / (xs[1] - xs[0]))
    if x > xs[-1]:
        return float(ys[-1] + (x - xs[-1]) * (ys[-1] - ys[-2]) / (xs[-1] - xs[-2]))
    return float(np.interp(x, xs, ys))


def _paper_out_degree(n_customers: int) -> float:
    cs = np.array([r[0] for r in PAPER_SIZES], dtype=float)
    deg = np.array([r[3] / r[2] for r in PAPER_SIZES], dtype=float)
    return float(np.interp(float(n_customers), cs, deg))


# --------------------------------------------------------------------------------------------
# Public generators
# --------------------------------------------------------------------------------------------


def generate_scenario(
    n_customers: int,
    n_uavs: int,
    seed: int,
    *,
    area_m: float | None = None,
    target_nodes: int | None = None,
    target_edges: int | None = None,
    truck_speed_m_s: float = 8.0,
    dwell_s: float = 240.0,
    uav_fraction: float = 0.7,
    truck_waits: bool = True,
    uav_ground_speed_m_s: float = 8.0,
    sortie_overhead_s: float = 300.0,
    launch_reach_m: float = 1000.0,
) -> Scenario:
    """A paper-style scenario; with defaults the node/edge counts equal :func:`paper_size`.

    ``target_edges`` counts directed edges (rounded down to even). Without ``target_edges`` the
    edge count is the paper's (when the node target is the paper's) or the paper's interpolated
    mean out-degree times the node count.
    """
    _check_int("n_customers", n_customers, 1)
    _check_int("n_uavs", n_uavs, 1)
    _check_int("seed", seed, 0)
    if area_m is None:
        area_m = default_area_m(n_customers)
    _check_pos("area_m", area_m)
    _check_pos("truck_speed_m_s", truck_speed_m_s)
    if not (isinstance(dwell_s, (int, float)) and math.isfinite(dwell_s) and dwell_s >= 0):
        raise ScenarioError(f"dwell_s: {dwell_s!r} must be finite and >= 0")
    if isinstance(uav_fraction, bool) or not (isinstance(uav_fraction, (int, float))
                                              and 0.0 < uav_fraction <= 1.0):
        raise ScenarioError(f"uav_fraction: {uav_fraction!r} must be in (0, 1] "
                            "(at least one customer must be UAV-served)")
    if target_nodes is not None:
        _check_int("target_nodes", target_nodes, 3)
    if target_edges is not None:
        _check_int("target_edges", target_edges, 2)
    _check_pos("uav_ground_speed_m_s", uav_ground_speed_m_s)
    if not (isinstance(sortie_overhead_s, (int, float)) and math.isfinite(sortie_overhead_s) and sortie_overhead_s >= 0):
        raise ScenarioError(f"sortie_overhead_s: {sortie_overhead_s!r} must be finite and >= 0")
    if not (isinstance(launch_reach_m, (int, float)) and math.isfinite(launch_reach_m) and launch_reach_m >= 0):
        raise ScenarioError(f"launch_reach_m: {launch_reach_m!r} must be finite and >= 0 (0: no launch stops)")
    _, paper_nodes, paper_edges = paper_size(n_customers)
    return _build(
        seed=seed, n_customers=n_customers, n_uavs=n_uavs, area_m=float(area_m),
        mission_half_m=0.5 * float(area_m), target_nodes=target_nodes, target_edges=target_edges,
        default_nodes=paper_nodes, default_edges=paper_edges,
        out_degree=_paper_out_degree(n_customers), truck_speed_m_s=float(truck_speed_m_s),
        dwell_s=float(dwell_s), uav_fraction=float(uav_fraction),
        service=(float(uav_ground_speed_m_s), float(sortie_overhead_s), float(launch_reach_m)) if truck_waits else None,
    )


def generate_large_graph(n_nodes: int, seed: int, edges_per_node: float = 10.0) -> Scenario:
    """A scaling-benchmark scenario with ``n_nodes`` nodes and ~``edges_per_node`` directed edges
    per node (exactly ``2 * round(edges_per_node * n_nodes / 2)``).

    Same structure as :func:`generate_scenario`: 24 customers (18 UAV-served, 6 truck-served), 12
    UAVs with one or two customers each, and the truck loop, all in a central mission region of at
    most 7 km x 7 km around the depot; the waypoints fill a square of side
    ``max(6 km, 250 m * sqrt(n_nodes))`` (~79 km at 100k nodes). Builds 100k nodes / 1M edges in
    ~2 s on two cores (vectorized; KD-tree kNN on all cores + Delaunay MST).
    """
    _check_int("n_nodes", n_nodes, 1)
    _check_int("seed", seed, 0)
    if not (isinstance(edges_per_node, (int, float)) and math.isfinite(edges_per_node)
            and edges_per_node > 0):
        raise ScenarioError(f"edges_per_node: {edges_per_node!r} must be finite and > 0")
    n_customers, n_uavs = 24, 12
    area = max(6000.0, 250.0 * math.sqrt(n_nodes))
    return _build(
        seed=seed, n_customers=n_customers, n_uavs=n_uavs, area_m=area,
        mission_half_m=min(0.5 * area, 3500.0), target_nodes=n_nodes,
        target_edges=2 * int(round(edges_per_node * n_nodes / 2.0)),
        default_nodes=n_nodes, default_edges=0, out_degree=float(edges_per_node),
        truck_speed_m_s=8.0, dwell_s=240.0, uav_fraction=0.75, nodes_name="n_nodes",
    )


# --------------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------------


def validate_scenario(s: Scenario) -> None:
    """Raise :class:`ScenarioError` naming the first problem found; return None if consistent."""
    ne = np.asarray(s.ne_m)
    if ne.ndim != 2 or ne.shape[1] != 2 or ne.shape[0] < 2:
        raise ScenarioError(f"ne_m: shape {ne.shape} (want (n, 2) with n >= 2)")
    n = ne.shape[0]
    bad = ~np.isfinite(ne).all(axis=1)
    if bad.any():
        raise ScenarioError(
            f"ne_m: non-finite coordinates at nodes {np.flatnonzero(bad)[:5].tolist()}")
    kind = np.asarray(s.kind)
    if kind.shape != (n,):
        raise ScenarioError(f"kind: shape {kind.shape}, want ({n},)")
    if not np.isin(kind, (KIND_WAYPOINT, KIND_DEPOT, KIND_CUSTOMER, KIND_TRUCK_STOP)).all():
        raise ScenarioError("kind: values must be 0 waypoint, 1 depot, 2 customer, 3 truck stop")

    def ids(name: str, a: np.ndarray, want_kind: int | None) -> np.ndarray:
        a = np.asarray(a)
        if a.ndim != 1 or (a.size and not np.issubdtype(a.dtype, np.integer)):
            raise ScenarioError(f"{name}: must be a 1-D integer array of node ids")
        out = (a < 0) | (a >= n)
        if out.any():
            raise ScenarioError(f"{name}: node ids out of range [0, {n}): {a[out][:5].tolist()}")
        if np.unique(a).size != a.size:
            raise ScenarioError(f"{name}: duplicate node ids")
        if want_kind is not None and a.size and (kind[a] != want_kind).any():
            wrong = a[kind[a] != want_kind][:5].tolist()
            raise ScenarioError(f"{name}: nodes {wrong} do not have kind {want_kind}")
        return a.astype(np.int64)

    if not (isinstance(s.depot, (int, np.integer)) and 0 <= s.depot < n):
        raise ScenarioError(f"depot: {s.depot!r} is not a node id in [0, {n})")
    if kind[s.depot] != KIND_DEPOT or int((kind == KIND_DEPOT).sum()) != 1:
        raise ScenarioError(f"depot: node {s.depot} must be the one node of kind {KIND_DEPOT}")
    if np.hypot(*ne[s.depot]) > 1e-6:
        raise ScenarioError(
            f"ne_m: depot node {s.depot} must be at (0, 0), got {ne[s.depot].tolist()}")
    cust = ids("customers", s.customers, KIND_CUSTOMER)
    if cust.size == 0:
        raise ScenarioError("customers: empty")
    if cust.size != int((kind == KIND_CUSTOMER).sum()):
        raise ScenarioError("customers: must list every node of kind 2")
    uc = ids("uav_customers", s.uav_customers, KIND_CUSTOMER)
    tc = ids("truck_customers", s.truck_customers, KIND_CUSTOMER)
    if np.intersect1d(uc, tc).size or not np.array_equal(np.sort(np.concatenate([uc, tc])),
                                                         np.sort(cust)):
        raise ScenarioError("uav_customers and truck_customers must partition customers")
    stops = ids("truck_stops", s.truck_stops, KIND_TRUCK_STOP)
    if stops.size != int((kind == KIND_TRUCK_STOP).sum()):
        raise ScenarioError("truck_stops: must list every node of kind 3")

    # Truck schedule.
    arr = np.asarray(s.truck_arrive_s, dtype=float)
    dep = np.asarray(s.truck_depart_s, dtype=float)
    if arr.shape != stops.shape or dep.shape != stops.shape:
        raise ScenarioError(f"truck_arrive_s/truck_depart_s: shapes {arr.shape}/{dep.shape}, "
                            f"want ({stops.size},) like truck_stops")
    if not (np.isfinite(arr).all() and np.isfinite(dep).all() and math.isfinite(s.truck_return_s)):
        raise ScenarioError("truck schedule: non-finite times")
    if (dep < arr).any():
        k = int(np.flatnonzero(dep < arr)[0])
        raise ScenarioError(f"truck schedule: stop {k} (node {int(stops[k])}) departs "
                            f"{dep[k]:.1f} s before it arrives {arr[k]:.1f} s")
    if arr.size and (arr[0] < 0 or (arr[1:] < dep[:-1]).any()):
        raise ScenarioError("truck schedule: stops must be visited in order "
                            "(arrive_0 >= 0, arrive_k >= depart_{k-1})")
    if s.truck_return_s < (dep[-1] if dep.size else 0.0):
        raise ScenarioError("truck_return_s: earlier than the last departure")

    # Edges.
    src = np.asarray(s.edge_src)
    dst = np.asarray(s.edge_dst)
    if src.ndim != 1 or src.shape != dst.shape or src.size == 0:
        raise ScenarioError("edge_src/edge_dst: must be equal-length non-empty 1-D arrays")
    if not (np.issubdtype(src.dtype, np.integer) and np.issubdtype(dst.dtype, np.integer)):
        raise ScenarioError("edge_src/edge_dst: must be integer arrays")
    if ((src < 0) | (src >= n) | (dst < 0) | (dst >= n)).any():
        raise ScenarioError(f"edges: node ids out of range [0, {n})")
    if (src == dst).any():
        raise ScenarioError(f"edges: self loop at node {int(src[src == dst][0])}")
    key = src.astype(np.int64) * n + dst.astype(np.int64)
    dk = np.diff(key)
    if (dk < 0).any():
        raise ScenarioError("edges: must be sorted by (src, dst)")
    if (dk == 0).any():  # sorted, so duplicates are adjacent
        i = int(np.flatnonzero(dk == 0)[0])
        raise ScenarioError(f"edges: duplicate edge ({int(src[i])}, {int(dst[i])})")
    d = ne[dst] - ne[src]
    length = np.hypot(d[:, 0], d[:, 1])
    if not (length > 0).all():
        i = int(np.flatnonzero(~(length > 0))[0])
        raise ScenarioError(f"edges: edge ({int(src[i])}, {int(dst[i])}) has length "
                            f"{length[i]!r} (coincident nodes)")

    # Every customer can reach a return target (depot or a truck stop).
    targets = np.concatenate([[s.depot], stops]).astype(np.int64)
    # Reverse graph plus a virtual node n with edges to every target: BFS from n.
    rows = np.concatenate([dst.astype(np.int64), np.full(targets.size, n, dtype=np.int64)])
    cols = np.concatenate([src.astype(np.int64), targets])
    rev = coo_matrix((np.ones(rows.size, dtype=np.int8), (rows, cols)),
                     shape=(n + 1, n + 1)).tocsr()
    reached = np.zeros(n + 1, dtype=bool)
    reached[breadth_first_order(rev, n, directed=True, return_predecessors=False)] = True
    stuck = cust[~reached[cust]]
    if stuck.size:
        raise ScenarioError(f"graph: customers {stuck[:5].tolist()} cannot reach the depot "
                            "or any truck stop")

    # Assignment.
    if not isinstance(s.n_uavs, (int, np.integer)) or s.n_uavs < 1:
        raise ScenarioError(f"n_uavs: {s.n_uavs!r} must be an int >= 1")
    if len(s.assignment) != s.n_uavs:
        raise ScenarioError(f"assignment: {len(s.assignment)} lists for {s.n_uavs} UAVs")
    flat = [c for lst in s.assignment for c in lst]
    if not flat:
        raise ScenarioError("assignment: every UAV has an empty customer list")
    if sorted(flat) != sorted(uc.tolist()) or len(set(flat)) != len(flat):
        raise ScenarioError("assignment: must cover every UAV customer exactly once "
                            "(and nothing else)")
    if not (isinstance(s.area_m, (int, float)) and math.isfinite(s.area_m) and s.area_m > 0):
        raise ScenarioError(f"area_m: {s.area_m!r} must be finite and > 0")


# --------------------------------------------------------------------------------------------
# Internals
# --------------------------------------------------------------------------------------------


def _check_int(name: str, value: object, lo: int) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lo:
        raise ScenarioError(f"{name}: {value!r} must be an integer >= {lo}")


def _check_pos(name: str, value: object) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)) \
            or not math.isfinite(value) or value <= 0:
        raise ScenarioError(f"{name}: {value!r} must be finite and > 0")


def _build(
    *, seed: int, n_customers: int, n_uavs: int, area_m: float, mission_half_m: float,
    target_nodes: int | None, target_edges: int | None, default_nodes: int, default_edges: int,
    out_degree: float, truck_speed_m_s: float, dwell_s: float, uav_fraction: float,
    nodes_name: str = "target_nodes", service: tuple[float, float, float] | None = None,
) -> Scenario:
    rng = np.random.default_rng(seed)
    half = 0.5 * area_m

    # 1. Truck road and stops.
    stops_ne = _truck_stops(rng, mission_half_m)
    n_stops = stops_ne.shape[0]
    n_struct = 1 + n_customers + n_stops
    if target_nodes is None:
        n_total = max(default_nodes, n_struct + max(4, n_customers))
        node_default = True
    else:
        n_total = int(target_nodes)
        node_default = False
        if n_total < n_struct:
            raise ScenarioError(
                f"{nodes_name}: {n_total} cannot hold the depot, {n_customers} customers and "
                f"{n_stops} truck stops (need >= {n_struct})")
    d_min = max(_MIN_SPACING_M, 0.2 * area_m / math.sqrt(n_total))

    # 2. Customers, 4. waypoints (dart throwing with minimum spacing).
    fixed = np.vstack([np.zeros((1, 2)), stops_ne])
    if _min_pair_dist(fixed) < d_min:
        raise ScenarioError(f"area_m: {area_m:g} m is too small for the truck loop "
                            f"(stops closer than {d_min:.0f} m)")
    cust_ne = _place(rng, fixed, n_customers, mission_half_m, d_min, "customers", area_m)
    # Truck vs UAV customers (by the distance to the road loop: the truck serves the nearest).
    n_uav_c = min(n_customers, max(1, int(round(uav_fraction * n_customers))))
    n_truck_c = n_customers - n_uav_c
    loop = np.vstack([np.zeros((1, 2)), stops_ne, np.zeros((1, 2))])
    order = np.argsort(_dist_to_polyline(cust_ne, loop), kind="stable")
    if service is not None and service[2] > 0.0:
        # launch stops: the truck leaves the loop to within reach of each far UAV customer
        stops_ne = _launch_stops(stops_ne, cust_ne[order[n_truck_c:]], service[2], d_min,
                                 max(n_total - n_struct - 4, 0), cust_ne)
        fixed = np.vstack([np.zeros((1, 2)), stops_ne])
        n_stops = stops_ne.shape[0]
        n_struct = 1 + n_customers + n_stops
    cap_m = _EDGE_CAP_FRAC * area_m
    for _ in range(_CAP_RETRIES):
        way_ne = _place(rng, np.vstack([fixed, cust_ne]), n_total - n_struct, half, d_min,
                        "waypoints", area_m)
        ne = np.vstack([np.zeros((1, 2)), cust_ne, stops_ne, way_ne]).astype(np.float64)
        mst = _emst_keys(ne)
        # Redraw the waypoints if some node is so isolated that connecting it needs a link
        # longer than the cap (rare: ~2 seeds in 1000 at 10 customers).
        if _key_lengths(ne, mst).max() <= cap_m:
            break
    kind = np.zeros(n_total, dtype=np.int8)
    kind[0] = KIND_DEPOT
    customers = np.arange(1, 1 + n_customers, dtype=np.int32)
    truck_stops = np.arange(1 + n_customers, n_struct, dtype=np.int32)
    kind[customers] = KIND_CUSTOMER
    kind[truck_stops] = KIND_TRUCK_STOP

    truck_customers = np.sort(customers[order[:n_truck_c]])
    uav_customers = np.sort(customers[order[n_truck_c:]])

    # 3. Assignment.
    assignment = _assign(ne, uav_customers, n_uavs)

    # Truck schedule along the polyline depot -> stops -> depot (with ``service``: the truck waits for its UAVs).
    dwell = np.full(n_stops, float(dwell_s))
    if service is not None:
        assignment, dwell = _truck_assisted(ne, truck_stops, assignment, dwell, service[0], service[1])
    leg = np.hypot(*np.diff(np.vstack([np.zeros((1, 2)), stops_ne]), axis=0).T)
    arrive = np.empty(n_stops)
    depart = np.empty(n_stops)
    t = 0.0
    for k in range(n_stops):
        t += float(leg[k]) / truck_speed_m_s
        arrive[k] = t
        t += float(dwell[k])
        depart[k] = t
    truck_return_s = t + float(np.hypot(*stops_ne[-1])) / truck_speed_m_s

    # 5. Edges.
    if target_edges is None:
        if node_default and n_total == default_nodes and default_edges > 0:
            links = default_edges // 2
        else:
            links = int(round(out_degree * n_total / 2.0))
        links = max(links, n_total - 1)
    else:
        links = int(target_edges) // 2
        if links < n_total - 1:
            raise ScenarioError(
                f"target_edges: {target_edges} is below the {2 * (n_total - 1)} directed edges "
                f"a connected two-way graph on {n_total} nodes needs")
    src, dst = _build_edges(ne, links, cap_m, strict=target_edges is not None, mst=mst)

    s = Scenario(
        seed=int(seed), ne_m=_ro(ne), edge_src=_ro(src), edge_dst=_ro(dst), kind=_ro(kind),
        depot=0, customers=_ro(customers), uav_customers=_ro(uav_customers),
        truck_customers=_ro(truck_customers), truck_stops=_ro(truck_stops),
        truck_arrive_s=_ro(arrive), truck_depart_s=_ro(depart),
        truck_return_s=float(truck_return_s), assignment=assignment, n_uavs=int(n_uavs),
        area_m=float(area_m),
    )
    validate_scenario(s)
    return s


def _truck_assisted(ne: np.ndarray, stops: np.ndarray, assignment: Sequence[Sequence[int]], dwell: np.ndarray,
                    ground_speed_m_s: float, overhead_s: float) -> tuple[tuple[tuple[int, ...], ...], np.ndarray]:
    """The truck-assisted geometry: each UAV customer is served from its *home*, the truck stop (or the
    depot) closest to it; every UAV flies its customers in the truck's route order (stop by stop, the
    nearest first at a stop, depot customers last, once the truck is back), and the truck dwells at a stop
    at least as long as the busiest UAV's sorties from it take, each estimated as the out-and-back flight
    at ``ground_speed_m_s`` plus ``overhead_s`` (take-off, convergence hover, the drop, landing, the
    battery swap). Returns (assignment, per-stop dwell)."""
    homes = np.concatenate([[0], stops]).astype(np.int64)
    dwell = dwell.copy()
    new = []
    need = np.zeros((len(assignment), stops.size))
    for i, cs in enumerate(assignment):
        keyed = []
        for c in cs:
            d = np.hypot(*(ne[homes] - ne[int(c)]).T)
            h = int(np.argmin(d))                       # 0: the depot, j >= 1: stop j - 1
            rank = h - 1 if h > 0 else stops.size       # depot customers after the last stop
            keyed.append((rank, float(d[h]), int(c)))
            if h > 0:
                need[i, h - 1] += 2.0 * float(d[h]) / ground_speed_m_s + overhead_s
        keyed.sort()
        new.append(tuple(c for _, _, c in keyed))
    if stops.size:
        dwell = np.maximum(dwell, need.max(axis=0))
    return tuple(new), dwell


def _launch_stops(stops_ne: np.ndarray, uav_ne: np.ndarray, reach_m: float, d_min: float, room: int,
                  others_ne: np.ndarray) -> np.ndarray:
    """The stops with launch stops inserted (route order): for each UAV customer farther than ``reach_m``
    from every stop and the depot (farthest first, at most ``room``), a stop on the straight line from its
    closest stop (or the depot) toward it, ``reach_m`` short of it; driven right after that stop (the
    depot's: first). A point within ``d_min`` of another node (a stop, a customer in ``others_ne``) is
    moved closer to the customer or turned off the line, else the customer keeps its stop."""
    homes = np.vstack([np.zeros((1, 2)), stops_ne])
    after: dict[int, list[tuple[float, np.ndarray]]] = {}
    placed = [p for p in homes] + [p for p in others_ne]
    d_all = np.hypot(*(homes[None, :, :] - uav_ne[:, None, :]).transpose(2, 0, 1))
    far = np.argsort(-d_all.min(axis=1), kind="stable")
    added = 0
    for i in far:
        h = int(np.argmin(d_all[i]))
        d = float(d_all[i, h])
        if d <= reach_m or added >= room:
            continue
        p = None
        back = (homes[h] - uav_ne[i]) / d                  # unit vector from the customer toward its stop
        for r in (reach_m, 0.8 * reach_m, 0.6 * reach_m):    # the line first, then turned +-20, +-40 degrees
            for a in (0.0, 0.35, -0.35, 0.7, -0.7):
                if r < d_min:
                    continue
                c, s_ = math.cos(a), math.sin(a)
                q = uav_ne[i] + r * np.array([c * back[0] - s_ * back[1], s_ * back[0] + c * back[1]])
                if min(float(np.hypot(*(x - q))) for x in placed) >= d_min:
                    p = q
                    break
            if p is not None:
                break
        if p is None:
            continue
        placed.append(p)
        after.setdefault(h - 1, []).append((float(np.hypot(*(p - homes[h]))), p))
        added += 1
    if not added:
        return stops_ne
    out = [p for _, p in sorted(after.get(-1, []), key=lambda x: x[0])]
    for k in range(stops_ne.shape[0]):
        out.append(stops_ne[k])
        out.extend(p for _, p in sorted(after.get(k, []), key=lambda x: x[0]))
    return np.asarray(out, dtype=float)


def _ro(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


def _truck_stops(rng: np.random.Generator, mission_half_m: float) -> np.ndarray:
    """Stops every 800-1500 m along a closed road loop depot -> 5..7 corners -> depot."""
    n_corners = int(rng.integers(5, 8))
    base = rng.uniform(0.0, 2.0 * math.pi)
    step = 2.0 * math.pi / n_corners
    ang = base + step * (np.arange(n_corners) + rng.uniform(-0.25, 0.25, n_corners))
    rad = 2.0 * mission_half_m * rng.uniform(0.24, 0.36, n_corners)
    corners = np.column_stack([rad * np.cos(ang), rad * np.sin(ang)])
    road = np.vstack([np.zeros((1, 2)), corners, np.zeros((1, 2))])
    seg = np.hypot(*np.diff(road, axis=0).T)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = float(cum[-1])
    # Always draw the same number of gaps so the random stream does not depend on the geometry.
    n_draw = int(total // _STOP_GAP_M[0]) + 2
    gaps = rng.uniform(*_STOP_GAP_M, n_draw)
    s = np.cumsum(gaps)
    s = s[s <= total - _STOP_END_CLEARANCE_M]
    if s.size == 0:
        s = np.array([0.5 * total])
    # Interpolate positions along the road polyline.
    idx = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, seg.size - 1)
    frac = (s - cum[idx]) / seg[idx]
    return road[idx] + frac[:, None] * (road[idx + 1] - road[idx])


def _min_pair_dist(p: np.ndarray) -> float:
    if p.shape[0] < 2:
        return math.inf
    d, _ = cKDTree(p).query(p, k=2)
    return float(d[:, 1].min())


def _place(rng: np.random.Generator, existing: np.ndarray, count: int, half: float,
           d_min: float, what: str, area_m: float) -> np.ndarray:
    """``count`` uniform points in [-half, half]^2, each >= d_min from every other point."""
    out: list[np.ndarray] = []
    placed = 0
    pts = existing
    for _ in range(60):
        if placed >= count:
            break
        remaining = count - placed
        cand = rng.uniform(-half, half, size=(int(remaining * 1.3) + 8, 2))
        if pts.shape[0]:
            dd, _ = cKDTree(pts).query(cand, k=1)
            cand = cand[dd >= d_min]
        if cand.shape[0] > 1:
            pairs = cKDTree(cand).query_pairs(d_min, output_type="ndarray")
            if pairs.size:
                drop = np.zeros(cand.shape[0], dtype=bool)
                drop[pairs.max(axis=1)] = True
                cand = cand[~drop]
        cand = cand[:remaining]
        out.append(cand)
        pts = np.vstack([pts, cand])
        placed += cand.shape[0]
    if placed < count:
        raise ScenarioError(
            f"area_m: cannot place {count} {what} at least {d_min:.0f} m apart in a "
            f"{2 * half:.0f} m square (area {area_m:g} m); enlarge the area or lower the count")
    return np.vstack(out) if out else np.zeros((0, 2))


def _dist_to_polyline(p: np.ndarray, line: np.ndarray) -> np.ndarray:
    a = line[:-1][None, :, :]
    b = line[1:][None, :, :]
    ab = b - a
    ap = p[:, None, :] - a
    denom = np.maximum((ab * ab).sum(-1), 1e-12)
    t = np.clip((ap * ab).sum(-1) / denom, 0.0, 1.0)
    closest = a + t[..., None] * ab
    return np.hypot(*(p[:, None, :] - closest).transpose(2, 0, 1)).min(axis=1)


def _assign(ne: np.ndarray, uav_customers: np.ndarray, n_uavs: int) -> tuple[tuple[int, ...], ...]:
    """Balanced angular sectors around the depot, each ordered as a nearest-neighbour tour."""
    if uav_customers.size == 0:
        return tuple(() for _ in range(n_uavs))
    p = ne[uav_customers]
    ang = np.arctan2(p[:, 1], p[:, 0])
    order = np.argsort(ang, kind="stable")
    a_sorted = ang[order]
    gaps = np.diff(np.concatenate([a_sorted, [a_sorted[0] + 2.0 * math.pi]]))
    start = (int(np.argmax(gaps)) + 1) % order.size
    order = np.roll(order, -start)
    out = []
    for block in np.array_split(order, n_uavs):
        ids = uav_customers[block]
        tour: list[int] = []
        pos = np.zeros(2)
        left = list(range(ids.size))
        while left:
            d = np.hypot(*(ne[ids[left]] - pos).T)
            j = left.pop(int(np.argmin(d)))
            tour.append(int(ids[j]))
            pos = ne[ids[j]]
        out.append(tuple(tour))
    return tuple(out)


def _emst_keys(ne: np.ndarray) -> np.ndarray:
    """Euclidean MST as sorted undirected keys ``i * n + j`` (i < j)."""
    n = ne.shape[0]
    if n <= _DENSE_MST_MAX_N:
        mst = minimum_spanning_tree(squareform(pdist(ne))).tocoo()
    else:
        tri = Delaunay(ne).simplices
        tri = tri.astype(np.int64)
        u = np.concatenate([tri[:, 0], tri[:, 1], tri[:, 0]])
        v = np.concatenate([tri[:, 1], tri[:, 2], tri[:, 2]])
        k = np.unique(np.minimum(u, v) * n + np.maximum(u, v))
        u, v = k // n, k % n
        w = np.hypot(*(ne[u] - ne[v]).T)
        mst = minimum_spanning_tree(coo_matrix((w, (u, v)), shape=(n, n))).tocoo()
    a = np.minimum(mst.row, mst.col).astype(np.int64)
    b = np.maximum(mst.row, mst.col).astype(np.int64)
    keys = np.unique(a * n + b)
    if keys.size != n - 1:  # pragma: no cover - only with coincident points, excluded upstream
        raise ScenarioError(f"graph: spanning tree has {keys.size} links for {n} nodes")
    return keys


def _key_lengths(ne: np.ndarray, keys: np.ndarray) -> np.ndarray:
    n = ne.shape[0]
    return np.hypot(*(ne[keys // n] - ne[keys % n]).T)


def _build_edges(ne: np.ndarray, links: int, cap_m: float, strict: bool = True,
                 mst: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Exactly ``links`` undirected links (MST + ranked kNN), returned as sorted directed edges.

    ``strict=False`` (a default, not a user target) settles for every link the cap allows when
    fewer than ``links`` exist.
    """
    n = ne.shape[0]
    if mst is None:
        mst = _emst_keys(ne)
    need = links - mst.size
    max_links = n * (n - 1) // 2
    if links > max_links and strict:
        raise ScenarioError(f"target_edges: {2 * links} exceeds the {2 * max_links} directed edges "
                            f"of the complete graph on {n} nodes")
    chosen = mst
    if need > 0:
        tree = cKDTree(ne)
        k_max = n - 1 if n <= 2000 else min(n - 1, 512)
        k = min(k_max, max(6, int(math.ceil(0.8 * 2.0 * links / n)) + 4))
        while True:
            dist, idx = tree.query(ne, k=k + 1, distance_upper_bound=cap_m, workers=-1)
            dist, idx = dist[:, 1:].ravel(), idx[:, 1:].ravel()
            rank = np.tile(np.arange(1, k + 1, dtype=np.int32), n)
            i = np.repeat(np.arange(n, dtype=np.int64), k)
            ok = np.isfinite(dist) & (idx < n)
            i, j, dist, rank = i[ok], idx[ok].astype(np.int64), dist[ok], rank[ok]
            key = np.minimum(i, j) * n + np.maximum(i, j)
            # Order by rank, then length (dist / cap < 1 cannot reach the next rank); a stable
            # sort breaks exact ties by position, which is deterministic.
            o = np.argsort(rank + dist / (cap_m * 1.000001 + 1e-9), kind="stable")
            key = key[o]
            _, first = np.unique(key, return_index=True)
            cand = key[np.sort(first)]
            cand = cand[~np.isin(cand, mst, assume_unique=True)]
            if cand.size >= need or k >= k_max:
                break
            k = min(k_max, 2 * k)
        if cand.size < need and not strict:
            need = cand.size
        if cand.size < need:
            raise ScenarioError(
                f"target_edges: {2 * links} directed edges are impossible on {n} nodes with links "
                f"capped at {cap_m:.0f} m (at most {2 * (mst.size + cand.size)})")
        chosen = np.concatenate([mst, cand[:need]])
    a = (chosen // n).astype(np.int32)
    b = (chosen % n).astype(np.int32)
    src = np.concatenate([a, b])
    dst = np.concatenate([b, a])
    o = np.lexsort((dst, src))
    src, dst = src[o], dst[o]
    n_comp, _ = connected_components(
        coo_matrix((np.ones(src.size, dtype=np.int8), (src, dst)), shape=(n, n)),
        directed=True, connection="strong")
    if n_comp != 1:  # pragma: no cover - the MST makes this impossible
        raise ScenarioError(f"graph: {n_comp} strongly connected components")
    return src, dst


# --------------------------------------------------------------------------------------------
# Where a sortie launches (truck-assisted delivery)
# --------------------------------------------------------------------------------------------


def next_launch(sc: Scenario, customer: int, landed_node: int, t_ready_s: float, *,
                truck_assisted: bool = True, decision_s: float = 0.0) -> tuple[int, float]:
    """Where and when a UAV launches for ``customer``, ready (battery swapped) at ``t_ready_s`` after
    landing at ``landed_node`` (the depot at the start of the mission, at t = 0).

    A UAV that landed on the truck rides it; one at the depot rides it only while the truck is there
    (the start of the mission, or after the truck is back). ``truck_assisted`` (the paper's
    truck-assisted geometry): among the places it can launch from, the stop the truck still reaches
    (or is at) that is closest to the customer, at ``max(arrival, t_ready_s)``, or the depot if that
    is closer; ties go to the earlier launch. Without it: relaunch where it landed while the truck is
    still there, else at the truck's next stop, else the depot (the truck-as-base geometry).
    A stop is a launch option only if the truck stays there ``decision_s`` after the launch (the launch
    decision's takeoff, hover and convergence): a sortie refused at launch then lands where it took off,
    not beside a truck that has left.
    """
    stops = [int(x) for x in sc.truck_stops]
    arrive = [float(x) for x in sc.truck_arrive_s]
    depart = [float(x) for x in sc.truck_depart_s]
    depot = int(sc.depot)
    t_back = max(float(sc.truck_return_s), t_ready_s)
    if landed_node in stops:
        first = stops.index(landed_node)
        on_truck = True
    else:
        first = 0
        on_truck = landed_node == depot and t_ready_s <= 0.0    # the truck leaves the depot at t = 0
    if not truck_assisted:
        if landed_node in stops:
            k = first
            if t_ready_s + decision_s <= depart[k]:
                return landed_node, t_ready_s
            for j in range(k + 1, len(stops)):
                t_j = max(arrive[j], t_ready_s)
                if t_j + decision_s <= depart[j]:
                    return stops[j], t_j
            return depot, t_back
        return depot, t_ready_s
    c = np.asarray(sc.ne_m[int(customer)], dtype=float)
    dist = lambda v: float(np.hypot(*(np.asarray(sc.ne_m[v], dtype=float) - c)))  # noqa: E731
    options: list[tuple[float, float, int]] = []
    if on_truck:
        for j in range(first, len(stops)):
            t_j = max(arrive[j], t_ready_s)
            if t_j + decision_s <= depart[j]:
                options.append((dist(stops[j]), t_j, stops[j]))
        options.append((dist(depot), t_ready_s if landed_node == depot else t_back, depot))
    else:
        options.append((dist(depot), t_ready_s, depot))
    _, t_l, node = min(options)
    return node, t_l
