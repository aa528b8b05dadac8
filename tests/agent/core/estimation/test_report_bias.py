"""The autopilot reports' constant bias in the estimate: the estimator tracks how much of it its estimates carry.

A WIND / WIND_COV report's bias is the same in every report, so no averaging removes it from a window mean
([wind_report] bias_sigma_m_s). The filter is linear, so the estimate's error from a bias b is exactly
s x b, s the estimates' sensitivity the estimator propagates through every predict and update: about 1 when
the reports are the only wind measurement (a real autopilot, drag channel off), much less when the
calibrated drag channel measures the wind too (the campaign's sim airframe). Checked here by flying the
same telemetry twice, once with a bias added to every report.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from agent.core.estimation.estimator import WindEstimator
from agent.core.estimation.params import EstimatorParams, sim_bridge_params
from bench.estimator import read_log, run_flight
from tests.paths import SHARED_DATA

STORM = SHARED_DATA / "wind" / "iem_asos_MSP_2010-10-23_28_storm.csv"


def _records(seed: int, seconds: float) -> list:
    if not STORM.exists():
        pytest.skip(f"no wind log at {STORM} (../shared/data beside the checkout)")
    recs: list = []
    run_flight(read_log(STORM), sim_bridge_params(), seed=seed, duration_s=seconds,
               record_hook=lambda r, st: recs.append(r))
    return recs


def _biased(r, bn: float, be: float):
    """The record with (bn, be) added to the wind it reports (WIND: the direction it blows from)."""
    kind = type(r).__name__
    if "Wind" not in kind or not hasattr(r, "direction_deg"):
        return r
    d = math.radians(r.direction_deg)
    n, e = -r.speed_m_s * math.cos(d) + bn, -r.speed_m_s * math.sin(d) + be
    return dataclasses.replace(r, direction_deg=math.degrees(math.atan2(-e, -n)) % 360.0, speed_m_s=math.hypot(n, e))


def _linear(p: EstimatorParams) -> EstimatorParams:
    """Fixed process noise (not adapted, not scaled by |W|^2) and no gate: the filter is then exactly linear
    in its measurements."""
    return dataclasses.replace(p, filter=dataclasses.replace(p.filter, adaptive_process_noise=False,
                                                             process_noise_per_speed2_per_s=0.0,
                                                             gate_probability=1.0 - 1e-15))


@pytest.mark.parametrize("drag", [True, False])
def test_the_estimates_error_from_a_report_bias_is_the_tracked_share_of_it(drag):
    recs = _records(seed=5, seconds=300.0)
    p = _linear(sim_bridge_params() if drag else EstimatorParams())
    b = (0.3, -0.2)
    clean, biased = WindEstimator(p), WindEstimator(p)
    worst, shares = 0.0, []
    for r in recs:
        clean.feed(r, 1)
        biased.feed(_biased(r, *b), 1)
        t = r.t_s
        if t > 60.0 and type(r).__name__.startswith("Wind"):
            e0, e1 = clean.estimate(t), biased.estimate(t)
            s = biased._bw
            assert clean._bw == pytest.approx(s, abs=1e-12)                # the share does not depend on the data
            worst = max(worst, abs(e1.north_m_s - e0.north_m_s - s * b[0]), abs(e1.east_m_s - e0.east_m_s - s * b[1]))
            shares.append(s)
    assert shares and worst < 1e-6
    if drag:
        assert 0.0 < np.median(shares) < 0.5            # the calibrated drag channel carries most of the wind
    else:
        assert np.median(shares) == pytest.approx(1.0, abs=1e-3)   # the reports alone: the whole bias


def test_the_window_means_bias_term_is_the_share_it_carries():
    """mean_eps_m_s counts the bias radius times the window's mean share: the whole bias_sigma_m_s with the
    reports alone, less with the drag channel; the window mean's actual shift from a bias is that share."""
    recs = _records(seed=6, seconds=240.0)
    out = {}
    for drag in (True, False):
        p = sim_bridge_params() if drag else EstimatorParams()
        est, big = WindEstimator(p), WindEstimator(dataclasses.replace(
            p, wind_report=dataclasses.replace(p.wind_report, bias_sigma_m_s=3.0)))
        for r in recs:
            est.feed(r, 1)
            big.feed(r, 1)
        e, eb = est.estimate(recs[-1].t_s), big.estimate(recs[-1].t_s)
        assert math.isfinite(e.mean_eps_m_s)
        k2 = est._chi2_out
        # the bias term alone: the difference of the two window-mean variances over the two bias variances
        share2 = (eb.mean_eps_m_s ** 2 - e.mean_eps_m_s ** 2) / (k2 * (3.0 ** 2 - p.wind_report.bias_sigma_m_s ** 2))
        out[drag] = share2
    assert out[False] == pytest.approx(1.0, abs=1e-6)
    assert out[True] < 0.25
