"""``ewr coordinator`` as a process: SIGTERM and SIGINT stop it cleanly (summary printed, ledger closed and
unlocked, exit 0); a second one on the same ledger file refuses to start with a clear error."""

from __future__ import annotations

import json
import signal
import subprocess
import sys

import pytest

from agent.adapters.ledger import Ledger
from tests.agent.fleet.test_zenoh_fleet import free_port
from tests.paths import REPO


def _coordinator(ledger, port, *extra):
    return subprocess.Popen([sys.executable, "-m", "agent.cli.main", "coordinator", "--ledger", str(ledger),
                             "--listen", f"tcp/127.0.0.1:{port}", "--insecure", "--table-period-s", "0",
                             *extra],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_coordinator_stops_cleanly_on_a_signal_and_is_the_only_writer(tmp_path, sig):
    ledger = tmp_path / "ledger.sqlite"
    co = _coordinator(ledger, free_port(), "--json", str(tmp_path / "summary.json"))
    try:
        assert co.stdout.readline().startswith("coordinator: fleet 'ewr'")
        if sig == signal.SIGTERM:
            _second_refuses(ledger, co.pid)
        co.send_signal(sig)
        out, err = co.communicate(timeout=30)
    finally:
        if co.poll() is None:
            co.kill()
            co.communicate(timeout=10)
    assert co.returncode == 0, err
    assert "Traceback" not in err and json.loads((tmp_path / "summary.json").read_text())["epoch"] == 1
    assert '"epoch": 1' in out
    with Ledger(ledger) as led:   # closed and unlocked; the refused start took no epoch
        assert led.get_meta("epoch") == "1"


def _second_refuses(ledger, pid: int) -> None:
    second = subprocess.run([sys.executable, "-m", "agent.cli.main", "coordinator", "--ledger", str(ledger),
                             "--listen", f"tcp/127.0.0.1:{free_port()}", "--insecure", "--duration-s", "1"],
                            cwd=REPO, capture_output=True, text=True, timeout=60)
    assert second.returncode == 2, second.stdout + second.stderr
    assert f"ewr coordinator: error: {ledger}: the ledger is in use by another coordinator (pid {pid} on host " \
        in second.stderr and ", started 20" in second.stderr


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_standalone_router_stops_cleanly_on_a_signal(tmp_path, sig):
    import time

    import zenoh

    port = free_port()
    r = subprocess.Popen([sys.executable, "-m", "agent.adapters.zenoh_link", "--listen", f"tcp/127.0.0.1:{port}"],
                         cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        conf.insert_json5("connect/timeout_ms", "20000")
        with zenoh.open(conf) as s:  # the router is up (a client session opens only with its router)
            assert list(s.info.routers_zid())
        time.sleep(0.2)
        r.send_signal(sig)
        out, err = r.communicate(timeout=30)
    finally:
        if r.poll() is None:
            r.kill()
            r.communicate(timeout=10)
    assert r.returncode == 0 and "Traceback" not in err, err


def test_standalone_router_with_certs_needs_the_files(tmp_path):
    p = subprocess.run([sys.executable, "-m", "agent.adapters.zenoh_link", "--listen", "tls/127.0.0.1:1",
                        "--certs", str(tmp_path)], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    assert "missing ca.pem, coordinator.pem, coordinator.key, acl.json5, users.txt" in p.stderr, p.stderr
