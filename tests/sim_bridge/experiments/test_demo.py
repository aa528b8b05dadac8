"""The main job end to end: coordinator + 3 sim_bridge vehicles + 3 agents, real Zenoh and MAVLink on loopback."""

from __future__ import annotations

import asyncio
import csv
import json

import pytest

from agent.cli.replay import replay
from sim_bridge.experiments.demo import run_demo


@pytest.mark.timeout(300)
def test_demo_three_uavs_ledger_matches_the_flights(tmp_path):
    s = asyncio.run(run_demo(n_uavs=3, customers=10, seed=0, speedup=50.0, out=tmp_path, sorties=1, live=False))
    _check_ledger_matches_the_flights(s, tmp_path)


@pytest.mark.timeout(300)
def test_demo_survives_a_coordinator_restart_mid_mission(tmp_path):
    """The truck computer reboots while the UAVs fly: the MAVLink agents keep flying on their last truck
    plan, the new coordinator (epoch 2, same SQLite file) gets every delivery event exactly once."""
    s = asyncio.run(run_demo(n_uavs=3, customers=10, seed=0, speedup=50.0, out=tmp_path, sorties=1, live=False,
                             restart_coordinator_at_s=4.0, coordinator_down_s=3.5))
    assert len(s["fleet"]["coordinator_restarts_wall_s"]) == 1 and s["fleet"]["epoch"] == 2
    _check_ledger_matches_the_flights(s, tmp_path)
    assert s["deliveries"] >= 1


def _check_ledger_matches_the_flights(s, tmp_path):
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
    for name in ("map.png", "margins.png", "summary.md", "summary.json"):
        assert (tmp_path / name).stat().st_size > 0
    for k in range(3):
        n, diffs = replay(tmp_path / f"flight_uav{k}.jsonl")
        assert n > 0 and not diffs, diffs[:2]
    assert json.loads((tmp_path / "summary.json").read_text())["deliveries"] == s["deliveries"]
