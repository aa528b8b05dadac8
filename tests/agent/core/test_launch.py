"""Where a sortie launches: agent.core.scenario.next_launch (the truck-assisted geometry)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.core.scenario import generate_scenario, next_launch


@pytest.fixture(scope="module")
def sc():
    return generate_scenario(10, 3, seed=100)


def _d(sc, a, b):
    return float(np.hypot(*(sc.ne_m[a] - sc.ne_m[b])))


def test_first_sortie_rides_the_truck_to_the_stop_nearest_the_customer(sc):
    for c in [int(x) for x in sc.uav_customers]:
        node, t = next_launch(sc, c, int(sc.depot), 0.0)
        cands = [int(sc.depot)] + [int(x) for x in sc.truck_stops]
        best = min(cands, key=lambda v: _d(sc, v, c))
        assert _d(sc, node, c) == pytest.approx(_d(sc, best, c))
        if node == int(sc.depot):
            assert t == 0.0
        else:
            k = [int(x) for x in sc.truck_stops].index(node)
            assert t == pytest.approx(float(sc.truck_arrive_s[k]))      # launched when the truck gets there


def test_on_the_truck_only_later_stops_are_reachable(sc):
    stops = [int(x) for x in sc.truck_stops]
    k = len(stops) // 2
    t_ready = float(sc.truck_depart_s[k]) + 1.0                     # the truck left stop k during the swap
    for c in [int(x) for x in sc.uav_customers]:
        node, t = next_launch(sc, c, stops[k], t_ready)
        if node != int(sc.depot):
            j = stops.index(node)
            assert j > k and float(sc.truck_arrive_s[j]) <= t <= float(sc.truck_depart_s[j])
        else:
            assert t == pytest.approx(max(float(sc.truck_return_s), t_ready))


def test_left_at_the_depot_after_the_truck_has_gone_launches_from_the_depot(sc):
    for c in [int(x) for x in sc.uav_customers]:
        assert next_launch(sc, c, int(sc.depot), 500.0) == (int(sc.depot), 500.0)


def test_truck_as_base_geometry_is_the_old_rule(sc):
    stops = [int(x) for x in sc.truck_stops]
    c = int(sc.uav_customers[0])
    assert next_launch(sc, c, int(sc.depot), 0.0, truck_assisted=False) == (int(sc.depot), 0.0)
    assert next_launch(sc, c, stops[0], float(sc.truck_arrive_s[0]) + 1.0, truck_assisted=False) == \
        (stops[0], float(sc.truck_arrive_s[0]) + 1.0)                 # the truck is still there
    late = float(sc.truck_depart_s[0]) + 1.0
    assert next_launch(sc, c, stops[0], late, truck_assisted=False) == (stops[1], max(float(sc.truck_arrive_s[1]), late))
    after = float(sc.truck_depart_s[-1]) + 1.0
    node, t = next_launch(sc, c, stops[-1], after, truck_assisted=False)
    assert node == int(sc.depot) and t == max(float(sc.truck_return_s), after)
    assert math.isfinite(t)


@pytest.mark.parametrize("truck_assisted", [True, False])
def test_a_stop_the_truck_leaves_before_the_launch_decision_is_no_launch_point(sc, truck_assisted):
    """Ready at stop k 10 s before the truck leaves, with a 60 s launch decision (takeoff, hover,
    convergence): launching there would leave a sortie refused at launch beside a truck that has gone."""
    stops = [int(x) for x in sc.truck_stops]
    for k in range(len(stops) - 1):
        t_ready = float(sc.truck_depart_s[k]) - 10.0
        if t_ready < float(sc.truck_arrive_s[k]):
            continue
        for c in [int(x) for x in sc.uav_customers]:
            node, t = next_launch(sc, c, stops[k], t_ready, truck_assisted=truck_assisted, decision_s=60.0)
            assert node != stops[k] or t + 60.0 <= float(sc.truck_depart_s[k])
            if node in stops:
                assert t + 60.0 <= float(sc.truck_depart_s[stops.index(node)])
        # without the decision time the old rule launches there (the test can fail)
        if not truck_assisted:
            assert next_launch(sc, int(sc.uav_customers[0]), stops[k], t_ready, truck_assisted=False)[0] == stops[k]
