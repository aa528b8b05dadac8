"""The one sortie driver: launch, edge flight with re-checks, delivery, return, truck rendezvous, landing.

Every host flies a sortie through this driver and only supplies its *effects*: the MAVLink agent turns
them into commands to a real autopilot, the fast campaign into steps of simulated physics, the
energy-ledger simulator into bookkeeping. What the campaign measures is therefore what the agent flies.

The driver is a generator (pure: no clock, no I/O, no randomness). It yields an :class:`Effect`; the
host performs it and sends back the result (a :class:`FlightStatus`, a :class:`Reading`, or ``None``)::

    drv = sortie_driver(spec, policy, planner, wind_fn)
    effect = next(drv)
    while True:
        try:
            effect = drv.send(host.perform(effect))
        except StopIteration as stop:
            result = stop.value            # SortieResult
            break

One sortie (paper, "Task Allocation and EWR Routing"; the state machine is :mod:`agent.core.mission`):

1. **Launch.** ``policy.launch == "airborne"``: take off, hover ``min_hover_s``, keep hovering until the
   estimate has converged and (``measure_before_launch``) carries the window mean of the UAV's own estimates
   at cruise height, its measured variability, or ``converge_timeout_s`` has passed, then decide. ``"ground"``: wait on the truck
   until converged or ``converge_timeout_s``, decide, and take off only if the first edge is admissible
   (otherwise the UAV never leaves the truck: a safe abort).
2. **Decisions** at every waypoint: :class:`Reading` -> per-edge wind (``wind_fn``, the host's wind map) ->
   step context -> ``planner.decide``. An estimate that is not converged at a later waypoint (after a
   link loss the filter has predicted across the gap) is the launch rule again: hover there until it has
   re-converged or ``reconverge_timeout_s`` has passed, then decide on what it says. The decision rule's margin of the chosen edge (eq. decision rule)
   is the M_min summand (clipped at -E_max).
3. **Edge flight** toward the next waypoint; with ``recheck_period_s`` the driver wakes every period of
   vehicle time, re-reads the battery and the estimate and re-evaluates the flown edge's margin (logged).
   Arrival means within the acceptance radius (the host's :class:`FlightStatus.arrived`), nothing else.
4. **Delivery**: hover ``delivery_hover_s`` at the customer, release the parcel, start the return leg.
5. **Return target.** At a truck stop whose window has not opened yet the UAV holds; with
   ``hold_redecide_period_s`` it re-decides every period while holding (the planner re-certifies the
   hover against the latest windows and may divert), and lands only on a decision whose windows
   (``Reading.windows``: the coordinator's revised ones, or the plan's) say it is open: the truck is
   there. At the depot or an open stop it lands. With no return path at all the autopilot's RTL.
6. **Recourse** (:class:`RecoursePolicy`, configs/agent.toml ``[recourse]``): a sortie that refuses its customer
   (at launch, or by turning back loaded) records a :class:`Refusal` (which check decided, from
   :func:`agent.core.explain.decision_terms`, and the estimate it decided on). The host's mission queue
   (:class:`agent.core.recourse.MissionQueue`, the campaign's and the agent's) asks :func:`recourse_action` what
   to do with that customer later: retry it (the estimate or the route changed enough to matter), or hand it
   back to the coordinator (another UAV, else the truck).
7. **Terminal states.** A crash, or a battery reading of empty, is a return failure; a sortie timeout
   hands the vehicle to RTL. In every terminal state with the vehicle still airborne the driver yields
   a :class:`Land` or :class:`ReturnToLaunch` first: no sortie ends with the vehicle left in the air.
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING, Any, Awaitable, Callable, Generator, Mapping, Sequence

import numpy as np

from agent.core.explain import decision_terms
from agent.core.pipeline import window_mean_measured
from agent.core.mission import (Outcome, SortieState, on_arrival, on_decision, on_drop, on_energy_exhausted,
                                on_landed, start_sortie)
from agent.core._validate import check, check_finite_range
from agent.core.graph import CompiledGraph, EdgeWind
from agent.core.params import ModelParams
from agent.core.step import Decision, ReturnWindows, StepContext, UavObservation

if TYPE_CHECKING:
    from agent.core.planners.base import Planner


# ------------------------------------------------------------------------------------------ effects
@dataclasses.dataclass(frozen=True)
class Effect:
    """Something the host must do; the host sends back the result named by each subclass."""


@dataclasses.dataclass(frozen=True)
class Sense(Effect):
    """Read the battery and the wind estimate now. Reply: :class:`Reading`."""


@dataclasses.dataclass(frozen=True)
class Takeoff(Effect):
    """Arm (if needed) and climb to ``alt_m`` above the launch point. Reply: :class:`FlightStatus`."""
    alt_m: float


@dataclasses.dataclass(frozen=True)
class Hold(Effect):
    """Hold position until vehicle time ``until_t_s`` (on the ground: wait). ``at_node``: hold over that
    waypoint (None: where the vehicle is). Reply: :class:`FlightStatus`."""
    until_t_s: float
    at_node: int | None = None


@dataclasses.dataclass(frozen=True)
class Goto(Effect):
    """Fly toward waypoint ``node`` at cruise altitude until within the acceptance radius, a crash, or
    ``timeout_s`` of vehicle time from now. Consecutive ``Goto`` to the same node continue one leg.
    Reply: :class:`FlightStatus` (``arrived`` set)."""
    node: int
    edge: int
    timeout_s: float


@dataclasses.dataclass(frozen=True)
class Release(Effect):
    """Release the parcel (the payload becomes 0). Reply: None."""
    customer: int


@dataclasses.dataclass(frozen=True)
class Land(Effect):
    """Land where the vehicle is and wait until it is on the ground. Reply: :class:`FlightStatus`."""
    node: int | None
    reason: str = ""


@dataclasses.dataclass(frozen=True)
class ReturnToLaunch(Effect):
    """The autopilot's RTL (fly home and land); wait until on the ground, at most ``timeout_s`` of vehicle
    time for the flight home. Reply: :class:`FlightStatus`."""
    reason: str
    timeout_s: float = 3600.0


@dataclasses.dataclass(frozen=True)
class Event(Effect):
    """A record for the host's log / fleet link (``kind``: decision, recheck, delivered, outcome). Reply: None."""
    kind: str
    data: dict


# ------------------------------------------------------------------------------------------ replies
@dataclasses.dataclass(frozen=True)
class FlightStatus:
    t_s: float                      # vehicle time
    airborne: bool
    crashed: bool = False           # the vehicle is lost (physics crash); nothing more can be commanded
    arrived: bool = False           # Goto: within the acceptance radius of its node
    crash_reason: str = ""


@dataclasses.dataclass(frozen=True)
class Reading:
    """What a decision sees: vehicle time, the energy reading and the wind estimate (``estimate`` is the
    host's record: north_m_s, east_m_s, eps_m_s, tau_s, converged; ``wind_fn`` turns it into per-edge
    wind). ``windows``: the latest truck windows (None: the plan's)."""
    t_s: float
    energy_rem_wh: float
    energy_err_wh: float
    estimate: dict
    battery_empty: bool = False
    windows: ReturnWindows | None = None


# ------------------------------------------------------------------------------------------ config
@dataclasses.dataclass(frozen=True)
class SortiePolicy:
    """How a host flies a sortie (configs/agent.toml [flight], configs/paper.toml [fidelity])."""
    cruise_alt_m: float = 30.0
    launch: str = "airborne"                 # "airborne" | "ground" (see the module docstring)
    min_hover_s: float = 10.0                # airborne launch: hover at least this long before deciding
    measure_before_launch: bool = True       # ... and until the UAV has measured its own variability at cruise
                                             # height (pipeline.window_mean_measured), within converge_timeout_s
    converge_timeout_s: float = 10.0         # ... and at most this long waiting for convergence
    converge_poll_s: float = 1.0             # convergence is checked this often while waiting
    reconverge_timeout_s: float = 30.0       # a later decision on an unconverged estimate: hover this long at most
    sortie_timeout_s: float = 5400.0         # vehicle time from launch, then RTL
    rtl_timeout_s: float = 3600.0            # the flight home of a timed-out sortie's RTL
    recheck_period_s: float | None = None    # re-check the flown edge's margin every period (None: never)
    hold_redecide_period_s: float | None = None  # early at a truck stop: re-decide every period (None: wait)

    def __post_init__(self) -> None:
        check(self.launch in ("airborne", "ground"), "launch", f"{self.launch!r} must be 'airborne' or 'ground'")
        check(isinstance(self.measure_before_launch, bool), "measure_before_launch",
              f"{self.measure_before_launch!r} must be true or false")
        check_finite_range("cruise_alt_m", self.cruise_alt_m, 2.0, 500.0)
        check_finite_range("min_hover_s", self.min_hover_s, 0.0, 3600.0)
        check_finite_range("converge_timeout_s", self.converge_timeout_s, 0.0, 3600.0)
        check_finite_range("converge_poll_s", self.converge_poll_s, 0.01, 600.0)
        check_finite_range("reconverge_timeout_s", self.reconverge_timeout_s, 0.0, 3600.0)
        check_finite_range("sortie_timeout_s", self.sortie_timeout_s, 1.0, 1e6)
        check_finite_range("rtl_timeout_s", self.rtl_timeout_s, 1.0, 1e6)
        for name in ("recheck_period_s", "hold_redecide_period_s"):
            v = getattr(self, name)
            if v is not None:
                check_finite_range(name, v, 0.01, 3600.0)


@dataclasses.dataclass(frozen=True)
class RecoursePolicy:
    """What becomes of a customer a sortie refused (configs/agent.toml ``[recourse]``; :func:`recourse_action`).

    The refusal is kept with the estimate it was decided on; the customer goes to the end of the UAV's
    queue and, at its turn, is retried (at most ``max_retries`` times) if the UAV's latest estimate differs
    from the refusal's by at least ``mean_change_m_s`` in the mean wind or eps_W has fallen by at least
    ``eps_drop_m_s``, or (``new_route``) the sortie would launch from another node than the refused one
    (another route to the customer). Otherwise, with ``hand_back``, it is handed back to the coordinator for
    another UAV or the truck; without, it stays undelivered. Every retry is a new sortie, certified as
    any other: recourse never relaxes a check."""
    max_retries: int = 1
    mean_change_m_s: float = 1.0
    eps_drop_m_s: float = 0.5
    new_route: bool = True
    hand_back: bool = True

    def __post_init__(self) -> None:
        check(isinstance(self.max_retries, int) and not isinstance(self.max_retries, bool)
              and 0 <= self.max_retries <= 10, "max_retries", f"{self.max_retries!r} must be an integer 0..10")
        check_finite_range("mean_change_m_s", self.mean_change_m_s, 0.0, 100.0)
        check_finite_range("eps_drop_m_s", self.eps_drop_m_s, 0.0, 100.0)
        for name in ("new_route", "hand_back"):
            check(isinstance(getattr(self, name), bool), name, f"{getattr(self, name)!r} must be true or false")


@dataclasses.dataclass(frozen=True)
class Refusal:
    """A sortie's refusal of its customer: where and when, the check that decided
    (:func:`agent.core.explain.decision_terms`: filter, margin, lookahead, ...) and the estimate it decided on."""
    customer: int
    launch_node: int
    node: int                        # where it refused (the launch node: at launch; else on the way)
    t_s: float
    check: str
    reason: str
    mean_ne_m_s: tuple[float, float]
    eps_m_s: float
    at_launch: bool
    terms: dict = dataclasses.field(default_factory=dict, compare=False, repr=False)


def recourse_action(refusal: Refusal, latest_estimate: Mapping[str, Any] | None, launch_node: int, tries: int,
                    policy: RecoursePolicy) -> str:
    """The recourse rule of :class:`RecoursePolicy` (pure): ``"retry"``, ``"hand_back"`` or ``"keep"`` (no
    hand-back configured: the customer stays undelivered). ``latest_estimate``: the UAV's latest estimate
    record (north_m_s, east_m_s, eps_m_s; None: none since the refusal); ``launch_node``: where the retry
    would launch; ``tries``: retries already flown for this customer."""
    if tries < policy.max_retries:
        if policy.new_route and int(launch_node) != refusal.launch_node:
            return "retry"
        if latest_estimate is not None:
            dn = float(latest_estimate["north_m_s"]) - refusal.mean_ne_m_s[0]
            de = float(latest_estimate["east_m_s"]) - refusal.mean_ne_m_s[1]
            eps = float(latest_estimate.get("eps_m_s", math.inf))
            if math.hypot(dn, de) >= policy.mean_change_m_s or refusal.eps_m_s - eps >= policy.eps_drop_m_s:
                return "retry"
    return "hand_back" if policy.hand_back else "keep"


def launch_decision_covered(open_until_s: float, t_launch_s: float, policy: SortiePolicy) -> bool:
    """A launch at a return target whose window ends at ``open_until_s`` (inf: the depot) keeps that target
    open until the launch decision at the latest (takeoff, ``min_hover_s`` and ``converge_timeout_s``):
    a sortie refused at launch can then land where it took off. Recourse flies a retry or a handed-back
    delivery only from such a launch (a refusal there would otherwise leave a UAV whose truck has gone
    with no return target near)."""
    return open_until_s - t_launch_s >= policy.min_hover_s + policy.converge_timeout_s


def hand_back_to(from_uav: int, candidates: Sequence[int]) -> int | None:
    """The UAV a handed-back delivery goes to: the first of ``candidates`` (the coordinator's live UAVs in
    its order) after ``from_uav`` cyclically, never ``from_uav`` itself; None: the truck delivers it."""
    others = sorted(int(u) for u in candidates if int(u) != int(from_uav))
    if not others:
        return None
    later = [u for u in others if u > from_uav]
    return later[0] if later else others[0]


@dataclasses.dataclass(frozen=True)
class SortieSpec:
    uav_id: int
    customer: int
    launch_node: int
    t_launch_s: float                       # mission time of the launch (sortie timeout base)


@dataclasses.dataclass
class SortieResult:
    state: SortieState                      # final state: outcome, landed node, delivered
    path: list[int]                         # waypoints reached, launch node first
    decisions: int = 0
    m_min_wh: float = math.inf              # min decision-rule margin over the edges taken
    launch_margin_wh: float = math.nan      # the launch decision's best first-edge margin (taken or not)
    crash_reason: str = ""
    last_decision: Decision | None = None
    t_end_s: float = math.nan
    refusal: Refusal | None = None          # the sortie refused its customer (recourse: RecoursePolicy)
    last_estimate: dict | None = None       # the estimate record of the last decision (recourse_action)


WindFn = Callable[[Reading, int, Any], EdgeWind]     # (reading, node, prev_mean) -> per-edge wind
ContextFn = Callable[[float, EdgeWind, ReturnWindows, UavObservation], StepContext]


def fleet_context_fn(graph: CompiledGraph, params: ModelParams) -> ContextFn:
    """The campaign's context (:func:`agent.core.planners.fleet.fleet_context` with one UAV)."""
    from agent.core.planners.fleet import fleet_context

    return lambda t_s, wind, windows, obs: fleet_context(graph, params, t_s, wind, windows, [obs])


# ------------------------------------------------------------------------------------------ driver
def sortie_driver(spec: SortieSpec, policy: SortiePolicy, planner: Planner, graph: CompiledGraph, params: ModelParams,
                  windows: ReturnWindows, depot: int, wind_fn: WindFn, context_fn: ContextFn | None = None
                  ) -> Generator[Effect, Any, SortieResult]:
    """Fly one sortie (see the module docstring); returns its :class:`SortieResult`."""
    context_fn = context_fn or fleet_context_fn(graph, params)
    e_max = params.uav.battery_capacity_wh
    s = start_sortie(spec.uav_id, spec.customer, spec.launch_node, params.uav.payload_kg)
    planner.start_leg(spec.uav_id)
    res = SortieResult(state=s, path=[spec.launch_node])
    t_deadline = spec.t_launch_s + policy.sortie_timeout_s
    prev_mean = None
    win = windows

    def decide(rd: Reading, st: SortieState) -> Generator[Effect, Any, tuple[Decision, StepContext]]:
        """Reading -> per-edge wind -> context -> decision; logs it (yield from)."""
        nonlocal prev_mean, win
        if rd.windows is not None:
            win = rd.windows
        wind = wind_fn(rd, st.node, prev_mean)
        obs = UavObservation(spec.uav_id, rd.t_s, st.node, st.goal, st.phase, st.payload_kg,
                             rd.energy_rem_wh, rd.energy_err_wh)
        ctx = context_fn(rd.t_s, wind, win, obs)
        d = planner.decide(ctx, obs)
        prev_mean = (rd.estimate["north_m_s"], rd.estimate["east_m_s"])
        margin = math.nan
        if d.edge is not None:
            mg, _ = ctx.margin_terms(obs, np.array([d.edge]))
            margin = max(float(mg[0]), -e_max)
            res.m_min_wh = min(res.m_min_wh, margin)
        if res.decisions == 0:      # the launch decision's best margin: counts even when it refuses
            lo, hi = int(graph.out_ptr[st.node]), int(graph.out_ptr[st.node + 1])
            if hi > lo:
                mg_all, _ = ctx.margin_terms(obs, np.arange(lo, hi))
                res.launch_margin_wh = max(float(np.max(mg_all)), -e_max)
        res.decisions += 1
        res.last_decision = d
        res.last_estimate = dict(rd.estimate)
        refusal = None
        if st.phase == "outbound_loaded" and (d.returning or d.edge is None) and res.refusal is None:
            terms = decision_terms(ctx, obs, d, rd.estimate)   # which check refused, term by term
            refusal = res.refusal = Refusal(
                spec.customer, spec.launch_node, int(st.node), float(rd.t_s), str(terms.get("check", "")), d.reason,
                (float(rd.estimate["north_m_s"]), float(rd.estimate["east_m_s"])),
                float(rd.estimate.get("eps_m_s", math.nan)), res.decisions == 1, terms)
        yield Event("decision", {"state": st, "obs": obs, "decision": d, "ctx": ctx, "wind": wind, "reading": rd,
                                 "margin_wh": margin, "refusal": refusal})
        return d, ctx

    def finish(st: SortieState, fs: FlightStatus | None, why: str) -> Generator[Effect, Any, SortieResult]:
        res.state = st
        res.t_end_s = fs.t_s if fs is not None else math.nan
        yield Event("outcome", {"state": st, "reason": why, "crash_reason": res.crash_reason})
        return res

    # ---------------------------------------------------------------- 1. launch
    fs: FlightStatus | None = None
    if policy.launch == "ground":
        rd = yield Sense()
        t_conv = rd.t_s + policy.converge_timeout_s
        while not rd.estimate.get("converged", False) and rd.t_s < t_conv:
            yield Hold(until_t_s=min(t_conv, rd.t_s + policy.converge_poll_s))
            rd = yield Sense()
        d, ctx = yield from decide(rd, s)
        if d.edge is None:          # not certifiable at launch: never leave the truck
            s = on_landed(s, s.node)
            return (yield from finish(s, None, "not certifiable at launch: " + d.reason))
        fs = yield Takeoff(policy.cruise_alt_m)
        if fs.crashed:
            res.crash_reason = fs.crash_reason or "crashed"
            return (yield from finish(on_energy_exhausted(s), fs, "crashed at takeoff"))
        pending = d
    else:
        fs = yield Takeoff(policy.cruise_alt_m)
        if not fs.crashed and policy.min_hover_s > 0:
            fs = yield Hold(until_t_s=fs.t_s + policy.min_hover_s)
        t_conv = spec.t_launch_s + policy.converge_timeout_s
        while not fs.crashed and fs.t_s < t_conv:
            rd = yield Sense()
            if rd.estimate.get("converged", False) and (
                    not policy.measure_before_launch or window_mean_measured(rd.estimate)):
                break
            fs = yield Hold(until_t_s=min(t_conv, fs.t_s + policy.converge_poll_s))
        pending = None

    # ---------------------------------------------------------------- 2.-5. waypoint loop
    while not fs.crashed:
        if pending is None:
            if fs.t_s - spec.t_launch_s > policy.sortie_timeout_s:
                break
            rd = yield Sense()
            if res.decisions > 0 and not rd.estimate.get("converged", False):
                t_rc = rd.t_s + policy.reconverge_timeout_s   # the launch rule: no decision on an
                while not rd.battery_empty and rd.t_s < t_rc:  # estimate that has not re-converged
                    fs = yield Hold(until_t_s=min(t_rc, rd.t_s + policy.converge_poll_s), at_node=s.node)
                    if fs.crashed:
                        break
                    rd = yield Sense()
                    if rd.estimate.get("converged", False):
                        break
                if fs.crashed:
                    break
            if rd.battery_empty:
                res.crash_reason = "battery empty"
                break
            d, ctx = yield from decide(rd, s)
        else:
            d, pending = pending, None
        if d.edge is None:
            if d.target is not None and ctx.target_available(s.node):
                kk = np.flatnonzero(graph.targets == s.node)
                opens = float(np.min(win.open_from_s[kk]))
                if fs.t_s < opens:          # early at a truck stop: the truck is not there yet
                    if policy.hold_redecide_period_s is None:
                        fs = yield Hold(until_t_s=opens, at_node=s.node)
                    else:
                        fs = yield Hold(until_t_s=min(opens, fs.t_s + policy.hold_redecide_period_s),
                                        at_node=s.node)
                        if not fs.crashed:
                            continue        # re-decide: re-certify, maybe divert; land on a decision that
                                            # finds the window open (the latest windows: the truck is there)
                if not fs.crashed:
                    fs = yield Land(s.node, "at return target")
                if not fs.crashed:
                    s = on_landed(s, s.node)
            else:                           # no return path: the autopilot's failsafe RTL to the depot
                fs = yield ReturnToLaunch("no return path: " + d.reason, policy.sortie_timeout_s)
                if not fs.crashed:
                    s = on_landed(s, depot)
                    res.path.append(depot)
            break
        was_outbound = s.phase == "outbound_loaded"
        s = on_decision(s, d)
        if was_outbound and d.returning:
            planner.start_leg(spec.uav_id)
        u = int(graph.dst[d.edge])
        while True:                          # fly the edge, re-checking its margin every period
            remaining = policy.sortie_timeout_s - (fs.t_s - spec.t_launch_s)
            step = remaining if policy.recheck_period_s is None else min(remaining, policy.recheck_period_s)
            fs = yield Goto(u, int(d.edge), step)
            if fs.crashed or fs.arrived or policy.recheck_period_s is None or fs.t_s >= t_deadline:
                break
            rd = yield Sense()
            if rd.battery_empty:
                break
            wind = wind_fn(rd, s.node, prev_mean)
            obs = UavObservation(spec.uav_id, rd.t_s, s.node, s.goal, s.phase, s.payload_kg,
                                 rd.energy_rem_wh, rd.energy_err_wh)
            ctx_r = context_fn(rd.t_s, wind, win if rd.windows is None else rd.windows, obs)
            m = float(ctx_r.margin_terms(obs, np.array([d.edge]))[0][0])
            yield Event("recheck", {"state": s, "edge": int(d.edge), "t_s": rd.t_s, "margin_wh": m,
                                    "energy_rem_wh": rd.energy_rem_wh})
        if fs.crashed:
            break
        if not fs.arrived:
            continue                        # timed out on the edge: the loop's timeout check ends the sortie
        res.path.append(u)
        s = on_arrival(s, u)
        if s.phase == "delivery":
            fs = yield Hold(until_t_s=fs.t_s + params.uav.delivery_hover_s, at_node=u)
            if fs.crashed:
                break
            yield Release(s.customer)
            s = on_drop(s)
            planner.start_leg(spec.uav_id)
            yield Event("delivered", {"state": s, "customer": s.customer, "t_s": fs.t_s})

    # ---------------------------------------------------------------- 6. terminal states
    if fs.crashed:
        res.crash_reason = fs.crash_reason or "crashed"
        return (yield from finish(on_energy_exhausted(s), fs, "crashed"))
    if s.done:
        return (yield from finish(s, fs, "landed"))
    if res.crash_reason == "battery empty":   # the reading says empty while airborne: land now
        if fs.airborne:
            fs = yield Land(None, "battery empty")
        return (yield from finish(on_energy_exhausted(s), fs, "battery empty"))
    fs = yield ReturnToLaunch("sortie timeout", policy.rtl_timeout_s)   # sortie timeout: failsafe RTL
    if fs.crashed:
        res.crash_reason = fs.crash_reason or "crashed"
        return (yield from finish(on_energy_exhausted(s), fs, "crashed on RTL"))
    return (yield from finish(on_landed(s, depot), fs, "sortie timeout: RTL"))


async def run_async(driver: Generator[Effect, Any, SortieResult], perform: Callable[[Effect], Awaitable[Any]]
                    ) -> SortieResult:
    """Drive a sortie with an asyncio host: ``await perform(effect) -> reply`` (the MAVLink agent). An
    exception the host raises (a failsafe condition) propagates to the caller, which handles it."""
    effect = next(driver)
    while True:
        reply = await perform(effect)
        try:
            effect = driver.send(reply)
        except StopIteration as stop:
            return stop.value


def run_sync(driver: Generator[Effect, Any, SortieResult], perform: Callable[[Effect], Any]) -> SortieResult:
    """Drive a sortie with a synchronous host: ``perform(effect) -> reply``."""
    effect = next(driver)
    while True:
        try:
            effect = driver.send(perform(effect))
        except StopIteration as stop:
            return stop.value


__all__ = ["Effect", "Sense", "Takeoff", "Hold", "Goto", "Release", "Land", "ReturnToLaunch", "Event",
           "FlightStatus", "Reading", "SortiePolicy", "SortieSpec", "SortieResult", "sortie_driver", "run_sync", "run_async",
           "fleet_context_fn", "Outcome", "sortie_m_min_wh", "RecoursePolicy", "Refusal", "recourse_action",
           "hand_back_to", "launch_decision_covered"]


def sortie_m_min_wh(res: SortieResult) -> float:
    """A sortie's M_min summand over every sortie: its minimum margin over the edges taken, or, when it
    took none (refused at launch), its launch decision's best margin, so refusals stay in the mean."""
    if math.isfinite(res.m_min_wh):
        return res.m_min_wh
    return res.launch_margin_wh if math.isfinite(res.launch_margin_wh) else math.inf
