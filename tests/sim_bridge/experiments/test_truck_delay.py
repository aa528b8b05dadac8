"""The late truck in the campaign's physics mission (issue 11.4): the truck becomes late as a UAV heads to its
stop, and later still while it holds there; the revised windows reach the sortie driver at once and EWR
never hovers past its budget: it waits and lands on the truck when the wait fits, diverts when it does not. Seeded worlds; the regression case
shows the check fails when the hover at the certified target is left unchecked."""

from __future__ import annotations


import numpy as np
import pytest

from agent.adapters.toml_config import load_model_params
from agent.core.errors import ConfigError
from agent.core.estimation.params import EstimatorParams
from agent.core.planners.ewr import EWRPlanner
from agent.core.scenario import generate_scenario
from sim_bridge.experiments import fast_mission as fm
from sim_bridge.params import load_sim_config
from sim_bridge.wind.logs import read_wind_log
from tests.paths import needs_shared_wind, wind_log


@pytest.fixture(scope="module")
def world():
    series = read_wind_log(wind_log("iem_asos_CLE_2010-10-23_28_storm.csv"))
    return load_model_params(None), load_sim_config(None), EstimatorParams(), series


def _setup(series, seed: int) -> fm.MissionSetup:
    return fm.MissionSetup(generate_scenario(10, 2, seed=seed), series, 3600.0 * (10 + seed), 1.0, 100 + seed, "px4",
                           100.0)


NO_TRUCK_LAUNCH = fm.FidelityParams(truck_launch=False)   # UAVs relaunch where they landed: they meet the
# truck at stops ahead of it (with truck launches they mostly return to the stop the truck dwells at, which a
# delay only keeps open longer)
LATE = fm.TruckDelay(400.0)                          # late when the first UAV turns back toward a truck stop
LATER = [fm.TruckDelay(150.0), fm.TruckDelay(3000.0, trigger="hold")]   # ... and far later once one holds there


def _check(r):
    tk = r.truck
    hit = [x for x in tk["sorties"] if x["affected"] and x["hold_decisions"]]
    assert hit, "no sortie met the late truck at a stop"
    assert tk["over_budget"] == 0, [x for x in tk["sorties"] if x["over_budget"]]
    assert tk["landed_without_truck"] == 0            # every landing on a stop: the truck was really there
    assert tk["return_failures"] == 0 and r.outcome != "return_failure"
    assert all(x["min_hover_slack_s"] is None or x["min_hover_slack_s"] >= 0.0 for x in tk["sorties"])
    return hit[0]


def test_late_schedule_shifts_what_is_ahead_of_the_truck():
    sc = generate_scenario(10, 2, seed=1)
    arr, dep = sc.truck_arrive_s, sc.truck_depart_s
    at = float(arr[2]) + 10.0                     # the truck dwells at stop 2
    late = fm.late_schedule(sc, at, 500.0)
    np.testing.assert_array_equal(late.truck_arrive_s[:3], arr[:3])          # passed, and the one it is at
    np.testing.assert_array_equal(late.truck_depart_s[:2], dep[:2])
    assert late.truck_depart_s[2] == dep[2] + 500.0                          # ... departs later
    np.testing.assert_array_equal(late.truck_arrive_s[3:], arr[3:] + 500.0)
    assert late.truck_return_s == sc.truck_return_s + 500.0
    with pytest.raises(ConfigError, match="delay_s"):
        fm.TruckDelay(0.0, 100.0)


def test_ewr_waits_within_its_hover_budget_or_diverts(world):
    params, sim, est, series = world
    setup = _setup(series, 1)
    # 400 s late: the UAV heading to the stop arrives before the truck, the wait fits: it waits and lands on it
    late = _check(fm.run_mission(setup, "EWR", params, sim, est, NO_TRUCK_LAUNCH, truck_delay=LATE))
    assert late["kind"] == "waited" and late["landed_on_truck"] and late["hold_s"] > 300.0
    # then 3000 s more while it holds there (longer than any hover budget): it re-certifies and diverts
    later = _check(fm.run_mission(setup, "EWR", params, sim, est, NO_TRUCK_LAUNCH, truck_delay=LATER))
    assert later["kind"] == "diverted" and later["hold_s"] < 60.0


def test_unchecked_hover_at_the_certified_target_fails_the_check(world, monkeypatch):
    """Regression: with the hover at the certified return target unchecked (the branch that held until the
    window opened whatever it cost), the late truck makes the UAV hover past its budget."""
    params, sim, est, series = world
    monkeypatch.setattr(EWRPlanner, "_hover_fits", lambda self, ctx, obs, v, budget_wh: True)
    r = fm.run_mission(_setup(series, 1), "EWR", params, sim, est, NO_TRUCK_LAUNCH, truck_delay=LATER)
    assert r.truck["over_budget"] > 0
    assert min(x["min_hover_slack_s"] for x in r.truck["sorties"] if x["min_hover_slack_s"] is not None) < 0.0


@needs_shared_wind
def test_campaign_truck_delay_section(tmp_path):
    from sim_bridge.experiments.campaign.config import load_campaign_config, trial_specs

    base = (tmp_path / "c.toml")
    base.write_text("[campaign]\ntrials = 3\nmethods = [\"EWR\"]\n[truck_delay]\nenabled = true\ntrials = 2\n"
                    "methods = [\"EWR\", \"D* Lite\"]\nat_min_s = 600.0\nat_max_s = 900.0\n")
    cfg = load_campaign_config(base)
    specs = [s for s in trial_specs(cfg) if s.experiment == "truck_delay"]
    assert [(s.method, s.trial) for s in specs] == [("EWR", 0), ("D* Lite", 0), ("EWR", 1), ("D* Lite", 1)]
    ats = [cfg.truck_delay.at_s(cfg.campaign.seed, i) for i in range(2)]
    assert all(600.0 <= a <= 900.0 for a in ats) and ats[0] != ats[1]
    assert ats == [cfg.truck_delay.at_s(cfg.campaign.seed, i) for i in range(2)]      # a pure function of the seed
    off = load_campaign_config(None)
    assert not off.truck_delay.enabled and not [s for s in trial_specs(off) if s.experiment == "truck_delay"]
    bad = tmp_path / "bad.toml"
    bad.write_text("[truck_delay]\ndelai_s = 5.0\n")
    with pytest.raises(ConfigError, match=r"bad.toml.*truck_delay.*delai_s"):
        load_campaign_config(bad)
    bad.write_text("[truck_delay]\nat_min_s = 900.0\nat_max_s = 100.0\n")
    with pytest.raises(ConfigError, match=r"truck_delay.*at_max_s"):
        load_campaign_config(bad)
