"""Campaign runner: the progress bar, the results store and ``--resume``, and :func:`run_campaign`.

Every finished trial is appended to the store (``DIR/trials.sqlite``) the moment its row arrives, on any
engine; ``trials.csv``, ``summary.json``, ``tables.md`` and the figures are then computed from the store.
``--resume`` skips every trial the store holds for this configuration (fingerprint), whichever engine or
machine ran it. A ``trials.jsonl`` journal from an older ewr is imported on ``--resume``.

``summary.json`` ``targets``: the ``[targets]`` checks, and ``targets.issue11``, issue 11's targets per main
budget with whether each is met (:func:`~sim_bridge.experiments.campaign.stats.issue_targets`: EWR's and the
best baseline's R_fail / R_succ, exact McNemar p of EWR vs each baseline on R_fail, R_succ within 3 points
of the best baseline, at least the clairvoyant row's minus 8 at B = 100, EWR return failures in trials whose
truth stayed inside the claimed set); ``tables.md`` states the same lines.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Iterable

from agent.core.errors import ConfigError
from sim_bridge.experiments.campaign.config import EXPERIMENTS, CampaignConfig, trial_specs
from sim_bridge.experiments.campaign.engines import LocalEngine
from sim_bridge.experiments.campaign.report import fidelity_text, markdown_tables, snapshot_trace, write_csv
from sim_bridge.experiments.campaign.stats import _clean, summarize
from sim_bridge.experiments.campaign.store import STORE, ResultStore
from sim_bridge.experiments.campaign.trial import WorkerContext


class Progress:
    """A progress bar on stderr (a line per ~5 % when stderr is not a terminal)."""

    def __init__(self, total: int, done: int = 0, stream=None, enabled: bool = True, workers=None):
        self.total, self.done0, self.done = total, done, done
        self.workers = workers              # a callable: how many workers run trials now (the whole cluster)
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.t0 = time.perf_counter()
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self._last_pct = -100.0

    def rate(self) -> float:
        el = time.perf_counter() - self.t0
        return (self.done - self.done0) / el if el > 0 else 0.0

    def update(self, n: int = 1) -> None:
        self.done += n
        if not self.enabled or self.total == 0:
            return
        pct = 100.0 * self.done / self.total
        if not self.tty and pct - self._last_pct < 5.0 and self.done < self.total:
            return
        self._last_pct = pct
        r = self.rate()
        left = (self.total - self.done) / r if r > 0 else math.inf
        eta = f"{int(left // 60)}m{int(left % 60):02d}s" if math.isfinite(left) else "?"
        w = 30
        fill = int(w * self.done / self.total)
        on = f" on {self.workers()} workers" if self.workers is not None else ""
        line = (f"campaign [{'#' * fill}{'.' * (w - fill)}] {self.done}/{self.total} trials "
                f"{r:5.2f} trials/s{on} ETA {eta}")
        self.stream.write(("\r" + line) if self.tty else (line + "\n"))
        self.stream.flush()

    def close(self) -> None:
        if self.enabled and self.tty:
            self.stream.write("\n")
            self.stream.flush()


JOURNAL = "trials.jsonl"     # the journal of older versions (imported on --resume)


def read_journal(path: Path) -> dict[str, dict]:
    """Rows of an old-style journal keyed by trial key; a torn last line (an interrupted write) is ignored."""
    rows: dict[str, dict] = {}
    if not path.exists():
        return rows
    with path.open() as fh:
        for line in fh:
            line = line.strip()
            if not line:
                continue
            try:
                r = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(r, dict) and "key" in r:
                rows[r["key"]] = r
    return rows


def read_store(out: str | Path, fingerprint: str | None = None) -> dict[str, dict]:
    """The rows a campaign folder's store holds (for its own configuration unless ``fingerprint``)."""
    p = Path(out) / STORE
    if not p.exists():
        return {}
    with ResultStore(p) as st:
        fp = fingerprint or st.get_meta("fingerprint")
        return st.rows(fp) if fp else {}


def _open_store(cfg: CampaignConfig, out: Path, resume: bool) -> ResultStore:
    out.mkdir(parents=True, exist_ok=True)
    fp = cfg.fingerprint()
    st = ResultStore(out / STORE)
    try:
        others = [f for f in st.fingerprints() if f != fp]
        if resume:
            if others:
                raise ConfigError(
                    f"{out}: --resume with a different configuration (fingerprint {others[0]} of the existing "
                    f"trials, {fp} now): seeds, wind, fidelity or model parameters changed; use a new --out")
            old = out / "campaign_meta.json"
            if (out / JOURNAL).exists() and old.exists() and json.loads(old.read_text()).get("fingerprint") == fp:
                st.append_many(fp, read_journal(out / JOURNAL).values(), engine="journal")
        elif st.count() > 0 or (out / JOURNAL).exists():
            raise ConfigError(f"{out}: already holds a campaign ({STORE}); pass --resume to continue it "
                              "or choose another --out")
        st.set_meta("fingerprint", fp)
        st.set_meta("config", cfg.path)
    except BaseException:
        st.close()
        raise
    return st


def run_campaign(cfg: CampaignConfig, out: str | Path, *, jobs: int = 1, resume: bool = False,
                 experiments: Iterable[str] = EXPERIMENTS, progress: bool = True, figures: bool = True,
                 stream=None, argv: list[str] | None = None, engine=None) -> dict:
    """Run (or continue) a campaign into ``out`` on ``engine`` (default: the local engine with ``jobs``);
    returns the summary. Raises KeyboardInterrupt after saving what finished."""
    out = Path(out)
    stream = stream or sys.stderr
    exps = tuple(e for e in EXPERIMENTS if e in set(experiments))
    engine = engine or LocalEngine(jobs)
    fp = cfg.fingerprint()
    specs = trial_specs(cfg, exps)
    t0 = time.perf_counter()
    n_new = 0
    interrupted = False
    with _open_store(cfg, out, resume) as st:
        done = st.keys(fp)
        todo = [s for s in specs if s.key not in done]
        # longest first (large scalability trials), then in order: better load balance, same results
        todo.sort(key=lambda s: (-s.customers, s.experiment != "main", s.trial, s.budget_pct, s.method, s.log))
        bar = None
        n_workers = None
        t_run = t0

        def keep(row: dict) -> None:
            nonlocal n_new
            n_new += st.append(fp, row, engine.name)
            bar.update()

        try:
            if todo:
                engine.open(WorkerContext.load(cfg))
            t_run = time.perf_counter()
            bar = Progress(len(specs), len(specs) - len(todo), stream, progress,
                           workers=engine.workers if todo else None)
            try:
                if todo:
                    engine.run(todo, keep)
                    n_workers = engine.workers()
            finally:
                engine.close()
                bar.close()
        except KeyboardInterrupt:
            interrupted = True
        t_end = time.perf_counter()
        wall, run_s = t_end - t0, t_end - t_run
        rows = st.rows(fp)
    write_csv(out / "trials.csv", rows.values())
    if interrupted:
        stream.write(f"ewr campaign: interrupted; {len(rows)} of {len(specs)} trials kept in {out / STORE} "
                     f"(rerun with --resume to continue)\n")
        raise KeyboardInterrupt
    missing = [s.key for s in specs if s.key not in rows]
    if missing:
        raise RuntimeError(f"{out / STORE}: {len(missing)} trials missing after the run (first: {missing[0]})")
    chosen = [rows[s.key] for s in specs]
    summary = summarize(cfg, chosen)
    summary["run"] = {"command": "ewr campaign " + " ".join(argv) if argv is not None else None,
                      "config": cfg.path, "sweep": cfg.sweep_path or None, "fingerprint": fp,
                      "engine": engine.describe(), "jobs": jobs, "workers": n_workers,
                      "store": STORE, "trials_total": len(specs), "trials_run_now": n_new,
                      "trials_resumed": len(specs) - len(todo),
                      "wall_s": round(wall, 2), "startup_s": round(t_run - t0, 2), "run_s": round(run_s, 2),
                      "trials_per_s": round(n_new / run_s, 3) if n_new and run_s > 0 else None,
                      "cpu_count": os.cpu_count(), "fidelity": fidelity_text(cfg)}
    (out / "summary.json").write_text(json.dumps(_clean(summary), indent=2, allow_nan=False))
    (out / "tables.md").write_text(markdown_tables(cfg, summary))
    if summary.get("frontier"):
        from sim_bridge.experiments.campaign.report import frontier_tables

        (out / "frontier.md").write_text("\n".join(frontier_tables(summary["frontier"])) + "\n")
    if figures:
        from sim_bridge.experiments import figures as figs

        snap = snapshot_trace(cfg) if cfg.snapshots.enabled and "main" in exps else None
        summary["figures"] = figs.write_all(out, cfg, summary, chosen, snap)
        (out / "summary.json").write_text(json.dumps(_clean(summary), indent=2, allow_nan=False))
    return summary
