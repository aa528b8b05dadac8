"""The agent flying sim_bridge's ``px4`` profile (PX4 v1.15.4 as recorded) end to end, in PX4's frames (issue 22).

sim_bridge runs in-process (a :class:`VehicleServer` in a thread, real UDP on 127.0.0.1), the agent in the test's
event loop. The profile is held to the recorded PX4 sessions by ``tests/sim_bridge/autopilot/test_conformance_px4.py``:
NAV_TAKEOFF param7 AMSL with param5/6 read as lat/lon, DO_REPOSITION z AMSL whatever the frame, home moving to
every landing point, auto-disarm after landing. ``EKF2_DRAG_CTRL`` is set to 1 on the simulated PX4 (a wind
estimate in WIND_COV, as PX4 gives with fitted drag coefficients); its default 0 gives none.
"""

from __future__ import annotations

import asyncio
import json
import math

import pytest

from agent.adapters.toml_config import load_model_params
from agent.runtime.agent import Agent
from agent.config import AgentConfig, FailsafeParams, FlightParams, LinkParams, ScenarioParams
from sim_bridge.autopilot.vehicle import MavlinkVehicle
from tests.sim_bridge.autopilot.test_mavlink_vehicle import SimThread, sim_config, wind_series

SPEEDUP = 60.0


def px4_vehicle(seed: int = 3) -> MavlinkVehicle:
    core = MavlinkVehicle(sim_config(), wind_series(), seed=seed, speedup=SPEEDUP, profile="px4")
    core._params["EKF2_DRAG_CTRL"].value = 1.0
    core.reposition_targets = []                  # (t_sim, north, east, alt) of every DO_REPOSITION it flies
    fly = core._px4_reposition

    def spy(p, frame, extra):
        r = fly(p, frame, extra)
        g = core._guided_cmd
        if g is not None and g.target_ne_m is not None:
            core.reposition_targets.append((core.sim_time, *g.target_ne_m, g.target_alt_m))
        return r
    core._commands[192] = spy
    return core


def fly(tmp_path, sorties: int, between=None, timeout_s: float = 240.0, battery=None, second_nearest=False,
        customers=None, setup_core=None):
    """Fly ``sorties`` against an in-process px4 vehicle; ``between(core, sim, agent)`` runs after each sortie;
    ``customers(agent)`` picks the customers to fly, ``setup_core(core)`` changes the vehicle before it starts."""
    core = px4_vehicle()
    if setup_core is not None:
        setup_core(core)
    with SimThread(core) as sim:
        # stream_timeout_s 1 s of wall time (60 s of vehicle time), not 3: PX4 sends no WIND_COV on the ground, so
        # the agent waits for it twice before flying without it (the requested streams arrive within a vehicle second)
        cfg = AgentConfig(link=LinkParams(heartbeat_timeout_s=2.0, stream_timeout_s=1.0),
                          flight=FlightParams(converge_timeout_s=120.0),
                          # touchdown evidence held 1 s of wall time, not 3 (the rule is test_agent_touchdown's)
                          failsafe=FailsafeParams(touchdown_hold_s=1.0),
                          scenario=ScenarioParams(max_sorties=sorties), flight_log=str(tmp_path / "flight.jsonl"),
                          **({"battery": battery} if battery is not None else {}))
        agent = Agent(cfg, load_model_params(), f"udpout:127.0.0.1:{sim.port}")
        if second_nearest:
            # both sorties to the scenario's two customers nearest the depot (one pack, no swap): the second
            # sortie must stay certifiable on what the first left, whatever the machine's load did to the
            # first one's hover times (after a 2.6 km first sortie it had 28-31 % left and was refused)
            pool = [int(c) for a in agent.scenario.assignment for c in a]
            near = sorted(pool, key=lambda c: math.dist((0.0, 0.0), agent.graph.ne_m[c]))[:2]
            agent.customers = near
        if customers is not None:
            agent.customers = customers(agent)
        if between is not None:
            real = agent.fly_sortie

            async def fly_sortie(c, node):
                r = await real(c, node)
                between(core, sim, agent)
                return r
            agent.fly_sortie = fly_sortie
        results = asyncio.run(asyncio.wait_for(agent.run(connect_timeout_s=20.0), timeout_s))
        truth = sim.call(lambda: (core.state, core.home_ne, list(core.reposition_targets), list(core.command_log)))
    log = [json.loads(x) for x in (tmp_path / "flight.jsonl").read_text().splitlines()]
    return agent, results, truth, log


@pytest.mark.timeout(300)
def test_one_sortie_on_px4_delivered_landed_on_the_node_disarmed_and_booked_there(tmp_path):
    agent, results, (st, home, targets, cmds), log = fly(tmp_path, 1)
    assert agent.autopilot_name() == "px4" and not agent.failsafe_reasons, agent.failsafe_reasons
    assert len(results) == 1 and results[0]["delivered"], results
    r = results[0]
    node = r["landed_node"]
    here = (st.n_m, st.e_m)
    d_truth = math.dist(here, agent.graph.ne_m[node])
    assert not st.armed and not st.airborne                        # on the ground, disarmed (PX4's auto-disarm)
    assert d_truth <= 2.0, f"landed {d_truth:.2f} m from node {node}"
    assert r["at_node"] == node and r["at_node_dist_m"] <= 2.0, r  # the log books where it really landed
    ev = {e["event"] for e in log}
    assert {"mission_origin", "takeoff_started", "land_hold", "landed", "autopilot_event"} <= ev
    # PX4's frames: takeoff param7 AMSL with NaN lat/lon, every reposition in GLOBAL_INT at home AMSL + cruise
    tk = [c for c in cmds if c[2] == "NAV_TAKEOFF"]
    assert tk and all(c[3] == 0 for c in tk)
    assert targets and all(abs(t[3] - agent.cfg.flight.cruise_alt_m) < 0.5 for t in targets), targets[:3]
    assert any(e["event"] == "autopilot_event" and e["name"] == "commander_landing_detected" for e in log)
    assert agent.exit_code == 0


@pytest.mark.timeout(300)
def test_two_sorties_home_moved_to_a_truck_stop_the_frame_is_not_re_based(tmp_path):
    """After sortie 1, PX4's home moves 1.2 km (as it moves to every landing point): sortie 2 still flies to the
    mission's nodes in the depot's frame, and its landing is booked where the vehicle really is."""
    moved = {}

    def move_home(core, sim, agent):
        if not moved:
            far = max(range(len(agent.graph.ne_m)), key=lambda k: math.dist((0, 0), agent.graph.ne_m[k]))
            ne = tuple(float(x) for x in agent.graph.ne_m[far])
            f = min(1200.0 / max(math.hypot(*ne), 1.0), 1.0)
            moved["home"] = (ne[0] * f, ne[1] * f)
            moved["t"] = sim.call(lambda: core.sim_time)

            def set_home():
                core.home_ne = moved["home"]
                core._home_locked = True           # as after a DO_SET_HOME: it stays there
            sim.call(set_home)

    # a percent trusted to 2 % (a pack with a current sensor would give that): the second sortie is certifiable
    from agent.config import BatteryParams
    agent, results, (st, home, targets, cmds), log = fly(tmp_path, 2, between=move_home, timeout_s=280.0,
                                                         battery=BatteryParams(percent_error_frac=0.02),
                                                         second_nearest=True)
    assert not agent.failsafe_reasons, agent.failsafe_reasons
    assert moved and math.dist(home, moved["home"]) < 1e-6
    assert len(results) == 2 and results[1]["delivered"], results
    nodes = [tuple(map(float, p)) for p in agent.graph.ne_m]
    later = [t for t in targets if t[0] > moved["t"]]
    assert later, "no reposition after home moved"
    for t in later:                                # every target is a mission node in the depot's frame
        assert min(math.dist((t[1], t[2]), p) for p in nodes) < 1.5, t
    origins = [e for e in log if e["event"] == "mission_origin"]
    assert len(origins) == 1                        # latched once
    r = results[-1]
    assert not st.armed and math.dist((st.n_m, st.e_m), agent.graph.ne_m[r["landed_node"]]) <= 2.0
    assert r["at_node"] == r["landed_node"] and r["at_node_dist_m"] <= 2.0, r
