"""``ewr calibrate TLOG [--out PATH]``: fit the estimator's drag channel for an airframe from a MAVLink tlog.

Reads GLOBAL_POSITION_INT, ATTITUDE and WIND of the flight (:mod:`agent.adapters.tlog`), keeps the
quasi-steady samples in flight and fits ``f - a = (mcoef + rho |x| / (2 B)) x``, x = v - W
(:mod:`agent.core.estimation.calibration`). The calibration flight's wind W is, by choice:

- ``--wind-from-deg D --wind-speed-m-s S``: known (a SITL run's SIM_WIND_DIR / SIM_WIND_SPD, a calm day's 0);
- ``--wind-reference autopilot``: the autopilot's own in-flight WIND reports, interpolated (only if its
  wind estimator is trusted on this airframe);
- neither (the default): fitted with the coefficients as one constant wind (fly several headings).

It prints the fit, its residual and the residual by air-speed bin, and writes (``--out``, default
stdout only) the ``[drag]`` section to paste into configs/estimator.toml. ``ewr calibrate --power TLOG...``
fits the power model instead (:mod:`agent.cli.calibrate_power`). Exit 0 on a fit, 2 on an error
(too few steady samples, unreadable tlog).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from agent.adapters.tlog import TlogReader
from agent.core.errors import InputError
from agent.core.estimation.calibration import DragFit, _z, concat_samples, drag_samples, fit_drag


def tlog_arrays(path: str | Path) -> dict[int, dict[str, np.ndarray]]:
    """Per boot: position (t, vn, ve, vd, alt), attitude (t, roll, pitch, yaw) and WIND (t, from deg, speed) arrays,
    each in strictly increasing vehicle time (repeated stamps dropped)."""
    per: dict[int, dict[str, list]] = {}
    for r in TlogReader(path, types=("GLOBAL_POSITION_INT", "ATTITUDE", "WIND")):
        b = per.setdefault(r.boot, {"pos": [], "att": [], "wind": []})
        if r.NAME == "GLOBAL_POSITION_INT":
            b["pos"].append((r.t_s, r.vn_m_s, r.ve_m_s, r.vd_m_s, r.alt_rel_m))
        elif r.NAME == "ATTITUDE":
            b["att"].append((r.t_s, r.roll_rad, r.pitch_rad, r.yaw_rad))
        else:
            b["wind"].append((r.t_s, r.direction_deg, r.speed_m_s))
    out = {}
    for boot, b in per.items():
        arrs = {}
        for k, rows in b.items():
            a = np.array(rows, float).reshape(-1, 3 if k == "wind" else (5 if k == "pos" else 4))
            if a.size and k != "wind":                     # strictly increasing: drop repeats and stragglers
                prev = np.maximum.accumulate(a[:, 0])
                a = a[np.concatenate(([True], a[1:, 0] > prev[:-1]))]
            arrs[k] = a
        out[boot] = arrs
    return out


def _autopilot_wind(wind: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The autopilot's WIND reports (real estimates only: speed > 0) as (north, east) TOWARD at times t."""
    w = wind[wind[:, 2] > 0.0] if wind.size else wind
    if w.shape[0] < 2:
        raise InputError("--wind-reference autopilot: the tlog has fewer than 2 in-flight WIND reports")
    th = np.radians(w[:, 1])
    wn, we = -w[:, 2] * np.cos(th), -w[:, 2] * np.sin(th)
    return np.column_stack((np.interp(t, w[:, 0], wn), np.interp(t, w[:, 0], we)))


def calibrate(path: str | Path, *, wind_from_deg: float | None = None, wind_speed_m_s: float | None = None,
              wind_reference: str = "fit", quadratic: bool = True, min_alt_m: float = 5.0) -> DragFit:
    """Fit the drag channel from one tlog (see the module docstring)."""
    if (wind_from_deg is None) != (wind_speed_m_s is None):
        raise InputError("give both --wind-from-deg and --wind-speed-m-s, or neither")
    known = wind_from_deg is not None
    if known and not (math.isfinite(wind_from_deg) and math.isfinite(wind_speed_m_s) and wind_speed_m_s >= 0.0):
        raise InputError(f"calibration wind: from {wind_from_deg!r} deg at {wind_speed_m_s!r} m/s is not a wind")
    if known and wind_reference != "fit":
        raise InputError("--wind-reference autopilot and a known wind exclude each other")
    parts, refs = [], []
    for boot, a in sorted(tlog_arrays(path).items()):
        pos, att = a["pos"], a["att"]
        if pos.shape[0] < 3 or att.shape[0] < 3:
            continue
        s = drag_samples(pos[:, 0], pos[:, 1], pos[:, 2], pos[:, 3], pos[:, 4], att[:, 0], att[:, 1], att[:, 2],
                         att[:, 3], min_alt_m=min_alt_m)
        if len(s) == 0:
            continue
        parts.append(s)
        if wind_reference == "autopilot":
            refs.append(_autopilot_wind(a["wind"], s.t_s))
    if not parts:
        raise InputError(f"{path}: no flight found (no GLOBAL_POSITION_INT/ATTITUDE above {min_alt_m} m)")
    s = concat_samples(parts)
    if known:
        th = math.radians(wind_from_deg)
        wind = (-wind_speed_m_s * math.cos(th), -wind_speed_m_s * math.sin(th))
    elif wind_reference == "autopilot":
        wind = np.concatenate(refs)
    else:
        wind = None
    try:
        return fit_drag(s, wind, quadratic=quadratic)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None


def report(fit: DragFit, path: str | Path) -> str:
    """Human-readable fit and residual."""
    lines = [f"ewr calibrate: {path}",
             f"  samples       {fit.samples} quasi-steady in flight (of {fit.candidates} airborne), air speed "
             f"{fit.air_speed_min_m_s:.1f}-{fit.air_speed_max_m_s:.1f} m/s",
             f"  wind          {'fitted' if fit.wind_fitted else 'given'}: north {_z(fit.wind_n_m_s):+.2f}, east "
             f"{_z(fit.wind_e_m_s):+.2f} m/s (toward; {math.hypot(fit.wind_n_m_s, fit.wind_e_m_s):.2f} m/s from "
             f"{math.degrees(math.atan2(-fit.wind_e_m_s, -fit.wind_n_m_s)) % 360.0:.0f} deg)",
             f"  mcoef_per_s   {fit.mcoef_per_s:.4f}",
             f"  bcoef_kg_m2   {fit.bcoef_kg_m2:.3f}" + (f"  (quadratic term {fit.quad_per_m:.4f} 1/m)" if fit.bcoef_kg_m2 else ""),
             f"  residual      {fit.residual_rms_m_s2:.3f} m/s^2 RMS per axis (~{fit.residual_air_m_s:.2f} m/s of air speed)",
             f"  systematic    coef_rel_sigma {fit.coef_rel_sigma:.3f} (RMS of the mean relative residual per bin, "
             f"floor 0.05); accel_noise_m2_s3 {fit.accel_noise_m2_s3:.4f}",
             "  by air speed  " + ", ".join(f"{c:.0f} m/s: {n} samples {100 * e:+.1f} %" for c, n, e in fit.bins),
             f"  drag at 5/10/15 m/s: {fit.drag_m_s2(5.0):.2f} / {fit.drag_m_s2(10.0):.2f} / {fit.drag_m_s2(15.0):.2f} m/s^2"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    import sys

    argv = list(sys.argv[1:] if argv is None else argv)
    if "--power" in argv:        # ewr calibrate --power TLOG...: the power model (agent.cli.calibrate_power)
        from agent.cli.calibrate_power import main as power_main

        return power_main([a for a in argv if a != "--power"])
    ap = argparse.ArgumentParser(prog="ewr calibrate", description=__doc__.split("\n")[0])
    ap.add_argument("tlog", help="MAVLink tlog of a flight of this airframe (straight legs at several speeds)")
    ap.add_argument("--out", metavar="PATH", help="write the [drag] section for configs/estimator.toml here")
    ap.add_argument("--wind-from-deg", type=float, help="the calibration flight's known wind: direction it comes FROM")
    ap.add_argument("--wind-speed-m-s", type=float, help="... and its speed")
    ap.add_argument("--wind-reference", choices=("fit", "autopilot"), default="fit",
                    help="unknown wind: fit it as a constant (default) or take the autopilot's WIND reports")
    ap.add_argument("--linear", action="store_true", help="momentum drag only (no quadratic term)")
    ap.add_argument("--min-alt-m", type=float, default=5.0, help="samples below this relative altitude are ignored")
    ap.add_argument("--airframe", help="name written as the section's airframe (default: the tlog's path)")
    args = ap.parse_args(argv)
    fit = calibrate(args.tlog, wind_from_deg=args.wind_from_deg, wind_speed_m_s=args.wind_speed_m_s,
                    wind_reference=args.wind_reference, quadratic=not args.linear, min_alt_m=args.min_alt_m)
    print(report(fit, args.tlog))
    section = fit.toml_section(args.airframe or f"ewr calibrate {Path(args.tlog).name}")
    print("\n" + section)
    if args.out:
        Path(args.out).write_text(section)
        print(f"written: {args.out}")
    return 0
