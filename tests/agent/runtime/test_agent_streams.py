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
from agent.config import AgentConfig, LinkParams
from tests.agent.runtime.simproc import running_sim

UNKNOWN_ID = 12345   # no such stream on the vehicle: SET_MESSAGE_INTERVAL answered UNSUPPORTED


async def _sync(tmp_path, port, plan, drop_msg_id=None):
    cfg = AgentConfig(link=LinkParams(heartbeat_timeout_s=2.0, stream_timeout_s=2.0),
                      flight_log=str(tmp_path / "flight.jsonl"))
    t_in = t_out = None
    if drop_msg_id is not None:   # a relay that never delivers that message (a stream that does not arrive)
        from pymavlink.dialects.v20 import ardupilotmega as mav

        from tests.agent.runtime.test_agent_failsafe import _relay

        def drop(data):
            try:
                return any(m.get_msgId() == drop_msg_id for m in mav.MAVLink(None).parse_buffer(data) or [])
            except Exception:
                return False
        _, t_in, t_out = await _relay(port, drop)
        port = t_in.get_extra_info("sockname")[1]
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
        for t in (t_in, t_out):
            if t is not None:
                t.close()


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


@pytest.mark.timeout(120)
def test_a_stream_that_never_arrives_is_requested_once_more_then_reported(tmp_path):
    """VFR_HUD (74) is accepted but never delivered (a relay drops it): re-requested once, then 'missing'
    (optional: the flight goes on); the same for GLOBAL_POSITION_INT (needed) is a preflight error."""
    with running_sim(duration_s=3600) as port:
        a, err = asyncio.run(_sync(tmp_path, port, agent_mod.STREAMS_COMMON, drop_msg_id=74))
    assert err is None and a.streams[74] == "missing" and a.streams[33] == "ok"
    log = [json.loads(x) for x in (tmp_path / "flight.jsonl").read_text().splitlines()]
    miss = [r for r in log if r["event"] == "stream_missing"]
    assert [m["retry"] for m in miss] == [True, False] and all(m["msg_ids"] == [74] for m in miss)
    with running_sim(duration_s=3600) as port:
        a, err = asyncio.run(_sync(tmp_path, port, agent_mod.STREAMS_COMMON, drop_msg_id=33))
    assert err is not None and "[33] requested twice and never arrived" in str(err)
