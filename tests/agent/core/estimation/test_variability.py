"""The wind variability a UAV measured itself (WindEstimate.variability_m_s, issue 20 item 1): the spread of
its own recent estimates, small in steady air, large in gusts; eps_W stands in until there are samples."""

from __future__ import annotations

import math

import numpy as np
import pytest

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
    assert math.isnan(first.mean_north_m_s) and math.isnan(first.mean_variability_m_s)


TRUE_N, TRUE_E = -6.0 * math.cos(math.radians(200)), -6.0 * math.sin(math.radians(200))


def test_the_window_mean_is_closer_to_the_mean_wind_than_the_latest_estimate():
    """In gusts the latest estimate follows them; the mean of the window's estimates is the mean wind's
    estimate (what an edge's energy follows), with the turbulence left in it as its variability radius."""
    p = EstimatorParams().filter
    latest, mean = [], []
    for seed in range(6):
        for e in _fly(1.0, seed=seed)[120:]:
            latest.append(math.hypot(e.north_m_s - TRUE_N, e.east_m_s - TRUE_E))
            mean.append(math.hypot(e.mean_north_m_s - TRUE_N, e.mean_east_m_s - TRUE_E))
    assert np.median(mean) < 0.7 * np.median(latest), (np.median(mean), np.median(latest))
    e = _fly(1.0)[-1]
    # hovering, the UAV's track through the air is -W t: the samples (2 s apart, 60 s window) are 12 m apart
    t = np.arange(0.0, p.variability_window_s, 2.0)
    x = 6.0 * np.abs(t[:, None] - t[None, :]) / p.turbulence_length_m
    g = ((1.0 - 0.25 * x) * np.exp(-x)).mean()
    ratio = e.mean_variability_m_s / e.variability_m_s
    assert ratio == pytest.approx(math.sqrt(g), rel=0.05)
    assert 0.0 < ratio < 1.0


def _hover_in_correlated_gusts(seed: int, sigma_m_s: float, window_s: int, speed_m_s: float = 6.0):
    """Hover in frozen isotropic turbulence (integral length L_u) swept past at the mean wind: the gust along
    the wind has correlation exp(-r / L_u) at separation r = |W| dt, the one across it (1 - r / 2 L_u) exp(-r /
    L_u) (Dryden), drawn exactly (Cholesky); WIND at 0.5 Hz; the estimate after ``window_s`` s at height."""
    p = EstimatorParams()
    rng = np.random.default_rng(seed)
    est = WindEstimator(p)
    t = np.arange(1, window_s + 1, dtype=float)
    x = speed_m_s * np.abs(t[:, None] - t[None, :]) / p.filter.turbulence_length_m
    along = sigma_m_s * np.linalg.cholesky(np.exp(-x) + 1e-9 * np.eye(t.size)) @ rng.standard_normal(t.size)
    across = sigma_m_s * np.linalg.cholesky((1 - 0.5 * x) * np.exp(-x) + 1e-9 * np.eye(t.size)) @ rng.standard_normal(t.size)
    un, ue = -math.cos(math.radians(200)), -math.sin(math.radians(200))     # the direction the wind blows to
    n0, e0 = speed_m_s * un, speed_m_s * ue
    for k in range(1, window_s + 1):
        gn, ge = along[k - 1] * un - across[k - 1] * ue, along[k - 1] * ue + across[k - 1] * un
        est.position(float(k), 0.0, 0.0, 30.0, sysid=1)
        if k % 2 == 0:
            n, e = n0 + gn, e0 + ge
            est.wind(float(k), math.degrees(math.atan2(-e, -n)) % 360.0, math.hypot(n, e), sysid=1)
    return est.estimate(float(window_s)), (n0, e0)


def test_a_short_hover_window_in_correlated_gusts_is_corrected_for_its_correlation():
    """A launch measures its variability over a short hover, whose samples see the same few gusts: their
    spread about their own mean is biased low (by 1 - g) and their mean is off the mean wind by the turbulence
    left in it (variance g sigma^2). Corrected, the spread estimates sigma and the window mean's radius covers
    the mean wind at about the 95 % claim; uncorrected (the spread as measured, the window mean's radius the
    large-window asymptote of the earlier rule) both fall short."""
    k = math.sqrt(-2.0 * math.log(0.05))          # the 2-D radius at 95 %
    sig, covered, raw_sig, raw_cov = [], 0, [], 0
    runs = 200
    for seed in range(runs):
        e, (n0, e0) = _hover_in_correlated_gusts(seed, 1.0, 20)
        g_frac = (e.mean_variability_m_s / e.variability_m_s) ** 2          # g
        sig.append(e.variability_m_s / k)
        raw = e.variability_m_s * math.sqrt(max(1.0 - g_frac, 0.2))        # the spread as measured
        raw_sig.append(raw / k)
        err = math.hypot(e.mean_north_m_s - n0, e.mean_east_m_s - e0)
        covered += err <= math.hypot(e.mean_variability_m_s, e.mean_eps_m_s)
        raw_cov += err <= math.hypot(raw * min(1.0, math.sqrt(2.0 * 12.5 / 18.0)), e.mean_eps_m_s)
    rms = math.sqrt(np.mean(np.square(sig)))
    raw_rms = math.sqrt(np.mean(np.square(raw_sig)))
    # per-axis sigma 1 m/s, from 10 samples of the filter's (smoothed) estimates: corrected it is within 30 %
    assert 0.7 < rms < 1.3 and raw_rms < 0.6 * rms, (rms, raw_rms)
    # (the window mean's estimator term averages no better than the turbulence the filter lags behind, so it
    # is a larger, shared part of both radii: the two coverages differ by less than the radii do)
    assert covered / runs >= 0.88 and raw_cov / runs < covered / runs - 0.04, (raw_cov / runs, covered / runs)


def test_without_the_window_mean_a_decision_uses_the_latest_estimate():
    """[filter] window_mean_output = false: no mean fields, and the decision's wind is the latest estimate with
    the measured spread (the pipeline's fallback; old flight logs without the fields decide the same way)."""
    from dataclasses import replace

    from agent.core.pipeline import decision_mean, estimate_record

    on = EstimatorParams()
    off = replace(on, filter=replace(on.filter, window_mean_output=False))
    for params in (on, off):
        est = WindEstimator(params)
        for k in range(1, 121):
            est.position(float(k), 0.0, 0.0, 30.0, sysid=1)
            if k % 2 == 0:
                est.wind(float(k), 200.0 + 10.0 * math.sin(k / 7.0), 6.0 + math.cos(k / 5.0), sysid=1)
        e = est.estimate(120.0)
        (n, ea), var = decision_mean(estimate_record(e, 120.0))
        if params is on:
            assert (n, ea, var) == (e.mean_north_m_s, e.mean_east_m_s, e.mean_variability_m_s)
            assert var < e.variability_m_s
        else:
            assert math.isnan(e.mean_north_m_s)
            assert (n, ea, var) == (e.north_m_s, e.east_m_s, e.variability_m_s)
    assert {estimate_record(e, 120.0)[k] for k in ("mean_north_m_s", "mean_east_m_s", "mean_variability_m_s")} \
        == {None}                                                  # the flight log writes no NaN
    old = {k: v for k, v in estimate_record(e, 120.0).items() if not k.startswith("mean_")}
    assert decision_mean(old) == ((e.north_m_s, e.east_m_s), e.variability_m_s)


def test_the_window_means_own_estimator_error_is_the_filters_averaged_over_the_window():
    """mean_eps_m_s: the filter's random-walk error averaged over the window (variance x max(2 tau_f / span,
    g), tau_f = P / q, g the window's correlation in the air mass: a filter lagging a turbulence correlated
    over the window is off by the same amount all along it), smaller than eps_W in gusts, where the adapted
    process noise makes eps_W follow them. A 60 s hover in 6 m/s sweeps 360 m of air (g ~ 0.5)."""
    for sigma in (0.0, 1.0):
        out = _fly(sigma, seed=4)
        e = out[-1]
        assert e.converged and math.isfinite(e.mean_eps_m_s)
        assert e.mean_eps_m_s <= e.eps_m_s + 1e-12
    gusty = _fly(1.0, seed=4)
    assert 0.6 < np.median([e.mean_eps_m_s / e.eps_m_s for e in gusty[120:]]) < 0.8
    assert math.isnan(_fly(0.0, seconds=6)[-1].mean_eps_m_s)   # no window mean: none


def test_the_window_mean_keeps_a_systematic_error_unaveraged():
    """A systematic error (the sources disagreeing: the widening rule's variance) is not averaged by the
    window: it stays whole in mean_eps_m_s, only the filter's random-walk part shrinks."""
    out = _fly(1.0, seed=4)
    est = WindEstimator(EstimatorParams())
    rng = np.random.default_rng(4)
    for k in range(1, 241):
        est.position(float(k), 0.0, 0.0, 30.0, sysid=1)
        if k % 2 == 0:
            n, e = TRUE_N + rng.standard_normal(), TRUE_E + rng.standard_normal()
            est.wind(float(k), math.degrees(math.atan2(-e, -n)) % 360.0, math.hypot(n, e), sysid=1)
    base = est.estimate(240.0)
    assert base.mean_eps_m_s == pytest.approx(out[-1].mean_eps_m_s)      # the same flight: deterministic
    est._disagreement_var = lambda: 1.5 ** 2                              # as if the reports disagreed
    wide = est.estimate(240.0)
    assert wide.mean_eps_m_s >= math.sqrt(est._chi2_out) * 1.5
    assert wide.mean_eps_m_s ** 2 == pytest.approx(base.mean_eps_m_s ** 2 + est._chi2_out * 1.5 ** 2, rel=1e-9)


def _climb_then_cruise(band_m: float, until_s: int, settle_s: float = 0.0) -> WindEstimator:
    """A climb from 5 to 30 m over 60 s in 3 m/s (6 m/s from 25 m up), then cruise at 30 m, 10 m/s east."""
    from dataclasses import replace

    p = EstimatorParams()
    est = WindEstimator(replace(p, filter=replace(p.filter, variability_alt_band_m=band_m,
                                                  variability_settle_s=settle_s)))
    for k in range(1, until_s + 1):
        t = float(k)
        alt = 5.0 + 25.0 * k / 60.0 if k <= 60 else 30.0
        est.position(t, 0.0, 10.0, alt, sysid=1)
        if k % 2 == 0:
            est.wind(t, 270.0, 3.0 if alt < 25.0 else 6.0, sysid=1)     # from the west: toward east
    return est


def test_the_window_mean_is_of_the_current_height_and_knows_where_it_was_measured():
    """Samples taken more than [filter] variability_alt_band_m below (a climb after a launch, in the weaker
    wind near the ground) are not part of the window mean; the mean's offset from the UAV is the centroid of
    the window's track, dead-reckoned from the ground velocity."""
    band = EstimatorParams().filter.variability_alt_band_m
    assert band == 5.0
    e = _climb_then_cruise(band, 75).estimate(75.0)
    mixed = _climb_then_cruise(1000.0, 75).estimate(75.0)          # a 1 km band: the climb mixed in
    assert e.mean_east_m_s > 5.2 and mixed.mean_east_m_s < e.mean_east_m_s - 1.0   # (the filter lags the step)
    cruise = _climb_then_cruise(band, 150).estimate(150.0)
    assert cruise.mean_east_m_s == pytest.approx(6.0, abs=0.1)
    # the window: the last 60 s flown at 10 m/s east, its centroid ~30 s = ~300 m behind
    assert cruise.mean_offset_m == pytest.approx(300.0, rel=0.05)


def test_the_window_mean_waits_out_the_climbs_transient():
    """[filter] variability_settle_s: samples taken within this of the climb into the height band (the last
    sample outside it) are left out: the filter still lags the climb's wind change there. The launch's
    window mean is then closer to the wind at height, and its span starts that much later."""
    band = EstimatorParams().filter.variability_alt_band_m
    at = 70.0
    raw = _climb_then_cruise(band, int(at)).estimate(at)
    settled = _climb_then_cruise(band, int(at), settle_s=10.0).estimate(at)
    assert math.isfinite(settled.mean_east_m_s)
    assert abs(settled.mean_east_m_s - 6.0) < 0.5 * abs(raw.mean_east_m_s - 6.0)
    # the last sample below the band is at t = 47 s (alt 24.6 m): the settled window starts at 57 s or later
    assert raw.mean_offset_m > settled.mean_offset_m
    assert _climb_then_cruise(band, 150, settle_s=10.0).estimate(150.0).mean_east_m_s == pytest.approx(
        _climb_then_cruise(band, 150).estimate(150.0).mean_east_m_s, abs=1e-12)   # a cruise window: no change
