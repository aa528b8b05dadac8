"""Event-loop stall monitor: a task that sleeps 5 ms and records by how much each sleep overshot.

A blocked loop (a JIT compile, a long synchronous call) shows up as a large overshoot. The agent runs
one for its whole life and reports the longest stall in its flight log; ``ewr bench agent`` prints it.
"""

from __future__ import annotations

import asyncio
import time


class LoopStallMonitor:
    """``max_stall_ms``: the longest overshoot seen; ``over_limit``: how many exceeded ``limit_ms``."""

    def __init__(self, period_s: float = 0.005, limit_ms: float = 20.0):
        self.period_s, self.limit_ms = period_s, limit_ms
        self.max_stall_ms = 0.0
        self.over_limit = 0
        self.samples = 0
        self._task: asyncio.Task | None = None

    def start(self) -> "LoopStallMonitor":
        self._task = asyncio.get_running_loop().create_task(self._run())
        return self

    async def _run(self) -> None:
        while True:
            t0 = time.perf_counter()
            await asyncio.sleep(self.period_s)
            stall_ms = (time.perf_counter() - t0 - self.period_s) * 1e3
            self.samples += 1
            if stall_ms > self.max_stall_ms:
                self.max_stall_ms = stall_ms
            if stall_ms > self.limit_ms:
                self.over_limit += 1

    def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            self._task = None

    def report(self) -> dict:
        return {"max_stall_ms": round(self.max_stall_ms, 2), "stalls_over_limit": self.over_limit,
                "limit_ms": self.limit_ms, "samples": self.samples}
