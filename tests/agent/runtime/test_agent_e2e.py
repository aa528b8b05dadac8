"""End to end: the companion agent flies sim_bridge over loopback UDP under a shipped real wind log.

sim_bridge runs as a real subprocess (``python -m sim_bridge``) at 40x; the agent runs in this test's
event loop and talks to it through a UDP relay on 127.0.0.1 that the test can cut, so the link
failsafe is exercised on real sockets. Everything is bounded in time and stops by itself.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import re
import subprocess
import sys

import pytest

from agent.config import AgentConfig, FailsafeParams, FlightParams, LinkParams, ScenarioParams
from agent.adapters.toml_config import REPO_ROOT, load_model_params
from agent.cli.replay import replay
from agent.runtime.agent import Agent

SPEEDUP = 40.0
# Scenarios whose UAV 0 has close customers: these tests are about the link, the landing and the failsafe, not
# the distance (seed 0's sorties go 2.6-2.9 km out).
THREE_CLOSE = dict(customers=8, seed=163)   # UAV 0's first three customers 1.00, 0.52 and 0.74 km out
ONE_CLOSE = dict(customers=6, seed=4)       # UAV 0's first customer 0.77 km out


def start_sim(duration_s: float):
    p = subprocess.Popen([sys.executable, "-m", "sim_bridge", "--listen", "udp:127.0.0.1:0", "--speedup", str(SPEEDUP),
                          "--duration-s", str(duration_s), "--seed", "3"],
                         cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    line = p.stdout.readline()
    m = re.search(r"udp:127\.0\.0\.1:(\d+)", line)
    if not m:
        p.kill()
        raise RuntimeError(f"sim_bridge did not report its port: {line!r}")
    return p, int(m.group(1))


@contextlib.contextmanager
def running_sim(duration_s: float):
    """sim_bridge as a subprocess for the length of the block; yields its UDP port."""
    sim, port = start_sim(duration_s)
    try:
        yield port
    finally:
        sim.terminate()
        try:
            sim.wait(timeout=10)
        except subprocess.TimeoutExpired:
            sim.kill()
            sim.wait(timeout=10)
        sim.stdout.close()


class Relay(asyncio.DatagramProtocol):
    """agent <-> relay <-> sim; ``cut`` drops everything in both directions."""

    def __init__(self, sim_addr):
        self.sim_addr, self.agent_addr, self.cut, self.dropped = sim_addr, None, False, 0
        self.transport = None
        self.sim_side = None

    def connection_made(self, t):
        self.transport = t

    def datagram_received(self, data, addr):
        if self.cut:
            self.dropped += 1
            return
        self.agent_addr = addr
        self.sim_side.transport.sendto(data, self.sim_addr)


class SimSide(asyncio.DatagramProtocol):
    def __init__(self, relay):
        self.relay, self.transport = relay, None

    def connection_made(self, t):
        self.transport = t

    def datagram_received(self, data, addr):
        if self.relay.cut:
            self.relay.dropped += 1
            return
        if self.relay.agent_addr:
            self.relay.transport.sendto(data, self.relay.agent_addr)


async def fly(tmp_path, sim_port, sorties, cut_at_s=None, cut_on_command=None, cut_s=3.0, flight=None, scenario=None,
              failsafe=None):
    """Fly ``sorties``; cut the link ``cut_at_s`` of vehicle time after the first climb through 20 m, or right
    after the agent sends the command named ``cut_on_command``, for ``cut_s`` wall seconds."""
    loop = asyncio.get_running_loop()
    relay = Relay(("127.0.0.1", sim_port))
    t_in, _ = await loop.create_datagram_endpoint(lambda: relay, local_addr=("127.0.0.1", 0))
    side = SimSide(relay)
    t_out, _ = await loop.create_datagram_endpoint(lambda: side, local_addr=("127.0.0.1", 0))
    relay.sim_side = side
    cfg = AgentConfig(link=LinkParams(heartbeat_timeout_s=2.0), flight=flight or FlightParams(converge_timeout_s=120.0),
                      scenario=ScenarioParams(max_sorties=sorties, **(scenario or {})),
                      failsafe=failsafe or FailsafeParams(), flight_log=str(tmp_path / "flight.jsonl"))
    agent = Agent(cfg, load_model_params(), f"udpout:127.0.0.1:{t_in.get_extra_info('sockname')[1]}")

    sent, command = asyncio.Event(), agent.command
    agent.acked_commands = []  # names of the commands the vehicle acknowledged, in order

    async def spy(*a, **kw):
        r = await command(*a, **kw)
        agent.acked_commands.append(kw.get("name"))
        if kw.get("name") == cut_on_command:
            sent.set()
        return r
    agent.command = spy

    async def cutter():
        if cut_on_command is not None:
            await sent.wait()
        else:
            # vehicle time since the first takeoff (the warm-up may take a while on a fresh install)
            while cut_at_s is not None and not (agent.view.armed and agent.view.rel_alt_m > 20.0):
                await asyncio.sleep(0.05)
            t_cut = agent.view.t_s + (cut_at_s or 0.0)
            while cut_at_s is not None and not (agent.view.t_s >= t_cut):
                await asyncio.sleep(0.05)
        if cut_at_s is not None or cut_on_command is not None:
            relay.cut = True
            await asyncio.sleep(cut_s)   # longer than the heartbeat timeout: the agent must hold
            relay.cut = False

    task = asyncio.create_task(cutter())
    try:
        results = await asyncio.wait_for(agent.run(connect_timeout_s=20.0), timeout=240.0)
    finally:
        task.cancel()
        t_in.close()
        t_out.close()
    return agent, results, relay


@pytest.mark.timeout(400)
def test_agent_flies_three_sorties_and_survives_a_link_cut(tmp_path):
    # touchdown evidence held 1 s of wall time, not 3 (40 vehicle seconds at 40x; the rule itself is
    # test_agent_touchdown's): three landings, 6 s less
    with running_sim(duration_s=4 * 3600) as port:
        agent, results, relay = asyncio.run(fly(tmp_path, port, sorties=3, cut_at_s=60.0, scenario=THREE_CLOSE,
                                                failsafe=FailsafeParams(touchdown_hold_s=1.0)))
    assert len(results) == 3
    assert all(r["outcome"] in ("success", "safe_abort") for r in results), results
    assert sum(r["delivered"] for r in results) >= 2, results
    assert relay.dropped > 0 and agent.counters["holds"] >= 1
    log = [json.loads(x) for x in (tmp_path / "flight.jsonl").read_text().splitlines()]
    events = [r["event"] for r in log]
    assert "link_lost" in events and "link_restored" in events
    # the cause of the old race: no decision after the link came back rests on an estimate that had not
    # re-converged (the launch rule again, reconverge_timeout_s = 30 s is far longer than a re-fix needs)
    after = [r for r in log[events.index("link_restored"):] if r["event"] == "decision"]
    assert after and all(r["estimate"]["converged"] for r in after), [r["estimate"] for r in after][:3]
    assert "recheck" in events  # margins re-checked along the edges at decision_period_s
    assert events.count("delivered") == sum(r["delivered"] for r in results)
    assert events[-1] == "end"
    n, diffs = replay(tmp_path / "flight.jsonl", None, None)
    # the replay uses the default agent config: same scenario as this test's
    assert n == events.count("decision") and not diffs, diffs[:3]


@pytest.mark.timeout(300)
def test_a_link_cut_during_landing_holds_instead_of_timing_out(tmp_path):
    """The link goes down right after NAV_LAND for longer than the landing's own time limit: the agent
    holds (the time without a link does not count), sees the touchdown once the link is back, and goes on."""
    # the landing limit (wall time with a link) is shorter than the cut (6 s), and leaves room for the link
    # timeout (2 s, counted before the link is known lost) and the touchdown evidence (touchdown_hold_s = 1 s
    # here) once the link is back: 2 s to spare, as with the default 3 s hold, a 7 s limit and a 9 s cut
    flight = FlightParams(converge_timeout_s=120.0, land_timeout_s=5.0)
    with running_sim(duration_s=2 * 3600) as port:
        agent, results, relay = asyncio.run(fly(tmp_path, port, sorties=1, cut_on_command="land", cut_s=6.0,
                                                flight=flight, scenario=ONE_CLOSE,
                                                failsafe=FailsafeParams(touchdown_hold_s=1.0)))
    log = [json.loads(x) for x in (tmp_path / "flight.jsonl").read_text().splitlines()]
    events = [r["event"] for r in log]
    assert relay.dropped > 0 and "link_lost" in events and "link_restored" in events
    assert agent.counters["flight_timeouts"] == 0 and "flight_timeout" not in events
    assert len(results) == 1 and results[0]["outcome"] in ("success", "safe_abort"), results
    assert events[-1] == "end"


@pytest.mark.timeout(300)
def test_an_autopilot_that_does_not_land_in_time_gets_rtl_and_the_agent_ends_cleanly(tmp_path):
    """A landing limit shorter than any real landing: the wait times out with the link up. The agent
    hands the vehicle to the autopilot's RTL (the failsafe), waits for touchdown, reports, flies no further
    sortie and closes its log. Every stream stalls for 1.5 s right after the RTL is acknowledged (shorter than
    the heartbeat timeout: the link stays up), as a loaded machine stalls them: the stream watchdog re-requests
    them, which is no flight command."""
    flight = FlightParams(converge_timeout_s=120.0, land_timeout_s=0.1)
    with running_sim(duration_s=2 * 3600) as port:
        agent, results, relay = asyncio.run(fly(tmp_path, port, sorties=2, flight=flight, scenario=ONE_CLOSE,
                                                cut_on_command="rtl (flight timeout)", cut_s=1.5,
                                                failsafe=FailsafeParams(touchdown_hold_s=1.0)))
    log = [json.loads(x) for x in (tmp_path / "flight.jsonl").read_text().splitlines()]
    events = [r["event"] for r in log]
    assert agent.counters["flight_timeouts"] == 1 and "flight_timeout" in events
    assert "timed out" in next(r["what"] for r in log if r["event"] == "flight_timeout")
    # the timed-out sortie's result says so, and no second sortie was flown
    assert len(results) == 1 and "timed out" in results[0]["failsafe"], results
    # sim_bridge acknowledged the RTL, the last flight command (the watchdog's SET_MESSAGE_INTERVALs, sent when
    # a stream stalls, are not flight commands: counting them made this test fail under load)
    flight_commands = [c for c in agent.acked_commands if not c.startswith("set_message_interval")]
    assert flight_commands[-1] == "rtl (flight timeout)" and relay.dropped > 0, agent.acked_commands[-5:]
    assert next(r for r in log if r["event"] == "failsafe_end")["outcome"] == "on_ground"
    assert events.count("sortie_start") == 1 and events[-1] == "end" and agent.exit_code == 3
