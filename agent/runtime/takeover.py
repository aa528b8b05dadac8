"""A vehicle found in the air at start (the agent restarted mid-flight): take it over and bring it home
(:class:`Takeover`, a capability the agent composes).

The agent never tries to launch an airborne vehicle and never refuses it. Found armed and airborne (the ground
evidence says "air"), it holds where the vehicle is (unless the autopilot's own RTL / LAND is already bringing
it down: then that failsafe is followed), waits (bounded) for the wind estimate, and certifies a return from
where it is (:meth:`Takeover.plan`): for the nearest nodes and every return target x, the straight
leg here -> x priced robustly (E + dE_W over the leg's uncertainty disk, eq. 11, at the worst payload: the
agent does not know whether the parcel is still aboard), then EWR's certified return from x,
E_rem - E_leg - E_ret(x) - E_res - dE_soc >= 0. The best margin is flown (each leg bounded, with a headway
watch) and landed on; with nothing certified, the one failsafe: RTL to the depot (DO_SET_HOME first), or LAND
where it is when the battery is empty.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mav

from agent.core.mission import Outcome, start_sortie
from agent.runtime.common import FlightAnomaly, _finite
from agent.runtime.ports import Commands, FlightLogPort, Ground, Modes, ReturnFlight, Telemetry

TAKEOVER_CANDIDATES = 8      # the nearest nodes tried as the first waypoint of the return (plus every target)


class Takeover:
    """The take-over capability. Ports: ``tel`` (the view, bounded waits), ``cmd`` (hold, reposition, LAND),
    ``log``, ``modes`` (which modes are the autopilot's own RTL / LAND), ``ground`` (touchdown on evidence and
    the disarm: the :class:`~agent.runtime.failsafe.Failsafe`), ``flight`` (the mission's graph, estimate,
    energy and return windows, the hold over a node, the landing and the result booked: the sortie flow);
    ``cfg`` is the agent's configuration (data)."""

    def __init__(self, cfg, tel: Telemetry, cmd: Commands, log: FlightLogPort, modes: Modes, ground: Ground,
                 flight: ReturnFlight):
        self.cfg, self.tel, self.cmd, self.log, self.modes = cfg, tel, cmd, log, modes
        self.ground, self.flight = ground, flight

    async def airborne_at_start(self) -> bool:
        """After the connection: is the vehicle armed and in the air (the fresh sources say "air")?"""
        if not self.tel.view.armed:
            return False
        return not await self.ground.settle_on_ground() and self.ground.ground_evidence() == "air"

    def plan(self) -> dict:
        """The certified return from where the vehicle is (see the module's docstring). Returns the chosen plan
        (``plan``: None when nothing certifies) and every candidate."""
        from agent.core.energy import edge_energy, power_terms
        from agent.core.pipeline import decision_inputs, estimate_record, step_context
        from agent.core.step import UavObservation
        from agent.core.wind import reachable_robust

        fl = self.flight
        g, v, prm = fl.graph, self.tel.view, fl.params
        t = v.t_s
        here = np.asarray(fl.ne_of(v.lat_deg, v.lon_deg), dtype=float)
        est = fl.estimator.estimate(t)
        est_d = estimate_record(est, t)
        est_d = dict(est_d, uav_ne_m=list(map(float, here)), fleet_obs=None)
        en = fl.energy_now()
        out = {"t_s": t, "here_ne_m": [float(x) for x in here], "e_rem_wh": en.e_rem_wh,
               "converged": bool(est.converged), "candidates": [], "plan": None}
        if not est.converged or not math.isfinite(en.e_rem_wh):
            return out
        wind = decision_inputs(g, prm, est_d, est_d["uav_ne_m"], self.cfg.wind_map, fl.prev_mean())
        windows = fl.return_windows(t)
        ctx = step_context(g, prm, t, wind, windows, en.e_rem_wh)
        pay = float(prm.uav.payload_kg)                   # the parcel may still be aboard: the worse case
        terms = power_terms(prm, pay)
        w = np.array([est.north_m_s, est.east_m_s], dtype=float)
        dist = np.linalg.norm(g.ne_m - here[None, :], axis=1)
        nodes = set(int(k) for k in np.argsort(dist)[:TAKEOVER_CANDIDATES]) | set(int(k) for k in g.targets)
        for x in sorted(nodes, key=lambda k: dist[k]):
            length = float(dist[x])
            touching = np.flatnonzero((g.src == x) | (g.dst == x))
            eps = float(np.max(wind.eps_m_s[touching])) if touching.size else float(est.eps_m_s)
            if length < 1.0:
                leg_wh, leg_s, ok_leg = 0.0, 0.0, True
            else:
                unit = ((g.ne_m[x] - here) / length)[None, :]
                ee = edge_energy(np.array([length]), unit, w[None, :], np.array([eps]), terms,
                                 prm.uav.airspeed_m_s, prm.planner.min_ground_speed_m_s)
                ok_leg = bool(reachable_robust(ee.w_par_m_s, ee.w_perp_m_s, np.array([eps]), prm.uav.airspeed_m_s,
                                               prm.uav.rho_perp)[0]) and bool(np.isfinite(ee.de_w_wh[0]))
                leg_wh = float(ee.energy_wh[0] + ee.de_w_wh[0]) if ok_leg else math.inf
                vmin = float(ee.ground_speed_min_m_s[0])
                leg_s = length / vmin if ok_leg and vmin > 0 else math.inf
                ok_leg = ok_leg and math.isfinite(leg_wh) and math.isfinite(leg_s)
            obs = UavObservation(fl.uav_id, t, x, None, "return_loaded", pay,
                                 en.e_rem_wh - (leg_wh if ok_leg else 0.0), en.err_wh)
            e_ret, path = ctx.robust_return(obs, x, t + leg_s) if ok_leg else (math.inf, [x])
            budget = obs.energy_rem_wh - ctx.floor_wh - obs.soc_error_wh
            at_target = len(path) == 1 and ctx.target_available(x)
            certified = ok_leg and math.isfinite(e_ret) and (len(path) > 1 or at_target) and e_ret <= budget
            out["candidates"].append({"node": x, "dist_m": round(length, 1), "eps_m_s": eps,
                                      "leg_wh": leg_wh if ok_leg else None, "e_ret_wh": _finite(e_ret, None),
                                      "budget_wh": budget, "path": [int(n) for n in path], "certified": certified,
                                      "margin_wh": budget - e_ret if certified else None})
        ok = [c for c in out["candidates"] if c["certified"]]
        out["plan"] = max(ok, key=lambda c: c["margin_wh"]) if ok else None
        return out

    async def fly_home(self) -> dict:
        """The vehicle is in the air at start: bring it home (see the module's docstring). Returns the result
        (``taken_over``); raises what the flight raises (the caller's failsafe ends it)."""
        v, fp, fl = self.tel.view, self.cfg.flight, self.flight
        rtl, land = self.modes.modes_for("rtl"), self.modes.modes_for("land")
        self.log.write({"event": "airborne_at_start", "mode": v.custom_mode, "rel_alt_m": _finite(v.rel_alt_m, -1.0),
                        "battery_pct": _finite(v.battery_pct, -1.0), "t_s": _finite(v.t_s, -1.0),
                        "evidence": self.ground.evidence_record()})
        s = start_sortie(fl.uav_id, -1, int(fl.depot_node()), fl.params.uav.payload_kg)
        s = fl.set_sortie(dataclasses.replace(s, phase="return_loaded"))
        if v.custom_mode in land and v.custom_mode not in self.modes.modes_for("guided"):
            raise FlightAnomaly("airborne at start, the autopilot landing", land=True)
        if v.custom_mode in rtl and v.custom_mode not in self.modes.modes_for("guided"):
            raise FlightAnomaly("airborne at start, the autopilot returning")
        if v.battery_pct <= 0.0:
            raise FlightAnomaly("airborne at start with an empty battery", land=True)
        here = fl.ne_of(v.lat_deg, v.lon_deg)
        await self.cmd.safe(lambda: self.cmd.goto(*here))   # hold where it is (GUIDED) while the estimate converges
        t_end = v.t_s + fp.converge_timeout_s
        await self.tel.wait_flight(lambda: fl.estimator.estimate(v.t_s).converged or v.t_s >= t_end,
                                   fp.converge_timeout_s + 600.0, "the wind estimate (taken over in the air)")
        tp = self.plan()
        best = tp["plan"]
        self.log.write({"event": "takeover_plan", **{k: tp[k] for k in ("t_s", "here_ne_m", "e_rem_wh", "converged")},
                        "candidates": tp["candidates"], "decision": None if best is None else
                        {"via": best["node"], "target": best["path"][-1], "path": best["path"],
                         "margin_wh": best["margin_wh"]}})
        if best is None:
            raise FlightAnomaly("airborne at start: no certified return from where it is")
        route = [int(best["node"])] + [int(n) for n in best["path"][1:]]
        target = route[-1]
        s = fl.set_sortie(dataclasses.replace(s, target=target))
        for node in route:
            await self._fly_to_node(node)
        await fl.hold_over(target)
        await self.cmd.safe(lambda: self.cmd.command(mav.MAV_CMD_NAV_LAND, (0, 0, 0, math.nan, 0, 0, 0),
                                                     name="land (taken over)"))
        await self.ground.wait_touchdown(fp.land_timeout_s, "landing (taken over)")
        fl.book_landing("taken over")
        if v.armed:
            await self.ground.disarm_on_ground()
        s = fl.set_sortie(dataclasses.replace(s, node=target, outcome=Outcome.SAFE_ABORT))
        return fl.result(s, -1, taken_over="airborne at start", landed_node=self.ground.landed_node())

    async def _fly_to_node(self, node: int) -> None:
        """One leg of the take-over's return: DO_REPOSITION to ``node`` and wait until within the acceptance
        radius; bounded by the headway watch (``headway_min_m`` in ``headway_window_s``) and the sortie timeout,
        both of vehicle time, and an empty battery. A failure raises (the failsafe)."""
        fp, v, fl = self.cfg.flight, self.tel.view, self.flight
        await self.cmd.safe(lambda: self.cmd.goto(*fl.graph.ne_m[node]))
        t_end = v.t_s + fp.sortie_timeout_s
        track = [(v.t_s, fl.dist_to(node))]
        while fl.dist_to(node) > fp.acceptance_radius_m:
            if v.battery_pct <= 0.0:
                raise FlightAnomaly(f"battery empty returning to node {node} (taken over)", land=True)
            if v.t_s > t_end:
                raise FlightAnomaly(f"return to node {node} not done in {fp.sortie_timeout_s:.0f} s (taken over)")
            t0 = v.t_s
            await self.tel.wait_flight(lambda: fl.dist_to(node) <= fp.acceptance_radius_m
                                       or v.t_s >= t0 + fp.decision_period_s, 600.0, f"arrival at node {node}")
            track.append((v.t_s, fl.dist_to(node)))
            old = [d for (ti, d) in track if v.t_s - ti >= fp.headway_window_s]
            if old and old[-1] - track[-1][1] < fp.headway_min_m:
                raise FlightAnomaly(f"no headway toward node {node} (taken over): {old[-1] - track[-1][1]:.1f} m "
                                    f"in {fp.headway_window_s:.0f} s", land=True)
        self.log.write({"event": "takeover_waypoint", "node": int(node), "t_s": _finite(v.t_s, -1.0),
                        "wall": round(time.monotonic(), 3)})
