"""Connection against sim_bridge: the autopilot is identified, streams are requested after a STANDBY heartbeat
and checked to arrive; a refused optional stream is logged and flown without, a refused needed one is a
clear preflight error."""

from __future__ import annotations

import asyncio
import json

import pytest

import agent.runtime.agent as agent_mod
from agent.adapters.mavlink_link import open_link
from agent.adapters.toml_config import load_model_params
from agent.runtime.agent import Agent, CommandError
from agent.runtime.config import AgentConfig, LinkParams
from tests.agent.runtime.simproc import running_sim

UNKNOWN_ID = 12345   # no such stream on the vehicle: SET_MESSAGE_INTERVAL answered UNSUPPORTED


async def _sync(tmp_path, port, plan):
    cfg = AgentConfig(link=LinkParams(heartbeat_timeout_s=2.0, stream_timeout_s=2.0),
                      flight_log=str(tmp_path / "flight.jsonl"))
    a = Agent(cfg, load_model_params(), f"udpout:127.0.0.1:{port}")
    a._tick = asyncio.Event()
    a.link = await open_link(a.mavlink_spec, a.on_message, source_system=1, target_system=1, target_component=1)
    hb = asyncio.create_task(a.heartbeat_task())
    saved = dict(agent_mod.STREAMS_BY_AUTOPILOT)
    agent_mod.STREAMS_BY_AUTOPILOT["ardupilot"] = plan
    try:
        await a.sync_vehicle(20.0)
        return a, None
    except CommandError as exc:
        return a, exc
    finally:
        agent_mod.STREAMS_BY_AUTOPILOT.clear()
        agent_mod.STREAMS_BY_AUTOPILOT.update(saved)
        hb.cancel()
        a.link.close()
        a.log.close()


@pytest.mark.timeout(120)
def test_a_refused_optional_stream_is_logged_and_the_rest_is_checked_to_arrive(tmp_path):
    plan = agent_mod.STREAMS_COMMON + ((UNKNOWN_ID, 2, False),)
    with running_sim(duration_s=3600) as port:
        a, err = asyncio.run(_sync(tmp_path, port, plan))
    assert err is None
    assert a.streams[UNKNOWN_ID] == "refused"
    assert all(a.streams[i] == "ok" for i, _, _ in agent_mod.STREAMS_COMMON), a.streams
    log = [json.loads(x) for x in (tmp_path / "flight.jsonl").read_text().splitlines()]
    assert any(r["event"] == "stream_refused" and r["msg_id"] == UNKNOWN_ID for r in log)
    ap = next(r for r in log if r["event"] == "autopilot")
    assert ap["autopilot"] == "ardupilot" and ap["flight_sw_version"]
    assert a.view.home is not None and a.view.t_s > 0


@pytest.mark.timeout(120)
def test_a_refused_needed_stream_is_a_clear_preflight_error(tmp_path):
    plan = ((UNKNOWN_ID, 2, True),) + agent_mod.STREAMS_COMMON
    with running_sim(duration_s=3600) as port:
        a, err = asyncio.run(_sync(tmp_path, port, plan))
    assert err is not None and f"set_message_interval({UNKNOWN_ID})" in str(err)
