"""The agent's MAVLink side on what PX4 v1.15.4 SITL really sent (../shared/data/px4-sitl): every frame of the
autopilot through the link's parser (one per datagram) into the agent's real message handler. The recorded
power cycle (``companion-drag-wind.tlog``: the PX4 process stopped and started again, ``time_boot_ms`` from 0,
the stream settings gone) is detected as one reboot within the new boot's first second, the mission frame's
origin stays the first boot's, and
every EVENT is named; the sessions without a reboot detect none."""

from __future__ import annotations

import collections
import os

import pytest

import agent.adapters.mavlink_events  # noqa: F401  (registers EVENT in the dialect before any parsing)
from agent.adapters.mavlink_link import MavlinkLink
from agent.adapters.toml_config import load_model_params
from agent.config import AgentConfig
from agent.runtime.agent import Agent
from tests.paths import SHARED_DATA

TLOG_DIR = SHARED_DATA / "px4-sitl"
ADDR = ("127.0.0.1", 24540)
pytestmark = pytest.mark.skipif(not TLOG_DIR.is_dir(), reason=f"recorded PX4 sessions not found in {TLOG_DIR}")


def _frames(name: str) -> list[bytes]:
    """The raw frames PX4 (sysid 1, compid 1) sent in a recorded session, in order."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(TLOG_DIR / name), dialect="ardupilotmega", robust_parsing=True)
    out = []
    try:
        while (m := conn.recv_msg()) is not None:
            if m.get_type() != "BAD_DATA" and (m.get_srcSystem(), m.get_srcComponent()) == (1, 1):
                out.append(bytes(m.get_msgbuf()))
    finally:
        conn.close()
    return out


def feed(name: str, tmp_path):
    agent = Agent(AgentConfig(flight_log=str(tmp_path / "flight.jsonl")), load_model_params(), "udpin:127.0.0.1:0")
    link = MavlinkLink(agent.on_message, source_system=1, target_system=1, target_component=1, lock_address=ADDR)
    accepted: collections.Counter = collections.Counter()
    homes = []
    handler = agent.on_message

    def counting(m):
        accepted[m.get_type()] += 1
        handler(m)
        if m.get_type() == "HOME_POSITION":
            homes.append((agent.counters["reboots"], agent.view.home, agent.origin))
    link.on_message = counting
    frames = _frames(name)
    try:
        for f in frames:
            link.datagram_received(f, ADDR)
    finally:
        agent.log.close()
    import json

    log = [json.loads(x) for x in (tmp_path / "flight.jsonl").read_text().splitlines()]
    return agent, link, frames, accepted, homes, log


def test_the_recorded_power_cycle_is_one_reboot_and_the_frame_stays(tmp_path):
    agent, link, frames, accepted, homes, log = feed("companion-drag-wind.tlog", tmp_path)
    assert sum(accepted.values()) == len(frames) and not link.stats.rejected, dict(link.stats.rejected)
    assert agent.autopilot_name() == "px4"
    assert agent.counters["reboots"] == 1, agent.counters
    rb = [r for r in log if r["event"] == "reboot_detected"]
    assert len(rb) == 1, rb
    # seen with the new boot's first clocked frames (LOCAL_POSITION_NED, SYSTEM_TIME from 0.3 s), not when its
    # GLOBAL_POSITION_INT starts 35 s later (the agent's handlers alone: 'went back from 261152 to 35416')
    assert int(rb[0]["why"].rsplit(" ", 1)[1]) < 2000, rb
    # the second boot's HOME_POSITION arrives (re-synchronized); the frame's origin is still the first boot's
    before = [h for n, h, o in homes if n == 0]
    after = [(h, o) for n, h, o in homes if n == 1]
    assert before and after and all(h is not None for h, _ in after), (len(before), len(after))
    first_origin = next(o for n, h, o in homes if o is not None)
    assert all(o == first_origin for _, o in after)
    assert len([r for r in log if r["event"] == "mission_origin"]) == 1
    # every EVENT of both boots is named
    names = [r["name"] for r in log if r["event"] == "autopilot_event"]
    assert names and not [n for n in names if n.startswith("px4_event_")], collections.Counter(names)
    assert {"commander_takeoff_detected", "commander_landing_detected", "commander_disarmed_by"} <= set(names)


@pytest.mark.parametrize("name", ["companion-rtl.tlog", "companion-reposition-land.tlog", "companion-refusals.tlog"])
def test_a_session_without_a_power_cycle_detects_no_reboot(tmp_path, name):
    agent, link, frames, accepted, homes, log = feed(name, tmp_path)
    assert sum(accepted.values()) == len(frames) and not link.stats.rejected, dict(link.stats.rejected)
    assert agent.autopilot_name() == "px4" and agent.counters["reboots"] == 0
    assert agent.view.home is not None and agent.origin is not None
