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
          "step_workspace_bytes_per_edge", "eps_shared_m_s", "fleet_step_ms_median_no_shared",
          "uav_decision_ms_median_no_shared"}


def test_bench_planning_writes_one_row_per_paper_size(tmp_path, capsys):
    out = tmp_path / "planning.json"
    assert main(["--reps", "3", "--large", "", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())
    assert [(r["nodes"], r["uavs"]) for r in rows] == [(42, 2), (78, 4), (116, 6), (184, 8), (268, 10), (352, 12)]
    for r in rows:
        assert FIELDS <= set(r), FIELDS - set(r)
        assert r["fleet_step_ms_median"] > 0 and r["networkx_fleet_step_ms_median"] > 0
        assert r["speedup_vs_paper_fleet"] == r["paper_ms"] / r["fleet_step_ms_median"]
        # the targets are judged on the agent's winds: a shared error under every edge (structured E_ret)
        assert r["eps_shared_m_s"] > 0 and r["fleet_step_ms_median_no_shared"] > 0
    out_text = capsys.readouterr().out
    assert "x paper" in out_text
    for r in rows:  # the targets are stated in the rows and checked on the last line
        assert r["target_fleet_x"] == 100.0 and r["meets_fleet_target"] == (r["speedup_vs_paper_fleet"] >= 100.0)
    assert rows[-1]["target_uav_x"] == 500.0 and "target_uav_x" not in rows[0]
    assert rows[-1]["meets_uav_target"] == (rows[-1]["speedup_vs_paper_uav"] >= 500.0)
    assert out_text.strip().splitlines()[-1].startswith("targets: fleet step >= 100x paper ")


def test_targets_line_names_each_miss():
    """The summary line can fail: a row below the target is named with its ratio."""
    from bench.planning import _targets_line

    rows = [{"nodes": 42, "speedup_vs_paper_fleet": 67.2, "meets_fleet_target": False},
            {"nodes": 352, "speedup_vs_paper_fleet": 184.0, "meets_fleet_target": True,
             "speedup_vs_paper_uav": 278.0, "meets_uav_target": False}]
    assert _targets_line(rows) == ("targets: fleet step >= 100x paper MISSED at 42 nodes (67x); "
                                   "one UAV at 352 nodes 278x (target 500x: MISSED)")
    rows[0].update(speedup_vs_paper_fleet=120.0, meets_fleet_target=True)
    rows[1].update(speedup_vs_paper_uav=600.0, meets_uav_target=True)
    assert _targets_line(rows) == ("targets: fleet step >= 100x paper met at every paper size; "
                                   "one UAV at 352 nodes 600x (target 500x: met)")
