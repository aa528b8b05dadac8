"""The truck-side fleet coordinator (runtime layer): mission, assignments, fleet wind, delivery ledger.

What it does, over one :class:`~agent.adapters.zenoh_link.ZenohLink` session:

* loads the mission (:func:`load_mission`: a seeded scenario ``generate_scenario(customers, uavs,
  seed)``, from ``configs/fleet.toml`` or a JSON scenario file) and assigns customers to UAVs (the
  scenario's balanced angular-sector assignment, paper "Task Allocation"; a file may override it);
* publishes the truck's live state (position on its live schedule, ``truck_state_period_s``), and the
  truck plan (revised by :meth:`Coordinator.delay_truck` / :meth:`Coordinator.skip_stop`: a late truck or
  a skipped stop bumps ``revision`` and is published at once) and the assignments
  with their ledger echo (every ``resync_period_s``, at once when a UAV's liveliness token
  appears, and shortly after a delivery changed), so late joiners and restarted peers resync;
* receives statuses, wind estimates, plans (telemetry, drop-oldest) and delivery events
  (lossless); applies events to the SQLite :class:`~agent.adapters.ledger.Ledger` idempotently and answers
  each with a :class:`~agent.fleet.messages.DeliveryAck` on ``uav/<id>/ack``;
* fuses the fleet wind map (:class:`agent.core.estimation.fleet_wind.FleetWindMap`: per-UAV trails of
  estimates, variance inflated with distance and age, inverse-variance fusion of the nearest
  sources) and republishes its observations, with the fused wind at the truck, every
  ``fleet_wind_period_s``; estimates are stamped with the mission clock on reception, so UAVs'
  differing vehicle clocks never meet;
* watches UAV liveliness: a token that disappears has its ``in_flight`` deliveries marked
  ``aborted`` / ``uav_lost`` (never deleted; a later UAV event with a higher sequence restores the
  truth). After a restart, UAVs holding in-flight rows whose token is not back within
  ``lost_grace_s`` are marked the same way;
* recourse (:func:`agent.core.sortie.hand_back_to`): a delivery its UAV reports ``aborted`` as refused (the
  reason begins with one of :data:`HAND_BACK_PREFIXES`, e.g. the agent's "not certifiable at launch: ..."),
  or one handed back by :meth:`Coordinator.hand_back`, goes to the next live UAV still flying its queue (one
  holding an ``assigned`` or ``in_flight`` row; the agent flies what it is handed between sorties and hands
  back what it will not fly) (a new ``assigned`` row of
  it, published at once), else to the truck; the refusing UAV's row keeps ``aborted``, its reason followed by
  ``; handed back to uav <k>`` / ``; handed back to the truck`` (``Ledger.hand_back``). A delivery is handed on
  at most once per UAV (a UAV that already had it is never chosen again), so it cannot circle, and not again
  while another UAV holds it (``hand_back_held_elsewhere``). A UAV declared lost (token gone, or not back
  ``lost_grace_s`` after a restart) has each delivery handed to it that it still holds ``assigned`` handed on by
  the same rule, reason ``handed on: uav <k> lost`` (:meth:`Coordinator.hand_on_lost`, ``Ledger.hand_on``: the
  ledger decides, so a restart hands nothing twice); never an ``in_flight`` one (it may still be flying it), nor
  its own tour's (it flies those through a partition); a UAV that comes back is not given back what was handed on;
* serves the ledger on the ``ewr/<fleet>/ledger`` queryable, in pages (``?offset=<n>;limit=<m>``);
* keeps the truck plan's revisions in the ledger (meta ``truck_plan:<mission_id>``): a restarted
  coordinator publishes the revised plan, not the mission's.

Only the fleet writes the ledger. A delivery event is accepted only from the UAV the mission assigns
that delivery to (the key's ``<id>`` is the payload's ``uav_id``; with ``[security] acl`` the transport
binds the key to the UAV's certificate or user), for a delivery of the current mission, with an
``event_seq`` at most ``last_event_seq + [ledger] max_seq_step``. Anything else is refused, counted in
``rejected_events`` per reason (``unknown_uav``, ``not_in_mission``, ``not_assigned_uav``,
``seq_out_of_range``; ``rate_limited`` and ``inbox_full`` in the link's ``rejected``/``dropped``),
logged (rate-limited) and never stored. A liveliness token of a UAV outside the fleet is ignored.
Limits per sender identity (``uav-<k>``, the certificate common name and user name the ACL binds to
``uav/<k>/**``): on Zenoh's thread, before a payload is copied, each UAV message passes its identity's size
cap and token buckets (telemetry and delivery events each their own rate, bytes shared; ``[queues]``), and
each identity has its own queue slots served round-robin, so one UAV's flood is refused and counted against
it alone and never delays another UAV's messages (``summary()["limits"]``, the table's ``refused``). Delivery
events queue at most ``[queues] delivery_size`` per identity, so a flood neither grows memory nor starves
the ledger queryable.

A malformed, wrong-version or mismatched message is rejected and counted by the link and never
stops the coordinator; a failure inside one handler is counted (``handler_errors``) and logged.
Restart: the ledger file restores every delivery; the epoch increments -- only once the session is
open, so a start that fails (a busy port) uses none up; the mission clock continues from the persisted
mission start. One coordinator per ledger file: a second one refuses to start (:class:`LedgerBusy`).
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import json
import logging
import math
import time
from pathlib import Path
from typing import Callable

from agent.adapters.zenoh_link import (IdentityLimits, Policy, Presence, SessionSpec, ZenohLink, cancel_and_wait,
                                      consume)
from agent.adapters.toml_config import load_fleet_wind_params
from agent.core.estimation.params import FleetWindParams
from agent.core.estimation.fleet_wind import FleetWindMap
from agent.core.estimation.fleet_wind import WindObservation as MapObservation
from agent.core.errors import ConfigError, ScenarioError
from agent.fleet.config import FleetConfig
from agent.fleet.messages import (AssignedDelivery, Assignments, DeliveryAck, DeliveryEvent, FleetKeys, FleetWind,
                              LedgerPage, MessageError, RejectReason, ScenarioRef, TruckPlan, TruckState,
                              TruckStop, UavPlan, UavStatus, WindEstimateMsg, WindObservationMsg, decode, encode,
                              truck_state_at)
from agent.adapters.ledger import Ledger
from agent.fleet.security import fleet_acl, uav_common_name

log = logging.getLogger(__name__)

HAND_BACK_PREFIXES = ("not certifiable at launch", "refused", "handed back")   # the agent: agent/runtime/sortie_host.py
"""An ``aborted`` event whose reason begins with one of these is a refusal the coordinator hands on."""

__all__ = ["HAND_BACK_PREFIXES", "Mission", "Coordinator", "load_mission", "mission_from_scenario", "delivery_id_for", "decode_uav"]


# --------------------------------------------------------------------------------------------
# Mission
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Mission:
    """Everything the coordinator publishes about one mission (plain data)."""

    mission_id: str
    scenario: ScenarioRef | None
    n_uavs: int
    depot_node: int
    depot_ne_m: tuple[float, float]
    stops: tuple[TruckStop, ...]
    return_s: float
    deliveries: tuple[tuple[str, int, int, int], ...]   # (delivery_id, uav_id, customer_node, order)

    def for_uav(self, uav_id: int) -> list[tuple[str, int, int, int]]:
        return [d for d in self.deliveries if d[1] == uav_id]


def delivery_id_for(mission_id: str, customer_node: int) -> str:
    """The delivery id of a customer in a mission: ``<mission_id>:c<node>`` (stable across restarts)."""
    return f"{mission_id}:c{int(customer_node)}"


def mission_from_scenario(sc, mission_id: str, *, scenario_ref: ScenarioRef | None = None,
                          assignment: tuple[tuple[int, ...], ...] | None = None) -> Mission:
    """A :class:`Mission` from a :class:`~agent.core.scenario.Scenario` (its assignment unless overridden)."""
    assignment = sc.assignment if assignment is None else assignment
    if len(assignment) != sc.n_uavs:
        raise ScenarioError(f"assignment: {len(assignment)} lists for {sc.n_uavs} UAVs")
    uav_c = set(int(c) for c in sc.uav_customers.tolist())
    seen: set[int] = set()
    deliveries = []
    for uav, custs in enumerate(assignment):
        for order, c in enumerate(custs):
            c = int(c)
            if c not in uav_c:
                raise ScenarioError(f"assignment: node {c} (UAV {uav}) is not a UAV-served customer of the scenario")
            if c in seen:
                raise ScenarioError(f"assignment: customer {c} is assigned twice")
            seen.add(c)
            deliveries.append((delivery_id_for(mission_id, c), uav, c, order))
    ne = sc.ne_m
    stops = tuple(TruckStop(node=int(n), ne_m=(float(ne[n][0]), float(ne[n][1])), arrive_s=float(a),
                            depart_s=float(d))
                  for n, a, d in zip(sc.truck_stops.tolist(), sc.truck_arrive_s.tolist(), sc.truck_depart_s.tolist()))
    return Mission(mission_id=mission_id, scenario=scenario_ref, n_uavs=int(sc.n_uavs), depot_node=int(sc.depot),
                   depot_ne_m=(float(ne[sc.depot][0]), float(ne[sc.depot][1])), stops=stops,
                   return_s=float(sc.truck_return_s), deliveries=tuple(deliveries))


def load_mission(cfg: FleetConfig, scenario_path: str | Path | None = None) -> Mission:
    """The mission of ``cfg.mission`` or of a JSON scenario file.

    The file: ``{"customers": 10, "uavs": 3, "seed": 0, "mission_id": "demo-1",
    "assignment": [[12, 4], [7], [3, 9]]}`` -- ``mission_id`` and ``assignment`` optional. Agents
    regenerate the same graph from (customers, uavs, seed), which the truck plan carries.
    """
    from agent.core.scenario import generate_scenario

    m = cfg.mission
    customers, uavs, seed, mission_id, assignment = m.customers, m.uavs, m.seed, m.mission_id, None
    if scenario_path is not None:
        path = Path(scenario_path)
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise ConfigError(f"{path}: scenario file not found") from None
        except (ValueError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{path}: not valid JSON ({exc})") from None
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: expected a JSON object with customers, uavs, seed")
        allowed = {"customers", "uavs", "seed", "mission_id", "assignment"}
        extra = sorted(set(data) - allowed)
        if extra:
            raise ConfigError(f"{path}: unknown key '{extra[0]}' (allowed: {sorted(allowed)})")
        for key in ("customers", "uavs", "seed"):
            v = data.get(key, getattr(m, key))
            if isinstance(v, bool) or not isinstance(v, int) or v < (0 if key == "seed" else 1):
                raise ConfigError(f"{path}: '{key}' must be an integer >= {0 if key == 'seed' else 1}, got {v!r}")
        customers, uavs, seed = data.get("customers", customers), data.get("uavs", uavs), data.get("seed", seed)
        mission_id = data.get("mission_id", mission_id)
        if not isinstance(mission_id, str):
            raise ConfigError(f"{path}: 'mission_id' must be a string")
        if "assignment" in data:
            a = data["assignment"]
            if not (isinstance(a, list) and all(isinstance(x, list) and all(isinstance(c, int) and not isinstance(
                    c, bool) for c in x) for x in a)):
                raise ConfigError(f"{path}: 'assignment' must be a list (one per UAV) of lists of customer node ids")
            assignment = tuple(tuple(x) for x in a)
    mission_id = mission_id or f"s{seed}-c{customers}-u{uavs}"
    sc = generate_scenario(customers, uavs, seed=seed)
    try:
        return mission_from_scenario(sc, mission_id, scenario_ref=ScenarioRef(customers, uavs, seed),
                                     assignment=assignment)
    except MessageError as exc:
        raise ConfigError(f"mission: {exc}") from None


def decode_uav(keys: FleetKeys, key: str, payload: bytes, cls):
    """Decode a per-UAV message and check the key's ``<id>`` is the payload's ``uav_id``."""
    uid = keys.uav_id_of(key)
    msg = decode(payload, cls)
    if msg.uav_id != uid:
        raise MessageError(f"{key}: payload uav_id {msg.uav_id} is not the key's {uid}", RejectReason.KEY_MISMATCH)
    return msg


# --------------------------------------------------------------------------------------------
# The coordinator
# --------------------------------------------------------------------------------------------


class Coordinator:
    """Use as ``async with Coordinator(cfg, mission) as co: ...``; ``await co.run(stop)`` for a CLI."""

    def __init__(self, cfg: FleetConfig, mission: Mission, *, ledger: Ledger | None = None,
                 link: ZenohLink | None = None, wind_params: FleetWindParams | None = None,
                 wall_clock: Callable[[], float] = time.time, mission_clock: Callable[[], float] | None = None):
        self.cfg, self.mission = cfg, mission
        self.keys = FleetKeys(cfg.fleet.name)
        self._own_ledger = ledger is None
        self.ledger = ledger
        if link is None:
            acl = fleet_acl(cfg.fleet.name, mission.n_uavs, by=cfg.security.acl_by) if cfg.security.acl else None
            link = ZenohLink(SessionSpec.for_role(cfg.network, "coordinator", cfg.security, acl=acl),
                             name="coordinator", lossless_warn=cfg.queues.lossless_warn)
        self.link = link
        self._wall = wall_clock
        self._mission_clock = mission_clock
        self.epoch = 0
        self.start_wall_s = 0.0
        self.status: dict[int, UavStatus] = {}
        self.status_rx_wall: dict[int, float] = {}
        self.plans: dict[int, UavPlan] = {}
        self.plan_listeners: list[Callable[[UavPlan], None]] = []   # e.g. the web view (agent/fleet/webview.py)
        self.wind: dict[int, tuple[WindEstimateMsg, float]] = {}   # latest estimate, rx wall time
        self.wind_map = FleetWindMap(wind_params if wind_params is not None
                                     else load_fleet_wind_params())     # configs/estimator.toml [fleet_wind]
        self.alive: set[int] = set()
        self.seen: set[int] = set()
        self.status_latency_s: collections.deque = collections.deque(maxlen=500_000)
        self.counters: collections.Counter = collections.Counter()
        self.rejected_events: collections.Counter = collections.Counter()   # per reason
        self._mission_deliveries = {d[0]: (d[1], d[2]) for d in mission.deliveries}  # id -> (uav, customer)
        self._holders: dict[str, set[int]] = {}   # id -> every UAV it was handed to (recourse), from the ledger
        self.handed_back: list[tuple[str, int, int | None, str]] = []   # (id, from uav, to uav / None: truck, why)
        qp = cfg.queues   # limits per sender identity (uav-<k>; see _identity)
        self.limits = IdentityLimits({"telemetry": (qp.telemetry_rate_per_s, qp.telemetry_burst),
                                      "delivery": (qp.event_rate_per_s, qp.event_burst)},
                                     max_bytes=qp.uav_max_message_bytes, bytes_per_s=qp.uav_bytes_per_s,
                                     max_identities=mission.n_uavs + 1)
        self._fair: dict[str, object] = {}   # topic -> its per-identity inbox
        self.lost_log: list[tuple[int, list[str]]] = []
        self._tasks: list[asyncio.Task] = []
        self._resync_now = asyncio.Event()
        self._assign_dirty = False
        self._seq = collections.Counter()
        self._revision = 0
        self.last_fleet_wind: FleetWind | None = None
        # the truck's live schedule: the mission's, revised by delay_truck / skip_stop (TruckPlan.revision)
        self.plan_revision = 0
        self.stops: tuple[TruckStop, ...] = tuple(mission.stops)
        self.return_s = float(mission.return_s)
        self.revisions: list[dict] = []           # what was revised, when (mission time): the drill's record

    # ------------------------------------------------------------------ lifecycle
    async def start(self) -> "Coordinator":
        """Take the ledger (its writer lock), open the session, then take an epoch and serve; a start
        that fails releases everything again and uses no epoch."""
        try:
            return await self._start()
        except BaseException:
            await self.stop()
            raise

    async def _start(self) -> "Coordinator":
        if self.ledger is None:
            self.ledger = Ledger(self.cfg.ledger.path, wall_clock=self._wall, max_seq_step=self.cfg.ledger.max_seq_step)
        led = self.ledger
        await self.link.open()   # a busy port fails here: before any epoch is taken
        self.epoch = led.bump_epoch()
        led.assign(self.mission.mission_id, self.mission.deliveries)
        for r in led.rows(self.mission.mission_id):   # deliveries handed on before a restart keep their holders
            if r.delivery_id in self._mission_deliveries and r.uav_id != self._mission_deliveries[r.delivery_id][0]:
                self._holders.setdefault(r.delivery_id, set()).add(r.uav_id)
        self.start_wall_s = led.mission_start_wall(self.mission.mission_id, self._wall())
        self._restore_truck_plan()
        k, q, ln, qp = self.keys, self.cfg.queues.telemetry_size, self.link, self.cfg.queues
        fair = dict(sender=self._identity, max_senders=self.mission.n_uavs + 1)
        tel = self._admitter("telemetry")
        inbox_status = ln.subscribe(k.uav_any("status"), lambda key, p: decode_uav(k, key, p, UavStatus),
                                    topic="status", policy=Policy.LATEST, maxsize=q, admit=tel, **fair)
        inbox_wind = ln.subscribe(k.uav_any("wind"), lambda key, p: decode_uav(k, key, p, WindEstimateMsg),
                                  topic="wind", policy=Policy.LATEST, maxsize=q, admit=tel, **fair)
        inbox_plan = ln.subscribe(k.uav_any("plan"), lambda key, p: decode_uav(k, key, p, UavPlan),
                                  topic="plan", policy=Policy.LATEST, maxsize=q, admit=tel, **fair)
        inbox_events = ln.subscribe(k.uav_any("delivery"), lambda key, p: decode_uav(k, key, p, DeliveryEvent),
                                    topic="delivery", policy=Policy.BOUNDED, maxsize=qp.delivery_size,
                                    admit=self._admitter("delivery"), **fair)
        self._fair = {"status": inbox_status, "wind": inbox_wind, "plan": inbox_plan, "delivery": inbox_events}
        inbox_alive = ln.subscribe_liveliness(k.alive_uav_any, topic="alive_uav", history=True,
                                              maxsize=qp.liveliness_size)
        inbox_ledger = ln.declare_queryable(k.ledger, topic="ledger_query", maxsize=qp.query_size)
        ln.declare_token(k.alive_coordinator)  # after the subscriptions: a resyncing agent finds us listening
        for name, coro in (("status", self._consume(inbox_status, self._on_status)),
                           ("wind", self._consume(inbox_wind, self._on_wind)),
                           ("plan", self._consume(inbox_plan, self._on_plan)),
                           ("delivery", self._consume(inbox_events, self._on_event)),
                           ("alive", self._consume(inbox_alive, self._on_presence)),
                           ("ledger", self._consume(inbox_ledger, self._on_ledger_query)),
                           ("publish", self._publish_loop()),
                           ("grace", self._grace_check())):
            self._tasks.append(asyncio.create_task(coro, name=f"coordinator-{name}"))
        log.info("coordinator up: fleet %s, mission %s, epoch %d, %d deliveries", self.keys.fleet,
                 self.mission.mission_id, self.epoch, len(self.mission.deliveries))
        return self

    async def stop(self) -> None:
        """Stop serving, close the session, and (if it opened it) close the ledger: every applied event
        is already committed; closing releases the writer lock."""
        await cancel_and_wait(self._tasks)
        await self.link.close()
        if self._own_ledger and self.ledger is not None:
            self.ledger.close()
            self.ledger = None

    async def __aenter__(self) -> "Coordinator":
        return await self.start()

    async def __aexit__(self, *exc) -> None:
        await self.stop()

    async def run(self, stop: asyncio.Event, duration_s: float | None = None) -> None:
        """Serve until ``stop`` is set (or ``duration_s`` wall seconds passed)."""
        async with self:
            try:
                await asyncio.wait_for(stop.wait(), duration_s)
            except asyncio.TimeoutError:
                pass

    # ------------------------------------------------------------------ clocks and messages
    def mission_time_s(self) -> float:
        if self._mission_clock is not None:
            return float(self._mission_clock())
        return (self._wall() - self.start_wall_s) * self.cfg.mission.time_scale

    def _next(self, what: str) -> int:
        self._seq[what] += 1
        return self._seq[what]

    def truck_plan_msg(self) -> TruckPlan:
        """The truck's live schedule (the mission's as revised by :meth:`delay_truck` / :meth:`skip_stop`)."""
        m = self.mission
        return TruckPlan(mission_id=m.mission_id, epoch=self.epoch, revision=self.plan_revision,
                         depot_node=m.depot_node, depot_ne_m=m.depot_ne_m, stops=self.stops, return_s=self.return_s,
                         scenario=m.scenario, sent_wall_s=self._wall())

    def truck_state_msg(self) -> TruckState:
        """Where the truck is now on its live schedule (its position moves with a delay)."""
        t = self.mission_time_s()
        ne, status, nxt = truck_state_at(self.truck_plan_msg(), t)
        return TruckState(mission_id=self.mission.mission_id, epoch=self.epoch, seq=self._next("truck_state"),
                          t_s=t, ne_m=ne, status=status, next_stop=nxt, plan_revision=self.plan_revision,
                          sent_wall_s=self._wall())

    # ------------------------------------------------------------------ the late truck
    def next_stop_index(self, t_s: float | None = None) -> int:
        """Index (into the live ``stops``) of the stop the truck drives to or dwells at; -1 heading home."""
        return truck_state_at(self.truck_plan_msg(), self.mission_time_s() if t_s is None else t_s)[2]

    def delay_truck(self, delay_s: float, from_stop: int | None = None) -> TruckPlan:
        """The truck is ``delay_s`` late from stop ``from_stop`` on (an index into the live ``stops``; None:
        the stop it is driving to now): that stop's and every later stop's window and the return time
        shift by ``delay_s``. Bumps ``revision`` and publishes the plan and the truck state at once (and in
        every resync). A stop the truck is dwelling at keeps its arrival and departs later."""
        d = float(delay_s)
        if not (math.isfinite(d) and 0.0 < d <= 86_400.0):
            raise ScenarioError(f"delay_truck: delay_s {delay_s!r} must be in (0, 86400] s")
        t = self.mission_time_s()
        k = self._stop_index("delay_truck", self.next_stop_index(t) if from_stop is None else from_stop)
        new = list(self.stops)
        for j in range(k, len(new)) if k >= 0 else ():
            s = new[j]
            if s.depart_s < t:          # already left: the past is not revised
                continue
            arrive = s.arrive_s if s.arrive_s <= t else s.arrive_s + d
            new[j] = TruckStop(node=s.node, ne_m=s.ne_m, arrive_s=arrive, depart_s=s.depart_s + d)
        return self._revise(tuple(new), self.return_s + d, {"kind": "delay", "delay_s": d, "from_stop": k})

    def skip_stop(self, k: int) -> TruckPlan:
        """The truck will not stop at stop ``k`` (an index into the live ``stops``): it is removed from the
        plan; the other windows are kept (the truck still meets them). Bumps ``revision``, publishes at once."""
        k = self._stop_index("skip_stop", k)
        if k < 0:
            raise ScenarioError("skip_stop: the truck is heading home; there is no stop to skip")
        node = self.stops[k].node
        new = self.stops[:k] + self.stops[k + 1:]
        return self._revise(new, self.return_s, {"kind": "skip", "stop": k, "node": node})

    def _plan_key(self) -> str:
        return f"truck_plan:{self.mission.mission_id}"

    def _restore_truck_plan(self) -> None:
        """After a restart: the truck's revised schedule from the ledger (a reboot of the truck computer
        does not make the truck punctual again); a newer revision already set here wins."""
        raw = self.ledger.get_meta(self._plan_key())
        if raw is None:
            return
        try:
            d = json.loads(raw)
            stops = tuple(TruckStop(node=int(n), ne_m=(float(a), float(b)), arrive_s=float(t0), depart_s=float(t1))
                          for n, a, b, t0, t1 in d["stops"])
            if int(d["revision"]) > self.plan_revision:
                self.stops, self.return_s, self.plan_revision = stops, float(d["return_s"]), int(d["revision"])
                self.revisions = list(d.get("revisions", []))
        except (ValueError, KeyError, TypeError, MessageError) as exc:
            log.error("coordinator: ledger %s: unreadable truck plan revision (%s); using the mission's",
                      self._plan_key(), exc)

    def _stop_index(self, what: str, k) -> int:
        if k == -1:
            return -1
        if isinstance(k, bool) or not isinstance(k, int) or not 0 <= k < len(self.stops):
            raise ScenarioError(f"{what}: stop {k!r} is not an index of the live plan's {len(self.stops)} stops")
        return k

    def _revise(self, stops: tuple[TruckStop, ...], return_s: float, what: dict) -> TruckPlan:
        prev = (self.stops, self.return_s)
        self.stops, self.return_s = stops, float(return_s)
        try:
            plan = self.truck_plan_msg()      # validates the revised schedule (order, return after the last stop)
        except MessageError:
            self.stops, self.return_s = prev
            raise
        self.plan_revision += 1
        plan = dataclasses.replace(plan, revision=self.plan_revision)
        self.revisions.append(dict(what, revision=self.plan_revision, t_s=self.mission_time_s()))
        if self.ledger is not None:     # durable: a restarted coordinator republishes the revised plan
            self.ledger.set_meta(self._plan_key(), json.dumps({
                "revision": self.plan_revision, "return_s": self.return_s, "revisions": self.revisions,
                "stops": [[s.node, s.ne_m[0], s.ne_m[1], s.arrive_s, s.depart_s] for s in self.stops]}))
        log.info("truck plan revision %d: %s", self.plan_revision, what)
        if getattr(self.link, "session", None) is not None and not self.link.closed:   # at once (else: at start)
            self._publish(self.keys.truck_plan, self.truck_plan_msg, "truck_plan", True)
            self._publish(self.keys.truck_state, self.truck_state_msg, "truck_state", False)
        return plan

    def _deliveries(self, *, assigned_only: bool = True) -> tuple[AssignedDelivery, ...]:
        """Ledger rows of the mission (with ``assigned_only`` False, also events for unassigned deliveries)."""
        out = []
        for r in self.ledger.rows(self.mission.mission_id):
            if r.uav_id >= self.mission.n_uavs or (assigned_only and not r.assigned):
                continue
            out.append(AssignedDelivery(delivery_id=r.delivery_id, uav_id=r.uav_id, customer_node=r.customer_node,
                                        order=r.order, state=r.state, last_event_seq=r.last_event_seq,
                                        reason=r.reason[:200]))
        return tuple(out)

    def publish_assignments(self) -> None:
        """Each UAV its own deliveries on ``uav/<id>/assignments`` (one ledger read for all)."""
        self._revision += 1
        self._assign_dirty = False
        rows = self._deliveries()
        by_uav: dict[int, list] = {u: [] for u in range(self.mission.n_uavs)}
        for d in rows:
            by_uav[d.uav_id].append(d)
        for uav, ds in by_uav.items():
            self._publish(self.keys.uav(uav, "assignments"),
                          lambda ds=ds: Assignments(mission_id=self.mission.mission_id, epoch=self.epoch,
                                                    revision=self._revision, n_uavs=self.mission.n_uavs,
                                                    deliveries=tuple(ds), sent_wall_s=self._wall()),
                          "assignments", True)

    def fleet_wind_msg(self) -> FleetWind | None:
        """The map's fresh observations and its fused wind at the truck (None before any estimate)."""
        t = self.mission_time_s()
        max_age = self.wind_map.params.max_age_s
        obs = []
        for o in self.wind_map.observations():
            age = max(0.0, t - o.t_s)
            if age <= max_age and o.source.startswith("uav"):
                obs.append(WindObservationMsg(uav_id=int(o.source[3:]), ne_m=(o.north_m, o.east_m),
                                           wind_ne_m_s=(o.wind_n_m_s, o.wind_e_m_s),
                                           sigma_m_s=min(math.sqrt(o.var_m2_s2), 100.0), tau_s=o.tau_s,
                                           age_s=age, t_s=o.t_s))
        if not obs:
            return None
        ne, _, _ = truck_state_at(self.truck_plan_msg(), t)
        mean, var, _ = self.wind_map.at_points([ne], t)
        return FleetWind(mission_id=self.mission.mission_id, epoch=self.epoch, seq=self._next("fleet_wind"),
                         fused_wind_ne_m_s=(float(mean[0, 0]), float(mean[0, 1])),
                         fused_sigma_m_s=min(math.sqrt(float(var[0])), 100.0), observations=tuple(obs),
                         sent_wall_s=self._wall())

    def _put(self, key: str, msg, topic: str, lossless: bool) -> bool:
        return self.link.put(key, encode(msg), topic=topic, lossless=lossless)

    def _publish(self, key: str, build, topic: str, lossless: bool) -> bool:
        """Build and publish one message; one that cannot be built or encoded (e.g. a mission too large for
        one Assignments message) is counted (``publish_invalid``) and logged once, and never stops the loop."""
        try:
            msg = build()
            return msg is not None and self._put(key, msg, topic, lossless)
        except MessageError as exc:
            self.counters["publish_invalid"] += 1
            if self.counters[f"publish_invalid_{topic}"] == 0:
                log.error("coordinator: cannot publish %s: %s", topic, exc)
            self.counters[f"publish_invalid_{topic}"] += 1
            return False

    def publish_plan_and_assignments(self) -> None:
        self._publish(self.keys.truck_plan, self.truck_plan_msg, "truck_plan", True)
        self.publish_assignments()

    # ------------------------------------------------------------------ tasks
    async def _consume(self, inbox, handler) -> None:
        await consume(inbox, handler, self.counters, "coordinator")

    async def _publish_loop(self) -> None:
        r = self.cfg.rates
        loop = asyncio.get_running_loop()
        now = loop.time()
        due = {"state": now, "resync": now, "wind": now + r.fleet_wind_period_s}
        tick = min(0.05, r.truck_state_period_s)
        while True:
            now = loop.time()
            if self._resync_now.is_set() or now >= due["resync"]:
                self._resync_now.clear()
                self.publish_plan_and_assignments()
                due["resync"] = now + r.resync_period_s
            elif self._assign_dirty:
                self.publish_assignments()
            if now >= due["state"]:
                self._publish(self.keys.truck_state, self.truck_state_msg, "truck_state", False)
                due["state"] = now + r.truck_state_period_s
            if now >= due["wind"]:
                fw = self.fleet_wind_msg()
                if fw is not None:
                    self.last_fleet_wind = fw
                    self._put(self.keys.fleet_wind, fw, "fleet_wind", False)
                due["wind"] = now + r.fleet_wind_period_s
            try:
                await asyncio.wait_for(self._resync_now.wait(), tick)
            except asyncio.TimeoutError:
                pass

    async def _grace_check(self) -> None:
        """After a (re)start: UAVs with in-flight rows, or handed rows still ``assigned``, whose token did not come
        back are lost."""
        await asyncio.sleep(self.cfg.rates.lost_grace_s)
        for uav in sorted((self.ledger.in_flight_uavs() | self._handed_uavs()) - self.alive):
            self._mark_lost(uav, "uav_lost")

    # ------------------------------------------------------------------ handlers (loop thread)
    def _known(self, uav_id: int) -> bool:
        if uav_id >= self.mission.n_uavs:
            self.counters["unknown_uav"] += 1
            return False
        return True

    def _on_status(self, m: UavStatus) -> None:
        now = self._wall()
        self.status_latency_s.append(now - m.sent_wall_s)
        if not self._known(m.uav_id):
            return
        prev = self.status.get(m.uav_id)
        if prev is not None and m.seq <= prev.seq and m.sent_wall_s <= prev.sent_wall_s:
            self.counters["status_out_of_order"] += 1
            return
        self.status[m.uav_id] = m
        self.status_rx_wall[m.uav_id] = now
        self.seen.add(m.uav_id)

    def _on_wind(self, m: WindEstimateMsg) -> None:
        if not self._known(m.uav_id):
            return
        self.wind[m.uav_id] = (m, self._wall())
        if not m.converged and not self.wind_map.params.use_unconverged:
            self.counters["wind_unconverged"] += 1
            return
        sigma = max(m.sigma_m_s, self.cfg.wind.min_sigma_m_s)
        ok = self.wind_map.add(MapObservation(f"uav{m.uav_id}", self.mission_time_s(), m.ne_m[0], m.ne_m[1],
                                              m.wind_ne_m_s[0], m.wind_ne_m_s[1], sigma * sigma, m.tau_s))
        if not ok:
            self.counters["wind_rejected_by_map"] += 1

    def _on_plan(self, m: UavPlan) -> None:
        if self._known(m.uav_id):
            self.plans[m.uav_id] = m
            for fn in self.plan_listeners:
                fn(m)

    def _identity(self, key: str) -> str:
        """The sender identity of a UAV key: ``uav-<k>``, the common name and user name that the fleet ACL
        admits (alone) to ``uav/<k>/**`` -- with ``[security] acl`` the transport has authenticated it; without,
        it is only what the key says. A key outside the fleet is ``unknown`` (one shared identity)."""
        try:
            uid = self.keys.uav_id_of(key)
        except MessageError:
            return "unknown"
        return uav_common_name(uid) if 0 <= uid < self.mission.n_uavs else "unknown"

    def _admitter(self, cls: str):
        """Zenoh thread, before the payload is copied: the sender identity's size cap and token buckets."""
        limits, identity = self.limits, self._identity
        return lambda key, size: limits.admit(identity(key), cls, size)

    def limits_status(self) -> dict:
        """Per sender identity: messages admitted and refused (per class and reason), bytes, queue drops."""
        per = self.limits.as_dict()
        for topic, inbox in self._fair.items():
            for who, n in getattr(inbox, "dropped_by_sender", {}).items():
                per.setdefault(str(who), {})[f"{topic}_queue_dropped"] = n
        sec = self.cfg.security
        bound = ("acl: certificate common name + user name" if sec.acl and sec.tls and sec.usrpwd else
                 "acl: certificate common name" if sec.acl and sec.tls else "acl: user name" if sec.acl else
                 "key only (no ACL: unauthenticated)")
        return {"identity": bound, "per_identity": dict(sorted(per.items()))}

    def refused_by(self, identity: str) -> int:
        """Messages of ``identity`` refused by its limits or dropped from its queues."""
        st = self.limits_status()["per_identity"].get(identity, {})
        return sum(n for k, n in st.items() if not k.endswith("_admitted") and k != "bytes")

    def _refuse_event(self, ev: DeliveryEvent, reason: str) -> None:
        self.rejected_events[reason] += 1
        self.counters["events_rejected"] += 1
        n = self.rejected_events[reason]
        if n <= 5 or n % 1000 == 0:
            log.warning("ledger: refused event %s uav %d seq %d (%s; %d refused for this reason)",
                        ev.delivery_id, ev.uav_id, ev.event_seq, reason, n)

    def event_check(self, ev: DeliveryEvent) -> str | None:
        """Why ``ev`` is refused before it reaches the ledger (None: it may be applied)."""
        if ev.uav_id >= self.mission.n_uavs:
            return "unknown_uav"
        owner = self._mission_deliveries.get(ev.delivery_id)
        if owner is None:
            return "not_in_mission"
        if owner[0] != ev.uav_id and ev.uav_id not in self._holders.get(ev.delivery_id, ()):
            return "not_assigned_uav"
        return None

    def hand_back(self, delivery_id: str, uav_id: int, reason: str) -> int | None:
        """Recourse: the ``aborted`` delivery of ``uav_id`` goes to the next live UAV that never had it and still
        flies its queue (holds an ``assigned`` or ``in_flight`` row: a UAV whose rows are all closed may have ended
        its run, and a delivery handed to it would stay ``assigned``) (:func:`agent.core.sortie.hand_back_to`),
        else to the truck (None); recorded in the ledger with ``reason`` and published at once. Raises
        ``ValueError`` for a delivery that is not ``aborted`` there."""
        to = self._next_holder(delivery_id, uav_id)
        if not self.ledger.hand_back(delivery_id, uav_id, to, reason=reason, t_s=self.mission_time_s()):
            raise ValueError(f"hand back {delivery_id!r} of uav {uav_id}: no aborted row of that UAV in the ledger")
        if to is not None:
            self._holders.setdefault(delivery_id, set()).add(to)
        self.handed_back.append((delivery_id, uav_id, to, reason))
        self.counters["handed_back" if to is not None else "handed_to_truck"] += 1
        self._assign_dirty = True       # the new holder hears of it at the publish loop's next tick
        log.info("recourse: %s of uav %d handed back to %s (%s)", delivery_id, uav_id,
                 "the truck" if to is None else f"uav {to}", reason)
        return to

    def _next_holder(self, delivery_id: str, from_uav: int) -> int | None:
        """:func:`agent.core.sortie.hand_back_to` over the live UAVs that never had ``delivery_id`` and still hold
        an open (``assigned`` or ``in_flight``) row; None: the truck."""
        from agent.core.sortie import hand_back_to

        had = {self._mission_deliveries[delivery_id][0], *self._holders.get(delivery_id, ())} \
            if delivery_id in self._mission_deliveries else set()
        busy = {r.uav_id for r in self.ledger.rows(self.mission.mission_id) if r.state in ("assigned", "in_flight")}
        return hand_back_to(from_uav, [u for u in sorted(self.alive) if u not in had and u in busy and u != from_uav])

    def hand_on_lost(self, uav_id: int) -> list[tuple[str, int | None]]:
        """Recourse for a UAV declared lost (its liveliness token gone, or not back ``lost_grace_s`` after a
        restart): each delivery *handed to it* (not its own tour's) that it still holds ``assigned`` goes on by the
        hand-back rule (:meth:`_next_holder`: another live UAV still flying its queue, else the truck), its row
        closed ``aborted`` with the reason ``handed on: uav <k> lost; handed back to ...`` (:meth:`Ledger.hand_on`).
        The ledger decides: a row already handed on is no longer ``assigned``, so a restarted coordinator never
        hands it twice. Never an ``in_flight`` row: a UAV whose link dropped in flight may still be flying it, so it
        stays with it (``aborted`` / ``uav_lost`` until its own later event says otherwise). Its own tour's rows stay
        its own too: the agent knows its tour from the mission and flies it through a partition (and a later run
        flies what is left), so handing those on would fly them twice. A UAV that comes back is not given back what
        was handed on: its row stays closed and it flies what it still holds. Returns ``(delivery_id, to)``."""
        out: list[tuple[str, int | None]] = []
        why = f"handed on: uav {int(uav_id)} lost"
        for r in self.ledger.rows(self.mission.mission_id):
            owner = self._mission_deliveries.get(r.delivery_id)
            if r.uav_id != uav_id or r.state != "assigned" or owner is None or owner[0] == uav_id:
                continue
            to = self._next_holder(r.delivery_id, uav_id)
            if not self.ledger.hand_on(r.delivery_id, uav_id, to, reason=why, t_s=self.mission_time_s()):
                continue
            if to is not None:
                self._holders.setdefault(r.delivery_id, set()).add(to)
            self.handed_back.append((r.delivery_id, uav_id, to, why))
            self.counters["handed_on_lost" if to is not None else "handed_to_truck"] += 1
            self._assign_dirty = True
            out.append((r.delivery_id, to))
            log.info("recourse: %s held by lost uav %d handed on to %s", r.delivery_id, uav_id,
                     "the truck" if to is None else f"uav {to}")
        return out

    def _handed_uavs(self) -> set[int]:
        """UAVs holding an ``assigned`` row of a delivery handed to them (not their own tour's)."""
        return {r.uav_id for r in self.ledger.rows(self.mission.mission_id) if r.state == "assigned"
                and r.delivery_id in self._mission_deliveries and self._mission_deliveries[r.delivery_id][0] != r.uav_id}

    def _on_event(self, ev: DeliveryEvent) -> None:
        why = self.event_check(ev)
        if why is not None:
            self._refuse_event(ev, why)
            return
        res = self.ledger.apply_event(ev)
        if res.note in ("unassigned", "seq_out_of_range"):
            self._refuse_event(ev, res.note)
            if res.note == "unassigned":
                return
            # out of range from the assigned UAV: the ack (applied False) tells it the ledger's last_event_seq
        else:
            self.counters["events"] += 1
            self.counters["events_duplicate" if res.duplicate else ("events_applied" if res.applied else
                                                                    "events_noop")] += 1
        ack = DeliveryAck(delivery_id=ev.delivery_id, uav_id=ev.uav_id, event_seq=ev.event_seq, applied=res.applied,
                          state=res.state, last_event_seq=res.last_event_seq, epoch=self.epoch,
                          sent_wall_s=self._wall())
        self._put(self.keys.uav(ev.uav_id, "ack"), ack, "ack", True)
        if res.applied:
            self._assign_dirty = True
            log.info("ledger: %s uav %d -> %s (seq %d)", ev.delivery_id, ev.uav_id, res.state, ev.event_seq)
            if res.state == "aborted" and ev.reason.startswith(HAND_BACK_PREFIXES):
                if self.ledger.open_holders(ev.delivery_id) - {ev.uav_id}:
                    # another UAV has it already (handed on while this one was lost, and this one, back, hands
                    # back its stale copy): handing it again would give it to two
                    self.counters["hand_back_held_elsewhere"] += 1
                    log.info("recourse: %s of uav %d not handed back: another UAV holds it", ev.delivery_id,
                             ev.uav_id)
                else:
                    self.hand_back(ev.delivery_id, ev.uav_id, ev.reason)

    def _on_presence(self, p: Presence) -> None:
        try:
            uav = self.keys.uav_id_of(p.key)
        except MessageError:
            self.counters["bad_liveliness_key"] += 1
            return
        if uav >= self.mission.n_uavs:  # not a UAV of this fleet: neither alive nor lost
            self.counters["unknown_uav_liveliness"] += 1
            return
        if p.alive:
            self.alive.add(uav)
            self.seen.add(uav)
            self.counters["uav_appeared"] += 1
            self._resync_now.set()  # late joiner / restarted peer: plan + assignments at once
        else:
            self.alive.discard(uav)
            self.counters["uav_disappeared"] += 1
            self._mark_lost(uav, "uav_lost")

    def _mark_lost(self, uav: int, reason: str) -> None:
        marked = self.ledger.mark_uav_lost(uav, reason=reason, t_s=self.mission_time_s())
        if marked:
            self.lost_log.append((uav, marked))
            self._assign_dirty = True
            log.info("uav %d lost: %d in-flight deliveries marked aborted (%s)", uav, len(marked), reason)
        self.hand_on_lost(uav)

    def ledger_page(self, offset: int, limit: int) -> LedgerPage:
        """Mission rows ``offset ..`` (at most ``limit``, capped by ``[ledger] page_size``)."""
        limit = max(1, min(int(limit), self.cfg.ledger.page_size))
        offset = max(0, int(offset))
        mid = self.mission.mission_id
        rows = [AssignedDelivery(delivery_id=r.delivery_id, uav_id=r.uav_id, customer_node=r.customer_node,
                                 order=min(r.order, 10_000), state=r.state, last_event_seq=r.last_event_seq,
                                 reason=r.reason[:200])
                for r in self.ledger.page(mid, offset, limit)]
        return LedgerPage(mission_id=mid, epoch=self.epoch, offset=offset,
                          total=max(self.ledger.count_rows(mid), offset + len(rows)), deliveries=tuple(rows),
                          sent_wall_s=self._wall())

    def _on_ledger_query(self, query) -> None:
        offset, limit = _page_params(query, self.cfg.ledger.page_size)
        self.counters["ledger_queries"] += 1
        self.link.reply(query, self.keys.ledger, encode(self.ledger_page(offset, limit)))

    # ------------------------------------------------------------------ views
    def table(self) -> list[dict]:
        """One row per UAV for a live status table: phase, energy, margin, next node, delivery, alive."""
        now = self._wall()
        rows = []
        for uav in range(self.mission.n_uavs):
            s = self.status.get(uav)
            rows.append({"uav": uav, "alive": uav in self.alive, "phase": s.phase if s else "-",
                         "energy_wh": s.energy_rem_wh if s else math.nan, "margin_wh": s.margin_wh if s else math.nan,
                         "next_node": s.next_node if s else None, "delivery": s.delivery_id if s else None,
                         "refused": self.refused_by(uav_common_name(uav)),
                         "age_s": now - self.status_rx_wall[uav] if uav in self.status_rx_wall else math.nan})
        return rows

    def summary(self) -> dict:
        return {"mission_id": self.mission.mission_id, "epoch": self.epoch, "alive": sorted(self.alive),
                "ledger": self.ledger.counts(self.mission.mission_id) if self.ledger else {},
                "counters": dict(self.counters), "rejected_events": dict(self.rejected_events),
                "truck_plan": {"revision": self.plan_revision, "revisions": list(self.revisions)},
                "limits": self.limits_status(), "link": self.link.stats.as_dict()}


def _page_params(query, page_size: int) -> tuple[int, int]:
    """``offset`` and ``limit`` of a ledger query's selector parameters (bad or missing: 0 and page_size)."""
    out = {"offset": 0, "limit": page_size}
    try:
        text = str(query.parameters)
    except Exception:
        text = ""
    for part in text.replace("&", ";").split(";"):
        name, _, value = part.partition("=")
        if name in out and value.isdigit() and len(value) <= 12:
            out[name] = int(value)
    return out["offset"], out["limit"]
