"""Fleet messages over Zenoh: key expressions and versioned JSON schemas (schema_version 2).

Every message is a frozen dataclass; on the wire it is one UTF-8 JSON object (at most
:data:`MAX_PAYLOAD_BYTES`) carrying ``"schema_version": 2`` and ``"type": "<TYPE>"`` beside its
fields. Construction validates and normalizes every field (numpy scalars become Python numbers,
lists become tuples, floats must be finite, ranges are checked), so an invalid message cannot be
built, sent or received. :func:`decode` is strict: not JSON, not an object, another schema version,
another type, a missing or unknown field, a wrong type or an out-of-range value each raise
:class:`MessageError` whose ``reason`` (:class:`RejectReason`) is what the links count.

Key expressions (``<fleet>`` is ``[A-Za-z0-9_-]+``, ``<id>`` the UAV's index in the assignment):

==========================================  =================  =========================  ==========
key                                          message            publisher -> subscriber    class
==========================================  =================  =========================  ==========
``ewr/<fleet>/truck/state``                  TruckState         coordinator -> agents      telemetry
``ewr/<fleet>/truck/plan``                   TruckPlan          coordinator -> agents      state [1]
``ewr/<fleet>/uav/<id>/assignments``         Assignments        coordinator -> agent       lossless [1]
``ewr/<fleet>/fleet_wind``                   FleetWind          coordinator -> agents      telemetry
``ewr/<fleet>/uav/<id>/status``              UavStatus          agent -> coordinator       telemetry
``ewr/<fleet>/uav/<id>/wind``                WindEstimateMsg       agent -> coordinator       telemetry
``ewr/<fleet>/uav/<id>/plan``                UavPlan            agent -> coordinator       telemetry
``ewr/<fleet>/uav/<id>/delivery``            DeliveryEvent      agent -> coordinator       lossless [2]
``ewr/<fleet>/uav/<id>/ack``                 DeliveryAck        coordinator -> agent       lossless
``ewr/<fleet>/ledger`` (queryable)           LedgerPage         coordinator -> any getter  reply [3]
``ewr/<fleet>/alive/uav/<id>``               liveliness token   agent                      presence
``ewr/<fleet>/alive/coordinator``            liveliness token   coordinator                presence
==========================================  =================  =========================  ==========

[1] re-published every ``resync_period_s`` and at once when a UAV's liveliness token appears,
so late joiners and restarted peers resynchronize. ``Assignments`` doubles as the *ledger echo*:
each delivery carries its ledger ``state`` and ``last_event_seq``. Each UAV gets its own deliveries
only, on its own key (the fleet ACL lets it read no other UAV's).
[2] idempotency key ``(delivery_id, uav_id, event_seq)``; the agent re-sends an event until a
``DeliveryAck`` (or the ledger echo) covers its ``event_seq``. The coordinator accepts an event only
from the UAV the delivery is assigned to, for a customer of the current mission, with ``event_seq``
at most ``last_event_seq + [ledger] max_seq_step``; agents number a delivery's events 1, 2, 3, ...
(continuing from the ledger echo after a restart).
[3] selector parameters ``offset`` and ``limit`` (at most ``[ledger] page_size`` rows per reply).

Delivery states: ``assigned`` (ledger only), ``in_flight``, ``delivered``, ``aborted``,
``failed``. UAV phases (``UavStatus.phase``, free-form identifier, documented values):
``idle``, ``takeoff``, ``outbound_loaded``, ``delivery``, ``return_loaded``,
``return_unloaded``, ``final_approach``, ``landed``, ``holding``, ``rtl``, and (no new field, so
schema 2 still) ``refused`` (the launch decision found no admissible edge), ``diverting``,
``aborted``, ``return_failure``, ``failsafe``. ``UavStatus.margin_wh`` is the certified margin of
the current decision: forward the decision rule's slack, returning E_rem - E_res - dE_soc - E_ret.

Units are in the names: ``ne_m`` metres north/east of the depot, ``t_s`` mission (vehicle) time,
``sent_wall_s`` the sender's wall clock (``time.time()``; used for latency on one host).
Versioning: a change of a field's meaning or a removed/added required field bumps
:data:`SCHEMA_VERSION`; peers reject other versions and count them (``wrong_version``). Version 2:
``TruckState.plan_revision`` (the truck plan is revised when the truck is late or skips a stop).
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import numbers
import re
import threading
import types
import typing
from typing import Any, ClassVar, Literal, TypeVar

from agent.core.errors import EwrError, Reason

__all__ = [
    "SCHEMA_VERSION", "MAX_PAYLOAD_BYTES", "DELIVERY_STATES", "EVENT_STATES", "TERMINAL_STATES",
    "RejectReason", "MessageError", "FleetKeys",
    "TruckStop", "ScenarioRef", "TruckPlan", "TruckState", "AssignedDelivery", "Assignments",
    "UavStatus", "WindEstimateMsg", "UavPlan", "DeliveryEvent", "DeliveryAck", "WindObservationMsg",
    "FleetWind", "LedgerPage", "MESSAGE_TYPES", "encode", "decode", "decode_any",
    "truck_state_at",
]

SCHEMA_VERSION = 2
MAX_PAYLOAD_BYTES = 256 * 1024
_MAX_STR = 256
_MAX_SEQ = 1 << 62          # sequence numbers and ids stay exact in every JSON implementation we care for
_MAX_ITEMS = 10_000
_NAME_RE = re.compile(r"[A-Za-z0-9_-]{1,64}\Z")
_IDENT_RE = re.compile(r"[a-z][a-z0-9_]{0,31}\Z")

DeliveryState = Literal["assigned", "in_flight", "delivered", "aborted", "failed"]
EventState = Literal["in_flight", "delivered", "aborted", "failed"]
DELIVERY_STATES: tuple[str, ...] = typing.get_args(DeliveryState)
EVENT_STATES: tuple[str, ...] = typing.get_args(EventState)
TERMINAL_STATES: tuple[str, ...] = ("delivered", "failed")


class RejectReason(enum.Enum):
    """Why a received payload was rejected (the counter keys of every link)."""

    TOO_LARGE = "too_large"
    NOT_JSON = "not_json"
    NOT_OBJECT = "not_object"
    WRONG_VERSION = "wrong_version"
    WRONG_TYPE = "wrong_type"
    MISSING_FIELD = "missing_field"
    UNKNOWN_FIELD = "unknown_field"
    BAD_VALUE = "bad_value"
    KEY_MISMATCH = "key_mismatch"   # e.g. uav/3/status carrying uav_id 4, or an unparsable key
    STALE = "stale"                 # well-formed but from another mission (consumers decide)


class MessageError(EwrError, ValueError):
    """A payload that is not a valid message; ``reason`` says which rule it broke."""

    def __init__(self, message: str, reject: RejectReason = RejectReason.BAD_VALUE):
        super().__init__(message, Reason.PROTOCOL)
        self.reject = reject


# --------------------------------------------------------------------------------------------
# Key expressions
# --------------------------------------------------------------------------------------------


class FleetKeys:
    """The key expressions of one fleet (see the module docstring for the table)."""

    UAV_TOPICS = ("status", "wind", "plan", "delivery", "ack", "assignments")

    def __init__(self, fleet: str):
        if not isinstance(fleet, str) or not _NAME_RE.match(fleet):
            raise MessageError(f"fleet name {fleet!r}: use 1-64 characters of [A-Za-z0-9_-]")
        self.fleet = fleet
        self.root = f"ewr/{fleet}"
        self.truck_state = f"{self.root}/truck/state"
        self.truck_plan = f"{self.root}/truck/plan"
        self.fleet_wind = f"{self.root}/fleet_wind"
        self.ledger = f"{self.root}/ledger"
        self.alive_coordinator = f"{self.root}/alive/coordinator"
        self.alive_uav_any = f"{self.root}/alive/uav/*"

    def uav(self, uav_id: int, topic: str) -> str:
        if topic not in self.UAV_TOPICS:
            raise MessageError(f"uav topic {topic!r}: expected one of {self.UAV_TOPICS}")
        return f"{self.root}/uav/{int(uav_id)}/{topic}"

    def uav_any(self, topic: str) -> str:
        """``ewr/<fleet>/uav/*/<topic>``: every UAV's ``topic``."""
        if topic not in self.UAV_TOPICS:
            raise MessageError(f"uav topic {topic!r}: expected one of {self.UAV_TOPICS}")
        return f"{self.root}/uav/*/{topic}"

    def alive_uav(self, uav_id: int) -> str:
        return f"{self.root}/alive/uav/{int(uav_id)}"

    def uav_id_of(self, key: str) -> int:
        """The ``<id>`` of ``ewr/<fleet>/uav/<id>/...`` or ``ewr/<fleet>/alive/uav/<id>``."""
        parts = str(key).split("/")
        if parts[:2] == ["ewr", self.fleet]:
            if len(parts) == 5 and parts[2] == "uav":
                return _parse_id(parts[3], key)
            if len(parts) == 5 and parts[2:4] == ["alive", "uav"]:
                return _parse_id(parts[4], key)
        raise MessageError(f"key {key!r}: not a UAV key of fleet {self.fleet!r}", RejectReason.KEY_MISMATCH)


def _parse_id(s: str, key: str) -> int:
    if not (s.isdigit() and s.isascii() and len(s) <= 6):
        raise MessageError(f"key {key!r}: UAV id {s!r} is not a small non-negative integer",
                           RejectReason.KEY_MISMATCH)
    return int(s)


# --------------------------------------------------------------------------------------------
# Field validation (one generic pass driven by the dataclass type hints)
# --------------------------------------------------------------------------------------------


def _bad(where: str, msg: str) -> MessageError:
    return MessageError(f"{where}: {msg}", RejectReason.BAD_VALUE)


def _norm(value: Any, typ: Any, where: str) -> Any:
    """Validate ``value`` against type ``typ`` and return its normalized form."""
    origin = typing.get_origin(typ)
    if typ is Any:
        return value
    if origin is typing.Union or origin is types.UnionType:
        args = typing.get_args(typ)
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        if value is None:
            raise _bad(where, "must not be null")
        return _norm(value, inner[0], where)
    if origin is Literal:
        allowed = typing.get_args(typ)
        if not isinstance(value, str) or value not in allowed:
            raise _bad(where, f"{_short(value)} is not one of {list(allowed)}")
        return value
    if typ is bool:
        if not isinstance(value, bool):
            raise _bad(where, f"{_short(value)} is not true/false")
        return value
    if typ is int:
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise _bad(where, f"{_short(value)} is not an integer")
        v = int(value)
        if not -_MAX_SEQ <= v <= _MAX_SEQ:
            raise _bad(where, f"{v} is out of range (|x| <= 2**62)")
        return v
    if typ is float:
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise _bad(where, f"{_short(value)} is not a number")
        v = float(value)
        if not math.isfinite(v):
            raise _bad(where, f"{v} is not finite")
        return v
    if typ is str:
        if not isinstance(value, str):
            raise _bad(where, f"{_short(value)} is not a string")
        if len(value) > _MAX_STR:
            raise _bad(where, f"string of {len(value)} characters (max {_MAX_STR})")
        return value
    if origin is tuple:
        args = typing.get_args(typ)
        if isinstance(value, (str, bytes, dict)) or not hasattr(value, "__len__") or not hasattr(value, "__iter__"):
            raise _bad(where, f"{_short(value)} is not a list")
        seq = list(value)
        if len(args) == 2 and args[1] is Ellipsis:
            if len(seq) > _MAX_ITEMS:
                raise _bad(where, f"{len(seq)} items (max {_MAX_ITEMS})")
            return tuple(_norm(v, args[0], f"{where}[{i}]") for i, v in enumerate(seq))
        if len(seq) != len(args):
            raise _bad(where, f"expected {len(args)} values, got {len(seq)}")
        return tuple(_norm(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(seq, args)))
    if isinstance(typ, type) and issubclass(typ, _Msg):
        if isinstance(value, typ):
            return value
        if isinstance(value, dict):
            return typ._from_obj(value, where)
        raise _bad(where, f"{_short(value)} is not an object")
    raise TypeError(f"{where}: unsupported field type {typ!r}")  # pragma: no cover - schema bug


def _short(v: Any) -> str:
    r = repr(v)
    return r if len(r) <= 40 else r[:37] + "..."


_HINTS: dict[type, dict[str, Any]] = {}
_ctx = threading.local()


def _hints(cls: type) -> dict[str, Any]:
    h = _HINTS.get(cls)
    if h is None:
        h = typing.get_type_hints(cls)
        h = {f.name: h[f.name] for f in dataclasses.fields(cls)}
        _HINTS[cls] = h
    return h


class _Msg:
    """Base of every message and nested record: normalize + validate on construction."""

    TYPE: ClassVar[str] = ""

    def __post_init__(self) -> None:
        where = getattr(_ctx, "where", None) or self.TYPE or type(self).__name__
        _ctx.where = None
        for name, typ in _hints(type(self)).items():
            object.__setattr__(self, name, _norm(getattr(self, name), typ, f"{where}.{name}"))
        self._check(where)

    def _check(self, where: str) -> None:  # ranges and cross-field rules
        pass

    @classmethod
    def _from_obj(cls, obj: dict, where: str):
        names = _hints(cls)
        unknown = [k for k in obj if k not in names]
        if unknown:
            raise MessageError(f"{where}: unknown field {_short(unknown[0])}", RejectReason.UNKNOWN_FIELD)
        missing = [k for k in names if k not in obj]
        if missing:
            raise MessageError(f"{where}: missing field '{missing[0]}'", RejectReason.MISSING_FIELD)
        _ctx.where = where  # read (and cleared) first thing by __post_init__: errors name the nested path
        try:
            return cls(**obj)
        finally:
            _ctx.where = None

    def to_obj(self) -> dict:
        out = {}
        for name in _hints(type(self)):
            out[name] = _to_plain(getattr(self, name))
        return out


def _to_plain(v: Any) -> Any:
    if isinstance(v, _Msg):
        return v.to_obj()
    if isinstance(v, tuple):
        return [_to_plain(x) for x in v]
    return v


def _range(where: str, name: str, v: float, lo: float = -math.inf, hi: float = math.inf) -> None:
    if not lo <= v <= hi:
        raise _bad(f"{where}.{name}", f"{v} is out of range [{lo}, {hi}]")


def _ident(where: str, name: str, v: str, pattern: re.Pattern = _IDENT_RE) -> None:
    if not pattern.match(v):
        raise _bad(f"{where}.{name}", f"{_short(v)} is not a valid identifier ({pattern.pattern})")


_ID_RE = re.compile(r"[A-Za-z0-9_.:-]{1,128}\Z")
_UAV_MAX = 999_999
_T_MAX = 1e9        # mission time bound (s): ~31 years
_NE_MAX = 1e7       # 10 000 km
_WIND_MAX = 100.0   # m/s


def _ne(where: str, name: str, ne: tuple[float, float], bound: float = _NE_MAX) -> None:
    if not (abs(ne[0]) <= bound and abs(ne[1]) <= bound):
        raise _bad(f"{where}.{name}", f"{list(ne)} has a component beyond +-{bound:g}")


# --------------------------------------------------------------------------------------------
# Messages
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class TruckStop(_Msg):
    """One rendezvous stop: the UAV may land on the truck at ``node`` during ``[arrive_s, depart_s]``."""

    node: int
    ne_m: tuple[float, float]
    arrive_s: float
    depart_s: float

    def _check(self, where: str) -> None:
        _range(where, "node", self.node, 0, 10_000_000)
        _ne(where, "ne_m", self.ne_m)
        _range(where, "arrive_s", self.arrive_s, 0.0, _T_MAX)
        _range(where, "depart_s", self.depart_s, self.arrive_s, _T_MAX)


@dataclasses.dataclass(frozen=True)
class ScenarioRef(_Msg):
    """The seeded scenario every peer regenerates (``generate_scenario(customers, uavs, seed)``)."""

    customers: int
    uavs: int
    seed: int

    def _check(self, where: str) -> None:
        _range(where, "customers", self.customers, 1, 100_000)
        _range(where, "uavs", self.uavs, 1, _UAV_MAX)
        _range(where, "seed", self.seed, 0, _MAX_SEQ)


@dataclasses.dataclass(frozen=True)
class TruckPlan(_Msg):
    """The truck's route and rendezvous schedule: depot -> stops (in order) -> depot at ``return_s``."""

    TYPE: ClassVar[str] = "truck_plan"
    mission_id: str
    epoch: int
    revision: int               # 0 as planned; +1 at every revision (a delay, a skipped stop: Coordinator.delay_truck)
    depot_node: int
    depot_ne_m: tuple[float, float]
    stops: tuple[TruckStop, ...]
    return_s: float
    scenario: ScenarioRef | None
    sent_wall_s: float

    def _check(self, where: str) -> None:
        _ident(where, "mission_id", self.mission_id, _ID_RE)
        _range(where, "epoch", self.epoch, 0)
        _range(where, "revision", self.revision, 0)
        _range(where, "depot_node", self.depot_node, 0, 10_000_000)
        _ne(where, "depot_ne_m", self.depot_ne_m)
        prev = 0.0
        for k, s in enumerate(self.stops):
            if s.arrive_s < prev:
                raise _bad(f"{where}.stops[{k}].arrive_s", f"{s.arrive_s} is before the previous departure {prev}")
            prev = s.depart_s
        _range(where, "return_s", self.return_s, prev, _T_MAX)
        _range(where, "sent_wall_s", self.sent_wall_s, 0.0, 1e11)


@dataclasses.dataclass(frozen=True)
class TruckState(_Msg):
    """Where the truck is now (``status``: at_depot, driving, dwelling, returned), on the plan of revision
    ``plan_revision`` (``next_stop`` indexes that plan's stops, so a receiver holding another revision
    must not read it against its own)."""

    TYPE: ClassVar[str] = "truck_state"
    mission_id: str
    epoch: int
    seq: int
    t_s: float
    ne_m: tuple[float, float]
    status: Literal["at_depot", "driving", "dwelling", "returned"]
    next_stop: int          # index into TruckPlan.stops of the next (or current) stop; -1 when heading home
    plan_revision: int      # the TruckPlan.revision this state was computed on
    sent_wall_s: float

    def _check(self, where: str) -> None:
        _ident(where, "mission_id", self.mission_id, _ID_RE)
        _range(where, "epoch", self.epoch, 0)
        _range(where, "seq", self.seq, 0)
        _range(where, "t_s", self.t_s, -_T_MAX, _T_MAX)
        _ne(where, "ne_m", self.ne_m)
        _range(where, "next_stop", self.next_stop, -1, 100_000)
        _range(where, "plan_revision", self.plan_revision, 0)
        _range(where, "sent_wall_s", self.sent_wall_s, 0.0, 1e11)


@dataclasses.dataclass(frozen=True)
class AssignedDelivery(_Msg):
    """One delivery of the assignment, with its ledger state (the *ledger echo*)."""

    delivery_id: str
    uav_id: int
    customer_node: int
    order: int              # position in the UAV's tour (0 = first)
    state: DeliveryState
    last_event_seq: int     # highest UAV event_seq the ledger has applied (0 = none)
    reason: str

    def _check(self, where: str) -> None:
        _ident(where, "delivery_id", self.delivery_id, _ID_RE)
        _range(where, "uav_id", self.uav_id, 0, _UAV_MAX)
        _range(where, "customer_node", self.customer_node, -1, 10_000_000)
        _range(where, "order", self.order, 0, _MAX_ITEMS)
        _range(where, "last_event_seq", self.last_event_seq, 0)


@dataclasses.dataclass(frozen=True)
class Assignments(_Msg):
    """The UAV-customer assignment of the mission, every delivery with its ledger state."""

    TYPE: ClassVar[str] = "assignments"
    mission_id: str
    epoch: int
    revision: int
    n_uavs: int
    deliveries: tuple[AssignedDelivery, ...]
    sent_wall_s: float

    def _check(self, where: str) -> None:
        _ident(where, "mission_id", self.mission_id, _ID_RE)
        _range(where, "epoch", self.epoch, 0)
        _range(where, "revision", self.revision, 0)
        _range(where, "n_uavs", self.n_uavs, 1, _UAV_MAX)
        seen = set()
        for k, d in enumerate(self.deliveries):
            if d.uav_id >= self.n_uavs:
                raise _bad(f"{where}.deliveries[{k}].uav_id", f"{d.uav_id} >= n_uavs {self.n_uavs}")
            if (d.delivery_id, d.uav_id) in seen:
                raise _bad(f"{where}.deliveries[{k}]", f"duplicate ({d.delivery_id!r}, {d.uav_id})")
            seen.add((d.delivery_id, d.uav_id))
        _range(where, "sent_wall_s", self.sent_wall_s, 0.0, 1e11)

    def for_uav(self, uav_id: int) -> tuple[AssignedDelivery, ...]:
        return tuple(sorted((d for d in self.deliveries if d.uav_id == uav_id), key=lambda d: d.order))


@dataclasses.dataclass(frozen=True)
class UavStatus(_Msg):
    """A UAV's state, published at ``status_period_s`` (telemetry: the latest wins)."""

    TYPE: ClassVar[str] = "uav_status"
    uav_id: int
    seq: int
    t_s: float
    ne_m: tuple[float, float]
    alt_rel_m: float
    energy_rem_wh: float
    margin_wh: float            # the decision rule's slack E_rem - E(e) - E_ret - E_safe - dE_W (may be < 0)
    phase: str
    next_node: int | None
    delivery_id: str | None
    sent_wall_s: float

    def _check(self, where: str) -> None:
        _range(where, "uav_id", self.uav_id, 0, _UAV_MAX)
        _range(where, "seq", self.seq, 0)
        _range(where, "t_s", self.t_s, -_T_MAX, _T_MAX)
        _ne(where, "ne_m", self.ne_m)
        _range(where, "alt_rel_m", self.alt_rel_m, -1e4, 1e5)
        _range(where, "energy_rem_wh", self.energy_rem_wh, -1e5, 1e5)
        _range(where, "margin_wh", self.margin_wh, -1e5, 1e5)
        _ident(where, "phase", self.phase)
        if self.next_node is not None:
            _range(where, "next_node", self.next_node, 0, 10_000_000)
        if self.delivery_id is not None:
            _ident(where, "delivery_id", self.delivery_id, _ID_RE)
        _range(where, "sent_wall_s", self.sent_wall_s, 0.0, 1e11)


@dataclasses.dataclass(frozen=True)
class WindEstimateMsg(_Msg):
    """A UAV's local wind estimate at ``ne_m`` (its Kalman filter's mean and 1-sigma)."""

    TYPE: ClassVar[str] = "wind_estimate"
    uav_id: int
    seq: int
    t_s: float
    ne_m: tuple[float, float]
    wind_ne_m_s: tuple[float, float]
    sigma_m_s: float            # conservative isotropic 1-sigma: sqrt of the larger covariance eigenvalue
    eps_m_s: float              # the estimator's confidence radius eps_W
    tau_s: float                # staleness (time since the last accepted update + sensing delay)
    converged: bool
    sent_wall_s: float

    def _check(self, where: str) -> None:
        _range(where, "uav_id", self.uav_id, 0, _UAV_MAX)
        _range(where, "seq", self.seq, 0)
        _range(where, "t_s", self.t_s, -_T_MAX, _T_MAX)
        _ne(where, "ne_m", self.ne_m)
        _ne(where, "wind_ne_m_s", self.wind_ne_m_s, _WIND_MAX)
        _range(where, "sigma_m_s", self.sigma_m_s, 0.0, _WIND_MAX)
        _range(where, "eps_m_s", self.eps_m_s, 0.0, _WIND_MAX)
        _range(where, "tau_s", self.tau_s, 0.0, _T_MAX)
        _range(where, "sent_wall_s", self.sent_wall_s, 0.0, 1e11)


@dataclasses.dataclass(frozen=True)
class UavPlan(_Msg):
    """A UAV's current plan: the node path it intends to fly and, when returning, its target."""

    TYPE: ClassVar[str] = "uav_plan"
    uav_id: int
    seq: int
    t_s: float
    delivery_id: str | None
    path: tuple[int, ...]
    target: int | None
    returning: bool
    reason: str
    sent_wall_s: float

    def _check(self, where: str) -> None:
        _range(where, "uav_id", self.uav_id, 0, _UAV_MAX)
        _range(where, "seq", self.seq, 0)
        _range(where, "t_s", self.t_s, -_T_MAX, _T_MAX)
        if self.delivery_id is not None:
            _ident(where, "delivery_id", self.delivery_id, _ID_RE)
        for k, v in enumerate(self.path):
            _range(where, f"path[{k}]", v, 0, 10_000_000)
        if self.target is not None:
            _range(where, "target", self.target, 0, 10_000_000)
        _range(where, "sent_wall_s", self.sent_wall_s, 0.0, 1e11)


@dataclasses.dataclass(frozen=True)
class DeliveryEvent(_Msg):
    """A delivery's state change as the UAV saw it; idempotency key (delivery_id, uav_id, event_seq)."""

    TYPE: ClassVar[str] = "delivery_event"
    delivery_id: str
    uav_id: int
    event_seq: int              # strictly increasing per (delivery_id, uav_id), >= 1
    state: EventState
    t_s: float
    reason: str
    sent_wall_s: float

    def _check(self, where: str) -> None:
        _ident(where, "delivery_id", self.delivery_id, _ID_RE)
        _range(where, "uav_id", self.uav_id, 0, _UAV_MAX)
        _range(where, "event_seq", self.event_seq, 1)
        _range(where, "t_s", self.t_s, -_T_MAX, _T_MAX)
        _range(where, "sent_wall_s", self.sent_wall_s, 0.0, 1e11)


@dataclasses.dataclass(frozen=True)
class DeliveryAck(_Msg):
    """The ledger has recorded ``event_seq`` (``applied`` false: a duplicate or a no-op, still durable)."""

    TYPE: ClassVar[str] = "delivery_ack"
    delivery_id: str
    uav_id: int
    event_seq: int
    applied: bool
    state: DeliveryState        # the ledger state after the event
    last_event_seq: int
    epoch: int
    sent_wall_s: float

    def _check(self, where: str) -> None:
        _ident(where, "delivery_id", self.delivery_id, _ID_RE)
        _range(where, "uav_id", self.uav_id, 0, _UAV_MAX)
        _range(where, "event_seq", self.event_seq, 1)
        _range(where, "last_event_seq", self.last_event_seq, 0)
        _range(where, "epoch", self.epoch, 0)
        _range(where, "sent_wall_s", self.sent_wall_s, 0.0, 1e11)


@dataclasses.dataclass(frozen=True)
class WindObservationMsg(_Msg):
    """One kept observation of the coordinator's fleet wind map (a UAV's trail point or newest).

    ``t_s`` is the coordinator's mission time of reception; ``age_s`` its age in mission seconds at
    publication, so a receiver re-stamps it into its own clock: ``t_local = now_local - age_s -
    transit`` (see :meth:`agent.fleet.client.FleetClient.wind_map`).
    """

    uav_id: int
    ne_m: tuple[float, float]
    wind_ne_m_s: tuple[float, float]
    sigma_m_s: float            # per-axis 1-sigma as received (not inflated)
    tau_s: float                # the estimator's staleness when it was sent
    age_s: float
    t_s: float

    def _check(self, where: str) -> None:
        _range(where, "uav_id", self.uav_id, 0, _UAV_MAX)
        _ne(where, "ne_m", self.ne_m)
        _ne(where, "wind_ne_m_s", self.wind_ne_m_s, _WIND_MAX)
        _range(where, "sigma_m_s", self.sigma_m_s, 0.0, _WIND_MAX)
        _range(where, "tau_s", self.tau_s, 0.0, _T_MAX)
        _range(where, "age_s", self.age_s, 0.0, _T_MAX)
        _range(where, "t_s", self.t_s, -_T_MAX, _T_MAX)


@dataclasses.dataclass(frozen=True)
class FleetWind(_Msg):
    """The fleet wind map: its kept observations and the fused wind at the truck's position."""

    TYPE: ClassVar[str] = "fleet_wind"
    mission_id: str
    epoch: int
    seq: int
    fused_wind_ne_m_s: tuple[float, float]
    fused_sigma_m_s: float
    observations: tuple[WindObservationMsg, ...]
    sent_wall_s: float

    def _check(self, where: str) -> None:
        _ident(where, "mission_id", self.mission_id, _ID_RE)
        _range(where, "epoch", self.epoch, 0)
        _range(where, "seq", self.seq, 0)
        _ne(where, "fused_wind_ne_m_s", self.fused_wind_ne_m_s, _WIND_MAX)
        _range(where, "fused_sigma_m_s", self.fused_sigma_m_s, 0.0, _WIND_MAX)
        _range(where, "sent_wall_s", self.sent_wall_s, 0.0, 1e11)


@dataclasses.dataclass(frozen=True)
class LedgerPage(_Msg):
    """Reply of the ``ewr/<fleet>/ledger?offset=<n>;limit=<m>`` queryable: ledger rows ``offset ..
    offset + len(deliveries) - 1`` of ``total`` (a getter pages on until it has them all)."""

    TYPE: ClassVar[str] = "ledger_page"
    mission_id: str
    epoch: int
    offset: int
    total: int
    deliveries: tuple[AssignedDelivery, ...]
    sent_wall_s: float

    def _check(self, where: str) -> None:
        _ident(where, "mission_id", self.mission_id, _ID_RE)
        _range(where, "epoch", self.epoch, 0)
        _range(where, "offset", self.offset, 0, _MAX_SEQ)
        _range(where, "total", self.total, self.offset + len(self.deliveries), _MAX_SEQ)
        _range(where, "sent_wall_s", self.sent_wall_s, 0.0, 1e11)


MESSAGE_TYPES: dict[str, type[_Msg]] = {c.TYPE: c for c in (
    TruckPlan, TruckState, Assignments, UavStatus, WindEstimateMsg, UavPlan, DeliveryEvent, DeliveryAck,
    FleetWind, LedgerPage)}

M = TypeVar("M", bound=_Msg)


# --------------------------------------------------------------------------------------------
# Wire format
# --------------------------------------------------------------------------------------------


def encode(msg: _Msg) -> bytes:
    """The message as compact UTF-8 JSON with ``schema_version`` and ``type``."""
    if not msg.TYPE:
        raise TypeError(f"{type(msg).__name__} is a nested record, not a message")
    obj = {"schema_version": SCHEMA_VERSION, "type": msg.TYPE, **msg.to_obj()}
    data = json.dumps(obj, allow_nan=False, separators=(",", ":")).encode()
    if len(data) > MAX_PAYLOAD_BYTES:
        raise MessageError(f"{msg.TYPE}: encoded size {len(data)} B exceeds {MAX_PAYLOAD_BYTES} B",
                           RejectReason.TOO_LARGE)
    return data


def _reject_constant(name: str):
    raise ValueError(f"{name} is not valid JSON")


def _load_object(payload: bytes | bytearray | memoryview | str) -> dict:
    if isinstance(payload, str):
        payload = payload.encode("utf-8", "surrogatepass")
    n = len(payload)
    if n > MAX_PAYLOAD_BYTES:
        raise MessageError(f"payload of {n} B exceeds {MAX_PAYLOAD_BYTES} B", RejectReason.TOO_LARGE)
    try:
        obj = json.loads(bytes(payload).decode("utf-8"), parse_constant=_reject_constant)
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise MessageError(f"payload is not UTF-8 JSON: {str(exc)[:80]}", RejectReason.NOT_JSON) from None
    if not isinstance(obj, dict):
        raise MessageError(f"payload is a JSON {type(obj).__name__}, not an object", RejectReason.NOT_OBJECT)
    ver = obj.get("schema_version")
    if ver != SCHEMA_VERSION or isinstance(ver, bool):
        raise MessageError(f"schema_version {_short(ver)}: this peer speaks {SCHEMA_VERSION} "
                           "(upgrade the older peer)", RejectReason.WRONG_VERSION)
    return obj


def decode(payload: bytes | bytearray | memoryview | str, cls: type[M]) -> M:
    """Strictly decode one message of type ``cls``; raise :class:`MessageError` otherwise."""
    obj = _load_object(payload)
    typ = obj.get("type")
    if typ != cls.TYPE:
        raise MessageError(f"type {_short(typ)}: expected '{cls.TYPE}'", RejectReason.WRONG_TYPE)
    body = {k: v for k, v in obj.items() if k not in ("schema_version", "type")}
    try:
        return cls._from_obj(body, cls.TYPE)
    except RecursionError:  # pragma: no cover - bounded by MAX_PAYLOAD_BYTES and the schema depth
        raise MessageError(f"{cls.TYPE}: nested too deeply", RejectReason.BAD_VALUE) from None


def decode_any(payload: bytes | bytearray | memoryview | str) -> _Msg:
    """Decode a message of any known type (by its ``type`` field)."""
    obj = _load_object(payload)
    cls = MESSAGE_TYPES.get(obj.get("type")) if isinstance(obj.get("type"), str) else None
    if cls is None:
        raise MessageError(f"type {_short(obj.get('type'))}: not a known message type", RejectReason.WRONG_TYPE)
    body = {k: v for k, v in obj.items() if k not in ("schema_version", "type")}
    return cls._from_obj(body, cls.TYPE)


# --------------------------------------------------------------------------------------------
# Pure helpers on messages
# --------------------------------------------------------------------------------------------


def truck_state_at(plan: TruckPlan, t_s: float) -> tuple[tuple[float, float], str, int]:
    """Where the truck is at mission time ``t_s``: ``(ne_m, status, next_stop)``.

    The route is the polyline depot -> stops -> depot, driven at constant speed per leg between
    the scheduled departure and arrival, dwelling at each stop during its window.
    """
    pts = [plan.depot_ne_m] + [s.ne_m for s in plan.stops] + [plan.depot_ne_m]
    if t_s <= 0.0:
        return plan.depot_ne_m, "at_depot", 0 if plan.stops else -1
    depart = 0.0
    for k, s in enumerate(plan.stops):
        if t_s < s.arrive_s:
            f = (t_s - depart) / max(s.arrive_s - depart, 1e-9)
            return _lerp(pts[k], pts[k + 1], f), "driving", k
        if t_s <= s.depart_s:
            return s.ne_m, "dwelling", k
        depart = s.depart_s
    if t_s < plan.return_s:
        f = (t_s - depart) / max(plan.return_s - depart, 1e-9)
        return _lerp(pts[-2], pts[-1], f), "driving", -1
    return plan.depot_ne_m, "returned", -1


def _lerp(a, b, f: float) -> tuple[float, float]:
    f = min(max(f, 0.0), 1.0)
    return (a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]))
