"""``ewr agent`` as a real process: it joins a real coordinator over Zenoh (tcp/127.0.0.1, multicast scouting
off) with ``--fleet`` and gets its assignment, flies against a real sim_bridge over loopback UDP with the
live status line on stderr, and reports bad input in one line (no traceback)."""

from __future__ import annotations

import re
import socket
import subprocess
import sys

import pytest

from agent.adapters.toml_config import REPO_ROOT
from agent.core.scenario import generate_scenario
from tests.agent.runtime.simproc import running_sim


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _fleet_toml(tmp_path, port: int, uavs: int = 3, seed: int = 0, name: str = "fleet.toml"):
    p = tmp_path / name
    p.write_text(f"""[fleet]
name = "ewrtest{port}"
[network]
coordinator_mode = "peer"
coordinator_listen = ["tcp/127.0.0.1:{port}"]
coordinator_connect = []
agent_mode = "peer"
agent_listen = []
agent_connect = ["tcp/127.0.0.1:{port}"]
multicast_scouting = false
[security]
tls = false
usrpwd = false
acl = false
insecure = true
[ledger]
path = "{tmp_path / 'ledger.sqlite'}"
[mission]
customers = 10
uavs = {uavs}
seed = {seed}
""")
    return p


def _agent_toml(tmp_path, uav_index: int, extra: str = ""):
    p = tmp_path / "agent.toml"
    p.write_text(f"[scenario]\nuav_index = {uav_index}\nmax_sorties = 1\n{extra}")
    return p


def _start_coordinator(fleet_toml, duration_s: float):
    p = subprocess.Popen([sys.executable, "-m", "agent.cli.main", "coordinator", "--config", str(fleet_toml),
                          "--duration-s", str(duration_s), "--table-period-s", "0"], cwd=REPO_ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    line = p.stdout.readline()
    if "coordinator:" not in line:
        p.kill()
        raise RuntimeError(f"coordinator did not start: {line}{p.communicate(timeout=10)[0]}")
    return p


def _stop(p) -> str:
    if p.poll() is None:
        p.terminate()
    try:
        out, _ = p.communicate(timeout=20)
    except subprocess.TimeoutExpired:
        p.kill()
        out, _ = p.communicate(timeout=10)
    return out or ""


def _agent(args, timeout):
    return subprocess.run([sys.executable, "-m", "agent.cli.main", "agent", *args], cwd=REPO_ROOT,
                          capture_output=True, text=True, timeout=timeout)


@pytest.mark.timeout(300)
def test_ewr_agent_joins_the_coordinator_and_gets_its_assignment(tmp_path, capsys):
    uav = 1
    want = [int(c) for c in generate_scenario(10, 3, seed=0).assignment[uav]]
    fleet = _fleet_toml(tmp_path, _free_tcp_port())
    co = _start_coordinator(fleet, 240.0)
    try:
        with running_sim(duration_s=3600, speedup=40.0, extra=("--profile", "ardupilot")) as port:
            p = _agent(["--check", "--config", str(_agent_toml(tmp_path, uav)), "--fleet", str(fleet),
                        "--mavlink", f"udpout:127.0.0.1:{port}", "--flight-log", str(tmp_path / "f.jsonl"),
                        "--connect-timeout-s", "20"], 240)
    finally:
        co_out = _stop(co)
    assert p.returncode == 0, p.stdout + p.stderr + co_out[-2000:]
    line = next(ln for ln in p.stdout.splitlines() if re.match(r"^OK\s+fleet\s", ln))
    assert f"uav {uav} of mission s0-c10-u3: customers {want}" in line, line
    # a UAV id beyond the fleet's mission is a one-line configuration error
    cfg = tmp_path / "agent6.toml"
    cfg.write_text("[scenario]\nuavs = 6\nuav_index = 5\n")
    from agent.cli.main import main

    capsys.readouterr()
    rc = main(["agent", "--check", "--config", str(cfg), "--fleet", str(fleet)])   # in this process: no link opens
    err = capsys.readouterr().err
    assert rc == 2 and "uav_index = 5" in err and "has 3 UAVs" in err and "Traceback" not in err, err


@pytest.mark.timeout(300)
def test_a_coordinator_on_another_scenario_is_a_blocker(tmp_path):
    """The coordinator flies seed 1, the agent's fleet config says seed 0: the customer nodes of the
    assignment would be another graph's; the check blocks (exit 4)."""
    port = _free_tcp_port()
    co = _start_coordinator(_fleet_toml(tmp_path, port, seed=1, name="truck.toml"), 240.0)
    try:
        with running_sim(duration_s=3600, speedup=40.0, extra=("--profile", "ardupilot")) as sim_port:
            p = _agent(["--check", "--config", str(_agent_toml(tmp_path, 0)), "--fleet", str(_fleet_toml(tmp_path, port)),
                        "--mavlink", f"udpout:127.0.0.1:{sim_port}", "--flight-log", str(tmp_path / "f.jsonl"),
                        "--connect-timeout-s", "20"], 240)
    finally:
        _stop(co)
    assert p.returncode == 4, p.stdout + p.stderr
    line = next(ln for ln in p.stdout.splitlines() if re.match(r"^BLOCK\s+fleet\s", ln))
    assert "the coordinator flies scenario customers/uavs/seed 10/3/1, this agent 10/3/0" in line, line


@pytest.mark.timeout(400)
def test_ewr_agent_flies_a_fleet_sortie_with_a_status_line(tmp_path):
    """One assigned sortie, flown by the `ewr agent` process against sim_bridge at 40x, in the fleet: the
    coordinator's ledger gets the UAV's delivery events, stderr (not a TTY) gets plain status lines."""
    uav = 0
    fleet = _fleet_toml(tmp_path, _free_tcp_port(), seed=33)   # UAV 0's first customer 0.85 km out (seed 0: 2.6)
    co = _start_coordinator(fleet, 360.0)
    try:
        with running_sim(duration_s=4 * 3600, speedup=40.0, extra=("--profile", "ardupilot")) as port:
            # touchdown evidence held 1 s of wall time, not 3: two landings, the status line is what is tested
            cfg = _agent_toml(tmp_path, uav, "[status]\nperiod_s = 1.0\n[failsafe]\ntouchdown_hold_s = 1.0\n")
            p = _agent(["--config", str(cfg), "--fleet", str(fleet), "--mavlink", f"udpout:127.0.0.1:{port}",
                        "--flight-log", str(tmp_path / "f.jsonl"), "--connect-timeout-s", "30"], 340)
    finally:
        co_out = _stop(co)
    assert p.returncode in (0, 1, 5), p.stdout[-3000:] + p.stderr[-3000:]
    assert "Traceback" not in p.stderr
    status = [ln for ln in p.stderr.splitlines() if ln.startswith(f"uav {uav} | ")]
    assert len(status) >= 5, p.stderr[-3000:]
    flying = [ln for ln in status if "outbound" in ln or "return" in ln or "delivery" in ln]
    assert flying and all("E_rem" in ln and "margin" in ln and "next" in ln and "wind" in ln for ln in flying)
    assert any(re.search(r"E_rem +\d+\.\d Wh \(energy_consumed\)", ln) for ln in flying), flying[:3]
    assert re.search(r"\+- \d+\.\d", flying[-1])                       # wind estimate with its eps
    # the coordinator applied this UAV's delivery events (its summary counts them per state)
    assert re.search(r'"(in_flight|delivered|aborted|failed)"', co_out), co_out[-3000:]


def test_bad_input_is_one_line_not_a_traceback(tmp_path, capsys):
    from agent.cli.main import main

    p = _agent(["--mavlink", "bogus:1"], 60)     # the real process: exit code and stderr
    assert p.returncode == 2 and "mavlink endpoint 'bogus:1'" in p.stderr and "Traceback" not in p.stderr
    capsys.readouterr()
    bad = tmp_path / "agent.toml"
    bad.write_text("[battery]\ncapacity_tolerance_frac = 2.0\n")
    # the same entry point in this process (no interpreter start each): an exception would fail the test here
    for args, want in ((["--check", "--fleet", str(tmp_path / "none.toml")], "no such file"),
                       (["--check", "--flight-log", "out/{nope}.jsonl"], "only {utc} and {uav}"),
                       (["--check", "--config", str(bad)], "capacity_tolerance_frac")):
        rc = main(["agent", *args])
        err = capsys.readouterr().err
        assert rc == 2 and want in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, (args, err)


def test_one_flight_log_per_run():
    from agent.cli.agent import DEFAULT_FLIGHT_LOG, flight_log_path

    a = flight_log_path(DEFAULT_FLIGHT_LOG, 2, now_s=1_800_000_000.0)
    b = flight_log_path(DEFAULT_FLIGHT_LOG, 2, now_s=1_800_000_001.0)
    assert a == "out/agent/flight-uav2-20270115T080000Z.jsonl" and a != b
    assert flight_log_path("/var/log/ewr/flight.jsonl", 0) == "/var/log/ewr/flight.jsonl"   # plain: appended to
