"""The parameter protocol: PARAM_REQUEST_LIST / _READ / PARAM_SET and the vehicle's parameter table.

The ``ardupilot`` profile answers a read by name and a PARAM_SET with param_index 65535, as ArduCopter
does; DISARM_DELAY defaults to the profile's (10 s for ``ardupilot`` and ``px4``, 0 for ``legacy``).

- Parameters (c-cast encoding, as ArduPilot): SYSID_THISMAV, WPNAV_SPEED (cm/s: the airspeed held along
  the track in AUTO and GUIDED), WPNAV_SPEED_UP, WPNAV_SPEED_DN, WPNAV_RADIUS, RTL_ALT (cm), RTL_SPEED
  (cm/s, 0 = WPNAV_SPEED), LAND_SPEED, DISARM_DELAY, BATT_CAPACITY (mAh: the battery model's nominal
  capacity, the one its coulomb counter and battery_remaining use), SIM_SPEEDUP; the ``px4`` profile also
  BAT1_CAPACITY (PX4's name, the same value). Read-only ones answer a
  PARAM_SET with their unchanged value (counted ``param_readonly``); unknown names get no answer. The
  ``ardupilot`` profile also has ``ARDUCOPTER_GCS_PARAMS`` (FENCE_*, RALLY_TOTAL, ARMING_CHECK,
  BATT_MONITOR), read-only, with ArduCopter's recorded defaults and types; ``ardupilot`` and ``legacy`` the GCS
  failsafe's FS_GCS_ENABLE 0, FS_GCS_TIMEOUT 5, MAV_GCS_SYSID 255 (stored, not flown); the ``px4`` profile NAV_DLL_ACT 0,
  COM_OBC_LOSS_T 20, COM_OBL_RC_ACT 0 (also stored, not flown).
"""

from __future__ import annotations

import dataclasses
import math
import struct

from sim_bridge.autopilot.common import M

# ArduCopter 4.7's defaults (name, type, value) of the parameters a ground station's geofence, rally, arming and
# battery views read, as recorded (mavproxy-gcs-session.tlog). Read-only here: sim_bridge enforces no fence.
ARDUCOPTER_GCS_PARAMS: tuple[tuple[str, int, float], ...] = (
    ("FENCE_ENABLE", M.MAV_PARAM_TYPE_INT8, 0.0), ("FENCE_TYPE", M.MAV_PARAM_TYPE_INT8, 7.0),
    ("FENCE_ACTION", M.MAV_PARAM_TYPE_INT8, 1.0), ("FENCE_ALT_MAX", M.MAV_PARAM_TYPE_REAL32, 100.0),
    ("FENCE_RADIUS", M.MAV_PARAM_TYPE_REAL32, 150.0), ("FENCE_MARGIN", M.MAV_PARAM_TYPE_REAL32, 2.0),
    ("FENCE_TOTAL", M.MAV_PARAM_TYPE_INT8, 0.0), ("FENCE_ALT_MIN", M.MAV_PARAM_TYPE_REAL32, -10.0),
    ("FENCE_AUTOENABLE", M.MAV_PARAM_TYPE_INT8, 0.0), ("RALLY_TOTAL", M.MAV_PARAM_TYPE_INT8, 0.0),
    ("ARMING_CHECK", M.MAV_PARAM_TYPE_INT32, 1.0), ("BATT_MONITOR", M.MAV_PARAM_TYPE_INT8, 4.0),
)

PX4_XY_CRUISE_M_S = 5.0    # PX4 v1.15.4's MPC_XY_CRUISE default (../shared/data/px4-sitl/README, parameters)

FTP_ACK, FTP_NAK = 128, 129                          # MAVFTP opcodes and error code (mavlink.io/en/services/ftp)
FTP_OP_TERMINATE_SESSION, FTP_OP_RESET_SESSIONS = 1, 2
FTP_ERR_FILE_NOT_FOUND = 10


# ---- parameters ---------------------------------------------------------------------------------------
@dataclasses.dataclass
class Param:
    name: str
    ptype: int
    value: float
    lo: float
    hi: float
    writable: bool = True
    bytewise: bool = False            # PX4: an INT32 travels as its four bytes in the float field
    hidden: bool = False              # internal (an ArduPilot name the px4 profile flies by): not on the wire

    def wire_value(self) -> float:
        if self.bytewise:
            return struct.unpack("<f", struct.pack("<i", int(self.value)))[0]
        return float(self.value)      # c-cast encoding: integers travel as their float value

    def from_wire(self, v: float) -> float:
        if self.bytewise:
            return float(struct.unpack("<i", struct.pack("<f", v))[0])
        return v



class ParamsMixin:
    """The parameter table and protocol. Mixed into :class:`MavlinkVehicle`."""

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
            Param("DISARM_DELAY", T.MAV_PARAM_TYPE_INT8, float(self.profile.disarm_delay_s), 0.0, 127.0),
            Param("BATT_CAPACITY", T.MAV_PARAM_TYPE_INT32, float(round(cap_mah)), 0, 1e9, writable=False),
            Param("SIM_SPEEDUP", T.MAV_PARAM_TYPE_REAL32, float(self.speedup), 0, 1e7, writable=False),
        ]
        if self.profile.name == "ardupilot":
            # EKF3's drag model, as set in the recorded wind runs (ArduCopter estimates no wind without it; its
            # default 0 is what a companion's preflight must refuse)
            plist += [Param("EK3_DRAG_BCOEF_X", T.MAV_PARAM_TYPE_REAL32, 17.209, 0.0, 1000.0),
                      Param("EK3_DRAG_BCOEF_Y", T.MAV_PARAM_TYPE_REAL32, 17.209, 0.0, 1000.0),
                      Param("EK3_DRAG_MCOEF", T.MAV_PARAM_TYPE_REAL32, 0.209, 0.0, 1.0),
                      # the lean-angle limit (cdeg; ArduCopter's default 3000): the simulated airframe's tilt limit
                      Param("ANGLE_MAX", T.MAV_PARAM_TYPE_INT16, float(round(vp.max_tilt_deg * 100.0)), 1000.0,
                            8000.0, writable=False)]
        if not self.profile.px4_semantics:
            # the GCS failsafe, ArduCopter 4.7's recorded defaults and types (mavproxy-gcs-session.tlog): disabled,
            # GCS = system 255. Stored and answered only: sim_bridge flies no GCS failsafe
            plist += [Param("FS_GCS_ENABLE", T.MAV_PARAM_TYPE_INT8, 0.0, 0.0, 7.0),
                      Param("FS_GCS_TIMEOUT", T.MAV_PARAM_TYPE_REAL32, 5.0, 2.0, 120.0),
                      Param("MAV_GCS_SYSID", T.MAV_PARAM_TYPE_INT16, 255.0, 1.0, 255.0)]
        if self.profile.px4_semantics:
            # PX4 v1.15.4's names and defaults (the recorded SIH airframe's where they are the autopilot's,
            # the simulated airframe's where they describe it); ArduPilot's names stay internal (hidden)
            for p in plist:
                p.hidden = p.name not in ("SYS_AUTOSTART",)
            R, INT32 = T.MAV_PARAM_TYPE_REAL32, T.MAV_PARAM_TYPE_INT32
            plist += [
                # PX4's default (recorded: 5 m/s): what it flies with no DO_CHANGE_SPEED, and RTL's speed
                Param("MPC_XY_CRUISE", R, PX4_XY_CRUISE_M_S, 0.0, 20.0),
                Param("MPC_XY_VEL_MAX", R, 12.0, 0.0, 20.0, writable=False),
                Param("MPC_TILTMAX_AIR", R, 45.0, 20.0, 89.0, writable=False),
                Param("MIS_TAKEOFF_ALT", R, 2.5, 0.0, 100.0),
                Param("RTL_RETURN_ALT", R, 30.0, 0.0, 150.0),
                Param("RTL_DESCEND_ALT", R, 10.0, 0.0, 500.0, writable=False),
                Param("NAV_ACC_RAD", R, 2.0, 0.05, 200.0, writable=False),
                Param("COM_DISARM_PRFLT", R, float(self.profile.disarm_delay_s), -1.0, 20.0, writable=False),
                Param("COM_DISARM_LAND", R, float(self.profile.disarm_land_s), -1.0, 20.0, writable=False),
                Param("EKF2_DRAG_CTRL", INT32, 0.0, 0.0, 2.0 ** 31 - 1, bytewise=True),
                Param("EKF2_MCOEF", R, 0.15, 0.0, 1.0),
                Param("EKF2_BCOEF_X", R, 100.0, 0.0, 200.0),
                Param("EKF2_BCOEF_Y", R, 100.0, 0.0, 200.0),
                Param("NAV_DLL_ACT", INT32, 0.0, 0.0, 6.0, bytewise=True),
                Param("COM_OBC_LOSS_T", R, 20.0, 0.0, 60.0),
                Param("COM_OBL_RC_ACT", INT32, 0.0, 0.0, 7.0, bytewise=True),
                # -1 = unknown, as PX4 ships it: without a current sensor only battery_remaining is real
                Param("BAT1_CAPACITY", R, -1.0, -1.0, 1e6),
                Param("BAT1_N_CELLS", INT32, float(self.cfg.battery.cells), 1.0, 16.0, bytewise=True, writable=False),
            ]
        if self.profile.arducopter_gcs:   # what MAVProxy's fence/rally/arm/battery modules read: recorded defaults
            plist += [Param(n, t, v, v, v, writable=False) for n, t, v in ARDUCOPTER_GCS_PARAMS]
        if self.profile.stat_runtime_period_s is not None:
            plist.append(Param("STAT_RUNTIME", T.MAV_PARAM_TYPE_INT32, 0.0, 0, 4e9, writable=False))
        return {p.name: p for p in plist}

    def _wire_params(self) -> dict[str, Param]:
        return {k: p for k, p in self._params.items() if not p.hidden}

    def _send_param(self, p: Param, index: int) -> None:
        self._send(self._mav.param_value_encode(p.name.encode(), p.wire_value(), p.ptype, len(self._wire_params()),
                                                index))

    def _on_param_request_list(self, m) -> None:
        for i, p in enumerate(self._wire_params().values()):
            self._send_param(p, i)

    def _on_param_request_read(self, m) -> None:
        params = self._wire_params()
        names = list(params)
        idx = m.param_index
        if 0 <= idx < len(names):
            self._send_param(self._params[names[idx]], idx)
            return
        name = self._param_name(m.param_id)
        if idx == -1 and name in params:
            self._send_param(params[name], names.index(name) if self.profile.param_index_by_name else 65535)
        else:
            self._reject("param_unknown")

    @staticmethod
    def _param_name(pid) -> str:
        if isinstance(pid, (bytes, bytearray)):
            pid = pid.decode("ascii", "replace")
        return str(pid).split("\x00", 1)[0]

    def _on_param_set(self, m) -> None:
        name = self._param_name(m.param_id)
        params = self._wire_params()
        p = params.get(name)
        if p is None:
            self._reject("param_unknown")
            return
        idx = list(params).index(name) if self.profile.param_index_by_name else 65535
        v = p.from_wire(float(m.param_value))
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
        if name in ("WPNAV_SPEED", "MPC_XY_CRUISE"):
            self._refresh_speed()
        self._send_param(p, idx)

    # ================================================================ MAVFTP (what a ground station tries first)
    def _on_file_transfer_protocol(self, m) -> None:
        """MAVFTP: no files here. ArduCopter serves ``@PARAM/param.pck``; MAVProxy asks for it before
        PARAM_REQUEST_LIST. sim_bridge answers every file request NAK FileNotFound (a session reset or
        terminate ACK), so the client falls back to the parameter protocol at once instead of timing out."""
        if m.target_system not in (0, self.sysid) or m.target_component not in (0, self.compid):
            return
        seq, session, opcode = struct.unpack_from("<HBB", bytes(m.payload[:4]))
        ack = opcode in (FTP_OP_TERMINATE_SESSION, FTP_OP_RESET_SESSIONS)
        data = b"" if ack else bytes([FTP_ERR_FILE_NOT_FOUND])
        hdr = struct.pack("<HBBBBBBI", (seq + 1) & 0xFFFF, session, FTP_ACK if ack else FTP_NAK, len(data), opcode,
                          0, 0, 0)
        payload = list((hdr + data).ljust(251, b"\0"))
        self._send(self._mav.file_transfer_protocol_encode(0, m.get_srcSystem(), m.get_srcComponent(), payload))
        if not ack:
            self.events["ftp_refused"] += 1

