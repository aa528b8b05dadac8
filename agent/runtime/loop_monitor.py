"""Event-loop stall monitor: a task that sleeps 5 ms and records by how much each sleep overshot.

A blocked loop (a JIT compile, a long synchronous call) shows up as a large overshoot; so does a process
the OS did not schedule (a loaded machine): ``max_busy_stall_ms`` counts only the loop thread's own CPU
time during a stall, which tells the two apart. The agent runs one for its whole life, in phases (the
warm-up before the link opens, then the flight), and reports the longest stall of each in its flight
log; ``ewr bench agent`` prints them.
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
        self.max_busy_ms = 0.0      # the longest stall counted in the loop thread's own CPU time
        self.busy_over_limit = 0    # stalls over the limit that the loop thread spent computing
        self.samples = 0
        self.phases: dict[str, float] = {}   # finished phase -> its longest stall (ms)
        self._phase = "start"
        self._task: asyncio.Task | None = None

    def new_phase(self, name: str) -> None:
        """Close the current phase (its longest stall is kept in ``phases``) and start counting ``name``."""
        self.phases[self._phase] = round(self.max_stall_ms, 2)
        self.phases[self._phase + "_busy"] = round(self.max_busy_ms, 2)
        self._phase, self.max_stall_ms, self.over_limit = name, 0.0, 0
        self.max_busy_ms, self.busy_over_limit = 0.0, 0

    def start(self) -> "LoopStallMonitor":
        self._task = asyncio.get_running_loop().create_task(self._run())
        return self

    async def _run(self) -> None:
        while True:
            t0, c0 = time.perf_counter(), time.thread_time()
            await asyncio.sleep(self.period_s)
            stall_ms = (time.perf_counter() - t0 - self.period_s) * 1e3
            busy_ms = min((time.thread_time() - c0) * 1e3, max(stall_ms, 0.0))
            self.samples += 1
            if stall_ms > self.max_stall_ms:
                self.max_stall_ms = stall_ms
            if stall_ms > self.limit_ms:
                self.over_limit += 1
            if busy_ms > self.max_busy_ms:
                self.max_busy_ms = busy_ms
            if busy_ms > self.limit_ms:
                self.busy_over_limit += 1

    def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            self._task = None

    def report(self) -> dict:
        """The current phase's longest stall and count over the limit, and the earlier phases' longest."""
        return {"phase": self._phase, "max_stall_ms": round(self.max_stall_ms, 2),
                "stalls_over_limit": self.over_limit, "max_busy_stall_ms": round(self.max_busy_ms, 2),
                "busy_stalls_over_limit": self.busy_over_limit, "limit_ms": self.limit_ms, "samples": self.samples,
                "earlier_phases_max_stall_ms": dict(self.phases)}
