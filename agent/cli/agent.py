"""``ewr agent``: the companion agent against a real or simulated autopilot over MAVLink.

``--mavlink``: ``udpin:HOST:PORT`` (listen; locks onto the first valid vehicle HEARTBEAT), ``udpout:HOST:PORT``,
``tcp:HOST:PORT`` (ArduPilot SITL: ``tcp:127.0.0.1:5760``) or ``serial:DEVICE:BAUD``. SIGTERM / Ctrl-C end
the run in the failsafe (RTL, wait for touchdown); a second one hands the vehicle over at once.
Exit codes: 0 every sortie ended well; 1 a return failure or nothing flown; 2 a usage/configuration
error; 3 the run ended in the failsafe (the reason is in the flight log and on stderr).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import signal
import sys
from pathlib import Path

from agent.runtime.config import load_agent_config
from agent.adapters.toml_config import load_model_params


async def _run(agent, connect_timeout_s: float):
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        try:
            loop.add_signal_handler(sig, agent.request_stop, signal.Signals(sig).name)
        except (NotImplementedError, RuntimeError):  # pragma: no cover - non-Unix
            pass
    try:
        return await agent.run(connect_timeout_s=connect_timeout_s)
    finally:
        for sig in (signal.SIGTERM, signal.SIGINT):
            try:
                loop.remove_signal_handler(sig)
            except (NotImplementedError, RuntimeError):  # pragma: no cover
                pass


def main(argv: list[str] | None = None) -> int:
    from agent.runtime.agent import Agent
    from agent.runtime.warmup import prewarm

    ap = argparse.ArgumentParser(prog="ewr agent", description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", type=Path, default=None, help="agent config (default configs/agent.toml)")
    ap.add_argument("--model-config", type=Path, default=None, help="UAV/planner config (default configs/uav.toml)")
    ap.add_argument("--mavlink", default="udpin:127.0.0.1:14540",
                    help="udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT or serial:DEVICE:BAUD")
    ap.add_argument("--flight-log", default=None, help="JSONL flight log (default from the config)")
    ap.add_argument("--connect-timeout-s", type=float, default=30.0)
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    cfg, params = load_agent_config(args.config), load_model_params(args.model_config)
    from agent.adapters.mavlink_link import parse_endpoint

    parse_endpoint(args.mavlink)            # a bad endpoint is a usage error before anything starts
    prewarm(cfg, params)                    # JIT / cache load before the event loop: never inside it
    agent = Agent(cfg, params, args.mavlink, flight_log=args.flight_log)
    results = asyncio.run(_run(agent, args.connect_timeout_s))
    print(json.dumps({"results": results, "counters": agent.counters, "failsafes": agent.failsafe_reasons,
                      "loop": agent.stall.report() if agent.stall else None,
                      "link_rejected": dict(agent.link.stats.rejected) if agent.link else {}}, indent=2))
    if agent.failsafe_reasons:
        print(f"ewr agent: ended in the failsafe: {agent.failsafe_reasons[0]}", file=sys.stderr)
    return agent.exit_code


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
