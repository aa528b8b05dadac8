"""The receive and send path of the sans-I/O core: framing, addressing, rejection counting, signing.

Signing (MAVLink 2)
-------------------
With a key (:func:`load_signing_key`), :meth:`MavlinkVehicle.setup_signing` mirrors pymavlink's
``mavutil.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=...)``: every outgoing frame is
signed, and with ``require_signing`` (the default) every incoming frame must carry a valid signature
except HEARTBEAT and RADIO_STATUS (allowed unsigned: they change nothing and let a peer be found).
Unsigned frames count ``unsigned``, wrongly signed ones ``bad_signature``. pymavlink's own signature
check updates the stream timestamp before it verifies the HMAC (a forged frame with a large timestamp
would lock the real sender out); here the HMAC is verified first, then the timestamp must increase per
(link id, system, component) stream, and a new stream may be at most one minute behind.

Rejections
----------
Nothing a peer sends can crash the core or change its state unless it is a valid, addressed, signed (when
required) frame with valid fields. Every rejected frame is counted by reason in :attr:`MavlinkVehicle.rejected`
(a ``collections.Counter``; :attr:`MavlinkVehicle.rejected_total` is the sum): ``bad_prefix``,
``bad_crc``, ``bad_length``, ``bad_flags``, ``malformed``, ``truncated`` (a datagram ending inside a
frame), ``unknown_msgid``, ``unsigned``, ``bad_signature``, ``wrong_target`` (target_system neither ours
nor 0), ``wrong_component``, ``own_echo`` (our own sysid/compid coming back), ``nan_field``,
``invalid_param``, ``unsupported_frame``, ``unsupported_setpoint``, ``not_guided``, ``mission_protocol``,
``param_unknown``, ``param_readonly``, ``parser_exception``, ``handler_exception``. SYS_STATUS carries
the total in ``errors_comm`` (signing in errors_count1, addressing in 2, framing in 3, fields in 4) and
REQUEST_MESSAGE 253 answers with STATUSTEXT lines listing them. Commands that are valid but not possible
now (takeoff while disarmed, ...) are not rejections: they get their MAV_RESULT and count in
:attr:`MavlinkVehicle.denied`.
"""

from __future__ import annotations

import logging
import struct
import types
from typing import Any, Callable

from agent.adapters.mavlink_events import MAVLink_event_message   # EVENT (410): not in pymavlink 2.4.50
from agent.adapters.mavlink_link import check_signature_hmac_first, reset_parser  # shared with the agent
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_bridge.autopilot.common import SIGNING_EPOCH_UNIX_S, UNSIGNED_OK_MSGIDS, _allow_any


def _ms(t_s: float) -> int:
    return max(int(round(t_s * 1e3)), 0) & 0xFFFFFFFF

log = logging.getLogger("sim_bridge.autopilot.vehicle")

_check_signature = check_signature_hmac_first  # shared with the agent's link
_reset_parser = reset_parser  # one implementation, in the adapter


class CodecMixin:
    """Bytes in, frames dispatched; messages out, bytes queued. Mixed into :class:`MavlinkVehicle`."""

    @property
    def signing_enabled(self) -> bool:
        return self._mav.signing.secret_key is not None


    def setup_signing(self, secret_key: bytes, sign_outgoing: bool = True,
                      allow_unsigned_callback: Callable[[Any, int], bool] | None = None,
                      initial_timestamp: int | None = None, link_id: int = 0) -> None:
        """MAVLink 2 signing, as pymavlink's ``mavutil.setup_signing`` (see the module docstring)."""
        if not isinstance(secret_key, (bytes, bytearray)) or len(secret_key) != 32:
            raise ValueError("the MAVLink 2 signing key must be 32 bytes")
        sg = self._mav.signing
        sg.secret_key = bytes(secret_key)
        sg.sign_outgoing = bool(sign_outgoing)
        sg.allow_unsigned_callback = allow_unsigned_callback
        sg.link_id = int(link_id) & 0xFF
        if initial_timestamp is None:
            initial_timestamp = self._signing_now()
        sg.timestamp = max(int(initial_timestamp), 1)
        self.signing_required = allow_unsigned_callback is not None and allow_unsigned_callback == self._allow_unsigned

    def _on_setup_signing(self, m) -> None:
        """SETUP_SIGNING (256), as ArduPilot: provision the key (an all-zero key with timestamp 0 turns signing off).

        Addressed to us (the dispatcher checks the target). While signing is required, this frame itself
        must be signed with the current key (SETUP_SIGNING is not in the unsigned allow-list), so only a
        holder of the key can change it. No reply (ArduPilot sends none): a client checks the new key by
        sending a signed command.
        """
        key = bytes(bytearray(m.secret_key))
        ts = int(m.initial_timestamp)
        if len(key) != 32:
            self._reject("invalid_param")
            return
        if key == bytes(32) and ts == 0:
            sg = self._mav.signing
            sg.secret_key = None
            sg.sign_outgoing = False
            sg.allow_unsigned_callback = None
            self.signing_required = False
            self.events["signing_disabled"] += 1
            return
        require = self.signing_required or self._signing_policy_require
        self.setup_signing(key, sign_outgoing=True,
                           allow_unsigned_callback=self._allow_unsigned if require else _allow_any,
                           initial_timestamp=max(ts, self._mav.signing.timestamp or 1, self._signing_now()))
        self.events["signing_setup"] += 1

    def receive(self, data: bytes, wall_t: float, *, link: Any = None) -> list[bytes]:
        """Handle one UDP datagram (``link=None``) or a chunk of the stream ``link``; return frames to send."""
        self._wall = float(wall_t)
        self._check_upload_timeout()
        parser = self._udp_parser if link is None else self._stream_parser(link)
        self.last_accepted = 0
        try:
            msgs = parser.parse_buffer(bytes(data)) or ()
        except Exception:                                  # noqa: BLE001 - nothing from the wire may crash us
            log.debug("parser exception", exc_info=True)
            self._reject("parser_exception")
            _reset_parser(parser)
            msgs = ()
        for m in msgs:
            self._dispatch(m)
        if link is None and parser.buf_len() > 0:
            self._reject("truncated")
            _reset_parser(parser)
        return self._drain()

    def drop_link(self, link: Any) -> None:
        """Forget the stream parser of a closed link."""
        self._stream_parsers.pop(link, None)


    def rejection_report(self) -> str:
        parts = [f"{k}={v}" for k, v in sorted(self.rejected.items()) if v]
        return f"rejected {self.rejected_total}" + (": " + " ".join(parts) if parts else "")


    # ================================================================ receive path
    def _new_parser(self) -> mavlink.MAVLink:
        p = mavlink.MAVLink(None, srcSystem=self.sysid, srcComponent=self.compid)
        p.robust_parsing = True
        p.signing = self._mav.signing
        p.check_signature = types.MethodType(_check_signature, p)
        return p

    def _stream_parser(self, link: Any) -> mavlink.MAVLink:
        p = self._stream_parsers.get(link)
        if p is None:
            p = self._stream_parsers[link] = self._new_parser()
        return p

    def _allow_unsigned(self, _mav, msg_id: int) -> bool:
        return msg_id in UNSIGNED_OK_MSGIDS

    def _reject(self, reason: str, n: int = 1) -> None:
        self.rejected[reason] += n
        self.rejected_total += n

    def _classify_bad(self, m) -> str:
        reason = str(getattr(m, "reason", ""))
        if reason.startswith("Bad prefix"):
            return "bad_prefix"
        if "CRC" in reason:
            return "bad_crc"
        if reason.startswith("Invalid signature"):
            data = bytes(getattr(m, "data", b"") or b"")
            signed = len(data) > 2 and data[0] == mavlink.PROTOCOL_MARKER_V2 and (data[2] & mavlink.MAVLINK_IFLAG_SIGNED)
            return "bad_signature" if signed else "unsigned"
        if "message length" in reason:
            return "bad_length"
        if "incompat_flags" in reason:
            return "bad_flags"
        return "malformed"

    def _dispatch(self, m) -> None:
        if isinstance(m, mavlink.MAVLink_bad_data):
            self._reject(self._classify_bad(m))
            return
        if isinstance(m, mavlink.MAVLink_unknown):
            self._reject("unknown_msgid")
            return
        try:
            src_sys, src_comp = m.get_srcSystem(), m.get_srcComponent()
            if src_sys == self.sysid and src_comp == self.compid:
                self._reject("own_echo")
                return
            ts = getattr(m, "target_system", None)
            if ts is not None and ts != 0 and ts != self.sysid:
                self._reject("wrong_target")
                return
            tc = getattr(m, "target_component", None)
            if tc is not None and tc != 0 and tc != self.compid:
                self._reject("wrong_component")
                return
            self.last_accepted += 1
            self.accepted[m.get_type()] += 1
            h = self._handlers.get(m.get_msgId())
            if h is None:
                self.events["ignored"] += 1
                return
            h(m)
        except Exception:                                  # noqa: BLE001 - a handler bug must not kill the link
            log.exception("handler failed on %s", m)
            self._reject("handler_exception")


    # ================================================================ output
    def _signing_now(self) -> int:
        if self._unix_clock is None:
            return 1
        return int(max(self._unix_clock() - SIGNING_EPOCH_UNIX_S, 0.0) * 100_000)

    def _send(self, msg) -> None:
        sg = self._mav.signing
        if sg.sign_outgoing and self._unix_clock is not None:
            now = self._signing_now()
            if now > sg.timestamp:
                sg.timestamp = now
        try:
            buf = msg.pack(self._mav)
        except (struct.error, ValueError, TypeError, OverflowError):
            log.debug("cannot pack %s", msg, exc_info=True)
            self.events["pack_error"] += 1
            return
        self._mav.seq = (self._mav.seq + 1) & 0xFF
        self._out.append(buf)

    def _drain(self) -> list[bytes]:
        out, self._out = self._out, []
        return out

    def _statustext(self, severity: int, text: str) -> None:
        self.statustexts.append((self.state.t_s, severity, text))
        if self.profile.px4_semantics:
            # PX4: STATUSTEXT only on a link that hears a ground station's HEARTBEAT, each text ending in a TAB
            if self._wall - self._gcs_heartbeat_wall > 5.0:
                return
            text = text + "\t"
        data = text.encode("ascii", "replace")
        chunks = [data[i:i + 50] for i in range(0, len(data), 50)] or [b""]
        if len(chunks) == 1:
            self._send(self._mav.statustext_encode(severity, chunks[0]))
            return
        self._status_id = (self._status_id % 65535) + 1
        for k, c in enumerate(chunks):
            self._send(self._mav.statustext_encode(severity, c, self._status_id, k))
        if len(chunks[-1]) == 50:
            self._send(self._mav.statustext_encode(severity, b"", self._status_id, len(chunks)))

    def _event(self, event_id: int, args: tuple = (), log_levels: int = 0x66) -> None:
        """PX4's EVENT (410): sent on every link (id and argument bytes as PX4 v1.15.4 sends them)."""
        self.events_sent.append((round(self.state.t_s, 3), int(event_id), tuple(args)))
        self._event_seq = (self._event_seq + 1) & 0xFFFF
        self._send(MAVLink_event_message(0, 0, int(event_id), _ms(self.state.t_s), self._event_seq, log_levels,
                                         list(args)))

    def _ack(self, m, command: int, result: int) -> None:
        self._send(self._mav.command_ack_encode(command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()))

