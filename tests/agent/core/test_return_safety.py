"""Property (b): if every edge's true wind lies in the set the planner claims, EWR lands with >= E_res.

Truth: a fixed per-edge wind the planner never sees. Estimates: at every decision, each edge's mean
is placed so that the truth lies inside its eps_W ball. Scenarios are drawn from a seed: the
paper-size generator and random kNN graphs, calm to storm winds, spatially varying, and
- estimators that sit near the edge of the ball on the optimistic side or jump around inside it;
- ``boundary_worst``: the truth *on* the boundary of every edge's ball, in the direction that makes
  the edge's energy largest (dense search over the circle), so each edge costs its full dE_W;
- ``boundary_shared``: the structured claim, one estimator error shared by every edge (on the
  boundary of the shared disk) plus each edge's own deviation at the boundary of its own disk;
- batteries sized from the planner's own launch-time certificate (0.95-1.3x the certified need), so
  sorties run close to the margin.

The property asserts what the rule promises: no stranding, and every landing with at least E_res of
true energy. The regression cases weaken the bound in a test-only monkeypatch (never production
config) and show that the same property then fails on the same scenarios:
dE_W removed from the next edge, the gradient taken at the estimate instead of the worst case, the
return priced unloaded while the parcel is aboard, the hover wait at a truck stop left unpriced.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from agent.core.abstract_sim import fly_sortie
from agent.core.energy import power_terms
from agent.core.graph import EdgeWind, follow
from agent.core.mission import Outcome
from agent.core.params import MarginParams, ModelParams, PlannerParams, UavParams
from agent.core.planners import EWRPlanner, OnlineReplanPlanner
from agent.core.planners.fleet import FleetEWR
from agent.core.scenario import generate_scenario
from agent.core.step import ReturnWindows, StepContext, UavObservation, graph_and_windows
from tests.agent.core.graphs import knn_graph

MODES = ("random", "optimistic", "jitter", "boundary_worst", "optimistic_jitter", "stale_big_eps",
         "boundary_shared", "boundary_worst")


@dataclasses.dataclass
class Case:
    seed: int
    g: object
    win: ReturnWindows
    customer: int
    launch: int
    true_w: np.ndarray        # (E, 2) the truth
    mode: str
    eps0: np.ndarray          # (E,) claimed radius per edge (shared part included)
    eps_shared: float         # radius of the shared estimator error (boundary_shared), else 0
    est_w: np.ndarray | None  # the fixed estimate of the boundary modes
    battery: float
    tight: bool
    bare: bool = False        # E_safe = E_res + dE_soc only (alpha_w = alpha_p = 0): nothing else hides dE_W
    need_wh: float = math.inf  # the launch-time certified need (finite: the customer is certifiable)


def worst_direction(g, centre_w, radius, payload_kg=0.5, params=None, n_angles=720):
    """Unit vector per edge that maximizes the edge energy on the circle |W - centre| = radius."""
    params = params or ModelParams()
    t = power_terms(params, payload_kg)
    va = params.uav.airspeed_m_s
    ang = np.linspace(0.0, 2 * np.pi, n_angles, endpoint=False)
    d = np.stack([np.cos(ang), np.sin(ang)], axis=1)                       # (A, 2) north/east
    w = centre_w[:, None, :] + np.asarray(radius, float).reshape(-1, 1, 1) * d[None, :, :]   # (E, A, 2)
    u = g.unit_ne[:, None, :]
    wp = w[..., 0] * u[..., 0] + w[..., 1] * u[..., 1]
    wq = -w[..., 0] * u[..., 1] + w[..., 1] * u[..., 0]
    rad = va * va - wq * wq
    vg = np.sqrt(np.maximum(rad, 0.0)) + wp
    fly = (rad > 0) & (vg > params.planner.min_ground_speed_m_s)
    e = np.where(fly, (t.p_nominal_w + t.a_par_w_per_m2s2 * wp * wp + t.a_perp_w_per_m2s2 * wq * wq)
                 / np.where(fly, vg, 1.0), -np.inf)
    return d[np.argmax(e, axis=1)]


def _field(g, rng):
    speed = float(rng.choice([0.0, 3.0, 6.0, 9.0, 12.0])) + rng.uniform(0, 2)
    th = rng.uniform(0, 2 * np.pi)
    base = speed * np.array([np.cos(th), np.sin(th)])
    mid = 0.5 * (g.ne_m[g.src] + g.ne_m[g.dst])
    centre = rng.uniform(-2000, 2000, 2)
    zone = np.exp(-np.sum((mid - centre) ** 2, axis=1) / (2 * 1200.0**2))[:, None]
    return base[None, :] * (1 + 0.6 * zone) + rng.normal(0, 0.5 + 0.1 * speed, (g.n_edges, 2))


_CASES: dict[int, Case] = {}


def make_case(seed: int, params: ModelParams | None = None) -> Case:
    """The seeded scenario (cached: a copy per call, the arrays shared read-only)."""
    if params is None and seed in _CASES:
        return dataclasses.replace(_CASES[seed])
    case = _make_case(seed, params)
    if params is None and len(_CASES) < 4096:
        _CASES[seed] = dataclasses.replace(case)
    return case


def _make_case(seed: int, params: ModelParams | None) -> Case:
    rng = np.random.default_rng(seed)
    if seed % 2 == 0:
        sc = generate_scenario(10, 2, seed=seed)
        g, win = graph_and_windows(sc)
        customer = int(rng.choice(sc.uav_customers))
        launch = sc.depot
    else:
        g = knn_graph(int(rng.integers(25, 70)), seed, half_m=float(rng.uniform(1500, 4500)))
        lo = rng.uniform(0, 1500, g.targets.size - 1)
        win = ReturnWindows(np.concatenate([[-np.inf], lo]),
                            np.concatenate([[np.inf], lo + rng.uniform(60, 1200, lo.size)]))
        customer = int(rng.choice(np.setdiff1d(np.arange(g.n_nodes), g.targets)))
        launch = 0
    field = _field(g, rng)
    mode = MODES[seed % len(MODES)]
    eps0 = rng.uniform(0.2, 3.0, g.n_edges)
    eps_shared, est_w = 0.0, None
    true_w = field
    if mode == "boundary_worst":
        est_w = field
        true_w = est_w + worst_direction(g, est_w, eps0) * eps0[:, None]
    elif mode == "boundary_shared":
        eps_shared = float(rng.uniform(0.3, 1.5))
        eps0 = eps_shared + rng.uniform(0.1, 2.0, g.n_edges)
        est_w = field
        ang = rng.uniform(0, 2 * np.pi)
        shared = eps_shared * np.array([np.cos(ang), np.sin(ang)])
        own = eps0 - eps_shared
        true_w = est_w + shared[None, :] + worst_direction(g, est_w + shared[None, :], own) * own[:, None]
    battery = float(rng.choice([100.0, 50.0, 35.0]))
    tight = bool(rng.random() < 0.6)
    case = Case(seed, g, win, customer, launch, true_w, mode, eps0, eps_shared, est_w, battery, tight,
                bare=bool(tight and rng.random() < 0.5))
    if tight:
        need = case.need_wh = certified_need_wh(case, params or case_params(case))
        if math.isfinite(need):
            case.battery = float(np.clip(need * rng.uniform(0.97, 1.1), 12.0, 100.0))
    return case


def estimator(case: Case, rng):
    """Estimates whose claimed set always contains the truth (adversarially placed)."""
    g, true_w, mode, eps0 = case.g, case.true_w, case.mode, case.eps0
    u = g.unit_ne
    normal = np.stack([-u[:, 1], u[:, 0]], axis=1)

    def est(step: int, t_s: float) -> EdgeWind:
        if case.est_w is not None:  # boundary modes: one fixed estimate, the truth on its boundary
            w = EdgeWind(case.est_w.copy(), eps0.copy(), np.full(eps0.size, 2.0), case.est_w.copy())
            if case.eps_shared > 0:
                w = _with_shared(w, case.eps_shared)
            return w
        r = np.random.default_rng([int(rng.integers(2**31)), step])
        eps = eps0 * (r.uniform(0.3, 1.0, eps0.size) if "jitter" in mode else 1.0)
        if mode == "stale_big_eps":
            eps = eps0 * 2.0
        if mode.startswith("optimistic"):
            # push the estimate toward tailwind and away from the crosswind the truth has
            w_perp = np.sum(true_w * normal, axis=1)
            d = u - 0.5 * np.sign(w_perp)[:, None] * normal
            d /= np.linalg.norm(d, axis=1, keepdims=True)
        else:
            ang = r.uniform(0, 2 * np.pi, eps0.size)
            d = np.stack([np.cos(ang), np.sin(ang)], axis=1)
        frac = r.uniform(0.0, 1.0, eps0.size) if mode in ("random", "jitter") else np.full(eps0.size, 0.999)
        mean = true_w + d * (frac * eps)[:, None]
        return EdgeWind(mean, eps, np.full(eps0.size, 2.0), mean)

    return est


def _with_shared(w: EdgeWind, eps_shared: float) -> EdgeWind:
    """The structured claim where the EdgeWind supports it (``eps_shared_m_s``); else the per-edge total."""
    if "eps_shared_m_s" in {f.name for f in dataclasses.fields(EdgeWind)}:
        return dataclasses.replace(w, eps_shared_m_s=float(eps_shared))
    return w


def certified_need_wh(case: Case, params: ModelParams) -> float:
    """The launch-time certified need of the sortie: robust route to the customer on the planner's
    cost-to-go, the drop, the customer's robust return, and the margin terms that do not depend on wind."""
    g = case.g
    ctx = StepContext(g, params, 0.0, estimator(case, np.random.default_rng(case.seed))(0, 0.0), case.win,
                      backend="reference")
    st = ctx.state(params.uav.payload_kg)
    _, hop = ctx.cost_to_go("ewr_cost", st.cost, case.customer, params.uav.payload_kg)
    path = follow(hop, case.launch, g.n_nodes)
    if path[-1] != case.customer:
        return math.inf
    route = sum(float(st.robust_energy_wh[g.edge_id(a, b)]) for a, b in zip(path[:-1], path[1:]))
    obs = UavObservation(0, 0.0, case.customer, None, "return_unloaded", 0.0, params.uav.battery_capacity_wh,
                         params.margin.soc_error_frac * params.uav.battery_capacity_wh)
    e_ret, _ = ctx.robust_return(obs, case.customer, 0.0)
    m = params.margin
    drop = ctx.drop_wh(params.uav.payload_kg, case.customer)
    fixed = params.floor_wh + m.alpha_b * m.soc_error_frac * 100.0 + m.alpha_p_wh * m.rho_outbound_loaded
    return route + drop + e_ret + fixed


def fly(case: Case, params: ModelParams, planner, backend: str = "kernel"):
    est = estimator(case, np.random.default_rng(case.seed))
    # the SOC reading errs by up to dE_soc; in tight cases it reads high by all of it (optimistic)
    frac = 1.0 if case.tight else float(np.random.default_rng(case.seed + 7).uniform(-1, 1))
    soc_bias = frac * params.margin.soc_error_frac * params.uav.battery_capacity_wh
    return fly_sortie(case.g, params, planner, uav_id=0, customer=case.customer, launch_node=case.launch, t0_s=0.0,
                      energy_wh=params.uav.battery_capacity_wh, windows=case.win, true_wind_ne_m_s=case.true_w,
                      estimate=est, soc_bias_wh=soc_bias, backend=backend,
                      reading_resolution_wh=params.margin.reading_resolution_frac * params.uav.battery_capacity_wh
                      if case.tight else 0.0)


def case_params(case: Case, lookahead: bool = True) -> ModelParams:
    margin = MarginParams(alpha_w=0.0, alpha_p_wh=0.0) if case.bare else MarginParams()
    return ModelParams(uav=UavParams(battery_capacity_wh=case.battery), planner=PlannerParams(lookahead=lookahead),
                       margin=margin)


def violation(r, params: ModelParams) -> str | None:
    """Why a sortie breaks the promise (stranded, or landed with less than E_res), or None."""
    if r.outcome is Outcome.RETURN_FAILURE:
        return f"stranded (left {r.energy_left_wh:.2f} Wh)"
    if r.outcome is Outcome.IN_PROGRESS:
        return "still in the air after max_steps"
    if r.energy_left_wh < params.uav.reserve_wh - 1e-9:
        return f"landed with {r.energy_left_wh:.2f} Wh < E_res {params.uav.reserve_wh} Wh"
    return None


def run_cases(n: int, start: int = 0):
    counts = {name: {o: 0 for o in Outcome} for name in ("EWR", "EWR-fleet", "Online-Replan")}
    low = {"EWR": math.inf, "Online-Replan-below-reserve": 0}
    for seed in range(start, start + n):
        case = make_case(seed)
        params = case_params(case)
        # EWR-fleet: the same method through the fused fleet step (agent.core.planners.fleet.FleetEWR)
        for name, planner in (("EWR", EWRPlanner()), ("EWR-fleet", FleetEWR(case.g, params, max_uavs=1)),
                              ("Online-Replan", OnlineReplanPlanner())):
            r = fly(case, params, planner)
            counts[name][r.outcome] += 1
            if name.startswith("EWR"):
                why = violation(r, params)
                assert why is None, f"seed {seed} mode {case.mode}: EWR {why}; path {r.path}; reasons {r.reasons}"
                if r.path != [case.launch]:
                    low["EWR"] = min(low["EWR"], r.energy_left_wh - params.uav.reserve_wh)
            elif r.outcome is not Outcome.RETURN_FAILURE and r.energy_left_wh < params.uav.reserve_wh:
                low["Online-Replan-below-reserve"] += 1
    return counts, low


def _assert_meaningful(counts, low, n: int, closest_wh: float):
    """No stranding, the fused fleet step flies the same sorties, and the scenarios are hard enough to matter:
    EWR delivers in many, a margin-free planner fails in some, EWR's closest landing is close to E_res."""
    ewr, base = counts["EWR"], counts["Online-Replan"]
    print("EWR", {k.value: v for k, v in ewr.items()}, "Online-Replan", {k.value: v for k, v in base.items()},
          "closest EWR landing above E_res (Wh)", low["EWR"],
          "Online-Replan landings below E_res", low["Online-Replan-below-reserve"])
    assert ewr[Outcome.RETURN_FAILURE] == 0
    assert counts["EWR-fleet"] == ewr
    # thresholds per 2000 scenarios: > 250 deliveries, > 20 Online-Replan strandings (seen at 500: 162, 33)
    assert ewr[Outcome.SUCCESS] > 250 * n // 2000
    assert base[Outcome.RETURN_FAILURE] > 20 * n // 2000
    assert low["EWR"] < closest_wh


def test_ewr_lands_with_the_reserve_in_500_scenarios():
    # default size (2000 before: ~4 min of a 2-core machine); the closest landing over seeds 0-499 is 2.08 Wh
    # above E_res, under 1 Wh over 2000: the soak run keeps that tighter check
    counts, low = run_cases(500)
    _assert_meaningful(counts, low, 500, closest_wh=2.5)


@pytest.mark.soak
def test_ewr_lands_with_the_reserve_in_2000_scenarios_soak():
    counts, low = run_cases(2000)
    _assert_meaningful(counts, low, 2000, closest_wh=1.0)


@pytest.mark.soak
def test_ewr_lands_with_the_reserve_soak():
    counts, _ = run_cases(20000, start=100_000)
    assert counts["EWR"][Outcome.RETURN_FAILURE] == 0
    assert counts["EWR-fleet"][Outcome.RETURN_FAILURE] == 0


# ------------------------------------------------------------------ weakened bounds must fail

def _weaken_no_dew_next_edge(mp):
    """dE_W of the candidate edge dropped from the decision rule (E_ret keeps its robust weights)."""
    orig = StepContext.margin_terms

    def margin_terms(self, obs, edges):
        m, depot = orig(self, obs, edges)
        de = self.state(obs.payload_kg).de_w_wh[np.atleast_1d(np.asarray(edges, dtype=np.int64))]
        return np.where(np.isfinite(de) & np.isfinite(m), m + np.where(np.isfinite(de), de, 0.0), m), depot

    mp.setattr(StepContext, "margin_terms", margin_terms)


def _weaken_gradient_at_estimate(mp):
    """dE_W = |dE/dW (W_hat)| eps_W: the slope at the estimate instead of the worst case over the set."""
    orig = StepContext.state

    def state(self, payload_kg):
        st = orig(self, payload_kg)
        if not getattr(st, "_weakened", False):
            de = st.sigma_e_wh / self.params.planner.sigma_per_eps
            de = np.where(self.wind.eps_m_s == 0.0, 0.0, de)
            st.de_w_wh = np.where(np.isfinite(st.de_w_wh), de, st.de_w_wh)
            st.robust_energy_wh = st.energy_wh + st.de_w_wh
            st._weakened = True
        return st

    mp.setattr(StepContext, "state", state)


def _weaken_return_priced_unloaded(mp):
    """Every E_ret priced at payload 0, also while the parcel is still aboard (an abort's return)."""
    orig = StepContext.return_payload_kg
    mp.setattr(StepContext, "return_payload_kg", lambda self, payload_kg, at_customer=False: 0.0)
    assert orig is not None


def _weaken_hover_unchecked(mp):
    """The hover wait at a truck stop neither priced in E_ret nor checked on arrival."""
    orig = StepContext._target_offsets

    def offsets(self, payload_kg, depot_only):
        off = orig(self, payload_kg, depot_only)
        return np.where(np.isfinite(off), 0.0, off)

    mp.setattr(StepContext, "_target_offsets", offsets)
    mp.setattr(EWRPlanner, "_divert", staticmethod(lambda ctx, hover_wh, budget_wh: False))


def _tight(c: Case) -> bool:
    return c.tight and math.isfinite(c.need_wh)


def _boundary(c: Case) -> bool:
    return _tight(c) and c.mode.startswith("boundary")


WEAKENINGS = {
    # name: (monkeypatch, lookahead, case filter, backend the patch reaches, battery / certified need)
    "no_dew_next_edge": (_weaken_no_dew_next_edge, False, _boundary, "reference", (0.8, 1.02)),
    # the first-order slope misses only the curvature of E over the disk: batteries just below the need
    "gradient_at_estimate": (_weaken_gradient_at_estimate, False, _boundary, "kernel", (0.88, 1.0)),
    "return_priced_unloaded": (_weaken_return_priced_unloaded, False, _tight, "reference", (0.8, 1.02)),
    "hover_unchecked": (_weaken_hover_unchecked, True, lambda c: c.seed % 2 == 1 and _tight(c), "kernel",
                        (0.8, 1.02)),
}


def _regression(name: str, monkeypatch, n_cases: int = 60):
    """The same tight cases flown by the planner as shipped (control) and with the bound weakened; the
    batteries are just below or at the shipped certificate's launch need, so a weaker bound flies where the
    shipped one refuses or runs at its margin."""
    patch, lookahead, keep, backend, (lo, hi) = WEAKENINGS[name]
    cases = []
    seed = 50_000
    while len(cases) < n_cases:
        c = make_case(seed)
        if keep(c):
            c.battery = float(np.clip(c.need_wh * np.random.default_rng(seed + 3).uniform(lo, hi), 12.0, 100.0))
            cases.append(c)
        seed += 1
    control = [violation(fly(c, p := case_params(c, lookahead), EWRPlanner(), backend=backend), p) for c in cases]
    with monkeypatch.context() as mp:
        patch(mp)
        weak = [violation(fly(c, p := case_params(c, lookahead), EWRPlanner(), backend=backend), p) for c in cases]
    bad_control = [(c.seed, w) for c, w in zip(cases, control) if w]
    bad_weak = [(c.seed, w) for c, w in zip(cases, weak) if w]
    print(name, "control violations", len(bad_control), "weakened violations", len(bad_weak), bad_weak[:3])
    return bad_control, bad_weak


@pytest.mark.parametrize("name", list(WEAKENINGS))
def test_the_property_fails_when_the_bound_is_weakened(name, monkeypatch):
    bad_control, bad_weak = _regression(name, monkeypatch)
    assert bad_control == [], f"{name}: the unweakened planner already breaks the property: {bad_control[:3]}"
    assert len(bad_weak) >= 2, f"{name}: weakening the bound went unnoticed ({bad_weak})"
