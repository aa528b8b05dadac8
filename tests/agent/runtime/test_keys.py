"""``ewr keys``: key generation (0600, never overwritten silently) and SETUP_SIGNING provisioning over a real
UDP link to a pymavlink autopilot endpoint, and to sim_bridge when it handles SETUP_SIGNING."""

from __future__ import annotations

import asyncio
import socket
import stat
import threading
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from agent.adapters.mavlink_link import load_signing_key, signing_timestamp_now
from agent.cli.keys import generate_key_file, main as keys_main, provision
from agent.core.errors import ConfigError
from tests.agent.runtime.simproc import running_sim


def test_generate_writes_a_0600_hex_key_and_refuses_to_overwrite(tmp_path, capsys):
    path = tmp_path / "keys" / "uav1.key"
    assert keys_main(["generate", "--out", str(path)]) == 0
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    key = load_signing_key(path)
    assert len(key) == 32 and path.read_text().strip() == key.hex()
    out = capsys.readouterr().out
    assert "fingerprint" in out and key.hex() not in out        # never printed
    with pytest.raises(ConfigError, match="already exists"):
        keys_main(["generate", "--out", str(path)])
    path.chmod(0o644)
    assert keys_main(["generate", "--out", str(path), "--force"]) == 0
    assert stat.S_IMODE(path.stat().st_mode) == 0o600 and load_signing_key(path) != key
    assert generate_key_file(tmp_path / "b.key") != generate_key_file(tmp_path / "c.key")


class MiniAutopilot(threading.Thread):
    """A pymavlink autopilot endpoint on UDP 127.0.0.1: heartbeats at 10 Hz to whoever talks to it; on
    SETUP_SIGNING it installs the key and signs everything after (as ArduPilot does)."""

    def __init__(self):
        super().__init__(daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.port = self.sock.getsockname()[1]
        self.mav = mav.MAVLink(None, srcSystem=1, srcComponent=1)
        self.peer = None
        self.key = None
        self.stop = threading.Event()
        self.base_mode = 81
        self.autopilot = mav.MAV_AUTOPILOT_ARDUPILOTMEGA
        self.received = []                  # (command, param1, param2, param3) of every command
        self.commands = []                  # (command, result) answered
        self.answer = lambda command: mav.MAV_RESULT_ACCEPTED

    def run(self):
        last = 0.0
        while not self.stop.is_set():
            try:
                data, addr = self.sock.recvfrom(2048)
                self.peer = addr
                for m in self.mav.parse_buffer(data) or []:
                    if m.get_type() == "SETUP_SIGNING" and m.target_system == 1:
                        self.key = bytes(m.secret_key)
                        self.mav.signing.secret_key = self.key
                        self.mav.signing.sign_outgoing = True
                        self.mav.signing.link_id = 0
                        self.mav.signing.timestamp = max(m.initial_timestamp, signing_timestamp_now())
                    elif m.get_type() in ("COMMAND_LONG", "COMMAND_INT") and m.target_system == 1:
                        result = self.answer(m.command)
                        self.received.append((m.command, m.param1, m.param2, m.param3))
                        self.commands.append((m.command, result))
                        # addressed to the requester, as both recorded autopilots do
                        ack = mav.MAVLink_command_ack_message(m.command, result, 0, 0, m.get_srcSystem(),
                                                              m.get_srcComponent())
                        self.sock.sendto(ack.pack(self.mav), addr)
            except socket.timeout:
                pass
            if self.peer and time.monotonic() - last > 0.1:
                last = time.monotonic()
                self.sock.sendto(mav.MAVLink_heartbeat_message(2, self.autopilot, self.base_mode, 4, 3, 3).pack(self.mav), self.peer)
        self.sock.close()


def test_provision_sends_setup_signing_until_the_autopilot_signs_with_the_key(tmp_path):
    ap = MiniAutopilot()
    ap.start()
    try:
        key = generate_key_file(tmp_path / "k")
        r = asyncio.run(provision(f"udpout:127.0.0.1:{ap.port}", key, timeout_s=5.0))
    finally:
        ap.stop.set()
        ap.join(2)
    assert ap.key == key
    assert r["heard_vehicle"] and r["signed_heartbeat"] and r["setup_signing_sent"] >= 1


def test_provision_reports_an_autopilot_that_never_signs(tmp_path, capsys):
    ap = MiniAutopilot()
    ap.mav.parse_buffer = lambda data: []        # ignores everything, SETUP_SIGNING included
    ap.start()
    try:
        key_path = tmp_path / "k"
        generate_key_file(key_path)
        rc = keys_main(["provision", "--key", str(key_path), "--mavlink", f"udpout:127.0.0.1:{ap.port}",
                        "--timeout-s", "1.5"])
    finally:
        ap.stop.set()
        ap.join(2)
    assert rc == 1 and "did not start signing" in capsys.readouterr().err


@pytest.mark.timeout(60)
def test_provision_sim_bridge(tmp_path):
    key = generate_key_file(tmp_path / "k")
    with running_sim(duration_s=600, speedup=5.0) as port:
        r = asyncio.run(provision(f"udpout:127.0.0.1:{port}", key, timeout_s=4.0))
    assert r["heard_vehicle"]
    if not r["signed_heartbeat"]:
        pytest.skip("this sim_bridge does not handle SETUP_SIGNING yet")
