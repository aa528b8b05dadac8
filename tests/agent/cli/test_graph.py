"""`ewr graph` exports a scenario graph that networkx reads back unchanged."""

from __future__ import annotations

import json

import networkx as nx

from agent.cli.main import main


def test_graphml_and_json_round_trip(tmp_path):
    gml = tmp_path / "g.graphml"
    assert main(["graph", "--customers", "20", "--uavs", "4", "--out", str(gml)]) == 0
    g = nx.read_graphml(gml)
    assert (g.number_of_nodes(), g.number_of_edges()) == (78, 412)
    kinds = {d["kind"] for _, d in g.nodes(data=True)}
    assert kinds == {"waypoint", "depot", "customer", "truck_stop"}
    js = tmp_path / "g.json"
    assert main(["graph", "--out", str(js)]) == 0
    data = json.loads(js.read_text())
    assert len(data["nodes"]) == 42 and len(data["edges"]) == 186
    assert all(e["energy_loaded_wh"] > e["energy_unloaded_wh"] > 0 for e in data["edges"])
