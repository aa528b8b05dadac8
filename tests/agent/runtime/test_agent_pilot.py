"""Issue 26.2: mode awareness beside a pilot. sim_bridge in-process (ardupilot profile) on loopback UDP; a
ground-station pymavlink script on its own socket changes modes as a GCS (or a pilot's switch) does."""

from __future__ import annotations

import asyncio
import json
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from agent.config import FailsafeParams, FlightParams, PilotParams
from agent.runtime.pilot import MODE_SETS, ModeWatch
from tests.agent.runtime.simthread import (BOOTED_S, TWO_LEGS, GroundStation, SimThread, agent_for, close, connected,
                                           make_vehicle)

GUIDED, LOITER, RTL, LAND = 4, 5, 6, 9
FS = FailsafeParams(touchdown_hold_s=1.0, auto_disarm_wait_s=0.5, reassert_period_s=1.0)


def _events(tmp_path):
    return [json.loads(x) for x in (tmp_path / "flight.jsonl").read_text().splitlines()]


async def _until(cond, timeout_s, what):
    """The test's own wait (agent.wait_for would raise the agent's PilotTakeover in the test's task)."""
    t_end = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < t_end, f"timed out waiting for {what}"
        await asyncio.sleep(0.02)


def _agent_commands(sim, n0=0):
    """(t_sim, command name) the vehicle received from the agent (not from the ground station, sysid 255)."""
    return [(t, name) for t, src, name, _ in list(sim.core.command_log)[n0:] if src[0] != 255]


def test_mode_watch_knows_its_own_modes_and_a_pilots():
    w = ModeWatch(PilotParams(takeover_grace_s=2.0))
    assert w.observe(LOITER, True, 0.0) is None               # nothing commanded yet: no judgement
    w.before_command(mav.MAV_CMD_DO_SET_MODE, (1, GUIDED, 0, 0, 0, 0, 0), now=1.0)
    assert w.observe(LOITER, True, 1.5) is None               # the old mode may still show (grace)
    w.observe(GUIDED, True, 2.0)
    assert w.observe(GUIDED, False, 3.0) is None
    assert w.observe(LOITER, False, 3.5) is None              # disarmed: a mode change is nobody's takeover
    assert w.observe(LOITER, True, 10.0) == "takeover" and w.active
    assert w.observe(RTL, True, 11.0) is None and w.active    # still the pilot's
    assert w.observe(GUIDED, True, 12.0) == "handback" and not w.active
    w.before_command(mav.MAV_CMD_NAV_RETURN_TO_LAUNCH, (0,) * 7, now=20.0)
    assert w.observe(LAND, True, 30.0) is None                # RTL ends in LAND by itself
    px4 = ModeWatch(PilotParams(), autopilot=lambda: "px4")
    px4.before_command(mav.MAV_CMD_NAV_TAKEOFF, (0,) * 7, now=0.0)
    assert px4.observe(next(iter(MODE_SETS["px4"]["land"])), True, 10.0) == "takeover"


@pytest.mark.timeout(90)
def test_a_cancelled_failsafe_rtl_is_re_asserted_and_a_pilot_is_never_fought(tmp_path):
    """The failsafe's RTL is under way 400 m out. A client selects GUIDED (the RTL is cancelled, the copter
    hovers): the agent re-asserts RTL within seconds (old code: waited for a touchdown that never came).
    Then a pilot selects LOITER: the agent sends nothing for as long as the pilot holds it; the pilot
    selects LAND and the vehicle comes down: the failsafe ends on the ground."""
    core = make_vehicle(preroll_s=BOOTED_S, speedup=20.0)

    async def go(sim, gcs):
        agent = agent_for(sim.port, tmp_path, failsafe=FS, flight=FlightParams(rtl_timeout_s=60.0))
        tasks = await connected(agent)
        try:
            await agent.launch(30.0)
            await agent.goto(500.0, 0.0)
            await _until(lambda: agent.view.lat_deg > 0 and agent.ne_of(agent.view.lat_deg,
                                                                                 agent.view.lon_deg)[0] > 400.0,
                                 30.0, "400 m out")
            out = {}

            async def ground_station():
                await _until(lambda: agent.view.custom_mode == RTL, 10.0, "RTL")
                gcs.set_mode(GUIDED)                                 # another client cancels the RTL
                await _until(lambda: agent.counters.get("failsafe_reasserts", 0) >= 1, 10.0, "re-assert")
                await _until(lambda: agent.view.custom_mode == RTL, 10.0, "RTL again")
                out["reasserted_t"] = time.monotonic()
                gcs.set_mode(LOITER)                                 # a pilot takes it
                await _until(lambda: agent.view.custom_mode == LOITER, 10.0, "LOITER")
                n0 = sim.call(lambda: len(sim.core.command_log))
                await asyncio.sleep(1.5)                             # 30 s of vehicle time with the pilot
                out["during_pilot"] = sim.call(lambda: _agent_commands(sim, n0))
                out["alt_with_pilot"] = agent.view.rel_alt_m
                gcs.set_mode(LAND)                                   # the pilot lands it
            gs = asyncio.create_task(ground_station())
            try:
                outcome = await asyncio.wait_for(agent.failsafe("test: cancelled", label="test"), 80.0)
            finally:
                gs.cancel()
            truth = sim.call(lambda: (sim.core.state.airborne, sim.core.state.armed))
            return agent, outcome, out, truth
        finally:
            close(agent, tasks)

    with SimThread(core) as sim:
        gcs = GroundStation(sim.port)
        try:
            agent, outcome, out, (airborne, armed) = asyncio.run(go(sim, gcs))
        finally:
            gcs.close()
    ev = _events(tmp_path)
    cancelled = [e for e in ev if e["event"] == "failsafe_cancelled"]
    assert cancelled[0]["action"] == "reassert" and cancelled[0]["mode"] == GUIDED, cancelled
    assert any(e["action"] == "pilot" and e["mode"] == LOITER for e in cancelled), cancelled
    assert out["during_pilot"] == [], out["during_pilot"]           # never fought the pilot
    assert out["alt_with_pilot"] > 10.0
    assert outcome == "on_ground" and not airborne and not armed
    assert "rtl (test, re-asserted)" in [e.get("call") for e in ev if e["event"] == "failsafe_commanded"]


@pytest.mark.timeout(200)
def test_a_pilot_takeover_mid_sortie_is_never_fought_and_the_hand_back_resumes_certified(tmp_path):
    """Flying a leg, a pilot selects LOITER and holds the copter for 3 s wall (120 s vehicle time, twice the
    headway window): the agent sends nothing, logs the takeover, keeps certifying the return, and does not
    read the hold as a headway fault. The pilot selects GUIDED: the agent re-plans from where the vehicle is,
    certifies, and resumes the delivery (old code: flew to a certified return target and landed, the parcel
    still on board); the run ends with the parcel delivered and the vehicle on the ground, disarmed."""
    core = make_vehicle(preroll_s=BOOTED_S, speedup=40.0)

    async def go(sim, gcs):
        agent = agent_for(sim.port, tmp_path, failsafe=FS, flight=FlightParams(converge_timeout_s=120.0),
                          pilot=PilotParams(certify_period_s=0.5, takeover_grace_s=0.3), scenario=TWO_LEGS)
        out = {}

        async def pilot():
            await _until(lambda: agent.counters["decisions"] >= 2 and agent._goto_node is not None
                                 and agent.view.rel_alt_m > 20.0, 120.0, "a leg in flight")
            gcs.set_mode(LOITER)
            await _until(lambda: agent.pilot.active, 10.0, "the takeover")
            n0 = sim.call(lambda: len(sim.core.command_log))
            out["status"] = __import__("agent.runtime.status_line", fromlist=["x"]).status_text(agent)
            await asyncio.sleep(3.0)
            out["during_pilot"] = sim.call(lambda: _agent_commands(sim, n0))
            gcs.set_mode(GUIDED)
        task = asyncio.create_task(pilot())
        try:
            await asyncio.wait_for(agent.run(connect_timeout_s=20.0), 180.0)
        finally:
            task.cancel()
        truth = sim.call(lambda: (sim.core.state.airborne, sim.core.state.armed))
        return agent, out, truth

    with SimThread(core) as sim:
        gcs = GroundStation(sim.port)
        try:
            agent, out, (airborne, armed) = asyncio.run(go(sim, gcs))
        finally:
            gcs.close()
    ev = _events(tmp_path)
    names = [e["event"] for e in ev]
    assert "pilot_takeover" in names and "pilot_handback" in names and "pilot_resume" in names, names
    assert out["during_pilot"] == [], out["during_pilot"]
    assert "PILOT (mode 5" in out["status"], out["status"]
    assert "no_headway" not in names and not agent.failsafe_reasons, agent.failsafe_reasons
    assert any(e["event"] == "pilot_certify" and "certified" in e for e in ev)
    check = [e for e in ev if e["event"] == "pilot_resume_check"]
    assert check and check[0]["resume"] is not None, check
    assert "takeoff_skipped" in names, names               # the resumed sortie starts in the air
    r = agent.results[-1]
    assert r["pilot"] == "handed back, delivery resumed" and r["delivered"], r
    assert r["resumed_at_node"] == check[0]["resume"], r
    # after the hand-back the agent commanded again (GUIDED legs), and never a takeoff in the air
    assert not airborne and not armed and agent.exit_code == 0, agent.exit_code


@pytest.mark.timeout(200)
def test_a_pilot_who_lands_and_disarms_ends_the_sortie_where_the_vehicle_is(tmp_path):
    core = make_vehicle(preroll_s=BOOTED_S, speedup=40.0)

    async def go(sim, gcs):
        agent = agent_for(sim.port, tmp_path, failsafe=FS, flight=FlightParams(converge_timeout_s=120.0),
                          pilot=PilotParams(takeover_grace_s=0.3))

        async def pilot():
            await _until(lambda: agent.counters["decisions"] >= 2 and agent._goto_node is not None
                                 and agent.view.rel_alt_m > 20.0, 120.0, "a leg in flight")
            gcs.set_mode(LOITER)
            await _until(lambda: agent.pilot.active, 10.0, "the takeover")
            gcs.set_mode(LAND)
        task = asyncio.create_task(pilot())
        try:
            await asyncio.wait_for(agent.run(connect_timeout_s=20.0), 180.0)
        finally:
            task.cancel()
        return agent, sim.call(lambda: (sim.core.state.airborne, sim.core.state.armed))

    with SimThread(core) as sim:
        gcs = GroundStation(sim.port)
        try:
            agent, (airborne, armed) = asyncio.run(go(sim, gcs))
        finally:
            gcs.close()
    names = [e["event"] for e in _events(tmp_path)]
    assert "pilot_landed" in names and "failsafe" not in names, names
    r = agent.results[-1]
    assert r["pilot"] == "the pilot landed" and not r["delivered"], r
    assert not airborne and not armed and agent.exit_code == 3


@pytest.mark.timeout(200)
def test_a_pilot_keeping_control_past_the_timeout_ends_the_agents_part_cleanly(tmp_path):
    """The pilot holds LOITER and never hands back: after pilot_timeout_s the run ends (exit 6: the vehicle is
    the pilot's, airborne), the agent having sent nothing since the takeover."""
    core = make_vehicle(preroll_s=BOOTED_S, speedup=40.0)

    async def go(sim, gcs):
        agent = agent_for(sim.port, tmp_path, failsafe=FS, flight=FlightParams(converge_timeout_s=120.0),
                          pilot=PilotParams(takeover_grace_s=0.3, pilot_timeout_s=2.0))
        out = {}

        async def pilot():
            await _until(lambda: agent.counters["decisions"] >= 2 and agent._goto_node is not None
                         and agent.view.rel_alt_m > 20.0, 120.0, "a leg in flight")
            gcs.set_mode(LOITER)
            await _until(lambda: agent.pilot.active, 10.0, "the takeover")
            out["n0"] = sim.call(lambda: len(sim.core.command_log))
        task = asyncio.create_task(pilot())
        try:
            await asyncio.wait_for(agent.run(connect_timeout_s=20.0), 180.0)
        finally:
            task.cancel()
        after = sim.call(lambda: _agent_commands(sim, out["n0"]))
        return agent, after, sim.call(lambda: (sim.core.state.airborne, sim.core.mode))

    with SimThread(core) as sim:
        gcs = GroundStation(sim.port)
        try:
            agent, after, (airborne, mode) = asyncio.run(go(sim, gcs))
        finally:
            gcs.close()
    names = [e["event"] for e in _events(tmp_path)]
    assert "pilot_kept_control" in names and "failsafe" not in names, names
    assert after == [] and airborne and mode == LOITER, (after, airborne, mode)
    assert agent.results[-1]["pilot"] == "a pilot kept control" and agent.exit_code == 6


@pytest.mark.timeout(200)
def test_a_hand_back_after_the_delivery_returns_to_a_certified_target(tmp_path):
    """The parcel is delivered; on a return leg a pilot selects LOITER, then GUIDED: nothing is left to
    resume, so the agent re-plans from where the vehicle is and flies to a certified return target (the
    'else return' of the hand-back), lands and disarms."""
    core = make_vehicle(preroll_s=BOOTED_S, speedup=40.0)

    async def go(sim, gcs):
        agent = agent_for(sim.port, tmp_path, failsafe=FS, flight=FlightParams(converge_timeout_s=120.0),
                          pilot=PilotParams(certify_period_s=0.5, takeover_grace_s=0.3), scenario=TWO_LEGS)

        async def pilot():
            await _until(lambda: agent._sortie is not None and agent._sortie.delivered
                         and agent._goto_node is not None and agent.view.rel_alt_m > 20.0
                         and agent._dist_to(agent._goto_node) > 150.0, 150.0, "a return leg")
            gcs.set_mode(LOITER)
            await _until(lambda: agent.pilot.active, 10.0, "the takeover")
            # past sim_bridge's 3 s (wall) retry window: an identical DO_REPOSITION re-sent sooner is taken
            # for a retry of the one before the takeover and not flown (ArduCopter flies every COMMAND_INT)
            await asyncio.sleep(3.5)
            gcs.set_mode(GUIDED)
        task = asyncio.create_task(pilot())
        try:
            await asyncio.wait_for(agent.run(connect_timeout_s=20.0), 180.0)
        finally:
            task.cancel()
        return agent, sim.call(lambda: (sim.core.state.airborne, sim.core.state.armed))

    with SimThread(core) as sim:
        gcs = GroundStation(sim.port)
        try:
            agent, (airborne, armed) = asyncio.run(go(sim, gcs))
        finally:
            gcs.close()
    ev = _events(tmp_path)
    names = [e["event"] for e in ev]
    assert "pilot_handback" in names and "pilot_resume" in names, names
    check = [e for e in ev if e["event"] == "pilot_resume_check"]
    assert check and check[0]["resume"] is None, check     # nothing to resume: the return
    r = agent.results[-1]
    assert r.get("pilot") == "handed back" and r["delivered"] and r["landed_node"] == r["diverted"], (r, names)
    assert "takeoff_skipped" not in names
    assert not airborne and not armed and agent.exit_code == 0, agent.exit_code
