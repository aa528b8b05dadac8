"""Preflight "companion loss" (issue 22 item 8): what the autopilot does when the agent falls silent.

Unit tests of :func:`companion_loss_decision` from parameter values (PX4 1.15 and ArduCopter 4.7 defaults as
recorded, and the settings that make each autopilot land or return), then one ``ewr agent --check`` against
sim_bridge's ardupilot profile: WARN on its defaults, a run refused (exit 4) with ``require_companion_loss_action``, OK once
FS_GCS_ENABLE and MAV_GCS_SYSID are set over MAVLink (PARAM_SET, as a ground station would)."""

from __future__ import annotations

import time

import pytest

from agent.config import FailsafeParams
from agent.core._validate import ConfigError
from agent.runtime.preflight import BLOCK, OK, WARN, companion_loss_decision
from tests.agent.runtime.simproc import running_sim
from tests.agent.runtime.test_preflight import _events, _ewr_agent_here, _lines

PX4_DEFAULTS = {"NAV_DLL_ACT": 0.0, "COM_OBC_LOSS_T": 20.0, "COM_OBL_RC_ACT": 0.0}    # px4-sitl README
ARDU_DEFAULTS = {"FS_GCS_ENABLE": 0.0, "MAV_GCS_SYSID": 255.0, "SYSID_MYGCS": None}    # mavproxy-gcs-session.tlog


@pytest.mark.parametrize("require, level", [(False, WARN), (True, BLOCK)])
def test_px4_defaults_hover_when_the_companion_is_silent(require, level):
    c = companion_loss_decision("px4", PX4_DEFAULTS, 1, companion_is_gcs=False, require=require)
    assert c.level == level and "NAV_DLL_ACT = 0" in c.detail and "mission computer lost" in c.detail


def test_px4_nav_dll_act_only_counts_when_the_companion_is_the_gcs_link():
    land = dict(PX4_DEFAULTS, NAV_DLL_ACT=3.0)
    # the agent heartbeats as MAV_TYPE_ONBOARD_CONTROLLER: NAV_DLL_ACT (GCS link) does not act on its silence
    assert companion_loss_decision("px4", land, 1, companion_is_gcs=False, require=True).level == BLOCK
    ok = companion_loss_decision("px4", land, 1, companion_is_gcs=True, require=True)
    assert ok.level == OK and "Land" in ok.detail
    assert companion_loss_decision("px4", dict(PX4_DEFAULTS, NAV_DLL_ACT=2.0), 1, True, True).level == OK
    for hold in (0.0, 1.0):                                      # disabled, Hold: it stays up
        assert companion_loss_decision("px4", dict(PX4_DEFAULTS, NAV_DLL_ACT=hold), 1, True, True).level == BLOCK
    # COM_OBL_RC_ACT acts on lost offboard setpoints only (Offboard mode, which the agent never flies)
    assert companion_loss_decision("px4", dict(PX4_DEFAULTS, COM_OBL_RC_ACT=2.0), 1, False, True).level == BLOCK
    # nothing answered: not OK either
    assert companion_loss_decision("px4", {}, 1, False, False).level == WARN


def test_arducopter_defaults_and_the_settings_that_bring_it_down():
    d = companion_loss_decision("ardupilot", ARDU_DEFAULTS, 1, False, require=True)
    assert d.level == BLOCK and "FS_GCS_ENABLE = 0" in d.detail and "FS_GCS_ENABLE 1" in d.detail
    assert companion_loss_decision("ardupilot", ARDU_DEFAULTS, 1, False, require=False).level == WARN
    # the failsafe on, but the GCS is system 255: the agent (system 1) is not the GCS, its silence triggers nothing
    on = dict(ARDU_DEFAULTS, FS_GCS_ENABLE=1.0)
    c = companion_loss_decision("ardupilot", on, 1, False, require=True)
    assert c.level == BLOCK and "set MAV_GCS_SYSID 1" in c.detail
    for fs, what in ((1.0, "RTL"), (5.0, "Land"), (4.0, "SmartRTL or Land"), (7.0, "Brake or Land")):
        ok = companion_loss_decision("ardupilot", dict(on, FS_GCS_ENABLE=fs, MAV_GCS_SYSID=1.0), 1, False, True)
        assert ok.level == OK and what in ok.detail, (fs, ok)
    # 2 = continue the mission in Auto: not counted as bringing it down
    assert companion_loss_decision("ardupilot", dict(on, FS_GCS_ENABLE=2.0, MAV_GCS_SYSID=1.0), 1, False,
                                   True).level == BLOCK
    # before 4.7 the GCS id is SYSID_MYGCS
    old = {"FS_GCS_ENABLE": 5.0, "SYSID_MYGCS": 1.0}
    assert companion_loss_decision("ardupilot", old, 1, False, True).level == OK
    assert "FS_GCS_ENABLE not answered" in companion_loss_decision("ardupilot", {}, 1, False, True).detail
    assert companion_loss_decision("other", {}, 1, False, True).level == BLOCK


def test_the_key_is_a_bool():
    assert FailsafeParams().require_companion_loss_action is False
    with pytest.raises(ConfigError):
        FailsafeParams(require_companion_loss_action="yes")


def _param_set(port: int, values: dict[str, tuple[float, int]]) -> dict[str, float]:
    """PARAM_SET each name over a real UDP socket, as a ground station (system 255) would; returns the echoes."""
    from pymavlink import mavutil
    m = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)
    try:
        got: dict[str, float] = {}
        t_end = time.monotonic() + 20.0
        while time.monotonic() < t_end and len(got) < len(values):
            m.mav.heartbeat_send(6, 8, 0, 0, 0)
            for n, (v, t) in values.items():
                if n not in got:
                    m.mav.param_set_send(1, 1, n.encode(), v, t)
            end = time.monotonic() + 1.0
            while time.monotonic() < end:
                r = m.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.2)
                if r is not None and r.param_id in values:
                    got[r.param_id] = r.param_value
        return got
    finally:
        m.close()


@pytest.mark.timeout(240)
def test_check_against_sim_bridge_ardupilot(tmp_path, capsys):
    req = tmp_path / "agent.toml"
    req.write_text("[failsafe]\nrequire_companion_loss_action = true\n")
    with running_sim(duration_s=3600, speedup=40.0, extra=("--profile", "ardupilot")) as port:
        # ewr agent's main in this process (test_preflight_power runs a blocked run as a real process)
        default = _ewr_agent_here(capsys, port, tmp_path, "--check")
        blocked = _ewr_agent_here(capsys, port, tmp_path, "--config", str(req))   # a run: launch_checks refuses to arm
        echo = _param_set(port, {"FS_GCS_ENABLE": (5.0, 2), "MAV_GCS_SYSID": (1.0, 4)})
        fixed = _ewr_agent_here(capsys, port, tmp_path, "--check", "--config", str(req))
    row = _lines(default.stdout)["companion loss"]
    assert default.returncode == 0 and row[0] == "WARN", default.stdout + default.stderr
    assert "FS_GCS_ENABLE = 0, MAV_GCS_SYSID = 255" in row[1]
    assert blocked.returncode == 4, blocked.stdout[-2000:] + blocked.stderr[-2000:]
    assert "preflight blocked, not armed" in blocked.stderr and "companion loss: FS_GCS_ENABLE = 0" in blocked.stderr
    ev = _events(tmp_path / "flight.jsonl")
    assert any(e["event"] == "companion_loss" and e["check"]["level"] == "BLOCK" for e in ev)
    assert not any(e["event"] == "sortie_start" for e in ev)     # never armed
    assert echo == {"FS_GCS_ENABLE": 5.0, "MAV_GCS_SYSID": 1.0}
    row = _lines(fixed.stdout)["companion loss"]
    assert row[0] == "OK" and "Land" in row[1], fixed.stdout
    assert fixed.returncode == 0, fixed.stdout + fixed.stderr


@pytest.mark.timeout(240)
def test_check_against_sim_bridge_px4(tmp_path, capsys):
    """PX4 answers NAV_DLL_ACT byte-wise; even set to 3 (Land) it acts on a GCS link, not on this onboard
    controller's silence: the line stays WARN and names why."""
    import struct
    land_bytes = struct.unpack("<f", struct.pack("<i", 3))[0]
    cfg = tmp_path / "agent.toml"       # PX4 sends no WIND_COV on the ground: waited for twice 1 s, not 3 s
    cfg.write_text("[link]\nstream_timeout_s = 1.0\n")
    with running_sim(duration_s=3600, speedup=40.0, extra=("--profile", "px4")) as port:
        echo = _param_set(port, {"NAV_DLL_ACT": (land_bytes, 6)})
        p = _ewr_agent_here(capsys, port, tmp_path, "--check", "--config", str(cfg))
    assert echo == {"NAV_DLL_ACT": land_bytes}
    row = _lines(p.stdout)["companion loss"]
    assert row[0] == "WARN" and "NAV_DLL_ACT = 3, COM_OBL_RC_ACT = 0, COM_OBC_LOSS_T = 20" in row[1], p.stdout
    assert "mission computer lost" in row[1]
