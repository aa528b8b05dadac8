"""Issue 26.7 (the failsafe's part): the agent behind MAVProxy, a real router, beside a ground station.

sim_bridge in-process (ardupilot profile) <- MAVProxy (``--master udpout``) -> two UDP outputs: the agent
and a ground-station pymavlink script. Everything the agent hears comes from MAVProxy's address, the ground
station's mode changes reach the vehicle through MAVProxy, and MAVProxy sets its own stream rates on the
vehicle (REQUEST_DATA_STREAM at its default 4 Hz) as a real ground station does."""

from __future__ import annotations

import asyncio
import json
import shutil
import socket
import subprocess
import sys
import time

import pytest

from agent.config import FailsafeParams, FlightParams
from tests.agent.runtime.simthread import BOOTED_S, GroundStation, SimThread, agent_for, close, connected, make_vehicle

GUIDED, LOITER, RTL, LAND = 4, 5, 6, 9
MAVPROXY = shutil.which("mavproxy.py")
pytestmark = [pytest.mark.timeout(120),
              pytest.mark.skipif(MAVPROXY is None, reason="MAVProxy not installed (pip install MAVProxy: the [test] extra)")]


def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


async def _until(cond, timeout_s, what):
    t_end = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < t_end, f"timed out waiting for {what}"
        await asyncio.sleep(0.02)


def test_behind_mavproxy_a_failsafe_cancelled_by_the_ground_station_is_re_asserted_and_a_pilot_not_fought(tmp_path):
    core = make_vehicle(preroll_s=BOOTED_S, speedup=10.0)
    fs = FailsafeParams(touchdown_hold_s=1.0, auto_disarm_wait_s=0.5, reassert_period_s=1.0)
    a_port, g_port = _free_udp_port(), _free_udp_port()
    with SimThread(core) as sim:
        router = subprocess.Popen([sys.executable, MAVPROXY, f"--master=udpout:127.0.0.1:{sim.port}",
                                   f"--out=udpin:127.0.0.1:{a_port}", f"--out=udpin:127.0.0.1:{g_port}",
                                   "--daemon", "--non-interactive", f"--state-basedir={tmp_path}",
                                   f"--logfile={tmp_path / 'mav.tlog'}", "--default-modules=link,mode,cmdlong"],
                                  cwd=tmp_path, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, text=True)
        gcs = GroundStation(g_port)
        try:
            time.sleep(1.0)                       # MAVProxy opens its outputs
            gcs.send(__import__("pymavlink.dialects.v20.ardupilotmega", fromlist=["x"]).MAVLink_heartbeat_message(
                6, 8, 0, 0, 4, 3))

            async def go():
                agent = agent_for(a_port, tmp_path, failsafe=fs, flight=FlightParams(rtl_timeout_s=60.0))
                tasks = await connected(agent, timeout_s=30.0)
                try:
                    await agent.launch(30.0)
                    await agent.goto(300.0, 0.0)
                    await _until(lambda: agent.ne_of(agent.view.lat_deg, agent.view.lon_deg)[0] > 200.0, 30.0,
                                 "200 m out")
                    out = {}

                    async def ground_station():
                        await _until(lambda: agent.view.custom_mode == RTL, 10.0, "RTL")
                        gcs.set_mode(GUIDED)                       # the ground station cancels the RTL
                        await _until(lambda: agent.counters.get("failsafe_reasserts", 0) >= 1, 10.0, "re-assert")
                        await _until(lambda: agent.view.custom_mode == RTL, 10.0, "RTL again")
                        gcs.set_mode(LOITER)                       # a pilot takes it
                        await _until(lambda: agent.view.custom_mode == LOITER, 10.0, "LOITER")
                        n0 = sim.call(lambda: len(sim.core.command_log))
                        await asyncio.sleep(2.0)
                        out["during_pilot"] = sim.call(lambda: [c[2] for c in list(sim.core.command_log)[n0:]
                                                                if c[1] == (1, 191)])
                        gcs.set_mode(LAND)
                    gs = asyncio.create_task(ground_station())
                    try:
                        outcome = await asyncio.wait_for(agent.failsafe("test: behind a router", label="test"), 80.0)
                    finally:
                        gs.cancel()
                    return agent, outcome, out
                finally:
                    close(agent, tasks)

            agent, outcome, out = asyncio.run(go())
            truth = sim.call(lambda: (sim.core.state.airborne, sim.core.state.armed))
        finally:
            gcs.close()
            router.terminate()
            try:
                router.communicate(timeout=10)
            except subprocess.TimeoutExpired:
                router.kill()
                router.communicate()
    ev = [json.loads(x) for x in (tmp_path / "flight.jsonl").read_text().splitlines()]
    cancelled = [e for e in ev if e["event"] == "failsafe_cancelled"]
    assert cancelled and cancelled[0]["action"] == "reassert", cancelled
    assert any(e["action"] == "pilot" for e in cancelled), cancelled
    assert out["during_pilot"] == [], out
    assert outcome == "on_ground" and truth == (False, False), (outcome, truth)
    assert agent.link.stats.rejected.get("wrong_address", 0) == 0
