"""The launch against sim_bridge's ``ardupilot`` profile (loopback UDP, a real subprocess): ArduCopter disarms an
armed copter that has not taken off after DISARM_DELAY (10 s of vehicle time) and then answers NAV_TAKEOFF with
FAILED. A loaded companion (here: 1 s of wall time, 40 s of vehicle time, between the arm ACK and NAV_TAKEOFF)
meets it; the agent re-arms and takes off again (bounded, logged), and without retries it ends in the failsafe."""

from __future__ import annotations

import asyncio
import json

import pytest

from agent.adapters.toml_config import load_model_params
from agent.cli.replay import replay
from agent.runtime.agent import Agent
from agent.config import AgentConfig, FailsafeParams, FlightParams, LinkParams, ScenarioParams
from tests.agent.runtime.simproc import running_sim

# touchdown evidence held 1 s of wall time, not 3 (40 vehicle seconds at 40x); the hold rule is test_agent_touchdown's
FS = FailsafeParams(touchdown_hold_s=1.0)
CLOSE = dict(customers=6, seed=4)   # UAV 0's first customer 0.77 km out (seed 0's: 2.6 km): the launch, not distance


def _fly(tmp_path, port, takeoff_retries):
    cfg = AgentConfig(link=LinkParams(heartbeat_timeout_s=2.0, command_timeout_s=1.0),
                      flight=FlightParams(converge_timeout_s=120.0, takeoff_retries=takeoff_retries),
                      scenario=ScenarioParams(max_sorties=1, **CLOSE), failsafe=FS,
                      flight_log=str(tmp_path / "flight.jsonl"))
    agent = Agent(cfg, load_model_params(), f"udpout:127.0.0.1:{port}")
    command, stalled = agent.command, {"n": 0}

    async def stall_after_the_first_arm(*a, **kw):
        r = await command(*a, **kw)
        if kw.get("name") == "arm" and stalled["n"] == 0:
            stalled["n"] += 1
            await asyncio.sleep(1.0)          # the companion is busy: DISARM_DELAY passes on the vehicle
        return r
    agent.command = stall_after_the_first_arm
    results = asyncio.run(asyncio.wait_for(agent.run(connect_timeout_s=20.0), 200.0))
    return agent, results, [json.loads(x) for x in (tmp_path / "flight.jsonl").read_text().splitlines()]


@pytest.mark.timeout(240)
def test_auto_disarm_before_takeoff_is_re_armed_and_the_sortie_flown(tmp_path):
    with running_sim(2 * 3600, extra=("--profile", "ardupilot")) as port:
        agent, results, log = _fly(tmp_path, port, takeoff_retries=5)
    retries = [r for r in log if r["event"] == "takeoff_retry"]
    assert retries and retries[0]["why"].startswith("takeoff: MAV_RESULT 4"), retries   # FAILED: disarmed meanwhile
    assert "Takeoff: arm first" in retries[0]["why"]                                 # with the autopilot's reason
    assert not agent.failsafe_reasons and agent.exit_code in (0, 5), agent.failsafe_reasons   # 5: refused, safe
    assert len(results) == 1 and results[0]["outcome"] in ("success", "safe_abort"), results
    assert "failsafe" not in results[0]
    n, diffs = replay(tmp_path / "flight.jsonl", None, None)
    assert n > 0 and not diffs, diffs[:2]


@pytest.mark.timeout(240)
def test_without_takeoff_retries_the_same_launch_ends_in_the_failsafe(tmp_path):
    """The check above can fail: with ``takeoff_retries = 0`` the refused takeoff ends the run (exit 3)."""
    with running_sim(2 * 3600, extra=("--profile", "ardupilot")) as port:
        agent, results, log = _fly(tmp_path, port, takeoff_retries=0)
    assert not [r for r in log if r["event"] == "takeoff_retry"]
    assert agent.exit_code == 3 and "takeoff: MAV_RESULT 4" in agent.failsafe_reasons[0], agent.failsafe_reasons
    end = [r for r in log if r["event"] == "failsafe_end"]
    assert end and end[-1]["armed"] is False


@pytest.mark.timeout(120)
def test_the_armed_bit_arriving_after_the_takeoff_ack_is_not_a_takeoff_that_failed(tmp_path):
    """ArduCopter SITL: its armed bit comes with its next HEARTBEAT, after the ARM and NAV_TAKEOFF ACKs (in the
    recorded delivery 85 ms after the ARM ACK; flown against ArduCopter SITL 4.7 the agent saw itself disarmed at
    the takeoff check, judged the accepted takeoff 'not flown', re-sent NAV_TAKEOFF to a climbing copter (FAILED
    5 times) and ended in the failsafe). sim_bridge in-process with its heartbeat at arming held back to the
    periodic one (speedup 2: 0.5 s of wall time): the climb is confirmed, no takeoff retry."""
    from tests.agent.runtime.simthread import SimThread, agent_for, close, connected, make_vehicle

    import dataclasses

    core = make_vehicle(speedup=2.0)
    core.profile = dataclasses.replace(core.profile, origin_set_s=2.0, position_ready_s=3.0)   # no 41 s GPS wait
    orig = core._set_armed_view

    def armed_bit_with_the_next_heartbeat(armed):
        if armed:
            core.state = core.state._replace(armed=True)
        else:
            orig(armed)
    core._set_armed_view = armed_bit_with_the_next_heartbeat

    async def go(sim):
        agent = agent_for(sim.port, tmp_path)
        tasks = await connected(agent)
        try:
            await asyncio.wait_for(agent.launch(5.0), 90.0)
            return agent
        finally:
            close(agent, tasks)

    with SimThread(core) as sim:
        agent = asyncio.run(go(sim))
    ev = [json.loads(x) for x in (tmp_path / "flight.jsonl").read_text().splitlines()]
    names = [r["event"] for r in ev]
    assert "takeoff_started" in names and "takeoff_retry" not in names, [r for r in ev if "takeoff" in r["event"]]
    assert agent.view.rel_alt_m >= 4.5
