"""The campaign runner: the paper's experiments in fast simulated time, with tables, figures and targets.

Experiments (``configs/paper.toml`` documents every knob):

- **main**: every method at every battery budget B (default EWR and the six baselines at B = 100 and
  B = 50, 100 trials each) on 10-customer / 2-UAV scenarios. Trials are PAIRED: trial i has one world
  (scenario seed, wind seed, replayed log, start offset, autopilot type) shared by every method and
  budget. The logs rotate with the trial index (``i mod n_logs``); the start offset is drawn from the
  trial's seed.
- **lambda**: EWR only, lambda_risk over ``[lambda_sensitivity] values``, at each budget, on the first
  ``trials`` main worlds (so it is paired with the main comparison too).
- **scalability**: EWR at the paper's six sizes (customers, UAVs) = (10, 2) ... (100, 12), B = 100,
  its own worlds; nodes, edges, planning ms per decision step and R_succ.
- **real-log table**: the main comparison at B = 100 in the paper's Table "real_wind_validation" format
  (every trial replays a real ASOS/METAR log, so this is a view of the main runs), with a per-log
  breakdown. An optional, explicitly labelled acceptance line can replay one extra log
  (``[real_log] acceptance_log``); nothing is ever tuned on it.

Each trial is a pure function of (config, experiment key): a row of the per-trial table. Rows are
appended to ``DIR/trials.jsonl`` (flushed) as they complete, so an interrupted campaign keeps every
finished trial and ``--resume`` skips them; ``DIR/trials.csv`` is rewritten, sorted, from the journal.
Only the timing columns (``planning_ms_*``, ``wall_s``) differ between runs or ``--jobs`` values.

Metrics (paper, "Evaluation Metrics"): a trial is a SUCCESS if every assigned delivery was made and every
UAV landed safely on the truck or at the depot, a RETURN FAILURE if any UAV ran out of energy in the air
(the truth battery: exhausted, voltage cutoff or power not deliverable), a SAFE ABORT otherwise. M_min is
the minimum over the mission (all UAVs, every decision that flies an edge) of the paper's
E_rem - E_t(e) - E_ret(u) - E_safe(t, e) - dE_W(t, e), computed by the core for every method alike from
the same estimate, clipped at -E_max (an eps ball reaching unflyable wind makes dE_W infinite).

Targets (stated in ``summary.json`` by the campaign itself, per budget): EWR has (1) the lowest R_fail of
all methods, each pairwise difference significant by a one-sided exact McNemar test at p < alpha;
(2) the highest mean M_min, each pairwise difference significant by a one-sided Wilcoxon signed-rank
test at p < alpha (with a paired-bootstrap CI of the mean difference); (3) an R_succ within
``succ_tolerance_pts`` of the best method or above it. They are measured, never tuned for.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from agent.adapters.toml_config import REPO_ROOT, load_model_params, load_sections
from agent.core._validate import check, check_finite_range
from agent.core.planners import PLANNERS
from agent.core.scenario import PAPER_SIZES, generate_scenario, paper_size
from agent.core.errors import ConfigError
from sim_bridge.experiments.fast_mission import FidelityParams, MissionSetup, run_mission

DEFAULT_CONFIG = REPO_ROOT / "configs" / "paper.toml"
ALL_METHODS = tuple(PLANNERS)

# The paper's numbers (LaTeX source, tables "real_wind_validation" and "scalability", section "Results").
PAPER_REAL_LOG_B100 = {   # method: (R_succ %, sd, R_fail %, sd, M_min Wh, sd)
    "SP-NoWind": (58.7, 3.9, 19.6, 2.8, -6.42, 1.31),
    "Energy-SP": (64.3, 3.6, 16.8, 2.5, -4.75, 1.18),
    "Online-Replan": (76.9, 3.1, 8.7, 1.9, 1.62, 0.74),
    "D* Lite": (78.4, 2.9, 7.9, 1.7, 2.08, 0.69),
    "EWR": (86.5, 2.4, 2.8, 0.9, 6.91, 0.86),
}
PAPER_SCALABILITY = {     # customers: (UAVs, nodes, edges, planning ms, sd, R_succ %, sd)
    10: (2, 42, 186, 3.8, 0.6, 93.1, 2.4), 20: (4, 78, 412, 7.6, 1.1, 91.7, 2.7),
    30: (6, 116, 728, 14.9, 2.3, 89.4, 3.1), 50: (8, 184, 1326, 31.5, 4.8, 86.8, 3.6),
    75: (10, 268, 2244, 64.2, 8.7, 83.5, 4.2), 100: (12, 352, 3486, 158.6, 15.4, 80.9, 4.8),
}
PAPER_MAIN_TEXT = {100.0: "EWR ~92 % (highest)", 50.0: "EWR > 75 % (highest)"}   # Fig. mission_success, text


# ============================================================================================ config

def _check_methods(key: str, methods: tuple[str, ...]) -> None:
    check(len(methods) > 0, key, "must list at least one method")
    for m in methods:
        check(m in PLANNERS, key, f"unknown method {m!r}; expected some of {list(PLANNERS)}")
    check(len(set(methods)) == len(methods), key, "lists a method twice")


def _check_budgets(key: str, budgets: tuple[float, ...]) -> None:
    check(len(budgets) > 0, key, "must list at least one budget")
    for b in budgets:
        check(math.isfinite(b) and 5.0 <= b <= 100.0, key, f"{b!r}: a budget is a % of E_max in [5, 100]")
    check(len(set(budgets)) == len(budgets), key, "lists a budget twice")


@dataclasses.dataclass(frozen=True)
class CampaignParams:
    """[campaign]: the main comparison and the model files."""

    seed: int = 20240601
    trials: int = 100
    methods: tuple[str, ...] = ALL_METHODS
    budgets_pct: tuple[float, ...] = (100.0, 50.0)
    customers: int = 10
    uavs: int = 0                       # 0 = the paper's UAV count for this size (2 at 10 customers)
    uav_config: str = "configs/uav.toml"
    sim_config: str = "configs/sim.toml"
    estimator_config: str = ""          # "" = configs/estimator.toml if it exists, else built-in defaults

    def __post_init__(self) -> None:
        check(isinstance(self.seed, int) and 0 <= self.seed < 2 ** 63, "seed", f"{self.seed!r} must be an int >= 0")
        check(isinstance(self.trials, int) and 1 <= self.trials <= 100_000, "trials",
              f"{self.trials!r} must be an integer in [1, 100000]")
        _check_methods("methods", self.methods)
        _check_budgets("budgets_pct", self.budgets_pct)
        check(isinstance(self.customers, int) and 1 <= self.customers <= 1000, "customers",
              f"{self.customers!r} must be an integer in [1, 1000]")
        check(isinstance(self.uavs, int) and 0 <= self.uavs <= 100, "uavs", f"{self.uavs!r} must be in [0, 100]")


@dataclasses.dataclass(frozen=True)
class WindReplayParams:
    """[wind]: which real logs are replayed and how."""

    logs: tuple[str, ...] = (
        "data/wind/iem_asos_CLE_2010-10-23_28_storm.csv", "data/wind/iem_asos_GRB_2010-10-23_28_storm.csv",
        "data/wind/iem_asos_MSP_2010-10-23_28_storm.csv", "data/wind/iem_asos_VOHY_2014-03_tab.txt",
        "data/wind/iem_hfmetar5min_CVG_2024-03-01_tab.txt")
    max_gap_s: float = 36000.0          # reader's longest accepted gap between reports (VOHY has 10 h gaps)
    speedup: float = 10.0               # log seconds per simulated second (the mean only; turbulence is physical)
    horizon_h: float = 3.0              # simulated hours a trial may need: offsets leave this much log after them

    def __post_init__(self) -> None:
        check(len(self.logs) > 0, "logs", "must list at least one wind log")
        check_finite_range("max_gap_s", self.max_gap_s, 0.0, 1e7, lo_open=True)
        check_finite_range("speedup", self.speedup, 0.0, 1e4, lo_open=True)
        check_finite_range("horizon_h", self.horizon_h, 0.0, 1000.0)


@dataclasses.dataclass(frozen=True)
class LambdaParams:
    """[lambda_sensitivity]: EWR's lambda_risk sweep."""

    enabled: bool = True
    values: tuple[float, ...] = (0.0, 0.5, 1.0, 2.0, 5.0)
    trials: int = 30
    budgets_pct: tuple[float, ...] = (100.0, 50.0)
    method: str = "EWR"

    def __post_init__(self) -> None:
        check(len(self.values) > 0 and all(math.isfinite(v) and 0.0 <= v <= 1e6 for v in self.values), "values",
              "must be a non-empty list of lambda values in [0, 1e6]")
        check(isinstance(self.trials, int) and 1 <= self.trials <= 100_000, "trials", f"{self.trials!r} must be >= 1")
        _check_budgets("budgets_pct", self.budgets_pct)
        check(self.method in PLANNERS, "method", f"unknown method {self.method!r}")


@dataclasses.dataclass(frozen=True)
class ScalabilityParams:
    """[scalability]: EWR at the paper's sizes."""

    enabled: bool = True
    sizes: tuple[int, ...] = tuple(r[0] for r in PAPER_SIZES)   # customers; UAVs from the paper's table
    trials: int = 10
    budget_pct: float = 100.0
    method: str = "EWR"

    def __post_init__(self) -> None:
        check(len(self.sizes) > 0 and all(isinstance(c, int) and 1 <= c <= 1000 for c in self.sizes), "sizes",
              "must be a non-empty list of customer counts in [1, 1000]")
        check(isinstance(self.trials, int) and 1 <= self.trials <= 100_000, "trials", f"{self.trials!r} must be >= 1")
        _check_budgets("budget_pct", (self.budget_pct,))
        check(self.method in PLANNERS, "method", f"unknown method {self.method!r}")


@dataclasses.dataclass(frozen=True)
class RealLogParams:
    """[real_log]: the paper's real-log validation table (a view of the main runs) and an acceptance line."""

    budget_pct: float = 100.0
    methods: tuple[str, ...] = ("SP-NoWind", "Energy-SP", "Online-Replan", "D* Lite", "EWR")
    acceptance_log: str = ""            # "" = none; a held-out log replayed ONLY as a labelled acceptance line
    acceptance_trials: int = 20

    def __post_init__(self) -> None:
        _check_budgets("budget_pct", (self.budget_pct,))
        _check_methods("methods", self.methods)
        check(isinstance(self.acceptance_trials, int) and 0 <= self.acceptance_trials <= 100_000,
              "acceptance_trials", f"{self.acceptance_trials!r} must be >= 0")


@dataclasses.dataclass(frozen=True)
class TargetParams:
    """[targets]: what the campaign checks about EWR, and how."""

    method: str = "EWR"
    alpha: float = 0.01
    succ_tolerance_pts: float = 5.0
    bootstrap_samples: int = 5000

    def __post_init__(self) -> None:
        check(self.method in PLANNERS, "method", f"unknown method {self.method!r}")
        check_finite_range("alpha", self.alpha, 0.0, 0.5, lo_open=True)
        check_finite_range("succ_tolerance_pts", self.succ_tolerance_pts, 0.0, 100.0)
        check(isinstance(self.bootstrap_samples, int) and 100 <= self.bootstrap_samples <= 10 ** 6,
              "bootstrap_samples", f"{self.bootstrap_samples!r} must be an integer in [100, 1e6]")


@dataclasses.dataclass(frozen=True)
class SnapshotParams:
    """[snapshots]: the routing-visualization figure (one traced mission)."""

    enabled: bool = True
    trial: int = 0
    method: str = "EWR"
    budget_pct: float = 100.0
    fractions: tuple[float, ...] = (0.1, 0.35, 0.6, 0.85)   # of the mission's duration

    def __post_init__(self) -> None:
        check(isinstance(self.trial, int) and self.trial >= 0, "trial", f"{self.trial!r} must be >= 0")
        check(self.method in PLANNERS, "method", f"unknown method {self.method!r}")
        _check_budgets("budget_pct", (self.budget_pct,))
        check(len(self.fractions) == 4 and all(0.0 <= f <= 1.0 for f in self.fractions), "fractions",
              "must be four fractions in [0, 1]")


SECTIONS: dict[str, type] = {
    "campaign": CampaignParams, "wind": WindReplayParams, "fidelity": FidelityParams,
    "lambda_sensitivity": LambdaParams, "scalability": ScalabilityParams, "real_log": RealLogParams,
    "targets": TargetParams, "snapshots": SnapshotParams,
}


@dataclasses.dataclass(frozen=True)
class CampaignConfig:
    """Everything a campaign needs, resolved (paths absolute, model files loaded)."""

    path: str
    campaign: CampaignParams
    wind: WindReplayParams
    fidelity: FidelityParams
    lambda_: LambdaParams
    scalability: ScalabilityParams
    real_log: RealLogParams
    targets: TargetParams
    snapshots: SnapshotParams
    params: Any                          # agent.core.params.ModelParams
    sim: Any                             # sim_bridge.params.SimConfig
    estimator: Any                       # agent.core.estimation.params.EstimatorParams
    log_paths: tuple[str, ...]
    acceptance_log_path: str

    @property
    def uavs(self) -> int:
        return self.campaign.uavs or paper_size(self.campaign.customers)[0]

    def fingerprint(self) -> str:
        """Hash of everything that changes a trial's VALUE given its key (not which trials exist)."""
        d = {"seed": self.campaign.seed, "customers": self.campaign.customers, "uavs": self.uavs,
             "wind": dataclasses.asdict(self.wind), "logs": [Path(p).name for p in self.log_paths],
             "fidelity": dataclasses.asdict(self.fidelity), "params": dataclasses.asdict(self.params),
             "sim": dataclasses.asdict(self.sim), "estimator": dataclasses.asdict(self.estimator),
             "acceptance_log": Path(self.acceptance_log_path).name if self.acceptance_log_path else ""}
        d["wind"].pop("logs")
        return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _resolve(p: str, where: str) -> Path:
    """A configured path: as given if it exists (absolute or relative to the working directory), else
    relative to the repository root."""
    cand = Path(p).expanduser()
    if cand.exists():
        return cand.resolve()
    alt = REPO_ROOT / p
    if alt.exists():
        return alt.resolve()
    raise ConfigError(f"{where}: file not found: {p!r} (looked in {Path.cwd()} and {REPO_ROOT})")


def load_campaign_config(path: str | Path | None = None) -> CampaignConfig:
    """Load ``configs/paper.toml`` (or ``path``) and the model files it names; errors name file, section, key."""
    from agent.core.estimation.params import SECTIONS as EST_SECTIONS, EstimatorParams
    from sim_bridge.params import load_sim_config

    path = Path(path) if path is not None else DEFAULT_CONFIG
    secs = load_sections(path, SECTIONS)
    c: CampaignParams = secs["campaign"]
    w: WindReplayParams = secs["wind"]
    rl: RealLogParams = secs["real_log"]
    params = load_model_params(_resolve(c.uav_config, f"{path}: [campaign] uav_config"))
    sim = load_sim_config(_resolve(c.sim_config, f"{path}: [campaign] sim_config"))
    if c.estimator_config:
        est_path = _resolve(c.estimator_config, f"{path}: [campaign] estimator_config")
    else:
        est_path = REPO_ROOT / "configs" / "estimator.toml"
    if est_path.exists():
        est = EstimatorParams.from_sections(load_sections(est_path, EST_SECTIONS))
    else:
        est = EstimatorParams()
    logs = tuple(str(_resolve(p, f"{path}: [wind] logs[{i}]")) for i, p in enumerate(w.logs))
    acc = str(_resolve(rl.acceptance_log, f"{path}: [real_log] acceptance_log")) if rl.acceptance_log else ""
    return CampaignConfig(str(path), c, w, secs["fidelity"], secs["lambda_sensitivity"], secs["scalability"], rl,
                          secs["targets"], secs["snapshots"], params, sim, est, logs, acc)


def with_trials(cfg: CampaignConfig, n: int) -> CampaignConfig:
    """``--trials N``: N main trials; the lambda, scalability and acceptance trial counts are capped at N."""
    if not (isinstance(n, int) and n >= 1):
        raise ConfigError(f"--trials: {n!r} must be an integer >= 1")
    return dataclasses.replace(
        cfg, campaign=dataclasses.replace(cfg.campaign, trials=n),
        lambda_=dataclasses.replace(cfg.lambda_, trials=min(cfg.lambda_.trials, n)),
        scalability=dataclasses.replace(cfg.scalability, trials=min(cfg.scalability.trials, n)),
        real_log=dataclasses.replace(cfg.real_log, acceptance_trials=min(cfg.real_log.acceptance_trials, n)))


# ============================================================================================ trials

EXPERIMENTS = ("main", "lambda", "scalability", "acceptance")
_FAMILY = {"main": 0, "lambda": 0, "scalability": 1, "acceptance": 2}   # lambda reuses the main worlds


@dataclasses.dataclass(frozen=True, order=True)
class TrialSpec:
    experiment: str
    method: str
    budget_pct: float
    lambda_risk: float                  # NaN = the configured value
    customers: int
    uavs: int
    trial: int

    @property
    def key(self) -> str:
        lam = "-" if math.isnan(self.lambda_risk) else f"{self.lambda_risk:g}"
        return f"{self.experiment}|{self.method}|{self.budget_pct:g}|{lam}|{self.customers}|{self.uavs}|{self.trial}"


def trial_specs(cfg: CampaignConfig, experiments: Iterable[str] = EXPERIMENTS) -> list[TrialSpec]:
    exps = set(experiments)
    out: list[TrialSpec] = []
    c = cfg.campaign
    nan = math.nan
    if "main" in exps:
        for i in range(c.trials):
            for b in c.budgets_pct:
                for m in c.methods:
                    out.append(TrialSpec("main", m, b, nan, c.customers, cfg.uavs, i))
    lp = cfg.lambda_
    if "lambda" in exps and lp.enabled:
        for i in range(lp.trials):
            for b in lp.budgets_pct:
                for lam in lp.values:
                    out.append(TrialSpec("lambda", lp.method, b, float(lam), c.customers, cfg.uavs, i))
    sp = cfg.scalability
    if "scalability" in exps and sp.enabled:
        for n in sp.sizes:
            for i in range(sp.trials):
                out.append(TrialSpec("scalability", sp.method, sp.budget_pct, nan, n, paper_size(n)[0], i))
    rl = cfg.real_log
    if "acceptance" in exps and cfg.acceptance_log_path and rl.acceptance_trials:
        for i in range(rl.acceptance_trials):
            for m in rl.methods:
                out.append(TrialSpec("acceptance", m, rl.budget_pct, nan, c.customers, cfg.uavs, i))
    return out


def world_seeds(cfg: CampaignConfig, spec: TrialSpec) -> dict:
    """The trial's world, shared by every method and budget: a pure function of (seed, family, size, trial)."""
    ss = np.random.SeedSequence([cfg.campaign.seed, _FAMILY[spec.experiment], spec.customers, spec.trial])
    a = ss.generate_state(4)
    n_logs = 1 if spec.experiment == "acceptance" else len(cfg.log_paths)
    ap = cfg.fidelity.autopilot
    if ap == "alternate":
        ap = ("ardupilot", "px4")[spec.trial % 2]
    return {"scenario_seed": int(a[0]), "wind_seed": int(a[1]), "log_index": spec.trial % n_logs,
            "offset_u": float(a[2]) / 2.0 ** 32, "autopilot": ap}


# ---- worker -----------------------------------------------------------------------------------------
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


# ============================================================================================ runner

class Progress:
    """A progress bar on stderr (a line per ~5 % when stderr is not a terminal)."""

    def __init__(self, total: int, done: int = 0, stream=None, enabled: bool = True):
        self.total, self.done0, self.done = total, done, done
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.t0 = time.perf_counter()
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self._last_pct = -100.0

    def rate(self) -> float:
        el = time.perf_counter() - self.t0
        return (self.done - self.done0) / el if el > 0 else 0.0

    def update(self, n: int = 1) -> None:
        self.done += n
        if not self.enabled or self.total == 0:
            return
        pct = 100.0 * self.done / self.total
        if not self.tty and pct - self._last_pct < 5.0 and self.done < self.total:
            return
        self._last_pct = pct
        r = self.rate()
        left = (self.total - self.done) / r if r > 0 else math.inf
        eta = f"{int(left // 60)}m{int(left % 60):02d}s" if math.isfinite(left) else "?"
        w = 30
        fill = int(w * self.done / self.total)
        line = (f"campaign [{'#' * fill}{'.' * (w - fill)}] {self.done}/{self.total} trials "
                f"{r:5.2f} trials/s ETA {eta}")
        self.stream.write(("\r" + line) if self.tty else (line + "\n"))
        self.stream.flush()

    def close(self) -> None:
        if self.enabled and self.tty:
            self.stream.write("\n")
            self.stream.flush()


JOURNAL = "trials.jsonl"
META = "campaign_meta.json"


def read_journal(path: Path) -> dict[str, dict]:
    """Rows of a journal keyed by trial key; a torn last line (an interrupted write) is ignored."""
    rows: dict[str, dict] = {}
    if not path.exists():
        return rows
    with path.open() as fh:
        for line in fh:
            line = line.strip()
            if not line:
                continue
            try:
                r = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(r, dict) and "key" in r:
                rows[r["key"]] = r
    return rows


def _prepare_out(cfg: CampaignConfig, out: Path, resume: bool) -> dict[str, dict]:
    out.mkdir(parents=True, exist_ok=True)
    meta_p, jp = out / META, out / JOURNAL
    fp = cfg.fingerprint()
    if resume:
        if meta_p.exists():
            meta = json.loads(meta_p.read_text())
            if meta.get("fingerprint") != fp:
                raise ConfigError(
                    f"{out}: --resume with a different configuration (fingerprint {meta.get('fingerprint')} "
                    f"of the existing trials, {fp} now): seeds, wind, fidelity or model parameters changed; "
                    "use a new --out")
        rows = read_journal(jp)
        # rewrite it from the rows that parsed: drops a torn last line so new rows start on a fresh line
        tmp = jp.with_suffix(".jsonl.tmp")
        tmp.write_text("".join(json.dumps(r) + "\n" for r in rows.values()))
        tmp.replace(jp)
    else:
        if jp.exists() and jp.stat().st_size > 0:
            raise ConfigError(f"{out}: already holds a campaign ({jp.name}); pass --resume to continue it "
                              "or choose another --out")
        rows = {}
        jp.write_text("")
    meta_p.write_text(json.dumps({"fingerprint": fp, "config": cfg.path}, indent=2))
    return rows


def run_campaign(cfg: CampaignConfig, out: str | Path, *, jobs: int = 1, resume: bool = False,
                 experiments: Iterable[str] = EXPERIMENTS, progress: bool = True, figures: bool = True,
                 stream=None, argv: list[str] | None = None) -> dict:
    """Run (or continue) a campaign into ``out``; returns the summary. Raises KeyboardInterrupt after saving."""
    out = Path(out)
    stream = stream or sys.stderr
    exps = tuple(e for e in EXPERIMENTS if e in set(experiments))
    rows = _prepare_out(cfg, out, resume)
    specs = trial_specs(cfg, exps)
    todo = [s for s in specs if s.key not in rows]
    # longest first (large scalability trials), then in order: better load balance, same results
    todo.sort(key=lambda s: (-s.customers, s.experiment != "main", s.trial, s.budget_pct, s.method))
    bar = Progress(len(specs), len(specs) - len(todo), stream, progress)
    t0 = time.perf_counter()
    n_new = 0
    interrupted = False
    jp = out / JOURNAL
    with jp.open("a") as fh:
        def keep(row: dict) -> None:
            nonlocal n_new
            rows[row["key"]] = row
            fh.write(json.dumps(row) + "\n")
            fh.flush()
            n_new += 1
            bar.update()

        try:
            if todo and jobs <= 1:
                init_worker(cfg, in_pool=False)
                for s in todo:
                    keep(run_trial(s))
            elif todo:
                import multiprocessing as mp

                ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context()
                pool = ctx.Pool(processes=jobs, initializer=init_worker, initargs=(cfg,))
                try:
                    for row in pool.imap_unordered(run_trial, todo, chunksize=1):
                        keep(row)
                    pool.close()
                except BaseException:
                    pool.terminate()
                    raise
                finally:
                    pool.join()
        except KeyboardInterrupt:
            interrupted = True
        finally:
            bar.close()
    wall = time.perf_counter() - t0
    write_csv(out / "trials.csv", rows.values())
    if interrupted:
        stream.write(f"ewr campaign: interrupted; {len(rows)} of {len(specs)} trials kept in {jp} "
                     f"(rerun with --resume to continue)\n")
        raise KeyboardInterrupt
    summary = summarize(cfg, [rows[s.key] for s in specs])
    summary["run"] = {"command": "ewr campaign " + " ".join(argv) if argv is not None else None,
                      "config": cfg.path, "fingerprint": cfg.fingerprint(), "jobs": jobs,
                      "trials_total": len(specs), "trials_run_now": n_new, "trials_resumed": len(specs) - len(todo),
                      "wall_s": round(wall, 2), "trials_per_s": round(n_new / wall, 3) if wall > 0 else None,
                      "cpu_count": os.cpu_count(), "fidelity": fidelity_text(cfg)}
    (out / "summary.json").write_text(json.dumps(_clean(summary), indent=2, allow_nan=False))
    (out / "tables.md").write_text(markdown_tables(cfg, summary))
    if figures:
        from sim_bridge.experiments import figures as figs

        snap = snapshot_trace(cfg) if cfg.snapshots.enabled else None
        summary["figures"] = figs.write_all(out, cfg, summary, [rows[s.key] for s in specs], snap)
        (out / "summary.json").write_text(json.dumps(_clean(summary), indent=2, allow_nan=False))
    return summary


def write_csv(path: Path, rows: Iterable[dict]) -> None:
    import csv

    order = {e: i for i, e in enumerate(EXPERIMENTS)}
    morder = {m: i for i, m in enumerate(PLANNERS)}
    rs = sorted(rows, key=lambda r: (order.get(r["experiment"], 9), r["customers"], -r["budget_pct"],
                                     r["lambda_risk"], morder.get(r["method"], 99), r["trial"]))
    tmp = path.with_suffix(".csv.tmp")
    with tmp.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(CSV_COLUMNS), extrasaction="ignore")
        w.writeheader()
        for r in rs:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in CSV_COLUMNS})
    tmp.replace(path)


def fidelity_text(cfg: CampaignConfig) -> str:
    f = cfg.fidelity
    return (f"truth physics + Dryden turbulence at {f.physics_hz:g} Hz; telemetry to the estimator: "
            f"GLOBAL_POSITION_INT {f.position_rate_hz:g} Hz, ATTITUDE {f.attitude_rate_hz:g} Hz, autopilot wind "
            f"report ({f.autopilot}: WIND/WIND_COV) {f.wind_report_rate_hz:g} Hz, BATTERY_STATUS "
            f"{f.battery_rate_hz:g} Hz; decisions at every waypoint ({f.acceptance_radius_m:g} m acceptance); "
            f"log mean replayed at {cfg.wind.speedup:g}x; UAVs of a fleet simulated in turn (decoupled routing)")


def snapshot_trace(cfg: CampaignConfig) -> dict:
    """Re-fly one trial with the decision trace on (for the routing-snapshot figure)."""
    sp = cfg.snapshots
    spec = TrialSpec("main", sp.method, sp.budget_pct, math.nan, cfg.campaign.customers, cfg.uavs, sp.trial)
    series = [_load_series(p, cfg.wind.max_gap_s) for p in cfg.log_paths]
    setup, ws, s = _setup(cfg, spec, series, None)
    from sim_bridge.experiments.fast_mission import make_field

    field = make_field(setup, cfg.sim)
    r = run_mission(setup, sp.method, cfg.params, cfg.sim, cfg.estimator, cfg.fidelity, field=field, trace=True)
    return {"setup": setup, "field": field, "result": r, "log": s.station, "spec": spec}


# ============================================================================================ statistics

def _rate(x: list[int]) -> tuple[float, float]:
    n = len(x)
    if n == 0:
        return math.nan, math.nan
    p = sum(x) / n
    return 100.0 * p, 100.0 * math.sqrt(p * (1.0 - p) / n)


def aggregate(rows: list[dict]) -> dict:
    """R_succ, R_fail, safe-abort rate (with binomial standard errors), M_min, planning ms, ... of some rows."""
    n = len(rows)
    s, s_se = _rate([r["success"] for r in rows])
    f, f_se = _rate([r["return_failure"] for r in rows])
    a, a_se = _rate([r["safe_abort"] for r in rows])
    mm = np.array([r["m_min_wh"] for r in rows if r["m_min_wh"] is not None], dtype=float)
    pm = np.array([r["planning_ms_mean"] for r in rows if r.get("planning_ms_mean") is not None], dtype=float)

    def stat(x: np.ndarray, fn):
        return float(fn(x)) if x.size else None

    return {
        "trials": n, "R_succ": s, "R_succ_se": s_se, "R_fail": f, "R_fail_se": f_se,
        "safe_abort": a, "safe_abort_se": a_se,
        "M_min_mean": stat(mm, np.mean), "M_min_std": stat(mm, lambda v: np.std(v, ddof=1) if v.size > 1 else 0.0),
        "M_min_median": stat(mm, np.median), "M_min_n": int(mm.size),
        "M_min_neg_frac": stat(mm, lambda v: np.mean(v < 0.0)),
        "M_min_clipped_frac": stat(mm, lambda v: np.mean(v <= -99.999)),
        "planning_ms_mean": stat(pm, np.mean),
        "planning_ms_std": stat(pm, lambda v: np.std(v, ddof=1) if v.size > 1 else 0.0),
        "deliveries_mean": float(np.mean([r["deliveries"] for r in rows])) if n else None,
        "assigned_mean": float(np.mean([r["assigned"] for r in rows])) if n else None,
        "energy_used_wh_mean": float(np.mean([r["energy_used_wh"] or 0.0 for r in rows])) if n else None,
        "est_err_m_s_mean": stat(np.array([r["est_err_m_s"] for r in rows if r["est_err_m_s"] is not None]), np.mean),
    }


def mcnemar_less(a: list[int], b: list[int]) -> dict:
    """Exact one-sided McNemar test that method A fails less often than B on paired binary outcomes."""
    from scipy.stats import binomtest

    n01 = sum(1 for x, y in zip(a, b) if x and not y)     # A failed, B did not
    n10 = sum(1 for x, y in zip(a, b) if y and not x)     # B failed, A did not
    p = binomtest(n01, n01 + n10, 0.5, alternative="less").pvalue if n01 + n10 else 1.0
    return {"a_only": n01, "b_only": n10, "p": float(p)}


def paired_greater(a: np.ndarray, b: np.ndarray, n_boot: int, alpha: float, seed: int = 0) -> dict:
    """One-sided Wilcoxon signed-rank test that A > B, plus a paired-bootstrap CI of mean(A - B)."""
    from scipy.stats import wilcoxon

    d = a - b
    if d.size == 0:
        return {"n": 0, "mean_diff": None, "p": 1.0, "ci": [None, None]}
    if np.all(d == 0):
        p = 1.0
    else:
        p = float(wilcoxon(d, alternative="greater", zero_method="wilcox").pvalue)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, d.size, size=(n_boot, d.size))
    means = d[idx].mean(axis=1)
    lo, hi = np.quantile(means, [alpha, 1.0])        # one-sided (1 - alpha) lower bound
    return {"n": int(d.size), "mean_diff": float(d.mean()), "p": p, "ci": [float(lo), float(hi)],
            "boot_p": float(np.mean(means <= 0.0))}


def targets(cfg: CampaignConfig, main_rows: list[dict]) -> dict:
    tp = cfg.targets
    me = tp.method
    out: dict = {"method": me, "alpha": tp.alpha, "tests": "R_fail: exact one-sided McNemar (binomial on discordant "
                 "pairs); M_min: one-sided Wilcoxon signed-rank on paired trials with both M_min defined, plus a "
                 "paired-bootstrap one-sided CI of the mean difference; R_succ: within succ_tolerance_pts of the "
                 "best method or above", "budgets": {}}
    all_pass = True
    for b in cfg.campaign.budgets_pct:
        rows_b = [r for r in main_rows if r["budget_pct"] == b]
        by = {}
        for r in rows_b:
            by.setdefault(r["method"], {})[r["trial"]] = r
        if me not in by:
            continue
        others = [m for m in cfg.campaign.methods if m != me and m in by]
        agg = {m: aggregate(list(by[m].values())) for m in by}
        res = {"R_fail": {}, "M_min": {}, "R_succ": {}}
        ok_fail = ok_mmin = True
        for m in others:
            trials = sorted(set(by[me]) & set(by[m]))
            a = [by[me][t]["return_failure"] for t in trials]
            o = [by[m][t]["return_failure"] for t in trials]
            mc = mcnemar_less(a, o)
            passed = agg[me]["R_fail"] < agg[m]["R_fail"] and mc["p"] < tp.alpha
            res["R_fail"][m] = {"ewr": agg[me]["R_fail"], "other": agg[m]["R_fail"], **mc, "pass": passed}
            ok_fail &= passed
            pairs = [(by[me][t]["m_min_wh"], by[m][t]["m_min_wh"]) for t in trials
                     if by[me][t]["m_min_wh"] is not None and by[m][t]["m_min_wh"] is not None]
            ea = np.array([p[0] for p in pairs], dtype=float)
            oa = np.array([p[1] for p in pairs], dtype=float)
            pg = paired_greater(ea, oa, tp.bootstrap_samples, tp.alpha, seed=int(b))
            passed = pg["n"] > 0 and pg["mean_diff"] > 0 and pg["p"] < tp.alpha
            res["M_min"][m] = {"ewr_mean": float(ea.mean()) if ea.size else None,
                               "other_mean": float(oa.mean()) if oa.size else None, **pg, "pass": passed}
            ok_mmin &= passed
        best = max(others, key=lambda m: agg[m]["R_succ"]) if others else None
        best_v = agg[best]["R_succ"] if best else -math.inf
        ok_succ = agg[me]["R_succ"] >= best_v - tp.succ_tolerance_pts
        res["R_succ"] = {"ewr": agg[me]["R_succ"], "best_other": best, "best_other_value": best_v,
                         "tolerance_pts": tp.succ_tolerance_pts, "pass": ok_succ}
        res["pass"] = {"lowest_R_fail": ok_fail, "highest_M_min": ok_mmin, "R_succ_within_tolerance": ok_succ,
                       "all": ok_fail and ok_mmin and ok_succ}
        all_pass &= ok_fail and ok_mmin and ok_succ
        notes = []
        for m, v in res["R_fail"].items():
            if not v["pass"]:
                notes.append(f"R_fail: {me} {v['ewr']:.1f} % vs {m} {v['other']:.1f} % (McNemar p = {v['p']:.3g})")
        for m, v in res["M_min"].items():
            if not v["pass"]:
                notes.append(f"M_min: {me} vs {m}: mean difference {v['mean_diff']} Wh over {v['n']} paired trials "
                             f"(Wilcoxon p = {v['p']:.3g})")
        if not ok_succ:
            notes.append(f"R_succ: {me} {agg[me]['R_succ']:.1f} % vs best {best} {best_v:.1f} % "
                         f"(more than {tp.succ_tolerance_pts:g} points below)")
        res["notes"] = notes
        out["budgets"][f"B={b:g}"] = res
    out["all_pass"] = all_pass
    out["M_min_pairs"] = ("M_min is undefined for a trial in which no UAV flew an edge (every sortie refused at "
                          "launch); such trials are left out of the M_min means and of the paired M_min tests")
    return out


def summarize(cfg: CampaignConfig, rows: list[dict]) -> dict:
    main = [r for r in rows if r["experiment"] == "main"]
    s: dict = {"main": {}, "lambda": {}, "scalability": [], "real_log": {}, "paper": {
        "real_log_B100": PAPER_REAL_LOG_B100, "scalability": PAPER_SCALABILITY,
        "main_text": {f"B={k:g}": v for k, v in PAPER_MAIN_TEXT.items()}}}
    for b in cfg.campaign.budgets_pct:
        s["main"][f"B={b:g}"] = {m: aggregate([r for r in main if r["budget_pct"] == b and r["method"] == m])
                                 for m in cfg.campaign.methods}
    lam = [r for r in rows if r["experiment"] == "lambda"]
    for b in cfg.lambda_.budgets_pct:
        s["lambda"][f"B={b:g}"] = {f"{v:g}": aggregate([r for r in lam if r["budget_pct"] == b
                                                        and r["lambda_risk"] == float(v)])
                                   for v in cfg.lambda_.values} if lam else {}
    sc = [r for r in rows if r["experiment"] == "scalability"]
    for n in (cfg.scalability.sizes if sc else ()):
        rs = [r for r in sc if r["customers"] == n]
        if rs:
            a = aggregate(rs)
            s["scalability"].append({"customers": n, "uavs": rs[0]["uavs"], "nodes": rs[0]["nodes"],
                                     "edges": rs[0]["edges"], **a})
    rl = cfg.real_log
    b = rl.budget_pct
    per_log: dict = {}
    for m in rl.methods:
        rs = [r for r in main if r["budget_pct"] == b and r["method"] == m]
        if rs:
            s["real_log"].setdefault("all_logs", {})[m] = aggregate(rs)
            for lg in sorted({r["log"] for r in rs}):
                per_log.setdefault(lg, {})[m] = aggregate([r for r in rs if r["log"] == lg])
    s["real_log"]["per_log"] = per_log
    acc = [r for r in rows if r["experiment"] == "acceptance"]
    if acc:
        s["real_log"]["acceptance"] = {
            "label": "held-out log, acceptance only (never used for tuning)", "log": acc[0]["log"],
            "methods": {m: aggregate([r for r in acc if r["method"] == m]) for m in rl.methods}}
    s["targets"] = targets(cfg, main) if main else {}
    return s


def _clean(o):
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {str(k): _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    if isinstance(o, (np.floating,)):
        return _clean(float(o))
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.bool_,)):
        return bool(o)
    return o


# ============================================================================================ tables

def _f(x, nd: int = 1, pm=None) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    s = f"{x:.{nd}f}"
    if pm is not None and isinstance(pm, (int, float)) and math.isfinite(pm):
        s += f" ± {pm:.{nd}f}"
    return s


def markdown_tables(cfg: CampaignConfig, s: dict) -> str:
    L: list[str] = ["# EWR campaign results", ""]
    run = s.get("run", {})
    L += [f"Config `{cfg.path}`, fingerprint `{cfg.fingerprint()}`. Fidelity: {fidelity_text(cfg)}.", "",
          "Rates are % of trials ± binomial standard error; M_min is mean ± standard deviation over trials "
          "(Wh, clipped at -E_max, over the `M_min n` trials in which some UAV flew an edge; `neg` = share of "
          "those with M_min < 0, `clip` = share at the clip); "
          "planning ms is the mean per decision step (estimate -> per-edge wind -> step context -> decide).", ""]
    if run:
        L += [f"Wall time {run.get('wall_s')} s for {run.get('trials_run_now')} trials "
              f"({run.get('trials_per_s')} trials/s, --jobs {run.get('jobs')}; "
              f"{run.get('trials_resumed')} resumed).", ""]
    for bk, ms in s["main"].items():
        L += [f"## Main comparison, {bk} (paper, text: {s['paper']['main_text'].get(bk, '-')})", "",
              "| method | trials | R_succ % | R_fail % | safe abort % | M_min Wh | M_min median | M_min n | neg | clip "
              "| deliveries | energy Wh | planning ms |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for m, a in ms.items():
            L.append(f"| {m} | {a['trials']} | {_f(a['R_succ'], 1, a['R_succ_se'])} | "
                     f"{_f(a['R_fail'], 1, a['R_fail_se'])}"
                     f" | {_f(a['safe_abort'], 1, a['safe_abort_se'])} | {_f(a['M_min_mean'], 2, a['M_min_std'])}"
                     f" | {_f(a['M_min_median'], 2)} | {a['M_min_n']} | {_f(a['M_min_neg_frac'], 2)}"
                     f" | {_f(a['M_min_clipped_frac'], 2)}"
                     f" | {_f(a['deliveries_mean'], 2)}/{_f(a['assigned_mean'], 0)} | {_f(a['energy_used_wh_mean'], 0)}"
                     f" | {_f(a['planning_ms_mean'], 2, a['planning_ms_std'])} |")
        L.append("")
    rl = s.get("real_log", {})
    if rl.get("all_logs"):
        L += [f"## Validation under real-world wind-log replay, B = {cfg.real_log.budget_pct:g} (paper's table format)",
              "", "Every trial replays a real log (rotated over the shipped logs); paper values beside.", "",
              "| Method | R_succ (%) | R_fail (%) | M_min (Wh) | paper R_succ | paper R_fail | paper M_min |",
              "|---|---|---|---|---|---|---|"]
        for m, a in rl["all_logs"].items():
            p = PAPER_REAL_LOG_B100.get(m)
            pp = (f"{p[0]} ± {p[1]} | {p[2]} ± {p[3]} | {p[4]} ± {p[5]}" if p else "- | - | -")
            L.append(f"| {m} | {_f(a['R_succ'], 1, a['R_succ_se'])} | {_f(a['R_fail'], 1, a['R_fail_se'])} | "
                     f"{_f(a['M_min_mean'], 2, a['M_min_std'])} | {pp} |")
        L += ["", "Per log (R_succ / R_fail / mean M_min):", "",
              "| log | " + " | ".join(cfg.real_log.methods) + " |", "|---" * (len(cfg.real_log.methods) + 1) + "|"]
        for lg, ms in rl.get("per_log", {}).items():
            cells = []
            for m in cfg.real_log.methods:
                a = ms.get(m)
                cells.append(f"{_f(a['R_succ'], 0)} / {_f(a['R_fail'], 0)} / {_f(a['M_min_mean'], 1)} (n={a['trials']})"
                             if a else "-")
            L.append(f"| {lg} | " + " | ".join(cells) + " |")
        L.append("")
        acc = rl.get("acceptance")
        if acc:
            L += [f"**Acceptance line ({acc['label']}: {acc['log']})**", "",
                  "| Method | R_succ (%) | R_fail (%) | M_min (Wh) | trials |", "|---|---|---|---|---|"]
            for m, a in acc["methods"].items():
                L.append(f"| {m} | {_f(a['R_succ'], 1, a['R_succ_se'])} | {_f(a['R_fail'], 1, a['R_fail_se'])} | "
                         f"{_f(a['M_min_mean'], 2, a['M_min_std'])} | {a['trials']} |")
            L.append("")
    if s.get("scalability"):
        L += [f"## Scalability ({cfg.scalability.method}, B = {cfg.scalability.budget_pct:g}; paper values beside)", "",
              "| Customers | UAVs | Nodes | Edges | Planning ms/step | R_succ (%) | trials "
              "| paper: UAVs, nodes, edges, "
              "ms, R_succ |", "|---|---|---|---|---|---|---|---|"]
        for r in s["scalability"]:
            p = PAPER_SCALABILITY.get(r["customers"])
            pp = f"{p[0]}, {p[1]}, {p[2]}, {p[3]} ± {p[4]}, {p[5]} ± {p[6]}" if p else "-"
            L.append(f"| {r['customers']} | {r['uavs']} | {r['nodes']} | {r['edges']} | "
                     f"{_f(r['planning_ms_mean'], 2, r['planning_ms_std'])} | {_f(r['R_succ'], 1, r['R_succ_se'])} | "
                     f"{r['trials']} | {pp} |")
        L.append("")
    if any(s.get("lambda", {}).values()):
        L += [f"## Lambda sensitivity ({cfg.lambda_.method})", "",
              "| budget | lambda | trials | R_succ % | R_fail % | M_min Wh | deliveries |",
              "|---|---|---|---|---|---|---|"]
        for bk, vs in s["lambda"].items():
            for v, a in vs.items():
                L.append(f"| {bk} | {v} | {a['trials']} | {_f(a['R_succ'], 1, a['R_succ_se'])} | "
                         f"{_f(a['R_fail'], 1, a['R_fail_se'])} | {_f(a['M_min_mean'], 2, a['M_min_std'])} | "
                         f"{_f(a['deliveries_mean'], 2)} |")
        L.append("")
    t = s.get("targets") or {}
    if t.get("budgets"):
        L += [f"## Targets ({t['method']}, alpha = {t['alpha']:g}): {'PASS' if t['all_pass'] else 'NOT MET'}", "",
              t["tests"] + ".", ""]
        for bk, res in t["budgets"].items():
            ps = res["pass"]
            L += [f"### {bk}: lowest R_fail {'PASS' if ps['lowest_R_fail'] else 'FAIL'}, highest M_min "
                  f"{'PASS' if ps['highest_M_min'] else 'FAIL'}, R_succ within {res['R_succ']['tolerance_pts']:g} pts "
                  f"{'PASS' if ps['R_succ_within_tolerance'] else 'FAIL'} "
                  f"(EWR {_f(res['R_succ']['ewr'])} %, best other "
                  f"{res['R_succ']['best_other']} {_f(res['R_succ']['best_other_value'])} %)", "",
                  "| vs | R_fail EWR / other | discordant (EWR only / other only) | McNemar p | M_min EWR / other "
                  "| mean diff (lower bound) | Wilcoxon p | pass R_fail / M_min |", "|---|---|---|---|---|---|---|---|"]
            for m, rf in res["R_fail"].items():
                mm = res["M_min"][m]
                L.append(f"| {m} | {_f(rf['ewr'])} / {_f(rf['other'])} | {rf['a_only']} / {rf['b_only']} | "
                         f"{rf['p']:.2g} | {_f(mm['ewr_mean'], 2)} / {_f(mm['other_mean'], 2)} | "
                         f"{_f(mm['mean_diff'], 2)} ({_f(mm['ci'][0], 2)}) | {mm['p']:.2g} | "
                         f"{'yes' if rf['pass'] else 'no'} / {'yes' if mm['pass'] else 'no'} |")
            L.append("")
            for note in res.get("notes", []):
                L.append(f"- not met: {note}")
            L.append("")
        L += [t.get("M_min_pairs", "") + ".", ""]
    return "\n".join(L) + "\n"
