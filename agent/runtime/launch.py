"""The launch (like MAVSDK's ``action.arm`` / ``action.takeoff``, with the agent's retries): wait until the vehicle
is ready, GUIDED, arm, NAV_TAKEOFF in the autopilot's frame, and confirm that the takeoff is flown
(:class:`Launch`, a capability the agent composes)."""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import ardupilotmega as mav

from agent.runtime.common import CommandError, FlightAnomaly, _finite
from agent.runtime.ports import (WALL_CLOCK, AutopilotInfo, Clock, Commands, FlightLogPort, Ground, LaunchHooks,
                                 MissionFrame, Telemetry)


class Launch:
    """The launch capability. Ports: ``tel`` (the view, bounded waits), ``cmd`` (mode, arm, takeoff, disarm),
    ``log``, ``ground`` (touchdown evidence: an armed vehicle not in the air), ``frame`` (the origin latched, the
    altitude reference), ``autopilot`` (its name and its reasons for a refusal), ``hooks`` (the sortie is in
    flight; the cruise speed once airborne); ``cfg`` is the agent's configuration (data)."""

    def __init__(self, cfg, tel: Telemetry, cmd: Commands, log: FlightLogPort, ground: Ground, frame: MissionFrame,
                 autopilot: AutopilotInfo, hooks: LaunchHooks, clock: Clock = WALL_CLOCK):
        self.cfg, self.tel, self.cmd, self.log, self.ground = cfg, tel, cmd, log, ground
        self.frame, self.autopilot, self.hooks, self.clock = frame, autopilot, hooks, clock

    async def launch(self, alt_m: float) -> None:
        """GUIDED, arm, NAV_TAKEOFF right after the arm ACK, climb to ``alt_m``. ArduCopter refuses to arm
        before its EKF uses GPS and disarms an armed copter that has not taken off after DISARM_DELAY (10 s of
        vehicle time; NAV_TAKEOFF is then FAILED): a refused arm or takeoff, or the vehicle found disarmed on
        the ground before it climbed, is re-armed and retried ``takeoff_retries`` times, ``takeoff_retry_wait_s``
        of vehicle time apart, each logged (``takeoff_retry``). Raises the last refusal after that."""
        fp = self.cfg.flight
        await self.wait_ready()
        t_ready_end = self.clock.monotonic() + fp.ready_timeout_s
        attempt = -1
        while attempt < fp.takeoff_retries:
            attempt += 1
            last = attempt == fp.takeoff_retries
            t_try = _finite(self.tel.view.t_s, -1.0)
            try:
                await self.cmd.safe(lambda: self.cmd.set_mode("guided"))   # PX4: Hold (a takeoff left AUTO/TAKEOFF)
                try:
                    await self.cmd.safe(lambda: self.cmd.command(mav.MAV_CMD_COMPONENT_ARM_DISARM,
                                                                 (1, 0, 0, 0, 0, 0, 0), name="arm"))
                except CommandError as exc:
                    if exc.result is not None and self.clock.monotonic() < t_ready_end:
                        # the pre-arm checks are the autopilot's: a refused ARM (ArduCopter "Need Position
                        # Estimate", PX4 "Resolve system health failures") waits, within ready_timeout_s
                        self.log.write({"event": "arm_refused", "result": exc.result,
                                        "t_s": _finite(self.tel.view.t_s, -1.0),
                                        "autopilot": self.autopilot.reasons_since(t_try)[-3:]})
                        attempt -= 1
                        t0 = self.tel.view.t_s
                        await self.tel.wait_for(lambda: self.tel.view.t_s >= t0 + fp.takeoff_retry_wait_s,
                                                fp.takeoff_timeout_s, "the pre-arm retry wait")
                        continue
                    raise
                await self.cmd.safe(lambda: self.cmd.command(mav.MAV_CMD_NAV_TAKEOFF, self.takeoff_params(alt_m),
                                                             name="takeoff"))
            except CommandError as exc:
                if last or exc.result is None:     # unanswered: safe() already retried it
                    said = self._said(t_try)
                    if said:                       # the autopilot's reasons in the exit message
                        exc.args = (str(exc) + said,)
                    raise
                why = str(exc) + self._said(t_try)
            else:
                if attempt == 0:
                    self.hooks.launched()              # the sortie is in flight (the fleet's ledger)
                t_ack = self.clock.monotonic()
                climbed = lambda: self.tel.view.rel_alt_m >= 0.9 * alt_m                        # noqa: E731
                # disarmed before climbing: a heartbeat sent after the takeoff ACK says disarmed
                dropped = lambda: self.tel.view.last_heartbeat_wall > t_ack and not self.tel.view.armed  # noqa: E731
                started = await self.takeoff_started(alt_m)
                if started:
                    await self.tel.wait_flight(lambda: climbed() or dropped(), fp.takeoff_timeout_s, "takeoff altitude")
                if started and climbed():
                    await self.hooks.set_cruise_speed()
                    return
                why = ("disarmed on the ground before climbing" if started else
                       f"takeoff accepted but not flown within {fp.takeoff_confirm_s:g} s") + self._said(t_try)
                if not started and self.tel.view.armed and not self._in_air():
                    # PX4 acknowledges takeoffs it will not fly: never leave it armed in AUTO/TAKEOFF
                    try:
                        await self.cmd.safe(lambda: self.cmd.command(mav.MAV_CMD_COMPONENT_ARM_DISARM,
                                                                     (0, 0, 0, 0, 0, 0, 0),
                                                                     name="disarm (takeoff not flown)"),
                                            no_ack_rounds=0)
                    except CommandError as exc:      # its auto-disarm follows (COM_DISARM_PRFLT)
                        self.log.write({"event": "disarm_refused", "attempt": 0, "result": exc.result})
                if last:
                    raise FlightAnomaly(f"{why}, after {attempt + 1} takeoffs")
            self.log.write({"event": "takeoff_retry", "attempt": attempt + 1, "why": why,
                            "t_s": _finite(self.tel.view.t_s, -1.0), "armed": self.tel.view.armed})
            t0 = self.tel.view.t_s
            await self.tel.wait_for(lambda: self.tel.view.t_s >= t0 + fp.takeoff_retry_wait_s, fp.takeoff_timeout_s,
                                    "the takeoff retry wait")

    def _in_air(self) -> bool:
        return self.tel.view.armed and not self.ground.touched_down()

    def _said(self, t_s: float) -> str:
        r = self.autopilot.reasons_since(t_s)
        return f" (autopilot: {'; '.join(r[-4:])})" if r else ""

    def takeoff_params(self, alt_m: float) -> tuple:
        """NAV_TAKEOFF params in the autopilot's frame. PX4: param7 AMSL (home's altitude + alt_m), param5/6 NaN
        (here: 0, 0 is a point it would never start toward), yaw NaN. ArduPilot: param7 relative to home."""
        if self.autopilot.autopilot_name() == "px4":
            ref = self.frame.alt_ref_msl_m()
            if not math.isfinite(ref):
                raise CommandError(None, "takeoff (no altitude reference: no HOME_POSITION altitude)")
            return (0, 0, 0, math.nan, math.nan, math.nan, ref + alt_m)
        return (0, 0, 0, math.nan, 0, 0, alt_m)

    async def takeoff_started(self, alt_m: float) -> bool:
        """True once the takeoff shows: landed_state TAKEOFF / IN_AIR, or 1 m of climb, within
        ``takeoff_confirm_s`` of vehicle time and at least 1 s of wall time (telemetry read late by a loaded
        companion on an accelerated simulation is not a takeoff that failed). PX4 answers ACCEPTED to takeoffs
        it will not fly."""
        fp = self.cfg.flight
        v = self.tel.view
        t0, a0, w0 = v.t_s, v.rel_alt_m, self.clock.monotonic()
        ok = lambda: (v.landed_state in (mav.MAV_LANDED_STATE_TAKEOFF, mav.MAV_LANDED_STATE_IN_AIR)  # noqa: E731
                      or v.rel_alt_m >= min(a0 + 1.0, 0.9 * alt_m))
        late = lambda: v.t_s >= t0 + fp.takeoff_confirm_s and self.clock.monotonic() >= w0 + 1.0          # noqa: E731
        # disarmed: a HEARTBEAT sent after the takeoff's ACK says so (ArduCopter's armed bit arrives with its next
        # 1 Hz heartbeat, after the ARM and takeoff ACKs: the bit seen now may be the old one)
        dropped = lambda: v.last_heartbeat_wall > w0 and not v.armed                                # noqa: E731
        try:
            await self.tel.wait_flight(lambda: ok() or late() or dropped(), fp.takeoff_timeout_s,
                                       "the takeoff to start")
        except TimeoutError:
            return False
        started = ok()
        self.log.write({"event": "takeoff_started" if started else "takeoff_not_started", "t_s": _finite(v.t_s, -1.0),
                        "landed_state": v.landed_state, "rel_alt_m": _finite(v.rel_alt_m, -1.0)})
        return started

    def ready_missing(self) -> list[str]:
        """What the vehicle still lacks before arming (empty: ready): a global position, HOME_POSITION, a
        healthy estimator (SYS_STATUS: GPS, AHRS and, where present, the pre-arm bit healthy), PX4 STANDBY
        (UNINIT is PX4's 'pre-flight checks not passing')."""
        v = self.tel.view
        out = []
        if not (math.isfinite(v.lat_deg) and math.isfinite(v.t_s)) or (v.lat_deg == 0.0 and v.lon_deg == 0.0):
            out.append("global position")
        if v.home is None or v.home == (0.0, 0.0) or self.frame.origin is None:
            out.append("HOME_POSITION")
        if v.sensors_health >= 0:
            for bit, what in ((mav.MAV_SYS_STATUS_SENSOR_GPS, "GPS"), (mav.MAV_SYS_STATUS_AHRS, "AHRS/EKF"),
                              (mav.MAV_SYS_STATUS_PREARM_CHECK, "pre-arm checks")):
                if v.sensors_present & bit and not v.sensors_health & bit:
                    out.append(f"{what} unhealthy")
        if self.autopilot.autopilot_name() == "px4" and not v.armed and v.system_status != mav.MAV_STATE_STANDBY:
            out.append(f"PX4 pre-flight checks (system_status {v.system_status}, not STANDBY)")
        return out

    async def wait_ready(self) -> None:
        """Before arming: wait (``ready_timeout_s`` of wall time, progress logged every 5 s) until
        :meth:`ready_missing` is empty; else a preflight blocker naming what is missing and what the autopilot
        said. Returns at once when ready or already armed (taken over)."""
        from agent.runtime.preflight import PreflightBlocked

        fp = self.cfg.flight
        t0 = self.clock.monotonic()
        t_said = _finite(self.tel.view.t_s, -1.0)
        nxt = t0
        while True:
            self.tel.check()
            missing = [] if self.tel.view.armed else self.ready_missing()
            now = self.clock.monotonic()
            if not missing:
                if now - t0 > 0.05:
                    self.log.write({"event": "ready", "waited_s": round(now - t0, 2),
                                    "t_s": _finite(self.tel.view.t_s, -1.0)})
                return
            if now - t0 > fp.ready_timeout_s:
                raise PreflightBlocked(f"vehicle not ready after {fp.ready_timeout_s:g} s: {', '.join(missing)}"
                                       + self._said(t_said))
            if now >= nxt:
                self.log.write({"event": "waiting_ready", "missing": missing, "waited_s": round(now - t0, 1),
                                "t_s": _finite(self.tel.view.t_s, -1.0),
                                "autopilot": self.autopilot.reasons_since(t_said)[-3:]})
                nxt = now + 5.0
            await self.clock.sleep(0.05)
