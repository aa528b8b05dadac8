"""The fleet view in a real browser: ``ewr demo --web 127.0.0.1:0`` (3 sim_bridge vehicles, 3 agents, real Zenoh
and MAVLink on loopback, one sortie each at 50x), its ``/api/state`` read mid-flight, and the page rendered by
headless Chromium (the distribution's ``chromium``; ``.ci/run`` installs it), which must show the map, every
UAV, live updates over server-sent events and a delivery by the end. ``EWR_FLEET_VIEW_SCREENSHOT=PATH`` also
saves the screenshot (docs/fleet_view.png is made so)."""

from __future__ import annotations

import json
import os
import queue
import re
import subprocess
import sys
import threading
import time
import urllib.request

import pytest

from agent.fleet.webview import STATE_UAV_FIELDS
from tests.agent.fleet.headless import Browser, find_chromium
from tests.paths import REPO

FLYING = ("outbound_loaded", "delivery", "return_loaded", "return_unloaded", "final_approach", "holding", "diverting")
RETURNING = ("return_loaded", "return_unloaded", "final_approach")


def _state(url: str) -> dict:
    with urllib.request.urlopen(url + "api/state", timeout=5) as r:
        return json.load(r)


def _wait(what: str, fn, timeout_s: float, poll_s: float = 0.3):
    deadline = time.monotonic() + timeout_s
    while True:
        v = fn()
        if v:
            return v
        if time.monotonic() > deadline:
            raise AssertionError(f"not seen within {timeout_s} s: {what}")
        time.sleep(poll_s)


@pytest.mark.timeout(150)
def test_demo_fleet_view_in_headless_chromium(tmp_path):
    if find_chromium() is None:
        pytest.skip("no browser: the Debian 'chromium' package is not installed (.ci/run installs it; "
                    "`apt-get install -y chromium`)")
    proc = subprocess.Popen([sys.executable, "-m", "agent.cli.main", "demo", "--uavs", "3", "--sorties", "1",
                             "--speedup", "50", "--quiet", "--web", "127.0.0.1:0", "--web-hold-s", "3",
                             "--out", str(tmp_path)], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    lines: queue.Queue = queue.Queue()
    out: list[str] = []

    t0 = time.monotonic()

    def pump():
        for ln in proc.stdout:
            out.append(f"[{time.monotonic() - t0:5.1f}] {ln}")
            lines.put(ln)
    pumper = threading.Thread(target=pump, daemon=True)
    pumper.start()
    try:
        first = lines.get(timeout=60)
        m = re.search(r"fleet view on (http://127\.0\.0\.1:\d+/) \(read-only\)", first)
        assert m, first
        url = m.group(1)
        return_margins: list[float] = []

        def flying():
            st = _state(url)
            return_margins.extend(u["margin_wh"] for u in st["uavs"] if u["phase"] in RETURNING)
            return st if any(u["phase"] in FLYING and u["e_rem_wh"] is not None for u in st["uavs"]) else None
        st = _wait("a UAV in flight in /api/state", flying, 60.0)
        # --sorties 1: the mission assigns each of the 3 UAVs its first customer (a hand-back keeps the id)
        assert [u["id"] for u in st["uavs"]] == [0, 1, 2] and st["deliveries"]["total"] == 3
        for u in st["uavs"]:
            assert set(u) == set(STATE_UAV_FIELDS)
        up = [u for u in st["uavs"] if u["phase"] in FLYING]
        assert all(u["lat"] is not None and abs(u["lat"] - 41.41) < 0.05 and u["need_wh"] is not None for u in up)
        with Browser() as b:
            b.open(url)
            b.wait_for("document.getElementById('link').textContent === 'live' && "
                       "document.querySelectorAll('#uavs g.uav').length === 3", 30.0)
            assert b.eval("document.querySelectorAll('#edges line').length") == 93          # the graph
            assert b.eval("document.querySelectorAll('#points .customer').length") == 7
            assert b.eval("document.querySelectorAll('#points .depot').length") == 1
            assert b.eval("document.querySelectorAll('#points .stop').length") == 16
            assert b.eval("!!document.getElementById('truck-marker')")
            assert b.eval("[...document.querySelectorAll('#uavs .uav-label')].map(e => e.textContent)") == \
                ["UAV 0", "UAV 1", "UAV 2"]
            assert b.eval("[...document.querySelectorAll('.card .uav-name')].map(e => e.textContent)") == \
                ["UAV 0", "UAV 1", "UAV 2"]
            # live over SSE (no reload): a delivery shows on the page, with the tracks that led to it
            _wait("a delivery on the page", lambda: (_state(url)["deliveries"]["delivered"] >= 1 and int(
                b.eval("document.getElementById('delivered-count').textContent")) >= 1), 60.0)
            flying()
            shot = os.environ.get("EWR_FLEET_VIEW_SCREENSHOT")      # mid-mission: UAVs in the air, one delivered
            assert b.screenshot(shot or tmp_path / "fleet_view.png") > 20_000
            _wait("a return leg in /api/state", lambda: (flying(), return_margins)[1], 30.0, 0.2)
            _wait("the demo's final state", lambda: any("holds the final state" in ln for ln in out), 60.0)
            final = _state(url)
            time.sleep(1.2)           # one more push (2 per second at most)
            page = b.eval("({d: document.getElementById('delivered-count').textContent,"
                          " t: document.getElementById('delivery-total').textContent,"
                          " tracks: document.querySelectorAll('#tracks .track').length,"
                          " phases: [...document.querySelectorAll('.card .phase')].map(e => e.textContent),"
                          " margins: [...document.querySelectorAll('.card .margin')].map(e => e.textContent),"
                          " plots: document.querySelectorAll('.card .plot polyline.erem').length})")
            assert int(page["d"]) == final["deliveries"]["delivered"] >= 1 and page["t"] == "3"
            assert page["phases"] == [u["phase"] for u in final["uavs"]]      # the page shows the state
            # a UAV with no decision yet (idle, takeoff) has no margin: the page's fmt shows "-"
            assert page["margins"] == [("-" if u["margin_wh"] is None else f"{u['margin_wh']:.1f}") + " Wh"
                                       for u in final["uavs"]]
            flown = sum(len(u["track"]) > 1 for u in final["uavs"])     # a sortie refused at launch has none
            assert page["tracks"] == flown >= 1 and page["plots"] == 3
        # a return leg shows its real certified margin (it was published as 0.0)
        assert return_margins and all(abs(m) > 1e-9 for m in return_margins), return_margins
        assert proc.wait(60) == 0, "".join(out[-30:])
        pumper.join(10)
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(30)
        proc.stdout.close()
