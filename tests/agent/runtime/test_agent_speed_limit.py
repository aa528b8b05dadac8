"""Issue 22 item 5: the launch decision plans with the speed the airframe can hold, not the cruise parameter.
The agent asks for V_A (DO_CHANGE_SPEED); PX4 clamps it to MPC_XY_VEL_MAX and the airframe's tilt limit
(the recorded SIH quad: "tilt-limited below about 10 m/s"), ArduCopter to its lean angle ANGLE_MAX. With a drag
model calibrated for the airframe, the tilt-limited speed is known before the first leg."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import math

import pytest


def test_tilt_limited_speed_matches_the_recorded_autopilots():
    from agent.runtime.preflight import tilt_limited_speed_m_s

    # ArduCopter SITL: drag ~0.29 v + 0.025 v^2 (configs/estimator.toml), ANGLE_MAX 30 deg: 10.3 m/s recorded
    assert tilt_limited_speed_m_s(30.0, 0.29, 1.225 / (2 * 0.025), 1.225) == pytest.approx(10.33, abs=0.01)
    # PX4 SIH: linear drag 1 N/(m/s) on 1 kg (EKF2_MCOEF 1.0), MPC_TILTMAX_AIR 45 deg: 9.8 m/s
    assert tilt_limited_speed_m_s(45.0, 1.0, 0.0, 1.225) == pytest.approx(9.81, abs=0.01)
    assert tilt_limited_speed_m_s(45.0, 0.0, 0.0, 1.225) == math.inf       # no drag: no limit from the tilt
    assert tilt_limited_speed_m_s(90.0, 1.0, 0.0, 1.225) == math.inf


async def _setup(tmp_path, port, drag_mcoef):
    from agent.adapters.mavlink_link import open_link
    from agent.adapters.toml_config import load_model_params
    from agent.config import AgentConfig, LinkParams, estimator_params
    from agent.core.estimation.estimator import WindEstimator
    from agent.runtime.agent import Agent

    params = load_model_params()
    ep = estimator_params(params, 1)
    if drag_mcoef is not None:           # calibrated for the SIH quad, as ../shared/SITL.md fits it
        ep = dataclasses.replace(ep, drag=dataclasses.replace(ep.drag, enabled=True, airframe="PX4 SIH quadx",
                                                              mcoef_per_s=drag_mcoef, bcoef_kg_m2=0.0))
    a = Agent(AgentConfig(link=LinkParams(heartbeat_timeout_s=2.0, stream_timeout_s=3.0),
                          flight_log=str(tmp_path / "flight.jsonl")), params, f"udpout:127.0.0.1:{port}",
              estimator=WindEstimator(ep))
    a._tick = asyncio.Event()
    a.link = await open_link(a.mavlink_spec, a.on_message, source_system=1, target_system=1, target_component=1)
    hb = asyncio.create_task(a.heartbeat_task())
    try:
        await a.wait_for(lambda: a.link_alive() and a.view.autopilot >= 0, 20.0, "HEARTBEAT")
        await a.cruise_speed_setup()
        return a
    finally:
        hb.cancel()
        a.link.close()
        a.log.close()


@pytest.mark.timeout(120)
@pytest.mark.parametrize("drag_mcoef, expect_m_s", [(1.0, 9.81), (None, 12.0)])
def test_px4_plans_with_the_tilt_limited_speed_not_mpc_xy_cruise(tmp_path, drag_mcoef, expect_m_s):
    """sim_bridge's px4 profile (MPC_XY_CRUISE 5, PX4's default: flown only without DO_CHANGE_SPEED, the
    fallback): with the calibrated drag the plan is the tilt-limited 9.81 m/s; uncalibrated, V_A within
    MPC_XY_VEL_MAX 12."""
    from tests.agent.runtime.simproc import running_sim

    cfg = tmp_path / "sim.toml"
    cfg.write_text("[vehicle]\nairspeed_m_s = 12.0\nmax_airspeed_m_s = 20.0\n")
    with running_sim(3600, extra=("--profile", "px4", "--config", str(cfg))) as port:
        a = asyncio.run(_setup(tmp_path, port, drag_mcoef))
    rec = next(json.loads(x) for x in (tmp_path / "flight.jsonl").read_text().splitlines() if '"cruise_speed"' in x)
    assert rec["reported_m_s"] == 5.0 and rec["fallback_v_a_m_s"] == 5.0
    assert rec["planning_v_a_m_s"] == pytest.approx(expect_m_s, abs=0.01), rec
    assert rec["limit"]["vel_max_m_s"] == 12.0
    assert a.params.uav.airspeed_m_s == pytest.approx(expect_m_s, abs=0.01) and a.model_airspeed_m_s == 12.0
