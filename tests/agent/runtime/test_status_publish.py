"""What the agent's fleet status says (agent/runtime/sortie_host.py): the certified margin of a return decision
(it was published as 0.0), the phase of a sortie refused at launch (it was published as flying), and the
phases of an ended sortie. The planner, context and decisions are the real core's; the host around them is a
stub with the attributes these methods read."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from agent.core.graph import EdgeWind
from agent.core.mission import Outcome, on_decision, start_sortie
from agent.core.params import ModelParams
from agent.core.planners import EWRPlanner
from agent.core.scenario import generate_scenario
from agent.core.step import StepContext, UavObservation, graph_and_windows
from agent.runtime.sortie_host import SortieEffects

P = ModelParams()


class _Fleet:
    def __init__(self):
        self.sent = []

    def publish_status(self, **kw):
        self.sent.append(kw)
        return True

    def delivery_id_for(self, customer):
        return f"m:c{customer}"


@dataclasses.dataclass
class _View:
    t_s: float = 100.0
    lat_deg: float = 41.4
    lon_deg: float = -81.8
    rel_alt_m: float = 30.0
    home: tuple = (41.4, -81.8)
    armed: bool = True


class _Host(SortieEffects):
    """The sortie's effects with this stub as their Telemetry, Ground and SortieServices ports."""
    view = fleet = None                 # the ports' values, set here (they are the ports' properties)

    def __init__(self, sc, graph):
        self.tel = self.ground = self.host = self
        self._failsafe_active = False
        self.uav_id, self.graph, self.params, self.scenario = 0, graph, P, sc
        self.planner = EWRPlanner()
        self.fleet = _Fleet()
        self.view = _View()
        self._sortie = None
        self._energy_wh = 70.0

    def observe(self, s):
        return UavObservation(0, self.view.t_s, s.node, s.goal, s.phase, s.payload_kg, self._energy_wh, 1.0)

    def ne_of(self, lat, lon):
        return (0.0, 0.0)

    def on_ground(self):
        return not self.view.armed

    def failsafe_active(self):
        return self._failsafe_active


@pytest.fixture
def world():
    sc = generate_scenario(10, 3, seed=0)
    g, win = graph_and_windows(sc)
    return sc, g, win


def _wind(g, w_ne, eps):
    mean = np.tile(np.asarray(w_ne, float), (g.n_edges, 1))
    return EdgeWind(mean, np.full(g.n_edges, eps), np.zeros(g.n_edges), mean)


def test_a_return_leg_publishes_its_certified_margin(world):
    sc, g, win = world
    host = _Host(sc, g)
    customer = int(sc.assignment[0][0])
    s = start_sortie(0, customer, int(sc.depot), 0.0)
    s = dataclasses.replace(s, node=customer, phase="return_unloaded", delivered=True, payload_kg=0.0)
    host._sortie = s
    host._status_flags = {"decisions": 1, "refused": False, "divert_margin_wh": None}
    ctx = StepContext(g, P, 600.0, _wind(g, (2.0, -1.0), 1.0), win)
    obs = UavObservation(0, 600.0, customer, None, "return_unloaded", 0.0, 60.0, 1.5)
    d = host.planner.decide(ctx, obs)
    assert d.returning and d.edge is not None and len(d.path) > 1
    e_ret, path = ctx.robust_return(obs, customer, ctx.t_s)
    margin = host._note_decision(obs, d, ctx)
    assert tuple(path) == d.path
    assert margin == pytest.approx(60.0 - ctx.floor_wh - 1.5 - e_ret) and margin > 1.0
    host._last_decision = (obs, d, margin)
    host._energy_wh = 60.0                                    # E_rem as decided
    host._publish_status(on_decision(s, d))
    sent = host.fleet.sent[-1]
    assert sent["margin_wh"] == pytest.approx(margin) and sent["phase"] in ("return_unloaded", "final_approach")
    assert sent["next_node"] == int(g.dst[d.edge])
    host._energy_wh = 57.0                                    # 3 Wh flown since: the certified need stays
    host._publish_status(on_decision(s, d))
    assert host.fleet.sent[-1]["margin_wh"] == pytest.approx(margin - 3.0)


def test_a_forward_edge_publishes_its_margin_and_then_its_recheck(world):
    sc, g, win = world
    host = _Host(sc, g)
    customer = int(sc.assignment[0][0])
    s = start_sortie(0, customer, int(sc.depot), P.uav.payload_kg)
    host._sortie = s
    host._status_flags = {"decisions": 0, "refused": False, "divert_margin_wh": None}
    ctx = StepContext(g, P, 0.0, _wind(g, (1.0, 0.5), 0.8), win)
    obs = UavObservation(0, 0.0, int(sc.depot), customer, "outbound_loaded", P.uav.payload_kg, 95.0, 1.0)
    d = host.planner.decide(ctx, obs)
    assert not d.returning and d.edge is not None
    margin = host._note_decision(obs, d, ctx)
    assert margin == pytest.approx(float(ctx.margin_terms(obs, np.array([d.edge]))[0][0]), abs=1e-6)
    host._last_decision = (obs, d, margin)
    host._energy_wh = 95.0
    host._publish_status(s)
    assert host.fleet.sent[-1]["margin_wh"] == pytest.approx(margin)
    assert host.fleet.sent[-1]["phase"] == "outbound_loaded"
    host._publish_status(s, recheck=(d.edge, margin - 2.5, 95.0))   # the driver's re-check along the edge
    assert host.fleet.sent[-1]["margin_wh"] == pytest.approx(margin - 2.5)
    host._publish_status(s, recheck=(d.edge + 1, -50.0, 95.0))      # another edge's re-check is not this one's
    assert host.fleet.sent[-1]["margin_wh"] == pytest.approx(margin - 2.5)


def test_a_sortie_refused_at_launch_is_published_as_refused(world):
    sc, g, win = world
    host = _Host(sc, g)
    customer = int(sc.assignment[0][0])
    s = start_sortie(0, customer, int(sc.depot), P.uav.payload_kg)
    host._sortie = s
    host._status_flags = {"decisions": 0, "refused": False, "divert_margin_wh": None}
    ctx = StepContext(g, P, 0.0, _wind(g, (9.0, 6.0), 4.0), win)     # a storm: nothing is admissible
    obs = UavObservation(0, 0.0, int(sc.depot), customer, "outbound_loaded", P.uav.payload_kg, 95.0, 1.0)
    d = host.planner.decide(ctx, obs)
    assert d.returning and d.edge is None and d.target == int(sc.depot)
    margin = host._note_decision(obs, d, ctx)
    e_ret, _ = ctx.robust_return(obs, int(sc.depot), 0.0)
    assert margin == pytest.approx(95.0 - ctx.floor_wh - 1.0 - e_ret)
    host._last_decision = (obs, d, margin)
    host._energy_wh = 95.0
    host._publish_status(s)
    assert host.fleet.sent[-1]["phase"] == "refused" and host.fleet.sent[-1]["margin_wh"] == pytest.approx(margin)
    host._publish_status(dataclasses.replace(s, outcome=Outcome.SAFE_ABORT))   # landed again: still refused
    assert host.fleet.sent[-1]["phase"] == "refused"


def test_phases_of_the_fleet_status(world):
    sc, g, _ = world
    host = _Host(sc, g)
    assert host._status_phase(None) == "idle"
    s = start_sortie(0, int(sc.assignment[0][0]), int(sc.depot), 0.5)
    host._status_flags = {"decisions": 0, "refused": False, "divert_margin_wh": None}
    assert host._status_phase(s) == "takeoff"            # launched, nothing decided yet
    host._status_flags = {"decisions": 3, "refused": False, "divert_margin_wh": 4.0}
    assert host._status_phase(s) == "outbound_loaded"
    assert host._status_phase(dataclasses.replace(s, outcome=Outcome.SUCCESS)) == "landed"
    assert host._status_phase(dataclasses.replace(s, outcome=Outcome.SAFE_ABORT)) == "aborted"
    assert host._status_phase(dataclasses.replace(s, outcome=Outcome.RETURN_FAILURE)) == "return_failure"
    host._diverting = True
    assert host._status_phase(s) == "diverting"
    host._last_decision = None
    host._publish_status(s)
    assert host.fleet.sent[-1]["margin_wh"] == 4.0       # the divert target's certified margin
    host._failsafe_active = True
    assert host._status_phase(s) == "failsafe"
    assert all(math.isfinite(m["margin_wh"]) for m in host.fleet.sent)
