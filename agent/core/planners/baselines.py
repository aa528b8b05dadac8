"""The paper's six baselines (section "Baseline Methods"): a fixed reserve E_res, no uncertainty terms.

Baselines use a fixed reserve E_res and no uncertainty terms, each with its own energy model:
SP-NoWind (Dijkstra on length, fixed at leg start, check with wind-free unloaded energy), Energy-SP
(wind-free, payload-dependent energy, fixed), Initial-Wind-SP (wind estimate at mission start,
weights then fixed), Online-Replan (Dijkstra on the latest estimate every step), D* Lite (same
weights, incremental repair of one search tree), Greedy-Energy (the locally cheapest feasible
out-edge that makes progress toward the goal).

What operators fly (the operators' frontier, ``ewr campaign --only frontier``) are the same baselines
with an operator's rule on top, named ``"<baseline> R<p>"`` and ``"<baseline> W<f>"`` (:func:`make_variant`):
- ``R<p>``: a fixed reserve of p % of the pack, ``E_res = p / 100 * E_max``, in place of the model's E_res
  in the reserve check (``"Online-Replan R30"``);
- ``W<f>``: a go/no-go launch wind limit: at the launch decision of a sortie (its first decision, loaded
  and outbound) the UAV stays on the truck when the estimated mean wind at the launch node (the vector
  mean of its out-edges' wind estimates) exceeds f V_A (``"SP-NoWind W0.4"``).
Without a rule (the six names alone) every baseline behaves exactly as before.
"""


from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from agent.core.graph import EdgeState, EdgeWind, follow, nominal_edge_energy_wh, update_edges
from agent.core.step import Decision, StepContext, UavObservation


from agent.core.planners.base import _at_target

if TYPE_CHECKING:
    from agent.core.planners.dstar_lite import DStarLite


# ========================================================================================= baselines

class _FixedReserveBaseline:
    """Shared machinery: own energy model, fixed reserve check E_rem - E(e) - E_ret(u) - E_res >= 0."""

    name = "baseline"
    static = True          # plan fixed at leg start

    reserve_frac: float | None = None        # operator's rule R<p>: E_res = reserve_frac * E_max
    launch_wind_frac: float | None = None    # operator's rule W<f>: no launch when |W_hat| > f * V_A

    def __init__(self) -> None:
        self._plans: dict[int, list[int]] = {}
        self._returning: dict[int, bool] = {}
        self._fresh: dict[int, bool] = {}     # a leg started and no decision yet (the launch, if outbound)

    def start_leg(self, uav_id: int) -> None:
        self._plans.pop(uav_id, None)
        self._returning.pop(uav_id, None)
        self._fresh[uav_id] = True

    def _reserve_wh(self, ctx: StepContext) -> float:
        u = ctx.params.uav
        return u.reserve_wh if self.reserve_frac is None else self.reserve_frac * u.battery_capacity_wh

    def _launch_refused(self, ctx: StepContext, obs: UavObservation) -> bool:
        """The W<f> rule at a launch decision: the mean wind estimate at the launch node above f V_A."""
        if not self._fresh.pop(obs.uav_id, False) or self.launch_wind_frac is None:
            return False
        if obs.goal is None or obs.phase != "outbound_loaded":
            return False
        g = ctx.graph
        out = g.out_edges(obs.node)
        if out.size == 0:
            return False
        w = np.mean(ctx.wind.mean_ne_m_s[out], axis=0)
        return float(np.hypot(w[0], w[1])) > self.launch_wind_frac * ctx.params.uav.airspeed_m_s

    # subclasses: (path-selection weights, energy weights for the check, durations)
    def weights(self, ctx: StepContext, obs: UavObservation) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        raise NotImplementedError

    def _key(self) -> str:
        return self.name

    def _check(self, ctx: StepContext, obs: UavObservation, e: int, energy: np.ndarray, dur: np.ndarray) -> bool:
        if not math.isfinite(energy[e]):
            return False
        u = int(ctx.graph.dst[e])
        e_ret, _ = ctx.return_energy(self._key() + "_E", energy, dur, obs.payload_kg, u, ctx.t_s + float(dur[e]))
        return obs.energy_rem_wh - energy[e] - e_ret - self._reserve_wh(ctx) >= 0.0

    def _plan_path(self, ctx: StepContext, obs: UavObservation, plan_w: np.ndarray, goal: int) -> list[int]:
        dist, hop = ctx.cost_to_go(self._key() + "_P", plan_w, goal, obs.payload_kg)
        if not math.isfinite(dist[obs.node]):
            return [obs.node]
        return follow(hop, obs.node, ctx.graph.n_nodes)

    def _next_on_plan(self, ctx: StepContext, obs: UavObservation, plan_w: np.ndarray, goal: int) -> list[int]:
        plan = self._plans.get(obs.uav_id)
        if not self.static or plan is None or obs.node not in plan or plan[-1] != goal:
            plan = self._plan_path(ctx, obs, plan_w, goal)
            self._plans[obs.uav_id] = plan
        return plan[plan.index(obs.node):]

    def decide(self, ctx: StepContext, obs: UavObservation) -> Decision:
        g = ctx.graph
        if self._launch_refused(ctx, obs):
            self._returning[obs.uav_id] = True
            v = obs.node
            return Decision(edge=None, returning=True, target=v if _at_target(ctx, v) else None, path=(v,),
                            reason=f"launch wind limit: mean wind above {self.launch_wind_frac:g} V_A")
        self._fresh.pop(obs.uav_id, None)
        plan_w, energy, dur = self.weights(ctx, obs)
        if obs.goal is not None and not self._returning.get(obs.uav_id):
            path = self._forward_path(ctx, obs, plan_w, energy, dur)
            if len(path) >= 2:
                e = g.edge_id(path[0], path[1])
                if self._check(ctx, obs, e, energy, dur):
                    return Decision(edge=e, returning=False, target=None, path=tuple(path), reason="planned")
                reason = "fixed-reserve check failed"
            else:
                reason = "no path to customer"
            self._returning[obs.uav_id] = True
            self._plans.pop(obs.uav_id, None)
        else:
            reason = "returning"
        return self._return(ctx, obs, energy, dur, reason)

    def _forward_path(self, ctx: StepContext, obs: UavObservation, plan_w: np.ndarray, energy: np.ndarray,
                      dur: np.ndarray) -> list[int]:
        assert obs.goal is not None  # decide() plans forward only while outbound
        return self._next_on_plan(ctx, obs, plan_w, obs.goal)

    def _return(self, ctx: StepContext, obs: UavObservation, energy: np.ndarray, dur: np.ndarray, reason: str
                ) -> Decision:
        g = ctx.graph
        v = obs.node
        plan = self._plans.get(obs.uav_id)
        if self.static and plan is not None and v in plan and _at_target(ctx, plan[-1]):
            path = plan[plan.index(v):]
        else:
            _, path = ctx.return_energy(self._key() + "_E", energy, dur, obs.payload_kg, v, ctx.t_s)
            self._plans[obs.uav_id] = path
        if len(path) < 2:
            if _at_target(ctx, v):
                return Decision(edge=None, returning=True, target=v, path=(v,), reason="at return target")
            return Decision(edge=None, returning=True, target=None, path=(v,), reason=f"{reason}; no return path")
        return Decision(edge=g.edge_id(path[0], path[1]), returning=True, target=int(path[-1]), path=tuple(path),
                        reason=reason)


def _nominal(ctx: StepContext, payload_kg: float, cache: dict) -> tuple[np.ndarray, np.ndarray]:
    key = (id(ctx.graph), round(payload_kg, 6))
    r = cache.get(key)
    if r is None:
        e = nominal_edge_energy_wh(ctx.graph, ctx.params, payload_kg)
        r = (e, ctx.graph.length_m / ctx.params.uav.airspeed_m_s)
        cache[key] = r
    return r


class SPNoWindPlanner(_FixedReserveBaseline):
    """SP-NoWind: Dijkstra on geometric length, no wind; checks with wind-free unloaded energy l/V_A P_0."""

    name = "SP-NoWind"

    def __init__(self) -> None:
        super().__init__()
        self._cache: dict = {}

    def weights(self, ctx: StepContext, obs: UavObservation) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        e, dur = _nominal(ctx, 0.0, self._cache)
        return ctx.graph.length_m, e, dur


class EnergySPPlanner(_FixedReserveBaseline):
    """Energy-SP: distance-dependent, payload-aware energy l/V_A (P_0 + P_load); no wind."""

    name = "Energy-SP"

    def __init__(self) -> None:
        super().__init__()
        self._cache: dict = {}

    def weights(self, ctx: StepContext, obs: UavObservation) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        e, dur = _nominal(ctx, obs.payload_kg, self._cache)
        return e, e, dur


class InitialWindSPPlanner(_FixedReserveBaseline):
    """Initial-Wind-SP: wind-aware energy from the estimate at mission start, then fixed."""

    name = "Initial-Wind-SP"

    def __init__(self) -> None:
        super().__init__()
        self._wind0: dict[int, EdgeWind] = {}
        self._states: dict[tuple[int, float], EdgeState] = {}

    def reset(self, uav_id: int) -> None:
        self._wind0.pop(uav_id, None)
        for k in [k for k in self._states if k[0] == uav_id]:
            del self._states[k]

    def weights(self, ctx: StepContext, obs: UavObservation) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if obs.uav_id not in self._wind0:
            self._wind0[obs.uav_id] = ctx.wind
        key = (obs.uav_id, round(obs.payload_kg, 6))
        st = self._states.get(key)
        if st is None:
            st = update_edges(ctx.graph, self._wind0[obs.uav_id], ctx.params, obs.payload_kg, validate=False)
            self._states[key] = st
        return st.energy_wh, st.energy_wh, st.duration_s

    def _key(self) -> str:
        return f"{self.name}@{id(self)}"


class OnlineReplanPlanner(_FixedReserveBaseline):
    """Online-Replan: Dijkstra on the latest wind estimate at every step; fixed reserve, no margins."""

    name = "Online-Replan"
    static = False

    def weights(self, ctx: StepContext, obs: UavObservation) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        st = ctx.state(obs.payload_kg)
        return st.energy_wh, st.energy_wh, st.duration_s

    def _key(self) -> str:
        return "online"


class DStarLitePlanner(OnlineReplanPlanner):
    """D* Lite: Online-Replan's weights, one search tree per leg repaired incrementally as costs change."""

    name = "D* Lite"
    static = False

    def __init__(self) -> None:
        super().__init__()
        self._trees: dict[int, tuple[int | None, DStarLite]] = {}
        self.expansions_total = 0

    def start_leg(self, uav_id: int) -> None:
        super().start_leg(uav_id)
        self._trees.pop(uav_id, None)

    def _forward_path(self, ctx: StepContext, obs: UavObservation, plan_w: np.ndarray, energy: np.ndarray,
                      dur: np.ndarray) -> list[int]:
        from agent.core.planners.dstar_lite import DStarLite

        g = ctx.graph
        assert obs.goal is not None  # decide() plans forward only while outbound
        tree = self._trees.get(obs.uav_id)
        if tree is None or tree[0] != obs.goal:
            ds = DStarLite(g.n_nodes, g.src, g.dst, plan_w.copy(), obs.node, obs.goal)
            self._trees[obs.uav_id] = (obs.goal, ds)
        else:
            ds = tree[1]
            ds.update_costs(plan_w)
            ds.move_start(obs.node)
        ds.compute()
        self.expansions_total += ds.expansions_last
        return ds.path() or [obs.node]


class GreedyEnergyPlanner(OnlineReplanPlanner):
    """Greedy-Energy: the locally feasible out-edge with minimum predicted energy that makes progress."""

    name = "Greedy-Energy"

    def _forward_path(self, ctx: StepContext, obs: UavObservation, plan_w: np.ndarray, energy: np.ndarray,
                      dur: np.ndarray) -> list[int]:
        g = ctx.graph
        v, goal = obs.node, obs.goal
        out = g.out_edges(v)
        if out.size == 0:
            return [v]
        d_now = np.hypot(*(g.ne_m[goal] - g.ne_m[v]))
        d_next = np.hypot(*(g.ne_m[goal][None, :] - g.ne_m[g.dst[out]]).T)
        ok = (d_next < d_now) & np.isfinite(energy[out])
        ok &= np.array([self._check(ctx, obs, int(e), energy, dur) for e in out])
        if not ok.any():
            return [v]
        e = int(out[np.argmin(np.where(ok, energy[out], math.inf))])
        return [v, int(g.dst[e])]


BASELINES = {c.name: c for c in (SPNoWindPlanner, EnergySPPlanner, InitialWindSPPlanner, OnlineReplanPlanner,
                                 DStarLitePlanner, GreedyEnergyPlanner)}


def variant_name(base: str, reserve_pct: float | None = None, launch_wind_frac: float | None = None) -> str:
    """The name of a baseline with an operator's rule (module docstring)."""
    if (reserve_pct is None) == (launch_wind_frac is None):
        raise ValueError("a variant has exactly one rule: reserve_pct or launch_wind_frac")
    return f"{base} R{reserve_pct:g}" if reserve_pct is not None else f"{base} W{launch_wind_frac:g}"


def parse_variant(name: str) -> tuple[str, float | None, float | None] | None:
    """``(baseline, reserve fraction, launch wind fraction)`` of a variant name, or None if it is not one."""
    base, _, rule = name.rpartition(" ")
    if base not in BASELINES or len(rule) < 2 or rule[0] not in "RW":
        return None
    try:
        x = float(rule[1:])
    except ValueError:
        return None
    if rule[0] == "R" and 0.0 <= x < 100.0:
        return base, x / 100.0, None
    if rule[0] == "W" and 0.0 < x <= 2.0:
        return base, None, x
    return None


def make_variant(name: str) -> _FixedReserveBaseline | None:
    """A baseline planner with an operator's rule from its name (``"Online-Replan R30"``), or None."""
    v = parse_variant(name)
    if v is None:
        return None
    base, r, w = v
    p = BASELINES[base]()
    p.reserve_frac, p.launch_wind_frac = r, w      # weights unchanged: the per-step caches stay valid
    return p

