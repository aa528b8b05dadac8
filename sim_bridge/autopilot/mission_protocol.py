"""The mission protocol (upload, download, clear, set current) and mission execution in AUTO.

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
"""

from __future__ import annotations

import dataclasses
import math
import struct

from sim_bridge.autopilot.common import (AUTO, DO_CHANGE_SPEED, LOITER, M, NAV_DELAY, NAV_LAND, NAV_RTL, NAV_TAKEOFF,
                                         NAV_LOITER_TIME, NAV_LOITER_UNLIM, NAV_WAYPOINT, _AMSL_FRAMES, _GLOBAL_FRAMES,
                                         _GROUND, _LATLON_ZERO_IS_HERE, _NAV_POSITIONAL, _NAV_SUPPORTED, _REL_FRAMES,
                                         _all_finite)
from sim_bridge.vehicle.physics import Command, VehicleState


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




class _ItemError(Exception):
    def __init__(self, result: int, reason: str = "invalid_param"):
        super().__init__(result)
        self.result = result
        self.reason = reason



class MissionMixin:
    """Mission storage, transfer protocol and execution. Mixed into :class:`MavlinkVehicle`."""

    # ================================================================ mission protocol
    def _mission_ack(self, dst: tuple[int, int], result: int, mission_type: int = 0) -> None:
        self._send(self._mav.mission_ack_encode(dst[0], dst[1], result, mission_type))

    def _first_item(self) -> int:
        """The first item AUTO flies: 1 when item 0 is ArduPilot's home item, else 0."""
        return 1 if self.profile.home_item and len(self.mission) > 1 else 0

    def _has_mission(self) -> bool:
        """A mission AUTO can fly (ArduPilot: more than the home item)."""
        return len(self.mission) > (1 if self.profile.home_item else 0)

    def _request_item(self, up: _Upload) -> None:
        use_int = self.profile.mission_request_int or self._px4_req_int   # PX4: the partner's last variant
        enc = self._mav.mission_request_int_encode if use_int else self._mav.mission_request_encode
        self._send(enc(up.partner[0], up.partner[1], up.next_seq, up.mission_type))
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
                if not _all_finite(m.x, m.y):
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
            if not (self.profile.home_item and it.seq == 0):     # ArduPilot's home item is taken as it is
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
        if self.profile.ardupilot_texts:
            self._statustext(M.MAV_SEVERITY_INFO, "Flight plan received")
        if self.profile.px4_semantics:
            cmds = [i.command for i in up.items]
            if NAV_TAKEOFF in cmds[1:] and cmds[0] != NAV_TAKEOFF:   # PX4: accepted, but not valid
                self._event(33440290)                # navigator_mis_takeoff_not_first
                self._statustext(M.MAV_SEVERITY_CRITICAL, "Mission rejected: takeoff not first waypoint item")

    def _install_mission(self, items: list[MissionItem]) -> None:
        self.mission = list(items)
        cur = next((i for i, it in enumerate(items) if it.current), 0)
        self.mission_current = max(cur, self._first_item())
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
        if self.profile.px4_semantics:
            self._px4_req_int = m.get_type() == "MISSION_REQUEST_INT"
        mtype = getattr(m, "mission_type", 0)
        if mtype != M.MAV_MISSION_TYPE_MISSION or not 0 <= m.seq < len(self.mission):
            self._reject("mission_protocol")
            self._mission_ack(src, M.MAV_MISSION_INVALID_SEQUENCE, mtype)
            return
        it = self.mission[m.seq]
        if self.profile.home_item and m.seq == 0:            # ArduPilot answers item 0 with its home
            lat, lon = self.origin.ne_to_latlon(*self.home_ne)
            it = dataclasses.replace(it, frame=M.MAV_FRAME_GLOBAL, command=NAV_WAYPOINT, x=int(round(lat * 1e7)),
                                     y=int(round(lon * 1e7)), z=float(self.home_alt_msl))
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
        self.mission_current = max(seq, self._first_item())
        self._reset_item()
        if self.mission_state == M.MISSION_STATE_COMPLETE:
            self.mission_state = M.MISSION_STATE_ACTIVE if self.mode == AUTO else M.MISSION_STATE_PAUSED
        self._send_mission_current()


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

