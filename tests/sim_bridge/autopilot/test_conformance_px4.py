"""sim_bridge's ``px4`` profile held to the recorded PX4 v1.15.4 SITL sessions (issue 22.1).

The tlogs in ``SHARED_DATA/px4-sitl/`` hold both directions of real sessions with PX4 v1.15.4 (SIH quadrotor,
speed factor 4, README there row by row). Each test takes the CLIENT side of a session (every decodable frame
whose source is not the autopilot 1/1: the companion 1/191 and, in companion-refusals, a GCS 255/190) and feeds
those exact bytes to the sans-I/O :class:`MavlinkVehicle` core running the ``px4`` profile (placed at the
recorded home, no wind: SIH has none), each frame when the simulator's clock reaches the frame's vehicle time
(the autopilot's ``time_boot_ms`` just before it, plus the tlog wall time since, x 3.85). In-process and
lock-step, so the machine's load changes nothing that is compared. It compares, with the recording:

- the COMMAND_ACK result of every command (COMMAND_LONG, COMMAND_INT, SET_MODE), in order;
- boot: system_status UNINIT until the estimator has a position, no GLOBAL_POSITION_INT before it;
- takeoffs: which NAV_TAKEOFFs climb (param7 AMSL, param5/6 0 read as lat/lon, NaN = here), the EVENT
  "Already higher than takeoff altitude", the self-started takeoff to 2.5 m of an ARM left in AUTO/TAKEOFF;
- DO_REPOSITION z as AMSL in GLOBAL_RELATIVE_ALT_INT (the copter descends) and GLOBAL_INT (it arrives);
- HOME_POSITION moving to the landing point; the EVENTs a companion acts on (arming, disarming and its reason,
  takeoff and landing detected); BATTERY_STATUS fields; the tilt-limited speed below the commanded 12 m/s;
  EXTENDED_SYS_STATE landed_state through a flight; STATUSTEXT only with a GCS heartbeat.

A difference is a failing test unless ``EXCEPTIONS`` lists it with its reason; ``CONFORMANCE_TABLE`` (printed by
the last test, ``-s``) is the row-by-row table.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

import agent.adapters.mavlink_events as ev
from sim_bridge.autopilot.vehicle import MAV_CMD_NAME, MavlinkVehicle
from sim_bridge.wind.series import WindSeries
from tests.paths import SHARED_DATA
from tests.sim_bridge.autopilot.test_mavlink_vehicle import sim_config

M = mavlink
TLOG_DIR = SHARED_DATA / "px4-sitl"
REC_SPEED = 3.85                  # PX4_SIM_SPEED_FACTOR 4, measured 3.8-3.9
STEP_S = 0.04                     # the physics step of the replay (25 Hz)
HOME = (45.46712, -73.75784, 32.34)      # SIH's default origin, ground SIH_LOC_H0 (m AMSL)
AUTOPILOT = (1, 1)

pytestmark = [pytest.mark.timeout(120),
              pytest.mark.skipif(not TLOG_DIR.is_dir(), reason=f"recorded PX4 sessions not found in {TLOG_DIR} "
                                 f"(set EWR_SHARED_DATA to the folder holding px4-sitl/)")]

SESSIONS = ("companion-connect-streams.tlog", "companion-takeoff-relative-vs-amsl.tlog",
            "companion-reposition-land.tlog", "companion-rtl.tlog", "companion-refusals.tlog")
# companion-drag-wind.tlog is left out: an emulated power cycle (a second PX4 process) sim_bridge has no model of

EXCEPTIONS: dict[str, str] = {
    "unmodelled streams": "PX4 streams ~35 messages on the onboard link (HIGHRES_IMU, ODOMETRY, ESTIMATOR_STATUS, "
                          "...); sim_bridge builds the ones a companion uses; SET_MESSAGE_INTERVAL of the others is "
                          "ACCEPTED (as PX4) and they are not sent",
    "parameters": "905 PX4 parameters; sim_bridge has the ones its physics and a companion use (PX4 names, INT32 "
                  "bytewise); MPC_XY_CRUISE at PX4's 5 m/s",
    "climb profile": "SIH climbs at 1.5 then 3 m/s (MPC_TKO_SPEED, MPC_Z_V_AUTO_UP); sim_bridge's airframe at its "
                     "own climb rate: the times differ, what climbs and where it stops do not",
}
CONFORMANCE_TABLE: list[tuple[str, str, str, str, str]] = []


@dataclasses.dataclass
class Frame:
    t_veh_s: float
    src: tuple[int, int]
    msg: object
    raw: bytes


@functools.lru_cache(maxsize=None)
def load_session(name: str) -> tuple[Frame, ...]:
    """Every decodable frame of one tlog with its vehicle time (EVENT decodes: agent.adapters.mavlink_events)."""
    conn = mavutil.mavlink_connection(str(TLOG_DIR / name), dialect="ardupilotmega")
    frames: list[Frame] = []
    anchor = None                              # (wall, vehicle time) of the latest autopilot time_boot_ms
    try:
        while True:
            m = conn.recv_match()
            if m is None:
                break
            if m.get_type() == "BAD_DATA" or m.get_type().startswith("UNKNOWN"):
                continue
            src = (m.get_srcSystem(), m.get_srcComponent())
            tb = getattr(m, "time_boot_ms", None)
            if src == AUTOPILOT and tb is not None and m.get_type() != "EVENT":
                anchor = (m._timestamp, tb / 1000.0)
            t = 0.0 if anchor is None else anchor[1] + (m._timestamp - anchor[0]) * REC_SPEED
            frames.append(Frame(t, src, m, bytes(m.get_msgbuf())))
    finally:
        conn.close()
    return tuple(frames)


def recorded_events(name: str) -> list:
    return [("C" if f.src != AUTOPILOT else "V", f.t_veh_s, f.msg) for f in load_session(name)]


def no_wind() -> WindSeries:
    t = np.array([1.6e9, 1.6e9 + 3 * 86400.0])
    return WindSeries("CONST", "no wind (SIH)", t, np.zeros(2), np.zeros(2), np.full(2, np.nan), np.zeros(2, bool))


def px4_core(**kw) -> MavlinkVehicle:
    cfg = sim_config()
    tp = dataclasses.replace(cfg.telemetry, origin_lat_deg=HOME[0], origin_lon_deg=HOME[1], origin_alt_msl_m=HOME[2])
    # SIH's landing (MPC_LAND_SPEED 0.7 m/s, reached by MPC_LAND_ALT2 5 m from 1.5 m/s at 10 m) on sim_bridge's airframe
    vp = dataclasses.replace(cfg.vehicle, land_speed_m_s=0.7, land_slow_alt_m=7.5)
    cfg = dataclasses.replace(cfg, telemetry=tp, vehicle=vp)
    kw.setdefault("seed", 3)
    return MavlinkVehicle(cfg, no_wind(), speedup=REC_SPEED, physics_hz=1.0 / STEP_S, profile="px4",
                          unix_clock=None, **kw)


@functools.lru_cache(maxsize=None)
def replay(name: str) -> list:
    """The client side of ``name`` fed to the px4 core in lock-step; [("C"|"V", t_veh, msg)] in order."""
    frames = load_session(name)
    core = px4_core()
    rx = M.MAVLink(None)
    rx.robust_parsing = True
    out: list = []

    def take(chunks):
        for b in chunks:
            for m in rx.parse_buffer(b) or []:
                out.append(("V", core.sim_time, m))

    for f in frames:
        if f.src == AUTOPILOT:
            continue
        while core.sim_time + STEP_S / 2 < f.t_veh_s:
            take(core.advance_sim(STEP_S, wall_t=core.sim_time / REC_SPEED))
        out.append(("C", core.sim_time, f.msg))
        take(core.receive(f.raw, core.sim_time / REC_SPEED))
    end = frames[-1].t_veh_s
    while core.sim_time < end:
        take(core.advance_sim(STEP_S, wall_t=core.sim_time / REC_SPEED))
    replay.cores[name] = core
    return out


replay.cores = {}


def _is_cmd(m) -> bool:
    return m.get_type() in ("COMMAND_LONG", "COMMAND_INT", "SET_MODE")


def _cmd_id(m) -> int:
    return M.MAV_CMD_DO_SET_MODE if m.get_type() == "SET_MODE" else m.command


def acks(events) -> list[tuple[object, int | None]]:
    """Each command with the result of the first COMMAND_ACK for it before the next command of the same id."""
    out: list = []
    pending: dict[int, list] = {}
    for kind, _, m in events:
        if kind == "C" and _is_cmd(m):
            row = [m, None]
            out.append(row)
            pending.setdefault(_cmd_id(m), []).append(row)
        elif kind == "V" and m.get_type() == "COMMAND_ACK" and pending.get(m.command):
            pending[m.command].pop(0)[1] = m.result
    return [tuple(r) for r in out]


def _label(m) -> str:
    if m.get_type() == "SET_MODE":
        return f"SET_MODE({m.custom_mode})"
    name = MAV_CMD_NAME.get(m.command, str(m.command))
    p = (m.param1, m.param2, m.param3)
    if m.command in (M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAV_CMD_REQUEST_MESSAGE):
        name += f"({int(p[0])}{', off' if p[1] == -1 else ''})"
    elif m.command == M.MAV_CMD_COMPONENT_ARM_DISARM:
        name += "(arm)" if p[0] == 1 else "(disarm)"
    elif m.command == M.MAV_CMD_DO_SET_MODE:
        name += f"({int(p[1])}, {int(p[2])})"
    elif m.command == M.MAV_CMD_DO_REPOSITION:
        name += f" flags {int(p[1])}" + (f" frame {m.frame}" if m.get_type() == "COMMAND_INT" else " LONG")
    return name


def _rname(r) -> str:
    return "no answer" if r is None else M.enums["MAV_RESULT"][r].name.replace("MAV_RESULT_", "")


def _series(events, mtype: str, field):
    return [(t, field(m)) for k, t, m in events if k == "V" and m.get_type() == mtype]


def _cmd_times(events, command: int) -> list[tuple[float, object]]:
    return [(t, m) for k, t, m in events if k == "C" and _is_cmd(m) and _cmd_id(m) == command]


def _max_rel_alt(events, t0: float, t1: float) -> float:
    v = [a for t, a in _series(events, "GLOBAL_POSITION_INT", lambda m: m.relative_alt / 1000.0) if t0 <= t < t1]
    return max(v) if v else math.nan


def _row(session, what, rec, ours, ok) -> None:
    CONFORMANCE_TABLE.append((session, what, str(rec), str(ours), "yes" if ok else "NO"))


# ---------------------------------------------------------------- tests
@pytest.mark.parametrize("name", SESSIONS)
def test_command_results_match_px4(name):
    rec, ours = acks(recorded_events(name)), acks(replay(name))
    assert [_label(r) for r, _ in rec] == [_label(r) for r, _ in ours]
    bad = []
    for (req, a), (_, b) in zip(rec, ours):
        _row(name, _label(req), _rname(a), _rname(b), a == b)
        if a != b:
            bad.append(f"{_label(req)}: PX4 {_rname(a)}, sim_bridge {_rname(b)}")
    assert not bad, "\n".join(bad)


def test_boot_uninit_until_a_position_like_px4():
    name = "companion-connect-streams.tlog"
    for label, e in (("PX4", recorded_events(name)), ("sim_bridge", replay(name))):
        hb = _series(e, "HEARTBEAT", lambda m: m.system_status)
        pos = _series(e, "GLOBAL_POSITION_INT", lambda m: m.lat)
        t_standby = next(t for t, s in hb if s == M.MAV_STATE_STANDBY)
        assert hb[0][1] == M.MAV_STATE_UNINIT and all(s == M.MAV_STATE_UNINIT for t, s in hb if t < 30.0), label
        assert pos and pos[0][0] > 30.0, f"{label}: a position at {pos[0][0]:.1f} s"
        assert 33.0 <= t_standby <= 38.5, f"{label}: STANDBY at {t_standby:.1f} s"
        home = _series(e, "HOME_POSITION", lambda m: m.q[0])
        assert home and home[0][0] < 5.0 and home[0][1] == 1.0, label      # from 2.2 s, q [1, 0, 0, 0]
    _row(name, "boot", "UNINIT, position from 34.6 s, STANDBY 35-37 s", "same", True)


def _takeoffs(events) -> list[tuple[str, bool, bool]]:
    """Per NAV_TAKEOFF: (its form, climbed above 5 m within 22 s and before the next ARM, EVENT already-higher
    within 2 s)."""
    out = []
    tk = _cmd_times(events, M.MAV_CMD_NAV_TAKEOFF)
    arms = [t for t, m in _cmd_times(events, M.MAV_CMD_COMPONENT_ARM_DISARM) if m.param1 == 1]
    evs = _series(events, "EVENT", lambda m: m.id)
    for t, m in tk:
        form = f"p5/6 {m.param5:g}, p7 {m.param7:.1f}"
        t_next = min([a for a in arms if a > t + 0.5] + [t + 22.0])
        climbed = _max_rel_alt(events, t, t_next) > 5.0
        higher = any(t <= te <= t + 2.0 and i == ev.EV_TAKEOFF_ALREADY_HIGHER for te, i in evs)
        out.append((form, climbed, higher))
    return out


def test_takeoff_frames_like_px4():
    """param7 AMSL; 0, 0 in param5/6 never starts; NaN = here; 'Already higher' for a relative 30."""
    name = "companion-takeoff-relative-vs-amsl.tlog"
    rec, ours = _takeoffs(recorded_events(name)), _takeoffs(replay(name))
    assert len(rec) == len(ours) == 5
    for (f, c1, h1), (_, c2, h2) in zip(rec, ours):
        _row(name, f"NAV_TAKEOFF {f}: climbs / already higher", f"{c1} / {h1}", f"{c2} / {h2}", (c1, h1) == (c2, h2))
    assert [(c, h) for _, c, h in rec] == [(c, h) for _, c, h in ours]
    assert [c for _, c, _ in rec] == [False, True, False, True, False]


def test_arm_left_in_takeoff_mode_takes_off_to_2_5_m_like_px4():
    name = "companion-takeoff-relative-vs-amsl.tlog"
    for label, e in (("PX4", recorded_events(name)), ("sim_bridge", replay(name))):
        t_arm = _cmd_times(e, M.MAV_CMD_COMPONENT_ARM_DISARM)[-1][0]          # the plain ARM, no takeoff after it
        top = _max_rel_alt(e, t_arm, t_arm + 18.0)
        assert 1.8 <= top <= 3.5, f"{label}: {top:.2f} m"
        evs = [i for t, i in _series(e, "EVENT", lambda m: m.id) if t_arm - 0.5 <= t <= t_arm + 1.0]
        assert ev.EV_DEFAULT_TAKEOFF_ALT in evs, label
    _row(name, "ARM in AUTO/TAKEOFF", "takes off to 2.5 m", "takes off to 2.5 m", True)


def test_reposition_z_is_amsl_in_any_frame_like_px4():
    name = "companion-reposition-land.tlog"
    res = {}
    for label, e in (("PX4", recorded_events(name)), ("sim_bridge", replay(name))):
        rp = _cmd_times(e, M.MAV_CMD_DO_REPOSITION)
        (t_rel, m_rel), (t_amsl, m_amsl) = rp[0], rp[1]
        assert (m_rel.frame, m_amsl.frame) == (M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_FRAME_GLOBAL_INT)
        alt = _series(e, "GLOBAL_POSITION_INT", lambda m: m.relative_alt / 1000.0)
        a0 = [a for t, a in alt if t <= t_rel][-1]
        a1 = [a for t, a in alt if t <= t_amsl][-1]
        tgt = [m for t, m in [(t, m) for k, t, m in e if k == "V" and m.get_type() == "POSITION_TARGET_GLOBAL_INT"]
               if t_rel + 1 < t < t_amsl]
        descended = a0 - a1
        # the relative 30 became 30 m AMSL: the target is below the ground and the copter sinks
        assert descended > 3.0, f"{label}: {a0:.1f} -> {a1:.1f} m"
        assert tgt and all(m.coordinate_frame == M.MAV_FRAME_GLOBAL_INT and m.alt < 31.0 for m in tgt), label
        lat_t = m_amsl.x * 1e-7
        pos = [(t, m) for k, t, m in e if k == "V" and m.get_type() == "GLOBAL_POSITION_INT" and t > t_amsl]
        arrived = [t for t, m in pos if abs(m.lat * 1e-7 - lat_t) * 111_150 < 3.0 and m.relative_alt > 27_000]
        assert arrived, f"{label}: the GLOBAL_INT reposition never arrived"
        res[label] = (descended, arrived[0] - t_amsl)
    _row(name, "DO_REPOSITION GLOBAL_RELATIVE_ALT_INT z 30", f"descends {res['PX4'][0]:.1f} m",
         f"descends {res['sim_bridge'][0]:.1f} m", True)
    _row(name, "DO_REPOSITION GLOBAL_INT z home+30", f"arrives after {res['PX4'][1]:.0f} s",
         f"arrives after {res['sim_bridge'][1]:.0f} s", True)


def test_speed_tilt_limited_below_the_commanded_12_m_s_like_px4():
    name = "companion-reposition-land.tlog"
    got = {}
    for label, e in (("PX4", recorded_events(name)), ("sim_bridge", replay(name))):
        t_amsl = _cmd_times(e, M.MAV_CMD_DO_REPOSITION)[1][0]
        gs = [math.hypot(m.vx, m.vy) / 100.0 for k, t, m in e
              if k == "V" and m.get_type() == "GLOBAL_POSITION_INT" and t_amsl < t < t_amsl + 40]
        cmd = [m.vx for k, t, m in e if k == "V" and m.get_type() == "POSITION_TARGET_GLOBAL_INT"
               and t_amsl < t < t_amsl + 40]
        got[label] = (max(gs), max(cmd))
        assert 9.0 <= max(gs) <= 10.6 and max(cmd) == pytest.approx(12.0, abs=0.05), f"{label}: {got[label]}"
    _row(name, "DO_CHANGE_SPEED 12: flown / commanded", "%.1f / %.1f" % got["PX4"], "%.1f / %.1f" % got["sim_bridge"],
         True)


def _home_moves(events) -> float:
    """Distance (m) between the HOME_POSITION before the first arming and the last one (after the landing)."""
    t_arm = _cmd_times(events, M.MAV_CMD_COMPONENT_ARM_DISARM)[0][0]
    hp = [(t, m) for k, t, m in events if k == "V" and m.get_type() == "HOME_POSITION"]
    a = [m for t, m in hp if t < t_arm][-1]
    b = hp[-1][1]
    return math.hypot((b.latitude - a.latitude) * 1e-7 * 111_150,
                      (b.longitude - a.longitude) * 1e-7 * 111_150 * math.cos(math.radians(HOME[0])))


def test_home_moves_to_the_landing_point_like_px4():
    name = "companion-reposition-land.tlog"       # lands about 390 m north of where it took off
    a, b = _home_moves(recorded_events(name)), _home_moves(replay(name))
    _row(name, "HOME_POSITION after landing away", f"moved {a:.0f} m", f"moved {b:.0f} m", abs(a - b) < 60.0)
    assert a > 200.0 and abs(a - b) < 60.0
    name = "companion-rtl.tlog"                   # RTL lands at home: home stays (within GPS noise)
    a, b = _home_moves(recorded_events(name)), _home_moves(replay(name))
    _row(name, "HOME_POSITION after RTL", f"moved {a:.1f} m", f"moved {b:.1f} m", a < 5.0 and b < 5.0)
    assert a < 5.0 and b < 5.0


_FLIGHT_EVENTS = (ev.EV_ARMED_BY, ev.EV_DISARMED_BY, ev.EV_TAKEOFF_DETECTED, ev.EV_LANDING_DETECTED,
                  ev.EV_TAKEOFF_ALREADY_HIGHER, ev.EV_ARM_DENIED, ev.EV_DISARM_DENIED, ev.EV_DEFAULT_TAKEOFF_ALT)


def _flight_events(events) -> list[str]:
    out = []
    for k, t, m in events:
        if k == "V" and m.get_type() == "EVENT" and m.id in _FLIGHT_EVENTS:
            out.append(ev.describe(m.id, m.arguments)[1])
    return out


@pytest.mark.parametrize("name", ["companion-takeoff-relative-vs-amsl.tlog", "companion-reposition-land.tlog",
                                  "companion-rtl.tlog", "companion-refusals.tlog"])
def test_events_a_companion_acts_on_like_px4(name):
    a, b = _flight_events(recorded_events(name)), _flight_events(replay(name))
    _row(name, "EVENT sequence", " | ".join(a), " | ".join(b), a == b)
    assert a == b


def test_battery_fields_as_px4_fills_them():
    name = "companion-rtl.tlog"
    for label, e in (("PX4", recorded_events(name)), ("sim_bridge", replay(name))):
        bs = [m for k, t, m in e if k == "V" and m.get_type() == "BATTERY_STATUS"]
        assert bs, label
        for m in bs:
            assert (m.current_battery, m.current_consumed, m.energy_consumed, m.charge_state) == (-100, 0, -1, 1), label
            assert m.voltages[1] == 65535 and 0 <= m.battery_remaining <= 100
    _row(name, "BATTERY_STATUS current / consumed / energy / charge_state", "-100 / 0 / -1 / 1", "-100 / 0 / -1 / 1",
         True)


def _landed_states(events, t0: float) -> list[int]:
    return [k for k, _ in itertools.groupby(s for t, s in _series(events, "EXTENDED_SYS_STATE",
                                                                     lambda m: m.landed_state) if t >= t0)]


@pytest.mark.parametrize("name", ["companion-rtl.tlog", "companion-reposition-land.tlog"])
def test_landed_state_through_a_flight_like_px4(name):
    rec, ours = recorded_events(name), replay(name)
    a = _landed_states(rec, _cmd_times(rec, M.MAV_CMD_COMPONENT_ARM_DISARM)[0][0])
    b = _landed_states(ours, _cmd_times(ours, M.MAV_CMD_COMPONENT_ARM_DISARM)[0][0])
    names = lambda xs: " ".join(M.enums["MAV_LANDED_STATE"][x].name.replace("MAV_LANDED_STATE_", "") for x in xs)  # noqa: E731
    _row(name, "landed_state", names(a), names(b), a == b)
    assert a == b == [1, 3, 2, 4, 1]


def test_statustext_only_with_a_gcs_heartbeat_like_px4():
    name = "companion-refusals.tlog"
    for label, e in (("PX4", recorded_events(name)), ("sim_bridge", replay(name))):
        t_gcs = next(t for k, t, m in e if k == "C" and m.get_type() == "HEARTBEAT" and m.type == M.MAV_TYPE_GCS)
        st = [(t, m.text) for k, t, m in e if k == "V" and m.get_type() == "STATUSTEXT"]
        assert st and all(t >= t_gcs for t, _ in st), label
        assert any(x == "Already higher than takeoff altitude\t" for _, x in st), label
    for name in ("companion-rtl.tlog", "companion-reposition-land.tlog"):
        for label, e in (("PX4", recorded_events(name)), ("sim_bridge", replay(name))):
            assert not [m for k, t, m in e if k == "V" and m.get_type() == "STATUSTEXT"], f"{label} {name}"
    _row(name, "STATUSTEXT", "only after a GCS heartbeat, TAB-terminated", "same", True)


def test_zz_print_conformance_table():
    if not CONFORMANCE_TABLE:
        pytest.skip("no conformance rows collected (run the whole module)")
    hdr = ("session", "what", "PX4 v1.15.4", "sim_bridge", "match")
    w = [max(len(r[i]) for r in CONFORMANCE_TABLE + [hdr]) for i in range(5)]
    lines = [" | ".join(h.ljust(x) for h, x in zip(hdr, w)), "-|-".join("-" * x for x in w)]
    lines += [" | ".join(c.ljust(x) for c, x in zip(r, w)) for r in CONFORMANCE_TABLE]
    lines += [f"exception {k}: {v}" for k, v in EXCEPTIONS.items()]
    print("\n" + "\n".join(lines))
    assert not [r for r in CONFORMANCE_TABLE if r[4] == "NO"]
