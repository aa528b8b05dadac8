"""Issue 26.3: stream watchdogs. A ground-station script on its own socket stops or slows a stream the agent
asked for (SET_MESSAGE_INTERVAL -1, or 1 Hz for 10 Hz) on the in-process sim_bridge (real UDP): the agent
re-asserts it; a stream that cannot be restored makes the vehicle unobserved and the failsafe brings it
down, touchdown then judged without the stale position."""

from __future__ import annotations

import asyncio
import json
import time

import pytest

from agent.runtime.common import VehicleUnobserved
from agent.config import FailsafeParams, LinkParams, StreamWatchParams
from agent.runtime.watchdog import StreamWatch
from tests.agent.runtime.simthread import BOOTED_S, GroundStation, SimThread, agent_for, close, connected, make_vehicle

FS = FailsafeParams(touchdown_hold_s=1.0, auto_disarm_wait_s=0.5)
pytestmark = pytest.mark.timeout(90)


def _events(tmp_path):
    return [json.loads(x) for x in (tmp_path / "flight.jsonl").read_text().splitlines()]


def test_stream_watch_deadlines_come_from_the_requested_rate():
    w = StreamWatch(StreamWatchParams(stale_periods=5.0, min_deadline_s=1.0, slowed_frac=0.5, rate_window_s=2.0))
    w.requested(33, 10.0, True, 0.0)
    w.requested(242, 0.1, True, 0.0)
    assert w.deadline_s(33) == 1.0 and w.deadline_s(242) == 50.0
    for k in range(30):                       # 10 Hz for 3 s
        w.seen(33, k * 0.1)
    assert w.state(33, 3.0) == "ok"
    for k in range(4):                        # then 1 Hz: slowed
        w.seen(33, 3.0 + k)
    assert w.state(33, 6.5) == "slowed"
    assert w.state(33, 8.5) == "stale"        # 2.5 s without a frame
    bad, _, unobserved = w.check(8.5)
    assert (33, "stale") in bad and not unobserved
    assert w.check(20.0)[2]                   # stale for longer than unobserved_s (10 s): unobserved


def _hovering(core, tmp_path, streams):
    async def start(sim):
        agent = agent_for(sim.port, tmp_path, failsafe=FS, streams=streams)
        tasks = await connected(agent)
        await agent.launch(30.0)
        return agent, tasks
    return start


@pytest.mark.parametrize("interval_us", [-1.0, 1e6], ids=["stopped", "slowed"])
def test_a_stream_stopped_or_slowed_by_a_ground_station_is_re_asserted(tmp_path, interval_us):
    core = make_vehicle(speedup=1.0)        # real time: the rates the agent asked for are wall rates
    sp = StreamWatchParams(rate_window_s=2.0, reassert_period_s=0.5)

    async def go(sim, gcs):
        agent = agent_for(sim.port, tmp_path, failsafe=FS, streams=sp,
                          link=LinkParams(heartbeat_timeout_s=2.0, command_timeout_s=0.5, stream_timeout_s=1.0))
        tasks = await connected(agent)
        try:
            await asyncio.sleep(2.5)                     # a full rate window of the requested 10 Hz
            gcs.set_interval(33, interval_us)            # the ground station stops / slows GLOBAL_POSITION_INT
            t0 = time.monotonic()
            await agent.wait_for(lambda: agent.counters.get("stream_reasserts", 0) >= 1, 8.0, "the re-assert")
            await agent.wait_for(lambda: agent.streams.get(33) == "ok" and agent.watch.state(33, time.monotonic()) == "ok",
                                 8.0, "the stream back")
            return agent, time.monotonic() - t0, sim.call(lambda: sim.core._streams[33].interval)
        finally:
            close(agent, tasks)

    with SimThread(core) as sim:
        gcs = GroundStation(sim.port)
        try:
            agent, dt, interval = asyncio.run(go(sim, gcs))
        finally:
            gcs.close()
    ev = _events(tmp_path)
    names = [e["event"] for e in ev]
    kind = "stream_stale" if interval_us < 0 else "stream_slowed"
    assert kind in names and "stream_reasserted" in names and "stream_restored" in names, [(e["event"], e.get("msg_id") or e.get("msg_ids")) for e in ev]
    assert interval == pytest.approx(0.1)               # the agent's 10 Hz again at the vehicle
    assert dt < 6.0 and agent.unobserved is None


def test_a_stream_that_cannot_be_restored_leaves_the_vehicle_unobserved_and_the_failsafe_brings_it_down(tmp_path):
    """The ground station stops GLOBAL_POSITION_INT and the autopilot refuses to restart it (MAV_RESULT_DENIED
    to every later request for it): no decision is made on the frozen position, the vehicle is unobserved
    after unobserved_s, and the failsafe's RTL lands it; touchdown is then judged on landed_state and the
    armed bit (the stale position says nothing)."""
    from pymavlink.dialects.v20 import ardupilotmega as mav

    core = make_vehicle(preroll_s=BOOTED_S, speedup=20.0)
    sp = StreamWatchParams(reassert_period_s=0.5, unobserved_s=2.0)
    orig = core._commands[mav.MAV_CMD_SET_MESSAGE_INTERVAL]
    locked = {"on": False}

    def interval(p, frame, extra):
        if locked["on"] and int(p[0]) == 33 and p[1] > 0:
            return mav.MAV_RESULT_DENIED
        return orig(p, frame, extra)
    core._commands[mav.MAV_CMD_SET_MESSAGE_INTERVAL] = interval

    async def go(sim, gcs):
        agent = agent_for(sim.port, tmp_path, failsafe=FS, streams=sp)
        tasks = await connected(agent)
        try:
            await agent.launch(30.0)
            locked["on"] = True
            gcs.set_interval(33, -1.0)
            await asyncio.sleep(1.5)                     # past the position's deadline (1 s)
            with pytest.raises(VehicleUnobserved):
                await agent.wait_fresh()                 # a decision's Sense: no decision on the stale position
            with pytest.raises(VehicleUnobserved):
                await agent.wait_for(lambda: False, 20.0, "anything")   # every mission wait ends
            outcome = await asyncio.wait_for(agent.failsafe("vehicle unobserved", label="test"), 60.0)
            return agent, outcome, sim.call(lambda: (sim.core.state.airborne, sim.core.state.armed))
        finally:
            close(agent, tasks)

    with SimThread(core) as sim:
        gcs = GroundStation(sim.port)
        try:
            agent, outcome, (airborne, armed) = asyncio.run(go(sim, gcs))
        finally:
            gcs.close()
    ev = _events(tmp_path)
    names = [e["event"] for e in ev]
    assert "vehicle_unobserved" in names and "decision_waits_for_fresh_data" in names, names
    assert "stream_reassert_failed" in names
    end = [e for e in ev if e["event"] == "failsafe_end"][-1]
    assert outcome == "on_ground" and not airborne and not armed, (outcome, airborne, armed)
    assert set(end["evidence"]["votes"]) == {"landed_state", "disarmed"}, end["evidence"]
