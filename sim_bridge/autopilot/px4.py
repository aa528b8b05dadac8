"""The ``px4`` profile's commands and events: PX4 v1.15.4 (SIH quadrotor) as recorded in
``../shared/data/px4-sitl/`` (README there, row by row; held to it by
``tests/sim_bridge/autopilot/test_conformance_px4.py``).

- Readiness: HEARTBEAT system_status UNINIT (never BOOT) until the estimator has a position
  (``position_ready_s`` 34.6 s); no GLOBAL_POSITION_INT / ATTITUDE before; ARM then TEMPORARILY_REJECTED with
  EVENT commander_arm_denied_resolve_failures.
- ARM: ACCEPTED, EVENT commander_armed_by (4, external command); in AUTO/TAKEOFF (a takeoff that never climbed
  leaves the mode there) the copter takes off by itself to MIS_TAKEOFF_ALT (EVENT "Using default takeoff altitude").
  DISARM in the air: TEMPORARILY_REJECTED, EVENT commander_disarm_denied_not_landed.
- NAV_TAKEOFF: always ACCEPTED, in any state (disarmed: the mode becomes AUTO/TAKEOFF, nothing moves). param7 is
  AMSL (NaN: MIS_TAKEOFF_ALT above home); param5/6 are latitude/longitude (NaN = here: 0, 0 is a real point
  thousands of km away, and that takeoff never starts, silently). A target at or below the current altitude:
  EVENT navigator_takeoff_already_higher and no climb. Either way the armed copter is disarmed COM_DISARM_PRFLT
  (10 s) after arming (EVENT commander_disarmed_by 7) and the mode stays AUTO/TAKEOFF. At the target: Hold.
- DO_REPOSITION (COMMAND_INT in any frame, or COMMAND_LONG): z is AMSL whatever the frame (a relative 30 is 30 m
  AMSL: the copter descends toward the ground, the target clamped at the ground); param2 bit 0 (change mode)
  missing: UNSUPPORTED, and flown anyway; on the ground: ACCEPTED, nothing moves.
- DO_SET_MODE / SET_MODE: main 4 sub 0 (what an ArduPilot client sends as GUIDED) is AUTO/MISSION: ACCEPTED on the
  ground even without a mission, TEMPORARILY_REJECTED in the air without one; main 6 (OFFBOARD): ACCEPTED on the
  ground, TEMPORARILY_REJECTED in the air; SET_MODE with main mode 0: ACCEPTED, nothing changes.
- Landing: "Landing detected" (EVENT) at touchdown, disarmed COM_DISARM_LAND (``disarm_land_s`` 2 s) later
  (EVENT commander_disarmed_by 6), the mode back to Hold. While disarmed HOME_POSITION follows the vehicle (so
  home moves to every landing point); it is re-set at arming.
- RTL: climbs to RTL_RETURN_ALT (30 m) if lower, returns at MPC_XY_CRUISE, lands at home; the mode stays AUTO/RTL.
- Speed: the airframe is tilt-limited to ``max_speed_m_s`` (10 m/s): a faster DO_CHANGE_SPEED is accepted and
  shown in POSITION_TARGET_GLOBAL_INT, but not flown. Entering Hold (the end of a takeoff, DO_SET_MODE, a
  DO_REPOSITION from another mode) resets the speed to MPC_XY_CRUISE (PX4's Loiter::on_activation
  reset_cruising_speed), and so does a DO_REPOSITION with param1 -1 sent during the takeoff; a DO_REPOSITION
  param1 > 0 sets the leg's speed (navigator_main.cpp).
- SET_MESSAGE_INTERVAL: ACCEPTED for every message PX4 has (WIND_COV included, which flows only with a wind
  estimate: EKF2_DRAG_CTRL 1 and airborne), FAILED for WIND (168) and UTM_GLOBAL_POSITION (340);
  REQUEST_MESSAGE 168 DENIED, 231 DENIED without a wind estimate.
"""

from __future__ import annotations

import math

from sim_bridge.autopilot.common import AUTO, GUIDED, LAND, LOITER, RTL, STABILIZE, M, _all_finite
from sim_bridge.vehicle.physics import Command

EV_ARM_DENIED, EV_ARMED_BY, EV_DISARMED_BY, EV_DISARM_DENIED = 16910493, 26266355, 32794487, 25868725
EV_TAKEOFF_HIGHER, EV_TAKEOFF_DETECTED, EV_LANDING_DETECTED, EV_DEFAULT_TAKEOFF = 19098816, 21054825, 26622124, 20656071
REASON_EXTERNAL, REASON_LANDING, REASON_PREFLIGHT = 4, 6, 7
PX4_NO_STREAM = frozenset({M.MAVLINK_MSG_ID_WIND, 340})     # SET_MESSAGE_INTERVAL: FAILED
TEMP_REJECTED = M.MAV_RESULT_TEMPORARILY_REJECTED


class Px4Mixin:
    """PX4 v1.15.4 command semantics for the ``px4`` profile. Mixed into :class:`MavlinkVehicle`."""

    def _px4_home_alt(self) -> float:
        return self.home_alt_msl

    # ---- arming
    def _px4_arm_disarm(self, p, frame, extra) -> int:
        p1 = p[0]
        if not math.isfinite(p1):
            return self._nan()
        s = self.state
        if p1 == 1.0:
            if s.armed:
                return M.MAV_RESULT_ACCEPTED
            if s.crashed or s.t_s < self.profile.position_ready_s:
                self._event(EV_ARM_DENIED)
                self._statustext(M.MAV_SEVERITY_CRITICAL, "Arming denied: Resolve system health failures first")
                return TEMP_REJECTED
            if not self.vehicle.arm():
                return M.MAV_RESULT_FAILED
            if not self._home_locked:
                self.home_ne = (s.n_m, s.e_m)
            self._armed_idle_t = s.t_s
            self._event(EV_ARMED_BY, (REASON_EXTERNAL,))
            self._statustext(M.MAV_SEVERITY_INFO, "Armed by external command")
            self._set_armed_view(True)
            if self._px4_takeoff and self.mode == GUIDED:     # armed in AUTO/TAKEOFF: it takes off by itself
                alt = self._params["MIS_TAKEOFF_ALT"].value
                self._event(EV_DEFAULT_TAKEOFF, tuple(bytearray(__import__("struct").pack("<f", alt))))
                self._guided_cmd = Command(target_ne_m=(s.n_m, s.e_m), target_alt_m=float(alt))
                self._takeoff_alt = float(alt)
            return M.MAV_RESULT_ACCEPTED
        if p1 == 0.0:
            if not s.armed:
                return M.MAV_RESULT_ACCEPTED
            if s.airborne:
                self._event(EV_DISARM_DENIED)
                self._statustext(M.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")
                return TEMP_REJECTED
            return self._px4_disarm(REASON_EXTERNAL)
        return self._invalid()

    def _px4_disarm(self, reason: int) -> int:
        if not self.vehicle.disarm():
            return M.MAV_RESULT_FAILED
        self._px4_disarm_at = None
        self._event(EV_DISARMED_BY, (reason,))
        self._statustext(M.MAV_SEVERITY_INFO, {REASON_LANDING: "Disarmed by landing",
                                              REASON_PREFLIGHT: "Disarmed by auto preflight disarming"}.get(
            reason, "Disarmed by external command"))
        self._set_armed_view(False)
        if reason == REASON_LANDING and self.mode in (LAND, RTL):    # after a landing: back to Hold
            self._enter_mode(LOITER)
        return M.MAV_RESULT_ACCEPTED

    # ---- takeoff
    def _px4_takeoff_cmd(self, p, frame, extra) -> int:
        s = self.state
        lat, lon, alt_msl = p[4], p[5], p[6]
        if frame is not None:                      # COMMAND_INT: x, y degE7
            lat = math.nan if lat == 0x7FFFFFFF else lat * 1e-7
            lon = math.nan if lon == 0x7FFFFFFF else lon * 1e-7
        if not math.isfinite(alt_msl):
            alt_msl = self._px4_home_alt() + self._params["MIS_TAKEOFF_ALT"].value
        if s.crashed:
            return M.MAV_RESULT_ACCEPTED
        if self.mode != GUIDED:
            self._enter_mode(GUIDED)
        self._px4_takeoff = True
        self._send_heartbeat()
        if not s.armed:
            self._guided_cmd = None
            self._takeoff_alt = None
            return M.MAV_RESULT_ACCEPTED           # AUTO/TAKEOFF, nothing moves
        alt_rel = float(alt_msl) - self.origin.alt_msl_m
        here_amsl = self.origin.alt_msl_m + s.alt_m
        if alt_msl <= here_amsl + 0.1:
            self._event(EV_TAKEOFF_HIGHER, log_levels=0x63)
            self._statustext(M.MAV_SEVERITY_CRITICAL, "Already higher than takeoff altitude")
            if not s.airborne:
                self._guided_cmd = None
                self._takeoff_alt = None
            return M.MAV_RESULT_ACCEPTED
        if _all_finite(lat, lon):
            n, e = self.origin.latlon_to_ne(lat, lon)
            if math.hypot(n - s.n_m, e - s.e_m) > self.max_range_m:   # (0, 0): never starts, nothing said
                if not s.airborne:
                    self._guided_cmd = None
                    self._takeoff_alt = None
                return M.MAV_RESULT_ACCEPTED
        self._guided_cmd = Command(target_ne_m=(s.n_m, s.e_m), target_alt_m=alt_rel)
        self._takeoff_alt = alt_rel
        return M.MAV_RESULT_ACCEPTED

    # ---- reposition
    def _px4_reposition(self, p, frame, extra) -> int:
        s = self.state
        if frame is None:
            lat, lon, z = p[4], p[5], p[6]
        else:
            lat = math.nan if p[4] == 0x7FFFFFFF else p[4] * 1e-7
            lon = math.nan if p[5] == 0x7FFFFFFF else p[5] * 1e-7
            z = p[6]
        if not math.isfinite(z):
            z = self.origin.alt_msl_m + s.alt_m
        if _all_finite(lat, lon):
            if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
                return self._invalid()
            n, e = self.origin.latlon_to_ne(lat, lon)
        else:
            n, e = s.n_m, s.e_m
        if math.hypot(n, e) > self.max_range_m:
            return self._invalid()
        flags = int(p[1]) if math.isfinite(p[1]) else 0
        result = M.MAV_RESULT_ACCEPTED if flags & M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE else M.MAV_RESULT_UNSUPPORTED
        if s.crashed or not s.airborne:
            return result                          # on the ground: nothing moves
        alt = max(float(z) - self.origin.alt_msl_m, 0.0)    # the frame is ignored: z is AMSL (clamped at the ground)
        if self._px4_takeoff and not (math.isfinite(p[0]) and p[0] > 0.0):
            self._speed = None                     # param1 -1 from another mode than Hold: MPC_XY_CRUISE
        if self.mode != GUIDED:
            self._enter_mode(GUIDED)               # entering Hold resets the speed (Loiter::on_activation)
        self._px4_takeoff = False
        self._speed_from(p[0])                     # param1 > 0: this leg's speed
        self._takeoff_alt = None
        self._guided_cmd = Command(target_ne_m=(float(n), float(e)), target_alt_m=alt,
                                   airspeed_m_s=self._cruise_speed())
        self._px4_target_amsl = (self._guided_cmd, float(z))     # POSITION_TARGET_GLOBAL_INT shows z as sent
        self._send_heartbeat()
        return result                              # UNSUPPORTED without the flag: flown anyway

    # ---- modes
    def _px4_set_mode(self, main: int, sub: int) -> int:
        s = self.state
        if main == 0:
            return M.MAV_RESULT_ACCEPTED           # SET_MODE custom_mode 4 (main bits 0): nothing changes
        if main == 4 and sub in (0, 4):            # AUTO/MISSION (an ArduPilot client's GUIDED = 4)
            if s.airborne and not self._has_mission():
                return TEMP_REJECTED
            self._px4_offboard = False
            if self.mode != AUTO:
                self._enter_mode(AUTO)
            return M.MAV_RESULT_ACCEPTED
        if main == 6:                              # OFFBOARD
            if s.airborne:
                return TEMP_REJECTED
            self._enter_mode(LOITER)
            self._px4_offboard = True
            self._send_heartbeat()
            return M.MAV_RESULT_ACCEPTED
        self._px4_offboard = False
        return self._request_px4_mode(main, sub)

    # ---- per-step behaviour
    def _px4_after_touchdown(self, s2) -> None:
        """Touchdown: "Landing detected"; the truth disarmed, PX4 stays armed COM_DISARM_LAND longer."""
        self._event(EV_LANDING_DETECTED)
        self._statustext(M.MAV_SEVERITY_INFO, "Landing detected")
        if self.profile.disarm_land_s > 0 and self.vehicle.arm():
            self.state = s2._replace(armed=True)
            self._px4_disarm_at = s2.t_s + self.profile.disarm_land_s
        else:
            self._px4_disarm(REASON_LANDING)

    def _px4_step(self, s, s2) -> None:
        """Every physics step: the delayed disarm after landing, home following the vehicle while disarmed."""
        if self._px4_disarm_at is not None and s2.t_s + 1e-9 >= self._px4_disarm_at:
            self._px4_disarm_at = None
            if s2.armed and not s2.airborne:
                self._px4_disarm(REASON_LANDING)
        if not s2.armed and not self._home_locked:
            self.home_ne = (s2.n_m, s2.e_m)
        if s2.airborne and not s.airborne:
            self._event(EV_TAKEOFF_DETECTED)
            self._statustext(M.MAV_SEVERITY_INFO, "Takeoff detected")

    def _px4_wire_mode(self) -> int | None:
        if self._px4_offboard and self.mode == LOITER:
            return 6 << 16
        if self._px4_takeoff and self.mode == GUIDED:
            return (4 << 16) | (2 << 24)
        return None

    def _px4_base_mode(self) -> int:
        if self.mode == STABILIZE:
            b = 81
        elif self._px4_offboard and self.mode == LOITER:
            b = 1
        else:
            b = 29
        return b | (M.MAV_MODE_FLAG_SAFETY_ARMED if self.state.armed else 0)

    def _px4_system_status(self) -> int:
        s = self.state
        if s.crashed:
            return M.MAV_STATE_EMERGENCY
        if s.t_s < self.profile.position_ready_s:
            return M.MAV_STATE_UNINIT
        if s.armed:
            return M.MAV_STATE_ACTIVE
        if self.mode == STABILIZE or self._px4_offboard or (self.mode == AUTO and not self._has_mission()):
            return M.MAV_STATE_UNINIT              # a pre-flight check fails in this mode (no RC, no setpoints)
        return M.MAV_STATE_STANDBY
