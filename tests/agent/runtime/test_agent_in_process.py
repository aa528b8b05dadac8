"""The whole Agent (every capability as composed) against :class:`tests.agent.runtime.loopback.LoopbackVehicle`, an
autopilot at the frame level in the agent's own event loop: the connection (identify, every stream requested and
arriving, home and the mission frame), the commands' own ACKs through the telemetry, a reboot raised out of every
wait and re-synchronized, a pilot's mode taking the vehicle. No socket: the same paths over UDP are
test_agent_streams.py, test_agent_failsafe.py (reboots) and test_agent_pilot.py."""

from __future__ import annotations

import asyncio

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from agent.adapters.toml_config import load_model_params
from agent.config import AgentConfig
from agent.runtime.agent import Agent
from agent.runtime.common import PilotTakeover, VehicleRebooted
from tests.agent.runtime.frames import frame, heartbeat
from tests.agent.runtime.loopback import LoopbackVehicle


def _agent(tmp_path) -> Agent:
    return Agent(AgentConfig(flight_log=str(tmp_path / "flight.jsonl")), load_model_params(), "udpin:127.0.0.1:0")


async def _connected(a: Agent, **kw) -> tuple[LoopbackVehicle, asyncio.Task]:
    ap = LoopbackVehicle(a, **kw)
    a.link = ap               # type: ignore[assignment]  (the agent's link: what it sends, answered in process)
    task = asyncio.create_task(ap.run())
    await a.sync_vehicle(10.0)
    return ap, task


def test_the_agent_connects_requests_every_stream_and_latches_the_frame(tmp_path):
    a = _agent(tmp_path)

    async def go():
        ap, task = await _connected(a)
        task.cancel()
        return ap
    try:
        ap = asyncio.run(asyncio.wait_for(go(), 30.0))
    finally:
        a.log.close()
    assert a.autopilot_name() == "ardupilot" and a.view.flight_sw_version == 4 << 24 | 5 << 16 | 7 << 8
    assert set(a.streams) == {33, 147, 242, 30, 168, 74, 245, 65, 1} and set(a.streams.values()) == {"ok"}
    assert set(ap.rates_hz) == set(a.streams) and a.watch.needed == {33, 147, 242}
    assert a.origin == (47.0, 8.0) and a.origin_from == "HOME_POSITION" and a.ne_of(47.0, 8.0) == (0.0, 0.0)
    assert a.counters["commands"] == 1 + len(a.streams) and not a.counters.get("command_retries")   # every ACK ours


def test_a_reboot_raises_out_of_the_agents_waits_and_the_resync_requests_every_stream_again(tmp_path):
    a = _agent(tmp_path)

    async def go():
        ap, task = await _connected(a)
        before = dict(ap.rates_hz)
        ap.reboot()
        with pytest.raises(VehicleRebooted, match="BOOT heartbeat"):
            await a.wait_for(lambda: False, 5.0, "nothing")
        assert a.view.home is None and not a.watch.rates_hz and a.counters["reboots"] == 1
        # the Agent's own re-synchronization: the vehicle on the ground at the depot, its sortie re-planned
        r = await a._after_reboot(int(a.customers[0]), int(a.scenario.depot), "BOOT heartbeat", 10.0)
        task.cancel()
        return ap, before, r
    try:
        ap, before, r = asyncio.run(asyncio.wait_for(go(), 30.0))
    finally:
        a.log.close()
    assert ap.rates_hz == before and set(a.streams.values()) == {"ok"} and a._reboot_pending is None
    assert r["rebooted"] and r["landed_node"] == int(a.scenario.depot) and a.counters["reboots"] == 1


def test_a_mode_the_agent_did_not_command_is_a_pilot_taking_the_vehicle(tmp_path):
    a = _agent(tmp_path)
    try:
        a.pilot.expect("guided", now=-1e9)                          # the agent commanded GUIDED long ago
        a.on_message(frame(heartbeat(armed=True, mode=4)))           # GUIDED, armed: the agent's
        a._check()
        assert not a.pilot.active
        a.on_message(frame(heartbeat(armed=True, mode=5)))           # LOITER: a pilot's
        assert a.pilot.active
        with pytest.raises(PilotTakeover):
            a._check()
    finally:
        a.log.close()


def test_a_command_is_answered_by_its_own_ack_through_the_telemetry(tmp_path):
    a = _agent(tmp_path)

    async def go():
        ap = LoopbackVehicle(a, answers={mav.MAV_CMD_NAV_TAKEOFF: "denied"})
        a.link = ap           # type: ignore[assignment]
        a.on_message(frame(heartbeat()))
        ok = await a.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, (1, 0, 0, 0, 0, 0, 0), name="arm")
        with pytest.raises(Exception) as refused:
            await a.command(mav.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, 30.0), name="takeoff")
        return ok, refused.value
    try:
        ok, refused = asyncio.run(asyncio.wait_for(go(), 10.0))
    finally:
        a.log.close()
    assert ok == mav.MAV_RESULT_ACCEPTED and getattr(refused, "result", None) == mav.MAV_RESULT_DENIED
    assert a.counters["commands"] == 2 and not a.counters.get("command_retries")
