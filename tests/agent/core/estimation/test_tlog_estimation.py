"""The estimator on real ArduCopter SITL telemetry (the recorded tlogs), against the true wind of each run.

The true wind is the SITL run's SIM_WIND_* (the recordings' README). "In flight" is relative altitude
>= 5 m after the first converged estimate of the boot (``bench.estimator.replay_tlog``).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from agent.core.estimation.estimator import WindEstimator
from agent.core.estimation.params import EstimatorParams, sim_bridge_params
from tests.paths import SHARED_DATA

SITL = SHARED_DATA / "ardupilot-sitl"
pytestmark = pytest.mark.skipif(not (SITL / "companion-delivery-wind5.tlog").exists(),
                                reason=f"recorded ArduCopter tlogs not found in {SITL}")

_cache: dict = {}


def calibrated() -> EstimatorParams:
    """The drag channel as `ewr calibrate companion-delivery-wind5.tlog --wind-from-deg 90 --wind-speed-m-s 5`
    fits ArduCopter SITL (tests/agent/core/estimation/test_calibration.py checks the fit itself)."""
    if "calibrated" not in _cache:
        from agent.cli.calibrate import calibrate

        fit = calibrate(SITL / "companion-delivery-wind5.tlog", wind_from_deg=90.0, wind_speed_m_s=5.0)
        _cache["calibrated"] = dataclasses.replace(EstimatorParams(), drag=fit.drag_params("delivery-wind5"))
    return _cache["calibrated"]


def replay(name: str, which: str) -> dict:
    from bench.estimator import RECORDED_FLIGHTS, replay_tlog

    key = (name, which)
    if key not in _cache:
        p = {"default": EstimatorParams, "calibrated": calibrated, "sim_bridge drag": sim_bridge_params}[which]()
        _cache[key] = replay_tlog(SITL / name, p, *RECORDED_FLIGHTS[name])
    return _cache[key]


def test_delivery_in_flight_estimate_within_1_m_s_of_the_true_wind():
    r = replay("companion-delivery-wind5.tlog", "default")
    assert r["samples"] >= 0.95 * r["in_flight_samples"] > 700
    assert r["max_m_s"] <= 1.0 and r["rmse_m_s"] <= 0.8, r
    assert r["max_any_m_s"] <= 1.0                         # every in-flight sample, converged or not
    assert r["coverage"] >= 0.95 and r["disagreement_share"] == 0.0
    st = r["stats"]
    assert st["report_skipped"]["not_estimate"] > 50 and st["report_skipped"]["not_airborne"] > 10
    assert st["gated"]["wind"] == 0 and st["resets"] == 0


def test_no_made_up_calm_on_the_ground():
    """Before takeoff ArduCopter streams WIND 0 from -180: the estimator must not report a converged calm."""
    from agent.adapters.tlog import read_tlog

    est = WindEstimator(EstimatorParams())
    t_takeoff = None
    for r in read_tlog(SITL / "companion-delivery-wind5.tlog"):
        est.feed(r, 1)
        if r.NAME == "GLOBAL_POSITION_INT" and r.alt_rel_m > 1.0:
            t_takeoff = r.t_s
            break
    e = est.estimate(t_takeoff)
    assert not e.converged and e.eps_m_s >= 20.0 and e.n_updates == 0
    assert est.report_skipped["not_estimate"] > 50


@pytest.mark.parametrize("name, rmse_m_s, max_m_s", [
    ("companion-flight-wind5.tlog", 0.8, 1.0),
    ("companion-delivery-wind5.tlog", 0.8, 1.0),
    ("companion-strongwind12.tlog", 0.8, 1.2),
    ("companion-turbulent-wind8.tlog", 1.1, 1.4),       # turbulence 2: the truth here is the mean wind
    ("companion-reboot-midflight.tlog", 0.8, 1.0),
])
def test_every_recorded_flight_default_and_calibrated(name, rmse_m_s, max_m_s):
    d = replay(name, "default")
    assert d["samples"] > 20 and d["rmse_m_s"] <= rmse_m_s and d["max_m_s"] <= max_m_s, d
    assert d["coverage"] >= 0.95
    c = replay(name, "calibrated")                     # calibrated on the delivery flight, judged on each
    assert c["samples"] > 20 and c["rmse_m_s"] <= 1.0 and c["max_m_s"] <= 1.5, c
    assert c["coverage"] >= 0.9


def test_uncalibrated_drag_is_caught_by_the_disagreement_test():
    """sim_bridge's drag model on ArduCopter diverges (the issue's 33 m/s); the window test must flag it,
    widen eps_W to cover the truth and keep the estimate from saying converged."""
    from bench.estimator import toward_ne

    r = replay("companion-delivery-wind5.tlog", "sim_bridge drag")
    a = r["rows"]
    fl = a[:, 2] >= 5.0
    wn, we = toward_ne(90.0, 5.0)
    err = np.hypot(a[fl, 3] - wn, a[fl, 4] - we)
    assert err.max() > 20.0                                    # the divergence is real
    assert a[fl, 7].mean() > 0.95 and r["stats"]["disagreements"] >= 1
    assert np.mean(err <= a[fl, 5]) >= 0.95                    # widened eps_W covers the true wind
    assert a[fl, 6].mean() < 0.05                              # and the estimate does not claim convergence
    assert math.isfinite(r["rmse_m_s"]) or r["samples"] == 0
