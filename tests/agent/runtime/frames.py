"""For in-process tests of the telemetry and what is built on it: real pymavlink frames as the link delivers them
(packed as the autopilot's system and component, decoded), a wind estimator that records its inputs, a clock the
test sets, and a :class:`VehicleTelemetry` with its ports recorded (:func:`rig`)."""

from __future__ import annotations

import asyncio
import types

from pymavlink.dialects.v20 import ardupilotmega as mav

from agent.config import AgentConfig, LinkParams
from agent.runtime.telemetry import RunState, VehicleTelemetry
from tests.agent.runtime.fakes import ListLog

ARDUPILOT, PX4 = mav.MAV_AUTOPILOT_ARDUPILOTMEGA, mav.MAV_AUTOPILOT_PX4
ARMED = mav.MAV_MODE_FLAG_SAFETY_ARMED | mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
DISARMED = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


def frame(msg, sysid: int = 1, compid: int = 1):
    """``msg`` as the link delivers it: packed by system ``sysid`` component ``compid``, decoded."""
    buf = msg.pack(mav.MAVLink(None, srcSystem=sysid, srcComponent=compid))
    (m,) = mav.MAVLink(None).parse_buffer(buf)
    return m


def heartbeat(armed: bool = False, status: int = mav.MAV_STATE_STANDBY, autopilot: int = ARDUPILOT, mode: int = 4):
    return mav.MAVLink_heartbeat_message(mav.MAV_TYPE_QUADROTOR, autopilot, ARMED if armed else DISARMED, mode,
                                         status, 3)


def position(t_ms: int, rel_alt_m: float = 30.0, vn_m_s: float = 0.0, ve_m_s: float = 0.0):
    return mav.MAVLink_global_position_int_message(t_ms, 470000000, 80000000, int(430_000 + rel_alt_m * 1000),
                                                   int(rel_alt_m * 1000), int(vn_m_s * 100), int(ve_m_s * 100), 0, 0)


def system_time(t_ms: int):
    return mav.MAVLink_system_time_message(0, t_ms)


def home():
    return mav.MAVLink_home_position_message(470000000, 80000000, 430000, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0)


class SpyEstimator:
    """The estimator's inputs, recorded."""

    def __init__(self):
        self.calls: list[tuple] = []

    def __getattr__(self, name):
        if name in ("position", "attitude", "wind", "wind_cov"):
            return lambda *args, **kw: self.calls.append((name, args, kw))
        raise AttributeError(name)


class ManualClock:
    """The Clock port at a wall time the test sets."""

    def __init__(self, t: float = 1000.0):
        self.t = t

    def monotonic(self) -> float:
        return self.t

    async def sleep(self, seconds: float) -> None:
        self.t += seconds
        await asyncio.sleep(0)


def rig(clock=None, estimator=None, **link):
    """A VehicleTelemetry over ``[link]`` overrides, with its ports recorded: frames sent, the log, the reboot
    hook's calls, whether the failsafe runs, what ``check`` raises."""
    cfg = AgentConfig(link=LinkParams(**link), flight_log="/dev/null")
    r = types.SimpleNamespace(sent=[], log=ListLog(), run=RunState(), rebooted=0, failsafe=False, raise_=None,
                              counters={"reboots": 0, "holds": 0})

    def check():
        if r.raise_ is not None:
            raise r.raise_

    def on_reboot():
        r.rebooted += 1
    est = estimator if estimator is not None else SpyEstimator()
    r.tel = VehicleTelemetry(cfg.link, cfg.streams, r.run, r.log, est, r.counters, send=lambda m: r.sent.append(m) or True, check=check,
                             failsafe_active=lambda: r.failsafe, airspeed_m_s=lambda: 10.0,
                             clock=clock if clock is not None else ManualClock())
    r.tel.on_reboot.append(on_reboot)
    return r
