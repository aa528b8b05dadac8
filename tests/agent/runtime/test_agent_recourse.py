"""The agent flies the campaign's mission queue (agent.core.recourse.MissionQueue), on sim_bridge in-process
(real MAVLink over loopback UDP, the real estimator): standalone, a customer refused at launch in a steady
12 m/s wind (against a 12 m/s airframe: no first edge certifies) goes to the end of the queue; the wind drops
to 1 m/s right after that decision (the simulator's field is replaced on its own loop), the next customer flies,
and at its turn the refused one is retried (the estimate the UAV last flew on moved by more than
``[recourse] mean_change_m_s``) and delivered. Before the queue the agent left it undelivered."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import time

import numpy as np
import pytest

from agent.adapters.toml_config import load_model_params
from agent.config import AgentConfig, FailsafeParams, LinkParams, ScenarioParams
from agent.core.scenario import generate_scenario
from agent.runtime.agent import Agent
from bench.winds import KT_PER_M_S, PROFILE_30M, write_sim_config, write_wind_log
from tests.agent.runtime.simthread import SimThread

SPEEDUP = 60.0


def _field(tmp_path, m_s: float, cfg):
    """A steady wind of ``m_s`` at 30 m from 106 deg (no turbulence, gusts or structure: bench.winds)."""
    from sim_bridge.wind.field import TrueWindField
    from sim_bridge.wind.logs import read_wind_log

    kt = m_s * KT_PER_M_S / PROFILE_30M
    series = read_wind_log(write_wind_log(tmp_path / f"wind_{m_s:g}.csv", kt, kt, 0, 106.0))
    return TrueWindField(series, cfg.wind_field, rng=np.random.default_rng(0))


def vehicle(tmp_path, m_s: float, seed: int = 3):
    """sim_bridge's vehicle (ArduPilot profile) in a steady ``m_s`` wind; a 12 m/s airframe (the model's V_A)."""
    from sim_bridge.autopilot.vehicle import MavlinkVehicle
    from sim_bridge.params import load_sim_config
    from sim_bridge.wind.logs import read_wind_log

    cfg = load_sim_config(write_sim_config(tmp_path / "sim.toml", 12.0))
    kt = m_s * KT_PER_M_S / PROFILE_30M
    log = write_wind_log(tmp_path / "wind.csv", kt, kt, 0, 106.0)
    return MavlinkVehicle(cfg, read_wind_log(log), seed=seed, speedup=SPEEDUP, profile="ardupilot"), cfg


def set_wind(sim: SimThread, field) -> None:
    """The vehicle flies in ``field`` from now on (swapped on the simulator's loop, between two steps)."""
    def swap():
        sim.core.field = field
        sim.core._turb = field.turbulence(np.random.default_rng(1))
    sim.call(swap)


def records(path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines()]


@pytest.mark.timeout(120)
def test_a_customer_refused_in_strong_wind_is_retried_after_it_drops_and_delivered(tmp_path):
    sc = generate_scenario(3, 1, seed=2, area_m=600)          # UAV 0: customers 1 and 2, 209 m and 235 m out
    first, second = sc.assignment[0]
    core, simcfg = vehicle(tmp_path, 12.0)
    calm = _field(tmp_path, 1.0, simcfg)
    cfg = AgentConfig(link=LinkParams(heartbeat_timeout_s=2.0, command_timeout_s=1.0),
                      failsafe=FailsafeParams(touchdown_hold_s=1.0, auto_disarm_wait_s=0.5),
                      scenario=ScenarioParams(customers=3, uavs=1, seed=2), flight_log=str(tmp_path / "flight.jsonl"))

    async def fly(sim):
        agent = Agent(cfg, load_model_params(), f"udpout:127.0.0.1:{sim.port}", scenario=sc)
        task = asyncio.create_task(agent.run(connect_timeout_s=20.0))
        while not agent.counters["decisions"] and not task.done():   # the launch decision, in the 12 m/s wind
            await asyncio.sleep(0.01)
        set_wind(sim, calm)
        return agent, await asyncio.wait_for(task, 100.0)

    with SimThread(core) as sim:
        agent, results = asyncio.run(fly(sim))
    ev = records(tmp_path / "flight.jsonl")
    assert [r["customer"] for r in results] == [first, second, first], results
    assert [r["delivered"] for r in results] == [False, True, True], results
    rc = [r for r in ev if r["event"] == "recourse"]
    assert [(r["customer"], r["kind"], r["action"]) for r in rc] == [(first, "first", "deferred"),
                                                                       (first, "deferred", "retry")], rc
    q = next(r for r in ev if r["event"] == "queue")
    assert q["counts"]["refusals"] == 1 and q["counts"]["retried"] == 1 and q["counts"]["retried_delivered"] == 1
    assert agent.exit_code == 0


REFUSED = "not certifiable at launch: no admissible edge [filter]"   # another UAV's launch refusal, as the agent says it


@pytest.mark.timeout(120)
@pytest.mark.parametrize("sorties", [0, 1])
def test_a_delivery_handed_to_a_running_agent_is_flown_and_its_ledger_row_ends_delivered(tmp_path, sorties):
    """A real coordinator and the agent's FleetClient on Zenoh loopback (tcp, scouting off), the real SQLite
    ledger: while the agent (UAV 1) flies its own customer, UAV 0 (a bare FleetClient) refuses its delivery at
    launch; the coordinator hands it to UAV 1 (a new ``assigned`` row), which takes it between sorties and
    delivers it; limited to one sortie, it hands it back (nobody else flies: the truck). Before, the agent's
    customer list was fixed at start: the row stayed ``assigned``."""
    from agent.fleet.client import FleetClient
    from agent.fleet.coordinator import Coordinator, mission_from_scenario
    from tests.agent.fleet.test_zenoh_fleet import make_cfg

    # UAV 0: customer 2; UAV 1: customer 1 (209 m); the truck dwells an hour at its stop (a UAV landed there
    # launches the handed delivery from a stop open through the launch decision)
    sc = generate_scenario(3, 2, seed=2, area_m=600, dwell_s=3600.0)
    (c0,), (c1,) = sc.assignment
    core, _ = vehicle(tmp_path, 1.0)
    fcfg = make_cfg(tmp_path)
    fcfg = dataclasses.replace(fcfg, mission=dataclasses.replace(fcfg.mission, time_scale=SPEEDUP))
    mission = mission_from_scenario(sc, "hand-1")
    d0 = next(d for d, u, _, _ in mission.deliveries if u == 0)
    cfg = AgentConfig(link=LinkParams(heartbeat_timeout_s=2.0, command_timeout_s=1.0),
                      failsafe=FailsafeParams(touchdown_hold_s=1.0, auto_disarm_wait_s=0.5),
                      scenario=ScenarioParams(customers=3, uavs=2, seed=2, uav_index=1, max_sorties=sorties),
                      flight_log=str(tmp_path / "flight.jsonl"))

    async def fly(sim):
        t0 = time.monotonic()
        co = await Coordinator(fcfg, mission, mission_clock=lambda: (time.monotonic() - t0) * SPEEDUP).start()
        u0, u1 = await FleetClient(fcfg, 0).start(), await FleetClient(fcfg, 1).start()
        try:
            await u0.wait_assignment(10.0)
            agent = Agent(cfg, load_model_params(), f"udpout:127.0.0.1:{sim.port}", fleet=u1, scenario=sc)
            task = asyncio.create_task(agent.run(connect_timeout_s=20.0))
            while not agent.counters["decisions"] and not task.done():    # UAV 1 is flying its own sortie
                await asyncio.sleep(0.01)
            u0.report_delivery(d0, "aborted", reason=REFUSED)
            assert await u0.wait_acked(5.0)
            results = await asyncio.wait_for(task, 100.0)
            await asyncio.sleep(0.5)
            return agent, results, co.ledger.rows(mission.mission_id), list(co.handed_back)
        finally:
            await u0.stop()
            await u1.stop()
            await co.stop()

    with SimThread(core) as sim:
        agent, results, rows, handed = asyncio.run(fly(sim))
    state = {(r.delivery_id, r.uav_id): (r.state, r.reason) for r in rows}
    assert state[(d0, 0)] == ("aborted", f"{REFUSED}; handed back to uav 1")
    assert not [r for r in rows if r.state in ("assigned", "in_flight")], rows
    rc = [(r["customer"], r.get("kind"), r["action"]) for r in records(tmp_path / "flight.jsonl")
          if r["event"] == "recourse"]
    if sorties == 0:
        assert handed == [(d0, 0, 1, REFUSED)], handed
        assert [(r["customer"], r["delivered"]) for r in results] == [(c1, True), (c0, True)], results
        assert state[(d0, 1)][0] == "delivered"
        assert rc == [(c0, "handed", "queued"), (c0, "handed", "fly")], rc
    else:
        released = "handed back: not flown by uav 1 (sortie limit 1)"
        assert handed == [(d0, 0, 1, REFUSED), (d0, 1, None, released)], handed
        assert [(r["customer"], r["delivered"]) for r in results] == [(c1, True)], results
        assert state[(d0, 1)] == ("aborted", f"{released}; handed back to the truck")
        assert rc == [(c0, "handed", "queued"), (c0, None, "hand_back")], rc
    assert agent.exit_code == 0
