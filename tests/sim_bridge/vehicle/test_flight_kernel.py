"""The compiled fly loop equals the Python one, float for float: every state of seeded flights, the objects'
state after them, and a campaign mission's result."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from sim_bridge.params import (DiscreteGustParams, ReplayParams, SpatialParams, TurbulenceParams, WindFieldParams,
                               WindProfileParams)
from sim_bridge.vehicle import flight_kernel as fk
from sim_bridge.vehicle.physics import Command, VehicleTruth
from sim_bridge.wind.field import TrueWindField
from sim_bridge.wind.series import WindSeries


def _series(seed: int, rows: int = 20, step_s: float = 600.0) -> WindSeries:
    rng = np.random.default_rng(seed)
    sp = rng.uniform(2.0, 12.0, rows)
    gust = np.where(rng.random(rows) < 0.5, sp + rng.uniform(0.0, 6.0, rows), np.nan)   # log gusts in half the rows
    return WindSeries("TEST", f"seeded {seed}", np.arange(rows) * step_s, sp, rng.uniform(0.0, 360.0, rows), gust,
                      np.zeros(rows, dtype=bool))


# (field parameters, physics step): the campaign's defaults, 10 Hz (the series branch of the lateral filters at
# low airspeed), turbulence off, no vertical component / no log gusts / no spatial structure, a log replayed
# past its end (held, wrapped), discrete gusts also where the log has one
CASES = {
    "default": (WindFieldParams(), 0.5),
    "10hz": (WindFieldParams(), 0.1),
    "no_turbulence": (WindFieldParams(turbulence=TurbulenceParams(enabled=False)), 0.5),
    "flat": (WindFieldParams(turbulence=TurbulenceParams(vertical=False, use_log_gusts=False),
                             spatial=SpatialParams(enabled=False),
                             gusts=DiscreteGustParams(rate_per_min=6.0, only_without_log_gust=False)), 0.5),
    "past_end": (WindFieldParams(replay=ReplayParams(speedup=20.0)), 0.5),
    "wrap": (WindFieldParams(replay=ReplayParams(speedup=20.0, wrap=True), spatial=SpatialParams(vortex=False)), 1.0),
}


def _mission(fly, params: WindFieldParams, dt: float, seed: int):
    """Takeoff, out, hover, back faster, land, wait on the ground, take off again, a leg too long for the
    battery (its crash, then commands to a crashed vehicle): every state, and the objects' state after each leg."""
    fld = TrueWindField(_series(seed), params, rng=np.random.default_rng(seed + 1))
    turb = fld.turbulence(np.random.default_rng(seed + 2))
    veh = VehicleTruth(np.random.default_rng(seed + 3), payload_kg=1.0)
    legs = [(Command(target_alt_m=30.0), (fk.UNTIL_ALT, 29.0, 0.0, 0.0), 120.0),
            (Command(target_ne_m=(800.0, -300.0), target_alt_m=30.0), (fk.UNTIL_NEAR, 800.0, -300.0, 25.0), 600.0),
            (Command(target_alt_m=30.0), "hold", 30.0),
            (Command(target_ne_m=(0.0, 0.0), target_alt_m=30.0, airspeed_m_s=15.0), (fk.UNTIL_NEAR, 0.0, 0.0, 25.0),
             900.0),
            (Command(land=True), (fk.UNTIL_LANDED, 0.0, 0.0, 0.0), 900.0),
            (Command(land=True), "hold", 10.0),
            (None, (fk.UNTIL_NONE, 0.0, 0.0, 0.0), 3.0),
            (Command(target_alt_m=20.0), (fk.UNTIL_ALT, 19.0, 0.0, 0.0), 120.0),
            (Command(target_ne_m=(30000.0, 30000.0), target_alt_m=30.0), (fk.UNTIL_NEAR, 3e4, 3e4, 25.0), 8000.0),
            (Command(target_alt_m=30.0), "hold", 5.0)]
    out: list = []
    for cmd, until, max_s in legs:
        t = veh.state.t_s
        if until == "hold":
            until = (fk.UNTIL_TIME, t + 0.5 * max_s, 0.0, 0.0)
        states = fly(veh, turb, cmd, dt, until, t + max_s)
        assert states[-1] is veh.state
        out += states
        b = veh.battery
        out.append(("objects", veh._t, veh._n, veh._e, veh._alt, veh._vn, veh._ve, veh._vu, veh._roll, veh._pitch,
                    veh._yaw, veh._wln, veh._wle, veh._airborne, veh._armed, veh._crashed, veh._crash_reason,
                    veh._mah, veh._est_j, veh._soc_est, veh._hold_ne, veh._hold_alt, b.soc, b.v_rc, b.voltage_v,
                    b.current_a, b.energy_used_wh, turb._xu, turb._xv1, turb._xv2, turb._xw1, turb._xw2, turb._j,
                    turb._rows, turb._next_gust_t, turb._gust, turb.sigma_uvw_m_s, turb.length_uvw_m,
                    turb.turb_uvw_m_s, fld._i, turb.rng.random()))
    return out


@pytest.mark.parametrize("case", sorted(CASES))
def test_compiled_flight_equals_the_python_loop(case):
    params, dt = CASES[case]
    for seed in (0, 7, 11):
        ref = _mission(fk.fly_python, params, dt, seed)
        got = _mission(fk.fly, params, dt, seed)
        assert len(got) == len(ref)
        for i, (a, b) in enumerate(zip(ref, got)):
            assert a == b, f"{case}, seed {seed}: item {i} differs"
            if not isinstance(a, tuple) or a[0] != "objects":
                assert all(type(x) is type(y) for x, y in zip(a, b)), f"{case}, seed {seed}: field types of {i}"
        states = [s for s in ref if s[0] != "objects"]
        assert any(s.crashed for s in states) or case == "no_turbulence"     # the long leg's crash was flown
        assert any(not s.airborne and not s.crashed for s in states)       # and the ground steps


def test_the_kernel_makes_the_campaign_flights_it_is_meant_for():
    """Guard of the equality above: the default flight does reach gusts, log gusts, block refills and a crash
    inside the kernel (not only on the Python path)."""
    params, dt = CASES["default"]
    ref = _mission(fk.fly_python, params, dt, 7)
    states = [s for s in ref if s[0] != "objects"]
    crash = [s.crash_reason for s in states if s.crashed]
    assert crash and crash[0] in fk.REASONS[1:]
    assert len(states) > 3 * 64


def test_log_law_profile_flies_the_python_loop():
    params = WindFieldParams(profile=WindProfileParams(law="log"))
    assert not fk.supported(TrueWindField(_series(1), params, rng=np.random.default_rng(0)))
    assert _mission(fk.fly, params, 0.5, 3) == _mission(fk.fly_python, params, 0.5, 3)


def test_stop_conditions_as_predicates():
    s = dataclasses.make_dataclass("S", ["t_s", "n_m", "e_m", "alt_m", "airborne"])(10.0, 3.0, 4.0, 29.5, False)
    assert fk.stop_of((fk.UNTIL_ALT, 29.0, 0.0, 0.0))(s)
    assert not fk.stop_of((fk.UNTIL_TIME, 10.5, 0.0, 0.0))(s)
    assert fk.stop_of((fk.UNTIL_NEAR, 0.0, 0.0, 25.0))(s) and not fk.stop_of((fk.UNTIL_NEAR, 0.0, 0.0, 24.9))(s)
    assert fk.stop_of((fk.UNTIL_LANDED, 0.0, 0.0, 0.0))(s)
    assert not fk.stop_of((fk.UNTIL_NONE, 0.0, 0.0, 0.0))(s)
    with pytest.raises(ValueError, match="kind 9"):
        fk.stop_of((9, 0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="dt_s"):
        fk.fly(VehicleTruth(np.random.default_rng(0)), TrueWindField(_series(1), rng=np.random.default_rng(0))
               .turbulence(np.random.default_rng(1)), None, 0.0, (fk.UNTIL_NONE, 0.0, 0.0, 0.0), 1.0)


def test_campaign_mission_is_the_same_compiled_or_not():
    """One campaign mission (EWR, 6 customers, a storm log, traced) flown with the compiled loops (physics and
    telemetry) and with the Python ones: the same result, field for field, the trajectory and every decision's
    trace too (the planning times aside)."""
    from agent.adapters.toml_config import load_model_params
    from agent.core.estimation.params import EstimatorParams
    from agent.core.scenario import generate_scenario
    from sim_bridge.experiments import fast_mission as fm
    from sim_bridge.params import load_sim_config
    from sim_bridge.wind.logs import read_wind_log
    from tests.paths import wind_log

    series = read_wind_log(wind_log("iem_asos_CLE_2010-10-23_28_storm.csv"))
    params, sim = load_model_params(None), load_sim_config(None)
    setup = fm.MissionSetup(generate_scenario(6, 1, seed=3), series, 7200.0, 1.0, 5, "ardupilot", 100.0)
    res = [dataclasses.asdict(fm.run_mission(setup, "EWR", params, sim, EstimatorParams(), compiled=c, trace=True))
           for c in (False, True)]
    for r in res:
        r.pop("planning_ms_mean")
        r.pop("planning_ms_max")
    assert res[0]["sim_steps"] > 500 and res[0]["decisions"] > 0 and len(res[0]["track"]) > 100
    assert res[0] == res[1]
    assert math.isfinite(res[0]["m_min_wh"])
