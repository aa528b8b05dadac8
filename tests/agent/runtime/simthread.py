"""sim_bridge in-process for the agent's tests: a real VehicleServer on 127.0.0.1 (a free UDP port) in a
daemon thread with its own event loop, a ground-station pymavlink client on its own socket, and the agent
connected and synchronized in the test's loop. Every wait is bounded."""

from __future__ import annotations

import asyncio
import concurrent.futures
import socket
import threading
import time

from pymavlink.dialects.v20 import ardupilotmega as mav

from agent.adapters.toml_config import load_model_params
from agent.runtime.agent import Agent
from agent.config import AgentConfig, LinkParams, ScenarioParams

from tests.paths import wind_log

WIND_LOG = "iem_asos_CLE_2010-10-23_28_storm.csv"   # the public storm log, read in place (skips when absent)
_SERIES = None
# past the boot of both profiles (ardupilot: EKF origin at 20 s, GPS used at 41 s; px4: a position at 34.6 s): a
# vehicle that booted before the agent connected, for a test whose subject is not the boot (the boot is 2 s of
# wall time at 20x, in which a flight test waits)
BOOTED_S = 42.0


def make_vehicle(*, profile: str = "ardupilot", speedup: float = 20.0, seed: int = 3, preroll_s: float = 0.0, **kw):
    """The in-process vehicle; ``preroll_s`` (``BOOTED_S``: past the boot) simulated at once before it serves,
    what it sent meanwhile dropped: a vehicle that booted before the agent connected."""
    from sim_bridge.autopilot.vehicle import MavlinkVehicle
    from sim_bridge.params import load_sim_config
    from sim_bridge.wind.logs import read_wind_log

    global _SERIES
    if _SERIES is None:
        _SERIES = read_wind_log(wind_log(WIND_LOG))
    core = MavlinkVehicle(load_sim_config(), _SERIES, seed=seed, speedup=speedup, profile=profile, **kw)
    if preroll_s:
        core.advance_sim(preroll_s)
    return core


class SimThread:
    """``with SimThread(core) as sim``: sim.port is its UDP port; sim.call(fn) runs fn on its loop."""

    def __init__(self, core):
        self.core = core
        self._ready = threading.Event()
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._main, name="sim-bridge", daemon=True)

    def __enter__(self) -> "SimThread":
        self.thread.start()
        assert self._ready.wait(10), "sim thread did not start"
        if self.error:
            raise self.error
        return self

    def __exit__(self, *exc) -> None:
        self.loop.call_soon_threadsafe(self.server.stop)
        self.thread.join(10)
        if self.error:
            raise self.error

    def _main(self) -> None:
        try:
            asyncio.run(self._amain())
        except BaseException as exc:             # noqa: BLE001 - reported to the test thread
            self.error = exc
            self._ready.set()

    async def _amain(self) -> None:
        from sim_bridge.autopilot.vehicle import VehicleServer

        self.loop = asyncio.get_running_loop()
        self.server = VehicleServer(self.core, udp=("127.0.0.1", 0))
        await self.server.start()
        self.port = self.server.udp_address[1]
        self._ready.set()
        try:
            await self.server.run()
        finally:
            await self.server.aclose()

    def call(self, fn):
        fut: concurrent.futures.Future = concurrent.futures.Future()

        def run():
            try:
                fut.set_result(fn())
            except BaseException as exc:         # noqa: BLE001
                fut.set_exception(exc)

        self.loop.call_soon_threadsafe(run)
        return fut.result(5)


class GroundStation:
    """A ground-station script (sysid 255, compid 190) on its own UDP socket to the vehicle: heartbeats at
    1 Hz (so the vehicle streams to it), mode changes, stream-rate changes, any frame."""

    def __init__(self, port: int, sysid: int = 255, compid: int = 190):
        self.addr = ("127.0.0.1", port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.mav = mav.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.send(mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3))

    def send(self, msg) -> None:
        self.sock.sendto(msg.pack(self.mav), self.addr)

    def set_mode(self, custom_mode: int) -> None:
        self.send(mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_DO_SET_MODE, 0,
                                                   mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom_mode, 0, 0, 0, 0, 0))

    def set_interval(self, msg_id: int, interval_us: float) -> None:
        self.send(mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, interval_us,
                                                   0, 0, 0, 0, 0))

    def close(self) -> None:
        self.sock.close()


# UAV 0's first customer 1.56 km out in two legs (619 m, then 942 m: 2.4 s of wall time at 40x to act on the
# second leg before the delivery, seed 0's second leg gave 2.7) and back in two (968 m); seed 0's is 2.6 km out
# in three: a test about a leg, not the distance, flies this one
TWO_LEGS = dict(customers=6, seed=40)


def agent_for(port: int, tmp_path, *, sorties: int = 1, scenario: dict | None = None, **sections) -> Agent:
    """An agent for the in-process vehicle (short link timeouts); ``scenario``: ScenarioParams fields
    (customers, seed), ``sections``: AgentConfig fields."""
    sections.setdefault("link", LinkParams(heartbeat_timeout_s=2.0, command_timeout_s=0.5))
    cfg = AgentConfig(scenario=ScenarioParams(max_sorties=sorties, **(scenario or {})),
                      flight_log=str(tmp_path / "flight.jsonl"), **sections)
    return Agent(cfg, load_model_params(), f"udpout:127.0.0.1:{port}")


async def connected(agent: Agent, timeout_s: float = 20.0):
    """Open the agent's link, start its heartbeat and stream watchdog, synchronize; returns the tasks."""
    from agent.adapters.mavlink_link import open_link

    lp = agent.cfg.link
    agent._tick = asyncio.Event()
    agent.link = await open_link(agent.mavlink_spec, agent.on_message, source_system=lp.vehicle_sysid,
                                 target_system=lp.vehicle_sysid, target_component=lp.vehicle_compid)
    tasks = [asyncio.create_task(agent.heartbeat_task()), asyncio.create_task(agent.watchdog_task())]
    await agent.sync_vehicle(timeout_s)
    return tasks


def close(agent: Agent, tasks) -> None:
    for t in tasks:
        t.cancel()
    if agent.link is not None:
        agent.link.close()
    agent.log.close()


def wait_until(cond, timeout_s: float, what: str) -> None:
    t_end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > t_end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)
