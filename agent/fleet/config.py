"""``configs/fleet.toml``: fleet name, Zenoh endpoints per role, rates, queue sizes, ledger, mission.

Each section maps to a frozen dataclass; a missing section or key means the default, an unknown
key or a bad value is a :class:`ConfigError` naming the file, the section and the key (see
:mod:`agent.adapters.toml_config`). :func:`loopback_config` builds the test/bench configuration on a given port.
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

from agent.adapters.toml_config import CONFIG_DIR, check, check_finite_range, load_sections
from agent.core.errors import ConfigError
from agent.fleet.messages import MAX_PAYLOAD_BYTES

DEFAULT_FLEET_CONFIG = CONFIG_DIR / "fleet.toml"

_MODES = ("peer", "client", "router")
_ENDPOINT_RE = re.compile(r"(tcp|udp|tls|quic|ws)/[^\s/]+:\d{1,5}\Z")


def _check_endpoints(key: str, eps: tuple[str, ...]) -> None:
    for e in eps:
        check(bool(_ENDPOINT_RE.match(e)), key, f"{e!r} is not a Zenoh endpoint like 'tcp/127.0.0.1:7447'")


def _is_loopback(endpoint: str) -> bool:
    """Whether a Zenoh endpoint's host is a loopback address (127.0.0.0/8, ::1, localhost)."""
    import ipaddress

    host = endpoint.split("/", 1)[1].rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclasses.dataclass(frozen=True)
class FleetParams:
    name: str = "ewr"                   # key prefix ewr/<name>/...

    def __post_init__(self) -> None:
        check(bool(re.fullmatch(r"[A-Za-z0-9_-]{1,64}", self.name)), "name",
              f"{self.name!r}: use 1-64 characters of [A-Za-z0-9_-]")


@dataclasses.dataclass(frozen=True)
class NetworkParams:
    """Zenoh sessions of the two roles. Default: peers over mutual TLS on loopback, the coordinator listens,
    agents connect; a listener beyond loopback only with ``listen_beyond_loopback``."""

    coordinator_mode: str = "peer"
    coordinator_listen: tuple[str, ...] = ("tls/127.0.0.1:7447",)
    coordinator_connect: tuple[str, ...] = ()
    agent_mode: str = "peer"
    agent_listen: tuple[str, ...] = ()
    agent_connect: tuple[str, ...] = ("tls/127.0.0.1:7447",)
    listen_beyond_loopback: bool = False  # a *_listen endpoint off 127.0.0.0/8, ::1, localhost needs true
    multicast_scouting: bool = False    # off: explicit endpoints only (tests, demo, deployment)
    connect_timeout_ms: int = 10000     # opening a client session waits this long for its router
    retry_init_ms: int = 100            # reconnection back-off: first period ...
    retry_max_ms: int = 1000            # ... capped here
    lease_ms: int = 3000                # a silent link (no keep-alive) is declared dead after this

    def __post_init__(self) -> None:
        for role in ("coordinator", "agent"):
            mode = getattr(self, f"{role}_mode")
            check(mode in _MODES, f"{role}_mode", f"{mode!r} must be one of {_MODES}")
            _check_endpoints(f"{role}_listen", getattr(self, f"{role}_listen"))
            _check_endpoints(f"{role}_connect", getattr(self, f"{role}_connect"))
            if not self.listen_beyond_loopback:
                for e in getattr(self, f"{role}_listen"):
                    check(_is_loopback(e), f"{role}_listen",
                          f"{e!r} listens beyond loopback: name the interface's own address and set "
                          "[network] listen_beyond_loopback = true to accept peers from the network")
        check(self.agent_mode != "router", "agent_mode", "agents are peers or clients, not routers")
        check(bool(self.agent_connect) or self.agent_mode == "peer", "agent_connect",
              "a client session needs at least one router endpoint to connect to")
        check(100 <= self.connect_timeout_ms <= 600_000, "connect_timeout_ms",
              f"{self.connect_timeout_ms} must be 100..600000")
        check(10 <= self.retry_init_ms <= self.retry_max_ms <= 60_000, "retry_init_ms",
              "need 10 <= retry_init_ms <= retry_max_ms <= 60000")
        check(500 <= self.lease_ms <= 600_000, "lease_ms", f"{self.lease_ms} must be 500..600000")


@dataclasses.dataclass(frozen=True)
class RateParams:
    truck_state_period_s: float = 0.5   # coordinator: truck state
    resync_period_s: float = 2.0        # coordinator: truck plan + assignments (ledger echo) again
    fleet_wind_period_s: float = 1.0    # coordinator: fused fleet wind
    status_period_s: float = 0.2        # agent: status (5 Hz) -- the agent runtime's cadence
    ack_retry_period_s: float = 0.5     # agent: re-send an unacknowledged delivery event after this
    lost_grace_s: float = 3.0           # coordinator start: UAVs with in-flight rows and no token after this are lost

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            check_finite_range(f.name, getattr(self, f.name), 0.01, 3600.0)


@dataclasses.dataclass(frozen=True)
class QueueParams:
    telemetry_size: int = 256           # drop-oldest queues (status, wind, plans, truck state, fleet wind)
    lossless_warn: int = 10_000         # agent-side lossless queues are unbounded; depth above this is counted
    delivery_size: int = 1024           # coordinator: delivery events queued at most; a full queue refuses the newest
    event_rate_per_s: float = 20.0      # coordinator: delivery events per UAV per second (token bucket) ...
    event_burst: int = 100              # ... and at once; beyond, refused and counted (agents re-send until acked)
    query_size: int = 64                # coordinator: ledger queries queued at most (beyond: answered "busy")
    liveliness_size: int = 4096         # coordinator: liveliness changes queued at most
    telemetry_rate_per_s: float = 50.0  # coordinator: status + wind + plan messages per UAV identity per second ...
    telemetry_burst: int = 100          # ... and at once; beyond, refused and counted per identity
    uav_max_message_bytes: int = 65536  # coordinator: a UAV message larger than this is refused before it is copied
    uav_bytes_per_s: int = 262144       # coordinator: bytes per UAV identity per second, all its messages
                                        # (burst: one second's worth + one largest message)

    def __post_init__(self) -> None:
        check(1 <= self.telemetry_size <= 1_000_000, "telemetry_size", f"{self.telemetry_size} must be 1..1e6")
        check(1 <= self.lossless_warn <= 100_000_000, "lossless_warn", f"{self.lossless_warn} must be >= 1")
        for key in ("delivery_size", "query_size", "liveliness_size", "event_burst"):
            v = getattr(self, key)
            check(1 <= v <= 1_000_000, key, f"{v} must be 1..1000000")
        check_finite_range("event_rate_per_s", self.event_rate_per_s, 0.0, 1e6, lo_open=True)
        check_finite_range("telemetry_rate_per_s", self.telemetry_rate_per_s, 0.0, 1e6, lo_open=True)
        check(1 <= self.telemetry_burst <= 1_000_000, "telemetry_burst", f"{self.telemetry_burst} must be 1..1000000")
        check(1024 <= self.uav_max_message_bytes <= MAX_PAYLOAD_BYTES, "uav_max_message_bytes",
              f"{self.uav_max_message_bytes} must be 1024..{MAX_PAYLOAD_BYTES} (the schema's largest payload)")
        check(1024 <= self.uav_bytes_per_s <= 1 << 30, "uav_bytes_per_s", f"{self.uav_bytes_per_s} must be 1024..2^30")


@dataclasses.dataclass(frozen=True)
class LedgerParams:
    path: str = "out/fleet/ledger.sqlite"   # SQLite (WAL); relative paths are relative to the working directory
    max_seq_step: int = 1000                # an event_seq beyond last_event_seq + this is refused
    page_size: int = 200                    # ledger rows per query reply (at most 500: 256 KiB payloads)

    def __post_init__(self) -> None:
        check(bool(self.path), "path", "must not be empty")
        check(1 <= self.max_seq_step <= 1_000_000_000, "max_seq_step", f"{self.max_seq_step} must be 1..1e9")
        check(1 <= self.page_size <= 500, "page_size", f"{self.page_size} must be 1..500")


@dataclasses.dataclass(frozen=True)
class MissionParams:
    """The default mission when ``--scenario`` is not given: ``generate_scenario(customers, uavs, seed)``."""

    customers: int = 10
    uavs: int = 3
    seed: int = 0
    mission_id: str = ""                # "" = "s<seed>-c<customers>-u<uavs>"
    time_scale: float = 1.0             # mission seconds per wall second (accelerated demo > 1)

    def __post_init__(self) -> None:
        check(1 <= self.customers <= 100_000, "customers", f"{self.customers} must be >= 1")
        check(1 <= self.uavs <= 10_000, "uavs", f"{self.uavs} must be >= 1")
        check(self.seed >= 0, "seed", f"{self.seed} must be >= 0")
        check(self.mission_id == "" or bool(re.fullmatch(r"[A-Za-z0-9_.:-]{1,100}", self.mission_id)),
              "mission_id", f"{self.mission_id!r}: use [A-Za-z0-9_.:-]")
        check_finite_range("time_scale", self.time_scale, 0.0, 1e4, lo_open=True)


@dataclasses.dataclass(frozen=True)
class WindFusionParams:
    """Transport-side rules of the fleet wind; the fusion itself is ``FleetWindParams`` ([fleet_wind] of
    configs/estimator.toml, handed to the coordinator by the composition root)."""

    min_sigma_m_s: float = 0.1          # floor of a reported 1-sigma (a zero would dominate the fusion)

    def __post_init__(self) -> None:
        check_finite_range("min_sigma_m_s", self.min_sigma_m_s, 1e-3, 50.0)


@dataclasses.dataclass(frozen=True)
class SecurityParams:
    """Zenoh link security: mutual TLS, user/password and the coordinator's access control, on by default.

    Paths are relative to the working directory; in agent paths ``{id}`` is the UAV id.
    ``ewr certs --out certs --uavs N`` writes every file named here (see agent/fleet/security.py).
    Turning TLS or the ACL off is a plain, forgeable fleet: it needs ``insecure = true`` said explicitly.
    """

    tls: bool = True                          # mutual TLS: every endpoint must be tls/...
    ca_certificate: str = "certs/ca.pem"      # the fleet CA (PEM) both sides trust
    coordinator_certificate: str = "certs/coordinator.pem"
    coordinator_private_key: str = "certs/coordinator.key"
    agent_certificate: str = "certs/uav{id}.pem"
    agent_private_key: str = "certs/uav{id}.key"
    usrpwd: bool = True                       # Zenoh user/password authentication as well
    coordinator_users_file: str = "certs/users.txt"   # user:password lines the coordinator accepts
    agent_user: str = "uav-{id}"
    agent_password_file: str = "certs/uav{id}.password"   # one line
    acl: bool = True                          # the coordinator's session enforces the fleet ACL
    acl_by: str = "both"                      # ACL subjects by "cert" common name, "user" name or "both"
    insecure: bool = False                    # true: tls or acl may be off (any local peer can forge)

    def __post_init__(self) -> None:
        if self.tls:
            for key in ("ca_certificate", "coordinator_certificate", "coordinator_private_key",
                        "agent_certificate", "agent_private_key"):
                check(bool(getattr(self, key)), key, "must be set when tls = true (ewr certs writes the files)")
        if self.usrpwd:
            for key in ("coordinator_users_file", "agent_user", "agent_password_file"):
                check(bool(getattr(self, key)), key, "must be set when usrpwd = true")
        check(self.acl_by in ("cert", "user", "both"), "acl_by", f"{self.acl_by!r} must be 'cert', 'user' or 'both'")
        if self.acl:
            need = {"cert": self.tls, "user": self.usrpwd, "both": self.tls and self.usrpwd}[self.acl_by]
            check(need, "acl", f"acl_by = {self.acl_by!r} needs {'tls' if self.acl_by != 'user' else 'usrpwd'} = true"
                  " (the ACL names UAVs by their authenticated identity)")
        if not self.tls:
            check(self.insecure, "insecure", f"tls = false, acl = {str(self.acl).lower()}: a fleet without TLS "
                  "lets any local peer forge truck plans and events; set insecure = true to run it anyway (or "
                  "'ewr certs --out certs --uavs N' and keep the secure defaults)")

    @property
    def authenticated(self) -> bool:
        """Whether a UAV's keys are bound to its authenticated identity (TLS certificate / user + the ACL)."""
        return bool(self.acl and (self.tls or self.usrpwd))


INSECURE_WARNING = ("WARNING: plain Zenoh (--insecure): no TLS, no access control; any process on this host can "
                    "join the fleet, forge truck plans and flood the coordinator. For loopback experiments only.")


def security_files(security: SecurityParams, role: str, uav_id: int | None = None) -> dict[str, str]:
    """Every certificate, key and password file ``role`` ("coordinator" or "agent") needs, checked: it exists,
    is readable and parses (a PEM certificate, a PEM private key matching it, ``user:password`` lines, one
    password line). A :class:`ConfigError` with the key, the path and the fix otherwise: before any session."""
    who = "coordinator" if role == "coordinator" else "agent"
    keys = []
    if security.tls:
        keys += ["ca_certificate", f"{who}_certificate", f"{who}_private_key"]
    if security.usrpwd:
        keys.append("coordinator_users_file" if who == "coordinator" else "agent_password_file")
    out = {}
    for key in keys:
        raw = getattr(security, key)
        if "{id}" in raw and uav_id is None:
            raise ConfigError(f"[security] {key} = {raw!r}: needs a UAV id")
        out[key] = _read_checked(key, Path(raw.replace("{id}", str(uav_id))))[0]
    if security.tls:
        _check_pair(f"{who}_certificate", out[f"{who}_certificate"], f"{who}_private_key", out[f"{who}_private_key"])
    return out


def _fix(path) -> str:
    return (f"'ewr certs --out {Path(path).parent} --uavs N' writes the fleet's certificates, keys and passwords "
            "(keys 0600), or run a plain loopback experiment with --insecure")


def _read_checked(key: str, path: Path) -> tuple[str, bytes]:
    where = f"[security] {key}: {str(path)!r}"
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ConfigError(f"{where} not found (cwd {Path.cwd()}); {_fix(path)}") from None
    except IsADirectoryError:
        raise ConfigError(f"{where} is a directory, not a file; {_fix(path)}") from None
    except PermissionError:
        raise ConfigError(f"{where} is not readable by this user (uid {_uid()}); fix its owner/mode "
                          "(chown to the service user, chmod 600)") from None
    except OSError as exc:
        raise ConfigError(f"{where} cannot be read ({exc.strerror}); {_fix(path)}") from None
    kind = "certificate" if key.endswith("certificate") else "key" if key.endswith("private_key") else (
        "users" if key.endswith("users_file") else "password")
    text = data.decode("utf-8", errors="replace")
    if kind == "certificate":
        _parse_pem(where, data, "certificate", "-----BEGIN CERTIFICATE-----", path)
    elif kind == "key":
        _parse_pem(where, data, "private key", "PRIVATE KEY-----", path)
    elif kind == "users":
        lines = [ln for ln in text.splitlines() if ln.strip()]
        bad = next((i + 1 for i, ln in enumerate(lines) if ":" not in ln or not ln.split(":", 1)[1]), None)
        if not lines or bad is not None:
            raise ConfigError(f"{where} is malformed ({'empty' if not lines else f'line {bad} is not user:password'}); "
                              f"{_fix(path)}")
    else:
        pw = text.strip()
        if not pw or "\n" in pw:
            raise ConfigError(f"{where} must hold one non-empty line (the UAV's password); {_fix(path)}")
    return str(path), data


def _uid() -> str:
    import os

    return str(os.getuid()) if hasattr(os, "getuid") else "?"


def _parse_pem(where: str, data: bytes, what: str, marker: str, path: Path) -> None:
    if marker.encode() not in data:
        raise ConfigError(f"{where} is not a PEM {what} (no '{marker}' block); {_fix(path)}")
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import serialization
    except ImportError:   # the PEM block is all that can be checked without it
        return
    try:
        if what == "certificate":
            cert = x509.load_pem_x509_certificate(data)
            import datetime

            end = cert.not_valid_after_utc
            if end < datetime.datetime.now(datetime.timezone.utc):
                raise ConfigError(f"{where}: the certificate expired on {end:%Y-%m-%d %H:%M} UTC; {_fix(path)}")
        else:
            serialization.load_pem_private_key(data, password=None)
    except ConfigError:
        raise
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{where} is a malformed PEM {what} ({exc}); {_fix(path)}") from None


def _check_pair(cert_key: str, cert_path: str, key_key: str, key_path: str) -> None:
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import serialization
    except ImportError:
        return
    cert = x509.load_pem_x509_certificate(Path(cert_path).read_bytes())
    key = serialization.load_pem_private_key(Path(key_path).read_bytes(), password=None)
    pub = serialization.PublicFormat.SubjectPublicKeyInfo
    enc = serialization.Encoding.DER
    if cert.public_key().public_bytes(enc, pub) != key.public_key().public_bytes(enc, pub):
        raise ConfigError(f"[security] {key_key}: {key_path!r} is not the private key of {cert_key} {cert_path!r}; "
                          f"{_fix(key_path)}")


def check_security(cfg: "FleetConfig", role: str, uav_id: int | None = None) -> None:
    """The security files of ``role`` checked (see :func:`security_files`); nothing to check without TLS/usrpwd."""
    security_files(cfg.security, role, uav_id)


@dataclasses.dataclass(frozen=True)
class FleetConfig:
    fleet: FleetParams = dataclasses.field(default_factory=FleetParams)
    network: NetworkParams = dataclasses.field(default_factory=NetworkParams)
    rates: RateParams = dataclasses.field(default_factory=RateParams)
    queues: QueueParams = dataclasses.field(default_factory=QueueParams)
    ledger: LedgerParams = dataclasses.field(default_factory=LedgerParams)
    mission: MissionParams = dataclasses.field(default_factory=MissionParams)
    wind: WindFusionParams = dataclasses.field(default_factory=WindFusionParams)
    security: SecurityParams = dataclasses.field(default_factory=SecurityParams)

    def __post_init__(self) -> None:
        sec = self.security
        if not sec.acl and not sec.insecure and self.network.coordinator_mode != "client":
            # (a coordinator that is a client of a standalone router leaves the ACL to the router)
            raise ConfigError("[security] insecure: acl = false on a coordinator that accepts sessions lets every "
                              "certificate holder write any UAV's keys; set acl = true, or insecure = true to run "
                              "it anyway")
        if self.security.tls:
            n = self.network
            for key in ("coordinator_listen", "coordinator_connect", "agent_listen", "agent_connect"):
                for e in getattr(n, key):
                    if not e.startswith("tls/"):
                        raise ConfigError(f"[network] {key}: {e!r} is not a tls/ endpoint, but [security] tls = true"
                                          " (plain links: --insecure, or [security] tls = false and insecure = true)")
        else:
            for key in ("coordinator_listen", "coordinator_connect", "agent_listen", "agent_connect"):
                for e in getattr(self.network, key):
                    if e.startswith("tls/"):
                        raise ConfigError(f"[network] {key}: {e!r} is a tls/ endpoint, but [security] tls = false")


_SECTIONS = {"fleet": FleetParams, "network": NetworkParams, "rates": RateParams, "queues": QueueParams,
             "ledger": LedgerParams, "mission": MissionParams, "wind": WindFusionParams, "security": SecurityParams}


def load_fleet_config(path: str | Path | None = None) -> FleetConfig:
    """Load ``configs/fleet.toml`` (or ``path``); missing sections are the defaults."""
    path = path or DEFAULT_FLEET_CONFIG
    try:
        return FleetConfig(**load_sections(path, _SECTIONS))
    except ConfigError as exc:
        if str(exc).startswith("[network]"):
            raise ConfigError(f"{path}: {exc}") from None
        raise


PLAIN_SECURITY = SecurityParams(tls=False, usrpwd=False, acl=False, insecure=True)


def insecure_config(cfg: FleetConfig) -> FleetConfig:
    """``cfg`` with plain links (``--insecure``): no TLS, passwords or ACL, every tls/ endpoint made tcp/."""
    n = cfg.network

    def plain(eps):
        return tuple("tcp/" + e[4:] if e.startswith("tls/") else e for e in eps)

    net = dataclasses.replace(n, coordinator_listen=plain(n.coordinator_listen),
                              coordinator_connect=plain(n.coordinator_connect), agent_listen=plain(n.agent_listen),
                              agent_connect=plain(n.agent_connect))
    return dataclasses.replace(cfg, network=net, security=PLAIN_SECURITY)


def with_port(cfg: FleetConfig, port: int) -> FleetConfig:
    """``cfg`` with the port of every endpoint replaced by ``port`` (one host: tests, the demo)."""
    n = cfg.network

    def move(eps):
        return tuple(f"{e.rsplit(':', 1)[0]}:{int(port)}" for e in eps)

    net = dataclasses.replace(n, coordinator_listen=move(n.coordinator_listen),
                              coordinator_connect=move(n.coordinator_connect), agent_listen=move(n.agent_listen),
                              agent_connect=move(n.agent_connect))
    return dataclasses.replace(cfg, network=net)


def loopback_config(port: int, *, fleet: str = "ewr", ledger_path: str | Path = "out/fleet/ledger.sqlite",
                    base: FleetConfig | None = None, **rates: float) -> FleetConfig:
    """Plain (insecure) peers on 127.0.0.1: the coordinator listens on ``port``, agents connect to it (tests,
    bench, ``ewr demo --insecure``); the secure shape is :func:`tls_config`."""
    base = base or FleetConfig()
    ep = f"tcp/127.0.0.1:{int(port)}"
    net = dataclasses.replace(base.network, coordinator_mode="peer", coordinator_listen=(ep,),
                              coordinator_connect=(), agent_mode="peer", agent_listen=(), agent_connect=(ep,),
                              multicast_scouting=False)
    return dataclasses.replace(base, fleet=FleetParams(fleet), network=net, security=PLAIN_SECURITY,
                               ledger=dataclasses.replace(base.ledger, path=str(ledger_path)),
                               rates=dataclasses.replace(base.rates, **rates))


def router_config(port: int, *, fleet: str = "ewr", ledger_path: str | Path = "out/fleet/ledger.sqlite",
                  base: FleetConfig | None = None, **rates: float) -> FleetConfig:
    """The router shape on one host, plain (insecure): the coordinator's session is the router, agents are clients."""
    base = base or FleetConfig()
    ep = f"tcp/127.0.0.1:{int(port)}"
    net = dataclasses.replace(base.network, coordinator_mode="router", coordinator_listen=(ep,),
                              coordinator_connect=(), agent_mode="client", agent_listen=(), agent_connect=(ep,),
                              multicast_scouting=False)
    return dataclasses.replace(base, fleet=FleetParams(fleet), network=net, security=PLAIN_SECURITY,
                               ledger=dataclasses.replace(base.ledger, path=str(ledger_path)),
                               rates=dataclasses.replace(base.rates, **rates))


def tls_config(port: int, pki_dir: str | Path, *, fleet: str = "ewr", ledger_path: str | Path = "out/fleet/ledger.sqlite",
               mode: str = "peer", usrpwd: bool = True, acl: bool = True, base: FleetConfig | None = None,
               **rates: float) -> FleetConfig:
    """The secure shape on 127.0.0.1: mutual TLS on ``tls/127.0.0.1:<port>`` with the files ``ewr certs
    --out pki_dir`` wrote, user/password and the fleet ACL (``mode`` "router": agents are clients)."""
    base = base or FleetConfig()
    d = Path(pki_dir)
    ep = f"tls/127.0.0.1:{int(port)}"
    net = dataclasses.replace(base.network, coordinator_mode="router" if mode == "router" else "peer",
                              coordinator_listen=(ep,), coordinator_connect=(), agent_listen=(), agent_connect=(ep,),
                              agent_mode="client" if mode == "router" else "peer", multicast_scouting=False)
    sec = SecurityParams(tls=True, ca_certificate=str(d / "ca.pem"), coordinator_certificate=str(d / "coordinator.pem"),
                         coordinator_private_key=str(d / "coordinator.key"),
                         agent_certificate=str(d / "uav{id}.pem"), agent_private_key=str(d / "uav{id}.key"),
                         usrpwd=usrpwd, coordinator_users_file=str(d / "users.txt") if usrpwd else "",
                         agent_password_file=str(d / "uav{id}.password") if usrpwd else "",
                         acl=acl, acl_by="both" if usrpwd else "cert", insecure=not acl)
    return dataclasses.replace(base, fleet=FleetParams(fleet), network=net, security=sec,
                               ledger=dataclasses.replace(base.ledger, path=str(ledger_path)),
                               rates=dataclasses.replace(base.rates, **rates))
