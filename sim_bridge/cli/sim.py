"""``ewr sim`` (also ``python -m sim_bridge``): run the simulated MAVLink copter on loopback.

::

    ewr sim --listen udp:127.0.0.1:18570 [--tcp] [--listen tcp:127.0.0.1:5760] [--send-to udp:127.0.0.1:14550]
            --wind-log PATH --speedup S [--sysid N] [--signing-key FILE] [--allow-unsigned] [--seed N]
            [--duration-s D] [--config configs/sim.toml] [--physics-hz 50] [--profile ardupilot|px4|legacy]

- ``--listen udp:HOST:PORT``: bind there and answer whoever sends valid MAVLink (port 0 = a free port;
  the bound address is printed). ``--listen tcp:HOST:PORT`` adds a TCP server; ``--tcp`` adds one on the
  UDP listen host and port.
- ``--send-to udp:HOST:PORT``: also stream to that address from the start, as PX4/ArduPilot SITL do, for
  a client that listens (MAVSDK ``udpin://HOST:PORT``, the agent's ``udpin:``). Without ``--listen`` the
  UDP socket binds an ephemeral port on 127.0.0.1. A client and the simulator cannot both bind the same
  UDP port: give the client the ``--send-to`` port and the simulator another ``--listen`` port.
- ``--speedup S``: simulated seconds per wall second (physics at ``--physics-hz`` of simulated time).
- ``--duration-s D``: stop after D seconds of SIMULATED time (default: run until interrupted).
- ``--signing-key FILE``: MAVLink 2 signing key (64 hex digits, 32 raw bytes, or a passphrase hashed with
  SHA-256); incoming frames must then be signed, except HEARTBEAT and RADIO_STATUS, unless
  ``--allow-unsigned``.

- ``--profile``: which autopilot it imitates on the wire (:mod:`sim_bridge.autopilot.profiles`):
  ``ardupilot`` (ArduCopter 4.7 as recorded: nothing streams until requested, WIND_COV denied, ...), ``px4``
  (PX4's conventions) or ``legacy`` (sim_bridge before profiles: streams everything at once and accepts every
  command form). The default is ``ardupilot`` (the agent's end-to-end tests and ``ewr demo`` fly it); the
  environment variable ``EWR_SIM_PROFILE`` changes the default (e.g. ``legacy`` for a client written before
  the profiles).

On exit it prints the rejection counters. Exit code 0, or 2 on a usage or configuration error.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import signal
import sys
from pathlib import Path


# the recorded ArduCopter's behavior: what the agent's end-to-end tests and `ewr demo` fly
CLI_DEFAULT_PROFILE = "ardupilot"
# defaults that never collide with `ewr agent` (udpin:127.0.0.1:14540) or a ground station (14550)
DEFAULT_LISTEN, DEFAULT_SEND_TO = "udp:127.0.0.1:18570", "udp:127.0.0.1:14540"
from sim_bridge.wind.data import storm_log  # noqa: E402

DEFAULT_WIND_LOG = storm_log()   # the public storm log, read in place from the shared data folder


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="ewr sim", description="Simulated ArduPilot-style MAVLink copter flying "
                                 "the vehicle truth under a replayed real wind log.")
    ap.add_argument("--listen", action="append", default=[], metavar="udp:HOST:PORT|tcp:HOST:PORT",
                    help="address to listen on (repeatable; default udp:127.0.0.1:18570, PX4 SITL's; with neither "
                         "--listen nor --send-to it also streams to udp:127.0.0.1:14540, where `ewr agent` listens)")
    ap.add_argument("--tcp", action="store_true", help="also listen on TCP at the UDP listen host and port")
    ap.add_argument("--send-to", action="append", default=[], metavar="udp:HOST:PORT",
                    help="static UDP peer that gets every frame from the start (repeatable)")
    ap.add_argument("--wind-log", type=Path, default=DEFAULT_WIND_LOG, help="wind log to replay")
    ap.add_argument("--speedup", type=float, default=1.0, help="simulated seconds per wall second")
    ap.add_argument("--sysid", type=int, default=1, help="MAVLink system id (1..255)")
    ap.add_argument("--signing-key", type=Path, default=None, help="MAVLink 2 signing key file")
    ap.add_argument("--allow-unsigned", action="store_true",
                    help="with a signing key: sign outgoing frames but accept unsigned ones")
    ap.add_argument("--seed", type=int, default=0, help="random seed (wind structure, turbulence, sensors)")
    ap.add_argument("--duration-s", type=float, default=None, help="stop after this much simulated time")
    ap.add_argument("--config", type=Path, default=None, help="simulator config (default configs/sim.toml)")
    ap.add_argument("--physics-hz", type=float, default=50.0, help="physics rate in simulated time")
    default_profile = os.environ.get("EWR_SIM_PROFILE", CLI_DEFAULT_PROFILE)
    ap.add_argument("--profile", choices=("ardupilot", "px4", "legacy"), default=default_profile,
                    help=f"autopilot to imitate on the wire (default {default_profile}; the EWR_SIM_PROFILE "
                         f"environment variable sets the default)")
    ap.add_argument("--quiet", action="store_true", help="print only errors")
    return ap


def _load_config(path: Path | None):
    from sim_bridge.params import DEFAULT_SIM_CONFIG, SimConfig, load_sim_config

    if path is None and not Path(DEFAULT_SIM_CONFIG).exists():
        return SimConfig()
    return load_sim_config(path)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from sim_bridge.autopilot.vehicle import MavlinkVehicle, load_signing_key, parse_sim_endpoint
    from sim_bridge.wind.logs import read_wind_log

    udp = tcp = None
    try:
        if not args.listen and not args.send_to:   # `ewr sim` + `ewr agent` on their defaults: no shared port
            args.send_to = [DEFAULT_SEND_TO]
        for spec in args.listen or [DEFAULT_LISTEN]:
            kind, host, port = parse_sim_endpoint(spec)
            if kind == "udp":
                udp = (host, port)
            else:
                tcp = (host, port)
        send_to = []
        for spec in args.send_to:
            kind, host, port = parse_sim_endpoint(spec)
            if kind != "udp":
                raise ValueError(f"--send-to {spec!r}: only udp peers")
            send_to.append((host, port))
        if args.tcp:
            if udp is None:
                raise ValueError("--tcp needs a udp --listen address")
            tcp = udp
        if not (1 <= args.sysid <= 255):
            raise ValueError(f"--sysid {args.sysid}: must be 1..255")
        if not (args.speedup > 0):
            raise ValueError(f"--speedup {args.speedup}: must be > 0")
        key = load_signing_key(args.signing_key) if args.signing_key is not None else None
    except (ValueError, OSError) as exc:
        print(f"ewr sim: error: {exc}", file=sys.stderr)
        return 2
    from agent.core.errors import EwrError

    try:
        cfg = _load_config(args.config)
        series = read_wind_log(args.wind_log)
        core = MavlinkVehicle(cfg, series, sysid=args.sysid, seed=args.seed, speedup=args.speedup,
                              physics_hz=args.physics_hz, signing_key=key, require_signing=not args.allow_unsigned,
                              profile=args.profile)
    except (EwrError, ValueError, OSError) as exc:
        print(f"ewr sim: error: {exc}", file=sys.stderr)
        return 2
    return asyncio.run(_serve(core, udp, tcp, send_to, args))


async def _serve(core, udp, tcp, send_to, args) -> int:
    from sim_bridge.autopilot.vehicle import VehicleServer

    server = VehicleServer(core, udp=udp, tcp=tcp, send_to=send_to)
    try:
        await server.start()
    except OSError as exc:
        print(f"ewr sim: error: cannot bind: {exc}", file=sys.stderr)
        await server.aclose()
        return 2
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, server.stop)
        except (NotImplementedError, RuntimeError):      # pragma: no cover - non-Unix
            pass
    if not args.quiet:
        where = []
        if server.udp_address:
            where.append(f"udp:{server.udp_address[0]}:{server.udp_address[1]}")
        if server.tcp_address:
            where.append(f"tcp:{server.tcp_address[0]}:{server.tcp_address[1]}")
        print(f"ewr sim: listening {' '.join(where)}"
              + (f" sending to {' '.join(f'udp:{h}:{p}' for h, p in send_to)}" if send_to else "")
              + f" sysid {core.sysid} profile {core.profile.name} speedup {core.speedup:g} signing {'required' if core.signing_required else 'on' if core.signing_enabled else 'off'}"
              + f" wind-log {args.wind_log}", flush=True)
    try:
        await server.run(args.duration_s)
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.remove_signal_handler(sig)
            except (NotImplementedError, RuntimeError):  # pragma: no cover
                pass
        await server.aclose()
    if not args.quiet:
        print(f"ewr sim: stopped at t_sim {core.sim_time:.1f} s, mode {core.mode_name}, "
              f"{'crashed' if core.state.crashed else 'armed' if core.state.armed else 'disarmed'}; "
              f"{core.rejection_report()}", flush=True)
    return 0

