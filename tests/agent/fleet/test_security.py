"""Zenoh security on real sessions over ``tls/127.0.0.1:<free port>`` (multicast scouting off): mutual
TLS with the certificates ``ewr certs`` writes, user/password, and the fleet ACL that binds each UAV
to its own keys. A trusted UAV works; an untrusted certificate, no certificate or a wrong password
gets no session with the coordinator; a trusted UAV cannot write another UAV's keys or read the ledger.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import stat
import time
import uuid

import pytest
import zenoh

from agent.adapters.zenoh_link import Policy, SessionSpec, ZenohLink
from agent.cli.certs import main as certs_main
from agent.core.errors import ConfigError
from agent.fleet.client import FleetClient
from agent.fleet.config import FleetConfig, SecurityParams, load_fleet_config, tls_config
from agent.fleet.coordinator import Coordinator, load_mission
from agent.fleet.messages import DeliveryEvent, UavStatus, encode
from agent.fleet.security import fleet_acl, generate_fleet_pki
from tests.agent.fleet.test_zenoh_fleet import FAST, free_port, run, status, until


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    return generate_fleet_pki(tmp_path_factory.mktemp("pki"), 3)


@pytest.fixture(scope="module")
def rogue(tmp_path_factory):
    """Another CA's certificates with the same names: well-formed, but not the fleet's."""
    return generate_fleet_pki(tmp_path_factory.mktemp("rogue"), 3)


def secure_cfg(tmp_path, pki, **kw):
    return tls_config(free_port(), pki.out_dir, fleet="s" + uuid.uuid4().hex[:8],
                      ledger_path=tmp_path / "ledger.sqlite", **kw, **FAST)


def raw_spec(cfg, *, cert=None, key=None, ca=None, user=None, password=None) -> SessionSpec:
    """A hand-made agent session on the coordinator's tls endpoint (for the untrusted cases)."""
    tls = {"root_ca_certificate": str(ca), "enable_mtls": True, "verify_name_on_connect": True}
    if cert:
        tls.update(connect_certificate=str(cert), connect_private_key=str(key))
    usrpwd = {"user": user, "password": password} if user else None
    return SessionSpec(connect=cfg.network.agent_connect, tls=tls, usrpwd=usrpwd)


def test_certs_command_writes_a_fleet_pki(tmp_path, capsys):
    from cryptography import x509
    from cryptography.hazmat.primitives.asymmetric import ec

    out = tmp_path / "certs"
    assert certs_main(["--out", str(out), "--uavs", "2", "--host", "10.0.0.1", "--host", "truck.local",
                       "--fleet", "f1"]) == 0
    assert "2 UAV certificates" in capsys.readouterr().out
    ca = x509.load_pem_x509_certificate((out / "ca.pem").read_bytes())
    for name, cn in (("coordinator", "coordinator"), ("uav0", "uav-0"), ("uav1", "uav-1")):
        cert = x509.load_pem_x509_certificate((out / f"{name}.pem").read_bytes())
        assert cert.subject.rfc4514_string() == f"CN={cn}"
        ca.public_key().verify(cert.signature, cert.tbs_certificate_bytes, ec.ECDSA(cert.signature_hash_algorithm))
        assert stat.S_IMODE((out / f"{name}.key").stat().st_mode) == 0o600
        assert stat.S_IMODE((out / f"{name}.password").stat().st_mode) == 0o600
    sans = x509.load_pem_x509_certificate((out / "coordinator.pem").read_bytes()).extensions.get_extension_for_class(
        x509.SubjectAlternativeName).value
    assert [str(i) for i in sans.get_values_for_type(x509.IPAddress)] == ["10.0.0.1"]
    assert sans.get_values_for_type(x509.DNSName) == ["truck.local"]
    users = dict(line.split(":", 1) for line in (out / "users.txt").read_text().split())
    assert users["uav-1"] == (out / "uav1.password").read_text().strip() and len(users) == 3
    acl = json.loads((out / "acl.json5").read_text())["access_control"]
    assert acl["default_permission"] == "deny" and {s["id"] for s in acl["subjects"]} == {"uav0", "uav1",
                                                                                          "coordinator"}
    assert zenoh.Config.from_json5((out / "acl.json5").read_text()) is not None  # zenoh takes it as is


def test_security_config_errors_name_the_key(tmp_path):
    bad = tmp_path / "fleet.toml"
    bad.write_text('[security]\ntls = true\nca_certificate = ""\n')
    with pytest.raises(ConfigError, match=r"\[security\]\.ca_certificate: must be set when tls = true"):
        load_fleet_config(bad)
    bad.write_text('[security]\ntls = false\nusrpwd = false\nacl = false\n')   # plain, but not said so
    with pytest.raises(ConfigError, match=r"\[security\]\.insecure: tls = false, acl = false: .*set insecure = true"):
        load_fleet_config(bad)
    bad.write_text('[security]\ntls = false\nusrpwd = false\nacl = true\nacl_by = "cert"\ninsecure = true\n')
    with pytest.raises(ConfigError, match=r"\[security\]\.acl: acl_by = 'cert' needs tls"):
        load_fleet_config(bad)
    bad.write_text('[network]\ncoordinator_listen = ["tcp/127.0.0.1:7447"]\n')
    with pytest.raises(ConfigError, match=r"\[network\] coordinator_listen: 'tcp/127.0.0.1:7447' is not a tls/.*--insecure"):
        load_fleet_config(bad)
    for ep in ("tls/0.0.0.0:7447", "tls/192.168.10.1:7447", "tls/[::]:7447", "tls/truck.local:7447"):
        bad.write_text(f'[network]\ncoordinator_listen = ["{ep}"]\n')
        with pytest.raises(ConfigError, match=r"coordinator_listen: .* listens beyond loopback.*listen_beyond_loopback"):
            load_fleet_config(bad)
    bad.write_text('[network]\ncoordinator_listen = ["tls/192.168.10.1:7447"]\nlisten_beyond_loopback = true\n')
    assert load_fleet_config(bad).network.coordinator_listen == ("tls/192.168.10.1:7447",)   # asked for: allowed
    files = {k: str(tmp_path / k) for k in ("ca_certificate", "coordinator_certificate", "coordinator_private_key",
                                           "agent_certificate", "agent_private_key")}
    with pytest.raises(ConfigError, match=r"\[security\] ca_certificate: .*not found.*ewr certs"):
        SessionSpec.for_role(FleetConfig().network, "agent", SecurityParams(tls=True, **files), uav_id=0)


def test_secure_fleet_trusted_uav_works(tmp_path, pki):
    cfg = secure_cfg(tmp_path, pki)
    mission = load_mission(cfg)

    async def main():
        async with Coordinator(cfg, mission) as co, FleetClient(cfg, 0) as c0, FleetClient(cfg, 1) as c1:
            assert co.link.spec.acl is not None and co.link.spec.tls["enable_mtls"] is True
            for fc in (c0, c1):
                got = await fc.wait_assignment(10.0)
                assert [d.delivery_id for d in got] == [d for d, u, _, _ in mission.deliveries if u == fc.uav_id]
                await fc.wait_coordinator(10.0)
            await until(lambda: co.alive == {0, 1}, 5.0, "two liveliness tokens over TLS")
            status(c0, 1.0, "outbound_loaded")
            await until(lambda: 0 in co.status, 5.0, "a status over TLS")
            d = c0.assignment[0].delivery_id
            c0.report_delivery(d, "in_flight")
            c0.report_delivery(d, "delivered")
            assert await c0.wait_acked(5.0)
            assert co.ledger.get(d, 0).state == "delivered" and co.ledger.get(d, 0).last_event_seq == 2
            await until(lambda: c0.assignment[0].state == "delivered", 5.0, "the ledger echo over TLS")
            assert not co.rejected_events and not co.link.stats.rejected
    run(main(), 60.0)


@pytest.mark.parametrize("who", ["control_trusted", "untrusted_cert", "no_cert", "wrong_password", "no_password"])
def test_secure_fleet_refuses_untrusted_peers(tmp_path, pki, rogue, who):
    cfg = secure_cfg(tmp_path, pki)
    mission = load_mission(cfg)
    pw0 = pki.uav_passwords[0].read_text().strip()
    spec = {"control_trusted": dict(cert=pki.uav_certs[0], key=pki.uav_keys[0], ca=pki.ca_cert, user="uav-0",
                                    password=pw0),
            "untrusted_cert": dict(cert=rogue.uav_certs[0], key=rogue.uav_keys[0], ca=pki.ca_cert, user="uav-0",
                                   password=pw0),
            "no_cert": dict(ca=pki.ca_cert, user="uav-0", password=pw0),
            "wrong_password": dict(cert=pki.uav_certs[0], key=pki.uav_keys[0], ca=pki.ca_cert, user="uav-0",
                                   password="guess"),
            "no_password": dict(cert=pki.uav_certs[0], key=pki.uav_keys[0], ca=pki.ca_cert)}[who]
    d = mission.deliveries[0][0]

    async def main():
        async with Coordinator(cfg, mission) as co, ZenohLink(raw_spec(cfg, **spec), name=who) as atk:
            atk.declare_token(co.keys.alive_uav(0))
            got = atk.subscribe(co.keys.uav(0, "assignments"), lambda k, p: p, topic="assignments",
                                policy=Policy.LOSSLESS)
            control = who == "control_trusted"

            def got_in() -> bool:
                return len(got) > 0 and co.alive == {0} and co.ledger.get(d, 0).state == "delivered"

            end = time.monotonic() + (10.0 if control else 1.5)   # the refused ones get 1.5 s of trying
            while time.monotonic() < end and not (control and got_in()):
                atk.put_raw(co.keys.uav(0, "delivery"),
                            encode(DeliveryEvent(d, 0, 1, "delivered", 1.0, "", time.time())))
                atk.put_raw(co.keys.uav(0, "status"), encode(UavStatus(0, 1, 1.0, (0.0, 0.0), 1.0, 1.0, 1.0, "idle",
                                                                       None, None, time.time())))
                await asyncio.sleep(0.1)
            if control:  # the same hand-made session with the right credentials gets in
                assert list(atk.session.info.peers_zid()) and got_in()
                return
            assert list(atk.session.info.peers_zid()) == [] and list(atk.session.info.routers_zid()) == []
            assert len(got) == 0                      # heard nothing from the fleet
            assert co.ledger.get(d, 0).state == "assigned" and co.alive == set() and not co.status
            assert co.counters["events"] == 0
        # and the trusted UAV still gets in afterwards (the coordinator did not wedge)
        async with Coordinator(cfg, mission), FleetClient(cfg, 0) as c0:
            await c0.wait_assignment(10.0)
    run(main(), 60.0)


def test_acl_binds_each_uav_to_its_own_keys(tmp_path, pki):
    """UAV 1 holds a valid certificate and password, and tries to be UAV 0, to be UAV 42, to read UAV 0's acks
    and the ledger: the coordinator's ACL drops all of it; its own keys still work."""
    cfg = secure_cfg(tmp_path, pki)
    mission = load_mission(cfg)
    d0 = next(d for d, u, _, _ in mission.deliveries if u == 0)
    d1 = next(d for d, u, _, _ in mission.deliveries if u == 1)

    async def main():
        async with Coordinator(cfg, mission) as co, FleetClient(cfg, 0) as c0, FleetClient(cfg, 1) as c1:
            k = co.keys
            await c0.wait_assignment(10.0)
            await c1.wait_assignment(10.0)
            ln = c1.link
            spy_ack = ln.subscribe(k.uav(0, "ack"), lambda key, p: p, topic="spy_ack", policy=Policy.LOSSLESS)
            spy_all = ln.subscribe(f"{k.root}/**", lambda key, p: key, topic="spy_all", policy=Policy.LOSSLESS)
            ln.declare_token(k.alive_uav(0))        # pretend to be UAV 0 ...
            ln.declare_token(k.alive_uav(42))       # ... and UAV 42
            await asyncio.sleep(0.5)
            for seq in (1, 2, 3):
                ln.put_raw(k.uav(0, "delivery"), encode(DeliveryEvent(d0, 0, seq, "failed", 1.0, "", time.time())))
                ln.put_raw(k.uav(42, "delivery"), encode(DeliveryEvent(d0, 42, seq, "delivered", 1.0, "",
                                                                         time.time())))
                ln.put_raw(k.uav(0, "status"), encode(UavStatus(0, 1000 + seq, 9.0, (0.0, 0.0), 1.0, 1.0, 1.0, "rtl",
                                                                None, None, time.time())))
                await asyncio.sleep(0.1)
            assert await c1.fetch_ledger(1.0) is None   # no ledger query for a UAV
            c0.publish_plan(t_s=1.0, path=[0, 1], delivery_id=d0)   # UAV 0's plan: UAV 1 must not see it
            c0.report_delivery(d0, "in_flight")           # the real UAV 0, and the real UAV 1 on its own keys
            c1.report_delivery(d1, "in_flight")
            assert await c0.wait_acked(5.0) and await c1.wait_acked(5.0)
            await asyncio.sleep(0.5)
            assert co.ledger.get(d0, 0).state == "in_flight" and co.ledger.get(d0, 0).last_event_seq == 1
            assert co.ledger.get(d1, 1).state == "in_flight"
            assert co.status.get(0) is None or co.status[0].phase != "rtl"
            assert co.alive == {0, 1} and co.counters["unknown_uav_liveliness"] == 0
            assert len(spy_ack) == 0
            seen = {key for key in spy_all.drain()}    # (a session hears its own puts: uav/0/status, delivery)
            assert k.uav(0, "plan") not in seen and k.uav(0, "ack") not in seen and k.uav(1, "ack") in seen, seen
            assert k.uav(0, "assignments") not in seen and k.uav(1, "assignments") in seen, seen
            assert {d.uav_id for d in c1.assignments.deliveries} == {1}   # only its own deliveries
            await until(lambda: 0 in co.plans, 5.0, "UAV 0's plan at the coordinator")
            assert co.counters["events"] == 2 and not co.rejected_events  # dropped by the transport, not here
    run(main(), 60.0)


def test_acl_document_is_what_zenoh_accepts():
    acl = fleet_acl("f", 2, by="both")
    c = zenoh.Config()
    c.insert_json5("access_control", json.dumps(acl))
    back = json.loads(c.get_json("access_control"))
    sub0 = {k: v for k, v in back["subjects"][0].items() if v is not None}
    assert back["default_permission"] == "deny" and sub0 == {
        "id": "uav0", "cert_common_names": ["uav-0"], "usernames": ["uav-0"]}
    put0 = next(r for r in back["rules"] if r["id"] == "uav0-put")
    assert put0["flows"] == ["ingress"] and put0["key_exprs"] == [f"ewr/f/uav/0/{t}" for t in
                                                                  ("status", "wind", "plan", "delivery")]


def test_secure_router_deployment_shape(tmp_path, pki):
    """The coordinator's session is the router, UAVs are clients, all over mutual TLS with the ACL."""
    cfg = secure_cfg(tmp_path, pki, mode="router")
    mission = load_mission(cfg)
    assert cfg.network.coordinator_mode == "router" and cfg.network.agent_mode == "client"

    async def main():
        async with Coordinator(cfg, mission) as co, FleetClient(cfg, 2) as c2:
            await c2.wait_assignment(10.0)
            d = c2.assignment[0].delivery_id
            c2.report_delivery(d, "in_flight")
            assert await c2.wait_acked(5.0)
            assert co.ledger.get(d, 2).state == "in_flight"
    run(main(), 60.0)


def test_shipped_secure_config_is_the_secure_deployment_and_works(tmp_path, monkeypatch):
    """configs/fleet_secure.toml as shipped (tls, user/password, ACL, no 0.0.0.0), flown on loopback with the
    files `ewr certs` writes into ./certs."""
    from tests.paths import REPO

    text = (REPO / "configs" / "fleet_secure.toml").read_text()
    assert "0.0.0.0" not in text and "tcp/" not in text.replace("#", "\n#").split("[network]")[1].split("[")[0]
    shipped = load_fleet_config(REPO / "configs" / "fleet_secure.toml")
    sec = shipped.security
    assert sec.tls and sec.usrpwd and sec.acl and sec.acl_by == "both"
    assert all(e.startswith("tls/") for e in shipped.network.coordinator_listen + shipped.network.agent_connect)
    assert "tls/" in (REPO / "configs" / "fleet.toml").read_text().split("[rates]")[0]
    monkeypatch.chdir(tmp_path)
    assert certs_main(["--out", "certs", "--uavs", "3"]) == 0
    ep = (f"tls/127.0.0.1:{free_port()}",)
    cfg = dataclasses.replace(shipped, fleet=dataclasses.replace(shipped.fleet, name="s" + uuid.uuid4().hex[:8]),
                              network=dataclasses.replace(shipped.network, coordinator_listen=ep, agent_connect=ep),
                              ledger=dataclasses.replace(shipped.ledger, path=str(tmp_path / "ledger.sqlite")),
                              rates=dataclasses.replace(shipped.rates, **FAST))
    mission = load_mission(cfg)

    async def main():
        async with Coordinator(cfg, mission) as co, FleetClient(cfg, 2) as c2:
            d = (await c2.wait_assignment(10.0))[0].delivery_id
            c2.report_delivery(d, "in_flight")
            assert await c2.wait_acked(5.0)
            assert co.ledger.get(d, 2).state == "in_flight" and co.link.spec.mode == "router"
    run(main(), 60.0)


def test_standalone_secure_router(tmp_path, pki):
    """Deployment (b): `python -m agent.adapters.zenoh_link --listen tls/... --certs DIR` routes between the
    coordinator and the UAVs (all clients) with TLS, passwords and the fleet ACL."""
    from agent.adapters.zenoh_link import router_security, serve_router

    cfg = secure_cfg(tmp_path, pki, mode="router")
    (pki.out_dir / "acl.json5").write_text(json.dumps({"access_control": fleet_acl(cfg.fleet.name, 3, by="both")}))
    ep = cfg.network.coordinator_listen
    cfg = dataclasses.replace(cfg, network=dataclasses.replace(cfg.network, coordinator_mode="client",
                                                               coordinator_listen=(), coordinator_connect=ep))
    cfg = dataclasses.replace(cfg, security=dataclasses.replace(cfg.security, acl=False))  # the router enforces it
    mission = load_mission(cfg)
    tls, usrpwd, acl = router_security(str(pki.out_dir))
    # the coordinator authenticates to the router like everyone else: its user and password
    co_user = {"user": "coordinator", "password": (pki.out_dir / "coordinator.password").read_text().strip()}

    async def main():
        stop = asyncio.Event()
        router = asyncio.create_task(serve_router(ep, stop, tls=tls, usrpwd=usrpwd, acl=acl))
        try:
            await asyncio.sleep(0.3)
            spec = SessionSpec.for_role(cfg.network, "coordinator", cfg.security)
            spec = dataclasses.replace(spec, usrpwd=co_user)
            link = ZenohLink(spec, name="coordinator")
            async with Coordinator(cfg, mission, link=link) as co, FleetClient(cfg, 1) as c1:
                d = (await c1.wait_assignment(10.0))[0].delivery_id
                c1.report_delivery(d, "delivered")
                assert await c1.wait_acked(5.0)
                assert co.ledger.get(d, 1).state == "delivered"
                await until(lambda: co.alive == {1}, 5.0, "UAV 1's token through the router")
        finally:
            stop.set()
            await router
    run(main(), 60.0)
