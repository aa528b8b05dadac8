"""The agent's capabilities (failsafe, pilot, watchdog) unit-tested against the in-process fake autopilot.

Each capability is built from its ports only (agent/runtime/ports.py) over :mod:`tests.agent.runtime.fakes`:
commands answered from a script, a vehicle in memory, virtual time (a 300 s failsafe wait runs in
milliseconds). Also the take-over's first rules (never launch or refuse an airborne vehicle; follow the
autopilot's own RTL / LAND), the launch's retries, the sortie's effects (a leg's arrival, the burn
watch's divert, a divert that certifies nothing) and the flow under a pilot (nothing sent; the pilot's
landing; the pilot's timeout). The same rules are flown end to end over real sockets by test_agent_failsafe.py,
test_agent_touchdown.py, test_agent_disarm.py, test_agent_pilot.py and test_agent_watchdog.py.
"""

from __future__ import annotations

import asyncio
import dataclasses
import types

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from agent.config import AgentConfig
from agent.runtime.common import GUIDED, LAND_MODE, RTL_MODE, CommandError, FlightAnomaly, PilotTakeover
from agent.runtime.failsafe import FORCE_DISARM_MAGIC, Failsafe
from agent.runtime.launch import Launch
from agent.runtime.pilot import PilotControl
from agent.runtime.takeover import Takeover
from agent.runtime.watchdog import StreamWatchdog
from tests.agent.runtime.fakes import DENIED, FakeAutopilot, FakeLink, FakeMission, FakeServices, ListLog, VirtualClock

ARM = mav.MAV_CMD_COMPONENT_ARM_DISARM
FLYING = {mav.MAV_CMD_NAV_RETURN_TO_LAUNCH, mav.MAV_CMD_NAV_LAND, mav.MAV_CMD_DO_SET_MODE, mav.MAV_CMD_NAV_TAKEOFF,
          mav.MAV_CMD_DO_REPOSITION, mav.MAV_CMD_DO_SET_HOME}
LOITER = 5                       # ArduCopter LOITER: a pilot's mode (none of the agent's commands leads there)


def _run(coro, wall_s: float = 10.0):
    return asyncio.run(asyncio.wait_for(coro, wall_s))


def _rig(cfg: AgentConfig | None = None, **vehicle):
    """A Failsafe and a PilotControl over one fake vehicle, on one virtual clock."""
    cfg = cfg or AgentConfig(flight_log="/dev/null")
    clock = VirtualClock()
    ap = FakeAutopilot(clock, **vehicle)
    log, mission = ListLog(), FakeMission()
    box: dict = {}
    pilot = PilotControl(cfg.pilot, lambda: ap.autopilot, ap, log, failsafe_active=lambda: box["fs"].active,
                         clock=clock)
    fs = box["fs"] = Failsafe(cfg, ap, ap, log, pilot.modes, mission, mission,
                              {"failsafes": 0, "disarm_refused": 0}, clock=clock)
    return fs, pilot, ap, log, mission, clock


# ------------------------------------------------------------------ failsafe
def test_on_the_ground_and_armed_the_failsafe_only_disarms_never_rtl():
    fs, _, ap, log, _, _ = _rig(armed=True, rel_alt_m=0.0, landed_state=mav.MAV_LANDED_STATE_ON_GROUND)
    assert _run(fs.run("test: on the ground")) == "on_ground"
    assert [c[0] for c in ap.sent] == [ARM] and ap.sent[0][1][0] == 0      # one disarm, nothing that flies
    assert not ap.view.armed and fs.left_unsafe is None and not fs.active
    assert log.events("failsafe_on_ground") and not log.events("failsafe_commanded")


def test_on_the_ground_the_autopilots_auto_disarm_is_waited_for_first():
    fs, _, ap, _, _, _ = _rig(armed=True, rel_alt_m=0.0, landed_state=mav.MAV_LANDED_STATE_ON_GROUND,
                              auto_disarm_after_s=4.0)
    assert _run(fs.run("test: on the ground")) == "on_ground"
    assert ap.sent == [] and not ap.view.armed


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_in_the_air_the_failsafe_sets_the_return_point_commands_rtl_and_disarms_on_evidence(autopilot):
    fs, _, ap, log, mission, clock = _rig(armed=True, rel_alt_m=30.0, auto_disarm_after_s=1.0, autopilot=autopilot)
    assert _run(fs.run("test: in the air", label="test")) == "on_ground"
    assert ap.names()[:2] == ["set_home (test)", "rtl (test)"]
    assert not set(c[0] for c in ap.sent) & {mav.MAV_CMD_NAV_TAKEOFF, mav.MAV_CMD_DO_REPOSITION}
    assert ap.view.rel_alt_m == 0.0 and not ap.view.armed
    assert mission.failed == ["test: in the air"] and mission.landings == ["failsafe rtl"]
    assert log.events("failsafe_end")[-1]["outcome"] == "on_ground" and fs.left_unsafe is None
    assert not log.events("failsafe_cancelled")        # its own RTL, in the autopilot's numbering, is no cancel


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_a_refused_rtl_falls_back_to_the_mode_change_then_land(autopilot):
    fs, _, ap, log, _, _ = _rig(armed=True, rel_alt_m=20.0, auto_disarm_after_s=1.0, autopilot=autopilot)
    ap.answers = {mav.MAV_CMD_NAV_RETURN_TO_LAUNCH: ["denied"], mav.MAV_CMD_DO_SET_MODE: ["denied"]}
    assert _run(fs.run("test: refused", label="test")) == "on_ground"
    assert ap.names()[:4] == ["set_home (test)", "rtl (test)", "set_mode(rtl)", "land (test)"]
    assert [r["result"] for r in log.events("failsafe_command_failed")] == [DENIED, DENIED]
    assert log.events("failsafe_commanded")[0]["call"] == "land (test)"


def test_a_refused_set_home_still_flies_the_rtl_to_the_autopilots_own_home():
    fs, _, ap, log, _, _ = _rig(armed=True, rel_alt_m=20.0, auto_disarm_after_s=1.0)
    ap.answers = {mav.MAV_CMD_DO_SET_HOME: ["denied"]}
    assert _run(fs.run("test: no set_home", label="test")) == "on_ground"
    assert ap.names()[:2] == ["set_home (test)", "rtl (test)"]
    dest = log.events("rtl_destination")[0]
    assert dest["set_home"] is False and "MAV_RESULT" in dest["why"] and dest["node"] == 0


def test_a_refused_disarm_is_retried_then_forced_when_landed_state_and_position_both_say_landed():
    cfg = AgentConfig(flight_log="/dev/null")
    fs, _, ap, log, _, _ = _rig(cfg, armed=True, rel_alt_m=0.0, landed_state=mav.MAV_LANDED_STATE_ON_GROUND)
    n = cfg.link.disarm_retries + 1
    ap.answers = {ARM: ["denied"] * n}
    assert _run(fs.disarm_on_ground()) is True
    disarms = ap.commands(ARM)
    assert [c[1][1] for c in disarms] == [0] * n + [FORCE_DISARM_MAGIC]   # retried n times, then forced once
    assert fs.counters["disarm_refused"] == n and log.events("disarm_forced") and fs.left_unsafe is None


def test_a_refused_disarm_is_never_forced_when_only_the_position_says_landed():
    cfg = AgentConfig(flight_log="/dev/null")
    # ArduCopter's land detector stuck at LANDING on the ground: the position alone says landed
    fs, _, ap, log, _, _ = _rig(cfg, armed=True, rel_alt_m=0.0, landed_state=mav.MAV_LANDED_STATE_LANDING,
                                reports_landed=False)
    ap.answers = {ARM: ["denied"] * (cfg.link.disarm_retries + 1)}
    assert _run(fs.disarm_on_ground()) is False
    assert all(c[1][1] != FORCE_DISARM_MAGIC for c in ap.commands(ARM))
    assert log.events("disarm_not_forced") and ap.view.armed
    assert fs.left_unsafe == "armed on the ground: disarm refused"


def _switch_mode_after_rtl(ap, clock, mode: int, after_s: float = 1.0) -> None:
    """Another party changes the mode once, ``after_s`` after the failsafe's RTL."""
    done = []

    def step(now):
        rtl = [k for k, c in enumerate(ap.sent) if c[0] == mav.MAV_CMD_NAV_RETURN_TO_LAUNCH]
        if rtl and not done:
            done.append(now)
        if done and len(done) == 1 and now >= done[0] + after_s:
            done.append(now)
            ap.view.custom_mode = mode
    clock.on_advance.append(step)


def test_the_failsafe_never_fights_a_pilots_mode_and_ends_pilot_after_pilot_timeout():
    cfg = AgentConfig(flight_log="/dev/null")
    cfg = dataclasses.replace(cfg, pilot=dataclasses.replace(cfg.pilot, pilot_timeout_s=30.0))
    fs, _, ap, log, _, clock = _rig(cfg, armed=True, rel_alt_m=30.0, sink_m_s=1.0)
    _switch_mode_after_rtl(ap, clock, LOITER)
    assert _run(fs.run("test: pilot", label="test")) == "pilot"
    assert len(ap.commands(mav.MAV_CMD_NAV_RETURN_TO_LAUNCH)) == 1           # RTL once, never re-asserted
    assert [r["action"] for r in log.events("failsafe_cancelled")] == ["pilot"]
    assert fs.left_unsafe == "failsafe ended 'pilot'"


def test_the_failsafe_re_asserts_an_rtl_another_client_cancelled():
    fs, _, ap, log, _, clock = _rig(armed=True, rel_alt_m=30.0, sink_m_s=1.0, auto_disarm_after_s=1.0)
    _switch_mode_after_rtl(ap, clock, GUIDED)                   # not a pilot's mode: a client cancelled the RTL
    assert _run(fs.run("test: cancelled", label="test")) == "on_ground"
    assert len(ap.commands(mav.MAV_CMD_NAV_RETURN_TO_LAUNCH)) == 2
    assert [r["action"] for r in log.events("failsafe_cancelled")] == ["reassert"]


def test_a_second_stop_request_hands_the_vehicle_over_after_the_rtl_and_a_lost_link_ends_lost():
    from agent.runtime.common import HandedOver

    cfg = AgentConfig(flight_log="/dev/null")
    cfg = dataclasses.replace(cfg, flight=dataclasses.replace(cfg.flight, rtl_timeout_s=60.0))
    fs, _, ap, _, _, clock = _rig(cfg, armed=True, rel_alt_m=30.0, sink_m_s=0.1)
    clock.on_advance.append(lambda now: setattr(ap, "raise_in_check", HandedOver("second stop request"))
                            if ap.commands(mav.MAV_CMD_NAV_RETURN_TO_LAUNCH) else None)
    assert _run(fs.run("test: stop", label="test")) == "handed_over"
    assert ap.names()[-1] == "rtl (test)"                      # never left without a command that brings it down
    assert fs.left_unsafe == "failsafe ended 'handed_over'" and not fs.active

    fs, _, ap, _, _, clock = _rig(cfg, armed=True, rel_alt_m=30.0, sink_m_s=0.1)
    clock.on_advance.append(lambda now: setattr(ap, "alive", False)
                            if ap.commands(mav.MAV_CMD_NAV_RETURN_TO_LAUNCH) else None)
    assert _run(fs.run("test: lost", label="test")) == "lost"
    assert len(ap.commands(mav.MAV_CMD_NAV_RETURN_TO_LAUNCH)) == 1 and fs.left_unsafe == "failsafe ended 'lost'"


def test_a_vehicle_never_heard_gets_no_command():
    fs, _, ap, _, _, _ = _rig(armed=False)
    ap.view.last_heartbeat_wall = float("-inf")
    assert _run(fs.run("test: nothing there")) == "no_vehicle" and ap.sent == []


# ------------------------------------------------------------------ pilot
def test_the_pilot_control_never_fights_a_mode_it_did_not_command():
    _, pilot, ap, log, _, clock = _rig(armed=True, rel_alt_m=30.0, mode="guided")
    pilot.gate(mav.MAV_CMD_DO_REPOSITION, (0,) * 7, "reposition")        # the agent flies GUIDED
    pilot.on_heartbeat(GUIDED, True)
    pilot.gate(mav.MAV_CMD_NAV_RETURN_TO_LAUNCH, (0,) * 7, "rtl")        # its own RTL: the old mode may still show
    pilot.on_heartbeat(GUIDED, True)
    pilot.on_heartbeat(RTL_MODE, True)
    assert not pilot.modes.active and not log.events("pilot_takeover")
    _run(clock.sleep(cfg_grace_s(pilot) + 0.1))
    pilot.on_heartbeat(LOITER, True)                                      # a mode no agent command leads to
    assert pilot.modes.active and log.events("pilot_takeover")
    with pytest.raises(PilotTakeover):
        pilot.check()                                                     # out of every mission wait
    for cmd in (mav.MAV_CMD_DO_REPOSITION, mav.MAV_CMD_NAV_RETURN_TO_LAUNCH, mav.MAV_CMD_NAV_LAND,
                mav.MAV_CMD_DO_SET_MODE, mav.MAV_CMD_COMPONENT_ARM_DISARM):
        with pytest.raises(CommandError, match="a pilot has control"):
            pilot.gate(cmd, (0, 4, 0, 0, 0, 0, 0), str(cmd))
    pilot.gate(mav.MAV_CMD_SET_MESSAGE_INTERVAL, (33, 1e5, 0, 0, 0, 0, 0), "stream")   # passive: still sent
    pilot.phase = True
    pilot.check()                                                         # the pilot phase waits on it
    assert pilot.status().startswith(f"PILOT (mode {LOITER}")
    pilot.on_heartbeat(GUIDED, True)                                      # the hand-back mode
    assert not pilot.modes.active and log.events("pilot_handback")
    pilot.gate(mav.MAV_CMD_DO_REPOSITION, (0,) * 7, "reposition")


def cfg_grace_s(pilot) -> float:
    return float(pilot.p.takeover_grace_s)


def test_an_rc_override_is_a_takeover_and_its_release_in_guided_hands_back():
    _, pilot, ap, log, _, clock = _rig(armed=True, rel_alt_m=30.0, mode="guided")

    class Rc:
        chancount = 8

        def __init__(self, roll):
            for i in range(1, 9):
                setattr(self, f"chan{i}_raw", 1500)
            self.chan1_raw = roll
    pilot.on_rc_channels(Rc(1500))                                        # the rest position while armed
    for _ in range(12):
        _run(clock.sleep(0.1))
        pilot.on_rc_channels(Rc(1800))                                    # a stick held away from its rest
    assert pilot.modes.active and pilot.modes.by_rc and log.events("pilot_takeover")[0]["via"] == "rc_override"
    with pytest.raises(CommandError):
        pilot.gate(mav.MAV_CMD_DO_REPOSITION, (0,) * 7, "reposition")
    for _ in range(12):
        _run(clock.sleep(0.1))
        pilot.on_rc_channels(Rc(1500))
    assert not pilot.modes.active and log.events("pilot_handback")


# ------------------------------------------------------------------ watchdog
def test_a_stopped_needed_stream_is_re_asserted_rate_limited_then_the_vehicle_is_unobserved_then_restored():
    cfg = AgentConfig(flight_log="/dev/null")
    sp = cfg.streams
    clock = VirtualClock()
    ap = FakeAutopilot(clock)
    log = ListLog()
    counters: dict = {}
    wd = StreamWatchdog(sp, ap, ap, log, counters, paused=lambda: False, clock=clock)
    t0 = clock.t
    wd.watch.requested(33, 10, True, t0)
    streaming = {"on": False}
    clock.on_advance.append(lambda now: wd.seen(33, now) if streaming["on"] else None)
    wd.seen(33, t0)

    async def drive():
        task = asyncio.create_task(wd.run())
        try:
            while clock.t < t0 + sp.unobserved_s + 3.0:
                await asyncio.sleep(0)
            assert wd.unobserved is not None
            streaming["on"] = True
            t1 = clock.t
            while clock.t < t1 + 2.0:
                await asyncio.sleep(0)
        finally:
            task.cancel()
    _run(drive())
    sent = ap.commands(mav.MAV_CMD_SET_MESSAGE_INTERVAL)
    assert sent and all(c[1][:2] == (33, 1e5) and c[2].endswith("(watchdog)") for c in sent)
    # at most one re-assertion per reassert_period_s while it was stale
    stale_s = sp.unobserved_s + 3.0 - sp.stale_periods / 10
    assert len(sent) <= stale_s / sp.reassert_period_s + 1
    assert [r["event"] for r in log.records if r["event"] in ("stream_stale", "vehicle_unobserved", "stream_restored",
                                                                "vehicle_observed")] == \
        ["stream_stale", "vehicle_unobserved", "stream_restored", "vehicle_observed"]
    assert wd.unobserved is None and wd.streams[33] == "ok"


# ------------------------------------------------------------------ take-over
class _Flight:
    """ReturnFlight, as far as the take-over's checks before its plan go (no graph, no estimator)."""

    def __init__(self):
        self.params = types.SimpleNamespace(uav=types.SimpleNamespace(payload_kg=0.5))
        self.uav_id, self.graph, self.estimator = 0, None, None
        self.sorties: list = []

    def depot_node(self) -> int:
        return 0

    def set_sortie(self, s):
        self.sorties.append(s)
        return s

    def ne_of(self, lat, lon):
        return (0.0, 0.0)


def _takeover(**vehicle):
    fs, pilot, ap, log, _, _ = _rig(**vehicle)
    fl = _Flight()
    return Takeover(fs.cfg, ap, ap, log, pilot.modes, fs, fl), ap, fl, log


@pytest.mark.parametrize("vehicle, airborne", [
    ({"armed": True, "rel_alt_m": 30.0}, True),
    ({"armed": True, "rel_alt_m": 0.0, "landed_state": mav.MAV_LANDED_STATE_ON_GROUND}, False),
    ({"armed": False, "rel_alt_m": 30.0}, False)])
def test_the_take_over_starts_only_for_a_vehicle_armed_in_the_air(vehicle, airborne):
    to, ap, _, _ = _takeover(**vehicle)
    assert _run(to.airborne_at_start()) is airborne
    assert ap.sent == []                                                 # looking sends nothing


@pytest.mark.parametrize("mode, battery, land", [(RTL_MODE, 50.0, False), (LAND_MODE, 50.0, True),
                                                 (GUIDED, 0.0, True)])
def test_the_take_over_follows_the_autopilots_own_return_and_lands_an_empty_battery(mode, battery, land):
    to, ap, fl, log = _takeover(armed=True, rel_alt_m=30.0, mode=mode)
    ap.view.battery_pct = battery
    with pytest.raises(FlightAnomaly) as exc:
        _run(to.fly_home())
    assert exc.value.land is land and ap.sent == []                      # nothing commanded: the failsafe's
    assert fl.sorties[-1].phase == "return_loaded" and log.events("airborne_at_start")


# ------------------------------------------------------------------ the ports
def test_the_agent_and_the_fakes_implement_every_port():
    from agent.adapters.toml_config import load_model_params
    from agent.runtime.agent import Agent
    from agent.runtime.ports import (AutopilotInfo, Clock, Commands, FlightLogPort, Ground, LaunchHooks, MissionFrame,
                                     Modes, ReturnFlight, SortieHooks, SortieServices, Telemetry)

    a = Agent(AgentConfig(flight_log="/dev/null"), load_model_params(), "udpin:127.0.0.1:0")
    try:
        for port in (Telemetry, Commands, MissionFrame, SortieHooks, ReturnFlight, AutopilotInfo, LaunchHooks,
                     SortieServices):
            assert isinstance(a, port), port.__name__
        assert isinstance(a.failsafe_ctl, Ground) and isinstance(a.pilot_ctl.modes, Modes)
        assert isinstance(a.log, FlightLogPort) and isinstance(a.failsafe_ctl.clock, Clock)
    finally:
        a.log.close()
    clock = VirtualClock()
    ap, mission = FakeAutopilot(clock), FakeMission()
    assert isinstance(ap, Telemetry) and isinstance(ap, Commands) and isinstance(clock, Clock)
    assert isinstance(mission, MissionFrame) and isinstance(mission, SortieHooks) and isinstance(mission, LaunchHooks)
    assert isinstance(ap, AutopilotInfo) and isinstance(ListLog(), FlightLogPort)
    assert isinstance(FakeServices(), SortieServices)


# ------------------------------------------------------------------ launch
TAKEOFF = mav.MAV_CMD_NAV_TAKEOFF
ON_THE_GROUND = {"armed": False, "rel_alt_m": 0.0, "landed_state": mav.MAV_LANDED_STATE_ON_GROUND}


def _launch(**vehicle):
    fs, _, ap, log, mission, clock = _rig(**vehicle)
    return Launch(fs.cfg, ap, ap, log, fs, mission, ap, mission, clock=clock), ap, log, mission


@pytest.mark.parametrize("autopilot, param7", [("ardupilot", 30.0), ("px4", 430.0)])
def test_a_refused_arm_waits_for_the_pre_arm_checks_then_the_takeoff_is_flown_in_the_autopilots_frame(autopilot,
                                                                                                       param7):
    lc, ap, log, mission = _launch(autopilot=autopilot, **ON_THE_GROUND)
    ap.answers = {ARM: ["denied", "denied"]}
    ap.said = [(-1.0, "PreArm: Need Position Estimate")]
    _run(lc.launch(30.0))
    assert ap.view.armed and ap.view.rel_alt_m >= 27.0
    assert ap.names() == ["set_mode(guided)", "arm"] * 3 + ["takeoff"]      # a refused arm is no takeoff attempt
    assert [r["autopilot"] for r in log.events("arm_refused")] == [["PreArm: Need Position Estimate"]] * 2
    assert ap.commands(TAKEOFF)[0][1][6] == param7                            # PX4: AMSL (home 400 m + 30 m)
    assert not log.events("takeoff_retry") and mission.launches == 1 and mission.cruise_speed_set == 1


def test_a_takeoff_acknowledged_but_never_flown_is_retried_and_never_left_armed():
    lc, ap, log, mission = _launch(autopilot="px4", flies_takeoffs=0, **ON_THE_GROUND)
    n = lc.cfg.flight.takeoff_retries + 1
    with pytest.raises(FlightAnomaly, match=f"not flown within .* s, after {n} takeoffs"):
        _run(lc.launch(30.0))
    assert len(ap.commands(TAKEOFF)) == n and len(log.events("takeoff_retry")) == n - 1
    assert len(log.events("takeoff_not_started")) == n and mission.launches == 1
    assert "disarm (takeoff not flown)" in ap.names() and not ap.view.armed   # PX4 would sit in AUTO/TAKEOFF


def test_a_takeoff_refused_every_time_fails_with_the_autopilots_reasons():
    lc, ap, log, mission = _launch(**ON_THE_GROUND)
    n = lc.cfg.flight.takeoff_retries + 1
    ap.answers = {TAKEOFF: ["denied"] * n}                                 # MAV_RESULT_DENIED = 2
    ap.said = [(-1.0, "Takeoff refused: throttle not zero")]
    with pytest.raises(CommandError, match=r"takeoff: MAV_RESULT 2 \(autopilot: Takeoff refused: throttle not zero\)"):
        _run(lc.launch(30.0))
    assert len(ap.commands(TAKEOFF)) == n and len(log.events("takeoff_retry")) == n - 1 and mission.launches == 0


# ------------------------------------------------------------------ the sortie's effects
def _sortie_rig(parts: dict | None = None, **vehicle):
    """A SortieEffects over the fake vehicle (its Telemetry, Commands), the fake mission frame, the Failsafe
    (Ground) and FakeServices, on a generated mission's graph; a loaded sortie just launched from the depot."""
    from agent.adapters.toml_config import load_model_params
    from agent.core.mission import start_sortie
    from agent.core.planners import EWRPlanner
    from agent.core.scenario import generate_scenario
    from agent.core.step import graph_and_windows
    from agent.runtime.sortie_host import SortieEffects

    cfg = AgentConfig(flight_log="/dev/null")
    fs, pilot, ap, log, mission, clock = _rig(cfg, **vehicle)
    sc = generate_scenario(10, 2, seed=0)
    g, win = graph_and_windows(sc)
    svc = FakeServices()
    params = load_model_params()
    fx = SortieEffects(cfg, params, ap, ap, log, mission, fs, svc, graph=g, windows=win, scenario=sc, uav_id=0,
                       planner=EWRPlanner(), counters={"decisions": 0})
    customer = int(sc.assignment[0][0])
    fx._sortie = start_sortie(0, customer, int(sc.depot), params.uav.payload_kg)
    edge = int(g.out_ptr[int(sc.depot)])           # the leg: the depot's first out-edge
    if parts is not None:
        parts.update(pilot=pilot, clock=clock)
    return fx, ap, log, svc, g, edge, int(g.dst[edge])


@pytest.mark.parametrize("k", [0.5, 0.99, 1.01, 1.5])
def test_a_leg_arrives_within_the_acceptance_radius_only(k):
    """Arrival is the horizontal distance to the node within ``acceptance_radius_m``, nothing else: the leg is
    commanded once (reposition + the route shown), and short of the radius the leg goes on (its track grows)."""
    from agent.core.sortie import Goto

    fx, ap, _, svc, g, edge, u = _sortie_rig()
    r = fx.cfg.flight.acceptance_radius_m
    svc.ne = (float(g.ne_m[u][0]) + k * r, float(g.ne_m[u][1]))
    st = _run(fx._perform(Goto(node=u, edge=edge, timeout_s=2.0)))
    assert ap.names() == ["reposition"] and svc.routes == [[u]]
    assert st.arrived is (k <= 1.0) and st.airborne
    assert (fx._goto_node is None) is (k <= 1.0)
    assert len(fx._track) == (1 if k <= 1.0 else 2)              # short: the progress watch took a sample


@pytest.mark.parametrize("over", [False, True])
def test_an_energy_burn_beyond_the_certificate_diverts_and_within_it_the_leg_goes_on(over):
    """The burn watch: more energy used along the edge than burn_factor x its certified E + dE_W plus
    burn_slack_wh is a FlightAnomaly handed to the divert (not the failsafe), logged as ``energy_burn``."""
    from agent.core.sortie import Goto

    fx, ap, log, svc, g, edge, u = _sortie_rig()
    fp = fx.cfg.flight
    svc.ne = (float(g.ne_m[u][0]) + 500.0, float(g.ne_m[u][1]))   # 500 m short of the node
    certified = 2.0
    allowed = fp.burn_factor * certified + fp.burn_slack_wh
    e_now = fx.energy_now().e_rem_wh
    fx._edge_watch = (edge, e_now + allowed + (1.0 if over else -1.0), certified)
    diverts: list = []

    async def divert(exc, e, node):
        diverts.append((str(exc), e, node))
    fx.divert = divert
    st = _run(fx._perform(Goto(node=u, edge=edge, timeout_s=2.0)))
    assert not st.arrived and svc.calls == []                      # never the failsafe from here
    if over:
        assert diverts == [(diverts[0][0], edge, u)] and diverts[0][0].startswith(f"energy burn on edge {edge}")
        burn = log.events("energy_burn")[-1]
        assert burn["certified_wh"] == certified and burn["used_wh"] > burn["allowed_wh"] == pytest.approx(allowed)
    else:
        assert diverts == [] and not log.events("energy_burn")


def test_a_divert_with_nothing_certifiable_hands_the_anomaly_to_the_failsafe():
    """When no end of the edge certifies a return, the divert logs its candidates with action "rtl" and
    re-raises the anomaly (the caller's failsafe flies RTL): nothing commanded by the divert itself."""
    fx, ap, log, _, _, edge, u = _sortie_rig()
    fx.divert_plan = lambda e, node: {"t_s": 100.0, "edge": e, "estimate": {k: 0.0 for k in (
        "north_m_s", "east_m_s", "eps_m_s", "converged")}, "headway_m_s": 0.1, "w_par_m_s": -9.0, "w_perp_m_s": 0.0,
        "planning_v_a_m_s": 10.0, "effective_v_a_m_s": 1.0, "candidates": [], "plan": None}
    exc = FlightAnomaly(f"energy burn on edge {edge}: test")
    with pytest.raises(FlightAnomaly) as got:
        _run(fx.divert(exc, edge, u))
    assert got.value is exc and ap.sent == [] and not fx._diverting
    dv = log.events("divert")[-1]
    assert dv["action"] == "rtl" and dv["decision"] is None and dv["edge"] == edge


# ------------------------------------------------------------------ the sortie under a pilot
def _pilot_flow(**vehicle):
    """A PilotFlow on the sortie rig's SortieEffects, the rig's Failsafe (Ground) and PilotControl, on the
    virtual clock; a pilot has taken the vehicle (LOITER while armed in the air)."""
    from agent.runtime.pilot import PilotFlow

    parts: dict = {}
    fx, ap, log, svc, g, edge, u = _sortie_rig(parts, **vehicle)
    fs, pilot, clock = fx.ground, parts["pilot"], parts["clock"]
    unsafe: list[str] = []
    flow = PilotFlow(fx.cfg, ap, log, fs, pilot, fx, svc, {}, stop_reason=lambda: None,
                     set_left_unsafe=unsafe.append, clock=clock)
    pilot.gate(mav.MAV_CMD_DO_REPOSITION, (0,) * 7, "reposition")        # the agent flew GUIDED
    pilot.on_heartbeat(GUIDED, True)
    _run(clock.sleep(cfg_grace_s(pilot) + 0.1))
    ap.view.custom_mode = LOITER
    pilot.on_heartbeat(LOITER, True)                                      # then a pilot's mode
    assert pilot.modes.active
    return flow, fx, ap, log, pilot, clock, unsafe


def test_under_a_pilot_the_flow_sends_nothing_and_ends_the_sortie_where_the_pilot_landed():
    """While a pilot flies the agent commands nothing (it only certifies the return); the pilot lands and
    disarms: the sortie ends there, ``ended_by_pilot``, with the touchdown evidence logged."""
    flow, fx, ap, log, pilot, clock, unsafe = _pilot_flow()

    def pilot_lands(now):
        if now > clock.t0 + 20.0:
            ap.view.rel_alt_m, ap.view.armed = 0.0, False
            ap.view.landed_state = mav.MAV_LANDED_STATE_ON_GROUND
    clock.t0 = clock.t
    clock.on_advance.append(pilot_lands)
    r = _run(flow.pilot_phase(fx._sortie.customer))
    assert ap.sent == [] and unsafe == [] and not pilot.phase
    assert r["pilot"] == "the pilot landed" and r["ended_by_pilot"] and r["outcome"] == "safe_abort"
    assert log.events("pilot_landed") and log.events("pilot_certify")


def test_a_pilot_who_keeps_control_past_the_timeout_ends_the_agents_part_unsafe():
    """pilot_timeout_s (wall time, virtual here) with the pilot still flying: the agent's part ends, the
    vehicle booked as left unsafe (exit 6), nothing commanded."""
    flow, fx, ap, log, pilot, clock, unsafe = _pilot_flow()
    r = _run(flow.pilot_phase(fx._sortie.customer))
    assert ap.sent == [] and r["pilot"] == "a pilot kept control"
    assert unsafe == [f"a pilot kept control for more than {fx.cfg.pilot.pilot_timeout_s:.0f} s"]
    assert log.events("pilot_kept_control")


# ---------------------------------------------------------------------------- the Commands object (commands.py)
def _commands(autopilot: str = "ardupilot", answers=None, gate=None, alt_ref_msl_m: float = 400.0):
    from agent.runtime.commands import VehicleCommands
    clock = VirtualClock()
    ap, mission, link, log = FakeAutopilot(clock, autopilot=autopilot), FakeMission(), FakeLink(answers), ListLog()
    mission.alt_ref_msl_m = lambda: alt_ref_msl_m          # type: ignore[method-assign]
    gotos: list[int] = []
    cmd = VehicleCommands(link, ap, log, mission, autopilot=lambda: autopilot,
                          gate=gate or (lambda c, p, n: None), cruise_alt_m=30.0,
                          reposition_speed_m_s=lambda: 12.5, on_goto=lambda: gotos.append(1))
    return cmd, ap, link, log, clock, mission, gotos


def test_commands_object_is_the_commands_port_and_sends_nothing_blind_or_against_a_pilot():
    from agent.runtime.ports import Commands
    cmd, ap, link, log, clock, _, _ = _commands()
    assert isinstance(cmd, Commands)
    assert _run(cmd.command(ARM, (1, 0, 0, 0, 0, 0, 0), name="arm")) == mav.MAV_RESULT_ACCEPTED
    assert link.requests == [(ARM, (1, 0, 0, 0, 0, 0, 0), False, 0, "arm")]
    ap.alive = False                                       # the vehicle unheard: not sent
    with pytest.raises(CommandError, match="vehicle lost: not sent") as exc:
        _run(cmd.command(ARM, (0, 0, 0, 0, 0, 0, 0), name="disarm"))
    assert exc.value.result is None and len(link.requests) == 1

    def gate(c, p, n):
        raise PilotTakeover("a pilot flies")
    cmd, ap, link, *_ = _commands(gate=gate)
    with pytest.raises(PilotTakeover):
        _run(cmd.goto(10.0, 20.0))
    assert link.requests == []


def test_commands_object_set_mode_and_goto_in_each_autopilots_numbering_and_frame():
    from agent.runtime.common import MODE_PARAMS
    for autopilot in ("ardupilot", "px4"):
        cmd, ap, link, log, clock, mission, gotos = _commands(autopilot)
        _run(cmd.set_mode("rtl"))
        main, sub = MODE_PARAMS[autopilot]["rtl"]
        assert link.requests[-1] == (mav.MAV_CMD_DO_SET_MODE,
                                     (mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub, 0, 0, 0, 0), False, 0,
                                     "set_mode(rtl)")
        _run(cmd.goto(111.0, -75.0))
        c, p, use_int, frame, name = link.requests[-1]
        lat, lon = mission.latlon_of(111.0, -75.0)
        assert (c, use_int, name, gotos) == (mav.MAV_CMD_DO_REPOSITION, True, "reposition", [1])
        assert p[0] == 12.5 and p[1] == mav.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE and p[3] != p[3]   # NaN yaw
        assert (p[4], p[5]) == (int(round(lat * 1e7)), int(round(lon * 1e7)))
        if autopilot == "px4":                             # z AMSL whatever the frame
            assert (frame, p[6]) == (mav.MAV_FRAME_GLOBAL_INT, 430.0)
        else:
            assert (frame, p[6]) == (mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 30.0)
    _run(cmd.set_mode(GUIDED))                             # a number: ArduCopter's custom mode
    assert link.requests[-1][1][:3] == (mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED, 0)
    cmd, ap, link, *_ = _commands("px4", alt_ref_msl_m=float("nan"))
    with pytest.raises(CommandError, match="no altitude reference"):
        _run(cmd.goto(0.0, 0.0))
    assert link.requests == []


def test_commands_object_safe_gives_an_unanswered_command_more_rounds_raises_a_refusal_and_holds_while_lost():
    cmd, ap, link, log, clock, *_ = _commands(answers=["none", "none", "accepted"])
    assert _run(cmd.safe(lambda: cmd.command(ARM, (1, 0, 0, 0, 0, 0, 0), name="arm"))) == mav.MAV_RESULT_ACCEPTED
    assert len(link.requests) == 3 and [r["call"] for r in log.events("no_ack")] == ["arm", "arm"]
    cmd, ap, link, log, *_ = _commands(answers=["none", "none", "none"])
    with pytest.raises(CommandError) as exc:
        _run(cmd.safe(lambda: cmd.command(ARM, (1, 0, 0, 0, 0, 0, 0), name="arm")))
    assert exc.value.result is None and len(link.requests) == 3
    cmd, ap, link, log, *_ = _commands(answers=["denied"])
    with pytest.raises(CommandError) as exc:
        _run(cmd.safe(lambda: cmd.command(ARM, (1, 0, 0, 0, 0, 0, 0), name="arm")))
    assert exc.value.result == DENIED and len(link.requests) == 1 and not log.events("no_ack")
    cmd, ap, link, log, clock, *_ = _commands()
    ap.alive, t_lost = False, clock.t                      # lost: nothing sent until it is back (after 3 s)
    clock.on_advance.append(lambda now: setattr(ap, "alive", ap.alive or now >= t_lost + 3.0))
    assert _run(cmd.safe(lambda: cmd.command(ARM, (1, 0, 0, 0, 0, 0, 0), name="arm"))) == mav.MAV_RESULT_ACCEPTED
    assert len(link.requests) == 1 and clock.t >= t_lost + 3.0


def test_the_agents_capabilities_hold_its_commands_object_and_a_replacement_on_the_agent_reaches_them():
    from agent.adapters.toml_config import load_model_params
    from agent.runtime.agent import Agent
    from agent.runtime.commands import VehicleCommands
    a = Agent(AgentConfig(flight_log="/dev/null"), load_model_params(), "udpin:127.0.0.1:0")
    try:
        assert isinstance(a.commands, VehicleCommands) and a.commands.link is a.vlink
        for cap in (a.watchdog_ctl, a.failsafe_ctl, a.takeover_ctl, a.launch_ctl, a.sortie_ctl):
            assert cap.cmd is a.commands, type(cap).__name__

        async def spy(*args, **kw):
            return mav.MAV_RESULT_ACCEPTED
        a.command = spy                                    # as tests spy on it: where the capabilities call it
        assert a.launch_ctl.cmd.command is spy and a.command is spy
    finally:
        a.log.close()
