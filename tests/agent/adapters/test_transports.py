"""Byte-stream transports: the TCP client against a local TCP server that feeds the frames ArduCopter SITL
really sent (recorded tlogs), split at random byte boundaries (seeded); serial's clear error without pyserial."""

from __future__ import annotations

import asyncio
import collections
import importlib.util
import random

import pytest

from agent.adapters.mavlink_link import MavlinkLink, open_link
from agent.core.errors import ConfigError
from tests.paths import SHARED_DATA

TLOG_DIR = SHARED_DATA / "ardupilot-sitl"


def autopilot_frames(name: str, limit: int | None = None) -> list[bytes]:
    """The raw frames the autopilot (sysid 1, compid 1) sent in a recorded tlog."""
    path = TLOG_DIR / name
    if not path.exists():
        pytest.skip(f"recorded ArduPilot tlog {path} not present (shared data not laid out beside the checkout)")
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(path), robust_parsing=True)
    out = []
    try:
        while limit is None or len(out) < limit:
            m = conn.recv_msg()
            if m is None:
                break
            if m.get_type() != "BAD_DATA" and m.get_srcSystem() == 1 and m.get_srcComponent() == 1:
                out.append(bytes(m.get_msgbuf()))
    finally:
        conn.close()
    return out


def split_randomly(blob: bytes, rng: random.Random) -> list[bytes]:
    chunks, i = [], 0
    while i < len(blob):
        n = rng.choice((1, 2, 3, 7, 13, 64, 255, 1024, 4000))
        chunks.append(blob[i:i + n])
        i += n
    return chunks


async def _serve_and_receive(parts: list[list[bytes]], expected: int):
    """A TCP server that sends each element of ``parts`` on its own connection, then closes it (the
    client must reconnect for the next one). Returns the link and what it accepted."""
    got = []
    conns = []

    done = []

    async def handler(reader, writer):
        k = len(conns)
        conns.append(k)
        try:
            if k < len(parts):
                for c in parts[k]:
                    writer.write(c)
                    await writer.drain()
                    await asyncio.sleep(0)
            if k >= len(parts) - 1:
                await reader.read()   # keep the last connection open until the client closes it
        except ConnectionError:
            pass
        finally:
            writer.close()
            try:
                await writer.wait_closed()
            except ConnectionError:
                pass
            done.append(k)

    server = await asyncio.start_server(handler, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    link = await open_link(f"tcp:127.0.0.1:{port}", got.append, source_system=1, target_system=1)
    try:
        for _ in range(1000):
            if len(got) >= expected:
                break
            await asyncio.sleep(0.01)
    finally:
        link.close()
        for _ in range(200):          # every handler has closed its side
            if len(done) == len(conns):
                break
            await asyncio.sleep(0.01)
        server.close()
        await server.wait_closed()
    return link, got, len(conns)


@pytest.mark.timeout(60)
def test_tcp_reassembles_recorded_ardupilot_frames_split_at_random_boundaries():
    frames = autopilot_frames("companion-flight-wind5.tlog", limit=6000)
    rng = random.Random(12)
    blob = b"".join(frames)
    link, got, _ = asyncio.run(_serve_and_receive([split_randomly(blob, rng)], len(frames)))
    ref = MavlinkLink(lambda m: None, source_system=1, target_system=1)
    ref_msgs = ref.mav.parse_buffer(blob) or []
    want = collections.Counter(m.get_type() for m in ref_msgs)
    have = collections.Counter(m.get_type() for m in got)
    assert len(frames) > 1000
    assert have == want, (want - have, have - want)
    assert sum(have.values()) == len(frames)   # none needed (none at all) dropped
    assert not {k: v for k, v in link.stats.rejected.items() if k not in ("stream_eof",)}, link.stats.rejected


@pytest.mark.timeout(60)
def test_tcp_reconnects_after_eof_and_drops_the_partial_frame():
    frames = autopilot_frames("companion-reboot-midflight.tlog", limit=800)
    half = len(frames) // 2
    first = b"".join(frames[:half]) + frames[half][: len(frames[half]) // 2]  # cut mid-frame, as at a reboot
    second = b"".join(frames[half + 1:])
    link, got, connects = asyncio.run(_serve_and_receive([[first], [second]], len(frames) - 1))
    assert connects >= 2 and link.stats.rejected["stream_eof"] >= 1
    assert len(got) == len(frames) - 1


def test_serial_without_pyserial_is_a_clear_error():
    if importlib.util.find_spec("serial") is not None:
        pytest.skip("pyserial is installed here")

    async def go():
        await open_link("serial:/dev/ttyAMA0:921600", lambda m: None, source_system=1, target_system=1)

    with pytest.raises(ConfigError, match="pyserial is not installed"):
        asyncio.run(go())
