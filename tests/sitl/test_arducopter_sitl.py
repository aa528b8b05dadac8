"""Optional: ``ewr agent`` (the shipped CLI, a real subprocess) against ArduCopter SITL itself, built outside the
project (../shared/SITL.md). Skipped unless ``EWR_ARDUCOPTER_SITL`` (the ``arducopter`` binary) and
``EWR_ARDUCOPTER_DEFAULTS`` (its ``Tools/autotest/default_params/copter.parm``) are set:

    EWR_ARDUCOPTER_SITL=/path/build/sitl/bin/arducopter \\
    EWR_ARDUCOPTER_DEFAULTS=/path/Tools/autotest/default_params/copter.parm \\
    python -m pytest -q -n0 tests/sitl

Each case starts its own SITL instance (``--model + --speedup 5 -w``, a fresh parameter set plus an
``extra.parm``: the pack, EKF3's drag model for a wind estimate, the case's wind) in a scratch folder, on
127.0.0.1 only, and ends it; every wait is bounded. After the agent exits, a second MAVLink link to the SITL
(its SERIAL1, TCP 5762+10N) reads the vehicle itself: every case asserts it is on the ground, disarmed, and
where the flight log says it landed.
"""

from __future__ import annotations

import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.paths import REPO
from tests.sitl.agent_process import _dist_m, _events, _finish, _wait_log

SITL = os.environ.get("EWR_ARDUCOPTER_SITL", "")
DEFAULTS = os.environ.get("EWR_ARDUCOPTER_DEFAULTS", "")
MAVPROXY = shutil.which("mavproxy.py")
_why = ("ArduCopter SITL not configured: set EWR_ARDUCOPTER_SITL=/path/to/arducopter and "
        "EWR_ARDUCOPTER_DEFAULTS=/path/to/copter.parm (build: ../shared/SITL.md)")
if SITL and not (os.path.isfile(SITL) and os.access(SITL, os.X_OK)):
    _why = f"EWR_ARDUCOPTER_SITL={SITL!r} is not an executable file"
elif DEFAULTS and not os.path.isfile(DEFAULTS):
    _why = f"EWR_ARDUCOPTER_DEFAULTS={DEFAULTS!r} is not a file"
CONFIGURED = bool(SITL and DEFAULTS) and os.path.isfile(SITL) and os.access(SITL, os.X_OK) and os.path.isfile(DEFAULTS)
pytestmark = [pytest.mark.skipif(not CONFIGURED, reason=_why), pytest.mark.timeout(900)]

SPEEDUP = 5
# the pack (ArduPilot SITL's 3S BATT_CAPACITY 10000 is 111 Wh, over configs/uav.toml's E_max: 9000 is 100 Wh),
# EKF3's drag model as in the recorded wind runs (ArduCopter estimates no wind without it: the preflight refuses)
BASE_PARAMS = {"BATT_CAPACITY": 9000, "EK3_DRAG_BCOEF_X": 17.209, "EK3_DRAG_BCOEF_Y": 17.209, "EK3_DRAG_MCOEF": 0.209}
DEPOT = (-35.363261, 149.165230, 584.0)   # ArduPilot SITL's default start (CMAC): the scenario's depot
AGENT_TOML = """[link]
heartbeat_timeout_s = 5.0
[scenario]
max_sorties = 1
"""


def _free_port(kind=socket.SOCK_DGRAM) -> int:
    s = socket.socket(socket.AF_INET, kind)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _instance() -> int:
    """A SITL instance number whose TCP ports (5760+10N, 5762+10N) are free on 127.0.0.1."""
    for n in range(20, 60):
        ok = True
        for port in (5760 + 10 * n, 5762 + 10 * n):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                ok = False
            finally:
                s.close()
        if ok:
            return n
    raise RuntimeError("no free SITL instance ports")


class Sitl:
    """One ArduCopter SITL process in ``folder`` (binary and parameter files copied there)."""

    def __init__(self, folder: Path, params: dict, home: tuple[float, float] | None = None):
        self.folder = folder
        self.n = _instance()
        self.port, self.port2 = 5760 + 10 * self.n, 5762 + 10 * self.n
        shutil.copy(DEFAULTS, folder / "copter.parm")
        (folder / "extra.parm").write_text("".join(f"{k} {v}\n" for k, v in {**BASE_PARAMS, **params}.items()))
        self.out = open(folder / "sitl.out", "w")
        self.p = subprocess.Popen([SITL, "--model", "+", "--speedup", str(SPEEDUP), "--defaults",
                                   "copter.parm,extra.parm", "-I", str(self.n), "-w",
                                   *(["--home", f"{home[0]:.8f},{home[1]:.8f},{DEPOT[2]},0"] if home else [])],
                                  cwd=folder,
                                  stdin=subprocess.DEVNULL, stdout=self.out, stderr=subprocess.STDOUT)
        t_end = time.monotonic() + 60
        while time.monotonic() < t_end:               # it listens on 5760+10N once started (and waits there)
            if self.p.poll() is not None:
                raise RuntimeError(f"SITL exited {self.p.returncode}: {(folder / 'sitl.out').read_text()[-2000:]}")
            if "Waiting for connection" in (folder / "sitl.out").read_text() or _listening(self.port):
                return
            time.sleep(0.2)
        raise RuntimeError("SITL did not open its TCP port in 60 s")

    def close(self) -> None:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
            try:
                self.p.wait(10)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(10)
        self.out.close()

    def truth(self, timeout_s: float = 30.0) -> dict:
        """The vehicle as it says itself, on its second link: armed, relative altitude, lat/lon, landed state."""
        from pymavlink import mavutil

        m = mavutil.mavlink_connection(f"tcp:127.0.0.1:{self.port2}", source_system=245, source_component=190)
        try:
            t_end = time.monotonic() + timeout_s
            hb = m.recv_match(type="HEARTBEAT", blocking=True, timeout=timeout_s)
            assert hb is not None, "no HEARTBEAT on the SITL's second link"
            for msg_id in (33, 245):
                m.mav.command_long_send(1, 1, 511, 0, msg_id, 200000, 0, 0, 0, 0, 0)
            out = {}
            while time.monotonic() < t_end and not {"pos", "hb"} <= out.keys():
                x = m.recv_match(type=["GLOBAL_POSITION_INT", "HEARTBEAT", "EXTENDED_SYS_STATE"], blocking=True,
                                 timeout=1.0)
                if x is None:
                    continue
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
        finally:
            m.close()


def _listening(port: int) -> bool:
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.settimeout(0.2)
    try:
        return s.connect_ex(("127.0.0.1", port)) == 0
    finally:
        s.close()


def _agent(tmp_path: Path, mavlink: str, toml: str = AGENT_TOML) -> tuple[subprocess.Popen, Path]:
    cfg = tmp_path / "agent.toml"
    cfg.write_text(toml)
    log = tmp_path / "flight.jsonl"
    env = dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(REPO))
    p = subprocess.Popen([sys.executable, "-m", "agent.cli.main", "agent", "--config", str(cfg), "--mavlink", mavlink,
                          "--flight-log", str(log), "--quiet"], cwd=REPO, env=env, stdin=subprocess.DEVNULL,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return p, log


def _assert_on_the_ground_where_logged(sitl: Sitl, ev: list[dict], code: int, at_node: bool = True) -> dict:
    """The vehicle (its own second link) on the ground, disarmed, within 10 m of the last position the log
    booked (its ``landed`` event, and the last sortie's ``at_ne_m`` in the mission frame); ``at_node``: on a
    mission node (within 15 m)."""
    truth = sitl.truth()
    assert truth["armed"] is False, truth
    assert truth["rel_alt_m"] < 1.5, truth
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
def sitl(tmp_path, request):
    params = dict(getattr(request, "param", {}))
    home = params.pop("home", None)
    s = Sitl(tmp_path, params, home)
    yield s
    s.close()


def _truck_stop_near_the_depot() -> tuple[int, tuple[float, float]]:
    """The scenario's truck stop nearest the depot and its latitude/longitude in the frame centred on DEPOT
    (the agent's own tangent plane)."""
    from agent.adapters.toml_config import load_model_params
    from agent.config import AgentConfig
    from agent.runtime.agent import Agent, _radii_m

    a = Agent(AgentConfig(flight_log=os.devnull), load_model_params(), "udpout:127.0.0.1:1")
    stops = [int(k) for k in a.graph.targets if int(k) != int(a.scenario.depot)]
    stop = min(stops, key=lambda k: math.hypot(*a.graph.ne_m[k]))
    n, e = (float(x) for x in a.graph.ne_m[stop])
    r_n, r_e = _radii_m(DEPOT[0])
    a.log.close()
    return stop, (DEPOT[0] + math.degrees(n / r_n), DEPOT[1] + math.degrees(e / r_e))


STOP, STOP_LATLON = _truck_stop_near_the_depot() if CONFIGURED else (None, None)


@pytest.mark.parametrize("sitl", [{"SIM_WIND_SPD": 3, "SIM_WIND_DIR": 270, "SIM_WIND_TURB": 0}], indirect=True)
def test_sitl_delivery_from_the_depot_and_back(tmp_path, sitl):
    p, log = _agent(tmp_path, f"tcp:127.0.0.1:{sitl.port}")
    code, err = _finish(p, 600)
    ev = _events(log)
    assert code == 0, (code, err[-3000:])
    sortie = next(r for r in ev if r["event"] == "sortie")
    assert sortie["delivered"] and sortie["outcome"] == "success", sortie
    _assert_on_the_ground_where_logged(sitl, ev, 0)


@pytest.mark.parametrize("sitl", [{"SIM_WIND_SPD": 12, "SIM_WIND_DIR": 90, "SIM_WIND_TURB": 0}], indirect=True)
def test_sitl_high_wind_is_refused_and_ends_disarmed_on_the_ground(tmp_path, sitl):
    p, log = _agent(tmp_path, f"tcp:127.0.0.1:{sitl.port}")
    code, err = _finish(p, 600)
    ev = _events(log)
    assert code == 5, (code, err[-3000:])                       # refused everything, on the ground, disarmed
    assert not any(r.get("delivered") for r in ev if r["event"] == "sortie")
    _assert_on_the_ground_where_logged(sitl, ev, 5)


@pytest.mark.parametrize("sitl", [{"SIM_WIND_SPD": 3, "SIM_WIND_DIR": 270, "SIM_WIND_TURB": 0}], indirect=True)
def test_sitl_sigterm_mid_leg_rtl_lands_at_the_depot_and_disarms(tmp_path, sitl):
    p, log = _agent(tmp_path, f"tcp:127.0.0.1:{sitl.port}")
    _wait_log(p, log, lambda ev: sum(r["event"] == "recheck" for r in ev) >= 12, 400, "a leg under way")
    p.send_signal(signal.SIGTERM)
    code, err = _finish(p, 600)
    ev = _events(log)
    assert code == 3, (code, err[-3000:])
    fs = next(r for r in ev if r["event"] == "failsafe")
    assert "SIGTERM" in fs["reason"] and fs["action"] == "rtl" and fs["rel_alt_m"] > 5.0, fs
    dest = next(r for r in ev if r["event"] == "rtl_destination")
    assert dest["set_home"] is True, dest                       # ArduCopter accepted DO_SET_HOME in flight
    end = next(r for r in ev if r["event"] == "failsafe_end")
    assert end["outcome"] == "on_ground"
    truth = _assert_on_the_ground_where_logged(sitl, ev, 3)
    origin = next(r for r in ev if r["event"] == "mission_origin")
    assert _dist_m(origin["lat"], origin["lon"], truth["lat"], truth["lon"]) < 15.0, (origin, truth)   # the depot


@pytest.mark.skipif(MAVPROXY is None, reason="MAVProxy not installed (pip install MAVProxy: the [test] extra)")
@pytest.mark.parametrize("sitl", [{"SIM_WIND_SPD": 3, "SIM_WIND_DIR": 270, "SIM_WIND_TURB": 0}], indirect=True)
def test_sitl_behind_mavproxy_a_pilots_loiter_and_hand_back(tmp_path, sitl):
    """SITL <- MAVProxy -> the agent and a ground station (each on its own UDP output). The ground station
    selects LOITER for 15 s wall (75 s of vehicle time), then GUIDED: the agent never fights the pilot,
    resumes, and the run ends with the vehicle on the ground and disarmed where the log says."""
    from pymavlink import mavutil

    a_port, g_port = _free_port(), _free_port()
    router_out = open(tmp_path / "mavproxy.out", "w")
    router = subprocess.Popen([sys.executable, MAVPROXY, f"--master=tcp:127.0.0.1:{sitl.port}",
                               f"--out=udpin:127.0.0.1:{a_port}", f"--out=udpin:127.0.0.1:{g_port}", "--daemon",
                               "--non-interactive", f"--state-basedir={tmp_path}", f"--logfile={tmp_path / 'mav.tlog'}",
                               "--default-modules=link,mode,cmdlong"], cwd=tmp_path, stdin=subprocess.DEVNULL,
                              stdout=router_out, stderr=subprocess.STDOUT)
    gcs = None
    try:
        time.sleep(3.0)
        gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{g_port}", source_system=255, source_component=190)
        gcs.mav.heartbeat_send(6, 8, 0, 0, 4)
        p, log = _agent(tmp_path, f"udpout:127.0.0.1:{a_port}")
        t_hb = time.monotonic()

        def beat(ev):
            nonlocal t_hb
            if time.monotonic() - t_hb > 1.0:
                gcs.mav.heartbeat_send(6, 8, 0, 0, 4)
                t_hb = time.monotonic()
            return sum(r["event"] == "recheck" for r in ev) >= 2
        _wait_log(p, log, beat, 400, "a leg under way")
        gcs.mav.command_long_send(1, 1, 176, 0, 1, 5, 0, 0, 0, 0, 0)       # DO_SET_MODE LOITER
        t_end = time.monotonic() + 15.0
        while time.monotonic() < t_end:           # the pilot's sticks centred (SITL's own RC has throttle low:
            gcs.mav.heartbeat_send(6, 8, 0, 0, 4)  # LOITER would descend and land)
            gcs.mav.rc_channels_override_send(1, 1, 1500, 1500, 1500, 1500, 0, 0, 0, 0)
            time.sleep(0.5)
        gcs.mav.command_long_send(1, 1, 176, 0, 1, 4, 0, 0, 0, 0, 0)       # GUIDED: hand back
        for _ in range(3):
            gcs.mav.rc_channels_override_send(1, 1, 0, 0, 0, 0, 0, 0, 0, 0)   # sticks released
            time.sleep(0.2)
        code, err = _finish(p, 600)
    finally:
        if gcs is not None:
            gcs.close()
        router.send_signal(signal.SIGTERM)
        try:
            router.wait(10)
        except subprocess.TimeoutExpired:
            router.kill()
            router.wait(10)
        router_out.close()
    ev = _events(log)
    # the hand-back re-plans from where the vehicle is to a certified target: on to the customer (0), or back
    # without a delivery (3: ended by a pilot; flown 2026-12-25: back to the depot, 0.31 m), or the failsafe (3)
    assert code in (0, 3), (code, err[-3000:])
    assert ev[-1]["pilot_takeovers"] >= 1, ev[-1]
    assert "pilot_handback" in [r["event"] for r in ev]
    assert not any(r["event"] == "no_headway" for r in ev)      # the pilot's hold is not a headway fault
    _assert_on_the_ground_where_logged(sitl, ev, code)


@pytest.mark.parametrize("sitl", [{"SIM_WIND_SPD": 3, "SIM_WIND_DIR": 270, "SIM_WIND_TURB": 0}], indirect=True)
def test_sitl_agent_killed_mid_leg_a_restarted_agent_takes_over_and_brings_it_home(tmp_path, sitl):
    """SIGKILL mid-leg (no failsafe, no goodbye: ArduCopter flies on in GUIDED); a new ``ewr agent`` on the same
    port finds it armed in the air, never launches or refuses it, and brings it down where its log says. It runs
    as systemd would restart it: the same configuration and flight log, whose interrupted run (no ``end``) gives
    it the mission frame's origin."""
    p1, log1 = _agent(tmp_path, f"tcp:127.0.0.1:{sitl.port}")
    _wait_log(p1, log1, lambda ev: sum(r["event"] == "recheck" for r in ev) >= 12, 400, "a leg under way")
    p1.kill()
    p1.communicate(timeout=30)
    time.sleep(2.0)
    n1 = len(_events(log1))
    p, log = _agent(tmp_path, f"tcp:127.0.0.1:{sitl.port}")
    code, err = _finish(p, 600)
    first, ev = _events(log)[:n1], _events(log)[n1:]             # the restarted run's records
    names = [r["event"] for r in ev]
    assert code == 3, (code, err[-3000:])
    o1 = next(r for r in first if r["event"] == "mission_origin")
    o2 = next(r for r in ev if r["event"] == "mission_origin")
    assert o2["from"] == "interrupted run" and (o2["lat"], o2["lon"]) == (o1["lat"], o1["lon"]), (o1, o2)
    assert "airborne_at_start" in names and "takeover_plan" in names, names
    assert not {"takeoff_started", "takeoff_retry", "takeoff_not_started", "sortie_start"} & set(names), names
    _assert_on_the_ground_where_logged(sitl, ev, 3)


@pytest.mark.parametrize("sitl", [{"SIM_WIND_SPD": 3, "SIM_WIND_DIR": 270, "SIM_WIND_TURB": 0, "home": STOP_LATLON}],
                         indirect=True)
def test_sitl_launch_from_a_truck_stop_in_the_depots_frame(tmp_path, sitl):
    """The vehicle starts at the truck stop nearest the depot (SITL's --home there: its HOME_POSITION is the
    stop), the depot declared in ``[scenario] depot_lat_lon_deg``: the mission frame is the depot's, the vehicle
    stands on the stop in it, the sortie launches from the stop, and the run ends on the ground, disarmed, at a
    node, where the log says (delivered, or refused from the stop)."""
    toml = AGENT_TOML + f"depot_lat_lon_deg = [{DEPOT[0]}, {DEPOT[1]}]\n"
    p, log = _agent(tmp_path, f"tcp:127.0.0.1:{sitl.port}", toml)
    code, err = _finish(p, 600)
    ev = _events(log)
    assert code in (0, 5), (code, err[-3000:])
    origin = next(r for r in ev if r["event"] == "mission_origin")
    assert origin["from"] == "config" and (origin["lat"], origin["lon"]) == DEPOT[:2], origin
    assert _dist_m(origin["home"][0], origin["home"][1], *STOP_LATLON) < 5.0, origin   # home is the stop
    sp = next(r for r in ev if r["event"] == "start_position")
    assert sp["node"] == STOP and sp["dist_m"] < 5.0, sp
    assert next(r for r in ev if r["event"] == "sortie_start")["node"] == STOP
    _assert_on_the_ground_where_logged(sitl, ev, code)
