"""Stream watchdogs: every requested telemetry stream has a freshness deadline from its requested rate.

A ground station on the same router can stop or slow a stream the agent asked for (SET_MESSAGE_INTERVAL -1,
or a lower rate). :class:`StreamWatch` (pure: times are arguments) keeps, per message id, the requested rate
and the wall times of its last frames; a stream is *stale* after ``stale_periods`` requested periods (at
least ``min_deadline_s``) without a frame, *slowed* when fewer than ``slowed_frac`` of the requested frames
arrived over ``rate_window_s``. :class:`StreamWatchdog` (a capability the agent composes) re-asserts the interval of a
stale or slowed stream every ``reassert_period_s``; a *needed* stream (position, battery, home) that stays
stale past ``unobserved_s`` makes the vehicle *unobserved*: no decision is made on its stale data and the
failsafe brings it down (:class:`~agent.runtime.common.VehicleUnobserved`).
"""

from __future__ import annotations

import collections
import math
from collections.abc import Callable

from pymavlink.dialects.v20 import ardupilotmega as mav

from agent.runtime.common import CommandError, VehicleUnobserved, _finite
from agent.runtime.ports import WALL_CLOCK, Clock, Commands, FlightLogPort, Telemetry


class StreamWatch:
    """Freshness and rate of each requested stream (wall times are arguments)."""

    def __init__(self, params):
        self.p = params
        self.rates_hz: dict[int, float] = {}
        self.needed: set[int] = set()
        self.last: dict[int, float] = {}
        self._arrivals: dict[int, collections.deque] = {}
        self.bad_since: dict[int, float] = {}      # msg id -> wall time it first went stale or slowed
        self.since_request: dict[int, float] = {}  # msg id -> wall time of the latest (re-)request

    def requested(self, msg_id: int, hz: float, needed: bool, now: float) -> None:
        self.rates_hz[int(msg_id)] = float(hz)
        if needed:
            self.needed.add(int(msg_id))
        self.since_request[int(msg_id)] = now

    def forget(self) -> None:
        """After a reboot the autopilot forgot every request: nothing is watched until requested again."""
        self.rates_hz.clear()
        self.needed.clear()
        self.bad_since.clear()

    def seen(self, msg_id: int, now: float) -> None:
        self.last[msg_id] = now
        if msg_id in self.rates_hz:
            q = self._arrivals.setdefault(msg_id, collections.deque())
            q.append(now)
            while q and now - q[0] > self.p.rate_window_s:
                q.popleft()

    def deadline_s(self, msg_id: int) -> float:
        hz = self.rates_hz.get(msg_id, 0.0)
        return max(self.p.stale_periods / hz, self.p.min_deadline_s) if hz > 0 else math.inf

    def fresh(self, msg_id: int, now: float) -> bool:
        """A frame of ``msg_id`` within its deadline (an unrequested message: within min_deadline_s x 5)."""
        t = self.last.get(msg_id, -math.inf)
        dl = self.deadline_s(msg_id)
        return now - t <= (dl if math.isfinite(dl) else 5.0 * self.p.min_deadline_s)

    def state(self, msg_id: int, now: float) -> str:
        """'ok', 'stale' (no frame within the deadline) or 'slowed' (too few over the rate window)."""
        if not self.fresh(msg_id, now):
            return "stale"
        hz = self.rates_hz.get(msg_id, 0.0)
        t_req = self.since_request.get(msg_id, -math.inf)
        if hz > 0 and self.p.slowed_frac > 0 and now - t_req >= self.p.rate_window_s:
            n = sum(1 for t in self._arrivals.get(msg_id, ()) if now - t <= self.p.rate_window_s)
            if n < self.p.slowed_frac * hz * self.p.rate_window_s:
                return "slowed"
        return "ok"

    def check(self, now: float) -> tuple[list[tuple[int, str]], list[int], bool]:
        """(bad streams [(id, state)], restored ids, unobserved): unobserved when a needed stream has been bad
        (stale) for longer than ``unobserved_s``."""
        bad, restored = [], []
        unobserved = False
        for i in sorted(self.rates_hz):
            st = self.state(i, now)
            if st == "ok":
                if i in self.bad_since:
                    del self.bad_since[i]
                    restored.append(i)
                continue
            t0 = self.bad_since.setdefault(i, now)
            bad.append((i, st))
            if st == "stale" and i in self.needed and now - t0 > self.p.unobserved_s:
                unobserved = True
        return bad, restored, unobserved


class StreamWatchdog:
    """The watchdog capability: stream freshness for decisions and the task that re-asserts stale streams.

    Ports: ``tel`` (the view's clock for the log, link liveness, bounded waits, waking the waits), ``cmd``
    (SET_MESSAGE_INTERVAL), ``log``; ``watch``: the arrivals the telemetry records
    (:attr:`agent.runtime.telemetry.VehicleTelemetry.watch`; its own when none is given); ``paused()`` is true while a reboot is being re-synchronized (it re-requests
    every stream itself). It owns the per-stream state (``streams``: id -> 'ok' | 'refused' | 'missing' |
    'stale' | 'slowed', also written by the agent's stream requests) and ``unobserved`` (read by the agent's
    ``check``)."""

    def __init__(self, params, tel: Telemetry, cmd: Commands, log: FlightLogPort, counters: dict,
                 paused: Callable[[], bool], clock: Clock = WALL_CLOCK, watch: StreamWatch | None = None):
        self.p, self.tel, self.cmd, self.log, self.counters = params, tel, cmd, log, counters
        self.paused, self.clock = paused, clock
        self.watch = watch if watch is not None else StreamWatch(params)   # the telemetry's, where it feeds it
        self.streams: dict[int, str] = {}
        self.unobserved: str | None = None       # why the vehicle is unobserved (a needed stream stale too long)

    def seen(self, msg_id: int, now: float) -> None:
        self.watch.seen(msg_id, now)

    def forget(self) -> None:
        """After a reboot: nothing is watched until requested again, and the vehicle is not unobserved."""
        self.watch.forget()
        self.unobserved = None

    def fresh(self, msg_id: int) -> bool:
        return self.watch.fresh(int(msg_id), self.clock.monotonic())

    async def wait_fresh(self, msg_ids=(33,), what: str = "a fresh position") -> None:
        """Before a decision: the streams it reads must be fresh (no decision on stale data); waits up to
        ``unobserved_s`` (the watchdog re-asserts them meanwhile), then the vehicle is unobserved."""
        if all(self.fresh(i) or i not in self.watch.rates_hz for i in msg_ids):
            return
        self.log.write({"event": "decision_waits_for_fresh_data", "msg_ids": list(msg_ids),
                        "t_s": _finite(self.tel.view.t_s, -1.0)})
        try:
            await self.tel.wait_for(lambda: all(self.fresh(i) for i in msg_ids), self.p.unobserved_s, what,
                                    poll_s=0.05)
        except TimeoutError:
            raise VehicleUnobserved(f"vehicle unobserved: no {what} within {self.p.unobserved_s:.0f} s")

    async def run(self) -> None:
        """Every 0.2 s (wall): re-assert the interval of each stale or slowed stream (rate-limited, one at a
        time), log stale/restored transitions, and flag the vehicle unobserved (read by the agent's ``check``)."""
        sp = self.p
        last_req: dict[int, float] = {}
        logged: set[int] = set()
        while True:
            await self.clock.sleep(0.2)
            if self.paused() or not self.tel.link_alive():
                continue           # a lost link is the link watchdog's; a reboot re-requests everything
            now = self.clock.monotonic()
            t_s = _finite(self.tel.view.t_s, -1.0)
            bad, restored, unobserved = self.watch.check(now)
            for i in restored:
                logged.discard(i)
                self.streams[i] = "ok"
                self.log.write({"event": "stream_restored", "msg_id": i, "t_s": t_s})
            if unobserved and self.unobserved is None:
                ids = [i for i, st in bad if st == "stale" and i in self.watch.needed]
                self.unobserved = f"streams {ids} stale for more than {sp.unobserved_s:.0f} s"
                self.log.write({"event": "vehicle_unobserved", "msg_ids": ids, "t_s": t_s})
                self.tel.wake()
            elif not unobserved and self.unobserved is not None and not bad:
                self.log.write({"event": "vehicle_observed", "t_s": t_s})
                self.unobserved = None
            for i, st in bad:
                if i not in logged:
                    logged.add(i)
                    self.streams[i] = st
                    self.log.write({"event": "stream_" + st, "msg_id": i, "requested_hz": self.watch.rates_hz[i],
                                    "t_s": _finite(self.tel.view.t_s, -1.0)})
                if now - last_req.get(i, -math.inf) < sp.reassert_period_s:
                    continue
                last_req[i] = now
                hz = self.watch.rates_hz[i]
                self.counters["stream_reasserts"] = self.counters.get("stream_reasserts", 0) + 1
                try:
                    await self.cmd.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, (i, 1e6 / hz, 0, 0, 0, 0, 0),
                                           name=f"set_message_interval({i}) (watchdog)")
                    self.watch.since_request[i] = self.clock.monotonic()
                    self.log.write({"event": "stream_reasserted", "msg_id": i, "state": st})
                except CommandError as exc:
                    self.log.write({"event": "stream_reassert_failed", "msg_id": i, "why": str(exc)})
                except Exception:    # noqa: BLE001 - a stop request or reboot seen by command(): the mission's
                    pass
