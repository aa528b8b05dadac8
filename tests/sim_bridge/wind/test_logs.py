"""Wind-log readers (sim_bridge.wind.logs) and ``ewr wind inspect``: shipped IEM logs, conventions,
resampling, the malformed-input corpus (tests/data/wind_bad/), lenient mode and the CLI."""

from __future__ import annotations

import datetime as dt
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from agent.cli import main as cli
from agent.core.errors import WindLogError
from sim_bridge.wind.logs import (
    read_wind_log,
    read_wind_log_report,
    read_wind_text,
    read_wind_text_report,
    resample,
)
from sim_bridge.wind.series import KNOT_M_S

HERE = Path(__file__).resolve().parent
from tests.paths import REPO, SHARED_DATA, WIND_DATA, needs_shared_wind  # noqa: E402
BAD = REPO / "tests" / "data" / "wind_bad"
SHARED = SHARED_DATA
WIND = WIND_DATA  # the public logs, read in place from ../shared/data/wind (never shipped)
HOLDOUT = SHARED / "holdout"

needs_data = needs_shared_wind

ASOS_HEADER = "station,valid, tmpc ,  dwpc ,  drct ,  sknt ,  mslp ,  p01m\n"


def asos(*rows: str) -> str:
    """An IEM ASOS CSV text from 'HH:MM,drct,sknt' rows on 2010-10-23."""
    out = [ASOS_HEADER]
    for r in rows:
        hm, d, s = r.split(",")
        out.append(f"CLE,2010-10-23 {hm},7.20,1.70,{d},{s},1021.60,M\n")
    return "".join(out)


def hfmetar(*metars: str, start_min: int = 0) -> str:
    out = ["#DEBUG: Format Typ    -> tdf\n", "station\tvalid\tmetar\n"]
    for k, m in enumerate(metars):
        mins = start_min + 5 * k
        out.append(f"CVG\t2024-03-01 {mins // 60:02d}:{mins % 60:02d}\tKCVG 01{mins // 60:02d}{mins % 60:02d}Z AUTO {m} 10SM A3043\n")
    return "".join(out)


# ----------------------------------------------------------------------------- shipped logs
# Measured here (README row counts are data rows; "valid" is after dropping M rows and collapsing
# identical same-minute duplicates):
#   CLE  150 rows -> 150 valid, 4-25 kt, dir 150-260, no calm
#   GRB  206 rows -> 202 valid (2 x 3 identical rows at 10-24 06:53 and 10-26 21:53), 0-29 kt, 21 calm,
#        direction swings up to 180 deg (190 -> 10 at 10-23 22:42)
#   MSP  237 rows -> 235 valid (drct M on lines 37, 111), 0-31 kt, 8 calm
#   VOHY 414 rows -> 414 valid (9 rows drct M are METAR VRB: variable), 0-12 kt, 95 calm, gust all M;
#        no night-time reports: gaps up to 10 h, so it needs max_gap_s >= 36000
#   CVG  287 rows -> 287 valid, 0-13 kt, 1 calm, no gusts, one 'VRB06KT' inside RMK (line 146) ignored
#   ORD (holdout) 165 rows -> 164 valid (drct M on line 28), 0-30 kt, 1 calm

SHIPPED = [
    # file, format, station, data rows, valid, missing, collapsed, kt min, kt max, calm, variable, max_gap_s
    ("iem_asos_CLE_2010-10-23_28_storm.csv", "iem_asos_csv", "CLE", 150, 150, 0, 0, 4, 25, 0, 0, None),
    ("iem_asos_GRB_2010-10-23_28_storm.csv", "iem_asos_csv", "GRB", 206, 202, 0, 4, 0, 29, 21, 0, None),
    ("iem_asos_MSP_2010-10-23_28_storm.csv", "iem_asos_csv", "MSP", 237, 235, 2, 0, 0, 31, 8, 0, None),
    ("iem_asos_VOHY_2014-03_tab.txt", "iem_asos_tab", "VOHY", 414, 414, 0, 0, 0, 12, 95, 9, 36000.0),
    ("iem_hfmetar5min_CVG_2024-03-01_tab.txt", "iem_hfmetar", "CVG", 287, 287, 0, 0, 0, 13, 1, 0, None),
]


@needs_data
@pytest.mark.parametrize("name,fmt,station,rows,valid,missing,collapsed,kt_lo,kt_hi,calm,var,gap", SHIPPED)
def test_shipped_log(name, fmt, station, rows, valid, missing, collapsed, kt_lo, kt_hi, calm, var, gap):
    kw = {} if gap is None else {"max_gap_s": gap}
    s, rep = read_wind_log_report(WIND / name, **kw)
    assert (rep.format, s.station, rep.data_rows, len(s)) == (fmt, station, rows, valid)
    assert (rep.missing, rep.malformed, rep.duplicates_collapsed, rep.duplicates_conflicting) == (missing, 0, collapsed, 0)
    kt = s.speed_m_s / KNOT_M_S
    assert kt.min() == pytest.approx(kt_lo) and kt.max() == pytest.approx(kt_hi)
    assert int(np.sum((s.speed_m_s == 0) & ~s.variable)) == calm
    assert int(s.variable.sum()) == var
    assert np.all(np.isnan(s.gust_m_s))                      # none of the shipped logs reports a gust
    d = s.dir_from_deg[~s.variable]
    assert np.all((d >= 0) & (d < 360))
    assert np.all(np.isnan(s.dir_from_deg[s.variable]))
    assert np.all(s.dir_from_deg[(s.speed_m_s == 0) & ~s.variable] == 0)
    assert np.all(np.diff(s.t_s) > 0) and s.t_s.dtype == np.float64
    assert s.height_m == 10.0


@needs_data
def test_cle_values_and_knots():
    s = read_wind_log(WIND / "iem_asos_CLE_2010-10-23_28_storm.csv")
    assert s.t_s[0] == 1287795060.0                          # 2010-10-23 00:51 UTC
    assert s.speed_m_s[0] == pytest.approx(4 * 0.514444) and s.dir_from_deg[0] == 190.0
    d = s.dir_from_deg
    assert d.min() == 150 and d.max() == 260                 # README: direction 150-260 deg


@needs_data
def test_grb_direction_swing_and_360():
    s = read_wind_log(WIND / "iem_asos_GRB_2010-10-23_28_storm.csv")
    assert 360.0 not in s.dir_from_deg                       # the one drct 360 row became 0 (north)
    assert int(np.sum((s.dir_from_deg == 0) & (s.speed_m_s > 0))) == 1


@needs_data
def test_vohy_needs_a_larger_gap_limit_by_default():
    with pytest.raises(WindLogError, match=r"line 17: gap of 10\.0 h between line 16 \(2014-03-01 14:40\)"):
        read_wind_log(WIND / "iem_asos_VOHY_2014-03_tab.txt")
    s = read_wind_log(WIND / "iem_asos_VOHY_2014-03_tab.txt", max_gap_s=None)
    assert len(s) == 414


@needs_data
def test_holdout_parses():
    # acceptance data: only that the reader handles it (no value is tuned on it)
    s, rep = read_wind_log_report(HOLDOUT / "iem_asos_ORD_2010-10-23_28_storm.csv")
    assert (rep.format, s.station, rep.data_rows, len(s), rep.missing) == ("iem_asos_csv", "ORD", 165, 164, 1)
    assert [r.line for r in rep.skipped] == [28]
    assert 0 <= s.speed_m_s.min() and s.speed_m_s.max() / KNOT_M_S == pytest.approx(30)


# ----------------------------------------------------------------------------- conventions

def test_from_direction_vector():
    s = read_wind_text(asos("00:51,270.00,10.00"))
    north, east = s.wind_ne_m_s[0]
    assert north == pytest.approx(0, abs=1e-9) and east == pytest.approx(10 * KNOT_M_S)   # from W blows E
    s = read_wind_text(asos("00:51,360.00,10.00", "01:51,0.00,0.00", "02:51,90,4"))
    assert list(s.dir_from_deg) == [0.0, 0.0, 90.0]
    assert s.wind_ne_m_s[0] == pytest.approx([-10 * KNOT_M_S, 0])                         # from N blows S
    assert list(s.speed_m_s[:2]) == [10 * KNOT_M_S, 0.0]


def test_missing_values_are_not_errors():
    s, rep = read_wind_text_report(asos("00:51,190,4", "01:51,M,6", "02:51,200,M", "03:51,200,7"))
    assert len(s) == 2 and rep.missing == 2
    assert [(r.line, r.kind) for r in rep.skipped] == [(3, "missing"), (4, "missing")]
    assert "drct is M" in rep.skipped[0].reason


def test_asos_tab_gust_and_metar_vrb_fallback():
    hdr = "station\tvalid\tdrct\tsknt\tgust\tmetar\n"
    text = ("#DEBUG: Format Typ    -> tdf\n" + hdr
            + "VOHY\t2014-03-01 00:40\t130.00\t14.00\t25.00\tVOHY 010040Z 13014G25KT 3000\n"
            + "VOHY\t2014-03-01 01:40\tM\t2.00\tM\tVOHY 010140Z VRB02KT 3000\n"
            + "VOHY\t2014-03-01 02:40\tM\t2.00\tM\tVOHY 010240Z 3000 HZ\n")
    s, rep = read_wind_text_report(text, "v.txt")
    assert rep.format == "iem_asos_tab" and len(s) == 2 and rep.missing == 1
    assert s.gust_m_s[0] == pytest.approx(25 * KNOT_M_S) and s.speed_m_s[0] == pytest.approx(14 * KNOT_M_S)
    assert s.variable.tolist() == [False, True] and math.isnan(s.dir_from_deg[1])
    assert s.speed_m_s[1] == pytest.approx(2 * KNOT_M_S) and math.isnan(s.gust_m_s[1])
    assert s.wind_ne_m_s[1].tolist() == [0.0, 0.0]
    assert rep.skipped[0].line == 5


def test_metar_wind_groups():
    s, rep = read_wind_text_report(hfmetar(
        "15005KT", "27015G25KT", "VRB03KT", "00000KT", "18005MPS", "270P99KT", "/////KT",
        "12005KT RMK VRB06KT", "24010G15KT 200V260"), "cvg.txt")
    assert rep.format == "iem_hfmetar" and s.station == "CVG"
    assert len(s) == 8 and rep.missing == 1 and rep.skipped[0].line == 9   # '/////KT': missing, not an error
    kt = s.speed_m_s / KNOT_M_S
    assert kt[:4] == pytest.approx([5, 15, 3, 0])
    assert s.gust_m_s[1] == pytest.approx(25 * KNOT_M_S) and np.isnan(s.gust_m_s[0])
    assert s.variable.tolist() == [False, False, True, False, False, False, False, False]
    assert s.dir_from_deg[3] == 0 and s.speed_m_s[3] == 0                          # calm
    assert s.speed_m_s[4] == pytest.approx(5.0) and s.dir_from_deg[4] == 180       # MPS
    assert kt[5] == pytest.approx(100)                                             # P99: more than 99 kt
    assert s.dir_from_deg[6] == 120 and kt[6] == pytest.approx(5)                  # RMK repeat ignored
    assert s.dir_from_deg[7] == 240 and s.gust_m_s[7] == pytest.approx(15 * KNOT_M_S)


def test_metar_without_wind_group_is_missing():
    s, rep = read_wind_text_report(hfmetar("15005KT", "10SM") + "CVG\t2024-03-01 00:10\tKCVG 010010Z 14005KT\n")
    assert len(s) == 2 and rep.missing == 1 and "no wind group" in rep.skipped[0].reason


def test_plain_csv():
    text = ("# station: MYFIELD\n# height_m: 30\n"
            "time_utc,speed_m_s,dir_from_deg,gust_m_s\n"
            "2024-03-01T00:00:00Z,3.1,270,5.0\n"
            "2024-03-01 00:10,0,0,\n"
            "2024-03-01T01:20:00+01:00,1.2,VRB,M\n"
            "2024-03-01T00:30:30.5,2.0,360,\n")
    s, rep = read_wind_text_report(text, "mine.csv")
    assert rep.format == "plain_csv" and s.station == "MYFIELD" and s.height_m == 30.0
    assert s.t_s.tolist() == [1709251200.0, 1709251800.0, 1709252400.0, 1709253030.5]
    assert s.speed_m_s.tolist() == [3.1, 0.0, 1.2, 2.0]
    assert s.dir_from_deg[[0, 1, 3]].tolist() == [270.0, 0.0, 0.0] and np.isnan(s.dir_from_deg[2])
    assert s.variable.tolist() == [False, False, True, False]
    assert s.gust_m_s[0] == 5.0 and np.isnan(s.gust_m_s[1:]).all()
    s = read_wind_text("time_utc,speed_m_s,dir_from_deg\n2024-03-01T00:00Z,1,10\n", "/tmp/field7.csv")
    assert s.station == "field7" and np.isnan(s.gust_m_s).all()


def test_plain_csv_unknown_column():
    with pytest.raises(WindLogError, match=r"x\.csv line 1: unknown column\(s\) 'gust_ms'"):
        read_wind_text("time_utc,speed_m_s,dir_from_deg,gust_ms\n2024-03-01T00:00Z,1,10,2\n", "x.csv")


def test_plain_csv_roundtrip_seeded():
    rng = np.random.default_rng(20240301)
    n = 200
    t = 1.7e9 + np.cumsum(rng.integers(60, 3600, n)).astype(float)
    sp = np.round(rng.uniform(0, 20, n), 3)
    d = np.round(rng.uniform(0, 359.9, n), 1)
    g = np.where(rng.random(n) < 0.3, np.nan, sp + 3)
    rows = [f"{format_iso(ti)},{si},{di},{'' if np.isnan(gi) else gi}" for ti, si, di, gi in zip(t, sp, d, g)]
    text = "time_utc,speed_m_s,dir_from_deg,gust_m_s\n" + "\n".join(rows) + "\n"
    s = read_wind_text(text)
    np.testing.assert_array_equal(s.t_s, t)
    np.testing.assert_array_equal(s.speed_m_s, sp)
    np.testing.assert_array_equal(s.dir_from_deg, np.where(sp == 0, 0.0, d))
    np.testing.assert_array_equal(s.gust_m_s, g)
    # shuffled rows: strict refuses, lenient sorts back to the same series
    perm = rng.permutation(n)
    shuffled = "time_utc,speed_m_s,dir_from_deg,gust_m_s\n" + "\n".join(rows[i] for i in perm) + "\n"
    with pytest.raises(WindLogError, match="is earlier than line"):
        read_wind_text(shuffled)
    s2, rep = read_wind_text_report(shuffled, lenient=True)
    np.testing.assert_array_equal(s2.t_s, s.t_s)
    np.testing.assert_array_equal(s2.dir_from_deg, s.dir_from_deg)
    assert rep.reordered > 0 and not rep.skipped


def test_duplicates():
    s, rep = read_wind_text_report(asos("00:51,190,4", "00:51,190,4", "01:51,200,5"))
    assert len(s) == 2 and rep.duplicates_collapsed == 1 and not rep.skipped          # identical: silent
    s, rep = read_wind_text_report(asos("00:51,190,4", "00:51,200,9", "01:51,200,5"))  # SPECI + METAR
    assert len(s) == 2 and s.dir_from_deg[0] == 200 and s.speed_m_s[0] == pytest.approx(9 * KNOT_M_S)
    assert rep.duplicates_conflicting == 1 and rep.skipped[0].line == 2 and "kept the later" in rep.skipped[0].reason


def test_gap_limit():
    text = asos("00:51,190,4", "01:51,190,5", "07:03,200,6")
    with pytest.raises(WindLogError, match=r"g\.csv line 4: gap of 5\.2 h between line 3 \(2010-10-23 01:51\) "
                                           r"and line 4 \(2010-10-23 07:03\)"):
        read_wind_text(text, "g.csv")
    assert len(read_wind_text(text, max_gap_s=6 * 3600)) == 3
    assert len(read_wind_text(text, max_gap_s=None)) == 3


# ----------------------------------------------------------------------------- resample

def test_resample_vector_interpolation_across_north():
    s = read_wind_text(asos("00:00,350,10", "01:00,10,10"))
    w, sp, g = resample(s, np.array([s.t_s[0] + 1800.0]))
    toward = math.degrees(math.atan2(w[0, 1], w[0, 0])) % 360       # bearing the wind blows toward
    assert (toward + 180) % 360 == pytest.approx(0, abs=1e-6) or (toward + 180) % 360 == pytest.approx(360)
    assert w[0, 0] == pytest.approx(-10 * KNOT_M_S * math.cos(math.radians(10)))      # ~ -5.07: from north
    assert abs(w[0, 1]) < 1e-9
    assert sp[0] == pytest.approx(10 * KNOT_M_S) and np.isnan(g[0])


def test_resample_speed_gust_and_clamp():
    text = ("time_utc,speed_m_s,dir_from_deg,gust_m_s\n"
            "2024-03-01T00:00Z,2,90,4\n2024-03-01T00:10Z,4,90,8\n2024-03-01T00:20Z,6,90,\n2024-03-01T00:30Z,0,VRB,\n")
    s = read_wind_text(text)
    t0 = s.t_s[0]
    t = t0 + np.array([-100.0, 0, 300, 600, 900, 1200, 1500, 1800, 5000])
    w, sp, g = resample(s, t)
    assert w.shape == (9, 2) and sp.shape == g.shape == (9,)
    assert sp.tolist() == pytest.approx([2, 2, 3, 4, 5, 6, 3, 0, 0])
    assert w[:, 1].tolist() == pytest.approx([-2, -2, -3, -4, -5, -6, -3, 0, 0])      # from E blows W; VRB -> 0
    assert g[:4].tolist() == pytest.approx([4, 4, 6, 8]) and np.isnan(g[4:]).all()
    w1, sp1, g1 = resample(read_wind_text("time_utc,speed_m_s,dir_from_deg\n2024-03-01T00:00Z,3,180\n"), [0.0, 2e9])
    assert sp1.tolist() == [3.0, 3.0] and w1[:, 0].tolist() == pytest.approx([3.0, 3.0])


# ----------------------------------------------------------------------------- malformed corpus

CORPUS = [
    ("truncated_row.csv", r"line 4: truncated last row: 5 of 8 comma-separated columns"),
    ("bad_number.csv", r"line 4: sknt 'x' is not a number \(expected knots"),
    ("bad_timestamp.csv", r"line 3: valid '2010-10-23 25:51' is not a valid date/time"),
    ("non_monotonic.csv", r"line 5: time 2010-10-23 02:51 is earlier than line 4 \(2010-10-23 03:51\)"),
    ("empty.csv", r"line 1: file is empty"),
    ("wrong_delimiter.csv", r"line 1: header 'station;valid;.*' is not comma- or tab-separated \(found ';'"),
    ("wrong_delimiter_row.csv", r"line 3: expected 8 comma-separated columns .* got 1 \(the row contains ';'"),
    ("header_only.csv", r"line 1: header only, no data rows"),
    ("no_header.csv", r"line 1: no header row"),
    ("negative_speed.csv", r"line 3: sknt -6 is negative"),
    ("bad_direction.csv", r"line 3: drct 370 is outside \[0, 360\]"),
    ("wrong_columns.csv", r"line 3: expected 8 comma-separated columns \(station, valid, tmpc, dwpc, drct, sknt, "
                          r"mslp, p01m\), got 7"),
    ("gap.csv", r"line 4: gap of 5\.2 h between line 3"),
    ("metar_bad_wind.txt", r"line 5: metar wind group '15O05KT' is malformed"),
    ("mixed_problems.csv", r"line 3: sknt 'x' is not a number"),
]


@pytest.mark.parametrize("name,pattern", CORPUS)
def test_malformed_corpus_strict(name, pattern):
    path = BAD / name
    with pytest.raises(WindLogError) as exc:
        read_wind_log(path)
    msg = str(exc.value)
    assert msg.startswith(f"{path} line "), msg      # names the file and the line
    assert re.search(pattern, msg), msg


def test_lenient_skips_and_reports():
    s, rep = read_wind_log_report(BAD / "mixed_problems.csv", lenient=True)
    assert [format_hm(t) for t in s.t_s] == ["00:51", "02:51", "03:51", "04:51", "05:51"]
    assert s.dir_from_deg[-1] == 230
    assert [(r.line, r.kind) for r in rep.skipped] == [
        (3, "malformed"), (6, "malformed"), (7, "missing"), (9, "duplicate"), (12, "malformed")]
    reasons = {r.line: r.reason for r in rep.skipped}
    assert "sknt 'x' is not a number" in reasons[3]
    assert "valid '2010-10-23 2:51' is not a timestamp" in reasons[6]
    assert "truncated last row" in reasons[12]
    assert (rep.reordered, rep.duplicates_collapsed, rep.malformed, rep.missing, rep.data_rows) == (1, 1, 3, 1, 11)


def test_lenient_does_not_hide_file_level_errors():
    for name in ("empty.csv", "header_only.csv", "wrong_delimiter.csv", "no_header.csv", "gap.csv"):
        with pytest.raises(WindLogError):
            read_wind_log(BAD / name, lenient=True)
    s, rep = read_wind_log_report(BAD / "bad_number.csv", lenient=True)
    assert len(s) == 3 and [(r.line, r.kind) for r in rep.skipped] == [(4, "malformed")]


def test_unreadable_inputs(tmp_path):
    with pytest.raises(WindLogError, match="no such file"):
        read_wind_log(tmp_path / "nope.csv")
    with pytest.raises(WindLogError, match="is a directory"):
        read_wind_log(tmp_path)
    p = tmp_path / "bin.csv"
    p.write_bytes(ASOS_HEADER.encode() + b"CLE,\xff\xfe\n")
    with pytest.raises(WindLogError, match=r"line 2: not UTF-8"):
        read_wind_log(p)
    with pytest.raises(WindLogError, match="no valid wind reports"):
        read_wind_text(asos("00:51,M,4", "01:51,M,5"))
    with pytest.raises(WindLogError, match=r"line 3: station 'XYZ' differs from 'CLE'"):
        read_wind_text(asos("00:51,190,4") + "XYZ,2010-10-23 01:51,7.20,1.70,190,4,1021.60,M\n")


def test_crlf_and_no_final_newline_are_fine():
    text = asos("00:51,190,4", "01:51,200,5").replace("\n", "\r\n").rstrip("\r\n")
    assert len(read_wind_text(text)) == 2


def format_hm(t: float) -> str:
    return dt.datetime.fromtimestamp(t, dt.timezone.utc).strftime("%H:%M")


def format_iso(t: float) -> str:
    return dt.datetime.fromtimestamp(t, dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


# ----------------------------------------------------------------------------- CLI

@needs_data
def test_cli_inspect_json(capsys):
    rc = cli.main(["wind", "inspect", str(WIND / "iem_asos_GRB_2010-10-23_28_storm.csv"), "--json"])
    out = capsys.readouterr().out
    assert rc == 0
    j = json.loads(out)
    assert j["format"] == "iem_asos_csv" and j["station"] == "GRB"
    assert (j["rows_valid"], j["rows_in_file"], j["rows_missing"], j["duplicates_collapsed"]) == (202, 206, 0, 4)
    assert j["start_utc"] == "2010-10-23 00:53" and j["end_utc"] == "2010-10-28 23:53"
    assert j["duration_h"] == pytest.approx(143.0)
    assert j["speed_min_m_s"] == 0 and j["speed_max_m_s"] == pytest.approx(29 * KNOT_M_S, abs=1e-3)
    assert j["gust_max_m_s"] is None and j["calm_count"] == 21 and j["variable_count"] == 0
    assert j["max_dir_change_deg"] == 180 and j["max_dir_change_utc"] == "2010-10-23 22:42"


@needs_data
def test_cli_inspect_text_and_errors(capsys):
    path = str(WIND / "iem_asos_VOHY_2014-03_tab.txt")
    assert cli.main(["wind", "inspect", path]) == 2
    assert "ewr wind: error:" in capsys.readouterr().err
    assert cli.main(["wind", "inspect", path, "--max-gap-s", "36000"]) == 0
    out = capsys.readouterr().out
    assert "iem_asos_tab" in out and "VOHY" in out and "calm        95" in out and "variable    9" in out
    assert cli.main(["wind", "inspect", path, "--max-gap-s", "inf", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["largest_gap_h"] == 10.0


def test_cli_lenient_lists_skipped(capsys):
    path = str(BAD / "mixed_problems.csv")
    assert cli.main(["wind", "inspect", path]) == 2
    assert "line 3: sknt 'x'" in capsys.readouterr().err
    assert cli.main(["wind", "inspect", path, "--lenient"]) == 0
    out = capsys.readouterr().out
    assert "skipped rows (5):" in out and "line 12: malformed: truncated last row" in out
    assert cli.main(["wind", "inspect", path, "--lenient", "--json"]) == 0
    j = json.loads(capsys.readouterr().out)
    assert [r["line"] for r in j["skipped"]] == [3, 6, 7, 9, 12] and j["rows_reordered"] == 1
    assert cli.main(["wind", "inspect"]) == 2 and cli.main(["wind", "inspect", path, "--max-gap-s", "0"]) == 2
    capsys.readouterr()
