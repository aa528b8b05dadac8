"""The late truck in the main job (issue 11.4): ``ewr demo`` on loopback (real Zenoh coordinator, sim_bridge
vehicles over MAVLink, the agents) with the truck delayed mid-mission, as soon as a UAV turns back. The
agents re-certify against the revised windows; from their flight logs: no UAV hovers at a stop past its
hover budget, a landing on a stop happens only inside the truck's revised window, no return failure, and
``ewr replay`` reproduces every decision (the logged windows fed back)."""

from __future__ import annotations

import asyncio
import json

import pytest

from agent.cli.replay import replay
from agent.core.scenario import generate_scenario
from agent.cli.demo import run_demo
from tests.agent.cli.test_demo import check_ledger_matches_the_flights


@pytest.mark.timeout(400)
def test_demo_with_a_late_truck_never_hovers_past_the_budget(tmp_path):
    s = asyncio.run(run_demo(n_uavs=3, customers=10, seed=0, speedup=50.0, out=tmp_path, sorties=1, live=False,
                             truck_delay_s=600.0))
    tk = s["truck"]
    check_ledger_matches_the_flights(s, tmp_path)     # errors, return failures, ledger, reports, replay
    assert len(tk["revisions"]) == 1 and tk["revisions"][0]["delay_s"] == 600.0     # announced mid-mission
    assert tk["over_budget"] == 0 and all(h["min_slack_s"] >= 0.0 for h in tk["holds"]), tk["holds"]
    stops = {}
    for node, a, b in tk["stops"]:
        stops.setdefault(node, []).append((a, b))
    targets = generate_scenario(10, 3, seed=0).return_targets.tolist()     # the windows' order: depot, the stops
    t_rev = None
    for k in range(3):
        recs = [json.loads(x) for x in (tmp_path / f"flight_uav{k}.jsonl").read_text().splitlines() if x.strip()]
        decisions = [r for r in recs if r.get("event") == "decision"]
        revs = [(r["t_s"], (r.get("windows") or {}).get("revision")) for r in decisions]
        assert all(v is not None for _, v in revs)            # every decision used the coordinator's windows
        if any(v == 1 for _, v in revs):
            t1 = min(t for t, v in revs if v == 1)
            assert all(v == 1 for t, v in revs if t >= t1)     # once revised, never the old plan again
            t_rev = t1 if t_rev is None else min(t_rev, t1)
        # a landing on a truck stop began on a decision inside that stop's (revised) window, with slack for the
        # vehicles' clock offsets (the truck state gates it: the coordinator said the truck was there)
        for r in decisions:
            d = r["decision"]
            if d["edge"] is None and d["target"] == r["obs"]["node"] and d["target"] in stops:
                nxt = next((x for x in recs[recs.index(r) + 1:] if x.get("event") in ("decision", "sortie")), None)
                if nxt is not None and nxt["event"] == "sortie" and nxt.get("landed_node") == d["target"]:
                    w = r["windows"]
                    kk = [j for j, n in enumerate(targets) if n == d["target"]]
                    assert kk and float(w["open_from_s"][kk[0]]) <= r["t_s"], (r["t_s"], w)
        n, diffs = replay(tmp_path / f"flight_uav{k}.jsonl")
        assert not diffs, diffs[:2]
    assert t_rev is not None, "no decision saw the revised windows"
