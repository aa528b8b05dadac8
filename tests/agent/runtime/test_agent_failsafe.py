"""Issue 13.2 / 12.3: every failure path ends in the one failsafe, against sim_bridge on loopback UDP.

sim_bridge runs as a real subprocess (40x); the agent in this test's loop talks to it directly or through a
UDP relay that can drop chosen frames. Each test checks the outcome at the vehicle (acknowledged RTL, the
vehicle on the ground), the reason in the flight log, and the exit code.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from agent.adapters.toml_config import REPO_ROOT, load_model_params
from agent.cli.replay import replay
from agent.runtime.agent import Agent
from agent.config import AgentConfig, FailsafeParams, FlightParams, LinkParams, ScenarioParams
from tests.agent.runtime.simproc import running_sim, start_sim, stop_sim
from tests.agent.runtime.simthread import TWO_LEGS


def _events(path):
    return [json.loads(x) for x in path.read_text().splitlines()]


CLOSE = dict(customers=6, seed=4)   # UAV 0's first customer 0.77 km out (seed 0's: 2.6 km): failsafe paths, not distance
# touchdown evidence held 1 s of wall time, not 3 (40 vehicle seconds at 40x): every test here ends on the ground;
# the hold rule itself is test_agent_touchdown's
FS = FailsafeParams(touchdown_hold_s=1.0)


def _agent(tmp_path, port, *, sorties=1, link=None, flight=None, close=True):
    scenario = ScenarioParams(max_sorties=sorties, **(CLOSE if close is True else close or {}))
    cfg = AgentConfig(link=link or LinkParams(heartbeat_timeout_s=2.0, command_timeout_s=1.0),
                      flight=flight or FlightParams(converge_timeout_s=120.0),
                      scenario=scenario, failsafe=FS, flight_log=str(tmp_path / "flight.jsonl"))
    agent = Agent(cfg, load_model_params(), f"udpout:127.0.0.1:{port}")
    agent.acked = []
    command = agent.command

    async def spy(*a, **kw):
        r = await command(*a, **kw)
        agent.acked.append(kw.get("name"))
        return r
    agent.command = spy
    return agent


async def _run(agent, timeout_s=240.0):
    return await asyncio.wait_for(agent.run(connect_timeout_s=20.0), timeout=timeout_s)


class DropRelay(asyncio.DatagramProtocol):
    """agent <-> relay <-> sim on 127.0.0.1; ``drop_from_sim(bytes) -> bool`` drops chosen vehicle frames."""

    def __init__(self, sim_addr, drop_from_sim):
        self.sim_addr, self.drop_from_sim, self.agent_addr, self.dropped = sim_addr, drop_from_sim, None, 0
        self.transport = self.sim_side = None

    def connection_made(self, t):
        self.transport = t

    def datagram_received(self, data, addr):
        self.agent_addr = addr
        self.sim_side.sendto(data, self.sim_addr)


class _SimSide(asyncio.DatagramProtocol):
    def __init__(self, relay):
        self.relay = relay

    def datagram_received(self, data, addr):
        r = self.relay
        if r.drop_from_sim(data):
            r.dropped += 1
        elif r.agent_addr:
            r.transport.sendto(data, r.agent_addr)


async def _relay(sim_port, drop_from_sim):
    loop = asyncio.get_running_loop()
    relay = DropRelay(("127.0.0.1", sim_port), drop_from_sim)
    t_in, _ = await loop.create_datagram_endpoint(lambda: relay, local_addr=("127.0.0.1", 0))
    t_out, _ = await loop.create_datagram_endpoint(lambda: _SimSide(relay), local_addr=("127.0.0.1", 0))
    relay.sim_side = t_out
    return relay, t_in, t_out


def _assert_rtl_to_the_ground(agent, log, reason_part, label):
    fs = [r for r in log if r["event"] == "failsafe"]
    end = [r for r in log if r["event"] == "failsafe_end"]
    assert fs and reason_part in fs[0]["reason"], fs
    assert fs[0]["armed"] and fs[0]["rel_alt_m"] > 5.0, fs   # it was flying when the failure came
    assert f"rtl ({label})" in agent.acked, agent.acked      # the vehicle acknowledged the RTL
    assert end and end[-1]["outcome"] == "on_ground", end
    assert end[-1]["armed"] is False and end[-1]["rel_alt_m"] <= 0.5    # on the ground and disarmed
    assert log[-1]["event"] == "end" and log[-1]["exit_code"] == 3 and agent.exit_code == 3


@pytest.mark.timeout(300)
def test_a_refused_command_in_flight_ends_in_rtl_and_touchdown(tmp_path):
    """The second reposition is sent in a frame the autopilot does not support (MAV_FRAME_BODY_FRD):
    sim_bridge answers DENIED. The agent does not crash: RTL, wait for touchdown, exit code 3."""
    with running_sim(duration_s=2 * 3600) as port:
        agent = _agent(tmp_path, port)
        goto, n = agent.goto, {"k": 0}

        async def refused_goto(n_m, e_m):
            n["k"] += 1
            if n["k"] < 2:
                return await goto(n_m, e_m)
            lat, lon = agent.latlon_of(n_m, e_m)
            await agent.command(mav.MAV_CMD_DO_REPOSITION, (-1, 1, 0, float("nan"), int(lat * 1e7), int(lon * 1e7),
                                                            30.0), use_int=True, frame=mav.MAV_FRAME_BODY_FRD,
                                name="reposition")
        agent.goto = refused_goto
        results = asyncio.run(_run(agent))
    log = _events(tmp_path / "flight.jsonl")
    _assert_rtl_to_the_ground(agent, log, "reposition: MAV_RESULT", "command failed")
    assert len(results) == 1 and results[0]["failsafe"] and results[0]["outcome"] == "safe_abort"


@pytest.mark.timeout(300)
def test_an_unanswered_command_ends_in_rtl_not_a_crash(tmp_path):
    """Every COMMAND_ACK for DO_REPOSITION is lost on the way back (the load case of issue 13): after its
    retries and two more rounds the agent ends in the failsafe; the RTL's own ACK gets through."""
    def drop(data: bytes) -> bool:
        try:
            msgs = mav.MAVLink(None).parse_buffer(data) or []
        except Exception:
            return False
        return any(m.get_type() == "COMMAND_ACK" and m.command == mav.MAV_CMD_DO_REPOSITION for m in msgs)

    async def go(port):
        relay, t_in, t_out = await _relay(port, drop)
        agent = _agent(tmp_path, t_in.get_extra_info("sockname")[1],
                       link=LinkParams(heartbeat_timeout_s=2.0, command_timeout_s=0.3, command_retries=2))
        try:
            return agent, await _run(agent), relay
        finally:
            t_in.close()
            t_out.close()

    with running_sim(duration_s=2 * 3600) as port:
        agent, results, relay = asyncio.run(go(port))
    log = _events(tmp_path / "flight.jsonl")
    assert relay.dropped >= 3
    assert sum(r["event"] == "no_ack" for r in log) == 2
    _assert_rtl_to_the_ground(agent, log, "reposition: no COMMAND_ACK", "command failed")


@pytest.mark.timeout(300)
def test_an_autopilot_reboot_mid_flight_is_resynced_and_the_sortie_flown_again(tmp_path):
    """sim_bridge is killed (SIGKILL) in flight and restarted on the same port: its clock starts again at 0,
    it is disarmed on the ground at home and has forgotten every stream request. The agent detects the
    reboot, re-requests its streams, ends the interrupted sortie (safe abort, 'rebooted') and flies it again."""
    async def go(tmp_path):
        sim, port = start_sim(2 * 3600)
        # the reboot comes after 2 decisions, before the delivery: a customer two legs out (1.56 km, not 2.6)
        agent = _agent(tmp_path, port, close=TWO_LEGS)
        out = {}

        async def reboot():
            nonlocal sim
            while not (agent.view.armed and agent.view.rel_alt_m > 20.0 and agent.counters["decisions"] >= 2):
                await asyncio.sleep(0.05)
            out["killed_at_s"] = agent.view.t_s
            # off the agent's loop: a loaded machine takes seconds to start a process, and a blocked loop
            # would stall the agent's own timers (its heartbeat, its link watch) instead of the vehicle's
            await asyncio.to_thread(stop_sim, sim, kill=True)
            await asyncio.sleep(3.0)            # longer than the heartbeat timeout: the agent holds
            sim, _ = await asyncio.to_thread(start_sim, 2 * 3600, port=port)

        task = asyncio.create_task(reboot())
        try:
            results = await _run(agent, timeout_s=280.0)
        finally:
            task.cancel()
            stop_sim(sim)
        return agent, results, out

    agent, results, out = asyncio.run(go(tmp_path))
    log = _events(tmp_path / "flight.jsonl")
    ev = [r["event"] for r in log]
    assert "killed_at_s" in out
    assert "link_lost" in ev and "reboot_detected" in ev and "resynced" in ev, ev
    assert agent.counters["reboots"] == 1
    i = ev.index("resynced")
    assert "stream_refused" not in ev[i:] and log[-1]["streams"]["33"] == "ok"
    assert results[0].get("rebooted") and results[0]["outcome"] == "safe_abort" and not results[0]["delivered"]
    assert len(results) == 2 and results[1]["customer"] == results[0]["customer"], results
    assert results[1]["outcome"] in ("success", "safe_abort") and "failsafe" not in results[1], results
    assert ev[-1] == "end"
    n, diffs = replay(tmp_path / "flight.jsonl", None, None)   # both boots' decisions reproduce exactly
    assert n == ev.count("decision") and not diffs, diffs[:3]


@pytest.mark.timeout(300)
def test_sigterm_mid_flight_rtl_arrives_at_the_sim_and_the_exit_code_says_so(tmp_path):
    """``ewr agent`` as a subprocess; SIGTERM once it is flying an edge. It must command RTL (sim_bridge
    acknowledges it and lands), wait for touchdown, log the reason and exit 3."""
    cfg = tmp_path / "agent.toml"
    cfg.write_text("[link]\nheartbeat_timeout_s = 2.0\ncommand_timeout_s = 1.0\n[scenario]\nmax_sorties = 1\n"
                   "[failsafe]\ntouchdown_hold_s = 1.0\n")
    flight_log = tmp_path / "flight.jsonl"
    with running_sim(duration_s=2 * 3600) as port:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        p = subprocess.Popen([sys.executable, "-m", "agent.cli.main", "agent", "--config", str(cfg), "--mavlink",
                              f"udpout:127.0.0.1:{port}", "--flight-log", str(flight_log)], cwd=REPO_ROOT, env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            t_end = time.monotonic() + 120
            while time.monotonic() < t_end:
                if flight_log.exists() and flight_log.read_text().count('"event": "recheck"') >= 2:
                    break
                time.sleep(0.1)
            else:
                pytest.fail("the agent never flew an edge")
            p.send_signal(signal.SIGTERM)
            out, err = p.communicate(timeout=150)
        finally:
            if p.poll() is None:
                p.kill()
                p.communicate()
    log = _events(flight_log)
    ev = [r["event"] for r in log]
    assert p.returncode == 3, (p.returncode, err[-2000:])
    assert "stop_requested" in ev
    fs = next(r for r in log if r["event"] == "failsafe")
    assert "SIGTERM" in fs["reason"] and fs["armed"] and fs["rel_alt_m"] > 5.0
    assert next(r for r in log if r["event"] == "failsafe_commanded")["call"] == "rtl (stop requested)"
    end = next(r for r in log if r["event"] == "failsafe_end")
    assert end["outcome"] == "on_ground" and end["armed"] is False
    assert "ended in the failsafe" in err and "Traceback" not in err
    assert ev[-1] == "end"


@pytest.mark.timeout(300)
def test_no_headway_over_the_window_ends_in_rtl(tmp_path):
    """A progress requirement no copter meets (10 km closer within 6 s of vehicle time): the progress watch
    fires on the first edge and the failsafe returns the vehicle (outbound: RTL) and waits for touchdown."""
    flight = FlightParams(converge_timeout_s=120.0, headway_window_s=6.0, headway_min_m=10_000.0)
    with running_sim(duration_s=2 * 3600) as port:
        agent = _agent(tmp_path, port, flight=flight)
        asyncio.run(_run(agent))
    log = _events(tmp_path / "flight.jsonl")
    nh = next(r for r in log if r["event"] == "no_headway")
    assert nh["window_s"] == 6.0 and nh["progress_m"] < 10_000.0 and not nh["returning"]
    _assert_rtl_to_the_ground(agent, log, "no headway", "flight anomaly")


def _fly_with_a_tiny_certificate(tmp_path, nothing_certifies=False):
    """The certified energy of the first edge is replaced by 0.01 Wh: as soon as the battery reading drops by
    more than burn_slack_wh along it, the burn watch fires. ``nothing_certifies``: the divert finds no target."""
    flight = FlightParams(converge_timeout_s=120.0, burn_factor=1.0, burn_slack_wh=0.5)
    with running_sim(duration_s=2 * 3600) as port:
        agent = _agent(tmp_path, port, flight=flight)
        on_event = agent._on_event

        def decide_with_a_tiny_certificate(eff):      # after each decision the driver hands the agent
            on_event(eff)
            if eff.kind == "decision" and agent._edge_watch is not None:
                e, e0, _ = agent._edge_watch
                agent._edge_watch = (e, e0, 0.01)
        agent._on_event = decide_with_a_tiny_certificate
        if nothing_certifies:
            plan = agent.divert_plan
            agent.divert_plan = lambda edge, u: dict(plan(edge, u), plan=None)
        results = asyncio.run(_run(agent))
    log = _events(tmp_path / "flight.jsonl")
    burn = next(r for r in log if r["event"] == "energy_burn")
    assert burn["certified_wh"] == 0.01 and burn["used_wh"] > burn["allowed_wh"] == pytest.approx(0.51)
    return agent, results, log


@pytest.mark.timeout(300)
def test_an_energy_burn_beyond_the_certificate_diverts_to_a_certified_target(tmp_path):
    """The burn first tries a divert: the return certificate re-run from the edge's ends (here the depot it
    has just left certifies); the agent flies back, lands there and the sortie ends without the failsafe."""
    agent, results, log = _fly_with_a_tiny_certificate(tmp_path)
    dv = next(r for r in log if r["event"] == "divert")
    assert dv["action"] == "divert" and dv["decision"]["target"] == 0, dv
    # nothing delivered, nothing failed, on the ground and disarmed: exit 5 ("refused everything")
    assert "land (divert)" in agent.acked and not agent.failsafe_reasons and agent.exit_code == 5
    assert results[0]["diverted"] == 0 and results[0]["landed_node"] == 0 and results[0]["outcome"] == "safe_abort"
    assert not agent.view.armed and agent.view.rel_alt_m <= 0.5
    n, diffs = replay(tmp_path / "flight.jsonl", None, None)     # the divert's decision included
    assert n == sum(r["event"] == "decision" for r in log) and not diffs, diffs[:3]


@pytest.mark.timeout(300)
def test_an_energy_burn_with_nothing_certifiable_ends_in_rtl(tmp_path):
    agent, results, log = _fly_with_a_tiny_certificate(tmp_path, nothing_certifies=True)
    assert next(r for r in log if r["event"] == "divert")["action"] == "rtl"
    _assert_rtl_to_the_ground(agent, log, "energy burn", "flight anomaly")


@pytest.mark.timeout(300)
def test_an_exception_in_flight_ends_in_rtl_not_a_traceback(tmp_path):
    """A bug in the agent (here: the second decision raises) must not leave the vehicle in the air."""
    with running_sim(duration_s=2 * 3600) as port:
        agent = _agent(tmp_path, port)
        on_event, n = agent._on_event, {"k": 0}

        def failing_decide(eff):                      # the agent's handling of the second decision raises
            if eff.kind == "decision":
                n["k"] += 1
                if n["k"] == 2:
                    raise ZeroDivisionError("injected")
            on_event(eff)
        agent._on_event = failing_decide
        results = asyncio.run(_run(agent))
    log = _events(tmp_path / "flight.jsonl")
    _assert_rtl_to_the_ground(agent, log, "ZeroDivisionError: injected", "failsafe")
    assert results[0]["failsafe"] == "injected"


def test_no_headway_when_already_returning_lands_where_it_is():
    """RTL would fly the same headwind again: the progress watch asks for LAND instead (sans I/O)."""
    import math

    from agent.core.mission import start_sortie
    from agent.runtime.agent import FlightAnomaly
    import dataclasses

    agent = Agent(AgentConfig(flight=FlightParams(headway_window_s=30.0, headway_min_m=10.0), flight_log="/dev/null"),
                  load_model_params(), "udpin:127.0.0.1:0")
    s = dataclasses.replace(start_sortie(0, 7, 0, 0.5), phase="return_unloaded", payload_kg=0.0, delivered=True)
    agent.view.battery_pct = math.nan
    track = [(100.0, 800.0)]
    agent.view.t_s = 115.0
    agent._watch_progress(s, 3, 0, track, 797.0)            # within the window: fine
    agent.view.t_s = 131.0
    with pytest.raises(FlightAnomaly) as e:
        agent._watch_progress(s, 3, 0, track, 795.0)        # 5 m in 31 s
    assert e.value.land and "no headway" in str(e.value)
    agent.view.t_s = 200.0
    agent._watch_progress(s, 3, 0, [(150.0, 800.0)], 500.0)  # 300 m in 50 s: progress
    agent.log.close()


@pytest.mark.timeout(120)
def test_a_vehicle_that_never_comes_back_ends_the_run_bounded(tmp_path):
    """sim_bridge dies in flight and is not restarted: the agent holds for lost_handover_s, then ends in the
    failsafe, which cannot reach the vehicle and gives up after rtl_timeout_s: outcome 'lost', exit 6 (the
    vehicle may still be armed in the air: a supervisor must not read it as a landed failsafe)."""
    link = LinkParams(heartbeat_timeout_s=1.0, command_timeout_s=1.0, lost_handover_s=3.0)
    flight = FlightParams(converge_timeout_s=120.0, rtl_timeout_s=3.0)

    async def go():
        sim, port = start_sim(2 * 3600)
        agent = _agent(tmp_path, port, link=link, flight=flight)

        async def kill():
            while not (agent.view.armed and agent.view.rel_alt_m > 20.0):
                await asyncio.sleep(0.05)
            await asyncio.to_thread(stop_sim, sim, kill=True)

        task = asyncio.create_task(kill())
        t0 = time.monotonic()
        try:
            await _run(agent, timeout_s=90.0)
        finally:
            task.cancel()
            stop_sim(sim)
        return agent, time.monotonic() - t0

    agent, wall_s = asyncio.run(go())
    log = _events(tmp_path / "flight.jsonl")
    fs = next(r for r in log if r["event"] == "failsafe")
    assert "vehicle lost for 3 s" in fs["reason"] and fs["armed"]
    assert next(r for r in log if r["event"] == "failsafe_end")["outcome"] == "lost"
    assert agent.exit_code == 6 and log[-1]["event"] == "end"      # lost armed: not left safe (exit 6)
