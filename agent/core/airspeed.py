"""The airspeed the certificate plans with: the speed the airframe flies, not the one commanded (pure).

The agent commands V_A with DO_CHANGE_SPEED; both autopilots accept it and fly it up to their limit (PX4's
MPC_XY_VEL_MAX, the tilt limit of MPC_TILTMAX_AIR / ANGLE_MAX with a calibrated drag model). The cruise
parameter (PX4 MPC_XY_CRUISE 5 m/s, ArduCopter WPNAV_SPEED) is what the autopilot flies only without that
command, so it is the plan only when DO_CHANGE_SPEED is refused or unanswered. Once a leg has been flown, the
airspeed it made good (from the measured headway and the estimated wind) replaces the plan when it is lower
by more than the measurement's tolerance: a tilt-limited PX4 SIH flies 9.3-9.5 m/s against a 9.8 m/s limit.
"""

from __future__ import annotations

import math

AS_FLOWN_TOL_FRAC = 0.02   # a leg's airspeed this far below the plan replaces it (the headway's noise is ~1 %)


def planning_airspeed_m_s(model_v_a_m_s: float, limit_m_s: float, cruise_param_m_s: float | None,
                          speed_commanded: bool) -> float:
    """V_A of the certificate: min(the model's V_A, the autopilot's limit) when DO_CHANGE_SPEED is flown
    (``speed_commanded``), else min(that, the cruise parameter) (the speed the autopilot flies uncommanded;
    None or not positive: unknown, the model's)."""
    v = min(float(model_v_a_m_s), float(limit_m_s))
    if not speed_commanded and cruise_param_m_s is not None and math.isfinite(cruise_param_m_s) \
            and cruise_param_m_s > 0:
        v = min(v, float(cruise_param_m_s))
    return v


def effective_airspeed_m_s(headway_m_s: float, w_par_m_s: float, w_perp_m_s: float, cap_m_s: float,
                           floor_m_s: float = 0.5) -> float:
    """The airspeed the airframe made good, from the measured ground speed along the track (headway) and the
    estimated wind: the inverse of the model's V_G = sqrt(V_A^2 - W_perp^2) + W_par (paper, ground speed of an
    edge), V = sqrt((V_G - W_par)^2 + W_perp^2), within [floor_m_s, cap_m_s]; the cap without a measurement."""
    if not math.isfinite(headway_m_s):
        return float(cap_m_s)
    v = math.sqrt((headway_m_s - w_par_m_s) ** 2 + w_perp_m_s ** 2)
    return float(min(max(v, floor_m_s), cap_m_s))


def airspeed_as_flown_m_s(planning_v_a_m_s: float, headway_m_s: float, w_par_m_s: float, w_perp_m_s: float,
                          tol_frac: float = AS_FLOWN_TOL_FRAC) -> float | None:
    """The next decisions' V_A after a measured leg: the airspeed made good (:func:`effective_airspeed_m_s`)
    when it is more than ``tol_frac`` below the plan, else None (keep the plan; it is only ever lowered)."""
    v = effective_airspeed_m_s(headway_m_s, w_par_m_s, w_perp_m_s, planning_v_a_m_s)
    return v if math.isfinite(headway_m_s) and v < (1.0 - tol_frac) * planning_v_a_m_s else None
