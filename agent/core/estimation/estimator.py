"""Onboard wind estimator: a Kalman filter (filterpy) on MAVLink telemetry.

What the planner sees of the wind comes from here: the mean, the covariance, eps_W (the radius of the
``confidence`` ellipse, growing with staleness) and tau (age of the newest accepted measurement plus the
known sensing delay). Pure: time is an argument of every call; no clocks, I/O or logging.

**State** x = (W_n, W_e, v_n, v_e): the horizontal wind (m/s, the direction the air moves TOWARD) and the
vehicle's ground velocity. The velocity is an auxiliary state of the drag model, not a slow term: a
"wind measurement" made by differencing noisy velocities (W = v - (f - dv/dt) / mcoef) has noise that is
correlated from one window to the next and lags by half a window; with v in the state every 10 Hz
velocity sample is used at its own time (steady-state Riccati at q = 0.18 (m/s)^2/s: 0.56 m/s vector
error against 0.93 m/s for 2 s difference windows; on a 20-min simulated CLE flight under turbulence the
RMSE fell from 0.83 to 0.56 m/s when this replaced the windowed design). No slow term: a
drag-coefficient scale is only observable against an independent wind reference while the air velocity
turns; the coefficient is configured (calibrated offline, as for EKF2_MCOEF) and its error, being
systematic, is added to the output covariance as ``(coef_rel_sigma |v_air|)^2`` instead of being
averaged away.

**Process model** (per axis; both axes share it):
``W' = w`` (random walk, spectral density q) and the multirotor momentum-drag model
``v' = f - D(v - W) + n_a``, ``D(v_air) = (mcoef + rho |v_air| / (2 B)) v_air`` (PX4 EKF2_MCOEF /
EKF2_BCOEF_X, ArduPilot EK3_DRAG_MCOEF; B = 0 by default, else the secant coefficient is used),
discretized exactly over each step (:func:`drag_transition`). f is the horizontal specific force of the
tilted thrust from ATTITUDE with the level-flight thrust balance: ``f_fwd = -g tan(pitch)``,
``f_right = g tan(roll) / cos(pitch)``, rotated by yaw to north/east (the mean of the samples over the
step); in steady flight (v' = 0) this is the classic ``tan(tilt) = mcoef |v_air| / g``. The same model
drives ``sim_bridge.vehicle.physics`` (a = f - D(v - W_true)), so its inversion is exact up to sensor noise.
n_a (``accel_noise_m2_s3``) covers unmodelled forces; the attitude noise enters through f. q is
``q0 + gain q_hat``: q_hat matches the random walk to the estimate's own increments (for a consistent
filter Var(W_hat(t + d) - W_hat(t)) = q d per axis), averaged over ``adapt_time_constant_s``; until the
filter has converged it is the prior ``k |W|^2`` (turbulence grows with the mean wind: MIL-F-8785C,
2 (sigma_u / W)^2 V / L_u = 0.003 at 30 m). Calm spells get a small eps_W, gusty ones a large one.

**Measurements**:

- (a) WIND (168, ArduPilot): ``direction`` is where the wind comes FROM (deg, [0, 360) or ArduPilot's
  signed (-180, 180]: taken modulo 360), ``speed`` m/s; the vector TOWARD is
  ``(-speed cos(dir), -speed sin(dir))``; no uncertainty on the wire: R = ``sigma_m_s^2`` per axis.
  WIND_COV (231, PX4): ``wind_x`` north, ``wind_y`` east (TOWARD); PX4 fills ``var_horiz`` with
  var_n + var_e in (m/s)^2 (the default: R = var_horiz / 2 per axis); the MAVLink spec calls it a 1-sigma
  in m/s (``var_horiz_is_variance = false``: R = var_horiz^2 / 2), plus ``extra_sigma_m_s`` for the bias and
  lag PX4 does not report. Both describe the autopilot's own low-passed estimate: they are applied at
  ``t_s - delay_s`` and at most one of them per ``min_interval_s`` (their errors are correlated in time).
  **Only airborne, only estimates** (``wind_report.require_airborne``): on the ground ArduCopter streams
  WIND speed 0 from -180 (its EKF estimates no wind there), which fused as a measurement made a
  converged calm of 0 +- 1.1 m/s in any wind. A report with speed exactly 0 (WIND_COV: an exact zero
  vector) is "not_estimate"; one while not airborne is "not_airborne" (both IGNORED and counted in
  :attr:`WindEstimator.report_skipped`). Airborne is the caller's ``airborne=`` (e.g. landed_state), or,
  by default, the newest GLOBAL_POSITION_INT relative_alt >= ``min_relative_alt_m`` at most
  ``max_position_age_s`` old (no position: not airborne).
  **Disagreement** (``[disagreement]``): every report's normalized innovation against the filter
  (fused, gated or reset) enters a window of the last ``window`` reports; a windowed chi-square test
  (sum > chi2_2N(``probability``)) says the agent's estimate and the autopilot's disagree (a drag
  channel calibrated for another airframe, a diverged EKF). Then the estimate's ``disagreement`` is
  True (``n_disagreements`` counts episodes) and eps_W widens: per-axis covariance + max |y|^2 / 2 over
  the window, so the ellipse spans the largest gap (eps_W >= 1.73 max |y| at 95 %).
- (b) GLOBAL_POSITION_INT ground velocity (vx, vy), H picks v; with the drag process above this is
  "ground velocity minus the air velocity implied by attitude". Off below ``min_relative_alt_m``.
  **Off unless calibrated** for the airframe (``[drag] enabled`` needs ``airframe``; ``ewr calibrate``
  fits it from a tlog, :mod:`agent.core.estimation.calibration`): sim_bridge's coefficients diverged to
  33 m/s on ArduCopter SITL, whose drag is ~1.8x larger.
- (c) airspeed along the heading (VFR_HUD ``airspeed`` from a real pitot): ``z = (v - W) . h``, linear
  in W with the freshest measured v. It corrects the mean with its exact gain but keeps the (isotropic)
  covariance, which only the component along h could shrink: conservative, and on its own it never
  reports converged. Off by default: a copter has no airspeed sensor and reports a synthetic one
  (|v_ground - its own wind estimate|), which would count WIND twice.

Every noise is isotropic, so the covariance stays ``C (x) I_2`` with one 2 x 2 C shared by both axes and
the hot path is closed-form 2 x 2 algebra on floats (:func:`predict_cov`, :func:`update_velocity`,
:func:`update_wind`: filterpy's equations, Joseph form); ``backend="filterpy"`` runs every step through a
4-state ``filterpy.kalman.KalmanFilter`` instead (the reference: tests show both agree to 1e-9;
the fast path is ~17x faster), and :meth:`WindEstimator.kalman_filter` returns the state as one.

**Gating and bounds**: chi-square on the normalized innovation (``gate_probability``; 2 dof, 1 for
airspeed). ``reset_after_rejections`` consecutive gated updates with no acceptance in between mean the
filter, not one source, is wrong: it restarts from the rejected measurement (a wind report: W = z with
its R; velocity: the velocity channel, and the wind variance back to its prior). The wind variance is
clamped to [min_sigma^2, max_sigma^2] (and the velocity's and the cross term kept consistent).

**Time**: measurements are applied by their own timestamps. A newer one predicts the filter to it. An
older one (a delayed or reordered wind report) is applied by **out-of-sequence down-weighting**: for
the random walk W(t_f) = W(t_m) + w with Var w = q (t_f - t_m), so it is used as a measurement of
W(t_f) with R + q (t_f - t_m). This drops the correlation between w and the updates made after t_m,
which makes the innovation covariance larger than the exact one (a conservative update), costs O(1) and
needs no buffer; a fixed-lag re-run would be exact but re-process every buffered update (10 Hz velocity)
for each late report and re-decide their gates. Older than ``max_lag_s``: rejected ("too_old"). A
velocity or attitude sample older than the filter is dropped ("late"). Dropouts: the next measurement
predicts across the gap (eps_W grows meanwhile); a velocity gap over ``max_velocity_gap_s`` or
attitude older than ``max_attitude_age_s`` restarts the velocity channel from the next sample.

**Output** :meth:`WindEstimator.estimate` (t): the wind predicted to t (the filter is unchanged):
covariance ``c_ww + q (t - t_f)`` (+ the drag-coefficient term, + the disagreement term), eps_W =
sqrt(chi2_2(confidence) lambda_max) with the planner's confidence (``EstimatorParams.confidence``), tau = t - (time of the newest accepted measurement, i.e. its stamp minus the source's known
delay), the sources accepted within ``source_recent_s``, and ``converged`` = at least
``converged_min_updates`` accepted updates since the last (re)start AND eps_W <= ``converged_max_eps_m_s``.
Before that the output says so explicitly: converged = False, eps_W from the prior (``initial_sigma``:
~24 m/s) and tau = ``cold_tau_s`` + the time since the first record until a first acceptance.

**Bad input** is rejected and counted per reason (:attr:`WindEstimator.rejected`): "nonfinite",
"zero_time" (t <= 0, MAVLink's unset stamp), "repeated_time", "out_of_order" (a velocity or attitude
sample older than its predecessor), "time_jump" (a stamp more than ``jump_confirm_s`` ahead of the newest time is believed only when a
second stamp agrees, e.g. the end of a blackout; one more than ``max_time_jump_s`` away, ahead or
behind, only after ``time_rebase_after`` consistent ones in a row: a new time base, e.g. a reboot, and
the estimator restarts), "too_old", "wrong_sysid", "impossible_value" (ground speed 300 m/s, tilt 80 deg, a negative
variance, ...). Every output number is finite.
"""

from __future__ import annotations

import collections
import dataclasses
import math
from typing import Any

import numpy as np
from filterpy.kalman import KalmanFilter
from scipy.stats import chi2 as _chi2

from agent.core.estimation.params import EstimatorParams
from agent.core.errors import InputError

G = 9.80665
DEG = math.pi / 180.0
V_VAR_LO = 1e-8          # bounds of the velocity variance (m/s)^2 (the wind's are configured)
V_VAR_HI = 1e4

SOURCES = ("wind", "wind_cov", "drag", "airspeed")

# statuses returned by the input methods
# the window's spread is corrected for its samples' correlation g by 1 / (1 - g), at most 1 / MIN_DECORRELATION:
# a window whose samples all saw one gust (a hover in near calm) says little of the variance, and the turbulence
# there is weak (MIL-F-8785C: sigma ~ 0.1 W20)
MIN_DECORRELATION = 0.2
ACCEPTED = "accepted"      # a Kalman update was applied
GATED = "gated"            # the innovation failed the chi-square gate
RESET = "reset"            # gated, and the sustained rejection restarted the filter from this measurement
PENDING = "pending"        # valid input that did not update the wind (attitude sample, velocity (re)start)
IGNORED = "ignored"        # a message this estimator does not use, a disabled source, a decimated report
REASONS = ("nonfinite", "zero_time", "repeated_time", "out_of_order", "time_jump", "too_old", "wrong_sysid",
           "impossible_value")
DRAG_SKIPS = ("not_airborne", "attitude_missing", "velocity_gap", "late")
REPORT_SKIPS = ("not_airborne", "not_estimate")   # autopilot reports (WIND, WIND_COV) not used, by reason


@dataclasses.dataclass(frozen=True, slots=True)
class WindEstimate:
    """One output of the estimator at time ``t_s`` (every number finite)."""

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
    disagreement: bool = False  # the autopilot's reports and the filter disagree (window chi-square test)
    n_disagreements: int = 0    # disagreement episodes since the estimator was made (counter for the log)
    # radius (at the confidence) of the spread of the UAV's own recent estimates about their mean
    # ([filter] variability_window_s): what it measured of gusts and turbulence; eps_W while too few samples
    variability_m_s: float = math.nan
    # the estimate of the MEAN wind, which an edge's energy follows ([filter] window_mean_output): the mean of
    # those same window samples, and the radius (at the confidence) of the turbulence left in it, the spread's
    # radius x sqrt(g), g the samples' mean correlation (Estimator._mean_correlation); NaN when off or too few
    # samples (then a decision uses
    # the latest estimate and variability_m_s)
    mean_north_m_s: float = math.nan
    mean_east_m_s: float = math.nan
    mean_variability_m_s: float = math.nan
    # radius (at the confidence) of the estimator's own error in that mean: the filter's random-walk error
    # averaged over the window (variance x min(1, 2 tau_f / span), tau_f = P / q its error's correlation time,
    # the random-walk Kalman filter's time constant), plus its systematic parts (drag coefficient,
    # disagreement) unaveraged; NaN with the window mean
    mean_eps_m_s: float = math.nan
    # distance from the UAV to where that mean was measured (the centroid of the window's track), m: the
    # structure function at this distance is the mean's own spatial error at the UAV; NaN with the window mean
    mean_offset_m: float = math.nan

    @property
    def mean_ne_m_s(self) -> np.ndarray:
        return np.array((self.north_m_s, self.east_m_s))

    @property
    def cov(self) -> np.ndarray:
        return np.array(((self.cov_nn, self.cov_ne), (self.cov_ne, self.cov_ee)))

    @property
    def sigma_max_m_s(self) -> float:
        """sqrt of the larger eigenvalue of the covariance."""
        h = 0.5 * (self.cov_nn - self.cov_ee)
        return math.sqrt(0.5 * (self.cov_nn + self.cov_ee) + math.sqrt(h * h + self.cov_ne * self.cov_ne))


# ---- closed-form filter steps on the per-axis covariance C = [[c_ww, c_wv], [c_wv, c_vv]] ------------------
# The full state is (W_n, W_e, v_n, v_e) with covariance C (x) I_2: every model and noise below is isotropic,
# so both axes share C and the 4 x 4 algebra reduces to this 2 x 2 (tests compare with filterpy's 4-state filter).

def drag_transition(k: float, dt: float, q: float, s_a: float, f_var: float
                    ) -> tuple[float, float, float, float, float, float]:
    """Exact discretization over dt of W' = w (density q), v' = f - k (v - W) + n_a (density s_a), f held
    with error variance f_var: returns (a, b, g, Qww, Qwv, Qvv) with v+ = a v + b W + g f, F = [[1, 0], [b, a]]."""
    b = -math.expm1(-k * dt)
    a = 1.0 - b
    g = b / k
    h = (1.0 - a * a) / (2.0 * k)
    return a, b, g, q * dt, q * (dt - g), q * (dt - 2.0 * g + h) + s_a * h + g * g * f_var


def predict_cov(cww: float, cwv: float, cvv: float, a: float, b: float, qww: float, qwv: float, qvv: float
                ) -> tuple[float, float, float]:
    """F C F^T + Q with F = [[1, 0], [b, a]]."""
    return (cww + qww, b * cww + a * cwv + qwv, b * b * cww + 2.0 * a * b * cwv + a * a * cvv + qvv)


def update_velocity(cww: float, cwv: float, cvv: float, r: float
                    ) -> tuple[float, float, float, tuple[float, float, float]]:
    """Velocity measurement (H = [0, 1] per axis, noise r): gains (Kw, Kv), S and the Joseph-form C."""
    s = cvv + r
    kw = cwv / s
    kv = cvv / s
    m = 1.0 - kv
    t = cwv - kw * cvv
    return kw, kv, s, (cww - kw * cwv - kw * t + r * kw * kw, t * m + r * kw * kv, m * m * cvv + r * kv * kv)


def update_wind(cww: float, cwv: float, cvv: float, r: float) -> tuple[float, float, float, tuple[float, float, float]]:
    """Wind measurement (H = [1, 0] per axis, noise r): gains (Kw, Kv), S and the Joseph-form C."""
    s = cww + r
    kw = cww / s
    kv = cwv / s
    m = 1.0 - kw
    t = cwv - kv * cww
    return kw, kv, s, (m * m * cww + r * kw * kw, m * t + r * kw * kv, cvv - kv * cwv - kv * t + r * kv * kv)


def attitude_specific_force(roll_rad: float, pitch_rad: float, yaw_rad: float) -> tuple[float, float]:
    """Horizontal specific force (north, east) m/s^2 of the thrust tilted to (roll, pitch, yaw), level flight."""
    f_fwd = -G * math.tan(pitch_rad)
    f_right = G * math.tan(roll_rad) / math.cos(pitch_rad)
    cy = math.cos(yaw_rad)
    sy = math.sin(yaw_rad)
    return f_fwd * cy - f_right * sy, f_fwd * sy + f_right * cy


class WindEstimator:
    """Horizontal wind from MAVLink telemetry (see the module docstring for the models).

    Feed records with the typed methods (:meth:`wind`, :meth:`wind_cov`, :meth:`position`,
    :meth:`attitude`, :meth:`airspeed`), :meth:`feed` (records with the field names of
    ``sim_bridge.vehicle.telemetry``) or :meth:`feed_mavlink` (pymavlink messages, wire units); each returns a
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
        self._adapt = fp.adaptive_process_noise
        self._a_dt = fp.adapt_interval_s
        self._a_gain = fp.adapt_gain
        self._conv_c = fp.converged_max_eps_m_s ** 2 / p.chi2_2dof
        self._lo = fp.min_sigma_m_s ** 2
        self._hi = fp.max_sigma_m_s ** 2
        self._gate1 = float(_chi2.ppf(fp.gate_probability, 1))
        self._gate2 = -2.0 * math.log(1.0 - fp.gate_probability)
        self._chi2_out = p.chi2_2dof
        dg = p.disagreement
        # threshold of the window test for N reports: chi2_2N(probability)
        self._dis_thr = [math.inf] + [float(_chi2.ppf(dg.probability, 2 * n)) for n in range(1, dg.window + 1)]
        self._max_wind2 = p.input.max_wind_speed_m_s ** 2
        self._max_gs2 = p.input.max_ground_speed_m_s ** 2
        self._max_tilt = p.input.max_tilt_deg * DEG
        d = p.drag
        self._q_b = 0.5 * d.air_density_kg_m3 / d.bcoef_kg_m2 if d.bcoef_kg_m2 > 0.0 else 0.0
        self._f_var = (G * d.attitude_sigma_deg * DEG) ** 2
        self._r_v = d.velocity_sigma_m_s ** 2
        self.rejected: dict[str, int] = dict.fromkeys(REASONS, 0)
        self.gated: dict[str, int] = dict.fromkeys(SOURCES, 0)
        self.accepted: dict[str, int] = dict.fromkeys(SOURCES, 0)
        self.drag_skipped: dict[str, int] = dict.fromkeys(DRAG_SKIPS, 0)
        self.report_skipped: dict[str, int] = dict.fromkeys(REPORT_SKIPS, 0)
        self.disagreements = 0                   # episodes (the test's verdict turning to "disagree")
        self._dis_win: collections.deque = collections.deque(maxlen=p.disagreement.window)  # (nis, |y|^2)
        self._dis_on = False
        self._alt = (-math.inf, -math.inf)       # (t, relative_alt) of the newest GLOBAL_POSITION_INT
        self.ignored = 0
        self.decimated = 0
        self.resets = 0
        self.rebases = 0
        self._kf = KalmanFilter(dim_x=4, dim_z=2) if backend == "filterpy" else None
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
        """Cold start: zero-mean wind prior with initial_sigma, no velocity channel, no history."""
        s2 = self.params.filter.initial_sigma_m_s ** 2
        self._w0 = self._w1 = 0.0
        self._v0 = self._v1 = 0.0
        self._cww, self._cwv, self._cvv = s2, 0.0, V_VAR_HI
        # (W, v) estimates' sensitivity to the autopilot reports' constant bias b: their error is this x b
        self._bw = self._bv = 0.0
        self._v_ok = False                     # velocity channel (drag model) initialized
        self._tf: float | None = None          # filter time
        self._t_acc: float | None = None       # newest accepted measurement time
        self._n_acc = 0
        self._n_rej_run = 0
        self._var_hist: collections.deque = collections.deque()   # (t, W_n, W_e, alt, dr_n, dr_e, air_n, air_e, bias sensitivity) of accepted estimates
        self._dr = (-math.inf, 0.0, 0.0)       # (t, n, e): the track dead-reckoned from the ground velocity, m
        self._air = (0.0, 0.0)                 # (n, e): the same track through the air mass (ground velocity less wind), m
        self._last_acc = dict.fromkeys(SOURCES, -math.inf)
        self._last_t = dict.fromkeys(("wind", "wind_cov", "position", "attitude", "airspeed"), -math.inf)
        self._t_gps = -math.inf
        self._t_report = -math.inf             # last fused autopilot wind report (decimation clock)
        self._att: collections.deque = collections.deque()   # (t, fn, fe) not yet used by a prediction
        self._f_hold = (-math.inf, 0.0, 0.0)
        self._v_meas = (-math.inf, 0.0, 0.0)   # freshest measured ground velocity (t, vn, ve)
        self._qa: float | None = None          # adapted random-walk density (None: the |W|^2 prior)
        self._snap = (math.nan, 0.0, 0.0)       # (t, W_n, W_e) at the start of the current increment
        self._dis_win.clear()                  # the disagreement test starts afresh with the filter
        self._dis_on = False
        self._alt = (-math.inf, -math.inf)

    def reset(self) -> None:
        """Forget everything (a new flight); the counters are kept."""
        self._restart()
        self._t_newest = None
        self._t_start = None
        self._jump_n = 0

    def _q(self) -> float:
        if self._qa is not None:
            return self._q0 + self._a_gain * self._qa
        w2 = self._w0 * self._w0 + self._w1 * self._w1
        if w2 > self._max_wind2:
            w2 = self._max_wind2
        return self._q0 + self._qk * w2

    def _adapt_q(self, t: float) -> None:
        """Covariance matching: for a random walk Var(W(t + d) - W(t)) = q d per axis; match q to the
        estimate's own increments over adapt_interval_s, averaged over adapt_time_constant_s. Starts once
        the filter has converged (from the |W|^2 prior), so the cold-start transient is not taken for wind."""
        ts, sn, se = self._snap
        if ts != ts:                             # not started
            if self._cww <= self._conv_c and self._n_acc >= self.params.filter.converged_min_updates:
                self._snap = (t, self._w0, self._w1)
            return
        d = t - ts
        if d < self._a_dt:
            return
        dn, de = self._w0 - sn, self._w1 - se
        sample = 0.5 * (dn * dn + de * de) / d
        if self._qa is None:
            w2 = min(self._w0 * self._w0 + self._w1 * self._w1, self._max_wind2)
            self._qa = self._qk * w2
        k = d / self.params.filter.adapt_time_constant_s
        self._qa += (sample - self._qa) * (k if k < 1.0 else 1.0)
        self._snap = (t, self._w0, self._w1)

    def _clamp(self) -> None:
        cww, cwv, cvv = self._cww, self._cwv, self._cvv
        cww = self._lo if cww < self._lo else self._hi if cww > self._hi else cww
        cvv = V_VAR_LO if cvv < V_VAR_LO else V_VAR_HI if cvv > V_VAR_HI else cvv
        lim = math.sqrt(cww * cvv) * (1.0 - 1e-9)
        if cwv > lim:
            cwv = lim
        elif cwv < -lim:
            cwv = -lim
        self._cww, self._cwv, self._cvv = cww, cwv, cvv

    @property
    def filter_time_s(self) -> float | None:
        return self._tf

    @property
    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """(x, P) of the full state (W_n, W_e, v_n, v_e) at the filter time: P = C (x) I_2."""
        return self._x4(), self._p4()

    def _x4(self) -> np.ndarray:
        return np.array([[self._w0], [self._w1], [self._v0], [self._v1]])

    def _p4(self) -> np.ndarray:
        return np.kron(np.array([[self._cww, self._cwv], [self._cwv, self._cvv]]), np.eye(2))

    def kalman_filter(self) -> KalmanFilter:
        """The current state as a filterpy KalmanFilter (x = (W_n, W_e, v_n, v_e), H = the velocity rows)."""
        kf = KalmanFilter(dim_x=4, dim_z=2)
        kf.x = self._x4()
        kf.P = self._p4()
        kf.H = np.array([[0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
        kf.R = self._r_v * np.eye(2)
        return kf

    def _kf_load(self) -> KalmanFilter:
        kf = self._kf
        assert kf is not None  # loaded only by the filterpy backend
        kf.x = self._x4()
        kf.P = self._p4()
        return kf

    def _kf_store(self, kf: KalmanFilter) -> None:
        x, P = kf.x, kf.P
        self._w0, self._w1, self._v0, self._v1 = float(x[0, 0]), float(x[1, 0]), float(x[2, 0]), float(x[3, 0])
        self._cww, self._cwv, self._cvv = float(P[0, 0]), 0.5 * float(P[0, 2] + P[2, 0]), float(P[2, 2])

    # ---- filter steps -----------------------------------------------------------------------------
    def _predict_to(self, t: float) -> None:
        """Advance the filter to t: the wind random walk, and the velocity through the drag model."""
        assert self._tf is not None  # every caller sets the filter time first
        dt = t - self._tf
        if dt <= 0.0:
            return
        q = self._q()
        if self._v_ok:
            # specific force over (tf, t]: mean of the attitude samples in it, else the held one
            att = self._att
            sn = se = 0.0
            n = 0
            tf = self._tf
            while att and att[0][0] <= t:
                s = att.popleft()
                if s[0] > tf:
                    sn += s[1]
                    se += s[2]
                    n += 1
                self._f_hold = s
            if n:
                fn, fe = sn / n, se / n
            elif t - self._f_hold[0] <= self.params.drag.max_attitude_age_s:
                fn, fe = self._f_hold[1], self._f_hold[2]
                n = 1
            else:
                self.drag_skipped["attitude_missing"] += 1
                self._v_ok = False
        if self._v_ok:
            dp = self.params.drag
            k = dp.mcoef_per_s
            if self._q_b:
                xn, xe = self._v0 - self._w0, self._v1 - self._w1
                k += self._q_b * math.sqrt(xn * xn + xe * xe)      # secant coefficient of the quadratic drag
            fm2 = (fn * fn + fe * fe) / (G * G)
            a, b, g, qww, qwv, qvv = drag_transition(k, dt, q, dp.accel_noise_m2_s3,
                                                     self._f_var * (1.0 + fm2) ** 2 / n)
            self._bv = a * self._bv + b * self._bw
            if self._kf is None:
                self._v0 = a * self._v0 + b * self._w0 + g * fn
                self._v1 = a * self._v1 + b * self._w1 + g * fe
                self._cww, self._cwv, self._cvv = predict_cov(self._cww, self._cwv, self._cvv, a, b, qww, qwv, qvv)
            else:
                kf = self._kf_load()
                F2 = np.array([[1.0, 0.0], [b, a]])
                B = np.array([[0.0, 0.0], [0.0, 0.0], [g, 0.0], [0.0, g]])
                kf.predict(u=np.array([[fn], [fe]]), B=B, F=np.kron(F2, np.eye(2)),
                           Q=np.kron(np.array([[qww, qwv], [qwv, qvv]]), np.eye(2)))
                self._kf_store(kf)
        elif self._kf is None:
            self._cww += q * dt                  # no velocity channel: the wind's random walk alone
        else:
            kf = self._kf_load()
            kf.predict(F=np.eye(4), Q=np.diag([q * dt, q * dt, 0.0, 0.0]))
            self._kf_store(kf)
        self._tf = t
        self._clamp()

    def _accept(self, src: str, t_m: float) -> str:
        self._n_rej_run = 0
        self._n_acc += 1
        h = self._var_hist
        fp = self.params.filter
        if not h or t_m >= h[-1][0] + fp.variability_sample_s:
            h.append((t_m, self._w0, self._w1, self._alt[1], self._dr[1], self._dr[2], self._air[0], self._air[1],
                      self._bw))
            while h and h[0][0] < t_m - fp.variability_window_s:
                h.popleft()
        self.accepted[src] += 1
        if self._t_acc is None or t_m > self._t_acc:
            self._t_acc = t_m
        if t_m > self._last_acc[src]:
            self._last_acc[src] = t_m
        return ACCEPTED

    def _gated(self, src: str) -> bool:
        """Count a gated update; True when the rejection is sustained (time to reset)."""
        self.gated[src] += 1
        self._n_rej_run += 1
        return self._n_rej_run >= self.params.filter.reset_after_rejections

    def _velocity_update(self, t: float, zn: float, ze: float) -> str:
        r = self._r_v
        if not self._v_ok:                       # (re)start the velocity channel from this sample
            self._v0, self._v1 = zn, ze
            self._cwv, self._cvv = 0.0, r
            self._bv = 0.0
            self._v_ok = True
            att = self._att
            while att and att[0][0] <= t:
                self._f_hold = att.popleft()
            return PENDING
        yn, ye = zn - self._v0, ze - self._v1
        kw, kv, s, c = update_velocity(self._cww, self._cwv, self._cvv, r)
        nis = (yn * yn + ye * ye) / s
        if not nis <= self._gate2:
            if self._gated("drag"):
                self.resets += 1                 # the drag channel diverged: restart it and the wind variance
                self._v0, self._v1 = zn, ze
                self._cww, self._cwv, self._cvv = self.params.filter.initial_sigma_m_s ** 2, 0.0, r
                self._bv = 0.0
                self._n_acc = 0
                self._n_rej_run = 0
                self._snap = (math.nan, 0.0, 0.0)   # the jump is not an increment of the wind
                return RESET
            return GATED
        self._bw -= kw * self._bv                # y = z - v: z carries no report bias
        self._bv -= kv * self._bv
        if self._kf is None:
            self._w0 += kw * yn
            self._w1 += kw * ye
            self._v0 += kv * yn
            self._v1 += kv * ye
            self._cww, self._cwv, self._cvv = c
        else:
            kf = self._kf_load()
            kf.update(np.array([[zn], [ze]]), R=r * np.eye(2),
                      H=np.array([[0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]))
            self._kf_store(kf)
        self._clamp()
        if self._adapt:
            self._adapt_q(t)
        return self._accept("drag", t)

    def _wind_update(self, src: str, t_m: float, zn: float, ze: float, r: float) -> str:
        """A measurement of the wind at t_m with per-axis noise r (predict, or down-weight if out of sequence)."""
        tf = self._tf
        if tf is None:
            self._tf = tf = t_m
        elif t_m < tf - self.params.filter.max_lag_s:
            self.rejected["too_old"] += 1
            return "too_old"
        if t_m > tf:
            self._predict_to(t_m)
        elif t_m < tf:
            r += self._q() * (tf - t_m)          # out of sequence: the random walk's growth since t_m
        yn, ye = zn - self._w0, ze - self._w1
        kw, kv, s, c = update_wind(self._cww, self._cwv, self._cvv, r)
        nis = (yn * yn + ye * ye) / s
        self._disagreement_test(nis, yn * yn + ye * ye)
        if not nis <= self._gate2:
            if self._gated(src):
                self.resets += 1                 # nothing agreed with the filter for a while: restart the wind
                self._w0, self._w1 = zn, ze
                self._cww, self._cwv = r, 0.0
                self._bw = 1.0
                self._clamp()
                self._n_acc = 0
                self._n_rej_run = 0
                self._snap = (math.nan, 0.0, 0.0)
                self._accept(src, t_m)
                return RESET
            return GATED
        y_b = 1.0 - self._bw                     # y = z - W: z = W + b
        self._bw += kw * y_b
        if self._v_ok:
            self._bv += kv * y_b
        if self._kf is None:
            self._w0 += kw * yn
            self._w1 += kw * ye
            if self._v_ok:
                self._v0 += kv * yn
                self._v1 += kv * ye
            self._cww, self._cwv, self._cvv = c
        else:
            kf = self._kf_load()
            kf.update(np.array([[zn], [ze]]), R=r * np.eye(2),
                      H=np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]]))
            if not self._v_ok:
                kf.x[2, 0], kf.x[3, 0] = self._v0, self._v1
            self._kf_store(kf)
        self._clamp()
        return self._accept(src, t_m)

    def _disagreement_test(self, nis: float, y2: float) -> None:
        """Window chi-square test of the autopilot reports against the filter (DisagreementParams)."""
        dg = self.params.disagreement
        if not dg.enabled:
            return
        win = self._dis_win
        win.append((nis, y2))
        n = len(win)
        on = n >= dg.min_reports and sum(w[0] for w in win) > self._dis_thr[n]
        if on and not self._dis_on:
            self.disagreements += 1
        self._dis_on = on

    def _disagreement_var(self) -> float:
        """Per-axis variance added to the output while the reports disagree: max |y|^2 / 2 over the window."""
        if not (self._dis_on and self.params.disagreement.widen):
            return 0.0
        return 0.5 * max(w[1] for w in self._dis_win)

    def _airborne(self, t_s: float) -> bool:
        """Airborne by the newest GLOBAL_POSITION_INT: relative_alt >= min_relative_alt_m, fresh enough."""
        wp = self.params.wind_report
        ta, alt = self._alt
        return alt >= wp.min_relative_alt_m and abs(t_s - ta) <= wp.max_position_age_s

    def _report_usable(self, t_s: float, not_estimate: bool, airborne: bool | None) -> bool:
        """An autopilot report is used only while airborne and when it is a real estimate (counted if not)."""
        if not_estimate:
            self.report_skipped["not_estimate"] += 1
            return False
        if self.params.wind_report.require_airborne:
            if airborne is None:
                airborne = self._airborne(t_s)
            if not airborne:
                self.report_skipped["not_airborne"] += 1
                return False
        return True

    # ---- input checks -----------------------------------------------------------------------------
    def _check(self, key: str, t_s: float, sysid: int | None, ordered: bool = False) -> str | None:
        """Common checks of one record's stamp and origin; None if fine (then the stamp is recorded).
        ``ordered``: a stream that must arrive in time order (velocity, attitude)."""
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
            ahead = t_s - newest
            big = ahead > ip.max_time_jump_s or ahead < -max(ip.max_time_jump_s, self.params.filter.max_lag_s)
            if big or ahead > ip.jump_confirm_s:
                # a glitch, unless other stamps agree: a forward gap needs one more consistent stamp (a
                # blackout ended), a big jump time_rebase_after of them (a reboot: a new time base)
                consistent = self._jump_n > 0 and abs(t_s - self._jump_t) <= ip.jump_confirm_s
                self._jump_n = self._jump_n + 1 if consistent else 1
                self._jump_t = t_s
                if self._jump_n < (ip.time_rebase_after if big else 2):
                    self.rejected["time_jump"] += 1
                    return "time_jump"
                self._jump_n = 0
                if big:
                    self.rebases += 1
                    self._restart()
                    self._t_newest = t_s
                    self._t_start = t_s
                    self._last_t[key] = t_s
                    return None
            else:
                self._jump_n = 0
        last = self._last_t[key]
        if t_s == last:
            self.rejected["repeated_time"] += 1
            return "repeated_time"
        if t_s < last and ordered:
            self.rejected["out_of_order"] += 1
            return "out_of_order"
        if t_s > last:
            self._last_t[key] = t_s
        if newest is None or t_s > newest:
            self._t_newest = t_s
        if self._t_start is None:
            self._t_start = t_s
        return None

    def _reject(self, reason: str) -> str:
        self.rejected[reason] += 1
        return reason

    # ---- (a) the autopilot's wind report ------------------------------------------------------------
    def _decimate(self, t_m: float, min_interval_s: float) -> bool:
        """True if an autopilot report was fused less than min_interval_s ago (its errors are correlated)."""
        if abs(t_m - self._t_report) < min_interval_s:
            self.decimated += 1
            return True
        return False

    def wind(self, t_s: float, direction_deg: float, speed_m_s: float, *, sysid: int | None = None,
             airborne: bool | None = None) -> str:
        """WIND (168): ``direction_deg`` the wind comes FROM (any range, taken mod 360), ``speed_m_s``.

        Used only while airborne and when it is an estimate (``wind_report.require_airborne``): ``airborne``
        from the caller (e.g. EXTENDED_SYS_STATE landed_state IN_AIR), or None (the default) to judge by the
        newest GLOBAL_POSITION_INT (relative_alt >= ``min_relative_alt_m``, at most ``max_position_age_s``
        old; no position: not airborne). Speed exactly 0 is ArduCopter's "no estimate" (it streams speed 0,
        direction -180 while its EKF does not estimate wind, e.g. on the ground). Skips return IGNORED and
        are counted in :attr:`report_skipped`."""
        wp = self.params.wind_report
        if not wp.enabled:
            self.ignored += 1
            return IGNORED
        if not (math.isfinite(direction_deg) and math.isfinite(speed_m_s)):
            return self._reject("nonfinite")
        if not 0.0 <= speed_m_s <= self.params.input.max_wind_speed_m_s:
            return self._reject("impossible_value")
        bad = self._check("wind", t_s, sysid)
        if bad:
            return bad
        if not self._report_usable(t_s, speed_m_s == 0.0, airborne):
            self.ignored += 1
            return IGNORED
        t_m = t_s - wp.delay_s
        if self._decimate(t_m, wp.min_interval_s):
            return IGNORED
        th = (direction_deg % 360.0) * DEG
        st = self._wind_update("wind", t_m, -speed_m_s * math.cos(th), -speed_m_s * math.sin(th),
                               wp.sigma_m_s * wp.sigma_m_s)
        if st is not GATED and st != "too_old":
            self._t_report = t_m
        return st

    def wind_cov(self, t_s: float, wind_x_m_s: float, wind_y_m_s: float, var_horiz: float, *,
                 sysid: int | None = None, airborne: bool | None = None) -> str:
        """WIND_COV (231): ``wind_x`` north, ``wind_y`` east (TOWARD), ``var_horiz`` (read per ``[wind_cov]``).
        Airborne and not-an-estimate (an exact zero vector) as for :meth:`wind`."""
        cp = self.params.wind_cov
        if not cp.enabled:
            self.ignored += 1
            return IGNORED
        if not (math.isfinite(wind_x_m_s) and math.isfinite(wind_y_m_s) and math.isfinite(var_horiz)):
            return self._reject("nonfinite")
        if var_horiz < 0.0 or wind_x_m_s * wind_x_m_s + wind_y_m_s * wind_y_m_s > self._max_wind2:
            return self._reject("impossible_value")
        bad = self._check("wind_cov", t_s, sysid)
        if bad:
            return bad
        if not self._report_usable(t_s, wind_x_m_s == 0.0 and wind_y_m_s == 0.0, airborne):
            self.ignored += 1
            return IGNORED
        t_m = t_s - cp.delay_s
        if self._decimate(t_m, cp.min_interval_s):
            return IGNORED
        per_axis = 0.5 * var_horiz if cp.var_horiz_is_variance else 0.5 * var_horiz * var_horiz
        r = per_axis + cp.extra_sigma_m_s * cp.extra_sigma_m_s
        if not r >= self._lo:
            r = self._lo
        st = self._wind_update("wind_cov", t_m, wind_x_m_s, wind_y_m_s, r)
        if st is not GATED and st != "too_old":
            self._t_report = t_m
        return st

    # ---- (b) ground velocity against the attitude-implied air velocity ------------------------------
    def position(self, t_s: float, vn_m_s: float, ve_m_s: float, relative_alt_m: float = math.inf, *,
                 sysid: int | None = None) -> str:
        """GLOBAL_POSITION_INT (33): ground velocity north/east (m/s; wire vx, vy are cm/s) and height (m)."""
        if not (math.isfinite(vn_m_s) and math.isfinite(ve_m_s)) or relative_alt_m != relative_alt_m:
            return self._reject("nonfinite")
        if vn_m_s * vn_m_s + ve_m_s * ve_m_s > self._max_gs2:
            return self._reject("impossible_value")
        bad = self._check("position", t_s, sysid, True)
        if bad:
            return bad
        self._v_meas = (t_s, vn_m_s, ve_m_s)
        self._alt = (t_s, relative_alt_m)
        td, dn, de = self._dr
        dt = t_s - td
        self._dr = (t_s, dn + vn_m_s * dt, de + ve_m_s * dt) if 0.0 < dt <= self.params.input.max_time_jump_s \
            else (t_s, dn, de) if dt > 0.0 else self._dr
        if 0.0 < dt <= self.params.input.max_time_jump_s:   # the track through the air mass (frozen turbulence)
            self._air = (self._air[0] + (vn_m_s - self._w0) * dt, self._air[1] + (ve_m_s - self._w1) * dt)
        dp = self.params.drag
        if not dp.enabled:
            self.ignored += 1
            return IGNORED
        gap = t_s - self._t_gps
        self._t_gps = t_s
        if relative_alt_m < dp.min_relative_alt_m:
            self.drag_skipped["not_airborne"] += 1
            self._v_ok = False
            return PENDING
        if self._tf is None:
            self._tf = t_s
        elif t_s < self._tf:
            self.drag_skipped["late"] += 1       # the filter already moved past it (a newer wind report)
            return PENDING
        if self._v_ok and gap > dp.max_velocity_gap_s:
            self.drag_skipped["velocity_gap"] += 1
            self._v_ok = False
        self._predict_to(t_s)
        return self._velocity_update(t_s, vn_m_s, ve_m_s)

    def attitude(self, t_s: float, roll_rad: float, pitch_rad: float, yaw_rad: float, *,
                 sysid: int | None = None) -> str:
        """ATTITUDE (30): roll, pitch, yaw (rad, NED body Euler angles)."""
        if not (math.isfinite(roll_rad) and math.isfinite(pitch_rad) and math.isfinite(yaw_rad)):
            return self._reject("nonfinite")
        mt = self._max_tilt
        if not (-mt <= roll_rad <= mt and -mt <= pitch_rad <= mt and -4.0 * math.pi <= yaw_rad <= 4.0 * math.pi):
            return self._reject("impossible_value")
        bad = self._check("attitude", t_s, sysid, True)
        if bad:
            return bad
        if not self.params.drag.enabled:
            self.ignored += 1
            return IGNORED
        if self._tf is not None and t_s <= self._tf:
            self.drag_skipped["late"] += 1
            return PENDING
        fn, fe = attitude_specific_force(roll_rad, pitch_rad, yaw_rad)
        att = self._att
        att.append((t_s, fn, fe))
        if len(att) > 1024:                      # attitude without velocity: keep the buffer bounded
            self._f_hold = att.popleft()
        return PENDING

    # ---- (c) airspeed sensor -----------------------------------------------------------------------
    def airspeed(self, t_s: float, airspeed_m_s: float, heading_deg: float, *, sysid: int | None = None) -> str:
        """VFR_HUD (74) from a real airspeed sensor: airspeed along the heading (deg true).

        ``airspeed = (v - W) . h`` is linear in W: with the freshest measured ground velocity v the
        pseudo-measurement ``v . h - airspeed = h . W`` (noise sigma^2 + the velocity's) updates the mean
        with its exact gain. The covariance is kept: the update informs only the component along h, and
        the shared isotropic covariance keeps the larger, perpendicular one (conservative). So this
        source corrects the mean but cannot make the estimate converge on its own (it says so)."""
        ap = self.params.airspeed
        if not ap.enabled:
            self.ignored += 1
            return IGNORED
        if not (math.isfinite(airspeed_m_s) and math.isfinite(heading_deg)):
            return self._reject("nonfinite")
        if not 0.0 <= airspeed_m_s <= self.params.input.max_airspeed_m_s:
            return self._reject("impossible_value")
        bad = self._check("airspeed", t_s, sysid)
        if bad:
            return bad
        tv, vn, ve = self._v_meas
        if airspeed_m_s < ap.min_airspeed_m_s or abs(t_s - tv) > ap.max_velocity_age_s:
            self.ignored += 1
            return IGNORED
        t_m = t_s - ap.delay_s
        tf = self._tf
        if tf is None:
            self._tf = tf = t_m
        elif t_m < tf - self.params.filter.max_lag_s:
            return self._reject("too_old")
        r = ap.sigma_m_s * ap.sigma_m_s + self._r_v
        if t_m > tf:
            self._predict_to(t_m)
        elif t_m < tf:
            r += self._q() * (tf - t_m)
        h0 = math.cos(heading_deg * DEG)
        h1 = math.sin(heading_deg * DEG)
        s = self._cww + r
        y = vn * h0 + ve * h1 - airspeed_m_s - (self._w0 * h0 + self._w1 * h1)
        if not y * y / s <= self._gate1:
            self._gated("airspeed")
            return GATED
        kw = self._cww / s * y
        self._w0 += kw * h0
        self._w1 += kw * h1
        if self._v_ok:
            kv = self._cwv / s * y
            self._v0 += kv * h0
            self._v1 += kv * h1
        return self._accept("airspeed", t_m)

    # ---- generic entry points ------------------------------------------------------------------------

    def feed(self, record: Any, sysid: int | None = None) -> str:
        """Dispatch a typed telemetry record by its ``NAME`` (field names as in ``sim_bridge.vehicle.telemetry``)."""
        name = getattr(record, "NAME", None)
        f = self._dispatch.get(name) if name is not None else None
        if f is None:
            self.ignored += 1
            return IGNORED
        return f(record, sysid)

    def feed_mavlink(self, msg: Any, t_s: float) -> str:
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
        """The estimate at time ``t_s``: the wind predicted to t_s (the filter itself is unchanged)."""
        if not math.isfinite(t_s):
            raise InputError(f"estimate: query time {t_s!r} is not finite")
        fp = self.params.filter
        c = self._cww
        tf = self._tf
        q = self._q()
        if tf is not None and t_s > tf:
            c += q * (t_s - tf)
        c_rand = c                               # the filter's own error: a random walk tracked, averages out
        if self._v_ok:                           # the drag coefficient's error is systematic: not averaged
            xn, xe = self._v0 - self._w0, self._v1 - self._w1
            c += (self.params.drag.coef_rel_sigma * math.sqrt(xn * xn + xe * xe)) ** 2
        c += self._disagreement_var()            # the reports disagree: span the gap (DisagreementParams)
        c = self._lo if c < self._lo else self._hi if c > self._hi else c
        eps = math.sqrt(self._chi2_out * c)
        if self._t_acc is None:
            tau = fp.cold_tau_s + (max(t_s - self._t_start, 0.0) if self._t_start is not None else 0.0)
        else:
            tau = max(t_s - self._t_acc, 0.0)
        recent = fp.source_recent_s
        srcs = tuple(s for s in SOURCES if t_s - self._last_acc[s] <= recent)
        conv = self._n_acc >= fp.converged_min_updates and eps <= fp.converged_max_eps_m_s
        var, mn, me, mvar, span, off, bw, g = self._variability(t_s, eps)
        meps = math.nan
        if span == span:   # the window mean's own estimator error (its random part averaged, the rest not)
            # the filter's error averages over the window as the slower of its own correlation (tau_f = P / q)
            # and the turbulence it lags behind (the window's correlation g in the air mass: a hover's samples
            # all see one gust, so its tracking error does not average either)
            tau_f = c_rand / q if q > 0.0 else span
            cm = c_rand * min(1.0, max(2.0 * tau_f / span, g)) + (c - c_rand)
            # the autopilot reports' bias, the same in every report, in the share the estimates carry of it
            # (about 1 from the reports alone; less where the drag channel also measures the wind)
            cm += (bw * self.params.wind_report.bias_sigma_m_s) ** 2
            meps = math.sqrt(self._chi2_out * (self._lo if cm < self._lo else cm))
        return WindEstimate(t_s, self._w0, self._w1, c, 0.0, c, eps, tau, srcs, conv, self._n_acc,
                            self._dis_on, self.disagreements, var, mn, me, mvar, meps, off)

    def _variability(self, t_s: float, eps: float) -> tuple[float, float, float, float, float, float, float, float]:
        """(r, mean_n, mean_e, r_mean, span, offset_m, bias share, g) of the accepted estimates of the last
        ``variability_window_s`` before t_s taken within ``variability_alt_band_m`` of the current height (a
        climb's lower, slower wind is not the wind up here): r = sqrt(chi2_2(confidence) s^2), s^2 their
        per-axis variance estimated from the spread about their mean, corrected for the samples' correlation,
        s^2 = ss / (2 k (1 - g)) (:meth:`_mean_correlation`; eps_W with fewer than the minimum samples); their
        mean and the radius of the turbulence left in it, r sqrt(g), the span (s) and the
        distance from the UAV to where the mean was measured (the centroid of the samples' track, dead-
        reckoned from the ground velocity, m) and the samples' mean sensitivity to the autopilot reports' bias
        (the window mean's error is this x the bias) and g (:meth:`_mean_correlation`); NaN without
        ``window_mean_output`` or the samples."""
        fp = self.params.filter
        alt = self._alt[1]
        band = fp.variability_alt_band_m
        pts = [p for p in self._var_hist if t_s - fp.variability_window_s <= p[0] <= t_s
               and not (math.isfinite(alt) and math.isfinite(p[3]) and abs(p[3] - alt) > band)]
        if fp.variability_settle_s > 0.0:
            # the last sample outside the band (the climb into it): the estimates lag the wind change for a while
            t_out = max((p[0] for p in self._var_hist if p[0] <= t_s and math.isfinite(alt) and math.isfinite(p[3])
                         and abs(p[3] - alt) > band), default=-math.inf)
            pts = [p for p in pts if p[0] >= t_out + fp.variability_settle_s]
        k = len(pts)
        nan = math.nan
        if k < fp.variability_min_samples:
            # no mean at this height yet (a launch): the latest estimate, eps_W standing in for the spread (the
            # whole window's spread, climb included, covers the launch error less: 90.7 % against 94.2 %)
            return eps, nan, nan, nan, nan, nan, nan, nan
        mn = sum(p[1] for p in pts) / k
        me = sum(p[2] for p in pts) / k
        ss = sum((p[1] - mn) ** 2 + (p[2] - me) ** 2 for p in pts)
        g = self._mean_correlation(pts)
        r = math.sqrt(self._chi2_out * ss / (2.0 * k * max(1.0 - g, MIN_DECORRELATION)))
        if not fp.window_mean_output:
            return r, nan, nan, nan, nan, nan, nan, nan
        span = max(pts[-1][0] - pts[0][0], fp.variability_sample_s)     # the time the mean averages over
        off = math.hypot(self._dr[1] - sum(p[4] for p in pts) / k, self._dr[2] - sum(p[5] for p in pts) / k)
        return r, mn, me, r * math.sqrt(g), span, off, sum(p[8] for p in pts) / k, g

    def _mean_correlation(self, pts: list) -> float:
        """g = var(window mean) / sigma^2 = (1/k^2) sum_ij rho_ij of the window's samples, a the samples' positions
        in the air mass (frozen turbulence, Taylor) and rho(r) the horizontal wind's correlation at separation r,
        summed over both axes: in isotropic (Dryden) turbulence of integral length L = ``turbulence_length_m``
        the component along the separation has f(r) = exp(-r / L), the one across it (1 - r / 2L) exp(-r / L),
        so rho = (f + g) / 2 = (1 - r / 4L) exp(-r / L). 1/k for independent samples; near 1 for a short window
        or a hover in light wind, whose samples all see the same gust. The spread about the window mean then has
        expectation sigma^2 (1 - g) per axis, and the turbulence left in the window mean variance g sigma^2."""
        a = np.array([(p[6], p[7]) for p in pts], dtype=float)
        x = np.hypot(a[:, None, 0] - a[None, :, 0], a[:, None, 1] - a[None, :, 1]) / self.params.filter.turbulence_length_m
        return float(((1.0 - 0.25 * x) * np.exp(-x)).mean())

    def stats(self) -> dict:
        """Counters: rejections by reason, gated / accepted per source, drag-channel skips, resets."""
        return {"rejected": dict(self.rejected), "gated": dict(self.gated), "accepted": dict(self.accepted),
                "drag_skipped": dict(self.drag_skipped), "report_skipped": dict(self.report_skipped),
                "ignored": self.ignored, "decimated": self.decimated, "resets": self.resets, "rebases": self.rebases,
                "disagreements": self.disagreements}
