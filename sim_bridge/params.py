"""Parameters of the simulator's truth models, as small validated frozen dataclasses.

One dataclass per section of ``configs/sim.toml`` (each value is documented there, where it stands):

=================  =========================  ==============================================
TOML section       dataclass                  used by
=================  =========================  ==============================================
``[replay]``       :class:`ReplayParams`       :class:`sim_bridge.wind.field.TrueWindField`
``[wind_profile]`` :class:`WindProfileParams`  idem (10 m log mean to flight altitude)
``[turbulence]``   :class:`TurbulenceParams`   idem (Dryden, MIL-F-8785C / MIL-HDBK-1797)
``[gusts]``        :class:`DiscreteGustParams` idem (1-cosine discrete gusts)
``[spatial]``      :class:`SpatialParams`      idem (gust zones, vortex, linear shear)
``[vehicle]``      :class:`VehicleParams`      :class:`sim_bridge.vehicle.physics.VehicleTruth`
``[power_model]``  ``agent.core.params.PowerModelParams`` (Liu et al. 2017, same defaults as the planner)
``[battery]``      :class:`PackModelParams`      :class:`sim_bridge.vehicle.physics.Battery`
``[soc_estimate]`` :class:`SocEstimateParams`  the autopilot's coulomb counter
``[telemetry]``    :class:`TelemetryParams`    :class:`sim_bridge.vehicle.telemetry.TelemetrySynth`
=================  =========================  ==============================================

A missing section or key means the default below; an unknown key, a wrong type or an out-of-range
value raises :class:`agent.core.errors.ConfigError` naming the file, the section and the key
(through :func:`agent.adapters.toml_config.load_sections`). Use :func:`load_sim_config`.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

from agent.adapters.toml_config import CONFIG_DIR, load_sections
from agent.core._validate import check, check_finite_range
from agent.core.params import PowerModelParams

DEFAULT_SIM_CONFIG = CONFIG_DIR / "sim.toml"

# A LiPo cell's open-circuit voltage against state of charge (typical resting curve, 5 % steps).
LIPO_OCV_SOC: tuple[float, ...] = tuple(round(0.05 * i, 2) for i in range(21))
LIPO_OCV_V_PER_CELL: tuple[float, ...] = (
    3.27, 3.61, 3.69, 3.71, 3.73, 3.75, 3.77, 3.79, 3.80, 3.82, 3.84,
    3.85, 3.87, 3.91, 3.95, 3.98, 4.02, 4.08, 4.11, 4.15, 4.20,
)


@dataclasses.dataclass(frozen=True)
class ReplayParams:
    """Time compression of the log: ``t_log = t_first + start_offset_s + speedup * t_sim``."""

    speedup: float = 1.0            # log seconds per simulated second (1 = real time)
    start_offset_s: float = 0.0     # where in the log the mission starts, seconds after its first row
    window_s: float = 0.0           # > 0: ignore speedup, fit the rest of the log into window_s sim seconds
    wrap: bool = False              # past the end of the log: wrap around (True) or hold the last row

    def __post_init__(self) -> None:
        check_finite_range("speedup", self.speedup, 0.0, 1e7, lo_open=True)
        check_finite_range("start_offset_s", self.start_offset_s, 0.0, 1e10)
        check_finite_range("window_s", self.window_s, 0.0, 1e9)


@dataclasses.dataclass(frozen=True)
class WindProfileParams:
    """Vertical profile of the mean wind, from the anemometer height (10 m) to flight altitude."""

    law: str = "power"              # "power": U(z) = U_ref (z / z_ref)^alpha; "log": U ~ ln(z / z0)
    power_exponent: float = 1.0 / 7.0   # alpha of the power law (1/7: neutral, open terrain)
    roughness_length_m: float = 0.03    # z0 of the log law (0.03 m: open flat terrain, grass)
    min_height_m: float = 2.0       # heights below this use this height (the profile vanishes at the ground)

    def __post_init__(self) -> None:
        check(self.law in ("power", "log"), "law", f"{self.law!r} must be 'power' or 'log'")
        check_finite_range("power_exponent", self.power_exponent, 0.0, 1.0)
        check_finite_range("roughness_length_m", self.roughness_length_m, 0.0, 5.0, lo_open=True)
        check_finite_range("min_height_m", self.min_height_m, 0.0, 100.0, lo_open=True)
        check(self.law != "log" or self.min_height_m > self.roughness_length_m, "min_height_m",
              f"{self.min_height_m!r} must exceed roughness_length_m for the log law")


@dataclasses.dataclass(frozen=True)
class TurbulenceParams:
    """Dryden continuous turbulence, MIL-F-8785C low-altitude model (h < 1000 ft)."""

    enabled: bool = True
    intensity_scale: float = 1.0    # multiplies sigma_u, sigma_v, sigma_w (1 = the MIL-F-8785C values)
    use_log_gusts: bool = True      # where the log has a gust: sigma_u(10 m) >= (gust - mean) / gust_peak_factor
    gust_peak_factor: float = 3.0   # reported gust ~ mean + peak_factor * sigma_u (peak of a 3-5 s window)
    min_airspeed_m_s: float = 1.0   # floor of V in the forming filters (frozen turbulence needs V > 0)
    vertical: bool = True           # also generate the vertical component w

    def __post_init__(self) -> None:
        check_finite_range("intensity_scale", self.intensity_scale, 0.0, 10.0)
        check_finite_range("gust_peak_factor", self.gust_peak_factor, 1.0, 10.0)
        check_finite_range("min_airspeed_m_s", self.min_airspeed_m_s, 0.0, 50.0, lo_open=True)


@dataclasses.dataclass(frozen=True)
class DiscreteGustParams:
    """1-cosine discrete gusts (MIL-F-8785C shape) arriving as a seeded Poisson process per vehicle."""

    enabled: bool = True
    rate_per_min: float = 0.5       # mean number of gusts per simulated minute
    amplitude_sigma: float = 2.0    # gust peak in multiples of the local sigma_u
    amplitude_spread_frac: float = 0.25  # peak drawn uniformly in amplitude * [1 - s, 1 + s]
    duration_min_s: float = 2.0     # gust duration (0 -> peak -> 0) drawn uniformly in [min, max]
    duration_max_s: float = 8.0
    direction_spread_deg: float = 30.0   # gust direction: the mean wind direction +- this, uniform
    only_without_log_gust: bool = True   # no discrete gusts while the log reports its own gust

    def __post_init__(self) -> None:
        check_finite_range("rate_per_min", self.rate_per_min, 0.0, 600.0)
        check_finite_range("amplitude_sigma", self.amplitude_sigma, 0.0, 10.0)
        check_finite_range("amplitude_spread_frac", self.amplitude_spread_frac, 0.0, 1.0)
        check_finite_range("duration_min_s", self.duration_min_s, 0.0, 600.0, lo_open=True)
        check_finite_range("duration_max_s", self.duration_max_s, self.duration_min_s, 600.0)
        check_finite_range("direction_spread_deg", self.direction_spread_deg, 0.0, 180.0)


@dataclasses.dataclass(frozen=True)
class SpatialParams:
    """Seeded spatial structure over the delivery area (centred on the local origin)."""

    enabled: bool = True
    area_radius_m: float = 5000.0   # structures are placed inside this disc
    gust_zones: int = 3             # number of gust zones (Gaussian bumps of amplified mean and turbulence)
    zone_radius_min_m: float = 300.0
    zone_radius_max_m: float = 1200.0
    zone_mean_gain_min: float = 1.1     # mean wind multiplied by up to this at a zone centre
    zone_mean_gain_max: float = 1.4
    zone_turbulence_gain_min: float = 1.5  # turbulence sigmas multiplied by up to this at a zone centre
    zone_turbulence_gain_max: float = 2.5
    vortex: bool = True             # one Lamb-Oseen vortex (a local circulation) somewhere in the area
    vortex_core_radius_m: float = 500.0
    vortex_max_speed_m_s: float = 2.0   # peak tangential speed (at 1.12 core radii)
    shear_m_s_per_km: float = 0.4   # horizontal linear shear of the mean speed along a random axis

    def __post_init__(self) -> None:
        check_finite_range("area_radius_m", self.area_radius_m, 0.0, 1e6, lo_open=True)
        check(isinstance(self.gust_zones, int) and 0 <= self.gust_zones <= 100, "gust_zones",
              f"{self.gust_zones!r} must be an integer in [0, 100]")
        check_finite_range("zone_radius_min_m", self.zone_radius_min_m, 0.0, 1e6, lo_open=True)
        check_finite_range("zone_radius_max_m", self.zone_radius_max_m, self.zone_radius_min_m, 1e6)
        check_finite_range("zone_mean_gain_min", self.zone_mean_gain_min, 0.0, 10.0)
        check_finite_range("zone_mean_gain_max", self.zone_mean_gain_max, self.zone_mean_gain_min, 10.0)
        check_finite_range("zone_turbulence_gain_min", self.zone_turbulence_gain_min, 0.0, 10.0)
        check_finite_range("zone_turbulence_gain_max", self.zone_turbulence_gain_max,
                           self.zone_turbulence_gain_min, 10.0)
        check_finite_range("vortex_core_radius_m", self.vortex_core_radius_m, 0.0, 1e6, lo_open=True)
        check_finite_range("vortex_max_speed_m_s", self.vortex_max_speed_m_s, 0.0, 50.0)
        check_finite_range("shear_m_s_per_km", self.shear_m_s_per_km, 0.0, 50.0)


@dataclasses.dataclass(frozen=True)
class WindFieldParams:
    """Everything :class:`sim_bridge.wind.field.TrueWindField` needs (a bundle of sections, not a section)."""

    replay: ReplayParams = dataclasses.field(default_factory=ReplayParams)
    profile: WindProfileParams = dataclasses.field(default_factory=WindProfileParams)
    turbulence: TurbulenceParams = dataclasses.field(default_factory=TurbulenceParams)
    gusts: DiscreteGustParams = dataclasses.field(default_factory=DiscreteGustParams)
    spatial: SpatialParams = dataclasses.field(default_factory=SpatialParams)


@dataclasses.dataclass(frozen=True)
class VehicleParams:
    """Multirotor point-mass truth: guidance, response, drag/attitude and power."""

    airspeed_m_s: float = 12.0      # V_A held along the track (crabbing into the crosswind)
    max_airspeed_m_s: float = 20.0  # airspeed limit of the velocity command
    velocity_time_constant_s: float = 1.0   # first-order ground-velocity response
    max_tilt_deg: float = 35.0      # tilt limit (total lean angle)
    approach_decel_m_s2: float = 2.0    # speed limited to sqrt(2 a d) approaching a target
    position_gain_per_s: float = 0.5    # and to k d near it (position hold; 0.5 with tau 1 s: damping 0.71)
    acceptance_radius_m: float = 2.0    # horizontal distance at which a target counts as reached
    alt_acceptance_m: float = 1.0       # vertical tolerance for reaching a target
    climb_rate_m_s: float = 2.5     # max climb (takeoff) rate
    descent_rate_m_s: float = 1.5   # max descent rate
    land_speed_m_s: float = 0.5     # final landing descent rate (below land_slow_alt_m)
    land_slow_alt_m: float = 10.0
    alt_gain_per_s: float = 1.0     # vertical speed command = gain * altitude error (then clipped)
    vertical_time_constant_s: float = 0.5   # first-order vertical-velocity response
    nav_min_alt_m: float = 2.0      # no horizontal motion below this altitude after takeoff
    wind_adapt_time_constant_s: float = 2.0  # lag of the wind the controller implicitly compensates
    no_crab_along_frac: float = 0.3  # crosswind >= airspeed: keep this fraction of V_A along track
    body_mass_kg: float = 1.5       # airframe + battery (the power model's mass without payload)
    cruise_power_w: float = 180.0   # P_0: calibration scale = cruise_power_w / P_liu(V_A, body mass)
    climb_efficiency: float = 0.7   # climb power = m g v_climb / efficiency
    descent_power_recovery: float = 0.5  # descending through the air saves this share of m g |v| / eff
    min_power_frac: float = 0.5     # airborne power never below this share of the level-flight power
    avionics_power_w: float = 0.0   # constant draw while armed (0: included in P_0)
    drag_mcoef_per_s: float = 0.144  # linear (rotor momentum) drag: a = mcoef * v_air, like EKF2_MCOEF
    drag_bcoef_kg_m2: float = 0.0   # bluff-body ballistic coefficient: a = rho v^2 / (2 B) (0 = off)
    air_density_kg_m3: float = 1.225
    hover_throttle: float = 0.4     # throttle fraction at hover thrust (throttle ~ sqrt(thrust))

    def __post_init__(self) -> None:
        check_finite_range("airspeed_m_s", self.airspeed_m_s, 0.0, 60.0, lo_open=True)
        check_finite_range("max_airspeed_m_s", self.max_airspeed_m_s, self.airspeed_m_s, 100.0)
        check_finite_range("velocity_time_constant_s", self.velocity_time_constant_s, 0.0, 60.0, lo_open=True)
        check_finite_range("max_tilt_deg", self.max_tilt_deg, 0.0, 80.0, lo_open=True)
        check_finite_range("approach_decel_m_s2", self.approach_decel_m_s2, 0.0, 50.0, lo_open=True)
        check_finite_range("position_gain_per_s", self.position_gain_per_s, 0.0, 50.0, lo_open=True)
        check_finite_range("acceptance_radius_m", self.acceptance_radius_m, 0.0, 1000.0, lo_open=True)
        check_finite_range("alt_acceptance_m", self.alt_acceptance_m, 0.0, 100.0, lo_open=True)
        check_finite_range("climb_rate_m_s", self.climb_rate_m_s, 0.0, 30.0, lo_open=True)
        check_finite_range("descent_rate_m_s", self.descent_rate_m_s, 0.0, 30.0, lo_open=True)
        check_finite_range("land_speed_m_s", self.land_speed_m_s, 0.0, 30.0, lo_open=True)
        check_finite_range("land_slow_alt_m", self.land_slow_alt_m, 0.0, 1000.0)
        check_finite_range("alt_gain_per_s", self.alt_gain_per_s, 0.0, 50.0, lo_open=True)
        check_finite_range("vertical_time_constant_s", self.vertical_time_constant_s, 0.0, 60.0, lo_open=True)
        check_finite_range("nav_min_alt_m", self.nav_min_alt_m, 0.0, 1000.0)
        check_finite_range("wind_adapt_time_constant_s", self.wind_adapt_time_constant_s, 0.0, 600.0, lo_open=True)
        check_finite_range("no_crab_along_frac", self.no_crab_along_frac, 0.0, 1.0)
        check_finite_range("body_mass_kg", self.body_mass_kg, 0.0, 1000.0, lo_open=True)
        check_finite_range("cruise_power_w", self.cruise_power_w, 0.0, 1e5, lo_open=True)
        check_finite_range("climb_efficiency", self.climb_efficiency, 0.0, 1.0, lo_open=True)
        check_finite_range("descent_power_recovery", self.descent_power_recovery, 0.0, 1.0)
        check_finite_range("min_power_frac", self.min_power_frac, 0.0, 1.0)
        check_finite_range("avionics_power_w", self.avionics_power_w, 0.0, 1e4)
        check_finite_range("drag_mcoef_per_s", self.drag_mcoef_per_s, 0.0, 10.0, lo_open=True)
        check_finite_range("drag_bcoef_kg_m2", self.drag_bcoef_kg_m2, 0.0, 1e4)
        check_finite_range("air_density_kg_m3", self.air_density_kg_m3, 0.0, 5.0, lo_open=True)
        check_finite_range("hover_throttle", self.hover_throttle, 0.0, 1.0, lo_open=True)


@dataclasses.dataclass(frozen=True)
class PackModelParams:
    """Equivalent circuit of an nS LiPo pack: OCV(SOC) - R0 I - (R1 || C) polarization; cutoff voltage."""

    capacity_wh: float = 100.0      # E_max: energy of the OCV curve from full to empty (nominal)
    capacity_true_frac: float = 1.0  # true capacity / nominal (ageing); the estimate assumes nominal
    cells: int = 4                  # series cells (4S)
    ocv_soc: tuple[float, ...] = LIPO_OCV_SOC            # SOC grid of the OCV curve, increasing, 0..1
    ocv_v_per_cell: tuple[float, ...] = LIPO_OCV_V_PER_CELL  # resting cell voltage at each grid point
    r0_ohm: float = 0.025           # pack ohmic resistance (cells + wiring): instant sag R0 I
    r1_ohm: float = 0.015           # polarization resistance of the RC branch
    rc_time_constant_s: float = 20.0    # R1 C of the polarization branch
    cutoff_v_per_cell: float = 3.2  # terminal voltage below cells * this in the air = brown-out (crash)
    initial_soc: float = 1.0        # true state of charge at the start

    def __post_init__(self) -> None:
        check_finite_range("capacity_wh", self.capacity_wh, 0.0, 1e5, lo_open=True)
        check_finite_range("capacity_true_frac", self.capacity_true_frac, 0.0, 2.0, lo_open=True)
        check(isinstance(self.cells, int) and 1 <= self.cells <= 24, "cells", f"{self.cells!r} must be 1..24")
        check(len(self.ocv_soc) >= 2 and len(self.ocv_soc) == len(self.ocv_v_per_cell), "ocv_soc",
              "ocv_soc and ocv_v_per_cell must have the same length >= 2")
        check(abs(self.ocv_soc[0]) < 1e-9 and abs(self.ocv_soc[-1] - 1.0) < 1e-9
              and all(b > a for a, b in zip(self.ocv_soc, self.ocv_soc[1:])), "ocv_soc",
              "must increase strictly from 0 to 1")
        check(all(math.isfinite(v) and 0.0 < v < 10.0 for v in self.ocv_v_per_cell)
              and all(b >= a for a, b in zip(self.ocv_v_per_cell, self.ocv_v_per_cell[1:])),
              "ocv_v_per_cell", "must be finite cell voltages in (0, 10) V, non-decreasing")
        check_finite_range("r0_ohm", self.r0_ohm, 0.0, 10.0, lo_open=True)
        check_finite_range("r1_ohm", self.r1_ohm, 0.0, 10.0)
        check_finite_range("rc_time_constant_s", self.rc_time_constant_s, 0.0, 1e5, lo_open=True)
        check_finite_range("cutoff_v_per_cell", self.cutoff_v_per_cell, 0.0, self.ocv_v_per_cell[-1])
        check_finite_range("initial_soc", self.initial_soc, 0.0, 1.0)


@dataclasses.dataclass(frozen=True)
class SocEstimateParams:
    """The autopilot's state-of-charge estimate (coulomb counting with a biased current sensor)."""

    current_gain_error_max_frac: float = 0.012   # current sensor scale error drawn in +- this (seeded)
    current_offset_max_a: float = 0.05           # current sensor offset drawn in +- this (seeded)
    initial_soc_error_max_frac: float = 0.005    # error of the initial SOC (voltage-based) in +- this
    soc_error_frac: float = 0.02    # hard bound |SOC_est - SOC_true| <= this (planner: margin.soc_error_frac)

    def __post_init__(self) -> None:
        check_finite_range("current_gain_error_max_frac", self.current_gain_error_max_frac, 0.0, 0.5)
        check_finite_range("current_offset_max_a", self.current_offset_max_a, 0.0, 10.0)
        check_finite_range("initial_soc_error_max_frac", self.initial_soc_error_max_frac, 0.0, 0.5)
        check_finite_range("soc_error_frac", self.soc_error_frac, 0.0, 0.5)


@dataclasses.dataclass(frozen=True)
class TelemetryParams:
    """What the simulated autopilot reports: origin, stream rates, delays, noise, its wind estimate."""

    origin_lat_deg: float = 41.4117     # local flat-earth origin (north-east frame origin)
    origin_lon_deg: float = -81.8498
    origin_alt_msl_m: float = 241.0     # home altitude above mean sea level
    position_rate_hz: float = 10.0      # GLOBAL_POSITION_INT (33); 0 disables a stream
    attitude_rate_hz: float = 20.0      # ATTITUDE (30)
    vfr_hud_rate_hz: float = 4.0        # VFR_HUD (74)
    battery_rate_hz: float = 1.0        # BATTERY_STATUS (147)
    wind_rate_hz: float = 2.0           # WIND (168, ArduPilot)
    wind_cov_rate_hz: float = 2.0       # WIND_COV (231, PX4)
    position_delay_s: float = 0.1       # measurement time to delivery time, per stream
    attitude_delay_s: float = 0.02
    vfr_hud_delay_s: float = 0.05
    battery_delay_s: float = 0.2
    wind_delay_s: float = 0.1
    wind_cov_delay_s: float = 0.1
    position_noise_m: float = 0.3       # 1-sigma, white, per horizontal axis
    alt_noise_m: float = 0.2
    velocity_noise_m_s: float = 0.05
    attitude_noise_deg: float = 0.2
    rate_noise_deg_s: float = 0.5
    voltage_noise_v: float = 0.02
    current_noise_a: float = 0.05
    wind_estimate_time_constant_s: float = 5.0  # the autopilot's wind estimate lags the truth by this
    wind_estimate_bias_max_m_s: float = 0.3     # plus a constant bias per axis drawn in +- this (seeded)
    wind_estimate_noise_m_s: float = 0.2        # plus white noise per axis per report
    wind_cov_sigma_m_s: float = 0.5     # 1-sigma per axis PX4 believes; var_horiz = 2 * sigma^2
    ardupilot_signed_direction: bool = False    # WIND.direction in (-180, 180] as ArduPilot sends it

    def __post_init__(self) -> None:
        check_finite_range("origin_lat_deg", self.origin_lat_deg, -89.0, 89.0)
        check_finite_range("origin_lon_deg", self.origin_lon_deg, -180.0, 180.0)
        check_finite_range("origin_alt_msl_m", self.origin_alt_msl_m, -500.0, 9000.0)
        for s in ("position", "attitude", "vfr_hud", "battery", "wind", "wind_cov"):
            check_finite_range(f"{s}_rate_hz", getattr(self, f"{s}_rate_hz"), 0.0, 1000.0)
            check_finite_range(f"{s}_delay_s", getattr(self, f"{s}_delay_s"), 0.0, 60.0)
        for name in ("position_noise_m", "alt_noise_m", "velocity_noise_m_s", "attitude_noise_deg",
                     "rate_noise_deg_s", "voltage_noise_v", "current_noise_a", "wind_estimate_bias_max_m_s",
                     "wind_estimate_noise_m_s", "wind_cov_sigma_m_s"):
            check_finite_range(name, getattr(self, name), 0.0, 100.0)
        check_finite_range("wind_estimate_time_constant_s", self.wind_estimate_time_constant_s, 0.0, 600.0)


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """All of ``configs/sim.toml``."""

    replay: ReplayParams = dataclasses.field(default_factory=ReplayParams)
    wind_profile: WindProfileParams = dataclasses.field(default_factory=WindProfileParams)
    turbulence: TurbulenceParams = dataclasses.field(default_factory=TurbulenceParams)
    gusts: DiscreteGustParams = dataclasses.field(default_factory=DiscreteGustParams)
    spatial: SpatialParams = dataclasses.field(default_factory=SpatialParams)
    vehicle: VehicleParams = dataclasses.field(default_factory=VehicleParams)
    power_model: PowerModelParams = dataclasses.field(default_factory=PowerModelParams)
    battery: PackModelParams = dataclasses.field(default_factory=PackModelParams)
    soc_estimate: SocEstimateParams = dataclasses.field(default_factory=SocEstimateParams)
    telemetry: TelemetryParams = dataclasses.field(default_factory=TelemetryParams)

    @property
    def wind_field(self) -> WindFieldParams:
        return WindFieldParams(replay=self.replay, profile=self.wind_profile, turbulence=self.turbulence,
                               gusts=self.gusts, spatial=self.spatial)


SECTIONS: dict[str, type] = {
    "replay": ReplayParams, "wind_profile": WindProfileParams, "turbulence": TurbulenceParams,
    "gusts": DiscreteGustParams, "spatial": SpatialParams, "vehicle": VehicleParams,
    "power_model": PowerModelParams, "battery": PackModelParams, "soc_estimate": SocEstimateParams,
    "telemetry": TelemetryParams,
}


def load_sim_config(path: str | Path | None = None) -> SimConfig:
    """Load ``configs/sim.toml`` (or ``path``); missing sections and keys take the defaults above."""
    return SimConfig(**load_sections(path or DEFAULT_SIM_CONFIG, SECTIONS))
