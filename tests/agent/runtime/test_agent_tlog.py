"""The agent's MAVLink side on what ArduCopter SITL really sent (recorded tlogs in the shared data):
every frame through the link's parser (one per datagram, as a UDP bridge sends them) into the agent's
real message handler. Nothing the agent needs is dropped (NaN home quaternion, NaN-free needed fields),
the autopilot is identified, and the recorded reboot is detected."""

from __future__ import annotations

import collections

import pytest

from agent.adapters.mavlink_link import MavlinkLink
from agent.adapters.toml_config import load_model_params
from agent.runtime.agent import Agent
from agent.config import AgentConfig
from tests.agent.adapters.test_transports import TLOG_DIR, autopilot_frames

ADDR = ("127.0.0.1", 5760)
TLOGS = sorted(p.name for p in TLOG_DIR.glob("*.tlog")) if TLOG_DIR.exists() else ["(none)"]


def feed(name: str, limit: int | None = None):
    frames = autopilot_frames(name, limit)
    agent = Agent(AgentConfig(flight_log="/dev/null"), load_model_params(), "udpin:127.0.0.1:0")
    link = MavlinkLink(agent.on_message, source_system=1, target_system=1, target_component=1, lock_address=ADDR)
    accepted = collections.Counter()
    handler = agent.on_message

    def counting(m):
        accepted[m.get_type()] += 1
        handler(m)
    link.on_message = counting
    try:
        for f in frames:
            link.datagram_received(f, ADDR)
    finally:
        agent.log.close()
    return agent, link, frames, accepted


@pytest.mark.parametrize("name", TLOGS)
def test_every_recorded_autopilot_frame_is_accepted(name):
    agent, link, frames, accepted = feed(name, limit=20000)
    assert sum(accepted.values()) == len(frames), dict(link.stats.rejected)
    assert not link.stats.rejected, dict(link.stats.rejected)
    assert agent.autopilot_name() == "ardupilot"
    if accepted["HOME_POSITION"]:          # q is NaN in every ArduCopter HOME_POSITION: still the home
        assert agent.view.home is not None
    if accepted["GLOBAL_POSITION_INT"]:
        assert agent.view.t_s > 0


def test_autopilot_version_is_read():
    agent, _, _, accepted = feed("companion-refusals.tlog")
    assert accepted["AUTOPILOT_VERSION"] >= 1
    assert agent.view.flight_sw_version >> 16 == 0x0407      # ArduCopter V4.7


def test_the_recorded_reboot_is_detected():
    agent, _, _, _ = feed("companion-reboot-midflight.tlog")
    assert agent.counters["reboots"] >= 1


def test_a_flight_without_reboot_detects_none():
    agent, _, _, _ = feed("companion-delivery-wind5.tlog")
    assert agent.counters["reboots"] == 0
