"""Compiled hot path of one decision step (numba): edge update, reverse searches, EWR's edge choice.

Each kernel is the loop form of a vectorized reference elsewhere in the core, and a test holds them
equal (``tests/core/test_kernels.py``):

- :func:`edge_update` = :func:`agent.core.graph.update_edges` (eqs. edge_energy, wind_feasibility,
  wind_energy_error_bound, wind_uncertainty_penalty, ber_edge_cost) fused into one pass per edge;
- :func:`reverse_search` = the scipy multi-source reverse Dijkstra of :func:`agent.core.graph.return_search`
  plus the per-node sums of :func:`agent.core.graph.tree_accumulate`, computed while the tree grows,
  with two exact prunings: ``limit`` (nodes whose distance exceeds it are left at inf: for E_ret, a
  node farther than the fleet's largest E_rem can never pass the decision rule) and ``stop_nodes``
  (stop once all of them are settled: every node on their shortest paths is settled before them);
- :func:`ewr_choose` = :meth:`agent.core.planners.EWRPlanner._forward` for many UAVs at once.

Binary heap with lazy deletion; arrays are preallocated by the caller. Compiled on first use and
cached on disk (``cache=True``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

INF = math.inf


@njit(cache=True, inline="always", error_model="numpy")
def _edge(k, length, unit, wind, eps, tau, prev, p_nom, a_par, a_perp, va, vmin_gs, rho_perp,
          lam, bw, bt, bg, sigma_per_eps,
          energy, de_w, sigma, pen, cost, robust_ok, dur, dur_max, robust):
    if True:
        l = length[k]
        ux = unit[k, 0]
        uy = unit[k, 1]
        wnk = wind[k, 0]
        wek = wind[k, 1]
        w_par = wnk * ux + wek * uy
        w_perp = -wnk * uy + wek * ux
        e = eps[k]
        rad = va * va - w_perp * w_perp
        lwh = l / 3600.0
        p = p_nom + a_par * w_par * w_par + a_perp * w_perp * w_perp
        if rad >= 0.0:
            root = math.sqrt(rad)
            vg = root + w_par
        else:
            root = 0.0
            vg = math.nan
        flyable = (rad >= 0.0) and (vg > vmin_gs) and (abs(w_perp) < va)
        if flyable:
            en = lwh * p / vg
            r = math.sqrt(max(rad, 1e-12))
            g_par = lwh * (2.0 * a_par * w_par / vg - p / (vg * vg))
            g_perp = lwh * (2.0 * a_perp * w_perp / vg + p * w_perp / (vg * vg * r))
            grad = math.hypot(g_par, g_perp)
            d = l / vg
        else:
            en = INF
            grad = INF
            d = INF
        q = abs(w_perp) + e
        apar_max = abs(w_par) + e
        root_q = math.sqrt(max(va * va - q * q, 0.0))
        vmin = root_q + w_par - e
        ok = flyable and (q < va) and (vmin > 0.0)
        if ok:
            pmax = p_nom + a_par * apar_max * apar_max + a_perp * q * q
            b_par = lwh * (2.0 * a_par * apar_max / vmin + pmax / (vmin * vmin))
            b_perp = lwh * (2.0 * a_perp * q / vmin + pmax * q / (vmin * vmin * root_q))
            lip = math.hypot(b_par, b_perp)
            dm = l / vmin
        else:
            lip = INF
            dm = INF
        if e == 0.0:
            dw = 0.0 if flyable else INF
        else:
            dw = lip * e
        s = grad * (e * sigma_per_eps)
        if not math.isfinite(s):
            s = INF
        jn = wnk - prev[k, 0]
        je = wek - prev[k, 1]
        u_pen = bw * e + bt * tau[k] + bg * math.sqrt(jn * jn + je * je)
        rob = (q <= rho_perp * va) and (vg - e > 0.0) and flyable and math.isfinite(dw)
        energy[k] = en
        de_w[k] = dw
        sigma[k] = s
        pen[k] = u_pen
        cost[k] = en + lam * u_pen if rob else INF
        robust_ok[k] = rob
        dur[k] = d
        dur_max[k] = dm
        robust[k] = en + dw


PARALLEL_MIN_EDGES = 50_000  # below this, thread start-up costs more than it saves


@njit(cache=True, error_model="numpy")
def _edge_update_serial(length, unit, wind, eps, tau, prev, p_nom, a_par, a_perp, va, vmin_gs, rho_perp,
                        lam, bw, bt, bg, sigma_per_eps,
                        energy, de_w, sigma, pen, cost, robust_ok, dur, dur_max, robust):
    for k in range(length.shape[0]):
        _edge(k, length, unit, wind, eps, tau, prev, p_nom, a_par, a_perp, va, vmin_gs, rho_perp, lam, bw, bt, bg,
              sigma_per_eps, energy, de_w, sigma, pen, cost, robust_ok, dur, dur_max, robust)


@njit(cache=True, parallel=True, error_model="numpy")
def _edge_update_parallel(length, unit, wind, eps, tau, prev, p_nom, a_par, a_perp, va, vmin_gs, rho_perp,
                          lam, bw, bt, bg, sigma_per_eps,
                          energy, de_w, sigma, pen, cost, robust_ok, dur, dur_max, robust):
    for k in prange(length.shape[0]):
        _edge(k, length, unit, wind, eps, tau, prev, p_nom, a_par, a_perp, va, vmin_gs, rho_perp, lam, bw, bt, bg,
              sigma_per_eps, energy, de_w, sigma, pen, cost, robust_ok, dur, dur_max, robust)


def edge_update(length, *args):
    """Every edge's E, dE_W, sigma_E, U, c, robust filter and durations for one payload (in place)."""
    fn = _edge_update_parallel if length.shape[0] >= PARALLEL_MIN_EDGES else _edge_update_serial
    fn(length, *args)


@njit(cache=True, inline="always", error_model="numpy")
def _push(hk, hn, size, key, node):
    i = size
    hk[i] = key
    hn[i] = node
    while i > 0:
        parent = (i - 1) >> 1
        if hk[parent] <= hk[i]:
            break
        hk[parent], hk[i] = hk[i], hk[parent]
        hn[parent], hn[i] = hn[i], hn[parent]
        i = parent
    return size + 1


@njit(cache=True, inline="always", error_model="numpy")
def _pop(hk, hn, size):
    key = hk[0]
    node = hn[0]
    size -= 1
    hk[0] = hk[size]
    hn[0] = hn[size]
    i = 0
    while True:
        left = 2 * i + 1
        if left >= size:
            break
        c = left
        if left + 1 < size and hk[left + 1] < hk[left]:
            c = left + 1
        if hk[i] <= hk[c]:
            break
        hk[c], hk[i] = hk[i], hk[c]
        hn[c], hn[i] = hn[i], hn[c]
        i = c
    return key, node, size


@njit(cache=True, error_model="numpy")
def reverse_search(rev_ptr, rev_src, rev_eid, weights, sources, source_dist, dur, sig, limit, stop_nodes,
                   dist, hop, nedge, root, t_ret, s_ret, settled, hk, hn):
    """Multi-source Dijkstra on reversed edges: dist[v] = min over sources s of source_dist[s] + w(v -> ... -> s).

    ``hop``/``nedge``: next node / edge from v toward its root (-1 at a root); ``root``: the source
    reached; ``t_ret``, ``s_ret``: sums of ``dur`` and ``sig`` along that path. Returns the number of
    settled nodes.
    """
    n = dist.shape[0]
    for v in range(n):
        dist[v] = INF
        hop[v] = -1
        nedge[v] = -1
        root[v] = -1
        t_ret[v] = 0.0
        s_ret[v] = 0.0
        settled[v] = False
    remaining = 0
    for i in range(stop_nodes.shape[0]):
        remaining += 1
    size = 0
    for i in range(sources.shape[0]):
        s = sources[i]
        d0 = source_dist[i]
        if d0 < dist[s] and d0 <= limit:
            dist[s] = d0
            root[s] = s
            hop[s] = -1
            nedge[s] = -1
            size = _push(hk, hn, size, d0, s)
    n_settled = 0
    check_stop = stop_nodes.shape[0] > 0
    while size > 0:
        key, u, size = _pop(hk, hn, size)
        if settled[u] or key > dist[u]:
            continue
        settled[u] = True
        n_settled += 1
        if check_stop:
            done = True
            for i in range(stop_nodes.shape[0]):
                if not settled[stop_nodes[i]]:
                    done = False
                    break
            if done:
                break
        du = dist[u]
        for j in range(rev_ptr[u], rev_ptr[u + 1]):
            v = rev_src[j]
            if settled[v]:
                continue
            e = rev_eid[j]
            nd = du + weights[e]
            if nd < dist[v] and nd <= limit:
                dist[v] = nd
                hop[v] = u
                nedge[v] = e
                root[v] = root[u]
                t_ret[v] = dur[e] + t_ret[u]
                s_ret[v] = sig[e] + s_ret[u]
                size = _push(hk, hn, size, nd, v)
    # nodes reached but not settled (early stop) keep tentative values: mark them unknown
    for v in range(n):
        if not settled[v]:
            dist[v] = INF
    return n_settled


@njit(cache=True, error_model="numpy")
def ewr_choose(out_ptr, dst, rev_ptr, rev_src, rev_eid,
               energy, de_w, sigma, cost, robust_ok, dur_max,
               e_ret, root, t_ret, s_ret, has_fallback, f_e_ret, f_s_ret, target_nodes, target_until,
               node, goal, e_rem, soc_err, rho, t_now, reserve, alpha_w, alpha_b, alpha_p, drop_s, drop_wh,
               h, hhop, hnedge, hroot, ht, hs, hsettled, hk, hn, zeros, out_margin, out_fb,
               blocked, lookahead, robust, sigma_return):
    """EWR's forward decision for one UAV at ``node`` toward ``goal``.

    Returns (edge, n_admissible); edge -1: nothing admissible; edge -2: a candidate's truck stop
    would be missed and no depot-only fallback was given (call again with ``has_fallback``); edge -3
    (``lookahead``): the customer can no longer be certified along the chosen route, abort now.
    Edges into ``blocked`` nodes (visited in this leg) are not candidates.
    ``out_margin[j]`` receives the margin of the j-th out-edge (-inf where filtered), ``out_fb[j]``
    whether its E_ret came from the depot-only fallback.
    """
    lo = out_ptr[node]
    hi = out_ptr[node + 1]
    n_ok = 0
    for k in range(lo, hi):
        out_margin[k - lo] = -INF
        out_fb[k - lo] = False
        if not robust_ok[k] or blocked[dst[k]]:
            continue
        u = dst[k]
        at_c = u == goal
        t_u = t_now + dur_max[k] + (drop_s if at_c else 0.0)
        er = e_ret[u]
        sr = s_ret[u]
        if math.isfinite(er):
            r = root[u]
            until = -INF
            for i in range(target_nodes.shape[0]):
                if target_nodes[i] == r:
                    until = max(until, target_until[i])
            if not (t_u + t_ret[u] <= until):
                if not has_fallback:
                    return -2, 0
                er = f_e_ret[u]
                sr = f_s_ret[u]
                out_fb[k - lo] = True
        else:
            sr = 0.0
        e_safe = reserve + alpha_w * (sigma[k] + (sr if sigma_return else 0.0)) + alpha_b * soc_err + alpha_p * rho
        m = e_rem - energy[k] - er - e_safe - de_w[k] - (drop_wh if at_c else 0.0)
        if math.isnan(m):
            m = -INF
        out_margin[k - lo] = m
        if m >= 0.0:
            n_ok += 1
    if n_ok == 0:
        return -1, 0
    # cost-to-go toward the goal, stopped once every admissible candidate is settled
    stops = np.empty(n_ok, dtype=np.int64)
    j = 0
    for k in range(lo, hi):
        if out_margin[k - lo] >= 0.0:
            stops[j] = dst[k]
            j += 1
    srcs = np.empty(1, dtype=np.int64)
    srcs[0] = goal
    sd = np.zeros(1)
    reverse_search(rev_ptr, rev_src, rev_eid, cost, srcs, sd, zeros, zeros, INF, stops,
                   h, hhop, hnedge, hroot, ht, hs, hsettled, hk, hn)
    best = -1
    best_score = INF
    for k in range(lo, hi):
        if out_margin[k - lo] >= 0.0:
            sc = cost[k] + h[dst[k]]
            if sc < best_score:
                best_score = sc
                best = k
    if best >= 0 and lookahead:
        need = robust[best] + drop_wh + reserve + alpha_b * soc_err + alpha_p * rho
        v = dst[best]
        steps = 0
        while v != goal and hnedge[v] >= 0 and steps < hhop.shape[0]:
            need += robust[hnedge[v]]
            v = hhop[v]
            steps += 1
        need += e_ret[goal] if v == goal else INF
        if not (e_rem >= need):
            return -3, n_ok
    return best, n_ok
