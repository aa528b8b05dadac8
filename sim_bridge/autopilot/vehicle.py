"""The simulated MAVLink vehicle: an ArduPilot-style copter flying the vehicle truth under the true wind.

Two layers, in one module:

- :class:`MavlinkVehicle`, the **sans-I/O core**: bytes in, bytes out. ``receive(data, wall_t)`` takes one
  UDP datagram (or, with ``link=``, a chunk of a TCP stream) and returns the frames to send back;
  ``update(wall_t)`` advances the physics to the simulated time that goes with the wall time
  (``sim_t = speedup * (wall_t - wall_0)``, at most ``max_steps_per_update`` physics steps per call) and
  returns the telemetry frames that fell due. ``advance_sim(seconds)`` steps the physics directly (tests).
  pymavlink's ``MAVLink`` codec does the framing (``parse_buffer`` / ``pack``), MAVLink 2, system id
  ``sysid`` (default 1), component 1. No sockets, no clocks, no asyncio: every time is an argument (the
  only clock read is the optional ``unix_clock`` that keeps outgoing signing timestamps near real time).
- :class:`VehicleServer`, a thin **asyncio driver**: a UDP ``DatagramProtocol`` (listen address; replies
  and streams go to every peer that sent a valid frame in the last ``peer_timeout_s`` and to the static
  ``send_to`` peers, like PX4 SITL sending to 14540) and an optional TCP server (one parser per
  connection). It calls ``update`` every few milliseconds of wall time.

Conventions (an ArduCopter 4.x look-alike; say ArduPilot when a ground station asks)
------------------------------------------------------------------------------------
- HEARTBEAT: type MAV_TYPE_QUADROTOR (2), autopilot MAV_AUTOPILOT_ARDUPILOTMEGA (3), mavlink_version 3.
  ``base_mode`` as ArduCopter builds it: CUSTOM_MODE_ENABLED | STABILIZE_ENABLED | MANUAL_INPUT_ENABLED,
  plus GUIDED_ENABLED in AUTO, GUIDED, LOITER, RTL, plus SAFETY_ARMED when armed. ``custom_mode`` is the
  copter mode number. ``system_status``: STANDBY disarmed, ACTIVE armed, CRITICAL with the estimated
  state of charge below 15 %, EMERGENCY after a crash. 1 Hz in simulated time and never less than 1 Hz of
  wall time (an extra heartbeat also follows every mode or arming change).
- Custom modes: STABILIZE 0 (no RC is simulated: holds position and altitude like LOITER), AUTO 3 (the
  mission), GUIDED 4 (NAV_TAKEOFF, DO_REPOSITION, SET_POSITION_TARGET_GLOBAL_INT), LOITER 5 (hold where the
  mode was entered), RTL 6 (climb to RTL_ALT if lower, fly home at RTL_SPEED, land at home, disarm),
  LAND 9 (land where the mode was entered, disarm). The vehicle boots in STABILIZE, disarmed, at home on
  the flat ground at the telemetry origin. Other ArduCopter modes (ALT_HOLD, POSHOLD, ...) are
  MAV_RESULT_UNSUPPORTED.
- EXTENDED_SYS_STATE landed_state: ON_GROUND (also after a crash), TAKEOFF (climbing to a takeoff
  altitude), LANDING (any landing descent), IN_AIR; vtol_state UNDEFINED.
- Arming: MAV_CMD_COMPONENT_ARM_DISARM (400) param1 1/0; param2 21196 forces (skips the mode and battery
  checks). Arming is refused in RTL and LAND (MAVSDK switches to LOITER first, as with ArduPilot), below
  5 % estimated charge, and after a crash. Disarming in the air is refused even when forced (the truth
  model has no free fall). Arming sets home to the current position unless DO_SET_HOME set it. The vehicle
  disarms itself at touchdown; DISARM_DELAY (s, 0 = off, the default here) disarms an idle armed vehicle.
- Commands (COMMAND_LONG and COMMAND_INT, COMMAND_ACK echoes the command id to the sender):
  NAV_TAKEOFF 22 (GUIDED, armed, on the ground; param7 = altitude above home), DO_SET_MODE 176 (param1
  must carry CUSTOM_MODE_ENABLED; AUTO needs a mission), DO_REPOSITION 192 (flying; GUIDED or param2 flag
  CHANGE_MODE; COMMAND_INT: x, y degE7, INT32_MAX = keep, z in the command's frame; COMMAND_LONG: param5,
  param6 degrees, param7 AMSL; param1 > 0 sets the speed), NAV_RETURN_TO_LAUNCH 20, NAV_LAND 21 (lands
  where it is, like ArduCopter), DO_SET_HOME 179 (param1 1 = here), MISSION_START 300 (param1 = first
  item), DO_SET_MISSION_CURRENT 224, DO_CHANGE_SPEED 178, SET_MESSAGE_INTERVAL 511, GET_MESSAGE_INTERVAL
  510, REQUEST_MESSAGE 512, REQUEST_AUTOPILOT_CAPABILITIES 520 (AUTOPILOT_VERSION: MISSION_INT,
  COMMAND_INT, PARAM_FLOAT, SET_POSITION_TARGET_GLOBAL_INT, MAVLINK2, PARAM_ENCODE_C_CAST); any other
  command (REQUEST_PROTOCOL_VERSION 519 included: pymavlink 2.4 has no PROTOCOL_VERSION message) is
  MAV_RESULT_UNSUPPORTED. Retries are idempotent: a
  COMMAND_LONG with confirmation > 0, or an identical COMMAND_INT, from the same sender within
  ``retry_window_s`` of the last executed command gets the cached ACK again without executing twice.
  Legacy SET_MODE (11) is accepted (ACK with command 11, as ArduPilot does).
- Altitude frames: GLOBAL / GLOBAL_INT = AMSL; GLOBAL_RELATIVE_ALT(_INT) = above home; GLOBAL_TERRAIN_ALT
  (_INT) = above the (flat) terrain, i.e. above home. A relative altitude of 0 in a waypoint, reposition
  or setpoint means "keep the current altitude". Targets beyond ``max_range_m`` from the origin, below the
  ground or above 1000 m are refused.
- NaN: MAVLink's "NaN = default / unchanged" is honoured where the spec defines it (yaw params, speed,
  NAV_LAND param4, the params of a takeoff mission item); a NaN in a field that carries the command's
  meaning (a position, an altitude, a mode, an arm flag, an interval, a parameter value) rejects the
  command (MAV_RESULT_DENIED or the matching MAV_MISSION_INVALID_*), counted as ``nan_field``.
- SET_POSITION_TARGET_GLOBAL_INT (86) in GUIDED while flying: a position setpoint (x/y/z ignore bits
  select what is kept); velocity-only setpoints are not supported (counted). No ACK (as ArduPilot).
- Mission protocol (MISSION type only; FENCE and RALLY read as empty, and a non-empty upload of them is
  MAV_MISSION_UNSUPPORTED): upload MISSION_COUNT -> MISSION_REQUEST_INT per item (also accepts
  MISSION_ITEM for MISSION_ITEM_INT) -> MISSION_ACK; a missing item is re-requested after
  ``mission_timeout_s`` = 1.5 s of wall time, at most ``mission_retries`` = 5 times, then the upload is
  cancelled (MISSION_ACK OPERATION_CANCELLED) and the old mission kept. Download MISSION_REQUEST_LIST ->
  MISSION_COUNT -> items on request (INT or float, as asked); MISSION_CLEAR_ALL; MISSION_SET_CURRENT
  (answered with MISSION_CURRENT). Item 0 is an ordinary item (MAVSDK does not send ArduPilot's home item;
  a home item from another ground station is a waypoint at home and is reached at once). Items run in
  AUTO: NAV_WAYPOINT 16 (param1 hold s), NAV_LOITER_UNLIM 17, NAV_LOITER_TIME 19, NAV_RETURN_TO_LAUNCH 20,
  NAV_LAND 21, NAV_TAKEOFF 22 (lat/lon 0 = here), DO_CHANGE_SPEED 178; other DO/CONDITION items are
  accepted and skipped. MISSION_ITEM_REACHED when an item completes, MISSION_CURRENT (seq, total,
  mission_state, mission_mode) at 1 Hz and at every change. An AUTO mission started on the ground (armed)
  takes off at the first navigation item. After the last item the vehicle holds there (COMPLETE).
- Parameters (c-cast encoding, as ArduPilot): SYSID_THISMAV, WPNAV_SPEED (cm/s: the airspeed held along
  the track in AUTO and GUIDED), WPNAV_SPEED_UP, WPNAV_SPEED_DN, WPNAV_RADIUS, RTL_ALT (cm), RTL_SPEED
  (cm/s, 0 = WPNAV_SPEED), LAND_SPEED, DISARM_DELAY, BATT_CAPACITY, SIM_SPEEDUP. Read-only ones answer a
  PARAM_SET with their unchanged value (counted ``param_readonly``); unknown names get no answer.
- Streams and their default rates in SIMULATED time (SET_MESSAGE_INTERVAL / REQUEST_MESSAGE act on them;
  intervals are simulated time, like SITL with a speedup): HEARTBEAT 1 Hz, SYS_STATUS 1, GPS_RAW_INT 2,
  ATTITUDE, GLOBAL_POSITION_INT, VFR_HUD, BATTERY_STATUS, WIND (168), WIND_COV (231) at the ``[telemetry]``
  rates of ``configs/sim.toml`` with their delays and noise (:mod:`sim_bridge.vehicle.telemetry` builds these
  records), HOME_POSITION 0.2 Hz, EXTENDED_SYS_STATE 1, MISSION_CURRENT 1. STATUSTEXT is sent on events
  (crash, landing, mission complete, refusals) and on request (REQUEST_MESSAGE 253: the rejection
  counters).
- Crash: when the truth reports ``crashed`` (battery exhausted, voltage cutoff, power not deliverable,
  impact) the vehicle sends STATUSTEXT EMERGENCY "CRASH: <reason>", reports ON_GROUND, system_status
  EMERGENCY, and refuses every flight command from then on.

Clients
-------
- MAVSDK 4.x (the native ``mavsdk`` package, ``mavsdk.asyncio``; no ``mavsdk_server``): let it listen,
  ``add_any_connection("udpin://127.0.0.1:P")``, and start the simulator with ``send_to=[("127.0.0.1", P)]``
  (``ewr sim --listen udp:127.0.0.1:Q --send-to udp:127.0.0.1:P``). A ground-station MAVSDK does not
  heartbeat before it has found a system, so ``udpout`` to the simulator would wait forever. At connect it
  sends REQUEST_MESSAGE(AUTOPILOT_VERSION) (its mission transfer refuses to run unless the capabilities
  have MISSION_INT), REQUEST_MESSAGE(HOME_POSITION) every 2 s until it has a home, and
  SET_MESSAGE_INTERVAL(EXTENDED_SYS_STATE, 1 Hz); no parameters. Action.takeoff = DO_SET_MODE GUIDED +
  NAV_TAKEOFF(param7 = set_takeoff_altitude); goto_location = COMMAND_INT DO_REPOSITION (GLOBAL_INT, AMSL,
  CHANGE_MODE); Mission.start_mission = DO_SET_MODE AUTO + MISSION_START; return_to_launch = DO_SET_MODE
  RTL; land = NAV_LAND. Mission items arrive as NAV_WAYPOINT + DO_CHANGE_SPEED pairs.
- pymavlink / MAVProxy / the EWR agent: ``udpout:`` (or ``udp:``) to the ``--listen`` port and send a
  HEARTBEAT first, or listen (``udpin:``) on a ``--send-to`` port. A listener and the simulator cannot both
  bind one UDP port. REQUEST_DATA_STREAM (66) is ignored: use SET_MESSAGE_INTERVAL.

Signing (MAVLink 2)
-------------------
With a key (:func:`load_signing_key`), :meth:`MavlinkVehicle.setup_signing` mirrors pymavlink's
``mavutil.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=...)``: every outgoing frame is
signed, and with ``require_signing`` (the default) every incoming frame must carry a valid signature
except HEARTBEAT and RADIO_STATUS (allowed unsigned: they change nothing and let a peer be found).
Unsigned frames count ``unsigned``, wrongly signed ones ``bad_signature``. pymavlink's own signature
check updates the stream timestamp before it verifies the HMAC (a forged frame with a large timestamp
would lock the real sender out); here the HMAC is verified first, then the timestamp must increase per
(link id, system, component) stream, and a new stream may be at most one minute behind.

Rejections
----------
Nothing a peer sends can crash the core or change its state unless it is a valid, addressed, signed (when
required) frame with valid fields. Every rejected frame is counted by reason in :attr:`MavlinkVehicle.rejected`
(a ``collections.Counter``; :attr:`MavlinkVehicle.rejected_total` is the sum): ``bad_prefix``,
``bad_crc``, ``bad_length``, ``bad_flags``, ``malformed``, ``truncated`` (a datagram ending inside a
frame), ``unknown_msgid``, ``unsigned``, ``bad_signature``, ``wrong_target`` (target_system neither ours
nor 0), ``wrong_component``, ``own_echo`` (our own sysid/compid coming back), ``nan_field``,
``invalid_param``, ``unsupported_frame``, ``unsupported_setpoint``, ``not_guided``, ``mission_protocol``,
``param_unknown``, ``param_readonly``, ``parser_exception``, ``handler_exception``. SYS_STATUS carries
the total in ``errors_comm`` (signing in errors_count1, addressing in 2, framing in 3, fields in 4) and
REQUEST_MESSAGE 253 answers with STATUSTEXT lines listing them. Commands that are valid but not possible
now (takeoff while disarmed, ...) are not rejections: they get their MAV_RESULT and count in
:attr:`MavlinkVehicle.denied`.
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import hashlib
import logging
import math
import struct
import time
import types
from typing import Any, Callable, Iterable, Sequence

import numpy as np
from agent.adapters.mavlink_link import (check_signature_hmac_first, load_signing_key,  # noqa: F401
                                        reset_parser)  # shared with the agent
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_bridge.vehicle import telemetry as tlm
from sim_bridge.params import SimConfig, TelemetryParams
from sim_bridge.vehicle.physics import Command, VehicleState, vehicle_from_config
from sim_bridge.wind.field import TrueWindField
from sim_bridge.wind.series import WindSeries

log = logging.getLogger(__name__)

M = mavlink  # constants and message classes

# ---- identity and modes -------------------------------------------------------------------------------
STABILIZE, AUTO, GUIDED, LOITER, RTL, LAND = 0, 3, 4, 5, 6, 9
MODE_NAMES = {STABILIZE: "STABILIZE", AUTO: "AUTO", GUIDED: "GUIDED", LOITER: "LOITER", RTL: "RTL", LAND: "LAND"}
MODE_NUMBERS = {v: k for k, v in MODE_NAMES.items()}
# other ArduCopter modes: answered MAV_RESULT_UNSUPPORTED rather than rejected as invalid
ARDUCOPTER_OTHER_MODES = frozenset({1, 2, 7, 11, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28})
_GUIDED_FLAG_MODES = frozenset({AUTO, GUIDED, LOITER, RTL})

FORCE_MAGIC = 21196.0
INT32_MAX = 2 ** 31 - 1
UNSIGNED_OK_MSGIDS = frozenset({M.MAVLINK_MSG_ID_HEARTBEAT, M.MAVLINK_MSG_ID_RADIO_STATUS})
MSG_STATUSTEXT = M.MAVLINK_MSG_ID_STATUSTEXT

_AMSL_FRAMES = frozenset({M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT})
_REL_FRAMES = frozenset({M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                         M.MAV_FRAME_GLOBAL_TERRAIN_ALT, M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT})
_GLOBAL_FRAMES = _AMSL_FRAMES | _REL_FRAMES

NAV_WAYPOINT, NAV_LOITER_UNLIM, NAV_LOITER_TIME, NAV_RTL, NAV_LAND, NAV_TAKEOFF, NAV_DELAY = 16, 17, 19, 20, 21, 22, 93
DO_CHANGE_SPEED = 178
_NAV_POSITIONAL = frozenset({NAV_WAYPOINT, NAV_LOITER_UNLIM, NAV_LOITER_TIME, NAV_LAND, NAV_TAKEOFF})
_NAV_SUPPORTED = _NAV_POSITIONAL | {NAV_RTL, NAV_DELAY}
_LATLON_ZERO_IS_HERE = frozenset({NAV_LOITER_UNLIM, NAV_LOITER_TIME, NAV_LAND, NAV_TAKEOFF})

CAPABILITIES = (M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST)
FLIGHT_SW_VERSION = (4 << 24) | (5 << 16) | (0 << 8) | 255       # "4.5.0 official"

_SENSORS = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL | M.MAV_SYS_STATUS_SENSOR_3D_MAG
            | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | M.MAV_SYS_STATUS_SENSOR_GPS
            | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
            | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
            | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
            | M.MAV_SYS_STATUS_AHRS | M.MAV_SYS_STATUS_SENSOR_BATTERY)

# reason groups for SYS_STATUS.errors_count1..4
_SIGNING_REASONS = ("unsigned", "bad_signature")
_ADDRESS_REASONS = ("wrong_target", "wrong_component", "own_echo")
_FRAMING_REASONS = ("bad_prefix", "bad_crc", "bad_length", "bad_flags", "malformed", "truncated", "unknown_msgid",
                    "parser_exception")
REJECTION_REASONS = _FRAMING_REASONS + _SIGNING_REASONS + _ADDRESS_REASONS + (
    "nan_field", "invalid_param", "unsupported_frame", "unsupported_setpoint", "not_guided", "mission_protocol",
    "param_unknown", "param_readonly", "handler_exception")

# re-executed even when they look like retries (they only send something back)
_QUERY_COMMANDS = frozenset({M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAV_CMD_GET_MESSAGE_INTERVAL, M.MAV_CMD_REQUEST_MESSAGE,
                             M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, M.MAV_CMD_DO_CHANGE_SPEED})
SIGNING_EPOCH_UNIX_S = 1420070400       # MAVLink 2 signing timestamps count 10 us from 2015-01-01
_GROUND = Command()                     # on the ground: stay there


def _finite(*xs: float) -> bool:
    for x in xs:
        if not math.isfinite(x):
            return False
    return True


_check_signature = check_signature_hmac_first  # shared with the agent's link


def _allow_any(_mav, _msg_id: int) -> bool:
    return True


def _clamp_i16(x: float) -> int:
    v = int(round(x)) if math.isfinite(x) else 0
    return -32768 if v < -32768 else 32767 if v > 32767 else v


_reset_parser = reset_parser  # one implementation, in the adapter


# ---- parameters ---------------------------------------------------------------------------------------
@dataclasses.dataclass
class Param:
    name: str
    ptype: int
    value: float
    lo: float
    hi: float
    writable: bool = True

    def wire_value(self) -> float:
        return float(self.value)      # c-cast encoding: integers travel as their float value


# ---- mission items ------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class MissionItem:
    """One mission item as stored (the MISSION_ITEM_INT form: x, y are degE7 in global frames)."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float
    mission_type: int = 0

    def key(self) -> tuple:
        """Comparable identity (NaN-safe)."""
        return (self.seq, self.frame, self.command, self.current, self.autocontinue,
                struct.pack("<5d", self.param1, self.param2, self.param3, self.param4, self.z), self.x, self.y,
                self.mission_type)


@dataclasses.dataclass
class _Upload:
    partner: tuple[int, int]
    count: int
    mission_type: int
    items: list
    next_seq: int
    deadline: float
    retries: int


@dataclasses.dataclass
class _Stream:
    interval: float | None      # simulated seconds; None = off
    default: float | None
    next_due: float = 0.0


class _LastCommand:
    __slots__ = ("command", "key", "result", "wall_t")

    def __init__(self, command: int, key: bytes, result: int, wall_t: float):
        self.command = command
        self.key = key
        self.result = result
        self.wall_t = wall_t


# ---- the core -----------------------------------------------------------------------------------------
class MavlinkVehicle:
    """Sans-I/O MAVLink endpoint of one simulated copter (see the module docstring for the conventions).

    ``cfg`` gives the vehicle, battery, wind and telemetry models; ``series`` the replayed wind log.
    ``speedup`` = simulated seconds per wall second; ``physics_hz`` the fixed physics rate (simulated).
    All randomness comes from ``seed``.
    """

    def __init__(self, cfg: SimConfig, series: WindSeries, *, sysid: int = 1, compid: int = 1, seed: int = 0,
                 speedup: float = 1.0, physics_hz: float = 50.0, signing_key: bytes | None = None,
                 require_signing: bool = True, unix_clock: Callable[[], float] | None = time.time,
                 max_steps_per_update: int = 2000, mission_timeout_s: float = 1.5, mission_retries: int = 5,
                 retry_window_s: float = 3.0, max_range_m: float = 50_000.0, max_mission_items: int = 700):
        if not (1 <= sysid <= 255 and 0 <= compid <= 255):
            raise ValueError(f"sysid {sysid} must be 1..255 and compid {compid} 0..255")
        if not (math.isfinite(speedup) and speedup > 0):
            raise ValueError(f"speedup {speedup!r} must be > 0")
        if not (math.isfinite(physics_hz) and 1.0 <= physics_hz <= 2000.0):
            raise ValueError(f"physics_hz {physics_hz!r} must be in [1, 2000]")
        self.cfg = cfg
        self.sysid = int(sysid)
        self.compid = int(compid)
        self.speedup = float(speedup)
        self.dt = 1.0 / physics_hz
        self.max_steps_per_update = int(max_steps_per_update)
        self.mission_timeout_s = float(mission_timeout_s)
        self.mission_retries = int(mission_retries)
        self.retry_window_s = float(retry_window_s)
        self.max_range_m = float(max_range_m)
        self.max_mission_items = int(max_mission_items)
        self._unix_clock = unix_clock

        ss = np.random.SeedSequence(int(seed))
        r_field, r_turb, r_vehicle, r_tlm, r_noise = (np.random.default_rng(s) for s in ss.spawn(5))
        self.field = TrueWindField(series, cfg.wind_field, rng=r_field)
        self._turb = self.field.turbulence(r_turb)
        self.vehicle = vehicle_from_config(cfg, r_vehicle)
        self.vp = cfg.vehicle
        tp: TelemetryParams = cfg.telemetry
        self.tp = tp
        # the autopilot's own (lagged, biased) wind estimate: TelemetrySynth with every stream off
        quiet = dataclasses.replace(tp, position_rate_hz=0.0, attitude_rate_hz=0.0, vfr_hud_rate_hz=0.0,
                                    battery_rate_hz=0.0, wind_rate_hz=0.0, wind_cov_rate_hz=0.0)
        self._synth = tlm.TelemetrySynth(quiet, r_tlm, cells=cfg.battery.cells)
        self.origin = tlm.GeoOrigin.from_params(tp)
        self.state: VehicleState = self.vehicle.state
        self._synth.step(self.state)
        self._noise = {
            "pos": tlm.RowNoise(r_noise, tlm.position_sigmas(tp)),
            "att": tlm.RowNoise(r_noise, tlm.attitude_sigmas(tp)),
            "vfr": tlm.RowNoise(r_noise, tuple(tlm.vfr_hud_sigmas(tp)) + (tp.wind_estimate_noise_m_s,) * 2),
            "bat": tlm.RowNoise(r_noise, tlm.battery_sigmas(tp)),
            "wind": tlm.RowNoise(r_noise, (tp.wind_estimate_noise_m_s,) * 2),
            "gps": tlm.RowNoise(r_noise, (tp.position_noise_m, tp.position_noise_m, tp.alt_noise_m)),
        }
        self._first_sample = True

        # codec: one MAVLink object to pack, one parser for datagrams, one per stream link; shared signing
        self._mav = mavlink.MAVLink(None, srcSystem=self.sysid, srcComponent=self.compid)
        self._udp_parser = self._new_parser()
        self._stream_parsers: dict[Any, mavlink.MAVLink] = {}
        self.signing_required = False
        if signing_key is not None:
            self.setup_signing(signing_key, sign_outgoing=True,
                               allow_unsigned_callback=self._allow_unsigned if require_signing else _allow_any)

        # bookkeeping
        self.rejected: collections.Counter = collections.Counter()
        self.rejected_total = 0
        self.denied: collections.Counter = collections.Counter()
        self.events: collections.Counter = collections.Counter()
        self.accepted: collections.Counter = collections.Counter()      # by message name
        self.commands_received: collections.Counter = collections.Counter()   # COMMAND_* by command name
        self.command_log: collections.deque = collections.deque(maxlen=1000)  # (t_sim, src, name, result)
        self.last_accepted = 0          # valid messages in the last receive() call
        self.statustexts: collections.deque = collections.deque(maxlen=200)
        self._out: list[bytes] = []
        self._wall = 0.0
        self._wall0: float | None = None
        self._last_hb_wall = -math.inf
        self._last_cmd: dict[tuple[int, int], _LastCommand] = {}
        self._status_id = 0

        # autopilot state
        self.mode = STABILIZE
        self.home_ne = (0.0, 0.0)
        self.home_alt_msl = self.origin.alt_msl_m
        self._home_locked = False
        self._guided_cmd: Command | None = None
        self._takeoff_alt: float | None = None
        self._hold_cmd: Command | None = None
        self._land_cmd: Command | None = None
        self._rtl: dict | None = None
        self._speed: float | None = None      # DO_CHANGE_SPEED / reposition override (m/s)
        self._armed_idle_t: float | None = None
        self._crash_reported = False
        self.mission: list[MissionItem] = []
        self.mission_current = 0
        self.mission_state = M.MISSION_STATE_NO_MISSION
        self._last_step_cmd: Command = _GROUND
        self._reset_item()
        self._upload: _Upload | None = None
        self._params = self._make_params()
        self._streams = self._make_streams()
        self._builders = self._make_builders()
        self._pending: collections.deque = collections.deque()   # (available_t, msg) of delayed telemetry
        self._handlers = {
            M.MAVLINK_MSG_ID_HEARTBEAT: self._on_heartbeat,
            M.MAVLINK_MSG_ID_COMMAND_LONG: self._on_command_long,
            M.MAVLINK_MSG_ID_COMMAND_INT: self._on_command_int,
            M.MAVLINK_MSG_ID_SET_MODE: self._on_set_mode,
            M.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT: self._on_setpoint_global,
            M.MAVLINK_MSG_ID_MISSION_COUNT: self._on_mission_count,
            M.MAVLINK_MSG_ID_MISSION_ITEM_INT: self._on_mission_item,
            M.MAVLINK_MSG_ID_MISSION_ITEM: self._on_mission_item,
            M.MAVLINK_MSG_ID_MISSION_REQUEST_LIST: self._on_mission_request_list,
            M.MAVLINK_MSG_ID_MISSION_REQUEST_INT: self._on_mission_request,
            M.MAVLINK_MSG_ID_MISSION_REQUEST: self._on_mission_request,
            M.MAVLINK_MSG_ID_MISSION_CLEAR_ALL: self._on_mission_clear_all,
            M.MAVLINK_MSG_ID_MISSION_SET_CURRENT: self._on_mission_set_current,
            M.MAVLINK_MSG_ID_MISSION_ACK: self._on_mission_ack,
            M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: self._on_param_request_list,
            M.MAVLINK_MSG_ID_PARAM_REQUEST_READ: self._on_param_request_read,
            M.MAVLINK_MSG_ID_PARAM_SET: self._on_param_set,
            M.MAVLINK_MSG_ID_TIMESYNC: self._on_timesync,
        }
        self._commands = {
            M.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm_disarm,
            M.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            M.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            M.MAV_CMD_DO_REPOSITION: self._cmd_reposition,
            M.MAV_CMD_NAV_RETURN_TO_LAUNCH: self._cmd_rtl,
            M.MAV_CMD_NAV_LAND: self._cmd_land,
            M.MAV_CMD_DO_SET_HOME: self._cmd_set_home,
            M.MAV_CMD_MISSION_START: self._cmd_mission_start,
            M.MAV_CMD_DO_SET_MISSION_CURRENT: self._cmd_set_mission_current,
            M.MAV_CMD_DO_CHANGE_SPEED: self._cmd_change_speed,
            M.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_message_interval,
            M.MAV_CMD_GET_MESSAGE_INTERVAL: self._cmd_get_message_interval,
            M.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_request_capabilities,
        }

    # ================================================================ public API
    @property
    def sim_time(self) -> float:
        return self.state.t_s

    @property
    def signing_enabled(self) -> bool:
        return self._mav.signing.secret_key is not None

    @property
    def mode_name(self) -> str:
        return MODE_NAMES.get(self.mode, str(self.mode))

    @property
    def landed_state(self) -> int:
        s = self.state
        if s.crashed or not s.airborne:
            return M.MAV_LANDED_STATE_ON_GROUND
        cmd = self._current_cmd_hint()
        if cmd is not None and cmd.land:
            return M.MAV_LANDED_STATE_LANDING
        if self._takeoff_alt is not None:
            return M.MAV_LANDED_STATE_TAKEOFF
        return M.MAV_LANDED_STATE_IN_AIR

    def setup_signing(self, secret_key: bytes, sign_outgoing: bool = True,
                      allow_unsigned_callback: Callable[[Any, int], bool] | None = None,
                      initial_timestamp: int | None = None, link_id: int = 0) -> None:
        """MAVLink 2 signing, as pymavlink's ``mavutil.setup_signing`` (see the module docstring)."""
        if not isinstance(secret_key, (bytes, bytearray)) or len(secret_key) != 32:
            raise ValueError("the MAVLink 2 signing key must be 32 bytes")
        sg = self._mav.signing
        sg.secret_key = bytes(secret_key)
        sg.sign_outgoing = bool(sign_outgoing)
        sg.allow_unsigned_callback = allow_unsigned_callback
        sg.link_id = int(link_id) & 0xFF
        if initial_timestamp is None:
            initial_timestamp = self._signing_now()
        sg.timestamp = max(int(initial_timestamp), 1)
        self.signing_required = allow_unsigned_callback is not None and allow_unsigned_callback == self._allow_unsigned

    def receive(self, data: bytes, wall_t: float, *, link: Any = None) -> list[bytes]:
        """Handle one UDP datagram (``link=None``) or a chunk of the stream ``link``; return frames to send."""
        self._wall = float(wall_t)
        self._check_upload_timeout()
        parser = self._udp_parser if link is None else self._stream_parser(link)
        self.last_accepted = 0
        try:
            msgs = parser.parse_buffer(bytes(data)) or ()
        except Exception:                                  # noqa: BLE001 - nothing from the wire may crash us
            log.debug("parser exception", exc_info=True)
            self._reject("parser_exception")
            _reset_parser(parser)
            msgs = ()
        for m in msgs:
            self._dispatch(m)
        if link is None and parser.buf_len() > 0:
            self._reject("truncated")
            _reset_parser(parser)
        return self._drain()

    def drop_link(self, link: Any) -> None:
        """Forget the stream parser of a closed link."""
        self._stream_parsers.pop(link, None)

    def update(self, wall_t: float) -> list[bytes]:
        """Advance the simulation to the simulated time of ``wall_t``; return the frames that fell due."""
        self._wall = float(wall_t)
        if self._wall0 is None:
            self._wall0 = self._wall - self.state.t_s / self.speedup
        target = (self._wall - self._wall0) * self.speedup
        n = int((target - self.state.t_s) / self.dt + 1e-9)
        if n > self.max_steps_per_update:
            self.events["overrun_steps"] += n - self.max_steps_per_update
            n = self.max_steps_per_update
            self._wall0 = self._wall - (self.state.t_s + n * self.dt) / self.speedup   # fall behind, not burst
        for _ in range(max(n, 0)):
            self._step()
        self._check_upload_timeout()
        if self._wall - self._last_hb_wall >= 1.0:
            self._send_heartbeat()
        return self._drain()

    def advance_sim(self, seconds: float, wall_t: float | None = None) -> list[bytes]:
        """Step the physics by ``seconds`` of simulated time now (tests); the wall clock is not consulted."""
        if wall_t is not None:
            self._wall = float(wall_t)
        n = int(round(seconds / self.dt))
        for _ in range(n):
            self._step()
        if self._wall0 is not None:
            self._wall0 = self._wall - self.state.t_s / self.speedup
        return self._drain()

    def param(self, name: str) -> float:
        return self._params[name].value

    def snapshot(self) -> dict:
        """Everything a command can change (to show that rejected frames change nothing)."""
        return {
            "mode": self.mode, "armed": self.state.armed, "airborne": self.state.airborne,
            "crashed": self.state.crashed, "home": (self.home_ne, self.home_alt_msl, self._home_locked),
            "guided": self._guided_cmd, "takeoff": self._takeoff_alt, "hold": self._hold_cmd, "land": self._land_cmd,
            "rtl": None if self._rtl is None else dict(self._rtl), "speed": self._speed,
            "mission": tuple(i.key() for i in self.mission), "mission_current": self.mission_current,
            "mission_state": self.mission_state, "upload": None if self._upload is None else (
                self._upload.partner, self._upload.count, self._upload.next_seq, len(self._upload.items)),
            "params": {k: p.value for k, p in self._params.items()},
            "streams": {k: s.interval for k, s in self._streams.items()},
        }

    def rejection_report(self) -> str:
        parts = [f"{k}={v}" for k, v in sorted(self.rejected.items()) if v]
        return f"rejected {self.rejected_total}" + (": " + " ".join(parts) if parts else "")

    # ================================================================ receive path
    def _new_parser(self) -> mavlink.MAVLink:
        p = mavlink.MAVLink(None, srcSystem=self.sysid, srcComponent=self.compid)
        p.robust_parsing = True
        p.signing = self._mav.signing
        p.check_signature = types.MethodType(_check_signature, p)
        return p

    def _stream_parser(self, link: Any) -> mavlink.MAVLink:
        p = self._stream_parsers.get(link)
        if p is None:
            p = self._stream_parsers[link] = self._new_parser()
        return p

    def _allow_unsigned(self, _mav, msg_id: int) -> bool:
        return msg_id in UNSIGNED_OK_MSGIDS

    def _reject(self, reason: str, n: int = 1) -> None:
        self.rejected[reason] += n
        self.rejected_total += n

    def _classify_bad(self, m) -> str:
        reason = str(getattr(m, "reason", ""))
        if reason.startswith("Bad prefix"):
            return "bad_prefix"
        if "CRC" in reason:
            return "bad_crc"
        if reason.startswith("Invalid signature"):
            data = bytes(getattr(m, "data", b"") or b"")
            signed = len(data) > 2 and data[0] == mavlink.PROTOCOL_MARKER_V2 and (data[2] & mavlink.MAVLINK_IFLAG_SIGNED)
            return "bad_signature" if signed else "unsigned"
        if "message length" in reason:
            return "bad_length"
        if "incompat_flags" in reason:
            return "bad_flags"
        return "malformed"

    def _dispatch(self, m) -> None:
        if isinstance(m, mavlink.MAVLink_bad_data):
            self._reject(self._classify_bad(m))
            return
        if isinstance(m, mavlink.MAVLink_unknown):
            self._reject("unknown_msgid")
            return
        try:
            src_sys, src_comp = m.get_srcSystem(), m.get_srcComponent()
            if src_sys == self.sysid and src_comp == self.compid:
                self._reject("own_echo")
                return
            ts = getattr(m, "target_system", None)
            if ts is not None and ts != 0 and ts != self.sysid:
                self._reject("wrong_target")
                return
            tc = getattr(m, "target_component", None)
            if tc is not None and tc != 0 and tc != self.compid:
                self._reject("wrong_component")
                return
            self.last_accepted += 1
            self.accepted[m.get_type()] += 1
            h = self._handlers.get(m.get_msgId())
            if h is None:
                self.events["ignored"] += 1
                return
            h(m)
        except Exception:                                  # noqa: BLE001 - a handler bug must not kill the link
            log.exception("handler failed on %s", m)
            self._reject("handler_exception")

    # ================================================================ output
    def _signing_now(self) -> int:
        if self._unix_clock is None:
            return 1
        return int(max(self._unix_clock() - SIGNING_EPOCH_UNIX_S, 0.0) * 100_000)

    def _send(self, msg) -> None:
        sg = self._mav.signing
        if sg.sign_outgoing and self._unix_clock is not None:
            now = self._signing_now()
            if now > sg.timestamp:
                sg.timestamp = now
        try:
            buf = msg.pack(self._mav)
        except (struct.error, ValueError, TypeError, OverflowError):
            log.debug("cannot pack %s", msg, exc_info=True)
            self.events["pack_error"] += 1
            return
        self._mav.seq = (self._mav.seq + 1) & 0xFF
        self._out.append(buf)

    def _drain(self) -> list[bytes]:
        out, self._out = self._out, []
        return out

    def _statustext(self, severity: int, text: str) -> None:
        self.statustexts.append((self.state.t_s, severity, text))
        data = text.encode("ascii", "replace")
        chunks = [data[i:i + 50] for i in range(0, len(data), 50)] or [b""]
        if len(chunks) == 1:
            self._send(self._mav.statustext_encode(severity, chunks[0]))
            return
        self._status_id = (self._status_id % 65535) + 1
        for k, c in enumerate(chunks):
            self._send(self._mav.statustext_encode(severity, c, self._status_id, k))
        if len(chunks[-1]) == 50:
            self._send(self._mav.statustext_encode(severity, b"", self._status_id, len(chunks)))

    def _ack(self, m, command: int, result: int) -> None:
        self._send(self._mav.command_ack_encode(command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()))

    # ================================================================ streams
    def _make_streams(self) -> dict[int, _Stream]:
        tp = self.tp

        def per(hz: float) -> float | None:
            return 1.0 / hz if hz > 0 else None

        d = {
            M.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
            M.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
            M.MAVLINK_MSG_ID_GPS_RAW_INT: 0.5,
            M.MAVLINK_MSG_ID_ATTITUDE: per(tp.attitude_rate_hz),
            M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: per(tp.position_rate_hz),
            M.MAVLINK_MSG_ID_VFR_HUD: per(tp.vfr_hud_rate_hz),
            M.MAVLINK_MSG_ID_BATTERY_STATUS: per(tp.battery_rate_hz),
            M.MAVLINK_MSG_ID_WIND: per(tp.wind_rate_hz),
            M.MAVLINK_MSG_ID_WIND_COV: per(tp.wind_cov_rate_hz),
            M.MAVLINK_MSG_ID_HOME_POSITION: 5.0,
            M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
            M.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
        }
        return {k: _Stream(v, v, 0.0) for k, v in d.items()}

    def _make_builders(self) -> dict[int, Callable[[float], None]]:
        return {
            M.MAVLINK_MSG_ID_HEARTBEAT: lambda t: self._send_heartbeat(),
            M.MAVLINK_MSG_ID_SYS_STATUS: lambda t: self._send(self._sys_status()),
            M.MAVLINK_MSG_ID_GPS_RAW_INT: lambda t: self._send(self._gps_raw_int(t)),
            M.MAVLINK_MSG_ID_ATTITUDE: self._build_attitude,
            M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._build_position,
            M.MAVLINK_MSG_ID_VFR_HUD: self._build_vfr_hud,
            M.MAVLINK_MSG_ID_BATTERY_STATUS: self._build_battery,
            M.MAVLINK_MSG_ID_WIND: self._build_wind,
            M.MAVLINK_MSG_ID_WIND_COV: self._build_wind_cov,
            M.MAVLINK_MSG_ID_HOME_POSITION: lambda t: self._send(self._home_position()),
            M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: lambda t: self._send(
                self._mav.extended_sys_state_encode(M.MAV_VTOL_STATE_UNDEFINED, self.landed_state)),
            M.MAVLINK_MSG_ID_MISSION_CURRENT: lambda t: self._send_mission_current(),
        }

    # delayed telemetry records from sim_bridge.vehicle.telemetry (queued until t + the stream's delay)
    def _queue(self, rec) -> None:
        self._pending.append((rec.available_t_s, rec))

    def _build_attitude(self, t: float) -> None:
        self._queue(tlm.make_attitude(self.state, t, self.tp.attitude_delay_s, self._noise["att"].row()))

    def _build_position(self, t: float) -> None:
        self._queue(tlm.make_global_position_int(self.state, t, self.tp.position_delay_s, self._noise["pos"].row(),
                                                 self.origin))

    def _wind_est(self, z=(0.0, 0.0)) -> tuple[float, float]:
        return self._synth.wind_estimate_ne_m_s(z)

    def _build_vfr_hud(self, t: float) -> None:
        z = self._noise["vfr"].row()
        self._queue(tlm.make_vfr_hud(self.state, t, self.tp.vfr_hud_delay_s, z, self.origin, self._wind_est(z[4:6])))

    def _build_battery(self, t: float) -> None:
        self._queue(tlm.make_battery_status(self.state, t, self.tp.battery_delay_s, self._noise["bat"].row(),
                                            self.cfg.battery.cells))

    def _build_wind(self, t: float) -> None:
        self._queue(tlm.make_wind(t, self.tp.wind_delay_s, self._wind_est(self._noise["wind"].row()),
                                  self.tp.ardupilot_signed_direction))

    def _build_wind_cov(self, t: float) -> None:
        self._queue(tlm.make_wind_cov(t, self.tp.wind_cov_delay_s, self._wind_est(self._noise["wind"].row()),
                                      self.origin.alt_msl_m + self.state.alt_m, self.tp.wind_cov_sigma_m_s))

    def _encode_record(self, rec) -> None:
        enc = getattr(self._mav, rec.NAME.lower() + "_encode")
        self._send(enc(**rec.mavlink_fields()))

    def _run_streams(self) -> None:
        t = self.state.t_s
        tol = t + 1e-9
        for mid, st in self._streams.items():
            if st.interval is None or st.next_due > tol:
                continue
            self._builders[mid](t)
            st.next_due += st.interval
            if st.next_due <= tol:                 # fell behind (interval < dt): resynchronise
                st.next_due = t + st.interval
        pend = self._pending
        if pend:
            keep = collections.deque()
            while pend:
                avail, rec = pend.popleft()
                if avail <= tol:
                    self._encode_record(rec)
                else:
                    keep.append((avail, rec))
            self._pending = keep

    def _build_now(self, mid: int) -> bool:
        """Send one message ``mid`` now (REQUEST_MESSAGE); False if we cannot produce it."""
        t = self.state.t_s
        if mid == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            self._send(self._autopilot_version())
        elif mid == MSG_STATUSTEXT:
            self._send_counters()
        elif mid in (M.MAVLINK_MSG_ID_ATTITUDE, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, M.MAVLINK_MSG_ID_VFR_HUD,
                     M.MAVLINK_MSG_ID_BATTERY_STATUS, M.MAVLINK_MSG_ID_WIND, M.MAVLINK_MSG_ID_WIND_COV):
            n = len(self._pending)
            self._builders[mid](t)
            if len(self._pending) > n:              # a request gets the current value without the delay
                _, rec = self._pending.pop()
                self._encode_record(rec)
        elif mid in self._builders:
            self._builders[mid](t)
        else:
            return False
        return True

    # message builders
    def _base_mode(self) -> int:
        b = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED | M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if self.mode in _GUIDED_FLAG_MODES:
            b |= M.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.state.armed:
            b |= M.MAV_MODE_FLAG_SAFETY_ARMED
        return b

    def _system_status(self) -> int:
        s = self.state
        if s.crashed:
            return M.MAV_STATE_EMERGENCY
        if s.armed and s.soc_est < 0.15:
            return M.MAV_STATE_CRITICAL
        return M.MAV_STATE_ACTIVE if s.armed else M.MAV_STATE_STANDBY

    def _send_heartbeat(self) -> None:
        self._last_hb_wall = self._wall
        self._send(self._mav.heartbeat_encode(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_ARDUPILOTMEGA, self._base_mode(),
                                              self.mode, self._system_status(), 3))

    def _sys_status(self):
        s = self.state
        r = self.rejected
        health = _SENSORS if not s.crashed else _SENSORS & ~M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
        if not s.crashed and s.soc_est >= 0.05:
            health |= M.MAV_SYS_STATUS_PREARM_CHECK
        present = _SENSORS | M.MAV_SYS_STATUS_PREARM_CHECK

        def c16(keys) -> int:
            return min(sum(r[k] for k in keys), 65535)

        return self._mav.sys_status_encode(
            present, present, health, 0, min(max(int(round(s.voltage_v * 1000)), 0), 65534),
            _clamp_i16(s.current_a * 100.0), max(min(int(round(s.soc_est * 100)), 100), 0), 0,
            min(self.rejected_total, 65535), c16(_SIGNING_REASONS), c16(_ADDRESS_REASONS), c16(_FRAMING_REASONS),
            c16(("nan_field", "invalid_param", "unsupported_frame", "unsupported_setpoint", "mission_protocol",
                 "param_unknown", "param_readonly", "not_guided")))

    def _gps_raw_int(self, t: float):
        s = self.state
        z = self._noise["gps"].row()
        lat, lon = self.origin.ne_to_latlon(s.n_m + z[0], s.e_m + z[1])
        vel = math.hypot(s.vn_m_s, s.ve_m_s)
        cog = int(round(math.degrees(math.atan2(s.ve_m_s, s.vn_m_s)) * 100)) % 36000 if vel > 0.2 else 65535
        return self._mav.gps_raw_int_encode(int(t * 1e6), 3, int(round(lat * 1e7)), int(round(lon * 1e7)),
                                            int(round((self.origin.alt_msl_m + s.alt_m + z[2]) * 1000)), 80, 120,
                                            min(int(round(vel * 100)), 65534), cog, 14)

    def _home_position(self):
        lat, lon = self.origin.ne_to_latlon(*self.home_ne)
        return self._mav.home_position_encode(int(round(lat * 1e7)), int(round(lon * 1e7)),
                                              int(round(self.home_alt_msl * 1000)), self.home_ne[0], self.home_ne[1],
                                              -(self.home_alt_msl - self.origin.alt_msl_m), [1.0, 0.0, 0.0, 0.0],
                                              0.0, 0.0, 0.0, int(self.state.t_s * 1e6))

    def _autopilot_version(self):
        uid2 = list(hashlib.sha256(f"ewr-sim-{self.sysid}".encode()).digest()[:18])
        return self._mav.autopilot_version_encode(CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, list(b"ewrsim\0\0"),
                                                  [0] * 8, [0] * 8, 0x1209, 0x5741, self.sysid, uid2)

    def _send_mission_current(self) -> None:
        n = len(self.mission)
        seq = min(self.mission_current, max(n - 1, 0))
        self._send(self._mav.mission_current_encode(seq, n, self.mission_state, 1 if self.mode == AUTO else 2))

    def _send_counters(self) -> None:
        self._statustext(M.MAV_SEVERITY_INFO, "EWR " + self.rejection_report())

    # ================================================================ parameters
    def _make_params(self) -> dict[str, Param]:
        vp = self.vp
        T = M
        cap_mah = self.vehicle.battery.capacity_nominal_ah * 1000.0
        plist = [
            Param("SYSID_THISMAV", T.MAV_PARAM_TYPE_INT8, float(self.sysid), 1, 255, writable=False),
            Param("WPNAV_SPEED", T.MAV_PARAM_TYPE_REAL32, vp.airspeed_m_s * 100.0, 50.0, vp.max_airspeed_m_s * 100.0),
            Param("WPNAV_SPEED_UP", T.MAV_PARAM_TYPE_REAL32, vp.climb_rate_m_s * 100.0, 0, 5000, writable=False),
            Param("WPNAV_SPEED_DN", T.MAV_PARAM_TYPE_REAL32, vp.descent_rate_m_s * 100.0, 0, 5000, writable=False),
            Param("WPNAV_RADIUS", T.MAV_PARAM_TYPE_REAL32, vp.acceptance_radius_m * 100.0, 0, 100000, writable=False),
            Param("RTL_ALT", T.MAV_PARAM_TYPE_INT32, 1500.0, 0.0, 300000.0),
            Param("RTL_SPEED", T.MAV_PARAM_TYPE_INT16, 0.0, 0.0, vp.max_airspeed_m_s * 100.0),
            Param("LAND_SPEED", T.MAV_PARAM_TYPE_INT16, vp.land_speed_m_s * 100.0, 0, 5000, writable=False),
            Param("DISARM_DELAY", T.MAV_PARAM_TYPE_INT8, 0.0, 0.0, 127.0),
            Param("BATT_CAPACITY", T.MAV_PARAM_TYPE_INT32, float(round(cap_mah)), 0, 1e9, writable=False),
            Param("SIM_SPEEDUP", T.MAV_PARAM_TYPE_REAL32, float(self.speedup), 0, 1e7, writable=False),
        ]
        return {p.name: p for p in plist}

    def _send_param(self, p: Param, index: int) -> None:
        self._send(self._mav.param_value_encode(p.name.encode(), p.wire_value(), p.ptype, len(self._params), index))

    def _on_param_request_list(self, m) -> None:
        for i, p in enumerate(self._params.values()):
            self._send_param(p, i)

    def _on_param_request_read(self, m) -> None:
        names = list(self._params)
        idx = m.param_index
        if 0 <= idx < len(names):
            self._send_param(self._params[names[idx]], idx)
            return
        name = self._param_name(m.param_id)
        if idx == -1 and name in self._params:
            self._send_param(self._params[name], names.index(name))
        else:
            self._reject("param_unknown")

    @staticmethod
    def _param_name(pid) -> str:
        if isinstance(pid, (bytes, bytearray)):
            pid = pid.decode("ascii", "replace")
        return str(pid).split("\x00", 1)[0]

    def _on_param_set(self, m) -> None:
        name = self._param_name(m.param_id)
        p = self._params.get(name)
        if p is None:
            self._reject("param_unknown")
            return
        idx = list(self._params).index(name)
        v = float(m.param_value)
        if not math.isfinite(v):
            self._reject("nan_field")
            self._send_param(p, idx)
            return
        if not p.writable:
            self._reject("param_readonly")
            self._send_param(p, idx)
            return
        if p.ptype != M.MAV_PARAM_TYPE_REAL32:
            v = float(round(v))
        if not (p.lo <= v <= p.hi):
            self._reject("invalid_param")
            self._send_param(p, idx)
            return
        p.value = v
        if name == "WPNAV_SPEED":
            self._refresh_speed()
        self._send_param(p, idx)

    # ================================================================ heartbeat / timesync / set_mode
    def _on_heartbeat(self, m) -> None:
        self.events["peer_heartbeat"] += 1

    def _on_timesync(self, m) -> None:
        if m.tc1 == 0:
            self._send(self._mav.timesync_encode(int(self.state.t_s * 1e9), m.ts1))

    def _on_set_mode(self, m) -> None:
        if not (m.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
            self._reject("invalid_param")
            self._ack(m, M.MAVLINK_MSG_ID_SET_MODE, M.MAV_RESULT_DENIED)
            return
        self._ack(m, M.MAVLINK_MSG_ID_SET_MODE, self._request_mode(int(m.custom_mode)))

    # ================================================================ commands
    def _on_command_long(self, m) -> None:
        p = (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7)
        self._command(m, m.command, p, None, m.confirmation > 0)

    def _on_command_int(self, m) -> None:
        p = (m.param1, m.param2, m.param3, m.param4, m.x, m.y, m.z)
        self._command(m, m.command, p, m.frame, True)

    def _command(self, m, command: int, p: tuple, frame: int | None, may_be_retry: bool) -> None:
        src = (m.get_srcSystem(), m.get_srcComponent())
        key = struct.pack("<Hi7d", command, -1 if frame is None else frame, *[float(x) for x in p])
        cacheable = command not in _QUERY_COMMANDS
        last = self._last_cmd.get(src) if cacheable else None
        if (may_be_retry and last is not None and last.key == key
                and self._wall - last.wall_t <= self.retry_window_s):
            self.events["command_retry"] += 1
            self._ack(m, command, last.result)
            return
        self.commands_received[MAV_CMD_NAME.get(command, str(command))] += 1
        h = self._commands.get(command)
        extra: list = []
        if h is None:
            result = M.MAV_RESULT_UNSUPPORTED
            self.events[f"unsupported_command_{command}"] += 1
        else:
            result = h(p, frame, extra)
        if result != M.MAV_RESULT_ACCEPTED and h is not None:
            self.denied[MAV_CMD_NAME.get(command, str(command))] += 1
        self.command_log.append((round(self.state.t_s, 3), src, MAV_CMD_NAME.get(command, str(command)), result))
        if cacheable and result == M.MAV_RESULT_ACCEPTED:    # rejected frames leave no trace, not even here
            self._last_cmd[src] = _LastCommand(command, key, result, self._wall)
        self._ack(m, command, result)
        for f in extra:                              # messages that follow the ACK (REQUEST_MESSAGE)
            f()

    def _nan(self) -> int:
        self._reject("nan_field")
        return M.MAV_RESULT_DENIED

    def _invalid(self) -> int:
        self._reject("invalid_param")
        return M.MAV_RESULT_DENIED

    def _cmd_arm_disarm(self, p, frame, extra) -> int:
        p1, p2 = p[0], p[1]
        if not math.isfinite(p1):
            return self._nan()
        force = math.isfinite(p2) and abs(p2 - FORCE_MAGIC) < 0.5
        s = self.state
        if p1 == 1.0:
            if s.crashed:
                self._statustext(M.MAV_SEVERITY_CRITICAL, "Arm: vehicle crashed")
                return M.MAV_RESULT_FAILED
            if s.armed:
                return M.MAV_RESULT_ACCEPTED
            if not force:
                if self.mode in (RTL, LAND):
                    self._statustext(M.MAV_SEVERITY_CRITICAL, f"Arm: Mode not armable ({self.mode_name})")
                    return M.MAV_RESULT_FAILED
                if s.soc_est < 0.05:
                    self._statustext(M.MAV_SEVERITY_CRITICAL, "PreArm: Battery below minimum arming capacity")
                    return M.MAV_RESULT_FAILED
            if not self.vehicle.arm():
                return M.MAV_RESULT_FAILED
            if not self._home_locked:
                self.home_ne = (s.n_m, s.e_m)
            self._armed_idle_t = s.t_s
            self._set_armed_view(True)
            return M.MAV_RESULT_ACCEPTED
        if p1 == 0.0:
            if not s.armed:
                return M.MAV_RESULT_ACCEPTED
            if s.airborne:
                self._statustext(M.MAV_SEVERITY_CRITICAL, "Disarm: vehicle is flying" + (" (force refused)" if force else ""))
                return M.MAV_RESULT_FAILED
            if not self.vehicle.disarm():
                return M.MAV_RESULT_FAILED
            self._set_armed_view(False)
            return M.MAV_RESULT_ACCEPTED
        return self._invalid()

    def _set_armed_view(self, armed: bool) -> None:
        """Our snapshot of the truth after arm() / disarm() (the truth's own state updates at its next step)."""
        self.state = self.state._replace(armed=armed)
        if not armed:
            self._takeoff_alt = None
            self._guided_cmd = None if not self.state.airborne else self._guided_cmd
        self._send_heartbeat()

    def _cmd_takeoff(self, p, frame, extra) -> int:
        alt = p[6]
        if not math.isfinite(alt):
            return self._nan()
        if not (0.0 < alt <= 1000.0):
            return self._invalid()
        s = self.state
        if s.crashed or self.mode != GUIDED:
            return M.MAV_RESULT_DENIED
        if not s.armed:
            self._statustext(M.MAV_SEVERITY_WARNING, "Takeoff: arm first")
            return M.MAV_RESULT_FAILED
        if s.airborne:
            return M.MAV_RESULT_FAILED
        self._guided_cmd = Command(target_ne_m=(s.n_m, s.e_m), target_alt_m=float(alt))
        self._takeoff_alt = float(alt)
        return M.MAV_RESULT_ACCEPTED

    def _cmd_set_mode(self, p, frame, extra) -> int:
        if not _finite(p[0], p[1]):
            return self._nan()
        if not (int(p[0]) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED) or p[1] != int(p[1]) or not 0 <= p[1] < 256:
            return self._invalid()
        return self._request_mode(int(p[1]))

    def _request_mode(self, mode: int) -> int:
        if mode not in MODE_NAMES:
            if mode in ARDUCOPTER_OTHER_MODES:
                return M.MAV_RESULT_UNSUPPORTED
            return self._invalid()
        if self.state.crashed:
            return M.MAV_RESULT_DENIED
        if mode == AUTO and not self.mission:
            self._statustext(M.MAV_SEVERITY_WARNING, "Mode change to AUTO failed: no mission")
            return M.MAV_RESULT_FAILED
        if mode != self.mode:              # as ArduPilot: the mode it is already in is not re-entered
            self._enter_mode(mode)
        return M.MAV_RESULT_ACCEPTED

    def _target_from(self, p, frame, *, int_frame: bool, default_frame: int) -> tuple[float, float, float] | int:
        """(n, e, alt_rel) of a positional command, or a MAV_RESULT on error. alt 0 = keep the altitude."""
        s = self.state
        if int_frame:
            x, y, z = p[4], p[5], p[6]
            if not math.isfinite(z):
                return self._nan()
            if x == INT32_MAX or y == INT32_MAX:
                n, e = s.n_m, s.e_m
                if not (x == INT32_MAX and y == INT32_MAX):
                    return self._invalid()
            else:
                lat, lon = x * 1e-7, y * 1e-7
                if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
                    return self._invalid()
                n, e = self.origin.latlon_to_ne(lat, lon)
        else:
            lat, lon, z = p[4], p[5], p[6]
            if not _finite(lat, lon, z):
                return self._nan()
            if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
                return self._invalid()
            n, e = self.origin.latlon_to_ne(lat, lon)
        fr = default_frame if frame is None else frame
        if fr in _AMSL_FRAMES:
            alt = z - self.origin.alt_msl_m
        elif fr in _REL_FRAMES:
            alt = z
        else:
            self._reject("unsupported_frame")
            return M.MAV_RESULT_DENIED
        if alt == 0.0 and fr in _REL_FRAMES:
            alt = s.alt_m
        if not (0.0 <= alt <= 1000.0) or math.hypot(n, e) > self.max_range_m:
            return self._invalid()
        return (float(n), float(e), float(alt))

    def _speed_from(self, v: float) -> None:
        if math.isfinite(v) and v > 0.0:
            self._speed = min(max(float(v), 0.5), self.vp.max_airspeed_m_s)

    def _cmd_reposition(self, p, frame, extra) -> int:
        tgt = self._target_from(p, frame, int_frame=frame is not None, default_frame=M.MAV_FRAME_GLOBAL)
        if isinstance(tgt, int):
            return tgt
        flags = p[1] if math.isfinite(p[1]) else 0.0
        s = self.state
        if s.crashed:
            return M.MAV_RESULT_DENIED
        if not s.airborne:
            self._statustext(M.MAV_SEVERITY_WARNING, "Reposition: not flying")
            return M.MAV_RESULT_FAILED
        if self.mode != GUIDED:
            if not (int(flags) & M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE):
                return M.MAV_RESULT_DENIED
            self._enter_mode(GUIDED)
        self._speed_from(p[0])
        n, e, alt = tgt
        self._takeoff_alt = None
        self._guided_cmd = Command(target_ne_m=(n, e), target_alt_m=alt, airspeed_m_s=self._cruise_speed())
        return M.MAV_RESULT_ACCEPTED

    def _cmd_rtl(self, p, frame, extra) -> int:
        return self._request_mode(RTL)

    def _cmd_land(self, p, frame, extra) -> int:
        return self._request_mode(LAND)

    def _cmd_set_home(self, p, frame, extra) -> int:
        if not math.isfinite(p[0]):
            return self._nan()
        s = self.state
        if p[0] == 1.0:
            self.home_ne = (s.n_m, s.e_m)
            self.home_alt_msl = self.origin.alt_msl_m
        elif p[0] == 0.0:
            tgt = self._target_from(p, frame, int_frame=frame is not None, default_frame=M.MAV_FRAME_GLOBAL)
            if isinstance(tgt, int):
                return tgt
            if frame is not None and frame not in _AMSL_FRAMES:
                alt_msl = self.origin.alt_msl_m + tgt[2]
            else:
                alt_msl = p[6]
            self.home_ne = (tgt[0], tgt[1])
            self.home_alt_msl = float(alt_msl)
        else:
            return self._invalid()
        self._home_locked = True
        extra.append(lambda: self._send(self._home_position()))
        return M.MAV_RESULT_ACCEPTED

    def _cmd_mission_start(self, p, frame, extra) -> int:
        first = p[0] if math.isfinite(p[0]) else 0.0
        if first != int(first) or first < 0:
            return self._invalid()
        if self.state.crashed:
            return M.MAV_RESULT_DENIED
        if not self.mission:
            return M.MAV_RESULT_FAILED
        if int(first) >= len(self.mission):
            return self._invalid()
        self.mission_current = int(first)
        self._reset_item()
        self.mission_state = M.MISSION_STATE_NOT_STARTED
        self._enter_mode(AUTO)
        return M.MAV_RESULT_ACCEPTED

    def _cmd_set_mission_current(self, p, frame, extra) -> int:
        if not math.isfinite(p[0]):
            return self._nan()
        seq = p[0]
        if seq != int(seq) or not (0 <= seq < max(len(self.mission), 1)):
            return self._invalid()
        self._set_current(int(seq))
        return M.MAV_RESULT_ACCEPTED

    def _cmd_change_speed(self, p, frame, extra) -> int:
        v = p[1]
        if not math.isfinite(v):
            return self._nan()
        if v in (-1.0, -2.0):
            self._speed = None
        elif v > 0:
            self._speed_from(v)
        else:
            return self._invalid()
        self._refresh_speed()
        return M.MAV_RESULT_ACCEPTED

    def _cmd_set_message_interval(self, p, frame, extra) -> int:
        mid, us = p[0], p[1]
        if not _finite(mid, us):
            return self._nan()
        if mid != int(mid):
            return self._invalid()
        st = self._streams.get(int(mid))
        if st is None:
            return M.MAV_RESULT_UNSUPPORTED
        if abs(us + 1.0) < 1e-3:
            if int(mid) == M.MAVLINK_MSG_ID_HEARTBEAT:
                return M.MAV_RESULT_DENIED
            st.interval = None
        elif us == 0:
            st.interval = st.default
        elif us > 0:
            st.interval = max(us * 1e-6, self.dt)
        else:
            return self._invalid()
        st.next_due = self.state.t_s
        return M.MAV_RESULT_ACCEPTED

    def _cmd_get_message_interval(self, p, frame, extra) -> int:
        mid = p[0]
        if not math.isfinite(mid):
            return self._nan()
        if mid != int(mid):
            return self._invalid()
        st = self._streams.get(int(mid))
        if st is None:
            us = 0
        else:
            us = -1 if st.interval is None else int(round(st.interval * 1e6))
        extra.append(lambda: self._send(self._mav.message_interval_encode(int(mid), us)))
        return M.MAV_RESULT_ACCEPTED

    def _cmd_request_message(self, p, frame, extra) -> int:
        mid = p[0]
        if not math.isfinite(mid):
            return self._nan()
        if mid != int(mid) or mid < 0:
            return self._invalid()
        mid = int(mid)
        if mid not in self._builders and mid not in (M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, MSG_STATUSTEXT):
            return M.MAV_RESULT_UNSUPPORTED
        extra.append(lambda: self._build_now(mid))
        return M.MAV_RESULT_ACCEPTED

    def _cmd_request_capabilities(self, p, frame, extra) -> int:
        extra.append(lambda: self._send(self._autopilot_version()))
        return M.MAV_RESULT_ACCEPTED

    # ================================================================ SET_POSITION_TARGET_GLOBAL_INT
    def _on_setpoint_global(self, m) -> None:
        mask = m.type_mask
        pos_ignore = mask & (M.POSITION_TARGET_TYPEMASK_X_IGNORE | M.POSITION_TARGET_TYPEMASK_Y_IGNORE
                             | M.POSITION_TARGET_TYPEMASK_Z_IGNORE)
        if pos_ignore == 7:
            self._reject("unsupported_setpoint")
            return
        fr = m.coordinate_frame
        if fr not in _GLOBAL_FRAMES:
            self._reject("unsupported_frame")
            return
        use_xy = not (mask & 3)
        use_z = not (mask & 4)
        if (mask & 3) not in (0, 3):
            self._reject("invalid_param")
            return
        if use_z and not math.isfinite(m.alt):
            self._reject("nan_field")
            return
        s = self.state
        if self.mode != GUIDED:
            self._reject("not_guided")
            return
        if s.crashed or not s.airborne:
            self.denied["SET_POSITION_TARGET_GLOBAL_INT"] += 1
            return
        cur = self._guided_cmd
        if use_xy:
            lat, lon = m.lat_int * 1e-7, m.lon_int * 1e-7
            if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
                self._reject("invalid_param")
                return
            n, e = self.origin.latlon_to_ne(lat, lon)
        elif cur is not None and cur.target_ne_m is not None:
            n, e = cur.target_ne_m
        else:
            n, e = s.n_m, s.e_m
        if use_z:
            alt = m.alt - self.origin.alt_msl_m if fr in _AMSL_FRAMES else m.alt
            if alt == 0.0 and fr in _REL_FRAMES:
                alt = s.alt_m
        elif cur is not None and cur.target_alt_m is not None:
            alt = cur.target_alt_m
        else:
            alt = s.alt_m
        if not (0.0 <= alt <= 1000.0) or math.hypot(n, e) > self.max_range_m:
            self._reject("invalid_param")
            return
        self._takeoff_alt = None
        new = Command(target_ne_m=(float(n), float(e)), target_alt_m=float(alt), airspeed_m_s=self._cruise_speed())
        if cur is None or new != cur:            # an unchanged setpoint stream keeps the same command object
            self._guided_cmd = new

    # ================================================================ mission protocol
    def _mission_ack(self, dst: tuple[int, int], result: int, mission_type: int = 0) -> None:
        self._send(self._mav.mission_ack_encode(dst[0], dst[1], result, mission_type))

    def _request_item(self, up: _Upload) -> None:
        self._send(self._mav.mission_request_int_encode(up.partner[0], up.partner[1], up.next_seq, up.mission_type))
        up.deadline = self._wall + self.mission_timeout_s

    def _on_mission_count(self, m) -> None:
        src = (m.get_srcSystem(), m.get_srcComponent())
        mtype = getattr(m, "mission_type", 0)
        up = self._upload
        if up is not None and up.partner != src:
            self._reject("mission_protocol")
            self._mission_ack(src, M.MAV_MISSION_DENIED, mtype)
            return
        if mtype != M.MAV_MISSION_TYPE_MISSION:
            if mtype in (M.MAV_MISSION_TYPE_FENCE, M.MAV_MISSION_TYPE_RALLY) and m.count == 0:
                self._mission_ack(src, M.MAV_MISSION_ACCEPTED, mtype)
            else:
                self.events["mission_type_unsupported"] += 1
                self._mission_ack(src, M.MAV_MISSION_UNSUPPORTED, mtype)
            return
        if m.count == 0:
            self._upload = None
            self._clear_mission()
            self._mission_ack(src, M.MAV_MISSION_ACCEPTED, mtype)
            return
        if m.count > self.max_mission_items:
            self._mission_ack(src, M.MAV_MISSION_NO_SPACE, mtype)
            return
        self._upload = _Upload(src, int(m.count), mtype, [], 0, 0.0, 0)
        self._request_item(self._upload)

    def _check_upload_timeout(self) -> None:
        up = self._upload
        if up is None or self._wall < up.deadline:
            return
        if up.retries >= self.mission_retries:
            self._upload = None
            self.events["mission_upload_timeout"] += 1
            self._mission_ack(up.partner, M.MAV_MISSION_OPERATION_CANCELLED, up.mission_type)
            self._statustext(M.MAV_SEVERITY_WARNING, "Mission upload timed out")
            return
        up.retries += 1
        self.events["mission_rerequest"] += 1
        self._request_item(up)

    def _item_from_msg(self, m) -> MissionItem:
        if m.get_msgId() == M.MAVLINK_MSG_ID_MISSION_ITEM_INT:
            x, y = int(m.x), int(m.y)
        else:                                    # float MISSION_ITEM: degrees in global frames
            if m.frame in _GLOBAL_FRAMES and m.command in _NAV_POSITIONAL:
                if not _finite(m.x, m.y):
                    raise _ItemError(M.MAV_MISSION_INVALID_PARAM5_X if not math.isfinite(m.x)
                                     else M.MAV_MISSION_INVALID_PARAM6_Y)
                if abs(m.x) > 90 or abs(m.y) > 180:
                    raise _ItemError(M.MAV_MISSION_INVALID_PARAM5_X if abs(m.x) > 90 else M.MAV_MISSION_INVALID_PARAM6_Y)
                x, y = int(round(m.x * 1e7)), int(round(m.y * 1e7))
            else:
                x = int(m.x) if math.isfinite(m.x) and abs(m.x) < 2e9 else 0
                y = int(m.y) if math.isfinite(m.y) and abs(m.y) < 2e9 else 0
        return MissionItem(int(m.seq), int(m.frame), int(m.command), int(m.current), int(m.autocontinue),
                           float(m.param1), float(m.param2), float(m.param3), float(m.param4), x, y, float(m.z),
                           int(getattr(m, "mission_type", 0)))

    def _validate_item(self, it: MissionItem) -> None:
        c = it.command
        if c in _NAV_SUPPORTED:
            if c == NAV_RTL:
                return
            if c == NAV_DELAY:
                if not math.isfinite(it.param1):
                    raise _ItemError(M.MAV_MISSION_INVALID_PARAM1, "nan_field")
                if it.param1 < 0:
                    raise _ItemError(M.MAV_MISSION_INVALID_PARAM1)
                return
            if it.frame not in _GLOBAL_FRAMES:
                raise _ItemError(M.MAV_MISSION_UNSUPPORTED_FRAME, "unsupported_frame")
            if not math.isfinite(it.z):
                raise _ItemError(M.MAV_MISSION_INVALID_PARAM7, "nan_field")
            here = it.x == 0 and it.y == 0 and c in _LATLON_ZERO_IS_HERE
            if not here:
                lat, lon = it.x * 1e-7, it.y * 1e-7
                if not -90.0 <= lat <= 90.0:
                    raise _ItemError(M.MAV_MISSION_INVALID_PARAM5_X)
                if not -180.0 <= lon <= 180.0:
                    raise _ItemError(M.MAV_MISSION_INVALID_PARAM6_Y)
                n, e = self.origin.latlon_to_ne(lat, lon)
                if math.hypot(n, e) > self.max_range_m:
                    raise _ItemError(M.MAV_MISSION_INVALID_PARAM5_X)
            alt = it.z - self.origin.alt_msl_m if it.frame in _AMSL_FRAMES else it.z
            if c != NAV_LAND and not (0.0 <= alt <= 1000.0):
                raise _ItemError(M.MAV_MISSION_INVALID_PARAM7)
            if c == NAV_TAKEOFF and alt <= 0.0:
                raise _ItemError(M.MAV_MISSION_INVALID_PARAM7)
            if c == NAV_LOITER_TIME and not (math.isfinite(it.param1) and it.param1 >= 0):
                raise _ItemError(M.MAV_MISSION_INVALID_PARAM1, "nan_field" if not math.isfinite(it.param1) else "invalid_param")
            if c == NAV_WAYPOINT and math.isfinite(it.param1) and it.param1 < 0:
                raise _ItemError(M.MAV_MISSION_INVALID_PARAM1)
            return
        if c == DO_CHANGE_SPEED:
            if not math.isfinite(it.param2):
                raise _ItemError(M.MAV_MISSION_INVALID_PARAM2, "nan_field")
            return
        if c < 100:                              # a navigation command we do not fly
            raise _ItemError(M.MAV_MISSION_UNSUPPORTED, "invalid_param")
        # other DO_* / CONDITION_* items: stored and skipped when run

    def _on_mission_item(self, m) -> None:
        src = (m.get_srcSystem(), m.get_srcComponent())
        up = self._upload
        if up is None or up.partner != src or getattr(m, "mission_type", 0) != up.mission_type:
            self._reject("mission_protocol")
            return
        if m.seq != up.next_seq:
            self._reject("mission_protocol")
            if m.seq > up.next_seq:
                self._request_item(up)
            return
        try:
            it = self._item_from_msg(m)
            self._validate_item(it)
        except _ItemError as err:
            self._reject(err.reason)
            self._upload = None
            self._mission_ack(src, err.result, up.mission_type)
            return
        up.items.append(it)
        up.next_seq += 1
        up.retries = 0
        if up.next_seq < up.count:
            self._request_item(up)
            return
        self._upload = None
        self._install_mission(up.items)
        self._mission_ack(src, M.MAV_MISSION_ACCEPTED, up.mission_type)

    def _install_mission(self, items: list[MissionItem]) -> None:
        self.mission = list(items)
        cur = next((i for i, it in enumerate(items) if it.current), 0)
        self.mission_current = cur
        self._reset_item()
        self.mission_state = M.MISSION_STATE_NOT_STARTED
        if self.mode == AUTO and self.state.airborne:
            self.mission_state = M.MISSION_STATE_ACTIVE
        self._send_mission_current()

    def _clear_mission(self) -> None:
        self.mission = []
        self.mission_current = 0
        self._reset_item()
        self.mission_state = M.MISSION_STATE_NO_MISSION
        if self.mode == AUTO:
            self._enter_mode(LOITER)
        self._send_mission_current()

    def _on_mission_request_list(self, m) -> None:
        src = (m.get_srcSystem(), m.get_srcComponent())
        mtype = getattr(m, "mission_type", 0)
        n = len(self.mission) if mtype == M.MAV_MISSION_TYPE_MISSION else 0
        self._send(self._mav.mission_count_encode(src[0], src[1], n, mtype))

    def _on_mission_request(self, m) -> None:
        src = (m.get_srcSystem(), m.get_srcComponent())
        mtype = getattr(m, "mission_type", 0)
        if mtype != M.MAV_MISSION_TYPE_MISSION or not 0 <= m.seq < len(self.mission):
            self._reject("mission_protocol")
            self._mission_ack(src, M.MAV_MISSION_INVALID_SEQUENCE, mtype)
            return
        it = self.mission[m.seq]
        cur = 1 if m.seq == self.mission_current else 0
        if m.get_msgId() == M.MAVLINK_MSG_ID_MISSION_REQUEST_INT:
            self._send(self._mav.mission_item_int_encode(src[0], src[1], it.seq, it.frame, it.command, cur,
                                                         it.autocontinue, it.param1, it.param2, it.param3, it.param4,
                                                         it.x, it.y, it.z, it.mission_type))
        else:
            if it.frame in _GLOBAL_FRAMES and it.command in _NAV_POSITIONAL:
                x, y = it.x * 1e-7, it.y * 1e-7
            else:
                x, y = float(it.x), float(it.y)
            self._send(self._mav.mission_item_encode(src[0], src[1], it.seq, it.frame, it.command, cur,
                                                     it.autocontinue, it.param1, it.param2, it.param3, it.param4,
                                                     x, y, it.z, it.mission_type))

    def _on_mission_clear_all(self, m) -> None:
        src = (m.get_srcSystem(), m.get_srcComponent())
        mtype = getattr(m, "mission_type", 0)
        if mtype in (M.MAV_MISSION_TYPE_MISSION, M.MAV_MISSION_TYPE_ALL):
            self._upload = None
            self._clear_mission()
        self._mission_ack(src, M.MAV_MISSION_ACCEPTED, mtype)

    def _on_mission_set_current(self, m) -> None:
        if not 0 <= m.seq < len(self.mission):
            self._reject("mission_protocol")
            self._statustext(M.MAV_SEVERITY_WARNING, f"Mission set current {m.seq} out of range")
            return
        self._set_current(int(m.seq))

    def _on_mission_ack(self, m) -> None:
        up = self._upload
        if up is not None and up.partner == (m.get_srcSystem(), m.get_srcComponent()):
            self._upload = None                 # the uploader cancelled
            self.events["mission_upload_cancelled"] += 1

    def _set_current(self, seq: int) -> None:
        self.mission_current = seq
        self._reset_item()
        if self.mission_state == M.MISSION_STATE_COMPLETE:
            self.mission_state = M.MISSION_STATE_ACTIVE if self.mode == AUTO else M.MISSION_STATE_PAUSED
        self._send_mission_current()

    # ================================================================ modes and guidance
    def _cruise_speed(self) -> float:
        return self._speed if self._speed is not None else self._params["WPNAV_SPEED"].value / 100.0

    def _refresh_speed(self) -> None:
        v = self._cruise_speed()
        g = self._guided_cmd
        if g is not None and g.target_ne_m is not None and not g.land:
            self._guided_cmd = dataclasses.replace(g, airspeed_m_s=v)
        if self._item_cmd is not None and self._item_cmd.target_ne_m is not None and not self._item_cmd.land:
            self._item_cmd = dataclasses.replace(self._item_cmd, airspeed_m_s=v)

    def _hold_here(self) -> Command:
        s = self.state
        return Command(target_ne_m=(s.n_m, s.e_m), target_alt_m=s.alt_m)

    def _enter_mode(self, mode: int) -> None:
        prev = self.mode
        s = self.state
        if prev == AUTO and mode != AUTO and self.mission_state == M.MISSION_STATE_ACTIVE:
            self.mission_state = M.MISSION_STATE_PAUSED
        self.mode = mode
        self._takeoff_alt = None if mode != GUIDED or prev != GUIDED else self._takeoff_alt
        if mode != GUIDED:
            self._guided_cmd = None
        if mode == GUIDED and prev != GUIDED:
            self._guided_cmd = self._hold_here() if s.airborne else None
        self._hold_cmd = self._hold_here() if s.airborne else None
        self._land_cmd = Command(target_ne_m=(s.n_m, s.e_m), land=True) if mode == LAND else None
        self._rtl = None
        if mode == RTL:
            self._rtl = self._rtl_start()
        if mode == AUTO:
            if self.mission_state == M.MISSION_STATE_COMPLETE or self.mission_current >= len(self.mission):
                self.mission_current = 0
            self._reset_item()
            if self.mission:
                self.mission_state = M.MISSION_STATE_ACTIVE
            self._send_mission_current()
        self._send_heartbeat()

    def _rtl_start(self) -> dict:
        s = self.state
        rtl_alt = max(self._params["RTL_ALT"].value / 100.0, s.alt_m)
        return {"phase": "climb" if s.airborne else "done", "alt": rtl_alt, "from": (s.n_m, s.e_m)}

    def _rtl_cmd(self, r: dict) -> Command:
        c = r.get("cmd")
        if c is not None:
            return c
        ph = r["phase"]
        if ph == "climb":
            c = Command(target_ne_m=r["from"], target_alt_m=r["alt"])
        elif ph == "return":
            sp = self._params["RTL_SPEED"].value / 100.0
            c = Command(target_ne_m=self.home_ne, target_alt_m=r["alt"], airspeed_m_s=sp if sp > 0 else self._cruise_speed())
        elif ph == "land":
            c = Command(target_ne_m=self.home_ne, land=True)
        else:
            c = self._hold_cmd or self._hold_here()
        r["cmd"] = c
        return c

    def _rtl_advance(self, r: dict, s: VehicleState) -> bool:
        """Advance the RTL phases on arrival; True when done (landed)."""
        ph = r["phase"]
        if ph == "climb" and s.arrived:
            r["phase"], r["cmd"] = "return", None
        elif ph == "return" and s.arrived:
            r["phase"], r["cmd"] = "land", None
        elif ph == "land" and not s.airborne:
            r["phase"], r["cmd"] = "done", None
            return True
        return r["phase"] == "done"

    def _current_cmd_hint(self) -> Command | None:
        return self._last_step_cmd

    def _guidance(self) -> Command:
        s = self.state
        if s.crashed:
            return _GROUND
        mode = self.mode
        if not s.airborne:
            if not s.armed:
                return _GROUND
            if mode == GUIDED and self._takeoff_alt is not None and self._guided_cmd is not None:
                return self._guided_cmd
            if mode == AUTO and self.mission_state == M.MISSION_STATE_ACTIVE:
                return self._mission_cmd()
            return _GROUND
        if mode == GUIDED:
            if self._guided_cmd is None:
                self._guided_cmd = self._hold_here()
            return self._guided_cmd
        if mode == AUTO:
            return self._mission_cmd()
        if mode == RTL:
            if self._rtl is None:
                self._rtl = self._rtl_start()
            return self._rtl_cmd(self._rtl)
        if mode == LAND:
            if self._land_cmd is None:
                self._land_cmd = Command(target_ne_m=(s.n_m, s.e_m), land=True)
            return self._land_cmd
        if self._hold_cmd is None:
            self._hold_cmd = self._hold_here()
        return self._hold_cmd

    # ---- mission execution
    def _reset_item(self) -> None:
        self._item_cmd = None
        self._item_kind = ""
        self._item_hold_s = 0.0
        self._item_arrived_t = None
        self._item_rtl: dict | None = None

    def _item_target(self, it: MissionItem) -> tuple[float, float, float]:
        s = self.state
        if it.x == 0 and it.y == 0 and it.command in _LATLON_ZERO_IS_HERE:
            n, e = s.n_m, s.e_m
        else:
            n, e = self.origin.latlon_to_ne(it.x * 1e-7, it.y * 1e-7)
        alt = it.z - self.origin.alt_msl_m if it.frame in _AMSL_FRAMES else it.z
        if alt == 0.0 and it.frame in _REL_FRAMES and it.command != NAV_TAKEOFF:
            alt = s.alt_m
        return float(n), float(e), float(alt)

    def _start_item(self, it: MissionItem) -> bool:
        """Prepare the command of item ``it``; False if it completes at once (DO items, reached takeoff)."""
        s = self.state
        c = it.command
        v = self._cruise_speed()
        self._item_kind = "nav"
        self._item_hold_s = 0.0
        if c == DO_CHANGE_SPEED:
            if it.param2 > 0:
                self._speed_from(it.param2)
            elif it.param2 in (-1.0, -2.0):
                self._speed = None
            return False
        if c not in _NAV_SUPPORTED:
            self.events["mission_item_skipped"] += 1
            return False
        if c == NAV_RTL:
            self._item_kind = "rtl"
            self._item_rtl = self._rtl_start()
            if self._item_rtl["phase"] == "done":
                return False
            self._item_cmd = self._rtl_cmd(self._item_rtl)
            return True
        if c == NAV_DELAY:
            self._item_hold_s = it.param1
            self._item_cmd = self._hold_here() if s.airborne else _GROUND
            self._item_kind = "delay"
            return True
        n, e, alt = self._item_target(it)
        if c == NAV_TAKEOFF:
            if s.airborne and s.alt_m >= alt - self.vp.alt_acceptance_m:
                return False
            self._takeoff_alt = alt
            self._item_kind = "takeoff"
            self._item_cmd = Command(target_ne_m=(s.n_m, s.e_m), target_alt_m=alt)
            return True
        if c == NAV_LAND:
            self._item_kind = "land"
            self._item_cmd = Command(target_ne_m=(n, e), land=True)
            return True
        if c == NAV_WAYPOINT:
            self._item_hold_s = it.param1 if math.isfinite(it.param1) and it.param1 > 0 else 0.0
        elif c == NAV_LOITER_TIME:
            self._item_hold_s = it.param1
        elif c == NAV_LOITER_UNLIM:
            self._item_hold_s = math.inf
        self._item_cmd = Command(target_ne_m=(n, e), target_alt_m=alt, airspeed_m_s=v)
        return True

    def _mission_cmd(self) -> Command:
        if self.mission_state == M.MISSION_STATE_COMPLETE or not self.mission:
            if self._hold_cmd is None:
                self._hold_cmd = self._hold_here() if self.state.airborne else _GROUND
            return self._hold_cmd if self.state.airborne else _GROUND
        for _ in range(len(self.mission) + 1):
            if self._item_cmd is not None:
                return self._item_cmd
            if self.mission_current >= len(self.mission):
                self._mission_complete()
                return self._mission_cmd()
            if not self._start_item(self.mission[self.mission_current]):
                self._item_done()
                if self.mission_state == M.MISSION_STATE_COMPLETE:
                    return self._mission_cmd()
        return self._hold_cmd or self._hold_here()

    def _item_done(self) -> None:
        seq = self.mission_current
        self._send(self._mav.mission_item_reached_encode(seq))
        self._takeoff_alt = None
        self._reset_item()
        self.mission_current = seq + 1
        if self.mission_current >= len(self.mission):
            self._mission_complete()
        else:
            self._send_mission_current()

    def _mission_complete(self) -> None:
        self.mission_current = len(self.mission) - 1 if self.mission else 0
        self.mission_state = M.MISSION_STATE_COMPLETE
        self._hold_cmd = self._hold_here() if self.state.airborne else None
        self._reset_item()
        self._statustext(M.MAV_SEVERITY_INFO, "Mission complete")
        self._send_mission_current()

    def _mission_progress(self, s: VehicleState) -> None:
        if self.mode != AUTO or self._item_cmd is None or self.mission_state != M.MISSION_STATE_ACTIVE:
            return
        kind = self._item_kind
        if kind == "rtl":
            r = self._item_rtl
            if self._rtl_advance(r, s):
                self._item_done()
            else:
                self._item_cmd = self._rtl_cmd(r)
            return
        if kind == "land":
            if not s.airborne:
                self._item_done()
            return
        if not s.arrived and kind != "delay":
            return
        if self._item_arrived_t is None:
            self._item_arrived_t = s.t_s
        if s.t_s - self._item_arrived_t + 1e-9 >= self._item_hold_s:
            if kind == "takeoff":
                self._takeoff_alt = None
            self._item_done()

    # ================================================================ the physics step
    def _step(self) -> None:
        s = self.state
        cmd = self._guidance()
        self._last_step_cmd = cmd
        dt = self.dt
        w = self._turb.sample_neu(s.n_m, s.e_m, s.alt_m, s.t_s + dt, s.airspeed_m_s, 0.0 if self._first_sample else dt)
        self._first_sample = False
        s2 = self.vehicle.step(cmd, w, dt)
        if s2.crashed and (s2.alt_m != 0.0 or s2.vn_m_s or s2.ve_m_s or s2.vu_m_s):
            # the truth stops where it failed; what is reported is the wreck on the ground
            s2 = s2._replace(alt_m=0.0, vn_m_s=0.0, ve_m_s=0.0, vu_m_s=0.0)
        self.state = s2
        self._synth.step(s2)
        self._after_step(s, s2, cmd)
        self._run_streams()

    def _after_step(self, s: VehicleState, s2: VehicleState, cmd: Command) -> None:
        if s2.crashed:
            if not self._crash_reported:
                self._crash_reported = True
                self._upload = None
                if self.mission_state == M.MISSION_STATE_ACTIVE:
                    self.mission_state = M.MISSION_STATE_PAUSED
                self._guided_cmd = self._hold_cmd = self._land_cmd = self._item_cmd = None
                self._takeoff_alt = None
                self._rtl = None
                self.events["crash"] += 1
                self._statustext(M.MAV_SEVERITY_EMERGENCY, f"CRASH: {s2.crash_reason or 'unknown'}")
                self._send_heartbeat()
                self._send(self._mav.extended_sys_state_encode(M.MAV_VTOL_STATE_UNDEFINED, M.MAV_LANDED_STATE_ON_GROUND))
            return
        if s2.airborne and not s.airborne:
            self.events["takeoff"] += 1
            self._armed_idle_t = None
        if s.airborne and not s2.airborne:                  # touchdown (the truth disarms)
            self.events["landed"] += 1
            self._statustext(M.MAV_SEVERITY_INFO, f"Landed ({self.mode_name}), disarmed")
            if self.mode == AUTO and self._item_kind == "land":
                self._item_done()
            elif self.mode == AUTO and self._item_kind == "rtl" and self._item_rtl is not None:
                self._rtl_advance(self._item_rtl, s2)
                self._item_done()
            if self.mode == RTL and self._rtl is not None:
                self._rtl_advance(self._rtl, s2)
            self._guided_cmd = None
            self._takeoff_alt = None
            self._hold_cmd = None
            self._send_heartbeat()
            return
        if s2.airborne:
            if self.mode == GUIDED and self._takeoff_alt is not None and s2.arrived and cmd is self._guided_cmd:
                self._takeoff_alt = None
            if self.mode == RTL and self._rtl is not None:
                self._rtl_advance(self._rtl, s2)
            if self.mode == AUTO:
                self._mission_progress(s2)
        else:
            delay = self._params["DISARM_DELAY"].value
            if s2.armed:
                if self._armed_idle_t is None:
                    self._armed_idle_t = s2.t_s
                if delay > 0 and s2.t_s - self._armed_idle_t >= delay and cmd is _GROUND:
                    if self.vehicle.disarm():
                        self._statustext(M.MAV_SEVERITY_INFO, "Disarming motors (DISARM_DELAY)")
                        self._set_armed_view(False)
            else:
                self._armed_idle_t = None


class _ItemError(Exception):
    def __init__(self, result: int, reason: str = "invalid_param"):
        super().__init__(result)
        self.result = result
        self.reason = reason


MAV_CMD_NAME = {v: k[len("MAV_CMD_"):] for k, v in vars(mavlink).items()
                if k.startswith("MAV_CMD_") and isinstance(v, int) and not k.endswith("ENUM_END")}


# ---- asyncio transport driver ---------------------------------------------------------------------------
def parse_endpoint(spec: str) -> tuple[str, str, int]:
    """``udp:HOST:PORT`` / ``tcp:HOST:PORT`` (also ``udpin:``/``udpout:``) -> (kind, host, port)."""
    try:
        kind, host, port = spec.rsplit(":", 2)
        kind = {"udpin": "udp", "udpout": "udp", "tcpin": "tcp"}.get(kind, kind)
        if kind not in ("udp", "tcp"):
            raise ValueError(kind)
        p = int(port)
        if not 0 <= p <= 65535:
            raise ValueError(port)
        return kind, host or "127.0.0.1", p
    except ValueError:
        raise ValueError(f"endpoint {spec!r}: expected udp:HOST:PORT or tcp:HOST:PORT") from None


class _UdpProtocol(asyncio.DatagramProtocol):
    def __init__(self, server: "VehicleServer"):
        self.server = server

    def datagram_received(self, data: bytes, addr) -> None:
        self.server._on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:          # e.g. ICMP port unreachable on loopback
        self.server.core.events["udp_error"] += 1


class VehicleServer:
    """asyncio driver: UDP (and optionally TCP) transports around a :class:`MavlinkVehicle`.

    ``udp`` / ``tcp``: (host, port) to listen on (port 0 = any free port; see ``udp_address`` /
    ``tcp_address`` after :meth:`start`). ``send_to``: static UDP peers that get every frame from the
    start (a client listening with ``udpin``). Learned UDP peers expire after ``peer_timeout_s`` of silence.
    """

    def __init__(self, core: MavlinkVehicle, *, udp: tuple[str, int] | None = ("127.0.0.1", 14540),
                 tcp: tuple[str, int] | None = None, send_to: Iterable[tuple[str, int]] = (),
                 tick_s: float = 0.002, peer_timeout_s: float = 30.0, tcp_max_buffer: int = 1 << 20):
        self.core = core
        self._udp_spec = udp
        self._tcp_spec = tcp
        self.send_to = [tuple(a) for a in send_to]
        self.tick_s = float(tick_s)
        self.peer_timeout_s = float(peer_timeout_s)
        self.tcp_max_buffer = int(tcp_max_buffer)
        self.udp_address: tuple[str, int] | None = None
        self.tcp_address: tuple[str, int] | None = None
        self._udp: asyncio.DatagramTransport | None = None
        self._tcp_server: asyncio.base_events.Server | None = None
        self._writers: dict[Any, asyncio.StreamWriter] = {}
        self._tcp_tasks: set[asyncio.Task] = set()
        self._peers: dict[tuple, float] = {}
        self._stop = asyncio.Event()
        self._loop: asyncio.AbstractEventLoop | None = None

    @property
    def peers(self) -> list[tuple]:
        return list(dict.fromkeys(self.send_to + list(self._peers)))

    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        if self._udp_spec is not None or self.send_to:
            host, port = self._udp_spec if self._udp_spec is not None else ("127.0.0.1", 0)
            self._udp, _ = await self._loop.create_datagram_endpoint(lambda: _UdpProtocol(self),
                                                                    local_addr=(host, port))
            self.udp_address = self._udp.get_extra_info("sockname")[:2]
        if self._tcp_spec is not None:
            self._tcp_server = await asyncio.start_server(self._on_tcp, self._tcp_spec[0], self._tcp_spec[1])
            self.tcp_address = self._tcp_server.sockets[0].getsockname()[:2]

    def stop(self) -> None:
        self._stop.set()

    async def run(self, duration_sim_s: float | None = None) -> None:
        """Drive the simulation until :meth:`stop` (or ``duration_sim_s`` of simulated time)."""
        loop = self._loop or asyncio.get_running_loop()
        last_prune = loop.time()
        while not self._stop.is_set():
            now = loop.time()
            self._broadcast(self.core.update(now))
            if duration_sim_s is not None and self.core.sim_time >= duration_sim_s:
                break
            if now - last_prune > 1.0:
                last_prune = now
                self._prune_peers(now)
            await asyncio.sleep(self.tick_s)

    async def aclose(self) -> None:
        self._stop.set()
        if self._udp is not None:
            self._udp.close()
            self._udp = None
        if self._tcp_server is not None:
            self._tcp_server.close()
        for w in list(self._writers.values()):
            w.close()
        for t in list(self._tcp_tasks):
            t.cancel()
        if self._tcp_tasks:
            await asyncio.gather(*self._tcp_tasks, return_exceptions=True)
        if self._tcp_server is not None:
            await self._tcp_server.wait_closed()
            self._tcp_server = None
        for _ in range(3):                 # let the transports' connection_lost callbacks run
            await asyncio.sleep(0)

    async def __aenter__(self) -> "VehicleServer":
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.aclose()

    # -- internals
    def _prune_peers(self, now: float) -> None:
        for a, t in list(self._peers.items()):
            if now - t > self.peer_timeout_s:
                del self._peers[a]

    def _on_datagram(self, data: bytes, addr) -> None:
        loop = self._loop
        now = loop.time() if loop is not None else 0.0
        out = self.core.receive(data, now)
        if self.core.last_accepted:
            self._peers[tuple(addr[:2])] = now
        self._broadcast(out)

    def _broadcast(self, frames: Sequence[bytes]) -> None:
        if not frames:
            return
        if self._udp is not None:
            for addr in self.peers:
                for f in frames:
                    self._udp.sendto(f, addr)
        if self._writers:
            blob = b"".join(frames)
            for w in list(self._writers.values()):
                tr = w.transport
                if tr.is_closing():
                    continue
                if tr.get_write_buffer_size() > self.tcp_max_buffer:
                    self.core.events["tcp_drop"] += len(frames)
                    continue
                w.write(blob)

    async def _on_tcp(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        if task is not None:
            self._tcp_tasks.add(task)
        key = object()
        self._writers[key] = writer
        loop = asyncio.get_running_loop()
        try:
            while not self._stop.is_set():
                data = await reader.read(4096)
                if not data:
                    break
                self._broadcast(self.core.receive(data, loop.time(), link=key))
        except (ConnectionError, asyncio.CancelledError):
            pass
        finally:
            self._writers.pop(key, None)
            self.core.drop_link(key)
            writer.close()
            try:
                await writer.wait_closed()
            except (ConnectionError, asyncio.CancelledError):
                pass
            if task is not None:
                self._tcp_tasks.discard(task)
