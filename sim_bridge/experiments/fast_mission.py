"""Physics-based fleet mission in fast simulated time: the campaign's engine.

One delivery scenario, one planner, one replayed real wind log. Every UAV flies its assigned
customers one parcel per sortie; the planner decides at each waypoint from the wind ESTIMATE and the
battery it reads from telemetry, the truth physics flies the chosen edge and drains the battery.

Per sortie (a UAV, one customer), flown by the one sortie driver :func:`agent.core.sortie.sortie_driver`
(this module supplies only its effects: simulated physics, telemetry and the estimator; policy
:func:`sortie_policy`):

1. **Launch.** From the truck or the depot (see *Truck* below) with a fresh battery at the budget B
   (``PackModelParams.initial_soc = B / 100``; the autopilot and the companion computer restart with the
   swap: a new :class:`~sim_bridge.vehicle.telemetry.TelemetrySynth` and a cold :class:`WindEstimator`). As
   the agent (configs/agent.toml [flight] ``launch``, ``min_hover_s``, ``converge_timeout_s``): the vehicle
   takes off to the cruise altitude and hovers at least ``min_hover_s`` and until the estimate converges
   (bounded), so the estimator has airborne telemetry before the first decision (a cold estimator has
   eps_W of ~25 m/s, and ArduPilot reports no wind on the ground). If the first decision refuses to fly,
   the UAV lands where it is: a safe abort.
2. **Decisions** at every waypoint (graph node), within ``acceptance_radius_m`` of it. Inputs, exactly
   what the deployed agent uses (``agent/runtime/agent.py``):

   - wind: the real :class:`agent.core.estimation.estimator.WindEstimator` fed, record by record, with the
     synthesized MAVLink telemetry of the vehicle it is on (GLOBAL_POSITION_INT, ATTITUDE and the
     autopilot's WIND (ArduPilot) or WIND_COV (PX4) report), ``estimate(t)`` -> mean, eps_W, tau;
     eps_W is raised to ``unconverged_eps_m_s`` while the filter says it has not converged; per-edge
     wind by :func:`agent.core.planners.fleet.local_edge_wind` (eps_W, tau_e grow with distance from the UAV);
   - energy: E_rem and dE_soc from the BATTERY_STATUS fields by :func:`agent.core.battery.e_rem`, the agent's
     own path (the counter against the pack that BATT_CAPACITY x cells x the nominal cell voltage gives, the
     percent where no current sensor counts);
   - one step context per decision (:func:`agent.core.planners.fleet.fleet_context`).

   Planning time per step = wall time of estimate -> per-edge wind -> context -> ``decide``; the M_min
   summand (``ctx.margin_terms(obs, [edge])``, clipped at -E_max) is computed after that, untimed, for
   every method alike.
3. **Truth.** :class:`~sim_bridge.vehicle.physics.VehicleTruth` (crab at V_A, drag, tilt, Liu et al. power at
   the true air speed, climb power, equivalent-circuit LiPo with sag and cutoff, biased SOC estimate)
   under :class:`~sim_bridge.wind.field.TrueWindField` (the log mean, profile law, gust zones, vortex,
   shear, Dryden turbulence and discrete gusts) sampled along the flown trajectory. A crash (battery
   exhausted, voltage cutoff, power unavailable) is a return failure.
4. **Delivery**: hover ``delivery_hover_s`` (the planner's own value) at the customer, drop the parcel.
5. **Return**: when the planner lands at a return target (the depot, or a truck stop whose window is
   open; it hovers until the window opens if early) the vehicle descends and lands. If the planner has
   no return path at all, the autopilot failsafe RTL flies straight to the depot and lands (physics
   decides whether it gets there).

**Truck.** The truck drives the scenario's schedule (stops with windows [arrive, depart]); it does not
wait for UAVs. A UAV on the truck (at the start of the mission, or after landing on it) rides it and,
with ``truck_launch`` (the default: the paper's truck-assisted geometry), launches each sortie from the
stop the truck still reaches that is closest to its customer, when the truck gets there
(:func:`agent.core.scenario.next_launch`); it launches from the depot only when that is closer, or when
it is left at the depot after the truck has gone. The battery swap takes ``swap_time_s`` after each
landing. Without ``truck_launch``, the truck is only a base: the UAV relaunches where it landed while the
truck is still there, otherwise at the truck's next stop or the depot.

**Recourse** (the agent's ``[recourse]``, :class:`agent.core.sortie.RecoursePolicy`): each UAV flies the
agent's own mission queue, :class:`agent.core.recourse.MissionQueue`, its own customers first. A sortie that
refuses its customer (the driver's :class:`agent.core.sortie.Refusal`, with the check that decided) puts it at
the end of the queue; at its turn :func:`agent.core.sortie.recourse_action` retries it (the UAV's latest
estimate or the launch node changed enough) or the queue releases it and this module, in the coordinator's
place, hands it back: to the next UAV not lost (:func:`agent.core.sortie.hand_back_to`), which flies it
after its own tour (a UAV simulated earlier continues from where its tour ended), and refused there to the
truck. A retry or a handed-back delivery launches only where its return target stays open through the
launch decision (:func:`agent.core.sortie.launch_decision_covered`), else it goes on (hand back / truck).
The first sorties of every UAV are those without recourse (same seeds): recourse only adds sorties after
them. ``MissionResult.recourse`` and ``refusal_checks`` count it.

**The late truck** (``truck_delay``, :class:`TruckDelay`; the stress experiment ``[truck_delay]`` of
``configs/paper.toml``, off in the headline tables): at mission time ``at_s`` (or when the first UAV turns
back toward a truck stop after ``after_s``) the truck runs ``delay_s`` late from the stop it is driving to or
dwelling at on (:func:`late_schedule`, the rule of
:meth:`agent.fleet.coordinator.Coordinator.delay_truck`), and the coordinator announces it at once: from
then on every decision's ``Reading.windows`` is the revised schedule (the driver re-certifies against it)
and the truck really is late (launches from the truck follow the revised schedule). Holding at a stop
the UAV re-decides every ``decision_period_s`` (the agent's policy), so a revised window reaches it
while it waits. Each sortie's holds at truck stops, the hover budget at each hold decision and how the
sortie ended (waited and landed on the truck, diverted, landed without a wait) are in
``MissionResult.truck``.

**Fidelity** (the campaign's budget, ``[fidelity]`` of ``configs/paper.toml``): physics at
``physics_hz`` (default 2 Hz; the vehicle's first-order loops have 0.5-2 s time constants and the
Dryden filters are discretized exactly for any step), telemetry GLOBAL_POSITION_INT and ATTITUDE at
``position_rate_hz`` / ``attitude_rate_hz`` (default 2 Hz each, a real autopilot streams 5-50 Hz), the
autopilot wind report at ``wind_report_rate_hz`` (0.5 Hz; the estimator fuses at most one per 2 s
anyway), BATTERY_STATUS at 1 Hz, VFR_HUD off (the estimator does not use a copter's synthetic airspeed).
Every estimator update happens at its record's own time. Checked on ten main trials (EWR and
Online-Replan, B = 100) against 10 Hz physics and 10 Hz position/attitude: mean electrical power within
0.5 %, the same trial outcome in 9 of 10, estimator error 0.8-1.0 m/s at every rate. UAVs of a fleet are
simulated one after the other (they interact only through the fixed truck schedule: the paper's
decoupled routing), each planning from its own estimator only (no fleet wind map).

Deterministic: every random draw comes from ``numpy.random.SeedSequence`` children of ``wind_seed``
(field structure, per-UAV turbulence, per-sortie battery/SOC-sensor errors and telemetry noise), so a
mission is a pure function of (scenario, log, offset, seeds, method, budget, parameters). Only the
measured planning times vary between runs.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from agent.core.battery import BatteryReading, e_rem, pack_energy_wh
from agent.core.estimation.estimator import WindEstimator
from agent.core.explain import decision_terms
from agent.core.pipeline import decision_inputs, estimate_record
from agent.core.mission import Outcome
from agent.core.sortie import (Event, FlightStatus, Goto, Hold, Land, Reading, Release, ReturnToLaunch, Sense,
                               SortiePolicy, SortieSpec, Takeoff, hand_back_to, launch_decision_covered,
                               run_sync, sortie_driver, sortie_m_min_wh)
from agent.core.recourse import DELIVERED, FIRST, FLY, HAND_BACK, HANDED, RETRY, MissionQueue
from agent.core.params import ModelParams
from agent.core.planners import make_planner
from agent.core.scenario import Scenario, next_launch
from agent.core.step import graph_and_windows
from agent.core._validate import check, check_finite_range
from sim_bridge.params import ReplayParams, SimConfig
from sim_bridge.vehicle.telemetry import BatteryStatus, TelemetrySynth
from sim_bridge.vehicle.physics import Command, vehicle_from_config
from sim_bridge.vehicle import flight_kernel
from sim_bridge.vehicle.telemetry_kernel import CompiledTelemetry
from sim_bridge.vehicle.flight_kernel import UNTIL_ALT, UNTIL_LANDED, UNTIL_NEAR, UNTIL_TIME
from sim_bridge.wind.field import TrueWindField

__all__ = ["FidelityParams", "TruckDelay", "late_schedule", "MissionSetup", "MissionResult", "run_mission",
           "make_field", "CLAIRVOYANT", "TRUE_MEAN", "NO_RADIUS", "REFERENCES", "reference_view",
           "truth_edge_wind"]

CLAIRVOYANT = "Clairvoyant-EWR"
"""The reference row: EWR's own planner given the true mean wind of every edge now, with eps_W = 0 and
tau = 0 (it still meets turbulence, gusts, battery sag and a coulomb-counter E_rem). It shows the
headroom: how far below a planner that knew the wind each method is."""

TRUE_MEAN = "EWR-TrueMean"
"""Ablation reference: EWR's planner given the true mean wind of every edge now (as the clairvoyant row)
but with EWR's own claimed radii (eps_W, eps_shared, tau from its estimator and wind map, unchanged). The
gap to EWR is what the estimate's error costs; the gap to the clairvoyant row is what the radius costs."""

NO_RADIUS = "EWR-NoRadius"
"""Ablation reference: EWR's planner on its own estimate (mean, tau) with every radius set to 0 (eps_W = 0,
no shared error): the decision rule without dE_W, the robust filter without eps. It shows what the claimed
radius buys in return failures."""

REFERENCES = (CLAIRVOYANT, TRUE_MEAN, NO_RADIUS)
"""Methods that are references, not baselines: EWR's planner on a different view of the wind."""


def reference_view(view: str, own, truth=None):
    """The per-edge wind a method decides on: ``own`` (the agent's, from its estimate) for every planner;
    for the ablation references :data:`TRUE_MEAN` the truth's means with ``own``'s radii and staleness, and
    :data:`NO_RADIUS` ``own`` with every radius 0. (:data:`CLAIRVOYANT` decides on the truth itself, without
    ``own``: run_mission never builds it for that view.)"""
    if view == TRUE_MEAN:
        if truth is None:
            raise ValueError(f"{TRUE_MEAN} needs the true per-edge wind")
        return dataclasses.replace(own, mean_ne_m_s=truth.mean_ne_m_s, prev_mean_ne_m_s=truth.prev_mean_ne_m_s)
    if view == NO_RADIUS:
        return dataclasses.replace(own, eps_m_s=np.zeros_like(own.eps_m_s), eps_shared_m_s=0.0)
    return own


def truth_edge_wind(field: TrueWindField, graph, t_s: float, alt_m: float, prev_mean=None):
    """Per-edge true mean wind at ``t_s``: the mean of the field at the edge's two ends and midpoint."""
    from agent.core.graph import EdgeWind

    a, b = graph.ne_m[graph.src], graph.ne_m[graph.dst]
    pts = np.concatenate([a, 0.5 * (a + b), b])
    w = field.mean_ne_m_s(pts, t_s, alt_m).reshape(3, graph.n_edges, 2).mean(axis=0)
    prev = w.copy() if prev_mean is None else np.asarray(prev_mean, dtype=float)
    zeros = np.zeros(graph.n_edges)
    return EdgeWind(w, zeros, zeros.copy(), prev)


@dataclasses.dataclass(frozen=True)
class FidelityParams:
    """How finely the fast campaign simulates (``[fidelity]`` of ``configs/paper.toml``)."""

    physics_hz: float = 2.0             # truth physics + turbulence step rate
    position_rate_hz: float = 2.0       # GLOBAL_POSITION_INT fed to the estimator
    attitude_rate_hz: float = 2.0       # ATTITUDE fed to the estimator (drag model)
    wind_report_rate_hz: float = 0.5    # the autopilot's WIND (ArduPilot) or WIND_COV (PX4)
    battery_rate_hz: float = 1.0        # BATTERY_STATUS (E_rem)
    autopilot: str = "alternate"        # "ardupilot" (WIND), "px4" (WIND_COV), "alternate" (by trial)
    swap_time_s: float = 120.0          # battery swap on the truck / at the depot between sorties
    truck_launch: bool = True           # launch from the truck stop nearest the customer (truck-assisted)
    # How the UAV flies (cruise altitude, acceptance radius, launch hover and convergence wait, sortie
    # timeout, per-edge wind growth) is not here: it is the agent's own configs/agent.toml ([flight],
    # [wind_map]), passed to run_mission, so the campaign flies exactly what the agent flies.

    def __post_init__(self) -> None:
        check_finite_range("physics_hz", self.physics_hz, 0.2, 100.0)
        for name in ("position_rate_hz", "attitude_rate_hz", "wind_report_rate_hz", "battery_rate_hz"):
            check_finite_range(name, getattr(self, name), 0.0, 100.0, lo_open=True)
        check(self.autopilot in ("ardupilot", "px4", "alternate"), "autopilot",
              f"{self.autopilot!r} must be 'ardupilot', 'px4' or 'alternate'")
        check_finite_range("swap_time_s", self.swap_time_s, 0.0, 7200.0)


@dataclasses.dataclass(frozen=True)
class TruckDelay:
    """The late truck: at mission time ``at_s`` the truck becomes ``delay_s`` late (and the coordinator says so).
    ``at_s`` None: at the first decision (of the first UAV in simulation order to make one) at or after
    ``after_s`` that ``trigger`` s: ``"turn_back"``, it returns toward a truck stop (the moment a late truck
    matters); ``"hold"``, it stays at a truck stop before the truck's arrival; never if none does.
    ``run_mission`` also takes a list of them: each happens after the previous one, their delays add up."""

    delay_s: float
    at_s: float | None = None
    after_s: float = 0.0
    trigger: str = "turn_back"

    def __post_init__(self) -> None:
        check_finite_range("delay_s", self.delay_s, 0.0, 86_400.0, lo_open=True)
        if self.at_s is not None:
            check_finite_range("at_s", self.at_s, 0.0, 1e6)
        check_finite_range("after_s", self.after_s, 0.0, 1e6)
        check(self.trigger in ("turn_back", "hold"), "trigger", f"{self.trigger!r} must be 'turn_back' or 'hold'")


def late_schedule(sc: Scenario, at_s: float, delay_s: float) -> Scenario:
    """``sc`` with the truck ``delay_s`` late from mission time ``at_s`` on: a stop already left keeps its
    window, the stop it dwells at departs later, every later stop and the return shift by ``delay_s``
    (:meth:`agent.fleet.coordinator.Coordinator.delay_truck` with ``from_stop`` None)."""
    arr = np.asarray(sc.truck_arrive_s, dtype=float).copy()
    dep = np.asarray(sc.truck_depart_s, dtype=float).copy()
    later = arr > at_s
    dwelling = (arr <= at_s) & (dep >= at_s)
    arr[later] += delay_s
    dep[later | dwelling] += delay_s
    return dataclasses.replace(sc, truck_arrive_s=arr, truck_depart_s=dep,
                               truck_return_s=float(sc.truck_return_s) + delay_s)


@dataclasses.dataclass(frozen=True)
class MissionSetup:
    """Everything that fixes one trial's world except the method (paired across methods)."""

    scenario: Scenario
    series: object                      # WindSeries of the replayed log
    start_offset_s: float               # where in the log the mission starts
    speedup: float                      # log seconds per simulated second
    wind_seed: int
    autopilot: str                      # "ardupilot" | "px4"
    budget_pct: float                   # B: battery at launch, % of E_max


@dataclasses.dataclass
class UavResult:
    uav_id: int
    outcome: str
    deliveries: int
    assigned: int
    sorties: int
    energy_used_wh: float
    m_min_wh: float
    decisions: int
    crash_reason: str
    paths: list[list[int]]


@dataclasses.dataclass
class MissionResult:
    method: str
    outcome: str                        # success | safe_abort | return_failure (fleet)
    m_min_wh: float                     # min over every sortie (a refused launch: its best launch margin)
    deliveries: int
    assigned: int
    energy_used_wh: float
    sorties: int
    decisions: int
    planning_ms_mean: float
    planning_ms_max: float
    flight_time_s: float                # summed airborne time of all sorties
    sim_steps: int
    est_err_m_s: float                  # mean |estimate - true local mean wind| at decisions (diagnostic)
    est_eps_m_s: float                  # mean eps_W used at the UAV's own position
    crash_reason: str
    uavs: list[UavResult]
    trace: list[dict] | None = None     # per-decision trace (figures), only when asked
    track: list[tuple] | None = None    # (uav, t_s, n_m, e_m, alt_m) every ~2 s, only when tracing
    truck: dict | None = None           # the late-truck record (run_mission's truck_delay): per-sortie holds, counts
    edges_flown: int = 0                # edges flown to arrival or lost on (every UAV, every sortie)
    edges_outside: int = 0              # ... whose true mean wind left the claimed disk (see edge_truth_inside)
    edge_energy: list[dict] | None = None  # per flown edge (tracing only): true energy, claim, payload (bench energy)
    sortie_energy: list[dict] | None = None  # per sortie (tracing only): true energy used, outcome (bench certificate)
    # recourse (agent.core.sortie.RecoursePolicy): refusals, retried, retried_delivered, handed_back (to another
    # UAV), handed_delivered, handed_to_truck, kept (no hand-back configured); refusals by deciding check
    recourse: dict = dataclasses.field(default_factory=dict)
    refusal_checks: dict = dataclasses.field(default_factory=dict)


def edge_truth_inside(field: TrueWindField, a_ne_m, b_ne_m, t_mid_s: float, alt_m: float, mean_ne_m_s,
                      eps_m_s: float) -> bool:
    """Did the truth stay inside the claim on a flown edge: the field's mean wind averaged over 5 points
    along the edge at the flight's mid time lies within eps_W(e) of the W_hat(e) the edge was certified
    with (the definition of ``ewr bench coverage``)."""
    f = np.linspace(0.0, 1.0, 5)[:, None]
    a, b = np.asarray(a_ne_m, dtype=float), np.asarray(b_ne_m, dtype=float)
    w = field.mean_ne_m_s(a[None, :] + f * (b - a)[None, :], t_mid_s, alt_m).mean(axis=0)
    return math.hypot(w[0] - mean_ne_m_s[0], w[1] - mean_ne_m_s[1]) <= eps_m_s + 1e-9


def make_field(setup: MissionSetup, sim: SimConfig) -> TrueWindField:
    wf = dataclasses.replace(sim.wind_field, replay=ReplayParams(speedup=setup.speedup,
                                                                 start_offset_s=setup.start_offset_s))
    return TrueWindField(setup.series, wf, rng=np.random.default_rng(np.random.SeedSequence([setup.wind_seed, 0])))


def _telemetry_params(sim: SimConfig, fid: FidelityParams, autopilot: str):
    return dataclasses.replace(
        sim.telemetry, position_rate_hz=fid.position_rate_hz, attitude_rate_hz=fid.attitude_rate_hz,
        vfr_hud_rate_hz=0.0, battery_rate_hz=fid.battery_rate_hz,
        wind_rate_hz=fid.wind_report_rate_hz if autopilot == "ardupilot" else 0.0,
        wind_cov_rate_hz=fid.wind_report_rate_hz if autopilot == "px4" else 0.0)


LANDED = (UNTIL_LANDED, 0.0, 0.0, 0.0)


def _rtl(fly, target_ne, alt: float, *, acc_r: float, land: Command, max_s: float):
    """The autopilot's RTL failsafe: straight to ``target_ne`` at cruise altitude, then LAND there."""
    tn, te = float(target_ne[0]), float(target_ne[1])
    s = fly(Command(target_ne_m=(tn, te), target_alt_m=alt), (UNTIL_NEAR, tn, te, acc_r * acc_r), max_s)
    if s.crashed:
        return s
    return fly(land, LANDED, 900.0)


def sortie_policy(flight, *, holding: bool = False) -> SortiePolicy:
    """The agent's sortie policy (configs/agent.toml [flight], :meth:`agent.config.FlightParams.sortie_policy`) as
    the campaign flies it: the launch, its hover and convergence wait (checked every 1 s), the sortie timeout;
    ``holding`` at a stop, re-decide every decision period (as the agent does). Edge re-checks only log margins:
    not simulated."""
    return flight.sortie_policy(converge_poll_s=1.0, recheck=False, hold_redecide=holding)


def _eps_used_fn(wind_map):
    return lambda rd: wind_map.decision_eps_m_s(rd.estimate)


def run_mission(setup: MissionSetup, method: str, params: ModelParams, sim: SimConfig, est_params,
                fid: FidelityParams = FidelityParams(), *, agent=None, field: TrueWindField | None = None,
                trace: bool = False, truck_delay: TruckDelay | None = None, compiled: bool = True) -> MissionResult:
    """Fly every UAV's sorties of ``setup`` with ``method``; see the module docstring. ``agent``: the
    agent's :class:`agent.config.AgentConfig` (default: its built-in defaults, = configs/agent.toml).
    ``truck_delay``: the late truck (module docstring, *The late truck*); None: the truck keeps its schedule.
    ``compiled``: the physics and turbulence by the compiled loop (:func:`sim_bridge.vehicle.flight_kernel.fly_rows`)
    and the telemetry by the compiled scheduler (:class:`sim_bridge.vehicle.telemetry_kernel.CompiledTelemetry`);
    False: the same loops in Python (the reference; the same floats and records, tests hold them equal)."""
    from agent.config import AgentConfig

    agent = agent or AgentConfig()
    flight, wind_map = agent.flight, agent.wind_map
    sc = setup.scenario
    g, windows = graph_and_windows(sc)
    field = field or make_field(setup, sim)
    compiled_path = compiled and flight_kernel.supported(field)
    make_tel = CompiledTelemetry if compiled_path else TelemetrySynth
    view = method if method in REFERENCES else ""
    planner = make_planner("EWR" if view else method)
    dt = 1.0 / fid.physics_hz
    alt = flight.cruise_alt_m
    e_max = params.uav.battery_capacity_wh
    payload0 = params.uav.payload_kg
    tel_p = _telemetry_params(sim, fid, setup.autopilot)
    sim_b = dataclasses.replace(sim, battery=dataclasses.replace(sim.battery, initial_soc=setup.budget_pct / 100.0))
    va_hold = sim.vehicle.max_airspeed_m_s      # holding a point, the position loop may use the full airspeed
    land_here = Command(land=True, airspeed_m_s=va_hold)   # LAND mode: descend where it is
    ne = g.ne_m
    plan_ms: list[float] = []
    err_sum = eps_sum = 0.0
    edges_flown = edges_outside = 0
    n_est = 0
    steps_total = 0
    flight_s = 0.0
    traces: list[dict] = []
    edge_log: list[dict] = []
    sortie_log: list[dict] = []
    track: list[tuple] | None = [] if trace else None
    track_every = max(1, int(round(2.0 * fid.physics_hz)))     # a trajectory point every ~2 s when tracing
    uav_results: list[UavResult] = []
    _eps_used = _eps_used_fn(wind_map)
    events = [] if truck_delay is None else (
        list(truck_delay) if isinstance(truck_delay, (list, tuple)) else [truck_delay])
    late = events[0] if events else None
    ev_at: list[float] = []         # mission times of the delays that happened, in order
    scheds: dict = {0: (sc, None)}  # k delays applied -> (the truck's schedule, its ReturnWindows)

    def sched(k: int):
        if k not in scheds:
            prev = sched(k - 1)[0]
            nxt = late_schedule(prev, ev_at[k - 1], events[k - 1].delay_s)
            scheds[k] = (nxt, graph_and_windows(nxt)[1])
        return scheds[k]

    def arm_fixed() -> None:        # the next delays with a fixed time, in order
        while len(ev_at) < len(events) and events[len(ev_at)].at_s is not None:
            ev_at.append(max([events[len(ev_at)].at_s] + ev_at[-1:]))

    def n_late(t_s: float) -> int:  # how many delays have happened by mission time t_s
        return sum(1 for a in ev_at if t_s >= a)

    def trigger(dd: dict) -> None:  # a decision that may be the moment the next triggered delay happens
        if len(ev_at) >= len(events) or events[len(ev_at)].at_s is not None:
            return
        ev, d, obs, t = events[len(ev_at)], dd["decision"], dd["obs"], dd["reading"].t_s
        if t < ev.after_s or (ev_at and t < ev_at[-1]):
            return
        hit = d.returning and d.target in stop_nodes if ev.trigger == "turn_back" else (
            d.edge is None and d.target == obs.node and obs.node in stop_nodes
            and t < float(np.min(dd["ctx"].windows.open_from_s[g.targets == obs.node])))
        if hit:
            ev_at.append(float(t))
            arm_fixed()

    arm_fixed()
    stop_nodes = {int(x) for x in sc.truck_stops}
    truck_raw: list[tuple] = []

    policy0 = sortie_policy(flight)
    decide_s = policy0.min_hover_s + policy0.converge_timeout_s     # a launch stop's window covers its decision
    n_uav = len(sc.assignment)
    uav_state: dict[int, dict] = {}
    pending: dict[int, list[int]] = {v: [] for v in range(n_uav)}   # handed-back deliveries per UAV
    delivered_set: set[int] = set()
    rc = {"handed_back": 0, "handed_to_truck": 0}                   # the coordinator's side of recourse

    def hand_back(uav: int, cust: int, kind: str) -> None:
        """The coordinator's side of recourse, for a customer UAV ``uav``'s queue released: another UAV still
        flying (agent.core.sortie.hand_back_to), else the truck; a handed delivery released again goes to the
        truck."""
        to = None if kind == HANDED else hand_back_to(
            uav, [v for v in range(n_uav) if not uav_state.get(v, {}).get("lost")])
        if to is None:
            rc["handed_to_truck"] += 1
            return
        rc["handed_back"] += 1
        pending[to].append(cust)

    def run_uav(uav: int, customers=()) -> None:
        """Fly the UAV's mission queue (agent.core.recourse.MissionQueue: its own ``customers`` first, then
        deliveries handed to it, refused ones at their recourse turn) on the UAV's state (a later call
        continues it)."""
        nonlocal steps_total, flight_s
        u = uav_state.get(uav)
        if u is None:
            u = uav_state[uav] = {
                "turb": field.turbulence(np.random.default_rng(np.random.SeedSequence([setup.wind_seed, 1, uav]))),
                "landed": int(sc.depot), "t_ready": 0.0, "outcomes": [], "used": 0.0, "m_min": math.inf,
                "decisions": 0, "delivered": 0, "crash": "", "paths": [], "k": 0,
                "queue": MissionQueue.of(customers, agent.recourse), "lost": False}
        queue: MissionQueue = u["queue"]
        for c in pending[uav]:
            queue.hand_to(c)
        pending[uav].clear()
        turb, landed, t_ready = u["turb"], u["landed"], u["t_ready"]
        outcomes, paths = u["outcomes"], u["paths"]
        used, m_min, decisions, delivered, crash = u["used"], u["m_min"], u["decisions"], u["delivered"], u["crash"]
        while queue and not u["lost"]:
            cust, kind = queue.pop()
            k = u["k"]
            node, t = next_launch(sc, int(cust), landed, t_ready, truck_assisted=fid.truck_launch,
                                  decision_s=decide_s)
            if n_late(t):      # the truck is late by then: it launches on its real schedule
                node, t = next_launch(sched(n_late(t))[0], int(cust), landed, t_ready, truck_assisted=fid.truck_launch,
                                      decision_s=decide_s)
            # recourse flies only from a launch that stays a return target until it decides
            covered = kind == FIRST or launch_decision_covered(_open_until(sched(n_late(t))[0], node, t), t, policy0)
            act = queue.at_turn(cust, kind, node, covered)
            if act == HAND_BACK:
                hand_back(uav, cust, kind)
            if act not in (FLY, RETRY):
                continue
            u["k"] += 1
            ss = np.random.SeedSequence([setup.wind_seed, 2, uav, k]).spawn(2)
            veh = vehicle_from_config(sim_b, np.random.default_rng(ss[0]), payload_kg=payload0,
                                      start_ne_m=(float(ne[node, 0]), float(ne[node, 1])), start_alt_m=0.0, t_s=t)
            tel = make_tel(tel_p, np.random.default_rng(ss[1]), cells=sim.battery.cells)
            est = WindEstimator(est_params)
            feed = est.feed
            bat = {"r": BatteryReading(), "anchor": None}
            # the pack as the agent reads it: BATT_CAPACITY (the model's nominal mAh) x cells x the nominal cell voltage
            nominal_v = sim.battery.cells * agent.battery.cell_nominal_v
            pack_wh = pack_energy_wh(veh.battery.capacity_nominal_ah * 1000.0, sim.battery.cells,
                                     agent.battery.cell_nominal_v)
            st = {"s": veh.state, "n": 0}

            def fly(cmd: Command, until: tuple, max_s: float) -> object:
                """Step physics + telemetry + estimator until the stop condition ``until``
                (:mod:`sim_bridge.vehicle.flight_kernel`), a crash or ``max_s``."""
                t_end = st["s"].t_s + max_s
                # The physics first (the compiled loop, or the same loop in Python), then its telemetry, then the
                # estimator: within one call nothing flows back (telemetry and estimator only read the states,
                # each from its own generator), so the three tight loops compute what one interleaved loop does,
                # in the same order, with warmer caches. Compiled, the states stay rows of floats: the compiled
                # telemetry reads them (only the last becomes a VehicleState).
                if compiled_path:
                    rows = flight_kernel.fly_rows(veh, turb, cmd, dt, until, t_end)
                    s = veh.state
                    n = len(rows)
                    recs = tel.run(rows)
                    if track is not None:
                        track.extend((uav, *x) for x in rows[track_every - 1::track_every, :4].tolist())
                else:
                    states = flight_kernel.fly_python(veh, turb, cmd, dt, until, t_end)
                    s = states[-1]
                    n = len(states)
                    recs = []
                    add = recs.extend
                    for x in states:
                        add(tel.step(x))
                    if track is not None:
                        track.extend((uav, x.t_s, x.n_m, x.e_m, x.alt_m) for x in states[track_every - 1::track_every])
                b = None        # the last BATTERY_STATUS: only the agent's next Sense reads it (after this call)
                for r in recs:
                    if type(r) is BatteryStatus:
                        b = r
                    else:
                        feed(r)
                if b is not None:
                    bat["r"] = BatteryReading(float(b.battery_remaining_pct), int(b.energy_consumed_hj),
                                              int(b.current_consumed_mah), float(b.voltage_v),
                                              bool(b.current_a >= 0.0))
                st["s"] = s
                st["n"] += n
                return s

            t_launch = t
            policy = sortie_policy(flight, holding=late is not None)
            rec = {"t0": 0.0}
            trk = {"hold_decisions": [], "holds": [], "targets": []}

            def wind_fn(rd: Reading, v: int, prev_mean):
                truth = None
                if view in (CLAIRVOYANT, TRUE_MEAN):
                    truth = truth_edge_wind(field, g, rd.t_s, alt, rec.get("prev_truth"))
                    rec["prev_truth"] = truth.mean_ne_m_s
                    if view == CLAIRVOYANT:
                        return truth
                # the agent's own per-edge wind (agent.core.pipeline.decision_inputs), from the waypoint
                return reference_view(view, decision_inputs(g, params, rd.estimate, ne[v], wind_map, prev_mean), truth)

            def perform(eff):
                """The campaign's effects: simulated physics, telemetry and estimator (see the module docstring)."""
                nonlocal err_sum, eps_sum, n_est, edges_flown, edges_outside
                s = st["s"]
                if isinstance(eff, Sense):
                    rec["t0"] = time.perf_counter()
                    e = est.estimate(s.t_s)
                    # E_rem as the agent computes it from the same BATTERY_STATUS fields (agent.core.battery.e_rem)
                    en, bat["anchor"] = e_rem(bat["r"], bat["anchor"], s.airborne, pack_wh, nominal_v, e_max,
                                              params.margin.soc_error_frac, agent.battery.voltage_error_frac,
                                              agent.battery.percent_error_frac)
                    return Reading(s.t_s, en.e_rem_wh, en.err_wh, estimate_record(e, s.t_s),
                                   windows=sched(n_late(s.t_s))[1])
                if isinstance(eff, Event):
                    if eff.kind == "decision":
                        plan_ms.append((time.perf_counter() - rec["t0"]) * 1e3)
                        dd = eff.data
                        rd, d, obs = dd["reading"], dd["decision"], dd["obs"]
                        if d.edge is not None:      # the claim the edge is certified with
                            w_e = dd["wind"]
                            rec["claim"] = (int(d.edge), w_e.mean_ne_m_s[d.edge].copy(), float(w_e.eps_m_s[d.edge]))
                        if late is not None:
                            _truck_decision(trk, dd, stop_nodes)
                            trigger(dd)     # turning back to a stop / holding at one: the truck is late from now on
                        mean = (rd.estimate["north_m_s"], rd.estimate["east_m_s"])
                        tw = field.mean_at(s.n_m, s.e_m, alt, rd.t_s)
                        err_sum += math.hypot(mean[0] - tw[0], mean[1] - tw[1])
                        eps_sum += _eps_used(rd)
                        n_est += 1
                        if trace:
                            _, ret_path = dd["ctx"].robust_return(obs, obs.node, rd.t_s)
                            traces.append({"ret_path": [int(x) for x in ret_path], "uav": uav, "sortie": k,
                                           "t_s": rd.t_s, "node": obs.node, "edge": d.edge, "reason": d.reason,
                                           "returning": d.returning, "target": d.target, "path": list(d.path),
                                           "margin_wh": dd["margin_wh"], "e_rem_wh": rd.energy_rem_wh,
                                           "est_ne": list(mean), "eps": _eps_used(rd), "true_ne": list(tw),
                                           "pos_ne": [s.n_m, s.e_m], "energy_used_wh": s.energy_used_wh,
                                           "terms": decision_terms(dd["ctx"], obs, d, rd.estimate)})
                    return None
                if isinstance(eff, Takeoff):
                    s = fly(Command(target_alt_m=eff.alt_m, airspeed_m_s=va_hold),
                            (UNTIL_ALT, eff.alt_m - 1.0, 0.0, 0.0), 120.0)
                elif isinstance(eff, Hold):
                    until = eff.until_t_s
                    if not s.airborne:          # a ground launch waiting on the truck: stay down
                        cmd = land_here
                    elif eff.at_node is None:
                        cmd = Command(target_alt_m=alt, airspeed_m_s=va_hold)
                    else:
                        cmd = Command(target_ne_m=tuple(ne[eff.at_node]), target_alt_m=alt, airspeed_m_s=va_hold)
                    t_hold0 = s.t_s
                    s = fly(cmd, (UNTIL_TIME, until, 0.0, 0.0), until - s.t_s + dt)
                    if eff.at_node in stop_nodes and s.airborne:
                        trk["holds"].append((int(eff.at_node), t_hold0, s.t_s))
                elif isinstance(eff, Goto):
                    tn, te = float(ne[eff.node, 0]), float(ne[eff.node, 1])
                    acc = flight.acceptance_radius_m
                    if rec.get("leg") != eff.edge:
                        rec["leg"], rec["leg_t0"], rec["leg_e0"] = eff.edge, s.t_s, s.energy_used_wh
                    s = fly(Command(target_ne_m=(tn, te), target_alt_m=alt), (UNTIL_NEAR, tn, te, acc * acc),
                            eff.timeout_s + dt)
                    arrived = (s.n_m - tn) ** 2 + (s.e_m - te) ** 2 <= acc * acc
                    # an edge counts once flown to its end, or when the UAV is lost on it (a crash on an edge
                    # whose truth left the claim must not count as a trial whose truth stayed inside)
                    if (arrived or s.crashed) and rec.get("claim", (None,))[0] == eff.edge:
                        _, m_e, eps_e = rec["claim"]
                        edges_flown += 1
                        inside = edge_truth_inside(field, ne[g.src[eff.edge]], ne[g.dst[eff.edge]],
                                                   0.5 * (rec["leg_t0"] + s.t_s), alt, m_e, eps_e)
                        edges_outside += not inside
                        if trace:
                            edge_log.append({"uav": uav, "sortie": k, "edge": int(eff.edge), "arrived": bool(arrived),
                                             "t0_s": rec["leg_t0"], "t1_s": s.t_s, "inside": bool(inside),
                                             "energy_wh": s.energy_used_wh - rec["leg_e0"], "claim_ne": list(m_e),
                                             "eps_m_s": eps_e, "payload_kg": veh.payload_kg})
                        rec["leg"] = None
                    return FlightStatus(s.t_s, s.airborne, s.crashed, arrived and not s.crashed, s.crash_reason or "")
                elif isinstance(eff, Release):
                    veh.set_payload_kg(0.0)
                    return None
                elif isinstance(eff, Land):
                    if eff.node is not None:
                        trk["land"] = (int(eff.node), s.t_s)
                    s = fly(land_here, LANDED, 900.0)
                elif isinstance(eff, ReturnToLaunch):
                    s = _rtl(fly, ne[sc.depot], alt, acc_r=flight.acceptance_radius_m, land=land_here,
                             max_s=eff.timeout_s)
                else:  # pragma: no cover - a new effect the campaign does not know is a bug
                    raise TypeError(f"unknown sortie effect {eff!r}")
                return FlightStatus(s.t_s, s.airborne, s.crashed, False, s.crash_reason or "")

            drv = sortie_driver(SortieSpec(uav, int(cust), node, t_launch), policy, planner, g, params, windows,
                                int(sc.depot), wind_fn)
            res = run_sync(drv, perform)
            s = st["s"]
            if trace:
                sortie_log.append({"uav": uav, "sortie": k, "energy_wh": s.energy_used_wh,
                                   "outcome": res.state.outcome.value, "delivered": bool(res.state.delivered)})
            sortie = res.state
            path = res.path
            decisions += res.decisions
            m_min = min(m_min, sortie_m_min_wh(res))
            if res.crash_reason:
                crash = res.crash_reason
            outcomes.append(sortie.outcome)
            used += s.energy_used_wh
            steps_total += st["n"]
            flight_s += s.t_s - t_launch
            delivered += int(sortie.delivered)
            paths.append(path)
            if late is not None:
                truck_raw.append((trk, uav, k, t_launch, s.t_s, sortie))
            after = queue.after_sortie(cust, kind, delivered=sortie.delivered, refusal=res.refusal,
                                       last_estimate=res.last_estimate,
                                       lost=sortie.outcome is Outcome.RETURN_FAILURE)
            if after == DELIVERED:
                delivered_set.add(int(cust))
            elif after == HAND_BACK:            # refused by the UAV it was handed to: the truck takes it
                hand_back(uav, cust, kind)
            if sortie.outcome is Outcome.RETURN_FAILURE:
                u["lost"] = True
                break
            landed, t_ready = sortie.node, s.t_s + fid.swap_time_s
        u.update(landed=landed, t_ready=t_ready, used=used, m_min=m_min, decisions=decisions, delivered=delivered,
                 crash=crash)

    for uav, customers in enumerate(sc.assignment):
        if len(customers) or pending[uav]:
            run_uav(uav, customers)
    while any(pending.values()):    # handed to a UAV simulated earlier: it flies them after its own tour
        for v in range(n_uav):
            if pending[v]:
                run_uav(v)
    queues = [uav_state[v]["queue"] for v in sorted(uav_state)]
    recourse = {k: sum(q.counts[k] for q in queues) for k in ("refusals", "retried", "retried_delivered")}
    recourse.update(handed_back=rc["handed_back"], handed_delivered=sum(q.counts["handed_delivered"] for q in queues),
                    handed_to_truck=rc["handed_to_truck"], kept=sum(q.counts["kept"] for q in queues))
    refusal_checks: dict[str, int] = {}
    for q in queues:
        for c, n in q.refusal_checks.items():
            refusal_checks[c] = refusal_checks.get(c, 0) + n
    for uav in sorted(uav_state):
        u = uav_state[uav]
        if u["lost"] or any(o is Outcome.RETURN_FAILURE for o in u["outcomes"]):
            out = Outcome.RETURN_FAILURE
        elif u["queue"].held <= delivered_set:
            out = Outcome.SUCCESS
        else:
            out = Outcome.SAFE_ABORT
        uav_results.append(UavResult(uav, out.value, u["delivered"], len(sc.assignment[uav]), len(u["outcomes"]),
                                     u["used"], u["m_min"], u["decisions"], u["crash"], u["paths"]))

    outs = [u.outcome for u in uav_results]
    all_customers = {int(c) for cs in sc.assignment for c in cs}
    if Outcome.RETURN_FAILURE.value in outs:
        fleet = Outcome.RETURN_FAILURE
    elif outs and all_customers <= delivered_set:
        fleet = Outcome.SUCCESS
    else:
        fleet = Outcome.SAFE_ABORT
    return MissionResult(
        method=method, outcome=fleet.value, m_min_wh=min((u.m_min_wh for u in uav_results), default=math.inf),
        deliveries=sum(u.deliveries for u in uav_results), assigned=sum(u.assigned for u in uav_results),
        energy_used_wh=sum(u.energy_used_wh for u in uav_results), sorties=sum(u.sorties for u in uav_results),
        decisions=sum(u.decisions for u in uav_results),
        planning_ms_mean=float(np.mean(plan_ms)) if plan_ms else math.nan,
        planning_ms_max=float(np.max(plan_ms)) if plan_ms else math.nan,
        flight_time_s=flight_s, sim_steps=steps_total,
        est_err_m_s=err_sum / n_est if n_est else math.nan, est_eps_m_s=eps_sum / n_est if n_est else math.nan,
        crash_reason=";".join(sorted({u.crash_reason for u in uav_results if u.crash_reason})),
        uavs=uav_results, trace=traces if trace else None, track=track,
        truck=_truck_summary([_truck_sortie(*raw, ev_at[0] if ev_at else None, dt, lambda t: sched(n_late(t))[0])
                              for raw in truck_raw], events, ev_at) if events else None, edges_flown=edges_flown,
        edges_outside=edges_outside, edge_energy=edge_log if trace else None,
        sortie_energy=sortie_log if trace else None, recourse=recourse, refusal_checks=refusal_checks)


def _open_until(sc: Scenario, node: int, t_s: float) -> float:
    """When the return target ``node`` closes after ``t_s`` on the truck's schedule ``sc`` (the depot: never)."""
    if int(node) == int(sc.depot):
        return math.inf
    ends = [float(b) for v, a, b in zip(sc.truck_stops, sc.truck_arrive_s, sc.truck_depart_s)
            if int(v) == int(node) and float(b) >= t_s]
    return max(ends) if ends else -math.inf


# ------------------------------------------------------------------------------------------ the late truck
def _truck_decision(trk: dict, dd: dict, stop_nodes: set) -> None:
    """A decision's late-truck record: its return target, and at a truck stop it holds at, the hover budget
    (hover power bound at the stop over its in-edges' eps disks; hover to E_res + the reading's error)."""
    d, obs, rd, ctx = dd["decision"], dd["obs"], dd["reading"], dd["ctx"]
    v = int(obs.node)
    if d.returning and d.target is not None:
        trk["targets"].append((rd.t_s, int(d.target)))
    if d.edge is None and d.target == v and v in stop_nodes:
        hover_w = float(ctx.hover_bound_w(obs.payload_kg, [v])[0])
        budget_wh = rd.energy_rem_wh - ctx.floor_wh - obs.soc_error_wh
        trk["hold_decisions"].append((rd.t_s, v, max(budget_wh, 0.0) / hover_w * 3600.0 if hover_w > 0 else math.inf))


def _truck_sortie(trk: dict, uav: int, k: int, t_launch: float, t_end: float, sortie, at_s: float | None,
                  dt: float, schedule_at) -> dict:
    """One sortie under the late truck: how it ended (``waited``: held at a stop and landed on the truck there;
    ``diverted``: held at a stop or changed its return target after the delay, and landed elsewhere;
    ``landed``: neither), for every hold decision the hover after it against its budget, and whether a
    landing on a truck stop began while the truck was really there (its true schedule: the late one from
    ``at_s`` on). ``affected``: airborne when the truck became late (never when it never was)."""
    at = math.inf if at_s is None else at_s
    hold_s = sum(b - a for _, a, b in trk["holds"])
    hold_nodes = {v for v, _, _ in trk["holds"]}
    failed = sortie.outcome is Outcome.RETURN_FAILURE
    landed = None if failed else int(sortie.node)
    before = [tg for t, tg in trk["targets"] if t < at]
    after = {tg for t, tg in trk["targets"] if t >= at}
    changed = bool(before) and bool(after - {before[-1]})
    if hold_s > 0 and landed in hold_nodes:
        kind = "waited"
    elif hold_s > 0 or changed:
        kind = "diverted"
    else:
        kind = "landed"
    slack = []
    for t_i, v, budget_s in trk["hold_decisions"]:
        ends = [b for u, a, b in trk["holds"] if u == v and b > t_i]
        hovered = (max(ends) - t_i) if ends else 0.0
        slack.append(budget_s - hovered)
    on_truck = None
    true0 = schedule_at(0.0)
    if "land" in trk and trk["land"][0] in {int(x) for x in true0.truck_stops}:
        v, t_l = trk["land"]
        true = schedule_at(t_l)
        on_truck = any(a - 1e-6 <= t_l <= b + 1e-6 for n, a, b in
                       zip(true.truck_stops.tolist(), true.truck_arrive_s.tolist(), true.truck_depart_s.tolist())
                       if n == v)
    return {"uav": uav, "sortie": k, "t_launch_s": t_launch, "t_end_s": t_end,
            "affected": t_launch <= at <= t_end, "landed_on_truck": on_truck,
            "kind": kind, "hold_s": hold_s, "landed_node": landed, "outcome": sortie.outcome.value,
            "hold_decisions": len(slack), "over_budget": sum(x < -dt for x in slack),
            "min_hover_slack_s": min(slack) if slack else None}


def _truck_summary(recs: list[dict], events: list, ev_at: list) -> dict:
    """Counts over the sorties still flying when the truck became late (``affected``)."""
    at_s = ev_at[0] if ev_at else None
    aff = [r for r in recs if r["affected"]]
    out = {"delay_s": sum(e.delay_s for e in events[:len(ev_at)]), "at_s": at_s, "delays_at_s": list(ev_at),
           "sorties": recs, "affected": len(aff),
           "over_budget": sum(r["over_budget"] for r in recs),
           "landed_without_truck": sum(r["landed_on_truck"] is False for r in recs),
           "return_failures": sum(r["outcome"] == Outcome.RETURN_FAILURE.value for r in aff)}
    for kind in ("waited", "diverted", "landed"):
        out[kind] = sum(r["kind"] == kind for r in aff)
    return out
