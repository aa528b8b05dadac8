"""E_rem from a counter only with a current sensor, else percent with its own error, and the two cross-checked
(issue 22.5): PX4 without a current sensor sends current_battery -1 A and current_consumed 0 mAh for the whole
flight (``../shared/data/px4-sitl/``), so a counter would read a full pack while the percent falls to 70 %."""

from __future__ import annotations

import pytest

from agent.core.battery import BatteryReading, energy_estimate, next_anchor

E_MAX, SOC_ERR, V_ERR, PCT_ERR = 100.0, 0.02, 0.05, 0.15
PACK_WH, V_NOM = 95.9, 14.8                     # BAT1_CAPACITY 6480 mAh x 4 x 3.7 V


def test_px4_without_a_current_sensor_uses_the_percent_with_its_real_error():
    armed = BatteryReading(pct=70.0, current_consumed_mah=0, voltage_v=15.3, current_sensor=False)
    e = energy_estimate(armed, PACK_WH, V_NOM, E_MAX, SOC_ERR, V_ERR, None, PCT_ERR)
    assert e.source == "percent"                    # not current_consumed: it counts nothing
    assert e.e_rem_wh == pytest.approx(70.0) and e.err_wh == pytest.approx(PCT_ERR * E_MAX)
    assert next_anchor(None, armed, V_NOM, True) is None


def test_a_counter_with_a_sensor_is_used_and_agrees_with_the_percent():
    r0 = BatteryReading(pct=100.0, current_consumed_mah=0, voltage_v=16.2, current_sensor=True)
    a = next_anchor(None, r0, V_NOM, False)
    r = BatteryReading(pct=80.0, current_consumed_mah=1300, voltage_v=15.4, current_sensor=True)
    e = energy_estimate(r, PACK_WH, V_NOM, E_MAX, SOC_ERR, V_ERR, a, PCT_ERR)
    assert e.source == "current_consumed" and e.disagree_wh == 0.0
    assert e.e_rem_wh == pytest.approx(PACK_WH - 1.3 * V_NOM)


def test_a_counter_and_a_percent_that_disagree_take_the_lower_and_the_gap_as_error():
    r0 = BatteryReading(pct=100.0, current_consumed_mah=0, voltage_v=16.2, current_sensor=True)
    a = next_anchor(None, r0, V_NOM, False)
    r = BatteryReading(pct=60.0, current_consumed_mah=200, voltage_v=15.0, current_sensor=True)   # counter: ~93 Wh
    e = energy_estimate(r, PACK_WH, V_NOM, E_MAX, SOC_ERR, V_ERR, a, PCT_ERR)
    e_counter = PACK_WH - 0.2 * V_NOM
    assert e.disagree_wh > 0 and e.e_rem_wh == pytest.approx(0.6 * PACK_WH)
    assert e.err_wh >= abs(e_counter - 0.6 * PACK_WH)


# ---------------------------------------------------------------- the autopilot's wind, cross-checked before fusing
def _agent(tmp_path):
    from agent.adapters.toml_config import load_model_params
    from agent.runtime.agent import Agent
    from agent.config import AgentConfig

    return Agent(AgentConfig(flight_log=str(tmp_path / "f.jsonl")), load_model_params(), "udpout:127.0.0.1:9")


def test_a_false_headwind_opposite_the_ground_velocity_is_rejected_a_real_wind_fused(tmp_path):
    """PX4 EKF2 drag fusion with default coefficients at 10 m/s north: WIND_COV -18 m/s north (recorded)."""
    from pymavlink.dialects.v20 import ardupilotmega as mav

    a = _agent(tmp_path)
    fused = []
    a.estimator.wind_cov = lambda *args, **kw: fused.append(args)
    a.view.vn_m_s, a.view.ve_m_s = 10.0, 0.0
    mk = lambda wx, wy: mav.MAVLink_wind_cov_message(1_000_000, wx, wy, 0.0, 0.2, 0.0, 62.0, 0.0, 0.0)  # noqa: E731
    a.on_message(mk(-18.2, 0.3))                 # implied airspeed 28 m/s: not the air
    assert not fused and a.counters["wind_rejected"] == 1
    a.on_message(mk(-5.0, 1.0))                  # a 5 m/s headwind: 15 m/s of airspeed, plausible
    a.view.vn_m_s = 0.0
    a.on_message(mk(11.0, 0.0))                  # 11 m/s while holding position
    assert len(fused) == 2
    a.log.close()
