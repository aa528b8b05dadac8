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
    from the wind at the UAV: a spatial structure function plus an age term for the time until the UAV
    gets there. The spatial part is linear up to ``near_km`` and sublinear beyond,
    r(d) = a d (d <= d0), a d0 (d / d0)^p (d > d0), fitted to the calibration of the fleet wind map
    (configs/estimator.toml [fleet_wind]: the 95th percentile of |W(a) - W(b)| is 0.45-0.50 m/s per km
    up to 1 km, 0.37 per km at 2 km, 0.24 per km at 4 km; a = 0.5, d0 = 1, p = 0.6 covers all three).
    The age part is a random walk of the mean wind at a fixed point, k sqrt(q t), t = d / v_arrive,
    k the 2-D chi-square radius at ``confidence``. Neither part has a nugget (both are 0 at d = 0): the
    estimate's distance from the local mean wind at the UAV is the wind variability the UAV measured itself
    (:attr:`agent.core.estimation.estimator.WindEstimate.variability_m_s`), part of the shared error
    (:meth:`shared_radius_m_s`), never a constant fraction of |W|. ``age_q_m2_s3`` is calibrated with
    ``ewr bench coverage`` on the shipped logs only; the hold-out log is reported, never used."""

    near_m_s_per_km: float = 0.5      # a: radius per km of distance from the UAV up to near_km, m/s per km
    near_km: float = 1.0              # d0: where the linear part ends, km
    exponent: float = 0.6             # p: the sublinear growth beyond d0, a d0 (d / d0)^p
    age_q_m2_s3: float = 0.0001       # per-axis variance growth of the mean wind at a point, (m/s)^2 per s
    arrival_speed_m_s: float = 8.0    # ground speed assumed to reach an edge, m/s (conservative: later = older)
    confidence: float = 0.95

    def __post_init__(self) -> None:
        check_finite_range("near_m_s_per_km", self.near_m_s_per_km, 0.0, 100.0)
        check_finite_range("near_km", self.near_km, 0.0, 1000.0, lo_open=True)
        check_finite_range("exponent", self.exponent, 0.0, 1.0)
        check_finite_range("age_q_m2_s3", self.age_q_m2_s3, 0.0, 100.0)
        check_finite_range("arrival_speed_m_s", self.arrival_speed_m_s, 0.0, 100.0, lo_open=True)
        check_finite_range("confidence", self.confidence, 0.5, 0.999999)

    @staticmethod
    def shared_radius_m_s(eps_m_s: float, variability_m_s: float) -> float:
        """Radius of the error shared by every edge: the estimator's eps_W (its posterior: the estimate against
        the wind it felt) and the measured variability (the felt wind against the local mean), independent
        errors at the same confidence, so in quadrature. A non-finite variability counts as eps_W."""
        v = float(variability_m_s) if math.isfinite(variability_m_s) else float(eps_m_s)
        return math.hypot(float(eps_m_s), v)

    def radius_m_s(self, d_km: npt.ArrayLike) -> np.ndarray:
        d = np.maximum(np.asarray(d_km, dtype=float), 0.0)
        a, d0 = self.near_m_s_per_km, self.near_km
        space = np.where(d <= d0, a * d, a * d0 * (d / d0) ** self.exponent)
        k = math.sqrt(-2.0 * math.log(1.0 - self.confidence))
        age_s = d * 1000.0 / self.arrival_speed_m_s
        return space + k * np.sqrt(self.age_q_m2_s3 * age_s)
