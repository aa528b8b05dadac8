"""Agent.read_params against a real sim_bridge (``ardupilot`` profile) over loopback UDP: PARAM_REQUEST_READ
by name, PARAM_VALUE matched by param_id, bounded retries when an answer is lost, an unknown name is None."""

from __future__ import annotations

import asyncio
import json
import time

import pytest

from agent.adapters.mavlink_link import open_link
from agent.adapters.toml_config import load_model_params
from agent.runtime.agent import Agent
from agent.config import AgentConfig, LinkParams
from tests.agent.runtime.simproc import running_sim


async def _read(tmp_path, port, names, timeout_s, drop_first_param_values=0):
    from pymavlink.dialects.v20 import ardupilotmega as mav

    from tests.agent.runtime.test_agent_failsafe import _relay

    dropped = {"n": 0}

    def drop(data):   # lose the first N PARAM_VALUE frames from the vehicle (an answer lost on the link)
        try:
            msgs = mav.MAVLink(None).parse_buffer(data) or []
        except Exception:
            return False
        if any(m.get_type() == "PARAM_VALUE" for m in msgs) and dropped["n"] < drop_first_param_values:
            dropped["n"] += 1
            return True
        return False

    _, t_in, t_out = await _relay(port, drop)
    port = t_in.get_extra_info("sockname")[1]
    cfg = AgentConfig(link=LinkParams(heartbeat_timeout_s=2.0, command_retries=3),
                      flight_log=str(tmp_path / "flight.jsonl"))
    a = Agent(cfg, load_model_params(), f"udpout:127.0.0.1:{port}")
    a._tick = asyncio.Event()
    a.link = await open_link(a.mavlink_spec, a.on_message, source_system=1, target_system=1, target_component=1)
    hb = asyncio.create_task(a.heartbeat_task())
    try:
        await a.wait_for(a.link_alive, 20.0, "HEARTBEAT")
        t0 = time.monotonic()
        got = await a.read_params(names, timeout_s)
        return got, time.monotonic() - t0, dropped["n"]
    finally:
        hb.cancel()
        a.link.close()
        a.log.close()
        t_in.close()
        t_out.close()


@pytest.mark.timeout(120)
def test_read_params_by_name_retries_a_lost_answer_and_an_unknown_name_is_none(tmp_path):
    with running_sim(duration_s=3600, extra=("--profile", "ardupilot")) as port:
        got, dt, dropped = asyncio.run(_read(tmp_path, port, ["WPNAV_SPEED", "BATT_CAPACITY", "NO_SUCH_PARAM"],
                                             4.0, drop_first_param_values=1))
    assert dropped == 1                                   # one answer was lost: a retry round got it
    assert got["WPNAV_SPEED"] is not None and 50.0 <= got["WPNAV_SPEED"] <= 5000.0   # cm/s
    assert got["BATT_CAPACITY"] is not None and got["BATT_CAPACITY"] > 1000.0       # mAh
    assert got["NO_SUCH_PARAM"] is None                  # never answered: None, not an error
    assert dt <= 4.5                                      # bounded by timeout_s
    log = [json.loads(x) for x in (tmp_path / "flight.jsonl").read_text().splitlines()]
    assert any(r["event"] == "params_read" and r["values"]["NO_SUCH_PARAM"] is None for r in log)
