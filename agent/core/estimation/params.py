"""Parameters of the wind estimator and the fleet wind map, as small validated frozen dataclasses.

One dataclass per section of ``configs/estimator.toml`` (every value is documented there, where it
stands); :data:`SECTIONS` maps section names to classes. The core may not read files, so loading goes
through :func:`agent.adapters.toml_config.load_sections` outside it::

    from agent.adapters.toml_config import load_sections
    secs = load_sections("configs/estimator.toml", SECTIONS)
    params = EstimatorParams.from_sections(secs); fleet = secs["fleet_wind"]

Defaults are the calibrated values (shipped wind logs only, never the hold-out log; see
``bench/estimator.py``). A missing key means the default; a bad value raises ConfigError naming the key.

**One confidence.** eps_W is the radius of the ``confidence`` ellipse, and that confidence is the
planner's (``configs/uav.toml [planner] confidence``): it is an argument where the parameters are built
(:meth:`EstimatorParams.from_sections`, ``EstimatorParams(confidence=...)``,
:class:`~agent.core.estimation.fleet_wind.FleetWindMap` ``(confidence=...)``), default 0.95. The old
``[filter] confidence`` and ``[fleet_wind] confidence`` keys are rejected with an error saying so.

**Drag channel off unless calibrated.** :class:`DragParams` is disabled by default: its coefficients
describe one airframe, and on another one they are wrong by a factor (sim_bridge's 0.144 1/s against
ArduCopter SITL's ~0.3 + quadratic term: the wind diverged to 33 m/s). Enabling it needs ``airframe``
(where the calibration came from: ``ewr calibrate TLOG`` writes the section); :data:`SIM_BRIDGE_DRAG`
is sim_bridge's own vehicle (configs/sim.toml [vehicle]), for the simulator's benches and tests.
"""

from __future__ import annotations

import dataclasses
import math

from agent.core._validate import check, check_finite_range

CONFIDENCE_MOVED = ("is no longer set in the estimator config: eps_W uses the planner's confidence "
                    "(configs/uav.toml [planner] confidence), passed where the parameters are built; remove this key")


def check_confidence(value: float) -> None:
    check(isinstance(value, (int, float)) and 0.5 <= value < 1.0, "confidence", f"{value!r} must be in [0.5, 1)")


def chi2_2dof(confidence: float) -> float:
    """chi2_2(confidence) = -2 ln(1 - confidence): eps_W = sqrt(chi2_2 lambda_max(P))."""
    return -2.0 * math.log(1.0 - confidence)


@dataclasses.dataclass(frozen=True)
class FilterParams:
    """State, process model, gating, covariance bounds and output of the 2-state wind filter."""

    confidence: float | None = None           # removed: the planner's confidence (EstimatorParams.confidence)
    initial_sigma_m_s: float = 10.0           # cold-start 1-sigma per axis of the (zero) prior wind
    process_noise_m2_s3: float = 0.001        # q0: random-walk spectral density floor, (m/s)^2 per s
    process_noise_per_speed2_per_s: float = 0.0025  # prior q += k |W|^2: turbulence grows with the mean wind
    adaptive_process_noise: bool = True       # then q = q0 + gain * (q matched to the estimate's increments)
    adapt_interval_s: float = 2.0             # increments of the estimate over this interval ...
    adapt_time_constant_s: float = 30.0       # ... averaged (exponentially) over this time
    adapt_gain: float = 1.1
    min_sigma_m_s: float = 0.05               # covariance bounds: eigenvalues of P in [min^2, max^2]
    max_sigma_m_s: float = 20.0
    gate_probability: float = 0.9999          # chi-square innovation gate (dof of the measurement)
    reset_after_rejections: int = 12          # consecutive gated updates (no acceptance between) -> reset
    max_lag_s: float = 10.0                   # measurements older than filter time - this are rejected
    converged_min_updates: int = 3            # accepted updates since the last (re)start before converged
    converged_max_eps_m_s: float = 3.0        # ... and eps_W at most this
    cold_tau_s: float = 600.0                 # tau before any accepted update (plus the time since start)
    source_recent_s: float = 10.0             # a source "contributes" if accepted within this
    # wind variability, measured by the UAV itself (WindEstimate.variability_m_s): the spread of its own
    # accepted estimates about their mean over the last variability_window_s (sampled at most once per
    # variability_sample_s); fewer than variability_min_samples in the window: eps_W stands in for it
    variability_window_s: float = 60.0
    variability_sample_s: float = 1.0
    variability_min_samples: int = 8
    variability_alt_band_m: float = 5.0       # only samples within this of the current height (a climb is not the cruise wind)
    variability_settle_s: float = 0.0         # ... and taken at least this long after the UAV entered that band (the
                                              # estimates still lag the climb's wind change: a launch transient)
    # the estimate of the MEAN wind (which an edge's energy follows; WindEstimate.mean_*): the mean of those
    # window samples, not the latest one (which follows the turbulence), with the radius of the turbulence
    # left in it, the spread's radius x sqrt(g), g the window samples' mean correlation in the air mass (the
    # spread itself corrected by 1 / (1 - g)); false: decisions use the latest estimate and the spread
    window_mean_output: bool = True
    turbulence_length_m: float = 150.0        # L_u: MIL-F-8785C at 30 m (physical, not fitted); the same L_u as
                                              # configs/agent.toml [wind_map] turbulence_length_m

    def __post_init__(self) -> None:
        check(self.confidence is None, "confidence", f"{self.confidence!r} {CONFIDENCE_MOVED}")
        check_finite_range("initial_sigma_m_s", self.initial_sigma_m_s, 0.0, 100.0, lo_open=True)
        check_finite_range("process_noise_m2_s3", self.process_noise_m2_s3, 0.0, 100.0, lo_open=True)
        check_finite_range("process_noise_per_speed2_per_s", self.process_noise_per_speed2_per_s, 0.0, 10.0)
        check_finite_range("adapt_interval_s", self.adapt_interval_s, 0.0, 600.0, lo_open=True)
        check_finite_range("adapt_time_constant_s", self.adapt_time_constant_s, self.adapt_interval_s, 1e5)
        check_finite_range("adapt_gain", self.adapt_gain, 0.0, 100.0)
        check_finite_range("min_sigma_m_s", self.min_sigma_m_s, 0.0, 10.0, lo_open=True)
        check_finite_range("max_sigma_m_s", self.max_sigma_m_s, self.min_sigma_m_s, 1000.0)
        check(self.min_sigma_m_s <= self.initial_sigma_m_s <= self.max_sigma_m_s, "initial_sigma_m_s",
              f"{self.initial_sigma_m_s!r} must lie in [min_sigma_m_s, max_sigma_m_s]")
        check(0.5 <= self.gate_probability < 1.0, "gate_probability",
              f"{self.gate_probability!r} must be in [0.5, 1)")
        check(isinstance(self.reset_after_rejections, int) and 1 <= self.reset_after_rejections <= 10_000,
              "reset_after_rejections", f"{self.reset_after_rejections!r} must be an integer in [1, 10000]")
        check_finite_range("max_lag_s", self.max_lag_s, 0.0, 3600.0)
        check(isinstance(self.converged_min_updates, int) and 0 <= self.converged_min_updates <= 10_000,
              "converged_min_updates", f"{self.converged_min_updates!r} must be an integer in [0, 10000]")
        check_finite_range("converged_max_eps_m_s", self.converged_max_eps_m_s, 0.0, 1000.0, lo_open=True)
        check_finite_range("cold_tau_s", self.cold_tau_s, 0.0, 1e7)
        check_finite_range("source_recent_s", self.source_recent_s, 0.0, 1e6, lo_open=True)
        check_finite_range("variability_window_s", self.variability_window_s, 0.0, 1e5, lo_open=True)
        check_finite_range("variability_sample_s", self.variability_sample_s, 0.0, self.variability_window_s)
        check_finite_range("variability_alt_band_m", self.variability_alt_band_m, 0.0, 10000.0, lo_open=True)
        check_finite_range("variability_settle_s", self.variability_settle_s, 0.0, self.variability_window_s)
        check(isinstance(self.variability_min_samples, int) and 2 <= self.variability_min_samples <= 100_000,
              "variability_min_samples", f"{self.variability_min_samples!r} must be an integer in [2, 100000]")
        check(isinstance(self.window_mean_output, bool), "window_mean_output",
              f"{self.window_mean_output!r} must be true or false")
        check_finite_range("turbulence_length_m", self.turbulence_length_m, 0.0, 1e5, lo_open=True)


@dataclasses.dataclass(frozen=True)
class InputParams:
    """What counts as valid telemetry (everything else is rejected and counted by reason)."""

    expected_sysid: int = 1                   # MAVLink system id of our autopilot (0 = accept any)
    max_ground_speed_m_s: float = 60.0        # |GLOBAL_POSITION_INT v| above this is impossible
    max_wind_speed_m_s: float = 60.0          # a WIND / WIND_COV report above this is impossible
    max_airspeed_m_s: float = 80.0            # VFR_HUD airspeed above this (or negative) is impossible
    max_tilt_deg: float = 60.0                # |roll| or |pitch| above this is impossible in cruise
    jump_confirm_s: float = 2.0               # a stamp this far ahead of the newest needs a 2nd consistent one
    max_time_jump_s: float = 30.0             # a stamp this far from the newest time is a jump
    time_rebase_after: int = 20               # this many consecutive, self-consistent jumps: a new time base

    def __post_init__(self) -> None:
        check(isinstance(self.expected_sysid, int) and 0 <= self.expected_sysid <= 255, "expected_sysid",
              f"{self.expected_sysid!r} must be an integer in [0, 255]")
        check_finite_range("max_ground_speed_m_s", self.max_ground_speed_m_s, 0.0, 1000.0, lo_open=True)
        check_finite_range("max_wind_speed_m_s", self.max_wind_speed_m_s, 0.0, 1000.0, lo_open=True)
        check_finite_range("max_airspeed_m_s", self.max_airspeed_m_s, 0.0, 1000.0, lo_open=True)
        check_finite_range("max_tilt_deg", self.max_tilt_deg, 0.0, 89.0, lo_open=True)
        check_finite_range("jump_confirm_s", self.jump_confirm_s, 0.0, 1e6, lo_open=True)
        check_finite_range("max_time_jump_s", self.max_time_jump_s, self.jump_confirm_s, 1e6)
        check(isinstance(self.time_rebase_after, int) and 1 <= self.time_rebase_after <= 100_000,
              "time_rebase_after", f"{self.time_rebase_after!r} must be an integer in [1, 100000]")


@dataclasses.dataclass(frozen=True)
class WindReportParams:
    """(a) WIND (168, ArduPilot): FROM-direction and speed, no uncertainty on the wire."""

    enabled: bool = True
    sigma_m_s: float = 0.8                    # configured 1-sigma per axis (noise + bias + lag of the AHRS)
    delay_s: float = 2.0                      # known sensing delay: the report describes W(t_s - delay_s)
    min_interval_s: float = 2.0               # fuse at most one autopilot report (WIND or WIND_COV) per this
    require_airborne: bool = True             # autopilot reports (WIND and WIND_COV) only while airborne
    min_relative_alt_m: float = 2.0           # airborne (when the caller does not say): GLOBAL_POSITION_INT
    max_position_age_s: float = 2.0           # relative_alt >= this, from a sample at most this old
    bias_sigma_m_s: float = 0.17              # systematic part of sigma_m_s (WIND and WIND_COV): a window mean keeps it

    def __post_init__(self) -> None:
        check_finite_range("sigma_m_s", self.sigma_m_s, 0.0, 100.0, lo_open=True)
        check_finite_range("bias_sigma_m_s", self.bias_sigma_m_s, 0.0, 100.0)
        check_finite_range("delay_s", self.delay_s, 0.0, 600.0)
        check_finite_range("min_interval_s", self.min_interval_s, 0.0, 3600.0)
        check_finite_range("min_relative_alt_m", self.min_relative_alt_m, -1000.0, 10000.0)
        check_finite_range("max_position_age_s", self.max_position_age_s, 0.0, 600.0, lo_open=True)


@dataclasses.dataclass(frozen=True)
class DisagreementParams:
    """The agent's estimate against the autopilot's: a windowed chi-square test on the report innovations.

    For each autopilot report (fused, gated or reset) the normalized innovation nis_k = y^T S^-1 y
    (y = report - the filter's wind before it, S = its covariance + the report's) is kept for the last
    ``window`` reports. If the filter and the reports are consistent, sum nis_k ~ chi2(2N). When the sum
    exceeds chi2_2N(``probability``) (with at least ``min_reports``) they disagree: the estimate says so
    (``disagreement``, counted in ``n_disagreements`` per episode), and eps_W widens by the rule
    ``C_out += (max over the window of |y_k|^2) / 2`` per axis, so the confidence ellipse spans the largest
    gap between the two estimates in the window (eps_W >= sqrt(chi2_2(confidence) / 2) max |y| = 1.73 max |y|
    at 95 %)."""

    enabled: bool = True
    window: int = 10                          # autopilot reports in the test window
    min_reports: int = 3                      # no verdict on fewer
    probability: float = 0.999                # chi-square quantile of the window test (2 N dof)
    widen: bool = True                        # widen eps_W while they disagree (the rule above)

    def __post_init__(self) -> None:
        check(isinstance(self.window, int) and 1 <= self.window <= 1000, "window",
              f"{self.window!r} must be an integer in [1, 1000]")
        check(isinstance(self.min_reports, int) and 1 <= self.min_reports <= self.window, "min_reports",
              f"{self.min_reports!r} must be an integer in [1, window]")
        check(0.5 <= self.probability < 1.0, "probability", f"{self.probability!r} must be in [0.5, 1)")


@dataclasses.dataclass(frozen=True)
class WindCovParams:
    """(a) WIND_COV (231, PX4): x/y TOWARD (north/east) and var_horiz."""

    enabled: bool = True
    var_horiz_is_variance: bool = True        # PX4: var_horiz = var_n + var_e in (m/s)^2; false: spec 1-sigma m/s
    extra_sigma_m_s: float = 0.7              # added per axis (root-sum-square): bias and lag PX4 does not report
    delay_s: float = 2.0                      # known sensing delay, as for WIND
    min_interval_s: float = 2.0               # as for WIND (one clock for both reports)

    def __post_init__(self) -> None:
        check_finite_range("extra_sigma_m_s", self.extra_sigma_m_s, 0.0, 100.0)
        check_finite_range("delay_s", self.delay_s, 0.0, 600.0)
        check_finite_range("min_interval_s", self.min_interval_s, 0.0, 3600.0)


@dataclasses.dataclass(frozen=True)
class DragParams:
    """(b) Ground velocity against the air velocity implied by attitude through the momentum-drag model."""

    enabled: bool = False                     # off unless calibrated for this airframe (then ``airframe`` says how)
    airframe: str = ""                        # the calibration's source (``ewr calibrate`` writes it)
    mcoef_per_s: float = 0.144                # rotor momentum-drag coefficient (1/s), like EKF2_MCOEF
    bcoef_kg_m2: float = 0.0                  # bluff-body ballistic coefficient (EKF2_BCOEF_X; 0 = off)
    air_density_kg_m3: float = 1.225
    coef_rel_sigma: float = 0.0               # 1-sigma relative error of the coefficient (systematic)
    velocity_sigma_m_s: float = 0.05          # GLOBAL_POSITION_INT velocity noise per axis (1-sigma)
    attitude_sigma_deg: float = 0.2           # ATTITUDE roll/pitch noise (1-sigma, per sample)
    accel_noise_m2_s3: float = 0.0005         # unmodelled specific force, white, density (m/s^2)^2 / Hz
    max_attitude_age_s: float = 0.3           # hold the last attitude at most this long
    max_velocity_gap_s: float = 1.0           # a longer gap between velocity samples restarts the channel
    min_relative_alt_m: float = 2.0           # below this height the drag model does not apply (ground)

    def __post_init__(self) -> None:
        check(not self.enabled or bool(self.airframe.strip()), "enabled",
              "true needs 'airframe' (where the drag coefficients were calibrated): the coefficients describe one "
              "airframe; fit yours with `ewr calibrate TLOG` and paste its [drag] section")
        check_finite_range("mcoef_per_s", self.mcoef_per_s, 0.0, 10.0, lo_open=True)
        check_finite_range("bcoef_kg_m2", self.bcoef_kg_m2, 0.0, 1e4)
        check_finite_range("air_density_kg_m3", self.air_density_kg_m3, 0.0, 5.0, lo_open=True)
        check_finite_range("coef_rel_sigma", self.coef_rel_sigma, 0.0, 1.0)
        check_finite_range("velocity_sigma_m_s", self.velocity_sigma_m_s, 0.0, 10.0, lo_open=True)
        check_finite_range("attitude_sigma_deg", self.attitude_sigma_deg, 0.0, 10.0)
        check_finite_range("accel_noise_m2_s3", self.accel_noise_m2_s3, 0.0, 100.0)
        check_finite_range("max_attitude_age_s", self.max_attitude_age_s, 0.0, 60.0, lo_open=True)
        check_finite_range("max_velocity_gap_s", self.max_velocity_gap_s, 0.0, 600.0, lo_open=True)
        check_finite_range("min_relative_alt_m", self.min_relative_alt_m, -1000.0, 10000.0)


@dataclasses.dataclass(frozen=True)
class AirspeedParams:
    """(c) An airspeed sensor (VFR_HUD airspeed along the heading). Off by default: a copter has none,
    and its VFR_HUD airspeed is synthetic (|v_ground - the autopilot's wind estimate|), so fusing it
    would count the autopilot's wind estimate twice."""

    enabled: bool = False
    sigma_m_s: float = 0.5                    # sensor 1-sigma (m/s)
    delay_s: float = 0.0
    min_airspeed_m_s: float = 3.0             # a pitot below this reads nothing useful
    max_velocity_age_s: float = 0.3           # the ground velocity paired with it must be this fresh

    def __post_init__(self) -> None:
        check_finite_range("sigma_m_s", self.sigma_m_s, 0.0, 100.0, lo_open=True)
        check_finite_range("delay_s", self.delay_s, 0.0, 600.0)
        check_finite_range("min_airspeed_m_s", self.min_airspeed_m_s, 0.0, 100.0)
        check_finite_range("max_velocity_age_s", self.max_velocity_age_s, 0.0, 60.0, lo_open=True)


@dataclasses.dataclass(frozen=True)
class FleetWindParams:
    """Fusion of several UAVs' estimates (+ a truck anemometer) into per-edge wind (``[fleet_wind]``)."""

    confidence: float | None = None           # removed: the planner's confidence (FleetWindMap(confidence=))
    k_nearest: int = 4                        # observations fused per edge (smallest inflated variance)
    distance_sigma_m_s_at_1km: float = 0.5    # per-axis sigma of the wind difference 1 km apart ...
    distance_hurst: float = 0.5               # ... growing as d^H (0.5: sqrt, the measured structure; 1: linear)
    age_q_m2_s3: float | None = None          # renamed: observation_age_q_m2_s3 (a different quantity than [wind_map]'s)
    observation_age_q_m2_s3: float = 0.02     # growth of a fused observation's per-axis variance with its age, (m/s)^2 per s
    felt_sigma_frac: float = 0.14             # per-axis sigma of a source's felt wind about the mean wind, x |W|
    felt_length_m: float = 150.0              # correlation length of that felt error between sources ...
    felt_shared: float = 0.0                  # ... plus this correlation at any distance (the filters' common lag)
    tau_per_km_s: float = 30.0                # staleness added per km (advection time of the structure)
    max_age_s: float = 1800.0                 # observations older than this are dropped
    trail_spacing_m: float = 250.0            # keep a UAV's past estimates every this many metres ...
    trail_length: int = 16                    # ... up to this many per source (the newest always kept)
    use_unconverged: bool = False             # fuse estimates that say converged = False
    no_data_sigma_m_s: float = 10.0           # an edge with no observation: zero mean, this sigma ...
    no_data_tau_s: float = 3600.0             # ... and this tau
    anemometer_height_m: float = 3.0          # truck mast height
    flight_alt_m: float = 30.0                # altitude the edges are flown at
    profile_exponent: float = 1.0 / 7.0       # power-law profile from the mast to the flight altitude
    anemometer_rel_sigma: float = 0.15        # profile-correction error, a fraction of |W| (per axis)
    max_sigma_m_s: float = 20.0               # per-edge sigma never reported above this
    # the arrival age term (FleetWindMap.edge_wind from_ne_m): configs/agent.toml [wind_map] age_q_m2_s3 and
    # arrival_speed_m_s (their one definition, agent.core.wind.StructureFunction), handed in by the decision
    # pipeline (agent.core.pipeline.fleet_map); not [fleet_wind] keys (the loader refuses them there)
    arrival_age_q_m2_s3: float = 0.0001
    arrival_speed_m_s: float = 8.0
    shared_fraction: float = 0.0              # alpha: the part of the sources' common error claimed as shared (0: none)

    def __post_init__(self) -> None:
        check(self.confidence is None, "confidence", f"{self.confidence!r} {CONFIDENCE_MOVED}")
        check(isinstance(self.k_nearest, int) and 1 <= self.k_nearest <= 1000, "k_nearest",
              f"{self.k_nearest!r} must be an integer in [1, 1000]")
        check_finite_range("distance_sigma_m_s_at_1km", self.distance_sigma_m_s_at_1km, 0.0, 100.0)
        check_finite_range("distance_hurst", self.distance_hurst, 0.0, 1.0, lo_open=True)
        check(self.age_q_m2_s3 is None, "age_q_m2_s3",
              f"{self.age_q_m2_s3!r}: renamed observation_age_q_m2_s3 (how fast an observation's variance grows with "
              "its age); configs/agent.toml [wind_map] age_q_m2_s3 is the mean wind's random walk until arrival")
        check_finite_range("observation_age_q_m2_s3", self.observation_age_q_m2_s3, 0.0, 100.0)
        check_finite_range("felt_sigma_frac", self.felt_sigma_frac, 0.0, 5.0)
        check_finite_range("felt_length_m", self.felt_length_m, 0.0, 1e5)
        check_finite_range("felt_shared", self.felt_shared, 0.0, 1.0)
        check_finite_range("tau_per_km_s", self.tau_per_km_s, 0.0, 1e5)
        check_finite_range("max_age_s", self.max_age_s, 0.0, 1e7, lo_open=True)
        check_finite_range("trail_spacing_m", self.trail_spacing_m, 0.0, 1e6)
        check(isinstance(self.trail_length, int) and 1 <= self.trail_length <= 10_000, "trail_length",
              f"{self.trail_length!r} must be an integer in [1, 10000]")
        check_finite_range("no_data_sigma_m_s", self.no_data_sigma_m_s, 0.0, 1000.0, lo_open=True)
        check_finite_range("no_data_tau_s", self.no_data_tau_s, 0.0, 1e7)
        check_finite_range("anemometer_height_m", self.anemometer_height_m, 0.0, 1000.0, lo_open=True)
        check_finite_range("flight_alt_m", self.flight_alt_m, 0.0, 5000.0, lo_open=True)
        check_finite_range("profile_exponent", self.profile_exponent, 0.0, 1.0)
        check_finite_range("anemometer_rel_sigma", self.anemometer_rel_sigma, 0.0, 10.0)
        check_finite_range("max_sigma_m_s", self.max_sigma_m_s, 0.0, 1000.0, lo_open=True)
        check_finite_range("arrival_age_q_m2_s3", self.arrival_age_q_m2_s3, 0.0, 100.0)
        check_finite_range("arrival_speed_m_s", self.arrival_speed_m_s, 0.0, 100.0, lo_open=True)
        check_finite_range("shared_fraction", self.shared_fraction, 0.0, 1.0)


@dataclasses.dataclass(frozen=True)
class EstimatorParams:
    """Everything :class:`agent.core.estimation.estimator.WindEstimator` needs (one object).

    ``confidence`` is the planner's (configs/uav.toml [planner] confidence), not a key of estimator.toml."""

    confidence: float = 0.95                  # eps_W is the radius of this confidence ellipse
    filter: FilterParams = dataclasses.field(default_factory=FilterParams)
    input: InputParams = dataclasses.field(default_factory=InputParams)
    wind_report: WindReportParams = dataclasses.field(default_factory=WindReportParams)
    wind_cov: WindCovParams = dataclasses.field(default_factory=WindCovParams)
    drag: DragParams = dataclasses.field(default_factory=DragParams)
    airspeed: AirspeedParams = dataclasses.field(default_factory=AirspeedParams)
    disagreement: DisagreementParams = dataclasses.field(default_factory=DisagreementParams)

    def __post_init__(self) -> None:
        check_confidence(self.confidence)

    @property
    def chi2_2dof(self) -> float:
        """chi2_2(confidence): eps_W = sqrt(chi2_2 lambda_max(P))."""
        return chi2_2dof(self.confidence)

    @classmethod
    def from_sections(cls, secs: dict, confidence: float = 0.95) -> "EstimatorParams":
        """Bundle the sections loaded with :data:`SECTIONS` (``fleet_wind`` is ignored here) with the
        planner's ``confidence`` (configs/uav.toml [planner] confidence; 0.95 is its default)."""
        return cls(confidence=confidence, **{k: secs[k] for k in _ESTIMATOR_SECTIONS if k in secs})


_ESTIMATOR_SECTIONS = ("filter", "input", "wind_report", "wind_cov", "drag", "airspeed", "disagreement")

# sim_bridge's own vehicle (configs/sim.toml [vehicle] drag_mcoef_per_s / drag_bcoef_kg_m2, [telemetry] noise):
# the drag channel calibrated for the simulator, for its benches and tests (never a real airframe)
SIM_BRIDGE_DRAG = DragParams(enabled=True, airframe="sim_bridge vehicle (configs/sim.toml [vehicle])",
                             mcoef_per_s=0.144, bcoef_kg_m2=0.0)


def sim_bridge_params(base: EstimatorParams | None = None) -> EstimatorParams:
    """``base`` (default: the defaults) with the drag channel calibrated for sim_bridge's vehicle."""
    return dataclasses.replace(base or EstimatorParams(), drag=SIM_BRIDGE_DRAG)


# TOML section -> dataclass of configs/estimator.toml
SECTIONS: dict[str, type] = {
    "filter": FilterParams, "input": InputParams, "wind_report": WindReportParams, "wind_cov": WindCovParams,
    "drag": DragParams, "airspeed": AirspeedParams, "disagreement": DisagreementParams,
    "fleet_wind": FleetWindParams,
}
