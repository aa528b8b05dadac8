"""The agent flies sim_bridge over TCP (the transport ArduPilot SITL serves on 5760): a byte stream, frames
reassembled across reads, the same locked link."""

from __future__ import annotations

import asyncio
import json

import pytest

from agent.adapters.toml_config import load_model_params
from agent.runtime.agent import Agent
from agent.config import AgentConfig, FailsafeParams, FlightParams, LinkParams, ScenarioParams
from tests.agent.runtime.simproc import running_sim

CLOSE = dict(customers=6, seed=4)   # UAV 0's first customer 0.77 km out: the transport is tested, not the distance


@pytest.mark.timeout(300)
def test_a_sortie_over_tcp(tmp_path):
    with running_sim(duration_s=2 * 3600, extra=("--listen", "tcp:127.0.0.1:0"), want="tcp") as port:
        cfg = AgentConfig(link=LinkParams(heartbeat_timeout_s=2.0), flight=FlightParams(converge_timeout_s=120.0),
                          scenario=ScenarioParams(max_sorties=1, **CLOSE), flight_log=str(tmp_path / "flight.jsonl"),
                          failsafe=FailsafeParams(touchdown_hold_s=1.0))   # 1 s, not 3: the landing, not its rule
        agent = Agent(cfg, load_model_params(), f"tcp:127.0.0.1:{port}")
        results = asyncio.run(asyncio.wait_for(agent.run(connect_timeout_s=20.0), 240.0))
    assert agent.link.kind == "tcp" and agent.link.tcp_client.connects >= 1
    assert len(results) == 1 and results[0]["outcome"] in ("success", "safe_abort") and not agent.failsafe_reasons
    assert agent.link.stats.rx_frames > 1000
    log = [json.loads(x) for x in (tmp_path / "flight.jsonl").read_text().splitlines()]
    assert log[-1]["event"] == "end" and log[-1]["streams"]["33"] == "ok"
