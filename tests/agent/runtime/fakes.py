"""An in-process fake autopilot for unit tests of the agent's logic (no sockets, no subprocess, virtual time).

:class:`FakeAutopilot` implements the Telemetry and Commands ports (``agent/runtime/ports.py``) in memory:
every command is recorded and answered from a script per command id (``"accepted"``, ``"denied"``,
``"none"``: no COMMAND_ACK), an accepted command has its effect on the vehicle (disarm, RTL / LAND descend
and touch down, a mode change), and the vehicle's state (armed, altitude, ``landed_state``, link up, stream
freshness) is set by the test. :class:`VirtualClock` is the Clock port: a sleep advances virtual time at
once and steps the vehicle, so a 30 s failsafe runs in milliseconds. :class:`FakeMission` is the
MissionFrame and SortieHooks ports, :class:`FakeServices` the SortieServices port, :class:`FakeLink` the
link's request-and-ACK under :class:`~agent.runtime.commands.VehicleCommands`. This is a fake for the
capabilities' rules; the process boundary
(pymavlink on a real socket, the simulator, SITL recordings) keeps its own tests.
"""

from __future__ import annotations

import asyncio
import math

from pymavlink.dialects.v20 import ardupilotmega as mav

from agent.runtime.common import GUIDED, LAND_MODE, MODE_PARAMS, RTL_MODE, CommandError, VehicleView
from agent.runtime.pilot import PX4_LAND, PX4_LOITER, PX4_RTL

DENIED = mav.MAV_RESULT_DENIED
MODE_NUMBERS = {"ardupilot": {"guided": GUIDED, "rtl": RTL_MODE, "land": LAND_MODE},
                "px4": {"guided": PX4_LOITER, "rtl": PX4_RTL, "land": PX4_LAND}}


class VirtualClock:
    """Clock port in virtual time: ``sleep`` advances it at once and steps everything registered."""

    def __init__(self, t0: float = 1000.0):
        self.t = float(t0)
        self.on_advance: list = []

    def monotonic(self) -> float:
        return self.t

    async def sleep(self, seconds: float) -> None:
        self.t += max(float(seconds), 0.0)
        for step in self.on_advance:
            step(self.t)
        await asyncio.sleep(0)          # let other tasks run (they see the new time)


class ListLog:
    """FlightLogPort: the records in a list."""

    def __init__(self):
        self.records: list[dict] = []

    def write(self, record: dict) -> None:
        self.records.append(dict(record))

    def events(self, name: str | None = None) -> list[dict]:
        return [r for r in self.records if name is None or r.get("event") == name]


class FakeAutopilot:
    """Telemetry + Commands ports over an in-memory vehicle (ArduCopter's mode numbers unless ``px4``).

    Scripts: ``answers[cmd_id]`` is a list of "accepted" / "denied" / "none" consumed one per command (then
    ``default``). Physics, per virtual second: in RTL or LAND and armed, the vehicle sinks at ``sink_m_s``;
    at 0 m it is on the ground (landed_state ON_GROUND when ``reports_landed``), and disarms by itself
    after ``auto_disarm_after_s`` (None: never)."""

    def __init__(self, clock: VirtualClock, *, armed: bool = True, rel_alt_m: float = 30.0,
                 landed_state: int = mav.MAV_LANDED_STATE_IN_AIR, mode: str | int = "guided",
                 autopilot: str = "ardupilot", sink_m_s: float = 3.0, reports_landed: bool = True,
                 auto_disarm_after_s: float | None = None, climb_m_s: float = 5.0, flies_takeoffs: int = 1000):
        self.clock, self.autopilot = clock, autopilot
        self._view = VehicleView(t_s=100.0, lat_deg=47.0, lon_deg=8.0, rel_alt_m=rel_alt_m, armed=armed,
                                 last_heartbeat_wall=clock.t, home=(47.0, 8.0), home_alt_msl_m=400.0,
                                 landed_state=landed_state, vd_m_s=0.0, battery_pct=50.0,
                                 system_status=mav.MAV_STATE_STANDBY)
        self._view.custom_mode = self.mode_number(mode) if isinstance(mode, str) else int(mode)
        self.alive = True
        self.fresh: dict[int, bool] = {}        # msg id -> fresh (default: fresh)
        self.answers: dict[int, list[str]] = {}
        self.default = "accepted"
        self.sent: list[tuple[int, tuple, str]] = []
        self.sink_m_s, self.reports_landed, self.auto_disarm_after_s = sink_m_s, reports_landed, auto_disarm_after_s
        self.climb_m_s, self.flies_takeoffs = climb_m_s, flies_takeoffs   # accepted takeoffs it flies (then: none)
        self._climb_to: float | None = None
        self.said: list[tuple[float, str]] = []  # (vehicle t, text): the autopilot's reasons (AutopilotInfo)
        self._ground_since: float | None = None
        self._t_last = clock.t
        self.raise_in_check: BaseException | None = None
        clock.on_advance.append(self.step)

    # ------------------------------------------------------------ the vehicle
    def mode_number(self, name: str) -> int:
        return MODE_NUMBERS[self.autopilot][name]

    def step(self, now: float) -> None:
        dt, self._t_last = now - self._t_last, now
        v = self._view
        v.t_s += dt
        if self.alive:
            v.last_heartbeat_wall = now
        if self._climb_to is not None and v.armed:
            v.rel_alt_m = min(v.rel_alt_m + self.climb_m_s * dt, self._climb_to)
            v.landed_state = mav.MAV_LANDED_STATE_IN_AIR
            if v.rel_alt_m >= self._climb_to:
                self._climb_to = None
        descending = v.custom_mode in (self.mode_number("rtl"), self.mode_number("land"))
        if v.armed and descending and v.rel_alt_m > 0.0:
            v.rel_alt_m = max(v.rel_alt_m - self.sink_m_s * dt, 0.0)
            v.vd_m_s = self.sink_m_s if v.rel_alt_m > 0.0 else 0.0
            if v.rel_alt_m > 0.0:
                v.landed_state = mav.MAV_LANDED_STATE_LANDING
        if v.rel_alt_m <= 0.0:
            if self.reports_landed:
                v.landed_state = mav.MAV_LANDED_STATE_ON_GROUND
            self._ground_since = now if self._ground_since is None else self._ground_since
            if v.armed and self.auto_disarm_after_s is not None and \
                    now - self._ground_since >= self.auto_disarm_after_s:
                v.armed = False
        else:
            self._ground_since = None

    def commands(self, cmd: int | None = None) -> list[tuple[int, tuple, str]]:
        return [c for c in self.sent if cmd is None or c[0] == cmd]

    def names(self) -> list[str]:
        return [c[2] for c in self.sent]

    # ------------------------------------------------------------ VehicleState / Telemetry
    @property
    def view(self) -> VehicleView:
        return self._view

    def wake(self) -> None:
        pass

    def link_alive(self) -> bool:
        return self.alive

    def stream_fresh(self, msg_id: int) -> bool:
        return self.alive and self.fresh.get(int(msg_id), True)

    def check(self) -> None:
        if self.raise_in_check is not None:
            raise self.raise_in_check

    async def wait_for(self, cond, timeout_s: float, what: str, poll_s: float = 0.05) -> None:
        t_end = self.clock.monotonic() + timeout_s
        while True:
            self.check()
            if cond():
                return
            left = t_end - self.clock.monotonic()
            if left <= 0:
                raise TimeoutError(f"timed out after {timeout_s:.0f} s waiting for {what}")
            await self.clock.sleep(min(poll_s, left))

    async def wait_flight(self, cond, timeout_s: float, what: str, poll_s: float = 0.05) -> None:
        await self.wait_for(cond, timeout_s, what, poll_s)

    async def wait_tick(self, timeout_s: float) -> None:
        await self.clock.sleep(timeout_s)

    async def hold_while_lost(self, poll_s: float = 0.05) -> None:
        """While the link is down, wait (virtual time; the test brings it back, e.g. from ``clock.on_advance``)."""
        while not self.alive:
            self.check()
            await self.clock.sleep(poll_s)

    # ------------------------------------------------------------ Commands
    async def command(self, cmd: int, params=(0, 0, 0, 0, 0, 0, 0), *, use_int: bool = False, frame: int = 0,
                      name: str = "") -> int:
        self.check()
        if not self.alive:
            raise CommandError(None, f"{name or cmd} (vehicle lost: not sent)")
        self.sent.append((int(cmd), tuple(params), name))
        script = self.answers.get(int(cmd))
        answer = script.pop(0) if script else self.default
        await self.clock.sleep(0.05)                    # the ACK's round trip
        if answer == "none":
            raise CommandError(None, name or str(cmd))
        if answer == "denied":
            raise CommandError(DENIED, name or str(cmd))
        self._apply(int(cmd), tuple(params))
        return mav.MAV_RESULT_ACCEPTED

    def _apply(self, cmd: int, params: tuple) -> None:
        v = self._view
        if cmd == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            v.armed = bool(params[0])
        elif cmd == mav.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            v.custom_mode = self.mode_number("rtl")
        elif cmd == mav.MAV_CMD_NAV_LAND:
            v.custom_mode = self.mode_number("land")
        elif cmd == mav.MAV_CMD_DO_REPOSITION:
            v.custom_mode = self.mode_number("guided")
        elif cmd == mav.MAV_CMD_NAV_TAKEOFF and v.armed:
            v.custom_mode = self.mode_number("guided")
            if self.flies_takeoffs > 0:
                self.flies_takeoffs -= 1
                alt = float(params[6])
                self._climb_to = alt - v.home_alt_msl_m if self.autopilot == "px4" else alt
        elif cmd == mav.MAV_CMD_DO_SET_MODE:
            for n, (main, sub) in MODE_PARAMS[self.autopilot].items():
                if (int(params[1]), int(params[2])) == (main, sub):
                    v.custom_mode = self.mode_number(n)

    # ------------------------------------------------------------ AutopilotInfo
    def autopilot_name(self) -> str:
        return self.autopilot

    def reasons_since(self, t_s: float) -> list[str]:
        return [x for t, x in self.said if t >= t_s - 1e-3 or t < 0]

    async def set_mode(self, mode: int | str) -> None:
        main, sub = MODE_PARAMS[self.autopilot][mode] if isinstance(mode, str) else (int(mode), 0)
        await self.command(mav.MAV_CMD_DO_SET_MODE, (mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub, 0, 0, 0, 0),
                           name=f"set_mode({mode})")

    async def goto(self, n: float, e: float) -> None:
        await self.command(mav.MAV_CMD_DO_REPOSITION, (-1, mav.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, 0, math.nan,
                                                       0, 0, 30.0), use_int=True, name="reposition")

    async def safe(self, make_call, no_ack_rounds: int = 2):
        """The agent's rule: hold while lost (here: nothing to hold for), an unanswered command gets
        ``no_ack_rounds`` more rounds, a refusal is raised."""
        while True:
            self.check()
            try:
                return await make_call()
            except CommandError as exc:
                if self.alive:
                    if exc.result is not None or no_ack_rounds <= 0:
                        raise
                    no_ack_rounds -= 1


class FakeLink:
    """The request-and-ACK of :class:`~agent.runtime.link.VehicleLink` (what :class:`VehicleCommands` sends through):
    every request recorded as ``(cmd, params, use_int, frame, name)`` and answered from ``answers`` ("accepted",
    "denied", "none": no COMMAND_ACK), one per request, then "accepted"."""

    def __init__(self, answers: list[str] | None = None):
        self.answers = list(answers or [])
        self.requests: list[tuple] = []

    async def command(self, cmd: int, params=(0, 0, 0, 0, 0, 0, 0), *, use_int: bool = False, frame: int = 0,
                      name: str = "") -> int:
        self.requests.append((int(cmd), tuple(params), use_int, frame, name))
        await asyncio.sleep(0)
        answer = self.answers.pop(0) if self.answers else "accepted"
        if answer == "none":
            raise CommandError(None, name or str(cmd))
        if answer == "denied":
            raise CommandError(DENIED, name or str(cmd))
        return mav.MAV_RESULT_ACCEPTED


class FakeMission:
    """MissionFrame + SortieHooks + LaunchHooks: one node (0, the depot) at the vehicle's position."""

    def __init__(self, origin=(47.0, 8.0)):
        self._origin = origin
        self.failed: list[str] = []
        self.landings: list[str] = []
        self.launches = 0
        self.cruise_speed_set = 0

    def launched(self) -> None:
        self.launches += 1

    async def set_cruise_speed(self) -> None:
        self.cruise_speed_set += 1

    @property
    def origin(self):
        return self._origin

    def latlon_of(self, n: float, e: float) -> tuple[float, float]:
        return self._origin[0] + n / 111_000.0, self._origin[1] + e / 75_000.0

    def node_ne_m(self, node: int) -> tuple[float, float]:
        return (0.0, 0.0)

    def nearest_node(self, lat: float, lon: float) -> tuple[int | None, float]:
        return 0, 0.0

    def alt_ref_msl_m(self) -> float:
        return 400.0

    def rtl_node(self) -> int:
        return 0

    def failsafe_started(self, reason: str) -> None:
        self.failed.append(reason)

    def book_landing(self, how: str) -> None:
        self.landings.append(how)


class FakeServices:
    """SortieServices: the rest of the agent as the sortie's effects see it. The vehicle's local position is
    ``ne`` (set by the test); no estimator, no fleet, no pack; the launch, failsafe and return point are
    recorded, the link is never lost, every position fresh."""

    def __init__(self, ne=(0.0, 0.0), autopilot: str = "ardupilot"):
        self.ne = tuple(float(x) for x in ne)
        self.autopilot = autopilot
        self.estimator = None
        self.fleet = None
        self.pack: tuple[float, float] | None = None
        self.evidence = None
        self.routes: list[list[int]] = []
        self.calls: list[tuple] = []

    def pos_wall(self) -> float:
        return math.nan

    def failsafe_active(self) -> bool:
        return False

    def ne_of(self, lat: float, lon: float) -> tuple[float, float]:
        return self.ne

    def autopilot_name(self) -> str:
        return self.autopilot

    async def hold_while_lost(self) -> None:
        pass

    async def wait_fresh(self, msg_ids=(33,), what: str = "a fresh position") -> None:
        pass

    async def upload_route(self, path: list[int]) -> bool:
        self.routes.append(list(path))
        return True

    async def launch(self, alt_m: float) -> None:
        self.calls.append(("launch", alt_m))

    async def failsafe(self, reason: str, *, land: bool = False, label: str = "failsafe") -> str:
        self.calls.append(("failsafe", reason, land))
        return "on_ground"

    async def set_return_point(self, node: int, label: str) -> int | None:
        self.calls.append(("set_return_point", node))
        return node

    async def read_params(self, names: list[str], timeout_s: float) -> dict[str, float | None]:
        return {n: None for n in names}

    async def speed_limit(self) -> dict:
        return {"v_m_s": math.inf}
