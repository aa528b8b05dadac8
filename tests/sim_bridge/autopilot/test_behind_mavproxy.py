"""sim_bridge's ``ardupilot`` profile behind a real router (issue 26.6): MAVProxy (pip) in front of it on loopback.

sim_bridge runs in this process (a :class:`VehicleServer` in a thread); ``mavproxy.py`` connects to it with its
default module list, as a user runs it (fence, rally, wp, param, ftp, arm, battery, ...), and forwards to a
pymavlink client on its ``--out`` port. What MAVProxy asks of a vehicle (MAVFTP for ``@PARAM/param.pck``, then
PARAM_REQUEST_LIST, REQUEST_DATA_STREAM) must be answered as the recorded ArduCopter answers, so MAVProxy
prints no false "fence breach" (its fence module reads a missing SYS_STATUS geofence HEALTH bit as a breach;
ArduCopter reports the fence present, not enabled, healthy) and no error; the client sees the vehicle's
HEARTBEAT, its parameters (FENCE_* with ArduCopter's defaults), an empty fence and rally (MISSION_COUNT 0 of
their types, to the client and to MAVProxy's own ``fence list`` / ``rally list``) and a mission it uploads,
downloaded back through the router.
"""

from __future__ import annotations

import re
import shutil
import socket
import subprocess
import time

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav

from tests.sim_bridge.autopilot.test_mavlink_vehicle import SimThread, make_core

pytestmark = [pytest.mark.timeout(60),
              pytest.mark.skipif(shutil.which("mavproxy.py") is None,
                                 reason="MAVProxy not installed (pip install MAVProxy): mavproxy.py not on PATH")]
LOOP = "127.0.0.1"
# MAVProxy lines that report a problem with the vehicle's answers
BAD_LINE = re.compile(r"breach|timed out|time out|fail|error|unexpected|unknown|not available|no sessions",
                      re.IGNORECASE)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((LOOP, 0))
        return s.getsockname()[1]


def _recv(conn, types, until_s: float, pred=lambda m: True):
    while time.monotonic() < until_s:
        m = conn.recv_match(type=types, blocking=True, timeout=0.2)
        if m is not None and m.get_srcSystem() == 1 and m.get_srcComponent() == 1 and pred(m):
            return m
    raise AssertionError(f"no {types} from the vehicle through MAVProxy")


def _mission_item(seq: int, lat: float, lon: float, alt: float, frame: int):
    return mav.MAVLink_mission_item_int_message(1, 1, seq, frame, mav.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, 0,
                                                int(round(lat * 1e7)), int(round(lon * 1e7)), alt,
                                                mav.MAV_MISSION_TYPE_MISSION)


def test_sim_bridge_behind_mavproxy_no_false_fence_breach_params_and_missions(tmp_path):
    core = make_core(profile="ardupilot", speedup=5.0)     # the recordings' speedup
    out = _free_port()
    with SimThread(core) as sim:
        client = mavutil.mavlink_connection(f"udpin:{LOOP}:{out}", source_system=250, source_component=190,
                                            dialect="ardupilotmega")
        client.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        log = tmp_path / "mavproxy.out"
        with open(log, "w") as fh:
            router = subprocess.Popen(
                ["mavproxy.py", f"--master=udpout:{LOOP}:{sim.port}", f"--out=udp:{LOOP}:{out}", "--daemon",
                 "--non-interactive", f"--state-basedir={tmp_path}", f"--logfile={tmp_path}/mav.tlog",
                 "--cmd=fence list;rally list;wp list"],     # MAVProxy's own modules fetch fence, rally, mission
                cwd=tmp_path, stdout=fh, stderr=subprocess.STDOUT)
        problems: list[str] = []
        try:
            t0 = time.monotonic()
            t_end = t0 + 25.0
            hb = _recv(client, "HEARTBEAT", t_end)
            assert hb.autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA and hb.type == mav.MAV_TYPE_QUADROTOR
            # SYS_STATUS at 4 Hz, asked by the client: MAVProxy's own REQUEST_DATA_STREAM goes out only once it
            # has seen the vehicle when its 15 s stream timer fires, which may be after this test
            client.mav.command_long_send(1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mav.MAVLINK_MSG_ID_SYS_STATUS,
                                         250_000, 0, 0, 0, 0, 0)
            ss = _recv(client, "SYS_STATUS", t_end)
            fence = mav.MAV_SYS_STATUS_GEOFENCE
            if not ss.onboard_control_sensors_present & fence:
                problems.append("SYS_STATUS: geofence not present (ArduCopter: present)")
            if ss.onboard_control_sensors_enabled & fence:
                problems.append("SYS_STATUS: geofence enabled (ArduCopter: not, FENCE_ENABLE 0)")
            if not ss.onboard_control_sensors_health & fence:
                problems.append("SYS_STATUS: geofence unhealthy (ArduCopter: healthy): a ground station shows a breach")

            # MAVProxy's own parameter fetch (MAVFTP first, then the parameter protocol) before the client's
            while "Received" not in log.read_text() and time.monotonic() < t_end:
                client.recv_match(blocking=True, timeout=0.1)     # keep the socket drained (4 Hz x 20 streams)
            t_params = time.monotonic() - t0

            # the parameter list through the router
            client.mav.param_request_list_send(1, 1)
            params: dict[str, object] = {}
            first = _recv(client, "PARAM_VALUE", t_end, lambda m: m.param_index != 65535)
            params[first.param_id] = first
            while len(params) < first.param_count:
                m = _recv(client, "PARAM_VALUE", t_end, lambda m: m.param_index != 65535)
                params[m.param_id] = m
            recorded = {"FENCE_ENABLE": (0.0, mav.MAV_PARAM_TYPE_INT8), "FENCE_TYPE": (7.0, mav.MAV_PARAM_TYPE_INT8),
                        "FENCE_ACTION": (1.0, mav.MAV_PARAM_TYPE_INT8), "FENCE_TOTAL": (0.0, mav.MAV_PARAM_TYPE_INT8),
                        "FENCE_RADIUS": (150.0, mav.MAV_PARAM_TYPE_REAL32),
                        "FENCE_ALT_MAX": (100.0, mav.MAV_PARAM_TYPE_REAL32),
                        "RALLY_TOTAL": (0.0, mav.MAV_PARAM_TYPE_INT8), "ARMING_CHECK": (1.0, mav.MAV_PARAM_TYPE_INT32),
                        "BATT_MONITOR": (4.0, mav.MAV_PARAM_TYPE_INT8)}
            for name, (value, ptype) in recorded.items():
                if name not in params:
                    problems.append(f"{name} missing from the parameter list ({len(params)} parameters)")
                elif (params[name].param_value, params[name].param_type) != (value, ptype):
                    problems.append(f"{name}: {params[name].param_value} type {params[name].param_type}, "
                                    f"ArduCopter {value} type {ptype}")

            # fence and rally: empty, answered in their own mission type
            for mtype in (mav.MAV_MISSION_TYPE_FENCE, mav.MAV_MISSION_TYPE_RALLY):
                client.mav.mission_request_list_send(1, 1, mtype)
                c = _recv(client, "MISSION_COUNT", t_end, lambda m, t=mtype: m.mission_type == t)
                assert c.count == 0

            # a mission uploaded (home item 0, one waypoint) and downloaded back through the router
            lat0, lon0 = core.origin.ne_to_latlon(0.0, 0.0)
            items = [_mission_item(0, lat0, lon0, 0.0, mav.MAV_FRAME_GLOBAL),
                     _mission_item(1, lat0 + 0.001, lon0, 20.0, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT)]
            client.mav.mission_count_send(1, 1, len(items), mav.MAV_MISSION_TYPE_MISSION)
            while True:
                m = _recv(client, ["MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK"], t_end)
                if m.get_type() == "MISSION_ACK":
                    assert m.type == mav.MAV_MISSION_ACCEPTED, m
                    break
                client.mav.send(items[m.seq])
            client.mav.mission_request_list_send(1, 1, mav.MAV_MISSION_TYPE_MISSION)
            c = _recv(client, "MISSION_COUNT", t_end, lambda m: m.mission_type == mav.MAV_MISSION_TYPE_MISSION)
            assert c.count == 2
            got = []
            for seq in range(c.count):
                client.mav.mission_request_int_send(1, 1, seq, mav.MAV_MISSION_TYPE_MISSION)
                got.append(_recv(client, "MISSION_ITEM_INT", t_end, lambda m, s=seq: m.seq == s))
            client.mav.mission_ack_send(1, 1, mav.MAV_MISSION_ACCEPTED, mav.MAV_MISSION_TYPE_MISSION)
            assert (got[1].x, got[1].y, got[1].z) == (items[1].x, items[1].y, 20.0)

            t_more = time.monotonic() + 1.0       # a few more SYS_STATUS through MAVProxy's fence module
            while time.monotonic() < t_more:
                client.recv_match(blocking=True, timeout=0.1)
            print(f"through MAVProxy: its parameters after {t_params:.1f} s, the client's heartbeat, parameters, "
                  f"fence, rally and mission in {time.monotonic() - t0:.1f} s")
        finally:
            if router.poll() is None:
                router.terminate()               # SIGTERM: MAVProxy closes its tlog
                try:
                    router.wait(5)
                except subprocess.TimeoutExpired:
                    router.kill()
            router.wait(10)
            client.close()
    text = log.read_text()
    # MAVProxy's fence and rally modules fetched with the mission protocol: MISSION_COUNT 0 in their own type
    tlog = mavutil.mavlink_connection(str(tmp_path / "mav.tlog"), dialect="ardupilotmega")
    asked, counted = set(), {}
    while (m := tlog.recv_match(type=["MISSION_REQUEST_LIST", "MISSION_COUNT"])) is not None:
        if m.get_type() == "MISSION_REQUEST_LIST" and m.get_srcSystem() == 255:
            asked.add(m.mission_type)
        elif m.get_type() == "MISSION_COUNT" and m.get_srcSystem() == 1 and m.target_system == 255:
            counted.setdefault(m.mission_type, m.count)
    tlog.close()
    for mtype in (mav.MAV_MISSION_TYPE_FENCE, mav.MAV_MISSION_TYPE_RALLY):
        if mtype not in asked:
            problems.append(f"MAVProxy did not ask for mission type {mtype}")
        elif counted.get(mtype) != 0:
            problems.append(f"MAVProxy's MISSION_REQUEST_LIST type {mtype}: MISSION_COUNT {counted.get(mtype)}, "
                            "ArduCopter without a fence/rally: 0")
    assert re.search(r"Received \d+ parameters", text), f"MAVProxy did not get the parameters:\n{text}"
    assert "(ftp)" not in text                   # sim_bridge serves no param.pck: the parameter protocol did it
    problems += [f"MAVProxy: {ln}" for ln in text.splitlines() if BAD_LINE.search(ln)]
    if core.events["ftp_refused"] < 1:          # MAVProxy asked for @PARAM/param.pck first and was told no file
        problems.append("MAVFTP OpenFileRO @PARAM/param.pck not answered")
    assert not problems, "\n".join(problems) + f"\n--- MAVProxy's output:\n{text}"
