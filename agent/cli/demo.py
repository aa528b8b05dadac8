"""``ewr demo``: the whole system on one machine: a coordinator, N simulated vehicles, N agents.

- the truck-side :class:`~agent.fleet.coordinator.Coordinator` (Zenoh peer on ``tls/127.0.0.1:<free port>``,
  mutual TLS with certificates made for this run in ``<out>/certs``, passwords and the fleet ACL; multicast
  scouting off; a fresh SQLite ledger in the report folder) assigns the scenario's customers; ``--insecure``:
  plain ``tcp/`` instead, with a warning;
- N ``sim_bridge`` vehicles (real subprocesses, MAVLink 2 over loopback UDP, accelerated time, the ``ardupilot``
  profile: the recorded ArduCopter's behavior, DISARM_DELAY included) fly the vehicle truth under the replayed
  real wind log;
- N companion :class:`~agent.runtime.agent.Agent` s (in this process's event loop) fly them with EWR, each with a
  :class:`~agent.fleet.client.FleetClient` that brings the truck plan, assignment and fleet wind map in
  and takes status, estimates, plans and delivery events out.

A live status table (UAV, phase, energy, margin, next waypoint) is printed while it runs. The report
folder gets ``map.png`` (wind field, truck route, UAV tracks and return links), ``margins.png``
(energy margin over time per UAV), ``summary.md`` / ``summary.json``, ``ledger.csv`` and one JSONL
flight log per UAV (``ewr replay`` reproduces them).

Clean-up: the sim subprocesses die with the demo, however it ends. Each is started through a tiny
bootstrap that arms ``prctl(PR_SET_PDEATHSIG, SIGTERM)`` (Linux) before it runs ``sim_bridge``, so even a
``kill -9`` of the demo stops them; they run in their own process group, and on SIGTERM or SIGINT the
demo cancels its run, stops the agents, the fleet clients and the coordinator (closing the ledger)
and terminates the sims, then exits 130 (SIGINT) or 143 (SIGTERM).
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from agent.config import AgentConfig, LinkParams, ScenarioParams
from agent.adapters.toml_config import REPO_ROOT, load_model_params
from agent.core.scenario import generate_scenario

DEFAULT_LOG = None   # the project's own wind: sim_bridge/wind/synth.py's seeded generator, written into --out at start


def _per_sortie(records, keep):
    """The kept records of a flight log, split at every ``sortie_start`` (empty sorties dropped)."""
    segs, cur = [], []
    for r in records:
        if r.get("event") == "sortie_start":
            if cur:
                segs.append(cur)
            cur = []
        elif keep(r):
            cur.append(r)
    if cur:
        segs.append(cur)
    return segs


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# Runs a module as ``python -m`` would, after arming a parent-death signal: argv = [parent_pid, module, args...].
# The death signal is armed in the child itself (no preexec_fn, which is unsafe with threads in the parent);
# a parent that died before it was armed is caught by the getppid check.
_CHILD_BOOT = """\
import ctypes, os, runpy, signal, sys
parent = int(sys.argv[1])
if sys.platform.startswith("linux"):
    ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM), 0, 0, 0)  # PR_SET_PDEATHSIG
if os.getppid() != parent:
    sys.exit("parent gone before start")
sys.argv = sys.argv[2:]
runpy.run_module(sys.argv[0], run_name="__main__", alter_sys=True)
"""


def child_command(module: str, *args: str) -> list[str]:
    """``python -m module args...`` that receives SIGTERM when this process dies (even by SIGKILL)."""
    return [sys.executable, "-c", _CHILD_BOOT, str(os.getpid()), module, *args]


def _start_sim(sysid: int, speedup: float, wind_log: Path, seed: int, duration_s: float, profile: str = "ardupilot"):
    p = subprocess.Popen(child_command("sim_bridge", "--listen", "udp:127.0.0.1:0", "--speedup", str(speedup),
                                       "--sysid", str(sysid), "--wind-log", str(Path(wind_log).absolute()),
                                       "--seed", str(seed),
                                       "--duration-s", str(duration_s), "--profile", profile),
                         cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                         start_new_session=True)  # its own group: a terminal's Ctrl-C reaches the demo, which stops it
    line = p.stdout.readline()
    m = re.search(r"udp:127\.0\.0\.1:(\d+)", line)
    if not m:
        p.kill()
        p.wait()
        p.stdout.close()
        raise RuntimeError(f"sim_bridge {sysid} did not start: {line.strip()!r}")
    return p, int(m.group(1))


def _stop(p) -> str:
    if p.poll() is not None:
        out, _ = p.communicate(timeout=10)
        return out or ""
    p.terminate()
    try:
        out, _ = p.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        p.kill()
        out, _ = p.communicate(timeout=10)
    return out or ""


def partial_dir(out: Path) -> Path:
    """Where a run writes until it has its summary: ``<out>.partial`` beside the report folder."""
    out = Path(out)
    return out.parent / f"{out.name}.partial"


async def run_demo(*, out: Path = Path("out/demo"), **kw) -> dict:
    """:func:`fly_demo` into ``<out>.partial``; ``out`` is replaced only by a run that wrote its summary, so a
    failed or interrupted run never deletes an earlier run's report (its own files stay in ``<out>.partial``).
    Paths are made absolute here: the simulators and agents run in the repository, not in the caller's folder."""
    out = Path(out).absolute()
    part = partial_dir(out)
    if part.exists():
        _check_not_in_use(part / "ledger.sqlite")      # another demo is writing there right now
        shutil.rmtree(part)
    part.mkdir(parents=True)
    summary = await fly_demo(out=part, **kw)
    old = out.parent / f"{out.name}.previous"
    shutil.rmtree(old, ignore_errors=True)
    if out.exists():
        _check_not_in_use(out / "ledger.sqlite")       # a coordinator started on the old report's ledger
        out.rename(old)
    part.rename(out)
    shutil.rmtree(old, ignore_errors=True)
    return summary


async def fly_demo(*, n_uavs: int = 3, customers: int = 10, seed: int = 0, speedup: float = 40.0,
                   wind_log: Path | None = DEFAULT_LOG, out: Path = Path("out/demo"), sorties: int = 0,
                   live: bool = True, deadline_s: float = 170.0, restart_coordinator_at_s: float | None = None,
                   coordinator_down_s: float = 2.0, truck_delay_s: float | None = None,
                   truck_delay_at_s: float | None = None, web: str | None = None, web_hold_s: float = 0.0,
                   insecure: bool = False) -> dict:
    """Run the whole fleet; returns the summary. ``restart_coordinator_at_s`` (wall seconds after start)
    stops the coordinator mid-mission and starts a new one on the same ledger ``coordinator_down_s`` later
    (the truck computer rebooting): agents keep flying on their last truck plan, and the delivery events
    they could not deliver meanwhile reach the new one. ``truck_delay_s`` (mission seconds): the late truck,
    at mission time ``truck_delay_at_s`` (the vehicles' clock; None: as soon as a UAV's status says it is
    returning, i.e. mid-mission, when it matters) the coordinator delays it from its next stop on
    (:meth:`~agent.fleet.coordinator.Coordinator.delay_truck`) and republishes the plan; every agent
    re-certifies against the revised windows. The coordinator's mission clock is the sims' vehicle clock
    (``speedup`` x wall seconds since the sims started, their median), so its truck state and the agents' windows
    agree up to the vehicles' start offsets. The fleet links are mutual TLS with a dev CA made for this run in
    ``out/certs`` (passwords and the ACL too); ``insecure``: plain tcp/ (a warning is printed).
    The summary's ``truck`` lists every hold at a truck stop from the flight logs with its hover budget.
    ``web`` (``HOST:PORT``): the live fleet view (:mod:`agent.fleet.webview`) of the coordinator, kept up
    ``web_hold_s`` wall seconds after the flights with the final state."""
    from agent.fleet.coordinator import Coordinator, mission_from_scenario
    from agent.cli.coordinator import start_web
    from agent.fleet.webview import FleetView, format_table
    from sim_bridge.params import load_sim_config
    from agent.fleet.client import FleetClient
    from agent.fleet.config import INSECURE_WARNING, loopback_config, tls_config
    from agent.fleet.security import generate_fleet_pki
    from agent.runtime.agent import Agent

    out.mkdir(parents=True, exist_ok=True)
    if wind_log is None:
        from sim_bridge.wind.synth import demo_wind_log

        wind_log = demo_wind_log(out, seed)
    sc = generate_scenario(customers, n_uavs, seed=seed)
    params = load_model_params()
    if insecure:
        print(f"ewr demo: {INSECURE_WARNING}", file=sys.stderr, flush=True)
        fcfg = loopback_config(_free_tcp_port(), ledger_path=out / "ledger.sqlite")
    else:   # secure by default: a dev CA and certificates for this run only (loopback; never a deployment's)
        generate_fleet_pki(out / "certs", n_uavs, hosts=("127.0.0.1", "localhost"), days=1)
        fcfg = tls_config(_free_tcp_port(), out / "certs", ledger_path=out / "ledger.sqlite")
    fcfg = dataclasses.replace(fcfg, mission=dataclasses.replace(fcfg.mission, time_scale=speedup))
    # the ledger holds what the demo flies: with --sorties N each UAV's first N customers
    mission = mission_from_scenario(sc, f"demo-s{seed}",
                                    assignment=tuple(a[:sorties] for a in sc.assignment) if sorties else None)
    sims, t_zero = [], []        # a vehicle's clock starts when it reports its port (speedup x wall time from then)
    for k in range(n_uavs):
        sims.append(_start_sim(k + 1, speedup, wind_log, seed, 6 * 3600.0))
        t_zero.append(time.monotonic())
    t_sims = float(np.median(t_zero))   # the coordinator's mission clock: the vehicles' (their median start)
    clock = lambda: (time.monotonic() - t_sims) * speedup   # noqa: E731
    revisions: list[dict] = []
    live_stops = [(s.node, s.arrive_s, s.depart_s) for s in mission.stops]   # the truck's schedule as flown
    t0 = time.monotonic()
    results: list = []
    clients: list = []
    tasks: list = []
    try:
        def coordinator(prev=None):
            co = Coordinator(fcfg, mission, mission_clock=clock)
            if prev is not None:    # the truck's revised schedule survives a restart of its computer
                co.stops, co.return_s, co.plan_revision = prev.stops, prev.return_s, prev.plan_revision
            return co

        holder = {"co": await coordinator().start(), "up": True}
        restarts: list[float] = []
        tel = load_sim_config().telemetry      # the sims' local origin: the depot's lat/lon
        view = FleetView(lambda: holder["co"] if holder["up"] else None, scenario=sc,
                         origin_deg=(tel.origin_lat_deg, tel.origin_lon_deg))
        sampler = asyncio.create_task(view.run()) if web is not None else None   # tracks, the E_rem plot
        web_srv = None
        try:
            web_srv = await start_web(view, web, "demo")
            for k in range(n_uavs):
                clients.append(await FleetClient(fcfg, k).start())
            agents = [Agent(AgentConfig(link=LinkParams(vehicle_sysid=k + 1),
                                        scenario=ScenarioParams(customers=customers, uavs=n_uavs, seed=seed,
                                                                uav_index=k, max_sorties=sorties),
                                        flight_log=str(out / f"flight_uav{k}.jsonl")),
                            params, f"udpout:127.0.0.1:{port}", fleet=clients[k], scenario=sc)
                      for k, (_, port) in enumerate(sims)]
            tasks = [asyncio.create_task(a.run(connect_timeout_s=30.0)) for a in agents]

            async def show():
                while True:
                    await asyncio.sleep(2.0)
                    if live:
                        print(f"\n[t+{time.monotonic() - t0:5.1f} s wall]\n{format_table(view.sample())}", flush=True)

            async def restart():  # the truck computer reboots: same config, same ledger file
                await asyncio.sleep(restart_coordinator_at_s)
                holder["up"] = False
                old = holder["co"]
                await old.stop()
                restarts.append(round(time.monotonic() - t0, 1))
                await asyncio.sleep(coordinator_down_s)
                holder["co"] = await coordinator(old).start()
                holder["up"] = True

            async def delay():  # the truck is late: revised windows for every agent
                def due() -> bool:
                    if truck_delay_at_s is not None:
                        return clock() >= truck_delay_at_s
                    return holder["up"] and any(str(r["phase"]).startswith("return") for r in holder["co"].table())

                while not due():
                    await asyncio.sleep(0.05)
                while not holder["up"]:     # (the truck computer is rebooting)
                    await asyncio.sleep(0.05)
                co = holder["co"]
                co.delay_truck(truck_delay_s)
                revisions.append(dict(co.revisions[-1], wall_s=round(time.monotonic() - t0, 1)))
                live_stops[:] = [(s.node, s.arrive_s, s.depart_s) for s in co.stops]

            shower = asyncio.create_task(show())
            restarter = asyncio.create_task(restart()) if restart_coordinator_at_s is not None else None
            delayer = asyncio.create_task(delay()) if truck_delay_s is not None else None
            try:
                done, pending = await asyncio.wait(tasks, timeout=deadline_s)
                for t in pending:
                    t.cancel()
                results = [t.result() if t in done and not t.exception() else
                           {"error": repr(t.exception()) if t in done else "demo deadline reached"} for t in tasks]
            finally:
                shower.cancel()
                for extra in (restarter, delayer):
                    if extra is not None and not extra.done():
                        extra.cancel()
                        await asyncio.gather(extra, return_exceptions=True)
            if not holder["up"]:  # the demo ended while the truck was down: bring it back for the report
                holder["co"] = await coordinator().start()
                holder["up"] = True
            await asyncio.sleep(1.0)  # let the last delivery events reach the ledger
            if web_srv is not None and web_hold_s > 0:
                view.sample()
                print(f"demo: flights done; the fleet view holds the final state for {web_hold_s:g} s", flush=True)
                await asyncio.sleep(web_hold_s)
            for c in clients:
                await c.stop()
            clients = []
            co = holder["co"]
            co.ledger.export(out / "ledger.csv")
            ledger_counts = co.ledger.counts(mission.mission_id)
            fleet_summary = dict(co.summary(), epoch=co.epoch, coordinator_restarts_wall_s=restarts)
        finally:  # also on cancellation (SIGTERM / SIGINT): agents, clients, coordinator, in that order
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            for c in clients:
                await c.stop()
            if sampler is not None:
                sampler.cancel()
            if web_srv is not None:
                await web_srv.stop()
            if holder["up"]:
                await holder["co"].stop()
    finally:
        sim_out = [_stop(p) for p, _ in sims]
    wall_s = time.monotonic() - t0
    summary = _summarize(sc, agents, results, ledger_counts, fleet_summary, wall_s, speedup, wind_log, sim_out)
    summary["fleet_security"] = ("plain tcp (insecure)" if insecure else
                                 "mutual TLS + user/password + ACL, certificates in certs/")
    summary["truck"] = dict(truck_holds(agents), delay_s=truck_delay_s, delay_at_s=truck_delay_at_s,
                            revisions=revisions, stops=live_stops)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    (out / "summary.md").write_text(_markdown(summary))
    _figures(out, sc, agents, wind_log, seed)
    return summary


def _check_not_in_use(ledger: Path) -> None:
    """Refuse to clear a report folder whose ledger file another running demo or coordinator holds."""
    from agent.adapters.ledger import ledger_holder
    from agent.core.errors import ConfigError

    holder = ledger_holder(ledger)
    if holder is not None:
        raise ConfigError(f"{ledger.parent}: in use by another running demo or coordinator ({holder}); "
                          "use another --out")


def _summarize(sc, agents, results, ledger_counts, fleet_summary, wall_s, speedup, wind_log, sim_out) -> dict:
    uavs = []
    for a, r in zip(agents, results):
        sorties = r if isinstance(r, list) else []
        uavs.append({"uav": a.uav_id, "assigned": len(a.customers),
                     "delivered": sum(bool(s.get("delivered")) for s in sorties),
                     "outcomes": [s.get("outcome") for s in sorties],
                     "decisions": a.counters["decisions"], "holds": a.counters["holds"],
                     "link_rejected": dict(a.link.stats.rejected) if a.link else {},
                     "error": r.get("error") if isinstance(r, dict) else None})
    failures = sum(o == "return_failure" for u in uavs for o in u["outcomes"])
    return {"scenario": repr(sc), "wind_log": str(wind_log), "speedup": speedup, "wall_s": round(wall_s, 1),
            "uavs": uavs, "deliveries": sum(u["delivered"] for u in uavs),
            "assigned": sum(u["assigned"] for u in uavs), "return_failures": failures,
            "ledger": ledger_counts, "fleet": fleet_summary,
            "sim_exit": [s.strip().splitlines()[-1] if s.strip() else "" for s in sim_out]}


def truck_holds(agents) -> dict:
    """Every hold at a truck stop in the flight logs: from each hold decision (its ``hold`` record: the wait
    and the hover budget to E_res) to the next record that is not a hold there (the landing's sortie record
    or a decision to fly on; a landing ends at its touchdown, when the ground evidence began, not when its
    ``touchdown_hold_s`` of wall time confirmed it), the hover against that decision's budget.
    ``over_budget``: holds that hovered longer than a hold decision's budget allowed."""
    holds, over = [], 0
    for a in agents:
        all_recs = _flight_records(a)
        recs = [r for r in all_recs if r.get("event") in ("decision", "sortie", "sortie_start")]
        touchdown = {id(r): p.get("touchdown_t_s") for p, r in zip(all_recs, all_recs[1:])
                     if p.get("event") == "landed" and r.get("event") == "sortie"}
        i = 0
        while i < len(recs):
            r = recs[i]
            h = r.get("hold") if r.get("event") == "decision" else None
            if not h:
                i += 1
                continue
            run = [r]
            j = i + 1
            while j < len(recs) and recs[j].get("event") == "decision" and (recs[j].get("hold") or {}).get(
                    "node") == h["node"]:
                run.append(recs[j])
                j += 1
            t_end = recs[j]["t_s"] if j < len(recs) else run[-1]["t_s"]
            if j < len(recs) and touchdown.get(id(recs[j])) is not None:
                t_end = min(t_end, touchdown[id(recs[j])])   # airborne until the evidence said down, not its hold
            slack = min((x["hold"]["hover_budget_s"] or 0.0) - (t_end - x["t_s"]) for x in run)
            landed = j < len(recs) and recs[j].get("event") == "sortie" and recs[j].get("landed_node") == h["node"]
            holds.append({"uav": a.uav_id, "node": h["node"], "t_s": r["t_s"], "hover_s": t_end - r["t_s"],
                          "budget_s": run[0]["hold"]["hover_budget_s"], "min_slack_s": slack, "decisions": len(run),
                          "landed_here": bool(landed),
                          "revisions": sorted({(x.get("windows") or {}).get("revision", -1) for x in run})})
            over += slack < 0.0
            i = j
    return {"holds": holds, "over_budget": over}


def _markdown(s: dict) -> str:
    lines = [f"# EWR demo: {s['scenario']}", "",
             f"Wind log `{Path(s['wind_log']).name}`, {s['speedup']:g}x, {s['wall_s']} s wall. "
             f"Deliveries {s['deliveries']} of {s['assigned']}, return failures {s['return_failures']}.", "",
             "| UAV | assigned | delivered | sortie outcomes | decisions | link holds |", "|---|---|---|---|---|---|"]
    for u in s["uavs"]:
        lines.append(f"| {u['uav']} | {u['assigned']} | {u['delivered']} | {', '.join(map(str, u['outcomes'])) or '-'}"
                     f" | {u['decisions']} | {u['holds']} |")
    lines += ["", "Ledger: " + ", ".join(f"{k} {v}" for k, v in sorted(s["ledger"].items())), ""]
    return "\n".join(lines)


def _flight_records(agent) -> list[dict]:
    p = Path(agent.cfg.flight_log)
    if not p.exists():
        return []
    return [json.loads(x) for x in p.read_text().splitlines() if x.strip()]


def _figures(out: Path, sc, agents, wind_log: Path, seed: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sim_bridge.params import load_sim_config
    from sim_bridge.wind.field import TrueWindField
    from sim_bridge.wind.logs import read_wind_log

    sim = load_sim_config()
    field = TrueWindField(read_wind_log(wind_log), sim.wind_field, rng=np.random.default_rng(seed))
    recs = {a.uav_id: _flight_records(a) for a in agents}
    t_end = max((r["t_s"] for rs in recs.values() for r in rs if r.get("event") == "decision"), default=600.0)
    half = 0.55 * sc.area_m
    gx = np.linspace(-half, half, 25)
    G_e, G_n = np.meshgrid(gx, gx)
    alt = agents[0].cfg.flight.cruise_alt_m if agents else 30.0      # the altitude the agents fly
    w = field.mean_ne_m_s(np.stack([G_n.ravel(), G_e.ravel()], axis=1), 0.5 * t_end, alt)
    fig, ax = plt.subplots(figsize=(9, 9), constrained_layout=True)
    spd = np.hypot(w[:, 0], w[:, 1])
    q = ax.quiver(G_e.ravel(), G_n.ravel(), w[:, 1], w[:, 0], spd, cmap="YlOrRd", alpha=0.7)
    fig.colorbar(q, ax=ax, shrink=0.7, label="true mean wind at 30 m (m/s), mid-mission")
    ne = sc.ne_m
    for a, b in zip(sc.edge_src.tolist(), sc.edge_dst.tolist()):
        if a < b:
            ax.plot([ne[a, 1], ne[b, 1]], [ne[a, 0], ne[b, 0]], color="0.85", lw=0.5, zorder=1)
    route = np.vstack([ne[[sc.depot]], ne[sc.truck_stops], ne[[sc.depot]]])
    ax.plot(route[:, 1], route[:, 0], "k--", lw=2, label="truck route", zorder=2)
    ax.scatter(ne[sc.truck_stops, 1], ne[sc.truck_stops, 0], marker="s", c="k", s=30, zorder=3)
    ax.scatter(ne[sc.uav_customers, 1], ne[sc.uav_customers, 0], marker="*", c="tab:blue", s=120, zorder=4,
               label="UAV customers")
    ax.scatter([0], [0], marker="P", c="k", s=150, zorder=5, label="depot")
    colors = plt.cm.tab10(np.arange(len(agents)))
    for (uav, rs), col in zip(recs.items(), colors):
        dec = [r for r in rs if r.get("event") == "decision"]
        for k, seg in enumerate(_per_sortie(rs, lambda r: r.get("event") == "decision")):
            pts = np.array([r["uav_ne_m"] for r in seg])
            ax.plot(pts[:, 1], pts[:, 0], "-o", color=col, ms=3, lw=1.5, label=f"UAV {uav} track" if k == 0 else None,
                    zorder=6)
        for r in dec:
            p = r["decision"]["path"]
            if r["decision"]["returning"] and len(p) > 1:
                xy = ne[p]
                ax.plot(xy[:, 1], xy[:, 0], ":", color=col, lw=1, alpha=0.6, zorder=5)
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_aspect("equal")
    ax.set_title("EWR demo: wind field, truck route, UAV tracks, return links (dotted)")
    if ax.get_legend_handles_labels()[0]:      # (a run with nothing labelled drawn: no legend, no warning)
        ax.legend(loc="upper left", fontsize=8)
    fig.savefig(out / "map.png", dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(9, 4.5), constrained_layout=True)
    for (uav, rs), col in zip(recs.items(), colors):
        segs = _per_sortie(rs, lambda r: r.get("event") == "decision" and r.get("margin_wh") is not None)
        for k, seg in enumerate(segs):  # one line per sortie: the battery is swapped in between
            ax.plot([r["t_s"] for r in seg], [r["margin_wh"] for r in seg], "-o", color=col, ms=3,
                    label=f"UAV {uav}" if k == 0 else None)
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xlabel("vehicle time (s)")
    ax.set_ylabel("feasibility margin of the chosen edge (Wh)")
    ax.set_title("E_rem - E(e) - E_ret(u) - E_safe - dE_W at every en-route decision (a line per sortie)")
    if ax.get_legend_handles_labels()[0]:      # no en-route decision with a margin (every UAV refused at launch)
        ax.legend()
    fig.savefig(out / "margins.png", dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="ewr demo", description=__doc__.split("\n\n")[0])
    ap.add_argument("--uavs", type=int, default=3)
    ap.add_argument("--customers", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--speedup", type=float, default=40.0)
    ap.add_argument("--sorties", type=int, default=0, help="sorties per UAV (0 = all assigned)")
    ap.add_argument("--wind-log", type=Path, default=DEFAULT_LOG,
                    help="wind log to replay (default: the project's seeded synthetic wind, sim_bridge/wind/synth.py)")
    ap.add_argument("--out", type=Path, default=Path("out/demo"))
    ap.add_argument("--quiet", action="store_true", help="no live status table")
    ap.add_argument("--web", metavar="HOST:PORT", default=None,
                    help="serve the live fleet view, read-only (e.g. 127.0.0.1:8080; port 0: a free one)")
    ap.add_argument("--web-hold-s", type=float, metavar="S", default=0.0,
                    help="keep the fleet view up S wall seconds after the flights, with the final state")
    ap.add_argument("--restart-coordinator-at", type=float, metavar="S", default=None,
                    help="fault drill: stop the coordinator S wall seconds in and start it again on the same ledger")
    ap.add_argument("--truck-delay-s", type=float, metavar="D", default=None,
                    help="the late truck: the coordinator delays the truck by D mission seconds from its next stop on")
    ap.add_argument("--truck-delay-at", type=float, metavar="T", default=None,
                    help="... at mission time T s, the vehicles' clock (default: when the first UAV turns back)")
    ap.add_argument("--insecure", action="store_true",
                    help="plain tcp/ Zenoh without TLS, passwords or ACL (prints a warning)")
    args = ap.parse_args(argv)
    if args.web is not None:
        from agent.fleet.webview import parse_web_address

        parse_web_address(args.web)      # a bad address is a clear error before anything starts
    got: list[int] = []

    async def guarded() -> dict:
        task, loop = asyncio.current_task(), asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, lambda sig=sig: (got.append(sig), task.cancel()))
        return await run_demo(n_uavs=args.uavs, customers=args.customers, seed=args.seed, speedup=args.speedup,
                              wind_log=args.wind_log, out=args.out, sorties=args.sorties, live=not args.quiet,
                              restart_coordinator_at_s=args.restart_coordinator_at,
                              truck_delay_s=args.truck_delay_s, truck_delay_at_s=args.truck_delay_at,
                              web=args.web, web_hold_s=args.web_hold_s, insecure=args.insecure)

    try:
        s = asyncio.run(guarded())
    except asyncio.CancelledError:
        if not got:
            raise
        print(f"ewr demo: stopped by {signal.Signals(got[0]).name}; the sims, agents and coordinator were "
              f"shut down, the ledger is in {partial_dir(args.out)}/ledger.sqlite (the earlier report in "
              f"{args.out}/ is untouched)", file=sys.stderr)
        return 128 + int(got[0])
    print("\n" + _markdown(s))
    print(f"report: {args.out}/ (map.png, margins.png, summary.md, summary.json, ledger.csv, flight_uav*.jsonl)")
    errors = [u["error"] for u in s["uavs"] if u["error"]]
    if errors:
        print("errors: " + "; ".join(errors), file=sys.stderr)
    return 0 if not errors and s["return_failures"] == 0 else 1
