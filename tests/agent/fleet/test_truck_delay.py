"""The late truck (issue 11.4): the coordinator revises the truck plan (a delay, a skipped stop), publishes
it at once, and a fleet client's windows follow within one resync period; the live truck state gates
landing. Real Zenoh sessions on tcp/127.0.0.1 (multicast scouting off), every wait bounded."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from agent.core.errors import ScenarioError
from agent.core.scenario import generate_scenario
from agent.core.step import graph_and_windows
from agent.fleet.client import FleetClient
from agent.fleet.coordinator import Coordinator, load_mission
from agent.fleet.messages import TruckPlan, TruckStop
from tests.agent.fleet.test_zenoh_fleet import make_cfg, run, until


def _setup(tmp_path):
    cfg = make_cfg(tmp_path)
    mission = load_mission(cfg)
    m = cfg.mission
    g, win = graph_and_windows(generate_scenario(m.customers, m.uavs, seed=m.seed))
    return cfg, mission, g, win


def _same(a, b) -> bool:
    return np.array_equal(a.open_from_s, b.open_from_s) and np.array_equal(a.open_until_s, b.open_until_s)


def test_delay_and_skip_reach_the_client_within_one_resync(tmp_path):
    cfg, mission, g, win = _setup(tmp_path)
    assert len(mission.stops) >= 3
    clock = {"t": 0.0}
    resync_s = cfg.rates.resync_period_s

    async def main():
        async with Coordinator(cfg, mission, mission_clock=lambda: clock["t"]) as co, FleetClient(cfg, 0) as fc:
            await fc.wait_assignment(10.0)
            assert fc.plan_revision == 0
            assert _same(fc.return_windows(g.targets), win)       # the plan's windows, built as the agent builds them

            t0 = time.monotonic()
            co.delay_truck(300.0, from_stop=1)
            await until(lambda: fc.plan_revision == 1, resync_s, "revision 1 within one resync period")
            lag_s = time.monotonic() - t0
            w = fc.return_windows(g.targets)
            # depot open, stop 0 as planned, stops 1.. shifted by 300 s (graph.targets: depot, then the stops)
            assert w.open_from_s[0] == -math.inf and w.open_until_s[0] == math.inf
            assert w.open_from_s[1] == win.open_from_s[1] and w.open_until_s[1] == win.open_until_s[1]
            np.testing.assert_array_equal(w.open_from_s[2:], win.open_from_s[2:] + 300.0)
            np.testing.assert_array_equal(w.open_until_s[2:], win.open_until_s[2:] + 300.0)
            assert fc.truck_plan.return_s == mission.return_s + 300.0

            co.skip_stop(0)
            await until(lambda: fc.plan_revision == 2, resync_s, "revision 2 within one resync period")
            w2 = fc.return_windows(g.targets)
            assert w2.open_from_s[1] == math.inf and w2.open_until_s[1] == -math.inf   # skipped: closed
            np.testing.assert_array_equal(w2.open_from_s[2:], w.open_from_s[2:])

            # every resync republishes the revised plan (not the mission's): a late joiner gets revision 2
            async with FleetClient(cfg, 1) as late:
                await late.wait_assignment(10.0)
                await until(lambda: late.plan_revision == 2, 2 * resync_s + 1.0, "late joiner's revision")
                assert _same(late.return_windows(g.targets), w2)
            return lag_s

    lag_s = run(main(), 60.0)
    assert lag_s < resync_s


def test_truck_state_moves_with_the_delay_and_gates_landing(tmp_path):
    cfg, mission, g, win = _setup(tmp_path)
    st1 = mission.stops[1]
    clock = {"t": st1.arrive_s - 20.0}            # the truck is 20 s from stop 1 (as planned)
    node1 = st1.node

    async def main():
        async with FleetClient(cfg, 0) as fc:
            async with Coordinator(cfg, mission, mission_clock=lambda: clock["t"]) as co:
                await fc.wait_assignment(10.0)
                await fc.wait_coordinator(10.0)
                await until(lambda: fc.truck_state is not None and fc.truck_state.status == "driving"
                            and fc.truck_state.next_stop == 1, 5.0, "the truck driving to stop 1")
                ne_planned = fc.truck_state.ne_m
                t = clock["t"]
                assert fc.truck_at(node1) is False
                # the truck is now reported 200 s late from stop 1: its live position is farther back on its road
                co.delay_truck(200.0, from_stop=1)
                await until(lambda: fc.truck_state is not None and fc.truck_state.plan_revision == 1, 5.0,
                            "the revised truck state")
                ne_late = fc.truck_state.ne_m
                assert fc.truck_state.status == "driving" and fc.truck_at(node1) is False
                assert math.dist(ne_late, st1.ne_m) > math.dist(ne_planned, st1.ne_m) + 100.0
                w = fc.return_windows(g.targets, t)
                assert w.open_from_s[2] == st1.arrive_s + 200.0 > t               # not open yet: hold or divert

                # the UAV's clock runs ahead of the truck's: by the revised window stop 1 is open at the UAV's t,
                # but the truck is not there yet: the stop opens when the truck gets there by the truck's clock
                t_uav = st1.arrive_s + 200.0 + 5.0
                w = fc.return_windows(g.targets, t_uav, not_there_hold_s=3.0)
                assert w.open_from_s[2] == pytest.approx(t_uav + (co.stops[1].arrive_s - clock["t"]), abs=1.0)
                assert w.open_from_s[2] - t_uav > 200.0
                clock["t"] = t_uav
                await until(lambda: fc.truck_at(node1) is True, 5.0, "the late truck arriving at stop 1")
                assert fc.return_windows(g.targets, t_uav).open_from_s[2] <= t_uav
                # the truck left stop 1 (by its state) while the UAV's window still says open: closed
                clock["t"] = co.stops[1].depart_s + 1.0
                await until(lambda: fc.truck_state.t_s >= clock["t"], 5.0, "the truck leaving stop 1")
                w = fc.return_windows(g.targets, co.stops[1].depart_s - 5.0)
                assert w.open_from_s[2] == math.inf and w.open_until_s[2] == -math.inf
            # no coordinator: the plan's windows alone decide (the client keeps the last plan)
            await until(lambda: not fc.coordinator_alive, 10.0, "the coordinator's token gone")
            assert fc.truck_at(node1) is None
            assert _same(fc.return_windows(g.targets, 0.0), fc.return_windows(g.targets))

    run(main(), 60.0)


def test_revisions_are_validated_and_ordered(tmp_path):
    cfg, mission, g, win = _setup(tmp_path)
    clock = {"t": mission.stops[0].depart_s + 50.0}       # stop 0 is behind the truck
    co = Coordinator(cfg, mission, mission_clock=lambda: clock["t"])   # not started: no session, no publishing
    with pytest.raises(ScenarioError, match=r"delay_truck: delay_s -5.0 must be in \(0, 86400\] s"):
        co.delay_truck(-5.0)
    with pytest.raises(ScenarioError, match=r"delay_truck: delay_s nan"):
        co.delay_truck(math.nan)
    with pytest.raises(ScenarioError, match=r"skip_stop: stop 99 is not an index of the live plan's"):
        co.skip_stop(99)
    assert co.plan_revision == 0
    p = co.delay_truck(60.0, from_stop=0)       # the past is not revised: stop 0 was left already
    assert p.revision == 1 and p.stops[0] == mission.stops[0]
    assert p.stops[1].arrive_s == mission.stops[1].arrive_s + 60.0
    assert co.next_stop_index() == 1
    p = co.delay_truck(30.0)                    # None: from the stop the truck drives to now (stop 1)
    assert p.revision == 2 and p.stops[1].arrive_s == mission.stops[1].arrive_s + 90.0
    assert [r["kind"] for r in co.revisions] == ["delay", "delay"]

    # the client keeps the newest revision of an epoch; a new epoch (a restarted coordinator) replaces it
    fc = FleetClient(cfg, 0)
    plan = lambda rev, epoch=1: TruckPlan(mission.mission_id, epoch, rev, mission.depot_node, mission.depot_ne_m,
                                          mission.stops, mission.return_s, None, 1.0)
    fc._on_truck_plan(plan(2))
    fc._on_truck_plan(plan(1))
    assert fc.plan_revision == 2 and fc.counters["truck_plan_out_of_order"] == 1
    fc._on_truck_plan(plan(0, epoch=2))
    assert fc.plan_revision == 0
    # a stop listed twice in the targets takes the plan's entries in order; a stop not in the plan is closed
    st = mission.stops
    fc._on_truck_plan(TruckPlan(mission.mission_id, 3, 0, mission.depot_node, mission.depot_ne_m,
                                (st[0], TruckStop(st[2].node, st[2].ne_m, st[2].arrive_s, st[2].depart_s)),
                                mission.return_s, None, 1.0))
    w = fc.return_windows(np.array([0, st[0].node, st[1].node, st[2].node]))
    assert list(w.open_from_s) == [-math.inf, st[0].arrive_s, math.inf, st[2].arrive_s]


def test_coordinator_cli_revises_the_truck_plan(tmp_path):
    import json
    import subprocess
    import sys

    from tests.agent.fleet.test_zenoh_fleet import free_port
    from tests.paths import REPO

    p = subprocess.run([sys.executable, "-m", "agent.cli.main", "coordinator", "--ledger", str(tmp_path / "l.sqlite"),
                        "--listen", f"tcp/127.0.0.1:{free_port()}", "--insecure", "--table-period-s", "0", "--duration-s", "3",
                        "--delay-truck", "600@0.2", "--skip-stop", "99@0.3", "--json", str(tmp_path / "s.json")],
                       cwd=REPO, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert "truck plan revision 1:" in p.stdout
    assert "truck plan not revised (skip 99): skip_stop: stop 99 is not an index" in p.stderr
    tp = json.loads((tmp_path / "s.json").read_text())["truck_plan"]
    assert tp["revision"] == 1 and tp["revisions"][0]["kind"] == "delay" and tp["revisions"][0]["delay_s"] == 600.0


def test_a_restarted_coordinator_keeps_the_revised_plan(tmp_path):
    cfg, mission, g, win = _setup(tmp_path)
    clock = {"t": 10.0}

    async def main():
        async with Coordinator(cfg, mission, mission_clock=lambda: clock["t"]) as co:
            co.delay_truck(450.0, from_stop=2)
            co.skip_stop(0)
            stops = co.stops
        async with Coordinator(cfg, mission, mission_clock=lambda: clock["t"]) as co2, FleetClient(cfg, 0) as fc:
            assert co2.epoch == 2 and co2.plan_revision == 2 and co2.stops == stops
            await fc.wait_assignment(10.0)
            await until(lambda: fc.truck_plan is not None and fc.truck_plan.epoch == 2, 5.0, "the new epoch's plan")
            assert fc.plan_revision == 2 and fc.truck_plan.stops == stops
            w = fc.return_windows(g.targets)
            assert w.open_from_s[1] == math.inf and w.open_from_s[3] == win.open_from_s[3] + 450.0

    run(main(), 60.0)
