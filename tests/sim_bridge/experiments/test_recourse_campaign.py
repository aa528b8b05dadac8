"""Recourse in the campaign (sim_bridge/experiments/fast_mission.py with agent.core.sortie.RecoursePolicy):
paired worlds flown with recourse off and on; a refused customer is retried or handed back, counted, and
recourse never turns a world without a return failure into one with. The tables count refusals by the
check that decided them."""

from __future__ import annotations

import dataclasses

import pytest

from agent.adapters.toml_config import load_model_params
from agent.config import AgentConfig
from agent.core.estimation.params import EstimatorParams
from agent.core.scenario import generate_scenario
from agent.core.sortie import RecoursePolicy
from sim_bridge.experiments import fast_mission as fm
from sim_bridge.params import load_sim_config
from sim_bridge.wind.logs import read_wind_log
from tests.paths import wind_log

ON = AgentConfig()
OFF = dataclasses.replace(ON, recourse=RecoursePolicy(max_retries=0, hand_back=False))


@pytest.fixture(scope="module")
def world():
    series = read_wind_log(wind_log("iem_asos_CLE_2010-10-23_28_storm.csv"))
    return load_model_params(None), load_sim_config(None), EstimatorParams(), series


def _pair(world, seed: int, budget: float):
    params, sim, est, series = world
    sc = generate_scenario(10, 2, seed=seed)
    setup = fm.MissionSetup(sc, series, 3600.0 * (seed * 3 % 40), 1.0, 17 + seed, "px4", budget)
    return (fm.run_mission(setup, "EWR", params, sim, est, agent=OFF),
            fm.run_mission(setup, "EWR", params, sim, est, agent=ON))


def _consistent(r):
    rc = r.recourse
    assert rc["refusals"] == sum(r.refusal_checks.values())
    assert rc["retried_delivered"] <= rc["retried"] and rc["handed_delivered"] <= rc["handed_back"]
    assert set(r.refusal_checks) <= {"filter", "margin", "lookahead", "returning"}


@pytest.mark.parametrize("seed, budget, key", [(11, 100.0, "retried_delivered"), (24, 100.0, "handed_delivered")])
def test_recourse_delivers_refused_customers_on_paired_worlds(world, seed, budget, key):
    off, on = _pair(world, seed, budget)
    _consistent(off)
    _consistent(on)
    assert off.recourse["refusals"] >= 1 and off.recourse["retried"] == off.recourse["handed_back"] == 0
    assert on.recourse[key] >= 1                        # a refused customer delivered by recourse
    assert on.deliveries > off.deliveries
    assert on.outcome != "return_failure" and off.outcome != "return_failure"
    # the first sorties of every UAV are the same worlds: recourse only adds sorties after them
    assert on.sorties > off.sorties


def test_a_handed_back_delivery_makes_the_trial_a_success(world):
    off, on = _pair(world, 24, 100.0)
    assert off.outcome == "safe_abort" and on.outcome == "success"
    assert on.deliveries == on.assigned


@pytest.mark.parametrize("seed", [10, 12])
def test_recourse_never_adds_a_return_failure(world, seed):
    """Seed 10 at B = 50 was the world where a handed-back delivery launched from a truck stop the truck left
    before the launch decision and was lost (80 Wh from the depot). Launches are now covered twice: by
    ``next_launch(decision_s=...)`` for every sortie (tests/agent/core/test_launch.py fails on the old rule)
    and by ``launch_decision_covered`` for recourse (tests/agent/core/test_recourse.py); this world no
    longer reaches the hole since decisions use the window-mean wind, so here the paired property alone."""
    off, on = _pair(world, seed, 50.0)
    _consistent(off)
    _consistent(on)
    assert on.outcome != "return_failure", on.crash_reason
    assert off.outcome != "return_failure", off.crash_reason
    assert on.deliveries >= off.deliveries


def test_the_tables_count_refusals_by_deciding_check_and_recourse():
    from sim_bridge.experiments.campaign.report import recourse_tables
    from sim_bridge.experiments.campaign.stats import aggregate
    from sim_bridge.experiments.campaign.trial import RECOURSE_COLUMNS

    base = {"success": 0, "return_failure": 0, "safe_abort": 1, "m_min_wh": 1.0, "planning_ms_mean": 1.0,
            "deliveries": 6, "assigned": 7, "energy_used_wh": 10.0, "est_err_m_s": 0.5}
    rows = [dict(base, refusals=3, refused_filter=1, refused_margin=0, refused_lookahead=2, refused_other=0,
                 retried=1, retried_delivered=1, handed_back=1, handed_delivered=0, handed_to_truck=1),
            dict(base, refusals=1, refused_filter=0, refused_margin=1, refused_lookahead=0, refused_other=0,
                 retried=0, retried_delivered=0, handed_back=1, handed_delivered=1, handed_to_truck=0),
            dict(base)]                                  # a row of an older store: no recourse columns
    a = aggregate(rows)
    assert {k: a[k] for k in RECOURSE_COLUMNS} == {
        "refusals": 4, "retried": 1, "retried_delivered": 1, "handed_back": 2, "handed_delivered": 1,
        "handed_to_truck": 1, "refused_filter": 1, "refused_margin": 1, "refused_lookahead": 2, "refused_other": 0}
    text = "\n".join(recourse_tables({"main": {"B=100": {"EWR": a}}}))
    assert "Refusals by deciding check and recourse, B=100" in text
    assert "| EWR | 3 | 4 | 1 | 1 | 2 | 0 | 1 | 1 | 2 | 1 | 1 |" in text
