"""Optional: ``ewr agent`` (the shipped CLI, a real subprocess) against PX4 SITL itself (v1.15.4, the SIH
quadrotor, airframe 10040), built outside the project (../shared/SITL.md). Skipped unless ``EWR_PX4_SITL`` (the
``build/px4_sitl_default/bin/px4`` binary) and ``EWR_PX4_ETC`` (its ``build/px4_sitl_default/etc``) are set:

    EWR_PX4_SITL=/path/build/px4_sitl_default/bin/px4 \\
    EWR_PX4_ETC=/path/build/px4_sitl_default/etc \\
    python -m pytest -q -n0 tests/sitl/test_px4_sitl.py

Each case starts its own PX4 instance (``-i N``, a fresh working directory: default parameters, speed factor 4,
stdin from /dev/null) on 127.0.0.1 and ends it with SIGINT; every wait is bounded. Before the agent starts, PX4's
ground-station link (UDP 18570+N) sets the case's parameters (PARAM_SET, INT32 byte-wise): EKF2's drag model fitted
to SIH (a wind estimate in WIND_COV: ``EKF2_DRAG_CTRL 1``, ``EKF2_MCOEF 1.0``, ``EKF2_BCOEF_X/Y 0``) and SIH's
battery drain. The agent talks to the onboard link (PX4 sends to 14540+N). After the agent exits, the same
ground-station link reads the vehicle itself: every case asserts it is on the ground, disarmed, and where the
flight log says it landed.
"""

from __future__ import annotations

import math
import os
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.paths import REPO
from tests.sitl.agent_process import _dist_m, _events, _finish, _wait_log

PX4 = os.environ.get("EWR_PX4_SITL", "")
ETC = os.environ.get("EWR_PX4_ETC", "")
_why = ("PX4 SITL not configured: set EWR_PX4_SITL=/path/to/build/px4_sitl_default/bin/px4 and "
        "EWR_PX4_ETC=/path/to/build/px4_sitl_default/etc (build: ../shared/SITL.md)")
if PX4 and not (os.path.isfile(PX4) and os.access(PX4, os.X_OK)):
    _why = f"EWR_PX4_SITL={PX4!r} is not an executable file"
elif ETC and not os.path.isdir(os.path.join(ETC, "init.d-posix")):
    _why = f"EWR_PX4_ETC={ETC!r} is not PX4's etc folder (no init.d-posix in it)"
CONFIGURED = (bool(PX4 and ETC) and os.path.isfile(PX4) and os.access(PX4, os.X_OK)
              and os.path.isdir(os.path.join(ETC, "init.d-posix")))
pytestmark = [pytest.mark.skipif(not CONFIGURED, reason=_why), pytest.mark.timeout(900)]

SPEED = 4
# EKF2's drag model fitted to SIH's quad (linear drag SIH_KDV 1 N/(m/s) on 1 kg): with PX4's defaults it reports a
# false 17-20 m/s headwind (../shared/data/px4-sitl/README.md); SIH's battery: 100 % per SIM_BAT_DRAIN s armed, down
# to SIM_BAT_MIN_PCT (defaults 60 s and 50 %: a pack half empty a minute after arming). MPC_XY_CRUISE stays at PX4's
# 5 m/s: the agent plans at the speed DO_CHANGE_SPEED makes it fly, the cruise parameter is only its fallback
BASE_PARAMS = {"EKF2_DRAG_CTRL": ("i", 1), "EKF2_MCOEF": ("f", 1.0), "EKF2_BCOEF_X": ("f", 0.0),
               "EKF2_BCOEF_Y": ("f", 0.0), "SIM_BAT_DRAIN": ("f", 1800.0), "SIM_BAT_MIN_PCT": ("f", 5.0)}


def _instance() -> int:
    """A PX4 instance number whose UDP ports (onboard 14580+N / 14540+N, GCS 18570+N, payload, gimbal, SIH display)
    are free on 127.0.0.1."""
    for n in range(3, 10):
        ok = True
        for port in (14580 + n, 14540 + n, 18570 + n, 14550 + n, 14280 + n, 13030 + n, 19450 + n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                ok = False
            finally:
                s.close()
        if ok:
            return n
    raise RuntimeError("no free PX4 instance ports")


def _param_value(kind: str, v: float) -> float:
    """PX4's PARAM_SET value: an INT32 travels as its four bytes in the float field."""
    return struct.unpack("<f", struct.pack("<i", int(v)))[0] if kind == "i" else float(v)


class Px4:
    """One PX4 SITL process (SIH) in ``folder``, instance ``n``; ``gcs`` is its ground-station link."""

    def __init__(self, folder: Path, params: dict):
        self.folder = folder
        self.n = _instance()
        self.sysid = self.n + 1                       # PX4's rcS: MAV_SYS_ID = instance + 1
        self.onboard_port = 14540 + self.n            # PX4's onboard link sends here
        work = folder / "px4"
        work.mkdir()
        env = dict(os.environ, PX4_SIM_SPEED_FACTOR=str(SPEED), PX4_SYS_AUTOSTART="10040",
                   PX4_SIM_MODEL="sihsim_quadx", PX4_SIMULATOR="sihsim", HEADLESS="1")
        self.out = open(folder / "px4.out", "w")
        self.p = subprocess.Popen([PX4, "-i", str(self.n), "-d", "-w", str(work), ETC], cwd=work, env=env,
                                  stdin=subprocess.DEVNULL, stdout=self.out, stderr=subprocess.STDOUT,
                                  start_new_session=True)
        self.gcs = self._link()
        t_end = time.monotonic() + 60
        while time.monotonic() < t_end:
            if self.p.poll() is not None:
                raise RuntimeError(f"PX4 exited {self.p.returncode}: {(folder / 'px4.out').read_text()[-2000:]}")
            self.gcs.mav.heartbeat_send(6, 8, 0, 0, 4)
            if self.gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5) is not None:
                break
        else:
            raise RuntimeError("no HEARTBEAT from PX4's GCS link in 60 s")
        for name, (kind, v) in {**BASE_PARAMS, **params}.items():
            self.set_param(name, kind, v)

    def set_param(self, name: str, kind: str, v: float) -> None:
        want = _param_value(kind, v)
        ptype = 6 if kind == "i" else 9
        for _ in range(10):
            self.gcs.mav.param_set_send(self.sysid, 1, name.encode(), want, ptype)
            t_end = time.monotonic() + 1.0
            while time.monotonic() < t_end:
                m = self.gcs.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.2)
                if m is not None and m.param_id == name and m.param_value == want:
                    return
        raise RuntimeError(f"PX4 did not confirm {name} = {v}")

    def close(self) -> None:
        self.gcs.close()
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGINT)
            try:
                self.p.wait(15)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(10)
        self.out.close()

    def _link(self):
        from pymavlink import mavutil

        return mavutil.mavlink_connection(f"udpout:127.0.0.1:{18570 + self.n}", source_system=245,
                                          source_component=190)

    def truth(self, timeout_s: float = 30.0, window_s: float = 2.0) -> dict:
        """The vehicle as it says itself on its GCS link (PX4 keeps its first partner's address, so the same socket):
        what the socket buffered since the last read is dropped first, then the latest armed bit, relative altitude,
        lat/lon and landed state over ``window_s``."""
        m = self.gcs                                  # pymavlink's UDP socket is non-blocking
        dropped = 0
        try:
            while dropped < 1_000_000:
                m.port.recv(65536)
                dropped += 1
        except BlockingIOError:
            pass
        t0 = time.monotonic()
        out: dict = {}
        t_hb = 0.0
        while time.monotonic() < t0 + timeout_s:
            if {"pos", "hb", "landed_state"} <= out.keys() and time.monotonic() - out["t_first"] > window_s:
                break
            if time.monotonic() - t_hb > 0.5:
                m.mav.heartbeat_send(6, 8, 0, 0, 4)
                t_hb = time.monotonic()
            x = m.recv_match(type=["GLOBAL_POSITION_INT", "HEARTBEAT", "EXTENDED_SYS_STATE"], blocking=True,
                             timeout=0.5)
            if x is None or x.get_srcSystem() != self.sysid:
                continue
            out.setdefault("t_first", time.monotonic())
            if x.get_type() == "HEARTBEAT" and x.get_srcComponent() == 1:
                out["hb"] = True
                out["armed"] = bool(x.base_mode & 128)
            elif x.get_type() == "GLOBAL_POSITION_INT":
                out["pos"] = True
                out.update(lat=x.lat / 1e7, lon=x.lon / 1e7, rel_alt_m=x.relative_alt / 1000.0)
            elif x.get_type() == "EXTENDED_SYS_STATE":
                out["landed_state"] = int(x.landed_state)
        assert {"pos", "hb"} <= out.keys(), out
        return out


def _agent(tmp_path: Path, px4: Px4, extra: str = "") -> tuple[subprocess.Popen, Path]:
    cfg = tmp_path / "agent.toml"
    cfg.write_text(f"[link]\nvehicle_sysid = {px4.sysid}\nheartbeat_timeout_s = 5.0\n"
                   f"[scenario]\nmax_sorties = 1\n{extra}")
    log = tmp_path / "flight.jsonl"
    env = dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(REPO))
    p = subprocess.Popen([sys.executable, "-m", "agent.cli.main", "agent", "--config", str(cfg), "--mavlink",
                          f"udpin:127.0.0.1:{px4.onboard_port}", "--flight-log", str(log), "--quiet"], cwd=REPO,
                         env=env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return p, log


def _assert_on_the_ground_where_logged(px4: Px4, ev: list[dict], code: int, at_node: bool = True) -> dict:
    """The vehicle (its own GCS link) on the ground (landed_state ON_GROUND), disarmed, within 10 m of the last
    position the log booked (its ``landed`` event, and the last sortie's ``at_ne_m`` in the mission frame);
    ``at_node``: on a mission node (within 15 m)."""
    truth = px4.truth()
    assert truth["armed"] is False, truth
    assert truth.get("landed_state") == 1, truth                # MAV_LANDED_STATE_ON_GROUND
    end = ev[-1]
    assert end["event"] == "end" and end["exit_code"] == code and end["left_unsafe"] is None, end
    landed = [r for r in ev if r["event"] == "landed"]
    if landed:
        assert _dist_m(landed[-1]["lat"], landed[-1]["lon"], truth["lat"], truth["lon"]) < 10.0, (landed[-1], truth)
    sortie = [r for r in ev if r["event"] == "sortie"]
    assert sortie, [r["event"] for r in ev][-20:]
    origin = next(r for r in ev if r["event"] == "mission_origin")
    if sortie[-1].get("at_ne_m") is not None:
        r = 6371000.0
        n = math.radians(truth["lat"] - origin["lat"]) * r
        e = math.radians(truth["lon"] - origin["lon"]) * r * math.cos(math.radians(origin["lat"]))
        assert math.dist((n, e), sortie[-1]["at_ne_m"]) < 10.0, (sortie[-1], n, e)
    if at_node:
        assert sortie[-1]["at_node"] is not None and sortie[-1]["at_node_dist_m"] < 15.0, sortie[-1:]
    return truth


@pytest.fixture
def px4(tmp_path, request):
    s = Px4(tmp_path, getattr(request, "param", {}))
    yield s
    s.close()


def test_px4_sitl_delivery_from_the_depot_and_back_at_the_speed_flown(tmp_path, px4):
    """A delivery at PX4's default MPC_XY_CRUISE (5 m/s), what it flies only uncommanded: planned at it, the
    2.6 km customer was refused at the lookahead (flown: need 130.4 Wh > 100). Planned at V_A within
    MPC_XY_VEL_MAX (12), sent with every DO_REPOSITION (PX4's Hold resets a DO_CHANGE_SPEED: flown, 4.75 m/s
    after DO_CHANGE_SPEED 12), it is certified; once a leg shows the tilt-limited quad making good less (flown:
    9.8 m/s), the decisions plan at that; delivered, landed at the depot, exit 0."""
    p, log = _agent(tmp_path, px4)
    code, err = _finish(p, 700)
    ev = _events(log)
    assert code == 0, (code, err[-3000:])
    names = {r["event"] for r in ev}
    assert {"takeoff_started", "land_hold", "landed", "autopilot_event"} <= names, names
    ws = next(r for r in ev if r["event"] == "wind_source")
    assert "WIND_COV" in ws["check"]["detail"], ws
    cs = next(r for r in ev if r["event"] == "cruise_speed")
    assert (cs["reported_m_s"], cs["planning_v_a_m_s"], cs["fallback_v_a_m_s"]) == (5.0, 12.0, 5.0), cs
    assert next(r for r in ev if r["event"] == "speed_set")["airspeed_m_s"] == 12.0
    flown = [r for r in ev if r["event"] == "airspeed_as_flown"]
    assert flown and 8.5 <= flown[0]["planning_v_a_m_s"] <= 11.0, flown[:3]
    dec = [r for r in ev if r["event"] == "decision"]
    assert dec[0]["airspeed_m_s"] == 12.0 and dec[-1]["airspeed_m_s"] < 11.0, (dec[0]["airspeed_m_s"],
                                                                               dec[-1]["airspeed_m_s"])
    sortie = next(r for r in ev if r["event"] == "sortie")
    assert sortie["delivered"] and sortie["outcome"] == "success", sortie
    _assert_on_the_ground_where_logged(px4, ev, 0)


def test_px4_sitl_sigterm_mid_leg_rtl_lands_at_the_depot_and_disarms(tmp_path, px4):
    p, log = _agent(tmp_path, px4)
    _wait_log(p, log, lambda ev: sum(r["event"] == "recheck" for r in ev) >= 20, 500, "a leg under way")
    p.send_signal(signal.SIGTERM)
    code, err = _finish(p, 700)
    ev = _events(log)
    assert code == 3, (code, err[-3000:])
    fs = next(r for r in ev if r["event"] == "failsafe")
    assert "SIGTERM" in fs["reason"] and fs["action"] == "rtl" and fs["rel_alt_m"] > 5.0, fs
    dest = next(r for r in ev if r["event"] == "rtl_destination")
    assert dest["set_home"] is True and dest["node"] == 0, dest          # PX4 accepted DO_SET_HOME in flight
    end = next(r for r in ev if r["event"] == "failsafe_end")
    assert end["outcome"] == "on_ground"
    truth = _assert_on_the_ground_where_logged(px4, ev, 3)
    origin = next(r for r in ev if r["event"] == "mission_origin")
    assert _dist_m(origin["lat"], origin["lon"], truth["lat"], truth["lon"]) < 15.0, (origin, truth)   # the depot


def test_px4_sitl_agent_killed_mid_leg_a_restarted_agent_takes_over_and_brings_it_home(tmp_path, px4):
    """SIGKILL mid-leg (no failsafe, no goodbye: PX4 1.15 finishes the reposition and holds there, armed, with only
    "Connection to mission computer lost"); a new ``ewr agent`` on the same port finds it armed in the air, never
    launches or refuses it, and brings it down where its log says. It runs as systemd would restart it: the same
    configuration and flight log, whose interrupted run (no ``end``) gives it the mission frame's origin."""
    p1, log1 = _agent(tmp_path, px4)
    _wait_log(p1, log1, lambda ev: sum(r["event"] == "recheck" for r in ev) >= 20, 500, "a leg under way")
    p1.kill()
    p1.communicate(timeout=30)
    time.sleep(2.0)
    assert px4.truth()["armed"] is True                          # PX4 does nothing about the silent companion
    n1 = len(_events(log1))
    p, log = _agent(tmp_path, px4)
    code, err = _finish(p, 700)
    first, ev = _events(log)[:n1], _events(log)[n1:]             # the restarted run's records
    names = [r["event"] for r in ev]
    assert code == 3, (code, err[-3000:])
    o1 = next(r for r in first if r["event"] == "mission_origin")
    o2 = next(r for r in ev if r["event"] == "mission_origin")
    assert o2["from"] == "interrupted run" and (o2["lat"], o2["lon"]) == (o1["lat"], o1["lon"]), (o1, o2)
    assert "airborne_at_start" in names and "takeover_plan" in names, names
    assert not {"takeoff_started", "takeoff_retry", "takeoff_not_started", "sortie_start"} & set(names), names
    _assert_on_the_ground_where_logged(px4, ev, 3)


def test_px4_sitl_a_ground_stations_rtl_mid_leg_is_a_takeover_never_fought(tmp_path, px4):
    """A ground station (PX4's GCS link) selects Return mid-leg (DO_SET_MODE 1, 4, 5): a mode the agent did not
    command, a pilot's takeover; the agent sends no flight command against it, PX4 flies home and lands, and the
    run ends with the vehicle on the ground and disarmed where the log says."""
    p, log = _agent(tmp_path, px4)
    _wait_log(p, log, lambda ev: sum(r["event"] == "recheck" for r in ev) >= 12, 500, "a leg under way")
    for _ in range(3):
        px4.gcs.mav.heartbeat_send(6, 8, 0, 0, 4)
        px4.gcs.mav.command_long_send(px4.sysid, 1, 176, 0, 1, 4, 5, 0, 0, 0, 0)
        time.sleep(0.3)
    code, err = _finish(p, 700)
    ev = _events(log)
    assert code == 3, (code, err[-3000:])                       # ended by the pilot's landing
    names = [r["event"] for r in ev]
    assert ev[-1]["pilot_takeovers"] >= 1 and "pilot_takeover" in names, ev[-1]
    assert "failsafe" not in names, names                       # the pilot's Return is never fought or replaced
    sortie = next(r for r in ev if r["event"] == "sortie")
    assert sortie["ended_by_pilot"] and not sortie["delivered"], sortie
    truth = _assert_on_the_ground_where_logged(px4, ev, 3)
    origin = next(r for r in ev if r["event"] == "mission_origin")
    assert _dist_m(origin["lat"], origin["lon"], truth["lat"], truth["lon"]) < 15.0, (origin, truth)   # PX4's home
