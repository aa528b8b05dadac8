"""``ewr coordinator``: the truck-side fleet coordinator over Zenoh, with its SQLite delivery ledger.

    ewr coordinator --config configs/fleet.toml [--scenario PATH] [--ledger PATH] [--duration-s S]
                    [--delay-truck D@T] [--skip-stop K@T] [--web HOST:PORT [--web-origin LAT,LON]] [--insecure]

Secure by default: the config's mutual TLS, passwords and ACL (``ewr certs --out certs --uavs N`` writes
the files; a missing, unreadable or malformed one is a configuration error, exit 2, before anything
opens). ``--insecure`` runs plain tcp/ links instead and says so on stderr (loopback experiments only).

Runs until Ctrl-C / SIGTERM (or ``--duration-s``), printing a status table every
``--table-period-s`` seconds; on SIGINT or SIGTERM it stops serving, closes the session and the
ledger (every applied event is already committed; the writer lock is released), prints a JSON
summary (ledger counts per state, counters, refused events per reason, link statistics) and exits 0.
``--delay-truck D@T`` (the late truck: D mission seconds late from its next stop on) and ``--skip-stop K@T``
(stop K of the live plan dropped) revise the truck plan T wall seconds after start; the revision is
published at once, every agent re-certifies against it. Restarting it on the same ledger file loses and
duplicates nothing (the truck plan's revisions included: they are kept in the ledger); a second coordinator on a ledger
file that one is using -- under any name of it: symlink, hard link, ``..`` path, bind mount -- refuses to
start (exit 2, naming the holder's pid, host and start time). ``--web HOST:PORT`` serves the live
fleet view (:mod:`agent.fleet.webview`: map, energy and certificate per UAV, refusals) read-only; loopback unless
asked, with a printed token off loopback. The table and the page show one state object.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import logging
import math
import signal
import sys
from pathlib import Path

from agent.fleet.config import INSECURE_WARNING, LedgerParams, check_security, insecure_config, load_fleet_config
from agent.fleet.webview import format_table


def _origin_arg(text: str) -> tuple[float, float]:
    lat, sep, lon = text.partition(",")
    try:
        la, lo = float(lat), float(lon)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--web-origin {text!r}: expected LAT,LON in degrees") from None
    if not (sep and -90.0 < la < 90.0 and -180.0 <= lo <= 180.0):
        raise argparse.ArgumentTypeError(f"--web-origin {text!r}: expected LAT,LON in degrees")
    return la, lo


async def start_web(view, spec: str | None, who: str):
    """Start the fleet view's server for ``--web HOST:PORT`` (None: no server) and say where it is."""
    from agent.fleet.webview import WebServer, parse_web_address

    if spec is None:
        return None
    host, port = parse_web_address(spec)
    srv = await WebServer(view, host, port).start()
    print(f"{who}: fleet view on {srv.url} (read-only" + ("" if srv.loopback else
          f"; off loopback: token {srv.token} required") + ")", flush=True)
    return srv


def _at_arg(flag: str, kind):
    """``VALUE@T`` (T wall seconds after start) for ``flag``; a clear error naming the flag otherwise."""
    def parse(text: str):
        value, sep, at = text.partition("@")
        try:
            v, t = kind(value), float(at) if sep else 0.0
        except ValueError:
            raise argparse.ArgumentTypeError(f"{flag} {text!r}: expected VALUE@T, e.g. 600@30") from None
        if not (math.isfinite(t) and t >= 0.0):
            raise argparse.ArgumentTypeError(f"{flag} {text!r}: T must be >= 0 wall seconds")
        return v, t
    return parse


def _revise(co, kind: str, value) -> None:
    """Apply one truck-plan revision; a bad one is reported, never fatal."""
    try:
        plan = co.delay_truck(value) if kind == "delay" else co.skip_stop(value)
        print(f"coordinator: truck plan revision {plan.revision}: {co.revisions[-1]}", flush=True)
    except Exception as exc:  # noqa: BLE001 - e.g. a stop index the live plan no longer has
        print(f"coordinator: truck plan not revised ({kind} {value}): {exc}", file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> int:
    from agent.fleet.coordinator import Coordinator, load_mission

    ap = argparse.ArgumentParser(prog="ewr coordinator", description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", type=Path, default=None, help="fleet config (default configs/fleet.toml)")
    ap.add_argument("--scenario", type=Path, default=None,
                    help='JSON scenario {"customers", "uavs", "seed", "mission_id"?, "assignment"?}')
    ap.add_argument("--ledger", default=None, help="SQLite ledger path (default from the config)")
    ap.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                    help="override [network] coordinator_listen, e.g. tcp/127.0.0.1:7447 (repeatable)")
    ap.add_argument("--duration-s", type=float, default=None, help="stop after this many seconds")
    ap.add_argument("--table-period-s", type=float, default=5.0, help="status table period (0 = never)")
    ap.add_argument("--json", metavar="PATH", default=None, help="also write the summary as JSON")
    ap.add_argument("--delay-truck", action="append", default=[], metavar="D@T", type=_at_arg("--delay-truck", float),
                    help="the truck is D mission seconds late from its next stop on, T wall seconds after start")
    ap.add_argument("--skip-stop", action="append", default=[], metavar="K@T", type=_at_arg("--skip-stop", int),
                    help="the truck skips stop K (index into the live plan) T wall seconds after start")
    ap.add_argument("--web", metavar="HOST:PORT", default=None,
                    help="serve the live fleet view (read-only; e.g. 127.0.0.1:8080, port 0: a free one; off "
                         "loopback a token printed at start is required)")
    ap.add_argument("--web-origin", metavar="LAT,LON", type=_origin_arg, default=None,
                    help="the depot's latitude,longitude for the view's lat/lon (default: none, north/east metres)")
    ap.add_argument("--insecure", action="store_true",
                    help="plain tcp/ Zenoh without TLS, passwords or ACL (prints a warning; loopback experiments only)")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)
    if args.web is not None:
        from agent.fleet.webview import parse_web_address

        parse_web_address(args.web)      # a bad address is a clear error before anything starts
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    cfg = load_fleet_config(args.config)
    if args.insecure:
        cfg = insecure_config(cfg)
        print(f"ewr coordinator: {INSECURE_WARNING}", file=sys.stderr, flush=True)
        cfg = dataclasses.replace(cfg, ledger=LedgerParams(args.ledger))
    if args.listen:
        cfg = dataclasses.replace(cfg, network=dataclasses.replace(cfg.network, coordinator_listen=tuple(args.listen)))
    mission = load_mission(cfg, args.scenario)
    check_security(cfg, "coordinator")     # every certificate, key and password file, before anything opens

    async def run() -> dict:
        from agent.fleet.webview import FleetView

        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.add_signal_handler(sig, stop.set)
            except (NotImplementedError, RuntimeError):  # pragma: no cover - non-main thread / Windows
                pass
        async with Coordinator(cfg, mission) as co:
            for value, at_s in args.delay_truck:
                loop.call_later(at_s, _revise, co, "delay", value)
            for value, at_s in args.skip_stop:
                loop.call_later(at_s, _revise, co, "skip", value)
            print(f"coordinator: fleet '{cfg.fleet.name}', mission {mission.mission_id}, epoch {co.epoch}, "
                  f"{len(mission.deliveries)} deliveries for {mission.n_uavs} UAVs, listening on "
                  f"{list(cfg.network.coordinator_listen)} ({cfg.network.coordinator_mode}), ledger {cfg.ledger.path}",
                  flush=True)
            view = FleetView(lambda: co, origin_deg=args.web_origin)
            sampler = asyncio.create_task(view.run()) if args.web is not None else None
            web = await start_web(view, args.web, "coordinator")
            try:
                await _serve(co, view, stop, loop, args)
            finally:
                if sampler is not None:
                    sampler.cancel()
                if web is not None:
                    await web.stop()
            return co.summary()

    async def _serve(co, view, stop, loop, args) -> None:
        """Serve until stopped, printing the status table (the view's state) every period."""
        end = None if args.duration_s is None else loop.time() + args.duration_s
        period = args.table_period_s if args.table_period_s > 0 else math.inf
        while not stop.is_set():
            timeout = period if end is None else min(period, max(0.0, end - loop.time()))
            try:
                await asyncio.wait_for(stop.wait(), timeout)
            except asyncio.TimeoutError:
                pass
            if end is not None and loop.time() >= end:
                break
            if not stop.is_set() and math.isfinite(period):
                print(format_table(view.sample()), flush=True)

    summary = asyncio.run(run())
    text = json.dumps(summary, indent=2, default=str)
    print(text)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(text + "\n")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
