"""Preflight: ``ewr agent --check`` and the battery check every run makes before it arms.

``run_check`` connects exactly as a run does (the same link, the same :meth:`Agent.sync_vehicle`:
HEARTBEAT, AUTOPILOT_VERSION, the streams of the identified autopilot, home), reads the pack capacity
and prints one line per check, ``OK`` / ``WARN`` / ``BLOCK`` and a detail. It never arms and sends no
command that moves the vehicle (only stream requests, REQUEST_MESSAGE and PARAM_REQUEST_READ).

The battery check (also run by :meth:`Agent.run` before the first sortie): the pack energy
E_pack = capacity x cells x cell_nominal_v against the model's E_max (configs/uav.toml
battery_capacity_wh); a relative difference above ``[battery] capacity_tolerance_frac`` is a BLOCK: the
certificate would be computed for a battery the vehicle does not carry.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math

from agent.core.battery import (capacity_mismatch_frac, cells_from_voltage, pack_energy_wh)

OK, WARN, BLOCK = "OK", "WARN", "BLOCK"
EXIT_BLOCKED = 4


@dataclasses.dataclass(frozen=True)
class Check:
    name: str
    level: str          # OK | WARN | BLOCK
    detail: str


class PreflightBlocked(RuntimeError):
    """A preflight blocker: the run does not arm (exit code 4)."""


def capacity_param_name(agent) -> str:
    bp = agent.cfg.battery
    return bp.capacity_param or ("BAT1_CAPACITY" if agent.autopilot_name() == "px4" else "BATT_CAPACITY")


async def read_pack(agent) -> list[Check]:
    """Read the capacity parameter, work out the cells and E_pack; set ``agent.pack`` (E_pack Wh, V_nom)
    for :meth:`SortieEffects.energy_now`, and return the battery checks (the capacity one may be a BLOCK)."""
    bp = agent.cfg.battery
    v = agent.view
    name = capacity_param_name(agent)
    got = await agent.read_params([name], bp.param_timeout_s)
    cap = got.get(name)
    v.pack_capacity_mah = cap if cap is not None and cap > 0 else None
    cells = bp.cells or cells_from_voltage(v.battery_voltage_v)
    cells_how = "configured" if bp.cells else (f"from {v.battery_voltage_v:.2f} V" if cells else "unknown")
    pack_wh = pack_energy_wh(v.pack_capacity_mah, cells, bp.cell_nominal_v)
    agent.pack = (pack_wh, cells * bp.cell_nominal_v) if pack_wh is not None else None
    e_max = agent.params.uav.battery_capacity_wh
    checks = []
    if cap is None:
        checks.append(Check("battery capacity", WARN, f"{name} not answered: E_rem from battery_remaining % x "
                                                     f"E_max {e_max:.1f} Wh"))
    elif v.pack_capacity_mah is None:
        checks.append(Check("battery capacity", WARN, f"{name} = {cap:g} (unset): E_rem from battery_remaining % "
                                                     f"x E_max {e_max:.1f} Wh"))
    elif pack_wh is None:
        checks.append(Check("battery capacity", WARN, f"{name} = {cap:.0f} mAh but the cell count is unknown (no "
                                                     "pack voltage; set [battery] cells): percent fallback"))
    else:
        frac = capacity_mismatch_frac(pack_wh, e_max)
        detail = (f"{name} = {cap:.0f} mAh x {cells}S ({cells_how}) x {bp.cell_nominal_v:g} V = {pack_wh:.1f} Wh, "
                  f"model E_max {e_max:.1f} Wh ({100 * frac:.1f} % apart, tolerance "
                  f"{100 * bp.capacity_tolerance_frac:.0f} %)")
        checks.append(Check("battery capacity", BLOCK if frac > bp.capacity_tolerance_frac else OK, detail))
    en = agent.energy_now()
    pct = "unknown" if not math.isfinite(v.battery_pct) else f"{v.battery_pct:.0f} %"
    lvl = OK if en.source in ("energy_consumed", "current_consumed") else WARN
    checks.append(Check("battery reading", lvl, f"E_rem {en.e_rem_wh:.1f} Wh +- {en.err_wh:.2f} Wh from {en.source} "
                                                f"(battery_remaining {pct})"))
    agent.log.write({"event": "battery_pack", "param": name, "capacity_mah": cap, "cells": cells,
                     "cells_how": cells_how, "pack_wh": pack_wh, "e_max_wh": e_max, "source": en.source,
                     "e_rem_wh": en.e_rem_wh, "err_wh": en.err_wh,
                     "checks": [dataclasses.asdict(c) for c in checks]})
    return checks


# the autopilot's own wind estimate: the parameter that turns it on, per autopilot (name, on when > 0)
WIND_PARAMS = {"px4": "EKF2_DRAG_CTRL", "ardupilot": "EK3_DRAG_BCOEF_X"}


async def wind_source_check(agent) -> Check:
    """The certificate's wind source, named: the autopilot's estimate (PX4 WIND_COV with EKF2_DRAG_CTRL 1; ArduCopter
    WIND with EK3_DRAG_BCOEF_X/Y set) and/or the agent's own calibrated drag channel. None of them: a BLOCK (PX4's
    defaults estimate no wind: eps_W would stay at its prior and every sortie be refused after the hover). An
    autopilot parameter left unanswered is a WARN (the stream is taken as the source and cross-checked in flight)."""
    name = agent.autopilot_name()
    ep = agent.estimator.params
    own = bool(getattr(ep.drag, "enabled", False))
    own_txt = f"the agent's drag channel ({ep.drag.airframe})" if own else ""
    pname = WIND_PARAMS.get(name)
    val = (await agent.read_params([pname], agent.cfg.battery.param_timeout_s)).get(pname) if pname else None
    stream = {"px4": "WIND_COV (231)", "ardupilot": "WIND (168)"}.get(name, "WIND / WIND_COV")
    ap_on = val is not None and val > 0
    srcs = ([f"{stream} from {pname} = {val:g}"] if ap_on else []) + ([own_txt] if own else [])
    agent.wind_sources = srcs
    if srcs:
        extra = "; autopilot wind cross-checked against the vehicle's motion before fusing" if ap_on else ""
        return Check("wind source", OK, " and ".join(srcs) + extra)
    if val is None:
        return Check("wind source", WARN, f"{pname or 'the wind parameter'} not answered: {stream} taken as the source "
                                          f"if it arrives (cross-checked in flight); no drag channel calibrated")
    return Check("wind source", BLOCK, f"no wind source: {pname} = {val:g} (the autopilot estimates no wind) and the "
                                       f"agent's drag channel is off (`ewr calibrate TLOG`)")


# What the autopilot does when the companion falls silent (issue 22 item 8: PX4 1.15 hovered armed 200 s after
# a SIGKILL of the agent). Semantics used, from the autopilots' parameter references:
# - PX4 (docs.px4.io, parameter reference / safety "Data Link Loss Failsafe"): NAV_DLL_ACT is the action on loss of
#   the *GCS* link (0 disabled, 1 Hold, 2 Return, 3 Land, 5 Terminate, 6 Disarm), counted from heartbeats of a
#   MAV_TYPE_GCS peer; a MAV_TYPE_ONBOARD_CONTROLLER peer (this agent) is a "mission computer" whose loss after
#   COM_OBC_LOSS_T only raises "Connection to mission computer lost" (recorded, px4-sitl README); COM_OBL_RC_ACT is
#   the action on loss of offboard setpoints, which applies in Offboard mode only (the agent never flies it).
# - ArduCopter (ardupilot.org Copter parameters, GCS failsafe): FS_GCS_ENABLE 0 disabled, 1 RTL, 2 continue the
#   mission in Auto (else RTL), 3 SmartRTL or RTL, 4 SmartRTL or Land, 5 Land, 6 Auto DO_LAND_START or RTL,
#   7 Brake or Land; the failsafe counts only heartbeats from system MAV_GCS_SYSID (4.7; SYSID_MYGCS before).
PX4_DLL_DOWN = {2: "Return", 3: "Land", 6: "Disarm"}
ARDU_GCS_DOWN = {1: "RTL", 3: "SmartRTL or RTL", 4: "SmartRTL or Land", 5: "Land", 6: "DO_LAND_START or RTL",
                 7: "Brake or Land"}
COMPANION_LOSS_PARAMS = {"px4": ["NAV_DLL_ACT", "COM_OBC_LOSS_T", "COM_OBL_RC_ACT"],
                         "ardupilot": ["FS_GCS_ENABLE", "MAV_GCS_SYSID"]}


def companion_loss_decision(autopilot: str, params: dict, companion_sysid: int, companion_is_gcs: bool,
                            require: bool) -> Check:
    """The "companion loss" check from the autopilot's parameter values (None = not answered): OK when the
    autopilot's own failsafe brings the vehicle down (RTL/Land) once the agent's heartbeats stop; otherwise BLOCK
    when ``require`` ([failsafe] require_companion_loss_action), else WARN, naming the parameter to set."""
    bad = BLOCK if require else WARN
    name = "companion loss"

    def ival(k):
        v = params.get(k)
        return None if v is None or not math.isfinite(v) else int(round(v))

    if autopilot == "px4":
        dll, obl, obc_t = ival("NAV_DLL_ACT"), ival("COM_OBL_RC_ACT"), params.get("COM_OBC_LOSS_T")
        seen = (f"NAV_DLL_ACT = {dll}, COM_OBL_RC_ACT = {obl}, COM_OBC_LOSS_T = "
                f"{'None' if obc_t is None else format(obc_t, 'g')} s")
        if dll in PX4_DLL_DOWN and companion_is_gcs:
            return Check(name, OK, f"{seen}: the companion is the GCS link; PX4 flies {PX4_DLL_DOWN[dll]} "
                                   f"when it falls silent")
        why = ("the companion heartbeats as an onboard controller: PX4 only warns 'Connection to mission computer "
               "lost' after COM_OBC_LOSS_T and keeps hovering armed; NAV_DLL_ACT acts on the GCS link only and "
               "COM_OBL_RC_ACT in Offboard mode only")
        return Check(name, bad, f"{seen}: nothing brings the vehicle down when the agent falls silent ({why}); "
                                "set NAV_DLL_ACT 2 (Return) or 3 (Land) with the companion as the GCS link, or keep "
                                "a GCS that acts")
    if autopilot == "ardupilot":
        fs = ival("FS_GCS_ENABLE")
        gname = "MAV_GCS_SYSID" if params.get("MAV_GCS_SYSID") is not None else "SYSID_MYGCS"
        gcs = ival(gname)
        seen = f"FS_GCS_ENABLE = {fs}, {gname} = {gcs}"
        if fs is None:
            return Check(name, bad, "FS_GCS_ENABLE not answered: what ArduCopter does when the agent falls "
                                    "silent is unknown; set FS_GCS_ENABLE 1 (RTL) or 5 (Land)")
        if fs not in ARDU_GCS_DOWN:
            return Check(name, bad, f"{seen}: the GCS failsafe does not bring the vehicle down (it would hover "
                                    f"or fly on); set FS_GCS_ENABLE 1 (RTL) or 5 (Land)")
        if gcs != companion_sysid:
            return Check(name, bad, f"{seen}: the agent's heartbeats (system {companion_sysid}) are not the GCS's, "
                                    f"so its silence triggers nothing; set {gname} {companion_sysid}")
        return Check(name, OK, f"{seen}: the agent is the GCS; its silence triggers {ARDU_GCS_DOWN[fs]}")
    return Check(name, bad, f"autopilot {autopilot or 'unknown'}: what it does when the companion falls silent is "
                            "not known")


async def companion_loss_check(agent) -> Check:
    """Read the autopilot's companion-loss parameters and decide (:func:`companion_loss_decision`)."""
    ap = agent.autopilot_name()
    names = COMPANION_LOSS_PARAMS.get(ap, [])
    tmo = agent.cfg.battery.param_timeout_s
    got = await agent.read_params(names, tmo) if names else {}
    if ap == "ardupilot" and got.get("MAV_GCS_SYSID") is None:   # before 4.7 the GCS id is SYSID_MYGCS (an
        got.update(await agent.read_params(["SYSID_MYGCS"], tmo))  # unknown name is never answered: a wait)
    # the agent heartbeats as MAV_TYPE_ONBOARD_CONTROLLER with the vehicle's system id (agent/runtime/link.py)
    return companion_loss_decision(ap, got, int(agent.cfg.link.vehicle_sysid), companion_is_gcs=False,
                                   require=bool(agent.cfg.failsafe.require_companion_loss_action))


G_M_S2 = 9.80665
# the speed limits the autopilot applies to a DO_CHANGE_SPEED: (tilt parameter, its unit in degrees, the
# horizontal velocity limit or None). PX4: MPC_TILTMAX_AIR (deg), MPC_XY_VEL_MAX (m/s); ArduCopter: ANGLE_MAX
# (centidegrees; it flies a DO_CHANGE_SPEED in GUIDED whatever WPNAV_SPEED says, ArduCopter/mode_guided.cpp)
SPEED_LIMIT_PARAMS = {"px4": ("MPC_TILTMAX_AIR", 1.0, "MPC_XY_VEL_MAX"), "ardupilot": ("ANGLE_MAX", 0.01, None)}


def tilt_limited_speed_m_s(tilt_max_deg: float, mcoef_per_s: float, bcoef_kg_m2: float,
                           air_density_kg_m3: float) -> float:
    """The steady airspeed at the autopilot's tilt limit: the drag model the estimator uses,
    (mcoef + rho v / (2 B)) v = g tan(tilt) (agent.core.estimation.calibration), solved for v. ArduCopter SITL's
    fitted drag (0.29 v + 0.025 v^2) at ANGLE_MAX 30 deg gives 10.3 m/s, the speed recorded there without a
    DO_CHANGE_SPEED (``../shared/data/ardupilot-sitl/``); PX4 SIH (linear 1.0 /s) at 45 deg 9.8 m/s, recorded
    "tilt-limited below about 10 m/s". inf when nothing limits it (no drag, a tilt of 90 deg)."""
    if not (math.isfinite(tilt_max_deg) and 0.0 < tilt_max_deg < 90.0):
        return math.inf
    f = G_M_S2 * math.tan(math.radians(tilt_max_deg))
    c = air_density_kg_m3 / (2.0 * bcoef_kg_m2) if bcoef_kg_m2 > 0 else 0.0
    m = max(mcoef_per_s, 0.0)
    if c > 0:
        return (-m + math.sqrt(m * m + 4.0 * c * f)) / (2.0 * c)
    return f / m if m > 0 else math.inf


async def speed_limit(agent) -> dict:
    """What the airframe can hold when the agent asks for V_A (DO_CHANGE_SPEED): the autopilot's horizontal
    velocity limit (PX4 MPC_XY_VEL_MAX) and the tilt-limited speed from its tilt parameter with the drag model
    calibrated for this airframe (``[drag]`` of configs/estimator.toml, only when enabled: uncalibrated
    coefficients say nothing about this airframe). ``v_m_s`` inf when neither is known."""
    tilt_name, scale, vmax_name = SPEED_LIMIT_PARAMS.get(agent.autopilot_name(), (None, 1.0, None))
    out = {"v_m_s": math.inf, "tilt_param": tilt_name, "tilt_deg": None, "tilt_limited_m_s": None,
           "vel_max_param": vmax_name, "vel_max_m_s": None}
    if tilt_name is None:
        return out
    drag = getattr(getattr(agent.estimator, "params", None), "drag", None)
    calibrated = drag is not None and bool(drag.enabled)
    names = ([vmax_name] if vmax_name else []) + ([tilt_name] if calibrated else [])
    if not names:
        return out
    got = await agent.read_params(names, agent.cfg.link.stream_timeout_s)
    vmax = got.get(vmax_name) if vmax_name else None
    if vmax is not None and math.isfinite(vmax) and vmax > 0:
        out["vel_max_m_s"] = float(vmax)
        out["v_m_s"] = min(out["v_m_s"], float(vmax))
    tilt = got.get(tilt_name)
    if tilt is not None and math.isfinite(tilt) and tilt > 0:
        out["tilt_deg"] = float(tilt) * scale
        if drag is not None and drag.enabled:
            v = tilt_limited_speed_m_s(out["tilt_deg"], drag.mcoef_per_s, drag.bcoef_kg_m2, drag.air_density_kg_m3)
            if math.isfinite(v):
                out["tilt_limited_m_s"] = v
                out["v_m_s"] = min(out["v_m_s"], v)
    return out


async def launch_checks(agent) -> None:
    """Before the first sortie of a run: the battery, power-model, wind-source and companion-loss checks; a BLOCK
    raises :class:`PreflightBlocked`."""
    pack = await read_pack(agent)
    wind = await wind_source_check(agent)
    loss = await companion_loss_check(agent)
    checks = pack + [power_model_check(agent.params, getattr(agent, "power_calibration", None),
                                                         agent.autopilot_name()), wind, loss]
    agent.log.write({"event": "wind_source", "check": dataclasses.asdict(wind)})
    agent.log.write({"event": "companion_loss", "check": dataclasses.asdict(loss)})
    blocked = [c for c in checks if c.level == BLOCK]
    if blocked:
        raise PreflightBlocked("; ".join(f"{c.name}: {c.detail}" for c in blocked))


def power_model_check(params, calibration, autopilot: str = "") -> Check:
    """The power model against the airframe's calibration (configs/uav.toml [power_calibration], written by
    ``ewr calibrate --power``): WARN without one or when it was fitted on another autopilot; BLOCK when the configured hover or cruise power is further
    from the fitted one than the calibration's margin_rel (the certificate would price another airframe)."""
    from agent.core.energy import hover_power_w, power_terms
    from agent.core.estimation.power_fit import model_offset_rel

    cruise, hover = power_terms(params, 0.0).p_nominal_w, hover_power_w(params, 0.0)
    if calibration is None or calibration.legs == 0:
        return Check("power model", WARN, f"not calibrated for this airframe (no [power_calibration]; "
                                          f"`ewr calibrate --power TLOG...`): cruise {cruise:.0f} W, hover {hover:.0f} W assumed")
    off = model_offset_rel(calibration.hover_power_w, calibration.cruise_power_w, params)
    detail = (f"configured cruise {cruise:.0f} W / hover {hover:.0f} W, calibrated ({calibration.airframe}, "
              f"{calibration.legs} legs) {calibration.cruise_power_w:.0f} / {calibration.hover_power_w:.0f} W: "
              f"{100 * off:.1f} % off, margin {100 * calibration.margin_rel:.1f} %, fit error "
              f"{100 * calibration.fit_rel_error:.1f} %")
    if off > calibration.margin_rel:
        return Check("power model", BLOCK, detail)
    if calibration.autopilot and autopilot and autopilot not in calibration.autopilot.split(","):
        return Check("power model", WARN, f"calibrated on {calibration.autopilot}, connected {autopilot}: {detail}")
    return Check("power model", OK, detail)


def _version(fsw: int | None) -> str:
    return "unknown" if fsw is None else f"{fsw >> 24 & 255}.{fsw >> 16 & 255}.{fsw >> 8 & 255}"


async def run_check(agent, connect_timeout_s: float) -> list[Check]:
    """Connect, identify, request the streams, wait for home, read the pack; the checks (never arms)."""
    from agent.runtime.common import CommandError, STREAMS_BY_AUTOPILOT

    lp = agent.cfg.link
    agent._tick = asyncio.Event()
    checks: list[Check] = []
    hb = None
    agent.log.write({"event": "check_start", "mavlink": agent.mavlink_spec})
    try:
        agent.link = await agent.vlink.open(agent.mavlink_spec, agent.on_message)
        hb = asyncio.create_task(agent.heartbeat_task())
        try:
            await agent.wait_for(agent.link_alive, connect_timeout_s, "the vehicle's HEARTBEAT")
        except TimeoutError:
            rej = dict(agent.link.stats.rejected)
            checks.append(Check("link", BLOCK, f"no HEARTBEAT from system {lp.vehicle_sysid} component "
                                               f"{lp.vehicle_compid} on {agent.mavlink_spec} within "
                                               f"{connect_timeout_s:g} s" + (f" (rejected frames: {rej})" if rej else "")))
            return checks
        peer = agent.link.peer
        checks.append(Check("link", OK, f"HEARTBEAT from system {lp.vehicle_sysid} on {agent.mavlink_spec}"
                                        + (f" (vehicle at {peer[0]}:{peer[1]})" if peer else "")))
        sync_err = None
        try:
            await agent.sync_vehicle(connect_timeout_s)
        except (CommandError, TimeoutError) as exc:
            sync_err = exc
        v = agent.view
        name = agent.autopilot_name()
        known = name in STREAMS_BY_AUTOPILOT
        checks.append(Check("autopilot", OK if known and v.flight_sw_version is not None else WARN,
                            f"{name} {_version(v.flight_sw_version)}"
                            + ("" if v.flight_sw_version is not None else " (no AUTOPILOT_VERSION)")
                            + ("" if known else " (not ArduPilot or PX4: PX4's streams requested)")))
        plan = STREAMS_BY_AUTOPILOT.get(name, STREAMS_BY_AUTOPILOT["px4"])
        needed_bad = [i for i, _, n in plan if n and agent.streams.get(i) != "ok"]
        optional_bad = [f"{i} {agent.streams.get(i, '?')}" for i, _, n in plan if not n and agent.streams.get(i) != "ok"]
        if needed_bad or isinstance(sync_err, CommandError):
            checks.append(Check("streams", BLOCK, f"needed streams {needed_bad} not arriving"
                                + (f" ({sync_err})" if sync_err else "")))
        else:
            checks.append(Check("streams", WARN if optional_bad else OK,
                                f"{sum(1 for i, _, _ in plan if agent.streams.get(i) == 'ok')} of {len(plan)} arriving"
                                + (f"; optional without: {', '.join(optional_bad)}" if optional_bad else "")))
        if v.home is not None and math.isfinite(v.t_s):
            checks.append(Check("home", OK, f"{v.home[0]:.7f}, {v.home[1]:.7f}"))
        else:
            checks.append(Check("home", BLOCK, f"no HOME_POSITION / position within {connect_timeout_s:g} s"
                                               + (f" ({sync_err})" if isinstance(sync_err, TimeoutError) else "")))
        checks += await read_pack(agent)
        checks.append(power_model_check(agent.params, getattr(agent, "power_calibration", None), name))
        checks.append(await wind_source_check(agent))
        checks.append(await companion_loss_check(agent))
        checks.append(_estimator_check(agent))
        checks.append(_signing_check(agent))
        checks.append(_lock_check(agent))
        checks.append(Check("vehicle", WARN if v.armed else OK,
                            ("ARMED: the agent would take it over as it is" if v.armed else "disarmed")
                            + (f", {v.rel_alt_m:.1f} m above home" if math.isfinite(v.rel_alt_m) else "")))
        return checks
    finally:
        if hb is not None:
            hb.cancel()
        agent.log.write({"event": "check", "checks": [dataclasses.asdict(c) for c in checks],
                         "blocked": any(c.level == BLOCK for c in checks)})
        agent.log.close()
        if agent.link is not None:
            agent.link.close()


def scenario_mismatch(agent, fleet) -> str | None:
    """The coordinator's truck plan names its scenario; a different one than the agent's is a blocker (the
    assignment's customer nodes would be another graph's waypoints). None when they agree or it is unknown."""
    ref = getattr(getattr(fleet, "truck_plan", None), "scenario", None)
    sp = agent.cfg.scenario
    if ref is None or (ref.customers, ref.uavs, ref.seed) == (sp.customers, sp.uavs, sp.seed):
        return None
    return (f"the coordinator flies scenario customers/uavs/seed {ref.customers}/{ref.uavs}/{ref.seed}, this agent "
            f"{sp.customers}/{sp.uavs}/{sp.seed}")


def fleet_check(agent, fleet, where: str) -> Check:
    """The coordinator's assignment for this UAV (after :meth:`FleetClient.wait_assignment`)."""
    bad = scenario_mismatch(agent, fleet)
    if bad:
        return Check("fleet", BLOCK, f"{where}: {bad}")
    if fleet.assignments is None:
        return Check("fleet", WARN, f"{where}: no assignment from the coordinator within "
                                    f"{agent.cfg.fleet.assignment_timeout_s:g} s: the scenario's would be flown")
    cs = list(fleet.customers)
    return Check("fleet", OK if cs else WARN, f"uav {fleet.uav_id} of mission {fleet.assignments.mission_id}: "
                                              f"customers {cs}" + ("" if cs else " (nothing assigned)"))


def _estimator_check(agent) -> Check:
    v = agent.view
    ep = agent.estimator.params
    drag = (f"drag channel calibrated ({ep.drag.airframe})" if ep.drag.enabled
            else "drag channel off (not calibrated: `ewr calibrate TLOG`)")
    if not math.isfinite(v.t_s):
        return Check("estimator", WARN, f"no vehicle time yet; {drag}")
    est = agent.estimator.estimate(v.t_s)
    airborne = agent.cfg.flight.launch == "airborne"
    state = (f"converged: {math.hypot(est.north_m_s, est.east_m_s):.1f} +- {est.eps_m_s:.2f} m/s" if est.converged
             else f"not converged (eps {est.eps_m_s:.2f} m/s)")
    note = "; converges in the launch hover (launch = airborne)" if airborne and not est.converged else ""
    lvl = OK if est.converged or airborne else WARN
    return Check("estimator", lvl, f"{state}{note}; {drag}")


def _signing_check(agent) -> Check:
    lp = agent.cfg.link
    v = agent.view
    if not lp.signing_key_file:
        return Check("signing", WARN, "unsigned MAVLink (configs/agent.deploy.toml signs and requires signing)")
    if lp.require_signing:
        return Check("signing", OK if v.heartbeat_signed else BLOCK,
                     "signed both ways, unsigned frames dropped" if v.heartbeat_signed
                     else "signing required but the vehicle's HEARTBEAT is unsigned (`ewr keys provision`)")
    return Check("signing", WARN if not v.heartbeat_signed else OK,
                 "signing outgoing; the vehicle's frames are " + ("signed" if v.heartbeat_signed else
                                                                  "UNSIGNED and accepted (require_signing = false)"))


def _lock_check(agent) -> Check:
    """The vehicle lock (agent/runtime/link.py): WARN when the first peer takes it (spoofable)."""
    vl = agent.vlink
    ad = agent.link
    if ad is None or ad.gate is None:
        return Check("vehicle lock", OK, "pinned to the configured address" if ad is not None and ad.pinned
                     else "one byte-stream peer")
    if vl.spoofable():
        return Check("vehicle lock", WARN, "first-peer lock on the vehicle's HEARTBEAT: spoofable without "
                                           "require_signing = true (configs/agent.deploy.toml)")
    return Check("vehicle lock", OK, "authenticated: fresh signed frames and a challenge answered")


def format_report(checks: list[Check]) -> str:
    """One line per check, then the verdict."""
    w = max((len(c.name) for c in checks), default=4)
    lines = [f"{c.level:<5} {c.name:<{w}}  {c.detail}" for c in checks]
    n_block = sum(1 for c in checks if c.level == BLOCK)
    n_warn = sum(1 for c in checks if c.level == WARN)
    lines.append(f"preflight: {'BLOCKED' if n_block else 'ready'} ({n_block} blocker(s), {n_warn} warning(s))")
    return "\n".join(lines)
