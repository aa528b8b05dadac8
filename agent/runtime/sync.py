"""The connection to a vehicle (at start and after a reboot): wait for it, identify it (AUTOPILOT_VERSION), request the
streams it has at the agent's rates (SET_MESSAGE_INTERVAL, PX4's heavy onboard defaults stopped) and check each
arrives, then wait for home and position. Like MAVSDK-Python's ``telemetry.set_rate_*``: its own object over the
Telemetry and Commands ports, writing what it requested where the stream watchdog reads it (each stream's state
and requested rate)."""

from __future__ import annotations

import math
from typing import Protocol

from pymavlink.dialects.v20 import ardupilotmega as mav

from agent.runtime.common import STREAMS_BY_AUTOPILOT, CommandError, _finite
from agent.runtime.ports import WALL_CLOCK, AutopilotInfo, Clock, Commands, FlightLogPort, Telemetry
from agent.runtime.watchdog import StreamWatch

# PX4's heavy onboard defaults a companion does not use (HIGHRES_IMU, ATTITUDE_QUATERNION, ODOMETRY,
# ACTUATOR/SERVO, ATTITUDE_TARGET, DISTANCE_SENSOR, POSITION_TARGET_LOCAL_NED, SERVO_OUTPUT_RAW, TIMESYNC, ...,
# LOCAL_POSITION_NED): stopped after the connection (``../shared/data/px4-sitl/``, about 410 -> 40 messages/s).
# LOCAL_POSITION_NED (30 Hz) first, and GPS_RAW_INT (8 Hz) and MISSION_CURRENT, which the agent never reads,
# too: every frame the agent receives costs it a decode, and on an accelerated SITL (60x) these three alone
# were 2,300 datagrams/s of wall time, enough to overflow its socket while its loop is stalled
PX4_HEAVY_DEFAULTS = (32, 24, 105, 31, 331, 141, 83, 132, 85, 36, 111, 12901, 12904, 332, 42)


class SyncTelemetry(Telemetry, AutopilotInfo, Protocol):
    """What the connection reads of the telemetry: the view, the waits, the autopilot's name, and whether a stream
    arrived since a request (:meth:`agent.runtime.telemetry.VehicleTelemetry.seen_since`)."""

    def seen_since(self, msg_id: int, t_wall: float) -> bool: ...


class VehicleSync:
    """Connection and stream requests. ``lp``: ``[link]`` (the STANDBY and stream timeouts); ``tel``, ``cmd``,
    ``log``: the ports; ``streams``: message id -> 'ok' | 'refused' | 'missing' (the watchdog's, which it keeps up
    to date after); ``watch``: each requested stream's rate and whether it is needed (its deadlines)."""

    def __init__(self, lp, tel: SyncTelemetry, cmd: Commands, log: FlightLogPort, streams: dict[int, str],
                 watch: StreamWatch, clock: Clock = WALL_CLOCK):
        self.lp, self.tel, self.cmd, self.log, self.streams, self.watch = lp, tel, cmd, log, streams, watch
        self.clock = clock

    async def sync_vehicle(self, timeout_s: float) -> None:
        """Wait for the vehicle, identify it, request the streams it has and check they arrive; then wait
        for home and position. Used at connection and after a reboot."""
        lp = self.lp
        await self.tel.wait_for(self.tel.link_alive, timeout_s, "the vehicle's HEARTBEAT")
        try:   # ArduPilot accepts stream requests during BOOT but may never start them: wait for STANDBY
            await self.tel.wait_for(lambda: self.tel.view.system_status >= mav.MAV_STATE_STANDBY,
                                    lp.standby_timeout_s, "a STANDBY heartbeat")
        except TimeoutError:
            self.log.write({"event": "no_standby", "system_status": self.tel.view.system_status})
        name = self.tel.autopilot_name()
        try:
            await self.cmd.command(mav.MAV_CMD_REQUEST_MESSAGE,
                                   (mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0),
                                   name="request_message(AUTOPILOT_VERSION)")
            await self.tel.wait_for(lambda: self.tel.view.flight_sw_version is not None, lp.stream_timeout_s,
                                    "AUTOPILOT_VERSION")
        except (CommandError, TimeoutError) as exc:   # optional: identification by the HEARTBEAT alone
            self.log.write({"event": "autopilot_version_unavailable", "why": str(exc)})
        fsw = self.tel.view.flight_sw_version
        self.log.write({"event": "autopilot", "autopilot": name, "heartbeat_autopilot": self.tel.view.autopilot,
                        "flight_sw_version": None if fsw is None else
                        f"{fsw >> 24 & 255}.{fsw >> 16 & 255}.{fsw >> 8 & 255}"})
        plan: tuple[tuple[int, int, bool], ...] = STREAMS_BY_AUTOPILOT.get(name, STREAMS_BY_AUTOPILOT["px4"])
        have = {i for i, _, _ in plan}
        # landed_state (touchdown, takeoff confirmation) and SYS_STATUS (estimator health before arming)
        plan = tuple(plan) + tuple(x for x in ((245, 2, False), (1, 1, False)) if x[0] not in have)
        if name == "px4":
            # PX4 streams ~35 messages (410/s) on the onboard link unasked: the fast ones first set to our rates,
            # then its heavy defaults stopped (interval -1), as the recorded companion did
            fast = (33, 30)
            plan = tuple(x for x in plan if x[0] in fast) + tuple(x for x in plan if x[0] not in fast)
            await self.request_streams(plan[:2])
            await self.stop_streams(PX4_HEAVY_DEFAULTS)
            plan = plan[2:]
        await self.request_streams(plan)
        await self.tel.wait_for(lambda: self.tel.view.home is not None and math.isfinite(self.tel.view.t_s),
                                timeout_s, "HOME_POSITION and GLOBAL_POSITION_INT")

    async def stop_streams(self, msg_ids) -> None:
        """SET_MESSAGE_INTERVAL -1 for each (best effort: a refusal or no answer is logged, never fatal)."""
        refused = []
        for msg_id in msg_ids:
            try:
                await self.cmd.safe(lambda: self.cmd.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL,
                                                             (msg_id, -1, 0, 0, 0, 0, 0),
                                                             name=f"stop_stream({msg_id})"), no_ack_rounds=0)
            except CommandError as exc:
                refused.append((msg_id, exc.result))
        self.log.write({"event": "streams_stopped", "msg_ids": list(msg_ids), "refused": refused})

    async def request_streams(self, plan) -> None:
        """SET_MESSAGE_INTERVAL for each stream; a refusal of an optional one is logged, not fatal. Each
        accepted stream must then arrive within ``stream_timeout_s``; a missing one is requested once more."""
        lp = self.lp
        wanted = []
        for msg_id, hz, needed in plan:
            try:
                await self.cmd.safe(lambda: self.cmd.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL,
                                                             (msg_id, 1e6 / hz, 0, 0, 0, 0, 0),
                                                             name=f"set_message_interval({msg_id})"), no_ack_rounds=0)
                wanted.append((msg_id, hz, needed))
            except CommandError as exc:
                if exc.result is None:   # unanswered (a loaded link): whether the stream arrives decides
                    self.log.write({"event": "no_ack", "call": exc.call, "t_s": _finite(self.tel.view.t_s, -1.0)})
                    wanted.append((msg_id, hz, needed))
                    continue
                if needed:
                    raise
                self.streams[msg_id] = "refused"
                self.log.write({"event": "stream_refused", "msg_id": msg_id, "why": str(exc)})
        t_req = self.clock.monotonic()
        wanted0 = list(wanted)
        for attempt in (0, 1):
            try:
                await self.tel.wait_for(lambda: all(self.tel.seen_since(i, t_req) for i, _, _ in wanted),
                                        lp.stream_timeout_s, "the requested streams")
            except TimeoutError:
                pass
            missing = [(i, hz, n) for i, hz, n in wanted if not self.tel.seen_since(i, t_req)]
            for i, _, _ in wanted:
                if (i, _, _) not in missing:
                    self.streams[i] = "ok"
            if not missing:
                break
            if attempt == 0:
                self.log.write({"event": "stream_missing", "msg_ids": [i for i, _, _ in missing], "retry": True})
                for i, hz, _ in missing:
                    try:
                        await self.cmd.safe(lambda: self.cmd.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL,
                                                                     (i, 1e6 / hz, 0, 0, 0, 0, 0),
                                                                     name=f"set_message_interval({i})"),
                                            no_ack_rounds=0)
                    except CommandError:
                        pass
                wanted = missing
                t_req = self.clock.monotonic()
        now = self.clock.monotonic()
        gone = {i for i, _, _ in missing}
        for msg_id, hz, needed in wanted0:   # the watchdog's deadlines: every requested stream that arrived
            if msg_id not in gone:
                self.watch.requested(msg_id, hz, needed, now)
        if not missing:
            return
        for i, _, _ in missing:
            self.streams[i] = "missing"
        self.log.write({"event": "stream_missing", "msg_ids": [i for i, _, _ in missing], "retry": False})
        needed = [i for i, _, n in missing if n]
        if needed:
            raise CommandError(None, f"streams {needed} requested twice and never arrived")

