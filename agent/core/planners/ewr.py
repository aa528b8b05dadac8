"""EWR and the six baselines of the paper (section "Baseline Methods"), behind one interface.

Every planner is ``decide(ctx: StepContext, obs: UavObservation) -> Decision``: at a waypoint, the
next edge toward the goal (the assigned customer), or a return toward a return target (truck stop
or depot). A planner keeps per-UAV state between steps (static plans, D* Lite search trees, EWR's
return certificate); :meth:`Planner.start_leg` resets it at the start of a leg.

EWR (paper, "Task Allocation and EWR Routing"): from waypoint v, an edge e = (v, u) is admissible iff
it passes the robust reachability filter (eq. wind_feasibility) and

    E_rem - E_t(e) - E_ret(u) - E_safe(t, e) - dE_W(t, e) >= 0

with E_ret(u) the minimum *robust* return energy (edge weights E + dE_W, one reverse multi-source
search per step). Among admissible edges it takes argmin c_t(e) + h(u), h the cost-to-go toward the
customer on c_t = E + lambda U; with none admissible it returns (safe abort). While returning it
follows the cheapest robust return path if that is still certified (bound <= E_rem - E_res), and
otherwise the certificate stored at its last decision, whose bound was certified then. Hence if the
true energy of every edge lies within E + dE_W of the estimates, no EWR decision leads to a state
from which return is impossible (tests/core/test_return_safety.py).
"""


from __future__ import annotations

import math

import numpy as np

from agent.core.graph import CompiledGraph, EdgeState, follow
from agent.core.step import Decision, ReturnPlan, StepContext, UavObservation, with_wind_terms


from agent.core.planners.base import Planner, _at_target  # noqa: F401


# ============================================================================================== EWR

class _Certificate:
    """A certified return path: from ``start`` along a return plan, with the robust edge bounds of its step.

    Built lazily (the path is only walked if the UAV ever has to follow it).
    """

    def __init__(self, graph: CompiledGraph, plan: ReturnPlan, start: int, edge_bounds_wh: np.ndarray,
                 offsets_wh: np.ndarray, depot_offsets_wh: np.ndarray) -> None:
        self._g, self._plan, self._start = graph, plan, start
        self._w, self._off, self._doff = edge_bounds_wh, offsets_wh, depot_offsets_wh
        self._path: list[int] | None = None

    def _materialize(self) -> None:
        g = self._g
        self.path = self._plan.path(self._start, g.n_nodes)
        self.edge_bounds_wh = [float(self._w[g.edge_id(a, b)]) for a, b in zip(self.path[:-1], self.path[1:])]
        k = np.flatnonzero(g.targets == self.path[-1])
        tail = float(np.min(self._off[k])) if k.size else math.inf
        if not math.isfinite(tail) and k.size:
            tail = float(np.min(self._doff[k]))
        self.tail_wh = tail
        self._path = self.path

    def remaining(self, v: int) -> tuple[list[int], float] | None:
        if self._path is None:
            self._materialize()
        if v not in self.path:
            return None
        i = self.path.index(v)
        total = 0.0
        for b in self.edge_bounds_wh[i:]:  # left to right, as the compiled fleet step adds (not sum(): 3.12+ compensates)
            total += b
        return self.path[i:], float(total + self.tail_wh)


class EWRPlanner:
    """Energy-Aware Wind-Resilient Routing (the paper's method)."""

    name = "EWR"

    def __init__(self) -> None:
        self._cert: dict[int, _Certificate] = {}
        self._visited: dict[int, set[int]] = {}
        self.last_margins: dict[int, np.ndarray] = {}

    def start_leg(self, uav_id: int) -> None:
        # the certificate survives a leg change: it is a fact about energy, not about the goal
        self._visited.pop(uav_id, None)

    def _blocked(self, ctx: StepContext, obs: UavObservation) -> np.ndarray:
        seen = self._visited.setdefault(obs.uav_id, set())
        seen.add(obs.node)
        mask = ctx.kernel_workspace()["blocked"]
        mask[:] = False
        if ctx.params.planner.lookahead:
            mask[list(seen)] = True
        return mask

    def reset(self, uav_id: int) -> None:
        self._cert.pop(uav_id, None)

    def _certify(self, ctx: StepContext, obs: UavObservation, start: int, depot_only: bool,
                 at_customer: bool = False) -> _Certificate:
        """The return certificate from ``start`` (after the drop when ``start`` is the customer being flown to)."""
        pay = ctx.return_payload_kg(obs.payload_kg, at_customer=at_customer)
        st = ctx.state(pay)
        plan = ctx.return_plan("robust", st.robust_energy_wh, st.duration_max_s, pay,
                               depot_only=depot_only, sigma_wh=st.sigma_e_wh)
        return _Certificate(ctx.graph, plan, start, st.robust_energy_wh, ctx.target_offsets_wh(pay),
                            ctx.target_offsets_wh(pay, depot_only=True))

    def decide(self, ctx: StepContext, obs: UavObservation) -> Decision:
        st = ctx.state(obs.payload_kg)
        d = self._forward(ctx, obs, st) if obs.goal is not None else None
        if d is None:
            d = self._return(ctx, obs, st, reason="returning" if obs.goal is None else "no admissible edge")
        return with_wind_terms(d, st.de_w_wh, ctx.wind.eps_m_s)

    def _forward(self, ctx: StepContext, obs: UavObservation, st: EdgeState) -> Decision | None:
        if ctx.backend == "kernel":
            return self._forward_kernel(ctx, obs, st)
        return self._forward_reference(ctx, obs, st)

    def _forward_kernel(self, ctx: StepContext, obs: UavObservation, st: EdgeState) -> Decision | None:
        """The decision rule and the choice in one compiled call (equal to the reference by test)."""
        from agent.core.kernels import ewr_choose

        g = ctx.graph
        v, goal = obs.node, obs.goal
        assert goal is not None  # decide() calls _forward only while outbound
        if g.out_ptr[v + 1] == g.out_ptr[v]:
            return None
        rp = ctx.return_plan("robust", st.robust_energy_wh, st.duration_max_s, obs.payload_kg, sigma_wh=st.sigma_e_wh)
        ka = g.kernel_arrays()
        ws = ctx.kernel_workspace()
        m = ctx.params.margin
        u_p = ctx.params.uav
        drop_wh = ctx.drop_wh(obs.payload_kg, goal)
        g_er, g_sr, g_fb, g_plan, g_sum = self._customer_return(ctx, obs, v)
        g_deadline, g_depot = self._customer_deadline(ctx, obs)
        shared = self._shared_args(ctx, obs)
        margins = ws["margin"]
        blocked = self._blocked(ctx, obs)
        fallback = None
        for _ in range(2):
            f = fallback if fallback is not None else rp
            edge, n_ok = ewr_choose(  # type: ignore[call-arg]  # numba's Dispatcher stub hides the jitted signature
                ka["out_ptr"], ka["dst"], ka["rev_ptr"], ka["rev_src"], ka["rev_eid"],
                st.energy_wh, st.de_w_wh, st.sigma_e_wh, st.cost, st.robust_ok, st.duration_max_s,
                rp.e_ret_wh, rp.target, rp.t_ret_s, rp.sigma_ret_wh, fallback is not None, f.e_ret_wh, f.sigma_ret_wh,
                ka["targets"], ctx.windows.open_until_s, v, goal, obs.energy_rem_wh, obs.soc_error_wh,
                m.rho_phase(obs.phase), ctx.t_s, ctx.floor_wh, m.alpha_w, m.alpha_b, m.alpha_p_wh,
                u_p.delivery_hover_s, drop_wh, *ws["search"], ws["zeros"], margins, ws["fallback"],
                blocked, ctx.params.planner.lookahead, st.robust_energy_wh, m.sigma_includes_return,
                g_er, g_sr, g_fb, g_plan, *shared, g_sum, g_deadline, g_depot)
            if edge != -2:
                break
            fallback = ctx.return_plan("robust", st.robust_energy_wh, st.duration_max_s, obs.payload_kg,
                                       depot_only=True, sigma_wh=st.sigma_e_wh)
        deg = int(g.out_ptr[v + 1] - g.out_ptr[v])
        self.last_margins[obs.uav_id] = margins[:deg].copy()
        if edge < 0:
            return None
        e = int(edge)
        u = int(g.dst[e])
        self._cert[obs.uav_id] = self._certify(ctx, obs, u, bool(ws["fallback"][e - int(g.out_ptr[v])]),
                                               at_customer=u == goal)
        hhop = ws["search"][1]
        path = [v, u]
        while path[-1] != goal and hhop[path[-1]] >= 0 and len(path) <= g.n_nodes:
            path.append(int(hhop[path[-1]]))
        return Decision(edge=e, returning=False, target=None, path=tuple(path), reason="admissible",
                        admissible=int(n_ok))

    @staticmethod
    def _shared_args(ctx: StepContext, obs: UavObservation) -> tuple:
        """Inputs of the shared-error lookahead bound (:func:`agent.core.kernels.shared_route_need`)."""
        from agent.core.graph import pay_coef_array

        g, w = ctx.graph, ctx.wind
        pay0 = ctx.return_payload_kg(obs.payload_kg, at_customer=True)
        s0 = ctx.state(pay0)
        rp = ctx.return_plan("robust", s0.robust_energy_wh, s0.duration_max_s, pay0, sigma_wh=s0.sigma_e_wh)
        hop = np.ascontiguousarray(rp.next_hop, dtype=np.int64)
        coef = np.concatenate([pay_coef_array(ctx.params, obs.payload_kg), pay_coef_array(ctx.params, pay0)])
        return (float(getattr(w, "eps_shared_m_s", 0.0)), hop, s0.robust_energy_wh,
                np.ascontiguousarray(g.length_m, dtype=float), np.ascontiguousarray(g.unit_ne, dtype=float),
                np.ascontiguousarray(w.mean_ne_m_s, dtype=float), np.ascontiguousarray(w.eps_m_s, dtype=float),
                coef, ctx.params.uav.airspeed_m_s)

    @staticmethod
    def _customer_deadline(ctx: StepContext, obs: UavObservation) -> tuple[float, float]:
        """The lookahead's return from the customer: (the latest arrival at the customer for which the plan's
        target is still open when the UAV gets there after the drop and the plan's return, the depot-only
        E_ret of the customer). A truck stop whose window will have closed is no return target."""
        g, goal = ctx.graph, obs.goal
        pay = ctx.return_payload_kg(obs.payload_kg, at_customer=True)
        s0 = ctx.state(pay)
        rp = ctx.return_plan("robust", s0.robust_energy_wh, s0.duration_max_s, pay, sigma_wh=s0.sigma_e_wh)
        k = np.flatnonzero(g.targets == rp.target[goal])
        until = float(np.max(ctx.windows.open_until_s[k])) if k.size else -math.inf
        deadline = until - float(rp.t_ret_s[goal]) - ctx.params.uav.delivery_hover_s
        dp = ctx.return_plan("robust", s0.robust_energy_wh, s0.duration_max_s, pay, depot_only=True,
                             sigma_wh=s0.sigma_e_wh)
        return (deadline if math.isfinite(float(rp.e_ret_wh[goal])) else math.inf), float(dp.e_ret_wh[goal])

    @staticmethod
    def _customer_return(ctx: StepContext, obs: UavObservation, v: int) -> tuple[float, float, bool, float, float]:
        """The return from the customer after the drop (post-drop payload) for the edge v -> customer:
        (E_ret with the chosen stop's deadline honoured, its sigma sum, whether from the depot-only plan,
        the plan's E_ret of the customer for the lookahead, and its untightened per-edge sum)."""
        g, goal = ctx.graph, obs.goal
        assert goal is not None  # only asked while outbound
        pay = ctx.return_payload_kg(obs.payload_kg, at_customer=True)
        s0 = ctx.state(pay)
        rp = ctx.return_plan("robust", s0.robust_energy_wh, s0.duration_max_s, pay, sigma_wh=s0.sigma_e_wh)
        plan = float(rp.e_ret_wh[goal])
        plan_sum = float((rp.e_sum_wh if rp.e_sum_wh is not None else rp.e_ret_wh)[goal])
        lo, hi = int(g.out_ptr[v]), int(g.out_ptr[v + 1])
        j = lo + int(np.searchsorted(g.dst[lo:hi], goal))
        if j >= hi or g.dst[j] != goal:
            return math.inf, 0.0, False, plan, plan_sum
        st = ctx.state(obs.payload_kg)
        er, sr = plan, float(rp.sigma_ret_wh[goal])
        if not math.isfinite(er):
            return er, 0.0, False, plan, plan_sum
        t_u = ctx.t_s + float(st.duration_max_s[j]) + ctx.params.uav.delivery_hover_s
        k = np.flatnonzero(g.targets == rp.target[goal])
        until = float(np.max(ctx.windows.open_until_s[k])) if k.size else -math.inf
        if t_u + float(rp.t_ret_s[goal]) <= until:
            return er, sr, False, plan, plan_sum
        fb = ctx.return_plan("robust", s0.robust_energy_wh, s0.duration_max_s, pay, depot_only=True,
                             sigma_wh=s0.sigma_e_wh)
        return float(fb.e_ret_wh[goal]), float(fb.sigma_ret_wh[goal]), True, plan, plan_sum

    def _forward_reference(self, ctx: StepContext, obs: UavObservation, st: EdgeState) -> Decision | None:
        g = ctx.graph
        v, goal = obs.node, obs.goal
        assert goal is not None  # decide() calls _forward only while outbound
        out = g.out_edges(v)
        if out.size == 0:
            return None
        blocked = self._blocked(ctx, obs)
        cand = out[st.robust_ok[out] & ~blocked[g.dst[out]]]
        if cand.size == 0:
            self.last_margins[obs.uav_id] = np.array([])
            return None
        margins, depot = ctx.margin_terms(obs, cand)
        self.last_margins[obs.uav_id] = margins
        ok = margins >= 0.0
        if not np.any(ok):
            return None
        h, hop = ctx.cost_to_go("ewr_cost", st.cost, goal, obs.payload_kg)
        score = st.cost[cand] + h[g.dst[cand]]
        score = np.where(ok, score, math.inf)
        if not np.isfinite(score).any():
            return None
        i = int(np.argmin(score))
        e = int(cand[i])
        u = int(g.dst[e])
        if ctx.params.planner.lookahead and not self._goal_certifiable(ctx, obs, st, e, hop, goal):
            return None
        self._cert[obs.uav_id] = self._certify(ctx, obs, u, bool(depot[i]), at_customer=u == goal)
        path = [v] + (follow(hop, u, g.n_nodes) if u != goal else [u])
        return Decision(edge=e, returning=False, target=None, path=tuple(path), reason="admissible",
                        admissible=int(ok.sum()))

    def _goal_certifiable(self, ctx: StepContext, obs: UavObservation, st: EdgeState, e: int, hop: np.ndarray,
                          goal: int) -> bool:
        """Lookahead: robust energy of e, the route on to the customer, the drop, and the customer's E_ret."""
        g, m = ctx.graph, ctx.params.margin
        drop_wh = ctx.drop_wh(obs.payload_kg, goal)
        need = float(st.robust_energy_wh[e]) + drop_wh + ctx.floor_wh + m.alpha_b * obs.soc_error_wh \
            + m.alpha_p_wh * m.rho_phase(obs.phase)
        path = follow(hop, int(g.dst[e]), g.n_nodes)
        if path[-1] != goal:
            return False
        route = [e] + [g.edge_id(a, b) for a, b in zip(path[:-1], path[1:])]
        need += sum(float(st.robust_energy_wh[k]) for k in route[1:])
        pay = ctx.return_payload_kg(obs.payload_kg, at_customer=True)
        sr = ctx.state(pay)
        rp = ctx.return_plan("robust", sr.robust_energy_wh, sr.duration_max_s, pay, sigma_wh=sr.sigma_e_wh)
        e_ret = float(rp.e_ret_wh[goal])
        shared = float(getattr(ctx.wind, "eps_shared_m_s", 0.0))
        deadline, depot = self._customer_deadline(ctx, obs)
        dur = 0.0
        for k in route:     # as the kernel adds (left to right, then the time now)
            dur += float(st.duration_max_s[k])
        if ctx.t_s + dur > deadline:   # the plan's stop will have closed: the depot-only return, no shared alternative
            e_ret, shared = depot, 0.0
        if shared > 0.0 and math.isfinite(e_ret):
            # the same route and return under the structured claim (one shared error): the smaller sound bound
            from agent.core.energy import power_terms, shared_path_bound_wh

            rpath = rp.path(goal, g.n_nodes)
            ret = [g.edge_id(a, b) for a, b in zip(rpath[:-1], rpath[1:])]
            e_sum = float((rp.e_sum_wh if rp.e_sum_wh is not None else rp.e_ret_wh)[goal])
            tail = e_sum - sum(float(sr.robust_energy_wh[k]) for k in ret)
            wind_part = sum(float(st.robust_energy_wh[k]) for k in route) + e_ret
            alt = shared_path_bound_wh(g.length_m, g.unit_ne, ctx.wind.mean_ne_m_s, ctx.wind.eps_m_s, shared,
                                       [(route, power_terms(ctx.params, obs.payload_kg)),
                                        (ret, power_terms(ctx.params, pay))], ctx.params.uav.airspeed_m_s) + tail
            if alt < wind_part:
                fixed = drop_wh + ctx.floor_wh + m.alpha_b * obs.soc_error_wh + m.alpha_p_wh * m.rho_phase(obs.phase)
                return obs.energy_rem_wh >= fixed + alt
        return obs.energy_rem_wh >= need + e_ret

    @staticmethod
    def _divert(ctx: StepContext, hover_wh: float, budget_wh: float) -> bool:
        """The hover wait at the target does not fit: look for a certified alternative (hook of the tests)."""
        return hover_wh > budget_wh

    def _hover_fits(self, ctx: StepContext, obs: UavObservation, v: int, budget_wh: float) -> bool:
        """At the certified target ``v``: landing there means hovering until its window opens (the latest
        windows: a late truck moves it); only if that hover (wind-dependent hover power times the wait, the
        return search's target offset) fits the budget, else the return search's path is flown."""
        k = np.flatnonzero(ctx.graph.targets == v)
        off = ctx.target_offsets_wh(obs.payload_kg)[k]
        off = off[np.isfinite(off)]
        return off.size > 0 and not self._divert(ctx, float(np.min(off)), budget_wh)

    @staticmethod
    def _held_bound(ctx: StepContext, obs: UavObservation, st: EdgeState, rem: tuple[list[int], float] | None,
                    path: list[int], e_ret: float, budget: float) -> float | None:
        """Hysteresis of the return target: when the fresh return goes elsewhere than the return being flown
        (the certificate's rest ``rem``), that return's bound re-priced at this step if it is to be kept
        (:func:`agent.core.kernels.hold_return_target`), else None. The fleet kernel calls the same two functions."""
        if rem is None or len(rem[0]) < 2 or len(path) < 2 or path[-1] == rem[0][-1]:
            return None
        from agent.core.kernels import held_target_bound, hold_return_target

        ka = ctx.graph.kernel_arrays()
        nodes = np.asarray(rem[0], dtype=np.int64)
        hb = float(held_target_bound(nodes, 0, nodes.size, ka["out_ptr"], ka["dst"], st.robust_energy_wh,
                                     st.duration_max_s, ka["targets"], ctx.target_offsets_wh(obs.payload_kg),
                                     ctx.windows.open_until_s, ctx.t_s))
        return hb if hold_return_target(e_ret, hb, budget, ctx.params.planner.target_hysteresis_wh) else None

    def _return(self, ctx: StepContext, obs: UavObservation, st: EdgeState, reason: str) -> Decision:
        g = ctx.graph
        v = obs.node
        e_ret, path = ctx.robust_return(obs, v, ctx.t_s)
        budget = obs.energy_rem_wh - ctx.floor_wh - obs.soc_error_wh
        diverting = len(path) == 1 and math.isfinite(e_ret)
        if diverting:
            # v is the cheapest certified target itself (the search root): hold until its window opens and
            # land, if the hover wait (wind-dependent hover power, the wait from now) fits in the budget;
            # else divert to the depot if that return fits, else hold (nothing cheaper is certified)
            if not self._divert(ctx, e_ret, budget):
                return Decision(edge=None, returning=True, target=v, path=(v,), reason="at return target")
            e_ret, path = ctx.depot_return(obs, v)
            ctx.last_return_depot_only = True
            if not (len(path) > 1 and e_ret <= budget):
                return Decision(edge=None, returning=True, target=v, path=(v,), reason="at return target")
        cert = self._cert.get(obs.uav_id)
        rem = cert.remaining(v) if cert is not None else None
        if not diverting and rem is not None and len(rem[0]) == 1 and ctx.target_available(v) \
                and self._hover_fits(ctx, obs, v, budget):
            return Decision(edge=None, returning=True, target=v, path=(v,), reason="at certified return target")
        held = self._held_bound(ctx, obs, st, rem, path, e_ret, budget)
        use_cert = held is None and rem is not None and len(rem[0]) > 1 \
            and (not math.isfinite(e_ret) or e_ret > budget) and rem[1] < e_ret
        if held is not None and rem is not None:  # held implies rem is not None
            path = rem[0]
            why = f"{reason}; holding return target {path[-1]} (bound {held:.2f} Wh)"
        elif use_cert and rem is not None:  # use_cert implies rem is not None
            path = rem[0]
            why = f"{reason}; following the return certificate (bound {rem[1]:.2f} Wh)"
        else:
            if len(path) > 1 and math.isfinite(e_ret):
                self._cert[obs.uav_id] = self._certify(ctx, obs, v, depot_only=bool(ctx.last_return_depot_only))
            why = f"{reason}; return bound {e_ret:.2f} Wh"
        if len(path) < 2:
            if ctx.target_available(v):
                return Decision(edge=None, returning=True, target=v, path=(v,), reason=f"{reason}; landing here")
            return Decision(edge=None, returning=True, target=None, path=(v,), reason=f"{reason}; no return path")
        e = g.edge_id(path[0], path[1])
        return Decision(edge=e, returning=True, target=int(path[-1]), path=tuple(path), reason=why)


