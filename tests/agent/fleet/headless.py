"""A headless Chromium driven over the DevTools protocol on a pipe (``--remote-debugging-pipe``), stdlib only.

``--dump-dom`` with ``--virtual-time-budget`` never returns on a page that keeps a server-sent-events stream
open (virtual time waits for pending fetches), so the browser tests drive the real browser instead: open a
page, wait until a JavaScript condition holds, read values, take a screenshot. Chromium reads protocol
messages from fd 3 and writes them to fd 4, each a JSON object ended by a NUL byte.
"""

from __future__ import annotations

import base64
import fcntl
import json
import os
import select
import shutil
import subprocess
import tempfile
import time

CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--disable-dev-shm-usage", "--hide-scrollbars", "--mute-audio")


def find_chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


def _high_pipe() -> tuple[int, int]:
    """A pipe whose ends are numbered >= 10, so bash's ``3<&r 4>&w`` cannot overwrite one with the other."""
    r, w = os.pipe()
    hr, hw = fcntl.fcntl(r, fcntl.F_DUPFD_CLOEXEC, 10), fcntl.fcntl(w, fcntl.F_DUPFD_CLOEXEC, 10)
    os.close(r)
    os.close(w)
    return hr, hw


class Browser:
    """``with Browser() as b: b.open(url); b.wait_for("expr"); b.eval("expr"); b.screenshot(path)``."""

    def __init__(self, executable: str | None = None, width: int = 1280, height: int = 800):
        self.exe = executable or find_chromium()
        if self.exe is None:
            raise FileNotFoundError("no chromium on PATH")
        self.width, self.height = width, height
        self._id = 0
        self._buf = b""
        self.console: list[str] = []

    def __enter__(self) -> "Browser":
        self._profile = tempfile.mkdtemp(prefix="ewr-chromium-")
        to_r, self._to_w = _high_pipe()        # we write, chromium reads at fd 3
        self._from_r, from_w = _high_pipe()    # chromium writes at fd 4, we read
        cmd = ["bash", "-c", f'exec "$0" "$@" 3<&{to_r} 4>&{from_w}', self.exe, *CHROMIUM_FLAGS,
               f"--user-data-dir={self._profile}", "--remote-debugging-pipe", "about:blank"]
        self._log = open(os.path.join(self._profile, "chromium.log"), "wb")
        self.proc = subprocess.Popen(cmd, pass_fds=(to_r, from_w), stdin=subprocess.DEVNULL,
                                     stdout=self._log, stderr=subprocess.STDOUT)
        os.close(to_r)
        os.close(from_w)
        target = self.call("Target.createTarget", {"url": "about:blank"})["targetId"]
        self.session = self.call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        self.call("Page.enable", session=True)
        self.call("Runtime.enable", session=True)
        self.call("Emulation.setDeviceMetricsOverride", {"width": self.width, "height": self.height,
                                                         "deviceScaleFactor": 1, "mobile": False}, session=True)
        return self

    def __exit__(self, *exc) -> None:
        try:
            self.call("Browser.close", timeout_s=5.0)
        except Exception:  # noqa: BLE001 - it is stopped below anyway
            pass
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(10)
        for fd in (self._to_w, self._from_r):
            try:
                os.close(fd)
            except OSError:
                pass
        self._log.close()
        shutil.rmtree(self._profile, ignore_errors=True)

    # ------------------------------------------------------------------ protocol
    def call(self, method: str, params: dict | None = None, *, session: bool = False, timeout_s: float = 30.0):
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = self.session
        try:
            os.write(self._to_w, json.dumps(msg).encode() + b"\0")
        except BrokenPipeError:
            raise EOFError(f"chromium has exited ({self.proc.poll()}): {self.log_tail()}") from None
        deadline = time.monotonic() + timeout_s
        while True:
            reply = self._read(deadline)
            if reply.get("id") == self._id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})
            if reply.get("method") == "Runtime.consoleAPICalled":
                args = reply["params"].get("args", [])
                self.console.append(" ".join(str(a.get("value", a.get("description", ""))) for a in args))
            elif reply.get("method") == "Runtime.exceptionThrown":
                self.console.append("exception: " + json.dumps(reply["params"].get("exceptionDetails", {}))[:500])

    def _read(self, deadline: float) -> dict:
        while b"\0" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError("chromium did not answer in time")
            ready, _, _ = select.select([self._from_r], [], [], left)
            if ready:
                chunk = os.read(self._from_r, 1 << 20)
                if not chunk:
                    raise EOFError(f"chromium closed its protocol pipe: {self.log_tail()}")
                self._buf += chunk
        msg, _, self._buf = self._buf.partition(b"\0")
        return json.loads(msg)

    def log_tail(self, n: int = 1500) -> str:
        try:
            with open(os.path.join(self._profile, "chromium.log"), "rb") as fh:
                return fh.read()[-n:].decode(errors="replace")
        except OSError:
            return ""

    # ------------------------------------------------------------------ page helpers
    def open(self, url: str) -> None:
        self.call("Page.navigate", {"url": url}, session=True)

    def eval(self, expression: str):
        r = self.call("Runtime.evaluate", {"expression": expression, "returnByValue": True}, session=True)
        if "exceptionDetails" in r:
            raise RuntimeError(f"{expression}: {r['exceptionDetails'].get('text')}")
        return r.get("result", {}).get("value")

    def wait_for(self, expression: str, timeout_s: float = 20.0, poll_s: float = 0.25):
        """Poll ``expression`` until it is truthy; its value, or TimeoutError."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                v = self.eval(expression)
            except RuntimeError:
                v = None
            if v:
                return v
            if time.monotonic() > deadline:
                raise TimeoutError(f"page condition not met in {timeout_s} s: {expression}; console: "
                                   f"{self.console[-5:]}")
            time.sleep(poll_s)

    def screenshot(self, path) -> int:
        data = base64.b64decode(self.call("Page.captureScreenshot", {"format": "png"}, session=True)["data"])
        with open(path, "wb") as fh:
            fh.write(data)
        return len(data)
