"""The simulated MAVLink vehicle: an ArduPilot-style copter flying the vehicle truth under the true wind.

Two layers:

- :class:`MavlinkVehicle`, the **sans-I/O core**: bytes in, bytes out. ``receive(data, wall_t)`` takes one
  UDP datagram (or, with ``link=``, a chunk of a TCP stream) and returns the frames to send back;
  ``update(wall_t)`` advances the physics to the simulated time that goes with the wall time
  (``sim_t = speedup * (wall_t - wall_0)``, at most ``max_steps_per_update`` physics steps per call) and
  returns the telemetry frames that fell due. ``advance_sim(seconds)`` steps the physics directly (tests).
  pymavlink's ``MAVLink`` codec does the framing (``parse_buffer`` / ``pack``), MAVLink 2, system id
  ``sysid`` (default 1), component 1. No sockets, no clocks, no asyncio: every time is an argument (the
  only clock read is the optional ``unix_clock`` that keeps outgoing signing timestamps near real time).
  ``sim_time_limit_s`` (None by default) holds simulated time for a lock-step driver such as the
  conformance replay: ``update`` never passes it.
- :class:`VehicleServer`, a thin **asyncio driver**: a UDP ``DatagramProtocol`` (listen address; replies
  and streams go to every peer that sent a valid frame in the last ``peer_timeout_s`` and to the static
  ``send_to`` peers, like PX4 SITL sending to 14540) and an optional TCP server (one parser per
  connection). It calls ``update`` every few milliseconds of wall time.

The core is one class composed of one mixin per protocol job: :mod:`~sim_bridge.autopilot.codec` (framing,
addressing, rejections, signing), :mod:`~sim_bridge.autopilot.streams` (telemetry and message builders),
:mod:`~sim_bridge.autopilot.params_protocol`, :mod:`~sim_bridge.autopilot.commands` (COMMAND_LONG/INT,
SET_MODE, setpoints), :mod:`~sim_bridge.autopilot.modes` (modes, RTL, guidance),
:mod:`~sim_bridge.autopilot.mission_protocol` (transfer and AUTO execution); the asyncio driver
is :mod:`~sim_bridge.autopilot.transport`. This module holds the state, the public API and the physics step.
Every convention is documented in the module that implements it; the conventions there are the ``legacy``
profile's, and :mod:`~sim_bridge.autopilot.profiles` lists what the ``ardupilot`` profile (the default of
the constructor: ArduCopter 4.7 as recorded, held to the recordings by
``tests/sim_bridge/autopilot/test_conformance_ardupilot.py``) and the ``px4`` profile change.

- Crash: when the truth reports ``crashed`` (battery exhausted, voltage cutoff, power not deliverable,
  impact) the vehicle sends STATUSTEXT EMERGENCY "CRASH: <reason>", reports ON_GROUND, system_status
  EMERGENCY, and refuses every flight command from then on.

Clients
-------
- MAVSDK 4.x (the native ``mavsdk`` package, ``mavsdk.asyncio``; no ``mavsdk_server``): let it listen,
  ``add_any_connection("udpin://127.0.0.1:P")``, and start the simulator with ``send_to=[("127.0.0.1", P)]``
  (``ewr sim --listen udp:127.0.0.1:Q --send-to udp:127.0.0.1:P``). A ground-station MAVSDK does not
  heartbeat before it has found a system, so ``udpout`` to the simulator would wait forever. At connect it
  sends REQUEST_MESSAGE(AUTOPILOT_VERSION) (its mission transfer refuses to run unless the capabilities
  have MISSION_INT), REQUEST_MESSAGE(HOME_POSITION) every 2 s until it has a home, and
  SET_MESSAGE_INTERVAL(EXTENDED_SYS_STATE, 1 Hz); no parameters. Action.takeoff = DO_SET_MODE GUIDED +
  NAV_TAKEOFF(param7 = set_takeoff_altitude); goto_location = COMMAND_INT DO_REPOSITION (GLOBAL_INT, AMSL,
  CHANGE_MODE); Mission.start_mission = DO_SET_MODE AUTO + MISSION_START; return_to_launch = DO_SET_MODE
  RTL; land = NAV_LAND. Mission items arrive as NAV_WAYPOINT + DO_CHANGE_SPEED pairs.
- pymavlink / MAVProxy / the EWR agent: ``udpout:`` (or ``udp:``) to the ``--listen`` port and send a
  HEARTBEAT first, or listen (``udpin:``) on a ``--send-to`` port. A listener and the simulator cannot both
  bind one UDP port. REQUEST_DATA_STREAM (66) is honoured by the ``ardupilot`` profile only: use
  SET_MESSAGE_INTERVAL. The ``ardupilot`` profile streams nothing until asked, as ArduCopter.

"""

from __future__ import annotations

import collections
import dataclasses
import math
import time
from typing import Any, Callable

import numpy as np
from agent.adapters.mavlink_link import load_signing_key  # noqa: F401 - re-exported for the CLI and tests
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_bridge.autopilot.codec import CodecMixin
from sim_bridge.autopilot.commands import CommandsMixin
from sim_bridge.autopilot.commands import _LastCommand
from sim_bridge.autopilot.common import (AUTO, GUIDED, LAND, LOITER, MAV_CMD_NAME, MODE_NAMES, MODE_NUMBERS, RTL,
                                         STABILIZE, M, _GROUND, _RequestedStream, _allow_any)
from sim_bridge.autopilot.mission_protocol import MissionItem, MissionMixin, _Upload
from sim_bridge.autopilot.modes import ModesMixin
from sim_bridge.autopilot.params_protocol import Param, ParamsMixin
from sim_bridge.autopilot.profiles import DEFAULT_PROFILE, PROFILES, AutopilotProfile, get_profile
from sim_bridge.autopilot.px4 import Px4Mixin
from sim_bridge.autopilot.rc import RcMixin
from sim_bridge.autopilot.streams import StreamsMixin
from sim_bridge.autopilot.transport import VehicleServer, parse_sim_endpoint  # noqa: F401
from sim_bridge.params import SimConfig, TelemetryParams
from sim_bridge.vehicle import telemetry as tlm
from sim_bridge.vehicle.physics import Command, VehicleState, vehicle_from_config
from sim_bridge.wind.field import TrueWindField
from sim_bridge.wind.series import WindSeries

__all__ = ["PROFILES", "AutopilotProfile", "AUTO", "GUIDED", "LAND", "LOITER", "MAV_CMD_NAME", "MODE_NAMES", "MODE_NUMBERS", "RTL", "STABILIZE",
           "MavlinkVehicle", "MissionItem", "Param", "VehicleServer", "load_signing_key", "parse_sim_endpoint"]


# ---- the core -----------------------------------------------------------------------------------------
class MavlinkVehicle(CodecMixin, StreamsMixin, ParamsMixin, CommandsMixin, ModesMixin, MissionMixin, Px4Mixin, RcMixin):
    """Sans-I/O MAVLink endpoint of one simulated copter (see the module docstring for the conventions).

    ``cfg`` gives the vehicle, battery, wind and telemetry models; ``series`` the replayed wind log.
    ``speedup`` = simulated seconds per wall second; ``physics_hz`` the fixed physics rate (simulated).
    All randomness comes from ``seed``.
    """

    def __init__(self, cfg: SimConfig, series: WindSeries, *, sysid: int = 1, compid: int = 1, seed: int = 0,
                 speedup: float = 1.0, physics_hz: float = 50.0, signing_key: bytes | None = None,
                 require_signing: bool = True, unix_clock: Callable[[], float] | None = time.time,
                 max_steps_per_update: int = 2000, mission_timeout_s: float = 1.5, mission_retries: int = 5,
                 retry_window_s: float = 3.0, max_range_m: float = 50_000.0, max_mission_items: int = 700,
                 profile: str | AutopilotProfile = DEFAULT_PROFILE):
        self.profile: AutopilotProfile = get_profile(profile)
        if not (1 <= sysid <= 255 and 0 <= compid <= 255):
            raise ValueError(f"sysid {sysid} must be 1..255 and compid {compid} 0..255")
        if not (math.isfinite(speedup) and speedup > 0):
            raise ValueError(f"speedup {speedup!r} must be > 0")
        if not (math.isfinite(physics_hz) and 1.0 <= physics_hz <= 2000.0):
            raise ValueError(f"physics_hz {physics_hz!r} must be in [1, 2000]")
        self.cfg = cfg
        self.sysid = int(sysid)
        self.compid = int(compid)
        self.speedup = float(speedup)
        self.dt = 1.0 / physics_hz
        self.max_steps_per_update = int(max_steps_per_update)
        self.mission_timeout_s = float(mission_timeout_s)
        self.mission_retries = int(mission_retries)
        self.retry_window_s = float(retry_window_s)
        self.max_range_m = float(max_range_m)
        self.max_mission_items = int(max_mission_items)
        self._unix_clock = unix_clock

        ss = np.random.SeedSequence(int(seed))
        r_field, r_turb, r_vehicle, r_tlm, r_noise = (np.random.default_rng(s) for s in ss.spawn(5))
        self.field = TrueWindField(series, cfg.wind_field, rng=r_field)
        self._turb = self.field.turbulence(r_turb)
        self.vehicle = vehicle_from_config(cfg, r_vehicle)
        self.vp = cfg.vehicle
        tp: TelemetryParams = cfg.telemetry
        self.tp = tp
        # the autopilot's own (lagged, biased) wind estimate: TelemetrySynth with every stream off
        quiet = dataclasses.replace(tp, position_rate_hz=0.0, attitude_rate_hz=0.0, vfr_hud_rate_hz=0.0,
                                    battery_rate_hz=0.0, wind_rate_hz=0.0, wind_cov_rate_hz=0.0)
        self._synth = tlm.TelemetrySynth(quiet, r_tlm, cells=cfg.battery.cells)
        self.origin = tlm.GeoOrigin.from_params(tp)
        self.state: VehicleState = self.vehicle.state
        self._synth.step(self.state)
        self._noise = {
            "pos": tlm.RowNoise(r_noise, tlm.position_sigmas(tp)),
            "att": tlm.RowNoise(r_noise, tlm.attitude_sigmas(tp)),
            "vfr": tlm.RowNoise(r_noise, tuple(tlm.vfr_hud_sigmas(tp)) + (tp.wind_estimate_noise_m_s,) * 2),
            "bat": tlm.RowNoise(r_noise, tlm.battery_sigmas(tp)),
            "wind": tlm.RowNoise(r_noise, (tp.wind_estimate_noise_m_s,) * 2),
            "gps": tlm.RowNoise(r_noise, (tp.position_noise_m, tp.position_noise_m, tp.alt_noise_m)),
        }
        self._first_sample = True
        # a lock-step driver (a replay, a debugger) may hold simulated time: update() never passes this
        self.sim_time_limit_s: float | None = None
        self._acc_ned = (0.0, 0.0, 0.0)            # NED acceleration of the last physics step (SIMSTATE)

        # codec: one MAVLink object to pack, one parser for datagrams, one per stream link; shared signing
        self._mav = mavlink.MAVLink(None, srcSystem=self.sysid, srcComponent=self.compid)
        self._udp_parser = self._new_parser()
        self._stream_parsers: dict[Any, mavlink.MAVLink] = {}
        self.signing_required = False
        self._signing_policy_require = bool(require_signing)   # for a key provisioned later by SETUP_SIGNING
        if signing_key is not None:
            self.setup_signing(signing_key, sign_outgoing=True,
                               allow_unsigned_callback=self._allow_unsigned if require_signing else _allow_any)

        # bookkeeping
        self.rejected: collections.Counter = collections.Counter()
        self.rejected_total = 0
        self.denied: collections.Counter = collections.Counter()
        self.events: collections.Counter = collections.Counter()
        self.accepted: collections.Counter = collections.Counter()      # by message name
        self.commands_received: collections.Counter = collections.Counter()   # COMMAND_* by command name
        self.command_log: collections.deque = collections.deque(maxlen=1000)  # (t_sim, src, name, result)
        self.last_accepted = 0          # valid messages in the last receive() call
        self.statustexts: collections.deque = collections.deque(maxlen=200)
        self._out: list[bytes] = []
        self._wall = 0.0
        self._wall0: float | None = None
        self._last_hb_wall = -math.inf
        self._last_cmd: dict[tuple[int, int], _LastCommand] = {}
        self._status_id = 0
        self.events_sent: collections.deque = collections.deque(maxlen=500)   # (t_sim, EVENT id, args), px4
        self._event_seq = 0
        self._gcs_heartbeat_wall = -math.inf      # last HEARTBEAT of type GCS (PX4 sends STATUSTEXT only then)
        self._px4_takeoff = False                 # PX4 mode AUTO/TAKEOFF (kept after a takeoff that never climbed)
        self._px4_offboard = False                # PX4 OFFBOARD (accepted on the ground; holds like Hold)
        self._px4_disarm_at: float | None = None  # PX4: disarm at this time after "Landing detected"
        self._px4_req_int = False                 # PX4 answers mission transfers in the partner's last variant

        # autopilot state
        self.mode = LOITER if self.profile.px4_semantics else STABILIZE    # PX4 boots in Hold
        self.home_ne = (0.0, 0.0)
        self.home_alt_msl = self.origin.alt_msl_m
        self._home_locked = False
        self._guided_cmd: Command | None = None
        self._takeoff_alt: float | None = None
        self._hold_cmd: Command | None = None
        self._land_cmd: Command | None = None
        self._rtl: dict | None = None
        self._speed: float | None = None      # DO_CHANGE_SPEED / reposition override (m/s)
        self._armed_idle_t: float | None = None
        self._crash_reported = False
        self._origin_set = False                   # ArduPilot's "EKF origin set" event was sent
        self._next_timesync_t = 0.0
        self._next_stat_runtime_t = 0.0
        self._land_pending = False                 # touched down, but the land detector says not landed (wind)
        self._calm_since_t: float | None = None
        self.mission: list[MissionItem] = []
        self.mission_current = 0
        self.mission_state = M.MISSION_STATE_NO_MISSION
        self._last_step_cmd: Command = _GROUND
        self._reset_item()
        self._upload: _Upload | None = None
        self._params = self._make_params()
        self._streams = self._make_streams()
        self._builders = self._make_builders()
        self._pending: collections.deque = collections.deque()   # (available_t, msg) of delayed telemetry
        self._handlers = {
            M.MAVLINK_MSG_ID_HEARTBEAT: self._on_heartbeat,
            M.MAVLINK_MSG_ID_COMMAND_LONG: self._on_command_long,
            M.MAVLINK_MSG_ID_COMMAND_INT: self._on_command_int,
            M.MAVLINK_MSG_ID_SET_MODE: self._on_set_mode,
            M.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT: self._on_setpoint_global,
            M.MAVLINK_MSG_ID_MISSION_COUNT: self._on_mission_count,
            M.MAVLINK_MSG_ID_MISSION_ITEM_INT: self._on_mission_item,
            M.MAVLINK_MSG_ID_MISSION_ITEM: self._on_mission_item,
            M.MAVLINK_MSG_ID_MISSION_REQUEST_LIST: self._on_mission_request_list,
            M.MAVLINK_MSG_ID_MISSION_REQUEST_INT: self._on_mission_request,
            M.MAVLINK_MSG_ID_MISSION_REQUEST: self._on_mission_request,
            M.MAVLINK_MSG_ID_MISSION_CLEAR_ALL: self._on_mission_clear_all,
            M.MAVLINK_MSG_ID_MISSION_SET_CURRENT: self._on_mission_set_current,
            M.MAVLINK_MSG_ID_MISSION_ACK: self._on_mission_ack,
            M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: self._on_param_request_list,
            M.MAVLINK_MSG_ID_PARAM_REQUEST_READ: self._on_param_request_read,
            M.MAVLINK_MSG_ID_PARAM_SET: self._on_param_set,
            M.MAVLINK_MSG_ID_TIMESYNC: self._on_timesync,
            M.MAVLINK_MSG_ID_SETUP_SIGNING: self._on_setup_signing,
        }
        if self.profile.request_data_stream:
            self._handlers[M.MAVLINK_MSG_ID_REQUEST_DATA_STREAM] = self._on_request_data_stream
        if not self.profile.px4_semantics:      # ArduCopter's RC input (rc.py); PX4 SIH has no RC
            self._rc_init()
            self._handlers[M.MAVLINK_MSG_ID_RC_CHANNELS_OVERRIDE] = self._on_rc_channels_override
            self._builders[M.MAVLINK_MSG_ID_RC_CHANNELS] = self._build_rc_channels
            self._streams[M.MAVLINK_MSG_ID_RC_CHANNELS] = _RequestedStream(None, None, 0.0)
        if self.profile.arducopter_gcs:     # MAVFTP answered (FileNotFound): a ground station falls back at once
            self._handlers[M.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL] = self._on_file_transfer_protocol
        self._commands = {
            M.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm_disarm,
            M.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            M.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            M.MAV_CMD_DO_REPOSITION: self._cmd_reposition,
            M.MAV_CMD_NAV_RETURN_TO_LAUNCH: self._cmd_rtl,
            M.MAV_CMD_NAV_LAND: self._cmd_land,
            M.MAV_CMD_DO_SET_HOME: self._cmd_set_home,
            M.MAV_CMD_MISSION_START: self._cmd_mission_start,
            M.MAV_CMD_DO_SET_MISSION_CURRENT: self._cmd_set_mission_current,
            M.MAV_CMD_DO_CHANGE_SPEED: self._cmd_change_speed,
            M.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_message_interval,
            M.MAV_CMD_GET_MESSAGE_INTERVAL: self._cmd_get_message_interval,
            M.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_request_capabilities,
        }
        if self.profile.get_home_position:
            self._commands[M.MAV_CMD_GET_HOME_POSITION] = self._cmd_get_home_position

    # ================================================================ public API
    @property
    def sim_time(self) -> float:
        return self.state.t_s

    @property
    def mode_name(self) -> str:
        return MODE_NAMES.get(self.mode, str(self.mode))

    @property
    def landed_state(self) -> int:
        s = self.state
        if self._land_pending and not s.crashed:
            return M.MAV_LANDED_STATE_LANDING
        if s.crashed or not s.airborne:
            return M.MAV_LANDED_STATE_ON_GROUND
        cmd = self._current_cmd_hint()
        if cmd is not None and cmd.land:
            return M.MAV_LANDED_STATE_LANDING
        if self._takeoff_alt is not None:
            return M.MAV_LANDED_STATE_TAKEOFF
        return M.MAV_LANDED_STATE_IN_AIR

    def update(self, wall_t: float) -> list[bytes]:
        """Advance the simulation to the simulated time of ``wall_t``; return the frames that fell due."""
        self._wall = float(wall_t)
        if self._wall0 is None:
            self._wall0 = self._wall - self.state.t_s / self.speedup
        target = (self._wall - self._wall0) * self.speedup
        lim = self.sim_time_limit_s
        if lim is not None and target > lim:          # held by a lock-step driver: wait there, then no burst
            target = lim
            self._wall0 = self._wall - lim / self.speedup
        n = int((target - self.state.t_s) / self.dt + 1e-9)
        if n > self.max_steps_per_update:
            self.events["overrun_steps"] += n - self.max_steps_per_update
            n = self.max_steps_per_update
            self._wall0 = self._wall - (self.state.t_s + n * self.dt) / self.speedup   # fall behind, not burst
        for _ in range(max(n, 0)):
            self._step()
        self._check_upload_timeout()
        if self._wall - self._last_hb_wall >= 1.0:
            self._send_heartbeat()
        return self._drain()

    def advance_sim(self, seconds: float, wall_t: float | None = None) -> list[bytes]:
        """Step the physics by ``seconds`` of simulated time now (tests); the wall clock is not consulted."""
        if wall_t is not None:
            self._wall = float(wall_t)
        n = int(round(seconds / self.dt))
        for _ in range(n):
            self._step()
        if self._wall0 is not None:
            self._wall0 = self._wall - self.state.t_s / self.speedup
        return self._drain()

    def param(self, name: str) -> float:
        return self._params[name].value

    def snapshot(self) -> dict:
        """Everything a command can change (to show that rejected frames change nothing)."""
        return {
            "mode": self.mode, "armed": self.state.armed, "airborne": self.state.airborne,
            "crashed": self.state.crashed, "home": (self.home_ne, self.home_alt_msl, self._home_locked),
            "guided": self._guided_cmd, "takeoff": self._takeoff_alt, "hold": self._hold_cmd, "land": self._land_cmd,
            "rtl": None if self._rtl is None else dict(self._rtl), "speed": self._speed,
            "mission": tuple(i.key() for i in self.mission), "mission_current": self.mission_current,
            "mission_state": self.mission_state, "upload": None if self._upload is None else (
                self._upload.partner, self._upload.count, self._upload.next_seq, len(self._upload.items)),
            "params": {k: p.value for k, p in self._params.items()},
            "streams": {k: s.interval for k, s in self._streams.items()},
        }

    # ================================================================ the physics step
    def _step(self) -> None:
        s = self.state
        cmd = self._guidance()
        self._last_step_cmd = cmd
        dt = self.dt
        w = self._turb.sample_neu(s.n_m, s.e_m, s.alt_m, s.t_s + dt, s.airspeed_m_s, 0.0 if self._first_sample else dt)
        self._first_sample = False
        s2 = self.vehicle.step(cmd, w, dt)
        self._acc_ned = ((s2.vn_m_s - s.vn_m_s) / dt, (s2.ve_m_s - s.ve_m_s) / dt, -(s2.vu_m_s - s.vu_m_s) / dt)
        if s2.crashed and (s2.alt_m != 0.0 or s2.vn_m_s or s2.ve_m_s or s2.vu_m_s):
            # the truth stops where it failed; what is reported is the wreck on the ground
            s2 = s2._replace(alt_m=0.0, vn_m_s=0.0, ve_m_s=0.0, vu_m_s=0.0)
        self.state = s2
        self._synth.step(s2)
        self._after_step(s, s2, cmd)
        if self.profile.px4_semantics:
            self._px4_step(s, self.state)
        self._run_streams()
        self._profile_events()

    def _after_step(self, s: VehicleState, s2: VehicleState, cmd: Command) -> None:
        if s2.crashed:
            if not self._crash_reported:
                self._crash_reported = True
                self._upload = None
                if self.mission_state == M.MISSION_STATE_ACTIVE:
                    self.mission_state = M.MISSION_STATE_PAUSED
                self._guided_cmd = self._hold_cmd = self._land_cmd = self._item_cmd = None
                self._takeoff_alt = None
                self._rtl = None
                self.events["crash"] += 1
                self._statustext(M.MAV_SEVERITY_EMERGENCY, f"CRASH: {s2.crash_reason or 'unknown'}")
                self._send_heartbeat()
                self._send(self._mav.extended_sys_state_encode(M.MAV_VTOL_STATE_UNDEFINED, M.MAV_LANDED_STATE_ON_GROUND))
            return
        if s2.airborne and not s.airborne:
            self.events["takeoff"] += 1
            self._armed_idle_t = None
            self._land_pending = False
        if s.airborne and not s2.airborne:                  # touchdown (the truth disarms)
            self.events["landed"] += 1
            if self.profile.ardupilot_texts:
                self._statustext(M.MAV_SEVERITY_INFO, f"SIM Hit ground at {abs(s.vu_m_s):.6f} m/s")
            if self.profile.px4_semantics:
                self._px4_after_touchdown(s2)
                s2 = self.state
            elif self._near_ground_wind_too_strong(s2) and self.vehicle.arm():
                # ArduCopter's land detector in wind: on the ground but not "landed", so it stays armed
                s2 = self.state = s2._replace(armed=True)
                self._land_pending = True
                self._calm_since_t = None
                self.events["land_not_detected"] += 1
            elif self.profile.ardupilot_texts:
                self._statustext(M.MAV_SEVERITY_INFO, "Disarming motors")
            else:
                self._statustext(M.MAV_SEVERITY_INFO, f"Landed ({self.mode_name}), disarmed")
            if self.mode == AUTO and self._item_kind == "land":
                self._item_done()
            elif self.mode == AUTO and self._item_kind == "rtl" and self._item_rtl is not None:
                self._rtl_advance(self._item_rtl, s2)
                self._item_done()
            if self.mode == RTL and self._rtl is not None:
                self._rtl_advance(self._rtl, s2)
            self._guided_cmd = None
            self._takeoff_alt = None
            self._hold_cmd = None
            self._send_heartbeat()
            return
        if s2.airborne:
            if self.mode == GUIDED and self._takeoff_alt is not None and s2.arrived and cmd is self._guided_cmd:
                self._takeoff_alt = None
                if self._px4_takeoff:                       # PX4: at the takeoff altitude, back to Hold
                    self._px4_takeoff = False
                    self._speed = None                      # Hold's activation resets the speed (MPC_XY_CRUISE)
                    self._refresh_speed()
                    self._send_heartbeat()
            if self.mode == RTL and self._rtl is not None:
                self._rtl_advance(self._rtl, s2)
            if self.mode == AUTO:
                self._mission_progress(s2)
        elif self._land_pending:
            self._land_detector_step(s2)
        else:
            delay = self._params["DISARM_DELAY"].value
            if s2.armed:
                if self._armed_idle_t is None:
                    self._armed_idle_t = s2.t_s
                if delay > 0 and s2.t_s - self._armed_idle_t >= delay and cmd is _GROUND:
                    if self.profile.px4_semantics:
                        if self._px4_disarm_at is None:     # (after a landing COM_DISARM_LAND decides)
                            self._px4_disarm(7)             # "Disarmed by auto preflight disarming"
                    elif self.vehicle.disarm():
                        self._statustext(M.MAV_SEVERITY_INFO, "Disarming motors" if self.profile.ardupilot_texts
                                         else "Disarming motors (DISARM_DELAY)")
                        self._set_armed_view(False)
            else:
                self._armed_idle_t = None

    # ---- the land detector (ardupilot profile)
    def _near_ground_wind_too_strong(self, s: VehicleState) -> bool:
        """True when the mean wind at 10 m exceeds the profile's land-detector limit (never for other profiles)."""
        lim = self.profile.land_detect_max_wind_m_s
        if lim is None:
            return False
        wn, we = self.field.mean_at(s.n_m, s.e_m, 10.0, s.t_s)
        return math.hypot(wn, we) > lim

    def _land_detector_step(self, s: VehicleState) -> None:
        """On the ground, armed, not yet "landed": disarm once the wind has stayed below the limit for 1 s."""
        if self._near_ground_wind_too_strong(s):
            self._calm_since_t = None
            return
        if self._calm_since_t is None:
            self._calm_since_t = s.t_s
        elif s.t_s - self._calm_since_t >= 1.0 and self.vehicle.disarm():
            self._land_pending = False
            self._statustext(M.MAV_SEVERITY_INFO, "Disarming motors")
            self._set_armed_view(False)
