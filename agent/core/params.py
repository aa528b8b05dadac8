"""Model parameters of the planning core, as small validated dataclasses.

Defaults are the paper's Table "Key UAV parameters" (V_A = 12 m/s, P_0 = 180 W, E_max = 100 Wh,
E_res = 10 Wh, rho_perp = 0.75, m_load <= 0.5 kg) and the published multirotor power model of
Liu, Sengupta and Kurzhanskiy (ICUAS 2017). ``configs/uav.toml`` documents each value; loading it
goes through :mod:`agent.adapters.toml_config`, which names the file and key of any bad value.
"""

from __future__ import annotations

import dataclasses
import math

from agent.core._validate import check, check_finite_range

# Mission phases; "return_loaded" is the return of an aborted sortie that still carries its parcel.
PHASES = ("outbound_loaded", "delivery", "return_unloaded", "return_loaded", "final_approach")


@dataclasses.dataclass(frozen=True)
class UavParams:
    """Airframe and battery (paper Table "Key UAV parameters")."""

    airspeed_m_s: float = 12.0          # V_A, nominal airspeed held along every edge
    cruise_power_w: float = 180.0       # P_0, nominal unloaded cruise power in still air
    battery_capacity_wh: float = 100.0  # E_max
    reserve_wh: float = 10.0            # E_res, minimum emergency reserve
    rho_perp: float = 0.75              # lateral control margin of eq. (wind_feasibility)
    payload_max_kg: float = 0.5         # m_load max
    payload_kg: float = 0.5             # payload carried on an outbound leg
    body_mass_kg: float = 1.5           # airframe + battery mass of the power model
    hover_power_w: float = 0.0          # 0 = derive from the power model at V = 0
    delivery_hover_s: float = 20.0      # hover time at the customer to release the parcel

    def __post_init__(self) -> None:
        check_finite_range("airspeed_m_s", self.airspeed_m_s, 0.0, 60.0, lo_open=True)
        check_finite_range("cruise_power_w", self.cruise_power_w, 0.0, 1e5, lo_open=True)
        check_finite_range("battery_capacity_wh", self.battery_capacity_wh, 0.0, 1e5, lo_open=True)
        check_finite_range("reserve_wh", self.reserve_wh, 0.0, self.battery_capacity_wh)
        check_finite_range("rho_perp", self.rho_perp, 0.0, 1.0, lo_open=True)
        check_finite_range("payload_max_kg", self.payload_max_kg, 0.0, 100.0)
        check_finite_range("payload_kg", self.payload_kg, 0.0, self.payload_max_kg)
        check_finite_range("body_mass_kg", self.body_mass_kg, 0.0, 1000.0, lo_open=True)
        check_finite_range("hover_power_w", self.hover_power_w, 0.0, 1e5)
        check_finite_range("delivery_hover_s", self.delivery_hover_s, 0.0, 3600.0)


@dataclasses.dataclass(frozen=True)
class PowerModelParams:
    """Liu et al. 2017 multirotor power model, P(V_air, m), with its published fitted coefficients.

    P = (c1 + c2) [(m g - c5 (V cos a)^2)^2 + (c4 V^2)^2]^(3/4) + c4 V^3,  c1 = k1 / k2.
    """

    k1: float = 0.8554
    k2: float = 0.3051
    c2: float = 0.3177
    c4: float = 0.0296
    c5: float = 0.0279
    pitch_deg: float = 10.0
    gravity_m_s2: float = 9.80665
    # Turbulence intensity sigma_u / |W| felt along and across the track; MIL-F-8785C low altitude
    # (sigma_w = 0.1 W20, sigma_u = sigma_w / (0.177 + 0.000823 h_ft)^0.4) gives ~0.17 near 30 m.
    turbulence_intensity: float = 0.17
    # Scale the model so that P(V_A, body mass) equals cruise_power_w (the paper's P_0).
    calibrate_to_cruise_power: bool = True
    # The uncertainty budget's power-model term: every power the certificate prices (cruise, load, wind,
    # hover) is the model's times (1 + this). Not a [power_model] key: the loader sets it from
    # configs/uav.toml [power_calibration] fit_rel_error (the per-leg sd of E_model / E_actual - 1 that
    # `ewr calibrate --power` measured) at the planner's one-sided confidence, z fit_rel_error
    # (agent/adapters/toml_config.py); 0 without a calibration (the campaign's truth is this model: measured
    # per edge, `ewr bench energy`).
    model_error_rel: float = 0.0

    def __post_init__(self) -> None:
        for name in ("k1", "k2", "c2", "c4", "c5"):
            check_finite_range(name, getattr(self, name), 0.0, 100.0, lo_open=(name == "k2"))
        check_finite_range("pitch_deg", self.pitch_deg, 0.0, 45.0)
        check_finite_range("gravity_m_s2", self.gravity_m_s2, 0.0, 20.0, lo_open=True)
        check_finite_range("turbulence_intensity", self.turbulence_intensity, 0.0, 1.0)
        check_finite_range("model_error_rel", self.model_error_rel, 0.0, 10.0)


@dataclasses.dataclass(frozen=True)
class PlannerParams:
    """Edge cost c = E + lambda U (eqs. ber_edge_cost, wind_uncertainty_penalty)."""

    lambda_risk: float = 1.0            # lambda, risk sensitivity (dimensionless)
    beta_w_wh_per_m_s: float = 0.5      # beta_W: Wh of penalty per m/s of eps_W
    beta_tau_wh_per_s: float = 0.005    # beta_tau: Wh of penalty per second of staleness tau_e
    beta_g_wh_per_m_s: float = 0.5      # beta_g: Wh of penalty per m/s of estimate change
    confidence: float = 0.95            # confidence level of the eps_W ball (chi-square, 2 dof)
    min_ground_speed_m_s: float = 0.5   # edges slower than this are treated as unflyable
    # EWR, beyond the paper's per-edge rule: abort as soon as the customer itself can no longer be
    # certified (robust energy to it along the chosen route + its return > E_rem - E_safe), and never
    # revisit a waypoint within a leg (the per-edge rule alone can ping-pong between two admissible edges).
    lookahead: bool = True
    # EWR: hysteresis of the return target (truck stop or depot) while returning: the target being flown to
    # is kept while its return is still certified, unless another's certified margin is larger by more
    # than this (an infeasible or uncertifiable target is dropped at once)
    target_hysteresis_wh: float = 1.0

    def __post_init__(self) -> None:
        check_finite_range("lambda_risk", self.lambda_risk, 0.0, 1e6)
        check_finite_range("target_hysteresis_wh", self.target_hysteresis_wh, 0.0, 1e4)
        check_finite_range("beta_w_wh_per_m_s", self.beta_w_wh_per_m_s, 0.0, 1e6)
        check_finite_range("beta_tau_wh_per_s", self.beta_tau_wh_per_s, 0.0, 1e6)
        check_finite_range("beta_g_wh_per_m_s", self.beta_g_wh_per_m_s, 0.0, 1e6)
        check(0.5 <= self.confidence < 1.0, "confidence", f"{self.confidence!r} must be in [0.5, 1)")
        check_finite_range("min_ground_speed_m_s", self.min_ground_speed_m_s, 0.0, 30.0, lo_open=True)

    @property
    def sigma_per_eps(self) -> float:
        """1 / k with eps_W = k sigma_W for an isotropic 2-D Gaussian at ``confidence``."""
        return 1.0 / math.sqrt(-2.0 * math.log(1.0 - self.confidence))


@dataclasses.dataclass(frozen=True)
class MarginParams:
    """Adaptive margin E_safe = E_res + alpha_w sigma_E + alpha_b dE_soc + alpha_p rho_phase (eq. adaptive_margin)."""

    alpha_w: float = 0.0                # multiples of sigma_E (0: dE_W is the worst case over the same disk)
    alpha_b: float = 1.0                # multiples of the SOC energy error dE_soc
    alpha_p_wh: float = 0.0             # Wh per unit of rho_phase (0: no physical source)
    soc_error_frac: float = 0.02        # bound of the SOC estimate error as a fraction of E_max
    # resolution of the E_rem reading as a fraction of E_max (BATTERY_STATUS battery_remaining is an
    # integer percent: up to 1 % off by rounding alone); the margin covers it on top of dE_soc
    reading_resolution_frac: float = 0.01
    # sigma_E(t, e) of eq. adaptive_margin: the edge's own (the paper), or the edge plus its return
    # path (more conservative; the return path's wind error is already bounded by its robust weights)
    sigma_includes_return: bool = False
    rho_outbound_loaded: float = 1.0    # rho_phase per mission phase, normalized to [0, 1]
    rho_delivery: float = 1.0
    rho_return_unloaded: float = 0.5
    rho_return_loaded: float = 1.0
    rho_final_approach: float = 0.25

    def __post_init__(self) -> None:
        check_finite_range("alpha_w", self.alpha_w, 0.0, 100.0)
        check_finite_range("alpha_b", self.alpha_b, 0.0, 100.0)
        check_finite_range("alpha_p_wh", self.alpha_p_wh, 0.0, 1e4)
        check_finite_range("soc_error_frac", self.soc_error_frac, 0.0, 0.5)
        check_finite_range("reading_resolution_frac", self.reading_resolution_frac, 0.0, 0.5)
        for p in PHASES:
            check_finite_range(f"rho_{p}", getattr(self, f"rho_{p}"), 0.0, 1.0)

    def rho_phase(self, phase: str) -> float:
        if phase not in PHASES:
            raise ValueError(f"unknown mission phase {phase!r}; expected one of {PHASES}")
        return float(getattr(self, f"rho_{phase}"))


@dataclasses.dataclass(frozen=True)
class ModelParams:
    """Everything the planning core needs: one object passed around."""

    uav: UavParams = dataclasses.field(default_factory=UavParams)
    power: PowerModelParams = dataclasses.field(default_factory=PowerModelParams)
    planner: PlannerParams = dataclasses.field(default_factory=PlannerParams)
    margin: MarginParams = dataclasses.field(default_factory=MarginParams)

    @property
    def floor_wh(self) -> float:
        """The energy every certificate keeps at landing: E_res plus the E_rem reading's resolution."""
        return self.uav.reserve_wh + self.margin.reading_resolution_frac * self.uav.battery_capacity_wh
