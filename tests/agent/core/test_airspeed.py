"""agent.core.airspeed: the certificate's V_A is the speed flown (issue 22 item 5)."""

from __future__ import annotations

import math

import pytest

from agent.core.airspeed import airspeed_as_flown_m_s, planning_airspeed_m_s


def test_the_plan_is_v_a_within_the_limit_and_the_cruise_parameter_only_uncommanded():
    assert planning_airspeed_m_s(12.0, math.inf, 5.0, speed_commanded=True) == 12.0     # PX4 defaults
    assert planning_airspeed_m_s(12.0, 9.81, 5.0, speed_commanded=True) == 9.81          # tilt-limited
    assert planning_airspeed_m_s(12.0, 9.81, 5.0, speed_commanded=False) == 5.0          # DO_CHANGE_SPEED refused
    assert planning_airspeed_m_s(12.0, 9.81, 15.0, speed_commanded=False) == 9.81
    assert planning_airspeed_m_s(12.0, math.inf, None, speed_commanded=False) == 12.0    # cruise unknown
    assert planning_airspeed_m_s(12.0, math.inf, math.nan, speed_commanded=False) == 12.0


def test_a_leg_flown_slower_than_planned_lowers_the_plan_beyond_the_tolerance_only():
    # PX4 SIH: planned at the tilt limit 9.81, a leg in still air made good 9.4 (real SITL: 9.3-9.5)
    assert airspeed_as_flown_m_s(9.81, 9.4, 0.0, 0.0) == pytest.approx(9.4)
    assert airspeed_as_flown_m_s(9.81, 9.7, 0.0, 0.0) is None          # within 2 %: kept
    assert airspeed_as_flown_m_s(9.81, 11.0, 0.0, 0.0) is None         # faster: never raised
    assert airspeed_as_flown_m_s(9.81, math.nan, 0.0, 0.0) is None     # nothing measured
    # into a 3 m/s headwind with 2 m/s across: V_G 6.0 is V = sqrt((6 + 3)^2 + 2^2) = 9.22 m/s
    assert airspeed_as_flown_m_s(12.0, 6.0, -3.0, 2.0) == pytest.approx(math.hypot(9.0, 2.0))
