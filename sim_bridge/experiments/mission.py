"""Fast-time fleet mission on the energy graph under a real wind log (the main job's engine).

Each UAV flies its assigned customers one parcel per sortie (battery swapped on the truck between
sorties), launching from where it last landed. Truth: the :class:`TrueWindField` built from a real
log (profile law, gust zones, vortex, shear; time-compressed), evaluated at each edge's midpoint at
departure time, through the planner's energy model: the planner never sees it.

What the planner sees (until the Kalman estimator of issue 4 lands, this is an explicit stand-in):
the true mean wind *at the UAV's position*, ``delay_s`` old, plus seeded Gaussian noise, applied to
every edge, with eps_W = k sigma_noise + growth with the edge's distance from the UAV and tau_e =
delay + age. The spatial structure away from the UAV is therefore unknown to the planner, as it
would be in flight. Every method sees the same estimates (paired): same scenario, same wind seed.

Not modelled here (the vehicle-physics simulator is): turbulence, battery sag, vehicle dynamics.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from agent.core.abstract_sim import fly_sortie
from agent.core.energy import edge_energy, power_terms
from agent.core.graph import EdgeWind
from agent.core.mission import Outcome, mission_outcome
from agent.core.params import ModelParams
from agent.core.planners import make_planner
from agent.core.scenario import Scenario
from agent.core.step import graph_and_windows

FLIGHT_ALT_M = 30.0


@dataclasses.dataclass(frozen=True)
class EstimateModel:
    delay_s: float = 30.0            # sensing + update delay of the wind estimate
    noise_m_s: float = 0.8           # 1-sigma noise per horizontal component
    eps_k: float = 2.45              # eps_W = eps_k sigma (95 % of a 2-D Gaussian) ...
    eps_per_km_m_s: float = 0.6      # ... plus this much per km of distance from the UAV
    tau_per_km_s: float = 30.0       # staleness added per km of distance


@dataclasses.dataclass
class LedgerUavResult:
    uav_id: int
    outcome: str
    deliveries: int
    assigned: int
    energy_used_wh: float
    m_min_wh: float
    steps: int
    step_ms: float
    paths: list[list[int]]


@dataclasses.dataclass
class LedgerMissionResult:
    method: str
    outcome: str
    uavs: list[LedgerUavResult]
    m_min_wh: float
    deliveries: int
    assigned: int
    energy_used_wh: float
    step_ms: float
    margins: list[tuple[int, float, float]]  # (uav, t_s, margin_wh) per decision


def run_mission(scenario: Scenario, field, params: ModelParams, method: str, seed: int,
                est: EstimateModel = EstimateModel(), battery_wh: float | None = None,
                swap_s: float = 120.0) -> LedgerMissionResult:
    g, win = graph_and_windows(scenario)
    mid = 0.5 * (g.ne_m[g.src] + g.ne_m[g.dst])
    battery = params.uav.battery_capacity_wh if battery_wh is None else battery_wh
    terms = {p: power_terms(params, p) for p in (0.0, params.uav.payload_kg)}
    va, vmin = params.uav.airspeed_m_s, params.planner.min_ground_speed_m_s

    def truth(e: int, t_s: float, payload_kg: float) -> tuple[float, float]:
        w = field.mean_ne_m_s(mid[e:e + 1], t_s, FLIGHT_ALT_M)
        ee = edge_energy(g.length_m[e:e + 1], g.unit_ne[e:e + 1], w, 0.0, terms[payload_kg], va, vmin)
        en = float(ee.energy_wh[0])
        return en, (float(g.length_m[e] / ee.ground_speed_m_s[0]) if math.isfinite(en) else math.inf)

    results, margins = [], []
    planner = make_planner(method)
    for uav, customers in enumerate(scenario.assignment):
        rng = np.random.default_rng([seed, uav])
        node, t = scenario.depot, 0.0
        sorties, used, steps, plan_s, m_min, delivered, paths = [], 0.0, 0, 0.0, math.inf, 0, []
        pos = {"v": node}

        def estimate(step: int, t_s: float) -> EdgeWind:
            here = g.ne_m[pos["v"]][None, :]
            w0 = field.mean_ne_m_s(here, max(t_s - est.delay_s, 0.0), FLIGHT_ALT_M)[0]
            w0 = w0 + rng.normal(0.0, est.noise_m_s, 2)
            dist_km = np.hypot(*(mid - here).T) / 1000.0
            mean = np.tile(w0, (g.n_edges, 1))
            eps = est.eps_k * est.noise_m_s + est.eps_per_km_m_s * dist_km
            tau = est.delay_s + est.tau_per_km_s * dist_km
            return EdgeWind(mean, eps, tau, mean)

        def on_step(t_s, obs, d, margin, _uav=uav):
            margins.append((_uav, t_s, margin))
            if d.edge is not None:
                pos["v"] = int(g.dst[d.edge])

        for c in customers:
            pos["v"] = node
            t0 = time.perf_counter()
            r = fly_sortie(g, params, planner, uav_id=uav, customer=int(c), launch_node=node, t0_s=t,
                           energy_wh=battery, windows=win, estimate=estimate, truth=truth, on_step=on_step,
                           soc_bias_wh=float(rng.uniform(-1, 1)) * params.margin.soc_error_frac * battery)
            plan_s += time.perf_counter() - t0
            steps += r.steps
            used += battery - r.energy_left_wh
            m_min = min(m_min, r.m_min_wh)
            delivered += int(r.delivered)
            paths.append(r.path)
            sorties.append(r)
            if r.outcome is Outcome.RETURN_FAILURE:
                break
            node, t = r.path[-1], r.t_end_s + swap_s
        outcome = mission_outcome([_as_state(r) for r in sorties]) if sorties else Outcome.SUCCESS
        results.append(LedgerUavResult(uav, outcome.value, delivered, len(customers), used, m_min, steps,
                                 1e3 * plan_s / max(steps, 1), paths))
    fleet = [Outcome(u.outcome) for u in results if u.assigned]
    if any(o is Outcome.RETURN_FAILURE for o in fleet):
        outcome = Outcome.RETURN_FAILURE
    elif all(o is Outcome.SUCCESS for o in fleet):
        outcome = Outcome.SUCCESS
    else:
        outcome = Outcome.SAFE_ABORT
    steps = sum(u.steps for u in results)
    return LedgerMissionResult(method, outcome.value, results, min((u.m_min_wh for u in results), default=math.inf),
                         sum(u.deliveries for u in results), sum(u.assigned for u in results),
                         sum(u.energy_used_wh for u in results),
                         sum(u.step_ms * u.steps for u in results) / max(steps, 1), margins)


def _as_state(r):
    from agent.core.mission import SortieState

    return SortieState(uav_id=0, customer=0, node=0, outcome=r.outcome)
