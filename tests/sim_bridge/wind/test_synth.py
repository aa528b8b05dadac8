"""The project's own wind (sim_bridge/wind/synth.py): its statistics are what its docstring says (seeded),
its log reads back through the readers, and the shared-data search rule (sim_bridge/wind/data.py)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from agent.core.errors import ConfigError
from sim_bridge.params import WindProfileParams
from sim_bridge.wind import data as wdata
from sim_bridge.wind import synth
from sim_bridge.wind.field import H20_M, dryden_low_altitude, profile_factor
from sim_bridge.wind.logs import read_wind_log_report

QUIET = dataclasses.replace(synth.SynthWindParams(), front_rate_per_h=0.0, turbulence=False)


def test_ou_mean_speed_has_the_documented_mean_sd_and_correlation():
    p = dataclasses.replace(QUIET, duration_h=24.0 * 400, speed_sd_m_s=1.5, speed_tau_s=3 * 3600.0)
    s = synth.generate(p, seed=11)
    u = s.speed_m_s
    n_eff = len(u) * (1 - math.exp(-p.report_interval_s / p.speed_tau_s)) / (1 + math.exp(-p.report_interval_s / p.speed_tau_s))
    assert abs(u.mean() - p.mean_speed_m_s) < 4 * p.speed_sd_m_s / math.sqrt(n_eff)
    assert abs(u.std() / p.speed_sd_m_s - 1.0) < 0.05
    for lag in (1, 6, 18):                              # 10 min, 1 h, 3 h
        r = np.corrcoef(u[:-lag], u[lag:])[0, 1]
        assert abs(r - math.exp(-lag * p.report_interval_s / p.speed_tau_s)) < 0.03
    assert np.all(np.diff(s.t_s) == p.report_interval_s) and np.all(np.isnan(s.gust_m_s))


def test_direction_drifts_around_its_mean_with_the_documented_spread():
    p = dataclasses.replace(QUIET, duration_h=24.0 * 400, mean_dir_from_deg=350.0, dir_sd_deg=20.0)
    s = synth.generate(p, seed=12)
    d = np.deg2rad(s.dir_from_deg)
    mean = math.degrees(math.atan2(np.sin(d).mean(), np.cos(d).mean())) % 360.0
    dev = (s.dir_from_deg - p.mean_dir_from_deg + 180.0) % 360.0 - 180.0
    assert min(abs(mean - 350.0), 360 - abs(mean - 350.0)) < 3.0        # wraps through north
    assert abs(dev.std() / p.dir_sd_deg - 1.0) < 0.08
    assert np.all((s.dir_from_deg >= 0) & (s.dir_from_deg < 360))


def test_gust_fronts_arrive_at_their_rate_and_jump_the_speed():
    p = dataclasses.replace(QUIET, duration_h=24.0 * 200, front_rate_per_h=0.25, speed_sd_m_s=0.0,
                            front_speed_jump_m_s=5.0, dir_sd_deg=0.0, front_veer_deg=30.0)
    span = p.duration_h * 3600.0
    t = synth.front_times_s(p, np.random.default_rng(5), span)
    lam = p.front_rate_per_h * p.duration_h
    assert abs(len(t) - lam) < 4 * math.sqrt(lam)
    s = synth.generate(p, seed=13)
    excess = s.speed_m_s - p.mean_speed_m_s           # OU sd 0: only the fronts move the speed
    assert excess.min() >= -1e-9 and excess.max() > 0.8 * p.front_speed_jump_m_s
    veer = (s.dir_from_deg - p.mean_dir_from_deg + 180) % 360 - 180
    assert np.allclose(veer / p.front_veer_deg, excess / p.front_speed_jump_m_s, atol=1e-6)   # same front shape
    f = synth.front_shape(p, np.array([-1.0, 0.0, p.front_rise_s / 2, p.front_rise_s, p.front_rise_s + p.front_decay_s]))
    assert np.allclose(f, [0.0, 0.0, 0.5, 1.0, math.exp(-1.0)])


def test_turbulence_is_the_dryden_along_wind_process_and_sets_the_gust_column():
    p = synth.SynthWindParams()
    u_mean = np.full(200_000, 6.0)
    u, sigma = synth.along_wind_turbulence(p, u_mean, np.random.default_rng(3))
    w20 = 6.0 * profile_factor(H20_M, 10.0, WindProfileParams())
    su, _, _, lu, _, _ = dryden_low_altitude(10.0, w20)
    assert np.allclose(sigma, su)
    assert abs(u.std() / su - 1.0) < 0.03 and abs(u.mean()) < 0.05 * su
    lag = 10                                           # 10 s: autocorrelation exp(-U tau / L_u)
    assert abs(np.corrcoef(u[:-lag], u[lag:])[0, 1] - math.exp(-6.0 * lag / lu)) < 0.02
    s = synth.generate(dataclasses.replace(p, front_rate_per_h=0.0), seed=4)
    ex = (s.gust_m_s - s.speed_m_s)[1:]
    assert np.isnan(s.gust_m_s[0]) and np.all(ex >= 0)
    k = ex / (su * s.speed_m_s[1:] / 6.0)              # the peak over 600 one-second samples: about 3 sigma_u
    assert 2.0 < np.median(k) < 4.5


def test_log_reads_back_and_a_seed_fixes_it(tmp_path):
    a = synth.synth_log(tmp_path / "a.csv", seed=7)
    b = synth.synth_log(tmp_path / "b.csv", seed=7)
    c = synth.synth_log(tmp_path / "c.csv", seed=8)
    assert a.read_text() == b.read_text() and a.read_text() != c.read_text()
    s, rep = read_wind_log_report(a)
    g = synth.generate(seed=7)
    assert rep.format == "plain_csv" and s.station == "SYNTH" and s.height_m == 10.0 and len(s) == 73
    assert np.allclose(s.speed_m_s, g.speed_m_s, atol=1e-3) and np.allclose(s.t_s, g.t_s)
    assert np.allclose(s.dir_from_deg, np.round(g.dir_from_deg, 1), atol=0.051)
    assert synth.demo_wind_log(tmp_path, 0).name == "wind_synth_seed0.csv"


def test_bad_parameters_are_errors():
    with pytest.raises(ConfigError, match="speed_tau_s"):
        synth.SynthWindParams(speed_tau_s=0.0)
    with pytest.raises(ConfigError, match="station"):
        synth.SynthWindParams(station="a,b")


def test_shared_data_search_rule(tmp_path, monkeypatch):
    (tmp_path / "wind").mkdir()
    (tmp_path / "wind" / "x.csv").write_text("")
    monkeypatch.setenv(wdata.ENV, str(tmp_path))
    assert wdata.shared_data_dir() == tmp_path
    assert wdata.candidates("../shared/data/wind/x.csv")[0] == tmp_path / "wind" / "x.csv"
    assert wdata.candidates("data/x.csv")[0].as_posix() == "data/x.csv"       # other paths: as given first
    assert "EWR_SHARED_DATA" in wdata.missing_hint("../shared/data/wind/y.csv")
    assert wdata.missing_hint("other.csv") == ""
    with pytest.raises(FileNotFoundError, match="not shipped"):
        wdata.require_shared(tmp_path / "wind" / "nope.csv")


def test_cli_synth_writes_a_readable_log(tmp_path, capsys):
    from agent.cli.main import main

    out = tmp_path / "w.csv"
    assert main(["wind", "synth", "--out", str(out), "--hours", "2", "--seed", "5"]) == 0
    s, rep = read_wind_log_report(out)
    assert len(s) == 13 and rep.format == "plain_csv"
    assert main(["wind", "synth", "--out", str(out), "--hours", "-1"]) == 2
    assert "duration_h" in capsys.readouterr().err
