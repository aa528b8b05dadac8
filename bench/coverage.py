"""``ewr bench coverage``: how often the true mean wind over an edge lies inside the per-edge ball the planner used.

Single UAV. For each wind log (``../shared/data/wind/``; the hold-out log of ``../shared/data/holdout/`` on its
own line, evaluated only, never used to tune anything) the truth simulator flies one vehicle on a seeded
waypoint pattern (as ``ewr bench estimator``: :class:`~sim_bridge.wind.field.TrueWindField`, vehicle
physics and telemetry at 10 Hz) and a cold-started estimator (``configs/estimator.toml``, a black box
here) reads its telemetry. Every ``--every`` simulated seconds after convergence, seeded random edges
around the UAV (midpoints uniformly 0-5 km away, 300-1000 m long, random headings) get the per-edge wind the
planner is handed (:func:`agent.core.planners.fleet.local_edge_wind`: the estimate everywhere, the
estimator's eps_W as the shared part, plus each edge's own radius), and each edge's **truth** is the
mean wind of the field averaged over 5 points along the edge *at the time the UAV would fly it*
(now + distance / ``--arrival-speed``): inside means |W_true - W_hat| <= eps_W(e).

Two per-edge radius models, side by side: ``linear`` (eps + 0.6 m/s per km, as shipped in the
campaign and the agent) and ``structure`` (eps + :class:`agent.core.wind.StructureFunction`, the
calibrated sublinear structure function plus the age term). Near edges (< 1 km) and far edges
(>= 1 km) separately. Target: 92-98 % at the 95 % claim. The log mean is replayed at ``--speedup``
(1 = physical time; the campaign's stress setting is 10).

Fleet (``--fleet K``, issue 11 item 2): K UAVs fly seeded waypoint patterns inside one disk of radius
``--cluster-m`` (default 500 m: every pair within ~1 km) in one true wind field, each with its own
turbulence, vehicle, telemetry and cold-started estimator. Every ``--publish`` s (the agent's decision
period) each converged UAV's estimate reaches the coordinator's :class:`FleetWindMap` as the fleet link
delivers it (sigma floored at ``[wind] min_sigma_m_s`` of configs/fleet.toml, stamped on reception). At
each evaluation the reference UAV (uav0) builds its map as the agent does (the coordinator's
observations of the others, then its own fresh estimate) and gets the per-edge wind from
:func:`agent.runtime.common.decision_inputs` with those ``fleet_obs``, as the agent does (the arrival age
term from uav0's position included).
The same random edges and the same truth give, side by side, the single-UAV ball (the reference UAV's own
estimate and the structure function, as above) and the fleet ball (fused per-edge mean and eps_W, which
includes any shared radius the map claims). ``shared``: the mean eps_shared_m_s the fleet wind claimed,
``sh %``: the share of evaluations where it was > 0.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys

import numpy as np

from agent.adapters.toml_config import REPO_ROOT
from bench.estimator import ALT_M, DT_S, HOLDOUT, LOG_DIR, load_params, read_log, sim_config, waypoints

NEAR_KM = 1.0


def _edges(rng, uav_ne, k: int):
    """k random edges around the UAV: (a (k, 2), b (k, 2), midpoint distance km)."""
    d = rng.uniform(0.0, 5000.0, k)
    th = rng.uniform(0, 2 * math.pi, k)
    mid = np.asarray(uav_ne)[None, :] + np.stack([d * np.cos(th), d * np.sin(th)], axis=1)
    ln = rng.uniform(300.0, 1000.0, k)
    hd = rng.uniform(0, 2 * math.pi, k)
    half = 0.5 * ln[:, None] * np.stack([np.cos(hd), np.sin(hd)], axis=1)
    return mid - half, mid + half, d / 1000.0


def fly(series, params, *, seed: int, duration_s: float, speedup: float, every_s: float, edges_per_eval: int,
        arrival_speed_m_s: float, structure, eps_per_km_m_s: float, turbulence: bool = True) -> dict:
    """One flight; returns per-sample (distance km, |error| m/s, radius linear, radius structure, eps_W, |W_hat|)."""
    from sim_bridge.vehicle.physics import Command, vehicle_from_config
    from sim_bridge.vehicle.telemetry import TelemetrySynth
    from sim_bridge.wind.field import TrueWindField

    from agent.core.estimation.estimator import WindEstimator
    from agent.core.pipeline import decision_mean, estimate_record

    cfg = sim_config(turbulence, 0.0)
    off = float(np.random.default_rng(seed).uniform(0.0, max(float(series.t_s[-1] - series.t_s[0])
                                                                - speedup * duration_s, 0.0)))
    cfg = dataclasses.replace(cfg, replay=dataclasses.replace(cfg.replay, speedup=speedup, start_offset_s=off))
    ss = np.random.SeedSequence(seed).spawn(6)
    field = TrueWindField(series, cfg.wind_field, rng=np.random.default_rng(ss[0]))
    turb = field.turbulence(np.random.default_rng(ss[1]))
    veh = vehicle_from_config(cfg, np.random.default_rng(ss[2]), start_alt_m=ALT_M)
    tel = TelemetrySynth(cfg.telemetry, np.random.default_rng(ss[3]), cells=cfg.battery.cells)
    cmds = [Command(target_ne_m=w, target_alt_m=ALT_M) for w in waypoints(np.random.default_rng(ss[4]))]
    erng = np.random.default_rng(ss[5])
    est = WindEstimator(params)
    s = veh.state
    k = 0
    every = max(int(round(every_s / DT_S)), 1)
    out = []
    fracs = np.linspace(0.0, 1.0, 5)
    for i in range(1, int(round(duration_s / DT_S)) + 1):
        w = turb.sample_neu(s.n_m, s.e_m, s.alt_m, s.t_s + DT_S, s.airspeed_m_s, DT_S)
        s = veh.step(cmds[k], w, DT_S)
        recs = tel.step(s)
        recs.sort(key=lambda r: r.available_t_s)
        for r in recs:
            est.feed(r, 1)
        if s.arrived:
            k = (k + 1) % len(cmds)
        if i % every:
            continue
        e = est.estimate(s.t_s)
        if not e.converged:
            continue
        a, b, d_km = _edges(erng, (s.n_m, s.e_m), edges_per_eval)
        t_fly = s.t_s + d_km * 1000.0 / arrival_speed_m_s
        truth = np.zeros((d_km.size, 2))
        for f in fracs:
            pts = a + f * (b - a)
            truth += np.array([field.mean_at(float(p[0]), float(p[1]), ALT_M, float(t)) for p, t in zip(pts, t_fly)])
        truth /= fracs.size
        (mn, me), var = decision_mean(estimate_record(e, s.t_s))    # what a decision is handed
        err = np.hypot(truth[:, 0] - mn, truth[:, 1] - me)
        speed = math.hypot(mn, me)
        out.append(np.stack([d_km, err, e.eps_m_s + eps_per_km_m_s * d_km,
                             structure.shared_radius_m_s(e.eps_m_s, var) + structure.radius_m_s(d_km),
                             np.full(d_km.size, e.eps_m_s), np.full(d_km.size, speed)], axis=1))
    return {"rows": np.concatenate(out) if out else np.empty((0, 6))}


def _truth(field, a, b, t_fly) -> np.ndarray:
    """Field mean wind averaged over 5 points along each edge at its flight time ((k, 2), m/s)."""
    fracs = np.linspace(0.0, 1.0, 5)
    truth = np.zeros((a.shape[0], 2))
    for f in fracs:
        pts = a + f * (b - a)
        truth += np.array([field.mean_at(float(p[0]), float(p[1]), ALT_M, float(t)) for p, t in zip(pts, t_fly)])
    return truth / fracs.size


def cluster_waypoints(rng, radius_m: float, k: int = 40) -> list[tuple[float, float]]:
    """k waypoints uniform in the disk of ``radius_m`` around the origin (the fleet's cluster)."""
    r = radius_m * np.sqrt(rng.random(k))
    th = 2 * np.pi * rng.random(k)
    return [(float(x), float(y)) for x, y in zip(r * np.cos(th), r * np.sin(th))]


def fly_fleet(series, params, model_params, *, seed: int, n_uavs: int, cluster_m: float, duration_s: float,
              speedup: float, every_s: float, publish_s: float, edges_per_eval: int, arrival_speed_m_s: float,
              structure, fleet_params=None, min_sigma_m_s: float = 0.1, turbulence: bool = True) -> dict:
    """One fleet flight (module docstring, "Fleet"); per-sample rows at the reference UAV:
    (distance km, |error| single, radius single, |error| fleet, radius fleet, distance to the nearest other UAV km,
    the fleet wind's eps_shared_m_s)."""
    import types

    from sim_bridge.vehicle.physics import Command, vehicle_from_config
    from sim_bridge.vehicle.telemetry import TelemetrySynth
    from sim_bridge.wind.field import TrueWindField

    from agent.core.estimation.estimator import WindEstimator
    from agent.core.estimation.fleet_wind import FleetWindMap, WindObservation
    from agent.core.planners.fleet import local_edge_wind
    from agent.core.pipeline import decision_inputs, decision_mean, estimate_record

    if n_uavs < 2:
        raise ValueError(f"bench coverage --fleet: {n_uavs} UAVs; a fleet needs at least 2")
    if fleet_params is None:
        from agent.adapters.toml_config import load_fleet_wind_params

        fleet_params = load_fleet_wind_params()
    cfg = sim_config(turbulence, 0.0)
    off = float(np.random.default_rng(seed).uniform(0.0, max(float(series.t_s[-1] - series.t_s[0])
                                                                - speedup * duration_s, 0.0)))
    cfg = dataclasses.replace(cfg, replay=dataclasses.replace(cfg.replay, speedup=speedup, start_offset_s=off))
    ss = np.random.SeedSequence(seed).spawn(2 + n_uavs)
    field = TrueWindField(series, cfg.wind_field, rng=np.random.default_rng(ss[0]))
    erng = np.random.default_rng(ss[1])
    uavs = []
    for i in range(n_uavs):
        us = ss[2 + i].spawn(4)
        uavs.append(types.SimpleNamespace(
            turb=field.turbulence(np.random.default_rng(us[0])),
            veh=vehicle_from_config(cfg, np.random.default_rng(us[1]), start_alt_m=ALT_M),
            tel=TelemetrySynth(cfg.telemetry, np.random.default_rng(us[2]), cells=cfg.battery.cells),
            cmds=[Command(target_ne_m=w, target_alt_m=ALT_M)
                  for w in cluster_waypoints(np.random.default_rng(us[3]), cluster_m)],
            est=WindEstimator(params), k=0))
        uavs[-1].state = uavs[-1].veh.state
    coord = FleetWindMap(fleet_params)                       # the coordinator's map (its trails)
    every = max(int(round(every_s / DT_S)), 1)
    publish = max(int(round(publish_s / DT_S)), 1)
    out = []
    for i in range(1, int(round(duration_s / DT_S)) + 1):
        for u in uavs:
            s = u.state
            w = u.turb.sample_neu(s.n_m, s.e_m, s.alt_m, s.t_s + DT_S, s.airspeed_m_s, DT_S)
            u.state = s = u.veh.step(u.cmds[u.k], w, DT_S)
            recs = u.tel.step(s)
            recs.sort(key=lambda r: r.available_t_s)
            for r in recs:
                u.est.feed(r, 1)
            if s.arrived:
                u.k = (u.k + 1) % len(u.cmds)
        t = uavs[0].state.t_s
        if i % publish == 0:            # each UAV's decision: publish_estimate -> the coordinator's map
            for j, u in enumerate(uavs):
                e = u.est.estimate(u.state.t_s)
                if e.converged or coord.params.use_unconverged:
                    sig = max(min(float(e.sigma_max_m_s), 100.0), min_sigma_m_s)
                    coord.add(WindObservation(f"uav{j}", t, u.state.n_m, u.state.e_m, e.north_m_s, e.east_m_s,
                                              sig * sig, min(e.tau_s, 1e8)))
        if i % every:
            continue
        ref = uavs[0]
        s = ref.state
        e = ref.est.estimate(s.t_s)
        if not e.converged:
            continue
        ne = (s.n_m, s.e_m)
        wmap = FleetWindMap(fleet_params)                   # the agent's Sense: the others, then itself
        for o in coord.observations():
            if o.source != "uav0":
                wmap.add(o)
        wmap.observe("uav0", t, ne, e)
        fleet_obs = [dataclasses.asdict(o) for o in wmap.observations()]
        a, b, d_km = _edges(erng, ne, edges_per_eval)
        n = d_km.size
        graph = types.SimpleNamespace(ne_m=np.concatenate([a, b]), src=np.arange(n), dst=np.arange(n) + n,
                                      n_edges=n)
        fw = decision_inputs(graph, model_params, {"t_s": float(t)}, ne, None, None, fleet_obs, fleet_params)
        mean, var = decision_mean(estimate_record(e, s.t_s))
        sw = local_edge_wind(graph, mean, e.eps_m_s, e.tau_s, ne, structure=structure, variability_m_s=var)
        truth = _truth(field, a, b, s.t_s + d_km * 1000.0 / arrival_speed_m_s)
        err_s = np.hypot(truth[:, 0] - sw.mean_ne_m_s[:, 0], truth[:, 1] - sw.mean_ne_m_s[:, 1])
        err_f = np.hypot(truth[:, 0] - fw.mean_ne_m_s[:, 0], truth[:, 1] - fw.mean_ne_m_s[:, 1])
        near_other = min(math.hypot(u.state.n_m - s.n_m, u.state.e_m - s.e_m) for u in uavs[1:]) / 1000.0
        out.append(np.stack([d_km, err_s, sw.eps_m_s, err_f, fw.eps_m_s, np.full(n, near_other),
                             np.full(n, fw.eps_shared_m_s)], axis=1))
    return {"rows": np.concatenate(out) if out else np.empty((0, 7))}


def summarize_fleet(rows: np.ndarray) -> dict:
    """Coverage of the single and fleet balls, near and far, from :func:`fly_fleet`'s rows."""
    near = rows[:, 0] < NEAR_KM
    res = {"samples_near": int(near.sum()), "samples_far": int((~near).sum()),
           "mean_nearest_other_km": float(rows[:, 5].mean()) if rows.size else math.nan,
           "fleet_mean_shared_m_s": float(rows[:, 6].mean()) if rows.size and rows.shape[1] > 6 else math.nan,
           "fleet_shared_claimed": float((rows[:, 6] > 0).mean()) if rows.size and rows.shape[1] > 6 else math.nan}
    for name, ec, rc in (("single", 1, 2), ("fleet", 3, 4)):
        inside = rows[:, ec] <= rows[:, rc]
        for part, m in (("near", near), ("far", ~near)):
            res[f"{name}_{part}"] = float(inside[m].mean()) if m.any() else math.nan
            res[f"{name}_mean_radius_{part}_m_s"] = float(rows[m, rc].mean()) if m.any() else math.nan
    return res


def summarize(rows: np.ndarray) -> dict:
    near = rows[:, 0] < NEAR_KM
    res = {"samples_near": int(near.sum()), "samples_far": int((~near).sum())}
    for name, col in (("linear", 2), ("structure", 3)):
        inside = rows[:, 1] <= rows[:, col]
        res[f"{name}_near"] = float(inside[near].mean()) if near.any() else math.nan
        res[f"{name}_far"] = float(inside[~near].mean()) if (~near).any() else math.nan
        res[f"{name}_mean_radius_far_m_s"] = float(rows[~near, col].mean()) if (~near).any() else math.nan
    return res


# ------------------------------------------------------------------------------------------- regimes
CLIMATE_DIR = REPO_ROOT.parent / "shared" / "data" / "climate"
REGIMES = ("steady", "turbulent", "storm", "ordinary")
BAND = (0.92, 0.98)


def steady_series(speed_m_s: float = 6.0, dir_from_deg: float = 200.0, hours: int = 48):
    """A constant wind at the flight altitude (height 30 m: no profile correction), as issue 20's sortie."""
    from sim_bridge.wind.series import WindSeries

    t = 1.7e9 + 3600.0 * np.arange(hours)
    n = t.size
    return WindSeries("STEADY", f"steady {speed_m_s:g} m/s from {dir_from_deg:g} deg", t, np.full(n, speed_m_s),
                      np.full(n, dir_from_deg), np.full(n, np.nan), np.zeros(n, bool), height_m=ALT_M)


def regime_items(regime: str) -> list[tuple[object, bool]]:
    """(series, turbulence) of one regime: the steady wind without and with turbulence and gusts, the shipped
    storm logs, a year of ordinary weather at each climate station (../shared/data/climate, hourly)."""
    if regime == "steady":
        return [(steady_series(), False)]
    if regime == "turbulent":
        return [(steady_series(), True)]
    if regime == "storm":
        return [(read_log(p), True) for p in sorted(LOG_DIR.glob("*storm*"))]
    if regime == "ordinary":
        if not CLIMATE_DIR.is_dir():
            raise FileNotFoundError(f"ewr bench coverage --regimes: no climate data at {CLIMATE_DIR}")
        from sim_bridge.wind.logs import read_wind_log

        # a year has gaps of up to a day (the README): bridged by the replay's interpolation, never invented
        return [(read_wind_log(p, max_gap_s=2 * 86400.0), True) for p in sorted(CLIMATE_DIR.glob("*_hourly.csv"))]
    raise ValueError(f"unknown regime {regime!r}; expected one of {REGIMES}")


def regime_coverage(regime: str, params, model_params, *, flights: int, flight_s: float, every_s: float,
                    edges: int, arrival_speed_m_s: float, structure, fleet: int, seed: int,
                    fleet_params=None, publish_s: float = 2.0, cluster_m: float = 500.0) -> dict:
    """One regime's row: single-UAV (the agent's structure ball) and, with ``fleet`` >= 2, fleet-map coverage,
    near and far, over ``flights`` seeded flights spread over the regime's series."""
    items = regime_items(regime)
    single, flt = [], []
    for j in range(flights):
        series, turb = items[j % len(items)]
        s = seed + 1000 * j + 17
        single.append(fly(series, params, seed=s, duration_s=flight_s, speedup=1.0, every_s=every_s,
                          edges_per_eval=edges, arrival_speed_m_s=arrival_speed_m_s, structure=structure,
                          eps_per_km_m_s=0.6, turbulence=turb)["rows"])
        if fleet >= 2:
            flt.append(fly_fleet(series, params, model_params, seed=s, n_uavs=fleet, cluster_m=cluster_m,
                                 duration_s=flight_s, speedup=1.0, every_s=every_s, publish_s=publish_s,
                                 edges_per_eval=edges, arrival_speed_m_s=arrival_speed_m_s, structure=structure,
                                 fleet_params=fleet_params, turbulence=turb)["rows"])
    r = summarize(np.concatenate(single))
    out = {"regime": regime, "samples_near": r["samples_near"], "samples_far": r["samples_far"],
           "single_near": r["structure_near"], "single_far": r["structure_far"],
           "single_mean_radius_far_m_s": r["structure_mean_radius_far_m_s"]}
    if flt:
        f = summarize_fleet(np.concatenate(flt))
        out.update(fleet_near=f["fleet_near"], fleet_far=f["fleet_far"],
                   fleet_mean_radius_far_m_s=f["fleet_mean_radius_far_m_s"])
    cols = [k for k in ("single_near", "single_far", "fleet_near", "fleet_far") if k in out]
    out["in_band"] = all(BAND[0] <= out[k] <= BAND[1] for k in cols if math.isfinite(out[k]))
    return out


def _main_regimes(args, params, structure) -> int:
    from agent.adapters.toml_config import load_fleet_wind_params, load_model_params

    model_params = load_model_params()
    print(f"coverage per regime at the {100 * model_params.planner.confidence:.0f} % claim (band "
          f"{100 * BAND[0]:.0f}-{100 * BAND[1]:.0f} %); {args.flights} flights of {args.flight_s:.0f} s each, "
          f"fleet of {args.fleet} (0: none)")
    print(f"{'regime':<10} {'near n':>7} {'far n':>7} {'sgl near':>8} {'sgl far':>8} {'flt near':>8} {'flt far':>8} "
          f"{'r far s':>8} {'r far f':>8} band")
    rows = []
    for reg in (args.regimes.split(",") if args.regimes != "all" else REGIMES):
        r = regime_coverage(reg, params, model_params, flights=args.flights, flight_s=args.flight_s,
                            every_s=args.every, edges=args.edges, arrival_speed_m_s=args.arrival_speed,
                            structure=structure, fleet=args.fleet, seed=args.seed,
                            fleet_params=load_fleet_wind_params(), publish_s=args.publish, cluster_m=args.cluster_m)
        rows.append(r)

        def pct(k):
            return f"{100 * r[k]:>7.1f}%" if k in r and math.isfinite(r[k]) else f"{'-':>8}"

        def rad(k):
            return f"{r[k]:>8.2f}" if k in r and math.isfinite(r[k]) else f"{'-':>8}"

        print(f"{reg:<10} {r['samples_near']:>7} {r['samples_far']:>7} {pct('single_near')} {pct('single_far')} "
              f"{pct('fleet_near')} {pct('fleet_far')} {rad('single_mean_radius_far_m_s')} "
              f"{rad('fleet_mean_radius_far_m_s')} {'ok' if r['in_band'] else 'OUT'}", flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=2)
        print(f"wrote {args.json}", file=sys.stderr)
    return 0 if all(r["in_band"] for r in rows) else 1


def main(argv: list[str] | None = None) -> int:
    from agent.core.wind import StructureFunction

    ap = argparse.ArgumentParser(prog="ewr bench coverage", description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", metavar="PATH", help="write the rows as a JSON list")
    ap.add_argument("--flights", type=int, default=2, help="flights per log (default 2)")
    ap.add_argument("--flight-s", type=float, default=900.0, help="simulated seconds per flight (default 900)")
    ap.add_argument("--every", type=float, default=30.0, help="evaluation period, simulated s (default 30)")
    ap.add_argument("--edges", type=int, default=40, help="random edges per evaluation (default 40)")
    ap.add_argument("--speedup", type=float, default=1.0, help="log replay speed (1 = physical time)")
    ap.add_argument("--arrival-speed", type=float, default=10.0, help="ground speed to reach an edge, m/s")
    ap.add_argument("--eps-per-km", type=float, default=0.6, help="the linear model's growth (default 0.6)")
    ap.add_argument("--age-q", type=float, default=StructureFunction().age_q_m2_s3,
                    help="StructureFunction age_q_m2_s3")
    ap.add_argument("--fleet", type=int, default=0, metavar="K",
                    help="K >= 2: the fleet table (K clustered UAVs, single vs fleet wind map at uav0); 0 = single")
    ap.add_argument("--cluster-m", type=float, default=500.0, help="fleet: radius of the UAVs' common disk, m")
    ap.add_argument("--publish", type=float, default=2.0,
                    help="fleet: estimate publication period, s (configs/agent.toml [flight] decision_period_s)")
    ap.add_argument("--shared-fraction", type=float, default=None, metavar="ALPHA",
                    help="fleet: claim this fraction of the common error as eps_shared (default: [fleet_wind])")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--logs", default="", help="comma list of log file names (default: every shipped log)")
    ap.add_argument("--regimes", default="", metavar="LIST",
                    help=f"'all' or a comma list of {', '.join(REGIMES)}: one row per regime (single UAV and, "
                         "with --fleet K, the fleet map), exit 1 if a row leaves the 92-98 %% band")
    args = ap.parse_args(argv)
    params = load_params()
    structure = StructureFunction(age_q_m2_s3=args.age_q, confidence=params.confidence
                                  if hasattr(params, "confidence") else 0.95)
    logs = sorted(p for p in LOG_DIR.iterdir() if p.suffix in (".csv", ".txt") and p.name != "README.md")
    if args.logs:
        keep = set(args.logs.split(","))
        logs = [p for p in logs if p.name in keep]
    items = [(p, False) for p in logs] + ([(HOLDOUT, True)] if HOLDOUT.exists() else [])
    if args.regimes:
        return _main_regimes(args, params, structure)
    if args.fleet:
        return _main_fleet(args, params, structure, items)
    rows = []
    print(f"{'log':<40} {'near n':>7} {'far n':>7} {'lin near':>8} {'lin far':>8} {'str near':>8} {'str far':>8} "
          f"{'r far lin':>9} {'r far str':>9}")
    for path, hold in items:
        series = read_log(path)
        runs = [fly(series, params, seed=args.seed + 1000 * j + 17, duration_s=args.flight_s, speedup=args.speedup,
                    every_s=args.every, edges_per_eval=args.edges, arrival_speed_m_s=args.arrival_speed,
                    structure=structure, eps_per_km_m_s=args.eps_per_km)["rows"] for j in range(args.flights)]
        r = summarize(np.concatenate(runs))
        r.update(log=path.name, holdout=hold, speedup=args.speedup)
        rows.append(r)
        tag = ("[holdout] " if hold else "") + path.name
        print(f"{tag:<40} {r['samples_near']:>7} {r['samples_far']:>7} {100 * r['linear_near']:>7.1f}% "
              f"{100 * r['linear_far']:>7.1f}% {100 * r['structure_near']:>7.1f}% {100 * r['structure_far']:>7.1f}% "
              f"{r['linear_mean_radius_far_m_s']:>9.2f} {r['structure_mean_radius_far_m_s']:>9.2f}", flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=2)
        print(f"wrote {args.json}", file=sys.stderr)
    return 0


def _main_fleet(args, params, structure, items) -> int:
    """The fleet table: per log, near/far coverage of the single-UAV ball and the fleet wind map's ball."""
    from agent.adapters.toml_config import load_model_params
    from agent.core.estimation.params import SECTIONS

    from bench.estimator import DEFAULT_CONFIG, load_sections

    if args.fleet < 2:
        print(f"ewr bench coverage: --fleet {args.fleet}: a fleet needs at least 2 UAVs", file=sys.stderr)
        return 2
    if not 0.0 < args.cluster_m <= 5000.0:
        print(f"ewr bench coverage: --cluster-m {args.cluster_m}: must be in (0, 5000] m", file=sys.stderr)
        return 2
    if not 0.0 < args.publish <= args.every:
        print(f"ewr bench coverage: --publish {args.publish}: must be in (0, --every = {args.every}] s", file=sys.stderr)
        return 2
    model_params = load_model_params()
    fleet_params = load_sections(DEFAULT_CONFIG, SECTIONS).get("fleet_wind")
    if args.shared_fraction is not None:
        if not 0.0 <= args.shared_fraction <= 1.0:
            print(f"ewr bench coverage: --shared-fraction {args.shared_fraction}: must be in [0, 1]", file=sys.stderr)
            return 2
        fleet_params = dataclasses.replace(fleet_params, shared_fraction=args.shared_fraction)
    rows = []
    print(f"fleet of {args.fleet} UAVs in a {args.cluster_m:.0f} m disk, reference uav0; coverage at the "
          f"{100 * model_params.planner.confidence:.0f} % claim; shared fraction {fleet_params.shared_fraction:g}")
    print(f"{'log':<40} {'near n':>7} {'far n':>7} {'sgl near':>8} {'sgl far':>8} {'flt near':>8} {'flt far':>8} "
          f"{'r near s':>8} {'r near f':>8} {'r far s':>8} {'r far f':>8} {'other km':>8} {'shared':>6} {'sh %':>5}")
    for path, hold in items:
        series = read_log(path)
        runs = [fly_fleet(series, params, model_params, seed=args.seed + 1000 * j + 17, n_uavs=args.fleet,
                          cluster_m=args.cluster_m, duration_s=args.flight_s, speedup=args.speedup,
                          every_s=args.every, publish_s=args.publish, edges_per_eval=args.edges,
                          arrival_speed_m_s=args.arrival_speed, structure=structure,
                          fleet_params=fleet_params)["rows"] for j in range(args.flights)]
        r = summarize_fleet(np.concatenate(runs))
        r.update(log=path.name, holdout=hold, speedup=args.speedup, n_uavs=args.fleet, cluster_m=args.cluster_m,
                 shared_fraction=fleet_params.shared_fraction)
        rows.append(r)
        tag = ("[holdout] " if hold else "") + path.name
        print(f"{tag:<40} {r['samples_near']:>7} {r['samples_far']:>7} {100 * r['single_near']:>7.1f}% "
              f"{100 * r['single_far']:>7.1f}% {100 * r['fleet_near']:>7.1f}% {100 * r['fleet_far']:>7.1f}% "
              f"{r['single_mean_radius_near_m_s']:>8.2f} {r['fleet_mean_radius_near_m_s']:>8.2f} "
              f"{r['single_mean_radius_far_m_s']:>8.2f} {r['fleet_mean_radius_far_m_s']:>8.2f} "
              f"{r['mean_nearest_other_km']:>8.2f} {r['fleet_mean_shared_m_s']:>6.2f} "
              f"{100 * r['fleet_shared_claimed']:>4.0f}%", flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=2)
        print(f"wrote {args.json}", file=sys.stderr)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
