"""sim_bridge as a real subprocess for the agent's tests (``python -m sim_bridge``, loopback UDP)."""

from __future__ import annotations

import contextlib
import re
import subprocess
import sys

from agent.adapters.toml_config import REPO_ROOT


def start_sim(duration_s: float, *, speedup: float = 40.0, seed: int = 3, port: int = 0, extra=(), want: str = "udp"):
    """Start sim_bridge listening on udp:127.0.0.1:``port`` (0 = free); returns (process, port), the UDP
    port, or with ``want="tcp"`` the TCP port (``extra=("--listen", "tcp:127.0.0.1:0")``)."""
    p = subprocess.Popen([sys.executable, "-m", "sim_bridge", "--listen", f"udp:127.0.0.1:{port}", "--speedup",
                          str(speedup), "--duration-s", str(duration_s), "--seed", str(seed), *extra],
                         cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    line = p.stdout.readline()
    m = re.search(rf"{want}:127\.0\.0\.1:(\d+)", line)
    if not m:
        p.kill()
        rest, _ = p.communicate(timeout=10)
        raise RuntimeError(f"sim_bridge did not report its port: {(line + (rest or ''))[-1500:]}")
    return p, int(m.group(1))


def stop_sim(p, *, kill: bool = False) -> str:
    """Stop it (SIGTERM, or SIGKILL with ``kill``); returns what it printed."""
    if p.poll() is None:
        p.kill() if kill else p.terminate()
    try:
        out, _ = p.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        p.kill()
        out, _ = p.communicate(timeout=10)
    return out or ""


@contextlib.contextmanager
def running_sim(duration_s: float, **kw):
    """sim_bridge for the length of the block; yields its UDP port."""
    p, port = start_sim(duration_s, **kw)
    try:
        yield port
    finally:
        stop_sim(p)
