"""Wind estimator: closed form = filterpy, calibration on simulated telemetry, gating, bad input, never NaN.

Everything is seeded (numpy Generators; hypothesis derandomized). The simulator (``sim_bridge``) is test
input only, driven through ``bench.estimator.run_flight``.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.adapters.toml_config import REPO_ROOT, load_sections
from agent.core.estimation import estimator as E
from agent.core.estimation.estimator import (ACCEPTED, GATED, IGNORED, PENDING, RESET, WindEstimator, attitude_specific_force,
                                  drag_transition, predict_cov, update_velocity, update_wind)
from agent.core.estimation.params import (SECTIONS, SIM_BRIDGE_DRAG, AirspeedParams, DragParams, EstimatorParams,
                                         FilterParams, InputParams, WindCovParams, WindReportParams, sim_bridge_params)
from agent.core.errors import ConfigError, InputError

CONFIG = REPO_ROOT / "configs" / "estimator.toml"
from tests.paths import wind_log  # noqa: E402  (the public logs, read in place)

CLE_NAME = "iem_asos_CLE_2010-10-23_28_storm.csv"
SHARED_LOGS = ("iem_asos_CLE_2010-10-23_28_storm.csv", "iem_asos_GRB_2010-10-23_28_storm.csv",
               "iem_asos_MSP_2010-10-23_28_storm.csv", "iem_asos_VOHY_2014-03_tab.txt",
               "iem_hfmetar5min_CVG_2024-03-01_tab.txt")


def replace(p: EstimatorParams, **sections) -> EstimatorParams:
    return dataclasses.replace(p, **{k: dataclasses.replace(getattr(p, k), **v) for k, v in sections.items()})


SIM = sim_bridge_params()        # the simulator's vehicle: its drag channel is calibrated (the default is off)


REPORTS_ONLY = replace(EstimatorParams(),       # no position fed: airborne is tested on the tlogs and below
                       wind_report={"min_interval_s": 0.0, "delay_s": 0.0, "require_airborne": False},
                       wind_cov={"min_interval_s": 0.0, "delay_s": 0.0})


# ---- closed form against filterpy ---------------------------------------------------------------------

def _psd(a, b, c):
    """A symmetric positive definite 2x2 from three numbers."""
    l11, l21, l22 = a, b, c
    return l11 * l11 + 1e-3, l11 * l21, l21 * l21 + l22 * l22 + 1e-3


def _kf(x, cww, cwv, cvv):
    kf = KalmanFilter(dim_x=4, dim_z=2)
    kf.x = np.array(x, dtype=float).reshape(4, 1)
    kf.P = np.kron(np.array([[cww, cwv], [cwv, cvv]]), np.eye(2))
    return kf


fl = st.floats(-3.0, 3.0)
pos = st.floats(0.05, 3.0)


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.tuples(fl, fl, fl, fl), pos, fl, pos, st.tuples(fl, fl), st.floats(1e-3, 4.0), st.booleans())
def test_closed_form_update_equals_filterpy(x, a, b, c, z, r, velocity):
    cww, cwv, cvv = _psd(a, b, c)
    kf = _kf(x, cww, cwv, cvv)
    if velocity:
        H = np.array([[0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
        kw, kv, s, (nww, nwv, nvv) = update_velocity(cww, cwv, cvv, r)
        y = np.array(z) - np.array(x[2:])
    else:
        H = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])
        kw, kv, s, (nww, nwv, nvv) = update_wind(cww, cwv, cvv, r)
        y = np.array(z) - np.array(x[:2])
    kf.update(np.array(z).reshape(2, 1), R=r * np.eye(2), H=H)
    want_x = np.array(x) + np.concatenate([kw * y, kv * y])
    assert np.allclose(kf.x.ravel(), want_x, rtol=0, atol=1e-9)
    assert np.allclose(kf.P, np.kron(np.array([[nww, nwv], [nwv, nvv]]), np.eye(2)), rtol=0, atol=1e-9)
    assert np.isclose(float(kf.S[0, 0]), s, rtol=0, atol=1e-9)


@settings(max_examples=200, deadline=None, derandomize=True)
@given(st.tuples(fl, fl, fl, fl), pos, fl, pos, st.floats(1e-3, 2.0), st.floats(0.01, 1.0),
       st.floats(0.0, 1.0), st.floats(0.0, 0.01), st.tuples(fl, fl), st.floats(0.05, 0.5))
def test_closed_form_predict_equals_filterpy_and_van_loan(x, a, b, c, dt, q, s_a, f_var, f, k):
    from scipy.linalg import expm

    cww, cwv, cvv = _psd(a, b, c)
    aa, bb, g, qww, qwv, qvv = drag_transition(k, dt, q, s_a, f_var)
    # Q against Van Loan's matrix-exponential integral of the continuous model (state order W, v)
    A = np.array([[0.0, 0.0], [k, -k]])
    M = np.block([[-A, np.diag([q, s_a])], [np.zeros((2, 2)), A.T]]) * dt
    ex = expm(M)
    Fc = ex[2:, 2:].T
    Qc = Fc @ ex[:2, 2:]
    assert np.allclose(Fc, [[1.0, 0.0], [bb, aa]], atol=1e-12)
    assert np.allclose(Qc, [[qww, qwv], [qwv, qvv - g * g * f_var]], atol=1e-10)
    kf = _kf(x, cww, cwv, cvv)
    B = np.array([[0.0, 0.0], [0.0, 0.0], [g, 0.0], [0.0, g]])
    kf.predict(u=np.array(f).reshape(2, 1), B=B, F=np.kron(np.array([[1.0, 0.0], [bb, aa]]), np.eye(2)),
               Q=np.kron(np.array([[qww, qwv], [qwv, qvv]]), np.eye(2)))
    nww, nwv, nvv = predict_cov(cww, cwv, cvv, aa, bb, qww, qwv, qvv)
    assert np.allclose(kf.P, np.kron(np.array([[nww, nwv], [nwv, nvv]]), np.eye(2)), rtol=0, atol=1e-9)
    v = [aa * x[2] + bb * x[0] + g * f[0], aa * x[3] + bb * x[1] + g * f[1]]
    assert np.allclose(kf.x.ravel(), [x[0], x[1], *v], rtol=0, atol=1e-9)


def test_backends_agree_on_a_simulated_flight():
    from bench.estimator import read_log, run_flight

    series = read_log(wind_log(CLE_NAME))
    fast = run_flight(series, SIM, seed=5, duration_s=60.0, start_offset_s=30 * 3600.0)
    ref = run_flight(series, SIM, seed=5, duration_s=60.0, start_offset_s=30 * 3600.0,
                     backend="filterpy")
    assert np.max(np.abs(fast["rows"][:, 3:10] - ref["rows"][:, 3:10])) <= 1e-9
    assert fast["stats"] == ref["stats"]
    kf = fast["estimator"].kalman_filter()
    assert isinstance(kf, KalmanFilter) and kf.x.shape == (4, 1)
    # the wind-report-only path (no velocity channel), late reports and a gated outlier included
    ests = [WindEstimator(REPORTS_ONLY, backend=b) for b in ("fast", "filterpy")]
    rng = np.random.default_rng(6)
    for k in range(200):
        t = 1.0 + 0.5 * k + (rng.uniform(-3, 0) if k % 7 == 3 else 0.0)
        wn, we = 5.0 + rng.normal(0, 0.5), -2.0 + rng.normal(0, 0.5) + (30.0 if k == 100 else 0.0)
        outs = [e.wind_cov(t, wn, we, 0.5) for e in ests]
        assert outs[0] == outs[1]
        a, b = (e.estimate(t + 0.3) for e in ests)
        assert abs(a.north_m_s - b.north_m_s) <= 1e-9 and abs(a.cov_nn - b.cov_nn) <= 1e-9


def test_attitude_inversion_matches_the_simulator():
    from sim_bridge.params import VehicleParams
    from sim_bridge.vehicle.physics import air_velocity_from_attitude

    vp = VehicleParams()
    rng = np.random.default_rng(0)
    for roll, pitch, yaw in rng.uniform([-0.5, -0.5, -math.pi], [0.5, 0.5, math.pi], (50, 3)):
        fn, fe = attitude_specific_force(roll, pitch, yaw)
        want = air_velocity_from_attitude(roll, pitch, yaw, np.zeros(2), vp)
        assert np.allclose(np.array([fn, fe]) / SIM_BRIDGE_DRAG.mcoef_per_s, want, atol=1e-9)
    assert SIM_BRIDGE_DRAG.mcoef_per_s == vp.drag_mcoef_per_s and SIM_BRIDGE_DRAG.bcoef_kg_m2 == vp.drag_bcoef_kg_m2


# ---- calibration on the truth simulator --------------------------------------------------------------

@pytest.fixture(scope="module")
def cle():
    from bench.estimator import read_log

    return read_log(wind_log(CLE_NAME))


def test_coverage_rmse_and_nees_on_seeded_turbulent_flights(cle):
    from bench.estimator import metrics, run_flight

    runs = [run_flight(cle, SIM, seed=11 + i, duration_s=400.0, start_offset_s=o)
            for i, o in enumerate((20 * 3600.0, 60 * 3600.0, 100 * 3600.0))]
    m = metrics(runs)
    assert m["samples"] > 1000
    assert 0.90 <= m["coverage"] <= 0.99, m       # 95 % claim; the bench's 92-98 % band, with a short-run margin
    assert m["rmse_m_s"] <= 1.0, m
    assert 1.0 <= m["nees"] <= 3.0, m             # 2 for a consistent 2-D estimate
    for r in runs:
        a = r["rows"]
        assert np.all(np.isfinite(a))
        assert set(r["estimator"].estimate(a[-1, 0]).sources) == {"wind", "drag"}


@pytest.mark.soak
@pytest.mark.parametrize("log", SHARED_LOGS)
def test_soak_coverage_band_on_every_shipped_log(log):
    from bench.estimator import metrics, offsets, read_log, run_flight

    series = read_log(wind_log(log))
    m = metrics([run_flight(series, SIM, seed=31 + i, duration_s=900.0, start_offset_s=o)
                 for i, o in enumerate(offsets(series, 4))])
    assert 0.92 <= m["coverage"] <= 0.98 and m["rmse_m_s"] <= 1.0, m


def test_steady_wind_rmse_after_convergence(cle):
    from bench.estimator import metrics, run_flight

    m = metrics([run_flight(cle, SIM, seed=3, duration_s=300.0, turbulence=False,
                            start_offset_s=40 * 3600.0)])
    assert m["rmse_m_s"] <= 0.5, m
    assert m["coverage"] >= 0.92, m


# stated in configs/estimator.toml terms: converged (eps_W <= 3 m/s, >= 3 updates) this soon after a cold start
STATED_CONVERGENCE_S = {"all sources": 3.0, "drag only": 10.0}


@pytest.mark.parametrize("which", list(STATED_CONVERGENCE_S))
def test_convergence_from_cold_start_within_the_stated_time(cle, which):
    from bench.estimator import run_flight

    p = SIM
    if which == "drag only":
        p = replace(p, wind_report={"enabled": False}, wind_cov={"enabled": False})
    r = run_flight(cle, p, seed=21, duration_s=120.0, start_offset_s=50 * 3600.0, eval_every_s=0.5)
    a = r["rows"]
    conv = a[:, 10] > 0.5
    assert conv.any()
    t_conv = a[np.argmax(conv), 0]
    assert t_conv <= STATED_CONVERGENCE_S[which]
    # before convergence the output says so: large eps, and the estimate after is within its eps mostly
    est = WindEstimator(p)
    e0 = est.estimate(1.0)
    assert not e0.converged and e0.eps_m_s >= 20.0 and e0.tau_s >= p.filter.cold_tau_s
    after = a[a[:, 0] >= t_conv + 10.0]
    err = np.hypot(after[:, 1] - after[:, 3], after[:, 2] - after[:, 4])
    assert np.mean(err <= after[:, 8]) >= 0.85


# ---- gating, resets, time ------------------------------------------------------------------------------

def _from_deg(wn, we):
    """WIND direction (FROM, deg) and speed of a vector blowing TOWARD (wn, we)."""
    return math.degrees(math.atan2(-we, -wn)) % 360.0, math.hypot(wn, we)


def test_dropouts_and_reordering_in_flight(cle, monkeypatch):
    """10 % of the records lost, adjacent records swapped 10 % of the time, and a 20 s blackout."""
    from bench.estimator import metrics, run_flight

    rng = np.random.default_rng(9)
    orig = WindEstimator.feed
    held: list = []
    seen = {"blackout": 0}

    def feed(self, r, sysid=None):
        if 150.0 <= r.t_s < 170.0:
            seen["blackout"] += 1
            return IGNORED
        if rng.random() < 0.1:
            return IGNORED
        if held:
            out = orig(self, r, sysid)
            orig(self, held.pop(), sysid)                     # the older one arrives after the newer one
            return out
        if rng.random() < 0.1:
            held.append(r)
            return IGNORED
        return orig(self, r, sysid)

    monkeypatch.setattr(WindEstimator, "feed", feed)
    run = run_flight(cle, SIM, seed=13, duration_s=400.0, start_offset_s=80 * 3600.0, eval_every_s=0.5)
    a = run["rows"]
    assert seen["blackout"] > 500 and np.all(np.isfinite(a))
    st_ = run["stats"]
    assert st_["rejected"]["out_of_order"] + st_["drag_skipped"]["late"] > 50
    assert st_["drag_skipped"]["velocity_gap"] >= 1                # the blackout restarted the velocity channel
    black = (a[:, 0] >= 150.0) & (a[:, 0] < 170.0)
    assert np.all(np.diff(a[black, 8]) > 0) and np.all(np.diff(a[black, 9]) > 0)   # eps_W and tau grow
    assert a[black, 9][-1] > 19.0
    m = metrics([run])
    assert m["coverage"] >= 0.9 and m["rmse_m_s"] <= 1.0, m


def _vec(r):
    """(north, east) TOWARD of a WIND record."""
    th = math.radians(r.direction_deg)
    return -r.speed_m_s * math.cos(th), -r.speed_m_s * math.sin(th)


def test_wind_report_conventions_and_wind_cov_reading():
    est = WindEstimator(REPORTS_ONLY)
    # from 270 deg (west) at 5 m/s blows toward the east; ArduPilot's signed -90 is the same
    assert est.wind(1.0, 270.0, 5.0) == ACCEPTED
    assert est.wind(1.5, -90.0, 5.0) == ACCEPTED
    e = est.estimate(1.5)
    assert abs(e.north_m_s) < 1e-6 and abs(e.east_m_s - 5.0) < 0.2
    # WIND_COV: var_horiz read as a variance (PX4) or as the spec's 1-sigma
    for is_var, want_r in ((True, 0.5 / 2 + 0.7 ** 2), (False, 0.5 ** 2 / 2 + 0.7 ** 2)):
        p = replace(REPORTS_ONLY, wind_cov={"var_horiz_is_variance": is_var})
        est = WindEstimator(p)
        assert est.wind_cov(1.0, 3.0, -4.0, 0.5) == ACCEPTED
        c0 = p.filter.initial_sigma_m_s ** 2
        post = c0 * want_r / (c0 + want_r)
        e = est.estimate(1.0)
        assert math.isclose(e.cov_nn, post, rel_tol=1e-9)
        assert math.isclose(e.north_m_s, 3.0 * c0 / (c0 + want_r), rel_tol=1e-9)


def test_injected_outliers_are_gated_and_counted(cle, monkeypatch):
    from bench.estimator import metrics, run_flight

    clean = run_flight(cle, SIM, seed=8, duration_s=300.0, start_offset_s=70 * 3600.0)
    # the same flight with outliers: 1 in 5 WIND reports 25 m/s off, 1 in 50 velocity samples 8 m/s off
    rng = np.random.default_rng(4)
    outcome: dict[str, int] = {}
    orig = WindEstimator.feed

    def feed(self, r, sysid=None):
        if r.NAME == "WIND" and rng.random() < 0.2:
            wn, we = _vec(r)
            d, sp = _from_deg(wn + 25.0, we)
            r = dataclasses.replace(r, direction_deg=d, speed_m_s=sp)
        elif r.NAME == "GLOBAL_POSITION_INT" and rng.random() < 0.02:
            r = dataclasses.replace(r, vn_m_s=r.vn_m_s + 8.0)
        else:
            return orig(self, r, sysid)
        out = orig(self, r, sysid)
        outcome[out] = outcome.get(out, 0) + 1
        return out

    monkeypatch.setattr(WindEstimator, "feed", feed)
    dirty = run_flight(cle, SIM, seed=8, duration_s=300.0, start_offset_s=70 * 3600.0)
    # every outlier is gated (or fell between two fused autopilot reports), none is accepted, and counted
    assert set(outcome) <= {GATED, IGNORED} and outcome.get(GATED, 0) > 50, outcome
    gated = sum(dirty["stats"]["gated"].values()) - sum(clean["stats"]["gated"].values())
    assert gated >= outcome[GATED] - 3
    assert dirty["stats"]["resets"] == 0
    assert metrics([dirty])["rmse_m_s"] <= metrics([clean])["rmse_m_s"] + 0.05


def test_sustained_rejection_resets_to_the_new_wind():
    p = replace(REPORTS_ONLY, filter={"adaptive_process_noise": False, "process_noise_per_speed2_per_s": 0.0,
                                      "process_noise_m2_s3": 1e-4})
    est = WindEstimator(p)
    t = 0.0
    for _ in range(100):
        t += 0.5
        assert est.wind(t, *_from_deg(5.0, 0.0)) == ACCEPTED
    out = []
    for _ in range(p.filter.reset_after_rejections):
        t += 0.5
        out.append(est.wind(t, *_from_deg(-15.0, 10.0)))
    assert out[:-1] == [GATED] * (len(out) - 1) and out[-1] == RESET
    assert est.resets == 1 and est.gated["wind"] == len(out)
    e = est.estimate(t)
    assert abs(e.north_m_s + 15.0) < 1e-9 and abs(e.east_m_s - 10.0) < 1e-9
    for _ in range(5):
        t += 0.5
        assert est.wind(t, *_from_deg(-15.0, 10.0)) == ACCEPTED


def test_out_of_sequence_reports_are_down_weighted_and_bounded():
    p = replace(REPORTS_ONLY, filter={"adaptive_process_noise": False, "process_noise_per_speed2_per_s": 0.0})
    q = p.filter.process_noise_m2_s3
    r = p.wind_report.sigma_m_s ** 2
    est = WindEstimator(p)
    assert est.wind(100.0, *_from_deg(4.0, 0.0)) == ACCEPTED
    c_before = est.estimate(100.0).cov_nn
    assert est.wind(97.0, *_from_deg(4.0, 0.0)) == ACCEPTED        # 3 s late: R + q * 3
    c_after = est.estimate(100.0).cov_nn
    r_eff = r + q * 3.0
    assert math.isclose(c_after, c_before * r_eff / (c_before + r_eff), rel_tol=1e-9)
    assert est.filter_time_s == 100.0
    assert est.wind(100.0 - p.filter.max_lag_s - 0.1, *_from_deg(4.0, 0.0)) == "too_old"
    assert est.rejected["too_old"] == 1
    # a shuffled burst ends near the in-order result
    rng = np.random.default_rng(1)
    times = 20.0 + np.arange(20) * 0.25
    a, b = WindEstimator(p), WindEstimator(p)
    for t in times:
        a.wind(t, *_from_deg(3.0, -2.0))
    for t in rng.permutation(times):
        b.wind(float(t), *_from_deg(3.0, -2.0))
    ea, eb = a.estimate(30.0), b.estimate(30.0)
    assert abs(ea.north_m_s - eb.north_m_s) < 0.05 and abs(ea.east_m_s - eb.east_m_s) < 0.05
    assert abs(eb.eps_m_s - ea.eps_m_s) < 0.05 * ea.eps_m_s


def test_eps_and_tau_grow_with_staleness_through_a_dropout():
    p = REPORTS_ONLY
    est = WindEstimator(replace(p, wind_report={"delay_s": 1.5}))
    for k in range(1, 40):
        est.wind(k * 0.5, *_from_deg(6.0, 1.0))
    t_last = 39 * 0.5
    prev_eps = 0.0
    for dt in (0.0, 1.0, 5.0, 30.0, 120.0):
        e = est.estimate(t_last + dt)
        assert e.eps_m_s > prev_eps
        assert math.isclose(e.tau_s, dt + 1.5, rel_tol=1e-12)
        prev_eps = e.eps_m_s
    e = est.estimate(t_last + 60.0)
    assert e.sources == ()                                      # nothing accepted within source_recent_s
    assert est.estimate(t_last).sources == ("wind",)
    assert est.estimate(t_last + 1e7).eps_m_s <= math.sqrt(p.chi2_2dof) * p.filter.max_sigma_m_s + 1e-9


def test_bad_input_is_rejected_and_counted_per_reason():
    est = WindEstimator(SIM)
    nan, inf = math.nan, math.inf
    cases = [
        (lambda: est.wind(1.0, nan, 5.0), "nonfinite"),
        (lambda: est.wind(1.0, 90.0, inf), "nonfinite"),
        (lambda: est.wind_cov(1.0, 1.0, 1.0, nan), "nonfinite"),
        (lambda: est.position(1.0, inf, 0.0, 30.0), "nonfinite"),
        (lambda: est.attitude(1.0, 0.0, nan, 0.0), "nonfinite"),
        (lambda: est.wind(nan, 90.0, 5.0), "nonfinite"),
        (lambda: est.wind(0.0, 90.0, 5.0), "zero_time"),
        (lambda: est.position(-3.0, 1.0, 1.0, 30.0), "zero_time"),
        (lambda: est.position(1.0, 300.0, 0.0, 30.0), "impossible_value"),
        (lambda: est.wind(1.0, 90.0, 500.0), "impossible_value"),
        (lambda: est.wind(1.0, 90.0, -1.0), "impossible_value"),
        (lambda: est.wind_cov(1.0, 1.0, 1.0, -0.5), "impossible_value"),
        (lambda: est.attitude(1.0, math.radians(80.0), 0.0, 0.0), "impossible_value"),
        (lambda: est.position(1.0, 1.0, 1.0, 30.0, sysid=7), "wrong_sysid"),
        (lambda: est.position(1.0, 1.0, 1.0, 30.0, sysid=1), PENDING),
        (lambda: est.position(1.0, 1.0, 1.0, 30.0), "repeated_time"),
        (lambda: est.position(0.9, 1.0, 1.0, 30.0), "out_of_order"),
        (lambda: est.attitude(1.0, 0.0, 0.0, 0.0), PENDING),
        (lambda: est.attitude(1.0, 0.0, 0.0, 0.0), "repeated_time"),
        (lambda: est.position(5000.0, 1.0, 1.0, 30.0), "time_jump"),
    ]
    want: dict[str, int] = {}
    for call, expect in cases:
        assert call() == expect
        if expect in E.REASONS:
            want[expect] = want.get(expect, 0) + 1
    assert {k: v for k, v in est.rejected.items() if v} == want
    e = est.estimate(2.0)
    assert all(math.isfinite(x) for x in (e.north_m_s, e.east_m_s, e.cov_nn, e.eps_m_s, e.tau_s))
    with pytest.raises(InputError):
        est.estimate(nan)


def test_a_new_time_base_after_consistent_jumps():
    p = SIM
    est = WindEstimator(p)
    for k in range(1, 30):
        est.position(1000.0 + 0.1 * k, 5.0, 0.0, 30.0)
    n = p.input.time_rebase_after
    out = [est.position(1.0 + 0.1 * k, 5.0, 0.0, 30.0) for k in range(n)]   # the autopilot rebooted
    assert out[:-1] == ["time_jump"] * (n - 1) and out[-1] != "time_jump"
    assert est.rebases == 1 and est.rejected["time_jump"] == n - 1
    assert est.position(1.0 + 0.1 * n, 5.0, 0.0, 30.0) in (PENDING, ACCEPTED)


def test_a_lone_forward_glitch_is_rejected_and_a_blackout_end_is_believed():
    est = WindEstimator(SIM)
    for k in range(1, 11):
        assert est.attitude(0.1 * k - 0.01, 0.0, -0.17, 0.0) == PENDING
        assert est.position(0.1 * k, 5.0, 0.0, 30.0) in (PENDING, ACCEPTED)
    assert est.position(21.0, 5.0, 0.0, 30.0) == "time_jump"          # one record stamped 20 s ahead
    assert est.attitude(1.09, 0.0, -0.17, 0.0) == PENDING              # the streams go on undisturbed
    assert est.position(1.1, 5.0, 0.0, 30.0) == ACCEPTED
    # a 10 s blackout of every stream: the first record after it is doubted, the second confirms it
    assert est.attitude(11.09, 0.0, -0.17, 0.0) == "time_jump"
    assert est.position(11.1, 5.0, 0.0, 30.0) == PENDING               # velocity channel restarted (gap)
    assert est.rejected["time_jump"] == 2 and est.rebases == 0 and est.drag_skipped["velocity_gap"] == 1


def test_ground_and_disabled_sources_and_unknown_messages():
    est = WindEstimator(SIM)
    assert est.position(1.0, 0.0, 0.0, 0.5) == PENDING          # on the ground: no drag model
    assert est.drag_skipped["not_airborne"] == 1
    assert est.airspeed(1.0, 12.0, 90.0) == IGNORED               # no airspeed sensor by default

    class Battery:
        NAME = "BATTERY_STATUS"
    assert est.feed(Battery()) == IGNORED


@pytest.mark.parametrize("drag", [False, True])
def test_airspeed_sensor_corrects_the_mean(drag):
    p = replace(SIM, airspeed={"enabled": True}, wind_report={"enabled": False},
                wind_cov={"enabled": False}, drag={"enabled": drag})
    est = WindEstimator(p)
    w = np.array([3.0, -4.0])
    rng = np.random.default_rng(2)
    t = 0.0
    for k in range(1, 3001):
        t = 0.05 * k
        om = math.radians(2.0)                                   # the heading turns at 2 deg/s
        hd = om * t
        h = np.array([math.cos(hd), math.sin(hd)])
        right = np.array([-h[1], h[0]])                          # NED: right of the heading
        v = w + 12.0 * h
        # thrust: f = dv/dt + D(v_air) = 12 om right + mcoef 12 h, as roll and pitch in the yaw frame
        f = 12.0 * om * right + p.drag.mcoef_per_s * 12.0 * h
        pitch = -math.atan(float(f @ h) / E.G)
        roll = math.atan(float(f @ right) * math.cos(pitch) / E.G)
        est.attitude(t - 0.01, roll, pitch, hd)
        est.position(t, v[0] + rng.normal(0, 0.05), v[1] + rng.normal(0, 0.05), 30.0)
        if k % 5 == 0:
            assert est.airspeed(t, 12.0 + rng.normal(0, 0.3), math.degrees(hd)) == ACCEPTED
    e = est.estimate(t)
    assert est.accepted["airspeed"] == 600
    err = e.mean_ne_m_s - w
    assert abs(float(err @ h)) < 0.3                              # the component along the heading
    if drag:
        assert np.hypot(*err) < 0.3
    # alone it only corrects the mean (isotropic covariance kept): it says it has not converged
    assert e.converged is drag and ("drag" in e.sources) is drag and "airspeed" in e.sources


def test_feed_mavlink_converts_wire_units():
    class Msg:
        def __init__(self, typ, sysid=1, **kw):
            self._t, self._s = typ, sysid
            self.__dict__.update(kw)

        def get_type(self):
            return self._t

        def get_srcSystem(self):
            return self._s

    est = WindEstimator(replace(SIM, wind_report={"min_interval_s": 0.0, "delay_s": 0.0}))
    assert est.feed_mavlink(Msg("ATTITUDE", roll=0.0, pitch=-0.17, yaw=0.0), 1.0) == PENDING
    assert est.feed_mavlink(Msg("GLOBAL_POSITION_INT", vx=1200, vy=-50, relative_alt=30000), 1.05) == PENDING
    assert est._v0 == 12.0 and est._v1 == -0.5
    assert est.feed_mavlink(Msg("WIND", direction=180.0, speed=4.0), 1.1) == ACCEPTED
    assert est.estimate(1.1).north_m_s > 3.0                       # from the south: toward the north
    assert est.feed_mavlink(Msg("WIND_COV", sysid=9, wind_x=1.0, wind_y=1.0, var_horiz=0.5), 1.2) == "wrong_sysid"
    assert est.feed_mavlink(Msg("HEARTBEAT"), 1.3) == IGNORED


# ---- never NaN ---------------------------------------------------------------------------------------------

weird = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, -0.0, 1e300, -1e300, 5e-324]),
                  st.floats(-100.0, 100.0))
times = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-5.0, 200.0),
                  st.sampled_from([0.0, 1.0, 1.0, 1e12]))
record = st.tuples(st.sampled_from(["wind", "wind_cov", "position", "attitude", "airspeed"]), times,
                   weird, weird, weird, st.sampled_from([None, 1, 2]))


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.lists(record, max_size=60), st.floats(0.1, 500.0), st.booleans())
def test_fuzzed_records_never_produce_nan(records, t_query, airspeed):
    p = replace(SIM, airspeed={"enabled": airspeed})
    est = WindEstimator(p)
    for kind, t, a, b, c, sysid in records:
        if kind == "wind":
            out = est.wind(t, a, b, sysid=sysid)
        elif kind == "wind_cov":
            out = est.wind_cov(t, a, b, c, sysid=sysid)
        elif kind == "position":
            out = est.position(t, a, b, c, sysid=sysid)
        elif kind == "attitude":
            out = est.attitude(t, a, b, c, sysid=sysid)
        else:
            out = est.airspeed(t, a, b, sysid=sysid)
        assert out in (ACCEPTED, GATED, RESET, PENDING, IGNORED) or out in E.REASONS
        for tq in (t_query, t_query + 1e6):
            e = est.estimate(tq)
            vals = (e.north_m_s, e.east_m_s, e.cov_nn, e.cov_ne, e.cov_ee, e.eps_m_s, e.tau_s)
            assert all(math.isfinite(v) for v in vals), (kind, t, a, b, c, e)
            assert e.eps_m_s > 0.0 and e.tau_s >= 0.0 and e.cov_nn > 0.0
    x, P = est.state
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(P))


# ---- configuration -------------------------------------------------------------------------------------------

def test_shipped_config_equals_the_defaults():
    secs = load_sections(CONFIG, SECTIONS)
    assert EstimatorParams.from_sections(secs) == EstimatorParams()
    assert secs["fleet_wind"] == SECTIONS["fleet_wind"]()
    from agent.core.params import PlannerParams

    assert EstimatorParams().confidence == PlannerParams().confidence      # the built-in default only
    assert not EstimatorParams().drag.enabled                              # off unless calibrated
    p = EstimatorParams.from_sections(secs, confidence=0.9)
    assert p.confidence == 0.9 and p.chi2_2dof == pytest.approx(-2.0 * math.log(0.1))


@pytest.mark.parametrize("text, match", [
    ("[filter]\nconfidence = 0.9\n", r"\[filter\]\.confidence: 0.9 is no longer set .*uav.toml \[planner\] confidence"),
    ("[fleet_wind]\nconfidence = 0.95\n", r"\[fleet_wind\]\.confidence: 0.95 is no longer set"),
    ("[drag]\nenabled = true\n", r"\[drag\]\.enabled: true needs 'airframe'.*ewr calibrate"),
    ("[disagreement]\nmin_reports = 20\n", r"\[disagreement\]\.min_reports"),
    ("[wind_report]\nrequire_airborne = 1\n", r"expected true or false"),
    ("[filter]\ngate_probability = 1.0\n", r"\[filter\]\.gate_probability"),
    ("[drag]\nmcoef_per_s = 0.0\n", r"\[drag\]\.mcoef_per_s: 0.0 is out of range"),
    ("[input]\nexpected_sysid = 300\n", r"\[input\]\.expected_sysid"),
    ("[wind_cov]\nvar_horiz_is_variance = 1\n", r"expected true or false"),
    ("[airspeed]\nsigma_m_s = nan\n", r"sigma_m_s: nan is out of range"),
])
def test_config_errors_name_the_key(tmp_path, text, match):
    f = tmp_path / "estimator.toml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=match):
        load_sections(f, SECTIONS)


def test_param_classes_validate_directly():
    with pytest.raises(ConfigError, match="initial_sigma_m_s"):
        FilterParams(initial_sigma_m_s=100.0, max_sigma_m_s=20.0)
    with pytest.raises(ConfigError, match="max_tilt_deg"):
        InputParams(max_tilt_deg=90.0)
    with pytest.raises(ConfigError, match="delay_s"):
        WindReportParams(delay_s=-1.0)
    with pytest.raises(ConfigError, match="extra_sigma_m_s"):
        WindCovParams(extra_sigma_m_s=-1.0)
    with pytest.raises(ConfigError, match="min_airspeed_m_s"):
        AirspeedParams(min_airspeed_m_s=-1.0)
    with pytest.raises(ValueError, match="backend"):
        WindEstimator(backend="numpy")


# ---- the autopilot's report: airborne only, real estimates only; disagreement with the filter ---------------

def test_autopilot_reports_only_airborne_and_only_estimates():
    p = replace(EstimatorParams(), wind_report={"min_interval_s": 0.0, "delay_s": 0.0},
                wind_cov={"min_interval_s": 0.0, "delay_s": 0.0})
    est = WindEstimator(p)
    assert est.wind(1.0, 90.0, 5.0) == IGNORED                      # no position yet: not airborne
    est.position(1.5, 0.0, 0.0, 0.0)
    assert est.wind(2.0, 90.0, 5.0) == IGNORED                      # on the ground
    assert est.report_skipped == {"not_airborne": 2, "not_estimate": 0}
    est.position(2.5, 0.0, 0.0, 30.0)
    assert est.wind(3.0, -180.0, 0.0) == IGNORED                    # ArduCopter's "no estimate", even airborne
    assert est.wind_cov(3.2, 0.0, 0.0, 0.0) == IGNORED
    assert est.report_skipped["not_estimate"] == 2
    assert est.wind(3.5, 90.0, 5.0) == ACCEPTED
    assert est.wind(2.6 + p.wind_report.max_position_age_s, 90.0, 5.0) == IGNORED   # the altitude is stale
    assert est.wind(6.0, 90.0, 5.0, airborne=True) == ACCEPTED      # the caller knows (landed_state IN_AIR)
    est.position(6.5, 0.0, 0.0, 30.0)
    assert est.wind(7.0, 90.0, 5.0, airborne=False) == IGNORED
    assert est.wind_cov(7.5, 0.0, -5.0, 0.5) == ACCEPTED
    assert est.report_skipped == {"not_airborne": 4, "not_estimate": 2}
    assert est.stats()["report_skipped"] == est.report_skipped
    off = WindEstimator(replace(p, wind_report={"require_airborne": False}))
    assert off.wind(1.0, 90.0, 5.0) == ACCEPTED and off.wind(2.0, -180.0, 0.0) == IGNORED


def test_disagreement_is_detected_widens_eps_and_clears():
    p = replace(REPORTS_ONLY, filter={"reset_after_rejections": 4})
    est = WindEstimator(p)
    t = 0.0
    for _ in range(30):                                             # consistent reports: no verdict
        t += 0.5
        est.wind(t, *_from_deg(5.0, 0.0))
    e0 = est.estimate(t)
    assert not e0.disagreement and e0.n_disagreements == 0
    outs = []
    for _ in range(3):                                              # the reports jump by 10 m/s
        t += 0.5
        outs.append(est.wind(t, *_from_deg(-5.0, 0.0)))
    e1 = est.estimate(t)
    assert outs == [GATED, GATED, GATED] and e1.disagreement and e1.n_disagreements == 1
    quiet = WindEstimator(replace(p, disagreement={"widen": False}))
    tq = 0.0
    for k in range(33):
        tq += 0.5
        quiet.wind(tq, *_from_deg(5.0 if k < 30 else -5.0, 0.0))
    eq = quiet.estimate(tq)
    assert eq.disagreement and eq.north_m_s == pytest.approx(e1.north_m_s)
    # the rule: per-axis covariance + max |y|^2 / 2 over the window, so eps_W spans the 10 m/s gap
    assert e1.cov_nn == pytest.approx(eq.cov_nn + 0.5 * max(y2 for _, y2 in est._dis_win))
    assert e1.eps_m_s >= 10.0 > eq.eps_m_s
    for _ in range(40):                                             # the filter resets to the new wind ...
        t += 0.5
        est.wind(t, *_from_deg(-5.0, 0.0))
    e2 = est.estimate(t)                                            # ... and, the window refilled, agrees again
    assert not e2.disagreement and e2.n_disagreements == 1 and e2.north_m_s == pytest.approx(-5.0, abs=0.3)
    assert est.stats()["disagreements"] == 1 and est.resets == 1
    off = WindEstimator(replace(p, disagreement={"enabled": False}))
    for k in range(33):
        off.wind(0.5 * (k + 1), *_from_deg(5.0 if k < 30 else -5.0, 0.0))
    assert not off.estimate(16.5).disagreement


def test_old_call_signatures_still_work():
    est = WindEstimator()                                           # defaults: the shipped config's values
    assert not est.params.drag.enabled and est.params.confidence == 0.95
    est.position(1.0, 0.0, 0.0, 30.0)
    assert est.wind(1.2, 90.0, 5.0) == ACCEPTED                     # no airborne argument: judged by altitude
    e = est.estimate(2.0)
    assert e == dataclasses.replace(e) and len(dataclasses.astuple(e)) == 19
    with pytest.raises(ConfigError, match="confidence"):
        EstimatorParams(confidence=1.0)
    with pytest.raises(ConfigError, match=r"uav.toml \[planner\] confidence"):
        FilterParams(confidence=0.95)
    with pytest.raises(ConfigError, match="airframe"):
        DragParams(enabled=True)
