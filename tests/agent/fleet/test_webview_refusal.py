"""A sortie refused at launch shows as refused, with its reason and its certified margin, in the coordinator's
status and the fleet view: a real agent flying sim_bridge (a subprocess, MAVLink over loopback UDP) in a 12 m/s
wind that no first edge can certify (calm after three minutes, so the landed copter may disarm), joined to a
real coordinator over Zenoh (tcp/127.0.0.1). Before the fix the status said ``outbound_loaded`` for the whole
refused sortie."""

from __future__ import annotations

import asyncio
import dataclasses
import re
import socket
import subprocess
import sys
import time

import pytest

from agent.adapters.toml_config import REPO_ROOT, load_model_params
from agent.core.scenario import generate_scenario
from agent.fleet.client import FleetClient
from agent.fleet.config import loopback_config
from agent.fleet.coordinator import Coordinator, mission_from_scenario
from agent.fleet.webview import FleetView, format_table
from agent.runtime.agent import Agent
from agent.config import AgentConfig, FlightParams, LinkParams, ScenarioParams
from agent.runtime.status_line import status_text
from agent.runtime.warmup import prewarm
from bench.winds import KT_PER_M_S, PROFILE_30M, write_sim_config, write_wind_log

SPEEDUP = 40.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.timeout(180)
def test_a_sortie_refused_at_launch_shows_as_refused_with_its_reason(tmp_path):
    kt = 12.0 / PROFILE_30M * KT_PER_M_S                      # 12 m/s at 30 m against a 12 m/s airframe, then calm
    log = write_wind_log(tmp_path / "wind.csv", kt, 2.0, 3, 106.0)   # (from minute 3: the copter may disarm)
    simcfg = write_sim_config(tmp_path / "sim.toml", 12.0)
    sc = generate_scenario(10, 3, seed=0)
    params = load_model_params()
    cfg = AgentConfig(link=LinkParams(vehicle_sysid=1), flight=FlightParams(converge_timeout_s=120.0),
                      scenario=ScenarioParams(customers=10, uavs=3, seed=0, uav_index=0, max_sorties=1),
                      flight_log=str(tmp_path / "flight.jsonl"))
    prewarm(cfg, params)
    fcfg = loopback_config(_free_port(), ledger_path=tmp_path / "ledger.sqlite")
    fcfg = dataclasses.replace(fcfg, mission=dataclasses.replace(fcfg.mission, time_scale=SPEEDUP))
    sim = subprocess.Popen([sys.executable, "-m", "sim_bridge", "--listen", "udp:127.0.0.1:0", "--speedup",
                            str(SPEEDUP), "--duration-s", str(4 * 3600), "--seed", "3", "--profile", "ardupilot",
                            "--wind-log", str(log), "--config", str(simcfg)],
                           cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    t_sim = time.monotonic()
    seen: list[dict] = []

    async def fly():
        co = await Coordinator(fcfg, mission_from_scenario(sc, "refuse-1"),
                               mission_clock=lambda: (time.monotonic() - t_sim) * SPEEDUP).start()
        view = FleetView(lambda: co, scenario=sc)
        client = await FleetClient(fcfg, 0).start()
        try:
            line = sim.stdout.readline()
            port = re.search(r"udp:127\.0\.0\.1:(\d+)", line).group(1)
            agent = Agent(cfg, params, f"udpout:127.0.0.1:{port}", fleet=client, scenario=sc)
            task = asyncio.create_task(agent.run(connect_timeout_s=30.0))
            while not task.done():
                await asyncio.sleep(0.1)
                st = view.sample()
                seen.append(dict(st["uavs"][0], table=format_table(st), line=status_text(agent)))
            results = task.result()
            await asyncio.sleep(1.0)                      # the last status and the abort event reach the coordinator
            return results, view.sample(), co.status[0], list(co.handed_back)
        finally:
            await client.stop()
            await co.stop()

    try:
        results, final, last_status, handed = asyncio.run(asyncio.wait_for(fly(), 150.0))
    finally:
        sim.terminate()
        sim.communicate(timeout=10)
    assert results and results[0]["outcome"] == "safe_abort" and not results[0]["delivered"]
    refused = [u for u in seen if u["phase"] == "refused"]
    assert refused, sorted({u["phase"] for u in seen})
    # its certified margin: the return decision's (hold and land at the depot), not 0.0
    assert all(u["margin_wh"] is not None and u["margin_wh"] > 1.0 for u in refused), [u["margin_wh"] for u in refused]
    assert all(u["need_wh"] == pytest.approx(u["e_rem_wh"] - u["margin_wh"], abs=0.02) for u in refused)
    # never shown as flying out after the refusal
    first = next(i for i, u in enumerate(seen) if u["phase"] == "refused")
    assert not [u for u in seen[first:] if u["phase"] == "outbound_loaded"]
    ev = final["uavs"][0]["last_event"]
    assert ev["kind"] == "refused" and ev["reason"].startswith("not certifiable at launch: "), ev
    assert last_status.phase == "refused"
    assert "refused: not certifiable at launch" in format_table(final)
    assert final["deliveries"]["counts"]["aborted"] == 1 and final["deliveries"]["delivered"] == 0
    # which check refused, in the agent's status line and the ledger's reason (issue 20 item 5): in a 12 m/s
    # wind against a 12 m/s airframe no first edge survives the filter or its eps_W disk; the same words in both
    lines = [u["line"] for u in seen if "refused: " in u["line"]]
    assert lines, seen[-1]["line"]
    said = re.search(r"refused: ((filter|margin|lookahead): [^|]*\bedge \d+ [^|]*?)( \| wind|$)", lines[-1])
    assert said, lines[-1]
    assert ev["reason"].startswith("not certifiable at launch: ") and f"[{said.group(1)}]" in ev["reason"], ev
    # recourse: the refusal is handed back; UAV 0 is the only live UAV, so the truck takes it
    assert len(handed) == 1 and handed[0][1:3] == (0, None), handed
    assert ev["reason"].endswith("; handed back to the truck"), ev
