"""The planner interface shared by EWR and the baselines: ``decide(ctx, obs) -> Decision`` per waypoint."""


from __future__ import annotations

from typing import Protocol


from agent.core.step import Decision, StepContext, UavObservation


class Planner(Protocol):
    name: str

    def start_leg(self, uav_id: int) -> None: ...

    def decide(self, ctx: StepContext, obs: UavObservation) -> Decision: ...


def _at_target(ctx: StepContext, v: int) -> bool:
    return ctx.target_available(v)


