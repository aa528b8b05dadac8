"""The wind variability a UAV measured itself (WindEstimate.variability_m_s, issue 20 item 1): the spread of
its own recent estimates, small in steady air, large in gusts; eps_W stands in until there are samples."""

from __future__ import annotations

import math

import numpy as np

from agent.core.estimation.estimator import WindEstimator
from agent.core.estimation.params import EstimatorParams


def _fly(gust_sigma_m_s: float, seed: int = 3, seconds: int = 240):
    rng = np.random.default_rng(seed)
    est = WindEstimator(EstimatorParams())
    out = []
    for k in range(1, seconds + 1):
        t = float(k)
        est.position(t, 0.0, 0.0, 30.0, sysid=1)
        if k % 2 == 0:   # WIND at 0.5 Hz, from 200 deg at 6 m/s plus gusts of this sigma per axis
            n, e = -6.0 * math.cos(math.radians(200)), -6.0 * math.sin(math.radians(200))
            n += gust_sigma_m_s * rng.standard_normal()
            e += gust_sigma_m_s * rng.standard_normal()
            speed, frm = math.hypot(n, e), math.degrees(math.atan2(-e, -n)) % 360.0
            est.wind(t, frm, speed, sysid=1)
        out.append(est.estimate(t))
    return out


def test_steady_air_has_small_variability_and_gusts_large():
    steady = _fly(0.0)[-1]
    gusty = _fly(1.0)[-1]
    assert steady.converged and gusty.converged
    assert steady.variability_m_s < 0.3
    assert gusty.variability_m_s > 0.8 > 3 * steady.variability_m_s


def test_too_few_samples_stand_in_with_eps():
    first = _fly(0.0, seconds=6)[-1]
    assert first.variability_m_s == first.eps_m_s
