"""Edge energy, its wind sensitivity, the uncertainty penalty and the adaptive margin.

Power model (Liu, Sengupta and Kurzhanskiy, "A power consumption model for multi-rotor small
unmanned aircraft systems", ICUAS 2017), with its published fitted coefficients:

    P_liu(V, m) = (c1 + c2) [(m g - c5 (V cos a)^2)^2 + (c4 V^2)^2]^(3/4) + c4 V^3,   c1 = k1 / k2

which gives ~175 W at 12 m/s for a 1.5 kg airframe and ~350 W with 1 kg of payload. The planner
uses a calibrated simplification of it, the paper's eq. (edge_energy):

    E_t(e) = l / V_G * (P_0 + P_par + P_perp + P_load)

- P_0: nominal cruise power (paper: 180 W); the model is scaled by s = P_0 / P_liu(V_A, m_body).
- P_load = s (P_liu(V_A, m_body + m_load) - P_liu(V_A, m_body)).
- P_par, P_perp: at constant airspeed the steady power is the same in any wind; what wind adds is
  the power of riding out its turbulence. Taking the expected value of P over zero-mean air-speed
  fluctuations of intensity I |W_par| along and I |W_perp| across the track (second-order Taylor
  expansion of P(|V_air|) at V_A) gives
      P_par  = 1/2 s P''(V_A) (I W_par)^2,     P_perp = 1/2 s max(P'(V_A) / V_A, 0) (I W_perp)^2
  (the across-track curvature of |V_air| is 1 / V_A). I follows MIL-F-8785C low-altitude turbulence.

Wind uncertainty: the claimed set of an edge is the disk |W - W_hat| <= eps_W. E is convex in the
wind over the flyable set (P is a convex quadratic, 1/V_G is convex because V_G is concave and
positive; tests/agent/core/test_energy.py checks the Hessian), so its maximum over any convex polygon
is at a vertex. The disk lies inside the circumscribed regular ``POLY_N``-gon (vertex radius
eps_W / cos(pi / POLY_N)), hence

    dE_W(t, e) = max_j E(W_hat + eps_W R v_j) - E(W_hat),   R = 1 / cos(pi / POLY_N)

bounds E(W) - E(W_hat) for every W in the disk (and |E(W) - E(W_hat)| too: by convexity the drop
toward -d is at most the rise toward +d). It is exact up to the polygon's radius over-bound R - 1
(3.5 % of eps_W at POLY_N = 12); the property test checks it against dense sampling of the disk.
``L_E = dE_W / eps_W`` is the bound's slope (the paper's local Lipschitz constant, eq.
wind_energy_error_bound, now the exact secant slope instead of a gradient bound). The slowest ground
speed over the disk is bounded by the slowest vertex (V_G is concave: its minimum over the polygon is
at a vertex). Where a vertex is unflyable (crosswind >= V_A or no headway) dE_W is infinite.

Power-model error (the budget's power-model term, counted once): every power above, cruise, load, wind and
hover, is multiplied by 1 + ``PowerModelParams.model_error_rel`` (z times the calibration's per-leg fit error;
0 uncalibrated), so each edge, the drop hover and every return are priced with the same over-bound.

sigma_E = |grad_E(W_hat)| sigma_W with sigma_W = eps_W / k (k from the chi-square confidence).
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING, Sequence

import numpy as np
import numpy.typing as npt

from agent.core.params import ModelParams, PowerModelParams
from agent.core.wind import decompose, ground_speed_m_s

if TYPE_CHECKING:
    from agent.core.graph import CompiledGraph, EdgeWind

WH_PER_J = 1.0 / 3600.0


def liu_power_w(v_air_m_s: npt.ArrayLike, mass_kg: npt.ArrayLike, p: PowerModelParams | None = None
                ) -> np.ndarray | float:
    """Electrical power (W) of a multirotor at air-relative speed ``v_air_m_s`` and total mass ``mass_kg``."""
    p = p or PowerModelParams()
    v = np.asarray(v_air_m_s, dtype=float)
    m = np.asarray(mass_kg, dtype=float)
    c1 = p.k1 / p.k2
    vc = v * math.cos(math.radians(p.pitch_deg))
    thrust_term = np.square(m * p.gravity_m_s2 - p.c5 * vc * vc) + np.square(p.c4 * v * v)
    out = (c1 + p.c2) * thrust_term ** 0.75 + p.c4 * v ** 3
    return float(out) if out.ndim == 0 else out


@dataclasses.dataclass(frozen=True)
class PowerTerms:
    """Per-payload constants of the planner's power model: P = p_nominal_w + a_par W_par^2 + a_perp W_perp^2."""

    payload_kg: float
    p_nominal_w: float      # P_0 + P_load
    p_load_w: float         # P_load alone
    a_par_w_per_m2s2: float
    a_perp_w_per_m2s2: float


def _memo(params: ModelParams) -> dict:
    """Per-params-object memo (hashing the nested frozen dataclasses on every call costs more than the work)."""
    memo = params.__dict__.get("_ewr_memo")
    if memo is None:
        memo = {}
        object.__setattr__(params, "_ewr_memo", memo)
    return memo


def power_terms(params: ModelParams, payload_kg: float) -> PowerTerms:
    """Constants of eq. (edge_energy) for one payload mass (calibrated Liu et al. 2017 model)."""
    memo = _memo(params)
    key = ("terms", float(payload_kg))
    if key not in memo:
        memo[key] = _power_terms(params, payload_kg)
    return memo[key]


def _power_terms(params: ModelParams, payload_kg: float) -> PowerTerms:
    u, pw = params.uav, params.power
    va, m0 = u.airspeed_m_s, u.body_mass_kg
    p_body = liu_power_w(va, m0, pw)
    scale = u.cruise_power_w / p_body if pw.calibrate_to_cruise_power else 1.0
    p0 = u.cruise_power_w if pw.calibrate_to_cruise_power else p_body
    m = m0 + payload_kg
    p_load = scale * (liu_power_w(va, m, pw) - p_body)
    h = 1e-3 * va
    p_plus, p_mid, p_minus = (liu_power_w(va + h, m, pw), liu_power_w(va, m, pw), liu_power_w(va - h, m, pw))
    d1 = (p_plus - p_minus) / (2 * h)
    d2 = (p_plus - 2 * p_mid + p_minus) / (h * h)
    i2 = pw.turbulence_intensity ** 2
    k = 1.0 + pw.model_error_rel          # the power-model term (module docstring)
    return PowerTerms(
        payload_kg=float(payload_kg),
        p_nominal_w=float(k * (p0 + p_load)),
        p_load_w=float(k * p_load),
        a_par_w_per_m2s2=float(k * 0.5 * scale * max(d2, 0.0) * i2),
        a_perp_w_per_m2s2=float(k * 0.5 * scale * max(d1 / va, 0.0) * i2),
    )


def hover_power_w(params: ModelParams, payload_kg: float) -> float:
    """Power to hover (waiting for the truck), from the same calibrated model at V = 0."""
    memo = _memo(params)
    key = ("hover", float(payload_kg))
    if key not in memo:
        memo[key] = _hover_power_w(params, payload_kg)
    return memo[key]


def _hover_power_w(params: ModelParams, payload_kg: float) -> float:
    u, pw = params.uav, params.power
    k = 1.0 + pw.model_error_rel          # the power-model term (module docstring)
    if u.hover_power_w > 0:
        return k * u.hover_power_w * liu_power_w(0.0, u.body_mass_kg + payload_kg, pw) / liu_power_w(0.0, u.body_mass_kg, pw)
    p_body = liu_power_w(u.airspeed_m_s, u.body_mass_kg, pw)
    scale = u.cruise_power_w / p_body if pw.calibrate_to_cruise_power else 1.0
    return float(k * scale * liu_power_w(0.0, u.body_mass_kg + payload_kg, pw))


POLY_N = 12                                   # vertices of the circumscribed polygon of the eps_W disk
POLY_R = 1.0 / math.cos(math.pi / POLY_N)     # vertex radius / disk radius (1.0353 at 12)
POLY_COS = np.cos(2.0 * math.pi * np.arange(POLY_N) / POLY_N)  # vertex directions in the (par, perp) frame
POLY_SIN = np.sin(2.0 * math.pi * np.arange(POLY_N) / POLY_N)


def hover_coefficients(params: ModelParams, payload_kg: float) -> tuple[float, float, float, float, float]:
    """(K, m g, c5 cos^2 a, c4, S) of the hover power in wind, P_h(V) = K [(m g - c5 cos^2 a V^2)^2 +
    (c4 V^2)^2]^(3/4) + S V^3: the calibrated Liu et al. model at air speed V = |W| (holding position in
    wind W is flying at air speed |W|); P_h(0) = :func:`hover_power_w`."""
    memo = _memo(params)
    key = ("hover_coef", float(payload_kg))
    if key not in memo:
        u, pw = params.uav, params.power
        if u.hover_power_w > 0:
            scale = u.hover_power_w / liu_power_w(0.0, u.body_mass_kg, pw)
        else:
            scale = u.cruise_power_w / liu_power_w(u.airspeed_m_s, u.body_mass_kg, pw) \
                if pw.calibrate_to_cruise_power else 1.0
        cos_a = math.cos(math.radians(pw.pitch_deg))
        scale *= 1.0 + pw.model_error_rel     # the power-model term (module docstring)
        memo[key] = (scale * (pw.k1 / pw.k2 + pw.c2), (u.body_mass_kg + payload_kg) * pw.gravity_m_s2,
                     pw.c5 * cos_a * cos_a, pw.c4, scale * pw.c4)
    return memo[key]


def hover_power_wind_w(coef: Sequence[float], v_air_m_s: npt.ArrayLike) -> np.ndarray:
    """P_h(V) from :func:`hover_coefficients` (vectorized over V)."""
    k, mg, c5, c4, s4 = coef
    v = np.asarray(v_air_m_s, dtype=float)
    v2 = v * v
    t = (mg - c5 * v2) ** 2 + (c4 * v2) ** 2
    return k * t ** 0.75 + s4 * v2 * v


def hover_bound_w(graph: CompiledGraph, wind: EdgeWind, params: ModelParams, payload_kg: float, nodes: npt.ArrayLike
                  ) -> np.ndarray:
    """Upper bound of the hover power at each node over the eps disks of its in-edges' wind: P_h has one
    minimum in V (tests/agent/core/test_energy.py), so over |W| in [|W_hat| - eps, |W_hat| + eps] its
    maximum is at an end. A node without in-edges gets still-air hover."""
    coef = hover_coefficients(params, payload_kg)
    nodes = np.atleast_1d(np.asarray(nodes, dtype=np.int64))
    speed = np.hypot(wind.mean_ne_m_s[:, 0], wind.mean_ne_m_s[:, 1])
    eps = np.asarray(wind.eps_m_s, dtype=float)
    out = np.empty(nodes.size)
    p0 = float(hover_power_wind_w(coef, 0.0))
    for i, v in enumerate(nodes.tolist()):
        k = np.flatnonzero(graph.dst == v)
        if k.size == 0:
            out[i] = p0
            continue
        # over the union of the intervals the maximum is at its lowest or highest end (one minimum in V)
        lo = hover_power_wind_w(coef, float(np.min(np.maximum(speed[k] - eps[k], 0.0))))
        hi = hover_power_wind_w(coef, float(np.max(speed[k] + eps[k])))
        out[i] = float(max(lo, hi))
    return out


@dataclasses.dataclass
class EdgeEnergy:
    """Vectorized outputs of eq. (edge_energy) and its sensitivity, one entry per edge."""

    energy_wh: np.ndarray          # E_t(e); inf where the edge is not flyable at the estimate
    ground_speed_m_s: np.ndarray   # V_G at the estimate (NaN where no crab solution)
    grad_norm_wh_per_m_s: np.ndarray  # |dE/dW| at the estimate
    lipschitz_wh_per_m_s: np.ndarray  # L_E = dE_W / eps_W, the bound's slope (0 at eps 0); inf where not certifiable
    w_par_m_s: np.ndarray
    w_perp_m_s: np.ndarray
    ground_speed_min_m_s: np.ndarray  # slowest V_G over the eps disk (0 where not certifiable)
    de_w_wh: np.ndarray            # dE_W = max over the polygon's vertices of E, minus E(W_hat)


def edge_energy(length_m: np.ndarray, unit_ne: np.ndarray, wind_ne_m_s: np.ndarray, eps_m_s: np.ndarray | float,
                terms: PowerTerms, airspeed_m_s: float, min_ground_speed_m_s: float) -> EdgeEnergy:
    """E_t(e) = l / V_G (P_0 + P_par + P_perp + P_load) with dE/dW and the Lipschitz bound L_E (eq. 11)."""
    length = np.asarray(length_m, dtype=float)
    eps = np.broadcast_to(np.asarray(eps_m_s, dtype=float), length.shape)
    w_par, w_perp = decompose(wind_ne_m_s, unit_ne)
    va = airspeed_m_s
    vg = ground_speed_m_s(w_par, w_perp, va)
    a_par, a_perp = terms.a_par_w_per_m2s2, terms.a_perp_w_per_m2s2
    power = terms.p_nominal_w + a_par * w_par * w_par + a_perp * w_perp * w_perp
    with np.errstate(invalid="ignore", divide="ignore"):
        flyable = np.isfinite(vg) & (vg > min_ground_speed_m_s) & (np.abs(w_perp) < va)
        vg_safe = np.where(flyable, vg, 1.0)
        lwh = length * WH_PER_J
        energy = np.where(flyable, lwh * power / vg_safe, np.inf)
        root = np.sqrt(np.maximum(va * va - w_perp * w_perp, 1e-12))
        g_par = lwh * (2 * a_par * w_par / vg_safe - power / (vg_safe * vg_safe))
        g_perp = lwh * (2 * a_perp * w_perp / vg_safe + power * w_perp / (vg_safe * vg_safe * root))
        grad = np.where(flyable, np.hypot(g_par, g_perp), np.inf)
        # Worst case over the eps disk: the vertices of its circumscribed regular polygon.
        r = eps * POLY_R
        e_max = np.where(flyable, energy, np.inf)
        vmin = np.where(flyable, vg, 0.0)
        ok = flyable.copy()
        for j in range(POLY_N):
            wp = w_par + r * POLY_COS[j]
            wq = w_perp + r * POLY_SIN[j]
            rad_j = va * va - wq * wq
            vg_j = np.sqrt(np.maximum(rad_j, 0.0)) + wp
            ok &= (np.abs(wq) < va) & (vg_j > 0.0)
            vg_js = np.where(ok, vg_j, 1.0)
            e_j = lwh * (terms.p_nominal_w + a_par * wp * wp + a_perp * wq * wq) / vg_js
            e_max = np.maximum(e_max, e_j)
            vmin = np.minimum(vmin, vg_j)
        de_w = np.where(eps == 0.0, np.where(flyable, 0.0, np.inf), np.where(ok, e_max - energy, np.inf))
        ok &= eps >= 0.0
        lip = np.where(ok, np.where(eps > 0.0, de_w / np.where(eps > 0.0, eps, 1.0), 0.0), np.inf)
    return EdgeEnergy(energy, vg, grad, lip, w_par, w_perp, np.where(ok, vmin, 0.0), de_w)


def shared_path_bound_wh(length_m: npt.ArrayLike, unit_ne: npt.ArrayLike, wind_ne_m_s: npt.ArrayLike,
                         eps_m_s: npt.ArrayLike, eps_shared_m_s: float,
                         groups: Sequence[tuple[npt.ArrayLike, PowerTerms]], airspeed_m_s: float) -> float:
    """Worst case of a path's energy sum under the structured claim: one error d with |d| <= eps_shared
    common to every edge, plus each edge's own deviation of radius eps_e - eps_shared.

    ``groups``: [(edge ids, PowerTerms)], e.g. the outbound part loaded and the return empty. For fixed d
    the sum of per-edge maxima over their own disks is convex in d (a sum of maxima of convex functions),
    so its maximum over d's disk is at a vertex of d's circumscribed polygon; each edge's own maximum is at
    a vertex of its own polygon. Sound; the numpy reference of :func:`agent.core.kernels.shared_route_need`.
    inf if any vertex is unflyable."""
    length = np.asarray(length_m, dtype=float)
    unit = np.asarray(unit_ne, dtype=float)
    wind = np.asarray(wind_ne_m_s, dtype=float)
    eps = np.asarray(eps_m_s, dtype=float)
    va = airspeed_m_s
    worst = -np.inf
    for j in range(POLY_N):
        d = eps_shared_m_s * POLY_R * np.array([POLY_COS[j], POLY_SIN[j]])
        tot = 0.0
        for edges, terms in groups:
            edges = np.asarray(edges, dtype=np.int64)
            if edges.size == 0:
                continue
            w_par, w_perp = decompose(wind[edges] + d[None, :], unit[edges])
            rr = np.maximum(eps[edges] - eps_shared_m_s, 0.0) * POLY_R
            e_max = np.full(edges.size, -np.inf)
            for k in range(POLY_N):
                wp = w_par + rr * POLY_COS[k]
                wq = w_perp + rr * POLY_SIN[k]
                rad = va * va - wq * wq
                vg = np.sqrt(np.maximum(rad, 0.0)) + wp
                if not np.all((rad > 0.0) & (vg > 0.0)):
                    return math.inf
                e_k = length[edges] * WH_PER_J * (terms.p_nominal_w + terms.a_par_w_per_m2s2 * wp * wp
                                                  + terms.a_perp_w_per_m2s2 * wq * wq) / vg
                e_max = np.maximum(e_max, e_k)
            tot += float(np.sum(e_max))
        worst = max(worst, tot)
    return float(worst)


def uncertainty_penalty(eps_m_s: npt.ArrayLike, tau_s: npt.ArrayLike, wind_ne_m_s: npt.ArrayLike,
                        prev_wind_ne_m_s: npt.ArrayLike, beta_w: float, beta_tau: float, beta_g: float) -> np.ndarray:
    """U_t(e) = beta_W eps_W + beta_tau tau_e + beta_g |W_t - W_t-| (paper eq. wind_uncertainty_penalty), in Wh."""
    jump = np.linalg.norm(np.asarray(wind_ne_m_s, float) - np.asarray(prev_wind_ne_m_s, float), axis=-1)
    return beta_w * np.asarray(eps_m_s, float) + beta_tau * np.asarray(tau_s, float) + beta_g * jump


def adaptive_margin_wh(reserve_wh: float, sigma_e_wh: npt.ArrayLike, soc_error_wh: float, rho_phase: float,
                       alpha_w: float, alpha_b: float, alpha_p_wh: float) -> np.ndarray:
    """E_safe(t, e) = E_res + alpha_w sigma_E + alpha_b dE_soc + alpha_p rho_phase (paper eq. adaptive_margin).
    With alpha_w = 0 the sigma term is 0 also on an unflyable edge (sigma_E = inf), not 0 * inf = nan."""
    sig = np.asarray(sigma_e_wh, float)
    w_term = alpha_w * sig if alpha_w != 0.0 else np.zeros_like(sig)
    return reserve_wh + w_term + alpha_b * soc_error_wh + alpha_p_wh * rho_phase


def feasibility_margin_wh(e_rem_wh: npt.ArrayLike, e_edge_wh: npt.ArrayLike, e_ret_wh: npt.ArrayLike,
                          e_safe_wh: npt.ArrayLike, de_w_wh: npt.ArrayLike) -> np.ndarray:
    """E_rem - E_t(e) - E_ret(u) - E_safe(t, e) - dE_W(t, e): the decision rule, and the summand of M_min."""
    return (np.asarray(e_rem_wh, float) - np.asarray(e_edge_wh, float) - np.asarray(e_ret_wh, float)
            - np.asarray(e_safe_wh, float) - np.asarray(de_w_wh, float))
