"""The sortie's effects (:class:`SortieEffects`): the host of the core's one sortie driver
(:mod:`agent.core.sortie`). It performs the driver's effects (decide, reposition, arrive, divert, land, the
cruise speed) as commands and waits on telemetry, and turns its records into the flight log and the fleet
link. An object built from its ports (:mod:`agent.runtime.ports`: Telemetry, Commands, FlightLogPort,
MissionFrame, Ground, SortieServices); it owns the sortie's state (the sortie, the leg, the last decision,
the burn watch, the planning ``params``)."""

from __future__ import annotations

import asyncio
import dataclasses
import math
import time
from typing import Protocol

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mav

from agent.core.airspeed import airspeed_as_flown_m_s, effective_airspeed_m_s, planning_airspeed_m_s  # noqa: F401 (re-exported)
from agent.core.graph import EdgeWind
from agent.core.mission import (Outcome, start_sortie)
from agent.core.sortie import (Event, FlightStatus, Goto, Hold, Land, Reading, Release, ReturnToLaunch,
                               Sense, SortiePolicy, SortieSpec, Takeoff, run_async, sortie_driver)
from agent.core.step import StepContext, UavObservation

from agent.core.explain import check_summary, decision_terms
from agent.core.pipeline import (ESTIMATE_KEYS, decision_inputs, estimate_record, fleet_map, merge_observations,
                                 step_context)
from agent.runtime.common import CommandError, FlightAnomaly, _finite
from agent.runtime.ports import AutopilotInfo, Commands, FlightLogPort, Ground, MissionFrame, SortieServices, Telemetry


class SortieTelemetry(Telemetry, AutopilotInfo, Protocol):
    """What the sortie reads of the telemetry: the view, the waits, the hold while lost, the autopilot's name."""


class Diverted(Exception):
    """A sortie ended by a divert: landed at the certified return target ``node`` (not a failure)."""

    def __init__(self, node: int, what: str):
        super().__init__(what)
        self.node = node


class SortieEffects:
    """The sortie flow's effects and state, on its ports. ``params`` is the planning model this object keeps
    (the cruise speed and the speed as flown replace it); ``graph``, ``windows``, ``scenario``, ``uav_id``,
    ``planner`` and ``counters`` are the mission's data and the run's counters."""

    def __init__(self, cfg, params, tel: SortieTelemetry, cmd: Commands, log: FlightLogPort, frame: MissionFrame,
                 ground: Ground, host: SortieServices, *, graph, windows, scenario, uav_id: int, planner,
                 counters: dict):
        self.cfg, self.params, self.tel, self.cmd, self.log = cfg, params, tel, cmd, log
        self.frame, self.ground, self.host = frame, ground, host
        self.graph, self.windows, self.scenario, self.uav_id = graph, windows, scenario, uav_id
        self.planner, self.counters = planner, counters
        self._sortie = None                        # the sortie flown (agent.core.mission.SortieState)
        self._goto_node: int | None = None         # the node of the leg commanded
        self._track: list = []                     # (t_s, distance to the leg's node) along the leg
        self._last_decision = None                 # (obs, decision, margin Wh) of the latest decision
        self._edge_watch = None                    # (edge, energy at start Wh, certified E + dE_W Wh)
        self._prev_mean = None                     # W_hat_t- of the next decision
        self._decision_pos_wall = math.nan         # wall time of the position the latest decision sensed
        self._resume_airborne = False              # a delivery resumed after a pilot's hand-back
        self._diverting = False
        self._refusal = None

    @property
    def view(self):
        return self.tel.view

    @property
    def fleet(self):
        """The fleet client (set by the CLI after the Agent is built; None alone)."""
        return self.host.fleet

    @property
    def estimator(self):
        """The wind estimator (the Agent replaces it on an autopilot reboot)."""
        return self.host.estimator

    def energy_now(self):
        """E_rem and its error bound (dE_soc) as the autopilot reports them: :func:`agent.core.battery.energy_estimate`
        with the pack read at connection (``self.pack``: E_pack Wh, V_nom), percent x E_max without it."""
        from agent.core.battery import BatteryReading, e_rem

        v = self.view
        pack_wh, nominal_v = self.host.pack or (None, None)
        r = BatteryReading(v.battery_pct, v.battery_energy_consumed_hj, v.battery_current_consumed_mah,
                           v.battery_voltage_v, getattr(v, "battery_current_sensor", None))
        en, self._batt_anchor = e_rem(r, getattr(self, "_batt_anchor", None), v.armed, pack_wh, nominal_v,
                                      self.params.uav.battery_capacity_wh, self.params.margin.soc_error_frac,
                                      self.cfg.battery.voltage_error_frac, self.cfg.battery.percent_error_frac)
        if en.disagree_wh > 0 and not getattr(self, "_batt_disagree_logged", False):
            self._batt_disagree_logged = True       # once per run: the counter and the percent disagree
            self.log.write({"event": "battery_disagree", "source": en.source, "e_rem_wh": en.e_rem_wh,
                            "disagree_wh": en.disagree_wh, "pct": _finite(v.battery_pct, -1.0),
                            "t_s": _finite(v.t_s, -1.0)})
        return en

    def observe(self, sortie) -> UavObservation:
        en = self.energy_now()
        return UavObservation(self.uav_id, self.view.t_s, sortie.node, sortie.goal, sortie.phase, sortie.payload_kg,
                              en.e_rem_wh, en.err_wh)

    def _estimate(self, t_s: float):
        """The estimator's output at t_s and the plain record of it that the flight log keeps."""
        est = self.estimator.estimate(t_s)
        return est, estimate_record(est, t_s)

    def _margin_of(self, obs, d, ctx=None) -> float:
        """The certified margin (Wh) of decision ``d``. Forward: the decision rule's slack of the chosen edge,
        E_rem - E(e) - E_ret(u) - E_safe - dE_W (the planner's own value). Returning: the return
        certificate's slack E_rem - E_res - dE_soc - E_ret(v) on the bound the planner used (EWRPlanner._return:
        the hover at a certified target, the certificate it follows, the fresh return search or the depot's),
        clipped at -E_max as the driver clips M_min (no return path: -E_max). NaN when it cannot be told."""
        if not d.returning:
            m = self.planner.last_margins.get(self.uav_id)
            if d.edge is None or m is None:
                return math.nan
            i = d.edge - int(self.graph.out_ptr[obs.node])
            return float(m[i]) if 0 <= i < len(m) else math.nan
        if ctx is None:
            return math.nan
        e_max = self.params.uav.battery_capacity_wh
        if d.target is None:                     # no return path: nothing certifies
            return -e_max
        v, path = int(obs.node), tuple(int(n) for n in d.path)
        budget = obs.energy_rem_wh - ctx.floor_wh - obs.soc_error_wh
        keep = getattr(ctx, "last_return_depot_only", None)   # the searches below must not change the context
        try:
            e_ret, p_ret = ctx.robust_return(obs, v, ctx.t_s)
            cert = getattr(self.planner, "_cert", {}).get(self.uav_id)
            rem = cert.remaining(v) if cert is not None else None
            bound = math.nan
            if path == (v,):
                bound = e_ret if len(p_ret) == 1 else math.nan   # holding / landing at the target: its hover
            elif rem is not None and tuple(rem[0]) == path and (not math.isfinite(e_ret) or e_ret > budget) \
                    and rem[1] < e_ret:
                bound = rem[1]                                   # following the return certificate
            elif tuple(p_ret) == path:
                bound = e_ret
            else:
                e_dep, p_dep = ctx.depot_return(obs, v)
                if tuple(p_dep) == path:
                    bound = e_dep
        finally:
            if keep is not None:
                ctx.last_return_depot_only = keep
        if not math.isfinite(bound):
            return -e_max if bound == math.inf else math.nan
        return max(budget - float(bound), -e_max)

    def _note_decision(self, obs, d, ctx) -> float:
        """Keep what the fleet status says about this sortie (its refusal) and return ``d``'s margin."""
        flags = getattr(self, "_status_flags", None)
        if flags is None:
            flags = self._status_flags = {"decisions": 0, "refused": False, "divert_margin_wh": None}
        if flags["decisions"] == 0 and d.returning and obs.goal is not None:
            flags["refused"] = True              # the launch decision found no admissible edge
        flags["decisions"] += 1
        flags["recheck"] = None
        try:
            return self._margin_of(obs, d, ctx)
        except Exception as exc:  # noqa: BLE001 - what the fleet is told must never stop the flight
            self.log.write({"event": "fleet_error", "error": f"margin of the decision: {exc!r}"})
            return math.nan

    def _status_phase(self, s) -> str:
        """The phase the fleet sees: the sortie's, or what overrides it (refused, diverting, failsafe, holding,
        takeoff before the sortie's first decision), or the ended sortie's outcome (landed, aborted,
        return_failure); ``idle`` before the first sortie."""
        flags = getattr(self, "_status_flags", None) or {}
        if self.host.failsafe_active():
            return "failsafe"
        if s is None:
            return "idle"
        if flags.get("refused"):
            return "refused"
        if getattr(self, "_diverting", False):
            return "diverting"
        if s.done:
            return {Outcome.SUCCESS: "landed", Outcome.SAFE_ABORT: "aborted"}.get(s.outcome, s.outcome.value)
        if not flags.get("decisions"):
            return "takeoff"                     # launched, no decision yet (climbing, converging): no margin
        last = getattr(self, "_last_decision", None)
        if last is not None and last[1].edge is None and last[1].target == s.node and not self.ground.on_ground():
            return "holding"
        return s.phase

    def _publish_status(self, sortie=None, recheck=None) -> None:
        """The fleet status: position, E_rem, phase (:meth:`_status_phase`) and the margin of the current
        decision now: E_rem now minus the energy that decision certified it needs (its margin, :meth:`_margin_of`,
        taken at the E_rem it was decided on), so need = E_rem - margin is the decision's certified need; along a
        forward edge the driver's latest re-check ``recheck`` = (edge, margin, E_rem) re-evaluates it, and
        diverting it is the divert target's certified margin. The message carries finite numbers: "nothing
        certifies" is -E_max (:meth:`_margin_of`); a margin not known (no decision yet: phase idle or takeoff)
        repeats the last one published (0.0 at first), which the fleet view does not show."""
        v = self.view
        if self.fleet is None or v.home is None or not math.isfinite(v.t_s):
            return
        s = sortie or self._sortie
        last = getattr(self, "_last_decision", None)
        flags = getattr(self, "_status_flags", None) or {}
        if recheck is not None and last is not None and not last[1].returning and last[1].edge == recheck[0] \
                and math.isfinite(recheck[1]) and math.isfinite(recheck[2]):
            flags["recheck"] = (float(recheck[1]), float(recheck[2]))
        obs = self.observe(s) if s is not None else None
        margin, at_wh = (last[2], last[0].energy_rem_wh) if last is not None else (math.nan, math.nan)
        if flags.get("recheck") is not None:
            margin, at_wh = flags["recheck"]
        if getattr(self, "_diverting", False) and flags.get("divert_margin_wh") is not None:
            margin, at_wh = flags["divert_margin_wh"], math.nan
        if math.isfinite(margin) and obs is not None and math.isfinite(at_wh) and math.isfinite(obs.energy_rem_wh) \
                and margin > -self.params.uav.battery_capacity_wh:
            margin -= at_wh - obs.energy_rem_wh          # the energy spent since: the certified need stays
        if not math.isfinite(margin):
            margin = getattr(self, "_published_margin_wh", 0.0)
        self._published_margin_wh = margin
        self.fleet.publish_status(
            t_s=v.t_s, ne_m=self.host.ne_of(v.lat_deg, v.lon_deg), alt_rel_m=_finite(v.rel_alt_m, 0.0),
            energy_rem_wh=obs.energy_rem_wh if obs else 0.0, margin_wh=margin, phase=self._status_phase(s),
            next_node=(int(self.graph.dst[last[1].edge]) if last and last[1].edge is not None else None),
            delivery_id=self.fleet.delivery_id_for(s.customer) if s is not None else None)

    async def status_task(self) -> None:
        while True:
            await asyncio.sleep(0.5)
            try:
                self._publish_status()
            except Exception as exc:  # a fleet hiccup must never stop the flight
                self.log.write({"event": "fleet_error", "error": repr(exc)})

    def _report(self, s, state: str, reason: str = "") -> None:
        if self.fleet is None:
            return
        did = self.fleet.delivery_id_for(s.customer)
        if did is not None:
            self.fleet.report_delivery(did, state, t_s=_finite(self.view.t_s, 0.0), reason=reason)

    # ------------------------------------------------------------------ the sortie: the core's one driver
    def sortie_policy(self) -> SortiePolicy:
        """configs/agent.toml [flight] as the driver's policy (:meth:`agent.config.FlightParams.sortie_policy`, which
        the campaign calls too)."""
        return self.cfg.flight.sortie_policy()

    def _wind_fn(self, rd: Reading, node: int, prev_mean) -> EdgeWind:
        """The per-edge wind of a decision (the same pure function ``ewr replay`` calls)."""
        e = rd.estimate
        fmap = self._fleet_wind_map() if e.get("fleet_obs") is not None else None   # merged at Sense
        return decision_inputs(self.graph, self.params, e, e["uav_ne_m"], self.cfg.wind_map, self._prev_mean,
                               fmap=fmap)

    def _fleet_wind_map(self):
        """The fleet wind map this agent decides on: kept between decisions, updated incrementally."""
        if getattr(self, "_fleet_map", None) is None:
            from agent.adapters.toml_config import load_fleet_wind_params

            self._fleet_map = fleet_map(load_fleet_wind_params(), self.params.planner.confidence, self.cfg.wind_map)
        return self._fleet_map

    def _context_fn(self, t_s: float, wind: EdgeWind, windows, obs: UavObservation) -> StepContext:
        return step_context(self.graph, self.params, t_s, wind, windows, obs.energy_rem_wh)

    async def fly_sortie(self, customer: int, launch_node: int) -> dict:
        """One sortie, flown by :func:`agent.core.sortie.sortie_driver` (the campaign flies the same
        driver); this agent performs its effects as MAVLink commands. Raises on any failure (the caller's
        :meth:`failsafe` ends it)."""
        s = start_sortie(self.uav_id, customer, launch_node, self.params.uav.payload_kg)
        self._sortie = s
        self._goto_node = None
        self._failsafe_outcome = None
        self._status_flags = {"decisions": 0, "refused": False, "divert_margin_wh": None}   # for _publish_status
        self._refusal = None                     # the sortie's refusal, with its deciding check (status line)
        self.log.write({"event": "sortie_start", "uav": self.uav_id, "customer": customer, "node": launch_node,
                        "t_s": _finite(self.view.t_s, -1.0)})
        drv = sortie_driver(SortieSpec(self.uav_id, customer, launch_node, self.view.t_s), self.sortie_policy(),
                            self.planner, self.graph, self.params, self.windows, int(self.scenario.depot),
                            self._wind_fn, self._context_fn)
        try:
            res = await run_async(drv, self._perform)
        except Diverted as dv:
            s = self._sortie
            if not s.delivered:
                self._report(s, "aborted", str(dv))
            if self.view.armed:
                await self.ground.disarm_on_ground()
            return self._result(s, customer, diverted=dv.node, landed_node=dv.node)
        s = res.state
        d = res.last_decision
        self._sortie = s
        if s.outcome is Outcome.RETURN_FAILURE:
            self._report(s, "failed", "energy exhausted")
            if self._failsafe_outcome is not None:
                return self._result(s, customer, failsafe="energy exhausted", failsafe_outcome=self._failsafe_outcome)
            return self._result(s, customer)
        if not s.delivered:
            ref = res.refusal          # the check that refused, for the ledger (and the coordinator's hand-back)
            why = ("not certifiable at launch: " if res.decisions <= 1 and s.node == launch_node else
                   "refused on the way: " if ref is not None else "safe abort: ")
            chk = f" [{check_summary(ref.terms) or ref.check}]" if ref is not None else ""
            self._report(s, "aborted", why + (d.reason if d is not None else "") + chk)
        if self.view.armed:
            await self.ground.disarm_on_ground()
        return self._result(s, customer)

    def _in_air(self) -> bool:
        v = self.view
        return v.armed and not self.ground.touched_down()

    def _status(self, arrived: bool = False) -> FlightStatus:
        return FlightStatus(self.view.t_s, airborne=not self.ground.on_ground(), arrived=arrived)

    def _dist_to(self, node: int) -> float:
        if self.view.home is None or not math.isfinite(self.view.lat_deg):
            return math.inf
        return math.dist(self.host.ne_of(self.view.lat_deg, self.view.lon_deg), self.graph.ne_m[node])

    async def _perform(self, eff):
        """One effect of the sortie driver, as MAVLink commands and waits on telemetry."""
        fp = self.cfg.flight
        v = self.view
        if isinstance(eff, Sense):
            await self.tel.hold_while_lost()
            await self.host.wait_fresh()          # no decision on a stale position (agent.runtime.watchdog)
            self._decision_pos_wall = self.host.pos_wall()
            est, est_d = self._estimate(v.t_s)
            uav_ne = self.host.ne_of(v.lat_deg, v.lon_deg)
            fleet_obs = None
            if self.fleet is not None:
                wmap = self._fleet_wind_map()   # the coordinator's latest, merged into this agent's map
                merge_observations(wmap, self.fleet.wind_map(v.t_s, exclude_self=True).observations())
                wmap.observe(f"uav{self.uav_id}", v.t_s, uav_ne, est)
                fleet_obs = [dataclasses.asdict(o) for o in wmap.observations()]
            self._sensed = (est, uav_ne, time.perf_counter())
            en = self.energy_now()
            return Reading(v.t_s, en.e_rem_wh, en.err_wh,
                           dict(est_d, uav_ne_m=list(uav_ne), fleet_obs=fleet_obs),
                           battery_empty=bool(v.battery_pct <= 0.0), windows=self._truck_windows(v.t_s))
        if isinstance(eff, Event):
            self._on_event(eff)
            return None
        if isinstance(eff, Takeoff):
            if getattr(self, "_resume_airborne", False) and self.view.armed and not self.ground.on_ground():
                self._resume_airborne = False      # a delivery resumed after a pilot's hand-back: already flying
                self.log.write({"event": "takeoff_skipped", "why": "resumed airborne",
                                "rel_alt_m": _finite(self.view.rel_alt_m, -1.0)})
                return self._status()
            await self.host.launch(eff.alt_m)
            self._decision_pos_wall = math.nan  # the launch decision's latency includes the takeoff: not measured
            return self._status()
        if isinstance(eff, Hold):
            until = eff.until_t_s
            wait = self.tel.wait_flight if not self.ground.on_ground() else self.tel.wait_for
            await wait(lambda: self.view.t_s >= until, max(until - v.t_s, 0.0) + 600.0,
                       "hold" if eff.at_node is None else f"hold at node {eff.at_node}", poll_s=0.02)
            return self._status()
        if isinstance(eff, Goto):
            u = eff.node
            if self._goto_node != u:        # a new leg: command it, then show the route to the ground station
                await self.cmd.safe(lambda: self.cmd.goto(*self.graph.ne_m[u]))
                d = self._last_decision[1] if getattr(self, "_last_decision", None) else None
                await self.host.upload_route(list(d.path) if d is not None else [u])
                self._goto_node = u
                self._track = [(v.t_s, self._dist_to(u))]
            t_check = v.t_s + eff.timeout_s
            await self.tel.wait_for(lambda: self._dist_to(u) <= fp.acceptance_radius_m or self.view.battery_pct <= 0.0
                                or not self.tel.link_alive() or self.view.t_s >= t_check, 3600.0, f"arrival at node {u}")
            if self._dist_to(u) <= fp.acceptance_radius_m:   # arrival: within the radius, nothing else
                self._goto_node = None
                return self._status(arrived=True)
            if self.view.battery_pct > 0.0 and self.tel.link_alive():
                try:
                    self._watch_progress(self._sortie, eff.edge, u, self._track, self._dist_to(u))
                except FlightAnomaly as exc:
                    if getattr(self, "_diverting", False):
                        raise
                    await self.divert(exc, eff.edge, u)   # lands at a certified target (Diverted), else raises
            return self._status()
        if isinstance(eff, Release):
            return None                     # the parcel release itself is the payload's (gripper) job
        if isinstance(eff, Land):
            if eff.reason == "battery empty":   # never leave it in the air: land where it is
                self._failsafe_outcome = await self.host.failsafe("energy exhausted in flight", land=True,
                                                             label="energy exhausted")
                return self._status()
            if eff.node is not None and self.frame.origin is not None:
                await self.hold_over(int(eff.node))
            await self.cmd.safe(lambda: self.cmd.command(mav.MAV_CMD_NAV_LAND, (0, 0, 0, math.nan, 0, 0, 0), name="land"))
            await self.ground.wait_touchdown(fp.land_timeout_s, "landing")
            self._book_landing("land")
            return self._status()
        if isinstance(eff, ReturnToLaunch):
            if eff.reason.startswith("sortie timeout"):
                raise FlightAnomaly(f"sortie timeout: {fp.sortie_timeout_s:.0f} s of vehicle time")
            await self.host.set_return_point(int(self.scenario.depot), "no return path")   # the driver books the depot
            await self.cmd.safe(lambda: self.cmd.command(mav.MAV_CMD_NAV_RETURN_TO_LAUNCH, name="rtl (no return path)"))
            await self.ground.wait_touchdown(fp.rtl_timeout_s, "RTL landing")
            self._book_landing("rtl")
            return self._status()
        raise TypeError(f"unknown sortie effect {eff!r}")   # pragma: no cover - a driver/host mismatch

    async def hold_over(self, node: int) -> None:
        """Before NAV_LAND (both autopilots land where they are): reposition onto the node and wait until within
        ``land_hold_radius_m`` and slower than ``land_hold_speed_m_s`` (bounded by ``land_hold_timeout_s`` of
        vehicle time; past it the landing goes on where the vehicle is, logged)."""
        fp = self.cfg.flight
        v = self.view
        await self.cmd.safe(lambda: self.cmd.goto(*self.graph.ne_m[node]))
        t_end = v.t_s + fp.land_hold_timeout_s
        still = lambda: math.hypot(v.vn_m_s, v.ve_m_s) <= fp.land_hold_speed_m_s                 # noqa: E731
        await self.tel.wait_flight(lambda: (self._dist_to(node) <= fp.land_hold_radius_m and still()) or v.t_s >= t_end,
                               fp.land_timeout_s, f"hold over node {node}")
        self.log.write({"event": "land_hold", "node": int(node), "dist_m": round(self._dist_to(node), 2),
                        "speed_m_s": round(math.hypot(v.vn_m_s, v.ve_m_s), 2), "t_s": _finite(v.t_s, -1.0),
                        "held": self._dist_to(node) <= fp.land_hold_radius_m and still()})

    def _truck_windows(self, t_s: float):
        """The coordinator's latest truck windows for a decision at ``t_s`` (None: the plan's, no fleet or
        no truck plan yet): :meth:`agent.fleet.client.FleetClient.return_windows`, a revised schedule and,
        with a live truck state, a stop landable only while the truck dwells there."""
        rw = getattr(self.fleet, "return_windows", None) if self.fleet is not None else None
        if rw is None:
            return None
        return rw(self.graph.targets, t_s, not_there_hold_s=self.cfg.flight.decision_period_s)

    # ------------------------------------------------------------------ the speed the airframe holds
    SPEED_PARAMS = {"ardupilot": ("WPNAV_SPEED", 0.01), "px4": ("MPC_XY_CRUISE", 1.0)}   # name, to m/s

    async def cruise_speed_setup(self) -> None:
        """The V_A the certificate uses for this vehicle: min(the model's V_A, the autopilot's limit), the speed
        DO_CHANGE_SPEED makes it fly (:func:`agent.core.airspeed.planning_airspeed_m_s`). The cruise parameter
        (ArduPilot WPNAV_SPEED cm/s, PX4 MPC_XY_CRUISE m/s: what it flies uncommanded) is read and kept as the
        fallback of a refused DO_CHANGE_SPEED (:meth:`set_cruise_speed`). ``self.params`` becomes a replaced
        copy (the planner and the sortie driver take it as data); every decision record carries it
        (``airspeed_m_s``) so ``ewr replay`` plans with the same speed."""
        v_model = self.model_airspeed_m_s = float(getattr(self, "model_airspeed_m_s", self.params.uav.airspeed_m_s))
        name, scale = self.SPEED_PARAMS.get(self.tel.autopilot_name(), (None, None))
        reported = None
        if name is not None:
            got = (await self.host.read_params([name], self.cfg.link.stream_timeout_s)).get(name)
            if got is not None and math.isfinite(got) and got > 0:
                reported = float(got) * scale
        lim = await self.host.speed_limit()   # the autopilot's limit: tilt (calibrated drag), PX4 vel max
        v_plan = planning_airspeed_m_s(v_model, lim["v_m_s"], reported, speed_commanded=True)
        self._speed_fallback = (name, planning_airspeed_m_s(v_model, lim["v_m_s"], reported, speed_commanded=False))
        if v_plan != self.params.uav.airspeed_m_s:
            self.params = dataclasses.replace(self.params, uav=dataclasses.replace(self.params.uav, airspeed_m_s=v_plan))
        self.log.write({"event": "cruise_speed", "param": name, "reported_m_s": reported, "model_v_a_m_s": v_model,
                        "planning_v_a_m_s": v_plan, "fallback_v_a_m_s": self._speed_fallback[1],
                        "limit": {k: x for k, x in lim.items() if k != "v_m_s"}})

    async def set_cruise_speed(self) -> None:
        """DO_CHANGE_SPEED (airspeed, the model's V_A) once airborne in GUIDED, where the autopilot keeps it for
        the legs to come. Refused or unanswered, the autopilot flies its cruise parameter: the certificate is
        re-planned at it (``speed_fallback``) before the next decision (the driver's decisions read
        ``self.params``)."""
        v = float(getattr(self, "model_airspeed_m_s", self.params.uav.airspeed_m_s))
        try:
            await self.cmd.safe(lambda: self.cmd.command(mav.MAV_CMD_DO_CHANGE_SPEED, (0, v, -1, 0, 0, 0, 0),
                                                 name="change_speed"), no_ack_rounds=0)
            self.log.write({"event": "speed_set", "airspeed_m_s": v, "t_s": _finite(self.view.t_s, -1.0)})
        except CommandError as exc:
            self.log.write({"event": "speed_refused", "airspeed_m_s": v, "why": str(exc), "result": exc.result})
            name, v_fb = getattr(self, "_speed_fallback", (None, None))
            was = float(self.params.uav.airspeed_m_s)
            if v_fb is not None and v_fb < was:
                self.params = dataclasses.replace(self.params, uav=dataclasses.replace(self.params.uav,
                                                                                       airspeed_m_s=v_fb))
            self.log.write({"event": "speed_fallback", "param": name, "was_v_a_m_s": was,
                            "planning_v_a_m_s": float(self.params.uav.airspeed_m_s),
                            "t_s": _finite(self.view.t_s, -1.0)})

    def reposition_speed_m_s(self) -> float:
        """DO_REPOSITION param1 (ground speed, m/s; -1 = the autopilot's current speed). PX4: the speed asked
        for, on every leg: entering Hold (the end of the takeoff, any mode change) resets a DO_CHANGE_SPEED to
        MPC_XY_CRUISE (Loiter::on_activation; flown on SITL: 4.75 m/s after DO_CHANGE_SPEED 12). ArduPilot
        keeps DO_CHANGE_SPEED across its GUIDED legs: -1."""
        if self.tel.autopilot_name() != "px4":
            return -1.0
        return float(getattr(self, "model_airspeed_m_s", self.params.uav.airspeed_m_s))

    def headway_m_s(self) -> float:
        """Measured headway: the ground speed toward the leg's waypoint averaged over the leg so far (m/s;
        NaN before two samples)."""
        tr = getattr(self, "_track", None)
        u = getattr(self, "_goto_node", None)
        if not tr or u is None:
            return math.nan
        t0, d0 = tr[0]
        t, d = self.view.t_s, self._dist_to(u)
        return (d0 - d) / (t - t0) if t > t0 and math.isfinite(d0) and math.isfinite(d) else math.nan

    # ------------------------------------------------------------------ divert on lost headway / energy burn
    def divert_plan(self, edge: int, u: int) -> dict:
        """The divert after a loss of headway or an energy burn on ``edge`` (toward ``u``): the return
        certificate re-run with the airspeed the airframe actually made good. From the measured headway V_G
        along the edge and the estimated wind (W_par, W_perp), the effective airspeed solves the ground-speed
        relation V_G = sqrt(V^2 - W_perp^2) + W_par (the model's, paper eq. of V_G), capped at the planning
        V_A. With it, for each end x of the edge (back to its source, on to ``u``) the part of the edge still
        to fly to x (its robust E + dE_W, pro rata) is taken off E_rem and EWR's return from x is certified:
        E_rem - E_back - E_ret(x) - E_res - dE_soc >= 0 (E_ret to the depot or a truck stop whose window is
        open then); an end farther than 1.5 edge lengths from the vehicle does not certify (off the leg, e.g. after
        a pilot's flight, the edge's price bounds nothing). Returns the chosen plan (``plan``: None when no end
        certifies) and every candidate."""
        from agent.core.step import UavObservation

        g, v = self.graph, self.view
        t = v.t_s
        s = self._sortie
        a = int(g.src[edge])
        here = np.asarray(self.host.ne_of(v.lat_deg, v.lon_deg), dtype=float)
        est, est_d = self._estimate(t)
        unit = np.asarray(g.unit_ne[edge], dtype=float)
        w = np.array([est.north_m_s, est.east_m_s], dtype=float)
        w_par = float(w @ unit)
        w_perp = float(abs(w[0] * unit[1] - w[1] * unit[0]))
        v_plan = float(self.params.uav.airspeed_m_s)
        headway = self.headway_m_s()
        v_eff = effective_airspeed_m_s(headway, w_par, w_perp, v_plan)
        prm = dataclasses.replace(self.params, uav=dataclasses.replace(self.params.uav, airspeed_m_s=v_eff))
        en = self.energy_now()
        fmap, fleet_obs = None, None
        if self.fleet is not None:   # certified on the wind map the decisions use: the fleet map, updated
            fmap = self._fleet_wind_map()
            fmap.observe(f"uav{self.uav_id}", t, here, est)
            fleet_obs = [dataclasses.asdict(o) for o in fmap.observations()]
        est_d = dict(est_d, uav_ne_m=list(map(float, here)), fleet_obs=fleet_obs)
        wind = decision_inputs(g, prm, est_d, est_d["uav_ne_m"], self.cfg.wind_map, self._prev_mean, fmap=fmap)
        windows = self._truck_windows(t)
        windows = windows if windows is not None else self.windows
        ctx = step_context(g, prm, t, wind, windows, en.e_rem_wh)
        phase = "return_unloaded" if s.delivered else "return_loaded"
        pay = ctx.return_payload_kg(s.payload_kg)
        st = ctx.state(pay)
        length = float(g.length_m[edge])
        cands = []
        for x, fly_edge in ((a, self._edge_or_none(u, a)), (int(u), int(edge))):
            # the flight to x is priced as the part of the edge still to fly; farther than 1.5 edge lengths (a
            # pilot flew the vehicle off the leg) the edge's robust energy bounds nothing: not certified
            frac = float(np.linalg.norm(here - g.ne_m[x])) / length if length > 0 else 0.0
            ok_edge = fly_edge is not None and bool(st.robust_ok[fly_edge]) and math.isfinite(st.robust_energy_wh[fly_edge]) \
                and frac <= 1.5
            back_wh = frac * float(st.robust_energy_wh[fly_edge]) if ok_edge else math.inf
            back_s = frac * float(st.duration_max_s[fly_edge]) if ok_edge else math.inf
            obs = UavObservation(self.uav_id, t, x, None, phase, pay, en.e_rem_wh - back_wh if ok_edge else en.e_rem_wh,
                                 en.err_wh)
            e_ret, path = ctx.robust_return(obs, x, t + back_s) if ok_edge else (math.inf, [x])
            budget = obs.energy_rem_wh - ctx.floor_wh - obs.soc_error_wh if ok_edge else None
            at_target = len(path) == 1 and ctx.target_available(x)
            certified = ok_edge and math.isfinite(e_ret) and (len(path) > 1 or at_target) and e_ret <= budget
            cands.append({"node": x, "via_edge": fly_edge, "edge_eps_m_s": float(wind.eps_m_s[fly_edge]) if fly_edge
                          is not None else None, "edge_robust_ok": bool(st.robust_ok[fly_edge]) if fly_edge is not None
                          else False, "back_wh": back_wh if ok_edge else None, "e_ret_wh": e_ret if math.isfinite(e_ret)
                          else None, "budget_wh": budget, "path": [int(n) for n in path], "certified": certified,
                          "margin_wh": budget - e_ret if certified else None, "obs": obs})
        ok = [c for c in cands if c["certified"]]
        best = max(ok, key=lambda c: c["margin_wh"]) if ok else None
        return {"t_s": t, "edge": int(edge), "headway_m_s": _finite(headway, None), "w_par_m_s": w_par,
                "w_perp_m_s": w_perp, "planning_v_a_m_s": v_plan, "effective_v_a_m_s": v_eff, "params": prm,
                "ctx": ctx, "estimate": est_d, "wind": wind, "windows": windows, "candidates": cands, "plan": best}

    def _edge_or_none(self, a: int, b: int):
        from agent.core.errors import EwrError

        try:
            return self.graph.edge_id(int(a), int(b))
        except (EwrError, ValueError, IndexError):
            return None

    async def divert(self, exc: FlightAnomaly, edge: int, u: int) -> None:
        """Lost headway or an energy burn: divert to the nearest certified return target given the measured
        headway (:meth:`divert_plan`), fly there with the progress watch and land, then raise
        :class:`Diverted`; when nothing certifies, re-raise ``exc`` (the failsafe: RTL, or LAND returning)."""
        dp = self.divert_plan(edge, u)
        best = dp["plan"]
        self.log.write({"event": "divert", "why": str(exc), "t_s": dp["t_s"], "edge": dp["edge"],
                        "estimate": {k: dp["estimate"][k] for k in ("north_m_s", "east_m_s", "eps_m_s", "converged")},
                        "headway_m_s": dp["headway_m_s"], "w_par_m_s": dp["w_par_m_s"], "w_perp_m_s": dp["w_perp_m_s"],
                        "planning_v_a_m_s": dp["planning_v_a_m_s"], "effective_v_a_m_s": dp["effective_v_a_m_s"],
                        "candidates": [{k: c[k] for k in ("node", "via_edge", "edge_eps_m_s", "edge_robust_ok", "back_wh", "e_ret_wh", "budget_wh", "path",
                                                           "certified", "margin_wh")} for c in dp["candidates"]],
                        "decision": None if best is None else {"via": best["node"], "target": best["path"][-1],
                                                               "path": best["path"]},
                        "action": "divert" if best is not None else ("land" if exc.land else "rtl")})
        if best is None:
            raise exc
        obs = best["obs"]
        # the planner's decision from the divert node, with the effective speed: logged as a decision record
        # (``ewr replay`` re-runs it with the record's airspeed_m_s)
        d = self.planner.decide(dp["ctx"], obs)
        self.counters["decisions"] += 1
        self.counters["diverts"] = self.counters.get("diverts", 0) + 1
        rec = {"event": "decision", "uav": self.uav_id, "t_s": obs.t_s, "obs": dataclasses.asdict(obs),
               "estimate": {k: dp["estimate"][k] for k in ESTIMATE_KEYS},
               "uav_ne_m": dp["estimate"]["uav_ne_m"], "fleet_obs": dp["estimate"].get("fleet_obs"),
               "margin_wh": best["margin_wh"],
               "prev_mean": list(dp["wind"].prev_mean_ne_m_s[0]) if dp["wind"].prev_mean_ne_m_s.size else None,
               "decision": {"edge": d.edge, "returning": d.returning, "target": d.target, "path": list(d.path),
                            "reason": d.reason}, "plan_ms": 0.0, "airspeed_m_s": dp["effective_v_a_m_s"], "divert": True}
        if self.fleet is not None and getattr(self, "_truck_windows", None) is not None:
            if self._truck_windows(dp["t_s"]) is not None:
                rec["windows"] = windows_record(dp["windows"], getattr(self.fleet, "plan_revision", -1))
        self.log.write(rec)
        route = [int(obs.node)] + [int(n) for n in d.path[1:]]
        target = int(d.target) if d.target is not None else int(route[-1])
        if getattr(self, "_status_flags", None) is not None:   # the fleet status shows the divert's certified margin
            self._status_flags["divert_margin_wh"] = best["margin_wh"]
        self._diverting = True
        self._divert_why = str(exc)              # the watch that decided it (status line)
        try:
            fp = self.cfg.flight
            for k, node in enumerate(route):
                e = edge if k == 0 else self._edge_or_none(route[k - 1], node)
                self._edge_watch = None          # the burn watch: the divert legs are priced at V_eff
                self._goto_node = None
                await self._perform(Goto(node=node, edge=e if e is not None else edge,
                                         timeout_s=fp.headway_window_s))
                t_end = self.view.t_s + fp.sortie_timeout_s
                while self._dist_to(node) > fp.acceptance_radius_m:   # bounded: headway watch, battery, time
                    if self.view.battery_pct <= 0.0:
                        raise FlightAnomaly(f"battery empty diverting to node {target}", land=True)
                    if self.view.t_s > t_end:
                        raise FlightAnomaly(f"divert to node {target} not done in {fp.sortie_timeout_s:.0f} s",
                                            land=True)
                    await self.tel.hold_while_lost()
                    await self._perform(Goto(node=node, edge=e if e is not None else edge,
                                             timeout_s=fp.decision_period_s))
            await self.hold_over(target)
            await self.cmd.safe(lambda: self.cmd.command(mav.MAV_CMD_NAV_LAND, (0, 0, 0, math.nan, 0, 0, 0),
                                                 name="land (divert)"))
            await self.ground.wait_touchdown(fp.land_timeout_s, "divert landing")
            self._book_landing("divert")
        finally:
            self._diverting = False
        outcome = Outcome.SUCCESS if self._sortie.delivered else Outcome.SAFE_ABORT
        self._sortie = dataclasses.replace(self._sortie, node=target, outcome=outcome)
        raise Diverted(target, f"diverted to node {target} ({exc})")

    def _on_event(self, eff: Event) -> None:
        """The driver's records: the flight log (``ewr replay`` re-runs its decisions) and the fleet link."""
        dd = eff.data
        if "state" in dd:
            self._sortie = dd["state"]
        if eff.kind == "decision":
            v = self.view
            obs, d, ctx, wind, rd = dd["obs"], dd["decision"], dd["ctx"], dd["wind"], dd["reading"]
            est, uav_ne, t_sense = self._sensed
            plan_ms = (time.perf_counter() - t_sense) * 1e3      # per-edge wind, context and decide
            self._prev_mean = wind.mean_ne_m_s.copy()    # W_hat_t- of the next decision (paper eq. U, beta_g)
            if d.edge is not None:   # the certified energy of the edge about to be flown: the burn watch's budget
                st = ctx.state(obs.payload_kg)
                self._edge_watch = (int(d.edge), obs.energy_rem_wh, float(st.energy_wh[d.edge] + st.de_w_wh[d.edge]))
            self.counters["decisions"] += 1
            self._last_decision = (obs, d, self._note_decision(obs, d, ctx))
            self._refusal = dd.get("refusal") or getattr(self, "_refusal", None)
            sortie = dd["state"]
            if self.fleet is not None:
                self.fleet.publish_estimate(est, uav_ne)
                self.fleet.publish_plan(t_s=v.t_s, path=list(d.path),
                                        delivery_id=self.fleet.delivery_id_for(sortie.customer),
                                        target=d.target, returning=d.returning, reason=d.reason)
                self._publish_status(sortie)
            est_d = {k: rd.estimate[k] for k in ESTIMATE_KEYS}
            self.log.write({"event": "decision", "uav": self.uav_id, "t_s": obs.t_s, "obs": dataclasses.asdict(obs),
                            "estimate": est_d, "uav_ne_m": list(uav_ne), "fleet_obs": rd.estimate.get("fleet_obs"),
                            "margin_wh": self._last_decision[2] if not d.returning and math.isfinite(
                                self._last_decision[2]) else None,
                            "prev_mean": list(wind.prev_mean_ne_m_s[0]) if wind.prev_mean_ne_m_s.size else None,
                            "decision": {"edge": d.edge, "returning": d.returning, "target": d.target,
                                         "path": list(d.path), "reason": d.reason}, "plan_ms": plan_ms,
                            "airspeed_m_s": self.params.uav.airspeed_m_s,
                            "terms": decision_terms(ctx, obs, d, est_d),   # which check decided, term by term
                            **self._truck_record(obs, d, ctx, rd)})
        elif eff.kind == "recheck":
            m = dd["margin_wh"]
            self.counters["rechecks"] = self.counters.get("rechecks", 0) + 1
            self.log.write({"event": "recheck", "uav": self.uav_id, "t_s": dd["t_s"], "edge": dd["edge"],
                            "margin_wh": m if math.isfinite(m) else None, "energy_rem_wh": dd["energy_rem_wh"],
                            "headway_m_s": _finite(self.headway_m_s(), None)})
            if self.fleet is not None:
                self._publish_status(dd["state"], recheck=(dd["edge"], m, dd["energy_rem_wh"]))
        elif eff.kind == "delivered":
            self._report(dd["state"], "delivered")
            if self.fleet is not None:      # the status says so as soon as the ledger does
                self._publish_status(dd["state"])
            self.log.write({"event": "delivered", "uav": self.uav_id, "customer": dd["customer"], "t_s": self.view.t_s})

    def _truck_record(self, obs, d, ctx, rd) -> dict:
        """The decision record's truck part: the windows it used (``ewr replay`` feeds them back) and, holding
        at a truck stop, the wait until it opens and the hover budget (hover to E_res + the reading's error)."""
        out = {}
        if rd.windows is not None:
            out["windows"] = windows_record(rd.windows, getattr(self.fleet, "plan_revision", -1))
        v = obs.node
        if d.edge is None and d.target == v and v != int(self.scenario.depot):
            k = np.flatnonzero(self.graph.targets == v)
            opens = float(np.min(ctx.windows.open_from_s[k])) if k.size else math.inf
            hover_w = float(ctx.hover_bound_w(obs.payload_kg, [v])[0])
            budget_wh = obs.energy_rem_wh - ctx.floor_wh - obs.soc_error_wh
            out["hold"] = {"node": int(v), "wait_s": max(opens - obs.t_s, 0.0) if math.isfinite(opens) else None,
                           "hover_w": hover_w, "budget_wh": budget_wh,
                           "hover_budget_s": max(budget_wh, 0.0) / hover_w * 3600.0 if hover_w > 0 else None}
        return out

    def measure_airspeed(self, edge: int, track: list) -> None:
        """The speed as flown: the headway over the leg's last ``SPEED_WINDOW_S`` (from ``SPEED_SETTLE_S`` after
        the leg began, so the acceleration is left out) and the estimated wind give the airspeed the airframe
        made good (:func:`agent.core.airspeed.airspeed_as_flown_m_s`, the inverse of V_G = sqrt(V^2 - W_perp^2) +
        W_par). More than its tolerance (2 %) below the planning V_A, the certificate's V_A becomes it (only ever
        lowered; every later decision record carries it): PX4 accepts DO_CHANGE_SPEED 12 and flies 9.3-9.5."""
        if len(track) < 2 or getattr(self, "_diverting", False):
            return
        t, d = track[-1]
        t_leg = track[0][0]
        old = [(ti, di) for ti, di in track if ti >= t_leg + SPEED_SETTLE_S and t - ti >= SPEED_WINDOW_S]
        if not old or not (math.isfinite(d) and math.isfinite(old[-1][1])):
            return
        t0, d0 = old[-1]
        headway = (d0 - d) / (t - t0)
        est = self.estimator.estimate(self.view.t_s)
        if not est.converged:
            return
        unit = np.asarray(self.graph.unit_ne[edge], dtype=float)
        w = np.array([est.north_m_s, est.east_m_s], dtype=float)
        w_par, w_perp = float(w @ unit), float(abs(w[0] * unit[1] - w[1] * unit[0]))
        v_plan = float(self.params.uav.airspeed_m_s)
        v_eff = airspeed_as_flown_m_s(v_plan, headway, w_par, w_perp)
        if v_eff is not None:
            self.params = dataclasses.replace(self.params, uav=dataclasses.replace(self.params.uav, airspeed_m_s=v_eff))
            self.log.write({"event": "airspeed_as_flown", "t_s": self.view.t_s, "edge": int(edge),
                            "headway_m_s": headway, "w_par_m_s": w_par, "w_perp_m_s": w_perp,
                            "was_v_a_m_s": v_plan, "planning_v_a_m_s": v_eff})

    def _watch_progress(self, s, edge: int, u: int, track: list, dist_now_m: float) -> None:
        fp = self.cfg.flight
        t = self.view.t_s
        track.append((t, dist_now_m))
        self.measure_airspeed(edge, track)
        old = [d for (ti, d) in track if t - ti >= fp.headway_window_s]
        if old and old[-1] - dist_now_m < fp.headway_min_m:
            returning = s.phase not in ("outbound_loaded", "delivery")
            self.log.write({"event": "no_headway", "t_s": t, "node": u, "progress_m": old[-1] - dist_now_m,
                            "window_s": fp.headway_window_s, "returning": returning})
            raise FlightAnomaly(f"no headway toward node {u}: {old[-1] - dist_now_m:.1f} m in "
                                f"{fp.headway_window_s:.0f} s", land=returning)
        w = self._edge_watch
        en = self.energy_now()
        if w is not None and w[0] == edge and en.source != "none":
            used = w[1] - en.e_rem_wh
            allowed = fp.burn_factor * w[2] + fp.burn_slack_wh
            if used > allowed:
                self.log.write({"event": "energy_burn", "t_s": t, "edge": int(edge), "used_wh": used,
                                "certified_wh": w[2], "allowed_wh": allowed})
                raise FlightAnomaly(f"energy burn on edge {edge}: {used:.1f} Wh used, certified {w[2]:.1f} Wh")

    def _book_landing(self, how: str) -> None:
        v = self.view
        node, d = self.frame.nearest_node(v.lat_deg, v.lon_deg)
        self._landed_at = (node, d)
        ev = self.host.evidence
        t_down = ev.since_t_s.get("settled") if ev is not None else None   # when the evidence first said down
        self.log.write({"event": "landed", "how": how, "node": node, "dist_m": round(d, 2) if math.isfinite(d) else None,
                        "lat": _finite(v.lat_deg, 0.0), "lon": _finite(v.lon_deg, 0.0), "t_s": _finite(v.t_s, -1.0),
                        "touchdown_t_s": _finite(t_down, None) if t_down is not None else None})

    def _result(self, s, customer: int, **extra) -> dict:
        v = self.view
        node, d = self.frame.nearest_node(v.lat_deg, v.lon_deg) if not self._in_air() else (None, math.inf)
        r = {"customer": customer, "outcome": s.outcome.value, "delivered": s.delivered, "landed_node": s.node,
             "battery_pct": _finite(self.view.battery_pct, -1.0), "t_s": _finite(self.view.t_s, -1.0),
             # where the vehicle really is: the nearest mission node and its distance (None while flying)
             "at_node": node, "at_node_dist_m": round(d, 2) if math.isfinite(d) else None}
        if s.outcome is Outcome.IN_PROGRESS:    # ended by the failsafe
            r["outcome"] = Outcome.SAFE_ABORT.value
        r.update(extra)
        self.log.write({"event": "sortie", **r})
        try:                        # the fleet sees the sortie's end (the status task may stop right after)
            self._publish_status(s)
        except Exception as exc:  # noqa: BLE001 - a fleet hiccup must never stop the flight
            self.log.write({"event": "fleet_error", "error": repr(exc)})
        return r


    def rtl_node(self) -> int:
        """The node an RTL should land on: the current sortie's return target while it can be landed on now
        (the depot, or a truck stop whose window is open), else the depot (always open)."""
        depot = int(self.scenario.depot)
        s = getattr(self, "_sortie", None)
        tgt = s.target if s is not None and not s.done else None
        if tgt is None or int(tgt) == depot or not math.isfinite(self.view.t_s):
            return depot
        win = self._truck_windows(self.view.t_s) if self.fleet is not None else None
        win = win if win is not None else self.windows
        k = np.flatnonzero(self.graph.targets == int(tgt))
        t = self.view.t_s
        open_now = bool(k.size) and bool(np.any((win.open_from_s[k] <= t) & (win.open_until_s[k] >= t)))
        return int(tgt) if open_now else depot


SPEED_SETTLE_S = 10.0     # vehicle s after a leg begins before its speed is measured (the acceleration)
SPEED_WINDOW_S = 20.0     # vehicle s of headway the speed as flown is measured over


def windows_record(win, revision: int) -> dict:
    """Truck windows as a JSON record (infinities as the strings "inf" / "-inf"; the log allows no NaN/inf)."""
    enc = lambda a: [float(x) if math.isfinite(x) else ("inf" if x > 0 else "-inf") for x in a.tolist()]
    return {"revision": int(revision), "open_from_s": enc(win.open_from_s), "open_until_s": enc(win.open_until_s)}


def windows_from_record(rec: dict):
    """The :class:`~agent.core.step.ReturnWindows` of a :func:`windows_record`."""
    from agent.core.step import ReturnWindows

    dec = lambda a: np.array([float(x) for x in a], dtype=float)
    return ReturnWindows(dec(rec["open_from_s"]), dec(rec["open_until_s"]))
