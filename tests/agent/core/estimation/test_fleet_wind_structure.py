"""The fleet wind map's structured claim (issue 11 items 1-2): a shared error eps_shared_m_s only as far as one
vector really is common to every edge, and an arrival age term from the deciding UAV.

The Monte Carlo tests sample the map's own error model, written out here independently of the map's code: each
source's own error n_o (filter variance + felt variance, felt errors correlated exp(-d / felt_length_m)), the
mean field at the sources and the edges as one fractional Brownian field (per-axis variogram s^2 d_km^2H), and
the mean wind's random walk until the UAV reaches each edge (q_a t_a, one walk: covariance q_a min(t_a, t_a')).
The estimate is the map's (its weights, checked against its mean); each edge's error is sum_o w_eo n_o + the
field and walk increments.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest

from agent.core.errors import InputError
from agent.core.estimation.fleet_wind import FleetWindMap, WindObservation
from agent.core.estimation.params import FleetWindParams, chi2_2dof
from agent.core.graph import EdgeWind

CONF = 0.95
TOL = 0.015                     # Monte Carlo slack: 10000 draws, sd of a 95 % rate 0.0022 (min over ~30 edges)
CLUSTER = [(0.0, 0.0), (400.0, 0.0), (0.0, 400.0)]
WIND = (5.0, 0.0)


def _map(cluster=CLUSTER, params=None, v=0.05, winds=None):
    m = FleetWindMap(params or FleetWindParams(), confidence=CONF)
    winds = winds or [WIND] * len(cluster)
    for i, ((n, e), (wn, we)) in enumerate(zip(cluster, winds)):
        assert m.add(WindObservation(f"uav{i}", 100.0, n, e, wn, we, v, 1.0))
    return m


def _points(seed, n=30, lo=0.0, hi=5000.0):
    rng = np.random.default_rng(seed)
    d = rng.uniform(lo, hi, n)
    th = rng.uniform(0.0, 2 * np.pi, n)
    return np.stack([d * np.cos(th), d * np.sin(th)], axis=1)


def _sample_errors(m: FleetWindMap, pts, from_ne, n_draws: int, seed: int, v=0.05):
    """(own errors n (N, O, 2), edge errors err (N, M, 2), weights (M, O)) under the model (module docstring).
    Every source fresh (age 0) with equal wind, so the felt variance is one value and b = 1."""
    p = m.params
    f = m.fusion(pts, 100.0, from_ne_m=from_ne)
    obs = m.observations()
    assert f.weights.shape[1] == len(obs)           # one trail slot per source here: ids = sources
    src = np.array([(o.north_m, o.east_m) for o in obs])
    wv = np.array([(o.wind_n_m_s, o.wind_e_m_s) for o in obs])
    np.testing.assert_allclose(f.mean, f.weights @ wv, atol=1e-9)      # the estimate is sum_o w_eo W_o
    np.testing.assert_allclose(f.weights.sum(axis=1), 1.0, atol=1e-9)
    assert np.all(f.disagreement == 1.0)
    F = (p.felt_sigma_frac * math.hypot(*WIND)) ** 2
    dso = np.hypot(src[:, None, 0] - src[None, :, 0], src[:, None, 1] - src[None, :, 1])
    own = F * np.exp(-dso / p.felt_length_m) + np.eye(len(obs)) * v
    # the field at sources and points (Levy fBm anchored at the origin) and the arrival walk
    allp = np.concatenate([src, pts]) / 1000.0
    r2h = np.hypot(allp[:, 0], allp[:, 1]) ** (2 * p.distance_hurst)
    dd = np.hypot(allp[:, None, 0] - allp[None, :, 0], allp[:, None, 1] - allp[None, :, 1]) ** (2 * p.distance_hurst)
    field_cov = 0.5 * p.distance_sigma_m_s_at_1km ** 2 * (r2h[:, None] + r2h[None, :] - dd)
    ta = np.hypot(pts[:, 0] - from_ne[0], pts[:, 1] - from_ne[1]) / p.arrival_speed_m_s
    walk_cov = p.arrival_age_q_m2_s3 * np.minimum(ta[:, None], ta[None, :])
    rng = np.random.default_rng(seed)
    chol = lambda c: np.linalg.cholesky(c + 1e-10 * np.eye(c.shape[0]))     # noqa: E731
    n = np.einsum("ij,njc->nic", chol(own), rng.normal(size=(n_draws, len(obs), 2)))
    fld = np.einsum("ij,njc->nic", chol(field_cov), rng.normal(size=(n_draws, allp.shape[0], 2)))
    walk = np.einsum("ij,njc->nic", chol(walk_cov), rng.normal(size=(n_draws, pts.shape[0], 2)))
    k = len(obs)
    # error at point e: sum_o w_eo (truth(x_o) + n_o) - (truth(e) + walk_e)
    err = (np.einsum("mo,noc->nmc", f.weights, n + fld[:, :k]) - fld[:, k:] - walk)
    return f, n, err


def _rates(ew: EdgeWind, d, err):
    """Coverage of each part of the structured claim: |d| <= s (d: the claimed shared vector, None = not
    checked), each edge's |err - d| <= eps - s, each edge's |err| <= eps, and for every pair of edges the
    witness-free necessary condition |err_e - err_e'| <= (eps_e - s) + (eps_e' - s)."""
    s = ew.eps_shared_m_s
    eps = ew.eps_m_s
    out = {"edge": float(np.min(np.mean(np.hypot(*err.transpose(2, 0, 1)) <= eps[None, :], axis=0)))}
    if d is not None:
        out["shared"] = float(np.mean(np.hypot(d[:, 0], d[:, 1]) <= s))
        rem = err - d[:, None, :]
        out["own"] = float(np.min(np.mean(np.hypot(rem[..., 0], rem[..., 1]) <= (eps - s)[None, :], axis=0)))
    M = eps.size
    i, j = np.array(list(itertools.combinations(range(M), 2))).T
    diff = err[:, i] - err[:, j]
    ok = np.hypot(diff[..., 0], diff[..., 1]) <= (eps[i] - s + eps[j] - s)[None, :]
    out["pair"] = float(np.min(ok.mean(axis=0)))
    return out


def _edge_wind(m: FleetWindMap, f, alpha=None) -> EdgeWind:
    eps, s = m.radii(f, alpha)
    n = eps.size
    ew = EdgeWind(f.mean, eps, f.tau, f.mean.copy(), s)
    ew.validate(n)                                   # eps_shared <= every edge's eps_W
    return ew


@pytest.mark.parametrize("seed,lo,a", [(1, 0.0, 0.25), (2, 0.0, 1.0), (3, 2000.0, 1.0), (4, 0.0, 0.5)])
def test_structured_claim_covers_under_the_model(seed, lo, a):
    m = _map()
    pts = _points(seed, lo=lo)
    f, n, err = _sample_errors(m, pts, (0.0, 0.0), 10000, seed)
    ew = _edge_wind(m, f, a)
    assert ew.eps_shared_m_s > 0.0                   # something is shared here: the test can see the claim
    assert np.all(f.shared_weights >= 0.0) and np.all(f.shared_weights <= f.weights.min(axis=0) + 1e-12)
    d = a * np.einsum("o,noc->nc", f.shared_weights, n)          # the one vector common to every edge
    r = _rates(ew, d, err)
    for part in ("shared", "own", "edge", "pair"):
        assert r[part] >= CONF - TOL, (part, r)
    # the shared radius is the claim's variance, not a loose bound: |d| is inside it at about the confidence
    assert r["shared"] <= CONF + TOL, r


def test_over_claimed_shared_radius_fails():
    """Regression: the shared radius from the LARGEST weight of each source (c = max_e w instead of min_e w),
    on the same disks, claims the edges near uav0 and near uav1 share their sources' own errors: it fails."""
    m = _map()
    pts = np.concatenate([_points(5), [[30.0, 20.0], [420.0, -10.0], [-20.0, 430.0]]])
    f, n, err = _sample_errors(m, pts, (0.0, 0.0), 10000, 5)
    good = _edge_wind(m, f, 1.0)
    r_good = _rates(good, np.einsum("o,noc->nc", f.shared_weights, n), err)
    assert min(r_good.values()) >= CONF - TOL, r_good
    p = m.params
    F = (p.felt_sigma_frac * math.hypot(*WIND)) ** 2
    src = np.array(CLUSTER)
    dso = np.hypot(src[:, None, 0] - src[None, :, 0], src[:, None, 1] - src[None, :, 1])
    own = F * np.exp(-dso / p.felt_length_m) + np.eye(3) * 0.05
    cmax = np.maximum(f.weights.max(axis=0), 0.0)
    s_over = min(math.sqrt(chi2_2dof(CONF) * cmax @ own @ cmax), float(good.eps_m_s.min()))
    assert s_over > good.eps_shared_m_s
    bad = dataclasses.replace(good, eps_shared_m_s=s_over)
    bad.validate(good.eps_m_s.size)                  # EdgeWind alone cannot tell: only the error model can
    r_bad = _rates(bad, None, err)
    assert r_bad["pair"] < CONF - 0.1, r_bad


def test_shared_radius_without_widening_the_disks_fails():
    """Regression: the same shared vector claimed on the unwidened disks (eps_W = k sqrt(var), own radius
    eps_W - s): radii add where variances add in quadrature, so the own deviation leaves its radius too often."""
    m = _map()
    pts = _points(12, lo=0.0)
    f, n, err = _sample_errors(m, pts, (0.0, 0.0), 10000, 12)
    good = _edge_wind(m, f, 1.0)
    d = np.einsum("o,noc->nc", f.shared_weights, n)
    narrow = dataclasses.replace(good, eps_m_s=np.sqrt(chi2_2dof(CONF) * f.var))
    narrow.validate(pts.shape[0])
    r = _rates(narrow, d, err)
    assert r["own"] < CONF - 0.05, r
    assert _rates(good, d, err)["own"] >= CONF - TOL


def test_shared_weights_are_zero_where_a_point_has_no_data_or_a_source_is_not_fused():
    m = _map()
    pts = _points(6, n=10)
    assert m.fusion(pts, 100.0).var_shared > 0.0
    # no observation reaches the points (all older than max_age_s: zero wind, no_data_sigma): nothing is shared
    stale = FleetWindMap(FleetWindParams(max_age_s=10.0), confidence=CONF)
    for o in m.observations():
        stale.add(o)
    f = stale.fusion(pts, 200.0)
    assert f.var_shared == 0.0 and np.all(f.shared_weights == 0.0)
    assert stale.edge_wind(_graph(pts), 200.0).eps_shared_m_s == 0.0
    one = FleetWindMap(FleetWindParams(k_nearest=2), confidence=CONF)    # each point fuses 2 of the 3 sources
    for o in m.observations():
        one.add(o)
    f2 = one.fusion(np.concatenate([pts, [[0.0, 5.0], [400.0, 5.0], [5.0, 400.0]]]), 100.0)
    used_everywhere = (f2.weights > 0).all(axis=0)
    assert np.all(f2.shared_weights[~used_everywhere] == 0.0)
    empty = FleetWindMap(confidence=CONF)
    ew = empty.edge_wind(_graph(pts), 100.0)
    assert ew.eps_shared_m_s == 0.0


def test_nothing_shared_keeps_the_old_radii_exactly():
    """alpha 0 (or a map whose points share no source) hands out k sqrt(var) unchanged and eps_shared 0."""
    m = _map()
    f = m.fusion(_points(7), 100.0)
    eps0, s0 = m.radii(f, 0.0)
    assert s0 == 0.0
    np.testing.assert_array_equal(eps0, np.sqrt(chi2_2dof(CONF) * f.var))
    eps1, s1 = m.radii(f, 1.0)
    assert s1 > 0.0 and np.all(eps1 >= eps0) and np.all(eps1 - s1 >= 0.0)
    with pytest.raises(InputError, match="alpha"):
        m.radii(f, 1.5)


def test_the_shipped_map_claims_nothing_and_a_configured_fraction_is_used():
    pts = _points(13)
    g = _graph(pts)
    m = _map()
    assert m.params.shared_fraction == 0.0
    ew = m.edge_wind(g, 100.0, from_ne_m=(0.0, 0.0))
    f = m.fusion(0.5 * (g.ne_m[g.src] + g.ne_m[g.dst]), 100.0, from_ne_m=(0.0, 0.0))
    assert ew.eps_shared_m_s == 0.0 and f.var_shared > 0.0
    np.testing.assert_array_equal(ew.eps_m_s, np.sqrt(chi2_2dof(CONF) * f.var))
    # edge_wind skips the decomposition when nothing is claimed: the fused wind itself is the same
    np.testing.assert_array_equal(ew.mean_ne_m_s, f.mean)
    np.testing.assert_array_equal(ew.tau_s, f.tau)
    half = _map(params=FleetWindParams(shared_fraction=0.5))
    ew2 = half.edge_wind(g, 100.0, from_ne_m=(0.0, 0.0))
    eps, s = half.radii(f, 0.5)
    assert ew2.eps_shared_m_s == s > 0.0
    np.testing.assert_array_equal(ew2.eps_m_s, eps)
    ew2.validate(g.n_edges)


@pytest.mark.parametrize("wind", [(5.0, 0.0), (6.0, 5.0)])
def test_claiming_the_shared_error_raises_a_there_and_back_bound(wind):
    """Why the shipped shared_fraction is 0: on there-and-back routes the structured worst case with the
    widened disks (one common d, own radius eps - s) is above the per-edge sum on the narrow disks. Only d's
    along-track part cancels between opposite legs; its crosswind part raises both (E is even in it), and E is
    convex in the headwind."""
    from agent.adapters.toml_config import load_model_params
    from agent.core.energy import edge_energy, power_terms, shared_path_bound_wh

    mp = load_model_params()
    terms, va = power_terms(mp, 0.0), mp.uav.airspeed_m_s
    m = _map(winds=[wind] * 3)
    rows = []
    for hd in range(0, 360, 30):                     # routes in every direction from uav0
        u = np.array([math.cos(math.radians(hd)), math.sin(math.radians(hd))])
        nodes = [u * 1000.0 * i for i in range(4)]
        a = np.array(nodes[:-1] + nodes[:0:-1])
        b = np.array(nodes[1:] + nodes[-2::-1])
        a = np.concatenate([a, _points(14, n=20) + [0.0, 0.0]])
        b = np.concatenate([b, a[6:] + [400.0, 0.0]])
        vec = b - a
        ln = np.hypot(vec[:, 0], vec[:, 1])
        f = m.fusion(0.5 * (a + b), 100.0, from_ne_m=(0.0, 0.0))
        route = [(np.arange(6), terms)]
        bounds = []
        for alpha in (0.0, 0.5, 1.0):
            eps, s = m.radii(f, alpha)
            nominal = float(edge_energy(ln, vec / ln[:, None], f.mean, eps, terms, va, 0.0).energy_wh[:6].sum())
            bounds.append(shared_path_bound_wh(ln, vec / ln[:, None], f.mean, eps, s, route, va) - nominal)
        rows.append(bounds)
    b = np.array(rows)                               # (heading, alpha 0 / 0.5 / 1): certified dE_W of the route
    assert np.all(b > 0.0)
    assert b[:, 0].sum() < b[:, 1].sum() < b[:, 2].sum(), b   # in sum over the directions it only costs ...
    assert np.sum(b[:, 1] > b[:, 0]) >= 9, b                  # ... and it costs on most routes (a cross-wind
    assert np.all(b[:, 2] > b[:, 0]), b                       # route may gain a little at alpha 0.5)


def _graph(pts):
    import types
    n = len(pts)
    ne = np.concatenate([np.asarray(pts) - [100.0, 0.0], np.asarray(pts) + [100.0, 0.0]])
    return types.SimpleNamespace(ne_m=ne, src=np.arange(n), dst=np.arange(n) + n, n_edges=n)


def test_arrival_age_term_grows_with_distance_from_the_deciding_uav():
    m = _map()
    pts = _points(10)
    base = m.fusion(pts, 100.0)
    org = (1000.0, -500.0)
    f = m.fusion(pts, 100.0, from_ne_m=org)
    p = m.params
    dist = np.hypot(pts[:, 0] - org[0], pts[:, 1] - org[1])
    np.testing.assert_allclose(f.var - base.var, p.arrival_age_q_m2_s3 * dist / p.arrival_speed_m_s, rtol=1e-9,
                               atol=1e-15)
    np.testing.assert_array_equal(f.mean, base.mean)             # the term widens, it does not move the estimate
    # zero q: the same as without a position; a larger q: every edge's radius grows, the farthest most
    z = FleetWindMap(dataclasses.replace(p, arrival_age_q_m2_s3=0.0), confidence=CONF)
    for o in m.observations():
        z.add(o)
    np.testing.assert_array_equal(z.fusion(pts, 100.0, from_ne_m=org).var, base.var)
    g = _graph(pts)
    e0 = m.edge_wind(g, 100.0).eps_m_s
    big = FleetWindMap(dataclasses.replace(p, arrival_age_q_m2_s3=0.01), confidence=CONF)
    for o in m.observations():
        big.add(o)
    e1 = big.edge_wind(g, 100.0, from_ne_m=org).eps_m_s
    assert np.all(e1 >= e0 - 1e-12)
    grow = e1 ** 2 - e0 ** 2
    assert np.corrcoef(dist, grow)[0, 1] > 0.9
    # the edge_wind position is the one used: the midpoints' distance
    mid = 0.5 * (g.ne_m[g.src] + g.ne_m[g.dst])
    np.testing.assert_allclose(mid, pts)


@pytest.mark.parametrize("bad", [(1.0,), (math.nan, 0.0), "x", (1.0, 2.0, 3.0)])
def test_bad_origin_is_an_error(bad):
    m = _map()
    with pytest.raises(InputError, match="from_ne_m"):
        m.fusion(_points(11, n=3), 100.0, from_ne_m=bad)


def test_bad_point_is_an_error():
    with pytest.raises(InputError, match="point 1"):
        _map().fusion([[0.0, 0.0], [math.inf, 0.0]], 100.0)


@pytest.mark.parametrize("field,value", [("arrival_age_q_m2_s3", -1e-4), ("arrival_speed_m_s", 0.0),
                                         ("arrival_speed_m_s", math.nan)])
def test_arrival_params_are_checked(field, value):
    with pytest.raises(Exception, match=field):
        FleetWindParams(**{field: value})
