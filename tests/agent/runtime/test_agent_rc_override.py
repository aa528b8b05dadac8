"""Issue 26.2: an RC override the agent did not command is a pilot takeover.

What a companion sees of it (evidence in agent/runtime/pilot.py RcWatch): never the RC_CHANNELS_OVERRIDE
itself (addressed to the autopilot), but the autopilot's RC_CHANNELS with the override applied; ArduCopter
takes overrides only from MAV_GCS_SYSID (255) and lets them lapse 3 s after the last one. sim_bridge
(ardupilot profile, sim_bridge/autopilot/rc.py) does the same; a ground-station pymavlink script on its own
socket (sysid 255) sends the override, as a joystick on a GCS does; once behind a real MAVProxy router.
"""

from __future__ import annotations

import asyncio
import json
import shutil
import socket
import subprocess
import sys
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from agent.config import FailsafeParams, FlightParams, PilotParams
from agent.runtime.pilot import ModeWatch, RcWatch
from tests.agent.runtime.simthread import BOOTED_S, GroundStation, SimThread, agent_for, make_vehicle

GUIDED, LOITER = 4, 5
FS = FailsafeParams(touchdown_hold_s=1.0, auto_disarm_wait_s=0.5, reassert_period_s=1.0)
MAVPROXY = shutil.which("mavproxy.py")
KEEP = 0xFFFF


def _events(tmp_path):
    return [json.loads(x) for x in (tmp_path / "flight.jsonl").read_text().splitlines()]


async def _until(cond, timeout_s, what):
    t_end = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < t_end, f"timed out waiting for {what}"
        await asyncio.sleep(0.02)


def _override(roll_us: int):
    return mav.MAVLink_rc_channels_override_message(1, 1, roll_us, KEEP, KEEP, KEEP, KEEP, KEEP, KEEP, KEEP)


def test_rc_watch_judges_sticks_against_their_rest_and_needs_a_hold():
    p = PilotParams(rc_deadband_us=100.0, rc_hold_s=0.5)
    w = RcWatch(p)
    rest = [1500, 1500, 1000, 1500, 1800, 1000, 1000, 1800]
    assert w.observe(rest, False, 0.0) is None                       # disarmed: the rest position
    assert w.observe([1560] + rest[1:], True, 1.0) is None            # within the deadband
    assert w.observe([1700] + rest[1:], True, 2.0) is None            # moved, not yet held
    assert w.observe([1700] + rest[1:], True, 2.6) == "override" and w.held
    assert w.observe([0] * 8, True, 3.0) is None                      # no value: not judged
    assert w.observe(rest, True, 4.0) is None
    assert w.observe(rest, True, 4.6) == "released" and not w.held
    thr = rest.copy()
    thr[2] = 1500                                                     # throttle to mid: a stick too
    w.observe(thr, True, 5.0)
    assert w.observe(thr, True, 5.5) == "override"
    mw = ModeWatch(p)
    mw.expect("guided", now=0.0)
    assert mw.rc_takeover(10.0) and mw.active and mw.by_rc
    assert mw.observe(GUIDED, True, 11.0) is None and mw.active       # GUIDED showing is no hand-back while held
    assert mw.rc_release(GUIDED, True) == "handback" and not mw.active
    assert mw.rc_takeover(20.0)
    assert mw.rc_release(LOITER, True) is None and mw.active          # the pilot switched mode meanwhile
    assert mw.observe(GUIDED, True, 21.0) == "handback"


def _fly_with_override(tmp_path, gcs_port_of, sim_port_for_agent=None, speedup=40.0):
    """A sortie; on a leg the ground station holds roll at 1700 us (overrides at 25 Hz wall, about 1.6 s of
    vehicle time apart at 40x, within RC_OVERRIDE_TIME) for 3.5 s wall, then stops: the override lapses."""
    core = make_vehicle(preroll_s=BOOTED_S, speedup=speedup)
    out: dict = {}

    async def go(sim, gcs, agent_port):
        agent = agent_for(agent_port, tmp_path, failsafe=FS, flight=FlightParams(converge_timeout_s=120.0),
                          pilot=PilotParams(certify_period_s=0.5, rc_hold_s=0.3))

        async def pilot():
            await _until(lambda: agent.counters["decisions"] >= 2 and agent._goto_node is not None
                         and agent.view.rel_alt_m > 20.0, 150.0, "a leg in flight")
            t_end = time.monotonic() + 3.5
            seen = False
            while time.monotonic() < t_end:
                gcs.send(_override(1700))
                if agent.pilot.active and not seen:
                    seen = True
                    out["n0"] = sim.call(lambda: len(sim.core.command_log))
                    out["status"] = __import__("agent.runtime.status_line", fromlist=["x"]).status_text(agent)
                await asyncio.sleep(0.04)
            out["taken"] = seen
            if seen:
                out["during"] = sim.call(lambda: [(t, name) for t, src, name, _ in
                                                  list(sim.core.command_log)[out["n0"]:] if src[0] != 255])
            out["rc_at_end"] = sim.call(lambda: sim.core.rc_channels()[:4])
        task = asyncio.create_task(pilot())
        try:
            await asyncio.wait_for(agent.run(connect_timeout_s=30.0), 200.0)
        finally:
            task.cancel()
        return agent, sim.call(lambda: (sim.core.state.airborne, sim.core.state.armed,
                                        sim.core.rc_overrides_accepted))

    with SimThread(core) as sim:
        router, gport, aport = gcs_port_of(sim, tmp_path)
        gcs = GroundStation(gport)
        try:
            if router is not None:
                time.sleep(1.0)
            agent, truth = asyncio.run(go(sim, gcs, aport))
        finally:
            gcs.close()
            if router is not None:
                router.terminate()
                try:
                    router.communicate(timeout=10)
                except subprocess.TimeoutExpired:
                    router.kill()
                    router.communicate()
    return agent, out, truth


def _check(tmp_path, agent, out, truth):
    airborne, armed, accepted = truth
    ev = _events(tmp_path)
    names = [e["event"] for e in ev]
    assert accepted > 0 and out["rc_at_end"][0] == 1700, (accepted, out)   # the vehicle took the override
    assert out["taken"], names                                              # old code: never a takeover
    tk = [e for e in ev if e["event"] == "pilot_takeover"]
    assert tk and tk[0]["via"] == "rc_override" and tk[0]["sticks"][0] == 1700 and tk[0]["mode"] == GUIDED, tk
    assert out["during"] == [], out["during"]                               # never fought the sticks
    assert "PILOT (RC override, mode 4" in out["status"], out["status"]
    hb = [e for e in ev if e["event"] == "pilot_handback"]
    assert hb and hb[0]["via"] == "rc_override" and hb[0]["sticks"][0] == 1500, hb   # released: control back
    assert "pilot_resume" in names and not agent.failsafe_reasons, (names, agent.failsafe_reasons)
    r = agent.results[-1]
    assert r["delivered"] and r.get("pilot") == "handed back, delivery resumed", r
    assert not airborne and not armed and agent.exit_code == 0, agent.exit_code


@pytest.mark.timeout(240)
def test_an_rc_override_in_guided_is_a_takeover_never_fought_and_its_release_hands_back(tmp_path):
    """sim_bridge and the agent on loopback, a ground station overriding roll: the agent sees the override in
    RC_CHANNELS, sends no flight command while it lasts (the status line says RC override), and when the
    override lapses re-plans from where the vehicle is and resumes the delivery; on the ground, disarmed."""
    agent, out, truth = _fly_with_override(tmp_path, lambda sim, tmp: (None, sim.port, sim.port))
    _check(tmp_path, agent, out, truth)


def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


@pytest.mark.timeout(240)
@pytest.mark.skipif(MAVPROXY is None, reason="MAVProxy not installed (pip install MAVProxy: the [test] extra)")
def test_behind_mavproxy_an_rc_override_from_the_ground_station_is_a_takeover(tmp_path):
    """The same behind a real MAVProxy router: the ground station's override reaches the vehicle through
    MAVProxy, the agent (on another MAVProxy output) never sees the override message, only RC_CHANNELS."""
    def router(sim, tmp):
        a_port, g_port = _free_udp_port(), _free_udp_port()
        proc = subprocess.Popen([sys.executable, MAVPROXY, f"--master=udpout:127.0.0.1:{sim.port}",
                                 f"--out=udpin:127.0.0.1:{a_port}", f"--out=udpin:127.0.0.1:{g_port}",
                                 "--daemon", "--non-interactive", f"--state-basedir={tmp}",
                                 f"--logfile={tmp / 'mav.tlog'}", "--default-modules=link,mode,cmdlong"],
                                cwd=tmp, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True)
        return proc, g_port, a_port

    agent, out, truth = _fly_with_override(tmp_path, router, speedup=20.0)
    _check(tmp_path, agent, out, truth)
    assert agent.link.stats.rejected.get("wrong_address", 0) == 0
