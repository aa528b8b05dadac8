"""``ewr bench claim``: its variants change the model they name, and its paired table counts correctly."""

from __future__ import annotations

from bench import claim
from sim_bridge.experiments.campaign.config import load_campaign_config
from tests.paths import needs_shared_wind  # noqa: E402

pytestmark = needs_shared_wind   # the campaign replays the public wind logs of ../shared/data/wind


def test_a_claim_level_changes_the_planner_and_the_estimator_alike():
    cfg = load_campaign_config(None)
    c, m = claim.variant_config(cfg, "EWR conf 0.80")
    assert m == "EWR"
    assert c.params.planner.confidence == 0.80 and c.estimator.confidence == 0.80
    assert cfg.params.planner.confidence == 0.95 and cfg.estimator.confidence == 0.95
    r, m = claim.variant_config(cfg, "EWR rho_perp 1.0")
    assert m == "EWR" and r.params.uav.rho_perp == 1.0 and r.params.planner.confidence == 0.95
    same, m = claim.variant_config(cfg, "EWR-NoRadius")
    assert same is cfg and m == "EWR-NoRadius"


def test_summary_pairs_every_row_with_ewr():
    def row(s, f, d):
        return {"success": s, "return_failure": f, "deliveries": d, "assigned": 7}

    rows = {"EWR": {0: row(1, 0, 7), 1: row(0, 0, 3), 2: row(0, 0, 5)},
            "X": {0: row(0, 1, 4), 1: row(1, 0, 7), 2: row(1, 0, 7)}}
    ewr, x = claim.summarize(rows, ["EWR", "X"], [0, 1, 2])
    assert round(ewr["R_succ_pct"], 6) == round(100 / 3, 6) and ewr["R_fail_pct"] == 0.0
    assert "missions_gained_vs_EWR" not in ewr
    assert x["missions_gained_vs_EWR"] == 1 and x["return_failures_added_vs_EWR"] == 1
    assert round(x["deliveries_pct"], 6) == round(100 * 18 / 21, 6)


def test_unknown_variant_is_an_error(capsys):
    assert claim.main(["--variants", "EWR,EWR-Magic", "--trials", "1"]) == 2
    assert "EWR-Magic" in capsys.readouterr().err
