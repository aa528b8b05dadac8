"""``ewr certs``: a dev CA and per-UAV / coordinator certificates for Zenoh mutual TLS, user/password
files and the fleet's access-control config.

    ewr certs --out certs --uavs 3 [--host 192.168.10.1] [--fleet ewr] [--days 30]

``--out certs`` in the working directory is what the default ``configs/fleet.toml`` names (the fleet is
secure by default); ``configs/fleet_secure.toml`` is the deployment.

Writes ``ca.pem`` (+ ``ca.key``), ``coordinator.pem`` / ``.key`` / ``.password``, ``uav<k>.pem`` /
``.key`` / ``.password``, ``users.txt`` (the coordinator's user:password dictionary) and
``acl.json5`` (the Zenoh ``access_control`` section for a standalone router; the coordinator builds
the same one itself with ``[security] acl = true``). Keys and passwords are 0600. These are *dev*
credentials: a deployment keeps ``ca.key`` off the truck and the UAVs.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    from agent.fleet.security import acl_json5, generate_fleet_pki

    ap = argparse.ArgumentParser(prog="ewr certs", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, required=True, help="output folder (created)")
    ap.add_argument("--uavs", type=int, required=True, help="UAVs in the fleet (uav0 .. uav<N-1>)")
    ap.add_argument("--host", action="append", default=None,
                    help="an address or name the coordinator is dialled at (repeatable; default 127.0.0.1, localhost)")
    ap.add_argument("--fleet", default="ewr", help="fleet name for acl.json5 (the <name> in ewr/<name>/...)")
    ap.add_argument("--days", type=int, default=30, help="validity in days")
    ap.add_argument("--acl-by", choices=("cert", "user", "both"), default="cert",
                    help="acl.json5 subjects: certificate common names, user names or both")
    args = ap.parse_args(argv)
    hosts = tuple(args.host) if args.host else ("127.0.0.1", "localhost")
    from agent.fleet.messages import FleetKeys

    FleetKeys(args.fleet)  # a bad fleet name is an error naming it, before anything is written
    pki = generate_fleet_pki(args.out, args.uavs, hosts=hosts, days=args.days)
    (args.out / "acl.json5").write_text(acl_json5(args.fleet, args.uavs, by=args.acl_by))
    print(f"ewr certs: CA {pki.ca_cert}, coordinator {pki.coordinator_cert} (hosts {', '.join(hosts)}), "
          f"{args.uavs} UAV certificates uav0..uav{args.uavs - 1}, users {pki.dictionary}, "
          f"ACL {args.out / 'acl.json5'}; valid {args.days} days")
    print(f"  [security] tls = true, ca_certificate = \"{args.out}/ca.pem\", agent_certificate = "
          f"\"{args.out}/uav{{id}}.pem\", ... (configs/fleet.toml names certs/..., the default: --out certs)")
    return 0
