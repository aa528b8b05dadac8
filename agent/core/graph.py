"""Time-dependent directed energy graph G_t = (V, E, c_t) (paper, section "Task Allocation and EWR Routing").

Built and exported with networkx (:func:`from_networkx`, :meth:`CompiledGraph.to_networkx`) and
compiled to flat arrays for the hot path:

- edges sorted by (src, dst), so the out-edges of node v are ``out_ptr[v]:out_ptr[v+1]`` and the
  forward CSR matrix's ``data`` is the edge weight vector in edge order;
- a reverse CSR matrix with one extra virtual node (index ``n``) whose row holds the return targets:
  one reverse Dijkstra from the virtual node with per-target offsets is the multi-source search for
  E_ret(u) to every return target at once (truck rendezvous stops with their hover-wait energy, and
  the depot).

Weights are written into the existing CSR ``data`` arrays (no rebuild per step);
``scipy.sparse.csgraph.dijkstra`` runs the searches.

One decision step (:func:`update_edges`) recomputes every edge from per-edge wind estimates
(mean, eps_W, tau_e, previous mean) with vectorized numpy: E_t(e) (eq. edge_energy), dE_W, the exact
worst case over the eps_W disk by its circumscribed polygon (eq. wind_energy_error_bound, slope L_E), sigma_E, U_t(e) (eq. wind_uncertainty_penalty), c_t = E + lambda U
(eq. ber_edge_cost) and the robust reachability filter (eq. wind_feasibility).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Iterable

import networkx as nx
import numpy as np
import numpy.typing as npt
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from agent.core.energy import edge_energy, power_terms, uncertainty_penalty
from agent.core.params import ModelParams
from agent.core.wind import reachable_robust
from agent.core.errors import GraphError, InputError

NO_PRED = -9999


@dataclasses.dataclass
class CompiledGraph:
    """Array form of the waypoint graph. Build with :func:`compile_graph`."""

    ne_m: np.ndarray          # (n, 2) node positions, metres north/east
    src: np.ndarray           # (E,) int32
    dst: np.ndarray           # (E,) int32
    length_m: np.ndarray      # (E,) float64
    unit_ne: np.ndarray       # (E, 2) float64 unit tangent
    out_ptr: np.ndarray       # (n + 1,) int64: out-edges of v are out_ptr[v]:out_ptr[v+1]
    targets: np.ndarray       # return-target candidate nodes (depot first, then truck stops)
    fwd: sp.csr_array         # (n, n), data in edge order
    rev: sp.csr_array         # (n + 1, n + 1), first E data entries are edges[rev_perm], then the targets row
    rev_perm: np.ndarray      # (E,) int32

    @property
    def n_nodes(self) -> int:
        return int(self.ne_m.shape[0])

    @property
    def n_edges(self) -> int:
        return int(self.src.shape[0])

    _kernel_arrays: dict | None = None   # int64 adjacency for the kernels, built on first use
    _ewr_workspace: dict | None = None   # preallocated search buffers of StepContext.kernel_workspace
    _target_groups: tuple | None = None  # (distinct target nodes, entry -> node index, any repeated), built on use

    def kernel_arrays(self) -> dict:
        """int64 adjacency for the compiled kernels (built once): out_ptr, dst, rev_ptr, rev_src, rev_eid."""
        if self._kernel_arrays is None:
            n, e = self.n_nodes, self.n_edges
            self._kernel_arrays = {
                "out_ptr": np.ascontiguousarray(self.out_ptr, dtype=np.int64),
                "dst": np.ascontiguousarray(self.dst, dtype=np.int64),
                "rev_ptr": np.ascontiguousarray(self.rev.indptr[: n + 1], dtype=np.int64),
                "rev_src": np.ascontiguousarray(self.rev.indices[:e], dtype=np.int64),
                "rev_eid": np.ascontiguousarray(self.rev_perm, dtype=np.int64),
                "targets": np.ascontiguousarray(self.targets, dtype=np.int64),
            }
        return self._kernel_arrays

    def out_edges(self, v: int) -> np.ndarray:
        return np.arange(self.out_ptr[v], self.out_ptr[v + 1])

    def edge_id(self, u: int, v: int) -> int:
        lo, hi = int(self.out_ptr[u]), int(self.out_ptr[u + 1])
        k = lo + int(np.searchsorted(self.dst[lo:hi], v))
        if k >= hi or self.dst[k] != v:
            raise GraphError(f"no edge {u} -> {v}")
        return k

    def nbytes(self) -> int:
        arrays = [self.ne_m, self.src, self.dst, self.length_m, self.unit_ne, self.out_ptr, self.targets,
                  self.rev_perm, self.fwd.data, self.fwd.indices, self.fwd.indptr,
                  self.rev.data, self.rev.indices, self.rev.indptr]
        arrays += list((self._kernel_arrays or {}).values())
        return int(sum(a.nbytes for a in arrays))

    def to_networkx(self, weights: dict[str, np.ndarray] | None = None) -> nx.DiGraph:
        """Export as a networkx DiGraph (node attrs north_m, east_m; edge attrs length_m and any ``weights``)."""
        g = nx.DiGraph()
        for v, (n_, e_) in enumerate(self.ne_m.tolist()):
            g.add_node(v, north_m=n_, east_m=e_)
        weights = weights or {}
        for k, (a, b) in enumerate(zip(self.src.tolist(), self.dst.tolist())):
            attrs = {"length_m": float(self.length_m[k])}
            attrs.update({name: float(arr[k]) for name, arr in weights.items()})
            g.add_edge(a, b, **attrs)
        return g


def compile_graph(ne_m: npt.ArrayLike, src: npt.ArrayLike, dst: npt.ArrayLike, targets: npt.ArrayLike) -> CompiledGraph:
    """Validate and compile a waypoint graph. ``targets``: return-target nodes (depot first)."""
    ne = np.ascontiguousarray(ne_m, dtype=np.float64)
    if ne.ndim != 2 or ne.shape[1] != 2:
        raise GraphError(f"node positions must have shape (n, 2), got {ne.shape}")
    n = ne.shape[0]
    if not np.all(np.isfinite(ne)):
        bad = int(np.argwhere(~np.isfinite(ne))[0, 0])
        raise GraphError(f"node {bad}: position {ne[bad].tolist()} is not finite")
    src = np.asarray(src, dtype=np.int64)
    dst = np.asarray(dst, dtype=np.int64)
    if src.shape != dst.shape or src.ndim != 1:
        raise GraphError("edge src and dst must be 1-D arrays of equal length")
    for name, arr in (("src", src), ("dst", dst)):
        if arr.size and (arr.min() < 0 or arr.max() >= n):
            k = int(np.argmax((arr < 0) | (arr >= n)))
            raise GraphError(f"edge {k}: {name} {int(arr[k])} is not a node id (0..{n - 1})")
    if np.any(src == dst):
        raise GraphError(f"edge {int(np.argmax(src == dst))}: self loop at node {int(src[src == dst][0])}")
    order = np.lexsort((dst, src))
    src, dst = src[order], dst[order]
    dup = (np.diff(src) == 0) & (np.diff(dst) == 0)
    if np.any(dup):
        k = int(np.argmax(dup))
        raise GraphError(f"duplicate edge {int(src[k])} -> {int(dst[k])}")
    vec = ne[dst] - ne[src]
    length = np.hypot(vec[:, 0], vec[:, 1])
    if np.any(length <= 0):
        k = int(np.argmax(length <= 0))
        raise GraphError(f"edge {int(src[k])} -> {int(dst[k])}: length {length[k]} m must be positive")
    unit = vec / length[:, None]
    targets = np.asarray(targets, dtype=np.int64)
    if targets.size == 0:
        raise GraphError("at least one return target (the depot) is required")
    if targets.min() < 0 or targets.max() >= n:
        raise GraphError(f"return target {targets.tolist()} contains an id outside 0..{n - 1}")
    e = src.size
    out_ptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(src, minlength=n), out=out_ptr[1:])
    fwd = sp.csr_array((np.ones(e), dst.astype(np.int32), out_ptr.astype(np.int32)), shape=(n, n))
    # reverse graph rows = edge heads; plus the virtual node n whose row lists the targets
    rev_perm = np.lexsort((src, dst)).astype(np.int32)
    rows = np.concatenate([dst[rev_perm], np.full(targets.size, n)])
    cols = np.concatenate([src[rev_perm], targets])
    indptr = np.zeros(n + 2, dtype=np.int64)
    np.cumsum(np.bincount(rows, minlength=n + 1), out=indptr[1:])
    rev = sp.csr_array((np.ones(rows.size), cols.astype(np.int32), indptr.astype(np.int32)), shape=(n + 1, n + 1))
    return CompiledGraph(ne, src.astype(np.int32), dst.astype(np.int32), length, unit, out_ptr,
                         targets, fwd, rev, rev_perm)


def from_networkx(g: nx.DiGraph, targets: npt.ArrayLike, pos_attrs: tuple[str, str] = ("north_m", "east_m")
                  ) -> CompiledGraph:
    """Compile a networkx DiGraph whose nodes are 0..n-1 with position attributes."""
    n = g.number_of_nodes()
    if set(g.nodes) != set(range(n)):
        raise GraphError("networkx graph nodes must be the integers 0..n-1")
    ne = np.array([[g.nodes[v][pos_attrs[0]], g.nodes[v][pos_attrs[1]]] for v in range(n)], dtype=float)
    edges = np.array(list(g.edges), dtype=np.int64).reshape(-1, 2)
    return compile_graph(ne, edges[:, 0], edges[:, 1], targets)


@dataclasses.dataclass
class EdgeWind:
    """Per-edge wind estimate handed to the planner (the planner never sees the truth)."""

    mean_ne_m_s: np.ndarray       # (E, 2) W_hat_t(e)
    eps_m_s: np.ndarray           # (E,) confidence radius eps_W(t, e): the whole claimed disk of the edge
    tau_s: np.ndarray             # (E,) staleness tau_e
    prev_mean_ne_m_s: np.ndarray  # (E, 2) W_hat_t-(e), the previous accepted estimate
    # Structure of the claim: the part of every edge's eps_W that is ONE error vector shared by all edges
    # (the estimator's own error at the UAV); each edge adds its own deviation of radius eps_W - eps_shared.
    # 0 = no structure (every edge's disk independent). Must not exceed any edge's eps_W.
    eps_shared_m_s: float = 0.0

    def validate(self, n_edges: int) -> None:
        m, e, t, pm = self.mean_ne_m_s, self.eps_m_s, self.tau_s, self.prev_mean_ne_m_s
        try:  # fast path: everything well-formed (the common case, on every decision step)
            if (m.shape == (n_edges, 2) and pm.shape == (n_edges, 2) and e.shape == (n_edges,)
                    and t.shape == (n_edges,) and np.isfinite(m).all() and np.isfinite(pm).all()
                    and np.isfinite(e).all() and np.isfinite(t).all() and (n_edges == 0 or (e.min() >= 0
                                                                                          and t.min() >= 0))
                    and self._shared_ok(e)):
                return
        except (AttributeError, TypeError):
            pass
        self._explain(n_edges)

    def _explain(self, n_edges: int) -> None:
        """Raise InputError naming the first bad field and edge."""
        for name, shape in (("mean_ne_m_s", (n_edges, 2)), ("eps_m_s", (n_edges,)), ("tau_s", (n_edges,)),
                            ("prev_mean_ne_m_s", (n_edges, 2))):
            arr = np.asarray(getattr(self, name))
            if arr.shape != shape:
                raise InputError(f"edge wind {name}: shape {arr.shape}, expected {shape}")
            bad = ~np.isfinite(arr)
            if np.any(bad):
                k = int(np.argwhere(bad)[0, 0])
                raise InputError(f"edge wind {name}: edge {k} has non-finite value {arr[k].tolist()}")
        for name in ("eps_m_s", "tau_s"):
            arr = np.asarray(getattr(self, name))
            if np.any(arr < 0):
                k = int(np.argmax(arr < 0))
                raise InputError(f"edge wind {name}: edge {k} is negative ({arr[k]})")
        s = self.eps_shared_m_s
        if not (isinstance(s, (int, float, np.floating)) and math.isfinite(s) and s >= 0):
            raise InputError(f"edge wind eps_shared_m_s: {s!r} must be a finite number >= 0")
        eps = np.asarray(self.eps_m_s, dtype=float)
        if eps.size and s > eps.min():
            k = int(np.argmin(eps))
            raise InputError(f"edge wind eps_shared_m_s: {s} exceeds edge {k}'s eps_W {eps[k]} (the shared error "
                             "is part of every edge's disk)")

    def _shared_ok(self, eps: np.ndarray) -> bool:
        s = self.eps_shared_m_s
        if s == 0.0:
            return True
        return isinstance(s, (int, float, np.floating)) and math.isfinite(s) and s >= 0 and \
            (eps.size == 0 or s <= eps.min())

    @classmethod
    def uniform(cls, n_edges: int, wind_ne_m_s: npt.ArrayLike = (0.0, 0.0), eps_m_s: float = 0.0, tau_s: float = 0.0,
                prev_ne_m_s: npt.ArrayLike | None = None) -> "EdgeWind":
        w = np.tile(np.asarray(wind_ne_m_s, dtype=float), (n_edges, 1))
        prev = w.copy() if prev_ne_m_s is None else np.tile(np.asarray(prev_ne_m_s, dtype=float), (n_edges, 1))
        return cls(w, np.full(n_edges, float(eps_m_s)), np.full(n_edges, float(tau_s)), prev)


@dataclasses.dataclass
class EdgeState:
    """Every edge's planning quantities for one payload at one decision time."""

    payload_kg: float
    energy_wh: np.ndarray      # E_t(e), inf where not flyable at the estimate
    de_w_wh: np.ndarray        # dE_W(t, e): worst case of E over the eps disk minus E (slope L_E); inf where not flyable
    sigma_e_wh: np.ndarray     # sigma_E(t, e)
    penalty_wh: np.ndarray     # U_t(e)
    cost: np.ndarray           # c_t(e) = E + lambda U, inf where the robust filter rejects the edge
    robust_ok: np.ndarray      # bool, eq. (wind_feasibility) passed
    duration_s: np.ndarray     # l / V_G, inf where not flyable
    duration_max_s: np.ndarray  # l / min V_G over the eps ball: the certified latest arrival
    robust_energy_wh: np.ndarray  # E + dE_W where robust_ok (inf elsewhere)


def update_edges(graph: CompiledGraph, wind: EdgeWind, params: ModelParams, payload_kg: float,
                 validate: bool = True) -> EdgeState:
    """One vectorized decision-step update of every edge for one payload (eqs. 4-11)."""
    if validate:
        wind.validate(graph.n_edges)
    u, pl = params.uav, params.planner
    terms = power_terms(params, payload_kg)
    ee = edge_energy(graph.length_m, graph.unit_ne, wind.mean_ne_m_s, wind.eps_m_s, terms,
                     u.airspeed_m_s, pl.min_ground_speed_m_s)
    with np.errstate(invalid="ignore"):
        sigma_e = ee.grad_norm_wh_per_m_s * (wind.eps_m_s * pl.sigma_per_eps)
    de_w = ee.de_w_wh
    sigma_e = np.where(np.isfinite(sigma_e), sigma_e, np.inf)
    pen = uncertainty_penalty(wind.eps_m_s, wind.tau_s, wind.mean_ne_m_s, wind.prev_mean_ne_m_s,
                              pl.beta_w_wh_per_m_s, pl.beta_tau_wh_per_s, pl.beta_g_wh_per_m_s)
    robust = reachable_robust(ee.w_par_m_s, ee.w_perp_m_s, wind.eps_m_s, u.airspeed_m_s, u.rho_perp)
    robust &= np.isfinite(ee.energy_wh) & np.isfinite(de_w)
    cost = np.where(robust, ee.energy_wh + pl.lambda_risk * pen, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        duration = np.where(np.isfinite(ee.energy_wh), graph.length_m / ee.ground_speed_m_s, np.inf)
        duration_max = np.where(ee.ground_speed_min_m_s > 0, graph.length_m / ee.ground_speed_min_m_s, np.inf)
    # E + dE_W only over edges the reachability filter admits (returns and lookahead routes use these weights)
    return EdgeState(float(payload_kg), ee.energy_wh, de_w, sigma_e, pen, cost, robust, duration, duration_max,
                     np.where(robust, ee.energy_wh + de_w, np.inf))


def update_edges_kernel(graph: CompiledGraph, wind: EdgeWind, params: ModelParams, payload_kg: float) -> EdgeState:
    """:func:`update_edges` through the compiled kernel (equal to it; tests/core/test_kernels.py).

    The wind input is not validated here (the step context validates it once per step)."""
    from agent.core import kernels as kn

    e = graph.n_edges
    prm = _param_vector(params)
    coef = pay_coef_array(params, payload_kg)
    st_f = np.empty((1, kn.N_FIELDS, e))
    ok = np.empty((1, e), dtype=np.bool_)
    kn.edge_update(graph.length_m, graph.unit_ne, np.ascontiguousarray(wind.mean_ne_m_s, dtype=float),
                   np.ascontiguousarray(wind.eps_m_s, dtype=float), np.ascontiguousarray(wind.tau_s, dtype=float),
                   np.ascontiguousarray(wind.prev_mean_ne_m_s, dtype=float), prm, coef, np.empty((kn.N_GEO, e)),
                   st_f, ok)
    f = st_f[0]
    return EdgeState(float(payload_kg), f[kn.F_ENERGY], f[kn.F_DE_W], f[kn.F_SIGMA], f[kn.F_PEN], f[kn.F_COST], ok[0],
                     f[kn.F_DUR], f[kn.F_DUR_MAX], f[kn.F_ROBUST])


def pay_coef_array(params: ModelParams, payload_kg: float) -> np.ndarray:
    """The kernels' (1, N_COEF) ``pay_coef`` for one payload, memoized on the params object."""
    from agent.core.energy import _memo
    from agent.core.kernels import pay_coef_row

    memo = _memo(params)
    key = ("pay_coef", float(payload_kg))
    arr = memo.get(key)
    if arr is None:
        arr = memo[key] = np.array([pay_coef_row(params, payload_kg)], dtype=float)
    return arr


def _param_vector(params: ModelParams) -> np.ndarray:
    """The kernels' parameter vector, memoized on the params object (params are frozen)."""
    from agent.core.energy import _memo
    from agent.core.kernels import param_vector

    memo = _memo(params)
    prm = memo.get("prm")
    if prm is None:
        prm = memo["prm"] = param_vector(params)
    return prm


def nominal_edge_energy_wh(graph: CompiledGraph, params: ModelParams, payload_kg: float) -> np.ndarray:
    """Energy with no wind (the static baselines' model): l / V_A (P_0 + P_load)."""
    terms = power_terms(params, payload_kg)
    return graph.length_m / params.uav.airspeed_m_s * terms.p_nominal_w / 3600.0


# --------------------------------------------------------------------------------------------- searches

def cost_to_goal(graph: CompiledGraph, weights: np.ndarray, goal: int, limit: float = math.inf
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Reverse single-source Dijkstra: (dist[v] = min cost v -> goal, next_hop[v]) on ``weights`` (E,)."""
    rev = graph.rev
    rev.data[: graph.n_edges] = weights[graph.rev_perm]
    rev.data[graph.n_edges:] = math.inf
    dist, pred = dijkstra(rev, directed=True, indices=goal, return_predecessors=True, limit=limit)
    return dist[: graph.n_nodes], pred[: graph.n_nodes]


def return_search(graph: CompiledGraph, weights: np.ndarray, target_offsets_wh: np.ndarray,
                  limit: float = math.inf) -> tuple[np.ndarray, np.ndarray]:
    """One reverse multi-source Dijkstra to every return target at once.

    ``target_offsets_wh[k]`` is the extra energy of ending at ``graph.targets[k]`` (hover-wait for a
    truck stop whose window is not open yet; inf for a closed window). Returns (E_ret[v], next_hop[v]);
    following next_hop from v reaches the chosen target, where next_hop is the virtual node ``n``.
    """
    rev = graph.rev
    e = graph.n_edges
    rev.data[:e] = weights[graph.rev_perm]
    rev.data[e:] = target_offsets_wh
    dist, pred = dijkstra(rev, directed=True, indices=graph.n_nodes, return_predecessors=True, limit=limit)
    return dist[: graph.n_nodes], pred[: graph.n_nodes]


def follow(next_hop: np.ndarray, v: int, n_nodes: int, max_len: int = 100_000) -> list[int]:
    """Node path from v along next_hop until a goal / target (next_hop = NO_PRED or the virtual node)."""
    path = [int(v)]
    while True:
        nxt = int(next_hop[path[-1]])
        if nxt == NO_PRED or nxt >= n_nodes:
            return path
        path.append(nxt)
        if len(path) > max_len:
            raise GraphError(f"path from {v} does not terminate (cycle in next_hop)")


def next_edges(graph: CompiledGraph, next_hop: np.ndarray) -> np.ndarray:
    """Edge id from each node to its next hop (-1 where the node is a root: target, goal or unreachable)."""
    n = graph.n_nodes
    hop = np.asarray(next_hop, dtype=np.int64)
    valid = (hop >= 0) & (hop < n)
    keys = graph.src.astype(np.int64) * n + graph.dst
    want = np.arange(n, dtype=np.int64) * n + np.where(valid, hop, 0)
    k = np.searchsorted(keys, want)
    k = np.minimum(k, max(graph.n_edges - 1, 0))
    ok = valid & (keys[k] == want)
    return np.where(ok, k, -1)


def tree_accumulate(next_hop: np.ndarray, edge_of: np.ndarray, values: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Sum ``values`` (E, k) along every node's path to its root in a shortest-path tree.

    Pointer jumping: O(n log depth) vectorized work. Returns (sums (n, k), root (n,)).
    """
    n = next_hop.shape[0]
    valid = edge_of >= 0
    nxt = np.where(valid, next_hop, np.arange(n)).astype(np.int64)
    vals = np.asarray(values, dtype=float)
    acc = np.where(valid[:, None], vals[np.maximum(edge_of, 0)], 0.0)
    for _ in range(64):
        nn = nxt[nxt]
        if np.array_equal(nn, nxt):
            break
        acc = acc + acc[nxt]
        nxt = nn
    else:  # pragma: no cover - a shortest-path tree has no cycles
        raise GraphError("next_hop contains a cycle")
    return acc, nxt


def require_return_reachable(graph: CompiledGraph, nodes: Iterable[int], what: str = "node") -> None:
    """Raise GraphError if some ``nodes`` cannot reach any return target (geometric reachability)."""
    offsets = np.zeros(graph.targets.size)
    dist, _ = return_search(graph, graph.length_m, offsets)
    for v in np.atleast_1d(np.asarray(nodes, dtype=np.int64)).tolist():
        if not math.isfinite(dist[v]):
            raise GraphError(f"{what} {v}: no return target (depot or truck stop) is reachable from it")
