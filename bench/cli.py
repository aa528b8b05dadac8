"""``ewr bench <name>``: benchmarks live apart from tests and print ratios against references measured in the same run."""

from __future__ import annotations

import importlib
import sys

BENCHES = {
    "planning": "bench.planning",
    "sim": "bench.sim",
    "agent": "bench.agent",
    "fleet": "bench.fleet",
    "estimator": "bench.estimator",
    "coverage": "bench.coverage",
    "campaign": "bench.campaign",
    "winds": "bench.winds",
    "claim": "bench.claim",
    "lambda": "bench.lambda_choices",
    "refusals": "bench.refusals",
    "energy": "bench.energy",
    "certificate": "bench.certificate",
    "budget": "bench.budget",
}


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in BENCHES:
        print(f"usage: ewr bench {{{'|'.join(BENCHES)}}} [options]", file=sys.stderr)
        return 2
    return int(importlib.import_module(BENCHES[argv[0]]).main(argv[1:]) or 0)
