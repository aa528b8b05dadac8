"""Shared constants and small helpers of the simulated autopilot (modes, frames, mission commands, reasons)."""

from __future__ import annotations

import dataclasses
import math

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_bridge.vehicle.physics import Command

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


def _all_finite(*xs: float) -> bool:
    for x in xs:
        if not math.isfinite(x):
            return False
    return True


def _allow_any(_mav, _msg_id: int) -> bool:
    return True


def _clamp_i16(x: float) -> int:
    v = int(round(x)) if math.isfinite(x) else 0
    return -32768 if v < -32768 else 32767 if v > 32767 else v




MAV_CMD_NAME = {v: k[len("MAV_CMD_"):] for k, v in vars(mavlink).items()
                if k.startswith("MAV_CMD_") and isinstance(v, int) and not k.endswith("ENUM_END")}


@dataclasses.dataclass
class _RequestedStream:
    interval: float | None      # simulated seconds; None = off
    default: float | None
    next_due: float = 0.0

