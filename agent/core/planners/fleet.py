"""One fleet decision step: one graph update, then every UAV's decision (paper: decoupled per-UAV routing).

Multi-UAV coordination is through the shared truck and common safe-return constraints only (paper,
"Task Allocation and EWR Routing"), so the step is a loop over UAVs on a shared
:class:`StepContext` whose per-payload edge update and return searches are computed once
(:func:`fleet_step`, any planners). :class:`FleetEWR` is the same step for EWR in one compiled call,
with its planner state in arrays; the two decide identically (tests/core/test_fleet_kernel.py).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np
import numpy.typing as npt

from agent.core.graph import CompiledGraph, EdgeWind, require_return_reachable
from agent.core.params import PHASES, ModelParams
from agent.core.step import Decision, ReturnWindows, StepContext, UavObservation
from agent.core.errors import InputError, ScenarioError

if TYPE_CHECKING:
    from agent.core.planners.base import Planner


def check_assignment(graph: CompiledGraph, assignment: Sequence[Sequence[int]], launch_node: int) -> None:
    """An assignment must give at least one UAV a customer, and every customer must have a way home."""
    if not assignment or not any(len(a) for a in assignment):
        raise ScenarioError("empty assignment: no UAV has a customer to deliver")
    require_return_reachable(graph, [launch_node], what="launch node")
    for uav, custs in enumerate(assignment):
        for c in custs:
            if not (0 <= c < graph.n_nodes):
                raise ScenarioError(f"uav {uav}: customer node {c} is not in the graph")
        require_return_reachable(graph, list(custs), what=f"uav {uav} customer")


def fleet_step(graph: CompiledGraph, params: ModelParams, t_s: float, wind: EdgeWind, windows: ReturnWindows,
               planners: dict[int, Planner], observations: list[UavObservation]) -> dict[int, Decision]:
    """Every UAV decides once on a shared step context; returns decisions keyed by uav id."""
    for obs in observations:
        obs.validate(graph.n_nodes)
    ctx = fleet_context(graph, params, t_s, wind, windows, observations)
    return {obs.uav_id: planners[obs.uav_id].decide(ctx, obs) for obs in observations}


def fleet_context(graph: CompiledGraph, params: ModelParams, t_s: float, wind: EdgeWind, windows: ReturnWindows,
                  observations: list[UavObservation], backend: str = "kernel") -> StepContext:
    """The shared step context of a fleet: return searches bounded by the largest E_rem (plus E_max, so
    clipped margins are unchanged) and stopped once every UAV's node, out-neighbours and goal are
    settled (every E_ret a decision reads; tests/core/test_kernels.py holds it equal to the reference).
    A negative E_rem counts as 0: the UAV still gets its cheapest return path, not "no return path"."""
    nodes = [o.node for o in observations]
    goals = [o.goal for o in observations if o.goal is not None]  # EWR's lookahead reads E_ret(goal)
    focus = np.concatenate([np.asarray(nodes + goals, dtype=np.int64)] +
                           [graph.dst[graph.out_ptr[v]:graph.out_ptr[v + 1]].astype(np.int64) for v in nodes])
    limit = max(0.0, max((o.energy_rem_wh for o in observations), default=0.0)) + params.uav.battery_capacity_wh
    return StepContext(graph, params, t_s, wind, windows, backend=backend, energy_limit_wh=limit, focus_nodes=focus)


def local_edge_wind(graph: CompiledGraph, mean_ne_m_s: npt.ArrayLike, eps_m_s: float, tau_s: float,
                    uav_ne_m: Sequence[float] | np.ndarray, prev_mean_ne_m_s: npt.ArrayLike | None = None,
                    eps_per_km_m_s: float = 0.6, tau_per_km_s: float = 30.0,
                    structure: Any = None, variability_m_s: float = math.nan, track_km: float = 0.0,
                    spread_m_s: float = math.nan) -> EdgeWind:
    """Per-edge wind from one UAV's own estimate: the mean everywhere, eps_W and tau_e growing with the
    distance of each edge's midpoint from the UAV (the single-agent case of the fleet wind map).

    The claim is structured: the estimator's own error (radius ``eps_m_s``) is one vector shared by
    every edge (``EdgeWind.eps_shared_m_s``), and each edge adds its own deviation: ``eps_per_km_m_s``
    per km (linear), or, with ``structure`` (an :class:`agent.core.wind.StructureFunction`), the
    calibrated sublinear structure function of distance plus the age term for the time to get there; the shared
    part is then the estimator's eps_W, the UAV's measured ``variability_m_s`` (NaN: eps_W stands in for it)
    and the structure function at ``track_km``, how far from the UAV its mean was measured, in quadrature; each
    edge's own part adds the turbulence left in that edge's mean from the measured ``spread_m_s``."""
    mid = 0.5 * (graph.ne_m[graph.src] + graph.ne_m[graph.dst])
    d_km = np.hypot(mid[:, 0] - float(uav_ne_m[0]), mid[:, 1] - float(uav_ne_m[1])) / 1000.0
    mean = np.broadcast_to(np.asarray(mean_ne_m_s, dtype=float), (graph.n_edges, 2)).copy()
    prev = mean.copy() if prev_mean_ne_m_s is None else \
        np.broadcast_to(np.asarray(prev_mean_ne_m_s, dtype=float), (graph.n_edges, 2)).copy()
    eps0 = float(eps_m_s)
    if structure is None:
        shared, own = eps0, eps_per_km_m_s * d_km
    else:  # the estimator's eps and the measured variability are one shared error; distance and age per edge
        speed = np.hypot(mean[:, 0], mean[:, 1])
        shared = structure.shared_radius_m_s(eps0, variability_m_s, track_km, float(speed[0]) if speed.size else 0.0)
        span = graph.ne_m[graph.dst] - graph.ne_m[graph.src]           # the edge's straight length, m
        turb = structure.edge_turbulence_m_s(spread_m_s, np.hypot(span[:, 0], span[:, 1]))
        own = structure.radius_m_s(d_km, shared, speed, turb)
    shared = shared if math.isfinite(shared) and shared >= 0 else 0.0
    return EdgeWind(mean, shared + own, tau_s + tau_per_km_s * d_km, prev, eps_shared_m_s=shared)


class FleetEWR:
    """EWR for every UAV of a fleet on one graph, one compiled call per step (:mod:`agent.core.planners.fleet_kernel`).

    Decides exactly as one :class:`agent.core.planners.ewr.EWRPlanner` per UAV on :func:`fleet_context`
    (``tests/core/test_fleet_kernel.py`` holds decisions, reasons, margins and certificates equal),
    without the per-UAV Python work: planner state (the leg's visited waypoints, each UAV's return
    certificate) lives in arrays updated in place, and the step's edge states and return plans are
    written into buffers preallocated per graph. It is also a :class:`agent.core.planners.base.Planner`
    (``decide(ctx, obs)`` decides one UAV on the context's wind, windows and energy limit).

    Not thread-safe: one instance per planning thread. A slot per UAV id is kept for the instance's
    life (a fleet has a bounded set of ids).
    """

    name = "EWR"
    # planner state, (re)allocated by _alloc_slots: one row per UAV slot
    _visited: np.ndarray
    _cert_len: np.ndarray
    _cert_nodes: np.ndarray
    _cert_bounds: np.ndarray
    _cert_tail: np.ndarray

    def __init__(self, graph: CompiledGraph, params: ModelParams, max_uavs: int = 16):
        from agent.core.planners import fleet_kernel as fk  # numba: imported on first use, not with the package
        from agent.core import kernels as kn

        self._fk, self._kn = fk, kn
        self.graph, self.params = graph, params
        n, e, nt = graph.n_nodes, graph.n_edges, int(graph.targets.size)
        ka = graph.kernel_arrays()
        self._g = (ka["out_ptr"], ka["dst"], ka["rev_ptr"], ka["rev_src"], ka["rev_eid"], ka["targets"],
                   np.ascontiguousarray(graph.length_m, dtype=float), np.ascontiguousarray(graph.unit_ne, dtype=float))
        self._prm = kn.param_vector(params)
        self._rho = {p: params.margin.rho_phase(p) for p in PHASES}
        self._e_max = params.uav.battery_capacity_wh
        self._coef_arrays: dict[tuple, np.ndarray] = {}
        self._n_edges, self._t_shape = e, graph.targets.shape
        self._max_deg = int(np.max(np.diff(graph.out_ptr))) if n else 0
        self._ws = fk.empty_like_graph(n, e, nt)
        self._bufs: dict[int, tuple] = {}
        self._n_pay = self._n_obs_cap = 0
        self._slots: dict[int, int] = {}
        self._alloc_slots(max(1, int(max_uavs)))
        self.last_margins: dict[int, np.ndarray] = {}

    def _coef(self, payload_kg: float) -> tuple:
        """One ``pay_coef`` row: the power-model constants of eq. (edge_energy) and the hover power."""
        return self._kn.pay_coef_row(self.params, payload_kg)

    # ---------------------------------------------------------------- buffers and planner state
    def _alloc_slots(self, cap: int) -> None:
        """Per-UAV planner state for ``cap`` UAVs, keeping what the smaller arrays held."""
        n = self.graph.n_nodes
        new = {"_visited": np.zeros((cap, n), np.bool_), "_cert_len": np.zeros(cap, np.int64),
               "_cert_nodes": np.zeros((cap, n), np.int64), "_cert_bounds": np.zeros((cap, n)),
               "_cert_tail": np.zeros(cap)}
        for name, arr in new.items():
            old = getattr(self, name, None)
            if old is not None:
                arr[:old.shape[0]] = old
            setattr(self, name, arr)

    def _slot(self, uav_id: int) -> int:
        s = self._slots.get(uav_id)
        if s is None:
            s = len(self._slots)
            if s >= self._visited.shape[0]:
                self._alloc_slots(2 * self._visited.shape[0])
                if self._n_pay:
                    self._grow(self._n_pay, self._n_obs_cap)
            self._slots[uav_id] = s
        return s

    def _alloc_payloads(self, n_pay: int) -> None:
        kn = self._kn
        n, e, nt = self.graph.n_nodes, self.graph.n_edges, int(self.graph.targets.size)
        self._st_f = np.empty((n_pay, kn.N_FIELDS, e))
        self._st_ok = np.empty((n_pay, e), np.bool_)
        self._rp_f = np.empty((n_pay, 2, 4, n))
        self._rp_i = np.empty((n_pay, 2, 3, n), np.int64)
        self._rp_have = np.zeros((n_pay, 2), np.bool_)
        self._off = np.empty((n_pay, 2, max(nt, 1)))
        self._n_pay = n_pay

    def _alloc_obs(self, n_obs: int) -> None:
        fk, n, d = self._fk, self.graph.n_nodes, max(self._max_deg, 1)
        self._res_i = np.empty((n_obs, fk.N_XI), np.int64)
        self._res_f = np.empty((n_obs, 3))  # the bound named in the reason, dE_W and L_E of the edge
        self._res_path = np.empty((n_obs, n + 1), np.int64)
        self._res_margin = np.empty((n_obs, d))
        self._res_fb = np.empty((n_obs, d), np.bool_)
        self._n_obs_cap = n_obs

    def start_leg(self, uav_id: int) -> None:
        """A new leg: forget the visited waypoints (the certificate survives, as in EWRPlanner)."""
        s = self._slot(uav_id)  # first: a new slot may reallocate the arrays
        self._visited[s] = False

    def reset(self, uav_id: int) -> None:
        """Forget the UAV's return certificate."""
        s = self._slot(uav_id)
        self._cert_len[s] = 0

    def workspace_nbytes(self) -> int:
        """Bytes of the step buffers and planner state (besides the compiled graph itself)."""
        arrs = [v for v in vars(self).values() if isinstance(v, np.ndarray)] + list(self._ws.values())
        return int(sum(a.nbytes for a in arrs))

    def certificate(self, uav_id: int) -> tuple[list[int], list[float], float] | None:
        """The UAV's certified return path, its robust edge bounds and tail energy (None if none)."""
        s = self._slots.get(uav_id)
        if s is None or self._cert_len[s] == 0:
            return None
        k = int(self._cert_len[s])
        return (self._cert_nodes[s, :k].tolist(), self._cert_bounds[s, :k - 1].tolist(), float(self._cert_tail[s]))

    # ---------------------------------------------------------------- the step
    def decide(self, ctx: StepContext, obs: UavObservation) -> Decision:
        """Planner interface: one UAV on the context's wind, windows, time and energy limit."""
        return self.step(ctx.t_s, ctx.wind, ctx.windows, [obs], energy_limit_wh=ctx.energy_limit_wh)[0]

    def step(self, t_s: float, wind: EdgeWind, windows: ReturnWindows, observations: list[UavObservation],
             energy_limit_wh: float | None = None) -> list[Decision]:
        """Every UAV decides once; decisions in observation order.

        ``energy_limit_wh`` bounds the return searches (default: the fleet's largest E_rem plus E_max,
        as :func:`fleet_context`)."""
        fk, g = self._fk, self.graph
        n_obs = len(observations)
        rows: list[float | None] = []   # r is None only for a phase that validate() rejects
        pays: dict[float, int] = {}
        rho, slots = self._rho, self._slots
        e_top = 0.0
        any_goal = False
        for o in observations:
            pk = o.payload_kg
            key = float(pk) if pk == pk and abs(pk) != math.inf else 0.0
            p = pays.get(key)
            if p is None:
                p = pays[key] = len(pays)
            r = rho.get(o.phase)
            if r is None:
                o.validate(g.n_nodes)
            s = slots.get(o.uav_id)
            if s is None:
                s = self._slot(o.uav_id)
            e = o.energy_rem_wh
            if e > e_top:
                e_top = e
            goal = o.goal
            if goal is None:
                goal = -1
            else:
                any_goal = True
                if goal < 0:  # -1 means "no goal" to the kernel: a negative goal is an input error
                    o.validate(g.n_nodes)
            rows += (s, o.node, goal, p, e, o.soc_error_wh, r, pk, o.t_s)   # one flat list: a third cheaper
        if any_goal and 0.0 not in pays:
            pays[0.0] = len(pays)   # the return from a customer is priced after the drop (empty UAV)
        p0 = pays.get(0.0, -1)
        n_pay = len(pays)
        if n_obs == 0:
            return []
        if n_pay > self._n_pay or n_obs > self._n_obs_cap:
            self._grow(n_pay, n_obs)
        pkey = tuple(pays)
        pay_coef = self._coef_arrays.get(pkey)
        if pay_coef is None:
            if len(self._coef_arrays) > 64:  # payloads that vary continuously: keep the cache bounded
                self._coef_arrays.clear()
            pay_coef = self._coef_arrays[pkey] = np.array([self._coef(k) for k in pkey], dtype=float).reshape(
                n_pay, self._kn.N_COEF)
        if energy_limit_wh is None:
            energy_limit_wh = e_top + self._e_max
        w, ne = wind, self._n_edges
        try:
            wm, we, wt, wp = _f64(w.mean_ne_m_s), _f64(w.eps_m_s), _f64(w.tau_s), _f64(w.prev_mean_ne_m_s)
            shapes_ok = wm.shape == (ne, 2) and wp.shape == (ne, 2) and we.shape == (ne,) and wt.shape == (ne,)
        except (TypeError, ValueError):
            shapes_ok = False
        if not shapes_ok:
            w.validate(ne)  # raises, naming the field
        lo, hi = windows.open_from_s, windows.open_until_s
        if lo.shape != self._t_shape or hi.shape != self._t_shape:
            raise InputError("return windows must have one entry per return target")
        bufs = self._bufs[n_pay]
        edges_done = ne >= self._kn.PARALLEL_MIN_EDGES
        if edges_done:  # large graphs: the threaded edge update first, then the rest in one call
            st_f, st_ok = self._st_f[:n_pay], self._st_ok[:n_pay]
            if self._kn.edges_parallel(self._g[6], self._g[7], wm, we, wt, wp, self._prm, pay_coef, self._ws["geo"],
                                       st_f, st_ok) > 0:
                self._explain(fk.BAD_WIND, -1, wind, observations)
        try:
            obs_rows = np.array(rows, dtype=float).reshape(n_obs, fk.N_OBS)  # a field that is a sequence: caught
        except (TypeError, ValueError):
            for o in observations:
                o.validate(g.n_nodes)
            raise InputError("observations: a field is not a number") from None
        status = fk.fleet_step_kernel(*self._g, wm, we, wt, wp, pay_coef, _f64(lo), _f64(hi), obs_rows, float(t_s),
                                      float(energy_limit_wh), edges_done, p0, float(getattr(w, "eps_shared_m_s", 0.0)),
                                      *bufs)
        if status != fk.OK:
            self._explain(status, int(self._ws["err"][0]), wind, observations)
        return self._decisions(observations)

    def _grow(self, n_pay: int, n_obs: int) -> None:
        if n_pay > self._n_pay:
            self._alloc_payloads(n_pay)
        if n_obs > self._n_obs_cap:
            self._alloc_obs(max(n_obs, 2 * self._n_obs_cap))
        ws = self._ws
        self._bufs = {k: (self._prm, ws["geo"], self._visited, self._cert_len, self._cert_nodes, self._cert_bounds,
                          self._cert_tail, self._st_f[:k], self._st_ok[:k], self._rp_f[:k], self._rp_i[:k],
                          self._rp_have[:k], self._off[:k], self._res_i, self._res_f, self._res_path,
                          self._res_margin, self._res_fb, ws["marks"], ws["h_f"], ws["h_i"], ws["src_buf"],
                          ws["sd_buf"], ws["hk"], ws["hn"], ws["err"])
                      for k in range(1, self._n_pay + 1)}

    def _explain(self, status: int, where: int, wind: EdgeWind, observations: list[UavObservation]) -> None:
        if status == self._fk.BAD_WIND:
            wind.validate(self.graph.n_edges)  # raises, naming the field and edge
            raise InputError("edge wind: an edge is not finite or has a negative eps_W / tau_e")
        o = observations[where]
        o.validate(self.graph.n_nodes)
        raise InputError(f"uav {o.uav_id}: observation {where} is invalid")

    def _decisions(self, observations: list[UavObservation]) -> list[Decision]:
        fk = self._fk
        n = len(observations)
        res = self._res_i[:n].tolist()
        resf = self._res_f[:n].tolist()
        out = []
        paths, last = self._res_path, self.last_margins
        margins = self._res_margin[:n].copy()  # one copy per step; each UAV's margins are a row of it
        for i, o in enumerate(observations):
            edge, target, plen, n_ok, why, n_m = res[i]
            bound, de, le = resf[i]
            if edge < 0:
                de = le = None
            if n_m >= 0:
                last[o.uav_id] = margins[i, :n_m]
            path = tuple(paths[i, :plen].tolist())
            if why == 0:  # fk.WHY_ADMISSIBLE
                out.append(_decision(edge, False, None, path, "admissible", n_ok, de, le))
                continue
            base = "returning" if o.goal is None else "no admissible edge"
            if why == fk.WHY_AT_TARGET:
                reason = "at return target"
            elif why == fk.WHY_AT_CERT_TARGET:
                reason = "at certified return target"
            elif why == fk.WHY_CERT:
                reason = f"{base}; following the return certificate (bound {bound:.2f} Wh)"
            elif why == fk.WHY_HOLD:
                reason = f"{base}; holding return target {target} (bound {bound:.2f} Wh)"
            elif why == fk.WHY_BOUND:
                reason = f"{base}; return bound {bound:.2f} Wh"
            elif why == fk.WHY_LAND:
                reason = f"{base}; landing here"
            else:
                reason = f"{base}; no return path"
            out.append(_decision(None if edge < 0 else edge, True, None if target < 0 else target, path, reason, -1,
                                 de, le))
        return out


_new_object, _set_attr = object.__new__, object.__setattr__


def _decision(edge: int | None, returning: bool, target: int | None, path: tuple[int, ...], reason: str,
              admissible: int, de_w_wh: float | None, l_e_wh_per_m_s: float | None) -> Decision:
    """``Decision(...)`` without the frozen dataclass's per-field ``object.__setattr__`` (a third of the cost);
    equal, hashable and printed as the dataclass's own (tests/agent/core/planners/test_fleet_kernel.py)."""
    d = _new_object(Decision)
    _set_attr(d, "__dict__", {"edge": edge, "returning": returning, "target": target, "path": path, "reason": reason,
                              "admissible": admissible, "de_w_wh": de_w_wh, "l_e_wh_per_m_s": l_e_wh_per_m_s})
    return d


def _f64(a: Any) -> np.ndarray:
    return a if (type(a) is np.ndarray and a.dtype == np.float64 and a.flags.c_contiguous) \
        else np.ascontiguousarray(a, dtype=np.float64)
