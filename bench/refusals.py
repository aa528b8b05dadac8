"""``ewr bench refusals``: why mission success falls with scenario size (launch refusals in strong wind).

Runs the scalability experiment's own worlds (``TrialSpec("scalability", ...)``: the same scenario, log,
start offset, turbulence and autopilot as ``ewr campaign --only scalability``; the default config
``configs/paper.toml``, its [scalability] budget) with each method, and reads every sortie's launch
decision from the mission trace (``run_mission(trace=True)``; the trace only records, every outcome is
the campaign's). Per (size, method):

- R_succ: % of missions that deliver every parcel;
- per-sortie delivery rate p = deliveries / sorties flown, and p^n with n the parcels per mission: the
  mission success independent sorties would give (far below R_succ when failures come together);
- launches refused: sorties whose first decision (airborne at the launch, after the hover) flies no edge;
- refusal rate by the true mean wind speed at the launch decision (the field's mean at the UAV's position
  and cruise altitude at that time, ``--wind-bins`` m/s), over every size of the method;
- mission span: the time of the mission's last launch decision (h, median over the size's trials); one
  truck gates every launch, so the span grows with the tour.

Every figure is measured in this run; nothing is copied from elsewhere.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import numpy as np

from bench.pool import map_jobs

METHODS = ("EWR", "Clairvoyant-EWR")
WIND_BINS_M_S = (0.0, 4.0, 6.0, 8.0, 10.0, 12.0, math.inf)

_W: dict = {}


def parse_sizes(text: str) -> list[tuple[int, int]]:
    """``"10:10,20:10"`` -> [(10, 10), (20, 10)] (customers:trials); a bad item is an error naming it."""
    out = []
    for item in (x.strip() for x in text.split(",")):
        if not item:
            continue
        try:
            c, n = (int(v) for v in item.split(":"))
        except ValueError:
            raise ValueError(f"--sizes item {item!r}: expected CUSTOMERS:TRIALS, e.g. 10:10") from None
        if c < 1 or n < 1:
            raise ValueError(f"--sizes item {item!r}: customers and trials must be >= 1")
        out.append((c, n))
    if not out:
        raise ValueError("--sizes: no CUSTOMERS:TRIALS item")
    return out


def _init(cfg_path: str | None) -> None:
    from sim_bridge.experiments.campaign import trial as T
    from sim_bridge.experiments.campaign.config import load_campaign_config

    cfg = load_campaign_config(cfg_path)
    ctx = T.WorkerContext.load(cfg)
    T.init_context(ctx, single_thread=True)
    _W["cfg"], _W["ctx"] = cfg, ctx


def mission_launches(trace: list[dict]) -> list[dict]:
    """Each sortie's launch decision (its first traced decision): time, refused (no edge), true wind speed."""
    first: dict = {}
    for d in trace:
        first.setdefault((d["uav"], d["sortie"]), d)
    return [{"uav": u, "sortie": k, "t_s": float(d["t_s"]), "refused": d["edge"] is None,
             "true_speed_m_s": float(math.hypot(*d["true_ne"]))} for (u, k), d in sorted(first.items())]


def _run(job) -> dict:
    """One scalability trial of one method: the mission's counts and its sorties' launch decisions."""
    from agent.core.scenario import paper_size
    from sim_bridge.experiments import fast_mission as fm
    from sim_bridge.experiments.campaign.config import TrialSpec
    from sim_bridge.experiments.campaign.trial import _params_for, _setup

    method, size, trial = job
    cfg, ctx = _W["cfg"], _W["ctx"]
    spec = TrialSpec("scalability", method, cfg.scalability.budget_pct, math.nan, size, paper_size(size)[0], trial)
    setup, ws, _ = _setup(cfg, spec, ctx)
    r = fm.run_mission(setup, method, _params_for(cfg, spec), cfg.sim, cfg.estimator, cfg.fidelity,
                       agent=cfg.agent, trace=True)
    return {"method": method, "size": size, "trial": trial, "log_file": ws["log_file"], "outcome": r.outcome,
            "deliveries": r.deliveries, "assigned": r.assigned, "sorties": r.sorties,
            "return_failure_uavs": sum(u.outcome == "return_failure" for u in r.uavs),
            "launches": mission_launches(r.trace or [])}


def summarize(missions: list[dict], bins=WIND_BINS_M_S) -> dict:
    """Per (method, size) rows and per method the refusal rate by true wind at launch (see the docstring)."""
    rows = []
    keys = sorted({(m["method"], m["size"]) for m in missions}, key=lambda k: (METHODS.index(k[0])
                                                                               if k[0] in METHODS else 99, k[1]))
    for method, size in keys:
        ms = [m for m in missions if m["method"] == method and m["size"] == size]
        sorties = sum(m["sorties"] for m in ms)
        deliv = sum(m["deliveries"] for m in ms)
        p = deliv / sorties if sorties else math.nan
        n_bar = float(np.mean([m["assigned"] for m in ms]))
        spans = [max(x["t_s"] for x in m["launches"]) / 3600.0 for m in ms if m["launches"]]
        rows.append({"method": method, "customers": size, "trials": len(ms),
                     "R_succ_pct": 100.0 * sum(m["outcome"] == "success" for m in ms) / len(ms),
                     "return_failure_missions": sum(m["outcome"] == "return_failure" for m in ms),
                     "sorties": sorties, "deliveries": deliv, "p_sortie": p, "parcels_per_mission": n_bar,
                     "p_pow_n": p ** n_bar if sorties else math.nan,
                     "launch_decisions": sum(len(m["launches"]) for m in ms),
                     "refused": sum(x["refused"] for m in ms for x in m["launches"]),
                     "return_failure_sorties": sum(m["return_failure_uavs"] for m in ms),
                     "span_h_median": float(np.median(spans)) if spans else math.nan})
    by_wind = {}
    for method in dict.fromkeys(k[0] for k in keys):
        ls = [x for m in missions if m["method"] == method for x in m["launches"]]
        cells = []
        for lo, hi in zip(bins[:-1], bins[1:]):
            inb = [x for x in ls if lo <= x["true_speed_m_s"] < hi]
            cells.append({"lo_m_s": lo, "hi_m_s": hi, "launches": len(inb), "refused": sum(x["refused"] for x in inb),
                          "refused_pct": 100.0 * sum(x["refused"] for x in inb) / len(inb) if inb else math.nan})
        by_wind[method] = cells
    return {"rows": rows, "refusal_by_true_wind": by_wind}


def _bin_label(lo: float, hi: float) -> str:
    return f">= {lo:g}" if math.isinf(hi) else f"{lo:g}-{hi:g}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ewr bench refusals", description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=None, help="campaign config (default configs/paper.toml)")
    ap.add_argument("--sizes", default="10:10,20:10",
                    help="CUSTOMERS:TRIALS list of scalability sizes (default 10:10,20:10; the README's: "
                         "10:10,20:10,30:10,50:10,75:5,100:2)")
    ap.add_argument("--method", default=",".join(METHODS), help=f"comma list (default {','.join(METHODS)})")
    ap.add_argument("--wind-bins", default="0,4,6,8,10,12",
                    help="lower edges (m/s) of the true-wind bins, the last open-ended (default 0,4,6,8,10,12)")
    ap.add_argument("--jobs", type=int, default=1, help="worker processes (default 1)")
    ap.add_argument("--json", default=None, help="also write the rows (and every launch decision) here")
    args = ap.parse_args(argv)
    try:
        plan = parse_sizes(args.sizes)
        edges = [float(x) for x in args.wind_bins.split(",") if x.strip()]
    except ValueError as e:
        print(f"ewr bench refusals: {e}", file=sys.stderr)
        return 2
    if not edges or any(b <= a for a, b in zip(edges, edges[1:])) or not all(math.isfinite(x) for x in edges):
        print(f"ewr bench refusals: --wind-bins {args.wind_bins!r} must be finite and increasing", file=sys.stderr)
        return 2
    methods = [m.strip() for m in args.method.split(",") if m.strip()]
    from agent.core.planners import PLANNERS
    from sim_bridge.experiments.fast_mission import REFERENCES

    bad = [m for m in methods if m not in PLANNERS and m not in REFERENCES]
    if bad or not methods:
        print(f"ewr bench refusals: unknown method(s) {bad or methods}; expected planners {sorted(PLANNERS)} "
              f"or references {list(REFERENCES)}", file=sys.stderr)
        return 2
    if args.jobs < 1:
        print("ewr bench refusals: --jobs must be >= 1", file=sys.stderr)
        return 2
    jobs = [(m, c, i) for m in methods for c, n in plan for i in range(n)]
    t0 = time.perf_counter()
    missions = map_jobs(_run, jobs, args.jobs, _init, (args.config,), chunksize=1)
    res = summarize(missions, tuple(edges) + (math.inf,))
    print(f"ewr bench refusals: scalability worlds {args.sizes}, {len(jobs)} missions in "
          f"{time.perf_counter() - t0:.0f} s")
    print(f"  {'method':16s} {'cust':>4s} {'trials':>6s} {'R_succ %':>8s} {'p sortie':>8s} {'p^n':>6s} "
          f"{'refused':>11s} {'ret.fail':>8s} {'span h':>6s}")
    for r in res["rows"]:
        print(f"  {r['method']:16s} {r['customers']:4d} {r['trials']:6d} {r['R_succ_pct']:8.0f} {r['p_sortie']:8.3f} "
              f"{r['p_pow_n']:6.2f} {str(r['refused']) + '/' + str(r['sorties']):>11s} "
              f"{r['return_failure_missions']:8d} {r['span_h_median']:6.1f}")
    print("  refused at launch by true mean wind at the launch decision (m/s), all sizes:")
    for method, cells in res["refusal_by_true_wind"].items():
        print(f"    {method:16s} " + "  ".join(
            f"{_bin_label(c['lo_m_s'], c['hi_m_s'])}: {c['refused_pct']:.0f} % of {c['launches']}" if c["launches"]
            else f"{_bin_label(c['lo_m_s'], c['hi_m_s'])}: - of 0" for c in cells))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"sizes": args.sizes, "methods": methods, **res, "missions": missions}, fh, indent=1)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
