"""The default fleet is the secure one, attacked on loopback with real Zenoh sessions (multicast scouting off):
configs/fleet.toml as shipped, with the files ``ewr certs`` writes, refuses a forged truck plan from every
unauthenticated local peer (plain tcp, TLS without a client certificate, another CA's certificate); a missing,
unreadable or malformed certificate, key or password file is a configuration error naming the path and the
fix, raised before any session or ledger opens."""

from __future__ import annotations

import asyncio
import dataclasses
import os
import socket
import subprocess
import sys
import time

import pytest

from agent.adapters.zenoh_link import SessionSpec, ZenohLink
from agent.cli.certs import main as certs_main
from agent.core.errors import ConfigError
from agent.fleet.client import FleetClient
from agent.fleet.config import load_fleet_config
from agent.fleet.coordinator import Coordinator, load_mission
from agent.fleet.messages import encode
from agent.fleet.security import generate_fleet_pki
from tests.agent.fleet.test_zenoh_fleet import FAST, free_port, run, until
from tests.paths import REPO


ENV = dict(os.environ, PYTHONPATH=str(REPO))   # a process in tmp_path imports this tree, not an installed one


def shipped_on(tmp_path, port: int):
    """configs/fleet.toml as shipped, moved to ``port`` (every endpoint) and a ledger in ``tmp_path``."""
    cfg = load_fleet_config(REPO / "configs" / "fleet.toml")
    n = cfg.network

    def move(eps):
        return tuple(f"{e.rsplit(':', 1)[0]}:{port}" for e in eps)

    net = dataclasses.replace(n, coordinator_listen=move(n.coordinator_listen), agent_connect=move(n.agent_connect))
    return dataclasses.replace(cfg, network=net, rates=dataclasses.replace(cfg.rates, **FAST),
                               ledger=dataclasses.replace(cfg.ledger, path=str(tmp_path / "ledger.sqlite")))


def attackers(cfg, rogue_dir) -> dict[str, SessionSpec]:
    """Every unauthenticated local peer: plain tcp on the coordinator's port, TLS with the (public) fleet CA but
    no client certificate, and TLS with a well-formed certificate of another CA named like UAV 0."""
    host_port = cfg.network.agent_connect[0].split("/", 1)[1]
    tls_ep = (f"tls/{host_port}",)
    no_cert = {"root_ca_certificate": "certs/ca.pem", "enable_mtls": True, "verify_name_on_connect": False}
    rogue = dict(no_cert, connect_certificate=str(rogue_dir / "uav0.pem"),
                 connect_private_key=str(rogue_dir / "uav0.key"))
    # the plain one as a zenoh-python script would open it: zenoh's defaults (gossip on) and a listener (on
    # loopback here), so the coordinator's gossip could lead the agents to it
    return {"plain_tcp": SessionSpec(listen=("tcp/127.0.0.1:0",), connect=(f"tcp/{host_port}",)),
            "tls_no_cert": SessionSpec(connect=tls_ep, tls=no_cert),
            "tls_rogue_ca": SessionSpec(connect=tls_ep, tls=rogue,
                                        usrpwd={"user": "uav-0", "password": "guess"})}


def test_the_default_config_refuses_a_forged_truck_plan_from_an_unauthenticated_peer(tmp_path, monkeypatch):
    """The attack of issue 23: a local peer publishes truck plans of epoch 999. With configs/fleet.toml as shipped
    no such peer gets a session, and the agent keeps the coordinator's plan."""
    monkeypatch.chdir(tmp_path)
    assert certs_main(["--out", "certs", "--uavs", "3"]) == 0
    rogue = generate_fleet_pki(tmp_path / "rogue", 3)
    cfg = shipped_on(tmp_path, free_port())
    mission = load_mission(cfg)

    async def main():
        async with Coordinator(cfg, mission) as co, FleetClient(cfg, 0) as c0:
            await c0.wait_assignment(10.0)
            await until(lambda: c0.truck_plan is not None and c0.truck_plan.epoch == co.epoch, 5.0, "the real plan")
            forged = encode(dataclasses.replace(co.truck_plan_msg(), epoch=999, revision=50, return_s=1e8))
            links = []
            for name, spec in attackers(cfg, rogue.out_dir).items():
                try:
                    links.append(await ZenohLink(spec, name=name).open())
                except Exception:   # refused outright is as good as refused later
                    pass
            try:
                end = time.monotonic() + 2.0
                while time.monotonic() < end:
                    for ln in links:
                        ln.put_raw(co.keys.truck_plan, forged)
                    await asyncio.sleep(0.05)
                assert c0.truck_plan.epoch == co.epoch == 1 and c0.truck_plan.return_s != 1e8
                assert c0.coordinator_epoch == 1
                for ln in links:   # nobody let them in
                    assert list(ln.session.info.peers_zid()) == [], ln.name
            finally:
                for ln in links:
                    await ln.close()
    run(main(), 60.0)


def test_a_plain_fleet_needs_insecure_and_says_so(tmp_path):
    bad = tmp_path / "fleet.toml"
    bad.write_text('[network]\ncoordinator_listen = ["tcp/127.0.0.1:7447"]\nagent_connect = ["tcp/127.0.0.1:7447"]\n'
                   '[security]\ntls = false\nusrpwd = false\nacl = false\n')
    with pytest.raises(ConfigError, match=r"insecure.*any local peer"):
        load_fleet_config(bad)
    p = subprocess.run([sys.executable, "-m", "agent.cli.main", "coordinator", "--ledger", str(tmp_path / "l.sqlite"),
                        "--insecure", "--listen", f"tcp/127.0.0.1:{free_port()}", "--duration-s", "0.2",
                        "--table-period-s", "0"], cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert "WARNING: plain Zenoh (--insecure): no TLS, no access control" in p.stderr


def _port_is_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
            return True
        except OSError:
            return False


def _break(kind: str, d):
    """One broken file of a fleet PKI in ``d``: (the [security] key it is named by, the path, what it says)."""
    if kind == "missing_ca":
        (d / "ca.pem").unlink()
        return "ca_certificate", d / "ca.pem", "not found"
    if kind == "garbage_certificate":
        (d / "coordinator.pem").write_text("-----BEGIN CERTIFICATE-----\nnot base64 at all\n"
                                           "-----END CERTIFICATE-----\n")
        return "coordinator_certificate", d / "coordinator.pem", "malformed PEM certificate"
    if kind == "not_pem_key":
        (d / "coordinator.key").write_bytes(b"\x00\x01binary")
        return "coordinator_private_key", d / "coordinator.key", "not a PEM private key"
    if kind == "someone_elses_key":
        (d / "coordinator.key").write_bytes((d / "uav1.key").read_bytes())
        return "coordinator_private_key", d / "coordinator.key", "is not the private key of coordinator_certificate"
    if kind == "users_file_a_directory":
        (d / "users.txt").unlink()
        (d / "users.txt").mkdir()
        return "coordinator_users_file", d / "users.txt", "is a directory"
    if kind == "malformed_users_file":
        (d / "users.txt").write_text("uav-0 no colon here\n")
        return "coordinator_users_file", d / "users.txt", "line 1 is not user:password"
    if kind == "empty_password":
        (d / "uav0.password").write_text("\n")
        return "agent_password_file", d / "uav0.password", "one non-empty line"
    raise AssertionError(kind)


@pytest.mark.parametrize("kind", ["missing_ca", "garbage_certificate", "not_pem_key", "someone_elses_key",
                                  "users_file_a_directory", "malformed_users_file", "empty_password"])
def test_a_bad_security_file_is_a_config_error_before_anything_opens(tmp_path, monkeypatch, kind):
    monkeypatch.chdir(tmp_path)
    assert certs_main(["--out", "certs", "--uavs", "3"]) == 0
    port = free_port()
    cfg = shipped_on(tmp_path, port)
    mission = load_mission(cfg)
    key, path, says = _break(kind, tmp_path / "certs")
    rel = os.path.relpath(path, tmp_path)
    who = (lambda: FleetClient(cfg, 0)) if key == "agent_password_file" else (lambda: Coordinator(cfg, mission))
    with pytest.raises(ConfigError, match=rf"\[security\] {key}: '{rel}' .*{says}.*ewr certs --out certs"):
        who()
    if key == "ca_certificate":   # the CA is the agents' too
        with pytest.raises(ConfigError, match=rf"{key}: '{rel}' not found"):
            FleetClient(cfg, 0)
    assert _port_is_free(port) and not (tmp_path / "ledger.sqlite").exists()   # nothing opened, nothing written


def test_the_coordinator_without_certificates_exits_2_naming_the_file_and_the_fix(tmp_path):
    p = subprocess.run([sys.executable, "-m", "agent.cli.main", "coordinator", "--ledger", str(tmp_path / "l.sqlite"),
                        "--duration-s", "0.2", "--table-period-s", "0"], cwd=tmp_path, env=ENV, capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 2, p.stdout + p.stderr
    assert "[security] ca_certificate: 'certs/ca.pem' not found" in p.stderr
    assert "'ewr certs --out certs --uavs N'" in p.stderr and "--insecure" in p.stderr
    assert "Traceback" not in p.stderr and not (tmp_path / "l.sqlite").exists()



def test_the_agent_with_a_missing_key_exits_2_before_any_link(tmp_path):
    """``ewr agent --fleet configs/fleet.toml`` whose UAV key is missing: a configuration error (exit 2) naming the
    key's path and the fix, before the vehicle link or a Zenoh session opens (no preflight, no failsafe)."""
    assert certs_main(["--out", str(tmp_path / "certs"), "--uavs", "3"]) == 0
    (tmp_path / "certs" / "uav0.key").unlink()
    p = subprocess.run([sys.executable, "-m", "agent.cli.main", "agent", "--fleet",
                        str(REPO / "configs" / "fleet.toml"),
                        "--check", "--mavlink", f"udpin:127.0.0.1:{free_port()}", "--connect-timeout-s", "1"],
                       cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2, p.stdout + p.stderr
    assert "[security] agent_private_key: 'certs/uav0.key' not found" in p.stderr
    assert "'ewr certs --out certs --uavs N'" in p.stderr and "Traceback" not in p.stderr
