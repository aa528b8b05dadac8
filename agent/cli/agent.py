"""``ewr agent``: the companion agent against a real or simulated autopilot over MAVLink."""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import sys
from pathlib import Path

from agent.runtime.config import load_agent_config
from agent.adapters.toml_config import load_model_params


def main(argv: list[str] | None = None) -> int:
    from agent.runtime.agent import Agent

    ap = argparse.ArgumentParser(prog="ewr agent", description=__doc__)
    ap.add_argument("--config", type=Path, default=None, help="agent config (default configs/agent.toml)")
    ap.add_argument("--model-config", type=Path, default=None, help="UAV/planner config (default configs/uav.toml)")
    ap.add_argument("--mavlink", default="udpin:127.0.0.1:14540", help="udpin:HOST:PORT or udpout:HOST:PORT")
    ap.add_argument("--flight-log", default=None, help="JSONL flight log (default from the config)")
    ap.add_argument("--connect-timeout-s", type=float, default=30.0)
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    agent = Agent(load_agent_config(args.config), load_model_params(args.model_config), args.mavlink,
                  flight_log=args.flight_log)
    results = asyncio.run(agent.run(connect_timeout_s=args.connect_timeout_s))
    print(json.dumps({"results": results, "counters": agent.counters,
                      "link_rejected": dict(agent.link.stats.rejected)}, indent=2))
    return 0 if results and all(r["outcome"] != "return_failure" for r in results) else 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
