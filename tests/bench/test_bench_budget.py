"""``ewr bench budget``: the refusal tally takes each sortie's first decision that did not fly on, by its check."""

from __future__ import annotations

import re

from bench.budget import main, refusals


def _d(uav, sortie, check, t):
    return {"uav": uav, "sortie": sortie, "t_s": t, "e_rem_wh": 90.0, "true_ne": [3.0, 4.0],
            "terms": {"check": check, "wind": {"eps_shared_m_s": 1.0}}}


def test_the_first_refusal_of_each_sortie_by_its_check():
    trace = [_d(0, 0, "admissible", 0.0), _d(0, 0, "lookahead", 2.0), _d(0, 0, "margin", 4.0),
             _d(0, 1, "returning", 5.0), _d(1, 0, "filter", 1.0)]
    got = refusals(trace)
    assert [(x["uav"], x["sortie"], x["check"], x["t_s"]) for x in got] == [(0, 0, "lookahead", 2.0),
                                                                            (1, 0, "filter", 1.0)]
    assert got[0]["true_speed_m_s"] == 5.0


def test_one_campaign_trial_runs(capsys):
    assert main(["--config", "configs/paper.toml", "--trials", "1", "--methods", "EWR"]) == 0
    out = capsys.readouterr().out
    assert re.search(r"EWR +[SFa] +R_succ +(0\.0|100\.0) % +R_fail +(0\.0|100\.0) %", out), out
    assert "EWR refusals (first per sortie):" in out
    assert main(["--trials", "0"]) == 2
