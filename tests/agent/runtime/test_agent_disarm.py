"""A refused disarm (MAV_RESULT_FAILED: ArduCopter in strong wind at the ground does not think it has
landed) is retried; without landed_state and position agreeing it is never forced, and the vehicle is
reported as left armed (exit 6): never a crash. Real UDP, pymavlink autopilot."""

from __future__ import annotations

import asyncio
import json

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from agent.adapters.mavlink_link import open_link
from agent.adapters.toml_config import load_model_params
from agent.runtime.agent import Agent
from agent.config import AgentConfig, LinkParams
from tests.agent.runtime.test_keys import MiniAutopilot


@pytest.mark.timeout(60)
def test_a_refused_disarm_is_retried_then_reported_never_forced_blind(tmp_path, monkeypatch):
    ap = MiniAutopilot()
    ap.base_mode = 81 | mav.MAV_MODE_FLAG_SAFETY_ARMED       # armed on the ground, and stays so
    ap.answer = lambda c: mav.MAV_RESULT_FAILED if c == mav.MAV_CMD_COMPONENT_ARM_DISARM else mav.MAV_RESULT_ACCEPTED
    ap.start()

    async def go():
        cfg = AgentConfig(link=LinkParams(disarm_retries=2, command_timeout_s=0.3),
                          flight_log=str(tmp_path / "flight.jsonl"))
        a = Agent(cfg, load_model_params(), f"udpout:127.0.0.1:{ap.port}")
        a._tick = asyncio.Event()
        a.link = await open_link(a.mavlink_spec, a.on_message, source_system=1, target_system=1,
                                 target_component=1)
        hb = asyncio.create_task(a.heartbeat_task())
        real_wait = a.wait_for

        async def short_auto_disarm_wait(cond, timeout_s, what, poll_s=0.05):
            return await real_wait(cond, min(timeout_s, 0.5) if what == "auto-disarm" else timeout_s, what, poll_s)
        a.wait_for = short_auto_disarm_wait
        try:
            await real_wait(a.link_alive, 5.0, "heartbeat")
            assert a.view.armed
            assert await a.disarm_on_ground() is False         # must return, not raise
            return a
        finally:
            hb.cancel()
            a.link.close()
            a.log.close()

    try:
        a = asyncio.run(go())
    finally:
        ap.stop.set()
        ap.join(2)
    refused = [c for c, r in ap.commands if c == mav.MAV_CMD_COMPONENT_ARM_DISARM]
    assert len(refused) >= 3          # the first try and two retries, each answered FAILED
    assert a.counters["disarm_refused"] == 3
    ev = [json.loads(x)["event"] for x in (tmp_path / "flight.jsonl").read_text().splitlines()]
    assert ev.count("disarm_refused") == 3 and ev[-2:] == ["disarm_not_forced", "disarm_failed"], ev
    assert not any(c == mav.MAV_CMD_COMPONENT_ARM_DISARM and p2 == 21196 for c, _, p2, _ in ap.received)
    assert a.left_unsafe and a.exit_code == 6


@pytest.mark.timeout(60)
@pytest.mark.parametrize("autopilot,expected", [
    (mav.MAV_AUTOPILOT_ARDUPILOTMEGA, {"guided": (4, 0), "rtl": (6, 0), "land": (9, 0)}),
    (mav.MAV_AUTOPILOT_PX4, {"guided": (4, 3), "rtl": (4, 5), "land": (4, 6)})], ids=["ardupilot", "px4"])
def test_modes_are_set_in_the_identified_autopilots_own_numbering(tmp_path, autopilot, expected):
    ap = MiniAutopilot()
    ap.autopilot = autopilot
    ap.start()

    async def go():
        a = Agent(AgentConfig(flight_log=str(tmp_path / "f.jsonl")), load_model_params(), f"udpout:127.0.0.1:{ap.port}")
        a._tick = asyncio.Event()
        a.link = await open_link(a.mavlink_spec, a.on_message, source_system=1, target_system=1, target_component=1)
        hb = asyncio.create_task(a.heartbeat_task())
        try:
            await a.wait_for(a.link_alive, 5.0, "heartbeat")
            for mode in ("guided", "rtl", "land"):
                await a.set_mode(mode)
            return a.autopilot_name()
        finally:
            hb.cancel()
            a.link.close()
            a.log.close()

    try:
        name = asyncio.run(go())
    finally:
        ap.stop.set()
        ap.join(2)
    got = [(int(p2), int(p3)) for c, _, p2, p3 in ap.received if c == mav.MAV_CMD_DO_SET_MODE]
    assert name == ("px4" if autopilot == mav.MAV_AUTOPILOT_PX4 else "ardupilot")
    assert got == [expected["guided"], expected["rtl"], expected["land"]]
