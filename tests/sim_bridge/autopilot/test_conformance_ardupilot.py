"""sim_bridge's ``ardupilot`` profile held to the recorded ArduCopter SITL sessions (issue 12.5).

The tlogs in ``SHARED_DATA/ardupilot-sitl/`` hold both directions of real sessions with ArduCopter V4.7.0-dev
(SITL at speedup 5). Each test takes the CLIENT side of a session (every frame whose source is not the
autopilot, system 1 / component 1: MAVProxy is 255/230, the companion 1/191), replays those exact bytes over
a real UDP socket to a :class:`VehicleServer` running the ``ardupilot`` profile (placed at the recorded home,
under the recorded wind), each frame sent when the simulator's vehicle clock reaches the recorded vehicle
time (tlog wall time x 5). The simulator runs as fast as it can but in lock-step with the replay
(``sim_time_limit_s`` is raised 4 s of vehicle time at a time), so a loaded machine changes the wall time
of the replay, not what is compared. It compares what sim_bridge answers with what ArduCopter answered:

- COMMAND_ACK result per command (COMMAND_LONG and COMMAND_INT, in order), in six sessions;
- the parameter protocol: the PARAM_VALUE answering each PARAM_REQUEST_READ / PARAM_SET (id, type, index,
  the echoed value of a PARAM_SET);
- the mission protocol: the message types the vehicle sends during an upload and a download, and the
  download of the home item;
- the stream set: which periodic messages flow with nothing requested and after the requests, and their rates.

A difference is a failing test unless it is listed in ``EXCEPTIONS`` below with the reason it is accepted.
``CONFORMANCE_TABLE`` (printed at the end of the module's run, ``-s`` to see it) is the row-by-row table.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import math
import time

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_bridge.autopilot.vehicle import MAV_CMD_NAME, MavlinkVehicle
from sim_bridge.wind.series import WindSeries
from tests.paths import SHARED_DATA
from tests.sim_bridge.autopilot.test_mavlink_vehicle import Client, SimThread, sim_config

M = mavlink
TLOG_DIR = SHARED_DATA / "ardupilot-sitl"
REC_SPEEDUP = 5.0                 # the SITL ran at speedup 5: vehicle time = 5 x tlog wall time
STEP_S = 4.0                      # the replay releases simulated time in slices of this (lock-step with the client)
HOME = (-35.3632621, 149.1652374, 584.09)   # the recorded home (CMAC), lat, lon, alt AMSL
AUTOPILOT = (1, 1)

pytestmark = [pytest.mark.timeout(120),
              pytest.mark.skipif(not TLOG_DIR.is_dir(), reason=f"recorded ArduCopter sessions not found in "
                                 f"{TLOG_DIR} (set EWR_SHARED_DATA to the folder holding ardupilot-sitl/)")]

# session -> (true wind speed m/s, from deg) of the recording
SESSIONS = {
    "companion-refusals.tlog": (0.0, 0.0),
    "mavproxy-gcs-session.tlog": (0.0, 0.0),
    "companion-request-data-stream.tlog": (0.0, 0.0),
    "companion-flight-wind5.tlog": (5.0, 90.0),
    "companion-turbulent-wind8.tlog": (8.0, 45.0),
    "companion-delivery-wind5.tlog": (5.0, 90.0),
}

# Accepted differences: (kind, key) -> reason. Keys are produced by the tests below.
EXCEPTIONS: dict[tuple[str, str], str] = {
    ("param", "param_count"): "ArduCopter has 1349 parameters; sim_bridge has the 12 its physics uses and the "
                              "12 a ground station's fence, rally, arm and battery views read (PARAM_VALUE "
                              "carries our true count)",
    ("param", "value BATT_CAPACITY"): "the recorded run set BATT_CAPACITY 10000; sim_bridge reports the "
                                      "configured airframe's pack (configs/sim.toml)",
    ("param", "value WPNAV_SPEED"): "ArduCopter's default 1000 cm/s; sim_bridge's default is the airframe's "
                                    "cruise airspeed (configs/sim.toml)",
    ("param", "PARAM_REQUEST_LIST"): "a full list is 1349 PARAM_VALUEs on ArduCopter, 24 here (same protocol)",
    ("stream", "extra types"): "after REQUEST_DATA_STREAM ArduCopter also streams sensor internals sim_bridge "
                               "does not model (AHRS, AHRS2, RAW_IMU, SCALED_IMU2/3, SCALED_PRESSURE(2), "
                               "EKF_STATUS_REPORT, ESC_TELEMETRY_1_TO_4, MEMINFO, NAV_CONTROLLER_OUTPUT, "
                               "POWER_STATUS, RC_CHANNELS, SERVO_OUTPUT_RAW, SYSTEM_TIME, "
                               "TERRAIN_REPORT, TERRAIN_REQUEST, VIBRATION, LOCAL_POSITION_NED)",
    ("stream", "unsolicited PARAM_VALUE"): "ArduCopter broadcasts PARAM_VALUE when it saves a value: sim_bridge "
                                           "does it for STAT_RUNTIME (every 30 s), not for the calibration "
                                           "values (INS_*, BARO*, COMPASS_*) or STAT_FLTTIME it has none of",
    ("sys_status", "logging"): "ArduCopter's LOGGING enabled bit starts at an arming attempt, a refused one "
                               "included (turbulent-wind8: 'Arm: Need Position Estimate'); sim_bridge's at the "
                               "arm, both hold it 15 s after the disarm",
}
# message types ArduCopter sends that sim_bridge does not synthesize (the ("stream", "extra types") exception)
NOT_MODELLED = frozenset({
    "AHRS", "AHRS2", "RAW_IMU", "SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3", "SCALED_PRESSURE", "SCALED_PRESSURE2",
    "EKF_STATUS_REPORT", "ESC_TELEMETRY_1_TO_4", "MEMINFO", "NAV_CONTROLLER_OUTPUT", "POWER_STATUS",
    "RC_CHANNELS", "SERVO_OUTPUT_RAW", "SYSTEM_TIME", "TERRAIN_REPORT",
    "TERRAIN_REQUEST", "VIBRATION", "LOCAL_POSITION_NED", "RC_CHANNELS_RAW", "RAW_RPM",
    "MCU_STATUS", "GIMBAL_DEVICE_ATTITUDE_STATUS", "AOA_SSA", "GPS2_RAW", "FENCE_STATUS", "BATTERY2"})
EVENT_TYPES = frozenset({"COMMAND_ACK", "STATUSTEXT", "PARAM_VALUE", "AUTOPILOT_VERSION", "MISSION_REQUEST",
                         "MISSION_REQUEST_INT", "MISSION_ACK", "MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM",
                         "MISSION_ITEM_REACHED", "GPS_GLOBAL_ORIGIN", "TIMESYNC", "HEARTBEAT", "HOME_POSITION",
                         "MESSAGE_INTERVAL"})

CONFORMANCE_TABLE: list[tuple[str, str, str, str, str]] = []    # (session, what, ArduCopter, sim_bridge, match)
REPLAY_WALL_S: dict[str, float] = {}


@dataclasses.dataclass
class Frame:
    t_veh_s: float          # vehicle time of the frame (recorded: 5 x tlog wall time from the first frame)
    src: tuple[int, int]
    msg: object
    raw: bytes


@functools.lru_cache(maxsize=None)
def load_session(name: str) -> tuple[Frame, ...]:
    """Every frame of one tlog, in order, with its vehicle time."""
    conn = mavutil.mavlink_connection(str(TLOG_DIR / name), dialect="ardupilotmega")
    frames: list[Frame] = []
    t0 = None
    try:
        while True:
            m = conn.recv_match()
            if m is None:
                break
            if m.get_type() in ("BAD_DATA", "UNKNOWN"):
                continue
            t0 = m._timestamp if t0 is None else t0
            frames.append(Frame((m._timestamp - t0) * REC_SPEEDUP, (m.get_srcSystem(), m.get_srcComponent()), m,
                                bytes(m.get_msgbuf())))
    finally:
        conn.close()
    return tuple(frames)


def boot_offset_s(frames) -> float:
    """Vehicle time since boot at the tlog's first frame (from the first time_boot_ms seen)."""
    for f in frames:
        if f.src == AUTOPILOT and hasattr(f.msg, "time_boot_ms"):
            return max(f.msg.time_boot_ms / 1000.0 - f.t_veh_s, 0.0)
    return 0.0


def constant_series(speed_m_s: float, dir_from_deg: float) -> WindSeries:
    t = np.array([1.6e9, 1.6e9 + 3 * 86400.0])
    return WindSeries("CONST", "constant wind (conformance replay)", t, np.full(2, float(speed_m_s)),
                      np.full(2, float(dir_from_deg)), np.full(2, np.nan), np.zeros(2, bool))


def recorded_home_config():
    cfg = sim_config()
    tp = dataclasses.replace(cfg.telemetry, origin_lat_deg=HOME[0], origin_lon_deg=HOME[1], origin_alt_msl_m=HOME[2])
    return dataclasses.replace(cfg, telemetry=tp)


@dataclasses.dataclass
class Replay:
    events: list            # ("C", i, t_veh, msg) for client frame i, ("V", t_veh, msg) for a vehicle frame
    core: MavlinkVehicle
    wall_s: float


@functools.lru_cache(maxsize=None)
def replay(name: str) -> Replay:
    """Send the client side of ``name`` to sim_bridge (ardupilot profile) over UDP; record both directions."""
    frames = load_session(name)
    offset = boot_offset_s(frames)
    client = [f for f in frames if f.src != AUTOPILOT]
    end_s = frames[-1].t_veh_s + offset
    core = MavlinkVehicle(recorded_home_config(), constant_series(*SESSIONS[name]), seed=3, speedup=1e4,
                          physics_hz=25.0, profile="ardupilot")
    core.sim_time_limit_s = 0.0                  # lock-step: the replay releases simulated time in STEP_S slices
    events: list = []
    t_wall0 = time.perf_counter()
    with SimThread(core) as sim, Client(sim.port) as c:
        c.sock.settimeout(0.001)
        def collect() -> None:
            while c.inbox:
                events.append(("V", core.sim_time, c.inbox.popleft()))

        def advance_to(t_s: float) -> None:
            while core.sim_time_limit_s < t_s:
                core.sim_time_limit_s = min(core.sim_time_limit_s + STEP_S, t_s)
                deadline = time.monotonic() + 10.0
                while core.sim_time < core.sim_time_limit_s - core.dt:
                    assert time.monotonic() < deadline, f"{name}: simulator stuck at {core.sim_time:.1f} s"
                    c._poll(0.001)
                    collect()
                c._poll(0.001)
                collect()
        for i, f in enumerate(client):
            advance_to(f.t_veh_s + offset)
            c.send_raw(f.raw)
            events.append(("C", i, core.sim_time, f.msg))
            c._poll(0.002)
            collect()
        advance_to(end_s)
        c._poll(0.05)
        collect()
    REPLAY_WALL_S[name] = time.perf_counter() - t_wall0
    return Replay(events, core, REPLAY_WALL_S[name])


def recorded_events(name: str) -> list:
    frames = load_session(name)
    out, i = [], 0
    for f in frames:
        if f.src == AUTOPILOT:
            out.append(("V", f.t_veh_s, f.msg))
        else:
            out.append(("C", i, f.t_veh_s, f.msg))
            i += 1
    return out


def answers(events, pred_for_request) -> list:
    """Pair each client frame r with pred_for_request(r) -> match function to the vehicle frame that answers it:
    every vehicle frame goes to the OLDEST unanswered request it matches (answers come in request order, and
    over UDP at a high speedup they may arrive after later requests were sent). [(request, answer or None)]."""
    out: list = []
    pending: list[tuple[int, object]] = []          # (index into out, match)
    for e in events:
        if e[0] == "C":
            match = pred_for_request(e[3])
            if match is not None:
                out.append([e[3], None])
                pending.append((len(out) - 1, match))
            continue
        for j, (k, match) in enumerate(pending):
            if match(e[2]):
                out[k][1] = e[2]
                del pending[j]
                break
    return [tuple(x) for x in out]


def _cmd_label(m) -> str:
    kind = "LONG" if m.get_type() == "COMMAND_LONG" else "INT"
    name = MAV_CMD_NAME.get(m.command, str(m.command))
    if m.command in (M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAV_CMD_REQUEST_MESSAGE):
        name += f"({int(m.param1)})"
    elif m.command == M.MAV_CMD_COMPONENT_ARM_DISARM:
        name += "(arm)" if m.param1 == 1 else "(disarm)"
    elif m.command == M.MAV_CMD_DO_SET_MODE:
        name += f"({int(m.param2)})"
    return f"{name} {kind}"


def _ack_match(req):
    if req.get_type() not in ("COMMAND_LONG", "COMMAND_INT"):
        return None
    return lambda v: v.get_type() == "COMMAND_ACK" and v.command == req.command


def _result_name(r) -> str:
    return "no answer" if r is None else M.enums["MAV_RESULT"][r].name.replace("MAV_RESULT_", "")


# ---------------------------------------------------------------- tests
@pytest.mark.parametrize("name", list(SESSIONS))
def test_command_results_match_arducopter(name):
    rec = answers(recorded_events(name), _ack_match)
    ours = answers(replay(name).events, _ack_match)
    assert [r.command for r, _ in rec] == [r.command for r, _ in ours]
    bad = []
    for (req, a_rec), (_, a_ours) in zip(rec, ours):
        r_rec = None if a_rec is None else a_rec.result
        r_ours = None if a_ours is None else a_ours.result
        ok = r_rec == r_ours
        CONFORMANCE_TABLE.append((name, _cmd_label(req), _result_name(r_rec), _result_name(r_ours),
                                  "yes" if ok else "NO"))
        if not ok:
            bad.append(f"{_cmd_label(req)} at {req._timestamp:.2f}: ArduCopter {_result_name(r_rec)}, "
                       f"sim_bridge {_result_name(r_ours)}")
    assert not bad, "\n".join(bad)


def _param_match(req):
    if req.get_type() not in ("PARAM_REQUEST_READ", "PARAM_SET"):
        return None
    pid = req.param_id
    return lambda v: v.get_type() == "PARAM_VALUE" and v.param_id == pid


@pytest.mark.parametrize("name", ["companion-refusals.tlog", "mavproxy-gcs-session.tlog"])
def test_parameter_protocol_matches_arducopter(name):
    rec = answers(recorded_events(name), _param_match)
    ours = answers(replay(name).events, _param_match)
    assert rec and len(rec) == len(ours)
    bad = []
    for (req, a), (_, b) in zip(rec, ours):
        what = f"{req.get_type()} {req.param_id}"
        assert a is not None, f"{what}: no answer in the recording"
        assert b is not None, f"{what}: sim_bridge sent no PARAM_VALUE"
        for field in ("param_type", "param_index"):
            ok = getattr(a, field) == getattr(b, field)
            CONFORMANCE_TABLE.append((name, f"{what} .{field}", str(getattr(a, field)), str(getattr(b, field)),
                                      "yes" if ok else "NO"))
            if not ok:
                bad.append(f"{what}.{field}: {getattr(a, field)} vs {getattr(b, field)}")
        key = ("param", f"value {req.param_id}")
        ok = a.param_value == b.param_value
        exc = req.get_type() == "PARAM_REQUEST_READ" and key in EXCEPTIONS
        CONFORMANCE_TABLE.append((name, f"{what} .param_value", f"{a.param_value:g}", f"{b.param_value:g}",
                                  "yes" if ok else "exception" if exc else "NO"))
        if not ok and not exc:
            bad.append(f"{what}.param_value: {a.param_value} vs {b.param_value}")
        CONFORMANCE_TABLE.append((name, f"{what} .param_count", str(a.param_count), str(b.param_count),
                                  "yes" if a.param_count == b.param_count else "exception"))
        assert b.param_count == len(replay(name).core.snapshot()["params"])   # ours is honest
    assert not bad, "\n".join(bad)


_MISSION_TYPES = ("MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK", "MISSION_COUNT", "MISSION_ITEM_INT",
                  "MISSION_ITEM")


def _mission_exchanges(events) -> list[tuple[str, list[str]]]:
    """[(client message type, [vehicle mission message types (+ 'Flight plan received') until the next client
    mission message])]: the shape of each mission transfer."""
    out: list[tuple[str, list[str]]] = []
    for e in events:
        if e[0] == "C" and e[3].get_type() in ("MISSION_COUNT", "MISSION_REQUEST_LIST"):
            out.append((e[3].get_type(), []))
        elif e[0] == "V" and out:
            t = e[2].get_type()
            if t in _MISSION_TYPES:
                out[-1][1].append(t if t != "MISSION_ACK" else f"MISSION_ACK({e[2].type})")
            elif t == "STATUSTEXT" and e[2].text == "Flight plan received":
                out[-1][1].append("STATUSTEXT Flight plan received")
    return out


@pytest.mark.parametrize("name", ["mavproxy-gcs-session.tlog", "companion-flight-wind5.tlog"])
def test_mission_protocol_matches_arducopter(name):
    rec = _mission_exchanges(recorded_events(name))
    ours = _mission_exchanges(replay(name).events)
    assert rec, "no mission transfer in the recording"
    for k, ((c1, v1), (c2, v2)) in enumerate(zip(rec, ours)):
        CONFORMANCE_TABLE.append((name, f"mission {c1} #{k}", " ".join(_runs(v1)), " ".join(_runs(v2)),
                                  "yes" if v1 == v2 else "NO"))
    assert [c for c, _ in rec] == [c for c, _ in ours]
    assert [v for _, v in rec] == [v for _, v in ours]


def test_home_item_downloads_as_home_like_arducopter():
    name = "mavproxy-gcs-session.tlog"

    def items(events):
        return [e[2] for e in events if e[0] == "V" and e[2].get_type() == "MISSION_ITEM_INT" and e[2].seq == 0]

    a, b = items(recorded_events(name)), items(replay(name).events)
    assert a and b
    for x, y in zip(a, b):
        assert (x.frame, x.command) == (y.frame, y.command) == (M.MAV_FRAME_GLOBAL, M.MAV_CMD_NAV_WAYPOINT)
        assert abs(x.z - y.z) < 0.5 and abs(x.x - y.x) < 50 and abs(x.y - y.y) < 50   # home, AMSL
    CONFORMANCE_TABLE.append((name, "mission item 0 download", f"home frame {a[0].frame} z {a[0].z:.1f}",
                              f"home frame {b[0].frame} z {b[0].z:.1f}", "yes"))


def _runs(types: list[str]) -> list[str]:
    out: list[str] = []
    for t in types:
        if out and out[-1].split(" x")[0] == t:
            base, _, n = out[-1].partition(" x")
            out[-1] = f"{base} x{int(n or 1) + 1}"
        else:
            out.append(t)
    return out


def _periodic_types(events, t_from: float, t_to: float, min_count: int = 3) -> dict[str, float]:
    """Types the vehicle sent at least ``min_count`` times in [t_from, t_to) of vehicle time -> rate (Hz)."""
    c = collections.Counter(e[2].get_type() for e in events if e[0] == "V" and t_from <= e[1] < t_to)
    span = max(t_to - t_from, 1e-9)
    return {k: n / span for k, n in c.items() if n >= min_count}


def _first_request_t(events) -> float:
    return next(e[2] for e in events if e[0] == "C" and e[3].get_type() != "HEARTBEAT")


@pytest.mark.parametrize("name", ["companion-refusals.tlog", "companion-request-data-stream.tlog",
                                  "companion-flight-wind5.tlog", "companion-turbulent-wind8.tlog"])
def test_stream_set_and_rates_match_arducopter(name):
    rec_ev, our_ev = recorded_events(name), replay(name).events
    # before any request: nothing but events (no stream at all)
    for label, ev in (("ArduCopter", rec_ev), ("sim_bridge", our_ev)):
        t1 = _first_request_t(ev)
        before = set(_periodic_types(ev, 0.0, t1, min_count=2)) - EVENT_TYPES
        assert not before, f"{label} streamed {before} before any request"
    # after the requests: the same periodic set (except what we do not model), rates within 25 %
    t_req_rec, t_req_ours = _first_request_t(rec_ev), _first_request_t(our_ev)
    span = 25.0
    a = _periodic_types(rec_ev, t_req_rec + 5.0, t_req_rec + 5.0 + span)
    b = _periodic_types(our_ev, t_req_ours + 5.0, t_req_ours + 5.0 + span)
    a_set = set(a) - EVENT_TYPES - NOT_MODELLED
    b_set = set(b) - EVENT_TYPES
    CONFORMANCE_TABLE.append((name, "stream set after requests", " ".join(sorted(a_set)), " ".join(sorted(b_set)),
                              "yes" if a_set == b_set else "NO"))
    extra = (set(a) - EVENT_TYPES) & NOT_MODELLED
    if extra:
        CONFORMANCE_TABLE.append((name, "streams not modelled", " ".join(sorted(extra)), "-", "exception"))
    assert a_set == b_set
    bad = []
    for k in sorted(a_set):
        ok = abs(b[k] - a[k]) <= 0.25 * a[k]
        CONFORMANCE_TABLE.append((name, f"rate {k} (Hz, vehicle time)", f"{a[k]:.2f}", f"{b[k]:.2f}",
                                  "yes" if ok else "NO"))
        if not ok:
            bad.append(f"{k}: {a[k]:.2f} Hz vs {b[k]:.2f} Hz")
    assert not bad, "\n".join(bad)


def test_wind_on_the_ground_and_home_q_like_arducopter():
    """WIND speed 0 / direction -180 on the ground and HOME_POSITION.q NaN, in both."""
    name = "companion-refusals.tlog"
    for label, ev in (("ArduCopter", recorded_events(name)), ("sim_bridge", replay(name).events)):
        t1 = [e[2] for e in ev if e[0] == "C" and e[3].get_type() == "COMMAND_LONG" and e[3].command == 22][-1]
        winds = [e[2] for e in ev if e[0] == "V" and e[2].get_type() == "WIND" and e[1] < t1]
        homes = [e[2] for e in ev if e[0] == "V" and e[2].get_type() == "HOME_POSITION"]
        assert winds and all(w.speed == 0.0 and w.direction == -180.0 for w in winds), label
        assert homes and all(all(math.isnan(q) for q in h.q) for h in homes), label
    CONFORMANCE_TABLE.append((name, "WIND on the ground", "speed 0, direction -180", "speed 0, direction -180",
                              "yes"))
    CONFORMANCE_TABLE.append((name, "HOME_POSITION.q", "NaN x4", "NaN x4", "yes"))


def test_statustexts_of_refusals_like_arducopter():
    """The STATUSTEXTs a client acts on: the denied WIND_COV, arming, disarming, the flight plan."""
    for name, texts in (("companion-refusals.tlog", ("No ap_message for mavlink id (231)", "Arming motors",
                                                     "Disarming motors")),
                        ("mavproxy-gcs-session.tlog", ("Flight plan received", "Arming motors",
                                                       "Disarming motors"))):
        got_rec = {e[2].text for e in recorded_events(name) if e[0] == "V" and e[2].get_type() == "STATUSTEXT"}
        got_ours = {e[2].text for e in replay(name).events if e[0] == "V" and e[2].get_type() == "STATUSTEXT"}
        for t in texts:
            assert t in got_rec, f"recording {name} lacks {t!r}"
            CONFORMANCE_TABLE.append((name, f"STATUSTEXT {t!r}", "sent", "sent" if t in got_ours else "missing",
                                      "yes" if t in got_ours else "NO"))
            assert t in got_ours, f"sim_bridge did not send {t!r} in {name}"


def _sys_status_states(events, t_from_s: float = 30.0) -> collections.Counter:
    return collections.Counter((e[2].onboard_control_sensors_present, e[2].onboard_control_sensors_enabled,
                                e[2].onboard_control_sensors_health) for e in events
                               if e[0] == "V" and e[2].get_type() == "SYS_STATUS" and e[1] >= t_from_s)


@pytest.mark.parametrize("name", ["companion-refusals.tlog", "companion-request-data-stream.tlog",
                                  "companion-turbulent-wind8.tlog"])
def test_sys_status_sensor_bits_match_arducopter(name):
    """SYS_STATUS sensor bits (issue 26.6): a ground station's fence module reads a missing geofence HEALTH bit as
    a breach (MAVProxy: "fence breach"). After the first 30 s (GPS detected): the same present mask, the same
    geofence bits (present, not enabled, healthy) in every sample, and no (enabled, health) state ArduCopter
    never sends, LOGGING aside."""
    rec, ours = _sys_status_states(recorded_events(name)), _sys_status_states(replay(name).events)
    assert rec and ours
    fence, log = M.MAV_SYS_STATUS_GEOFENCE, M.MAV_SYS_STATUS_LOGGING

    def fence_bits(states) -> set:
        return {(bool(p & fence), bool(e & fence), bool(h & fence)) for p, e, h in states}

    def show(states) -> str:
        return " ".join(f"{p:#x}/{e:#x}/{h:#x}" for p, e, h in sorted(states))

    rows = [("SYS_STATUS present", {f"{p:#x}" for p, _, _ in rec}, {f"{p:#x}" for p, _, _ in ours}, "NO"),
            ("SYS_STATUS geofence present/enabled/healthy", fence_bits(rec), fence_bits(ours), "NO")]
    for what, a, b, miss in rows:
        CONFORMANCE_TABLE.append((name, what, str(sorted(a)), str(sorted(b)), "yes" if a == b else miss))
    unseen = set(ours) - set(rec)
    unseen_but_logging = {(p, e & ~log, h) for p, e, h in ours} - {(p, e & ~log, h) for p, e, h in rec}
    CONFORMANCE_TABLE.append((name, "SYS_STATUS present/enabled/health states", show(rec), show(ours),
                              "yes" if not unseen else "NO" if unseen_but_logging else "exception"))
    assert {p for p, _, _ in rec} == {p for p, _, _ in ours}
    assert fence_bits(rec) == fence_bits(ours) == {(True, False, True)}
    assert not unseen_but_logging, f"states ArduCopter never sends: {show(unseen_but_logging)}"
    if unseen:
        assert ("sys_status", "logging") in EXCEPTIONS


def test_zz_print_conformance_table():
    """Prints the table collected by the tests above (run with -s); fails if a row is an unexplained NO."""
    if not CONFORMANCE_TABLE:
        pytest.skip("no conformance rows collected (run the whole module)")
    w = [max(len(r[i]) for r in CONFORMANCE_TABLE) for i in range(5)]
    hdr = ("session", "message/command", "ArduCopter", "sim_bridge", "match")
    w = [max(a, len(b)) for a, b in zip(w, hdr)]
    lines = [" | ".join(h.ljust(x) for h, x in zip(hdr, w))]
    lines.append("-|-".join("-" * x for x in w))
    for r in CONFORMANCE_TABLE:
        lines.append(" | ".join(c.ljust(x) for c, x in zip(r, w)))
    lines.append("")
    lines += [f"exception {k[0]}/{k[1]}: {v}" for k, v in EXCEPTIONS.items()]
    print("\n" + "\n".join(lines))
    print("replay wall time: " + ", ".join(f"{n} {t:.1f} s" for n, t in REPLAY_WALL_S.items()))
    assert not [r for r in CONFORMANCE_TABLE if r[4] == "NO"]
