"""``ewr campaign``: reproduce the paper's experiments (EWR against six baselines) in fast simulated time.

    ewr campaign --config configs/paper.toml --out DIR [--trials N] [--resume] [--sweep FILE]
                 [--engine local|dask] [--jobs J] [--workers N] [--scheduler tcp://HOST:8786]
                 [--only main,lambda,scalability,acceptance,sweep,truck_delay,stress,frontier] [--no-figures]
                 [--quiet]

``--config configs/climate.toml``: the operations climate (whole years of hourly ASOS, daylight starts,
gaps skipped; per station, per season and over all) with the storm logs as a separate stress line.
``--only frontier``: the operators' frontier (each baseline with fixed reserves and launch wind limits,
EWR at several claim levels) on the main worlds: ``frontier.md`` and ``frontier.png``.

Writes to DIR: ``trials.sqlite`` (the results store: one row per finished trial, appended as it completes,
keyed by config fingerprint and trial), ``trials.csv`` (every trial, sorted), ``summary.json`` (per method
and budget: R_succ, R_fail, safe-abort rate, M_min mean/std, planning ms, trials; lambda sensitivity;
scalability; the real-log table; the targets with their p-values; the sweep axes), ``tables.md`` (Markdown
tables beside the paper's numbers, one per sweep axis) and PNG figures, all computed from the store.
Ctrl-C keeps every finished trial: rerun with ``--resume`` (on either engine) to continue. Results do not
depend on the engine, ``--jobs`` or ``--workers`` (each trial is a pure function of its seed); only the
timing columns vary.

Engines: ``local`` runs in this process (``--jobs 1``) or a pool of ``--jobs`` processes; ``dask`` runs on
Dask distributed: a LocalCluster of ``--workers`` processes on 127.0.0.1 (dashboard off), or the cluster
of ``--scheduler``, whose workers need only the installed package.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from sim_bridge.experiments.campaign import (DEFAULT_CONFIG, ENGINES, EXPERIMENTS, load_campaign_config,
                                             make_engine, run_campaign, with_sweep, with_trials)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(prog="ewr campaign", description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="campaign config (default configs/paper.toml)")
    ap.add_argument("--out", type=Path, required=True, help="output directory")
    ap.add_argument("--trials", type=int, default=None,
                    help="main-comparison trials (caps the lambda, scalability, acceptance and sweep counts too)")
    ap.add_argument("--sweep", type=Path, default=None, help="a TOML file whose [sweep] replaces the config's")
    ap.add_argument("--stress-speedup", type=float, default=None, metavar="S",
                    help="time-compression stress experiment: replay the logs' mean at S x instead of the "
                         "config's (physical time, 1x, in configs/paper.toml); labelled in every output")
    ap.add_argument("--engine", choices=ENGINES, default="local", help="where trials run (default local)")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                    help="local engine: worker processes (default: all cores)")
    ap.add_argument("--workers", type=int, default=None,
                    help="dask engine without --scheduler: LocalCluster worker processes (default: all cores)")
    ap.add_argument("--scheduler", default=None, help="dask engine: attach to this scheduler (tcp://HOST:8786)")
    ap.add_argument("--batch", type=int, default=None,
                    help="dask engine: trials per task (default 8: the scheduler's ~8.5 ms per task paid once per batch)")
    ap.add_argument("--resume", action="store_true", help="continue the campaign in --out, skipping finished trials")
    ap.add_argument("--only", default=None,
                    help="comma list of experiments to run: " + ", ".join(EXPERIMENTS) + " (default: all)")
    ap.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    if args.jobs < 1:
        print("ewr campaign: --jobs must be >= 1", file=sys.stderr)
        return 2
    if args.workers is not None and args.workers < 1:
        print("ewr campaign: --workers must be >= 1", file=sys.stderr)
        return 2
    if args.engine == "local" and (args.workers is not None or args.scheduler is not None or args.batch is not None):
        print("ewr campaign: --workers, --scheduler and --batch need --engine dask", file=sys.stderr)
        return 2
    only = [e.strip() for e in (args.only or ",".join(EXPERIMENTS)).split(",") if e.strip()]
    bad = [e for e in only if e not in EXPERIMENTS]
    if bad:
        print(f"ewr campaign: unknown experiment(s) {bad}; expected some of {list(EXPERIMENTS)}", file=sys.stderr)
        return 2
    cfg = load_campaign_config(args.config)
    if args.only and "frontier" in only:           # asked for: the operators' frontier on the main worlds
        import dataclasses

        cfg = dataclasses.replace(cfg, frontier=dataclasses.replace(cfg.frontier, enabled=True))
    if args.sweep is not None:
        cfg = with_sweep(cfg, args.sweep)
    if args.trials is not None:
        cfg = with_trials(cfg, args.trials)
    if args.stress_speedup is not None:
        if not (args.stress_speedup > 0 and args.stress_speedup < 1e4):
            print(f"ewr campaign: --stress-speedup {args.stress_speedup:g} must be in (0, 10000)", file=sys.stderr)
            return 2
        import dataclasses

        cfg = dataclasses.replace(cfg, wind=dataclasses.replace(cfg.wind, speedup=float(args.stress_speedup)))
        print(f"ewr campaign: STRESS experiment: the logs' mean is replayed at {args.stress_speedup:g}x "
              "(a mission sees that many times its duration of weather)")
    from sim_bridge.experiments.campaign.engines import DEFAULT_BATCH

    engine = make_engine(args.engine, jobs=args.jobs, scheduler=args.scheduler, workers=args.workers,
                         batch=args.batch if args.batch is not None else DEFAULT_BATCH)
    t0 = time.perf_counter()
    try:
        s = run_campaign(cfg, args.out, jobs=args.jobs, resume=args.resume, experiments=only,
                         progress=not args.quiet, figures=not args.no_figures, argv=argv, engine=engine)
    except KeyboardInterrupt:
        return 130
    run = s["run"]
    print(f"campaign: {run['trials_total']} trials ({run['trials_run_now']} run now, {run['trials_resumed']} resumed) "
          f"in {time.perf_counter() - t0:.1f} s (start-up {run['startup_s']} s), {run['trials_per_s']} trials/s "
          f"({run['engine']})")
    for bk, ms in s["main"].items():
        print(f"\nmain comparison {bk}:")
        print(f"  {'method':<16} {'R_succ %':>9} {'R_fail %':>9} {'abort %':>8} {'M_min Wh':>16} "
              f"{'plan ms':>8} {'n':>4}")
        for m, a in ms.items():
            mm = "-" if a["M_min_mean"] is None else f"{a['M_min_mean']:7.2f} ± {a['M_min_std']:6.2f}"
            pm = "-" if a["planning_ms_mean"] is None else f"{a['planning_ms_mean']:8.2f}"
            print(f"  {m:<16} {a['R_succ']:9.1f} {a['R_fail']:9.1f} {a['safe_abort']:8.1f} {mm:>16} {pm:>8} "
                  f"{a['trials']:>4}")
    t = s.get("targets") or {}
    if t.get("budgets"):
        print(f"\ntargets ({t['method']}, alpha {t['alpha']:g}): {'ALL PASS' if t['all_pass'] else 'NOT MET'}")
        for bk, res in t["budgets"].items():
            ps = res["pass"]
            worst_f = max((v["p"] for v in res["R_fail"].values()), default=float("nan"))
            worst_m = max((v["p"] for v in res["M_min"].values()), default=float("nan"))
            print(f"  {bk}: lowest R_fail {'pass' if ps['lowest_R_fail'] else 'FAIL'} (max McNemar p {worst_f:.2g}), "
                  f"highest M_min {'pass' if ps['highest_M_min'] else 'FAIL'} (max Wilcoxon p {worst_m:.2g}), "
                  f"R_succ within {res['R_succ']['tolerance_pts']:g} pts "
                  f"{'pass' if ps['R_succ_within_tolerance'] else 'FAIL'}"
                  f" (EWR {res['R_succ']['ewr']:.1f} vs best {res['R_succ']['best_other']} "
                  f"{res['R_succ']['best_other_value']:.1f})")
    for ax, a in (s.get("sweep") or {}).get("axes", {}).items():
        print(f"\nsweep axis {ax} (reference {a['reference']}; paired d R_succ pts, "
              f"{100 * s['sweep']['confidence']:g} % CI):")
        for e in a["values"]:
            d = e.get("d_R_succ_pts")
            ci = "" if not d or d["mean"] is None else f"  d {d['mean']:+.1f} [{d['ci'][0]:+.1f}, {d['ci'][1]:+.1f}]"
            print(f"  {str(e['value']):<40} R_succ {e['R_succ']:5.1f} %  R_fail {e['R_fail']:5.1f} %  "
                  f"n {e['trials']}{ci}")
    print(f"\nwrote {args.out}/trials.sqlite, trials.csv, summary.json, tables.md" +
          (", " + ", ".join(s.get("figures", [])) if s.get("figures") else ""))
    return 0
