"""Durable delivery ledger in SQLite (adapter: storage).

One row per ``(delivery_id, uav_id)`` in ``deliveries`` holds the current state, ``assigned``,
``in_flight``, ``delivered``, ``aborted`` or ``failed``, and ``last_event_seq``, the highest UAV
event sequence number applied. Every event ever received is kept in ``events``, whose primary key
``(delivery_id, uav_id, event_seq, source)`` is the idempotency key: a replayed or duplicated
event inserts nothing and changes nothing. Rules (:func:`transition`, pure):

* an event with ``event_seq <= last_event_seq`` (a duplicate or a late, reordered one) is recorded
  (if new) but never changes the state;
* ``delivered`` and ``failed`` are terminal: later events are recorded, the state stays;
* otherwise the event's state becomes the row's state (``aborted -> in_flight`` is a re-attempt).

Only the fleet writes it: an event for a ``(delivery_id, uav_id)`` the ledger never assigned (another
UAV's delivery, an invented customer or UAV) is refused (``unassigned``) and stores nothing; so is an
event whose ``event_seq`` jumps more than ``max_seq_step`` past the row's ``last_event_seq``
(``seq_out_of_range``: a forged 10^15 would otherwise make every later real event stale).

One writer per ledger *file*: the constructor takes an exclusive, non-blocking ``flock`` on the
database file itself (opened through its resolved path), so every name of that file -- a symlink, a
hard link, a ``..`` path, a bind mount -- meets the same kernel lock; a second writer, in another
process or this one, gets :class:`LedgerBusy` naming the holder (pid, host, start time: the
``writer`` row the holder wrote into the file's ``meta`` table) and the file's device and inode. The
lock goes with the descriptor (close or death). SQLite's own locks are POSIX ``fcntl`` locks, which
``flock`` does not meet on Linux; since closing *any* descriptor of a file drops this process's
``fcntl`` locks on it, a ledger already held in this process is refused from a registry keyed by
(device, inode) before a second descriptor is opened.

The coordinator's own marks (a UAV whose liveliness disappeared: ``in_flight -> aborted``, reason
``uav_lost``) are ``source = 'coordinator'`` events at the row's current ``last_event_seq``; they
do not consume UAV sequence numbers, so a UAV that was only partitioned and reports again with a
higher ``event_seq`` restores the truth; so are hand-backs and hand-ons (:meth:`Ledger.hand_back`,
:meth:`Ledger.hand_on`: the row closes ``aborted`` and the delivery gets a new ``assigned`` row of another
UAV, or the truck, in one transaction). Nothing is ever deleted.

Durability: WAL journal, ``synchronous = FULL``, one ``BEGIN IMMEDIATE`` transaction per update;
reopening the file restores every row (restart without losing or duplicating a delivery). The
``meta`` table keeps the coordinator ``epoch`` (incremented per start) and each mission's start
time, so a restarted coordinator continues the truck's timeline.
"""

from __future__ import annotations

import csv
import dataclasses
import errno
import fcntl
import json
import os
import socket
import sqlite3
import stat
import threading
import time
import urllib.parse
from pathlib import Path
from typing import Iterable

from agent.core.errors import EwrError, Reason
from agent.fleet.messages import DELIVERY_STATES, EVENT_STATES, TERMINAL_STATES, DeliveryEvent

__all__ = ["Ledger", "LedgerError", "LedgerBusy", "ledger_holder", "LedgerRow", "ApplyResult", "transition", "DEFAULT_MAX_SEQ_STEP"]

DEFAULT_MAX_SEQ_STEP = 1000

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (
    key   TEXT PRIMARY KEY,
    value TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS deliveries (
    delivery_id    TEXT    NOT NULL,
    uav_id         INTEGER NOT NULL,
    mission_id     TEXT    NOT NULL DEFAULT '',
    customer_node  INTEGER NOT NULL DEFAULT -1,
    tour_order     INTEGER NOT NULL DEFAULT 0,
    state          TEXT    NOT NULL CHECK (state IN ('assigned','in_flight','delivered','aborted','failed')),
    reason         TEXT    NOT NULL DEFAULT '',
    last_event_seq INTEGER NOT NULL DEFAULT 0,
    assigned       INTEGER NOT NULL DEFAULT 1,
    updated_t_s    REAL,
    updated_wall_s REAL    NOT NULL,
    PRIMARY KEY (delivery_id, uav_id)
);
CREATE TABLE IF NOT EXISTS events (
    delivery_id TEXT    NOT NULL,
    uav_id      INTEGER NOT NULL,
    event_seq   INTEGER NOT NULL,
    source      TEXT    NOT NULL CHECK (source IN ('uav','coordinator')),
    state       TEXT    NOT NULL,
    reason      TEXT    NOT NULL DEFAULT '',
    t_s         REAL,
    wall_s      REAL    NOT NULL,
    applied     INTEGER NOT NULL,
    PRIMARY KEY (delivery_id, uav_id, event_seq, source)
);
"""


class LedgerError(EwrError):
    reason = Reason.INPUT


class LedgerBusy(LedgerError):
    """Another writer holds the ledger's lock."""


@dataclasses.dataclass(frozen=True)
class LedgerRow:
    delivery_id: str
    uav_id: int
    mission_id: str
    customer_node: int
    order: int
    state: str
    reason: str
    last_event_seq: int
    assigned: bool
    updated_t_s: float | None
    updated_wall_s: float


@dataclasses.dataclass(frozen=True)
class ApplyResult:
    """``duplicate``: the idempotency key was already recorded. ``applied``: the state changed."""

    applied: bool
    duplicate: bool
    state: str
    last_event_seq: int
    note: str = ""


def transition(state: str, last_seq: int, event_state: str, event_seq: int) -> tuple[str, int, bool, str]:
    """Pure ledger rule: ``(new_state, new_last_seq, applied, note)`` for a new (non-duplicate) event."""
    if state not in DELIVERY_STATES or event_state not in EVENT_STATES:
        raise LedgerError(f"transition: unknown state {state!r} or event state {event_state!r}")
    if event_seq <= last_seq:
        return state, last_seq, False, "stale"
    if state in TERMINAL_STATES:
        return state, event_seq, False, "after_terminal"
    return event_state, event_seq, True, ""


class Ledger:
    """The SQLite ledger; one writer (the coordinator), any number of readers (WAL)."""

    def __init__(self, path: str | Path, *, wall_clock=time.time, max_seq_step: int = DEFAULT_MAX_SEQ_STEP):
        self.path = Path(path)
        self._db = None
        self._lock_fd: int | None = None
        self._lock_key: tuple[int, int] | None = None
        self.writer: dict | None = None     # pid, host, start time of this writer (None: in memory)
        db_name = str(path)
        if db_name != ":memory:":
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._lock_fd, self._lock_key, real, self.writer = _take_lock(self.path)
            db_name = str(real)   # SQLite's -wal/-shm beside the file itself, whatever name it was given
        if isinstance(max_seq_step, bool) or not isinstance(max_seq_step, int) or max_seq_step < 1:
            self._release_lock()
            raise LedgerError(f"{path}: max_seq_step {max_seq_step!r} must be an integer >= 1")
        self.max_seq_step = max_seq_step
        self._clock = wall_clock
        try:
            self._db = sqlite3.connect(db_name, isolation_level=None, timeout=5.0)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=FULL")
            self._db.executescript(_SCHEMA)
            if self._lock_fd is not None:   # who holds the file: what a refused second writer reports
                self._db.execute("INSERT INTO meta(key, value) VALUES ('writer', ?) "
                                 "ON CONFLICT(key) DO UPDATE SET value = excluded.value", (json.dumps(self.writer),))
                self._db.execute("PRAGMA wal_checkpoint(TRUNCATE)")   # into the main file, for any name of it
        except sqlite3.DatabaseError as exc:
            if self._db is not None:
                self._db.close()
                self._db = None
            self._release_lock()
            raise LedgerError(f"{path}: cannot open the delivery ledger ({exc}); "
                              "is it an SQLite file written by 'ewr coordinator'?") from None
        self.counters: dict[str, int] = {"applied": 0, "duplicate": 0, "stale": 0, "after_terminal": 0,
                                         "unassigned": 0, "seq_out_of_range": 0, "uav_lost_marks": 0,
                                         "handed_back": 0, "handed_on": 0}

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> None:
        """Close the database (every update is already committed) and release the writer lock."""
        if self._db is not None:
            self._db.close()
            self._db = None
        self._release_lock()

    def _release_lock(self) -> None:
        if self._lock_fd is not None:
            fd, self._lock_fd = self._lock_fd, None
            os.close(fd)  # closing the descriptor releases the flock (after SQLite's own descriptor is closed)
            with _HELD_LOCK:
                _HELD.pop(self._lock_key, None)

    def __enter__(self) -> "Ledger":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def journal_mode(self) -> str:
        return str(self._db.execute("PRAGMA journal_mode").fetchone()[0])

    def _tx(self):
        return _Tx(self._db)

    # ------------------------------------------------------------------ meta
    def get_meta(self, key: str, default: str | None = None) -> str | None:
        row = self._db.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        return row[0] if row else default

    def set_meta(self, key: str, value: str) -> None:
        with self._tx():
            self._db.execute("INSERT INTO meta(key, value) VALUES (?, ?) "
                             "ON CONFLICT(key) DO UPDATE SET value = excluded.value", (key, str(value)))

    def bump_epoch(self) -> int:
        """Increment and return the coordinator epoch (1 on a fresh ledger)."""
        with self._tx():
            row = self._db.execute("SELECT value FROM meta WHERE key = 'epoch'").fetchone()
            epoch = (int(row[0]) if row else 0) + 1
            self._db.execute("INSERT INTO meta(key, value) VALUES ('epoch', ?) "
                             "ON CONFLICT(key) DO UPDATE SET value = excluded.value", (str(epoch),))
        return epoch

    def mission_start_wall(self, mission_id: str, now_wall_s: float) -> float:
        """The wall time the mission started (set on the first call, then persistent)."""
        key = f"mission_start:{mission_id}"
        with self._tx():
            row = self._db.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
            if row:
                return float(row[0])
            self._db.execute("INSERT INTO meta(key, value) VALUES (?, ?)", (key, repr(float(now_wall_s))))
        return float(now_wall_s)

    # ------------------------------------------------------------------ updates
    def assign(self, mission_id: str, deliveries: Iterable[tuple[str, int, int, int]]) -> int:
        """Insert ``(delivery_id, uav_id, customer_node, order)`` rows as ``assigned`` unless present.

        Returns the number of new rows; existing rows (a restart) keep their state.
        """
        now = self._clock()
        n = 0
        with self._tx():
            for did, uav, cust, order in deliveries:
                cur = self._db.execute(
                    "INSERT INTO deliveries(delivery_id, uav_id, mission_id, customer_node, tour_order, state, "
                    "assigned, updated_wall_s) VALUES (?, ?, ?, ?, ?, 'assigned', 1, ?) "
                    "ON CONFLICT(delivery_id, uav_id) DO UPDATE SET assigned = 1, "
                    "mission_id = excluded.mission_id, customer_node = excluded.customer_node, "
                    "tour_order = excluded.tour_order WHERE deliveries.assigned = 0",
                    (str(did), int(uav), str(mission_id), int(cust), int(order), now))
                n += cur.rowcount if cur.rowcount > 0 else 0
        return n

    def apply_event(self, ev: DeliveryEvent) -> ApplyResult:
        """Record a UAV delivery event idempotently and apply it by :func:`transition`.

        Refused (nothing stored, ``note`` says why): ``unassigned`` -- no assigned row for
        ``(delivery_id, uav_id)``; ``seq_out_of_range`` -- ``event_seq > last_event_seq + max_seq_step``.
        """
        now = self._clock()
        with self._tx():
            row = self._db.execute("SELECT state, last_event_seq FROM deliveries WHERE delivery_id = ? AND uav_id = ?",
                                   (ev.delivery_id, ev.uav_id)).fetchone()
            dup = self._db.execute("SELECT 1 FROM events WHERE delivery_id = ? AND uav_id = ? AND event_seq = ? "
                                   "AND source = 'uav'", (ev.delivery_id, ev.uav_id, ev.event_seq)).fetchone()
            if dup is not None:
                self.counters["duplicate"] += 1
                state, seq = (row[0], int(row[1])) if row else (ev.state, ev.event_seq)
                return ApplyResult(False, True, state, seq, "duplicate")
            if row is None:  # not a delivery of this fleet's UAV: refused, never stored
                self.counters["unassigned"] += 1
                return ApplyResult(False, False, "assigned", 0, "unassigned")
            if ev.event_seq > int(row[1]) + self.max_seq_step:
                self.counters["seq_out_of_range"] += 1
                return ApplyResult(False, False, row[0], int(row[1]), "seq_out_of_range")
            else:
                new_state, new_seq, applied, note = transition(row[0], int(row[1]), ev.state, ev.event_seq)
                if new_seq != int(row[1]) or applied:
                    self._db.execute(
                        "UPDATE deliveries SET state = ?, reason = CASE WHEN ? THEN ? ELSE reason END, "
                        "last_event_seq = ?, updated_t_s = CASE WHEN ? THEN ? ELSE updated_t_s END, "
                        "updated_wall_s = ? WHERE delivery_id = ? AND uav_id = ?",
                        (new_state, applied, ev.reason, new_seq, applied, ev.t_s, now, ev.delivery_id, ev.uav_id))
            self._db.execute("INSERT INTO events(delivery_id, uav_id, event_seq, source, state, reason, t_s, wall_s, "
                             "applied) VALUES (?, ?, ?, 'uav', ?, ?, ?, ?, ?)",
                             (ev.delivery_id, ev.uav_id, ev.event_seq, ev.state, ev.reason, ev.t_s, now, int(applied)))
        self.counters["applied" if applied else (note or "stale")] += 1
        return ApplyResult(applied, False, new_state, new_seq, note)

    def mark_uav_lost(self, uav_id: int, *, reason: str = "uav_lost", t_s: float | None = None) -> list[str]:
        """Every ``in_flight`` delivery of ``uav_id`` becomes ``aborted`` (``reason``); returns their ids."""
        now = self._clock()
        with self._tx():
            rows = self._db.execute("SELECT delivery_id, last_event_seq FROM deliveries WHERE uav_id = ? AND "
                                    "state = 'in_flight' ORDER BY delivery_id", (int(uav_id),)).fetchall()
            for did, seq in rows:
                self._db.execute("UPDATE deliveries SET state = 'aborted', reason = ?, updated_t_s = ?, "
                                 "updated_wall_s = ? WHERE delivery_id = ? AND uav_id = ?",
                                 (reason, t_s, now, did, int(uav_id)))
                self._db.execute("INSERT OR IGNORE INTO events(delivery_id, uav_id, event_seq, source, state, reason, "
                                 "t_s, wall_s, applied) VALUES (?, ?, ?, 'coordinator', 'aborted', ?, ?, ?, 1)",
                                 (did, int(uav_id), int(seq), reason, t_s, now))
        self.counters["uav_lost_marks"] += len(rows)
        return [r[0] for r in rows]

    def hand_back(self, delivery_id: str, from_uav: int, to_uav: int | None, *, reason: str,
                  t_s: float | None = None) -> bool:
        """A refused delivery handed back (recourse): the row of ``from_uav`` stays ``aborted``, its reason
        followed by ``; handed back to uav <k>`` (or ``; handed back to the truck``), and a coordinator event; with
        ``to_uav`` the delivery gets a row of that UAV, ``assigned`` (an existing non-terminal row of it is
        assigned again). False (nothing changed) unless the row of ``from_uav`` exists and is ``aborted``."""
        return self._hand(delivery_id, from_uav, to_uav, reason=reason, t_s=t_s, from_state="aborted")

    def hand_on(self, delivery_id: str, from_uav: int, to_uav: int | None, *, reason: str,
                t_s: float | None = None) -> bool:
        """A delivery held ``assigned`` by a UAV that is gone, handed on (recourse): in one transaction its row
        becomes ``aborted``, ``reason`` followed by ``; handed back to ...``, and the delivery goes to ``to_uav``
        as in :meth:`hand_back`. False (nothing changed) unless that row exists and is still ``assigned``: the
        ledger is the source of truth, so a second call (a restarted coordinator) hands nothing twice, and a row
        its UAV already started (``in_flight``) is never taken from it."""
        return self._hand(delivery_id, from_uav, to_uav, reason=reason, t_s=t_s, from_state="assigned")

    def _hand(self, delivery_id: str, from_uav: int, to_uav: int | None, *, reason: str, t_s: float | None,
              from_state: str) -> bool:
        now = self._clock()
        where = "the truck" if to_uav is None else f"uav {int(to_uav)}"
        why = f"{reason[:400]}; handed back to {where}"
        with self._tx():
            row = self._db.execute("SELECT state, last_event_seq, mission_id, customer_node, tour_order FROM "
                                   "deliveries WHERE delivery_id = ? AND uav_id = ?",
                                   (str(delivery_id), int(from_uav))).fetchone()
            if row is None or row[0] != from_state:
                return False
            self._db.execute("UPDATE deliveries SET state = 'aborted', reason = ?, updated_t_s = ?, "
                             "updated_wall_s = ? WHERE delivery_id = ? AND uav_id = ?",
                             (why, t_s, now, str(delivery_id), int(from_uav)))
            # (a coordinator mark at the same sequence, a uav_lost one, is kept: the row's reason says the rest)
            self._db.execute("INSERT OR IGNORE INTO events(delivery_id, uav_id, event_seq, source, state, reason, "
                             "t_s, wall_s, applied) VALUES (?, ?, ?, 'coordinator', 'aborted', ?, ?, ?, 1)",
                             (str(delivery_id), int(from_uav), int(row[1]), why, t_s, now))
            if to_uav is not None:
                self._db.execute(
                    "INSERT INTO deliveries(delivery_id, uav_id, mission_id, customer_node, tour_order, state, reason, "
                    "assigned, updated_t_s, updated_wall_s) VALUES (?, ?, ?, ?, ?, 'assigned', ?, 1, ?, ?) "
                    "ON CONFLICT(delivery_id, uav_id) DO UPDATE SET state = 'assigned', assigned = 1, "
                    "reason = excluded.reason, updated_t_s = excluded.updated_t_s, "
                    "updated_wall_s = excluded.updated_wall_s WHERE deliveries.state NOT IN ('delivered', 'failed')",
                    (str(delivery_id), int(to_uav), row[2], int(row[3]), int(row[4]),
                     f"handed over by uav {int(from_uav)}: {reason}"[:500], t_s, now))
        self.counters["handed_back" if from_state == "aborted" else "handed_on"] += 1
        return True

    # ------------------------------------------------------------------ queries
    def get(self, delivery_id: str, uav_id: int) -> LedgerRow | None:
        row = self._db.execute(f"SELECT {_COLS} FROM deliveries WHERE delivery_id = ? AND uav_id = ?",
                               (delivery_id, int(uav_id))).fetchone()
        return _row(row) if row else None

    def rows(self, mission_id: str | None = None) -> list[LedgerRow]:
        if mission_id is None:
            q = self._db.execute(f"SELECT {_COLS} FROM deliveries ORDER BY uav_id, tour_order, delivery_id")
        else:
            q = self._db.execute(f"SELECT {_COLS} FROM deliveries WHERE mission_id = ? OR assigned = 0 "
                                 "ORDER BY uav_id, tour_order, delivery_id", (mission_id,))
        return [_row(r) for r in q.fetchall()]

    def count_rows(self, mission_id: str | None = None) -> int:
        if mission_id is None:
            return int(self._db.execute("SELECT COUNT(*) FROM deliveries").fetchone()[0])
        return int(self._db.execute("SELECT COUNT(*) FROM deliveries WHERE mission_id = ? OR assigned = 0",
                                    (mission_id,)).fetchone()[0])

    def page(self, mission_id: str | None, offset: int, limit: int) -> list[LedgerRow]:
        """Rows ``offset .. offset + limit - 1`` in :meth:`rows` order (one page of a paginated query)."""
        where = "" if mission_id is None else "WHERE mission_id = ? OR assigned = 0 "
        args: tuple = () if mission_id is None else (mission_id,)
        q = self._db.execute(f"SELECT {_COLS} FROM deliveries {where}ORDER BY uav_id, tour_order, delivery_id "
                             "LIMIT ? OFFSET ?", args + (int(limit), int(offset)))
        return [_row(r) for r in q.fetchall()]

    def last_seqs(self) -> dict[tuple[str, int], int]:
        """``(delivery_id, uav_id) -> last_event_seq`` of every row."""
        return {(r[0], int(r[1])): int(r[2]) for r in self._db.execute(
            "SELECT delivery_id, uav_id, last_event_seq FROM deliveries").fetchall()}

    def open_holders(self, delivery_id: str) -> set[int]:
        """UAVs whose row of ``delivery_id`` is ``assigned``, ``in_flight`` or ``delivered`` (someone has it)."""
        return {int(r[0]) for r in self._db.execute(
            "SELECT uav_id FROM deliveries WHERE delivery_id = ? AND state IN ('assigned', 'in_flight', 'delivered')",
            (str(delivery_id),)).fetchall()}

    def in_flight_uavs(self) -> set[int]:
        return {int(r[0]) for r in self._db.execute(
            "SELECT DISTINCT uav_id FROM deliveries WHERE state = 'in_flight'").fetchall()}

    def counts(self, mission_id: str | None = None) -> dict[str, int]:
        out = {s: 0 for s in DELIVERY_STATES}
        for r in self.rows(mission_id):
            out[r.state] += 1
        return out

    def events(self, delivery_id: str | None = None) -> list[dict]:
        sql = ("SELECT delivery_id, uav_id, event_seq, source, state, reason, t_s, wall_s, applied FROM events"
               + (" WHERE delivery_id = ?" if delivery_id else "") + " ORDER BY wall_s, delivery_id, event_seq")
        cur = self._db.execute(sql, (delivery_id,) if delivery_id else ())
        keys = ("delivery_id", "uav_id", "event_seq", "source", "state", "reason", "t_s", "wall_s", "applied")
        return [dict(zip(keys, r)) for r in cur.fetchall()]

    def export(self, path: str | Path) -> Path:
        """Write the rows as ``.csv`` or ``.json`` (by suffix; JSON also holds the event history)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        rows = [dataclasses.asdict(r) for r in self.rows()]
        if path.suffix == ".csv":
            with path.open("w", newline="") as fh:
                w = csv.DictWriter(fh, fieldnames=[f.name for f in dataclasses.fields(LedgerRow)])
                w.writeheader()
                w.writerows(rows)
        else:
            path.write_text(json.dumps({"deliveries": rows, "events": self.events()}, indent=1) + "\n")
        return path


_COLS = ("delivery_id, uav_id, mission_id, customer_node, tour_order, state, reason, last_event_seq, assigned, "
         "updated_t_s, updated_wall_s")


def _row(r) -> LedgerRow:
    return LedgerRow(r[0], int(r[1]), r[2], int(r[3]), int(r[4]), r[5], r[6], int(r[7]), bool(r[8]),
                     None if r[9] is None else float(r[9]), float(r[10]))


class _Tx:
    """``BEGIN IMMEDIATE`` ... ``COMMIT`` (``ROLLBACK`` on error) on an autocommit connection."""

    def __init__(self, db: sqlite3.Connection):
        self.db = db

    def __enter__(self):
        self.db.execute("BEGIN IMMEDIATE")
        return self.db

    def __exit__(self, exc_type, exc, tb) -> None:
        self.db.execute("ROLLBACK" if exc_type else "COMMIT")


_HELD: dict[tuple[int, int], str] = {}     # (device, inode) -> holder text, ledgers this process holds
_HELD_LOCK = threading.Lock()


def _holder_text(real: Path, info: dict | None) -> str:
    if not info:
        return "holder unknown (it has not written its 'writer' row yet)"
    return f"pid {info.get('pid')} on host {info.get('host')}, started {info.get('started_utc')}"


def _read_holder(real: Path) -> dict | None:
    """The holder's ``writer`` row, read from the main file without locking or writing (the holder checkpointed
    it there; a hard link has no -wal/-shm of its own name); None if it cannot be read."""
    try:
        db = sqlite3.connect(f"file:{urllib.parse.quote(str(real))}?mode=ro&immutable=1", uri=True, timeout=1.0)
        try:
            row = db.execute("SELECT value FROM meta WHERE key = 'writer'").fetchone()
        finally:
            db.close()
        return json.loads(row[0]) if row else None
    except (sqlite3.Error, ValueError, TypeError):
        return None


def _busy(db_path: Path, real: Path, key: tuple[int, int], holder: str) -> LedgerBusy:
    alias = "" if str(real) == str(db_path) else f" = {real}"
    return LedgerBusy(f"{db_path}: the ledger is in use by another coordinator ({holder}); one writer per ledger "
                      f"file (file{alias}, device {key[0]} inode {key[1]}, any name of it); stop that coordinator "
                      "or give this one another ledger path")


def ledger_holder(path: str | Path) -> str | None:
    """Who holds the ledger file at ``path`` (any name of it), or None if nobody does (or it does not exist)."""
    real = Path(os.path.realpath(path))
    try:
        st = os.stat(real)
    except FileNotFoundError:
        return None
    key = (st.st_dev, st.st_ino)
    with _HELD_LOCK:
        if key in _HELD:
            return _HELD[key]
        fd = os.open(real, os.O_RDONLY)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            return _holder_text(real, _read_holder(real))
        finally:
            os.close(fd)
    return None


def _take_lock(db_path: Path) -> tuple[int, tuple[int, int], Path, dict]:
    """An exclusive, non-blocking ``flock`` on the database file itself: (fd, (device, inode), resolved path,
    the writer's pid/host/start), or :class:`LedgerBusy` naming the holder."""
    real = Path(os.path.realpath(db_path))
    with _HELD_LOCK:
        try:
            st = os.stat(real)
            key = (st.st_dev, st.st_ino)
            if key in _HELD:     # held here: refuse before a second descriptor could drop SQLite's locks
                raise _busy(db_path, real, key, _HELD[key])
        except FileNotFoundError:
            pass
        try:
            fd = os.open(real, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise LedgerError(f"{db_path}: cannot open the ledger file ({exc})") from None
        st = os.fstat(fd)
        key = (st.st_dev, st.st_ino)
        if not stat.S_ISREG(st.st_mode):
            os.close(fd)
            raise LedgerError(f"{db_path}: not a regular file; the ledger is an SQLite file")
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise _busy(db_path, real, key, _holder_text(real, _read_holder(real))) from None
            raise LedgerError(f"{db_path}: cannot lock the ledger ({exc})") from None
        writer = {"pid": os.getpid(), "host": socket.gethostname(),
                  "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        _HELD[key] = _holder_text(real, writer) + ", this process"
    return fd, key, real, writer
