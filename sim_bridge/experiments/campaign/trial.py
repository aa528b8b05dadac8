"""One campaign trial: the per-process worker state (config, parsed wind logs, warmed-up kernels), the trial's
mission set-up from its world seeds, and :func:`run_trial`, a pure function of (config, spec) giving one
row of the per-trial table."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import signal
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from agent.core.planners import PLANNERS
from agent.core.scenario import generate_scenario
from sim_bridge.experiments.campaign.config import CampaignConfig, TrialSpec, with_claim, world_seeds
from sim_bridge.experiments.fast_mission import MissionSetup, TruckDelay, run_mission

_W: dict = {}


def _load_series(path: str, max_gap_s: float):
    from sim_bridge.wind.logs import read_wind_log

    return read_wind_log(path, max_gap_s=max_gap_s)


@dataclasses.dataclass(frozen=True)
class WorkerContext:
    """All a worker needs besides the installed package: the config and the parsed wind logs (read once by
    the caller and shipped, so a remote worker needs no data files)."""

    cfg: CampaignConfig
    series: tuple                       # the [wind] logs, in order (main, lambda and scalability rotate them)
    sweep_series: dict                  # file name -> series, for the [sweep] logs
    acceptance: Any                     # the acceptance log's series, or None
    token: str                          # identifies (fingerprint, logs): names the Dask tasks of this campaign

    @classmethod
    def load(cls, cfg: CampaignConfig) -> WorkerContext:
        gap = cfg.wind.max_gap_s
        series = tuple(_load_series(p, gap) for p in cfg.log_paths)
        sweep = {Path(p).name: _load_series(p, gap) for p in cfg.sweep_log_paths + cfg.stress_log_paths}
        acc = _load_series(cfg.acceptance_log_path, gap) if cfg.acceptance_log_path else None
        ident = [cfg.fingerprint(), [Path(p).name for p in cfg.log_paths], sorted(sweep), cfg.acceptance_log_path]
        token = hashlib.sha256(json.dumps(ident).encode()).hexdigest()[:16]
        return cls(cfg, series, sweep, acc, token)


def init_context(ctx: WorkerContext, in_pool: bool = False, single_thread: bool = False) -> None:
    """Per-process state from a context: config, logs, warmed-up compiled kernels. ``in_pool``: the parent
    handles Ctrl-C; ``single_thread``: one process per core, so no nested numba threads."""
    if in_pool:
        signal.signal(signal.SIGINT, signal.SIG_IGN)   # the parent handles Ctrl-C and terminates the pool
    if in_pool or single_thread:
        try:
            import numba

            numba.set_num_threads(1)
        except Exception:  # noqa: BLE001 - numba absent or already configured
            pass
    _W.clear()
    _W["ctx"] = ctx
    _warm_up(ctx.cfg)
    _W["warm"] = True


def init_worker(cfg: CampaignConfig, in_pool: bool = True) -> None:
    """Per-process state from a config (reads the logs here)."""
    init_context(WorkerContext.load(cfg), in_pool=in_pool)


_WARM_LOCK = threading.Lock()


def run_trial_in(ctx: WorkerContext, spec: TrialSpec) -> dict:
    """A distributed task: one trial of ``ctx`` on whichever worker runs it. The context travels with the
    task (several campaigns may share a cluster, a worker may run several threads); the compiled kernels
    are warmed up once per process."""
    warm_up_process(ctx)
    return run_trial(spec, ctx)


def run_trials_in(ctx: WorkerContext, specs: list) -> list[dict]:
    """A distributed task of several trials (one scheduler round trip for the batch), rows in order."""
    warm_up_process(ctx)
    return [run_trial(s, ctx) for s in specs]


_CONTEXTS: dict[str, WorkerContext] = {}       # token -> context, installed on a Dask worker by its plugin


def install_context(ctx: WorkerContext) -> None:
    """A Dask worker's copy of a campaign's context (its plugin calls this at every worker's start, a
    worker that the nanny restarted after a crash too: nothing of the campaign lives only in one worker)."""
    _CONTEXTS[ctx.token] = ctx


def remove_context(token: str) -> None:
    _CONTEXTS.pop(token, None)


def run_trials_of(token: str, specs: list) -> list[dict]:
    """A Dask task: several trials of the campaign ``token``, whose context this worker's plugin holds."""
    ctx = _CONTEXTS.get(token)
    if ctx is None:
        raise RuntimeError(f"campaign {token}: this Dask worker has no context for it (its worker plugin "
                           f"was not installed; known: {sorted(_CONTEXTS) or 'none'})")
    return run_trials_in(ctx, specs)


def warm_up_process(ctx: WorkerContext) -> None:
    """Once per process (thread-safe): load the compiled kernels; no nested numba threads per task."""
    if not _W.get("warm"):
        with _WARM_LOCK:
            if not _W.get("warm"):
                _warm_up(ctx.cfg)
                _W["warm"] = True
    try:
        import numba

        numba.set_num_threads(1)                      # per calling thread
    except Exception:  # noqa: BLE001 - numba absent or already configured
        pass


def _warm_up(cfg: CampaignConfig) -> None:
    """Load the compiled kernels (numba, cached on disk) before any planning time is measured."""
    from sim_bridge.vehicle.flight_kernel import warm_up as warm_flight

    warm_flight()
    from agent.core.planners.fleet import local_edge_wind
    from agent.core.planners import make_planner
    from agent.core.step import UavObservation, graph_and_windows
    from agent.core.planners.fleet import fleet_context

    sc = generate_scenario(10, 2, seed=1)
    g, win = graph_and_windows(sc)
    wind = local_edge_wind(g, (3.0, 1.0), 1.0, 2.0, g.ne_m[0], None)
    goal = sc.assignment[0][0]
    for m in PLANNERS:
        obs = UavObservation(0, 1.0, int(sc.depot), int(goal), "outbound_loaded", cfg.params.uav.payload_kg,
                             90.0, 2.0)
        ctx = fleet_context(g, cfg.params, 1.0, wind, win, [obs])
        d = make_planner(m).decide(ctx, obs)
        if d.edge is not None:
            ctx.margin_terms(obs, np.array([d.edge]))


def _setup(cfg: CampaignConfig, spec: TrialSpec, ctx: WorkerContext):
    """The trial's mission: its scenario, its log from the offset its seed draws, its turbulence seed."""
    ws = world_seeds(cfg, spec)
    if spec.experiment == "acceptance":
        series, log_file = ctx.acceptance, Path(cfg.acceptance_log_path).name
    elif spec.log:
        series, log_file = ctx.sweep_series[spec.log], spec.log
    else:
        series, log_file = ctx.series[ws["log_index"]], Path(cfg.log_paths[ws["log_index"]]).name
    ws = dict(ws, log_file=log_file)
    t = np.asarray(series.t_s, dtype=float)
    span = float(t[-1] - t[0]) if t.size else 0.0
    sc = generate_scenario(spec.customers, spec.uavs, seed=ws["scenario_seed"])
    horizon = cfg.wind.speedup * mission_horizon_s(cfg, sc)
    if cfg.climate.enabled and not spec.log and spec.experiment != "acceptance":
        import sim_bridge.experiments.campaign.climate as cl

        lat_lon = cl.station_lat_lon(cfg.climate, series.station, series.source)
        rng = np.random.default_rng([ws["scenario_seed"], ws["wind_seed"], 21])   # the world's, paired
        t0 = cl.draw_start_s(series, horizon, cfg.climate, lat_lon, rng)
        offset = t0 - float(t[0])
        ws["season"] = cl.season_of(t0, lat_lon[0] if lat_lon else None)
    else:
        offset = ws["offset_u"] * max(span - horizon, 0.0)
        ws["season"] = ""
    ws["start_utc"] = _utc(float(t[0]) + offset) if t.size else ""
    setup = MissionSetup(sc, series, offset, cfg.wind.speedup, ws["wind_seed"], ws["autopilot"], spec.budget_pct)
    return setup, ws, series


def _utc(t_s: float) -> str:
    import datetime as dt

    return dt.datetime.fromtimestamp(t_s, tz=dt.timezone.utc).strftime("%Y-%m-%d %H:%M")


MISSION_TAIL_S = 1800.0     # after the truck is back: the last sorties' flights home


def mission_horizon_s(cfg: CampaignConfig, scenario) -> float:
    """Simulated seconds of log a trial's start offset leaves after it: ``[wind] horizon_h``, or the
    scenario's own span when longer (the truck's tour plus :data:`MISSION_TAIL_S`), so a large mission
    (the scalability sizes' tours run 3-15 h) never replays past the log's end, where the wind would
    hold its last report."""
    return max(cfg.wind.horizon_h * 3600.0, float(scenario.truck_return_s) + MISSION_TAIL_S)


def _params_for(cfg: CampaignConfig, spec: TrialSpec):
    if math.isnan(spec.lambda_risk):
        return cfg.params
    return dataclasses.replace(cfg.params, planner=dataclasses.replace(cfg.params.planner,
                                                                       lambda_risk=spec.lambda_risk))


def _num(x: float, nd: int = 4):
    return round(float(x), nd) if x is not None and math.isfinite(x) else None


TIMING_COLUMNS = ("planning_ms_mean", "planning_ms_max", "wall_s")
TRUCK_KEYS = ("at_s", "delay_s", "affected", "waited", "diverted", "landed", "over_budget", "landed_without_truck",
              "return_failures")
REFUSAL_CHECKS = ("filter", "margin", "lookahead")     # agent.core.explain's deciding checks; others: "other"
RECOURSE_KEYS = ("refusals", "retried", "retried_delivered", "handed_back", "handed_delivered", "handed_to_truck")
RECOURSE_COLUMNS = RECOURSE_KEYS + tuple(f"refused_{c}" for c in REFUSAL_CHECKS + ("other",))
CSV_COLUMNS = ("key", "experiment", "method", "budget_pct", "lambda_risk", "customers", "uavs", "nodes", "edges",
               "trial", "scenario_seed", "wind_seed", "log", "log_file", "start_offset_h", "autopilot", "outcome",
               "success", "return_failure", "safe_abort", "m_min_wh", "deliveries", "assigned",
               "energy_used_wh", "sorties", "decisions", "flight_time_s", "sim_steps", "est_err_m_s",
               "est_eps_m_s", "crash_reason", "edges_flown", "edges_outside", "truth_inside", "planning_ms_mean",
               "planning_ms_max", "wall_s") + tuple(f"truck_{k}" for k in TRUCK_KEYS) + ("start_utc", "season"
               ) + RECOURSE_COLUMNS


def run_trial(spec: TrialSpec, ctx: WorkerContext | None = None) -> dict:
    """One trial (of ``ctx``, else of this process's :func:`init_context`): the row of the per-trial table."""
    ctx = ctx if ctx is not None else _W["ctx"]
    t0 = time.perf_counter()
    setup, ws, series = _setup(ctx.cfg, spec, ctx)
    cfg, method = with_claim(ctx.cfg, spec.method)     # "EWR conf C": EWR at claim level C
    params = _params_for(cfg, spec)
    late = None
    if spec.experiment == "truck_delay":
        td = cfg.truck_delay
        t_draw = td.at_s(cfg.campaign.seed, spec.trial)
        late = TruckDelay(td.delay_s, at_s=t_draw) if td.when == "at" else TruckDelay(td.delay_s, after_s=t_draw)
    r = run_mission(setup, method, params, cfg.sim, cfg.estimator, cfg.fidelity, agent=cfg.agent,
                    truck_delay=late)
    sc = setup.scenario
    tk = r.truck or {}
    return {
        "key": spec.key, "experiment": spec.experiment, "method": spec.method, "budget_pct": spec.budget_pct,
        "lambda_risk": float(params.planner.lambda_risk), "customers": spec.customers, "uavs": spec.uavs,
        "nodes": sc.n_nodes, "edges": sc.n_edges, "trial": spec.trial, "scenario_seed": ws["scenario_seed"],
        "wind_seed": ws["wind_seed"], "log": series.station or ws["log_file"],
        "log_file": ws["log_file"],
        "start_offset_h": round(setup.start_offset_s / 3600.0, 4), "autopilot": ws["autopilot"],
        "outcome": r.outcome, "success": int(r.outcome == "success"),
        "return_failure": int(r.outcome == "return_failure"), "safe_abort": int(r.outcome == "safe_abort"),
        "m_min_wh": _num(r.m_min_wh), "deliveries": r.deliveries, "assigned": r.assigned,
        "energy_used_wh": _num(r.energy_used_wh), "sorties": r.sorties, "decisions": r.decisions,
        "flight_time_s": _num(r.flight_time_s, 2), "sim_steps": r.sim_steps, "est_err_m_s": _num(r.est_err_m_s),
        "est_eps_m_s": _num(r.est_eps_m_s), "crash_reason": r.crash_reason,
        # did the true mean wind stay inside the claimed disk on every flown edge (fast_mission.edge_truth_inside)
        "edges_flown": r.edges_flown, "edges_outside": r.edges_outside, "truth_inside": int(r.edges_outside == 0),
        "planning_ms_mean": _num(r.planning_ms_mean), "planning_ms_max": _num(r.planning_ms_max),
        "wall_s": _num(time.perf_counter() - t0, 3),
        # the late-truck stress experiment only (None elsewhere): fast_mission.MissionResult.truck
        **{f"truck_{k}": (_num(tk[k], 2) if isinstance(tk.get(k), float) else tk.get(k)) for k in TRUCK_KEYS},
        "start_utc": ws["start_utc"], "season": ws["season"] or None,
        # recourse (agent.core.sortie.RecoursePolicy) and every refusal by the check that decided it
        **{k: int(r.recourse.get(k, 0)) for k in RECOURSE_KEYS},
        **{f"refused_{c}": int(r.refusal_checks.get(c, 0)) for c in REFUSAL_CHECKS},
        "refused_other": int(sum(n for c, n in r.refusal_checks.items() if c not in REFUSAL_CHECKS)),
    }
