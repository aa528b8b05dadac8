"""Issue 22 item 5 on sim_bridge's ``px4`` profile (PX4 v1.15.4 as recorded, MPC_XY_CRUISE 5 m/s): the
certificate plans at the speed the airframe flies after DO_CHANGE_SPEED (min(V_A, the autopilot's limit)),
not at the cruise parameter PX4 flies only uncommanded; a refused DO_CHANGE_SPEED falls back to the cruise
parameter before the next decision. sim_bridge in-process (real UDP on 127.0.0.1), the agent in the test's loop."""

from __future__ import annotations

import math

import pytest

from sim_bridge.autopilot.common import M
from tests.agent.runtime.test_agent_px4 import fly


def _far(agent):
    """The first assigned customer beyond 2.5 km of the depot (refused at 5 m/s, certified at V_A)."""
    far = [c for c in agent.customers if math.dist((0.0, 0.0), agent.graph.ne_m[c]) > 2500.0]
    return far[:1]


@pytest.mark.timeout(300)
def test_px4_at_its_default_cruise_certifies_and_flies_a_far_customer_at_the_speed_it_flies(tmp_path):
    """MPC_XY_CRUISE 5 (PX4's default): the old plan at min(5, V_A) refused the 2.6 km customer at launch
    (lookahead); planned at V_A 12 (the limit MPC_XY_VEL_MAX 12, drag uncalibrated) it is certified and flown,
    and once a leg shows the 10 m/s the airframe makes good, the decisions plan at that."""
    agent, results, (st, home, targets, cmds), log = fly(tmp_path, 1, customers=_far)
    cs = next(r for r in log if r["event"] == "cruise_speed")
    assert (cs["param"], cs["reported_m_s"], cs["planning_v_a_m_s"], cs["fallback_v_a_m_s"]) == \
        ("MPC_XY_CRUISE", 5.0, 12.0, 5.0), cs
    assert next(r for r in log if r["event"] == "speed_set")["airspeed_m_s"] == 12.0
    assert len(results) == 1 and results[0]["delivered"], results
    decisions = [r for r in log if r["event"] == "decision"]
    assert decisions[0]["airspeed_m_s"] == 12.0
    flown = [r for r in log if r["event"] == "airspeed_as_flown"]
    # the airframe's 10 m/s, measured: headway less the ESTIMATED wind along the track, so it carries the
    # estimate's error (clean-clone CI run: 10.25 m/s); still well under the 12 m/s plan it replaces
    assert flown and 9.0 <= flown[0]["planning_v_a_m_s"] <= 11.0, flown[:1]
    assert decisions[-1]["airspeed_m_s"] == pytest.approx(min(r["planning_v_a_m_s"] for r in flown))
    assert not st.armed and not st.airborne and agent.exit_code == 0


@pytest.mark.timeout(300)
@pytest.mark.parametrize("answer", [M.MAV_RESULT_DENIED, None])
def test_px4_refusing_do_change_speed_plans_at_its_cruise_parameter(tmp_path, answer):
    """DO_CHANGE_SPEED DENIED or never answered: the agent takes the vehicle to fly MPC_XY_CRUISE (5 m/s), and
    the launch decision (the first one, after the takeoff) is planned at it: the far customer is refused."""
    def refuse_speed(core):
        core._commands[M.MAV_CMD_DO_CHANGE_SPEED] = lambda p, frame, extra: answer

    agent, results, (st, home, targets, cmds), log = fly(tmp_path, 1, customers=_far, setup_core=refuse_speed)
    assert any(r["event"] == "speed_refused" and r["result"] == answer for r in log)
    fb = next(r for r in log if r["event"] == "speed_fallback")
    assert (fb["param"], fb["was_v_a_m_s"], fb["planning_v_a_m_s"]) == ("MPC_XY_CRUISE", 12.0, 5.0), fb
    decisions = [r for r in log if r["event"] == "decision"]
    assert decisions and all(r["airspeed_m_s"] == 5.0 for r in decisions)
    assert len(results) == 1 and not results[0]["delivered"], results
    assert not st.armed and not st.airborne and agent.exit_code == 5
