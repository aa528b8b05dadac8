"""The live status line: one redrawn line on a TTY, plain lines otherwise, every field from the agent's state."""

from __future__ import annotations

import io
import math

from agent.adapters.toml_config import load_model_params
from agent.core.mission import start_sortie
from agent.runtime.agent import Agent
from agent.config import AgentConfig
from agent.runtime.status_line import StatusLine, status_text


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def _agent():
    a = Agent(AgentConfig(flight_log="/dev/null"), load_model_params(), "udpin:127.0.0.1:0")
    return a


def test_status_text_before_the_link_and_in_flight():
    a = _agent()
    assert status_text(a).startswith("uav 0 | starting | E_rem -")
    a.link = object()                         # connected, no telemetry yet
    assert "connecting" in status_text(a)
    v = a.view
    v.t_s, v.armed, v.rel_alt_m = 120.0, True, 30.0
    v.battery_pct, v.battery_energy_consumed_hj, v.battery_voltage_v = 90.0, 36 * 5, 15.9
    a.pack = (95.9, 14.8)
    a._sortie = start_sortie(0, 7, 0, 0.5)
    txt = status_text(a)
    assert "outbound_loaded" in txt and "t   120.0 s" in txt
    assert "E_rem  86.3 Wh (energy_consumed)" in txt       # 90 % of the 95.9 Wh pack: the anchor
    v.battery_energy_consumed_hj = 36 * 15                 # 10 Wh more counted since
    assert "E_rem  76.3 Wh (energy_consumed)" in status_text(a)
    assert "margin -" in txt and "next -" in txt and "wind" in txt and "+-" in txt
    a.log.close()


def test_tty_redraws_one_line_and_a_pipe_gets_plain_lines():
    a = _agent()
    tty = _Tty()
    s = StatusLine(a, stream=tty, tty_period_s=1.0, period_s=10.0)
    assert s.tty and s.period_s == 1.0
    s.write_once()
    s.write_once()
    s.close()
    out = tty.getvalue()
    assert out.count("\r\x1b[2K") == 2 and out.endswith("\n") and out.count("\n") == 1
    pipe = io.StringIO()
    p = StatusLine(a, stream=pipe, tty_period_s=1.0, period_s=10.0)
    assert not p.tty and p.period_s == 10.0
    p.write_once()
    p.write_once()
    p.close()
    assert pipe.getvalue().count("\n") == 2 and "\r" not in pipe.getvalue()
    assert math.isnan(a.view.t_s)
    a.log.close()


def test_status_text_shows_a_pilot_and_an_unobserved_vehicle():
    import time

    a = _agent()
    a.link = object()
    a.view.t_s, a.view.armed, a.view.rel_alt_m = 50.0, True, 30.0
    a.pilot.active, a.pilot.mode, a.pilot.since = True, 5, time.monotonic() - 12.0
    assert "| PILOT (mode 5, 12 s) |" in status_text(a)
    a._failsafe_active = True
    assert "FAILSAFE (PILOT (mode 5" in status_text(a)
    a.pilot.active, a._failsafe_active = False, False
    a.unobserved = "streams [33] stale for more than 10 s"
    assert "UNOBSERVED" in status_text(a)


def test_status_text_shows_the_check_that_refused_the_sortie():
    """After a refusal (the driver's Refusal in its decision event) the line says which check decided and by
    how much, for the rest of the sortie."""
    import numpy as np

    from agent.core.explain import decision_terms
    from agent.core.graph import EdgeWind, compile_graph
    from agent.core.params import ModelParams
    from agent.core.planners import EWRPlanner
    from agent.core.sortie import Refusal
    from agent.core.step import ReturnWindows, StepContext, UavObservation

    g = compile_graph(np.array([[0.0, 0.0], [0.0, 1000.0], [0.0, 2500.0]]), np.array([0, 1, 1, 2]),
                      np.array([1, 0, 2, 1]), np.array([0]))
    w = EdgeWind(np.tile([9.2, 0.0], (4, 1)), np.full(4, 0.3), np.zeros(4), np.tile([9.2, 0.0], (4, 1)))
    ctx = StepContext(g, ModelParams(), 0.0, w, ReturnWindows.depot_only(1))
    obs = UavObservation(0, 0.0, 0, 2, "outbound_loaded", 0.5, 100.0, 2.0)
    d = EWRPlanner().decide(ctx, obs)
    terms = decision_terms(ctx, obs, d)
    a = _agent()
    a.link = object()
    a.view.t_s = 10.0
    a._sortie = start_sortie(0, 2, 0, 0.5)
    assert "refused" not in status_text(a)
    a._refusal = Refusal(2, 0, 0, 10.0, terms["check"], d.reason, (9.2, 0.0), 0.3, True, terms)
    assert f"| refused: filter: edge {g.edge_id(0, 1)} (to 1) +0.5 m/s |" in status_text(a)
    a._diverting, a._divert_why = True, "no headway: 4.2 m closer in 60 s toward node 3"
    assert "| divert: no headway: 4.2 m closer in 60 s toward node 3 |" in status_text(a)
    a.log.close()
