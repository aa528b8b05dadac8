"""``ewr bench coverage --fleet K``: the fleet table's structure, and coverage computed from the samples.

Small seeded runs (a couple of simulated minutes) on one shipped log; the real estimator, truth field,
FleetWindMap and agent.core.pipeline.decision_inputs, nothing mocked.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from bench import coverage as cov
from bench.estimator import HOLDOUT, LOG_DIR, load_params, read_log

LOG = "iem_asos_MSP_2010-10-23_28_storm.csv"


def _recompute(rows: np.ndarray) -> dict:
    """Coverage by a plain loop over the samples (independent of summarize_fleet's vector code)."""
    cnt = {}
    for d, es, rs, ef, rf, *_ in rows:
        part = "near" if d < cov.NEAR_KM else "far"
        for name, e, r in (("single", es, rs), ("fleet", ef, rf)):
            n, k = cnt.get((name, part), (0, 0))
            cnt[(name, part)] = (n + 1, k + (e <= r))
    return {f"{name}_{part}": k / n for (name, part), (n, k) in cnt.items()}


def test_summarize_fleet_counts_the_samples():
    rng = np.random.default_rng(5)
    n = 400
    rows = np.stack([rng.uniform(0, 5, n), rng.uniform(0, 3, n), rng.uniform(0, 3, n), rng.uniform(0, 3, n),
                     rng.uniform(0, 3, n), rng.uniform(0, 1, n), np.where(rng.random(n) < 0.3, 0.0, 0.5)], axis=1)
    r = cov.summarize_fleet(rows)
    want = _recompute(rows)
    for k, v in want.items():
        assert r[k] == pytest.approx(v, abs=1e-12), k
    assert r["fleet_shared_claimed"] == pytest.approx(float(np.mean(rows[:, 6] > 0)), abs=1e-12)
    assert r["fleet_mean_shared_m_s"] == pytest.approx(float(np.mean(rows[:, 6])), abs=1e-12)
    assert r["samples_near"] + r["samples_far"] == n
    assert r["samples_near"] == int((rows[:, 0] < 1.0).sum())
    # a larger fleet radius covers more: the number follows the samples
    rows2 = rows.copy()
    rows2[:, 4] *= 2.0
    assert cov.summarize_fleet(rows2)["fleet_far"] > r["fleet_far"]
    assert cov.summarize_fleet(rows2)["single_far"] == r["single_far"]


@pytest.fixture(scope="module")
def fleet_run():
    series = read_log(LOG_DIR / LOG)
    from agent.adapters.toml_config import load_model_params
    from agent.core.wind import StructureFunction

    params = load_params()
    mp = load_model_params()
    kw = dict(seed=3, n_uavs=2, cluster_m=500.0, duration_s=150.0, speedup=1.0, every_s=30.0, publish_s=2.0,
              edges_per_eval=25, arrival_speed_m_s=10.0, structure=StructureFunction(confidence=params.confidence))
    return cov.fly_fleet(series, params, mp, **kw)["rows"], cov.fly_fleet(series, params, mp, **kw)["rows"]


def test_fleet_rows_are_seeded_and_computed(fleet_run):
    rows, again = fleet_run
    assert rows.ndim == 2 and rows.shape[1] == 7 and rows.shape[0] >= 50      # >= 2 converged evaluations
    np.testing.assert_array_equal(rows, again)                                  # seeded: same samples
    d, es, rs, ef, rf, other, shared = rows.T
    assert np.all(shared >= 0.0) and np.all(shared <= rf + 1e-12)              # never above an edge's radius
    assert np.all((d >= 0) & (d <= 5.0))
    assert np.all(es >= 0) and np.all(ef >= 0) and np.all(rs > 0) and np.all(rf > 0)
    assert np.all(other <= 1.0)                                                 # clustered within ~1 km
    # the fleet ball is the fused map's, not the single UAV's (different radii and means)
    assert not np.allclose(rf, rs) and not np.allclose(ef, es)
    # per-edge radii grow with distance from the reference UAV in both models
    assert np.corrcoef(d, rf)[0, 1] > 0.5 and np.corrcoef(d, rs)[0, 1] > 0.5
    r = cov.summarize_fleet(rows)
    for k, v in _recompute(rows).items():
        assert r[k] == pytest.approx(v, abs=1e-12), k


def test_the_agents_fleet_wind_has_the_arrival_term():
    """decision_inputs (what the agent and this bench decide on) widens each edge's disk with the time the
    deciding UAV needs to get there: wider than with the term off, most at the farthest edge."""
    import dataclasses
    import types

    from agent.adapters.toml_config import load_fleet_wind_params, load_model_params
    from agent.core.estimation.fleet_wind import WindObservation
    from agent.core.pipeline import decision_inputs

    mp = load_model_params()
    obs = [dataclasses.asdict(WindObservation(f"uav{i}", 50.0, 200.0 * i, -100.0 * i, 6.0 - i, 1.0, 0.04, 1.0))
           for i in range(3)]
    rng = np.random.default_rng(2)
    a = rng.uniform(-4000, 4000, (12, 2))
    g = types.SimpleNamespace(ne_m=np.concatenate([a, a + 300.0]), src=np.arange(12), dst=np.arange(12) + 12,
                              n_edges=12)
    fp0 = dataclasses.replace(load_fleet_wind_params(), arrival_age_q_m2_s3=0.0)
    with_term = decision_inputs(g, mp, {"t_s": 50.0}, (0.0, 0.0), None, None, obs, load_fleet_wind_params())
    ref = decision_inputs(g, mp, {"t_s": 50.0}, (0.0, 0.0), None, None, obs, fp0)
    np.testing.assert_array_equal(with_term.mean_ne_m_s, ref.mean_ne_m_s)
    assert with_term.eps_m_s.mean() > ref.eps_m_s.mean()
    d = np.hypot(*(0.5 * (g.ne_m[g.src] + g.ne_m[g.dst])).T)
    grow = with_term.eps_m_s - ref.eps_m_s
    assert grow[np.argmax(d)] > 0.0


def test_fleet_table_and_json(tmp_path, capsys):
    out = tmp_path / "fleet.json"
    rc = cov.main(["--fleet", "2", "--flights", "1", "--flight-s", "90", "--every", "30", "--edges", "10",
                   "--logs", LOG, "--json", str(out)])
    assert rc == 0
    text = capsys.readouterr().out.splitlines()
    assert "flt near" in text[1] and "sgl far" in text[1]
    rows = json.loads(out.read_text())
    assert rows[0]["log"] == LOG and rows[0]["holdout"] is False and rows[0]["n_uavs"] == 2
    assert rows[0]["shared_fraction"] == 0.0 and rows[0]["fleet_mean_shared_m_s"] == 0.0   # the shipped claim
    assert text[2].startswith(LOG)
    if HOLDOUT.exists():                        # the hold-out log on its own line, after the shipped ones
        assert len(rows) == 2 and rows[1]["holdout"] is True and text[3].startswith("[holdout] ")
    for r in rows:
        for k in ("single_near", "single_far", "fleet_near", "fleet_far", "fleet_shared_claimed"):
            assert math.isnan(r[k]) or 0.0 <= r[k] <= 1.0
        assert r["samples_near"] + r["samples_far"] > 0


@pytest.mark.parametrize("argv,what", [(["--fleet", "1"], "--fleet 1"), (["--fleet", "2", "--cluster-m", "0"],
                                                                       "--cluster-m"),
                                       (["--fleet", "2", "--publish", "60"], "--publish"),
                                       (["--fleet", "2", "--shared-fraction", "1.5"], "--shared-fraction")])
def test_fleet_bad_arguments(argv, what, capsys):
    assert cov.main(argv + ["--logs", LOG]) == 2
    err = capsys.readouterr().err
    assert what in err and err.count("\n") == 1
