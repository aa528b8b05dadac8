"""Wind-log readers: every supported surface-wind log -> one validated :class:`WindSeries`.

Formats, sniffed from the header line (after any leading ``#`` lines such as IEM's ``#DEBUG`` preamble):

``iem_asos_csv``  IEM ASOS download, comma-separated, header names may be space-padded
                  (``station,valid, tmpc , dwpc , drct , sknt , mslp , p01m``). Needs ``station valid drct
                  sknt``; ``gust`` and ``metar`` are used when present.
``iem_asos_tab``  raw IEM ``asos.py`` response: ``#DEBUG`` lines, then tab-separated full variable set
                  (``... drct sknt ... gust ... metar ...``). Same columns as above.
``iem_hfmetar``   IEM high-frequency (1/5-minute) METAR: tab-separated ``station valid metar``; the wind is
                  the METAR wind group ``dddff[Ggg]KT`` (also ``VRBffKT``, calm ``00000KT``, ``MPS``/``KMH``
                  units, ``P99``-style "more than"), taken from the body before ``RMK``.
``plain_csv``     hand-written, comma-separated, one header line::

                      # station: MYFIELD        (optional; default: file stem)
                      # height_m: 10            (optional anemometer height, default 10)
                      time_utc,speed_m_s,dir_from_deg,gust_m_s
                      2024-03-01T00:00:00Z,3.1,270,5.0
                      2024-03-01T00:10,0,0,
                      2024-03-01T00:20:00+00:00,1.2,VRB,

                  ``time_utc`` is ISO-8601 (``T`` or space; naive = UTC, ``Z`` or ``+hh:mm`` offsets
                  applied); ``dir_from_deg`` is the FROM direction or ``VRB``; ``gust_m_s`` is optional
                  (column or value; empty or ``M`` = none). Speed or direction empty or ``M`` = missing.

Conventions (``shared/data/wind/README.md``): ``drct`` is the direction the wind blows FROM, degrees true,
360 -> 0; ``sknt``/``gust`` are knots, 1 kt = ``KNOT_M_S`` m/s. Times are UTC POSIX seconds (the IEM
storm files carry no zone; IEM exports are UTC). Calm: speed 0, direction 0. ``VRB``: ``variable`` True,
direction NaN, speed kept. ``M`` = missing: a row with missing speed or direction is dropped and counted
("missing", not an error; in the ASOS formats the row's METAR wind group is used first when present,
which recovers the ``VRB`` rows IEM writes as ``drct M``); a missing gust is NaN.

Row handling: strict (default) raises :class:`WindLogError` naming file, line, column and expectation
(``wind.csv line 41: sknt 'x' is not a number ...``) on any malformed row, an out-of-order timestamp, an
empty file, a missing header or a truncated last row. ``lenient=True`` skips malformed rows and sorts
out-of-order ones, reporting both (:func:`read_wind_log_report`). In both modes: rows identical in wind
for the same time collapse silently; conflicting duplicates keep the later row (a SPECI and a METAR in the
same minute) and are counted; a gap longer than ``max_gap_s`` between consecutive valid reports is an
error (``None`` disables the check). Shorter gaps are the consumer's: :func:`resample` interpolates.

Plausibility: a speed or gust above ``max_speed_m_s`` (default ``DEFAULT_MAX_SPEED_KT`` = 100 kt, 51.4 m/s:
at a routine 10 m station mast a report above that is almost surely a typo or a unit error; the highest
gust ever measured, 220 kt, was a tropical cyclone's, so raise the limit for such a site) is a malformed row (strict: an error naming file and line,
``wind.csv line 41: sknt 150 kt is above the plausibility limit of 100 kt ...``; lenient: skipped and
reported). ``None`` disables it.

Memory: files are streamed line by line (never read whole) and the valid rows kept in typed arrays
(41 bytes a row until the final :class:`WindSeries`); sorting, duplicate and gap checks are vectorized.

References: IEM ASOS download service, https://mesonet.agron.iastate.edu/request/download.phtml
(``cgi-bin/request/asos.py``); METAR wind group: WMO-No. 306 Manual on Codes, FM 15, and
NOAA/OFCM FMH-1 ch. 12.
"""

from __future__ import annotations

import array
import calendar
import dataclasses
import datetime as _dt
import math
import re
from pathlib import Path

import numpy as np

from agent.core.errors import InputError, WindLogError
from sim_bridge.wind.series import KNOT_M_S, WindSeries

__all__ = [
    "FORMATS", "SkippedRow", "WindLogReport", "read_wind_log", "read_wind_log_report", "read_wind_text",
    "read_wind_text_report", "resample", "format_time", "DEFAULT_MAX_SPEED_KT", "DEFAULT_MAX_SPEED_M_S",
]

DEFAULT_MAX_GAP_S = 3 * 3600.0
DEFAULT_MAX_SPEED_KT = 100.0
DEFAULT_MAX_SPEED_M_S = DEFAULT_MAX_SPEED_KT * KNOT_M_S   # plausibility limit of a surface wind or gust (51.4 m/s)

FORMATS: dict[str, str] = {
    "iem_asos_csv": "IEM ASOS CSV (comma-separated)",
    "iem_asos_tab": "IEM asos.py raw response (tab-separated)",
    "iem_hfmetar": "IEM high-frequency METAR (tab-separated, wind from METAR text)",
    "plain_csv": "plain CSV (time_utc,speed_m_s,dir_from_deg[,gust_m_s])",
}

_PLAIN_REQUIRED = ("time_utc", "speed_m_s", "dir_from_deg")
_PLAIN_OPTIONAL = ("gust_m_s",)
_ASOS_REQUIRED = ("station", "valid", "drct", "sknt")
_MISSING = ("M", "")

_TIME_RE = re.compile(
    r"^(\d{4})-(\d{2})-(\d{2})[ T](\d{2}):(\d{2})(?::(\d{2})(\.\d+)?)?\s*(Z|[+-]\d{2}:?\d{2})?$")
_WIND_RE = re.compile(r"^(?P<dir>\d{3}|VRB)(?P<spd>P?\d{2,3})(?:G(?P<gust>P?\d{2,3}))?(?P<unit>KT|MPS|KMH)$")
_WIND_MISSING_RE = re.compile(r"^(?:\d{3}|VRB|/{3})/{2,3}(?:G/{2,3})?(?:KT|MPS|KMH)$")
_UNIT_M_S = {"KT": KNOT_M_S, "MPS": 1.0, "KMH": 1.0 / 3.6}


@dataclasses.dataclass(frozen=True)
class SkippedRow:
    line: int       # 1-based physical line in the file
    kind: str       # "missing" | "malformed" | "duplicate" (conflicting; this earlier row was dropped)
    reason: str


@dataclasses.dataclass(frozen=True)
class WindLogReport:
    source: str
    format: str             # a key of FORMATS
    station: str
    data_rows: int          # non-blank, non-comment lines after the header
    skipped: tuple[SkippedRow, ...]
    duplicates_collapsed: int   # identical same-time rows merged silently
    reordered: int          # rows that came earlier in time than a previous row (lenient only; sorted)
    lenient: bool

    def count(self, kind: str) -> int:
        return sum(1 for s in self.skipped if s.kind == kind)

    @property
    def missing(self) -> int:
        return self.count("missing")

    @property
    def malformed(self) -> int:
        return self.count("malformed")

    @property
    def duplicates_conflicting(self) -> int:
        return self.count("duplicate")


class _RowError(Exception):
    """A malformed row: ``message`` names column and expectation."""


class _RowMissing(Exception):
    """A row without usable speed or direction (``M``): dropped and counted, not an error."""


@dataclasses.dataclass
class _Obs:
    line: int
    t: float
    speed: float
    dir: float
    gust: float
    variable: bool

    def same_wind(self, other: _Obs) -> bool:
        def eq(a: float, b: float) -> bool:
            return (math.isnan(a) and math.isnan(b)) or a == b
        return (self.variable == other.variable and eq(self.speed, other.speed) and eq(self.dir, other.dir)
                and eq(self.gust, other.gust))


# ----------------------------------------------------------------------------- field parsers

def format_time(t_s: float) -> str:
    """UTC ``YYYY-MM-DD HH:MM`` (``:SS`` when not whole minutes) for messages and reports."""
    d = _dt.datetime.fromtimestamp(float(t_s), tz=_dt.timezone.utc)
    return d.strftime("%Y-%m-%d %H:%M:%S" if d.second or d.microsecond else "%Y-%m-%d %H:%M")


def _parse_time(col: str, s: str) -> float:
    m = _TIME_RE.match(s.strip())
    expected = "expected ISO-8601 'YYYY-MM-DD HH:MM[:SS]', UTC"
    if not m:
        raise _RowError(f"{col} {s!r} is not a timestamp ({expected})")
    y, mo, d, h, mi = (int(m.group(i)) for i in range(1, 6))
    sec = int(m.group(6) or 0)
    try:
        _dt.datetime(y, mo, d, h, mi, sec)
    except ValueError as exc:
        raise _RowError(f"{col} {s!r} is not a valid date/time ({exc}; {expected})") from None
    t = float(calendar.timegm((y, mo, d, h, mi, sec, 0, 0, 0))) + float(m.group(7) or 0.0)
    tz = m.group(8)
    if tz and tz != "Z":
        sign = 1 if tz[0] == "+" else -1
        digits = tz[1:].replace(":", "")
        hh, mm = int(digits[:2]), int(digits[2:])
        if hh > 23 or mm > 59:
            raise _RowError(f"{col} {s!r} has an invalid UTC offset {tz!r} ({expected})")
        t -= sign * (hh * 3600 + mm * 60)
    return t


def _parse_number(col: str, s: str, unit: str) -> float:
    v = s.strip()
    try:
        x = float(v)
    except ValueError:
        raise _RowError(f"{col} {v!r} is not a number (expected {unit}, or M for missing)") from None
    if not math.isfinite(x):
        raise _RowError(f"{col} {v!r} is not a finite number (expected {unit}, or M for missing)")
    return x


def _check_speed(col: str, x: float, unit: str) -> float:
    if x < 0:
        raise _RowError(f"{col} {x:g} is negative (expected a speed >= 0 {unit})")
    return x


def _check_dir(col: str, x: float) -> float:
    if not 0.0 <= x <= 360.0:
        raise _RowError(f"{col} {x:g} is outside [0, 360] (expected degrees true the wind blows FROM)")
    return 0.0 if x == 360.0 else x


def _metar_wind(text: str) -> tuple[float, float, float, bool]:
    """(speed m/s, dir_from deg or NaN, gust m/s or NaN, variable) from a METAR's body (before RMK)."""
    body = text.split()
    if "RMK" in body:                          # remarks may repeat a wind group (e.g. 'VRB06KT')
        body = body[:body.index("RMK")]
    for tok in body[1:]:                       # body[0] is the station id
        if not tok.endswith(("KT", "MPS", "KMH")) or tok.startswith("WS"):
            continue
        m = _WIND_RE.match(tok)
        if not m:
            if _WIND_MISSING_RE.match(tok):
                raise _RowMissing(f"metar wind group {tok!r} is missing (slashes)")
            raise _RowError(f"metar wind group {tok!r} is malformed "
                            "(expected dddffKT, dddffGggKT, VRBffKT or 00000KT; MPS/KMH units)")
        k = _UNIT_M_S[m.group("unit")]

        def val(s: str) -> float:              # 'P99' = more than 99: take the next unit up
            return float(int(s[1:]) + 1) if s.startswith("P") else float(int(s))

        speed = val(m.group("spd")) * k
        gust = val(m.group("gust")) * k if m.group("gust") else math.nan
        if m.group("dir") == "VRB":
            return speed, math.nan, gust, True
        return speed, _check_dir("metar direction", float(m.group("dir"))), gust, False
    raise _RowMissing("metar has no wind group")


# ----------------------------------------------------------------------------- row parsers

class _Parser:
    fmt: str
    columns: list[str]
    delim: str
    speed_col = "speed"          # names in plausibility messages
    gust_col = "gust"
    in_knots = True              # the log's own unit

    def implausible(self, is_speed: bool, v_m_s: float, limit_m_s: float) -> str:
        """The message for a speed or gust above the plausibility limit, in the log's unit first."""
        col = self.speed_col if is_speed else self.gust_col
        kt, lim_kt = v_m_s / KNOT_M_S, limit_m_s / KNOT_M_S
        if self.in_knots:
            return (f"{col} {kt:g} kt is above the plausibility limit of {lim_kt:g} kt ({limit_m_s:.1f} m/s; "
                    "max_speed_m_s): not a surface wind")
        return (f"{col} {v_m_s:g} m/s is above the plausibility limit of {limit_m_s:.1f} m/s ({lim_kt:g} kt; "
                "max_speed_m_s): not a surface wind")

    def __init__(self, fmt: str, columns: list[str], delim: str):
        self.fmt, self.columns, self.delim = fmt, columns, delim
        self.idx = {c: i for i, c in enumerate(columns)}
        self.station: str | None = None

    def station_of(self, fields: list[str]) -> None:
        st = fields[self.idx["station"]].strip()
        if not st:
            raise _RowError("station is empty (expected the station id)")
        if self.station is None:
            self.station = st
        elif st != self.station:
            raise _RowError(f"station {st!r} differs from {self.station!r} (expected one station per log)")

    def parse(self, fields: list[str]) -> tuple[float, float, float, float, bool]:
        raise NotImplementedError


class _AsosParser(_Parser):
    speed_col, gust_col = "sknt", "gust"

    def parse(self, fields):
        self.station_of(fields)
        t = _parse_time("valid", fields[self.idx["valid"]])
        d_s = fields[self.idx["drct"]].strip()
        s_s = fields[self.idx["sknt"]].strip()
        g_s = fields[self.idx["gust"]].strip() if "gust" in self.idx else "M"
        d = None if d_s in _MISSING else _check_dir("drct", _parse_number("drct", d_s, "degrees 0-360"))
        s = None if s_s in _MISSING else _check_speed("sknt", _parse_number("sknt", s_s, "knots"), "kt")
        g = math.nan if g_s in _MISSING else _check_speed("gust", _parse_number("gust", g_s, "knots"), "kt") * KNOT_M_S
        if d is None or s is None:
            missing = "drct" if d is None else "sknt"
            if "metar" in self.idx:
                try:
                    return (t, *_metar_wind(fields[self.idx["metar"]]))
                except (_RowMissing, _RowError):
                    pass
            raise _RowMissing(f"{missing} is M (missing)")
        s *= KNOT_M_S
        return t, s, (0.0 if s == 0.0 else d), g, False


class _MetarParser(_Parser):
    speed_col, gust_col = "metar wind speed", "metar gust"

    def parse(self, fields):
        self.station_of(fields)
        t = _parse_time("valid", fields[self.idx["valid"]])
        speed, d, g, var = _metar_wind(fields[self.idx["metar"]])
        return t, speed, (0.0 if speed == 0.0 and not var else d), g, var


class _PlainParser(_Parser):
    speed_col, gust_col = "speed_m_s", "gust_m_s"
    in_knots = False

    def parse(self, fields):
        t = _parse_time("time_utc", fields[self.idx["time_utc"]])
        s_s = fields[self.idx["speed_m_s"]].strip()
        d_s = fields[self.idx["dir_from_deg"]].strip()
        g_s = fields[self.idx["gust_m_s"]].strip() if "gust_m_s" in self.idx else ""
        s = None if s_s in _MISSING else _check_speed("speed_m_s", _parse_number("speed_m_s", s_s, "m/s"), "m/s")
        var = d_s.upper() == "VRB"
        d = (math.nan if var else None if d_s in _MISSING
             else _check_dir("dir_from_deg", _parse_number("dir_from_deg", d_s, "degrees 0-360 or VRB")))
        g = math.nan if g_s in _MISSING else _check_speed("gust_m_s", _parse_number("gust_m_s", g_s, "m/s"), "m/s")
        if s is None:
            raise _RowMissing("speed_m_s is missing")
        if d is None:
            raise _RowMissing("dir_from_deg is missing")
        return t, s, (0.0 if s == 0.0 and not var else d), g, var


_EXPECTED_HEADER = ("expected an IEM header such as 'station,valid,...,drct,sknt,...' (comma or tab), "
                    "'station<TAB>valid<TAB>metar', or 'time_utc,speed_m_s,dir_from_deg[,gust_m_s]'")


def _sniff(header: str, where: str) -> _Parser:
    if "\t" in header:
        delim = "\t"
    elif "," in header:
        delim = ","
    else:
        other = next((c for c in ";| " if c in header.strip()), None)
        hint = f" (found {other!r}: wrong delimiter?)" if other else ""
        raise WindLogError(f"{where}: header {header[:80]!r} is not comma- or tab-separated{hint}; {_EXPECTED_HEADER}")
    cols = [c.strip().lower() for c in header.split(delim)]
    names = set(cols)
    if all(c in names for c in _ASOS_REQUIRED):
        return _AsosParser("iem_asos_tab" if delim == "\t" else "iem_asos_csv", cols, delim)
    if {"station", "valid", "metar"} <= names:
        return _MetarParser("iem_hfmetar", cols, delim)
    if all(c in names for c in _PLAIN_REQUIRED):
        unknown = [c for c in cols if c not in _PLAIN_REQUIRED + _PLAIN_OPTIONAL]
        if delim != ",":
            raise WindLogError(f"{where}: plain wind CSV must be comma-separated, this header is tab-separated")
        if unknown:
            raise WindLogError(f"{where}: unknown column(s) {', '.join(map(repr, unknown))} in plain wind CSV "
                               f"(expected time_utc,speed_m_s,dir_from_deg[,gust_m_s])")
        return _PlainParser("plain_csv", cols, delim)
    known = {"station", "valid", "drct", "sknt", "metar", *_PLAIN_REQUIRED}
    if not names & known:
        raise WindLogError(f"{where}: no header row (got {header[:80]!r}); {_EXPECTED_HEADER}")
    want = (_ASOS_REQUIRED if names & {"station", "valid", "drct", "sknt"} else _PLAIN_REQUIRED)
    lacking = [c for c in want if c not in names]
    raise WindLogError(f"{where}: header lacks column(s) {', '.join(lacking)}; {_EXPECTED_HEADER}")


# ----------------------------------------------------------------------------- driver

class _Lines:
    """Numbered lines of a log, one at a time, with one line of lookahead (is this the last one? did it
    end with a newline?). ``\n`` separates lines, a trailing ``\r`` is dropped, a leading BOM too."""

    def __init__(self, chunks, src: str, decode: bool):
        self._it = iter(chunks)
        self._src = src
        self._decode = decode
        self._offset = 0
        self._lineno = 0
        self._next = self._read()

    def _read(self):
        raw = next(self._it, None)
        if raw is None:
            return None
        self._lineno += 1
        if self._decode:
            try:
                text = raw.decode("utf-8")
            except UnicodeDecodeError as exc:
                raise WindLogError(f"{self._src} line {self._lineno}: not UTF-8 text (byte offset "
                                   f"{self._offset + exc.start}); expected a text wind log") from None
            self._offset += len(raw)
        else:
            text = raw
        if self._lineno == 1 and text.startswith("\ufeff"):
            text = text[1:]
        nl = text.endswith("\n")
        if nl:
            text = text[:-1]
        if text.endswith("\r"):
            text = text[:-1]
        return self._lineno, text, nl

    def __iter__(self):
        return self

    def __next__(self) -> tuple[int, str, bool, bool]:
        """(line number, text, is the last line, ends with a newline)."""
        cur = self._next
        if cur is None:
            raise StopIteration
        self._next = self._read()
        lineno, text, nl = cur
        return lineno, text, self._next is None, nl


def _text_chunks(text: str):
    """Lines of an in-memory text, each with its newline (like iterating a file)."""
    start = 0
    n = len(text)
    while start < n:
        i = text.find("\n", start)
        if i < 0:
            yield text[start:]
            return
        yield text[start:i + 1]
        start = i + 1


class _Columns:
    """The valid reports, kept compact while streaming: typed arrays, 41 bytes per row."""

    def __init__(self):
        self.line = array.array("q")
        self.t = array.array("d")
        self.speed = array.array("d")
        self.dir = array.array("d")
        self.gust = array.array("d")
        self.variable = array.array("b")

    def append(self, line: int, t: float, speed: float, d: float, gust: float, var: bool) -> None:
        self.line.append(line)
        self.t.append(t)
        self.speed.append(speed)
        self.dir.append(d)
        self.gust.append(gust)
        self.variable.append(var)

    def __len__(self) -> int:
        return len(self.t)

    def arrays(self) -> dict[str, np.ndarray]:
        """numpy views of the buffers (no copy; the arrays keep them alive)."""
        return {"line": np.frombuffer(self.line, dtype=np.int64),
                "t": np.frombuffer(self.t, dtype=np.float64),
                "speed": np.frombuffer(self.speed, dtype=np.float64),
                "dir": np.frombuffer(self.dir, dtype=np.float64),
                "gust": np.frombuffer(self.gust, dtype=np.float64),
                "variable": np.frombuffer(self.variable, dtype=np.int8).view(bool)}


def _check_limit(max_speed_m_s: float | None) -> float:
    if max_speed_m_s is None:
        return math.inf
    if not (isinstance(max_speed_m_s, (int, float)) and max_speed_m_s > 0 and not math.isnan(max_speed_m_s)):
        raise InputError(f"max_speed_m_s must be > 0 or None, got {max_speed_m_s!r}")
    return float(max_speed_m_s)


def _parse_lines(lines: _Lines, src: str, *, lenient: bool, max_gap_s: float | None,
                 max_speed_m_s: float | None) -> tuple[WindSeries, WindLogReport]:
    """The reader proper, one line at a time (see the module docstring)."""
    if max_gap_s is not None and not max_gap_s > 0:
        raise InputError(f"max_gap_s must be > 0 or None, got {max_gap_s!r}")
    limit = _check_limit(max_speed_m_s)
    meta: dict[str, str] = {}
    header = None
    seen_text = False
    n_lines = 0
    for lineno, ln, _last, _nl in lines:
        n_lines = lineno
        if ln.strip():
            seen_text = True
        if not ln.strip() or ln.lstrip().startswith("#"):
            m = re.match(r"^#\s*(station|height_m)\s*:\s*(\S+)\s*$", ln.strip())
            if m:
                meta[m.group(1)] = m.group(2)
            continue
        header = (lineno, ln)
        break
    if not seen_text:
        raise WindLogError(f"{src} line 1: file is empty; {_EXPECTED_HEADER}")
    if header is None:
        raise WindLogError(f"{src} line {n_lines + 1}: no header after {n_lines} comment line(s); {_EXPECTED_HEADER}")
    hline, htext = header
    parser = _sniff(htext, f"{src} line {hline}")
    ncol = len(parser.columns)
    sep = "tab" if parser.delim == "\t" else "comma"
    delim = parser.delim

    cols = _Columns()
    skipped: list[SkippedRow] = []
    data_rows = 0
    for lineno, ln, last, nl in lines:
        if not ln.strip() or ln.lstrip().startswith("#"):
            continue
        data_rows += 1
        fields = ln.split(delim)
        try:
            if len(fields) != ncol:
                if last and not nl and len(fields) < ncol:
                    raise _RowError(f"truncated last row: {len(fields)} of {ncol} {sep}-separated columns "
                                    "and no final newline")
                other = next((c for c in "\t,;|" if c != delim and c in ln), None)
                hint = f" (the row contains {other!r}: wrong delimiter?)" if other and len(fields) < ncol else ""
                raise _RowError(f"expected {ncol} {sep}-separated columns ({', '.join(parser.columns)}), "
                                f"got {len(fields)}{hint}")
            t, sp, d, g, var = parser.parse(fields)
            if sp > limit or g > limit:                  # NaN gust compares False
                raise _RowError(parser.implausible(sp > limit, sp if sp > limit else g, limit))
        except _RowMissing as exc:
            skipped.append(SkippedRow(lineno, "missing", str(exc)))
            continue
        except _RowError as exc:
            msg = str(exc)
            if last and not nl and not msg.startswith("truncated"):
                msg += " (last row has no final newline: truncated?)"
            if not lenient:
                raise WindLogError(f"{src} line {lineno}: {msg}") from None
            skipped.append(SkippedRow(lineno, "malformed", msg))
            continue
        cols.append(lineno, t, sp, d, g, var)

    if data_rows == 0:
        raise WindLogError(f"{src} line {hline}: header only, no data rows after it")

    a = cols.arrays()
    del cols
    t_all = a["t"]
    # order: strict refuses time going backwards; lenient sorts (stable: file order breaks ties)
    reordered = 0
    if len(t_all) > 1:
        running = np.maximum.accumulate(t_all)
        back = t_all[1:] < running[:-1]
        if back.any():
            if not lenient:
                j = int(np.argmax(back)) + 1
                raise WindLogError(
                    f"{src} line {a['line'][j]}: time {format_time(t_all[j])} is earlier than line "
                    f"{a['line'][j - 1]} ({format_time(t_all[j - 1])}); timestamps must increase "
                    "(lenient mode sorts them)")
            reordered = int(back.sum())
            order = np.argsort(t_all, kind="stable")
            a = {k: v[order] for k, v in a.items()}
            t_all = a["t"]

    # duplicates: identical collapse silently, conflicting keep the later row
    collapsed = 0
    if len(t_all) > 1:
        same_t = t_all[1:] == t_all[:-1]
        if same_t.any():
            def eq(x):
                return (x[1:] == x[:-1]) | (np.isnan(x[1:]) & np.isnan(x[:-1]))
            same_w = (a["variable"][1:] == a["variable"][:-1]) & eq(a["speed"]) & eq(a["dir"]) & eq(a["gust"])
            collapsed = int(np.sum(same_t & same_w))
            for j in np.flatnonzero(same_t & ~same_w):
                skipped.append(SkippedRow(int(a["line"][j]), "duplicate",
                                          f"same time {format_time(t_all[j + 1])} as line {a['line'][j + 1]} "
                                          "with different wind; kept the later row"))
            keep = np.concatenate((~same_t, [True]))
            a = {k: v[keep] for k, v in a.items()}
            t_all = a["t"]

    if not len(t_all):
        raise WindLogError(f"{src}: no valid wind reports in {data_rows} data row(s) "
                           f"({len(skipped)} skipped, e.g. line {skipped[0].line}: {skipped[0].reason})")

    if max_gap_s is not None and len(t_all) > 1:
        dt = np.diff(t_all)
        j = int(np.argmax(dt))
        if dt[j] > max_gap_s:
            la, lb = a["line"][j], a["line"][j + 1]
            raise WindLogError(
                f"{src} line {lb}: gap of {dt[j] / 3600:.1f} h between line {la} ({format_time(t_all[j])}) "
                f"and line {lb} ({format_time(t_all[j + 1])}) exceeds max_gap_s = {max_gap_s:g} s "
                f"({max_gap_s / 3600:.1f} h); raise max_gap_s (--max-gap-s) to accept it")

    station = parser.station or meta.get("station") or (Path(src).stem if src and not src.startswith("<") else "unknown")
    height = 10.0
    if "height_m" in meta:
        try:
            height = float(meta["height_m"])
        except ValueError:
            height = math.nan
        if not (math.isfinite(height) and height > 0):
            raise WindLogError(f"{src}: '# height_m: {meta['height_m']}' is not a positive number of metres")
    series = WindSeries(station=station, source=src, t_s=t_all, speed_m_s=a["speed"], dir_from_deg=a["dir"],
                        gust_m_s=a["gust"], variable=a["variable"], height_m=height)
    skipped.sort(key=lambda r: r.line)
    report = WindLogReport(source=src, format=parser.fmt, station=station, data_rows=data_rows,
                           skipped=tuple(skipped), duplicates_collapsed=collapsed, reordered=reordered,
                           lenient=lenient)
    return series, report


def read_wind_text_report(text: str, source: str = "<text>", *, lenient: bool = False,
                          max_gap_s: float | None = DEFAULT_MAX_GAP_S,
                          max_speed_m_s: float | None = DEFAULT_MAX_SPEED_M_S) -> tuple[WindSeries, WindLogReport]:
    """Parse a wind log given as text; ``source`` names it in messages. Returns (series, report)."""
    src = str(source)
    return _parse_lines(_Lines(_text_chunks(text), src, decode=False), src, lenient=lenient, max_gap_s=max_gap_s,
                        max_speed_m_s=max_speed_m_s)


def read_wind_text(text: str, source: str = "<text>", *, lenient: bool = False,
                   max_gap_s: float | None = DEFAULT_MAX_GAP_S,
                   max_speed_m_s: float | None = DEFAULT_MAX_SPEED_M_S) -> WindSeries:
    return read_wind_text_report(text, source, lenient=lenient, max_gap_s=max_gap_s, max_speed_m_s=max_speed_m_s)[0]


def read_wind_log_report(path: str | Path, *, lenient: bool = False,
                         max_gap_s: float | None = DEFAULT_MAX_GAP_S,
                         max_speed_m_s: float | None = DEFAULT_MAX_SPEED_M_S) -> tuple[WindSeries, WindLogReport]:
    """Read any supported wind log (format sniffed), streaming it line by line; returns (series, report)."""
    p = Path(path)
    try:
        fh = p.open("rb")
    except FileNotFoundError:
        raise WindLogError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise WindLogError(f"{path}: is a directory, expected a wind log file") from None
    except OSError as exc:
        raise WindLogError(f"{path}: cannot read ({exc.strerror or exc})") from None
    try:
        with fh:
            return _parse_lines(_Lines(fh, str(path), decode=True), str(path), lenient=lenient,
                                max_gap_s=max_gap_s, max_speed_m_s=max_speed_m_s)
    except IsADirectoryError:
        raise WindLogError(f"{path}: is a directory, expected a wind log file") from None
    except OSError as exc:
        raise WindLogError(f"{path}: cannot read ({exc.strerror or exc})") from None


def read_wind_log(path: str | Path, *, lenient: bool = False,
                  max_gap_s: float | None = DEFAULT_MAX_GAP_S,
                  max_speed_m_s: float | None = DEFAULT_MAX_SPEED_M_S) -> WindSeries:
    """Read any supported wind log (format sniffed) into a validated :class:`WindSeries`."""
    return read_wind_log_report(path, lenient=lenient, max_gap_s=max_gap_s, max_speed_m_s=max_speed_m_s)[0]


# ----------------------------------------------------------------------------- resampling

def resample(series: WindSeries, t_s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Wind at times ``t_s`` (UTC s, shape (n,)): ``(wind_ne_m_s (n, 2), speed_m_s (n,), gust_m_s (n,))``.

    The mean vector (north, east, blowing TOWARD; zero for VRB) is interpolated linearly by component,
    never by angle (350 -> 10 deg passes through north, not south); the scalar speed linearly on its own
    (so turbulence intensity can follow it; it is >= the vector's norm when the direction turns); the gust
    linearly, NaN where either neighbour has none. Outside the log's span the end values are held.
    """
    n = len(series)
    if n == 0:
        raise WindLogError(f"{series.source}: cannot resample an empty wind series")
    t = np.atleast_1d(np.asarray(t_s, dtype=float))
    if t.ndim != 1:
        raise InputError(f"resample: t_s must be 1-D, got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise InputError("resample: t_s contains NaN or inf")
    w_ne = series.wind_ne_m_s
    if n == 1:
        m = len(t)
        return (np.repeat(w_ne, m, axis=0), np.full(m, series.speed_m_s[0]), np.full(m, series.gust_m_s[0]))
    ts = series.t_s
    i = np.clip(np.searchsorted(ts, t, side="right") - 1, 0, n - 2)
    w = np.clip((t - ts[i]) / (ts[i + 1] - ts[i]), 0.0, 1.0)
    wind = w_ne[i] * (1.0 - w)[:, None] + w_ne[i + 1] * w[:, None]
    speed = series.speed_m_s[i] * (1.0 - w) + series.speed_m_s[i + 1] * w
    g0, g1 = series.gust_m_s[i], series.gust_m_s[i + 1]
    gust = np.where(w == 0.0, g0, np.where(w == 1.0, g1, g0 * (1.0 - w) + g1 * w))
    return wind, speed, gust
