"""``ewr wind inspect|fetch|synth``: wind-log tools.

``ewr wind inspect PATH [--json] [--lenient] [--max-gap-s S]``: what a wind log holds, before it is replayed.
``ewr wind fetch STATION START END [--out PATH]``: a station's ASOS observations from the Iowa Environmental
Mesonet into a local IEM ASOS CSV (START inclusive, END exclusive, UTC dates; resumes an existing file;
:mod:`sim_bridge.wind.fetch`). ``ewr wind synth --out PATH [--hours H] [--seed S]``: the project's own
seeded synthetic wind (:mod:`sim_bridge.wind.synth`).

Prints the detected format, station, valid / skipped rows, time span, speed range, gusts, calm and
variable counts and the largest direction change between consecutive non-calm, non-variable reports.
A :class:`WindLogError` propagates; the ``ewr`` dispatcher prints it and exits 2.
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np

from sim_bridge.wind.logs import (DEFAULT_MAX_GAP_S, DEFAULT_MAX_SPEED_KT, FORMATS, format_time,
                                  read_wind_log_report)
from sim_bridge.wind.series import KNOT_M_S, WindSeries

_MAX_LISTED = 20


def _positive_seconds(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{s!r} is not a number of seconds") from None
    if not v > 0:  # also rejects NaN; 'inf' disables the gap check
        raise argparse.ArgumentTypeError(f"{s!r} must be > 0 seconds ('inf' disables the gap check)")
    return v


def _positive_knots(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{s!r} is not a number of knots") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"{s!r} must be > 0 kt ('inf' disables the plausibility limit)")
    return v


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ewr wind", description="wind-log tools")
    sub = p.add_subparsers(dest="cmd", required=True, metavar="{inspect,fetch,synth}")
    ins = sub.add_parser("inspect", help="summarise a wind log (format, rows, span, speeds, direction changes)",
                         description="what a wind log holds, before it is replayed")
    ins.add_argument("path", metavar="PATH", help="IEM ASOS CSV / asos.py tab / high-frequency METAR / plain CSV")
    ins.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    ins.add_argument("--lenient", action="store_true", help="skip malformed rows and sort out-of-order ones, "
                     "reporting them (default: the first one is an error)")
    ins.add_argument("--max-gap-s", type=_positive_seconds, default=DEFAULT_MAX_GAP_S, metavar="S",
                     help=f"largest accepted gap between reports, seconds (default {DEFAULT_MAX_GAP_S:g}; inf = any)")
    ins.add_argument("--max-speed-kt", type=_positive_knots, default=DEFAULT_MAX_SPEED_KT, metavar="KT",
                     help=f"plausibility limit of a speed or gust, knots (default {DEFAULT_MAX_SPEED_KT:g}; inf = none)")
    from sim_bridge.wind.fetch import IEM_ASOS_URL

    fe = sub.add_parser("fetch", help="download a station's ASOS observations from the Iowa Environmental Mesonet",
                        description="download STATION's ASOS wind (drct, sknt, gust) from START (inclusive) to END "
                                    "(exclusive), UTC dates YYYY-MM-DD, into an IEM ASOS CSV; an existing --out "
                                    "of the same station is resumed from its last timestamp")
    fe.add_argument("station", metavar="STATION", help="ASOS station id, e.g. EWR or KEWR")
    fe.add_argument("start", metavar="START", help="first day, YYYY-MM-DD (UTC)")
    fe.add_argument("end", metavar="END", help="day after the last, YYYY-MM-DD (UTC, exclusive)")
    fe.add_argument("--out", default=None, metavar="PATH",
                    help="output file (default iem_asos_STATION_START_END.csv in the working directory)")
    fe.add_argument("--specials", action="store_true", help="also the special reports (default: routine only)")
    fe.add_argument("--base-url", default=IEM_ASOS_URL, help=f"the asos.py service (default {IEM_ASOS_URL})")
    fe.add_argument("--timeout-s", type=_positive_seconds, default=120.0, metavar="S", help="per request")
    sy = sub.add_parser("synth", help="write the project's seeded synthetic wind log (sim_bridge/wind/synth.py)",
                        description="write a synthetic wind log: OU mean speed and direction, gust fronts, Dryden gusts")
    sy.add_argument("--out", required=True, metavar="PATH")
    sy.add_argument("--hours", type=float, default=12.0, help="duration (default 12 h)")
    sy.add_argument("--seed", type=int, default=0)
    return p


def _f(x: float, nd: int = 3) -> float | None:
    return None if not math.isfinite(float(x)) else round(float(x), nd)


def largest_direction_change(series: WindSeries) -> tuple[float, float, float, float] | None:
    """(change deg, time s, from deg, to deg) between consecutive non-calm, non-variable reports, or None."""
    keep = (~series.variable) & (series.speed_m_s > 0)
    d, t = series.dir_from_deg[keep], series.t_s[keep]
    if len(d) < 2:
        return None
    diff = np.abs(np.diff(d)) % 360.0
    diff = np.minimum(diff, 360.0 - diff)
    j = int(np.argmax(diff))
    return float(diff[j]), float(t[j + 1]), float(d[j]), float(d[j + 1])


def summarize(series: WindSeries, report) -> dict:
    """The inspect summary as a JSON-ready dict."""
    calm = int(np.sum((series.speed_m_s == 0) & ~series.variable))
    gusts = series.gust_m_s[np.isfinite(series.gust_m_s)]
    dchg = largest_direction_change(series)
    gaps = np.diff(series.t_s)
    return {
        "source": report.source,
        "format": report.format,
        "format_description": FORMATS[report.format],
        "station": series.station,
        "height_m": series.height_m,
        "rows_in_file": report.data_rows,
        "rows_valid": len(series),
        "rows_missing": report.missing,
        "rows_malformed_skipped": report.malformed,
        "duplicates_collapsed": report.duplicates_collapsed,
        "duplicates_conflicting": report.duplicates_conflicting,
        "rows_reordered": report.reordered,
        "start_utc": format_time(series.t_s[0]),
        "end_utc": format_time(series.t_s[-1]),
        "start_s": float(series.t_s[0]),
        "end_s": float(series.t_s[-1]),
        "duration_h": _f((series.t_s[-1] - series.t_s[0]) / 3600.0),
        "largest_gap_h": _f(gaps.max() / 3600.0) if len(gaps) else None,
        "speed_min_m_s": _f(series.speed_m_s.min()),
        "speed_mean_m_s": _f(series.speed_m_s.mean()),
        "speed_max_m_s": _f(series.speed_m_s.max()),
        "gust_max_m_s": _f(gusts.max()) if len(gusts) else None,
        "calm_count": calm,
        "variable_count": int(series.variable.sum()),
        "max_dir_change_deg": _f(dchg[0], 1) if dchg else None,
        "max_dir_change_utc": format_time(dchg[1]) if dchg else None,
        "max_dir_change_from_to_deg": [_f(dchg[2], 1), _f(dchg[3], 1)] if dchg else None,
        "lenient": report.lenient,
        "skipped": [{"line": s.line, "kind": s.kind, "reason": s.reason} for s in report.skipped],
    }


def _text(s: dict) -> str:
    def kt(x: float | None) -> str:
        return "none" if x is None else f"{x:.2f} m/s ({x / KNOT_M_S:.1f} kt)"

    out = [
        f"file        {s['source']}",
        f"format      {s['format']}: {s['format_description']}",
        f"station     {s['station']} (anemometer {s['height_m']:g} m)",
        f"rows        {s['rows_valid']} valid of {s['rows_in_file']} data rows; {s['rows_missing']} missing (M), "
        f"{s['rows_malformed_skipped']} malformed skipped, {s['duplicates_collapsed']} identical duplicates "
        f"collapsed, {s['duplicates_conflicting']} conflicting duplicates (later kept), "
        f"{s['rows_reordered']} reordered",
        f"span        {s['start_utc']} .. {s['end_utc']} UTC ({s['duration_h']:.1f} h; "
        f"largest gap {s['largest_gap_h'] if s['largest_gap_h'] is not None else 0:.1f} h)",
        f"speed       min {kt(s['speed_min_m_s'])}, mean {kt(s['speed_mean_m_s'])}, max {kt(s['speed_max_m_s'])}",
        f"max gust    {kt(s['gust_max_m_s'])}",
        f"calm        {s['calm_count']}",
        f"variable    {s['variable_count']}",
    ]
    if s["max_dir_change_deg"] is None:
        out.append("max dir change  none (fewer than 2 non-calm, non-variable reports)")
    else:
        a, b = s["max_dir_change_from_to_deg"]
        out.append(f"max dir change  {s['max_dir_change_deg']:.0f} deg at {s['max_dir_change_utc']} UTC "
                   f"({a:.0f} -> {b:.0f} deg from)")
    if s["skipped"]:
        out.append(f"skipped rows ({len(s['skipped'])}):")
        out += [f"  line {r['line']}: {r['kind']}: {r['reason']}" for r in s["skipped"][:_MAX_LISTED]]
        if len(s["skipped"]) > _MAX_LISTED:
            out.append(f"  ... {len(s['skipped']) - _MAX_LISTED} more (see --json)")
    return "\n".join(out)


def main(argv: list[str]) -> int:
    try:
        args = _parser().parse_args(argv)
    except SystemExit as exc:  # argparse: usage error (2) or --help (0); return it instead of exiting
        return int(exc.code) if isinstance(exc.code, int) else (0 if exc.code is None else 2)
    if args.cmd == "fetch":
        from sim_bridge.wind.fetch import fetch

        out = args.out or f"iem_asos_{args.station.upper()}_{args.start}_{args.end}.csv"
        rep = fetch(args.station, args.start, args.end, out, base_url=args.base_url, specials=args.specials,
                    timeout_s=args.timeout_s, log=lambda m: print(m, flush=True))
        res = f" (resumed after {rep['resumed_from']})" if rep["resumed_from"] else ""
        print(f"wrote {rep['rows_appended']} rows of {rep['station']} to {rep['out']} in {rep['requests']} "
              f"request(s){res}")
        return 0
    if args.cmd == "synth":
        import dataclasses

        from sim_bridge.wind.synth import SynthWindParams, synth_log

        p = synth_log(args.out, dataclasses.replace(SynthWindParams(), duration_h=args.hours), seed=args.seed)
        print(f"wrote {p}")
        return 0
    max_gap = None if math.isinf(args.max_gap_s) else args.max_gap_s
    max_speed = None if math.isinf(args.max_speed_kt) else args.max_speed_kt * KNOT_M_S
    series, report = read_wind_log_report(args.path, lenient=args.lenient, max_gap_s=max_gap,
                                          max_speed_m_s=max_speed)
    summary = summarize(series, report)
    print(json.dumps(summary, allow_nan=False) if args.json else _text(summary))
    return 0
