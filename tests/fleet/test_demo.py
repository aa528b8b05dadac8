"""The main job end to end: coordinator + 3 sim_bridge vehicles + 3 agents, real Zenoh and MAVLink on loopback."""

from __future__ import annotations

import asyncio
import csv
import json

import pytest

from agent.replay_cli import replay
from sim_bridge.demo import run_demo


@pytest.mark.timeout(300)
def test_demo_three_uavs_ledger_matches_the_flights(tmp_path):
    s = asyncio.run(run_demo(n_uavs=3, customers=10, seed=0, speedup=50.0, out=tmp_path, sorties=1, live=False))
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
