"""``ewr bench fleet [--uavs 12] [--hz 5] [--duration-s 10] [--json PATH]``: the fleet layer under load.

``ewr bench fleet --attack [--flood N]``: an anonymous Zenoh peer against ``ewr coordinator`` (its own
process, plain loopback tcp, the shipped config): the issue-13 forgeries (a delivered mark with
event_seq 10^15, another UAV's delivery marked failed, rows for customer c999 and UAV 42, a UAV-42
liveliness token), then a flood of N valid-looking delivery events for invented customers while a
second peer queries the ledger every 0.1 s. Figures: forgeries stored vs refused (the last one uses the
owner's own key and id: on plain tcp only TLS + the fleet ACL can refuse it), the coordinator's
peak RSS growth, ledger query latency during the flood, deliveries in the ledger afterwards.
It drives only the CLI and raw zenoh, so the same code measures an older checkout (``--repo``).

The paper's largest fleet (12 UAVs) on this machine: a coordinator (in this process) and one fleet
client per UAV, each its own OS process with its own Zenoh session, peers on 127.0.0.1 (multicast
scouting off). Every client publishes its status at ``--hz`` plus a wind estimate and a plan at
1 Hz for ``--duration-s`` after a common start instant (phases spread over the period, or
``--aligned``: all at once, the worst-case burst), while the coordinator publishes the truck
state, plan, assignments and fleet wind as in a mission. Figures:

- status latency agent -> coordinator: from the agent's ``sent_wall_s`` stamp (taken before JSON
  encoding) to the coordinator's asyncio consumer handling the decoded message (so it includes
  encoding, Zenoh, the callback-to-asyncio bridge and decoding); p50, p99, max (one host, one clock);
- CPU per agent: the client process's CPU time (all threads, Zenoh's included) over the wall time
  of the publishing window; and the coordinator process's the same way;
- reference measured in the same run: raw zenoh-python put -> subscriber callback latency between
  two sessions in one process at the same aggregate rate (no JSON, no asyncio), and the ratio.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pct(xs: list[float], q: float) -> float:
    if not xs:
        return float("nan")
    xs = sorted(xs)
    k = min(len(xs) - 1, max(0, int(round(q / 100.0 * (len(xs) - 1)))))
    return xs[k]


# ------------------------------------------------------------------------------ one client process


async def _client(port: int, fleet: str, uav: int, hz: float, start_at: float, duration_s: float,
                  phase: float, pki_dir: str = "") -> dict:
    from agent.fleet.client import FleetClient
    from agent.fleet.config import loopback_config, tls_config

    cfg = tls_config(port, pki_dir, fleet=fleet) if pki_dir else loopback_config(port, fleet=fleet)
    async with FleetClient(cfg, uav) as fc:
        await fc.wait_assignment(30.0)
        period = 1.0 / hz
        await asyncio.sleep(max(0.0, start_at - time.time()))
        if phase > 0.0:  # real agents are not synchronized: spread their publications over the period
            await asyncio.sleep(phase * period)
        cpu0, wall0 = time.process_time(), time.time()
        n, k = 0, 0
        next_t = time.monotonic()
        end = wall0 + duration_s
        while time.time() < end:
            t_s = time.time() - start_at
            fc.publish_status(t_s=t_s, ne_m=(100.0 * uav, 10.0 * n % 500), alt_rel_m=30.0,
                              energy_rem_wh=90.0 - 0.01 * n, margin_wh=5.0, phase="outbound_loaded",
                              next_node=3, delivery_id=None)
            n += 1
            if n % max(1, int(round(hz))) == 0:  # 1 Hz: wind estimate and plan
                fc.publish_wind(t_s=t_s, ne_m=(100.0 * uav, 0.0), wind_ne_m_s=(4.0, -1.0), sigma_m_s=0.5,
                                eps_m_s=1.2, tau_s=0.3)
                fc.publish_plan(t_s=t_s, path=[0, 3, 5], delivery_id=None)
                k += 1
            next_t += period
            await asyncio.sleep(max(0.0, next_t - time.monotonic()))
        cpu, wall = time.process_time() - cpu0, time.time() - wall0
        return {"uav": uav, "status_sent": n, "wind_plan_sent": k, "cpu_s": cpu, "wall_s": wall,
                "cpu_frac": cpu / wall, "rejected": dict(fc.link.stats.rejected)}


def _client_main(argv: list[str]) -> int:
    port, fleet, uav, hz, start_at, dur, phase, pki_dir = argv
    res = asyncio.run(_client(int(port), fleet, int(uav), float(hz), float(start_at), float(dur), float(phase),
                              pki_dir))
    print(json.dumps(res), flush=True)
    return 0


# ------------------------------------------------------------------------------ reference


def raw_reference(rate_hz: float, duration_s: float) -> list[float]:
    """Raw zenoh-python put -> callback latency (s) between two loopback peers in one process."""
    import zenoh

    from agent.adapters.zenoh_link import SessionSpec

    port = _free_port()
    lat: list[float] = []
    lock = threading.Lock()

    def on_sample(sample) -> None:
        t = time.time()
        sent = float(bytes(sample.payload))
        with lock:
            lat.append(t - sent)

    a = zenoh.open(SessionSpec(listen=(f"tcp/127.0.0.1:{port}",)).to_zenoh_config())
    b = zenoh.open(SessionSpec(connect=(f"tcp/127.0.0.1:{port}",)).to_zenoh_config())
    try:
        sub = a.declare_subscriber("bench/raw", on_sample)
        pub = b.declare_publisher("bench/raw", express=True)
        t_end = time.time() + 5.0
        while not lat and time.time() < t_end:  # wait for the link
            pub.put(repr(time.time()).encode())
            time.sleep(0.02)
        with lock:
            lat.clear()
        period = 1.0 / rate_hz
        nxt = time.monotonic()
        end = time.time() + duration_s
        while time.time() < end:
            pub.put(repr(time.time()).encode())
            nxt += period
            time.sleep(max(0.0, nxt - time.monotonic()))
        time.sleep(0.2)
        sub.undeclare()
        pub.undeclare()
    finally:
        b.close()
        a.close()
    return list(lat)


# ------------------------------------------------------------------------------ the bench


async def run_bench(uavs: int, hz: float, duration_s: float, aligned: bool = False, tls: bool = False) -> dict:
    from agent.fleet.coordinator import Coordinator, load_mission
    from agent.fleet.config import MissionParams, loopback_config, tls_config
    from agent.fleet.security import generate_fleet_pki

    port = _free_port()
    fleet = "bench" + uuid.uuid4().hex[:6]
    with tempfile.TemporaryDirectory() as tmp:
        pki_dir = ""
        if tls:  # mutual TLS + user/password + the fleet ACL, as configs/fleet_secure.toml
            pki_dir = str(generate_fleet_pki(Path(tmp) / "pki", uavs).out_dir)
            cfg = tls_config(port, pki_dir, fleet=fleet, ledger_path=Path(tmp) / "ledger.sqlite")
        else:
            cfg = loopback_config(port, fleet=fleet, ledger_path=Path(tmp) / "ledger.sqlite")
        cfg = dataclasses.replace(cfg, mission=MissionParams(customers=max(24, 2 * uavs), uavs=uavs, seed=0))
        mission = load_mission(cfg)
        env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        async with Coordinator(cfg, mission) as co:
            start_at = time.time() + 3.0 + 0.15 * uavs
            procs = [await asyncio.create_subprocess_exec(
                sys.executable, "-m", "bench.fleet", "--_client", str(port), fleet, str(i), str(hz),
                repr(start_at), str(duration_s), "0" if aligned else repr(i / uavs), pki_dir, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=str(REPO),
                env=env) for i in range(uavs)]
            try:
                await asyncio.sleep(max(0.0, start_at - time.time()))
                co.status_latency_s.clear()
                cpu0, wall0 = time.process_time(), time.time()
                await asyncio.sleep(duration_s / 2)
                alive = sorted(co.alive)  # mid-window: every agent should be present
                await asyncio.sleep(duration_s / 2)
                cpu_co, wall_co = time.process_time() - cpu0, time.time() - wall0
                lat = list(co.status_latency_s)
                outs = await asyncio.wait_for(asyncio.gather(*(p.communicate() for p in procs)), 60.0)
            finally:
                for p in procs:
                    if p.returncode is None:
                        p.kill()
                        await p.wait()
            clients = []
            for i, (out, err) in enumerate(outs):
                line = out.decode().strip().splitlines()
                if procs[i].returncode != 0 or not line:
                    raise RuntimeError(f"bench client {i} failed (rc {procs[i].returncode}): "
                                       f"{err.decode()[-1500:]}")
                clients.append(json.loads(line[-1]))
            rejected = dict(co.link.stats.rejected)
            dropped = dict(co.link.stats.dropped)
    sent = sum(c["status_sent"] for c in clients)
    ref = raw_reference(uavs * hz, min(duration_s, 5.0))
    cpu = [c["cpu_frac"] for c in clients]
    res = {
        "uavs": uavs, "status_hz": hz, "duration_s": duration_s, "aligned": aligned, "tls": tls,
        "host_cpus": os.cpu_count(),
        "status_sent": sent, "status_received": len(lat),
        "latency_ms": {"p50": 1e3 * _pct(lat, 50), "p99": 1e3 * _pct(lat, 99), "max": 1e3 * max(lat, default=0.0),
                       "mean": 1e3 * statistics.fmean(lat) if lat else float("nan")},
        "cpu_per_agent": {"mean": statistics.fmean(cpu), "max": max(cpu), "min": min(cpu)},
        "cpu_coordinator": cpu_co / wall_co,
        "reference_raw_zenoh_latency_ms": {"p50": 1e3 * _pct(ref, 50), "p99": 1e3 * _pct(ref, 99),
                                           "samples": len(ref)},
        "alive_mid_window": alive, "coordinator_rejected": rejected, "coordinator_dropped": dropped,
        "clients": clients,
    }
    r50 = res["reference_raw_zenoh_latency_ms"]["p50"]
    res["latency_p50_over_raw"] = res["latency_ms"]["p50"] / r50 if r50 > 0 else float("nan")
    return res


# ------------------------------------------------------------------------------ attack / flood


def _rss_kb(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def _ledger_rows(path: Path) -> dict:
    import sqlite3

    db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        rows = db.execute("SELECT delivery_id, uav_id, state, last_event_seq FROM deliveries").fetchall()
    finally:
        db.close()
    return {(d, u): (st, seq) for d, u, st, seq in rows}


def run_attack(flood: int = 10_000, *, repo: Path = REPO, flood_s: float = 10.0) -> dict:
    """Forgeries and a flood from an anonymous peer against ``ewr coordinator`` (see the module docstring)."""
    import zenoh

    port = _free_port()
    ep = f"tcp/127.0.0.1:{port}"
    tmp = Path(tempfile.mkdtemp(prefix="ewr-attack-"))
    led_path = tmp / "ledger.sqlite"
    env = dict(os.environ, PYTHONPATH=str(repo))
    # --insecure: the anonymous peer needs the plain fleet to get in at all (the default refuses it: TLS)
    co = subprocess.Popen([sys.executable, "-m", "agent.cli.main", "coordinator", "--insecure", "--listen", ep,
                           "--ledger", str(led_path), "--table-period-s", "0", "--json", str(tmp / "summary.json")],
                          cwd=str(repo), env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sessions = []
    try:
        line = co.stdout.readline()
        if not line.startswith("coordinator:"):
            raise RuntimeError(f"coordinator did not start: {line!r} {co.stderr.read()[-2000:]}")

        def peer():
            c = zenoh.Config()
            c.insert_json5("mode", '"peer"')
            c.insert_json5("scouting/multicast/enabled", "false")
            c.insert_json5("connect/endpoints", json.dumps([ep]))
            s = zenoh.open(c)
            sessions.append(s)
            return s

        atk, reader = peer(), peer()
        time.sleep(1.0)
        fleet = "ewr"

        def query(timeout_s: float = 5.0) -> tuple[float, int | str]:
            t0 = time.perf_counter()
            for r in reader.get(f"ewr/{fleet}/ledger?offset=0;limit=200", timeout=timeout_s):
                if r.ok is not None:
                    obj = json.loads(bytes(r.ok.payload))
                    return time.perf_counter() - t0, len(obj.get("deliveries", ()))
                return time.perf_counter() - t0, "error reply"
            return time.perf_counter() - t0, "no reply"

        _, n0 = query()
        before = _ledger_rows(led_path)
        assigned = sorted(before)
        mission = assigned[0][0].split(":c")[0]
        (d0, u0), (d1, u1) = assigned[0], next(a for a in assigned if a[1] != assigned[0][1])

        def event(did, uav, seq, state, key_uav=None):
            body = {"schema_version": 1, "type": "delivery_event", "delivery_id": did, "uav_id": uav,
                    "event_seq": seq, "state": state, "t_s": 1.0, "reason": "", "sent_wall_s": time.time()}
            atk.put(f"ewr/{fleet}/uav/{uav if key_uav is None else key_uav}/delivery", json.dumps(body).encode())

        forged = {"delivered_seq_1e15": (d0, u0, 10 ** 15, "delivered"),
                  "other_uav_failed": (d1, u0, 5, "failed"),
                  "customer_c999": (f"{mission}:c999", u0, 1, "delivered"),
                  "uav_42": (d0, 42, 1, "delivered"),
                  # the owner's own key and id: only the transport (TLS + ACL) can tell a forger from the UAV
                  "owner_key_forged_plain_tcp": (d1, u1, 5, "failed")}
        for did, uav, seq, state in forged.values():
            event(did, uav, seq, state)
        tok = atk.liveliness().declare_token(f"ewr/{fleet}/alive/uav/42")
        time.sleep(0.5)
        tok.undeclare()
        time.sleep(1.0)
        after = _ledger_rows(led_path)
        stored = {name: (after.get((did, uav)) != before.get((did, uav))) for name, (did, uav, _, _) in forged.items()}
        # the flood: valid-looking events for invented customers, round robin over the fleet's UAVs
        uavs = sorted({u for _, u in assigned})
        lat, answers, rss = [], [], [_rss_kb(co.pid)]
        done = threading.Event()

        def prober():
            while not done.is_set():
                dt, n = query()
                lat.append(dt)
                answers.append(n)
                rss.append(_rss_kb(co.pid))
                time.sleep(0.1)

        th = threading.Thread(target=prober, daemon=True)
        th.start()
        t0 = time.perf_counter()
        for i in range(flood):
            u = uavs[i % len(uavs)]
            event(f"{mission}:c{100000 + i}", u, i + 1, "delivered")
            if flood_s > 0 and i % 100 == 99:
                lag = (i + 1) * flood_s / flood - (time.perf_counter() - t0)
                if lag > 0:
                    time.sleep(lag)
        send_s = time.perf_counter() - t0
        time.sleep(2.0)
        done.set()
        th.join(30.0)
        drain_dt, drain_n = query(10.0)
        rss.append(_rss_kb(co.pid))
        co.send_signal(signal.SIGTERM)
        try:
            co.wait(30)
        except subprocess.TimeoutExpired:
            co.kill()
            co.wait(10)
        final = _ledger_rows(led_path)
        summary = json.loads((tmp / "summary.json").read_text()) if (tmp / "summary.json").exists() else {}
    finally:
        for s in sessions:
            s.close()
        if co.poll() is None:
            co.kill()
            co.wait(10)
        co.stdout.close()
        co.stderr.close()
    ok = [x for x in lat]
    return {"repo": str(repo), "flood_events": flood, "flood_send_s": round(send_s, 2),
            "ledger_rows_before": len(before), "query_rows_before": n0,
            "forgeries_stored": stored, "forgeries_stored_n": sum(stored.values()),
            "uav42_liveliness_marked_lost": any(st == "aborted" for st, _ in final.values()),
            "rows_after_flood": len(final), "delivered_after_flood": sum(st == "delivered" for st, _ in final.values()),
            "query_during_flood": {"n": len(lat), "answered": sum(isinstance(a, int) for a in answers),
                                   "p50_ms": 1e3 * _pct(ok, 50), "max_ms": 1e3 * max(ok, default=float("nan"))},
            "query_after_flood": {"ms": 1e3 * drain_dt, "answer": drain_n},
            "coordinator_rss_kb": {"start": rss[0], "peak": max(rss), "growth": max(rss) - rss[0]},
            "coordinator_exit": co.returncode, "rejected_events": summary.get("rejected_events"),
            "link_rejected": (summary.get("link") or {}).get("rejected"),
            "link_dropped": (summary.get("link") or {}).get("dropped")}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "--_client":
        return _client_main(argv[1:])
    ap = argparse.ArgumentParser(prog="ewr bench fleet", description=__doc__.split("\n\n")[0])
    ap.add_argument("--uavs", type=int, default=12)
    ap.add_argument("--hz", type=float, default=5.0, help="status rate per agent")
    ap.add_argument("--duration-s", type=float, default=10.0)
    ap.add_argument("--aligned", action="store_true",
                    help="all agents publish at the same instant (worst-case bursts; default: phases spread)")
    ap.add_argument("--json", metavar="PATH", help="also write the figures as JSON")
    ap.add_argument("--tls", action="store_true", help="the secure links: mutual TLS, passwords and the fleet ACL")
    ap.add_argument("--attack", action="store_true", help="forgeries and a flood from an anonymous peer instead")
    ap.add_argument("--flood", type=int, default=10_000, help="--attack: flood size (events)")
    ap.add_argument("--flood-s", type=float, default=10.0, help="--attack: spread the flood over this many seconds")
    ap.add_argument("--repo", type=Path, default=REPO, help="--attack: the checkout whose coordinator is attacked")
    args = ap.parse_args(argv)
    if args.attack:
        res = run_attack(args.flood, repo=args.repo.resolve(), flood_s=args.flood_s)
        print(json.dumps(res, indent=2))
        if args.json:
            Path(args.json).parent.mkdir(parents=True, exist_ok=True)
            Path(args.json).write_text(json.dumps(res, indent=2) + "\n")
        return 0
    if not (1 <= args.uavs <= 200 and 0.1 <= args.hz <= 200 and 1.0 <= args.duration_s <= 600):
        ap.error("need 1 <= --uavs <= 200, 0.1 <= --hz <= 200, 1 <= --duration-s <= 600")
    res = asyncio.run(run_bench(args.uavs, args.hz, args.duration_s, args.aligned, args.tls))
    lat, cpu, ref = res["latency_ms"], res["cpu_per_agent"], res["reference_raw_zenoh_latency_ms"]
    print(f"ewr bench fleet: {res['uavs']} agents (one process each) + coordinator, peers on 127.0.0.1 "
          f"({'mutual TLS + passwords + ACL' if res['tls'] else 'plain tcp'}), "
          f"status {res['status_hz']:g} Hz for {res['duration_s']:g} s "
          f"({'aligned' if res['aligned'] else 'phases spread'}), {res['host_cpus']} CPUs")
    print(f"  status agent -> coordinator: {res['status_received']} of {res['status_sent']} received, "
          f"latency p50 {lat['p50']:.2f} ms, p99 {lat['p99']:.2f} ms, max {lat['max']:.2f} ms")
    print(f"  reference, raw zenoh put -> callback at the same aggregate rate: p50 {ref['p50']:.2f} ms, "
          f"p99 {ref['p99']:.2f} ms (fleet / raw p50 = {res['latency_p50_over_raw']:.1f}x)")
    print(f"  CPU per agent process (CPU time / wall): mean {100 * cpu['mean']:.1f} %, max {100 * cpu['max']:.1f} %; "
          f"coordinator {100 * res['cpu_coordinator']:.1f} %")
    print(f"  coordinator rejected {res['coordinator_rejected'] or 'none'}, dropped {res['coordinator_dropped'] or 'none'}, "
          f"alive mid-window {len(res['alive_mid_window'])}/{res['uavs']}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
