"""The speed the airframe holds, measured headway and the divert (issue 12.3), against sim_bridge's ``ardupilot``
profile (a real subprocess on loopback UDP).

The airframe: sim_bridge configured to hold 8 m/s (WPNAV_SPEED 800, and no faster whatever it is told), the
model's V_A is 12 m/s. The wind: a synthetic ASOS log, 2 kt from 106 deg (the customer lies downwind) for six
minutes of vehicle time, then 14 kt (about 8.4 m/s at 30 m; 7.2 m/s at 10 m, below the land detector's limit):
the copter launches in the calm, turns back when the wind rises (or after the delivery) and cannot make headway
home."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from agent.cli.replay import replay
from agent.core.wind import ground_speed_m_s
from agent.core.airspeed import effective_airspeed_m_s
from bench.winds import fly_wind_case     # sim_bridge (ardupilot profile, a synthetic wind log) + one sortie


@pytest.mark.timeout(300)
def test_strong_wind_without_headway_ends_on_the_ground_disarmed_and_replays(tmp_path):
    agent, results, log = fly_wind_case(tmp_path, 2.0, 14.0)
    ev = [r["event"] for r in log]
    launch = next(r for r in log if r["event"] == "sortie_start")
    assert launch["t_s"] < 300.0, f"launched at {launch['t_s']} s, the wind rises at 360 s: nothing to test"
    # the certificate plans at what DO_CHANGE_SPEED asks for (V_A 12 m/s, no limit known: drag uncalibrated),
    # WPNAV_SPEED 8 m/s only its fallback; the airframe holds 8 whatever it is told
    cs = next(r for r in log if r["event"] == "cruise_speed")
    assert (cs["param"], cs["reported_m_s"], cs["model_v_a_m_s"], cs["planning_v_a_m_s"], cs["fallback_v_a_m_s"]) \
        == ("WPNAV_SPEED", 8.0, 12.0, 12.0, 8.0)
    assert next(r for r in log if r["event"] == "speed_set")["airspeed_m_s"] == 12.0
    decisions = [r for r in log if r["event"] == "decision"]
    assert decisions and decisions[0]["airspeed_m_s"] == 12.0
    # later ones at the airspeed as flown once a leg made good less than planned (measured headway and the wind
    # estimate): the 8 m/s the airframe holds, then only ever lower
    flown = [r for r in log if r["event"] == "airspeed_as_flown"]
    assert flown and flown[0]["planning_v_a_m_s"] <= 8.3, flown[:1]
    assert all(r["planning_v_a_m_s"] < 0.98 * r["was_v_a_m_s"] for r in flown)
    assert all(r["airspeed_m_s"] == 12.0 or r.get("divert") or r["airspeed_m_s"] in
               [f["planning_v_a_m_s"] for f in flown] for r in decisions)
    # measured headway with every re-check; it went negative once the wind rose (drifting back)
    heads = [r["headway_m_s"] for r in log if r["event"] == "recheck" and r["headway_m_s"] is not None]
    assert heads and min(heads) < 0.5, heads[-5:]
    # lost headway: the divert was tried first and logged (the effective airspeed from the measured headway)
    assert "no_headway" in ev
    dv = next(r for r in log if r["event"] == "divert")
    assert dv["effective_v_a_m_s"] <= 8.0 and len(dv["candidates"]) == 2
    assert dv["action"] in ("divert", "land", "rtl")
    if dv["action"] == "divert":        # landed at a certified return target
        assert results[0]["diverted"] == dv["decision"]["target"] and "failsafe" not in results[0]
    else:                               # none certified: aborted safely with LAND where it was
        end = [r for r in log if r["event"] == "failsafe_end"]
        assert end and end[-1]["outcome"] == "on_ground", end
        assert next(r for r in log if r["event"] == "failsafe_commanded")["call"].startswith(dv["action"])
    # the vehicle ends on the ground and disarmed, nothing raised, the run ended and closed its log
    assert not agent.view.armed and agent.view.rel_alt_m <= agent.cfg.flight.land_alt_m, (agent.view.armed,
                                                                                          agent.view.rel_alt_m)
    assert results and results[0]["outcome"] in ("success", "safe_abort"), results
    assert ev[-1] == "end" and log[-1]["exit_code"] in (0, 3, 5)
    n, diffs = replay(tmp_path / "flight.jsonl", None, None)   # every decision, the divert's included
    assert n == len(decisions) and not diffs, diffs[:3]


def test_effective_airspeed_inverts_the_ground_speed_model():
    """Seeded: V_G = sqrt(V^2 - W_perp^2) + W_par of the model, measured, gives back V; capped and floored."""
    rng = np.random.default_rng(12)
    for _ in range(500):
        v = rng.uniform(2.0, 20.0)
        w_perp = rng.uniform(-0.9, 0.9) * v
        w_par = rng.uniform(-25.0, 25.0)
        vg = float(ground_speed_m_s(np.array([w_par]), np.array([w_perp]), v)[0])
        assert effective_airspeed_m_s(vg, w_par, abs(w_perp), cap_m_s=100.0) == pytest.approx(v, rel=1e-9, abs=1e-9)
    assert effective_airspeed_m_s(-1.0, -10.0, 0.0, cap_m_s=12.0) == pytest.approx(9.0)   # 1 m/s drift back in 10
    assert effective_airspeed_m_s(20.0, 0.0, 0.0, cap_m_s=12.0) == 12.0                   # never above the plan
    assert effective_airspeed_m_s(math.nan, 3.0, 1.0, cap_m_s=11.0) == 11.0               # nothing measured yet
    assert effective_airspeed_m_s(-9.0, -9.0, 0.0, cap_m_s=12.0) == 0.5                   # floor


async def _cruise_speed(tmp_path, port):
    import asyncio

    from agent.adapters.mavlink_link import open_link
    from agent.adapters.toml_config import load_model_params
    from agent.runtime.agent import Agent
    from agent.config import AgentConfig, LinkParams

    a = Agent(AgentConfig(link=LinkParams(heartbeat_timeout_s=2.0, stream_timeout_s=1.0),
                          flight_log=str(tmp_path / "flight.jsonl")), load_model_params(), f"udpout:127.0.0.1:{port}")
    a._tick = asyncio.Event()
    a.link = await open_link(a.mavlink_spec, a.on_message, source_system=1, target_system=1, target_component=1)
    hb = asyncio.create_task(a.heartbeat_task())
    try:
        await a.wait_for(lambda: a.link_alive() and a.view.autopilot >= 0, 20.0, "HEARTBEAT")
        await a.cruise_speed_setup()
        return a
    finally:
        hb.cancel()
        a.link.close()
        a.log.close()


@pytest.mark.timeout(120)
@pytest.mark.parametrize("profile, airspeed, expect", [
    ("ardupilot", 10.0, ("WPNAV_SPEED", 10.0, 12.0, 10.0)),   # WPNAV_SPEED 1000 cm/s < V_A: only the fallback
    ("ardupilot", 15.0, ("WPNAV_SPEED", 15.0, 12.0, 12.0)),   # faster than V_A: the model's V_A either way
    ("px4", 10.0, ("MPC_XY_CRUISE", 5.0, 12.0, 5.0))])         # PX4's names and its default 5 m/s (as recorded)
def test_the_planning_airspeed_is_v_a_and_the_cruise_speed_its_fallback(tmp_path, profile, airspeed, expect):
    """Planned at min(V_A, the autopilot's limit): what DO_CHANGE_SPEED makes it fly; the cruise parameter is
    what it flies when that is refused (the fallback)."""
    import asyncio

    from tests.agent.runtime.simproc import running_sim

    cfg = tmp_path / "sim.toml"
    cfg.write_text(f"[vehicle]\nairspeed_m_s = {airspeed}\nmax_airspeed_m_s = 20.0\n")
    with running_sim(3600, extra=("--profile", profile, "--config", str(cfg))) as port:
        a = asyncio.run(_cruise_speed(tmp_path, port))
    rec = next(json.loads(x) for x in (tmp_path / "flight.jsonl").read_text().splitlines() if '"cruise_speed"' in x)
    assert (rec["param"], rec["reported_m_s"], rec["planning_v_a_m_s"], rec["fallback_v_a_m_s"]) == expect
    assert a.params.uav.airspeed_m_s == expect[2] and a.model_airspeed_m_s == 12.0
