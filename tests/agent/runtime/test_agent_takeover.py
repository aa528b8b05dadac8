"""Issue 22 item 8: after an agent restart with the vehicle already in the air, the new agent takes it over
and brings it home: a certified return from where it is, else the failsafe RTL. sim_bridge in-process (the
``ardupilot`` profile, a steady wind) on loopback UDP: a first agent launches and flies 400 m out, then its
process "dies" (its link closes without a word; the copter hovers in GUIDED); a second agent runs from the
start. It must never arm or take off (the vehicle is flying), never refuse it, and end with the vehicle on
the ground, disarmed, at the node its log books (the simulator's truth)."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import math
import time

import pytest

from agent.config import FailsafeParams, FlightParams
from sim_bridge.autopilot.vehicle import MavlinkVehicle
from sim_bridge.params import load_sim_config
from tests.agent.runtime.simthread import SimThread, agent_for, close, connected
from tests.sim_bridge.autopilot.test_conformance_ardupilot import constant_series

FS = FailsafeParams(touchdown_hold_s=1.0, auto_disarm_wait_s=0.5)


async def _until(cond, timeout_s, what):
    t_end = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < t_end, f"timed out waiting for {what}"
        await asyncio.sleep(0.02)


def _fly_then_restart(tmp_path, wind_m_s: float, out_m: float, battery_wh: float | None = None):
    core = MavlinkVehicle(load_sim_config(), constant_series(wind_m_s, 270.0), seed=7, speedup=40.0,
                          profile="ardupilot")
    first = tmp_path / "first"
    first.mkdir()

    async def go(sim):
        a = agent_for(sim.port, first, failsafe=FS)
        tasks = await connected(a)
        try:
            await a.launch(30.0)
            await a.goto(out_m, 0.0)
            await _until(lambda: a.ne_of(a.view.lat_deg, a.view.lon_deg)[0] > out_m - 20.0, 60.0, "out there")
        finally:
            close(a, tasks)                        # the first agent dies: no failsafe, no goodbye
        n0 = sim.call(lambda: dict(sim.core.commands_received))
        b = agent_for(sim.port, tmp_path, failsafe=FS, flight=FlightParams(converge_timeout_s=120.0))
        if battery_wh is not None:                 # a pack too small for any certified return
            b.params = dataclasses.replace(b.params, uav=dataclasses.replace(b.params.uav,
                                                                             battery_capacity_wh=battery_wh))
        code_results = await asyncio.wait_for(b.run(connect_timeout_s=20.0), 240.0)
        cmds = sim.call(lambda: {k: c - n0.get(k, 0) for k, c in sim.core.commands_received.items()
                                 if c > n0.get(k, 0)})
        truth = sim.call(lambda: (sim.core.state.n_m, sim.core.state.e_m, sim.core.state.airborne,
                                  sim.core.state.armed))
        return b, code_results, cmds, truth

    with SimThread(core) as sim:
        b, results, cmds, truth = asyncio.run(go(sim))
    ev = [json.loads(x) for x in (tmp_path / "flight.jsonl").read_text().splitlines()]
    return b, results, cmds, truth, ev


def _assert_home_safe(b, results, cmds, truth, ev):
    n, e, airborne, armed = truth
    assert "NAV_TAKEOFF" not in cmds, cmds                          # never a takeoff of a flying vehicle
    assert cmds.get("COMPONENT_ARM_DISARM", 0) <= 3, cmds           # no arm: only the disarm (retries) on the ground
    assert "airborne_at_start" in [r["event"] for r in ev]
    assert not airborne and not armed                                # on the ground, disarmed
    landed = [r for r in ev if r["event"] == "landed"]
    assert landed, [r["event"] for r in ev][-30:]
    node = landed[-1]["node"]
    assert node is not None and math.dist((n, e), b.graph.ne_m[node]) < 15.0, (n, e, node)   # where the log says
    assert results and results[-1]["taken_over"] == "airborne at start" and results[-1]["landed_node"] == node
    assert b.exit_code == 3 and b.left_unsafe is None


@pytest.mark.timeout(300)
def test_a_restarted_agent_takes_over_the_flying_vehicle_and_lands_it_at_a_certified_target(tmp_path):
    b, results, cmds, truth, ev = _fly_then_restart(tmp_path, 2.0, 400.0)
    _assert_home_safe(b, results, cmds, truth, ev)
    plan = next(r for r in ev if r["event"] == "takeover_plan")
    assert plan["converged"] and plan["decision"] is not None, plan
    assert plan["decision"]["target"] in [int(x) for x in b.graph.targets]
    assert "failsafe" not in [r["event"] for r in ev]               # a certified return, not the failsafe
    assert results[-1]["landed_node"] == plan["decision"]["target"]


@pytest.mark.timeout(300)
def test_a_restarted_agent_with_nothing_certifiable_brings_the_flying_vehicle_home_by_rtl(tmp_path):
    """The same restart with a pack too small for any certified return: the failsafe's RTL, to the depot
    (DO_SET_HOME first), landed and booked there."""
    b, results, cmds, truth, ev = _fly_then_restart(tmp_path, 2.0, 400.0, battery_wh=12.0)
    _assert_home_safe(b, results, cmds, truth, ev)
    plan = next(r for r in ev if r["event"] == "takeover_plan")
    assert plan["decision"] is None and not any(c["certified"] for c in plan["candidates"]), plan
    fs = next(r for r in ev if r["event"] == "failsafe")
    assert "no certified return" in fs["reason"] and fs["action"] == "rtl"
    dest = next(r for r in ev if r["event"] == "rtl_destination")
    assert dest["set_home"] and dest["node"] == int(b.scenario.depot)
    assert results[-1]["landed_node"] == int(b.scenario.depot) and results[-1]["failsafe_outcome"] == "on_ground"
