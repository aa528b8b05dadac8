"""``ewr bench energy``: per-edge actual / certified energy on the campaign's truth physics, the recorded
ArduCopter SITL legs, and the model family on the DJI Matrice 100 flights (held out)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bench import energy as be
from tests.paths import SHARED_DATA, WIND_DATA

M100 = SHARED_DATA / "energy-m100" / "flights_full.csv"
SITL = SHARED_DATA / "ardupilot-sitl"


def test_summary_counts_inside_edges_above_their_certificate():
    rows = [{"ratio": 0.8, "inside": True, "actual_wh": 0.8, "e_wh": 0.9},
            {"ratio": 1.2, "inside": False, "actual_wh": 1.2, "e_wh": 0.9},
            {"ratio": 1.01, "inside": True, "actual_wh": 1.01, "e_wh": 0.9}]
    s = be.summary(rows)
    assert s["edges"] == 3 and s["inside_exceeded"] == 1 and s["outside"] == 1
    assert s["median_ratio"] == pytest.approx(1.01) and s["worst_ratio"] == pytest.approx(1.2)


def test_no_edge_inside_its_claim_exceeds_its_certified_energy_on_the_campaign_truth():
    """A steady-log world flown by EWR on the campaign's truth physics (seeded): every edge flown to its end
    whose true mean wind stayed in the claim used at most E + dE_W of the core."""
    from agent.adapters.toml_config import load_model_params
    from agent.core.estimation.params import EstimatorParams
    from agent.core.scenario import generate_scenario
    from agent.core.step import graph_and_windows
    from sim_bridge.experiments import fast_mission as fm
    from sim_bridge.params import load_sim_config
    from sim_bridge.wind.logs import read_wind_log

    params, sim = load_model_params(None), load_sim_config(None)
    series = read_wind_log(WIND_DATA / "iem_hfmetar5min_CVG_2024-03-01_tab.txt")
    sc = generate_scenario(6, 1, seed=3)
    setup = fm.MissionSetup(sc, series, 3600.0 * 6, 1.0, 11, "ardupilot", 100.0)
    r = fm.run_mission(setup, "EWR", params, sim, EstimatorParams(), fm.FidelityParams(), trace=True)
    g, _ = graph_and_windows(sc)
    rows = be.mission_edge_rows(r, g, params)
    assert rows, "the world flew no edge: the test measures nothing"
    assert all(x["certified_wh"] > x["e_wh"] > 0 for x in rows)
    inside = [x for x in rows if x["inside"]]
    assert inside and max(x["ratio"] for x in inside) <= 1.0
    # the certificate is not vacuous: each edge used a good part of it
    assert min(x["ratio"] for x in rows) > 0.3


@pytest.mark.skipif(not (SITL / "companion-delivery-wind5.tlog").is_file(),
                    reason=f"recorded ArduCopter SITL sessions not found in {SITL} (../shared/data, EWR_SHARED_DATA)")
def test_arducopter_legs_use_twice_the_configured_power_and_calibration_closes_it():
    """The 2.05x of issue 20: on ArduCopter SITL's `+` copter the power is ~2x the model's P_0 = 180 W on
    every leg; with the model calibrated on the other sessions the upwind legs (time matches) are within 10 %."""
    from agent.core.params import ModelParams

    params = ModelParams()
    some = [x for x in be.SESSIONS if x[1] in ("companion-delivery-wind5.tlog", "companion-flight-wind5.tlog",
                                               "companion-request-data-stream.tlog", "companion-rtl.tlog")]
    legs, notes = be.session_legs(SHARED_DATA, params, some)
    rows = [r for r in be.session_rows(legs, params) if r["autopilot"] == "ardupilot"]
    assert len(rows) == 9
    power = np.array([r["ratio"] / r["time_ratio"] for r in rows])
    assert np.all((power > 1.8) & (power < 2.3))
    matched = [r for r in rows if abs(r["time_ratio"] - 1.0) < 0.05 and r["session"] == "companion-delivery-wind5.tlog"]
    assert matched and all(1.95 < r["ratio"] < 2.2 for r in matched)
    assert all(abs(r["ratio_calibrated"] - 1.0) < 0.1 for r in matched)
    assert any("px4" in n and "no energy measured" in n for n in notes) or not (SHARED_DATA / "px4-sitl").is_dir()


@pytest.mark.skipif(not M100.is_file(), reason=f"DJI Matrice 100 flights not found at {M100} (../shared/data)")
def test_m100_family_held_out_error():
    f = be.m100_fit(M100, seed=20)
    x = f["route family"]
    assert f["flights"] == 181 and x["train"] + x["test"] == 181
    assert x["test_median_rel"] < 0.04 and x["test_worst_rel"] < 0.15
    assert x["baseline_median_rel"] > 3 * x["test_median_rel"]
    assert not math.isnan(x["train_median_rel"])


def test_certificate_tightness_split_is_exact_per_sortie():
    """``ewr bench certificate``: per delivered sortie the terms add up to need - actual, need >= actual."""
    from agent.adapters.toml_config import load_model_params
    from agent.core.estimation.params import EstimatorParams
    from agent.core.scenario import generate_scenario
    from agent.core.step import graph_and_windows
    from bench import certificate as bc
    from sim_bridge.experiments import fast_mission as fm
    from sim_bridge.params import load_sim_config
    from sim_bridge.wind.logs import read_wind_log

    params, sim = load_model_params(None), load_sim_config(None)
    series = read_wind_log(WIND_DATA / "iem_hfmetar5min_CVG_2024-03-01_tab.txt")
    sc = generate_scenario(4, 1, seed=100)
    r = fm.run_mission(fm.MissionSetup(sc, series, 3600.0 * 3, 1.0, 100, "ardupilot", 100.0), "EWR", params, sim,
                       EstimatorParams(), fm.FidelityParams(), trace=True)
    rows = bc.sortie_rows(r, graph_and_windows(sc)[0], params)
    assert rows
    for x in rows:
        assert sum(x["terms_wh"].values()) == pytest.approx(x["need_wh"] - x["actual_wh"], abs=1e-9)
        assert x["terms_wh"]["reserve floor"] == pytest.approx(params.floor_wh)
        assert x["dominant"] in bc.TERMS and x["ratio"] > 1.0 and x["actual_wh"] > 0
