"""A ledger only the fleet can write, on real Zenoh sessions (loopback tcp, multicast scouting off):
the issue-13 forgeries from an anonymous peer are refused and counted, a flood stays bounded and the
ledger stays queryable, one coordinator per ledger file, and a failed start takes no epoch."""

from __future__ import annotations

import asyncio
import dataclasses
import os
import socket
import time
from pathlib import Path

import pytest
import zenoh

from agent.adapters.ledger import Ledger, LedgerBusy
from agent.adapters.zenoh_link import LinkError, SessionSpec, ZenohLink
from agent.fleet.client import FleetClient, fetch_ledger
from agent.fleet.config import MissionParams
from agent.fleet.coordinator import Coordinator, load_mission
from agent.fleet.messages import DeliveryEvent, encode
from tests.agent.fleet.test_zenoh_fleet import make_cfg, run, until


def attacker(cfg) -> ZenohLink:
    """An anonymous peer on the coordinator's endpoint (what the default loopback config lets in)."""
    return ZenohLink(SessionSpec(connect=cfg.network.agent_connect), name="attacker")


def forge(link, keys, did: str, uav: int, seq: int, state: str, key_uav: int | None = None) -> None:
    ev = DeliveryEvent(did, uav, seq, state, 1.0, "forged", time.time())
    link.put_raw(keys.uav(uav if key_uav is None else key_uav, "delivery"), encode(ev))


def test_forged_events_are_refused_counted_and_never_stored(tmp_path):
    cfg = make_cfg(tmp_path)
    mission = load_mission(cfg)
    mid = mission.mission_id
    d0 = next(d for d, u, _, _ in mission.deliveries if u == 0)
    d1 = next(d for d, u, _, _ in mission.deliveries if u == 1)

    async def main():
        async with Coordinator(cfg, mission) as co, FleetClient(cfg, 0) as c0, attacker(cfg) as atk:
            k = co.keys
            await c0.wait_assignment(10.0)
            await until(lambda: co.alive == {0}, 5.0, "UAV 0 alive")
            c0.report_delivery(d0, "in_flight")
            assert await c0.wait_acked(5.0)
            before = co.ledger.rows(mid)
            forge(atk, k, d0, 0, 10 ** 15, "delivered")         # a delivered mark with event_seq 10^15
            forge(atk, k, d1, 0, 2, "failed")                   # another UAV's delivery marked failed
            forge(atk, k, f"{mid}:c999", 0, 1, "delivered")     # a row for customer c999
            forge(atk, k, d0, 42, 1, "delivered")               # a row for UAV 42
            forge(atk, k, "other-mission:c3", 0, 1, "delivered")
            forge(atk, k, d1, 1, 2, "failed", key_uav=0)        # UAV 1's id on UAV 0's key
            tok = atk.declare_token(k.alive_uav(42))            # UAV 42 appears ... and goes
            await until(lambda: sum(co.rejected_events.values()) == 5 and co.counters["unknown_uav_liveliness"] >= 1,
                        5.0, "five refusals and the ignored UAV-42 token")
            tok.undeclare()
            await asyncio.sleep(0.5)
            assert dict(co.rejected_events) == {"seq_out_of_range": 1, "not_assigned_uav": 1, "not_in_mission": 2,
                                                "unknown_uav": 1}
            assert co.link.stats.rejected_by_topic[("delivery", "key_mismatch")] == 1
            assert co.ledger.rows(mid) == before and co.ledger.rows() == before  # nothing stored, nothing changed
            assert co.ledger.get(d0, 42) is None and co.ledger.get(f"{mid}:c999", 0) is None
            assert 42 not in co.alive and co.alive == {0} and co.lost_log == []
            # the real UAV is not locked out: its next events apply (nothing made them stale)
            c0.report_delivery(d0, "delivered")
            assert await c0.wait_acked(5.0)
            row = co.ledger.get(d0, 0)
            assert (row.state, row.last_event_seq) == ("delivered", 2)
            assert co.summary()["rejected_events"] == dict(co.rejected_events)
    run(main(), 60.0)


def test_an_out_of_range_sequence_from_the_real_uav_is_renumbered(tmp_path):
    """A UAV whose numbering jumped (an older agent used wall-clock ms) is told the ledger's last_event_seq
    in the refusal's ack, renumbers and gets its state in."""
    cfg = make_cfg(tmp_path)
    mission = load_mission(cfg)

    async def main():
        async with Coordinator(cfg, mission) as co, FleetClient(cfg, 0) as c0:
            d = (await c0.wait_assignment(10.0))[0].delivery_id
            c0._last_seq[d] = 1_765_000_000_000     # as if numbered by the wall clock in ms
            c0.report_delivery(d, "in_flight")
            await until(lambda: co.ledger.get(d, 0).state == "in_flight", 5.0, "the renumbered event")
            # the client renumbers once; the coordinator may refuse the out-of-range event more than once,
            # since under load the client's ack retry (0.2 s here) can resend it before the first ack arrives
            assert co.rejected_events["seq_out_of_range"] >= 1 and c0.counters["renumbered"] == 1
            assert co.ledger.get(d, 0).last_event_seq == 1
    run(main(), 30.0)


def _flood(n: int, tmp_path):
    cfg = make_cfg(tmp_path)
    cfg = dataclasses.replace(cfg, mission=MissionParams(customers=10, uavs=3, seed=0))
    mission = load_mission(cfg)
    mid = mission.mission_id

    async def main():
        async with Coordinator(cfg, mission) as co, FleetClient(cfg, 1) as c1, attacker(cfg) as atk, \
                ZenohLink(SessionSpec(connect=cfg.network.agent_connect), name="reader") as reader:
            k = co.keys
            await c1.wait_assignment(10.0)
            payloads = [(k.uav(i % 3, "delivery"),
                         encode(DeliveryEvent(f"{mid}:c{100000 + i}", i % 3, i + 1, "delivered", 1.0, "",
                                              time.time()))) for i in range(n)]
            lat: list[float] = []
            answered = []

            async def probe():
                while True:
                    t0 = time.perf_counter()
                    view = await fetch_ledger(reader, k, timeout_s=2.0)
                    lat.append(time.perf_counter() - t0)
                    answered.append(view is not None and len(view.deliveries) == len(mission.deliveries))
                    await asyncio.sleep(0.05)

            prober = asyncio.create_task(probe())
            t0 = time.perf_counter()
            for j in range(0, n, 500):  # the flood, from Zenoh's side as fast as the attacker can put
                for key, p in payloads[j:j + 500]:  # BLOCK: nothing is lost on the way, every event arrives
                    atk.session.put(key, p, congestion_control=zenoh.CongestionControl.BLOCK)
                await asyncio.sleep(0)
            flood_s = time.perf_counter() - t0
            await asyncio.sleep(1.0)
            prober.cancel()
            await asyncio.gather(prober, return_exceptions=True)
            st = co.link.stats
            handled = co.counters["events"] + sum(co.rejected_events.values())
            assert st.high_water.get("delivery", 0) <= cfg.queues.delivery_size
            assert st.rejected["rate_limited"] + st.dropped.get("delivery", 0) + handled >= 0.99 * n
            assert co.counters["events"] == 0 and co.ledger.rows() == co.ledger.rows(mid)
            assert len(co.ledger.rows()) == len(mission.deliveries)           # not one row more
            assert len(lat) >= 3 and all(answered), (len(lat), answered)
            assert max(lat) < 1.0, lat
            # the real UAV still reports (after the flood its bucket refills)
            d = c1.assignment[0].delivery_id
            c1.report_delivery(d, "in_flight")
            assert await c1.wait_acked(10.0)
            assert co.ledger.get(d, 1).state == "in_flight"
            # the token bucket's bound: per UAV key (3) at most burst + rate * elapsed events got through
            q = cfg.queues
            assert handled <= 3 * (q.event_burst + q.event_rate_per_s * (time.perf_counter() - t0)), handled
            return {"n": n, "flood_s": flood_s, "queries": len(lat), "query_max_s": max(lat),
                    "rate_limited": st.rejected["rate_limited"], "refused": dict(co.rejected_events)}

    return run(main(), 240.0)


def test_a_flood_stays_bounded_and_the_ledger_stays_queryable(tmp_path):
    res = _flood(10_000, tmp_path)
    assert res["rate_limited"] > 0.5 * res["n"]


@pytest.mark.soak
def test_a_100k_flood_stays_bounded_and_the_ledger_stays_queryable(tmp_path):
    res = _flood(100_000, tmp_path)
    assert res["rate_limited"] > 0.9 * res["n"]


def test_ledger_queries_paginate_beyond_any_fixed_size(tmp_path):
    """A 12,000-delivery mission (more than one message may carry) reads back whole, page by page."""
    cfg = make_cfg(tmp_path)
    cfg = dataclasses.replace(cfg, ledger=dataclasses.replace(cfg.ledger, page_size=500),
                              rates=dataclasses.replace(cfg.rates, resync_period_s=30.0))
    big = dataclasses.replace(load_mission(cfg), mission_id="big", n_uavs=3,
                              deliveries=tuple((f"big:c{i}", i % 3, i, i // 3) for i in range(12_000)))

    async def main():
        async with Coordinator(cfg, big) as co, ZenohLink(SessionSpec(connect=cfg.network.agent_connect),
                                                          name="reader") as reader:
            await asyncio.sleep(0.3)
            view = await fetch_ledger(reader, co.keys, timeout_s=5.0, page_size=500)
            assert view is not None and view.pages == 24 and len(view.deliveries) == 12_000
            assert len({d.delivery_id for d in view.deliveries}) == 12_000
            capped = await fetch_ledger(reader, co.keys, timeout_s=5.0, page_size=10_000)  # capped at page_size
            assert capped.pages == 24 and capped.deliveries == view.deliveries
            few = await fetch_ledger(reader, co.keys, timeout_s=5.0, page_size=7, max_rows=20)
            assert few.pages == 3 and few.deliveries == view.deliveries[:21]
            # the mission is too large for one Assignments message: counted and logged, the loops go on
            assert co.counters["publish_invalid_assignments"] >= 1 and co.counters["handler_errors"] == 0
    run(main(), 120.0)


def test_a_second_coordinator_on_the_same_ledger_refuses_to_start(tmp_path):
    cfg = make_cfg(tmp_path)
    mission = load_mission(cfg)
    other = dataclasses.replace(make_cfg(tmp_path), ledger=cfg.ledger)   # another port, the same file

    async def main():
        async with Coordinator(cfg, mission) as co, FleetClient(cfg, 0) as c0:
            assert co.epoch == 1
            with pytest.raises(LedgerBusy, match="in use by another coordinator"):
                await Coordinator(other, mission).start()
            await c0.wait_assignment(10.0)   # the first one serves on
            c0.report_delivery(c0.assignment[0].delivery_id, "in_flight")
            assert await c0.wait_acked(5.0)
        async with Coordinator(other, mission) as co2:  # once it stopped, the file is free
            assert co2.epoch == 2
    run(main(), 60.0)


def test_a_second_coordinator_through_another_name_of_the_ledger_file_refuses_to_start(tmp_path):
    """The split-ledger attack: a second coordinator given a symlink, a hard link or a '..' path to the file the
    first one writes. Each is refused before its session opens, naming the holder; the first serves on."""
    cfg = make_cfg(tmp_path)
    mission = load_mission(cfg)
    real = Path(cfg.ledger.path)
    (tmp_path / "b").mkdir()

    async def main():
        async with Coordinator(cfg, mission) as co, FleetClient(cfg, 0) as c0:
            (tmp_path / "b" / "sym.sqlite").symlink_to(real)
            os.link(real, tmp_path / "b" / "hard.sqlite")
            for alias in (tmp_path / "b" / "sym.sqlite", tmp_path / "b" / "hard.sqlite",
                          tmp_path / "b" / ".." / real.name):
                other = dataclasses.replace(make_cfg(tmp_path), ledger=dataclasses.replace(cfg.ledger, path=str(alias)))
                second = Coordinator(other, mission)
                with pytest.raises(LedgerBusy, match=rf"in use by another coordinator \(pid {os.getpid()} on host "
                                                     rf"{socket.gethostname()}, started 20"):
                    await second.start()
                assert second.link.session is None     # refused before any session opened
            await c0.wait_assignment(10.0)   # the first one serves on, and alone
            c0.report_delivery(c0.assignment[0].delivery_id, "in_flight")
            assert await c0.wait_acked(5.0)
            assert co.ledger.get_meta("epoch") == "1"
    run(main(), 60.0)


def test_a_start_that_fails_on_a_busy_port_takes_no_epoch(tmp_path):
    cfg = make_cfg(tmp_path)
    mission = load_mission(cfg)
    port = int(cfg.network.coordinator_listen[0].rsplit(":", 1)[1])

    async def main():
        with socket.socket() as busy:
            busy.bind(("127.0.0.1", port))
            busy.listen()
            for _ in range(2):
                with pytest.raises(LinkError, match="cannot open a Zenoh peer session"):
                    await Coordinator(cfg, mission).start()
        with Ledger(cfg.ledger.path) as led:   # the lock was released and no epoch was used up
            assert led.get_meta("epoch") is None
        async with Coordinator(cfg, mission) as co:
            assert co.epoch == 1
    run(main(), 60.0)


def test_a_flood_on_a_uavs_keys_stays_bounded_at_the_uav(tmp_path):
    """Plain tcp behind a router (which relays between clients) lets anyone publish to what a UAV reads: its
    inboxes stay bounded and it keeps working."""
    from agent.fleet.messages import Assignments, DeliveryAck

    cfg = make_cfg(tmp_path, router=True)
    mission = load_mission(cfg)
    atk_link = ZenohLink(SessionSpec(mode="client", connect=cfg.network.agent_connect), name="attacker")

    async def main():
        async with Coordinator(cfg, mission) as co, FleetClient(cfg, 0) as c0, atk_link as atk:
            k = co.keys
            d = (await c0.wait_assignment(10.0))[0].delivery_id
            ack = encode(DeliveryAck(d, 0, 10 ** 6, False, "assigned", 0, co.epoch, time.time()))
            junk = encode(Assignments(mission.mission_id, co.epoch, 0, mission.n_uavs, (), time.time()))
            for j in range(5_000):
                atk.session.put(k.uav(0, "ack"), ack, congestion_control=zenoh.CongestionControl.BLOCK)
                atk.session.put(k.uav(0, "assignments"), junk, congestion_control=zenoh.CongestionControl.BLOCK)
                if j % 500 == 0:
                    await asyncio.sleep(0)
            await asyncio.sleep(0.5)
            hw = c0.link.stats.high_water
            assert hw["ack"] <= cfg.queues.delivery_size and hw["assignments"] <= 64, hw
            c0.report_delivery(d, "in_flight")    # and the real exchange still works
            assert await c0.wait_acked(10.0)
            await until(lambda: c0.assignment and c0.assignment[0].state == "in_flight", 5.0, "a genuine echo")
    run(main(), 60.0)
