"""Equations of the relative wind and edge energy model against hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.core.energy import (POLY_COS, POLY_R, POLY_SIN, adaptive_margin_wh, edge_energy, feasibility_margin_wh,
                               liu_power_w, power_terms, uncertainty_penalty)
from agent.core.params import ModelParams
from agent.core.wind import decompose, ground_speed_m_s, reachable_nominal, reachable_robust, wind_from_met

P = ModelParams()
VA = P.uav.airspeed_m_s
NORTH = np.array([[1.0, 0.0]])


def energy_of(wind, length=1200.0, eps=0.0, payload=0.0, unit=NORTH):
    t = power_terms(P, payload)
    return edge_energy(np.array([length]), unit, np.array([wind], float), np.array([eps]), t, VA,
                       P.planner.min_ground_speed_m_s), t


def test_liu_power_matches_published_magnitudes():
    # DESIGN.md: about 165-180 W near 10-12 m/s unloaded (1.5 kg) and about 350 W with 1 kg
    assert 165 <= liu_power_w(12.0, 1.5) <= 180
    assert 165 <= liu_power_w(10.0, 1.5) <= 180
    assert 340 <= liu_power_w(12.0, 2.5) <= 360


def test_zero_wind_gives_nominal_energy():
    ee, t = energy_of([0.0, 0.0])
    # 1200 m at 12 m/s = 100 s at P_0 = 180 W -> 18 kJ = 5 Wh
    assert t.p_nominal_w == pytest.approx(180.0)
    assert ee.energy_wh[0] == pytest.approx(5.0, rel=1e-12)
    assert ee.ground_speed_m_s[0] == pytest.approx(12.0)


def test_payload_raises_power_by_the_model_difference():
    t = power_terms(P, 0.5)
    scale = 180.0 / liu_power_w(12.0, 1.5)
    assert t.p_load_w == pytest.approx(scale * (liu_power_w(12.0, 2.0) - liu_power_w(12.0, 1.5)))
    ee, _ = energy_of([0.0, 0.0], payload=0.5)
    assert ee.energy_wh[0] == pytest.approx(100.0 * t.p_nominal_w / 3600.0)


def test_pure_headwind_and_tailwind():
    t = power_terms(P, 0.0)
    head, _ = energy_of([-6.0, 0.0])  # wind blowing south against a northbound edge
    tail, _ = energy_of([6.0, 0.0])
    assert head.ground_speed_m_s[0] == pytest.approx(6.0)
    assert tail.ground_speed_m_s[0] == pytest.approx(18.0)
    p = 180.0 + t.a_par_w_per_m2s2 * 36.0
    assert head.energy_wh[0] == pytest.approx(1200.0 / 6.0 * p / 3600.0)
    assert tail.energy_wh[0] == pytest.approx(1200.0 / 18.0 * p / 3600.0)
    assert head.energy_wh[0] > 2.9 * tail.energy_wh[0]


def test_crosswind_crab_and_rho_perp_boundary():
    cross, t = energy_of([0.0, 8.0])
    assert cross.ground_speed_m_s[0] == pytest.approx(math.sqrt(144.0 - 64.0))
    p = 180.0 + t.a_perp_w_per_m2s2 * 64.0
    assert cross.energy_wh[0] == pytest.approx(1200.0 / math.sqrt(80.0) * p / 3600.0)
    w_par, w_perp = decompose(np.array([[0.0, 8.0]]), NORTH)
    assert w_par[0] == 0.0 and abs(w_perp[0]) == 8.0
    # |W_perp| + eps <= rho_perp V_A = 9: on the boundary it passes, just beyond it fails
    assert reachable_robust(w_par, w_perp, np.array([1.0]), VA, 0.75)[0]
    assert not reachable_robust(w_par, w_perp, np.array([1.0 + 1e-9]), VA, 0.75)[0]
    # V_G - eps_v > 0 (strict)
    w_par, w_perp = decompose(np.array([[-11.0, 0.0]]), NORTH)
    assert reachable_robust(w_par, w_perp, np.array([0.999]), VA, 0.75)[0]
    assert not reachable_robust(w_par, w_perp, np.array([1.0]), VA, 0.75)[0]
    # physically flyable without margins, but not at the margin
    assert reachable_nominal(*decompose(np.array([[0.0, 10.0]]), NORTH), VA, 0.5)[0]


def test_unflyable_edges_have_infinite_energy():
    ee, _ = energy_of([-12.5, 0.0])
    assert math.isinf(ee.energy_wh[0]) and math.isinf(ee.lipschitz_wh_per_m_s[0])
    ee, _ = energy_of([0.0, 12.5])
    assert math.isinf(ee.energy_wh[0])
    assert math.isnan(ground_speed_m_s(np.array([0.0]), np.array([12.5]), VA)[0])


def test_met_convention_from_direction():
    # a wind FROM 270 deg (west) blows toward the east
    v = wind_from_met(np.array([10.0]), np.array([270.0]))[0]
    assert v == pytest.approx([0.0, 10.0], abs=1e-12)


def test_penalty_margin_and_feasibility_expression():
    u = uncertainty_penalty(np.array([2.0]), np.array([10.0]), np.array([[3.0, 4.0]]), np.array([[0.0, 0.0]]),
                            0.5, 0.01, 0.2)
    assert u[0] == pytest.approx(0.5 * 2 + 0.01 * 10 + 0.2 * 5.0)
    es = adaptive_margin_wh(10.0, np.array([1.5]), 2.0, 0.5, 2.0, 1.0, 2.0)
    assert es[0] == pytest.approx(10 + 3 + 2 + 1)
    assert feasibility_margin_wh(80.0, 5.0, 30.0, 16.0, 1.0) == pytest.approx(28.0)


vec = st.tuples(st.floats(-14, 14), st.floats(-14, 14))


def _disk_samples(w, eps, seed, k_ring=720, k_in=256):
    """Dense samples of the eps disk around w: the boundary circle (where a convex maximum lives) and the inside."""
    rng = np.random.default_rng(seed)
    ang = np.concatenate([np.linspace(0, 2 * math.pi, k_ring, endpoint=False), rng.uniform(0, 2 * math.pi, k_in)])
    rad = np.concatenate([np.full(k_ring, eps), eps * np.sqrt(rng.uniform(0, 1, k_in))])
    return np.asarray(w)[None, :] + np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=1)


def _energies(points, length, unit, t):
    k = points.shape[0]
    return edge_energy(np.full(k, length), np.repeat(unit, k, 0), points, np.zeros(k), t, VA, 1e-9)


def polygon_bound_violations(de_w_wh, e0, length, unit, w, eps, t, seed, radius_factor=POLY_R):
    """(below, above): how far the bound falls below the sampled worst case of E over the disk (must be
    <= 0), and how far it exceeds it beyond the stated slack (must be <= 0). The slack: the polygon lies
    within radius R eps, so the over-bound is at most (R - 1) eps times the largest |grad E| on the
    annulus eps <= |W - W_hat| <= R eps (mean-value theorem along the ray; 5 % for the sampling of both)."""
    pts = _disk_samples(w, eps, seed)
    e = _energies(pts, length, unit, t).energy_wh
    assert np.all(np.isfinite(e))
    sampled = float(np.max(np.abs(e - e0)))
    ang = np.linspace(0, 2 * math.pi, 360, endpoint=False)
    ring = [np.asarray(w)[None, :] + (eps * f) * np.stack([np.cos(ang), np.sin(ang)], axis=1)
            for f in np.linspace(1.0, radius_factor, 4)]
    g_max = float(np.max(_energies(np.concatenate(ring), length, unit, t).grad_norm_wh_per_m_s))
    slack = (radius_factor - 1.0) * eps * g_max
    return sampled - de_w_wh, de_w_wh - (sampled + 1.05 * slack + 1e-9 * (1 + sampled))


@settings(max_examples=300, deadline=None, derandomize=True)
@given(length=st.floats(50, 5000), heading=st.floats(0, 2 * math.pi), w=vec, eps=st.floats(0.0, 3.0),
       payload=st.sampled_from([0.0, 0.25, 0.5]), seed=st.integers(0, 2**31 - 1))
def test_polygon_bound_is_the_worst_case_over_the_disk(length, heading, w, eps, payload, seed):
    """Property (a): dE_W >= |E(W) - E(W_hat)| for every sampled W in the eps_W disk, and dE_W exceeds the
    sampled worst case by at most the stated polygon slack; L_E is its slope dE_W / eps_W."""
    unit = np.array([[math.cos(heading), math.sin(heading)]])
    ee, t = energy_of(list(w), length=length, eps=eps, payload=payload, unit=unit)
    de_w = float(ee.de_w_wh[0])
    if not math.isfinite(de_w):
        return
    if eps == 0.0:
        assert de_w == 0.0 and ee.lipschitz_wh_per_m_s[0] == 0.0
        return
    assert ee.lipschitz_wh_per_m_s[0] == pytest.approx(de_w / eps, rel=1e-12)
    below, above = polygon_bound_violations(de_w, ee.energy_wh[0], length, unit, w, eps, t, seed)
    assert below <= 1e-12 * (1 + de_w), f"bound {de_w} below the sampled worst case by {below}"
    assert above <= 0.0, f"bound {de_w} above the sampled worst case beyond the slack by {above}"
    # the slowest certified ground speed is a lower bound on V_G over the disk
    pts = _disk_samples(w, eps, seed, k_ring=360, k_in=64)
    vg = _energies(pts, length, unit, t).ground_speed_m_s
    assert ee.ground_speed_min_m_s[0] <= np.min(vg) + 1e-12


def test_polygon_bound_test_fails_on_an_inscribed_polygon():
    """The property above can fail: the polygon inscribed in the disk (vertices at eps, not R eps) misses
    the worst case between its vertices, and the check sees it."""
    t = power_terms(P, 0.5)
    unit = np.array([[1.0, 0.0]])
    misses = 0
    for wn, we, eps in ((-6.0, 1.0, 2.0), (-8.0, 3.0, 2.5), (4.0, -5.0, 3.0), (-3.0, 0.0, 1.0)):
        ee, _ = energy_of([wn, we], eps=eps, payload=0.5)
        # the same vertex maximum with the vertex radius eps instead of R eps
        pts = np.asarray([wn, we])[None, :] + eps * np.stack([POLY_COS, POLY_SIN], axis=1) @ np.array(
            [[0.0, 1.0], [1.0, 0.0]])  # unit north: par = north, perp = east
        inscribed = float(np.max(_energies(pts, 1200.0, unit, t).energy_wh) - ee.energy_wh[0])
        below, _ = polygon_bound_violations(inscribed, ee.energy_wh[0], 1200.0, unit, [wn, we], eps, t, 0)
        misses += below > 1e-9
        below_ok, above_ok = polygon_bound_violations(float(ee.de_w_wh[0]), ee.energy_wh[0], 1200.0, unit,
                                                      [wn, we], eps, t, 0)
        assert below_ok <= 1e-12 and above_ok <= 0.0
    assert misses >= 3


def test_edge_energy_is_convex_in_the_wind_where_flyable():
    """The polygon bound rests on convexity of E(W): the Hessian is positive semi-definite on a dense grid."""
    h = 1e-3
    for payload in (0.0, 0.5):
        t = power_terms(P, payload)
        xs, ys = np.meshgrid(np.linspace(-11, 20, 160), np.linspace(-11.8, 11.8, 160))

        def e(x, y):
            r = VA * VA - y * y
            vg = np.sqrt(np.maximum(r, 0.0)) + x
            return (t.p_nominal_w + t.a_par_w_per_m2s2 * x * x + t.a_perp_w_per_m2s2 * y * y) / vg

        ok = (np.sqrt(np.maximum(VA * VA - (np.abs(ys) + h) ** 2, 0)) + xs - h > 0.3)
        fxx = (e(xs + h, ys) - 2 * e(xs, ys) + e(xs - h, ys)) / h**2
        fyy = (e(xs, ys + h) - 2 * e(xs, ys) + e(xs, ys - h)) / h**2
        fxy = (e(xs + h, ys + h) - e(xs + h, ys - h) - e(xs - h, ys + h) + e(xs - h, ys - h)) / (4 * h * h)
        assert np.all(fxx[ok] > 0) and np.all(fyy[ok] > 0)
        assert np.all((fxx * fyy - fxy**2)[ok] >= -1e-6 * (fxx * fyy)[ok])


@settings(max_examples=200, deadline=None, derandomize=True)
@given(w=vec, heading=st.floats(0, 2 * math.pi))
def test_analytic_gradient_matches_finite_differences(w, heading):
    unit = np.array([[math.cos(heading), math.sin(heading)]])
    ee, t = energy_of(list(w), unit=unit)
    if not math.isfinite(ee.energy_wh[0]) or ee.ground_speed_m_s[0] < 1.0 or abs(ee.w_perp_m_s[0]) > 11.0:
        return
    h = 1e-5
    pts = np.array([w]) + np.array([[h, 0], [-h, 0], [0, h], [0, -h]])
    e = edge_energy(np.full(4, 1200.0), np.repeat(unit, 4, 0), pts, np.zeros(4), t, VA, 1e-9).energy_wh
    g = np.array([(e[0] - e[1]) / (2 * h), (e[2] - e[3]) / (2 * h)])
    assert np.linalg.norm(g) == pytest.approx(ee.grad_norm_wh_per_m_s[0], rel=1e-4, abs=1e-8)


# ------------------------------------------------------------------ the structured (shared-error) path bound

def _sampled_shared_worst(length, unit, wind, eps, shared, groups, n_shared=360, n_own=240):
    """max over d on the shared disk's boundary of the sum over edges of each edge's max over its own disk's
    boundary (dense sampling; the exact worst case lies on both boundaries by convexity)."""
    a = np.linspace(0, 2 * math.pi, n_shared, endpoint=False)
    b = np.linspace(0, 2 * math.pi, n_own, endpoint=False)
    d = shared * np.stack([np.cos(a), np.sin(a)], axis=1)             # (A, 2)
    own_dir = np.stack([np.cos(b), np.sin(b)], axis=1)                 # (B, 2)
    tot = np.zeros(n_shared)
    for edges, t in groups:
        for k in edges:
            pts = (wind[k][None, None, :] + d[:, None, :] + (eps[k] - shared) * own_dir[None, :, :]).reshape(-1, 2)
            e = _energies(pts, length[k], unit[k:k + 1], t).energy_wh
            if not np.all(np.isfinite(e)):
                return math.inf
            tot += e.reshape(n_shared, n_own).max(axis=1)
    return float(tot.max())


@settings(max_examples=25, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 5), speed=st.floats(0.0, 9.0), shared=st.floats(0.0, 2.0))
def test_shared_path_bound_is_the_worst_case_of_the_path_sum(seed, n, speed, shared):
    """Sound against dense sampling of the structured set, within the polygon slack of it, never above the
    sum of the per-edge bounds (one shared error cannot be worst on every edge at once)."""
    from agent.core.energy import shared_path_bound_wh

    rng = np.random.default_rng(seed)
    m = 2 * n
    heading = rng.uniform(0, 2 * math.pi, m)
    heading[n:] = heading[:n][::-1] + math.pi          # out and back: a headwind out is a tailwind back
    unit = np.stack([np.cos(heading), np.sin(heading)], axis=1)
    length = rng.uniform(200, 3000, m)
    th = rng.uniform(0, 2 * math.pi)
    wind = speed * np.array([math.cos(th), math.sin(th)]) + rng.normal(0, 0.5, (m, 2))
    eps = shared + rng.uniform(0.0, 1.5, m)
    groups = [(np.arange(n), power_terms(P, 0.5)), (np.arange(n, m), power_terms(P, 0.0))]
    bound = shared_path_bound_wh(length, unit, wind, eps, shared, groups, VA)
    per_edge = sum(float(np.sum(edge_energy(length[e], unit[e], wind[e], eps[e], t, VA, 1e-9).energy_wh
                                + edge_energy(length[e], unit[e], wind[e], eps[e], t, VA, 1e-9).de_w_wh))
                   for e, t in groups)
    if not math.isfinite(bound):
        return
    sampled = _sampled_shared_worst(length, unit, wind, eps, shared, groups)
    assert bound >= sampled - 1e-9 * (1 + sampled)
    assert bound <= per_edge * (1 + 1e-12) + 1e-12
    # tight up to the polygons: every vertex lies on the circle of radius x POLY_R (3.5 % over), so the bound
    # is at most the sampled worst case over the disks grown by that factor (a relative slack is wrong near
    # a stall, where E is steep in the wind: seed 0, n 1, 7 m/s, shared 2 is 3.2 % above the plain disks)
    from agent.core.energy import POLY_R

    grown = _sampled_shared_worst(length, unit, wind, eps * POLY_R, shared * POLY_R, groups)
    assert bound <= grown * (1 + 0.005) + 1e-6


def test_shared_path_bound_test_fails_when_the_own_deviation_is_dropped():
    """The check above can fail: a bound that keeps only the shared error (each edge's own radius dropped)
    falls below the sampled worst case."""
    from agent.core.energy import shared_path_bound_wh

    rng = np.random.default_rng(4)
    unit = np.array([[1.0, 0.0], [-1.0, 0.0]])
    length = np.array([2000.0, 2000.0])
    wind = np.array([[-5.0, 2.0], [-5.0, 2.0]])
    eps = np.array([2.0, 2.5])
    groups = [(np.array([0]), power_terms(P, 0.5)), (np.array([1]), power_terms(P, 0.0))]
    sampled = _sampled_shared_worst(length, unit, wind, eps, 0.8, groups)
    weak = shared_path_bound_wh(length, unit, wind, np.full(2, 0.8), 0.8, groups, VA)  # own radius 0
    good = shared_path_bound_wh(length, unit, wind, eps, 0.8, groups, VA)
    assert weak < sampled - 1e-3 < good
    assert rng is not None


def test_shared_route_kernel_equals_the_numpy_reference():
    """kernels.shared_route_need on an out-and-back chain = energy.shared_path_bound_wh plus the return tail."""
    from agent.core.energy import shared_path_bound_wh
    from agent.core.graph import EdgeWind, compile_graph, pay_coef_array, update_edges
    from agent.core.kernels import shared_route_need

    rng = np.random.default_rng(2)
    n = 6
    ne = np.cumsum(rng.uniform(300, 900, (n, 2)), axis=0)
    src = np.concatenate([np.arange(n - 1), np.arange(1, n)])
    dst = np.concatenate([np.arange(1, n), np.arange(n - 1)])
    g = compile_graph(ne, src, dst, np.array([0]))
    mean = np.tile([3.0, -4.0], (g.n_edges, 1)) + rng.normal(0, 0.4, (g.n_edges, 2))
    shared = 0.7
    w = EdgeWind(mean, shared + rng.uniform(0, 1.2, g.n_edges), np.zeros(g.n_edges), mean, eps_shared_m_s=shared)
    hhop = np.array([1, 2, 3, 4, 5, -1], np.int64)       # toward the customer n - 1
    hnedge = np.array([g.edge_id(i, i + 1) for i in range(n - 1)] + [-1], np.int64)
    ret_hop = np.array([-1, 0, 1, 2, 3, 4], np.int64)    # back to the depot 0
    st0 = update_edges(g, w, P, 0.0)
    ret = [g.edge_id(i, i - 1) for i in range(n - 1, 0, -1)]
    tail = 1.25
    e_ret_goal = float(np.sum(st0.robust_energy_wh[ret])) + tail
    coef = np.concatenate([pay_coef_array(P, 0.5), pay_coef_array(P, 0.0)])
    best = g.edge_id(0, 1)
    got = shared_route_need(best, n - 1, g.out_ptr.astype(np.int64), g.dst.astype(np.int64), hhop, hnedge, ret_hop,
                            st0.robust_energy_wh, e_ret_goal, g.length_m, g.unit_ne, mean, w.eps_m_s, shared, coef,
                            0, 1, VA)
    route = [best] + [int(hnedge[v]) for v in range(1, n - 1)]
    want = shared_path_bound_wh(g.length_m, g.unit_ne, mean, w.eps_m_s, shared,
                                [(route, power_terms(P, 0.5)), (ret, power_terms(P, 0.0))], VA) + tail
    assert got == pytest.approx(want, rel=1e-12)
    st1 = update_edges(g, w, P, 0.5)
    assert got < float(np.sum(st1.robust_energy_wh[route])) + e_ret_goal   # tighter than the per-edge sum


def test_structure_function_covers_the_calibration_and_is_sublinear():
    from agent.core.wind import StructureFunction

    sf = StructureFunction(age_q_m2_s3=0.0)
    r = sf.radius_m_s([0.5, 1.0, 2.0, 4.0])
    # configs/estimator.toml [fleet_wind]: 95th percentiles 0.45-0.50 /km (<= 1 km), 0.37 /km (2 km), 0.24 /km (4 km)
    assert r[1] >= 0.50 and r[2] >= 0.37 * 2 and r[3] >= 0.24 * 4
    assert r[3] / 4.0 < r[1] / 1.0   # sublinear beyond 1 km
    assert np.all(StructureFunction().radius_m_s([1.0, 4.0]) > r[[1, 3]])   # the age term adds


def test_edge_wind_shared_radius_is_checked():
    from agent.core.errors import InputError
    from agent.core.graph import EdgeWind

    w = EdgeWind.uniform(3, (1.0, 0.0), 0.5)
    w.validate(3)
    import dataclasses
    with pytest.raises(InputError, match="eps_shared_m_s: 0.8 exceeds edge 0"):
        dataclasses.replace(w, eps_shared_m_s=0.8).validate(3)
    with pytest.raises(InputError, match="eps_shared_m_s"):
        dataclasses.replace(w, eps_shared_m_s=float("nan")).validate(3)


def test_local_edge_wind_marks_the_shared_error_and_grows_with_distance():
    from agent.core.planners.fleet import local_edge_wind
    from agent.core.wind import StructureFunction
    from tests.agent.core.graphs import knn_graph

    g = knn_graph(30, 1)
    lin = local_edge_wind(g, (3.0, 4.0), 0.8, 2.0, (0.0, 0.0))
    assert lin.eps_shared_m_s == 0.8 and np.all(lin.eps_m_s >= 0.8)
    lin.validate(g.n_edges)
    sf = StructureFunction()
    st_ = local_edge_wind(g, (3.0, 4.0), 0.8, 2.0, (0.0, 0.0), structure=sf, variability_m_s=0.6)
    assert st_.eps_shared_m_s == pytest.approx(1.0)           # eps_W and the measured variability in quadrature
    assert local_edge_wind(g, (3.0, 4.0), 0.8, 2.0, (0.0, 0.0), structure=sf).eps_shared_m_s == \
        pytest.approx(0.8 * 2 ** 0.5)                           # none measured: eps_W stands in for it
    mid = 0.5 * (g.ne_m[g.src] + g.ne_m[g.dst])
    d = np.hypot(mid[:, 0], mid[:, 1])
    order = np.argsort(d)
    assert np.all(np.diff(st_.eps_m_s[order]) >= -1e-12)
    st_.validate(g.n_edges)


def test_hover_power_bound_covers_every_wind_in_the_in_edges_disks():
    """P_h(|W|) has one minimum in V (so interval ends bound it), and the node bound covers dense samples
    of every in-edge's disk; the still-air hover power is its value at V = 0."""
    from agent.core.energy import hover_bound_w, hover_coefficients, hover_power_w, hover_power_wind_w
    from agent.core.graph import EdgeWind
    from tests.agent.core.graphs import knn_graph

    for payload in (0.0, 0.5):
        c = hover_coefficients(P, payload)
        v = np.linspace(0, 25, 2501)
        d = np.sign(np.diff(hover_power_wind_w(c, v)))
        assert np.count_nonzero(np.diff(d)) == 1                       # decreasing, then increasing
        assert float(hover_power_wind_w(c, 0.0)) == pytest.approx(hover_power_w(P, payload), rel=1e-12)
    g = knn_graph(30, 3)
    rng = np.random.default_rng(3)
    mean = rng.normal(0, 6, (g.n_edges, 2))
    w = EdgeWind(mean, rng.uniform(0, 3, g.n_edges), np.zeros(g.n_edges), mean)
    nodes = np.arange(g.n_nodes)
    bound = hover_bound_w(g, w, P, 0.5, nodes)
    c = hover_coefficients(P, 0.5)
    ang = np.linspace(0, 2 * math.pi, 90, endpoint=False)
    for v in nodes.tolist():
        for k in np.flatnonzero(g.dst == v).tolist():
            for r in (0.0, 0.5, 1.0):
                pts = mean[k] + r * w.eps_m_s[k] * np.stack([np.cos(ang), np.sin(ang)], axis=1)
                assert np.all(hover_power_wind_w(c, np.hypot(pts[:, 0], pts[:, 1])) <= bound[v] * (1 + 1e-12))
