"""The Telemetry capability (:class:`agent.runtime.telemetry.VehicleTelemetry`) on its own, in process.

Real pymavlink frames (packed by one MAVLink encoder as the autopilot's system and component, decoded by another,
as the link delivers them) are fed to ``on_message``; no socket, no Agent. The clock is a port: the freshness
deadlines and the heartbeat timeout run on a clock the test sets, the link-loss hold on the virtual clock of
:mod:`tests.agent.runtime.fakes`, the waits on the wall clock with short timeouts. The same rules are flown end
to end by test_agent_failsafe.py (reboots), test_agent_streams.py, test_read_params.py and test_vehicle_lock.py.
"""

from __future__ import annotations

import asyncio
import math
import struct
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from agent.adapters import mavlink_events
from agent.adapters.mavlink_link import MavlinkLink
from agent.adapters.toml_config import load_model_params
from agent.config import estimator_params
from agent.core.estimation.estimator import WindEstimator
from agent.runtime.common import LinkLost, StopRequested
from agent.runtime.ports import WALL_CLOCK, AutopilotInfo, MessageIntake, Parameters, Telemetry
from tests.agent.runtime.fakes import VirtualClock
from tests.agent.runtime.frames import (ARDUPILOT, PX4, ManualClock, SpyEstimator, frame, heartbeat, home, position,
                                        rig, system_time)

ADDR = ("127.0.0.1", 14555)


def test_the_telemetry_implements_its_ports():
    tel = rig().tel
    for port in (Telemetry, AutopilotInfo, MessageIntake, Parameters):
        assert isinstance(tel, port), port.__name__


# ------------------------------------------------------------------ the boot clock and reboots
def test_a_boot_clock_going_back_is_one_reboot_and_a_late_frame_of_its_type_is_dropped():
    est = WindEstimator(estimator_params(load_model_params(), 1))
    r = rig(estimator=est)
    tel, run = r.tel, r.run
    run.tick = asyncio.Event()
    for m in (heartbeat(), home(), position(60_000)):
        tel.on_message(frame(m))
    assert tel.view.t_s == 60.0 and tel.view.home is not None and tel.view.boot_ms == 60_000
    tel.on_message(frame(system_time(59_500)))          # back by less than REBOOT_CLOCK_JUMP_MS: jitter of another type
    tel.on_message(frame(position(59_900, rel_alt_m=5.0)))   # older than the latest position: dropped
    assert tel.view.t_s == 60.0 and tel.view.rel_alt_m == 30.0 and run.reboot_pending is None
    run.tick.clear()
    tel.on_message(frame(system_time(300)))             # the autopilot's clock restarted
    assert run.reboot_pending == "time_boot_ms went back from 60000 to 300"
    assert r.counters["reboots"] == 1 and r.rebooted == 1 and run.tick.is_set()
    assert tel.view.home is None and math.isnan(tel.view.t_s) and tel.view.boot_ms == 300
    assert tel.estimator is not est and type(tel.estimator) is WindEstimator and tel.estimator.params == est.params
    assert 33 not in tel.seen                           # every stream request forgotten with it
    assert [e["why"] for e in r.log.events("reboot_detected")] == [run.reboot_pending]
    tel.on_message(frame(position(400)))                # the new clock: its positions are taken again
    assert tel.view.t_s == 0.4
    tel.on_message(frame(heartbeat(status=mav.MAV_STATE_BOOT)))   # still the same reboot until re-synchronized
    assert r.counters["reboots"] == 1 and r.rebooted == 1


def test_a_boot_heartbeat_after_standby_is_a_reboot():
    r = rig()
    r.tel.on_message(frame(heartbeat(status=mav.MAV_STATE_BOOT)))   # booting at connection: not a reboot
    r.tel.on_message(frame(heartbeat(status=mav.MAV_STATE_STANDBY)))
    assert r.run.reboot_pending is None
    r.tel.on_message(frame(heartbeat(status=mav.MAV_STATE_BOOT)))
    assert r.run.reboot_pending == "BOOT heartbeat" and r.counters["reboots"] == 1


def test_disarmed_in_the_air_after_a_link_loss_is_a_reboot_not_after_a_short_gap():
    clock = ManualClock()
    r = rig(clock=clock, heartbeat_timeout_s=5.0)
    tel = r.tel
    tel.on_message(frame(heartbeat(armed=True)))
    tel.on_message(frame(position(10_000, rel_alt_m=30.0)))
    clock.t += 1.0
    tel.on_message(frame(heartbeat(armed=True)))
    clock.t += 1.0                                      # a disarm 1 s after the last heartbeat: the vehicle's own
    tel.on_message(frame(heartbeat(armed=False)))
    assert r.run.reboot_pending is None and not tel.view.armed
    tel.on_message(frame(heartbeat(armed=True)))
    clock.t += 6.0                                      # back after 6 s without a heartbeat, disarmed at 30 m
    tel.on_message(frame(heartbeat(armed=False)))
    assert r.run.reboot_pending == "disarmed after a link loss while flying"


# ------------------------------------------------------------------ whose frames
def test_another_components_frames_neither_move_the_clock_nor_are_the_vehicles_heartbeat_or_sticks():
    r = rig()
    tel = r.tel
    hb, rc = [], []
    tel.subscribe("HEARTBEAT", lambda m: hb.append((m.get_srcComponent(), tel.view.armed)))
    tel.subscribe("RC_CHANNELS", lambda m: rc.append(m.get_srcComponent()))
    tel.on_message(frame(heartbeat(armed=False, mode=4)))
    tel.on_message(frame(position(60_000)))
    tel.on_message(frame(heartbeat(armed=True, mode=5), compid=mav.MAV_COMP_ID_CAMERA))   # a camera on the system
    tel.on_message(frame(system_time(200), compid=mav.MAV_COMP_ID_CAMERA))               # its own boot clock
    sticks = mav.MAVLink_rc_channels_message(61_000, 8, *([1500] * 18), 255)
    tel.on_message(frame(sticks, compid=mav.MAV_COMP_ID_CAMERA))
    tel.on_message(frame(sticks))
    assert not tel.view.armed and tel.view.custom_mode == 4 and r.run.reboot_pending is None
    assert hb == [(1, False)] and rc == [1]             # the subscriber sees the view already updated
    assert tel.view.boot_ms == 61_000                   # the vehicle's RC_CHANNELS is clocked, the camera's not


def test_frames_from_another_system_never_reach_the_telemetry():
    """The link (a real MavlinkLink, fed in process) rejects another system's frames; the EVENT check in the
    telemetry (PX4 sends EVENTs on every link) holds even when one gets through."""
    r = rig()
    link = MavlinkLink(r.tel.on_message, source_system=1, target_system=1, target_component=1, lock_address=ADDR)
    for sysid in (2, 1):
        for m in (heartbeat(armed=sysid == 2), position(60_000 + sysid)):
            link.datagram_received(bytes(m.pack(mav.MAVLink(None, srcSystem=sysid, srcComponent=1))), ADDR)
    assert r.tel.view.t_s == 60.001 and not r.tel.view.armed and sum(link.stats.rejected.values()) == 2
    ev = mavlink_events.MAVLink_event_message(0, 0, mavlink_events.EV_ARM_DENIED, 1000, 1, 0x66, [])
    r.tel.on_message(frame(ev, sysid=2))
    assert r.tel.autopilot_says == [] and not r.log.events("autopilot_event")
    r.tel.on_message(frame(ev))
    assert [x for _, x in r.tel.autopilot_says] == ["Arming denied: Resolve system health failures first"]
    assert r.tel.reasons_since(60.001) == ["Arming denied: Resolve system health failures first"]


# ------------------------------------------------------------------ freshness
def test_a_stream_is_fresh_within_its_requested_rates_deadline():
    clock = ManualClock()
    r = rig(clock=clock)
    tel, w = r.tel, r.tel.watch
    w.requested(33, 10.0, True, clock.t)
    assert not tel.stream_fresh(33)                     # requested, never arrived
    t0 = clock.t
    tel.on_message(frame(position(1_000)))
    assert tel.stream_fresh(33) and tel.seen_since(33, t0) and not tel.seen_since(33, t0 + 0.1)
    clock.t += w.deadline_s(33) - 0.01
    assert tel.stream_fresh(33)
    clock.t += 0.02
    assert not tel.stream_fresh(33)
    tel.on_message(frame(position(2_000)))
    assert tel.stream_fresh(33)
    tel.on_message(frame(mav.MAVLink_vfr_hud_message(10.0, 10.0, 0, 50, 30.0, 0.0)))   # unrequested: a longer grace
    clock.t += 5.0 * r.tel.watch.p.min_deadline_s - 0.01
    assert tel.stream_fresh(74) and not tel.stream_fresh(33)


# ------------------------------------------------------------------ parameters
def _answer_params(r, values: dict[str, tuple[float, int]], delay_s: float = 0.05):
    """Answer each PARAM_REQUEST_READ for a name in ``values`` with its PARAM_VALUE after ``delay_s`` (wall)."""
    loop = asyncio.get_running_loop()
    send = r.tel.send

    def answering(msg):
        name = msg.param_id.decode() if isinstance(msg.param_id, bytes) else msg.param_id
        if msg.get_type() == "PARAM_REQUEST_READ" and name in values:
            v, typ = values[name]
            pv = mav.MAVLink_param_value_message(name.encode(), v, typ, 100, 7)
            loop.call_later(delay_s, r.tel.on_message, frame(pv))
        return send(msg)
    r.tel.send = answering


def test_a_parameter_read_waits_for_its_param_value_and_an_unknown_one_is_none():
    async def go(r):
        r.tel.on_message(frame(heartbeat()))
        _answer_params(r, {"BATT_CAPACITY": (5000.0, mav.MAV_PARAM_TYPE_REAL32)})
        t0 = time.monotonic()
        got = await r.tel.read_params(["BATT_CAPACITY", "NO_SUCH_PARAM"], 0.8)
        return got, time.monotonic() - t0
    r = rig(clock=WALL_CLOCK, command_retries=3)
    got, wall_s = asyncio.run(go(r))
    assert got == {"BATT_CAPACITY": 5000.0, "NO_SUCH_PARAM": None} and 0.6 < wall_s < 2.0
    asked = [m.param_id for m in r.sent]
    assert asked.count("BATT_CAPACITY") == 1 and asked.count("NO_SUCH_PARAM") == 4   # every round until answered
    assert r.log.events("params_read")[-1]["values"] == got


def test_px4s_integer_parameters_are_bytewise_ardupilots_c_cast():
    bits_of_3 = struct.unpack("<f", struct.pack("<i", 3))[0]
    for autopilot, sent, want in ((PX4, bits_of_3, 3.0), (ARDUPILOT, 3.0, 3.0), (PX4, 2.5, 2.5)):
        async def go(r):
            r.tel.on_message(frame(heartbeat(autopilot=autopilot)))
            typ = mav.MAV_PARAM_TYPE_INT32 if sent != 2.5 else mav.MAV_PARAM_TYPE_REAL32
            _answer_params(r, {"BAT1_N_CELLS": (sent, typ)})
            return await r.tel.read_params(["BAT1_N_CELLS"], 1.0)
        assert asyncio.run(go(rig(clock=WALL_CLOCK))) == {"BAT1_N_CELLS": want}, autopilot


def test_a_parameter_read_with_the_vehicle_lost_sends_nothing():
    r = rig(clock=WALL_CLOCK)
    assert asyncio.run(r.tel.read_params(["BATT_CAPACITY"], 0.2)) == {"BATT_CAPACITY": None} and r.sent == []


# ------------------------------------------------------------------ waits
def test_a_position_wakes_a_wait_at_once_and_a_wait_ends_in_its_check_or_its_timeout():
    async def woken(r):
        asyncio.get_running_loop().call_later(0.05, r.tel.on_message, frame(position(5_000)))
        t0 = time.monotonic()
        await r.tel.wait_for(lambda: r.tel.view.t_s == 5.0, 5.0, "a position", poll_s=2.0)
        return time.monotonic() - t0
    assert asyncio.run(woken(rig(clock=WALL_CLOCK))) < 1.0          # not the 2 s poll: the position woke it

    r = rig(clock=WALL_CLOCK)
    with pytest.raises(TimeoutError, match="waiting for a position"):
        asyncio.run(r.tel.wait_for(lambda: False, 0.1, "a position"))
    r.raise_ = StopRequested("SIGTERM")
    with pytest.raises(StopRequested):
        asyncio.run(r.tel.wait_for(lambda: True, 1.0, "anything"))


def test_the_hold_while_lost_ends_when_the_vehicle_is_back_or_gives_it_up_unless_the_failsafe_runs():
    clock = VirtualClock()
    r = rig(clock=clock, heartbeat_timeout_s=2.0, lost_handover_s=10.0)
    r.tel.on_message(frame(heartbeat()))
    clock.t += 3.0                                      # lost
    with pytest.raises(LinkLost):
        asyncio.run(r.tel.hold_while_lost())
    assert r.counters["holds"] == 1 and clock.t - 1003.0 > 10.0 and r.log.events("link_lost")

    r.failsafe = True                                   # the failsafe waits for the vehicle without limit ...
    back_at = clock.t + 30.0
    clock.on_advance.append(lambda now: r.tel.on_message(frame(heartbeat())) if now >= back_at else None)
    asyncio.run(r.tel.hold_while_lost())                # ... until it is back
    assert r.tel.link_alive() and clock.t >= back_at and r.log.events("link_restored")


# ------------------------------------------------------------------ what it keeps and what it hands on
def test_an_autopilot_wind_that_implies_an_impossible_airspeed_is_never_fused():
    est = SpyEstimator()
    r = rig(estimator=est)
    r.tel.on_message(frame(position(10_000, vn_m_s=10.0)))            # flying north at 10 m/s, V_A = 10 m/s
    r.tel.on_message(frame(mav.MAVLink_wind_message(0.0, 4.0, 0.0)))   # 4 m/s from the north: airspeed 14 m/s
    r.tel.on_message(frame(mav.MAVLink_wind_message(0.0, 18.0, 0.0)))  # 18 m/s from the north: 28 m/s > 1.5 V_A
    r.tel.on_message(frame(mav.MAVLink_wind_message(180.0, 18.0, 0.0)))  # 18 m/s from the south: a tailwind, 8 m/s
    assert [c[1][1:] for c in est.calls if c[0] == "wind"] == [(0.0, 4.0), (180.0, 18.0)]
    assert r.counters["wind_rejected"] == 1
    (rej,) = r.log.events("wind_rejected")
    assert rej["implied_airspeed_m_s"] == pytest.approx(28.0) and rej["bound_m_s"] == 15.0


def test_the_frames_it_does_not_keep_go_to_their_subscribers_after_its_own_part():
    r = rig()
    acks, homes = [], []
    r.tel.subscribe("COMMAND_ACK", lambda m: acks.append((m.command, m.result)))
    r.tel.subscribe("HOME_POSITION", lambda m: homes.append(r.tel.view.home))
    r.tel.on_message(frame(mav.MAVLink_command_ack_message(mav.MAV_CMD_NAV_TAKEOFF, mav.MAV_RESULT_ACCEPTED)))
    r.tel.on_message(frame(home()))
    assert acks == [(mav.MAV_CMD_NAV_TAKEOFF, mav.MAV_RESULT_ACCEPTED)] and homes == [(47.0, 8.0)]
    r.tel.on_message(frame(mav.MAVLink_statustext_message(mav.MAV_SEVERITY_WARNING, b"PreArm: Need 3D Fix")))
    assert r.tel.reasons_since(-1.0) == ["PreArm: Need 3D Fix"]
    assert r.log.events("autopilot_text")[-1]["severity"] == mav.MAV_SEVERITY_WARNING
