"""Telemetry streams and the messages the vehicle builds (HEARTBEAT, SYS_STATUS, HOME_POSITION, ...).

- HEARTBEAT: type MAV_TYPE_QUADROTOR (2), autopilot MAV_AUTOPILOT_ARDUPILOTMEGA (3), mavlink_version 3.
  ``base_mode`` as ArduCopter builds it: CUSTOM_MODE_ENABLED | STABILIZE_ENABLED | MANUAL_INPUT_ENABLED,
  plus GUIDED_ENABLED in AUTO, GUIDED, LOITER, RTL, plus SAFETY_ARMED when armed. ``custom_mode`` is the
  copter mode number. ``system_status``: STANDBY disarmed, ACTIVE armed, CRITICAL with the estimated
  state of charge below 15 %, EMERGENCY after a crash. 1 Hz in simulated time and never less than 1 Hz of
  wall time (an extra heartbeat also follows every mode or arming change).
- EXTENDED_SYS_STATE landed_state: ON_GROUND (also after a crash), TAKEOFF (climbing to a takeoff
  altitude), LANDING (any landing descent), IN_AIR; vtol_state UNDEFINED.
- Streams and their default rates in SIMULATED time (SET_MESSAGE_INTERVAL / REQUEST_MESSAGE act on them;
  intervals are simulated time, like SITL with a speedup): HEARTBEAT 1 Hz, SYS_STATUS 1, GPS_RAW_INT 2,
  ATTITUDE, GLOBAL_POSITION_INT, VFR_HUD, BATTERY_STATUS, WIND (168), WIND_COV (231) at the ``[telemetry]``
  rates of ``configs/sim.toml`` with their delays and noise (:mod:`sim_bridge.vehicle.telemetry` builds these
  records), HOME_POSITION 0.2 Hz, EXTENDED_SYS_STATE 1, MISSION_CURRENT 1. STATUSTEXT is sent on events
  (crash, landing, mission complete, refusals) and on request (REQUEST_MESSAGE 253: the rejection
  counters).
"""

from __future__ import annotations

import collections
import hashlib
import math
from typing import Callable

from sim_bridge.autopilot.common import (AUTO, LAND, M, MSG_STATUSTEXT, STABILIZE, _ADDRESS_REASONS,
                                         _FRAMING_REASONS, _GUIDED_FLAG_MODES, _SENSORS, _SIGNING_REASONS, _RequestedStream,
                                         _clamp_i16)
from sim_bridge.vehicle import telemetry as tlm

# SYS_STATUS sensor bits of the recorded ArduCopter 4.7 SITL (see StreamsMixin._arducopter_gcs)
_AP_PRESENT = 0x5371FC2F       # sensors, controls, motors, RC, GEOFENCE, AHRS, terrain, logging, battery, prearm
_AP_ENABLED = 0x52419C2F       # disarmed in STABILIZE before the AHRS is up: no geofence, no position control
_AP_HEALTH = 0x47519C2F        # the same, with GEOFENCE and PROXIMITY healthy
_AP_POS_CONTROL = M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL


class StreamsMixin:
    """Stream scheduling and message builders. Mixed into :class:`MavlinkVehicle`."""

    # ================================================================ streams
    def _make_streams(self) -> dict[int, _RequestedStream]:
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
        prof = self.profile
        if not prof.wind_msg:
            del d[M.MAVLINK_MSG_ID_WIND]
        if not prof.wind_cov_msg:
            del d[M.MAVLINK_MSG_ID_WIND_COV]
        if prof.sim_truth:                           # ArduPilot SITL's truth messages, 5 Hz when asked
            d[M.MAVLINK_MSG_ID_SIMSTATE] = 0.2
            d[M.MAVLINK_MSG_ID_SIM_STATE] = 0.2
        if prof.px4_semantics:                   # PX4's onboard link defaults (vehicle time), as recorded
            d.update({M.MAVLINK_MSG_ID_SYS_STATUS: 0.2, M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 0.2,
                      M.MAVLINK_MSG_ID_GPS_RAW_INT: 0.125, M.MAVLINK_MSG_ID_VFR_HUD: 0.1,
                      M.MAVLINK_MSG_ID_BATTERY_STATUS: 2.0, M.MAVLINK_MSG_ID_HOME_POSITION: 2.0,
                      M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.02, M.MAVLINK_MSG_ID_ATTITUDE: 0.01,
                      M.MAVLINK_MSG_ID_WIND_COV: 0.5, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1.0 / 30.0})
            d[M.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT] = None    # PX4: only when requested, only while armed
        if not prof.streams_by_default:          # ArduPilot: nothing until requested; HEARTBEAT always
            return {k: _RequestedStream(v if k == M.MAVLINK_MSG_ID_HEARTBEAT else None, v, 0.0) for k, v in d.items()}
        return {k: _RequestedStream(v, v, 0.0) for k, v in d.items()}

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
            M.MAVLINK_MSG_ID_HOME_POSITION: lambda t: (self._send(self._home_position())
                                                       if t + 1e-9 >= self.profile.home_from_s else None),
            M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: lambda t: self._send(
                self._mav.extended_sys_state_encode(M.MAV_VTOL_STATE_UNDEFINED, self.landed_state)),
            M.MAVLINK_MSG_ID_MISSION_CURRENT: lambda t: self._send_mission_current(),
            M.MAVLINK_MSG_ID_SIMSTATE: lambda t: self._send(self._simstate()),
            M.MAVLINK_MSG_ID_SIM_STATE: lambda t: self._send(self._sim_state()),
            M.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT: self._build_position_target,
            M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._build_local_position,
        }

    # ArduPilot SITL's truth (no noise, no delay): attitude, body specific force and rates, position, velocity
    def _truth_imu(self) -> tuple[float, float, float]:
        """Specific force in the body frame (m/s^2): R^T (a_ned - g_ned), a_ned from the last physics step."""
        s = self.state
        an, ae, ad = self._acc_ned
        fn, fe, fd = an, ae, ad - 9.80665
        cr, sr = math.cos(s.roll_rad), math.sin(s.roll_rad)
        cp, sp = math.cos(s.pitch_rad), math.sin(s.pitch_rad)
        cy, sy = math.cos(s.yaw_rad), math.sin(s.yaw_rad)
        x = cp * cy * fn + cp * sy * fe - sp * fd
        y = (sr * sp * cy - cr * sy) * fn + (sr * sp * sy + cr * cy) * fe + sr * cp * fd
        z = (cr * sp * cy + sr * sy) * fn + (cr * sp * sy - sr * cy) * fe + cr * cp * fd
        return x, y, z

    def _simstate(self):
        s = self.state
        lat, lon = self.origin.ne_to_latlon(s.n_m, s.e_m)
        ax, ay, az = self._truth_imu()
        return self._mav.simstate_encode(s.roll_rad, s.pitch_rad, s.yaw_rad, ax, ay, az, s.rollspeed_rad_s,
                                         s.pitchspeed_rad_s, s.yawspeed_rad_s, int(round(lat * 1e7)),
                                         int(round(lon * 1e7)))

    def _sim_state(self):
        s = self.state
        lat, lon = self.origin.ne_to_latlon(s.n_m, s.e_m)
        ax, ay, az = self._truth_imu()
        hr, hp, hy = s.roll_rad / 2, s.pitch_rad / 2, s.yaw_rad / 2
        cr, sr, cp, sp, cy, sy = math.cos(hr), math.sin(hr), math.cos(hp), math.sin(hp), math.cos(hy), math.sin(hy)
        q = (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
             cr * cp * sy - sr * sp * cy)
        return self._mav.sim_state_encode(*q, s.roll_rad, s.pitch_rad, s.yaw_rad, ax, ay, az, s.rollspeed_rad_s,
                                          s.pitchspeed_rad_s, s.yawspeed_rad_s, lat, lon,
                                          self.origin.alt_msl_m + s.alt_m, 0.0, 0.0, s.vn_m_s, s.ve_m_s, -s.vu_m_s,
                                          int(round(lat * 1e7)), int(round(lon * 1e7)))

    # delayed telemetry records from sim_bridge.vehicle.telemetry (queued until t + the stream's delay)
    def _queue(self, rec) -> None:
        self._pending.append((rec.available_t_s, rec))

    def _px4_no_position(self) -> bool:
        """PX4: no attitude or global position before the estimator has one (34.6 s after boot)."""
        return self.profile.px4_semantics and self.state.t_s < self.profile.position_ready_s

    def _px4_wind_estimate(self) -> bool:
        """PX4 has a wind estimate (WIND_COV flows) once airborne with EKF2_DRAG_CTRL 1 (none by default)."""
        p = self._params.get("EKF2_DRAG_CTRL")
        return p is not None and int(p.value) == 1 and self.events["takeoff"] > 0

    def _build_position_target(self, t: float) -> None:
        """POSITION_TARGET_GLOBAL_INT (PX4, while armed): the current target, frame GLOBAL_INT, alt AMSL, the
        commanded speed (vx; not the tilt-limited speed flown)."""
        s = self.state
        if not s.armed:
            return
        c = self._last_step_cmd
        n, e = c.target_ne_m if c is not None and c.target_ne_m is not None else (s.n_m, s.e_m)
        alt = c.target_alt_m if c is not None and c.target_alt_m is not None else s.alt_m
        amsl = self.origin.alt_msl_m + alt
        shown = getattr(self, "_px4_target_amsl", None)
        if shown is not None and c is not None and (c is shown[0] or c == shown[0]):
            amsl = shown[1]                          # the reposition's z, also when below the ground
        lat, lon = self.origin.ne_to_latlon(n, e)
        self._send(self._mav.position_target_global_int_encode(
            int(t * 1e3), M.MAV_FRAME_GLOBAL_INT, 0, int(round(lat * 1e7)), int(round(lon * 1e7)),
            float(amsl), float(self._commanded_speed()), 0.0, 0.0, math.nan, math.nan, math.nan,
            math.nan, 0.0))

    def _build_local_position(self, t: float) -> None:
        s = self.state
        self._send(self._mav.local_position_ned_encode(int(t * 1e3), s.n_m, s.e_m, -s.alt_m, s.vn_m_s, s.ve_m_s,
                                                       -s.vu_m_s))

    def _build_attitude(self, t: float) -> None:
        if self._px4_no_position():
            return
        self._queue(tlm.make_attitude(self.state, t, self.tp.attitude_delay_s, self._noise["att"].row()))

    def _build_position(self, t: float) -> None:
        if self._px4_no_position():
            return
        self._queue(tlm.make_global_position_int(self.state, t, self.tp.position_delay_s, self._noise["pos"].row(),
                                                 self.origin))

    def _wind_est(self, z=(0.0, 0.0)) -> tuple[float, float]:
        return self._synth.wind_estimate_ne_m_s(z)

    def _build_vfr_hud(self, t: float) -> None:
        z = self._noise["vfr"].row()
        self._queue(tlm.make_vfr_hud(self.state, t, self.tp.vfr_hud_delay_s, z, self.origin, self._wind_est(z[4:6])))

    def _build_battery(self, t: float) -> None:
        self._queue(tlm.make_battery_status(self.state, t, self.tp.battery_delay_s, self._noise["bat"].row(),
                                            self.cfg.battery.cells, px4=self.profile.px4_semantics))

    def _build_wind(self, t: float) -> None:
        if self.state.t_s < self.profile.position_ready_s:
            return                                   # ArduPilot: no WIND before the EKF uses GPS (41 s)
        if self.profile.wind_zero_on_ground and not self.state.airborne:
            self._send(self._mav.wind_encode(-180.0, 0.0, 0.0))    # ArduCopter on the ground: not an estimate
            return
        self._queue(tlm.make_wind(t, self.tp.wind_delay_s, self._wind_est(self._noise["wind"].row()),
                                  self.tp.ardupilot_signed_direction))

    def _build_wind_cov(self, t: float) -> None:
        if self.profile.px4_semantics and not self._px4_wind_estimate():
            return                                   # PX4: no WIND_COV without a wind estimate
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
        if self.profile.px4_semantics:
            return self._px4_base_mode()
        b = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED | M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if self.mode in _GUIDED_FLAG_MODES or (self.mode == LAND and self.profile.guided_flag_land):
            b |= M.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.state.armed:
            b |= M.MAV_MODE_FLAG_SAFETY_ARMED
        return b

    def _system_status(self) -> int:
        if self.profile.px4_semantics:
            return self._px4_system_status()
        s = self.state
        if s.crashed:
            return M.MAV_STATE_EMERGENCY
        if s.t_s < self.profile.boot_s:
            return M.MAV_STATE_BOOT
        if s.armed and s.soc_est < 0.15:
            return M.MAV_STATE_CRITICAL
        if s.armed and not s.airborne and self.profile.standby_armed_on_ground:
            return M.MAV_STATE_STANDBY
        return M.MAV_STATE_ACTIVE if s.armed else M.MAV_STATE_STANDBY

    def _send_heartbeat(self) -> None:
        self._last_hb_wall = self._wall
        self._send(self._mav.heartbeat_encode(M.MAV_TYPE_QUADROTOR, self.profile.autopilot, self._base_mode(),
                                              self._wire_mode(), self._system_status(), 3))

    def _arducopter_gcs(self) -> tuple[int, int, int]:
        """SYS_STATUS (present, enabled, health) as the recorded ArduCopter 4.7 SITL sends them.

        Recorded (companion-refusals, -turbulent-wind8, -request-data-stream): present 0x5371fc2f; enabled
        0x52419c2f + AHRS from about 3 s after the EKF origin, + Z/XY position control in the modes that use
        it, + LOGGING while armed and 15 s after; health 0x47519c2f (the geofence HEALTHY although not enabled: a ground
        station reads a missing health bit as a breach) + AHRS, the enabled controls, PREARM_CHECK from
        about 4 s after the origin unless a position mode waits for the EKF to use GPS.
        """
        s, prof = self.state, self.profile
        t_origin = prof.origin_set_s if prof.home_events else 0.0
        enabled, health = _AP_ENABLED, _AP_HEALTH
        if s.t_s >= t_origin + 3.0:
            enabled |= M.MAV_SYS_STATUS_AHRS
            health |= M.MAV_SYS_STATUS_AHRS
        if self.mode != STABILIZE:
            enabled |= _AP_POS_CONTROL
            health |= _AP_POS_CONTROL
        if s.armed:                                  # logging: while armed and 15 s after the disarm, as recorded
            self._ap_logging_until_s = s.t_s + 15.0
        if s.t_s < getattr(self, "_ap_logging_until_s", -1.0):
            enabled |= M.MAV_SYS_STATUS_LOGGING
        if s.crashed:
            health &= ~M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
        needs_gps = self.mode != STABILIZE and s.t_s < prof.position_ready_s
        if not s.crashed and s.soc_est >= 0.05 and s.t_s >= t_origin + 4.0 and not needs_gps:
            health |= M.MAV_SYS_STATUS_PREARM_CHECK
        return _AP_PRESENT, enabled, health

    def _sys_status(self):
        s = self.state
        r = self.rejected
        health = _SENSORS if not s.crashed else _SENSORS & ~M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
        if not s.crashed and s.soc_est >= 0.05:
            health |= M.MAV_SYS_STATUS_PREARM_CHECK
        present = enabled = _SENSORS | M.MAV_SYS_STATUS_PREARM_CHECK
        if self.profile.arducopter_gcs:
            present, enabled, health = self._arducopter_gcs()

        def c16(keys) -> int:
            return min(sum(r[k] for k in keys), 65535)

        return self._mav.sys_status_encode(
            present, enabled, health, 0, min(max(int(round(s.voltage_v * 1000)), 0), 65534),
            -100 if self.profile.px4_semantics else _clamp_i16(s.current_a * 100.0), max(min(int(round(s.soc_est * 100)), 100), 0), 0,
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
                                              -(self.home_alt_msl - self.origin.alt_msl_m),
                                              [math.nan] * 4 if self.profile.home_q_nan else [1.0, 0.0, 0.0, 0.0],
                                              0.0, 0.0, 0.0, int(self.state.t_s * 1e6))

    def _autopilot_version(self):
        uid2 = list(hashlib.sha256(f"ewr-sim-{self.sysid}".encode()).digest()[:18])
        prof = self.profile
        return self._mav.autopilot_version_encode(prof.capabilities, prof.flight_sw_version, 0, 0, 0, list(b"ewrsim\0\0"),
                                                  [0] * 8, [0] * 8, 0x1209, 0x5741, self.sysid, uid2)

    def _send_mission_current(self) -> None:
        n = len(self.mission)
        seq = min(self.mission_current, max(n - 1, 0))
        self._send(self._mav.mission_current_encode(seq, n, self.mission_state, 1 if self.mode == AUTO else 2))

    def _profile_events(self) -> None:
        """Events of the profile that are not streams: the EKF origin (ArduPilot), vehicle-initiated TIMESYNC."""
        prof = self.profile
        t = self.state.t_s
        if prof.home_events and not self._origin_set and t + 1e-9 >= prof.origin_set_s:
            self._origin_set = True
            lat, lon = self.origin.ne_to_latlon(0.0, 0.0)
            self._send(self._mav.gps_global_origin_encode(int(round(lat * 1e7)), int(round(lon * 1e7)),
                                                          int(round(self.origin.alt_msl_m * 1000)), int(t * 1e6)))
            self._send(self._home_position())
            if prof.ardupilot_texts:
                self._statustext(M.MAV_SEVERITY_INFO, "EKF3 IMU0 origin set")
        if prof.stat_runtime_period_s is not None and t + 1e-9 >= self._next_stat_runtime_t:
            self._next_stat_runtime_t += prof.stat_runtime_period_s
            if t > 1.0:                              # the first save is one period after boot
                p = self._params["STAT_RUNTIME"]
                p.value = float(round(t))
                self._send_param(p, 65535)
        if prof.timesync_period_s is not None and t + 1e-9 >= self._next_timesync_t:
            self._next_timesync_t = t + prof.timesync_period_s
            self._send(self._mav.timesync_encode(0, int(t * 1e9)))

    def _home_event(self) -> None:
        """Home changed: ArduPilot sends HOME_POSITION at once."""
        if self.profile.home_events:
            self._send(self._home_position())

    def _send_counters(self) -> None:
        self._statustext(M.MAV_SEVERITY_INFO, "EWR " + self.rejection_report())

