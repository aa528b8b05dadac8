"""``ewr graph``: build a seeded scenario and export its energy graph (GraphML or node-link JSON).

Edges carry ``length_m`` and the still-air energies ``energy_loaded_wh`` / ``energy_unloaded_wh``;
nodes carry ``north_m``, ``east_m`` and ``kind`` (waypoint, depot, customer, truck_stop).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import networkx as nx

from agent.adapters.toml_config import load_model_params
from agent.core.graph import nominal_edge_energy_wh
from agent.core.scenario import generate_large_graph, generate_scenario
from agent.core.step import graph_and_windows

KINDS = {0: "waypoint", 1: "depot", 2: "customer", 3: "truck_stop"}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ewr graph", description=__doc__.split("\n\n")[0])
    ap.add_argument("--customers", type=int, default=10)
    ap.add_argument("--uavs", type=int, default=2)
    ap.add_argument("--nodes", type=int, default=0, help="> 0: a large scaling graph of this many nodes instead")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--config", type=Path, default=None)
    ap.add_argument("--format", choices=("graphml", "json"), default=None, help="default: from the file suffix")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    params = load_model_params(args.config)
    sc = generate_large_graph(args.nodes, args.seed) if args.nodes > 0 else \
        generate_scenario(args.customers, args.uavs, seed=args.seed)
    g, _ = graph_and_windows(sc)
    nxg = g.to_networkx({"energy_loaded_wh": nominal_edge_energy_wh(g, params, params.uav.payload_kg),
                         "energy_unloaded_wh": nominal_edge_energy_wh(g, params, 0.0)})
    for v, k in enumerate(sc.kind.tolist()):
        nxg.nodes[v]["kind"] = KINDS[int(k)]
    fmt = args.format or ("json" if args.out.suffix == ".json" else "graphml")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if fmt == "graphml":
        nx.write_graphml(nxg, args.out)
    else:
        args.out.write_text(json.dumps(nx.node_link_data(nxg, edges="edges")))
    print(f"{sc!r} -> {args.out} ({fmt}, {g.n_nodes} nodes, {g.n_edges} edges)")
    return 0
