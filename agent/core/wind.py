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

import numpy as np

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
