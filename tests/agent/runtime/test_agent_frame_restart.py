"""One mission frame after a restart (issue 22 item 2): a companion flew the vehicle from the depot to a truck
stop and landed there (PX4 then reports home at the stop, ArduCopter moved it there when it armed), and was
killed before its run ended. The restarted agent's frame is still the depot's: from the interrupted run's
``mission_origin`` in the flight log, or from ``[scenario] depot_lat_lon_deg``; never the current
HOME_POSITION. Both sim_bridge profiles, in-process (real UDP on 127.0.0.1), the agents in the test's loop."""

from __future__ import annotations

import asyncio
import json
import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from agent.adapters.toml_config import load_model_params
from agent.config import AgentConfig, FailsafeParams, LinkParams, ScenarioParams
from agent.runtime.agent import Agent
from agent.runtime.frame import last_run_origin, start_node
from agent.runtime.preflight import PreflightBlocked
from sim_bridge.autopilot.vehicle import MavlinkVehicle
from tests.sim_bridge.autopilot.test_mavlink_vehicle import SimThread, sim_config, wind_series


def _agent(log_path, port, depot=()) -> Agent:
    # PX4 sends no WIND_COV on the ground: each of the 4 connections waits twice stream_timeout_s for it (1 s of
    # wall time is 120 s of vehicle time here; every other requested stream arrives within a vehicle second)
    cfg = AgentConfig(link=LinkParams(heartbeat_timeout_s=2.0, stream_timeout_s=1.0),
                      failsafe=FailsafeParams(touchdown_hold_s=1.0),    # 1 s, not 3: the landing, not its rule
                      scenario=ScenarioParams(depot_lat_lon_deg=depot),
                      flight_log=str(log_path))
    return Agent(cfg, load_model_params(), f"udpout:127.0.0.1:{port}")


async def _connect(a: Agent):
    a._tick = asyncio.Event()
    a.link = await a.vlink.open(a.mavlink_spec, a.on_message)
    hb = asyncio.create_task(a.heartbeat_task())
    await a.sync_vehicle(20.0)
    return hb


async def _first_run_lands_at_the_stop(log_path, port, stop: int) -> tuple[float, float]:
    """Run 1, interrupted: its run began (the ``start`` record run() writes first), it latched the depot,
    flew to the truck stop, landed there (ArduCopter: armed there once more, it moves home to where it arms; PX4
    moved it at the landing) and disarmed, and was killed (no ``end`` record)."""
    a = _agent(log_path, port)
    a.log.write({"event": "start", "uav": a.uav_id})
    hb = await _connect(a)
    try:
        await a.wait_ready()
        await a.launch(a.cfg.flight.cruise_alt_m)
        await a.safe(lambda: a.goto(*a.graph.ne_m[stop]))
        await a.wait_flight(lambda: a._dist_to(stop) <= a.cfg.flight.acceptance_radius_m, 600.0, "the stop")
        await a.hold_over(stop)
        await a.safe(lambda: a.command(mav.MAV_CMD_NAV_LAND, (0, 0, 0, math.nan, 0, 0, 0), name="land"))
        await a.wait_touchdown(a.cfg.flight.land_timeout_s, "landing")
        await a.disarm_on_ground()
        if a.autopilot_name() != "px4":         # PX4 moved home at the landing; ArduCopter moves it when it arms
            await a.safe(lambda: a.set_mode("guided"))
            await a.safe(lambda: a.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, (1, 0, 0, 0, 0, 0, 0), name="arm"))
            await a.wait_for(lambda: a.view.armed, 10.0, "armed")
            await a.disarm_on_ground()
        return a.origin
    finally:
        hb.cancel()
        a.link.close()
        a.log.close()              # killed: nothing more is written, no "end"


async def _restarted(log_path, port, depot=()):
    a = _agent(log_path, port, depot)
    hb = await _connect(a)
    try:
        await a.wait_for(lambda: a.view.home is not None and math.isfinite(a.view.lat_deg), 10.0, "position")
        here = a.ne_of(a.view.lat_deg, a.view.lon_deg)
        home = a.ne_of(*a.view.home)
        try:
            node = start_node(a)
        except PreflightBlocked as exc:
            node = exc
        return a, here, home, node
    finally:
        hb.cancel()
        a.link.close()
        a.log.close()


@pytest.mark.timeout(300)
@pytest.mark.parametrize("profile", ["ardupilot", "px4"])
def test_a_restarted_agent_keeps_the_depots_frame_after_a_landing_at_a_truck_stop(tmp_path, profile):
    core = MavlinkVehicle(sim_config(), wind_series(), seed=3, speedup=120.0, profile=profile)
    log1 = tmp_path / "flight.jsonl"
    with SimThread(core) as sim:
        probe = _agent(tmp_path / "probe.jsonl", sim.port)
        stops = [int(k) for k in probe.graph.targets if int(k) != int(probe.scenario.depot)]
        stop = min(stops, key=lambda k: math.dist((0.0, 0.0), probe.graph.ne_m[k]))
        stop_ne = tuple(float(x) for x in probe.graph.ne_m[stop])
        depot = asyncio.run(asyncio.wait_for(_first_run_lands_at_the_stop(log1, sim.port, stop), 240.0))
        st, home_ne = sim.call(lambda: (core.state, core.home_ne))
        assert not st.armed and not st.airborne
        assert math.dist((st.n_m, st.e_m), stop_ne) < 3.0 and math.dist(home_ne, stop_ne) < 3.0, (st, home_ne)
        # restarted on the same flight log (the interrupted run's origin), and on a declared depot
        carried = asyncio.run(asyncio.wait_for(_restarted(log1, sim.port), 60.0))
        declared = asyncio.run(asyncio.wait_for(_restarted(tmp_path / "flight2.jsonl", sim.port, depot), 60.0))
        # a depot declared 1.1 km off: the vehicle stands on no launch node of that frame, a preflight blocker
        wrong = asyncio.run(asyncio.wait_for(_restarted(tmp_path / "flight3.jsonl", sim.port,
                                                        (depot[0] + 0.01, depot[1])), 60.0))
    assert isinstance(wrong[3], PreflightBlocked) and "from the nearest launch node" in str(wrong[3]), wrong[3]
    for a, here, home, node in (carried, declared):
        assert a.origin == pytest.approx(depot, abs=1e-9), (a.origin, depot)
        assert math.dist(home, stop_ne) < 3.0          # the autopilot's home is at the stop ...
        assert math.dist(here, stop_ne) < 3.0, here    # ... and the vehicle stands on the stop in the depot's frame
        assert node == stop                            # the first sortie launches from there
    origins = [json.loads(x) for x in log1.read_text().splitlines() if '"mission_origin"' in x]
    assert [r["from"] for r in origins] == ["HOME_POSITION", "interrupted run"]
    assert carried[0].origin_from == "interrupted run" and declared[0].origin_from == "config"


def test_the_last_runs_origin_carries_over_only_when_the_vehicle_may_be_away_from_the_depot(tmp_path):
    log = tmp_path / "f.jsonl"
    rec = lambda **kw: json.dumps(kw) + "\n"                                                   # noqa: E731
    log.write_text(rec(event="start") + rec(event="mission_origin", lat=1.0, lon=2.0) + rec(event="landed", node=0)
                   + rec(event="end"))
    assert last_run_origin(log, 0) is None                           # ended at the depot: latched afresh
    with log.open("a") as fh:
        fh.write(rec(event="start") + rec(event="mission_origin", lat=5.0, lon=6.0) + rec(event="landed", node=12)
                 + rec(event="end"))
    assert last_run_origin(log, 0) == (5.0, 6.0, "last run ended at node 12")   # ended at a truck stop
    with log.open("a") as fh:
        fh.write(rec(event="start") + rec(event="mission_origin", lat=3.0, lon=4.0) + '{"event": "decis')
    assert last_run_origin(log, 0) == (3.0, 4.0, "interrupted run")  # killed mid-record
    with log.open("a") as fh:
        fh.write("\n" + rec(event="start"))
    assert last_run_origin(log, 0) is None                           # killed before it latched one
    assert last_run_origin(tmp_path / "none.jsonl") is None
