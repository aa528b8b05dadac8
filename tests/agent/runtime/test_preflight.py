"""Preflight and the battery as the autopilot reports it.

- the pure battery reading (agent.core.battery): counters against the pack capacity, the anchor, the
  percent fallback, the cell count from the voltage;
- ``ewr agent --check`` as a real process against a real sim_bridge (``ardupilot`` profile) over loopback
  UDP: a ready vehicle exits 0, a pack far from the model's E_max is a BLOCK (exit 4), and a run with that
  mismatch never arms (exit 4)."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys

import pytest

from agent.adapters.toml_config import REPO_ROOT
from agent.core.battery import (Anchor, BatteryReading, cells_from_voltage, energy_estimate, next_anchor,
                                   pack_energy_wh, pack_voltage_v)
from tests.agent.runtime.simproc import running_sim

# ---------------------------------------------------------------- the reading (pure)


def test_energy_counter_against_the_pack_capacity_not_percent_times_e_max():
    pack = pack_energy_wh(6480.0, 4, 3.7)                    # 95.9 Wh
    assert pack == pytest.approx(6.48 * 4 * 3.7)
    r = BatteryReading(pct=80.0, energy_consumed_hj=36 * 20, current_consumed_mah=1400, voltage_v=15.2)
    a = Anchor(100.0, 0.0, "energy_consumed")
    e = energy_estimate(r, pack, 14.8, 100.0, 0.02, 0.05, a)
    assert e.source == "energy_consumed"
    assert e.e_rem_wh == pytest.approx(pack - 20.0)          # not 80 % x 100 Wh
    assert e.err_wh == pytest.approx(2.0 + 1 / 36)           # dE_soc plus the counter's 1 hJ
    # without the energy counter: charge x nominal voltage, its error grows with the charge used
    r2 = BatteryReading(pct=80.0, energy_consumed_hj=-1, current_consumed_mah=1000, voltage_v=15.2)
    e2 = energy_estimate(r2, pack, 14.8, 100.0, 0.02, 0.05, Anchor(100.0, 0.0, "current_consumed"))
    assert e2.source == "current_consumed" and e2.e_rem_wh == pytest.approx(pack - 14.8)
    assert e2.err_wh == pytest.approx(2.0 + 0.0148 + 0.05 * 14.8)
    # no capacity: percent x E_max, as before
    e3 = energy_estimate(r, None, None, 100.0, 0.02, 0.05)
    assert e3.source == "percent" and e3.e_rem_wh == pytest.approx(80.0) and e3.err_wh == pytest.approx(2.0)
    assert energy_estimate(BatteryReading(), None, None, 100.0, 0.02, 0.05).source == "none"


def test_a_pack_that_was_not_full_is_not_taken_as_full():
    """The anchor: battery_remaining and the counter while disarmed; the counter counts from there."""
    pack = 100.0
    ground = BatteryReading(pct=50.0, energy_consumed_hj=36, voltage_v=15.0)
    a = next_anchor(None, ground, 14.8, armed=False)
    assert a == Anchor(50.0, 1.0, "energy_consumed")
    flying = BatteryReading(pct=40.0, energy_consumed_hj=36 * 11, voltage_v=14.6)
    assert next_anchor(a, flying, 14.8, armed=True) is a         # kept while armed
    e = energy_estimate(flying, pack, 14.8, 100.0, 0.02, 0.05, a)
    assert e.e_rem_wh == pytest.approx(50.0 - 10.0)              # half a pack, minus 10 Wh since
    reset = BatteryReading(pct=40.0, energy_consumed_hj=0, voltage_v=14.6)   # autopilot rebooted: counter at 0
    assert next_anchor(a, reset, 14.8, armed=True).used_wh == 0.0


def test_pack_voltage_and_cell_count():
    assert pack_voltage_v([16800] + [65535] * 9) == pytest.approx(16.8)         # ArduPilot: the pack in cell 0
    assert pack_voltage_v([4100, 4100, 4100, 4100] + [65535] * 6) == pytest.approx(16.4)   # per cell: summed
    assert pack_voltage_v([65535] * 10, 12600) == pytest.approx(12.6)          # SYS_STATUS fallback
    assert math.isnan(pack_voltage_v([65535] * 10, 65535))
    assert cells_from_voltage(16.8) == 4 and cells_from_voltage(14.8) == 4 and cells_from_voltage(25.2) == 6
    assert cells_from_voltage(12.6) == 3 and cells_from_voltage(float("nan")) is None
    assert pack_energy_wh(0.0, 4, 3.7) is None and pack_energy_wh(5000.0, None, 3.7) is None


# ---------------------------------------------------------------- ewr agent --check on a real sim_bridge


def _uav_toml(tmp_path, e_max_wh: float):
    src = (REPO_ROOT / "configs" / "uav.toml").read_text()
    out, n = re.subn(r"(?m)^battery_capacity_wh = [0-9.]+", f"battery_capacity_wh = {e_max_wh}", src)
    assert n == 1
    p = tmp_path / "uav.toml"
    p.write_text(out)
    return p


def _ewr_agent(port, tmp_path, *args, timeout=240):
    return subprocess.run([sys.executable, "-m", "agent.cli.main", "agent", "--mavlink", f"udpout:127.0.0.1:{port}",
                           "--flight-log", str(tmp_path / "flight.jsonl"), "--connect-timeout-s", "20", "--quiet",
                           *args], cwd=REPO_ROOT, capture_output=True, text=True, timeout=timeout)


def _ewr_agent_here(capsys, port, tmp_path, *args):
    """The same ``ewr agent`` command line run by its ``main`` in this process (what it prints captured): for the
    checks whose subject is the report, not the process boundary (the ready check, the check without a vehicle
    and the power-model run stay real processes with their exit codes). Saves a Python start, the imports and
    the kernel cache load per call."""
    from types import SimpleNamespace

    from agent.cli.agent import main

    capsys.readouterr()
    rc = main(["--mavlink", f"udpout:127.0.0.1:{port}", "--flight-log", str(tmp_path / "flight.jsonl"),
               "--connect-timeout-s", "20", "--quiet", *args])
    out = capsys.readouterr()
    return SimpleNamespace(returncode=rc, stdout=out.out, stderr=out.err)


def _lines(out: str) -> dict:
    rows = {}
    for ln in out.splitlines():
        m = re.match(r"^(OK|WARN|BLOCK)\s+(.+?)\s{2,}(.*)$", ln)
        if m:
            rows[m.group(2)] = (m.group(1), m.group(3))
    return rows


def _events(path):
    return [json.loads(x) for x in path.read_text().splitlines()]


@pytest.mark.timeout(240)
def test_check_on_a_ready_vehicle_reports_every_check_and_exits_0(tmp_path):
    with running_sim(duration_s=3600, speedup=40.0, extra=("--profile", "ardupilot")) as port:
        p = _ewr_agent(port, tmp_path, "--check")
    rows = _lines(p.stdout)
    assert p.returncode == 0, p.stdout + p.stderr
    for name in ("link", "autopilot", "streams", "home", "battery capacity", "battery reading", "estimator",
                 "signing", "vehicle"):
        assert name in rows, (name, p.stdout)
    assert rows["autopilot"] == ("OK", "ardupilot 4.7.0")
    assert rows["battery capacity"][0] == "OK" and "BATT_CAPACITY = 6480 mAh" in rows["battery capacity"][1]
    assert rows["battery reading"][0] == "OK" and "energy_consumed" in rows["battery reading"][1]
    assert rows["signing"][0] == "WARN"                           # unsigned: said, not a blocker
    assert "preflight: ready" in p.stdout
    ev = _events(tmp_path / "flight.jsonl")
    assert not any(e["event"] in ("sortie_start", "failsafe") for e in ev)   # never arms, never flies
    assert ev[-1]["event"] == "check" and ev[-1]["blocked"] is False


@pytest.mark.timeout(300)
def test_a_pack_far_from_the_models_e_max_blocks_the_check_and_the_run(tmp_path, capsys):
    uav = _uav_toml(tmp_path, 150.0)                              # the model thinks 150 Wh; the pack is 96 Wh
    with running_sim(duration_s=3600, speedup=40.0, extra=("--profile", "ardupilot")) as port:
        chk = _ewr_agent_here(capsys, port, tmp_path, "--check", "--model-config", str(uav))
        run = _ewr_agent_here(capsys, port, tmp_path, "--model-config", str(uav))
    rows = _lines(chk.stdout)
    assert chk.returncode == 4, chk.stdout + chk.stderr
    assert rows["battery capacity"][0] == "BLOCK" and "150.0 Wh" in rows["battery capacity"][1]
    assert "preflight: BLOCKED (1 blocker(s)" in chk.stdout
    assert run.returncode == 4, run.stdout[-2000:] + run.stderr[-2000:]
    assert "preflight blocked, not armed" in run.stderr and "Traceback" not in run.stderr
    ev = _events(tmp_path / "flight.jsonl")
    assert any(e["event"] == "preflight_blocked" for e in ev)
    assert not any(e["event"] == "sortie_start" for e in ev)     # never armed
    assert ev[-1]["event"] == "end" and ev[-1]["exit_code"] == 4


@pytest.mark.timeout(120)
def test_check_without_a_vehicle_is_a_blocker_not_a_traceback(tmp_path):
    import socket

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]          # bound and silent: nobody answers
    try:
        p = subprocess.run([sys.executable, "-m", "agent.cli.main", "agent", "--check", "--mavlink",
                            f"udpout:127.0.0.1:{port}", "--flight-log", str(tmp_path / "f.jsonl"),
                            "--connect-timeout-s", "2"], cwd=REPO_ROOT, capture_output=True, text=True, timeout=60)
    finally:
        s.close()
    assert p.returncode == 4 and "Traceback" not in p.stderr
    assert _lines(p.stdout)["link"][0] == "BLOCK"


# ---------------------------------------------------------------- the recorded ArduCopter's BATTERY_STATUS


def test_the_battery_reading_on_the_recorded_arducopter_delivery():
    """ArduCopter SITL (recorded, BATT_CAPACITY 10000): 12.6 V in voltages[0] (3S), energy_consumed hJ,
    current_consumed mAh, battery_remaining from the charge. The pack is 111 Wh at 3.7 V/cell: 11 % from
    the model's 100 Wh, a blocker at the default 10 % (9000 mAh would pass); at touchdown the energy
    counter leaves 23.4 Wh where percent x E_max would claim 30 Wh."""
    from pymavlink import mavutil

    from agent.core.battery import capacity_mismatch_frac
    from tests.paths import SHARED_DATA

    tlog = SHARED_DATA / "ardupilot-sitl" / "companion-delivery-wind5.tlog"
    if not tlog.is_file():
        pytest.skip(f"recorded ArduCopter sessions not found: {tlog}")
    m = mavutil.mavlink_connection(str(tlog))
    first = last = None
    try:
        while (x := m.recv_match(type="BATTERY_STATUS")) is not None:
            if x.get_srcSystem() == 1 and x.id == 0:
                first = first or x
                last = x
    finally:
        m.close()               # an unclosed tlog is a ResourceWarning (an error) in whichever test collects it
    v = pack_voltage_v(first.voltages)
    cells = cells_from_voltage(v)
    assert v == pytest.approx(12.6) and cells == 3
    pack = pack_energy_wh(10000.0, cells, 3.7)
    assert pack == pytest.approx(111.0) and capacity_mismatch_frac(pack, 100.0) > 0.10
    assert capacity_mismatch_frac(pack_energy_wh(9000.0, cells, 3.7), 100.0) <= 0.10
    a = next_anchor(None, BatteryReading(first.battery_remaining, first.energy_consumed, first.current_consumed, v),
                    cells * 3.7, armed=False)
    r = BatteryReading(last.battery_remaining, last.energy_consumed, last.current_consumed, v)
    e = energy_estimate(r, pack, cells * 3.7, 100.0, 0.02, 0.05, a)
    assert e.source == "energy_consumed" and e.e_rem_wh == pytest.approx(111.0 - last.energy_consumed / 36.0)
    assert e.e_rem_wh == pytest.approx(23.4, abs=0.1) and last.battery_remaining == 30


@pytest.mark.timeout(240)
def test_check_on_px4_reads_bat1_capacity(tmp_path, capsys):
    cfg = tmp_path / "agent.toml"       # PX4 sends no WIND_COV on the ground: waited for twice 1 s, not 3 s
    cfg.write_text("[link]\nstream_timeout_s = 1.0\n")
    with running_sim(duration_s=3600, speedup=40.0, extra=("--profile", "px4")) as port:
        p = _ewr_agent_here(capsys, port, tmp_path, "--check", "--config", str(cfg))
    rows = _lines(p.stdout)
    # PX4's defaults estimate no wind (EKF2_DRAG_CTRL 0) and no drag channel is calibrated: blocked, never armed
    assert p.returncode == 4, p.stdout + p.stderr
    assert rows["wind source"][0] == "BLOCK" and "EKF2_DRAG_CTRL = 0" in rows["wind source"][1], rows["wind source"]
    assert rows["autopilot"][1].startswith("px4 1.15.4")                 # as recorded
    # PX4 ships BAT1_CAPACITY -1 and the SIH battery has no current sensor: percent is the only charge it reports
    assert rows["battery capacity"][0] == "WARN" and "BAT1_CAPACITY = -1 (unset)" in rows["battery capacity"][1]


@pytest.mark.timeout(240)
def test_check_with_signing_required_on_a_signed_vehicle(tmp_path, capsys):
    """sim_bridge with a signing key (unsigned frames refused), the agent with the same key and
    require_signing = true: the signing check is OK (the vehicle's HEARTBEAT carries a valid signature)."""
    from agent.cli.keys import generate_key_file

    key = tmp_path / "mavlink.key"
    generate_key_file(key)
    cfg = tmp_path / "agent.toml"
    cfg.write_text(f'[link]\nsigning_key_file = "{key}"\nrequire_signing = true\n')
    with running_sim(duration_s=3600, speedup=40.0, extra=("--profile", "ardupilot", "--signing-key", str(key))) as port:
        p = _ewr_agent_here(capsys, port, tmp_path, "--check", "--config", str(cfg))
    rows = _lines(p.stdout)
    assert p.returncode == 0, p.stdout + p.stderr
    assert rows["signing"] == ("OK", "signed both ways, unsigned frames dropped")
