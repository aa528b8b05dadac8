"""``ewr keys``: MAVLink 2 signing keys for the companion link.

::

    ewr keys generate --out keys/uav1.key [--force]
    ewr keys provision --key keys/uav1.key --mavlink udpout:127.0.0.1:14550 [--sysid 1] [--compid 1]

``generate`` writes a fresh 32-byte key as 64 hex digits to a new file created with mode 0600 (it
refuses to overwrite one unless ``--force``) and prints its fingerprint, never the key.
``provision`` sends SETUP_SIGNING with that key over the link (the protocol has no ACK: it is resent
until the autopilot answers with a HEARTBEAT signed with the key, which proves the key took), then
exits 0; exit 1 if the autopilot never signs within ``--timeout-s``. Point ``signing_key_file`` of the
agent's ``[link]`` at the file and set ``require_signing = true`` (configs/agent.deploy.toml does).
"""

from __future__ import annotations

import argparse
import asyncio
import hashlib
import os
import secrets
import sys
import time
from pathlib import Path

from agent.core.errors import ConfigError


def fingerprint(key: bytes) -> str:
    """First 8 bytes of SHA-256(key), hex: names a key without revealing it."""
    return hashlib.sha256(key).hexdigest()[:16]


def generate_key_file(path: Path, force: bool = False) -> bytes:
    """Write a new random 32-byte key to ``path`` (hex, mode 0600); returns the key."""
    key = secrets.token_bytes(32)
    path.parent.mkdir(parents=True, exist_ok=True)
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if force else os.O_EXCL)
    try:
        fd = os.open(path, flags, 0o600)
    except FileExistsError:
        raise ConfigError(f"{path}: already exists (use --force to replace the key)") from None
    try:
        os.fchmod(fd, 0o600)   # also when replacing a file that had other permissions
        os.write(fd, (key.hex() + "\n").encode())
    finally:
        os.close(fd)
    return key


async def provision(spec: str, key: bytes, *, sysid: int = 1, compid: int = 1, timeout_s: float = 10.0,
                    source_system: int | None = None) -> dict:
    """Send SETUP_SIGNING(key) to the autopilot at ``spec`` until it sends a HEARTBEAT signed with ``key``."""
    from pymavlink.dialects.v20 import ardupilotmega as mav

    from agent.adapters.mavlink_link import MavlinkLink, check_signature_hmac_first, open_link, signing_timestamp_now
    import types

    state = {"heartbeat": False, "signed": False}

    def on_message(m) -> None:
        if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == compid:
            state["heartbeat"] = True
            if getattr(m, "_signed", False):
                state["signed"] = True

    link: MavlinkLink = await open_link(spec, on_message, source_system=source_system or sysid,
                                        target_system=sysid, target_component=compid)
    # verify (but do not require) signatures with the new key: a signed heartbeat proves the autopilot has it
    link.mav.signing.secret_key = key
    link.mav.signing.link_id = 0
    link.mav.signing.sign_outgoing = False
    link.mav.signing.timestamp = signing_timestamp_now()
    link.mav.signing.allow_unsigned_callback = lambda _mav, _msgid: True
    link.mav.check_signature = types.MethodType(check_signature_hmac_first, link.mav)
    t_end = time.monotonic() + timeout_s
    sent = 0
    try:
        while time.monotonic() < t_end and not state["signed"]:
            hb = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0,
                                               mav.MAV_STATE_ACTIVE, 3)
            link.send(hb)
            if state["heartbeat"]:
                link.send(mav.MAVLink_setup_signing_message(sysid, compid, list(key), signing_timestamp_now()))
                sent += 1
            await asyncio.sleep(0.3)
    finally:
        link.close()
    return {"heard_vehicle": state["heartbeat"], "signed_heartbeat": state["signed"], "setup_signing_sent": sent,
            "rejected": dict(link.stats.rejected)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ewr keys", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("generate", help="write a new 32-byte signing key (hex, mode 0600)")
    g.add_argument("--out", type=Path, required=True)
    g.add_argument("--force", action="store_true", help="replace an existing key file")
    p = sub.add_parser("provision", help="send the key to the autopilot with SETUP_SIGNING")
    p.add_argument("--key", type=Path, required=True)
    p.add_argument("--mavlink", required=True, help="udpout:HOST:PORT, udpin:HOST:PORT, tcp:HOST:PORT or serial:DEV:BAUD")
    p.add_argument("--sysid", type=int, default=1)
    p.add_argument("--compid", type=int, default=1)
    p.add_argument("--timeout-s", type=float, default=10.0)
    args = ap.parse_args(argv)
    if args.cmd == "generate":
        key = generate_key_file(args.out, args.force)
        print(f"wrote {args.out} (mode 0600), key fingerprint {fingerprint(key)}")
        return 0
    from agent.adapters.mavlink_link import load_signing_key

    key = load_signing_key(args.key, "--key")   # missing / unreadable / malformed: ConfigError with the fix
    mode = args.key.stat().st_mode & 0o777
    if mode & 0o077:
        print(f"ewr keys: warning: {args.key} is readable by others (mode {mode:o}); chmod 600 it", file=sys.stderr)
    r = asyncio.run(provision(args.mavlink, key, sysid=args.sysid, compid=args.compid, timeout_s=args.timeout_s))
    if r["signed_heartbeat"]:
        print(f"provisioned: the autopilot (sysid {args.sysid}) signs with key {fingerprint(key)}")
        return 0
    why = "no HEARTBEAT from the vehicle" if not r["heard_vehicle"] else \
        f"the autopilot did not start signing after {r['setup_signing_sent']} SETUP_SIGNING"
    print(f"ewr keys: error: not provisioned: {why} within {args.timeout_s:g} s", file=sys.stderr)
    return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
