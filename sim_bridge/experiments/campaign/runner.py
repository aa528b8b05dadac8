"""Campaign runner: the progress bar, the journal and ``--resume``, and :func:`run_campaign` (the local
engine: in-process or a process pool)."""

from __future__ import annotations

import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Iterable

from agent.core.errors import ConfigError
from sim_bridge.experiments.campaign import trial as _trial
from sim_bridge.experiments.campaign.config import EXPERIMENTS, CampaignConfig, trial_specs
from sim_bridge.experiments.campaign.report import fidelity_text, markdown_tables, snapshot_trace, write_csv
from sim_bridge.experiments.campaign.stats import _clean, summarize

class Progress:
    """A progress bar on stderr (a line per ~5 % when stderr is not a terminal)."""

    def __init__(self, total: int, done: int = 0, stream=None, enabled: bool = True):
        self.total, self.done0, self.done = total, done, done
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
        line = (f"campaign [{'#' * fill}{'.' * (w - fill)}] {self.done}/{self.total} trials "
                f"{r:5.2f} trials/s ETA {eta}")
        self.stream.write(("\r" + line) if self.tty else (line + "\n"))
        self.stream.flush()

    def close(self) -> None:
        if self.enabled and self.tty:
            self.stream.write("\n")
            self.stream.flush()


JOURNAL = "trials.jsonl"
META = "campaign_meta.json"


def read_journal(path: Path) -> dict[str, dict]:
    """Rows of a journal keyed by trial key; a torn last line (an interrupted write) is ignored."""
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


def _prepare_out(cfg: CampaignConfig, out: Path, resume: bool) -> dict[str, dict]:
    out.mkdir(parents=True, exist_ok=True)
    meta_p, jp = out / META, out / JOURNAL
    fp = cfg.fingerprint()
    if resume:
        if meta_p.exists():
            meta = json.loads(meta_p.read_text())
            if meta.get("fingerprint") != fp:
                raise ConfigError(
                    f"{out}: --resume with a different configuration (fingerprint {meta.get('fingerprint')} "
                    f"of the existing trials, {fp} now): seeds, wind, fidelity or model parameters changed; "
                    "use a new --out")
        rows = read_journal(jp)
        # rewrite it from the rows that parsed: drops a torn last line so new rows start on a fresh line
        tmp = jp.with_suffix(".jsonl.tmp")
        tmp.write_text("".join(json.dumps(r) + "\n" for r in rows.values()))
        tmp.replace(jp)
    else:
        if jp.exists() and jp.stat().st_size > 0:
            raise ConfigError(f"{out}: already holds a campaign ({jp.name}); pass --resume to continue it "
                              "or choose another --out")
        rows = {}
        jp.write_text("")
    meta_p.write_text(json.dumps({"fingerprint": fp, "config": cfg.path}, indent=2))
    return rows


def run_campaign(cfg: CampaignConfig, out: str | Path, *, jobs: int = 1, resume: bool = False,
                 experiments: Iterable[str] = EXPERIMENTS, progress: bool = True, figures: bool = True,
                 stream=None, argv: list[str] | None = None) -> dict:
    """Run (or continue) a campaign into ``out``; returns the summary. Raises KeyboardInterrupt after saving."""
    out = Path(out)
    stream = stream or sys.stderr
    exps = tuple(e for e in EXPERIMENTS if e in set(experiments))
    rows = _prepare_out(cfg, out, resume)
    specs = trial_specs(cfg, exps)
    todo = [s for s in specs if s.key not in rows]
    # longest first (large scalability trials), then in order: better load balance, same results
    todo.sort(key=lambda s: (-s.customers, s.experiment != "main", s.trial, s.budget_pct, s.method))
    bar = Progress(len(specs), len(specs) - len(todo), stream, progress)
    t0 = time.perf_counter()
    n_new = 0
    interrupted = False
    jp = out / JOURNAL
    with jp.open("a") as fh:
        def keep(row: dict) -> None:
            nonlocal n_new
            rows[row["key"]] = row
            fh.write(json.dumps(row) + "\n")
            fh.flush()
            n_new += 1
            bar.update()

        try:
            if todo and jobs <= 1:
                _trial.init_worker(cfg, in_pool=False)
                for s in todo:
                    keep(_trial.run_trial(s))
            elif todo:
                import multiprocessing as mp

                ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context()
                pool = ctx.Pool(processes=jobs, initializer=_trial.init_worker, initargs=(cfg,))
                try:
                    for row in pool.imap_unordered(_trial.run_trial, todo, chunksize=1):
                        keep(row)
                    pool.close()
                except BaseException:
                    pool.terminate()
                    raise
                finally:
                    pool.join()
        except KeyboardInterrupt:
            interrupted = True
        finally:
            bar.close()
    wall = time.perf_counter() - t0
    write_csv(out / "trials.csv", rows.values())
    if interrupted:
        stream.write(f"ewr campaign: interrupted; {len(rows)} of {len(specs)} trials kept in {jp} "
                     f"(rerun with --resume to continue)\n")
        raise KeyboardInterrupt
    summary = summarize(cfg, [rows[s.key] for s in specs])
    summary["run"] = {"command": "ewr campaign " + " ".join(argv) if argv is not None else None,
                      "config": cfg.path, "fingerprint": cfg.fingerprint(), "jobs": jobs,
                      "trials_total": len(specs), "trials_run_now": n_new, "trials_resumed": len(specs) - len(todo),
                      "wall_s": round(wall, 2), "trials_per_s": round(n_new / wall, 3) if wall > 0 else None,
                      "cpu_count": os.cpu_count(), "fidelity": fidelity_text(cfg)}
    (out / "summary.json").write_text(json.dumps(_clean(summary), indent=2, allow_nan=False))
    (out / "tables.md").write_text(markdown_tables(cfg, summary))
    if figures:
        from sim_bridge.experiments import figures as figs

        snap = snapshot_trace(cfg) if cfg.snapshots.enabled else None
        summary["figures"] = figs.write_all(out, cfg, summary, [rows[s.key] for s in specs], snap)
        (out / "summary.json").write_text(json.dumps(_clean(summary), indent=2, allow_nan=False))
    return summary
