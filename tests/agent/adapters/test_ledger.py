"""The SQLite delivery ledger: idempotent upserts, terminal states, uav_lost marks, restart, WAL, only
assigned deliveries written, bounded sequence steps, one writer per file, pages."""

from __future__ import annotations

import os
import random
import shutil
import socket
import sqlite3
import subprocess
import sys

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.fleet.messages import EVENT_STATES, TERMINAL_STATES, DeliveryEvent
from agent.adapters.ledger import Ledger, LedgerBusy, LedgerError, transition

MISSION = "m-1"
ASSIGN = [("m-1:c1", 0, 1, 0), ("m-1:c2", 0, 2, 1), ("m-1:c3", 1, 3, 0)]


def ev(did: str, uav: int, seq: int, state: str, reason: str = "") -> DeliveryEvent:
    return DeliveryEvent(did, uav, seq, state, float(min(seq, 10 ** 6)), reason, 1.7e9)


@pytest.fixture
def ledger(tmp_path):
    with Ledger(tmp_path / "ledger.sqlite") as led:
        led.assign(MISSION, ASSIGN)
        yield led


def test_wal_and_assigned_rows(ledger):
    assert ledger.journal_mode.lower() == "wal"
    assert ledger.counts(MISSION) == {"assigned": 3, "in_flight": 0, "delivered": 0, "aborted": 0, "failed": 0}
    assert ledger.assign(MISSION, ASSIGN) == 0  # idempotent
    assert [r.delivery_id for r in ledger.rows(MISSION)] == ["m-1:c1", "m-1:c2", "m-1:c3"]


def test_events_apply_in_order_and_duplicates_change_nothing(ledger):
    r = ledger.apply_event(ev("m-1:c1", 0, 1, "in_flight"))
    assert (r.applied, r.duplicate, r.state) == (True, False, "in_flight")
    before = ledger.get("m-1:c1", 0)
    r = ledger.apply_event(ev("m-1:c1", 0, 1, "in_flight"))
    assert r.duplicate and not r.applied and ledger.get("m-1:c1", 0) == before
    # the same key with another body is still the same event: first one wins
    r = ledger.apply_event(ev("m-1:c1", 0, 1, "delivered"))
    assert r.duplicate and ledger.get("m-1:c1", 0).state == "in_flight"
    r = ledger.apply_event(ev("m-1:c1", 0, 3, "delivered"))
    assert r.applied and ledger.get("m-1:c1", 0).state == "delivered"
    # late (reordered) event: recorded, state unchanged
    r = ledger.apply_event(ev("m-1:c1", 0, 2, "aborted"))
    assert not r.applied and not r.duplicate and r.note == "stale" and r.state == "delivered"
    # terminal: a later event is recorded but delivered stays delivered
    r = ledger.apply_event(ev("m-1:c1", 0, 4, "failed"))
    assert r.note == "after_terminal" and ledger.get("m-1:c1", 0).state == "delivered"
    assert ledger.get("m-1:c1", 0).last_event_seq == 4
    assert len(ledger.events("m-1:c1")) == 4  # 1, 3, 2, 4: each key once


def test_only_assigned_deliveries_of_their_uav_are_written(ledger):
    """Another UAV's delivery, an invented customer or UAV: refused, nothing stored."""
    before_rows, before_events = ledger.rows(), ledger.events()
    for bad in (ev("m-1:c3", 0, 1, "failed"),      # UAV 1's delivery, claimed by UAV 0
                ev("m-1:c999", 0, 1, "delivered"),  # no such customer
                ev("m-1:c1", 42, 1, "delivered")):  # no such UAV
        r = ledger.apply_event(bad)
        assert (r.applied, r.duplicate, r.note) == (False, False, "unassigned")
    assert ledger.rows() == before_rows and ledger.events() == before_events
    assert ledger.get("m-1:c1", 42) is None and ledger.counters["unassigned"] == 3


def test_a_sequence_jump_beyond_the_step_is_refused(tmp_path):
    with Ledger(tmp_path / "l.sqlite", max_seq_step=1000) as led:
        led.assign(MISSION, ASSIGN)
        r = led.apply_event(ev("m-1:c1", 0, 10 ** 15, "delivered"))
        assert (r.applied, r.note, r.state, r.last_event_seq) == (False, "seq_out_of_range", "assigned", 0)
        assert led.get("m-1:c1", 0).state == "assigned" and led.events() == []
        assert led.apply_event(ev("m-1:c1", 0, 1000, "in_flight")).applied       # exactly the step: fine
        assert led.apply_event(ev("m-1:c1", 0, 2001, "delivered")).note == "seq_out_of_range"
        r = led.apply_event(ev("m-1:c1", 0, 1001, "delivered"))                   # the real UAV goes on
        assert r.applied and led.get("m-1:c1", 0).state == "delivered"
        assert led.counters["seq_out_of_range"] == 2
    with pytest.raises(LedgerError, match="max_seq_step"):
        Ledger(tmp_path / "m.sqlite", max_seq_step=0)


def test_one_writer_per_ledger_file(tmp_path):
    path = tmp_path / "l.sqlite"
    led = Ledger(path)
    try:
        with pytest.raises(LedgerBusy, match=rf"in use by another coordinator \(pid {os.getpid()} on host "):
            Ledger(path)
        # another process too, with a clear message
        code = ("import sys; from agent.adapters.ledger import Ledger, LedgerBusy\n"
                "try:\n    Ledger(sys.argv[1])\nexcept LedgerBusy as e:\n    print(e); sys.exit(3)\n")
        p = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, timeout=60)
        assert p.returncode == 3 and "in use by another coordinator" in p.stdout, p.stdout + p.stderr
    finally:
        led.close()
    Ledger(path).close()  # released on close: the next writer gets it
    # a writer killed -9 releases it too (the kernel drops the flock with the process)
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time; from agent.adapters.ledger import Ledger; "
                               "Ledger(sys.argv[1]); print('held', flush=True); time.sleep(60)", str(path)],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(LedgerBusy):
            Ledger(path)
    finally:
        holder.kill()
        holder.wait(10)
        holder.stdout.close()
    Ledger(path).close()


def _aliases(tmp_path, path):
    """Other names of the same file: a symlink, a hard link, a '..' path, a relative path."""
    (tmp_path / "elsewhere").mkdir()
    sym = tmp_path / "elsewhere" / "sym.sqlite"
    sym.symlink_to(path)
    hard = tmp_path / "elsewhere" / "hard.sqlite"
    os.link(path, hard)
    dotdot = tmp_path / "elsewhere" / ".." / path.name
    rel = os.path.relpath(path)
    return {"symlink": sym, "hardlink": hard, "dotdot": dotdot, "relative": rel}


def test_one_writer_per_ledger_file_whatever_its_name(tmp_path):
    """The attack: a second writer opens the ledger through another name of the same file. Each is refused,
    in another process and in this one, with the holder's pid, host and start time, and nothing was written."""
    path = tmp_path / "l.sqlite"
    led = Ledger(path)
    led.assign("m", [("m:c1", 0, 1, 0)])
    try:
        code = ("import sys; from agent.adapters.ledger import Ledger, LedgerBusy\n"
                "try:\n    Ledger(sys.argv[1])\nexcept LedgerBusy as e:\n    print(e); sys.exit(3)\n"
                "print('took the lock'); sys.exit(0)\n")
        for how, alias in _aliases(tmp_path, path).items():
            p = subprocess.run([sys.executable, "-c", code, str(alias)], capture_output=True, text=True, timeout=60)
            assert p.returncode == 3, (how, p.stdout + p.stderr)
            started = led.writer["started_utc"]
            assert f"pid {os.getpid()} on host {socket.gethostname()}, started {started}" in p.stdout, (how, p.stdout)
            assert f"inode {path.stat().st_ino}" in p.stdout
            with pytest.raises(LedgerBusy, match=f"pid {os.getpid()} .*this process"):
                Ledger(alias)
        assert [r.delivery_id for r in led.rows()] == ["m:c1"]   # the holder is intact and still writes
        led.assign("m", [("m:c2", 0, 2, 1)])
    finally:
        led.close()
    with Ledger(tmp_path / "elsewhere" / "hard.sqlite") as again:   # released: any name of it takes it now
        assert len(again.rows()) == 2


@pytest.mark.skipif(os.geteuid() != 0 or not shutil.which("mount"), reason="a bind mount needs root")
def test_one_writer_through_a_bind_mount(tmp_path):
    src, dst = tmp_path / "src", tmp_path / "dst"
    src.mkdir()
    dst.mkdir()
    if subprocess.run(["mount", "--bind", str(src), str(dst)], capture_output=True).returncode != 0:
        pytest.skip("mount --bind is not permitted here")
    try:
        with Ledger(src / "l.sqlite"):
            with pytest.raises(LedgerBusy, match="in use by another coordinator"):
                Ledger(dst / "l.sqlite")
    finally:
        subprocess.run(["umount", str(dst)], capture_output=True)


def test_pages_cover_every_row_once(tmp_path):
    with Ledger(tmp_path / "l.sqlite") as led:
        led.assign("big", [(f"big:c{i}", i % 7, i, i // 7) for i in range(1234)])
        assert led.count_rows("big") == 1234
        got = [r for off in range(0, 1234, 100) for r in led.page("big", off, 100)]
        assert [(r.delivery_id, r.uav_id) for r in got] == [(r.delivery_id, r.uav_id) for r in led.rows("big")]
        assert led.page("big", 1234, 100) == []


def test_uav_lost_marks_only_in_flight_and_is_idempotent(ledger):
    ledger.apply_event(ev("m-1:c1", 0, 1, "in_flight"))
    ledger.apply_event(ev("m-1:c3", 1, 1, "in_flight"))
    assert ledger.mark_uav_lost(0) == ["m-1:c1"]
    row = ledger.get("m-1:c1", 0)
    assert (row.state, row.reason, row.last_event_seq) == ("aborted", "uav_lost", 1)
    assert ledger.get("m-1:c2", 0).state == "assigned"
    assert ledger.get("m-1:c3", 1).state == "in_flight"  # other UAVs unaffected
    assert ledger.mark_uav_lost(0) == []
    # the UAV was only partitioned: its next event (higher seq) restores the truth
    r = ledger.apply_event(ev("m-1:c1", 0, 2, "delivered"))
    assert r.applied and ledger.get("m-1:c1", 0).state == "delivered"
    srcs = [(e["source"], e["state"]) for e in ledger.events("m-1:c1")]
    assert srcs == [("uav", "in_flight"), ("coordinator", "aborted"), ("uav", "delivered")]


def test_restart_restores_everything(tmp_path):
    path = tmp_path / "l.sqlite"
    led = Ledger(path)
    assert led.bump_epoch() == 1
    led.assign(MISSION, ASSIGN)
    t0 = led.mission_start_wall(MISSION, 100.0)
    led.apply_event(ev("m-1:c1", 0, 1, "in_flight"))
    led.apply_event(ev("m-1:c3", 1, 7, "delivered"))
    rows = led.rows()
    led.close()
    led = Ledger(path)
    try:
        assert led.bump_epoch() == 2
        assert led.assign(MISSION, ASSIGN) == 0
        assert led.rows() == rows
        assert led.mission_start_wall(MISSION, 999.0) == t0 == 100.0
        assert led.apply_event(ev("m-1:c3", 1, 7, "delivered")).duplicate
        assert led.rows() == rows
    finally:
        led.close()


def test_committed_rows_survive_an_unclosed_connection(tmp_path):
    """A crash (no close) loses nothing committed: another connection reads every row."""
    path = tmp_path / "l.sqlite"
    led = Ledger(path)
    led.assign(MISSION, ASSIGN)
    led.apply_event(ev("m-1:c2", 0, 1, "in_flight"))
    other = sqlite3.connect(str(path))
    try:
        assert other.execute("SELECT state FROM deliveries WHERE delivery_id = 'm-1:c2'").fetchone() == ("in_flight",)
    finally:
        other.close()
        led.close()


def test_bad_file_is_a_clear_error(tmp_path):
    p = tmp_path / "not.sqlite"
    p.write_bytes(b"this is not a database" * 100)
    with pytest.raises(LedgerError, match="cannot open the delivery ledger"):
        Ledger(p)


def test_transition_table():
    assert transition("assigned", 0, "in_flight", 1) == ("in_flight", 1, True, "")
    assert transition("in_flight", 5, "delivered", 5) == ("in_flight", 5, False, "stale")
    assert transition("aborted", 2, "in_flight", 3) == ("in_flight", 3, True, "")  # re-attempt
    for term in TERMINAL_STATES:
        assert transition(term, 2, "in_flight", 3) == (term, 3, False, "after_terminal")
    with pytest.raises(LedgerError):
        transition("lost", 0, "in_flight", 1)


def _reference(events: list[tuple[str, int, int, str]]) -> dict:
    """Plain model: unique keys (first body wins), each applied in arrival order by the rule."""
    state = {(d, u): ("assigned", 0) for d, u, _, _ in ASSIGN}
    seen = set()
    for did, uav, seq, st_ in events:
        if (did, uav, seq) in seen:
            continue
        seen.add((did, uav, seq))
        cur, last = state.get((did, uav), (None, 0))
        if cur is None:
            state[(did, uav)] = (st_, seq)
            continue
        new, nseq, _, _ = transition(cur, last, st_, seq)
        state[(did, uav)] = (new, nseq)
    return state


@settings(max_examples=60, derandomize=True, database=None, deadline=None)
@given(st.lists(st.tuples(st.sampled_from([("m-1:c1", 0), ("m-1:c2", 0), ("m-1:c3", 1)]),
                          st.integers(1, 6), st.sampled_from(EVENT_STATES)), max_size=25),
       st.integers(0, 2 ** 32 - 1), st.integers(0, 25))
def test_replays_duplicates_and_restarts_never_change_the_outcome(tmp_path_factory, evs, seed, restart_at):
    """Any event stream, with duplicates and a restart anywhere, ends in the reference state;
    replaying the whole stream (shuffled) afterwards changes nothing."""
    flat = [(d, u, s, x) for (d, u), s, x in evs]
    rng = random.Random(seed)
    stream = flat + [rng.choice(flat) for _ in range(len(flat) // 2)] if flat else []
    path = tmp_path_factory.mktemp("prop") / "l.sqlite"
    led = Ledger(path)
    led.assign(MISSION, ASSIGN)
    try:
        for i, (d, u, s, x) in enumerate(stream):
            if i == restart_at:
                led.close()
                led = Ledger(path)
            led.apply_event(ev(d, u, s, x))
        want = _reference(stream)
        got = {(r.delivery_id, r.uav_id): (r.state, r.last_event_seq) for r in led.rows()}
        assert got == want
        n_events = len(led.events())
        assert n_events == len({(d, u, s) for d, u, s, _ in stream})
        replay = list(stream)
        rng.shuffle(replay)
        for d, u, s, x in replay:
            assert led.apply_event(ev(d, u, s, x)).duplicate
        assert {(r.delivery_id, r.uav_id): (r.state, r.last_event_seq) for r in led.rows()} == want
        assert len(led.events()) == n_events
    finally:
        led.close()


def test_export(ledger, tmp_path):
    ledger.apply_event(ev("m-1:c1", 0, 1, "in_flight"))
    csv_p = ledger.export(tmp_path / "out" / "ledger.csv")
    assert csv_p.read_text().splitlines()[0].startswith("delivery_id,uav_id,mission_id")
    js = ledger.export(tmp_path / "out" / "ledger.json").read_text()
    assert '"events"' in js and "m-1:c1" in js
