"""One compiled call for a whole EWR fleet step: edge update, return searches and every UAV's decision.

:class:`agent.core.planners.fleet.FleetEWR` calls :func:`fleet_step_kernel` once per decision step. It is the
loop form of the step that :func:`agent.core.planners.fleet.fleet_context` plus one
:meth:`agent.core.planners.ewr.EWRPlanner.decide` per UAV computes, and a test holds the two equal,
decision by decision and certificate by certificate (``tests/core/test_fleet_kernel.py``):

- every edge for every payload the fleet carries (eqs. edge_energy, wind_feasibility,
  wind_energy_error_bound with dE_W the worst case over the eps disk's circumscribed polygon,
  wind_uncertainty_penalty, ber_edge_cost), with the payload-independent wind geometry computed once
  per edge, and the wind input checked (finite, eps and tau >= 0);
- per payload, one reverse multi-source search for the robust E_ret to every open return target
  (truck stops with their hover-wait offsets, the depot), stopped once every UAV's node,
  out-neighbours and goal are settled; the depot-only search only when a stop's deadline is missed;
- per UAV, the decision rule E_rem - E_t(e) - E_ret(u) - E_safe(t,e) - dE_W(t,e) >= 0 over its
  out-edges, the cost-to-go search toward its customer, the lookahead, and otherwise the return
  branch with the UAV's return certificate.

Planner state (visited waypoints of the leg, the certified return path) lives in arrays owned by the
caller and is updated in place. Arithmetic is written exactly as in ``agent.core.kernels`` and
``agent.core.planners.ewr`` so results are bit-identical, not merely close.

numba's disk cache of this module is keyed by this file's contents only, yet its machine code links the
kernels it calls from ``agent.core.kernels``: a change to kernels.py alone would leave it stale.
``KERNELS_SHA256`` below is kernels.py's hash; tests/agent/core/planners/test_fleet_kernel.py fails until it
is updated, and updating it is the edit that recompiles this module.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from agent.core.kernels import (hover_bound, F_DUR_MAX, F_ROBUST, F_SIGMA, F_COST, F_DE_W, F_ENERGY, P_ALPHA_B,
                                P_ALPHA_P, P_ALPHA_W, P_DROP_S, P_HOLD_WH, P_LOOKAHEAD, P_RESERVE, P_SIGMA_RETURN,
                                edges_serial, held_target_bound, hold_return_target,
                                N_GEO, P_VA, best_admissible, edge_margin, goal_certifiable, route_latest_s, search,
                                _route_need, _structured_pass, structured_workspace, until_max)

INF = math.inf
KERNELS_SHA256 = "0ed9f8a4b93fb492f068f28b65da7bebe2465512a580f757936479933c4f7723"  # of kernels.py (docstring)

# rp_f / rp_i fields
R_DIST, R_TRET, R_SRET, R_SUM = range(4)   # R_DIST: E_ret (structured); R_SUM: the per-edge sum
R_HOP, R_NEDGE, R_ROOT = range(3)
# obs columns: slot, node, goal (-1: none), payload row, E_rem, dE_soc, rho_phase, payload, t
O_SLOT, O_NODE, O_GOAL, O_PAY, O_EREM, O_SOC, O_RHO, O_PAYLOAD, O_T, N_OBS = range(10)
# res_i columns
X_EDGE, X_TARGET, X_PATH_LEN, X_N_OK, X_REASON, X_N_MARGINS, N_XI = range(7)
WHY_ADMISSIBLE, WHY_AT_TARGET, WHY_AT_CERT_TARGET, WHY_CERT, WHY_BOUND, WHY_LAND, WHY_NO_PATH, WHY_HOLD = range(8)
# status
OK, BAD_WIND, BAD_OBS = 0, 1, 2


@njit(cache=True, error_model="numpy")
def _return_plan(p, m, t_now, targets, open_from, open_until, pay_coef, limit, rev_ptr, rev_src, rev_eid, st_f,
                 stop_mark, n_stops, off, rp_f, rp_i, rp_have, src_buf, sd_buf, settled, hk, hn, wind, eps, sx):
    """Return plan of payload p, mode m (0: every open target, 1: depot only), computed once per step.
    A truck stop's offset is its hover wait from now at the stop's wind-dependent hover power bound."""
    if rp_have[p, m]:
        return
    nt = targets.shape[0]
    for t in range(nt):
        if m == 1:
            o = 0.0 if t == 0 else INF
        else:
            wait_s = max(open_from[t] - t_now, 0.0)
            o = (hover_bound(targets[t], rev_ptr, rev_eid, wind, eps, pay_coef, p) / 3600.0) * wait_s
            if open_until[t] < t_now:
                o = INF
        off[p, m, t] = o
    if m == 0:
        # a stop listed more than once: each open entry costs the longest wait among them (as
        # StepContext._target_offsets), matching the deadline check against its latest window
        for t in range(nt):  # sd_buf is scratch until the sources are written below
            top = off[p, 0, t]
            if math.isfinite(top):
                for j in range(nt):
                    if targets[j] == targets[t] and math.isfinite(off[p, 0, j]) and off[p, 0, j] > top:
                        top = off[p, 0, j]
            sd_buf[t] = top
        for t in range(nt):
            off[p, 0, t] = sd_buf[t]
    ns = 0
    for t in range(nt):
        if math.isfinite(off[p, m, t]):
            src_buf[ns] = targets[t]
            sd_buf[ns] = off[p, m, t]
            ns += 1
    search(rev_ptr, rev_src, rev_eid, st_f[p, F_ROBUST], st_f[p, F_DUR_MAX], st_f[p, F_SIGMA], True,
            src_buf, sd_buf, ns, limit, stop_mark, n_stops,
            rp_f[p, m, R_DIST], rp_i[p, m, R_HOP], rp_i[p, m, R_NEDGE], rp_i[p, m, R_ROOT],
            rp_f[p, m, R_TRET], rp_f[p, m, R_SRET], settled, hk, hn)
    # E_ret under the structured claim (as StepContext.return_plan), tightened only where the step reads this
    # payload's plans (sx[4][p]), to the values of the whole-tree pass; sx = (length, unit, eps_shared, V_A, marks, scratch)
    _structured_pass(rp_f[p, m, R_DIST], rp_i[p, m, R_HOP], rp_i[p, m, R_NEDGE], st_f[p, F_ROBUST], sx[0], sx[1], wind,
                     eps, sx[2], pay_coef, p, sx[3], rp_f[p, m, R_SUM], sx[4][p], sx[5])
    rp_have[p, m] = True


@njit(cache=True, inline="always", error_model="numpy")
def _target_available(targets, open_until, v, t_now):
    for i in range(targets.shape[0]):
        if targets[i] == v and open_until[i] >= t_now:
            return True
    return False


@njit(cache=True, error_model="numpy")
def _write_cert(slot, start, p, m, rp_i, st_f, off, targets, cert_len, cert_nodes, cert_bounds, cert_tail):
    """The UAV's new return certificate: the return path from ``start`` in plan (p, m) with its robust edge
    bounds, and the tail energy at its target (``planners._Certificate``)."""
    n = cert_nodes.shape[1]
    hop = rp_i[p, m, R_HOP]
    nedge = rp_i[p, m, R_NEDGE]
    v = start
    L = 0
    while True:
        cert_nodes[slot, L] = v
        L += 1
        nxt = hop[v]
        if nxt < 0 or L >= n:
            break
        cert_bounds[slot, L - 1] = st_f[p, F_ROBUST, nedge[v]]
        v = nxt
    cert_len[slot] = L
    last = cert_nodes[slot, L - 1]
    tail = INF
    tail_d = INF
    found = False
    for t in range(targets.shape[0]):
        if targets[t] == last:
            found = True
            tail = min(tail, off[p, 0, t])
            tail_d = min(tail_d, 0.0 if t == 0 else INF)
    if found and not math.isfinite(tail):
        tail = tail_d
    cert_tail[slot] = tail


@njit(cache=True, error_model="numpy")
def fleet_step_kernel(out_ptr, dst, rev_ptr, rev_src, rev_eid, targets, length, unit,
                      wind, eps, tau, prev, pay_coef, open_from, open_until, obs, t_now, limit, edges_done, p0,
                      eps_shared, prm, geo, visited, cert_len, cert_nodes, cert_bounds, cert_tail,
                      st_f, st_ok, rp_f, rp_i, rp_have, off, res_i, res_f, res_path, res_margin, res_fb,
                      marks, h_f, h_i, src_buf, sd_buf, hk, hn, err):
    """The whole step. Returns OK, BAD_WIND or BAD_OBS (``err[0]`` = the
    observation). ``p0`` is the payload row of the empty UAV (the return from a customer is priced
    after the drop), -1 if no UAV has a customer. Results per observation i: ``res_i[i]`` (edge, target, path length, admissible
    count, reason, number of margins written), ``res_f[i]`` (the bound named in the reason, dE_W and L_E of the edge),
    ``res_path[i]``, ``res_margin[i]`` (margins of the node's out-edges, when the forward rule ran)."""
    n = out_ptr.shape[0] - 1
    n_obs = obs.shape[0]
    stop_mark = marks[0]
    hstop_mark = marks[1]
    settled = marks[2]
    # ---- observations
    for i in range(n_obs):
        for c in range(N_OBS):
            if not math.isfinite(obs[i, c]):
                err[0] = i
                return BAD_OBS
        v = obs[i, O_NODE]
        g = obs[i, O_GOAL]
        if not (0 <= v < n and v == int(v)) or not (g == -1 or (0 <= g < n and g == int(g))):
            err[0] = i
            return BAD_OBS
    # ---- every edge, every payload (eqs. 4-11), unless the caller ran the threaded update already
    if not edges_done:
        if edges_serial(length, unit, wind, eps, tau, prev, prm, pay_coef, geo, st_f, st_ok) > 0:
            return BAD_WIND  # the caller names the field and edge (EdgeWind.validate)
    # ---- focus of the return searches: every UAV's node, its out-neighbours and its goal
    for v in range(n):
        stop_mark[v] = False
    n_stops = 0
    for i in range(n_obs):
        v = int(obs[i, O_NODE])
        if not stop_mark[v]:
            stop_mark[v] = True
            n_stops += 1
        g = int(obs[i, O_GOAL])
        if g >= 0 and not stop_mark[g]:
            stop_mark[g] = True
            n_stops += 1
        for k in range(out_ptr[v], out_ptr[v + 1]):
            u = dst[k]
            if not stop_mark[u]:
                stop_mark[u] = True
                n_stops += 1
    for p in range(rp_have.shape[0]):
        rp_have[p, 0] = False
        rp_have[p, 1] = False
    # where the step reads each payload's E_ret (both modes): a UAV's own row at its node (return branch) and
    # its out-neighbours other than its goal (forward rule); the empty row p0 at every goal (the return from
    # the customer, the lookahead). The structured pass tightens these nodes only.
    read = np.zeros((rp_have.shape[0], n), dtype=np.bool_)
    for i in range(n_obs):
        v = int(obs[i, O_NODE])
        g = int(obs[i, O_GOAL])
        p = int(obs[i, O_PAY])
        read[p, v] = True
        for k in range(out_ptr[v], out_ptr[v + 1]):
            if dst[k] != g:
                read[p, dst[k]] = True
        if g >= 0:
            read[p0, g] = True
    sw = structured_workspace(n if eps_shared > 0.0 else 0, eps_shared)   # once per step, not per plan
    sx = (length, unit, eps_shared, prm[P_VA], read, sw)
    drop_s = prm[P_DROP_S]
    reserve = prm[P_RESERVE]
    alpha_w = prm[P_ALPHA_W]
    alpha_b = prm[P_ALPHA_B]
    alpha_p = prm[P_ALPHA_P]
    lookahead = prm[P_LOOKAHEAD] != 0.0
    sigma_return = prm[P_SIGMA_RETURN] != 0.0
    h = h_f[0]
    hhop = h_i[0]
    hnedge = h_i[1]
    hroot = h_i[2]
    for v in range(n):
        hstop_mark[v] = False
    for i in range(n_obs):
        slot = int(obs[i, O_SLOT])
        v = int(obs[i, O_NODE])
        goal = int(obs[i, O_GOAL])
        p = int(obs[i, O_PAY])
        e_rem = obs[i, O_EREM]
        soc_err = obs[i, O_SOC]
        rho = obs[i, O_RHO]
        drop_wh = 0.0
        if goal >= 0:
            drop_wh = hover_bound(goal, rev_ptr, rev_eid, wind, eps, pay_coef, p) * drop_s / 3600.0
        res_i[i, X_N_MARGINS] = -1
        res_i[i, X_N_OK] = -1
        res_f[i, 0] = math.nan
        energy = st_f[p, F_ENERGY]
        de_w = st_f[p, F_DE_W]
        sigma = st_f[p, F_SIGMA]
        cost = st_f[p, F_COST]
        dur_max = st_f[p, F_DUR_MAX]
        robust = st_f[p, F_ROBUST]
        ok_e = st_ok[p]
        # ================================================= forward: EWR's decision rule and choice
        lo = out_ptr[v]
        hi = out_ptr[v + 1]
        best = -1
        if goal >= 0 and hi > lo:
            _return_plan(p, 0, t_now, targets, open_from, open_until, pay_coef, limit, rev_ptr, rev_src, rev_eid,
                         st_f, stop_mark, n_stops, off, rp_f, rp_i, rp_have, src_buf, sd_buf, settled, hk, hn, wind, eps,
                         sx)
            e_ret = rp_f[p, 0, R_DIST]
            s_ret = rp_f[p, 0, R_SRET]
            t_ret = rp_f[p, 0, R_TRET]
            root = rp_i[p, 0, R_ROOT]
            visited[slot, v] = True
            n_ok = 0
            for k in range(lo, hi):
                j = k - lo
                res_margin[i, j] = -INF
                res_fb[i, j] = False
                u = dst[k]
                if not ok_e[k] or (lookahead and visited[slot, u]):
                    continue
                at_c = u == goal
                if at_c:  # the return from the customer, after the drop: the empty UAV's plan (row p0)
                    _return_plan(p0, 0, t_now, targets, open_from, open_until, pay_coef, limit, rev_ptr, rev_src,
                                 rev_eid, st_f, stop_mark, n_stops, off, rp_f, rp_i, rp_have, src_buf, sd_buf,
                                 settled, hk, hn, wind, eps, sx)
                    er = rp_f[p0, 0, R_DIST, goal]
                    sr = rp_f[p0, 0, R_SRET, goal]
                    if math.isfinite(er):
                        t_u = t_now + dur_max[k] + drop_s
                        if not (t_u + rp_f[p0, 0, R_TRET, goal] <= until_max(targets, open_until,
                                                                             rp_i[p0, 0, R_ROOT, goal])):
                            _return_plan(p0, 1, t_now, targets, open_from, open_until, pay_coef, limit, rev_ptr,
                                         rev_src, rev_eid, st_f, stop_mark, n_stops, off, rp_f, rp_i, rp_have,
                                         src_buf, sd_buf, settled, hk, hn, wind, eps, sx)
                            er = rp_f[p0, 1, R_DIST, goal]
                            sr = rp_f[p0, 1, R_SRET, goal]
                            res_fb[i, j] = True
                    else:
                        sr = 0.0
                else:
                    t_u = t_now + dur_max[k]
                    er = e_ret[u]
                    sr = s_ret[u]
                    if math.isfinite(er):
                        if not (t_u + t_ret[u] <= until_max(targets, open_until, root[u])):
                            _return_plan(p, 1, t_now, targets, open_from, open_until, pay_coef, limit, rev_ptr,
                                         rev_src, rev_eid, st_f, stop_mark, n_stops, off, rp_f, rp_i, rp_have,
                                         src_buf, sd_buf, settled, hk, hn, wind, eps, sx)
                            er = rp_f[p, 1, R_DIST, u]
                            sr = rp_f[p, 1, R_SRET, u]
                            res_fb[i, j] = True
                    else:
                        sr = 0.0
                mg = edge_margin(e_rem, energy[k], er, sigma[k], sr, de_w[k], soc_err, rho, at_c, drop_wh, reserve,
                                 alpha_w, alpha_b, alpha_p, sigma_return)
                res_margin[i, j] = mg
                if mg >= 0.0:
                    n_ok += 1
            res_i[i, X_N_MARGINS] = hi - lo
            if n_ok > 0:
                # cost-to-go toward the goal, stopped once every admissible candidate is settled
                n_h = 0
                for k in range(lo, hi):
                    if res_margin[i, k - lo] >= 0.0 and not hstop_mark[dst[k]]:
                        hstop_mark[dst[k]] = True
                        n_h += 1
                src_buf[0] = goal
                sd_buf[0] = 0.0
                search(rev_ptr, rev_src, rev_eid, cost, cost, cost, False, src_buf, sd_buf, 1, INF,
                        hstop_mark, n_h, h, hhop, hnedge, hroot, h, h, settled, hk, hn)
                for k in range(lo, hi):
                    hstop_mark[dst[k]] = False
                best = best_admissible(lo, hi, res_margin[i], cost, h, dst)
                if best >= 0 and lookahead:
                    _return_plan(p0, 0, t_now, targets, open_from, open_until, pay_coef, limit, rev_ptr, rev_src,
                                 rev_eid, st_f, stop_mark, n_stops, off, rp_f, rp_i, rp_have, src_buf, sd_buf,
                                 settled, hk, hn, wind, eps, sx)
                    alt = INF
                    e_look = rp_f[p0, 0, R_DIST, goal]
                    # a plan stop whose window closes before the UAV gets back there from the customer (at its
                    # latest) is no return target: the depot-only return (EWRPlanner._customer_deadline)
                    deadline = INF
                    if math.isfinite(e_look):
                        deadline = (until_max(targets, open_until, rp_i[p0, 0, R_ROOT, goal])
                                    - rp_f[p0, 0, R_TRET, goal] - drop_s)
                    late = t_now + route_latest_s(best, goal, dst, dur_max, hhop, hnedge) > deadline
                    if late:
                        _return_plan(p0, 1, t_now, targets, open_from, open_until, pay_coef, limit, rev_ptr,
                                     rev_src, rev_eid, st_f, stop_mark, n_stops, off, rp_f, rp_i, rp_have, src_buf,
                                     sd_buf, settled, hk, hn, wind, eps, sx)
                        e_look = rp_f[p0, 1, R_DIST, goal]
                    # the shared-error route bound can only lower the need: skip it when the per-edge need
                    # already fits with room to spare (1e-9 Wh + 1e-12 E_rem, far above the few ulps by which
                    # swapping the bound in could raise the need), so the outcome is the same either way
                    if eps_shared > 0.0 and not late and not goal_certifiable(best, goal, dst, robust, hhop, hnedge,
                                                                 rp_f[p0, 0, R_DIST, goal],
                                                                 e_rem - (1e-9 + 1e-12 * abs(e_rem)), drop_wh,
                                                                 reserve, alpha_b, soc_err, alpha_p, rho, INF):
                        alt = _route_need(best, goal, out_ptr, dst, hhop, hnedge, rp_i[p0, 0, R_HOP],
                                          st_f[p0, F_ROBUST], rp_f[p0, 0, R_SUM, goal], length, unit, wind,
                                          eps, eps_shared, pay_coef, p, p0, prm[P_VA], sw[0])
                    if not goal_certifiable(best, goal, dst, robust, hhop, hnedge, e_look, e_rem,
                                            drop_wh, reserve, alpha_b, soc_err, alpha_p, rho, alt):
                        best = -1
                if best >= 0:
                    u = dst[best]
                    _write_cert(slot, u, p0 if u == goal else p, 1 if res_fb[i, best - lo] else 0, rp_i, st_f, off,
                                targets, cert_len, cert_nodes, cert_bounds, cert_tail)
                    res_path[i, 0] = v
                    res_path[i, 1] = u
                    L = 2
                    while res_path[i, L - 1] != goal and hhop[res_path[i, L - 1]] >= 0 and L <= n:
                        res_path[i, L] = hhop[res_path[i, L - 1]]
                        L += 1
                    res_i[i, X_EDGE] = best
                    res_i[i, X_TARGET] = -1
                    res_i[i, X_PATH_LEN] = L
                    res_i[i, X_N_OK] = n_ok
                    res_i[i, X_REASON] = WHY_ADMISSIBLE
                    continue
        # ================================================= return branch (planners.EWRPlanner._return)
        _return_plan(p, 0, t_now, targets, open_from, open_until, pay_coef, limit, rev_ptr, rev_src, rev_eid,
                     st_f, stop_mark, n_stops, off, rp_f, rp_i, rp_have, src_buf, sd_buf, settled, hk, hn, wind, eps,
                     sx)
        er = rp_f[p, 0, R_DIST, v]
        ok_ret = False
        if math.isfinite(er):
            ok_ret = t_now + rp_f[p, 0, R_TRET, v] <= until_max(targets, open_until, rp_i[p, 0, R_ROOT, v])
        m = 0
        if not ok_ret:
            _return_plan(p, 1, t_now, targets, open_from, open_until, pay_coef, limit, rev_ptr, rev_src, rev_eid,
                         st_f, stop_mark, n_stops, off, rp_f, rp_i, rp_have, src_buf, sd_buf, settled, hk, hn, wind, eps,
                         sx)
            er = rp_f[p, 1, R_DIST, v]
            m = 1
        # the robust return path from v (just v when unreachable)
        L = 1
        res_path[i, 0] = v
        if math.isfinite(er):
            hop = rp_i[p, m, R_HOP]
            w = v
            while hop[w] >= 0 and L <= n:
                w = hop[w]
                res_path[i, L] = w
                L += 1
        why = WHY_BOUND
        budget = e_rem - reserve - soc_err
        diverting = L == 1 and math.isfinite(er)
        if diverting:
            # at the cheapest certified target: hold if the hover wait fits, else divert to the depot if
            # that return fits, else hold (EWRPlanner._return)
            hold = not (er > budget)
            if not hold:
                _return_plan(p, 1, t_now, targets, open_from, open_until, pay_coef, limit, rev_ptr, rev_src, rev_eid,
                             st_f, stop_mark, n_stops, off, rp_f, rp_i, rp_have, src_buf, sd_buf, settled, hk, hn,
                             wind, eps, sx)
                er = rp_f[p, 1, R_DIST, v]
                m = 1
                L = 1
                if math.isfinite(er):
                    hop = rp_i[p, 1, R_HOP]
                    w = v
                    while hop[w] >= 0 and L <= n:
                        w = hop[w]
                        res_path[i, L] = w
                        L += 1
                hold = not (L > 1 and er <= budget)
            if hold:
                res_i[i, X_EDGE] = -1
                res_i[i, X_TARGET] = v
                res_i[i, X_PATH_LEN] = 1
                res_path[i, 0] = v
                res_i[i, X_REASON] = WHY_AT_TARGET
                continue
        cl = cert_len[slot]
        ci = -1
        for j in range(cl):
            if cert_nodes[slot, j] == v:
                ci = j
                break
        # at the certified target: land (hold until it opens) only if that hover fits (EWRPlanner._hover_fits)
        hover_ok = False
        if not diverting and ci >= 0 and cl - ci == 1:
            h_min = INF
            for t in range(targets.shape[0]):
                if targets[t] == v and off[p, 0, t] < h_min:
                    h_min = off[p, 0, t]
            hover_ok = math.isfinite(h_min) and not (h_min > budget)
        if hover_ok and _target_available(targets, open_until, v, t_now):
            res_i[i, X_EDGE] = -1
            res_i[i, X_TARGET] = v
            res_i[i, X_PATH_LEN] = 1
            res_path[i, 0] = v
            res_i[i, X_REASON] = WHY_AT_CERT_TARGET
            continue
        # hysteresis: the target being flown to (the certificate's) is kept while certified at this step,
        # unless the fresh return's target is better by more than the threshold (EWRPlanner._return)
        held = False
        hb = INF
        if ci >= 0 and cl - ci > 1 and L > 1 and res_path[i, L - 1] != cert_nodes[slot, cl - 1]:
            hb = held_target_bound(cert_nodes[slot], ci, cl, out_ptr, dst, robust, dur_max, targets, off[p, 0],
                                   open_until, t_now)
            held = hold_return_target(er, hb, budget, prm[P_HOLD_WH])
        use_cert = False
        bound = INF
        if ci >= 0 and cl - ci > 1 and not held:
            s = 0.0
            for j in range(ci, cl - 1):
                s += cert_bounds[slot, j]
            bound = s + cert_tail[slot]
            use_cert = ((not math.isfinite(er)) or er > budget) and bound < er
        if held:
            L = cl - ci
            for j in range(L):
                res_path[i, j] = cert_nodes[slot, ci + j]
            why = WHY_HOLD
            res_f[i, 0] = hb
        elif use_cert:
            L = cl - ci
            for j in range(L):
                res_path[i, j] = cert_nodes[slot, ci + j]
            why = WHY_CERT
            res_f[i, 0] = bound
        else:
            if L > 1 and math.isfinite(er):
                _write_cert(slot, v, p, m, rp_i, st_f, off, targets, cert_len, cert_nodes, cert_bounds, cert_tail)
            res_f[i, 0] = er
        if L < 2:
            res_i[i, X_EDGE] = -1
            res_i[i, X_PATH_LEN] = 1
            if _target_available(targets, open_until, v, t_now):
                res_i[i, X_TARGET] = v
                res_i[i, X_REASON] = WHY_LAND
            else:
                res_i[i, X_TARGET] = -1
                res_i[i, X_REASON] = WHY_NO_PATH
            continue
        a = res_path[i, 0]
        b = res_path[i, 1]
        e = -1
        for k in range(out_ptr[a], out_ptr[a + 1]):
            if dst[k] == b:
                e = k
                break
        res_i[i, X_EDGE] = e
        res_i[i, X_TARGET] = res_path[i, L - 1]
        res_i[i, X_PATH_LEN] = L
        res_i[i, X_REASON] = why
    # the paper's dE_W and L_E = dE_W / eps_W of each chosen edge (as step.with_wind_terms)
    for i in range(n_obs):
        e = res_i[i, X_EDGE]
        if e >= 0:
            de = st_f[int(obs[i, O_PAY]), F_DE_W, e]
            res_f[i, 1] = de
            res_f[i, 2] = de / eps[e] if eps[e] > 0.0 else 0.0
    return OK


def empty_like_graph(n_nodes: int, n_edges: int, n_targets: int):
    """Search workspaces sized for one graph (shared by every step of a FleetEWR)."""
    heap = n_edges + n_nodes + n_targets + 1
    return dict(geo=np.empty((N_GEO, n_edges)), marks=np.zeros((3, n_nodes), np.bool_),
                h_f=np.empty((1, n_nodes)), h_i=np.empty((3, n_nodes), np.int64),
                src_buf=np.empty(max(n_targets, 1), np.int64), sd_buf=np.empty(max(n_targets, 1)),
                hk=np.empty(heap), hn=np.empty(heap, np.int64),
                err=np.zeros(1, np.int64))
