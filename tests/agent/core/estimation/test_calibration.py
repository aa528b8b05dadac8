"""Drag calibration: recovers a known model from synthetic steady flight, refuses what a flight cannot tell,
and fits the real ArduCopter SITL airframe from its tlogs (``ewr calibrate``)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.adapters.toml_config import load_sections
from agent.core.errors import InputError
from agent.core.estimation.calibration import DragSamples, fit_drag
from agent.core.estimation.params import SECTIONS
from tests.paths import SHARED_DATA

SITL = SHARED_DATA / "ardupilot-sitl"
needs_sitl = pytest.mark.skipif(not (SITL / "companion-delivery-wind5.tlog").exists(),
                                reason=f"recorded ArduCopter tlogs not found in {SITL}")


def synthetic(headings_deg, speeds, wind=(1.0, -4.0), m=0.25, c=0.03, noise=0.1, n=150, seed=0) -> DragSamples:
    """Steady legs: ground velocity per (heading, speed), drag acceleration of the model plus white noise."""
    rng = np.random.default_rng(seed)
    v = []
    for h in headings_deg:
        for s in speeds:
            v.append(np.tile([s * math.cos(math.radians(h)), s * math.sin(math.radians(h))], (n, 1)))
    v = np.concatenate(v)
    x = v - np.asarray(wind)
    sp = np.hypot(x[:, 0], x[:, 1])
    d = (m + c * sp)[:, None] * x + rng.normal(0.0, noise, x.shape)
    return DragSamples(np.arange(len(v)) * 0.1, v[:, 0], v[:, 1], d[:, 0], d[:, 1], len(v))


def test_recovers_a_known_model_with_given_and_fitted_wind():
    s = synthetic((0, 90, 180, 270), (4.0, 8.0, 11.0))
    given = fit_drag(s, (1.0, -4.0))
    assert given.mcoef_per_s == pytest.approx(0.25, abs=0.01) and given.quad_per_m == pytest.approx(0.03, abs=0.002)
    assert given.bcoef_kg_m2 == pytest.approx(1.225 / (2 * given.quad_per_m))
    assert given.residual_rms_m_s2 == pytest.approx(0.1, rel=0.1) and not given.wind_fitted
    fitted = fit_drag(s, None)
    assert fitted.wind_fitted and math.hypot(fitted.wind_n_m_s - 1.0, fitted.wind_e_m_s + 4.0) < 0.2
    assert fitted.drag_m_s2(10.0) == pytest.approx(0.25 * 10 + 0.03 * 100, rel=0.03)
    lin = fit_drag(s, (1.0, -4.0), quadratic=False)
    assert lin.bcoef_kg_m2 == 0.0 and lin.residual_rms_m_s2 > given.residual_rms_m_s2     # the wrong model fits worse
    # the systematic-error estimate sees a model that is wrong by 20 % at one speed
    bad = synthetic((0, 90, 180, 270), (4.0, 8.0, 11.0), noise=0.02)
    k = np.hypot(bad.vn_m_s, bad.ve_m_s) > 10.0
    skew = DragSamples(bad.t_s, bad.vn_m_s, bad.ve_m_s, np.where(k, 1.2, 1.0) * bad.dn_m_s2,
                       np.where(k, 1.2, 1.0) * bad.de_m_s2, bad.candidates)
    assert fit_drag(skew, (1.0, -4.0)).coef_rel_sigma > fit_drag(bad, (1.0, -4.0)).coef_rel_sigma


def test_refuses_what_the_flight_cannot_tell():
    one_leg = synthetic((0,), (10.0,))
    with pytest.raises(InputError, match="distinct ground velocities"):
        fit_drag(one_leg, None)                       # wind and drag are confounded on one heading
    with pytest.raises(InputError, match="quasi-steady samples in flight"):
        fit_drag(synthetic((0,), (10.0,), n=5), (0.0, 0.0))
    with pytest.raises(InputError, match="not finite"):
        fit_drag(synthetic((0, 90), (5.0, 10.0)), (math.nan, 0.0))


def test_the_snippet_is_a_valid_estimator_config(tmp_path):
    fit = fit_drag(synthetic((0, 90, 180, 270), (4.0, 8.0, 11.0)), (1.0, -4.0))
    f = tmp_path / "estimator.toml"
    f.write_text(fit.toml_section('my "quad" C:\\logs'))
    drag = load_sections(f, SECTIONS)["drag"]
    assert drag.enabled and "quad" in drag.airframe
    assert drag.mcoef_per_s == pytest.approx(fit.mcoef_per_s, abs=1e-4)
    assert drag.bcoef_kg_m2 == pytest.approx(fit.bcoef_kg_m2, abs=1e-3)
    assert drag.coef_rel_sigma == pytest.approx(fit.coef_rel_sigma, abs=1e-3) and drag.coef_rel_sigma >= 0.05


@needs_sitl
@pytest.mark.parametrize("name, from_deg, speed", [("companion-delivery-wind5.tlog", 90.0, 5.0),
                                                   ("companion-turbulent-wind8.tlog", 45.0, 8.0)])
def test_arducopter_sitl_airframe_from_its_tlogs(name, from_deg, speed):
    from agent.cli.calibrate import calibrate

    given = calibrate(SITL / name, wind_from_deg=from_deg, wind_speed_m_s=speed)
    # ArduPilot's own drag parameters of these runs: EK3_DRAG_MCOEF 0.209, EK3_DRAG_BCOEF 17.2 kg/m^2:
    # 0.209 * 10 + 1.225 / 34.4 * 100 = 5.65 m/s^2 at 10 m/s; sim_bridge's 0.144 would say 1.44
    assert 4.5 <= given.drag_m_s2(10.0) <= 6.0 and 1.5 <= given.drag_m_s2(5.0) <= 2.4
    assert given.residual_rms_m_s2 < 0.4 and given.samples > 2000
    fitted = calibrate(SITL / name)                                    # the wind fitted with the coefficients
    th = math.radians(from_deg)
    assert math.hypot(fitted.wind_n_m_s + speed * math.cos(th), fitted.wind_e_m_s + speed * math.sin(th)) < 0.5
    assert abs(fitted.drag_m_s2(10.0) - given.drag_m_s2(10.0)) < 0.5


@needs_sitl
def test_cli_writes_the_section_and_errors_are_one_line(tmp_path, capsys):
    from agent.cli import main as ewr

    out = tmp_path / "drag.toml"
    rc = ewr.main(["calibrate", str(SITL / "companion-delivery-wind5.tlog"), "--wind-from-deg", "90",
                   "--wind-speed-m-s", "5", "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0 and "residual" in text and "mcoef_per_s" in text
    assert load_sections(out, SECTIONS)["drag"].enabled
    # one heading and no known wind: the flight cannot tell wind from drag
    rc = ewr.main(["calibrate", str(SITL / "companion-reboot-midflight.tlog")])
    err = capsys.readouterr().err
    assert rc == 2 and "companion-reboot-midflight.tlog" in err and "--wind-from-deg" in err
    rc = ewr.main(["calibrate", str(tmp_path / "missing.tlog")])
    assert rc == 2 and "tlog not found" in capsys.readouterr().err


@needs_sitl
def test_autopilot_wind_reference_and_argument_errors():
    from agent.cli.calibrate import calibrate

    ref = calibrate(SITL / "companion-delivery-wind5.tlog", wind_reference="autopilot")
    assert not ref.wind_fitted and 4.3 <= ref.drag_m_s2(10.0) <= 6.0      # ArduCopter's own WIND as the truth
    assert math.hypot(ref.wind_n_m_s, ref.wind_e_m_s + 5.0) < 1.0           # its mean over the samples
    with pytest.raises(InputError, match="give both"):
        calibrate(SITL / "companion-delivery-wind5.tlog", wind_from_deg=90.0)
    with pytest.raises(InputError, match="exclude each other"):
        calibrate(SITL / "companion-delivery-wind5.tlog", wind_from_deg=90.0, wind_speed_m_s=5.0,
                  wind_reference="autopilot")
    with pytest.raises(InputError, match="is not a wind"):
        calibrate(SITL / "companion-delivery-wind5.tlog", wind_from_deg=90.0, wind_speed_m_s=-1.0)
    with pytest.raises(InputError, match="no flight found"):
        calibrate(SITL / "mavproxy-gcs-session.tlog")              # no telemetry streamed in that session
    with pytest.raises(InputError, match=r"2 quasi-steady samples in flight \(of 2 airborne\), need at least 50"):
        calibrate(SITL / "companion-refusals.tlog", min_alt_m=500.0)   # DO_SET_HOME to 0 AMSL: +584 m "up"
