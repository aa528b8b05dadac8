"""One constructor of the sortie driver's policy from configs/agent.toml [flight]
(:meth:`agent.config.FlightParams.sortie_policy`): the agent and the campaign fly the same [flight] section; they
differ only in what the campaign does not simulate (the edge re-checks) and in its convergence poll."""

from __future__ import annotations

from agent.config import AgentConfig, FlightParams
from agent.core.sortie import SortiePolicy
from agent.runtime.sortie_host import SortieEffects
from sim_bridge.experiments.fast_mission import sortie_policy as campaign_policy

# every [flight] key the policy reads, off its default (a field read from the wrong key shows)
FLIGHT = FlightParams(cruise_alt_m=41.0, launch="ground", min_hover_s=7.0, measure_before_launch=False,
                      converge_timeout_s=33.0, reconverge_timeout_s=12.0, sortie_timeout_s=4321.0,
                      rtl_timeout_s=987.0, decision_period_s=3.5)
SHARED = dict(cruise_alt_m=41.0, launch="ground", min_hover_s=7.0, measure_before_launch=False,
              converge_timeout_s=33.0, reconverge_timeout_s=12.0, sortie_timeout_s=4321.0, rtl_timeout_s=987.0)


def test_the_agent_flies_its_flight_section():
    class _Host:               # sortie_policy reads only cfg.flight
        cfg = AgentConfig(flight=FLIGHT)
    assert SortieEffects.sortie_policy(_Host()) == SortiePolicy(   # type: ignore[arg-type]
        **SHARED, converge_poll_s=0.5, recheck_period_s=3.5, hold_redecide_period_s=3.5)


def test_the_campaign_flies_the_same_section_without_edge_rechecks():
    assert campaign_policy(FLIGHT) == SortiePolicy(**SHARED, converge_poll_s=1.0, recheck_period_s=None,
                                                   hold_redecide_period_s=None)
    assert campaign_policy(FLIGHT, holding=True) == SortiePolicy(**SHARED, converge_poll_s=1.0,
                                                                 recheck_period_s=None, hold_redecide_period_s=3.5)


def test_one_constructor():
    """Both are the config's: a change there reaches both (the two copies had drifted apart before)."""
    agent_p, camp_p = FLIGHT.sortie_policy(), campaign_policy(FLIGHT)
    for k, v in SHARED.items():
        assert getattr(agent_p, k) == getattr(camp_p, k) == v, k
