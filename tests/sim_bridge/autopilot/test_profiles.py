"""The autopilot profiles of sim_bridge's MAVLink vehicle: ``ardupilot`` row by row of the recordings' README
(the rows the recorded sessions do not exercise: the land detector, AUTO with the home item, DO_CHANGE_SPEED
in flight, ...), ``px4`` by PX4's conventions, and SETUP_SIGNING over a real UDP socket.

Most tests drive the sans-I/O core with a pymavlink codec (``CoreLink``) and step simulated time directly,
so they take milliseconds of wall time per simulated minute; the signing test runs over loopback UDP.
"""

from __future__ import annotations

import math
import os
import re
import subprocess
import sys
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_bridge.autopilot.profiles import PROFILES, px4_custom_mode
from sim_bridge.autopilot.vehicle import AUTO, GUIDED, LOITER, MavlinkVehicle
from tests.sim_bridge.autopilot.test_conformance_ardupilot import constant_series
from tests.paths import REPO
from tests.sim_bridge.autopilot.test_mavlink_vehicle import (WIND_LOG, Client, CoreLink, SimThread, setup_signing,
                                                            sim_config)

M = mavlink
NAN = float("nan")
pytestmark = pytest.mark.timeout(120)


def make(profile: str, wind=(0.0, 0.0), **kw) -> MavlinkVehicle:
    kw.setdefault("seed", 5)
    kw.setdefault("speedup", 50.0)
    kw.setdefault("physics_hz", 25.0)
    return MavlinkVehicle(sim_config(), constant_series(*wind), profile=profile, **kw)


def types(msgs) -> set[str]:
    return {m.get_type() for m in msgs}


def texts(msgs) -> list[str]:
    return [m.text for m in msgs if m.get_type() == "STATUSTEXT"]


def send_cmd(link: CoreLink, c: int, *p: float) -> tuple[int, list]:
    """COMMAND_LONG; returns (result, every message the vehicle answered with)."""
    p = list(p) + [0.0] * (7 - len(p))
    out = link.send(link.mav.command_long_encode(1, 1, c, 0, *p))
    acks = [m for m in out if m.get_type() == "COMMAND_ACK" and m.command == c]
    assert len(acks) == 1, out
    return acks[0].result, out


def send_cmd_int(link: CoreLink, c: int, frame: int, *p: float, x=0, y=0, z=0.0) -> int:
    p = list(p) + [0.0] * (4 - len(p))
    out = link.send(link.mav.command_int_encode(1, 1, frame, c, 0, 0, *p, x, y, z))
    acks = [m for m in out if m.get_type() == "COMMAND_ACK" and m.command == c]
    assert len(acks) == 1, out
    return acks[0].result


def latlon_e7(core, n, e):
    lat, lon = core.origin.ne_to_latlon(n, e)
    return int(round(lat * 1e7)), int(round(lon * 1e7))


def fly_to(link: CoreLink, alt_m: float = 10.0) -> None:
    """ardupilot profile: wait for GPS, GUIDED, arm, take off to ``alt_m``."""
    core = link.core
    if core.sim_time < 42.0:
        link.run(42.0 - core.sim_time)
    assert link.cmd(M.MAV_CMD_DO_SET_MODE, 1, GUIDED) == M.MAV_RESULT_ACCEPTED
    assert link.cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert link.cmd(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, 0, 0, alt_m) == M.MAV_RESULT_ACCEPTED
    for _ in range(60):
        link.run(1.0)
        if core.state.alt_m > alt_m - 0.5:
            return
    raise AssertionError(f"no takeoff: alt {core.state.alt_m:.1f} m")


# ---------------------------------------------------------------- ardupilot
def test_ardupilot_streams_only_on_request_and_wind_cov_is_denied():
    core = make("ardupilot")
    link = CoreLink(core)
    assert types(link.run(5.0)) <= {"HEARTBEAT", "TIMESYNC"}           # nothing streams unrequested
    r, out = send_cmd(link, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_WIND_COV, 100_000)
    assert r == M.MAV_RESULT_DENIED and "No ap_message for mavlink id (231)" in texts(out)
    r, _ = send_cmd(link, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 100_000)
    assert r == M.MAV_RESULT_ACCEPTED
    got = link.run(2.0)
    assert 18 <= sum(m.get_type() == "ATTITUDE" for m in got) <= 22 and "GLOBAL_POSITION_INT" not in types(got)
    # REQUEST_DATA_STREAM (MAVProxy): every group at the rate; stop turns them off
    link.send(link.mav.request_data_stream_encode(1, 1, M.MAV_DATA_STREAM_ALL, 4, 1))
    got = link.run(5.0)
    for t in ("GLOBAL_POSITION_INT", "VFR_HUD", "SYS_STATUS", "GPS_RAW_INT", "BATTERY_STATUS", "ATTITUDE"):
        assert 18 <= sum(m.get_type() == t for m in got) <= 22, t
    assert "WIND_COV" not in types(got) and "HOME_POSITION" not in types(got)
    link.send(link.mav.request_data_stream_encode(1, 1, M.MAV_DATA_STREAM_ALL, 0, 0))
    link.run(0.5)                                                      # records already on their way (delays)
    assert types(link.run(3.0)) <= {"HEARTBEAT", "TIMESYNC"}
    # legacy streams at once, WIND_COV included
    assert {"GLOBAL_POSITION_INT", "WIND_COV"} <= types(CoreLink(make("legacy")).run(3.0))


def test_ardupilot_boot_origin_home_nan_q_gps_gating_and_ground_wind():
    core = make("ardupilot", wind=(6.0, 90.0))
    link = CoreLink(core)
    r, _ = send_cmd(link, M.MAV_CMD_GET_HOME_POSITION)
    assert r == M.MAV_RESULT_FAILED                                    # no home before the EKF origin
    assert send_cmd(link, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_WIND, 500_000)[0] == M.MAV_RESULT_ACCEPTED
    got = link.run(25.0)
    assert "WIND" not in types(got)
    origin = [m for m in got if m.get_type() == "GPS_GLOBAL_ORIGIN"]
    homes = [m for m in got if m.get_type() == "HOME_POSITION"]
    assert len(origin) == 1 and len(homes) == 1 and all(math.isnan(q) for q in homes[0].q)
    assert "EKF3 IMU0 origin set" in texts(got)
    r, out = send_cmd(link, M.MAV_CMD_GET_HOME_POSITION)
    assert r == M.MAV_RESULT_ACCEPTED and "HOME_POSITION" in types(out)
    assert link.cmd(M.MAV_CMD_DO_SET_MODE, 1, GUIDED) == M.MAV_RESULT_ACCEPTED
    r, out = send_cmd(link, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert r == M.MAV_RESULT_FAILED and "Arm: Need Position Estimate" in texts(out)
    got = link.run(20.0)                                               # past 41 s: WIND, 0 / -180 on the ground
    winds = [m for m in got if m.get_type() == "WIND"]
    assert len(winds) >= 8 and all(w.speed == 0.0 and w.direction == -180.0 for w in winds)
    fly_to(link, 15.0)
    link.run(10.0)
    winds = [m for m in link.run(10.0) if m.get_type() == "WIND"]
    assert winds and all(3.0 < w.speed < 9.0 for w in winds)           # the estimate, once airborne


def test_ardupilot_boot_status_and_unsolicited_stat_runtime():
    core = make("ardupilot")
    link = CoreLink(core)
    got = link.run(3.0)
    st = [m.system_status for m in got if m.get_type() == "HEARTBEAT"]
    assert st[0] == M.MAV_STATE_BOOT and st[-1] == M.MAV_STATE_STANDBY
    got = link.run(62.0)
    pv = [m for m in got if m.get_type() == "PARAM_VALUE"]
    assert [(m.param_id, m.param_value, m.param_index) for m in pv] == [("STAT_RUNTIME", 30.0, 65535),
                                                                         ("STAT_RUNTIME", 60.0, 65535)]
    assert pv[0].param_count == len(core.snapshot()["params"])
    assert not [m for m in CoreLink(make("legacy")).run(65.0) if m.get_type() == "PARAM_VALUE"]


def test_ardupilot_disarm_delay_standby_and_takeoff_after_it_fails():
    core = make("ardupilot")
    link = CoreLink(core)
    link.run(42.0)
    assert link.cmd(M.MAV_CMD_DO_SET_MODE, 1, GUIDED) == M.MAV_RESULT_ACCEPTED
    r, out = send_cmd(link, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert r == M.MAV_RESULT_ACCEPTED and "Arming motors" in texts(out)
    hb = [m for m in link.run(2.0) if m.get_type() == "HEARTBEAT"]
    assert hb and all(h.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED and h.system_status == M.MAV_STATE_STANDBY
                      for h in hb)                                   # armed on the ground: STANDBY
    got = link.run(8.5)
    assert "Disarming motors" in texts(got) and not core.state.armed  # DISARM_DELAY 10 s
    assert core.param("DISARM_DELAY") == 10.0
    assert link.cmd(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, 0, 0, 20) == M.MAV_RESULT_FAILED
    fly_to(link, 10.0)
    hb = [m for m in link.run(2.0) if m.get_type() == "HEARTBEAT"]
    assert hb and all(h.system_status == M.MAV_STATE_ACTIVE for h in hb)


def test_ardupilot_reposition_forms_and_change_speed_sets_the_guided_speed():
    core = make("ardupilot")
    link = CoreLink(core)
    link.run(42.0)
    lat, lon = latlon_e7(core, 0.0, 0.0)
    assert link.cmd(M.MAV_CMD_DO_SET_MODE, 1, GUIDED) == M.MAV_RESULT_ACCEPTED
    # on the ground, disarmed: COMMAND_INT accepted and nothing moves
    assert send_cmd_int(link, M.MAV_CMD_DO_REPOSITION, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, -1, 1, 0, NAN,
                        x=lat + 9000, y=lon, z=20.0) == M.MAV_RESULT_ACCEPTED
    link.run(3.0)
    assert not core.state.airborne and abs(core.state.n_m) < 0.5
    fly_to(link, 15.0)
    n_lat, n_lon = latlon_e7(core, 800.0, 0.0)
    assert link.cmd(M.MAV_CMD_DO_REPOSITION, -1, 1, 0, NAN, n_lat * 1e-7, n_lon * 1e-7, 15.0) \
        == M.MAV_RESULT_UNSUPPORTED                                   # COMMAND_LONG: unsupported
    assert send_cmd_int(link, M.MAV_CMD_DO_REPOSITION, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, -1, 1, 0, NAN,
                        x=n_lat, y=n_lon, z=15.0) == M.MAV_RESULT_ACCEPTED
    link.run(20.0)
    v_default = math.hypot(core.state.vn_m_s, core.state.ve_m_s)
    for speed in (4.0, 8.0):
        assert link.cmd(M.MAV_CMD_DO_CHANGE_SPEED, 1, speed, -1) == M.MAV_RESULT_ACCEPTED
        assert core._guided_cmd.airspeed_m_s == speed
        link.run(8.0)
        assert abs(math.hypot(core.state.vn_m_s, core.state.ve_m_s) - speed) < 0.8, speed
    assert v_default > 8.5                                             # the default cruise was faster


def _upload(link: CoreLink, items) -> list:
    """MISSION_COUNT then each item when asked; returns every message the vehicle sent."""
    seen = link.send(link.mav.mission_count_encode(1, 1, len(items), 0))
    out = list(seen)
    for it in items:
        reqs = [m for m in seen if m.get_type() in ("MISSION_REQUEST", "MISSION_REQUEST_INT")]
        assert reqs and reqs[-1].seq == it[0], seen
        seen = link.send(link.mav.mission_item_int_encode(1, 1, *it, 0))
        out += seen
    return out


def test_ardupilot_mission_home_item_request_type_and_reached_from_one():
    core = make("ardupilot")
    link = CoreLink(core)
    link.run(42.0)
    h_lat, h_lon = latlon_e7(core, 0.0, 0.0)
    w_lat, w_lon = latlon_e7(core, 60.0, 0.0)
    rel = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    items = [(0, M.MAV_FRAME_GLOBAL, 16, 1, 1, 0, 0, 0, 0, h_lat, h_lon, 0.0),     # the home item, altitude 0
             (1, rel, 22, 0, 1, 0, 0, 0, 0, 0, 0, 12.0),
             (2, rel, 16, 0, 1, 0, 0, 0, 0, w_lat, w_lon, 12.0),
             (3, rel, 21, 0, 1, 0, 0, 0, 0, 0, 0, 0.0)]
    out = _upload(link, items)
    assert types(out) >= {"MISSION_REQUEST", "MISSION_ACK"} and "MISSION_REQUEST_INT" not in types(out)
    assert [m.type for m in out if m.get_type() == "MISSION_ACK"] == [M.MAV_MISSION_ACCEPTED]
    assert "Flight plan received" in texts(out)
    assert link.cmd(M.MAV_CMD_DO_SET_MODE, 1, GUIDED) == M.MAV_RESULT_ACCEPTED
    assert link.cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert link.cmd(M.MAV_CMD_DO_SET_MODE, 1, AUTO) == M.MAV_RESULT_ACCEPTED
    reached = []
    for _ in range(120):
        reached += [m.seq for m in link.run(1.0) if m.get_type() == "MISSION_ITEM_REACHED"]
        if not core.state.armed and core.sim_time > 60:
            break
    assert reached == [1, 2, 3]                                        # the home item is never reached
    # the legacy profile takes item 0 for a waypoint, so its altitude 0 AMSL is refused
    legacy = CoreLink(make("legacy"))
    out = legacy.send(legacy.mav.mission_count_encode(1, 1, len(items), 0))
    out = legacy.send(legacy.mav.mission_item_int_encode(1, 1, *items[0], 0))
    assert [m.type for m in out if m.get_type() == "MISSION_ACK"] == [M.MAV_MISSION_INVALID_PARAM7]


@pytest.mark.parametrize("wind_m_s, refused", [(9.0, True), (4.0, False)])
def test_ardupilot_refuses_the_disarm_after_landing_in_strong_wind(wind_m_s, refused):
    core = make("ardupilot", wind=(wind_m_s, 90.0))
    link = CoreLink(core)
    fly_to(link, 8.0)
    assert link.cmd(M.MAV_CMD_NAV_LAND, 0, 0, 0, NAN) == M.MAV_RESULT_ACCEPTED
    said: list[str] = []
    for _ in range(60):
        said += texts(link.run(1.0))
        if not core.state.airborne:
            break
    assert not core.state.airborne
    said += texts(link.run(3.0))
    assert any(t.startswith("SIM Hit ground at ") for t in said)
    assert ("Disarming motors" in said) == (not refused)
    if not refused:
        assert not core.state.armed and core.landed_state == M.MAV_LANDED_STATE_ON_GROUND
        return
    assert core.state.armed and core.landed_state == M.MAV_LANDED_STATE_LANDING
    assert link.cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == M.MAV_RESULT_FAILED
    assert core.state.armed and core.denied["disarm_not_landed"] == 1
    assert link.cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196) == M.MAV_RESULT_ACCEPTED   # forced
    assert not core.state.armed and core.landed_state == M.MAV_LANDED_STATE_ON_GROUND


def test_ardupilot_autopilot_version_parameters_and_unknown_command():
    core = make("ardupilot")
    link = CoreLink(core)
    r, out = send_cmd(link, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    av = [m for m in out if m.get_type() == "AUTOPILOT_VERSION"]
    assert r == M.MAV_RESULT_ACCEPTED and av[0].flight_sw_version == 0x04070000 and av[0].capabilities == 64495
    n = len(core.snapshot()["params"])
    for name, ptype in (("BATT_CAPACITY", M.MAV_PARAM_TYPE_INT32), ("WPNAV_SPEED", M.MAV_PARAM_TYPE_REAL32)):
        pv = [m for m in link.send(link.mav.param_request_read_encode(1, 1, name.encode(), -1))
              if m.get_type() == "PARAM_VALUE"]
        assert len(pv) == 1 and pv[0].param_id == name and pv[0].param_type == ptype
        assert pv[0].param_index == 65535 and pv[0].param_count == n
    pv = [m for m in link.send(link.mav.param_set_encode(1, 1, b"WPNAV_SPEED", 1200.0, M.MAV_PARAM_TYPE_REAL32))
          if m.get_type() == "PARAM_VALUE"]
    assert len(pv) == 1 and pv[0].param_value == 1200.0 and pv[0].param_index == 65535
    assert core.param("WPNAV_SPEED") == 1200.0
    assert link.cmd(31999) == M.MAV_RESULT_UNSUPPORTED
    assert link.cmd(M.MAV_CMD_DO_SET_MODE, 1, GUIDED) == M.MAV_RESULT_ACCEPTED
    assert link.cmd(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, 0, 0, 20) == M.MAV_RESULT_FAILED   # disarmed


def test_unknown_profile_is_a_clear_error():
    with pytest.raises(ValueError, match="autopilot profile 'apm': expected one of ardupilot, px4, legacy"):
        make("apm")
    assert set(PROFILES) == {"ardupilot", "px4", "legacy"}


# ---------------------------------------------------------------- px4
def test_px4_profile_identity_modes_streams_and_commands():
    """The px4 profile as PX4 v1.15.4 was recorded (test_conformance_px4.py holds it to the tlogs row by row)."""
    core = make("px4", wind=(5.0, 90.0))
    link = CoreLink(core)
    got = link.run(3.0)
    hb = [m for m in got if m.get_type() == "HEARTBEAT"]
    assert hb and hb[0].autopilot == M.MAV_AUTOPILOT_PX4 and hb[0].custom_mode == px4_custom_mode(4, 3)   # Hold
    assert hb[0].system_status == M.MAV_STATE_UNINIT                       # no position estimate yet
    assert not {"GLOBAL_POSITION_INT", "ATTITUDE", "WIND_COV", "WIND"} & types(got)
    assert link.cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_TEMPORARILY_REJECTED
    got = link.run(34.0)
    assert "GLOBAL_POSITION_INT" in types(got) and "WIND_COV" not in types(got)   # no wind estimate by default
    assert link.cmd(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_WIND, 500_000) == M.MAV_RESULT_FAILED
    assert link.cmd(M.MAV_CMD_DO_SET_MODE, 1, 1) == M.MAV_RESULT_UNSUPPORTED                   # MANUAL
    assert link.cmd(M.MAV_CMD_DO_SET_MODE, 1, 4, 3) == M.MAV_RESULT_ACCEPTED and core.mode == LOITER
    assert link.cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert link.cmd(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN,
                    core.home_alt_msl + 10) == M.MAV_RESULT_ACCEPTED                             # param7 AMSL
    hb = [m for m in link.run(1.0) if m.get_type() == "HEARTBEAT"]
    assert hb[-1].custom_mode == px4_custom_mode(4, 2)                                          # AUTO.TAKEOFF
    for _ in range(30):
        link.run(1.0)
        if core.state.alt_m > 9.5:
            break
    link.run(2.0)
    hb = [m for m in link.run(1.5) if m.get_type() == "HEARTBEAT"]
    assert hb[-1].custom_mode == px4_custom_mode(4, 3)                                          # AUTO.LOITER
    lat, lon = latlon_e7(core, 100.0, 0.0)
    assert link.cmd(M.MAV_CMD_DO_REPOSITION, -1, 1, 0, NAN, lat * 1e-7, lon * 1e-7,
                    core.origin.alt_msl_m + 10.0) == M.MAV_RESULT_ACCEPTED                      # COMMAND_LONG ok
    assert core.mode == GUIDED and core._guided_cmd.target_ne_m[0] == pytest.approx(100.0, abs=0.5)
    out = link.send(link.mav.mission_count_encode(1, 1, 1, 0))
    assert "MISSION_REQUEST" in types(out)                           # PX4 starts in the float variant
    assert link.cmd(M.MAV_CMD_DO_SET_MODE, 1, 4, 5) == M.MAV_RESULT_ACCEPTED                   # AUTO.RTL
    hb = [m for m in link.run(1.5) if m.get_type() == "HEARTBEAT"]
    assert hb[-1].custom_mode == px4_custom_mode(4, 5)


# ---------------------------------------------------------------- SETUP_SIGNING over UDP
def test_setup_signing_provisions_the_key_and_an_all_zero_key_turns_it_off():
    key = bytes(range(100, 132))
    core = make("ardupilot", speedup=20.0)
    with SimThread(core) as sim, Client(sim.port) as c:
        c.connect()
        ts = int((time.time() - 1420070400) * 100_000)
        c.send(c.mav.setup_signing_encode(1, 1, list(key), ts))
        deadline = time.monotonic() + 5
        while not sim.call(lambda: core.signing_required) and time.monotonic() < deadline:
            c._poll(0.05)
        assert sim.call(lambda: (core.signing_required, core.events["signing_setup"])) == (True, 1)
        base = sim.call(lambda: core.rejected["unsigned"])
        c.inbox.clear()
        c.send(c.mav.command_long_encode(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0))
        assert c.recv_match("COMMAND_ACK", timeout=1.0) is None                  # unsigned: dropped
        assert sim.call(lambda: core.rejected["unsigned"]) == base + 1
        with Client(sim.port, key=key, sysid=254) as s:                          # signed with the new key
            ack = s.command_long(M.MAV_CMD_REQUEST_MESSAGE, 148)
            assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
            assert ack.get_signed() if hasattr(ack, "get_signed") else True
            s.send(s.mav.setup_signing_encode(1, 1, [0] * 32, 0))              # all zero: signing off
            deadline = time.monotonic() + 5
            while sim.call(lambda: core.signing_enabled) and time.monotonic() < deadline:
                s._poll(0.05)
        assert sim.call(lambda: (core.signing_enabled, core.signing_required)) == (False, False)
        ack = c.command_long(M.MAV_CMD_REQUEST_MESSAGE, 148)
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED           # unsigned accepted again


def test_setup_signing_unsigned_is_refused_while_signing_is_required():
    key, other = bytes(range(32)), bytes(range(1, 33))
    core = make("legacy", signing_key=key)
    link = CoreLink(core)
    link.send(link.mav.setup_signing_encode(1, 1, list(other), 1))             # unsigned: rejected
    assert core.rejected["unsigned"] == 1 and core._mav.signing.secret_key == key
    setup_signing(link.mav, key, 3)
    link.send(link.mav.setup_signing_encode(1, 1, list(other), 1))             # signed with the key: accepted
    assert core._mav.signing.secret_key == other and core.signing_required


# ---------------------------------------------------------------- the CLI
@pytest.mark.parametrize("how, autopilot, custom_mode", [
    (["--profile", "px4"], M.MAV_AUTOPILOT_PX4, px4_custom_mode(4, 3)),     # PX4 boots in Hold
    ("env:ardupilot", M.MAV_AUTOPILOT_ARDUPILOTMEGA, 0),
    ([], M.MAV_AUTOPILOT_ARDUPILOTMEGA, 0)])      # the CLI default: ardupilot
def test_cli_profile_option_and_environment_default(how, autopilot, custom_mode):
    """``ewr sim --profile px4`` (or EWR_SIM_PROFILE=ardupilot) serves that profile and says so."""
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.pop("EWR_SIM_PROFILE", None)
    args = how if isinstance(how, list) else []
    if isinstance(how, str):
        env["EWR_SIM_PROFILE"] = how.split(":", 1)[1]
    proc = subprocess.Popen([sys.executable, "-m", "sim_bridge", "--listen", "udp:127.0.0.1:0", "--speedup", "10",
                             "--duration-s", "600", "--wind-log", str(WIND_LOG), *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO, env=env)
    try:
        line = proc.stdout.readline()
        m = re.search(r"listening udp:127\.0\.0\.1:(\d+) .*profile (\w+)", line)
        assert m, f"unexpected first line {line!r}"
        assert m.group(2) == (args[1] if args else "ardupilot")
        with Client(int(m.group(1))) as c:
            hb = c.connect()
            assert (hb.autopilot, hb.custom_mode) == (autopilot, custom_mode)
    finally:
        proc.terminate()
        out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    env["EWR_SIM_PROFILE"] = "apm"
    bad = subprocess.run([sys.executable, "-m", "sim_bridge", "--duration-s", "1"], capture_output=True, text=True,
                         cwd=REPO, env=env, timeout=60)
    assert bad.returncode == 2 and "autopilot profile 'apm'" in bad.stderr


# ---------------------------------------------------------------- DO_SET_HOME, both profiles
@pytest.mark.parametrize("profile", ["ardupilot", "px4"])
def test_do_set_home_in_flight_moves_the_rtl_destination(profile):
    """DO_SET_HOME param1 0 (COMMAND_INT, GLOBAL_INT, z AMSL) as recorded on ArduCopter (a point 100 m east:
    ACCEPTED, HOME_POSITION moves) and as PX4's Commander takes it (param5/6/7, z AMSL in any frame; DENIED
    without a global position): in flight, the RTL then lands at the new home."""
    core = make(profile)
    link = CoreLink(core)
    lat, lon = latlon_e7(core, 0.0, 200.0)
    alt = core.origin.alt_msl_m
    if profile == "px4":
        link.run(3.0)      # no global position yet
        assert send_cmd_int(link, M.MAV_CMD_DO_SET_HOME, M.MAV_FRAME_GLOBAL_INT, 0, x=lat, y=lon, z=alt) \
            == M.MAV_RESULT_DENIED
        link.run(34.0)
        assert link.cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
        assert link.cmd(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN, alt + 15.0) == M.MAV_RESULT_ACCEPTED
        for _ in range(60):
            link.run(1.0)
            if core.state.alt_m > 14.0:
                break
    else:
        fly_to(link, 15.0)
    out = link.send(link.mav.command_int_encode(1, 1, M.MAV_FRAME_GLOBAL_INT, M.MAV_CMD_DO_SET_HOME, 0, 0,
                                                0, 0, 0, NAN, lat, lon, alt))
    assert [m.result for m in out if m.get_type() == "COMMAND_ACK"] == [M.MAV_RESULT_ACCEPTED]
    home = [m for m in out if m.get_type() == "HOME_POSITION"]
    assert home and abs(home[-1].latitude - lat) <= 1 and abs(home[-1].longitude - lon) <= 1
    assert abs(home[-1].altitude / 1000.0 - alt) < 0.01
    assert link.cmd(M.MAV_CMD_NAV_RETURN_TO_LAUNCH) == M.MAV_RESULT_ACCEPTED
    for _ in range(240):
        link.run(1.0)
        if not core.state.armed:
            break
    assert not core.state.airborne and not core.state.armed
    assert math.hypot(core.state.n_m, core.state.e_m - 200.0) < 3.0, (core.state.n_m, core.state.e_m)
