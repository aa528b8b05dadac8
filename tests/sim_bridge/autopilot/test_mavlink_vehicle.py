"""sim_bridge's MAVLink vehicle against a pymavlink client over real loopback sockets, plus fuzzing.

The vehicle runs in a background thread with its own asyncio loop (``SimThread``); the client is a
small blocking pymavlink codec on a UDP socket bound to a free port on 127.0.0.1. Every wait is
bounded. The bulk of the fuzz (>= 100,000 frames) drives the sans-I/O core directly; a few thousand
frames go over the real socket.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import dataclasses
import math
import os
import random
import re
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_bridge.autopilot.vehicle import (AUTO, GUIDED, LAND, LOITER, RTL, STABILIZE, MavlinkVehicle, VehicleServer,
                                        load_signing_key)
from sim_bridge.params import DEFAULT_SIM_CONFIG, SimConfig, load_sim_config
from sim_bridge.wind.logs import read_wind_log

from tests.paths import REPO, WIND_DATA, needs_shared_wind

M = mavlink
WIND_LOG = WIND_DATA / "iem_asos_CLE_2010-10-23_28_storm.csv"   # the public log, read in place
NAN = float("nan")
KEY = bytes(range(32))

pytestmark = [pytest.mark.timeout(120), needs_shared_wind]   # every vehicle here flies the CLE log


# ---------------------------------------------------------------- fixtures and helpers
def sim_config() -> SimConfig:
    return load_sim_config() if Path(DEFAULT_SIM_CONFIG).exists() else SimConfig()


_SERIES = None


def wind_series():
    global _SERIES
    if _SERIES is None:
        _SERIES = read_wind_log(WIND_LOG)
    return _SERIES


def make_core(**kw) -> MavlinkVehicle:
    cfg = kw.pop("cfg", None) or sim_config()
    kw.setdefault("seed", 7)
    kw.setdefault("speedup", 20.0)
    kw.setdefault("profile", "legacy")          # these tests were written for the pre-profile behavior
    return MavlinkVehicle(cfg, wind_series(), **kw)


class SimThread:
    """A VehicleServer on 127.0.0.1 (free ports) in a daemon thread with its own event loop."""

    def __init__(self, core: MavlinkVehicle, tcp: bool = False):
        self.core = core
        self.tcp = tcp
        self._ready = threading.Event()
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._main, name="sim-bridge", daemon=True)

    def __enter__(self) -> "SimThread":
        self.thread.start()
        assert self._ready.wait(10), "sim thread did not start"
        if self.error:
            raise self.error
        return self

    def __exit__(self, *exc) -> None:
        self.loop.call_soon_threadsafe(self.server.stop)
        self.thread.join(10)
        assert not self.thread.is_alive(), "sim thread did not stop"
        if self.error:
            raise self.error

    def _main(self) -> None:
        try:
            asyncio.run(self._amain())
        except BaseException as exc:             # noqa: BLE001 - reported to the test thread
            self.error = exc
            self._ready.set()

    async def _amain(self) -> None:
        self.loop = asyncio.get_running_loop()
        self.server = VehicleServer(self.core, udp=("127.0.0.1", 0), tcp=("127.0.0.1", 0) if self.tcp else None)
        await self.server.start()
        self.port = self.server.udp_address[1]
        self.tcp_port = self.server.tcp_address[1] if self.server.tcp_address else None
        self._ready.set()
        try:
            await self.server.run()
        finally:
            await self.server.aclose()

    def call(self, fn):
        """Run ``fn()`` on the simulator's loop thread and return its result (a consistent read)."""
        fut: concurrent.futures.Future = concurrent.futures.Future()

        def run():
            try:
                fut.set_result(fn())
            except BaseException as exc:         # noqa: BLE001
                fut.set_exception(exc)

        self.loop.call_soon_threadsafe(run)
        return fut.result(5)


def setup_signing(mav: mavlink.MAVLink, key: bytes, link_id: int) -> None:
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.link_id = link_id
    mav.signing.timestamp = int((time.time() - 1420070400) * 100_000)


class Client:
    """Blocking pymavlink ground station on a UDP (or TCP) socket, every receive bounded by a deadline."""

    def __init__(self, port: int, *, sysid: int = 255, compid: int = 190, key: bytes | None = None,
                 link_id: int = 1, tcp: bool = False):
        self.addr = ("127.0.0.1", port)
        self.tcp = tcp
        if tcp:
            self.sock = socket.create_connection(self.addr, timeout=5)
        else:
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
            self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.mav = mavlink.MAVLink(None, sysid, compid)
        self.rx = mavlink.MAVLink(None, sysid, compid)
        self.rx.robust_parsing = True
        if key is not None:
            setup_signing(self.mav, key, link_id)
            self.rx.signing = self.mav.signing
            self.rx.signing.allow_unsigned_callback = lambda _m, _i: False
        self.inbox: collections.deque = collections.deque()
        self.bad = 0

    def close(self) -> None:
        self.sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def pack(self, msg) -> bytes:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        return buf

    def send(self, msg) -> None:
        self.send_raw(self.pack(msg))

    def send_raw(self, data: bytes) -> None:
        if self.tcp:
            self.sock.sendall(data)
        else:
            self.sock.sendto(data, self.addr)

    def _poll(self, timeout: float) -> None:
        end = time.monotonic() + timeout
        while True:
            try:
                data = self.sock.recv(65536)
            except (socket.timeout, BlockingIOError):
                if time.monotonic() >= end:
                    return
                continue
            for m in self.rx.parse_buffer(data) or ():
                if isinstance(m, (mavlink.MAVLink_bad_data, mavlink.MAVLink_unknown)):
                    self.bad += 1
                else:
                    self.inbox.append(m)
            if not self.tcp:
                self.rx.buf, self.rx.buf_index = bytearray(), 0
            if time.monotonic() >= end:
                return

    def recv_match(self, types, cond=None, timeout: float = 5.0):
        """The next message of ``types`` satisfying ``cond`` (consuming everything before it), or None."""
        types = {types} if isinstance(types, str) else set(types)
        end = time.monotonic() + timeout
        while True:
            while self.inbox:
                m = self.inbox.popleft()
                if m.get_type() in types and (cond is None or cond(m)):
                    return m
            left = end - time.monotonic()
            if left <= 0:
                return None
            self._poll(min(left, 0.05))

    def collect(self, seconds: float) -> list:
        self.inbox.clear()
        self._poll(seconds)
        out = list(self.inbox)
        self.inbox.clear()
        return out

    def connect(self) -> object:
        hb = None
        for _ in range(20):
            self.send(self.mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
            hb = self.recv_match("HEARTBEAT", lambda m: m.get_srcSystem() == 1, timeout=0.5)
            if hb is not None:
                return hb
        raise AssertionError("no heartbeat from the vehicle")

    def command_long(self, cmd: int, *params: float, confirmation: int = 0, timeout: float = 3.0, target=1):
        p = list(params) + [0.0] * (7 - len(params))
        self.inbox.clear()
        self.send(self.mav.command_long_encode(target, 1, cmd, confirmation, *p))
        return self.recv_match("COMMAND_ACK", lambda m: m.command == cmd, timeout=timeout)

    def command_int(self, cmd: int, frame: int, p1=0.0, p2=0.0, p3=0.0, p4=0.0, x=0, y=0, z=0.0, timeout=3.0):
        self.inbox.clear()
        self.send(self.mav.command_int_encode(1, 1, frame, cmd, 0, 0, p1, p2, p3, p4, x, y, z))
        return self.recv_match("COMMAND_ACK", lambda m: m.command == cmd, timeout=timeout)

    def wait(self, pred, timeout: float = 20.0, what: str = "") -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if pred():
                return
            self._poll(0.02)
            self.inbox.clear()
        raise AssertionError(f"timed out waiting for {what or pred}")


def latlon_e7(core: MavlinkVehicle, n: float, e: float) -> tuple[int, int]:
    lat, lon = core.origin.ne_to_latlon(n, e)
    return int(round(lat * 1e7)), int(round(lon * 1e7))


def upload(client: Client, items: list, drop_first_request_of: int | None = None, timeout: float = 10.0):
    """Run the upload protocol from the client side; return (MISSION_ACK, seconds until a re-request)."""
    mav = client.mav
    client.inbox.clear()
    client.send(mav.mission_count_encode(1, 1, len(items), 0))
    end = time.monotonic() + timeout
    dropped_at = rerequest_after = None
    while time.monotonic() < end:
        m = client.recv_match(["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"], timeout=end - time.monotonic())
        if m is None:
            break
        if m.get_type() == "MISSION_ACK":
            return m, rerequest_after
        if m.seq == drop_first_request_of and dropped_at is None:
            dropped_at = time.monotonic()
            continue
        if m.seq == drop_first_request_of and rerequest_after is None:
            rerequest_after = time.monotonic() - dropped_at
        client.send(items[m.seq])
    raise AssertionError("mission upload did not finish")


def item_int(client: Client, core, seq, command, n=0.0, e=0.0, alt=20.0, p1=0.0, p2=0.0, p3=0.0, p4=0.0,
             frame=M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, current=0, latlon=True):
    x, y = latlon_e7(core, n, e) if latlon else (0, 0)
    return client.mav.mission_item_int_encode(1, 1, seq, frame, command, current, 1, p1, p2, p3, p4, x, y, alt, 0)


def download(client: Client, timeout: float = 5.0) -> list:
    client.inbox.clear()
    client.send(client.mav.mission_request_list_encode(1, 1, 0))
    cnt = client.recv_match("MISSION_COUNT", timeout=timeout)
    assert cnt is not None
    items = []
    for seq in range(cnt.count):
        client.send(client.mav.mission_request_int_encode(1, 1, seq, 0))
        it = client.recv_match("MISSION_ITEM_INT", lambda m, s=seq: m.seq == s, timeout=timeout)
        assert it is not None, f"no item {seq}"
        items.append(it)
    client.send(client.mav.mission_ack_encode(1, 1, M.MAV_MISSION_ACCEPTED, 0))
    return items


def distance_home(core) -> float:
    s = core.state
    return math.hypot(s.n_m - core.home_ne[0], s.e_m - core.home_ne[1])


# ---------------------------------------------------------------- the CLI
def test_cli_subprocess_heartbeat_and_command():
    """``python -m sim_bridge --listen udp:127.0.0.1:0`` prints its port, heartbeats and answers a command."""
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.pop("EWR_SIM_PROFILE", None)
    proc = subprocess.Popen([sys.executable, "-m", "sim_bridge", "--listen", "udp:127.0.0.1:0", "--speedup", "10",
                             "--duration-s", "600", "--seed", "3", "--wind-log", str(WIND_LOG), "--profile", "legacy"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO, env=env)
    try:
        line = proc.stdout.readline()
        m = re.search(r"listening udp:127\.0\.0\.1:(\d+)", line)
        assert m, f"unexpected first line {line!r}; stderr {proc.stderr.read() if proc.poll() is not None else ''}"
        with Client(int(m.group(1))) as c:
            hb = c.connect()
            assert (hb.type, hb.autopilot, hb.custom_mode) == (M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                                STABILIZE)
            assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
            assert hb.system_status == M.MAV_STATE_STANDBY
            ack = c.command_long(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED)
            assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
            assert c.recv_match("HEARTBEAT", lambda h: h.custom_mode == GUIDED, timeout=3) is not None
    finally:
        proc.terminate()
        out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    assert "stopped at t_sim" in out and "rejected 0" in out


def test_cli_usage_errors(tmp_path):
    from sim_bridge.cli.sim import main

    assert main(["--listen", "bogus"]) == 2
    assert main(["--sysid", "0"]) == 2
    assert main(["--wind-log", str(tmp_path / "missing.csv"), "--duration-s", "1"]) == 2


def test_preroll_is_the_boot_already_run_with_nothing_sent():
    """What ``tests/agent/runtime/simthread.make_vehicle(preroll_s=...)`` relies on: ``advance_sim`` runs the boot
    (the ardupilot profile uses GPS at 41 s) at once, and the first real tick goes on from there."""
    core = MavlinkVehicle(sim_config(), wind_series(), seed=3, speedup=40.0)
    assert core.advance_sim(42.0) and core.sim_time == pytest.approx(42.0)     # the boot's frames, dropped
    assert core.state.t_s >= core.profile.position_ready_s
    core.update(1000.0)                       # the first real tick goes on from there: no catch-up burst
    core.update(1000.5)
    assert core.sim_time == pytest.approx(42.0 + 0.5 * 40.0, abs=0.05)


def test_load_signing_key_formats(tmp_path):
    hexf = tmp_path / "k.hex"
    hexf.write_text(KEY.hex() + "\n")
    raw = tmp_path / "k.bin"
    raw.write_bytes(KEY)
    phrase = tmp_path / "k.txt"
    phrase.write_text("correct horse battery staple\n")
    import hashlib

    assert load_signing_key(hexf) == KEY
    assert load_signing_key(raw) == KEY
    assert load_signing_key(phrase) == hashlib.sha256(b"correct horse battery staple").digest()


# ---------------------------------------------------------------- streams, requests, parameters
def test_streams_message_interval_requests_and_params():
    core = make_core(speedup=20.0)
    with SimThread(core) as sim, Client(sim.port) as c:
        c.connect()

        def rate(name: str, window_s: float = 0.6) -> float:
            msgs = [m for m in c.collect(window_s * 1.05) if m.get_type() == name]
            if name in ("GLOBAL_POSITION_INT", "ATTITUDE"):
                ts = [m.time_boot_ms for m in msgs]
                return (len(ts) - 1) / ((ts[-1] - ts[0]) / 1000.0) if len(ts) > 2 else 0.0
            return len(msgs) / (window_s * core.speedup)

        # default rates, in simulated time
        assert rate("GLOBAL_POSITION_INT") == pytest.approx(core.tp.position_rate_hz, rel=0.1)
        assert rate("ATTITUDE") == pytest.approx(core.tp.attitude_rate_hz, rel=0.1)
        seen = {m.get_type() for m in c.collect(0.6)}
        for name in ("HEARTBEAT", "SYS_STATUS", "GPS_RAW_INT", "ATTITUDE", "GLOBAL_POSITION_INT", "VFR_HUD",
                     "BATTERY_STATUS", "WIND", "WIND_COV", "HOME_POSITION", "EXTENDED_SYS_STATE", "MISSION_CURRENT"):
            assert name in seen, f"{name} not streamed"

        # SET_MESSAGE_INTERVAL: 2 Hz position, WIND off, then defaults back
        ack = c.command_long(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 500_000)
        assert ack.result == M.MAV_RESULT_ACCEPTED
        assert c.command_long(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_WIND, -1).result == M.MAV_RESULT_ACCEPTED
        c.collect(0.2)
        assert rate("GLOBAL_POSITION_INT", 1.0) == pytest.approx(2.0, rel=0.1)
        assert not [m for m in c.collect(0.3) if m.get_type() == "WIND"]
        c.inbox.clear()
        c.send(c.mav.command_long_encode(1, 1, M.MAV_CMD_GET_MESSAGE_INTERVAL, 0, M.MAVLINK_MSG_ID_WIND, 0, 0, 0, 0, 0, 0))
        mi = c.recv_match("MESSAGE_INTERVAL", timeout=3)
        assert mi is not None and mi.message_id == M.MAVLINK_MSG_ID_WIND and mi.interval_us == -1
        assert c.command_long(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 0).result == 0
        assert c.command_long(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_WIND, 0).result == 0
        assert c.command_long(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HEARTBEAT, -1).result == M.MAV_RESULT_DENIED
        assert c.command_long(M.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1000).result == M.MAV_RESULT_UNSUPPORTED
        c.collect(0.2)
        assert rate("GLOBAL_POSITION_INT") == pytest.approx(core.tp.position_rate_hz, rel=0.1)

        # REQUEST_MESSAGE / REQUEST_AUTOPILOT_CAPABILITIES
        c.inbox.clear()
        c.send(c.mav.command_long_encode(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0))
        av = c.recv_match("AUTOPILOT_VERSION", timeout=3)
        assert av is not None
        for cap in (M.MAV_PROTOCOL_CAPABILITY_MISSION_INT, M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
                    M.MAV_PROTOCOL_CAPABILITY_MAVLINK2, M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT):
            assert av.capabilities & cap
        ack = c.command_long(M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1)
        assert ack.result == M.MAV_RESULT_ACCEPTED and c.recv_match("AUTOPILOT_VERSION", timeout=3) is not None
        c.inbox.clear()
        c.send(c.mav.command_long_encode(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, M.MAVLINK_MSG_ID_HOME_POSITION, 0, 0, 0, 0, 0, 0))
        home = c.recv_match("HOME_POSITION", timeout=3)
        assert home is not None and (home.latitude, home.longitude) == latlon_e7(core, 0.0, 0.0)
        assert home.altitude == round(core.origin.alt_msl_m * 1000)
        assert c.command_long(M.MAV_CMD_REQUEST_MESSAGE, 12345).result == M.MAV_RESULT_UNSUPPORTED
        assert c.command_long(31999).result == M.MAV_RESULT_UNSUPPORTED          # unknown command

        # parameters
        c.inbox.clear()
        c.send(c.mav.param_request_list_encode(1, 1))
        params = {}
        end = time.monotonic() + 5
        while time.monotonic() < end:
            pv = c.recv_match("PARAM_VALUE", timeout=1)
            if pv is None:
                break
            params[pv.param_id] = pv
            if len(params) == pv.param_count:
                break
        assert {"SYSID_THISMAV", "WPNAV_SPEED", "RTL_ALT", "RTL_SPEED", "DISARM_DELAY", "BATT_CAPACITY"} <= set(params)
        assert params["SYSID_THISMAV"].param_value == 1.0
        assert params["WPNAV_SPEED"].param_value == pytest.approx(core.vp.airspeed_m_s * 100)
        c.inbox.clear()
        c.send(c.mav.param_request_read_encode(1, 1, b"RTL_ALT", -1))
        assert c.recv_match("PARAM_VALUE", lambda m: m.param_id == "RTL_ALT", timeout=3).param_value == 1500.0
        c.send(c.mav.param_set_encode(1, 1, b"WPNAV_SPEED", 800.0, M.MAV_PARAM_TYPE_REAL32))
        assert c.recv_match("PARAM_VALUE", lambda m: m.param_id == "WPNAV_SPEED", timeout=3).param_value == 800.0
        assert core.param("WPNAV_SPEED") == 800.0
        before = dict(core.rejected)
        c.send(c.mav.param_set_encode(1, 1, b"SYSID_THISMAV", 7.0, M.MAV_PARAM_TYPE_INT8))
        assert c.recv_match("PARAM_VALUE", lambda m: m.param_id == "SYSID_THISMAV", timeout=3).param_value == 1.0
        c.send(c.mav.param_set_encode(1, 1, b"NO_SUCH_PARAM", 1.0, M.MAV_PARAM_TYPE_REAL32))
        c.send(c.mav.param_set_encode(1, 1, b"RTL_ALT", NAN, M.MAV_PARAM_TYPE_INT32))
        assert c.recv_match("PARAM_VALUE", lambda m: m.param_id == "RTL_ALT", timeout=3).param_value == 1500.0
        c.collect(0.2)
        after = sim.call(lambda: dict(core.rejected))
        assert after.get("param_readonly", 0) == before.get("param_readonly", 0) + 1
        assert after.get("param_unknown", 0) == before.get("param_unknown", 0) + 1
        assert after.get("nan_field", 0) == before.get("nan_field", 0) + 1

        # the rejection counters on request, as STATUSTEXT
        c.inbox.clear()
        c.send(c.mav.command_long_encode(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, M.MAVLINK_MSG_ID_STATUSTEXT, 0, 0, 0, 0, 0, 0))
        st = c.recv_match("STATUSTEXT", lambda m: "rejected" in m.text, timeout=3)
        assert st is not None
        text = st.text
        if st.id:                                 # a chunked STATUSTEXT (MAVLink 2): reassemble by id
            for k in range(1, 8):
                nxt = c.recv_match("STATUSTEXT", lambda m, k=k: m.id == st.id and m.chunk_seq == k, timeout=1)
                if nxt is None:
                    break
                text += nxt.text
        assert "param_unknown=1" in text and "param_readonly=1" in text, text
        ss = c.recv_match("SYS_STATUS", timeout=3)
        assert ss.errors_comm == core.rejected_total


# ---------------------------------------------------------------- guided flight
def test_guided_flight_arm_takeoff_reposition_setpoint_rtl_land():
    core = make_core(speedup=50.0)
    with SimThread(core) as sim, Client(sim.port) as c:
        c.connect()
        # takeoff refused unless GUIDED and armed
        assert c.command_long(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 20).result == M.MAV_RESULT_DENIED
        assert c.command_long(M.MAV_CMD_DO_SET_MODE, 1, GUIDED).result == M.MAV_RESULT_ACCEPTED
        assert c.command_long(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 20).result == M.MAV_RESULT_FAILED
        assert c.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED
        hb = c.recv_match("HEARTBEAT", lambda h: h.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED, timeout=3)
        assert hb is not None and hb.system_status == M.MAV_STATE_ACTIVE and hb.custom_mode == GUIDED
        ack = c.command_long(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 20)
        assert ack.result == M.MAV_RESULT_ACCEPTED
        # a retry (confirmation 1) of the same command is answered from the cache, not executed twice
        again = c.command_long(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 20, confirmation=1)
        assert again.result == M.MAV_RESULT_ACCEPTED and core.events["command_retry"] == 1
        ess = c.recv_match("EXTENDED_SYS_STATE", lambda m: m.landed_state == M.MAV_LANDED_STATE_TAKEOFF, timeout=5)
        assert ess is not None
        c.wait(lambda: core.state.alt_m > 19.0 and core.landed_state == M.MAV_LANDED_STATE_IN_AIR, what="takeoff")
        # a genuinely new takeoff (confirmation 0) while flying fails, disarm in the air is refused
        assert c.command_long(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 30).result == M.MAV_RESULT_FAILED
        assert c.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196).result == M.MAV_RESULT_FAILED
        assert core.state.armed

        # DO_REPOSITION (COMMAND_INT, relative altitude), then SET_POSITION_TARGET_GLOBAL_INT
        x, y = latlon_e7(core, 150.0, -100.0)
        ack = c.command_int(M.MAV_CMD_DO_REPOSITION, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, -1, 0, 0, NAN, x, y, 30.0)
        assert ack.result == M.MAV_RESULT_ACCEPTED
        c.wait(lambda: math.hypot(core.state.n_m - 150, core.state.e_m + 100) < 2.5 and abs(core.state.alt_m - 30) < 1,
               what="reposition")
        # a report of the state at or after arrival (an older one may still sit in the socket buffer)
        t_arrived_ms = core.state.t_s * 1e3
        gpi = c.recv_match("GLOBAL_POSITION_INT", lambda m: m.time_boot_ms >= t_arrived_ms, timeout=3)
        n, e = core.origin.latlon_to_ne(gpi.lat * 1e-7, gpi.lon * 1e-7)
        assert math.hypot(n - 150, e + 100) < 5 and abs(gpi.relative_alt / 1000 - 30) < 2
        x, y = latlon_e7(core, -60.0, 40.0)
        mask = 0b0000_1111_1111_1000        # position only (velocity, acceleration, yaw ignored)
        c.send(c.mav.set_position_target_global_int_encode(0, 1, 1, M.MAV_FRAME_GLOBAL_INT, mask, x, y,
                                                           core.origin.alt_msl_m + 25.0, 0, 0, 0, 0, 0, 0, 0, 0))
        c.wait(lambda: math.hypot(core.state.n_m + 60, core.state.e_m - 40) < 2.5 and abs(core.state.alt_m - 25) < 1,
               what="setpoint")
        # out of GUIDED a setpoint is ignored and counted
        assert c.command_long(M.MAV_CMD_DO_SET_MODE, 1, LOITER).result == M.MAV_RESULT_ACCEPTED
        c.send(c.mav.set_position_target_global_int_encode(0, 1, 1, M.MAV_FRAME_GLOBAL_INT, mask, x + 5000, y,
                                                           core.origin.alt_msl_m + 25.0, 0, 0, 0, 0, 0, 0, 0, 0))
        c.wait(lambda: core.rejected["not_guided"] == 1, what="not_guided")
        # DO_SET_HOME somewhere else, then RTL goes there and lands, disarmed
        hx, hy = latlon_e7(core, 30.0, 30.0)
        ack = c.command_int(M.MAV_CMD_DO_SET_HOME, M.MAV_FRAME_GLOBAL_INT, 0, 0, 0, 0, hx, hy, core.origin.alt_msl_m)
        assert ack.result == M.MAV_RESULT_ACCEPTED
        home = c.recv_match("HOME_POSITION", timeout=3)
        assert (home.latitude, home.longitude) == (hx, hy)
        assert c.command_long(M.MAV_CMD_NAV_RETURN_TO_LAUNCH).result == M.MAV_RESULT_ACCEPTED
        assert c.recv_match("HEARTBEAT", lambda h: h.custom_mode == RTL, timeout=3) is not None
        c.wait(lambda: not core.state.airborne, timeout=40, what="RTL landing")
        assert distance_home(core) < 2.5 and not core.state.armed and not core.state.crashed
        # (one sent before touchdown may still be in the socket on a loaded host: wait for ON_GROUND)
        ess = c.recv_match("EXTENDED_SYS_STATE", lambda m: m.landed_state == M.MAV_LANDED_STATE_ON_GROUND, timeout=3)
        assert ess is not None

        # take off again and LAND where it is
        assert c.command_long(M.MAV_CMD_DO_SET_MODE, 1, GUIDED).result == M.MAV_RESULT_ACCEPTED
        assert c.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED
        assert c.command_long(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 12).result == M.MAV_RESULT_ACCEPTED
        c.wait(lambda: core.state.alt_m > 11.0, what="second takeoff")
        x, y = latlon_e7(core, 80.0, 80.0)
        assert c.command_int(M.MAV_CMD_DO_REPOSITION, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, -1, 0, 0, NAN, x, y,
                             0.0).result == M.MAV_RESULT_ACCEPTED       # altitude 0 = keep the altitude
        c.wait(lambda: math.hypot(core.state.n_m - 80, core.state.e_m - 80) < 2.5, what="reposition 2")
        assert abs(core.state.alt_m - 12.0) < 1.0
        assert c.command_long(M.MAV_CMD_NAV_LAND, 0, 0, 0, NAN).result == M.MAV_RESULT_ACCEPTED
        assert c.recv_match("EXTENDED_SYS_STATE", lambda m: m.landed_state == M.MAV_LANDED_STATE_LANDING,
                            timeout=5) is not None
        c.wait(lambda: not core.state.airborne, timeout=40, what="LAND")
        assert math.hypot(core.state.n_m - 80, core.state.e_m - 80) < 3 and not core.state.armed
        assert core.mode == LAND and core.rejected_total == 1
        assert sum("Landed" in text for _, _, text in core.statustexts) == 2


# ---------------------------------------------------------------- mission protocol
def test_mission_upload_retry_download_set_current_clear_and_run():
    core = make_core(speedup=50.0)
    with SimThread(core) as sim, Client(sim.port) as c:
        c.connect()
        plan = [(M.MAV_CMD_NAV_TAKEOFF, 0.0, 0.0, 15.0, dict(latlon=False)),
                (M.MAV_CMD_NAV_WAYPOINT, 120.0, 0.0, 20.0, {}),
                (M.MAV_CMD_DO_CHANGE_SPEED, 0.0, 0.0, NAN, dict(p1=1.0, p2=9.0, p3=-1.0, latlon=False,
                                                               frame=M.MAV_FRAME_MISSION)),
                (M.MAV_CMD_NAV_WAYPOINT, 120.0, 120.0, 20.0, dict(p1=2.0)),
                (M.MAV_CMD_NAV_WAYPOINT, 0.0, 120.0, 25.0, {}),
                (M.MAV_CMD_NAV_RETURN_TO_LAUNCH, 0.0, 0.0, 0.0, dict(latlon=False, frame=M.MAV_FRAME_MISSION))]
        items = [item_int(c, core, i, cmd, n, e, alt, current=int(i == 0), **kw)
                 for i, (cmd, n, e, alt, kw) in enumerate(plan)]
        # upload with one MISSION_REQUEST_INT ignored: the vehicle asks again after ~1.5 s (wall)
        ack, rerequest_s = upload(c, items, drop_first_request_of=2)
        assert ack.type == M.MAV_MISSION_ACCEPTED
        assert rerequest_s is not None and 1.3 < rerequest_s < 3.0, rerequest_s
        assert core.events["mission_rerequest"] == 1
        got = download(c)
        assert [(g.command, g.x, g.y, g.frame) for g in got] == [(i.command, i.x, i.y, i.frame) for i in items]
        assert [g.z for g in got[:2]] == [15.0, 20.0] and math.isnan(got[2].z)
        # set current, clear, re-upload
        c.inbox.clear()
        c.send(c.mav.mission_set_current_encode(1, 1, 3))
        cur = c.recv_match("MISSION_CURRENT", lambda m: m.seq == 3, timeout=3)
        assert cur is not None and cur.total == len(items) and cur.mission_state == M.MISSION_STATE_NOT_STARTED
        c.send(c.mav.mission_clear_all_encode(1, 1, 0))
        assert c.recv_match("MISSION_ACK", timeout=3).type == M.MAV_MISSION_ACCEPTED
        assert download(c) == [] and core.mission == []
        # a bad item (NaN altitude) aborts an upload and keeps the (empty) mission
        bad = list(items)
        bad[1] = item_int(c, core, 1, M.MAV_CMD_NAV_WAYPOINT, 10, 10, NAN)
        ack, _ = upload(c, bad)
        assert ack.type == M.MAV_MISSION_INVALID_PARAM7 and core.mission == [] and core.rejected["nan_field"] == 1
        ack, _ = upload(c, items)
        assert ack.type == M.MAV_MISSION_ACCEPTED and len(core.mission) == len(items)

        # run it: arm in GUIDED, MISSION_START
        assert c.command_long(M.MAV_CMD_DO_SET_MODE, 1, GUIDED).result == M.MAV_RESULT_ACCEPTED
        assert c.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED
        c.inbox.clear()
        assert c.command_long(M.MAV_CMD_MISSION_START, 0, 0).result == M.MAV_RESULT_ACCEPTED
        reached = []
        states = set()
        end = time.monotonic() + 60
        while time.monotonic() < end and len(reached) < len(items):
            m = c.recv_match(["MISSION_ITEM_REACHED", "MISSION_CURRENT"], timeout=end - time.monotonic())
            if m is None:
                break
            if m.get_type() == "MISSION_ITEM_REACHED":
                reached.append(m.seq)
            else:
                states.add(m.mission_state)
        assert reached == list(range(len(items))), reached
        assert M.MISSION_STATE_ACTIVE in states
        c.wait(lambda: core.mission_state == M.MISSION_STATE_COMPLETE and not core.state.airborne, timeout=10,
               what="mission end")
        assert distance_home(core) < 2.5 and not core.state.armed and core.mode == AUTO
        cur = c.recv_match("MISSION_CURRENT", timeout=3)
        assert cur.mission_state == M.MISSION_STATE_COMPLETE
        assert core.rejected_total == 1 and core.rejected["nan_field"] == 1


def test_mission_upload_gives_up_after_retries_core():
    """Five re-requests 1.5 s apart (wall), then MISSION_ACK OPERATION_CANCELLED; the old mission stays."""
    core = make_core()
    gcs = mavlink.MAVLink(None, 255, 190)
    rx = mavlink.MAVLink(None, 255, 190)

    def feed(msg, t):
        return [m for f in core.receive(msg.pack(gcs), t) for m in rx.parse_buffer(f) or ()]

    out = feed(gcs.mission_count_encode(1, 1, 3, 0), 100.0)
    assert [m.get_type() for m in out] == ["MISSION_REQUEST_INT"] and out[0].seq == 0
    requests = 0
    cancelled = None
    t = 100.0
    while t < 120.0 and cancelled is None:
        t += 0.1
        for f in core.update(t):
            for m in rx.parse_buffer(f) or ():
                if m.get_type() == "MISSION_REQUEST_INT":
                    requests += 1
                elif m.get_type() == "MISSION_ACK":
                    cancelled = (t, m.type)
    assert requests == 5 and cancelled is not None
    assert cancelled[1] == M.MAV_MISSION_OPERATION_CANCELLED and 108.9 <= cancelled[0] <= 109.8   # 6 x 1.5 s, 0.1 s ticks
    assert core.mission == [] and core.events["mission_upload_timeout"] == 1


# ---------------------------------------------------------------- signing
def test_signing_accepts_signed_and_rejects_unsigned_or_wrongly_signed():
    core = make_core(signing_key=KEY)
    with SimThread(core) as sim, Client(sim.port) as plain, \
            Client(sim.port, key=KEY, sysid=250, link_id=3) as good, \
            Client(sim.port, key=bytes(32), sysid=251, link_id=4) as wrong:
        hb = plain.connect()                     # unsigned HEARTBEAT is allowed: the peer is learned
        assert hb._signed is False               # (the plain client does not check signatures)
        # outgoing frames are signed with the key (good verifies them and rejects unsigned ones)
        good.send(good.mav.heartbeat_encode(M.MAV_TYPE_GCS, 8, 0, 0, 0, 3))
        sig = good.recv_match("HEARTBEAT", timeout=5)
        assert sig is not None and sig._signed
        # unsigned command: no ACK, counted
        assert plain.command_long(M.MAV_CMD_DO_SET_MODE, 1, GUIDED, timeout=1.0) is None
        # wrongly signed command: no ACK, counted
        wrong.send(wrong.mav.heartbeat_encode(M.MAV_TYPE_GCS, 8, 0, 0, 0, 3))
        assert wrong.command_long(M.MAV_CMD_DO_SET_MODE, 1, GUIDED, timeout=1.0) is None
        assert core.mode == STABILIZE
        r = sim.call(lambda: dict(core.rejected))
        assert r.get("unsigned") == 1 and r.get("bad_signature") == 1
        # correctly signed: accepted
        ack = good.command_long(M.MAV_CMD_DO_SET_MODE, 1, GUIDED)
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED and ack._signed and core.mode == GUIDED
        # a replayed signed frame (same timestamp) is rejected
        frame = good.pack(good.mav.command_long_encode(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, LOITER, 0, 0, 0, 0, 0))
        good.inbox.clear()
        good.send_raw(frame)
        assert good.recv_match("COMMAND_ACK", timeout=3).result == M.MAV_RESULT_ACCEPTED and core.mode == LOITER
        good.send_raw(frame)
        assert good.recv_match("COMMAND_ACK", timeout=1.0) is None
        # a forged frame claiming good's stream with a huge timestamp does not lock good out
        forged = bytearray(good.pack(good.mav.command_long_encode(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, GUIDED, 0, 0,
                                                                   0, 0, 0)))
        forged[-12:-6] = struct.pack("<IH", 0xFFFFFFFF, 0x7FFF)
        good.send_raw(bytes(forged))
        ack = good.command_long(M.MAV_CMD_DO_SET_MODE, 1, AUTO if core.mission else GUIDED)
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED and core.mode == GUIDED
        # MISSION_* and SET_* unsigned are rejected too
        plain.send(plain.mav.mission_count_encode(1, 1, 2, 0))
        plain.send(plain.mav.param_set_encode(1, 1, b"RTL_ALT", 3000.0, M.MAV_PARAM_TYPE_INT32))
        good.collect(0.5)
        r = sim.call(lambda: dict(core.rejected))
        assert r.get("unsigned") == 3 and r.get("bad_signature") == 3, r
        assert core.param("RTL_ALT") == 1500.0 and sim.call(lambda: core._upload) is None


# ---------------------------------------------------------------- crash on battery exhaustion
def test_battery_exhaustion_in_the_air_is_a_crash():
    cfg = sim_config()
    cfg = dataclasses.replace(cfg, battery=dataclasses.replace(cfg.battery, capacity_wh=1.5))
    core = make_core(cfg=cfg)
    gcs = mavlink.MAVLink(None, 255, 190)
    rx = mavlink.MAVLink(None, 255, 190)

    def msgs(frames):
        return [m for f in frames for m in rx.parse_buffer(f) or ()]

    def cmd(c, *p):
        p = list(p) + [0.0] * (7 - len(p))
        acks = [m for m in msgs(core.receive(gcs.command_long_encode(1, 1, c, 0, *p).pack(gcs), 0.0))
                if m.get_type() == "COMMAND_ACK"]
        return acks[0].result

    assert cmd(M.MAV_CMD_DO_SET_MODE, 1, GUIDED) == M.MAV_RESULT_ACCEPTED
    assert cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert cmd(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 40) == M.MAV_RESULT_ACCEPTED
    out = []
    for _ in range(120):
        out += msgs(core.advance_sim(1.0))
        if core.state.crashed:
            break
    out += msgs(core.advance_sim(2.0))
    s = core.state
    assert s.crashed and s.crash_reason in ("battery_exhausted", "voltage_cutoff", "power_unavailable")
    assert not s.airborne and core.landed_state == M.MAV_LANDED_STATE_ON_GROUND
    texts = [m for m in out if m.get_type() == "STATUSTEXT" and m.text.startswith("CRASH")]
    assert len(texts) == 1 and texts[0].severity == M.MAV_SEVERITY_EMERGENCY
    hbs = [m for m in out if m.get_type() == "HEARTBEAT"]
    assert hbs[-1].system_status == M.MAV_STATE_EMERGENCY and not hbs[-1].base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    ess = [m for m in out if m.get_type() == "EXTENDED_SYS_STATE"]
    assert ess[-1].landed_state == M.MAV_LANDED_STATE_ON_GROUND
    # no further flight
    assert cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_FAILED
    assert cmd(M.MAV_CMD_DO_SET_MODE, 1, LOITER) == M.MAV_RESULT_DENIED
    assert cmd(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10) == M.MAV_RESULT_DENIED
    msgs(core.advance_sim(5.0))
    assert core.state.crashed and core.state.alt_m == 0.0 and core.events["crash"] == 1


# ---------------------------------------------------------------- TCP
def test_tcp_transport():
    core = make_core()
    with SimThread(core, tcp=True) as sim, Client(sim.tcp_port, tcp=True) as c:
        hb = c.recv_match("HEARTBEAT", timeout=5)
        assert hb is not None and hb.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA
        ack = c.command_long(M.MAV_CMD_DO_SET_MODE, 1, LOITER)
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED and core.mode == LOITER
        # a frame split across TCP segments is reassembled
        frame = c.pack(c.mav.command_long_encode(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, GUIDED, 0, 0, 0, 0, 0))
        c.inbox.clear()
        c.send_raw(frame[:7])
        time.sleep(0.05)
        c.send_raw(frame[7:])
        assert c.recv_match("COMMAND_ACK", timeout=3).result == M.MAV_RESULT_ACCEPTED and core.mode == GUIDED


# ---------------------------------------------------------------- fuzzing
class Fuzzer:
    """Seeded generator of bad frames: random bytes, truncated, bad CRC, wrong target sysid, NaN fields."""

    KINDS = ("random", "truncated", "bad_crc", "wrong_sysid", "nan_field")

    def __init__(self, core: MavlinkVehicle, seed: int = 12345):
        self.rng = random.Random(seed)
        self.mav = mavlink.MAVLink(None, 255, 190)
        self.core = core

    def _valid(self, ts: int = 1):
        """A valid, state-changing message addressed to ``ts``."""
        r = self.rng
        mav = self.mav
        x, y = latlon_e7(self.core, r.uniform(-500, 500), r.uniform(-500, 500))
        k = r.randrange(12)
        if k == 0:
            return mav.command_long_encode(ts, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, r.choice((0.0, 1.0)), 21196, 0, 0, 0, 0, 0)
        if k == 1:
            return mav.command_long_encode(ts, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, r.choice((0, 3, 4, 5, 6, 9)), 0, 0, 0, 0, 0)
        if k == 2:
            return mav.command_long_encode(ts, 1, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, r.uniform(5, 50))
        if k == 3:
            return mav.command_int_encode(ts, 1, 6, M.MAV_CMD_DO_REPOSITION, 0, 0, -1, 1, 0, 0, x, y, r.uniform(5, 50))
        if k == 4:
            return mav.command_long_encode(ts, 1, r.choice((20, 21)), 0, 0, 0, 0, 0, 0, 0, 0)
        if k == 5:
            return mav.set_position_target_global_int_encode(0, ts, 1, 6, 0xFF8, x, y, r.uniform(5, 50), 0, 0, 0, 0, 0, 0, 0, 0)
        if k == 6:
            return mav.mission_count_encode(ts, 1, r.randrange(1, 20), 0)
        if k == 7:
            return mav.mission_clear_all_encode(ts, 1, 0)
        if k == 8:
            return mav.param_set_encode(ts, 1, b"RTL_ALT", r.uniform(100, 5000), M.MAV_PARAM_TYPE_INT32)
        if k == 9:
            return mav.mission_set_current_encode(ts, 1, r.randrange(0, 3))
        if k == 10:
            return mav.command_long_encode(ts, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 33, r.uniform(1e4, 1e6), 0, 0, 0, 0, 0)
        return mav.set_mode_encode(ts, 1, r.choice((0, 3, 4, 5, 6, 9)))

    def _nan_msg(self):
        r = self.rng
        mav = self.mav
        bad = r.choice((NAN, float("inf"), float("-inf"))) if r.random() < 0.2 else NAN
        x, y = latlon_e7(self.core, r.uniform(-500, 500), r.uniform(-500, 500))
        k = r.randrange(11)
        if k == 0:
            return mav.command_long_encode(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, bad, 0, 0, 0, 0, 0, 0)
        if k == 1:
            return mav.command_long_encode(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, bad, 0, 0, 0, 0, 0)
        if k == 2:
            return mav.command_long_encode(1, 1, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, bad)
        if k == 3:
            return mav.command_int_encode(1, 1, 6, M.MAV_CMD_DO_REPOSITION, 0, 0, -1, 1, 0, 0, x, y, bad)
        if k == 4:
            return mav.command_long_encode(1, 1, M.MAV_CMD_DO_REPOSITION, 0, -1, 1, 0, 0, bad, bad, 30.0)
        if k == 5:
            return mav.command_long_encode(1, 1, M.MAV_CMD_DO_SET_HOME, 0, 0, 0, 0, 0, 41.4, -81.8, bad)
        if k == 6:
            return mav.set_position_target_global_int_encode(0, 1, 1, 6, 0xFF8, x, y, bad, 0, 0, 0, 0, 0, 0, 0, 0)
        if k == 7:
            return mav.param_set_encode(1, 1, b"WPNAV_SPEED", bad, M.MAV_PARAM_TYPE_REAL32)
        if k == 8:
            return mav.command_long_encode(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 33, bad, 0, 0, 0, 0, 0)
        if k == 9:
            return mav.command_long_encode(1, 1, M.MAV_CMD_DO_CHANGE_SPEED, 0, 1, bad, -1, 0, 0, 0, 0)
        return mav.mission_item_encode(1, 1, 0, 3, 16, 0, 1, 0, 0, 0, 0, bad, -81.8, 20.0, 0)

    def pack(self, msg) -> bytes:
        self.mav.seq = self.rng.randrange(256)
        return msg.pack(self.mav)

    def frame(self, kind: str) -> bytes:
        r = self.rng
        if kind == "random":
            n = r.randrange(1, 300)
            data = bytes(r.getrandbits(8) for _ in range(n))
            if r.random() < 0.5:                  # often start like a frame, to reach deeper parser states
                data = bytes([r.choice((0xFD, 0xFE))]) + data
            return data
        if kind == "truncated":
            f = self.pack(self._valid())
            return f[:r.randrange(1, len(f))]
        if kind == "bad_crc":
            f = bytearray(self.pack(self._valid()))
            hdr = 10 if f[0] == 0xFD else 6
            i = r.randrange(hdr, len(f))          # a payload or CRC byte
            f[i] ^= 1 << r.randrange(8)
            return bytes(f)
        if kind == "wrong_sysid":
            return self.pack(self._valid(ts=r.randrange(2, 256)))
        return self.pack(self._nan_msg())


def _flying_core_with_mission() -> MavlinkVehicle:
    """A vehicle in GUIDED at 20 m with a 3-item mission: accepted garbage would be visible."""
    core = make_core(speedup=1.0)
    gcs = mavlink.MAVLink(None, 255, 190)

    def send(msg):
        return core.receive(msg.pack(gcs), 0.0)

    send(gcs.command_long_encode(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, GUIDED, 0, 0, 0, 0, 0))
    send(gcs.command_long_encode(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
    send(gcs.command_long_encode(1, 1, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 20))
    core.advance_sim(15.0)
    send(gcs.mission_count_encode(1, 1, 3, 0))
    for seq in range(3):
        x, y = latlon_e7(core, 50.0 * seq, 20.0)
        send(gcs.mission_item_int_encode(1, 1, seq, 6, 16, int(seq == 0), 1, 0, 0, 0, NAN, x, y, 20.0, 0))
    assert len(core.mission) == 3 and core.state.airborne and core.mode == GUIDED
    core.advance_sim(1.0)
    return core


def test_fuzz_core_100k_frames_no_crash_no_state_change_all_counted(soak):
    core = _flying_core_with_mission()
    fz = Fuzzer(core, seed=2024)
    n_per_kind = (100_000 if soak else 20_200)
    before = core.snapshot()
    total0 = core.rejected_total
    by_kind = collections.Counter()
    reasons_by_kind: dict[str, collections.Counter] = {k: collections.Counter() for k in Fuzzer.KINDS}
    uncounted = collections.Counter()
    t0 = time.perf_counter()
    wall = 0.0
    for i in range(n_per_kind * len(Fuzzer.KINDS)):
        kind = Fuzzer.KINDS[i % len(Fuzzer.KINDS)]
        data = fz.frame(kind)
        r0 = dict(core.rejected) if i < 2000 else None
        n0 = core.rejected_total
        wall += 1e-4
        core.receive(data, wall)
        by_kind[kind] += 1
        if core.rejected_total <= n0:
            uncounted[kind] += 1
        if r0 is not None:
            for k, v in core.rejected.items():
                if v > r0.get(k, 0):
                    reasons_by_kind[kind][k] += v - r0.get(k, 0)
    elapsed = time.perf_counter() - t0
    n = sum(by_kind.values())
    print(f"\nfuzz (core): {n} frames in {elapsed:.1f} s; {core.rejection_report()}")
    assert n >= 100_000
    assert not uncounted, f"frames that were not counted as rejected: {dict(uncounted)}"
    assert core.snapshot() == before, "a rejected frame changed the vehicle's state"
    assert core.rejected_total - total0 >= n
    assert core.rejected["handler_exception"] == 0 and core.rejected["parser_exception"] == 0
    # each kind is rejected for its own reason
    assert set(reasons_by_kind["bad_crc"]) == {"bad_crc"}
    assert set(reasons_by_kind["wrong_sysid"]) == {"wrong_target"}
    assert set(reasons_by_kind["truncated"]) == {"truncated"}
    assert set(reasons_by_kind["nan_field"]) <= {"nan_field", "mission_protocol"}
    assert reasons_by_kind["nan_field"]["nan_field"] > 0
    # and it still flies normally afterwards
    gcs = mavlink.MAVLink(None, 254, 190)
    rx = mavlink.MAVLink(None, 254, 190)
    out = [m for f in core.receive(gcs.command_long_encode(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, AUTO, 0, 0, 0, 0, 0)
                                   .pack(gcs), wall + 10) for m in rx.parse_buffer(f) or ()]
    assert [m.result for m in out if m.get_type() == "COMMAND_ACK"] == [M.MAV_RESULT_ACCEPTED]
    core.advance_sim(30.0)
    assert core.mission_state == M.MISSION_STATE_COMPLETE and not core.state.crashed


def test_fuzz_over_udp_socket():
    core = make_core(speedup=5.0)
    fz = Fuzzer(core, seed=99)
    with SimThread(core) as sim, Client(sim.port) as c, Client(sim.port, sysid=200) as attacker:
        c.connect()
        assert c.command_long(M.MAV_CMD_DO_SET_MODE, 1, GUIDED).result == M.MAV_RESULT_ACCEPTED
        assert c.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED
        assert c.command_long(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10).result == M.MAV_RESULT_ACCEPTED
        c.wait(lambda: core.state.alt_m > 9.0, what="takeoff")
        before = sim.call(core.snapshot)
        base = sim.call(lambda: core.rejected_total)
        n = 3000
        t0 = time.perf_counter()
        for i in range(n):
            attacker.send_raw(fz.frame(Fuzzer.KINDS[i % 5]))
            if i % 100 == 99:
                time.sleep(0.005)               # stay below the socket buffer
        c.wait(lambda: core.rejected_total - base >= n, timeout=10, what="all fuzz frames counted")
        elapsed = time.perf_counter() - t0
        print(f"\nfuzz (udp): {n} datagrams in {elapsed:.2f} s; {core.rejection_report()}")
        after = sim.call(core.snapshot)
        assert after == before
        assert core.rejected["handler_exception"] == 0
        # the link still works
        ack = c.command_long(M.MAV_CMD_NAV_RETURN_TO_LAUNCH)
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
        assert c.recv_match("HEARTBEAT", lambda h: h.custom_mode == RTL, timeout=3) is not None


# ---------------------------------------------------------------- other protocol paths, on the core
class CoreLink:
    """A pymavlink codec wired straight to the sans-I/O core (no socket)."""

    def __init__(self, core: MavlinkVehicle, sysid: int = 255):
        self.core = core
        self.mav = mavlink.MAVLink(None, sysid, 190)
        self.rx = mavlink.MAVLink(None, sysid, 190)
        self.wall = 0.0

    def send(self, msg) -> list:
        self.wall += 0.01
        return [m for f in self.core.receive(msg.pack(self.mav), self.wall) for m in self.rx.parse_buffer(f) or ()]

    def cmd(self, c: int, *p: float) -> int:
        p = list(p) + [0.0] * (7 - len(p))
        acks = [m for m in self.send(self.mav.command_long_encode(1, 1, c, 0, *p)) if m.get_type() == "COMMAND_ACK"]
        assert len(acks) == 1 and acks[0].command == c
        return acks[0].result

    def run(self, seconds: float) -> list:
        return [m for f in self.core.advance_sim(seconds) for m in self.rx.parse_buffer(f) or ()]


def test_core_other_protocol_paths():
    core = make_core()
    lk = CoreLink(core)
    # AUTO needs a mission; unknown and other ArduCopter modes
    assert lk.cmd(M.MAV_CMD_DO_SET_MODE, 1, AUTO) == M.MAV_RESULT_FAILED
    assert lk.cmd(M.MAV_CMD_DO_SET_MODE, 1, 16) == M.MAV_RESULT_UNSUPPORTED        # POSHOLD
    assert lk.cmd(M.MAV_CMD_DO_SET_MODE, 1, 200) == M.MAV_RESULT_DENIED and core.rejected["invalid_param"] == 1
    assert lk.cmd(M.MAV_CMD_DO_SET_MODE, 0, GUIDED) == M.MAV_RESULT_DENIED          # no CUSTOM_MODE flag
    # legacy SET_MODE message
    out = lk.send(lk.mav.set_mode_encode(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, LOITER))
    assert [m.result for m in out if m.get_type() == "COMMAND_ACK"] == [M.MAV_RESULT_ACCEPTED] and core.mode == LOITER
    # TIMESYNC
    out = lk.send(lk.mav.timesync_encode(0, 123456))
    ts = [m for m in out if m.get_type() == "TIMESYNC"]
    assert len(ts) == 1 and ts[0].ts1 == 123456
    # float MISSION_ITEM upload (answered with MISSION_REQUEST_INT; MISSION_ITEM accepted in reply)
    pts = [(0.0, 0.0, 10.0, M.MAV_CMD_NAV_TAKEOFF), (80.0, 0.0, 15.0, M.MAV_CMD_NAV_WAYPOINT),
           (80.0, 0.0, 15.0, M.MAV_CMD_NAV_LAND)]
    out = lk.send(lk.mav.mission_count_encode(1, 1, len(pts), 0))
    for seq, (n, e, alt, cmd) in enumerate(pts):
        assert [m.seq for m in out if m.get_type() == "MISSION_REQUEST_INT"] == [seq]
        lat, lon = core.origin.ne_to_latlon(n, e) if (n, e) != (0.0, 0.0) else (0.0, 0.0)
        out = lk.send(lk.mav.mission_item_encode(1, 1, seq, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, cmd, int(seq == 0), 1,
                                                 0, 0, 0, NAN, lat, lon, alt, 0))
    assert [m.type for m in out if m.get_type() == "MISSION_ACK"] == [M.MAV_MISSION_ACCEPTED]
    out = lk.send(lk.mav.mission_request_encode(1, 1, 1, 0))       # float download
    it = [m for m in out if m.get_type() == "MISSION_ITEM"][0]
    lat, lon = core.origin.ne_to_latlon(80.0, 0.0)
    assert abs(it.x - lat) < 1e-5 and abs(it.y - lon) < 1e-5 and it.z == 15.0     # float32 degrees
    # an unsupported navigation item and a too-distant waypoint are refused
    out = lk.send(lk.mav.mission_count_encode(1, 1, 1, 0))
    out = lk.send(lk.mav.mission_item_int_encode(1, 1, 0, 6, 82, 1, 1, 0, 0, 0, 0, 0, 0, 10.0, 0))   # SPLINE_WAYPOINT
    assert [m.type for m in out if m.get_type() == "MISSION_ACK"] == [M.MAV_MISSION_UNSUPPORTED]
    far = latlon_e7(core, 200_000.0, 0.0)
    out = lk.send(lk.mav.mission_count_encode(1, 1, 1, 0))
    out = lk.send(lk.mav.mission_item_int_encode(1, 1, 0, 6, 16, 1, 1, 0, 0, 0, 0, far[0], far[1], 10.0, 0))
    assert [m.type for m in out if m.get_type() == "MISSION_ACK"] == [M.MAV_MISSION_INVALID_PARAM5_X]
    assert len(core.mission) == 3
    # fence / rally read as empty; a non-empty fence upload is unsupported
    out = lk.send(lk.mav.mission_request_list_encode(1, 1, M.MAV_MISSION_TYPE_FENCE))
    assert [m.count for m in out if m.get_type() == "MISSION_COUNT"] == [0]
    out = lk.send(lk.mav.mission_count_encode(1, 1, 2, M.MAV_MISSION_TYPE_FENCE))
    assert [m.type for m in out if m.get_type() == "MISSION_ACK"] == [M.MAV_MISSION_UNSUPPORTED]
    # arming refused in LAND / RTL, then fly the mission from the ground in AUTO: takeoff, waypoint, land
    assert lk.cmd(M.MAV_CMD_DO_SET_MODE, 1, RTL) == M.MAV_RESULT_ACCEPTED
    assert lk.cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_FAILED
    assert lk.cmd(M.MAV_CMD_DO_SET_MODE, 1, GUIDED) == M.MAV_RESULT_ACCEPTED
    assert lk.cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert lk.cmd(M.MAV_CMD_DO_SET_MODE, 1, AUTO) == M.MAV_RESULT_ACCEPTED
    out = lk.run(90.0)
    assert [m.seq for m in out if m.get_type() == "MISSION_ITEM_REACHED"] == [0, 1, 2]
    assert not core.state.airborne and not core.state.armed and math.hypot(core.state.n_m - 80, core.state.e_m) < 2.5
    # COMMAND_LONG DO_REPOSITION: degrees, AMSL; refused on the ground, accepted flying in GUIDED
    lat, lon = core.origin.ne_to_latlon(0.0, 60.0)
    assert lk.cmd(M.MAV_CMD_DO_REPOSITION, -1, 1, 0, NAN, lat, lon, core.origin.alt_msl_m + 12) == M.MAV_RESULT_FAILED
    assert lk.cmd(M.MAV_CMD_DO_SET_MODE, 1, GUIDED) == M.MAV_RESULT_ACCEPTED
    assert lk.cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert lk.cmd(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10) == M.MAV_RESULT_ACCEPTED
    lk.run(10.0)
    assert lk.cmd(M.MAV_CMD_DO_SET_MODE, 1, LOITER) == M.MAV_RESULT_ACCEPTED
    assert lk.cmd(M.MAV_CMD_DO_REPOSITION, 8.0, 0, 0, NAN, lat, lon, core.origin.alt_msl_m + 12) == M.MAV_RESULT_DENIED
    assert lk.cmd(M.MAV_CMD_DO_REPOSITION, 8.0, M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, 0, NAN, lat, lon,
                  core.origin.alt_msl_m + 12) == M.MAV_RESULT_ACCEPTED
    assert core.mode == GUIDED and core._guided_cmd.airspeed_m_s == 8.0
    lk.run(30.0)
    assert math.hypot(core.state.n_m, core.state.e_m - 60) < 2.5 and abs(core.state.alt_m - 12) < 1
    assert lk.cmd(M.MAV_CMD_NAV_LAND) == M.MAV_RESULT_ACCEPTED
    lk.run(40.0)
    assert not core.state.airborne
    # DISARM_DELAY: an idle armed vehicle disarms itself
    lk.send(lk.mav.param_set_encode(1, 1, b"DISARM_DELAY", 5.0, M.MAV_PARAM_TYPE_INT8))
    assert lk.cmd(M.MAV_CMD_DO_SET_MODE, 1, GUIDED) == M.MAV_RESULT_ACCEPTED
    assert lk.cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    lk.run(3.0)
    assert core.state.armed
    out = lk.run(3.0)
    assert not core.state.armed and any("DISARM_DELAY" in m.text for m in out if m.get_type() == "STATUSTEXT")
    assert core.rejected["handler_exception"] == 0 and not core.state.crashed
