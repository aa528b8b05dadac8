"""`ewr campaign`: output schema, pairing, --jobs invariance, interruption and --resume, config errors.

A tiny campaign (two methods, two trials, small sizes) keeps the whole file well under a minute.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pytest

from agent.cli.main import main
from sim_bridge.experiments import campaign as cp
from tests.paths import needs_shared_wind  # noqa: E402

pytestmark = needs_shared_wind   # the campaign replays the public wind logs of ../shared/data/wind

TINY = """
[campaign]
trials = 2
methods = ["EWR", "Online-Replan"]
budgets_pct = [100.0, 50.0]

[lambda_sensitivity]
values = [0.0, 2.0]
trials = 1
budgets_pct = [100.0]

[scalability]
sizes = [10, 20]
trials = 1

[real_log]
methods = ["Online-Replan", "EWR"]
"""

TIMING = set(cp.TIMING_COLUMNS)
WORLD = ("scenario_seed", "wind_seed", "log", "start_offset_h", "autopilot", "nodes", "edges")


def _cfg(tmp_path: Path, text: str = TINY, name: str = "tiny.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def _rows(out: Path) -> list[dict]:
    with (out / "trials.csv").open() as fh:
        return list(csv.DictReader(fh))


def _strip(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory):
    """The same tiny campaign with --jobs 1 (with figures) and --jobs 2 (without)."""
    base = tmp_path_factory.mktemp("campaign")
    cfg = _cfg(base)
    a, b = base / "jobs1", base / "jobs2"
    assert main(["campaign", "--config", str(cfg), "--out", str(a), "--jobs", "1", "--quiet"]) == 0
    assert main(["campaign", "--config", str(cfg), "--out", str(b), "--jobs", "2", "--quiet", "--no-figures"]) == 0
    return a, b


def test_outputs_and_schema(tiny_runs):
    out, _ = tiny_runs
    rows = _rows(out)
    assert list(rows[0]) == list(cp.CSV_COLUMNS)
    exps = {r["experiment"] for r in rows}
    assert exps == {"main", "lambda", "scalability"}
    assert len([r for r in rows if r["experiment"] == "main"]) == 2 * 2 * 2
    assert len([r for r in rows if r["experiment"] == "lambda"]) == 2
    assert {(r["customers"], r["uavs"], r["nodes"], r["edges"]) for r in rows if r["experiment"] == "scalability"} \
        == {("10", "2", "42", "186"), ("20", "4", "78", "412")}
    for r in rows:
        assert r["outcome"] in ("success", "safe_abort", "return_failure")
        assert int(r["success"]) + int(r["return_failure"]) + int(r["safe_abort"]) == 1
        assert 0 <= int(r["deliveries"]) <= int(r["assigned"])
        assert r["m_min_wh"] == "" or float(r["m_min_wh"]) >= -100.0 - 1e-9
        assert float(r["planning_ms_mean"]) > 0
    # the results store holds exactly the same trials, once each
    stored = cp.read_store(out)
    assert sorted(stored) == sorted(r["key"] for r in rows)
    with cp.ResultStore(out / cp.STORE) as st:
        assert st.count() == len(rows)

    s = json.loads((out / "summary.json").read_text())
    assert set(s["main"]) == {"B=100", "B=50"}
    for bk in ("B=100", "B=50"):
        assert set(s["main"][bk]) == {"EWR", "Online-Replan"}
        for a in s["main"][bk].values():
            for k in ("R_succ", "R_fail", "safe_abort", "M_min_mean", "M_min_std", "planning_ms_mean", "trials"):
                assert k in a
            assert a["trials"] == 2
            assert math.isclose(a["R_succ"] + a["R_fail"] + a["safe_abort"], 100.0)
    assert set(s["lambda"]["B=100"]) == {"0", "2"}
    assert [r["customers"] for r in s["scalability"]] == [10, 20]
    assert set(s["real_log"]["all_logs"]) == {"Online-Replan", "EWR"}
    t = s["targets"]
    assert t["method"] == "EWR" and isinstance(t["all_pass"], bool)
    for bk in ("B=100", "B=50"):
        res = t["budgets"][bk]
        assert set(res["pass"]) == {"lowest_R_fail", "highest_M_min", "R_succ_within_tolerance", "all"}
        assert 0.0 <= res["R_fail"]["Online-Replan"]["p"] <= 1.0
        assert 0.0 <= res["M_min"]["Online-Replan"]["p"] <= 1.0
    run = s["run"]
    assert run["trials_total"] == 12 and run["trials_run_now"] == 12 and run["trials_per_s"] > 0
    assert "Hz" in run["fidelity"]
    md = (out / "tables.md").read_text()
    for needle in ("Main comparison, B=100", "real-world wind-log replay", "76.9 ± 3.1", "Scalability",
                   "Lambda sensitivity", "Targets"):
        assert needle in md
    for png in ("success_rate.png", "return_safety.png", "lambda_sensitivity.png", "scalability.png",
                "routing_snapshots.png"):
        assert (out / png).stat().st_size > 10_000, png
        assert png in s["figures"]


def test_trials_are_paired_across_methods_and_budgets(tiny_runs):
    rows = _rows(tiny_runs[0])
    main_rows = [r for r in rows if r["experiment"] == "main"]
    by_trial: dict[str, set] = {}
    for r in main_rows:
        by_trial.setdefault(r["trial"], set()).add(tuple(r[k] for k in WORLD))
    assert set(by_trial) == {"0", "1"}
    assert all(len(worlds) == 1 for worlds in by_trial.values())       # one world per trial index
    assert by_trial["0"] != by_trial["1"]                               # and different worlds per trial
    assert {r["log"] for r in main_rows} == {"CLE", "GRB"}              # logs rotate with the trial index
    lam = [r for r in rows if r["experiment"] == "lambda"]
    assert {tuple(r[k] for k in WORLD) for r in lam} == by_trial["0"]   # lambda reuses main world 0


def test_results_do_not_depend_on_jobs(tiny_runs):
    a, b = tiny_runs
    assert _strip(_rows(a)) == _strip(_rows(b))


def test_interrupt_keeps_finished_trials_and_resume_skips_them(tmp_path, monkeypatch):
    cfg_path = _cfg(tmp_path, TINY + "\n[snapshots]\nenabled = false\n")
    cfg = cp.with_trials(cp.load_campaign_config(cfg_path), 1)
    out = tmp_path / "run"
    real = cp.trial.run_trial
    calls = {"n": 0}

    def flaky(spec):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt     # Ctrl-C during the third trial
        return real(spec)

    monkeypatch.setattr(cp.trial, "run_trial", flaky)
    with pytest.raises(KeyboardInterrupt):
        cp.run_campaign(cfg, out, jobs=1, experiments=("main",), progress=False, figures=False)
    kept = cp.read_store(out)
    assert len(kept) == 2                                   # both finished trials survived
    assert len(_rows(out)) == 2                             # and the CSV was written from them
    monkeypatch.setattr(cp.trial, "run_trial", real)

    s = cp.run_campaign(cfg, out, jobs=1, resume=True, experiments=("main",), progress=False, figures=False)
    assert s["run"]["trials_resumed"] == 2 and s["run"]["trials_run_now"] == 2
    after = cp.read_store(out)
    for k, r in kept.items():
        assert after[k] == r                                # untouched: not redone (wall_s identical)

    # resume with more trials: only the new ones run
    s = cp.run_campaign(cp.with_trials(cfg, 2), out, jobs=2, resume=True, experiments=("main",), progress=False,
                        figures=False)
    assert s["run"]["trials_resumed"] == 4 and s["run"]["trials_run_now"] == 4
    assert len(_rows(out)) == 8
    final = cp.read_store(out)
    for k, r in after.items():
        assert final[k] == r


def test_cli_resume_and_refusals(tmp_path, capsys):
    cfg = _cfg(tmp_path, TINY.replace('methods = ["EWR", "Online-Replan"]', 'methods = ["Online-Replan"]'))
    out = tmp_path / "cli"
    args = ["campaign", "--config", str(cfg), "--out", str(out), "--jobs", "1", "--quiet", "--no-figures",
            "--only", "main"]
    assert main(args + ["--trials", "1"]) == 0
    first = cp.read_store(out)
    assert len(first) == 2
    capsys.readouterr()
    assert main(args + ["--trials", "1"]) == 2                       # refuses to overwrite without --resume
    assert "--resume" in capsys.readouterr().err
    assert main(args + ["--trials", "2", "--resume"]) == 0
    assert "2 resumed" in capsys.readouterr().out
    final = cp.read_store(out)
    assert len(final) == 4 and all(final[k] == v for k, v in first.items())
    # a changed world (seed) cannot be resumed into the same directory
    cfg2 = _cfg(tmp_path, "[campaign]\nseed = 7\n" + TINY.split("\n", 2)[2], name="seed7.toml")
    assert main(["campaign", "--config", str(cfg2), "--out", str(out), "--resume", "--quiet", "--only", "main"]) == 2
    assert "different configuration" in capsys.readouterr().err


@pytest.mark.parametrize("text, needles", [
    ("[campaign]\ntrails = 3\n", ("[campaign]", "trails", "trials")),
    ("[campaign]\nmethods = [\"EWR\", \"A*\"]\n", ("[campaign]", "methods", "A*")),
    ("[fidelity]\nphysics_hz = 0.0\n", ("[fidelity]", "physics_hz")),
    ("[lambda_sensitivity]\nvalues = [-1.0]\n", ("[lambda_sensitivity]", "values")),
    ("[wind]\nlogs = [\"data/wind/nope.csv\"]\n", ("[wind]", "logs[0]", "nope.csv")),
    ("[scalability]\nsizes = \"big\"\n", ("[scalability]", "sizes")),
    ("[campain]\n", ("campain", "campaign")),
])
def test_bad_config_names_the_key(tmp_path, capsys, text, needles):
    cfg = _cfg(tmp_path, text, "bad.toml")
    assert main(["campaign", "--config", str(cfg), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "bad.toml" in err
    for n in needles:
        assert n in err, (n, err)
