"""Mission state machine of one sortie: loaded outbound, delivery, return, final approach.

Every transition checks the previous state, failsafe first (a crash ends everything):

    outbound_loaded --arrive(customer)--> delivery --drop--> return_unloaded --last edge--> final_approach
    outbound_loaded --planner returns (abort)--> return_loaded --last edge--> final_approach
    final_approach --arrive(target)--> landed: SUCCESS if delivered else SAFE_ABORT
    any phase --true energy exhausted in the air--> RETURN_FAILURE

Payload follows the phase (the parcel is carried until it is dropped at the customer), and
rho_phase (eq. adaptive_margin) is read from the phase. A mission of a UAV is a sequence of
sorties (one parcel each, battery swapped on the truck between them); its outcome is
RETURN_FAILURE if any sortie failed, SUCCESS if all succeeded, SAFE_ABORT otherwise.
"""

from __future__ import annotations

import dataclasses
import enum

from agent.core.step import Decision


class Outcome(enum.Enum):
    IN_PROGRESS = "in_progress"
    SUCCESS = "success"
    SAFE_ABORT = "safe_abort"
    RETURN_FAILURE = "return_failure"


class TransitionError(RuntimeError):
    """A transition was requested that the current state does not allow (a bug in the caller)."""


@dataclasses.dataclass(frozen=True)
class SortieState:
    uav_id: int
    customer: int
    node: int
    phase: str = "outbound_loaded"
    payload_kg: float = 0.5
    delivered: bool = False
    target: int | None = None
    outcome: Outcome = Outcome.IN_PROGRESS

    @property
    def done(self) -> bool:
        return self.outcome is not Outcome.IN_PROGRESS

    @property
    def goal(self) -> int | None:
        """The planner's goal: the customer while outbound, None (a return target) afterwards."""
        return self.customer if self.phase == "outbound_loaded" else None


def start_sortie(uav_id: int, customer: int, launch_node: int, payload_kg: float) -> SortieState:
    return SortieState(uav_id=uav_id, customer=customer, node=launch_node, payload_kg=payload_kg)


def on_decision(s: SortieState, d: Decision) -> SortieState:
    """Apply a planner decision: an abort turns outbound into a loaded return; the last edge is final approach."""
    if s.done:
        raise TransitionError(f"uav {s.uav_id}: sortie already ended ({s.outcome.value})")
    phase = s.phase
    if d.returning and phase == "outbound_loaded":
        phase = "return_loaded"
    if d.returning and d.edge is not None and len(d.path) == 2 and phase in ("return_loaded", "return_unloaded"):
        phase = "final_approach"
    return dataclasses.replace(s, phase=phase, target=d.target if d.returning else s.target)


def on_arrival(s: SortieState, node: int) -> SortieState:
    """The vehicle reached waypoint ``node``."""
    if s.done:
        raise TransitionError(f"uav {s.uav_id}: sortie already ended ({s.outcome.value})")
    s = dataclasses.replace(s, node=node)
    if s.phase == "outbound_loaded" and node == s.customer:
        return dataclasses.replace(s, phase="delivery")
    return s


def on_drop(s: SortieState) -> SortieState:
    """Payload released at the customer."""
    if s.phase != "delivery":
        raise TransitionError(f"uav {s.uav_id}: drop requested in phase {s.phase}")
    return dataclasses.replace(s, phase="return_unloaded", payload_kg=0.0, delivered=True)


def on_landed(s: SortieState, node: int) -> SortieState:
    """Landed at a return target (truck stop or depot)."""
    if s.done:
        raise TransitionError(f"uav {s.uav_id}: sortie already ended ({s.outcome.value})")
    if s.phase in ("outbound_loaded", "delivery"):
        # landing before any return decision (e.g. refusing to launch at the truck) is a safe abort
        return dataclasses.replace(s, node=node, outcome=Outcome.SAFE_ABORT)
    return dataclasses.replace(s, node=node, phase="final_approach",
                               outcome=Outcome.SUCCESS if s.delivered else Outcome.SAFE_ABORT)


def on_energy_exhausted(s: SortieState) -> SortieState:
    """Failsafe first: true energy ran out in the air."""
    if s.done:
        return s
    return dataclasses.replace(s, outcome=Outcome.RETURN_FAILURE)


def mission_outcome(sorties: list[SortieState]) -> Outcome:
    if any(s.outcome is Outcome.RETURN_FAILURE for s in sorties):
        return Outcome.RETURN_FAILURE
    if any(s.outcome is Outcome.IN_PROGRESS for s in sorties):
        return Outcome.IN_PROGRESS
    if sorties and all(s.outcome is Outcome.SUCCESS for s in sorties):
        return Outcome.SUCCESS
    return Outcome.SAFE_ABORT
