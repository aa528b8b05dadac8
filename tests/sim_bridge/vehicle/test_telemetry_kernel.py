"""The compiled telemetry scheduler equals TelemetrySynth.step state by state: the same records in the same order,
field for field and of the same types, and the same noise draws."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sim_bridge.params import TelemetryParams
from sim_bridge.vehicle import flight_kernel as fk
from sim_bridge.vehicle.physics import Command, VehicleTruth
from sim_bridge.vehicle.telemetry import TelemetrySynth
from sim_bridge.vehicle.telemetry_kernel import PEND_CAP, CompiledTelemetry
from sim_bridge.wind.field import TrueWindField
from sim_bridge.wind.series import WindSeries

CAMPAIGN = dataclasses.replace(TelemetryParams(), position_rate_hz=2.0, attitude_rate_hz=2.0, vfr_hud_rate_hz=0.0,
                               battery_rate_hz=1.0, wind_rate_hz=0.5, wind_cov_rate_hz=0.0)
PARAMS = {
    "campaign_ardupilot": CAMPAIGN,
    "campaign_px4": dataclasses.replace(CAMPAIGN, wind_rate_hz=0.0, wind_cov_rate_hz=0.5),
    "defaults": TelemetryParams(),          # every stream, rates above the physics rate, several records a step
    "delays": TelemetryParams(position_delay_s=1.35, battery_delay_s=2.5, attitude_delay_s=0.0,
                              ardupilot_signed_direction=True, wind_estimate_time_constant_s=0.0),
}


def _states(dt: float, seed: int):
    rng = np.random.default_rng(seed)
    series = WindSeries("T", "seeded", np.arange(6) * 3600.0, rng.uniform(3, 9, 6), rng.uniform(0, 360, 6),
                        np.full(6, np.nan), np.zeros(6, dtype=bool))
    turb = TrueWindField(series, rng=np.random.default_rng(seed)).turbulence(np.random.default_rng(seed + 1))
    veh = VehicleTruth(np.random.default_rng(seed + 2), payload_kg=1.0)
    chunks = []
    for cmd, until, max_s in ((Command(target_alt_m=30.0), (fk.UNTIL_ALT, 29.0, 0.0, 0.0), 60.0),
                              (Command(target_ne_m=(900.0, 400.0), target_alt_m=30.0),
                               (fk.UNTIL_NEAR, 900.0, 400.0, 25.0), 400.0),
                              (Command(land=True), (fk.UNTIL_LANDED, 0.0, 0.0, 0.0), 300.0),
                              (Command(land=True), (fk.UNTIL_NONE, 0.0, 0.0, 0.0), 4.0)):   # ground steps
        chunks.append(fk.fly(veh, turb, cmd, dt, until, veh.state.t_s + max_s))
    return chunks


@pytest.mark.parametrize("name", sorted(PARAMS))
@pytest.mark.parametrize("dt", [0.5, 0.1])
def test_compiled_telemetry_equals_the_python_scheduler(name, dt):
    p = PARAMS[name]
    chunks = _states(dt, 3)
    ref_tel = TelemetrySynth(p, np.random.default_rng(11))
    tel = CompiledTelemetry(p, np.random.default_rng(11))
    n = 0
    for states in chunks:
        ref = [r for s in states for r in ref_tel.step(s)]
        got = tel.run(np.array([fk._row(s) for s in states]))
        assert got == ref
        assert [type(r) for r in got] == [type(r) for r in ref]
        assert all(type(a) is type(b) for x, y in zip(got, ref) for a, b in zip(x, y))
        n += len(ref)
    assert n > 200
    # the same draws were made: both Generators stand at the same place
    assert ref_tel._streams[0].noise.rng.random() == tel.synth._streams[0].noise.rng.random()


def test_fly_rows_are_the_states_of_fly():
    a = _states(0.5, 5)
    rows = [np.array([fk._row(s) for s in states]) for states in a]
    assert all(r.shape[1] == fk.N_OUT for r in rows)
    assert [fk._state(r) for r in rows[1].tolist()] == a[1]


def test_a_full_delay_queue_is_a_clear_error():
    p = dataclasses.replace(CAMPAIGN, position_rate_hz=100.0, position_delay_s=10.0)
    tel = CompiledTelemetry(p, np.random.default_rng(0))
    states = [s for c in _states(0.5, 1)[:2] for s in c]
    assert len(states) * 0.5 * 100 > PEND_CAP
    with pytest.raises(RuntimeError, match="PEND_CAP"):
        tel.run(np.array([fk._row(s) for s in states]))
