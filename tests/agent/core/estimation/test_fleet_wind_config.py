"""One source of truth for the fleet wind map's parameters: configs/estimator.toml [fleet_wind] reaches every
consumer (the coordinator's map, the fleet client's map, the decision pipeline's agent.core.pipeline.decision_inputs),
its new keys are validated, and a bad value is an error naming the file, the section and the key."""

from __future__ import annotations

import dataclasses
import types

import numpy as np
import pytest

from agent.adapters import toml_config
from agent.adapters.toml_config import REPO_ROOT, load_fleet_wind_params, load_sections
from agent.core.errors import ConfigError
from agent.core.estimation.fleet_wind import FleetWindMap, WindObservation
from agent.core.estimation.params import SECTIONS, FleetWindParams


def test_the_loader_reads_the_shipped_section():
    p = load_fleet_wind_params()
    assert p == load_sections(REPO_ROOT / "configs" / "estimator.toml", SECTIONS)["fleet_wind"]
    assert p.felt_sigma_frac > 0.0 and p.felt_length_m > 0.0 and 0.0 <= p.felt_shared <= 1.0


@pytest.mark.parametrize("line, key", [("felt_sigma_frac = -0.1", "felt_sigma_frac"),
                                       ("felt_shared = 1.5", "felt_shared"),
                                       ("felt_length_m = nan", "felt_length_m"),
                                       ("felt_sigma = 0.1", "felt_sigma"),
                                       ("observation_age_q_m2_s3 = -0.001", "observation_age_q_m2_s3"),
                                       ("age_q_m2_s3 = 0.02", "age_q_m2_s3"),
                                       ("arrival_age_q_m2_s3 = 0.0001", "arrival_age_q_m2_s3"),
                                       ("arrival_speed_m_s = 8.0", "arrival_speed_m_s"),
                                       ("arrival_speed = 8.0", "arrival_speed")])
def test_bad_keys_name_file_section_and_key(tmp_path, line, key):
    """A bad value, an unknown key, the renamed age_q_m2_s3 and the arrival keys (defined in [wind_map]) are
    errors naming the file, the section and the key."""
    f = tmp_path / "estimator.toml"
    f.write_text(f"[fleet_wind]\n{line}\n")
    with pytest.raises(ConfigError) as ei:
        load_fleet_wind_params(f)
    msg = str(ei.value)
    assert str(f) in msg and "[fleet_wind]" in msg and key in msg


def test_the_arrival_age_term_is_the_single_uavs_one_definition():
    """The fleet map a decision uses takes its arrival age term from [wind_map] (age_q_m2_s3,
    arrival_speed_m_s): one physical quantity, one key; a [wind_map] value is what the map uses."""
    from agent.adapters.toml_config import load_model_params
    from agent.core.pipeline import WindMapParams, decision_inputs, fleet_map

    mp = load_model_params()
    wm = WindMapParams(age_q_m2_s3=0.003, arrival_speed_m_s=12.5)
    m = fleet_map(load_fleet_wind_params(), mp.planner.confidence, wm)
    assert (m.params.arrival_age_q_m2_s3, m.params.arrival_speed_m_s) == (0.003, 12.5)
    m.add(WindObservation("uav0", 100.0, 0.0, 0.0, 5.0, 0.0, 0.04, 1.0))
    v0 = m.at_points([[2500.0, 0.0]], 100.0)[1][0]
    v1 = m.at_points([[2500.0, 0.0]], 100.0, from_ne_m=(0.0, 0.0))[1][0]
    assert v1 - v0 == pytest.approx(0.003 * 2500.0 / 12.5, rel=1e-9)
    g = _graph()
    wide = decision_inputs(g, mp, {"t_s": 100.0}, (0.0, 0.0), wm, None, _obs(), load_fleet_wind_params())
    ship = decision_inputs(g, mp, {"t_s": 100.0}, (0.0, 0.0), WindMapParams(), None, _obs(), load_fleet_wind_params())
    assert np.all(wide.eps_m_s >= ship.eps_m_s) and wide.eps_m_s.max() > ship.eps_m_s.max()


def _obs():
    return [dataclasses.asdict(WindObservation(f"uav{i}", 100.0, 300.0 * i, 0.0, 8.0 - i, 1.0 * i, 0.04, 1.0))
            for i in range(3)]


def _graph():
    a = np.array([[0.0, 0.0], [0.0, 3000.0], [500.0, 0.0]])
    b = np.array([[400.0, 0.0], [0.0, 3800.0], [900.0, 300.0]])
    n = a.shape[0]
    return types.SimpleNamespace(ne_m=np.concatenate([a, b]), src=np.arange(n), dst=np.arange(n) + n, n_edges=n)


def test_decision_inputs_use_the_fleet_params_passed():
    """The core reads no file: the fleet params are an argument (the caller loads [fleet_wind]), and a
    fleet decision without them is an error that says so."""
    from agent.adapters.toml_config import load_model_params
    from agent.core.errors import InputError
    from agent.core.pipeline import decision_inputs

    mp = load_model_params()
    g = _graph()

    def expect(params):
        m = FleetWindMap(params, confidence=mp.planner.confidence)
        for o in _obs():
            m.add(WindObservation(**o))
        return m.edge_wind(g, 100.0, from_ne_m=(0.0, 0.0)).eps_m_s    # the deciding UAV's arrival age term

    got = decision_inputs(g, mp, {"t_s": 100.0}, (0.0, 0.0), None, None, _obs(), load_fleet_wind_params()).eps_m_s
    np.testing.assert_allclose(got, expect(load_fleet_wind_params()), rtol=1e-12)
    other = dataclasses.replace(load_fleet_wind_params(), felt_sigma_frac=0.0)
    got0 = decision_inputs(g, mp, {"t_s": 100.0}, (0.0, 0.0), None, None, _obs(), other).eps_m_s
    np.testing.assert_allclose(got0, expect(other), rtol=1e-12)
    assert np.abs(got0 - got).max() > 0.01     # (without the felt term these sources disagree more)
    with pytest.raises(InputError, match="fleet_params"):
        decision_inputs(g, mp, {"t_s": 100.0}, (0.0, 0.0), None, None, _obs())


def test_coordinator_and_fleet_client_maps_use_the_configured_params(monkeypatch, tmp_path):
    from agent.fleet.client import FleetClient
    from agent.fleet.coordinator import Coordinator, load_mission
    from tests.agent.fleet.test_zenoh_fleet import make_cfg

    marker = dataclasses.replace(load_fleet_wind_params(), felt_sigma_frac=0.0314)
    monkeypatch.setitem(toml_config._FLEET_WIND_CACHE, str(toml_config.DEFAULT_ESTIMATOR_CONFIG.resolve()), marker)
    cfg = make_cfg(tmp_path)
    co = Coordinator(cfg, load_mission(cfg), mission_clock=lambda: 0.0)     # not started: no session
    assert co.wind_map.params is marker
    fc = FleetClient(cfg, 0, link=types.SimpleNamespace())                   # not started: no session
    assert fc.wind_map(0.0).params is marker
    assert fc.wind_map(0.0, FleetWindParams()).params == FleetWindParams()
