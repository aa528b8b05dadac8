"""``ewr bench estimator [--json PATH] [--tlogs]``: the wind estimator on simulated telemetry under every shipped log.

``--tlogs``: instead, the estimator on the recorded ArduCopter SITL flights (real autopilot telemetry,
``../shared/data/ardupilot-sitl/``) against each run's true wind, with the drag channel off (the default),
calibrated by ``ewr calibrate`` on the delivery flight, and with sim_bridge's uncalibrated drag
(:func:`bench_tlogs`, :func:`replay_tlog`).

For each wind log (``../shared/data/wind/``; the hold-out log of ``../shared/data/holdout/`` on its own line,
never used to tune anything) the truth simulator flies one vehicle on a seeded waypoint pattern at
30 m (physics at 10 Hz: :class:`~sim_bridge.wind.field.TrueWindField` with its profile law, gust zones,
vortex and shear, Dryden turbulence and discrete gusts; :class:`~sim_bridge.vehicle.physics.VehicleTruth`;
:class:`~sim_bridge.vehicle.telemetry.TelemetrySynth` at its configured rates, delays and noise: WIND, WIND_COV,
GLOBAL_POSITION_INT, ATTITUDE, ...). Every record goes to a cold-started
:class:`~agent.core.estimation.estimator.WindEstimator` (``configs/estimator.toml``); once per simulated second
the estimate at that instant is compared with the truth.

**Truth** is the wind felt at the vehicle at the query instant: mean + turbulence + gusts under
turbulence (``turb`` columns); with turbulence and gusts switched off (``steady`` columns) it is the
log mean with the spatial structure (zones, vortex, shear) along the path. Figures are over the
samples after convergence (the estimator's own ``converged`` flag):

- RMSE of the wind vector (targets: <= 1.0 m/s turbulent, <= 0.5 m/s steady);
- coverage: share of samples whose true wind lies inside eps_W (target 92-98 % at the 95 % claim);
- mean eps_W (it should be no larger than the coverage needs) and mean NEES e^T P^-1 e (2 if consistent);
- convergence time from the cold start (first record to ``converged``), mean over the flights, with all
  sources and with the drag channel alone (no autopilot wind report: three 90 s flights per log);
- median time of one measurement update (an estimator call that runs the Kalman update), against the
  same update through filterpy's ``KalmanFilter`` (the reference backend, measured in the same run,
  whose estimates must agree with the fast path to 1e-9).

The log mean is replayed 20x faster than real time (``[replay] speedup``) from several start offsets,
so each flight crosses hours of the log's changes; turbulence keeps its physical time scales.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from agent.adapters.toml_config import CONFIG_DIR, REPO_ROOT, load_sections
from agent.core.estimation.estimator import ACCEPTED, GATED, RESET, WindEstimator
from agent.core.estimation.params import SECTIONS, EstimatorParams, sim_bridge_params

LOG_DIR = Path(os.environ.get("EWR_SHARED_DATA", REPO_ROOT.parent / "shared" / "data")) / "wind"   # read in place
HOLDOUT = REPO_ROOT.parent / "shared" / "data" / "holdout" / "iem_asos_ORD_2010-10-23_28_storm.csv"
DEFAULT_CONFIG = CONFIG_DIR / "estimator.toml"
DT_S = 0.1
ALT_M = 30.0
AREA_M = 2500.0
FLIGHT_S = 1200.0
FLIGHTS = 8
STEADY_S = 600.0
SPEEDUP = 20.0
MAX_GAP_S = 36000.0          # VOHY has a 10 h gap between reports


def load_params(path: str | Path | None = None, confidence: float | None = None) -> EstimatorParams:
    """``configs/estimator.toml`` (or ``path``) with the planner's confidence (configs/uav.toml [planner]
    unless given). The bench flies sim_bridge's vehicle, so a config whose drag channel is off (a real
    airframe's default) gets the drag channel calibrated for that vehicle (:data:`SIM_BRIDGE_DRAG`)."""
    if confidence is None:
        from agent.adapters.toml_config import load_model_params

        confidence = load_model_params().planner.confidence
    p = EstimatorParams.from_sections(load_sections(path or DEFAULT_CONFIG, SECTIONS), confidence)
    return p if p.drag.enabled else sim_bridge_params(p)


def sim_config(turbulence: bool, start_offset_s: float):
    from sim_bridge.params import SimConfig, load_sim_config

    try:
        cfg = load_sim_config()
    except Exception:  # noqa: BLE001 - no configs/sim.toml yet: the defaults
        cfg = SimConfig()
    cfg = dataclasses.replace(cfg, replay=dataclasses.replace(cfg.replay, speedup=SPEEDUP,
                                                              start_offset_s=start_offset_s, window_s=0.0))
    if not turbulence:
        cfg = dataclasses.replace(cfg, turbulence=dataclasses.replace(cfg.turbulence, enabled=False),
                                  gusts=dataclasses.replace(cfg.gusts, enabled=False))
    return cfg


def waypoints(rng: np.random.Generator, k: int = 40) -> list[tuple[float, float]]:
    r = AREA_M * np.sqrt(rng.random(k))
    th = 2 * np.pi * rng.random(k)
    return [(float(a), float(b)) for a, b in zip(r * np.cos(th), r * np.sin(th))]


def _available(r) -> float:
    return r.available_t_s


def run_flight(series, params: EstimatorParams, *, seed: int, duration_s: float, turbulence: bool = True,
               start_offset_s: float = 0.0, backend: str = "fast", eval_every_s: float = 1.0,
               record_hook=None) -> dict:
    """Fly one seeded flight, feed every record to a cold estimator; truth vs estimate once per second."""
    from sim_bridge.vehicle.telemetry import TelemetrySynth
    from sim_bridge.vehicle.physics import Command, vehicle_from_config
    from sim_bridge.wind.field import TrueWindField

    cfg = sim_config(turbulence, start_offset_s)
    ss = np.random.SeedSequence(seed).spawn(5)
    field = TrueWindField(series, cfg.wind_field, rng=np.random.default_rng(ss[0]))
    turb = field.turbulence(np.random.default_rng(ss[1]))
    veh = vehicle_from_config(cfg, np.random.default_rng(ss[2]), start_alt_m=ALT_M)
    tel = TelemetrySynth(cfg.telemetry, np.random.default_rng(ss[3]), cells=cfg.battery.cells)
    cmds = [Command(target_ne_m=w, target_alt_m=ALT_M) for w in waypoints(np.random.default_rng(ss[4]))]
    est = WindEstimator(params, backend=backend)
    steps = int(round(duration_s / DT_S))
    every = max(int(round(eval_every_s / DT_S)), 1)
    s = veh.state
    k = 0
    cmd = cmds[0]
    sample, step, tstep, feed = turb.sample_neu, veh.step, tel.step, est.feed
    upd_ns: list[int] = []
    pc = time.perf_counter_ns
    rows = []
    t_conv = None
    for i in range(1, steps + 1):
        w = sample(s.n_m, s.e_m, s.alt_m, s.t_s + DT_S, s.airspeed_m_s, DT_S)
        s = step(cmd, w, DT_S)
        recs = tstep(s)
        if len(recs) > 1:      # the wire delivers by availability time, not stream by stream
            recs.sort(key=_available)
        for r in recs:
            t0 = pc()
            st = feed(r, 1)
            t1 = pc()
            if st is ACCEPTED or st is GATED or st is RESET:
                upd_ns.append(t1 - t0)
            if record_hook is not None:
                record_hook(r, st)
        if s.arrived:
            k = (k + 1) % len(cmds)
            cmd = cmds[k]
        if t_conv is None and est.estimate(s.t_s).converged:
            t_conv = s.t_s
        if i % every == 0:
            e = est.estimate(s.t_s)
            rows.append((s.t_s, s.wind_n_m_s, s.wind_e_m_s, e.north_m_s, e.east_m_s, e.cov_nn, e.cov_ne, e.cov_ee,
                         e.eps_m_s, e.tau_s, float(e.converged)))
    a = np.array(rows)
    return {"rows": a, "update_ns": upd_ns, "stats": est.stats(), "estimator": est,
            "t_converged_s": math.inf if t_conv is None else t_conv}


def metrics(runs: list[dict]) -> dict:
    """RMSE, coverage, mean eps, NEES over the converged samples of ``runs``; convergence time per run."""
    errs, inside, eps, nees, conv_t, taus = [], [], [], [], [], []
    for run in runs:
        a = run["rows"]
        conv = a[:, 10] > 0.5
        conv_t.append(run["t_converged_s"])
        b = a[conv]
        e = b[:, 1:3] - b[:, 3:5]
        d2 = np.einsum("ij,ij->i", e, e)
        errs.append(d2)
        inside.append(np.sqrt(d2) <= b[:, 8])
        eps.append(b[:, 8])
        taus.append(b[:, 9])
        det = b[:, 5] * b[:, 7] - b[:, 6] ** 2
        nees.append((e[:, 0] ** 2 * b[:, 7] - 2 * e[:, 0] * e[:, 1] * b[:, 6] + e[:, 1] ** 2 * b[:, 5]) / det)
    d2 = np.concatenate(errs)
    n = len(d2)
    return {"samples": n,
            "rmse_m_s": float(np.sqrt(d2.mean())) if n else math.nan,
            "coverage": float(np.concatenate(inside).mean()) if n else math.nan,
            "mean_eps_m_s": float(np.concatenate(eps).mean()) if n else math.nan,
            "mean_tau_s": float(np.concatenate(taus).mean()) if n else math.nan,
            "nees": float(np.concatenate(nees).mean()) if n else math.nan,
            "converge_s": float(np.mean(conv_t)),
            "converge_max_s": float(np.max(conv_t))}


def read_log(path: Path):
    from sim_bridge.wind.logs import read_wind_log

    return read_wind_log(path, max_gap_s=MAX_GAP_S)


def offsets(series, n: int) -> list[float]:
    span = float(series.t_s[-1] - series.t_s[0])
    usable = max(span - SPEEDUP * FLIGHT_S, 0.0)
    return [usable * (i + 0.5) / n for i in range(n)]


def bench_log(path: Path, params: EstimatorParams, seed: int, flights: int = FLIGHTS,
              flight_s: float = FLIGHT_S, steady_s: float = STEADY_S) -> dict:
    series = read_log(path)
    offs = offsets(series, flights)
    turb = [run_flight(series, params, seed=seed + 100 * i, duration_s=flight_s, start_offset_s=o)
            for i, o in enumerate(offs)]
    steady = [run_flight(series, params, seed=seed + 100 * i + 50, duration_s=steady_s, turbulence=False,
                         start_offset_s=o) for i, o in enumerate(offs[:2])]
    mt, ms = metrics(turb), metrics(steady)
    drag_only = dataclasses.replace(params, wind_report=dataclasses.replace(params.wind_report, enabled=False),
                                    wind_cov=dataclasses.replace(params.wind_cov, enabled=False))
    cold = [run_flight(series, drag_only, seed=seed + 100 * i + 70, duration_s=90.0, start_offset_s=o)
            for i, o in enumerate(offs[:3])]
    mt["converge_drag_only_s"] = float(np.mean([r["t_converged_s"] for r in cold]))
    upd = [x for r in turb for x in r["update_ns"]]
    rej: dict[str, int] = {}
    gated = resets = 0
    for r in turb + steady:
        for k, v in r["stats"]["rejected"].items():
            rej[k] = rej.get(k, 0) + v
        gated += sum(r["stats"]["gated"].values())
        resets += r["stats"]["resets"]
    acc = {}
    for r in turb:
        for k, v in r["stats"]["accepted"].items():
            acc[k] = acc.get(k, 0) + v
    return {"log": path.name, "station": series.station, "turb": mt, "steady": ms,
            "update_median_us": statistics.median(upd) / 1e3 if upd else math.nan,
            "updates": len(upd), "accepted": acc, "gated": gated, "resets": resets,
            "rejected": {k: v for k, v in rej.items() if v}}


def filterpy_reference(path: Path, params: EstimatorParams, seed: int, duration_s: float = 240.0) -> dict:
    """The same flight through the filterpy backend: timing and the largest difference to the fast path."""
    series = read_log(path)
    fast = run_flight(series, params, seed=seed, duration_s=duration_s)
    ref = run_flight(series, params, seed=seed, duration_s=duration_s, backend="filterpy")
    diff = float(np.max(np.abs(fast["rows"][:, 3:10] - ref["rows"][:, 3:10])))
    return {"fast_median_us": statistics.median(fast["update_ns"]) / 1e3,
            "filterpy_median_us": statistics.median(ref["update_ns"]) / 1e3, "max_abs_diff": diff,
            "updates": len(ref["update_ns"])}


# ---- recorded flights of a real autopilot (ArduCopter SITL tlogs, ../shared/data/ardupilot-sitl/) ----------------

# ../shared/data beside the checkout, or EWR_SHARED_DATA (as tests/paths.py)
TLOG_DIR = Path(os.environ.get("EWR_SHARED_DATA", REPO_ROOT.parent / "shared" / "data")) / "ardupilot-sitl"
# tlog -> (true wind FROM deg, speed m/s), as the recordings' README gives them (SIM_WIND_DIR, SIM_WIND_SPD)
RECORDED_FLIGHTS: dict[str, tuple[float, float]] = {
    "companion-flight-wind5.tlog": (90.0, 5.0),
    "companion-delivery-wind5.tlog": (90.0, 5.0),
    "companion-strongwind12.tlog": (90.0, 12.0),
    "companion-turbulent-wind8.tlog": (45.0, 8.0),       # SIM_WIND_TURB 2: the mean wind is the truth here
    "companion-reboot-midflight.tlog": (270.0, 5.0),
}
IN_FLIGHT_ALT_M = 5.0        # "in flight" for the figures: GLOBAL_POSITION_INT relative_alt at least this


def toward_ne(from_deg: float, speed_m_s: float) -> tuple[float, float]:
    """The (north, east) vector of a wind blowing FROM ``from_deg`` at ``speed_m_s``."""
    th = math.radians(from_deg)
    return -speed_m_s * math.cos(th), -speed_m_s * math.sin(th)


def replay_tlog(path: str | Path, params: EstimatorParams, wind_from_deg: float, wind_speed_m_s: float, *,
                eval_every_s: float = 1.0) -> dict:
    """Feed every record of one tlog to a cold estimator (as the runtime does: WIND stamped with the newest
    vehicle time) and compare the estimate with the true wind once per ``eval_every_s`` of vehicle time.

    Returns the rows (boot, t, alt, est n/e, eps, converged, disagreement), the estimator and the in-flight
    figures: samples at relative_alt >= IN_FLIGHT_ALT_M after the first converged estimate of that boot
    (``rmse_m_s``, ``max_m_s``, ``coverage`` of eps_W), ``converged_share`` of all in-flight samples, and
    ``rmse_any_m_s`` / ``max_any_m_s`` over every in-flight sample, converged or not."""
    from agent.adapters.tlog import TlogReader

    wn, we = toward_ne(wind_from_deg, wind_speed_m_s)
    est = WindEstimator(params)
    rows = []
    t_next = -math.inf
    boot_seen = 0
    for r in TlogReader(path):
        st = est.feed(r, 1)
        del st
        if r.NAME != "GLOBAL_POSITION_INT":
            continue
        if r.boot != boot_seen:
            boot_seen, t_next = r.boot, -math.inf
        if r.t_s >= t_next:
            t_next = r.t_s + eval_every_s
            e = est.estimate(r.t_s)
            rows.append((r.boot, r.t_s, r.alt_rel_m, e.north_m_s, e.east_m_s, e.eps_m_s, float(e.converged),
                         float(e.disagreement)))
    a = np.array(rows)
    fl = a[:, 2] >= IN_FLIGHT_ALT_M
    err = np.hypot(a[:, 3] - wn, a[:, 4] - we)
    after = np.zeros(len(a), bool)
    for b in np.unique(a[:, 0]):
        m = (a[:, 0] == b) & fl & (a[:, 6] > 0.5)
        if m.any():
            after |= (a[:, 0] == b) & fl & (a[:, 1] >= a[m, 1][0])
    use = after & (a[:, 6] > 0.5)
    e = err[use]
    return {"rows": a, "estimator": est, "stats": est.stats(), "in_flight_samples": int(fl.sum()),
            "samples": int(use.sum()),
            "rmse_m_s": float(np.sqrt(np.mean(e * e))) if e.size else math.nan,
            "max_m_s": float(e.max()) if e.size else math.nan,
            "coverage": float(np.mean(e <= a[use, 5])) if e.size else math.nan,
            "converged_share": float(np.mean(a[fl, 6] > 0.5)) if fl.any() else math.nan,
            "max_any_m_s": float(err[fl].max()) if fl.any() else math.nan,
            "rmse_any_m_s": float(np.sqrt(np.mean(err[fl] ** 2))) if fl.any() else math.nan,
            "disagreement_share": float(np.mean(a[fl, 7] > 0.5)) if fl.any() else math.nan}


def bench_tlogs(tlog_dir: Path = TLOG_DIR, calibrate_on: str = "companion-delivery-wind5.tlog") -> dict:
    """The estimator on every recorded flight: default config (drag off), the drag channel calibrated by
    ``ewr calibrate`` on ``calibrate_on`` (its known wind; fitted in this run), and sim_bridge's drag."""
    from agent.cli.calibrate import calibrate

    d_from, d_speed = RECORDED_FLIGHTS[calibrate_on]
    fit = calibrate(tlog_dir / calibrate_on, wind_from_deg=d_from, wind_speed_m_s=d_speed)
    base = EstimatorParams()
    configs = {"drag off (default)": base,
               f"calibrated on {calibrate_on.split('-', 1)[1].removesuffix('.tlog')}":
                   dataclasses.replace(base, drag=fit.drag_params(calibrate_on)),
               "sim_bridge drag (uncalibrated)": sim_bridge_params(base)}
    rows = []
    for name, (from_deg, speed) in RECORDED_FLIGHTS.items():
        if not (tlog_dir / name).exists():
            continue
        for cname, p in configs.items():
            r = replay_tlog(tlog_dir / name, p, from_deg, speed)
            a = r["rows"]
            fl = a[:, 2] >= IN_FLIGHT_ALT_M
            wn, we = toward_ne(from_deg, speed)
            err = np.hypot(a[fl, 3] - wn, a[fl, 4] - we)
            rows.append({"tlog": name, "config": cname, "true_from_deg": from_deg, "true_speed_m_s": speed,
                         "rmse_m_s": r["rmse_m_s"], "max_m_s": r["max_m_s"], "coverage": r["coverage"],
                         "samples": r["samples"], "in_flight_samples": r["in_flight_samples"],
                         "converged_share": r["converged_share"], "max_any_m_s": r["max_any_m_s"],
                         "rmse_any_m_s": r["rmse_any_m_s"],
                         "coverage_any": float(np.mean(err <= a[fl, 5])) if fl.any() else math.nan,
                         "disagreement_share": r["disagreement_share"],
                         "disagreements": r["stats"]["disagreements"], "gated_reports": r["stats"]["gated"]["wind"],
                         "skipped_reports": r["stats"]["report_skipped"]})
    return {"fit": dataclasses.asdict(fit), "rows": rows}


def print_tlogs(res: dict) -> None:
    f = res["fit"]
    print(f"ewr bench estimator --tlogs: recorded ArduCopter SITL flights ({TLOG_DIR}), estimate vs the run's true "
          f"wind (SIM_WIND_*), in flight = relative alt >= {IN_FLIGHT_ALT_M:g} m after the first converged estimate")
    print(f"calibration (ewr calibrate, known wind): mcoef {f['mcoef_per_s']:.4f} 1/s, bcoef {f['bcoef_kg_m2']:.2f} kg/m^2, "
          f"residual {f['residual_rms_m_s2']:.3f} m/s^2, coef_rel_sigma {f['coef_rel_sigma']:.3f}, "
          f"accel_noise {f['accel_noise_m2_s3']:.4f}")
    hdr = (f"{'tlog':<34} {'config':<34} {'RMSE':>5} {'max':>6} {'cover':>6} {'conv':>5} {'n':>5} | "
           f"{'RMSE any':>8} {'max any':>7} {'cov any':>7} {'disagr':>6} {'gated':>5}")
    print(hdr)
    print("-" * len(hdr))
    for r in res["rows"]:
        print(f"{r['tlog']:<34} {r['config']:<34} {r['rmse_m_s']:5.2f} {r['max_m_s']:6.2f} "
              f"{100 * r['coverage']:5.1f}% {100 * r['converged_share']:4.0f}% {r['samples']:5d} | "
              f"{r['rmse_any_m_s']:8.2f} {r['max_any_m_s']:7.2f} {100 * r['coverage_any']:6.1f}% {100 * r['disagreement_share']:5.0f}% "
              f"{r['gated_reports']:5d}")
    print("RMSE/max/cover over converged in-flight samples (nan: never converged); conv = share of in-flight samples "
          "converged; 'any' columns over every in-flight sample; disagr = share flagged by the report/filter test")


def _verdict(r: dict) -> str:
    t, s = r["turb"], r["steady"]
    bad = []
    if not 0.92 <= t["coverage"] <= 0.98:
        bad.append("turb coverage")
    if not t["rmse_m_s"] <= 1.0:
        bad.append("turb RMSE")
    if not s["rmse_m_s"] <= 0.5:
        bad.append("steady RMSE")
    if not r["update_median_us"] <= 50.0:
        bad.append("update time")
    out = "ok" if not bad else "MISS: " + ", ".join(bad)
    if s["coverage"] > 0.98:
        out += " (steady eps conservative)"
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ewr bench estimator", description=__doc__.split("\n")[0])
    ap.add_argument("--json", metavar="PATH", help="also write the figures as JSON")
    ap.add_argument("--config", metavar="PATH", help=f"estimator config (default {DEFAULT_CONFIG})")
    ap.add_argument("--flights", type=int, default=FLIGHTS, help="turbulent flights per log")
    ap.add_argument("--flight-s", type=float, default=FLIGHT_S, help="length of each turbulent flight")
    ap.add_argument("--seed", type=int, default=2024)
    ap.add_argument("--no-holdout", action="store_true", help="skip the hold-out log")
    ap.add_argument("--holdout", metavar="PATH", default=str(HOLDOUT), help="the hold-out log (reported, never tuned)")
    ap.add_argument("--tlogs", action="store_true",
                    help="only the recorded ArduCopter SITL flights (../shared/data/ardupilot-sitl): error vs true wind")
    args = ap.parse_args(argv)
    if args.tlogs:
        res = bench_tlogs()
        print_tlogs(res)
        if args.json:
            Path(args.json).write_text(json.dumps(res, indent=2, default=float) + "\n")
        return 0
    params = load_params(args.config)
    logs = sorted(p for p in LOG_DIR.iterdir() if p.suffix in (".csv", ".txt"))
    t_start = time.perf_counter()
    results = [bench_log(p, params, args.seed, args.flights, args.flight_s) for p in logs]
    holdout = None
    if Path(args.holdout).exists() and not args.no_holdout:
        holdout = bench_log(Path(args.holdout), params, args.seed, args.flights, args.flight_s)
    ref = filterpy_reference(logs[0], params, args.seed)
    hdr = (f"{'log':<44} {'RMSE':>5} {'cover':>6} {'eps':>5} {'NEES':>5} {'conv':>4} {'drag':>4} | {'RMSE':>5} "
           f"{'cover':>6} {'eps':>5} | {'upd us':>6} {'gated':>5} {'rst':>3}  verdict")
    print(f"ewr bench estimator: {args.flights} x {args.flight_s / 60:.0f} min turbulent + 2 x {STEADY_S / 60:.0f} "
          f"min steady flights per log, 10 Hz physics, estimate vs truth at 1 Hz after convergence")
    print(f"{'':<44} {'turbulent: truth = mean + turbulence + gusts':<43} | {'steady: no turb.':<19} |")
    print(hdr)
    print("-" * len(hdr))

    def line(r: dict, tag: str = "") -> None:
        t, s = r["turb"], r["steady"]
        print(f"{tag + r['log']:<44} {t['rmse_m_s']:5.2f} {100 * t['coverage']:5.1f}% {t['mean_eps_m_s']:5.2f} "
              f"{t['nees']:5.2f} {t['converge_s']:4.1f} {t['converge_drag_only_s']:4.1f} | {s['rmse_m_s']:5.2f} "
              f"{100 * s['coverage']:5.1f}% {s['mean_eps_m_s']:5.2f} | {r['update_median_us']:6.1f} {r['gated']:5d} "
              f"{r['resets']:3d}  {_verdict(r)}")

    for r in results:
        line(r)
    if holdout is not None:
        print("-" * len(hdr))
        line(holdout, "HOLDOUT ")
    print("-" * len(hdr))
    print("RMSE, eps_W in m/s (targets: RMSE <= 1.0 turbulent, <= 0.5 steady; coverage of eps_W 92-98 % at 95 %; "
          "NEES 2 if consistent)")
    print("conv = convergence from a cold start (s, mean), all sources / drag channel alone; upd = median time of "
          "one measurement update (target <= 50 us)")
    print(f"reference: the same updates through filterpy's KalmanFilter: median {ref['filterpy_median_us']:.1f} us "
          f"vs fast {ref['fast_median_us']:.1f} us ({ref['filterpy_median_us'] / ref['fast_median_us']:.1f}x); "
          f"largest estimate difference {ref['max_abs_diff']:.1e} over {ref['updates']} updates")
    srcs = {}
    for r in results:
        for k, v in r["accepted"].items():
            srcs[k] = srcs.get(k, 0) + v
    print(f"accepted updates by source (shipped logs, turbulent): {srcs}")
    rej = {}
    for r in results + ([holdout] if holdout else []):
        for k, v in r["rejected"].items():
            rej[k] = rej.get(k, 0) + v
    print(f"input rejections: {rej or 'none'}; wall time {time.perf_counter() - t_start:.1f} s")
    if args.json:
        out = {"logs": results, "holdout": holdout, "filterpy_reference": ref,
               "config": str(args.config or DEFAULT_CONFIG), "flights": args.flights, "flight_s": args.flight_s,
               "steady_s": STEADY_S, "seed": args.seed}
        Path(args.json).write_text(json.dumps(out, indent=2, default=float) + "\n")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
