"""``ewr bench lambda`` and ``ewr bench refusals``: tiny runs whose output holds together, and one invariant each
(a shadow at the flown lambda decides what the flown planner decided; the trace the refusal counts are read
from leaves every outcome as the campaign's)."""

from __future__ import annotations

import json
import math

import pytest

from bench import cli, lambda_choices, refusals


def test_both_probes_are_registered():
    assert cli.BENCHES["lambda"] == "bench.lambda_choices" and cli.BENCHES["refusals"] == "bench.refusals"


def test_a_shadow_at_the_flown_lambda_decides_as_the_flown_planner(tmp_path, capsys):
    out = tmp_path / "lam.json"
    # flown at lambda 1000: in this world (main world 0, B = 100) lambda 1000 and lambda 1 choose differently
    # at one decision, so a flown planner that ignored --base-lambda would fail the vs-flown check below
    assert lambda_choices.main(["--trials", "1", "--budgets", "100", "--lambdas", "1,1000", "--base-lambda", "1000",
                                "--json", str(out)]) == 0
    assert "forward" in capsys.readouterr().out
    with open(out) as fh:
        s = json.load(fh)
    assert s["reference_lambda"] == 0.0 and [p["lambda"] for p in s["per_lambda"]] == [0.0, 1.0, 1000.0]
    assert 0 < s["forward"] <= s["decisions"] == len(s["decisions_records"])
    assert s["forward_chose_direct"] <= s["forward_direct_edge_exists"] <= s["forward"]
    assert sum(s["planned_hops"].values()) == s["forward"]
    by = {p["lambda"]: p for p in s["per_lambda"]}
    assert by[1000.0]["edge_differs_vs_flown"] == 0              # same state, same lambda: same choice
    assert by[0.0]["forward_edge_differs_vs_reference"] == 0
    for p in s["per_lambda"]:
        assert p["forward_edge_differs_vs_reference"] <= p["any_edge_differs_vs_reference"] <= s["decisions"]


def test_refusal_counts_fit_the_sorties_and_the_trace_changes_no_outcome(tmp_path, capsys):
    from agent.core.scenario import paper_size
    from sim_bridge.experiments.campaign.config import TrialSpec
    from sim_bridge.experiments.campaign.trial import run_trial

    out = tmp_path / "ref.json"
    assert refusals.main(["--sizes", "10:2", "--json", str(out)]) == 0
    assert "refused at launch" in capsys.readouterr().out
    with open(out) as fh:
        s = json.load(fh)
    assert [(r["method"], r["customers"], r["trials"]) for r in s["rows"]] == [("EWR", 10, 2),
                                                                             ("Clairvoyant-EWR", 10, 2)]
    for r in s["rows"]:
        assert 0 <= r["refused"] <= r["launch_decisions"] <= r["sorties"]
        assert 0 <= r["deliveries"] <= r["sorties"] and 0.0 <= r["p_sortie"] <= 1.0
        assert math.isclose(r["p_pow_n"], r["p_sortie"] ** r["parcels_per_mission"])
        cells = s["refusal_by_true_wind"][r["method"]]
        assert sum(c["launches"] for c in cells) == r["launch_decisions"]
        assert sum(c["refused"] for c in cells) == r["refused"]
    cfg, ctx = refusals._W["cfg"], refusals._W["ctx"]
    for m in s["missions"]:
        spec = TrialSpec("scalability", m["method"], cfg.scalability.budget_pct, math.nan, m["size"],
                         paper_size(m["size"])[0], m["trial"])
        row = run_trial(spec, ctx)
        assert (row["outcome"], row["deliveries"], row["sorties"]) == (m["outcome"], m["deliveries"], m["sorties"])


@pytest.mark.parametrize("bad", ["10", "10:0", "a:b", ""])
def test_bad_sizes_are_errors_naming_the_item(bad, capsys):
    assert refusals.main(["--sizes", bad]) == 2
    assert "--sizes" in capsys.readouterr().err


def test_bad_lambdas_are_an_error(capsys):
    assert lambda_choices.main(["--lambdas", "0,x"]) == 2
    assert "--lambdas" in capsys.readouterr().err
