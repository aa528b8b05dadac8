"""Thin MAVLink adapter: pymavlink's sans-I/O codec driven by an asyncio datagram transport.

pymavlink's ``MAVLink`` object parses bytes (``parse_buffer``) and packs messages (``msg.pack``)
without doing any I/O, so an ``asyncio.DatagramProtocol`` feeds it and nothing ever blocks the loop.
Connection strings follow MAVProxy/pymavlink: ``udpin:HOST:PORT`` listens and answers the first peer
heard; ``udpout:HOST:PORT`` sends to that address from an ephemeral port.

Every received frame that is not usable is counted by reason and dropped: bad CRC or framing,
a sender other than the expected autopilot system, unsigned or wrongly signed frames when signing is
required, non-finite fields. Nothing received can raise out of the protocol callback.
"""

from __future__ import annotations

import asyncio
import collections
import hashlib
import math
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


def parse_endpoint(spec: str) -> tuple[str, str, int]:
    """'udpin:127.0.0.1:14540' -> ('udpin', '127.0.0.1', 14540)."""
    try:
        kind, host, port = spec.split(":")
        port_i = int(port)
    except ValueError:
        raise ConfigError(f"mavlink endpoint {spec!r}: expected udpin:HOST:PORT or udpout:HOST:PORT") from None
    if kind not in ("udpin", "udpout") or not (0 <= port_i < 65536):
        raise ConfigError(f"mavlink endpoint {spec!r}: expected udpin:HOST:PORT or udpout:HOST:PORT")
    return kind, host, port_i


def reset_parser(p) -> None:
    """Drop a parser's partial frame: each UDP datagram is parsed on its own, so a truncated one
    cannot corrupt the frame that follows it."""
    p.buf = bytearray()
    p.buf_index = 0
    p.expected_length = mavlink2.HEADER_LEN_V1 + 2
    p.have_prefix_error = False


def _finite_fields(msg) -> bool:
    for name in msg.get_fieldnames():
        v = getattr(msg, name, None)
        if isinstance(v, float) and not math.isfinite(v):
            return False
        if isinstance(v, (list, tuple)) and any(isinstance(x, float) and not math.isfinite(x) for x in v):
            return False
    return True


def load_signing_key(path: str | Path) -> bytes:
    """The 32-byte MAVLink 2 signing key in ``path``.

    The file holds 64 hex digits (the key), or exactly 32 raw bytes, or any other text: a passphrase,
    whose SHA-256 is the key (MAVProxy's ``signing setup PASSPHRASE`` convention). Surrounding
    whitespace of a text file is ignored.
    """
    raw = Path(path).read_bytes()
    text = raw.strip()
    try:
        s = text.decode("ascii")
        if len(s) == 64:
            return bytes.fromhex(s)
    except (UnicodeDecodeError, ValueError):
        pass
    if len(raw) == 32:
        return raw
    if not text:
        raise ConfigError(f"{path}: empty signing key file")
    return hashlib.sha256(text).digest()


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
    """One MAVLink 2 endpoint. ``on_message(msg)`` is called on the loop for every accepted message."""

    def __init__(self, on_message: Callable[[object], None], *, source_system: int, target_system: int,
                 source_component: int = COMPANION_COMPONENT, signing_key: bytes | None = None,
                 require_signing: bool = False):
        self.mav = mavlink2.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
        self.mav.robust_parsing = True
        self.target_system = target_system
        self.on_message = on_message
        self.stats = LinkStats()
        self.transport: asyncio.DatagramTransport | None = None
        self.peer: tuple[str, int] | None = None
        self.require_signing = require_signing
        if signing_key is not None:
            self.mav.signing.secret_key = bytes(signing_key)
            self.mav.signing.link_id = 0
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = 0
            self.mav.signing.allow_unsigned_callback = (lambda mav, msgid: not require_signing)
            self.mav.check_signature = types.MethodType(check_signature_hmac_first, self.mav)

    # ------------------------------------------------------------------ asyncio protocol
    def connection_made(self, transport) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr) -> None:
        try:
            msgs = self.mav.parse_buffer(data) or []
        except Exception as exc:  # pymavlink raises on some malformed frames even in robust mode
            self.stats.rejected[f"parse:{type(exc).__name__}"] += 1
            reset_parser(self.mav)
            return
        if self.mav.buf_len() > 0:  # a datagram ended mid-frame: truncated
            self.stats.rejected["truncated"] += 1
            reset_parser(self.mav)
        for m in msgs:
            self.stats.rx_frames += 1
            mtype = m.get_type()
            if mtype == "BAD_DATA":
                reason = getattr(m, "reason", "bad data")
                self.stats.rejected["bad_signature" if "sign" in str(reason).lower() else "bad_frame"] += 1
                continue
            if m.get_srcSystem() != self.target_system:
                self.stats.rejected["wrong_system"] += 1
                continue
            if self.require_signing and not getattr(m, "_signed", False):
                self.stats.rejected["unsigned"] += 1
                continue
            if not _finite_fields(m):
                self.stats.rejected["non_finite"] += 1
                continue
            if self.peer is None or self.peer != addr:
                self.peer = addr
            try:
                self.on_message(m)
            except Exception as exc:  # a handler bug must not kill the link; it is counted and visible
                self.stats.rejected[f"handler:{type(exc).__name__}"] += 1

    def error_received(self, exc) -> None:
        self.stats.rejected["socket_error"] += 1

    # ------------------------------------------------------------------ sending
    def send(self, msg) -> bool:
        if self.transport is None or self.peer is None:
            return False
        try:
            buf = msg.pack(self.mav)
        except Exception:
            self.stats.rejected["pack_error"] += 1
            return False
        self.mav.seq = (self.mav.seq + 1) % 256
        self.transport.sendto(buf, self.peer)
        self.stats.tx_frames += 1
        return True


async def open_link(spec: str, on_message, **kwargs) -> MavlinkLink:
    kind, host, port = parse_endpoint(spec)
    loop = asyncio.get_running_loop()
    if kind == "udpin":
        _, proto = await loop.create_datagram_endpoint(lambda: MavlinkLink(on_message, **kwargs),
                                                       local_addr=(host, port))
    else:
        _, proto = await loop.create_datagram_endpoint(lambda: MavlinkLink(on_message, **kwargs),
                                                       local_addr=("127.0.0.1" if host.startswith("127.") else "0.0.0.0", 0))
        proto.peer = (host, port)
    return proto
