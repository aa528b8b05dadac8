"""PX4's EVENT (410) in the ardupilotmega dialect, and the names of the events a companion acts on.

pymavlink 2.4.50 has no EVENT in any dialect (it reads as ``UNKNOWN_410``, source 0/0, which the link drops
as "wrong system"). :data:`MAVLink_event_message` is common.xml's definition (crc_extra 160, checked on the
recorded PX4 v1.15.4 frames); importing this module registers it in
``pymavlink.dialects.v20.ardupilotmega.mavlink_map`` so the agent's link and sim_bridge decode and encode it.
PX4 sends its reasons (an arming refusal, "Already higher than takeoff altitude", ...) as EVENT to every link
and as STATUSTEXT only to a link with a ground-station heartbeat; the texts are in PX4's event metadata, not in
the message: :data:`PX4_EVENTS` names the ids seen in ``../shared/data/px4-sitl/`` (id = component << 24 |
sub id), :func:`describe` gives a line for the log.
"""

from __future__ import annotations

import struct

from pymavlink.dialects.v20 import ardupilotmega as _m

MAVLINK_MSG_ID_EVENT = 410


class MAVLink_event_message(_m.MAVLink_message):
    """EVENT (410): an event of the events interface (id, time, sequence, log levels, 40 argument bytes)."""

    id = MAVLINK_MSG_ID_EVENT
    msgname = "EVENT"
    fieldnames = ["destination_component", "destination_system", "id", "event_time_boot_ms", "sequence",
                  "log_levels", "arguments"]
    ordered_fieldnames = ["id", "event_time_boot_ms", "sequence", "destination_component", "destination_system",
                          "log_levels", "arguments"]
    fieldtypes = ["uint8_t", "uint8_t", "uint32_t", "uint32_t", "uint16_t", "uint8_t", "uint8_t"]
    fielddisplays_by_name: dict = {}
    fieldenums_by_name: dict = {}
    fieldunits_by_name: dict = {"event_time_boot_ms": "ms"}
    native_format = bytearray(b"<IIHBBBB")
    orders = [3, 4, 0, 1, 2, 5, 6]
    lengths = [1, 1, 1, 1, 1, 1, 40]
    array_lengths = [0, 0, 0, 0, 0, 0, 40]
    crc_extra = 160
    unpacker = struct.Struct("<IIHBBB40B")
    instance_field = None
    instance_offset = -1

    def __init__(self, destination_component: int, destination_system: int, id: int, event_time_boot_ms: int,
                 sequence: int, log_levels: int, arguments):
        _m.MAVLink_message.__init__(self, MAVLINK_MSG_ID_EVENT, "EVENT")
        self._fieldnames = MAVLink_event_message.fieldnames
        self._instance_field = None
        self._instance_offset = -1
        self.destination_component = destination_component
        self.destination_system = destination_system
        self.id = id
        self.event_time_boot_ms = event_time_boot_ms
        self.sequence = sequence
        self.log_levels = log_levels
        self.arguments = list(arguments) + [0] * (40 - len(arguments))

    def pack(self, mav, force_mavlink1: bool = False) -> bytes:
        return self._pack(mav, self.crc_extra, self.unpacker.pack(
            self.id, self.event_time_boot_ms, self.sequence, self.destination_component, self.destination_system,
            self.log_levels, *self.arguments[:40]), force_mavlink1=force_mavlink1)


_m.MAVLINK_MSG_ID_EVENT = MAVLINK_MSG_ID_EVENT
_m.MAVLink_event_message = MAVLink_event_message
_m.mavlink_map.setdefault(MAVLINK_MSG_ID_EVENT, MAVLink_event_message)

# id -> (name, text), PX4 v1.15.4's source (events::ID("name") and its message); id = component << 24 | sub id,
# the sub id the 24-bit FNV-1a hash of the name (:func:`px4_event_id`), component 1 (the autopilot) for all of
# PX4's own. {0}: the first argument (a reason, :data:`ARM_REASONS`), {1}, {2}: arguments typed in
# :data:`PX4_EVENT_ARGS`. Every EVENT id of the six recorded sessions is here (tests/agent/adapters).
PX4_EVENTS: dict[int, tuple[str, str]] = {
    19098816: ("navigator_takeoff_already_higher", "Already higher than takeoff altitude (not descending)"),
    25868725: ("commander_disarm_denied_not_landed", "Disarming denied: not landed"),
    16910493: ("commander_arm_denied_resolve_failures", "Arming denied: Resolve system health failures first"),
    26266355: ("commander_armed_by", "Armed by {0}"),
    32794487: ("commander_disarmed_by", "Disarmed by {0}"),
    21054825: ("commander_takeoff_detected", "Takeoff detected"),
    26622124: ("commander_landing_detected", "Landing detected"),
    33440290: ("navigator_mis_takeoff_not_first", "Mission rejected: takeoff is not the first waypoint item"),
    20656071: ("navigator_takeoff_default_alt", "Using default takeoff altitude: {1:.2f} m"),
    # the health and arming checks' report (Common.cpp): a summary, then one event per failing check
    27825120: ("commander_arming_check_summary", "Arming check summary event"),
    18691879: ("commander_health_summary", "Health report summary event"),
    27227279: ("check_modes_attitude", "No valid attitude estimate"),
    26788467: ("check_modes_global_pos", "No valid global position estimate"),
    30612409: ("check_modes_local_pos", "No valid local position estimate"),
    17154777: ("check_modes_mission", "No valid mission available"),
    19865031: ("check_modes_offboard_signal", "No offboard signal"),
    17231145: ("check_modes_manual_control", "No manual control input"),
    18648929: ("check_modes_cannot_takeoff", "Mode not suitable for arming"),
    23579003: ("check_rc_dl_no_dllink", "No connection to the ground control station"),
    26358249: ("check_estimator_yaw_est_err", "Yaw estimate error"),
    25679424: ("check_estimator_hor_vel_not_stable", "Horizontal velocity unstable"),
    26412014: ("check_estimator_hgt_not_stable", "Height estimate not stable"),
    27571288: ("commander_gcs_lost", "Connection to ground control station lost"),
    20099806: ("commander_landing_current_pos", "Landing at current position"),
    20262116: ("commander_rtl", "Returning to launch"),
    22161044: ("vrtl_return_at", "RTL: start return at {1} m ({2} m above destination)"),
    16962474: ("rtl_land_at_destination", "RTL: land at destination"),
    17980399: ("logger_open_file_time", "logging: opening log file {1}-{2}-{3}/{4}_{5}_{6}.ulg"),
}
# log level Protocol (the arming/health summaries a ground station decodes, not for display): described with no
# text, so they are logged by name and never crowd out the autopilot's reasons
PX4_PROTOCOL_EVENTS = frozenset({27825120, 18691879})
# the arguments of the texts with {1}...: struct format (little-endian), in PX4's order
PX4_EVENT_ARGS: dict[int, str] = {20656071: "<f", 22161044: "<ii", 17980399: "<HBBBBB"}
# commander_armed_by / commander_disarmed_by argument (arm_disarm_reason_t)
ARM_REASONS = {4: "external command", 6: "landing", 7: "auto preflight disarming"}
EV_TAKEOFF_ALREADY_HIGHER, EV_DISARM_DENIED, EV_ARM_DENIED = 19098816, 25868725, 16910493
EV_ARMED_BY, EV_DISARMED_BY, EV_TAKEOFF_DETECTED, EV_LANDING_DETECTED = 26266355, 32794487, 21054825, 26622124
EV_DEFAULT_TAKEOFF_ALT = 20656071


def px4_event_id(name: str, component: int = 1) -> int:
    """PX4's ``events::ID(name)``: component << 24 | the 24-bit FNV-1a hash of the name (events.h)."""
    h = 0x811C9DC5
    for c in name.encode():
        h = ((h ^ c) * 0x01000193) & 0xFFFFFFFF
    return (int(component) << 24) | (h & 0xFFFFFF)


def describe(event_id: int, arguments=()) -> tuple[str, str]:
    """(name, text) of an EVENT; unknown ids as ``px4_event_<component>_<sub id>`` (the text is in PX4's metadata);
    a Protocol-level summary has no text (:data:`PX4_PROTOCOL_EVENTS`)."""
    name, text = PX4_EVENTS.get(int(event_id), (f"px4_event_{int(event_id) >> 24}_{int(event_id) & 0xFFFFFF}", ""))
    if int(event_id) in PX4_PROTOCOL_EVENTS:
        return name, ""
    a = list(arguments or ()) + [0] * 40
    if "{0}" in text:
        text = text.format(ARM_REASONS.get(int(a[0]), f"reason {int(a[0])}"))
    fmt = PX4_EVENT_ARGS.get(int(event_id))
    if fmt is not None:
        vals = struct.unpack_from(fmt, bytes(int(x) & 0xFF for x in a[:40]))
        text = text.format(None, *vals)
    return name, text
