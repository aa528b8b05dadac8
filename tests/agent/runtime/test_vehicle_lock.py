"""Issues 23.1 / 26.1 / 26.4 / 26.7: the vehicle lock and the agent's own ACKs, attacked on loopback.

sim_bridge runs in this test's event loop (a :class:`VehicleServer`, real UDP sockets on 127.0.0.1) next to
the agent's :class:`VehicleLink`; attackers, ground stations and routers are pymavlink sockets, MAVProxy
(``mavproxy.py``, a pip package) and a small UDP relay. Each test is a few seconds of wall time.
"""

from __future__ import annotations

import asyncio
import json
import math
import random
import shutil
import socket
import subprocess
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from agent.adapters.toml_config import load_model_params
from agent.runtime.agent import Agent
from agent.config import AgentConfig, LinkParams
from sim_bridge.autopilot.vehicle import VehicleServer
from tests.sim_bridge.autopilot.test_mavlink_vehicle import make_core

pytestmark = pytest.mark.timeout(90)
LOOP = "127.0.0.1"


def _events(path):
    return [json.loads(x) for x in path.read_text().splitlines()] if path.exists() else []


def _key(seed: int) -> bytes:
    return random.Random(seed).randbytes(32)


def _agent(tmp_path, spec="udpin:127.0.0.1:0", key=None, **link):
    kf = ""
    if key is not None:
        kf = str(tmp_path / "signing.key")
        (tmp_path / "signing.key").write_text(key.hex() + "\n")
    lp = LinkParams(heartbeat_timeout_s=2.0, signing_key_file=kf, require_signing=key is not None, **link)
    a = Agent(AgentConfig(link=lp, flight_log=str(tmp_path / "flight.jsonl")), load_model_params(), spec)
    a._tick = asyncio.Event()
    return a


async def _open(a):
    a.link = await a.vlink.open(a.mavlink_spec, a.on_message)
    return asyncio.create_task(a.heartbeat_task())


async def _vehicle(send_to, key=None, speedup=20.0, **kw):
    core = make_core(profile="ardupilot", speedup=speedup, signing_key=key, require_signing=key is not None, **kw)
    srv = VehicleServer(core, udp=(LOOP, 0), send_to=send_to)
    await srv.start()
    return core, srv, asyncio.create_task(srv.run())


async def _stop(srv, task):
    srv.stop()
    await task
    await srv.aclose()


async def _until(pred, timeout_s, what):
    t_end = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > t_end:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(0.02)


def _udp():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind((LOOP, 0))
    s.setblocking(False)
    return s


def _drain(s) -> list[bytes]:
    out = []
    try:
        while True:
            out.append(s.recv(4096))
    except BlockingIOError:
        return out


def _msgid(d: bytes) -> int:
    return d[7] | (d[8] << 8) | (d[9] << 16) if d and d[0] == 0xFD else -1


# ---------------------------------------------------------------- 23.1: a replay never takes the lock
@pytest.mark.parametrize("previous", [False, True], ids=["heartbeats", "previous_session"])
def test_a_replayed_signed_heartbeat_before_the_vehicle_never_takes_the_lock(tmp_path, previous):
    """Signed frames of the vehicle recorded a moment earlier (valid signatures, within the skew) are replayed
    from another socket before the vehicle's first frame, and again all along: its HEARTBEATs, or everything
    it sent during an agent's previous session (that agent's challenge answered, its REQUEST_MESSAGE
    acknowledged, AUTOPILOT_VERSION). The agent challenges that address, gets no answer to its own nonce,
    never locks onto it, and locks onto the real vehicle when it appears."""
    key = _key(23)

    async def go():
        rec = _udp()
        prev = hb0 = None
        if previous:                                                  # an earlier agent, heard by the attacker
            (tmp_path / "prev").mkdir()
            prev = _agent(tmp_path / "prev", key=key)
            hb0 = await _open(prev)
        _, srv, task = await _vehicle([rec.getsockname()] + ([prev.link.local_address] if prev else []), key)
        if prev:
            await _until(prev.link_alive, 5.0, "the earlier agent's lock")
            await prev.command(mav.MAV_CMD_REQUEST_MESSAGE, (mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0))
            hb0.cancel()
            prev.link.close()
            prev.log.close()
        await asyncio.sleep(0.5)
        await _stop(srv, task)
        recorded = [d for d in _drain(rec) if previous or _msgid(d) == 0]
        assert len(recorded) >= 3, "nothing recorded"
        if previous:
            assert {0, 77, 111, 148} <= {_msgid(d) for d in recorded}
        a = _agent(tmp_path, key=key)
        hb = await _open(a)
        port = a.link.local_address
        attacker = _udp()
        try:
            for d in recorded:                                        # before the vehicle's first frame
                attacker.sendto(d, port)
            await asyncio.sleep(0.3)
            early = (a.link.locked, a.link.peer)
            _, srv, task = await _vehicle([port], key)                # the real vehicle appears
            t_end, i = time.monotonic() + 4.0, 0
            while time.monotonic() < t_end and not (a.link.peer == srv.udp_address and a.link_alive()):
                attacker.sendto(recorded[i % len(recorded)], port)    # replays go on
                i += 1
                await asyncio.sleep(0.02)
            got = a.link.peer, a.link_alive()
            r = None
            if got[1]:
                r = await a.command(mav.MAV_CMD_REQUEST_MESSAGE,
                                    (mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0))
            heard = _drain(attacker)
            await _stop(srv, task)
            return early, got, srv.udp_address, r, heard, a
        finally:
            hb.cancel()
            attacker.close()
            rec.close()
            a.link.close()
            a.log.close()

    early, (peer, alive), vehicle_addr, result, heard, a = asyncio.run(go())
    assert early[0] is False, f"a replayed heartbeat locked the link onto {early[1]}"
    assert peer == vehicle_addr and alive, (peer, vehicle_addr, dict(a.link.stats.rejected))
    assert result == mav.MAV_RESULT_ACCEPTED
    # the attacker heard only challenges (signed TIMESYNC requests), never the agent's heartbeats or commands
    assert heard and all(_msgid(d) == 111 for d in heard), sorted({_msgid(d) for d in heard})
    log = _events(tmp_path / "flight.jsonl")
    locks = [r for r in log if r["event"] == "vehicle_locked"]
    assert len(locks) == 1 and locks[0]["authenticated"] is True
    assert locks[0]["address"] == f"{vehicle_addr[0]}:{vehicle_addr[1]}"
    assert not [r for r in log if r["event"] == "vehicle_moved"]


# ---------------------------------------------------------------- a spoofer with the right sysid
def test_a_spoofer_with_the_vehicles_ids_never_moves_or_feeds_the_lock(tmp_path):
    """Unsigned, locked on the vehicle: another socket sends HEARTBEATs (disarmed, LAND) and 0 % batteries as
    system 1 / component 1 at 50 Hz while the vehicle is alive, then heartbeats of another component of the
    same system after the vehicle has gone silent: the lock never moves and nothing of it reaches the agent."""
    async def go():
        a = _agent(tmp_path)
        hb = await _open(a)
        port = a.link.local_address
        _core, srv, task = await _vehicle([port])
        spoof = _udp()
        same = mav.MAVLink(None, srcSystem=1, srcComponent=1)
        gimbal = mav.MAVLink(None, srcSystem=1, srcComponent=154)
        try:
            await _until(a.link_alive, 5.0, "the vehicle")
            vehicle = a.link.peer
            t_end = time.monotonic() + 2.5
            while time.monotonic() < t_end:
                spoof.sendto(mav.MAVLink_heartbeat_message(2, 3, 0, 9, 4, 3).pack(same), port)
                spoof.sendto(mav.MAVLink_battery_status_message(0, 0, 1, 2500, [11100] + [65535] * 9, 500, -1, -1,
                                                                0).pack(same), port)
                await asyncio.sleep(0.02)
            during = a.link.peer, a.view.battery_pct, a.view.custom_mode
            await _stop(srv, task)                                     # the vehicle goes silent
            t_end = time.monotonic() + 3.0
            while time.monotonic() < t_end:
                spoof.sendto(mav.MAVLink_heartbeat_message(2, 3, 0, 9, 4, 3).pack(gimbal), port)
                await asyncio.sleep(0.05)
            return vehicle, during, a.link.peer, _drain(spoof), a
        finally:
            hb.cancel()
            spoof.close()
            a.link.close()
            a.log.close()

    vehicle, (peer, batt, mode), after, heard, a = asyncio.run(go())
    assert peer == vehicle and after == vehicle
    assert batt != 0.0 and mode != 9, (batt, mode)
    assert heard == [], "the agent answered the spoofer"
    assert a.link.stats.rejected["wrong_address"] > 100
    assert not [r for r in _events(tmp_path / "flight.jsonl") if r["event"] == "vehicle_moved"]


# ---------------------------------------------------------------- 26.1 / 26.7: a router restart
def _mavproxy(master_port: int, out_port: int, workdir) -> subprocess.Popen:
    return subprocess.Popen(["mavproxy.py", f"--master=udpin:{LOOP}:{master_port}", f"--out=udp:{LOOP}:{out_port}",
                             "--daemon", "--non-interactive", "--nowait", "--streamrate=-1", "--default-modules=",
                             f"--state-basedir={workdir}", f"--logfile={workdir}/mav.tlog"],
                            cwd=workdir, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _kill(p: subprocess.Popen) -> None:
    if p.poll() is None:
        p.kill()
    p.wait(10)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((LOOP, 0))
        return s.getsockname()[1]


@pytest.mark.timeout(150)
@pytest.mark.skipif(shutil.which("mavproxy.py") is None, reason="MAVProxy not installed (pip install MAVProxy)")
@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_the_lock_follows_the_vehicle_through_a_router_restart_mid_flight(tmp_path, signed):
    """sim_bridge -> MAVProxy -> the agent (udpin). The agent takes off to 20 m through the router; MAVProxy is
    killed and started again, so the vehicle's frames now come from a new source port: the agent logs
    vehicle_moved (old and new address), hears the vehicle again and its commands reach it (a reposition is
    acknowledged and flown). With signing, the move waits for fresh signed frames and the challenge answered."""
    key = _key(26) if signed else None
    wd = tmp_path / "mavproxy"
    wd.mkdir()

    async def go():
        a = _agent(tmp_path, key=key)
        hb = await _open(a)
        master = _free_port()
        _core, srv, task = await _vehicle([(LOOP, master)], key)
        router = _mavproxy(master, a.link.local_address[1], wd)
        try:
            await _until(a.link_alive, 10.0, "the vehicle through MAVProxy")
            first = a.link.peer
            await a.sync_vehicle(10.0)
            await a.set_mode("guided")
            t_end = time.monotonic() + 30.0
            while True:                         # armable once the EKF has its origin
                try:
                    await a.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, (1, 0, 0, 0, 0, 0, 0), name="arm")
                    break
                except Exception:
                    if time.monotonic() > t_end:
                        raise
                    await asyncio.sleep(0.3)
            await a.command(mav.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, math.nan, 0, 0, 20.0), name="takeoff")
            await _until(lambda: a.view.rel_alt_m > 10.0, 30.0, "10 m")
            _kill(router)                       # the router restarts: a new source port
            router = _mavproxy(master, a.link.local_address[1], wd)
            await _until(lambda: a.link.peer not in (None, first) and a.link_alive(), 20.0,
                         "the vehicle from the restarted router")
            alt = a.view.rel_alt_m
            await a.goto(100.0, 0.0)            # a command through the new router, acknowledged
            await _until(lambda: a.view.vn_m_s > 1.0, 20.0, "the vehicle flying north")
            return first, a.link.peer, alt, a
        finally:
            _kill(router)
            hb.cancel()
            await _stop(srv, task)
            a.link.close()
            a.log.close()

    first, second, alt, a = asyncio.run(go())
    assert second != first and alt > 5.0 and a.counters["vehicle_moves"] == 1
    moves = [r for r in _events(tmp_path / "flight.jsonl") if r["event"] == "vehicle_moved"]
    assert len(moves) == 1, moves
    assert moves[0]["old"] == f"{first[0]}:{first[1]}" and moves[0]["new"] == f"{second[0]}:{second[1]}"
    assert moves[0]["authenticated"] is signed and moves[0]["silent_s"] >= 2.0


# ---------------------------------------------------------------- 26.4: ACKs for the agent alone
class _DelayRelay(asyncio.DatagramProtocol):
    """agent (udpout) <-> relay <-> sim: COMMAND_ACKs addressed to the agent are held ``hold_s`` (a loaded
    link), or dropped (``hold_s`` None); everything else passes at once."""

    def __init__(self, sim_addr, hold_s):
        self.sim_addr, self.hold_s = sim_addr, hold_s
        self.agent_addr = self.transport = self.sim_side = None
        self.held = 0

    def connection_made(self, t):
        self.transport = t

    def datagram_received(self, data, addr):
        self.agent_addr = addr
        self.sim_side.sendto(data, self.sim_addr)

    def from_sim(self, data):
        if self.agent_addr is None:
            return
        if _msgid(data) == 77:
            m = mav.MAVLink(None).parse_buffer(data)[0]
            if m.target_system == 1 and m.target_component == 191:
                self.held += 1
                if self.hold_s is not None:
                    asyncio.get_running_loop().call_later(self.hold_s, self.transport.sendto, data, self.agent_addr)
                return
        self.transport.sendto(data, self.agent_addr)


class _SimSide(asyncio.DatagramProtocol):
    def __init__(self, relay):
        self.relay = relay

    def datagram_received(self, data, addr):
        self.relay.from_sim(data)


@pytest.mark.parametrize("case", ["refusal_while_ours_is_late", "acceptance_while_ours_is_lost"])
def test_another_clients_command_ack_never_answers_the_agents_request(tmp_path, case):
    """A ground station (255/190) talks to the same autopilot and floods SET_MESSAGE_INTERVAL: for WIND_COV
    (231, DENIED by ArduPilot) while the agent's own ACK is held 0.25 s, or for 33 (ACCEPTED) while the agent's
    own ACKs are lost. The autopilot's answers to the ground station reach the agent too; they never fail
    (MAV_RESULT_DENIED) nor complete (ACCEPTED) the agent's SET_MESSAGE_INTERVAL(33)."""
    late = case == "refusal_while_ours_is_late"

    async def go():
        loop = asyncio.get_running_loop()
        _core, srv, task = await _vehicle([])
        relay = _DelayRelay(srv.udp_address, 0.25 if late else None)
        t_in, _ = await loop.create_datagram_endpoint(lambda: relay, local_addr=(LOOP, 0))
        t_out, _ = await loop.create_datagram_endpoint(lambda: _SimSide(relay), local_addr=(LOOP, 0))
        relay.sim_side = t_out
        a = _agent(tmp_path, spec=f"udpout:{LOOP}:{t_in.get_extra_info('sockname')[1]}", command_retries=1)
        hb = await _open(a)
        gcs = _udp()
        g = mav.MAVLink(None, srcSystem=255, srcComponent=190)
        gcs.sendto(mav.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(g), srv.udp_address)
        stop = asyncio.Event()

        async def ground_station():
            while not stop.is_set():
                gcs.sendto(mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                            231 if late else 33, 1e5, 0, 0, 0, 0, 0).pack(g),
                           srv.udp_address)
                _drain(gcs)
                await asyncio.sleep(0.01)
        try:
            await _until(a.link_alive, 5.0, "the vehicle")
            flood = asyncio.create_task(ground_station())
            await asyncio.sleep(0.1)
            try:
                r = await a.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, (33, 1e5, 0, 0, 0, 0, 0),
                                    name="set_message_interval(33)")
            except Exception as exc:     # noqa: BLE001 - the outcome is asserted below
                r = exc
            stop.set()
            await flood
            return r, a, relay
        finally:
            hb.cancel()
            gcs.close()
            t_in.close()
            t_out.close()
            await _stop(srv, task)
            a.link.close()
            a.log.close()

    from agent.runtime.common import CommandError

    r, a, relay = asyncio.run(go())
    if late:
        assert r == mav.MAV_RESULT_ACCEPTED, f"the ground station's refusal answered the agent: {r!r}"
    else:
        assert isinstance(r, CommandError) and r.result is None, f"the ground station's ACK answered the agent: {r!r}"
        assert relay.held >= 2                        # both of the agent's attempts were answered, and lost
    assert a.link.stats.rejected["ack_not_ours"] > 5, dict(a.link.stats.rejected)


# ---------------------------------------------------------------- the challenge is what moves a signed lock
class _Relay(asyncio.DatagramProtocol):
    """sim -> agent, and (``both``) agent -> sim; ``on`` False drops everything."""

    def __init__(self, agent_addr, sim_addr, both=True):
        self.agent_addr, self.sim_addr, self.both, self.on = agent_addr, sim_addr, both, True
        self.transport = None

    def connection_made(self, t):
        self.transport = t

    def datagram_received(self, data, addr):
        if not self.on:
            return
        if addr == self.sim_addr:
            self.transport.sendto(data, self.agent_addr)
        elif self.both:
            self.transport.sendto(data, self.sim_addr)


def test_fresh_signed_frames_from_a_one_way_relay_never_move_the_lock_without_the_challenge(tmp_path):
    """Signed, locked through relay A. A second socket B forwards every frame of the vehicle to the agent (fresh,
    validly signed: the vehicle's own) but nothing back. A is cut: the locked address is silent, B's frames are
    fresh, yet B never answers the challenge, so the lock stays; once B forwards both ways (a real router) the
    challenge is answered there and the lock moves to B."""
    key = _key(7)

    async def go():
        loop = asyncio.get_running_loop()
        a = _agent(tmp_path, key=key)
        hb = await _open(a)
        port = a.link.local_address
        sim_port = _free_port()
        ra, rb = _Relay(port, (LOOP, sim_port)), _Relay(port, (LOOP, sim_port), both=False)
        ta, _ = await loop.create_datagram_endpoint(lambda: ra, local_addr=(LOOP, 0))
        tb, _ = await loop.create_datagram_endpoint(lambda: rb, local_addr=(LOOP, 0))
        core = make_core(profile="ardupilot", speedup=20.0, signing_key=key, require_signing=True)
        srv = VehicleServer(core, udp=(LOOP, sim_port), send_to=[ta.get_extra_info("sockname")[:2],
                                                                 tb.get_extra_info("sockname")[:2]])
        await srv.start()
        task = asyncio.create_task(srv.run())
        try:
            await _until(a.link_alive, 5.0, "the vehicle through A")
            first = a.link.peer
            ra.on = False                                  # A is cut; B goes on forwarding, one way
            await asyncio.sleep(4.0)
            cand = a.vlink.candidates.get(tb.get_extra_info("sockname")[:2])
            one_way = a.link.peer, None if cand is None else (cand.challenges, cand.answered_wall)
            rb.both = True                                 # B becomes a router
            await _until(lambda: a.link.peer == tb.get_extra_info("sockname")[:2] and a.link_alive(), 5.0,
                         "the move to B")
            return first, one_way, a
        finally:
            hb.cancel()
            ta.close()
            tb.close()
            await _stop(srv, task)
            a.link.close()
            a.log.close()

    first, (peer, cand), a = asyncio.run(go())
    assert peer == first, "fresh frames without the challenge answered moved the lock"
    assert cand is not None and cand[0] >= 2 and not math.isfinite(cand[1]), cand
    moves = [r for r in _events(tmp_path / "flight.jsonl") if r["event"] == "vehicle_moved"]
    assert len(moves) == 1 and moves[0]["authenticated"] is True
    assert a.vlink.report() == {"state": "locked", "peer": moves[0]["new"], "authenticated": True, "moves": 1}


def test_the_first_peer_lock_is_said_spoofable_in_the_log_and_the_preflight(tmp_path):
    from agent.runtime.preflight import OK, WARN, _lock_check

    async def go(key):
        a = _agent(tmp_path, key=key)
        hb = await _open(a)
        try:
            return _lock_check(a), a.vlink.spoofable()
        finally:
            hb.cancel()
            a.link.close()
            a.log.close()

    (unsigned, sp_u), (signed, sp_s) = asyncio.run(go(None)), asyncio.run(go(_key(1)))
    assert unsigned.level == WARN and "spoofable" in unsigned.detail and sp_u
    assert signed.level == OK and not sp_s
    modes = [r for r in _events(tmp_path / "flight.jsonl") if r["event"] == "vehicle_lock_mode"]
    assert [m["spoofable"] for m in modes] == [True, False]


def test_signed_frames_older_than_the_skew_or_than_the_last_seen_are_not_even_challenged(tmp_path):
    """Signed HEARTBEATs whose signing timestamp is 30 s behind the local clock (signing_skew_s = 10) never make
    a candidate: no challenge is sent; nor does one behind a timestamp already seen on the link."""
    from agent.adapters.mavlink_link import signing_timestamp_now

    key = _key(5)

    def signer(behind_s):
        m = mav.MAVLink(None, srcSystem=1, srcComponent=1)
        m.signing.secret_key, m.signing.sign_outgoing, m.signing.link_id = key, True, 0
        m.signing.timestamp = signing_timestamp_now() - int(behind_s * 1e5)
        return m

    async def go():
        a = _agent(tmp_path, key=key, signing_skew_s=10.0)
        hb = await _open(a)
        port = a.link.local_address
        s1, s2 = _udp(), _udp()
        try:
            old, fresh = signer(30.0), signer(0.0)
            for _ in range(5):
                s1.sendto(mav.MAVLink_heartbeat_message(2, 3, 81, 4, 4, 3).pack(old), port)
            await asyncio.sleep(0.2)
            stale = a.link.stats.rejected["lock_stale_signed"], dict(a.vlink.candidates), _drain(s1)
            s2.sendto(mav.MAVLink_heartbeat_message(2, 3, 81, 4, 4, 3).pack(fresh), port)   # fresh: challenged
            await asyncio.sleep(0.2)
            behind = signer(5.0)                     # within the skew, but behind what s2 sent
            s1.sendto(mav.MAVLink_heartbeat_message(2, 3, 81, 4, 4, 3).pack(behind), port)
            await asyncio.sleep(0.2)
            return stale, _drain(s2), _drain(s1), list(a.vlink.candidates), a
        finally:
            hb.cancel()
            s1.close()
            s2.close()
            a.link.close()
            a.log.close()

    (n_stale, cands, heard_old), heard_fresh, heard_behind, cands_after, a = asyncio.run(go())
    assert n_stale == 5 and cands == {} and heard_old == []
    assert [_msgid(d) for d in heard_fresh] == [111]           # the fresh one was challenged
    assert heard_behind == [] and len(cands_after) == 1 and a.link.locked is False
    skew = [r for r in _events(tmp_path / "flight.jsonl") if r["event"] == "signing_clock_skew"]
    assert len(skew) == 1 and skew[0]["skew_s"] >= 29.0
