"""``ewr calibrate --power TLOG[@FROM_DEG:SPEED_M_S]...``: fit the power model to the airframe flown in tlogs.

Each tlog is cut into legs at the companion's commands (DO_REPOSITION, takeoff, land, RTL, speed change:
COMMAND_INT/LONG from component 191); inside a leg the longest run of level flight (relative altitude above
``--min-alt-m``, |climb rate| < 0.5 m/s, samples < 1 s apart) of at least ``--min-leg-s`` is kept. A leg's
measured energy is BATTERY_STATUS ``energy_consumed`` (hJ) between its ends (where the autopilot reports -1,
the integral of ``current_battery`` x ``voltages[0]``); its air speed is the ground velocity of
GLOBAL_POSITION_INT minus the true wind given after ``@`` (where it comes FROM, deg, and its speed; none: calm).
The fit (:mod:`agent.core.estimation.power_fit`) gives ``hover_power_w`` and ``cruise_power_w`` for
configs/uav.toml [uav] and ``fit_rel_error`` (sd of the per-leg relative energy error), the power-model term
of the uncertainty budget, in a ``[power_calibration]`` section. Exit 0 on a fit, 2 on an error.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from pathlib import Path

import numpy as np

from agent.core.errors import InputError
from agent.core.estimation.power_fit import PowerFit, PowerLeg, fit_power_legs
from agent.core.params import ModelParams

COMPANION_COMPONENT = 191
LEG_COMMANDS = {16, 20, 21, 22, 178, 192}       # waypoint, RTL, land, takeoff, change speed, reposition
AUTOPILOTS = {3: "ardupilot", 12: "px4"}         # HEARTBEAT.autopilot, as agent.runtime.common names them
EARTH_R_M = 6371000.0


@dataclasses.dataclass(frozen=True)
class TlogLeg:
    """A leg of level flight cut from a tlog: its samples, measured energy and ground track."""

    leg: PowerLeg
    boot: int
    t0_s: float
    t1_s: float
    ground_m: float               # straight distance start -> end
    track_ne: tuple[float, float]  # unit direction of the ground track (north, east)
    mean_ground_speed_m_s: float
    energy_source: str            # "energy_consumed" or "current x voltage"
    autopilot: str = ""           # from the vehicle's HEARTBEAT


def parse_tlog_arg(arg: str) -> tuple[str, tuple[float, float]]:
    """``PATH[@FROM_DEG:SPEED]`` -> (path, wind toward (north, east) m/s)."""
    path, _, w = arg.partition("@")
    if not w:
        return path, (0.0, 0.0)
    try:
        d, s = (float(x) for x in w.split(":"))
    except ValueError:
        raise InputError(f"{arg!r}: the wind after '@' must be FROM_DEG:SPEED_M_S, e.g. run.tlog@90:5") from None
    if not (math.isfinite(d) and math.isfinite(s) and s >= 0):
        raise InputError(f"{arg!r}: wind from {d} deg at {s} m/s is not a wind")
    th = math.radians(d)
    return path, (-s * math.cos(th), -s * math.sin(th))


def _read(path: str | Path, sysid: int = 1):
    """(positions [boot, t, lat, lon, alt, vn, ve, vd], batteries [boot, t, hJ, cA, mV], commands [boot, t, cmd],
    the autopilot named by the vehicle's HEARTBEAT)."""
    from pymavlink import mavutil

    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: tlog not found")
    conn = mavutil.mavlink_connection(str(p), dialect="ardupilotmega", robust_parsing=True)
    pos, bat, cmd = [], [], []
    autopilots: set[str] = set()
    boot, t_last = 0, None
    try:
        while True:
            m = conn.recv_match()
            if m is None:
                break
            typ = m.get_type()
            src, comp = m.get_srcSystem(), m.get_srcComponent()
            if typ in ("COMMAND_INT", "COMMAND_LONG") and comp == COMPANION_COMPONENT:
                if m.command in LEG_COMMANDS and t_last is not None:
                    cmd.append((boot, t_last, m.command))
                continue
            if src != sysid or comp == COMPANION_COMPONENT:
                continue
            if typ == "HEARTBEAT" and m.autopilot in AUTOPILOTS:
                autopilots.add(AUTOPILOTS[m.autopilot])
            if typ == "GLOBAL_POSITION_INT":
                t = m.time_boot_ms / 1000.0
                if t_last is not None and t < t_last - 5.0:
                    boot += 1
                t_last = t
                pos.append((boot, t, m.lat / 1e7, m.lon / 1e7, m.relative_alt / 1000.0, m.vx / 100.0,
                            m.vy / 100.0, m.vz / 100.0))
            elif typ == "BATTERY_STATUS" and t_last is not None:
                bat.append((boot, t_last, float(m.energy_consumed), float(m.current_battery), float(m.voltages[0])))
    finally:
        conn.close()
    if not pos:
        raise InputError(f"{p}: no GLOBAL_POSITION_INT from system {sysid}: not a flight tlog")
    return (np.array(pos, float), np.array(bat, float).reshape(-1, 5), np.array(cmd, float).reshape(-1, 3),
            ",".join(sorted(autopilots)))


def _energy_curve(bat: np.ndarray) -> tuple[np.ndarray, np.ndarray, str] | None:
    """Cumulative energy (Wh) against vehicle time for one boot, or None where nothing is measured."""
    if bat.shape[0] < 2:
        return None
    t = bat[:, 1]
    keep = np.concatenate(([True], np.diff(t) > 0))
    b = bat[keep]
    if np.all(b[:, 2] >= 0):
        return b[:, 1], b[:, 2] * 100.0 / 3600.0, "energy_consumed"
    ok = (b[:, 3] >= 0) & (b[:, 4] > 0) & (b[:, 4] < 65535)
    if np.count_nonzero(ok) < 2 or np.all(b[ok, 3] == 0):
        return None
    b = b[ok]
    p_w = b[:, 3] / 100.0 * b[:, 4] / 1000.0
    e = np.concatenate(([0.0], np.cumsum(0.5 * (p_w[1:] + p_w[:-1]) * np.diff(b[:, 1])))) / 3600.0
    return b[:, 1], e, "current x voltage"


def tlog_legs(path: str | Path, wind_ne_m_s=(0.0, 0.0), *, mass_kg: float, min_alt_m: float = 5.0,
              min_leg_s: float = 10.0, sysid: int = 1) -> tuple[list[TlogLeg], str]:
    """The legs of level flight of one tlog (module docstring), and a note when none has measured energy."""
    pos, bat, cmd, autopilot = _read(path, sysid)
    wn, we = float(wind_ne_m_s[0]), float(wind_ne_m_s[1])
    out: list[TlogLeg] = []
    note = ""
    for boot in np.unique(pos[:, 0]):
        pb = pos[pos[:, 0] == boot]
        pb = pb[np.concatenate(([True], np.diff(pb[:, 1]) > 0))]
        curve = _energy_curve(bat[bat[:, 0] == boot])
        if curve is None:
            note = "no energy measured (BATTERY_STATUS energy_consumed -1 and no current sensor)"
            continue
        te, ee, src = curve
        cuts = np.concatenate(([-math.inf], np.sort(cmd[cmd[:, 0] == boot, 1]), [math.inf]))
        level = (pb[:, 4] > min_alt_m) & (np.abs(pb[:, 7]) < 0.5)
        for a, b in zip(cuts[:-1], cuts[1:]):
            inside = level & (pb[:, 1] > a) & (pb[:, 1] < b) & (pb[:, 1] >= te[0]) & (pb[:, 1] <= te[-1])
            idx = np.flatnonzero(inside)
            if idx.size < 2:
                continue
            # runs of consecutive kept samples (no sample dropped in between, gaps < 1 s)
            brk = np.flatnonzero((np.diff(idx) != 1) | (np.diff(pb[idx, 1]) >= 1.0))
            runs = np.split(idx, brk + 1)
            run = max(runs, key=lambda r: pb[r[-1], 1] - pb[r[0], 1])
            s = pb[run]
            if s[-1, 1] - s[0, 1] < min_leg_s:
                continue
            e_wh = float(np.interp(s[-1, 1], te, ee) - np.interp(s[0, 1], te, ee))
            v_air = np.hypot(s[:, 5] - wn, s[:, 6] - we)
            lat0 = math.radians(s[0, 2])
            dn = math.radians(s[-1, 2] - s[0, 2]) * EARTH_R_M
            de = math.radians(s[-1, 3] - s[0, 3]) * EARTH_R_M * math.cos(lat0)
            dist = math.hypot(dn, de)
            label = f"{Path(path).name}#{int(boot)}@{s[0, 1]:.0f}-{s[-1, 1]:.0f}s"
            out.append(TlogLeg(PowerLeg(s[:, 1].copy(), v_air, mass_kg, e_wh, label), int(boot), float(s[0, 1]),
                               float(s[-1, 1]), dist, (dn / dist, de / dist) if dist > 0 else (1.0, 0.0),
                               float(np.mean(np.hypot(s[:, 5], s[:, 6]))), src, autopilot))
    return out, note


def toml_section(fit: PowerFit, airframe: str, sources: list[str], margin_rel: float, autopilot: str = "") -> str:
    """The ``[uav]`` power keys and the ``[power_calibration]`` section for configs/uav.toml."""
    return "\n".join([
        f"# ewr calibrate --power: {fit.legs} legs of level flight, air speed {fit.v_air_min_m_s:.1f}-"
        f"{fit.v_air_max_m_s:.1f} m/s" + ("" if fit.hover_identified else " (hover not separable: one scale)"),
        "[uav]  # merge these two keys into the [uav] section",
        f"cruise_power_w = {fit.cruise_power_w:.1f}",
        f"hover_power_w = {fit.hover_power_w:.1f}",
        "",
        "[power_calibration]",
        f'airframe = "{airframe}"',
        f'autopilot = "{autopilot}"       # the tlogs\' HEARTBEAT; the preflight warns when another one is connected',
        "sources = [" + ", ".join(f'"{s}"' for s in sources) + "]",
        f"legs = {fit.legs}",
        f"cruise_power_w = {fit.cruise_power_w:.1f}     # fitted P_0 (V_A, body mass)",
        f"hover_power_w = {fit.hover_power_w:.1f}      # fitted hover power (V = 0, body mass)",
        f"fit_rel_error = {fit.fit_rel_error:.4f}     # sd of per-leg E_model / E_actual - 1: the budget's power-model term",
        f"margin_rel = {margin_rel:.4f}        # the preflight refuses when the configured model is further off than this",
        ""])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ewr calibrate --power", description=__doc__.split("\n")[0])
    ap.add_argument("tlogs", nargs="+", metavar="TLOG[@FROM_DEG:SPEED]",
                    help="tlogs of this airframe, each with its true wind (none: calm)")
    ap.add_argument("--config", help="uav.toml whose model is fitted (default configs/uav.toml)")
    ap.add_argument("--out", metavar="PATH", help="write the TOML section here")
    ap.add_argument("--airframe", default="", help="name written in the section (default: the first tlog's name)")
    ap.add_argument("--min-alt-m", type=float, default=5.0)
    ap.add_argument("--min-leg-s", type=float, default=10.0)
    ap.add_argument("--margin-sigmas", type=float, default=2.0,
                    help="margin_rel = this many fit_rel_error (default 2, at least 0.05)")
    args = ap.parse_args(argv)
    from agent.adapters.toml_config import load_model_params

    params: ModelParams = load_model_params(args.config)
    legs: list[TlogLeg] = []
    for arg in args.tlogs:
        path, wind = parse_tlog_arg(arg)
        got, note = tlog_legs(path, wind, mass_kg=params.uav.body_mass_kg, min_alt_m=args.min_alt_m,
                              min_leg_s=args.min_leg_s)
        print(f"  {path}: {len(got)} legs" + (f" ({note})" if note else ""))
        legs += got
    fit = fit_power_legs([lg.leg for lg in legs], params)
    print(f"ewr calibrate --power: {fit.legs} legs, hover {fit.hover_power_w:.1f} W, cruise {fit.cruise_power_w:.1f} W "
          f"at {params.uav.airspeed_m_s:g} m/s (configured: {params.uav.cruise_power_w:g} W); per-leg error sd "
          f"{100 * fit.fit_rel_error:.1f} %, worst {100 * fit.worst_rel:.1f} %")
    for lg, r in zip(legs, fit.rel_errors):
        print(f"    {lg.leg.label}: {lg.leg.energy_wh:.2f} Wh measured ({lg.energy_source}), model {100 * r:+.1f} %, "
              f"{lg.leg.duration_s:.0f} s, air {np.mean(lg.leg.v_air_m_s):.1f} m/s")
    margin = max(args.margin_sigmas * fit.fit_rel_error, 0.05)
    section = toml_section(fit, args.airframe or Path(parse_tlog_arg(args.tlogs[0])[0]).name,
                           [Path(parse_tlog_arg(a)[0]).name for a in args.tlogs], margin,
                           ",".join(sorted({lg.autopilot for lg in legs if lg.autopilot})))
    print("\n" + section)
    if args.out:
        Path(args.out).write_text(section)
        print(f"written: {args.out}")
    return 0
