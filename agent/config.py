"""``configs/agent.toml``: the companion agent's link, timing, mission and wind-map settings."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from agent.adapters.toml_config import CONFIG_DIR, check, check_finite_range, load_sections
from agent.core.pipeline import WindMapParams  # noqa: F401  ([wind_map]: defined in the core, loaded here)
from agent.core.sortie import RecoursePolicy, SortiePolicy  # ([recourse]: defined in the core, loaded here)

DEFAULT_AGENT_CONFIG = CONFIG_DIR / "agent.toml"


@dataclasses.dataclass(frozen=True)
class LinkParams:
    vehicle_sysid: int = 1              # the autopilot's system id; frames from any other system are rejected
    vehicle_compid: int = 1
    heartbeat_period_s: float = 1.0     # our HEARTBEAT (MAV_TYPE_ONBOARD_CONTROLLER, component 191)
    heartbeat_timeout_s: float = 5.0    # vehicle lost after ~5 missed heartbeats (wall time)
    command_timeout_s: float = 0.5      # COMMAND_ACK timeout (MAVSDK's value), then resend with confirmation+1
    command_retries: int = 3
    mission_timeout_s: float = 1.5      # mission protocol: whole-transfer step timeout ...
    mission_retries: int = 5            # ... and retries
    signing_key_file: str = ""          # 32-byte MAVLink 2 signing key (hex or raw); "" = no signing
    require_signing: bool = False       # reject unsigned frames from the vehicle
    vehicle_address: str = ""           # HOST:PORT to pin the link to; "" = the vehicle lock (agent/runtime/link.py)
    move_after_silence_s: float = 2.0   # the lock follows the vehicle to a new address once the old one is silent
    signing_skew_s: float = 60.0        # a signed frame that locks or moves the lock: at most this behind the local clock
    standby_timeout_s: float = 30.0     # wait this long (wall) for a STANDBY/ACTIVE heartbeat before requesting streams
    stream_timeout_s: float = 3.0       # each requested stream must arrive within this (wall), else re-requested once
    disarm_retries: int = 3             # a refused disarm (MAV_RESULT_FAILED) is retried, then left to auto-disarm
    lost_handover_s: float = 600.0      # vehicle lost this long (wall): the failsafe ends the run, the autopilot's
                                        # own link-loss failsafe has the vehicle

    def __post_init__(self) -> None:
        check(1 <= self.vehicle_sysid <= 255, "vehicle_sysid", f"{self.vehicle_sysid} must be 1..255")
        check(0 <= self.vehicle_compid <= 255, "vehicle_compid", f"{self.vehicle_compid} must be 0..255")
        check_finite_range("heartbeat_period_s", self.heartbeat_period_s, 0.05, 10.0)
        check_finite_range("heartbeat_timeout_s", self.heartbeat_timeout_s, 0.5, 120.0)
        check_finite_range("command_timeout_s", self.command_timeout_s, 0.01, 30.0)
        check(0 <= self.command_retries <= 20, "command_retries", f"{self.command_retries} must be 0..20")
        check_finite_range("mission_timeout_s", self.mission_timeout_s, 0.05, 60.0)
        check(0 <= self.mission_retries <= 20, "mission_retries", f"{self.mission_retries} must be 0..20")
        check(isinstance(self.vehicle_address, str), "vehicle_address", "must be a string HOST:PORT")
        if self.vehicle_address:
            from agent.adapters.mavlink_link import parse_address

            parse_address(self.vehicle_address, "vehicle_address")
        check(not self.require_signing or bool(self.signing_key_file), "require_signing",
              "true needs signing_key_file (generate one with 'ewr keys generate')")
        check_finite_range("move_after_silence_s", self.move_after_silence_s, 0.1, 120.0)
        check_finite_range("signing_skew_s", self.signing_skew_s, 1.0, 86400.0)
        check_finite_range("standby_timeout_s", self.standby_timeout_s, 0.0, 600.0)
        check_finite_range("stream_timeout_s", self.stream_timeout_s, 0.1, 120.0)
        check(0 <= self.disarm_retries <= 20, "disarm_retries", f"{self.disarm_retries} must be 0..20")
        check_finite_range("lost_handover_s", self.lost_handover_s, 1.0, 1e6)


@dataclasses.dataclass(frozen=True)
class FlightParams:
    cruise_alt_m: float = 30.0          # relative altitude of every leg
    acceptance_radius_m: float = 12.0   # a waypoint is reached within this horizontal distance
    decision_period_s: float = 2.0      # re-check the margin along an edge at this vehicle-time period
    land_alt_m: float = 0.5             # below this relative altitude after NAV_LAND: landed
    sortie_timeout_s: float = 7200.0    # vehicle-time limit of one sortie (then RTL)
    swap_time_s: float = 0.0            # wait on the truck between sorties (vehicle time)
    converge_timeout_s: float = 120.0   # wait at most this long (vehicle time) for the wind estimate to converge
    reconverge_timeout_s: float = 30.0  # a later waypoint's decision on an unconverged estimate (after a link
                                        # loss): hover there at most this long (vehicle time) for it to re-converge
    launch: str = "airborne"            # "airborne": take off, hover, converge, decide (the autopilot's wind is
                                        # only an estimate in the air); "ground": converge and decide on the truck
    min_hover_s: float = 10.0           # airborne launch: hover at least this long (vehicle time) before deciding
    measure_before_launch: bool = True  # ... and until the UAV has measured its own wind variability at cruise height
    takeoff_retries: int = 5            # a refused arm/takeoff or a disarm before the climb (ArduCopter: EKF not
                                        # ready yet, DISARM_DELAY): re-arm and take off again this many times ...
    takeoff_retry_wait_s: float = 5.0   # ... this long apart (vehicle time)
    # wall-time limits of the waits on the autopilot, counted only while the link is up (a link loss
    # holds the wait, it does not use it up); past them the agent ends the sortie and reports it
    takeoff_timeout_s: float = 120.0
    land_timeout_s: float = 600.0
    rtl_timeout_s: float = 3600.0
    # progress watch along an edge (vehicle time): less than headway_min_m closer to the target over
    # headway_window_s, or more energy used than burn_factor x the edge's certified E + dE_W plus
    # burn_slack_wh, is a flight anomaly: RTL (LAND where it is when already returning without headway)
    headway_window_s: float = 60.0
    headway_min_m: float = 10.0
    burn_factor: float = 1.5
    burn_slack_wh: float = 3.0
    # before NAV_LAND: hold over the stop until within land_hold_radius_m and slower than land_hold_speed_m_s
    # (PX4 and ArduCopter land where they are), at most land_hold_timeout_s of vehicle time (then land anyway)
    land_hold_radius_m: float = 1.5
    land_hold_speed_m_s: float = 1.0
    land_hold_timeout_s: float = 60.0
    ready_timeout_s: float = 180.0      # wall: wait for position, home, estimator health and the pre-arm checks
    takeoff_confirm_s: float = 5.0      # vehicle time: a takeoff must show (landed_state or a climb) within this

    def __post_init__(self) -> None:
        check_finite_range("cruise_alt_m", self.cruise_alt_m, 2.0, 500.0)
        check_finite_range("land_hold_radius_m", self.land_hold_radius_m, 0.2, 50.0)
        check_finite_range("land_hold_speed_m_s", self.land_hold_speed_m_s, 0.05, 10.0)
        check_finite_range("land_hold_timeout_s", self.land_hold_timeout_s, 0.0, 3600.0)
        check_finite_range("ready_timeout_s", self.ready_timeout_s, 0.1, 1e5)
        check_finite_range("takeoff_confirm_s", self.takeoff_confirm_s, 0.5, 600.0)
        check_finite_range("acceptance_radius_m", self.acceptance_radius_m, 0.5, 200.0)
        check_finite_range("decision_period_s", self.decision_period_s, 0.05, 600.0)
        check_finite_range("land_alt_m", self.land_alt_m, 0.0, 10.0)
        check_finite_range("sortie_timeout_s", self.sortie_timeout_s, 10.0, 1e6)
        check_finite_range("swap_time_s", self.swap_time_s, 0.0, 1e5)
        check_finite_range("converge_timeout_s", self.converge_timeout_s, 0.0, 1e5)
        check_finite_range("reconverge_timeout_s", self.reconverge_timeout_s, 0.0, 3600.0)
        check(self.launch in ("airborne", "ground"), "launch", f"{self.launch!r} must be 'airborne' or 'ground'")
        check_finite_range("min_hover_s", self.min_hover_s, 0.0, 3600.0)
        check(isinstance(self.measure_before_launch, bool), "measure_before_launch",
              f"{self.measure_before_launch!r} must be true or false")
        check(isinstance(self.takeoff_retries, int) and 0 <= self.takeoff_retries <= 50, "takeoff_retries",
              f"{self.takeoff_retries} must be an integer 0..50")
        check_finite_range("takeoff_retry_wait_s", self.takeoff_retry_wait_s, 0.0, 600.0)
        for name in ("takeoff_timeout_s", "land_timeout_s", "rtl_timeout_s"):
            check_finite_range(name, getattr(self, name), 0.1, 1e5)
        check_finite_range("headway_window_s", self.headway_window_s, 1.0, 1e5)
        check_finite_range("headway_min_m", self.headway_min_m, 0.0, 1e4)
        check_finite_range("burn_factor", self.burn_factor, 1.0, 100.0)
        check_finite_range("burn_slack_wh", self.burn_slack_wh, 0.0, 1e4)

    def sortie_policy(self, *, converge_poll_s: float = 0.5, recheck: bool = True,
                      hold_redecide: bool = True) -> SortiePolicy:
        """This [flight] section as the core's sortie driver policy: the one constructor the agent
        (:class:`agent.runtime.sortie_host.SortieEffects`) and the campaign (``sim_bridge.experiments.fast_mission``)
        both call. ``recheck`` / ``hold_redecide``: re-check the flown edge / re-decide while early at a truck stop
        every ``decision_period_s`` (the campaign does not simulate the re-checks, which only log margins);
        ``converge_poll_s``: how often (vehicle time) convergence is checked while waiting for it."""
        period = self.decision_period_s
        return SortiePolicy(cruise_alt_m=self.cruise_alt_m, launch=self.launch, min_hover_s=self.min_hover_s,
                            measure_before_launch=self.measure_before_launch,
                            converge_timeout_s=self.converge_timeout_s, converge_poll_s=converge_poll_s,
                            reconverge_timeout_s=self.reconverge_timeout_s,
                            sortie_timeout_s=self.sortie_timeout_s, rtl_timeout_s=self.rtl_timeout_s,
                            recheck_period_s=period if recheck else None,
                            hold_redecide_period_s=period if hold_redecide else None)


@dataclasses.dataclass(frozen=True)
class ScenarioParams:
    customers: int = 10
    uavs: int = 2
    seed: int = 0
    uav_index: int = 0                  # which UAV of the scenario's assignment this agent flies
    max_sorties: int = 0                # 0 = all assigned customers
    depot_lat_lon_deg: tuple[float, ...] = ()   # the depot, the mission frame's origin; () = latched (agent/runtime/frame.py)

    def __post_init__(self) -> None:
        check(len(self.depot_lat_lon_deg) in (0, 2), "depot_lat_lon_deg",
              f"{list(self.depot_lat_lon_deg)} must be [] or [latitude, longitude]")
        if self.depot_lat_lon_deg:
            check_finite_range("depot_lat_lon_deg[0]", self.depot_lat_lon_deg[0], -90.0, 90.0)
            check_finite_range("depot_lat_lon_deg[1]", self.depot_lat_lon_deg[1], -180.0, 180.0)
        check(self.customers >= 1, "customers", f"{self.customers} must be >= 1")
        check(self.uavs >= 1, "uavs", f"{self.uavs} must be >= 1")
        check(0 <= self.uav_index < self.uavs, "uav_index", f"{self.uav_index} must be in 0..uavs-1")
        check(self.max_sorties >= 0, "max_sorties", f"{self.max_sorties} must be >= 0")


@dataclasses.dataclass(frozen=True)
class BatteryParams:
    """[battery]: the pack as the autopilot reports it (:mod:`agent.core.battery`)."""

    capacity_param: str = ""            # "" = BATT_CAPACITY (ArduPilot) / BAT1_CAPACITY (PX4), in mAh
    cells: int = 0                      # series cells; 0 = from the pack voltage (smallest count at 3.5-4.35 V/cell)
    cell_nominal_v: float = 3.7         # nominal cell voltage (LiPo label convention): E_pack = mAh x cells x this
    voltage_error_frac: float = 0.05    # current_consumed x nominal voltage vs the energy drawn: error bound
    capacity_tolerance_frac: float = 0.10   # |E_pack - E_max| / E_max above this is a preflight blocker
    param_timeout_s: float = 3.0        # wall time to read the capacity parameter (then: unknown, percent fallback)
    percent_error_frac: float = 0.15    # battery_remaining's error when no current sensor backs it (voltage-based)

    def __post_init__(self) -> None:
        check(isinstance(self.capacity_param, str) and len(self.capacity_param) <= 16, "capacity_param",
              f"{self.capacity_param!r} must be a parameter name of at most 16 characters")
        check(isinstance(self.cells, int) and 0 <= self.cells <= 24, "cells", f"{self.cells} must be 0..24")
        check_finite_range("cell_nominal_v", self.cell_nominal_v, 1.0, 5.0)
        check_finite_range("voltage_error_frac", self.voltage_error_frac, 0.0, 0.5)
        check_finite_range("capacity_tolerance_frac", self.capacity_tolerance_frac, 0.0, 1.0)
        check_finite_range("param_timeout_s", self.param_timeout_s, 0.1, 60.0)
        check_finite_range("percent_error_frac", self.percent_error_frac, 0.0, 1.0)


@dataclasses.dataclass(frozen=True)
class FleetSection:
    """[fleet]: join the truck coordinator over Zenoh (``ewr agent --fleet`` overrides ``config``)."""

    config: str = ""                    # a fleet config (configs/fleet.toml); "" = fly the scenario's assignment alone
    assignment_timeout_s: float = 30.0  # wall time to wait for the coordinator's assignment, then the scenario's

    def __post_init__(self) -> None:
        check(isinstance(self.config, str), "config", "must be a path string")
        check_finite_range("assignment_timeout_s", self.assignment_timeout_s, 0.1, 3600.0)


@dataclasses.dataclass(frozen=True)
class StatusParams:
    """[status]: the live status line on stderr while flying (``--quiet`` turns it off)."""

    tty_period_s: float = 1.0           # a TTY: one line redrawn in place at this wall-time period
    period_s: float = 10.0              # not a TTY (a journal, a file): one plain line at this period

    def __post_init__(self) -> None:
        check_finite_range("tty_period_s", self.tty_period_s, 0.1, 60.0)
        check_finite_range("period_s", self.period_s, 0.5, 3600.0)


@dataclasses.dataclass(frozen=True)
class FailsafeParams:
    """[failsafe]: touchdown on evidence, disarm on the ground (:mod:`agent.runtime.failsafe`)."""

    touchdown_hold_s: float = 3.0       # the ground evidence must hold this long (wall) before it counts
    touchdown_alt_m: float = 3.0        # relative altitude at or below this is "at ground height" (PX4 reports
                                        # ON_GROUND at +1.98 m; below home is ground too)
    touchdown_vz_m_s: float = 0.3       # |vertical speed| at or below this is "not climbing or sinking" (both
                                        # autopilots' final landing descent is 0.5-0.7 m/s)
    auto_disarm_wait_s: float = 10.0    # on the ground, armed: wait this long (wall) for the autopilot's auto-disarm
    force_disarm: bool = True           # a disarm refused disarm_retries + 1 times is forced (param2 21196), only
                                        # when landed_state ON_GROUND and the position agree
    reassert_period_s: float = 2.0      # the failsafe's RTL/LAND cancelled by another client (mode changed while
                                        # airborne, no pilot): re-commanded at most this often
    require_companion_loss_action: bool = False  # preflight "companion loss": BLOCK (not WARN) unless the
                                        # autopilot's own failsafe lands or returns when the agent falls silent

    def __post_init__(self) -> None:
        check_finite_range("touchdown_hold_s", self.touchdown_hold_s, 0.0, 120.0)
        check_finite_range("touchdown_alt_m", self.touchdown_alt_m, 0.1, 20.0)
        check_finite_range("touchdown_vz_m_s", self.touchdown_vz_m_s, 0.05, 5.0)
        check_finite_range("auto_disarm_wait_s", self.auto_disarm_wait_s, 0.0, 600.0)
        check(isinstance(self.force_disarm, bool), "force_disarm", "must be true or false")
        check_finite_range("reassert_period_s", self.reassert_period_s, 0.1, 60.0)
        check(isinstance(self.require_companion_loss_action, bool), "require_companion_loss_action",
              "must be true or false")


@dataclasses.dataclass(frozen=True)
class PilotParams:
    """[pilot]: mode awareness (:mod:`agent.runtime.pilot`): a mode the agent did not command is a takeover."""

    handback_modes: tuple[str, ...] = ("guided",)  # a pilot selecting one of these (agent mode names) hands control back
    takeover_grace_s: float = 3.0       # after the agent's own mode command the old mode may still show this long
    pilot_timeout_s: float = 300.0      # the pilot keeps control this long (wall): the agent's part ends (exit 6)
    certify_period_s: float = 5.0       # under a pilot: re-certify the return from where the vehicle is this often
    rc_stick_channels: tuple[int, ...] = (1, 2, 3, 4)   # RC_CHANNELS channels of the sticks (ArduPilot RCMAP_*)
    rc_deadband_us: float = 100.0       # a stick further than this from its rest (RC_CHANNELS, us) is a pilot's input
    rc_hold_s: float = 0.5              # ... for this long (wall); back within the deadband this long: released

    def __post_init__(self) -> None:
        modes = tuple(self.handback_modes)
        check(all(m in ("guided", "rtl", "land") for m in modes), "handback_modes",
              f"{list(modes)} must name modes among 'guided', 'rtl', 'land'")
        object.__setattr__(self, "handback_modes", modes)
        check_finite_range("takeover_grace_s", self.takeover_grace_s, 0.0, 60.0)
        check_finite_range("pilot_timeout_s", self.pilot_timeout_s, 1.0, 1e5)
        check_finite_range("certify_period_s", self.certify_period_s, 0.1, 600.0)
        chans = tuple(self.rc_stick_channels)
        check(len(chans) > 0 and all(isinstance(c, int) and 1 <= c <= 18 for c in chans), "rc_stick_channels",
              f"{list(chans)} must be RC channel numbers 1-18")
        object.__setattr__(self, "rc_stick_channels", chans)
        check_finite_range("rc_deadband_us", self.rc_deadband_us, 1.0, 1000.0)
        check_finite_range("rc_hold_s", self.rc_hold_s, 0.0, 60.0)


@dataclasses.dataclass(frozen=True)
class StreamWatchParams:
    """[streams]: the stream watchdog (:mod:`agent.runtime.watchdog`), per requested message."""

    stale_periods: float = 5.0          # a stream is stale after this many of its requested periods without a frame
    min_deadline_s: float = 1.0         # ... and never sooner than this (wall)
    slowed_frac: float = 0.5            # fewer than this fraction of the requested frames over rate_window_s: slowed
    rate_window_s: float = 3.0
    reassert_period_s: float = 1.0      # a stale or slowed stream's SET_MESSAGE_INTERVAL is re-sent this often
    unobserved_s: float = 10.0          # a needed stream not restored within this (wall): the vehicle is unobserved
                                        # (no decision on stale data; the failsafe brings it down)

    def __post_init__(self) -> None:
        check_finite_range("stale_periods", self.stale_periods, 1.0, 100.0)
        check_finite_range("min_deadline_s", self.min_deadline_s, 0.05, 60.0)
        check_finite_range("slowed_frac", self.slowed_frac, 0.0, 1.0)
        check_finite_range("rate_window_s", self.rate_window_s, 0.5, 120.0)
        check_finite_range("reassert_period_s", self.reassert_period_s, 0.1, 60.0)
        check_finite_range("unobserved_s", self.unobserved_s, 0.5, 600.0)


@dataclasses.dataclass(frozen=True)
class AgentConfig:
    link: LinkParams = dataclasses.field(default_factory=LinkParams)
    flight: FlightParams = dataclasses.field(default_factory=FlightParams)
    scenario: ScenarioParams = dataclasses.field(default_factory=ScenarioParams)
    wind_map: WindMapParams = dataclasses.field(default_factory=WindMapParams)
    battery: BatteryParams = dataclasses.field(default_factory=BatteryParams)
    fleet: FleetSection = dataclasses.field(default_factory=FleetSection)
    status: StatusParams = dataclasses.field(default_factory=StatusParams)
    failsafe: FailsafeParams = dataclasses.field(default_factory=FailsafeParams)
    pilot: PilotParams = dataclasses.field(default_factory=PilotParams)
    streams: StreamWatchParams = dataclasses.field(default_factory=StreamWatchParams)
    recourse: RecoursePolicy = dataclasses.field(default_factory=RecoursePolicy)   # a refused customer's recourse
    flight_log: str = "out/agent/flight.jsonl"


def load_agent_config(path: str | Path | None = None) -> AgentConfig:
    secs = load_sections(path or DEFAULT_AGENT_CONFIG, {"link": LinkParams, "flight": FlightParams,
                                                        "scenario": ScenarioParams, "wind_map": WindMapParams,
                                                        "battery": BatteryParams, "fleet": FleetSection,
                                                        "status": StatusParams, "failsafe": FailsafeParams,
                                                        "pilot": PilotParams, "streams": StreamWatchParams,
                                                        "recourse": RecoursePolicy})
    return AgentConfig(**secs)


def estimator_params(params, vehicle_sysid: int, path=None):
    """configs/estimator.toml (or ``path``) with the planner's confidence, taking telemetry from this
    agent's vehicle system id (the estimator rejects every other id)."""
    from agent.adapters.toml_config import CONFIG_DIR, load_sections
    from agent.core.estimation.params import SECTIONS, EstimatorParams

    p = Path(path) if path is not None else CONFIG_DIR / "estimator.toml"
    secs = load_sections(p, SECTIONS) if p.exists() else {}
    ep = EstimatorParams.from_sections(secs, confidence=params.planner.confidence)
    return dataclasses.replace(ep, input=dataclasses.replace(ep.input, expected_sysid=int(vehicle_sysid)))
