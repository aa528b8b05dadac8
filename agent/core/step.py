"""One decision step of the fleet: observations in, shared per-step quantities cached.

:class:`StepContext` holds the energy graph, the per-edge wind estimate at decision time t, and
caches everything that every UAV of the fleet shares in that step: the per-payload edge update
(:func:`agent.core.graph.update_edges`), the reverse multi-source return search (E_ret) and the
cost-to-go searches toward each goal. Planners read it; it is rebuilt every step.

Return targets: the depot (always open) and the truck's rendezvous stops, each open during
[arrive_s, depart_s]. Reaching a stop early costs hover energy until it opens; a conservative
(shared) offset of hover power times the wait from *now* is used in the multi-source search, and
the chosen stop's deadline is checked along the actual path; if it would be missed, the
depot-only search is used instead.

The EWR quantities (eqs. 4-12) and the paper's M_min summand are computed here so every method is
measured by the same formula on the same estimate (:meth:`StepContext.margin_terms`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from agent.core.energy import adaptive_margin_wh, hover_bound_w
from agent.core.graph import (NO_PRED, CompiledGraph, EdgeState, EdgeWind, cost_to_goal, follow, next_edges,
                              return_search, tree_accumulate, update_edges, update_edges_kernel)
from agent.core.params import PHASES, ModelParams
from agent.core.errors import InputError

if TYPE_CHECKING:
    from agent.core.scenario import Scenario

_NO_STOPS = np.empty(0, dtype=np.int64)


@dataclasses.dataclass(frozen=True)
class ReturnWindows:
    """Time windows of ``graph.targets`` (same order): a target is open during [open_from_s, open_until_s]."""

    open_from_s: np.ndarray
    open_until_s: np.ndarray

    @classmethod
    def depot_only(cls, n_targets: int) -> "ReturnWindows":
        lo = np.full(n_targets, math.inf)
        hi = np.full(n_targets, -math.inf)
        lo[0], hi[0] = -math.inf, math.inf
        return cls(lo, hi)


@dataclasses.dataclass(frozen=True)
class UavObservation:
    """What one UAV's planner knows at a decision: its waypoint, phase, payload and estimated energy."""

    uav_id: int
    t_s: float
    node: int
    goal: int | None          # the customer while outbound; None once the UAV is returning
    phase: str
    payload_kg: float
    energy_rem_wh: float      # E_rem from the SOC estimate
    soc_error_wh: float       # dE_soc, bound of the SOC estimate error in Wh

    def validate(self, n_nodes: int) -> None:
        for name in ("node", "goal"):
            v = getattr(self, name)
            if v is not None and not isinstance(v, (int, np.integer)):
                raise InputError(f"uav {self.uav_id}: {name} {v!r} is not an integer node id")
        if not (0 <= self.node < n_nodes):
            raise InputError(f"uav {self.uav_id}: node {self.node} is not in the graph (0..{n_nodes - 1})")
        if self.goal is not None and not (0 <= self.goal < n_nodes):
            raise InputError(f"uav {self.uav_id}: goal {self.goal} is not in the graph")
        if self.phase not in PHASES:
            raise InputError(f"uav {self.uav_id}: unknown phase {self.phase!r}")
        for name in ("t_s", "energy_rem_wh", "soc_error_wh", "payload_kg"):
            if not math.isfinite(getattr(self, name)):
                raise InputError(f"uav {self.uav_id}: {name} is {getattr(self, name)!r}, not a finite number")


@dataclasses.dataclass(frozen=True)
class Decision:
    """Planner output: fly ``edge`` next (toward ``goal`` or, if ``returning``, toward ``target``)."""

    edge: int | None              # next edge id; None when there is nothing to fly (at target / stuck)
    returning: bool               # True: the UAV is (now) heading back to a return target
    target: int | None            # return target node when returning
    path: tuple[int, ...]         # planned node path from the current node
    reason: str = ""
    admissible: int = -1          # number of admissible out-edges (EWR), -1 if not counted
    de_w_wh: float | None = None  # EWR: dE_W(t, e) of ``edge`` (worst case over its eps_W disk), the paper's term
    l_e_wh_per_m_s: float | None = None  # EWR: L_E = dE_W / eps_W, the bound's slope (0 at eps_W = 0)


def with_wind_terms(d: "Decision", de_w_wh: np.ndarray, eps_m_s: np.ndarray) -> "Decision":
    """``d`` with the paper's dE_W and L_E of its edge filled in (unchanged when it flies no edge)."""
    if d.edge is None:
        return d
    de = float(de_w_wh[d.edge])
    eps = float(eps_m_s[d.edge])
    return dataclasses.replace(d, de_w_wh=de, l_e_wh_per_m_s=de / eps if eps > 0.0 else 0.0)


@dataclasses.dataclass
class ReturnPlan:
    """Result of one multi-source return search, with per-node sums along each node's return path."""

    e_ret_wh: np.ndarray       # (n,) min return energy per node (inf where none)
    next_hop: np.ndarray       # (n,) next node toward the target (virtual node / NO_PRED at a target)
    target: np.ndarray         # (n,) target node each node returns to (itself at a root)
    t_ret_s: np.ndarray        # (n,) duration of the return path (with the durations given)
    sigma_ret_wh: np.ndarray   # (n,) sum of sigma_E along the return path (fully correlated wind error)
    # (n,) the search's E_ret, the sum of per-edge bounds along the path plus the target offset, where
    # e_ret_wh is the structured (shared-error) bound of the same path (robust plans with eps_shared > 0)
    e_sum_wh: np.ndarray | None = None

    def path(self, v: int, n_nodes: int) -> list[int]:
        return follow(self.next_hop, v, n_nodes)


class StepContext:
    """Shared, cached per-step quantities for every UAV deciding at time ``t_s``."""

    def __init__(self, graph: CompiledGraph, params: ModelParams, t_s: float, wind: EdgeWind,
                 windows: ReturnWindows, validate: bool = True, backend: str = "kernel",
                 energy_limit_wh: float = math.inf, focus_nodes: npt.ArrayLike | None = None) -> None:
        """``backend``: "kernel" (compiled, the default) or "reference" (numpy + scipy), equal by test.

        ``energy_limit_wh``: return searches stop beyond this energy, and a node whose E_ret exceeds it
        has no return path (both backends); pass the fleet's largest E_rem plus E_max: a node farther
        than E_rem from every target fails the decision rule anyway and margins below -E_max are clipped,
        so forward decisions and metrics are unchanged; a UAV whose own return needs more than that
        (E_max beyond its battery) is treated as having none: it lands where it is.
        ``focus_nodes``: with the kernel backend, return searches stop once these nodes (the UAVs'
        nodes and their out-neighbours) are settled; E_ret is then exact for them and for every node
        on their return paths, and unknown (inf) elsewhere.
        """
        self._stops = (np.unique(np.asarray(focus_nodes, dtype=np.int64)) if focus_nodes is not None
                       else _NO_STOPS)
        self._offsets: dict = {}
        if backend not in ("kernel", "reference"):
            raise ValueError(f"backend must be 'kernel' or 'reference', not {backend!r}")
        self.backend = backend
        self.energy_limit_wh = float(energy_limit_wh)
        if validate:
            wind.validate(graph.n_edges)
            if windows.open_from_s.shape != graph.targets.shape:
                raise InputError("return windows must have one entry per return target")
        self.graph = graph
        self.params = params
        self.floor_wh = params.floor_wh   # E_res plus the E_rem reading's resolution
        self.t_s = float(t_s)
        self.wind = wind
        self.windows = windows
        self._states: dict[float, EdgeState] = {}
        self._returns: dict[tuple, ReturnPlan] = {}
        self._ctg: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}
        self._heap_arrays: tuple[np.ndarray, np.ndarray] | None = None
        # per distinct target node, its latest window end (a truck may come back to a stop)
        nodes, inv, dup = _target_groups(graph)
        self._target_sorted = nodes
        if dup:
            until = np.full(nodes.size, -math.inf)
            np.maximum.at(until, inv, windows.open_until_s)
            self._until_sorted = until
        else:
            self._until_sorted = windows.open_until_s[np.argsort(graph.targets, kind="stable")]

    # ---------------------------------------------------------------- per-payload edge quantities
    def state(self, payload_kg: float) -> EdgeState:
        key = float(payload_kg)
        st = self._states.get(key)
        if st is None:
            if self.backend == "kernel":
                st = update_edges_kernel(self.graph, self.wind, self.params, key)
            else:
                st = update_edges(self.graph, self.wind, self.params, key, validate=False)
            self._states[key] = st
        return st

    # ---------------------------------------------------------------- return search (E_ret)
    def target_offsets_wh(self, payload_kg: float, depot_only: bool = False) -> np.ndarray:
        key = (float(payload_kg), depot_only)
        off = self._offsets.get(key)
        if off is None:
            off = self._offsets[key] = self._target_offsets(payload_kg, depot_only)
        return off

    def _target_offsets(self, payload_kg: float, depot_only: bool) -> np.ndarray:
        if depot_only:
            off = np.full(self.graph.targets.size, math.inf)
            off[0] = 0.0
            return off
        wait_s = np.maximum(self.windows.open_from_s - self.t_s, 0.0)
        off = (self.hover_bound_w(payload_kg, self.graph.targets) / 3600.0) * wait_s
        off[self.windows.open_until_s < self.t_s] = math.inf
        nodes, inv, dup = _target_groups(self.graph)
        if dup:
            # a stop listed more than once: every open entry of it costs the longest wait among them, so
            # E_ret never assumes a shorter hover than the window its deadline is checked against (the latest)
            fin = np.isfinite(off)
            top = np.full(nodes.size, -math.inf)
            np.maximum.at(top, inv[fin], off[fin])
            off[fin] = top[inv[fin]]
        return off

    def return_plan(self, key: str, weights: np.ndarray, duration_s: np.ndarray, payload_kg: float,
                    depot_only: bool = False, sigma_wh: np.ndarray | None = None) -> ReturnPlan:
        """Cached multi-source return search on ``weights`` (``key`` names the weight vector)."""
        ck = (key, float(payload_kg), depot_only)
        cached = self._returns.get(ck)
        if cached is not None:
            return cached
        g = self.graph
        off = self.target_offsets_wh(payload_kg, depot_only)
        sig = np.zeros(g.n_edges) if sigma_wh is None else sigma_wh
        if self.backend == "kernel":
            rp, edge_of = self._kernel_return_plan(weights, duration_s, sig, off)
        else:
            dist, hop = return_search(g, weights, off)
            if math.isfinite(self.energy_limit_wh):
                # the energy limit as the kernel's search applies it: a node whose E_ret exceeds it is
                # unreachable (no node on a within-limit return path is beyond it)
                far = dist > self.energy_limit_wh
                dist = np.where(far, math.inf, dist)
                hop = np.where(far, NO_PRED, hop)
            edge_of = next_edges(g, hop)
            sums, root = tree_accumulate(hop, edge_of, np.stack([duration_s, sig], axis=1))
            rp = ReturnPlan(dist, hop, root, sums[:, 0], sums[:, 1])
        if key == "robust":
            self._structured(rp, edge_of, weights, payload_kg)
        self._returns[ck] = rp
        return rp

    def _kernel_return_plan(self, weights: np.ndarray, duration_s: np.ndarray, sig: np.ndarray, offsets: np.ndarray
                            ) -> tuple[ReturnPlan, np.ndarray]:
        from agent.core.kernels import reverse_search

        g = self.graph
        ka = g.kernel_arrays()
        n = g.n_nodes
        fin = np.isfinite(offsets)
        sources = ka["targets"][fin]
        dist, t_ret, s_ret = np.empty(n), np.empty(n), np.empty(n)
        hop, nedge, root = np.empty(n, np.int64), np.empty(n, np.int64), np.empty(n, np.int64)
        settled = np.empty(n, np.bool_)
        hk, hn = self._heap()
        reverse_search(ka["rev_ptr"], ka["rev_src"], ka["rev_eid"], np.ascontiguousarray(weights, dtype=float),
                       sources, np.ascontiguousarray(offsets[fin], dtype=float),
                       np.ascontiguousarray(duration_s, dtype=float), np.ascontiguousarray(sig, dtype=float),
                       self.energy_limit_wh, self._stops, dist, hop, nedge, root, t_ret, s_ret, settled, hk, hn)
        # NO_PRED convention of the reference at roots and unreachable nodes; root = self where unreachable
        hop = np.where(hop < 0, NO_PRED, hop)
        root = np.where(root < 0, np.arange(n), root)
        return ReturnPlan(dist, hop, root, t_ret, s_ret), nedge

    def _structured(self, rp: ReturnPlan, edge_of: np.ndarray, weights: np.ndarray, payload_kg: float) -> None:
        """Tighten a robust plan's E_ret to the shared-error bound of each node's return path, in place
        (:func:`agent.core.kernels.structured_return_bound`; the fleet kernel calls the same function)."""
        from agent.core.graph import pay_coef_array
        from agent.core.kernels import structured_return_bound

        g, w = self.graph, self.wind
        if not float(w.eps_shared_m_s) > 0.0:
            return                      # no structure: E_ret is the per-edge sum (e_sum_wh None means that)
        rp.e_sum_wh = np.empty_like(rp.e_ret_wh)
        structured_return_bound(rp.e_ret_wh, np.ascontiguousarray(rp.next_hop, dtype=np.int64),
                                np.ascontiguousarray(edge_of, dtype=np.int64),
                                np.ascontiguousarray(weights, dtype=float), np.ascontiguousarray(g.length_m, dtype=float),
                                np.ascontiguousarray(g.unit_ne, dtype=float),
                                np.ascontiguousarray(w.mean_ne_m_s, dtype=float),
                                np.ascontiguousarray(w.eps_m_s, dtype=float), float(w.eps_shared_m_s),
                                pay_coef_array(self.params, payload_kg), 0, float(self.params.uav.airspeed_m_s),
                                rp.e_sum_wh, np.zeros(0, dtype=np.bool_))  # every node (no focus)

    def kernel_workspace(self) -> dict:
        """Preallocated search arrays for :func:`agent.core.kernels.ewr_choose` (reused by every UAV)."""
        ws = self.graph._ewr_workspace
        n = self.graph.n_nodes
        if ws is None:
            hk, hn = (np.empty(self.graph.n_edges + n + 1), np.empty(self.graph.n_edges + n + 1, np.int64))
            ws = {"search": (np.empty(n), np.empty(n, np.int64), np.empty(n, np.int64), np.empty(n, np.int64),
                             np.empty(n), np.empty(n), np.empty(n, np.bool_), hk, hn),
                  "zeros": np.zeros(self.graph.n_edges),
                  "margin": np.empty(int(np.max(np.diff(self.graph.out_ptr))) if n else 0),
                  "fallback": np.empty(int(np.max(np.diff(self.graph.out_ptr))) if n else 0, np.bool_),
                  "blocked": np.zeros(n, np.bool_)}
            self.graph._ewr_workspace = ws
        return ws

    def _heap(self) -> tuple[np.ndarray, np.ndarray]:
        if self._heap_arrays is None:
            size = self.graph.n_edges + self.graph.n_nodes + self.graph.targets.size + 1
            self._heap_arrays = (np.empty(size), np.empty(size, np.int64))
        return self._heap_arrays

    def _deadline_ok(self, rp: ReturnPlan, u: np.ndarray, t_at_u_s: np.ndarray) -> np.ndarray:
        """The target each node returns to is still open (its latest window) when the UAV gets there."""
        pos = np.searchsorted(self._target_sorted, rp.target[u])
        pos = np.minimum(pos, self._target_sorted.size - 1)
        is_t = self._target_sorted[pos] == rp.target[u]
        until = np.where(is_t, self._until_sorted[pos], -math.inf)
        return is_t & (t_at_u_s + rp.t_ret_s[u] <= until)

    def return_energies(self, key: str, weights: np.ndarray, duration_s: np.ndarray, payload_kg: float,
                        u: np.ndarray, t_at_u_s: np.ndarray | float, sigma_wh: np.ndarray | None = None
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Vectorized E_ret(u) honouring deadlines (else the depot): (e_ret, sigma_ret, used_depot_only)."""
        u = np.asarray(u, dtype=np.int64)
        t_at_u_s = np.broadcast_to(np.asarray(t_at_u_s, dtype=float), u.shape)
        rp = self.return_plan(key, weights, duration_s, payload_kg, sigma_wh=sigma_wh)
        ok = np.isfinite(rp.e_ret_wh[u]) & self._deadline_ok(rp, u, t_at_u_s)
        e_ret = np.where(ok, rp.e_ret_wh[u], math.inf)
        sig = np.where(ok, rp.sigma_ret_wh[u], 0.0)
        if not ok.all():
            dp = self.return_plan(key, weights, duration_s, payload_kg, depot_only=True, sigma_wh=sigma_wh)
            e_ret = np.where(ok, e_ret, dp.e_ret_wh[u])
            sig = np.where(ok, sig, dp.sigma_ret_wh[u])
        return e_ret, sig, ~ok

    def return_energy(self, key: str, weights: np.ndarray, duration_s: np.ndarray, payload_kg: float,
                      u: int, t_at_u_s: float, sigma_wh: np.ndarray | None = None) -> tuple[float, list[int]]:
        """E_ret(u) and its path, honouring the chosen truck stop's deadline (else the depot)."""
        e, _, depot = self.return_energies(key, weights, duration_s, payload_kg, np.array([u]), t_at_u_s,
                                           sigma_wh=sigma_wh)
        self.last_return_depot_only = bool(depot[0])
        if not math.isfinite(e[0]):
            return math.inf, [u]
        rp = self.return_plan(key, weights, duration_s, payload_kg, depot_only=bool(depot[0]), sigma_wh=sigma_wh)
        return float(e[0]), rp.path(u, self.graph.n_nodes)

    def target_available(self, v: int) -> bool:
        """v is the depot or a truck stop whose window has not closed yet (landing there is possible)."""
        k = np.flatnonzero(self.graph.targets == v)
        return bool(k.size) and bool(np.any(self.windows.open_until_s[k] >= self.t_s))

    # ---------------------------------------------------------------- cost-to-go toward a goal
    def cost_to_go(self, key: str, weights: np.ndarray, goal: int, payload_kg: float = 0.0
                   ) -> tuple[np.ndarray, np.ndarray]:
        ck = (key, goal, float(payload_kg))
        r = self._ctg.get(ck)
        if r is None:
            r = self._ctg[ck] = cost_to_goal(self.graph, weights, goal)
        return r

    # ---------------------------------------------------------------- EWR quantities and M_min
    def robust_weights(self, payload_kg: float) -> np.ndarray:
        st = self.state(payload_kg)
        return st.robust_energy_wh

    def return_payload_kg(self, payload_kg: float, at_customer: bool = False) -> float:
        """The payload a return is priced at: after the drop at the customer none, else the current one
        (an abort carries its parcel home)."""
        return 0.0 if at_customer else float(payload_kg)

    def hover_bound_w(self, payload_kg: float, nodes: npt.ArrayLike) -> np.ndarray:
        """Hover power bound at ``nodes`` over the eps disks of their in-edges (wind-dependent hover)."""
        nodes = np.ascontiguousarray(np.atleast_1d(nodes), dtype=np.int64)
        if self.backend == "kernel":
            from agent.core.graph import pay_coef_array
            from agent.core.kernels import hover_bounds

            ka = self.graph.kernel_arrays()
            out = np.empty(nodes.size)
            hover_bounds(nodes, ka["rev_ptr"], ka["rev_eid"], np.ascontiguousarray(self.wind.mean_ne_m_s, dtype=float),
                         np.ascontiguousarray(self.wind.eps_m_s, dtype=float), pay_coef_array(self.params, payload_kg),
                         0, out)
            return out
        return hover_bound_w(self.graph, self.wind, self.params, payload_kg, nodes)

    def drop_wh(self, payload_kg: float, goal: int) -> float:
        """Energy bound of the parcel-release hover at the customer (wind-dependent hover power)."""
        return float(self.hover_bound_w(payload_kg, [goal])[0]) * self.params.uav.delivery_hover_s / 3600.0

    def depot_return(self, obs: UavObservation, u: int) -> tuple[float, list[int]]:
        """The robust return from u to the depot alone (no truck stop), and its path."""
        pay = self.return_payload_kg(obs.payload_kg)
        st = self.state(pay)
        rp = self.return_plan("robust", st.robust_energy_wh, st.duration_max_s, pay, depot_only=True,
                              sigma_wh=st.sigma_e_wh)
        e = float(rp.e_ret_wh[u])
        return (e, rp.path(u, self.graph.n_nodes)) if math.isfinite(e) else (math.inf, [u])

    def robust_return(self, obs: UavObservation, u: int, t_at_u_s: float) -> tuple[float, list[int]]:
        """EWR's E_ret(u) with robust weights E + dE_W, and its path."""
        pay = self.return_payload_kg(obs.payload_kg)
        st = self.state(pay)
        return self.return_energy("robust", st.robust_energy_wh, st.duration_max_s, pay, u, t_at_u_s,
                                  sigma_wh=st.sigma_e_wh)

    def e_safe_wh(self, obs: UavObservation, sigma_e_wh: np.ndarray) -> np.ndarray:
        m = self.params.margin
        return adaptive_margin_wh(self.floor_wh, sigma_e_wh, obs.soc_error_wh,
                                  m.rho_phase(obs.phase), m.alpha_w, m.alpha_b, m.alpha_p_wh)

    def margin_terms(self, obs: UavObservation, edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """E_rem - E_t(e) - E_ret(u) - E_safe(t,e) - dE_W(t,e) for each candidate edge e = (v, u).

        E_ret(u) is the minimum return energy from u with robust edge weights E + dE_W (the certified
        bound under any wind in the eps balls) and the current payload, to a return target whose
        window the UAV can make at its slowest certified ground speed. sigma_E(t, e) is the edge's
        (paper), or with ``sigma_includes_return`` the edge's plus its return path's, taken as fully
        correlated. The same expression is the paper's M_min summand.
        Returns (margins, depot_only flags).
        """
        edges = np.atleast_1d(np.asarray(edges, dtype=np.int64))
        st = self.state(obs.payload_kg)
        u = self.graph.dst[edges].astype(np.int64)
        drop_s = self.params.uav.delivery_hover_s
        at_customer = (u == obs.goal) if obs.goal is not None else np.zeros(u.shape, bool)
        drop_wh = self.drop_wh(obs.payload_kg, obs.goal) if obs.goal is not None and at_customer.any() else 0.0
        e_ret = np.empty(u.shape)
        sig_ret = np.empty(u.shape)
        depot = np.zeros(u.shape, bool)
        for at_c in (False, True):  # the return from the customer is priced after the drop (post-drop payload)
            sel = at_customer == at_c
            if not sel.any():
                continue
            pay = self.return_payload_kg(obs.payload_kg, at_customer=at_c)
            sr = self.state(pay)
            t_u = self.t_s + st.duration_max_s[edges[sel]] + (drop_s if at_c else 0.0)
            e_ret[sel], sig_ret[sel], depot[sel] = self.return_energies(
                "robust", sr.robust_energy_wh, sr.duration_max_s, pay, u[sel], t_u, sigma_wh=sr.sigma_e_wh)
        sig = st.sigma_e_wh[edges] + (sig_ret if self.params.margin.sigma_includes_return else 0.0)
        e_safe = self.e_safe_wh(obs, sig)
        with np.errstate(invalid="ignore"):
            m = (obs.energy_rem_wh - st.energy_wh[edges] - e_ret - e_safe - st.de_w_wh[edges]
                 - np.where(at_customer, drop_wh, 0.0))
        return np.where(np.isnan(m), -math.inf, m), depot


def _target_groups(graph: CompiledGraph) -> tuple[np.ndarray, np.ndarray, bool]:
    """(distinct target nodes sorted, index of each target entry among them, whether any node repeats); cached."""
    g = graph._target_groups
    if g is None:
        nodes, inv = np.unique(graph.targets, return_inverse=True)
        g = graph._target_groups = (nodes, inv.astype(np.int64), bool(nodes.size < graph.targets.size))
    return g


def graph_and_windows(scenario: Scenario) -> tuple[CompiledGraph, ReturnWindows]:
    """Compile a :class:`agent.core.scenario.Scenario` and its return-target windows (depot first)."""
    from agent.core.graph import compile_graph

    g = compile_graph(scenario.ne_m, scenario.edge_src, scenario.edge_dst, scenario.return_targets)
    lo = np.concatenate([[-math.inf], np.asarray(scenario.truck_arrive_s, float)])
    hi = np.concatenate([[math.inf], np.asarray(scenario.truck_depart_s, float)])
    return g, ReturnWindows(lo, hi)
