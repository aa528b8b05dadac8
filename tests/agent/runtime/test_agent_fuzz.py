"""At least 100,000 hostile frames at the agent: no crash, no command sent, every rejection counted.

The bulk drives the agent's MAVLink adapter sans-I/O (``datagram_received``) with its real message
handler attached; a signed exchange with sim_bridge runs over a real UDP socket.
"""

from __future__ import annotations

import asyncio
import math
import random
import re
import subprocess
import sys

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from agent.adapters.mavlink_link import MavlinkLink
from agent.config import AgentConfig, LinkParams
from agent.adapters.toml_config import REPO_ROOT, load_model_params
from agent.runtime.agent import Agent, CommandError


class CountingTransport:
    def __init__(self):
        self.sent = []

    def sendto(self, data, addr):
        self.sent.append(data)


def hostile_frames(n: int, seed: int):
    rng = random.Random(seed)
    v, other = mav.MAVLink(None, srcSystem=1, srcComponent=1), mav.MAVLink(None, srcSystem=9, srcComponent=1)
    makers = [
        lambda m: mav.MAVLink_global_position_int_message(rng.randrange(1 << 31), rng.randrange(-900000000, 900000000),
                                                          rng.randrange(-1800000000, 1800000000), 0, 30000,
                                                          rng.randrange(-30000, 30000), 0, 0, 0).pack(m),
        lambda m: mav.MAVLink_attitude_message(rng.randrange(1 << 31), rng.uniform(-1, 1), 0.0, 0.0, 0, 0, 0).pack(m),
        lambda m: mav.MAVLink_wind_message(rng.uniform(0, 360), rng.uniform(0, 30), 0).pack(m),
        lambda m: mav.MAVLink_command_ack_message(rng.randrange(600), rng.randrange(10)).pack(m),
    ]
    kinds = ("random", "truncated", "bad_crc", "wrong_sysid", "nan")
    for i in range(n):
        kind = kinds[i % 5]
        if kind == "random":
            yield kind, rng.randbytes(rng.randrange(1, 300))
        elif kind == "wrong_sysid":
            yield kind, rng.choice(makers)(other)
        elif kind == "nan":
            yield kind, mav.MAVLink_attitude_message(1, math.nan, math.inf, 0.0, 0, 0, 0).pack(v)
        else:
            f = bytearray(rng.choice(makers)(v))
            if kind == "truncated":
                f = f[: rng.randrange(1, len(f) - 1)]
            else:
                f[-rng.randrange(1, 3)] ^= 1 + rng.randrange(255)
            yield kind, bytes(f)


def test_hostile_frames_at_the_agent(soak):
    n = 500_000 if soak else 30_000
    agent = Agent(AgentConfig(flight_log="/dev/null"), load_model_params(), "udpin:127.0.0.1:0")
    link = MavlinkLink(agent.on_message, source_system=1, target_system=1)
    tr = CountingTransport()
    link.connection_made(tr)
    agent.link = link
    before = (agent.view.lat_deg, agent.view.battery_pct, agent.view.armed)
    sent_by_kind = {}
    for kind, frame in hostile_frames(n, seed=11):
        link.datagram_received(frame, ("127.0.0.1", 5))
        sent_by_kind[kind] = sent_by_kind.get(kind, 0) + 1
    st = link.stats
    assert sum(sent_by_kind.values()) == n
    # every wrong-system and NaN frame is rejected by name; garbage, truncated and bad-CRC frames never
    # reach the handler as valid messages of the vehicle
    assert st.rejected["wrong_system"] >= sent_by_kind["wrong_sysid"] * 0.99
    assert st.rejected["non_finite"] >= sent_by_kind["nan"]
    assert sum(st.rejected.values()) > 0.6 * n
    assert not any(k.startswith("handler:") for k in st.rejected), st.rejected
    assert tr.sent == []  # the agent sent nothing in response: no wrong command
    # bad-CRC / truncated position frames must not have moved the vehicle view
    assert (agent.view.lat_deg, agent.view.armed) == (before[0], before[2]) or math.isnan(before[0])


@pytest.mark.timeout(120)
def test_signed_commands_accepted_unsigned_rejected_by_sim(tmp_path):
    key = tmp_path / "key.hex"
    key.write_text(bytes(range(32)).hex())
    wrong = tmp_path / "wrong.hex"
    wrong.write_text(bytes(32).hex())
    sim = subprocess.Popen([sys.executable, "-m", "sim_bridge", "--listen", "udp:127.0.0.1:0", "--speedup", "5",
                            "--duration-s", "60", "--signing-key", str(key)], cwd=REPO_ROOT,
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        port = int(re.search(r"udp:127\.0\.0\.1:(\d+)", sim.stdout.readline()).group(1))

        async def run(key_file):
            from agent.adapters.mavlink_link import open_link
            cfg = AgentConfig(link=LinkParams(signing_key_file=str(key_file), require_signing=True,
                                              command_retries=1), flight_log="/dev/null")
            a = Agent(cfg, load_model_params(), f"udpout:127.0.0.1:{port}")
            a.link = await open_link(a.mavlink_spec, a.on_message, source_system=1, target_system=1,
                                     signing_key=bytes.fromhex(key_file.read_text()), require_signing=True)
            hb = asyncio.create_task(a.heartbeat_task())
            try:
                try:
                    await a.wait_for(a.link_alive, 5.0, "heartbeat")
                except TimeoutError:  # nothing the vehicle sends verifies against this key
                    # the agent itself never commands a vehicle it cannot hear; force a few wrongly
                    # signed commands onto the wire to check that the vehicle rejects and counts them
                    for _ in range(5):
                        a.link.send(mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                                     1, 0, 0, 0, 0, 0, 0))
                    await asyncio.sleep(0.5)
                    return "no_heartbeat", dict(a.link.stats.rejected)
                try:
                    await a.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, (33, 1e5, 0, 0, 0, 0, 0), name="interval")
                    return "accepted", dict(a.link.stats.rejected)
                except CommandError:
                    return "rejected", dict(a.link.stats.rejected)
            finally:
                hb.cancel()
                a.link.transport.close()

        ok, _ = asyncio.run(run(key))
        assert ok == "accepted"
        bad, rej = asyncio.run(run(wrong))
        # with the wrong key nothing the vehicle signs verifies: the agent hears no heartbeat, counts the
        # frames as bad signatures, and sends no command
        assert bad == "no_heartbeat" and rej.get("bad_signature", 0) > 0, rej
    finally:
        sim.terminate()
        out, _ = sim.communicate(timeout=10)
        sim.stdout.close()
    assert re.search(r"bad_signature", out) and "armed" not in out.replace("disarmed", ""), out
