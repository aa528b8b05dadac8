"""``ewr mission``: fly one delivery scenario with EWR, the six baselines and the clairvoyant reference.

Default: the paper's smallest scalability scenario (10 customers, 2 UAVs, 42 nodes, 186 edges, seed 0)
under the shipped Cleveland ASOS log of the 2010-10-26 Midwest storm, from 72 h into the log, replayed
in physical time (``--speedup 1``). Every method flies the campaign's engine
(:func:`sim_bridge.experiments.fast_mission.run_mission`): vehicle physics, synthesized MAVLink telemetry,
the real wind estimator and the one sortie driver the agent flies. Prints one row per method and writes
``summary.json`` (per method and UAV) and ``margins.csv`` (every decision's feasibility margin) to
``--out`` (default ``out/mission``).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import sys
from pathlib import Path

from agent.adapters.toml_config import CONFIG_DIR, load_model_params, load_sections
from agent.core.planners import PLANNERS
from agent.core.scenario import generate_scenario
from sim_bridge.params import DEFAULT_SIM_CONFIG, SimConfig, load_sim_config
from sim_bridge.wind.logs import read_wind_log

DEFAULT_LOG = "iem_asos_CLE_2010-10-23_28_storm.csv"
DEFAULT_ESTIMATOR_CONFIG = CONFIG_DIR / "estimator.toml"


def default_wind_log() -> Path:
    from sim_bridge.wind.data import storm_log

    return storm_log()   # the public storm log, read in place from the shared data folder


def _estimator_params(path: Path | None, confidence: float):
    from agent.core.estimation.params import SECTIONS, EstimatorParams, sim_bridge_params

    path = path or (DEFAULT_ESTIMATOR_CONFIG if DEFAULT_ESTIMATOR_CONFIG.exists() else None)
    base = EstimatorParams.from_sections(load_sections(path, SECTIONS), confidence) if path else \
        EstimatorParams(confidence=confidence)
    # the simulated airframe is sim_bridge's own vehicle, whose drag the estimator may know exactly
    return sim_bridge_params(base) if not base.drag.enabled else base


def main(argv: list[str] | None = None) -> int:
    from sim_bridge.experiments.fast_mission import CLAIRVOYANT, FidelityParams, MissionSetup, run_mission

    methods_all = list(PLANNERS) + [CLAIRVOYANT]
    ap = argparse.ArgumentParser(prog="ewr mission", description=__doc__.split("\n\n")[0])
    ap.add_argument("--wind-log", type=Path, default=None, help=f"wind log (default: {DEFAULT_LOG} of the shared data folder)")
    ap.add_argument("--config", type=Path, default=None, help="UAV/planner config (default configs/uav.toml)")
    ap.add_argument("--sim-config", type=Path, default=None, help="simulator config (default configs/sim.toml)")
    ap.add_argument("--estimator-config", type=Path, default=None, help="estimator config (default configs/estimator.toml)")
    ap.add_argument("--customers", type=int, default=10)
    ap.add_argument("--uavs", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--battery", type=float, default=100.0, help="battery budget B in %% of E_max (100 or 50)")
    ap.add_argument("--start-offset-h", type=float, default=72.0, help="where in the log the mission starts")
    ap.add_argument("--speedup", type=float, default=1.0,
                    help="log seconds replayed per simulated second (1 = physical time; >1 is a stress test)")
    ap.add_argument("--autopilot", choices=("ardupilot", "px4"), default="ardupilot",
                    help="which autopilot wind report the estimator fuses (WIND or WIND_COV)")
    ap.add_argument("--methods", default="all", help=f"comma list of methods or 'all' ({', '.join(methods_all)})")
    ap.add_argument("--out", type=Path, default=Path("out/mission"))
    ap.add_argument("--lenient", action="store_true", help="skip malformed wind-log rows (reported)")
    args = ap.parse_args(argv)

    methods = methods_all if args.methods == "all" else [m.strip() for m in args.methods.split(",")]
    for m in methods:
        if m not in methods_all:
            print(f"ewr mission: unknown method {m!r}; expected one of {methods_all}", file=sys.stderr)
            return 2
    if not (0.0 < args.battery <= 100.0):
        print(f"ewr mission: --battery {args.battery:g} must be in (0, 100]", file=sys.stderr)
        return 2
    params = load_model_params(args.config)
    sim = load_sim_config(args.sim_config) if (args.sim_config or DEFAULT_SIM_CONFIG.exists()) else SimConfig()
    est = _estimator_params(args.estimator_config, params.planner.confidence)
    log_path = args.wind_log or default_wind_log()
    series = read_wind_log(log_path, lenient=args.lenient)
    sc = generate_scenario(args.customers, args.uavs, seed=args.seed)
    setup = MissionSetup(sc, series, args.start_offset_h * 3600.0, args.speedup, args.seed, args.autopilot,
                         args.battery)
    fid = FidelityParams()
    battery_wh = params.uav.battery_capacity_wh * args.battery / 100.0
    print(f"scenario: {sc}")
    print(f"wind log: {log_path.name} ({series.station}, {len(series)} reports), from +{args.start_offset_h:g} h "
          f"at {args.speedup:g}x; battery B = {args.battery:g} ({battery_wh:g} Wh); estimator fuses {args.autopilot}")
    print(f"{'method':<16} {'outcome':<15} {'delivered':>9} {'energy Wh':>10} {'M_min Wh':>9} {'ms/step':>8}")
    args.out.mkdir(parents=True, exist_ok=True)
    summary = {"scenario": repr(sc), "wind_log": str(log_path), "battery_pct": args.battery, "seed": args.seed,
               "speedup": args.speedup, "autopilot": args.autopilot, "methods": {}}
    with (args.out / "margins.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["method", "uav", "t_s", "margin_wh"])
        for m in methods:
            r = run_mission(setup, m, params, sim, est, fid, trace=True)
            print(f"{m:<16} {r.outcome:<15} {r.deliveries:>4}/{r.assigned:<4} {r.energy_used_wh:>10.1f} "
                  f"{_f(r.m_min_wh):>9} {r.planning_ms_mean:>8.2f}", flush=True)
            for tr in r.trace or []:
                mg = tr["margin_wh"]
                w.writerow([m, tr["uav"], f"{tr['t_s']:.1f}", f"{mg:.3f}" if math.isfinite(mg) else ""])
            d = dataclasses.asdict(r)
            for k in ("trace", "track"):
                d.pop(k)
            summary["methods"][m] = _clean(d)
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"wrote {args.out / 'summary.json'} and {args.out / 'margins.csv'}")
    return 0


def _f(x: float) -> str:
    return f"{x:.2f}" if math.isfinite(x) else "-"


def _clean(o):
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, list):
        return [_clean(v) for v in o]
    return o
