"""The main job end to end: coordinator + 3 sim_bridge vehicles + 3 agents, real Zenoh and MAVLink on loopback."""

from __future__ import annotations

import asyncio
import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from agent.cli.replay import replay
from agent.cli.demo import partial_dir, run_demo
from tests.paths import REPO


@pytest.mark.soak   # the same checks run on the restart run below and on the late-truck run (test_truck_delay_demo)
@pytest.mark.timeout(300)
def test_demo_three_uavs_ledger_matches_the_flights(tmp_path):
    s = asyncio.run(run_demo(n_uavs=3, customers=10, seed=0, speedup=50.0, out=tmp_path, sorties=1, live=False))
    check_ledger_matches_the_flights(s, tmp_path)


@pytest.mark.timeout(300)
def test_demo_survives_a_coordinator_restart_mid_mission(tmp_path):
    """The truck computer reboots while the UAVs fly: the MAVLink agents keep flying on their last truck
    plan, the new coordinator (epoch 2, same SQLite file) gets every delivery event exactly once."""
    s = asyncio.run(run_demo(n_uavs=3, customers=10, seed=0, speedup=50.0, out=tmp_path, sorties=1, live=False,
                             restart_coordinator_at_s=4.0, coordinator_down_s=3.5))
    assert len(s["fleet"]["coordinator_restarts_wall_s"]) == 1 and s["fleet"]["epoch"] == 2
    check_ledger_matches_the_flights(s, tmp_path)
    assert s["deliveries"] >= 1


def check_ledger_matches_the_flights(s, tmp_path):
    assert [u["error"] for u in s["uavs"]] == [None, None, None]
    assert s["return_failures"] == 0
    assert all(len(u["outcomes"]) == 1 for u in s["uavs"])
    # the durable ledger agrees with what the agents flew: every delivery exactly once, no delivery lost
    with (tmp_path / "ledger.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    delivered = [r for r in rows if r["state"] == "delivered"]
    assert len(delivered) == s["deliveries"] == sum(u["delivered"] for u in s["uavs"])
    assert len({r["delivery_id"] for r in delivered}) == len(delivered)
    assert not [r for r in rows if r["state"] == "in_flight"]
    # nothing left assigned to a UAV that is done (a delivery it did not fly is handed back: another UAV or the truck)
    assert not [r for r in rows if r["state"] == "assigned"], [r for r in rows if r["state"] == "assigned"]
    for name in ("map.png", "margins.png", "summary.md", "summary.json"):
        assert (tmp_path / name).stat().st_size > 0
    for k in range(3):
        n, diffs = replay(tmp_path / f"flight_uav{k}.jsonl")
        assert n > 0 and not diffs, diffs[:2]
    assert json.loads((tmp_path / "summary.json").read_text())["deliveries"] == s["deliveries"]


# ------------------------------------------------------------------------------ processes that clean up


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out += [int(x) for x in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def _alive(pid: int) -> bool:
    """True while ``pid`` runs (a zombie waiting for a reaper counts as gone)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def _start_demo(tmp_path):
    p = subprocess.Popen([sys.executable, "-m", "agent.cli.main", "demo", "--quiet", "--sorties", "1",
                          "--speedup", "50", "--out", str(tmp_path)], cwd=REPO, stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, text=True)
    end = time.monotonic() + 120.0
    sims: list[int] = []
    while time.monotonic() < end and p.poll() is None:
        sims = [c for c in _children(p.pid) if "sim_bridge" in Path(f"/proc/{c}/cmdline").read_text()]
        if len(sims) == 3 and (partial_dir(tmp_path) / "ledger.sqlite").exists():
            return p, sims
        time.sleep(0.2)
    p.kill()
    p.wait(10)
    raise AssertionError(f"the demo did not start its 3 sims and coordinator (rc {p.poll()}): "
                         f"{p.stderr.read()[-2000:]}")


def _gone_within(pids: list[int], timeout_s: float) -> list[int]:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and any(_alive(c) for c in pids):
        time.sleep(0.1)
    return [c for c in pids if _alive(c)]


@pytest.mark.timeout(240)
def test_sims_die_with_a_demo_killed_by_sigkill(tmp_path):
    p, sims = _start_demo(tmp_path)
    try:
        assert all(_alive(c) for c in sims)
        os.kill(p.pid, signal.SIGKILL)
        p.wait(10)
        assert _gone_within(sims, 5.0) == [], "orphaned sims still running after kill -9 of the demo"
    finally:
        for c in sims:
            if _alive(c):
                os.kill(c, signal.SIGKILL)
        p.stderr.close()


@pytest.mark.timeout(240)
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_demo_stops_cleanly_on_sigterm_and_sigint(tmp_path, sig):
    from agent.adapters.ledger import Ledger

    p, sims = _start_demo(tmp_path)
    try:
        time.sleep(1.0)
        p.send_signal(sig)
        rc = p.wait(60)
        err = p.stderr.read()
        assert rc == 128 + int(sig), err[-2000:]
        assert f"stopped by {sig.name}" in err and "Traceback" not in err, err[-2000:]
        assert _gone_within(sims, 5.0) == []
        assert str(partial_dir(tmp_path)) in err     # where the interrupted run's files are
        with Ledger(partial_dir(tmp_path) / "ledger.sqlite") as led:   # closed and unlocked: the next coordinator gets it
            assert led.get_meta("epoch") == "1"
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(10)
        for c in sims:
            if _alive(c):
                os.kill(c, signal.SIGKILL)
        p.stderr.close()


def test_a_failed_demo_keeps_the_earlier_report(tmp_path):
    """A run that fails (here: its wind log is missing, so no vehicle starts) never touches the earlier
    report: its own files stay in <out>.partial."""
    out = tmp_path / "demo"
    out.mkdir()
    (out / "summary.json").write_text('{"earlier": true}')
    (out / "flight_uav0.jsonl").write_text('{"event": "end"}\n')
    with pytest.raises(Exception):
        asyncio.run(run_demo(out=out, wind_log=tmp_path / "no-such-log.csv", live=False, sorties=1))
    assert (out / "summary.json").read_text() == '{"earlier": true}'
    assert (out / "flight_uav0.jsonl").exists()
    assert partial_dir(out).is_dir()


def test_the_simulators_get_absolute_paths_when_the_demo_runs_in_another_folder(tmp_path, monkeypatch):
    """The simulators run in the repository (cwd REPO_ROOT): a wind log or report folder given relative to
    the caller's folder must reach them absolute (`ewr demo` outside the clone failed with 'ewr sim: error:
    out/demo.partial/wind_synth_seed0.csv: no such file')."""
    from agent.cli.demo import _start_sim, _stop
    from sim_bridge.wind.synth import demo_wind_log

    monkeypatch.chdir(tmp_path)
    log = demo_wind_log(Path("out"), 0)
    assert not log.is_absolute() and (tmp_path / log).exists()
    p, port = _start_sim(1, 10.0, log, 0, 5.0)
    try:
        assert port > 0
    finally:
        _stop(p)
