"""The one failsafe, touchdown on evidence, and disarm on the ground (:class:`Failsafe`, a capability the
agent composes).

Touchdown is judged on three independent, fresh sources from the locked vehicle (:func:`ground_votes`):

- L, EXTENDED_SYS_STATE.landed_state (when the autopilot streams it: PX4 by default, ArduCopter on request):
  ON_GROUND votes "ground", IN_AIR / TAKEOFF contradicts, LANDING says nothing (ArduCopter's land detector
  stays LANDING on the ground in turbulence);
- P, GLOBAL_POSITION_INT: relative altitude at or below ``touchdown_alt_m`` (PX4 reports ON_GROUND at
  +1.98 m) and |vertical speed| at or below ``touchdown_vz_m_s`` votes "ground", anything else contradicts;
- A, the HEARTBEAT's armed bit: disarmed votes "ground", armed says nothing.

A stale source (past its stream's deadline, :mod:`agent.runtime.watchdog`) says nothing. The verdict is
"ground" with two votes and no contradiction, "settled" with the position's vote alone and no contradiction
(on the ground, the autopilot does not confirm it), "air" with any contradiction, else "unknown"; it must hold
``touchdown_hold_s`` before it counts. One forged or stale disarmed HEARTBEAT is one vote: it never ends a
touchdown wait with the vehicle at altitude.

The failsafe never launches a landed vehicle: on the ground (held "ground" or "settled") and armed, it
disarms and never commands RTL, takeoff or a climbing mode. In the air it commands RTL (or LAND) and waits,
bounded by ``rtl_timeout_s``, for a held "ground"; a mode change away from RTL/LAND while airborne is
re-asserted within seconds (``reassert_period_s``) unless a pilot took over (a mode not among
``[pilot] handback_modes``): then it never fights, and waits (bounded by ``pilot_timeout_s``) for the pilot
to land or hand back. A refused disarm on the ground is retried, then forced (param2 21196) only when L and P
both say landed; a vehicle the agent cannot disarm is reported (``left_unsafe``, exit 6).
"""

from __future__ import annotations

import logging
import math

from pymavlink.dialects.v20 import ardupilotmega as mav

from agent.runtime.common import CommandError, HandedOver, _finite
from agent.runtime.ports import WALL_CLOCK, Clock, Commands, FlightLogPort, MissionFrame, Modes, SortieHooks, Telemetry

log = logging.getLogger(__name__)

FORCE_DISARM_MAGIC = 21196.0
MSG_POSITION, MSG_EXT_STATE = 33, 245


def ground_votes(fp, *, landed_state: int | None, rel_alt_m: float | None, vd_m_s: float | None,
                 armed: bool | None) -> tuple[set[str], set[str]]:
    """(votes for "on the ground", contradictions) of the fresh sources (None = stale or never sent)."""
    votes, against = set(), set()
    if landed_state is not None:
        if landed_state == mav.MAV_LANDED_STATE_ON_GROUND:
            votes.add("landed_state")
        elif landed_state in (mav.MAV_LANDED_STATE_IN_AIR, mav.MAV_LANDED_STATE_TAKEOFF):
            against.add("landed_state")
    if rel_alt_m is not None and math.isfinite(rel_alt_m):
        vz_ok = vd_m_s is None or not math.isfinite(vd_m_s) or abs(vd_m_s) <= fp.touchdown_vz_m_s
        if rel_alt_m <= fp.touchdown_alt_m and vz_ok:
            votes.add("position")
        else:
            against.add("position")
    if armed is False:
        votes.add("disarmed")
    return votes, against


def verdict(votes: set[str], against: set[str]) -> str:
    if against:
        return "air"
    if len(votes) >= 2:
        return "ground"
    if "position" in votes:
        return "settled"
    return "unknown"


class GroundEvidence:
    """The verdict over time: since when it has been at least "settled" / "ground" (wall times are arguments)."""

    def __init__(self):
        self.since: dict[str, float] = {}
        self.since_t_s: dict[str, float] = {}      # the same starts in vehicle time (the flight log's clock)
        self.last = ("unknown", set(), set())

    def update(self, now: float, votes: set[str], against: set[str], t_s: float | None = None) -> str:
        v = verdict(votes, against)
        self.last = (v, votes, against)
        for k, ok in (("ground", v == "ground"), ("settled", v in ("ground", "settled")),
                      ("landed", {"landed_state", "position"} <= votes and not against)):
            if ok:
                if k not in self.since and t_s is not None:
                    self.since_t_s[k] = t_s
                self.since.setdefault(k, now)
            else:
                self.since.pop(k, None)
                self.since_t_s.pop(k, None)
        return v

    def held(self, kind: str, now: float, hold_s: float) -> bool:
        t0 = self.since.get(kind)
        return t0 is not None and now - t0 >= hold_s


class Failsafe:
    """The failsafe capability: ground evidence, the one failsafe path, the disarm on the ground.

    Ports: ``tel`` (the view, link liveness, stream freshness, bounded waits), ``cmd`` (RTL / LAND / mode /
    SET_HOME / disarm), ``log``, ``modes`` (which modes RTL and LAND show as, whose a mode is), ``frame`` (where
    a node is, for DO_SET_HOME and the landed node), ``sortie`` (where an RTL should land, the failed sortie,
    the landing booked); ``cfg`` is the agent's configuration (data). It owns the evidence, whether the
    failsafe is running (``active``), its reasons and ``left_unsafe`` (why the vehicle may not be on the
    ground and disarmed: exit 6)."""

    def __init__(self, cfg, tel: Telemetry, cmd: Commands, log: FlightLogPort, modes: Modes, frame: MissionFrame,
                 sortie: SortieHooks, counters: dict, clock: Clock = WALL_CLOCK):
        self.cfg, self.tel, self.cmd, self.log, self.modes = cfg, tel, cmd, log, modes
        self.frame, self.sortie, self.counters, self.clock = frame, sortie, counters, clock
        self.evidence = GroundEvidence()           # touchdown evidence over time
        self.active = False                        # the failsafe is running (every wait's check lets it go on)
        self.reasons: list[str] = []
        self.left_unsafe: str | None = None
        self._rtl_point_set = False

    # ---------------------------------------------------------------- evidence
    def ground_evidence(self) -> str:
        """The instantaneous verdict of the fresh sources ("ground", "settled", "air", "unknown"), and the
        evidence's history updated with it."""
        v = self.tel.view
        now = self.clock.monotonic()
        pos_fresh = self.tel.stream_fresh(MSG_POSITION) and math.isfinite(v.t_s)
        ls_fresh = v.landed_state >= 0 and self.tel.stream_fresh(MSG_EXT_STATE)
        votes, against = ground_votes(self.cfg.failsafe, landed_state=v.landed_state if ls_fresh else None,
                                      rel_alt_m=v.rel_alt_m if pos_fresh else None,
                                      vd_m_s=v.vd_m_s if pos_fresh else None,
                                      armed=v.armed if self.tel.link_alive() else None)
        return self.evidence.update(now, votes, against, v.t_s if math.isfinite(v.t_s) else None)

    def on_ground(self) -> bool:
        """On the ground now (instantaneous): the fresh sources say "ground" or "settled"; with no fresh
        position or landed state, the disarmed bit alone (a vehicle never seen flying)."""
        v = self.ground_evidence()
        if v in ("ground", "settled"):
            return True
        return v == "unknown" and not self.tel.view.armed

    def touched_down(self, kind: str = "ground") -> bool:
        """The evidence has said ``kind`` ("ground", "settled" or "landed") for ``touchdown_hold_s``."""
        self.ground_evidence()
        return self.evidence.held(kind, self.clock.monotonic(), self.cfg.failsafe.touchdown_hold_s)

    def evidence_record(self) -> dict:
        v, votes, against = self.evidence.last
        return {"verdict": v, "votes": sorted(votes), "against": sorted(against),
                "landed_state": self.tel.view.landed_state, "rel_alt_m": _finite(self.tel.view.rel_alt_m, -1.0),
                "vd_m_s": _finite(self.tel.view.vd_m_s, 0.0), "armed": self.tel.view.armed}

    async def wait_touchdown(self, timeout_s: float, what: str) -> None:
        """Wait (bounded, holding while the link is lost) for the vehicle on the ground: a held "ground", or a
        held "settled" that the autopilot's landed state does not contradict (then disarm_on_ground decides)."""
        await self.tel.wait_flight(lambda: self.touched_down("ground") or self.touched_down("settled"), timeout_s, what)

    async def settle_on_ground(self) -> bool:
        """At the failsafe's start: does the vehicle sit on the ground? Waits (sending nothing) up to twice
        the hold time while the fresh sources say ground; False as soon as any says airborne."""
        fs = self.cfg.failsafe
        t_end = self.clock.monotonic() + 2.0 * fs.touchdown_hold_s + 1.0
        while self.clock.monotonic() < t_end:
            v = self.ground_evidence()
            if v == "air":
                return False
            if self.touched_down("settled"):
                return True
            if v == "unknown" and not self.tel.link_alive():
                return False
            await self.clock.sleep(0.05)
        return False

    # ---------------------------------------------------------------- the failsafe (one path)
    async def run(self, reason: str, *, land: bool = False, label: str = "failsafe") -> str:
        """The one failsafe: log; on the ground and armed, disarm (never a climbing command); in the air RTL
        (or LAND), then wait for touchdown on evidence (bounded), re-asserting a cancelled RTL/LAND unless a
        pilot took over, then disarm. Returns 'on_ground', 'handed_over', 'lost', 'no_vehicle' or 'pilot'."""
        fp = self.cfg.flight
        self.active = True
        self.counters["failsafes"] += 1
        self.reasons.append(reason)
        action = "land" if land else "rtl"
        self.log.write({"event": "failsafe", "reason": reason, "action": action,
                        "t_s": _finite(self.tel.view.t_s, -1.0),
                        "armed": self.tel.view.armed, "rel_alt_m": _finite(self.tel.view.rel_alt_m, -1.0),
                        "battery_pct": _finite(self.tel.view.battery_pct, -1.0)})
        log.warning("failsafe (%s): %s", action, reason)
        self.sortie.failsafe_started(reason)       # the sortie in flight, if any, is reported failed
        outcome = "on_ground"
        self._rtl_point_set = False
        t_end = self.clock.monotonic() + fp.rtl_timeout_s
        try:
            if self.tel.view.last_heartbeat_wall == -math.inf:
                outcome = "no_vehicle"          # never heard: nothing to command
            elif self.tel.link_alive() and await self.settle_on_ground():
                self.log.write({"event": "failsafe_on_ground", "evidence": self.evidence_record()})
                if self.tel.view.armed:             # landed and armed: disarm, never RTL (it would take off)
                    await self.disarm_on_ground()
            elif self.tel.view.armed or not self.tel.link_alive() or self.ground_evidence() == "air":
                await self._command(action, label, t_end)
                outcome = "handed_over"
                outcome = await self._wait(action, label, t_end)
                if outcome == "on_ground":
                    self.sortie.book_landing(f"failsafe {action}")
                if outcome == "on_ground" and self.tel.view.armed:
                    await self.disarm_on_ground()
        except HandedOver:
            outcome = "handed_over"
        except TimeoutError:
            outcome = "handed_over" if self.tel.link_alive() else "lost"
        finally:
            self.active = False
        if outcome in ("handed_over", "lost", "pilot") and self.left_unsafe is None:
            self.left_unsafe = f"failsafe ended '{outcome}'"
        self.log.write({"event": "failsafe_end", "reason": reason, "outcome": outcome,
                        "t_s": _finite(self.tel.view.t_s, -1.0), "armed": self.tel.view.armed,
                        "rel_alt_m": _finite(self.tel.view.rel_alt_m, -1.0), "evidence": self.evidence_record()})
        return outcome

    # ---------------------------------------------------------------- where an RTL lands
    def landed_node(self) -> int | None:
        """The mission node the vehicle sits on: the nearest node, if within the acceptance radius and the
        vehicle on the ground; None elsewhere (a field, 1.9 km from where the plan thought) or flying."""
        v = self.tel.view
        if not self.on_ground():
            return None
        node, d = self.frame.nearest_node(v.lat_deg, v.lon_deg)
        return node if d <= self.cfg.flight.acceptance_radius_m else None

    async def set_return_point(self, node: int, label: str) -> int | None:
        """Before an RTL: MAV_CMD_DO_SET_HOME (param1 0) at ``node``, so the autopilot's RTL lands there and not
        where it armed (ArduCopter) or last landed (PX4). COMMAND_INT in GLOBAL_INT, z AMSL = the current home's
        ground altitude (the mission's ground is flat): ArduCopter honours the frame, PX4 reads z as AMSL in any
        frame (both recorded ACCEPTED: ``../shared/data/*-sitl/README.md``). Best effort: refused, unanswered,
        the vehicle lost or a pilot in control, the RTL flies to the autopilot's own home. Logs
        ``rtl_destination``; returns the node the RTL is expected to land on (None: unknown)."""
        v = self.tel.view
        ok, why = False, None
        if self.frame.origin is not None and v.home is not None and self.tel.link_alive():
            lat, lon = self.frame.latlon_of(*self.frame.node_ne_m(int(node)))
            z = self.frame.alt_ref_msl_m()
            if math.isfinite(z):
                try:
                    await self.cmd.command(mav.MAV_CMD_DO_SET_HOME, (0, 0, 0, math.nan, int(round(lat * 1e7)),
                                                                     int(round(lon * 1e7)), z),
                                           use_int=True, frame=mav.MAV_FRAME_GLOBAL_INT, name=f"set_home ({label})")
                    ok = True
                except CommandError as exc:
                    why = str(exc)
            else:
                why = "no altitude reference"
        else:
            why = "no mission frame or vehicle"
        dest: int | None
        if ok:
            dest, d = int(node), 0.0
        else:
            h = v.home
            dest, d = self.frame.nearest_node(*h) if h is not None else (None, math.inf)
        self.log.write({"event": "rtl_destination", "set_home": ok, "wanted": int(node), "node": dest,
                        "home": list(v.home) if v.home else None, "why": why,
                        "dist_m": round(d, 1) if math.isfinite(d) else None, "t_s": _finite(v.t_s, -1.0)})
        return dest

    def _failsafe_modes(self, action: str) -> set[int]:
        return self.modes.modes_for("rtl") | self.modes.modes_for("land") if action == "rtl" \
            else self.modes.modes_for("land")

    async def _wait(self, action: str, label: str, t_end: float) -> str:
        """Touchdown after the failsafe command, bounded by ``t_end`` (wall). Airborne and out of RTL/LAND:
        re-asserted (a client cancelled it, or a pilot handed back) unless a pilot holds another mode."""
        fs, pp = self.cfg.failsafe, self.cfg.pilot
        last_assert = self.clock.monotonic()
        pilot_since = None
        while True:
            self.tel.check()
            now = self.clock.monotonic()
            if now >= t_end:
                raise TimeoutError("touchdown after the failsafe")
            if self.tel.link_alive() and (self.touched_down("ground") or self.touched_down("settled")):
                return "on_ground"
            mode = self.tel.view.custom_mode
            airborne = self.tel.link_alive() and self.tel.view.armed and self.ground_evidence() in ("air", "unknown")
            if airborne and mode not in self._failsafe_modes(action):
                if self.modes.is_handback(mode) or not self.modes.is_pilot_mode(mode):
                    pilot_since = None
                    if now - last_assert >= fs.reassert_period_s:
                        last_assert = now
                        self.counters["failsafe_reasserts"] = self.counters.get("failsafe_reasserts", 0) + 1
                        self.log.write({"event": "failsafe_cancelled", "mode": mode, "action": "reassert",
                                        "t_s": _finite(self.tel.view.t_s, -1.0)})
                        try:
                            await self._command(action, label + ", re-asserted", t_end)
                        except TimeoutError:
                            raise
                else:
                    if pilot_since is None:
                        pilot_since = now
                        self.log.write({"event": "failsafe_cancelled", "mode": mode, "action": "pilot",
                                        "t_s": _finite(self.tel.view.t_s, -1.0)})
                    if now - pilot_since > pp.pilot_timeout_s:
                        self.log.write({"event": "pilot_kept_control", "mode": mode, "in": "failsafe"})
                        return "pilot"
            elif mode in self._failsafe_modes(action):
                pilot_since = None
            await self.tel.wait_tick(0.05)

    async def _command(self, action: str, label: str, t_end: float) -> None:
        """RTL (or LAND) by command; if refused, by mode change; then LAND; retried while the link is lost
        until ``t_end``."""
        rtl = [(f"rtl ({label})", lambda: self.cmd.command(mav.MAV_CMD_NAV_RETURN_TO_LAUNCH, name=f"rtl ({label})")),
               ("set_mode(rtl)", lambda: self.cmd.set_mode("rtl"))]
        lnd = [(f"land ({label})", lambda: self.cmd.command(mav.MAV_CMD_NAV_LAND, (0, 0, 0, math.nan, 0, 0, 0),
                                                             name=f"land ({label})")),
               ("set_mode(land)", lambda: self.cmd.set_mode("land"))]
        tries = (rtl + lnd) if action == "rtl" else lnd
        while self.clock.monotonic() < t_end:
            self.tel.check()
            if self.tel.link_alive() and action == "rtl" and not self._rtl_point_set:
                self._rtl_point_set = True       # once per failsafe, when the vehicle can hear it
                await self.set_return_point(self.sortie.rtl_node(), label)
            if self.tel.link_alive():
                for call, make in tries:
                    try:
                        self.modes.expect("rtl" if call.startswith(("rtl", "set_mode(rtl")) else "land",
                                          self.clock.monotonic())
                        await make()
                        self.log.write({"event": "failsafe_commanded", "call": call,
                                        "t_s": _finite(self.tel.view.t_s, -1.0)})
                        return
                    except CommandError as exc:
                        self.log.write({"event": "failsafe_command_failed", "call": exc.call, "result": exc.result})
                        self.tel.check()
                        if not self.tel.link_alive():
                            break
                else:
                    await self.clock.sleep(0.5)   # every form refused with the link up: try again shortly
                    continue
            await self.clock.sleep(0.05)
        raise TimeoutError("failsafe command not acknowledged before rtl_timeout_s")

    # ---------------------------------------------------------------- disarm
    async def disarm_on_ground(self) -> bool:
        """On the ground, armed: wait for the autopilot's auto-disarm, else disarm; a refusal is retried
        ``disarm_retries`` times, then forced (param2 21196) only when landed_state and the position both say
        landed (held). True when disarmed; else ``left_unsafe`` says why (exit 6). Never raises a refusal."""
        lp, fs = self.cfg.link, self.cfg.failsafe
        try:
            await self.tel.wait_for(lambda: not self.tel.view.armed, fs.auto_disarm_wait_s, "auto-disarm",
                                    poll_s=0.05)
            return True
        except TimeoutError:
            pass
        for attempt in range(lp.disarm_retries + 1):
            if not self.tel.view.armed:
                return True
            if self.ground_evidence() == "air":
                self.log.write({"event": "disarm_skipped", "why": "airborne", "evidence": self.evidence_record()})
                break
            try:
                await self.cmd.safe(lambda: self.cmd.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, (0, 0, 0, 0, 0, 0, 0),
                                                             name="disarm"))
                await self.tel.wait_for(lambda: not self.tel.view.armed, 3.0, "disarmed heartbeat", poll_s=0.05)
                return True
            except (CommandError, TimeoutError) as exc:
                self.counters["disarm_refused"] += 1
                self.log.write({"event": "disarm_refused", "attempt": attempt,
                                "result": getattr(exc, "result", None)})
                await self.clock.sleep(1.0)
        if self.tel.view.armed and fs.force_disarm:
            try:
                await self.tel.wait_for(lambda: self.touched_down("landed"), fs.touchdown_hold_s + 1.0,
                                        "landed_state ON_GROUND and the position agreeing", poll_s=0.05)
            except TimeoutError:
                pass
            if self.touched_down("landed"):
                try:
                    await self.cmd.safe(lambda: self.cmd.command(mav.MAV_CMD_COMPONENT_ARM_DISARM,
                                                                 (0, FORCE_DISARM_MAGIC, 0, 0, 0, 0, 0),
                                                                 name="disarm (forced)"))
                    self.counters["disarm_forced"] = self.counters.get("disarm_forced", 0) + 1
                    self.log.write({"event": "disarm_forced", "evidence": self.evidence_record()})
                    await self.tel.wait_for(lambda: not self.tel.view.armed, 3.0, "disarmed heartbeat", poll_s=0.05)
                    return True
                except (CommandError, TimeoutError) as exc:
                    self.log.write({"event": "disarm_force_refused", "why": str(exc)})
            else:
                self.log.write({"event": "disarm_not_forced", "why": "landed_state and position do not both say landed",
                                "evidence": self.evidence_record()})
        if not self.tel.view.armed:
            return True
        self.left_unsafe = "armed on the ground: disarm refused"
        self.log.write({"event": "disarm_failed", "evidence": self.evidence_record()})
        log.error("vehicle left armed: the autopilot refused every disarm")
        return False
