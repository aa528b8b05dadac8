"""Modes and guidance: entering a mode, RTL's phases, the command the physics flies, PX4's mode numbers.

- Custom modes (ArduCopter numbers; the ``px4`` profile maps them to PX4's main/sub modes on the wire:
  STABILIZE = POSCTL, GUIDED and LOITER = AUTO.LOITER, GUIDED while taking off = AUTO.TAKEOFF, AUTO =
  AUTO.MISSION, RTL = AUTO.RTL, LAND = AUTO.LAND). Entering GUIDED in the air holds where it is; RTL climbs
  to RTL_ALT if lower, flies home at RTL_SPEED (0 = WPNAV_SPEED) and lands; LAND lands where it was entered.
- The cruise speed is DO_CHANGE_SPEED's (or a reposition's) when set, else WPNAV_SPEED; a change applies to
  the guided target and the mission item being flown at once.
"""

from __future__ import annotations

import dataclasses
import math

from sim_bridge.autopilot.common import AUTO, GUIDED, LAND, LOITER, RTL, STABILIZE, M, _GROUND
from sim_bridge.autopilot.profiles import (PX4_AUTO_LAND, PX4_AUTO_LOITER, PX4_AUTO_MISSION, PX4_AUTO_RTL,
                                           PX4_AUTO_TAKEOFF, PX4_MAIN_AUTO, PX4_MAIN_POSCTL, px4_custom_mode)
from sim_bridge.vehicle.physics import Command, VehicleState


class ModesMixin:
    """Mode entry, RTL, guidance and PX4 mode numbers. Mixed into :class:`MavlinkVehicle`."""

    def _request_px4_mode(self, main: int, sub: int) -> int:
        """PX4 main/sub mode -> our mode (hold and guided are both AUTO.LOITER); other PX4 modes UNSUPPORTED."""
        if main == PX4_MAIN_POSCTL:
            return self._request_mode(STABILIZE)
        if main == PX4_MAIN_AUTO:
            mode = {PX4_AUTO_LOITER: LOITER, PX4_AUTO_MISSION: AUTO, PX4_AUTO_RTL: RTL, PX4_AUTO_LAND: LAND}.get(sub)
            if mode is not None:
                return self._request_mode(mode)
            return M.MAV_RESULT_UNSUPPORTED if 1 <= sub <= 9 else self._invalid()
        return M.MAV_RESULT_UNSUPPORTED if 1 <= main <= 8 else self._invalid()

    def _wire_mode(self) -> int:
        """HEARTBEAT.custom_mode: the ArduCopter mode number, or PX4's main/sub encoding."""
        if not self.profile.px4_modes:
            return self.mode
        if self.profile.px4_semantics:
            w = self._px4_wire_mode()
            if w is not None:
                return w
        mode = self.mode
        if mode == STABILIZE:
            return px4_custom_mode(PX4_MAIN_POSCTL)
        if mode == GUIDED and self._takeoff_alt is not None:
            return px4_custom_mode(PX4_MAIN_AUTO, PX4_AUTO_TAKEOFF)
        sub = {AUTO: PX4_AUTO_MISSION, RTL: PX4_AUTO_RTL, LAND: PX4_AUTO_LAND}.get(mode, PX4_AUTO_LOITER)
        return px4_custom_mode(PX4_MAIN_AUTO, sub)

    # ================================================================ modes and guidance
    def _cruise_speed(self) -> float:
        """The speed the vehicle flies: DO_CHANGE_SPEED's, else WPNAV_SPEED (PX4: MPC_XY_CRUISE), within the
        airframe's tilt limit (``max_speed_m_s``; the commanded value is still what a client sees as the target)."""
        v = self._commanded_speed()
        lim = self.profile.max_speed_m_s
        return v if lim is None else min(v, lim)

    def _commanded_speed(self) -> float:
        if self._speed is not None:
            return self._speed
        if self.profile.px4_semantics:
            return self._params["MPC_XY_CRUISE"].value
        return self._params["WPNAV_SPEED"].value / 100.0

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
        self._px4_takeoff = False
        self._px4_offboard = False
        if prev == AUTO and mode != AUTO and self.mission_state == M.MISSION_STATE_ACTIVE:
            self.mission_state = M.MISSION_STATE_PAUSED
        self.mode = mode
        self._takeoff_alt = None if mode != GUIDED or prev != GUIDED else self._takeoff_alt
        if mode != GUIDED:
            self._guided_cmd = None
        if mode == GUIDED and prev != GUIDED:
            self._guided_cmd = self._hold_here() if s.airborne else None
            if self.profile.px4_semantics:      # PX4 entering Hold: the speed back to MPC_XY_CRUISE
                self._speed = None
        self._hold_cmd = self._hold_here() if s.airborne else None
        # LAND descends where it is while holding that point as well as it can (ArduCopter: in a wind it
        # cannot hold against it drifts on the way down); a target would first be flown to, then descended on
        self._land_cmd = Command(target_ne_m=None, land=True) if mode == LAND else None
        self._rtl = None
        if mode == RTL:
            self._rtl = self._rtl_start()
        if mode == AUTO:
            if self.mission_state == M.MISSION_STATE_COMPLETE or self.mission_current >= len(self.mission):
                self.mission_current = 0
            self.mission_current = max(self.mission_current, self._first_item())
            self._reset_item()
            if self.mission:
                self.mission_state = M.MISSION_STATE_ACTIVE
            self._send_mission_current()
        self._send_heartbeat()

    def _rtl_start(self) -> dict:
        s = self.state
        if self.profile.px4_semantics:
            rtl_alt = max(self._params["RTL_RETURN_ALT"].value, s.alt_m)
        else:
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
            if self.profile.px4_semantics:          # PX4 returns at MPC_XY_CRUISE, not the last leg's speed
                sp = min(self._params["MPC_XY_CRUISE"].value, self.profile.max_speed_m_s or math.inf)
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
                self._land_cmd = Command(target_ne_m=None, land=True)
            return self._land_cmd
        if self._hold_cmd is None:
            self._hold_cmd = self._hold_here()
        return self._hold_cmd

