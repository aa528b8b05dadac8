"""``ewr bench agent``: decision latency of the companion agent, telemetry arrival -> command sent, and the
longest event-loop stall.

Runs sim_bridge (subprocess, loopback UDP, accelerated) and the agent on the paper's largest
scenario (100 customers, 12 UAVs, 352 nodes, 3486 edges). For every en-route decision it measures
the wall time from the arrival of the GLOBAL_POSITION_INT that completed the previous edge to the
COMMAND_INT (DO_REPOSITION) leaving the socket: estimator query, per-edge wind, EWR step, command
packing. Reference in the same run: the planner's own time per decision. Target: p99 <= 20 ms.

Loop stalls: a task sleeps 5 ms for the whole run and records each overshoot (target: never > 20 ms).
The kernels are warmed before the loop starts, as ``ewr agent`` does (``warm_up_s``). ``--cold`` first
runs the same benchmark in a subprocess with an empty numba cache (a fresh install: everything is
compiled during the warm-up); ``--no-warm`` skips the warm-up so the first decision compiles in the
loop (the behaviour before the warm start, for comparison).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from agent.config import AgentConfig, FlightParams, ScenarioParams
from agent.adapters.toml_config import REPO_ROOT, load_model_params


def _run_once(args) -> dict:
    from agent.runtime.agent import Agent
    from agent.runtime.warmup import prewarm

    sim = subprocess.Popen([sys.executable, "-m", "sim_bridge", "--listen", "udp:127.0.0.1:0", "--speedup",
                            str(args.speedup), "--duration-s", "20000", "--seed", "1"],
                           cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        line = sim.stdout.readline()
        m = re.search(r"udp:127\.0\.0\.1:(\d+)", line)
        if not m:
            raise RuntimeError(f"sim_bridge did not report its port: {line!r}")
        with tempfile.TemporaryDirectory() as d:
            cfg = AgentConfig(scenario=ScenarioParams(customers=100, uavs=12, seed=0, uav_index=0,
                                                      max_sorties=args.sorties),
                              flight=FlightParams(launch=args.launch),
                              flight_log=str(Path(d) / "flight.jsonl"))
            params = load_model_params()
            t0 = time.perf_counter()
            if not args.no_warm:
                prewarm(cfg, params)           # before the loop, as `ewr agent` does
            warm_s = time.perf_counter() - t0
            agent = Agent(cfg, params, f"udpout:127.0.0.1:{m.group(1)}")
            if args.no_warm:
                async def no_warm_up():
                    return 0.0
                agent.warm_up = no_warm_up
            results = asyncio.run(agent.run(connect_timeout_s=20.0))
            recs = [json.loads(x) for x in Path(cfg.flight_log).read_text().splitlines()]
            plan = [r["plan_ms"] for r in recs if r["event"] == "decision"]
    finally:
        sim.terminate()
        sim.wait(timeout=10)
        sim.stdout.close()
    lat = np.array(agent.latencies_ms)
    pl = np.array(plan)
    loop = agent.stall.report()
    row = {"nodes": agent.graph.n_nodes, "edges": agent.graph.n_edges, "decisions": int(lat.size),
           "latency_ms_p50": float(np.percentile(lat, 50)) if lat.size else None,
           "latency_ms_p99": float(np.percentile(lat, 99)) if lat.size else None,
           "latency_ms_max": float(lat.max()) if lat.size else None,
           "planner_ms_median": float(np.median(pl)) if pl.size else None,
           "warm_up_s": round(warm_s, 3), "loop_max_stall_ms": loop["max_stall_ms"],
           "loop_max_stall_before_link_ms": loop["earlier_phases_max_stall_ms"].get("start"),
           "loop_max_busy_stall_ms": loop["max_busy_stall_ms"], "loop_busy_stalls_over_20ms": loop["busy_stalls_over_limit"],
           "loop_stalls_over_20ms": loop["stalls_over_limit"], "warmed": not args.no_warm,
           "numba_cache_dir": os.environ.get("NUMBA_CACHE_DIR", "(default: beside the sources)"),
           "sorties": results, "failsafes": agent.failsafe_reasons, "target_p99_ms": 20.0}
    row["latency_over_planner"] = (row["latency_ms_p50"] / row["planner_ms_median"]) if lat.size and pl.size else None
    return row


def _print(row: dict, label: str) -> None:
    lat = (f"p50 {row['latency_ms_p50']:.2f} ms, p99 {row['latency_ms_p99']:.2f} ms, max {row['latency_ms_max']:.2f} ms "
           f"(target p99 <= 20 ms: {'met' if row['latency_ms_p99'] <= 20 else 'NOT met'}); planner alone median "
           f"{row['planner_ms_median']:.2f} ms (p50 latency / planner = {row['latency_over_planner']:.1f})"
           if row["decisions"] else "no en-route decision")
    print(f"[{label}] agent decision latency on {row['nodes']} nodes / {row['edges']} edges, {row['decisions']} "
          f"decisions: {lat}")
    print(f"[{label}] warm-up before the loop {row['warm_up_s']:.2f} s; longest event-loop stall with the link "
          f"open {row['loop_max_stall_ms']:.1f} ms, {row['loop_stalls_over_20ms']} over 20 ms "
          f"(target: none: {'met' if row['loop_stalls_over_20ms'] == 0 else 'NOT met'}); before the link "
          f"{row['loop_max_stall_before_link_ms']} ms; of it computing in the loop thread (not waiting for a "
          f"CPU): longest {row['loop_max_busy_stall_ms']:.1f} ms, {row['loop_busy_stalls_over_20ms']} over 20 ms")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ewr bench agent", description=__doc__.split("\n\n")[0])
    ap.add_argument("--speedup", type=float, default=20.0)
    ap.add_argument("--sorties", type=int, default=2)
    ap.add_argument("--launch", choices=("airborne", "ground"), default="airborne")
    ap.add_argument("--cold", action="store_true", help="also run once with an empty numba cache (fresh install)")
    ap.add_argument("--no-warm", action="store_true", help="skip the warm-up (first decision compiles in the loop)")
    ap.add_argument("--json", metavar="PATH")
    ap.add_argument("--_child-json", dest="child_json", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    rows = {}
    if args.cold and not args.child_json:
        with tempfile.TemporaryDirectory() as cache, tempfile.TemporaryDirectory() as out:
            child = [sys.executable, "-m", "agent.cli.main", "bench", "agent", "--speedup", str(args.speedup), "--sorties",
                     str(args.sorties), "--launch", args.launch, "--_child-json", str(Path(out) / "cold.json")]
            if args.no_warm:
                child.append("--no-warm")
            r = subprocess.run(child, cwd=REPO_ROOT, env=dict(os.environ, NUMBA_CACHE_DIR=cache))
            if r.returncode != 0:
                print("ewr bench agent: the cold run failed", file=sys.stderr)
                return 1
            rows["cold"] = json.loads((Path(out) / "cold.json").read_text())
            _print(rows["cold"], "cold: empty numba cache")
    try:
        rows["warm"] = _run_once(args)
    except RuntimeError as exc:
        print(f"ewr bench agent: {exc}", file=sys.stderr)
        return 2
    if args.child_json:
        Path(args.child_json).write_text(json.dumps(rows["warm"], indent=2))
        return 0
    _print(rows["warm"], "warm: numba cache on disk" + (", no warm-up" if args.no_warm else ""))
    if args.json:
        Path(args.json).write_text(json.dumps(rows if args.cold else rows["warm"], indent=2))
    return 0
