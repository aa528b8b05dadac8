"""``ewr bench winds``: the companion agent's outcome per wind against sim_bridge's ``ardupilot`` profile.

For each wind speed, sim_bridge (a real subprocess, loopback UDP, accelerated) replays a synthetic ASOS log
of a steady wind (from ``--dir-from`` degrees; ``--calm-kt`` until ``--ramp-min`` minutes, then the wind:
a wind that rises after the launch), and the agent flies one sortie of the default scenario. The airframe
holds ``--airspeed`` m/s at most (sim_bridge's WPNAV_SPEED and speed limit; the agent plans with
min(WPNAV_SPEED, V_A)). The speeds are at the cruise altitude (30 m): the log's 10 m value is the speed
divided by the power-law profile factor (30/10)^(1/7) of configs/sim.toml. Per wind: the sortie outcome,
delivered or not, the divert decision, the failsafe, E_rem at landing, whether the vehicle is on the ground
and disarmed (ArduCopter's land detector refuses the disarm while the wind near the ground is strong: the agent
retries, then leaves it to the autopilot, never forces it), and whether ``ewr replay`` reproduces every decision.

    python -m bench.winds --winds 5,10,12            # or: ewr bench winds --winds 5,10,12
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

from agent.adapters.toml_config import REPO_ROOT

KT_PER_M_S = 1.0 / 0.514444
PROFILE_30M = 3.0 ** (1.0 / 7.0)    # configs/sim.toml [wind_profile] power law, 10 m -> 30 m


def write_wind_log(path: Path, kt_before: float, kt_after: float, ramp_min: int, dir_from_deg: float) -> Path:
    """An IEM ASOS CSV, one row a minute for two hours: ``kt_before`` until minute ``ramp_min``, then ``kt_after``."""
    rows = ["station,valid,tmpc,dwpc,drct,sknt,mslp,p01m"]
    for m in range(120):
        kt = kt_before if m < ramp_min else kt_after
        rows.append(f"TST,2020-01-01 {m // 60:02d}:{m % 60:02d},10.0,5.0,{dir_from_deg:.2f},{kt:.2f},1013.0,M")
    path.write_text("\n".join(rows) + "\n")
    return path


def write_sim_config(path: Path, airspeed_m_s: float) -> Path:
    """sim_bridge's truth: an airframe that holds ``airspeed_m_s`` at most; a steady wind (no turbulence, gusts
    or spatial structure)."""
    path.write_text(f"[vehicle]\nairspeed_m_s = {airspeed_m_s}\nmax_airspeed_m_s = {airspeed_m_s}\n"
                    "[turbulence]\nenabled = false\n[gusts]\nenabled = false\n[spatial]\nenabled = false\n")
    return path


def fly_wind_case(out: Path, kt_before: float, kt_after: float, *, ramp_min: int = 6, dir_from_deg: float = 106.0,
                  airspeed_m_s: float = 8.0, speedup: float = 40.0, uav_index: int = 0, timeout_s: float = 240.0):
    """One sortie of the default scenario's UAV ``uav_index`` in that wind (knots at 10 m); returns (agent,
    results, flight-log records). Files go to ``out``."""
    from agent.adapters.toml_config import load_model_params
    from agent.runtime.agent import Agent
    from agent.config import AgentConfig, FlightParams, LinkParams, ScenarioParams
    from agent.runtime.warmup import prewarm

    out.mkdir(parents=True, exist_ok=True)
    log = write_wind_log(out / "wind.csv", kt_before, kt_after, ramp_min, dir_from_deg)
    simcfg = write_sim_config(out / "sim.toml", airspeed_m_s)
    flight_log = out / "flight.jsonl"
    flight_log.unlink(missing_ok=True)
    extra = ("--profile", "ardupilot", "--wind-log", str(log), "--config", str(simcfg))
    cfg = AgentConfig(link=LinkParams(heartbeat_timeout_s=2.0), flight=FlightParams(converge_timeout_s=120.0),
                      scenario=ScenarioParams(max_sorties=1, uav_index=uav_index), flight_log=str(flight_log))
    params = load_model_params()
    prewarm(cfg, params)    # the kernels compiled before the simulated clock starts: the launch is on time
    sim = subprocess.Popen([sys.executable, "-m", "sim_bridge", "--listen", "udp:127.0.0.1:0", "--speedup",
                            str(speedup), "--duration-s", str(4 * 3600), "--seed", "3", *extra],
                           cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        line = sim.stdout.readline()
        m = re.search(r"udp:127\.0\.0\.1:(\d+)", line)
        if not m:
            raise RuntimeError(f"sim_bridge did not report its port: {line!r}")
        agent = Agent(cfg, params, f"udpout:127.0.0.1:{m.group(1)}")
        results = asyncio.run(asyncio.wait_for(agent.run(connect_timeout_s=20.0), timeout_s))
    finally:
        sim.terminate()
        try:
            sim.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            sim.kill()
            sim.communicate(timeout=10)
    return agent, results, [json.loads(x) for x in flight_log.read_text().splitlines()]


def case_row(wind_m_s: float, agent, results, log, flight_log: Path) -> dict:
    from agent.cli.replay import replay

    r = results[0] if results else {}
    dv = next((x for x in log if x["event"] == "divert"), None)
    n, diffs = replay(flight_log, None, None)
    v = agent.view
    return {"wind_m_s": wind_m_s, "outcome": r.get("outcome", "none"), "delivered": bool(r.get("delivered")),
            "divert": None if dv is None else dv["action"], "failsafe": agent.failsafe_reasons[0] if agent.failsafe_reasons
            else None, "energy_at_landing_wh": round(agent.energy_now().e_rem_wh, 1),
            "on_ground": bool(v.rel_alt_m <= agent.cfg.flight.land_alt_m), "disarmed": not v.armed,
            "disarm_refused": agent.counters.get("disarm_refused", 0),
            "landed_node": r.get("landed_node"), "decisions": n, "replay_exact": not diffs, "exit_code": agent.exit_code}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ewr bench winds", description=__doc__.split("\n\n")[0])
    ap.add_argument("--winds", default="5,10,12", help="wind speeds at 30 m (m/s), comma-separated")
    ap.add_argument("--dir-from", type=float, default=106.0, help="wind direction (from, deg)")
    ap.add_argument("--calm-kt", type=float, default=2.0, help="wind (kt at 10 m) before the ramp")
    ap.add_argument("--ramp-min", type=int, default=0, help="minute of the log the wind steps up (0: from the start)")
    ap.add_argument("--airspeed", type=float, default=12.0, help="airspeed the simulated airframe holds at most (m/s)")
    ap.add_argument("--speedup", type=float, default=40.0)
    ap.add_argument("--uav-index", type=int, default=0, help="which UAV of the default scenario flies its first customer")
    ap.add_argument("--json", metavar="PATH")
    args = ap.parse_args(argv)
    try:
        winds = [float(w) for w in args.winds.split(",") if w.strip()]
    except ValueError:
        print(f"ewr bench winds: --winds {args.winds!r}: expected comma-separated numbers", file=sys.stderr)
        return 2
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for w in winds:
            out = Path(d) / f"w{w:g}"
            kt = w / PROFILE_30M * KT_PER_M_S
            agent, results, log = fly_wind_case(out, args.calm_kt, kt, ramp_min=args.ramp_min,
                                                dir_from_deg=args.dir_from, airspeed_m_s=args.airspeed,
                                                speedup=args.speedup, uav_index=args.uav_index)
            rows.append(case_row(w, agent, results, log, out / "flight.jsonl"))
            print(json.dumps(rows[-1]), flush=True)
    print(f"\nwind from {args.dir_from:g} deg{f' after {args.ramp_min} min of {args.calm_kt:g} kt' if args.ramp_min else ''}, "
          f"airframe holds {args.airspeed:g} m/s, sim_bridge ardupilot profile, {args.speedup:g}x\n")
    print("| wind at 30 m (m/s) | outcome | delivered | divert | failsafe | E_rem at landing (Wh) | on ground | disarmed "
          "(refused disarms) | replay exact (decisions) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['wind_m_s']:g} | {r['outcome']} | {r['delivered']} | {r['divert'] or '-'} | {r['failsafe'] or '-'} "
              f"| {r['energy_at_landing_wh']} | {r['on_ground']} | {r['disarmed']} ({r['disarm_refused']}) "
              f"| {r['replay_exact']} ({r['decisions']}) |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    # a vehicle left armed on the ground is the autopilot's land detector refusing the disarm (never forced)
    return 0 if all(r["on_ground"] and r["replay_exact"] for r in rows) else 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
