"""``ewr bench lambda``: does EWR's risk sensitivity lambda (c = E + lambda U, eq. ber_edge_cost) change its choices?

Flies the lambda experiment's worlds (the first ``--trials`` main worlds at each [lambda_sensitivity] budget:
the same scenario, log, offset, turbulence and autopilot as ``ewr campaign --only lambda``; the default
config ``configs/paper.toml``) with EWR at the base lambda (uav.toml's lambda_risk unless ``--base-lambda``).
At every decision, shadow EWR planners, one per ``--lambdas`` value, decide on the same state: the same
observation, per-edge wind, windows and a copy of the flown planner's certificate and visited set; only
lambda differs. The shadows never fly, so every lambda is compared on identical states.

Printed: decisions, forward decisions (the flown planner flies an edge toward its customer), how many of
those have a direct edge to the customer at the decision node and how many take it, and per lambda how
many forward decisions choose another first edge (or plan another path) than the ``--reference`` lambda's
shadow, and how many differ from the flown decision. ``--no-truck-launch``: the truck is only a base (the UAV
relaunches where it landed), so routes to the customer have several hops.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import sys
import time

import numpy as np


def _with_lambda(params, lam: float):
    return dataclasses.replace(params, planner=dataclasses.replace(params.planner, lambda_risk=float(lam)))


def shadow_planner_class():
    """EWRPlanner whose ``decide`` also asks one shadow EWR per lambda on the same state and records it."""
    from agent.core.planners.ewr import EWRPlanner
    from agent.core.sortie import fleet_context_fn

    class ShadowEWR(EWRPlanner):
        def __init__(self, lambdas, records: list) -> None:
            super().__init__()
            self._lams, self._rec = tuple(lambdas), records

        def decide(self, ctx, obs):
            shadow = {}
            for lam in self._lams:          # before the flown decision: the state the flown planner sees
                sh = EWRPlanner()
                sh._cert = dict(self._cert)
                sh._visited = {k: set(v) for k, v in self._visited.items()}
                c2 = fleet_context_fn(ctx.graph, _with_lambda(ctx.params, lam))(ctx.t_s, ctx.wind, ctx.windows, obs)
                shadow[lam] = sh.decide(c2, obs)
            d = super().decide(ctx, obs)
            g = ctx.graph
            rec = {"node": int(obs.node), "goal": obs.goal, "edge": d.edge, "path": list(d.path),
                   "forward": bool(not d.returning and d.edge is not None and obs.goal is not None),
                   "shadow_edge": {lam: s.edge for lam, s in shadow.items()},
                   "shadow_path": {lam: list(s.path) for lam, s in shadow.items()}}
            if rec["forward"]:
                out = g.dst[int(g.out_ptr[obs.node]):int(g.out_ptr[obs.node + 1])]
                rec["direct_exists"] = bool(np.any(out == obs.goal))
                rec["chosen_direct"] = bool(g.dst[d.edge] == obs.goal)
                rec["route_hops"] = len(d.path) - 1
            self._rec.append(rec)
            return d

    return ShadowEWR


@contextlib.contextmanager
def _shadowed(lambdas, records: list):
    """While open, the campaign engine's EWR is the shadowing one (fast_mission.make_planner, restored after)."""
    from sim_bridge.experiments import fast_mission as fm

    cls = shadow_planner_class()
    orig = fm.make_planner
    fm.make_planner = lambda name: cls(lambdas, records) if name == "EWR" else orig(name)
    try:
        yield
    finally:
        fm.make_planner = orig


def collect(cfg, wctx, trials: int, lambdas, base_lambda: float, budgets) -> tuple[list[dict], list[dict]]:
    """(decision records, mission rows) of lambda worlds ``0..trials-1`` at each budget, flown at ``base_lambda``."""
    from sim_bridge.experiments import fast_mission as fm
    from sim_bridge.experiments.campaign.config import TrialSpec
    from sim_bridge.experiments.campaign.trial import _params_for, _setup

    recs: list[dict] = []
    missions = []
    with _shadowed(lambdas, recs):
        for b in budgets:
            for i in range(trials):
                spec = TrialSpec("lambda", "EWR", float(b), float(base_lambda), cfg.campaign.customers, cfg.uavs, i)
                setup, _, _ = _setup(cfg, spec, wctx)
                n0 = len(recs)
                r = fm.run_mission(setup, "EWR", _params_for(cfg, spec), cfg.sim, cfg.estimator, cfg.fidelity,
                                   agent=cfg.agent)
                for x in recs[n0:]:
                    x.update(budget_pct=float(b), trial=i)
                missions.append({"budget_pct": float(b), "trial": i, "outcome": r.outcome,
                                 "deliveries": r.deliveries, "decisions": r.decisions})
    return recs, missions


def summarize(recs: list[dict], lambdas, reference: float) -> dict:
    """Counts over forward decisions (and over every decision) of choices that differ between lambdas."""
    fw = [r for r in recs if r["forward"]]
    per = []
    for lam in lambdas:
        per.append({
            "lambda": lam,
            "forward_edge_differs_vs_reference": sum(r["shadow_edge"][lam] != r["shadow_edge"][reference] for r in fw),
            "forward_path_differs_vs_reference": sum(r["shadow_path"][lam] != r["shadow_path"][reference] for r in fw),
            "any_edge_differs_vs_reference": sum(r["shadow_edge"][lam] != r["shadow_edge"][reference] for r in recs),
            "edge_differs_vs_flown": sum(r["shadow_edge"][lam] != r["edge"] for r in recs),
        })
    hops: dict = {}
    for r in fw:
        hops[r["route_hops"]] = hops.get(r["route_hops"], 0) + 1
    return {"decisions": len(recs), "forward": len(fw),
            "forward_direct_edge_exists": sum(r["direct_exists"] for r in fw),
            "forward_chose_direct": sum(r["chosen_direct"] for r in fw),
            "planned_hops": {int(k): v for k, v in sorted(hops.items())}, "reference_lambda": reference,
            "per_lambda": per}


def _floats(text: str, what: str) -> list[float]:
    try:
        v = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"{what} {text!r}: expected a comma list of numbers") from None
    if not v or any(not (0.0 <= x <= 1e6) for x in v):
        raise ValueError(f"{what} {text!r}: expected values in [0, 1e6]")
    return v


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ewr bench lambda", description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=None, help="campaign config (default configs/paper.toml)")
    ap.add_argument("--trials", type=int, default=10, help="lambda worlds per budget (default 10)")
    ap.add_argument("--lambdas", default="0,5,20,100,1000", help="shadow lambdas (default 0,5,20,100,1000)")
    ap.add_argument("--reference", type=float, default=0.0,
                    help="lambda the others are compared with (default 0; added to the shadows if missing)")
    ap.add_argument("--base-lambda", type=float, default=None, help="lambda of the flown planner (default uav.toml's)")
    ap.add_argument("--budgets", default=None, help="comma list of B (%% of E_max; default [lambda_sensitivity]'s)")
    ap.add_argument("--no-truck-launch", action="store_true",
                    help="the truck is only a base: the UAV relaunches where it landed (multi-hop routes)")
    ap.add_argument("--json", default=None, help="also write the summary and every decision record here")
    args = ap.parse_args(argv)
    from sim_bridge.experiments.campaign.config import load_campaign_config
    from sim_bridge.experiments.campaign.trial import WorkerContext, init_context

    try:
        lambdas = _floats(args.lambdas, "--lambdas")
        ref = _floats(str(args.reference), "--reference")[0]
        if args.trials < 1:
            raise ValueError(f"--trials {args.trials}: must be >= 1")
        cfg = load_campaign_config(args.config)
        budgets = _floats(args.budgets, "--budgets") if args.budgets else list(cfg.lambda_.budgets_pct)
        base = cfg.params.planner.lambda_risk if args.base_lambda is None else _floats(str(args.base_lambda),
                                                                                      "--base-lambda")[0]
    except ValueError as e:
        print(f"ewr bench lambda: {e}", file=sys.stderr)
        return 2
    if ref not in lambdas:
        lambdas = [ref] + lambdas
    if args.no_truck_launch:
        cfg = dataclasses.replace(cfg, fidelity=dataclasses.replace(cfg.fidelity, truck_launch=False))
    t0 = time.perf_counter()
    wctx = WorkerContext.load(cfg)
    init_context(wctx, single_thread=True)
    recs, missions = collect(cfg, wctx, args.trials, lambdas, base, budgets)
    s = summarize(recs, lambdas, ref)
    print(f"ewr bench lambda: {args.trials} lambda worlds x B {budgets}, flown at lambda {base:g}, truck_launch "
          f"{cfg.fidelity.truck_launch}; {len(missions)} missions in {time.perf_counter() - t0:.0f} s")
    print(f"  decisions {s['decisions']}, forward {s['forward']}: a direct edge to the customer exists in "
          f"{s['forward_direct_edge_exists']}, taken in {s['forward_chose_direct']}; planned hops {s['planned_hops']}")
    print(f"  {'lambda':>8s} {'edge differs':>13s} {'path differs':>13s}  (forward decisions, vs lambda {ref:g})"
          f"  {'vs flown':>8s} (every decision)")
    for p in s["per_lambda"]:
        print(f"  {p['lambda']:8g} {p['forward_edge_differs_vs_reference']:13d} "
              f"{p['forward_path_differs_vs_reference']:13d}  {'':30s}{p['edge_differs_vs_flown']:8d}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"base_lambda": base, "budgets_pct": budgets, "truck_launch": cfg.fidelity.truck_launch,
                       **s, "missions": missions, "decisions_records": recs}, fh, indent=1, default=str)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
