"""The operations climate: where in a year of hourly observations a trial starts (``[climate]``).

Rules (``configs/climate.toml`` documents the keys):

- **Gaps.** Consecutive valid reports more than ``max_gap_s`` apart (missing hours, ``M`` rows the reader
  drops) form a long gap. A trial's window ``[t0, t0 + H]`` (H = the mission horizon in log seconds, as
  for every campaign: ``[wind] speedup`` x max(``horizon_h``, the truck's tour + 30 min)) must lie inside
  the log and overlap no long gap: a trial never starts on or flies through one. Shorter gaps are bridged
  by the field's linear interpolation of the mean vector between the two reports around them; nothing is
  invented. A year is never refused for a gap (set ``[wind] max_gap_s`` large).
- **Daylight operating hours.** ``daylight = "sun"``: t0 lies between sunrise and sunset at the station
  (NOAA's solar-position approximation with the standard -0.833 deg refraction-corrected horizon, from the
  station's latitude and longitude in ``stations`` and the date); ``"fixed"``: between
  ``fixed_hours_utc[0]`` and ``[1]`` UTC each day; ``"any"``: any time.
- **The draw.** A day uniform over the log's days, then t0 uniform within that day's operating hours;
  rejected and drawn again (up to ``draws`` times, from the trial's own seeded generator) while the window
  breaks the gap rule. The draw is a pure function of the trial's world seeds: every method and budget of
  a trial flies the same start.
- **Seasons**: meteorological, by the start's UTC month: DJF, MAM, JJA, SON (flipped south of the equator).

The mission then replays the hourly mean in physical time from t0, with the field's profile law,
Dryden turbulence and discrete gusts on top (configs/sim.toml), as every campaign trial.
"""

from __future__ import annotations

import datetime as dt
import math

import numpy as np

from agent.core.errors import ConfigError

DAY_S = 86_400.0
SEASONS = ("DJF", "MAM", "JJA", "SON")


def sun_times_utc_s(day_start_s: float, lat_deg: float, lon_deg: float) -> tuple[float, float]:
    """(sunrise, sunset) in UTC POSIX seconds for the UTC day starting at ``day_start_s`` (NOAA General
    Solar Position approximation; lon east-positive). Polar day: (day start, day end); polar night: (x, x)."""
    d = dt.datetime.fromtimestamp(day_start_s, tz=dt.timezone.utc)
    n = d.timetuple().tm_yday
    days = 366 if (d.year % 4 == 0 and (d.year % 100 != 0 or d.year % 400 == 0)) else 365
    g = 2.0 * math.pi / days * (n - 1)                       # fractional year at noon-ish (hour term dropped)
    eqt = 229.18 * (0.000075 + 0.001868 * math.cos(g) - 0.032077 * math.sin(g) - 0.014615 * math.cos(2 * g)
                    - 0.040849 * math.sin(2 * g))           # equation of time, minutes
    decl = (0.006918 - 0.399912 * math.cos(g) + 0.070257 * math.sin(g) - 0.006758 * math.cos(2 * g)
            + 0.000907 * math.sin(2 * g) - 0.002697 * math.cos(3 * g) + 0.00148 * math.sin(3 * g))
    lat = math.radians(lat_deg)
    c = math.cos(math.radians(90.833)) / (math.cos(lat) * math.cos(decl)) - math.tan(lat) * math.tan(decl)
    if c <= -1.0:
        return day_start_s, day_start_s + DAY_S               # polar day
    if c >= 1.0:
        noon = day_start_s + 60.0 * (720.0 - 4.0 * lon_deg - eqt)
        return noon, noon                                     # polar night: no operating hours
    ha = math.degrees(math.acos(c))
    rise = 720.0 - 4.0 * (lon_deg + ha) - eqt
    sset = 720.0 - 4.0 * (lon_deg - ha) - eqt
    return day_start_s + 60.0 * rise, day_start_s + 60.0 * sset


def season_of(t_s: float, lat_deg: float | None = None) -> str:
    """Meteorological season of a UTC time (DJF, MAM, JJA, SON; south of the equator shifted by two)."""
    m = dt.datetime.fromtimestamp(t_s, tz=dt.timezone.utc).month
    k = (m % 12) // 3
    if lat_deg is not None and lat_deg < 0:
        k = (k + 2) % 4
    return SEASONS[k]


def long_gaps(t_s: np.ndarray, max_gap_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(starts, ends) of the gaps between consecutive reports longer than ``max_gap_s``."""
    t = np.asarray(t_s, dtype=float)
    if t.size < 2:
        return np.empty(0), np.empty(0)
    j = np.flatnonzero(np.diff(t) > max_gap_s)
    return t[j], t[j + 1]


def window_ok(t0: float, horizon_s: float, t_first: float, t_last: float, gaps) -> bool:
    """The gap rule: ``[t0, t0 + horizon_s]`` inside the log and overlapping no long gap."""
    if t0 < t_first or t0 + horizon_s > t_last:
        return False
    a, b = gaps
    return not bool(np.any((t0 < b) & (t0 + horizon_s > a)))


def operating_hours(day_start_s: float, cp, lat_lon: tuple[float, float] | None) -> tuple[float, float]:
    """[open, close) of a UTC day's operating hours under ``cp.daylight``."""
    if cp.daylight == "any":
        return day_start_s, day_start_s + DAY_S
    if cp.daylight == "fixed":
        h0, h1 = cp.fixed_hours_utc
        return day_start_s + 3600.0 * h0, day_start_s + 3600.0 * h1
    return sun_times_utc_s(day_start_s, *lat_lon)


def draw_start_s(series, horizon_s: float, cp, lat_lon: tuple[float, float] | None,
                 rng: np.random.Generator) -> float:
    """A trial's start (UTC s) by the module's rules; ConfigError if ``cp.draws`` draws find none."""
    t = np.asarray(series.t_s, dtype=float)
    t_first, t_last = float(t[0]), float(t[-1])
    gaps = long_gaps(t, cp.max_gap_s)
    d0 = math.floor(t_first / DAY_S) * DAY_S
    n_days = int(math.floor(t_last / DAY_S) * DAY_S - d0) // int(DAY_S) + 1
    for _ in range(cp.draws):
        day = d0 + DAY_S * int(rng.integers(n_days))
        lo, hi = operating_hours(day, cp, lat_lon)
        u = float(rng.random())
        if hi <= lo:
            continue
        t0 = lo + u * (hi - lo)
        if window_ok(t0, horizon_s, t_first, t_last, gaps):
            return t0
    raise ConfigError(f"[climate]: no start in {cp.draws} draws for {series.source} ({series.station}): no "
                      f"{horizon_s / 3600:.1f} h window in operating hours ({cp.daylight}) free of gaps over "
                      f"max_gap_s = {cp.max_gap_s:g} s")


def latlon_in_log(path: str) -> tuple[float, float] | None:
    """(lat, lon) from a log's own ``lat``/``lon`` columns (IEM ``latlon=yes``, as ``ewr wind fetch`` writes),
    taken from its first data row; None when it has none."""
    try:
        with open(path, encoding="utf-8") as fh:
            header = None
            for ln in fh:
                s = ln.strip()
                if not s or s.startswith("#"):
                    continue
                delim = "\t" if "\t" in s else ","
                f = [c.strip().lower() for c in s.split(delim)]
                if header is None:
                    if "lat" not in f or "lon" not in f:
                        return None
                    header = (f.index("lat"), f.index("lon"), delim)
                    continue
                vals = s.split(header[2])
                return float(vals[header[0]]), float(vals[header[1]])
    except (OSError, ValueError, IndexError):
        return None
    return None


def station_lat_lon(cp, station: str, source: str = "") -> tuple[float, float] | None:
    """A station's (lat, lon): from ``[climate] stations``, else from the log's own lat/lon columns; a
    ConfigError when daylight = "sun" needs them and neither has them."""
    for sid, lat, lon in cp.stations:
        if sid == station:
            return float(lat), float(lon)
    ll = latlon_in_log(source) if source else None
    if ll is not None:
        return ll
    if cp.daylight == "sun":
        raise ConfigError(f"[climate] stations: no latitude and longitude for station {station!r} of {source} "
                          f"(daylight = \"sun\" needs them: add [\"{station}\", LAT, LON], or fetch the log with "
                          f"`ewr wind fetch`, which writes them); known: {[s[0] for s in cp.stations]}")
    return None
