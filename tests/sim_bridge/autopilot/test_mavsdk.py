"""Conformance with a real client: MAVSDK (the native ``mavsdk`` 4.x package, ``mavsdk.asyncio``) flies sim_bridge.

MAVSDK 4.x calls the MAVSDK C++ library in-process through ctypes (``mavsdk/lib/libcmavsdk.so``): there
is no ``mavsdk_server`` to start. MAVSDK listens (``udpin://127.0.0.1:PORT`` on a free port) and the
simulator streams to that port (``send_to``), as ArduPilot/PX4 SITL do; the simulator itself binds
another free port on 127.0.0.1. Everything goes through MAVSDK's own plugins (Telemetry, Action,
Mission); the simulator's truth is only read to check where the vehicle really is. The vehicle runs at
50x so the flight (takeoff, goto, a 3-waypoint mission, RTL, land) takes a few seconds of wall time.
"""

from __future__ import annotations

import asyncio
import math
import socket
import time

import pytest

from sim_bridge.autopilot.vehicle import GUIDED, LAND, RTL, AUTO, MavlinkVehicle, VehicleServer
from tests.sim_bridge.autopilot.test_mavlink_vehicle import make_core

try:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.mission import MissionAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
    from mavsdk.plugins.mission import MissionItem, MissionPlan
    from mavsdk.plugins.telemetry import FlightMode, LandedState
    _MAVSDK_ERROR = None
except Exception as exc:                       # noqa: BLE001 - ImportError, or the native library failing to load
    _MAVSDK_ERROR = f"mavsdk (native 4.x binding) unusable here: {type(exc).__name__}: {exc}"

pytestmark = [pytest.mark.timeout(120),
              pytest.mark.skipif(_MAVSDK_ERROR is not None, reason=_MAVSDK_ERROR or "")]

SPEEDUP = 50.0


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def until(pred, timeout: float, what: str, poll: float = 0.02):
    """Await ``pred()`` (sync or async) to become truthy within ``timeout`` s of wall time; return its value."""
    end = time.monotonic() + timeout
    while True:
        v = pred()
        if asyncio.iscoroutine(v):
            v = await v
        if v:
            return v
        if time.monotonic() > end:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        await asyncio.sleep(poll)


def truth_distance(core: MavlinkVehicle, n: float, e: float) -> float:
    return math.hypot(core.state.n_m - n, core.state.e_m - e)


async def _fly(core: MavlinkVehicle, timings: dict) -> None:
    port = free_udp_port()
    server = VehicleServer(core, udp=("127.0.0.1", 0), send_to=[("127.0.0.1", port)])
    await server.start()
    runner = asyncio.create_task(server.run())
    t0 = time.monotonic()
    try:
        config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(config) as mavsdk:
            await mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
            system = await mavsdk.first_autopilot(timeout_s=10.0)
            assert system is not None, "MAVSDK did not discover the simulated autopilot"
            timings["discover_s"] = time.monotonic() - t0
            assert await system.get_system_id() == core.sysid
            tel, act, mis = TelemetryAsync(system), ActionAsync(system), MissionAsync(system)

            # ---- telemetry: position, battery, flight mode, health, home, landed state
            async def position_ok():
                p = await tel.position()
                return p if abs(p.latitude_deg - core.origin.lat_deg) < 1e-4 else None
            p0 = await until(position_ok, 10, "a position")
            assert abs(p0.longitude_deg - core.origin.lon_deg) < 1e-4 and abs(p0.relative_altitude_m) < 1.0
            bat0 = await until(lambda: _battery_ok(tel), 10, "a battery report")
            assert 95.0 <= bat0.remaining_percent <= 100.0 and bat0.voltage_v > 14.0
            assert await tel.flight_mode() == FlightMode.STABILIZED
            health = await until(lambda: _health_ok(tel), 10, "healthy position, home, armable")
            assert health.is_global_position_ok and health.is_home_position_ok and health.is_armable
            home = await tel.home()
            assert abs(home.latitude_deg - core.origin.lat_deg) < 1e-6
            assert abs(home.absolute_altitude_m - core.origin.alt_msl_m) < 0.01
            assert await tel.landed_state() == LandedState.ON_GROUND and not await tel.in_air()

            # ---- arm, take off (MAVSDK switches to GUIDED itself: ArduPilot's "Offboard")
            await act.arm()
            await until(tel.armed, 5, "armed")
            await act.set_takeoff_altitude(15.0)
            await act.takeoff()
            await until(lambda: _rel_alt_above(tel, 14.0), 20, "takeoff to 15 m")
            assert await tel.in_air() and await tel.flight_mode() == FlightMode.OFFBOARD and core.mode == GUIDED
            timings["takeoff_s"] = time.monotonic() - t0

            # ---- goto_location (DO_REPOSITION, altitude AMSL)
            lat, lon = core.origin.ne_to_latlon(150.0, -80.0)
            await act.goto_location(lat, lon, home.absolute_altitude_m + 20.0, float("nan"))
            await until(lambda: truth_distance(core, 150.0, -80.0) < 2.5 and abs(core.state.alt_m - 20.0) < 1.0,
                        30, "goto_location")
            # MAVSDK's own position agrees (its telemetry may trail the truth by a sample or two under load)
            async def mavsdk_there():
                p = await tel.position()
                n, e = core.origin.latlon_to_ne(p.latitude_deg, p.longitude_deg)
                return math.hypot(n - 150.0, e + 80.0) < 4.0 and abs(p.relative_altitude_m - 20.0) < 2.0
            await until(mavsdk_there, 10, "MAVSDK's position at the goto target")
            timings["goto_s"] = time.monotonic() - t0

            # ---- a mission through the Mission plugin: upload, download, run
            wps = [(0.0, 200.0, 25.0), (150.0, 150.0, 25.0), (50.0, 0.0, 20.0)]
            items = []
            for n, e, alt in wps:
                la, lo = core.origin.ne_to_latlon(n, e)
                items.append(MissionItem(latitude_deg=la, longitude_deg=lo, relative_altitude_m=alt, speed_m_s=11.0,
                                         is_fly_through=True, acceptance_radius_m=2.0))
            await mis.upload_mission(MissionPlan(items))
            assert len(core.mission) >= len(wps)
            got = await mis.download_mission()
            assert len(got.mission_items) == len(wps)
            for it, (n, e, alt) in zip(got.mission_items, wps):
                gn, ge = core.origin.latlon_to_ne(it.latitude_deg, it.longitude_deg)
                assert math.hypot(gn - n, ge - e) < 0.05 and it.relative_altitude_m == pytest.approx(alt)
                assert it.speed_m_s == pytest.approx(11.0)
            await mis.start_mission()
            await until(lambda: _mode_is(tel, FlightMode.MISSION), 5, "flight mode MISSION")
            assert core.mode == AUTO
            await until(mis.is_mission_finished, 40, "mission finished")
            prog = await mis.mission_progress()
            assert prog.current == prog.total == len(wps)
            assert truth_distance(core, 50.0, 0.0) < 3.0
            timings["mission_s"] = time.monotonic() - t0

            # ---- return to launch, then land with Action.land near home
            await act.return_to_launch()
            await until(lambda: _mode_is(tel, FlightMode.RETURN_TO_LAUNCH), 5, "flight mode RTL")
            assert core.mode == RTL
            await until(lambda: truth_distance(core, *core.home_ne) < 3.0, 30, "back over home")
            assert core.state.airborne
            await act.land()
            await until(lambda: _mode_is(tel, FlightMode.LAND), 5, "flight mode LAND")
            assert core.mode == LAND
            await until(lambda: _landed_and_disarmed(tel), 60, "landed and disarmed")
            assert await tel.landed_state() == LandedState.ON_GROUND
            timings["landed_s"] = time.monotonic() - t0

            s = core.state
            assert not s.airborne and not s.armed and not s.crashed
            assert truth_distance(core, *core.home_ne) < 3.0
            bat1 = await tel.battery()
            assert bat1.remaining_percent < bat0.remaining_percent
            timings["sim_s"] = core.sim_time
    finally:
        server.stop()
        await runner
        await server.aclose()


async def _battery_ok(tel):
    b = await tel.battery()
    return b if b.voltage_v > 0 and not math.isnan(b.remaining_percent) else None


async def _health_ok(tel):
    h = await tel.health()
    return h if (h.is_global_position_ok and h.is_home_position_ok and h.is_armable) else None


async def _rel_alt_above(tel, alt):
    return (await tel.position()).relative_altitude_m > alt


async def _mode_is(tel, mode):
    return await tel.flight_mode() == mode


async def _landed_and_disarmed(tel):
    return not await tel.in_air() and not await tel.armed()


def test_mavsdk_flies_sim_bridge():
    core = make_core(speedup=SPEEDUP, seed=11)
    timings: dict = {}
    t0 = time.monotonic()
    asyncio.run(_fly(core, timings))
    wall = time.monotonic() - t0
    print(f"\nMAVSDK flight: {timings}, wall {wall:.1f} s, MAVSDK sent {dict(core.accepted)}; "
          f"commands {dict(core.commands_received)}; {core.rejection_report()}")
    assert wall < 60.0
    assert core.rejected_total == 0, core.rejection_report()
    assert core.rejected["handler_exception"] == 0
