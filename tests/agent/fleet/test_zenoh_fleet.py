"""Loopback integration: real Zenoh sessions on 127.0.0.1 (free ports, multicast scouting off).

A coordinator and fleet clients exchange everything; the coordinator is killed (session closed)
and restarted mid-run; a client process is SIGKILLed; fuzzed payloads hit every topic. Every wait
is bounded; sessions are closed cleanly (warnings are errors).
"""

from __future__ import annotations

import asyncio
import collections
import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
import uuid

import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agent.adapters.zenoh_link import Inbox, FleetLinkStats, Policy, SessionSpec, ZenohLink
from agent.fleet.coordinator import Coordinator, load_mission
from agent.core.scenario import generate_scenario
from agent.core.step import graph_and_windows
from agent.fleet.client import FleetClient, FleetPort
from agent.fleet.config import loopback_config, router_config
from agent.fleet.messages import FleetKeys, RejectReason, UavStatus, decode, encode
from tests.agent.fleet.test_messages import examples

from tests.paths import REPO
FAST = dict(resync_period_s=0.3, ack_retry_period_s=0.2, lost_grace_s=1.0, truck_state_period_s=0.1,
            fleet_wind_period_s=0.2)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_cfg(tmp_path, *, router: bool = False, port: int | None = None):
    fleet = "t" + uuid.uuid4().hex[:8]
    mk = router_config if router else loopback_config
    return mk(port or free_port(), fleet=fleet, ledger_path=tmp_path / "ledger.sqlite", **FAST)


async def until(cond, timeout_s: float, what: str, poll_s: float = 0.02):
    end = time.monotonic() + timeout_s
    while True:
        v = cond()
        if v:
            return v
        if time.monotonic() > end:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(poll_s)


def run(coro, timeout_s: float = 60.0):
    async def bounded():
        return await asyncio.wait_for(coro, timeout_s)
    return asyncio.run(bounded())


def status(fc: FleetClient, t_s: float, phase: str = "idle") -> bool:
    return fc.publish_status(t_s=t_s, ne_m=(10.0 * fc.uav_id, 0.0), alt_rel_m=30.0, energy_rem_wh=90.0 - t_s,
                             margin_wh=5.0, phase=phase, next_node=3, delivery_id=None)


# ------------------------------------------------------------------------------ the bridge alone


def test_inbox_drop_oldest_and_lossless_from_threads():
    async def main():
        loop = asyncio.get_running_loop()
        stats = FleetLinkStats()
        latest = Inbox(loop, "status", 4, stats)
        for i in range(10):
            latest.push(i)
        assert [await latest.get() for _ in range(4)] == [6, 7, 8, 9]
        assert stats.dropped["status"] == 6
        lossless = Inbox(loop, "delivery", None, stats, warn_depth=1000)
        n, k = 5000, 4

        def producer(j):
            for i in range(n):
                lossless.push((j, i))

        threads = [threading.Thread(target=producer, args=(j,)) for j in range(k)]
        for t in threads:
            t.start()
        got = collections.defaultdict(list)
        for _ in range(n * k):
            j, i = await asyncio.wait_for(lossless.get(), 5.0)
            got[j].append(i)
        for t in threads:
            t.join(5.0)
        assert all(got[j] == list(range(n)) for j in range(k))  # nothing lost, per-producer order kept
        assert stats.dropped["delivery"] == 0 and stats.received["delivery"] == n * k
        lossless.close()
        assert [x async for x in lossless] == []  # closed and empty: iteration ends
    run(main(), 30.0)


def test_link_counts_rejections_and_keeps_running(tmp_path):
    async def main():
        port = free_port()
        a = ZenohLink(SessionSpec(listen=(f"tcp/127.0.0.1:{port}",)), name="a")
        b = ZenohLink(SessionSpec(connect=(f"tcp/127.0.0.1:{port}",)), name="b")
        async with a, b:
            inbox = a.subscribe("x/status", lambda k, p: decode(p, UavStatus), topic="status", policy=Policy.LATEST)
            good = encode(examples()[3])
            await until(lambda: b.put("x/status", good, topic="status") and len(inbox), 10.0, "first sample")
            inbox.drain()
            for bad in (b"junk", b"{}", b'{"schema_version": 9}', good.replace(b'"seq":4', b'"seq":-4')):
                b.put("x/status", bad, topic="status", lossless=True)
            last = good.replace(b'"seq":4', b'"seq":5')
            b.put("x/status", last, topic="status", lossless=True)
            while (m := await asyncio.wait_for(inbox.get(), 5.0)).seq != 5:  # earlier good ones may trail in
                assert m == examples()[3]
            assert dict(a.stats.rejected) == {"not_json": 1, "wrong_version": 2, "bad_value": 1}
        assert a.closed and not b.put("x/status", good, topic="status")  # closed link: counted, no raise
        assert b.stats.publish_errors["status"] == 1
    run(main(), 30.0)


# ------------------------------------------------------------------------------ the fleet


def test_fleet_exchanges_everything(tmp_path):
    cfg = make_cfg(tmp_path)
    mission = load_mission(cfg)

    async def main():
        async with Coordinator(cfg, mission) as co, FleetClient(cfg, 0) as c0, FleetClient(cfg, 1) as c1, \
                FleetClient(cfg, 2) as c2:
            clients = [c0, c1, c2]
            assert all(isinstance(fc, FleetPort) for fc in clients)
            for fc in clients:
                got = await fc.wait_assignment(10.0)
                want = [(d, c) for d, u, c, _ in mission.deliveries if u == fc.uav_id]
                assert [(d.delivery_id, d.customer_node) for d in got] == want
                assert fc.customers == [c for _, c in want]
                await fc.wait_coordinator(10.0)
                assert fc.truck_plan.mission_id == mission.mission_id and len(fc.truck_plan.stops) == len(mission.stops)
                assert fc.truck_plan.scenario.seed == cfg.mission.seed
            await until(lambda: all(fc.truck_state is not None for fc in clients), 5.0, "truck state")
            await until(lambda: co.alive == {0, 1, 2}, 5.0, "three liveliness tokens")
            def publish_telemetry():
                for i, fc in enumerate(clients):
                    status(fc, 1.0, "outbound_loaded")
                    fc.publish_wind(t_s=1.0, ne_m=(0.0, 100.0 * i), wind_ne_m_s=(3.0 + i, -1.0), sigma_m_s=0.5,
                                    eps_m_s=1.0, tau_s=0.2)
                    fc.publish_plan(t_s=1.0, path=[0, 4, fc.customers[0]], delivery_id=fc.assignment[0].delivery_id)

            # telemetry is the lossy, periodic channel (drop-oldest inboxes; agents publish it every 0.5 s):
            # publish it as an agent does, periodically, until the coordinator has every UAV's (bounded)
            # At least two rounds: a UAV that publishes twice from one point holds two map observations (its
            # trail keeps its first one), so the fleet wind carries 3 to 6 observations, one UAV's or more each.
            t_end = time.monotonic() + 15.0
            rounds = 0
            while rounds < 2 or not (len(co.status) == 3 and len(co.plans) == 3 and len(co.wind) == 3):
                assert time.monotonic() < t_end, "timed out after 15 s waiting for telemetry"
                publish_telemetry()
                rounds += 1
                await asyncio.sleep(0.5)
            assert co.plans[1].path[-1] == c1.customers[0]

            def newest_by_uav(fw):
                newest = {}
                for o in fw.observations if fw else ():
                    if o.uav_id not in newest or o.t_s >= newest[o.uav_id].t_s:
                        newest[o.uav_id] = o
                return newest
            await until(lambda: all(set(newest_by_uav(fc.fleet_wind)) == {0, 1, 2} for fc in clients), 5.0,
                        "fleet wind with every UAV's observation")
            for fc in clients:
                for i, o in newest_by_uav(fc.fleet_wind).items():
                    assert o.ne_m == (0.0, 100.0 * i) and o.wind_ne_m_s == (3.0 + i, -1.0), o
                assert 3 <= len(fc.fleet_wind.observations) <= 6
            fused = c0.fleet_wind.fused_wind_ne_m_s
            assert 3.0 <= fused[0] <= 5.0 and fused[1] == pytest.approx(-1.0)
            # the fleet wind feeds the agent's per-edge estimate (FleetWindMap in the agent's own clock)
            ref = c0.truck_plan.scenario
            graph, _ = graph_and_windows(generate_scenario(ref.customers, ref.uavs, seed=ref.seed))
            ew = c0.wind_map(t_s=1000.0).edge_wind(graph, 1000.0)
            ew.validate(graph.n_edges)
            mid = 0.5 * (graph.ne_m[graph.src] + graph.ne_m[graph.dst])
            near = np.hypot(mid[:, 0], mid[:, 1] - 100.0) < 1500.0
            assert near.any() and np.all((ew.mean_ne_m_s[near, 0] > 2.9) & (ew.mean_ne_m_s[near, 0] < 5.1))
            assert ew.eps_m_s[near].max() < 10.0  # far better than no data
            assert {o.source for o in c0.wind_map(1000.0, exclude_self=True).observations()} == {"uav1", "uav2"}
            # deliveries: in flight, then delivered / aborted; every event acknowledged
            for fc in clients:
                fc.report_delivery(fc.assignment[0].delivery_id, "in_flight", t_s=2.0)
            assert all([await fc.wait_acked(5.0) for fc in clients])
            c0.report_delivery(c0.assignment[0].delivery_id, "delivered", t_s=3.0)
            c1.report_delivery(c1.assignment[0].delivery_id, "aborted", t_s=3.0, reason="no admissible edge")
            assert await c0.wait_acked(5.0) and await c1.wait_acked(5.0)
            led = co.ledger
            assert led.get(c0.assignment[0].delivery_id, 0).state == "delivered"
            assert led.get(c1.assignment[0].delivery_id, 1).reason == "no admissible edge"
            assert led.get(c2.assignment[0].delivery_id, 2).state == "in_flight"
            # the ledger echo reaches the clients, and the queryable serves the same rows
            await until(lambda: c0.assignment[0].state == "delivered", 5.0, "ledger echo")
            snap = await c2.fetch_ledger(3.0)
            assert snap is not None and {(d.delivery_id, d.state) for d in snap.deliveries} == \
                {(r.delivery_id, r.state) for r in led.rows(mission.mission_id)}
            table = co.table()
            assert [r["phase"] for r in table] == ["outbound_loaded"] * 3 and all(r["alive"] for r in table)
            assert len(co.status_latency_s) >= 3 and max(co.status_latency_s) < 1.0
            for ln in [co.link] + [fc.link for fc in clients]:
                assert not ln.stats.rejected, ln.stats.as_dict()
            assert co.counters["handler_errors"] == 0
    run(main(), 60.0)


def test_coordinator_restart_loses_and_duplicates_nothing(tmp_path):
    cfg = make_cfg(tmp_path)
    mission = load_mission(cfg)
    reported: list[tuple[str, int, int, str]] = []

    def report(fc, k, state, reason=""):
        d = fc.assignment[k].delivery_id
        reported.append((d, fc.uav_id, fc.report_delivery(d, state, reason=reason), state))

    async def main():
        co = await Coordinator(cfg, mission).start()
        clients = [await FleetClient(cfg, i).start() for i in range(3)]
        try:
            for fc in clients:
                await fc.wait_assignment(10.0)
                status(fc, 1.0)
                report(fc, 0, "in_flight")
            assert all([await fc.wait_acked(5.0) for fc in clients])
            epoch_a = co.epoch
            # -- the coordinator dies (session closed) mid-mission
            await co.stop()
            await until(lambda: not any(fc.coordinator_alive for fc in clients), 10.0, "clients see it gone")
            plans = [fc.truck_plan for fc in clients]
            assert all(p is not None for p in plans)  # they keep flying on the last truck plan
            report(clients[0], 0, "delivered")
            report(clients[1], 0, "aborted", "battery margin")
            report(clients[1], 1, "in_flight")
            assert len(clients[0].unacked) == 1 and len(clients[1].unacked) == 2
            await asyncio.sleep(0.5)  # retries go nowhere meanwhile
            c2 = clients.pop()
            await c2.stop()  # this UAV dies while nobody watches: its in-flight row must be marked later
            # -- restart on the same ledger file
            co = await Coordinator(cfg, mission).start()
            assert co.epoch == epoch_a + 1
            await until(lambda: all(fc.coordinator_alive for fc in clients), 10.0, "clients see it back")
            assert all([await fc.wait_acked(10.0) for fc in clients])
            await until(lambda: all(fc.counters["resyncs"] >= 2 for fc in clients), 5.0, "a resync per appearance")
            await until(lambda: all(fc.truck_plan.epoch == co.epoch for fc in clients), 5.0, "the new truck plan")
            await until(lambda: co.ledger.get(c2.assignment[0].delivery_id, 2).state == "aborted", 5.0,
                        "the dead UAV's in-flight delivery marked after the grace period")
            assert co.ledger.get(c2.assignment[0].delivery_id, 2).reason == "uav_lost"
            led = co.ledger
            assert led.get(clients[0].assignment[0].delivery_id, 0).state == "delivered"
            assert led.get(clients[1].assignment[0].delivery_id, 1).state == "aborted"
            assert led.get(clients[1].assignment[1].delivery_id, 1).state == "in_flight"
            # nothing lost, nothing duplicated: each reported event is in the history exactly once
            hist = [(e["delivery_id"], e["uav_id"], e["event_seq"], e["state"]) for e in led.events()
                    if e["source"] == "uav"]
            assert sorted(hist) == sorted(reported)
            assert len(led.rows(mission.mission_id)) == len(mission.deliveries)
            # the live clients carry on: status reaches the new coordinator
            for fc in clients:
                status(fc, 5.0, "return_unloaded")
            await until(lambda: all(co.status.get(fc.uav_id) and co.status[fc.uav_id].t_s == 5.0 for fc in clients),
                        5.0, "statuses after restart")
            assert co.counters["handler_errors"] == 0
            rows_before = co.ledger.rows()
        finally:
            await co.stop()  # first, so the clients' departure below marks nothing
            for fc in clients:
                await fc.stop()
        # a third start on the same file restores exactly the same rows
        co3 = await Coordinator(cfg, mission).start()
        try:
            assert co3.ledger.rows() == rows_before
            assert co3.epoch == epoch_a + 2
        finally:
            await co3.stop()

    run(main(), 90.0)


_CLIENT_SCRIPT = textwrap.dedent("""
    import asyncio, sys
    from agent.fleet.config import loopback_config
    from agent.fleet.client import FleetClient, FleetPort

    async def main(port, fleet, ledger):
        cfg = loopback_config(port, fleet=fleet, ledger_path=ledger, ack_retry_period_s=0.2)
        async with FleetClient(cfg, 2) as fc:
            d = (await fc.wait_assignment(20.0))[0].delivery_id
            fc.report_delivery(d, "in_flight", t_s=1.0)
            ok = await fc.wait_acked(20.0)
            print("READY" if ok else "NOACK", d, flush=True)
            await asyncio.sleep(120.0)

    asyncio.run(main(int(sys.argv[1]), sys.argv[2], sys.argv[3]))
""")


def test_killed_client_has_its_in_flight_deliveries_marked(tmp_path):
    port = free_port()
    cfg = make_cfg(tmp_path, port=port)
    mission = load_mission(cfg)

    async def main():
        async with Coordinator(cfg, mission) as co, FleetClient(cfg, 0) as c0, FleetClient(cfg, 1) as c1:
            env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
            proc = await asyncio.create_subprocess_exec(
                sys.executable, "-c", _CLIENT_SCRIPT, str(port), cfg.fleet.name, str(tmp_path / "unused.sqlite"),
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
            try:
                line = (await asyncio.wait_for(proc.stdout.readline(), 30.0)).decode().split()
                assert line and line[0] == "READY", (line, (await proc.stderr.read()).decode()[-2000:])
                d2 = line[1]
                for fc in (c0, c1):
                    await fc.wait_assignment(10.0)
                    fc.report_delivery(fc.assignment[0].delivery_id, "in_flight")
                assert await c0.wait_acked(5.0) and await c1.wait_acked(5.0)
                assert co.ledger.get(d2, 2).state == "in_flight"
                await until(lambda: co.alive == {0, 1, 2}, 5.0, "three tokens")
                proc.send_signal(signal.SIGKILL)  # no clean close: the OS drops its TCP link
                await asyncio.wait_for(proc.wait(), 10.0)
            finally:
                if proc.returncode is None:
                    proc.kill()
                    await proc.wait()
            await until(lambda: co.ledger.get(d2, 2).state == "aborted", 10.0, "uav 2 marked lost")
            row = co.ledger.get(d2, 2)
            assert row.reason == "uav_lost" and 2 not in co.alive
            assert co.lost_log == [(2, [d2])]
            # the others are unaffected and carry on
            for fc in (c0, c1):
                d = fc.assignment[0].delivery_id
                assert co.ledger.get(d, fc.uav_id).state == "in_flight"
                fc.report_delivery(d, "delivered")
                assert await fc.wait_acked(5.0)
                assert co.ledger.get(d, fc.uav_id).state == "delivered"
            assert co.alive == {0, 1}
    run(main(), 60.0)


def test_router_deployment_shape_and_router_restart(tmp_path):
    """The coordinator's session is the router, agents are clients; clients rejoin a restarted router."""
    cfg = make_cfg(tmp_path, router=True)
    mission = load_mission(cfg)

    async def main():
        co = await Coordinator(cfg, mission).start()
        try:
            async with FleetClient(cfg, 0) as c0, FleetClient(cfg, 1) as c1:
                for fc in (c0, c1):
                    await fc.wait_assignment(10.0)
                    fc.report_delivery(fc.assignment[0].delivery_id, "in_flight")
                    status(fc, 1.0)
                assert await c0.wait_acked(5.0) and await c1.wait_acked(5.0)
                await until(lambda: len(co.status) == 2, 5.0, "statuses via the router")
                await co.stop()
                await until(lambda: not c0.coordinator_alive, 10.0, "router gone")
                c0.report_delivery(c0.assignment[0].delivery_id, "delivered")
                co = await Coordinator(cfg, mission).start()
                assert await c0.wait_acked(15.0)
                assert co.ledger.get(c0.assignment[0].delivery_id, 0).state == "delivered"
                assert co.ledger.get(c1.assignment[0].delivery_id, 1).state == "in_flight"
        finally:
            await co.stop()
    run(main(), 60.0)


# ------------------------------------------------------------------------------ fuzz


class FleetThread:
    """A coordinator and two clients on an asyncio loop in a background thread (for sync fuzzing)."""

    def __init__(self, cfg, mission):
        self.cfg, self.mission = cfg, mission
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)

    def call(self, coro, timeout_s: float = 30.0):
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout_s)

    def __enter__(self):
        self.thread.start()

        async def up():
            self.co = await Coordinator(self.cfg, self.mission).start()
            self.clients = [await FleetClient(self.cfg, i).start() for i in range(2)]
            for fc in self.clients:
                await fc.wait_assignment(10.0)
        self.call(up())
        return self

    def __exit__(self, *exc):
        async def down():
            for fc in self.clients:
                await fc.stop()
            await self.co.stop()
        try:
            self.call(down())
        finally:
            self.loop.call_soon_threadsafe(self.loop.stop)
            self.thread.join(10.0)
            self.loop.close()


@pytest.fixture(scope="module")
def fuzz_fleet(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fuzz")
    cfg = make_cfg(tmp)
    with FleetThread(cfg, load_mission(cfg)) as fleet:
        conf = SessionSpec(connect=cfg.network.agent_connect).to_zenoh_config()
        with zenoh.open(conf) as raw:
            fleet.raw = raw
            fleet.pubs = {}
            fleet.sent = collections.Counter()
            yield fleet


COORD_TOPICS = ["status", "wind", "plan", "delivery"]
AGENT_TOPICS = ["truck_state", "truck_plan", "assignments", "fleet_wind", "ack"]
_jsonv = st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=10),
                      lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=6), c, max_size=3),
                      max_leaves=8)


@st.composite
def payloads(draw):
    kind = draw(st.sampled_from(["bytes", "json", "mutated", "version"]))
    if kind == "bytes":
        return draw(st.binary(max_size=120))
    if kind == "json":
        return json.dumps(draw(_jsonv)).encode()
    obj = json.loads(encode(draw(st.sampled_from(examples()))))
    if kind == "version":
        obj["schema_version"] = draw(st.sampled_from([0, 1, 3, "2", None, 2.0001]))
        return json.dumps(obj).encode()
    key = draw(st.sampled_from(sorted(obj)))
    obj[key] = draw(_jsonv)
    return json.dumps(obj).encode()


FUZZ_N, FUZZ_SOAK_N = 1500, 2500      # default, and the soak size on top (500 missed bad_value once in a directory run)
_FUZZ = dict(derandomize=True, database=None, deadline=None,
             suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


@settings(max_examples=FUZZ_N, **_FUZZ)
@given(topic=st.sampled_from(COORD_TOPICS + AGENT_TOPICS), uav=st.sampled_from(["0", "1", "7", "x"]),
       payload=payloads())
def test_fuzzed_payloads_on_every_topic(fuzz_fleet, topic, uav, payload):
    _fuzz_one(fuzz_fleet, topic, uav, payload)


@pytest.mark.soak
@settings(max_examples=FUZZ_SOAK_N, **_FUZZ)
@given(topic=st.sampled_from(COORD_TOPICS + AGENT_TOPICS), uav=st.sampled_from(["0", "1", "7", "x"]),
       payload=payloads())
def test_fuzzed_payloads_on_every_topic_soak(fuzz_fleet, topic, uav, payload):
    _fuzz_one(fuzz_fleet, topic, uav, payload)


def _fuzz_one(f, topic, uav, payload):
    k = FleetKeys(f.cfg.fleet.name)
    if topic in COORD_TOPICS:
        key = f"{k.root}/uav/{uav}/{topic}"
    elif topic == "ack":
        key = f"{k.root}/uav/{uav}/ack"
    else:
        key = {"truck_state": k.truck_state, "truck_plan": k.truck_plan, "assignments": k.uav(0, "assignments"),
               "fleet_wind": k.fleet_wind}[topic]
    pub = f.pubs.get(key)
    if pub is None:  # BLOCK: nothing is dropped on the way, so the accounting below is exact
        # agents only link to the coordinator (peers do not relay), so agent-bound junk comes from its session
        src = f.raw if topic in COORD_TOPICS else f.co.link.session
        pub = f.pubs[key] = src.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    pub.put(payload)
    f.sent[topic] += 1


def test_fuzz_accounting_and_everyone_still_works(fuzz_fleet):
    """Runs after the fuzz test (file order): every fuzzed sample reached the coordinator and was
    either accepted or rejected with a reason; no task died; a normal exchange still works."""
    f = fuzz_fleet
    assert sum(f.sent.values()) >= 0.8 * FUZZ_N
    st_ = f.co.link.stats

    def accounted():
        return all(st_.received[t] + sum(n for (tt, _), n in st_.rejected_by_topic.items() if tt == t) == f.sent[t]
                   for t in COORD_TOPICS)
    f.call(until(accounted, 20.0, "every fuzzed sample accounted for"))
    for t in COORD_TOPICS:
        assert sum(n for (tt, _), n in st_.rejected_by_topic.items() if tt == t) > 0, t
    reasons = set(st_.rejected)
    assert {RejectReason.NOT_JSON.value, RejectReason.WRONG_VERSION.value, RejectReason.BAD_VALUE.value,
            RejectReason.KEY_MISMATCH.value} <= reasons, reasons
    for fc in f.clients:
        assert sum(fc.link.stats.rejected.values()) > 0
    # junk liveliness tokens and a junk ledger query are counted / answered, never fatal
    k = FleetKeys(f.cfg.fleet.name)
    toks = [f.raw.liveliness().declare_token(f"{k.root}/alive/uav/{x}") for x in ("abc", "99", "0x1")]
    replies = list(f.raw.get(k.ledger, payload=b"\xff garbage", timeout=3.0))
    assert replies and replies[0].ok is not None
    f.call(until(lambda: f.co.counters["bad_liveliness_key"] >= 2, 5.0, "bad liveliness keys counted"))
    for t in toks:
        t.undeclare()
    for task in f.co._tasks + [t for fc in f.clients for t in fc._tasks]:
        assert not task.done() or (task.get_name() == "coordinator-grace" and task.exception() is None), task
    assert f.co.counters["handler_errors"] == 0

    async def still_works():
        c0 = f.clients[0]
        await until(lambda: c0.assignments and c0.assignments.mission_id == f.mission.mission_id
                    and c0.assignment, 5.0, "a genuine assignment again")
        d = f.mission.for_uav(0)[0][0]
        c0.report_delivery(d, "in_flight")
        assert await c0.wait_acked(5.0)
        status(c0, 42.0)
        await until(lambda: f.co.status.get(0) and f.co.status[0].t_s == 42.0, 5.0, "status after the fuzz")
        assert f.co.ledger.get(d, 0).state == "in_flight"
    f.call(still_works())


def test_coordinator_cli_serves_a_scenario_file(tmp_path, capsys):
    from agent.cli.coordinator import main

    port = free_port()
    sc = tmp_path / "scenario.json"
    sc.write_text(json.dumps({"customers": 10, "uavs": 2, "seed": 3, "mission_id": "cli-1"}))
    ledger = tmp_path / "cli.sqlite"
    rc: list[int] = []
    th = threading.Thread(target=lambda: rc.append(main([
        "--scenario", str(sc), "--ledger", str(ledger), "--listen", f"tcp/127.0.0.1:{port}", "--insecure",
        "--duration-s", "6", "--table-period-s", "1", "--json", str(tmp_path / "summary.json")])))
    th.start()
    try:
        cfg = loopback_config(port, fleet="ewr", ledger_path=tmp_path / "unused.sqlite", ack_retry_period_s=0.2)

        async def client():
            async with FleetClient(cfg, 1) as fc:
                got = await fc.wait_assignment(10.0)
                assert got and all(d.delivery_id.startswith("cli-1:c") for d in got)
                status(fc, 1.0, "outbound_loaded")
                fc.report_delivery(got[0].delivery_id, "in_flight")
                assert await fc.wait_acked(5.0)
                await asyncio.sleep(1.2)  # one status table with this UAV in it
        run(client(), 20.0)
    finally:
        th.join(30.0)
    assert rc == [0]
    out = capsys.readouterr().out
    assert "mission cli-1" in out and "outbound_loaded" in out
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["ledger"]["in_flight"] == 0 and summary["ledger"]["aborted"] == 1  # the client left: marked
    assert summary["counters"]["events_applied"] == 1
