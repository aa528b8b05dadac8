"""Real pymavlink frames as the link delivers them (packed as the autopilot's system and component, decoded), for
in-process tests of the telemetry and the connection; and a wind estimator that records its inputs."""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mav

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
