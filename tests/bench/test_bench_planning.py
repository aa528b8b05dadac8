"""``ewr bench planning`` runs end to end and reports every field the issue asks for.

A smoke test of the benchmark command (few repetitions, no large graphs); it is not a timing test:
the figures themselves come from running the command, see README.
"""

from __future__ import annotations

import json

from bench.planning import main

FIELDS = {"nodes", "edges", "uavs", "fleet_step_ms_median", "fleet_step_ms_p95", "uav_decision_ms_median",
          "networkx_fleet_step_ms_median", "paper_ms", "speedup_vs_paper_fleet", "speedup_vs_paper_uav",
          "speedup_vs_networkx", "planner_interface_fleet_step_ms_median", "compiled_bytes_per_edge",
          "step_workspace_bytes_per_edge"}


def test_bench_planning_writes_one_row_per_paper_size(tmp_path, capsys):
    out = tmp_path / "planning.json"
    assert main(["--reps", "3", "--large", "", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())
    assert [(r["nodes"], r["uavs"]) for r in rows] == [(42, 2), (78, 4), (116, 6), (184, 8), (268, 10), (352, 12)]
    for r in rows:
        assert FIELDS <= set(r), FIELDS - set(r)
        assert r["fleet_step_ms_median"] > 0 and r["networkx_fleet_step_ms_median"] > 0
        assert r["speedup_vs_paper_fleet"] == r["paper_ms"] / r["fleet_step_ms_median"]
    assert "x paper" in capsys.readouterr().out
