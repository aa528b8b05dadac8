"""``ewr agent``: the companion agent against a real or simulated autopilot over MAVLink.

``--mavlink``: ``udpin:HOST:PORT`` (listen; locks onto the vehicle, see agent/runtime/link.py), ``udpout:HOST:PORT``,
``tcp:HOST:PORT`` (ArduPilot SITL: ``tcp:127.0.0.1:5760``) or ``serial:DEVICE:BAUD``. The default
``udpin:127.0.0.1:14540`` is where ``ewr sim`` streams on its own defaults (it listens on 18570).
``--check``: the preflight report only (link, autopilot and version, streams, home, battery capacity
against the model's E_max, estimator, signing; with ``--fleet`` the coordinator's assignment); it never
arms. ``--fleet configs/fleet.toml`` (or ``[fleet] config``): join the truck coordinator over Zenoh as UAV
``[scenario] uav_index`` and fly its assignment. A status line on stderr while flying (``--quiet``: off).
SIGTERM / Ctrl-C end the run in the failsafe (RTL, wait for touchdown); a second one hands the vehicle over.
Exit codes (:attr:`agent.runtime.agent.Agent.exit_code`): 0 delivered (``--check``: no blocker); 1 a return
failure; 2 a usage/configuration error (a missing,
unreadable or malformed signing key file included, before any link opens); 3 the run ended in the failsafe or by a pilot (a landing, or a hand-back that
returned without the delivery), on the ground and disarmed (the reason is in the flight log and on stderr); 4 a preflight blocker (never armed); 5 refused
everything: nothing delivered, nothing failed, on the ground and disarmed; 6 failed unsafe: the vehicle may be
armed or airborne (a refused disarm, lost, handed over, a pilot keeping control): a human must look.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import logging
import signal
import sys
from pathlib import Path

from agent.adapters.toml_config import load_model_params
from agent.core.errors import ConfigError, EwrError
from agent.config import load_agent_config


DEFAULT_FLIGHT_LOG = "out/agent/flight-uav{uav}-{utc}.jsonl"


def flight_log_path(template: str, uav: int, now_s: float | None = None) -> str:
    """The run's flight log: ``{utc}`` and ``{uav}`` filled in (one log per run); a bad template is a usage error."""
    import time

    utc = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(time.time() if now_s is None else now_s))
    try:
        return template.format(utc=utc, uav=uav)
    except (KeyError, IndexError, ValueError) as exc:
        raise ConfigError(f"--flight-log {template!r}: only {{utc}} and {{uav}} can be filled in ({exc})") from None


def _install_signals(agent) -> None:
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        try:
            loop.add_signal_handler(sig, agent.request_stop, signal.Signals(sig).name)
        except (NotImplementedError, RuntimeError):  # pragma: no cover - non-Unix
            pass


def _remove_signals() -> None:
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        try:
            loop.remove_signal_handler(sig)
        except (NotImplementedError, RuntimeError):  # pragma: no cover
            pass


def _fleet_scenario(fleet_path: str, cfg):
    """With a fleet the mission is the coordinator's: the agent flies the fleet config's [mission] scenario
    (customers, uavs, seed) as UAV ``[scenario] uav_index`` (the coordinator's truck plan names its scenario;
    a different one is a preflight blocker)."""
    from agent.fleet.config import check_security, load_fleet_config
    from agent.config import ScenarioParams

    fcfg = load_fleet_config(fleet_path)
    sp, mp = cfg.scenario, fcfg.mission
    if not 0 <= sp.uav_index < mp.uavs:
        raise ConfigError(f"[scenario] uav_index = {sp.uav_index}: the fleet's mission in {fleet_path} has "
                          f"{mp.uavs} UAVs (0..{mp.uavs - 1})")
    check_security(fcfg, "agent", sp.uav_index)   # certificate, key, password: a config error before any link
    scen = ScenarioParams(customers=mp.customers, uavs=mp.uavs, seed=mp.seed, uav_index=sp.uav_index,
                          max_sorties=sp.max_sorties)
    return fcfg, dataclasses.replace(cfg, scenario=scen)


async def _start_fleet(fcfg, cfg):
    """The fleet client (None without a fleet config), as ``ewr demo`` wires it: FleetClient(cfg, uav id)."""
    if fcfg is None:
        return None
    from agent.fleet.client import FleetClient

    return await FleetClient(fcfg, cfg.scenario.uav_index).start()


async def _run(agent, args, cfg, fcfg):
    from agent.runtime.status_line import StatusLine

    agent.fleet = await _start_fleet(fcfg, cfg)
    _install_signals(agent)
    line = task = None
    try:
        if not args.quiet:
            line = StatusLine(agent, tty_period_s=cfg.status.tty_period_s, period_s=cfg.status.period_s)
            task = asyncio.create_task(line.run())
        return await agent.run(connect_timeout_s=args.connect_timeout_s)
    finally:
        if task is not None:
            task.cancel()
            line.close()
        _remove_signals()
        if agent.fleet is not None:
            await agent.fleet.stop()


async def _check(agent, args, cfg, fcfg, fleet_path):
    from agent.runtime.preflight import BLOCK, Check, fleet_check, run_check

    checks = await run_check(agent, args.connect_timeout_s)
    if fcfg is not None:
        try:
            fleet = await _start_fleet(fcfg, cfg)
        except EwrError:
            raise
        except Exception as exc:  # noqa: BLE001 - a fleet that cannot start is a preflight finding
            checks.append(Check("fleet", BLOCK, f"{fleet_path}: {type(exc).__name__}: {exc}"))
            return checks
        try:
            try:
                await fleet.wait_assignment(cfg.fleet.assignment_timeout_s)
                for _ in range(40):          # the truck plan names the coordinator's scenario: up to 2 s more
                    if fleet.truck_plan is not None:
                        break
                    await asyncio.sleep(0.05)
            except asyncio.TimeoutError:
                pass
            checks.append(fleet_check(agent, fleet, fleet_path))
        finally:
            await fleet.stop()
    return checks


def main(argv: list[str] | None = None) -> int:
    from agent.runtime.agent import Agent
    from agent.runtime.common import CommandError
    from agent.runtime.preflight import BLOCK, EXIT_BLOCKED, format_report

    ap = argparse.ArgumentParser(prog="ewr agent", description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", type=Path, default=None, help="agent config (default configs/agent.toml)")
    ap.add_argument("--model-config", type=Path, default=None, help="UAV/planner config (default configs/uav.toml)")
    ap.add_argument("--mavlink", default="udpin:127.0.0.1:14540",
                    help="udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT or serial:DEVICE:BAUD")
    ap.add_argument("--fleet", default=None, metavar="FLEET_TOML",
                    help="join the truck coordinator with this fleet config (default [fleet] config; '' = alone)")
    ap.add_argument("--check", action="store_true", help="print the preflight report and exit (0, or 4 on a blocker)")
    ap.add_argument("--flight-log", default=DEFAULT_FLIGHT_LOG,
                    help="JSONL flight log; {utc} (the run's UTC start, 20261217T103000Z) and {uav} are filled "
                         f"in, one log per run (default {DEFAULT_FLIGHT_LOG}); a plain path is appended to")
    ap.add_argument("--connect-timeout-s", type=float, default=30.0)
    ap.add_argument("--quiet", action="store_true", help="no live status line on stderr")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        cfg, params = load_agent_config(args.config), load_model_params(args.model_config)
        from agent.adapters.mavlink_link import parse_endpoint

        parse_endpoint(args.mavlink)            # a bad endpoint is a usage error before anything starts
        from agent.runtime.link import read_link_key

        read_link_key(cfg.link)                 # a missing / unreadable / malformed key too (exit 2)
        if not (0.1 <= args.connect_timeout_s <= 3600.0):
            raise ConfigError(f"--connect-timeout-s {args.connect_timeout_s}: must be 0.1..3600")
        fleet_path = cfg.fleet.config if args.fleet is None else args.fleet
        fcfg = None
        if fleet_path:
            if not Path(fleet_path).is_file():
                raise ConfigError(f"fleet config {fleet_path!r} (--fleet / [fleet] config): no such file")
            fcfg, cfg = _fleet_scenario(fleet_path, cfg)
        log_path = flight_log_path(args.flight_log, cfg.scenario.uav_index)
        from agent.adapters.toml_config import load_power_calibration

        power_cal = load_power_calibration(args.model_config)     # the preflight's power-model check
        if args.check:
            agent = Agent(cfg, params, args.mavlink, flight_log=log_path)
            agent.power_calibration = power_cal
            checks = asyncio.run(_check(agent, args, cfg, fcfg, fleet_path))
            print(format_report(checks))
            return EXIT_BLOCKED if any(c.level == BLOCK for c in checks) else 0
        from agent.runtime.warmup import prewarm

        prewarm(cfg, params)                    # JIT / cache load before the event loop: never inside it
        agent = Agent(cfg, params, args.mavlink, flight_log=log_path)
        agent.power_calibration = power_cal
        if not args.quiet:
            print(f"ewr agent: flight log {log_path}", file=sys.stderr)
        results = asyncio.run(_run(agent, args, cfg, fcfg))
    except CommandError as exc:                 # a refused or unanswered command outside a flight
        print(f"ewr agent: error: {exc}", file=sys.stderr)
        return 3
    except EwrError as exc:
        print(f"ewr agent: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:                      # a serial device or port that cannot be opened
        print(f"ewr agent: error: {exc.strerror or exc} ({args.mavlink})", file=sys.stderr)
        return 2
    print(json.dumps({"results": results, "counters": agent.counters, "failsafes": agent.failsafe_reasons,
                      "preflight_blocked": agent.preflight_blocked,
                      "loop": agent.stall.report() if agent.stall else None,
                      "link_rejected": dict(agent.link.stats.rejected) if agent.link else {}}, indent=2))
    if agent.failsafe_reasons:
        print(f"ewr agent: ended in the failsafe: {agent.failsafe_reasons[0]}", file=sys.stderr)
    for r in results:                           # what a pilot's intervention did (exit 3 when undelivered)
        if r.get("pilot"):
            print(f"ewr agent: a pilot took over the sortie to customer {r['customer']}: {r['pilot']}; "
                  f"{'delivered' if r.get('delivered') else 'not delivered'}, on node {r.get('landed_node')}",
                  file=sys.stderr)
    if agent.preflight_blocked:
        print(f"ewr agent: preflight blocked, not armed: {agent.preflight_blocked}", file=sys.stderr)
    if agent.left_unsafe:
        print(f"ewr agent: VEHICLE NOT LEFT SAFE: {agent.left_unsafe}", file=sys.stderr)
    return agent.exit_code


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
