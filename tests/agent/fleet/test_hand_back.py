"""Recourse, the coordinator's side, on real Zenoh sessions (loopback tcp, multicast scouting off) and the real
SQLite ledger: a delivery its UAV refused is handed back to another live UAV (a new assigned row, published to
it, whose events the ledger accepts) or, with no other UAV, to the truck; the reason is in the ledger and
survives a restart."""

from __future__ import annotations

import dataclasses
import time

from agent.adapters.ledger import Ledger
from agent.fleet.client import FleetClient
from agent.fleet.config import MissionParams
from agent.fleet.coordinator import Coordinator, load_mission
from agent.fleet.messages import DeliveryEvent
from tests.agent.fleet.test_zenoh_fleet import make_cfg, run, until

REFUSED = "not certifiable at launch: no admissible edge"     # the agent's launch-refusal report


def _cfg(tmp_path, uavs: int = 3):
    cfg = make_cfg(tmp_path)
    return dataclasses.replace(cfg, mission=MissionParams(customers=6, uavs=uavs, seed=0))


def test_a_refused_delivery_goes_to_the_next_live_uav_which_delivers_it(tmp_path):
    cfg = _cfg(tmp_path)
    mission = load_mission(cfg)
    mid = mission.mission_id
    d0 = next(d for d, u, _, _ in mission.deliveries if u == 0)

    async def main():
        async with Coordinator(cfg, mission) as co, FleetClient(cfg, 0) as c0, FleetClient(cfg, 2) as c2:
            await c0.wait_assignment(10.0)
            await c2.wait_assignment(10.0)
            await until(lambda: co.alive == {0, 2}, 5.0, "UAVs 0 and 2 alive")
            assert d0 not in {a.delivery_id for a in c2.assignment}
            c0.report_delivery(d0, "in_flight")
            assert await c0.wait_acked(5.0)
            c0.report_delivery(d0, "aborted", reason=REFUSED)
            assert await c0.wait_acked(5.0)
            # UAV 1 is not alive: the next live UAV after 0 is 2
            await until(lambda: d0 in {a.delivery_id for a in c2.assignment}, 5.0, "the delivery at UAV 2")
            assert co.handed_back == [(d0, 0, 2, REFUSED)] and co.counters["handed_back"] == 1
            r0, r2 = co.ledger.get(d0, 0), co.ledger.get(d0, 2)
            assert r0.state == "aborted" and r0.reason == f"{REFUSED}; handed back to uav 2"
            assert r2.state == "assigned" and r2.reason == f"handed over by uav 0: {REFUSED}"
            assert r2.customer_node == r0.customer_node
            # the new holder's events are accepted (not "not_assigned_uav") and deliver it
            c2.report_delivery(d0, "in_flight")
            assert await c2.wait_acked(5.0)
            c2.report_delivery(d0, "delivered")
            assert await c2.wait_acked(5.0)
            assert co.ledger.get(d0, 2).state == "delivered" and not co.rejected_events
            assert any(e["source"] == "coordinator" and e["reason"].endswith("handed back to uav 2")
                       for e in co.ledger.events(d0))
            assert co.ledger.counts(mid)["delivered"] == 1
    run(main(), 60.0)

    async def restarted():      # a restarted coordinator keeps UAV 2 as a holder (its late events still apply)
        async with Coordinator(cfg, mission) as co:
            late = DeliveryEvent(d0, 2, 9, "delivered", 1.0, "resync", time.time())
            assert co.event_check(late) is None
            assert co.event_check(dataclasses.replace(late, uav_id=1)) == "not_assigned_uav"
    run(restarted(), 60.0)
    with Ledger(cfg.ledger.path) as led:
        assert led.get(d0, 2).state == "delivered"


def test_with_no_other_live_uav_the_truck_takes_it_and_it_never_circles(tmp_path):
    cfg = _cfg(tmp_path, uavs=2)
    mission = load_mission(cfg)
    d0 = next(d for d, u, _, _ in mission.deliveries if u == 0)

    async def main():
        async with Coordinator(cfg, mission) as co, FleetClient(cfg, 0) as c0, FleetClient(cfg, 1) as c1:
            await c0.wait_assignment(10.0)
            await c1.wait_assignment(10.0)
            await until(lambda: co.alive == {0, 1}, 5.0, "UAVs alive")
            c0.report_delivery(d0, "aborted", reason=REFUSED)
            assert await c0.wait_acked(5.0)
            await until(lambda: d0 in {a.delivery_id for a in c1.assignment}, 5.0, "the delivery at UAV 1")
            c1.report_delivery(d0, "aborted", reason="refused (lookahead): need 81.2 Wh > E_rem 70.4 Wh")
            assert await c1.wait_acked(5.0)
            await until(lambda: len(co.handed_back) == 2, 5.0, "the second hand-back")
            # UAV 0 had it already: never back to it; nobody else is left: the truck
            assert co.handed_back[1][:3] == (d0, 1, None) and co.counters["handed_to_truck"] == 1
            assert co.ledger.get(d0, 1).reason == ("refused (lookahead): need 81.2 Wh > E_rem 70.4 Wh; "
                                                  "handed back to the truck")
            assert co.ledger.get(d0, 0).state == "aborted"
            # an abort that is not a refusal (a lost link, a reboot) is not handed on
            d1 = next(d for d, u, _, _ in mission.deliveries if u == 1 and d != d0)
            c1.report_delivery(d1, "aborted", reason="vehicle rebooted")
            assert await c1.wait_acked(5.0)
            assert len(co.handed_back) == 2 and co.ledger.get(d1, 0) is None
    run(main(), 60.0)


def test_a_uav_whose_rows_are_all_closed_gets_nothing_handed(tmp_path):
    """A UAV that holds no ``assigned`` or ``in_flight`` row may have ended its run (the agent flies what it is
    handed between sorties, and hands back what it will not fly): a delivery handed to it would stay
    ``assigned`` for good. The coordinator skips it (before: the next live UAV, busy or not)."""
    cfg = _cfg(tmp_path)
    mission = load_mission(cfg)
    d0 = next(d for d, u, _, _ in mission.deliveries if u == 0)
    mine1 = [d for d, u, _, _ in mission.deliveries if u == 1]

    async def main():
        async with Coordinator(cfg, mission) as co, FleetClient(cfg, 0) as c0, FleetClient(cfg, 1) as c1, \
                FleetClient(cfg, 2) as c2:
            for c in (c0, c1, c2):
                await c.wait_assignment(10.0)
            await until(lambda: co.alive == {0, 1, 2}, 5.0, "UAVs alive")
            for d in mine1:                     # UAV 1 is done: every row of it closed
                c1.report_delivery(d, "delivered")
            assert await c1.wait_acked(5.0)
            c0.report_delivery(d0, "aborted", reason=REFUSED)
            assert await c0.wait_acked(5.0)
            await until(lambda: co.handed_back, 5.0, "the hand-back")
            assert co.handed_back == [(d0, 0, 2, REFUSED)] and co.ledger.get(d0, 1) is None
    run(main(), 60.0)
