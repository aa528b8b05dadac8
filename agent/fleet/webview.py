"""The truck operator's live fleet view: one state object for the terminal table and a browser page.

:class:`FleetView` samples the coordinator (its latest UAV statuses and plans, the ledger, the truck's live
state) into one plain JSON-able dict, :meth:`FleetView.sample`; ``ewr coordinator``'s status table and the
page both show that dict, so they cannot disagree. It also keeps what a single status cannot say: each UAV's
track, its E_rem against its certified need (E_rem - margin) over time, and its last refusal, turn-back or
divert with the reason its decision recorded (the plan's ``reason`` and the ledger's, shown as they are).

:class:`WebServer` serves it with the standard library only (asyncio streams, HTTP/1.1, one request per
connection): ``/`` (the page, shipped in ``agent/fleet/static``: no file or tile from the internet),
``/api/state`` (the state), ``/api/scenario`` (the graph: depot, customers, truck stops, edges) and
``/api/events`` (server-sent events: the same state, at most ``push_hz`` per second). Read-only: only GET
and HEAD are served (anything else is 405), nothing changes the fleet. Loopback by default; bound to any
other address it requires a token (printed at start; ``?token=`` or ``Authorization: Bearer``), and on
loopback it checks the ``Host`` header (no DNS rebinding).
"""

from __future__ import annotations

import asyncio
import collections
import hmac
import ipaddress
import json
import logging
import math
import secrets
import time
import urllib.parse
from importlib import resources
from typing import Callable

from agent.core.errors import ConfigError
from agent.fleet.security import uav_common_name

log = logging.getLogger(__name__)

__all__ = ["FleetView", "WebServer", "parse_web_address", "is_loopback", "STATE_UAV_FIELDS", "format_table"]

EARTH_R_M = 6378137.0
#: The fields of every ``uavs[k]`` of the state (the JSON API's schema; tests hold the state to it).
STATE_UAV_FIELDS = ("id", "label", "alive", "phase", "e_rem_wh", "margin_wh", "need_wh", "ne_m", "lat", "lon",
                    "alt_rel_m", "t_s", "age_s", "next_node", "delivery_id", "assigned", "delivered", "plan",
                    "last_event", "track", "history", "refused")
#: Phases in which a UAV has made no decision yet: its status's margin means nothing, the view shows none.
NO_DECISION_PHASES = ("idle", "takeoff", "unknown")
_TRACK_MAX = 400
_HISTORY_MAX = 300


def _r(x, nd: int = 2):
    """A finite float rounded for the wire, None otherwise (JSON has no NaN)."""
    if x is None:
        return None
    x = float(x)
    return round(x, nd) if math.isfinite(x) else None


def _decimated_append(buf: list, item, cap: int) -> None:
    """Append; a full buffer keeps every other point (the old part thins out, the shape stays)."""
    buf.append(item)
    if len(buf) > cap:
        del buf[1:-1:2]


class FleetView:
    """The fleet's live state from a coordinator; ``get_coordinator`` returns the current one (or None while
    it is down: the demo's restart drill), so a restarted coordinator is followed. ``scenario``: the
    :class:`~agent.core.scenario.Scenario` (else regenerated from the mission's ScenarioRef) for the graph;
    ``origin_deg``: (lat, lon) of the depot, for positions in degrees (None: lat/lon are null)."""

    def __init__(self, get_coordinator: Callable[[], object], *, scenario=None,
                 origin_deg: tuple[float, float] | None = None, wall_clock: Callable[[], float] = time.time):
        self._get = get_coordinator
        self._scenario = scenario
        self.origin_deg = origin_deg
        self._wall = wall_clock
        self._tracks: dict[int, list] = collections.defaultdict(list)
        self._history: dict[int, list] = collections.defaultdict(list)
        self._last_seq: dict[int, int] = {}
        self._plans: dict[int, object] = {}
        self._turns: dict[int, dict] = {}
        self._hooked = None
        self._layout: dict | None = None
        self.state: dict | None = None
        self.version = 0
        self._hook(get_coordinator())       # from now on every plan is seen, not only the latest

    # ------------------------------------------------------------------ geometry
    def latlon(self, ne) -> tuple[float | None, float | None]:
        if self.origin_deg is None or ne is None:
            return None, None
        lat0, lon0 = self.origin_deg
        lat = lat0 + math.degrees(ne[0] / EARTH_R_M)
        lon = lon0 + math.degrees(ne[1] / (EARTH_R_M * math.cos(math.radians(lat0))))
        return round(lat, 7), round(lon, 7)

    def layout(self) -> dict:
        """The static picture: nodes, undirected edges, depot, UAV customers, truck stops, mission id."""
        if self._layout is not None:
            return self._layout
        co = self._get()
        m = co.mission if co is not None else None
        sc = self._scenario
        if sc is None and m is not None and m.scenario is not None:
            from agent.core.scenario import generate_scenario

            ref = m.scenario
            sc = self._scenario = generate_scenario(ref.customers, ref.uavs, seed=ref.seed)
        out = {"mission_id": m.mission_id if m else None, "nodes": [], "edges": [], "depot": None,
               "uav_customers": [], "truck_stops": [], "origin_deg": list(self.origin_deg) if self.origin_deg else None}
        if sc is not None:
            ne = sc.ne_m
            out["nodes"] = [[_r(a, 1), _r(b, 1)] for a, b in ne.tolist()]
            out["edges"] = [[a, b] for a, b in zip(sc.edge_src.tolist(), sc.edge_dst.tolist()) if a < b]
            out["depot"] = int(sc.depot)
            out["uav_customers"] = [int(c) for c in sc.uav_customers.tolist()]
            out["truck_stops"] = [int(s) for s in sc.truck_stops.tolist()]
        elif m is not None:         # no graph: the mission's points only
            out["depot"] = m.depot_node
            out["truck_stops"] = [s.node for s in m.stops]
        if m is not None:
            out["deliveries"] = [{"delivery_id": d[0], "uav_id": d[1], "customer_node": d[2], "order": d[3]}
                                 for d in m.deliveries]
        if co is not None:
            self._layout = out
        return out

    # ------------------------------------------------------------------ plans: turn-backs as they happen
    def on_plan(self, plan) -> None:
        """A UAV's plan (the coordinator's listener): a returning plan after a forward one, or the first plan of
        a sortie that already returns (a refusal at launch), is that UAV's latest turn-back, with its reason."""
        prev = self._plans.get(plan.uav_id)
        self._plans[plan.uav_id] = plan
        if plan.returning and (prev is None or not prev.returning or prev.delivery_id != plan.delivery_id):
            first = prev is None or prev.delivery_id != plan.delivery_id
            self._turns[plan.uav_id] = {"kind": "refused" if first else "turned_back", "t_s": _r(plan.t_s, 1),
                                        "delivery_id": plan.delivery_id, "reason": plan.reason, "source": "plan"}

    def _hook(self, co) -> None:
        if co is None or co is self._hooked:
            return
        listeners = getattr(co, "plan_listeners", None)
        if listeners is not None and self.on_plan not in listeners:
            listeners.append(self.on_plan)
        self._hooked = co

    # ------------------------------------------------------------------ the state
    def sample(self) -> dict:
        """The current state (also kept as ``self.state``); call it periodically for tracks and history."""
        co = self._get()
        self._hook(co)
        self.layout()
        now = self._wall()
        if co is None or getattr(co, "ledger", None) is None:
            base = dict(self.state) if self.state else {"uavs": [], "truck": None, "deliveries": None}
            base.update(coordinator="down", wall_s=round(now, 3))
            self.state = base
            self.version += 1
            return base
        m = co.mission
        rows = co.ledger.rows(m.mission_id)
        rows = [r for r in rows if r.uav_id < m.n_uavs]
        by_uav: dict[int, list] = {u: [] for u in range(m.n_uavs)}
        for r in rows:
            by_uav[r.uav_id].append(r)
        counts = {s: 0 for s in ("assigned", "in_flight", "delivered", "aborted", "failed")}
        for r in rows:
            if r.assigned:
                counts[r.state] = counts.get(r.state, 0) + 1
        uavs = []
        for u in range(m.n_uavs):
            uavs.append(self._uav_state(co, u, by_uav[u], now))
        try:
            ts = co.truck_state_msg()
            truck = {"ne_m": [_r(ts.ne_m[0], 1), _r(ts.ne_m[1], 1)], "status": ts.status, "next_stop": ts.next_stop,
                     "t_s": _r(ts.t_s, 1), "plan_revision": ts.plan_revision}
            truck["lat"], truck["lon"] = self.latlon(ts.ne_m)
        except Exception as exc:  # noqa: BLE001 - the view never breaks the coordinator
            truck = {"error": str(exc)[:200]}
        depot = [_r(m.depot_ne_m[0], 1), _r(m.depot_ne_m[1], 1)]
        truck["route"] = [depot] + [[_r(s.ne_m[0], 1), _r(s.ne_m[1], 1)] for s in co.stops] + [depot]
        truck["stops"] = [{"node": s.node, "arrive_s": _r(s.arrive_s, 1), "depart_s": _r(s.depart_s, 1)}
                          for s in co.stops]
        state = {"mission_id": m.mission_id, "epoch": co.epoch, "coordinator": "up", "wall_s": round(now, 3),
                 "uavs": uavs, "truck": truck,
                 "deliveries": {"delivered": counts["delivered"], "counts": counts,
                                # the mission's deliveries: a handed-back one has a row per UAV that held it
                                "total": len({r.delivery_id for r in rows if r.assigned}),
                                "rows": [{"delivery_id": r.delivery_id, "uav_id": r.uav_id,
                                          "customer_node": r.customer_node, "state": r.state, "reason": r.reason}
                                         for r in rows if r.assigned]},
                 "schema": 1}
        self.state = state
        self.version += 1
        return state

    def _uav_state(self, co, u: int, rows: list, now: float) -> dict:
        s = co.status.get(u)
        plan = co.plans.get(u)
        if plan is not None and self._plans.get(u) is not plan:
            self.on_plan(plan)       # a coordinator without the listener hook: sampled
        decided = s is not None and s.phase not in NO_DECISION_PHASES
        d = {"id": u, "label": f"UAV {u}", "alive": u in co.alive, "phase": s.phase if s else "unknown",
             "e_rem_wh": _r(s.energy_rem_wh) if s else None, "margin_wh": _r(s.margin_wh) if decided else None,
             "need_wh": _r(s.energy_rem_wh - s.margin_wh) if decided else None,
             "ne_m": [_r(s.ne_m[0], 1), _r(s.ne_m[1], 1)] if s else None,
             "alt_rel_m": _r(s.alt_rel_m, 1) if s else None, "t_s": _r(s.t_s, 1) if s else None,
             "age_s": _r(now - co.status_rx_wall[u], 1) if u in co.status_rx_wall else None,
             "next_node": s.next_node if s else None, "delivery_id": s.delivery_id if s else None,
             "refused": co.refused_by(uav_common_name(u)) if hasattr(co, "refused_by") else 0,
             "assigned": [r.customer_node for r in sorted(rows, key=lambda r: r.order) if r.assigned],
             "delivered": [r.customer_node for r in rows if r.state == "delivered"],
             "plan": ({"path": list(plan.path), "target": plan.target, "returning": plan.returning,
                       "reason": plan.reason, "t_s": _r(plan.t_s, 1)} if plan is not None else None)}
        d["lat"], d["lon"] = self.latlon(s.ne_m if s else None)
        # the last refusal / turn-back / divert: the plan's reason as it happens, the ledger's once recorded
        done = {r.delivery_id for r in rows if r.state == "delivered"}
        turn = self._turns.get(u)     # returning after the drop is the sortie's plan, not a turn-back
        events = [dict(turn)] if turn is not None and turn["delivery_id"] not in done else []
        for r in rows:
            if r.state in ("aborted", "failed") and r.reason:
                kind = ("refused" if r.reason.startswith("not certifiable at launch") else
                        "divert" if "divert" in r.reason else "failed" if r.state == "failed" else "aborted")
                events.append({"kind": kind, "t_s": _r(r.updated_t_s, 1), "delivery_id": r.delivery_id,
                               "reason": r.reason, "source": "ledger"})
        if s is not None and s.phase in ("refused", "diverting") and not any(
                e["delivery_id"] == s.delivery_id and e["kind"] in ("refused", "divert") for e in events):
            events.append({"kind": "refused" if s.phase == "refused" else "divert", "t_s": _r(s.t_s, 1),
                           "delivery_id": s.delivery_id, "reason": plan.reason if plan is not None else "",
                           "source": "status"})
        d["last_event"] = max(events, key=lambda e: (e["t_s"] if e["t_s"] is not None else -1e18,
                                                    e["source"] == "ledger")) if events else None
        if s is not None and self._last_seq.get(u) != s.seq:
            self._last_seq[u] = s.seq
            tr = self._tracks[u]
            p = [_r(s.ne_m[0], 1), _r(s.ne_m[1], 1)]
            if not tr or math.dist(tr[-1], p) >= 2.0:
                _decimated_append(tr, p, _TRACK_MAX)
            h = self._history[u]
            if not h or s.t_s > h[-1][0]:
                _decimated_append(h, [_r(s.t_s, 1), d["e_rem_wh"], d["need_wh"]], _HISTORY_MAX)
        d["track"] = list(self._tracks[u])
        d["history"] = list(self._history[u])
        return d

    async def run(self, period_s: float = 0.25) -> None:
        """Sample every ``period_s`` (tracks and the E_rem plot need a steady cadence); never raises."""
        while True:
            try:
                self.sample()
            except Exception as exc:  # noqa: BLE001 - a view bug must not stop the coordinator
                log.warning("fleet view: sample failed: %s", exc)
            await asyncio.sleep(period_s)


def format_table(state: dict) -> str:
    """The terminal status table from the view's state (the page shows the same numbers)."""
    head = (f"{'uav':>3} {'alive':>5} {'phase':<16} {'energy_wh':>9} {'margin_wh':>9} {'next':>5} {'done':>5}  "
            f"{'delivery':<22} {'age_s':>6} {'refused':>7}  last refusal/divert")
    lines = [head]

    def num(x, fmt):
        return format(x, fmt) if isinstance(x, (int, float)) and math.isfinite(x) else "-"
    for r in state.get("uavs", []):
        ev = r.get("last_event")
        evs = f"{ev['kind']}: {ev['reason']}"[:60] if ev else "-"
        done = f"{len(r.get('delivered') or [])}/{len(r.get('assigned') or [])}"
        lines.append(f"{r['id']:>3} {('yes' if r['alive'] else 'no'):>5} {r['phase']:<16} "
                     f"{num(r['e_rem_wh'], '9.1f'):>9} {num(r['margin_wh'], '9.1f'):>9} "
                     f"{(r['next_node'] if r['next_node'] is not None else '-'):>5} {done:>5}  "
                     f"{(r['delivery_id'] or '-'):<22} {num(r['age_s'], '6.1f'):>6} {r.get('refused', 0):>7}  {evs}")
    dl = state.get("deliveries") or {}
    if dl:
        lines.append(f"deliveries {dl.get('delivered', 0)} of {dl.get('total', 0)}"
                     + ("" if state.get("coordinator", "up") == "up" else "  (coordinator down)"))
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------ HTTP
def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def parse_web_address(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[::1]:8080`` for IPv6; port 0 = a free one) -> (host, port); ConfigError otherwise."""
    host, sep, port = str(text).rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ConfigError(f"--web {text!r}: expected HOST:PORT, e.g. 127.0.0.1:8080 (port 0: a free port)")
    return host.strip("[]"), int(port)


_STATIC = {"/": ("index.html", "text/html; charset=utf-8"), "/index.html": ("index.html", "text/html; charset=utf-8"),
           "/app.js": ("app.js", "text/javascript; charset=utf-8"),
           "/style.css": ("style.css", "text/css; charset=utf-8")}
_REASONS = {200: "OK", 400: "Bad Request", 401: "Unauthorized", 403: "Forbidden", 404: "Not Found",
            405: "Method Not Allowed", 408: "Request Timeout", 431: "Request Header Fields Too Large",
            503: "Service Unavailable"}
_SECURITY_HEADERS = ("X-Content-Type-Options: nosniff\r\nX-Frame-Options: DENY\r\nReferrer-Policy: no-referrer\r\n"
                     "Content-Security-Policy: default-src 'self'; img-src 'self' data:; frame-ancestors 'none'\r\n"
                     "Cache-Control: no-store\r\n")


class WebServer:
    """Serves a :class:`FleetView` over HTTP (see the module docstring). ``await start()``, ``await stop()``."""

    def __init__(self, view: FleetView, host: str = "127.0.0.1", port: int = 0, *, token: str | None = None,
                 push_hz: float = 2.0, max_clients: int = 32, max_streams: int = 8):
        self.view, self.host, self.port = view, host, int(port)
        self.loopback = is_loopback(host)
        self.token = token if token is not None else (None if self.loopback else secrets.token_urlsafe(18))
        self.push_period_s = 1.0 / max(min(push_hz, 5.0), 0.1)      # at most a few updates per second
        self.max_clients, self.max_streams = max_clients, max_streams
        self._server: asyncio.base_events.Server | None = None
        self._clients = 0
        self._streams = 0
        self._tasks: set[asyncio.Task] = set()
        self._static: dict[str, bytes] = {}
        self.requests = collections.Counter()

    @property
    def url(self) -> str:
        h = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{h}:{self.port}/" + (f"?token={self.token}" if self.token else "")

    async def start(self) -> "WebServer":
        pkg = resources.files("agent.fleet") / "static"
        for path, (name, _) in _STATIC.items():
            self._static[path] = (pkg / name).read_bytes()
        if self.token is not None:   # the page's own script and style carry the token too (every request needs it)
            q = "?token=" + urllib.parse.quote(self.token, safe="")
            for path in ("/", "/index.html"):
                self._static[path] = self._static[path].replace(b'src="app.js"', f'src="app.js{q}"'.encode()) \
                    .replace(b'href="style.css"', f'href="style.css{q}"'.encode())
        self._server = await asyncio.start_server(self._handle, self.host, self.port, limit=16384)
        self.port = self._server.sockets[0].getsockname()[1]
        if self.view.state is None:
            self.view.sample()
        return self

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
            for t in list(self._tasks):
                t.cancel()
            await asyncio.gather(*self._tasks, return_exceptions=True)
            try:
                await asyncio.wait_for(self._server.wait_closed(), 2.0)
            except asyncio.TimeoutError:
                pass
            self._server = None

    # ------------------------------------------------------------------ one connection
    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        self._tasks.add(task)
        self._clients += 1
        try:
            if self._clients > self.max_clients:
                await self._send(writer, 503, b"too many connections\n")
                return
            try:
                head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), 10.0)
            except asyncio.TimeoutError:
                await self._send(writer, 408, b"request timeout\n")
                return
            except asyncio.LimitOverrunError:
                await self._send(writer, 431, b"request head too large\n")
                return
            except asyncio.IncompleteReadError:
                return
            await self._respond(head, writer)
        except (ConnectionError, asyncio.IncompleteReadError):
            pass
        except Exception as exc:  # noqa: BLE001 - one bad request never stops the server
            log.warning("web: request failed: %s", exc)
        finally:
            self._clients -= 1
            self._tasks.discard(task)
            try:
                writer.close()
            except Exception:  # noqa: BLE001
                pass

    async def _respond(self, head: bytes, writer: asyncio.StreamWriter) -> None:
        try:
            lines = head.decode("latin-1").split("\r\n")
            method, target, version = lines[0].split(" ")
            headers = {}
            for ln in lines[1:]:
                if ln:
                    k, _, v = ln.partition(":")
                    headers[k.strip().lower()] = v.strip()
        except ValueError:
            self.requests["bad"] += 1
            await self._send(writer, 400, b"bad request\n")
            return
        if not version.startswith("HTTP/1."):
            await self._send(writer, 400, b"HTTP/1.x only\n")
            return
        if method not in ("GET", "HEAD"):      # read-only: it never accepts a command
            self.requests["refused_method"] += 1
            await self._send(writer, 405, b"read-only: GET and HEAD only\n", extra="Allow: GET, HEAD\r\n")
            return
        url = urllib.parse.urlsplit(target)
        path = url.path
        if self.loopback and not self._host_ok(headers.get("host", "")):
            self.requests["refused_host"] += 1
            await self._send(writer, 403, b"Host header is not this loopback address\n")
            return
        if self.token is not None and not self._token_ok(url.query, headers.get("authorization", "")):
            self.requests["refused_token"] += 1
            await self._send(writer, 401, b"token required: open the URL printed at start (?token=...)\n",
                             extra='WWW-Authenticate: Bearer realm="ewr"\r\n')
            return
        body_only = method == "GET"
        self.requests[path if path in _STATIC or path.startswith("/api/") else "other"] += 1
        if path in _STATIC:
            await self._send(writer, 200, self._static[path], _STATIC[path][1], body=body_only)
        elif path == "/api/state":
            state = self.view.state if self.view.state is not None else self.view.sample()
            await self._send(writer, 200, _json(state), "application/json", body=body_only)
        elif path == "/api/scenario":
            await self._send(writer, 200, _json(self.view.layout()), "application/json", body=body_only)
        elif path == "/api/events":
            await self._stream(writer, body_only)
        else:
            await self._send(writer, 404, b"not found\n")

    def _host_ok(self, host_header: str) -> bool:
        """A loopback server answers only requests addressed to a loopback name (a page of another site
        that resolves its own name to 127.0.0.1 sends its own Host: DNS rebinding)."""
        h = host_header.strip().lower()
        name = h[1:h.find("]")] if h.startswith("[") and "]" in h else h.partition(":")[0]
        return name == "localhost" or is_loopback(name)

    def _token_ok(self, query: str, auth: str) -> bool:
        given = urllib.parse.parse_qs(query).get("token", [""])[0]
        if not given and auth.lower().startswith("bearer "):
            given = auth[7:].strip()
        return bool(given) and hmac.compare_digest(given.encode(), self.token.encode())

    async def _send(self, writer, status: int, payload: bytes, ctype: str = "text/plain; charset=utf-8", *,
                    body: bool = True, extra: str = "") -> None:
        head = (f"HTTP/1.1 {status} {_REASONS.get(status, 'OK')}\r\nContent-Type: {ctype}\r\n"
                f"Content-Length: {len(payload)}\r\nConnection: close\r\n{_SECURITY_HEADERS}{extra}\r\n")
        writer.write(head.encode("latin-1") + (payload if body else b""))
        await writer.drain()

    async def _stream(self, writer, body: bool) -> None:
        """Server-sent events: the state whenever it changed, at most every ``push_period_s``."""
        if self._streams >= self.max_streams:
            await self._send(writer, 503, b"too many event streams\n")
            return
        self._streams += 1
        try:
            writer.write(("HTTP/1.1 200 OK\r\nContent-Type: text/event-stream\r\nConnection: close\r\n"
                          f"{_SECURITY_HEADERS}\r\n").encode("latin-1"))
            await writer.drain()
            if not body:
                return
            writer.write(b"retry: 1000\n\n")
            sent, last_ping = -1, time.monotonic()
            while True:
                if self.view.version != sent and self.view.state is not None:
                    sent = self.view.version
                    writer.write(b"event: state\ndata: " + _json(self.view.state) + b"\n\n")
                    await asyncio.wait_for(writer.drain(), 10.0)     # a stalled reader is dropped
                elif time.monotonic() - last_ping > 15.0:
                    writer.write(b": ping\n\n")
                    await asyncio.wait_for(writer.drain(), 10.0)
                    last_ping = time.monotonic()
                await asyncio.sleep(self.push_period_s)
        except asyncio.TimeoutError:
            pass
        finally:
            self._streams -= 1


def _json(obj) -> bytes:
    return json.dumps(obj, allow_nan=False, separators=(",", ":")).encode()
