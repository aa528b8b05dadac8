"""The run's exit status says what happened (issue 22 item 8): a pilot's hand-back that returned to a certified
target without the delivery is exit 3 (ended by a pilot), not 5 ("refused everything"). The results are built
by the agent's own ``_result`` as ``_fly_under_pilot`` books a hand-back's return (logic: no link needed)."""

from __future__ import annotations

import pytest

from agent.adapters.toml_config import load_model_params
from agent.config import AgentConfig
from agent.core.mission import Outcome, start_sortie
from agent.runtime.agent import Agent


def _agent(tmp_path) -> Agent:
    return Agent(AgentConfig(flight_log=str(tmp_path / "flight.jsonl")), load_model_params(), "udpout:127.0.0.1:1")


def _sortie(a: Agent, customer: int, delivered: bool):
    import dataclasses

    s = start_sortie(a.uav_id, customer, int(a.scenario.depot), a.params.uav.payload_kg)
    return dataclasses.replace(s, delivered=delivered, outcome=Outcome.SUCCESS if delivered else Outcome.SAFE_ABORT)


@pytest.mark.parametrize("results, code", [
    ([("refused", None)], 5),                                # refused at launch, nothing else: refused everything
    ([("handed back", False)], 3),                           # a pilot's hand-back that returned undelivered
    ([("handed back", False), ("refused", None)], 3),
    ([("handed back", True)], 0),                            # handed back after the delivery, returned: delivered
    ([("handed back, delivery resumed", True)], 0),
    ([("delivered", None), ("handed back", False)], 3),      # one delivery, but a pilot cut the other short
])
def test_a_hand_back_that_returns_undelivered_is_exit_3_not_refused_everything(tmp_path, results, code):
    a = _agent(tmp_path)
    for i, (what, delivered) in enumerate(results):
        c = int(a.customers[i])
        if what == "refused":
            a.results.append(a._result(_sortie(a, c, False), c))
        elif what == "delivered":
            a.results.append(a._result(_sortie(a, c, True), c))
        else:                               # as _fly_under_pilot books it (Diverted after the hand-back)
            a.results.append(a._result(_sortie(a, c, delivered), c, diverted=0, landed_node=0, pilot=what))
    a.log.close()
    assert a.exit_code == code, a.results
