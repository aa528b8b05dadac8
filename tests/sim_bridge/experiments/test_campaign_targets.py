"""Issue 11's targets in summary.json and tables.md: present, well-typed, consistent with the trial rows.

A tiny main-only campaign (EWR, one baseline, the clairvoyant reference row; two budgets, two trials) is
run once; every stated figure is recomputed here from trials.csv (not hard-coded). A synthetic-row test
shows the statements can fail (a return failure with the truth inside, a baseline EWR does not beat).
"""

from __future__ import annotations

import csv
import json
import math
import types

import pytest
from scipy.stats import binomtest

from agent.cli.main import main
from sim_bridge.experiments.campaign.stats import issue_targets
from sim_bridge.experiments.fast_mission import CLAIRVOYANT

TINY = """
[campaign]
trials = 2
methods = ["EWR", "Online-Replan", "Clairvoyant-EWR"]
budgets_pct = [100.0, 50.0]
"""


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    base = tmp_path_factory.mktemp("targets")
    cfg = base / "tiny.toml"
    cfg.write_text(TINY)
    out = base / "out"
    assert main(["campaign", "--config", str(cfg), "--out", str(out), "--only", "main", "--jobs", "1",
                 "--quiet", "--no-figures"]) == 0
    with (out / "trials.csv").open() as fh:
        rows = [r for r in csv.DictReader(fh) if r["experiment"] == "main"]
    return json.loads((out / "summary.json").read_text()), rows, (out / "tables.md").read_text()


def _by(rows, budget):
    by: dict = {}
    for r in rows:
        if float(r["budget_pct"]) == budget:
            by.setdefault(r["method"], {})[r["trial"]] = r
    return by


def test_trial_rows_record_whether_the_truth_stayed_inside(run):
    _, rows, _ = run
    for r in rows:
        flown, outside = int(r["edges_flown"]), int(r["edges_outside"])
        assert 0 <= outside <= flown
        assert int(r["truth_inside"]) == int(outside == 0)
    ewr = [r for r in rows if r["method"] == "EWR"]
    assert sum(int(r["edges_flown"]) for r in ewr) > 0        # the check saw flown edges
    # the clairvoyant row claims eps = 0: its decision-time truth is not the truth of the later flight
    clair = [r for r in rows if r["method"] == CLAIRVOYANT and int(r["edges_flown"]) > 0]
    assert all(int(r["edges_outside"]) > 0 for r in clair)


def test_targets_block_is_typed_and_consistent_with_the_rows(run):
    s, rows, md = run
    t = s["targets"]["issue11"]
    assert t["method"] == "EWR" and t["baselines_exclude"] == [CLAIRVOYANT] and isinstance(t["all_met"], bool)
    assert set(t["budgets"]) == {"B=100", "B=50"}
    for bk, res in t["budgets"].items():
        b = float(bk[2:])
        by = _by(rows, b)
        table = s["main"][bk]
        assert res["trials"] == 2 and res["trials_at_stated_size"] is False
        assert res["ewr"] == {"R_fail": table["EWR"]["R_fail"], "R_succ": table["EWR"]["R_succ"]}
        assert set(res["baselines"]) == {"Online-Replan"}                  # the reference row is no baseline
        assert res["best_baseline"]["method"] == "Online-Replan"
        assert res["best_baseline"]["R_succ"] == table["Online-Replan"]["R_succ"]
        assert res["best_baseline"]["R_fail"] == table["Online-Replan"]["R_fail"]
        # the paired exact McNemar p, recomputed from the rows
        a = [int(by["EWR"][k]["return_failure"]) for k in sorted(by["EWR"])]
        o = [int(by["Online-Replan"][k]["return_failure"]) for k in sorted(by["EWR"])]
        n01 = sum(x and not y for x, y in zip(a, o))
        n10 = sum(y and not x for x, y in zip(a, o))
        p = binomtest(n01, n01 + n10, 0.5, alternative="less").pvalue if n01 + n10 else 1.0
        assert math.isclose(res["r_fail_p"]["Online-Replan"], p)
        assert isinstance(res["r_fail_lowest_p_lt_0_01"]["Online-Replan"], bool)
        assert res["r_fail_lowest_p_lt_0_01"]["Online-Replan"] == (
            table["EWR"]["R_fail"] < table["Online-Replan"]["R_fail"] and p < 0.01)
        assert res["r_succ_within_3_of_best"] == (table["EWR"]["R_succ"] >= table["Online-Replan"]["R_succ"] - 3.0)
        assert res["clairvoyant_R_succ"] == table[CLAIRVOYANT]["R_succ"]
        if b == 100.0:
            assert res["r_succ_ge_clairvoyant_minus_8"] == (table["EWR"]["R_succ"] >= table[CLAIRVOYANT]["R_succ"] - 8)
        else:
            assert res["r_succ_ge_clairvoyant_minus_8"] is None
        inside = [r for r in by["EWR"].values() if r["truth_inside"] == "1"]
        assert res["ewr_trials_truth_inside"] == len(inside)
        assert res["ewr_return_failures_truth_inside"] == sum(int(r["return_failure"]) for r in inside)
        # two paired trials can never reach p < 0.01: the statement is honestly not met
        assert res["all_met"] is False
    assert "## Issue 11 targets" in md
    for bk in ("B=100", "B=50"):
        assert f"### {bk}: 2 paired trials (fewer than the stated 100)" in md
    assert "lowest R_fail vs Online-Replan" in md and "truth stayed inside the claimed set" in md


def _cfg(methods=("EWR", "Online-Replan", CLAIRVOYANT), budgets=(100.0,)):
    return types.SimpleNamespace(targets=types.SimpleNamespace(method="EWR"),
                                 campaign=types.SimpleNamespace(methods=methods, budgets_pct=budgets))


def _row(method, trial, outcome, inside=1, budget=100.0):
    return {"method": method, "trial": trial, "budget_pct": budget, "success": int(outcome == "s"),
            "return_failure": int(outcome == "f"), "safe_abort": int(outcome == "a"), "m_min_wh": 1.0,
            "planning_ms_mean": 1.0, "deliveries": 1, "assigned": 1, "energy_used_wh": 1.0, "est_err_m_s": 0.1,
            "truth_inside": inside}


def test_the_statements_can_fail_and_pass():
    n = 14
    # EWR succeeds everywhere, the baseline fails the first 12: p = 0.5**12 < 0.01; the clairvoyant row is
    # far worse and must not count as a baseline
    rows = [_row("EWR", k, "s") for k in range(n)]
    rows += [_row("Online-Replan", k, "f" if k < 12 else "s") for k in range(n)]
    rows += [_row(CLAIRVOYANT, k, "f") for k in range(n)]
    res = issue_targets(_cfg(), rows)["budgets"]["B=100"]
    assert set(res["r_fail_lowest_p_lt_0_01"]) == {"Online-Replan"}
    assert res["r_fail_lowest_p_lt_0_01"]["Online-Replan"] is True and res["r_fail_p"]["Online-Replan"] < 0.01
    assert res["r_succ_within_3_of_best"] is True and res["r_succ_ge_clairvoyant_minus_8"] is True
    assert res["ewr_return_failures_truth_inside"] == 0 and res["all_met"] is True
    # one EWR return failure with the truth inside the claim: that target fails (and so does the whole)
    rows[0] = _row("EWR", 0, "f", inside=1)
    res = issue_targets(_cfg(), rows)["budgets"]["B=100"]
    assert res["ewr_return_failures_truth_inside"] == 1 and res["all_met"] is False
    # ... the same failure with the truth outside the claim is not counted against the certificate
    rows[0] = _row("EWR", 0, "f", inside=0)
    res = issue_targets(_cfg(), rows)["budgets"]["B=100"]
    assert res["ewr_return_failures_truth_inside"] == 0 and res["ewr_trials_truth_inside"] == n - 1
    # too few discordant pairs: not significant; a baseline succeeding 4 points more: R_succ target fails
    rows = [_row("EWR", k, "s" if k < 23 else "a") for k in range(25)]      # 92 % vs 96 %
    rows += [_row("Online-Replan", k, "f" if k == 0 else "s") for k in range(25)]
    res = issue_targets(_cfg(methods=("EWR", "Online-Replan")), rows)["budgets"]["B=100"]
    assert res["r_fail_lowest_p_lt_0_01"]["Online-Replan"] is False and res["r_fail_p"]["Online-Replan"] == 0.5
    assert res["r_succ_within_3_of_best"] is False and res["r_succ_ge_clairvoyant_minus_8"] is None
    # rows that predate the truth_inside record: unknown, never counted as met
    for r in rows:
        r.pop("truth_inside")
    res = issue_targets(_cfg(methods=("EWR", "Online-Replan")), rows)["budgets"]["B=100"]
    assert res["ewr_return_failures_truth_inside"] is None and res["all_met"] is False
