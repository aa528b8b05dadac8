"""The return certificate's holes (issue 20 item 4), each closed and tested: every test here fails on the
code before its fix (the commit that added it says how it was checked)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.core.graph import EdgeWind, compile_graph
from agent.core.params import ModelParams
from agent.core.planners import EWRPlanner
from agent.core.step import ReturnWindows, StepContext, UavObservation


def _diamond():
    """Depot 0 at the origin, node 1 1 km east; 1 -> 0 direct (heading west) or 1 -> 2 -> 0 via (500, 500)
    (north-east diagonals: 1.41 km)."""
    ne = np.array([[0.0, 0.0], [0.0, 1000.0], [500.0, 500.0]])
    pairs = [(0, 1), (1, 0), (1, 2), (2, 1), (2, 0), (0, 2)]
    src, dst = np.array(pairs).T
    return compile_graph(ne, src, dst, np.array([0]))


@pytest.mark.parametrize("backend", ["kernel", "reference"])
def test_a_return_path_uses_only_edges_the_reachability_filter_admits(backend):
    """A steady 8.5 m/s wind toward the north: the direct east-west return 1 -> 0 has |W_perp| + eps_W =
    9.5 m/s > rho_perp V_A = 9 (refused by eq. wind_feasibility, though physically flyable and cheapest);
    the diagonals have 6.0 + 1.0. The certified return must go round, never over the refused edge."""
    g = _diamond()
    p = ModelParams()
    n = g.n_edges
    wind = EdgeWind(np.tile([8.5, 0.0], (n, 1)), np.full(n, 1.0), np.zeros(n), np.tile([8.5, 0.0], (n, 1)))
    ctx = StepContext(g, p, 0.0, wind, ReturnWindows.depot_only(1), backend=backend)
    st = ctx.state(0.0)
    direct = g.edge_id(1, 0)
    assert not st.robust_ok[direct] and math.isfinite(st.energy_wh[direct] + st.de_w_wh[direct])
    obs = UavObservation(0, 0.0, 1, None, "return_unloaded", 0.0, 100.0, 2.0)
    e_ret, path = ctx.robust_return(obs, 1, 0.0)
    assert math.isfinite(e_ret)
    assert path == [1, 2, 0]
    assert all(st.robust_ok[g.edge_id(a, b)] for a, b in zip(path[:-1], path[1:]))
    d = EWRPlanner().decide(ctx, obs)
    assert d.returning and d.path == (1, 2, 0)


def test_a_divert_is_certified_on_the_fleet_wind_map_that_decided():
    """A fleet agent's divert (SortieEffects.divert_plan) re-certifies on the same fleet wind map its decisions use
    (another UAV's observation far away changes the far edges' wind), not on its own estimate alone. The host is
    a stub of the agent (unit test of the divert's wind: its methods the divert calls are replaced)."""
    import types

    from agent.core.estimation.estimator import WindEstimate
    from agent.core.estimation.fleet_wind import WindObservation
    from agent.core.mission import start_sortie
    from agent.core.scenario import generate_scenario
    from agent.core.step import graph_and_windows
    from agent.runtime.common import VehicleView
    from agent.config import AgentConfig
    from agent.runtime.sortie_host import SortieEffects
    from agent.adapters.toml_config import load_model_params

    sc = generate_scenario(10, 2, seed=0)
    g, win = graph_and_windows(sc)
    est = WindEstimate(100.0, 3.0, 1.0, 0.04, 0.0, 0.04, 0.5, 1.0, ("wind",), True, 20, variability_m_s=0.2)

    class Host(SortieEffects):
        view = fleet = None      # set below (the Telemetry / SortieServices ports' values: this stub is its own ports)

        def ne_of(self, lat, lon):
            return (float(g.ne_m[0, 0]), float(g.ne_m[0, 1]))

        def _estimate(self, t_s):
            from agent.core.pipeline import estimate_record
            return est, estimate_record(est, t_s)

        def headway_m_s(self):
            return 10.0

        def energy_now(self):
            return types.SimpleNamespace(e_rem_wh=80.0, err_wh=2.0)

        def _truck_windows(self, t_s):
            return None

    h = Host.__new__(Host)     # no ports built: the attributes the rule reads are set below
    h.tel = h.host = h
    h.graph, h.params, h.cfg, h.windows, h.uav_id = g, load_model_params(), AgentConfig(), win, 0
    h.view = VehicleView(t_s=100.0, lat_deg=0.0, lon_deg=0.0)
    h._sortie = start_sortie(0, int(sc.assignment[0][0]), 0, 0.5)
    h._prev_mean = None
    h.fleet = object()
    far = g.ne_m[int(np.argmax(np.hypot(*g.ne_m.T)))]
    h._fleet_wind_map().add(WindObservation("uav1", 99.0, float(far[0]), float(far[1]), -4.0, 6.0, 0.04, 1.0))
    edge = int(g.out_ptr[0])
    dp = h.divert_plan(edge, int(g.dst[edge]))
    mean = dp["wind"].mean_ne_m_s
    assert np.abs(mean - np.array([3.0, 1.0])).max() > 1.0           # the fleet map's fusion, not the own estimate
    assert dp["estimate"]["fleet_obs"] and any(o["source"] == "uav1" for o in dp["estimate"]["fleet_obs"])


def _stop_line():
    """Depot 0 at the origin, waypoints 1, 2 east, customer 3 at 4 km, truck stop 4 just past it (at 4.3 km)."""
    ne = np.array([[0.0, 0.0], [0.0, 1500.0], [0.0, 3000.0], [0.0, 4000.0], [0.0, 4300.0]])
    pairs = [(0, 1), (1, 0), (1, 2), (2, 1), (2, 3), (3, 2), (3, 4), (4, 3)]
    src, dst = np.array(pairs).T
    return compile_graph(ne, src, dst, np.array([0, 4]))


@pytest.mark.parametrize("planner", ["kernel", "reference", "fleet"])
def test_a_stop_that_will_have_closed_is_no_return_target_in_the_lookahead(planner):
    """The customer's cheapest return is the truck stop beside it, open now but closing before the UAV can be
    back there (its latest arrival along the route, the drop, the hop to the stop): the lookahead must price
    the return from the customer to the depot. With E_rem between the two needs the UAV refuses; with the
    stop open long enough it flies."""
    from agent.core.planners.fleet import FleetEWR

    g = _stop_line()
    p = ModelParams()
    n = g.n_edges
    wind = EdgeWind(np.zeros((n, 2)), np.full(n, 0.5), np.zeros(n), np.zeros((n, 2)))

    def decide(until_s, e_rem):
        win = ReturnWindows(np.array([-math.inf, 0.0]), np.array([math.inf, until_s]))
        ctx = StepContext(g, p, 0.0, wind, win, backend="reference" if planner == "reference" else "kernel")
        obs = UavObservation(0, 0.0, 0, 3, "outbound_loaded", 0.5, e_rem, 2.0)
        pl = FleetEWR(g, p) if planner == "fleet" else EWRPlanner()
        return pl.decide(ctx, obs)

    # needs: to the stop ~ out 4 km + 0.3 km back; to the depot ~ out 4 km + 4 km back
    e_stop = 0.0
    for e_rem in np.arange(20.0, 100.0, 0.5):
        if not decide(1e6, e_rem).returning:
            e_stop = e_rem
            break
    assert e_stop > 0.0
    assert not decide(1e6, e_stop).returning           # the stop stays open: flies on the stop's return
    assert decide(200.0, e_stop).returning             # the stop closes at 200 s, before the UAV is back: refuses
    assert not decide(200.0, 99.0).returning           # a battery for the depot return: flies
