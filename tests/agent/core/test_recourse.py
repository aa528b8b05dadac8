"""Recourse instead of a dead end (agent/core/sortie.py): a refusal is recorded with the check that decided
it and the estimate it was decided on; the pure rule retries it when the estimate or the route changed
enough, else hands it back (another UAV, else the truck)."""

from __future__ import annotations

import dataclasses
import math

import pytest

from agent.core.errors import ConfigError
from agent.core.mission import Outcome
from agent.core.sortie import (RecoursePolicy, Refusal, SortiePolicy, hand_back_to, launch_decision_covered,
                               recourse_action)
from tests.agent.core.test_sortie import PARAMS, TeleportHost, _fly, _world


def _refusal(**kw) -> Refusal:
    base = dict(customer=7, launch_node=3, node=3, t_s=100.0, check="filter", reason="no admissible edge",
                mean_ne_m_s=(4.0, -2.0), eps_m_s=2.0, at_launch=True)
    base.update(kw)
    return Refusal(**base)


def _est(n=4.0, e=-2.0, eps=2.0) -> dict:
    return {"north_m_s": n, "east_m_s": e, "eps_m_s": eps}


def test_a_launch_refusal_records_the_deciding_check_and_its_estimate():
    sc, g, win = _world()
    host = TeleportHost(g, e_rem_wh=1.0, wind=(3.0, -1.0), eps=0.8)      # nothing is certifiable on 1 Wh
    res = _fly(host, sc, g, win, SortiePolicy(launch="ground", converge_timeout_s=0.0))
    assert res.state.outcome is Outcome.SAFE_ABORT and not res.state.delivered
    r = res.refusal
    assert r is not None and r.at_launch and r.customer == res.state.customer and r.node == int(sc.depot)
    assert r.check in ("filter", "margin", "lookahead") and r.terms["check"] == r.check
    assert r.mean_ne_m_s == (3.0, -1.0) and r.eps_m_s == pytest.approx(0.8)
    assert res.last_estimate is not None and res.last_estimate["eps_m_s"] == pytest.approx(0.8)
    # on 1 Wh the energy checks refuse (the filter admits some edge in a 3 m/s wind)
    assert r.check in ("margin", "lookahead")


def test_a_turn_back_on_the_way_is_a_refusal_too():
    """Energy drains faster than planned (20 Wh per step): the UAV turns back loaded on the way; the refusal
    is recorded where it happened, with its check, and not as a launch refusal."""
    sc, g, win = _world()
    host = TeleportHost(g, e_rem_wh=PARAMS.uav.battery_capacity_wh, drain_wh=20.0, wind=(1.0, 0.0), eps=0.3)
    res = _fly(host, sc, g, win)
    assert res.state.outcome is Outcome.SAFE_ABORT and not res.state.delivered
    r = res.refusal
    assert r is not None and not r.at_launch and r.node != r.launch_node == int(sc.depot)
    assert r.node in res.path and r.check in ("filter", "margin", "lookahead")


def test_a_delivered_sortie_records_no_refusal():
    sc, g, win = _world()
    host = TeleportHost(g, e_rem_wh=PARAMS.uav.battery_capacity_wh, drain_wh=0.5, wind=(1.0, 0.0), eps=0.3)
    res = _fly(host, sc, g, win)
    assert res.state.delivered and res.refusal is None


def test_a_filter_refusal_is_named_filter():
    sc, g, win = _world()
    # an eps_W beyond the filter on every edge (|W_perp| + eps above rho_perp V_A = 9 m/s) with a full battery
    host = TeleportHost(g, e_rem_wh=PARAMS.uav.battery_capacity_wh, wind=(1.0, 0.0), eps=15.0)
    res = _fly(host, sc, g, win, SortiePolicy(launch="ground", converge_timeout_s=0.0))
    assert res.refusal is not None and res.refusal.check == "filter"
    assert res.refusal.terms["filter_excess_m_s"] > 0.0


def test_the_recourse_rule_retries_on_a_change_that_matters():
    p = RecoursePolicy(max_retries=1, mean_change_m_s=1.0, eps_drop_m_s=0.5, new_route=True)
    r = _refusal()
    assert recourse_action(r, _est(), 3, 0, p) == "hand_back"                    # unchanged: hand back
    assert recourse_action(r, None, 3, 0, p) == "hand_back"                      # no estimate since
    assert recourse_action(r, _est(n=4.9), 3, 0, p) == "hand_back"               # 0.9 m/s < 1.0
    assert recourse_action(r, _est(n=5.0), 3, 0, p) == "retry"                   # the mean moved 1.0 m/s
    assert recourse_action(r, _est(eps=1.5), 3, 0, p) == "retry"                 # eps_W fell 0.5 m/s
    assert recourse_action(r, _est(eps=2.5), 3, 0, p) == "hand_back"             # eps_W grew: no reason
    assert recourse_action(r, _est(), 4, 0, p) == "retry"                        # another launch node: route
    assert recourse_action(r, _est(), 4, 0, dataclasses.replace(p, new_route=False)) == "hand_back"
    assert recourse_action(r, _est(n=9.0), 3, 1, p) == "hand_back"               # retries used up
    assert recourse_action(r, _est(), 3, 0, dataclasses.replace(p, hand_back=False)) == "keep"
    assert recourse_action(r, _est(n=9.0), 3, 0, dataclasses.replace(p, max_retries=0)) == "hand_back"


def test_hand_back_goes_to_the_next_live_uav_never_itself_else_the_truck():
    assert hand_back_to(0, [0, 1, 2]) == 1
    assert hand_back_to(2, [0, 1, 2]) == 0          # cyclic
    assert hand_back_to(1, [0, 2]) == 2
    assert hand_back_to(1, [1]) is None             # no other UAV: the truck
    assert hand_back_to(0, []) is None


@pytest.mark.parametrize("kw, key", [({"max_retries": -1}, "max_retries"), ({"max_retries": 1.5}, "max_retries"),
                                     ({"mean_change_m_s": math.nan}, "mean_change_m_s"),
                                     ({"eps_drop_m_s": -0.1}, "eps_drop_m_s"), ({"hand_back": "yes"}, "hand_back")])
def test_recourse_policy_errors_name_the_key(kw, key):
    with pytest.raises((ConfigError, ValueError)) as ei:
        RecoursePolicy(**kw)
    assert key in str(ei.value)


def test_the_agent_config_loads_recourse_and_refuses_unknown_keys(tmp_path):
    from agent.config import load_agent_config

    assert load_agent_config().recourse == RecoursePolicy()      # configs/agent.toml [recourse] = the defaults
    bad = tmp_path / "agent.toml"
    bad.write_text("[recourse]\nmax_retry = 2\n")
    with pytest.raises(ConfigError, match="max_retry"):
        load_agent_config(bad)


def test_a_recourse_launch_needs_its_stop_open_through_the_launch_decision():
    pol = SortiePolicy(min_hover_s=20.0, converge_timeout_s=40.0)        # the decision: up to 60 s after launch
    assert launch_decision_covered(100.0, 40.0, pol)                       # open exactly through it
    assert not launch_decision_covered(100.0, 41.0, pol)                   # the truck leaves 1 s too early
    assert launch_decision_covered(math.inf, 1e6, pol)                      # the depot never closes
