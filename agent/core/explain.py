"""Every decision explained: its uncertainty budget term by term, which check decided, and what would flip it.

:func:`decision_terms` rebuilds, from a decision's step context, the quantities of the paper's decision rule
for the edge that decided (the chosen edge; for a refusal, the out-edge closest to being admitted):

- the reachability filter (eq. wind_feasibility): ``crosswind_excess_m_s`` = |W_perp| + eps_W - rho_perp V_A
  (> 0 refuses) and ``headway_m_s`` = V_G - eps_v (<= 0 refuses); ``disk_flyable`` false: a vertex of the
  disk's circumscribed polygon has no headway or too much crosswind, so dE_W is infinite and the edge refused
  although both excesses pass;
- the per-edge rule E_rem - E_t(e) - E_ret(u) - E_safe(t, e) - dE_W(t, e) >= 0 with E_safe = E_res +
  reading resolution + alpha_w sigma_E + alpha_b dE_soc + alpha_p rho_phase (eq. adaptive_margin), each term
  named with its value (Wh);
- EWR's lookahead (the customer itself certifiable: the robust route to it, the drop, its return): need
  against E_rem.

``check`` names what decided ("admissible", "filter", "margin", "lookahead", "returning") and
``flip_energy_wh`` the energy that would flip it for the deciding edge (the larger of the per-edge and the
lookahead deficits; the slack when admitted). The wind budget at
the UAV (the estimator's eps_W, the measured variability, the turbulence left in the window mean when the decision used
it, the shared radius) comes with the estimate record.
Pure: data in, a plain dict out (the flight log's ``decision`` events and the campaign trace keep it).
"""

from __future__ import annotations

import math
from typing import Any, Callable, Mapping

import numpy as np

from agent.core.step import Decision, StepContext, UavObservation


def _f(x: Any) -> float | None:
    x = float(x)
    return round(x, 4) if math.isfinite(x) else None


def edge_terms(ctx: StepContext, obs: UavObservation, edge: int) -> dict:
    """The filter quantities and the per-edge rule's terms of one out-edge of the UAV's node."""
    g, p, w = ctx.graph, ctx.params, ctx.wind
    st = ctx.state(obs.payload_kg)
    unit = g.unit_ne[edge]
    mean = w.mean_ne_m_s[edge]
    w_par = float(mean @ unit)
    w_perp = float(abs(-mean[0] * unit[1] + mean[1] * unit[0]))
    eps = float(w.eps_m_s[edge])
    va = p.uav.airspeed_m_s
    vg = math.sqrt(max(va * va - w_perp * w_perp, 0.0)) + w_par if w_perp < va else -math.inf
    m = p.margin
    margin, _ = ctx.margin_terms(obs, np.array([edge]))
    u = int(g.dst[edge])
    drop = ctx.drop_wh(obs.payload_kg, obs.goal) if obs.goal is not None and u == obs.goal else 0.0
    sig = float(st.sigma_e_wh[edge])
    e_safe = {"E_res_wh": p.uav.reserve_wh,
              "reading_resolution_wh": p.margin.reading_resolution_frac * p.uav.battery_capacity_wh,
              "alpha_w_sigma_E_wh": m.alpha_w * sig, "alpha_b_dE_soc_wh": m.alpha_b * obs.soc_error_wh,
              "alpha_p_rho_phase_wh": m.alpha_p_wh * m.rho_phase(obs.phase)}
    e_edge, de_w, mg = float(st.energy_wh[edge]), float(st.de_w_wh[edge]), float(margin[0])
    e_ret = obs.energy_rem_wh - e_edge - de_w - sum(e_safe.values()) - drop - mg if math.isfinite(mg) else math.inf
    return {"edge": int(edge), "to": u, "eps_W_m_s": _f(eps), "W_par_m_s": _f(w_par), "W_perp_m_s": _f(w_perp),
            "crosswind_excess_m_s": _f(w_perp + eps - p.uav.rho_perp * va), "headway_m_s": _f(vg - eps),
            "filter_ok": bool(st.robust_ok[edge]),
            # the disk's worst vertex flyable (crosswind below V_A, headway > 0): else dE_W is infinite
            "disk_flyable": bool(math.isfinite(float(st.de_w_wh[edge]))), "E_rem_wh": _f(obs.energy_rem_wh), "E_edge_wh": _f(e_edge),
            "dE_W_wh": _f(de_w), "E_ret_wh": _f(e_ret), "drop_wh": _f(drop),
            **{k: _f(v) for k, v in e_safe.items()}, "margin_wh": _f(mg)}


def lookahead_need_wh(ctx: StepContext, obs: UavObservation, edge: int) -> float:
    """EWR's lookahead need for flying ``edge`` toward the customer (the per-edge form of
    :meth:`agent.core.planners.ewr.EWRPlanner._goal_certifiable`, without the shared-error alternative):
    robust energy of the edge and of the cost-to-go route on to the customer, the drop, E_safe without the
    wind sigma, and the customer's robust return. inf if the route does not reach the customer."""
    from agent.core.graph import follow

    g, m, goal = ctx.graph, ctx.params.margin, obs.goal
    if goal is None:
        return math.inf
    st = ctx.state(obs.payload_kg)
    _, hop = ctx.cost_to_go("ewr_cost", st.cost, goal, obs.payload_kg)
    path = follow(hop, int(g.dst[edge]), g.n_nodes)
    if path[-1] != goal:
        return math.inf
    route = [edge] + [g.edge_id(a, b) for a, b in zip(path[:-1], path[1:])]
    pay = ctx.return_payload_kg(obs.payload_kg, at_customer=True)
    sr = ctx.state(pay)
    rp = ctx.return_plan("robust", sr.robust_energy_wh, sr.duration_max_s, pay, sigma_wh=sr.sigma_e_wh)
    return (sum(float(st.robust_energy_wh[k]) for k in route) + ctx.drop_wh(obs.payload_kg, goal) + ctx.floor_wh
            + m.alpha_b * obs.soc_error_wh + m.alpha_p_wh * m.rho_phase(obs.phase) + float(rp.e_ret_wh[goal]))


def decision_terms(ctx: StepContext, obs: UavObservation, d: Decision,
                   estimate: Mapping[str, Any] | None = None) -> dict:
    """The decision's record (module docstring): the wind budget, the deciding edge's terms, the check."""
    g = ctx.graph
    out: dict[str, Any] = {"wind": {"eps_shared_m_s": _f(ctx.wind.eps_shared_m_s)}}
    if estimate is not None:
        mv = estimate.get("mean_variability_m_s")      # the window mean's, when the decision used it
        out["wind"].update(eps_estimator_m_s=_f(estimate.get("eps_m_s", math.nan)),
                           variability_m_s=_f(estimate.get("variability_m_s", math.nan) or math.nan),
                           **({"mean_variability_m_s": _f(mv)} if mv is not None else {}),
                           converged=bool(estimate.get("converged", False)))
    v = obs.node
    lo, hi = int(g.out_ptr[v]), int(g.out_ptr[v + 1])
    if d.edge is not None and not d.returning:
        t = edge_terms(ctx, obs, d.edge)
        out.update(check="admissible", edge=t, flip_energy_wh=t["margin_wh"])
        return out
    if obs.goal is None or hi == lo:
        out.update(check="returning", edge=edge_terms(ctx, obs, d.edge) if d.edge is not None else None,
                   flip_energy_wh=None)
        return out
    terms = [edge_terms(ctx, obs, e) for e in range(lo, hi)]
    admitted = [t for t in terms if t["filter_ok"]]
    if not admitted:          # the filter refused every out-edge: the one closest to passing, by how many m/s
        def excess(t: Mapping[str, Any]) -> float:
            return max(t["crosswind_excess_m_s"] if t["crosswind_excess_m_s"] is not None else math.inf,
                       -(t["headway_m_s"] if t["headway_m_s"] is not None else -math.inf))
        best = min(terms, key=excess)
        out.update(check="filter", edge=best, filter_excess_m_s=_f(excess(best)), flip_energy_wh=None)
        return out
    best = max(admitted, key=lambda t: t["margin_wh"] if t["margin_wh"] is not None else -math.inf)
    need = lookahead_need_wh(ctx, obs, best["edge"])
    mg = best["margin_wh"] if best["margin_wh"] is not None else -math.inf
    # both checks must pass for the edge to fly: the energy that flips it is the larger deficit
    flip = max(-mg, need - obs.energy_rem_wh)
    out.update(check="margin" if mg < 0.0 else "lookahead", edge=best, lookahead_need_wh=_f(need),
               flip_energy_wh=_f(flip) if math.isfinite(flip) else None)
    return out


def check_summary(terms: Mapping[str, Any] | None) -> str:
    """One short line of which check decided a refusal and by how much (the status line, the logs):
    ``filter: edge 12 (to 5) +0.5 m/s``, ``margin: -3.2 Wh on edge 12 (to 5)`` (``margin: edge 12 (to 5) not
    flyable over its eps_W disk (eps_W 2.9 m/s)`` when dE_W is infinite), ``lookahead: need 81.2 Wh > E_rem
    70.4 Wh``; '' when ``terms`` (:func:`decision_terms`) is None or admitted the edge."""
    if not terms or terms.get("check") in (None, "admissible"):
        return ""
    chk, e = str(terms["check"]), terms.get("edge") or {}
    where = f"edge {e['edge']} (to {e['to']})" if e.get("edge") is not None else ""

    def num(x: Any, unit: str, sign: bool = False) -> str:
        return "-" if x is None else (f"{x:+.1f} {unit}" if sign else f"{x:.1f} {unit}")

    if chk == "filter":
        return f"filter: {where} {num(terms.get('filter_excess_m_s'), 'm/s', True)}".strip()
    if chk == "margin":
        if e.get("disk_flyable") is False:     # dE_W infinite: some wind of the eps_W disk cannot be flown
            return f"margin: {where} not flyable over its eps_W disk (eps_W {num(e.get('eps_W_m_s'), 'm/s')})"
        if e.get("margin_wh") is None:          # E_ret infinite: no certified return from its end
            return f"margin: no certified return after {where}"
        return f"margin: {num(e.get('margin_wh'), 'Wh')} on {where}".strip()
    if chk == "lookahead":
        return f"lookahead: need {num(terms.get('lookahead_need_wh'), 'Wh')} > E_rem {num(e.get('E_rem_wh'), 'Wh')}"
    return chk


def flip_wind_scale(flies: Callable[[float], bool], admitted: bool, lo: float = 0.0, hi: float = 3.0,
                    iters: int = 12) -> float | None:
    """The wind change that flips a decision, as a factor on the estimated mean wind: ``flies(s)`` decides
    with the mean scaled by s (True: it flies on toward the customer). For a refusal the largest s < 1 at which
    it flies, for an admitted edge the smallest s > 1 at which it is refused (bisection; None: no flip in
    [lo, hi])."""
    a, b = (lo, 1.0) if not admitted else (1.0, hi)
    if flies(a) == flies(b):
        return None
    for _ in range(iters):
        m = 0.5 * (a + b)
        if flies(m) == flies(a):
            a = m
        else:
            b = m
    return round(a if not admitted else b, 4)
