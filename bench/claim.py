"""``ewr bench claim``: what EWR's claimed wind radius costs in deliveries and buys in return failures.

Paired trials of the campaign's main comparison (the same worlds as ``ewr campaign``: scenario, log, offset,
turbulence and autopilot drawn from the trial's seed; physical-time replay; the default config
``configs/paper.toml``), one row per variant of EWR, every row on the same trials:

- ``EWR``: as shipped (the calibrated claim at the planner's confidence, 0.95; rho_perp 0.75, the paper's);
- ``EWR conf C``: the same planner and estimator at a lower claim level C (every radius: the estimator's
  eps_W, the mean-vs-felt and distance terms, all scale with the chi-square radius of C);
- ``EWR rho_perp 1.0``: the robust reachability filter (eq. wind_feasibility) without its lateral margin;
- ``EWR-TrueMean``: the truth's per-edge mean wind with EWR's own claimed radii (the estimate's error removed);
- ``EWR-NoRadius``: EWR's own estimate with every radius 0 (no dE_W, no eps in the filter);
- ``Clairvoyant-EWR``: the truth's per-edge mean and no radius (the campaign's reference row);
- and, for scale, the best baselines of the last campaign (``SP-NoWind``, ``Online-Replan``).

For each row: R_succ and R_fail (% of trials), deliveries made (% of assigned), and paired against ``EWR``:
missions gained (trials this row succeeds and EWR does not, minus the reverse) and return failures added.
It answers "would a smaller claim have delivered more, safely?": every row is measured in this run, on
the same worlds, so no figure is taken from elsewhere.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

from bench.pool import map_jobs

VARIANTS = ("EWR", "EWR conf 0.90", "EWR conf 0.80", "EWR rho_perp 1.0", "EWR-TrueMean", "EWR-NoRadius",
            "Clairvoyant-EWR", "SP-NoWind", "Online-Replan")

_W: dict = {}


def variant_config(cfg, name: str):
    """(campaign config, method) of one variant: a claim level or filter margin changes the model for
    the planner, the estimator and the wind map alike (one confidence for the whole model)."""
    if name.startswith("EWR conf "):
        c = float(name.split()[-1])
        params = dataclasses.replace(cfg.params, planner=dataclasses.replace(cfg.params.planner, confidence=c))
        return dataclasses.replace(cfg, params=params, estimator=dataclasses.replace(cfg.estimator, confidence=c)), "EWR"
    if name.startswith("EWR rho_perp "):
        r = float(name.split()[-1])
        params = dataclasses.replace(cfg.params, uav=dataclasses.replace(cfg.params.uav, rho_perp=r))
        return dataclasses.replace(cfg, params=params), "EWR"
    return cfg, name


def _init(cfg_path: str | None) -> None:
    from sim_bridge.experiments.campaign import trial as T
    from sim_bridge.experiments.campaign.config import load_campaign_config

    cfg = load_campaign_config(cfg_path)
    _W["cfg"], _W["ctx"] = cfg, T.WorkerContext.load(cfg)


def _run(job):
    from sim_bridge.experiments.campaign import trial as T
    from sim_bridge.experiments.campaign.config import trial_specs

    name, trial, budget = job
    cfg, method = variant_config(_W["cfg"], name)
    spec = next(s for s in trial_specs(cfg, ["main"]) if s.trial == trial and s.budget_pct == budget
                and s.method == (method if method in cfg.campaign.methods else s.method))
    spec = dataclasses.replace(spec, method=method)
    ctx = dataclasses.replace(_W["ctx"], cfg=cfg)
    row = T.run_trial(spec, ctx)
    return name, trial, row


def summarize(rows: dict, names, trials) -> list[dict]:
    """Per variant: R_succ, R_fail, deliveries % and the paired differences against ``EWR``."""
    ref = rows.get("EWR", {})
    out = []
    for n in names:
        r = rows[n]
        k = len(r)
        succ = sum(x["success"] for x in r.values())
        fail = sum(x["return_failure"] for x in r.values())
        dl = sum(x["deliveries"] for x in r.values())
        asg = sum(x["assigned"] for x in r.values())
        row = {"variant": n, "trials": k, "R_succ_pct": 100.0 * succ / k, "R_fail_pct": 100.0 * fail / k,
               "deliveries_pct": 100.0 * dl / asg if asg else float("nan")}
        if ref and n != "EWR":
            both = [t for t in trials if t in ref and t in r]
            row["missions_gained_vs_EWR"] = sum(r[t]["success"] - ref[t]["success"] for t in both)
            row["return_failures_added_vs_EWR"] = sum(r[t]["return_failure"] - ref[t]["return_failure"] for t in both)
        out.append(row)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ewr bench claim", description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=None, help="campaign config (default configs/paper.toml)")
    ap.add_argument("--trials", type=int, default=100, help="paired main trials per variant (default 100)")
    ap.add_argument("--budget", type=float, default=100.0, help="battery budget B (%% of E_max; default 100)")
    ap.add_argument("--variants", default=",".join(VARIANTS), help="comma list (default: all)")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    ap.add_argument("--json", default=None, help="also write the rows here")
    args = ap.parse_args(argv)
    names = [v.strip() for v in args.variants.split(",") if v.strip()]
    bad = [v for v in names if v not in VARIANTS and not v.startswith(("EWR conf ", "EWR rho_perp "))]
    if bad:
        print(f"ewr bench claim: unknown variant(s) {bad}; expected some of {list(VARIANTS)} "
              f"(or 'EWR conf C', 'EWR rho_perp R')", file=sys.stderr)
        return 2
    if args.trials < 1 or args.jobs < 1:
        print("ewr bench claim: --trials and --jobs must be >= 1", file=sys.stderr)
        return 2
    trials = list(range(args.trials))
    jobs = [(n, t, args.budget) for n in names for t in trials]
    t0 = time.perf_counter()
    done = map_jobs(_run, jobs, args.jobs, _init, (args.config,), chunksize=4)
    rows: dict = {n: {} for n in names}
    for n, t, r in done:
        rows[n][t] = r
    table = summarize(rows, names, trials)
    print(f"ewr bench claim: {args.trials} paired main trials at B = {args.budget:g}, {len(jobs)} missions in "
          f"{time.perf_counter() - t0:.0f} s")
    print(f"  {'variant':18s} {'R_succ %':>8s} {'R_fail %':>8s} {'deliv %':>8s} {'+missions':>10s} {'+fails':>7s}")
    for r in table:
        g = r.get("missions_gained_vs_EWR", "")
        f = r.get("return_failures_added_vs_EWR", "")
        print(f"  {r['variant']:18s} {r['R_succ_pct']:8.1f} {r['R_fail_pct']:8.1f} {r['deliveries_pct']:8.1f} "
              f"{g!s:>10s} {f!s:>7s}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"trials": args.trials, "budget_pct": args.budget, "rows": table}, fh, indent=2)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
