"""The operations climate (sim_bridge/experiments/campaign/climate.py, configs/climate.toml) and the operators'
frontier: sunrise and sunset, the gap rule, seasons, the starts the campaign draws on the real years, the
frontier's verdict, and one tiny campaign through the CLI (main + stress + frontier)."""

from __future__ import annotations

import calendar
import dataclasses
import json
import math

import numpy as np
import pytest

from agent.core.errors import ConfigError
from sim_bridge.experiments.campaign import climate as cl
from sim_bridge.experiments.campaign.config import ClimateParams, FrontierParams
from sim_bridge.wind.series import WindSeries
from tests.paths import REPO, needs_shared_climate, needs_shared_wind


def _day(y, m, d):
    return float(calendar.timegm((y, m, d, 0, 0, 0, 0, 0, 0)))


@pytest.mark.parametrize("date, lat, lon, rise_utc_h, set_utc_h", [
    ((2013, 6, 21), 40.64, -73.78, 9 + 25 / 60, 24 + 31 / 60),     # New York, summer solstice: 05:25 / 20:31 EDT
    ((2013, 12, 21), 40.64, -73.78, 12 + 17 / 60, 21 + 32 / 60),   # winter solstice: 07:17 / 16:32 EST
    ((2017, 3, 20), 45.59, -122.60, 14 + 11 / 60, 26 + 21 / 60),   # Portland, equinox: 07:11 / 19:21 PDT
])
def test_sunrise_and_sunset_match_published_times(date, lat, lon, rise_utc_h, set_utc_h):
    d0 = _day(*date)
    r, s = cl.sun_times_utc_s(d0, lat, lon)
    assert abs((r - d0) / 3600 - rise_utc_h) < 5 / 60 and abs((s - d0) / 3600 - set_utc_h) < 5 / 60
    r, s = cl.sun_times_utc_s(_day(2013, 6, 21), 80.0, 0.0)            # polar day
    assert s - r == cl.DAY_S
    r, s = cl.sun_times_utc_s(_day(2013, 12, 21), 80.0, 0.0)           # polar night: no hours
    assert s == r


def test_seasons():
    assert [cl.season_of(_day(2013, m, 15)) for m in (1, 4, 7, 10, 12)] == ["DJF", "MAM", "JJA", "SON", "DJF"]
    assert cl.season_of(_day(2013, 7, 15), lat_deg=-33.9) == "DJF"


def _year_with_gaps():
    t = np.arange(_day(2013, 1, 1), _day(2014, 1, 1), 3600.0)
    keep = np.ones(t.size, bool)
    keep[500:517] = False                       # a 17 h gap (the one that made the old campaign refuse a year)
    keep[3000:3002] = False                     # a 3 h gap: bridged
    keep[6000:6240] = False                     # ten days missing
    t = t[keep]
    n = t.size
    return WindSeries("TST", "<test>", t, np.full(n, 4.0), np.full(n, 270.0), np.full(n, np.nan), np.zeros(n, bool))


def test_starts_are_in_daylight_and_never_on_or_across_a_long_gap():
    s = _year_with_gaps()
    cp = ClimateParams(enabled=True, max_gap_s=10800.0, daylight="sun", stations=(("TST", 40.69, -74.17),))
    gaps = cl.long_gaps(s.t_s, cp.max_gap_s)
    assert len(gaps[0]) == 2                    # the 17 h gap and the ten days; the 3 h gap is bridged
    H = 3 * 3600.0
    rng = np.random.default_rng(4)
    starts = [cl.draw_start_s(s, H, cp, (40.69, -74.17), rng) for _ in range(400)]
    for t0 in starts:
        a, b = gaps
        assert not np.any((t0 < b) & (t0 + H > a)) and s.t_s[0] <= t0 and t0 + H <= s.t_s[-1]
        d0 = math.floor(t0 / cl.DAY_S) * cl.DAY_S
        spans = [cl.sun_times_utc_s(d, 40.69, -74.17) for d in (d0 - cl.DAY_S, d0)]
        assert any(r <= t0 <= z for r, z in spans)       # after sunrise and before sunset (local day)
    months = {cl.season_of(t) for t in starts}
    assert months == {"DJF", "MAM", "JJA", "SON"}         # the whole year
    assert cl.draw_start_s(s, H, cp, (40.69, -74.17), np.random.default_rng(9)) == \
        cl.draw_start_s(s, H, cp, (40.69, -74.17), np.random.default_rng(9))
    fixed = dataclasses.replace(cp, daylight="fixed", fixed_hours_utc=(13.0, 15.0))
    for _ in range(50):
        t0 = cl.draw_start_s(s, H, fixed, None, rng)
        assert 13.0 <= (t0 % cl.DAY_S) / 3600 < 15.0
    short = WindSeries("TST", "<short>", s.t_s[:2], s.speed_m_s[:2], s.dir_from_deg[:2], s.gust_m_s[:2],
                       s.variable[:2])
    with pytest.raises(ConfigError, match="no start in"):
        cl.draw_start_s(short, H, dataclasses.replace(cp, draws=20), (40.69, -74.17), rng)


def test_station_coordinates_from_the_config_or_the_log(tmp_path):
    cp = ClimateParams(stations=(("EWR", 40.69, -74.17),))
    assert cl.station_lat_lon(cp, "EWR") == (40.69, -74.17)
    p = tmp_path / "x.csv"
    p.write_text("station,valid,lon,lat,drct,sknt,gust\nBOS,2020-01-01 00:54,-71.01,42.36,270.00,8.00,M\n")
    assert cl.station_lat_lon(cp, "BOS", str(p)) == (42.36, -71.01)
    with pytest.raises(ConfigError, match="no latitude and longitude for station 'ORD'"):
        cl.station_lat_lon(cp, "ORD", str(tmp_path / "none.csv"))
    assert cl.station_lat_lon(dataclasses.replace(cp, daylight="any"), "ORD") is None


@needs_shared_climate
@needs_shared_wind
def test_climate_config_draws_daylight_starts_over_the_real_years():
    from sim_bridge.experiments.campaign import trial as T
    from sim_bridge.experiments.campaign.config import load_campaign_config, trial_specs

    cfg = load_campaign_config(REPO / "configs" / "climate.toml")
    ctx = T.WorkerContext.load(cfg)                 # a year with a 17 h gap is not refused
    specs = [s for s in trial_specs(cfg, ["main"]) if s.method == "EWR" and s.budget_pct == 100.0][:21]
    seen = set()
    for s in specs:
        setup, ws, series = T._setup(cfg, s, ctx)
        t0 = float(series.t_s[0]) + setup.start_offset_s
        H = T.mission_horizon_s(cfg, setup.scenario)
        a, b = cl.long_gaps(series.t_s, cfg.climate.max_gap_s)
        assert not np.any((t0 < b) & (t0 + H > a))
        lat, lon = cl.station_lat_lon(cfg.climate, series.station, series.source)
        d0 = math.floor(t0 / cl.DAY_S) * cl.DAY_S
        assert any(r <= t0 <= z for r, z in (cl.sun_times_utc_s(d, lat, lon) for d in (d0 - cl.DAY_S, d0)))
        seen.add(series.station)
        other = T._setup(cfg, dataclasses.replace(s, method="Online-Replan", budget_pct=50.0), ctx)[0]
        assert other.start_offset_s == setup.start_offset_s      # paired across methods and budgets
    assert seen == {"EWR", "JFK", "PDX"}
    assert cfg.stress_log_paths and len(trial_specs(cfg, ["stress"])) == 20 * 2 * 8


def test_frontier_verdict():
    from sim_bridge.experiments.campaign.stats import frontier_summary

    fp = FrontierParams(enabled=True, baselines=("SP-NoWind",), reserves_pct=(10.0, 30.0), wind_limits=(0.4,),
                        claim_levels=(0.8, 0.95), budgets_pct=(100.0,), trials=10)
    outcome = {"SP-NoWind R10": (9, 1), "SP-NoWind R30": (7, 0), "SP-NoWind W0.4": (6, 0),
               "EWR conf 0.8": (8, 0), "EWR conf 0.95": (5, 0)}     # (successes, return failures) of 10
    rows = []
    for m, (ns, nf) in outcome.items():
        for i in range(10):
            o = "success" if i < ns else ("return_failure" if i < ns + nf else "safe_abort")
            rows.append({"method": m, "budget_pct": 100.0, "success": int(o == "success"),
                         "return_failure": int(o == "return_failure"), "safe_abort": int(o == "safe_abort"),
                         "m_min_wh": 1.0, "deliveries": 1, "assigned": 1, "energy_used_wh": 1.0, "est_err_m_s": None})
    cfg = type("C", (), {"frontier": fp})()
    d = frontier_summary(cfg, rows)["budgets"]["B=100"]
    assert d["baseline_frontier"] == ["SP-NoWind R10", "SP-NoWind R30"]     # W0.4 is dominated by R30
    assert d["best_baseline_at_limit"]["method"] == "SP-NoWind R30" and d["best_ewr_at_limit"]["method"] == "EWR conf 0.8"
    assert d["ewr_on_or_above_frontier"] is True
    rows = [r for r in rows if r["method"] != "EWR conf 0.8"]
    d = frontier_summary(cfg, rows)["budgets"]["B=100"]
    assert d["ewr_on_or_above_frontier"] is False and "EWR conf 0.95" in d["verdict"]


TINY = """
[campaign]
trials = 1
methods = ["EWR", "Online-Replan", "Clairvoyant-EWR"]
budgets_pct = [100.0]
customers = 6

[wind]
logs = ["../shared/data/climate/iem_asos_EWR_2013_hourly.csv", "../shared/data/climate/iem_asos_PDX_2016-08_2017-07_hourly.csv"]
max_gap_s = 1e7

[climate]
enabled = true
stations = [["EWR", 40.6925, -74.1687], ["PDX", 45.5887, -122.5975]]
stress_logs = ["../shared/data/wind/iem_asos_CLE_*_storm.csv"]
stress_trials = 1

[lambda_sensitivity]
enabled = false

[scalability]
enabled = false

[snapshots]
enabled = false

[frontier]
baselines = ["Online-Replan"]
reserves_pct = [30.0]
wind_limits = [0.3]
claim_levels = [0.8]
budgets_pct = [100.0]
"""


@needs_shared_climate
@needs_shared_wind
def test_tiny_climate_campaign_with_stress_line_and_frontier(tmp_path, capsys):
    from agent.cli.main import main

    cfg = tmp_path / "c.toml"
    cfg.write_text(TINY)
    out = tmp_path / "out"
    assert main(["campaign", "--config", str(cfg), "--out", str(out), "--trials", "2", "--jobs", "1", "--quiet",
                 "--only", "main,stress,frontier"]) == 0
    s = json.loads((out / "summary.json").read_text())
    c = s["climate"]["budgets"]["B=100"]
    assert set(c["per_station"]) == {"EWR", "PDX"} and c["all"]["EWR"]["trials"] == 2
    assert sum(v["EWR"]["trials"] for v in c["per_season"].values()) == 2
    assert s["stress"]["budgets"]["B=100"]["EWR"]["trials"] == 1
    fb = s["frontier"]["budgets"]["B=100"]
    assert [m["method"] for m in fb["members"]] == ["Online-Replan R30", "Online-Replan W0.3", "EWR conf 0.8"]
    assert isinstance(fb["ewr_on_or_above_frontier"], bool)
    assert set(s["targets"]["issue21"]["budgets"]["B=100"]) >= {"r_fail_at_most_1", "on_or_above_frontier"}
    md = (out / "tables.md").read_text()
    for needle in ("Operations climate", "per station", "per season", "Stress line", "operators' frontier",
                   "Issue 21 targets"):
        assert needle in md
    assert (out / "frontier.png").stat().st_size > 10_000 and "EWR conf 0.8" in (out / "frontier.md").read_text()
    import csv
    with (out / "trials.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    main_rows = [r for r in rows if r["experiment"] == "main"]
    assert all(r["season"] in ("DJF", "MAM", "JJA", "SON") and r["start_utc"] for r in main_rows)
    fr = [r for r in rows if r["experiment"] == "frontier"]
    for t in ("0", "1"):       # the frontier flies the main worlds: the same start, scenario and wind seed
        w = {(r["start_utc"], r["scenario_seed"], r["wind_seed"]) for r in main_rows + fr if r["trial"] == t}
        assert len(w) == 1
