"""A COMMAND_ACK that arrives behind a burst of telemetry while the agent's event loop is stalled still reaches
the agent (the kernel queues it: the link's UDP receive buffer is widened, :func:`agent.runtime.link.widen_rcvbuf`),
and in time (the link catches up on the stale telemetry ahead of it, :class:`agent.runtime.link.CatchUpLink`).

The flight tests fly sim_bridge at 60x: every simulated stream is 60 times faster in wall time, and under CPU load
the agent's loop stalls (seconds, measured in the flight log's ``loop`` record). With Linux's default 208 KiB
buffer (about 200 datagrams) the kernel dropped ~20,000 datagrams in a 30 s flight, COMMAND_ACKs among them, until
12 resends of a DO_REPOSITION went unanswered ("reposition: no COMMAND_ACK") and the flight ended in the failsafe.

Real sockets on 127.0.0.1, real pymavlink on both ends; the vehicle is a plain socket in a thread.
"""

from __future__ import annotations

import asyncio
import socket
import threading
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from agent.config import LinkParams
from agent.runtime.common import CommandError
from agent.runtime.link import UDP_RCVBUF_BYTES, VehicleLink, udp_kernel_drops

BURST = 3000          # datagrams the vehicle sends ahead of its ACK while the agent is stalled (~2 s at 60x)


class _UdpVehicle(threading.Thread):
    """A vehicle on a real loopback UDP socket (pymavlink frames both ways) that hands every COMMAND_LONG to
    :meth:`on_command`; it stops when its socket is closed or idle for 10 s."""

    def __init__(self, name: str):
        super().__init__(daemon=True, name=name)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(10.0)
        self.port = self.sock.getsockname()[1]
        self.mav = mav.MAVLink(None, srcSystem=1, srcComponent=1)

    def ack(self, m, addr, result: int) -> None:
        a = mav.MAVLink_command_ack_message(m.command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent())
        self.sock.sendto(a.pack(self.mav), addr)

    def on_command(self, m, addr) -> None:
        raise NotImplementedError

    def run(self) -> None:
        parser = mav.MAVLink(None)
        try:
            while True:
                data, addr = self.sock.recvfrom(4096)
                for m in parser.parse_buffer(data) or []:
                    if m.get_type() == "COMMAND_LONG":
                        self.on_command(m, addr)
        except OSError:                      # closed, or the timeout: the test is over
            pass


async def _open_link(vehicle: _UdpVehicle, params: LinkParams, **kw) -> VehicleLink:
    """The agent's link to ``vehicle``, its COMMAND_ACKs handed to the link as the Agent does."""
    vlink: VehicleLink | None = None

    def on_message(m):
        if m.get_type() == "COMMAND_ACK":
            vlink.on_command_ack(m)

    vlink = VehicleLink(params, send=lambda m: vlink.adapter.send(m), **kw)
    await vlink.open(f"udpout:127.0.0.1:{vehicle.port}", on_message)
    return vlink


class _Vehicle(_UdpVehicle):
    """Answers the first COMMAND_LONG with BURST ATTITUDE frames and then its COMMAND_ACK; resends get nothing,
    so the command succeeds only if that one ACK reaches the agent."""

    def __init__(self):
        super().__init__("stall-vehicle")
        self.sent = threading.Event()
        self.requests = 0

    def on_command(self, m, addr) -> None:
        self.requests += 1
        if self.requests > 1:
            return
        for k in range(BURST):
            self.sock.sendto(mav.MAVLink_attitude_message(k, 0, 0, 0, 0, 0, 0).pack(self.mav), addr)
        self.ack(m, addr, mav.MAV_RESULT_ACCEPTED)
        self.sent.set()


async def _command_behind_a_stall(vehicle: _Vehicle) -> tuple[int | None, dict, int]:
    vlink = await _open_link(vehicle, LinkParams(command_timeout_s=0.5, command_retries=3))
    try:
        task = asyncio.ensure_future(vlink.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, (33, 100000, 0, 0, 0, 0, 0),
                                                   name="set_message_interval(33)"))
        await asyncio.sleep(0)               # the request goes out
        assert vehicle.sent.wait(20.0), "the vehicle never answered"   # the loop is stalled meanwhile
        try:
            result: int | None = await task
        except CommandError as exc:
            assert exc.result is None, exc
            result = None
        return result, vlink.socket_report(), vlink.adapter.stats.rejected["superseded"]
    finally:
        vlink.adapter.close()


def _rmem_max() -> int | None:
    try:
        with open("/proc/sys/net/core/rmem_max") as f:
            return int(f.read())
    except (OSError, ValueError):
        return None


@pytest.mark.timeout(60)
def test_an_ack_behind_a_telemetry_burst_during_a_loop_stall_is_not_dropped_by_the_kernel():
    cap = _rmem_max()
    if cap is None or cap < UDP_RCVBUF_BYTES:
        pytest.skip(f"net.core.rmem_max ({cap}) caps a UDP receive buffer below {UDP_RCVBUF_BYTES} bytes")
    vehicle = _Vehicle()
    vehicle.start()
    try:
        result, rep, superseded = asyncio.run(_command_behind_a_stall(vehicle))
    finally:
        vehicle.sock.close()
    assert result == mav.MAV_RESULT_ACCEPTED, (rep, vehicle.requests)
    assert rep["udp_rcvbuf_bytes"] >= UDP_RCVBUF_BYTES, rep
    if rep["udp_kernel_drops"] is not None:   # Linux: the kernel's own count for the socket
        assert rep["udp_kernel_drops"] == 0, rep
    # the backlog was caught up at once: the ACK was handled before the resend timer, the stale attitudes skipped
    assert vehicle.requests == 1 and superseded == BURST - 1, (vehicle.requests, superseded)


def test_the_link_reports_its_receive_buffer_and_the_kernels_drops():
    async def main():
        vlink = VehicleLink(LinkParams(), send=lambda m: False)
        await vlink.open("udpout:127.0.0.1:9", lambda m: None)
        try:
            return vlink.socket_report()
        finally:
            vlink.adapter.close()
    rep = asyncio.run(main())
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    default = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    drops = udp_kernel_drops(sock)
    sock.close()
    assert rep["udp_rcvbuf_bytes"] >= default      # never smaller than the OS default
    assert drops is None or drops == 0
    assert rep["udp_kernel_drops"] is None or rep["udp_kernel_drops"] == 0


class _LateVehicle(_UdpVehicle):
    """A stalled autopilot: it answers the first request (SET_MESSAGE_INTERVAL of WIND, 168: refused, as PX4)
    only once the agent has resent it, the copies 0.3 s apart (its loop stalled again between them, as
    sim_bridge's did under load); everything after that at once (accepted)."""

    def __init__(self):
        super().__init__("late-vehicle")
        self.seen: list[int] = []          # param1 (the message id) of every COMMAND_LONG received
        self._held: list | None = []

    def _answer(self, m, addr) -> None:
        self.ack(m, addr, mav.MAV_RESULT_FAILED if int(m.param1) == 168 else mav.MAV_RESULT_ACCEPTED)

    def on_command(self, m, addr) -> None:
        self.seen.append(int(m.param1))
        if self._held is None:
            self._answer(m, addr)
            return
        self._held.append(m)
        if len(self._held) == 2:           # the request and its resend, answered 0.3 s apart
            self._answer(self._held[0], addr)
            time.sleep(0.3)
            self._answer(self._held[1], addr)
            self._held = None


async def _two_requests(vehicle: _LateVehicle) -> tuple[object, object, dict]:
    counters: dict = {}
    # (a 1 s timeout: the late answer comes 0.3 s after the first, well inside the wait for it even on a loaded host)
    vlink = await _open_link(vehicle, LinkParams(command_timeout_s=1.0, command_retries=3), counters=counters)
    out = []
    try:
        for msg_id in (168, 74):
            try:
                out.append(await vlink.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, 100000, 0, 0, 0, 0, 0),
                                               name=f"set_message_interval({msg_id})"))
            except CommandError as exc:
                out.append(exc.result)
    finally:
        vlink.adapter.close()
    return out[0], out[1], counters


@pytest.mark.timeout(60)
def test_a_late_answer_to_a_resent_request_is_not_taken_for_the_next_request_of_that_command():
    vehicle = _LateVehicle()
    vehicle.start()
    try:
        first, second, counters = asyncio.run(_two_requests(vehicle))
    finally:
        vehicle.sock.close()
    assert vehicle.seen[:2] == [168, 168], vehicle.seen            # the first request was resent
    assert first == mav.MAV_RESULT_FAILED                           # WIND refused
    assert second == mav.MAV_RESULT_ACCEPTED, (second, counters, vehicle.seen)   # VFR_HUD accepted, not "refused"
    assert counters.get("ack_late") == 1, counters                  # the resend's answer, taken as late
