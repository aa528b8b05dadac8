"""Incremental shortest paths to a fixed goal with a moving start: D* Lite.

Algorithm
---------
S. Koenig and M. Likhachev, "D* Lite", AAAI 2002, the optimized version of Fig. 4. The search
runs *backward* from the goal: for every vertex ``s``

* ``g(s)``   is the current estimate of the cost-to-goal,
* ``rhs(s)`` is the one-step look-ahead ``min_{s' in Succ(s)} c(s, s') + g(s')`` (``rhs(goal) = 0``).

``s`` is locally consistent when ``g(s) == rhs(s)``. The priority queue ``U`` holds exactly the
locally inconsistent vertices, keyed lexicographically by

    key(s) = [min(g(s), rhs(s)) + h(s_start, s) + k_m ;  min(g(s), rhs(s))].

``compute()`` (ComputeShortestPath) pops vertices in key order while
``U.TopKey() < key(s_start)`` or ``rhs(s_start) > g(s_start)``: an overconsistent vertex
(``g > rhs``) gets ``g = rhs`` and lowers its predecessors' ``rhs``; an underconsistent one
(``g < rhs``) gets ``g = inf`` and its predecessors whose ``rhs`` came through it recompute
``rhs`` from their successors. When the vehicle moves, the heuristic's reference point moves,
so instead of re-keying the whole queue the key modifier ``k_m`` grows by ``h(s_last, s_start)``
and stale keys (which stay lower bounds) are refreshed lazily when they reach the top
(Fig. 4 lines 12'-15'). ``k_m`` is brought up to date the first time the queue is touched after
one or more ``move_start`` calls (an edge change or ``compute()``), which is exactly when Fig. 4
does it. The queue is a ``heapq`` binary heap with lazy deletion: Update pushes a new entry,
Remove only clears a membership flag, and entries whose key no longer matches are skipped.

When an edge ``(u, v)`` changes cost, only ``rhs(u)`` can change: a decrease gives
``rhs(u) = min(rhs(u), c_new + g(v))``; an increase recomputes ``rhs(u)`` if its old value came
through this edge; then UpdateVertex(u). ``compute()`` then repairs only what the changes (and the
moved start) actually affect.

Zero-cost edges: the optimized termination test above relies on positive costs (through a
zero-cost edge a vertex and an underconsistent successor get equal keys, and the test would stop
with the stale successor value). While any zero-cost edge is present, ``compute()`` therefore uses
the basic test instead -- continue while ``U.TopKey() <= key(s_start)`` -- which stops only when
the start is locally consistent with a key strictly below every queued key. With positive costs
the test is exactly Fig. 4's.

After ``compute()``, ``cost_to_goal(start)`` is exact (it returns ``rhs(start)``, which is exact
even when the optimized termination test leaves the start overconsistent), and following
``argmin_{s'} c(s, s') + g(s')`` from the start (``path()``, ``next_edge()``) gives a shortest path.
Other vertices' ``g`` is exact when :meth:`DStarLite.is_exact` says so (the start, or a locally
consistent vertex whose key is below the queue's top key, or any vertex once the queue is empty);
elsewhere it is only the search's current estimate, possibly stale or ``inf``.

Assumptions
-----------
* Directed graph given as edge arrays ``src, dst, cost``; costs are ``>= 0`` or ``inf`` (edge
  currently unusable). NaN and negative costs are rejected naming the edge.
* Every cycle must have positive cost. Zero-cost edges are allowed, but a cycle of zero-cost
  edges is rejected (at construction and when a change would create one): on such a cycle the
  vertices support each other's stale ``rhs`` after a cost increase and D* Lite (whose paper
  assumes ``c > 0``) would silently keep wrong values. For the same reason an edge whose cost
  is below the floating-point resolution of the path costs (``c < ~1e-16 g``) behaves as zero.
* At most one edge per ordered ``(src, dst)`` pair (``GraphError`` names a repeated pair).
  Self-loops are accepted and ignored (with non-negative costs they never shorten a path).
* Heuristic: ``h = 0`` by default (the search is then an incremental backward Dijkstra). With
  ``coords_m`` (n, 2) and ``min_cost_per_m > 0``,
  ``h(a, b) = min_cost_per_m * |coords_m[a] - coords_m[b]|`` (shrunk by a factor ``1 - 1e-9`` to
  absorb rounding). It is admissible and consistent -- as D* Lite requires, including the
  triangle inequality that makes ``k_m`` work -- PROVIDED every finite edge cost is at least
  ``min_cost_per_m`` times the straight-line length of the edge. The caller guarantees this
  (e.g. ``min_cost_per_m`` = the least energy per metre over all headings and winds); it is
  also checked on every cost given, and a violating edge raises ``GraphError`` naming it.

Complexity
----------
Memory O(V + E). One ``compute()`` expands every vertex at most twice (once underconsistent,
once overconsistent; Koenig & Likhachev), each expansion costing O(in-degree) plus
O(out-degree) per predecessor ``rhs`` recompute and O(log |heap|) per queue operation, so a
from-scratch search is Dijkstra/A*-like, O((V + E) log V). A repair expands only the vertices
whose cost-to-goal changes and whose key is below the start's -- twice where it rose, once where
it fell (on random graphs the measured repair count equals 2 * #increased + #decreased). How many
those are depends on *where* the changes are, not on how many: the backward tree is rooted at
the goal, so a change near the vehicle (a leaf) touches almost nothing, while a change near the
goal can alter the cost-to-goal of most of the graph. ``expansions_last`` / ``expansions_total`` count the
vertex expansions (over- and underconsistent; lazy key refreshes are not counted).

When to use
-----------
A fixed goal, a vehicle advancing toward it, and costs that change in a part of the graph
between re-plans (e.g. a wind update touching some edges). Measured on 2,000-node random
geometric graphs (tests/core/test_dstar_lite.py), repair vs from-scratch expansions after
changing 1% of the edges by +-30%: ~0.5% when the changed edges surround the vehicle, ~10-25%
for a gust cell at a random place, ~40% (single rounds 10%-100%) when the 1% is scattered
uniformly. If most edge costs change at once (a global wind shift), a fresh search (or
:func:`dijkstra_to_goal`) costs about the same or less, because a repair of a region whose costs
rose expands its vertices twice.

The module is pure: numpy and heapq (plus :mod:`agent.core.errors`), no I/O, clocks or logging.
"""

from __future__ import annotations

import heapq
import math
import operator
from typing import Any

import numpy as np
import numpy.typing as npt

from agent.core.errors import GraphError

_INF = math.inf
# h is shrunk by this factor so that an edge cost equal to min_cost_per_m * length up to rounding
# still dominates h with a margin; edges are rejected below (1 - _CONSISTENCY_RTOL) of the bound.
_H_SHRINK = 1.0 - 1e-9
_CONSISTENCY_RTOL = 1e-12


# --------------------------------------------------------------------------------------------
# validation helpers
# --------------------------------------------------------------------------------------------

def _node_index(name: str, value: Any, n_nodes: int) -> int:
    if isinstance(value, (bool, np.bool_)):
        raise GraphError(f"{name} must be an integer node id, got {value!r}")
    try:
        i = operator.index(value)
    except TypeError:
        raise GraphError(f"{name} must be an integer node id, got {value!r}") from None
    if not 0 <= i < n_nodes:
        raise GraphError(f"{name}={i} is out of range [0, {n_nodes})")
    return i


def _int_edge_array(name: str, a: npt.ArrayLike, n_nodes: int, n_edges: int | None) -> np.ndarray:
    arr = np.asarray(a)
    if arr.ndim != 1:
        raise GraphError(f"{name} must be a 1-D array of node ids, got shape {arr.shape}")
    if arr.size == 0:
        arr = arr.astype(np.int64)
    if arr.dtype.kind not in "iu":
        raise GraphError(f"{name} must hold integers, got dtype {arr.dtype}")
    if n_edges is not None and arr.shape[0] != n_edges:
        raise GraphError(f"{name} has {arr.shape[0]} entries, expected {n_edges} (one per edge)")
    arr = arr.astype(np.int64)
    bad = np.flatnonzero((arr < 0) | (arr >= n_nodes))
    if bad.size:
        e = int(bad[0])
        raise GraphError(f"{name}[{e}] = {int(arr[e])} is out of range [0, {n_nodes}) (edge {e})")
    return arr


def _cost_array(a: npt.ArrayLike, n_edges: int, name: str = "cost") -> np.ndarray:
    try:
        arr = np.array(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise GraphError(f"{name} must be an array of floats: {exc}") from None
    if arr.shape != (n_edges,):
        raise GraphError(f"{name} must have shape ({n_edges},) (one per edge), got {arr.shape}")
    nan = np.flatnonzero(np.isnan(arr))
    if nan.size:
        raise GraphError(f"{name} of edge {int(nan[0])} is NaN")
    neg = np.flatnonzero(arr < 0)
    if neg.size:
        e = int(neg[0])
        raise GraphError(f"{name} of edge {e} is negative ({arr[e]!r}); costs must be >= 0 or inf")
    return arr


def _validate_graph(n_nodes: Any, src: npt.ArrayLike, dst: npt.ArrayLike, cost: npt.ArrayLike
                    ) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    if isinstance(n_nodes, (bool, np.bool_)):
        raise GraphError(f"n_nodes must be a positive integer, got {n_nodes!r}")
    try:
        n = operator.index(n_nodes)
    except TypeError:
        raise GraphError(f"n_nodes must be a positive integer, got {n_nodes!r}") from None
    if n < 1:
        raise GraphError(f"n_nodes must be >= 1, got {n}")
    s = _int_edge_array("src", src, n, None)
    d = _int_edge_array("dst", dst, n, s.shape[0])
    c = _cost_array(cost, s.shape[0])
    return n, s, d, c


def _find_zero_cycle(n: int, src: np.ndarray, dst: np.ndarray, cost: np.ndarray) -> list[int] | None:
    """Edge ids of one cycle made only of zero-cost edges (self-loops ignored), or None."""
    ids = np.flatnonzero((cost == 0.0) & (src != dst))
    if ids.size == 0:
        return None
    indeg = np.bincount(dst[ids], minlength=n)
    out: dict[int, list[int]] = {}
    for e in ids.tolist():
        out.setdefault(int(src[e]), []).append(e)
    nodes = set(src[ids].tolist()) | set(dst[ids].tolist())
    stack = [u for u in nodes if indeg[u] == 0]
    removed = set()
    while stack:
        u = stack.pop()
        removed.add(u)
        for e in out.get(u, ()):
            v = int(dst[e])
            indeg[v] -= 1
            if indeg[v] == 0:
                stack.append(v)
    left = nodes - removed
    if not left:
        return None
    # Every remaining vertex has a zero-cost in-edge from another remaining vertex: walk them
    # backward until a vertex repeats, which closes a cycle.
    inn: dict[int, int] = {}
    for e in ids.tolist():
        u, v = int(src[e]), int(dst[e])
        if u in left and v in left:
            inn.setdefault(v, e)
    x = min(left)
    order: list[int] = []
    pos: dict[int, int] = {}
    while x not in pos:
        pos[x] = len(order)
        e = inn[x]
        order.append(e)
        x = int(src[e])
    cyc = order[pos[x]:]
    cyc.reverse()
    return cyc


def _zero_cycle_error(cyc: list[int], src: np.ndarray, dst: np.ndarray) -> GraphError:
    nodes = [int(src[e]) for e in cyc] + [int(dst[cyc[-1]])]
    shown = " -> ".join(map(str, nodes[:12])) + (" -> ..." if len(nodes) > 12 else "")
    return GraphError(
        f"zero-cost cycle through edge {cyc[0]} (nodes {shown}): D* Lite needs every cycle to "
        "have positive cost (vertices on a zero-cost cycle keep stale costs after an increase)")


# --------------------------------------------------------------------------------------------
# reference oracle
# --------------------------------------------------------------------------------------------

def dijkstra_to_goal(n_nodes: int, src: np.ndarray, dst: np.ndarray, cost: np.ndarray,
                     goal: int) -> np.ndarray:
    """Plain backward Dijkstra (heapq): cost-to-``goal`` of every node, ``inf`` if unreachable.

    Same validation as :class:`DStarLite` except that parallel edges and zero-cost cycles are
    allowed (the minimum is taken naturally).
    """
    n, s, d, c = _validate_graph(n_nodes, src, dst, cost)
    goal = _node_index("goal", goal, n)
    pred: list[list[tuple[int, float]]] = [[] for _ in range(n)]
    for u, v, w in zip(s.tolist(), d.tolist(), c.tolist()):
        if w < _INF and u != v:
            pred[v].append((u, w))
    dist = [_INF] * n
    dist[goal] = 0.0
    done = [False] * n
    heap = [(0.0, goal)]
    while heap:
        du, u = heapq.heappop(heap)
        if done[u]:
            continue
        done[u] = True
        for p, w in pred[u]:
            nd = w + du
            if nd < dist[p]:
                dist[p] = nd
                heapq.heappush(heap, (nd, p))
    return np.array(dist, dtype=np.float64)


# --------------------------------------------------------------------------------------------
# D* Lite
# --------------------------------------------------------------------------------------------

class DStarLite:
    """Incremental backward shortest-path search (D* Lite, optimized version) on edge arrays.

    Parameters
    ----------
    n_nodes, src, dst, cost
        Directed graph: edge ``e`` goes ``src[e] -> dst[e]`` with cost ``cost[e]`` (``>= 0``,
        ``inf`` = currently unusable). The arrays are copied.
    start, goal
        Vehicle position (moves with :meth:`move_start`) and the fixed goal.
    coords_m, min_cost_per_m
        Optional heuristic ``h(a, b) = min_cost_per_m * |coords_m[a] - coords_m[b]|``; the
        caller guarantees ``cost[e] >= min_cost_per_m * length(e)`` for every finite cost (it is
        checked). ``min_cost_per_m = 0`` (default) means ``h = 0``.

    Typical use::

        ds = DStarLite(n, src, dst, cost, start, goal)
        ds.compute(); e = ds.next_edge()
        ...  # vehicle flies e, wind changes
        ds.move_start(int(dst[e])); ds.update_costs(new_cost); ds.compute(); e = ds.next_edge()

    Queries (:meth:`cost_to_goal`, :meth:`path`, :meth:`next_edge`, :meth:`is_exact`) call
    :meth:`compute` first if a move or a cost change is still pending.
    """

    expansions_last: int
    expansions_total: int

    def __init__(self, n_nodes: int, src: np.ndarray, dst: np.ndarray, cost: np.ndarray,
                 start: int, goal: int, *, coords_m: np.ndarray | None = None,
                 min_cost_per_m: float = 0.0):
        n, s, d, c = _validate_graph(n_nodes, src, dst, cost)
        self._n = n
        self._E = int(s.shape[0])
        self._start = _node_index("start", start, n)
        self._goal = _node_index("goal", goal, n)

        # heuristic
        try:
            m = float(min_cost_per_m)
        except (TypeError, ValueError):
            raise GraphError(f"min_cost_per_m must be a float, got {min_cost_per_m!r}") from None
        if not (math.isfinite(m) and m >= 0.0):
            raise GraphError(f"min_cost_per_m must be finite and >= 0, got {min_cost_per_m!r}")
        self._elen = None
        self._xs: list[float] = []
        self._ys: list[float] = []
        if coords_m is not None:
            xy = np.array(coords_m, dtype=np.float64)
            if xy.shape != (n, 2):
                raise GraphError(f"coords_m must have shape ({n}, 2), got {xy.shape}")
            bad = np.flatnonzero(~np.isfinite(xy).all(axis=1))
            if bad.size:
                raise GraphError(f"coords_m of node {int(bad[0])} is not finite")
            if m > 0.0:
                self._elen = np.hypot(xy[d, 0] - xy[s, 0], xy[d, 1] - xy[s, 1])
                self._xs = xy[:, 0].tolist()
                self._ys = xy[:, 1].tolist()
        elif m > 0.0:
            raise GraphError("min_cost_per_m > 0 needs coords_m (the heuristic is "
                             "min_cost_per_m * straight-line distance)")
        self._min_cost_per_m = m
        self._hs = m * _H_SHRINK if self._elen is not None else 0.0
        self._check_heuristic(c, np.arange(self._E))

        # one edge per ordered pair
        if self._E:
            pair = s * n + d
            order = np.argsort(pair, kind="stable")
            dup = np.flatnonzero(pair[order][1:] == pair[order][:-1])
            if dup.size:
                e1, e2 = int(order[dup[0]]), int(order[dup[0] + 1])
                raise GraphError(
                    f"parallel edges {e1} and {e2} both go {int(s[e1])} -> {int(d[e1])}; give at "
                    "most one edge per (src, dst) pair (keep the cheapest)")
        cyc = _find_zero_cycle(n, s, d, c)
        if cyc is not None:
            raise _zero_cycle_error(cyc, s, d)

        # CSR adjacency (self-loops left out), then per-node Python lists for the hot loops
        keep = np.flatnonzero(s != d)
        out_eid = keep[np.argsort(s[keep], kind="stable")]
        in_eid = keep[np.argsort(d[keep], kind="stable")]
        self.out_ptr = np.concatenate(([0], np.cumsum(np.bincount(s[keep], minlength=n))))
        self.in_ptr = np.concatenate(([0], np.cumsum(np.bincount(d[keep], minlength=n))))
        self.out_eid = out_eid
        self.in_eid = in_eid
        op, ip = self.out_ptr.tolist(), self.in_ptr.tolist()
        oe, ie = out_eid.tolist(), in_eid.tolist()
        self._out = [oe[op[u]:op[u + 1]] for u in range(n)]
        self._in = [ie[ip[u]:ip[u + 1]] for u in range(n)]
        self._src_np, self._dst_np = s, d
        self._src = s.tolist()
        self._dst = d.tolist()
        self._cost_np = c
        self._c = c.tolist()
        self._n_zero = int(np.count_nonzero(c[keep] == 0.0))

        # Initialize() (Fig. 4 lines 02'-06')
        self._g = [_INF] * n
        self._rhs = [_INF] * n
        self._rhs[self._goal] = 0.0
        self._heap: list[tuple[float, float, int]] = []
        self._inq = [False] * n
        self._qk1 = [0.0] * n
        self._qk2 = [0.0] * n
        self._km = 0.0
        self._last = self._start
        self._sx, self._sy = self._coords(self._start)
        self._set_key(self._goal, self._h(self._goal), 0.0)
        self._pending = True
        self.expansions_last = 0
        self.expansions_total = 0

    # ---------------------------------------------------------------- read-only properties
    @property
    def n_nodes(self) -> int:
        return self._n

    @property
    def n_edges(self) -> int:
        return self._E

    @property
    def start(self) -> int:
        return self._start

    @property
    def goal(self) -> int:
        return self._goal

    @property
    def km(self) -> float:
        """The key modifier k_m (sum of h(s_last, s_start) over the moves applied so far)."""
        return self._km

    @property
    def cost(self) -> np.ndarray:
        """Copy of the current edge-cost vector."""
        return self._cost_np.copy()

    # ---------------------------------------------------------------- internals
    def _coords(self, u: int) -> tuple[float, float]:
        return (self._xs[u], self._ys[u]) if self._hs > 0.0 else (0.0, 0.0)

    def _h(self, u: int) -> float:
        """h(s_start, u)."""
        if self._hs == 0.0:
            return 0.0
        return self._hs * math.hypot(self._xs[u] - self._sx, self._ys[u] - self._sy)

    def _check_heuristic(self, cost: np.ndarray, idx: np.ndarray,
                         edge_ids: np.ndarray | None = None) -> None:
        """Reject ``cost[idx]`` (costs of edges ``edge_ids``, default ``idx``) below the bound."""
        if self._elen is None or idx.size == 0:
            return
        edges = idx if edge_ids is None else edge_ids
        bound = self._min_cost_per_m * self._elen[edges]
        bad = np.flatnonzero(cost[idx] < bound * (1.0 - _CONSISTENCY_RTOL))
        if bad.size:
            i = int(bad[0])
            e = int(edges[i])
            raise GraphError(
                f"cost of edge {e} ({float(cost[idx[i]])!r}) is below min_cost_per_m * length "
                f"= {self._min_cost_per_m!r} * {float(self._elen[e])!r}; the heuristic would be "
                "inconsistent (lower min_cost_per_m)")

    def _set_key(self, u: int, k1: float, k2: float) -> None:
        """U.Insert / U.Update: record the key and push an entry (old entries go stale)."""
        if self._inq[u] and self._qk1[u] == k1 and self._qk2[u] == k2:
            return
        self._inq[u] = True
        self._qk1[u] = k1
        self._qk2[u] = k2
        heapq.heappush(self._heap, (k1, k2, u))

    def _top(self) -> tuple[float, float, int]:
        """U.Top / U.TopKey, dropping stale entries; (inf, inf, -1) if U is empty."""
        heap, inq, qk1, qk2 = self._heap, self._inq, self._qk1, self._qk2
        while heap:
            k1, k2, u = heap[0]
            if inq[u] and qk1[u] == k1 and qk2[u] == k2:
                return heap[0]
            heapq.heappop(heap)
        return (_INF, _INF, -1)

    def _update_vertex(self, u: int) -> None:
        g_u, r_u = self._g[u], self._rhs[u]
        if g_u != r_u:
            mn = g_u if g_u < r_u else r_u
            self._set_key(u, mn + self._h(u) + self._km, mn)
        elif self._inq[u]:
            self._inq[u] = False          # U.Remove (lazy)

    def _best_succ(self, u: int) -> tuple[float, int]:
        """min_{e out of u} c(e) + g(dst(e)) and the first edge attaining it (-1 if none finite)."""
        c, g, dst = self._c, self._g, self._dst
        best, best_e = _INF, -1
        for e in self._out[u]:
            v = c[e] + g[dst[e]]
            if v < best:
                best, best_e = v, e
        return best, best_e

    def _sync_km(self) -> None:
        """Fig. 4 main loop: k_m += h(s_last, s_start); s_last = s_start."""
        if self._start != self._last:
            if self._hs > 0.0:
                lx, ly = self._xs[self._last], self._ys[self._last]
                self._sx, self._sy = self._xs[self._start], self._ys[self._start]
                self._km += self._hs * math.hypot(self._sx - lx, self._sy - ly)
            self._last = self._start
        self._maybe_compact()

    def _maybe_compact(self) -> None:
        heap = self._heap
        if len(heap) > 4 * self._n + 1024:
            inq, qk1, qk2 = self._inq, self._qk1, self._qk2
            self._heap = [(qk1[u], qk2[u], u) for u in range(self._n) if inq[u]]
            heapq.heapify(self._heap)

    def _apply_edge_change(self, e: int, c_new: float) -> None:
        """Fig. 4 main loop, the changed-edge update, for one edge whose cost becomes ``c_new``."""
        c_old = self._c[e]
        self._c[e] = c_new
        self._cost_np[e] = c_new
        u, v = self._src[e], self._dst[e]
        if u == v:
            return                        # self-loops are not part of the search graph
        self._n_zero += (c_new == 0.0) - (c_old == 0.0)
        if u != self._goal:
            if c_old > c_new:
                cand = c_new + self._g[v]
                if cand < self._rhs[u]:
                    self._rhs[u] = cand
            elif self._rhs[u] == c_old + self._g[v]:
                self._rhs[u] = self._best_succ(u)[0]
        self._update_vertex(u)

    def _ensure(self) -> None:
        if self._pending:
            self.compute()

    # ---------------------------------------------------------------- public API
    def compute(self) -> None:
        """ComputeShortestPath (Fig. 4 lines 10'-28')."""
        self._sync_km()
        g, rhs, c, src = self._g, self._rhs, self._c, self._src
        inn, goal, start, inq = self._in, self._goal, self._start, self._inq
        update_vertex, best_succ, top = self._update_vertex, self._best_succ, self._top
        h_start = self._h(start)
        expansions = 0
        while True:
            k1, k2, u = top()
            if u < 0:
                break
            r_s, g_s = rhs[start], g[start]
            mn = g_s if g_s < r_s else r_s
            ks1 = mn + h_start + self._km
            if self._n_zero == 0:
                # Fig. 4 line 10': U.TopKey() < key(s_start) OR rhs(s_start) > g(s_start)
                if not (k1 < ks1 or (k1 == ks1 and k2 < mn) or r_s > g_s):
                    break
            elif not (k1 < ks1 or (k1 == ks1 and k2 <= mn)):
                # zero-cost edges present: U.TopKey() <= key(s_start), see module docstring
                break
            g_u, r_u = g[u], rhs[u]
            m_u = g_u if g_u < r_u else r_u
            n1, n2 = m_u + self._h(u) + self._km, m_u
            if k1 < n1 or (k1 == n1 and k2 < n2):
                self._set_key(u, n1, n2)             # stale key: U.Update(u, k_new)
                continue
            expansions += 1
            if g_u > r_u:                           # overconsistent
                g[u] = r_u
                inq[u] = False                       # U.Remove(u)
                heapq.heappop(self._heap)              # (the valid top entry of u)
                for e in inn[u]:
                    s = src[e]
                    if s != goal:
                        cand = c[e] + r_u
                        if cand < rhs[s]:
                            rhs[s] = cand
                            update_vertex(s)
            else:                                    # underconsistent
                g_old = g_u
                g[u] = _INF
                for e in inn[u]:
                    s = src[e]
                    if s != goal and rhs[s] == c[e] + g_old:
                        rhs[s] = best_succ(s)[0]
                        update_vertex(s)
                update_vertex(u)
        self.expansions_last = expansions
        self.expansions_total += expansions
        self._pending = False

    def move_start(self, s: int) -> None:
        """The vehicle is now at ``s`` (any node; normally the head of the edge just flown).

        ``k_m`` grows by ``h(s_last, s)`` when the queue is next touched (as in Fig. 4's main loop)."""
        s = _node_index("s", s, self._n)
        if s != self._start:
            self._start = s
            self._pending = True

    def update_costs(self, new_cost: np.ndarray) -> int:
        """Take a full new cost vector; apply every edge whose cost differs (exact ``!=``, so
        ``inf -> inf`` is no change) and return how many did. Call :meth:`compute` afterwards.

        The vector is validated as a whole first; on error nothing is changed."""
        new = _cost_array(new_cost, self._E, "new_cost")
        changed = np.flatnonzero(new != self._cost_np)
        if changed.size == 0:
            return 0
        self._check_heuristic(new, changed)
        newly_zero = (new[changed] == 0.0) & (self._src_np[changed] != self._dst_np[changed])
        if newly_zero.any():
            cyc = _find_zero_cycle(self._n, self._src_np, self._dst_np, new)
            if cyc is not None:
                raise _zero_cycle_error(cyc, self._src_np, self._dst_np)
        self._sync_km()
        vals = new[changed].tolist()
        for e, c_new in zip(changed.tolist(), vals):
            self._apply_edge_change(e, c_new)
        self._pending = True
        return int(changed.size)

    def set_edge_cost(self, edge_id: int, c: float) -> None:
        """Change one edge's cost (no-op if equal). Call :meth:`compute` afterwards."""
        e = _node_index("edge_id", edge_id, self._E) if self._E else None
        if e is None:
            raise GraphError(f"edge_id={edge_id!r} is out of range: the graph has no edges")
        try:
            c_new = float(c)
        except (TypeError, ValueError):
            raise GraphError(f"new cost of edge {e} must be a float, got {c!r}") from None
        if math.isnan(c_new):
            raise GraphError(f"new cost of edge {e} is NaN")
        if c_new < 0.0:
            raise GraphError(f"new cost of edge {e} is negative ({c!r}); costs must be >= 0 or inf")
        arr = np.array([c_new])
        if c_new == self._c[e]:
            return
        self._check_heuristic(arr, np.array([0]), edge_ids=np.array([e]))
        if c_new == 0.0 and self._src[e] != self._dst[e]:
            probe = self._cost_np.copy()
            probe[e] = c_new
            cyc = _find_zero_cycle(self._n, self._src_np, self._dst_np, probe)
            if cyc is not None:
                raise _zero_cycle_error(cyc, self._src_np, self._dst_np)
        self._sync_km()
        self._apply_edge_change(e, c_new)
        self._pending = True

    def cost_to_goal(self, s: int) -> float:
        """Cost-to-goal of ``s``: exact for the current start (``rhs(start)``) and for every node
        on :meth:`path`; for other nodes the current estimate ``g(s)`` (see :meth:`is_exact`)."""
        s = _node_index("s", s, self._n)
        self._ensure()
        return self._rhs[s] if s == self._start else self._g[s]

    def is_exact(self, s: int) -> bool:
        """True when :meth:`cost_to_goal` of ``s`` is guaranteed exact: ``s`` is the start, or
        the queue is empty, or ``s`` is locally consistent with a key below the queue's top key."""
        s = _node_index("s", s, self._n)
        self._ensure()
        if s == self._start:
            return True
        g_s = self._g[s]
        if g_s != self._rhs[s]:
            return False
        k1, k2, u = self._top()
        if u < 0:
            return True
        ks1 = g_s + self._h(s) + self._km
        return ks1 < k1 or (ks1 == k1 and g_s < k2)

    def path(self, max_len: int | None = None) -> list[int]:
        """Nodes from the current start to the goal, each step to ``argmin_{s'} c(s,s') + g(s')``
        (ties: lowest edge id); ``[goal]`` at the goal, ``[]`` if the goal is unreachable.
        ``max_len`` (>= 1) truncates the list to its first ``max_len`` nodes."""
        if max_len is not None:
            if isinstance(max_len, (bool, np.bool_)):
                raise GraphError(f"max_len must be a positive integer or None, got {max_len!r}")
            max_len = operator.index(max_len)
            if max_len < 1:
                raise GraphError(f"max_len must be >= 1 or None, got {max_len}")
        self._ensure()
        s, goal = self._start, self._goal
        if s != goal and self._rhs[s] == _INF:
            return []
        out = [s]
        seen = {s}
        limit = self._n if max_len is None else min(max_len, self._n)
        while s != goal and len(out) < limit:
            best, e = self._best_succ(s)
            if e < 0:
                raise RuntimeError(f"D* Lite invariant violated: node {s} on the path has no "
                                   "finite successor")
            s = self._dst[e]
            if s in seen:
                raise RuntimeError(f"D* Lite invariant violated: path revisits node {s}")
            seen.add(s)
            out.append(s)
        return out

    def next_edge(self) -> int | None:
        """Edge id of the first step of :meth:`path`; None at the goal or if unreachable."""
        self._ensure()
        s = self._start
        if s == self._goal or self._rhs[s] == _INF:
            return None
        return self._best_succ(s)[1]


__all__ = ["DStarLite", "dijkstra_to_goal"]
