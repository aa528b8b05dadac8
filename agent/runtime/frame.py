"""One mission frame across restarts: where the depot (the frame's origin) comes from, and where the vehicle is in it.

The mission's north-east frame is centred on the depot and latched once (:meth:`MissionGeometry.latch`). A first
HOME_POSITION is the depot only when the vehicle boots there: PX4 moves home to every landing point, ArduCopter
to where it arms, so an agent restarted after a landing at a truck stop would re-base the whole mission on the
stop. The origin therefore comes, best first, from:

1. ``[scenario] depot_lat_lon_deg`` (declared in the configuration);
2. the flight log's last run (from its ``start`` record), when the vehicle may not stand at the depot now: that
   run never wrote its ``end`` (the agent crashed or was killed, and systemd restarted it), or it last put
   the vehicle on another node (a landing at a truck stop): its ``mission_origin`` carries over;
3. the first HOME_POSITION (the vehicle boots at the depot).

At start on the ground the vehicle must then stand on a launch node (the depot or a truck stop) of that
frame (:func:`start_node`), else a preflight blocker names the distance.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path

from agent.runtime.common import EARTH_R_M, VehicleRebooted, _finite
from agent.runtime.ports import FlightLogPort, VehicleState

# the messages whose time_boot_ms the agent's handlers clock themselves; every other message of the autopilot
# with a time_boot_ms is clocked too: PX4 sends no GLOBAL_POSITION_INT or ATTITUDE for 35 s after a boot (its
# estimator), but LOCAL_POSITION_NED, SYSTEM_TIME, ... from 0.3 s (recorded power cycle): the reboot is seen then
BOOT_CLOCKED = frozenset({"GLOBAL_POSITION_INT", "ATTITUDE"})
START_NODE_RADIUS_M = 25.0   # on the ground at start within this of a mission node: the sortie launches there


def initial_origin(depot_lat_lon_deg: tuple[float, ...], flight_log: str | Path,
                   depot: int = 0) -> tuple[float, float, str] | None:
    """(lat, lon, where from) of the mission frame's origin before any HOME_POSITION, or None (the first
    HOME_POSITION is latched)."""
    if depot_lat_lon_deg:
        return float(depot_lat_lon_deg[0]), float(depot_lat_lon_deg[1]), "config"
    return last_run_origin(flight_log, depot)


def last_run_origin(flight_log: str | Path, depot: int = 0) -> tuple[float, float, str] | None:
    """The ``mission_origin`` (lat, lon, why) of the flight log's last run when the vehicle may not be at the
    depot now: that run has no ``end`` record (interrupted), or it last put the vehicle on another node (its
    latest ``start_position``, ``landed`` or ``sortie`` record's node). None otherwise, or without a readable
    log. Lines that are not JSON (a record cut by the crash) are skipped."""
    path = Path(flight_log)
    origin: tuple[float, float] | None = None
    ended, node = True, None
    try:
        with path.open("r", encoding="utf-8", errors="replace") as fh:
            for line in fh:
                if '"event": "' not in line:
                    continue
                kind = line.split('"event": "', 1)[1].split('"', 1)[0]
                if kind == "start":
                    origin, ended, node = None, False, None
                elif kind == "end":
                    ended = True
                elif kind in ("mission_origin", "start_position", "landed", "sortie") and not ended:
                    try:
                        rec = json.loads(line)
                    except ValueError:
                        continue
                    if kind == "mission_origin":
                        lat, lon = float(rec.get("lat", math.nan)), float(rec.get("lon", math.nan))
                        if math.isfinite(lat) and math.isfinite(lon):
                            origin = (lat, lon)
                    else:
                        k = rec.get("at_node") if kind == "sortie" else rec.get("node")
                        node = int(k) if isinstance(k, int) else node
    except OSError:
        return None
    if origin is None:
        return None
    if not ended:
        return origin[0], origin[1], "interrupted run"
    if node is not None and node != int(depot):
        return origin[0], origin[1], f"last run ended at node {node}"
    return None


def start_node(agent) -> int:
    """The node the first sortie launches from: the launch node (the depot or a truck stop) the vehicle stands
    on in the latched frame, within ``START_NODE_RADIUS_M``; logged (``start_position``). Farther from every
    one, the frame is in doubt (a wrong declared depot, a vehicle landed elsewhere): a preflight blocker."""
    from agent.runtime.preflight import PreflightBlocked

    v = agent.view
    here = agent.ne_of(v.lat_deg, v.lon_deg) if math.isfinite(v.lat_deg) and math.isfinite(v.lon_deg) else None
    targets = [int(k) for k in agent.graph.targets]
    d = {k: math.dist(here, agent.graph.ne_m[k]) for k in targets} if here is not None else {}
    node = min(d, key=d.__getitem__) if d else int(agent.scenario.depot)
    dist = d.get(node, math.inf)
    agent.log.write({"event": "start_position", "node": node, "dist_m": round(dist, 2) if math.isfinite(dist) else None,
                     "origin": list(agent.origin) if agent.origin else None, "origin_from": getattr(agent, "origin_from", None),
                     "t_s": v.t_s if math.isfinite(v.t_s) else -1.0})
    if not dist <= START_NODE_RADIUS_M:
        raise PreflightBlocked(f"start position: the vehicle is {dist:.0f} m from the nearest launch node ({node}) "
                               f"of the mission frame (origin from {getattr(agent, 'origin_from', None)}): set "
                               f"[scenario] depot_lat_lon_deg, or bring the vehicle to the depot or a truck stop")
    return node


class MissionGeometry:
    """The MissionFrame port: the mission's north-east frame, its origin latched once (:meth:`latch`, on every
    HOME_POSITION: the module's rules), positions in it and its nodes. ``state``: the telemetry's view (home, the
    position's altitudes); ``ne_m``: each node's (north, east) in m; ``known``: the origin known before any
    HOME_POSITION (:func:`initial_origin`); ``check()``: raised when the home is unknown (after a reboot) before
    :class:`VehicleRebooted`."""

    def __init__(self, state: VehicleState, ne_m, log: FlightLogPort, check: Callable[[], None],
                 known: tuple[float, float, str] | None):
        self.state, self.ne_m, self.log, self.check, self.known = state, ne_m, log, check, known
        self.origin: tuple[float, float] | None = None   # the frame's origin (the depot): latched once
        self.origin_from: str | None = None

    def latch(self, why: str) -> None:
        """The mission frame's origin is latched once: the depot, where the vehicle is (its first HOME_POSITION)
        before the first arming. A later HOME_POSITION (PX4 moves home to every landing point, ArduCopter to
        where it arms) never re-bases it: home is only an altitude reference."""
        v = self.state.view
        if self.origin is not None or v.home is None or v.home == (0.0, 0.0):   # (0, 0): no home yet
            return
        known = self.known                 # declared, or an interrupted run's (initial_origin)
        self.origin, self.origin_from = (known[:2], known[2]) if known is not None else (v.home, why)
        self.log.write({"event": "mission_origin", "lat": self.origin[0], "lon": self.origin[1],
                        "from": self.origin_from, "home": list(v.home), "armed": v.armed, "t_s": _finite(v.t_s, -1.0)})

    def alt_ref_msl_m(self) -> float:
        """AMSL of the ground the relative altitudes are counted from: HOME_POSITION.altitude (else the
        position's alt - relative_alt)."""
        v = self.state.view
        if math.isfinite(v.home_alt_msl_m):
            return v.home_alt_msl_m
        return v.alt_msl_m - v.rel_alt_m

    def nearest_node(self, lat: float, lon: float) -> tuple[int | None, float]:
        """The mission node nearest to a position and its distance (m): where the vehicle really is."""
        if self.origin is None or not (math.isfinite(lat) and math.isfinite(lon)):
            return None, math.inf
        here = self.ne_of(lat, lon)
        d = [math.dist(here, p) for p in self.ne_m]
        k = min(range(len(d)), key=d.__getitem__)
        return int(k), float(d[k])

    def ne_of(self, lat: float, lon: float) -> tuple[float, float]:
        lat0, lon0 = self._reference()
        r_n, r_e = _radii_m(lat0)
        return math.radians(lat - lat0) * r_n, math.radians(lon - lon0) * r_e

    def _reference(self) -> tuple[float, float]:
        """The frame's origin, else home; no home (after a reboot, until re-synchronized): the check, then
        :class:`VehicleRebooted`."""
        home = self.state.view.home
        if home is None:
            self.check()
            raise VehicleRebooted("no HOME_POSITION (vehicle not synchronized)")
        return self.origin or home

    def node_ne_m(self, node: int) -> tuple[float, float]:
        n, e = self.ne_m[int(node)]
        return float(n), float(e)

    def latlon_of(self, n: float, e: float) -> tuple[float, float]:
        lat0, lon0 = self._reference()
        r_n, r_e = _radii_m(lat0)
        return lat0 + math.degrees(n / r_n), lon0 + math.degrees(e / r_e)


def _radii_m(lat_deg: float) -> tuple[float, float]:
    """The local tangent plane's metres per radian north (WGS-84 meridian radius) and east (prime vertical x
    cos lat) at ``lat_deg``: a sphere of EARTH_R_M is 0.17 % off north at 45 deg (2.5 m on 1.5 km), enough to
    land a copter outside a 2 m landing spot."""
    a, e2 = EARTH_R_M, 6.69437999014e-3
    s2 = math.sin(math.radians(lat_deg)) ** 2
    return a * (1.0 - e2) / (1.0 - e2 * s2) ** 1.5, a / math.sqrt(1.0 - e2 * s2) * math.cos(math.radians(lat_deg))
