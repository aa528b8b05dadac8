"""The narrow interfaces the agent's capabilities are built on (like MAVSDK-Python's plugins: ``drone.action``,
``drone.telemetry``, ...): each capability object (:class:`~agent.runtime.watchdog.StreamWatchdog`,
:class:`~agent.runtime.pilot.PilotControl`, :class:`~agent.runtime.failsafe.Failsafe`) is given only the ports
it uses, in its constructor. :class:`~agent.runtime.agent.Agent` is the composition root that implements
them over the real MAVLink link; ``tests/agent/runtime/fakes.py`` implements them in memory (no sockets, a
virtual clock) so the capabilities' rules are unit-tested directly.

Structural types (:class:`typing.Protocol`): anything with these members is a port; nothing inherits them.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable
from typing import Any, Protocol

from agent.runtime.common import VehicleView


class Clock(Protocol):
    """Wall time for link timeouts and bounded waits (the vehicle's own clock is ``VehicleView.t_s``)."""

    def monotonic(self) -> float: ...

    async def sleep(self, seconds: float) -> None: ...


class WallClock:
    """The real clock: :func:`time.monotonic` and :func:`asyncio.sleep`."""

    def monotonic(self) -> float:
        return time.monotonic()

    async def sleep(self, seconds: float) -> None:
        await asyncio.sleep(seconds)


WALL_CLOCK = WallClock()


class FlightLogPort(Protocol):
    """The flight log: one JSON record per call (:class:`agent.adapters.flight_log.FlightLog`)."""

    def write(self, record: dict) -> None: ...


class VehicleState(Protocol):
    """The latest telemetry of the locked vehicle, and a way to wake every telemetry wait at once."""

    @property
    def view(self) -> VehicleView: ...

    def wake(self) -> None: ...


class Telemetry(VehicleState, Protocol):
    """Telemetry as the capabilities wait on it: link liveness, stream freshness, bounded waits that re-check
    ``check()`` (a stop request, a reboot, a pilot takeover raise out of every wait)."""

    def link_alive(self) -> bool: ...

    def stream_fresh(self, msg_id: int) -> bool: ...

    def check(self) -> None: ...

    async def wait_for(self, cond: Callable[[], bool], timeout_s: float, what: str, poll_s: float = 0.05) -> None: ...

    async def wait_flight(self, cond: Callable[[], bool], timeout_s: float, what: str,
                          poll_s: float = 0.05) -> None: ...

    async def wait_tick(self, timeout_s: float) -> None: ...


class Commands(Protocol):
    """Commands to the vehicle with the agent's own ACK, timeout and retries. ``command`` raises
    :class:`~agent.runtime.common.CommandError` on a refusal (``result`` set) or no answer (``result`` None);
    ``safe`` holds while the link is lost and gives an unanswered command more rounds."""

    async def command(self, cmd: int, params: Any = (0, 0, 0, 0, 0, 0, 0), *, use_int: bool = False,
                      frame: int = 0, name: str = "") -> int: ...

    async def set_mode(self, mode: int | str) -> None: ...

    async def goto(self, n: float, e: float) -> None: ...

    async def safe(self, make_call: Callable[[], Awaitable[Any]], no_ack_rounds: int = 2) -> Any: ...


class Modes(Protocol):
    """Which custom modes the agent's commands lead to, and whose a mode is (:class:`~agent.runtime.pilot.ModeWatch`)."""

    def modes_for(self, name: str) -> set[int]: ...

    def expect(self, name: str, now: float | None = None) -> None: ...

    def is_handback(self, mode: int) -> bool: ...

    def is_pilot_mode(self, mode: int) -> bool: ...


class MissionFrame(Protocol):
    """The mission's local frame (origin latched at the depot) and its nodes."""

    @property
    def origin(self) -> tuple[float, float] | None: ...

    def latlon_of(self, n: float, e: float) -> tuple[float, float]: ...

    def node_ne_m(self, node: int) -> tuple[float, float]: ...

    def nearest_node(self, lat: float, lon: float) -> tuple[int | None, float]: ...

    def alt_ref_msl_m(self) -> float: ...


class SortieHooks(Protocol):
    """What the failsafe tells the sortie flow, and asks it: where an RTL should land (the sortie's open return
    target, else the depot), a failed sortie to report, a landing to book."""

    def rtl_node(self) -> int: ...

    def failsafe_started(self, reason: str) -> None: ...

    def book_landing(self, how: str) -> None: ...
