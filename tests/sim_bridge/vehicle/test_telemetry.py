"""Telemetry synthesis: WIND / WIND_COV semantics, rates and delays, geodesy, battery from the SOC
estimate, MAVLink field mapping (packed with pymavlink), attitude inversion within noise, determinism."""

from __future__ import annotations

import collections
import dataclasses
import math

import numpy as np
import pytest

from sim_bridge.params import TelemetryParams, VehicleParams
from sim_bridge.vehicle.telemetry import (Attitude, BatteryStatus, GeoOrigin, GlobalPositionInt, TelemetrySynth, VfrHud,
                                  Wind, WindCov, make_wind, make_wind_cov, wind_from_deg)
from sim_bridge.vehicle.physics import Command, VehicleTruth, air_velocity_from_attitude

DT = 0.1
NORTH = Command(target_ne_m=(50_000.0, 0.0), target_alt_m=30.0)
QUIET = TelemetryParams(wind_estimate_bias_max_m_s=0.0, wind_estimate_noise_m_s=0.0, wind_estimate_time_constant_s=0.0)


def flight(params: TelemetryParams, wind, seconds, seed=0, cmd=NORTH):
    v = VehicleTruth(np.random.default_rng(seed), start_alt_m=30.0)
    tel = TelemetrySynth(params, np.random.default_rng(seed + 100))
    out = []
    states = []
    for _ in range(int(round(seconds / DT))):
        s = v.step(cmd, wind, DT)
        states.append(s)
        out.append((s.t_s, tel.step(s)))
    return out, states, tel


def records(out, cls):
    return [r for _, rs in out for r in rs if isinstance(r, cls)]


# ---- wind semantics ---------------------------------------------------------------------------------
def test_wind_toward_east_is_from_270_and_wind_cov_y_positive():
    out, _, _ = flight(QUIET, (0.0, 5.0), 10.0)
    w = records(out, Wind)[-1]
    c = records(out, WindCov)[-1]
    assert w.direction_deg == pytest.approx(270.0, abs=1e-9)
    assert w.speed_m_s == pytest.approx(5.0) and w.speed_z_m_s == 0.0
    assert c.wind_y_m_s == pytest.approx(5.0) and c.wind_y_m_s > 0 and c.wind_x_m_s == pytest.approx(0.0, abs=1e-9)
    assert c.wind_alt_msl_m == pytest.approx(QUIET.origin_alt_msl_m + 30.0, abs=0.5)
    assert c.horiz_accuracy_m_s == 0.0 and c.var_vert_m2_s2 == 0.0 and c.wind_z_m_s == 0.0


def test_wind_cov_carries_a_variance_like_px4():
    sigma = 0.7
    c = make_wind_cov(1.0, 0.1, (1.0, 2.0), 300.0, sigma)
    assert c.var_horiz_m2_s2 == pytest.approx(2 * sigma ** 2)        # var_n + var_e in (m/s)^2, not a sigma
    assert c.var_horiz_m2_s2 != pytest.approx(sigma)
    assert c.mavlink_fields()["var_horiz"] == pytest.approx(0.98)


def test_wind_direction_conventions():
    assert wind_from_deg(-5.0, 0.0) == pytest.approx(0.0)              # toward south = from north
    assert wind_from_deg(0.0, -5.0) == pytest.approx(90.0)             # toward west = from east
    assert wind_from_deg(5.0, 0.0) == pytest.approx(180.0)
    assert wind_from_deg(0.0, 5.0) == pytest.approx(270.0)
    assert wind_from_deg(0.0, 5.0, signed=True) == pytest.approx(-90.0)   # ArduPilot's atan2(-y, -x)
    assert make_wind(0.0, 0.0, (0.0, 5.0), signed=True).direction_deg == pytest.approx(-90.0)
    signed = dataclasses.replace(QUIET, ardupilot_signed_direction=True)
    out, _, _ = flight(signed, (0.0, 5.0), 3.0)
    assert records(out, Wind)[-1].direction_deg == pytest.approx(-90.0)


def test_autopilot_wind_estimate_lags_and_is_biased():
    p = TelemetryParams(wind_estimate_time_constant_s=5.0, wind_estimate_bias_max_m_s=0.3, wind_estimate_noise_m_s=0.2)
    v = VehicleTruth(np.random.default_rng(0), start_alt_m=30.0)
    tel = TelemetrySynth(p, np.random.default_rng(1))
    got = []
    for k in range(1200):
        s = v.step(NORTH, (0.0, 0.0) if k < 100 else (0.0, 8.0), DT)   # a step in the wind at t = 10 s
        got += [(r.t_s, r.wind_y_m_s) for r in tel.step(s) if isinstance(r, WindCov)]
    t, wy = np.array(got).T
    bias = tel.wind_bias_ne_m_s[1]
    assert abs(bias) <= 0.3
    after5 = wy[(t > 14.9) & (t < 15.6)].mean()                         # one time constant after the step
    assert after5 == pytest.approx(bias + 8.0 * (1 - math.exp(-1.0)), abs=0.3)
    late = wy[t > 80.0]
    assert late.mean() == pytest.approx(8.0 + bias, abs=0.1)
    assert late.std() == pytest.approx(0.2, rel=0.3)


# ---- rates and delays -------------------------------------------------------------------------------
def test_rates_over_a_simulated_minute():
    p = TelemetryParams()
    out, _, _ = flight(p, (1.0, 2.0), 80.0)
    counts = collections.Counter(type(r).__name__ for _, rs in out for r in rs if 10.0 <= r.t_s < 70.0)
    want = {"GlobalPositionInt": p.position_rate_hz, "Attitude": p.attitude_rate_hz, "VfrHud": p.vfr_hud_rate_hz,
            "BatteryStatus": p.battery_rate_hz, "Wind": p.wind_rate_hz, "WindCov": p.wind_cov_rate_hz}
    for name, rate in want.items():
        assert abs(counts[name] - rate * 60) <= 1, (name, counts[name])
    # timestamps of each stream are evenly spaced at 1 / rate
    att = records(out, Attitude)
    np.testing.assert_allclose(np.diff([r.t_s for r in att]), 1 / p.attitude_rate_hz, atol=1e-9)


def test_delays_are_honoured():
    p = TelemetryParams(position_delay_s=0.35, battery_delay_s=1.5, attitude_delay_s=0.0)
    out, _, _ = flight(p, (0.0, 0.0), 20.0)
    delays = {GlobalPositionInt: 0.35, BatteryStatus: 1.5, Attitude: 0.0, VfrHud: p.vfr_hud_delay_s,
              Wind: p.wind_delay_s, WindCov: p.wind_cov_delay_s}
    prev_t = None
    for t, rs in out:
        for r in rs:
            d = delays[type(r)]
            assert r.available_t_s == pytest.approx(r.t_s + d)
            assert r.available_t_s <= t + 1e-9                          # never early
            assert prev_t is None or r.available_t_s > prev_t - 1e-9    # and not a step late
        prev_t = t
    assert records(out, BatteryStatus)[0].t_s == pytest.approx(DT)      # the first state starts every stream


def test_zero_rate_disables_a_stream():
    p = dataclasses.replace(TelemetryParams(), wind_rate_hz=0.0, wind_cov_rate_hz=0.0)
    out, _, _ = flight(p, (0.0, 0.0), 5.0)
    assert not records(out, Wind) and not records(out, WindCov) and records(out, Attitude)


# ---- content ----------------------------------------------------------------------------------------
def test_geo_origin_round_trip_and_scale():
    o = GeoOrigin(41.4117, -81.8498, 241.0)
    lat, lon = o.ne_to_latlon(1000.0, -2000.0)
    assert (lat - 41.4117) * 111_070.0 == pytest.approx(1000.0, rel=2e-3)   # ~111.07 km per degree at 41 deg
    n, e = o.latlon_to_ne(lat, lon)
    assert n == pytest.approx(1000.0, abs=1e-6) and e == pytest.approx(-2000.0, abs=1e-6)
    arr = o.ne_to_latlon(np.array([0.0, 10.0]), np.array([0.0, 10.0]))
    assert arr[0].shape == (2,)


def test_position_velocity_and_vfr_hud():
    p = dataclasses.replace(QUIET, position_noise_m=0.0, alt_noise_m=0.0, velocity_noise_m_s=0.0,
                            attitude_noise_deg=0.0)
    out, states, _ = flight(p, (0.0, 6.0), 60.0)
    g = records(out, GlobalPositionInt)[-1]
    s = next(s for s in states if abs(s.t_s - g.t_s) < 1e-9)
    n, e = GeoOrigin.from_params(p).latlon_to_ne(g.lat_deg, g.lon_deg)
    assert n == pytest.approx(s.n_m, abs=1e-6) and e == pytest.approx(s.e_m, abs=1e-6)
    assert g.alt_rel_m == pytest.approx(30.0) and g.alt_msl_m == pytest.approx(271.0)
    assert g.vd_m_s == pytest.approx(-s.vu_m_s) and g.vn_m_s == pytest.approx(s.vn_m_s)
    f = g.mavlink_fields()
    assert f["vx"] == round(s.vn_m_s * 100) and f["relative_alt"] == 30000 and f["lat"] == round(g.lat_deg * 1e7)
    h = records(out, VfrHud)[-1]
    assert h.groundspeed_m_s == pytest.approx(math.sqrt(144 - 36), abs=0.02)
    assert h.airspeed_m_s == pytest.approx(12.0, abs=0.02)             # |v_ground - wind estimate|
    assert h.heading_deg == 330 and 35 <= h.throttle_pct <= 45


def test_battery_status_reports_the_estimate():
    out, states, _ = flight(TelemetryParams(), (0.0, 0.0), 120.0)
    b = records(out, BatteryStatus)[-1]
    s = next(s for s in states if abs(s.t_s - b.t_s) < 1e-9)
    assert b.battery_remaining_pct == round(100 * s.soc_est)
    assert b.current_consumed_mah == int(s.est_consumed_mah)
    assert b.energy_consumed_hj == int(s.est_energy_consumed_j / 100)
    assert b.voltage_v == pytest.approx(s.voltage_v, abs=0.1) and b.current_a == pytest.approx(s.current_a, abs=0.3)
    assert b.energy_consumed_hj == pytest.approx(s.energy_used_wh * 36.0, rel=0.03)   # 1 Wh = 36 hJ
    f = b.mavlink_fields()
    assert f["voltages"][0] == round(b.voltage_v * 1000) and f["voltages"][1:] == [65535] * 9


def test_mavlink_fields_pack_with_pymavlink():
    from pymavlink.dialects.v20 import ardupilotmega as mav

    out, _, _ = flight(TelemetryParams(), (1.0, 2.0), 3.0)
    link = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    classes = {GlobalPositionInt: mav.MAVLink_global_position_int_message, Attitude: mav.MAVLink_attitude_message,
               VfrHud: mav.MAVLink_vfr_hud_message, BatteryStatus: mav.MAVLink_battery_status_message,
               Wind: mav.MAVLink_wind_message, WindCov: mav.MAVLink_wind_cov_message}
    seen = set()
    for _, rs in out:
        for r in rs:
            fields = r.mavlink_fields()
            assert set(fields) == set(classes[type(r)].fieldnames), type(r)   # every wire field, named as in XML
            msg = classes[type(r)](**fields)
            buf = msg.pack(link)
            back = link.decode(bytearray(buf))
            assert back.get_msgId() == r.MSG_ID and back.get_type() == r.NAME
            seen.add(type(r))
    assert seen == set(classes)


def test_attitude_telemetry_inverts_to_the_air_velocity_within_noise():
    p = TelemetryParams()
    vp = VehicleParams()
    out, states, _ = flight(p, (2.0, -3.0), 60.0)
    by_t = {round(s.t_s, 6): s for s in states}
    err = []
    for a in records(out, Attitude):
        s = by_t.get(round(a.t_s, 6))
        if s is None or a.t_s < 30.0:
            continue
        air = air_velocity_from_attitude(a.roll_rad, a.pitch_rad, a.yaw_rad, (0.0, 0.0), vp)
        err.append(air - [s.air_n_m_s, s.air_e_m_s])
    err = np.array(err)
    sigma = 9.80665 * math.radians(p.attitude_noise_deg) / vp.drag_mcoef_per_s   # ~0.24 m/s per axis
    assert len(err) > 200
    assert np.all(np.abs(err) < 5 * sigma)
    assert np.sqrt(np.mean(err ** 2)) == pytest.approx(sigma, rel=0.3)
    assert np.all(np.abs(err.mean(axis=0)) < 0.1)


def test_same_seed_same_records():
    a, _, _ = flight(TelemetryParams(), (1.0, 2.0), 20.0, seed=3)
    b, _, _ = flight(TelemetryParams(), (1.0, 2.0), 20.0, seed=3)
    c, _, _ = flight(TelemetryParams(), (1.0, 2.0), 20.0, seed=4)
    assert a == b
    assert a != c


def test_records_are_frozen_dataclasses_with_every_field():
    out, _, _ = flight(TelemetryParams(), (1.0, 2.0), 3.0)
    seen = {}
    for _, rs in out:
        for r in rs:
            seen[type(r)] = r
    assert set(seen) == {GlobalPositionInt, Attitude, VfrHud, BatteryStatus, Wind, WindCov}
    for cls, r in seen.items():
        assert dataclasses.is_dataclass(r)
        names = [f.name for f in dataclasses.fields(r)]
        assert len(r) == len(names) and names[:2] == ["t_s", "available_t_s"]   # built positionally
        assert all(isinstance(getattr(r, n), (int, float)) for n in names)
        with pytest.raises(dataclasses.FrozenInstanceError):
            r.t_s = 0.0
        assert dataclasses.replace(r, t_s=-1.0).t_s == -1.0 and dataclasses.asdict(r)["t_s"] == r.t_s
        assert cls(**dataclasses.asdict(r)) == r


def test_scheduler_records_equal_the_pure_constructors_with_the_same_noise():
    """The scheduler's bound makers (GLOBAL_POSITION_INT's with the origin's constants read once) build the
    records the public ``make_*`` constructors build from the same state, time, delay and noise row."""
    from sim_bridge.vehicle.telemetry import (RowNoise, make_attitude, make_battery_status,
                                              make_global_position_int, position_sigmas)

    p = TelemetryParams(origin_lat_deg=41.4, origin_lon_deg=-81.85, origin_alt_msl_m=240.0)
    tel = TelemetrySynth(p, np.random.default_rng(0))
    _, states, _ = flight(p, (3.0, -2.0), 20.0)
    z_rows = RowNoise(np.random.default_rng(1), position_sigmas(p) + (0.3,) * 3)
    pos, att, bat = tel._streams[0].call, tel._streams[1].call, tel._streams[3].call
    for s in states:
        z = z_rows.row()
        assert pos(s, s.t_s, 0.1, z) == make_global_position_int(s, s.t_s, 0.1, z, tel.origin)
        assert att(s, s.t_s, 0.02, z) == make_attitude(s, s.t_s, 0.02, z)
        assert bat(s, s.t_s, 0.2, z) == make_battery_status(s, s.t_s, 0.2, z, tel.cells)
