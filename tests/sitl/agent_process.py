"""What both SITL suites need of the agent process they start: its flight log's events, a bounded wait on
them, a bounded end (SIGINT, then SIGKILL), and the distance between two fixes."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import time
from pathlib import Path


def _events(log: Path) -> list[dict]:
    return [json.loads(x) for x in log.read_text().splitlines()] if log.exists() else []


def _wait_log(p, log: Path, cond, timeout_s: float, what: str) -> None:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if p.poll() is not None:
            raise AssertionError(f"the agent exited {p.returncode} before {what}: {p.stderr.read()[-3000:]}")
        if cond(_events(log)):
            return
        time.sleep(0.5)
    raise AssertionError(f"timed out waiting for {what}")


def _finish(p, timeout_s: float) -> tuple[int, str]:
    try:
        _, err = p.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        p.send_signal(signal.SIGINT)
        try:
            _, err = p.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            p.kill()
            _, err = p.communicate()
        raise AssertionError(f"the agent did not finish in {timeout_s:.0f} s: {err[-3000:]}")
    return p.returncode, err


def _dist_m(lat1, lon1, lat2, lon2) -> float:
    r = 6371000.0
    dn = math.radians(lat2 - lat1) * r
    de = math.radians(lon2 - lon1) * r * math.cos(math.radians(lat1))
    return math.hypot(dn, de)
