"""The uncertainty budget's power-model term (PowerModelParams.model_error_rel, set from [power_calibration]
fit_rel_error): every power the certificate prices scales by 1 + the term, the loader derives it from the
calibration only, and the return-safety property holds against an airframe that draws that much more than
the model, and fails there without the term."""

from __future__ import annotations

import dataclasses
from statistics import NormalDist

import numpy as np
import pytest

from agent.adapters.toml_config import REPO_ROOT, load_model_params
from agent.core.abstract_sim import fly_sortie, true_edge_energy
from agent.core.energy import edge_energy, hover_coefficients, hover_power_w, hover_power_wind_w, power_terms
from agent.core.errors import ConfigError
from agent.core.estimation.power_fit import model_offset_rel
from agent.core.params import ModelParams, PowerModelParams
from agent.core.planners import EWRPlanner
from tests.agent.core.test_return_safety import case_params, estimator, make_case, violation


def _with_term(params: ModelParams, rel: float) -> ModelParams:
    return dataclasses.replace(params, power=dataclasses.replace(params.power, model_error_rel=rel))


def test_the_term_scales_every_priced_power():
    base, up = ModelParams(), _with_term(ModelParams(), 0.04)
    rng = np.random.default_rng(3)
    n = 50
    ang = rng.uniform(0, 2 * np.pi, n)
    unit = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    wind = rng.normal(0, 4, (n, 2))
    eps = rng.uniform(0, 2, n)
    for pay in (0.0, 0.5):
        a = edge_energy(np.full(n, 800.0), unit, wind, eps, power_terms(base, pay), 12.0, 0.5)
        b = edge_energy(np.full(n, 800.0), unit, wind, eps, power_terms(up, pay), 12.0, 0.5)
        ok = np.isfinite(a.energy_wh)
        np.testing.assert_allclose(b.energy_wh[ok], 1.04 * a.energy_wh[ok], rtol=1e-12)
        ok = np.isfinite(a.de_w_wh)
        np.testing.assert_allclose(b.de_w_wh[ok], 1.04 * a.de_w_wh[ok], rtol=1e-9, atol=1e-12)
        assert hover_power_w(up, pay) == pytest.approx(1.04 * hover_power_w(base, pay))
        v = np.linspace(0, 12, 7)
        np.testing.assert_allclose(hover_power_wind_w(hover_coefficients(up, pay), v),
                                   1.04 * hover_power_wind_w(hover_coefficients(base, pay), v), rtol=1e-12)
    # the preflight's comparison with a calibration is of the model itself, not of its over-bound
    assert model_offset_rel(300.0, 180.0, up) == pytest.approx(model_offset_rel(300.0, 180.0, base))


CALIBRATION = """
[power_calibration]
airframe = "test airframe"
sources = ["a.tlog"]
legs = 6
cruise_power_w = 180.0
hover_power_w = 160.0
fit_rel_error = 0.02
margin_rel = 0.05
"""


def test_the_loader_sets_the_term_from_the_calibration_only(tmp_path):
    shipped = (REPO_ROOT / "configs" / "uav.toml").read_text()
    assert load_model_params(REPO_ROOT / "configs" / "uav.toml").power.model_error_rel == 0.0  # not calibrated
    p = tmp_path / "uav.toml"
    p.write_text(shipped + CALIBRATION)
    params = load_model_params(p)
    z = NormalDist().inv_cdf(params.planner.confidence)
    assert params.power.model_error_rel == pytest.approx(z * 0.02)
    bad = tmp_path / "bad.toml"
    bad.write_text(shipped.replace("[power_model]", "[power_model]\nmodel_error_rel = 0.1", 1))
    with pytest.raises(ConfigError, match=r"\[power_model\] model_error_rel.*fit_rel_error"):
        load_model_params(bad)
    with pytest.raises(ValueError, match="model_error_rel"):
        PowerModelParams(model_error_rel=-0.1)


def _fly(case, planner_params: ModelParams, truth_params: ModelParams):
    """Fly ``case`` with the planner on ``planner_params`` against an airframe whose power is ``truth_params``'."""
    tables = {p: true_edge_energy(case.g, truth_params, case.true_w, p)
              for p in {planner_params.uav.payload_kg, 0.0}}

    def truth(e: int, t_s: float, payload_kg: float):
        en, du = tables[payload_kg]
        return float(en[e]), float(du[e])

    est = estimator(case, np.random.default_rng(case.seed))
    soc_bias = planner_params.margin.soc_error_frac * planner_params.uav.battery_capacity_wh  # reads high
    return fly_sortie(case.g, planner_params, EWRPlanner(), uav_id=0, customer=case.customer,
                      launch_node=case.launch, t0_s=0.0, energy_wh=planner_params.uav.battery_capacity_wh,
                      windows=case.win, truth=truth, estimate=est, soc_bias_wh=soc_bias, backend="kernel")


def test_the_property_holds_with_the_term_and_fails_without_it():
    """Tight boundary cases (batteries at the certified need) against an airframe drawing 15 % above the model:
    with the term at 15 % no sortie strands or lands below E_res; without it (the model believed) some do."""
    rel = 0.15
    cases = []
    seed = 70_000
    while len(cases) < 20:
        c = make_case(seed)
        if c.tight and np.isfinite(c.need_wh) and c.mode.startswith("boundary"):
            c.battery = float(np.clip(c.need_wh * np.random.default_rng(seed + 5).uniform(1.0, 1.05), 12.0, 100.0))
            cases.append(c)
        seed += 1
    with_term, without = [], []
    for c in cases:
        p = case_params(c)
        truth = _with_term(p, rel)
        with_term.append(violation(_fly(c, _with_term(p, rel), truth), truth))
        without.append(violation(_fly(c, p, truth), truth))
    bad_with = [(c.seed, w) for c, w in zip(cases, with_term) if w]
    bad_without = [(c.seed, w) for c, w in zip(cases, without) if w]
    print("with the term", len(bad_with), "without", len(bad_without), "of", len(cases), "scanned", seed - 70_000)
    assert bad_with == [], bad_with[:3]
    assert len(bad_without) >= 2, f"a 15 % power-model error went unnoticed without the term: {bad_without}"
