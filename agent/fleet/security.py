"""Zenoh fleet security: a dev CA and per-UAV / coordinator certificates, user/password files, and the
access-control (ACL) config that binds each UAV to its own keys.

Identities: the coordinator's certificate has common name ``coordinator`` (and the hosts it listens on
as subject alternative names, since clients verify the name they dial); UAV ``k``'s has common name
``uav-<k>`` and is a client certificate. Zenoh's ACL matches ``cert_common_names`` (TLS) and
``usernames`` (user/password), so :func:`fleet_acl` can say, per UAV:

* **ingress** (what UAV ``k`` may send the coordinator): ``put`` on ``ewr/<fleet>/uav/<k>/{status,wind,
  plan,delivery}``; its liveliness token ``ewr/<fleet>/alive/uav/<k>``; subscriptions to the truck
  state and plan, the fleet wind, its own ``uav/<k>/assignments`` and ``uav/<k>/ack``; a liveliness
  subscription to ``alive/coordinator``. Nothing else: no ledger query, no other UAV's keys, no
  ``**`` subscription (a wider key expression than a rule's is not a match, so it is denied);
* **egress** (what the coordinator sends UAV ``k``): puts on exactly those subscribed keys, and the
  coordinator's own declarations (so the UAV routes its publications to it).

Everything else is denied (``default_permission = "deny"``). :func:`generate_fleet_pki` writes the
files ``ewr certs`` produces.
"""

from __future__ import annotations

import dataclasses
import datetime
import ipaddress
import json
import os
import secrets
from pathlib import Path

from agent.core.errors import ConfigError

__all__ = ["uav_common_name", "COORDINATOR_CN", "generate_fleet_pki", "FleetPki", "fleet_acl", "write_private"]

COORDINATOR_CN = "coordinator"
UAV_READ_TOPICS = ("truck/state", "truck/plan", "fleet_wind")
UAV_WRITE_TOPICS = ("status", "wind", "plan", "delivery")


def uav_common_name(uav_id: int) -> str:
    """The certificate common name (and the user name) of UAV ``uav_id``."""
    return f"uav-{int(uav_id)}"


def write_private(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` readable by its owner only (0600), created that way (no window)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.write(fd, data)
    finally:
        os.close(fd)
    os.chmod(path, 0o600)


@dataclasses.dataclass(frozen=True)
class FleetPki:
    """Paths of a generated fleet PKI (see :func:`generate_fleet_pki`)."""

    out_dir: Path
    ca_cert: Path
    coordinator_cert: Path
    coordinator_key: Path
    uav_certs: tuple[Path, ...]
    uav_keys: tuple[Path, ...]
    uav_passwords: tuple[Path, ...]
    dictionary: Path

    def uav_cert(self, k: int) -> Path:
        return self.uav_certs[k]


def _crypto():
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
    except ImportError:  # pragma: no cover - depends on the environment
        raise ConfigError("ewr certs needs the 'cryptography' package (pip install cryptography)") from None
    return x509, hashes, serialization, ec, ExtendedKeyUsageOID, NameOID


def _pem_key(key) -> bytes:
    _, _, serialization, _, _, _ = _crypto()
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _cert(subject_cn: str, key, issuer_name, issuer_key, *, ca: bool, server: bool, sans: list, days: int):
    x509, hashes, serialization, ec, EKU, NameOID = _crypto()
    now = datetime.datetime.now(datetime.timezone.utc)
    b = (x509.CertificateBuilder()
         .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, subject_cn)]))
         .issuer_name(issuer_name or x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, subject_cn)]))
         .public_key(key.public_key())
         .serial_number(x509.random_serial_number())
         .not_valid_before(now - datetime.timedelta(minutes=5))
         .not_valid_after(now + datetime.timedelta(days=days))
         .add_extension(x509.BasicConstraints(ca=ca, path_length=0 if ca else None), critical=True))
    if ca:
        b = b.add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                          content_commitment=False, key_encipherment=False, data_encipherment=False,
                                          key_agreement=False, encipher_only=False, decipher_only=False),
                            critical=True)
    else:
        b = b.add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=False, crl_sign=False,
                                          content_commitment=False, key_encipherment=False, data_encipherment=False,
                                          key_agreement=True, encipher_only=False, decipher_only=False),
                            critical=True)
        usages = [EKU.CLIENT_AUTH] + ([EKU.SERVER_AUTH] if server else [])
        b = b.add_extension(x509.ExtendedKeyUsage(usages), critical=False)
    if sans:
        b = b.add_extension(x509.SubjectAlternativeName(sans), critical=False)
    return b.sign(issuer_key or key, hashes.SHA256())


def generate_fleet_pki(out_dir: str | Path, n_uavs: int, *, hosts: tuple[str, ...] = ("127.0.0.1", "localhost"),
                       days: int = 30, ca_name: str = "EWR dev fleet CA") -> FleetPki:
    """A dev CA and certificates for a coordinator and ``n_uavs`` UAVs, plus user/password files.

    Writes into ``out_dir``: ``ca.pem`` (the trust root; its key ``ca.key``), ``coordinator.pem`` /
    ``coordinator.key`` (SANs = ``hosts``, server and client use), ``uav<k>.pem`` / ``uav<k>.key``,
    ``uav<k>.password`` (random) and ``users.txt`` (``user:password`` lines, the coordinator's Zenoh
    user/password dictionary). Keys and passwords are 0600. ECDSA P-256, valid ``days`` days.
    """
    if isinstance(n_uavs, bool) or not isinstance(n_uavs, int) or not 1 <= n_uavs <= 10_000:
        raise ConfigError(f"ewr certs: --uavs {n_uavs!r} must be an integer 1..10000")
    if not 1 <= int(days) <= 3650:
        raise ConfigError(f"ewr certs: --days {days!r} must be 1..3650")
    x509, _, serialization, ec, _, _ = _crypto()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sans = []
    for h in hosts:
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            if not h or any(c.isspace() for c in h):
                raise ConfigError(f"ewr certs: --host {h!r} is neither an IP address nor a host name") from None
            sans.append(x509.DNSName(h))
    pem = serialization.Encoding.PEM
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = _cert(ca_name, ca_key, None, None, ca=True, server=False, sans=[], days=days)
    write_private(out / "ca.key", _pem_key(ca_key))
    (out / "ca.pem").write_bytes(ca.public_bytes(pem))
    co_key = ec.generate_private_key(ec.SECP256R1())
    co = _cert(COORDINATOR_CN, co_key, ca.subject, ca_key, ca=False, server=True, sans=sans, days=days)
    write_private(out / "coordinator.key", _pem_key(co_key))
    (out / "coordinator.pem").write_bytes(co.public_bytes(pem))
    certs, keys, pws, users = [], [], [], []
    for k in range(n_uavs):
        key = ec.generate_private_key(ec.SECP256R1())
        # a UAV certificate also carries the hosts: in peer mode a UAV may be dialled too
        cert = _cert(uav_common_name(k), key, ca.subject, ca_key, ca=False, server=True, sans=sans, days=days)
        certs.append(out / f"uav{k}.pem")
        keys.append(out / f"uav{k}.key")
        pws.append(out / f"uav{k}.password")
        certs[-1].write_bytes(cert.public_bytes(pem))
        write_private(keys[-1], _pem_key(key))
        pw = secrets.token_urlsafe(24)
        write_private(pws[-1], (pw + "\n").encode())
        users.append(f"{uav_common_name(k)}:{pw}")
    co_pw = secrets.token_urlsafe(24)
    write_private(out / "coordinator.password", (co_pw + "\n").encode())
    users.append(f"{COORDINATOR_CN}:{co_pw}")
    write_private(out / "users.txt", ("\n".join(users) + "\n").encode())
    return FleetPki(out, out / "ca.pem", out / "coordinator.pem", out / "coordinator.key", tuple(certs), tuple(keys),
                    tuple(pws), out / "users.txt")


def fleet_acl(fleet: str, n_uavs: int, *, by: str = "cert") -> dict:
    """The Zenoh ``access_control`` section for a fleet of ``n_uavs`` UAVs (see the module docstring).

    ``by`` is ``"cert"`` (subjects by certificate common name), ``"user"`` (by user name) or
    ``"both"`` (a UAV must present the matching certificate *and* user name).
    """
    if by not in ("cert", "user", "both"):
        raise ConfigError(f"fleet_acl: by={by!r} must be 'cert', 'user' or 'both'")
    root = f"ewr/{fleet}"
    reads = [f"{root}/{t}" for t in UAV_READ_TOPICS]
    rules, subjects, policies = [], [], []

    def subject(sid: str, name: str) -> dict:
        s: dict = {"id": sid}
        if by in ("cert", "both"):
            s["cert_common_names"] = [name]
        if by in ("user", "both"):
            s["usernames"] = [name]
        return s

    for k in range(n_uavs):
        uk = f"{root}/uav/{k}"
        mine = [f"{uk}/{t}" for t in UAV_WRITE_TOPICS]
        rules += [
            {"id": f"uav{k}-put", "permission": "allow", "flows": ["ingress"], "messages": ["put"], "key_exprs": mine},
            {"id": f"uav{k}-token", "permission": "allow", "flows": ["ingress"], "messages": ["liveliness_token"],
             "key_exprs": [f"{root}/alive/uav/{k}"]},
            {"id": f"uav{k}-sub", "permission": "allow", "flows": ["ingress"], "messages": ["declare_subscriber"],
             "key_exprs": reads + [f"{uk}/ack", f"{uk}/assignments"]},
            {"id": f"uav{k}-alive-sub", "permission": "allow", "flows": ["ingress"],
             "messages": ["declare_liveliness_subscriber", "liveliness_query"],
             "key_exprs": [f"{root}/alive/coordinator"]},
            {"id": f"uav{k}-read", "permission": "allow", "flows": ["egress"], "messages": ["put"],
             "key_exprs": reads + [f"{uk}/ack", f"{uk}/assignments"]},
            {"id": f"uav{k}-see", "permission": "allow", "flows": ["egress"],
             "messages": ["declare_subscriber", "declare_queryable", "liveliness_token",
                          "declare_liveliness_subscriber"],
             "key_exprs": [f"{root}/**"]},
        ]
        subjects.append(subject(f"uav{k}", uav_common_name(k)))
        policies.append({"id": f"uav{k}", "rules": [r["id"] for r in rules[-6:]], "subjects": [f"uav{k}"]})
    # the coordinator as a client of a standalone router: the whole fleet tree, both ways
    rules.append({"id": "coordinator-all", "permission": "allow", "flows": ["ingress", "egress"],
                  "messages": ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                               "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"],
                  "key_exprs": [f"{root}/**"]})
    subjects.append(subject("coordinator", COORDINATOR_CN))
    policies.append({"id": "coordinator", "rules": ["coordinator-all"], "subjects": ["coordinator"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def acl_json5(fleet: str, n_uavs: int, *, by: str = "cert") -> str:
    """:func:`fleet_acl` as a Zenoh config fragment ``{access_control: {...}}`` (JSON is valid JSON5)."""
    return json.dumps({"access_control": fleet_acl(fleet, n_uavs, by=by)}, indent=1) + "\n"
