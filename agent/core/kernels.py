"""Compiled hot path of one decision step (numba): edge update, reverse searches, EWR's edge choice.

Each kernel is the loop form of a vectorized reference elsewhere in the core, and a test holds them
equal (``tests/core/test_kernels.py``):

- :func:`edge_update` = :func:`agent.core.graph.update_edges` (eqs. edge_energy, wind_feasibility,
  wind_energy_error_bound, wind_uncertainty_penalty, ber_edge_cost) fused into one pass per edge;
- :func:`search` (and its wrapper :func:`reverse_search`) = the scipy multi-source reverse Dijkstra of :func:`agent.core.graph.return_search`
  plus the per-node sums of :func:`agent.core.graph.tree_accumulate`, computed while the tree grows,
  with two exact prunings: ``limit`` (nodes whose distance exceeds it are left at inf: for E_ret, a
  node farther than the fleet's largest E_rem can never pass the decision rule) and the stop nodes
  (stop once all of them are settled: every node on their shortest paths is settled before them);
- :func:`ewr_choose` = :meth:`agent.core.planners.ewr.EWRPlanner._forward` for many UAVs at once;
- :func:`held_target_bound` and :func:`hold_return_target`: the return target's hysteresis, one rule that
  both :class:`agent.core.planners.ewr.EWRPlanner` and the fused fleet step call.

Binary heap with lazy deletion; arrays are preallocated by the caller. Compiled on first use and
cached on disk (``cache=True``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from agent.core.energy import POLY_COS, POLY_N, POLY_R, POLY_SIN

INF = math.inf
WH_PER_J = 1.0 / 3600.0


# Edge update in two passes, both branch-free so they vectorize: pass 1 writes the payload-independent
# wind geometry of every edge into the scratch rows below, pass 2 every payload's quantities from them.
# The eps_W disk is bounded by the vertices of its circumscribed regular polygon (agent.core.energy):
# one pass over the edges (:func:`_polygon_pass`) walks every vertex once per two payload rows, in registers,
# four edges per vector instruction.
G_PEN, G_ROB, G_IV, G_IVR, G_WPAR, G_WPERP, G_FLY, G_OK, G_LWH, G_DUR, G_DUR_MAX, G_VG, G_VMIN, N_GEO = range(14)
# st_f rows (per payload)
F_ENERGY, F_DE_W, F_SIGMA, F_PEN, F_COST, F_DUR, F_DUR_MAX, F_ROBUST, N_FIELDS = range(9)
# prm: the parameter vector
P_VA, P_VMIN_GS, P_RHO_PERP, P_LAM, P_BW, P_BT, P_BG, P_SIGMA_PER_EPS, P_RESERVE, P_ALPHA_W, P_ALPHA_B, \
    P_ALPHA_P, P_DROP_S, P_LOOKAHEAD, P_SIGMA_RETURN, P_HOLD_WH, N_PRM = range(17)
# pay_coef columns: P = p_nom + a_par W_par^2 + a_perp W_perp^2; still-air hover power; the hover power in
# wind P_h(V) = K [(m g - c5' V^2)^2 + (c4 V^2)^2]^(3/4) + S V^3 (agent.core.energy.hover_coefficients)
C_P_NOM, C_A_PAR, C_A_PERP, C_HOVER_W, C_H_K, C_H_MG, C_H_C5, C_H_C4, C_H_S4, N_COEF = range(10)
_PCOS = POLY_COS.copy()
_PSIN = POLY_SIN.copy()


@njit(cache=True, inline="always", error_model="numpy")
def _edge_geometry(k, length, unit, wind, eps, tau, prev, prm, geo):
    """Pass 1 for edge k: W_par, W_perp, ground speed and its reciprocal, U_t(e) (eq. wind_uncertainty_penalty),
    the wind-feasibility flags (eq. wind_feasibility). Returns 1 if the edge's wind input is bad (non-finite,
    or a negative eps_W / tau_e), else 0. The polygon's vertices follow in :func:`_polygon_pass`."""
    va = prm[P_VA]
    l = length[k]
    ux = unit[k, 0]
    uy = unit[k, 1]
    wnk = wind[k, 0]
    wek = wind[k, 1]
    e = eps[k]
    tk = tau[k]
    pn = prev[k, 0]
    pe = prev[k, 1]
    w_par = wnk * ux + wek * uy
    w_perp = -wnk * uy + wek * ux
    rad = va * va - w_perp * w_perp
    vg = math.sqrt(max(rad, 0.0)) + w_par                 # V_G = sqrt(V_A^2 - W_perp^2) + W_par
    fly = (rad >= 0.0) & (vg > prm[P_VMIN_GS]) & (abs(w_perp) < va)
    r = math.sqrt(max(rad, 1e-12))
    q = abs(w_perp) + e                                   # worst |W_perp| over the eps disk
    jn = wnk - pn
    je = wek - pe
    geo[G_PEN, k] = prm[P_BW] * e + prm[P_BT] * tk + prm[P_BG] * math.sqrt(jn * jn + je * je)
    geo[G_ROB, k] = 1.0 if ((q <= prm[P_RHO_PERP] * va) & (vg - e > 0.0) & fly) else 0.0
    iv = 1.0 / vg
    geo[G_IV, k] = iv
    geo[G_IVR, k] = iv * iv / r
    geo[G_WPAR, k] = w_par
    geo[G_WPERP, k] = w_perp
    geo[G_FLY, k] = 1.0 if fly else 0.0
    geo[G_OK, k] = 1.0 if fly else 0.0
    geo[G_LWH, k] = l * WH_PER_J
    geo[G_DUR, k] = l / vg if fly else INF
    geo[G_VG, k] = vg
    geo[G_VMIN, k] = vg if fly else 0.0
    good = ((wnk - wnk == 0.0) & (wek - wek == 0.0) & (pn - pn == 0.0) & (pe - pe == 0.0) & (e - e == 0.0)
            & (tk - tk == 0.0) & (e >= 0.0) & (tk >= 0.0))
    return 0 if good else 1


@njit(cache=True, inline="always", error_model="numpy")
def _payload_pass(lo, hi, eps, prm, pay_coef, p, geo, st_f):
    """Pass 2 for edges lo .. hi - 1 and payload row p: E_t(e) (eq. edge_energy), its gradient norm and
    sigma_E, and the running polygon maximum (started at E) in ``st_f[p, F_DE_W]``; :func:`_polygon_pass`
    and :func:`_edge_finish` complete dE_W (eq. wind_energy_error_bound) and c_t = E + lambda U. Over
    contiguous 1-D rows, so the edge loop vectorizes (3.5x faster than indexing the 2-D arrays per edge)."""
    p_nom = pay_coef[p, C_P_NOM]
    a_par = pay_coef[p, C_A_PAR]
    a_perp = pay_coef[p, C_A_PERP]
    spe = prm[P_SIGMA_PER_EPS]
    ivr = geo[G_IV]
    wparr = geo[G_WPAR]
    wperpr = geo[G_WPERP]
    lwhr = geo[G_LWH]
    flyr = geo[G_FLY]
    ivrr = geo[G_IVR]
    vgr = geo[G_VG]
    dwr = st_f[p, F_DE_W]
    enr = st_f[p, F_ENERGY]
    sgr = st_f[p, F_SIGMA]
    for k in range(lo, hi):
        e = eps[k]
        iv = ivr[k]
        w_par = wparr[k]
        w_perp = wperpr[k]
        lwh = lwhr[k]
        fly = flyr[k] != 0.0
        pw = p_nom + a_par * w_par * w_par + a_perp * w_perp * w_perp
        en = lwh * pw / vgr[k]  # as the numpy reference: E_t(e) itself bit-identical
        g_par = lwh * (2.0 * a_par * w_par * iv - pw * (iv * iv))
        g_perp = lwh * (2.0 * a_perp * w_perp * iv + pw * w_perp * ivrr[k])
        grad = math.sqrt(g_par * g_par + g_perp * g_perp)
        dwr[k] = en                 # running maximum over the polygon's vertices
        en = en if fly else INF
        grad = grad if fly else INF
        s = grad * (e * spe)
        enr[k] = en
        sgr[k] = s if (s - s == 0.0) else INF


@njit(cache=True, inline="always", error_model="numpy")
def _polygon_vertices(j0, j1, rr, w_par, w_perp, lwh, va, pn0, ap0, aq0, pn1, ap1, aq1, ok, vmin, m0, m1):
    """Vertices j0 .. j1 - 1 of one edge's polygon: the flyable flag, the slowest vertex and the running
    maxima of E for two payload rows. Called on two halves of the polygon so that LLVM unrolls each
    half fully and the edge loop around it vectorizes (one 12-vertex loop is above its unroll limit)."""
    for j in range(j0, j1):
        wp = w_par + rr * _PCOS[j]
        wq = w_perp + rr * _PSIN[j]
        vg_j = math.sqrt(max(va * va - wq * wq, 0.0)) + wp
        ok = ok if ((abs(wq) < va) & (vg_j > 0.0)) else 0.0
        vmin = min(vmin, vg_j)
        iv = 1.0 / vg_j
        m0 = max(m0, lwh * (pn0 + ap0 * wp * wp + aq0 * wq * wq) * iv)
        m1 = max(m1, lwh * (pn1 + ap1 * wp * wp + aq1 * wq * wq) * iv)
    return ok, vmin, m0, m1


@njit(cache=True, inline="always", error_model="numpy")
def _polygon_pass(lo, hi, length, eps, va, pay_coef, p, q, geo, st_f):
    """Every vertex of the polygons of edges lo .. hi - 1 for payload rows p and q (q == p: one row): the
    all-vertices-flyable flag, the slowest vertex (the certified latest arrival) and the running maximum
    of E in ``st_f[., F_DE_W]`` (started at E by :func:`_payload_pass`). Rows are contiguous 1-D views
    and the vertices are unrolled, so the edge loop runs 4 edges per AVX2 instruction; the flag and the
    slowest vertex are idempotent, so a later pair of rows may recompute them."""
    pn0 = pay_coef[p, C_P_NOM]
    ap0 = pay_coef[p, C_A_PAR]
    aq0 = pay_coef[p, C_A_PERP]
    pn1 = pay_coef[q, C_P_NOM]
    ap1 = pay_coef[q, C_A_PAR]
    aq1 = pay_coef[q, C_A_PERP]
    wpar = geo[G_WPAR]
    wperp = geo[G_WPERP]
    lwhr = geo[G_LWH]
    okr = geo[G_OK]
    vminr = geo[G_VMIN]
    durr = geo[G_DUR_MAX]
    d0 = st_f[p, F_DE_W]
    d1 = st_f[q, F_DE_W]
    two = q != p
    half = POLY_N // 2
    for k in range(lo, hi):
        rr = eps[k] * POLY_R
        w_par = wpar[k]
        w_perp = wperp[k]
        lwh = lwhr[k]
        ok, vmin, m0, m1 = _polygon_vertices(0, half, rr, w_par, w_perp, lwh, va, pn0, ap0, aq0, pn1, ap1, aq1,
                                             okr[k], vminr[k], d0[k], d1[k])
        ok, vmin, m0, m1 = _polygon_vertices(half, POLY_N, rr, w_par, w_perp, lwh, va, pn0, ap0, aq0, pn1, ap1,
                                             aq1, ok, vmin, m0, m1)
        d0[k] = m0
        if two:
            d1[k] = m1
        okr[k] = ok
        vminr[k] = vmin
        durr[k] = length[k] / vmin if ok != 0.0 else INF


@njit(cache=True, inline="always", error_model="numpy")
def _polygon_all(lo, hi, length, eps, va, pay_coef, geo, st_f):
    """:func:`_polygon_pass` for every payload row of ``pay_coef``, two rows at a time."""
    n_pay = pay_coef.shape[0]
    for p in range(0, n_pay, 2):
        _polygon_pass(lo, hi, length, eps, va, pay_coef, p, min(p + 1, n_pay - 1), geo, st_f)


@njit(cache=True, inline="always", error_model="numpy")
def _edge_payload(k, eps, prm, p_nom, a_par, a_perp, geo, o):
    """:func:`_payload_pass` for edge k alone, the threaded update's form (inside ``prange`` the row passes
    ran 2x slower than this per-edge loop: measured at 1M edges)."""
    e = eps[k]
    iv = geo[G_IV, k]
    w_par = geo[G_WPAR, k]
    w_perp = geo[G_WPERP, k]
    lwh = geo[G_LWH, k]
    fly = geo[G_FLY, k] != 0.0
    pw = p_nom + a_par * w_par * w_par + a_perp * w_perp * w_perp
    en = lwh * pw / geo[G_VG, k]  # as the numpy reference: E_t(e) itself bit-identical
    g_par = lwh * (2.0 * a_par * w_par * iv - pw * (iv * iv))
    g_perp = lwh * (2.0 * a_perp * w_perp * iv + pw * w_perp * geo[G_IVR, k])
    grad = math.sqrt(g_par * g_par + g_perp * g_perp)
    o[F_DE_W, k] = en                 # running maximum over the polygon's vertices
    en = en if fly else INF
    grad = grad if fly else INF
    s = grad * (e * prm[P_SIGMA_PER_EPS])
    o[F_ENERGY, k] = en
    o[F_SIGMA, k] = s if (s - s == 0.0) else INF


@njit(cache=True, inline="always", error_model="numpy")
def _edge_polygon(k, length, eps, va, pay_coef, geo, st_f):
    """:func:`_polygon_all` for edge k alone, the threaded update's form (as :func:`_edge_payload`)."""
    rr = eps[k] * POLY_R
    w_par = geo[G_WPAR, k]
    w_perp = geo[G_WPERP, k]
    lwh = geo[G_LWH, k]
    ok = geo[G_OK, k] != 0.0
    vmin = geo[G_VMIN, k]
    n_pay = pay_coef.shape[0]
    for j in range(POLY_N):
        wp = w_par + rr * _PCOS[j]
        wq = w_perp + rr * _PSIN[j]
        vg_j = math.sqrt(max(va * va - wq * wq, 0.0)) + wp
        ok = ok & (abs(wq) < va) & (vg_j > 0.0)
        vmin = min(vmin, vg_j)
        iv = 1.0 / vg_j
        for p in range(n_pay):
            e_j = lwh * (pay_coef[p, C_P_NOM] + pay_coef[p, C_A_PAR] * wp * wp + pay_coef[p, C_A_PERP] * wq * wq) * iv
            st_f[p, F_DE_W, k] = max(st_f[p, F_DE_W, k], e_j)
    geo[G_OK, k] = 1.0 if ok else 0.0
    geo[G_VMIN, k] = vmin
    geo[G_DUR_MAX, k] = length[k] / vmin if ok else INF


@njit(cache=True, inline="always", error_model="numpy")
def _edge_finish(k, eps, prm, geo, o):
    e = eps[k]
    en = o[F_ENERGY, k]
    fly = geo[G_FLY, k] != 0.0
    ok = geo[G_OK, k] != 0.0
    u_pen = geo[G_PEN, k]
    dw = (0.0 if fly else INF) if e == 0.0 else (o[F_DE_W, k] - en if ok else INF)
    rob = (geo[G_ROB, k] != 0.0) & (dw - dw == 0.0)
    o[F_DE_W, k] = dw
    o[F_PEN, k] = u_pen
    o[F_COST, k] = en + prm[P_LAM] * u_pen if rob else INF
    o[F_DUR, k] = geo[G_DUR, k]
    o[F_DUR_MAX, k] = geo[G_DUR_MAX, k]
    # the certified bound only where the reachability filter admits the edge: a return or a lookahead route
    # is certified over admitted edges only (paper eq. wind_feasibility), inf elsewhere
    o[F_ROBUST, k] = en + dw if rob else INF
    return rob


@njit(cache=True, error_model="numpy")
def edges_serial(length, unit, wind, eps, tau, prev, prm, pay_coef, geo, st_f, st_ok):
    """Every edge for every payload row of ``pay_coef``; returns the number of edges with bad wind input."""
    bad = 0
    ne = length.shape[0]
    va = prm[P_VA]
    for k in range(ne):
        bad += _edge_geometry(k, length, unit, wind, eps, tau, prev, prm, geo)
    for p in range(pay_coef.shape[0]):
        _payload_pass(0, ne, eps, prm, pay_coef, p, geo, st_f)
    _polygon_all(0, ne, length, eps, va, pay_coef, geo, st_f)
    for p in range(pay_coef.shape[0]):
        o = st_f[p]
        ok = st_ok[p]
        for k in range(ne):
            ok[k] = _edge_finish(k, eps, prm, geo, o)
    return bad


# Two definitions, not one compiled twice: numba's disk cache is keyed by the Python function, so a
# serial and a parallel build of the same function would load each other's machine code.
@njit(cache=True, parallel=True, error_model="numpy")
def edges_parallel(length, unit, wind, eps, tau, prev, prm, pay_coef, geo, st_f, st_ok):
    """:func:`edges_serial` over threads (same values: every edge is computed independently)."""
    bad = 0
    ne = length.shape[0]
    va = prm[P_VA]
    for k in prange(ne):
        bad += _edge_geometry(k, length, unit, wind, eps, tau, prev, prm, geo)
    for p in range(pay_coef.shape[0]):
        o = st_f[p]
        p_nom = pay_coef[p, C_P_NOM]
        a_par = pay_coef[p, C_A_PAR]
        a_perp = pay_coef[p, C_A_PERP]
        for k in prange(ne):
            _edge_payload(k, eps, prm, p_nom, a_par, a_perp, geo, o)
    for k in prange(ne):
        _edge_polygon(k, length, eps, va, pay_coef, geo, st_f)
    for p in range(pay_coef.shape[0]):
        o = st_f[p]
        ok = st_ok[p]
        for k in prange(ne):
            ok[k] = _edge_finish(k, eps, prm, geo, o)
    return bad


PARALLEL_MIN_EDGES = 50_000  # below this, thread start-up costs more than it saves


def edge_update(length, unit, wind, eps, tau, prev, prm, pay_coef, geo, st_f, st_ok) -> int:
    """Every edge's E, dE_W, sigma_E, U, c, robust filter and durations for each payload (in place);
    returns the number of edges whose wind input is bad (their outputs are then meaningless)."""
    fn = edges_parallel if length.shape[0] >= PARALLEL_MIN_EDGES else edges_serial
    return fn(length, unit, wind, eps, tau, prev, prm, pay_coef, geo, st_f, st_ok)


def pay_coef_row(params, payload_kg: float) -> tuple:
    """One ``pay_coef`` row: the power-model constants of eq. (edge_energy), the still-air hover power and
    the hover-in-wind coefficients."""
    from agent.core.energy import hover_coefficients, hover_power_w, power_terms

    t = power_terms(params, payload_kg)
    return (t.p_nominal_w, t.a_par_w_per_m2s2, t.a_perp_w_per_m2s2, hover_power_w(params, payload_kg)) + \
        tuple(hover_coefficients(params, payload_kg))


@njit(cache=True, inline="always", error_model="numpy")
def _hover_at(v, pay_coef, p):
    v2 = v * v
    a = pay_coef[p, C_H_MG] - pay_coef[p, C_H_C5] * v2
    b = pay_coef[p, C_H_C4] * v2
    return pay_coef[p, C_H_K] * (a * a + b * b) ** 0.75 + pay_coef[p, C_H_S4] * v2 * v


@njit(cache=True, inline="always", error_model="numpy")
def hover_bound(node, rev_ptr, rev_eid, wind, eps, pay_coef, p):
    """Upper bound of the hover power at ``node`` (payload row p) over the eps disks of its in-edges' wind
    (= agent.core.energy.hover_bound_w): P_h has one minimum in V, so the maximum is at an end of each
    in-edge's |W| interval. Still-air hover where the node has no in-edge."""
    if rev_ptr[node + 1] == rev_ptr[node]:
        return _hover_at(0.0, pay_coef, p)
    # the maximum over the union of the intervals is at its lowest or highest end (one minimum in V)
    lo = INF
    hi = 0.0
    for j in range(rev_ptr[node], rev_ptr[node + 1]):
        k = rev_eid[j]
        sp = math.sqrt(wind[k, 0] * wind[k, 0] + wind[k, 1] * wind[k, 1])
        lo = min(lo, max(sp - eps[k], 0.0))
        hi = max(hi, sp + eps[k])
    return max(_hover_at(lo, pay_coef, p), _hover_at(hi, pay_coef, p))


@njit(cache=True, error_model="numpy")
def hover_bounds(nodes, rev_ptr, rev_eid, wind, eps, pay_coef, p, out):
    """:func:`hover_bound` for each of ``nodes`` into ``out`` (the Python-side entry point)."""
    for i in range(nodes.shape[0]):
        out[i] = hover_bound(nodes[i], rev_ptr, rev_eid, wind, eps, pay_coef, p)


def param_vector(params) -> np.ndarray:
    """The ``prm`` vector of the kernels from a :class:`agent.core.params.ModelParams`."""
    u, pl, m = params.uav, params.planner, params.margin
    prm = np.zeros(N_PRM)
    prm[P_VA], prm[P_VMIN_GS], prm[P_RHO_PERP] = u.airspeed_m_s, pl.min_ground_speed_m_s, u.rho_perp
    prm[P_LAM], prm[P_BW], prm[P_BT], prm[P_BG] = (pl.lambda_risk, pl.beta_w_wh_per_m_s, pl.beta_tau_wh_per_s,
                                                    pl.beta_g_wh_per_m_s)
    prm[P_SIGMA_PER_EPS], prm[P_RESERVE], prm[P_ALPHA_W] = pl.sigma_per_eps, params.floor_wh, m.alpha_w
    prm[P_ALPHA_B], prm[P_ALPHA_P], prm[P_DROP_S] = m.alpha_b, m.alpha_p_wh, u.delivery_hover_s
    prm[P_LOOKAHEAD], prm[P_SIGMA_RETURN] = float(pl.lookahead), float(m.sigma_includes_return)
    prm[P_HOLD_WH] = pl.target_hysteresis_wh
    return prm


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
    """Remove the minimum. Bottom-up (Floyd): the hole goes down to a leaf by the smaller child, chosen
    without a branch, then the last element rises from there; far fewer mispredicted branches than the
    textbook sift-down. Keys pop in sorted order; equal keys may pop in another order than a textbook
    heap's (every kernel path shares this heap, so they agree with each other exactly; against scipy
    they agree up to ties). ``hk`` needs one spare slot past the heap (a +inf sentinel)."""
    key = hk[0]
    node = hn[0]
    size -= 1
    if size == 0:
        return key, node, 0
    last_k = hk[size]
    last_n = hn[size]
    hk[size] = INF
    i = 0
    left = 1
    while left < size:
        c = left + (hk[left + 1] < hk[left])
        hk[i] = hk[c]
        hn[i] = hn[c]
        i = c
        left = 2 * i + 1
    while i > 0:
        parent = (i - 1) >> 1
        if hk[parent] <= last_k:
            break
        hk[i] = hk[parent]
        hn[i] = hn[parent]
        i = parent
    hk[i] = last_k
    hn[i] = last_n
    return key, node, size


@njit(cache=True, error_model="numpy")
def search(rev_ptr, rev_src, rev_eid, weights, dur, sig, with_sums, sources, source_dist, n_sources, limit,
            stop_mark, n_stops, dist, hop, nedge, root, t_ret, s_ret, settled, hk, hn):
    """Multi-source Dijkstra on reversed edges: dist[v] = min over sources s of source_dist[s] + w(v -> ... -> s).

    ``hop``/``nedge``: next node / edge from v toward its root (-1 at a root); ``root``: the source
    reached; with ``with_sums``, ``t_ret`` and ``s_ret`` get the sums of ``dur`` and ``sig`` along that
    path. Stops once the ``n_stops`` nodes marked in ``stop_mark`` are settled (0: run to exhaustion);
    nodes not settled are left at inf. Returns the number of settled nodes."""
    n = dist.shape[0]
    for v in range(n):
        dist[v] = INF
        hop[v] = -1
        nedge[v] = -1
        root[v] = -1
        settled[v] = False
    if with_sums:
        for v in range(n):
            t_ret[v] = 0.0
            s_ret[v] = 0.0
    size = 0
    for i in range(n_sources):
        s = sources[i]
        d0 = source_dist[i]
        if d0 < dist[s] and d0 <= limit:
            dist[s] = d0
            root[s] = s
            hop[s] = -1
            nedge[s] = -1
            size = _push(hk, hn, size, d0, s)
    remaining = n_stops
    n_settled = 0
    while size > 0:
        key, u, size = _pop(hk, hn, size)
        if key > dist[u]:   # a stale entry (u was pushed again with a smaller key, or is settled)
            continue
        settled[u] = True
        n_settled += 1
        if n_stops > 0 and stop_mark[u]:
            remaining -= 1
            if remaining == 0:
                break
        du = dist[u]
        for j in range(rev_ptr[u], rev_ptr[u + 1]):
            v = rev_src[j]   # a settled v has dist[v] <= du <= nd (weights >= 0): no test needed
            e = rev_eid[j]
            nd = du + weights[e]
            if (nd < dist[v]) & (nd <= limit):
                dist[v] = nd
                hop[v] = u
                nedge[v] = e
                root[v] = root[u]
                if with_sums:
                    t_ret[v] = dur[e] + t_ret[u]
                    s_ret[v] = sig[e] + s_ret[u]
                size = _push(hk, hn, size, nd, v)
    for v in range(n):
        if not settled[v]:
            dist[v] = INF
    return n_settled


@njit(cache=True, error_model="numpy")
def reverse_search(rev_ptr, rev_src, rev_eid, weights, sources, source_dist, dur, sig, limit, stop_nodes,
                   dist, hop, nedge, root, t_ret, s_ret, settled, hk, hn):
    """:func:`search` with the sums, stopping once every node of ``stop_nodes`` is settled (none: run to
    exhaustion). Returns the number of settled nodes."""
    n = dist.shape[0]
    mark = np.zeros(n, dtype=np.bool_)
    n_stops = 0
    for i in range(stop_nodes.shape[0]):
        v = stop_nodes[i]
        if not mark[v]:
            mark[v] = True
            n_stops += 1
    return search(rev_ptr, rev_src, rev_eid, weights, dur, sig, True, sources, source_dist, sources.shape[0], limit,
                  mark, n_stops, dist, hop, nedge, root, t_ret, s_ret, settled, hk, hn)


@njit(cache=True, inline="always", error_model="numpy")
def until_max(targets, open_until, r):
    """End of the latest window of target node ``r`` (-inf if ``r`` is not a target)."""
    until = -INF
    for i in range(targets.shape[0]):
        if targets[i] == r:
            until = max(until, open_until[i])
    return until


@njit(cache=True, inline="always", error_model="numpy")
def route_latest_s(best, goal, dst, dur_max, hhop, hnedge):
    """Certified latest duration of edge ``best`` and the cost-to-go route on to ``goal`` (slowest ground speeds)."""
    t = dur_max[best]
    v = dst[best]
    steps = 0
    while v != goal and hnedge[v] >= 0 and steps < hhop.shape[0]:
        t += dur_max[hnedge[v]]
        v = hhop[v]
        steps += 1
    return t


@njit(cache=True, inline="always", error_model="numpy")
def edge_margin(e_rem, energy_k, e_ret_u, sigma_k, s_ret_u, de_w_k, soc_err, rho, at_customer, drop_wh,
                reserve, alpha_w, alpha_b, alpha_p, sigma_return):
    """E_rem - E_t(e) - E_ret(u) - E_safe(t,e) - dE_W(t,e) (minus the drop at the customer); -inf for NaN."""
    e_safe = reserve + alpha_w * (sigma_k + (s_ret_u if sigma_return else 0.0)) + alpha_b * soc_err + alpha_p * rho
    m = e_rem - energy_k - e_ret_u - e_safe - de_w_k - (drop_wh if at_customer else 0.0)
    return -INF if math.isnan(m) else m


@njit(cache=True, inline="always", error_model="numpy")
def best_admissible(lo, hi, margins, cost, h, dst):
    """argmin over admissible out-edges k (margins[k - lo] >= 0) of c_t(e) + h(u); -1 if none."""
    best = -1
    best_score = INF
    for k in range(lo, hi):
        if margins[k - lo] >= 0.0:
            sc = cost[k] + h[dst[k]]
            if sc < best_score:
                best_score = sc
                best = k
    return best


@njit(cache=True, inline="always", error_model="numpy")
def goal_certifiable(best, goal, dst, robust, hhop, hnedge, e_ret_goal, e_rem, drop_wh, reserve, alpha_b, soc_err,
                     alpha_p, rho, shared_alt):
    """Lookahead: the robust energy of edge ``best``, the route on to the customer, the drop and the
    customer's E_ret fit in E_rem (less the margin terms that do not depend on the edge). ``shared_alt``:
    the same route and return bounded with the shared-error path bound (:func:`shared_route_need`; inf
    when not used); the smaller of the two sound bounds is used."""
    need = robust[best] + drop_wh + reserve + alpha_b * soc_err + alpha_p * rho
    v = dst[best]
    steps = 0
    wind_part = robust[best]
    while v != goal and hnedge[v] >= 0 and steps < hhop.shape[0]:
        need += robust[hnedge[v]]
        wind_part += robust[hnedge[v]]
        v = hhop[v]
        steps += 1
    need += e_ret_goal if v == goal else INF
    if v == goal and shared_alt < wind_part + e_ret_goal:
        need = need - (wind_part + e_ret_goal) + shared_alt
    return e_rem >= need


@njit(cache=True, inline="always", error_model="numpy")
def _edge_max_e(k, dn, de, rr, length, unit, wind, pay_coef, p, va):
    """max of E_k over the polygon of radius ``rr`` (own deviation) around W_hat_k + (dn, de); inf if unflyable."""
    ux = unit[k, 0]
    uy = unit[k, 1]
    wn = wind[k, 0] + dn
    we = wind[k, 1] + de
    wp0 = wn * ux + we * uy
    wq0 = -wn * uy + we * ux
    lwh = length[k] * WH_PER_J
    pn = pay_coef[p, C_P_NOM]
    ap = pay_coef[p, C_A_PAR]
    aq = pay_coef[p, C_A_PERP]
    best = -INF
    for j in range(POLY_N):
        wp = wp0 + rr * _PCOS[j]
        wq = wq0 + rr * _PSIN[j]
        rad = va * va - wq * wq
        if not (rad > 0.0):
            return INF
        vg = math.sqrt(rad) + wp
        if not (vg > 0.0):
            return INF
        best = max(best, lwh * (pn + ap * wp * wp + aq * wq * wq) / vg)
    return best


@njit(cache=True, inline="always", error_model="numpy")
def _edge_to(out_ptr, dst, a, b):
    for k in range(out_ptr[a], out_ptr[a + 1]):
        if dst[k] == b:
            return k
    return -1


@njit(cache=True, inline="always", error_model="numpy")
def _edge_max_polygon(k, dn, de, rr, length, unit, wind, pay_coef, p, va, pc, ps, tmp, out):
    """``out[j]`` = :func:`_edge_max_e` (k, dn[j], de[j], rr, ...) for every shared vertex j at once, with the
    same arithmetic: the own polygon's vertices (``pc``/``ps``: runtime copies of its cosines and sines, so
    that the loop over them vectorizes instead of unrolling) into ``tmp`` (inf where unflyable), then their max."""
    ux = unit[k, 0]
    uy = unit[k, 1]
    lwh = length[k] * WH_PER_J
    pn = pay_coef[p, C_P_NOM]
    ap = pay_coef[p, C_A_PAR]
    aq = pay_coef[p, C_A_PERP]
    w0 = wind[k, 0]
    w1 = wind[k, 1]
    vv = va * va
    nq = pc.shape[0]
    for j in range(dn.shape[0]):
        wn = w0 + dn[j]
        we = w1 + de[j]
        wp0 = wn * ux + we * uy
        wq0 = -wn * uy + we * ux
        for q in range(nq):
            wp = wp0 + rr * pc[q]
            wq = wq0 + rr * ps[q]
            rad = vv - wq * wq
            vg = math.sqrt(rad) + wp            # nan where rad < 0: flagged below
            e = lwh * (pn + ap * wp * wp + aq * wq * wq) / vg
            tmp[q] = e if ((rad > 0.0) & (vg > 0.0)) else INF
        m = -INF
        for q in range(nq):
            m = max(m, tmp[q])
        out[j] = m


@njit(cache=True, error_model="numpy")
def held_target_bound(nodes, start, count, out_ptr, dst, robust, dur_max, targets, offsets, open_until, t_now):
    """Bound of the held return: the rest ``nodes[start:count]`` of the return being flown, re-priced at
    this step (robust edge weights E + dE_W added left to right, then the target's hover-wait offset from
    now, as the return search prices it); inf if an edge is no longer admissible (robust weight inf),
    the target is closed, or its window closes before the UAV's latest arrival (slowest ground speeds).
    ``offsets``: the per-target offsets of the step (every open target); the depot costs 0."""
    total = 0.0
    t = t_now
    for j in range(start, count - 1):
        k = _edge_to(out_ptr, dst, nodes[j], nodes[j + 1])
        if k < 0:
            return INF
        total += robust[k]
        t += dur_max[k]
    last = nodes[count - 1]
    tail = INF
    tail_d = INF
    found = False
    for i in range(targets.shape[0]):
        if targets[i] == last:
            found = True
            tail = min(tail, offsets[i])
            tail_d = min(tail_d, 0.0 if i == 0 else INF)
    if found and not math.isfinite(tail):
        tail = tail_d
    if not (t <= until_max(targets, open_until, last)):
        return INF
    return total + tail


@njit(cache=True, error_model="numpy")
def hold_return_target(best_wh, held_wh, budget_wh, threshold_wh):
    """Hysteresis of the return target: keep the target being flown to while its return is certified
    (bound ``held_wh`` <= ``budget_wh`` = E_rem - E_res - dE_soc) unless the best target's bound is lower by
    more than ``threshold_wh`` (the certified margin gained by switching). An uncertifiable or infeasible
    held return (inf, NaN or above the budget) is dropped at once."""
    if not held_wh <= budget_wh:
        return False
    return not (held_wh - best_wh > threshold_wh)


@njit(cache=True, error_model="numpy")
def structured_workspace(n, eps_shared):
    """Scratch of the structured bounds, allocated once per step: ``vert`` rows (the shared error's polygon
    vertex offsets north and east; runtime copies of the polygon's cosines and sines, not inlined so that
    their length stays unknown to the compiler and the vertex loops vectorize; three scratch rows), and the
    per-node arrays of :func:`structured_return_bound`'s pass for a graph of ``n`` nodes."""
    sr = eps_shared * POLY_R
    vert = np.empty((7, POLY_N))
    for j in range(POLY_N):
        vert[0, j] = sr * _PCOS[j]
        vert[1, j] = sr * _PSIN[j]
        vert[2, j] = _PCOS[j]
        vert[3, j] = _PSIN[j]
    return vert, np.empty((n, POLY_N)), np.empty(n), np.empty(n, dtype=np.int8), np.empty(n, dtype=np.int64)


@njit(cache=True, error_model="numpy")
def structured_return_bound(dist, hop, nedge, robust, length, unit, wind, eps, eps_shared, pay_coef, p, va,
                            e_sum, focus):
    """E_ret under the structured claim, on the return tree of a robust search (in place).

    ``dist`` holds the search's E_ret (the sum of per-edge bounds E + dE_W along each node's return path,
    plus its target's offset); on return it holds, where smaller, the worst case of the *same path's* energy
    over one shared error d (|d| <= eps_shared, common to every edge: a headwind error on one leg is a tailwind
    error on the opposite leg) plus each edge's own deviation (radius eps_e - eps_shared): max over the
    vertices of d's circumscribed polygon of the sum of per-edge maxima (convex in d), each edge's own
    maximum at its own polygon's vertices (:func:`_edge_max_e`). Sound for the path each node returns on
    (the tree's), never above the per-edge sum. ``e_sum`` receives the untightened E_ret (the lookahead
    subtracts edge bounds from it to find a path's target offset).

    A node is tightened when its next hop is tightened (or is a root) and comes before it in the order of
    E_ret (stable: ties by node id; edge bounds are positive, so a next hop always does); otherwise it keeps
    its sum. ``focus`` (bool per node): only the marked nodes (the ones the decisions read) and the nodes on
    their return paths are tightened, to the same values as in the whole pass; the others keep their sums.
    An empty ``focus``: every node."""
    if not (eps_shared > 0.0):
        for u in range(dist.shape[0]):
            e_sum[u] = dist[u]
        return
    _structured_pass(dist, hop, nedge, robust, length, unit, wind, eps, eps_shared, pay_coef, p, va, e_sum, focus,
                     structured_workspace(dist.shape[0], eps_shared))


@njit(cache=True, error_model="numpy")
def _structured_pass(dist, hop, nedge, robust, length, unit, wind, eps, eps_shared, pay_coef, p, va, e_sum, focus,
                     ws):
    """:func:`structured_return_bound` on the scratch ``ws`` of :func:`structured_workspace`."""
    n = dist.shape[0]
    for u in range(n):
        e_sum[u] = dist[u]
    if not (eps_shared > 0.0):
        return
    vert, acc, ssum, state, stack = ws
    dn, de, pc, ps, tmp, em = vert[0], vert[1], vert[2], vert[3], vert[4], vert[5]
    for u in range(n):
        state[u] = 0                     # 0 unknown, 1 tightened (acc/ssum valid), 2 keeps its sum
    every = focus.shape[0] == 0
    for f in range(n):
        if not every and not focus[f]:
            continue
        # walk up to a resolved node (or a root), then resolve the chain from the root side
        top = 0
        u = f
        while state[u] == 0 and top < n:
            stack[top] = u
            top += 1
            h = hop[u]
            if h < 0 or h >= n or not math.isfinite(e_sum[u]):
                break
            u = h
        while top > 0:
            top -= 1
            u = stack[top]
            if state[u] != 0:
                continue
            if not math.isfinite(e_sum[u]):
                state[u] = 2
                continue
            h = hop[u]
            if h < 0 or h >= n:
                state[u] = 1             # a root (target): nothing to add, its offset is its E_ret
                ssum[u] = 0.0
                for j in range(POLY_N):
                    acc[u, j] = 0.0
                continue
            k = nedge[u]
            if state[h] != 1 or k < 0 or not (e_sum[h] < e_sum[u] or (e_sum[h] == e_sum[u] and h < u)):
                state[u] = 2
                continue
            _edge_max_polygon(k, dn, de, max(eps[k] - eps_shared, 0.0) * POLY_R, length, unit, wind, pay_coef, p,
                              va, pc, ps, tmp, em)
            ssum[u] = ssum[h] + robust[k]
            worst = -INF
            for j in range(POLY_N):
                a = acc[h, j] + em[j]
                acc[u, j] = a
                if a > worst:
                    worst = a
            state[u] = 1
            cand = (e_sum[u] - ssum[u]) + worst
            if cand < dist[u]:
                dist[u] = cand


@njit(cache=True, error_model="numpy")
def shared_route_need(best, goal, out_ptr, dst, hhop, hnedge, ret_hop, robust0, e_ret_goal, length, unit, wind, eps,
                      eps_shared, pay_coef, p, p0, va):
    """Shared-error bound of the lookahead route: edge ``best``, the cost-to-go route on to ``goal`` (payload
    row p) and the customer's return path in the empty UAV's plan (``ret_hop``, row p0), plus that return's
    target offset. One estimator error d (|d| <= eps_shared) is common to every edge, each edge adds its
    own deviation (radius eps_e - eps_shared): the worst case of the sum over d is at a vertex of d's
    circumscribed polygon (the sum of per-edge maxima is convex in d), each edge's own worst case at a
    vertex of its own polygon. Sound, and never above the sum of per-edge bounds by more than the polygon
    slack. inf where the route does not reach ``goal`` or a vertex is unflyable."""
    return _route_need(best, goal, out_ptr, dst, hhop, hnedge, ret_hop, robust0, e_ret_goal, length, unit, wind, eps,
                       eps_shared, pay_coef, p, p0, va, structured_workspace(0, eps_shared)[0])


@njit(cache=True, error_model="numpy")
def _route_need(best, goal, out_ptr, dst, hhop, hnedge, ret_hop, robust0, e_ret_goal, length, unit, wind, eps,
                eps_shared, pay_coef, p, p0, va, vert):
    """:func:`shared_route_need` on the scratch rows ``vert`` of :func:`structured_workspace`."""
    n = out_ptr.shape[0] - 1
    if not math.isfinite(e_ret_goal):
        return INF
    # the return path's tail: E_ret(goal) minus its robust edge sum is the target's hover offset
    tail = e_ret_goal
    v = goal
    steps = 0
    while ret_hop[v] >= 0 and ret_hop[v] < n and steps < n:
        k = _edge_to(out_ptr, dst, v, ret_hop[v])
        tail -= robust0[k]
        v = ret_hop[v]
        steps += 1
    v = dst[best]
    steps = 0
    while v != goal and hnedge[v] >= 0 and steps < n:
        v = hhop[v]
        steps += 1
    if v != goal:
        return INF
    dn, de, pc, ps, tmp, em, tot = vert[0], vert[1], vert[2], vert[3], vert[4], vert[5], vert[6]
    _edge_max_polygon(best, dn, de, max(eps[best] - eps_shared, 0.0) * POLY_R, length, unit, wind, pay_coef, p, va,
                      pc, ps, tmp, tot)
    v = dst[best]
    steps = 0
    while v != goal and hnedge[v] >= 0 and steps < n:
        k = hnedge[v]
        _edge_max_polygon(k, dn, de, max(eps[k] - eps_shared, 0.0) * POLY_R, length, unit, wind, pay_coef, p, va,
                          pc, ps, tmp, em)
        for j in range(POLY_N):
            tot[j] += em[j]
        v = hhop[v]
        steps += 1
    v = goal
    steps = 0
    while ret_hop[v] >= 0 and ret_hop[v] < n and steps < n:
        k = _edge_to(out_ptr, dst, v, ret_hop[v])
        _edge_max_polygon(k, dn, de, max(eps[k] - eps_shared, 0.0) * POLY_R, length, unit, wind, pay_coef, p0, va,
                          pc, ps, tmp, em)
        for j in range(POLY_N):
            tot[j] += em[j]
        v = ret_hop[v]
        steps += 1
    worst = -INF
    for j in range(POLY_N):
        worst = max(worst, tot[j])
    return worst + tail


@njit(cache=True, error_model="numpy")
def ewr_choose(out_ptr, dst, rev_ptr, rev_src, rev_eid,
               energy, de_w, sigma, cost, robust_ok, dur_max,
               e_ret, root, t_ret, s_ret, has_fallback, f_e_ret, f_s_ret, target_nodes, target_until,
               node, goal, e_rem, soc_err, rho, t_now, reserve, alpha_w, alpha_b, alpha_p, drop_s, drop_wh,
               h, hhop, hnedge, hroot, ht, hs, hsettled, hk, hn, zeros, out_margin, out_fb,
               blocked, lookahead, robust, sigma_return, g_e_ret, g_s_ret, g_fb, g_e_ret_plan,
               eps_shared, ret_hop0, robust0, length, unit, wind, eps, pay_coef, va, g_e_sum_plan,
               g_deadline, g_e_ret_depot):
    """EWR's forward decision for one UAV at ``node`` toward ``goal``.

    Returns (edge, n_admissible); edge -1: nothing admissible; edge -2: a candidate's truck stop
    would be missed and no depot-only fallback was given (call again with ``has_fallback``); edge -3
    (``lookahead``): the customer can no longer be certified along the chosen route, abort now.
    Edges into ``blocked`` nodes (visited in this leg) are not candidates. The edge into the customer
    is priced with the return after the drop (post-drop payload): ``g_e_ret``, ``g_s_ret`` (deadline
    honoured, ``g_fb``: from the depot-only plan); the lookahead reads ``g_e_ret_plan`` (the customer's
    unloaded E_ret in the plan, no deadline), as the per-UAV reference does; with ``eps_shared`` > 0 it
    also bounds the route with the shared-error path bound (:func:`shared_route_need`; ``ret_hop0`` and
    ``robust0`` are the empty UAV's return plan and robust weights, ``pay_coef`` rows 0 = this payload,
    1 = empty; ``g_e_sum_plan`` the customer's untightened E_ret, the per-edge sum the route bound's
    target offset is read from). A plan target whose window closes before the UAV, at its latest along the route,
    has dropped the parcel and flown the plan's return (``g_deadline``: the latest arrival at the customer its
    window allows) is no return target: the lookahead then uses the depot-only return ``g_e_ret_depot``.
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
        if at_c:
            er = g_e_ret
            sr = g_s_ret
            out_fb[k - lo] = g_fb
        else:
            t_u = t_now + dur_max[k]
            er = e_ret[u]
            sr = s_ret[u]
            if math.isfinite(er):
                if not (t_u + t_ret[u] <= until_max(target_nodes, target_until, root[u])):
                    if not has_fallback:
                        return -2, 0
                    er = f_e_ret[u]
                    sr = f_s_ret[u]
                    out_fb[k - lo] = True
            else:
                sr = 0.0
        m = edge_margin(e_rem, energy[k], er, sigma[k], sr, de_w[k], soc_err, rho, at_c, drop_wh, reserve, alpha_w,
                        alpha_b, alpha_p, sigma_return)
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
    best = best_admissible(lo, hi, out_margin, cost, h, dst)
    if best >= 0 and lookahead:
        alt = INF
        e_look = g_e_ret_plan
        late = t_now + route_latest_s(best, goal, dst, dur_max, hhop, hnedge) > g_deadline
        if late:
            e_look = g_e_ret_depot
        if eps_shared > 0.0 and not late:
            alt = shared_route_need(best, goal, out_ptr, dst, hhop, hnedge, ret_hop0, robust0, g_e_sum_plan, length,
                                    unit, wind, eps, eps_shared, pay_coef, 0, 1, va)
        if not goal_certifiable(best, goal, dst, robust, hhop, hnedge, e_look, e_rem, drop_wh, reserve, alpha_b,
                                soc_err, alpha_p, rho, alt):
            return -3, n_ok
    return best, n_ok
