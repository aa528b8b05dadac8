"""True wind field: profile law, Dryden turbulence (variance, correlation, PSD), exact discretization,
gusts, spatial structure, time compression, determinism, and the real CLE log."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy import linalg, signal

from sim_bridge.params import (DiscreteGustParams, ReplayParams, SpatialParams, TurbulenceParams, WindFieldParams,
                               WindProfileParams, load_sim_config)
from sim_bridge.wind.field import (FT_M, TrueWindField, dryden_low_altitude, lateral_discretization,
                                   profile_factor)
from sim_bridge.wind.series import WindSeries

try:  # the reader is written concurrently; the lead removes this guard
    from sim_bridge.wind.logs import read_wind_log
except ImportError:  # pragma: no cover
    read_wind_log = None

from tests.paths import WIND_DATA, needs_shared_wind  # noqa: E402
CLE = WIND_DATA / "iem_asos_CLE_2010-10-23_28_storm.csv"
T0 = 1.2878e9


def series(speed=10.0, dir_from=270.0, gust=np.nan, n=3, step_s=3600.0, variable=False) -> WindSeries:
    t = T0 + step_s * np.arange(n)
    return WindSeries("TST", "synthetic", t, np.full(n, float(speed)), np.full(n, float(dir_from)),
                      np.full(n, float(gust)), np.full(n, bool(variable)))


QUIET = WindFieldParams(spatial=SpatialParams(enabled=False), gusts=DiscreteGustParams(enabled=False))


def run_turbulence(field, seed, n, dt, alt=30.0, v=12.0):
    ts = field.turbulence(np.random.default_rng(seed))
    out = np.empty((n, 3))
    for k in range(n):
        ts.sample_neu(0.0, 0.0, alt, k * dt, v, dt)
        out[k] = ts.turb_uvw_m_s
    return ts, out


def autocorr(x, lag):
    x = x - x.mean()
    return float(np.dot(x[:-lag], x[lag:]) / np.dot(x, x))


# ---- profile law ------------------------------------------------------------------------------------
@pytest.mark.parametrize("law", ["power", "log"])
def test_profile_is_one_at_the_anemometer_and_grows_with_height(law):
    p = WindProfileParams(law=law)
    assert profile_factor(10.0, 10.0, p) == pytest.approx(1.0, abs=1e-12)
    z = np.array([3.0, 10.0, 20.0, 30.0, 60.0, 120.0])
    f = profile_factor(z, 10.0, p)
    assert np.all(np.diff(f) > 0)
    if law == "power":
        assert profile_factor(30.0, 10.0, p) == pytest.approx(3.0 ** (1 / 7))
    else:
        assert profile_factor(30.0, 10.0, p) == pytest.approx(math.log(30 / 0.03) / math.log(10 / 0.03))


def test_mean_at_10m_equals_the_log_and_grows_aloft():
    f = TrueWindField(series(8.0, 270.0), QUIET, rng=np.random.default_rng(0))
    w10 = f.mean_ne_m_s([[0.0, 0.0], [1000.0, -500.0]], 1800.0, 10.0)
    np.testing.assert_allclose(w10, [[0.0, 8.0], [0.0, 8.0]], atol=1e-9)   # from 270 deg = toward east
    w60 = f.mean_ne_m_s([[0.0, 0.0]], 1800.0, 60.0)[0]
    assert w60[1] == pytest.approx(8.0 * 6.0 ** (1 / 7))


# ---- Dryden -----------------------------------------------------------------------------------------
def test_dryden_parameters_follow_mil_f_8785c():
    h_ft = 100.0
    su, sv, sw, lu, lv, lw = dryden_low_altitude(h_ft * FT_M, 15.0)
    den = 0.177 + 0.000823 * h_ft
    assert sw == pytest.approx(1.5)
    assert su == sv == pytest.approx(1.5 / den ** 0.4)
    assert lu == lv == pytest.approx(h_ft / den ** 1.2 * FT_M)
    assert lw == pytest.approx(h_ft * FT_M)
    assert dryden_low_altitude(0.5, 15.0)[5] == pytest.approx(10.0 * FT_M)     # h clamped to >= 10 ft


@pytest.mark.parametrize("a", [1e-6, 1e-4, 9.99e-4, 1e-3, 0.05, 0.5, 3.0])
def test_lateral_discretization_is_exact_van_loan(a):
    # continuous cascade x1' = -p x1 + p eta, x2' = p x1 - p x2, eta white with intensity q = 2/p (unit-variance x1)
    p, dt = 1.0, a
    A = np.array([[-p, 0.0], [p, -p]])
    Bq = np.array([[p * p * 2.0 / p, 0.0], [0.0, 0.0]])
    M = linalg.expm(np.block([[-A, Bq], [np.zeros((2, 2)), A.T]]) * dt)
    phi = M[2:, 2:].T
    qd = phi @ M[:2, 2:]
    e1, l11, l21, l22 = lateral_discretization(a)
    np.testing.assert_allclose(e1 * np.array([[1.0, 0.0], [a, 1.0]]), phi, rtol=1e-12, atol=1e-12)
    L = np.array([[l11, 0.0], [l21, l22]])
    np.testing.assert_allclose(L @ L.T, qd, rtol=1e-6, atol=1e-13 * max(a, 1e-3) ** 2)


def test_dryden_variance_and_correlation_match_targets():
    f = TrueWindField(series(10.0), QUIET, rng=np.random.default_rng(1))
    dt, v = 1.0, 12.0
    ts, x = run_turbulence(f, seed=2, n=150_000, dt=dt, v=v)
    su, sv, sw = ts.sigma_uvw_m_s
    lu, lv, lw = ts.length_uvw_m
    # target intensities: W20 = 10 (20 ft / 10 m)^(1/7), sigma_w = 0.1 W20
    assert sw == pytest.approx(0.1 * 10.0 * (20 * FT_M / 10.0) ** (1 / 7))
    std = x.std(axis=0)
    for got, want in zip(std, (su, sv, sw)):
        assert abs(got / want - 1.0) < 0.10, (std, (su, sv, sw))
    # longitudinal: autocorrelation e^-1 at lag L/V
    lag = int(round(lu / v / dt))
    assert autocorr(x[:, 0], lag) == pytest.approx(math.exp(-lag * v * dt / lu), abs=0.05)
    assert autocorr(x[:, 0], lag) == pytest.approx(math.exp(-1.0), abs=0.06)
    # lateral: (1 - xi / 2L) e^(-xi / L): 0.5 e^-1 at L/V, zero crossing at 2 L/V
    assert autocorr(x[:, 1], lag) == pytest.approx(0.5 * math.exp(-1.0), abs=0.05)
    lag_w = max(int(round(lw / v / dt)), 1)
    xi = lag_w * v * dt / lw
    assert autocorr(x[:, 2], lag_w) == pytest.approx((1 - xi / 2) * math.exp(-xi), abs=0.05)
    assert abs(autocorr(x[:, 1], 2 * lag)) < 0.06


def test_dryden_psd_plateau_and_roll_off():
    f = TrueWindField(series(10.0), QUIET, rng=np.random.default_rng(3))
    dt, v = 0.5, 12.0
    ts, x = run_turbulence(f, seed=4, n=2 ** 17, dt=dt, v=v)
    su = ts.sigma_uvw_m_s[0]
    T = ts.length_uvw_m[0] / v
    fr, pu = signal.welch(x[:, 0], fs=1 / dt, nperseg=4096)
    _, pv = signal.welch(x[:, 1], fs=1 / dt, nperseg=4096)
    wt = 2 * np.pi * fr * T
    su_theory = 4 * su ** 2 * T / (1 + wt ** 2)                          # one-sided, (m/s)^2 / Hz
    sv_theory = 2 * su ** 2 * T * (1 + 3 * wt ** 2) / (1 + wt ** 2) ** 2
    low = (fr > 0) & (fr < 0.2 / (2 * np.pi * T))                       # the plateau
    assert np.mean(pu[low]) / np.mean(su_theory[low]) == pytest.approx(1.0, abs=0.2)
    mid = (fr > 0.5 / (2 * np.pi * T)) & (fr < 0.2)
    assert np.mean(pu[mid] / su_theory[mid]) == pytest.approx(1.0, abs=0.15)
    assert np.mean(pv[mid] / sv_theory[mid]) == pytest.approx(1.0, abs=0.15)
    hi = (fr > 0.05) & (fr < 0.2)                                       # f >> 1 / (2 pi T): slope -2
    slope_u = np.polyfit(np.log(fr[hi]), np.log(pu[hi]), 1)[0]
    slope_v = np.polyfit(np.log(fr[hi]), np.log(pv[hi]), 1)[0]
    assert slope_u == pytest.approx(-2.0, abs=0.25)
    assert slope_v == pytest.approx(-2.0, abs=0.25)


def test_log_gust_sets_a_turbulence_floor():
    calm_gusty = series(5.0, 200.0, gust=5.0 + 9.0)      # 9 m/s gust excess
    f = TrueWindField(calm_gusty, QUIET, rng=np.random.default_rng(0))
    ts = f.turbulence(np.random.default_rng(1))
    ts.sample_neu(0.0, 0.0, 10.0, 0.0, 12.0, 0.1)
    assert ts.sigma_uvw_m_s[0] == pytest.approx(9.0 / 3.0, rel=1e-9)   # sigma_u(10 m) = excess / peak factor
    plain = TrueWindField(series(5.0, 200.0), QUIET, rng=np.random.default_rng(0)).turbulence(np.random.default_rng(1))
    plain.sample_neu(0.0, 0.0, 10.0, 0.0, 12.0, 0.1)
    assert plain.sigma_uvw_m_s[0] < 1.0


def test_turbulence_axes_follow_the_mean_wind():
    f = TrueWindField(series(10.0, 0.0), QUIET, rng=np.random.default_rng(0))  # from north: toward south
    ts = f.turbulence(np.random.default_rng(1))
    mean = f.mean_at(0.0, 0.0, 30.0, 0.0)
    wn, we, _ = ts.sample_neu(0.0, 0.0, 30.0, 0.0, 12.0, 0.1)
    tu, tv, _ = ts.turb_uvw_m_s
    assert wn - mean[0] == pytest.approx(-tu)          # u along the mean (south)
    assert we - mean[1] == pytest.approx(-tv)          # v across it


# ---- discrete gusts ---------------------------------------------------------------------------------
def test_one_minus_cosine_gusts_without_log_gust():
    gp = DiscreteGustParams(rate_per_min=6.0, amplitude_sigma=2.0, amplitude_spread_frac=0.0,
                            duration_min_s=4.0, duration_max_s=4.0, direction_spread_deg=0.0)
    p = WindFieldParams(spatial=SpatialParams(enabled=False), gusts=gp, turbulence=TurbulenceParams(enabled=False))
    f = TrueWindField(series(10.0, 270.0), p, rng=np.random.default_rng(0))
    ts = f.turbulence(np.random.default_rng(5))
    mean = np.array(f.mean_at(0.0, 0.0, 30.0, 0.0))
    dt = 0.05
    g = np.array([ts.sample_neu(0.0, 0.0, 30.0, k * dt, 12.0, dt)[:2] for k in range(int(600 / dt))]) - mean
    su = ts.sigma_uvw_m_s[0]
    assert np.max(np.abs(g[:, 0])) < 1e-9                  # along the mean (east), nothing north
    assert g[:, 1].max() == pytest.approx(2.0 * su, rel=0.01)
    assert g[:, 1].min() >= -1e-12
    n_gusts = np.sum((g[1:, 1] > 1e-9) & (g[:-1, 1] <= 1e-9))
    assert 30 <= n_gusts <= 90                             # ~60 in 10 minutes (overlaps restart a gust)
    # with a gust in the log, no discrete gusts
    f2 = TrueWindField(series(10.0, 270.0, gust=16.0), p, rng=np.random.default_rng(0))
    ts2 = f2.turbulence(np.random.default_rng(5))
    m2 = np.array(f2.mean_at(0.0, 0.0, 30.0, 0.0))
    g2 = np.array([ts2.sample_neu(0.0, 0.0, 30.0, k * 0.5, 12.0, 0.5)[:2] for k in range(1200)]) - m2
    assert np.max(np.abs(g2)) < 1e-9


# ---- spatial structure, equivalence, time -----------------------------------------------------------
def test_vectorized_mean_equals_the_scalar_hot_path():
    f = TrueWindField(series(9.0, 240.0, n=6), WindFieldParams(), rng=np.random.default_rng(11))
    pts = np.random.default_rng(12).uniform(-6000, 6000, size=(500, 2))
    for t in (0.0, 4000.0, 1e5):
        vec = f.mean_ne_m_s(pts, t, 35.0)
        sca = np.array([f.mean_at(n, e, 35.0, t) for n, e in pts])
        np.testing.assert_allclose(vec, sca, rtol=1e-12, atol=1e-12)
    assert f.mean_ne_m_s(pts, 0.0, 30.0).shape == (500, 2)


def test_gust_zone_amplifies_the_mean_and_the_turbulence():
    sp = SpatialParams(gust_zones=1, zone_mean_gain_min=1.3, zone_mean_gain_max=1.3, zone_turbulence_gain_min=2.0,
                       zone_turbulence_gain_max=2.0, vortex=False, shear_m_s_per_km=0.0)
    f = TrueWindField(series(10.0), WindFieldParams(spatial=sp, gusts=DiscreteGustParams(enabled=False)),
                      rng=np.random.default_rng(3))
    zn, ze, zr, gm, gt = f.zones[0]
    inside = np.linalg.norm(f.mean_ne_m_s([[zn, ze]], 0.0, 30.0)[0])
    outside = np.linalg.norm(f.mean_ne_m_s([[zn + 10 * zr, ze]], 0.0, 30.0)[0])
    assert inside / outside == pytest.approx(1.3, rel=1e-6)
    a, b = f.turbulence(np.random.default_rng(0)), f.turbulence(np.random.default_rng(0))
    a.sample_neu(zn, ze, 30.0, 0.0, 12.0, 0.1)
    b.sample_neu(zn + 10 * zr, ze, 30.0, 0.0, 12.0, 0.1)
    assert a.sigma_uvw_m_s[0] / b.sigma_uvw_m_s[0] == pytest.approx(2.0, rel=1e-6)


def test_vortex_and_shear():
    sp = SpatialParams(gust_zones=0, vortex_max_speed_m_s=3.0, shear_m_s_per_km=0.0)
    calm = series(0.0, 0.0)
    f = TrueWindField(calm, WindFieldParams(spatial=sp), rng=np.random.default_rng(4))
    vn, ve, rc, v_signed = f.vortex
    r = 1.1209 * rc
    ring = np.array([[vn + r * math.cos(a), ve + r * math.sin(a)] for a in np.linspace(0, 2 * np.pi, 16)])
    speeds = np.linalg.norm(f.mean_ne_m_s(ring, 0.0, 30.0), axis=1)
    np.testing.assert_allclose(speeds, 3.0, rtol=1e-4)
    radial = ring - [vn, ve]
    assert np.allclose(np.sum(f.mean_ne_m_s(ring, 0.0, 30.0) * radial, axis=1), 0.0, atol=1e-9)   # tangential
    sh = SpatialParams(gust_zones=0, vortex=False, shear_m_s_per_km=0.5)
    g = TrueWindField(series(6.0, 270.0), WindFieldParams(spatial=sh), rng=np.random.default_rng(5))
    ax = np.array(g.shear_axis_ne)
    s0 = np.linalg.norm(g.mean_ne_m_s([[0.0, 0.0]], 0.0, 10.0)[0])
    s2 = np.linalg.norm(g.mean_ne_m_s([2000.0 * ax], 0.0, 10.0)[0])
    assert s2 - s0 == pytest.approx(1.0, rel=1e-9)


def test_time_compression_and_offset():
    s = series(5.0, n=11)                                              # 10 hours of log
    f = TrueWindField(s, WindFieldParams(replay=ReplayParams(speedup=60.0, start_offset_s=7200.0)),
                      rng=np.random.default_rng(0))
    assert f.log_time_s(0.0) == T0 + 7200.0
    assert f.log_time_s(60.0) == T0 + 7200.0 + 3600.0
    w = TrueWindField(s, WindFieldParams(replay=ReplayParams(window_s=1800.0, start_offset_s=3600.0)),
                      rng=np.random.default_rng(0))
    assert w.log_time_s(1800.0) == pytest.approx(T0 + 36000.0)
    wrap = TrueWindField(s, WindFieldParams(replay=ReplayParams(speedup=100.0, wrap=True)),
                         rng=np.random.default_rng(0))
    assert T0 <= wrap.log_time_s(1e4) <= T0 + 36000.0
    # a veering wind is interpolated as a vector
    t = T0 + np.array([0.0, 3600.0])
    veer = WindSeries("V", "v", t, np.array([10.0, 10.0]), np.array([0.0, 180.0]), np.full(2, np.nan),
                      np.zeros(2, bool))
    fv = TrueWindField(veer, QUIET, rng=np.random.default_rng(0))
    np.testing.assert_allclose(fv.mean_ne_m_s([[0.0, 0.0]], 1800.0, 10.0), [[0.0, 0.0]], atol=1e-9)


# ---- determinism ------------------------------------------------------------------------------------
def test_same_seed_same_wind_different_seed_different_turbulence():
    def run(struct_seed, turb_seed):
        f = TrueWindField(series(12.0, 250.0, n=4), WindFieldParams(), rng=np.random.default_rng(struct_seed))
        ts = f.turbulence(np.random.default_rng(turb_seed))
        return np.array([ts.sample_neu(10.0 * k, 5.0 * k, 40.0, 0.1 * k, 12.0, 0.1) for k in range(3000)]), f
    a, fa = run(1, 2)
    b, fb = run(1, 2)
    c, fc = run(1, 3)
    d, fd = run(9, 2)
    np.testing.assert_array_equal(a, b)
    assert fa.zones == fb.zones and fa.vortex == fb.vortex
    assert np.max(np.abs(a - c)) > 0.5
    assert fd.zones != fa.zones


def test_shipped_config_loads_and_equals_the_defaults():
    cfg = load_sim_config()
    assert cfg.wind_field == WindFieldParams()
    assert dataclasses.asdict(cfg.turbulence) == dataclasses.asdict(TurbulenceParams())


# ---- the real log -----------------------------------------------------------------------------------
@needs_shared_wind
@pytest.mark.skipif(read_wind_log is None, reason="sim_bridge.wind.logs not importable yet")
def test_real_cle_log_replays_mean_profile_and_turbulence():
    s = read_wind_log(CLE)
    f = TrueWindField(s, QUIET, rng=np.random.default_rng(0))
    k = len(s) // 2
    w = f.mean_ne_m_s([[0.0, 0.0]], s.t_s[k] - s.t_s[0], s.height_m)[0]
    np.testing.assert_allclose(w, s.wind_ne_m_s[k], atol=1e-9)
    aloft = f.mean_ne_m_s([[0.0, 0.0]], s.t_s[k] - s.t_s[0], 40.0)[0]
    assert np.linalg.norm(aloft) > np.linalg.norm(w) or np.linalg.norm(w) == 0.0
    full = TrueWindField(s, WindFieldParams(replay=ReplayParams(window_s=1800.0)), rng=np.random.default_rng(1))
    ts = full.turbulence(np.random.default_rng(2))
    ws = np.array([ts.sample_neu(0.0, 12.0 * k * 0.1, 40.0, 0.1 * k, 12.0, 0.1) for k in range(18000)])
    assert np.all(np.isfinite(ws))
    assert 0.5 < np.max(np.linalg.norm(ws[:, :2], axis=1)) < 40.0


def test_sample_neu_mean_is_locals_arithmetic_exactly():
    """sample_neu inlines TrueWindField.local (and caches the log segment): with turbulence and discrete gusts
    off it returns local's mean bit for bit, across log segments, with gusts in some rows, and with other
    callers (mean_at at other times) moving the field's segment index in between."""
    t = T0 + 600.0 * np.arange(8)
    speed = np.array([3.0, 8.0, 12.0, 6.0, 0.0, 9.0, 15.0, 4.0])
    gust = np.array([np.nan, 14.0, np.nan, 11.0, np.nan, np.nan, 22.0, np.nan])
    ws = WindSeries("TST", "synthetic", t, speed, np.linspace(200.0, 330.0, 8), gust, np.zeros(8, bool))
    params = WindFieldParams(turbulence=TurbulenceParams(enabled=False), gusts=DiscreteGustParams(enabled=False),
                             replay=ReplayParams(speedup=7.0))
    f = TrueWindField(ws, params, rng=np.random.default_rng(4))
    ts = f.turbulence(np.random.default_rng(5))
    rng = np.random.default_rng(6)
    t_s = 0.0
    for k in range(600):
        t_s += float(rng.uniform(0.0, 3.0))
        n, e = (float(x) for x in rng.uniform(-2500.0, 2500.0, 2))
        alt = float(rng.uniform(0.0, 60.0))
        if k % 7 == 0:
            f.mean_at(0.0, 0.0, 40.0, float(rng.uniform(0.0, 700.0)))    # another caller moves the segment
        wn, we, wu = ts.sample_neu(n, e, alt, t_s, 12.0, 0.5)
        ref = f.local(n, e, alt, t_s)
        assert (wn, we, wu) == (ref[0], ref[1], 0.0)
    assert t_s * 7.0 > 3 * 600.0      # the replay crossed several log rows


def test_profile_cache_power_law_matches_profile_factor_exactly():
    f = TrueWindField(series(), WindFieldParams(), rng=np.random.default_rng(0))
    rng = np.random.default_rng(1)
    for h in [*rng.uniform(-5.0, 200.0, 3000), 0.0, 2.0, f.ref_height_m, math.nan]:
        got = f._profile(float(h))
        want = profile_factor(float(h), f.ref_height_m, f.params.profile)
        assert got == want or (math.isnan(got) and math.isnan(want))
