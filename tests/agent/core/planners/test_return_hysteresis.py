"""The return target's hysteresis (issue 26 item 5): one rule in EWRPlanner and in the fused fleet step.

A corridor of five waypoints runs east to a fork with two return targets 400 m north (the depot) and
400 m south (a truck stop) of its end: every return from the corridor costs the same up to the fork's last
leg, so a light north-south wind that alternates in sign between decisions makes the cheapest target
alternate too. With the hysteresis threshold at 0 (the cheapest target every step, as before) the target
flips at every decision; with the default it is held; a held target that closes, becomes unflyable or is
no longer certified is dropped at the very next decision, however large the threshold.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from agent.core.graph import EdgeWind, compile_graph
from agent.core.params import ModelParams, PlannerParams
from agent.core.planners import EWRPlanner
from agent.core.planners.fleet import FleetEWR, fleet_context
from agent.core.step import ReturnWindows, UavObservation

N_CORRIDOR = 5
DEPOT, STOP = N_CORRIDOR, N_CORRIDOR + 1        # north and south of the corridor's end
FORK = N_CORRIDOR - 1


def _graph():
    ne = [(0.0, 500.0 * i) for i in range(N_CORRIDOR)] + [(400.0, 500.0 * FORK), (-400.0, 500.0 * FORK)]
    pairs = [(i, i + 1) for i in range(N_CORRIDOR - 1)] + [(FORK, DEPOT), (FORK, STOP)]
    src = [a for a, b in pairs] + [b for a, b in pairs]
    dst = [b for a, b in pairs] + [a for a, b in pairs]
    g = compile_graph(np.array(ne), np.array(src), np.array(dst), np.array([DEPOT, STOP]))
    return g


def _wind(g, north_m_s, eps_m_s=0.3, unflyable=()):
    mean = np.tile([north_m_s, 0.0], (g.n_edges, 1))
    eps = np.full(g.n_edges, eps_m_s)
    for a, b in unflyable:                 # a claim so wide the robust filter closes the edge
        eps[g.edge_id(a, b)] = 10.0   # |W_perp| + eps_W > rho_perp V_A = 9 m/s
    return EdgeWind(mean, eps, np.zeros(g.n_edges), mean.copy())


def _windows(stop_until_s=math.inf):
    return ReturnWindows(np.array([-math.inf, -math.inf]), np.array([math.inf, stop_until_s]))


def _planners(g, params):
    return {"EWRPlanner": EWRPlanner(), "FleetEWR": FleetEWR(g, params, max_uavs=1)}


def _decide(name, planner, g, params, t_s, wind, windows, obs):
    if name == "FleetEWR":
        return planner.step(t_s, wind, windows, [obs])[0]
    return planner.decide(fleet_context(g, params, t_s, wind, windows, [obs]), obs)


def _fly(threshold_wh, winds, windows=None, energy_wh=None):
    """Both planners fly the corridor home; per planner the list of (node, decision)."""
    g = _graph()
    params = ModelParams(planner=PlannerParams(target_hysteresis_wh=threshold_wh))
    out = {}
    for name, planner in _planners(g, params).items():
        node, seq = 0, []
        for k, w in enumerate(winds):
            win = windows[k] if windows is not None else _windows()
            e = 80.0 if energy_wh is None else energy_wh[k]
            obs = UavObservation(0, 10.0 * k, node, None, "return_unloaded", 0.0, e, 1.0)
            d = _decide(name, planner, g, params, 10.0 * k, w(g) if callable(w) else w, win, obs)
            seq.append((node, d))
            if d.edge is None:
                break
            node = int(g.dst[d.edge])
        out[name] = seq
    assert [d for _, d in out["EWRPlanner"]] == [d for _, d in out["FleetEWR"]]   # one rule, exactly
    return out["EWRPlanner"]


def _alternating(n=4, north=0.3):
    g = _graph()
    return [_wind(g, north if k % 2 == 0 else -north) for k in range(n)]


def test_without_hysteresis_the_target_flips_between_two_near_equal_stops():
    seq = _fly(0.0, _alternating())
    targets = [d.target for _, d in seq]
    assert targets == [DEPOT, STOP, DEPOT, STOP], seq       # the flip-flop of issue 26, every decision


def test_with_hysteresis_the_target_is_held():
    seq = _fly(PlannerParams().target_hysteresis_wh, _alternating())
    targets = [d.target for _, d in seq]
    assert targets == [DEPOT] * 4, seq
    assert all("holding return target" in d.reason for _, d in seq[1::2]), seq


def test_a_larger_gain_than_the_threshold_still_switches():
    g = _graph()
    # the second decision sees a 6 m/s wind from the north: the southern target is several Wh cheaper
    seq = _fly(1.0, [_wind(g, 0.3), _wind(g, -6.0)])
    assert [d.target for _, d in seq] == [DEPOT, STOP], seq


def _held_then(change):
    """Hold the truck stop under a threshold nothing beats, then change the world at the third decision."""
    g = _graph()
    winds = [_wind(g, -0.3), _wind(g, 0.3), _wind(g, 0.3), _wind(g, 0.3)]
    windows = [_windows()] * 4
    energy = [80.0] * 4
    if change == "stop closes":
        windows = [_windows(), _windows(), _windows(15.0), _windows(15.0)]
    elif change == "leg unflyable":
        winds[2] = _wind(g, 0.3, unflyable=[(FORK, STOP)])
    elif change == "not certified":
        # a 7 m/s wind from the south: the stop's leg is a headwind; E_rem between the two returns' bounds
        winds[2] = winds[3] = _wind(g, 7.0)
    return winds, windows, energy


@pytest.mark.parametrize("change", ["stop closes", "leg unflyable", "not certified"])
def test_an_infeasible_held_target_is_dropped_at_once(change):
    winds, windows, energy = _held_then(change)
    if change == "not certified":
        # find E_rem between the two certified bounds at the third decision (the depot's is lower)
        g = _graph()
        params = ModelParams()
        ctx = fleet_context(g, params, 20.0, winds[2], _windows(), [UavObservation(0, 20.0, 2, None,
                                                                                   "return_unloaded", 0.0, 80, 1.0)])
        from agent.core.kernels import held_target_bound

        st = ctx.state(0.0)
        ka = g.kernel_arrays()
        bound = {t: float(held_target_bound(np.array([2, 3, 4, t]), 0, 4, ka["out_ptr"], ka["dst"],
                                            st.robust_energy_wh, st.duration_max_s, ka["targets"],
                                            ctx.target_offsets_wh(0.0), ctx.windows.open_until_s, 20.0))
                 for t in (DEPOT, STOP)}
        assert bound[DEPOT] + 0.5 < bound[STOP], bound
        energy[2] = 0.5 * (bound[DEPOT] + bound[STOP]) + params.floor_wh + 1.0   # budget = E_rem - floor - dE_soc
    seq = _fly(1e4, winds, windows, energy_wh=energy)
    targets = [d.target for _, d in seq]
    assert targets[:2] == [STOP, STOP], seq               # held under a threshold no gain beats
    assert "holding return target" in seq[1][1].reason
    assert targets[2] == DEPOT, (change, seq)              # dropped at once, not a decision later
    assert "holding" not in seq[2][1].reason


def test_threshold_is_a_config_key_with_its_range_checked():
    from agent.core.errors import ConfigError

    with pytest.raises(ConfigError, match="target_hysteresis_wh"):
        PlannerParams(target_hysteresis_wh=-1.0)
    assert dataclasses.fields(PlannerParams)  # the key is a field of [planner] (configs/uav.toml documents it)
