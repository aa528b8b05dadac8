"""Wind-log plausibility limits (issue 13 item 8) and streaming: memory per row, not per file."""

from __future__ import annotations

import datetime as dt
import math
import tracemalloc

import numpy as np
import pytest

from agent.core.errors import InputError, WindLogError
from sim_bridge.wind.logs import (DEFAULT_MAX_SPEED_KT, DEFAULT_MAX_SPEED_M_S, read_wind_log, read_wind_log_report,
                                  read_wind_text, read_wind_text_report)
from sim_bridge.wind.series import KNOT_M_S
from tests.sim_bridge.wind.test_logs import asos

TAB = "station\tvalid\tdrct\tsknt\tgust\tmetar\n"
PLAIN = "time_utc,speed_m_s,dir_from_deg,gust_m_s\n"


@pytest.mark.parametrize("text, match", [
    (asos("00:51,190,4", "01:51,190,150"), r"wind\.csv line 3: sknt 150 kt is above the plausibility limit of 100 kt"),
    (TAB + "CLE\t2010-10-23 00:51\t190\t20\t130\tM\n", r"wind\.csv line 2: gust 130 kt is above the plausibility limit"),
    ("station\tvalid\tmetar\nCLE\t2010-10-23 00:51\tKCLE 230051Z 190P99G120KT 10SM\n",
     r"wind\.csv line 2: metar gust 120 kt is above"),
    ("station\tvalid\tmetar\nCLE\t2010-10-23 00:51\tKCLE 230051Z 19060MPS 10SM\n",
     r"wind\.csv line 2: metar wind speed 116\.\d+ kt is above"),
    (PLAIN + "2024-03-01T00:00:00Z,60,270,\n", r"wind\.csv line 2: speed_m_s 60 m/s is above the plausibility limit "
                                              r"of 51\.4 m/s \(100 kt"),
    (PLAIN + "2024-03-01T00:00:00Z,20,270,55.5\n", r"wind\.csv line 2: gust_m_s 55\.5 m/s is above"),
])
def test_speeds_above_the_limit_name_file_and_line(text, match):
    with pytest.raises(WindLogError, match=match):
        read_wind_text(text, "wind.csv")


def test_the_limit_is_configurable_and_lenient_skips():
    text = asos("00:51,190,4", "01:51,190,101", "02:51,200,100")
    assert DEFAULT_MAX_SPEED_M_S == pytest.approx(100 * KNOT_M_S) and DEFAULT_MAX_SPEED_KT == 100
    s, rep = read_wind_text_report(text, "w.csv", lenient=True)
    assert len(s) == 2 and [(r.line, r.kind) for r in rep.skipped] == [(3, "malformed")]
    assert "plausibility limit" in rep.skipped[0].reason
    assert s.speed_m_s[-1] == pytest.approx(100 * KNOT_M_S)        # exactly at the limit: plausible
    assert len(read_wind_text(text, max_speed_m_s=60.0)) == 3         # a higher configured limit
    assert len(read_wind_text(text, max_speed_m_s=None)) == 3         # off
    with pytest.raises(WindLogError, match=r"line 2: sknt 4 kt is above the plausibility limit of 3\.88"):
        read_wind_text(text, max_speed_m_s=2.0)
    for bad in (0.0, -1.0, math.nan, "50"):
        with pytest.raises(InputError, match="max_speed_m_s"):
            read_wind_text(text, max_speed_m_s=bad)


def _write_log(path, rows: int, seed: int = 0) -> int:
    """An IEM ASOS CSV with a METAR column (~110 bytes a row, like IEM's own exports); returns its size."""
    rng = np.random.default_rng(seed)
    t0 = dt.datetime(2000, 1, 1)
    with open(path, "w") as f:
        f.write("station,valid, tmpc ,  dwpc ,  drct ,  sknt ,  mslp ,  p01m,metar\n")
        for i in range(rows):
            t = t0 + dt.timedelta(minutes=5 * i)
            d, s = int(rng.integers(1, 36)) * 10, int(rng.integers(1, 40))
            f.write(f"CLE,{t:%Y-%m-%d %H:%M},7.20,1.70,{d},{s},1021.60,M,"
                    f"KCLE {t:%d%H%M}Z {d:03d}{s:02d}KT 10SM FEW250 07/02 A3016 RMK AO2 SLP216 T00720017\n")
    return path.stat().st_size


def _peak_bytes(path) -> tuple[int, int]:
    tracemalloc.start()
    try:
        s = read_wind_log(path, max_gap_s=None)
        return len(s), tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_reading_streams_memory_per_row_not_per_file(tmp_path):
    size = _write_log(tmp_path / "w.csv", 20_000)
    rows, peak = _peak_bytes(tmp_path / "w.csv")
    assert rows == 20_000
    # the old reader held the text, a list of lines and one object per row: 591 bytes a row, 5.0x this
    # file; streaming keeps ~41 bytes a row of typed arrays (plus sort/gap temporaries): measured 63, 0.53x
    assert peak / rows < 100, peak / rows
    assert peak < 0.75 * size, (peak, size)
    s, rep = read_wind_log_report(tmp_path / "w.csv", max_gap_s=None)
    assert rep.data_rows == 20_000 and s.t_s.dtype == np.float64 and np.all(np.diff(s.t_s) > 0)


@pytest.mark.soak
def test_soak_a_large_log_streams(tmp_path):
    """~55 MB (500k rows): peak traced memory stays a small fraction of the file."""
    size = _write_log(tmp_path / "big.csv", 500_000)
    rows, peak = _peak_bytes(tmp_path / "big.csv")
    assert rows == 500_000 and size > 50e6
    assert peak < 0.75 * size and peak / rows < 100, (peak, size, peak / rows)


def test_cli_inspect_applies_and_sets_the_plausibility_limit(tmp_path, capsys):
    from agent.cli.main import main

    p = tmp_path / "fast.csv"
    p.write_text("station,valid, tmpc ,  dwpc ,  drct ,  sknt ,  mslp ,  p01m\n"
                 "CLE,2010-10-23 00:51,7,1,190,10,1021,M\nCLE,2010-10-23 01:51,7,1,190,150,1021,M\n"
                 "CLE,2010-10-23 02:51,7,1,190,12,1021,M\n")
    assert main(["wind", "inspect", str(p)]) == 2
    assert "line 3: sknt 150 kt is above the plausibility limit of 100 kt" in capsys.readouterr().err
    assert main(["wind", "inspect", str(p), "--max-speed-kt", "200", "--json"]) == 0
    assert main(["wind", "inspect", str(p), "--max-speed-kt", "inf", "--json"]) == 0
    assert main(["wind", "inspect", str(p), "--max-speed-kt", "0"]) == 2
