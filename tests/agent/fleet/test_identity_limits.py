"""Limits per sender identity, attacked on loopback with real Zenoh sessions (multicast scouting off): one
identity's flood is refused and counted against it alone and never drops or delays another identity's
messages; an unauthenticated peer flooding UAV 0's key against the default config cannot drain UAV 0's
limits."""

from __future__ import annotations

import asyncio
import time
import uuid

import pytest

from agent.adapters.zenoh_link import SessionSpec, ZenohLink
from agent.cli.certs import main as certs_main
from agent.fleet.client import FleetClient
from agent.fleet.config import tls_config
from agent.fleet.coordinator import Coordinator, load_mission
from agent.fleet.messages import DeliveryEvent, UavStatus, encode
from agent.fleet.security import generate_fleet_pki
from tests.agent.fleet.test_secure_default import shipped_on
from tests.agent.fleet.test_zenoh_fleet import FAST, free_port, run, status, until


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    return generate_fleet_pki(tmp_path_factory.mktemp("pki"), 3)


def _status(uav: int, seq: int, reason_pad: int = 0) -> bytes:
    m = UavStatus(uav, seq, 1.0, (0.0, 0.0), 30.0, 80.0, 5.0, "outbound_loaded", 3, None, time.time())
    data = encode(m)
    if reason_pad:   # a large, well-formed JSON object: what a flooder sends to cost the receiver a parse
        data = data[:-1] + b', "pad": "' + b"x" * reason_pad + b'"}'
    return data


def test_one_identity_flooding_never_drops_or_delays_another(tmp_path, pki):
    """UAV 1 -- a real certificate and password -- floods: 3,000 statuses and 200 large (100 kB) ones on its own
    key while the coordinator's loop is busy for 0.5 s, delivery events on its own key, and UAV 0's keys (the
    ACL drops those). UAV 0's status sent just before the flood is still taken (UAV 1's fill only UAV 1's queue), its delivery events are acked
    at once, and the refusals are counted against uav-1 alone in the coordinator's status."""
    cfg = tls_config(free_port(), pki.out_dir, fleet="l" + uuid.uuid4().hex[:8], ledger_path=tmp_path / "l.sqlite",
                     **FAST)
    mission = load_mission(cfg)
    d0 = [d for d, u, _, _ in mission.deliveries if u == 0]
    d1 = next(d for d, u, _, _ in mission.deliveries if u == 1)
    spec1 = SessionSpec.for_role(cfg.network, "agent", cfg.security, uav_id=1)

    async def main():
        async with Coordinator(cfg, mission) as co, FleetClient(cfg, 0) as c0, ZenohLink(spec1, name="uav1") as atk:
            k = co.keys
            await c0.wait_assignment(10.0)
            await until(lambda: list(atk.session.info.peers_zid()), 5.0, "UAV 1's session")
            status(c0, 1.0)
            await until(lambda: 0 in co.status, 5.0, "UAV 0's first status")
            assert status(c0, 2.0)                   # the status the flood must not push out ...
            for seq in range(1, 3001):               # ... 3,000 of UAV 1's behind it
                atk.put_raw(k.uav(1, "status"), _status(1, seq))
            big = _status(1, 5000, reason_pad=100_000)
            for _ in range(200):
                atk.put_raw(k.uav(1, "status"), big)
            time.sleep(0.5)                          # the coordinator's loop is busy; Zenoh's threads fill inboxes
            await until(lambda: co.status[0].t_s == 2.0, 3.0, "UAV 0's status, not dropped by UAV 1's flood")
            # delivery events during a flood of UAV 1's events (its own key, and UAV 0's: ACL-dropped)
            flood = True

            async def flooder():
                seq = 0
                while flood:
                    seq += 1
                    atk.put_raw(k.uav(1, "delivery"), encode(DeliveryEvent(d1, 1, 1 + seq % 5, "in_flight", 1.0, "",
                                                                           time.time())))
                    atk.put_raw(k.uav(0, "delivery"), encode(DeliveryEvent(d0[0], 0, 1, "failed", 1.0, "",
                                                                           time.time())))
                    if seq % 50 == 0:
                        await asyncio.sleep(0)
            task = asyncio.create_task(flooder())
            try:
                await asyncio.sleep(0.3)
                t0 = time.monotonic()
                c0.report_delivery(d0[0], "in_flight")
                assert await c0.wait_acked(3.0)
                ack_s = time.monotonic() - t0
            finally:
                flood = False
                await task
            assert ack_s < 1.0, f"UAV 0's event waited {ack_s:.2f} s behind UAV 1's flood"
            assert co.ledger.get(d0[0], 0).state == "in_flight"       # not UAV 1's forged "failed"
            # Zenoh's sender drops 100 kB puts itself under congestion (congestion control DROP): under load every
            # one of the 200 can be dropped before the coordinator sees it (CI: KeyError 'telemetry_oversize'). The
            # refusal is what is tested, not the transport: sent again, unloaded, until one arrives (bounded)
            for _ in range(30):
                if co.summary()["limits"]["per_identity"].get("uav-1", {}).get("telemetry_oversize", 0) >= 1:
                    break
                atk.put_raw(k.uav(1, "status"), big)
                await asyncio.sleep(0.1)
            lim = co.summary()["limits"]
            assert lim["identity"].startswith("acl: certificate common name + user name")
            u1, u0 = lim["per_identity"]["uav-1"], lim["per_identity"]["uav-0"]
            assert u1["telemetry_rate_limited"] > 2000 and u1.get("telemetry_oversize", 0) >= 1
            assert u1["bytes"] < 100_000             # no 100 kB message was ever admitted (refused before a copy)
            assert u1["delivery_rate_limited"] > 0
            assert co.refused_by("uav-1") == sum(v for kk, v in u1.items() if not kk.endswith("_admitted") and kk != "bytes")
            assert co.refused_by("uav-0") == 0 and u0["telemetry_admitted"] >= 2 and u0["delivery_admitted"] >= 1
            row = {r["uav"]: r for r in co.table()}
            assert row[1]["refused"] > 2000 and row[0]["refused"] == 0
    run(main(), 60.0)


def test_an_unauthenticated_flood_of_uav0s_key_cannot_starve_uav0_on_the_default_config(tmp_path, monkeypatch):
    """Issue 23: flooding UAV 0's delivery key drained UAV 0's own rate limit (per key, not per sender), so its
    real events were refused for as long as the flood lasted. On the default config the flooder, holding no
    certificate, gets no session, and UAV 0's event is acked at once."""
    monkeypatch.chdir(tmp_path)
    assert certs_main(["--out", "certs", "--uavs", "3"]) == 0
    cfg = shipped_on(tmp_path, free_port())
    mission = load_mission(cfg)
    d0 = next(d for d, u, _, _ in mission.deliveries if u == 0)
    host_port = cfg.network.agent_connect[0].split("/", 1)[1]
    specs = [SessionSpec(connect=(f"tcp/{host_port}",)),
             SessionSpec(connect=(f"tls/{host_port}",), tls={"root_ca_certificate": "certs/ca.pem",
                                                             "enable_mtls": True, "verify_name_on_connect": False})]

    async def main():
        async with Coordinator(cfg, mission) as co, FleetClient(cfg, 0) as c0:
            await c0.wait_assignment(10.0)
            links = [await ZenohLink(s, name="flooder").open() for s in specs]
            flood = True

            async def flooder():
                n = 0
                while flood:
                    n += 1
                    for ln in links:
                        ln.put_raw(co.keys.uav(0, "delivery"), encode(DeliveryEvent(d0, 0, 1 + n % 3, "aborted", 1.0,
                                                                                    "", time.time())))
                    if n % 20 == 0:
                        await asyncio.sleep(0)
            task = asyncio.create_task(flooder())
            try:
                await asyncio.sleep(0.5)
                t0 = time.monotonic()
                c0.report_delivery(d0, "in_flight")
                assert await c0.wait_acked(3.0), "UAV 0's event was never acked during the flood"
                assert time.monotonic() - t0 < 1.0
            finally:
                flood = False
                await task
                for ln in links:
                    await ln.close()
            assert co.ledger.get(d0, 0).state == "in_flight"
            assert co.refused_by("uav-0") == 0
    run(main(), 60.0)
