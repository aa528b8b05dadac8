"""The agent's MAVLink adapter over a real UDP socket on 127.0.0.1, pymavlink on the other end."""

from __future__ import annotations

import asyncio
import math
import random
import socket

import pytest

from pymavlink.dialects.v20 import ardupilotmega as mav

from agent.adapters.mavlink_link import open_link, signing_timestamp_now


def _vehicle(sysid=1):
    m = mav.MAVLink(None, srcSystem=sysid, srcComponent=1)
    return m


async def _exchange(frames, *, signing_key=None, require=False, done=None):
    got = []
    link = await open_link("udpin:127.0.0.1:0", got.append, source_system=1, target_system=1,
                           signing_key=signing_key, require_signing=require)
    port = link.transport.get_extra_info("sockname")[1]
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    try:
        for f in frames:
            s.sendto(f, ("127.0.0.1", port))
        for _ in range(400):  # bounded wait for the loop to drain the socket: every frame sorted (a corrupted
            await asyncio.sleep(0.005)   # frame can count as more than one bad frame, so counts alone do not tell)
            if done(link.stats) if done else link.stats.rx_frames + sum(link.stats.rejected.values()) >= len(frames):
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
    got, link, reply = asyncio.run(_exchange([good, wrong, bytes(bad), nan], done=lambda st: (
        st.rx_frames >= 1 and st.rejected["wrong_system"] >= 1 and st.rejected["non_finite"] >= 1
        and st.rejected["bad_frame"] >= 1)))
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
    hb = mav.MAVLink_heartbeat_message(2, 3, 81, 4, 4, 3).pack(v)
    got, link, _ = asyncio.run(_exchange([hb] + frames))
    assert got[0].get_type() == "HEARTBEAT"
    assert len(got) > 20 and all(m.get_type() == "GLOBAL_POSITION_INT" for m in got[1:])
    assert sum(link.stats.rejected.values()) > 0


def test_signing_required_rejects_unsigned_and_wrong_key():
    key = bytes(range(32))
    v = _vehicle(1)
    unsigned = mav.MAVLink_heartbeat_message(2, 3, 81, 4, 4, 3).pack(v)
    signer = _vehicle(1)
    signer.signing.secret_key = key
    signer.signing.sign_outgoing = True
    signer.signing.link_id = 0
    signer.signing.timestamp = signing_timestamp_now()
    signed = mav.MAVLink_heartbeat_message(2, 3, 81, 4, 4, 3).pack(signer)
    wrong = _vehicle(1)
    wrong.signing.secret_key = bytes(32)
    wrong.signing.sign_outgoing = True
    wrong.signing.timestamp = signing_timestamp_now()
    forged = mav.MAVLink_heartbeat_message(2, 3, 81, 4, 4, 3).pack(wrong)
    got, link, _ = asyncio.run(_exchange([unsigned, signed, forged], signing_key=key, require=True))
    assert len(got) == 1 and got[0].get_signed()
    assert sum(link.stats.rejected.values()) == 2


def test_a_stream_starting_more_than_a_minute_behind_our_clock_is_rejected():
    """The link's signing clock is wall time (10 us since 2015), so a replayed or fabricated signed stream
    that starts far in the past is refused, as ArduPilot refuses it."""
    key = bytes(range(32))
    old = _vehicle(1)
    old.signing.secret_key = key
    old.signing.sign_outgoing = True
    old.signing.timestamp = signing_timestamp_now() - 100 * 60 * 100_000    # 100 min ago
    stale = mav.MAVLink_heartbeat_message(2, 3, 81, 4, 4, 3).pack(old)
    fresh = _vehicle(1)
    fresh.signing.secret_key = key
    fresh.signing.sign_outgoing = True
    fresh.signing.timestamp = signing_timestamp_now()
    ok = mav.MAVLink_heartbeat_message(2, 3, 81, 4, 4, 3).pack(fresh)
    got, link, _ = asyncio.run(_exchange([stale, ok], signing_key=key, require=True))
    assert len(got) == 1 and sum(link.stats.rejected.values()) == 1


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
    good.signing.timestamp = signing_timestamp_now()
    genuine = mav.MAVLink_heartbeat_message(2, 3, 81, 4, 4, 3).pack(good)
    got, link, _ = asyncio.run(_exchange([forged, genuine], signing_key=key, require=True))
    assert len(got) == 1 and got[0].get_signed()


def _hb(m):
    return mav.MAVLink_heartbeat_message(2, 3, 81, 4, 4, 3).pack(m)


async def _two_senders(first, second, **kw):
    """``first`` and ``second``: lists of frames sent from two different sockets, in that order."""
    got = []
    link = await open_link("udpin:127.0.0.1:0", got.append, source_system=1, target_system=1, target_component=1, **kw)
    port = link.local_address[1]
    a, b = (socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2))
    for s in (a, b):
        s.bind(("127.0.0.1", 0))
        s.settimeout(0.3)
    try:
        for s, frames in ((a, first), (b, second)):
            for f in frames:
                s.sendto(f, ("127.0.0.1", port))
                await asyncio.sleep(0.001)
        for _ in range(200):
            await asyncio.sleep(0.005)
            if link.stats.rx_frames + sum(link.stats.rejected.values()) >= len(first) + len(second):
                break
        link.send(mav.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3))
        heard = {}
        for name, s in (("a", a), ("b", b)):
            try:
                heard[name] = len(s.recv(512))
            except socket.timeout:
                heard[name] = 0
    finally:
        a.close()
        b.close()
        link.close()
    return got, link, heard, (a, b)


def test_the_link_locks_onto_the_first_vehicle_heartbeat_and_never_repoints():
    """The first valid HEARTBEAT of sysid 1 / compid 1 locks the link onto its sender; a later sender of
    perfectly valid frames claiming the same sysid is dropped unparsed, counted, and never answered."""
    v, spoof = _vehicle(1), _vehicle(1)
    pos = mav.MAVLink_global_position_int_message(1000, 1, 2, 3, 4, 5, 6, 7, 8)
    first = [pos.pack(v), _hb(v), pos.pack(v)]       # a position before any heartbeat: not yet locked
    second = [_hb(spoof)] + [mav.MAVLink_battery_status_message(0, 0, 1, 2500, [11100] + [65535] * 9, 500, -1, -1,
                                                                0).pack(spoof) for _ in range(50)]
    got, link, heard, _ = asyncio.run(_two_senders(first, second))
    assert [m.get_type() for m in got] == ["HEARTBEAT", "GLOBAL_POSITION_INT"]
    assert link.stats.rejected["before_lock"] == 1
    assert link.stats.rejected["wrong_address"] == 51
    assert heard["a"] > 0 and heard["b"] == 0


def test_a_heartbeat_of_another_component_does_not_lock():
    gimbal = mav.MAVLink(None, srcSystem=1, srcComponent=154)
    v = _vehicle(1)
    got, link, heard, _ = asyncio.run(_two_senders([_hb(gimbal)], [_hb(v)]))
    assert link.peer is not None and heard["b"] > 0 and heard["a"] == 0
    assert link.stats.rejected["before_lock"] == 1 and len(got) == 1


def test_a_configured_vehicle_address_is_locked_from_the_start():
    v = _vehicle(1)
    got, link, heard, _ = asyncio.run(_two_senders([_hb(v)], [_hb(v)], lock_address=("127.0.0.1", 9)))
    assert got == [] and link.stats.rejected["wrong_address"] == 2
    assert link.peer == ("127.0.0.1", 9)


def test_nan_is_accepted_where_mavlink_means_unknown_and_rejected_where_the_agent_reads_it():
    v = _vehicle(1)
    nan = math.nan
    home = mav.MAVLink_home_position_message(473977418, 85455939, 584080, 0, 0, 0, [nan] * 4, nan, nan, nan, 0)
    wind_cov = mav.MAVLink_wind_cov_message(1000, 1.0, 2.0, nan, 0.5, nan, nan, nan, nan)
    att_yaw = mav.MAVLink_attitude_message(1000, 0.0, 0.0, nan, 0, 0, 0)
    wind_nan = mav.MAVLink_wind_message(nan, 3.0, 0)
    got, link, _ = asyncio.run(_exchange([_hb(v)] + [m.pack(v) for m in (home, wind_cov, att_yaw, wind_nan)]))
    assert [m.get_type() for m in got] == ["HEARTBEAT", "HOME_POSITION", "WIND_COV"]
    assert link.stats.rejected["non_finite"] == 2


def test_endpoint_forms_and_clear_errors():
    from agent.adapters.mavlink_link import parse_address, parse_endpoint
    from agent.core.errors import ConfigError

    assert parse_endpoint("udpin:127.0.0.1:14540") == ("udpin", "127.0.0.1", 14540)
    assert parse_endpoint("tcp:127.0.0.1:5760") == ("tcp", "127.0.0.1", 5760)
    assert parse_endpoint("serial:/dev/ttyAMA0:921600") == ("serial", "/dev/ttyAMA0", 921600)
    assert parse_address("") is None and parse_address("10.0.0.2:14550") == ("10.0.0.2", 14550)
    for bad in ("udp:1.2.3.4:5", "tcp:127.0.0.1", "tcp:127.0.0.1:99999", "serial:/dev/x:0", "nonsense"):
        with pytest.raises(ConfigError, match="mavlink endpoint"):
            parse_endpoint(bad)
    with pytest.raises(ConfigError, match="vehicle_address"):
        parse_address("localhost", "vehicle_address")
