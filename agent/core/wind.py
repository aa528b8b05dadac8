"""Relative wind model (paper, section "The Relative Wind Model").

For a path segment with unit tangent u (north-east frame), the wind W splits into
W_par = W . u and W_perp = W - W_par u (paper eqs. 2-3). The UAV holds its airspeed V_A and crabs
into the crosswind, so its along-track ground speed is

    V_G = sqrt(V_A^2 - |W_perp|^2) + W_par                                  (constant-airspeed crab)

The conservative reachability filter (paper eq. wind_feasibility) accepts the edge only if
``|W_perp| + eps_W <= rho_perp V_A`` and ``V_G - eps_v > 0``; ``eps_v`` is the projection of the
eps_W ball onto the path direction, which is eps_W itself (the paper's upper bound). Baselines that
ignore uncertainty use the physical limit only: ``|W_perp| < V_A`` and ``V_G > v_min``.

All functions are vectorized over edges: ``wind_ne_m_s`` has shape (n, 2), ``unit_ne`` (n, 2).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import numpy.typing as npt

from agent.core._validate import check_finite_range

KNOT_M_S = 0.514444


def decompose(wind_ne_m_s: np.ndarray, unit_ne: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return (W_par, w_perp): along-track component and signed cross-track component (left of u positive)."""
    w = np.asarray(wind_ne_m_s, dtype=float)
    u = np.asarray(unit_ne, dtype=float)
    w_par = w[..., 0] * u[..., 0] + w[..., 1] * u[..., 1]
    # normal n = u rotated +90 deg in the (north, east) plane: n = (-u_e, u_n)
    w_perp = -w[..., 0] * u[..., 1] + w[..., 1] * u[..., 0]
    return w_par, w_perp


def ground_speed_m_s(w_par: np.ndarray, w_perp: np.ndarray, airspeed_m_s: float) -> np.ndarray:
    """V_G = sqrt(V_A^2 - W_perp^2) + W_par; NaN where the crosswind exceeds the airspeed."""
    rad = airspeed_m_s * airspeed_m_s - np.square(w_perp)
    with np.errstate(invalid="ignore"):
        return np.where(rad >= 0.0, np.sqrt(np.maximum(rad, 0.0)) + w_par, np.nan)


def reachable_robust(w_par: np.ndarray, w_perp: np.ndarray, eps_m_s: np.ndarray, airspeed_m_s: float,
                     rho_perp: float) -> np.ndarray:
    """Paper eq. (wind_feasibility): |W_perp| + eps_W <= rho_perp V_A and V_G - eps_v > 0."""
    vg = ground_speed_m_s(w_par, w_perp, airspeed_m_s)
    eps_v = eps_m_s  # projection of the eps_W ball onto the path direction (<= eps_W, paper)
    with np.errstate(invalid="ignore"):
        return (np.abs(w_perp) + eps_m_s <= rho_perp * airspeed_m_s) & (vg - eps_v > 0.0)


def reachable_nominal(w_par: np.ndarray, w_perp: np.ndarray, airspeed_m_s: float,
                      min_ground_speed_m_s: float) -> np.ndarray:
    """Physical flyability without margins: the crab angle exists and the UAV makes headway."""
    vg = ground_speed_m_s(w_par, w_perp, airspeed_m_s)
    with np.errstate(invalid="ignore"):
        return (np.abs(w_perp) < airspeed_m_s) & (vg > min_ground_speed_m_s)


def wind_from_met(speed_m_s: np.ndarray, dir_from_deg: np.ndarray) -> np.ndarray:
    """Meteorological (speed, direction the wind blows FROM, deg true) to a (north, east) vector it blows TOWARD."""
    th = np.deg2rad(np.asarray(dir_from_deg, dtype=float))
    s = np.asarray(speed_m_s, dtype=float)
    return np.stack([-s * np.cos(th), -s * np.sin(th)], axis=-1)


@dataclasses.dataclass(frozen=True)
class StructureFunction:
    """Radius (at ``confidence``) of how far the true mean wind over an edge d km from the UAV can differ
    from the wind at the UAV: two spatial sources and an age term, independent, so in quadrature.

    - an absolute part (the mean field's shear and vortices, m/s whatever the wind): a g(d), g linear up to
      ``near_km`` and sublinear beyond, g(d) = d (d <= d0), d0 (d / d0)^p (d > d0);
    - a part proportional to the mean speed |W| the UAV measured (gust zones amplify the mean speed by a
      factor): b |W| min(d / d1, 1), saturating at the zones' size d1 = ``speed_km``;
    - the age part, a random walk of the mean wind at a fixed point, k sqrt(q t), t = d / v_arrive, k the
      2-D chi-square radius at ``confidence``.

    Fitted with ``ewr bench coverage --fit-space 40`` (the spatial error's 95th percentile per distance and
    |W| on the shipped logs of ../shared/data/wind and ../shared/data/climate, 40 seeded sim worlds each:
    93.4-97.3 % covered in every cell of distance 0-5 km x |W| 0-3, 3-6, 6-9, > 9 m/s; the hold-out log
    unused). None of the parts has a nugget (all are 0 at d = 0): the estimate's distance from the local mean
    wind at the UAV is the turbulence left in the estimator's window mean, which the UAV measured itself
    (:attr:`agent.core.estimation.estimator.WindEstimate.mean_variability_m_s`), part of the shared error
    (:meth:`shared_radius_m_s`). ``age_q_m2_s3`` is calibrated with ``ewr bench coverage`` on the shipped
    logs only."""

    near_m_s_per_km: float = 0.8      # a: absolute part, m/s per km of distance from the UAV up to near_km
    near_km: float = 2.0              # d0: where the absolute part's linear growth ends, km
    exponent: float = 0.5             # p: its sublinear growth beyond d0, a d0 (d / d0)^p
    speed_frac: float = 0.14          # b: the part proportional to the measured mean speed, x |W| (at d >= d1)
    speed_km: float = 0.5             # d1: distance at which that part saturates (the gust zones' size), km
    turbulence_length_m: float = 150.0  # L_u: the turbulence's integral length at flight altitude, m (MIL-F-8785C
                                      # at 30 m, as the sim's Dryden model; physical, not fitted)
    age_q_m2_s3: float = 0.0001       # per-axis variance growth of the mean wind at a point, (m/s)^2 per s
    arrival_speed_m_s: float = 8.0    # ground speed assumed to reach an edge, m/s (conservative: later = older)
    confidence: float = 0.95

    def __post_init__(self) -> None:
        check_finite_range("near_m_s_per_km", self.near_m_s_per_km, 0.0, 100.0)
        check_finite_range("near_km", self.near_km, 0.0, 1000.0, lo_open=True)
        check_finite_range("exponent", self.exponent, 0.0, 1.0)
        check_finite_range("speed_frac", self.speed_frac, 0.0, 10.0)
        check_finite_range("speed_km", self.speed_km, 0.0, 1000.0, lo_open=True)
        check_finite_range("turbulence_length_m", self.turbulence_length_m, 0.0, 100000.0)
        check_finite_range("age_q_m2_s3", self.age_q_m2_s3, 0.0, 100.0)
        check_finite_range("arrival_speed_m_s", self.arrival_speed_m_s, 0.0, 100.0, lo_open=True)
        check_finite_range("confidence", self.confidence, 0.5, 0.999999)

    def shared_radius_m_s(self, eps_m_s: float, variability_m_s: float, track_km: float = 0.0,
                          speed_m_s: float = 0.0) -> float:
        """Radius of the error shared by every edge: the estimator's error in the estimate the decision uses
        (its posterior: the estimate against the wind it felt), the measured variability (the felt wind
        against the local mean) and, for a window mean measured along the track, the spatial structure at
        ``track_km`` (where it was measured, against the UAV's position): independent errors at the same
        confidence, so in quadrature. A non-finite variability counts as eps_W."""
        v = float(variability_m_s) if math.isfinite(variability_m_s) else float(eps_m_s)
        tr = float(self.space_radius_m_s(track_km, speed_m_s)) if track_km > 0.0 else 0.0
        return math.sqrt(float(eps_m_s) ** 2 + v * v + tr * tr)

    def space_radius_m_s(self, d_km: npt.ArrayLike, speed_m_s: npt.ArrayLike = 0.0) -> np.ndarray:
        """The spatial part alone (m/s): the absolute and the speed-proportional parts in quadrature."""
        d = np.maximum(np.asarray(d_km, dtype=float), 0.0)
        a, d0 = self.near_m_s_per_km, self.near_km
        absolute = a * np.where(d <= d0, d, d0 * (d / d0) ** self.exponent)
        w = np.maximum(np.nan_to_num(np.asarray(speed_m_s, dtype=float), nan=0.0), 0.0)
        rel = self.speed_frac * w * np.minimum(d / self.speed_km, 1.0)
        return np.hypot(absolute, rel)

    def edge_turbulence_m_s(self, spread_m_s: float, length_m: npt.ArrayLike) -> np.ndarray:
        """The turbulence left in the mean wind the UAV will feel over an edge of ``length_m``: the spread it
        measured (a radius at the confidence) x min(1, sqrt(2 L_u / length)), the standard error of the mean
        of a frozen turbulence swept over the edge (integral length L_u); 0 without a measured spread."""
        ln = np.maximum(np.asarray(length_m, dtype=float), 1e-9)
        sp = float(spread_m_s) if math.isfinite(spread_m_s) and spread_m_s > 0.0 else 0.0
        return sp * np.minimum(1.0, np.sqrt(2.0 * self.turbulence_length_m / ln))

    def age_radius_m_s(self, d_km: npt.ArrayLike) -> np.ndarray:
        """The age part k sqrt(q t), t = d / v_arrive, alone (m/s)."""
        d = np.maximum(np.asarray(d_km, dtype=float), 0.0)
        k = math.sqrt(-2.0 * math.log(1.0 - self.confidence))
        return k * np.sqrt(self.age_q_m2_s3 * d * 1000.0 / self.arrival_speed_m_s)

    def radius_m_s(self, d_km: npt.ArrayLike, shared_m_s: float = 0.0, speed_m_s: npt.ArrayLike = 0.0,
                   turbulence_m_s: npt.ArrayLike = 0.0) -> np.ndarray:
        """Each edge's own radius on top of the shared one (:meth:`shared_radius_m_s`), ``speed_m_s`` the
        mean speed the UAV measured, ``turbulence_m_s`` the turbulence left in the edge's own mean
        (:meth:`edge_turbulence_m_s`): the shared error, the spatial, the age and the edge's turbulence parts
        are independent sources, so the edge's disk has the radius of their sum, sqrt(shared^2 + space^2 +
        age^2 + turbulence^2) (radii of independent isotropic errors at one confidence add in quadrature), of
        which ``shared_m_s`` is common to every edge and the rest is the edge's own."""
        sh = float(shared_m_s) if math.isfinite(shared_m_s) and shared_m_s > 0.0 else 0.0
        sp, ag = self.space_radius_m_s(d_km, speed_m_s), self.age_radius_m_s(d_km)
        tu = np.nan_to_num(np.asarray(turbulence_m_s, dtype=float), nan=0.0)
        return np.sqrt(sh * sh + sp * sp + ag * ag + tu * tu) - sh
