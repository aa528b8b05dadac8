"""Fit the planner's power model to an airframe from measured energy (pure: arrays in, a fit out).

The planner's power model (:mod:`agent.core.energy`) is the Liu, Sengupta and Kurzhanskiy (ICUAS 2017)
shape L(V, m) scaled to the airframe by two numbers: ``hover_power_w`` (P at V = 0, body mass) and
``cruise_power_w`` (P_0 = P at V_A, body mass). Between them this module uses one linear blend of the shape,

    P(V, m) = L(V, m) [S_h (1 - f) + S_c f],   f = min(V / V_A, 1),

so P(0, m0) = S_h L(0, m0) = hover_power_w and P(V_A, m0) = S_c L(V_A, m0) = cruise_power_w. A *leg* is a
stretch of level flight with its air-speed samples (ground velocity minus the true wind) and its measured
battery energy; its model energy sum_i P(V_i, m) dt_i is linear in (S_h, S_c), fitted by least squares on
the relative error (each leg weighs the same whatever its length). ``fit_rel_error`` is the sample sd of
(E_model / E_actual - 1) over the legs: the power-model term of the uncertainty budget (DESIGN.md, "The
uncertainty budget", row power-model error).

:func:`fit_linear_family` is the generic form used on whole flights (``ewr bench energy`` on the DJI
Matrice 100 table): E = X beta, least squares on the relative error, with a seeded held-out split.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import numpy as np
import numpy.typing as npt

from agent.core.errors import InputError
from agent.core.params import ModelParams, PowerModelParams

WH_PER_J = 1.0 / 3600.0


@dataclasses.dataclass(frozen=True)
class PowerLeg:
    """One leg of level flight: sample times (s), air speed at each sample (m/s), mass, measured energy (Wh)."""

    t_s: np.ndarray
    v_air_m_s: np.ndarray
    mass_kg: float
    energy_wh: float
    label: str = ""

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0])


@dataclasses.dataclass(frozen=True)
class PowerFit:
    """The fitted scales, the planner keys they give and the per-leg error."""

    scale_hover: float
    scale_cruise: float
    hover_power_w: float          # [uav] hover_power_w for the airframe (body mass, V = 0)
    cruise_power_w: float         # [uav] cruise_power_w (P_0 at V_A, body mass)
    fit_rel_error: float          # sd of E_model / E_actual - 1 over the legs
    bias_rel: float               # mean of E_model / E_actual - 1 (0 up to rounding for a least-squares fit)
    worst_rel: float              # largest |E_model / E_actual - 1|
    legs: int
    hover_identified: bool        # False: the legs span too little air speed, one common scale was fitted
    v_air_min_m_s: float
    v_air_max_m_s: float
    rel_errors: tuple[float, ...]


def _liu(v: npt.ArrayLike, m: npt.ArrayLike, pw: PowerModelParams) -> np.ndarray | float:
    from agent.core.energy import liu_power_w

    return liu_power_w(v, m, pw)


def planner_power_w(v_air_m_s: npt.ArrayLike, mass_kg: float, scale_hover: float, scale_cruise: float,
                    params: ModelParams) -> np.ndarray:
    """P(V, m) of the blended planner model (module docstring)."""
    v = np.abs(np.asarray(v_air_m_s, dtype=float))
    f = np.minimum(v / params.uav.airspeed_m_s, 1.0)
    return _liu(v, mass_kg, params.power) * (scale_hover * (1.0 - f) + scale_cruise * f)


def _trap(t: np.ndarray, y: np.ndarray) -> float:
    return float(np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(t)))


def leg_features_wh(leg: PowerLeg, params: ModelParams) -> tuple[float, float]:
    """(hover part, cruise part) of the leg's model energy per unit scale: E_model = S_h a + S_c b."""
    t = np.asarray(leg.t_s, dtype=float)
    v = np.abs(np.asarray(leg.v_air_m_s, dtype=float))
    if t.ndim != 1 or t.shape != v.shape or t.size < 2 or np.any(np.diff(t) <= 0) or not np.all(np.isfinite(v)):
        raise InputError(f"power leg {leg.label!r}: need >= 2 samples, increasing times, finite air speeds")
    f = np.minimum(v / params.uav.airspeed_m_s, 1.0)
    lv = _liu(v, leg.mass_kg, params.power)
    return _trap(t, lv * (1.0 - f)) * WH_PER_J, _trap(t, lv * f) * WH_PER_J


def leg_model_energy_wh(leg: PowerLeg, fit: PowerFit, params: ModelParams) -> float:
    a, b = leg_features_wh(leg, params)
    return fit.scale_hover * a + fit.scale_cruise * b


def fit_power_legs(legs: list[PowerLeg], params: ModelParams | None = None, *, min_legs: int = 3,
                   min_hover_weight: float = 0.05) -> PowerFit:
    """Least-squares (S_h, S_c) on the relative leg energy error. If the hover part carries less than
    ``min_hover_weight`` of the model energy on every leg (all legs near V_A, or all hovering), the two are
    not separable and one common scale is fitted (``hover_identified`` False)."""
    params = params or ModelParams()
    if len(legs) < min_legs:
        raise InputError(f"power fit: {len(legs)} legs of level flight, need at least {min_legs}")
    feats = np.array([leg_features_wh(lg, params) for lg in legs])
    e = np.array([lg.energy_wh for lg in legs], dtype=float)
    if not np.all(np.isfinite(e)) or np.any(e <= 0.0):
        bad = [lg.label for lg in legs if not (math.isfinite(lg.energy_wh) and lg.energy_wh > 0)]
        raise InputError(f"power fit: legs {bad} have no positive measured energy")
    a = feats / e[:, None]                      # relative rows: (S_h a + S_c b) / E - 1
    share_h = feats[:, 0] / np.maximum(feats.sum(axis=1), 1e-12)
    hover_ok = bool(np.max(share_h) - np.min(share_h) >= min_hover_weight)
    if hover_ok:
        coef, *_ = np.linalg.lstsq(a, np.ones(len(legs)), rcond=None)
        sh, sc = float(coef[0]), float(coef[1])
        if sh <= 0.0 or sc <= 0.0:              # not physical: fall back to one scale
            hover_ok = False
    if not hover_ok:
        s = float(np.sum(a.sum(axis=1)) / np.sum(a.sum(axis=1) ** 2))
        sh = sc = s
    rel = (sh * feats[:, 0] + sc * feats[:, 1]) / e - 1.0
    m0 = params.uav.body_mass_kg
    v_all = np.concatenate([np.abs(np.asarray(lg.v_air_m_s, float)) for lg in legs])
    return PowerFit(
        scale_hover=sh, scale_cruise=sc, hover_power_w=float(sh * _liu(0.0, m0, params.power)),
        cruise_power_w=float(sc * _liu(params.uav.airspeed_m_s, m0, params.power)),
        fit_rel_error=float(np.std(rel, ddof=1)) if len(legs) > 1 else math.inf,
        bias_rel=float(np.mean(rel)), worst_rel=float(np.max(np.abs(rel))), legs=len(legs),
        hover_identified=hover_ok, v_air_min_m_s=float(np.min(v_all)), v_air_max_m_s=float(np.max(v_all)),
        rel_errors=tuple(float(x) for x in rel))


def model_offset_rel(fit_hover_w: float, fit_cruise_w: float, params: ModelParams) -> float:
    """How far the configured planner model is off the calibration: max over hover and cruise of
    |P_config / P_calibrated - 1|, with the configured model's own hover and cruise power at body mass (the
    model itself: without the power-model term's over-bound)."""
    from agent.core.energy import hover_power_w, power_terms

    params = dataclasses.replace(params, power=dataclasses.replace(params.power, model_error_rel=0.0))
    cruise = power_terms(params, 0.0).p_nominal_w
    hover = hover_power_w(params, 0.0)
    return float(max(abs(cruise / fit_cruise_w - 1.0), abs(hover / fit_hover_w - 1.0)))


# ------------------------------------------------------------------------------------------ whole flights
@dataclasses.dataclass(frozen=True)
class FamilyFit:
    """A linear energy family fitted on part of the flights and scored on the rest."""

    coef: tuple[float, ...]
    names: tuple[str, ...]
    train: int
    test: int
    test_median_rel: float        # median |E_model / E - 1| on the held-out flights
    test_worst_rel: float
    train_median_rel: float
    baseline_median_rel: float    # the same for E = the training mean (no model): how much the family explains


def fit_linear_family(x: np.ndarray, energy_wh: np.ndarray, names: Sequence[str], *, seed: int,
                      test_frac: float = 0.3) -> FamilyFit:
    """Least squares of E = X beta on the relative error over a seeded random train split; scored on the rest."""
    x = np.asarray(x, dtype=float)
    e = np.asarray(energy_wh, dtype=float)
    n = e.size
    if x.shape[0] != n or n < 10 or not (0.0 < test_frac < 1.0):
        raise InputError(f"family fit: {n} flights, X {x.shape}: need >= 10 rows matching, test_frac in (0, 1)")
    rng = np.random.default_rng(seed)
    idx = rng.permutation(n)
    n_test = max(1, int(round(test_frac * n)))
    test, train = idx[:n_test], idx[n_test:]
    coef, *_ = np.linalg.lstsq(x[train] / e[train, None], np.ones(train.size), rcond=None)
    rel = x @ coef / e - 1.0
    base = np.abs(np.mean(e[train]) / e[test] - 1.0)
    return FamilyFit(tuple(float(c) for c in coef), tuple(names), int(train.size), int(test.size),
                     float(np.median(np.abs(rel[test]))), float(np.max(np.abs(rel[test]))),
                     float(np.median(np.abs(rel[train]))), float(np.median(base)))


@dataclasses.dataclass(frozen=True)
class PowerCalibration:
    """configs/uav.toml ``[power_calibration]``, written by ``ewr calibrate --power``: what the airframe's
    power was measured to be, how well the model fits it, and how far off the configured model may be."""

    airframe: str = ""
    autopilot: str = ""             # the tlogs' autopilot (HEARTBEAT: "ardupilot", "px4"); "" = not recorded
    sources: tuple[str, ...] = ()
    legs: int = 0                   # 0: no calibration (the section absent)
    cruise_power_w: float = 0.0     # fitted P_0 at V_A, body mass
    hover_power_w: float = 0.0      # fitted hover power at body mass
    fit_rel_error: float = 0.0      # sd of per-leg E_model / E_actual - 1: the uncertainty budget's power-model term
    margin_rel: float = 0.05        # largest |configured / fitted - 1| the preflight accepts

    def __post_init__(self) -> None:
        from agent.core._validate import check, check_finite_range

        check(self.legs >= 0, "legs", f"{self.legs!r} must be >= 0")
        lo = 0.0 if self.legs == 0 else 1e-9       # legs 0: the empty (absent) section
        check_finite_range("cruise_power_w", self.cruise_power_w, lo, 1e5)
        check_finite_range("hover_power_w", self.hover_power_w, lo, 1e5)
        check_finite_range("fit_rel_error", self.fit_rel_error, 0.0, 10.0)
        check_finite_range("margin_rel", self.margin_rel, 0.0, 10.0)
