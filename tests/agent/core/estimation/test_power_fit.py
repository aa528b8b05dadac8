"""The power-model fit (agent.core.estimation.power_fit) and ``ewr calibrate --power`` on recorded tlogs.

- synthetic legs drawn from the blended model with known scales (seeded) give those scales back, and the
  fit error is the noise put in;
- on the recorded ArduCopter SITL delivery the fit's section, applied back to the legs, has the error it
  reports; the preflight's power-model check WARNs without a calibration and BLOCKs with one that the
  configured model is far from."""

from __future__ import annotations

import dataclasses
import math
import sys

import numpy as np
import pytest

from agent.core.errors import InputError
from agent.core.estimation.power_fit import (PowerCalibration, PowerLeg, fit_linear_family, fit_power_legs,
                                             leg_model_energy_wh, planner_power_w)
from agent.core.params import ModelParams
from tests.paths import SHARED_DATA

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

SITL = SHARED_DATA / "ardupilot-sitl"
DELIVERY = SITL / "companion-delivery-wind5.tlog"


def _synthetic_legs(rng, s_h, s_c, params, n=12, noise=0.0):
    legs = []
    for i in range(n):
        t = np.arange(0.0, rng.uniform(30.0, 200.0), 0.5)
        v0 = rng.uniform(0.0, 13.0)
        v = np.clip(v0 + 0.5 * rng.standard_normal(t.size), 0.0, None)
        m = params.uav.body_mass_kg + rng.choice([0.0, 0.5])
        p = planner_power_w(v, m, s_h, s_c, params)
        e = float(np.sum(0.5 * (p[1:] + p[:-1]) * np.diff(t))) / 3600.0
        legs.append(PowerLeg(t, v, m, e * (1.0 + noise * rng.standard_normal()), f"syn{i}"))
    return legs


def test_fit_recovers_known_hover_and_cruise_scales():
    params = ModelParams()
    rng = np.random.default_rng(20)
    fit = fit_power_legs(_synthetic_legs(rng, 1.9, 2.3, params), params)
    assert fit.hover_identified
    assert fit.scale_hover == pytest.approx(1.9, rel=1e-6) and fit.scale_cruise == pytest.approx(2.3, rel=1e-6)
    assert fit.fit_rel_error < 1e-9
    # with 2 % noise on the measured energy: the scales within a few %, the fit error near 2 %
    fit = fit_power_legs(_synthetic_legs(np.random.default_rng(21), 1.9, 2.3, params, n=40, noise=0.02), params)
    assert fit.scale_hover == pytest.approx(1.9, rel=0.05) and fit.scale_cruise == pytest.approx(2.3, rel=0.05)
    assert 0.01 < fit.fit_rel_error < 0.03


def test_fit_without_hover_legs_fits_one_scale_and_too_few_legs_is_an_error():
    params = ModelParams()
    rng = np.random.default_rng(22)
    legs = []
    for i in range(5):                            # every leg at V_A: hover and cruise cannot be told apart
        t = np.arange(0.0, 60.0, 1.0)
        v = np.full(t.size, params.uav.airspeed_m_s)
        p = planner_power_w(v, 1.5, 2.0, 2.0, params)
        legs.append(PowerLeg(t, v, 1.5, float(np.sum(0.5 * (p[1:] + p[:-1]))) / 3600 * (1 + 0.01 * rng.standard_normal())))
    fit = fit_power_legs(legs, params)
    assert not fit.hover_identified and fit.scale_hover == fit.scale_cruise == pytest.approx(2.0, rel=0.02)
    with pytest.raises(InputError, match="2 legs"):
        fit_power_legs(legs[:2], params)


def test_linear_family_held_out_error_is_not_the_training_error():
    rng = np.random.default_rng(23)
    x = np.column_stack([np.ones(60), rng.uniform(0, 1, 60)])
    e = x @ np.array([10.0, 5.0]) * (1 + 0.03 * rng.standard_normal(60))
    f = fit_linear_family(x, e, ("c", "x"), seed=1)
    assert f.train + f.test == 60 and f.test == 18
    assert f.coef[0] == pytest.approx(10.0, rel=0.05) and f.coef[1] == pytest.approx(5.0, rel=0.15)
    assert f.test_median_rel < 0.05 < f.baseline_median_rel


@pytest.mark.skipif(not DELIVERY.is_file(), reason=f"recorded ArduCopter SITL delivery not found at {DELIVERY} "
                                                   "(../shared/data, EWR_SHARED_DATA)")
def test_calibrate_power_on_the_recorded_arducopter_delivery(tmp_path, capsys):
    from agent.cli.calibrate import main as calibrate_main
    from agent.cli.calibrate_power import tlog_legs
    from agent.runtime.preflight import BLOCK, OK, WARN, power_model_check

    out = tmp_path / "power.toml"
    assert calibrate_main(["--power", f"{DELIVERY}@90:5", "--out", str(out)]) == 0
    text = out.read_text()
    doc = tomllib.loads(text)
    cal = PowerCalibration(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in doc["power_calibration"].items()})
    assert cal.legs == 6
    assert doc["uav"]["cruise_power_w"] == cal.cruise_power_w
    # SITL's `+` copter draws ~360-390 W in cruise: about twice the paper's P_0 = 180 W
    assert 300.0 < cal.cruise_power_w < 500.0
    # the section applied back to the legs has the error it reports
    params = ModelParams()
    legs, _ = tlog_legs(DELIVERY, (-5.0 * math.cos(math.radians(90)), -5.0 * math.sin(math.radians(90))),
                        mass_kg=params.uav.body_mass_kg)
    fit = fit_power_legs([lg.leg for lg in legs], params)
    from agent.core.energy import liu_power_w

    s_h = cal.hover_power_w / liu_power_w(0.0, params.uav.body_mass_kg, params.power)
    s_c = cal.cruise_power_w / liu_power_w(params.uav.airspeed_m_s, params.uav.body_mass_kg, params.power)
    back = dataclasses.replace(fit, scale_hover=s_h, scale_cruise=s_c)
    rel = [leg_model_energy_wh(lg.leg, back, params) / lg.leg.energy_wh - 1.0 for lg in legs]
    assert float(np.std(rel, ddof=1)) == pytest.approx(cal.fit_rel_error, abs=2e-3)   # rounding of the written W
    assert cal.fit_rel_error < 0.03
    # preflight: no calibration -> WARN; the paper's 180 W against this calibration -> BLOCK; calibrated -> OK
    assert power_model_check(params, None).level == WARN
    chk = power_model_check(params, cal)
    assert chk.level == BLOCK and "off" in chk.detail
    tuned = dataclasses.replace(params, uav=dataclasses.replace(params.uav, cruise_power_w=cal.cruise_power_w,
                                                                hover_power_w=cal.hover_power_w))
    assert cal.autopilot == "ardupilot"
    assert power_model_check(tuned, cal, "ardupilot").level == OK
    assert power_model_check(tuned, cal, "px4").level == WARN            # fitted on another autopilot


def test_power_calibration_section_in_the_uav_config(tmp_path):
    from agent.adapters.toml_config import load_model_params, load_power_calibration
    from agent.core.errors import ConfigError

    cfg = tmp_path / "uav.toml"
    cfg.write_text("[power_calibration]\nairframe = \"x\"\nlegs = 4\ncruise_power_w = 380.0\nhover_power_w = 350.0\n"
                   "fit_rel_error = 0.01\nmargin_rel = 0.05\n")
    load_model_params(cfg)                       # the section is known to the model's loader
    cal = load_power_calibration(cfg)
    assert cal.cruise_power_w == 380.0 and cal.legs == 4
    assert load_power_calibration(_plain(tmp_path)) is None
    cfg.write_text("[power_calibration]\nlegs = 4\ncruise_power_w = -1.0\nhover_power_w = 350.0\n")
    with pytest.raises(ConfigError, match=r"\[power_calibration\].*cruise_power_w"):
        load_power_calibration(cfg)


def _plain(tmp_path):
    p = tmp_path / "plain.toml"
    p.write_text("[uav]\ncruise_power_w = 180.0\n")
    return p
