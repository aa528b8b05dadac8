"""``ewr bench agent``: decision latency of the companion agent, telemetry arrival -> command sent.

Runs sim_bridge (subprocess, loopback UDP, accelerated) and the agent on the paper's largest
scenario (100 customers, 12 UAVs, 352 nodes, 3486 edges). For every en-route decision it measures
the wall time from the arrival of the GLOBAL_POSITION_INT that completed the previous edge to the
COMMAND_INT (DO_REPOSITION) leaving the socket: estimator query, per-edge wind, EWR step, command
packing. Reference in the same run: the planner's own time per decision. Target: p99 <= 20 ms.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from agent.runtime.config import AgentConfig, ScenarioParams
from agent.adapters.toml_config import REPO_ROOT, load_model_params


def main(argv: list[str] | None = None) -> int:
    from agent.runtime.agent import Agent

    ap = argparse.ArgumentParser(prog="ewr bench agent", description=__doc__.split("\n\n")[0])
    ap.add_argument("--speedup", type=float, default=20.0)
    ap.add_argument("--sorties", type=int, default=2)
    ap.add_argument("--json", metavar="PATH")
    args = ap.parse_args(argv)
    sim = subprocess.Popen([sys.executable, "-m", "sim_bridge", "--listen", "udp:127.0.0.1:0", "--speedup",
                            str(args.speedup), "--duration-s", "20000", "--seed", "1"],
                           cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        line = sim.stdout.readline()
        m = re.search(r"udp:127\.0\.0\.1:(\d+)", line)
        if not m:
            print(f"ewr bench agent: sim_bridge did not report its port: {line!r}", file=sys.stderr)
            return 2
        with tempfile.TemporaryDirectory() as d:
            cfg = AgentConfig(scenario=ScenarioParams(customers=100, uavs=12, seed=0, uav_index=0,
                                                      max_sorties=args.sorties),
                              flight_log=str(Path(d) / "flight.jsonl"))
            agent = Agent(cfg, load_model_params(), f"udpout:127.0.0.1:{m.group(1)}")
            results = asyncio.run(agent.run(connect_timeout_s=20.0))
            plan = [json.loads(x)["plan_ms"] for x in Path(cfg.flight_log).read_text().splitlines()
                    if '"event": "decision"' in x]
    finally:
        sim.terminate()
        sim.wait(timeout=10)
        sim.stdout.close()
    lat = np.array(agent.latencies_ms)
    pl = np.array(plan)
    row = {"nodes": agent.graph.n_nodes, "edges": agent.graph.n_edges, "decisions": int(lat.size),
           "latency_ms_p50": float(np.percentile(lat, 50)) if lat.size else None,
           "latency_ms_p99": float(np.percentile(lat, 99)) if lat.size else None,
           "latency_ms_max": float(lat.max()) if lat.size else None,
           "planner_ms_median": float(np.median(pl)) if pl.size else None,
           "sorties": results, "target_p99_ms": 20.0}
    row["latency_over_planner"] = (row["latency_ms_p50"] / row["planner_ms_median"]) if lat.size and pl.size else None
    print(f"agent decision latency on {row['nodes']} nodes / {row['edges']} edges, {row['decisions']} decisions: "
          f"p50 {row['latency_ms_p50']:.2f} ms, p99 {row['latency_ms_p99']:.2f} ms, max {row['latency_ms_max']:.2f} ms "
          f"(target p99 <= 20 ms: {'met' if row['latency_ms_p99'] <= 20 else 'NOT met'}); "
          f"planner alone median {row['planner_ms_median']:.2f} ms (p50 latency / planner = "
          f"{row['latency_over_planner']:.1f})")
    if args.json:
        Path(args.json).write_text(json.dumps(row, indent=2))
    return 0
