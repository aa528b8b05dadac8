"""An autopilot at the frame level inside the agent's own event loop (no socket, no thread, no subprocess).

:class:`LoopbackVehicle` is the Agent's ``link``: every frame the agent sends (``send``) is answered as a
disarmed ArduCopter on the ground at the depot would answer it: COMMAND_LONG / COMMAND_INT with a COMMAND_ACK
addressed to the agent (``answers`` per command id overrides ACCEPTED; "none" sends no ACK), SET_MESSAGE_INTERVAL
starts (or stops) that stream at the requested rate, REQUEST_MESSAGE(AUTOPILOT_VERSION) sends it. :meth:`run`
streams, at 50 Hz of wall time, its heartbeat (1 Hz) and every requested stream, as real pymavlink frames
(packed as system 1 component 1, decoded) handed to ``agent.on_message``. :meth:`reboot` restarts its clock and
forgets every stream request, as an autopilot power cycle does. For the agent's logic across its capabilities;
the process boundary (UDP, the lock, signing, MAVProxy) keeps its socket tests.
"""

from __future__ import annotations

import asyncio

from pymavlink.dialects.v20 import ardupilotmega as mav

from tests.agent.runtime.frames import frame, heartbeat, home, position

COMPANION = 191


def _stream_frame(msg_id: int, t_ms: int):
    if msg_id == 33:
        return position(t_ms, rel_alt_m=0.0)
    if msg_id == 30:
        return mav.MAVLink_attitude_message(t_ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    if msg_id == 147:
        return mav.MAVLink_battery_status_message(0, 0, 0, 2500, [4000, 4000, 4000, 4000] + [65535] * 6, 100, 0, 0,
                                                  95)
    if msg_id == 242:
        return home()
    if msg_id == 168:
        return mav.MAVLink_wind_message(90.0, 2.0, 0.0)
    if msg_id == 74:
        return mav.MAVLink_vfr_hud_message(0.0, 0.0, 0, 0, 0.0, 0.0)
    if msg_id == 245:
        return mav.MAVLink_extended_sys_state_message(0, mav.MAV_LANDED_STATE_ON_GROUND)
    if msg_id == 65:
        return mav.MAVLink_rc_channels_message(t_ms, 8, *([1500] * 8), *([0] * 10), 255)
    if msg_id == 1:
        return mav.MAVLink_sys_status_message(0, 0, 0, 0, 16000, -1, 95, 0, 0, 0, 0, 0, 0)
    return None


class LoopbackVehicle:
    def __init__(self, agent, answers: dict[int, str] | None = None):
        self.agent = agent
        self.answers = dict(answers or {})
        self.t_ms = 10_000                      # its boot clock
        self.rates_hz: dict[int, float] = {}
        self.sent: list = []                    # what the agent sent, decoded
        self.status = mav.MAV_STATE_STANDBY
        self._due: dict[int, int] = {}
        self._hb_due = 0
        self.paused = False                     # a silent vehicle (the link lost)

    # ---------------------------------------------------------------- the agent's link
    def send(self, msg) -> bool:
        self.sent.append(msg)
        t = msg.get_type()
        if t in ("COMMAND_LONG", "COMMAND_INT"):
            cmd = int(msg.command)
            answer = self.answers.get(cmd, "accepted")
            if answer == "none":
                return True
            result = mav.MAV_RESULT_ACCEPTED if answer == "accepted" else mav.MAV_RESULT_DENIED
            if result == mav.MAV_RESULT_ACCEPTED and cmd == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
                msg_id, interval_us = int(msg.param1), float(msg.param2)
                if interval_us > 0:
                    self.rates_hz[msg_id] = 1e6 / interval_us
                else:
                    self.rates_hz.pop(msg_id, None)
            if (result == mav.MAV_RESULT_ACCEPTED and cmd == mav.MAV_CMD_REQUEST_MESSAGE
                    and int(msg.param1) == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION):
                self._deliver(mav.MAVLink_autopilot_version_message(0, 4 << 24 | 5 << 16 | 7 << 8, 0, 0, 0,
                                                                    [0] * 8, [0] * 8, [0] * 8, 0, 0, 0))
            self._deliver(mav.MAVLink_command_ack_message(cmd, result, 0, 0, 1, COMPANION))
        return True

    def close(self) -> None:
        pass

    def _deliver(self, msg) -> None:
        if not self.paused:
            asyncio.get_running_loop().call_soon(self.agent.on_message, frame(msg))

    # ---------------------------------------------------------------- the vehicle
    def reboot(self) -> None:
        """A power cycle: the boot clock restarts, every stream request is forgotten, a BOOT heartbeat first."""
        self.t_ms = 300
        self.rates_hz.clear()
        self._due.clear()
        self._hb_due = 0
        self.status = mav.MAV_STATE_BOOT

    async def run(self) -> None:
        while True:
            if not self.paused:
                if self.t_ms >= self._hb_due:
                    self._deliver(heartbeat(status=self.status))
                    self._hb_due = self.t_ms + 1000
                    self.status = mav.MAV_STATE_STANDBY
                for msg_id, hz in list(self.rates_hz.items()):
                    if self.t_ms >= self._due.get(msg_id, 0):
                        self._due[msg_id] = self.t_ms + max(int(1000 / hz), 20)
                        m = _stream_frame(msg_id, self.t_ms)
                        if m is not None:
                            self._deliver(m)
            await asyncio.sleep(0.02)
            self.t_ms += 20
