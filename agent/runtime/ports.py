"""The narrow interfaces the agent's capabilities are built on (like MAVSDK-Python's plugins: ``drone.action``,
``drone.telemetry``, ...): each capability object (:class:`~agent.runtime.watchdog.StreamWatchdog`,
:class:`~agent.runtime.pilot.PilotControl`, :class:`~agent.runtime.failsafe.Failsafe`,
:class:`~agent.runtime.launch.Launch`, :class:`~agent.runtime.takeover.Takeover`,
:class:`~agent.runtime.sortie_host.SortieEffects`, :class:`~agent.runtime.pilot.PilotFlow`) is given only the ports it
uses, in its constructor. :class:`~agent.runtime.agent.Agent` is the composition root: the Commands port is its
own object over the real MAVLink link (:class:`~agent.runtime.commands.VehicleCommands`), the Telemetry,
AutopilotInfo, MessageIntake and Parameters ports another over the vehicle's frames
(:class:`~agent.runtime.telemetry.VehicleTelemetry`), the mission's ports the Agent implements;
``tests/agent/runtime/fakes.py`` implements them in memory (no sockets, a virtual clock) so the capabilities' rules
are unit-tested directly.

Structural types (:class:`typing.Protocol`, runtime-checkable: tests check that the Agent and the fakes have every
member): anything with these members is a port; nothing inherits them.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable
from typing import Any, Protocol, runtime_checkable

from agent.runtime.common import VehicleView


@runtime_checkable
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


@runtime_checkable
class FlightLogPort(Protocol):
    """The flight log: one JSON record per call (:class:`agent.adapters.flight_log.FlightLog`)."""

    def write(self, record: dict) -> None: ...


@runtime_checkable
class VehicleState(Protocol):
    """The latest telemetry of the locked vehicle, and a way to wake every telemetry wait at once."""

    @property
    def view(self) -> VehicleView: ...

    def wake(self) -> None: ...


@runtime_checkable
class Telemetry(VehicleState, Protocol):
    """Telemetry as the capabilities wait on it (:class:`~agent.runtime.telemetry.VehicleTelemetry`): link
    liveness, stream freshness, bounded waits that re-check ``check()`` (a stop request, a reboot, a pilot
    takeover raise out of every wait), and the hold while the vehicle is lost."""

    def link_alive(self) -> bool: ...

    def stream_fresh(self, msg_id: int) -> bool: ...

    def check(self) -> None: ...

    async def wait_for(self, cond: Callable[[], bool], timeout_s: float, what: str, poll_s: float = 0.05) -> None: ...

    async def wait_flight(self, cond: Callable[[], bool], timeout_s: float, what: str,
                          poll_s: float = 0.05) -> None: ...

    async def wait_tick(self, timeout_s: float) -> None: ...

    async def hold_while_lost(self) -> None: ...


@runtime_checkable
class MessageIntake(Protocol):
    """Where the link delivers each decoded frame of the locked vehicle, and where a capability takes the frames
    the telemetry does not keep (COMMAND_ACK, RC_CHANNELS, MISSION_*): ``fn(m)`` after the telemetry's own part."""

    def on_message(self, m: Any) -> None: ...

    def subscribe(self, msg_type: str, fn: Callable[[Any], None]) -> None: ...


@runtime_checkable
class Parameters(Protocol):
    """The autopilot's parameters by name (PARAM_REQUEST_READ / PARAM_VALUE); an unanswered one is None."""

    async def read_params(self, names: list[str], timeout_s: float) -> dict[str, float | None]: ...


@runtime_checkable
class Commands(Protocol):
    """Commands to the vehicle with the agent's own ACK, timeout and retries. ``command`` raises
    :class:`~agent.runtime.common.CommandError` on a refusal (``result`` set) or no answer (``result`` None);
    ``safe`` holds while the link is lost and gives an unanswered command more rounds."""

    async def command(self, cmd: int, params: Any = (0, 0, 0, 0, 0, 0, 0), *, use_int: bool = False,
                      frame: int = 0, name: str = "") -> int: ...

    async def set_mode(self, mode: int | str) -> None: ...

    async def goto(self, n: float, e: float) -> None: ...

    async def safe(self, make_call: Callable[[], Awaitable[Any]], no_ack_rounds: int = 2) -> Any: ...


@runtime_checkable
class Modes(Protocol):
    """Which custom modes the agent's commands lead to, and whose a mode is
    (:class:`~agent.runtime.pilot.ModeWatch`)."""

    def modes_for(self, name: str) -> set[int]: ...

    def expect(self, name: str, now: float | None = None) -> None: ...

    def is_handback(self, mode: int) -> bool: ...

    def is_pilot_mode(self, mode: int) -> bool: ...


@runtime_checkable
class MissionFrame(Protocol):
    """The mission's local frame (origin latched at the depot) and its nodes."""

    @property
    def origin(self) -> tuple[float, float] | None: ...

    def latlon_of(self, n: float, e: float) -> tuple[float, float]: ...

    def node_ne_m(self, node: int) -> tuple[float, float]: ...

    def nearest_node(self, lat: float, lon: float) -> tuple[int | None, float]: ...

    def alt_ref_msl_m(self) -> float: ...


@runtime_checkable
class SortieHooks(Protocol):
    """What the failsafe tells the sortie flow, and asks it: where an RTL should land (the sortie's open return
    target, else the depot), a failed sortie to report, a landing to book."""

    def rtl_node(self) -> int: ...

    def failsafe_started(self, reason: str) -> None: ...

    def book_landing(self, how: str) -> None: ...


@runtime_checkable
class Ground(Protocol):
    """Touchdown on evidence and the disarm on the ground (:class:`~agent.runtime.failsafe.Failsafe`)."""

    def ground_evidence(self) -> str: ...

    def on_ground(self) -> bool: ...

    def touched_down(self, kind: str = "ground") -> bool: ...

    async def settle_on_ground(self) -> bool: ...

    def evidence_record(self) -> dict: ...

    async def wait_touchdown(self, timeout_s: float, what: str) -> None: ...

    async def disarm_on_ground(self) -> bool: ...

    def landed_node(self) -> int | None: ...


@runtime_checkable
class ReturnFlight(Protocol):
    """What a return flown outside the sortie driver (the take-over) uses of the sortie flow: the mission's
    graph and model, the wind estimator and E_rem, the windows a return target is open in, the hold over a node
    before LAND, and the sortie state, landing and result booked as the sortie flow books them."""

    @property
    def graph(self) -> Any: ...

    @property
    def params(self) -> Any: ...

    @property
    def uav_id(self) -> int: ...

    @property
    def estimator(self) -> Any: ...

    def depot_node(self) -> int: ...

    def prev_mean(self) -> Any: ...

    def energy_now(self) -> Any: ...

    def return_windows(self, t_s: float) -> Any: ...

    def ne_of(self, lat: float, lon: float) -> tuple[float, float]: ...

    def dist_to(self, node: int) -> float: ...

    async def hold_over(self, node: int) -> None: ...

    def set_sortie(self, sortie: Any) -> Any: ...

    def book_landing(self, how: str) -> None: ...

    def result(self, sortie: Any, customer: int, **extra: Any) -> dict: ...


@runtime_checkable
class AutopilotInfo(Protocol):
    """The identified autopilot ('ardupilot' | 'px4' | ...) and what it said (EVENT / STATUSTEXT) since ``t_s``."""

    def autopilot_name(self) -> str: ...

    def reasons_since(self, t_s: float) -> list[str]: ...


@runtime_checkable
class LaunchHooks(Protocol):
    """What the launch tells the sortie flow: the sortie is in flight (its first takeoff accepted), and the
    cruise speed to set once airborne."""

    def launched(self) -> None: ...

    async def set_cruise_speed(self) -> None: ...


@runtime_checkable
class SortieServices(Protocol):
    """What the sortie's effects (:class:`~agent.runtime.sortie_host.SortieEffects`) use of the rest of the agent:
    the wind estimator and the fleet client (both may be replaced during a run), the battery pack read at
    connection, the touchdown evidence, the position's wall time and whether the failsafe runs; a position in the
    mission frame, a fresh position, the route shown to the ground station, the launch, the one failsafe, the
    return point, parameters and the autopilot's speed limit (the hold while the link is lost and the autopilot's
    name are the telemetry's: the sortie's ``tel`` port)."""

    @property
    def estimator(self) -> Any: ...

    @property
    def fleet(self) -> Any: ...

    @property
    def pack(self) -> tuple[float, float] | None: ...

    @property
    def evidence(self) -> Any: ...

    def pos_wall(self) -> float: ...

    def failsafe_active(self) -> bool: ...

    def ne_of(self, lat: float, lon: float) -> tuple[float, float]: ...

    async def wait_fresh(self, msg_ids: Any = (33,), what: str = "a fresh position") -> None: ...

    async def upload_route(self, path: list[int]) -> bool: ...

    async def launch(self, alt_m: float) -> None: ...

    async def failsafe(self, reason: str, *, land: bool = False, label: str = "failsafe") -> str: ...

    async def set_return_point(self, node: int, label: str) -> int | None: ...

    async def read_params(self, names: list[str], timeout_s: float) -> dict[str, float | None]: ...

    async def speed_limit(self) -> dict: ...
