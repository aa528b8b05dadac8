"""A trial's start offset leaves enough log for its whole mission (large scenarios run 3-15 h)."""

from __future__ import annotations

import dataclasses

import numpy as np

from sim_bridge.experiments.campaign import trial as T
from sim_bridge.experiments.campaign.config import load_campaign_config, trial_specs
from tests.paths import needs_shared_wind  # noqa: E402

pytestmark = needs_shared_wind   # the campaign replays the public wind logs of ../shared/data/wind


def test_every_scalability_offset_leaves_the_mission_its_log():
    cfg = load_campaign_config(None)
    cfg = dataclasses.replace(cfg, scalability=dataclasses.replace(cfg.scalability, trials=3))
    ctx = T.WorkerContext.load(cfg)
    longest = 0.0
    for spec in trial_specs(cfg, ["scalability"]):
        setup, _, series = T._setup(cfg, spec, ctx)
        t = np.asarray(series.t_s, dtype=float)
        need = T.mission_horizon_s(cfg, setup.scenario)
        assert need >= setup.scenario.truck_return_s + T.MISSION_TAIL_S
        assert need >= cfg.wind.horizon_h * 3600.0
        # the log after the offset covers the truck's whole tour and the last flights home
        assert t[0] + setup.start_offset_s + cfg.wind.speedup * need <= t[-1] + 1e-6, spec
        longest = max(longest, setup.scenario.truck_return_s)
    assert longest > 3 * 3600.0     # the large sizes do outlast the 3 h floor: the test sees the case it guards


def test_main_worlds_keep_the_3_h_floor():
    """At the main comparison's size every tour fits in 3 h: its worlds are the ones the floor draws."""
    cfg = load_campaign_config(None)
    ctx = T.WorkerContext.load(cfg)
    for spec in [s for s in trial_specs(cfg, ["main"]) if s.method == "EWR" and s.budget_pct == 100.0][:100]:
        setup, _, _ = T._setup(cfg, spec, ctx)
        assert T.mission_horizon_s(cfg, setup.scenario) == cfg.wind.horizon_h * 3600.0
