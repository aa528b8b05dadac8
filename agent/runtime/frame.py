"""One mission frame across restarts: where the depot (the frame's origin) comes from, and where the vehicle is in it.

The mission's north-east frame is centred on the depot and latched once (``Agent._latch_origin``). A first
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
from pathlib import Path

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
