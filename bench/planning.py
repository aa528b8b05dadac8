"""``ewr bench planning``: fleet decision-step latency of the EWR core on the paper's scenario sizes.

For every size: one *fleet step* is one graph update from fresh per-edge wind estimates (both
payload states) plus one EWR decision of every UAV, through :class:`agent.core.planners.fleet.FleetEWR` (one
compiled call); a *UAV decision* is one UAV deciding alone, its graph update included. The same step
through the per-UAV planner interface (one EWRPlanner per UAV on a shared step context) is timed
too, and must decide identically. The reference is a straightforward networkx implementation of the same
fleet step (same vectorized energy update, weights written to the DiGraph, networkx Dijkstra for the
return search and each UAV's cost-to-go, the same admissibility rule, the structured E_ret of every node a
decision reads by :func:`agent.core.energy.shared_path_bound_wh` on its networkx return path), timed in the
same run, so the ratio is robust to a noisy machine.

The winds are what flies: each edge's claim has a shared part (``eps_shared_m_s``, the smallest eps_W,
as :func:`agent.core.planners.fleet.local_edge_wind` builds for the agent and the campaign), so every step
runs the structured E_ret; the targets are judged on these rows. The ``*_no_shared`` columns time the
same winds with no shared part (independent per-edge disks, no structured pass) for comparison.
``paper_ms`` is the paper's Table "scalability" (Python on a Ryzen 7 5800H).

Targets (issue 11.7, stated in every paper-size row and checked on the last line): the fleet step at
least ``TARGET_FLEET_X`` = 100x faster than ``paper_ms`` at every paper size, and one UAV's decision at
the largest size (352 nodes, 100 customers) at least ``TARGET_UAV_X`` = 500x. The paper ratios are
absolute wall-clock figures and move with the machine's load; the networkx ratio of the same run does not.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time

import numpy as np

from agent.core.energy import power_terms, shared_path_bound_wh
from agent.core.planners.fleet import FleetEWR, fleet_context
from agent.core.graph import EdgeWind, cost_to_goal, follow, update_edges
from agent.core.params import ModelParams
from agent.core.planners import EWRPlanner
from agent.core.scenario import PAPER_SIZES, generate_large_graph, generate_scenario
from agent.core.step import UavObservation, graph_and_windows

PAPER_MS = {10: 3.8, 20: 7.6, 30: 14.9, 50: 31.5, 75: 64.2, 100: 158.6}
TARGET_FLEET_X = 100.0   # fleet step vs the paper's time, every paper size
TARGET_UAV_X = 500.0     # one UAV's decision vs the paper's time, at the largest paper size
SHARED_FRAC = 1.0        # eps_shared = this fraction of the smallest eps_W (local_edge_wind: the whole of it)


def _winds(g, rng, k):
    """``k`` per-edge wind estimates with a structured claim, as the agent's and the campaign's winds
    (:func:`agent.core.planners.fleet.local_edge_wind`): the shared error is the estimator's own radius, the
    smallest eps_W of any edge (each edge adds its own deviation on top), so every decision runs the
    structured E_ret (:func:`agent.core.kernels.structured_return_bound`)."""
    base = rng.normal(0, 5, 2)
    out = []
    for _ in range(k):
        mean = base + rng.normal(0, 1.5, (g.n_edges, 2))
        eps = rng.uniform(0.3, 2.0, g.n_edges)
        out.append(EdgeWind(mean, eps, rng.uniform(0, 20, g.n_edges), mean * 0.98,
                            eps_shared_m_s=float(eps.min()) * SHARED_FRAC))
    return out


def _unshared(winds):
    """The same winds with no shared part (every edge's disk independent: no structured pass)."""
    return [dataclasses.replace(w, eps_shared_m_s=0.0) for w in winds]


def _observations(sc, g, rng, t_s=0.0):
    """Each UAV somewhere on its way from the depot to its first customer (on the shortest path); one
    in three still unloaded-returning style positions at the depot. Half carry the parcel."""
    obs = []
    for uav in range(sc.n_uavs):
        custs = sc.assignment[uav] if uav < len(sc.assignment) else ()
        goal = int(custs[0]) if custs else int(rng.choice(sc.uav_customers))
        _, hop = cost_to_goal(g, g.length_m, goal)
        route = follow(hop, sc.depot, g.n_nodes)
        node = int(route[rng.integers(0, max(len(route) - 1, 1))])
        payload = 0.5 if uav % 2 == 0 else 0.0
        obs.append(UavObservation(uav, t_s, node, goal, "outbound_loaded", payload, 85.0, 2.0))
    return obs


def fleet_step_core(fleet: FleetEWR, win, wind, obs):
    """One graph update (every payload the fleet carries) and every UAV's decision, in one compiled call."""
    return fleet.step(0.0, wind, win, obs)


def fleet_step_planners(g, win, params, wind, obs, planners, backend="kernel"):
    """The same step through the per-UAV planner interface (one EWRPlanner per UAV on a shared context)."""
    ctx = fleet_context(g, params, 0.0, wind, win, obs, backend=backend)
    return [planners[o.uav_id].decide(ctx, o) for o in obs]


def fleet_step_networkx(g, win, params, wind, obs, nxg):
    """The same step, done the straightforward way on a networkx DiGraph."""
    import networkx as nx

    st = update_edges(g, wind, params, 0.5)
    update_edges(g, wind, params, 0.0)  # the core's step updates both payloads too (the fleet carries both)
    rob = st.robust_energy_wh
    src, dst = g.src.tolist(), g.dst.tolist()
    for k, (a, b) in enumerate(zip(src, dst)):
        d = nxg[a][b]
        d["rob"] = rob[k] if math.isfinite(rob[k]) else 1e18
        d["cost"] = st.cost[k] if math.isfinite(st.cost[k]) else 1e18
    rev = nxg.reverse(copy=False)
    e_ret, paths = nx.multi_source_dijkstra(rev, set(g.targets.tolist()), weight="rob")
    if wind.eps_shared_m_s > 0.0:  # E_ret under the structured claim, for every node a decision reads
        terms = power_terms(params, 0.5)
        for u in {u for o in obs for u in nxg.successors(o.node)}:
            pth = paths.get(u)
            if pth is not None and len(pth) > 1:
                pth = pth[::-1]   # u -> ... -> target
                edges = [g.edge_id(a, b) for a, b in zip(pth[:-1], pth[1:])]
                e_ret[u] = min(e_ret[u], shared_path_bound_wh(g.length_m, g.unit_ne, wind.mean_ne_m_s, wind.eps_m_s,
                                                              wind.eps_shared_m_s, [(edges, terms)],
                                                              params.uav.airspeed_m_s))
    out = []
    for o in obs:
        h = nx.single_source_dijkstra_path_length(rev, o.goal, weight="cost")
        best, best_score = None, math.inf
        for _, u, d in nxg.out_edges(o.node, data=True):
            k = g.edge_id(o.node, u)
            if not st.robust_ok[k]:
                continue
            sigma = st.sigma_e_wh[k]
            e_safe = params.uav.reserve_wh + params.margin.alpha_w * sigma + params.margin.alpha_b * o.soc_error_wh \
                + params.margin.alpha_p_wh * params.margin.rho_phase(o.phase)
            m = o.energy_rem_wh - st.energy_wh[k] - e_ret.get(u, math.inf) - e_safe - st.de_w_wh[k]
            score = d["cost"] + h.get(u, math.inf)
            if m >= 0 and score < best_score:
                best, best_score = k, score
        out.append(best)
    return out


def _time(fn, reps):
    ts = []
    for i in range(reps):
        t0 = time.perf_counter()
        fn(i)
        ts.append((time.perf_counter() - t0) * 1e3)
    return np.array(ts)


def bench_size(sc, params, reps, rng, with_networkx=True):
    import networkx as nx

    g, win = graph_and_windows(sc)
    winds = _winds(g, rng, 8)
    obs = _observations(sc, g, rng)
    planners = {o.uav_id: EWRPlanner() for o in obs}
    fl, fl1 = FleetEWR(g, params, max_uavs=len(obs)), FleetEWR(g, params, max_uavs=1)
    ref = fleet_step_planners(g, win, params, winds[0], obs, planners)
    if fleet_step_core(fl, win, winds[0], obs) != ref:  # warm-up, and the two forms must agree
        raise AssertionError(f"{g.n_nodes} nodes: FleetEWR and the per-UAV planners decide differently")
    flat = _unshared(winds)
    if fleet_step_core(fl, win, flat[0], obs) != fleet_step_planners(g, win, params, flat[0], obs, planners):
        raise AssertionError(f"{g.n_nodes} nodes: FleetEWR and the per-UAV planners decide differently (eps_shared 0)")
    fleet = _time(lambda i: fleet_step_core(fl, win, winds[i % 8], obs), reps)
    one = _time(lambda i: fleet_step_core(fl1, win, winds[i % 8], obs[:1]), reps)
    fleet_flat = _time(lambda i: fleet_step_core(fl, win, flat[i % 8], obs), reps)
    one_flat = _time(lambda i: fleet_step_core(fl1, win, flat[i % 8], obs[:1]), reps)
    per_uav = _time(lambda i: fleet_step_planners(g, win, params, winds[i % 8], obs, planners), max(3, reps // 2))
    row = {"nodes": g.n_nodes, "edges": g.n_edges, "uavs": len(obs),
           "fleet_step_ms_median": float(np.median(fleet)), "fleet_step_ms_p95": float(np.percentile(fleet, 95)),
           "uav_decision_ms_median": float(np.median(one)),
           "eps_shared_m_s": float(winds[0].eps_shared_m_s),
           "fleet_step_ms_median_no_shared": float(np.median(fleet_flat)),
           "uav_decision_ms_median_no_shared": float(np.median(one_flat)),
           "planner_interface_fleet_step_ms_median": float(np.median(per_uav)),
           "compiled_bytes_per_edge": g.nbytes() / g.n_edges,
           "step_workspace_bytes_per_edge": fl.workspace_nbytes() / g.n_edges}
    if with_networkx:
        nxg = nx.DiGraph()
        nxg.add_edges_from(zip(g.src.tolist(), g.dst.tolist()))
        nx_reps = max(3, min(reps, 30))
        nxt = _time(lambda i: fleet_step_networkx(g, win, params, winds[i % 8], obs, nxg), nx_reps)
        row["networkx_fleet_step_ms_median"] = float(np.median(nxt))
        row["speedup_vs_networkx"] = row["networkx_fleet_step_ms_median"] / row["fleet_step_ms_median"]
    else:
        row["networkx_fleet_step_ms_median"] = None
        row["speedup_vs_networkx"] = None
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ewr bench planning", description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", metavar="PATH", help="write the rows as a JSON list")
    ap.add_argument("--reps", type=int, default=60, help="fleet steps timed per size (default 60)")
    ap.add_argument("--large", default="1000,10000,100000", help="large graph sizes (comma list, '' for none)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    params = ModelParams()
    rng = np.random.default_rng(args.seed)
    rows = []
    for c, n_uavs, _nodes, _edges in PAPER_SIZES:
        sc = generate_scenario(c, n_uavs, seed=args.seed)
        row = bench_size(sc, params, args.reps, rng)
        row["customers"] = c
        row["paper_ms"] = PAPER_MS[c]
        row["speedup_vs_paper_fleet"] = PAPER_MS[c] / row["fleet_step_ms_median"]
        row["speedup_vs_paper_uav"] = PAPER_MS[c] / row["uav_decision_ms_median"]
        row["target_fleet_x"] = TARGET_FLEET_X
        row["meets_fleet_target"] = bool(row["speedup_vs_paper_fleet"] >= TARGET_FLEET_X)
        if c == max(PAPER_MS):
            row["target_uav_x"] = TARGET_UAV_X
            row["meets_uav_target"] = bool(row["speedup_vs_paper_uav"] >= TARGET_UAV_X)
        rows.append(row)
        _print_row(row)
    print(_targets_line(rows), flush=True)
    for n in [int(x) for x in args.large.split(",") if x.strip()]:
        sc = generate_large_graph(n, seed=args.seed)
        row = bench_size(sc, params, max(5, args.reps // (10 if n >= 100_000 else 3)), rng, with_networkx=n <= 10_000)
        row.update(customers=int(sc.customers.size), paper_ms=None, speedup_vs_paper_fleet=None,
                   speedup_vs_paper_uav=None)
        rows.append(row)
        _print_row(row)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=2)
        print(f"wrote {args.json}", file=sys.stderr)
    return 0


def _targets_line(rows) -> str:
    """One line: which paper-size rows meet the fleet target and whether the largest meets the UAV target."""
    miss = [f"{r['nodes']} nodes ({r['speedup_vs_paper_fleet']:.0f}x)" for r in rows if not r["meets_fleet_target"]]
    big = [r for r in rows if "meets_uav_target" in r]
    uav = "" if not big else (f"; one UAV at {big[0]['nodes']} nodes {big[0]['speedup_vs_paper_uav']:.0f}x "
                              f"(target {TARGET_UAV_X:.0f}x: {'met' if big[0]['meets_uav_target'] else 'MISSED'})")
    fleet = "met at every paper size" if not miss else "MISSED at " + ", ".join(miss)
    return f"targets: fleet step >= {TARGET_FLEET_X:.0f}x paper {fleet}{uav}"


def _fmt(x, spec):
    return "-" if x is None else format(x, spec)


def _print_row(r):
    if not getattr(_print_row, "header", False):
        print("(fleet/uav ms: winds with a shared error, as the agent's; fleet0/uav0 ms: the same winds with "
              "eps_shared 0)")
        print(f"{'nodes':>7} {'edges':>8} {'uavs':>4} {'fleet ms':>9} {'p95':>7} {'uav ms':>7} {'nx ms':>8} "
              f"{'x nx':>6} {'paper':>6} {'x paper':>8} {'x pap/uav':>9} {'B/edge':>6} {'ws B/e':>6} {'iface ms':>8} "
              f"{'fleet0 ms':>9} {'uav0 ms':>7}")
        _print_row.header = True
    print(f"{r['nodes']:>7} {r['edges']:>8} {r['uavs']:>4} {r['fleet_step_ms_median']:>9.3f} "
          f"{r['fleet_step_ms_p95']:>7.3f} {r['uav_decision_ms_median']:>7.3f} "
          f"{_fmt(r['networkx_fleet_step_ms_median'], '8.2f'):>8} {_fmt(r['speedup_vs_networkx'], '6.1f'):>6} "
          f"{_fmt(r['paper_ms'], '6.1f'):>6} {_fmt(r['speedup_vs_paper_fleet'], '8.1f'):>8} "
          f"{_fmt(r['speedup_vs_paper_uav'], '9.1f'):>9} {r['compiled_bytes_per_edge']:>6.0f} "
          f"{r['step_workspace_bytes_per_edge']:>6.0f} {r['planner_interface_fleet_step_ms_median']:>8.3f} "
          f"{r['fleet_step_ms_median_no_shared']:>9.3f} {r['uav_decision_ms_median_no_shared']:>7.3f}", flush=True)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
