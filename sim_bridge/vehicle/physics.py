"""Vehicle truth physics: a multirotor point mass tracking waypoints in wind, its power and its battery.

This is the simulator's richer truth model that the planner's calibrated simplification
(``agent.core.energy``) must cope with: true air-relative speed including turbulence, payload mass,
climb power, battery voltage sag, resistive losses, cutoff voltage and a biased state-of-charge estimate.
One model serves the fast in-process campaign and the MAVLink vehicle endpoint.

Frames and units: position north-east (m) from the local origin and altitude above ground (m, up);
ground velocity (vn, ve, vu) with vu UP-positive (MAVLink's vz is down-positive: telemetry converts);
wind (north, east, up) the wind blows TOWARD.

**Guidance.** Toward the target point u (unit vector from the vehicle to the target), with the wind
the controller has adapted to (a first-order lag ``wind_adapt_time_constant_s`` of the true wind, i.e.
the integrators of a velocity loop) split into W_par = W.u and W_perp: hold airspeed V_A with crab
``air = u sqrt(V_A^2 - W_perp^2) - W_perp n`` so the ground velocity is ``u (sqrt(V_A^2 - W_perp^2) +
W_par)`` (the paper's constant-airspeed crab). If the crosswind leaves less than ``no_crab_along_frac``
V_A along track it keeps that fraction along track and drifts; if the headwind exceeds the airspeed it
still tries (negative ground speed). Near the target the ground speed is capped at
``min(sqrt(2 a d), k d)`` (arrive and hold). The commanded air velocity is capped at ``max_airspeed_m_s``.
Vertical: speed command ``k (alt_target - alt)`` clipped to the climb/descent rates; landing at
``descent_rate_m_s`` then ``land_speed_m_s`` below ``land_slow_alt_m``; no horizontal motion below
``nav_min_alt_m`` (takeoff and touchdown). No target: hold the position and altitude where the command began.

**Dynamics.** Horizontal specific force (thrust / m, horizontal part) f = a_cmd + D(v - W_lag), with
a_cmd the exact first-order response toward the commanded ground velocity (time constant
``velocity_time_constant_s``) and D the drag the controller expects; |f| <= g tan(max_tilt). The true
acceleration is a = f - D(v - W_true), so turbulence pushes the vehicle and the loop corrects it. Drag
(specific force, m/s^2) along the air-relative velocity: ``D(v_air) = (mcoef + rho |v_air| / (2 B)) v_air``
with ``mcoef`` the rotor momentum-drag coefficient (1/s, like PX4 EKF2_MCOEF or ArduPilot EK3_DRAG_MCOEF)
and B the optional bluff-body ballistic coefficient (kg/m^2, EKF2_BCOEF_X; 0 = off). mcoef = 0.144 gives
the 10 deg cruise pitch of the Liu et al. model at 12 m/s.

**Attitude** (ZYX Euler, NED body frame): yaw along the controller's air-relative heading; the thrust
vector tilts along f: with f_fwd, f_right the components of f in the yaw frame,
``pitch = -atan(f_fwd / g)``, ``roll = atan(f_right cos(pitch) / g)``, total tilt atan(|f| / g).
**Inversion** (what a drag-based wind estimator does): from roll, pitch, yaw recover
``f_fwd = -g tan(pitch)``, ``f_right = g tan(roll) / cos(pitch)``, rotate by yaw to (f_n, f_e), then the
true air velocity is ``v_air = (f - a) / mcoef`` (linear drag; with B > 0 solve the quadratic
``rho |v|^2 / (2B) + mcoef |v| = |f - a|``), a the ground acceleration (0 in steady flight, so
``tan(tilt) = mcoef |v_air| / g``). Then wind = v_ground - v_air.

**Power** (electrical, at the battery terminals): ``P = s P_liu(|v_air,h|, m_body + m_payload)``
(Liu, Sengupta, Kurzhanskiy 2017, the published coefficients, at the TRUE horizontal air speed) with
the same calibration as the planner's ``power_terms``: ``s = cruise_power_w / P_liu(V_A, m_body)``, so
still-air unloaded cruise at V_A draws cruise_power_w; plus climb power ``m g v_z,air / eta``
(v_z,air = vu - w_up; descending through the air recovers ``descent_power_recovery`` of it), floored at
``min_power_frac`` of the level power; plus ``avionics_power_w`` while armed.

**Battery** (:class:`Battery`): nS LiPo equivalent circuit ``V = OCV(SOC) - R0 I - V_rc`` with one RC
polarization branch ``V_rc' = (I R1 - V_rc) / (R1 C)`` (exact exponential update); the current solves
``P = V I``: ``I = (E - sqrt(E^2 - 4 R0 P)) / (2 R0)``, E = OCV - V_rc (no real root: the pack cannot
deliver P, a brown-out). SOC falls by I dt / Q; Q = capacity_wh / mean OCV, so the OCV integral from full
to empty is exactly capacity_wh (E_max), but the energy delivered is smaller: R0 I^2 and R1 losses grow
with current (Peukert-like) and the cutoff voltage ends the flight before SOC 0 under load.
**Crash**: airborne with SOC <= 0, terminal voltage below ``cells * cutoff_v_per_cell`` or power not
deliverable: ``crashed=True`` (a return failure), the vehicle is down.
**SOC estimate**: the autopilot's coulomb counter with a seeded current-sensor gain error and offset
and an initial-SOC error, integrated against the NOMINAL capacity, clipped to within ``soc_error_frac``
of the truth (the bound the planner's margin assumes). BATTERY_STATUS reports it.

The hot path (:meth:`VehicleTruth.step`) is scalar ``math`` only. References: Liu et al., ICUAS 2017;
PX4 EKF2 drag fusion (EKF2_MCOEF, EKF2_BCOEF_X/Y) and ArduPilot EK3_DRAG_*; Plett, *Battery Management
Systems* vol. 1 (2015) ch. 2 (equivalent-circuit cell models).
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple, Sequence

import numpy as np

from agent.core.energy import liu_power_w
from agent.core.params import PowerModelParams
from sim_bridge.params import PackModelParams, SimConfig, SocEstimateParams, VehicleParams

G = 9.80665
_new = tuple.__new__     # VehicleState(...) without the Python-level NamedTuple __new__ frame
_OCV_GRID = 1001


@dataclasses.dataclass(frozen=True)
class Command:
    """What the vehicle is asked to do (the campaign builds one per waypoint; the endpoint per MAVLink command).

    - ``target_ne_m``: horizontal target (north, east) m; None = hold the position where the command began.
    - ``target_alt_m``: altitude above ground; None = hold the altitude where the command began. On the
      ground a positive target altitude is a takeoff (arms the vehicle).
    - ``airspeed_m_s``: airspeed to hold along the track; None = ``VehicleParams.airspeed_m_s``.
    - ``land``: descend and land (at ``target_ne_m`` if given: fly there first); touchdown disarms.
    """

    target_ne_m: tuple[float, float] | None = None
    target_alt_m: float | None = None
    airspeed_m_s: float | None = None
    land: bool = False


HOLD = Command()


class VehicleState(NamedTuple):
    """Snapshot of the truth after a step: immutable, a NamedTuple so that one per physics step stays cheap.

    Angles in rad (NED-body ZYX Euler angles); use ``_replace`` / ``_asdict`` like any NamedTuple.
    """

    t_s: float
    n_m: float
    e_m: float
    alt_m: float                # above ground (home), up
    vn_m_s: float               # ground velocity
    ve_m_s: float
    vu_m_s: float               # up-positive
    an_m_s2: float              # ground acceleration over the last step (horizontal)
    ae_m_s2: float
    air_n_m_s: float            # TRUE air-relative velocity (ground velocity - true wind)
    air_e_m_s: float
    air_up_m_s: float
    airspeed_m_s: float         # |horizontal true air-relative velocity|
    wind_n_m_s: float           # true wind at the vehicle (mean + turbulence + gusts), TOWARD
    wind_e_m_s: float
    wind_up_m_s: float
    roll_rad: float
    pitch_rad: float
    yaw_rad: float              # [-pi, pi), 0 = north
    rollspeed_rad_s: float
    pitchspeed_rad_s: float
    yawspeed_rad_s: float
    tilt_rad: float
    throttle_frac: float
    power_w: float              # electrical power at the terminals
    voltage_v: float            # terminal voltage
    current_a: float
    soc: float                  # true state of charge
    soc_est: float              # the autopilot's estimate
    energy_remaining_wh: float  # true chemical energy left (OCV integral)
    energy_used_wh: float       # true energy delivered at the terminals so far
    est_consumed_mah: float     # the autopilot's coulomb count
    est_energy_consumed_j: float
    mass_kg: float
    payload_kg: float
    armed: bool
    airborne: bool
    crashed: bool
    crash_reason: str           # "" | "battery_exhausted" | "voltage_cutoff" | "power_unavailable" | "impact"
    arrived: bool               # at the command's target (horizontal and vertical), or landed for a land command
    dist_to_target_m: float     # horizontal


def drag_specific_force(v_air_m_s: float, p: VehicleParams) -> float:
    """|D| (m/s^2) at air speed ``v_air_m_s``: mcoef v + rho v^2 / (2 B)."""
    k = p.drag_mcoef_per_s
    if p.drag_bcoef_kg_m2 > 0.0:
        k += 0.5 * p.air_density_kg_m3 * v_air_m_s / p.drag_bcoef_kg_m2
    return k * v_air_m_s


def air_velocity_from_attitude(roll_rad, pitch_rad, yaw_rad, accel_ne_m_s2, p: VehicleParams) -> np.ndarray:
    """Invert the attitude model: the air-relative velocity (north, east) implied by roll, pitch, yaw.

    ``accel_ne_m_s2`` is the ground acceleration (zeros in steady flight). Vectorized over leading axes.
    """
    roll = np.asarray(roll_rad, float)
    pitch = np.asarray(pitch_rad, float)
    yaw = np.asarray(yaw_rad, float)
    f_fwd = -G * np.tan(pitch)
    f_right = G * np.tan(roll) / np.cos(pitch)
    fn = f_fwd * np.cos(yaw) - f_right * np.sin(yaw)
    fe = f_fwd * np.sin(yaw) + f_right * np.cos(yaw)
    a = np.asarray(accel_ne_m_s2, float)
    dn = fn - a[..., 0]
    de = fe - a[..., 1]
    mag = np.hypot(dn, de)
    if p.drag_bcoef_kg_m2 > 0.0:
        q = 0.5 * p.air_density_kg_m3 / p.drag_bcoef_kg_m2
        speed = (-p.drag_mcoef_per_s + np.sqrt(p.drag_mcoef_per_s ** 2 + 4.0 * q * mag)) / (2.0 * q)
    else:
        speed = mag / p.drag_mcoef_per_s
    with np.errstate(invalid="ignore", divide="ignore"):
        k = np.where(mag > 0, speed / np.where(mag > 0, mag, 1.0), 0.0)
    return np.stack([dn * k, de * k], axis=-1)


class Battery:
    """Equivalent-circuit LiPo pack (see the module docstring). Scalar, stateful, pure."""

    __slots__ = (
        '_dt', '_e', '_kernel_tables', '_krc', '_ocv', '_q_as', '_scale', 'capacity_ah', 'capacity_nominal_ah', 'current_a',
        'cutoff_v', 'energy_used_wh', 'params', 'soc', 'v_rc', 'voltage_v',
    )

    def __init__(self, p: PackModelParams | None = None, soc: float | None = None):
        self.params = p = p or PackModelParams()
        s = np.linspace(0.0, 1.0, _OCV_GRID)
        ocv = p.cells * np.interp(s, p.ocv_soc, p.ocv_v_per_cell)
        mean_ocv = float(np.trapezoid(ocv, s)) if hasattr(np, "trapezoid") else float(np.trapz(ocv, s))
        self.capacity_nominal_ah = p.capacity_wh / mean_ocv
        self.capacity_ah = self.capacity_nominal_ah * p.capacity_true_frac
        self._q_as = self.capacity_ah * 3600.0
        self._ocv = ocv.tolist()
        # chemical energy from empty to s (Wh), true capacity
        cum = np.concatenate([[0.0], np.cumsum(0.5 * (ocv[1:] + ocv[:-1]) * np.diff(s))])
        self._e = (cum * self.capacity_ah).tolist()
        self._scale = _OCV_GRID - 1
        self.cutoff_v = p.cells * p.cutoff_v_per_cell
        self.soc = p.initial_soc if soc is None else float(soc)
        self.v_rc = 0.0
        self.voltage_v = self.ocv_v(self.soc)
        self.current_a = 0.0
        self.energy_used_wh = 0.0
        self._dt = math.nan
        self._krc = 1.0
        self._kernel_tables = None      # _ocv and _e as arrays (sim_bridge.vehicle.flight_kernel)

    def ocv_v(self, soc: float) -> float:
        """Pack open-circuit voltage at ``soc`` (clamped to [0, 1])."""
        x = (0.0 if soc < 0.0 else 1.0 if soc > 1.0 else soc) * self._scale
        i = int(x)
        if i >= self._scale:
            return self._ocv[-1]
        f = x - i
        return self._ocv[i] + f * (self._ocv[i + 1] - self._ocv[i])

    def energy_remaining_wh(self, soc: float | None = None) -> float:
        """True chemical energy from ``soc`` (default: now) down to empty, Wh."""
        s = self.soc if soc is None else soc
        x = (0.0 if s < 0.0 else 1.0 if s > 1.0 else s) * self._scale
        i = int(x)
        if i >= self._scale:
            return self._e[-1]
        return self._e[i] + (x - i) * (self._e[i + 1] - self._e[i])

    def terminal(self, power_w: float) -> tuple[float, float, bool]:
        """``(voltage_v, current_a, deliverable)`` for drawing ``power_w`` now, without advancing the state."""
        r0 = self.params.r0_ohm
        e = self.ocv_v(self.soc) - self.v_rc
        disc = e * e - 4.0 * r0 * power_w
        if disc < 0.0:
            return 0.5 * e, 0.5 * e / r0, False
        i = (e - math.sqrt(disc)) / (2.0 * r0)
        return e - i * r0, i, True

    def step(self, power_w: float, dt_s: float) -> tuple[float, float, bool]:
        """Draw ``power_w`` for ``dt_s``: returns ``(voltage_v, current_a, deliverable)`` and advances SOC and V_rc.

        Same arithmetic as :meth:`terminal` then the state update, inlined (the physics hot path).
        """
        p = self.params
        r0 = p.r0_ohm
        soc = self.soc
        x = (0.0 if soc < 0.0 else 1.0 if soc > 1.0 else soc) * self._scale
        j = int(x)
        ocv = self._ocv
        if j >= self._scale:
            u = ocv[-1]
        else:
            u = ocv[j] + (x - j) * (ocv[j + 1] - ocv[j])
        e = u - self.v_rc
        disc = e * e - 4.0 * r0 * power_w
        if disc < 0.0:
            v = 0.5 * e
            i = v / r0
            ok = False
        else:
            i = (e - math.sqrt(disc)) / (2.0 * r0)
            v = e - i * r0
            ok = True
        if dt_s != self._dt:
            self._krc = math.exp(-dt_s / p.rc_time_constant_s)
            self._dt = dt_s
        k = self._krc
        self.v_rc = self.v_rc * k + i * p.r1_ohm * (1.0 - k)
        self.soc = soc - i * dt_s / self._q_as
        self.voltage_v = v
        self.current_a = i
        self.energy_used_wh += v * i * dt_s / 3600.0
        return v, i, ok


class VehicleTruth:
    """One simulated multirotor. ``rng`` draws the SOC-estimator errors (its only randomness).

    ``step(cmd, wind, dt_s)`` advances by ``dt_s`` under the true wind felt at the vehicle
    (``(wind_n, wind_e)`` or ``(wind_n, wind_e, wind_up)``, m/s TOWARD, e.g. from
    :meth:`sim_bridge.wind.field.TurbulenceState.sample_neu`) and returns the new :class:`VehicleState`.
    Typical loop::

        w = turb.sample_neu(s.n_m, s.e_m, s.alt_m, s.t_s + dt, s.airspeed_m_s, dt)
        s = vehicle.step(cmd, w, dt)
    """

    __slots__ = (
        '_airborne', '_alt', '_armed', '_avionics_w', '_body_kg', '_c12', '_c4', '_c5cos2', '_cmd',
        '_consts', '_cosp2', '_crash_reason', '_crashed', '_dt', '_e', '_est_j', '_fmax', '_g_liu', '_gain',
        '_hold_alt', '_hold_ne', '_inv_eta', '_kv', '_kw', '_kz', '_mah', '_min_frac', '_n', '_pitch',
        '_q_nom_as', '_r0', '_r1', '_recov', '_roll', '_soc_bound', '_soc_est', '_t', '_ve', '_vn', '_vu',
        '_wle', '_wln', '_yaw', 'battery', 'current_gain_error', 'current_offset_a', 'payload_kg',
        'power_scale', 'pp', 'sp', 'state', 'vp',
    )

    def __init__(self, rng: np.random.Generator, *, vehicle: VehicleParams | None = None,
                 battery: PackModelParams | None = None, soc_estimate: SocEstimateParams | None = None,
                 power: PowerModelParams | None = None, payload_kg: float = 0.0,
                 start_ne_m: Sequence[float] = (0.0, 0.0), start_alt_m: float = 0.0, t_s: float = 0.0):
        self.vp = vp = vehicle or VehicleParams()
        self.pp = pp = power or PowerModelParams()
        self.sp = sp = soc_estimate or SocEstimateParams()
        self.battery = Battery(battery)
        if payload_kg < 0 or not math.isfinite(payload_kg):
            raise ValueError(f"payload_kg {payload_kg!r} must be finite and >= 0")
        self.payload_kg = float(payload_kg)
        # calibration shared with agent.core.energy.power_terms
        self.power_scale = (vp.cruise_power_w / liu_power_w(vp.airspeed_m_s, vp.body_mass_kg, pp)
                            if pp.calibrate_to_cruise_power else 1.0)
        self._c12 = pp.k1 / pp.k2 + pp.c2
        self._cosp2 = math.cos(math.radians(pp.pitch_deg)) ** 2
        self._fmax = G * math.tan(math.radians(vp.max_tilt_deg))
        self._c4 = pp.c4
        self._c5cos2 = pp.c5 * self._cosp2
        self._g_liu = pp.gravity_m_s2
        self._body_kg = vp.body_mass_kg
        self._inv_eta = 1.0 / vp.climb_efficiency
        self._recov = vp.descent_power_recovery
        self._min_frac = vp.min_power_frac
        self._avionics_w = vp.avionics_power_w
        frac = vp.no_crab_along_frac
        self._consts = (
            vp.airspeed_m_s, vp.max_airspeed_m_s, math.sqrt(1.0 - frac * frac), frac, 2.0 * vp.approach_decel_m_s2,
            vp.position_gain_per_s, vp.acceptance_radius_m, vp.alt_acceptance_m, vp.climb_rate_m_s,
            vp.descent_rate_m_s, vp.land_speed_m_s, vp.land_slow_alt_m, vp.alt_gain_per_s, vp.nav_min_alt_m,
            vp.drag_mcoef_per_s,
            0.5 * vp.air_density_kg_m3 / vp.drag_bcoef_kg_m2 if vp.drag_bcoef_kg_m2 > 0.0 else 0.0,
            self._fmax, vp.hover_throttle)
        # SOC estimator errors (seeded)
        self.current_gain_error = sp.current_gain_error_max_frac * (2.0 * rng.random() - 1.0)
        self.current_offset_a = sp.current_offset_max_a * (2.0 * rng.random() - 1.0)
        self._gain = 1.0 + self.current_gain_error
        self._r0 = self.battery.params.r0_ohm
        self._r1 = self.battery.params.r1_ohm
        self._soc_bound = sp.soc_error_frac
        e0 = sp.initial_soc_error_max_frac * (2.0 * rng.random() - 1.0)
        b = self.battery
        self._soc_est = min(max(b.soc + e0, 0.0), 1.0)
        self._q_nom_as = b.capacity_nominal_ah * 3600.0
        self._mah = 0.0
        self._est_j = 0.0
        # kinematic state
        self._t = float(t_s)
        self._n, self._e = float(start_ne_m[0]), float(start_ne_m[1])
        self._alt = float(start_alt_m)
        self._vn = self._ve = self._vu = 0.0
        self._roll = self._pitch = self._yaw = 0.0
        self._wln = self._wle = math.nan
        self._airborne = self._alt > 0.0
        self._armed = self._airborne
        self._crashed = False
        self._crash_reason = ""
        self._cmd: Command | None = None
        self._hold_ne = (self._n, self._e)
        self._hold_alt = self._alt
        self._dt = math.nan
        self._kv = self._kz = self._kw = 0.0
        self.state = self._snapshot(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                                    b.voltage_v, 0.0, False, 0.0)

    # ---- public helpers ---------------------------------------------------------------------------
    @property
    def mass_kg(self) -> float:
        return self.vp.body_mass_kg + self.payload_kg

    def set_payload_kg(self, payload_kg: float) -> None:
        """Change the carried payload (e.g. 0 after a delivery drop)."""
        if payload_kg < 0 or not math.isfinite(payload_kg):
            raise ValueError(f"payload_kg {payload_kg!r} must be finite and >= 0")
        self.payload_kg = float(payload_kg)

    def arm(self) -> bool:
        """Arm on the ground (a takeoff command also arms); False if crashed."""
        if self._crashed:
            return False
        self._armed = True
        return True

    def disarm(self) -> bool:
        """Disarm; refused (False) while airborne."""
        if self._airborne:
            return False
        self._armed = False
        return True

    def power_w(self, v_air_m_s: float, climb_air_m_s: float = 0.0, mass_kg: float | None = None) -> float:
        """Truth electrical power at horizontal air speed ``v_air_m_s`` and vertical air speed ``climb_air_m_s``."""
        m = self.mass_kg if mass_kg is None else mass_kg
        v2 = v_air_m_s * v_air_m_s
        c4 = self.pp.c4
        mg = m * self.pp.gravity_m_s2
        th = mg - self.pp.c5 * v2 * self._cosp2
        p_lvl = self.power_scale * (self._c12 * (th * th + (c4 * v2) ** 2) ** 0.75 + c4 * v2 * v_air_m_s)
        vp = self.vp
        if climb_air_m_s >= 0.0:
            p_clb = m * G * climb_air_m_s / vp.climb_efficiency
        else:
            p_clb = vp.descent_power_recovery * m * G * climb_air_m_s / vp.climb_efficiency
        p = p_lvl + p_clb
        floor = vp.min_power_frac * p_lvl
        return (p if p > floor else floor) + vp.avionics_power_w

    # ---- the step ---------------------------------------------------------------------------------
    def step(self, cmd: Command | None, wind: Sequence[float], dt_s: float) -> VehicleState:
        """Advance by ``dt_s`` seconds under command ``cmd`` (None = hold) and the true wind ``wind``.

        ``wind`` is ``(wind_n, wind_e)`` or ``(wind_n, wind_e, wind_up)`` m/s TOWARD (floats are fastest).
        """
        if not dt_s > 0.0:
            raise ValueError(f"dt_s {dt_s!r} must be > 0")
        (va_def, va_max, cancel_frac, frac, decel2, kpos, acc_r, alt_acc, climb, descent, land_v, land_alt,
         kalt, nav_alt, mcoef, bq, fmax, hover_thr) = self._consts
        try:
            wn, we, wu = wind
        except ValueError:
            wn, we = wind
            wu = 0.0
        self._t += dt_s
        if dt_s != self._dt:
            vp = self.vp
            self._kv = -math.expm1(-dt_s / vp.velocity_time_constant_s) / dt_s
            self._kz = -math.expm1(-dt_s / vp.vertical_time_constant_s)
            self._kw = -math.expm1(-dt_s / vp.wind_adapt_time_constant_s)
            self._dt = dt_s
        wln = self._wln
        if wln != wln:
            wln, wle = wn, we
        else:
            kw = self._kw
            wln += (wn - wln) * kw
            wle = self._wle + (we - self._wle) * kw
        self._wln, self._wle = wln, wle
        if cmd is None:
            cmd = HOLD
        if cmd is not self._cmd and cmd != self._cmd:   # a new command (an equal rebuilt one is the same)
            self._cmd = cmd
            self._hold_ne = (self._n, self._e)
            self._hold_alt = self._alt
        n, e, alt = self._n, self._e, self._alt
        vn, ve, vu = self._vn, self._ve, self._vu
        tgt = cmd.target_ne_m
        tn, te = tgt if tgt is not None else self._hold_ne
        dn = tn - n
        de = te - e
        d = math.sqrt(dn * dn + de * de)
        target_alt = cmd.target_alt_m
        land = cmd.land

        if self._crashed or not self._airborne:
            if self._crashed or land or target_alt is None or target_alt <= 0.0:
                return self._ground_step(wn, we, wu, dt_s, d)
            self._airborne = True      # takeoff
            self._armed = True

        # ---- vertical guidance ----
        if land and not (tgt is not None and d > acc_r):
            vu_cmd = -descent if alt > land_alt else -land_v
        else:
            alt_t = target_alt if (target_alt is not None and not land) else self._hold_alt
            vu_cmd = kalt * (alt_t - alt)
            if vu_cmd > climb:
                vu_cmd = climb
            elif vu_cmd < -descent:
                vu_cmd = -descent

        # ---- horizontal guidance: crab at V_A toward the target ----
        vcn = vce = 0.0
        if alt >= nav_alt and d > 1e-3:
            un = dn / d
            ue = de / d
            wpar = wln * un + wle * ue
            wperp = -wln * ue + wle * un          # along n = (-ue, un), left of track
            va = cmd.airspeed_m_s
            if va is None:
                va = va_def
            elif va > va_max:
                va = va_max
            cancel_max = va * cancel_frac
            if -cancel_max <= wperp <= cancel_max:
                air_perp = -wperp
                air_par = math.sqrt(va * va - wperp * wperp)
            else:
                air_perp = -cancel_max if wperp > 0.0 else cancel_max
                air_par = frac * va
            gs = air_par + wpar
            gs_lim = math.sqrt(decel2 * d)
            k_lim = kpos * d
            if k_lim < gs_lim:
                gs_lim = k_lim
            if gs > gs_lim:
                gs = gs_lim
            gc = wperp + air_perp
            vcn = un * gs - ue * gc
            vce = ue * gs + un * gc
            cn = vcn - wln                        # airspeed limit on the command
            ce = vce - wle
            ca = cn * cn + ce * ce
            if ca > va_max * va_max:
                k = va_max / math.sqrt(ca)
                vcn = wln + cn * k
                vce = wle + ce * k

        # ---- horizontal dynamics: f = a_cmd + D(v - W_lag), |f| <= g tan(tilt_max); a = f - D(v - W) ----
        kv = self._kv
        xn = vn - wln
        xe = ve - wle
        kd = mcoef + bq * math.sqrt(xn * xn + xe * xe) if bq else mcoef
        fn = (vcn - vn) * kv + kd * xn
        fe = (vce - ve) * kv + kd * xe
        fm = math.sqrt(fn * fn + fe * fe)
        if fm > fmax:
            k = fmax / fm
            fn *= k
            fe *= k
            fm = fmax
        xn = vn - wn
        xe = ve - we
        kd = mcoef + bq * math.sqrt(xn * xn + xe * xe) if bq else mcoef
        an = fn - kd * xn
        ae = fe - kd * xe
        vn2 = vn + an * dt_s
        ve2 = ve + ae * dt_s
        vu2 = vu + (vu_cmd - vu) * self._kz
        n += 0.5 * (vn + vn2) * dt_s
        e += 0.5 * (ve + ve2) * dt_s
        alt += 0.5 * (vu + vu2) * dt_s

        # ---- attitude: yaw along the controller's air-relative heading, thrust along f ----
        yn = vn2 - wln
        ye = ve2 - wle
        yaw = math.atan2(ye, yn) if yn * yn + ye * ye > 0.25 else self._yaw
        cy = math.cos(yaw)
        sy = math.sin(yaw)
        pitch = -math.atan((fn * cy + fe * sy) / G)
        roll = math.atan((fe * cy - fn * sy) * math.cos(pitch) / G)
        fg = fm / G
        tilt = math.atan(fg)

        # ---- power (calibrated Liu et al. 2017 at the TRUE air speed + climb) ----
        air_n = vn2 - wn
        air_e = ve2 - we
        air_u = vu2 - wu
        v2 = air_n * air_n + air_e * air_e
        vh = math.sqrt(v2)
        m = self._body_kg + self.payload_kg
        c4 = self._c4
        th = m * self._g_liu - self._c5cos2 * v2
        p_lvl = self.power_scale * (self._c12 * (th * th + c4 * c4 * v2 * v2) ** 0.75 + c4 * v2 * vh)
        p_clb = m * G * air_u * self._inv_eta
        if air_u < 0.0:
            p_clb *= self._recov
        power = p_lvl + p_clb
        floor = self._min_frac * p_lvl
        if power < floor:
            power = floor
        power += self._avionics_w
        thrust_g = math.sqrt(1.0 + fg * fg) * (1.0 + (vu2 - vu) / (dt_s * G))   # thrust / (m g)
        throttle = hover_thr * math.sqrt(thrust_g) if thrust_g > 0.0 else 0.0
        if throttle > 1.0:
            throttle = 1.0

        # ---- battery and the autopilot's coulomb counter ----
        b = self.battery                         # Battery.step(), inlined (a test checks the equality)
        soc = b.soc
        ocv = b._ocv
        x = (0.0 if soc < 0.0 else 1.0 if soc > 1.0 else soc) * b._scale
        j = int(x)
        u = ocv[-1] if j >= b._scale else ocv[j] + (x - j) * (ocv[j + 1] - ocv[j])
        r0 = self._r0
        eb = u - b.v_rc
        disc = eb * eb - 4.0 * r0 * power
        if disc < 0.0:
            volt = 0.5 * eb
            cur = volt / r0
            ok = False
        else:
            cur = (eb - math.sqrt(disc)) / (2.0 * r0)
            volt = eb - cur * r0
            ok = True
        if dt_s != b._dt:
            b._krc = math.exp(-dt_s / b.params.rc_time_constant_s)
            b._dt = dt_s
        krc = b._krc
        b.v_rc = b.v_rc * krc + cur * self._r1 * (1.0 - krc)
        b.soc = soc = soc - cur * dt_s / b._q_as
        b.voltage_v = volt
        b.current_a = cur
        b.energy_used_wh += volt * cur * dt_s / 3600.0
        x = (0.0 if soc < 0.0 else soc) * b._scale
        j = int(x)
        ebat = b._e[-1] if j >= b._scale else b._e[j] + (x - j) * (b._e[j + 1] - b._e[j])
        im = cur * self._gain + self.current_offset_a      # _estimate(), inlined
        self._mah += im * dt_s / 3.6
        self._est_j += volt * im * dt_s
        est = self._soc_est - im * dt_s / self._q_nom_as
        bound = self._soc_bound
        if est < soc - bound:
            est = soc - bound
        elif est > soc + bound:
            est = soc + bound
        self._soc_est = est = 0.0 if est < 0.0 else 1.0 if est > 1.0 else est
        reason = ""
        if not ok:
            reason = "power_unavailable"
        elif soc <= 0.0:
            reason = "battery_exhausted"
        elif volt < b.cutoff_v:
            reason = "voltage_cutoff"
        if alt <= 0.0:
            alt = 0.0
            if vu2 < -3.0 and not reason:
                reason = "impact"
            if not reason:   # touchdown
                self._airborne = False
                self._armed = False
                vn2 = ve2 = vu2 = an = ae = 0.0
        if reason:
            self._crashed = True
            self._crash_reason = reason
            self._airborne = False
            self._armed = False

        rate_r = (roll - self._roll) / dt_s
        rate_p = (pitch - self._pitch) / dt_s
        dyaw = yaw - self._yaw
        if dyaw > math.pi:
            dyaw -= 2.0 * math.pi
        elif dyaw < -math.pi:
            dyaw += 2.0 * math.pi
        self._n, self._e, self._alt = n, e, alt
        self._vn, self._ve, self._vu = vn2, ve2, vu2
        self._roll, self._pitch, self._yaw = roll, pitch, yaw
        dn = tn - n
        de = te - e
        d = math.sqrt(dn * dn + de * de)
        if land:
            arrived = not self._airborne and not self._crashed
        else:
            alt_t = target_alt if target_alt is not None else self._hold_alt
            arrived = d <= acc_r and -alt_acc <= alt - alt_t <= alt_acc
        self.state = st = _new(VehicleState, (
            self._t, n, e, alt, vn2, ve2, vu2, an, ae, air_n, air_e, air_u, vh, wn, we, wu, roll, pitch, yaw,
            rate_r, rate_p, dyaw / dt_s, tilt, throttle, power, volt, cur, soc, est,
            ebat, b.energy_used_wh, self._mah, self._est_j, m, self.payload_kg,
            self._armed, self._airborne, self._crashed, self._crash_reason, arrived, d))
        return st

    # ---- internals --------------------------------------------------------------------------------
    def _estimate(self, volt: float, cur: float, dt_s: float) -> None:
        """Advance the autopilot's coulomb counter (biased sensor), clipped to the configured bound."""
        im = cur * self._gain + self.current_offset_a
        self._mah += im * dt_s / 3.6
        self._est_j += volt * im * dt_s
        est = self._soc_est - im * dt_s / self._q_nom_as
        soc = self.battery.soc
        bound = self._soc_bound
        if est < soc - bound:
            est = soc - bound
        elif est > soc + bound:
            est = soc + bound
        self._soc_est = 0.0 if est < 0.0 else 1.0 if est > 1.0 else est

    def _ground_step(self, wn: float, we: float, wu: float, dt_s: float, d: float) -> VehicleState:
        b = self.battery
        p = self.vp.avionics_power_w if (self._armed and not self._crashed) else 0.0
        volt, cur, _ = b.step(p, dt_s)
        self._estimate(volt, cur, dt_s)
        self._vn = self._ve = self._vu = 0.0
        self._roll = self._pitch = 0.0
        cmd = self._cmd
        arrived = bool(cmd is not None and cmd.land and not self._crashed)
        self.state = s = self._snapshot(0.0, 0.0, -wn, -we, -wu, math.hypot(wn, we), wn, we, wu, 0.0, 0.0,
                                        0.0, 0.0, 0.0, volt, p, arrived, d)
        return s

    def _snapshot(self, an, ae, air_n, air_e, air_u, vh, wn, we, wu, rr, pr, yr, tilt, thr, volt, power,
                  arrived, d) -> VehicleState:
        b = self.battery
        return VehicleState(
            self._t, self._n, self._e, self._alt, self._vn, self._ve, self._vu, an, ae,
            air_n, air_e, air_u, vh, wn, we, wu, self._roll, self._pitch, self._yaw, rr, pr, yr, tilt, thr,
            power, volt, b.current_a, b.soc, self._soc_est, b.energy_remaining_wh(), b.energy_used_wh,
            self._mah, self._est_j, self.vp.body_mass_kg + self.payload_kg, self.payload_kg,
            self._armed, self._airborne, self._crashed, self._crash_reason, arrived, d)


def vehicle_from_config(cfg: SimConfig, rng: np.random.Generator, **kwargs) -> VehicleTruth:
    """A :class:`VehicleTruth` built from the vehicle, battery, soc_estimate and power_model sections of ``cfg``."""
    return VehicleTruth(rng, vehicle=cfg.vehicle, battery=cfg.battery, soc_estimate=cfg.soc_estimate,
                        power=cfg.power_model, **kwargs)
