"""Thin MAVLink adapter: pymavlink's sans-I/O codec driven by asyncio transports.

pymavlink's ``MAVLink`` object parses bytes (``parse_buffer``) and packs messages (``msg.pack``)
without doing any I/O, so asyncio transports feed it and nothing ever blocks the loop.
Connection strings follow MAVProxy/pymavlink:

- ``udpin:HOST:PORT`` listens; the link locks onto the address of the first valid HEARTBEAT of the
  configured vehicle (sysid/compid), or the ``gate`` decides, or it is pinned to a ``lock_address``;
- ``udpout:HOST:PORT`` sends to that address from an ephemeral port and is locked onto it;
- ``tcp:HOST:PORT`` is a TCP client (ArduPilot SITL serves 5760), reconnecting after EOF;
- ``serial:DEVICE:BAUD`` a serial port (pyserial); TCP and serial are byte streams, reassembled
  across reads (:mod:`agent.adapters.transports`).

Without a ``gate`` the lock never moves: a later frame from any other address is dropped and counted
(``wrong_address``) before it is even parsed, so a spoofer can neither feed the agent nor receive
its commands. With a ``gate`` (the agent's vehicle lock, :mod:`agent.runtime.link`) the gate decides who
the vehicle is and may move the lock (:meth:`MavlinkLink.move_to`); from other addresses only HEARTBEAT
and TIMESYNC are parsed (by their header's message id, at a bounded rate per address)
and reach the gate, everything else is dropped unparsed (``wrong_address``). A configured
``lock_address`` (``udpout``, ``vehicle_address``) is pinned: never moved, no gate. Every other frame that is not usable is counted by reason and dropped: bad CRC or
framing, a sender other than the expected autopilot system, unsigned or wrongly signed frames when
signing is required, a non-finite value in a field the agent reads (:data:`NEEDED_FINITE`; NaN where
MAVLink means "unknown", e.g. HOME_POSITION.q, is accepted). Nothing received can raise out of the
protocol callbacks.
"""

from __future__ import annotations

import asyncio
import collections
import hashlib
import math
import time
import types
from pathlib import Path
from dataclasses import dataclass, field
from typing import Callable

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from agent.core.errors import ConfigError

COMPANION_COMPONENT = 191  # MAV_COMP_ID_ONBOARD_COMPUTER


@dataclass
class LinkStats:
    rx_frames: int = 0
    tx_frames: int = 0
    rejected: collections.Counter = field(default_factory=collections.Counter)


ENDPOINT_FORMS = "udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT or serial:DEVICE:BAUD"


def parse_endpoint(spec: str) -> tuple[str, str, int]:
    """'udpin:127.0.0.1:14540' -> ('udpin', '127.0.0.1', 14540); 'serial:/dev/ttyAMA0:921600' ->
    ('serial', '/dev/ttyAMA0', 921600) (the number is the baud rate)."""
    kind, _, rest = spec.partition(":")
    host, _, port = rest.rpartition(":")
    try:
        port_i = int(port)
    except ValueError:
        raise ConfigError(f"mavlink endpoint {spec!r}: expected {ENDPOINT_FORMS}") from None
    if kind not in ("udpin", "udpout", "tcp", "serial") or not host:
        raise ConfigError(f"mavlink endpoint {spec!r}: expected {ENDPOINT_FORMS}")
    if kind == "serial":
        if port_i <= 0:
            raise ConfigError(f"mavlink endpoint {spec!r}: baud rate {port_i} must be > 0")
    elif not (0 <= port_i < 65536):
        raise ConfigError(f"mavlink endpoint {spec!r}: port {port_i} must be 0..65535")
    return kind, host, port_i


def parse_address(spec: str, what: str = "address") -> tuple[str, int] | None:
    """'127.0.0.1:14550' -> ('127.0.0.1', 14550); '' -> None."""
    if not spec:
        return None
    host, _, port = spec.rpartition(":")
    try:
        port_i = int(port)
    except ValueError:
        port_i = -1
    if not host or not (0 < port_i < 65536):
        raise ConfigError(f"{what} {spec!r}: expected HOST:PORT")
    return host, port_i


def reset_parser(p) -> None:
    """Drop a parser's partial frame: each UDP datagram is parsed on its own, so a truncated one
    cannot corrupt the frame that follows it."""
    p.buf = bytearray()
    p.buf_index = 0
    p.expected_length = mavlink2.HEADER_LEN_V1 + 2
    p.have_prefix_error = False


# The float fields the agent reads, per message: these must be finite, or the frame is dropped
# (``non_finite``). Every other field may be NaN, which MAVLink uses for "unknown" (HOME_POSITION.q and
# approach_*, yaw in commands, WIND_COV's unknown variances). Add a message here when the agent starts
# reading one of its float fields.
NEEDED_FINITE: dict[str, tuple[str, ...]] = {
    "ATTITUDE": ("roll", "pitch", "yaw"),
    "WIND": ("direction", "speed"),
    "WIND_COV": ("wind_x", "wind_y", "var_horiz"),
    "VFR_HUD": ("airspeed", "groundspeed"),
}


def _finite_fields(msg) -> bool:
    """Whether every field the agent reads from ``msg`` is finite (see :data:`NEEDED_FINITE`)."""
    for name in NEEDED_FINITE.get(msg.get_type(), ()):
        v = getattr(msg, name, None)
        if isinstance(v, float) and not math.isfinite(v):
            return False
    return True


KEY_FIX = ("generate one with 'ewr keys generate --out PATH' and provision the autopilot with "
           "'ewr keys provision --key PATH --mavlink ...', or set [link] signing_key_file = \"\" to fly unsigned")


# From an address other than the vehicle's, only these messages are parsed, at a bounded rate: what
# can lock the link or move the lock (HEARTBEAT) and answer the lock's challenge (TIMESYNC); everything
# else is dropped unparsed (``wrong_address``).
LOCK_MSG_IDS = frozenset({0, 111})
OTHER_ADDRESS_RATE_HZ = 200.0      # per address (a router at 40x speed-up sends ~40 HEARTBEAT/s)
OTHER_ADDRESS_BURST = 200.0
OTHER_ADDRESS_FIRST = 5.0          # a new address starts with this many (many source ports cost little)
OTHER_ADDRESSES = 32


def _first_msgid(data: bytes) -> int:
    """The message id of the first frame of a datagram from its header, without parsing (-1: none)."""
    if len(data) >= 10 and data[0] == 0xFD:
        return data[7] | (data[8] << 8) | (data[9] << 16)
    if len(data) >= 6 and data[0] == 0xFE:
        return data[5]
    return -1


def signing_timestamp_of(m) -> int | None:
    """The MAVLink 2 signing timestamp (10 us units since 2015-01-01 UTC) of a parsed signed frame."""
    if not getattr(m, "_signed", False):
        return None
    buf = m.get_msgbuf()
    if len(buf) < 13:
        return None
    return int.from_bytes(bytes(buf[-12:-6]), "little")


def load_signing_key(path: str | Path, what: str = "signing key file") -> bytes:
    """The 32-byte MAVLink 2 signing key in ``path``.

    The file holds 64 hex digits (the key), or exactly 32 raw bytes, or any other text: a passphrase,
    whose SHA-256 is the key (MAVProxy's ``signing setup PASSPHRASE`` convention). Surrounding
    whitespace of a text file is ignored (a 64-character passphrase is taken for a mistyped key). A missing, unreadable, empty or malformed file (hex digits but
    not 64 of them: a truncated key; binary that is not 32 bytes) is a :class:`ConfigError` naming the
    path and the fix, raised before any link opens.
    """
    fix = KEY_FIX.replace("PATH", str(path))
    p = Path(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise ConfigError(f"{what} {str(path)!r}: no such file ({fix})") from None
    except IsADirectoryError:
        raise ConfigError(f"{what} {str(path)!r}: is a directory, not a key file ({fix})") from None
    except PermissionError:
        raise ConfigError(f"{what} {str(path)!r}: not readable by this user (chmod 600 it and run the agent "
                          f"as its owner)") from None
    except OSError as exc:
        raise ConfigError(f"{what} {str(path)!r}: cannot read: {exc.strerror or exc}") from None
    text = raw.strip()
    try:
        s = text.decode("ascii")
        if len(s) == 64:
            return bytes.fromhex(s)
    except (UnicodeDecodeError, ValueError):
        pass
    if len(raw) == 32:
        return raw               # 32 raw bytes
    if not text:
        raise ConfigError(f"{what} {str(path)!r}: empty ({fix})")
    try:
        s = text.decode("utf-8")
    except UnicodeDecodeError:
        raise ConfigError(f"{what} {str(path)!r}: malformed: {len(raw)} bytes of binary, a raw key is 32 "
                          f"({fix})") from None
    if len(s) == 64:
        raise ConfigError(f"{what} {str(path)!r}: malformed: 64 characters but not all hex digits ({fix})")
    if len(s) >= 16 and all(c in "0123456789abcdefABCDEF" for c in s):
        raise ConfigError(f"{what} {str(path)!r}: malformed: {len(s)} hex digits, a key is 64 ({fix})")
    return hashlib.sha256(text).digest()


SIGNING_EPOCH_S = 1420070400  # 2015-01-01T00:00:00Z


def signing_timestamp_now() -> int:
    """The current MAVLink 2 signing timestamp (10 us units since 2015-01-01 UTC)."""
    return int((time.time() - SIGNING_EPOCH_S) * 100_000)


def check_signature_hmac_first(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
    """Replacement for ``MAVLink.check_signature``: verify the HMAC first, then the timestamp.

    pymavlink records the stream timestamp before comparing the signature, so one forged frame with a
    large timestamp would make every later genuine frame of that stream "old". Bound to each parser
    (agent and sim_bridge).
    """
    signing = self.signing
    if signing.secret_key is None or len(msgbuf) < 13 + 10:
        return False
    h = hashlib.new("sha256")
    h.update(signing.secret_key)
    h.update(msgbuf[:-6])
    if h.digest()[:6] != bytes(msgbuf[-6:]):
        return False
    tlow, thigh = self.mav_sign_unpacker.unpack(msgbuf[-12:-6])
    timestamp = tlow + (thigh << 32)
    key = (msgbuf[-13], srcSystem, srcComponent)
    last = signing.stream_timestamps.get(key)
    if last is not None:
        if timestamp <= last:
            return False
    elif timestamp + 6000 * 1000 < signing.timestamp:
        return False
    signing.stream_timestamps[key] = timestamp
    if timestamp > signing.timestamp:
        signing.timestamp = timestamp
    return True


class MavlinkLink(asyncio.DatagramProtocol):
    """One MAVLink 2 endpoint locked onto one vehicle. ``on_message(msg)`` is called on the loop for every
    accepted message.

    ``target_system`` / ``target_component``: the vehicle; its first valid HEARTBEAT (component
    ``target_component``, any if None) locks an unlocked UDP link onto the sender's address.
    ``lock_address``: lock onto this (host, port) from the start instead. Datagrams from any other
    address are dropped unparsed and counted as ``wrong_address``.
    """

    def __init__(self, on_message: Callable[[object], None], *, source_system: int, target_system: int,
                 source_component: int = COMPANION_COMPONENT, target_component: int | None = None,
                 signing_key: bytes | None = None, require_signing: bool = False,
                 lock_address: tuple[str, int] | None = None, gate=None):
        self.mav = mavlink2.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
        self.mav.robust_parsing = True
        self.target_system = target_system
        self.target_component = target_component
        self.on_message = on_message
        self.stats = LinkStats()
        self.transport = None
        self.peer: tuple[str, int] | None = tuple(lock_address) if lock_address else None
        self.locked = lock_address is not None
        self.pinned = lock_address is not None          # a configured address: never moves
        self.gate = None if self.pinned else gate
        self._budget: dict[tuple[str, int], list[float]] = {}   # other address -> [tokens, last refill]
        self.kind = "udp"
        self._writer: Callable[[bytes], None] | None = None   # byte-stream transports (tcp, serial)
        self._closer: Callable[[], None] | None = None
        self.require_signing = require_signing
        self.signing = signing_key is not None
        if signing_key is not None:
            self.mav.signing.secret_key = bytes(signing_key)
            self.mav.signing.link_id = 0
            self.mav.signing.sign_outgoing = True
            # MAVLink 2 signing time: 10 us units since 2015-01-01 (an autopilot rejects a new stream whose
            # timestamps start more than a minute behind its own clock)
            self.mav.signing.timestamp = signing_timestamp_now()
            self.mav.signing.allow_unsigned_callback = (lambda mav, msgid: not require_signing)
            self.mav.check_signature = types.MethodType(check_signature_hmac_first, self.mav)

    @property
    def local_address(self) -> tuple[str, int] | None:
        """The (host, port) this link's UDP socket is bound to (None for byte streams)."""
        if self.kind != "udp" or self.transport is None:
            return None
        return tuple(self.transport.get_extra_info("sockname")[:2])

    # ------------------------------------------------------------------ asyncio datagram protocol
    def connection_made(self, transport) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr) -> None:
        addr = tuple(addr[:2])
        if addr != self.peer:
            if self.gate is None:
                if self.locked:
                    self.stats.rejected["wrong_address"] += 1   # never parsed: cannot touch parser or signing state
                    return
            elif _first_msgid(data) not in LOCK_MSG_IDS or not self._spend(addr):
                self.stats.rejected["wrong_address"] += 1       # only what can lock or move the lock is parsed
                return
        try:
            msgs = self.mav.parse_buffer(data) or []
        except Exception as exc:  # pymavlink raises on some malformed frames even in robust mode
            self.stats.rejected[f"parse:{type(exc).__name__}"] += 1
            reset_parser(self.mav)
            return
        if self.mav.buf_len() > 0:  # a datagram ended mid-frame: truncated
            self.stats.rejected["truncated"] += 1
            reset_parser(self.mav)
        self._accept(msgs, addr)

    def stream_received(self, data: bytes) -> None:
        """Bytes of a byte-stream transport (TCP, serial): a frame may span reads, so the parser keeps
        its partial frame between calls; garbage is skipped by pymavlink's robust parsing."""
        try:
            msgs = self.mav.parse_buffer(data) or []
        except Exception as exc:
            self.stats.rejected[f"parse:{type(exc).__name__}"] += 1
            reset_parser(self.mav)
            return
        self._accept(msgs, None)

    def stream_reset(self) -> None:
        """A byte stream was cut (EOF, reconnect): drop its partial frame."""
        reset_parser(self.mav)

    def _accept(self, msgs, addr) -> None:
        gated = self.gate is not None and addr is not None
        for m in msgs:
            self.stats.rx_frames += 1
            mtype = m.get_type()
            if mtype == "BAD_DATA":
                reason = getattr(m, "reason", "bad data")
                self._reject("bad_signature" if "sign" in str(reason).lower() else "bad_frame", addr)
                continue
            if m.get_srcSystem() != self.target_system:
                self._reject("wrong_system", addr)
                continue
            if self.require_signing and not getattr(m, "_signed", False):
                self._reject("unsigned", addr)
                continue
            if not _finite_fields(m):
                self._reject("non_finite", addr)
                continue
            if gated:
                try:
                    ok = self.gate.admit(m, addr)
                except Exception as exc:   # a gate bug must not kill the link either
                    self.stats.rejected[f"gate:{type(exc).__name__}"] += 1
                    ok = False
                if not ok:
                    continue
            elif addr is not None and not self.locked:
                if mtype != "HEARTBEAT" or (self.target_component is not None
                                            and m.get_srcComponent() != self.target_component):
                    self.stats.rejected["before_lock"] += 1
                    continue
                self.peer, self.locked = addr, True     # the vehicle's address, for good
            try:
                self.on_message(m)
            except Exception as exc:  # a handler bug must not kill the link; it is counted and visible
                self.stats.rejected[f"handler:{type(exc).__name__}"] += 1

    def _reject(self, reason: str, addr) -> None:
        """Count a dropped frame; with a gate, any frame from an address other than the vehicle's is
        ``wrong_address`` whatever else is wrong with it."""
        if self.gate is not None and addr is not None and addr != self.peer:
            reason = "wrong_address"
        self.stats.rejected[reason] += 1

    def _spend(self, addr: tuple[str, int]) -> bool:
        """Token bucket per other address (:data:`OTHER_ADDRESS_RATE_HZ`): a flood from one address costs a
        bounded parse rate; at most :data:`OTHER_ADDRESSES` are tracked (the least recent is forgotten)."""
        now = time.monotonic()
        b = self._budget.get(addr)
        if b is None:
            if len(self._budget) >= OTHER_ADDRESSES:
                del self._budget[min(self._budget, key=lambda a: self._budget[a][1])]
            b = self._budget[addr] = [OTHER_ADDRESS_FIRST, now]
        b[0] = min(OTHER_ADDRESS_BURST, b[0] + (now - b[1]) * OTHER_ADDRESS_RATE_HZ)
        b[1] = now
        if b[0] < 1.0:
            return False
        b[0] -= 1.0
        return True

    def move_to(self, addr: tuple[str, int]) -> None:
        """The gate's decision: the vehicle is at ``addr`` now (first lock or a move)."""
        self.peer, self.locked = tuple(addr), True

    def send_to(self, msg, addr: tuple[str, int]) -> bool:
        """Send ``msg`` to ``addr`` (the gate's challenge to a candidate address), not to the peer."""
        if self.kind != "udp" or self.transport is None:
            return False
        return self._write(msg, lambda buf: self.transport.sendto(buf, tuple(addr)))

    def error_received(self, exc) -> None:
        self.stats.rejected["socket_error"] += 1

    # ------------------------------------------------------------------ sending
    def attach_stream(self, write: Callable[[bytes], None] | None, close: Callable[[], None] | None = None,
                      kind: str = "tcp") -> None:
        """Send through a byte-stream writer (None while disconnected)."""
        self.kind, self._writer = kind, write
        if close is not None:
            self._closer = close
        self.locked = True

    def send(self, msg) -> bool:
        if self.kind == "udp" and (self.transport is None or self.peer is None):
            return False
        if self.kind != "udp" and self._writer is None:
            return False
        if self.kind == "udp":
            return self._write(msg, lambda buf: self.transport.sendto(buf, self.peer))
        return self._write(msg, self._writer)

    def _write(self, msg, out: Callable[[bytes], object]) -> bool:
        """Pack ``msg`` (signing it when set up, next sequence number) and hand the bytes to ``out``; counted."""
        try:
            buf = msg.pack(self.mav)
        except Exception:
            self.stats.rejected["pack_error"] += 1
            return False
        self.mav.seq = (self.mav.seq + 1) % 256
        try:
            out(buf)
        except OSError:
            self.stats.rejected["send_error"] += 1
            return False
        self.stats.tx_frames += 1
        return True

    def close(self) -> None:
        if self._closer is not None:
            self._closer()
        if self.transport is not None:
            self.transport.close()


async def open_link(spec: str, on_message, *, lock_address: tuple[str, int] | None = None,
                    udp_cls: type[MavlinkLink] | None = None, **kwargs) -> MavlinkLink:
    """Open ``spec`` (see the module docstring) and return its :class:`MavlinkLink` (``udp_cls``: a subclass for
    the UDP kinds)."""
    kind, host, port = parse_endpoint(spec)
    loop = asyncio.get_running_loop()
    cls = udp_cls or MavlinkLink
    if kind == "udpin":
        _, proto = await loop.create_datagram_endpoint(
            lambda: cls(on_message, lock_address=lock_address, **kwargs), local_addr=(host, port))
        return proto
    if kind == "udpout":
        _, proto = await loop.create_datagram_endpoint(
            lambda: cls(on_message, lock_address=lock_address or (host, port), **kwargs),
            local_addr=("127.0.0.1" if host.startswith("127.") else "0.0.0.0", 0))
        return proto
    from agent.adapters.transports import open_serial, open_tcp

    link = MavlinkLink(on_message, **kwargs)
    if kind == "tcp":
        await open_tcp(link, host, port)
    else:
        await open_serial(link, host, port)
    return link
