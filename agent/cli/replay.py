"""``ewr replay LOG``: re-run the pure planning core on a flight log and compare every decision.

Each ``decision`` record holds the planner's inputs (observation, wind estimate, UAV position,
previous estimate; with a coordinator, the truck windows it used); the core is deterministic, so
replaying them in order with a fresh planner must reproduce every decision exactly. Exit 0 if all
match, 1 (listing the first differences) otherwise.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import sys
from pathlib import Path

from agent.core.errors import InputError


def replay(log_path: Path, agent_config=None, model_config=None, explain=None) -> tuple[int, list[str]]:
    from agent.config import load_agent_config
    from agent.adapters.toml_config import load_model_params
    from agent.core.planners import EWRPlanner
    from agent.core.scenario import generate_scenario
    from agent.core.step import UavObservation, graph_and_windows
    from agent.adapters.toml_config import load_fleet_wind_params
    from agent.core.pipeline import decision_inputs, step_context
    from agent.runtime.sortie_host import windows_from_record

    cfg = load_agent_config(agent_config)
    params = load_model_params(model_config)
    sp = {"customers": cfg.scenario.customers, "uavs": cfg.scenario.uavs, "seed": cfg.scenario.seed}
    with log_path.open() as fh:  # the flight's own scenario, from its start record, wins over the config
        for line in fh:
            if '"event": "start"' in line:
                sp = json.loads(line).get("scenario", sp)
                break
    sc = generate_scenario(int(sp["customers"]), int(sp["uavs"]), seed=int(sp["seed"]))
    graph, windows = graph_and_windows(sc)
    planner = EWRPlanner()
    n, diffs = 0, []
    prev_wind = None
    for lineno, line in enumerate(log_path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as exc:
            raise InputError(f"{log_path} line {lineno}: not JSON ({exc.msg}); a truncated last line means the "
                             f"flight ended mid-write") from None
        ev = rec.get("event")
        if ev == "sortie_start" or ev == "delivered":
            planner.start_leg(int(rec["uav"]))
            continue
        if ev != "decision":
            continue
        n += 1
        obs = UavObservation(**rec["obs"])
        p = params   # the V_A the agent planned with (min of the autopilot's cruise speed and the model's; a divert's)
        if rec.get("airspeed_m_s") is not None and rec["airspeed_m_s"] != params.uav.airspeed_m_s:
            p = dataclasses.replace(params, uav=dataclasses.replace(params.uav, airspeed_m_s=float(rec["airspeed_m_s"])))
        fleet_obs = rec.get("fleet_obs")
        # W_hat_t-: a fleet decision's is the previous decision's per-edge mean (the agent keeps it so)
        prev = prev_wind if fleet_obs is not None and prev_wind is not None else rec.get("prev_mean")
        wind = decision_inputs(graph, p, rec["estimate"], rec["uav_ne_m"], cfg.wind_map, prev, fleet_obs=fleet_obs,
                               fleet_params=load_fleet_wind_params() if fleet_obs is not None else None)
        prev_wind = wind.mean_ne_m_s
        win = windows_from_record(rec["windows"]) if rec.get("windows") else windows   # the truck's, as flown
        ctx = step_context(graph, p, obs.t_s, wind, win, obs.energy_rem_wh)
        if explain is not None:
            before = copy.deepcopy(planner)
        d = planner.decide(ctx, obs)
        if explain is not None:
            explain(lineno, rec, _explained(before, graph, p, obs, wind, win, d, rec))
        got = {"edge": d.edge, "returning": d.returning, "target": d.target, "path": list(d.path), "reason": d.reason}
        if got != rec["decision"]:
            diffs.append(f"line {lineno} (t={obs.t_s:.1f} s): logged {rec['decision']} replayed {got}")
    return n, diffs


def _explained(planner, graph, p, obs, wind, win, d, rec) -> dict:
    """The decision's terms (agent.core.explain) and the smallest wind change (a factor on the estimated mean
    wind) that would flip it, rebuilt with the core on a copy of the planner's state before the decision."""
    from agent.core.explain import decision_terms, flip_wind_scale
    from agent.core.pipeline import step_context

    terms = decision_terms(step_context(graph, p, obs.t_s, wind, win, obs.energy_rem_wh), obs, d, rec["estimate"])
    if obs.goal is None:
        return terms

    def flies(s: float) -> bool:
        w = dataclasses.replace(wind, mean_ne_m_s=wind.mean_ne_m_s * s)
        dd = copy.deepcopy(planner).decide(step_context(graph, p, obs.t_s, w, win, obs.energy_rem_wh), obs)
        return dd.edge is not None and not dd.returning

    terms["flip_wind_scale"] = flip_wind_scale(flies, admitted=d.edge is not None and not d.returning)
    return terms


def _print_explained(lineno: int, rec: dict, t: dict) -> None:
    e = t.get("edge") or {}
    print(f"line {lineno} t={rec['obs']['t_s']:.1f} s node {rec['obs']['node']} -> {rec['decision']['reason']!r}: "
          f"check {t['check']}")
    w = t["wind"]
    print("  wind: " + ", ".join(f"{k} {v}" for k, v in w.items()))
    if e:
        print("  edge: " + ", ".join(f"{k} {v}" for k, v in e.items()))
    for k in ("filter_excess_m_s", "lookahead_need_wh", "flip_energy_wh", "flip_wind_scale"):
        if k in t:
            print(f"  {k}: {t[k]}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ewr replay", description=__doc__.split("\n\n")[0])
    ap.add_argument("log", type=Path)
    ap.add_argument("--config", type=Path, default=None, help="agent config the flight used")
    ap.add_argument("--model-config", type=Path, default=None)
    ap.add_argument("--explain", action="store_true",
                    help="print every decision's terms (which check decided, term by term) and the smallest change "
                         "that flips it: energy (Wh) and a factor on the estimated mean wind")
    args = ap.parse_args(argv)
    n, diffs = replay(args.log, args.config, args.model_config, explain=_print_explained if args.explain else None)
    if diffs:
        print(f"{len(diffs)} of {n} decisions differ:")
        for d in diffs[:20]:
            print("  " + d)
        return 1
    print(f"all {n} decisions reproduced exactly")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
