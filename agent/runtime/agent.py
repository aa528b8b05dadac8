"""The asyncio companion agent: MAVLink telemetry in, EWR decisions out, one sortie after another.

Composition (the only place that picks implementations): a :class:`MavlinkLink` (adapter), the
pure :class:`WindEstimator` and EWR planning core, a JSONL flight log (adapter). Supervised tasks:
heartbeat out at 1 Hz, link watchdog, and the mission task, which is an explicit state machine
whose every step checks the previous result, failsafe first:

    connect -> streams -> GUIDED -> arm -> takeoff -> (decide -> reposition -> arrive)* -> land | RTL

Time: every estimator and planner call uses the vehicle's own clock (``time_boot_ms`` of its
telemetry), so the agent flies accelerated simulations unchanged; only link timeouts are wall time.
Failsafes: heartbeat lost -> hold (no command is sent blind), re-plan on reconnection; a stale
estimate -> eps_W and tau grow and the margins with them; no admissible edge -> return; no return
path -> RTL. Input never crashes the agent: the link drops and counts bad frames, the estimator
rejects and counts bad values.

One failsafe path (:meth:`Agent.failsafe`) ends every other failure: a refused or unanswered command,
an exception, a flight timeout, a loss of headway or an energy burn beyond the certificate when no divert
to a certified target exists (:meth:`SortieHost.divert`), SIGTERM / SIGINT. It logs the reason, commands
RTL (LAND where it is when that is the safer choice), falling
back to the mode change and then LAND if the autopilot refuses, and waits (bounded by
``rtl_timeout_s``, holding while the link is lost) until the vehicle is on the ground or, on a second
stop request, handed over; only then does the run end with a non-zero exit code. An autopilot reboot
(its ``time_boot_ms`` jumps back, or a BOOT heartbeat) is re-synchronized instead: streams are
requested again, and a vehicle on the ground at a return target flies its sortie again (re-plan),
one still airborne lands.
"""

from __future__ import annotations

import asyncio
import dataclasses
import gc
import logging
import math
import struct
import time
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mav

from agent.adapters.mavlink_link import MavlinkLink, load_signing_key, open_link
from agent.runtime.config import AgentConfig
from agent.core.estimation.estimator import WindEstimator
from agent.core.mission import (Outcome, on_energy_exhausted, start_sortie)
from agent.core.params import ModelParams
from agent.core.planners import EWRPlanner
from agent.core.scenario import generate_scenario
from agent.core.step import graph_and_windows

from agent.adapters.flight_log import FlightLog, _json_default  # noqa: F401  (re-exported)
from agent.runtime.common import (AUTOPILOT_NAMES, EARTH_R_M, MODE_PARAMS, REBOOT_CLOCK_JUMP_MS,
                                  STREAMS_BY_AUTOPILOT, STREAMS_COMMON, CommandError, FlightAnomaly, HandedOver,  # noqa: F401
                                  LinkLost,
                                  StopRequested, VehicleRebooted, VehicleView, _finite)
from agent.runtime.battery import pack_voltage_v
from agent.runtime.preflight import PreflightBlocked, launch_checks, scenario_mismatch
from agent.runtime.sortie_host import SortieHost

log = logging.getLogger(__name__)
_INT_PARAM_TYPES = (mav.MAV_PARAM_TYPE_UINT8, mav.MAV_PARAM_TYPE_INT8, mav.MAV_PARAM_TYPE_UINT16,
                    mav.MAV_PARAM_TYPE_INT16, mav.MAV_PARAM_TYPE_UINT32, mav.MAV_PARAM_TYPE_INT32)


class Agent(SortieHost):
    """One companion agent flying one UAV's assigned sorties."""

    def __init__(self, cfg: AgentConfig, params: ModelParams, mavlink: str, *, flight_log: str | None = None,
                 estimator: WindEstimator | None = None, fleet=None, scenario=None):
        """``fleet``: an optional :class:`agent.fleet.client.FleetClient` (the coordinator's assignment,
        truck plan and fleet wind in; status, estimates, plans and delivery events out)."""
        self.cfg, self.params, self.mavlink_spec = cfg, params, mavlink
        sc = scenario or generate_scenario(cfg.scenario.customers, cfg.scenario.uavs, seed=cfg.scenario.seed)
        self.scenario = sc
        self.fleet = fleet
        self.graph, self.windows = graph_and_windows(sc)
        self.uav_id = cfg.scenario.uav_index
        customers = list(sc.assignment[self.uav_id]) if self.uav_id < len(sc.assignment) else []
        if cfg.scenario.max_sorties:
            customers = customers[: cfg.scenario.max_sorties]
        self.customers = customers
        self.planner = EWRPlanner()
        self.estimator = estimator or WindEstimator(estimator_params(params, cfg.link.vehicle_sysid))
        self.view = VehicleView()
        self.log = FlightLog(flight_log or cfg.flight_log)
        self.link: MavlinkLink | None = None
        self._acks: dict[int, asyncio.Future] = {}
        self._mission_q: asyncio.Queue = asyncio.Queue(maxsize=64)
        self._prev_mean = None
        self.results: list[dict] = []
        self._tick: asyncio.Event | None = None   # set on every position update (event-driven waits)
        self._pos_wall = math.nan                  # wall time of the latest position message
        self.latencies_ms: list[float] = []        # telemetry arrival -> command sent, per decision
        self._decision_pos_wall = math.nan
        self._sortie = None
        self.counters = {"decisions": 0, "commands": 0, "command_retries": 0, "holds": 0, "flight_timeouts": 0,
                         "failsafes": 0, "reboots": 0, "disarm_refused": 0}
        self._seen: dict[int, float] = {}          # message id -> wall time last accepted (stream checks)
        self._last_ms: dict[str, int] = {}         # message type -> its latest time_boot_ms
        self._reboot_pending: str | None = None    # why a reboot was detected, until re-synchronized
        self._resyncing = False
        self._failsafe_active = False
        self.stop_reason: str | None = None
        self._stop_count = 0
        self.failsafe_reasons: list[str] = []
        self.stall = None                          # LoopStallMonitor of the run
        self.streams: dict[int, str] = {}          # message id -> "ok" | "refused" | "missing"
        self._edge_watch = None                    # (edge, energy at start Wh, certified E + dE_W Wh)
        self.params_read: dict[str, float] = {}   # PARAM_VALUE by name (read_params)
        self.pack: tuple[float, float] | None = None   # (E_pack Wh, nominal V) read at connection (preflight)
        self.preflight_blocked: str | None = None

    # ------------------------------------------------------------------ control
    def request_stop(self, reason: str = "stop requested") -> None:
        """SIGTERM / SIGINT: the run ends in the failsafe; a second request hands the vehicle over."""
        self._stop_count += 1
        if self.stop_reason is None:
            self.stop_reason = reason
        self.log.write({"event": "stop_requested", "reason": reason, "count": self._stop_count,
                        "t_s": _finite(self.view.t_s, -1.0)})
        if self._tick is not None:
            self._tick.set()

    @property
    def exit_code(self) -> int:
        """0: every sortie ended well; 1: a return failure or nothing flown; 3: the run ended in the failsafe;
        4: a preflight blocker (never armed)."""
        if self.failsafe_reasons:
            return 3
        if self.preflight_blocked:
            return 4
        if not self.results or any(r["outcome"] == Outcome.RETURN_FAILURE.value for r in self.results):
            return 1
        return 0

    def _check(self) -> None:
        """Raised out of every wait: a stop request, or a detected reboot (not during the failsafe/resync)."""
        if self._failsafe_active:
            if self._stop_count >= 2:
                raise HandedOver(f"second stop request ({self.stop_reason})")
            return
        if self.stop_reason is not None:
            raise StopRequested(self.stop_reason)
        if self._reboot_pending is not None and not self._resyncing:
            raise VehicleRebooted(self._reboot_pending)

    def _reboot(self, why: str) -> None:
        if self._reboot_pending is not None:
            return
        self._reboot_pending = why
        self.counters["reboots"] += 1
        self._seen.clear()            # the autopilot forgot every stream request
        self.view.home = None
        self.log.write({"event": "reboot_detected", "why": why, "t_s": _finite(self.view.t_s, -1.0)})
        est = self.estimator          # a fresh clock: a fresh estimator on it
        self.estimator = type(est)(est.params, backend=est.backend) if hasattr(est, "backend") else type(est)()
        self.view.t_s = math.nan
        if self._tick is not None:
            self._tick.set()

    # ------------------------------------------------------------------ telemetry in
    def _clock(self, boot_ms: int, kind: str) -> bool:
        """Track time_boot_ms: a jump back of more than REBOOT_CLOCK_JUMP_MS below the latest of any
        message is a reboot; a frame older than the previous one of its own type is dropped (False)."""
        v = self.view
        if v.boot_ms >= 0 and boot_ms < v.boot_ms - REBOOT_CLOCK_JUMP_MS:
            self._reboot(f"time_boot_ms went back from {v.boot_ms} to {boot_ms}")
            v.boot_ms = boot_ms
            self._last_ms = {kind: boot_ms}
            return True
        if boot_ms < self._last_ms.get(kind, -1):
            return False
        self._last_ms[kind] = boot_ms
        v.boot_ms = max(v.boot_ms, boot_ms)
        return True

    def on_message(self, m) -> None:
        t = m.get_type()
        v = self.view
        sysid = m.get_srcSystem()
        self._seen[m.get_msgId()] = time.monotonic()
        if t == "HEARTBEAT":
            if m.get_srcComponent() != self.cfg.link.vehicle_compid:
                return
            now = time.monotonic()
            armed = bool(m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
            if (v.armed and not armed and v.rel_alt_m > 2.0
                    and now - v.last_heartbeat_wall > self.cfg.link.heartbeat_timeout_s):
                # back after a loss, disarmed though it was flying: it restarted (its BOOT heartbeats went
                # out before it knew our address, and ArduPilot streams nothing until asked again)
                self._reboot("disarmed after a link loss while flying")
            v.last_heartbeat_wall = now
            v.heartbeat_signed = bool(getattr(m, "_signed", False))
            v.armed = armed
            v.custom_mode = int(m.custom_mode)
            v.autopilot = int(m.autopilot)
            if m.system_status == mav.MAV_STATE_BOOT and v.system_status > mav.MAV_STATE_BOOT:
                self._reboot("BOOT heartbeat")
            v.system_status = int(m.system_status)
        elif t == "GLOBAL_POSITION_INT":
            if not self._clock(int(m.time_boot_ms), t):
                return
            ts = m.time_boot_ms / 1000.0
            if ts <= 0:
                return
            v.t_s = ts
            v.lat_deg, v.lon_deg = m.lat / 1e7, m.lon / 1e7
            v.rel_alt_m = m.relative_alt / 1000.0
            v.vn_m_s, v.ve_m_s = m.vx / 100.0, m.vy / 100.0
            self.estimator.position(ts, v.vn_m_s, v.ve_m_s, v.rel_alt_m, sysid=sysid)
            self._pos_wall = time.perf_counter()
            if self._tick is not None:
                self._tick.set()
        elif t == "ATTITUDE":
            if not self._clock(int(m.time_boot_ms), t) or m.time_boot_ms <= 0:
                return
            self.estimator.attitude(m.time_boot_ms / 1000.0, m.roll, m.pitch, m.yaw, sysid=sysid)
        elif t == "WIND":
            if math.isfinite(v.t_s):
                self.estimator.wind(v.t_s, m.direction, m.speed, sysid=sysid)
        elif t == "WIND_COV":
            self.estimator.wind_cov(m.time_usec / 1e6, m.wind_x, m.wind_y, m.var_horiz, sysid=sysid)
        elif t == "BATTERY_STATUS":
            if m.id != 0:        # the first battery (the flight pack) only
                return
            if 0 <= m.battery_remaining <= 100:
                v.battery_pct = float(m.battery_remaining)
            v.battery_energy_consumed_hj = int(m.energy_consumed) if m.energy_consumed >= 0 else -1
            v.battery_current_consumed_mah = int(m.current_consumed) if m.current_consumed >= 0 else -1
            volt = pack_voltage_v(m.voltages)
            if math.isfinite(volt):
                v.battery_voltage_v = volt
        elif t == "SYS_STATUS":
            if not math.isfinite(v.battery_voltage_v):
                v.battery_voltage_v = pack_voltage_v((), m.voltage_battery)
        elif t == "HOME_POSITION":
            v.home = (m.latitude / 1e7, m.longitude / 1e7)
        elif t == "AUTOPILOT_VERSION":
            v.flight_sw_version = int(m.flight_sw_version)
        elif t == "PARAM_VALUE":
            self._on_param_value(m)
        elif t == "COMMAND_ACK":
            fut = self._acks.get(int(m.command))
            if fut is not None and not fut.done():
                fut.set_result(int(m.result))
        elif t in ("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"):
            try:
                self._mission_q.put_nowait(m)
            except asyncio.QueueFull:
                pass

    def _on_param_value(self, m) -> None:
        """PARAM_VALUE: stored by name. PX4 sends integer parameters bytewise (the int's bits in the float),
        ArduPilot c-cast (the int's value as a float)."""
        pid = m.param_id
        if isinstance(pid, (bytes, bytearray)):
            pid = pid.decode("ascii", "replace")
        name = str(pid).split("\x00", 1)[0].strip()
        v = float(m.param_value)
        if self.autopilot_name() == "px4" and int(m.param_type) in _INT_PARAM_TYPES:
            v = float(struct.unpack("<i", struct.pack("<f", v))[0])
        if name and math.isfinite(v):
            self.params_read[name] = v

    async def read_params(self, names: list[str], timeout_s: float) -> dict[str, float | None]:
        """PARAM_REQUEST_READ by name (param_index -1) for each of ``names`` not yet answered, in up to
        ``link.command_retries + 1`` rounds within ``timeout_s`` (wall); PARAM_VALUE is matched by param_id.
        A parameter never answered (unknown to the autopilot, or the link lost) is None: never fatal."""
        lp = self.cfg.link
        want = [str(n)[:16] for n in names]
        for n in want:
            self.params_read.pop(n, None)
        rounds = lp.command_retries + 1
        t_end = time.monotonic() + max(float(timeout_s), 0.0)
        for r in range(rounds):
            missing = [n for n in want if n not in self.params_read]
            left = t_end - time.monotonic()
            if not missing or left <= 0:
                break
            if self.link_alive():
                for n in missing:
                    self._send(mav.MAVLink_param_request_read_message(lp.vehicle_sysid, lp.vehicle_compid,
                                                                     n.encode("ascii"), -1))
            try:
                await self.wait_for(lambda: all(n in self.params_read for n in missing),
                                    min(left / (rounds - r), left), f"PARAM_VALUE {missing}")
            except TimeoutError:
                continue
        got = {n: self.params_read.get(n) for n in want}
        self.log.write({"event": "params_read", "values": got})
        return got

    # ------------------------------------------------------------------ geometry
    def ne_of(self, lat: float, lon: float) -> tuple[float, float]:
        self._need_home()
        lat0, lon0 = self.view.home
        n = math.radians(lat - lat0) * EARTH_R_M
        e = math.radians(lon - lon0) * EARTH_R_M * math.cos(math.radians(lat0))
        return n, e

    def _need_home(self) -> None:
        if self.view.home is None:
            self._check()       # after a reboot the home is unknown until re-synchronized
            raise VehicleRebooted("no HOME_POSITION (vehicle not synchronized)")

    def latlon_of(self, n: float, e: float) -> tuple[float, float]:
        self._need_home()
        lat0, lon0 = self.view.home
        return (lat0 + math.degrees(n / EARTH_R_M),
                lon0 + math.degrees(e / (EARTH_R_M * math.cos(math.radians(lat0)))))

    # ------------------------------------------------------------------ commands out
    def _send(self, msg) -> bool:
        return self.link is not None and self.link.send(msg)

    async def command(self, cmd: int, params=(0, 0, 0, 0, 0, 0, 0), *, use_int: bool = False, frame: int = 0,
                      name: str = "") -> int:
        """COMMAND_LONG / COMMAND_INT with ACK, timeout and retries (confirmation incremented)."""
        lp = self.cfg.link
        self._check()
        if not self.link_alive():
            raise CommandError(None, f"{name or cmd} (vehicle lost: not sent)")
        loop = asyncio.get_running_loop()
        for attempt in range(lp.command_retries + 1):
            self._check()
            fut = loop.create_future()
            self._acks[cmd] = fut
            if use_int:
                p = list(params)
                msg = mav.MAVLink_command_int_message(lp.vehicle_sysid, lp.vehicle_compid, frame, cmd, 0, 0,
                                                      p[0], p[1], p[2], p[3], int(p[4]), int(p[5]), p[6])
            else:
                msg = mav.MAVLink_command_long_message(lp.vehicle_sysid, lp.vehicle_compid, cmd, attempt, *params)
            self._send(msg)
            self.counters["commands"] += 1
            if attempt:
                self.counters["command_retries"] += 1
            try:
                result = await asyncio.wait_for(fut, lp.command_timeout_s)
            except asyncio.TimeoutError:
                continue
            finally:
                self._acks.pop(cmd, None)
            if result == mav.MAV_RESULT_IN_PROGRESS:
                continue
            if result != mav.MAV_RESULT_ACCEPTED:
                raise CommandError(result, name or str(cmd))
            return result
        raise CommandError(None, name or str(cmd))

    async def set_mode(self, mode: int | str) -> None:
        """DO_SET_MODE: an ArduCopter custom mode number, or 'guided' / 'rtl' / 'land' in the identified
        autopilot's own numbering (ArduPilot's unless it is PX4)."""
        if isinstance(mode, str):
            main, sub = MODE_PARAMS["px4" if self.autopilot_name() == "px4" else "ardupilot"][mode]
        else:
            main, sub = int(mode), 0
        await self.command(mav.MAV_CMD_DO_SET_MODE, (mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub, 0, 0, 0, 0),
                           name=f"set_mode({mode})")

    async def goto(self, n: float, e: float) -> None:
        if math.isfinite(self._decision_pos_wall):
            self.latencies_ms.append((time.perf_counter() - self._decision_pos_wall) * 1e3)
            self._decision_pos_wall = math.nan
        lat, lon = self.latlon_of(n, e)
        await self.command(mav.MAV_CMD_DO_REPOSITION, (-1, mav.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, 0, math.nan,
                                                       int(round(lat * 1e7)), int(round(lon * 1e7)),
                                                       self.cfg.flight.cruise_alt_m),
                           use_int=True, frame=mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, name="reposition")

    async def upload_route(self, path: list[int]) -> bool:
        """Upload the planned route as a mission so a ground station shows it (best effort, bounded)."""
        lp = self.cfg.link
        items = []
        for seq, v in enumerate(path):
            lat, lon = self.latlon_of(*self.graph.ne_m[v])
            items.append(mav.MAVLink_mission_item_int_message(
                lp.vehicle_sysid, lp.vehicle_compid, seq, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                mav.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, self.cfg.flight.acceptance_radius_m, 0, math.nan,
                int(round(lat * 1e7)), int(round(lon * 1e7)), self.cfg.flight.cruise_alt_m, 0))
        while not self._mission_q.empty():
            self._mission_q.get_nowait()
        for _ in range(lp.mission_retries + 1):
            if not self.link_alive():
                return False  # never talk to a vehicle we cannot hear
            self._send(mav.MAVLink_mission_count_message(lp.vehicle_sysid, lp.vehicle_compid, len(items), 0))
            try:
                while True:
                    m = await asyncio.wait_for(self._mission_q.get(), lp.mission_timeout_s)
                    if m.get_type() == "MISSION_ACK":
                        return m.type == mav.MAV_MISSION_ACCEPTED
                    if 0 <= m.seq < len(items):
                        self._send(items[m.seq])
            except asyncio.TimeoutError:
                continue
        return False

    # ------------------------------------------------------------------ supervised tasks
    def link_alive(self) -> bool:
        return time.monotonic() - self.view.last_heartbeat_wall <= self.cfg.link.heartbeat_timeout_s

    async def heartbeat_task(self) -> None:
        while True:
            self._send(mav.MAVLink_heartbeat_message(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID,
                                                     0, 0, mav.MAV_STATE_ACTIVE, 3))
            await asyncio.sleep(self.cfg.link.heartbeat_period_s)

    async def wait_for(self, cond, timeout_s: float, what: str, poll_s: float = 0.05) -> None:
        """Wait (wall-time bounded) until ``cond()``; re-checked on every position update, or every poll_s."""
        if self._tick is None:
            self._tick = asyncio.Event()
        t_end = time.monotonic() + timeout_s
        while True:
            self._check()
            if cond():
                return
            left = t_end - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"timed out after {timeout_s:.0f} s waiting for {what}")
            self._tick.clear()
            try:
                await asyncio.wait_for(self._tick.wait(), min(poll_s, left))
            except asyncio.TimeoutError:
                pass

    async def wait_flight(self, cond, timeout_s: float, what: str, poll_s: float = 0.05) -> None:
        """:meth:`wait_for` a flight condition, holding while the vehicle is lost: time without a link does
        not count against ``timeout_s``, and the wait goes on once the vehicle is back."""
        left = timeout_s
        while True:
            await self.hold_while_lost()
            t0 = time.monotonic()
            await self.wait_for(lambda: cond() or not self.link_alive(), max(left, 1e-3), what, poll_s)
            if cond():
                return
            left -= time.monotonic() - t0   # the link went down: hold, then wait for the rest

    async def hold_while_lost(self) -> None:
        """Failsafe: with the vehicle lost, send nothing and wait for it to come back."""
        if self.link_alive():
            return
        self.counters["holds"] += 1
        self.log.write({"event": "link_lost", "t_s": _finite(self.view.t_s, -1.0)})
        t_lost = time.monotonic()
        while not self.link_alive():
            self._check()
            if not self._failsafe_active and time.monotonic() - t_lost > self.cfg.link.lost_handover_s:
                raise LinkLost(f"vehicle lost for {self.cfg.link.lost_handover_s:.0f} s")
            await asyncio.sleep(0.05)
        self.log.write({"event": "link_restored", "t_s": _finite(self.view.t_s, -1.0)})
        self._check()

    async def safe(self, make_call, no_ack_rounds: int = 2):
        """Run a command coroutine; if the vehicle is lost, hold until it is back and try again. An
        unanswered command (no COMMAND_ACK, link up: a loaded link or autopilot) gets ``no_ack_rounds``
        more rounds of retries; a refusal is raised (the caller's failsafe handles it)."""
        while True:
            await self.hold_while_lost()
            self._check()
            try:
                return await make_call()
            except CommandError as exc:
                if self.link_alive():
                    if exc.result is not None or no_ack_rounds <= 0:
                        raise
                    no_ack_rounds -= 1
                    self.log.write({"event": "no_ack", "call": exc.call, "t_s": _finite(self.view.t_s, -1.0)})
                # lost while commanding: hold, then resend (the vehicle answers retries idempotently)

    # ------------------------------------------------------------------ connection and streams
    async def warm_up(self) -> float:
        """Compile (or load from numba's on-disk cache) the planning kernels in a worker thread, so that
        no JIT compilation ever runs on the event loop; returns the wall seconds it took."""
        from agent.runtime.warmup import warm_planner

        t0 = time.perf_counter()
        await asyncio.to_thread(warm_planner, self.graph, self.windows, self.params, self.scenario, self.cfg)
        gc.freeze()   # what the warm-up left behind is never walked by a collection in flight
        dt = time.perf_counter() - t0
        self.log.write({"event": "warm_up", "wall_s": round(dt, 3)})
        return dt

    def autopilot_name(self) -> str:
        return AUTOPILOT_NAMES.get(self.view.autopilot, f"autopilot {self.view.autopilot}")

    async def sync_vehicle(self, timeout_s: float) -> None:
        """Wait for the vehicle, identify it, request the streams it has and check they arrive; then wait
        for home and position. Used at connection and after a reboot."""
        lp = self.cfg.link
        await self.wait_for(self.link_alive, timeout_s, "the vehicle's HEARTBEAT")
        try:   # ArduPilot accepts stream requests during BOOT but may never start them: wait for STANDBY
            await self.wait_for(lambda: self.view.system_status >= mav.MAV_STATE_STANDBY, lp.standby_timeout_s,
                                "a STANDBY heartbeat")
        except TimeoutError:
            self.log.write({"event": "no_standby", "system_status": self.view.system_status})
        name = self.autopilot_name()
        try:
            await self.command(mav.MAV_CMD_REQUEST_MESSAGE, (mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0),
                               name="request_message(AUTOPILOT_VERSION)")
            await self.wait_for(lambda: self.view.flight_sw_version is not None, lp.stream_timeout_s,
                                "AUTOPILOT_VERSION")
        except (CommandError, TimeoutError) as exc:   # optional: identification by the HEARTBEAT alone
            self.log.write({"event": "autopilot_version_unavailable", "why": str(exc)})
        fsw = self.view.flight_sw_version
        self.log.write({"event": "autopilot", "autopilot": name, "heartbeat_autopilot": self.view.autopilot,
                        "flight_sw_version": None if fsw is None else
                        f"{fsw >> 24 & 255}.{fsw >> 16 & 255}.{fsw >> 8 & 255}"})
        plan = STREAMS_BY_AUTOPILOT.get(name, STREAMS_BY_AUTOPILOT["px4"])
        await self.request_streams(plan)
        await self.wait_for(lambda: self.view.home is not None and math.isfinite(self.view.t_s),
                            timeout_s, "HOME_POSITION and GLOBAL_POSITION_INT")

    async def request_streams(self, plan) -> None:
        """SET_MESSAGE_INTERVAL for each stream; a refusal of an optional one is logged, not fatal. Each
        accepted stream must then arrive within ``stream_timeout_s``; a missing one is requested once more."""
        lp = self.cfg.link
        wanted = []
        for msg_id, hz, needed in plan:
            try:
                await self.safe(lambda: self.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL,
                                                     (msg_id, 1e6 / hz, 0, 0, 0, 0, 0),
                                                     name=f"set_message_interval({msg_id})"), no_ack_rounds=0)
                wanted.append((msg_id, hz, needed))
            except CommandError as exc:
                if exc.result is None:   # unanswered (a loaded link): whether the stream arrives decides
                    self.log.write({"event": "no_ack", "call": exc.call, "t_s": _finite(self.view.t_s, -1.0)})
                    wanted.append((msg_id, hz, needed))
                    continue
                if needed:
                    raise
                self.streams[msg_id] = "refused"
                self.log.write({"event": "stream_refused", "msg_id": msg_id, "why": str(exc)})
        t_req = time.monotonic()
        for attempt in (0, 1):
            try:
                await self.wait_for(lambda: all(self._seen.get(i, -math.inf) >= t_req for i, _, _ in wanted),
                                    lp.stream_timeout_s, "the requested streams")
            except TimeoutError:
                pass
            missing = [(i, hz, n) for i, hz, n in wanted if self._seen.get(i, -math.inf) < t_req]
            for i, _, _ in wanted:
                if (i, _, _) not in missing:
                    self.streams[i] = "ok"
            if not missing:
                return
            if attempt == 0:
                self.log.write({"event": "stream_missing", "msg_ids": [i for i, _, _ in missing], "retry": True})
                for i, hz, _ in missing:
                    try:
                        await self.safe(lambda: self.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL,
                                                             (i, 1e6 / hz, 0, 0, 0, 0, 0),
                                                             name=f"set_message_interval({i})"), no_ack_rounds=0)
                    except CommandError:
                        pass
                wanted = missing
                t_req = time.monotonic()
        for i, _, _ in missing:
            self.streams[i] = "missing"
        self.log.write({"event": "stream_missing", "msg_ids": [i for i, _, _ in missing], "retry": False})
        needed = [i for i, _, n in missing if n]
        if needed:
            raise CommandError(None, f"streams {needed} requested twice and never arrived")

    # ------------------------------------------------------------------ the failsafe (one path)
    def _on_ground(self) -> bool:
        v = self.view
        return (not v.armed) or (math.isfinite(v.rel_alt_m) and v.rel_alt_m <= self.cfg.flight.land_alt_m)

    async def failsafe(self, reason: str, *, land: bool = False, label: str = "failsafe") -> str:
        """The one failsafe: log, RTL (or LAND), wait until on the ground or handed over (bounded).
        Returns the outcome: 'on_ground', 'handed_over', 'lost' (never heard again within the bound)."""
        fp = self.cfg.flight
        self._failsafe_active = True
        self.counters["failsafes"] += 1
        self.failsafe_reasons.append(reason)
        action = "land" if land else "rtl"
        self.log.write({"event": "failsafe", "reason": reason, "action": action, "t_s": _finite(self.view.t_s, -1.0),
                        "armed": self.view.armed, "rel_alt_m": _finite(self.view.rel_alt_m, -1.0),
                        "battery_pct": _finite(self.view.battery_pct, -1.0)})
        log.warning("failsafe (%s): %s", action, reason)
        if self._sortie is not None and not self._sortie.done:
            self._report(self._sortie, "failed", reason)
        outcome = "on_ground"
        t_end = time.monotonic() + fp.rtl_timeout_s
        try:
            if self.view.last_heartbeat_wall == -math.inf:
                outcome = "no_vehicle"          # never heard: nothing to command
            elif self.view.armed:               # (if lost while armed, the command waits for the link)
                await self._failsafe_command(action, label, t_end)
                outcome = "handed_over"
                await self.wait_for(lambda: self.link_alive() and self._on_ground(),
                                    max(t_end - time.monotonic(), 0.01), "touchdown after the failsafe", poll_s=0.05)
                outcome = "on_ground"
                if self.view.armed:   # touched down: the autopilot disarms, or we do (a refusal is left to it)
                    await self.disarm_on_ground()
        except HandedOver:
            outcome = "handed_over"
        except TimeoutError:
            outcome = "handed_over" if self.link_alive() else "lost"
        finally:
            self._failsafe_active = False
        self.log.write({"event": "failsafe_end", "reason": reason, "outcome": outcome,
                        "t_s": _finite(self.view.t_s, -1.0), "armed": self.view.armed,
                        "rel_alt_m": _finite(self.view.rel_alt_m, -1.0)})
        return outcome

    async def _failsafe_command(self, action: str, label: str, t_end: float) -> None:
        """RTL (or LAND) by command; if refused, by mode change; then LAND; retried while the link is lost
        until ``t_end``."""
        rtl = [(f"rtl ({label})", lambda: self.command(mav.MAV_CMD_NAV_RETURN_TO_LAUNCH, name=f"rtl ({label})")),
               ("set_mode(rtl)", lambda: self.set_mode("rtl"))]
        lnd = [(f"land ({label})", lambda: self.command(mav.MAV_CMD_NAV_LAND, (0, 0, 0, math.nan, 0, 0, 0),
                                                         name=f"land ({label})")),
               ("set_mode(land)", lambda: self.set_mode("land"))]
        tries = (rtl + lnd) if action == "rtl" else lnd
        while time.monotonic() < t_end:
            self._check()
            if self.link_alive():
                for call, make in tries:
                    try:
                        await make()
                        self.log.write({"event": "failsafe_commanded", "call": call,
                                        "t_s": _finite(self.view.t_s, -1.0)})
                        return
                    except CommandError as exc:
                        self.log.write({"event": "failsafe_command_failed", "call": exc.call, "result": exc.result})
                        self._check()
                        if not self.link_alive():
                            break
                else:
                    await asyncio.sleep(0.5)   # every form refused with the link up: try again shortly
                    continue
            await asyncio.sleep(0.05)
        raise TimeoutError("failsafe command not acknowledged before rtl_timeout_s")

    async def disarm_on_ground(self) -> None:
        """After touchdown: wait for the autopilot's auto-disarm, else disarm; a refusal (MAV_RESULT_FAILED:
        it does not think it has landed) is retried, then left to its auto-disarm. Never raises a refusal."""
        lp = self.cfg.link
        try:
            await self.wait_for(lambda: not self.view.armed, 30.0, "auto-disarm", poll_s=0.05)
            return
        except TimeoutError:
            pass
        for attempt in range(lp.disarm_retries + 1):
            try:
                await self.safe(lambda: self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, (0, 0, 0, 0, 0, 0, 0),
                                                     name="disarm"))
                return
            except CommandError as exc:
                self.counters["disarm_refused"] += 1
                self.log.write({"event": "disarm_refused", "attempt": attempt, "result": exc.result})
                await asyncio.sleep(1.0)
        self.log.write({"event": "disarm_left_to_autopilot"})

    # ------------------------------------------------------------------ the mission
    async def run(self, connect_timeout_s: float = 30.0) -> list[dict]:
        """Fly every assigned sortie; every failure ends in :meth:`failsafe` (see :attr:`exit_code`)."""
        from agent.adapters.mavlink_link import parse_address
        from agent.runtime.loop_monitor import LoopStallMonitor

        lp = self.cfg.link
        self.stall = LoopStallMonitor().start()
        self._tick = asyncio.Event()
        sp = self.cfg.scenario
        self.log.write({"event": "start", "uav": self.uav_id, "scenario": {"customers": sp.customers, "uavs": sp.uavs,
                                                                          "seed": sp.seed}, "fleet": self.fleet is not None,
                        "mavlink": self.mavlink_spec, "signing": bool(lp.signing_key_file),
                        "require_signing": lp.require_signing})
        hb = status = None
        try:
            await self.warm_up()   # before the link: the first heartbeat is not needed yet
            self.stall.new_phase("flight")   # stalls from here on are the ones the link can feel
            self.link = await open_link(self.mavlink_spec, self.on_message, source_system=lp.vehicle_sysid,
                                        target_system=lp.vehicle_sysid, target_component=lp.vehicle_compid,
                                        signing_key=_read_key(lp.signing_key_file),
                                        require_signing=lp.require_signing,
                                        lock_address=parse_address(lp.vehicle_address, "vehicle_address"))
            hb = asyncio.create_task(self.heartbeat_task())
            await self.sync_vehicle(connect_timeout_s)
            await launch_checks(self)     # the pack against the model's E_max: a blocker never arms
            await self.cruise_speed_setup()   # V_A of the certificate: min(WPNAV_SPEED / MPC_XY_CRUISE, model V_A)
            if self.fleet is not None:
                try:
                    await self.fleet.wait_assignment(self.cfg.fleet.assignment_timeout_s)
                    bad = scenario_mismatch(self, self.fleet)
                    if bad:
                        raise PreflightBlocked(bad)
                    self.customers = list(self.fleet.customers)
                    if self.cfg.scenario.max_sorties:
                        self.customers = self.customers[: self.cfg.scenario.max_sorties]
                except asyncio.TimeoutError:
                    self.log.write({"event": "no_assignment", "using": "scenario"})
            status = asyncio.create_task(self.status_task()) if self.fleet is not None else None
            await self._fly_all(connect_timeout_s)
        except PreflightBlocked as exc:
            self.preflight_blocked = str(exc)
            self.log.write({"event": "preflight_blocked", "reason": str(exc)})
            if self.view.armed and not self._on_ground():   # taken over in the air: never left without RTL
                await self.failsafe(f"preflight blocked: {exc}", label="preflight")
        except (StopRequested, CommandError, TimeoutError, VehicleRebooted, OSError) as exc:
            # before or between sorties: the failsafe still runs (it does nothing to a disarmed vehicle)
            await self.failsafe(f"{type(exc).__name__}: {exc}", label=_label(exc))
        finally:
            if status is not None:
                status.cancel()
            if hb is not None:
                hb.cancel()
            self.stall.stop()
            self.log.write({"event": "end", "results": self.results, "counters": self.counters,
                            "failsafes": self.failsafe_reasons, "exit_code": self.exit_code,
                            "streams": {str(k): v for k, v in self.streams.items()},
                            "autopilot": self.autopilot_name(), "loop": self.stall.report(),
                            "link_rejected": dict(self.link.stats.rejected) if self.link else {},
                            "estimator_rejected": dict(getattr(self.estimator, "rejected", {}) or {})})
            self.log.close()
            if self.link is not None:
                self.link.close()
        return self.results

    async def _fly_all(self, connect_timeout_s: float) -> None:
        node = self.scenario.depot
        queue = list(self.customers)
        retried: set[int] = set()
        while queue:
            c = int(queue.pop(0))
            try:
                r = await self.fly_sortie(c, node)
            except VehicleRebooted as exc:
                r = await self._after_reboot(c, node, str(exc), connect_timeout_s)
                if r is None:
                    return
                if not r["delivered"] and c not in retried:  # re-plan: fly the interrupted sortie again
                    retried.add(c)
                    queue.insert(0, c)
            except (StopRequested, CommandError, TimeoutError, FlightAnomaly, Exception) as exc:
                if isinstance(exc, TimeoutError):
                    self.counters["flight_timeouts"] += 1
                    self.log.write({"event": "flight_timeout", "what": str(exc), "t_s": _finite(self.view.t_s, -1.0)})
                if not isinstance(exc, (StopRequested, CommandError, TimeoutError, FlightAnomaly)):
                    import traceback   # one line on stderr; the traceback goes to the flight log

                    log.error("agent error in flight: %s: %s (traceback in the flight log)", type(exc).__name__, exc)
                    self.log.write({"event": "exception", "error": f"{type(exc).__name__}: {exc}",
                                    "traceback": traceback.format_exc()})
                s = self._sortie
                outcome = await self.failsafe(f"{type(exc).__name__}: {exc}", land=getattr(exc, "land", False),
                                              label=_label(exc))
                if s is not None:
                    s = on_energy_exhausted(s) if self.view.battery_pct <= 0.0 else s
                    self.results.append(self._result(s, c, failsafe=str(exc), failsafe_outcome=outcome))
                return
            self.results.append(r)
            if r["outcome"] == Outcome.RETURN_FAILURE.value:
                return
            node = r["landed_node"]

    async def _after_reboot(self, customer: int, node: int, why: str, timeout_s: float) -> dict | None:
        """Re-sync after an autopilot reboot; the interrupted sortie's result, or None (the run ends)."""
        s = self._sortie
        self._resyncing = True
        try:
            self.log.write({"event": "resync", "why": why})
            await self.hold_while_lost()
            await self.sync_vehicle(timeout_s)
        finally:
            self._resyncing = False
            self._reboot_pending = None
        self.log.write({"event": "resynced", "t_s": self.view.t_s, "armed": self.view.armed,
                        "rel_alt_m": self.view.rel_alt_m})
        if self.view.armed and not self._on_ground():   # still flying on a fresh autopilot: land it
            await self.failsafe(f"vehicle rebooted in flight ({why})", land=True, label="reboot")
            return None
        here = self.ne_of(self.view.lat_deg, self.view.lon_deg)
        near = [int(n) for n in (node, self.scenario.depot)
                if math.dist(here, self.graph.ne_m[n]) <= self.cfg.flight.acceptance_radius_m]
        s = s or start_sortie(self.uav_id, customer, node, self.params.uav.payload_kg)
        if not near:
            await self.failsafe(f"vehicle rebooted away from a return target ({why})", label="reboot")
            self.results.append(self._result(s, customer, failsafe="reboot", landed_node=None))
            return None
        if not s.done:
            s = dataclasses.replace(s, node=near[0], outcome=Outcome.SAFE_ABORT)
            self._report(s, "aborted", "vehicle rebooted")
        self._sortie = s
        return self._result(s, customer, rebooted=True, landed_node=near[0])


def _label(exc: BaseException) -> str:
    """The failsafe command's name suffix for a failure (as the flight log and tests read it)."""
    if isinstance(exc, LinkLost):
        return "link lost"
    if isinstance(exc, TimeoutError):
        return "flight timeout"
    if isinstance(exc, StopRequested):
        return "stop requested"
    if isinstance(exc, CommandError):
        return "command failed"
    if isinstance(exc, FlightAnomaly):
        return "flight anomaly"
    return "failsafe"


def estimator_params(params: ModelParams, vehicle_sysid: int, path=None):
    """configs/estimator.toml (or ``path``) with the planner's confidence, taking telemetry from this
    agent's vehicle system id (the estimator rejects every other id)."""
    from agent.adapters.toml_config import REPO_ROOT, load_sections
    from agent.core.estimation.params import SECTIONS, EstimatorParams

    p = Path(path) if path is not None else REPO_ROOT / "configs" / "estimator.toml"
    secs = load_sections(p, SECTIONS) if p.exists() else {}
    ep = EstimatorParams.from_sections(secs, confidence=params.planner.confidence)
    return dataclasses.replace(ep, input=dataclasses.replace(ep.input, expected_sysid=int(vehicle_sysid)))


def _read_key(path: str) -> bytes | None:
    return load_signing_key(path) if path else None
