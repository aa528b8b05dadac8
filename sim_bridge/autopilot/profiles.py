"""Autopilot profiles: which real autopilot the simulated vehicle imitates on the wire.

One vehicle, three faces, chosen with ``MavlinkVehicle(..., profile=NAME)`` or ``ewr sim --profile NAME``:

- ``ardupilot``: ArduCopter 4.7 as recorded from its own SITL (``../shared/data/ardupilot-sitl/README.md``,
  held to the recordings by ``tests/sim_bridge/autopilot/test_conformance_ardupilot.py``):

  - no telemetry until a client asks (SET_MESSAGE_INTERVAL or REQUEST_DATA_STREAM): only HEARTBEAT, TIMESYNC
    (0.1 Hz), STATUSTEXT on events, and GPS_GLOBAL_ORIGIN and HOME_POSITION once when the "EKF origin" is set
    (``origin_set_s`` = 20 s of simulated time after boot, as recorded) and whenever home changes; WIND only
    once the EKF uses GPS (``position_ready_s`` = 41 s, as recorded), and arming is refused before that
    ("Arm: Need Position Estimate");
  - SET_MESSAGE_INTERVAL for a message it cannot send (WIND_COV 231, a PX4 message, included): DENIED with
    STATUSTEXT "No ap_message for mavlink id (N)";
  - WIND on the ground: direction -180, speed 0 (not an estimate); the estimate once airborne;
  - HOME_POSITION.q NaN; MISSION_REQUEST (not _INT) during an upload; item 0 is the home item (accepted with
    any altitude, 0 included, never flown; AUTO starts at 1, so MISSION_ITEM_REACHED counts from 1);
    STATUSTEXT "Flight plan received"; SIMSTATE (164) and SIM_STATE (108), SITL's truth, when requested;
  - HEARTBEAT system_status BOOT for the first 2 s, then STANDBY; an unsolicited PARAM_VALUE STAT_RUNTIME
    (index 65535) every 30 s, as ArduCopter saves it; STATUSTEXT "SIM Hit ground at V m/s" at touchdown;
  - DISARM_DELAY 10 s: an armed copter that has not taken off disarms itself; system_status STANDBY while
    armed on the ground, ACTIVE in the air; "Arming motors" / "Disarming motors";
  - DO_REPOSITION as COMMAND_LONG: UNSUPPORTED; as COMMAND_INT on the ground: ACCEPTED, nothing moves;
  - AUTOPILOT_VERSION flight_sw_version 0x04070000 (4.7.0 dev), capabilities 64495; GET_HOME_POSITION (410)
    FAILED before the origin is set;
  - PARAM_VALUE answering a read by name or a PARAM_SET carries param_index 65535;
  - SYS_STATUS sensor bits as recorded: the geofence (and terrain, logging, proximity, RC receiver,
    propulsion) present, the fence not enabled but healthy, AHRS once the origin is set, position and altitude
    control in the modes that use them, logging while armed; FENCE_*, RALLY_TOTAL, ARMING_CHECK and
    BATT_MONITOR parameters with the recorded defaults (read-only), so a ground station behind a router
    (MAVProxy's fence, rally, arm and battery modules) sees what it sees with ArduCopter: no false
    "fence breach";
  - the land detector: after a touchdown with the near-ground wind (the mean wind at 10 m) above
    ``land_detect_max_wind_m_s`` the copter is not "landed": it stays armed (landed_state LANDING) and a
    disarm is refused with MAV_RESULT_FAILED until the wind has been below the limit for 1 s (a forced
    disarm, param2 21196, is accepted).

  Not modelled: the 1349 parameters (24 here), MAVFTP (every file request: NAK FileNotFound, so a ground station
  falls back to PARAM_REQUEST_LIST), the sensor-internal streams (AHRS, RAW_IMU, EKF_STATUS_REPORT,
  ...), LOCAL_POSITION_NED, GLOBAL_POSITION_INT with lat/lon 0 before the origin, a reboot, STAT_FLTTIME and
  the calibration PARAM_VALUE broadcasts; ``tests/sim_bridge/autopilot/test_conformance_ardupilot.py`` lists
  each accepted difference.
- ``px4``: PX4 v1.15.4 (SIH quadrotor) as recorded in ``../shared/data/px4-sitl/`` (README there, row by row;
  held to the five recorded sessions by ``tests/sim_bridge/autopilot/test_conformance_px4.py``; the commands
  and events are in :mod:`~sim_bridge.autopilot.px4`): streams from the start at PX4's onboard rates, but no
  position or attitude before the estimator has one (``position_ready_s`` 34.6 s: HEARTBEAT UNINIT, ARM
  TEMPORARILY_REJECTED until then), boots in Hold; HEARTBEAT autopilot MAV_AUTOPILOT_PX4 (12) with PX4 custom
  modes (main << 16 | sub << 24) and base_mode 29 / 157; NAV_TAKEOFF param7 AMSL, param5/6 lat/lon (NaN = here),
  always ACCEPTED; DO_REPOSITION z AMSL in any frame; home follows the vehicle while disarmed (it moves to every
  landing point), auto-disarm 2 s after landing (COM_DISARM_LAND), COM_DISARM_PRFLT 10 s; EVENT (410) for its
  reasons, STATUSTEXT only to a link with a GCS heartbeat; BATTERY_STATUS without a current sensor; MPC_XY_CRUISE 5 m/s,
  restored on entering Hold (a DO_CHANGE_SPEED before the end of the takeoff is lost; DO_REPOSITION param1 sets a
  leg's speed); tilt-limited to ``max_speed_m_s`` 10 m/s; WIND_COV only with EKF2_DRAG_CTRL 1 once airborne; MISSION_REQUEST (float) first,
  then the partner's variant; item 0 a real waypoint; PX4 parameter names (INT32 bytewise). Not modelled: the
  905 parameters, the sensor-internal streams, a reboot (the conformance test lists each accepted difference).
- ``legacy``: sim_bridge before profiles existed, byte for byte (streams at once, WIND and WIND_COV, every
  command form accepted, item 0 a waypoint, no auto-disarm); the tests written against it select it.
"""

from __future__ import annotations

import dataclasses

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_bridge.autopilot.common import CAPABILITIES, FLIGHT_SW_VERSION

M = mavlink


@dataclasses.dataclass(frozen=True)
class AutopilotProfile:
    """What differs between the autopilots sim_bridge imitates (see the module docstring)."""

    name: str
    autopilot: int                          # HEARTBEAT.autopilot
    streams_by_default: bool                # telemetry before any request
    wind_msg: bool                          # WIND (168) exists
    wind_cov_msg: bool                      # WIND_COV (231) exists
    deny_unknown_streams: bool              # SET_MESSAGE_INTERVAL of a message we cannot send: DENIED + STATUSTEXT
    wind_zero_on_ground: bool               # WIND speed 0, direction -180 while on the ground
    home_q_nan: bool                        # HOME_POSITION.q = NaN
    home_events: bool                       # HOME_POSITION / GPS_GLOBAL_ORIGIN at origin set and home changes
    origin_set_s: float                     # simulated time of the "EKF origin set" event (WIND starts then)
    position_ready_s: float                 # simulated time the EKF uses GPS: arming is refused before it
    timesync_period_s: float | None         # vehicle-initiated TIMESYNC (simulated s), None = off
    mission_request_int: bool               # upload with MISSION_REQUEST_INT (else MISSION_REQUEST)
    home_item: bool                         # item 0 is home: accepted as is, never flown
    disarm_delay_s: float                   # DISARM_DELAY default (0 = off)
    standby_armed_on_ground: bool           # system_status STANDBY when armed but not flying
    reposition_long: bool                   # DO_REPOSITION as COMMAND_LONG supported
    reposition_on_ground_ok: bool           # DO_REPOSITION on the ground: ACCEPTED and nothing moves
    takeoff_any_mode: bool                  # NAV_TAKEOFF / DO_REPOSITION switch the mode themselves (PX4)
    px4_modes: bool                         # PX4 custom_mode encoding on the wire
    flight_sw_version: int
    capabilities: int
    param_index_by_name: bool               # False: PARAM_VALUE for a read by name / PARAM_SET has index 65535
    request_data_stream: bool               # REQUEST_DATA_STREAM (66) honoured
    get_home_position: bool                 # MAV_CMD_GET_HOME_POSITION (410) handled
    ardupilot_texts: bool                    # "Arming motors", "Disarming motors", "Flight plan received", "EKF3 IMU0 origin set"
    land_detect_max_wind_m_s: float | None  # refused landing detection above this near-ground wind
    guided_flag_land: bool                  # base_mode GUIDED_ENABLED also in LAND (ArduCopter)
    sim_truth: bool                         # SIMSTATE (164) and SIM_STATE (108), ArduPilot SITL's truth
    boot_s: float                           # system_status BOOT until this simulated time (0 = none)
    stat_runtime_period_s: float | None     # unsolicited PARAM_VALUE STAT_RUNTIME (index 65535) period
    px4_semantics: bool = False             # PX4 v1.15 as recorded (see the module docstring's px4 entry)
    home_from_s: float = 0.0                # HOME_POSITION streams from this simulated time (PX4: 2.2 s)
    disarm_land_s: float = 0.0              # PX4 COM_DISARM_LAND: disarm this long after "Landing detected"
    max_speed_m_s: float | None = None      # the airframe's tilt-limited speed (PX4 SIH: 10 m/s at 45 deg)
    arducopter_gcs: bool = False            # what a ground station reads, as ArduCopter: SYS_STATUS sensor bits
                                            # (geofence present, healthy), FENCE_*/RALLY_TOTAL params, MAVFTP NAK


ARDUCOPTER_CAPABILITIES = 64495            # as the recorded ArduCopter 4.7.0-dev reports
ARDUCOPTER_SW_VERSION = 0x04070000         # 4.7.0, FIRMWARE_VERSION_TYPE_DEV
PX4_SW_VERSION = 0x010F0400             # v1.15.4 as recorded (AUTOPILOT_VERSION.flight_sw_version)
PX4_CAPABILITIES = 59647                 # 0xE8FF as recorded

LEGACY = AutopilotProfile(
    name="legacy", autopilot=M.MAV_AUTOPILOT_ARDUPILOTMEGA, streams_by_default=True, wind_msg=True,
    wind_cov_msg=True, deny_unknown_streams=False, wind_zero_on_ground=False, home_q_nan=False, home_events=False,
    origin_set_s=0.0, position_ready_s=0.0, timesync_period_s=None, mission_request_int=True, home_item=False, disarm_delay_s=0.0,
    standby_armed_on_ground=False, reposition_long=True, reposition_on_ground_ok=False, takeoff_any_mode=False,
    px4_modes=False, flight_sw_version=FLIGHT_SW_VERSION, capabilities=CAPABILITIES,
    param_index_by_name=True, request_data_stream=False, get_home_position=False, ardupilot_texts=False,
    land_detect_max_wind_m_s=None, guided_flag_land=False, sim_truth=False, boot_s=0.0, stat_runtime_period_s=None)

ARDUPILOT = dataclasses.replace(
    LEGACY, name="ardupilot", streams_by_default=False, wind_cov_msg=False, deny_unknown_streams=True,
    wind_zero_on_ground=True, home_q_nan=True, home_events=True, origin_set_s=20.0, position_ready_s=41.0,
    timesync_period_s=10.0,
    mission_request_int=False, home_item=True, disarm_delay_s=10.0, standby_armed_on_ground=True,
    reposition_long=False, reposition_on_ground_ok=True, flight_sw_version=ARDUCOPTER_SW_VERSION,
    capabilities=ARDUCOPTER_CAPABILITIES, param_index_by_name=False, request_data_stream=True,
    get_home_position=True, ardupilot_texts=True, land_detect_max_wind_m_s=7.5, guided_flag_land=True,
    sim_truth=True, boot_s=2.0, stat_runtime_period_s=30.0, arducopter_gcs=True)

PX4 = dataclasses.replace(
    LEGACY, name="px4", autopilot=M.MAV_AUTOPILOT_PX4, wind_msg=False, disarm_delay_s=10.0, takeoff_any_mode=True,
    px4_modes=True, flight_sw_version=PX4_SW_VERSION, capabilities=PX4_CAPABILITIES, position_ready_s=34.6,
    mission_request_int=False, reposition_on_ground_ok=True, param_index_by_name=False,
    px4_semantics=True, home_from_s=2.2, disarm_land_s=2.0, max_speed_m_s=10.0)

PROFILES: dict[str, AutopilotProfile] = {p.name: p for p in (ARDUPILOT, PX4, LEGACY)}
DEFAULT_PROFILE = "ardupilot"


def get_profile(name: str | AutopilotProfile) -> AutopilotProfile:
    """The profile called ``name`` (or ``name`` itself); a clear error listing the choices otherwise."""
    if isinstance(name, AutopilotProfile):
        return name
    try:
        return PROFILES[name]
    except (KeyError, TypeError):
        raise ValueError(f"autopilot profile {name!r}: expected one of {', '.join(PROFILES)}") from None


# ---- PX4 custom modes: custom_mode = main << 16 | sub << 24 -------------------------------------------------
PX4_MAIN_POSCTL, PX4_MAIN_AUTO = 3, 4
PX4_AUTO_TAKEOFF, PX4_AUTO_LOITER, PX4_AUTO_MISSION, PX4_AUTO_RTL, PX4_AUTO_LAND = 2, 3, 4, 5, 6


def px4_custom_mode(main: int, sub: int = 0) -> int:
    return (int(main) << 16) | (int(sub) << 24)


# ArduCopter REQUEST_DATA_STREAM groups, restricted to the messages sim_bridge builds
DATA_STREAM_GROUPS: dict[int, tuple[int, ...]] = {
    M.MAV_DATA_STREAM_EXTENDED_STATUS: (M.MAVLINK_MSG_ID_SYS_STATUS, M.MAVLINK_MSG_ID_GPS_RAW_INT,
                                        M.MAVLINK_MSG_ID_MISSION_CURRENT),
    M.MAV_DATA_STREAM_POSITION: (M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,),
    M.MAV_DATA_STREAM_EXTRA1: (M.MAVLINK_MSG_ID_ATTITUDE, M.MAVLINK_MSG_ID_SIMSTATE),
    M.MAV_DATA_STREAM_EXTRA2: (M.MAVLINK_MSG_ID_VFR_HUD,),
    M.MAV_DATA_STREAM_EXTRA3: (M.MAVLINK_MSG_ID_BATTERY_STATUS, M.MAVLINK_MSG_ID_WIND),
}
DATA_STREAM_GROUPS[M.MAV_DATA_STREAM_ALL] = tuple(m for g in list(DATA_STREAM_GROUPS.values()) for m in g)
