"""Fleet wind map: inflation monotone in distance and age, a UAV dominates near itself, EdgeWind out, finite."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.core.estimation.estimator import WindEstimate
from agent.core.errors import ConfigError
from agent.core.estimation.params import FleetWindParams
from agent.core.estimation.fleet_wind import FleetWindMap, WindObservation
from agent.core.graph import EdgeWind
from tests.agent.core.graphs import knn_graph


def obs(src="uav0", t=0.0, n=0.0, e=0.0, wn=5.0, we=0.0, var=0.1, tau=1.0):
    return WindObservation(src, t, n, e, wn, we, var, tau)


def estimate(wn, we, var=0.1, tau=1.0, converged=True):
    eps = math.sqrt(-2 * math.log(0.05) * var)
    return WindEstimate(10.0, wn, we, var, 0.0, var, eps, tau, ("drag",), converged, 10)


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.floats(0.0, 10.0), st.floats(0.0, 2e4), st.floats(0.0, 2e4), st.floats(0.0, 3600.0),
       st.floats(0.0, 3600.0))
def test_inflation_is_monotone_in_distance_and_age(var, d1, d2, a1, a2):
    m = FleetWindMap()
    (d1, d2), (a1, a2) = sorted((d1, d2)), sorted((a1, a2))
    v = m.inflated_variance(var, [d1, d2, d1, d2], [a1, a1, a2, a2])
    assert v[0] <= v[1] and v[0] <= v[2] and v[1] <= v[3] and v[2] <= v[3]
    assert v[0] >= var


def test_one_observation_eps_and_tau_grow_with_distance_and_age():
    m = FleetWindMap()
    m.add(obs(t=100.0, tau=2.0))
    pts = np.array([[0.0, d] for d in (0.0, 100.0, 500.0, 1000.0, 3000.0, 10000.0)])
    _, var0, tau0 = m.at_points(pts, 100.0)
    assert np.all(np.diff(var0) > 0) and np.all(np.diff(tau0) > 0)
    felt = (m.params.felt_sigma_frac * 5.0) ** 2                     # mean-vs-felt: (f |W|)^2, |W| = 5
    assert math.isclose(var0[0], 0.1 + felt) and math.isclose(tau0[0], 2.0)
    prev_var, prev_tau = var0, tau0
    for t in (110.0, 200.0, 1000.0):
        _, var, tau = m.at_points(pts, t)
        assert np.all(var > prev_var) and np.all(tau > prev_tau)
        prev_var, prev_tau = var, tau
    p = m.params
    assert math.isclose(tau0[3], 2.0 + p.tau_per_km_s * 1.0)
    assert math.isclose(var0[3], 0.1 + felt + p.distance_sigma_m_s_at_1km ** 2)   # 1 km: s^2 1^(2H)


@pytest.mark.parametrize("felt", [dict(felt_sigma_frac=0.0), dict(felt_shared=1.0)])
@settings(max_examples=60, deadline=None, derandomize=True)
@given(st.lists(st.tuples(st.floats(-5e3, 5e3), st.floats(-5e3, 5e3), st.floats(0.01, 4.0),
                          st.floats(0.0, 600.0)), min_size=1, max_size=8),
       st.integers(0, 7), st.floats(1.0, 5e3), st.floats(0.0, 600.0))
def test_fused_eps_grows_when_an_observation_moves_away_or_ages(felt, sources, which, extra_m, extra_s):
    """With agreeing sources (no Birge inflation) the fused variance at a point is monotone in each
    observation's distance from that point and in its age. The felt errors' correlation is held fixed
    (none, or fully shared): decorrelating with distance (felt_length_m), two sources moved apart feel
    different gusts and average better, the one term that improves as they separate."""
    which %= len(sources)

    def fused(dr=0.0, age=0.0):
        m = FleetWindMap(FleetWindParams(k_nearest=len(sources), **felt))
        for i, (n, e, v, a) in enumerate(sources):
            if i == which:                   # move it radially away from the query point (the origin)
                r = math.hypot(n, e)
                un, ue = (n / r, e / r) if r > 0 else (1.0, 0.0)
                n, e, a = n + dr * un, e + dr * ue, a + age
            m.add(obs(f"u{i}", 1000.0 - a, n, e, var=v))
        return m.at_points([[0.0, 0.0]], 1000.0)[1][0]

    base = fused()
    # to 10 %: moving or ageing one source also changes its shared (spatial, age) covariance with the others,
    # which can lower the GLS variance a little. The fusion before the felt term did the same (its strict form
    # of this test passed on its examples only): six sources at 0 / 686 / 108 m north (v 3, .25, 1, 1, 1, .25;
    # ages 0, 0, 53, 0, 28, 53 s), the 108 m one moved 583 m on: 0.21174 -> 0.20962 (-1.0 %); the worst of
    # 1,500 random cases -2.4 %, hypothesis found -4 %
    assert fused(dr=extra_m) >= base * (1 - 0.1)
    assert fused(age=extra_s) >= base * (1 - 0.1)


def _three_sources(params, w1=(6.0, 2.0), w_mast=(5.0, 2.0)):
    m = FleetWindMap(params)
    assert m.observe("uav0", 10.0, (0.0, 0.0), estimate(8.0, 0.0))
    assert m.observe("uav1", 10.0, (3000.0, 0.0), estimate(*w1))
    assert m.observe_anemometer(10.0, (0.0, 6000.0), w_mast, 0.5)
    return m.at_points([[20.0, 0.0], [2980.0, 10.0]], 10.0)


def test_a_uavs_own_estimate_dominates_near_it():
    """Without the mean-vs-felt term (each estimate = the mean wind up to its filter's sigma) and with sources
    that differ as the structure function allows (no disagreement factor), a UAV's own estimate carries ~85 %
    of the weight 20 m away (sqrt structure: 0.07 m/s of spatial sigma there)."""
    mean, var, _ = _three_sources(FleetWindParams(felt_sigma_frac=0.0), (7.5, 0.5), (5.6, 0.2))
    diff = math.hypot(0.5, -0.5)
    assert np.hypot(*(mean[0] - (8.0, 0.0))) < 0.15 * diff
    assert np.hypot(*(mean[1] - (7.5, 0.5))) < 0.15 * diff
    assert var[0] < 0.1 and var[1] < 0.1


def test_disagreeing_sources_keep_their_weights_and_inflate_the_variance():
    """Sources 2-3 m/s apart over 3-6 km, more than the structure function allows: the own estimate still
    carries the weight near it (the GLS weights are the model's), and the variance is inflated by the
    disagreement factor on the sources' own errors (a conservative answer)."""
    mean, var, _ = _three_sources(FleetWindParams(felt_sigma_frac=0.0))
    _, var_agree, _ = _three_sources(FleetWindParams(felt_sigma_frac=0.0), (7.5, 0.5), (5.6, 0.2))
    diff = math.hypot(2.0, -2.0)
    assert np.hypot(*(mean[0] - (8.0, 0.0))) < 0.15 * diff
    assert np.hypot(*(mean[1] - (6.0, 2.0))) < 0.15 * diff
    assert np.all(var > 5.0 * var_agree)


def test_with_the_felt_term_a_uavs_own_estimate_still_weighs_most_near_it():
    """With it (f |W| = 0.96 m/s per axis at 8 m/s: the estimate follows the gusts it feels) the other
    sources' independent felt errors are worth averaging in, but the own estimate still weighs most."""
    p = FleetWindParams()
    mean, var, _ = _three_sources(p)
    for k, own, other in ((0, (8.0, 0.0), (6.0, 2.0)), (1, (6.0, 2.0), (8.0, 0.0))):
        assert np.hypot(*(mean[k] - own)) < np.hypot(*(mean[k] - other))
    assert var[0] < 0.1 + (p.felt_sigma_frac * 8.0) ** 2                # better than its own estimate alone
    assert var[0] > (p.felt_sigma_frac * 8.0) ** 2 / 3                  # ... but not by more than 3 sources


def test_disagreeing_sources_inflate_their_own_errors_only():
    p = FleetWindParams(felt_sigma_frac=0.0)
    agree, disagree = FleetWindMap(p), FleetWindMap(p)
    for m, w1 in ((agree, (8.0, 0.0)), (disagree, (0.0, 6.0))):
        m.add(obs("uav0", 10.0, 0.0, 0.0, 8.0, 0.0, 0.1))
        m.add(obs("uav1", 10.0, 3000.0, 0.0, *w1, 0.1))
    v_a = agree.at_points([[1500.0, 0.0]], 10.0)[1][0]
    v_d = disagree.at_points([[1500.0, 0.0]], 10.0)[1][0]
    sp = p.distance_sigma_m_s_at_1km ** 2 * 1.5 ** (2 * p.distance_hurst)
    V = 0.1 + sp
    # two equal, agreeing sources on opposite sides: their increments share nothing (d_kl = d_k + d_l)
    assert p.distance_hurst == 0.5 and math.isclose(v_a, V / 2)
    # disagreeing by 10 m/s (each 5 m/s from the mean): chi2(b) = 25 / (0.1 b + sp) = n - 1 = 1 solved for b,
    # so 0.1 b + sp = 25 and var = 25 / 2 (the fixed point reaches it from below)
    assert v_d == pytest.approx(12.5, rel=2e-3) and v_d <= 12.5 * (1 + 1e-9)
    # a far edge: the factor scales the sources' own errors, not the spatial term (scaling all of Sigma, as the
    # old Birge rule did, would give v_far x chi2(1) = v_far x 25 / V)
    far = [[1500.0, 8000.0]]
    va_far, vd_far = agree.at_points(far, 10.0)[1][0], disagree.at_points(far, 10.0)[1][0]
    assert vd_far > va_far + 10.0
    assert vd_far < 0.6 * va_far * 25.0 / V


def test_the_felt_term_is_per_source_and_averages_over_independent_sources():
    """Mean-vs-felt (f |W|)^2 per source: independent for sources far apart (it averages out), shared for
    co-located ones (exp(-d / felt_length_m)) and with felt_shared = 1 (it does not)."""
    def var(params, spread_m):
        m = FleetWindMap(params)
        for i in range(4):
            m.add(obs(f"u{i}", 10.0, spread_m * i, 0.0, 10.0, 0.0, 0.01))
        return m.at_points([[0.0, 0.0]], 10.0)[1][0]

    p = FleetWindParams(distance_sigma_m_s_at_1km=0.0, observation_age_q_m2_s3=0.0)
    f2 = (p.felt_sigma_frac * 10.0) ** 2
    one = FleetWindMap(p)
    one.add(obs("u0", 10.0, 0.0, 0.0, 10.0, 0.0, 0.01))
    assert one.at_points([[0.0, 0.0]], 10.0)[1][0] == pytest.approx(0.01 + f2)
    apart = var(p, 5000.0)                                            # exp(-33): independent
    assert apart == pytest.approx((0.01 + f2) / 4, rel=1e-6)
    together = var(p, 1.0)                                            # 1 m apart: one gust felt by all
    assert together > 0.95 * f2
    assert var(dataclasses.replace(p, felt_shared=1.0), 5000.0) == pytest.approx(f2 + 0.01 / 4, rel=1e-6)
    assert var(dataclasses.replace(p, felt_sigma_frac=0.0), 5000.0) == pytest.approx(0.01 / 4, rel=1e-6)


def test_edge_wind_for_a_graph_is_finite_and_keeps_the_previous_mean():
    g = knn_graph(80, seed=3)
    m = FleetWindMap()
    rng = np.random.default_rng(0)
    for i in range(5):
        for k in range(20):
            m.add(obs(f"uav{i}", 10.0 * k, *rng.uniform(-3000, 3000, 2), *rng.normal(4.0, 1.0, 2),
                      var=float(rng.uniform(0.05, 0.5)), tau=float(rng.uniform(0, 3))))
    w1 = m.edge_wind(g, 200.0)
    assert isinstance(w1, EdgeWind)
    w1.validate(g.n_edges)
    assert np.array_equal(w1.prev_mean_ne_m_s, w1.mean_ne_m_s)     # first step: nothing earlier
    m.add(obs("uav0", 205.0, 0.0, 0.0, 12.0, -3.0, 0.05))
    w2 = m.edge_wind(g, 210.0)
    w2.validate(g.n_edges)
    assert np.array_equal(w2.prev_mean_ne_m_s, w1.mean_ne_m_s)
    assert not np.array_equal(w2.mean_ne_m_s, w1.mean_ne_m_s)
    w2b = m.edge_wind(g, 210.0)                                      # same decision step again
    assert np.array_equal(w2b.prev_mean_ne_m_s, w1.mean_ne_m_s)
    w3 = m.edge_wind(g, 220.0)
    assert np.array_equal(w3.prev_mean_ne_m_s, w2b.mean_ne_m_s)
    assert np.all(w3.eps_m_s > 0) and np.all(w3.tau_s >= 0)
    # a new graph starts a new history
    g2 = knn_graph(30, seed=4)
    w4 = m.edge_wind(g2, 230.0)
    assert np.array_equal(w4.prev_mean_ne_m_s, w4.mean_ne_m_s) and w4.mean_ne_m_s.shape == (g2.n_edges, 2)


def test_no_data_unconverged_and_bad_observations():
    p = FleetWindParams()
    m = FleetWindMap(p)
    g = knn_graph(20, seed=1)
    w = m.edge_wind(g, 0.0)
    w.validate(g.n_edges)
    assert np.all(w.mean_ne_m_s == 0.0) and np.allclose(w.eps_m_s, math.sqrt(-2.0 * math.log(0.05)) * p.no_data_sigma_m_s)
    # the planner's confidence is an argument (configs/uav.toml [planner] confidence), not a fleet_wind key
    w90 = FleetWindMap(p, confidence=0.9).edge_wind(g, 0.0)
    assert np.allclose(w90.eps_m_s, math.sqrt(-2.0 * math.log(0.1)) * p.no_data_sigma_m_s)
    with pytest.raises(ConfigError, match="confidence"):
        FleetWindMap(p, confidence=1.0)
    with pytest.raises(ConfigError, match=r"uav.toml \[planner\] confidence"):
        FleetWindParams(confidence=0.95)
    assert np.all(w.tau_s == p.no_data_tau_s)
    assert not m.observe("uav0", 1.0, (0.0, 0.0), estimate(5.0, 0.0, converged=False))
    assert not m.add(obs(wn=math.nan))
    assert not m.add(obs(var=-1.0))
    assert not m.add(obs(t=math.inf))
    assert m.add(obs(t=5.0)) and not m.add(obs(t=4.0))               # older than this source's newest
    assert m.rejected == 4
    # everything older than max_age_s: back to no data
    _, var, tau = m.at_points([[0.0, 0.0]], 5.0 + p.max_age_s + 1.0)
    assert var[0] == p.no_data_sigma_m_s ** 2 and tau[0] == p.no_data_tau_s


def test_truck_anemometer_is_carried_to_flight_altitude():
    p = FleetWindParams()
    m = FleetWindMap(p)
    m.observe_anemometer(1.0, (0.0, 0.0), (3.0, -4.0), sigma_m_s=0.5)
    (o,) = m.observations()
    k = (p.flight_alt_m / p.anemometer_height_m) ** p.profile_exponent
    assert math.isclose(k, 10.0 ** (1.0 / 7.0))
    assert math.isclose(o.wind_n_m_s, 3.0 * k) and math.isclose(o.wind_e_m_s, -4.0 * k)
    assert math.isclose(o.var_m2_s2, 0.25 * k * k + (p.anemometer_rel_sigma * 5.0 * k) ** 2)


def test_trail_keeps_spaced_past_estimates():
    p = FleetWindParams(trail_spacing_m=250.0, trail_length=5, observation_age_q_m2_s3=0.001, distance_sigma_m_s_at_1km=1.0)
    m = FleetWindMap(p)
    for k in range(100):                                             # 10 m steps east, wind changing
        m.add(obs("uav0", float(k), 0.0, 10.0 * k, wn=float(k)))
    kept = m.observations()
    assert len(kept) == 5
    e = [o.east_m for o in kept]
    assert e[-1] == 990.0 and all(b - a >= 250.0 for a, b in zip(e[:-2], e[1:-1]))
    # an edge at the oldest trail point sees that point's wind, not the newest one 750+ m away
    mean, _, _ = m.at_points([[0.0, e[0]]], 100.0)
    assert mean[0, 0] == pytest.approx(kept[0].wind_n_m_s, abs=1.0)


def reference_at_points(m: FleetWindMap, pts, t):
    """The fusion written as plain loops over points and sources (the vectorized version must equal it):
    per source the trail point of least inflated variance (mean-vs-felt included), the k best sources, then
    generalized least squares with the own errors (filter + felt, the felt ones correlated by distance) and
    the shared spatial (fractional Brownian increments) and age (random walk) covariance; the variance
    w^T Sigma(b) w with the own errors scaled by the disagreement factor b (fixed point b <- b chi2 / (n - 1))."""
    p = m.params
    s2, h2 = p.distance_sigma_m_s_at_1km ** 2, 2 * p.distance_hurst
    out = []
    by_src: dict[str, list[WindObservation]] = {}
    for o in m.observations():
        by_src.setdefault(o.source, []).append(o)
    for x, y in pts:
        best = []
        for src, lst in by_src.items():
            cands = []
            for o in lst:
                age = t - o.t_s
                if age > p.max_age_s:
                    continue
                d = math.hypot(x - o.north_m, y - o.east_m)
                f = (p.felt_sigma_frac * math.hypot(o.wind_n_m_s, o.wind_e_m_s)) ** 2
                V = o.var_m2_s2 + f + s2 * (d / 1000) ** h2 + p.observation_age_q_m2_s3 * max(age, 0)
                T = o.tau_s + max(age, 0) + p.tau_per_km_s * d / 1000
                cands.append((V, T, o, d / 1000, max(age, 0), f))
            if cands:
                best.append(min(cands, key=lambda c: c[0]))
        best = sorted(best, key=lambda c: c[0])[: p.k_nearest]
        if not best:
            out.append(((0.0, 0.0), p.no_data_sigma_m_s ** 2, p.no_data_tau_s))
            continue
        n = len(best)
        Sh = np.zeros((n, n))
        Own = np.zeros((n, n))
        fc = max(c[5] for c in best)                       # one felt variance for all: the largest
        best = [c[:5] + (fc,) for c in best]
        for i, (Vi, _, oi, di, ai, fi) in enumerate(best):
            for j, (Vj, _, oj, dj, aj, fj) in enumerate(best):
                dij = math.hypot(oi.north_m - oj.north_m, oi.east_m - oj.east_m)
                Sh[i, j] = 0.5 * s2 * (di ** h2 + dj ** h2 - (dij / 1000) ** h2) + p.observation_age_q_m2_s3 * min(ai, aj)
                rho = math.exp(-dij / p.felt_length_m) if p.felt_length_m > 0 else float(dij == 0)
                Own[i, j] = math.sqrt(fi * fj) * (p.felt_shared + (1 - p.felt_shared) * rho)
            Own[i, i] = max(oi.var_m2_s2 + fi, 1e-9)
        W = np.array([[o.wind_n_m_s, o.wind_e_m_s] for _, _, o, _, _, _ in best])
        x1 = np.linalg.solve(Own + Sh, np.ones(n))
        wg = x1 / x1.sum()
        mn, me = wg @ W
        r = W - np.array([mn, me])
        b = 1.0
        for _ in range(8):
            chi2 = 0.5 * float(np.sum(r * np.linalg.solve(b * Own + Sh, r)))
            ratio = chi2 / (n - 1) if n > 1 else 0.0
            if ratio <= 1 + 1e-3:
                break
            b *= ratio
        var = float(wg @ (b * Own + Sh) @ wg) if b > 1 else 1 / x1.sum()
        w = [1 / max(V, 1e-12) for V, *_ in best]
        tau = sum(wi * T for wi, (_, T, *_r) in zip(w, best)) / sum(w)
        out.append(((mn, me), min(var, p.max_sigma_m_s ** 2), tau))
    return out


@pytest.mark.parametrize("seed", range(5))
def test_vectorized_fusion_equals_the_loop_reference(seed):
    rng = np.random.default_rng(seed)
    p = FleetWindParams(k_nearest=int(rng.integers(1, 5)), trail_spacing_m=float(rng.uniform(0, 800)),
                        trail_length=int(rng.integers(1, 6)), max_age_s=300.0,
                        felt_length_m=float(rng.choice([0.0, 150.0, 2000.0])), felt_shared=float(rng.uniform(0, 1)))
    m = FleetWindMap(p)
    for k in range(60):
        src = f"u{rng.integers(0, 6)}"
        m.add(obs(src, float(k * 7), *rng.uniform(-4000, 4000, 2), *rng.normal(3, 3, 2),
                  var=float(rng.uniform(0.01, 2)), tau=float(rng.uniform(0, 5))))
    pts = rng.uniform(-5000, 5000, (40, 2))
    for t in (200.0, 420.0, 800.0):
        mean, var, tau = m.at_points(pts, t)
        for i, ((mn, me), v, ta) in enumerate(reference_at_points(m, pts, t)):
            assert mean[i] == pytest.approx((mn, me), rel=1e-9, abs=1e-9)
            assert var[i] == pytest.approx(v, rel=1e-9) and tau[i] == pytest.approx(ta, rel=1e-9)
    assert np.all(np.isfinite(mean)) and np.all(np.isfinite(var)) and np.all(np.isfinite(tau))


@pytest.mark.parametrize("felt_sigma_frac, near_min", [(0.0, 5.0), (FleetWindParams().felt_sigma_frac, 3.5)])
def test_estimates_from_real_estimators_feed_the_map(felt_sigma_frac, near_min):
    """Near uav0 its wind dominates: almost alone without the mean-vs-felt term; with it (0.72 m/s per axis
    at 6 m/s) uav1's independent estimate 4 km away is worth averaging in, but uav0's still weighs most."""
    from agent.core.estimation.estimator import WindEstimator
    from agent.core.estimation.params import EstimatorParams

    p = EstimatorParams()
    p = dataclasses.replace(p, drag=dataclasses.replace(p.drag, enabled=False),
                            wind_report=dataclasses.replace(p.wind_report, min_interval_s=0.0, delay_s=0.0))
    m = FleetWindMap(FleetWindParams(felt_sigma_frac=felt_sigma_frac))
    for i, (w, pos_) in enumerate((((6.0, 0.0), (0.0, 0.0)), ((0.0, 6.0), (4000.0, 0.0)))):
        est = WindEstimator(p)
        d = math.degrees(math.atan2(-w[1], -w[0])) % 360.0
        for k in range(1, 21):
            est.wind(k * 0.5, d, 6.0, airborne=True)
        assert m.observe(f"uav{i}", 10.0, pos_, est.estimate(10.0))
    g = knn_graph(60, seed=2, half_m=5000.0)
    ew = m.edge_wind(g, 12.0)
    ew.validate(g.n_edges)
    mid = 0.5 * (g.ne_m[g.src] + g.ne_m[g.dst])
    near0 = np.hypot(*mid.T) < 500.0
    assert near0.any() and np.all(ew.mean_ne_m_s[near0, 0] > near_min)
