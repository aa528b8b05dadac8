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
