"""Mode awareness and pilot takeover: the agent knows which mode it commanded; any other never fights it.

:class:`ModeWatch` (pure: wall times are arguments) keeps the set of HEARTBEAT ``custom_mode`` values the
agent's latest command can lead to (its own mode and the ones the autopilot moves to by itself: PX4's
AUTO.TAKEOFF -> AUTO.LOITER, RTL -> LAND), in the identified autopilot's numbering. While the vehicle is
armed, a mode outside that set (no judgement for ``takeover_grace_s`` after the agent's own mode command: the heartbeat may not show it yet)
is a takeover by a pilot or another client, and so is an RC override (:class:`RcWatch`: the vehicle's RC_CHANNELS
show a stick away from its rest; the agent never overrides): from then on the agent sends no flight command
(:meth:`PilotControl.gate` refuses them), keeps estimating and re-certifying the return from where the vehicle
is (``certify_period_s``), and shows the pilot's state in the log and the status line. A pilot selecting a
hand-back mode (``handback_modes``, GUIDED by default) gives control back: the agent re-plans from where the
vehicle is (the divert's certificate at the airspeed held, a hold is not a headway fault): with the parcel
still on board and EWR's forward decision admissible from an end of the leg whose return certifies, it flies
there and resumes the delivery; otherwise it flies to the certified return target and lands. A pilot who lands and disarms ends the sortie where the vehicle really is;
a pilot keeping control past ``pilot_timeout_s`` ends the agent's part (exit 6, the vehicle is the pilot's).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

from pymavlink.dialects.v20 import ardupilotmega as mav

from agent.runtime.common import GUIDED, LAND_MODE, RTL_MODE, CommandError, FlightAnomaly, PilotTakeover, _finite
from agent.runtime.ports import WALL_CLOCK, Clock, FlightLogPort, Ground, SortieServices, Telemetry, VehicleState

# the modes an agent command can leave the vehicle in: ArduCopter custom modes, PX4 (main << 16 | sub << 24)
_PX4 = lambda main, sub=0: (main << 16) | (sub << 24)           # noqa: E731
PX4_TAKEOFF, PX4_LOITER, PX4_RTL, PX4_LAND = _PX4(4, 2), _PX4(4, 3), _PX4(4, 5), _PX4(4, 6)
MODE_SETS = {"ardupilot": {"guided": {GUIDED}, "rtl": {RTL_MODE, LAND_MODE}, "land": {LAND_MODE}},
             "px4": {"guided": {PX4_LOITER, PX4_TAKEOFF}, "rtl": {PX4_RTL, PX4_LAND, PX4_LOITER},
                     "land": {PX4_LAND}}}
# commands that change the mode, and to which of the agent's modes
_COMMAND_MODES = {mav.MAV_CMD_NAV_TAKEOFF: "guided", mav.MAV_CMD_DO_REPOSITION: "guided",
                  mav.MAV_CMD_NAV_RETURN_TO_LAUNCH: "rtl", mav.MAV_CMD_NAV_LAND: "land"}
# commands the agent may still send while a pilot has control (they fly nothing)
PASSIVE_COMMANDS = {mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAV_CMD_REQUEST_MESSAGE}


class ModeWatch:
    """Which modes the agent commanded, and whether a pilot holds the vehicle (times are arguments)."""

    def __init__(self, params, autopilot=lambda: "ardupilot"):
        self.p = params
        self.autopilot = autopilot
        self.expected: set[int] = set()
        self._prev: set[int] = set()
        self._prev_until = -math.inf
        self.active = False            # a pilot (or another client) has the vehicle
        self.since = math.nan
        self.mode = -1
        self.takeovers = 0
        self.by_rc = False             # the takeover is an RC override (sticks), not a mode change

    def _sets(self) -> dict:
        return MODE_SETS["px4" if self.autopilot() == "px4" else "ardupilot"]

    def modes_for(self, name: str) -> set[int]:
        return set(self._sets()[name])

    def expect(self, name: str, now: float | None = None) -> None:
        """The agent is about to command mode ``name`` ('guided' | 'rtl' | 'land')."""
        now = time.monotonic() if now is None else now
        new = self.modes_for(name)
        if new != self.expected:
            self._prev, self._prev_until = self.expected, now + self.p.takeover_grace_s
            self.expected = new

    def before_command(self, cmd: int, params, now: float | None = None) -> None:
        """Every command the agent sends: a mode-changing one updates the expected modes."""
        name = _COMMAND_MODES.get(int(cmd))
        if int(cmd) == mav.MAV_CMD_DO_SET_MODE:
            main, sub = int(params[1]), int(params[2])
            for n, modes in self._sets().items():
                wire = main if self.autopilot() != "px4" else _PX4(main, sub)
                if wire in modes:
                    name = n
                    break
        if name is not None:
            self.expect(name, now)

    def is_handback(self, mode: int) -> bool:
        return any(mode in self.modes_for(n) for n in self.p.handback_modes)

    def is_pilot_mode(self, mode: int) -> bool:
        """A mode none of the agent's commands leads to (a pilot's: LOITER, STABILIZE, POSHOLD, ...)."""
        return not any(mode in modes for modes in self._sets().values())

    def observe(self, mode: int, armed: bool, now: float) -> str | None:
        """One vehicle HEARTBEAT: 'takeover' or 'handback' on a change of who has control, else None."""
        self.mode = int(mode)
        if self.active:
            if self.by_rc:             # sticks held: the hand-back is their release (rc_release), not the mode
                return None
            if armed and self.is_handback(mode):
                self.active = False
                self.expected = {m for n in self.p.handback_modes for m in self.modes_for(n) if m == mode} or \
                    self.modes_for(self.p.handback_modes[0])
                return "handback"
            return None
        if not armed or not self.expected:
            return None
        if mode in self.expected or now < self._prev_until:   # our own change may not show yet
            return None
        self.active, self.since = True, now
        self.takeovers += 1
        return "takeover"

    def rc_takeover(self, now: float) -> bool:
        """An RC override the agent did not command (it never sends one): True if it starts a takeover."""
        if self.active:
            return False
        self.active, self.since, self.by_rc = True, now, True
        self.takeovers += 1
        return True

    def rc_release(self, mode: int, armed: bool) -> str | None:
        """The sticks are back: 'handback' if the vehicle is still in a hand-back mode (the pilot never left
        it), else the takeover goes on as a mode takeover (GUIDED re-selected hands back)."""
        if not (self.active and self.by_rc):
            return None
        self.by_rc = False
        if armed and self.is_handback(mode):
            self.active = False
            return "handback"
        return None


class RcWatch:
    """RC override detection from the vehicle's RC_CHANNELS (wall times are arguments).

    A companion never sees another client's RC_CHANNELS_OVERRIDE (it is addressed to the autopilot, and a
    router sends it there only); it sees the autopilot's RC_CHANNELS, which carry the channels it uses,
    overrides applied (ArduPilot). The agent sends no override, so a stick channel (``rc_stick_channels``)
    further than ``rc_deadband_us`` from where it rested when the vehicle was armed, for ``rc_hold_s``, is a
    pilot's input; back within the deadband for ``rc_hold_s``, released. 0 and UINT16_MAX (no value) are not
    judged. The rest position is taken anew whenever the vehicle is disarmed."""

    def __init__(self, params):
        self.p = params
        self.rest: tuple[int, ...] | None = None
        self.held = False
        self._since = math.nan
        self.last: tuple[int, ...] = ()
        self.deviation_us = 0

    def observe(self, channels, armed: bool, now: float) -> str | None:
        """One RC_CHANNELS: 'override' or 'released' on a change, else None."""
        idx = [c - 1 for c in self.p.rc_stick_channels]
        if any(i >= len(channels) for i in idx):
            return None
        sticks = tuple(int(channels[i]) for i in idx)
        self.last = sticks
        if any(c in (0, 0xFFFF) for c in sticks):
            return None
        if not armed:
            self.rest, self._since = sticks, math.nan
            if self.held:
                self.held = False
                return "released"
            return None
        if self.rest is None:
            self.rest = sticks
            return None
        self.deviation_us = max(abs(a - b) for a, b in zip(sticks, self.rest))
        moved = self.deviation_us > self.p.rc_deadband_us
        if moved != self.held:
            if math.isnan(self._since):
                self._since = now
            if now - self._since >= self.p.rc_hold_s:
                self.held, self._since = moved, math.nan
                return "override" if moved else "released"
        else:
            self._since = math.nan
        return None


class PilotControl:
    """The pilot capability: who has the vehicle. Ports: ``state`` (the view, waking the waits), ``log``;
    ``autopilot()`` names the identified autopilot (its mode numbering), ``failsafe_active()`` goes into the
    records. It owns the mode awareness (``modes``: :class:`ModeWatch`), the RC override watch and ``phase``
    (the agent is waiting under a pilot: :meth:`PilotHost.pilot_phase`), and gates every command
    (:meth:`gate`): while a pilot has control only :data:`PASSIVE_COMMANDS` are sent."""

    def __init__(self, params, autopilot: Callable[[], str], state: VehicleState, log: FlightLogPort,
                 failsafe_active: Callable[[], bool], clock: Clock = WALL_CLOCK):
        self.p, self.state, self.log, self.failsafe_active, self.clock = params, state, log, failsafe_active, clock
        self.modes = ModeWatch(params, autopilot)
        self.rc: RcWatch | None = None            # made on the first RC_CHANNELS
        self.phase = False

    def on_heartbeat(self, mode: int, armed: bool) -> None:
        """One vehicle HEARTBEAT: a change of who has control is logged and wakes the waits."""
        v = self.state.view
        change = self.modes.observe(mode, armed, self.clock.monotonic())
        if change is not None:
            self.log.write({"event": "pilot_" + change, "mode": int(mode), "armed": bool(armed),
                            "t_s": _finite(v.t_s, -1.0), "rel_alt_m": _finite(v.rel_alt_m, -1.0),
                            "failsafe": bool(self.failsafe_active())})
            self.state.wake()

    def on_rc_channels(self, m) -> None:
        """One RC_CHANNELS of the vehicle: an RC override the agent did not command is a pilot takeover
        (:class:`RcWatch`); the sticks' release hands back while the vehicle is still in a hand-back mode."""
        rc = self.rc
        if rc is None:
            rc = self.rc = RcWatch(self.p)
        v = self.state.view
        n = max(0, min(int(getattr(m, "chancount", 18)) or 18, 18))
        chans = [int(getattr(m, f"chan{i}_raw")) for i in range(1, n + 1)]
        now = self.clock.monotonic()
        change = rc.observe(chans, v.armed, now)
        if change is None:
            return
        rec = {"via": "rc_override", "sticks": list(rc.last), "rest": list(rc.rest or ()),
               "deviation_us": int(rc.deviation_us), "mode": int(v.custom_mode), "armed": bool(v.armed),
               "t_s": _finite(v.t_s, -1.0), "rel_alt_m": _finite(v.rel_alt_m, -1.0),
               "failsafe": bool(self.failsafe_active())}
        if change == "override":
            if self.modes.rc_takeover(now):
                self.log.write({"event": "pilot_takeover", **rec})
            else:
                self.log.write({"event": "pilot_rc_input", **rec})   # the pilot already has it (a mode change)
        else:
            got = self.modes.rc_release(v.custom_mode, v.armed)
            self.log.write({"event": "pilot_handback" if got == "handback" else "pilot_rc_released", **rec})
        self.state.wake()

    def status(self) -> str | None:
        """The status line's pilot part, or None when the agent has control."""
        if not self.modes.active:
            return None
        held = self.clock.monotonic() - self.modes.since
        how = "RC override, " if self.modes.by_rc else ""
        return f"PILOT ({how}mode {self.modes.mode}, {held:.0f} s)"

    def check(self) -> None:
        """The agent's ``check`` part: a takeover raises out of every mission wait (not in the pilot phase)."""
        if self.modes.active and not self.phase:
            how = "an RC override" if self.modes.by_rc else f"mode {self.modes.mode}"
            raise PilotTakeover(f"{how} not commanded by the agent")

    def gate(self, cmd: int, params, name: str = "") -> None:
        """Before every command: never fight a pilot (a flight command while a pilot has control is refused,
        :class:`CommandError` with no result); a mode-changing one updates the expected modes."""
        if self.modes.active and int(cmd) not in PASSIVE_COMMANDS:
            raise CommandError(None, f"{name or cmd} (a pilot has control: not sent)")
        self.modes.before_command(cmd, params, self.clock.monotonic())


class PilotFlow:
    """The sortie flow under a pilot: certify the return while the pilot flies, re-plan and fly on after the
    hand-back. Built from its ports: Telemetry, the flight log, Ground (the failsafe's touchdown evidence and
    disarm), the PilotControl (its mode watch and ``phase``), the sortie's effects it flies on
    (:class:`~agent.runtime.sortie_host.SortieEffects`: the sortie's state, the divert plan, the legs) and the
    SortieServices, and the Clock of its waits; ``stop_reason()`` is the run's stop request, ``set_left_unsafe(why)`` books a vehicle left
    to the pilot."""

    def __init__(self, cfg, tel: Telemetry, log: FlightLogPort, ground: Ground, pilot_ctl: PilotControl, sortie,
                 services: SortieServices, counters: dict, *, stop_reason: Callable[[], str | None],
                 set_left_unsafe: Callable[[str], None], clock: Clock = WALL_CLOCK):
        self.cfg, self.tel, self.log, self.ground, self.pilot_ctl = cfg, tel, log, ground, pilot_ctl
        self.clock = clock                     # wall time: the pilot's timeout and the certify period
        self.sortie, self.services, self.counters = sortie, services, counters
        self.stop_reason, self.set_left_unsafe = stop_reason, set_left_unsafe

    def _pilot_edge(self):
        """The edge and its target the return is certified along: the leg being flown, else any out-edge of
        the sortie's node (before the first decision)."""
        u = self.sortie._goto_node
        last = self.sortie._last_decision
        if u is not None and last is not None and last[1].edge is not None:
            return int(last[1].edge), int(u)
        s = self.sortie._sortie
        node = int(s.node) if s is not None else int(self.sortie.scenario.depot)
        a, b = int(self.sortie.graph.out_ptr[node]), int(self.sortie.graph.out_ptr[node + 1])
        return (a, int(self.sortie.graph.dst[a])) if b > a else (None, None)

    async def pilot_phase(self, customer: int) -> dict | None:
        """A pilot has the vehicle: send nothing, keep certifying the return, wait for the hand-back (then
        re-plan from here and fly to a certified target), the pilot's landing (the sortie ends where the
        vehicle is) or ``pilot_timeout_s``. Returns the sortie's result (the run ends), or raises Diverted /
        FlightAnomaly from the resumed flight (fly_sortie's callers handle them)."""
        pp = self.cfg.pilot
        self.pilot_ctl.phase = True
        self.counters["pilot_takeovers"] = self.counters.get("pilot_takeovers", 0) + 1
        edge, u = self._pilot_edge()
        self.sortie._goto_node = None      # the leg's headway track is void: a pilot's hold is not a headway fault
        self.sortie._track = None
        t0 = self.clock.monotonic()
        next_cert = t0
        try:
            while True:
                now = self.clock.monotonic()
                if self.stop_reason() is not None:
                    self.set_left_unsafe(f"stop requested while a pilot had control ({self.stop_reason()})")
                    self.log.write({"event": "pilot_stop", "reason": self.stop_reason()})
                    return self._pilot_result(customer, "stopped while a pilot had control")
                if not self.tel.view.armed and self.ground.touched_down("ground"):
                    self.log.write({"event": "pilot_landed", "t_s": _finite(self.tel.view.t_s, -1.0),
                                    "evidence": self.ground.evidence_record()})
                    return self._pilot_result(customer, "the pilot landed")
                if not self.pilot_ctl.modes.active:
                    break
                if now - t0 > pp.pilot_timeout_s:
                    self.set_left_unsafe(f"a pilot kept control for more than {pp.pilot_timeout_s:.0f} s")
                    self.log.write({"event": "pilot_kept_control", "mode": self.pilot_ctl.modes.mode,
                                    "t_s": _finite(self.tel.view.t_s, -1.0)})
                    return self._pilot_result(customer, "a pilot kept control")
                if now >= next_cert and edge is not None and self.tel.link_alive() and self.tel.view.home is not None \
                        and math.isfinite(self.tel.view.lat_deg):
                    next_cert = now + pp.certify_period_s
                    self._pilot_certify(edge, u)
                await self.clock.sleep(0.05)
        finally:
            self.pilot_ctl.phase = False
        # hand-back: re-plan from where the vehicle is
        self.log.write({"event": "pilot_resume", "t_s": _finite(self.tel.view.t_s, -1.0), "edge": edge,
                        "airborne": not self.ground.on_ground()})
        if self.ground.on_ground():
            if self.tel.view.armed:
                await self.ground.disarm_on_ground()
            return self._pilot_result(customer, "handed back on the ground")
        if edge is None:
            raise FlightAnomaly("pilot hand-back with no edge to certify a return from")
        self.pilot_ctl.modes.expect("guided")
        resumed = await self._resume_delivery(customer, edge, u)
        if resumed is not None:
            return resumed
        await self.sortie.divert(FlightAnomaly("pilot hand-back: re-planned from where the vehicle is"), edge, u)
        raise FlightAnomaly("pilot hand-back: the divert returned without landing")   # pragma: no cover

    def _resume_plan(self, customer: int, edge: int, u: int):
        """After a hand-back with the parcel still on board: from where the vehicle is, each end x of the leg
        whose return certifies (:meth:`divert_plan`, E_rem less the flight to x) is tried as the next waypoint
        of the delivery: EWR's forward decision at x toward the customer (E_rem less that flight). The first
        that is admissible (on along the leg before back; never the customer itself, whose arrival is the
        drop's) is returned with its decision, else None (the return: :meth:`divert`)."""
        s = self.sortie._sortie
        if s is None or s.delivered or s.done or int(s.customer) != int(customer):
            return None, None
        dp = self.sortie.divert_plan(edge, u)
        tried = []
        for c in sorted(dp["candidates"], key=lambda c: c["node"] != u):
            if not c["certified"] or c["node"] == customer or c["via_edge"] is None:
                continue
            obs = dataclasses.replace(c["obs"], goal=int(customer), phase="outbound_loaded",
                                      payload_kg=float(s.payload_kg))
            d = self.sortie.planner.decide(dp["ctx"], obs)
            tried.append({"node": int(c["node"]), "edge": d.edge, "returning": d.returning, "reason": d.reason,
                          "return_margin_wh": c["margin_wh"]})
            if d.edge is not None and not d.returning:
                return c, tried
        return None, tried

    async def _resume_delivery(self, customer: int, edge: int, u: int) -> dict | None:
        """Resume the delivery after a hand-back when the certificate allows (:meth:`_resume_plan`): fly to
        the certified waypoint, then fly the sortie on from there (the driver's launch is skipped: the vehicle
        is airborne). None when it does not certify (the caller returns to a certified target instead)."""
        from agent.core.sortie import Goto

        best, tried = self._resume_plan(customer, edge, u)
        self.log.write({"event": "pilot_resume_check", "t_s": _finite(self.tel.view.t_s, -1.0), "edge": int(edge),
                        "tried": tried, "resume": None if best is None else int(best["node"])})
        if best is None:
            return None
        x, via = int(best["node"]), int(best["via_edge"])
        fp = self.cfg.flight
        self.sortie._goto_node = None
        await self.sortie._perform(Goto(node=x, edge=via, timeout_s=fp.headway_window_s))
        t_end = self.tel.view.t_s + fp.sortie_timeout_s
        while self.sortie._dist_to(x) > fp.acceptance_radius_m:   # bounded: headway watch (divert), battery, time
            if self.tel.view.battery_pct <= 0.0:
                raise FlightAnomaly(f"battery empty resuming toward node {x}", land=True)
            if self.tel.view.t_s > t_end:
                raise FlightAnomaly(f"resume to node {x} not done in {fp.sortie_timeout_s:.0f} s", land=True)
            await self.tel.hold_while_lost()
            await self.sortie._perform(Goto(node=x, edge=via, timeout_s=fp.decision_period_s))
        self.sortie._goto_node = None
        self.sortie._resume_airborne = True
        try:
            r = await self.sortie.fly_sortie(customer, x)
        finally:
            self.sortie._resume_airborne = False
        r["pilot"] = "handed back, delivery resumed"
        r["resumed_at_node"] = x
        return r

    def _pilot_certify(self, edge: int, u: int) -> None:
        try:
            dp = self.sortie.divert_plan(edge, u)
        except Exception as exc:   # noqa: BLE001 - certification under a pilot is advice, never fatal
            self.log.write({"event": "pilot_certify", "error": f"{type(exc).__name__}: {exc}"})
            return
        best = dp["plan"]
        self.log.write({"event": "pilot_certify", "t_s": dp["t_s"], "edge": int(edge),
                        "certified": best is not None,
                        "target": None if best is None else int(best["path"][-1]),
                        "margin_wh": None if best is None else float(best["margin_wh"])})

    def _pilot_result(self, customer: int, why: str) -> dict:
        from agent.core.mission import Outcome, start_sortie
        import dataclasses

        s = self.sortie._sortie or start_sortie(self.sortie.uav_id, customer, int(self.sortie.scenario.depot), self.sortie.params.uav.payload_kg)
        near = here = None
        if self.tel.view.home is not None and math.isfinite(self.tel.view.lat_deg):
            here = self.services.ne_of(self.tel.view.lat_deg, self.tel.view.lon_deg)
            d = [math.dist(here, self.sortie.graph.ne_m[n]) for n in range(len(self.sortie.graph.ne_m))]
            k = min(range(len(d)), key=d.__getitem__)
            near = k if d[k] <= self.cfg.flight.acceptance_radius_m else None
        if not s.done:
            s = dataclasses.replace(s, node=near if near is not None else s.node,
                                    outcome=Outcome.SUCCESS if s.delivered else Outcome.SAFE_ABORT)
            self.sortie._report(s, "aborted", why)
        self.sortie._sortie = s
        return self.sortie._result(s, customer, pilot=why, landed_node=near, ended_by_pilot=True,
                            at_ne_m=None if here is None else [round(float(x), 1) for x in here])

