"""Where the trials run: the local engine (this process, or a process pool) or Dask distributed.

Both run the same pure function of (config, trial spec) and hand each finished row to a callback as it
arrives (the runner stores it at once), so the rows do not depend on the engine. The Dask engine starts a
``LocalCluster`` of separate worker processes on loopback (127.0.0.1, dashboard off) or attaches to a
running scheduler (``tcp://HOST:8786``); its workers need only the installed package: the config and the
parsed wind logs are shipped to them once, in a worker plugin (every worker that joins or is restarted
after a crash gets it; scattered data would be lost with the worker that held it, dask/distributed#3149),
not read from their disks. Trials travel in batches
(``batch`` trials per Dask task, default :data:`DEFAULT_BATCH`): the scheduler's cost per task (about 8.5 ms
measured) is paid once per batch, not per trial; the rows of a batch are stored as soon as it completes. A
worker that dies loses only the batch it was running: the scheduler runs it again on another worker.
"""

from __future__ import annotations

import contextlib
import hashlib
import itertools
import os
import signal
import threading
import time
from typing import Callable, Iterable

from agent.core.errors import ConfigError, MissingExtra
import sim_bridge.experiments.campaign.trial as _trial
from sim_bridge.experiments.campaign.config import TrialSpec
from sim_bridge.experiments.campaign.trial import WorkerContext

ENGINES = ("local", "dask")
DEFAULT_BATCH = 8              # trials per Dask task: 8.5 ms of scheduling per task is about 1 ms per trial
OnRow = Callable[[dict], None]


class LocalEngine:
    """``--jobs 1``: trials in this process; ``--jobs J``: a pool of J forked processes.

    The pool is a :class:`concurrent.futures.ProcessPoolExecutor`, not ``multiprocessing.Pool``: when a run
    fails, ``Pool.terminate()`` can deadlock for good (it kills the workers, then sends a sentinel through the
    result queue, whose lock a killed worker may hold: python/cpython#96995; seen here in a clean-clone CI
    run under load, the worker set-up failure test hung past its 120 s timeout). The executor's teardown
    neither joins through that lock nor waits: the failure path cancels what is queued and kills the
    workers. At most 2 J trials are in flight, so a failure stops the run early."""

    name = "local"

    def __init__(self, jobs: int = 1):
        if not (isinstance(jobs, int) and jobs >= 1):
            raise ConfigError(f"--jobs: {jobs!r} must be an integer >= 1")
        self.jobs = jobs
        self._pool = None
        self._ctx: WorkerContext | None = None

    def open(self, ctx: WorkerContext) -> None:
        self._ctx = ctx
        if self.jobs <= 1:
            _trial.init_context(ctx)
        else:
            import concurrent.futures as cf
            import multiprocessing as mp

            mpc = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context()
            self._pool = cf.ProcessPoolExecutor(max_workers=self.jobs, mp_context=mpc, initializer=_pool_init,
                                                initargs=(ctx,))

    def workers(self) -> int:
        return self.jobs

    def describe(self) -> str:
        return f"local engine, --jobs {self.jobs}"

    def run(self, specs: Iterable[TrialSpec], on_row: OnRow) -> None:
        specs = list(specs)
        if self._pool is None:
            for s in specs:
                on_row(_trial.run_trial(s))
            return
        import concurrent.futures as cf

        pool = self._pool
        todo = iter(specs)
        try:
            pending = {pool.submit(_pool_trial, s) for s in itertools.islice(todo, 2 * self.jobs)}
            while pending:
                done, pending = cf.wait(pending, return_when=cf.FIRST_COMPLETED)
                for f in done:
                    on_row(f.result())                     # in completion order, as the rows arrive
                    nxt = next(todo, None)
                    if nxt is not None:
                        pending.add(pool.submit(_pool_trial, nxt))
        except BaseException:
            self._abort()
            raise

    def _abort(self) -> None:
        """A failed run: drop what is queued and kill the workers (no join that could wait forever)."""
        pool, self._pool = self._pool, None
        if pool is None:
            return
        procs = list((getattr(pool, "_processes", None) or {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for p in procs:
            if p.is_alive():
                p.kill()
        for p in procs:
            p.join(timeout=5.0)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _pool_init(ctx: WorkerContext) -> None:
    """A pool worker's set-up; a failure is kept and raised by its first trial, so the run fails with the
    set-up's own error (an initializer that raises only marks the whole pool broken)."""
    try:
        _trial.init_context(ctx, in_pool=True)
    except Exception as exc:  # noqa: BLE001 - re-raised in the parent by _pool_trial
        _trial._W.clear()
        _trial._W["init_error"] = exc


def _pool_trial(spec: TrialSpec) -> dict:
    err = _trial._W.get("init_error")
    if err is not None:
        raise RuntimeError(f"campaign worker set-up failed: {err!r}") from err
    return _trial.run_trial(spec)


class DaskEngine:
    """Trials as Dask tasks: a ``LocalCluster`` of ``workers`` processes on loopback, or ``scheduler``."""

    name = "dask"

    def __init__(self, scheduler: str | None = None, workers: int | None = None, window_per_thread: int = 4,
                 connect_timeout_s: float = 20.0, batch: int = DEFAULT_BATCH):
        if workers is not None and not (isinstance(workers, int) and workers >= 1):
            raise ConfigError(f"--workers: {workers!r} must be an integer >= 1")
        if not (isinstance(batch, int) and 1 <= batch <= 10_000):
            raise ConfigError(f"--batch: {batch!r} must be an integer in [1, 10000]")
        self.batch = batch
        if scheduler is not None and "://" not in scheduler:
            raise ConfigError(f"--scheduler: {scheduler!r} must be an address such as tcp://HOST:8786")
        self.scheduler = scheduler
        self.n_workers = workers or (os.cpu_count() or 1)
        self.window_per_thread = window_per_thread
        self.connect_timeout_s = connect_timeout_s
        self.cluster = None
        self.client = None
        self._plugin_name: str | None = None
        self._ctx: WorkerContext | None = None
        self._info_cache: tuple[float, int, int] | None = None

    def open(self, ctx: WorkerContext) -> None:
        try:
            from distributed import Client, LocalCluster
        except ImportError as exc:
            raise MissingExtra("distributed", "campaign", "--engine dask") from exc
        self._ctx = ctx
        try:
            if self.scheduler is None:
                with _workers_ignore_sigint():
                    self.cluster = self._local_cluster(LocalCluster)
                self.client = Client(self.cluster)
            else:
                try:
                    self.client = Client(self.scheduler, timeout=f"{self.connect_timeout_s}s")
                except OSError as exc:
                    raise ConfigError(f"--scheduler {self.scheduler}: cannot reach the Dask scheduler within "
                                      f"{self.connect_timeout_s:g} s ({exc})") from exc
            self._plugin_name = f"ewr-campaign-{ctx.token}"
            from sim_bridge.experiments.campaign.dask_plugin import ContextPlugin

            self.client.register_plugin(ContextPlugin(ctx), name=self._plugin_name)
        except BaseException:
            self.close()
            raise

    def _local_cluster(self, LocalCluster):
        return LocalCluster(
            n_workers=self.n_workers, threads_per_worker=1, processes=True, host="127.0.0.1", protocol="tcp",
            dashboard_address=None, worker_dashboard_address=None, scheduler_kwargs={"dashboard": False},
            env={"NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
                 "MKL_NUM_THREADS": "1"})

    def _info(self) -> tuple[int, int]:
        """(workers, threads) of the cluster, asked of the scheduler at most every 2 s (one RPC each)."""
        now = time.monotonic()
        if self._info_cache is None or now - self._info_cache[0] > 2.0:
            info = self.client.scheduler_info().get("workers", {})
            self._info_cache = (now, len(info), sum(int(w.get("nthreads", 1)) for w in info.values()))
        return self._info_cache[1], self._info_cache[2]

    def workers(self) -> int:
        if self.client is None:
            return 0
        return self._info()[0]

    def describe(self) -> str:
        where = self.scheduler or f"LocalCluster of {self.n_workers} worker processes on 127.0.0.1"
        return f"dask engine, {where}"

    def _threads(self) -> int:
        return max(1, self._info()[1])

    def warm_up(self) -> None:
        """Load the compiled kernels on every connected worker now (before anything is timed)."""
        self.client.run(_init_on_worker, self._ctx)

    def run(self, specs: Iterable[TrialSpec], on_row: OnRow) -> None:
        """Submit a bounded window of batches (``window_per_thread`` per worker thread, ``batch`` trials
        each; smaller batches when there are few trials per thread, so every worker gets work), hand each
        row to ``on_row`` as its batch completes and top the window up, so 100,000 trials never sit in
        memory at once."""
        from distributed import as_completed

        specs = list(specs)
        it = iter(specs)
        token = self._ctx.token
        pending = as_completed()
        n_pending = 0
        b = max(1, min(self.batch, len(specs) // (2 * self._threads()) or 1))

        def submit_more() -> None:
            nonlocal n_pending
            want = self.window_per_thread * self._threads() + 2
            while n_pending < want:
                chunk = [s for s in (next(it, None) for _ in range(b)) if s is not None]
                if not chunk:
                    return
                ident = "|".join(s.key for s in chunk)
                key = "ewr-trials-" + hashlib.sha256(f"{token}|{ident}".encode()).hexdigest()[:24]
                pending.add(self.client.submit(_trial.run_trials_of, token, chunk, key=key))
                n_pending += 1

        try:
            submit_more()
            for fut in pending:
                n_pending -= 1
                rows = fut.result()
                fut.release()
                for row in rows:
                    on_row(row)
                submit_more()
        except BaseException:
            futs = list(pending.futures)
            if futs:
                self.client.cancel(futs)
            raise

    def close(self) -> None:
        self._info_cache = None
        if self.client is not None:
            try:
                if self._plugin_name is not None and self.scheduler is not None:
                    with contextlib.suppress(Exception):   # a shared cluster: free the workers' copies
                        self.client.unregister_worker_plugin(self._plugin_name)
                self._plugin_name = None
                self.client.close()
            finally:
                self.client = None
        if self.cluster is not None:
            try:
                self.cluster.close()
            finally:
                self.cluster = None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@contextlib.contextmanager
def _workers_ignore_sigint():
    """Worker processes started inside inherit an ignored SIGINT: Ctrl-C reaches the whole process group,
    and only this process should handle it (it cancels the trials and closes the cluster)."""
    main = threading.current_thread() is threading.main_thread()
    old = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
    try:
        yield
    finally:
        if main:
            signal.signal(signal.SIGINT, old)


def _init_on_worker(ctx: WorkerContext) -> None:
    _trial.warm_up_process(ctx)


def make_engine(engine: str = "local", *, jobs: int = 1, scheduler: str | None = None,
                workers: int | None = None, batch: int = DEFAULT_BATCH):
    """``--engine local|dask`` with its options."""
    if engine == "local":
        if scheduler is not None:
            raise ConfigError("--scheduler needs --engine dask")
        return LocalEngine(jobs)
    if engine == "dask":
        return DaskEngine(scheduler, workers, batch=batch)
    raise ConfigError(f"--engine: {engine!r} is not one of {list(ENGINES)}")
