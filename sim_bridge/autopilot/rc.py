"""RC input of the simulated autopilot, as ArduCopter has it: the radio's channels, RC_CHANNELS_OVERRIDE, RC_CHANNELS.

- The radio: with no transmitter, ArduPilot SITL's RC inputs read roll, pitch and yaw 1500, throttle 1000, the
  mode channel 5 at 1800 (``../shared/data/ardupilot-sitl/companion-request-data-stream.tlog``: 456 RC_CHANNELS,
  chancount 8, rssi 255, all the same).
- RC_CHANNELS_OVERRIDE (70) is taken only from the system id ``MAV_GCS_SYSID`` (ArduPilot's GCS_MAVLINK
  handle_rc_channels_override: "only accept control from our gcs"); channels 1-8: UINT16_MAX leaves the
  channel as it is, 0 releases it to the radio; channels 9-18: 0 or UINT16_MAX leave it, UINT16_MAX - 1
  releases it. An override lapses ``RC_OVERRIDE_TIME`` (3 s) of autopilot time after its last message.
- RC_CHANNELS (65), on request (SET_MESSAGE_INTERVAL): what the autopilot uses, overrides applied (ArduPilot
  dev docs, "RC Input": a companion monitors the pilot's inputs through RC_CHANNELS). The simulated copter
  flies GUIDED, AUTO, RTL and LAND, where ArduCopter ignores roll, pitch and throttle sticks; sticks do not
  move it, and the mode channel does not switch modes (a ground station's DO_SET_MODE does).
"""

from __future__ import annotations


RC_SITL_DEFAULT = (1500, 1500, 1000, 1500, 1800, 1000, 1000, 1800)
RC_OVERRIDE_TIME_S = 3.0
N_RC = 18


class RcMixin:
    """The vehicle's RC channels (a mixin of :class:`sim_bridge.autopilot.vehicle.MavlinkVehicle`)."""

    def _rc_init(self) -> None:
        self.rc_radio = list(RC_SITL_DEFAULT) + [0] * (N_RC - len(RC_SITL_DEFAULT))
        self._rc_override: list[tuple[int, float] | None] = [None] * N_RC     # (value, autopilot time s)
        self.rc_overrides_accepted = 0

    def _on_rc_channels_override(self, m) -> None:
        p = self._params.get("MAV_GCS_SYSID")   # type: ignore[attr-defined]
        gcs = int(p.value) if p is not None else 255
        if m.get_srcSystem() != gcs or m.target_system not in (0, self.sysid):   # type: ignore[attr-defined]
            return
        t = self.state.t_s   # type: ignore[attr-defined]
        for i in range(N_RC):
            v = int(getattr(m, f"chan{i + 1}_raw", 0xFFFF))
            if i < 8:
                if v == 0xFFFF:
                    continue
                release = v == 0
            else:
                if v in (0, 0xFFFF):
                    continue
                release = v == 0xFFFE
            self._rc_override[i] = None if release else (v, t)
        self.rc_overrides_accepted += 1

    def rc_channels(self) -> list[int]:
        """The channels the autopilot uses now: an override younger than RC_OVERRIDE_TIME, else the radio."""
        t = self.state.t_s   # type: ignore[attr-defined]
        out = []
        for i in range(N_RC):
            o = self._rc_override[i]
            if o is not None and t - o[1] > RC_OVERRIDE_TIME_S:
                self._rc_override[i] = o = None
            out.append(o[0] if o is not None else self.rc_radio[i])
        return out

    def _build_rc_channels(self, t: float) -> None:
        ch = self.rc_channels()
        self._send(self._mav.rc_channels_encode(int(t * 1000), 8, *ch, 255))   # type: ignore[attr-defined]
