"""`ewr mission` on its built-in default (shipped real log, paper-size scenario): every method on the
campaign's engine (physics, telemetry, the real estimator, the one sortie driver)."""

from __future__ import annotations

import json

from agent.cli.main import main
from agent.core.planners import PLANNERS
from sim_bridge.experiments.fast_mission import CLAIRVOYANT


def test_main_job_default_runs_and_writes_its_outputs(tmp_path, capsys):
    assert main(["mission", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    for m in list(PLANNERS) + [CLAIRVOYANT]:
        assert m in out
    s = json.loads((tmp_path / "summary.json").read_text())
    assert set(s["methods"]) == set(PLANNERS) | {CLAIRVOYANT}
    assert s["speedup"] == 1.0                      # physical-time replay by default
    for r in s["methods"].values():
        assert r["outcome"] in ("success", "safe_abort", "return_failure")
        assert 0 <= r["deliveries"] <= r["assigned"] == 7
    lines = (tmp_path / "margins.csv").read_text().splitlines()
    assert lines[0] == "method,uav,t_s,margin_wh" and len(lines) > 20


def test_main_job_is_deterministic(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["mission", "--out", str(a), "--methods", "EWR,Online-Replan", "--battery", "50"]) == 0
    assert main(["mission", "--out", str(b), "--methods", "EWR,Online-Replan", "--battery", "50"]) == 0
    def strip(d):  # wall-clock timings differ run to run; everything else must not
        if isinstance(d, dict):
            return {k: strip(v) for k, v in d.items() if not k.startswith("planning_ms")}
        return [strip(v) for v in d] if isinstance(d, list) else d

    sa, sb = (json.loads((p / "summary.json").read_text()) for p in (a, b))
    assert strip(sa) == strip(sb)
    assert (a / "margins.csv").read_text() == (b / "margins.csv").read_text()


def test_bad_method_and_bad_log_are_clear(tmp_path, capsys):
    assert main(["mission", "--out", str(tmp_path), "--methods", "A*"]) == 2
    assert "unknown method 'A*'" in capsys.readouterr().err
    bad = tmp_path / "w.csv"
    bad.write_text("station,valid, tmpc ,  dwpc ,  drct ,  sknt ,  mslp ,  p01m\nCLE,2010-10-23 00:51,7,1,190,x,1021,M\n")
    assert main(["mission", "--out", str(tmp_path), "--wind-log", str(bad)]) == 2
    assert "line 2: sknt 'x' is not a number" in capsys.readouterr().err
