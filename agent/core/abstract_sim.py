"""Energy-ledger sortie simulator on the graph (no vehicle dynamics): the planner's own world.

Each edge's true energy and duration come from the planner's energy model evaluated at a *true*
per-edge wind that the planner never sees; the planner sees estimates (mean, eps_W, tau) from a
caller-supplied function. This isolates the decision logic: if the true wind of every edge lies in
every eps_W ball the planner is given, the true edge energy lies within E_t(e) +- dE_W(t, e), which is
the premise of EWR's return-safety property. The vehicle-physics simulator (``sim_bridge``) is the
harder world; this one is for property tests and quick what-ifs.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import numpy as np

from agent.core.energy import edge_energy, hover_coefficients, hover_power_w, hover_power_wind_w, power_terms
from agent.core.graph import CompiledGraph, EdgeWind
from agent.core.mission import (Outcome, SortieState, on_arrival, on_decision, on_drop, on_energy_exhausted,
                                on_landed, start_sortie)
from agent.core.params import ModelParams
from agent.core.step import ReturnWindows, StepContext, UavObservation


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


def true_edge_energy(graph: CompiledGraph, params: ModelParams, wind_ne_m_s: np.ndarray, payload_kg: float
                     ) -> tuple[np.ndarray, np.ndarray]:
    """(energy_wh, duration_s) of every edge at the given wind (no uncertainty)."""
    ee = edge_energy(graph.length_m, graph.unit_ne, wind_ne_m_s, 0.0, power_terms(params, payload_kg),
                     params.uav.airspeed_m_s, params.planner.min_ground_speed_m_s)
    with np.errstate(divide="ignore", invalid="ignore"):
        dur = np.where(np.isfinite(ee.energy_wh), graph.length_m / ee.ground_speed_m_s, np.inf)
    return ee.energy_wh, dur


def fly_sortie(graph: CompiledGraph, params: ModelParams, planner, *, uav_id: int, customer: int, launch_node: int,
               t0_s: float, energy_wh: float, windows: ReturnWindows, true_wind_ne_m_s: np.ndarray | None = None,
               estimate: Callable[[int, float], EdgeWind], soc_bias_wh: float = 0.0,
               soc_error_wh: float | None = None, max_steps: int = 1000,
               truth: Callable[[int, float, float], tuple[float, float]] | None = None,
               on_step: Callable[[float, UavObservation, object, float], None] | None = None,
               backend: str = "kernel", reading_resolution_wh: float = 0.0) -> AbstractResult:
    """Fly one sortie; ``estimate(step, t_s)`` gives the planner's per-edge wind at each decision.

    The truth is either a fixed per-edge wind ``true_wind_ne_m_s`` (E, 2) or a callable
    ``truth(edge, t_depart_s, payload_kg) -> (energy_wh, duration_s)``. ``on_step(t, obs, decision,
    margin_wh)`` is called after every decision (for logs and metrics). Hovering (the drop, a wait at
    a truck stop) costs the hover power at the true wind of the edge the UAV arrived by (still air
    with a ``truth`` callable). ``reading_resolution_wh``: the E_rem reading is quantized to this and
    reads high by up to one step (the adversarial rounding of an integer-percent BATTERY_STATUS).
    """
    true_speed = None if true_wind_ne_m_s is None else np.hypot(true_wind_ne_m_s[:, 0], true_wind_ne_m_s[:, 1])

    def hover_w(payload_kg: float, last_edge: int | None) -> float:
        if true_speed is None or last_edge is None:
            return hover_power_w(params, payload_kg)
        return float(hover_power_wind_w(hover_coefficients(params, payload_kg), true_speed[last_edge]))

    def reading(e_wh: float) -> float:
        if reading_resolution_wh <= 0 or not math.isfinite(e_wh):
            return e_wh
        return math.ceil(e_wh / reading_resolution_wh) * reading_resolution_wh

    payload0 = params.uav.payload_kg
    if truth is None:
        tables = {p: true_edge_energy(graph, params, true_wind_ne_m_s, p) for p in {payload0, 0.0}}

        def truth(e: int, t_s: float, payload_kg: float) -> tuple[float, float]:
            en, du = tables[payload_kg]
            return float(en[e]), float(du[e])
    if soc_error_wh is None:
        soc_error_wh = params.margin.soc_error_frac * params.uav.battery_capacity_wh
    s: SortieState = start_sortie(uav_id, customer, launch_node, payload0)
    e_true, t = float(energy_wh), float(t0_s)
    m_min = math.inf
    path, reasons = [launch_node], []
    last_edge = None
    planner.start_leg(uav_id)
    for step in range(max_steps):
        ctx = StepContext(graph, params, t, estimate(step, t), windows, backend=backend,
                          energy_limit_wh=e_true + abs(soc_bias_wh) + params.uav.battery_capacity_wh)
        obs = UavObservation(uav_id, t, s.node, s.goal, s.phase, s.payload_kg, reading(e_true + soc_bias_wh),
                             soc_error_wh)
        d = planner.decide(ctx, obs)
        reasons.append(d.reason)
        if d.edge is None:
            if ctx.target_available(s.node):
                k = np.flatnonzero(graph.targets == s.node)
                wait = max(0.0, float(np.min(windows.open_from_s[k])) - t)
                e_true -= hover_w(s.payload_kg, last_edge) * wait / 3600.0
                if e_true < 0:
                    s = on_energy_exhausted(s)
                else:
                    s = on_landed(s, s.node)
            else:
                s = on_energy_exhausted(s)  # stranded in the air with nothing to fly: cannot return
            break
        margins, _ = ctx.margin_terms(obs, np.array([d.edge]))
        # an eps ball reaching unflyable wind makes dE_W infinite: clip at -E_max to keep means finite
        margins = np.maximum(margins, -params.uav.battery_capacity_wh)
        m_min = min(m_min, float(margins[0]))
        if on_step is not None:
            on_step(t, obs, d, float(margins[0]))
        was_outbound = s.phase == "outbound_loaded"
        s = on_decision(s, d)
        if was_outbound and d.returning:
            planner.start_leg(uav_id)
        e_edge, dur = truth(d.edge, t, s.payload_kg)
        e_true -= e_edge
        t += dur
        if not math.isfinite(e_true) or e_true < 0:
            s = on_energy_exhausted(s)
            break
        u = int(graph.dst[d.edge])
        last_edge = int(d.edge)
        path.append(u)
        s = on_arrival(s, u)
        if s.phase == "delivery":
            e_true -= hover_w(s.payload_kg, last_edge) * params.uav.delivery_hover_s / 3600.0
            t += params.uav.delivery_hover_s
            if e_true < 0:
                s = on_energy_exhausted(s)
                break
            s = on_drop(s)
            planner.start_leg(uav_id)
    return AbstractResult(s.outcome, s.delivered, e_true, m_min, step + 1, path, reasons, t)
