"""The connection's stream requests (:class:`agent.runtime.sync.VehicleSync`) in process: the real telemetry fed real
pymavlink frames by a scripted vehicle that starts a stream when its SET_MESSAGE_INTERVAL is accepted, the real
Commands object over the fake link's request-and-ACK. End to end (a simulated vehicle over UDP):
test_agent_streams.py."""

from __future__ import annotations

import asyncio

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from agent.config import AgentConfig, LinkParams
from agent.runtime.commands import VehicleCommands
from agent.runtime.common import CommandError
from agent.runtime.ports import WALL_CLOCK
from agent.runtime.sync import VehicleSync
from agent.runtime.telemetry import RunState, VehicleTelemetry
from tests.agent.runtime.fakes import FakeLink, FakeMission, ListLog
from tests.agent.runtime.frames import SpyEstimator, frame, heartbeat, position

INTERVAL = mav.MAV_CMD_SET_MESSAGE_INTERVAL
FRAMES = {33: lambda k: position(1_000 + 100 * k),
          147: lambda k: mav.MAVLink_battery_status_message(0, 0, 0, 2500, [4000] * 10, -1, -1, -1, 80),
          74: lambda k: mav.MAVLink_vfr_hud_message(10.0, 10.0, 0, 50, 30.0, 0.0)}


def rig(streams: set[int], answers: dict[int, str] | None = None, late: frozenset[int] = frozenset()):
    """A VehicleSync whose vehicle streams each id of ``streams`` once its interval is not refused (three frames,
    20 ms apart; an unanswered request too: only its ACK is lost; an id of ``late`` only from its second request)
    and answers SET_MESSAGE_INTERVAL per id from ``answers`` ("denied", "none"; else accepted)."""
    cfg = AgentConfig(link=LinkParams(stream_timeout_s=0.3), flight_log="/dev/null")
    log = ListLog()
    tel = VehicleTelemetry(cfg.link, cfg.streams, RunState(), log, SpyEstimator(), {"reboots": 0, "holds": 0},
                           send=lambda m: True, check=lambda: None, failsafe_active=lambda: False,
                           airspeed_m_s=lambda: 10.0, clock=WALL_CLOCK)
    link = FakeLink()
    requests: list[int] = []
    real = link.command

    async def vehicle(cmd, params=(0, 0, 0, 0, 0, 0, 0), **kw):
        msg_id = int(params[0])
        if cmd == INTERVAL:
            requests.append(msg_id)
            link.answers = [(answers or {}).get(msg_id, "accepted")]
        if (cmd == INTERVAL and msg_id in streams and link.answers != ["denied"]     # streams, its ACK lost or not
                and (msg_id not in late or requests.count(msg_id) > 1)):
            loop = asyncio.get_running_loop()
            for k in range(3):
                loop.call_later(0.02 * (k + 1), tel.on_message, frame(FRAMES[msg_id](k)))
        return await real(cmd, params, **kw)
    link.command = vehicle
    cmd = VehicleCommands(link, tel, log, FakeMission(), autopilot=tel.autopilot_name, gate=lambda c, p, n: None,
                          cruise_alt_m=30.0, reposition_speed_m_s=lambda: 5.0)
    watch_streams: dict[int, str] = {}
    sync = VehicleSync(cfg.link, tel, cmd, log, watch_streams, tel.watch)
    tel.on_message(frame(heartbeat()))
    return sync, tel, log, requests, watch_streams


def test_a_needed_stream_that_never_arrives_is_requested_twice_then_fails_the_connection():
    sync, tel, log, requests, streams = rig({33, 74})
    with pytest.raises(CommandError, match=r"streams \[147\] requested twice and never arrived"):
        asyncio.run(sync.request_streams(((33, 10, True), (147, 1, True), (74, 2, False))))
    assert requests == [33, 147, 74, 147]
    assert streams == {33: "ok", 74: "ok", 147: "missing"}
    assert [e["retry"] for e in log.events("stream_missing")] == [True, False]
    assert sorted(tel.watch.rates_hz) == [33, 74] and tel.watch.needed == {33}   # deadlines: what arrived


def test_a_refused_optional_stream_is_flown_without_an_unanswered_one_decided_by_its_arrival():
    sync, tel, log, requests, streams = rig({33, 74}, {74: "denied", 33: "none"})
    asyncio.run(sync.request_streams(((33, 10, True), (74, 2, False))))
    assert streams == {33: "ok", 74: "refused"} and requests == [33, 74]
    assert log.events("stream_refused")[0]["msg_id"] == 74 and log.events("no_ack")


def test_a_refused_needed_stream_fails_at_once():
    sync, *_ = rig({33}, {147: "denied"})
    with pytest.raises(CommandError) as exc:
        asyncio.run(sync.request_streams(((147, 1, True), (33, 10, True))))
    assert exc.value.result == mav.MAV_RESULT_DENIED


def test_a_stream_that_starts_only_on_the_second_request_is_waited_for_again():
    sync, tel, log, requests, streams = rig({33, 147}, late=frozenset({147}))
    asyncio.run(sync.request_streams(((33, 10, True), (147, 1, True))))
    assert requests == [33, 147, 147] and streams == {33: "ok", 147: "ok"}
    assert [e["retry"] for e in log.events("stream_missing")] == [True] and sorted(tel.watch.rates_hz) == [33, 147]
