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

DEFAULT_FLEET_CONFIG = CONFIG_DIR / "fleet.toml"

_MODES = ("peer", "client", "router")
_ENDPOINT_RE = re.compile(r"(tcp|udp|tls|quic|ws)/[^\s/]+:\d{1,5}\Z")


def _check_endpoints(key: str, eps: tuple[str, ...]) -> None:
    for e in eps:
        check(bool(_ENDPOINT_RE.match(e)), key, f"{e!r} is not a Zenoh endpoint like 'tcp/127.0.0.1:7447'")


@dataclasses.dataclass(frozen=True)
class FleetParams:
    name: str = "ewr"                   # key prefix ewr/<name>/...

    def __post_init__(self) -> None:
        check(bool(re.fullmatch(r"[A-Za-z0-9_-]{1,64}", self.name)), "name",
              f"{self.name!r}: use 1-64 characters of [A-Za-z0-9_-]")


@dataclasses.dataclass(frozen=True)
class NetworkParams:
    """Zenoh sessions of the two roles. Loopback default: peers, the coordinator listens, agents connect."""

    coordinator_mode: str = "peer"
    coordinator_listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    coordinator_connect: tuple[str, ...] = ()
    agent_mode: str = "peer"
    agent_listen: tuple[str, ...] = ()
    agent_connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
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

    def __post_init__(self) -> None:
        check(1 <= self.telemetry_size <= 1_000_000, "telemetry_size", f"{self.telemetry_size} must be 1..1e6")
        check(1 <= self.lossless_warn <= 100_000_000, "lossless_warn", f"{self.lossless_warn} must be >= 1")
        for key in ("delivery_size", "query_size", "liveliness_size", "event_burst"):
            v = getattr(self, key)
            check(1 <= v <= 1_000_000, key, f"{v} must be 1..1000000")
        check_finite_range("event_rate_per_s", self.event_rate_per_s, 0.0, 1e6, lo_open=True)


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
    """Zenoh link security (TLS with client certificates, user/password, access control).

    Paths are relative to the working directory; in agent paths ``{id}`` is the UAV id.
    ``ewr certs --out DIR --uavs N`` writes every file named here (see agent/fleet/security.py).
    """

    tls: bool = False                         # mutual TLS: every endpoint must be tls/...
    ca_certificate: str = ""                  # the fleet CA (PEM) both sides trust
    coordinator_certificate: str = ""
    coordinator_private_key: str = ""
    agent_certificate: str = ""               # e.g. "certs/uav{id}.pem"
    agent_private_key: str = ""               # e.g. "certs/uav{id}.key"
    usrpwd: bool = False                      # Zenoh user/password authentication as well
    coordinator_users_file: str = ""          # user:password lines the coordinator accepts
    agent_user: str = "uav-{id}"
    agent_password_file: str = ""             # e.g. "certs/uav{id}.password" (one line)
    acl: bool = False                         # the coordinator's session enforces the fleet ACL
    acl_by: str = "cert"                      # ACL subjects by "cert" common name, "user" name or "both"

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
        if self.security.tls:
            n = self.network
            for key in ("coordinator_listen", "coordinator_connect", "agent_listen", "agent_connect"):
                for e in getattr(n, key):
                    if not e.startswith("tls/"):
                        raise ConfigError(f"[network] {key}: {e!r} is not a tls/ endpoint, but [security] tls = true")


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


def loopback_config(port: int, *, fleet: str = "ewr", ledger_path: str | Path = "out/fleet/ledger.sqlite",
                    base: FleetConfig | None = None, **rates: float) -> FleetConfig:
    """Peers on 127.0.0.1: the coordinator listens on ``port``, agents connect to it (tests, bench, demo)."""
    base = base or FleetConfig()
    ep = f"tcp/127.0.0.1:{int(port)}"
    net = dataclasses.replace(base.network, coordinator_mode="peer", coordinator_listen=(ep,),
                              coordinator_connect=(), agent_mode="peer", agent_listen=(), agent_connect=(ep,),
                              multicast_scouting=False)
    return dataclasses.replace(base, fleet=FleetParams(fleet), network=net,
                               ledger=dataclasses.replace(base.ledger, path=str(ledger_path)),
                               rates=dataclasses.replace(base.rates, **rates))


def router_config(port: int, *, fleet: str = "ewr", ledger_path: str | Path = "out/fleet/ledger.sqlite",
                  base: FleetConfig | None = None, **rates: float) -> FleetConfig:
    """The deployment shape on one host: the coordinator's session is the router, agents are clients."""
    base = base or FleetConfig()
    ep = f"tcp/127.0.0.1:{int(port)}"
    net = dataclasses.replace(base.network, coordinator_mode="router", coordinator_listen=(ep,),
                              coordinator_connect=(), agent_mode="client", agent_listen=(), agent_connect=(ep,),
                              multicast_scouting=False)
    return dataclasses.replace(base, fleet=FleetParams(fleet), network=net,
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
                         acl=acl, acl_by="both" if usrpwd else "cert")
    return dataclasses.replace(base, fleet=FleetParams(fleet), network=net, security=sec,
                               ledger=dataclasses.replace(base.ledger, path=str(ledger_path)),
                               rates=dataclasses.replace(base.rates, **rates))
