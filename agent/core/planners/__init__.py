"""Planners behind one interface: EWR (:mod:`.ewr`), the six baselines (:mod:`.baselines`),
incremental D* Lite (:mod:`.dstar_lite`) and the fused fleet step (:mod:`.fleet`, :mod:`.fleet_kernel`)."""

from __future__ import annotations

from typing import Callable

from agent.core.graph import cost_to_goal
from agent.core.planners.base import Planner
from agent.core.planners.baselines import (DStarLitePlanner, EnergySPPlanner, GreedyEnergyPlanner,
                                           InitialWindSPPlanner, OnlineReplanPlanner, SPNoWindPlanner)
from agent.core.planners.ewr import EWRPlanner

PLANNERS: dict[str, Callable[[], Planner]] = {
    "EWR": EWRPlanner,
    "SP-NoWind": SPNoWindPlanner,
    "Energy-SP": EnergySPPlanner,
    "Initial-Wind-SP": InitialWindSPPlanner,
    "Online-Replan": OnlineReplanPlanner,
    "D* Lite": DStarLitePlanner,
    "Greedy-Energy": GreedyEnergyPlanner,
}


def make_planner(name: str) -> Planner:
    try:
        return PLANNERS[name]()
    except KeyError:
        from agent.core.planners.baselines import make_variant   # a baseline with an operator's rule

        p = make_variant(name)
        if p is None:
            raise ValueError(f"unknown planner {name!r}; expected one of {list(PLANNERS)}, or a baseline "
                             "with an operator's rule ('Online-Replan R30', 'SP-NoWind W0.4')") from None
        return p


__all__ = ["PLANNERS", "make_planner", "Planner", "EWRPlanner", "SPNoWindPlanner", "EnergySPPlanner",
           "InitialWindSPPlanner", "OnlineReplanPlanner", "DStarLitePlanner", "GreedyEnergyPlanner",
           "cost_to_goal"]
