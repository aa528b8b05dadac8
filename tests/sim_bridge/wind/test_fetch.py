"""``ewr wind fetch`` against a local HTTP server on 127.0.0.1 that answers like IEM's asos.py (no network):
the query it sends, the file the readers take, chunked download, resume, and the errors."""

from __future__ import annotations

import datetime as dt
import http.server
import threading
import urllib.parse

import pytest

from agent.cli.main import main
from sim_bridge.wind.fetch import WindFetchError, fetch
from sim_bridge.wind.logs import read_wind_log_report

HEADER = "station,valid,lon,lat,drct,sknt,gust"


def recorded_rows(station: str, d0: dt.date, d1: dt.date) -> list[str]:
    """Hourly routine reports at :51 in the style of an asos.py onlycomma answer (a calm, an M gust, an M row)."""
    out = []
    t = dt.datetime(d0.year, d0.month, d0.day, 0, 51)
    k = 0
    while t.date() < d1:
        drct, sknt, gust = (270 + 10 * (k % 5)) % 360, 5 + k % 7, ("M" if k % 3 else f"{12 + k % 7:.2f}")
        if k % 11 == 5:
            drct, sknt = 0, 0                      # calm
        row = f"{station},{t:%Y-%m-%d %H:%M},-74.1690,40.6830,{drct:.2f},{sknt:.2f},{gust}"
        if k % 17 == 9:
            row = f"{station},{t:%Y-%m-%d %H:%M},-74.1690,40.6830,M,M,M"    # missing report
        out.append(row)
        t += dt.timedelta(hours=1)
        k += 1
    return out


class _Handler(http.server.BaseHTTPRequestHandler):
    queries: list = []
    mode = "ok"

    def log_message(self, *a):  # quiet
        pass

    def do_GET(self):  # noqa: N802
        u = urllib.parse.urlparse(self.path)
        q = urllib.parse.parse_qs(u.query)
        type(self).queries.append(q)
        if self.mode == "500":
            self.send_response(500)
            self.end_headers()
            self.wfile.write(b"database unavailable")
            return
        st = q["station"][0]
        d0 = dt.date(int(q["year1"][0]), int(q["month1"][0]), int(q["day1"][0]))
        d1 = dt.date(int(q["year2"][0]), int(q["month2"][0]), int(q["day2"][0]))
        rows = [] if st == "XXX" else recorded_rows(st, d0, d1)     # IEM: an unknown id gets a header only
        body = "\n".join([HEADER] + rows) + "\n"
        if self.mode == "html":
            body = "<html><body>Service temporarily down</body></html>"
        self.send_response(200)
        self.send_header("Content-Type", "text/plain")
        self.end_headers()
        self.wfile.write(body.encode())


@pytest.fixture
def server():
    _Handler.queries = []
    _Handler.mode = "ok"
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Handler)
    th = threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    th.start()
    try:
        yield f"http://127.0.0.1:{srv.server_address[1]}/cgi-bin/request/asos.py", _Handler
    finally:
        srv.shutdown()
        srv.server_close()
        th.join(5)


def test_fetch_writes_a_log_the_readers_take_with_the_iem_query(server, tmp_path):
    url, h = server
    out = tmp_path / "ewr.csv"
    rep = fetch("KEWR", "2013-01-01", "2013-01-04", out, base_url=url)
    q = h.queries[0]
    assert q["station"] == ["EWR"] and q["data"] == ["drct", "sknt", "gust"] and q["tz"] == ["Etc/UTC"]
    assert (q["format"], q["latlon"], q["missing"], q["report_type"]) == (["onlycomma"], ["yes"], ["M"], ["3"])
    assert (q["year1"], q["month1"], q["day1"], q["day2"]) == (["2013"], ["1"], ["1"], ["4"])
    assert rep["rows_appended"] == 72 and rep["requests"] == 1
    s, r = read_wind_log_report(out)
    assert r.format == "iem_asos_csv" and s.station == "EWR" and len(s) + r.missing == 72 and r.missing == 4
    assert (s.speed_m_s == 0).sum() > 0 and (s.gust_m_s > 0).sum() > 0


def test_resume_appends_only_after_the_last_timestamp_in_chunks(server, tmp_path):
    url, h = server
    out = tmp_path / "ewr.csv"
    fetch("EWR", "2013-01-01", "2013-01-03", out, base_url=url)
    before = out.read_text()
    rep = fetch("EWR", "2013-01-01", "2013-01-08", out, base_url=url, chunk_days=2)
    text = out.read_text()
    assert text.startswith(before) and text.count(HEADER) == 1
    assert rep["resumed_from"] == "2013-01-02 23:51" and rep["requests"] == 3 and rep["rows_appended"] == 5 * 24
    times = [ln.split(",")[1] for ln in text.splitlines()[1:]]
    assert times == sorted(set(times)) and len(times) == 7 * 24               # no duplicate, no gap
    q = h.queries[-3]
    assert (q["day1"], q["day2"]) == (["2"], ["4"])                           # from the last timestamp's day
    again = fetch("EWR", "2013-01-01", "2013-01-08", out, base_url=url)     # the last day again: nothing new
    assert (again["requests"], again["rows_appended"]) == (1, 0) and out.read_text() == text


def test_bad_station_empty_range_and_server_errors_are_clear_and_keep_the_file(server, tmp_path):
    url, h = server
    out = tmp_path / "x.csv"
    with pytest.raises(WindFetchError, match="no observations of station 'XXX'.*unknown station"):
        fetch("XXX", "2013-01-01", "2013-01-02", out, base_url=url)
    assert not out.exists()
    with pytest.raises(WindFetchError, match="not an ASOS station id"):
        fetch("E W", "2013-01-01", "2013-01-02", out, base_url=url)
    with pytest.raises(WindFetchError, match="empty range"):
        fetch("EWR", "2013-01-02", "2013-01-02", out, base_url=url)
    with pytest.raises(WindFetchError, match="not a date"):
        fetch("EWR", "2013-13-01", "2014-01-02", out, base_url=url)
    fetch("EWR", "2013-01-01", "2013-01-02", out, base_url=url)
    kept = out.read_text()
    h.mode = "500"
    with pytest.raises(WindFetchError, match="HTTP 500"):
        fetch("EWR", "2013-01-01", "2013-01-05", out, base_url=url)
    h.mode = "html"
    with pytest.raises(WindFetchError, match="not an IEM ASOS CSV"):
        fetch("EWR", "2013-01-01", "2013-01-05", out, base_url=url)
    h.mode = "ok"
    with pytest.raises(WindFetchError, match="holds station 'EWR', not 'JFK'"):
        fetch("JFK", "2013-01-01", "2013-01-05", out, base_url=url)
    assert out.read_text() == kept
    with pytest.raises(WindFetchError, match="cannot download"):
        fetch("EWR", "2013-01-01", "2013-01-05", tmp_path / "y.csv", base_url="http://127.0.0.1:9/asos.py",
              timeout_s=2.0)


def test_cli_fetch(server, tmp_path, capsys):
    url, _ = server
    out = tmp_path / "jfk.csv"
    assert main(["wind", "fetch", "JFK", "2022-03-01", "2022-03-02", "--out", str(out), "--base-url", url]) == 0
    assert "wrote 24 rows of JFK" in capsys.readouterr().out
    assert main(["wind", "fetch", "XXX", "2022-03-01", "2022-03-02", "--out", str(tmp_path / "n.csv"),
                 "--base-url", url]) == 2
    assert "unknown station" in capsys.readouterr().err
