"""The one bridge between Zenoh's threads and asyncio (adapter layer).

zenoh-python is synchronous and runs every subscriber, liveliness and queryable callback on its
own threads; those callbacks must not block and must not call Zenoh. So each callback here does
three cheap things and returns: copy the payload to ``bytes``, decode it (pure Python; a
malformed or wrong-version payload raises :class:`~agent.fleet.messages.MessageError` and is only
counted, per reason), and append the result to the subscription's :class:`Inbox`. The inbox wakes
its asyncio consumer with ``loop.call_soon_threadsafe`` -- at most one pending wake-up per inbox,
so a flood of samples cannot flood the event loop either.

Two queue policies:

* :attr:`Policy.LATEST` (telemetry: status, wind, plans, truck state, fleet wind) -- a bounded
  deque that drops the *oldest* item when full (counted in ``stats.dropped``); consumers want the
  freshest data, never a backlog.
* :attr:`Policy.LOSSLESS` (agent side: assignments, acks, liveliness) -- an unbounded deque, so the
  Zenoh thread never blocks and nothing is dropped on our side; its depth is watched
  (``stats.high_water``) and depths beyond ``lossless_warn`` are counted and logged.
* :attr:`Policy.BOUNDED` (coordinator side: delivery events; liveliness and queries likewise take a
  ``maxsize``) -- at most ``maxsize`` queued, a full inbox refuses the *newest* item (counted in
  ``stats.dropped``).

Per sender: an ``admit(key, size)`` check (the coordinator's :class:`IdentityLimits`: a size cap and
token buckets per sender identity) runs on Zenoh's thread before the payload is even copied, so a flood
from anyone costs little and grows nothing; with ``sender(key)`` the inbox is a :class:`FairInbox`, one
bounded queue per sender served round-robin, so one sender's flood fills, drops and delays only its own
messages. zenoh-python does not say which transport a sample came from: the sender identity is the key's
UAV, which the fleet ACL lets only that UAV's certificate / user write (without the ACL, only the key).
  End-to-end delivery is not a queue property: the fleet layer re-publishes state periodically and
  agents retry delivery events until they are acknowledged.

Publishing is synchronous and non-blocking for telemetry (``CongestionControl.DROP``); lossless
keys use ``CongestionControl.BLOCK`` (reliable, may wait briefly only if the TCP send queue is
full, which the small, rare messages of those topics do not cause).

Sessions (:class:`SessionSpec`):

* **Loopback / tests / demo** -- ``mode: "peer"``, multicast and gossip scouting off, the coordinator
  listens on ``tls/127.0.0.1:<port>`` (``tcp/`` only with ``--insecure``) and every agent connects there
  (no agent listens and no session dials a locator it was told about, so peers never dial each other). A peer re-dials a lost endpoint with back-off ``retry_init_ms`` to
  ``retry_max_ms``, so a restarted coordinator is rejoined within about a second.
* **Deployment with a router** -- zenohd is not packaged, but any zenoh-python session in
  ``mode: "router"`` is a router. Either the coordinator's own session is the router
  (``coordinator_mode = "router"``, ``coordinator_listen = ["tls/<truck radio address>:7447"]``) or a
  standalone one runs with :func:`serve_router` (``python -m agent.adapters.zenoh_link --listen
  tls/<address>:7447 --certs DIR``); agents (and a standalone-router coordinator) are ``mode:
  "client"`` with ``connect = ["tls/<truck>:7447"]``. Clients reconnect to a restarted router by
  themselves. Peers do *not* relay through a router here (zenoh 1.x peers expect to mesh), hence clients.
* **Security** (``[security]`` of configs/fleet.toml, :meth:`SessionSpec.for_role`): mutual TLS
  (``transport/link/tls``: ``root_ca_certificate``, ``listen_/connect_certificate`` and
  ``_private_key``, ``enable_mtls``, ``verify_name_on_connect``), user/password
  (``transport/auth/usrpwd``: ``user``/``password`` to connect, ``dictionary_file`` to accept) and the
  coordinator's ``access_control`` section (agent/fleet/security.py). Checked on eclipse-zenoh 1.10.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import dataclasses
import enum
import json
import logging
import signal
import sys
import threading
import time
from typing import Any, Callable, Generic, TypeVar

from agent.adapters.extras import require_extra
from agent.core.errors import EwrError, Reason
from agent.fleet.messages import MessageError

zenoh = require_extra("zenoh", "fleet", "the fleet link (Eclipse Zenoh)")

log = logging.getLogger(__name__)

T = TypeVar("T")


class LinkError(EwrError):
    """A Zenoh session could not be opened or used."""

    reason = Reason.PROTOCOL


class LinkClosed(LinkError):
    """The link (and so every inbox) is closed."""


class Policy(enum.Enum):
    LATEST = "drop_oldest"
    LOSSLESS = "lossless"
    BOUNDED = "refuse_newest"


class TokenBucket:
    """Per-key rate limit: ``rate_per_s`` sustained, ``burst`` at once; thread-safe, at most ``max_keys`` keys
    (a new key beyond that is refused, so a flood of invented keys cannot grow it either)."""

    def __init__(self, rate_per_s: float, burst: float, *, max_keys: int = 4096, clock=time.monotonic):
        if not (rate_per_s > 0 and burst >= 1):
            raise ValueError(f"TokenBucket: rate_per_s {rate_per_s!r} must be > 0 and burst {burst!r} >= 1")
        self.rate_per_s, self.burst, self.max_keys = float(rate_per_s), float(burst), int(max_keys)
        self._clock = clock
        self._state: dict = {}
        self._lock = threading.Lock()

    def allow(self, key, cost: float = 1.0) -> bool:
        """Take ``cost`` tokens from ``key``'s bucket; False (nothing taken) if it has fewer."""
        now = self._clock()
        with self._lock:
            st = self._state.get(key)
            if st is None:
                if len(self._state) >= self.max_keys:
                    return False
                tokens = self.burst
            else:
                tokens = min(self.burst, st[0] + (now - st[1]) * self.rate_per_s)
            if tokens < cost:
                self._state[key] = (tokens, now)
                return False
            self._state[key] = (tokens - cost, now)
            return True


class IdentityLimits:
    """Rate and size limits per sender identity (thread-safe; checked on Zenoh's thread before a payload is
    copied): a message size cap, a message token bucket per (identity, class) -- classes like "telemetry" and
    "delivery" each with their own rate and burst -- and one byte token bucket per identity (burst: one
    second's worth plus one largest message). Counted per identity (:meth:`as_dict`). At most ``max_identities``
    identities are tracked; a new one beyond is refused (``identity_limit``)."""

    def __init__(self, classes: dict[str, tuple[float, float]], *, max_bytes: int, bytes_per_s: float,
                 max_identities: int = 4096, clock=time.monotonic):
        self.max_bytes = int(max_bytes)
        self._msgs = {c: TokenBucket(r, b, max_keys=max_identities, clock=clock) for c, (r, b) in classes.items()}
        self._bytes = TokenBucket(bytes_per_s, bytes_per_s + max_bytes, max_keys=max_identities, clock=clock)
        self._max_ids = int(max_identities)
        self._lock = threading.Lock()
        self.counts: dict[str, collections.Counter] = {}

    def _count(self, identity: str, what: str, n: int = 1) -> None:
        with self._lock:
            c = self.counts.get(identity)
            if c is None:
                if len(self.counts) >= self._max_ids:
                    return
                c = self.counts[identity] = collections.Counter()
            c[what] += n

    def admit(self, identity: str, cls: str, size: int) -> str | None:
        """None if ``identity`` may send one more ``cls`` message of ``size`` bytes, else the refusal reason."""
        if size > self.max_bytes:
            why = "oversize"
        elif not self._msgs[cls].allow(identity):
            why = "rate_limited"
        elif not self._bytes.allow(identity, float(size)):
            why = "byte_rate_limited"
        else:
            self._count(identity, f"{cls}_admitted")
            self._count(identity, "bytes", size)
            return None
        self._count(identity, f"{cls}_{why}")
        return why

    def note(self, identity: str, what: str) -> None:
        """Count something else against ``identity`` (e.g. its queue was full)."""
        self._count(identity, what)

    def as_dict(self) -> dict[str, dict[str, int]]:
        with self._lock:
            return {k: dict(v) for k, v in sorted(self.counts.items())}


@dataclasses.dataclass
class FleetLinkStats:
    """Counters of one link; ``rejected`` is keyed by reason, ``rejected_by_topic`` by (topic, reason)."""

    received: collections.Counter = dataclasses.field(default_factory=collections.Counter)
    rejected: collections.Counter = dataclasses.field(default_factory=collections.Counter)
    rejected_by_topic: collections.Counter = dataclasses.field(default_factory=collections.Counter)
    dropped: collections.Counter = dataclasses.field(default_factory=collections.Counter)
    published: collections.Counter = dataclasses.field(default_factory=collections.Counter)
    publish_errors: collections.Counter = dataclasses.field(default_factory=collections.Counter)
    high_water: dict = dataclasses.field(default_factory=dict)
    over_warn: collections.Counter = dataclasses.field(default_factory=collections.Counter)

    def as_dict(self) -> dict:
        return {"received": dict(self.received), "rejected": dict(self.rejected),
                "rejected_by_topic": {f"{t}:{r}": n for (t, r), n in self.rejected_by_topic.items()},
                "dropped": dict(self.dropped), "published": dict(self.published),
                "publish_errors": dict(self.publish_errors), "high_water": dict(self.high_water),
                "over_warn": dict(self.over_warn)}


@dataclasses.dataclass(frozen=True)
class Presence:
    """A liveliness change: ``key`` appeared (``alive``) or disappeared."""

    key: str
    alive: bool
    rx_wall_s: float


# --------------------------------------------------------------------------------------------
# Session configuration
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SessionSpec:
    """One Zenoh session's configuration. ``tls`` is Zenoh's ``transport/link/tls`` table, ``usrpwd``
    its ``transport/auth/usrpwd`` table and ``acl`` its ``access_control`` section (None = off);
    :meth:`for_role` builds them from ``[security]`` of configs/fleet.toml."""

    mode: str = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    gossip: bool = False                 # off: a session dials only its configured endpoints (no locator a
                                         # peer announces: an authenticated UAV's own plain listener included)
    connect_timeout_ms: int = 10000
    retry_init_ms: int = 100
    retry_max_ms: int = 1000
    lease_ms: int = 3000
    tls: dict | None = None
    usrpwd: dict | None = None
    acl: dict | None = None

    def to_zenoh_config(self) -> zenoh.Config:
        c = zenoh.Config()
        c.insert_json5("mode", json.dumps(self.mode))
        c.insert_json5("scouting/multicast/enabled", json.dumps(bool(self.multicast_scouting)))
        c.insert_json5("scouting/gossip/enabled", json.dumps(bool(self.gossip)))
        c.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        c.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        retry = {"period_init_ms": self.retry_init_ms, "period_max_ms": self.retry_max_ms,
                 "period_increase_factor": 2}
        c.insert_json5("connect/retry", json.dumps(retry))
        if self.mode == "client":
            c.insert_json5("connect/timeout_ms", json.dumps(self.connect_timeout_ms))
            c.insert_json5("connect/exit_on_failure", "false")
        c.insert_json5("transport/link/tx/lease", json.dumps(self.lease_ms))
        if self.tls:
            c.insert_json5("transport/link/tls", json.dumps(self.tls))
        if self.usrpwd:
            c.insert_json5("transport/auth/usrpwd", json.dumps(self.usrpwd))
        if self.acl:
            c.insert_json5("access_control", json.dumps(self.acl))
        return c

    @classmethod
    def for_role(cls, network, role: str, security=None, *, uav_id: int | None = None,
                 acl: dict | None = None) -> "SessionSpec":
        """``role`` is ``"coordinator"`` or ``"agent"``; ``network`` a :class:`NetworkParams`,
        ``security`` a :class:`SecurityParams` (None = plain links), ``uav_id`` the agent's UAV
        (its certificate, user and password file), ``acl`` the coordinator's access-control section."""
        tls = usrpwd = None
        if security is not None:
            tls, usrpwd = _security_tables(security, role, uav_id)
        return cls(mode=getattr(network, f"{role}_mode"), listen=tuple(getattr(network, f"{role}_listen")),
                   connect=tuple(getattr(network, f"{role}_connect")),
                   multicast_scouting=network.multicast_scouting, connect_timeout_ms=network.connect_timeout_ms,
                   retry_init_ms=network.retry_init_ms, retry_max_ms=network.retry_max_ms,
                   lease_ms=network.lease_ms, tls=tls, usrpwd=usrpwd, acl=acl)


def _security_tables(security, role: str, uav_id: int | None) -> tuple[dict | None, dict | None]:
    """Zenoh's ``transport/link/tls`` and ``transport/auth/usrpwd`` tables for one role; every file checked
    first (:func:`agent.fleet.config.security_files`: a missing, unreadable or malformed one is a ConfigError
    naming the key, the path and the fix, before any session opens)."""
    from pathlib import Path

    from agent.fleet.config import security_files

    files = security_files(security, role, uav_id)
    tls = usrpwd = None
    who = "coordinator" if role == "coordinator" else "agent"
    if security.tls:
        cert, key = files[f"{who}_certificate"], files[f"{who}_private_key"]
        # the same identity whether this session listens or dials: mutual TLS both ways
        tls = {"root_ca_certificate": files["ca_certificate"], "enable_mtls": True,
               "listen_certificate": cert, "listen_private_key": key,
               "connect_certificate": cert, "connect_private_key": key, "verify_name_on_connect": True}
    if security.usrpwd:
        if role == "coordinator":
            usrpwd = {"dictionary_file": files["coordinator_users_file"]}
        else:
            password = Path(files["agent_password_file"]).read_text().strip()
            usrpwd = {"user": security.agent_user.replace("{id}", str(uav_id)), "password": password}
    return tls, usrpwd


# --------------------------------------------------------------------------------------------
# Inbox: Zenoh thread -> asyncio consumer
# --------------------------------------------------------------------------------------------


class Inbox(Generic[T]):
    """A thread-safe deque filled by Zenoh callbacks and drained by one asyncio consumer.

    ``maxlen`` set: drop-oldest (telemetry), or with ``refuse_newest`` a full inbox refuses the new
    item (counted in ``stats.dropped``; for topics the sender re-sends until acknowledged).
    ``maxlen`` None: unbounded (lossless).
    """

    def __init__(self, loop: asyncio.AbstractEventLoop, topic: str, maxlen: int | None, stats: FleetLinkStats,
                 warn_depth: int = 10_000, lock: threading.Lock | None = None, refuse_newest: bool = False):
        self.topic = topic
        self.maxlen = maxlen
        self.refuse_newest = bool(refuse_newest and maxlen is not None)
        self._loop = loop
        self._dq: collections.deque = collections.deque(maxlen=None if self.refuse_newest else maxlen)
        self._lock = lock or threading.Lock()   # shared per link: it also guards the shared counters
        self._event = asyncio.Event()
        self._wake_pending = False
        self._closed = False
        self._stats = stats
        self._warn_depth = warn_depth

    # -- any thread ------------------------------------------------------------------------
    def push(self, item: T) -> bool:
        """Queue ``item``; False if it was refused (closed, or full with ``refuse_newest``)."""
        st = self._stats
        with self._lock:
            if self._closed:
                return False
            if self.maxlen is not None and len(self._dq) >= self.maxlen:
                st.dropped[self.topic] += 1
                if self.refuse_newest:
                    return False
            self._dq.append(item)
            depth = len(self._dq)
            st.received[self.topic] += 1
            if depth > st.high_water.get(self.topic, 0):
                st.high_water[self.topic] = depth
            if self.maxlen is None and depth > self._warn_depth:
                st.over_warn[self.topic] += 1
            schedule = not self._wake_pending
            self._wake_pending = True
        if schedule:
            try:
                self._loop.call_soon_threadsafe(self._wake)
            except RuntimeError:  # the loop is closed: nobody will consume any more
                pass
        return True

    # -- the loop --------------------------------------------------------------------------
    def _wake(self) -> None:
        with self._lock:
            self._wake_pending = False
        self._event.set()

    def close(self) -> None:
        with self._lock:
            self._closed = True
        self._event.set()

    def __len__(self) -> int:
        return len(self._dq)

    def get_nowait(self) -> T | None:
        with self._lock:
            return self._dq.popleft() if self._dq else None

    def drain(self) -> list[T]:
        with self._lock:
            out = list(self._dq)
            self._dq.clear()
            return out

    async def get(self) -> T:
        """The next item; raises :class:`LinkClosed` once closed and empty."""
        while True:
            with self._lock:
                if self._dq:
                    return self._dq.popleft()
                if self._closed:
                    raise LinkClosed(f"inbox {self.topic}: link closed")
                self._event.clear()
            await self._event.wait()

    def __aiter__(self):
        return self

    async def __anext__(self) -> T:
        try:
            return await self.get()
        except LinkClosed:
            raise StopAsyncIteration from None


class FairInbox(Inbox[T]):
    """An :class:`Inbox` with one queue per sender, served round-robin: each sender's queue is bounded by
    ``maxlen`` with the inbox's policy (drop its oldest, or refuse its newest), so a flooding sender fills and
    drops only its own queue, and another sender's next message waits for at most one message of each other
    sender. ``dropped_by_sender`` counts per sender; at most ``max_senders`` senders (a new one beyond is refused)."""

    def __init__(self, loop, topic, maxlen, stats, warn_depth=10_000, lock=None, refuse_newest=False, *,
                 max_senders: int = 4096):
        super().__init__(loop, topic, maxlen, stats, warn_depth, lock, refuse_newest)
        self.refuse_newest = bool(refuse_newest and maxlen is not None)
        self.max_senders = int(max_senders)
        self._per: dict[Any, collections.deque] = {}
        self._ready: collections.deque = collections.deque()   # senders with queued items, in service order
        self._n = 0
        self.dropped_by_sender: collections.Counter = collections.Counter()

    def push(self, item: T, sender: Any = None) -> bool:
        st = self._stats
        with self._lock:
            if self._closed:
                return False
            dq = self._per.get(sender)
            if dq is None:
                if len(self._per) >= self.max_senders:
                    st.dropped[self.topic] += 1
                    self.dropped_by_sender["<too many senders>"] += 1
                    return False
                dq = self._per[sender] = collections.deque()
            if self.maxlen is not None and len(dq) >= self.maxlen:
                st.dropped[self.topic] += 1
                self.dropped_by_sender[sender] += 1
                if self.refuse_newest:
                    return False
                dq.popleft()
                self._n -= 1
            if not dq:
                self._ready.append(sender)
            dq.append(item)
            self._n += 1
            st.received[self.topic] += 1
            if len(dq) > st.high_water.get(self.topic, 0):
                st.high_water[self.topic] = len(dq)
            if self.maxlen is None and len(dq) > self._warn_depth:
                st.over_warn[self.topic] += 1
            schedule = not self._wake_pending
            self._wake_pending = True
        if schedule:
            try:
                self._loop.call_soon_threadsafe(self._wake)
            except RuntimeError:
                pass
        return True

    def _take(self):
        """The next item round-robin (under the lock); the inbox must not be empty."""
        s = self._ready.popleft()
        dq = self._per[s]
        item = dq.popleft()
        self._n -= 1
        if dq:
            self._ready.append(s)
        return item

    def __len__(self) -> int:
        return self._n

    def get_nowait(self) -> T | None:
        with self._lock:
            return self._take() if self._n else None

    def drain(self) -> list[T]:
        with self._lock:
            out = [self._take() for _ in range(self._n)]
            return out

    async def get(self) -> T:
        while True:
            with self._lock:
                if self._n:
                    return self._take()
                if self._closed:
                    raise LinkClosed(f"inbox {self.topic}: link closed")
                self._event.clear()
            await self._event.wait()


# --------------------------------------------------------------------------------------------
# The link
# --------------------------------------------------------------------------------------------


_PLAIN_WARNED: list[str] = []


class ZenohLink:
    """One Zenoh session bridged into the running asyncio loop; use as ``async with``."""

    def __init__(self, spec: SessionSpec, *, name: str = "zenoh", lossless_warn: int = 10_000):
        self.spec = spec
        self.name = name
        self.stats = FleetLinkStats()
        self.lossless_warn = lossless_warn
        self.session: zenoh.Session | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._entities: list[Any] = []
        self._inboxes: list[Inbox] = []
        self._publishers: dict[tuple[str, bool], Any] = {}
        self._stats_lock = threading.Lock()
        self._closed = False

    # ------------------------------------------------------------------ lifecycle
    async def open(self) -> "ZenohLink":
        self._loop = asyncio.get_running_loop()
        if not self.spec.tls and not _PLAIN_WARNED:   # once per process: the first plain session says it
            _PLAIN_WARNED.append(self.name)
            log.warning("%s: plain Zenoh session (no TLS, no authentication) on %s: any local process can join "
                        "and forge; the secure default is configs/fleet.toml", self.name,
                        list(self.spec.listen) + list(self.spec.connect))
        conf = self.spec.to_zenoh_config()
        try:  # opening may wait for a router (client mode): keep the loop free
            self.session = await asyncio.to_thread(zenoh.open, conf)
        except zenoh.ZError as exc:
            raise LinkError(f"{self.name}: cannot open a Zenoh {self.spec.mode} session "
                            f"(listen {list(self.spec.listen)}, connect {list(self.spec.connect)}): {exc}; "
                            "is the router/coordinator endpoint right and reachable?") from None
        return self

    async def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for inbox in self._inboxes:
            inbox.close()
        for ent in reversed(self._entities):
            try:
                ent.undeclare()
            except Exception:  # already gone with the session
                pass
        self._entities.clear()
        self._publishers.clear()
        if self.session is not None:
            session, self.session = self.session, None
            await asyncio.to_thread(session.close)

    async def __aenter__(self) -> "ZenohLink":
        return await self.open()

    async def __aexit__(self, *exc) -> None:
        await self.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def _require(self) -> zenoh.Session:
        if self.session is None or self._closed:
            raise LinkClosed(f"{self.name}: link is not open")
        return self.session

    def _inbox(self, topic: str, maxlen: int | None, refuse_newest: bool = False) -> Inbox:
        inbox = Inbox(self._loop, topic, maxlen, self.stats, self.lossless_warn, self._stats_lock, refuse_newest)
        self._inboxes.append(inbox)
        return inbox

    def _reject(self, topic: str, reason: str, detail: str) -> None:
        with self._stats_lock:
            self.stats.rejected[reason] += 1
            self.stats.rejected_by_topic[(topic, reason)] += 1
        log.debug("%s: rejected on %s (%s): %s", self.name, topic, reason, detail)

    # ------------------------------------------------------------------ subscriptions
    def subscribe(self, key_expr: str, decode: Callable[[str, bytes], T], *, topic: str,
                  policy: Policy, maxsize: int = 256, admit: Callable[[str, int], str | None] | None = None,
                  sender: Callable[[str], Any] | None = None, max_senders: int = 4096) -> Inbox[T]:
        """Decoded samples of ``key_expr`` into a new inbox (``decode(key, payload)`` on Zenoh's thread).

        ``admit(key, size)``, if given, runs first (before the payload is even copied) and returns a reject
        reason (counted) or None: the place for per-sender rate and size limits. ``sender(key)``, if given,
        names the sample's sender identity: the inbox then keeps one queue per sender (each ``maxsize``, same
        policy; at most ``max_senders``) served round-robin, so one sender's flood drops or refuses only its
        own messages and never queues another's behind it.
        """
        session = self._require()
        maxlen = None if policy is Policy.LOSSLESS else maxsize
        if sender is None:
            inbox = self._inbox(topic, maxlen, policy is Policy.BOUNDED)
        else:
            inbox = FairInbox(self._loop, topic, maxlen, self.stats, self.lossless_warn, self._stats_lock,
                              policy is Policy.BOUNDED, max_senders=max_senders)
            self._inboxes.append(inbox)

        def on_sample(sample) -> None:  # Zenoh thread: never raise, never block, never call Zenoh
            try:
                key = str(sample.key_expr)
                if admit is not None:
                    why = admit(key, len(sample.payload))
                    if why is not None:
                        self._reject(topic, why, key)
                        return
                payload = bytes(sample.payload)
                msg = decode(key, payload)
            except MessageError as exc:
                self._reject(topic, exc.reject.value, str(exc))
                return
            except Exception as exc:  # a decoder bug must not kill Zenoh's thread either
                self._reject(topic, "internal", repr(exc))
                return
            if sender is None:
                inbox.push(msg)
            else:
                inbox.push(msg, sender(key))

        self._entities.append(session.declare_subscriber(key_expr, on_sample))
        return inbox

    def subscribe_liveliness(self, key_expr: str, *, topic: str, history: bool = True,
                             maxsize: int | None = None) -> Inbox[Presence]:
        """Liveliness tokens matching ``key_expr`` appearing / disappearing (lossless, or at most
        ``maxsize`` queued: beyond that the newest change is refused and counted)."""
        session = self._require()
        inbox = self._inbox(topic, maxsize, maxsize is not None)

        def on_sample(sample) -> None:
            try:
                inbox.push(Presence(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT, time.time()))
            except Exception as exc:  # pragma: no cover - defensive
                self._reject(topic, "internal", repr(exc))

        self._entities.append(session.liveliness().declare_subscriber(key_expr, on_sample, history=history))
        return inbox

    def declare_token(self, key: str):
        token = self._require().liveliness().declare_token(key)
        self._entities.append(token)
        return token

    def declare_queryable(self, key_expr: str, *, topic: str, maxsize: int | None = None) -> Inbox:
        """Queries on ``key_expr`` into an inbox (lossless, or at most ``maxsize`` queued: a query beyond
        that is answered with an error at once); the consumer replies with :meth:`reply`."""
        session = self._require()
        inbox = self._inbox(topic, maxsize, maxsize is not None)

        def on_query(q) -> None:
            if not inbox.push(q):
                try:
                    q.reply_err(b"busy")
                except Exception:
                    pass
                finally:
                    q.drop()

        self._entities.append(session.declare_queryable(key_expr, on_query))
        return inbox

    def reply(self, query, key: str, payload: bytes) -> bool:
        """Answer and finalize a query taken from a queryable inbox (on the loop thread)."""
        try:
            query.reply(key, payload)
            return True
        except zenoh.ZError as exc:
            log.debug("%s: reply on %s failed: %s", self.name, key, exc)
            return False
        finally:
            query.drop()

    async def query(self, selector: str, decode: Callable[[str, bytes], T], *, topic: str,
                    timeout_s: float = 2.0) -> list[T]:
        """``session.get`` bridged: the decoded OK replies (bad ones counted) once the query completes."""
        session = self._require()
        inbox: Inbox = self._inbox(topic, None)
        done = asyncio.Event()
        loop = self._loop

        def on_reply(reply) -> None:
            try:
                ok = reply.ok
                if ok is None:
                    self._reject(topic, "reply_error", "error reply")
                    return
                inbox.push(decode(str(ok.key_expr), bytes(ok.payload)))
            except MessageError as exc:
                self._reject(topic, exc.reject.value, str(exc))
            except Exception as exc:
                self._reject(topic, "internal", repr(exc))

        def on_done() -> None:
            try:
                loop.call_soon_threadsafe(done.set)
            except RuntimeError:
                pass

        session.get(selector, zenoh.handlers.Callback(on_reply, on_done), timeout=timeout_s)
        try:
            await asyncio.wait_for(done.wait(), timeout_s + 1.0)
        except asyncio.TimeoutError:
            pass
        out = inbox.drain()
        inbox.close()
        self._inboxes.remove(inbox)
        return out

    # ------------------------------------------------------------------ publishing
    def put(self, key: str, payload: bytes, *, topic: str, lossless: bool = False) -> bool:
        """Publish ``payload`` on ``key``; False (counted) if the session is closed or the put fails."""
        if self._closed or self.session is None:
            self.stats.publish_errors[topic] += 1
            return False
        try:
            pub = self._publishers.get((key, lossless))
            if pub is None:
                cc = zenoh.CongestionControl.BLOCK if lossless else zenoh.CongestionControl.DROP
                prio = zenoh.Priority.DATA_HIGH if lossless else zenoh.Priority.DATA
                pub = self.session.declare_publisher(key, congestion_control=cc, priority=prio, express=True)
                self._publishers[(key, lossless)] = pub
                self._entities.append(pub)
            pub.put(payload)
        except zenoh.ZError as exc:
            self.stats.publish_errors[topic] += 1
            log.debug("%s: put on %s failed: %s", self.name, key, exc)
            return False
        self.stats.published[topic] += 1
        return True

    def put_raw(self, key: str, payload: bytes) -> bool:
        """Publish without a declared publisher (fuzzing / tools)."""
        try:
            self._require().put(key, payload)
            return True
        except zenoh.ZError:
            return False


# --------------------------------------------------------------------------------------------
# A standalone router (deployment: zenohd is not packaged)
# --------------------------------------------------------------------------------------------


async def consume(inbox, handler, counters, who: str) -> None:
    """Feed every item of a bridged inbox to ``handler`` on the loop; a failing item is counted
    (``counters["handler_errors"]``) and logged, and never stops the consumer."""
    async for item in inbox:
        try:
            handler(item)
        except Exception:
            counters["handler_errors"] += 1
            log.exception("%s: handler %s failed", who, getattr(handler, "__name__", handler))


async def cancel_and_wait(tasks: list) -> None:
    """Cancel the consumer tasks of a peer and wait for each to end; empties ``tasks``."""
    for t in tasks:
        t.cancel()
    for t in tasks:
        try:
            await t
        except (asyncio.CancelledError, LinkClosed):
            pass
        except Exception:  # a task that had died: logged, and the shutdown goes on (sessions still close)
            log.exception("task %s had failed", t.get_name())
    tasks.clear()


async def serve_router(listen: tuple[str, ...], stop: asyncio.Event, *, tls: dict | None = None,
                       usrpwd: dict | None = None, acl: dict | None = None) -> None:
    """Run a zenoh-python session in router mode on ``listen`` until ``stop`` is set."""
    spec = SessionSpec(mode="router", listen=tuple(listen), tls=tls, usrpwd=usrpwd, acl=acl)
    async with ZenohLink(spec, name="router"):
        await stop.wait()


def router_security(certs_dir: str, *, users: bool = True) -> tuple[dict, dict | None, dict]:
    """TLS (the ``coordinator`` certificate: clients verify the router's name), user/password and ACL tables
    from the folder ``ewr certs --out DIR`` wrote (``acl.json5`` is JSON)."""
    from pathlib import Path

    d = Path(certs_dir)
    need = ["ca.pem", "coordinator.pem", "coordinator.key", "acl.json5"] + (["users.txt"] if users else [])
    missing = [n for n in need if not (d / n).is_file()]
    if missing:
        raise LinkError(f"{d}: missing {', '.join(missing)} (run 'ewr certs --out {d} --uavs N')")
    tls = {"root_ca_certificate": str(d / "ca.pem"), "enable_mtls": True,
           "listen_certificate": str(d / "coordinator.pem"), "listen_private_key": str(d / "coordinator.key")}
    try:
        acl = json.loads((d / "acl.json5").read_text())["access_control"]
    except (ValueError, KeyError) as exc:
        raise LinkError(f"{d / 'acl.json5'}: not the access_control document ewr certs writes ({exc})") from None
    return tls, ({"dictionary_file": str(d / "users.txt")} if users else None), acl


def main(argv: list[str] | None = None) -> int:  # pragma: no cover - thin CLI
    ap = argparse.ArgumentParser(prog="python -m agent.adapters.zenoh_link",
                                 description="a Zenoh router (zenoh-python session in router mode); SIGTERM/SIGINT "
                                             "close it cleanly")
    ap.add_argument("--listen", action="append", default=None,
                    help="endpoint, e.g. tls/192.168.10.1:7447 (repeatable; default tcp/127.0.0.1:7447)")
    ap.add_argument("--certs", default=None, metavar="DIR",
                    help="secure router: mutual TLS, user/password and the fleet ACL from 'ewr certs --out DIR'")
    ap.add_argument("--no-users", action="store_true", help="with --certs: certificates and ACL only")
    args = ap.parse_args(argv)
    listen = tuple(args.listen or ["tcp/127.0.0.1:7447"])
    tls = usrpwd = acl = None
    if args.certs:
        try:
            tls, usrpwd, acl = router_security(args.certs, users=not args.no_users)
        except LinkError as exc:
            print(f"router: {exc}", file=sys.stderr)
            return 2
        if any(not e.startswith("tls/") for e in listen):
            ap.error("--certs needs tls/ endpoints")

    async def run() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        await serve_router(listen, stop, tls=tls, usrpwd=usrpwd, acl=acl)

    try:
        asyncio.run(run())
    except LinkError as exc:
        print(f"router: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
