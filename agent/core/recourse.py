"""One UAV's mission queue with recourse (pure): which customer it flies next, and what becomes of a refused one.

The campaign (sim_bridge/experiments/fast_mission.py) and the MAVLink agent (agent/runtime/agent.py) fly the
same queue; only where a handed-back delivery goes is the host's (the campaign's model of the coordinator, or
the real :class:`agent.fleet.coordinator.Coordinator`)::

    q = MissionQueue.of(customers, policy)
    while q:
        customer, kind = q.pop()
        node, t = ...                                   # the host: where and when the sortie would launch
        act = q.at_turn(customer, kind, node, covered)  # "fly" | "retry" | "hand_back" | "keep"
        if act in ("fly", "retry"):
            res = ...                                   # fly the sortie (agent.core.sortie.sortie_driver)
            after = q.after_sortie(customer, kind, delivered=..., refusal=res.refusal,
                                   last_estimate=res.last_estimate, lost=...)

The rule (:class:`agent.core.sortie.RecoursePolicy`, configs/agent.toml ``[recourse]``): the UAV's own
customers first (kind ``"first"``), in tour order; a delivery handed to it (``"handed"``, :meth:`hand_to`)
after them. A sortie that refuses its customer puts it at the end of the queue (``"deferred"``; with
``defer`` off -- a coordinator that hands a refusal on at once -- it leaves the queue). At its turn
:func:`agent.core.sortie.recourse_action` decides on the refusal, the UAV's latest estimate and the launch
node: ``"retry"`` (flown again, at most ``max_retries`` times), else ``"hand_back"`` or ``"keep"`` (no
hand-back configured: it stays undelivered). A retry or a handed delivery flies only from a launch whose
return target stays open through the launch decision (``covered``:
:func:`agent.core.sortie.launch_decision_covered`); otherwise it is handed back. A handed delivery refused
again is handed back (it is not retried by the UAV it was handed to).
"""

from __future__ import annotations

import collections
import dataclasses
import math
from typing import Any, Iterable, Mapping

import numpy as np

from agent.core.sortie import RecoursePolicy, Refusal, recourse_action

FIRST, DEFERRED, HANDED = "first", "deferred", "handed"
FLY, RETRY, HAND_BACK, KEEP = "fly", "retry", "hand_back", "keep"
DELIVERED, NONE = "delivered", "none"

__all__ = ["MissionQueue", "window_end_s", "FIRST", "DEFERRED", "HANDED", "FLY", "RETRY", "HAND_BACK", "KEEP",
           "DELIVERED", "NONE"]


@dataclasses.dataclass
class MissionQueue:
    """One UAV's queue of (customer, kind) and its recourse state. ``held``: customers this UAV took and has not
    handed back (its outcome is a success when all of them are delivered); ``counts``: refusals, retried,
    retried_delivered, handed_delivered, kept; ``refusal_checks``: refusals by the check that decided them."""

    policy: RecoursePolicy
    defer: bool = True      # False: a refused customer leaves the queue at once (the coordinator hands it on)
    items: collections.deque = dataclasses.field(default_factory=collections.deque)
    refusals: dict[int, Refusal] = dataclasses.field(default_factory=dict)
    tries: dict[int, int] = dataclasses.field(default_factory=dict)
    held: set[int] = dataclasses.field(default_factory=set)
    known: set[int] = dataclasses.field(default_factory=set)      # every customer ever queued here
    last_estimate: dict | None = None        # the estimate record of the UAV's latest decision (recourse_action)
    counts: dict[str, int] = dataclasses.field(default_factory=lambda: {
        "refusals": 0, "retried": 0, "retried_delivered": 0, "handed_delivered": 0, "kept": 0})
    refusal_checks: dict[str, int] = dataclasses.field(default_factory=dict)

    @classmethod
    def of(cls, customers: Iterable[int], policy: RecoursePolicy, *, defer: bool = True) -> "MissionQueue":
        """The queue of a UAV's own customers (tour order)."""
        q = cls(policy, defer)
        for c in customers:
            q.items.append((int(c), FIRST))
            q.known.add(int(c))
        return q

    def __len__(self) -> int:
        return len(self.items)

    def hand_to(self, customer: int) -> bool:
        """A delivery handed to this UAV (by the coordinator): flown after the queue so far. False (nothing
        changed) for a customer this queue already had: a delivery is handed to a UAV at most once."""
        c = int(customer)
        if c in self.known:
            return False
        self.known.add(c)
        self.items.append((c, HANDED))
        return True

    def pop(self) -> tuple[int, str]:
        """The next (customer, kind); the UAV holds it from now on."""
        c, kind = self.items.popleft()
        self.held.add(c)
        return c, kind

    def at_turn(self, customer: int, kind: str, launch_node: int, covered: bool) -> str:
        """What the UAV does with ``customer`` at its turn: ``"fly"`` (its own, or a handed one from a covered
        launch), ``"retry"`` (a deferred refusal the rule retries), ``"hand_back"`` (released: the coordinator
        decides where it goes) or ``"keep"`` (stays undelivered here). ``covered``: the launch's return target
        stays open through the launch decision (only a retry or a handed delivery needs it)."""
        c = int(customer)
        if kind == FIRST:
            return FLY
        if kind == HANDED:
            if covered:
                return FLY
            self.held.discard(c)
            return HAND_BACK
        act = recourse_action(self.refusals[c], self.last_estimate, int(launch_node), self.tries[c], self.policy)
        if act == RETRY and not covered:
            act = HAND_BACK if self.policy.hand_back else KEEP
        if act == RETRY:
            self.tries[c] += 1
            self.counts["retried"] += 1
        elif act == HAND_BACK:
            self.held.discard(c)
        else:
            self.counts["kept"] += 1
        return act

    def after_sortie(self, customer: int, kind: str, *, delivered: bool, refusal: Refusal | None,
                     last_estimate: Mapping[str, Any] | None, lost: bool = False) -> str:
        """A sortie to ``customer`` ended: ``"delivered"``; ``"deferred"`` (refused: at the end of the queue);
        ``"hand_back"`` (refused and released: a handed delivery, or ``defer`` off); ``"none"`` (not delivered,
        not a refusal -- e.g. a safe abort, a lost vehicle -- or recourse off). ``last_estimate``: the estimate
        record of the sortie's last decision (None: keep the previous one)."""
        c = int(customer)
        if last_estimate is not None:
            self.last_estimate = dict(last_estimate)
        if delivered:
            self.counts["retried_delivered"] += kind == DEFERRED
            self.counts["handed_delivered"] += kind == HANDED
            return DELIVERED
        if refusal is None or lost:
            return NONE
        self.counts["refusals"] += 1
        self.refusal_checks[refusal.check] = self.refusal_checks.get(refusal.check, 0) + 1
        self.refusals[c] = refusal
        if kind == HANDED or not self.defer:
            self.held.discard(c)
            return HAND_BACK
        if self.policy.max_retries > 0 or self.policy.hand_back:
            self.tries.setdefault(c, 0)
            self.items.append((c, DEFERRED))
            return DEFERRED
        return NONE


def window_end_s(targets: Any, open_until_s: Any, node: int, t_s: float) -> float:
    """When the return target ``node`` closes after ``t_s``: the latest end, not before ``t_s``, of the windows
    of ``targets`` (graph order, :class:`agent.core.step.ReturnWindows` ``open_until_s``) at that node (the
    depot's is inf); -inf when ``node`` is no target open after ``t_s``."""
    tg = np.asarray(targets)
    ends = np.asarray(open_until_s, dtype=float)[tg == int(node)]
    ends = ends[ends >= t_s]
    return float(np.max(ends)) if ends.size else -math.inf
