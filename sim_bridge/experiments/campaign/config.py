"""Campaign configuration: the ``configs/paper.toml`` sections as validated dataclasses, the trial list and
each trial's world (a pure function of the seed, the world family, the size and the trial index)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from agent.adapters.toml_config import CONFIG_DIR, REPO_ROOT, load_model_params, load_section, load_sections, read_toml
from agent.core._validate import check, check_finite_range
from agent.core.errors import ConfigError
from agent.core.planners import PLANNERS
from agent.core.scenario import PAPER_SIZES, paper_size
from sim_bridge.experiments.fast_mission import FidelityParams

DEFAULT_CONFIG = CONFIG_DIR / "paper.toml"
from sim_bridge.experiments.fast_mission import CLAIRVOYANT, REFERENCES  # noqa: E402

ALL_METHODS = tuple(PLANNERS) + REFERENCES      # every name a [campaign] methods list may hold
DEFAULT_METHODS = tuple(PLANNERS) + (CLAIRVOYANT,)   # the paper's seven and the clairvoyant reference row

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


def _check_methods(key: str, methods: tuple[str, ...]) -> None:
    check(len(methods) > 0, key, "must list at least one method")
    for m in methods:
        check(m in ALL_METHODS, key, f"unknown method {m!r}; expected some of {list(ALL_METHODS)}")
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
    methods: tuple[str, ...] = DEFAULT_METHODS
    budgets_pct: tuple[float, ...] = (100.0, 50.0)
    customers: int = 10
    uavs: int = 0                       # 0 = the paper's UAV count for this size (2 at 10 customers)
    uav_config: str = "configs/uav.toml"
    sim_config: str = "configs/sim.toml"
    estimator_config: str = ""          # "" = configs/estimator.toml if it exists, else built-in defaults
    agent_config: str = "configs/agent.toml"   # how the UAV flies ([flight], [wind_map]): what the agent flies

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

    logs: tuple[str, ...] = (           # read in place from the shared data folder (sim_bridge.wind.data)
        "../shared/data/wind/iem_asos_CLE_2010-10-23_28_storm.csv",
        "../shared/data/wind/iem_asos_GRB_2010-10-23_28_storm.csv",
        "../shared/data/wind/iem_asos_MSP_2010-10-23_28_storm.csv", "../shared/data/wind/iem_asos_VOHY_2014-03_tab.txt",
        "../shared/data/wind/iem_hfmetar5min_CVG_2024-03-01_tab.txt")
    max_gap_s: float = 36000.0          # reader's longest accepted gap between reports (VOHY has 10 h gaps)
    speedup: float = 1.0                # log seconds per simulated second (the mean only): 1 = physical time
    horizon_h: float = 3.0              # simulated hours a trial may need at least (trial.mission_horizon_s)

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


@dataclasses.dataclass(frozen=True)
class SweepParams:
    """[sweep]: a grid of paired trials, one cell per (log, method, budget, lambda, size).

    Trial i of every cell shares one world draw (scenario seed, turbulence seed, log offset fraction,
    autopilot), so each axis is compared paired. The first value of each axis is its reference."""

    enabled: bool = False
    logs: tuple[str, ...] = ("../shared/data/wind/*.csv",)   # globs of IEM ASOS/METAR files
    methods: tuple[str, ...] = ("EWR", "Online-Replan")
    budgets_pct: tuple[float, ...] = (100.0,)
    lambda_values: tuple[float, ...] = ()               # () = the configured lambda_risk only
    sizes: tuple[int, ...] = (10,)                      # customers; UAVs from the paper's table
    trials: int = 10                                    # paired trials per cell
    confidence: float = 0.95                            # two-sided paired-bootstrap CI of each axis difference
    bootstrap_samples: int = 2000

    def __post_init__(self) -> None:
        check(len(self.logs) > 0 and all(isinstance(g, str) and g for g in self.logs), "logs",
              "must list at least one glob of wind-log files")
        _check_methods("methods", self.methods)
        _check_budgets("budgets_pct", self.budgets_pct)
        check(all(math.isfinite(v) and 0.0 <= v <= 1e6 for v in self.lambda_values), "lambda_values",
              "must be lambda values in [0, 1e6] (or [] for the configured one)")
        check(len(set(self.lambda_values)) == len(self.lambda_values), "lambda_values", "lists a value twice")
        check(len(self.sizes) > 0 and all(isinstance(c, int) and 1 <= c <= 1000 for c in self.sizes), "sizes",
              "must be a non-empty list of customer counts in [1, 1000]")
        check(len(set(self.sizes)) == len(self.sizes), "sizes", "lists a size twice")
        check(isinstance(self.trials, int) and 1 <= self.trials <= 100_000, "trials",
              f"{self.trials!r} must be an integer in [1, 100000]")
        check(isinstance(self.confidence, float) and 0.5 <= self.confidence < 1.0, "confidence",
              f"{self.confidence!r} must be a level in [0.5, 1)")
        check(isinstance(self.bootstrap_samples, int) and 100 <= self.bootstrap_samples <= 10 ** 6,
              "bootstrap_samples", f"{self.bootstrap_samples!r} must be an integer in [100, 1e6]")

    def cells(self) -> int:
        return len(self.methods) * len(self.budgets_pct) * max(len(self.lambda_values), 1) * len(self.sizes)


@dataclasses.dataclass(frozen=True)
class TruckDelayParams:
    """[truck_delay]: the late-truck stress experiment (issue 11.4), off by default and never in the headline
    tables. Trial i flies main world i; a mission time is drawn uniformly from [at_min_s, at_max_s] (its own
    seed); ``when = "turn_back"``: the truck becomes ``delay_s`` late when the first UAV turns back toward a
    truck stop after that time (when a late truck matters), ``"at"``: at that time; the coordinator announces
    it at once (:class:`sim_bridge.experiments.fast_mission.TruckDelay`)."""

    enabled: bool = False
    when: str = "turn_back"
    delay_s: float = 900.0
    at_min_s: float = 300.0
    at_max_s: float = 3300.0
    trials: int = 20
    budget_pct: float = 100.0
    methods: tuple[str, ...] = ("EWR",)

    def __post_init__(self) -> None:
        check(self.when in ("turn_back", "at"), "when", f"{self.when!r} must be 'turn_back' or 'at'")
        check_finite_range("delay_s", self.delay_s, 0.0, 86_400.0, lo_open=True)
        check_finite_range("at_min_s", self.at_min_s, 0.0, 1e6)
        check_finite_range("at_max_s", self.at_max_s, self.at_min_s, 1e6)
        check(isinstance(self.trials, int) and 1 <= self.trials <= 100_000, "trials",
              f"{self.trials!r} must be an integer in [1, 100000]")
        _check_budgets("budget_pct", (self.budget_pct,))
        _check_methods("methods", self.methods)

    def at_s(self, seed: int, trial: int) -> float:
        """Trial ``trial``'s delay time: uniform in [at_min_s, at_max_s], a pure function of (seed, trial)."""
        u = float(np.random.SeedSequence([seed, 11, trial]).generate_state(1)[0]) / 2.0 ** 32
        return self.at_min_s + u * (self.at_max_s - self.at_min_s)


@dataclasses.dataclass(frozen=True)
class ClimateParams:
    """[climate]: the operations climate (sim_bridge/experiments/campaign/climate.py gives the rules): the
    main worlds start in daylight anywhere in the [wind] logs' years, never on or across a long gap; the
    storm logs are a separate stress line."""

    enabled: bool = False
    max_gap_s: float = 10800.0          # a trial never starts on or flies through a gap longer than this
    daylight: str = "sun"               # "sun" (sunrise-sunset at the station) | "fixed" | "any"
    fixed_hours_utc: tuple[float, float] = (12.0, 22.0)   # daylight = "fixed": [open, close) UTC hours
    stations: tuple[tuple[str, float, float], ...] = ()   # (station id, latitude deg N, longitude deg E)
    draws: int = 1000                   # rejection draws per trial before the config is refused
    stress_logs: tuple[str, ...] = ()   # globs: the storm stress line (experiment "stress"), never the headline
    stress_trials: int = 20             # paired trials of the stress line (rotating over its logs)

    def __post_init__(self) -> None:
        check_finite_range("max_gap_s", self.max_gap_s, 0.0, 1e7, lo_open=True)
        check(self.daylight in ("sun", "fixed", "any"), "daylight",
              f"{self.daylight!r} must be 'sun', 'fixed' or 'any'")
        h0, h1 = self.fixed_hours_utc
        check(0.0 <= h0 < h1 <= 48.0, "fixed_hours_utc", f"{list(self.fixed_hours_utc)} must be [open, close) "
              "hours with 0 <= open < close <= 48")
        for i, (sid, lat, lon) in enumerate(self.stations):
            check(bool(sid) and -90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0, f"stations[{i}]",
                  f"{[sid, lat, lon]} must be [\"ID\", latitude -90..90, longitude -180..180]")
        check(len({s[0] for s in self.stations}) == len(self.stations), "stations", "lists a station twice")
        check(isinstance(self.draws, int) and 1 <= self.draws <= 10 ** 6, "draws", f"{self.draws!r} must be >= 1")
        check(isinstance(self.stress_trials, int) and 0 <= self.stress_trials <= 100_000, "stress_trials",
              f"{self.stress_trials!r} must be an integer in [0, 100000]")


@dataclasses.dataclass(frozen=True)
class FrontierParams:
    """[frontier]: the operators' frontier on the main worlds (``--only frontier``): each baseline with a
    fixed reserve of each ``reserves_pct`` % of the pack and with each launch wind limit (mean wind at launch
    at most ``wind_limits`` x V_A; agent/core/planners/baselines.py), and EWR at each claim level (the
    confidence of the planner and the estimator alike, as ``ewr bench claim``)."""

    enabled: bool = False               # also on with `--only frontier` (the CLI turns it on when asked)
    baselines: tuple[str, ...] = ("SP-NoWind", "Energy-SP", "Initial-Wind-SP", "Online-Replan", "D* Lite",
                                  "Greedy-Energy")
    reserves_pct: tuple[float, ...] = (10.0, 20.0, 30.0, 40.0)
    wind_limits: tuple[float, ...] = (0.3, 0.4, 0.5)
    claim_levels: tuple[float, ...] = (0.5, 0.8, 0.9, 0.95)
    budgets_pct: tuple[float, ...] = (100.0, 50.0)
    trials: int = 100                   # paired trials (capped by --trials): worlds 0..trials-1 of the main
    r_fail_limit_pct: float = 1.0       # the frontier is compared at R_fail <= this

    def __post_init__(self) -> None:
        from agent.core.planners.baselines import BASELINES

        check(len(self.baselines) > 0 and all(b in BASELINES for b in self.baselines), "baselines",
              f"must be some of {list(BASELINES)}")
        check(all(math.isfinite(r) and 0.0 <= r < 100.0 for r in self.reserves_pct), "reserves_pct",
              "must be % of the pack in [0, 100)")
        check(all(math.isfinite(w) and 0.0 < w <= 2.0 for w in self.wind_limits), "wind_limits",
              "must be fractions of V_A in (0, 2]")
        check(all(math.isfinite(c) and 0.0 < c < 1.0 for c in self.claim_levels), "claim_levels",
              "must be confidences in (0, 1)")
        _check_budgets("budgets_pct", self.budgets_pct)
        check(isinstance(self.trials, int) and 1 <= self.trials <= 100_000, "trials",
              f"{self.trials!r} must be an integer in [1, 100000]")
        check_finite_range("r_fail_limit_pct", self.r_fail_limit_pct, 0.0, 100.0)

    def members(self) -> list[tuple[str, str]]:
        """(family, method name) of every frontier member, in order; family = the baseline or "EWR"."""
        from agent.core.planners.baselines import variant_name

        out = []
        for b in self.baselines:
            out += [(b, variant_name(b, reserve_pct=r)) for r in self.reserves_pct]
            out += [(b, variant_name(b, launch_wind_frac=w)) for w in self.wind_limits]
        out += [("EWR", claim_name(c)) for c in self.claim_levels]
        return out


def claim_name(confidence: float) -> str:
    """EWR at a claim level, as ``ewr bench claim`` names it."""
    return f"EWR conf {confidence:g}"


def with_claim(cfg: "CampaignConfig", method: str) -> tuple["CampaignConfig", str]:
    """(config, planner) of a method name: ``"EWR conf C"`` sets the one confidence of the planner and the
    estimator to C (bench/claim.py's variant); any other name is itself."""
    if not method.startswith("EWR conf "):
        return cfg, method
    c = float(method.split()[-1])
    params = dataclasses.replace(cfg.params, planner=dataclasses.replace(cfg.params.planner, confidence=c))
    return dataclasses.replace(cfg, params=params, estimator=dataclasses.replace(cfg.estimator, confidence=c)), "EWR"


SECTIONS: dict[str, type] = {
    "campaign": CampaignParams, "wind": WindReplayParams, "fidelity": FidelityParams,
    "lambda_sensitivity": LambdaParams, "scalability": ScalabilityParams, "real_log": RealLogParams,
    "targets": TargetParams, "snapshots": SnapshotParams, "sweep": SweepParams, "truck_delay": TruckDelayParams,
    "climate": ClimateParams, "frontier": FrontierParams,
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
    sweep: SweepParams = SweepParams()
    sweep_log_paths: tuple[str, ...] = ()   # the [sweep] globs, expanded (sorted, one per file name)
    sweep_path: str = ""                     # the --sweep file, if any
    agent: Any = None                        # agent.config.AgentConfig (how the UAV flies)
    truck_delay: TruckDelayParams = TruckDelayParams()   # the late-truck stress experiment (off by default)
    climate: ClimateParams = ClimateParams()             # the operations climate (off by default)
    stress_log_paths: tuple[str, ...] = ()               # [climate] stress_logs, expanded
    frontier: FrontierParams = FrontierParams()          # the operators' frontier (``--only frontier``)

    @property
    def uavs(self) -> int:
        return self.campaign.uavs or paper_size(self.campaign.customers)[0]

    def fingerprint(self) -> str:
        """Hash of everything that changes a trial's VALUE given its key (not which trials exist)."""
        d = {"seed": self.campaign.seed, "customers": self.campaign.customers, "uavs": self.uavs,
             "wind": dataclasses.asdict(self.wind), "logs": [Path(p).name for p in self.log_paths],
             "fidelity": dataclasses.asdict(self.fidelity), "params": dataclasses.asdict(self.params),
             "sim": dataclasses.asdict(self.sim), "estimator": dataclasses.asdict(self.estimator),
             "agent": {k: dataclasses.asdict(getattr(self.agent, k)) for k in ("flight", "wind_map", "recourse")}
             if self.agent is not None else None,
             "acceptance_log": Path(self.acceptance_log_path).name if self.acceptance_log_path else ""}
        d["wind"].pop("logs")
        if self.truck_delay.enabled:    # only then: stores of campaigns without it keep their fingerprint
            d["truck_delay"] = dataclasses.asdict(self.truck_delay)
        if self.climate.enabled:        # the start rule changes every main world (frontier: keys only)
            c = dataclasses.asdict(self.climate)
            c.pop("stress_logs")
            c.pop("stress_trials")
            d["climate"] = c
        return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _resolve(p: str, where: str) -> Path:
    """A configured path by :mod:`sim_bridge.wind.data`'s search rule: ``../shared/data/...`` in
    ``$EWR_SHARED_DATA`` first; then as given (absolute or relative to the working directory), else relative
    to the repository root."""
    from sim_bridge.wind.data import candidates, missing_hint

    for cand in candidates(p):
        if cand.exists():
            return cand.resolve()
    raise ConfigError(f"{where}: file not found: {p!r} (looked in {Path.cwd()} and {REPO_ROOT}){missing_hint(p)}")


def _expand_globs(globs: tuple[str, ...], where: str) -> tuple[str, ...]:
    """Each glob by the search rule of :func:`_resolve`: as given (absolute or relative to the working directory), else relative to the repository
    root; every glob must match a file and two matches may not share a file name (it keys the trials)."""
    from sim_bridge.wind.data import candidates, missing_hint

    out: dict[str, Path] = {}
    for i, g in enumerate(globs):
        hits = []
        for gp in candidates(g):                      # sim_bridge.wind.data's search rule, first folder that matches
            if gp.is_absolute():
                hits = sorted(Path(gp.anchor).glob(str(gp.relative_to(gp.anchor))))
            else:
                hits = sorted(Path.cwd().glob(str(gp)))
            hits = [h.resolve() for h in hits if h.is_file()]
            if hits:
                break
        if not hits:
            raise ConfigError(f"{where}[{i}]: no file matches {g!r} (looked in {Path.cwd()} and {REPO_ROOT})"
                              f"{missing_hint(g)}")
        for h in hits:
            if h.name in out and out[h.name] != h:
                raise ConfigError(f"{where}[{i}]: two logs share the file name {h.name!r} ({out[h.name]} and {h}); "
                                  "the file name keys the trials")
            out[h.name] = h
    return tuple(str(out[k]) for k in sorted(out))


def load_sweep(path: str | Path) -> SweepParams:
    """A ``--sweep`` file: one ``[sweep]`` section (enabled unless it says otherwise)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"--sweep: file not found: {str(path)!r}")
    data = read_toml(path)
    for name in data:
        if name != "sweep":
            raise ConfigError(f"{path}: unknown section '[{name}]' (a --sweep file holds only [sweep])")
    table = data.get("sweep")
    if not isinstance(table, dict):
        raise ConfigError(f"{path}: no [sweep] section (a --sweep file holds one [sweep] table)")
    return load_section(SweepParams, {"enabled": True, **table}, f"{path}: [sweep]")


def with_sweep(cfg: CampaignConfig, sweep_file: str | Path) -> CampaignConfig:
    """``--sweep FILE``: its [sweep] replaces the config's."""
    sw = load_sweep(sweep_file)
    logs = _expand_globs(sw.logs, f"{sweep_file}: [sweep] logs") if sw.enabled else ()
    return dataclasses.replace(cfg, sweep=sw, sweep_log_paths=logs, sweep_path=str(sweep_file))


def load_campaign_config(path: str | Path | None = None) -> CampaignConfig:
    """Load ``configs/paper.toml`` (or ``path``) and the model files it names; errors name file, section, key."""
    from agent.core.estimation.params import SECTIONS as EST_SECTIONS, EstimatorParams, sim_bridge_params
    from agent.config import load_agent_config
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
        est_path = CONFIG_DIR / "estimator.toml"
    conf = params.planner.confidence            # one confidence for the whole model (configs/uav.toml)
    if est_path.exists():
        est = EstimatorParams.from_sections(load_sections(est_path, EST_SECTIONS), conf)
    else:
        est = EstimatorParams(confidence=conf)
    if not est.drag.enabled:
        # the simulated airframe is sim_bridge's own vehicle, whose drag is known exactly (as `ewr calibrate`
        # would fit it); a real airframe's drag channel stays off until calibrated
        est = sim_bridge_params(est)
    agent_cfg = load_agent_config(_resolve(c.agent_config, f"{path}: [campaign] agent_config"))
    logs = tuple(str(_resolve(p, f"{path}: [wind] logs[{i}]")) for i, p in enumerate(w.logs))
    acc = str(_resolve(rl.acceptance_log, f"{path}: [real_log] acceptance_log")) if rl.acceptance_log else ""
    sw: SweepParams = secs["sweep"]
    sweep_logs = _expand_globs(sw.logs, f"{path}: [sweep] logs") if sw.enabled else ()
    cl: ClimateParams = secs["climate"]
    stress = _expand_globs(cl.stress_logs, f"{path}: [climate] stress_logs") if cl.stress_logs else ()
    return CampaignConfig(str(path), c, w, secs["fidelity"], secs["lambda_sensitivity"], secs["scalability"], rl,
                          secs["targets"], secs["snapshots"], params, sim, est, logs, acc, sw, sweep_logs,
                          agent=agent_cfg, truck_delay=secs["truck_delay"], climate=cl, stress_log_paths=stress,
                          frontier=secs["frontier"])


def with_trials(cfg: CampaignConfig, n: int) -> CampaignConfig:
    """``--trials N``: N main trials; the lambda, scalability, acceptance, per-cell sweep and truck-delay trial
    counts are capped at N."""
    if not (isinstance(n, int) and n >= 1):
        raise ConfigError(f"--trials: {n!r} must be an integer >= 1")
    return dataclasses.replace(
        cfg, campaign=dataclasses.replace(cfg.campaign, trials=n),
        lambda_=dataclasses.replace(cfg.lambda_, trials=min(cfg.lambda_.trials, n)),
        scalability=dataclasses.replace(cfg.scalability, trials=min(cfg.scalability.trials, n)),
        real_log=dataclasses.replace(cfg.real_log, acceptance_trials=min(cfg.real_log.acceptance_trials, n)),
        sweep=dataclasses.replace(cfg.sweep, trials=min(cfg.sweep.trials, n)),
        truck_delay=dataclasses.replace(cfg.truck_delay, trials=min(cfg.truck_delay.trials, n)),
        climate=dataclasses.replace(cfg.climate, stress_trials=min(cfg.climate.stress_trials, n)),
        frontier=dataclasses.replace(cfg.frontier, trials=min(cfg.frontier.trials, n)))


# ============================================================================================ trials

EXPERIMENTS = ("main", "lambda", "scalability", "acceptance", "sweep", "truck_delay", "stress", "frontier")
_FAMILY = {"main": 0, "lambda": 0, "scalability": 1, "acceptance": 2, "sweep": 3,
           "truck_delay": 0, "stress": 4, "frontier": 0}   # lambda, truck_delay and frontier reuse the main worlds


@dataclasses.dataclass(frozen=True, order=True)
class TrialSpec:
    experiment: str
    method: str
    budget_pct: float
    lambda_risk: float                  # NaN = the configured value
    customers: int
    uavs: int
    trial: int
    log: str = ""                       # sweep trials: the replayed log's file name ("" = rotate [wind] logs)

    @property
    def key(self) -> str:
        """The trial's identity in the results store (with the config fingerprint)."""
        lam = "-" if math.isnan(self.lambda_risk) else f"{self.lambda_risk:g}"
        k = f"{self.experiment}|{self.method}|{self.budget_pct:g}|{lam}|{self.customers}|{self.uavs}|{self.trial}"
        return f"{k}|{self.log}" if self.log else k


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
    td = cfg.truck_delay
    if "truck_delay" in exps and td.enabled:
        for i in range(td.trials):
            for m in td.methods:
                out.append(TrialSpec("truck_delay", m, td.budget_pct, nan, c.customers, cfg.uavs, i))
    cl = cfg.climate
    if "stress" in exps and cfg.stress_log_paths and cl.stress_trials:
        names = [Path(p).name for p in cfg.stress_log_paths]
        for i in range(cl.stress_trials):
            for b in c.budgets_pct:
                for m in c.methods:
                    out.append(TrialSpec("stress", m, b, nan, c.customers, cfg.uavs, i, names[i % len(names)]))
    fr = cfg.frontier
    if "frontier" in exps and fr.enabled:
        for i in range(fr.trials):
            for b in fr.budgets_pct:
                for _fam, m in fr.members():
                    out.append(TrialSpec("frontier", m, b, nan, c.customers, cfg.uavs, i))
    sw = cfg.sweep
    if "sweep" in exps and sw.enabled:
        lams = tuple(float(v) for v in sw.lambda_values) or (nan,)
        for lg in cfg.sweep_log_paths:
            for n in sw.sizes:
                for b in sw.budgets_pct:
                    for lam in lams:
                        for m in sw.methods:
                            for i in range(sw.trials):
                                out.append(TrialSpec("sweep", m, b, lam, n, paper_size(n)[0], i, Path(lg).name))
    return out


def world_seeds(cfg: CampaignConfig, spec: TrialSpec) -> dict:
    """The trial's world, shared by every method and budget: a pure function of (seed, family, size, trial).
    A sweep trial's draw leaves out the size too, so trial i is paired along every sweep axis."""
    size = 0 if spec.experiment == "sweep" else spec.customers
    ss = np.random.SeedSequence([cfg.campaign.seed, _FAMILY[spec.experiment], size, spec.trial])
    a = ss.generate_state(4)
    n_logs = 1 if spec.experiment == "acceptance" else len(cfg.log_paths)
    ap = cfg.fidelity.autopilot
    if ap == "alternate":
        ap = ("ardupilot", "px4")[spec.trial % 2]
    return {"scenario_seed": int(a[0]), "wind_seed": int(a[1]), "log_index": spec.trial % n_logs,
            "offset_u": float(a[2]) / 2.0 ** 32, "autopilot": ap}
