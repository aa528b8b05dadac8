"""Issue 22 item 2: an RTL lands at the depot (or the open return target), not wherever the autopilot's home
happens to be. sim_bridge in-process (the ``ardupilot`` and ``px4`` profiles) on loopback UDP; a ground-station
pymavlink script on its own socket moves the autopilot's home 300 m east (as ArduCopter's arming at a truck
stop, or PX4's landing there, does). The agent's failsafe must set the return point (DO_SET_HOME) and book the
landing where the vehicle really is (the simulator's truth)."""

from __future__ import annotations

import asyncio
import json
import math
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from agent.config import FailsafeParams, FlightParams, LinkParams
from tests.agent.runtime.simthread import BOOTED_S, GroundStation, SimThread, agent_for, close, connected, make_vehicle

FS = FailsafeParams(touchdown_hold_s=1.0, auto_disarm_wait_s=0.5)


async def _until(cond, timeout_s, what):
    t_end = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < t_end, f"timed out waiting for {what}"
        await asyncio.sleep(0.02)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("profile", ["ardupilot", "px4"])
def test_failsafe_rtl_sets_the_depot_as_home_and_books_the_real_landing(tmp_path, profile):
    core = make_vehicle(preroll_s=BOOTED_S, profile=profile, speedup=40.0)

    async def go(sim, gcs):
        # stream_timeout_s 1 s (40 s of vehicle time), not 3: px4 sends no WIND_COV on the ground, waited for twice
        agent = agent_for(sim.port, tmp_path, failsafe=FS, flight=FlightParams(rtl_timeout_s=90.0),
                          link=LinkParams(heartbeat_timeout_s=2.0, command_timeout_s=0.5, stream_timeout_s=1.0))
        tasks = await connected(agent)
        try:
            await agent.launch(30.0)
            await agent.goto(300.0, 0.0)
            await _until(lambda: agent.ne_of(agent.view.lat_deg, agent.view.lon_deg)[0] > 150.0, 30.0, "150 m out")
            lat, lon = agent.latlon_of(0.0, 300.0)                   # the ground station's home: 300 m east
            gcs.send(mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_DO_SET_HOME, 0, 0, 0, 0, math.nan,
                                                      lat, lon, agent.alt_ref_msl_m()))
            await _until(lambda: sim.call(lambda: math.hypot(sim.core.home_ne[0], sim.core.home_ne[1] - 300.0)) < 5.0,
                         10.0, "the vehicle's home moved east")
            outcome = await asyncio.wait_for(agent.failsafe("test: stop", label="stop requested"), 100.0)
            truth = sim.call(lambda: (sim.core.state.n_m, sim.core.state.e_m, sim.core.state.airborne,
                                      sim.core.state.armed))
            return agent, outcome, truth
        finally:
            close(agent, tasks)

    with SimThread(core) as sim:
        gcs = GroundStation(sim.port)
        try:
            agent, outcome, (n, e, airborne, armed) = asyncio.run(go(sim, gcs))
        finally:
            gcs.close()
    ev = [json.loads(x) for x in (tmp_path / "flight.jsonl").read_text().splitlines()]
    depot = int(agent.scenario.depot)
    dep_n, dep_e = agent.graph.ne_m[depot]
    assert outcome == "on_ground" and not airborne and not armed
    # the vehicle landed at the depot (the simulator's truth), not at the ground station's home 300 m east
    assert math.hypot(n - dep_n, e - dep_e) < 15.0, (n, e)
    dest = [r for r in ev if r["event"] == "rtl_destination"]
    assert dest and dest[0]["set_home"] is True and dest[0]["node"] == depot, dest
    landed = [r for r in ev if r["event"] == "landed"]
    assert landed and landed[-1]["node"] == depot and landed[-1]["dist_m"] < 15.0, landed
    assert agent.landed_node() == depot
