"""Sweeps as data: a ``--sweep`` file names the grid (log globs, methods, budgets, lambda, sizes, trials per
cell); trials are paired along every axis; the report gives one table with paired CIs and one figure per
axis; bad sweep files are errors naming file, section and key. Small: 16 trials of 4-6 customers."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from agent.cli.main import main
from sim_bridge.experiments import campaign as cp
from tests.paths import needs_shared_wind  # noqa: E402

pytestmark = needs_shared_wind   # the campaign replays the public wind logs of ../shared/data/wind

BASE = """
[campaign]
trials = 1
methods = ["EWR"]
budgets_pct = [100.0]
customers = 6

[snapshots]
enabled = false
"""

SWEEP = """
[sweep]
logs = ["../shared/data/wind/iem_asos_[CG]*_storm.csv"]    # CLE and GRB
methods = ["EWR", "Online-Replan"]
budgets_pct = [100.0]
sizes = [4, 6]
trials = 2
confidence = 0.9
bootstrap_samples = 500
"""


@pytest.fixture(scope="module")
def sweep_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("sweep")
    (d / "base.toml").write_text(BASE)
    (d / "grid.toml").write_text(SWEEP)
    out = d / "out"
    assert main(["campaign", "--config", str(d / "base.toml"), "--sweep", str(d / "grid.toml"), "--out", str(out),
                 "--only", "sweep", "--jobs", "2", "--quiet"]) == 0
    with (out / "trials.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    return out, rows, json.loads((out / "summary.json").read_text())


def test_grid_is_every_cell_and_paired_on_every_axis(sweep_run):
    _, rows, s = sweep_run
    assert len(rows) == 2 * 2 * 2 * 2 and {r["experiment"] for r in rows} == {"sweep"}
    assert {r["log_file"] for r in rows} == {"iem_asos_CLE_2010-10-23_28_storm.csv",
                                             "iem_asos_GRB_2010-10-23_28_storm.csv"}
    assert all(r["key"].endswith("|" + r["log_file"]) for r in rows)
    assert {(r["customers"], r["uavs"]) for r in rows} == {("4", "1"), ("6", "1")}
    for i in ("0", "1"):    # trial i: one world draw in every cell (the offset scales with each log's span)
        worlds = {(r["scenario_seed"], r["wind_seed"], r["autopilot"]) for r in rows if r["trial"] == i}
        assert len(worlds) == 1
    assert len({r["scenario_seed"] for r in rows}) == 2
    assert s["sweep"]["cells"] == 8 and s["sweep"]["trials_per_cell"] == 2
    assert set(s["sweep"]["axes"]) == {"log", "method", "customers"}
    fixed = s["sweep"]["fixed"]
    assert set(fixed) == {"budget_pct", "lambda"} and fixed["budget_pct"] == 100.0
    assert s["main"] == {} and "targets" in s


def test_axis_differences_are_the_paired_means_with_their_ci(sweep_run):
    _, rows, s = sweep_run
    ax = s["sweep"]["axes"]["method"]
    assert ax["reference"] == "EWR" and [e["value"] for e in ax["values"]] == ["EWR", "Online-Replan"]
    other = ax["values"][1]
    by = {(r["method"], r["log_file"], r["customers"], r["trial"]): r for r in rows}
    d_succ = [int(by[("Online-Replan", lg, n, t)]["success"]) - int(by[("EWR", lg, n, t)]["success"])
              for (m, lg, n, t) in by if m == "EWR"]
    assert other["paired_n"] == 8 and other["trials"] == 8
    assert other["d_R_succ_pts"]["mean"] == pytest.approx(100.0 * np.mean(d_succ))
    d_m = [float(by[("Online-Replan", lg, n, t)]["m_min_wh"]) - float(by[("EWR", lg, n, t)]["m_min_wh"])
           for (m, lg, n, t) in by if m == "EWR" and by[("EWR", lg, n, t)]["m_min_wh"] != ""
           and by[("Online-Replan", lg, n, t)]["m_min_wh"] != ""]
    assert other["d_M_min_wh"]["n"] == len(d_m)
    assert other["d_M_min_wh"]["mean"] == pytest.approx(np.mean(d_m), abs=1e-6)
    for k in ("d_R_succ_pts", "d_R_fail_pts", "d_M_min_wh"):
        lo, hi = other[k]["ci"]
        assert lo <= other[k]["mean"] <= hi
    assert "d_R_succ_pts" not in ax["values"][0]                       # the reference has no difference


def test_report_has_a_table_and_a_figure_per_axis(sweep_run):
    out, _, s = sweep_run
    md = (out / "tables.md").read_text()
    for axis in ("log", "method", "customers"):
        assert f"### Sweep axis `{axis}`" in md
        png = out / f"sweep_{axis}.png"
        assert png.stat().st_size > 10_000 and png.name in s["figures"]
    assert "90 % paired-bootstrap CI" in md
    assert "Main comparison" not in md


def test_sweep_in_the_campaign_config_and_resume_grows_the_grid(tmp_path):
    cfg_p = tmp_path / "c.toml"
    cfg_p.write_text(BASE + SWEEP.replace('sizes = [4, 6]', 'sizes = [4]').replace("trials = 2", "trials = 1")
                     .replace("[sweep]", "[sweep]\nenabled = true"))
    cfg = cp.load_campaign_config(cfg_p)
    out = tmp_path / "o"
    s = cp.run_campaign(cfg, out, experiments=("sweep",), progress=False, figures=False)
    assert s["run"]["trials_run_now"] == 4
    grown = cp.with_sweep(cfg, _write(tmp_path / "g.toml", SWEEP.replace("sizes = [4, 6]", "sizes = [4]")))
    s = cp.run_campaign(grown, out, resume=True, experiments=("sweep",), progress=False, figures=False)
    assert s["run"]["trials_resumed"] == 4 and s["run"]["trials_run_now"] == 4      # only the new trials


def _write(p: Path, text: str) -> Path:
    p.write_text(text)
    return p


@pytest.mark.parametrize("text, needles", [
    ('[sweep]\nlogs = ["data/wind/nothing_*.csv"]\n', ("grid.toml", "[sweep] logs[0]", "nothing_*.csv")),
    ('[sweep]\nmethods = ["EWR", "A*"]\n', ("grid.toml", "[sweep]", "methods", "A*")),
    ('[sweep]\ntrails = 3\n', ("grid.toml", "[sweep]", "trails", "trials")),
    ('[sweep]\nconfidence = 1.5\n', ("grid.toml", "[sweep]", "confidence")),
    ('[campaign]\ntrials = 3\n', ("grid.toml", "[campaign]", "only [sweep]")),
    ('# nothing here\n', ("grid.toml", "no [sweep] section")),
])
def test_bad_sweep_file_names_the_key(tmp_path, capsys, text, needles):
    (tmp_path / "base.toml").write_text(BASE)
    (tmp_path / "grid.toml").write_text(text)
    assert main(["campaign", "--config", str(tmp_path / "base.toml"), "--sweep", str(tmp_path / "grid.toml"),
                 "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err
    for n in needles:
        assert n in err, (n, err)
