"""The campaign: the paper's experiments in fast simulated time, with tables, figures and targets.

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
- **sweep** (``[sweep]`` or ``--sweep FILE``): a grid of paired trials over logs (globs of IEM files),
  methods, budgets, lambda and sizes; one table with paired confidence intervals and one figure per axis.

Each trial is a pure function of (config, experiment key): a row of the per-trial table. It runs on the
local engine (this process or a process pool) or on Dask distributed (a LocalCluster or an existing
scheduler). Rows are appended to the results store ``DIR/trials.sqlite`` as they complete, keyed by
(config fingerprint, trial key), so an interrupted campaign keeps every finished trial and ``--resume``
skips them on any engine; ``DIR/trials.csv``, the summary, tables and figures are computed from the
store. Only the timing columns (``planning_ms_*``, ``wall_s``) differ between runs, engines or ``--jobs``.

Metrics (paper, "Evaluation Metrics"): a trial is a SUCCESS if every assigned delivery was made and every
UAV landed safely on the truck or at the depot, a RETURN FAILURE if any UAV ran out of energy in the air
(the truth battery: exhausted, voltage cutoff or power not deliverable), a SAFE ABORT otherwise. M_min is
the minimum over the mission (all UAVs, every decision that flies an edge) of the paper's
E_rem - E_t(e) - E_ret(u) - E_safe(t, e) - dE_W(t, e), computed by the core for every method alike from
the same estimate, clipped at -E_max (an eps ball reaching unflyable wind makes dE_W infinite).
Every assigned delivery may be made by a UAV other than the assigned one: recourse (configs/agent.toml
``[recourse]``) retries a refused customer or hands it to another UAV; a customer left to the truck is not
made. Per trial: ``refusals`` (refused sorties) and ``refused_<check>`` by the check that decided them
(filter, margin, lookahead, other: :mod:`agent.core.explain`), ``retried``, ``retried_delivered``,
``handed_back``, ``handed_delivered``, ``handed_to_truck``; totals per method in the tables.

Targets (stated in ``summary.json`` by the campaign itself, per budget): EWR has (1) the lowest R_fail of
all methods, each pairwise difference significant by a one-sided exact McNemar test at p < alpha;
(2) the highest mean M_min, each pairwise difference significant by a one-sided Wilcoxon signed-rank
test at p < alpha (with a paired-bootstrap CI of the mean difference); (3) an R_succ within
``succ_tolerance_pts`` of the best method or above it. They are measured, never tuned for.

Modules: :mod:`.config` (the ``paper.toml`` sections, the trial list, each trial's world), :mod:`.trial`
(worker state and one trial), :mod:`.engines` (local and Dask), :mod:`.store` (the SQLite results
store), :mod:`.runner` (progress, ``--resume``, :func:`run_campaign`), :mod:`.stats` (aggregates, paired
tests, targets, sweep axes, the summary) and :mod:`.report` (CSV, Markdown tables, the snapshot trace).
The public names are re-exported here.
"""

from sim_bridge.experiments.campaign.config import (
    ALL_METHODS, DEFAULT_CONFIG, EXPERIMENTS, PAPER_MAIN_TEXT, PAPER_REAL_LOG_B100, PAPER_SCALABILITY, SECTIONS,
    CampaignConfig, CampaignParams, LambdaParams, RealLogParams, ScalabilityParams, SnapshotParams, TargetParams,
    SweepParams, TrialSpec, WindReplayParams, load_campaign_config, load_sweep, trial_specs, with_sweep, with_trials,
    world_seeds)
from sim_bridge.experiments.campaign.engines import ENGINES, DaskEngine, LocalEngine, make_engine
from sim_bridge.experiments.campaign.report import fidelity_text, markdown_tables, snapshot_trace, write_csv
from sim_bridge.experiments.campaign.runner import JOURNAL, Progress, read_journal, read_store, run_campaign
from sim_bridge.experiments.campaign.stats import aggregate, mcnemar_less, paired_greater, summarize, targets
from sim_bridge.experiments.campaign.store import STORE, ResultStore
from sim_bridge.experiments.campaign.trial import (CSV_COLUMNS, TIMING_COLUMNS, WorkerContext, init_context,
                                                   init_worker, run_trial)

__all__ = [
    "ALL_METHODS", "CSV_COLUMNS", "CampaignConfig", "CampaignParams", "DEFAULT_CONFIG", "DaskEngine", "ENGINES",
    "EXPERIMENTS", "JOURNAL", "LambdaParams", "LocalEngine", "PAPER_MAIN_TEXT", "PAPER_REAL_LOG_B100",
    "PAPER_SCALABILITY", "Progress", "RealLogParams", "ResultStore", "SECTIONS", "STORE", "ScalabilityParams",
    "SnapshotParams", "SweepParams", "TIMING_COLUMNS", "TargetParams", "TrialSpec", "WindReplayParams",
    "WorkerContext", "aggregate", "fidelity_text", "init_context", "init_worker", "load_campaign_config",
    "load_sweep", "make_engine", "markdown_tables", "mcnemar_less", "paired_greater", "read_journal",
    "read_store", "run_campaign", "run_trial", "snapshot_trace", "summarize", "targets", "trial_specs",
    "with_sweep", "with_trials", "world_seeds", "write_csv",
]
