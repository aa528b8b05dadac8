"""The Commands port as its own object (like MAVSDK-Python's ``drone.action``): COMMAND_LONG / COMMAND_INT with the
agent's own ACK, timeout and resends (the :class:`~agent.runtime.link.VehicleLink` request), DO_SET_MODE in the
identified autopilot's numbering, DO_REPOSITION in its frame, and ``safe``: hold while the vehicle is lost, more
rounds for an unanswered command. The capabilities receive this object as their ``cmd`` port; it is given only
what it uses, each as a narrow callable or port."""

from __future__ import annotations

import math
from collections.abc import Awaitable, Callable
from typing import Any, Protocol

from pymavlink.dialects.v20 import ardupilotmega as mav

from agent.runtime.common import MODE_PARAMS, CommandError, _finite
from agent.runtime.ports import FlightLogPort, MissionFrame, VehicleState


class CommandRequest(Protocol):
    """What sends one request and waits for its own COMMAND_ACK (:meth:`VehicleLink.command`)."""

    async def command(self, cmd: int, params: Any = (0, 0, 0, 0, 0, 0, 0), *, use_int: bool = False,
                      frame: int = 0, name: str = "") -> int: ...


class LinkWatch(VehicleState, Protocol):
    """What the commands read of the telemetry: the view, link liveness, the stop/reboot/pilot check raised out of
    every wait, and the hold while the vehicle is lost."""

    def link_alive(self) -> bool: ...

    def check(self) -> None: ...

    async def hold_while_lost(self) -> None: ...


class VehicleCommands:
    """The Commands port (:class:`agent.runtime.ports.Commands`).

    ``link``: the request with its ACK (a :class:`~agent.runtime.link.VehicleLink`); ``tel``: the view, liveness,
    ``check`` and the hold while lost; ``log``: the flight log; ``frame``: the mission frame (lat/lon of a point,
    the altitude reference); ``autopilot()``: 'ardupilot' | 'px4' | ...; ``gate(cmd, params, name)``: raises
    instead of fighting a pilot (:meth:`PilotControl.gate`); ``cruise_alt_m``: the cruise altitude above home;
    ``reposition_speed_m_s()``: the leg's speed for DO_REPOSITION param1; ``on_goto()``: called before every
    DO_REPOSITION (the decision latency is measured there)."""

    def __init__(self, link: CommandRequest, tel: LinkWatch, log: FlightLogPort, frame: MissionFrame, *,
                 autopilot: Callable[[], str], gate: Callable[[int, Any, str], None], cruise_alt_m: float,
                 reposition_speed_m_s: Callable[[], float], on_goto: Callable[[], None] = lambda: None):
        self.link, self.tel, self.log, self.frame = link, tel, log, frame
        self.autopilot, self.gate, self.cruise_alt_m = autopilot, gate, float(cruise_alt_m)
        self.reposition_speed_m_s, self.on_goto = reposition_speed_m_s, on_goto

    async def command(self, cmd: int, params: Any = (0, 0, 0, 0, 0, 0, 0), *, use_int: bool = False,
                      frame: int = 0, name: str = "") -> int:
        """COMMAND_LONG / COMMAND_INT with the agent's own ACK, timeout and retries (:meth:`VehicleLink.command`);
        never sent to a vehicle the agent cannot hear, nor against a pilot."""
        self.tel.check()
        if not self.tel.link_alive():
            raise CommandError(None, f"{name or cmd} (vehicle lost: not sent)")
        self.gate(cmd, params, name)     # never fight a pilot
        return await self.link.command(cmd, params, use_int=use_int, frame=frame, name=name)

    async def set_mode(self, mode: int | str) -> None:
        """DO_SET_MODE: an ArduCopter custom mode number, or 'guided' / 'rtl' / 'land' in the identified
        autopilot's own numbering (ArduPilot's unless it is PX4)."""
        if isinstance(mode, str):
            main, sub = MODE_PARAMS["px4" if self.autopilot() == "px4" else "ardupilot"][mode]
        else:
            main, sub = int(mode), 0
        await self.command(mav.MAV_CMD_DO_SET_MODE, (mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub, 0, 0, 0, 0),
                           name=f"set_mode({mode})")

    async def goto(self, n: float, e: float) -> None:
        """DO_REPOSITION to the mission frame's (n, e) at the cruise altitude, in the autopilot's frame: PX4 ignores
        the frame and reads z as AMSL (GLOBAL_INT, home's altitude + cruise), ArduPilot honours
        GLOBAL_RELATIVE_ALT_INT (above home); param1 the leg's speed, param2 CHANGE_MODE."""
        self.on_goto()
        lat, lon = self.frame.latlon_of(n, e)
        if self.autopilot() == "px4":
            frame, z = mav.MAV_FRAME_GLOBAL_INT, self.frame.alt_ref_msl_m() + self.cruise_alt_m
        else:
            frame, z = mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, self.cruise_alt_m
        if not math.isfinite(z):
            raise CommandError(None, "reposition (no altitude reference: no HOME_POSITION altitude)")
        await self.command(mav.MAV_CMD_DO_REPOSITION, (self.reposition_speed_m_s(),
                                                       mav.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, 0, math.nan,
                                                       int(round(lat * 1e7)), int(round(lon * 1e7)), z),
                           use_int=True, frame=frame, name="reposition")

    async def safe(self, make_call: Callable[[], Awaitable[Any]], no_ack_rounds: int = 2) -> Any:
        """Run a command coroutine; if the vehicle is lost, hold until it is back and try again. An
        unanswered command (no COMMAND_ACK, link up: a loaded link or autopilot) gets ``no_ack_rounds``
        more rounds of retries; a refusal is raised (the caller's failsafe handles it)."""
        while True:
            await self.tel.hold_while_lost()
            self.tel.check()
            try:
                return await make_call()
            except CommandError as exc:
                if self.tel.link_alive():
                    if exc.result is not None or no_ack_rounds <= 0:
                        raise
                    no_ack_rounds -= 1
                    self.log.write({"event": "no_ack", "call": exc.call, "t_s": _finite(self.tel.view.t_s, -1.0)})
                # lost while commanding: hold, then resend (the vehicle answers retries idempotently)
