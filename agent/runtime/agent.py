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
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import logging
import math
import time
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mav

from agent.adapters.mavlink_link import MavlinkLink, load_signing_key, open_link
from agent.runtime.config import AgentConfig
from agent.core.estimation.estimator import WindEstimator
from agent.core.planners.fleet import local_edge_wind
from agent.core.graph import EdgeWind
from agent.core.mission import (Outcome, on_arrival, on_decision, on_drop, on_energy_exhausted, on_landed,
                                start_sortie)
from agent.core.params import ModelParams
from agent.core.planners import EWRPlanner
from agent.core.scenario import generate_scenario
from agent.core.step import StepContext, UavObservation, graph_and_windows

log = logging.getLogger(__name__)

EARTH_R_M = 6378137.0
GUIDED, RTL_MODE, LAND_MODE = 4, 6, 9  # ArduCopter custom modes


class CommandError(RuntimeError):
    def __init__(self, result: int | None, call: str):
        super().__init__(f"{call}: {'no COMMAND_ACK' if result is None else f'MAV_RESULT {result}'}")
        self.result = result
        self.call = call


@dataclasses.dataclass
class VehicleView:
    """Latest telemetry, in the vehicle's clock."""

    t_s: float = math.nan
    lat_deg: float = math.nan
    lon_deg: float = math.nan
    rel_alt_m: float = math.nan
    vn_m_s: float = 0.0
    ve_m_s: float = 0.0
    battery_pct: float = math.nan
    armed: bool = False
    custom_mode: int = -1
    last_heartbeat_wall: float = -math.inf
    home: tuple[float, float] | None = None


class FlightLog:
    """JSONL, one record per line, flushed as written (nothing already written is lost on a crash)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._fh = None  # opened on the first record

    def write(self, record: dict) -> None:
        if self._fh is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = self.path.open("a", buffering=1)
        self._fh.write(json.dumps(record, allow_nan=False, default=_json_default) + "\n")
        self._fh.flush()

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o).__name__)


def _finite(x: float, fill: float) -> float:
    return float(x) if math.isfinite(x) else fill


def decision_inputs(graph, params: ModelParams, est, uav_ne, wind_map, prev_mean, fleet_obs=None) -> EdgeWind:
    """The per-edge wind a decision uses (pure; ``ewr replay`` calls the same function).

    With ``fleet_obs`` (the fleet wind map's observations, own estimate included) the fleet wind map
    gives every edge its wind; otherwise the UAV's own estimate is extended with distance.
    """
    if fleet_obs is not None:
        from agent.core.estimation.fleet_wind import FleetWindMap, WindObservation

        m = FleetWindMap()
        for o in fleet_obs:
            m.add(WindObservation(**o))
        return m.edge_wind(graph, est["t_s"])
    eps = est["eps_m_s"] if est["converged"] else max(est["eps_m_s"], wind_map.unconverged_eps_m_s)
    return local_edge_wind(graph, (est["north_m_s"], est["east_m_s"]), eps, est["tau_s"], uav_ne,
                           prev_mean, wind_map.eps_per_km_m_s, wind_map.tau_per_km_s)


class Agent:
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
        self.estimator = estimator or WindEstimator()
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
        self.counters = {"decisions": 0, "commands": 0, "command_retries": 0, "holds": 0, "flight_timeouts": 0}

    # ------------------------------------------------------------------ telemetry in
    def on_message(self, m) -> None:
        t = m.get_type()
        v = self.view
        sysid = m.get_srcSystem()
        if t == "HEARTBEAT":
            if m.get_srcComponent() != self.cfg.link.vehicle_compid:
                return
            v.last_heartbeat_wall = time.monotonic()
            v.armed = bool(m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
            v.custom_mode = int(m.custom_mode)
        elif t == "GLOBAL_POSITION_INT":
            ts = m.time_boot_ms / 1000.0
            if math.isfinite(v.t_s) and ts < v.t_s:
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
            self.estimator.attitude(m.time_boot_ms / 1000.0, m.roll, m.pitch, m.yaw, sysid=sysid)
        elif t == "WIND":
            if math.isfinite(v.t_s):
                self.estimator.wind(v.t_s, m.direction, m.speed, sysid=sysid)
        elif t == "WIND_COV":
            self.estimator.wind_cov(m.time_usec / 1e6, m.wind_x, m.wind_y, m.var_horiz, sysid=sysid)
        elif t == "BATTERY_STATUS":
            if 0 <= m.battery_remaining <= 100:
                v.battery_pct = float(m.battery_remaining)
        elif t == "HOME_POSITION":
            v.home = (m.latitude / 1e7, m.longitude / 1e7)
        elif t == "COMMAND_ACK":
            fut = self._acks.get(int(m.command))
            if fut is not None and not fut.done():
                fut.set_result(int(m.result))
        elif t in ("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"):
            try:
                self._mission_q.put_nowait(m)
            except asyncio.QueueFull:
                pass

    # ------------------------------------------------------------------ geometry
    def ne_of(self, lat: float, lon: float) -> tuple[float, float]:
        lat0, lon0 = self.view.home
        n = math.radians(lat - lat0) * EARTH_R_M
        e = math.radians(lon - lon0) * EARTH_R_M * math.cos(math.radians(lat0))
        return n, e

    def latlon_of(self, n: float, e: float) -> tuple[float, float]:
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
        if not self.link_alive():
            raise CommandError(None, f"{name or cmd} (vehicle lost: not sent)")
        loop = asyncio.get_running_loop()
        for attempt in range(lp.command_retries + 1):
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

    async def set_mode(self, custom_mode: int) -> None:
        await self.command(mav.MAV_CMD_DO_SET_MODE, (mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom_mode, 0, 0, 0, 0, 0),
                           name=f"set_mode({custom_mode})")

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
        while not cond():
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
        while not self.link_alive():
            await asyncio.sleep(0.05)
        self.log.write({"event": "link_restored", "t_s": _finite(self.view.t_s, -1.0)})

    async def safe(self, make_call):
        """Run a command coroutine; if the vehicle is lost, hold until it is back and try again."""
        while True:
            await self.hold_while_lost()
            try:
                return await make_call()
            except CommandError:
                if self.link_alive():
                    raise
                # lost while commanding: hold, then resend (the vehicle answers retries idempotently)

    # ------------------------------------------------------------------ the mission
    async def run(self, connect_timeout_s: float = 30.0) -> list[dict]:
        lp = self.cfg.link
        self.link = await open_link(self.mavlink_spec, self.on_message, source_system=lp.vehicle_sysid,
                                    target_system=lp.vehicle_sysid, signing_key=_read_key(lp.signing_key_file),
                                    require_signing=lp.require_signing)
        hb = asyncio.create_task(self.heartbeat_task())
        sp = self.cfg.scenario
        self.log.write({"event": "start", "uav": self.uav_id, "scenario": {"customers": sp.customers, "uavs": sp.uavs,
                                                                          "seed": sp.seed}, "fleet": self.fleet is not None})
        try:
            await self.wait_for(self.link_alive, connect_timeout_s, "the vehicle's HEARTBEAT")
            for msg_id, hz in ((33, 10), (30, 10), (147, 1), (168, 2), (231, 2), (74, 2), (242, 1)):
                await self.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, 1e6 / hz, 0, 0, 0, 0, 0),
                                   name=f"set_message_interval({msg_id})")
            await self.wait_for(lambda: self.view.home is not None and math.isfinite(self.view.t_s),
                                connect_timeout_s, "HOME_POSITION and GLOBAL_POSITION_INT")
            if self.fleet is not None:
                try:
                    await self.fleet.wait_assignment(connect_timeout_s)
                    self.customers = list(self.fleet.customers)
                    if self.cfg.scenario.max_sorties:
                        self.customers = self.customers[: self.cfg.scenario.max_sorties]
                except asyncio.TimeoutError:
                    self.log.write({"event": "no_assignment", "using": "scenario"})
            status = asyncio.create_task(self.status_task()) if self.fleet is not None else None
            node = self.scenario.depot
            for c in self.customers:
                try:
                    r = await self.fly_sortie(int(c), node)
                except TimeoutError as e:
                    # the autopilot did not do what it was told within its limit: hand the vehicle to its
                    # own RTL, report, and fly no further sortie (its state is no longer known)
                    await self._flight_timeout(str(e))
                    break
                self.results.append(r)
                if r["outcome"] == Outcome.RETURN_FAILURE.value:
                    break
                node = r["landed_node"]
            if status is not None:
                status.cancel()
        finally:
            hb.cancel()
            self.log.write({"event": "end", "results": self.results, "counters": self.counters,
                            "link_rejected": dict(self.link.stats.rejected) if self.link else {},
                            "estimator_rejected": dict(getattr(self.estimator, "rejected", {}) or {})})
            self.log.close()
            if self.link and self.link.transport:
                self.link.transport.close()
        return self.results

    def observe(self, sortie) -> UavObservation:
        e_max = self.params.uav.battery_capacity_wh
        e_rem = self.view.battery_pct / 100.0 * e_max if math.isfinite(self.view.battery_pct) else 0.0
        return UavObservation(self.uav_id, self.view.t_s, sortie.node, sortie.goal, sortie.phase, sortie.payload_kg,
                              e_rem, self.params.margin.soc_error_frac * e_max)

    def decide(self, sortie):
        v = self.view
        self._decision_pos_wall = self._pos_wall
        est, est_d = self._estimate(v.t_s)
        uav_ne = self.ne_of(v.lat_deg, v.lon_deg)
        fleet_obs = None
        if self.fleet is not None:
            wmap = self.fleet.wind_map(v.t_s, exclude_self=True)
            wmap.observe(f"uav{self.uav_id}", v.t_s, uav_ne, est)
            fleet_obs = [dataclasses.asdict(o) for o in wmap.observations()]
            self.fleet.publish_estimate(est, uav_ne)
        wind = decision_inputs(self.graph, self.params, est_d, uav_ne, self.cfg.wind_map, self._prev_mean,
                               fleet_obs=fleet_obs)
        obs = self.observe(sortie)
        ctx = StepContext(self.graph, self.params, v.t_s, wind, self.windows,
                          energy_limit_wh=obs.energy_rem_wh + self.params.uav.battery_capacity_wh)
        t0 = time.perf_counter()
        d = self.planner.decide(ctx, obs)
        plan_ms = (time.perf_counter() - t0) * 1e3
        self._prev_mean = (est.north_m_s, est.east_m_s)
        self.counters["decisions"] += 1
        self._last_decision = (obs, d, self._margin_of(obs, d))
        if self.fleet is not None:
            self.fleet.publish_plan(t_s=v.t_s, path=list(d.path), delivery_id=self.fleet.delivery_id_for(sortie.customer),
                                    target=d.target, returning=d.returning, reason=d.reason)
            self._publish_status(sortie)
        self.log.write({"event": "decision", "uav": self.uav_id, "t_s": v.t_s, "obs": dataclasses.asdict(obs),
                        "estimate": est_d, "uav_ne_m": list(uav_ne), "fleet_obs": fleet_obs,
                        "margin_wh": self._last_decision[2] if math.isfinite(self._last_decision[2]) else None,
                        "prev_mean": list(wind.prev_mean_ne_m_s[0]) if wind.prev_mean_ne_m_s.size else None,
                        "decision": {"edge": d.edge, "returning": d.returning, "target": d.target,
                                     "path": list(d.path), "reason": d.reason}, "plan_ms": plan_ms})
        return d

    def recheck(self, sortie, edge: int) -> None:
        """Along an edge: the decision rule's margin for the edge being flown, from the latest estimate
        and battery, counting the whole edge's energy again (conservative mid-edge). Logged and published;
        the decision itself is taken at the next waypoint, where the graph offers alternatives."""
        v = self.view
        est, est_d = self._estimate(v.t_s)
        uav_ne = self.ne_of(v.lat_deg, v.lon_deg)
        wind = decision_inputs(self.graph, self.params, est_d, uav_ne, self.cfg.wind_map, self._prev_mean)
        obs = self.observe(sortie)
        ctx = StepContext(self.graph, self.params, v.t_s, wind, self.windows,
                          energy_limit_wh=obs.energy_rem_wh + self.params.uav.battery_capacity_wh)
        margin = float(ctx.margin_terms(obs, [edge])[0][0])
        self.counters["rechecks"] = self.counters.get("rechecks", 0) + 1
        self.log.write({"event": "recheck", "uav": self.uav_id, "t_s": v.t_s, "edge": int(edge),
                        "margin_wh": margin if math.isfinite(margin) else None,
                        "energy_rem_wh": obs.energy_rem_wh})
        if self.fleet is not None:
            self._publish_status(sortie)

    def _estimate(self, t_s: float):
        """The estimator's output at t_s and the plain record of it that the flight log keeps."""
        est = self.estimator.estimate(t_s)
        return est, {"t_s": t_s, "north_m_s": est.north_m_s, "east_m_s": est.east_m_s, "eps_m_s": est.eps_m_s,
                     "tau_s": est.tau_s, "converged": bool(est.converged)}

    def _margin_of(self, obs, d) -> float:
        m = self.planner.last_margins.get(self.uav_id)
        if d.edge is None or d.returning or m is None:
            return math.nan
        i = d.edge - int(self.graph.out_ptr[obs.node])
        return float(m[i]) if 0 <= i < len(m) else math.nan

    def _publish_status(self, sortie=None) -> None:
        v = self.view
        if self.fleet is None or v.home is None or not math.isfinite(v.t_s):
            return
        s = sortie or self._sortie
        last = getattr(self, "_last_decision", None)
        obs = self.observe(s) if s is not None else None
        self.fleet.publish_status(
            t_s=v.t_s, ne_m=self.ne_of(v.lat_deg, v.lon_deg), alt_rel_m=_finite(v.rel_alt_m, 0.0),
            energy_rem_wh=obs.energy_rem_wh if obs else 0.0,
            margin_wh=last[2] if last and math.isfinite(last[2]) else 0.0,
            phase=s.phase if s is not None else "outbound_loaded",
            next_node=(int(self.graph.dst[last[1].edge]) if last and last[1].edge is not None else None),
            delivery_id=self.fleet.delivery_id_for(s.customer) if s is not None else None)

    async def status_task(self) -> None:
        while True:
            await asyncio.sleep(0.5)
            try:
                self._publish_status()
            except Exception as exc:  # a fleet hiccup must never stop the flight
                self.log.write({"event": "fleet_error", "error": repr(exc)})

    async def _flight_timeout(self, what: str) -> None:
        self.counters["flight_timeouts"] += 1
        self.log.write({"event": "flight_timeout", "what": what, "t_s": _finite(self.view.t_s, -1.0)})
        if self._sortie is not None:
            self._report(self._sortie, "failed", what)
        if self.link_alive():
            try:
                await self.command(mav.MAV_CMD_NAV_RETURN_TO_LAUNCH, name="rtl (flight timeout)")
            except CommandError:
                pass

    def _report(self, s, state: str, reason: str = "") -> None:
        if self.fleet is None:
            return
        did = self.fleet.delivery_id_for(s.customer)
        if did is not None:
            self.fleet.report_delivery(did, state, t_s=_finite(self.view.t_s, 0.0), reason=reason)

    async def fly_sortie(self, customer: int, launch_node: int) -> dict:
        fp = self.cfg.flight
        s = start_sortie(self.uav_id, customer, launch_node, self.params.uav.payload_kg)
        self._sortie = s
        self.planner.start_leg(self.uav_id)
        self.log.write({"event": "sortie_start", "uav": self.uav_id, "customer": customer, "node": launch_node,
                        "t_s": _finite(self.view.t_s, -1.0)})
        t_start = self.view.t_s
        # on the truck, give the wind estimator time to converge (bounded, in vehicle time)
        t_conv = self.view.t_s + fp.converge_timeout_s
        try:
            await self.wait_for(lambda: self.estimator.estimate(self.view.t_s).converged or self.view.t_s >= t_conv,
                                600.0, "wind estimate convergence", poll_s=0.02)
        except TimeoutError:
            pass
        d = self.decide(s)
        if d.edge is None:  # not even the first edge is admissible: stay on the truck (safe abort)
            s = on_landed(s, s.node)
            self._report(s, "aborted", "not certifiable at launch: " + d.reason)
            return self._result(s, customer)
        await self.safe(lambda: self.set_mode(GUIDED))
        await self.safe(lambda: self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, (1, 0, 0, 0, 0, 0, 0), name="arm"))
        await self.safe(lambda: self.command(mav.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, math.nan, 0, 0, fp.cruise_alt_m),
                                             name="takeoff"))
        self._report(s, "in_flight")
        await self.wait_flight(lambda: self.view.rel_alt_m >= 0.9 * fp.cruise_alt_m, fp.takeoff_timeout_s,
                               "takeoff altitude")
        self._decision_pos_wall = math.nan  # the launch decision's latency includes the takeoff: not measured
        while not s.done:
            await self.hold_while_lost()
            if self.view.battery_pct <= 0.0:
                s = on_energy_exhausted(s)
                break
            if self.view.t_s - t_start > fp.sortie_timeout_s:
                await self.safe(lambda: self.command(mav.MAV_CMD_NAV_RETURN_TO_LAUNCH, name="rtl (sortie timeout)"))
                break
            if d.edge is None:
                if d.target is not None:  # at the return target: land on the truck
                    await self.safe(lambda: self.command(mav.MAV_CMD_NAV_LAND, (0, 0, 0, math.nan, 0, 0, 0),
                                                         name="land"))
                    await self.wait_flight(lambda: self.view.rel_alt_m <= fp.land_alt_m, fp.land_timeout_s, "landing")
                    s = on_landed(s, s.node)
                else:  # no return path: the autopilot's RTL is the fallback
                    await self.safe(lambda: self.command(mav.MAV_CMD_NAV_RETURN_TO_LAUNCH, name="rtl (no return path)"))
                    await self.wait_flight(lambda: self.view.rel_alt_m <= fp.land_alt_m, fp.rtl_timeout_s,
                                           "RTL landing")
                    s = on_landed(s, self.scenario.depot)
                break
            s = on_decision(s, d)
            u = int(self.graph.dst[d.edge])
            await self.safe(lambda: self.goto(*self.graph.ne_m[u]))
            await self.upload_route(list(d.path))  # for the ground station's map, after the command
            target_ne = self.graph.ne_m[u]
            edge = d.edge
            while True:  # fly the edge; re-check its margin every decision_period_s of vehicle time
                t_check = self.view.t_s + fp.decision_period_s
                await self.wait_for(lambda: self.view.home is not None and math.dist(
                    self.ne_of(self.view.lat_deg, self.view.lon_deg), target_ne) <= fp.acceptance_radius_m
                    or self.view.battery_pct <= 0.0 or not self.link_alive() or self.view.t_s >= t_check,
                    3600.0, f"arrival at node {u}")
                if (self.view.t_s < t_check or self.view.battery_pct <= 0.0 or not self.link_alive()
                        or math.dist(self.ne_of(self.view.lat_deg, self.view.lon_deg), target_ne)
                        <= fp.acceptance_radius_m):
                    break
                self.recheck(s, edge)
            if not self.link_alive():
                continue  # hold, then re-plan from the same decision on reconnection
            s = on_arrival(s, u)
            if s.phase == "delivery":
                t_drop = self.view.t_s + self.params.uav.delivery_hover_s
                await self.wait_flight(lambda: self.view.t_s >= t_drop, 600.0, "parcel release hover")
                s = on_drop(s)
                self._report(s, "delivered")
                self.planner.start_leg(self.uav_id)
                self.log.write({"event": "delivered", "uav": self.uav_id, "customer": customer, "t_s": self.view.t_s})
            self._sortie = s
            d = self.decide(s)
        self._sortie = s
        if s.outcome is Outcome.RETURN_FAILURE:
            self._report(s, "failed", "energy exhausted")
        elif not s.delivered:
            self._report(s, "aborted", "safe abort: " + (d.reason if d is not None else ""))
        if self.view.armed and s.outcome is not Outcome.RETURN_FAILURE:
            try:
                await self.wait_for(lambda: not self.view.armed, 30.0, "auto-disarm", poll_s=0.05)
            except TimeoutError:
                await self.safe(lambda: self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, (0, 0, 0, 0, 0, 0, 0),
                                                     name="disarm"))
        return self._result(s, customer)

    def _result(self, s, customer: int) -> dict:
        r = {"customer": customer, "outcome": s.outcome.value, "delivered": s.delivered, "landed_node": s.node,
             "battery_pct": _finite(self.view.battery_pct, -1.0), "t_s": _finite(self.view.t_s, -1.0)}
        self.log.write({"event": "sortie", **r})
        return r


def _read_key(path: str) -> bytes | None:
    return load_signing_key(path) if path else None
