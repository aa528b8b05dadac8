"""COMMAND_LONG / COMMAND_INT handling, SET_MODE, SET_POSITION_TARGET_GLOBAL_INT, modes and guidance.

- Custom modes (entered and flown in :mod:`~sim_bridge.autopilot.modes`): STABILIZE 0 (no RC is simulated: holds position and altitude like LOITER), AUTO 3 (the
  mission), GUIDED 4 (NAV_TAKEOFF, DO_REPOSITION, SET_POSITION_TARGET_GLOBAL_INT), LOITER 5 (hold where the
  mode was entered), RTL 6 (climb to RTL_ALT if lower, fly home at RTL_SPEED, land at home, disarm),
  LAND 9 (land where the mode was entered, disarm). The vehicle boots in STABILIZE, disarmed, at home on
  the flat ground at the telemetry origin. Other ArduCopter modes (ALT_HOLD, POSHOLD, ...) are
  MAV_RESULT_UNSUPPORTED.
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
"""

from __future__ import annotations

import math
import struct

from sim_bridge.autopilot.common import (ARDUCOPTER_OTHER_MODES, AUTO, FORCE_MAGIC, GUIDED, INT32_MAX, LAND,
                                         MAV_CMD_NAME, MODE_NAMES, MSG_STATUSTEXT, RTL, M, _AMSL_FRAMES,
                                         _GLOBAL_FRAMES, _QUERY_COMMANDS, _REL_FRAMES, _all_finite)
from sim_bridge.autopilot.profiles import DATA_STREAM_GROUPS
from sim_bridge.autopilot.px4 import PX4_NO_STREAM
from sim_bridge.vehicle.physics import Command


class _LastCommand:
    __slots__ = ("command", "key", "result", "wall_t")

    def __init__(self, command: int, key: bytes, result: int, wall_t: float):
        self.command = command
        self.key = key
        self.result = result
        self.wall_t = wall_t


class CommandsMixin:
    """Commands, modes and the guidance they set up. Mixed into :class:`MavlinkVehicle`."""

    # ================================================================ heartbeat / timesync / set_mode
    def _on_heartbeat(self, m) -> None:
        self.events["peer_heartbeat"] += 1
        if m.type == M.MAV_TYPE_GCS:
            self._gcs_heartbeat_wall = self._wall

    def _on_timesync(self, m) -> None:
        if m.tc1 == 0:
            self._send(self._mav.timesync_encode(int(self.state.t_s * 1e9), m.ts1))

    def _on_set_mode(self, m) -> None:
        if not (m.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
            self._reject("invalid_param")
            self._ack(m, M.MAVLINK_MSG_ID_SET_MODE, M.MAV_RESULT_DENIED)
            return
        if self.profile.px4_modes:
            cm = int(m.custom_mode)
            main, sub = (cm >> 16) & 0xFF, (cm >> 24) & 0xFF
            if self.profile.px4_semantics:     # PX4 acknowledges SET_MODE as DO_SET_MODE (176)
                self._ack(m, M.MAV_CMD_DO_SET_MODE, self._px4_set_mode(main, sub))
                return
            self._ack(m, M.MAVLINK_MSG_ID_SET_MODE, self._request_px4_mode(main, sub))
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
        if result is None:                           # a handler that never answers (an autopilot dropping it)
            self.events[f"unanswered_command_{command}"] += 1
            self.command_log.append((round(self.state.t_s, 3), src, MAV_CMD_NAME.get(command, str(command)), None))
            return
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
        if self.profile.px4_semantics:
            return self._px4_arm_disarm(p, frame, extra)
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
            if self.state.t_s < self.profile.position_ready_s:
                self._statustext(M.MAV_SEVERITY_CRITICAL, "Arm: Need Position Estimate")
                return M.MAV_RESULT_FAILED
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
            if self.profile.ardupilot_texts:
                self._statustext(M.MAV_SEVERITY_INFO, "Arming motors")
            self._set_armed_view(True)
            self._home_event()
            return M.MAV_RESULT_ACCEPTED
        if p1 == 0.0:
            if not s.armed:
                return M.MAV_RESULT_ACCEPTED
            if s.airborne:
                self._statustext(M.MAV_SEVERITY_CRITICAL, "Disarm: vehicle is flying" + (" (force refused)" if force else ""))
                return M.MAV_RESULT_FAILED
            if self._land_pending and not force:       # the land detector: not landed yet (wind)
                self.denied["disarm_not_landed"] += 1
                return M.MAV_RESULT_FAILED
            if not self.vehicle.disarm():
                return M.MAV_RESULT_FAILED
            self._land_pending = False
            if self.profile.ardupilot_texts:
                self._statustext(M.MAV_SEVERITY_INFO, "Disarming motors")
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
        if self.profile.px4_semantics:
            return self._px4_takeoff_cmd(p, frame, extra)
        alt = p[6]
        if not math.isfinite(alt):
            return self._nan()
        if not (0.0 < alt <= 1000.0):
            return self._invalid()
        s = self.state
        if (self.profile.takeoff_any_mode and self.mode != GUIDED and not s.crashed and s.armed
                and not s.airborne):
            self._enter_mode(GUIDED)                   # PX4: NAV_TAKEOFF switches to AUTO.TAKEOFF itself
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
        if not _all_finite(p[0], p[1]):
            return self._nan()
        if not (int(p[0]) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED) or p[1] != int(p[1]) or not 0 <= p[1] < 256:
            return self._invalid()
        if self.profile.px4_modes:
            sub = p[2] if math.isfinite(p[2]) and p[2] == int(p[2]) and 0 <= p[2] < 256 else 0
            if self.profile.px4_semantics:
                return self._px4_set_mode(int(p[1]), int(sub))
            return self._request_px4_mode(int(p[1]), int(sub))
        return self._request_mode(int(p[1]))

    def _request_mode(self, mode: int) -> int:
        if mode not in MODE_NAMES:
            if mode in ARDUCOPTER_OTHER_MODES:
                return M.MAV_RESULT_UNSUPPORTED
            return self._invalid()
        if self.state.crashed:
            return M.MAV_RESULT_DENIED
        if mode == AUTO and not self._has_mission():
            self._statustext(M.MAV_SEVERITY_WARNING, "Mode change to AUTO failed: no mission")
            return M.MAV_RESULT_FAILED
        if mode != self.mode:              # as ArduPilot: the mode it is already in is not re-entered
            self._enter_mode(mode)
        return M.MAV_RESULT_ACCEPTED

    def _target_from(self, p, frame, *, int_frame: bool, default_frame: int,
                     any_alt: bool = False) -> tuple[float, float, float] | int:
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
            if not _all_finite(lat, lon, z):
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
        if not ((0.0 <= alt <= 1000.0) or any_alt) or math.hypot(n, e) > self.max_range_m:
            return self._invalid()
        return (float(n), float(e), float(alt))

    def _speed_from(self, v: float) -> None:
        if math.isfinite(v) and v > 0.0:
            self._speed = min(max(float(v), 0.5), self.vp.max_airspeed_m_s)

    def _cmd_reposition(self, p, frame, extra) -> int:
        if self.profile.px4_semantics:
            return self._px4_reposition(p, frame, extra)
        if frame is None and not self.profile.reposition_long:
            return M.MAV_RESULT_UNSUPPORTED            # ArduCopter: DO_REPOSITION only as COMMAND_INT
        tgt = self._target_from(p, frame, int_frame=frame is not None, default_frame=M.MAV_FRAME_GLOBAL)
        if isinstance(tgt, int):
            return tgt
        flags = p[1] if math.isfinite(p[1]) else 0.0
        s = self.state
        if s.crashed:
            return M.MAV_RESULT_DENIED
        if not s.airborne:
            if self.profile.reposition_on_ground_ok:
                return M.MAV_RESULT_ACCEPTED           # ArduCopter on the ground: accepted, nothing moves
            self._statustext(M.MAV_SEVERITY_WARNING, "Reposition: not flying")
            return M.MAV_RESULT_FAILED
        if self.mode != GUIDED:
            if not (int(flags) & M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE) and not self.profile.takeoff_any_mode:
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
        """DO_SET_HOME 179. ArduCopter (GCS_Common handle_command_do_set_home): param1 1, or COMMAND_INT x = y = 0,
        is "here"; param1 0 a point in the command's frame (COMMAND_LONG: GLOBAL, AMSL), any altitude (recorded:
        a point 100 m east ACCEPTED, altitude 0 AMSL ACCEPTED). PX4 (Commander, HomePosition::setManually):
        param5/6 latitude/longitude, param7 AMSL whatever the frame, DENIED without a global position; a
        manual home is never moved by PX4 itself again (landing, disarm). Both: allowed in flight."""
        if not math.isfinite(p[0]):
            return self._nan()
        s = self.state
        px4 = self.profile.px4_semantics
        here = p[0] == 1.0 or (not px4 and p[0] == 0.0 and p[4] == 0 and p[5] == 0)
        if px4 and s.t_s < self.profile.position_ready_s:
            return M.MAV_RESULT_DENIED            # no global position yet
        if here:
            self.home_ne = (s.n_m, s.e_m)
            self.home_alt_msl = self.origin.alt_msl_m
        elif p[0] == 0.0:
            tgt = self._target_from(p, frame, int_frame=frame is not None, default_frame=M.MAV_FRAME_GLOBAL,
                                    any_alt=True)      # neither autopilot checks the home's altitude
            if isinstance(tgt, int):
                return tgt
            if frame is not None and frame not in _AMSL_FRAMES and not px4:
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

    def _cmd_get_home_position(self, p, frame, extra) -> int:
        """MAV_CMD_GET_HOME_POSITION (410), ArduPilot: FAILED until home is known (the EKF origin)."""
        if self.profile.home_events and not self._origin_set:
            return M.MAV_RESULT_FAILED
        extra.append(lambda: self._send(self._home_position()))
        return M.MAV_RESULT_ACCEPTED

    def _on_request_data_stream(self, m) -> None:
        """REQUEST_DATA_STREAM (66), ArduPilot's legacy stream groups: start sets every member to the rate."""
        group = DATA_STREAM_GROUPS.get(int(m.req_stream_id))
        if group is None:
            self._reject("invalid_param")
            return
        rate = int(m.req_message_rate)
        for mid in group:
            st = self._streams.get(mid)
            if st is None:
                continue
            st.interval = 1.0 / rate if (m.start_stop and rate > 0) else None
            st.next_due = self.state.t_s
        self.events["request_data_stream"] += 1

    def _cmd_mission_start(self, p, frame, extra) -> int:
        first = p[0] if math.isfinite(p[0]) else 0.0
        if first != int(first) or first < 0:
            return self._invalid()
        if self.state.crashed:
            return M.MAV_RESULT_DENIED
        if not self._has_mission():
            return M.MAV_RESULT_FAILED
        if int(first) >= len(self.mission):
            return self._invalid()
        self.mission_current = max(int(first), self._first_item())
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
        if not _all_finite(mid, us):
            return self._nan()
        if mid != int(mid):
            return self._invalid()
        st = self._streams.get(int(mid))
        if st is None and self.profile.px4_semantics:
            # PX4: FAILED for what it has no stream of; other messages it has but sim_bridge does not build are
            # ACCEPTED and never sent (the conformance test lists them)
            return M.MAV_RESULT_FAILED if int(mid) in PX4_NO_STREAM else M.MAV_RESULT_ACCEPTED
        if st is None:
            if self.profile.deny_unknown_streams:     # ArduPilot: a message it has no sender for
                extra.append(lambda: self._statustext(M.MAV_SEVERITY_INFO, f"No ap_message for mavlink id ({int(mid)})"))
                return M.MAV_RESULT_DENIED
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
        if self.profile.px4_semantics and (mid == M.MAVLINK_MSG_ID_WIND or (
                mid == M.MAVLINK_MSG_ID_WIND_COV and not self._px4_wind_estimate())):
            return M.MAV_RESULT_DENIED                 # PX4: no WIND; WIND_COV only with a wind estimate
        if mid not in self._streams and mid not in (M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, MSG_STATUSTEXT):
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
