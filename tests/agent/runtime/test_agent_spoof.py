"""Issue 13.1: ~750 unsigned BATTERY_STATUS frames claiming the vehicle's sysid and 0 %, sent to the agent's
port from another socket while it flies sim_bridge. The agent must keep flying the real vehicle, never
answer the spoofer, and count every dropped frame; once without signing (the address lock stops them) and
once with MAVLink 2 signing required on both ends."""

from __future__ import annotations

import asyncio
import json
import os
import socket
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from agent.adapters.toml_config import load_model_params
from agent.runtime.agent import Agent
from agent.config import AgentConfig, FailsafeParams, FlightParams, LinkParams, ScenarioParams
from tests.agent.runtime.simproc import running_sim

N_SPOOF = 750


async def _fly_and_spoof(tmp_path, port, link: LinkParams):
    cfg = AgentConfig(link=link, flight=FlightParams(converge_timeout_s=120.0),
                      failsafe=FailsafeParams(touchdown_hold_s=1.0),   # 1 s, not 3: the landing, not its rule
                      scenario=ScenarioParams(max_sorties=1, customers=6, seed=4),   # 0.77 km out, not 2.6
                      flight_log=str(tmp_path / "flight.jsonl"))
    agent = Agent(cfg, load_model_params(), f"udpout:127.0.0.1:{port}")
    spoofer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    spoofer.bind(("127.0.0.1", 0))
    spoofer.setblocking(False)
    fake = mav.MAVLink(None, srcSystem=link.vehicle_sysid, srcComponent=link.vehicle_compid)
    state = {"sent": 0, "armed_alt_m": None, "heard_back": 0}

    async def spoof():
        while not (agent.view.armed and agent.view.rel_alt_m >= 10.0):
            await asyncio.sleep(0.05)
        state["armed_alt_m"] = agent.view.rel_alt_m
        addr = agent.link.local_address
        for i in range(N_SPOOF):
            f = mav.MAVLink_battery_status_message(0, 0, 1, 2500, [11100] + [65535] * 9, 500, -1, -1, 0).pack(fake)
            fake.seq = (fake.seq + 1) % 256
            spoofer.sendto(f, addr)
            state["sent"] += 1
            if i % 10 == 9:
                await asyncio.sleep(0.002)   # paced so that loopback buffers drop nothing
                # ... and at most 50 ahead of what the agent has read: UDP drops what a full socket buffer cannot
                # take, and a loaded machine stalls the agent's loop (730 of 750 counted once under load)
                t_wait = time.monotonic() + 10.0
                while (state["sent"] - agent.link.stats.rejected["wrong_address"] > 50
                       and time.monotonic() < t_wait):
                    await asyncio.sleep(0.01)
        for _ in range(40):                  # does the agent talk to the spoofer? (it must not)
            try:
                while spoofer.recv(2048):
                    state["heard_back"] += 1
            except BlockingIOError:
                pass
            await asyncio.sleep(0.05)

    task = asyncio.create_task(spoof())
    try:
        results = await asyncio.wait_for(agent.run(connect_timeout_s=20.0), timeout=240.0)
    finally:
        task.cancel()
        spoofer.close()
    return agent, results, state


@pytest.mark.timeout(300)
@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_750_spoofed_battery_frames_do_not_end_the_flight(tmp_path, signed):
    extra, link = (), LinkParams(heartbeat_timeout_s=2.0)
    if signed:
        key = tmp_path / "signing.key"
        key.write_text(os.urandom(32).hex() + "\n")
        extra = ("--signing-key", str(key))
        link = LinkParams(heartbeat_timeout_s=2.0, signing_key_file=str(key), require_signing=True)
    with running_sim(duration_s=2 * 3600, extra=extra) as port:
        agent, results, state = asyncio.run(_fly_and_spoof(tmp_path, port, link))
    assert state["sent"] == N_SPOOF and state["armed_alt_m"] is not None
    assert state["heard_back"] == 0, "the agent sent frames to the spoofer"
    assert len(results) == 1 and results[0]["outcome"] in ("success", "safe_abort"), results
    assert results[0]["battery_pct"] > 0
    rej = agent.link.stats.rejected
    assert rej["wrong_address"] == N_SPOOF, dict(rej)
    events = [json.loads(x)["event"] for x in (tmp_path / "flight.jsonl").read_text().splitlines()]
    assert events[-1] == "end" and "failsafe" not in events
