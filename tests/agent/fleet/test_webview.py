"""The fleet view's state (its schema, its numbers against the messages and the ledger, refusals and diverts)
and its HTTP server (read-only, loopback Host check, token, SSE), on a real coordinator's handlers and ledger."""

from __future__ import annotations

import asyncio
import json
import math
import time
from importlib import resources

import pytest

from agent.adapters.ledger import Ledger
from agent.core.scenario import generate_scenario
from agent.fleet.config import loopback_config
from agent.fleet.coordinator import Coordinator, mission_from_scenario
from agent.fleet.messages import DeliveryEvent, UavPlan, UavStatus
from agent.fleet.webview import STATE_UAV_FIELDS, FleetView, WebServer, format_table, is_loopback, parse_web_address
from agent.core.errors import ConfigError
from tests.paths import REPO

ORIGIN = (41.4117, -81.8498)


@pytest.fixture
def fleet(tmp_path):
    """A coordinator (not started: its real handlers and a real SQLite ledger) and a view of it."""
    sc = generate_scenario(10, 3, seed=0)
    mission = mission_from_scenario(sc, "web-1")
    cfg = loopback_config(1, ledger_path=tmp_path / "ledger.sqlite")
    led = Ledger(tmp_path / "ledger.sqlite")
    co = Coordinator(cfg, mission, ledger=led, mission_clock=lambda: 100.0)
    led.assign(mission.mission_id, mission.deliveries)
    view = FleetView(lambda: co, scenario=sc, origin_deg=ORIGIN)
    yield co, view, mission
    led.close()


def status(uav, seq, *, phase="outbound_loaded", e=80.0, margin=12.5, ne=(100.0, -50.0), t=10.0, delivery=None,
           nxt=3):
    return UavStatus(uav_id=uav, seq=seq, t_s=t, ne_m=ne, alt_rel_m=30.0, energy_rem_wh=e, margin_wh=margin,
                     phase=phase, next_node=nxt, delivery_id=delivery, sent_wall_s=time.time())


def plan(uav, seq, *, returning, reason, delivery, t=10.0, path=(0, 3)):
    return UavPlan(uav_id=uav, seq=seq, t_s=t, delivery_id=delivery, path=path, target=path[-1] if returning else None,
                   returning=returning, reason=reason, sent_wall_s=time.time())


def event(did, uav, seq, state, reason="", t=20.0):
    return DeliveryEvent(delivery_id=did, uav_id=uav, event_seq=seq, state=state, t_s=t, reason=reason,
                         sent_wall_s=time.time())


def test_state_schema_and_numbers_match_the_statuses(fleet):
    co, view, mission = fleet
    d0 = mission.for_uav(0)[0][0]
    co._on_status(status(0, 1, e=80.0, margin=12.5, delivery=d0))
    co._on_status(status(0, 2, e=79.0, margin=11.25, ne=(140.0, -60.0), t=12.0, delivery=d0))
    st = view.sample()
    text = json.dumps(st, allow_nan=False)          # plain JSON: no NaN, no numpy
    assert json.loads(text) == st
    assert set(st) >= {"uavs", "truck", "deliveries", "mission_id", "epoch"}
    assert [u["id"] for u in st["uavs"]] == [0, 1, 2] and [u["label"] for u in st["uavs"]] == ["UAV 0", "UAV 1",
                                                                                                   "UAV 2"]
    for u in st["uavs"]:
        assert set(u) == set(STATE_UAV_FIELDS)
    u0 = st["uavs"][0]
    assert (u0["phase"], u0["e_rem_wh"], u0["margin_wh"], u0["need_wh"]) == ("outbound_loaded", 79.0, 11.25, 67.75)
    assert u0["ne_m"] == [140.0, -60.0] and u0["next_node"] == 3 and u0["delivery_id"] == d0
    lat = ORIGIN[0] + math.degrees(140.0 / 6378137.0)
    assert u0["lat"] == pytest.approx(lat, abs=1e-6) and u0["lon"] < ORIGIN[1]
    assert u0["assigned"] == [c for _, _, c, _ in mission.for_uav(0)] and u0["delivered"] == []
    assert u0["history"][-1] == [12.0, 79.0, 67.75]
    assert st["uavs"][1]["phase"] == "unknown" and st["uavs"][1]["e_rem_wh"] is None
    co._on_status(status(1, 1, phase="takeoff", e=95.0, margin=0.0))    # no decision yet: no margin shown
    u1 = view.sample()["uavs"][1]
    assert (u1["phase"], u1["e_rem_wh"], u1["margin_wh"], u1["need_wh"]) == ("takeoff", 95.0, None, None)
    assert st["deliveries"]["delivered"] == 0 and st["deliveries"]["total"] == len(mission.deliveries)
    assert st["truck"]["status"] in ("driving", "dwelling") and len(st["truck"]["route"]) == len(mission.stops) + 2
    lay = view.layout()
    assert lay["depot"] == 0 and len(lay["nodes"]) == 42 and len(lay["edges"]) == 186 // 2
    # the terminal table prints the same numbers
    row = [ln for ln in format_table(st).splitlines() if ln.split()[0] == "0"][0].split()
    assert row[2:5] == ["outbound_loaded", "79.0", "11.2"] or row[2:5] == ["outbound_loaded", "79.0", "11.3"]
    assert "deliveries 0 of 7" in format_table(st)


def test_a_handed_back_delivery_is_counted_once_in_the_total(fleet):
    """Recourse gives a refused delivery a second ledger row (the UAV it was handed to): the page's total is
    the mission's deliveries, not the rows (it read 8 of 7 in the browser demo once a refusal was handed on)."""
    co, view, mission = fleet
    d0 = mission.for_uav(0)[0][0]
    co._on_event(DeliveryEvent(d0, 0, 1, "aborted", 5.0, "not certifiable at launch", time.time()))
    assert co.ledger.hand_back(d0, 0, 1, reason="not certifiable at launch", t_s=6.0)
    dl = view.sample()["deliveries"]
    assert dl["total"] == len(mission.deliveries) == 7
    assert dl["counts"]["aborted"] == 1 and sum(dl["counts"].values()) == 8     # both rows still shown
    assert "deliveries 0 of 7" in format_table(view.sample())


def test_refusal_turn_back_divert_and_delivery_show_with_their_reasons(fleet):
    co, view, mission = fleet
    (d0, _, c0, _), = mission.for_uav(0)[:1]
    d1 = mission.for_uav(1)[0][0]
    d2 = mission.for_uav(2)[0][0]
    # UAV 0 refused at launch: its first plan of the sortie already returns; the status says refused
    co._on_plan(plan(0, 1, returning=True, reason="at return target", delivery=d0, path=(0,)))
    co._on_status(status(0, 1, phase="refused", margin=70.0, delivery=d0))
    # UAV 1 flies out, then turns back mid-route
    co._on_plan(plan(1, 1, returning=False, reason="admissible", delivery=d1))
    co._on_plan(plan(1, 2, returning=True, reason="no admissible edge; return bound 9.10 Wh", delivery=d1, t=30.0))
    co._on_status(status(1, 1, phase="return_loaded", margin=20.0, delivery=d1, t=30.0))
    # UAV 2 delivers: its return after the drop is no turn-back
    co._on_plan(plan(2, 1, returning=False, reason="admissible", delivery=d2))
    co.ledger.apply_event(event(d2, 2, 1, "in_flight"))
    co.ledger.apply_event(event(d2, 2, 2, "delivered"))
    co._on_plan(plan(2, 2, returning=True, reason="returning; return bound 3.91 Wh", delivery=d2, t=40.0))
    co._on_status(status(2, 1, phase="return_unloaded", margin=33.0, delivery=d2, t=40.0))
    st = view.sample()
    u0, u1, u2 = st["uavs"]
    assert u0["phase"] == "refused" and u0["last_event"]["kind"] == "refused"
    assert u0["last_event"]["reason"] == "at return target"
    assert u1["last_event"]["kind"] == "turned_back" and u1["last_event"]["reason"].startswith("no admissible edge")
    assert u2["last_event"] is None and u2["delivered"] == [mission.for_uav(2)[0][2]]
    assert st["deliveries"]["delivered"] == 1
    # the ledger's reason, once recorded, is the latest word (as the agent wrote it)
    co.ledger.apply_event(event(d0, 0, 1, "aborted", "not certifiable at launch: at return target", t=50.0))
    co.ledger.apply_event(event(d1, 1, 1, "aborted", "diverted to node 12 (no headway toward node 3)", t=60.0))
    st = view.sample()
    assert st["uavs"][0]["last_event"] == {"kind": "refused", "t_s": 50.0, "delivery_id": d0, "source": "ledger",
                                           "reason": "not certifiable at launch: at return target"}
    assert st["uavs"][1]["last_event"]["kind"] == "divert"
    table = format_table(st)
    assert "refused: not certifiable at launch" in table and "divert: diverted to node 12" in table
    assert "deliveries 1 of 7" in table


def test_a_restarted_coordinator_is_followed_and_a_down_one_keeps_the_last_state(fleet, tmp_path):
    co, _, mission = fleet
    holder = {"co": co}
    view = FleetView(lambda: holder["co"])
    co._on_status(status(0, 1))
    assert view.sample()["coordinator"] == "up"
    holder["co"] = None
    st = view.sample()
    assert st["coordinator"] == "down" and st["uavs"][0]["e_rem_wh"] == 80.0
    holder["co"] = co
    co._on_plan(plan(0, 1, returning=True, reason="at return target", delivery=mission.for_uav(0)[0][0], path=(0,)))
    assert view.sample()["uavs"][0]["last_event"]["kind"] == "refused"
    assert view.on_plan in co.plan_listeners


def test_web_address_and_loopback():
    assert parse_web_address("127.0.0.1:0") == ("127.0.0.1", 0)
    assert parse_web_address("[::1]:8080") == ("::1", 8080)
    for bad in ("127.0.0.1", ":80", "host:x", "h:70000"):
        with pytest.raises(ConfigError, match="HOST:PORT"):
            parse_web_address(bad)
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.5")


def test_the_page_ships_with_the_package():
    static = resources.files("agent.fleet") / "static"
    page = (static / "index.html").read_text()
    assert 'src="app.js"' in page and "http" not in page.replace('xmlns="http://www.w3.org/2000/svg"', "")
    js = (static / "app.js").read_text()
    assert "innerHTML" not in js and "http://" not in js.replace('"http://www.w3.org/2000/svg"', "")
    assert '"agent.fleet" = ["static/*.html", "static/*.js", "static/*.css"]' in (REPO / "pyproject.toml").read_text()


async def _request(port: int, head: str) -> tuple[int, dict, bytes]:
    r, w = await asyncio.open_connection("127.0.0.1", port)
    w.write(head.encode())
    await w.drain()
    data = await asyncio.wait_for(r.read(), 10.0)
    w.close()
    top, _, body = data.partition(b"\r\n\r\n")
    lines = top.decode().split("\r\n")
    hdrs = {k.lower(): v.strip() for k, _, v in (ln.partition(":") for ln in lines[1:])}
    return int(lines[0].split()[1]), hdrs, body


def _get(path: str, host: str = "127.0.0.1", method: str = "GET", extra: str = "") -> str:
    return f"{method} {path} HTTP/1.1\r\nHost: {host}\r\n{extra}\r\n"


def test_server_is_read_only_loopback_checked_and_pushes_the_same_state(fleet):
    co, view, mission = fleet
    co._on_status(status(0, 1, e=77.5, margin=8.0))

    async def go():
        srv = await WebServer(view, "127.0.0.1", 0).start()
        try:
            assert srv.token is None and srv.url == f"http://127.0.0.1:{srv.port}/"
            code, hdrs, body = await _request(srv.port, _get("/api/state"))
            assert code == 200 and hdrs["content-type"] == "application/json"
            st = json.loads(body)
            assert st == json.loads(json.dumps(view.state)) and st["uavs"][0]["e_rem_wh"] == 77.5
            assert "default-src 'self'" in hdrs["content-security-policy"] and hdrs["cache-control"] == "no-store"
            code, hdrs, body = await _request(srv.port, _get("/"))
            assert code == 200 and b"EWR fleet view" in body and hdrs["content-type"].startswith("text/html")
            code, _, body = await _request(srv.port, _get("/api/scenario"))
            assert code == 200 and len(json.loads(body)["nodes"]) == 42
            for method in ("POST", "PUT", "DELETE", "PATCH", "OPTIONS"):   # it never accepts a command
                code, hdrs, _ = await _request(srv.port, _get("/api/state", method=method,
                                                              extra="Content-Length: 0\r\n"))
                assert code == 405 and hdrs["allow"] == "GET, HEAD", method
            code, _, body = await _request(srv.port, _get("/api/state", method="HEAD"))
            assert code == 200 and body == b""
            assert (await _request(srv.port, _get("/api/state", host="evil.example:80")))[0] == 403  # DNS rebinding
            assert (await _request(srv.port, _get("/api/state", host=f"localhost:{srv.port}")))[0] == 200
            assert (await _request(srv.port, _get("/../../etc/passwd")))[0] == 404
            assert (await _request(srv.port, "garbage\r\n\r\n"))[0] == 400
            # server-sent events: the same fields; a new sample is pushed
            r, w = await asyncio.open_connection("127.0.0.1", srv.port)
            w.write(_get("/api/events").encode())
            await w.drain()
            head = await asyncio.wait_for(r.readuntil(b"\r\n\r\n"), 5.0)
            assert b"200 OK" in head and b"text/event-stream" in head
            first = await _next_event(r)
            assert set(first["uavs"][0]) == set(STATE_UAV_FIELDS)
            co._on_status(status(0, 2, e=70.0, margin=5.0, t=20.0))
            view.sample()
            second = await _next_event(r)
            assert second["uavs"][0]["e_rem_wh"] == 70.0 and second["uavs"][0]["need_wh"] == 65.0
            w.close()
        finally:
            await srv.stop()
    asyncio.run(go())


async def _next_event(r) -> dict:
    while True:
        block = await asyncio.wait_for(r.readuntil(b"\n\n"), 5.0)
        for ln in block.decode().splitlines():
            if ln.startswith("data: "):
                return json.loads(ln[6:])


def test_a_token_is_required_when_set_and_generated_off_loopback(fleet):
    _, view, _ = fleet
    assert WebServer(view, "0.0.0.0", 8080).token and not WebServer(view, "0.0.0.0", 8080).loopback
    assert WebServer(view, "0.0.0.0", 8080).token != WebServer(view, "0.0.0.0", 8080).token

    async def go():
        srv = await WebServer(view, "127.0.0.1", 0, token="s3cret-token").start()
        try:
            assert srv.url.endswith("/?token=s3cret-token")
            for path in ("/", "/api/state", "/api/events", "/app.js"):
                assert (await _request(srv.port, _get(path)))[0] == 401, path
            assert (await _request(srv.port, _get("/api/state?token=wrong")))[0] == 401
            assert (await _request(srv.port, _get("/api/state?token=s3cret-token")))[0] == 200
            code, _, page = await _request(srv.port, _get("/?token=s3cret-token"))
            assert code == 200 and b'src="app.js?token=s3cret-token"' in page    # the page's assets carry it
            assert (await _request(srv.port, _get("/app.js?token=s3cret-token")))[0] == 200
            assert (await _request(srv.port, _get("/style.css?token=s3cret-token")))[0] == 200
            assert (await _request(srv.port, _get("/api/state", extra="Authorization: Bearer s3cret-token\r\n")))[0] \
                == 200
            assert (await _request(srv.port, _get("/api/state?token=s3cret-token", method="POST")))[0] == 405
        finally:
            await srv.stop()
    asyncio.run(go())


def test_ewr_coordinator_web_serves_the_view_and_its_table(tmp_path):
    import socket
    import subprocess
    import sys
    import urllib.error
    import urllib.request

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        zport = s.getsockname()[1]
    bad = subprocess.run([sys.executable, "-m", "agent.cli.main", "coordinator", "--web", "nowhere"], cwd=REPO,
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--web 'nowhere': expected HOST:PORT" in bad.stderr, bad.stderr
    p = subprocess.Popen([sys.executable, "-m", "agent.cli.main", "coordinator", "--ledger", str(tmp_path / "l.sqlite"),
                          "--listen", f"tcp/127.0.0.1:{zport}", "--web", "127.0.0.1:0", "--web-origin", "41.4,-81.8",
                          "--duration-s", "6", "--table-period-s", "1", "--insecure"], cwd=REPO, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().startswith("coordinator: fleet 'ewr'")
        line = p.stdout.readline()
        assert line.startswith("coordinator: fleet view on http://127.0.0.1:") and "(read-only)" in line, line
        url = line.split()[4]
        with urllib.request.urlopen(url + "api/state", timeout=5) as r:
            st = json.load(r)
        assert [u["label"] for u in st["uavs"]] == ["UAV 0", "UAV 1", "UAV 2"] and st["deliveries"]["total"] == 7
        assert st["truck"]["lat"] is not None
        with pytest.raises(urllib.error.HTTPError) as exc:
            urllib.request.urlopen(urllib.request.Request(url + "api/state", data=b"{}", method="POST"), timeout=5)
        assert exc.value.code == 405
        exc.value.close()
        out, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate(timeout=10)
        p.stdout.close()
        p.stderr.close()
    assert p.returncode == 0, err
    assert "deliveries 0 of 7" in out and "last refusal/divert" in out
