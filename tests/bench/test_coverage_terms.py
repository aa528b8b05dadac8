"""``ewr bench coverage --terms`` and ``--fit-space``: the per-edge claim's error split into its sources, and
the structure function's calibration on the shipped logs. Small seeded runs; the real estimator, truth field
and decision pipeline (agent.core.pipeline), nothing mocked."""

from __future__ import annotations

import numpy as np
import pytest

from bench import coverage as cov
from bench.estimator import LOG_DIR, load_params, read_log

LOG = "iem_asos_MSP_2010-10-23_28_storm.csv"


@pytest.fixture(scope="module")
def rows():
    from agent.config import load_agent_config

    wm = load_agent_config().wind_map
    out = cov.fly(read_log(LOG_DIR / LOG), load_params(), seed=7, duration_s=240.0, speedup=1.0, every_s=20.0,
                  edges_per_eval=12, arrival_speed_m_s=10.0, structure=wm.structure_function(0.95),
                  eps_per_km_m_s=0.6, wind_map=wm)["rows"]
    assert out.shape[0] > 50 and out.shape[1] == len(cov.COLS)
    return out


def test_the_error_parts_add_up_to_the_error(rows):
    """Triangle inequalities of the decomposition: |truth - W_hat| <= e_uav + e_space + e_age and
    e_uav <= e_est + e_turb + e_track (each part is one leg of the chain estimate -> felt mean -> track
    mean -> the field at the UAV -> the edge now -> the edge at its flight time -> the wind felt over it)."""
    c = cov.C
    assert np.all(rows[:, c["err"]] <= rows[:, c["e_uav"]] + rows[:, c["e_space"]] + rows[:, c["e_age"]]
                  + rows[:, c["e_edge_turb"]] + 1e-9)
    assert np.all(rows[:, c["err_mean"]] <= rows[:, c["e_uav"]] + rows[:, c["e_space"]] + rows[:, c["e_age"]] + 1e-9)
    assert np.all(rows[:, c["e_uav"]] <= rows[:, c["e_est"]] + rows[:, c["e_turb"]] + rows[:, c["e_track"]] + 1e-9)
    shared = np.sqrt(rows[:, c["eps"]] ** 2 + rows[:, c["var"]] ** 2 + rows[:, c["r_track"]] ** 2)
    radius = np.sqrt(shared ** 2 + rows[:, c["r_space"]] ** 2 + rows[:, c["r_age"]] ** 2 + rows[:, c["r_edge_turb"]] ** 2)
    assert np.allclose(rows[:, c["r_structure"]], radius)


def test_terms_summary(rows):
    t = cov.terms(rows)
    assert set(t) <= {"near", "far"} and "far" in t
    for part, d in t.items():
        m = (rows[:, 0] < cov.NEAR_KM) == (part == "near")
        assert d["n"] == int(m.sum())
        assert d["coverage"] == pytest.approx(float((rows[m, 1] <= rows[m, 3]).mean()))
        assert d["p95_err"] == pytest.approx(float(np.percentile(rows[m, 1], 95)))
        assert d["dominant"] in ("shared", "r_space", "r_age", "r_edge_turb")


def test_regime_row_prints_terms(capsys):
    assert cov.main(["--regimes", "steady", "--flights", "1", "--flight-s", "180", "--every", "20", "--edges", "8",
                     "--terms"]) in (0, 1)
    out = capsys.readouterr().out
    assert "steady" in out and "error p95" in out and "dominant" in out


def test_the_structure_function_covers_the_shipped_logs_spatial_structure():
    """The calibration (``--fit-space``) at a small size (10 worlds per log): 93-98 % of the spatial errors
    covered at the 95 % claim by the shipped [wind_map], no distance bin under 90 % (the full fit, 40 worlds:
    94.6-96.9 % per bin), and the speed-blind function of the same absolute part misses near edges in strong
    wind (the gust zones scale the mean speed)."""
    from agent.config import load_agent_config

    sf = load_agent_config().wind_map.structure_function(0.95)
    rows = cov.space_samples(worlds=10, times=5, edges=30)
    tab = cov.space_fit_table(rows, sf)
    assert len(tab) == len(cov.SPACE_BINS_KM)
    assert min(t["covered"] for t in tab) >= 0.90, tab
    pooled = float((rows[:, 1] <= sf.space_radius_m_s(rows[:, 0], rows[:, 2])).mean())
    assert 0.93 <= pooled <= 0.98
    blind = type(sf)(near_m_s_per_km=sf.near_m_s_per_km, near_km=sf.near_km, exponent=sf.exponent, speed_frac=0.0)
    m = (rows[:, 0] < 1.0) & (rows[:, 2] > 9.0)
    aware = float((rows[m, 1] <= sf.space_radius_m_s(rows[m, 0], rows[m, 2])).mean())
    assert float((rows[m, 1] <= blind.space_radius_m_s(rows[m, 0], rows[m, 2])).mean()) < min(0.9, aware)
