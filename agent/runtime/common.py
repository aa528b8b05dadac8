"""What the agent's modules share: the vehicle view, the failure types its failsafe handles, the
autopilots' modes and streams (the per-edge wind of a decision is the core's: agent.core.pipeline)."""

from __future__ import annotations

import dataclasses
import math
from typing import overload

from pymavlink.dialects.v20 import ardupilotmega as mav



EARTH_R_M = 6378137.0
GUIDED, RTL_MODE, LAND_MODE = 4, 6, 9  # ArduCopter custom modes
# MAV_CMD_DO_SET_MODE (param2, param3) per autopilot and mode: ArduCopter's custom mode number; PX4's main
# and sub mode (AUTO = 4; LOITER 3 = "Hold", where DO_REPOSITION works; RTL 5; LAND 6)
MODE_PARAMS = {"ardupilot": {"guided": (GUIDED, 0), "rtl": (RTL_MODE, 0), "land": (LAND_MODE, 0)},
               "px4": {"guided": (4, 3), "rtl": (4, 5), "land": (4, 6)}}


class CommandError(RuntimeError):
    def __init__(self, result: int | None, call: str):
        super().__init__(f"{call}: {'no COMMAND_ACK' if result is None else f'MAV_RESULT {result}'}")
        self.result = result
        self.call = call


class VehicleRebooted(RuntimeError):
    """The autopilot rebooted: its clock went back or it sent a BOOT heartbeat (raised out of every wait)."""


class LinkLost(TimeoutError):
    """The vehicle was lost for longer than ``lost_handover_s``."""


class StopRequested(RuntimeError):
    """SIGTERM / SIGINT (or :meth:`Agent.request_stop`): end in the failsafe."""


class HandedOver(RuntimeError):
    """A second stop request during the failsafe: stop waiting, the autopilot keeps its RTL/LAND."""


class PilotTakeover(RuntimeError):
    """A mode change the agent did not command while armed: a pilot (or another client) has the vehicle."""


class FlightAnomaly(RuntimeError):
    """Progress is not what the certificate assumed (no headway, energy burn): ``land`` = LAND where it is."""

    def __init__(self, what: str, land: bool = False):
        super().__init__(what)
        self.land = land


class VehicleUnobserved(FlightAnomaly):
    """A needed telemetry stream stayed stale past ``[streams] unobserved_s``: no decision on stale data."""


@dataclasses.dataclass
class VehicleView:
    """Latest telemetry, in the vehicle's clock."""

    t_s: float = math.nan
    lat_deg: float = math.nan
    lon_deg: float = math.nan
    rel_alt_m: float = math.nan
    vn_m_s: float = 0.0
    ve_m_s: float = 0.0
    battery_pct: float = math.nan
    armed: bool = False
    custom_mode: int = -1
    last_heartbeat_wall: float = -math.inf
    home: tuple[float, float] | None = None
    autopilot: int = -1             # HEARTBEAT.autopilot (MAV_AUTOPILOT_*)
    system_status: int = -1         # HEARTBEAT.system_status (MAV_STATE_*)
    boot_ms: int = -1               # the latest time_boot_ms seen (reboot detection)
    flight_sw_version: int | None = None
    battery_energy_consumed_hj: int = -1    # BATTERY_STATUS.energy_consumed (hJ), -1 = unknown
    battery_current_consumed_mah: int = -1  # BATTERY_STATUS.current_consumed (mAh), -1 = unknown
    battery_voltage_v: float = math.nan     # pack voltage: voltages[] / SYS_STATUS.voltage_battery
    battery_current_sensor: bool | None = None   # BATTERY_STATUS.current_battery measured (-1 / PX4's -100 cA: no sensor)
    pack_capacity_mah: float | None = None  # BATT_CAPACITY / BAT1_CAPACITY as read (None = not read / unknown)
    heartbeat_signed: bool = False          # the latest vehicle HEARTBEAT carried a MAVLink 2 signature
    vd_m_s: float = math.nan                # GLOBAL_POSITION_INT.vz: vertical speed, down positive
    landed_state: int = -1                  # EXTENDED_SYS_STATE.landed_state (MAV_LANDED_STATE_*), -1 = never sent
    alt_msl_m: float = math.nan             # GLOBAL_POSITION_INT.alt (AMSL)
    home_alt_msl_m: float = math.nan        # HOME_POSITION.altitude (AMSL): the altitude reference, never the frame
    sensors_health: int = -1                # SYS_STATUS onboard_control_sensors_health (-1 = no SYS_STATUS yet)
    sensors_present: int = 0                # SYS_STATUS onboard_control_sensors_present


AUTOPILOT_NAMES = {mav.MAV_AUTOPILOT_ARDUPILOTMEGA: "ardupilot", mav.MAV_AUTOPILOT_PX4: "px4"}
# SET_MESSAGE_INTERVAL requests, (message id, Hz, needed). A needed stream that never arrives is a
# preflight error; an optional one that is refused or missing is logged and flown without.
STREAMS_COMMON = ((33, 10, True),    # GLOBAL_POSITION_INT
                  (147, 1, True),    # BATTERY_STATUS
                  (242, 1, True),    # HOME_POSITION (ArduPilot sends it on events only unless asked)
                  (30, 10, False),   # ATTITUDE
                  (168, 2, False),   # WIND (ArduPilot: only once the EKF has an origin)
                  (74, 2, False),    # VFR_HUD
                  (245, 1, False))   # EXTENDED_SYS_STATE (landed_state: touchdown evidence; PX4 streams it at 5 Hz
                                     # by default, ArduCopter only on request)
STREAMS_BY_AUTOPILOT = {"ardupilot": STREAMS_COMMON + ((65, 2, False),),   # RC_CHANNELS: RC override detection
                                                                           # (WIND_COV (231) is PX4's: DENIED)
                        "px4": STREAMS_COMMON + ((231, 2, False),)}
REBOOT_CLOCK_JUMP_MS = 1000          # time_boot_ms going back by more than this is a reboot


@overload
def _finite(x: float, fill: float) -> float: ...
@overload
def _finite(x: float, fill: None) -> float | None: ...
def _finite(x: float, fill: float | None) -> float | None:
    """``x`` as a float if finite, else ``fill`` (the flight log allows no NaN or infinity)."""
    return float(x) if math.isfinite(x) else fill
