"""The hand-back's certificate (SortieEffects.divert_plan, PilotFlow._resume_plan) from where the vehicle really is.

A unit test of the re-plan's logic on a stub of the agent (its telemetry methods replaced; the planner, the
step context and the certificate are the real ones): near the leg the delivery resumes; flown off the leg by
a pilot (farther than 1.5 edge lengths from both ends), nothing certifies (old code capped the flight to an
end at 1.5 edge lengths of energy and certified it), so the hand-back returns by the failsafe."""

from __future__ import annotations

import types

import numpy as np

from agent.adapters.toml_config import load_model_params
from agent.config import AgentConfig
from agent.core.estimation.estimator import WindEstimate
from agent.core.mission import start_sortie
from agent.core.planners import EWRPlanner
from agent.core.scenario import generate_scenario
from agent.core.step import graph_and_windows
from agent.runtime.common import VehicleView
from agent.runtime.pilot import PilotFlow
from agent.runtime.sortie_host import SortieEffects


def _host(here_ne):
    sc = generate_scenario(10, 2, seed=0)
    g, win = graph_and_windows(sc)
    est = WindEstimate(100.0, 1.0, 0.5, 0.04, 0.0, 0.04, 0.5, 1.0, ("wind",), True, 20, variability_m_s=0.2)

    class Host(SortieEffects):
        view = fleet = None      # set below (the Telemetry / SortieServices ports' values: this stub is its own ports)

        def ne_of(self, lat, lon):
            return (float(here_ne[0]), float(here_ne[1]))

        def _estimate(self, t_s):
            from agent.core.pipeline import estimate_record
            return est, estimate_record(est, t_s)

        def headway_m_s(self):
            return float("nan")      # a pilot's hold: no headway measured

        def energy_now(self):
            return types.SimpleNamespace(e_rem_wh=80.0, err_wh=2.0)

        def _truck_windows(self, t_s):
            return None

    h = Host.__new__(Host)     # no ports built: the attributes the rule reads are set below
    h.tel = h.host = h
    h.graph, h.params, h.cfg, h.windows, h.uav_id = g, load_model_params(), AgentConfig(), win, 0
    h.view = VehicleView(t_s=100.0, lat_deg=0.0, lon_deg=0.0)
    customer = int(sc.assignment[0][0])
    h._sortie = start_sortie(0, customer, int(sc.depot), 0.5)
    h._prev_mean = None
    h.fleet = None
    h.planner = EWRPlanner()
    flow = PilotFlow(h.cfg, h, None, None, None, h, h, {}, stop_reason=lambda: None,   # the flow on this stub
                     set_left_unsafe=lambda why: None)
    h._resume_plan = flow._resume_plan
    return h, g, customer


def _leg(g, customer):
    """An out-edge of the depot that is not the edge into the customer."""
    for k in range(int(g.out_ptr[0]), int(g.out_ptr[1])):
        if int(g.dst[k]) != customer:
            return k
    raise AssertionError("no such edge")


def test_near_the_leg_the_delivery_resumes_from_a_certified_end():
    h, g, customer = _host((0.0, 0.0))
    edge = _leg(g, customer)
    h.view = VehicleView(t_s=100.0, lat_deg=0.0, lon_deg=0.0)
    h.ne_of = lambda lat, lon: tuple(0.5 * (g.ne_m[g.src[edge]] + g.ne_m[g.dst[edge]]))   # mid-leg
    best, tried = h._resume_plan(customer, edge, int(g.dst[edge]))
    assert best is not None and best["certified"], tried
    assert tried[0]["edge"] is not None and not tried[0]["returning"], tried


def test_flown_off_the_leg_by_a_pilot_nothing_certifies():
    h, g, customer = _host((0.0, 0.0))
    edge = _leg(g, customer)
    a, u = int(g.src[edge]), int(g.dst[edge])
    length = float(g.length_m[edge])
    far = np.asarray(g.ne_m[u], dtype=float) + np.array([0.0, 1.0]) * 3.0 * length   # 3 edge lengths off
    assert np.linalg.norm(far - g.ne_m[a]) > 1.5 * length
    h.ne_of = lambda lat, lon: (float(far[0]), float(far[1]))
    dp = h.divert_plan(edge, u)
    assert dp["plan"] is None and not any(c["certified"] for c in dp["candidates"]), dp["candidates"]
    best, tried = h._resume_plan(customer, edge, u)
    assert best is None and tried == []
