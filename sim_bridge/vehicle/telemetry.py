"""Telemetry synthesis: what an autopilot would report about the simulated truth, as typed records.

Each record is a frozen dataclass (stored as a NamedTuple for speed, see :func:`_record`) with units in
its field names, its measurement time ``t_s``
(simulated seconds; what ``time_boot_ms`` / ``time_usec`` carry) and ``available_t_s`` (``t_s`` plus the
stream's configured delay: when the MAVLink endpoint may put it on the wire or the campaign hand it to
the agent). ``mavlink_fields()`` gives the integer-scaled fields of the MAVLink message (names as in
``common.xml`` / ``ardupilotmega.xml``, every wire field, ready for pymavlink's
``MAVLink_<name>_message(**fields)`` / ``<name>_encode``), and each docstring states the mapping.

Streams and their semantics (rates, delays and noise in ``[telemetry]`` of ``configs/sim.toml``):

- GLOBAL_POSITION_INT (33): lat/lon from the local north-east position through a flat-earth tangent
  plane at the origin (WGS-84 meridian and prime-vertical radii at the origin latitude: metre-level
  exact within tens of km), alt MSL, relative alt, ground velocity (vz DOWN-positive), heading.
- ATTITUDE (30): roll, pitch, yaw and rates (NED body Euler angles) from the truth attitude, which is
  consistent with drag at the true air-relative velocity (see :mod:`sim_bridge.vehicle.physics`).
- VFR_HUD (74): a copter has no airspeed sensor: ArduPilot reports its AHRS synthetic airspeed
  ``|v_ground - wind_estimate|`` (so it reflects the autopilot's own wind estimate, not the truth);
  groundspeed, heading (deg 0..359), throttle (%), alt (MSL), climb (up-positive).
- BATTERY_STATUS (147): voltage, current, current_consumed (mAh), energy_consumed (hJ, 1 hJ = 100 J)
  and battery_remaining (%) from the autopilot's ESTIMATED state of charge (coulomb counter), not the truth.
  The counters are clipped at 0 (a current-sensor offset on the ground would make them negative, and -1
  means "unknown" on the wire); BATT_CAPACITY (params_protocol) is the pack's nominal capacity in mAh.
- WIND (168, ardupilotmega): the autopilot's own crude estimate, a first-order lag of the true wind at
  the vehicle plus a seeded constant bias and white noise. ``direction`` is where the wind comes FROM
  (deg); ArduPilot computes ``degrees(atan2(-wind.y, -wind.x))``, i.e. in (-180, 180]; by default this
  record wraps it to [0, 360) (``ardupilot_signed_direction = true`` reproduces the signed form, so a
  consumer must accept both: take it modulo 360). ``speed`` is the length of the wind vector,
  ``speed_z`` the vertical component in NED (0: the copter EKF has no vertical wind state). WIND carries
  no uncertainty at all.
- WIND_COV (231, common): PX4's form: wind_x north, wind_y east (the direction the wind blows TOWARD,
  m/s), wind_z 0, ``var_horiz = variance_north + variance_east`` IN (m/s)^2 (PX4's real behaviour,
  ``MavlinkStreamWindCov``), although the MAVLink spec describes var_horiz as a variability in m/s;
  var_vert 0, wind_alt the AMSL altitude, horiz/vert_accuracy 0 (PX4 fills them with 0).

Record values are the latest physics state at the record's scheduled time (zero-order hold, at most one
physics step old). :class:`TelemetrySynth` is the stateful scheduler (one per vehicle; call ``step(state)``
after every physics step); the ``make_*`` functions are the pure per-record constructors it uses, each
taking the additive noise of its fields (``*_sigmas(params)`` give the 1-sigma values; zeros give the
noiseless record). Deterministic for a seed (all noise from the given Generator).
Noise is white per record; the autopilot's wind estimate is the only lagged/biased quantity.
When to use: the MAVLink vehicle endpoint packs each record at its ``available_t_s``; the in-process
campaign hands the same records to the agent's estimator, so both see identical telemetry.
"""

from __future__ import annotations

import collections
import dataclasses
import math
from typing import Any, ClassVar, NamedTuple

import numpy as np

from sim_bridge.params import TelemetryParams
from sim_bridge.vehicle.physics import VehicleState

UINT16_MAX = 65535
INT16_MAX = 32767
WGS84_A_M = 6378137.0
WGS84_E2 = 6.69437999014e-3
MAV_BATTERY_FUNCTION_ALL = 1
MAV_BATTERY_TYPE_LIPO = 1
DEG = math.pi / 180.0
_new = tuple.__new__   # records are NamedTuple-backed (see _record): build them without a Python __new__ frame


@dataclasses.dataclass(frozen=True)
class GeoOrigin:
    """Local flat-earth origin: north-east metres <-> WGS-84 latitude/longitude."""

    lat_deg: float
    lon_deg: float
    alt_msl_m: float = 0.0

    def __post_init__(self) -> None:
        phi = math.radians(self.lat_deg)
        s2 = math.sin(phi) ** 2
        r_n = WGS84_A_M * (1.0 - WGS84_E2) / (1.0 - WGS84_E2 * s2) ** 1.5    # meridian radius
        r_e = WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * s2)                      # prime vertical radius
        object.__setattr__(self, "deg_per_m_north", 1.0 / (r_n * DEG))
        object.__setattr__(self, "deg_per_m_east", 1.0 / (r_e * math.cos(phi) * DEG))

    @classmethod
    def from_params(cls, p: TelemetryParams) -> "GeoOrigin":
        return cls(p.origin_lat_deg, p.origin_lon_deg, p.origin_alt_msl_m)

    def ne_to_latlon(self, n_m, e_m):
        """(lat_deg, lon_deg) of the local point (north, east) m (scalars or arrays)."""
        return self.lat_deg + n_m * self.deg_per_m_north, self.lon_deg + e_m * self.deg_per_m_east

    def latlon_to_ne(self, lat_deg, lon_deg):
        """(north, east) m of a latitude/longitude (scalars or arrays); inverse of :meth:`ne_to_latlon`."""
        return (lat_deg - self.lat_deg) / self.deg_per_m_north, (lon_deg - self.lon_deg) / self.deg_per_m_east


def _record(cls):
    """Make ``cls`` (written like a dataclass body) an immutable typed record.

    The result is a frozen dataclass (``dataclasses.fields`` / ``asdict`` / ``replace`` work, assignment
    raises ``FrozenInstanceError``, equality and hash by fields) whose storage is a ``typing.NamedTuple``
    built from the same annotations, with no per-instance ``__dict__``. Building one costs what building a
    tuple costs, about half of a slotted frozen dataclass's ``__init__`` (``object.__setattr__`` per
    field); telemetry builds ~4 records per physics step, so this is what keeps the 10 Hz loop above
    50,000 steps/s. Side effect to know: a record is also a tuple (``isinstance(r, tuple)``, ``len``,
    iteration in field order).
    """
    hints = {k: v for k, v in cls.__annotations__.items() if "ClassVar" not in str(v)}
    base = NamedTuple(f"_{cls.__name__}Fields", list(hints.items()))
    ns = {k: v for k, v in cls.__dict__.items() if k not in ("__dict__", "__weakref__")}
    ns["__slots__"] = ()
    ns["__annotations__"] = dict(cls.__annotations__)
    rec = type(cls.__name__, (base,), ns)
    rec.__qualname__ = cls.__qualname__
    return dataclasses.dataclass(frozen=True, init=False)(rec)


# ---- records ----------------------------------------------------------------------------------------
@_record
class GlobalPositionInt:
    """GLOBAL_POSITION_INT (33). MAVLink: time_boot_ms = t_s * 1e3; lat, lon = deg * 1e7 (int32);
    alt = alt_msl_m * 1e3 (mm); relative_alt = alt_rel_m * 1e3 (mm); vx = vn_m_s * 100, vy = ve_m_s * 100,
    vz = vd_m_s * 100 (cm/s, NED: vz positive DOWN); hdg = heading_deg * 100 (cdeg 0..35999)."""

    MSG_ID: ClassVar[int] = 33
    NAME: ClassVar[str] = "GLOBAL_POSITION_INT"
    t_s: float
    available_t_s: float
    lat_deg: float
    lon_deg: float
    alt_msl_m: float
    alt_rel_m: float
    vn_m_s: float
    ve_m_s: float
    vd_m_s: float
    heading_deg: float

    def mavlink_fields(self) -> dict[str, Any]:
        return {"time_boot_ms": _ms(self.t_s), "lat": round(self.lat_deg * 1e7), "lon": round(self.lon_deg * 1e7),
                "alt": round(self.alt_msl_m * 1e3), "relative_alt": round(self.alt_rel_m * 1e3),
                "vx": _i16(self.vn_m_s * 100.0), "vy": _i16(self.ve_m_s * 100.0), "vz": _i16(self.vd_m_s * 100.0),
                "hdg": round(self.heading_deg * 100.0) % 36000}


@_record
class Attitude:
    """ATTITUDE (30). MAVLink: time_boot_ms = t_s * 1e3; roll, pitch, yaw (rad, yaw in [-pi, pi]);
    rollspeed, pitchspeed, yawspeed (rad/s)."""

    MSG_ID: ClassVar[int] = 30
    NAME: ClassVar[str] = "ATTITUDE"
    t_s: float
    available_t_s: float
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    rollspeed_rad_s: float
    pitchspeed_rad_s: float
    yawspeed_rad_s: float

    def mavlink_fields(self) -> dict[str, Any]:
        return {"time_boot_ms": _ms(self.t_s), "roll": self.roll_rad, "pitch": self.pitch_rad, "yaw": self.yaw_rad,
                "rollspeed": self.rollspeed_rad_s, "pitchspeed": self.pitchspeed_rad_s,
                "yawspeed": self.yawspeed_rad_s}


@_record
class VfrHud:
    """VFR_HUD (74). MAVLink: airspeed (m/s; a copter's synthetic estimate |v_ground - wind_est|),
    groundspeed (m/s), heading (int16 deg 0..359), throttle (uint16 %), alt (m MSL), climb (m/s, up).
    No timestamp on the wire."""

    MSG_ID: ClassVar[int] = 74
    NAME: ClassVar[str] = "VFR_HUD"
    t_s: float
    available_t_s: float
    airspeed_m_s: float
    groundspeed_m_s: float
    heading_deg: int
    throttle_pct: int
    alt_msl_m: float
    climb_m_s: float

    def mavlink_fields(self) -> dict[str, Any]:
        return {"airspeed": self.airspeed_m_s, "groundspeed": self.groundspeed_m_s, "heading": self.heading_deg,
                "throttle": self.throttle_pct, "alt": self.alt_msl_m, "climb": self.climb_m_s}


@_record
class BatteryStatus:
    """BATTERY_STATUS (147). MAVLink: id 0, battery_function MAV_BATTERY_FUNCTION_ALL, type LIPO,
    temperature INT16_MAX (unknown), voltages[10] mV (pack voltage in cell 0, the rest UINT16_MAX: no
    per-cell monitor), current_battery = current_a * 100 (cA), current_consumed (mAh),
    energy_consumed (hJ), battery_remaining (%, from the ESTIMATED SOC); MAVLink 2 extensions time_remaining 0
    (not provided), charge_state 0 (undefined), voltages_ext zeros, mode 0, fault_bitmask 0.
    No timestamp on the wire."""

    MSG_ID: ClassVar[int] = 147
    NAME: ClassVar[str] = "BATTERY_STATUS"
    t_s: float
    available_t_s: float
    voltage_v: float
    current_a: float
    current_consumed_mah: int
    energy_consumed_hj: int
    battery_remaining_pct: int
    cells: int
    charge_state: int

    def mavlink_fields(self) -> dict[str, Any]:
        mv = min(max(round(self.voltage_v * 1e3), 0), UINT16_MAX - 1)
        return {"id": 0, "battery_function": MAV_BATTERY_FUNCTION_ALL, "type": MAV_BATTERY_TYPE_LIPO,
                "temperature": INT16_MAX, "voltages": [mv] + [UINT16_MAX] * 9,
                "current_battery": _i16(self.current_a * 100.0), "current_consumed": int(self.current_consumed_mah),
                "energy_consumed": int(self.energy_consumed_hj), "battery_remaining": int(self.battery_remaining_pct),
                "time_remaining": 0, "charge_state": int(self.charge_state), "voltages_ext": [0, 0, 0, 0], "mode": 0, "fault_bitmask": 0}


@_record
class Wind:
    """WIND (168, ardupilotmega). MAVLink: direction (deg the wind comes FROM; ArduPilot sends
    (-180, 180], here [0, 360) unless ``ardupilot_signed_direction``), speed (m/s), speed_z (m/s, NED
    down-positive; 0 for a copter). No uncertainty, no timestamp on the wire."""

    MSG_ID: ClassVar[int] = 168
    NAME: ClassVar[str] = "WIND"
    t_s: float
    available_t_s: float
    direction_deg: float
    speed_m_s: float
    speed_z_m_s: float

    def mavlink_fields(self) -> dict[str, Any]:
        return {"direction": self.direction_deg, "speed": self.speed_m_s, "speed_z": self.speed_z_m_s}


@_record
class WindCov:
    """WIND_COV (231), PX4's form. MAVLink: time_usec = t_s * 1e6; wind_x (north), wind_y (east), wind_z
    (down; 0) the wind blows TOWARD, m/s; var_horiz = var_north + var_east in (m/s)^2 (PX4 fills a
    VARIANCE although the spec says m/s); var_vert 0; wind_alt (m AMSL); horiz_accuracy, vert_accuracy 0."""

    MSG_ID: ClassVar[int] = 231
    NAME: ClassVar[str] = "WIND_COV"
    t_s: float
    available_t_s: float
    wind_x_m_s: float
    wind_y_m_s: float
    wind_z_m_s: float
    var_horiz_m2_s2: float
    var_vert_m2_s2: float
    wind_alt_msl_m: float
    horiz_accuracy_m_s: float
    vert_accuracy_m_s: float

    def mavlink_fields(self) -> dict[str, Any]:
        return {"time_usec": round(self.t_s * 1e6), "wind_x": self.wind_x_m_s, "wind_y": self.wind_y_m_s,
                "wind_z": self.wind_z_m_s, "var_horiz": self.var_horiz_m2_s2, "var_vert": self.var_vert_m2_s2,
                "wind_alt": self.wind_alt_msl_m, "horiz_accuracy": self.horiz_accuracy_m_s,
                "vert_accuracy": self.vert_accuracy_m_s}


Record = GlobalPositionInt | Attitude | VfrHud | BatteryStatus | Wind | WindCov


def _ms(t_s: float) -> int:
    return max(int(round(t_s * 1e3)), 0) & 0xFFFFFFFF


def _i16(x: float) -> int:
    v = round(x)
    return -32768 if v < -32768 else 32767 if v > 32767 else v


# ---- pure constructors ------------------------------------------------------------------------------
# Each takes the truth state, the record's measurement time and delay, and ``z``: the additive noise of
# its fields, already scaled (a row of :class:`RowNoise`; zeros give the noiseless record).

class RowNoise:
    """Rows of independent Gaussian noise, row i ~ N(0, diag(sigmas^2)), drawn in blocks from a Generator."""

    __slots__ = ("rng", "sigmas", "block_rows", "_it")

    def __init__(self, rng: np.random.Generator, sigmas, block_rows: int = 64):
        self.rng = rng
        self.sigmas = np.asarray(sigmas, dtype=float)
        self.block_rows = int(block_rows)
        self._it = iter(())

    def block(self) -> list[list[float]]:
        """The next ``block`` rows (the scheduler's fast path indexes them in order)."""
        return (self.rng.standard_normal((self.block_rows, len(self.sigmas))) * self.sigmas).tolist()

    def row(self) -> list[float]:
        r = next(self._it, None)
        if r is None:
            self._it = iter(self.block())
            r = next(self._it)
        return r


def position_sigmas(p: TelemetryParams) -> tuple[float, ...]:
    """Noise of (n m, e m, alt m, heading deg, vn, ve, vd m/s) in GLOBAL_POSITION_INT."""
    v = p.velocity_noise_m_s
    return (p.position_noise_m, p.position_noise_m, p.alt_noise_m, p.attitude_noise_deg, v, v, v)


def attitude_sigmas(p: TelemetryParams) -> tuple[float, ...]:
    """Noise of (roll, pitch, yaw rad, rollspeed, pitchspeed, yawspeed rad/s) in ATTITUDE."""
    a = p.attitude_noise_deg * DEG
    r = p.rate_noise_deg_s * DEG
    return (a, a, a, r, r, r)


def vfr_hud_sigmas(p: TelemetryParams) -> tuple[float, ...]:
    """Noise of (vn, ve m/s, alt m, climb m/s) in VFR_HUD."""
    v = p.velocity_noise_m_s
    return (v, v, p.alt_noise_m, v)


def battery_sigmas(p: TelemetryParams) -> tuple[float, ...]:
    """Noise of (voltage V, current A) in BATTERY_STATUS."""
    return (p.voltage_noise_v, p.current_noise_a)


def make_global_position_int(s: VehicleState, t_s: float, delay_s: float, z, origin: GeoOrigin) -> GlobalPositionInt:
    """GLOBAL_POSITION_INT from the truth; ``z`` = noise of (n, e, alt, heading deg, vn, ve, vd)."""
    alt = s.alt_m + z[2]
    return _new(GlobalPositionInt, (
        t_s, t_s + delay_s,
        origin.lat_deg + (s.n_m + z[0]) * origin.deg_per_m_north,
        origin.lon_deg + (s.e_m + z[1]) * origin.deg_per_m_east,
        origin.alt_msl_m + alt, alt,
        s.vn_m_s + z[4], s.ve_m_s + z[5], z[6] - s.vu_m_s,
        (s.yaw_rad / DEG + z[3]) % 360.0))


def make_attitude(s: VehicleState, t_s: float, delay_s: float, z) -> Attitude:
    """ATTITUDE from the truth; ``z`` = noise of (roll, pitch, yaw, rollspeed, pitchspeed, yawspeed)."""
    yaw = s.yaw_rad + z[2]
    if yaw > math.pi:
        yaw -= 2.0 * math.pi
    elif yaw < -math.pi:
        yaw += 2.0 * math.pi
    return _new(Attitude, (
        t_s, t_s + delay_s, s.roll_rad + z[0], s.pitch_rad + z[1], yaw,
        s.rollspeed_rad_s + z[3], s.pitchspeed_rad_s + z[4], s.yawspeed_rad_s + z[5]))


def make_vfr_hud(s: VehicleState, t_s: float, delay_s: float, z, origin: GeoOrigin,
                 wind_est_ne_m_s: tuple[float, float]) -> VfrHud:
    """VFR_HUD from the truth and the autopilot's wind estimate; ``z`` = noise of (vn, ve, alt, climb)."""
    vn = s.vn_m_s + z[0]
    ve = s.ve_m_s + z[1]
    an = vn - wind_est_ne_m_s[0]
    ae = ve - wind_est_ne_m_s[1]
    return _new(VfrHud, (
        t_s, t_s + delay_s, math.sqrt(an * an + ae * ae), math.sqrt(vn * vn + ve * ve),
        int(round(s.yaw_rad / DEG)) % 360, int(round(100.0 * s.throttle_frac)),
        origin.alt_msl_m + s.alt_m + z[2], s.vu_m_s + z[3]))


def make_battery_status(s: VehicleState, t_s: float, delay_s: float, z, cells: int, px4: bool = False) -> BatteryStatus:
    """BATTERY_STATUS from the truth's terminal values and its SOC ESTIMATE; ``z`` = noise of (V, A).

    ``px4``: as PX4 v1.15.4 fills it without a current sensor (SIH, ``../shared/data/px4-sitl/``):
    current_battery -1 A (-100 cA, "no sensor"), current_consumed 0 mAh (never counts), energy_consumed -1,
    charge_state 1 (OK); the percent is the only charge it reports."""
    pct = int(round(100.0 * s.soc_est))
    pct = 0 if pct < 0 else 100 if pct > 100 else pct
    if px4:
        return _new(BatteryStatus, (t_s, t_s + delay_s, s.voltage_v + z[0], -1.0, 0, -1, pct, cells, 1))
    return _new(BatteryStatus, (
        t_s, t_s + delay_s, s.voltage_v + z[0], s.current_a + z[1], max(int(s.est_consumed_mah), 0),
        max(int(s.est_energy_consumed_j / 100.0), 0), pct, cells, 0))


def wind_from_deg(wind_n_m_s: float, wind_e_m_s: float, signed: bool = False) -> float:
    """Direction the wind comes FROM (deg true) of a (north, east) vector it blows TOWARD.

    ``signed``: ArduPilot's form ``degrees(atan2(-e, -n))`` in (-180, 180]; otherwise [0, 360).
    """
    d = math.degrees(math.atan2(-wind_e_m_s, -wind_n_m_s))
    return d if signed else d % 360.0


def make_wind(t_s: float, delay_s: float, wind_est_ne_m_s: tuple[float, float], signed: bool = False) -> Wind:
    """ArduPilot's WIND from its wind estimate (no uncertainty; speed_z 0 for a copter)."""
    wn, we = wind_est_ne_m_s
    return _new(Wind, (t_s, t_s + delay_s, wind_from_deg(wn, we, signed), math.hypot(wn, we), 0.0))


def make_wind_cov(t_s: float, delay_s: float, wind_est_ne_m_s: tuple[float, float], alt_msl_m: float,
                  sigma_m_s: float) -> WindCov:
    """PX4's WIND_COV: var_horiz = var_north + var_east = 2 sigma^2 in (m/s)^2 (a variance, not a sigma)."""
    return _new(WindCov, (t_s, t_s + delay_s, wind_est_ne_m_s[0], wind_est_ne_m_s[1], 0.0,
                          2.0 * sigma_m_s * sigma_m_s, 0.0, alt_msl_m, 0.0, 0.0))


def _position_maker(origin: GeoOrigin):
    """:func:`make_global_position_int` with ``origin`` bound: the same arithmetic, the origin's constants read once."""
    lat0, lon0, alt0 = origin.lat_deg, origin.lon_deg, origin.alt_msl_m
    dpn, dpe = origin.deg_per_m_north, origin.deg_per_m_east

    def make(s: VehicleState, t_s: float, delay_s: float, z) -> GlobalPositionInt:
        alt = s.alt_m + z[2]
        return _new(GlobalPositionInt, (
            t_s, t_s + delay_s, lat0 + (s.n_m + z[0]) * dpn, lon0 + (s.e_m + z[1]) * dpe, alt0 + alt, alt,
            s.vn_m_s + z[4], s.ve_m_s + z[5], z[6] - s.vu_m_s, (s.yaw_rad / DEG + z[3]) % 360.0))

    return make


def _battery_maker(cells: int):
    """:func:`make_battery_status` (ArduPilot's form) with ``cells`` bound: the same arithmetic, one frame."""

    def make(s: VehicleState, t_s: float, delay_s: float, z) -> BatteryStatus:
        pct = int(round(100.0 * s.soc_est))
        pct = 0 if pct < 0 else 100 if pct > 100 else pct
        return _new(BatteryStatus, (
            t_s, t_s + delay_s, s.voltage_v + z[0], s.current_a + z[1], max(int(s.est_consumed_mah), 0),
            max(int(s.est_energy_consumed_j / 100.0), 0), pct, cells, 0))

    return make


# ---- scheduler --------------------------------------------------------------------------------------
class _TelemetryStream:
    """One telemetry stream's schedule: due times t0 + k / rate, records pending until t + delay."""

    __slots__ = ("period", "delay", "k", "t0", "next_due", "next_event", "pending", "make", "noise", "args",
                 "rows", "j", "call")

    def __init__(self, rate_hz: float, delay_s: float, make, noise: "RowNoise", args=()):
        self.period = 1.0 / rate_hz if rate_hz > 0 else 0.0
        self.delay = delay_s
        self.k = 0
        self.t0 = math.nan
        self.next_due = math.nan
        self.next_event = -math.inf  # min(next_due, first pending available_t_s)
        self.pending: collections.deque = collections.deque()
        self.make = make            # make(state, t_s, delay_s, noise_row, *args) -> record
        self.noise = noise
        self.args = args
        # the same call with the arguments bound (the scheduler's hot path calls it with four)
        self.call = make if not args else (lambda s, t_s, delay_s, z: make(s, t_s, delay_s, z, *args))
        self.rows: list = []        # a block of noise rows, consumed in order
        self.j = 0


class TelemetrySynth:
    """Emits, for each truth state, the records that are due at their configured rates and delays.

    ``step(state)`` returns the records whose ``available_t_s <= state.t_s``, stream by stream, each
    stream in time order. The first state starts every stream's schedule (all streams due at once).
    Holds the autopilot's crude wind estimate (lag + bias + noise) that WIND, WIND_COV and VFR_HUD use.
    """

    __slots__ = (
        '_active', '_cov_sigma', '_lag_dt', '_lag_k', '_signed', '_streams', '_t_prev', '_we', '_wn',
        'cells', 'origin', 'params', 'wind_bias_ne_m_s',
    )

    def __init__(self, params: TelemetryParams | None, rng: np.random.Generator, *, cells: int = 4):
        self.params = p = params or TelemetryParams()
        self.origin = GeoOrigin.from_params(p)
        self.cells = cells
        b = p.wind_estimate_bias_max_m_s
        self.wind_bias_ne_m_s = (b * (2.0 * rng.random() - 1.0), b * (2.0 * rng.random() - 1.0))
        self._wn = self._we = math.nan
        self._t_prev = math.nan
        self._lag_dt = math.nan
        self._lag_k = 1.0
        self._signed = p.ardupilot_signed_direction
        self._cov_sigma = p.wind_cov_sigma_m_s
        o = self.origin
        wv = p.wind_estimate_noise_m_s
        self._streams = [
            _TelemetryStream(p.position_rate_hz, p.position_delay_s, make_global_position_int,
                    RowNoise(rng, position_sigmas(p)), (o,)),
            _TelemetryStream(p.attitude_rate_hz, p.attitude_delay_s, make_attitude, RowNoise(rng, attitude_sigmas(p))),
            _TelemetryStream(p.vfr_hud_rate_hz, p.vfr_hud_delay_s, self._make_vfr_hud,
                    RowNoise(rng, vfr_hud_sigmas(p) + (wv, wv))),
            _TelemetryStream(p.battery_rate_hz, p.battery_delay_s, make_battery_status, RowNoise(rng, battery_sigmas(p)),
                    (self.cells,)),
            _TelemetryStream(p.wind_rate_hz, p.wind_delay_s, self._make_wind, RowNoise(rng, (wv, wv))),
            _TelemetryStream(p.wind_cov_rate_hz, p.wind_cov_delay_s, self._make_wind_cov, RowNoise(rng, (wv, wv))),
        ]
        self._streams[0].call = _position_maker(o)
        self._streams[3].call = _battery_maker(self.cells)
        self._active = [st for st in self._streams if st.period > 0.0]

    def wind_estimate_ne_m_s(self, z=(0.0, 0.0)) -> tuple[float, float]:
        """One report of the autopilot's wind estimate: lagged truth + bias + the noise ``z`` (m/s)."""
        b = self.wind_bias_ne_m_s
        return (self._wn + b[0] + z[0], self._we + b[1] + z[1])

    def _make_vfr_hud(self, s: VehicleState, t_s: float, delay_s: float, z) -> VfrHud:
        b = self.wind_bias_ne_m_s
        return make_vfr_hud(s, t_s, delay_s, z, self.origin, (self._wn + b[0] + z[4], self._we + b[1] + z[5]))

    def _make_wind(self, s: VehicleState, t_s: float, delay_s: float, z) -> Wind:
        b = self.wind_bias_ne_m_s
        return make_wind(t_s, delay_s, (self._wn + b[0] + z[0], self._we + b[1] + z[1]), self._signed)

    def _make_wind_cov(self, s: VehicleState, t_s: float, delay_s: float, z) -> WindCov:
        b = self.wind_bias_ne_m_s
        return make_wind_cov(t_s, delay_s, (self._wn + b[0] + z[0], self._we + b[1] + z[1]),
                             self.origin.alt_msl_m + s.alt_m, self._cov_sigma)

    def step(self, s: VehicleState) -> list[Record]:
        t = s.t_s
        # the autopilot's wind estimate: first-order lag of the true wind at the vehicle
        tp = self._t_prev
        if tp != tp:
            self._wn, self._we = s.wind_n_m_s, s.wind_e_m_s
            for st in self._active:
                st.t0 = st.next_due = t
        else:
            if t != tp:
                dt = t - tp
                if dt != self._lag_dt:
                    tau = self.params.wind_estimate_time_constant_s
                    self._lag_k = -math.expm1(-dt / tau) if tau > 0.0 else 1.0
                    self._lag_dt = dt
                k = self._lag_k
                self._wn += (s.wind_n_m_s - self._wn) * k
                self._we += (s.wind_e_m_s - self._we) * k
        self._t_prev = t
        tol = t + 1e-9
        out: list[Record] = []
        for st in self._active:
            if st.next_event > tol:     # nothing due and nothing to deliver on this stream
                continue
            pend = st.pending
            while pend and pend[0].available_t_s <= tol:
                out.append(pend.popleft())
            nd = st.next_due
            if nd <= tol:
                make, delay, period, t0, k, rows, j = st.call, st.delay, st.period, st.t0, st.k, st.rows, st.j
                while nd <= tol:
                    if j >= len(rows):
                        st.rows = rows = st.noise.block()
                        j = 0
                    r = make(s, nd, delay, rows[j])
                    if pend or r.available_t_s > tol:
                        pend.append(r)
                    else:                 # already deliverable and nothing older waits: skip the queue
                        out.append(r)
                    j += 1
                    k += 1
                    nd = t0 + k * period
                st.k = k
                st.j = j
                st.next_due = nd
            if pend:
                a = pend[0].available_t_s
                st.next_event = a if a < nd else nd
            else:
                st.next_event = nd
        return out
