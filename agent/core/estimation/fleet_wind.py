"""Fleet wind map: several UAVs' wind estimates (and a truck anemometer) fused into per-edge wind.

Every source (a UAV's :class:`~agent.core.estimation.estimator.WindEstimate` at its position, or the truck mast)
leaves a trail of observations (one every ``trail_spacing_m`` of its track, up to ``trail_length``,
plus its newest). For an edge midpoint m and an observation k (wind w_k, per-axis variance v_k, time
t_k, staleness tau_k, at distance d_k from m) at decision time t:

- inflated variance (per axis): ``V_k = v_k + f^2 |w_k|^2 + s^2 d_k^(2H) + q_age (t - t_k)`` (d in km).
  ``v_k`` is the source's filter variance for the wind it FELT; ``f |w_k|`` (``felt_sigma_frac``) is how far
  that felt wind (turbulence and gusts the filter passes) lies from the local mean wind that an edge's energy
  follows. The single UAV measures that term itself (WindEstimate.variability_m_s, the spread of its own
  estimates); the fleet map still uses this fraction of |W| as a proxy for it (a source's observation carries no
  variability yet). In the fusion every source fused at a point gets the largest of these (f max|w_k|)^2, so the
  weights do not favour the sources that report less wind. Turbulence is the vehicle's own: two sources' felt errors correlate as
  ``exp(-d_kl / felt_length_m)`` (the Dryden length, ~150 m at 30 m), so clustered UAVs average it out.
  The wind
  difference across d km has the structure function of a fractional Brownian field, per-axis sigma
  ``s d^H`` (``distance_sigma_m_s_at_1km`` s, ``distance_hurst`` H; configs/estimator.toml gives the
  calibration: H = 0.5 fits the sim's field at 1-4 km), and the wind at a fixed point does a random walk
  with age (``observation_age_q_m2_s3``); both monotone;
- staleness: ``T_k = tau_k + (t - t_k) + tau_per_km d_k`` (a structure seen d km away arrives later);
- per source, the trail point with the smallest V_k (points of one trail share their filter's errors, so
  they are not fused with each other); then the ``k_nearest`` sources with the smallest V are fused by
  generalized least squares. **Shared errors**: the sources' filter errors are independent (different
  vehicles), but the spatial and temporal parts of V are not: the wind at the edge differs from the wind
  at two nearby UAVs by nearly the same amount. The spatial parts are the increments of one field seen
  from the edge, ``Cov_sp(k, l) = s^2 (d_k^2H + d_l^2H - d_kl^2H) / 2`` (d_kl between the sources; its
  diagonal is the ``s^2 d_k^2H`` above; >= 0 for H <= 0.5 by the triangle inequality), and the temporal
  random walk is shared in time, ``Cov_age(k, l) = q_age min(age_k, age_l)``;
  with ``Sigma(b) = b (diag(v) + Cov_felt) + Cov_sp + Cov_age``, ``W = w^T W_s`` with
  ``w = Sigma(1)^-1 1 / (1^T Sigma(1)^-1 1)`` and ``var = 1 / (1^T Sigma(1)^-1 1)``. When the sources disagree
  more than Sigma allows (``chi2(b) = sum over axes r^T Sigma(b)^-1 r / 2 > n - 1``, r = W_s - W) the
  disagreement factor b >= 1 (the Birge ratio, solved by a bounded fixed point from below:
  ``b <- b chi2(b) / (n - 1)``) scales the sources' OWN errors only and ``var = w^T Sigma(b) w`` (the
  weights stay: a UAV's own estimate still dominates near it): disagreeing sources say their estimates are
  worse than claimed, not that the field varies more between the cluster and a far edge (scaling the
  spatial term too, as the plain Birge rule ``var x max(1, chi2 / (n - 1))`` did, made far edges'
  eps_W too large: `ewr bench coverage --fleet 3` covered 97-99 % there). Treating the
  sources as independent (``var = 1 / sum 1/V_s``) would shrink the spatial term by the number of
  clustered UAVs: eps_W up to 2x too small for far edges, on the unsafe side
  (tests/agent/core/estimation/test_fleet_wind_shared.py). tau_e = sum T_s / V_s / sum 1 / V_s;
- eps_W = sqrt(chi2_2(confidence) var) (isotropic: the larger eigenvalue is var), widened where a shared error is
  claimed (below); ``confidence`` is the planner's (configs/uav.toml [planner] confidence), an argument of
  :class:`FleetWindMap` (default 0.95).

**Arrival age** (``arrival_age_q_m2_s3``, ``arrival_speed_m_s``): the planner needs the wind when the deciding
UAV gets to the edge, t_a = |m - x_uav| / arrival_speed_m_s from now (:meth:`FleetWindMap.edge_wind`'s
``from_ne_m``; the single UAV's :class:`~agent.core.wind.StructureFunction` age term in the fleet's form). The
mean wind at a point random-walks over t_a, independently of the fusion's errors (a later increment of the
walk), so the per-axis variance adds ``q_a t_a`` after the fusion (the weights sum to 1): monotone in distance;
it is part of each edge's own deviation, never of the shared error (t_a -> 0 at the UAV).

**Shared error** (EdgeWind.eps_shared_m_s: one error vector d common to every edge, each edge adding its own
deviation of radius eps_W(e) - eps_shared; the planner's structured return bound). With the estimate at point e
``W_e = sum_o w_eo W_o`` (GLS weights, sum_o w_eo = 1, 0 for an observation o the point does not fuse) and
``W_o = truth(x_o) + n_o`` (n_o: the source's own error, filter + felt), the error is
``W_e - truth(e) = sum_o w_eo n_o + Z_e`` (Z_e: the spatial, age and arrival increments, independent of the
n_o). An observation's error n_o enters every point with its own weight, so the part of it common to ALL points
of the call (every edge of the graph) is at most ``c_o = max(0, min_e w_eo)`` of it: d = alpha sum_o c_o n_o
(alpha in [0, 1]) is one vector, and ``W_e - truth(e) - d = sum_o (w_eo - alpha c_o) n_o + Z_e`` is each
point's remainder. A c_o > 0 needs o fused at every point, and each point fuses one trail point per source, so
d's observations are of distinct sources and in every point's covariance model. Per axis:
``var(d) = alpha^2 c^T (b_max Own) c`` (Own with the largest felt variance any point used and the largest
disagreement factor: an upper bound over the points' models, c >= 0 and correlations >= 0), and the remainder
``var_r(e) = var(e) - 2 alpha (b_e + a_e) + alpha^2 a_e`` with a_e = c^T (b Own_e) c, b_e = c^T (b Own_e) (w_e - c)
(exact under the point's model: (w - alpha c)^T b Own (w - alpha c) + w^T (Cov_sp + Cov_age) w + q_a t_a). The
claim, each part at the confidence as the single UAV's (its shared estimator error and its own structure radius):
``eps_shared = alpha k sqrt(var(d))``, ``eps_W(e) = max(k sqrt(var(e)), eps_shared + k sqrt(var_r(e)))``:
|d| <= eps_shared and |error_e - d| <= eps_W(e) - eps_shared at the confidence, eps_shared <= every eps_W(e).
Radii add where variances add in quadrature, so claiming d always widens the whole disk: with eps_W fixed the
only sound shared radius is 0 (s + r_e <= k sqrt(var) needs cov(d, error_e) >= sd(d) sd(error_e), Cauchy-Schwarz
equality), hence alpha = ``shared_fraction`` ([fleet_wind], shipped 0: nothing claimed). Claiming d pays only
where a path's energy cancels the common error (a headwind error out is a tailwind error back) by more than
the wider disks cost. It does not here: only the along-track part of d cancels between opposite legs (the
crosswind part raises both, E is even and convex in it) and E is convex in the headwind, so the structured
worst case of a there-and-back route with the wider disks is above the plain per-edge sum with the narrow
ones on most routes and in sum over all directions (a route across a weak wind gains a little;
test_claiming_the_shared_error_raises_a_there_and_back_bound), and the wider disks raise
`ewr bench coverage --fleet K --shared-fraction 1` above the band. Both parts hold together for one edge with probability
>= 1 - 2 (1 - confidence) by the union bound (the single UAV's claim has the same form); the Monte Carlo test
measures each part and every pair's joint condition at >= 95 %. A fixed alpha does not depend on the errors,
so the claim is sound for every alpha. An edge no
observation reaches (all w_eo = 0), or a source not fused at some edge (k_nearest, another trail point), makes
its c_o = 0: nothing shared is the honest answer there (tests/agent/core/estimation/test_fleet_wind_structure.py
samples the model's errors and checks each part; an over-claimed shared radius fails it).

Edges no observation reaches (none younger than ``max_age_s``) get zero wind with ``no_data_sigma_m_s``
and ``no_data_tau_s``. :meth:`FleetWindMap.edge_wind` returns the planner's
:class:`~agent.core.graph.EdgeWind` directly (vectorized over edges x sources x trail points) and keeps
the previous accepted per-edge mean for the beta_g term: the mean returned at the previous decision
time (repeated calls at one time return the same previous mean). Pure: time is an argument.
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING, Sequence

import numpy as np
import numpy.typing as npt

from agent.core.estimation.params import FleetWindParams, check_confidence, chi2_2dof
from agent.core.errors import InputError
from agent.core.graph import CompiledGraph, EdgeWind

if TYPE_CHECKING:
    from agent.core.estimation.estimator import WindEstimate

_BIRGE_ITERATIONS = 8      # fixed-point steps of the disagreement factor b (monotone from below)
_BIRGE_TOL = 1e-3          # stop when chi2 / (n - 1) <= 1 + this


@dataclasses.dataclass(frozen=True, slots=True)
class WindObservation:
    """One source's wind at a place and time (per-axis variance: isotropic and conservative)."""

    source: str
    t_s: float
    north_m: float
    east_m: float
    wind_n_m_s: float
    wind_e_m_s: float
    var_m2_s2: float
    tau_s: float


@dataclasses.dataclass(frozen=True)
class Fusion:
    """The fused wind at M points and its decomposition (module docstring, "Shared error").

    ``weights`` (M, O): each point's GLS weight on each observation id (source x trail slot; 0 where unused),
    ``shared_weights`` (O,) = c = max(0, min over the points of ``weights``): the common part d = sum c_o n_o
    of the sources' own errors n_o, per-axis variance ``var_shared`` (an upper bound over the points' models);
    ``var`` (M,): each point's whole error (arrival term included); ``cross_a`` = c^T (b Own) c and
    ``cross_b`` = c^T (b Own) (w - c) per point (its own-error model); ``disagreement`` (M,): b."""

    mean: np.ndarray
    var: np.ndarray
    tau: np.ndarray
    var_shared: float
    cross_a: np.ndarray
    cross_b: np.ndarray
    weights: np.ndarray
    shared_weights: np.ndarray
    disagreement: np.ndarray

    def var_own(self, alpha: float) -> np.ndarray:
        """Per-axis variance of each point's error minus the shared vector alpha d:
        var - 2 alpha (b_x + a_x) + alpha^2 a_x (>= 0), a_x = ``cross_a``, b_x = ``cross_b``."""
        a = float(alpha)
        return np.maximum(self.var - 2.0 * a * (self.cross_b + self.cross_a) + a * a * self.cross_a, 0.0)


class FleetWindMap:
    """Per-edge wind mean, eps_W and tau_e from the fleet's observations (see the module docstring)."""

    def __init__(self, params: FleetWindParams | None = None, *, confidence: float = 0.95):
        self.params = params or FleetWindParams()
        check_confidence(confidence)
        self.confidence = confidence
        self._chi2 = chi2_2dof(confidence)
        self._trails: dict[str, list[WindObservation]] = {}
        self._latest: dict[str, WindObservation] = {}
        self.rejected = 0
        self._prev_key: tuple[int, int] | None = None
        self._prev_t = -math.inf
        self._prev_mean: np.ndarray | None = None      # mean returned at _prev_t
        self._prev_prev: np.ndarray | None = None      # the previous mean handed out at _prev_t

    # ---- input ------------------------------------------------------------------------------------
    def add(self, obs: WindObservation) -> bool:
        """Add one observation; False (and counted) if any number is not finite or a variance is negative."""
        vals = (obs.t_s, obs.north_m, obs.east_m, obs.wind_n_m_s, obs.wind_e_m_s, obs.var_m2_s2, obs.tau_s)
        if not all(math.isfinite(v) for v in vals) or obs.var_m2_s2 < 0.0 or obs.tau_s < 0.0:
            self.rejected += 1
            return False
        latest = self._latest.get(obs.source)
        if latest is not None and obs.t_s < latest.t_s:
            self.rejected += 1          # older than what we have from this source
            return False
        trail = self._trails.setdefault(obs.source, [])
        if latest is not None:
            ref = trail[-1] if trail else None
            if ref is None or math.hypot(latest.north_m - ref.north_m,
                                         latest.east_m - ref.east_m) >= self.params.trail_spacing_m:
                trail.append(latest)
                if len(trail) > self.params.trail_length - 1:
                    del trail[0]
        self._latest[obs.source] = obs
        return True

    def observe(self, source: str, t_s: float, ne_m: Sequence[float] | np.ndarray, estimate: WindEstimate) -> bool:
        """A UAV's :class:`~agent.core.estimation.estimator.WindEstimate` (taken at ``t_s``) at position ``ne_m``."""
        if not estimate.converged and not self.params.use_unconverged:
            return False
        var = estimate.sigma_max_m_s ** 2
        return self.add(WindObservation(str(source), float(t_s), float(ne_m[0]), float(ne_m[1]),
                                        float(estimate.north_m_s), float(estimate.east_m_s), var,
                                        float(estimate.tau_s)))

    def observe_anemometer(self, t_s: float, ne_m: Sequence[float] | np.ndarray,
                           wind_ne_m_s: Sequence[float] | np.ndarray, sigma_m_s: float = 0.5, *,
                           tau_s: float = 0.0, source: str = "truck") -> bool:
        """The truck mast's wind at ``anemometer_height_m``, carried to the flight altitude by the power law;
        its variance adds the profile-correction error (``anemometer_rel_sigma`` of |W|)."""
        p = self.params
        k = (p.flight_alt_m / p.anemometer_height_m) ** p.profile_exponent
        wn, we = float(wind_ne_m_s[0]) * k, float(wind_ne_m_s[1]) * k
        var = float(sigma_m_s) ** 2 * k * k + (p.anemometer_rel_sigma * math.hypot(wn, we)) ** 2
        return self.add(WindObservation(str(source), float(t_s), float(ne_m[0]), float(ne_m[1]), wn, we, var,
                                        float(tau_s)))

    def latest_t_s(self, source: str) -> float:
        """Time of the newest observation held from ``source`` (-inf: none)."""
        o = self._latest.get(source)
        return -math.inf if o is None else o.t_s

    def observations(self) -> list[WindObservation]:
        """Every kept observation (trails and newest), source by source."""
        out = []
        for src, last in self._latest.items():
            out.extend(self._trails.get(src, []))
            out.append(last)
        return out

    # ---- fusion -----------------------------------------------------------------------------------
    def _arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Observations padded to (sources, trail) arrays; missing slots have infinite variance."""
        srcs = list(self._latest)
        L = max((len(self._trails.get(s, [])) + 1 for s in srcs), default=1)
        S = len(srcs)
        pos = np.zeros((S, L, 2))
        w = np.zeros((S, L, 2))
        var = np.full((S, L), np.inf)
        t = np.zeros((S, L))
        tau = np.zeros((S, L))
        for i, s in enumerate(srcs):
            for j, o in enumerate(self._trails.get(s, []) + [self._latest[s]]):
                pos[i, j] = (o.north_m, o.east_m)
                w[i, j] = (o.wind_n_m_s, o.wind_e_m_s)
                var[i, j] = o.var_m2_s2
                t[i, j] = o.t_s
                tau[i, j] = o.tau_s
        return pos, w, var, t, tau

    def felt_variance(self, wind_ne_m_s: npt.ArrayLike) -> np.ndarray:
        """Per-axis variance of a source's felt wind about the local mean wind, (f |W|)^2 (vectorized, (..., 2))."""
        w = np.asarray(wind_ne_m_s, dtype=float)
        return (self.params.felt_sigma_frac ** 2) * (w[..., 0] ** 2 + w[..., 1] ** 2)

    def spatial_variance(self, distance_m: npt.ArrayLike) -> np.ndarray:
        """Per-axis variance of the wind difference across ``distance_m``: s^2 d_km^(2H) (vectorized)."""
        p = self.params
        d_km = np.asarray(distance_m, dtype=float) / 1000.0
        return p.distance_sigma_m_s_at_1km ** 2 * d_km ** (2.0 * p.distance_hurst)

    def inflated_variance(self, var_m2_s2: npt.ArrayLike, distance_m: npt.ArrayLike, age_s: npt.ArrayLike,
                          felt_m2_s2: npt.ArrayLike = 0.0) -> np.ndarray:
        """V = v + v_felt + s^2 d^2H + q_age age (per axis), vectorized; monotone in distance and age."""
        p = self.params
        return (np.asarray(var_m2_s2, dtype=float) + np.asarray(felt_m2_s2, dtype=float)
                + self.spatial_variance(distance_m) + p.observation_age_q_m2_s3 * np.maximum(np.asarray(age_s, dtype=float), 0.0))

    def at_points(self, ne_m: npt.ArrayLike, t_s: float, *, from_ne_m: npt.ArrayLike | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(mean (M, 2), per-axis variance (M,), tau (M,)) at points ``ne_m`` (M, 2) and time ``t_s``; with
        ``from_ne_m`` (the deciding UAV) the variance adds the arrival age term (module docstring)."""
        f = self.fusion(ne_m, t_s, from_ne_m=from_ne_m, decompose=False)
        return f.mean, f.var, f.tau

    def arrival_variance(self, distance_m: npt.ArrayLike) -> np.ndarray:
        """Per-axis variance the mean wind at a point random-walks until a UAV ``distance_m`` away gets there:
        ``arrival_age_q_m2_s3 * distance / arrival_speed_m_s`` (vectorized; monotone in distance)."""
        p = self.params
        return p.arrival_age_q_m2_s3 * np.maximum(np.asarray(distance_m, dtype=float), 0.0) / p.arrival_speed_m_s

    def fusion(self, ne_m: npt.ArrayLike, t_s: float, *, from_ne_m: npt.ArrayLike | None = None,
               decompose: bool = True) -> "Fusion":
        """The fused wind at points ``ne_m`` (M, 2) with its shared/own decomposition (:class:`Fusion`);
        ``decompose`` False skips the decomposition (nothing shared: ``var_shared`` 0, zero weights), for callers
        that claim no shared error (the mean, var and tau are the same either way)."""
        p = self.params
        pts = np.asarray(ne_m, dtype=float).reshape(-1, 2)
        if not np.all(np.isfinite(pts)):
            raise InputError(f"fleet wind map: point {int(np.argwhere(~np.isfinite(pts))[0, 0])} is not finite")
        m = pts.shape[0]
        if from_ne_m is not None:
            try:
                org = np.asarray(from_ne_m, dtype=float).reshape(-1)
            except (TypeError, ValueError):
                org = np.full(1, np.nan)
            if org.shape != (2,) or not np.all(np.isfinite(org)):
                raise InputError(f"fleet wind map: from_ne_m {from_ne_m!r} must be a finite "
                                 "(north, east) position in metres")
            arrival = self.arrival_variance(np.hypot(pts[:, 0] - org[0], pts[:, 1] - org[1]))
        else:
            arrival = np.zeros(m)
        mean = np.zeros((m, 2))
        var_out = np.full(m, p.no_data_sigma_m_s ** 2)
        tau_out = np.full(m, p.no_data_tau_s)
        if not self._latest or m == 0:
            var_out = np.minimum(var_out + arrival, p.max_sigma_m_s ** 2)
            return Fusion(mean, var_out, tau_out, 0.0, np.zeros(m), np.zeros(m), np.zeros((m, 0)), np.zeros(0),
                          np.ones(m))
        pos, w, var, t, tau = self._arrays()
        felt = np.where(np.isfinite(var), self.felt_variance(w), 0.0)         # (S, L) mean-vs-felt
        age = t_s - t                                                          # (S, L)
        base = np.where(age <= p.max_age_s, var + felt + p.observation_age_q_m2_s3 * np.maximum(age, 0.0), np.inf)
        dn = pts[:, 0, None, None] - pos[None, :, :, 0]
        de = pts[:, 1, None, None] - pos[None, :, :, 1]
        d2 = dn * dn
        d2 += de * de                                                          # (M, S, L) squared distance
        h2 = 2.0 * p.distance_hurst
        s2 = p.distance_sigma_m_s_at_1km ** 2
        V = s2 * (d2 * 1e-6) ** (0.5 * h2)
        V += base[None]                 # = inflated_variance(var, d, age, felt); inf where too old or no point
        # per source: the best trail point (its staleness from the same point)
        j = np.argmin(V, axis=2)                                               # (M, S)
        Vs = np.take_along_axis(V, j[..., None], axis=2)[..., 0]
        ds = np.sqrt(np.take_along_axis(d2, j[..., None], axis=2)[..., 0])
        si = np.arange(w.shape[0])[None, :]
        Ts = tau[si, j] + np.maximum(age, 0.0)[si, j] + p.tau_per_km_s * ds / 1000.0
        Ws = w[si, j]                                                          # (M, S, 2)
        Ps = pos[si, j]                                                        # (M, S, 2) chosen points
        As = np.maximum(age, 0.0)[si, j]                                       # (M, S) their ages
        Es = var[si, j]                                                        # (M, S) estimator variance
        Fs = felt[si, j]                                                       # (M, S) felt variance
        S = Vs.shape[1]
        k = p.k_nearest
        src_of = np.broadcast_to(np.arange(S)[None, :], (m, S))                 # (M, k) source of each slot
        if S > k:
            sel = np.argpartition(Vs, k - 1, axis=1)[:, :k]
            src_of = sel
            Vs, Ts, As, Es, Fs = (np.take_along_axis(a, sel, axis=1) for a in (Vs, Ts, As, Es, Fs))
            Ws = np.take_along_axis(Ws, sel[..., None], axis=1)
            Ps = np.take_along_axis(Ps, sel[..., None], axis=1)
        ok = np.isfinite(Vs)
        # inverse marginal variance: the staleness bookkeeping
        wt = np.where(ok, 1.0 / np.where(ok, np.maximum(Vs, 1e-12), 1.0), 0.0)   # (M, k)
        wsum = wt.sum(axis=1)
        have = wsum > 0.0
        ws = np.where(have, wsum, 1.0)
        n = ok.sum(axis=1)
        # generalized least squares (module docstring): Sigma = b (diag(v) + Cov_felt) + Cov_sp + Cov_age
        okf = ok.astype(float)
        pair = okf[:, :, None] * okf[:, None, :]
        kk = np.arange(Vs.shape[1])
        dk = np.where(ok, np.hypot(Ps[..., 0] - pts[:, None, 0], Ps[..., 1] - pts[:, None, 1]), 0.0) * 1e-3
        dkl_m = np.hypot(Ps[:, :, None, 0] - Ps[:, None, :, 0], Ps[:, :, None, 1] - Ps[:, None, :, 1])
        gk = dk ** h2
        A = np.where(ok, As, 0.0)
        shared = (0.5 * s2) * (gk[:, :, None] + gk[:, None, :] - (dkl_m * 1e-3) ** h2)
        shared += p.observation_age_q_m2_s3 * np.minimum(A[:, :, None], A[:, None, :])
        shared *= pair
        # one felt variance for every fused source, the largest (f max|w_k|)^2: per-source values would weigh the
        # sources reporting less wind more, a bias toward calm readings
        Fs = np.where(ok, np.max(np.where(ok, Fs, 0.0), axis=1)[:, None], 0.0)
        fsd = np.sqrt(Fs)
        rho = np.exp(-dkl_m / p.felt_length_m) if p.felt_length_m > 0.0 else (dkl_m == 0.0).astype(float)
        rho = p.felt_shared + (1.0 - p.felt_shared) * rho
        own = fsd[:, :, None] * fsd[:, None, :] * rho * pair                   # the felt errors' covariance
        own[:, kk, kk] = np.where(ok, np.maximum(np.where(ok, Es + Fs, 0.0), 1e-9), 1.0)
        # the estimate: GLS weights under the model's Sigma(1), not swayed by a disagreement
        Sig = own + shared
        x = np.linalg.solve(Sig, okf[..., None])[..., 0]                      # Sigma^-1 1 (0 for unused)
        xsum = np.where(have, x.sum(axis=1), 1.0)
        wgls = x / xsum[:, None]
        mu = np.einsum("mk,mkc->mc", wgls, np.where(ok[..., None], Ws, 0.0))
        dev = np.where(ok[..., None], Ws - mu[:, None, :], 0.0)
        # its variance: the disagreement factor b scales the own errors until chi2(b) = n - 1, then w^T Sigma(b) w
        b = np.ones(m)
        for _ in range(_BIRGE_ITERATIONS):
            chi2 = 0.5 * np.einsum("mkc,mkc->m", dev, np.linalg.solve(b[:, None, None] * own + shared, dev))
            ratio = np.where(n > 1, chi2 / np.maximum(n - 1, 1), 0.0)
            more = ratio > 1.0 + _BIRGE_TOL
            if not more.any():
                break
            b = np.where(more, b * ratio, b)
        var_f = np.where(b > 1.0, np.einsum("mk,mkl,ml->m", wgls, b[:, None, None] * own + shared, wgls),
                         1.0 / xsum)
        tau_f = np.einsum("mk,mk->m", wt, np.where(ok, Ts, 0.0)) / ws
        mean = np.where(have[:, None], mu, 0.0)
        cap = p.max_sigma_m_s ** 2
        var_out = np.where(have, var_f, var_out)
        tau_out = np.where(have, tau_f, tau_out)
        var_out = np.minimum(var_out + arrival, cap)
        if not decompose:
            return Fusion(mean, var_out, tau_out, 0.0, np.zeros(m), np.zeros(m), np.zeros((m, 0)), np.zeros(0), b)
        # shared/own decomposition (module docstring, "Shared error"): the GLS weights over observation ids
        L = w.shape[1]
        oid = src_of * L + np.take_along_axis(j, src_of, axis=1)              # (M, k) observation of each slot
        wgls = np.where(ok, wgls, 0.0)
        weights = np.zeros((m, S * L))
        np.put_along_axis(weights, oid, wgls, axis=1)                         # one slot per source: no clash
        c_obs = np.maximum(weights.min(axis=0), 0.0) if m else np.zeros(S * L)   # min over every point, >= 0
        var_sh = 0.0
        cross_a = np.zeros(m)
        cross_b = np.zeros(m)
        if np.any(c_obs > 0.0) and have.all():
            ids = np.flatnonzero(c_obs > 0.0)
            cs = c_obs[ids]
            pd = pos.reshape(-1, 2)[ids]
            fmax = float(np.max(np.where(ok, Fs, 0.0)))                       # the largest felt variance used
            dd = np.hypot(pd[:, None, 0] - pd[None, :, 0], pd[:, None, 1] - pd[None, :, 1])
            rd = np.exp(-dd / p.felt_length_m) if p.felt_length_m > 0.0 else (dd == 0.0).astype(float)
            rd = p.felt_shared + (1.0 - p.felt_shared) * rd
            own_d = fmax * rd
            own_d[np.arange(ids.size), np.arange(ids.size)] = np.maximum(var.reshape(-1)[ids] + fmax, 1e-9)
            var_sh = float(np.max(b)) * float(cs @ own_d @ cs)
            cm = np.where(ok, c_obs[oid], 0.0)                                  # (M, k) c in each point's slots
            bown = b[:, None, None] * own
            cross_a = np.einsum("mk,mkl,ml->m", cm, bown, cm)                  # c^T (b own) c, per point
            cross_b = np.einsum("mk,mkl,ml->m", cm, bown, wgls - cm)           # c^T (b own) (w - c) >= 0
        return Fusion(mean, var_out, tau_out, var_sh, cross_a, cross_b, weights, c_obs, b)

    def edge_wind(self, graph: CompiledGraph, t_s: float, *, from_ne_m: npt.ArrayLike | None = None) -> EdgeWind:
        """Per-edge :class:`EdgeWind` at the edge midpoints at decision time ``t_s``, for the UAV deciding at
        ``from_ne_m`` (its distance to each edge sets the arrival age term; None: no arrival term). The
        shared radius is ``eps_shared_m_s`` (module docstring, "Shared error"; 0 where nothing is shared)."""
        mid = 0.5 * (graph.ne_m[graph.src] + graph.ne_m[graph.dst])
        # the decomposition only where a shared error is claimed (shipped: none)
        f = self.fusion(mid, float(t_s), from_ne_m=from_ne_m, decompose=self.params.shared_fraction > 0.0)
        mean, tau = f.mean, f.tau
        eps, eps_shared = self.radii(f)
        key = (id(graph), graph.n_edges)
        if key != self._prev_key or self._prev_mean is None:
            prev = mean.copy()
            self._prev_key = key
            self._prev_t = t_s
            self._prev_prev = prev
        elif t_s > self._prev_t:
            prev = self._prev_mean
            self._prev_t = t_s
            self._prev_prev = prev
        elif t_s == self._prev_t:
            pp = self._prev_prev
            assert pp is not None  # set together with _prev_mean (first branches)
            prev = pp
        else:                        # a query into the past: compare with the newest accepted mean
            return EdgeWind(mean, eps, tau, self._prev_mean.copy(), eps_shared)
        self._prev_mean = mean.copy()
        return EdgeWind(mean, eps, tau, prev.copy(), eps_shared)

    def radii(self, f: "Fusion", alpha: float | None = None) -> tuple[np.ndarray, float]:
        """(per-point eps_W (M,), eps_shared) from a :class:`Fusion` at the map's confidence, for the shared
        vector alpha d (``alpha`` None: the params' ``shared_fraction``): eps_shared = alpha k sqrt(var_shared), each
        point's own radius r = k sqrt(var_own(alpha)), eps_W = max(k sqrt(var), eps_shared + r) (k^2 =
        chi2_2(confidence)); with nothing shared (alpha 0) eps_W = k sqrt(var) and eps_shared = 0."""
        eps = np.sqrt(self._chi2 * f.var)
        a = self.params.shared_fraction if alpha is None else float(alpha)
        if not (0.0 <= a <= 1.0):
            raise InputError(f"fleet wind map: shared fraction alpha {alpha!r} must be in [0, 1]")
        if not (a > 0.0 and f.var_shared > 0.0):
            return eps, 0.0
        shared = a * math.sqrt(self._chi2 * f.var_shared)
        return np.maximum(eps, shared + np.sqrt(self._chi2 * f.var_own(a))), shared
