"""The one mission queue (agent/core/recourse.py) the campaign and the agent fly: own customers first, a refusal
deferred to the end and decided at its turn (retry once on a moved estimate or another launch node, else hand
back, or keep without hand-back), deliveries handed to the UAV appended once, never a retry or a handed
delivery from an uncovered launch."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from agent.core.recourse import (DEFERRED, DELIVERED, FIRST, FLY, HAND_BACK, HANDED, KEEP, NONE, RETRY,
                                 MissionQueue, window_end_s)
from agent.core.sortie import RecoursePolicy, Refusal

POLICY = RecoursePolicy()           # configs/agent.toml [recourse]: 1 retry, 1 m/s, 0.5 m/s, new route, hand back


def _refusal(customer: int, launch_node: int = 0, n: float = 8.0, e: float = 0.0, eps: float = 2.0) -> Refusal:
    return Refusal(customer, launch_node, launch_node, 100.0, "filter", "no admissible edge", (n, e), eps, True)


def _est(n: float = 8.0, e: float = 0.0, eps: float = 2.0) -> dict:
    return {"north_m_s": n, "east_m_s": e, "eps_m_s": eps}


def _refuse(q: MissionQueue, c: int, kind: str, est: dict | None = None, node: int = 0) -> str:
    return q.after_sortie(c, kind, delivered=False, refusal=_refusal(c, node), last_estimate=est or _est())


def test_own_customers_first_a_refusal_goes_to_the_end_and_is_retried_once_on_a_moved_estimate():
    q = MissionQueue.of([5, 6], POLICY)
    assert q.pop() == (5, FIRST) and q.at_turn(5, FIRST, 0, covered=False) == FLY   # own: no coverage needed
    assert _refuse(q, 5, FIRST) == DEFERRED
    assert q.pop() == (6, FIRST)
    # customer 6's sortie decided on a wind 1.5 m/s calmer: the estimate moved enough
    assert q.after_sortie(6, FIRST, delivered=True, refusal=None, last_estimate=_est(n=6.5)) == DELIVERED
    assert q.pop() == (5, DEFERRED)
    assert q.at_turn(5, DEFERRED, 0, covered=True) == RETRY
    assert q.counts["retried"] == 1 and q.tries[5] == 1
    # refused again: deferred once more, and at its turn the retry is used up: handed back
    assert _refuse(q, 5, DEFERRED, _est(n=2.0)) == DEFERRED
    assert q.pop() == (5, DEFERRED) and q.at_turn(5, DEFERRED, 0, covered=True) == HAND_BACK
    assert not q and 5 not in q.held and q.held == {6}
    assert q.counts["refusals"] == 2 and q.refusal_checks == {"filter": 2}


def test_an_unchanged_estimate_is_handed_back_and_a_retry_delivered_is_counted():
    q = MissionQueue.of([5], POLICY)
    q.pop()
    _refuse(q, 5, FIRST, _est())
    q.pop()
    assert q.at_turn(5, DEFERRED, 0, covered=True) == HAND_BACK       # nothing changed since the refusal
    assert q.held == set() and q.counts["retried"] == 0
    q2 = MissionQueue.of([5], POLICY)
    q2.pop()
    _refuse(q2, 5, FIRST, _est())
    q2.pop()
    assert q2.at_turn(5, DEFERRED, 3, covered=True) == RETRY          # another launch node: another route
    assert q2.after_sortie(5, DEFERRED, delivered=True, refusal=None, last_estimate=None) == DELIVERED
    assert q2.counts["retried_delivered"] == 1 and q2.last_estimate == _est()   # None keeps the latest


def test_without_hand_back_a_refusal_is_kept_undelivered():
    q = MissionQueue.of([5], dataclasses.replace(POLICY, hand_back=False))
    q.pop()
    _refuse(q, 5, FIRST)
    q.pop()
    assert q.at_turn(5, DEFERRED, 0, covered=True) == KEEP
    assert q.held == {5} and q.counts["kept"] == 1 and not q
    # recourse off altogether: the refusal is not even deferred
    off = MissionQueue.of([5], RecoursePolicy(max_retries=0, hand_back=False))
    off.pop()
    assert _refuse(off, 5, FIRST) == NONE and not off and off.held == {5}


def test_never_a_retry_from_an_uncovered_launch():
    q = MissionQueue.of([5], POLICY)
    q.pop()
    _refuse(q, 5, FIRST, _est(n=8.0))
    q.pop()
    q.last_estimate = _est(n=1.0)                                      # the estimate moved 7 m/s: a retry ...
    assert q.at_turn(5, DEFERRED, 0, covered=False) == HAND_BACK       # ... but not from that launch
    assert q.counts["retried"] == 0 and q.held == set()
    keep = MissionQueue.of([5], dataclasses.replace(POLICY, hand_back=False))
    keep.pop()
    _refuse(keep, 5, FIRST, _est(n=8.0))
    keep.pop()
    keep.last_estimate = _est(n=1.0)
    assert keep.at_turn(5, DEFERRED, 0, covered=False) == KEEP


def test_a_handed_delivery_is_appended_once_flown_from_a_covered_launch_and_never_retried_there():
    q = MissionQueue.of([5], POLICY)
    assert q.hand_to(9) and not q.hand_to(9) and not q.hand_to(5)     # once, and never one it had
    assert [q.pop(), q.pop()] == [(5, FIRST), (9, HANDED)]
    assert q.at_turn(9, HANDED, 0, covered=True) == FLY
    assert _refuse(q, 9, HANDED) == HAND_BACK and 9 not in q.held and not q   # refused there: handed on
    q.hand_to(11)
    q.pop()
    assert q.at_turn(11, HANDED, 0, covered=False) == HAND_BACK and 11 not in q.held
    q.hand_to(12)
    q.pop()
    assert q.after_sortie(12, HANDED, delivered=True, refusal=None, last_estimate=None) == DELIVERED
    assert q.counts["handed_delivered"] == 1 and q.held == {5, 12}


def test_with_a_coordinator_a_refusal_leaves_the_queue_at_once():
    q = MissionQueue.of([5, 6], POLICY, defer=False)
    q.pop()
    assert _refuse(q, 5, FIRST) == HAND_BACK and q.held == set() and list(q.items) == [(6, FIRST)]
    # a lost vehicle's refusal is no recourse; a sortie that is neither delivered nor refused changes nothing
    q.pop()
    assert q.after_sortie(6, FIRST, delivered=False, refusal=_refusal(6), last_estimate=None, lost=True) == NONE
    assert q.after_sortie(6, FIRST, delivered=False, refusal=None, last_estimate=None) == NONE
    assert q.held == {6} and q.counts["refusals"] == 1


def test_window_end_is_the_latest_close_after_now_at_that_node():
    targets = np.array([0, 4, 7, 4])
    until = np.array([math.inf, 100.0, 300.0, 500.0])
    assert window_end_s(targets, until, 0, 1e9) == math.inf           # the depot
    assert window_end_s(targets, until, 4, 50.0) == 500.0             # its later visit
    assert window_end_s(targets, until, 4, 600.0) == -math.inf        # gone
    assert window_end_s(targets, until, 3, 0.0) == -math.inf          # no target
