"""One fleet decision step: one graph update, then every UAV's decision (paper: decoupled per-UAV routing).

Multi-UAV coordination is through the shared truck and common safe-return constraints only (paper,
"Task Allocation and EWR Routing"), so the step is a loop over UAVs on a shared
:class:`StepContext` whose per-payload edge update and return searches are computed once.
"""

from __future__ import annotations

import numpy as np

from agent.core.graph import CompiledGraph, EdgeWind, require_return_reachable
from agent.core.params import ModelParams
from agent.core.step import Decision, ReturnWindows, StepContext, UavObservation
from agent.errors import ScenarioError


def check_assignment(graph: CompiledGraph, assignment, launch_node: int) -> None:
    """An assignment must give at least one UAV a customer, and every customer must have a way home."""
    if not assignment or not any(len(a) for a in assignment):
        raise ScenarioError("empty assignment: no UAV has a customer to deliver")
    require_return_reachable(graph, [launch_node], what="launch node")
    for uav, custs in enumerate(assignment):
        for c in custs:
            if not (0 <= c < graph.n_nodes):
                raise ScenarioError(f"uav {uav}: customer node {c} is not in the graph")
        require_return_reachable(graph, list(custs), what=f"uav {uav} customer")


def fleet_step(graph: CompiledGraph, params: ModelParams, t_s: float, wind: EdgeWind, windows: ReturnWindows,
               planners: dict[int, object], observations: list[UavObservation]) -> dict[int, Decision]:
    """Every UAV decides once on a shared step context; returns decisions keyed by uav id."""
    for obs in observations:
        obs.validate(graph.n_nodes)
    ctx = fleet_context(graph, params, t_s, wind, windows, observations)
    return {obs.uav_id: planners[obs.uav_id].decide(ctx, obs) for obs in observations}


def fleet_context(graph: CompiledGraph, params: ModelParams, t_s: float, wind: EdgeWind, windows: ReturnWindows,
                  observations: list[UavObservation], backend: str = "kernel") -> StepContext:
    """The shared step context of a fleet: return searches bounded by the largest E_rem (plus E_max, so
    clipped margins are unchanged) and stopped once every UAV's node, out-neighbours and goal are
    settled (every E_ret a decision reads; tests/core/test_kernels.py holds it equal to the reference)."""
    nodes = [o.node for o in observations]
    goals = [o.goal for o in observations if o.goal is not None]  # EWR's lookahead reads E_ret(goal)
    focus = np.concatenate([np.asarray(nodes + goals, dtype=np.int64)] +
                           [graph.dst[graph.out_ptr[v]:graph.out_ptr[v + 1]].astype(np.int64) for v in nodes])
    limit = max((o.energy_rem_wh for o in observations), default=0.0) + params.uav.battery_capacity_wh
    return StepContext(graph, params, t_s, wind, windows, backend=backend, energy_limit_wh=limit, focus_nodes=focus)


def local_edge_wind(graph: CompiledGraph, mean_ne_m_s, eps_m_s: float, tau_s: float, uav_ne_m,
                    prev_mean_ne_m_s=None, eps_per_km_m_s: float = 0.6, tau_per_km_s: float = 30.0) -> EdgeWind:
    """Per-edge wind from one UAV's own estimate: the mean everywhere, eps_W and tau_e growing with the
    distance of each edge's midpoint from the UAV (the single-agent case of the fleet wind map)."""
    mid = 0.5 * (graph.ne_m[graph.src] + graph.ne_m[graph.dst])
    d_km = np.hypot(mid[:, 0] - float(uav_ne_m[0]), mid[:, 1] - float(uav_ne_m[1])) / 1000.0
    mean = np.broadcast_to(np.asarray(mean_ne_m_s, dtype=float), (graph.n_edges, 2)).copy()
    prev = mean.copy() if prev_mean_ne_m_s is None else \
        np.broadcast_to(np.asarray(prev_mean_ne_m_s, dtype=float), (graph.n_edges, 2)).copy()
    return EdgeWind(mean, eps_m_s + eps_per_km_m_s * d_km, tau_s + tau_per_km_s * d_km, prev)
