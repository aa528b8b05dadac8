"""``ewr``: one console script, subcommands dispatched lazily so each loads only what it needs."""

from __future__ import annotations

import importlib
import sys

# subcommand -> (module, function, one-line help); the function takes argv (list[str]) and returns an exit code
COMMANDS: dict[str, tuple[str, str, str]] = {
    "demo": ("agent.cli.demo", "main", "the whole fleet on loopback: coordinator, N sim vehicles, N agents (main job)"),
    "mission": ("sim_bridge.cli.mission", "main", "fly one delivery scenario in fast simulated time under a real wind log (main job)"),
    "campaign": ("sim_bridge.cli.campaign", "main", "reproduce the paper's experiments: 'ewr campaign --config configs/paper.toml --out DIR'"),
    "coordinator": ("agent.cli.coordinator", "main", "truck-side fleet coordinator over Zenoh: 'ewr coordinator --config configs/fleet.toml'"),
    "wind": ("sim_bridge.cli.wind", "main", "wind-log tools: 'ewr wind inspect PATH', 'ewr wind fetch STATION START END', 'ewr wind synth --out PATH'"),
    "bench": ("bench.cli", "main", "benchmarks: 'ewr bench planning|sim [--json PATH]'"),
    "graph": ("agent.cli.graph", "main", "export a scenario's energy graph (GraphML / JSON)"),
    "agent": ("agent.cli.agent", "main", "companion agent: 'ewr agent --config configs/agent.toml --mavlink udpin:127.0.0.1:14540'"),
    "replay": ("agent.cli.replay", "main", "re-run the planning core on a flight log: 'ewr replay LOG'"),
    "sim": ("sim_bridge.cli.sim", "main", "simulated MAVLink vehicle: 'ewr sim --listen udp:127.0.0.1:18570 --send-to udp:127.0.0.1:14540 --wind-log PATH'"),
    "keys": ("agent.cli.keys", "main", "MAVLink 2 signing keys: generate (0600) and provision the autopilot with SETUP_SIGNING"),
    "certs": ("agent.cli.certs", "main", "dev CA and per-UAV / coordinator certificates for Zenoh TLS"),
    "calibrate": ("agent.cli.calibrate", "main", "fit the estimator's drag channel for an airframe from a MAVLink tlog"),
}


def _usage() -> str:
    lines = ["usage: ewr <command> [options]", "", "commands:"]
    lines += [f"  {name:<10} {help_}" for name, (_, _, help_) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"ewr: unknown command '{name}'\n\n{_usage()}", file=sys.stderr)
        return 2
    mod_name, func, _ = COMMANDS[name]
    from agent.core.errors import EwrError

    try:
        return int(getattr(importlib.import_module(mod_name), func)(rest) or 0)
    except EwrError as exc:
        print(f"ewr {name}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"ewr {name}: interrupted", file=sys.stderr)
        return 130
    except SystemExit:
        raise
    except Exception as exc:  # any other failure: one line, not a traceback (EWR_TRACEBACK=1 shows it)
        import os

        if os.environ.get("EWR_TRACEBACK"):
            raise
        print(f"ewr {name}: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
