"""Run a benchmark's independent jobs in this process or on spawned worker processes (each worker runs
``init(*initargs)`` once, then ``run(job)`` for its share); results come back in job order."""

from __future__ import annotations

import multiprocessing as mp


def map_jobs(run, jobs: list, n_workers: int, init, initargs: tuple = (), chunksize: int = 1) -> list:
    if n_workers == 1:
        init(*initargs)
        return [run(j) for j in jobs]
    with mp.get_context("spawn").Pool(n_workers, initializer=init, initargs=initargs) as pool:
        return pool.map(run, jobs, chunksize=chunksize)
