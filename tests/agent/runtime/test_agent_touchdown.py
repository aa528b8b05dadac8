"""Issues 22.7-8 / 23.2: touchdown on consistent evidence, a failsafe that never launches a landed vehicle,
never left armed, and exit codes a supervisor can read. sim_bridge in-process (ardupilot profile) on
loopback UDP with real pymavlink sockets; a relay between the vehicle and the agent plays a router that
forwards a forged frame (every frame then comes from the locked address)."""

from __future__ import annotations

import asyncio
import json
import math
import socket
import threading
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from agent.adapters.toml_config import REPO_ROOT
from agent.config import FailsafeParams, LinkParams
from tests.agent.runtime.simthread import BOOTED_S, SimThread, agent_for, close, connected, make_vehicle

pytestmark = pytest.mark.timeout(90)


def _events(tmp_path):
    return [json.loads(x) for x in (tmp_path / "flight.jsonl").read_text().splitlines()]


class Router(asyncio.DatagramProtocol):
    """agent <-> router <-> vehicle on 127.0.0.1, and ``inject(frame)``: a frame to the agent from the router's
    address (a forged or stale one from another client, forwarded as MAVProxy forwards everything)."""

    def __init__(self, vehicle_addr):
        self.vehicle_addr, self.agent_addr = vehicle_addr, None
        self.transport = self.out = None

    def connection_made(self, t):
        self.transport = t

    def datagram_received(self, data, addr):
        self.agent_addr = addr
        self.out.sendto(data, self.vehicle_addr)

    def inject(self, data: bytes) -> None:
        if self.agent_addr:
            self.transport.sendto(data, self.agent_addr)


class _Out(asyncio.DatagramProtocol):
    def __init__(self, r):
        self.r = r

    def datagram_received(self, data, addr):
        if self.r.agent_addr:
            self.r.transport.sendto(data, self.r.agent_addr)


async def _router(port):
    loop = asyncio.get_running_loop()
    r = Router(("127.0.0.1", port))
    t_in, _ = await loop.create_datagram_endpoint(lambda: r, local_addr=("127.0.0.1", 0))
    t_out, _ = await loop.create_datagram_endpoint(lambda: _Out(r), local_addr=("127.0.0.1", 0))
    r.out = t_out
    return r, t_in, t_out


def _truth(sim):
    return sim.call(lambda: (sim.core.state.airborne, round(sim.core.state.alt_m, 2), sim.core.state.armed))


FS = FailsafeParams(touchdown_hold_s=1.0, auto_disarm_wait_s=0.5)


def test_a_forged_disarmed_heartbeat_never_ends_the_touchdown_wait_at_altitude(tmp_path):
    """Flying at 30 m, the failsafe's RTL under way; a forged disarmed HEARTBEAT of the vehicle's ids is
    forwarded by the router 50 times a second. The wait ends only when the vehicle really is on the ground
    (old code: 'on_ground' at once, the copter still at altitude)."""
    core = make_vehicle(preroll_s=BOOTED_S, speedup=20.0)
    forged = mav.MAVLink(None, srcSystem=1, srcComponent=1)

    async def go(sim):
        r, t_in, t_out = await _router(sim.port)
        agent = agent_for(t_in.get_extra_info("sockname")[1], tmp_path, failsafe=FS)
        tasks = await connected(agent)
        try:
            await agent.launch(30.0)
            assert agent.view.rel_alt_m > 25.0

            async def forge():
                while True:
                    r.inject(mav.MAVLink_heartbeat_message(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                           81, agent.view.custom_mode, mav.MAV_STATE_STANDBY,
                                                           3).pack(forged))
                    await asyncio.sleep(0.02)
            f = asyncio.create_task(forge())
            await asyncio.sleep(0.3)
            try:
                outcome = await asyncio.wait_for(agent.failsafe("test: forged heartbeat", label="test"), 60.0)
            finally:
                f.cancel()
            return agent, outcome, _truth(sim)
        finally:
            close(agent, tasks)
            t_in.close()
            t_out.close()

    with SimThread(core) as sim:
        agent, outcome, (airborne, alt_m, armed) = asyncio.run(go(sim))
    assert outcome == "on_ground"
    assert not airborne and alt_m < 0.5 and not armed, (airborne, alt_m, armed)   # really down and disarmed
    end = [e for e in _events(tmp_path) if e["event"] == "failsafe_end"][-1]
    assert end["evidence"]["verdict"] == "ground" and "position" in end["evidence"]["votes"], end
    assert "rtl (test)" in [e.get("call") for e in _events(tmp_path) if e["event"] == "failsafe_commanded"]


def test_the_failsafe_on_a_landed_armed_vehicle_disarms_and_never_commands_a_climb(tmp_path):
    """Armed on the ground in GUIDED (a refused sortie before takeoff): the failsafe must disarm it and send
    no RTL, takeoff or mode change (ArduCopter took off to 15 m on the old RTL)."""
    core = make_vehicle(preroll_s=BOOTED_S, speedup=20.0)
    core._params["DISARM_DELAY"].value = 0.0          # it would never auto-disarm

    async def go(sim):
        agent = agent_for(sim.port, tmp_path, failsafe=FS)
        tasks = await connected(agent)
        try:
            await agent.set_mode("guided")
            await agent.wait_for(lambda: agent.view.t_s > 45.0, 30.0, "the position estimate")
            await agent.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, (1, 0, 0, 0, 0, 0, 0), name="arm")
            await agent.wait_for(lambda: agent.view.armed, 5.0, "armed")
            n0 = sim.call(lambda: len(sim.core.command_log))
            outcome = await asyncio.wait_for(agent.failsafe("sortie refused", label="test"), 30.0)
            after = sim.call(lambda: list(sim.core.command_log)[n0:])
            return agent, outcome, after, _truth(sim)
        finally:
            close(agent, tasks)

    with SimThread(core) as sim:
        agent, outcome, after, (airborne, alt_m, armed) = asyncio.run(go(sim))
    names = [c[2] for c in after]
    assert outcome == "on_ground" and not airborne and not armed, (outcome, airborne, armed)
    assert not any(n in ("NAV_RETURN_TO_LAUNCH", "NAV_TAKEOFF", "DO_SET_MODE", "NAV_LAND") for n in names), names
    assert "COMPONENT_ARM_DISARM" in names
    ev = [e["event"] for e in _events(tmp_path)]
    assert "failsafe_on_ground" in ev and "failsafe_commanded" not in ev
    assert agent.left_unsafe is None


class _LandedAutopilot(threading.Thread):
    """A pymavlink autopilot on the ground, armed, that refuses a plain disarm (MAV_RESULT_FAILED) and
    accepts a forced one (param2 21196); it streams GLOBAL_POSITION_INT (0 m) and EXTENDED_SYS_STATE with
    ``landed_state`` at 10 Hz."""

    def __init__(self, landed_state):
        super().__init__(daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.02)
        self.port = self.sock.getsockname()[1]
        self.mav = mav.MAVLink(None, srcSystem=1, srcComponent=1)
        self.landed_state, self.armed, self.peer = landed_state, True, None
        self.stop = threading.Event()
        self.received = []

    def run(self):
        last, t0 = 0.0, time.monotonic()
        while not self.stop.is_set():
            try:
                data, addr = self.sock.recvfrom(2048)
                self.peer = addr
                for m in self.mav.parse_buffer(data) or []:
                    if m.get_type() == "COMMAND_LONG" and m.target_system == 1:
                        self.received.append((m.command, m.param1, m.param2))
                        res = mav.MAV_RESULT_ACCEPTED
                        if m.command == mav.MAV_CMD_COMPONENT_ARM_DISARM and m.param1 == 0:
                            if abs(m.param2 - 21196) < 0.5:
                                self.armed = False
                            else:
                                res = mav.MAV_RESULT_FAILED
                        # addressed to the sender, as an autopilot does (the agent takes no ACK for another)
                        ack = mav.MAVLink_command_ack_message(m.command, res, 0, 0, m.get_srcSystem(),
                                                              m.get_srcComponent())
                        self.sock.sendto(ack.pack(self.mav), addr)
            except socket.timeout:
                pass
            now = time.monotonic()
            if self.peer and now - last > 0.1:
                last = now
                base = 81 | (mav.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
                ms = int((now - t0) * 1000) + 1000
                for msg in (mav.MAVLink_heartbeat_message(2, 3, base, 9, 4, 3),
                            mav.MAVLink_global_position_int_message(ms, 0, 0, 100000, 120, 0, 0, 2, 0),
                            mav.MAVLink_extended_sys_state_message(0, self.landed_state)):
                    self.sock.sendto(msg.pack(self.mav), self.peer)
        self.sock.close()


@pytest.mark.parametrize("landed_state,forced", [(mav.MAV_LANDED_STATE_ON_GROUND, True),
                                                  (mav.MAV_LANDED_STATE_LANDING, False)], ids=["on_ground", "landing"])
def test_a_refused_disarm_is_forced_only_when_landed_state_and_position_agree(tmp_path, landed_state, forced):
    ap = _LandedAutopilot(landed_state)
    ap.start()

    async def go():
        agent = agent_for(ap.port, tmp_path, failsafe=FS, link=LinkParams(disarm_retries=1, command_timeout_s=0.3))
        from agent.adapters.mavlink_link import open_link

        agent._tick = asyncio.Event()
        agent.link = await open_link(agent.mavlink_spec, agent.on_message, source_system=1, target_system=1,
                                     target_component=1)
        hb = asyncio.create_task(agent.heartbeat_task())
        try:
            await agent.wait_for(lambda: agent.link_alive() and math.isfinite(agent.view.t_s), 5.0, "telemetry")
            return agent, await agent.disarm_on_ground()
        finally:
            close(agent, [hb])

    try:
        agent, ok = asyncio.run(go())
    finally:
        ap.stop.set()
        ap.join(2)
    force = [p2 for c, p1, p2 in ap.received if c == mav.MAV_CMD_COMPONENT_ARM_DISARM and abs(p2 - 21196) < 0.5]
    plain = [p2 for c, p1, p2 in ap.received if c == mav.MAV_CMD_COMPONENT_ARM_DISARM and p2 == 0]
    assert len(plain) >= 2                      # tried and retried first
    assert bool(force) is forced and ok is forced
    assert (agent.left_unsafe is None) is forced and (agent.exit_code == 6) is (not forced)


def _agent_with(results, **state):
    from agent.adapters.toml_config import load_model_params
    from agent.runtime.agent import Agent
    from agent.config import AgentConfig

    a = Agent(AgentConfig(flight_log="/dev/null"), load_model_params(), "udpin:127.0.0.1:0")
    a.results = results
    for k, v in state.items():
        setattr(a, k, v)
    a.log.close()
    return a


def test_the_exit_code_tells_delivered_refused_and_failed_apart():
    ok = {"outcome": "success", "delivered": True}
    refused = {"outcome": "safe_abort", "delivered": False}
    assert _agent_with([ok, refused]).exit_code == 0                      # delivered
    assert _agent_with([refused, refused]).exit_code == 5                 # refused everything, vehicle safe
    assert _agent_with([]).exit_code == 5                                 # nothing to fly
    assert _agent_with([{"outcome": "return_failure", "delivered": True}]).exit_code == 1
    assert _agent_with([refused], failsafe_reasons=["x"]).exit_code == 3  # failsafe, on the ground, disarmed
    assert _agent_with([ok], left_unsafe="armed on the ground: disarm refused").exit_code == 6
    assert _agent_with([], preflight_blocked="pack").exit_code == 4


def test_the_service_restart_rule_and_the_readme_know_every_exit_code():
    unit = (REPO_ROOT / "deploy" / "ewr-agent.service").read_text()
    rule = next(ln for ln in unit.splitlines() if ln.startswith("RestartPreventExitStatus="))
    assert set(rule.split("=", 1)[1].split()) == {"1", "2", "3", "4", "5", "6"}
    assert "SuccessExitStatus=5" in unit
    readme = (REPO_ROOT / "README.md").read_text()
    assert "5 refused everything" in readme and "6 failed unsafe" in readme


def test_ground_evidence_needs_two_fresh_sources_and_no_contradiction():
    from agent.runtime.failsafe import GroundEvidence, ground_votes, verdict

    fp = FailsafeParams()
    G, L, A = mav.MAV_LANDED_STATE_ON_GROUND, mav.MAV_LANDED_STATE_LANDING, mav.MAV_LANDED_STATE_IN_AIR
    v = lambda **kw: verdict(*ground_votes(fp, **kw))                       # noqa: E731
    assert v(landed_state=G, rel_alt_m=1.98, vd_m_s=0.0, armed=True) == "ground"     # PX4's touchdown reading
    assert v(landed_state=None, rel_alt_m=-4.5, vd_m_s=0.0, armed=False) == "ground"  # PX4 after RTL: below home
    assert v(landed_state=None, rel_alt_m=30.0, vd_m_s=0.0, armed=False) == "air"     # a forged disarmed bit
    assert v(landed_state=None, rel_alt_m=None, vd_m_s=None, armed=False) == "unknown"  # the bit alone: nothing
    assert v(landed_state=A, rel_alt_m=0.2, vd_m_s=0.0, armed=False) == "air"         # the autopilot says flying
    assert v(landed_state=L, rel_alt_m=0.0, vd_m_s=0.0, armed=True) == "settled"      # ArduCopter's stuck detector
    assert v(landed_state=G, rel_alt_m=2.0, vd_m_s=0.6, armed=True) == "air"          # still sinking
    ev = GroundEvidence()
    votes, against = ground_votes(fp, landed_state=G, rel_alt_m=0.0, vd_m_s=0.0, armed=False)
    ev.update(10.0, votes, against)
    assert not ev.held("ground", 12.0, 3.0) and ev.held("ground", 13.0, 3.0)
    ev.update(13.5, *ground_votes(fp, landed_state=None, rel_alt_m=25.0, vd_m_s=0.0, armed=False))
    assert not ev.held("ground", 20.0, 3.0)                                           # one reading resets the hold
