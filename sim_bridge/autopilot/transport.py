"""The asyncio driver around the sans-I/O core: UDP (peers learned or static) and TCP, plus ``parse_sim_endpoint``."""

from __future__ import annotations

import asyncio
import socket
from typing import TYPE_CHECKING, Any, Iterable, Sequence

if TYPE_CHECKING:
    from sim_bridge.autopilot.vehicle import MavlinkVehicle

UDP_RCVBUF_BYTES = 1 << 22          # the kernel caps it at net.core.rmem_max


def parse_sim_endpoint(spec: str) -> tuple[str, str, int]:
    """``udp:HOST:PORT`` / ``tcp:HOST:PORT`` (also ``udpin:``/``udpout:``) -> (kind, host, port)."""
    try:
        kind, host, port = spec.rsplit(":", 2)
        kind = {"udpin": "udp", "udpout": "udp", "tcpin": "tcp"}.get(kind, kind)
        if kind not in ("udp", "tcp"):
            raise ValueError(kind)
        p = int(port)
        if not 0 <= p <= 65535:
            raise ValueError(port)
        return kind, host or "127.0.0.1", p
    except ValueError:
        raise ValueError(f"endpoint {spec!r}: expected udp:HOST:PORT or tcp:HOST:PORT") from None


class _UdpProtocol(asyncio.DatagramProtocol):
    def __init__(self, server: "VehicleServer"):
        self.server = server

    def datagram_received(self, data: bytes, addr) -> None:
        self.server._on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:          # e.g. ICMP port unreachable on loopback
        self.server.core.events["udp_error"] += 1


class VehicleServer:
    """asyncio driver: UDP (and optionally TCP) transports around a :class:`MavlinkVehicle`.

    ``udp`` / ``tcp``: (host, port) to listen on (port 0 = any free port; see ``udp_address`` /
    ``tcp_address`` after :meth:`start`). ``send_to``: static UDP peers that get every frame from the
    start (a client listening with ``udpin``). Learned UDP peers expire after ``peer_timeout_s`` of silence.
    """

    def __init__(self, core: MavlinkVehicle, *, udp: tuple[str, int] | None = ("127.0.0.1", 14540),
                 tcp: tuple[str, int] | None = None, send_to: Iterable[tuple[str, int]] = (),
                 tick_s: float = 0.002, peer_timeout_s: float = 30.0, tcp_max_buffer: int = 1 << 20):
        self.core = core
        self._udp_spec = udp
        self._tcp_spec = tcp
        self.send_to = [tuple(a) for a in send_to]
        self.tick_s = float(tick_s)
        self.peer_timeout_s = float(peer_timeout_s)
        self.tcp_max_buffer = int(tcp_max_buffer)
        self.udp_address: tuple[str, int] | None = None
        self.tcp_address: tuple[str, int] | None = None
        self._udp: asyncio.DatagramTransport | None = None
        self._tcp_server: asyncio.base_events.Server | None = None
        self._writers: dict[Any, asyncio.StreamWriter] = {}
        self._tcp_tasks: set[asyncio.Task] = set()
        self._peers: dict[tuple, float] = {}
        self._stop = asyncio.Event()
        self._loop: asyncio.AbstractEventLoop | None = None

    @property
    def peers(self) -> list[tuple]:
        return list(dict.fromkeys(self.send_to + list(self._peers)))

    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        if self._udp_spec is not None or self.send_to:
            host, port = self._udp_spec if self._udp_spec is not None else ("127.0.0.1", 0)
            self._udp, _ = await self._loop.create_datagram_endpoint(lambda: _UdpProtocol(self),
                                                                    local_addr=(host, port))
            self.udp_address = self._udp.get_extra_info("sockname")[:2]
            sock = self._udp.get_extra_info("socket")
            try:                                   # room for a burst (a parameter fetch, a fuzzer) on a busy host
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, UDP_RCVBUF_BYTES)
            except (OSError, AttributeError):      # pragma: no cover - the OS keeps its default
                pass
        if self._tcp_spec is not None:
            self._tcp_server = await asyncio.start_server(self._on_tcp, self._tcp_spec[0], self._tcp_spec[1])
            self.tcp_address = self._tcp_server.sockets[0].getsockname()[:2]

    def stop(self) -> None:
        self._stop.set()

    async def run(self, duration_sim_s: float | None = None) -> None:
        """Drive the simulation until :meth:`stop` (or ``duration_sim_s`` of simulated time)."""
        loop = self._loop or asyncio.get_running_loop()
        last_prune = loop.time()
        while not self._stop.is_set():
            now = loop.time()
            self._broadcast(self.core.update(now))
            if duration_sim_s is not None and self.core.sim_time >= duration_sim_s:
                break
            if now - last_prune > 1.0:
                last_prune = now
                self._prune_peers(now)
            await asyncio.sleep(self.tick_s)

    async def aclose(self) -> None:
        self._stop.set()
        if self._udp is not None:
            self._udp.close()
            self._udp = None
        if self._tcp_server is not None:
            self._tcp_server.close()
        for w in list(self._writers.values()):
            w.close()
        for t in list(self._tcp_tasks):
            t.cancel()
        if self._tcp_tasks:
            await asyncio.gather(*self._tcp_tasks, return_exceptions=True)
        if self._tcp_server is not None:
            await self._tcp_server.wait_closed()
            self._tcp_server = None
        for _ in range(3):                 # let the transports' connection_lost callbacks run
            await asyncio.sleep(0)

    async def __aenter__(self) -> "VehicleServer":
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.aclose()

    # -- internals
    def _prune_peers(self, now: float) -> None:
        for a, t in list(self._peers.items()):
            if now - t > self.peer_timeout_s:
                del self._peers[a]

    def _on_datagram(self, data: bytes, addr) -> None:
        loop = self._loop
        now = loop.time() if loop is not None else 0.0
        out = self.core.receive(data, now)
        if self.core.last_accepted:
            self._peers[tuple(addr[:2])] = now
        self._broadcast(out)

    def _broadcast(self, frames: Sequence[bytes]) -> None:
        if not frames:
            return
        if self._udp is not None:
            for addr in self.peers:
                for f in frames:
                    self._udp.sendto(f, addr)
        if self._writers:
            blob = b"".join(frames)
            for w in list(self._writers.values()):
                tr = w.transport
                if tr.is_closing():
                    continue
                if tr.get_write_buffer_size() > self.tcp_max_buffer:
                    self.core.events["tcp_drop"] += len(frames)
                    continue
                w.write(blob)

    async def _on_tcp(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        if task is not None:
            self._tcp_tasks.add(task)
        key = object()
        self._writers[key] = writer
        loop = asyncio.get_running_loop()
        try:
            while not self._stop.is_set():
                data = await reader.read(4096)
                if not data:
                    break
                self._broadcast(self.core.receive(data, loop.time(), link=key))
        except (ConnectionError, asyncio.CancelledError):
            pass
        finally:
            self._writers.pop(key, None)
            self.core.drop_link(key)
            writer.close()
            try:
                await writer.wait_closed()
            except (ConnectionError, asyncio.CancelledError):
                pass
            if task is not None:
                self._tcp_tasks.discard(task)
