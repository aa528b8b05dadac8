"""Equations of the relative wind and edge energy model against hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.core.energy import (adaptive_margin_wh, edge_energy, feasibility_margin_wh, liu_power_w, power_terms,
                               uncertainty_penalty)
from agent.core.params import ModelParams
from agent.core.wind import decompose, ground_speed_m_s, reachable_nominal, reachable_robust, wind_from_met

P = ModelParams()
VA = P.uav.airspeed_m_s
NORTH = np.array([[1.0, 0.0]])


def energy_of(wind, length=1200.0, eps=0.0, payload=0.0, unit=NORTH):
    t = power_terms(P, payload)
    return edge_energy(np.array([length]), unit, np.array([wind], float), np.array([eps]), t, VA,
                       P.planner.min_ground_speed_m_s), t


def test_liu_power_matches_published_magnitudes():
    # DESIGN.md: about 165-180 W near 10-12 m/s unloaded (1.5 kg) and about 350 W with 1 kg
    assert 165 <= liu_power_w(12.0, 1.5) <= 180
    assert 165 <= liu_power_w(10.0, 1.5) <= 180
    assert 340 <= liu_power_w(12.0, 2.5) <= 360


def test_zero_wind_gives_nominal_energy():
    ee, t = energy_of([0.0, 0.0])
    # 1200 m at 12 m/s = 100 s at P_0 = 180 W -> 18 kJ = 5 Wh
    assert t.p_nominal_w == pytest.approx(180.0)
    assert ee.energy_wh[0] == pytest.approx(5.0, rel=1e-12)
    assert ee.ground_speed_m_s[0] == pytest.approx(12.0)


def test_payload_raises_power_by_the_model_difference():
    t = power_terms(P, 0.5)
    scale = 180.0 / liu_power_w(12.0, 1.5)
    assert t.p_load_w == pytest.approx(scale * (liu_power_w(12.0, 2.0) - liu_power_w(12.0, 1.5)))
    ee, _ = energy_of([0.0, 0.0], payload=0.5)
    assert ee.energy_wh[0] == pytest.approx(100.0 * t.p_nominal_w / 3600.0)


def test_pure_headwind_and_tailwind():
    t = power_terms(P, 0.0)
    head, _ = energy_of([-6.0, 0.0])  # wind blowing south against a northbound edge
    tail, _ = energy_of([6.0, 0.0])
    assert head.ground_speed_m_s[0] == pytest.approx(6.0)
    assert tail.ground_speed_m_s[0] == pytest.approx(18.0)
    p = 180.0 + t.a_par_w_per_m2s2 * 36.0
    assert head.energy_wh[0] == pytest.approx(1200.0 / 6.0 * p / 3600.0)
    assert tail.energy_wh[0] == pytest.approx(1200.0 / 18.0 * p / 3600.0)
    assert head.energy_wh[0] > 2.9 * tail.energy_wh[0]


def test_crosswind_crab_and_rho_perp_boundary():
    cross, t = energy_of([0.0, 8.0])
    assert cross.ground_speed_m_s[0] == pytest.approx(math.sqrt(144.0 - 64.0))
    p = 180.0 + t.a_perp_w_per_m2s2 * 64.0
    assert cross.energy_wh[0] == pytest.approx(1200.0 / math.sqrt(80.0) * p / 3600.0)
    w_par, w_perp = decompose(np.array([[0.0, 8.0]]), NORTH)
    assert w_par[0] == 0.0 and abs(w_perp[0]) == 8.0
    # |W_perp| + eps <= rho_perp V_A = 9: on the boundary it passes, just beyond it fails
    assert reachable_robust(w_par, w_perp, np.array([1.0]), VA, 0.75)[0]
    assert not reachable_robust(w_par, w_perp, np.array([1.0 + 1e-9]), VA, 0.75)[0]
    # V_G - eps_v > 0 (strict)
    w_par, w_perp = decompose(np.array([[-11.0, 0.0]]), NORTH)
    assert reachable_robust(w_par, w_perp, np.array([0.999]), VA, 0.75)[0]
    assert not reachable_robust(w_par, w_perp, np.array([1.0]), VA, 0.75)[0]
    # physically flyable without margins, but not at the margin
    assert reachable_nominal(*decompose(np.array([[0.0, 10.0]]), NORTH), VA, 0.5)[0]


def test_unflyable_edges_have_infinite_energy():
    ee, _ = energy_of([-12.5, 0.0])
    assert math.isinf(ee.energy_wh[0]) and math.isinf(ee.lipschitz_wh_per_m_s[0])
    ee, _ = energy_of([0.0, 12.5])
    assert math.isinf(ee.energy_wh[0])
    assert math.isnan(ground_speed_m_s(np.array([0.0]), np.array([12.5]), VA)[0])


def test_met_convention_from_direction():
    # a wind FROM 270 deg (west) blows toward the east
    v = wind_from_met(np.array([10.0]), np.array([270.0]))[0]
    assert v == pytest.approx([0.0, 10.0], abs=1e-12)


def test_penalty_margin_and_feasibility_expression():
    u = uncertainty_penalty(np.array([2.0]), np.array([10.0]), np.array([[3.0, 4.0]]), np.array([[0.0, 0.0]]),
                            0.5, 0.01, 0.2)
    assert u[0] == pytest.approx(0.5 * 2 + 0.01 * 10 + 0.2 * 5.0)
    es = adaptive_margin_wh(10.0, np.array([1.5]), 2.0, 0.5, 2.0, 1.0, 2.0)
    assert es[0] == pytest.approx(10 + 3 + 2 + 1)
    assert feasibility_margin_wh(80.0, 5.0, 30.0, 16.0, 1.0) == pytest.approx(28.0)


vec = st.tuples(st.floats(-14, 14), st.floats(-14, 14))


@settings(max_examples=300, deadline=None, derandomize=True)
@given(length=st.floats(50, 5000), heading=st.floats(0, 2 * math.pi), w=vec, eps=st.floats(0.0, 3.0),
       payload=st.sampled_from([0.0, 0.25, 0.5]), seed=st.integers(0, 2**31 - 1))
def test_lipschitz_bound_covers_every_perturbation_in_the_ball(length, heading, w, eps, payload, seed):
    """Property (a): |E(W) - E(W_hat)| <= L_E eps_W for every W in the eps_W ball."""
    unit = np.array([[math.cos(heading), math.sin(heading)]])
    ee, t = energy_of(list(w), length=length, eps=eps, payload=payload, unit=unit)
    lip = ee.lipschitz_wh_per_m_s[0]
    if not math.isfinite(lip):
        return
    rng = np.random.default_rng(seed)
    k = 64
    ang = rng.uniform(0, 2 * math.pi, k)
    rad = eps * np.sqrt(rng.uniform(0, 1, k))
    rad[: k // 4] = eps  # boundary points, where the worst case lives
    pert = np.asarray(w)[None, :] + np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=1)
    e2 = edge_energy(np.full(k, length), np.repeat(unit, k, 0), pert, np.zeros(k), t, VA, 1e-9).energy_wh
    assert np.all(np.isfinite(e2))
    assert np.all(np.abs(e2 - ee.energy_wh[0]) <= lip * eps * (1 + 1e-9) + 1e-12)


@settings(max_examples=200, deadline=None, derandomize=True)
@given(w=vec, heading=st.floats(0, 2 * math.pi))
def test_analytic_gradient_matches_finite_differences(w, heading):
    unit = np.array([[math.cos(heading), math.sin(heading)]])
    ee, t = energy_of(list(w), unit=unit)
    if not math.isfinite(ee.energy_wh[0]) or ee.ground_speed_m_s[0] < 1.0 or abs(ee.w_perp_m_s[0]) > 11.0:
        return
    h = 1e-5
    pts = np.array([w]) + np.array([[h, 0], [-h, 0], [0, h], [0, -h]])
    e = edge_energy(np.full(4, 1200.0), np.repeat(unit, 4, 0), pts, np.zeros(4), t, VA, 1e-9).energy_wh
    g = np.array([(e[0] - e[1]) / (2 * h), (e[2] - e[3]) / (2 * h)])
    assert np.linalg.norm(g) == pytest.approx(ee.grad_norm_wh_per_m_s[0], rel=1e-4, abs=1e-8)
