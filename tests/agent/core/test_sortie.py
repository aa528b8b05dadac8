"""The one sortie driver (agent/core/sortie.py): its terminal-state guarantee, truck rendezvous and launch.

The hosts here are small scripted worlds (a unit test of the driver's logic); the campaign host is
tested through tests/sim_bridge/experiments and the driver's equality with the loop it replaced was
checked on paired worlds (see the commit that introduced it).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agent.core.mission import Outcome
from agent.core.params import ModelParams
from agent.core.planners import make_planner
from agent.core.planners.fleet import local_edge_wind
from agent.core.scenario import generate_scenario
from agent.core.sortie import (Event, FlightStatus, Goto, Hold, Land, Reading, Release, ReturnToLaunch, Sense,
                               SortiePolicy, SortieSpec, Takeoff, run_sync, sortie_driver)
from agent.core.step import ReturnWindows, graph_and_windows

PARAMS = ModelParams()


def _world(seed: int = 3, customers: int = 6):
    sc = generate_scenario(customers, 2, seed=seed)
    g, win = graph_and_windows(sc)
    return sc, g, win


class TeleportHost:
    """A scripted vehicle: Goto arrives unless told otherwise, energy drains by a fixed Wh per effect,
    the wind estimate is constant. Records every effect and the vehicle's airborne state."""

    def __init__(self, g, *, e_rem_wh=100.0, drain_wh=2.0, wind=(3.0, -1.0), eps=0.8, converged=True,
                 fail_goto_after: int | None = None, crash_after: int | None = None, empty_after: int | None = None):
        self.g, self.e, self.drain, self.wind, self.eps, self.conv = g, e_rem_wh, drain_wh, wind, eps, converged
        self.fail_goto_after, self.crash_after, self.empty_after = fail_goto_after, crash_after, empty_after
        self.t, self.airborne, self.crashed, self.n = 0.0, False, False, 0
        self.effects: list = []

    def status(self, arrived=False):
        return FlightStatus(self.t, self.airborne, self.crashed, arrived and not self.crashed,
                            "crash" if self.crashed else "")

    def perform(self, eff):
        self.effects.append(eff)
        self.n += 1
        if self.crash_after is not None and self.n > self.crash_after and self.airborne:
            self.crashed, self.airborne = True, False
        if isinstance(eff, Sense):
            empty = self.empty_after is not None and self.n > self.empty_after
            return Reading(self.t, 0.0 if empty else self.e, 2.0,
                           {"north_m_s": self.wind[0], "east_m_s": self.wind[1], "eps_m_s": self.eps,
                            "tau_s": 1.0, "converged": self.conv}, battery_empty=empty)
        if isinstance(eff, (Event, Release)):
            return None
        if self.crashed:
            return self.status()
        self.e -= self.drain
        if isinstance(eff, Takeoff):
            self.t += 10.0
            self.airborne = True
        elif isinstance(eff, Hold):
            self.t = max(self.t + 1e-3, eff.until_t_s)
        elif isinstance(eff, Goto):
            self.t += min(60.0, max(eff.timeout_s, 1e-3))
            ok = self.fail_goto_after is None or self.n <= self.fail_goto_after
            return self.status(arrived=ok)
        elif isinstance(eff, (Land, ReturnToLaunch)):
            self.t += 30.0
            self.airborne = False
        return self.status()


def _fly(host, sc, g, win, policy=SortiePolicy(), customer=None, planner="EWR"):
    customer = int(sc.assignment[0][0]) if customer is None else customer

    def wind_fn(rd, v, prev):
        e = rd.estimate
        return local_edge_wind(g, (e["north_m_s"], e["east_m_s"]), e["eps_m_s"], e["tau_s"], g.ne_m[v], prev)

    drv = sortie_driver(SortieSpec(0, customer, int(sc.depot), 0.0), policy, make_planner(planner), g, PARAMS,
                        win, int(sc.depot), wind_fn)
    return run_sync(drv, host.perform)


def _only_target(g, stop: int, opens_s: float) -> ReturnWindows:
    """Every return target closed but truck stop ``stop``, whose window opens at ``opens_s`` and stays open."""
    lo = np.full(g.targets.size, math.inf)
    hi = np.full(g.targets.size, -math.inf)
    k = int(np.flatnonzero(g.targets == stop)[0])
    lo[k], hi[k] = opens_s, math.inf
    return ReturnWindows(lo, hi)


def _assert_brought_down(host, res):
    """The driver's promise: no sortie ends with the vehicle left in the air."""
    assert res.state.done, res.state
    assert not host.airborne, f"vehicle left airborne; last effects {host.effects[-4:]}"


def test_nominal_delivery_lands_and_releases_once():
    sc, g, win = _world()
    host = TeleportHost(g, e_rem_wh=PARAMS.uav.battery_capacity_wh, drain_wh=0.5, wind=(1.0, 0.0), eps=0.3)
    res = _fly(host, sc, g, win)
    assert res.state.outcome is Outcome.SUCCESS and res.state.delivered
    assert sum(isinstance(e, Release) for e in host.effects) == 1
    assert isinstance(host.effects[0], Takeoff)               # airborne launch: decide after takeoff
    assert res.path[0] == int(sc.depot) and res.state.customer in res.path
    assert res.decisions >= 2 and math.isfinite(res.m_min_wh)
    _assert_brought_down(host, res)


def test_ground_launch_refusal_never_takes_off():
    sc, g, win = _world()
    host = TeleportHost(g, e_rem_wh=1.0)                         # nothing is certifiable on 1 Wh
    res = _fly(host, sc, g, win, SortiePolicy(launch="ground", converge_timeout_s=5.0))
    assert res.state.outcome is Outcome.SAFE_ABORT
    assert not any(isinstance(e, (Takeoff, Goto)) for e in host.effects)


def test_ground_launch_waits_for_convergence_bounded():
    sc, g, win = _world()
    host = TeleportHost(g, converged=False, e_rem_wh=1.0)
    _fly(host, sc, g, win, SortiePolicy(launch="ground", converge_timeout_s=5.0, converge_poll_s=1.0))
    holds = [e for e in host.effects if isinstance(e, Hold)]
    assert 4 <= len(holds) <= 6 and host.t <= 5.0 + 1e-9


def test_early_at_truck_stop_holds_until_the_window_opens_then_lands():
    sc, g, win = _world()
    stop = int(sc.truck_stops[0])
    # the truck reaches the stop at t = 600 s and stays: the UAV lands there only then
    win2 = _only_target(g, stop, 600.0)
    host = TeleportHost(g, e_rem_wh=PARAMS.uav.battery_capacity_wh, drain_wh=0.0)
    res = _fly(host, sc, g, win2)
    lands = [i for i, e in enumerate(host.effects) if isinstance(e, Land)]
    assert lands, host.effects[-5:]
    before = host.effects[lands[-1] - 1]
    hold_i = [i for i, e in enumerate(host.effects) if isinstance(e, Hold) and e.at_node == stop]
    assert hold_i and hold_i[-1] < lands[-1]
    assert host.effects[hold_i[-1]].until_t_s == pytest.approx(600.0)
    assert not isinstance(before, Goto)
    assert res.state.node == stop
    _assert_brought_down(host, res)


def test_hold_redecide_re_certifies_while_waiting():
    sc, g, win = _world()
    stop = int(sc.truck_stops[0])
    host = TeleportHost(g, e_rem_wh=PARAMS.uav.battery_capacity_wh, drain_wh=0.0)
    res = _fly(host, sc, g, _only_target(g, stop, 1_000.0), SortiePolicy(hold_redecide_period_s=100.0))
    holds_at_stop = [e for e in host.effects if isinstance(e, Hold) and e.at_node == stop]
    assert len(holds_at_stop) >= 5                              # ~1,000 s of waiting in 100 s re-decisions
    decisions = [e for e in host.effects if isinstance(e, Event) and e.kind == "decision"]
    assert len(decisions) >= len(holds_at_stop)
    _assert_brought_down(host, res)


def test_battery_empty_reading_lands_and_is_a_return_failure():
    sc, g, win = _world()
    host = TeleportHost(g, e_rem_wh=PARAMS.uav.battery_capacity_wh, drain_wh=0.1, empty_after=6)
    res = _fly(host, sc, g, win)
    assert res.state.outcome is Outcome.RETURN_FAILURE
    assert any(isinstance(e, Land) and e.reason == "battery empty" for e in host.effects)
    _assert_brought_down(host, res)


def test_goto_that_never_arrives_ends_in_rtl_at_the_sortie_timeout():
    sc, g, win = _world()
    host = TeleportHost(g, e_rem_wh=PARAMS.uav.battery_capacity_wh, drain_wh=0.0, fail_goto_after=0)
    res = _fly(host, sc, g, win, SortiePolicy(sortie_timeout_s=600.0, recheck_period_s=50.0))
    assert isinstance([e for e in host.effects if not isinstance(e, Event)][-1], ReturnToLaunch)
    assert any(isinstance(e, Event) and e.kind == "recheck" for e in host.effects)
    assert res.state.outcome is Outcome.SAFE_ABORT and not res.state.delivered
    _assert_brought_down(host, res)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 40), e_rem=st.floats(5.0, 120.0), drain=st.floats(0.0, 8.0),
       fail_goto=st.one_of(st.none(), st.integers(1, 40)), crash=st.one_of(st.none(), st.integers(2, 60)),
       empty=st.one_of(st.none(), st.integers(2, 60)), launch=st.sampled_from(["airborne", "ground"]),
       recheck=st.one_of(st.none(), st.floats(5.0, 200.0)), redecide=st.one_of(st.none(), st.floats(5.0, 500.0)),
       planner=st.sampled_from(["EWR", "Online-Replan", "Greedy-Energy"]))
def test_property_every_sortie_ends_on_the_ground_or_crashed(seed, e_rem, drain, fail_goto, crash, empty, launch,
                                                              recheck, redecide, planner):
    """Whatever the host does (refused progress, crashes, an empty battery reading), the driver terminates
    and no sortie ends with the vehicle airborne and commandable."""
    sc, g, win = _world(seed % 5, 5)
    host = TeleportHost(g, e_rem_wh=e_rem, drain_wh=drain, fail_goto_after=fail_goto, crash_after=crash,
                        empty_after=empty)
    pol = SortiePolicy(launch=launch, sortie_timeout_s=3000.0, recheck_period_s=recheck,
                       hold_redecide_period_s=redecide, converge_timeout_s=5.0)
    res = _fly(host, sc, g, win, pol, planner=planner)
    assert res.state.done
    assert not host.airborne or host.crashed
    if host.crashed:
        assert res.state.outcome is Outcome.RETURN_FAILURE
    assert len(host.effects) < 5000


def test_driver_property_can_fail_on_a_driver_that_forgets_to_land():
    """The terminal-state check above is not vacuous: the same driver with its battery-empty landing
    dropped on the way to the vehicle (a weakened driver) leaves the vehicle airborne, and the check fails."""
    import agent.core.sortie as so

    sc, g, win = _world()
    host = TeleportHost(g, e_rem_wh=PARAMS.uav.battery_capacity_wh, drain_wh=0.1, empty_after=6)

    def perform(eff):
        if isinstance(eff, Land) and eff.reason == "battery empty":
            return host.status()                             # weakened: this landing is never flown
        return host.perform(eff)

    def wind_fn(rd, v, prev):
        e = rd.estimate
        return local_edge_wind(g, (e["north_m_s"], e["east_m_s"]), e["eps_m_s"], e["tau_s"], g.ne_m[v], prev)

    drv = so.sortie_driver(SortieSpec(0, int(sc.assignment[0][0]), int(sc.depot), 0.0), SortiePolicy(),
                           make_planner("EWR"), g, PARAMS, win, int(sc.depot), wind_fn)
    res = run_sync(drv, perform)
    with pytest.raises(AssertionError, match="left airborne"):
        _assert_brought_down(host, res)


def test_policy_errors_name_the_key():
    from agent.core.errors import ConfigError

    with pytest.raises(ConfigError, match="launch"):
        SortiePolicy(launch="sideways")
    with pytest.raises(ConfigError, match="recheck_period_s"):
        SortiePolicy(recheck_period_s=-1.0)
    assert dataclasses.replace(SortiePolicy(), recheck_period_s=None).recheck_period_s is None


class LinkGapHost(TeleportHost):
    """The estimate is unconverged (a filter that predicted across a link gap) for the first
    ``unconverged_senses`` readings after the first decision, then converged again."""

    def __init__(self, g, unconverged_senses: int, **kw):
        super().__init__(g, **kw)
        self.left, self.decided, self.decisions_seen = unconverged_senses, False, []

    def perform(self, eff):
        if isinstance(eff, Event) and eff.kind == "decision":
            self.decided = True
            self.decisions_seen.append(bool(eff.data["reading"].estimate["converged"]))
        if isinstance(eff, Sense) and self.decided:
            self.conv = self.left <= 0
            self.left -= 1
        return super().perform(eff)


def test_a_later_decision_waits_for_the_estimate_to_reconverge():
    """The launch rule again after a link gap: no decision on an unconverged estimate while
    ``reconverge_timeout_s`` lasts; the hover in between is at the waypoint."""
    sc, g, win = _world()
    host = LinkGapHost(g, unconverged_senses=3, e_rem_wh=PARAMS.uav.battery_capacity_wh, drain_wh=0.5,
                       wind=(1.0, 0.0), eps=0.3)
    res = _fly(host, sc, g, win, SortiePolicy(converge_poll_s=1.0, reconverge_timeout_s=30.0))
    assert res.decisions >= 2 and all(host.decisions_seen), host.decisions_seen
    holds = [e for e in host.effects if isinstance(e, Hold) and e.at_node is not None]
    assert len(holds) >= 3
    _assert_brought_down(host, res)


def test_the_reconvergence_wait_is_bounded():
    """An estimate that never re-converges: the driver decides on it after reconverge_timeout_s."""
    sc, g, win = _world()
    host = LinkGapHost(g, unconverged_senses=10**6, e_rem_wh=PARAMS.uav.battery_capacity_wh, drain_wh=0.1,
                       wind=(1.0, 0.0), eps=0.3)
    res = _fly(host, sc, g, win, SortiePolicy(converge_poll_s=1.0, reconverge_timeout_s=5.0))
    assert res.decisions >= 2 and not all(host.decisions_seen)
    assert sum(isinstance(e, Hold) and e.at_node is not None for e in host.effects) <= 6 * res.decisions
    _assert_brought_down(host, res)


class MeasuringHost(TeleportHost):
    """In the air, the estimate carries the window mean of the UAV's own estimates (its measured variability)
    only from the ``measured_after``-th reading on (None: never), as the estimator once it has its samples."""

    def __init__(self, g, measured_after: int | None, **kw):
        super().__init__(g, **kw)
        self.measured_after, self.senses, self.first_decision = measured_after, 0, None

    def perform(self, eff):
        if isinstance(eff, Event) and eff.kind == "decision" and self.first_decision is None:
            self.first_decision = (self.t, dict(eff.data["reading"].estimate))
        r = super().perform(eff)
        if isinstance(eff, Sense) and self.airborne:
            self.senses += 1
            if self.measured_after is not None and self.senses >= self.measured_after:
                r.estimate.update(mean_north_m_s=self.wind[0], mean_east_m_s=self.wind[1],
                                  mean_variability_m_s=0.2, mean_eps_m_s=0.2)
        return r


@pytest.mark.parametrize("measure", [True, False])
def test_an_airborne_launch_decides_once_the_uav_has_measured_its_variability(measure):
    """``measure_before_launch``: the first decision waits (bounded) until the estimate carries the window
    mean at cruise height; otherwise the launch decides as soon as the estimate has converged, on eps_W
    standing in for the variability (counted twice)."""
    from agent.core.pipeline import window_mean_measured

    sc, g, win = _world()
    host = MeasuringHost(g, measured_after=6, e_rem_wh=PARAMS.uav.battery_capacity_wh, drain_wh=0.1,
                         wind=(1.0, 0.0), eps=0.3)
    _fly(host, sc, g, win, SortiePolicy(min_hover_s=2.0, converge_timeout_s=60.0, converge_poll_s=1.0,
                                        measure_before_launch=measure))
    t_dec, est = host.first_decision
    assert window_mean_measured(est) is measure
    assert (t_dec >= 10.0 + 2.0 + 5.0) is measure          # takeoff 10 s, the hover, 5 more polls


def test_the_wait_for_a_measured_variability_is_bounded_by_the_convergence_timeout():
    from agent.core.pipeline import window_mean_measured

    sc, g, win = _world()
    host = MeasuringHost(g, measured_after=None, e_rem_wh=PARAMS.uav.battery_capacity_wh, drain_wh=0.1,
                         wind=(1.0, 0.0), eps=0.3)
    res = _fly(host, sc, g, win, SortiePolicy(min_hover_s=2.0, converge_timeout_s=20.0, converge_poll_s=1.0))
    t_dec, est = host.first_decision
    assert not window_mean_measured(est) and 20.0 <= t_dec <= 21.0 + 1e-9
    _assert_brought_down(host, res)
