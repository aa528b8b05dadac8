"""The fleet wind map fuses clustered UAVs with their shared errors (issue 11: independent fusion made
eps_W for far edges up to 2x too small, on the unsafe side)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.core.estimation.fleet_wind import FleetWindMap, WindObservation
from agent.core.estimation.params import FleetWindParams, chi2_2dof

CLUSTER = [(0.0, 0.0), (60.0, 0.0), (0.0, 60.0), (60.0, 60.0)]     # four UAVs within 85 m
EDGE = (3000.0, 1000.0)                                            # an edge midpoint ~3.2 km away


def _map(winds, v=0.05, t=100.0, params=None):
    m = FleetWindMap(params or FleetWindParams())
    for i, ((n, e), (wn, we)) in enumerate(zip(CLUSTER, winds)):
        m.add(WindObservation(f"uav{i}", t, n, e, wn, we, v, 1.0))
    return m


@pytest.mark.parametrize("felt_sigma_frac", [0.0, FleetWindParams().felt_sigma_frac])
def test_clustered_uavs_do_not_shrink_the_spatial_term(felt_sigma_frac):
    p = FleetWindParams(felt_sigma_frac=felt_sigma_frac)
    one = FleetWindMap(p)
    one.add(WindObservation("uav0", 100.0, 0.0, 0.0, 5.0, 0.0, 0.05, 1.0))
    v1 = one.at_points([EDGE], 100.0)[1][0]
    v4 = _map([(5.0, 0.0)] * 4, params=p).at_points([EDGE], 100.0)[1][0]
    spatial = one.spatial_variance(math.hypot(*EDGE))
    assert v4 >= 0.98 * spatial                        # the edge's difference from the cluster is shared
    assert v4 <= v1                                    # four filters still average their own errors
    if felt_sigma_frac == 0.0:
        assert v4 >= 0.9 * v1                          # ... but the far edge is barely better known
    else:                                              # ... and the felt errors, 60-85 m apart, only partly
        felt = (felt_sigma_frac * 5.0) ** 2            #     (exp(-d / felt_length_m) correlated)
        assert v4 >= spatial + 0.5 * felt


def _coverage(independent: bool, n: int, seed: int) -> float:
    """Monte Carlo under the map's own model: truth at the edge, sources = truth + shared fBm increments +
    independent filter errors; fraction of draws whose truth lies in the eps_W disk at 95 %."""
    p = FleetWindParams()
    rng = np.random.default_rng(seed)
    s2, h2 = p.distance_sigma_m_s_at_1km ** 2, 2 * p.distance_hurst
    pts = np.array(CLUSTER)
    d = np.hypot(*(pts - np.array(EDGE)).T) / 1000
    dkl = np.hypot(pts[:, None, 0] - pts[None, :, 0], pts[:, None, 1] - pts[None, :, 1]) / 1000
    C = 0.5 * s2 * (d[:, None] ** h2 + d[None, :] ** h2 - dkl ** h2)
    L = np.linalg.cholesky(C + 1e-12 * np.eye(4))
    v = 0.05
    k2 = chi2_2dof(0.95)
    hits = 0
    for _ in range(n):
        truth = rng.normal(0.0, 5.0, 2)
        winds = truth + (L @ rng.normal(size=(4, 2))) + rng.normal(0.0, math.sqrt(v), (4, 2))
        m = _map([tuple(w) for w in winds], v=v)
        mean, var, _ = m.at_points([EDGE], 100.0)
        if independent:  # the old fusion: sources treated as independent, inverse marginal variance
            V = np.array([m.inflated_variance(v, math.hypot(*(np.array(c) - EDGE)), 0.0) for c in CLUSTER])
            var = np.array([1.0 / np.sum(1.0 / V)])
        hits += float(np.hypot(*(mean[0] - truth))) <= math.sqrt(k2 * var[0])
    return hits / n


def test_far_edge_coverage_is_at_the_claimed_level_and_independent_fusion_is_not():
    ok = _coverage(False, 1500, seed=1)
    weak = _coverage(True, 1500, seed=1)
    assert 0.93 <= ok <= 0.995, ok
    assert weak < 0.85, weak                            # the weakened (independent) bound under-covers
