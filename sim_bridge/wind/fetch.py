"""``ewr wind fetch``: a station's ASOS observations from the Iowa Environmental Mesonet, as a wind log.

The IEM ASOS download service (``cgi-bin/request/asos.py``, https://mesonet.agron.iastate.edu/request/
download.phtml) is asked for ``data=drct,sknt,gust`` of one station, UTC (``tz=Etc/UTC``),
``format=onlycomma``, ``latlon=yes`` (the station's coordinates in every row), ``missing=M`` and the
routine hourly reports (``report_type=3``; ``specials=True`` adds the special reports, ``4``). The answer
is the ``iem_asos_csv`` format of :mod:`sim_bridge.wind.logs` (``station,valid,lon,lat,drct,sknt,gust``;
``valid`` UTC ``YYYY-MM-DD HH:MM``; ``drct`` FROM, degrees true; knots; ``M`` missing) and is written as
received, row for row: nothing is interpolated or invented.

Range: START inclusive, END exclusive, UTC dates ``YYYY-MM-DD``, fetched in chunks of at most
``CHUNK_DAYS`` (one request each), each appended to the file as soon as it has arrived and been checked,
so an interrupted download keeps every finished chunk. Resume: when the output file exists, it must be a
log of the same station; the download starts at the day of its last timestamp and only rows later than
that timestamp are appended. Errors (:class:`WindFetchError`, naming station, range and URL) on a
malformed station id or date, an empty range (END <= START), an HTTP or network failure, an answer that is
not an ASOS CSV of that station, or no observation at all in the range (an unknown station id: IEM answers
with a header only); the file on disk is never truncated.
"""

from __future__ import annotations

import datetime as dt
import re
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path

from agent.core.errors import InputError

IEM_ASOS_URL = "https://mesonet.agron.iastate.edu/cgi-bin/request/asos.py"
CHUNK_DAYS = 366
_STATION_RE = re.compile(r"^[A-Z0-9]{3,5}$")
_HEADER = ("station", "valid")


class WindFetchError(InputError):
    """A download that could not give a wind log: says what, for which station and range, and where."""


def _date(s: str, what: str) -> dt.date:
    try:
        return dt.datetime.strptime(s, "%Y-%m-%d").date()
    except ValueError:
        raise WindFetchError(f"{what} {s!r} is not a date (expected YYYY-MM-DD, UTC)") from None


def request_url(base_url: str, station: str, start: dt.date, end: dt.date, specials: bool = False) -> str:
    """The asos.py query for one station and [start, end) (dates, UTC)."""
    q = [("station", station), ("data", "drct"), ("data", "sknt"), ("data", "gust"),
         ("year1", start.year), ("month1", start.month), ("day1", start.day),
         ("year2", end.year), ("month2", end.month), ("day2", end.day),
         ("tz", "Etc/UTC"), ("format", "onlycomma"), ("latlon", "yes"), ("elev", "no"), ("missing", "M"),
         ("trace", "T"), ("direct", "no"), ("report_type", 3)]
    if specials:
        q.append(("report_type", 4))
    return f"{base_url}?{urllib.parse.urlencode(q)}"


def _get(url: str, timeout_s: float) -> str:
    req = urllib.request.Request(url, headers={"User-Agent": "ewr-wind-fetch/1"})
    try:
        with urllib.request.urlopen(req, timeout=timeout_s) as r:   # noqa: S310 - the URL is the user's choice
            body = r.read()
    except urllib.error.HTTPError as exc:
        detail = exc.read()[:300].decode("utf-8", "replace").strip()
        raise WindFetchError(f"{url}: HTTP {exc.code} {exc.reason}" + (f": {detail}" if detail else "")) from None
    except (urllib.error.URLError, OSError) as exc:
        raise WindFetchError(f"{url}: cannot download ({getattr(exc, 'reason', exc)})") from None
    try:
        return body.decode("utf-8")
    except UnicodeDecodeError:
        raise WindFetchError(f"{url}: the answer is not UTF-8 text (not an IEM ASOS CSV)") from None


def _split(text: str, url: str, station: str) -> tuple[str, list[str]]:
    """(header, data rows) of an asos.py answer; checks the header and the station of every row."""
    lines = [ln for ln in text.replace("\r\n", "\n").split("\n") if ln.strip() and not ln.startswith("#")]
    if not lines:
        raise WindFetchError(f"{url}: empty answer (expected an IEM ASOS CSV header 'station,valid,...')")
    header = lines[0].strip()
    cols = [c.strip().lower() for c in header.split(",")]
    if tuple(cols[:2]) != _HEADER or not {"drct", "sknt"} <= set(cols):
        raise WindFetchError(f"{url}: the answer is not an IEM ASOS CSV with drct and sknt (first line "
                             f"{header[:120]!r})")
    rows = lines[1:]
    for i, r in enumerate(rows):
        f = r.split(",")
        if len(f) != len(cols):
            raise WindFetchError(f"{url}: answer row {i + 2} has {len(f)} columns, the header {len(cols)}")
        if f[0].strip() != station:
            raise WindFetchError(f"{url}: answer row {i + 2} is station {f[0].strip()!r}, asked for {station!r}")
    return header, rows


def _last_time(path: Path, station: str) -> tuple[str, dt.datetime | None]:
    """(header, last valid time) of an existing log written by this tool (or any IEM ASOS CSV)."""
    header, last = "", None
    with path.open() as fh:
        for ln in fh:
            s = ln.strip()
            if not s or s.startswith("#"):
                continue
            if not header:
                header = s
                continue
            f = s.split(",")
            if f[0].strip() != station:
                raise WindFetchError(f"{path}: holds station {f[0].strip()!r}, not {station!r}; resume needs "
                                     "the same station (choose another --out)")
            try:
                last = dt.datetime.strptime(f[1].strip(), "%Y-%m-%d %H:%M")
            except (IndexError, ValueError):
                raise WindFetchError(f"{path}: row {s[:80]!r} has no 'YYYY-MM-DD HH:MM' time; not a log "
                                     "written by ewr wind fetch") from None
    if header and [c.strip().lower() for c in header.split(",")][:2] != list(_HEADER):
        raise WindFetchError(f"{path}: first line {header[:80]!r} is not an IEM ASOS CSV header; resume "
                             "appends only to a log written by ewr wind fetch")
    return header, last


def fetch(station: str, start: str, end: str, out: str | Path, *, base_url: str = IEM_ASOS_URL,
          specials: bool = False, timeout_s: float = 120.0, chunk_days: int = CHUNK_DAYS, log=None) -> dict:
    """Download [start, end) of ``station`` into ``out`` (module docstring); returns a small report."""
    st = station.strip().upper()
    if st.startswith("K") and len(st) == 4:
        st = st[1:]                                   # IEM names US ASOS stations without the ICAO 'K'
    if not _STATION_RE.match(st):
        raise WindFetchError(f"station {station!r} is not an ASOS station id (3-5 letters or digits, e.g. EWR "
                             "or KEWR)")
    d0, d1 = _date(start, "START"), _date(end, "END")
    if d1 <= d0:
        raise WindFetchError(f"empty range: END {end} is not after START {start} (END is exclusive)")
    out = Path(out)
    header, last = ("", None)
    if out.exists() and out.stat().st_size:
        header, last = _last_time(out, st)
    begin = d0 if last is None else max(d0, last.date())
    report = {"station": st, "out": str(out), "resumed_from": last.strftime("%Y-%m-%d %H:%M") if last else None,
              "requests": 0, "rows_appended": 0}
    if begin >= d1:
        return report
    seen_any = last is not None
    a = begin
    while a < d1:
        b = min(a + dt.timedelta(days=chunk_days), d1)
        url = request_url(base_url, st, a, b, specials)
        h, rows = _split(_get(url, timeout_s), url, st)
        report["requests"] += 1
        if header and h.lower().replace(" ", "") != header.lower().replace(" ", ""):
            raise WindFetchError(f"{url}: columns {h!r} differ from those of {out} ({header!r}); choose another --out")
        if last is not None:
            cut = last.strftime("%Y-%m-%d %H:%M")
            rows = [r for r in rows if r.split(",")[1].strip() > cut]
        if rows:
            seen_any = True
            with out.open("a") as fh:                  # append only: what is already there stays
                if not header:
                    fh.write(h + "\n")
                    header = h
                fh.write("\n".join(rows) + "\n")
            report["rows_appended"] += len(rows)
            last = dt.datetime.strptime(rows[-1].split(",")[1].strip(), "%Y-%m-%d %H:%M")
        if log is not None:
            log(f"{st} {a} .. {b}: {len(rows)} new rows")
        a = b
    if not seen_any:
        raise WindFetchError(f"no observations of station {st!r} from {start} to {end} (END exclusive) at "
                             f"{base_url}: an unknown station id (IEM answers an unknown id with a header only) "
                             "or a range before the station's records")
    return report
