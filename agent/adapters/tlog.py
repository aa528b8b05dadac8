"""MAVLink telemetry logs (tlogs) read with pymavlink into plain records.

A tlog (MAVProxy, QGroundControl, a companion's recorder) is a sequence of 8-byte big-endian wall-clock
stamps (microseconds), each followed by one MAVLink frame. :func:`read_tlog` streams it (one frame in
memory at a time) and yields frozen records with units in their names; the field names match
``sim_bridge.vehicle.telemetry`` so :meth:`agent.core.estimation.estimator.WindEstimator.feed` takes them.

Time: ``t_s`` is the vehicle's own clock (``time_boot_ms``, as the agent uses it). WIND carries no stamp
on the wire; it gets the newest vehicle time seen before it (what the runtime does). ``wall_s`` is the
tlog's own stamp. A reboot restarts ``time_boot_ms``: ``boot`` counts the time bases (0, 1, ...), so a
record is identified by (boot, t_s). Only frames from the autopilot (``sysid``, any component except
the companion's 191) are turned into records; every other frame and every undecodable one is counted in
:attr:`TlogReader.skipped`.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import os
from pathlib import Path
from struct import error as struct_error   # pymavlink raises it on a truncated payload
from typing import ClassVar, Iterator

from agent.core.errors import InputError

COMPANION_COMPONENT = 191
REBOOT_BACKSTEP_S = 5.0          # time_boot_ms going back by more than this is a new boot


class TlogError(InputError):
    """A tlog that cannot be read (missing, not a tlog); the message names the file."""


@dataclasses.dataclass(frozen=True, slots=True)
class TlogPosition:
    NAME: ClassVar[str] = "GLOBAL_POSITION_INT"
    t_s: float
    wall_s: float
    boot: int
    lat_deg: float
    lon_deg: float
    alt_rel_m: float
    vn_m_s: float
    ve_m_s: float
    vd_m_s: float


@dataclasses.dataclass(frozen=True, slots=True)
class TlogAttitude:
    NAME: ClassVar[str] = "ATTITUDE"
    t_s: float
    wall_s: float
    boot: int
    roll_rad: float
    pitch_rad: float
    yaw_rad: float


@dataclasses.dataclass(frozen=True, slots=True)
class TlogWind:
    """WIND (168): where the wind comes FROM (deg) and its speed; ``t_s`` the newest vehicle time before it."""

    NAME: ClassVar[str] = "WIND"
    t_s: float
    wall_s: float
    boot: int
    direction_deg: float
    speed_m_s: float
    speed_z_m_s: float


@dataclasses.dataclass(frozen=True, slots=True)
class TlogSimState:
    """SIM_STATE (108): SITL truth; ground velocity north/east/down and attitude."""

    NAME: ClassVar[str] = "SIM_STATE"
    t_s: float
    wall_s: float
    boot: int
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    vn_m_s: float
    ve_m_s: float
    vd_m_s: float


@dataclasses.dataclass(frozen=True, slots=True)
class TlogLandedState:
    """EXTENDED_SYS_STATE (245): landed_state (0 undefined, 1 on ground, 2 in air, 3 takeoff, 4 landing)."""

    NAME: ClassVar[str] = "EXTENDED_SYS_STATE"
    t_s: float
    wall_s: float
    boot: int
    landed_state: int


@dataclasses.dataclass(frozen=True, slots=True)
class TlogHeartbeat:
    NAME: ClassVar[str] = "HEARTBEAT"
    t_s: float
    wall_s: float
    boot: int
    armed: bool
    system_status: int
    custom_mode: int


TYPES = ("GLOBAL_POSITION_INT", "ATTITUDE", "WIND", "SIM_STATE", "EXTENDED_SYS_STATE", "HEARTBEAT")


class TlogReader:
    """Iterate the records of one tlog (see the module docstring); counters survive the iteration."""

    def __init__(self, path: str | os.PathLike, *, sysid: int = 1, types: tuple[str, ...] = TYPES):
        self.path = Path(path)
        if not self.path.is_file():
            raise TlogError(f"{self.path}: tlog not found")
        unknown = [t for t in types if t not in TYPES]
        if unknown:
            raise TlogError(f"{self.path}: cannot read message types {unknown} (known: {', '.join(TYPES)})")
        self.sysid = sysid
        self.types = frozenset(types)
        self.frames = 0
        self.boots = 0
        self.skipped: collections.Counter = collections.Counter()

    def __iter__(self) -> Iterator[object]:
        from pymavlink import mavutil

        try:
            conn = mavutil.mavlink_connection(str(self.path), dialect="ardupilotmega", notimestamps=False)
        except (OSError, ValueError) as exc:
            raise TlogError(f"{self.path}: cannot open as a tlog: {exc}") from None
        try:
            yield from self._records(conn)
        finally:
            conn.close()

    def _records(self, conn) -> Iterator[object]:
        t_now = math.nan               # newest vehicle time (s) in the current boot
        boot = 0
        types = self.types
        while True:
            try:
                msg = conn.recv_msg()
            except (OSError, ValueError, IndexError, struct_error) as exc:   # a truncated or corrupt tail
                self.skipped[f"undecodable: {type(exc).__name__}"] += 1
                break
            if msg is None:
                break
            typ = msg.get_type()
            if typ == "BAD_DATA":
                self.skipped["bad_data"] += 1
                continue
            self.frames += 1
            if msg.get_srcSystem() != self.sysid or msg.get_srcComponent() == COMPANION_COMPONENT:
                self.skipped["other_sender"] += 1
                continue
            wall = float(getattr(msg, "_timestamp", math.nan))
            tb = getattr(msg, "time_boot_ms", None)
            if tb is not None:
                t = tb / 1000.0
                if math.isfinite(t_now) and t < t_now - REBOOT_BACKSTEP_S:
                    boot += 1
                    self.boots = boot
                    t_now = t
                elif not math.isfinite(t_now) or t > t_now:
                    t_now = t
            if typ not in types:
                continue
            if typ == "GLOBAL_POSITION_INT":
                yield TlogPosition(t_now if tb is None else tb / 1000.0, wall, boot, msg.lat / 1e7, msg.lon / 1e7,
                                   msg.relative_alt / 1000.0, msg.vx / 100.0, msg.vy / 100.0, msg.vz / 100.0)
            elif typ == "ATTITUDE":
                yield TlogAttitude(tb / 1000.0, wall, boot, msg.roll, msg.pitch, msg.yaw)
            elif typ == "WIND":
                if math.isfinite(t_now):
                    yield TlogWind(t_now, wall, boot, msg.direction, msg.speed, msg.speed_z)
                else:
                    self.skipped["wind_before_time"] += 1
            elif typ == "SIM_STATE":
                if math.isfinite(t_now):
                    yield TlogSimState(t_now, wall, boot, msg.roll, msg.pitch, msg.yaw, msg.vn, msg.ve, msg.vd)
            elif typ == "EXTENDED_SYS_STATE":
                if math.isfinite(t_now):
                    yield TlogLandedState(t_now, wall, boot, int(msg.landed_state))
            elif typ == "HEARTBEAT":
                if msg.type == 6:      # MAV_TYPE_GCS: not the vehicle
                    continue
                yield TlogHeartbeat(t_now, wall, boot, bool(msg.base_mode & 128), int(msg.system_status),
                                    int(msg.custom_mode))


def read_tlog(path: str | os.PathLike, *, sysid: int = 1, types: tuple[str, ...] = TYPES) -> Iterator[object]:
    """Stream the records of one tlog (:class:`TlogReader` without the counters)."""
    return iter(TlogReader(path, sysid=sysid, types=types))
