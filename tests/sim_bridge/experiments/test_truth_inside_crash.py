"""A UAV lost on an edge counts that edge in the trial's truth-inside accounting (issue 11.7: "zero EWR
return failures in trials where the truth stayed inside the claimed set" must not count a crash on an edge
whose true wind left its claim as a trial whose truth stayed inside)."""

from __future__ import annotations

from sim_bridge.experiments.campaign import trial as T
from sim_bridge.experiments.campaign.config import load_campaign_config, trial_specs
from tests.paths import needs_shared_wind  # noqa: E402

pytestmark = needs_shared_wind   # the campaign replays the public wind logs of ../shared/data/wind


def test_a_crash_on_an_edge_is_judged_against_that_edges_claim():
    # a real campaign world (scalability, 30 customers, trial 0, the CLE storm log) where EWR loses a UAV on
    # an edge whose true wind left its claim (until the launch measured its variability first, scalability
    # 50 customers trial 6 on the GRB log was such a world; it is now a safe abort)
    cfg = load_campaign_config(None)
    ctx = T.WorkerContext.load(cfg)
    spec = next(s for s in trial_specs(cfg, ["scalability"]) if s.customers == 30 and s.trial == 0 and s.method == "EWR")
    r = T.run_trial(spec, ctx)
    assert r["log_file"].startswith("iem_asos_CLE") and r["outcome"] == "return_failure"
    assert r["edges_flown"] >= 1 and r["edges_outside"] >= 1
    assert r["truth_inside"] == 0
