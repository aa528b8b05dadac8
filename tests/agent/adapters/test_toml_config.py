"""configs/uav.toml: defaults agree with the code; typos and bad values name the file and key."""

from __future__ import annotations

import pytest

from agent.adapters.toml_config import DEFAULT_UAV_CONFIG, load_model_params
from agent.core.params import ModelParams
from agent.core.errors import ConfigError


def test_shipped_config_equals_paper_defaults():
    p = load_model_params()
    assert p == ModelParams()
    u = p.uav
    assert (u.airspeed_m_s, u.cruise_power_w, u.battery_capacity_wh, u.reserve_wh, u.rho_perp, u.payload_max_kg) == \
        (12.0, 180.0, 100.0, 10.0, 0.75, 0.5)


@pytest.mark.parametrize("text, match", [
    ("[uav]\nairspeed_ms = 12.0\n", r"uav\.toml: \[uav\]: unknown key 'airspeed_ms' \(did you mean 'airspeed_m_s'\?\)"),
    ("[uav]\nrho_perp = 1.5\n", r"\[uav\]\.rho_perp: 1.5 is out of range"),
    ("[planner]\nconfidence = 1.0\n", r"\[planner\]\.confidence"),
    ("[planer]\n", r"unknown section '\[planer\]' \(did you mean '\[planner\]'\?\)"),
    ("[uav]\nreserve_wh = 'ten'\n", r"\[uav\]\.reserve_wh: expected a number"),
    ("[uav\n", r"not valid TOML"),
    ("[margin]\nalpha_w = nan\n", r"alpha_w: nan is out of range"),
])
def test_config_errors_name_file_section_and_key(tmp_path, text, match):
    f = tmp_path / "uav.toml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=match):
        load_model_params(f)


def test_missing_file_and_partial_sections(tmp_path):
    with pytest.raises(ConfigError, match="config file not found"):
        load_model_params(tmp_path / "nope.toml")
    f = tmp_path / "uav.toml"
    f.write_text("[uav]\nbattery_capacity_wh = 50.0\n")
    p = load_model_params(f)
    assert p.uav.battery_capacity_wh == 50.0 and p.planner == ModelParams().planner
    assert DEFAULT_UAV_CONFIG.exists()


def test_shared_settings_have_one_value_in_the_shipped_configs():
    """A physical quantity the configs must share is one value: the flight altitude (the agent's, the
    campaign reads it from there; the coordinator's fleet wind map carries the mast wind to it), and the
    confidence (configs/uav.toml only: the estimator's files may not set it)."""
    import tomllib

    from agent.adapters.toml_config import REPO_ROOT
    from agent.config import load_agent_config

    agent = load_agent_config(REPO_ROOT / "configs" / "agent.toml")
    est = tomllib.loads((REPO_ROOT / "configs" / "estimator.toml").read_text())
    assert est["fleet_wind"]["flight_alt_m"] == agent.flight.cruise_alt_m
    assert all("confidence" not in sec for sec in est.values() if isinstance(sec, dict))
    paper = tomllib.loads((REPO_ROOT / "configs" / "paper.toml").read_text())
    assert "cruise_alt_m" not in paper["fidelity"] and "eps_per_km_m_s" not in paper["fidelity"]
    sim = tomllib.loads((REPO_ROOT / "configs" / "sim.toml").read_text())
    assert "map_alt_m" not in sim.get("wind_profile", {})
