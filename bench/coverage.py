"""``ewr bench coverage``: how often the true mean wind over an edge lies inside the per-edge ball the planner used.

Single UAV. For each wind log (``../shared/data/wind/``; the hold-out log of ``../shared/data/holdout/`` on its
own line, evaluated only, never used to tune anything) the truth simulator flies one vehicle on a seeded
waypoint pattern (as ``ewr bench estimator``: :class:`~sim_bridge.wind.field.TrueWindField`, vehicle
physics and telemetry at 10 Hz) and a cold-started estimator (``configs/estimator.toml``, a black box
here) reads its telemetry. Every ``--every`` simulated seconds after convergence, seeded random edges
around the UAV (midpoints uniformly 0-5 km away, 300-1000 m long, random headings) get the per-edge wind the
planner is handed (:func:`agent.core.planners.fleet.local_edge_wind`: the estimate everywhere, the
estimator's error in the estimate it uses as the shared part, plus each edge's own radius), and each edge's
**truth** is the mean wind the UAV will feel over it *at the time it would fly it* (now + distance /
``--arrival-speed``): the field's mean averaged over 5 points along the edge plus the turbulence and gusts
left in the mean of a fresh turbulence state flown along it at V_A (what the edge's energy follows; the
turbulence-free mean alone is reported beside it): inside means |W_true - W_hat| <= eps_W(e).

``--terms`` splits each regime's error into its sources (estimate vs the felt window mean, the turbulence
left in that mean, the window's track, space, age, the edge's own turbulence: :data:`COLS`) beside the
radius term meant for each; ``--fit-space N`` is the structure function's calibration on the shipped logs;
``--at-arrivals`` evaluates at waypoint arrivals (where the agent decides) instead of periodically.

Two per-edge radius models, side by side: ``linear`` (eps + 0.6 m/s per km) and ``structure`` (the
agent's: :class:`agent.core.wind.StructureFunction` of configs/agent.toml [wind_map], its sources in
quadrature). Near edges (< 1 km) and far edges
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


# columns of :func:`fly`'s rows (the first six are the coverage; the rest the ``--terms`` decomposition)
COLS = ("d_km", "err", "r_linear", "r_structure", "eps", "speed",
        "var", "r_space", "r_age", "r_track", "e_uav", "e_est", "e_turb", "e_track", "e_space", "e_age", "spread",
        "felt_spread", "len_m", "true_speed", "r_edge_turb", "e_edge_turb", "err_mean")
C = {k: i for i, k in enumerate(COLS)}


def fly(series, params, *, seed: int, duration_s: float, speedup: float, every_s: float, edges_per_eval: int,
        arrival_speed_m_s: float, structure, eps_per_km_m_s: float, turbulence: bool = True,
        wind_map=None, at_arrivals: bool = False, felt_truth: bool = True, at_launch: bool = False) -> dict:
    """One flight (``wind_map``: configs/agent.toml [wind_map], the eps_W a decision uses); returns per-sample rows, columns :data:`COLS`: distance km, |error| m/s, radius linear,
    radius structure, eps_W, |W_hat|, then the decomposition ``--terms`` reports: the decision's variability
    radius, the structure function's spatial and age radii; the actual error split into the estimate against
    the mean field at the UAV now (e_uav), against the wind the UAV felt over the estimator's window (e_est),
    the felt window mean against the mean field along the same track (e_turb: turbulence left in the mean),
    that track mean against the field at the UAV now (e_track), the edge's mean now against the UAV's point
    (e_space) and the edge's mean at its flight time against now (e_age); the measured spread radius, the
    felt wind's spread radius about the mean field (at the claim), the edge length and the true speed.

    ``at_launch``: the launch decision instead (the first of every sortie, where EWR decides the whole
    route on the least data): the UAV starts on the ground, climbs to the cruise height, hovers, and is
    evaluated once, at the first moment its estimate carries the window mean at that height (the agent's
    ``[flight] measure_before_launch``: :func:`agent.core.pipeline.window_mean_measured`); one row block
    per flight (``duration_s`` bounds the hover)."""
    from collections import deque

    from sim_bridge.vehicle.physics import Command, vehicle_from_config
    from sim_bridge.vehicle.telemetry import TelemetrySynth
    from sim_bridge.wind.field import TrueWindField

    from agent.core.estimation.estimator import WindEstimator
    from agent.core.pipeline import (WindMapParams, decision_mean, decision_track_km, estimate_record,
                                     window_mean_measured)

    wind_map = WindMapParams() if wind_map is None else wind_map
    cfg = sim_config(turbulence, 0.0)
    off = float(np.random.default_rng(seed).uniform(0.0, max(float(series.t_s[-1] - series.t_s[0])
                                                                - speedup * duration_s, 0.0)))
    cfg = dataclasses.replace(cfg, replay=dataclasses.replace(cfg.replay, speedup=speedup, start_offset_s=off))
    ss = np.random.SeedSequence(seed).spawn(6)
    field = TrueWindField(series, cfg.wind_field, rng=np.random.default_rng(ss[0]))
    turb = field.turbulence(np.random.default_rng(ss[1]))
    veh = vehicle_from_config(cfg, np.random.default_rng(ss[2]), start_alt_m=0.0 if at_launch else ALT_M)
    tel = TelemetrySynth(cfg.telemetry, np.random.default_rng(ss[3]), cells=cfg.battery.cells)
    cmds = ([Command(target_alt_m=ALT_M)] if at_launch else
            [Command(target_ne_m=w, target_alt_m=ALT_M) for w in waypoints(np.random.default_rng(ss[4]))])
    erng = np.random.default_rng(ss[5])
    trng = np.random.default_rng([seed, 99])      # the turbulence each edge's flight will meet
    from agent.adapters.toml_config import load_model_params

    va = load_model_params().uav.airspeed_m_s      # edges are flown at the cruise airspeed V_A
    est = WindEstimator(params)
    win_s = params.filter.variability_window_s
    kconf = math.sqrt(-2.0 * math.log(1.0 - structure.confidence))
    hist: deque = deque()         # (t, felt n, felt e, mean-field n, mean-field e) once per second
    s = veh.state
    k = 0
    every = max(int(round(every_s / DT_S)), 1)
    per_s = max(int(round(1.0 / DT_S)), 1)
    out = []
    for i in range(1, int(round(duration_s / DT_S)) + 1):
        w = turb.sample_neu(s.n_m, s.e_m, s.alt_m, s.t_s + DT_S, s.airspeed_m_s, DT_S)
        s = veh.step(cmds[k], w, DT_S)
        if i % per_s == 0 and not (at_launch and s.alt_m < ALT_M - 1.0):     # (a launch: at height only)
            hist.append((s.t_s, w[0], w[1], *field.mean_at(s.n_m, s.e_m, ALT_M, s.t_s)))
            while hist and hist[0][0] < s.t_s - win_s:
                hist.popleft()
        recs = tel.step(s)
        recs.sort(key=lambda r: r.available_t_s)
        for r in recs:
            est.feed(r, 1)
        arrived = s.arrived
        if arrived and not at_launch:
            k = (k + 1) % len(cmds)
        if at_launch:
            if s.alt_m < ALT_M - 1.0 or i % per_s:
                continue    # climbing; then once per second, as the launch hover looks
        elif (not arrived) if at_arrivals else (i % every):
            continue        # a decision: every `every` s, or (at_arrivals) where the agent decides, at a node
        e = est.estimate(s.t_s)
        if not e.converged:
            continue
        if at_launch and not window_mean_measured(estimate_record(e, s.t_s)):
            continue
        a, b, d_km = _edges(erng, (s.n_m, s.e_m), edges_per_eval)
        t_fly = s.t_s + d_km * 1000.0 / arrival_speed_m_s
        truth = _truth(field, a, b, t_fly)
        resid = _edge_turbulence(field, a, b, t_fly, va, trng) if felt_truth and turbulence else np.zeros_like(truth)
        now = _truth(field, a, b, np.full(d_km.size, s.t_s))
        rec = estimate_record(e, s.t_s)
        (mn, me), var = decision_mean(rec)                           # what a decision is handed
        eps = wind_map.decision_eps_m_s(rec)
        speed = math.hypot(mn, me)
        track_km = decision_track_km(rec)
        shared = structure.shared_radius_m_s(eps, var, track_km, speed)
        err_mean = np.hypot(truth[:, 0] - mn, truth[:, 1] - me)
        err = np.hypot(truth[:, 0] + resid[:, 0] - mn, truth[:, 1] + resid[:, 1] - me)
        ln = np.hypot(*(b - a).T)
        r_et = structure.edge_turbulence_m_s(e.variability_m_s, ln)
        h = np.asarray(hist)
        felt, track = h[:, 1:3].mean(axis=0), h[:, 3:5].mean(axis=0)
        fs = h[:, 1:3] - h[:, 3:5]
        felt_spread = kconf * math.sqrt(float((fs ** 2).sum()) / (2.0 * max(len(fs) - 1, 1)))
        un, ue = field.mean_at(s.n_m, s.e_m, ALT_M, s.t_s)
        n = d_km.size

        def col(x):
            return np.full(n, float(x))

        out.append(np.stack([
            d_km, err, eps + eps_per_km_m_s * d_km,
            shared + structure.radius_m_s(d_km, shared, speed, r_et), col(eps), col(speed),
            col(var), structure.space_radius_m_s(d_km, speed), structure.age_radius_m_s(d_km),
            col(structure.space_radius_m_s(track_km, speed) if track_km > 0 else 0.0),
            col(math.hypot(mn - un, me - ue)), col(math.hypot(mn - felt[0], me - felt[1])),
            col(math.hypot(felt[0] - track[0], felt[1] - track[1])),
            col(math.hypot(track[0] - un, track[1] - ue)),
            np.hypot(now[:, 0] - un, now[:, 1] - ue), np.hypot(truth[:, 0] - now[:, 0], truth[:, 1] - now[:, 1]),
            col(e.variability_m_s), col(felt_spread), ln, col(math.hypot(un, ue)), r_et,
            np.hypot(resid[:, 0], resid[:, 1]), err_mean], axis=1))
        if at_launch:
            break           # one launch decision per flight
    return {"rows": np.concatenate(out) if out else np.empty((0, len(COLS)))}


def _edge_turbulence(field, a, b, t_mid, airspeed_m_s: float, rng, dt_s: float = 0.5) -> np.ndarray:
    """The turbulence (and gusts) left in the mean wind a UAV feels flying each edge at ``airspeed_m_s``
    around ``t_mid``: a fresh turbulence state of the field per edge, sampled along the edge at ``dt_s``, its
    mean minus the field's mean wind at the same points ((k, 2), m/s)."""
    out = np.zeros((a.shape[0], 2))
    for i in range(a.shape[0]):
        ts = field.turbulence(rng)
        ln = math.hypot(b[i, 0] - a[i, 0], b[i, 1] - a[i, 1])
        n = max(int(round(ln / airspeed_m_s / dt_s)), 1)
        t0 = float(t_mid[i]) - 0.5 * n * dt_s
        acc_n = acc_e = 0.0
        for j in range(n):
            f = (j + 0.5) / n
            pn, pe = a[i, 0] + f * (b[i, 0] - a[i, 0]), a[i, 1] + f * (b[i, 1] - a[i, 1])
            t = t0 + j * dt_s
            wn, we, _ = ts.sample_neu(pn, pe, ALT_M, t, airspeed_m_s, dt_s if j else 0.0)
            mn, me = field.mean_at(pn, pe, ALT_M, t)
            acc_n += wn - mn
            acc_e += we - me
        out[i] = (acc_n / n, acc_e / n)
    return out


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
              structure, fleet_params=None, min_sigma_m_s: float = 0.1, turbulence: bool = True,
              wind_map=None) -> dict:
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
    from agent.core.pipeline import decision_inputs, decision_mean, decision_track_km, estimate_record

    from agent.core.pipeline import WindMapParams

    wind_map = WindMapParams() if wind_map is None else wind_map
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
    trng = np.random.default_rng([seed, 99])
    from agent.adapters.toml_config import load_model_params

    va = load_model_params().uav.airspeed_m_s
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
                                      n_edges=n, length_m=np.hypot(*(b - a).T))
        fw = decision_inputs(graph, model_params, {"t_s": float(t), "variability_m_s": e.variability_m_s}, ne,
                             wind_map, None, fleet_obs, fleet_params)
        rec = estimate_record(e, s.t_s)
        mean, var = decision_mean(rec)
        sw = local_edge_wind(graph, mean, wind_map.decision_eps_m_s(rec), e.tau_s, ne, structure=structure,
                             variability_m_s=var, track_km=decision_track_km(rec), spread_m_s=e.variability_m_s)
        t_fly = s.t_s + d_km * 1000.0 / arrival_speed_m_s
        truth = _truth(field, a, b, t_fly)
        if turbulence:       # the wind the UAV will feel over each edge (as the single-UAV rows)
            truth = truth + _edge_turbulence(field, a, b, t_fly, va, trng)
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


TERM_RADII = ("eps", "var", "r_track", "shared", "r_space", "r_age", "r_edge_turb")
TERM_ERRORS = ("err", "err_mean", "e_uav", "e_est", "e_turb", "e_track", "e_space", "e_age", "e_edge_turb")


def terms(rows: np.ndarray) -> dict:
    """``--terms``: per near/far, the coverage, each radius term's mean (the estimator's error in the
    decision's estimate, the turbulence left in it, the track's spatial term, the shared radius of the three
    in quadrature, the spatial, age and edge-turbulence radii), the 95th percentile of each part of the actual
    error (:func:`fly`), the share of samples where the shared radius covers the error at the UAV (e_uav) and
    the term with the largest mean radius."""
    near = rows[:, C["d_km"]] < NEAR_KM
    shared = np.sqrt(rows[:, C["eps"]] ** 2 + rows[:, C["var"]] ** 2 + rows[:, C["r_track"]] ** 2)
    out: dict = {}
    for part, m in (("near", near), ("far", ~near)):
        if not m.any():
            continue
        r = rows[m]
        d = {"n": int(m.sum()), "coverage": float((r[:, C["err"]] <= r[:, C["r_structure"]]).mean()),
             "coverage_mean_truth": float((r[:, C["err_mean"]] <= r[:, C["r_structure"]]).mean()),
             "radius": float(r[:, C["r_structure"]].mean()),
             "uav_covered": float((r[:, C["e_uav"]] <= shared[m]).mean())}
        for t in TERM_RADII:
            d[t] = float(shared[m].mean()) if t == "shared" else float(r[:, C[t]].mean())
        for t in TERM_ERRORS:
            d[f"p95_{t}"] = float(np.percentile(r[:, C[t]], 95))
        d["dominant"] = max(("shared", "r_space", "r_age", "r_edge_turb"), key=lambda t: d[t])
        out[part] = d
    return out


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
                    fleet_params=None, publish_s: float = 2.0, cluster_m: float = 500.0, wind_map=None,
                    at_arrivals: bool = False, at_launch: bool = False) -> dict:
    """One regime's row: single-UAV (the agent's structure ball) and, with ``fleet`` >= 2, fleet-map coverage,
    near and far, over ``flights`` seeded flights spread over the regime's series."""
    items = regime_items(regime)
    single, flt = [], []
    for j in range(flights):
        series, turb = items[j % len(items)]
        s = seed + 1000 * j + 17
        single.append(fly(series, params, seed=s, duration_s=flight_s, speedup=1.0, every_s=every_s,
                          edges_per_eval=edges, arrival_speed_m_s=arrival_speed_m_s, structure=structure,
                          eps_per_km_m_s=0.6, turbulence=turb, wind_map=wind_map, at_arrivals=at_arrivals,
                          at_launch=at_launch)["rows"])
        if fleet >= 2:
            flt.append(fly_fleet(series, params, model_params, seed=s, n_uavs=fleet, cluster_m=cluster_m,
                                 duration_s=flight_s, speedup=1.0, every_s=every_s, publish_s=publish_s,
                                 edges_per_eval=edges, arrival_speed_m_s=arrival_speed_m_s, structure=structure,
                                 fleet_params=fleet_params, turbulence=turb, wind_map=wind_map)["rows"])
    allrows = np.concatenate(single)
    r = summarize(allrows)
    out = {"regime": regime, "terms": terms(allrows), "samples_near": r["samples_near"], "samples_far": r["samples_far"],
           "single_near": r["structure_near"], "single_far": r["structure_far"],
           "single_mean_radius_far_m_s": r["structure_mean_radius_far_m_s"]}
    if flt:
        f = summarize_fleet(np.concatenate(flt))
        out.update(fleet_near=f["fleet_near"], fleet_far=f["fleet_far"],
                   fleet_mean_radius_far_m_s=f["fleet_mean_radius_far_m_s"])
    cols = [k for k in ("single_near", "single_far", "fleet_near", "fleet_far") if k in out]
    out["in_band"] = all(BAND[0] <= out[k] <= BAND[1] for k in cols if math.isfinite(out[k]))
    return out


SPACE_BINS_KM = ((0.0, 0.5), (0.5, 1.0), (1.0, 1.5), (1.5, 2.0), (2.0, 3.0), (3.0, 4.0), (4.0, 5.0))


def space_samples(*, worlds: int, times: int = 10, edges: int = 40, seed: int = 12345) -> np.ndarray:
    """The spatial structure alone, the structure function's calibration data: for every shipped log of
    ../shared/data/wind and ../shared/data/climate (never the hold-out), ``worlds`` seeded sim fields (zones,
    shear, vortex: configs/sim.toml [wind_field]), ``times`` random times and UAV positions in the delivery
    area, ``edges`` random edges around each (as the coverage flights: midpoints 0-5 km away, 300-1000 m):
    rows (midpoint distance km, |edge mean wind - wind at the UAV| m/s, |W| at the UAV m/s), same instant."""
    from sim_bridge.wind.field import TrueWindField
    from sim_bridge.wind.logs import read_wind_log

    from bench.estimator import AREA_M

    series = [read_log(p) for p in sorted(LOG_DIR.iterdir()) if p.suffix in (".csv", ".txt")]
    if CLIMATE_DIR.is_dir():
        series += [read_wind_log(p, max_gap_s=2 * 86400.0) for p in sorted(CLIMATE_DIR.glob("*_hourly.csv"))]
    cfg = sim_config(False, 0.0)
    out = []
    for ser in series:
        span = float(ser.t_s[-1] - ser.t_s[0]) / max(cfg.replay.speedup, 1e-9)
        for w in range(worlds):
            rng = np.random.default_rng([seed, w])
            field = TrueWindField(ser, cfg.wind_field, rng=np.random.default_rng([seed, w, 1]))
            for _ in range(times):
                t = float(rng.uniform(0.0, 0.95 * span))
                r, th = AREA_M * math.sqrt(rng.random()), 2 * math.pi * rng.random()
                u = np.array([r * math.cos(th), r * math.sin(th)])
                a, b, d = _edges(rng, u, edges)
                m = sum(field.mean_ne_m_s(a + f * (b - a), t, ALT_M) for f in np.linspace(0.0, 1.0, 5)) / 5.0
                wu = field.mean_ne_m_s(u[None, :], t, ALT_M)[0]
                out.append(np.stack([d, np.hypot(m[:, 0] - wu[0], m[:, 1] - wu[1]),
                                     np.full(d.size, math.hypot(*wu))], axis=1))
    return np.concatenate(out)


def space_fit_table(rows: np.ndarray, structure) -> list[dict]:
    """Per distance bin: the 95th percentile of the spatial error, the structure function's spatial radius
    there (mean) and the share it covers."""
    res = []
    for lo, hi in SPACE_BINS_KM:
        m = (rows[:, 0] >= lo) & (rows[:, 0] < hi)
        if not m.any():
            continue
        r = structure.space_radius_m_s(rows[m, 0], rows[m, 2])
        res.append({"lo_km": lo, "hi_km": hi, "n": int(m.sum()), "p95_m_s": float(np.percentile(rows[m, 1], 95)),
                    "radius_m_s": float(r.mean()), "covered": float((rows[m, 1] <= r).mean())})
    return res


def _main_fit_space(args, structure) -> int:
    rows = space_samples(worlds=args.fit_space)
    print(f"spatial structure on the shipped logs ({args.fit_space} worlds each, {rows.shape[0]} edges) against "
          f"[wind_map] a = {structure.near_m_s_per_km:g} m/s per km to {structure.near_km:g} km, exponent "
          f"{structure.exponent:g}, speed_frac {structure.speed_frac:g} x |W| from {structure.speed_km:g} km")
    print(f"{'d km':>9} {'n':>7} {'p95 m/s':>8} {'r(d)':>6} {'covered':>8}")
    tab = space_fit_table(rows, structure)
    for t in tab:
        print(f"{t['lo_km']:>4.1f}-{t['hi_km']:<4.1f} {t['n']:>7} {t['p95_m_s']:>8.2f} {t['radius_m_s']:>6.2f} "
              f"{100 * t['covered']:>7.1f}%")
    speed_bins = ((0, 3), (3, 6), (6, 9), (9, 30))
    print("p95 by |W| at the UAV (m/s), per distance bin (it grows with |W|: the gust zones scale the mean speed):")
    for lo, hi in SPACE_BINS_KM:
        m = (rows[:, 0] >= lo) & (rows[:, 0] < hi)
        cells = [f"|W| {a}-{b}: {np.percentile(rows[m & (rows[:, 2] >= a) & (rows[:, 2] < b), 1], 95):.2f}"
                 for a, b in speed_bins if (m & (rows[:, 2] >= a) & (rows[:, 2] < b)).sum() > 50]
        print(f"{lo:>4.1f}-{hi:<4.1f} " + "  ".join(cells))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(tab, fh, indent=2)
    return 0


def _print_terms(tm: dict) -> None:
    """The ``--terms`` lines of one regime (single UAV): radius terms (means) and actual error parts (p95)."""
    for part, d in tm.items():
        rad = " ".join(f"{t}={d[t]:.2f}" for t in TERM_RADII)
        err = " ".join(f"{t}={d['p95_' + t]:.2f}" for t in TERM_ERRORS)
        print(f"    {part:<4} cov {100 * d['coverage']:5.1f}% (of the turbulence-free mean "
              f"{100 * d['coverage_mean_truth']:5.1f}%) radius {d['radius']:.2f} [{rad}] dominant {d['dominant']}; "
              f"error p95 [{err}]; shared covers e_uav {100 * d['uav_covered']:.1f}%", flush=True)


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
                            fleet_params=load_fleet_wind_params(), publish_s=args.publish, cluster_m=args.cluster_m,
                            wind_map=args.wind_map, at_arrivals=args.at_arrivals, at_launch=args.at_launch)
        rows.append(r)

        def pct(k):
            return f"{100 * r[k]:>7.1f}%" if k in r and math.isfinite(r[k]) else f"{'-':>8}"

        def rad(k):
            return f"{r[k]:>8.2f}" if k in r and math.isfinite(r[k]) else f"{'-':>8}"

        print(f"{reg:<10} {r['samples_near']:>7} {r['samples_far']:>7} {pct('single_near')} {pct('single_far')} "
              f"{pct('fleet_near')} {pct('fleet_far')} {rad('single_mean_radius_far_m_s')} "
              f"{rad('fleet_mean_radius_far_m_s')} {'ok' if r['in_band'] else 'OUT'}", flush=True)
        if args.terms:
            _print_terms(r["terms"])
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=2)
        print(f"wrote {args.json}", file=sys.stderr)
    return 0 if all(r["in_band"] for r in rows) else 1


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ewr bench coverage", description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", metavar="PATH", help="write the rows as a JSON list")
    ap.add_argument("--flights", type=int, default=2, help="flights per log (default 2)")
    ap.add_argument("--flight-s", type=float, default=900.0, help="simulated seconds per flight (default 900)")
    ap.add_argument("--every", type=float, default=30.0, help="evaluation period, simulated s (default 30)")
    ap.add_argument("--edges", type=int, default=40, help="random edges per evaluation (default 40)")
    ap.add_argument("--speedup", type=float, default=1.0, help="log replay speed (1 = physical time)")
    ap.add_argument("--arrival-speed", type=float, default=10.0, help="ground speed to reach an edge, m/s")
    ap.add_argument("--eps-per-km", type=float, default=0.6, help="the linear model's growth (default 0.6)")
    ap.add_argument("--age-q", type=float, default=None,
                    help="override configs/agent.toml [wind_map] age_q_m2_s3")
    ap.add_argument("--fleet", type=int, default=0, metavar="K",
                    help="K >= 2: the fleet table (K clustered UAVs, single vs fleet wind map at uav0); 0 = single")
    ap.add_argument("--cluster-m", type=float, default=500.0, help="fleet: radius of the UAVs' common disk, m")
    ap.add_argument("--publish", type=float, default=2.0,
                    help="fleet: estimate publication period, s (configs/agent.toml [flight] decision_period_s)")
    ap.add_argument("--shared-fraction", type=float, default=None, metavar="ALPHA",
                    help="fleet: claim this fraction of the common error as eps_shared (default: [fleet_wind])")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--fit-space", type=int, default=0, metavar="N",
                    help="the structure function's calibration: the spatial error's 95th percentile per distance "
                         "on N seeded worlds per shipped log (wind and climate, never the hold-out) against "
                         "configs/agent.toml [wind_map]")
    ap.add_argument("--at-arrivals", action="store_true",
                    help="single UAV: evaluate where the agent decides, at each waypoint arrival (the UAV "
                         "decelerating at a node), instead of every --every s of cruise")
    ap.add_argument("--at-launch", action="store_true",
                    help="--regimes: evaluate the launch decision instead (climb, hover until the window mean is "
                         "measured, one evaluation per flight: --flights launches; --flight-s bounds the hover)")
    ap.add_argument("--terms", action="store_true",
                    help="--regimes: per regime and near/far, each radius term's mean and the 95th percentile of "
                         "each part of the actual error (estimate vs the field at the UAV, vs the felt window "
                         "mean, turbulence left in that mean, the track, space, age)")
    ap.add_argument("--logs", default="", help="comma list of log file names (default: every shipped log)")
    ap.add_argument("--regimes", default="", metavar="LIST",
                    help=f"'all' or a comma list of {', '.join(REGIMES)}: one row per regime (single UAV and, "
                         "with --fleet K, the fleet map), exit 1 if a row leaves the 92-98 %% band")
    args = ap.parse_args(argv)
    from agent.config import load_agent_config

    params = load_params()
    wind_map = load_agent_config().wind_map
    if args.age_q is not None:
        wind_map = dataclasses.replace(wind_map, age_q_m2_s3=args.age_q)
    structure = wind_map.structure_function(getattr(params, "confidence", 0.95))
    if structure is None:
        structure = dataclasses.replace(wind_map, radius="structure").structure_function(
            getattr(params, "confidence", 0.95))
    args.wind_map = wind_map
    logs = sorted(p for p in LOG_DIR.iterdir() if p.suffix in (".csv", ".txt") and p.name != "README.md")
    if args.logs:
        keep = set(args.logs.split(","))
        logs = [p for p in logs if p.name in keep]
    items = [(p, False) for p in logs] + ([(HOLDOUT, True)] if HOLDOUT.exists() else [])
    if args.fit_space:
        return _main_fit_space(args, structure)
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
                    structure=structure, eps_per_km_m_s=args.eps_per_km,
                    wind_map=args.wind_map)["rows"] for j in range(args.flights)]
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
                          fleet_params=fleet_params, wind_map=args.wind_map)["rows"] for j in range(args.flights)]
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
