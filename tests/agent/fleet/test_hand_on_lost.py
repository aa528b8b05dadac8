"""Recourse when a UAV is lost, on real Zenoh sessions (loopback tcp, multicast scouting off) and the real SQLite
ledger: a delivery handed to a UAV whose link then drops is handed on (another live UAV still flying its queue,
else the truck) with the reason in the ledger; one it had started (``in_flight``) stays with it; its own tour's
rows stay its own; a restarted coordinator on the same ledger hands on what a UAV gone meanwhile held, and never
the same row twice."""

from __future__ import annotations

import asyncio

from agent.adapters.ledger import Ledger
from agent.fleet.client import FleetClient
from agent.fleet.coordinator import Coordinator, load_mission
from agent.fleet.messages import DeliveryEvent
from tests.agent.fleet.test_hand_back import REFUSED, _cfg
from tests.agent.fleet.test_zenoh_fleet import run, until

LOST1 = "handed on: uav 1 lost"


def _hand_ons(led: Ledger) -> list[dict]:
    return [e for e in led.events() if e["source"] == "coordinator" and e["reason"].startswith("handed on:")]


def test_a_lost_uavs_handed_delivery_goes_on_and_its_in_flight_one_stays(tmp_path):
    cfg = _cfg(tmp_path)                  # 3 UAVs; UAV 0 holds two deliveries
    mission = load_mission(cfg)
    d_fly, d_wait = [d for d, u, _, _ in mission.deliveries if u == 0][:2]
    own1 = [d for d, u, _, _ in mission.deliveries if u == 1]

    async def main():
        async with Coordinator(cfg, mission) as co, FleetClient(cfg, 0) as c0, FleetClient(cfg, 2) as c2:
            c1 = await FleetClient(cfg, 1).start()
            try:
                for c in (c0, c1, c2):
                    await c.wait_assignment(10.0)
                await until(lambda: co.alive == {0, 1, 2}, 5.0, "UAVs alive")
                for d in (d_fly, d_wait):             # both refused by UAV 0: handed to UAV 1
                    c0.report_delivery(d, "aborted", reason=REFUSED)
                    assert await c0.wait_acked(5.0)
                await until(lambda: {d_fly, d_wait} <= {a.delivery_id for a in c1.assignment if a.state == "assigned"},
                            5.0, "both at UAV 1")
                c1.report_delivery(d_fly, "in_flight")   # UAV 1 launches one of them, then its link drops
                assert await c1.wait_acked(5.0)
            finally:
                await c1.stop()
            await until(lambda: 1 not in co.alive, 10.0, "uav 1 lost")
            await until(lambda: co.ledger.get(d_wait, 2) is not None, 5.0, "the waiting delivery at UAV 2")
            r1, r2 = co.ledger.get(d_wait, 1), co.ledger.get(d_wait, 2)
            assert r1.state == "aborted" and r1.reason == f"{LOST1}; handed back to uav 2"
            assert r2.state == "assigned" and r2.reason == f"handed over by uav 1: {LOST1}"
            assert (d_wait, 1, 2, LOST1) in co.handed_back and co.counters["handed_on_lost"] == 1
            await until(lambda: d_wait in {a.delivery_id for a in c2.assignment if a.state == "assigned"}, 5.0,
                        "UAV 2 told")
            # the in-flight one stays with UAV 1 (it may still be flying it): marked lost, handed to nobody
            f1 = co.ledger.get(d_fly, 1)
            assert f1.state == "aborted" and f1.reason == "uav_lost" and co.ledger.get(d_fly, 2) is None
            assert [e["delivery_id"] for e in _hand_ons(co.ledger)] == [d_wait]
            # UAV 1's own tour stays its own
            assert all(co.ledger.get(d, 1).state == "assigned" for d in own1)
            # UAV 1 comes back: it is not given back what was handed on; its in-flight report restores the truth
            async with FleetClient(cfg, 1) as c1b:
                await c1b.wait_assignment(10.0)
                await until(lambda: 1 in co.alive, 5.0, "uav 1 back")
                held = {a.delivery_id: a.state for a in c1b.assignment}
                assert held[d_wait] == "aborted" and all(held[d] == "assigned" for d in own1)
                c1b.report_delivery(d_fly, "in_flight")
                assert await c1b.wait_acked(5.0)
                assert co.ledger.get(d_fly, 1).state == "in_flight"
                # its stale hand-back of what was handed on (sent before it saw the new assignment) is not handed
                # again: UAV 2 holds it
                c1b.report_delivery(d_wait, "aborted", reason="handed back: not flown by uav 1 (run ended)")
                assert await c1b.wait_acked(5.0)
                assert co.counters["hand_back_held_elsewhere"] == 1
            assert co.ledger.get(d_wait, 2).state == "assigned" and co.counters["handed_on_lost"] == 1
            assert co.ledger.open_holders(d_wait) == {2} and "handed_to_truck" not in co.counters
            assert len(co.handed_back) == 3     # two refusals by UAV 0, one hand-on
    run(main(), 90.0)


def test_lost_while_the_coordinator_was_down_goes_to_the_truck_once(tmp_path):
    cfg = _cfg(tmp_path, uavs=2)
    mission = load_mission(cfg)
    d0 = next(d for d, u, _, _ in mission.deliveries if u == 0)

    async def before():     # UAV 0 refuses d0, UAV 1 is handed it; the coordinator stops, then UAV 1 goes
        co = await Coordinator(cfg, mission).start()
        try:
            async with FleetClient(cfg, 0) as c0, FleetClient(cfg, 1) as c1:
                await c0.wait_assignment(10.0)
                await c1.wait_assignment(10.0)
                await until(lambda: co.alive == {0, 1}, 5.0, "UAVs alive")
                c0.report_delivery(d0, "aborted", reason=REFUSED)
                assert await c0.wait_acked(5.0)
                await until(lambda: co.ledger.get(d0, 1) is not None, 5.0, "d0 at UAV 1")
                await co.stop()
        finally:
            await co.stop()
    run(before(), 60.0)
    with Ledger(cfg.ledger.path) as led:
        assert led.get(d0, 1).state == "assigned" and not _hand_ons(led)

    async def restarted():  # UAV 1 is not back within lost_grace_s: d0 goes on; UAV 0 had it: the truck
        async with Coordinator(cfg, mission) as co, FleetClient(cfg, 0) as c0:
            await c0.wait_assignment(10.0)
            await until(lambda: co.counters["handed_to_truck"] >= 1, cfg.rates.lost_grace_s + 5.0, "the hand-on")
            assert co.handed_back == [(d0, 1, None, LOST1)]
            r1 = co.ledger.get(d0, 1)
            assert r1.state == "aborted" and r1.reason == f"{LOST1}; handed back to the truck"
            assert co.ledger.get(d0, 0).state == "aborted"
    run(restarted(), 60.0)

    async def again():      # the ledger says it is handed on: a second restart hands nothing
        async with Coordinator(cfg, mission) as co:
            assert co.epoch == 3 and co.hand_on_lost(1) == []
            await asyncio.sleep(cfg.rates.lost_grace_s + 0.5)      # past the grace check
            assert co.handed_back == [] and "handed_to_truck" not in co.counters
    run(again(), 60.0)
    with Ledger(cfg.ledger.path) as led:
        assert len(_hand_ons(led)) == 1
        assert all(led.get(d, u).state == "assigned" for d, u, _, _ in mission.deliveries if d != d0)  # own tours


def test_ledger_hand_on_takes_only_an_assigned_row_once(tmp_path):
    """``Ledger.hand_on`` on the SQLite file alone: an ``assigned`` row is closed and the delivery goes on, in one
    transaction; a second call, an ``in_flight`` row or a missing one change nothing; all survives a reopen."""
    path = tmp_path / "ledger.sqlite"
    with Ledger(path) as led:
        led.assign("m", [("m:c1", 1, 1, 0), ("m:c2", 1, 2, 1)])
        assert led.apply_event(DeliveryEvent("m:c2", 1, 1, "in_flight", 5.0, "", 0.0)).applied
        assert led.hand_on("m:c1", 1, 2, reason=LOST1, t_s=7.0)
        assert not led.hand_on("m:c1", 1, 0, reason=LOST1)            # already handed on
        assert not led.hand_on("m:c2", 1, 2, reason=LOST1)            # in flight: stays with UAV 1
        assert not led.hand_on("m:c9", 1, 2, reason=LOST1)            # no such row
        assert led.counters["handed_on"] == 1
    with Ledger(path) as led:
        assert not led.hand_on("m:c1", 1, 0, reason=LOST1)            # the file remembers
        assert led.get("m:c1", 1).state == "aborted" and led.get("m:c1", 1).reason == f"{LOST1}; handed back to uav 2"
        assert led.get("m:c1", 2).state == "assigned" and led.get("m:c1", 0) is None
        assert led.get("m:c2", 1).state == "in_flight" and led.get("m:c2", 2) is None
        assert led.open_holders("m:c1") == {2} and len(_hand_ons(led)) == 1
