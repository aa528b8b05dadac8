"""One campaign trial: the per-process worker state (config, parsed wind logs, warmed-up kernels), the trial's
mission set-up from its world seeds, and :func:`run_trial`, a pure function of (config, spec) giving one
row of the per-trial table."""

from __future__ import annotations

import dataclasses
import math
import signal
import time
from pathlib import Path

import numpy as np

from agent.core.planners import PLANNERS
from agent.core.scenario import generate_scenario
from sim_bridge.experiments.campaign.config import CampaignConfig, TrialSpec, world_seeds
from sim_bridge.experiments.fast_mission import MissionSetup, run_mission

_W: dict = {}


def _load_series(path: str, max_gap_s: float):
    from sim_bridge.wind.logs import read_wind_log

    return read_wind_log(path, max_gap_s=max_gap_s)


def init_worker(cfg: CampaignConfig, in_pool: bool = True) -> None:
    """Per-process state: the config, the parsed logs, warmed-up compiled kernels."""
    if in_pool:
        signal.signal(signal.SIGINT, signal.SIG_IGN)   # the parent handles Ctrl-C and terminates the pool
        try:
            import numba

            numba.set_num_threads(1)                  # one process per core: no nested threads
        except Exception:  # noqa: BLE001 - numba absent or already configured
            pass
    _W.clear()
    _W["cfg"] = cfg
    _W["series"] = [_load_series(p, cfg.wind.max_gap_s) for p in cfg.log_paths]
    _W["acceptance"] = _load_series(cfg.acceptance_log_path, cfg.wind.max_gap_s) if cfg.acceptance_log_path else None
    _warm_up(cfg)


def _warm_up(cfg: CampaignConfig) -> None:
    """Load the compiled kernels (numba, cached on disk) before any planning time is measured."""
    from agent.core.planners.fleet import local_edge_wind
    from agent.core.planners import make_planner
    from agent.core.step import UavObservation, graph_and_windows
    from sim_bridge.experiments.fast_mission import step_context

    sc = generate_scenario(10, 2, seed=1)
    g, win = graph_and_windows(sc)
    wind = local_edge_wind(g, (3.0, 1.0), 1.0, 2.0, g.ne_m[0], None)
    goal = sc.assignment[0][0]
    for m in PLANNERS:
        obs = UavObservation(0, 1.0, int(sc.depot), int(goal), "outbound_loaded", cfg.params.uav.payload_kg,
                             90.0, 2.0)
        ctx = step_context(g, cfg.params, 1.0, wind, win, [obs])
        d = make_planner(m).decide(ctx, obs)
        if d.edge is not None:
            ctx.margin_terms(obs, np.array([d.edge]))


def _setup(cfg: CampaignConfig, spec: TrialSpec, series_list, acceptance):
    ws = world_seeds(cfg, spec)
    series = acceptance if spec.experiment == "acceptance" else series_list[ws["log_index"]]
    t = np.asarray(series.t_s, dtype=float)
    span = float(t[-1] - t[0]) if t.size else 0.0
    room = max(span - cfg.wind.speedup * cfg.wind.horizon_h * 3600.0, 0.0)
    offset = ws["offset_u"] * room
    sc = generate_scenario(spec.customers, spec.uavs, seed=ws["scenario_seed"])
    setup = MissionSetup(sc, series, offset, cfg.wind.speedup, ws["wind_seed"], ws["autopilot"], spec.budget_pct)
    return setup, ws, series


def _params_for(cfg: CampaignConfig, spec: TrialSpec):
    if math.isnan(spec.lambda_risk):
        return cfg.params
    return dataclasses.replace(cfg.params, planner=dataclasses.replace(cfg.params.planner,
                                                                       lambda_risk=spec.lambda_risk))


def _num(x: float, nd: int = 4):
    return round(float(x), nd) if x is not None and math.isfinite(x) else None


TIMING_COLUMNS = ("planning_ms_mean", "planning_ms_max", "wall_s")
CSV_COLUMNS = ("key", "experiment", "method", "budget_pct", "lambda_risk", "customers", "uavs", "nodes", "edges",
               "trial", "scenario_seed", "wind_seed", "log", "start_offset_h", "autopilot", "outcome",
               "success", "return_failure", "safe_abort", "m_min_wh", "deliveries", "assigned",
               "energy_used_wh", "sorties", "decisions", "flight_time_s", "sim_steps", "est_err_m_s",
               "est_eps_m_s", "crash_reason", "planning_ms_mean", "planning_ms_max", "wall_s")


def run_trial(spec: TrialSpec) -> dict:
    """One trial in this process (after :func:`init_worker`): the row of the per-trial table."""
    cfg: CampaignConfig = _W["cfg"]
    t0 = time.perf_counter()
    setup, ws, series = _setup(cfg, spec, _W["series"], _W["acceptance"])
    params = _params_for(cfg, spec)
    r = run_mission(setup, spec.method, params, cfg.sim, cfg.estimator, cfg.fidelity)
    sc = setup.scenario
    return {
        "key": spec.key, "experiment": spec.experiment, "method": spec.method, "budget_pct": spec.budget_pct,
        "lambda_risk": float(params.planner.lambda_risk), "customers": spec.customers, "uavs": spec.uavs,
        "nodes": sc.n_nodes, "edges": sc.n_edges, "trial": spec.trial, "scenario_seed": ws["scenario_seed"],
        "wind_seed": ws["wind_seed"], "log": series.station or Path(str(series.source)).name,
        "start_offset_h": round(setup.start_offset_s / 3600.0, 4), "autopilot": ws["autopilot"],
        "outcome": r.outcome, "success": int(r.outcome == "success"),
        "return_failure": int(r.outcome == "return_failure"), "safe_abort": int(r.outcome == "safe_abort"),
        "m_min_wh": _num(r.m_min_wh), "deliveries": r.deliveries, "assigned": r.assigned,
        "energy_used_wh": _num(r.energy_used_wh), "sorties": r.sorties, "decisions": r.decisions,
        "flight_time_s": _num(r.flight_time_s, 2), "sim_steps": r.sim_steps, "est_err_m_s": _num(r.est_err_m_s),
        "est_eps_m_s": _num(r.est_eps_m_s), "crash_reason": r.crash_reason,
        "planning_ms_mean": _num(r.planning_ms_mean), "planning_ms_max": _num(r.planning_ms_max),
        "wall_s": _num(time.perf_counter() - t0, 3),
    }
