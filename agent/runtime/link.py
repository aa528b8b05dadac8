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
"""

from __future__ import annotations

import asyncio
import logging
import math
import secrets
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
        self._skew_logged = False

    # ------------------------------------------------------------------ opening
    def report(self) -> dict:
        """The lock at the end of a run (the flight log's ``end`` record)."""
        ad = self.adapter
        return {"state": self.state, "peer": _fmt(ad.peer) if ad is not None else None,
                "authenticated": self.authenticated, "moves": len(self.moves)}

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
        self.adapter = await open_link(spec, on_message, source_system=lp.vehicle_sysid,
                                       target_system=lp.vehicle_sysid, target_component=lp.vehicle_compid,
                                       signing_key=self.key, require_signing=lp.require_signing,
                                       lock_address=pin, gate=self if gated else None)
        mode = ("authenticated (signed, fresh, challenge answered)" if self.key is not None and lp.require_signing
                else SPOOFABLE) if gated else ("pinned to the configured address" if kind != "tcp" and kind != "serial"
                                               else f"one {kind} peer")
        self._log({"event": "vehicle_lock_mode", "mode": mode, "spoofable": self.spoofable() and gated})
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
        fut = self._acks.get(int(m.command))
        if fut is not None and not fut.done():
            fut.set_result(int(m.result))

    async def command(self, cmd: int, params=(0, 0, 0, 0, 0, 0, 0), *, use_int: bool = False, frame: int = 0,
                      name: str = "") -> int:
        """COMMAND_LONG / COMMAND_INT, wait ``command_timeout_s`` for the agent's own COMMAND_ACK, resend up to
        ``command_retries`` times (COMMAND_LONG with confirmation incremented, as MAVSDK; IN_PROGRESS is resent
        like silence). A refusal raises :class:`CommandError` with its result, silence with None. Two requests
        of the same command wait for each other, so that an ACK (which names only the command) is unambiguous."""
        loop = asyncio.get_running_loop()
        lock = self._cmd_locks.setdefault(cmd, asyncio.Lock())
        async with lock:
            return await self._command(cmd, params, use_int, frame, name, loop)

    async def _command(self, cmd, params, use_int, frame, name, loop) -> int:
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
            self._send(msg)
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


def _fmt(addr) -> str | None:
    return None if addr is None else f"{addr[0]}:{addr[1]}"
