"""Vehicle truth physics: calibrated power, payload, head/cross wind, battery sag and cutoff, SOC estimate,
crash, takeoff and landing, attitude consistent with drag, determinism."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from agent.core.energy import power_terms
from agent.core.params import ModelParams
from sim_bridge.params import PackModelParams, SocEstimateParams, VehicleParams, WindFieldParams
from sim_bridge.vehicle.physics import (G, Battery, Command, VehicleTruth, air_velocity_from_attitude, drag_specific_force,
                                vehicle_from_config)
from sim_bridge.params import SimConfig
from sim_bridge.wind.field import TrueWindField
from sim_bridge.wind.series import WindSeries

DT = 0.1


def cruising(payload_kg=0.0, **kw) -> VehicleTruth:
    return VehicleTruth(np.random.default_rng(0), payload_kg=payload_kg, start_alt_m=30.0, **kw)


def fly(v: VehicleTruth, cmd: Command, wind, seconds: float):
    return [v.step(cmd, wind, DT) for _ in range(int(round(seconds / DT)))]


NORTH = Command(target_ne_m=(50_000.0, 0.0), target_alt_m=30.0)


# ---- power ------------------------------------------------------------------------------------------
def test_unloaded_still_air_cruise_is_the_calibrated_180_w():
    v = cruising()
    s = fly(v, NORTH, (0.0, 0.0), 60.0)[-1]
    assert s.airspeed_m_s == pytest.approx(12.0, abs=1e-6)
    assert abs(s.power_w - 180.0) <= 0.10 * 180.0
    assert s.power_w == pytest.approx(180.0, abs=1e-6)            # same calibration as power_terms
    assert v.power_w(12.0) == pytest.approx(power_terms(ModelParams(), 0.0).p_nominal_w)


def test_payload_raises_power_like_the_planners_p_load():
    s0 = fly(cruising(0.0), NORTH, (0.0, 0.0), 30.0)[-1]
    s1 = fly(cruising(0.5), NORTH, (0.0, 0.0), 30.0)[-1]
    assert s1.power_w > s0.power_w + 30.0
    assert s1.power_w == pytest.approx(power_terms(ModelParams(), 0.5).p_nominal_w, rel=1e-9)
    assert s1.mass_kg == 2.0


def test_climb_costs_m_g_v_over_efficiency():
    v = VehicleTruth(np.random.default_rng(0))
    states = fly(v, Command(target_alt_m=60.0), (0.0, 0.0), 15.0)
    s = states[-1]
    assert s.vu_m_s == pytest.approx(2.5, abs=1e-3)
    assert s.power_w - v.power_w(0.0) == pytest.approx(1.5 * G * 2.5 / 0.7, rel=1e-3)


def headwind_run(wind):
    v = cruising()
    states = fly(v, NORTH, wind, 600.0)
    a = next(s for s in states if s.n_m > 500.0)
    b = next(s for s in states if s.n_m > 2500.0)
    gs = (b.n_m - a.n_m) / (b.t_s - a.t_s)
    wh_per_km = (b.energy_used_wh - a.energy_used_wh) / ((b.n_m - a.n_m) / 1000.0)
    return gs, wh_per_km


def test_headwind_slows_ground_speed_and_costs_energy_per_km():
    gs0, e0 = headwind_run((0.0, 0.0))
    gs1, e1 = headwind_run((-6.0, 0.0))                              # blowing toward the south
    assert gs0 == pytest.approx(12.0, abs=0.05)
    assert gs1 == pytest.approx(6.0, abs=0.05)
    assert e0 == pytest.approx(180.0 / 12.0 * 1000.0 / 3600.0, rel=0.01)
    assert e1 > 1.9 * e0


def test_crosswind_crab_holds_the_track_at_airspeed():
    v = cruising()
    states = fly(v, NORTH, (0.0, 6.0), 120.0)                        # from 270: toward east
    s = states[-1]
    assert s.vn_m_s == pytest.approx(math.sqrt(144.0 - 36.0), abs=0.02)
    assert abs(s.e_m) < 0.5 and abs(s.ve_m_s) < 0.02                 # no drift
    assert s.airspeed_m_s == pytest.approx(12.0, abs=0.02)
    assert math.degrees(s.yaw_rad) == pytest.approx(-30.0, abs=0.2)  # nose into the wind


def test_wind_stronger_than_airspeed_still_tries():
    s = fly(cruising(), NORTH, (-15.0, 0.0), 60.0)[-1]
    assert s.vn_m_s == pytest.approx(-3.0, abs=0.05) and not s.crashed
    s = fly(cruising(), NORTH, (0.0, 14.0), 60.0)[-1]               # crosswind > V_A: drifts, keeps headway
    assert s.vn_m_s > 0.25 * 12.0 and s.ve_m_s > 0.0


# ---- attitude ---------------------------------------------------------------------------------------
def test_attitude_is_drag_at_the_air_velocity_and_invertible():
    vp = VehicleParams()
    s = fly(cruising(), NORTH, (0.0, 0.0), 60.0)[-1]
    assert math.tan(s.tilt_rad) == pytest.approx(vp.drag_mcoef_per_s * 12.0 / G, rel=1e-6)
    assert math.degrees(s.pitch_rad) == pytest.approx(-10.0, abs=0.05) and abs(s.roll_rad) < 1e-9
    air = air_velocity_from_attitude(s.roll_rad, s.pitch_rad, s.yaw_rad, (0.0, 0.0), vp)
    np.testing.assert_allclose(air, [s.air_n_m_s, s.air_e_m_s], atol=1e-6)
    # in turbulence: exact given the ground acceleration (drag acts on the air velocity at the step start)
    t = np.arange(3) * 3600.0
    ws = WindSeries("T", "t", t, np.full(3, 10.0), np.full(3, 300.0), np.full(3, np.nan), np.zeros(3, bool))
    turb = TrueWindField(ws, WindFieldParams(), rng=np.random.default_rng(1)).turbulence(np.random.default_rng(2))
    v = cruising()
    s = v.state
    errs = []
    for _ in range(600):
        w = turb.sample_neu(s.n_m, s.e_m, s.alt_m, s.t_s + DT, s.airspeed_m_s, DT)
        s = v.step(NORTH, w, DT)
        rec = air_velocity_from_attitude(s.roll_rad, s.pitch_rad, s.yaw_rad, (s.an_m_s2, s.ae_m_s2), vp)
        errs.append(rec - [s.air_n_m_s - s.an_m_s2 * DT, s.air_e_m_s - s.ae_m_s2 * DT])
    assert np.max(np.abs(errs)) < 1e-6


def test_quadratic_drag_inversion():
    vp = VehicleParams(drag_bcoef_kg_m2=40.0)
    v = VehicleTruth(np.random.default_rng(0), vehicle=vp, start_alt_m=30.0)
    s = fly(v, NORTH, (2.0, -3.0), 60.0)[-1]
    assert math.tan(s.tilt_rad) * G == pytest.approx(drag_specific_force(s.airspeed_m_s, vp), rel=1e-4)
    air = air_velocity_from_attitude(s.roll_rad, s.pitch_rad, s.yaw_rad, (0.0, 0.0), vp)
    np.testing.assert_allclose(air, [s.air_n_m_s, s.air_e_m_s], atol=1e-3)


# ---- battery ----------------------------------------------------------------------------------------
def test_voltage_sags_with_current():
    b = Battery(PackModelParams())
    ocv = b.ocv_v(1.0)
    v_lo, i_lo, _ = b.terminal(100.0)
    v_hi, i_hi, _ = b.terminal(600.0)
    assert ocv == pytest.approx(16.8)
    assert i_hi > i_lo and v_hi < v_lo < ocv
    assert ocv - v_lo == pytest.approx(i_lo * 0.025, rel=1e-9)      # fresh pack: V = OCV - I R0
    assert v_hi * i_hi == pytest.approx(600.0, rel=1e-12)            # I solves P = V I
    s = fly(cruising(0.5), NORTH, (0.0, 0.0), 120.0)[-1]             # in flight the RC branch adds sag
    assert s.voltage_v < Battery().ocv_v(s.soc) - s.current_a * 0.025


def test_usable_energy_shrinks_at_high_current():
    def delivered(power_w):
        b = Battery(PackModelParams())
        e = 0.0
        while True:
            v, i, ok = b.step(power_w, 1.0)
            if not ok or v < b.cutoff_v or b.soc <= 0.0:
                return e
            e += v * i / 3600.0
    lo, hi = delivered(150.0), delivered(700.0)
    assert lo < 100.0 and hi < lo - 2.0
    assert Battery().energy_remaining_wh(1.0) == pytest.approx(100.0, rel=1e-9)   # E_max is the OCV integral


def test_inlined_battery_update_equals_battery_step():
    v = cruising(0.5)
    ref = Battery(PackModelParams())
    for s in fly(v, NORTH, (3.0, -2.0), 300.0):
        volt, cur, _ = ref.step(s.power_w, DT)
        assert s.voltage_v == pytest.approx(volt, rel=1e-12) and s.current_a == pytest.approx(cur, rel=1e-12)
    assert v.battery.soc == pytest.approx(ref.soc, rel=1e-12)
    assert s.energy_remaining_wh == pytest.approx(ref.energy_remaining_wh(), rel=1e-9)


@pytest.mark.parametrize("gain", [0.012, 0.2])
def test_soc_estimate_error_stays_within_its_bound(gain):
    sp = SocEstimateParams(current_gain_error_max_frac=gain, soc_error_frac=0.02)
    errs = []
    for seed in range(4):
        v = VehicleTruth(np.random.default_rng(seed), soc_estimate=sp, start_alt_m=30.0, payload_kg=0.5)
        errs += [s.soc_est - s.soc for s in fly(v, NORTH, (0.0, 0.0), 900.0)]
    errs = np.abs(errs)
    assert errs.max() <= 0.02 + 1e-12
    assert errs.max() > 1e-4                                         # it does differ from the truth
    if gain > 0.1:
        assert errs.max() == pytest.approx(0.02)                     # the clip is active


def test_crash_when_energy_runs_out():
    v = VehicleTruth(np.random.default_rng(0), battery=PackModelParams(initial_soc=0.03), start_alt_m=30.0,
                     payload_kg=0.5)
    states = fly(v, NORTH, (0.0, 0.0), 600.0)
    crash = next(s for s in states if s.crashed)
    assert crash.crash_reason in ("voltage_cutoff", "battery_exhausted")
    assert crash.t_s < 300.0 and not crash.airborne
    last = states[-1]
    assert last.crashed and last.n_m == crash.n_m and last.power_w == 0.0


def test_heavy_load_browns_out_at_the_cutoff_voltage():
    v = VehicleTruth(np.random.default_rng(0), battery=PackModelParams(r0_ohm=0.4, initial_soc=0.5), start_alt_m=30.0,
                     payload_kg=0.5)
    s = fly(v, NORTH, (0.0, 0.0), 30.0)[-1]
    assert s.crashed and s.crash_reason in ("voltage_cutoff", "power_unavailable") and s.soc > 0.4


# ---- takeoff, landing, hold --------------------------------------------------------------------------
def test_takeoff_goto_land():
    v = VehicleTruth(np.random.default_rng(0))
    s = fly(v, None, (0.0, 0.0), 2.0)[-1]
    assert not s.airborne and s.power_w == 0.0
    states = fly(v, Command(target_ne_m=(300.0, 0.0), target_alt_m=30.0), (2.0, 1.0), 80.0)
    assert max(s.vu_m_s for s in states) <= 2.5 + 1e-9
    assert next(s for s in states if s.alt_m > 0.0).armed
    assert all(abs(s.n_m) < 0.5 for s in states if s.alt_m < 2.0)   # vertical until nav_min_alt (wind nudges)
    s = states[-1]
    assert s.arrived and s.dist_to_target_m < 2.0 and abs(s.alt_m - 30.0) < 1.0
    hold = fly(v, None, (2.0, 1.0), 20.0)[-1]
    assert math.hypot(hold.n_m - s.n_m, hold.e_m - s.e_m) < 1.0 and hold.arrived
    landed = fly(v, Command(land=True), (2.0, 1.0), 60.0)[-1]
    assert landed.alt_m == 0.0 and not landed.airborne and not landed.armed and landed.arrived
    assert not landed.crashed


# ---- determinism ------------------------------------------------------------------------------------
def run_pipeline(turb_seed):
    cfg = SimConfig()
    t = np.arange(4) * 3600.0
    ws = WindSeries("T", "t", t, np.array([6.0, 9.0, 12.0, 8.0]), np.array([250.0, 260.0, 280.0, 300.0]),
                    np.full(4, np.nan), np.zeros(4, bool))
    field = TrueWindField(ws, cfg.wind_field, rng=np.random.default_rng(5))
    turb = field.turbulence(np.random.default_rng(turb_seed))
    v = vehicle_from_config(cfg, np.random.default_rng(6), start_alt_m=30.0)
    s = v.state
    out = []
    cmd = Command(target_ne_m=(2000.0, 1000.0), target_alt_m=40.0)
    for _ in range(2000):
        w = turb.sample_neu(s.n_m, s.e_m, s.alt_m, s.t_s + DT, s.airspeed_m_s, DT)
        s = v.step(cmd, w, DT)
        out.append(s)
    return out


def test_same_seed_same_trajectory_different_seed_different():
    a, b, c = run_pipeline(1), run_pipeline(1), run_pipeline(2)
    assert a == b
    pa = np.array([(s.n_m, s.e_m) for s in a])
    pc = np.array([(s.n_m, s.e_m) for s in c])
    assert np.max(np.abs(pa - pc)) > 0.1
    assert not np.allclose([s.power_w for s in a], [s.power_w for s in c])


def test_bad_inputs():
    v = cruising()
    with pytest.raises(ValueError):
        v.step(NORTH, (0.0, 0.0), 0.0)
    with pytest.raises(ValueError):
        v.set_payload_kg(-1.0)
    assert not v.disarm()                                            # airborne
    cfg = dataclasses.replace(SimConfig(), vehicle=VehicleParams(airspeed_m_s=10.0))
    assert vehicle_from_config(cfg, np.random.default_rng(0)).vp.airspeed_m_s == 10.0


def test_state_snapshot_has_every_field():
    from sim_bridge.vehicle.physics import VehicleState

    for s in (cruising().state, fly(cruising(), NORTH, (1.0, 2.0, 0.5), 1.0)[-1],
              fly(VehicleTruth(np.random.default_rng(0)), None, (1.0, 2.0), 1.0)[-1]):
        assert isinstance(s, VehicleState) and len(s) == len(VehicleState._fields)
        assert VehicleState(*s) == s
