"""Energy-ledger sortie simulator on the graph (no vehicle dynamics): the planner's own world.

The sortie is flown by the one sortie driver (:func:`agent.core.sortie.sortie_driver`, the same state
machine the MAVLink agent and the campaign fly); this module supplies only its effects, as bookkeeping
on an energy ledger:

- ``Sense`` -> a :class:`~agent.core.sortie.Reading`: the ledger's true energy plus the SOC bias, rounded
  up to ``reading_resolution_wh`` (the adversarial rounding of an integer-percent BATTERY_STATUS), and
  the caller's per-edge estimate ``estimate(step, t_s)`` for decision number ``step``;
- ``Goto`` -> the edge's true energy and duration (the planner's energy model, eq. edge energy, at the
  *true* per-edge wind the planner never sees, or a caller's ``truth`` callable) leave the ledger;
- ``Hold`` (the drop, a wait at a truck stop) -> hover power at the true wind of the edge the UAV
  arrived by (still air with a ``truth`` callable) for the held time; on the ground it costs nothing;
- ``Takeoff`` / ``Land`` cost nothing (the model prices level flight and hover only);
- ``ReturnToLaunch`` (the planner has no return path at all) -> a return failure: this world has no
  autopilot failsafe, so a planner that gives up in the air is charged with the stranding.

A ledger that goes negative in the air is a crash (a return failure). The launch is a ground launch
on the converged estimate (no convergence wait). This isolates the decision logic: if the true wind of
every edge lies in every eps_W ball the planner is given, the true edge energy lies within
E_t(e) +- dE_W(t, e), the premise of EWR's return-safety property (tests/agent/core/test_return_safety.py).
The vehicle-physics simulator (``sim_bridge``) is the harder world.
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from agent.core._validate import check
from agent.core.energy import edge_energy, hover_coefficients, hover_power_w, hover_power_wind_w, power_terms
from agent.core.graph import CompiledGraph, EdgeWind
from agent.core.mission import Outcome
from agent.core.params import ModelParams
from agent.core.sortie import (Effect, Event, FlightStatus, Goto, Hold, Land, Reading, Release, ReturnToLaunch, Sense,
                               SortiePolicy, SortieSpec, Takeoff, run_sync, sortie_driver)
from agent.core.step import ReturnWindows, StepContext, UavObservation

if TYPE_CHECKING:
    from agent.core.planners.base import Planner

#: How the ledger world flies a sortie: a ground launch on the converged estimate, no sortie timeout
#: worth the name (``max_steps`` bounds the sortie), edges flown whole (no re-checks).
LEDGER_POLICY = SortiePolicy(launch="ground", min_hover_s=0.0, converge_timeout_s=0.0, sortie_timeout_s=1e6,
                             rtl_timeout_s=1e6)


@dataclasses.dataclass
class AbstractResult:
    outcome: Outcome
    delivered: bool
    energy_left_wh: float
    m_min_wh: float
    steps: int
    path: list[int]
    reasons: list[str]
    t_end_s: float = 0.0
    launch_margin_wh: float = math.nan     # the launch decision's best first-edge margin (taken or not)


def true_edge_energy(graph: CompiledGraph, params: ModelParams, wind_ne_m_s: np.ndarray, payload_kg: float
                     ) -> tuple[np.ndarray, np.ndarray]:
    """(energy_wh, duration_s) of every edge at the given wind (no uncertainty)."""
    ee = edge_energy(graph.length_m, graph.unit_ne, wind_ne_m_s, 0.0, power_terms(params, payload_kg),
                     params.uav.airspeed_m_s, params.planner.min_ground_speed_m_s)
    with np.errstate(divide="ignore", invalid="ignore"):
        dur = np.where(np.isfinite(ee.energy_wh), graph.length_m / ee.ground_speed_m_s, np.inf)
    return ee.energy_wh, dur


class _StepLimit(Exception):
    """``max_steps`` decisions taken and the sortie is still going (the result stays IN_PROGRESS)."""


class LedgerHost:
    """The energy-ledger effects of one sortie (see the module docstring); ``perform`` is the host."""

    def __init__(self, graph: CompiledGraph, params: ModelParams, *, energy_wh: float, t0_s: float,
                 estimate: Callable[[int, float], EdgeWind], truth: Callable[[int, float, float], tuple[float, float]],
                 hover_w: Callable[[float, int | None], float], soc_bias_wh: float, soc_error_wh: float,
                 reading_resolution_wh: float, max_steps: int,
                 on_step: Callable[[float, UavObservation, object, float], None] | None):
        self.graph, self.params = graph, params
        self.e_true_wh, self.t_s = float(energy_wh), float(t0_s)
        self.estimate, self.truth, self.hover_w = estimate, truth, hover_w
        self.soc_bias_wh, self.soc_error_wh = soc_bias_wh, soc_error_wh
        self.resolution_wh, self.max_steps, self.on_step = reading_resolution_wh, max_steps, on_step
        self.payload_kg = params.uav.payload_kg
        self.airborne = False
        self.last_edge: int | None = None
        self.senses = 0
        self.reasons: list[str] = []
        self.path: list[int] = []
        self.m_min_wh = math.inf
        self.delivered = False

    def reading_wh(self) -> float:
        e = self.e_true_wh + self.soc_bias_wh
        if self.resolution_wh <= 0 or not math.isfinite(e):
            return e
        return math.ceil(e / self.resolution_wh) * self.resolution_wh

    def _status(self, **kw: Any) -> FlightStatus:
        return FlightStatus(self.t_s, self.airborne, **kw)

    def _drain(self, e_wh: float, why: str) -> FlightStatus:
        self.e_true_wh -= e_wh
        if not math.isfinite(self.e_true_wh) or self.e_true_wh < 0:
            self.airborne = False
            return self._status(crashed=True, crash_reason=why)
        return self._status()

    def perform(self, eff: Effect) -> Any:
        if isinstance(eff, Sense):
            if self.senses >= self.max_steps:
                raise _StepLimit
            wind = self.estimate(self.senses, self.t_s)
            self.senses += 1
            return Reading(self.t_s, self.reading_wh(), self.soc_error_wh,
                           {"north_m_s": 0.0, "east_m_s": 0.0, "eps_m_s": math.nan, "tau_s": math.nan,
                            "converged": True, "edge_wind": wind})
        if isinstance(eff, Event):
            dd = eff.data
            if eff.kind == "decision":
                d = dd["decision"]
                self.reasons.append(d.reason)
                if d.edge is not None:
                    self.m_min_wh = min(self.m_min_wh, dd["margin_wh"])
                    if self.on_step is not None:
                        self.on_step(dd["obs"].t_s, dd["obs"], d, dd["margin_wh"])
            elif eff.kind == "delivered":
                self.delivered = True
            return None
        if isinstance(eff, Takeoff):
            self.airborne = True
            return self._status()
        if isinstance(eff, Hold):
            wait_s = max(0.0, eff.until_t_s - self.t_s)
            self.t_s = max(self.t_s, eff.until_t_s)
            if not self.airborne:
                return self._status()
            return self._drain(self.hover_w(self.payload_kg, self.last_edge) * wait_s / 3600.0, "battery exhausted hovering")
        if isinstance(eff, Goto):
            e_edge, dur = self.truth(eff.edge, self.t_s, self.payload_kg)
            self.t_s += dur
            self.last_edge = int(eff.edge)
            fs = self._drain(e_edge, f"battery exhausted on edge {eff.edge}")
            if fs.crashed:
                return fs
            self.path.append(int(eff.node))
            return self._status(arrived=True)
        if isinstance(eff, Release):
            self.payload_kg = 0.0
            return None
        if isinstance(eff, Land):
            self.airborne = False
            return self._status()
        if isinstance(eff, ReturnToLaunch):
            self.airborne = False
            return self._status(crashed=True, crash_reason="no return path (the ledger world has no failsafe RTL)")
        raise TypeError(f"abstract_sim: unknown sortie effect {eff!r}")


def fly_sortie(graph: CompiledGraph, params: ModelParams, planner: Planner, *, uav_id: int, customer: int,
               launch_node: int, t0_s: float, energy_wh: float, windows: ReturnWindows,
               true_wind_ne_m_s: np.ndarray | None = None,
               estimate: Callable[[int, float], EdgeWind], soc_bias_wh: float = 0.0,
               soc_error_wh: float | None = None, max_steps: int = 1000,
               truth: Callable[[int, float, float], tuple[float, float]] | None = None,
               on_step: Callable[[float, UavObservation, object, float], None] | None = None,
               backend: str = "kernel", reading_resolution_wh: float = 0.0,
               policy: SortiePolicy = LEDGER_POLICY, depot: int | None = None) -> AbstractResult:
    """Fly one sortie through the sortie driver on the energy ledger; ``estimate(step, t_s)`` gives the
    planner's per-edge wind at decision number ``step``.

    The truth is either a fixed per-edge wind ``true_wind_ne_m_s`` (E, 2) or a callable
    ``truth(edge, t_depart_s, payload_kg) -> (energy_wh, duration_s)``. ``on_step(t, obs, decision,
    margin_wh)`` is called after every decision that flies an edge (for logs and metrics).
    ``reading_resolution_wh``: the E_rem reading is quantized to this and reads high by up to one step.
    ``policy``: a ground launch without re-checks (``LEDGER_POLICY``; ``hold_redecide_period_s`` may be
    set: the ledger holds in pieces). ``depot``: the RTL target (default: the graph's first target).
    """
    check(policy.launch == "ground", "abstract_sim.fly_sortie policy.launch",
          f"{policy.launch!r}: the ledger world launches from the ground")
    check(policy.recheck_period_s is None, "abstract_sim.fly_sortie policy.recheck_period_s",
          "must be None: the ledger flies each edge whole")
    check((true_wind_ne_m_s is None) != (truth is None), "abstract_sim.fly_sortie",
          "give exactly one of true_wind_ne_m_s and truth")
    true_speed = None if true_wind_ne_m_s is None else np.hypot(true_wind_ne_m_s[:, 0], true_wind_ne_m_s[:, 1])

    def hover_w(payload_kg: float, last_edge: int | None) -> float:
        if true_speed is None or last_edge is None:
            return hover_power_w(params, payload_kg)
        return float(hover_power_wind_w(hover_coefficients(params, payload_kg), true_speed[last_edge]))

    if truth is None:
        assert true_wind_ne_m_s is not None  # checked above: exactly one of the two is given
        tables = {p: true_edge_energy(graph, params, true_wind_ne_m_s, p) for p in {params.uav.payload_kg, 0.0}}

        def truth(e: int, t_s: float, payload_kg: float) -> tuple[float, float]:
            en, du = tables[payload_kg]
            return float(en[e]), float(du[e])
    if soc_error_wh is None:
        soc_error_wh = params.margin.soc_error_frac * params.uav.battery_capacity_wh
    host = LedgerHost(graph, params, energy_wh=energy_wh, t0_s=t0_s, estimate=estimate, truth=truth,
                      hover_w=hover_w, soc_bias_wh=soc_bias_wh, soc_error_wh=soc_error_wh,
                      reading_resolution_wh=reading_resolution_wh, max_steps=max_steps, on_step=on_step)
    cap_wh = abs(soc_bias_wh) + params.uav.battery_capacity_wh

    def context_fn(t_s: float, wind: EdgeWind, win: ReturnWindows, obs: UavObservation) -> StepContext:
        return StepContext(graph, params, t_s, wind, win, backend=backend, energy_limit_wh=host.e_true_wh + cap_wh)

    depot = int(graph.targets[0]) if depot is None else int(depot)
    drv = sortie_driver(SortieSpec(uav_id, customer, launch_node, t0_s), policy, planner, graph, params, windows,
                        depot, lambda rd, v, prev: rd.estimate["edge_wind"], context_fn)
    try:
        res = run_sync(drv, host.perform)
    except _StepLimit:
        drv.close()
        return AbstractResult(Outcome.IN_PROGRESS, host.delivered, host.e_true_wh, host.m_min_wh, host.senses,
                              [launch_node] + host.path, host.reasons, host.t_s)
    return AbstractResult(res.state.outcome, res.state.delivered, host.e_true_wh, res.m_min_wh, res.decisions,
                          res.path, host.reasons, host.t_s, res.launch_margin_wh)
