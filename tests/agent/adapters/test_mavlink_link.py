"""The agent's MAVLink adapter over a real UDP socket on 127.0.0.1, pymavlink on the other end."""

from __future__ import annotations

import asyncio
import math
import random
import socket

from pymavlink.dialects.v20 import ardupilotmega as mav

from agent.adapters.mavlink_link import open_link


def _vehicle(sysid=1):
    m = mav.MAVLink(None, srcSystem=sysid, srcComponent=1)
    return m


async def _exchange(frames, *, signing_key=None, require=False):
    got = []
    link = await open_link("udpin:127.0.0.1:0", got.append, source_system=1, target_system=1,
                           signing_key=signing_key, require_signing=require)
    port = link.transport.get_extra_info("sockname")[1]
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    try:
        for f in frames:
            s.sendto(f, ("127.0.0.1", port))
        for _ in range(200):  # bounded wait for the loop to drain the socket
            await asyncio.sleep(0.005)
            if link.stats.rx_frames + sum(link.stats.rejected.values()) >= len(frames):
                break
        # and the link answers the peer it heard
        link.send(mav.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3))
        s.settimeout(1.0)
        reply = s.recv(512)
    finally:
        s.close()
        link.transport.close()
    return got, link, reply


def test_valid_wrong_system_bad_crc_and_nan_frames_are_sorted_and_counted():
    v, other = _vehicle(1), _vehicle(7)
    good = mav.MAVLink_heartbeat_message(2, 3, 81, 4, 4, 3).pack(v)
    wrong = mav.MAVLink_heartbeat_message(2, 3, 81, 4, 4, 3).pack(other)
    bad = bytearray(mav.MAVLink_attitude_message(1000, 0.1, 0.2, 0.3, 0, 0, 0).pack(v))
    bad[-1] ^= 0xFF  # corrupt the CRC
    nan = mav.MAVLink_attitude_message(1000, math.nan, 0.2, 0.3, 0, 0, 0).pack(v)
    got, link, reply = asyncio.run(_exchange([good, wrong, bytes(bad), nan]))
    assert [m.get_type() for m in got] == ["HEARTBEAT"]
    assert link.stats.rejected["wrong_system"] == 1
    assert link.stats.rejected["non_finite"] == 1
    assert link.stats.rejected["bad_frame"] >= 1
    parsed = mav.MAVLink(None).parse_buffer(reply)
    assert parsed[0].get_type() == "HEARTBEAT" and parsed[0].get_srcComponent() == 191


def test_random_garbage_never_raises():
    rng = random.Random(5)
    v = _vehicle(1)
    frames = []
    for i in range(2000):
        f = bytearray(mav.MAVLink_global_position_int_message(i, 1, 2, 3, 4, 5, 6, 7, 8).pack(v))
        k = rng.randrange(4)
        if k == 0:
            f = f[: rng.randrange(1, len(f))]
        elif k == 1:
            f[rng.randrange(len(f))] = rng.randrange(256)
        elif k == 2:
            f = bytearray(rng.randbytes(rng.randrange(1, 80)))
        frames.append(bytes(f))
    got, link, _ = asyncio.run(_exchange(frames))
    assert all(m.get_type() == "GLOBAL_POSITION_INT" for m in got)
    assert sum(link.stats.rejected.values()) > 0


def test_signing_required_rejects_unsigned_and_wrong_key():
    key = bytes(range(32))
    v = _vehicle(1)
    unsigned = mav.MAVLink_heartbeat_message(2, 3, 81, 4, 4, 3).pack(v)
    signer = _vehicle(1)
    signer.signing.secret_key = key
    signer.signing.sign_outgoing = True
    signer.signing.link_id = 0
    signer.signing.timestamp = 1
    signed = mav.MAVLink_heartbeat_message(2, 3, 81, 4, 4, 3).pack(signer)
    wrong = _vehicle(1)
    wrong.signing.secret_key = bytes(32)
    wrong.signing.sign_outgoing = True
    wrong.signing.timestamp = 1
    forged = mav.MAVLink_heartbeat_message(2, 3, 81, 4, 4, 3).pack(wrong)
    got, link, _ = asyncio.run(_exchange([unsigned, signed, forged], signing_key=key, require=True))
    assert len(got) == 1 and got[0].get_signed()
    assert sum(link.stats.rejected.values()) == 2


def test_a_forged_frame_with_a_huge_timestamp_does_not_lock_out_the_vehicle():
    """pymavlink 2.4.50 records the timestamp before checking the HMAC; the link checks the HMAC first."""
    key = bytes(range(32))
    forger = _vehicle(1)
    forger.signing.secret_key = bytes(32)
    forger.signing.sign_outgoing = True
    forger.signing.timestamp = 2**47
    forged = mav.MAVLink_heartbeat_message(2, 3, 81, 4, 4, 3).pack(forger)
    good = _vehicle(1)
    good.signing.secret_key = key
    good.signing.sign_outgoing = True
    good.signing.timestamp = 10
    genuine = mav.MAVLink_heartbeat_message(2, 3, 81, 4, 4, 3).pack(good)
    got, link, _ = asyncio.run(_exchange([forged, genuine], signing_key=key, require=True))
    assert len(got) == 1 and got[0].get_signed()
