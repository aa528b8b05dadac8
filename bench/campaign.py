"""``ewr bench campaign``: campaign throughput on the local engine and on Dask with 1 and 2 worker processes.

One run times the same trials (the main comparison's first trials, B = 100) three ways, after each engine's
start-up and warm-up: the local engine in this process, then a Dask ``LocalCluster`` (127.0.0.1, dashboard
off) with 1 and with 2 worker processes. It reports trials/s for each, the 2-worker / 1-worker ratio
(target >= 1.8), the scheduling overhead per trial (the 1-worker cluster's wall time per trial minus the
trial's own compute time, and the round trip of a no-op task), checks the three engines gave the same rows,
and projects the wall time of a 100,000-trial sweep on N workers from the measured per-trial cost:

    T(N) = max(100000 (c + o) / (N e), 100000 s / b)

with b the trials per Dask task (``--batch``, the engine's default 8: one scheduler round trip per batch),
c the mean compute time of one trial in a worker, o the per-trial overhead measured with 1 worker,
e the parallel efficiency measured with 2 workers (ratio / 2, at most 1; e = 1 for N = 1: a pessimistic
figure on a shared 2-core machine, where two workers also compete with the client and the scheduler for
the cores, and with other users) and s the scheduler's time per
task (no-op tasks through the 1-worker cluster: the bound one scheduler puts on any number of workers;
divided by b, since a task carries b trials). The default size (256 trials: 32 batches at 1 worker, 16 per
worker at 2, so the last batch's tail is at most 1/16 of the 2-worker run) keeps the engines' start-up and
that tail small against the run, so two workers can show their speed-up (at the old default of 40
single-trial tasks they could not: 0.88x; 160 trials made runs of a few seconds once the fly loop was
compiled). The machine's load average is printed beside the figures: the ratio is only as good as the
cores are free; so are the cores each cluster's workers got (their CPU seconds over the run's wall
seconds) and the 2-worker / 1-worker ratio per core received (about 1 when the code scales: what is left of
the ratio is the other users' share of the cores).
On a shared machine c (wall seconds) also counts the time the worker waited for a core, and e the other
users' share of the two cores; a second projection takes c as the 1-worker cluster's CPU seconds per trial
(``client.run(time.process_time)`` before and after the run, summed over the workers) and e = 1: the sweep on
32 workers that each have a core, as far as the code decides it (labelled as such, beside the first).

``--against REF`` measures instead one trial's compute against the code of git revision ``REF`` (e.g. ``main``
or a commit), in the same run: the same trials in this tree and in ``git archive REF`` unpacked to a temporary
directory, in alternating subprocesses (``--rounds``, default 5), each timing the process CPU of its trials
after one warm-up trial; it prints the fastest round of each (the least disturbed by the other users of a
shared machine), their ratio, and whether both gave the same rows (timing columns aside).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

PROJECT_TRIALS = 100_000
PROJECT_WORKERS = (1, 2, 8, 32, 128, 512)


def _noop(x):
    return x


def _load() -> list[float]:
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:
        return []


def project(n_trials: int, compute_s: float, overhead_s: float, efficiency: float, sched_s: float,
            workers: tuple[int, ...] = PROJECT_WORKERS, batch: int = 1) -> dict[str, float]:
    """Projected wall seconds of ``n_trials`` on each worker count (see the module docstring)."""
    e = min(max(efficiency, 1e-3), 1.0)
    return {str(n): max(n_trials * (compute_s + overhead_s) / (n * (e if n > 1 else 1.0)),
                        n_trials * sched_s / max(batch, 1))
            for n in workers}


def _untimed(rows: list[dict]) -> list[dict]:
    from sim_bridge.experiments.campaign import TIMING_COLUMNS

    return sorted(({k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows), key=lambda r: r["key"])


def _cpu_s(eng) -> float:
    """CPU seconds used so far by the processes that run ``eng``'s trials (this one, or each Dask worker)."""
    client = getattr(eng, "client", None)
    if client is None:
        return time.process_time()
    return sum(client.run(time.process_time).values())


def _time_engine(eng, ctx, specs) -> tuple[float, float, list[dict], float]:
    """(start-up s, run s, rows, CPU s of the run) of one engine on ``specs`` (start-up includes the warm-up)."""
    rows: list[dict] = []
    t0 = time.perf_counter()
    eng.open(ctx)
    try:
        if hasattr(eng, "warm_up"):
            eng.warm_up()
        c1 = _cpu_s(eng)
        t1 = time.perf_counter()
        eng.run(specs, rows.append)
        t2 = time.perf_counter()
        cpu = _cpu_s(eng) - c1
    except BaseException:
        eng.close()
        raise
    return t1 - t0, t2 - t1, rows, cpu


def _noop_round_trip_s(client, n: int) -> float:
    """Scheduler time per task: ``n`` no-op tasks through the cluster, submitted at once."""
    client.gather(client.map(_noop, range(8), pure=False))         # connections up
    t0 = time.perf_counter()
    client.gather(client.map(_noop, range(n), pure=False))
    return (time.perf_counter() - t0) / n


# One side of --against: run in a subprocess with only the campaign's stable API, so any revision can run it.
_COMPUTE_WORKER = """
import dataclasses, hashlib, json, sys, time
from sim_bridge.experiments.campaign import (DEFAULT_CONFIG, TIMING_COLUMNS, WorkerContext,
                                             load_campaign_config, trial_specs)
from sim_bridge.experiments.campaign.trial import init_context, run_trial
n, customers, methods, config = int(sys.argv[1]), int(sys.argv[2]), tuple(sys.argv[3].split(",")), sys.argv[4]
cfg = load_campaign_config(config or DEFAULT_CONFIG)
cfg = dataclasses.replace(cfg, campaign=dataclasses.replace(
    cfg.campaign, methods=methods, budgets_pct=(100.0,), customers=customers, uavs=0, trials=-(-n // len(methods))))
specs = trial_specs(cfg, ("main",))[:n]
ctx = WorkerContext.load(cfg)
init_context(ctx)
run_trial(specs[0], ctx)
t0 = time.process_time()
rows = [run_trial(s, ctx) for s in specs]
cpu = (time.process_time() - t0) / len(specs)
untimed = [{k: v for k, v in sorted(r.items()) if k not in TIMING_COLUMNS} for r in rows]
print(json.dumps({"cpu_s_per_trial": cpu,
                  "rows_sha256": hashlib.sha256(json.dumps(untimed, default=str).encode()).hexdigest()}))
"""


def compute_against(ref: str, trials: int, rounds: int, customers: int, methods: tuple[str, ...],
                    config: Path | None) -> dict:
    """CPU seconds per trial of this tree and of git revision ``ref`` (see the module docstring)."""
    import subprocess
    import tarfile
    import tempfile
    from io import BytesIO

    from agent.adapters.toml_config import REPO_ROOT

    arch = subprocess.run(["git", "-C", str(REPO_ROOT), "archive", ref], capture_output=True, check=False)
    if arch.returncode != 0:
        raise SystemExit(f"ewr bench campaign --against: git archive {ref!r} failed: "
                         f"{arch.stderr.decode(errors='replace').strip()}")
    shared = os.environ.get("EWR_SHARED_DATA", str(REPO_ROOT.parent / "shared" / "data"))
    out: dict = {"ref": ref, "trials": trials, "rounds": rounds, "load_avg_before": _load(), "this": [], "ref_runs": []}
    with tempfile.TemporaryDirectory(prefix="ewr-bench-ref-") as tmp:
        with tarfile.open(fileobj=BytesIO(arch.stdout)) as tf:
            if hasattr(tarfile, "data_filter"):
                tf.extractall(tmp, filter="data")
            else:  # pragma: no cover - Python before 3.10.12
                tf.extractall(tmp)
        cfg_arg = str(config.resolve()) if config is not None else ""
        sides = (("this", str(REPO_ROOT)), ("ref_runs", tmp))
        for _ in range(rounds):
            for key, root in sides:
                env = dict(os.environ, PYTHONPATH=root, EWR_SHARED_DATA=shared)
                r = subprocess.run([sys.executable, "-c", _COMPUTE_WORKER, str(trials), str(customers),
                                    ",".join(methods), cfg_arg], cwd=root, env=env, capture_output=True, text=True,
                                   check=False)
                if r.returncode != 0:
                    raise SystemExit(f"ewr bench campaign --against: the {'reference' if root == tmp else 'current'} "
                                     f"tree failed:\n{r.stderr[-2000:]}")
                out[key].append(json.loads(r.stdout.strip().splitlines()[-1]))
    out["load_avg_after"] = _load()
    best = {k: min(x["cpu_s_per_trial"] for x in out[k]) for k in ("this", "ref_runs")}
    out["cpu_s_per_trial_this"] = best["this"]
    out["cpu_s_per_trial_ref"] = best["ref_runs"]
    out["speedup"] = best["ref_runs"] / best["this"]
    out["same_rows"] = len({x["rows_sha256"] for k in ("this", "ref_runs") for x in out[k]}) == 1
    return out


def main(argv: list[str] | None = None) -> int:
    from sim_bridge.experiments.campaign import (DEFAULT_CONFIG, DaskEngine, LocalEngine, WorkerContext,
                                                 load_campaign_config, trial_specs)

    ap = argparse.ArgumentParser(prog="ewr bench campaign", description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    from sim_bridge.experiments.campaign.engines import DEFAULT_BATCH

    ap.add_argument("--trials", type=int, default=None,
                    help="trials timed per engine (default 256; with --against 8 per round)")
    ap.add_argument("--batch", type=int, default=DEFAULT_BATCH,
                    help=f"trials per Dask task (default {DEFAULT_BATCH}, as ewr campaign)")
    ap.add_argument("--customers", type=int, default=10, help="scenario size (default 10: 42 nodes, 2 UAVs)")
    ap.add_argument("--methods", default="EWR,Online-Replan", help="comma list (default EWR,Online-Replan)")
    ap.add_argument("--noop-tasks", type=int, default=2000, help="no-op tasks for the scheduler overhead")
    ap.add_argument("--json", metavar="PATH")
    ap.add_argument("--against", metavar="REF",
                    help="only time one trial's compute against git revision REF (module docstring)")
    ap.add_argument("--rounds", type=int, default=5, help="alternating rounds of --against (default 5)")
    args = ap.parse_args(argv)
    if args.trials is None:
        args.trials = 8 if args.against else 256
    if args.against:
        if args.trials < 1 or args.rounds < 1:
            print("ewr bench campaign: --trials and --rounds must be >= 1", file=sys.stderr)
            return 2
        methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
        config = args.config if args.config != DEFAULT_CONFIG else None
        r = compute_against(args.against, args.trials, args.rounds, args.customers, methods, config)
        print(f"one trial's compute ({args.trials} trials of {args.customers} customers, {', '.join(methods)}, "
              f"B = 100; fastest of {args.rounds} alternating rounds; load average {r['load_avg_before']} -> "
              f"{r['load_avg_after']}):")
        print(f"  this tree {r['cpu_s_per_trial_this'] * 1e3:.0f} ms CPU per trial, {args.against} "
              f"{r['cpu_s_per_trial_ref'] * 1e3:.0f} ms: {r['speedup']:.2f}x; same rows: {r['same_rows']}")
        if args.json:
            Path(args.json).write_text(json.dumps(r, indent=2))
        return 0 if r["same_rows"] else 1
    if args.trials < 2 or args.batch < 1:
        print("ewr bench campaign: --trials must be >= 2 and --batch >= 1", file=sys.stderr)
        return 2
    methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    cfg = load_campaign_config(args.config)
    cfg = dataclasses.replace(cfg, campaign=dataclasses.replace(
        cfg.campaign, methods=methods, budgets_pct=(100.0,), customers=args.customers, uavs=0,
        trials=-(-args.trials // len(methods))))
    specs = trial_specs(cfg, ("main",))[:args.trials]
    ctx = WorkerContext.load(cfg)
    load_before = _load()

    res: dict = {"trials": len(specs), "customers": args.customers, "uavs": cfg.uavs, "methods": list(methods),
                 "cpu_count": os.cpu_count(), "load_avg_before": load_before, "engines": {}}
    local = LocalEngine(1)
    t_su, t_run, rows_local, _ = _time_engine(local, ctx, specs)
    local.close()
    res["engines"]["local"] = {"startup_s": round(t_su, 2), "run_s": round(t_run, 2),
                               "trials_per_s": len(specs) / t_run}
    rows_by = {"local": rows_local}
    for w in (1, 2):
        eng = DaskEngine(workers=w, batch=args.batch)
        t_su, t_run, rows, cpu = _time_engine(eng, ctx, specs)
        try:
            e = {"startup_s": round(t_su, 2), "run_s": round(t_run, 2), "trials_per_s": len(specs) / t_run,
                 "workers": eng.workers()}
            compute = sum(r["wall_s"] for r in rows)
            e["compute_s_per_trial"] = compute / len(rows)
            e["cpu_s_per_trial"] = cpu / len(rows)      # the workers' CPU: what a trial costs on a core of its own
            e["cores_used"] = cpu / t_run                 # the cores the workers got, on average over the run
            e["overhead_s_per_trial"] = (w * t_run - compute) / len(rows)   # idle + scheduling, per trial
            if w == 1:
                e["noop_task_s"] = _noop_round_trip_s(eng.client, args.noop_tasks)
        finally:
            eng.close()
        res["engines"][f"dask_{w}"] = e
        rows_by[f"dask_{w}"] = rows
    res["load_avg_after"] = _load()
    ref = _untimed(rows_local)
    res["same_rows_all_engines"] = all(_untimed(r) == ref for r in rows_by.values())
    d1, d2 = res["engines"]["dask_1"], res["engines"]["dask_2"]
    ratio = d2["trials_per_s"] / d1["trials_per_s"]
    res["dask2_over_dask1"] = ratio
    res["dask2_over_dask1_per_core"] = ratio * d1["cores_used"] / d2["cores_used"] if d2["cores_used"] > 0 else None
    res["target_dask2_over_dask1"] = 1.8
    res["dask1_over_local"] = d1["trials_per_s"] / res["engines"]["local"]["trials_per_s"]
    res["scheduling_overhead_s_per_trial"] = d1["overhead_s_per_trial"]
    c, o, s = d1["compute_s_per_trial"], max(d1["overhead_s_per_trial"], 0.0), d1["noop_task_s"]
    res["batch"] = args.batch
    res["projection"] = {"trials": PROJECT_TRIALS, "compute_s_per_trial": c, "overhead_s_per_trial": o,
                         "efficiency": min(ratio / 2.0, 1.0), "scheduler_s_per_task": s, "batch": args.batch,
                         "wall_s_by_workers": project(PROJECT_TRIALS, c, o, ratio / 2.0, s, batch=args.batch)}
    c_cpu = d1["cpu_s_per_trial"]
    res["projection_cpu"] = {"trials": PROJECT_TRIALS, "compute_s_per_trial": c_cpu, "overhead_s_per_trial": o,
                             "efficiency": 1.0, "scheduler_s_per_task": s, "batch": args.batch,
                             "wall_s_by_workers": project(PROJECT_TRIALS, c_cpu, o, 1.0, s, batch=args.batch)}

    L = res["engines"]
    print(f"campaign throughput, {len(specs)} trials of {args.customers} customers / {cfg.uavs} UAVs "
          f"({', '.join(methods)}, B = 100; Dask {args.batch} trials per task), {os.cpu_count()} cores, "
          f"load average {load_before} -> "
          f"{res['load_avg_after']}:")
    for name, e in L.items():
        print(f"  {name:<7} {e['trials_per_s']:6.2f} trials/s  (run {e['run_s']:.1f} s, start-up {e['startup_s']:.1f} s)")
    print(f"  dask 2 workers / 1 worker = {ratio:.2f}x (target >= 1.8: {'met' if ratio >= 1.8 else 'NOT met'}); "
          f"dask 1 worker / local = {res['dask1_over_local']:.2f}x")
    pc = res["dask2_over_dask1_per_core"]
    print(f"  cores the workers got: 1 worker {d1['cores_used']:.2f}, 2 workers {d2['cores_used']:.2f}; "
          f"2 / 1 per core received = {pc:.2f}x" if pc is not None else "  cores the workers got: unknown")
    print(f"  per trial: compute {c * 1e3:.0f} ms, overhead with 1 worker {d1['overhead_s_per_trial'] * 1e3:.1f} ms, "
          f"with 2 workers {d2['overhead_s_per_trial'] * 1e3:.1f} ms; no-op task round trip {s * 1e3:.2f} ms")
    print(f"  same rows on every engine (timing columns aside): {res['same_rows_all_engines']}")
    def fmt(proj: dict) -> str:
        return ", ".join(f"{n} workers {v / 3600:.2f} h" if v >= 3600 else f"{n} workers {v / 60:.1f} min"
                         for n, v in proj.items())

    print(f"  projected {PROJECT_TRIALS:,}-trial sweep: " + fmt(res["projection"]["wall_s_by_workers"]))
    print(f"  the same on cores of their own (c = the worker's CPU per trial, {c_cpu * 1e3:.0f} ms, e = 1): "
          + fmt(res["projection_cpu"]["wall_s_by_workers"]))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    return 0 if res["same_rows_all_engines"] else 1
