"""The decision pipeline: a telemetry-derived wind estimate -> per-edge wind -> the step context a planner decides on.

One pure path for every caller: the agent (agent.runtime.sortie_host), the campaign
(sim_bridge.experiments.fast_mission), ``ewr replay``, ``ewr bench coverage`` and the warm start all call
:func:`decision_inputs` and :func:`step_context`; what the campaign measures is what the agent flies.
Configuration arrives as data (:class:`WindMapParams` = configs/agent.toml [wind_map],
:class:`~agent.core.estimation.params.FleetWindParams` = configs/estimator.toml [fleet_wind]); the core never
reads a file.

Per-edge wind (paper eq. wind_estimation_error: W(t, e) = W_hat_t(e) + dW, |dW| <= eps_W(t, e)):

- a single UAV: its own estimate everywhere, eps_W and tau_e growing with each edge's distance from the UAV
  (:func:`agent.core.planners.fleet.local_edge_wind` with the structure function of [wind_map]);
- a fleet: the fleet wind map (:class:`~agent.core.estimation.fleet_wind.FleetWindMap`) fused from every
  source's observations. The map is the caller's state between decisions and is updated incrementally
  (:func:`merge_observations` adds what is newer than it holds), not rebuilt.

W_hat_t-(e) of the paper's beta_g term (eq. wind_uncertainty_penalty) is ``prev_mean``: the previous accepted
decision's per-edge mean (an (E, 2) array) or the previous estimate (a 2-vector); None: no previous one.
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING, Any, Iterable, Mapping, Sequence

import numpy as np
import numpy.typing as npt

from agent.core._validate import check, check_finite_range
from agent.core.errors import InputError
from agent.core.graph import CompiledGraph, EdgeWind
from agent.core.params import ModelParams
from agent.core.wind import StructureFunction

if TYPE_CHECKING:
    from agent.core.estimation.fleet_wind import FleetWindMap
    from agent.core.estimation.params import FleetWindParams
    from agent.core.step import ReturnWindows, StepContext

_SF = StructureFunction()   # the structure keys' one definition (meaning, unit, calibrated default)


@dataclasses.dataclass(frozen=True)
class WindMapParams:
    """configs/agent.toml [wind_map]: how the UAV's own estimate is extended to every edge.

    ``radius = "structure"`` (the default): the estimator's eps_W and the wind variability the UAV measured
    (the estimate record's ``variability_m_s``) are one error shared by every edge, and each edge adds the calibrated structure function of its distance plus an
    age term (:class:`agent.core.wind.StructureFunction`, where each structure key's meaning and unit are
    defined). ``"linear"``: eps_W + eps_per_km_m_s per km (the earlier rule; it under-covers near edges).
    ``age_q_m2_s3`` and ``arrival_speed_m_s`` are also the fleet wind map's arrival age term (the same
    physical quantity: the mean wind at a point random-walks until the deciding UAV gets there);
    :func:`decision_inputs` hands them to the map, so they are set here only."""

    radius: str = "structure"           # "structure" | "linear"
    eps_per_km_m_s: float = 0.6         # linear radius only: eps_W growth per km of edge distance from the UAV, m/s per km
    tau_per_km_s: float = 30.0          # staleness tau_e growth per km of edge distance, s per km
    unconverged_eps_m_s: float = 6.0    # eps_W floor while the estimator has not converged, m/s
    near_m_s_per_km: float = _SF.near_m_s_per_km    # StructureFunction.near_m_s_per_km
    near_km: float = _SF.near_km                    # StructureFunction.near_km
    exponent: float = _SF.exponent                  # StructureFunction.exponent
    speed_frac: float = _SF.speed_frac              # StructureFunction.speed_frac
    speed_km: float = _SF.speed_km                  # StructureFunction.speed_km
    turbulence_length_m: float = _SF.turbulence_length_m  # StructureFunction.turbulence_length_m
    age_q_m2_s3: float = _SF.age_q_m2_s3            # StructureFunction.age_q_m2_s3
    arrival_speed_m_s: float = _SF.arrival_speed_m_s  # StructureFunction.arrival_speed_m_s

    def __post_init__(self) -> None:
        check(self.radius in ("structure", "linear"), "radius", f"{self.radius!r} must be 'structure' or 'linear'")
        check_finite_range("eps_per_km_m_s", self.eps_per_km_m_s, 0.0, 50.0)
        check_finite_range("tau_per_km_s", self.tau_per_km_s, 0.0, 3600.0)
        check_finite_range("unconverged_eps_m_s", self.unconverged_eps_m_s, 0.0, 50.0)
        self._structure(0.95)    # validates the structure keys (each names itself)

    def decision_eps_m_s(self, est: Mapping[str, Any]) -> float:
        """eps_W a decision uses at the UAV: the estimator's error in the estimate the decision uses (the
        window mean's ``mean_eps_m_s`` with the window mean, :func:`decision_mean`; else ``eps_m_s``),
        floored while it has not converged."""
        me = est.get("mean_eps_m_s")
        eps = float(me) if me is not None and math.isfinite(float(me)) and window_mean_measured(est) else est["eps_m_s"]
        return eps if est["converged"] else max(est["eps_m_s"], self.unconverged_eps_m_s)

    def _structure(self, confidence: float) -> StructureFunction:
        return StructureFunction(near_m_s_per_km=self.near_m_s_per_km, near_km=self.near_km, exponent=self.exponent,
                                 speed_frac=self.speed_frac, speed_km=self.speed_km,
                                 turbulence_length_m=self.turbulence_length_m, age_q_m2_s3=self.age_q_m2_s3,
                                 arrival_speed_m_s=self.arrival_speed_m_s, confidence=confidence)

    def structure_function(self, confidence: float) -> StructureFunction | None:
        """The :class:`agent.core.wind.StructureFunction` at the planner's ``confidence``, or None (linear)."""
        return self._structure(confidence) if self.radius == "structure" else None


ESTIMATE_KEYS = ("t_s", "north_m_s", "east_m_s", "eps_m_s", "tau_s", "converged", "variability_m_s",
                 "mean_north_m_s", "mean_east_m_s", "mean_variability_m_s", "mean_eps_m_s", "mean_offset_m")


def estimate_record(est: Any, t_s: float) -> dict:
    """The plain record of a :class:`~agent.core.estimation.estimator.WindEstimate` that a decision reads (and
    the flight log keeps, so ``ewr replay`` decides on the same numbers): :data:`ESTIMATE_KEYS` (the window
    mean's ``mean_*`` are None when the estimator has none)."""
    return {"t_s": float(t_s), "north_m_s": est.north_m_s, "east_m_s": est.east_m_s, "eps_m_s": est.eps_m_s,
            "tau_s": est.tau_s, "converged": bool(est.converged), "variability_m_s": est.variability_m_s,
            **{k: _finite_or_none(getattr(est, k, math.nan))
               for k in ("mean_north_m_s", "mean_east_m_s", "mean_variability_m_s", "mean_eps_m_s", "mean_offset_m")}}


def _finite_or_none(x: float) -> float | None:
    """The record's optional numbers: None when absent (NaN: the flight log writes no NaN)."""
    return float(x) if math.isfinite(x) else None


def fleet_map(fleet_params: FleetWindParams | None, confidence: float, wind_map: WindMapParams | None = None
              ) -> FleetWindMap:
    """An empty :class:`~agent.core.estimation.fleet_wind.FleetWindMap` for the decision pipeline: the
    [fleet_wind] params with the arrival age term of ``wind_map`` (its one definition; None: as given)."""
    from agent.core.estimation.fleet_wind import FleetWindMap

    if fleet_params is None:
        raise InputError("decision_inputs: a fleet decision needs fleet_params (configs/estimator.toml [fleet_wind], "
                         "loaded by the caller: the core reads no file)")
    if wind_map is not None:
        fleet_params = dataclasses.replace(fleet_params, arrival_age_q_m2_s3=wind_map.age_q_m2_s3,
                                           arrival_speed_m_s=wind_map.arrival_speed_m_s)
    return FleetWindMap(fleet_params, confidence=confidence)


def merge_observations(fmap: FleetWindMap, fleet_obs: Iterable[Any]) -> int:
    """Add to ``fmap`` every observation (a WindObservation or its dict) newer than what it holds from that
    source, in order (the incremental update of the map between decisions); returns how many were added."""
    from agent.core.estimation.fleet_wind import WindObservation

    n = 0
    for o in fleet_obs:
        ob = o if isinstance(o, WindObservation) else WindObservation(**o)
        last = fmap.latest_t_s(ob.source)
        if ob.t_s > last and fmap.add(ob):
            n += 1
    return n


def decision_inputs(graph: CompiledGraph, params: ModelParams, est: Mapping[str, Any],
                    uav_ne: Sequence[float] | np.ndarray, wind_map: WindMapParams, prev_mean: npt.ArrayLike | None,
                    fleet_obs: Iterable[Any] | None = None,
                    fleet_params: FleetWindParams | None = None, fmap: FleetWindMap | None = None) -> EdgeWind:
    """The per-edge wind of one decision (pure given its inputs; ``fmap``, when given, is updated in place).

    ``est``: the estimate's record (t_s, north_m_s, east_m_s, eps_m_s, tau_s, converged); ``uav_ne`` the
    deciding UAV's position (m); ``wind_map`` a :class:`WindMapParams`. With ``fleet_obs`` (observations as
    dicts, own estimate included) or ``fmap`` (the caller's persistent map, updated with ``fleet_obs``), the
    fleet wind map gives every edge its wind, each edge's radius grown by the time the UAV needs to get there;
    otherwise the UAV's own estimate is extended with distance. ``prev_mean``: see the module docstring."""
    from agent.core.planners.fleet import local_edge_wind

    if fleet_obs is not None or fmap is not None:
        if fmap is None:
            fmap = fleet_map(fleet_params, params.planner.confidence, wind_map)
        if fleet_obs is not None:
            merge_observations(fmap, fleet_obs)
        w = _with_edge_turbulence(fmap.edge_wind(graph, est["t_s"], from_ne_m=uav_ne), graph, est, wind_map,
                                  params.planner.confidence)
        prev = _per_edge(prev_mean, graph.n_edges)
        return w if prev is None else dataclasses.replace(w, prev_mean_ne_m_s=prev)
    eps = wind_map.decision_eps_m_s(est)
    mean, var = decision_mean(est)
    return local_edge_wind(graph, mean, eps, est["tau_s"], uav_ne,
                           prev_mean, wind_map.eps_per_km_m_s, wind_map.tau_per_km_s,
                           structure=wind_map.structure_function(params.planner.confidence),
                           track_km=decision_track_km(est), spread_m_s=_spread_m_s(est),
                           variability_m_s=var)


def _with_edge_turbulence(w: EdgeWind, graph: CompiledGraph, est: Mapping[str, Any], wind_map: WindMapParams | None,
                          confidence: float) -> EdgeWind:
    """The fleet map's per-edge wind with the turbulence the deciding UAV will feel over each edge (from the
    spread it measured, :meth:`agent.core.wind.StructureFunction.edge_turbulence_m_s`) added to each edge's
    disk in quadrature, as the single-UAV map does; unchanged without a spread or a structure wind map."""
    sf = wind_map.structure_function(confidence) if wind_map is not None else None
    spread = _spread_m_s(est)
    if sf is None or not spread > 0.0:
        return w
    span = graph.ne_m[graph.dst] - graph.ne_m[graph.src]
    turb = sf.edge_turbulence_m_s(spread, np.hypot(span[:, 0], span[:, 1]))
    return dataclasses.replace(w, eps_m_s=np.sqrt(np.square(w.eps_m_s) + np.square(turb)))


def _spread_m_s(est: Mapping[str, Any]) -> float:
    """The spread of the UAV's own estimates the record carries (``variability_m_s``), NaN without it."""
    v = est.get("variability_m_s")
    return float(v) if v is not None and math.isfinite(float(v)) else math.nan


def decision_track_km(est: Mapping[str, Any]) -> float:
    """How far from the UAV the mean a decision uses was measured (the estimator's ``mean_offset_m``, km):
    0 for the latest estimate or a record without it."""
    off = est.get("mean_offset_m")
    return float(off) / 1000.0 if off is not None and math.isfinite(float(off)) and window_mean_measured(est) else 0.0


def window_mean_measured(est: Mapping[str, Any]) -> bool:
    """The record carries the estimator's window mean (:func:`decision_mean` uses it): the UAV has measured
    its own variability at this height. Without it the decision counts eps_W a second time in its place."""
    vals = [est.get(k) for k in ("mean_north_m_s", "mean_east_m_s", "mean_variability_m_s")]
    return all(x is not None and math.isfinite(float(x)) for x in vals)


def decision_mean(est: Mapping[str, Any]) -> tuple[tuple[float, float], float]:
    """The mean wind a decision uses and its variability radius: the estimator's window mean of its own
    estimates with the turbulence left in it (``mean_*``), when the record has them; else the latest
    estimate with the measured spread (NaN: none, eps_W stands in)."""
    mn, me, mv = (est.get(k) for k in ("mean_north_m_s", "mean_east_m_s", "mean_variability_m_s"))
    if mn is not None and me is not None and mv is not None and all(math.isfinite(float(x)) for x in (mn, me, mv)):
        return (float(mn), float(me)), float(mv)
    v = est.get("variability_m_s")
    return (float(est["north_m_s"]), float(est["east_m_s"])), float(v) if v is not None else math.nan


def _per_edge(prev_mean: npt.ArrayLike | None, n_edges: int) -> np.ndarray | None:
    """``prev_mean`` as an (E, 2) array (a 2-vector broadcast), or None if absent or not of this graph."""
    if prev_mean is None:
        return None
    a = np.asarray(prev_mean, dtype=float)
    if a.shape == (2,):
        return np.broadcast_to(a, (n_edges, 2)).copy()
    if a.shape == (n_edges, 2) and np.isfinite(a).all():
        return a.copy()
    return None


def step_context(graph: CompiledGraph, params: ModelParams, t_s: float, wind: EdgeWind, windows: ReturnWindows,
                 energy_rem_wh: float) -> StepContext:
    """The :class:`~agent.core.step.StepContext` of one UAV's decision: return searches bounded by its E_rem
    plus E_max (so clipped margins are unchanged)."""
    from agent.core.step import StepContext

    return StepContext(graph, params, t_s, wind, windows, energy_limit_wh=energy_rem_wh + params.uav.battery_capacity_wh)
