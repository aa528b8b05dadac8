"""The Telemetry capability (like MAVSDK-Python's ``drone.telemetry``): every decoded frame of the locked vehicle in,
the vehicle's state out.

:class:`VehicleTelemetry` owns the message intake (:meth:`~VehicleTelemetry.on_message`, the link's callback) and
what it keeps: the :class:`~agent.runtime.common.VehicleView` (position, battery, modes, home, landed state, ...),
each stream's arrival (freshness: a :class:`~agent.runtime.watchdog.StreamWatch`, which the watchdog re-asserts),
PARAM_VALUE by name (:meth:`~VehicleTelemetry.read_params`), what the autopilot said (STATUSTEXT, PX4's EVENT), the
autopilot's boot clock and the reboots it shows (``time_boot_ms`` going back, a BOOT heartbeat, a disarm after a
link loss in flight), and the wind estimator's inputs (position, attitude, the autopilot's own wind once it is
plausible). It implements the Telemetry, AutopilotInfo, MessageIntake and Parameters ports
(:mod:`agent.runtime.ports`): the bounded waits every capability waits in, woken on each position update.

What it shares with the rest of the run is explicit: a :class:`RunState` (the tick that wakes the waits, the stop
request, the pending reboot and the re-synchronization), the ``check`` raised out of every wait (composed by the
agent: stop, reboot, pilot, unobserved), whether the failsafe runs, and the frames it does not keep itself
(COMMAND_ACK, RC_CHANNELS, MISSION_*) and those others act on too (HEARTBEAT, HOME_POSITION), handed to their
subscribers (:meth:`~VehicleTelemetry.subscribe`) after the telemetry's own part.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import math
import struct
import time
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from agent.adapters import mavlink_events
from agent.core.battery import pack_voltage_v
from agent.runtime.common import AUTOPILOT_NAMES, REBOOT_CLOCK_JUMP_MS, LinkLost, VehicleView, _finite
from agent.runtime.frame import BOOT_CLOCKED
from agent.runtime.ports import WALL_CLOCK, Clock, FlightLogPort
from agent.runtime.watchdog import StreamWatch

log = logging.getLogger(__name__)

_INT_PARAM_TYPES = (mav.MAV_PARAM_TYPE_UINT8, mav.MAV_PARAM_TYPE_INT8, mav.MAV_PARAM_TYPE_UINT16,
                    mav.MAV_PARAM_TYPE_INT16, mav.MAV_PARAM_TYPE_UINT32, mav.MAV_PARAM_TYPE_INT32)
WIND_AIRSPEED_BOUND = 1.5   # an autopilot wind implying more airspeed than 1.5 V_A is not the air (_wind_plausible)
AUTOPILOT_SAYS_KEPT = 50    # the latest EVENT / STATUSTEXT texts kept (reasons_since)
# frames handed to subscribers only when they come from the vehicle's own component (a ground station's or a
# camera's HEARTBEAT is not the vehicle's mode; an RC_CHANNELS of another component is not its sticks)
_VEHICLE_COMPONENT_ONLY = frozenset({"HEARTBEAT", "RC_CHANNELS"})


@dataclasses.dataclass
class RunState:
    """What the run's waits share: ``tick`` (set on every position update and by anything that must wake every
    wait: a stop request, a reboot, the vehicle unobserved), the stop request (its first reason and how many),
    the reboot detected and not yet re-synchronized, and whether the re-synchronization is running."""

    tick: asyncio.Event | None = None
    stop_reason: str | None = None
    stop_count: int = 0
    reboot_pending: str | None = None
    resyncing: bool = False

    def wake(self) -> None:
        if self.tick is not None:
            self.tick.set()


class VehicleTelemetry:
    """The Telemetry capability over the locked vehicle's frames.

    ``lp``: ``[link]`` (the vehicle's ids, the heartbeat timeout, the retries of a parameter read, the time
    without the vehicle before the run gives it up); ``run``: the shared :class:`RunState`; ``send(msg)``: a frame
    to the vehicle (PARAM_REQUEST_READ); ``check()``: raised out of every wait (stop, reboot, pilot, unobserved);
    ``failsafe_active()``: the failsafe runs (a lost vehicle is then waited for without limit);
    ``airspeed_m_s()``: the model's V_A (the autopilot's wind cross-check); ``estimator``: the wind estimator fed
    here (a fresh one after a reboot: :attr:`estimator` may change); ``counters``: the run's (reboots, holds,
    wind_rejected); ``streams``: ``[streams]`` (the freshness deadlines)."""

    def __init__(self, lp, streams, run: RunState, log: FlightLogPort, estimator: Any, counters: dict, *,
                 send: Callable[[Any], bool], check: Callable[[], None], failsafe_active: Callable[[], bool],
                 airspeed_m_s: Callable[[], float], clock: Clock = WALL_CLOCK):
        self.lp, self.run, self.log, self.estimator, self.counters = lp, run, log, estimator, counters
        self.send, self._check, self.failsafe_active, self.airspeed_m_s = send, check, failsafe_active, airspeed_m_s
        self.clock = clock
        self.view = VehicleView()
        self.watch = StreamWatch(streams)          # each stream's arrivals (the watchdog's deadlines and rates)
        self.seen: dict[int, float] = {}           # message id -> wall time last accepted (cleared by a reboot)
        self.last_ms: dict[str, int] = {}          # message type -> its latest time_boot_ms
        self.pos_wall = math.nan                   # perf_counter time of the latest position message
        self.params_read: dict[str, float] = {}    # PARAM_VALUE by name (read_params)
        self.autopilot_says: list[tuple[float, str]] = []   # (vehicle t, text) of EVENTs and STATUSTEXTs
        self.on_reboot: list[Callable[[], None]] = []       # called once per detected reboot
        self._subs: dict[str, list[Callable[[Any], None]]] = {}

    # ------------------------------------------------------------------ MessageIntake
    def subscribe(self, msg_type: str, fn: Callable[[Any], None]) -> None:
        """``fn(m)`` for every ``msg_type`` frame, after the telemetry has taken what it keeps of it (HEARTBEAT
        and RC_CHANNELS: the vehicle's component only; a frame the telemetry drops, out of order or of another
        battery, is not handed on)."""
        self._subs.setdefault(msg_type, []).append(fn)

    def on_message(self, m) -> None:
        """One frame of the locked vehicle (the link has checked its system id and, if required, signature)."""
        t = m.get_type()
        v = self.view
        sysid = m.get_srcSystem()
        now = self.clock.monotonic()
        self.seen[m.get_msgId()] = now
        self.watch.seen(m.get_msgId(), now)
        vehicle_component = m.get_srcComponent() == self.lp.vehicle_compid
        if t not in BOOT_CLOCKED and vehicle_component:
            boot_ms = getattr(m, "time_boot_ms", None)   # the autopilot's boot clock (frame.BOOT_CLOCKED)
            if isinstance(boot_ms, int) and boot_ms > 0:
                self.clock_boot(boot_ms, t)
        if t in _VEHICLE_COMPONENT_ONLY and not vehicle_component:
            return
        if t == "HEARTBEAT":
            armed = bool(m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
            if (v.armed and not armed and v.rel_alt_m > 2.0
                    and now - v.last_heartbeat_wall > self.lp.heartbeat_timeout_s):
                # back after a loss, disarmed though it was flying: it restarted (its BOOT heartbeats went
                # out before it knew our address, and ArduPilot streams nothing until asked again)
                self.reboot("disarmed after a link loss while flying")
            v.last_heartbeat_wall = now
            v.heartbeat_signed = bool(getattr(m, "_signed", False))
            v.armed = armed
            v.custom_mode = int(m.custom_mode)
            v.autopilot = int(m.autopilot)
            if m.system_status == mav.MAV_STATE_BOOT and v.system_status > mav.MAV_STATE_BOOT:
                self.reboot("BOOT heartbeat")
            v.system_status = int(m.system_status)
        elif t == "GLOBAL_POSITION_INT":
            if not self.clock_boot(int(m.time_boot_ms), t):
                return
            ts = m.time_boot_ms / 1000.0
            if ts <= 0:
                return
            v.t_s = ts
            v.lat_deg, v.lon_deg = m.lat / 1e7, m.lon / 1e7
            v.rel_alt_m = m.relative_alt / 1000.0
            v.alt_msl_m = m.alt / 1000.0
            v.vn_m_s, v.ve_m_s = m.vx / 100.0, m.vy / 100.0
            v.vd_m_s = m.vz / 100.0
            self.estimator.position(ts, v.vn_m_s, v.ve_m_s, v.rel_alt_m, sysid=sysid)
            self.pos_wall = time.perf_counter()
            self.run.wake()
        elif t == "ATTITUDE":
            if not self.clock_boot(int(m.time_boot_ms), t) or m.time_boot_ms <= 0:
                return
            self.estimator.attitude(m.time_boot_ms / 1000.0, m.roll, m.pitch, m.yaw, sysid=sysid)
        elif t == "WIND":
            if math.isfinite(v.t_s):
                d = math.radians(m.direction)            # where it comes FROM: the air moves toward d + 180
                if self.wind_plausible(-m.speed * math.cos(d), -m.speed * math.sin(d), "WIND"):
                    self.estimator.wind(v.t_s, m.direction, m.speed, sysid=sysid)
        elif t == "WIND_COV":
            if self.wind_plausible(m.wind_x, m.wind_y, "WIND_COV"):
                self.estimator.wind_cov(m.time_usec / 1e6, m.wind_x, m.wind_y, m.var_horiz, sysid=sysid)
        elif t == "BATTERY_STATUS":
            if m.id != 0:        # the first battery (the flight pack) only
                return
            if 0 <= m.battery_remaining <= 100:
                v.battery_pct = float(m.battery_remaining)
            v.battery_energy_consumed_hj = int(m.energy_consumed) if m.energy_consumed >= 0 else -1
            v.battery_current_consumed_mah = int(m.current_consumed) if m.current_consumed >= 0 else -1
            v.battery_current_sensor = int(m.current_battery) not in (-1, -100)   # -1 cA (spec), -1 A (PX4)
            volt = pack_voltage_v(m.voltages)
            if math.isfinite(volt):
                v.battery_voltage_v = volt
        elif t == "SYS_STATUS":
            if not math.isfinite(v.battery_voltage_v):
                v.battery_voltage_v = pack_voltage_v((), m.voltage_battery)
            v.sensors_present = int(m.onboard_control_sensors_present)
            v.sensors_health = int(m.onboard_control_sensors_health)
        elif t == "EXTENDED_SYS_STATE":
            v.landed_state = int(m.landed_state)
        elif t == "HOME_POSITION":
            v.home = (m.latitude / 1e7, m.longitude / 1e7)
            v.home_alt_msl_m = m.altitude / 1000.0
        elif t == "EVENT":
            self._on_event_msg(m)
        elif t == "STATUSTEXT":
            self.autopilot_said(m.text.rstrip("\t\x00 "), m.severity)
        elif t == "AUTOPILOT_VERSION":
            v.flight_sw_version = int(m.flight_sw_version)
        elif t == "PARAM_VALUE":
            self._on_param_value(m)
        for fn in self._subs.get(t, ()):
            fn(m)

    # ------------------------------------------------------------------ the boot clock and reboots
    def clock_boot(self, boot_ms: int, kind: str) -> bool:
        """Track time_boot_ms: a jump back of more than REBOOT_CLOCK_JUMP_MS below the latest of any
        message is a reboot; a frame older than the previous one of its own type is dropped (False)."""
        v = self.view
        if v.boot_ms >= 0 and boot_ms < v.boot_ms - REBOOT_CLOCK_JUMP_MS:
            self.reboot(f"time_boot_ms went back from {v.boot_ms} to {boot_ms}")
            v.boot_ms = boot_ms
            self.last_ms = {kind: boot_ms}
            return True
        if boot_ms < self.last_ms.get(kind, -1):
            return False
        self.last_ms[kind] = boot_ms
        v.boot_ms = max(v.boot_ms, boot_ms)
        return True

    def reboot(self, why: str) -> None:
        """A reboot detected (once until re-synchronized): every stream request and the home are forgotten, the
        estimator starts afresh on the new clock, and every wait is woken (its ``check`` raises)."""
        if self.run.reboot_pending is not None:
            return
        self.run.reboot_pending = why
        self.counters["reboots"] += 1
        self.seen.clear()             # the autopilot forgot every stream request
        for fn in self.on_reboot:
            fn()
        self.view.home = None
        self.log.write({"event": "reboot_detected", "why": why, "t_s": _finite(self.view.t_s, -1.0)})
        est = self.estimator          # a fresh clock: a fresh estimator on it
        self.estimator = type(est)(est.params, backend=est.backend) if hasattr(est, "backend") else type(est)()
        self.view.t_s = math.nan
        self.run.wake()

    # ------------------------------------------------------------------ the autopilot's wind
    def wind_plausible(self, wn: float, we: float, what: str) -> bool:
        """Cross-check an autopilot's wind (north, east: where the air moves) against the vehicle's own motion
        before fusing it: the airspeed it implies, |v_ground - w|, cannot exceed WIND_AIRSPEED_BOUND x V_A (the
        airframe holds about V_A; PX4's EKF2 drag fusion with coefficients that do not fit read a 17-20 m/s
        headwind opposite the ground velocity at 10 m/s: an implied airspeed near 28 m/s). Rejected: counted,
        logged (the first and every 100th), never fused."""
        v = self.view
        if not (math.isfinite(wn) and math.isfinite(we)):
            return True                     # the estimator rejects and counts non-finite values itself
        air = math.hypot(v.vn_m_s - wn, v.ve_m_s - we)
        bound = WIND_AIRSPEED_BOUND * float(self.airspeed_m_s())
        if air <= bound:
            return True
        n = self.counters["wind_rejected"] = self.counters.get("wind_rejected", 0) + 1
        if n == 1 or n % 100 == 0:
            self.log.write({"event": "wind_rejected", "source": what, "wind_ne_m_s": [wn, we],
                            "ground_ne_m_s": [v.vn_m_s, v.ve_m_s], "implied_airspeed_m_s": air, "bound_m_s": bound,
                            "count": n, "t_s": _finite(v.t_s, -1.0)})
        return False

    # ------------------------------------------------------------------ AutopilotInfo
    def autopilot_name(self) -> str:
        return AUTOPILOT_NAMES.get(self.view.autopilot, f"autopilot {self.view.autopilot}")

    def _on_event_msg(self, m) -> None:
        """PX4's EVENT (410): its reasons (arming refused, takeoff not flown, ...) on every link; logged, shown."""
        if m.get_srcSystem() != self.lp.vehicle_sysid:
            return
        name, text = mavlink_events.describe(m.id, m.arguments)
        self.log.write({"event": "autopilot_event", "id": int(m.id), "name": name, "text": text,
                        "t_s": _finite(self.view.t_s, -1.0)})
        if text:
            self.autopilot_said(text, None)

    def autopilot_said(self, text: str, severity) -> None:
        t = _finite(self.view.t_s, -1.0)
        self.autopilot_says = (self.autopilot_says + [(t, text)])[-AUTOPILOT_SAYS_KEPT:]
        if severity is not None:
            self.log.write({"event": "autopilot_text", "severity": int(severity), "text": text, "t_s": t})
        log.info("autopilot: %s", text)

    def reasons_since(self, t_s: float) -> list[str]:
        """What the autopilot said (EVENT / STATUSTEXT) at or after vehicle time ``t_s`` (its reasons for a refusal)."""
        return [x for t, x in self.autopilot_says if t >= t_s - 1e-3 or t < 0]

    # ------------------------------------------------------------------ Parameters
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
        lp = self.lp
        want = [str(n)[:16] for n in names]
        for n in want:
            self.params_read.pop(n, None)
        rounds = lp.command_retries + 1
        t_end = self.clock.monotonic() + max(float(timeout_s), 0.0)
        for r in range(rounds):
            missing = [n for n in want if n not in self.params_read]
            left = t_end - self.clock.monotonic()
            if not missing or left <= 0:
                break
            if self.link_alive():
                for n in missing:
                    self.send(mav.MAVLink_param_request_read_message(lp.vehicle_sysid, lp.vehicle_compid,
                                                                     n.encode("ascii"), -1))
            try:
                await self.wait_for(lambda: all(n in self.params_read for n in missing),
                                    min(left / (rounds - r), left), f"PARAM_VALUE {missing}")
            except TimeoutError:
                continue
        got = {n: self.params_read.get(n) for n in want}
        self.log.write({"event": "params_read", "values": got})
        return got

    # ------------------------------------------------------------------ Telemetry: liveness, freshness, waits
    def link_alive(self) -> bool:
        return self.clock.monotonic() - self.view.last_heartbeat_wall <= self.lp.heartbeat_timeout_s

    def stream_fresh(self, msg_id: int) -> bool:
        """A frame of ``msg_id`` within its deadline (:meth:`StreamWatch.fresh`)."""
        return self.watch.fresh(int(msg_id), self.clock.monotonic())

    def seen_since(self, msg_id: int, t_wall: float) -> bool:
        """A frame of ``msg_id`` accepted at or after wall time ``t_wall`` (and since the latest reboot)."""
        return self.seen.get(msg_id, -math.inf) >= t_wall

    def check(self) -> None:
        self._check()

    def wake(self) -> None:
        """Wake every telemetry wait (they re-check their condition and ``check``)."""
        self.run.wake()

    async def wait_tick(self, timeout_s: float) -> None:
        """Wait for the next position update (or anything that wakes the waits), at most ``timeout_s``."""
        tick = self.run.tick
        if tick is not None:
            tick.clear()
            try:
                await asyncio.wait_for(tick.wait(), timeout_s)
            except asyncio.TimeoutError:
                pass
        else:
            await asyncio.sleep(timeout_s)

    async def wait_for(self, cond, timeout_s: float, what: str, poll_s: float = 0.05) -> None:
        """Wait (wall-time bounded) until ``cond()``; re-checked on every position update, or every poll_s."""
        if self.run.tick is None:
            self.run.tick = asyncio.Event()
        t_end = self.clock.monotonic() + timeout_s
        while True:
            self._check()
            if cond():
                return
            left = t_end - self.clock.monotonic()
            if left <= 0:
                raise TimeoutError(f"timed out after {timeout_s:.0f} s waiting for {what}")
            tick = self.run.tick
            tick.clear()
            try:
                await asyncio.wait_for(tick.wait(), min(poll_s, left))
            except asyncio.TimeoutError:
                pass

    async def wait_flight(self, cond, timeout_s: float, what: str, poll_s: float = 0.05) -> None:
        """:meth:`wait_for` a flight condition, holding while the vehicle is lost: time without a link does
        not count against ``timeout_s``, and the wait goes on once the vehicle is back."""
        left = timeout_s
        while True:
            await self.hold_while_lost()
            t0 = self.clock.monotonic()
            await self.wait_for(lambda: cond() or not self.link_alive(), max(left, 1e-3), what, poll_s)
            if cond():
                return
            left -= self.clock.monotonic() - t0   # the link went down: hold, then wait for the rest

    async def hold_while_lost(self) -> None:
        """Failsafe: with the vehicle lost, send nothing and wait for it to come back (at most
        ``lost_handover_s`` unless the failsafe runs: :class:`LinkLost`)."""
        if self.link_alive():
            return
        self.counters["holds"] += 1
        self.log.write({"event": "link_lost", "t_s": _finite(self.view.t_s, -1.0)})
        t_lost = self.clock.monotonic()
        while not self.link_alive():
            self._check()
            if not self.failsafe_active() and self.clock.monotonic() - t_lost > self.lp.lost_handover_s:
                raise LinkLost(f"vehicle lost for {self.lp.lost_handover_s:.0f} s")
            await self.clock.sleep(0.05)
        self.log.write({"event": "link_restored", "t_s": _finite(self.view.t_s, -1.0)})
        self._check()
