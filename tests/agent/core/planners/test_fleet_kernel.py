"""The fused fleet step (agent.core.planners.fleet.FleetEWR) decides exactly as one EWRPlanner per UAV.

The reference is the per-UAV planner interface on the shared fleet context
(:func:`agent.core.planners.fleet.fleet_context`, itself held equal to the numpy/scipy reference in
test_kernels.py). Equality is exact: decisions (edge, path, target, reason, admissible count),
margins, and the return certificates each UAV carries between steps, over whole fleet missions in
changing wind where UAVs deliver, abort, follow certificates and relaunch.
"""

from __future__ import annotations

import re
from collections import Counter

import numpy as np
import pytest

from agent.core.planners.fleet import FleetEWR, fleet_context
from agent.core.graph import EdgeWind
from agent.core.params import ModelParams, UavParams
from agent.core.planners import EWRPlanner
from agent.core.scenario import generate_large_graph, generate_scenario
from agent.core.step import ReturnWindows, UavObservation, graph_and_windows
from agent.core.errors import InputError
from tests.agent.core.test_return_safety import case_params, fly, make_case

P = ModelParams()


def _wind(g, rng, scale):
    base = rng.normal(0, scale, 2)
    mean = base + rng.normal(0, 0.3 * scale + 0.2, (g.n_edges, 2))
    eps = rng.uniform(0.0, 1.5, g.n_edges)
    eps[rng.random(g.n_edges) < 0.1] = 0.0
    return EdgeWind(mean, eps, rng.uniform(0, 40, g.n_edges), mean + rng.normal(0, 0.5, (g.n_edges, 2)))


def _cert(planner: EWRPlanner, uav: int):
    c = planner._cert.get(uav)
    if c is None:
        return None
    c.remaining(c._start)  # materialize the lazy certificate
    return c.path, c.edge_bounds_wh, c.tail_wh


def _fly_fleet(seed: int, n_steps: int):
    """A fleet mission on a paper-size scenario; both planners see the same observations every step."""
    rng = np.random.default_rng(seed)
    customers, n_uavs = [(10, 2), (20, 4), (30, 6)][seed % 3]
    sc = generate_scenario(customers, n_uavs, seed=seed)
    g, win = graph_and_windows(sc)
    battery = float(rng.choice([100.0, 100.0, 60.0]))
    params = ModelParams(uav=UavParams(battery_capacity_wh=battery))
    fleet, ref = FleetEWR(g, params, max_uavs=2), EWRPlanner()
    queue = {u: list(sc.assignment[u]) * 3 for u in range(n_uavs)}
    state = {}

    def launch(u, node):
        goal = queue[u].pop(0) if queue[u] else None
        state[u] = dict(node=node, goal=goal, phase="outbound_loaded" if goal is not None else "return_unloaded",
                        payload=0.5 if goal is not None else 0.0, e=battery * float(rng.uniform(0.75, 1.0)))
        fleet.start_leg(u)
        ref.start_leg(u)

    for u in range(n_uavs):
        launch(u, sc.depot)
    reasons = Counter()
    scale = float(rng.choice([1.0, 3.0, 6.0]))
    for step in range(n_steps):
        t = 30.0 * step
        w = _wind(g, rng, scale * float(rng.uniform(0.5, 1.5)))
        obs = [UavObservation(u, t, s["node"], s["goal"], s["phase"], s["payload"], s["e"], 2.0)
               for u, s in state.items()]
        got = fleet.step(t, w, win, obs)
        ctx = fleet_context(g, params, t, w, win, obs)
        want = [ref.decide(ctx, o) for o in obs]
        for o, a, b in zip(obs, got, want):
            assert a == b, f"seed {seed} step {step} uav {o.uav_id}"
            if o.uav_id in ref.last_margins:
                assert np.array_equal(fleet.last_margins[o.uav_id], ref.last_margins[o.uav_id])
            assert fleet.certificate(o.uav_id) == _cert(ref, o.uav_id), f"seed {seed} step {step} certificate"
            reasons[re.sub(r"-?(\d+\.\d+|inf) Wh", "X Wh", a.reason)] += 1
        st = ctx.state(0.5), ctx.state(0.0)
        for o, d in zip(obs, got):
            s = state[o.uav_id]
            if d.edge is None:                       # landed (or stranded): relaunch from the depot
                launch(o.uav_id, sc.depot if d.target is None else d.target)
                continue
            est = st[0 if s["payload"] > 0 else 1].energy_wh[d.edge]
            s["e"] -= float(est) * float(rng.uniform(0.7, 1.3))  # the truth is off the estimate both ways
            s["node"] = int(g.dst[d.edge])
            if s["goal"] is not None and d.returning:  # abort: a new leg, still loaded
                s.update(goal=None, phase="return_loaded")
                fleet.start_leg(o.uav_id)
                ref.start_leg(o.uav_id)
            elif s["goal"] is not None and s["node"] == s["goal"]:  # delivered
                s.update(goal=None, phase="return_unloaded", payload=0.0)
                fleet.start_leg(o.uav_id)
                ref.start_leg(o.uav_id)
            if s["e"] < 0:
                launch(o.uav_id, sc.depot)
    return reasons


def test_fleet_missions_decide_exactly_as_the_per_uav_planners():
    reasons = Counter()
    for seed in range(12):
        reasons += _fly_fleet(seed, 40)
    # the missions exercise every branch of the decision (otherwise the equality would prove little)
    assert reasons["admissible"] > 300
    assert reasons["at return target"] + reasons["at certified return target"] > 10
    assert sum(v for k, v in reasons.items() if "return certificate" in k) > 5, reasons
    assert sum(v for k, v in reasons.items() if k.startswith("no admissible edge")) > 20, reasons
    assert sum(v for k, v in reasons.items() if k.startswith("returning")) > 200, reasons


@pytest.mark.soak
def test_fleet_missions_soak():
    for seed in range(100, 300):
        _fly_fleet(seed, 80)


def test_fleet_ewr_flies_the_return_safety_sorties_exactly_as_ewr():
    """300 adversarial sorties of the property test: identical paths, reasons and energy."""
    for seed in range(300):
        case = make_case(seed)
        params = case_params(case)
        runs = [fly(case, params, planner) for planner in (EWRPlanner(), FleetEWR(case.g, params, max_uavs=1))]
        a, b = runs
        assert (a.path, a.reasons, a.outcome) == (b.path, b.reasons, b.outcome), f"seed {seed}"
        assert a.energy_left_wh == b.energy_left_wh and a.m_min_wh == b.m_min_wh


def test_slots_and_payload_rows_grow_without_losing_state():
    sc = generate_scenario(20, 4, seed=5)
    g, win = graph_and_windows(sc)
    rng = np.random.default_rng(5)
    fleet, ref = FleetEWR(g, P, max_uavs=1), EWRPlanner()
    goals = [int(c) for a in sc.assignment for c in a]
    for step in range(6):
        w = _wind(g, rng, 4.0)
        n = 2 + 3 * step  # more UAVs every step, and a third and fourth payload value
        obs = [UavObservation(u, 0.0, int(rng.integers(g.n_nodes)), goals[u % len(goals)] if u % 3 else None,
                              "outbound_loaded" if u % 3 else "return_unloaded", [0.5, 0.0, 0.25, 0.125][u % 4],
                              float(rng.uniform(20, 100)), 2.0) for u in range(n)]
        ctx = fleet_context(g, P, 0.0, w, win, obs)
        assert fleet.step(0.0, w, win, obs) == [ref.decide(ctx, o) for o in obs]
        for o in obs:
            assert fleet.certificate(o.uav_id) == _cert(ref, o.uav_id)


def test_large_graph_uses_the_threaded_edge_update_and_still_agrees():
    sc = generate_large_graph(6_000, seed=2)
    g, win = graph_and_windows(sc)
    assert g.n_edges >= 50_000
    rng = np.random.default_rng(2)
    w = _wind(g, rng, 5.0)
    custs = [int(c) for c in sc.customers[:4]]
    obs = [UavObservation(u, 0.0, int(sc.depot), custs[u], "outbound_loaded", 0.5 * (u % 2), 90.0, 2.0)
           for u in range(4)]
    ctx = fleet_context(g, P, 0.0, w, win, obs)
    ref = EWRPlanner()
    assert FleetEWR(g, P).step(0.0, w, win, obs) == [ref.decide(ctx, o) for o in obs]


# ----------------------------------------------------------------------------------------- bad input

def _setup():
    sc = generate_scenario(10, 2, seed=1)
    g, win = graph_and_windows(sc)
    goal = int(sc.assignment[0][0])
    obs = UavObservation(0, 0.0, int(sc.depot), goal, "outbound_loaded", 0.5, 90.0, 2.0)
    return g, win, obs


@pytest.mark.parametrize("field, index, value, message", [
    ("mean_ne_m_s", (7, 1), np.nan, "mean_ne_m_s: edge 7"),
    ("prev_mean_ne_m_s", (3, 0), np.inf, "prev_mean_ne_m_s: edge 3"),
    ("eps_m_s", 11, -0.5, "eps_m_s: edge 11 is negative"),
    ("tau_s", 2, np.nan, "tau_s: edge 2"),
])
def test_bad_wind_names_the_field_and_edge_and_keeps_the_state(field, index, value, message):
    g, win, obs = _setup()
    fleet = FleetEWR(g, P)
    good = EdgeWind.uniform(g.n_edges, (3.0, -2.0), 0.5, 5.0)
    first = fleet.step(0.0, good, win, [obs])
    cert = fleet.certificate(0)
    bad = EdgeWind(good.mean_ne_m_s.copy(), good.eps_m_s.copy(), good.tau_s.copy(), good.prev_mean_ne_m_s.copy())
    getattr(bad, field)[index] = value
    with pytest.raises(InputError, match=message):
        fleet.step(0.0, bad, win, [obs])
    assert fleet.certificate(0) == cert
    assert fleet.step(0.0, good, win, [obs]) == first


def test_bad_wind_shape_and_windows_are_errors():
    g, win, obs = _setup()
    fleet = FleetEWR(g, P)
    w = EdgeWind.uniform(g.n_edges - 1)
    with pytest.raises(InputError, match="shape"):
        fleet.step(0.0, w, win, [obs])
    with pytest.raises(InputError, match="one entry per return target"):
        fleet.step(0.0, EdgeWind.uniform(g.n_edges), ReturnWindows.depot_only(g.targets.size + 1), [obs])


@pytest.mark.parametrize("change, message", [
    (dict(node=10_000), "node 10000 is not in the graph"),
    (dict(goal=-3), "goal -3 is not in the graph"),
    (dict(goal=-1), "goal -1 is not in the graph"),
    (dict(phase="cruise"), "unknown phase 'cruise'"),
    (dict(energy_rem_wh=float("nan")), "energy_rem_wh is nan"),
    (dict(soc_error_wh=float("inf")), "soc_error_wh is inf"),
    (dict(payload_kg=float("nan")), "payload_kg is nan"),
])
def test_bad_observation_names_the_uav_and_field(change, message):
    import dataclasses

    g, win, obs = _setup()
    with pytest.raises(InputError, match=f"uav 0: {message}"):
        FleetEWR(g, P).step(0.0, EdgeWind.uniform(g.n_edges), win, [dataclasses.replace(obs, **change)])


def test_no_observations_is_an_empty_step():
    g, win, _ = _setup()
    assert FleetEWR(g, P).step(0.0, EdgeWind.uniform(g.n_edges), win, []) == []


# ------------------------------------------------------------- randomized differential test (odd inputs)

def _odd_graph(rng, kind):
    """Paper scenarios, or kNN graphs with dead ends, cut-off pieces, repeated return targets, closed windows."""
    from agent.core.graph import compile_graph
    from tests.agent.core.graphs import knn_graph

    if kind == "scenario":
        c, u = [(10, 2), (20, 4)][int(rng.integers(2))]
        return graph_and_windows(generate_scenario(c, u, seed=int(rng.integers(1000))))
    n = int(rng.integers(15, 60))
    g0 = knn_graph(n, int(rng.integers(1000)), half_m=float(rng.uniform(800, 4000)), k=int(rng.integers(2, 6)),
                   n_targets=int(rng.integers(2, 5)))
    src, dst = g0.src.astype(np.int64), g0.dst.astype(np.int64)
    keep = np.ones(src.size, bool)
    if "deadends" in kind:
        keep &= ~np.isin(src, rng.choice(n, size=max(1, n // 8), replace=False))            # zero out-degree
        keep &= ~np.isin(dst, rng.choice(n, size=max(1, n // 10), replace=False)) | (rng.random(src.size) < 0.3)
    targets = g0.targets.copy()
    if "dup" in kind:  # the truck comes back to a stop (maybe the depot)
        targets = np.concatenate([targets, rng.choice(targets, size=int(rng.integers(1, 4)))])
    g = compile_graph(g0.ne_m, src[keep], dst[keep], targets)
    nt = targets.size
    lo = rng.uniform(-500, 1500, nt)
    hi = lo + rng.uniform(0, 900, nt)
    closed = rng.random(nt) < 0.25
    hi[closed] = rng.uniform(-1000, -1, closed.sum())
    lo[0], hi[0] = -np.inf, np.inf
    return g, ReturnWindows(lo, hi)


def _odd_params(rng):
    from agent.core.params import MarginParams, PlannerParams

    return ModelParams(
        uav=UavParams(battery_capacity_wh=float(rng.choice([100.0, 50.0, 30.0])),
                      reserve_wh=float(rng.choice([10.0, 5.0, 0.0])), delivery_hover_s=float(rng.choice([20.0, 0.0])),
                      hover_power_w=float(rng.choice([0.0, 0.0, 250.0]))),
        planner=PlannerParams(lookahead=bool(rng.random() < 0.5),
                              target_hysteresis_wh=float(rng.choice([0.0, 1.0, 5.0, 50.0]))),
        margin=MarginParams(sigma_includes_return=bool(rng.random() < 0.5), alpha_w=float(rng.choice([2.0, 0.0]))))


def _differential(seed: int, n_steps: int = 25) -> Counter:
    """FleetEWR against one EWRPlanner per UAV on fleet_context: random events, repeated and new ids."""
    import dataclasses

    from agent.core.params import PHASES

    rng = np.random.default_rng(seed)
    kind = ["scenario", "knn", "dup", "deadends", "dup_deadends"][seed % 5]
    g, win = _odd_graph(rng, kind)
    params = _odd_params(rng)
    fleet, ref = FleetEWR(g, params, max_uavs=int(rng.integers(1, 3))), EWRPlanner()
    e_max = params.uav.battery_capacity_wh

    def new_state():
        node = int(rng.integers(g.n_nodes)) if rng.random() < 0.5 else int(g.targets[0])
        r = rng.random()
        goal = None if r < 0.25 else (node if r < 0.35 else int(rng.integers(g.n_nodes)))
        return dict(node=node, goal=goal, phase=str(rng.choice(PHASES)),
                    payload=float(rng.choice([0.0, 0.5, 0.25, 0.5000004])), e=float(e_max * rng.uniform(-0.1, 1.0)))

    st = {u: new_state() for u in range(int(rng.integers(1, 6)))}
    seen = Counter()
    scale = float(rng.choice([0.5, 3.0, 7.0, 11.0]))
    for step in range(n_steps):
        t = 40.0 * step + float(rng.uniform(-20, 20))
        w = _wind(g, rng, scale)
        for u in list(st):
            r = rng.random()
            if r < 0.05:
                fleet.start_leg(u)
                ref.start_leg(u)
            elif r < 0.08:
                fleet.reset(u)
                ref.reset(u)
        if rng.random() < 0.1:
            st[max(st) + 1 + int(rng.integers(0, 50))] = new_state()
        ids = list(st)
        rng.shuffle(ids)
        obs = [UavObservation(u, t, st[u]["node"], st[u]["goal"], st[u]["phase"], st[u]["payload"], st[u]["e"],
                              float(rng.uniform(0, 3))) for u in ids]
        if rng.random() < 0.1:  # the same UAV twice in one step
            obs.append(dataclasses.replace(obs[int(rng.integers(len(obs)))], node=int(rng.integers(g.n_nodes))))
        got = fleet.step(t, w, win, obs)
        ctx = fleet_context(g, params, t, w, win, obs)
        want = [ref.decide(ctx, o) for o in obs]
        tag = f"seed {seed} ({kind}) step {step}"
        assert got == want, tag
        for o in {o.uav_id: o for o in obs}.values():
            if o.uav_id in ref.last_margins:
                assert np.array_equal(fleet.last_margins[o.uav_id], ref.last_margins[o.uav_id]), tag
            assert fleet.certificate(o.uav_id) == _cert(ref, o.uav_id), tag
        for o, d in zip(obs, want):
            seen[re.sub(r"-?(\d+\.\d+|inf) Wh", "X Wh", d.reason)] += 1
            s = st[o.uav_id]
            if d.edge is None:
                st[o.uav_id] = new_state()
                fleet.start_leg(o.uav_id)
                ref.start_leg(o.uav_id)
                continue
            s["node"] = int(g.dst[d.edge])
            s["e"] -= float(rng.uniform(0.5, 4.0))
            if s["goal"] is not None and d.returning:
                s.update(goal=None, phase="return_loaded")
            elif s["goal"] is not None and s["node"] == s["goal"] and rng.random() < 0.8:
                s.update(goal=None, phase="return_unloaded", payload=0.0)
    return seen


def test_randomized_graphs_windows_and_params_decide_exactly_as_the_reference():
    seen = Counter()
    for seed in range(150):
        seen += _differential(seed)
    for reason in ("admissible", "at return target", "no admissible edge; return bound X Wh",
                   "returning; return bound X Wh", "returning; no return path", "returning; landing here"):
        assert seen[reason] > 5, (reason, seen)
    assert sum(v for k, v in seen.items() if "certificate" in k) > 5, seen
    assert sum(v for k, v in seen.items() if "holding return target" in k) > 5, seen   # the hysteresis, same rule


@pytest.mark.soak
def test_randomized_differential_soak():
    for seed in range(1000, 3000):
        _differential(seed)


def test_negative_remaining_energy_still_gets_the_cheapest_return_path():
    """E_rem <= 0 everywhere: the search limit counts it as 0, so a UAV with a way home is told so."""
    sc = generate_scenario(10, 2, seed=4)
    g, win = graph_and_windows(sc)
    params = ModelParams(uav=UavParams(battery_capacity_wh=20.0))
    w = EdgeWind.uniform(g.n_edges, (2.0, 1.0), 0.3, 2.0)
    far = int(np.argmax(np.hypot(*g.ne_m.T)))
    obs = [UavObservation(0, 0.0, far, None, "return_unloaded", 0.0, -5.0, 0.4)]
    ref = EWRPlanner().decide(fleet_context(g, params, 0.0, w, win, obs), obs[0])
    assert FleetEWR(g, params).step(0.0, w, win, obs) == [ref]
    assert ref.edge is not None and ref.target is not None, ref


def test_a_stop_listed_twice_is_judged_by_its_latest_window_in_any_order():
    """The truck comes back to stop s: closed first, open later. Entry order must not matter, and the
    hover wait charged is the latest (open) window's."""
    from agent.core.graph import compile_graph
    from tests.agent.core.graphs import knn_graph

    g0 = knn_graph(40, 7, half_m=2500.0)
    s = int(g0.targets[np.argmax(np.hypot(*g0.ne_m[g0.targets].T))])
    g = compile_graph(g0.ne_m, g0.src, g0.dst, np.array([0, s, s]))
    w = EdgeWind.uniform(g.n_edges, (1.0, 0.5), 0.3, 2.0)
    cands = g0.src[g0.dst == s]
    nb = int(cands[np.argmax(np.hypot(*g0.ne_m[cands].T))])  # next to s, far from the depot
    t = 1000.0
    out = []
    for lo, hi in (([-np.inf, 0.0, 1010.0], [np.inf, 500.0, 5000.0]), ([-np.inf, 1010.0, 0.0], [np.inf, 5000.0, 500.0])):
        win = ReturnWindows(np.array(lo), np.array(hi))
        obs = [UavObservation(0, t, nb, None, "return_unloaded", 0.0, 60.0, 2.0)]
        ctx = fleet_context(g, P, t, w, win, obs)
        d = EWRPlanner().decide(ctx, obs[0])
        assert FleetEWR(g, P).step(t, w, win, obs) == [d]
        out.append(d)
        from agent.core.energy import hover_bound_w
        off = ctx.target_offsets_wh(0.0)
        hover = float(hover_bound_w(g, w, P, 0.0, [s])[0])  # wind-dependent hover power at the stop
        assert sorted(off[1:]) == [pytest.approx(hover / 3600.0 * 10.0, rel=1e-12), np.inf]
    assert out[0] == out[1]
    assert out[0].target == s, out[0]


def test_wind_given_as_lists_is_accepted_and_a_fractional_node_is_named():
    import dataclasses

    g, win, obs = _setup()
    w = EdgeWind.uniform(g.n_edges, (1.0, 2.0), 0.5, 1.0)
    as_lists = EdgeWind(w.mean_ne_m_s.tolist(), w.eps_m_s.tolist(), w.tau_s.tolist(), w.prev_mean_ne_m_s.tolist())
    assert FleetEWR(g, P).step(0.0, as_lists, win, [obs]) == FleetEWR(g, P).step(0.0, w, win, [obs])
    with pytest.raises(InputError, match="uav 0: node 2.5 is not an integer"):
        FleetEWR(g, P).step(0.0, w, win, [dataclasses.replace(obs, node=2.5)])


def test_fleet_kernel_cache_stamp_matches_the_kernels_it_links():
    """numba caches fleet_kernel.py's machine code keyed by that file's contents, yet the code links
    agent/core/kernels.py's kernels: KERNELS_SHA256 must be kernels.py's hash, so that any change to the
    kernels also changes fleet_kernel.py and recompiles it (else FleetEWR runs the old kernels)."""
    import hashlib
    from agent.core import kernels
    from agent.core.planners import fleet_kernel

    with open(kernels.__file__, "rb") as fh:
        sha = hashlib.sha256(fh.read()).hexdigest()
    assert fleet_kernel.KERNELS_SHA256 == sha, \
        f"agent/core/kernels.py changed: set KERNELS_SHA256 = \"{sha}\" in agent/core/planners/fleet_kernel.py"


def test_fast_decision_is_the_dataclass_itself():
    """FleetEWR builds its Decisions without the frozen dataclass's __init__: equal, same hash, repr and
    fields, still frozen; a field added to Decision and not to the fast path fails here."""
    import dataclasses
    from agent.core.planners.fleet import _decision
    from agent.core.step import Decision

    args = (3, True, 7, (1, 3, 7), "returning; return bound 1.00 Wh", -1, 0.25, 0.5)
    a, b = _decision(*args), Decision(*args)
    assert a == b and hash(a) == hash(b) and repr(a) == repr(b) and type(a) is Decision
    assert dataclasses.astuple(a) == args and dataclasses.replace(a, edge=4) == Decision(4, *args[1:])
    with pytest.raises(dataclasses.FrozenInstanceError):
        a.edge = 5
