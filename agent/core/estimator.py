"""Onboard wind estimator: a 2-state Kalman filter (filterpy) on MAVLink telemetry.

What the planner sees of the wind comes from here: the mean, the covariance, eps_W (the radius of the
``confidence`` ellipse, growing with staleness) and tau (age of the last accepted update plus the known
sensing delay). Pure: time is an argument of every call; no clocks, I/O or logging.

**State** x = (W_north, W_east), m/s, the horizontal wind the air moves TOWARD, at the vehicle. No slow
term: the one a drag-based estimator could carry (a drag-coefficient scale) is only observable against
an independent wind reference while the air velocity changes direction; the coefficient is configured
(calibrated offline from logs, as PX4 users do for EKF2_MCOEF) and its uncertainty enters the drag
measurement's noise along the air velocity instead (``[drag] coef_rel_sigma``).

**Process model**: random walk, W' = w, w white with spectral density
``q = q0 + k |W_hat|^2`` ((m/s)^2/s, per axis): a floor plus a term that grows with the mean wind, because
turbulence does (MIL-F-8785C: sigma_u proportional to the mean wind; a Dryden component with correlation
time L/V behaves over a few seconds like a random walk of density 2 sigma^2 V / L). F = I, Q = q dt I.

**Measurement models** (H = I unless said):

- (a) WIND (168, ArduPilot): ``direction`` is where the wind comes FROM (deg, [0, 360) or ArduPilot's
  signed (-180, 180]: taken modulo 360), ``speed`` m/s; the vector TOWARD is
  ``(-speed cos(dir), -speed sin(dir))``. No uncertainty on the wire: R = ``sigma_m_s^2`` I.
  WIND_COV (231, PX4): ``wind_x`` north, ``wind_y`` east (TOWARD). PX4 fills ``var_horiz`` with
  var_north + var_east in (m/s)^2 (the default reading: R = var_horiz / 2 per axis); the MAVLink spec
  calls it a 1-sigma variability in m/s (``var_horiz_is_variance = false``: R = var_horiz^2 / 2 per axis).
  ``extra_sigma_m_s`` is added for what the autopilot does not report (its bias and lag). Both reports
  describe the autopilot's lagged estimate: they are stamped ``t_s - delay_s``.
- (b) Momentum drag (PX4 EKF2_MCOEF / ArduPilot EK3_DRAG_MCOEF): the horizontal specific force of the
  tilted thrust, f, from ATTITUDE (level-flight thrust balance: ``f_fwd = -g tan(pitch)``,
  ``f_right = g tan(roll) / cos(pitch)``, rotated by yaw to north/east), drives the ground velocity v
  against the rotor drag ``D(v_air) = (mcoef + rho |v_air| / (2 B)) v_air``, v_air = v - W:
  ``dv/dt = f - D(v - W)``. Over a window [t_a, t_b] of GLOBAL_POSITION_INT samples this integrates
  exactly to ``mean D = mean f - (v_b - v_a) / T``; inverting D gives the mean air velocity and
  ``W = mean v - mean v_air`` at the window centre (non-overlapping windows of ``window_s``). Noise
  (per axis, derived, not tuned): ``(2 sigma_v^2 / T^2 + sigma_f^2 / N_att) / (dD/dv)^2 + sigma_v^2 / N_gps
  + q T / 12`` (the last: a window mean against the value at its centre, for the random walk) plus
  ``extra_sigma^2``, and ``(coef_rel_sigma |v_air|)^2`` along the air velocity. In steady flight
  (dv/dt = 0) this is the classic ``tan(tilt) = mcoef |v_air| / g``. Not used below
  ``min_relative_alt_m`` (on the ground the rotors are not in free air).
- (c) Airspeed along the heading (VFR_HUD ``airspeed``, a pitot): ``z = (v - W) . h``, linear in W:
  pseudo-measurement ``v . h - z = h . W`` with H = h^T (1 x 2), v the freshest ground velocity.
  Disabled by default: a copter has no airspeed sensor and reports a synthetic one.

**Gating**: chi-square on the normalized innovation (``gate_probability``, dof of the measurement);
``reset_after_rejections`` consecutive gated updates with no acceptance between them mean the filter,
not the sources, is wrong: it restarts from the last rejected measurement (P = its R). Covariance
bounds: the eigenvalues of P are clamped to [min_sigma^2, max_sigma^2] after every step.

**Time**: every measurement is applied at its own time. A newer one predicts the filter to it. An older
one (delay, reordering; the drag windows are always ~window_s / 2 behind) is applied by
**out-of-sequence down-weighting**: for a random walk, W(t_f) = W(t_m) + w with Var w = q (t_f - t_m),
so the measurement of W(t_m) is used as one of W(t_f) with R + q (t_f - t_m) I. This drops the
correlation between w and the updates made after t_m, which makes the innovation covariance larger
than the exact one (the update is conservative, never overconfident), costs O(1) and needs no buffer;
a fixed-lag re-run would be exact but re-process every buffered update per late measurement and
re-decide their gates. Measurements older than ``max_lag_s`` are rejected ("too_old"). Dropouts need
nothing: the next measurement predicts across the gap and eps_W grows meanwhile.

**Output** :meth:`WindEstimator.estimate` (t): the filter predicted to t without changing it:
eps_W = sqrt(chi2_2(confidence) lambda_max(P + q (t - t_f) I)), tau = t - (time of the newest accepted
measurement, which is its stamp minus the source's known delay), the sources accepted within
``source_recent_s``, and ``converged`` = at least ``converged_min_updates`` accepted updates since the
last (re)start AND eps_W <= ``converged_max_eps_m_s``. Before convergence eps_W is large (the prior:
``initial_sigma``) and so is tau (``cold_tau_s`` before any accepted update).

**Bad input** is rejected and counted per reason (:attr:`WindEstimator.rejected`): "nonfinite",
"zero_time" (t <= 0: MAVLink's unset stamp), "repeated_time", "out_of_order" (a position or attitude
sample older than the previous one), "time_jump" (more than ``max_time_jump_s`` from the newest time;
``time_rebase_after`` consistent jumps in a row are a new time base: reboot, the estimator restarts),
"too_old", "wrong_sysid", "impossible_value" (e.g. ground speed 300 m/s, tilt 80 deg, negative
variance). The output is never NaN.

**Hot path**: the 2x2 predict/update are written out in closed form on Python floats (about 20x faster
than numpy 2x2 calls); ``backend="filterpy"`` runs every predict/update through a
``filterpy.kalman.KalmanFilter`` instead (the reference; a test shows both agree to 1e-9), and
:meth:`WindEstimator.kalman_filter` returns the state as a KalmanFilter in either mode.
"""

from __future__ import annotations

import collections
import dataclasses
import math

import numpy as np
from filterpy.kalman import KalmanFilter
from scipy.stats import chi2 as _chi2

from agent.core.estimator_params import EstimatorParams
from agent.errors import InputError

G = 9.80665
DEG = math.pi / 180.0

SOURCES = ("wind", "wind_cov", "drag", "airspeed")

# statuses returned by the input methods
ACCEPTED = "accepted"
GATED = "gated"
RESET = "reset"            # gated, and the filter restarted from this measurement
PENDING = "pending"        # a drag sample was buffered (no filter update yet)
IGNORED = "ignored"        # a message this estimator does not use, or a disabled source
REASONS = ("nonfinite", "zero_time", "repeated_time", "out_of_order", "time_jump", "too_old", "wrong_sysid",
           "impossible_value")
DRAG_SKIPS = ("gap", "not_airborne", "attitude_missing")


@dataclasses.dataclass(frozen=True, slots=True)
class WindEstimate:
    """One output of the estimator at time ``t_s`` (all finite)."""

    t_s: float
    north_m_s: float
    east_m_s: float
    cov_nn: float               # covariance of (north, east), (m/s)^2, predicted to t_s
    cov_ne: float
    cov_ee: float
    eps_m_s: float              # radius of the confidence ellipse (larger eigenvalue), m/s
    tau_s: float                # age of the newest accepted measurement + its known sensing delay
    sources: tuple[str, ...]    # sources accepted within source_recent_s
    converged: bool
    n_updates: int              # accepted updates since the last (re)start

    @property
    def mean_ne_m_s(self) -> np.ndarray:
        return np.array((self.north_m_s, self.east_m_s))

    @property
    def cov(self) -> np.ndarray:
        return np.array(((self.cov_nn, self.cov_ne), (self.cov_ne, self.cov_ee)))

    @property
    def sigma_max_m_s(self) -> float:
        """sqrt of the larger eigenvalue of the covariance."""
        return math.sqrt(_lambda_max(self.cov_nn, self.cov_ne, self.cov_ee))


def _lambda_max(a: float, b: float, c: float) -> float:
    h = 0.5 * (a - c)
    return 0.5 * (a + c) + math.sqrt(h * h + b * b)


def clamp_cov(a: float, b: float, c: float, lo: float, hi: float) -> tuple[float, float, float]:
    """Clamp the eigenvalues of the symmetric 2x2 [[a, b], [b, c]] to [lo, hi] (closed form)."""
    m = 0.5 * (a + c)
    h = 0.5 * (a - c)
    d = math.sqrt(h * h + b * b)
    l1 = m + d
    l2 = m - d
    if l2 >= lo and l1 <= hi:
        return a, b, c
    n1 = hi if l1 > hi else lo if l1 < lo else l1
    n2 = hi if l2 > hi else lo if l2 < lo else l2
    if d <= 1e-300:
        return n1, 0.0, n1
    # eigenvector of l1: (cos t, sin t) with cos 2t = h / d, sin 2t = b / d
    c2 = h / d
    s2 = b / d
    cc = 0.5 * (1.0 + c2)      # cos^2
    ss = 0.5 * (1.0 - c2)      # sin^2
    cs = 0.5 * s2              # cos sin
    return n1 * cc + n2 * ss, (n1 - n2) * cs, n1 * ss + n2 * cc


def update2_closed_form(x0, x1, p00, p01, p11, z0, z1, r00, r01, r11):
    """One 2-D linear update with H = I, exactly filterpy's equations in closed form.

    Returns ``(x0, x1, p00, p01, p11, nis)`` with the Joseph-form covariance
    ``(I - K) P (I - K)^T + K R K^T`` (filterpy's), nis = y^T S^-1 y.
    """
    s00 = p00 + r00
    s01 = p01 + r01
    s11 = p11 + r11
    inv = 1.0 / (s00 * s11 - s01 * s01)
    i00 = s11 * inv
    i01 = -s01 * inv
    i11 = s00 * inv
    y0 = z0 - x0
    y1 = z1 - x1
    nis = y0 * (i00 * y0 + i01 * y1) + y1 * (i01 * y0 + i11 * y1)
    k00 = p00 * i00 + p01 * i01
    k01 = p00 * i01 + p01 * i11
    k10 = p01 * i00 + p11 * i01
    k11 = p01 * i01 + p11 * i11
    x0 = x0 + k00 * y0 + k01 * y1
    x1 = x1 + k10 * y0 + k11 * y1
    a00 = 1.0 - k00
    a11 = 1.0 - k11
    # M = (I - K) P
    m00 = a00 * p00 - k01 * p01
    m01 = a00 * p01 - k01 * p11
    m10 = -k10 * p00 + a11 * p01
    m11 = -k10 * p01 + a11 * p11
    # C = K R
    c00 = k00 * r00 + k01 * r01
    c01 = k00 * r01 + k01 * r11
    c10 = k10 * r00 + k11 * r01
    c11 = k10 * r01 + k11 * r11
    n00 = m00 * a00 - m01 * k01 + c00 * k00 + c01 * k01
    n01 = -m00 * k10 + m01 * a11 + c00 * k10 + c01 * k11
    n11 = -m10 * k10 + m11 * a11 + c10 * k10 + c11 * k11
    return x0, x1, n00, n01, n11, nis


def update1_closed_form(x0, x1, p00, p01, p11, z, h0, h1, r):
    """One scalar linear update z = h . x + v (Var v = r), filterpy's Joseph form in closed form.

    Returns ``(x0, x1, p00, p01, p11, nis)``.
    """
    ph0 = p00 * h0 + p01 * h1
    ph1 = p01 * h0 + p11 * h1
    s = h0 * ph0 + h1 * ph1 + r
    y = z - (h0 * x0 + h1 * x1)
    nis = y * y / s
    k0 = ph0 / s
    k1 = ph1 / s
    x0 = x0 + k0 * y
    x1 = x1 + k1 * y
    a00 = 1.0 - k0 * h0
    a01 = -k0 * h1
    a10 = -k1 * h0
    a11 = 1.0 - k1 * h1
    m00 = a00 * p00 + a01 * p01
    m01 = a00 * p01 + a01 * p11
    m10 = a10 * p00 + a11 * p01
    m11 = a10 * p01 + a11 * p11
    n00 = m00 * a00 + m01 * a01 + k0 * r * k0
    n01 = m00 * a10 + m01 * a11 + k0 * r * k1
    n11 = m10 * a10 + m11 * a11 + k1 * r * k1
    return x0, x1, n00, n01, n11, nis


def attitude_specific_force(roll_rad: float, pitch_rad: float, yaw_rad: float) -> tuple[float, float]:
    """Horizontal specific force (north, east) m/s^2 of the thrust tilted to (roll, pitch, yaw), level flight."""
    tp = math.tan(pitch_rad)
    f_fwd = -G * tp
    f_right = G * math.tan(roll_rad) / math.cos(pitch_rad)
    cy = math.cos(yaw_rad)
    sy = math.sin(yaw_rad)
    return f_fwd * cy - f_right * sy, f_fwd * sy + f_right * cy


def drag_speed(d_m_s2: float, mcoef: float, q_b: float) -> float:
    """Air speed whose drag specific force is ``d_m_s2``: mcoef v + q_b v^2 = d (q_b = rho / (2 B))."""
    if q_b > 0.0:
        return 2.0 * d_m_s2 / (mcoef + math.sqrt(mcoef * mcoef + 4.0 * q_b * d_m_s2))
    return d_m_s2 / mcoef


class WindEstimator:
    """Horizontal wind from MAVLink telemetry (see the module docstring for the models).

    Feed records with the typed methods (:meth:`wind`, :meth:`wind_cov`, :meth:`position`,
    :meth:`attitude`, :meth:`airspeed`), :meth:`feed` (records with the field names of
    ``sim_bridge.telemetry``) or :meth:`feed_mavlink` (pymavlink messages, wire units); each returns a
    status (:data:`ACCEPTED`, :data:`GATED`, :data:`RESET`, :data:`PENDING`, :data:`IGNORED` or the
    rejection reason). ``t_s`` is always the measurement time in the estimator's time base (> 0).
    """

    def __init__(self, params: EstimatorParams | None = None, *, backend: str = "fast"):
        if backend not in ("fast", "filterpy"):
            raise ValueError(f"backend {backend!r} must be 'fast' or 'filterpy'")
        self.params = p = params or EstimatorParams()
        self.backend = backend
        fp = p.filter
        self._q0 = fp.process_noise_m2_s3
        self._qk = fp.process_noise_per_speed2_per_s
        self._lo = fp.min_sigma_m_s ** 2
        self._hi = fp.max_sigma_m_s ** 2
        self._gate1 = float(_chi2.ppf(fp.gate_probability, 1))
        self._gate2 = -2.0 * math.log(1.0 - fp.gate_probability)
        self._chi2_out = fp.chi2_2dof
        self._max_wind2 = p.input.max_wind_speed_m_s ** 2
        self._max_gs2 = p.input.max_ground_speed_m_s ** 2
        self._max_tilt = p.input.max_tilt_deg * DEG
        d = p.drag
        self._q_b = 0.5 * d.air_density_kg_m3 / d.bcoef_kg_m2 if d.bcoef_kg_m2 > 0.0 else 0.0
        self._att_var = (d.attitude_sigma_deg * DEG) ** 2
        self.rejected: dict[str, int] = dict.fromkeys(REASONS, 0)
        self.gated: dict[str, int] = dict.fromkeys(SOURCES, 0)
        self.accepted: dict[str, int] = dict.fromkeys(SOURCES, 0)
        self.drag_skipped: dict[str, int] = dict.fromkeys(DRAG_SKIPS, 0)
        self.ignored = 0
        self.resets = 0
        self.rebases = 0
        self._kf = None
        if backend == "filterpy":
            self._kf = KalmanFilter(dim_x=2, dim_z=2)
            self._kf.F = np.eye(2)
            self._kf.H = np.eye(2)
        self._t_newest: float | None = None
        self._t_start: float | None = None
        self._jump_n = 0
        self._jump_t = math.nan
        self._restart()
        self._dispatch = {
            "GLOBAL_POSITION_INT": lambda r, s: self.position(r.t_s, r.vn_m_s, r.ve_m_s, r.alt_rel_m, sysid=s),
            "ATTITUDE": lambda r, s: self.attitude(r.t_s, r.roll_rad, r.pitch_rad, r.yaw_rad, sysid=s),
            "WIND": lambda r, s: self.wind(r.t_s, r.direction_deg, r.speed_m_s, sysid=s),
            "WIND_COV": lambda r, s: self.wind_cov(r.t_s, r.wind_x_m_s, r.wind_y_m_s, r.var_horiz_m2_s2, sysid=s),
            "VFR_HUD": lambda r, s: self.airspeed(r.t_s, r.airspeed_m_s, r.heading_deg, sysid=s),
        }

    # ---- state ------------------------------------------------------------------------------------
    def _restart(self) -> None:
        """Cold start: zero-mean prior with initial_sigma, no measurement history."""
        s2 = self.params.filter.initial_sigma_m_s ** 2
        self._x0 = self._x1 = 0.0
        self._p00, self._p01, self._p11 = s2, 0.0, s2
        self._tf: float | None = None          # filter time
        self._t_acc: float | None = None       # newest accepted measurement time
        self._n_acc = 0
        self._n_rej_run = 0
        self._last_acc = dict.fromkeys(SOURCES, -math.inf)
        self._last_t = {"wind": -math.inf, "wind_cov": -math.inf, "position": -math.inf, "attitude": -math.inf,
                        "airspeed": -math.inf}
        self._gps: collections.deque = collections.deque()    # (t, vn, ve, rel_alt)
        self._att: collections.deque = collections.deque()    # (t, fn, fe)
        self._v_last = (-math.inf, 0.0, 0.0)                  # freshest ground velocity (t, vn, ve)
        self._sync_kf()

    def reset(self) -> None:
        """Forget everything (a new flight); the counters are kept."""
        self._restart()
        self._t_newest = None
        self._t_start = None
        self._jump_n = 0

    def _sync_kf(self) -> None:
        kf = self._kf
        if kf is not None:
            kf.x = np.array([[self._x0], [self._x1]])
            kf.P = np.array([[self._p00, self._p01], [self._p01, self._p11]])

    def _q(self) -> float:
        w2 = self._x0 * self._x0 + self._x1 * self._x1
        if w2 > self._max_wind2:
            w2 = self._max_wind2
        return self._q0 + self._qk * w2

    @property
    def filter_time_s(self) -> float | None:
        return self._tf

    @property
    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """(x (2,), P (2, 2)) at the filter time."""
        return (np.array((self._x0, self._x1)),
                np.array(((self._p00, self._p01), (self._p01, self._p11))))

    def kalman_filter(self) -> KalmanFilter:
        """The current state as a filterpy KalmanFilter (F = H = I, Q for 1 s of the random walk)."""
        kf = KalmanFilter(dim_x=2, dim_z=2)
        kf.F = np.eye(2)
        kf.H = np.eye(2)
        kf.x = np.array([[self._x0], [self._x1]])
        kf.P = np.array([[self._p00, self._p01], [self._p01, self._p11]])
        kf.Q = self._q() * np.eye(2)
        return kf

    # ---- filter steps -----------------------------------------------------------------------------
    def _predict_to(self, t: float) -> None:
        dt = t - self._tf
        if dt <= 0.0:
            return
        qd = self._q() * dt
        if self._kf is None:
            p00, p01, p11 = clamp_cov(self._p00 + qd, self._p01, self._p11 + qd, self._lo, self._hi)
        else:
            kf = self._kf
            kf.predict(Q=qd * np.eye(2))
            p00, p01, p11 = clamp_cov(float(kf.P[0, 0]), float(kf.P[0, 1]), float(kf.P[1, 1]), self._lo, self._hi)
            kf.P = np.array([[p00, p01], [p01, p11]])
        self._p00, self._p01, self._p11 = p00, p01, p11
        self._tf = t

    def _apply(self, src: str, t_m: float, z0: float, z1: float, r00: float, r01: float, r11: float,
               h: tuple[float, float] | None = None) -> str:
        """Predict to (or down-weight to) t_m, gate and apply; h: a scalar measurement z0 = h . W (r00)."""
        tf = self._tf
        if tf is None:
            self._tf = tf = t_m
        elif t_m < tf - self.params.filter.max_lag_s:
            self.rejected["too_old"] += 1
            return "too_old"
        if t_m > tf:
            self._predict_to(t_m)
        elif t_m < tf:     # out of sequence: the random walk's growth since t_m as extra noise
            qd = self._q() * (tf - t_m)
            if h is None:
                r00 += qd
                r11 += qd
            else:
                r00 += qd * (h[0] * h[0] + h[1] * h[1])
        x0, x1, p00, p01, p11 = self._x0, self._x1, self._p00, self._p01, self._p11
        if h is None:
            if self._kf is None:
                nx0, nx1, n00, n01, n11, nis = update2_closed_form(x0, x1, p00, p01, p11, z0, z1, r00, r01, r11)
            else:
                nx0, nx1, n00, n01, n11, nis = self._kf_update(z0, z1, r00, r01, r11, None)
            gate = self._gate2
        else:
            if self._kf is None:
                nx0, nx1, n00, n01, n11, nis = update1_closed_form(x0, x1, p00, p01, p11, z0, h[0], h[1], r00)
            else:
                nx0, nx1, n00, n01, n11, nis = self._kf_update(z0, 0.0, r00, 0.0, 0.0, h)
            gate = self._gate1
        if not nis <= gate:        # also catches a NaN innovation
            self.gated[src] += 1
            self._n_rej_run += 1
            if self._kf is not None:
                self._sync_kf()    # undo the tentative filterpy update
            if self._n_rej_run >= self.params.filter.reset_after_rejections and h is None:
                self._reset_to(src, t_m, z0, z1, r00, r01, r11)
                return RESET
            return GATED
        n00, n01, n11 = clamp_cov(n00, n01, n11, self._lo, self._hi)
        if not (math.isfinite(nx0) and math.isfinite(nx1) and math.isfinite(n00 + n01 + n11)):
            self.gated[src] += 1       # numerically unusable (cannot happen with P >= min_sigma^2 > 0)
            self._sync_kf()
            return GATED
        self._x0, self._x1, self._p00, self._p01, self._p11 = nx0, nx1, n00, n01, n11
        if self._kf is not None:
            self._sync_kf()
        self._n_rej_run = 0
        self._n_acc += 1
        self.accepted[src] += 1
        if self._t_acc is None or t_m > self._t_acc:
            self._t_acc = t_m
        if t_m > self._last_acc[src]:
            self._last_acc[src] = t_m
        return ACCEPTED

    def _kf_update(self, z0, z1, r00, r01, r11, h):
        kf = self._kf
        if h is None:
            R = np.array([[r00, r01], [r01, r11]])
            P = kf.P
            y = np.array([z0 - kf.x[0, 0], z1 - kf.x[1, 0]])
            nis = float(y @ np.linalg.solve(P + R, y))
            kf.update(np.array([[z0], [z1]]), R=R)
        else:
            H = np.array([[h[0], h[1]]])
            R = np.array([[r00]])
            s = float((H @ kf.P @ H.T)[0, 0] + r00)
            y = z0 - float((H @ kf.x)[0, 0])
            nis = y * y / s
            kf.update(np.array([[z0]]), R=R, H=H)
        P = kf.P
        return (float(kf.x[0, 0]), float(kf.x[1, 0]), float(P[0, 0]), 0.5 * float(P[0, 1] + P[1, 0]),
                float(P[1, 1]), nis)

    def _reset_to(self, src, t_m, z0, z1, r00, r01, r11) -> None:
        """Sustained rejection: the filter diverged; restart from this measurement (P = its R)."""
        self.resets += 1
        keep_t = self._t_acc
        self._x0, self._x1 = z0, z1
        self._p00, self._p01, self._p11 = clamp_cov(r00, r01, r11, self._lo, self._hi)
        self._tf = max(self._tf, t_m) if self._tf is not None else t_m
        self._n_acc = 1
        self._n_rej_run = 0
        self.accepted[src] += 1
        self._t_acc = t_m if keep_t is None else max(keep_t, t_m)
        self._last_acc[src] = max(self._last_acc[src], t_m)
        self._sync_kf()

    # ---- input checks -----------------------------------------------------------------------------
    def _check(self, key: str, t_s: float, sysid: int | None) -> str | None:
        """Common checks of one record's stamp and origin; None if fine (then the stamp is recorded)."""
        exp = self.params.input.expected_sysid
        if sysid is not None and exp and sysid != exp:
            self.rejected["wrong_sysid"] += 1
            return "wrong_sysid"
        if not math.isfinite(t_s):
            self.rejected["nonfinite"] += 1
            return "nonfinite"
        if t_s <= 0.0:
            self.rejected["zero_time"] += 1
            return "zero_time"
        newest = self._t_newest
        if newest is not None:
            ip = self.params.input
            lim = ip.max_time_jump_s
            if t_s > newest + lim or t_s < newest - max(lim, self.params.filter.max_lag_s):
                # a glitch, or a new time base (reboot) once enough consistent stamps agree
                consistent = self._jump_n > 0 and abs(t_s - self._jump_t) <= lim
                self._jump_n = self._jump_n + 1 if consistent or self._jump_n == 0 else 1
                self._jump_t = t_s
                if self._jump_n >= ip.time_rebase_after:
                    self.rebases += 1
                    self._restart()
                    self._t_newest = t_s
                    self._t_start = t_s
                    self._jump_n = 0
                    self._last_t[key] = t_s
                    return None
                self.rejected["time_jump"] += 1
                return "time_jump"
        self._jump_n = 0
        last = self._last_t[key]
        if t_s == last:
            self.rejected["repeated_time"] += 1
            return "repeated_time"
        if t_s > last:
            self._last_t[key] = t_s
        if newest is None or t_s > newest:
            self._t_newest = t_s
        if self._t_start is None:
            self._t_start = t_s
        return None

    def _impossible(self) -> str:
        self.rejected["impossible_value"] += 1
        return "impossible_value"

    def _nonfinite(self) -> str:
        self.rejected["nonfinite"] += 1
        return "nonfinite"

    # ---- (a) the autopilot's wind report ------------------------------------------------------------
    def wind(self, t_s: float, direction_deg: float, speed_m_s: float, *, sysid: int | None = None) -> str:
        """WIND (168): ``direction_deg`` the wind comes FROM (any range, taken mod 360), ``speed_m_s``."""
        wp = self.params.wind_report
        if not wp.enabled:
            self.ignored += 1
            return IGNORED
        if not (math.isfinite(direction_deg) and math.isfinite(speed_m_s)):
            return self._nonfinite()
        if not 0.0 <= speed_m_s <= self.params.input.max_wind_speed_m_s:
            return self._impossible()
        bad = self._check("wind", t_s, sysid)
        if bad:
            return bad
        th = (direction_deg % 360.0) * DEG
        r = wp.sigma_m_s * wp.sigma_m_s
        return self._apply("wind", t_s - wp.delay_s, -speed_m_s * math.cos(th), -speed_m_s * math.sin(th),
                           r, 0.0, r)

    def wind_cov(self, t_s: float, wind_x_m_s: float, wind_y_m_s: float, var_horiz: float, *,
                 sysid: int | None = None) -> str:
        """WIND_COV (231): ``wind_x`` north, ``wind_y`` east (TOWARD), ``var_horiz`` (read per ``[wind_cov]``)."""
        cp = self.params.wind_cov
        if not cp.enabled:
            self.ignored += 1
            return IGNORED
        if not (math.isfinite(wind_x_m_s) and math.isfinite(wind_y_m_s) and math.isfinite(var_horiz)):
            return self._nonfinite()
        if var_horiz < 0.0 or wind_x_m_s * wind_x_m_s + wind_y_m_s * wind_y_m_s > self._max_wind2:
            return self._impossible()
        bad = self._check("wind_cov", t_s, sysid)
        if bad:
            return bad
        per_axis = 0.5 * var_horiz if cp.var_horiz_is_variance else 0.5 * var_horiz * var_horiz
        r = per_axis + cp.extra_sigma_m_s * cp.extra_sigma_m_s
        if not r > 0.0:
            r = self._lo
        return self._apply("wind_cov", t_s - cp.delay_s, wind_x_m_s, wind_y_m_s, r, 0.0, r)

    # ---- (b) ground velocity against the attitude-implied air velocity ------------------------------
    def position(self, t_s: float, vn_m_s: float, ve_m_s: float, relative_alt_m: float = math.inf, *,
                 sysid: int | None = None) -> str:
        """GLOBAL_POSITION_INT (33): ground velocity north/east (m/s; wire vx, vy are cm/s) and height (m)."""
        if not (math.isfinite(vn_m_s) and math.isfinite(ve_m_s)) or relative_alt_m != relative_alt_m:
            return self._nonfinite()
        if vn_m_s * vn_m_s + ve_m_s * ve_m_s > self._max_gs2:
            return self._impossible()
        prev = self._last_t["position"]
        bad = self._check("position", t_s, sysid)
        if bad:
            return bad
        if t_s < prev:
            self.rejected["out_of_order"] += 1
            return "out_of_order"
        self._v_last = (t_s, vn_m_s, ve_m_s)
        if not self.params.drag.enabled:
            return PENDING
        gps = self._gps
        if gps and t_s - gps[-1][0] > self.params.drag.max_sample_gap_s:
            self.drag_skipped["gap"] += 1
            gps.clear()
        gps.append((t_s, vn_m_s, ve_m_s, relative_alt_m))
        return self._try_drag()

    def attitude(self, t_s: float, roll_rad: float, pitch_rad: float, yaw_rad: float, *,
                 sysid: int | None = None) -> str:
        """ATTITUDE (30): roll, pitch, yaw (rad, NED body Euler angles)."""
        if not (math.isfinite(roll_rad) and math.isfinite(pitch_rad) and math.isfinite(yaw_rad)):
            return self._nonfinite()
        mt = self._max_tilt
        if not (-mt <= roll_rad <= mt and -mt <= pitch_rad <= mt and -4.0 * math.pi <= yaw_rad <= 4.0 * math.pi):
            return self._impossible()
        prev = self._last_t["attitude"]
        bad = self._check("attitude", t_s, sysid)
        if bad:
            return bad
        if t_s < prev:
            self.rejected["out_of_order"] += 1
            return "out_of_order"
        if not self.params.drag.enabled:
            return PENDING
        fn, fe = attitude_specific_force(roll_rad, pitch_rad, yaw_rad)
        self._att.append((t_s, fn, fe))
        if len(self._att) > 4096:      # attitude without position: keep the buffer bounded
            self._att.popleft()
        return self._try_drag()

    def _try_drag(self) -> str:
        """Close the oldest drag window if its position samples span window_s and attitude has caught up."""
        dp = self.params.drag
        gps = self._gps
        if len(gps) < 2:
            return PENDING
        t_a = gps[0][0]
        if gps[-1][0] - t_a < dp.window_s:
            return PENDING
        j = 1
        while gps[j][0] - t_a < dp.window_s:
            j += 1
        t_b = gps[j][0]
        att = self._att
        att_t = att[-1][0] if att else -math.inf
        if att_t < t_b - 0.5 / dp.attitude_rate_hz and (self._t_newest or 0.0) < t_b + dp.max_sample_gap_s:
            return PENDING                 # attitude lags position: wait for it (up to max_sample_gap_s)
        # position: trapezoid mean of v over [t_a, t_b], end-point difference, airborne check
        sn = se = 0.0
        tp, vnp, vep, alt = gps[0]
        airborne = alt >= dp.min_relative_alt_m
        for k in range(1, j + 1):
            t, vn, ve, alt = gps[k]
            dt = t - tp
            sn += (vn + vnp) * dt
            se += (ve + vep) * dt
            tp, vnp, vep = t, vn, ve
            if alt < dp.min_relative_alt_m:
                airborne = False
        T = t_b - t_a
        vbar_n = 0.5 * sn / T
        vbar_e = 0.5 * se / T
        dvn = gps[j][1] - gps[0][1]
        dve = gps[j][2] - gps[0][2]
        n_gps = j + 1
        for _ in range(j):
            gps.popleft()
        # attitude: mean specific force over (t_a, t_b]
        fsn = fse = 0.0
        n_att = 0
        while att and att[0][0] <= t_b:
            t, fn, fe = att.popleft()
            if t > t_a:
                fsn += fn
                fse += fe
                n_att += 1
        if not airborne:
            self.drag_skipped["not_airborne"] += 1
            return PENDING
        if n_att < max(1, dp.min_attitude_fill * T * dp.attitude_rate_hz):
            self.drag_skipped["attitude_missing"] += 1
            return PENDING
        fbn = fsn / n_att
        fbe = fse / n_att
        dn = fbn - dvn / T
        de = fbe - dve / T
        dmag = math.sqrt(dn * dn + de * de)
        mc = dp.mcoef_per_s
        speed = drag_speed(dmag, mc, self._q_b)
        if dmag > 0.0:
            k = speed / dmag
            an, ae = dn * k, de * k
            un, ue = dn / dmag, de / dmag
        else:
            an = ae = 0.0
            un, ue = 1.0, 0.0
        z0 = vbar_n - an
        z1 = vbar_e - ae
        if z0 * z0 + z1 * z1 > self._max_wind2:
            return self._impossible()
        # measurement noise (per axis), derived from the sensor noise, the window and the random walk
        dd = mc + 2.0 * self._q_b * speed           # dD/dv
        sv2 = dp.velocity_sigma_m_s * dp.velocity_sigma_m_s
        sf2 = self._att_var * (G * G + dmag * dmag)
        iso = ((2.0 * sv2 / (T * T) + sf2 / n_att) / (dd * dd) + sv2 / n_gps + self._q() * T / 12.0
               + dp.extra_sigma_m_s * dp.extra_sigma_m_s)
        along = (dp.coef_rel_sigma * speed) ** 2
        t_m = 0.5 * (t_a + t_b)
        return self._apply("drag", t_m, z0, z1, iso + along * un * un, along * un * ue, iso + along * ue * ue)

    # ---- (c) airspeed sensor -----------------------------------------------------------------------
    def airspeed(self, t_s: float, airspeed_m_s: float, heading_deg: float, *, sysid: int | None = None) -> str:
        """VFR_HUD (74) from a real airspeed sensor: airspeed along the heading (deg true)."""
        ap = self.params.airspeed
        if not ap.enabled:
            self.ignored += 1
            return IGNORED
        if not (math.isfinite(airspeed_m_s) and math.isfinite(heading_deg)):
            return self._nonfinite()
        if not 0.0 <= airspeed_m_s <= self.params.input.max_airspeed_m_s:
            return self._impossible()
        bad = self._check("airspeed", t_s, sysid)
        if bad:
            return bad
        tv, vn, ve = self._v_last
        if airspeed_m_s < ap.min_airspeed_m_s or abs(t_s - tv) > ap.max_velocity_age_s:
            self.ignored += 1
            return IGNORED
        h0 = math.cos(heading_deg * DEG)
        h1 = math.sin(heading_deg * DEG)
        z = vn * h0 + ve * h1 - airspeed_m_s            # = h . W
        return self._apply("airspeed", t_s - ap.delay_s, z, 0.0, ap.sigma_m_s * ap.sigma_m_s, 0.0, 0.0, (h0, h1))

    # ---- generic entry points ------------------------------------------------------------------------
    def feed(self, record, sysid: int | None = None) -> str:
        """Dispatch a typed telemetry record by its ``NAME`` (field names as in ``sim_bridge.telemetry``)."""
        f = self._dispatch.get(getattr(record, "NAME", None))
        if f is None:
            self.ignored += 1
            return IGNORED
        return f(record, sysid)

    def feed_mavlink(self, msg, t_s: float) -> str:
        """A pymavlink message (wire units) measured at ``t_s`` (the caller maps its clock to ours)."""
        typ = msg.get_type()
        sysid = msg.get_srcSystem()
        if typ == "GLOBAL_POSITION_INT":
            return self.position(t_s, msg.vx / 100.0, msg.vy / 100.0, msg.relative_alt / 1000.0, sysid=sysid)
        if typ == "ATTITUDE":
            return self.attitude(t_s, msg.roll, msg.pitch, msg.yaw, sysid=sysid)
        if typ == "WIND":
            return self.wind(t_s, msg.direction, msg.speed, sysid=sysid)
        if typ == "WIND_COV":
            return self.wind_cov(t_s, msg.wind_x, msg.wind_y, msg.var_horiz, sysid=sysid)
        if typ == "VFR_HUD":
            return self.airspeed(t_s, msg.airspeed, msg.heading, sysid=sysid)
        self.ignored += 1
        return IGNORED

    # ---- output -------------------------------------------------------------------------------------
    def estimate(self, t_s: float) -> WindEstimate:
        """The estimate at time ``t_s``: the filter predicted to t_s (the filter itself is unchanged)."""
        if not math.isfinite(t_s):
            raise InputError(f"estimate: query time {t_s!r} is not finite")
        fp = self.params.filter
        p00, p01, p11 = self._p00, self._p01, self._p11
        tf = self._tf
        if tf is not None and t_s > tf:
            qd = self._q() * (t_s - tf)
            p00, p01, p11 = clamp_cov(p00 + qd, p01, p11 + qd, self._lo, self._hi)
        eps = math.sqrt(self._chi2_out * _lambda_max(p00, p01, p11))
        if self._t_acc is None:
            tau = fp.cold_tau_s + (max(t_s - self._t_start, 0.0) if self._t_start is not None else 0.0)
        else:
            tau = max(t_s - self._t_acc, 0.0)
        recent = fp.source_recent_s
        srcs = tuple(s for s in SOURCES if t_s - self._last_acc[s] <= recent)
        conv = self._n_acc >= fp.converged_min_updates and eps <= fp.converged_max_eps_m_s
        return WindEstimate(t_s, self._x0, self._x1, p00, p01, p11, eps, tau, srcs, conv, self._n_acc)

    def stats(self) -> dict:
        """Counters: rejections by reason, gated / accepted per source, drag windows skipped, resets."""
        return {"rejected": dict(self.rejected), "gated": dict(self.gated), "accepted": dict(self.accepted),
                "drag_skipped": dict(self.drag_skipped), "ignored": self.ignored, "resets": self.resets,
                "rebases": self.rebases}
