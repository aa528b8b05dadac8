"""Campaign engines and the results store: a real Dask LocalCluster (two worker processes on 127.0.0.1) gives
the local engine's rows trial for trial, resumes a store another engine started without duplicating a row,
and loses nothing when a worker process is killed mid-run; the SQLite store; the progress line.

Small on purpose: 6-customer scenarios, one budget, two methods, three paired trials (about 0.2 s each).
"""

from __future__ import annotations

import csv
import io
import json
import os
import signal
import sqlite3
import time
from pathlib import Path

import pytest

from agent.core.errors import ConfigError
from sim_bridge.experiments import campaign as cp
from tests.paths import needs_shared_wind  # noqa: E402

pytestmark = needs_shared_wind   # the campaign replays the public wind logs of ../shared/data/wind

SMALL = """
[campaign]
trials = 3
methods = ["EWR", "Online-Replan"]
budgets_pct = [100.0]
customers = 6

[snapshots]
enabled = false
"""

TIMING = set(cp.TIMING_COLUMNS)


def _cfg(tmp_path: Path):
    p = tmp_path / "small.toml"
    p.write_text(SMALL)
    return cp.load_campaign_config(p)


def _csv(out: Path) -> list[dict]:
    with (out / "trials.csv").open() as fh:
        return [{k: v for k, v in r.items() if k not in TIMING} for r in csv.DictReader(fh)]


def test_dask_resumes_a_local_store_and_survives_a_killed_worker(tmp_path):
    cfg = _cfg(tmp_path)
    ref = tmp_path / "local"
    s_ref = cp.run_campaign(cfg, ref, jobs=1, experiments=("main",), progress=False, figures=False)
    assert s_ref["run"]["trials_run_now"] == 6
    local_rows = cp.read_store(ref)

    # another run's store, pre-populated with two finished trials (as if that run had been killed)
    out = tmp_path / "dask"
    out.mkdir()
    pre = sorted(local_rows)[:2]
    with cp.ResultStore(out / cp.STORE) as st:
        st.set_meta("fingerprint", cfg.fingerprint())
        for k in pre:
            assert st.append(cfg.fingerprint(), local_rows[k], "local")
        assert not st.append(cfg.fingerprint(), local_rows[pre[0]], "local")   # never twice

    eng = cp.DaskEngine(workers=2)
    real_run = eng.run
    killed: list[int] = []

    def run_and_kill_one_worker(specs, on_row):
        def hook(row):
            on_row(row)
            if not killed:                      # after the first row: SIGKILL one worker process
                pids = eng.client.run(os.getpid)
                assert len(pids) == 2
                pid = sorted(pids.values())[0]
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
        real_run(specs, hook)

    eng.run = run_and_kill_one_worker
    s = cp.run_campaign(cfg, out, resume=True, experiments=("main",), progress=False, figures=False, engine=eng)
    assert killed and eng.client is None                                # the engine closed its cluster
    assert s["run"]["trials_resumed"] == 2 and s["run"]["trials_run_now"] == 4
    assert s["run"]["engine"].startswith("dask engine, LocalCluster of 2")
    assert _csv(out) == _csv(ref)                                        # trial for trial, timing aside
    with cp.ResultStore(out / cp.STORE) as st:
        assert st.count() == 6 and st.count(cfg.fingerprint()) == 6       # no duplicates
        engines = dict(st.db.execute("SELECT key, engine FROM trials").fetchall())
    assert {engines[k] for k in pre} == {"local"}
    assert {v for k, v in engines.items() if k not in pre} == {"dask"}
    stored = cp.read_store(out)
    for k in pre:
        assert stored[k] == local_rows[k]                                # resumed rows untouched

    def untimed(summary):
        return {m: {k: v for k, v in a.items() if not k.startswith("planning_ms")}
                for m, a in summary["main"]["B=100"].items()}

    assert untimed(s) == untimed(s_ref)                                  # the summary, from the store


def test_dask_a_worker_restarted_after_a_crash_gets_the_campaign_context(tmp_path):
    """The context reaches workers in a plugin, not as scattered data: the only worker that started with the
    campaign is killed before any trial runs and its replacement still runs every trial (scattered data is
    lost with the worker holding it, dask/distributed#3149: this is the run that failed in CI)."""
    cfg = _cfg(tmp_path)
    ref = tmp_path / "local"
    cp.run_campaign(cfg, ref, jobs=1, experiments=("main",), progress=False, figures=False)
    eng = cp.DaskEngine(workers=1)
    real_run = eng.run

    def kill_then_run(specs, on_row):
        (pid,) = eng.client.run(os.getpid).values()
        os.kill(pid, signal.SIGKILL)
        for _ in range(300):                                  # bounded: the nanny restarts it within seconds
            try:
                pids = set(eng.client.run(os.getpid).values())
            except Exception:  # noqa: BLE001 - the worker is gone for a moment
                pids = set()
            if pids and pid not in pids:
                break
            time.sleep(0.1)
        else:
            pytest.fail("the nanny did not restart the killed worker within 30 s")
        real_run(specs, on_row)

    eng.run = kill_then_run
    out = tmp_path / "dask"
    s = cp.run_campaign(cfg, out, experiments=("main",), progress=False, figures=False, engine=eng)
    assert s["run"]["trials_run_now"] == 6
    assert _csv(out) == _csv(ref)


def test_dask_batches_trials_per_task_with_the_same_rows(tmp_path):
    cfg = _cfg(tmp_path)
    ref = tmp_path / "local"
    cp.run_campaign(cfg, ref, jobs=1, experiments=("main",), progress=False, figures=False)
    eng = cp.DaskEngine(workers=1, batch=3)
    real_open, submitted = eng.open, []

    def open_and_count(ctx):
        real_open(ctx)
        real_submit = eng.client.submit

        def submit(fn, *a, **kw):
            submitted.append(len(a[1]))
            return real_submit(fn, *a, **kw)
        eng.client.submit = submit

    eng.open = open_and_count
    out = tmp_path / "dask"
    s = cp.run_campaign(cfg, out, experiments=("main",), progress=False, figures=False, engine=eng)
    assert submitted == [3, 3] and s["run"]["trials_run_now"] == 6      # 6 trials in 2 tasks
    assert _csv(out) == _csv(ref)
    with pytest.raises(ConfigError, match="--batch"):
        cp.DaskEngine(batch=0)


def test_bench_projection_pays_the_scheduler_once_per_batch():
    from bench.campaign import project

    one = project(100_000, 0.1, 0.0, 1.0, 0.0085, workers=(32,), batch=1)["32"]
    eight = project(100_000, 0.1, 0.0, 1.0, 0.0085, workers=(32,), batch=8)["32"]
    assert one == pytest.approx(850.0) and eight == pytest.approx(100_000 * 0.1 / 32)


def test_store_is_wal_keyed_and_rejects_foreign_files(tmp_path):
    p = tmp_path / cp.STORE
    with cp.ResultStore(p) as st:
        assert st.db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        row = {"key": "main|EWR|100|-|6|1|0", "experiment": "main", "success": 1}
        assert st.append("fp1", row) and not st.append("fp1", row)
        assert st.append("fp2", row)                                     # another configuration's trial
        assert st.count() == 2 and st.keys("fp1") == {row["key"]} and st.rows("fp2")[row["key"]] == row
    # a second connection reads what the first committed (the rows are durable at append)
    con = sqlite3.connect(str(p))
    assert con.execute("SELECT COUNT(*) FROM trials").fetchone()[0] == 2
    con.close()
    bad = tmp_path / "not_a_store.sqlite"
    bad.write_text("hello, I am not SQLite" * 100)
    with pytest.raises(ConfigError, match="not_a_store.sqlite"):
        cp.ResultStore(bad)


def test_resume_refuses_another_configuration_and_fresh_run_refuses_a_store(tmp_path):
    cfg = _cfg(tmp_path)
    out = tmp_path / "o"
    out.mkdir()
    with cp.ResultStore(out / cp.STORE) as st:
        st.set_meta("fingerprint", "0123456789abcdef")
        st.append("0123456789abcdef", {"key": "k", "experiment": "main"})
    with pytest.raises(ConfigError, match="different configuration"):
        cp.run_campaign(cfg, out, resume=True, experiments=("main",), progress=False, figures=False)
    with pytest.raises(ConfigError, match="--resume"):
        cp.run_campaign(cfg, out, experiments=("main",), progress=False, figures=False)


def test_engine_options_are_checked():
    with pytest.raises(ConfigError, match="--engine"):
        cp.make_engine("spark")
    with pytest.raises(ConfigError, match="--scheduler"):
        cp.make_engine("local", scheduler="tcp://127.0.0.1:8786")
    with pytest.raises(ConfigError, match="--scheduler"):
        cp.make_engine("dask", scheduler="127.0.0.1:8786")
    with pytest.raises(ConfigError, match="--workers"):
        cp.make_engine("dask", workers=0)


def test_progress_shows_done_rate_workers_and_eta():
    buf = io.StringIO()
    bar = cp.Progress(10, done=2, stream=buf, workers=lambda: 3)
    bar.t0 -= 2.0                                                        # 2 s elapsed
    bar.update(2)
    line = buf.getvalue().strip().splitlines()[-1]
    assert "4/10 trials" in line and "on 3 workers" in line and "ETA" in line
    rate = float(line.split("trials/s")[0].split()[-1])
    assert 0.5 < rate < 1.01                                             # 2 new trials in ~2 s


def test_cli_attaches_to_a_running_scheduler(tmp_path, capsys):
    """``--engine dask --scheduler tcp://...``: trials run on an existing cluster (here one worker process
    with two threads: two trials at once in one process, sharing its warmed-up kernels)."""
    from distributed import LocalCluster

    from agent.cli.main import main

    cfg_p = tmp_path / "small.toml"
    cfg_p.write_text(SMALL.replace("trials = 3", "trials = 1"))
    base = ["campaign", "--config", str(cfg_p), "--only", "main", "--quiet", "--no-figures"]
    assert main(base + ["--out", str(tmp_path / "local"), "--jobs", "1"]) == 0
    with LocalCluster(n_workers=1, threads_per_worker=2, processes=True, host="127.0.0.1",
                      dashboard_address=None, scheduler_kwargs={"dashboard": False}) as cluster:
        addr = cluster.scheduler_address
        assert addr.startswith("tcp://127.0.0.1:")
        assert main(base + ["--out", str(tmp_path / "attached"), "--engine", "dask", "--scheduler", addr]) == 0
        assert len(cluster.scheduler.workers) == 1                       # the cluster outlives the campaign
    assert f"dask engine, {addr}" in capsys.readouterr().out
    assert _csv(tmp_path / "attached") == _csv(tmp_path / "local")
    eng = cp.DaskEngine(scheduler="tcp://127.0.0.1:9", connect_timeout_s=1.0)   # nothing listens there
    with pytest.raises(ConfigError, match="--scheduler tcp://127.0.0.1:9: cannot reach"):
        eng.open(cp.WorkerContext.load(cp.load_campaign_config(cfg_p)))
    assert eng.client is None


def test_resume_imports_an_older_journal(tmp_path):
    """An output folder of an older ewr (``trials.jsonl`` + ``campaign_meta.json``, torn last line) resumes."""
    cfg = cp.with_trials(_cfg(tmp_path), 1)
    ref = tmp_path / "ref"
    cp.run_campaign(cfg, ref, experiments=("main",), progress=False, figures=False)
    rows = cp.read_store(ref)
    old = tmp_path / "old"
    old.mkdir()
    (old / "campaign_meta.json").write_text(json.dumps({"fingerprint": cfg.fingerprint(), "config": cfg.path}))
    (old / cp.JOURNAL).write_text("".join(json.dumps(r) + "\n" for r in rows.values()) + '{"key": "main|EW')
    with pytest.raises(ConfigError, match="--resume"):
        cp.run_campaign(cfg, old, experiments=("main",), progress=False, figures=False)
    s = cp.run_campaign(cfg, old, resume=True, experiments=("main",), progress=False, figures=False)
    assert s["run"]["trials_resumed"] == 2 and s["run"]["trials_run_now"] == 0
    assert cp.read_store(old) == rows


@pytest.mark.timeout(120)
def test_a_pool_worker_that_cannot_start_fails_the_run_instead_of_hanging(tmp_path, monkeypatch):
    cfg = cp.with_trials(_cfg(tmp_path), 1)

    def broken(cfg):
        raise ValueError("kernels not loadable")

    monkeypatch.setattr(cp.trial, "_warm_up", broken)                    # inherited by the forked workers
    with pytest.raises(RuntimeError, match="set-up failed.*kernels not loadable"):
        cp.run_campaign(cfg, tmp_path / "o", jobs=2, experiments=("main",), progress=False, figures=False)
    assert cp.read_store(tmp_path / "o") == {}


@pytest.mark.timeout(180)
def test_a_killed_campaign_process_keeps_its_finished_trials(tmp_path):
    """SIGKILL of `ewr campaign` part-way (no clean-up runs at all): the store keeps every committed trial,
    a reader sees them while it runs (WAL), and --resume completes the same rows without duplicates."""
    import subprocess
    import sys
    import time

    cfg_p = tmp_path / "small.toml"
    cfg_p.write_text(SMALL.replace("trials = 3", "trials = 4"))
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "agent.cli.main", "campaign", "--config", str(cfg_p), "--out", str(out),
           "--only", "main", "--jobs", "1", "--quiet", "--no-figures"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    n_seen = 0
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            if (out / cp.STORE).exists():
                try:
                    con = sqlite3.connect(f"file:{out / cp.STORE}?mode=ro", uri=True, timeout=5)
                    n_seen = con.execute("SELECT COUNT(*) FROM trials").fetchone()[0]
                    con.close()
                except sqlite3.OperationalError:
                    n_seen = 0                                           # schema not created yet
            if n_seen >= 2:
                break
            time.sleep(0.05)
        assert proc.poll() is None, proc.stderr.read()                  # still running when killed
        proc.kill()
    finally:
        proc.wait(timeout=30)
        proc.stderr.close()
    kept = cp.read_store(out)
    assert 2 <= len(kept) < 8
    cfg = cp.load_campaign_config(cfg_p)
    s = cp.run_campaign(cfg, out, resume=True, experiments=("main",), progress=False, figures=False)
    assert s["run"]["trials_resumed"] == len(kept) and s["run"]["trials_run_now"] == 8 - len(kept)
    with cp.ResultStore(out / cp.STORE) as st:
        assert st.count() == 8
    ref = tmp_path / "ref"
    cp.run_campaign(cfg, ref, experiments=("main",), progress=False, figures=False)
    assert _csv(out) == _csv(ref)


def test_bench_against_an_unknown_revision_says_which():
    from bench.campaign import compute_against

    with pytest.raises(SystemExit, match="git archive 'no-such-rev-xyz' failed"):
        compute_against("no-such-rev-xyz", 1, 1, 10, ("EWR",), None)
