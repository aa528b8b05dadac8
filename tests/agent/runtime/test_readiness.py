"""Ready before arming (issue 22.6): what the agent waits for, and the bounded wait that names what is missing
and what the autopilot said. Logic on the agent's vehicle view (the flights: test_agent_px4.py; on ArduPilot's
profile the refused ARM 'Arm: Need Position Estimate' is retried within ready_timeout_s: test_agent_takeoff.py)."""

from __future__ import annotations

import asyncio

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from agent.adapters.toml_config import load_model_params
from agent.runtime.agent import Agent
from agent.config import AgentConfig, FlightParams
from agent.runtime.preflight import PreflightBlocked


def _agent(tmp_path, **flight):
    a = Agent(AgentConfig(flight=FlightParams(**flight), flight_log=str(tmp_path / "f.jsonl")), load_model_params(),
              "udpout:127.0.0.1:9")
    a.view.autopilot = mav.MAV_AUTOPILOT_PX4
    return a


def test_px4_is_ready_only_with_a_position_home_health_and_standby(tmp_path):
    a = _agent(tmp_path)
    v = a.view
    v.system_status = mav.MAV_STATE_UNINIT
    assert a.ready_missing()[:2] == ["global position", "HOME_POSITION"]
    v.t_s, v.lat_deg, v.lon_deg = 40.0, 45.46712, -73.75784
    a.on_message(mav.MAVLink_home_position_message(454671200, -737578400, 32340, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0, 0))
    gps, ahrs = mav.MAV_SYS_STATUS_SENSOR_GPS, mav.MAV_SYS_STATUS_AHRS
    v.sensors_present, v.sensors_health = gps | ahrs, gps
    assert a.ready_missing() == ["AHRS/EKF unhealthy", "PX4 pre-flight checks (system_status 0, not STANDBY)"]
    v.sensors_health = gps | ahrs
    v.system_status = mav.MAV_STATE_STANDBY
    assert a.ready_missing() == [] and a.origin == (45.46712, -73.75784)
    a.log.close()


def test_a_home_at_0_0_is_no_home_and_is_never_the_mission_origin(tmp_path):
    a = _agent(tmp_path)
    a.on_message(mav.MAVLink_home_position_message(0, 0, 0, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0, 0))
    assert a.origin is None and "HOME_POSITION" in a.ready_missing()
    a.log.close()


def test_the_wait_is_bounded_and_names_what_is_missing_and_the_autopilots_reasons(tmp_path):
    a = _agent(tmp_path, ready_timeout_s=0.3)
    a.view.system_status = mav.MAV_STATE_UNINIT
    a._autopilot_said("Arming denied: Resolve system health failures first", None)
    with pytest.raises(PreflightBlocked, match=r"not ready after 0.3 s: global position, HOME_POSITION.*"
                                               r"Resolve system health failures first"):
        asyncio.run(a.wait_ready())
    a.log.close()
    assert '"waiting_ready"' in (tmp_path / "f.jsonl").read_text()
