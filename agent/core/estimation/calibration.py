"""Drag-channel calibration: fit the airframe's drag coefficients from recorded flight telemetry.

The estimator's drag channel (:mod:`agent.core.estimation.estimator`) models the horizontal motion as
``dv/dt = f - D(v - W)``, ``D(x) = (mcoef + rho |x| / (2 B)) x``, with f the specific force of the tilted
thrust from ATTITUDE (:func:`~agent.core.estimation.estimator.attitude_specific_force`). The coefficients
belong to one airframe; this module fits them from a flight of that airframe:

- **Samples** (:func:`drag_samples`): at each ground-velocity time t (GLOBAL_POSITION_INT), over the window
  [t - h, t + h]: the ground acceleration ``a = (v(t + h) - v(t - h)) / 2h`` and the mean specific force f
  of the attitude samples in it; kept only in quasi-steady flight (height >= ``min_alt_m``,
  ``|a| <= max_accel_m_s2``, ``|v_down| <= max_climb_m_s``), where the drag acceleration is
  ``f - a = D(v - W)``.
- **Wind** of the calibration flight: known (``wind_ne``: a SITL run's SIM_WIND_*, a calm day's 0, a
  mast nearby), per sample (an independent reference), or fitted jointly as one constant vector
  (it is observable when the flight holds several headings relative to the wind).
- **Fit** (:func:`fit_drag`): nonlinear least squares on both axes (scipy), ``mcoef > 0``, the quadratic
  term ``c = rho / (2 B) >= 0`` (``quadratic=False``: c = 0). Reported: the coefficients, the residual
  RMS (m/s^2) and as the equivalent air-speed error (residual / dD/d|x|), the air-speed range covered, and
  ``coef_rel_sigma``: the systematic relative error of D left after the fit, the RMS over air-speed bins of
  the bin's mean relative residual along the air velocity, floor ``min_rel_sigma`` = 0.05 (one flight
  cannot show the flight-to-flight spread: on the five recorded ArduCopter SITL flights the fitted drag at
  10 m/s spans 4.8-5.4 m/s^2, +-6 %); ``accel_noise_m2_s3``, the white specific-force density that
  explains the residual (rms^2 times the averaging window), floor 0.0005.

Pure: arrays in, a :class:`DragFit` out (the tlog adapter and ``ewr calibrate`` do the I/O).
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING, Sequence

import numpy as np
import numpy.typing as npt
from scipy.optimize import least_squares

from agent.core.errors import InputError
from agent.core.estimation.estimator import attitude_specific_force

if TYPE_CHECKING:
    from agent.core.estimation.params import DragParams

AIR_DENSITY_KG_M3 = 1.225


@dataclasses.dataclass(frozen=True)
class DragSamples:
    """Quasi-steady samples: time, ground velocity (n, e), drag acceleration ``f - a`` (n, e), m/s and m/s^2."""

    t_s: np.ndarray
    vn_m_s: np.ndarray
    ve_m_s: np.ndarray
    dn_m_s2: np.ndarray
    de_m_s2: np.ndarray
    candidates: int                 # samples before the steadiness filter
    window_s: float = 1.0           # averaging window of f and a (2 h)

    def __len__(self) -> int:
        return int(self.t_s.size)


@dataclasses.dataclass(frozen=True)
class DragFit:
    """The fitted drag model of one airframe and how well it fits."""

    mcoef_per_s: float
    bcoef_kg_m2: float              # 0 = no quadratic term
    quad_per_m: float               # c = rho / (2 B), 1/m
    wind_n_m_s: float               # the calibration flight's wind (given or fitted)
    wind_e_m_s: float
    wind_fitted: bool
    samples: int
    candidates: int
    residual_rms_m_s2: float        # RMS of the per-axis residual of f - a - D(v - W)
    residual_air_m_s: float         # the same as an air-speed error: residual / dD/d|x| at the mean air speed
    coef_rel_sigma: float           # systematic relative error of D after the fit (RMS of binned mean residual)
    accel_noise_m2_s3: float        # white unmodelled specific force matching the residual: rms^2 * window
    air_speed_min_m_s: float
    air_speed_max_m_s: float
    bins: tuple[tuple[float, int, float], ...]   # (air speed bin centre, samples, mean relative residual)
    wind_se_m_s: float = 0.0        # standard error of the fitted wind (0 when given)

    def drag_m_s2(self, air_speed_m_s: float) -> float:
        """|D| at an air speed."""
        return (self.mcoef_per_s + self.quad_per_m * air_speed_m_s) * air_speed_m_s

    def drag_params(self, airframe: str) -> DragParams:
        """The estimator's :class:`~agent.core.estimation.params.DragParams` for this fit (enabled)."""
        from agent.core.estimation.params import DragParams

        return DragParams(enabled=True, airframe=airframe, mcoef_per_s=self.mcoef_per_s, bcoef_kg_m2=self.bcoef_kg_m2,
                          coef_rel_sigma=min(self.coef_rel_sigma, 1.0), accel_noise_m2_s3=self.accel_noise_m2_s3)

    def toml_section(self, airframe: str) -> str:
        """The [drag] section of configs/estimator.toml for this fit (enabled, with its source)."""
        src = airframe.replace("\\", "/").replace('"', "'")
        return "\n".join((
            "[drag]",
            f"# fitted by `ewr calibrate`: {self.samples} quasi-steady samples, air speed "
            f"{self.air_speed_min_m_s:.1f}-{self.air_speed_max_m_s:.1f} m/s, residual {self.residual_rms_m_s2:.3f} m/s^2 "
            f"(~{self.residual_air_m_s:.2f} m/s of air speed)",
            f"# calibration wind {'fitted' if self.wind_fitted else 'given'}: north {_z(self.wind_n_m_s):.2f}, "
            f"east {_z(self.wind_e_m_s):.2f} m/s (toward)",
            "enabled = true",
            f'airframe = "{src}"',
            f"mcoef_per_s = {self.mcoef_per_s:.4f}",
            f"bcoef_kg_m2 = {self.bcoef_kg_m2:.3f}" + ("" if self.bcoef_kg_m2 else "                 # no quadratic term"),
            f"coef_rel_sigma = {self.coef_rel_sigma:.3f}",
            f"accel_noise_m2_s3 = {self.accel_noise_m2_s3:.4f}",
            "",
        ))


def _z(x: float) -> float:
    """x, with a rounding-size value printed as 0 (not -0.00)."""
    return 0.0 if abs(x) < 0.005 else x


def _mean_in_windows(t: np.ndarray, x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean of x over samples with lo < t <= hi (cumulative sums; t sorted) and the sample count."""
    cs = np.concatenate(([0.0], np.cumsum(x)))
    i0 = np.searchsorted(t, lo, side="right")
    i1 = np.searchsorted(t, hi, side="right")
    n = i1 - i0
    with np.errstate(invalid="ignore", divide="ignore"):
        return (cs[i1] - cs[i0]) / n, n


def drag_samples(pos_t_s: npt.ArrayLike, vn_m_s: npt.ArrayLike, ve_m_s: npt.ArrayLike, vd_m_s: npt.ArrayLike,
                 alt_rel_m: npt.ArrayLike, att_t_s: npt.ArrayLike, roll_rad: Sequence[float] | np.ndarray,
                 pitch_rad: Sequence[float] | np.ndarray, yaw_rad: Sequence[float] | np.ndarray, *,
                 half_window_s: float = 0.5, min_alt_m: float = 5.0, max_accel_m_s2: float = 0.3,
                 max_climb_m_s: float = 0.3) -> DragSamples:
    """Quasi-steady samples of the drag acceleration ``f - a`` (see the module docstring); times in one base."""
    pt = np.asarray(pos_t_s, float)
    vn, ve, vd, alt = (np.asarray(x, float) for x in (vn_m_s, ve_m_s, vd_m_s, alt_rel_m))
    at = np.asarray(att_t_s, float)
    if pt.size < 3 or at.size < 3:
        raise InputError(f"drag calibration: too few samples ({pt.size} velocity, {at.size} attitude)")
    for name, arr, ref in (("velocity", (vn, ve, vd, alt), pt), ("attitude", (roll_rad, pitch_rad, yaw_rad), at)):
        if any(np.shape(a) != ref.shape for a in arr):
            raise InputError(f"drag calibration: {name} arrays differ in length")
    if np.any(np.diff(pt) <= 0.0) or np.any(np.diff(at) <= 0.0):
        raise InputError("drag calibration: times must increase strictly (one time base per call)")
    f = np.array([attitude_specific_force(r, p, y) for r, p, y in zip(roll_rad, pitch_rad, yaw_rad)]).reshape(-1, 2)
    h = half_window_s
    lo, hi = pt - h, pt + h
    fn, n = _mean_in_windows(at, f[:, 0], lo, hi)
    fe, _ = _mean_in_windows(at, f[:, 1], lo, hi)
    van = np.interp(hi, pt, vn) - np.interp(lo, pt, vn)
    vae = np.interp(hi, pt, ve) - np.interp(lo, pt, ve)
    an, ae = van / (2 * h), vae / (2 * h)
    inside = (lo >= pt[0]) & (hi <= pt[-1]) & (n >= 2)
    cand = inside & (alt >= min_alt_m)
    ok = cand & (np.hypot(an, ae) <= max_accel_m_s2) & (np.abs(vd) <= max_climb_m_s)
    ok &= np.isfinite(fn) & np.isfinite(fe)
    return DragSamples(pt[ok], vn[ok], ve[ok], (fn - an)[ok], (fe - ae)[ok], int(cand.sum()), 2.0 * h)


def concat_samples(parts: list[DragSamples]) -> DragSamples:
    """Several segments (boots, flights) into one sample set."""
    if not parts:
        raise InputError("drag calibration: no samples")
    cat = [np.concatenate([getattr(p, k) for p in parts]) for k in ("t_s", "vn_m_s", "ve_m_s", "dn_m_s2", "de_m_s2")]
    return DragSamples(cat[0], cat[1], cat[2], cat[3], cat[4], sum(p.candidates for p in parts), parts[0].window_s)


def fit_drag(s: DragSamples, wind_ne: npt.ArrayLike | None = None, *, quadratic: bool = True,
             air_density_kg_m3: float = AIR_DENSITY_KG_M3,
             min_samples: int = 50, min_rel_sigma: float = 0.05, min_accel_noise_m2_s3: float = 0.0005, bin_m_s: float = 2.0, corr_samples: int = 10,
             max_wind_se_m_s: float = 0.5, cell_m_s: float = 2.0, cell_min_samples: int = 20) -> DragFit:
    """Fit ``f - a = (mcoef + c |x|) x``, ``x = v - W`` (see the module docstring).

    ``wind_ne``: (north, east) m/s TOWARD, or per-sample arrays of shape (n, 2), or None to fit one
    constant wind with the coefficients; then its standard error (counting ``corr_samples`` consecutive
    samples as one) must be at most ``max_wind_se_m_s``, else the flight cannot separate wind from drag
    (one heading) and this raises InputError. The flight must also hold enough distinct conditions:
    ground velocities in ``cell_m_s`` cells with ``cell_min_samples`` steady samples each, at least
    (parameters // 2 + 1) of them (each gives two equations)."""
    n = len(s)
    if n < min_samples:
        raise InputError(f"drag calibration: {n} quasi-steady samples in flight (of {s.candidates} airborne), "
                         f"need at least {min_samples}: fly straight legs at several speeds")
    v = np.column_stack((s.vn_m_s, s.ve_m_s))
    d = np.column_stack((s.dn_m_s2, s.de_m_s2))
    fit_wind = wind_ne is None
    if not fit_wind:
        w = np.broadcast_to(np.asarray(wind_ne, float), (n, 2))
        if not np.all(np.isfinite(w)):
            raise InputError("drag calibration: the reference wind is not finite")

    def model(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        m, c = p[0], (p[1] if quadratic else 0.0)
        ww = p[-2:] if fit_wind else w
        x = v - ww
        sp = np.hypot(x[:, 0], x[:, 1])
        return (m + c * sp)[:, None] * x, x, sp

    def resid(p: np.ndarray) -> np.ndarray:
        dm, _, _ = model(p)
        return (d - dm).ravel()

    n_par = 1 + int(quadratic) + 2 * int(fit_wind)
    cells = np.floor(v / cell_m_s).astype(np.int64)
    _, counts = np.unique(cells, axis=0, return_counts=True)
    n_cond = int(np.sum(counts >= cell_min_samples))
    if n_cond < n_par // 2 + 1:              # each condition gives 2 equations; keep one condition spare
        raise InputError(f"drag calibration: the flight holds {n_cond} distinct ground velocities "
                         f"({cell_m_s:g} m/s cells with >= {cell_min_samples} steady samples), too few for "
                         f"{n_par} parameters (need {n_par // 2 + 1}): fly more headings and speeds"
                         + ("" if not fit_wind else ", or give the calibration wind (--wind-from-deg/--wind-speed-m-s)"))
    p0 = [0.2] + ([0.01] if quadratic else [])
    lo = [1e-4] + ([0.0] if quadratic else [])
    hi = [10.0] + ([1.0] if quadratic else [])
    if fit_wind:
        p0 += [0.0, 0.0]
        lo += [-60.0, -60.0]
        hi += [60.0, 60.0]
    sol = least_squares(resid, p0, bounds=(lo, hi), method="trf", x_scale="jac")
    p = sol.x
    # parameter standard errors; consecutive samples are correlated (10 Hz, ~1 s of smoothing and lag),
    # so the residual variance counts one independent sample per ``corr_samples``
    jtj = sol.jac.T @ sol.jac
    s2 = float(np.mean(sol.fun ** 2)) * corr_samples
    try:
        se = np.sqrt(np.clip(np.diag(np.linalg.pinv(jtj)) * s2, 0.0, None))
    except np.linalg.LinAlgError:
        se = np.full(len(p), np.inf)
    if fit_wind and not float(np.hypot(se[-2], se[-1])) <= max_wind_se_m_s:
        raise InputError(f"drag calibration: the flight's wind cannot be told from the drag (standard error "
                         f"{float(np.hypot(se[-2], se[-1])):.2f} m/s > {max_wind_se_m_s} m/s): fly several headings, "
                         f"or give the calibration wind (--wind-from-deg/--wind-speed-m-s)")
    m, c = float(p[0]), float(p[1]) if quadratic else 0.0
    dm, x, sp = model(p)
    r = d - dm
    rms = float(np.sqrt(np.mean(r * r)))
    u = x / np.maximum(sp, 1e-9)[:, None]
    par = np.einsum("ij,ij->i", r, u)                       # residual along the air velocity
    mag = (m + c * sp) * sp
    bins = []
    if sp.size:
        edges = np.arange(0.0, sp.max() + bin_m_s, bin_m_s)
        for a, b in zip(edges[:-1], edges[1:]):
            k = (sp >= a) & (sp < b) & (sp >= 1.0)
            if k.sum() >= 20:
                bins.append((0.5 * (a + b), int(k.sum()), float(np.mean(par[k]) / np.mean(mag[k]))))
    rel = math.sqrt(sum(b[2] ** 2 for b in bins) / len(bins)) if bins else 1.0
    slope = m + 2.0 * c * float(np.mean(sp))
    wn, we = (float(p[-2]), float(p[-1])) if fit_wind else (float(np.mean(w[:, 0])), float(np.mean(w[:, 1])))
    return DragFit(mcoef_per_s=m, bcoef_kg_m2=(air_density_kg_m3 / (2.0 * c)) if c > 1e-6 else 0.0,
                   quad_per_m=c if c > 1e-6 else 0.0, wind_n_m_s=wn, wind_e_m_s=we, wind_fitted=fit_wind, samples=n,
                   candidates=s.candidates, residual_rms_m_s2=rms, residual_air_m_s=rms / slope,
                   coef_rel_sigma=max(rel, min_rel_sigma),
                   accel_noise_m2_s3=max(rms * rms * s.window_s, min_accel_noise_m2_s3), air_speed_min_m_s=float(sp.min()),
                   air_speed_max_m_s=float(sp.max()), bins=tuple(bins),
                   wind_se_m_s=float(np.hypot(se[-2], se[-1])) if fit_wind else 0.0)
