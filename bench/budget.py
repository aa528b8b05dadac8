"""``ewr bench budget``: which check of the certificate refuses EWR's sorties on a campaign's own worlds, term by term.

Flies the main experiment's trials (``TrialSpec("main", ...)``: the same scenario, log, start, turbulence and
autopilot as ``ewr campaign --only main``; default ``configs/climate.toml``) with each method and prints each
method's outcome per trial (S success, F return failure, a safe abort), R_succ and R_fail. For EWR it reads the
decision trace (``run_mission(trace=True)``, whose ``terms`` are :func:`agent.core.explain.decision_terms`) and
tallies, per sortie, the first decision that did not fly on toward the customer by the check that decided it
(``filter``: the out-edge closest to passing, by how many m/s; ``margin``: the per-edge rule, E_ret infinite when
no certifiable return exists from the customer; ``lookahead``: the need against E_rem), with the wind budget at
the UAV (the shared radius, the estimator's eps_W) and, for the energy checks, the lookahead's need split into the
route's nominal energy, its dE_W, the return from the customer and the fixed terms.

``--scale-shared S`` / ``--scale-own O`` are a counterfactual for measurement only: each decision's shared radius
and each edge's own radius (structure function and age) multiplied by S and O in this process (never a config
key: the budget is calibrated with ``ewr bench coverage``). They tell how many missions a term is worth.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import math
import statistics
import sys
from typing import Any

OUTCOME = {"success": "S", "return_failure": "F", "safe_abort": "a"}


def _breakdown(ctx, obs, edge: int) -> dict | None:
    """The lookahead need of flying ``edge`` split: route E and dE_W (cost-to-go route), return, fixed terms."""
    from agent.core.graph import follow

    g, m, goal = ctx.graph, ctx.params.margin, obs.goal
    st = ctx.state(obs.payload_kg)
    _, hop = ctx.cost_to_go("ewr_cost", st.cost, goal, obs.payload_kg)
    path = follow(hop, int(g.dst[edge]), g.n_nodes)
    if path[-1] != goal:
        return None
    route = [edge] + [g.edge_id(a, b) for a, b in zip(path[:-1], path[1:])]
    pay = ctx.return_payload_kg(obs.payload_kg, at_customer=True)
    sr = ctx.state(pay)
    rp = ctx.return_plan("robust", sr.robust_energy_wh, sr.duration_max_s, pay, sigma_wh=sr.sigma_e_wh)
    return {"route_E_wh": float(sum(st.energy_wh[k] for k in route)),
            "route_dE_W_wh": float(sum(st.de_w_wh[k] for k in route)),
            "return_wh": float(rp.e_ret_wh[goal]),
            "fixed_wh": float(ctx.drop_wh(obs.payload_kg, goal) + ctx.floor_wh + m.alpha_b * obs.soc_error_wh)}


def _install(scale_shared: float, scale_own: float) -> None:
    """Hooks of this process only: the breakdown in the trace, the counterfactual radius scale."""
    import numpy as np

    from agent.core import explain
    import agent.core.planners.fleet as fleet
    from sim_bridge.experiments import fast_mission as fm

    orig_terms = explain.decision_terms

    def terms(ctx, obs, d, estimate=None):
        out = orig_terms(ctx, obs, d, estimate)
        if out.get("check") in ("lookahead", "margin") and out.get("edge") and obs.goal is not None:
            out["breakdown"] = _breakdown(ctx, obs, out["edge"]["edge"])
        return out

    fm.decision_terms = terms
    if scale_shared == 1.0 and scale_own == 1.0:
        return
    orig_local = fleet.local_edge_wind

    def local(*a, **k):
        w = orig_local(*a, **k)
        sh = float(w.eps_shared_m_s)
        own = np.asarray(w.eps_m_s, dtype=float) - sh
        return dataclasses.replace(w, eps_m_s=scale_shared * sh + scale_own * own, eps_shared_m_s=scale_shared * sh)

    fleet.local_edge_wind = local


def refusals(trace: list[dict]) -> list[dict]:
    """Per sortie, its first decision that did not fly on toward the customer (``check`` not admissible or
    returning), with its terms."""
    out, seen = [], set()
    for d in trace:
        t = d.get("terms") or {}
        if t.get("check") in (None, "admissible", "returning") or (d["uav"], d["sortie"]) in seen:
            continue
        seen.add((d["uav"], d["sortie"]))
        out.append({"uav": d["uav"], "sortie": d["sortie"], "t_s": d["t_s"], "check": t["check"],
                    "e_rem_wh": d["e_rem_wh"], "true_speed_m_s": math.hypot(*d["true_ne"]), **t})
    return out


def run(cfg_path: str, trials: int, budget: float, methods: list[str]) -> list[dict]:
    from sim_bridge.experiments import fast_mission as fm
    from sim_bridge.experiments.campaign import trial as T
    from sim_bridge.experiments.campaign.config import TrialSpec, load_campaign_config

    cfg = load_campaign_config(cfg_path)
    ctx = T.WorkerContext.load(cfg)
    T.init_context(ctx, single_thread=True)
    rows = []
    for i in range(trials):
        for meth in methods:
            spec = TrialSpec("main", meth, budget, math.nan, cfg.campaign.customers, cfg.uavs, i)
            setup, ws, _ = T._setup(cfg, spec, ctx)
            c2, method = T.with_claim(cfg, meth)
            r = fm.run_mission(setup, method, T._params_for(c2, spec), c2.sim, c2.estimator, c2.fidelity,
                               agent=c2.agent, trace=meth == "EWR")
            rows.append({"trial": i, "method": meth, "log": ws["log_file"], "outcome": r.outcome,
                         "refusals": refusals(r.trace or []) if meth == "EWR" else []})
    return rows


def _med(xs: list[float]) -> str:
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    return f"{statistics.median(xs):.2f}" if xs else "-"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ewr bench budget", description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="configs/climate.toml")
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--budget", type=float, default=100.0, help="B, %% of E_max (default 100)")
    ap.add_argument("--methods", default="EWR,Clairvoyant-EWR,Online-Replan")
    ap.add_argument("--scale-shared", type=float, default=1.0, help="counterfactual only (module docstring)")
    ap.add_argument("--scale-own", type=float, default=1.0, help="counterfactual only (module docstring)")
    ap.add_argument("--list", action="store_true", help="print every refusal")
    args = ap.parse_args(argv)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    if args.trials < 1 or not methods or args.scale_shared < 0 or args.scale_own < 0:
        print("ewr bench budget: --trials >= 1, a method, scales >= 0", file=sys.stderr)
        return 2
    _install(args.scale_shared, args.scale_own)
    rows = run(args.config, args.trials, args.budget, methods)
    print(f"ewr bench budget: {args.config}, trials 0-{args.trials - 1}, B = {args.budget:g}"
          + ("" if args.scale_shared == args.scale_own == 1.0 else
             f", COUNTERFACTUAL radius scale shared {args.scale_shared:g} own {args.scale_own:g}"))
    for m in methods:
        o = [r["outcome"] for r in rows if r["method"] == m]
        print(f"  {m:16s} {''.join(OUTCOME.get(x, '?') for x in o)}  R_succ {100 * o.count('success') / len(o):5.1f} %"
              f"  R_fail {100 * o.count('return_failure') / len(o):5.1f} %")
    refs: list[dict[str, Any]] = [dict(x, trial=r["trial"], log=r["log"]) for r in rows for x in r["refusals"]]
    by = collections.defaultdict(list)
    for x in refs:
        by[x["check"]].append(x)
    print(f"  EWR refusals (first per sortie): {len(refs)}")
    for check, xs in sorted(by.items(), key=lambda kv: -len(kv[1])):
        w = [x.get("wind") or {} for x in xs]
        line = (f"    {check:9s} {len(xs):3d}  true |W| median {_med([x['true_speed_m_s'] for x in xs])} m/s, shared "
                f"radius {_med([v.get('eps_shared_m_s') for v in w])}, estimator eps_W {_med([v.get('eps_estimator_m_s') for v in w])}")
        if check == "filter":
            line += f", excess {_med([x.get('filter_excess_m_s') for x in xs])} m/s"
        else:
            bd = [x["breakdown"] for x in xs if x.get("breakdown")]
            inf_ret = sum(1 for b in bd if not math.isfinite(b["return_wh"]))
            line += (f", route E {_med([b['route_E_wh'] for b in bd])} + dE_W {_med([b['route_dE_W_wh'] for b in bd])}"
                     f" + return {_med([b['return_wh'] for b in bd])} + fixed {_med([b['fixed_wh'] for b in bd])} Wh"
                     f" (return not certifiable: {inf_ret} of {len(bd)})")
        print(line)
    if args.list:
        for x in refs:
            bd = x.get("breakdown") or {}
            print(f"    trial {x['trial']:3d} {x['log'][:28]:28s} uav {x['uav']} sortie {x['sortie']} {x['check']:9s} "
                  f"|W| {x['true_speed_m_s']:.1f} shared {x['wind'].get('eps_shared_m_s')} "
                  + " ".join(f"{k} {v:.1f}" for k, v in bd.items()))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
