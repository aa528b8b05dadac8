"""The agent's link to its vehicle: a lock on the vehicle (not on an address), heartbeats out, commands
with their own ACKs.

The lock (a gate the UDP adapter asks about every frame, :meth:`VehicleLink.admit`):

- identity = the autopilot's system and component id (``[link] vehicle_sysid`` / ``vehicle_compid``), plus
  the signing key when one is configured; a frame of another system or component never takes or moves it;
- states ``unlocked`` -> ``candidate`` (an address that sent the vehicle's HEARTBEAT) -> ``locked`` (frames
  from the locked address reach the agent; every other address is dropped and counted ``wrong_address``);
- with a signing key, a signed frame counts for a candidate only if it is FRESH: its signing timestamp (10 us
  units since 2015-01-01 UTC) is ahead of every signed frame seen before on this link and not more than
  ``signing_skew_s`` behind the local clock; and the candidate must answer a CHALLENGE before the lock holds: a
  signed TIMESYNC request (tc1 = 0) sent to that address whose ts1 is a random 62-bit nonce, answered by a
  fresh signed TIMESYNC from the vehicle's ids echoing that nonce (ArduPilot's GCS_MAVLINK::handle_timesync
  and PX4's timesync answer every request with tc1 = 0 and echo ts1; sim_bridge does the same). A replayed
  signed frame, however valid its signature and recent its timestamp, cannot echo a nonce drawn after it was
  recorded: it never takes or moves the lock (an answer that is an ACK or AUTOPILOT_VERSION would be: a
  recording of the agent's previous session would do);
- without signing (or for unsigned frames with ``require_signing = false``) the first vehicle HEARTBEAT
  takes the lock: spoofable by anyone who can reach the port first (logged, and a preflight WARN);
- the lock FOLLOWS the vehicle to a new address (a router restarted on another source port): once the
  locked address has been silent for ``move_after_silence_s`` and the new address is a candidate that
  qualifies (signed: fresh frames and the challenge answered there; unsigned: two HEARTBEATs), logged as
  ``vehicle_moved`` with the old and new address.

A configured ``vehicle_address`` or a ``udpout`` endpoint pins the address (it never moves); TCP and serial
are one peer by construction.

COMMAND_ACK (:meth:`on_command_ack`): completes the agent's pending request only when its command matches and
its target_system / target_component are the agent's own ids. Both autopilots' recorded sessions
(/work/shared/data/ardupilot-sitl, px4-sitl: every COMMAND_ACK) name the requester in those fields (1/191 for
the companion, 255/230 for MAVProxy); an ACK addressed to anyone else, a target of 0 included, is another
client's (counted ``ack_not_ours``) and never completes or fails the agent's request.

An ACK names only the command, so the vehicle's answer to a resent copy of an earlier request can arrive after
that request is over, while a later request of the same command waits: it would be taken as the later one's
(seen under load: SET_MESSAGE_INTERVAL of VFR_HUD "refused" by the FAILED answer to a resend for WIND). The link
counts the copies of each request still unanswered; a later request of that command with other parameters is
sent once those answers are in (an answer to a copy already answered is counted ``ack_late``), or after ``command_timeout_s`` at most (counted
``ack_drain_timeouts``); a request identical to the earlier one is sent at once (an answer to either is its own).

The UDP socket's receive buffer is widened to :data:`UDP_RCVBUF_BYTES` (the kernel caps it at
``net.core.rmem_max``): the kernel queues every datagram that arrives while the agent's event loop is busy or
descheduled, and with Linux's default (``rmem_default``, 208 KiB, about 270 MAVLink datagrams) a stall of a
fraction of a second behind a high-rate stream (a router forwarding everything, an accelerated SITL) overflows
it, and the kernel drops whatever comes next, COMMAND_ACKs included. The granted size and the kernel's drop
count for the socket (``/proc/net/udp``) are in :meth:`VehicleLink.socket_report`. A longer queue alone would
make every ACK wait behind the stale telemetry ahead of it (asyncio reads one datagram per loop iteration, and
each costs a decode), so the link catches up (:class:`CatchUpLink`): at each read it also takes every datagram
already queued, and when more than :data:`CATCH_UP_BACKLOG` are (the agent fell behind by more than the default
buffer held), periodic telemetry from the vehicle is handled at its newest frame per message and sender only
(counted ``superseded``); every other frame (COMMAND_ACK, HEARTBEAT, STATUSTEXT, EVENT, PARAM_VALUE, the
mission protocol) is handled, in order.
"""

from __future__ import annotations

import asyncio
import logging
import math
import os
import secrets
import socket
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mav

from agent.adapters.mavlink_link import (
    COMPANION_COMPONENT,
    MavlinkLink,
    load_signing_key,
    open_link,
    parse_address,
    parse_endpoint,
    signing_timestamp_now,
    signing_timestamp_of,
)
from agent.runtime.common import CommandError

log = logging.getLogger(__name__)

MAX_CANDIDATES = 8
UDP_RCVBUF_BYTES = 1 << 22         # 4 MiB asked (the sim_bridge's own socket asks the same)
CATCH_UP_BACKLOG = 256             # datagrams queued at once beyond which stale telemetry is caught up
CATCH_UP_MAX_READ = 8192           # datagrams taken from the socket per read at most
# periodic state whose newest frame supersedes the older ones: SYS_STATUS, GPS_RAW_INT, ATTITUDE,
# LOCAL_POSITION_NED, GLOBAL_POSITION_INT, MISSION_CURRENT, RC_CHANNELS, VFR_HUD, BATTERY_STATUS, WIND, WIND_COV,
# HOME_POSITION, EXTENDED_SYS_STATE (not HEARTBEAT: a mode it shows for a moment is a pilot's)
SUPERSEDED_MSG_IDS = frozenset({1, 24, 30, 32, 33, 42, 65, 74, 147, 168, 231, 242, 245})
SPOOFABLE = ("first-peer lock: the link locks onto the first sender of the vehicle's HEARTBEAT and follows "
             "it after silence; without MAVLink 2 signing (require_signing = true) anyone who reaches the port "
             "can take it (spoofable)")


@dataclass
class _Candidate:
    first_wall: float
    last_wall: float = -math.inf       # the latest qualifying HEARTBEAT
    heartbeats: int = 0
    signed: bool = False
    challenge_wall: float = -math.inf  # when the latest challenge went out
    challenges: int = 0
    nonces: tuple[int, ...] = ()       # the latest challenges' TIMESYNC ts1 (a late answer still counts)
    answered_wall: float = -math.inf   # when a fresh signed answer came back


class CatchUpLink(MavlinkLink):
    """The vehicle's UDP link that catches up after a stall (see the module docstring): every read also takes what
    is already queued on the socket (through a duplicate of its descriptor: asyncio's transport reads one datagram
    per loop iteration), and a backlog of more than :data:`CATCH_UP_BACKLOG` datagrams is handled with its periodic
    telemetry from the locked peer at the newest frame per (sender, message) only."""

    _rx: socket.socket | None = None

    def connection_made(self, transport) -> None:
        super().connection_made(transport)
        try:
            self._rx = socket.socket(fileno=os.dup(transport.get_extra_info("socket").fileno()))
            self._rx.setblocking(False)
        except (OSError, AttributeError):      # the one-datagram-per-iteration read stays
            self._rx = None

    def connection_lost(self, exc) -> None:
        self._close_rx()

    def close(self) -> None:
        self._close_rx()
        super().close()

    def _close_rx(self) -> None:
        if self._rx is not None:
            self._rx.close()
            self._rx = None

    def datagram_received(self, data: bytes, addr) -> None:
        batch = [(data, addr)]
        rx = self._rx
        while rx is not None and len(batch) < CATCH_UP_MAX_READ:
            try:
                batch.append(rx.recvfrom(65535))
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                self.stats.rejected["socket_error"] += 1
                break
        if len(batch) > CATCH_UP_BACKLOG:
            batch = self.catch_up(batch)
        for d, a in batch:
            super().datagram_received(d, a)

    def catch_up(self, batch: list[tuple[bytes, tuple]]) -> list[tuple[bytes, tuple]]:
        """``batch`` without the periodic telemetry frames a newer one of the same sender and message follows."""
        keys = [self._superseding_key(d, a) for d, a in batch]
        last = {k: i for i, k in enumerate(keys) if k is not None}
        out = [b for i, (b, k) in enumerate(zip(batch, keys)) if k is None or last[k] == i]
        self.stats.rejected["superseded"] += len(batch) - len(out)
        return out

    def _superseding_key(self, d: bytes, addr) -> tuple | None:
        """(system, component, message id) of a datagram from the locked peer that is exactly one frame of
        periodic telemetry (:data:`SUPERSEDED_MSG_IDS`), read from its header; else None (handled in any case)."""
        if not self.locked or tuple(addr[:2]) != self.peer:
            return None
        n = len(d)
        if n >= 12 and d[0] == 0xFD:
            if n != 12 + d[1] + (13 if d[2] & 0x01 else 0):
                return None
            sysid, compid, msgid = d[5], d[6], d[7] | (d[8] << 8) | (d[9] << 16)
        elif n >= 8 and d[0] == 0xFE:
            if n != 8 + d[1]:
                return None
            sysid, compid, msgid = d[3], d[4], d[5]
        else:
            return None
        return (sysid, compid, msgid) if msgid in SUPERSEDED_MSG_IDS else None


class _Owed:
    """The copies of one request sent and answered (COMMAND_ACKs taken while it waited, and after it)."""

    __slots__ = ("key", "copies", "answered", "active", "drained")

    def __init__(self, key: bytes):
        self.key = key                     # the request's command frame, parameters (NaN compares equal here)
        self.copies = 0
        self.answered = 0
        self.active = True                 # the request still waits for its ACK
        self.drained = asyncio.Event()     # every copy answered, after the request was over


class VehicleLink:
    """The vehicle link of one agent (see the module docstring). ``send(msg) -> bool`` sends to the locked
    peer (the agent's ``_send``); ``check()`` raises out of a command wait (stop request, reboot);
    ``log_write(record)`` is the flight log; ``counters`` the agent's (commands, command_retries)."""

    def __init__(self, lp, *, send: Callable[[object], bool], check: Callable[[], None] = lambda: None,
                 log_write: Callable[[dict], None] = lambda rec: None, counters: dict | None = None,
                 clock: Callable[[], float] = time.monotonic):
        self.lp = lp
        self.sysid, self.compid = int(lp.vehicle_sysid), int(lp.vehicle_compid)
        self.own = (int(lp.vehicle_sysid), COMPANION_COMPONENT)   # the agent's ids (source of its frames)
        self.key = read_link_key(lp)
        self._send, self._check, self._log = send, check, log_write
        self.counters = counters if counters is not None else {}
        self.clock = clock
        self.adapter: MavlinkLink | None = None
        self.candidates: dict[tuple[str, int], _Candidate] = {}
        self.peer_wall = -math.inf         # the latest accepted frame from the locked address
        self.max_sig_ts = -1               # the latest signing timestamp accepted on this link
        self.authenticated = False         # the lock holds by a challenge answered with the key
        self.moves: list[dict] = []
        self._acks: dict[int, asyncio.Future] = {}
        self._cmd_locks: dict[int, asyncio.Lock] = {}   # one request per command id at a time: its ACK is its own
        self._owed: dict[int, _Owed] = {}                # command id -> the last request's unanswered copies
        self._skew_logged = False

    # ------------------------------------------------------------------ opening
    def report(self) -> dict:
        """The lock at the end of a run (the flight log's ``end`` record)."""
        ad = self.adapter
        return {"state": self.state, "peer": _fmt(ad.peer) if ad is not None else None,
                "authenticated": self.authenticated, "moves": len(self.moves)}

    def socket_report(self) -> dict:
        """The UDP socket's receive buffer (bytes granted) and the datagrams the kernel dropped for it (a full
        buffer: the agent's loop was stalled behind a fast stream; None where the OS does not say); empty for
        TCP, serial or a closed link (the flight log's ``end`` record)."""
        sock = _udp_socket(self.adapter)
        if sock is None:
            return {}
        try:
            return {"udp_rcvbuf_bytes": int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)),
                    "udp_kernel_drops": udp_kernel_drops(sock)}
        except OSError:                    # closed already
            return {}

    @property
    def state(self) -> str:
        if self.adapter is not None and self.adapter.locked:
            return "locked"
        return "candidate" if self.candidates else "unlocked"

    async def open(self, spec: str, on_message) -> MavlinkLink:
        """Open ``spec`` with this lock as the UDP gate (a ``udpin`` endpoint without a configured address)."""
        lp = self.lp
        self._cmd_locks.clear()            # (bound to the loop that opens the link)
        kind = parse_endpoint(spec)[0]
        pin = parse_address(lp.vehicle_address, "vehicle_address")
        gated = kind == "udpin" and pin is None
        self.adapter = await open_link(spec, on_message, udp_cls=CatchUpLink, source_system=lp.vehicle_sysid,
                                       target_system=lp.vehicle_sysid, target_component=lp.vehicle_compid,
                                       signing_key=self.key, require_signing=lp.require_signing,
                                       lock_address=pin, gate=self if gated else None)
        rcvbuf = widen_rcvbuf(self.adapter)
        mode = ("authenticated (signed, fresh, challenge answered)" if self.key is not None and lp.require_signing
                else SPOOFABLE) if gated else ("pinned to the configured address" if kind != "tcp" and kind != "serial"
                                               else f"one {kind} peer")
        self._log({"event": "vehicle_lock_mode", "mode": mode, "spoofable": self.spoofable() and gated,
                   **({"udp_rcvbuf_bytes": rcvbuf} if rcvbuf is not None else {})})
        if gated and self.spoofable():
            log.warning("vehicle link: %s", SPOOFABLE)
        return self.adapter

    def spoofable(self) -> bool:
        """Whether the first-peer lock can be taken by an unsigned sender (no key, or unsigned frames accepted)."""
        return self.key is None or not self.lp.require_signing

    # ------------------------------------------------------------------ the gate (frames from UDP addresses)
    def admit(self, m, addr: tuple[str, int]) -> bool:
        """Called by the adapter for every frame that passed framing, system id and signature checks: True
        lets it reach the agent (it is from the locked address, or it just completed the lock)."""
        now = self.clock()
        ad = self.adapter
        ts = signing_timestamp_of(m) if self.key is not None else None
        if ad.locked and addr == ad.peer:
            self.peer_wall = now
            if ts is not None and ts > self.max_sig_ts:
                self.max_sig_ts = ts
            return True
        if m.get_srcComponent() != self.compid:
            return self._drop()
        mtype = m.get_type()
        if ts is not None:
            if not self._fresh(ts):
                ad.stats.rejected["lock_stale_signed"] += 1
                return self._drop()
            self.max_sig_ts = ts
        elif self.key is not None and self.lp.require_signing:
            return self._drop()          # (the adapter drops these already)
        cand = self.candidates.get(addr)
        if mtype == "HEARTBEAT":
            if cand is None:
                cand = self._new_candidate(addr, now)
            elif now - cand.last_wall > self.lp.heartbeat_timeout_s:   # it had gone quiet: start over
                cand.heartbeats, cand.answered_wall, cand.challenge_wall, cand.nonces = 0, -math.inf, -math.inf, ()
            cand.heartbeats += 1
            cand.last_wall = now
            cand.signed = ts is not None
            if cand.signed and not math.isfinite(cand.answered_wall) \
                    and now - cand.challenge_wall >= self.lp.command_timeout_s:
                self._challenge(addr, cand, now)
        elif cand is not None and ts is not None and self._answers(m, cand):
            cand.answered_wall = now
            self._log({"event": "vehicle_challenge_answered", "address": _fmt(addr), "by": mtype})
        else:
            return self._drop()
        return self._maybe_lock(addr, cand, now)

    def _drop(self) -> bool:
        self.adapter.stats.rejected["wrong_address"] += 1
        return False

    def _fresh(self, ts: int) -> bool:
        """Ahead of every signing timestamp seen on this link, and not more than ``signing_skew_s`` behind the
        local clock. A timestamp ahead of the clock is accepted: a replay is always behind, only the key holder
        can sign ahead, and an accelerated SITL's GPS-fed signing clock runs ahead of wall time."""
        if ts <= self.max_sig_ts:
            return False
        skew_s = (signing_timestamp_now() - ts) / 1e5
        if skew_s > self.lp.signing_skew_s:
            if not self._skew_logged:
                self._skew_logged = True
                self._log({"event": "signing_clock_skew", "skew_s": round(skew_s, 1),
                           "limit_s": self.lp.signing_skew_s})
            return False
        return True

    @staticmethod
    def _answers(m, cand: _Candidate) -> bool:
        """The (fresh, signed: checked by the caller) answer to a challenge: TIMESYNC echoing its nonce."""
        return m.get_type() == "TIMESYNC" and int(m.ts1) in cand.nonces

    def _new_candidate(self, addr, now: float) -> _Candidate:
        if len(self.candidates) >= MAX_CANDIDATES:
            del self.candidates[min(self.candidates, key=lambda a: self.candidates[a].last_wall)]
        cand = self.candidates[addr] = _Candidate(first_wall=now)
        self._log({"event": "vehicle_candidate", "address": _fmt(addr),
                   "locked_to": _fmt(self.adapter.peer) if self.adapter.locked else None})
        return cand

    def _challenge(self, addr, cand: _Candidate, now: float) -> None:
        """A signed TIMESYNC request to ``addr`` with a fresh random nonce in ts1."""
        nonce = secrets.randbits(62) | 1
        if self.adapter.send_to(mav.MAVLink_timesync_message(0, nonce), addr):
            cand.challenge_wall = now
            cand.challenges += 1
            cand.nonces = (cand.nonces + (nonce,))[-3:]

    def _maybe_lock(self, addr, cand: _Candidate, now: float) -> bool:
        ad, lp = self.adapter, self.lp
        if cand.signed:
            ok = math.isfinite(cand.answered_wall) and now - cand.last_wall <= lp.heartbeat_timeout_s
        elif self.key is not None and lp.require_signing:
            ok = False
        else:
            ok = cand.heartbeats >= (2 if ad.locked else 1)
        if not ok:
            return self._drop()
        if ad.locked:
            silent_s = now - self.peer_wall
            if silent_s < lp.move_after_silence_s:
                return self._drop()
            old = ad.peer
            rec = {"event": "vehicle_moved", "old": _fmt(old), "new": _fmt(addr), "silent_s": round(silent_s, 2),
                   "authenticated": cand.signed}
            self.moves.append(rec)
            self.counters["vehicle_moves"] = self.counters.get("vehicle_moves", 0) + 1
            log.warning("vehicle moved from %s to %s (silent %.1f s)", _fmt(old), _fmt(addr), silent_s)
        else:
            rec = {"event": "vehicle_locked", "address": _fmt(addr), "authenticated": cand.signed,
                   "challenges": cand.challenges}
            if not cand.signed:
                rec["warning"] = SPOOFABLE
        self._log(rec)
        ad.move_to(addr)
        self.authenticated = cand.signed
        self.peer_wall = now
        self.candidates.clear()
        return True

    # ------------------------------------------------------------------ commands
    def on_command_ack(self, m) -> None:
        """COMMAND_ACK from the vehicle: completes the agent's pending request of that command, only if it is
        addressed to the agent (see the module docstring)."""
        if (int(m.target_system), int(m.target_component)) != self.own:
            if self.adapter is not None:
                self.adapter.stats.rejected["ack_not_ours"] += 1
            return
        cmd = int(m.command)
        owed = self._owed.get(cmd)
        fut = self._acks.get(cmd)
        if fut is not None and not fut.done():
            fut.set_result(int(m.result))
        elif owed is not None and owed.copies > owed.answered:
            self.counters["ack_late"] = self.counters.get("ack_late", 0) + 1   # to a copy already answered
        if owed is not None and owed.copies > owed.answered:
            owed.answered += 1
            if not owed.active and owed.copies <= owed.answered:
                owed.drained.set()

    async def command(self, cmd: int, params=(0, 0, 0, 0, 0, 0, 0), *, use_int: bool = False, frame: int = 0,
                      name: str = "") -> int:
        """COMMAND_LONG / COMMAND_INT, wait ``command_timeout_s`` for the agent's own COMMAND_ACK, resend up to
        ``command_retries`` times (COMMAND_LONG with confirmation incremented, as MAVSDK; IN_PROGRESS is resent
        like silence). A refusal raises :class:`CommandError` with its result, silence with None. Two requests
        of the same command wait for each other, so that an ACK (which names only the command) is unambiguous."""
        loop = asyncio.get_running_loop()
        lock = self._cmd_locks.setdefault(cmd, asyncio.Lock())
        async with lock:
            key = struct.pack(f"<?i{len(params)}d", bool(use_int), int(frame), *(float(x) for x in params))
            await self._drain_late_acks(cmd, key)
            owed = self._owed[cmd] = _Owed(key)
            try:
                return await self._command(cmd, params, use_int, frame, name, loop, owed)
            finally:
                owed.active = False
                if owed.copies <= owed.answered:
                    owed.drained.set()

    async def _drain_late_acks(self, cmd: int, key: bytes) -> None:
        """Before a request of ``cmd`` with other parameters than the last one, wait (``command_timeout_s`` at
        most) for the answers still owed to the last one's copies (see the module docstring)."""
        owed = self._owed.get(cmd)
        if owed is None or owed.key == key or owed.drained.is_set():
            return
        try:
            await asyncio.wait_for(owed.drained.wait(), self.lp.command_timeout_s)
        except asyncio.TimeoutError:           # lost, or later still: this request's wait starts now
            self.counters["ack_drain_timeouts"] = self.counters.get("ack_drain_timeouts", 0) + 1

    async def _command(self, cmd, params, use_int, frame, name, loop, owed: _Owed) -> int:
        lp = self.lp
        for attempt in range(lp.command_retries + 1):
            self._check()
            fut = loop.create_future()
            self._acks[cmd] = fut
            if use_int:
                p = list(params)
                msg = mav.MAVLink_command_int_message(self.sysid, self.compid, frame, cmd, 0, 0,
                                                      p[0], p[1], p[2], p[3], int(p[4]), int(p[5]), p[6])
            else:
                msg = mav.MAVLink_command_long_message(self.sysid, self.compid, cmd, attempt, *params)
            if self._send(msg) is not False:   # (a copy that never left is owed no answer)
                owed.copies += 1
            self.counters["commands"] = self.counters.get("commands", 0) + 1
            if attempt:
                self.counters["command_retries"] = self.counters.get("command_retries", 0) + 1
            try:
                result = await asyncio.wait_for(fut, lp.command_timeout_s)
            except asyncio.TimeoutError:
                continue
            finally:
                self._acks.pop(cmd, None)
            if result == mav.MAV_RESULT_IN_PROGRESS:
                continue
            if result != mav.MAV_RESULT_ACCEPTED:
                raise CommandError(result, name or str(cmd))
            return result
        raise CommandError(None, name or str(cmd))

    # ------------------------------------------------------------------ heartbeats out
    async def heartbeat_task(self) -> None:
        """Our HEARTBEAT (MAV_TYPE_ONBOARD_CONTROLLER, component 191) every ``heartbeat_period_s`` to the peer."""
        while True:
            self._send(mav.MAVLink_heartbeat_message(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID,
                                                     0, 0, mav.MAV_STATE_ACTIVE, 3))
            await asyncio.sleep(self.lp.heartbeat_period_s)


def read_link_key(lp) -> bytes | None:
    """``[link] signing_key_file``'s key (None: unsigned); a missing, unreadable or malformed file is a
    :class:`ConfigError` with the path and the fix (``ewr agent`` exits 2 before any link opens)."""
    if not lp.signing_key_file:
        return None
    return load_signing_key(lp.signing_key_file, "[link] signing_key_file")


def _udp_socket(adapter: MavlinkLink | None) -> socket.socket | None:
    if adapter is None or adapter.kind != "udp" or adapter.transport is None:
        return None
    return adapter.transport.get_extra_info("socket")


def widen_rcvbuf(adapter: MavlinkLink | None, size: int = UDP_RCVBUF_BYTES) -> int | None:
    """Ask for a ``size``-byte receive buffer on a UDP link's socket (see the module docstring); the size the
    kernel granted (None: not UDP). Logged as a warning when it is less than asked (``net.core.rmem_max``)."""
    sock = _udp_socket(adapter)
    if sock is None:
        return None
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)
    except OSError as exc:                 # the OS keeps its default
        log.warning("vehicle link: cannot set SO_RCVBUF to %d bytes: %s", size, exc)
    granted = int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))
    if granted < size:                     # (Linux reports twice the size it was asked, capped at rmem_max)
        log.warning("vehicle link: UDP receive buffer %d bytes, less than the %d asked (raise "
                    "net.core.rmem_max): a stall of the agent behind a fast stream can drop COMMAND_ACKs",
                    granted, size)
    return granted


def udp_kernel_drops(sock: socket.socket) -> int | None:
    """Datagrams the kernel dropped for ``sock`` (a full receive buffer): the ``drops`` column of
    ``/proc/net/udp`` / ``udp6`` for the socket's inode; None where that is not available (not Linux)."""
    try:
        inode = str(os.fstat(sock.fileno()).st_ino)
        for table in ("/proc/net/udp", "/proc/net/udp6"):
            with open(table) as f:
                next(f, None)
                for line in f:
                    cols = line.split()
                    if len(cols) > 12 and cols[9] == inode:
                        return int(cols[12])
    except (OSError, ValueError):
        pass
    return None


def _fmt(addr) -> str | None:
    return None if addr is None else f"{addr[0]}:{addr[1]}"
