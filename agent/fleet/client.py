"""The agent-side fleet client (runtime layer, no MAVLink): what one UAV's agent says and hears.

    async with FleetClient(cfg, uav_id) as fc:
        await fc.wait_assignment(timeout_s=10)           # optional: the coordinator may be late
        fc.publish_status(t_s=..., ne_m=..., alt_rel_m=..., energy_rem_wh=..., margin_wh=..., phase=...)
        fc.publish_wind(t_s=..., ne_m=..., wind_ne_m_s=..., sigma_m_s=..., eps_m_s=..., tau_s=...)
        fc.publish_plan(t_s=..., path=[...], delivery_id=..., target=None, returning=False)
        seq = fc.report_delivery(delivery_id, "in_flight", t_s=...)   # retried until acknowledged
        fc.truck_plan, fc.truck_state, fc.assignment, fc.fleet_wind, fc.coordinator_alive
        wind = fc.wind_map(t_s).edge_wind(graph, t_s)                   # fleet wind -> per-edge EdgeWind
        win = fc.return_windows(graph.targets, t_s)   # the truck's latest windows (ReturnWindows), or None
        fc.plan_revision                                # their TruckPlan.revision (-1: no plan yet)

Subscriptions (all bounded): truck plan and this UAV's ``uav/<id>/assignments``, truck state and
fleet wind (drop-oldest: the latest wins), ``uav/<id>/ack`` (a full queue refuses the newest; the
event is re-sent and acknowledged again), the coordinator's liveliness token. Publications: status, local
wind estimate, plan (telemetry, the latest wins), delivery events (lossless + acknowledged).
Presence: the token ``ewr/<fleet>/alive/uav/<id>`` lives as long as the client.

Coordinator loss and return: nothing here blocks on the coordinator. While it is gone the client
keeps the last truck plan, assignment and fleet wind (``coordinator_alive`` is False, so the
agent flies on the last truck plan), and delivery events pile up unacknowledged. When its token
reappears (or its epoch changes) the client re-sends every unacknowledged event at once and
republishes its latest plan; events also go out again every ``ack_retry_period_s``
until a :class:`DeliveryAck` (or the ledger echo in ``Assignments``) covers them. If the echo
shows a state that differs from the client's own latest one (e.g. the coordinator marked the
delivery ``aborted``/``uav_lost`` while this UAV was only partitioned) the client reports its
state again with a new sequence number, which restores the truth in the ledger.

The late truck: the coordinator revises the truck plan (a delay shifts the later windows, a skipped
stop is removed; ``revision`` increments). The client keeps the newest revision of the newest epoch and
:meth:`FleetClient.return_windows` turns it into the planner's
:class:`~agent.core.step.ReturnWindows` (same targets, same order as
:func:`agent.core.step.graph_and_windows`: the depot always open, a stop the plan no longer lists closed).
With a live coordinator and a fresh :class:`TruckState` of the same revision, the truck's own state
decides whether a stop whose window is open *now* may be landed on: only while the truck dwells there
(otherwise it opens when the truck gets there by the truck's clock: the UAV holds and re-certifies that
wait, or diverts; once the truck has left it, it is closed).

Event sequence numbers: ``max(previous + 1, echoed last_event_seq + 1)`` per delivery -- 1, 2, 3, ...
-- so they continue across a client restart from the ledger echo (the idempotency key is
(delivery_id, uav_id, event_seq)) and stay within the coordinator's ``[ledger] max_seq_step`` of the
ledger. An event the coordinator refuses as out of range is acknowledged with the ledger's
``last_event_seq``; the client renumbers from there and reports its state again.
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import logging
import math
import time
import typing
from typing import Callable, Sequence

from agent.adapters.zenoh_link import (Policy, Presence, SessionSpec, ZenohLink, cancel_and_wait,
                                      consume)
from agent.core.errors import InputError
from agent.fleet.config import FleetConfig
from agent.fleet.messages import (EVENT_STATES, AssignedDelivery, Assignments, DeliveryAck, DeliveryEvent, FleetKeys,
                              FleetWind, LedgerPage, MessageError, RejectReason, TruckPlan, TruckState, UavPlan,
                              UavStatus, WindEstimateMsg, decode, encode)

log = logging.getLogger(__name__)

__all__ = ["FleetClient", "FleetPort", "PendingEvent", "LedgerView", "fetch_ledger"]


@typing.runtime_checkable
class FleetPort(typing.Protocol):
    """What the agent runtime needs from the fleet (``FleetClient`` is the Zenoh implementation; a
    test double or an offline stub implements the same surface)."""

    uav_id: int
    truck_plan: TruckPlan | None
    fleet_wind: FleetWind | None
    coordinator_alive: bool

    @property
    def assignment(self) -> tuple[AssignedDelivery, ...]: ...

    def delivery_id_for(self, customer_node: int) -> str | None: ...

    def publish_status(self, *, t_s: float, ne_m: Sequence[float], alt_rel_m: float, energy_rem_wh: float,
                       margin_wh: float, phase: str, next_node: int | None = None,
                       delivery_id: str | None = None) -> bool: ...

    def publish_estimate(self, est, ne_m: Sequence[float]) -> bool: ...

    def publish_plan(self, *, t_s: float, path: Sequence[int], delivery_id: str | None = None,
                     target: int | None = None, returning: bool = False, reason: str = "") -> bool: ...

    def report_delivery(self, delivery_id: str, state: str, *, t_s: float | None = None,
                        reason: str = "") -> int: ...

    def wind_map(self, t_s: float, params=None, *, exclude_self: bool = False): ...

    def return_windows(self, targets, t_s: float | None = None, *, not_there_hold_s: float = 2.0): ...


@dataclasses.dataclass
class PendingEvent:
    event: DeliveryEvent
    payload: bytes
    sends: int = 0
    last_sent_mono: float = -math.inf


class FleetClient:
    """One UAV's fleet session; ``async with FleetClient(cfg, uav_id) as fc``."""

    def __init__(self, cfg: FleetConfig, uav_id: int, *, link: ZenohLink | None = None,
                 wall_clock: Callable[[], float] = time.time):
        if isinstance(uav_id, bool) or not isinstance(uav_id, int) or not 0 <= uav_id <= 999_999:
            raise InputError(f"uav_id {uav_id!r}: must be an integer 0..999999")
        self.cfg, self.uav_id = cfg, uav_id
        self.keys = FleetKeys(cfg.fleet.name)
        self.link = link or ZenohLink(SessionSpec.for_role(cfg.network, "agent", cfg.security, uav_id=uav_id),
                                      name=f"uav{uav_id}", lossless_warn=cfg.queues.lossless_warn)
        self._wall = wall_clock
        self.truck_plan: TruckPlan | None = None
        self.truck_state: TruckState | None = None
        self._truck_state_rx_wall = -math.inf
        self.assignments: Assignments | None = None
        self.fleet_wind: FleetWind | None = None
        self.coordinator_alive = False
        self.coordinator_epoch = 0
        self.counters: collections.Counter = collections.Counter()
        self.acks: dict[tuple[str, int], DeliveryAck] = {}
        self._pending: dict[tuple[str, int], PendingEvent] = {}
        self._last_seq: dict[str, int] = {}
        self._local_state: dict[str, str] = {}
        self._local_reason: dict[str, str] = {}
        self._last_t_s = 0.0
        self._seq = collections.Counter()
        self._last_plan: bytes | None = None
        self._tasks: list[asyncio.Task] = []
        self._assigned = asyncio.Event()
        self._coord_up = asyncio.Event()
        self._resend_now = asyncio.Event()
        self._changed = asyncio.Event()

    # ------------------------------------------------------------------ lifecycle
    async def start(self) -> "FleetClient":
        await self.link.open()
        k, ln, q = self.keys, self.link, self.cfg.queues.telemetry_size
        inboxes = [
            # bounded everywhere (a flood on a key we read cannot grow memory): the plan and the assignments
            # are state (the latest wins, each carries its epoch/revision), acks are re-earned by re-sending
            (ln.subscribe(k.truck_plan, lambda key, p: decode(p, TruckPlan), topic="truck_plan",
                          policy=Policy.LATEST, maxsize=64), self._on_truck_plan),
            (ln.subscribe(k.uav(self.uav_id, "assignments"), self._decode_assignments, topic="assignments",
                          policy=Policy.LATEST, maxsize=64), self._on_assignments),
            (ln.subscribe(k.truck_state, lambda key, p: decode(p, TruckState), topic="truck_state",
                          policy=Policy.LATEST, maxsize=min(q, 16)), self._on_truck_state),
            (ln.subscribe(k.fleet_wind, lambda key, p: decode(p, FleetWind), topic="fleet_wind",
                          policy=Policy.LATEST, maxsize=min(q, 16)), self._on_fleet_wind),
            (ln.subscribe(k.uav(self.uav_id, "ack"), self._decode_ack, topic="ack", policy=Policy.BOUNDED,
                          maxsize=self.cfg.queues.delivery_size), self._on_ack),
            (ln.subscribe_liveliness(k.alive_coordinator, topic="alive_coordinator", history=True),
             self._on_coordinator_presence),
        ]
        ln.declare_token(k.alive_uav(self.uav_id))
        for i, (inbox, handler) in enumerate(inboxes):
            self._tasks.append(asyncio.create_task(self._consume(inbox, handler), name=f"uav{self.uav_id}-in{i}"))
        self._tasks.append(asyncio.create_task(self._retry_loop(), name=f"uav{self.uav_id}-retry"))
        return self

    async def stop(self) -> None:
        await cancel_and_wait(self._tasks)
        await self.link.close()

    async def __aenter__(self) -> "FleetClient":
        try:
            return await self.start()
        except BaseException:
            await self.stop()
            raise

    async def __aexit__(self, *exc) -> None:
        await self.stop()

    # ------------------------------------------------------------------ views
    @property
    def assignment(self) -> tuple[AssignedDelivery, ...]:
        """This UAV's deliveries in tour order (empty until the first Assignments arrives)."""
        return self.assignments.for_uav(self.uav_id) if self.assignments else ()

    @property
    def customers(self) -> list[int]:
        return [d.customer_node for d in self.assignment]

    def delivery_id_for(self, customer_node: int) -> str | None:
        for d in self.assignment:
            if d.customer_node == int(customer_node):
                return d.delivery_id
        return None

    @property
    def plan_revision(self) -> int:
        """The held truck plan's ``revision`` (-1 before any plan)."""
        return self.truck_plan.revision if self.truck_plan is not None else -1

    def truck_at(self, stop_node: int, *, max_age_s: float | None = None) -> bool | None:
        """Whether the truck dwells at ``stop_node`` now by its live state: True / False, or None when there
        is no live coordinator, no state younger than ``max_age_s`` wall seconds (default three state
        periods), or the state is of another plan revision than the held plan."""
        ts, plan = self.truck_state, self.truck_plan
        if ts is None or plan is None or not self.coordinator_alive:
            return None
        age = self._wall() - self._truck_state_rx_wall
        if age > (3.0 * self.cfg.rates.truck_state_period_s if max_age_s is None else max_age_s):
            return None
        if ts.epoch != plan.epoch or ts.plan_revision != plan.revision:
            return None
        return (ts.status == "dwelling" and 0 <= ts.next_stop < len(plan.stops)
                and plan.stops[ts.next_stop].node == int(stop_node))

    def truck_now_s(self) -> float:
        """The coordinator's mission time now: its latest truck state's ``t_s`` advanced by the state's age."""
        ts = self.truck_state
        if ts is None:
            return math.nan
        return ts.t_s + max(0.0, self._wall() - self._truck_state_rx_wall) * self.cfg.mission.time_scale

    def truck_passed(self, stop_index: int) -> bool:
        """By the live state (same revision), the truck has left stop ``stop_index`` of the held plan."""
        ts, plan = self.truck_state, self.truck_plan
        if ts is None or plan is None or ts.epoch != plan.epoch or ts.plan_revision != plan.revision:
            return False
        return ts.status == "returned" or ts.next_stop == -1 or ts.next_stop > stop_index

    def return_windows(self, targets, t_s: float | None = None, *, not_there_hold_s: float = 2.0):
        """The held truck plan as :class:`~agent.core.step.ReturnWindows` over ``targets`` (``graph.targets``:
        the depot first, then the stops, as :func:`agent.core.step.graph_and_windows` builds the plan's).

        The depot is always open; a stop is open during its revised ``[arrive_s, depart_s]``; a target the
        plan no longer lists (a skipped stop) is closed. With ``t_s`` (the UAV's mission time) and a live
        truck state (:meth:`truck_at` not None): a stop whose window is open at ``t_s`` but where the truck
        is not dwelling (the UAV's clock runs ahead of the truck's) opens when the truck gets there by the
        truck's own clock (``arrive_s`` minus :meth:`truck_now_s` from now, at least ``not_there_hold_s``), or
        is closed once the truck has left it; a stop the truck dwells at is open now. None before any truck
        plan arrived."""
        import numpy as np

        from agent.core.step import ReturnWindows

        plan = self.truck_plan
        if plan is None:
            return None
        tg = np.asarray(targets, dtype=np.int64)
        lo = np.full(tg.size, math.inf)
        hi = np.full(tg.size, -math.inf)
        entries: dict[int, list[int]] = {}
        for i, st in enumerate(plan.stops):
            entries.setdefault(int(st.node), []).append(i)
        for j, node in enumerate(tg.tolist()):
            if j == 0:                          # the depot
                lo[j], hi[j] = -math.inf, math.inf
                continue
            left = entries.get(node)
            if not left:
                continue                        # not in the plan (skipped): closed
            i = left.pop(0)
            st = plan.stops[i]
            lo[j], hi[j] = st.arrive_s, st.depart_s
            if t_s is None:
                continue
            there = self.truck_at(node)
            if there is None:
                continue
            if there:
                lo[j] = min(lo[j], float(t_s))
                hi[j] = max(hi[j], float(t_s))
            elif lo[j] <= t_s <= hi[j] or self.truck_passed(i):
                if self.truck_passed(i):
                    lo[j], hi[j] = math.inf, -math.inf
                else:       # not there yet by the truck's clock: it arrives arrive_s - (its now) from now
                    lo[j] = float(t_s) + max(st.arrive_s - self.truck_now_s(), not_there_hold_s)
                    hi[j] = max(hi[j], lo[j])
        return ReturnWindows(lo, hi)

    @property
    def unacked(self) -> list[DeliveryEvent]:
        return [p.event for p in self._pending.values()]

    async def wait_assignment(self, timeout_s: float) -> tuple[AssignedDelivery, ...]:
        """This UAV's assignment, once both the assignments and the truck plan have arrived;
        raises TimeoutError if they did not within ``timeout_s``."""
        await asyncio.wait_for(self._assigned.wait(), timeout_s)
        return self.assignment

    async def wait_coordinator(self, timeout_s: float) -> None:
        await asyncio.wait_for(self._coord_up.wait(), timeout_s)

    async def wait_acked(self, timeout_s: float) -> bool:
        """True once every reported event is acknowledged (False on timeout)."""
        loop = asyncio.get_running_loop()
        end = loop.time() + timeout_s
        while self._pending:
            if loop.time() >= end:
                return False
            await asyncio.sleep(0.02)
        return True

    async def fetch_ledger(self, timeout_s: float = 2.0, *, page_size: int | None = None,
                           max_rows: int = 10_000_000) -> "LedgerView | None":
        """Every row of the coordinator's ledger, page by page (None when no coordinator answers a page
        within ``timeout_s``). Under the fleet ACL a UAV may not query the ledger: then None."""
        return await fetch_ledger(self.link, self.keys, timeout_s=timeout_s,
                                  page_size=page_size or self.cfg.ledger.page_size, max_rows=max_rows)

    # ------------------------------------------------------------------ publishing (sync, never blocks)
    def publish_status(self, *, t_s: float, ne_m: Sequence[float], alt_rel_m: float, energy_rem_wh: float,
                       margin_wh: float, phase: str, next_node: int | None = None,
                       delivery_id: str | None = None) -> bool:
        """Telemetry; returns False if the message could not be sent (link closed)."""
        msg = UavStatus(uav_id=self.uav_id, seq=self._next("status"), t_s=t_s, ne_m=tuple(ne_m), alt_rel_m=alt_rel_m,
                        energy_rem_wh=energy_rem_wh, margin_wh=margin_wh, phase=phase, next_node=next_node,
                        delivery_id=delivery_id, sent_wall_s=self._wall())
        self._last_t_s = msg.t_s
        return self.link.put(self.keys.uav(self.uav_id, "status"), encode(msg), topic="status")

    def publish_wind(self, *, t_s: float, ne_m: Sequence[float], wind_ne_m_s: Sequence[float], sigma_m_s: float,
                     eps_m_s: float, tau_s: float, converged: bool = True) -> bool:
        msg = WindEstimateMsg(uav_id=self.uav_id, seq=self._next("wind"), t_s=t_s, ne_m=tuple(ne_m),
                           wind_ne_m_s=tuple(wind_ne_m_s), sigma_m_s=sigma_m_s, eps_m_s=eps_m_s, tau_s=tau_s,
                           converged=converged, sent_wall_s=self._wall())
        return self.link.put(self.keys.uav(self.uav_id, "wind"), encode(msg), topic="wind")

    def publish_estimate(self, est, ne_m: Sequence[float]) -> bool:
        """Publish an :class:`agent.core.estimation.estimator.WindEstimate` observed at ``ne_m`` (its larger-eigenvalue
        sigma, as :class:`~agent.core.estimation.fleet_wind.FleetWindMap` fuses it)."""
        return self.publish_wind(t_s=est.t_s, ne_m=ne_m, wind_ne_m_s=(est.north_m_s, est.east_m_s),
                                 sigma_m_s=min(float(est.sigma_max_m_s), 100.0), eps_m_s=min(est.eps_m_s, 100.0),
                                 tau_s=min(est.tau_s, 1e8), converged=bool(est.converged))

    def wind_map(self, t_s: float, params=None, *, exclude_self: bool = False):
        """A :class:`~agent.core.estimation.fleet_wind.FleetWindMap` of the latest fleet wind, in *this* agent's clock.

        Each observation is re-stamped ``t_s - age_s - transit`` (transit = wall time since the
        coordinator sent it, times ``mission.time_scale``), so differing vehicle clocks do not matter.
        ``exclude_self`` leaves out this UAV's own (delayed) observations, for an agent that adds its
        fresh estimate itself (``map.observe(f"uav{uav_id}", t_s, ne_m, estimate)``). Then call
        ``map.edge_wind(graph, t_s)`` for the planner's :class:`~agent.core.graph.EdgeWind`.
        """
        from agent.adapters.toml_config import load_fleet_wind_params
        from agent.core.estimation.fleet_wind import FleetWindMap
        from agent.core.estimation.fleet_wind import WindObservation as MapObservation

        m = FleetWindMap(params if params is not None else load_fleet_wind_params())   # configs/estimator.toml
        fw = self.fleet_wind
        if fw is None:
            return m
        transit = max(0.0, self._wall() - fw.sent_wall_s) * self.cfg.mission.time_scale
        for o in sorted(fw.observations, key=lambda o: -o.age_s):  # oldest first, per source in order
            if exclude_self and o.uav_id == self.uav_id:
                continue
            m.add(MapObservation(f"uav{o.uav_id}", float(t_s) - o.age_s - transit, o.ne_m[0], o.ne_m[1],
                                 o.wind_ne_m_s[0], o.wind_ne_m_s[1], o.sigma_m_s ** 2, o.tau_s))
        return m

    def publish_plan(self, *, t_s: float, path: Sequence[int], delivery_id: str | None = None,
                     target: int | None = None, returning: bool = False, reason: str = "") -> bool:
        msg = UavPlan(uav_id=self.uav_id, seq=self._next("plan"), t_s=t_s, delivery_id=delivery_id,
                      path=tuple(int(v) for v in path), target=target, returning=returning, reason=reason[:200],
                      sent_wall_s=self._wall())
        self._last_plan = encode(msg)
        return self.link.put(self.keys.uav(self.uav_id, "plan"), self._last_plan, topic="plan")

    def report_delivery(self, delivery_id: str, state: str, *, t_s: float | None = None, reason: str = "") -> int:
        """Record a delivery state change (``in_flight``, ``delivered``, ``aborted``, ``failed``).

        Sent now and re-sent until acknowledged; returns the event's ``event_seq``. Never blocks.
        """
        if state not in EVENT_STATES:
            raise InputError(f"report_delivery({delivery_id!r}): state {state!r} is not one of {EVENT_STATES}")
        echo = 0
        for d in self.assignment:
            if d.delivery_id == delivery_id:
                echo = d.last_event_seq
        seq = max(self._last_seq.get(delivery_id, 0) + 1, echo + 1)
        ev = DeliveryEvent(delivery_id=delivery_id, uav_id=self.uav_id, event_seq=seq, state=state,
                           t_s=self._last_t_s if t_s is None else t_s, reason=reason[:200], sent_wall_s=self._wall())
        self._last_seq[delivery_id] = seq
        self._local_state[delivery_id] = state
        self._local_reason[delivery_id] = reason[:200]
        pend = PendingEvent(ev, encode(ev))
        self._pending[(delivery_id, seq)] = pend
        self._send(pend)
        self.counters["events_reported"] += 1
        return seq

    def _send(self, p: PendingEvent) -> None:
        p.sends += 1
        p.last_sent_mono = time.monotonic()
        if p.sends > 1:
            self.counters["event_resends"] += 1
        self.link.put(self.keys.uav(self.uav_id, "delivery"), p.payload, topic="delivery", lossless=True)

    def _next(self, what: str) -> int:
        self._seq[what] += 1
        return self._seq[what]

    # ------------------------------------------------------------------ tasks
    async def _consume(self, inbox, handler) -> None:
        await consume(inbox, handler, self.counters, f"uav {self.uav_id}")

    async def _retry_loop(self) -> None:
        period = self.cfg.rates.ack_retry_period_s
        while True:
            try:
                await asyncio.wait_for(self._resend_now.wait(), min(period, 0.1))
            except asyncio.TimeoutError:
                pass
            now = time.monotonic()
            if self._resend_now.is_set():
                self._resend_now.clear()
                self._resync()
                continue
            for p in list(self._pending.values()):
                if now - p.last_sent_mono >= period:
                    self._send(p)

    def _resync(self) -> None:
        """The coordinator is (back): every unacked event now, and our latest plan (plans go out on change
        only; status is periodic anyway)."""
        self.counters["resyncs"] += 1
        for p in list(self._pending.values()):
            self._send(p)
        if self._last_plan is not None:
            self.link.put(self.keys.uav(self.uav_id, "plan"), self._last_plan, topic="plan")

    # ------------------------------------------------------------------ handlers (loop thread)
    def _decode_assignments(self, key: str, payload: bytes) -> Assignments:
        m = decode(payload, Assignments)
        if any(d.uav_id != self.uav_id for d in m.deliveries):
            raise MessageError(f"{key}: assignments for another UAV", RejectReason.KEY_MISMATCH)
        return m

    def _decode_ack(self, key: str, payload: bytes) -> DeliveryAck:
        ack = decode(payload, DeliveryAck)
        if ack.uav_id != self.uav_id:
            raise MessageError(f"{key}: ack for uav {ack.uav_id}", RejectReason.KEY_MISMATCH)
        return ack

    def _note_epoch(self, epoch: int) -> None:
        if epoch != self.coordinator_epoch:
            if self.coordinator_epoch:
                self.counters["coordinator_restarts_seen"] += 1
                self._resend_now.set()
            self.coordinator_epoch = epoch

    def _on_truck_plan(self, m: TruckPlan) -> None:
        cur = self.truck_plan
        if cur is not None and m.epoch == cur.epoch and m.revision < cur.revision:
            self.counters["truck_plan_out_of_order"] += 1
            return
        if cur is None or m.revision != cur.revision or m.epoch != cur.epoch:
            self.counters["truck_plan_revisions"] += 1
        self.truck_plan = m
        self._note_epoch(m.epoch)
        if self.assignments is not None:
            self._assigned.set()

    def _on_truck_state(self, m: TruckState) -> None:
        if self.truck_state is None or m.epoch != self.truck_state.epoch or m.seq > self.truck_state.seq:
            self.truck_state = m
            self._truck_state_rx_wall = self._wall()

    def _on_fleet_wind(self, m: FleetWind) -> None:
        self.fleet_wind = m

    def _on_assignments(self, m: Assignments) -> None:
        cur = self.assignments
        if cur is not None and m.epoch == cur.epoch and m.revision < cur.revision:
            self.counters["assignments_out_of_order"] += 1
            return
        self.assignments = m
        self._note_epoch(m.epoch)
        if self.truck_plan is not None:
            self._assigned.set()
        for d in m.for_uav(self.uav_id):
            # the ledger echo acknowledges every event up to last_event_seq
            for key in [k for k in self._pending if k[0] == d.delivery_id and k[1] <= d.last_event_seq]:
                del self._pending[key]
                self.counters["acked_by_echo"] += 1
            mine = self._local_state.get(d.delivery_id)
            if (mine is not None and d.state != mine and d.last_event_seq >= self._last_seq.get(d.delivery_id, 0)
                    and not any(k[0] == d.delivery_id for k in self._pending)):
                # the ledger disagrees with what we know (e.g. marked uav_lost while we were cut off)
                self.counters["echo_corrections"] += 1
                self.report_delivery(d.delivery_id, mine, reason=self._local_reason.get(d.delivery_id) or "resync")

    def _on_ack(self, ack: DeliveryAck) -> None:
        self.acks[(ack.delivery_id, ack.event_seq)] = ack
        if self._pending.pop((ack.delivery_id, ack.event_seq), None) is not None:
            self.counters["acked"] += 1
            if not ack.applied and ack.last_event_seq < ack.event_seq - 1 and \
                    self._last_seq.get(ack.delivery_id, 0) == ack.event_seq and \
                    not any(k[0] == ack.delivery_id for k in self._pending):
                # refused as out of range: renumber from the ledger and report our state again
                self.counters["renumbered"] += 1
                self._last_seq[ack.delivery_id] = ack.last_event_seq
                mine = self._local_state.get(ack.delivery_id)
                if mine is not None:
                    self.report_delivery(ack.delivery_id, mine, reason=self._local_reason.get(ack.delivery_id, ""))
        self._note_epoch(ack.epoch)

    def _on_coordinator_presence(self, p: Presence) -> None:
        if p.alive:
            self.coordinator_alive = True
            self._coord_up.set()
            self.counters["coordinator_appeared"] += 1
            self._resend_now.set()
        else:
            self.coordinator_alive = False
            self._coord_up.clear()
            self.counters["coordinator_lost"] += 1
            log.info("uav %d: coordinator lost; keeping the last truck plan", self.uav_id)


@dataclasses.dataclass(frozen=True)
class LedgerView:
    """The ledger as one getter assembled it from :class:`LedgerPage` replies."""

    mission_id: str
    epoch: int
    deliveries: tuple[AssignedDelivery, ...]
    pages: int


async def fetch_ledger(link: ZenohLink, keys: FleetKeys, *, timeout_s: float = 2.0, page_size: int = 200,
                       max_rows: int = 10_000_000) -> LedgerView | None:
    """Page through ``ewr/<fleet>/ledger`` (``offset``/``limit`` selector parameters) until ``total``."""
    rows: list[AssignedDelivery] = []
    offset, pages, first = 0, 0, None
    while True:
        replies = await link.query(f"{keys.ledger}?offset={offset};limit={int(page_size)}",
                                   lambda key, p: decode(p, LedgerPage), topic="ledger_reply", timeout_s=timeout_s)
        if not replies:
            return None
        page = replies[0]
        if first is None:
            first = page
        elif page.epoch != first.epoch or page.mission_id != first.mission_id:
            raise MessageError(f"{keys.ledger}: the coordinator changed (epoch {first.epoch} -> {page.epoch}) "
                               "while the ledger was read", RejectReason.STALE)
        pages += 1
        rows.extend(page.deliveries)
        offset += len(page.deliveries)
        if offset >= page.total or not page.deliveries or len(rows) >= max_rows:
            return LedgerView(first.mission_id, first.epoch, tuple(rows), pages)
