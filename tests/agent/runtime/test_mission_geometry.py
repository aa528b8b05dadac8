"""The mission frame (:class:`agent.runtime.frame.MissionGeometry`) over the real telemetry fed real frames, in
process: the origin latched once, a declared or carried-over origin first, positions and nodes in it, and no frame
without a home (after a reboot). End to end across restarts: test_agent_frame_restart.py."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from agent.runtime.common import StopRequested, VehicleRebooted
from agent.runtime.frame import MissionGeometry
from agent.runtime.ports import MissionFrame
from tests.agent.runtime.fakes import ListLog
from tests.agent.runtime.frames import frame, rig

NE_M = [(0.0, 0.0), (400.0, -300.0), (-1200.0, 900.0)]


def home_at(lat: float, lon: float, alt_m: float = 430.0):
    return mav.MAVLink_home_position_message(int(lat * 1e7), int(lon * 1e7), int(alt_m * 1000), 0, 0, 0,
                                             [1, 0, 0, 0], 0, 0, 0)


def geometry(known=None, check=lambda: None):
    r = rig()
    log = ListLog()
    geo = MissionGeometry(r.tel, NE_M, log, check=check, known=known)
    r.tel.subscribe("HOME_POSITION", lambda m: geo.latch("HOME_POSITION"))
    return geo, r.tel, log


def test_the_first_home_is_latched_once_and_a_later_home_never_rebases_the_frame():
    geo, tel, log = geometry()
    assert isinstance(geo, MissionFrame)
    tel.on_message(frame(home_at(0.0, 0.0)))                     # (0, 0): no home yet
    assert geo.origin is None
    tel.on_message(frame(home_at(47.0, 8.0)))
    tel.on_message(frame(home_at(47.01, 8.01, 431.0)))           # PX4 moves home to every landing point
    assert geo.origin == (47.0, 8.0) and geo.origin_from == "HOME_POSITION"
    assert [(e["lat"], e["lon"]) for e in log.events("mission_origin")] == [(47.0, 8.0)]
    assert geo.alt_ref_msl_m() == 431.0                           # home is the altitude reference only


def test_a_declared_origin_wins_over_the_first_home():
    geo, tel, _ = geometry(known=(46.9, 7.9, "config"))
    tel.on_message(frame(home_at(47.0, 8.0)))
    assert geo.origin == (46.9, 7.9) and geo.origin_from == "config"


def test_positions_and_nodes_in_the_frame():
    geo, tel, _ = geometry()
    tel.on_message(frame(home_at(47.0, 8.0)))
    for n, e in NE_M:
        lat, lon = geo.latlon_of(n, e)
        assert geo.ne_of(lat, lon) == pytest.approx((n, e), abs=1e-6)
    lat, lon = geo.latlon_of(390.0, -290.0)
    node, dist = geo.nearest_node(lat, lon)
    assert node == 1 and dist == pytest.approx(math.hypot(10.0, 10.0), abs=1e-6)
    assert geo.nearest_node(math.nan, lon) == (None, math.inf) and geo.node_ne_m(2) == (-1200.0, 900.0)
    n1, _ = geo.ne_of(47.0 + 1e-3, 8.0)                          # WGS-84 meridian radius at 47 deg, not a sphere's
    assert n1 == pytest.approx(111.18, abs=0.05)


def test_without_a_home_there_is_no_frame_and_the_check_comes_first():
    calls = []
    geo, tel, _ = geometry(check=lambda: calls.append(1))
    with pytest.raises(VehicleRebooted, match="no HOME_POSITION"):
        geo.ne_of(47.0, 8.0)
    assert calls == [1]

    def stop():
        raise StopRequested("SIGTERM")
    geo, *_ = geometry(check=stop)
    with pytest.raises(StopRequested):                           # a stop request is not hidden behind a reboot
        geo.latlon_of(0.0, 0.0)
