"""Byte-stream transports for :class:`agent.adapters.mavlink_link.MavlinkLink`: a TCP client and a serial port.

Both feed :meth:`MavlinkLink.stream_received` with whatever the read returned: a MAVLink frame may be
split over reads or several frames may arrive in one, and the link's parser reassembles them. The TCP
client reconnects after EOF or a refused connection (an autopilot reboot ends ArduPilot SITL's TCP
link), with a bounded back-off; the link sends nothing while disconnected. The serial port needs
pyserial (``pip install pyserial``); without it, opening one is a clear :class:`ConfigError`.
"""

from __future__ import annotations

import asyncio
import threading

from agent.core.errors import ConfigError

RECONNECT_MIN_S = 0.2
RECONNECT_MAX_S = 2.0


class _TcpProtocol(asyncio.Protocol):
    def __init__(self, link, lost: asyncio.Future):
        self.link, self.lost = link, lost

    def connection_made(self, transport) -> None:
        self.transport = transport
        self.link.attach_stream(transport.write, kind="tcp")

    def data_received(self, data: bytes) -> None:
        self.link.stream_received(data)

    def connection_lost(self, exc) -> None:
        self.link.attach_stream(None, kind="tcp")
        self.link.stream_reset()
        if not self.lost.done():
            self.lost.set_result(exc)


class TcpClient:
    """Keeps one TCP connection to ``host:port`` open for ``link`` (reconnecting) until :meth:`close`."""

    def __init__(self, link, host: str, port: int):
        self.link, self.host, self.port = link, host, port
        self.connects = 0
        self.last_error: str = ""
        self._transport = None
        self._task: asyncio.Task | None = None
        self.connected = asyncio.Event()

    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._run())

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        backoff = RECONNECT_MIN_S
        while True:
            lost = loop.create_future()
            try:
                self._transport, _ = await loop.create_connection(lambda: _TcpProtocol(self.link, lost),
                                                                  self.host, self.port)
            except OSError as exc:
                self.last_error = f"tcp:{self.host}:{self.port}: {exc.strerror or exc}"
                self.link.stats.rejected["connect_error"] += 1
                await asyncio.sleep(backoff)
                backoff = min(2 * backoff, RECONNECT_MAX_S)
                continue
            self.connects += 1
            self.connected.set()
            backoff = RECONNECT_MIN_S
            await lost
            self.connected.clear()
            self._transport = None
            self.link.stats.rejected["stream_eof"] += 1
            await asyncio.sleep(RECONNECT_MIN_S)

    def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
        if self._transport is not None:
            self._transport.close()


async def open_tcp(link, host: str, port: int, first_connect_s: float = 1.0) -> TcpClient:
    """Attach a reconnecting TCP client to ``link``; waits up to ``first_connect_s`` for the first connection
    (an autopilot that is not up yet is not an error: the client keeps trying)."""
    client = TcpClient(link, host, port)
    link.attach_stream(None, client.close, kind="tcp")
    link.tcp_client = client
    client.start()
    try:
        await asyncio.wait_for(client.connected.wait(), first_connect_s)
    except asyncio.TimeoutError:
        pass
    return client


class SerialPort:
    """A serial port read by a daemon thread; bytes are handed to the loop with ``call_soon_threadsafe``."""

    def __init__(self, link, device: str, baud: int):
        try:
            import serial  # pyserial: a dependency of the lean install
        except ImportError:
            raise ConfigError(f"mavlink endpoint serial:{device}:{baud}: pyserial is not installed "
                              f"(pip install pyserial, or reinstall ewr)") from None
        try:
            self.port = serial.Serial(device, baud, timeout=0.05)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise ConfigError(f"mavlink endpoint serial:{device}:{baud}: cannot open: {exc}") from None
        self.link = link
        self._stop = threading.Event()
        self._loop = asyncio.get_running_loop()
        self._thread = threading.Thread(target=self._read, name=f"serial {device}", daemon=True)

    def start(self) -> None:
        self.link.attach_stream(self.port.write, self.close, kind="serial")
        self._thread.start()

    def _read(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.port.read(4096)
            except Exception:  # unplugged: stop reading; the agent sees the vehicle lost
                self._loop.call_soon_threadsafe(self.link.attach_stream, None, None, "serial")
                return
            if data:
                self._loop.call_soon_threadsafe(self.link.stream_received, data)

    def close(self) -> None:
        self._stop.set()
        try:
            self.port.close()
        except Exception:
            pass


async def open_serial(link, device: str, baud: int) -> SerialPort:
    sp = SerialPort(link, device, baud)
    sp.start()
    return sp
