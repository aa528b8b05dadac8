"""The asyncio companion agent: MAVLink telemetry in, EWR decisions out, one sortie after another.

Composition (the only place that picks implementations): a :class:`VehicleLink` (agent/runtime/link.py:
the lock on the vehicle, heartbeats, commands with the agent's own ACKs) over a :class:`MavlinkLink` (adapter), the
pure :class:`WindEstimator` and EWR planning core, a JSONL flight log (adapter), and the capabilities, each an
object given only the ports it uses (:mod:`agent.runtime.ports`, like MAVSDK's plugins):

    telemetry     VehicleTelemetry (telemetry.py) the vehicle's frames in: the view, stream arrivals, parameters,
                                                what the autopilot said, its boot clock and reboots; the waits
    frame         MissionGeometry (frame.py)    the MissionFrame port: the origin latched once, positions, nodes
    commands      VehicleCommands (commands.py) the Commands port: COMMAND_LONG / INT with the link's own ACK,
                                                DO_SET_MODE, DO_REPOSITION in the autopilot's frame, ``safe``
    sync_ctl      VehicleSync    (sync.py)      connection: identify, request the streams, wait for home
    watchdog_ctl  StreamWatchdog (watchdog.py)  stream deadlines, re-assertion, "unobserved"
    pilot_ctl     PilotControl   (pilot.py)     mode awareness, RC override, the command gate
    failsafe_ctl  Failsafe       (failsafe.py)  ground evidence, the one failsafe, the disarm
    launch_ctl    Launch         (launch.py)    ready, GUIDED, arm, takeoff, with the retries
    takeover_ctl  Takeover       (takeover.py)  a vehicle found in the air at start
    sortie_ctl    SortieEffects  (sortie_host.py) the sortie driver's effects: decide, reposition, arrive,
                                                divert, land, the cruise speed; the sortie's state
    pilot_flow    PilotFlow      (pilot.py)     the sortie under a pilot: certify, hand-back, resume

The telemetry and the Agent's check share the run's wait state explicitly (:class:`RunState`: the tick, the stop
request, the pending reboot). The Agent implements the SortieHooks, ReturnFlight, LaunchHooks and SortieServices
ports (the names that the status line, the preflight, the CLI and tests use on the Agent are thin
delegations: the sortie's to ``sortie_ctl``, ``view`` / ``wait_for`` / ``on_message`` / ... to ``telemetry``,
``origin`` / ``ne_of`` / ``latlon_of`` / ... to ``frame``,
``command``, ``set_mode``, ``goto`` and ``safe`` to ``commands``); nothing is a mixin on the Agent's state any
more. The capabilities'
rules are unit-tested on an in-process fake autopilot (tests/agent/runtime/fakes.py). Supervised tasks:
heartbeat out at 1 Hz, link watchdog, and the mission task, which is an explicit state machine
whose every step checks the previous result, failsafe first:

    connect -> streams -> GUIDED -> arm -> takeoff -> (decide -> reposition -> arrive)* -> land | RTL

Time: every estimator and planner call uses the vehicle's own clock (``time_boot_ms`` of its
telemetry), so the agent flies accelerated simulations unchanged; only link timeouts are wall time.
Failsafes: heartbeat lost -> hold (no command is sent blind), re-plan on reconnection; a stale
estimate -> eps_W and tau grow and the margins with them; no admissible edge -> return; no return
path -> RTL. Input never crashes the agent: the link drops and counts bad frames, the estimator
rejects and counts bad values.

One failsafe path (:meth:`Agent.failsafe`) ends every other failure: a refused or unanswered command,
an exception, a flight timeout, a loss of headway or an energy burn beyond the certificate when no divert
to a certified target exists (:meth:`SortieEffects.divert`), a vehicle left unobserved by a stale stream
(:mod:`agent.runtime.watchdog`), SIGTERM / SIGINT. It logs the reason; on the ground and armed it only
disarms; in the air it commands RTL (LAND where it is when that is the safer choice), falling back to the
mode change and then LAND if the autopilot refuses, re-asserts it if another client cancels it, and waits
(bounded by ``rtl_timeout_s``, holding while the link is lost) until the vehicle is on the ground on
consistent evidence (:mod:`agent.runtime.failsafe`) or, on a second stop request, handed over; only then
does the run end with a non-zero exit code (:attr:`Agent.exit_code`). A mode the agent did not command is a
pilot's (:mod:`agent.runtime.pilot`): the agent never fights it. An autopilot reboot
(its ``time_boot_ms`` jumps back, or a BOOT heartbeat) is re-synchronized instead: streams are
requested again, and a vehicle on the ground at a return target flies its sortie again (re-plan),
one still airborne lands.
"""

from __future__ import annotations

import asyncio
import dataclasses
import gc
import logging
import math
import time
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from agent.adapters import mavlink_events   # noqa: F401  (registers PX4's EVENT (410) in the dialect the link decodes)
from agent.adapters.mavlink_link import MavlinkLink, load_signing_key
from agent.config import AgentConfig, estimator_params
from agent.core.estimation.estimator import WindEstimator
from agent.core.mission import (Outcome, on_energy_exhausted, start_sortie)
from agent.core.params import ModelParams
from agent.core.planners import EWRPlanner
from agent.core.scenario import generate_scenario
from agent.core.step import graph_and_windows

from agent.adapters.flight_log import FlightLog, _json_default  # noqa: F401  (re-exported)
from agent.runtime.common import (STREAMS_BY_AUTOPILOT, STREAMS_COMMON, CommandError, FlightAnomaly,  # noqa: F401
                                  HandedOver, LinkLost, PilotTakeover, StopRequested, VehicleRebooted,  # noqa: F401
                                  VehicleUnobserved, _finite)
from agent.runtime.frame import _radii_m  # noqa: F401  (re-exported)
from agent.runtime.frame import MissionGeometry, initial_origin, start_node
from agent.runtime.commands import VehicleCommands
from agent.runtime.link import VehicleLink
from agent.runtime.preflight import PreflightBlocked, launch_checks, scenario_mismatch
from agent.runtime.preflight import speed_limit as preflight_speed_limit
from agent.runtime.failsafe import Failsafe
from agent.runtime.launch import Launch
from agent.runtime.pilot import PilotControl, PilotFlow
from agent.runtime.sortie_host import Diverted, SortieEffects
from agent.runtime.sync import VehicleSync
from agent.runtime.takeover import Takeover
from agent.runtime.telemetry import RunState, VehicleTelemetry
from agent.runtime.watchdog import StreamWatchdog

log = logging.getLogger(__name__)


def _commands_attr(name: str) -> Any:
    """The Commands object's (:class:`VehicleCommands`) ``name`` as the Agent's, read and written there: tests and
    the Agent's own connection code use ``agent.command`` / ``goto`` / ``set_mode`` / ``safe``, and a test that
    replaces one on the Agent (``agent.command = spy``) replaces it where every capability calls it."""
    return property(lambda self: getattr(self.commands, name),
                    lambda self, value: setattr(self.commands, name, value))


def _telemetry_attr(name: str) -> Any:
    """The Telemetry object's (:class:`VehicleTelemetry`) ``name`` as the Agent's, read and written there: tests,
    the preflight and the Agent's own connection code use ``agent.view`` / ``wait_for`` / ``on_message`` / ...,
    and a test that replaces one on the Agent (``agent.wait_for = short``) replaces it where every capability
    calls it."""
    return property(lambda self: getattr(self.telemetry, name),
                    lambda self, value: setattr(self.telemetry, name, value))


def _frame_attr(name: str) -> Any:
    """The mission frame's (:class:`MissionGeometry`) ``name`` as the Agent's, read and written there."""
    return property(lambda self: getattr(self.frame, name), lambda self, value: setattr(self.frame, name, value))


def _run_attr(name: str) -> Any:
    """The run's shared state's (:class:`RunState`) ``name`` as the Agent's."""
    return property(lambda self: getattr(self.run_state, name),
                    lambda self, value: setattr(self.run_state, name, value))


def _sortie_attr(name: str) -> Any:
    """The sortie's effects' (:class:`SortieEffects`) ``name`` as the Agent's, read and written there: the
    pilot flow (still a mixin), the status line, the CLI and tests use these names on the Agent, and a test
    that replaces one on the Agent (``agent._on_event = ...``) replaces it where the sortie calls it."""
    return property(lambda self: getattr(self.sortie_ctl, name),
                    lambda self, value: setattr(self.sortie_ctl, name, value))


class Agent:
    """One companion agent flying one UAV's assigned sorties."""

    def __init__(self, cfg: AgentConfig, params: ModelParams, mavlink: str, *, flight_log: str | None = None,
                 estimator: WindEstimator | None = None, fleet=None, scenario=None):
        """``fleet``: an optional :class:`agent.fleet.client.FleetClient` (the coordinator's assignment,
        truck plan and fleet wind in; status, estimates, plans and delivery events out)."""
        self.cfg, self.mavlink_spec = cfg, mavlink
        sc = scenario or generate_scenario(cfg.scenario.customers, cfg.scenario.uavs, seed=cfg.scenario.seed)
        self.scenario = sc
        self.fleet = fleet
        self.graph, self.windows = graph_and_windows(sc)
        self.uav_id = cfg.scenario.uav_index
        customers = list(sc.assignment[self.uav_id]) if self.uav_id < len(sc.assignment) else []
        if cfg.scenario.max_sorties:
            customers = customers[: cfg.scenario.max_sorties]
        self.customers = customers
        self.planner = EWRPlanner()
        self.log = FlightLog(flight_log or cfg.flight_log)
        self.link: MavlinkLink | None = None
        self._mission_q: asyncio.Queue = asyncio.Queue(maxsize=64)
        self.results: list[dict] = []
        self.latencies_ms: list[float] = []        # telemetry arrival -> command sent, per decision
        self.counters = {"decisions": 0, "commands": 0, "command_retries": 0, "holds": 0, "flight_timeouts": 0,
                         "failsafes": 0, "reboots": 0, "disarm_refused": 0}
        self.stall = None                          # LoopStallMonitor of the run
        self.pack: tuple[float, float] | None = None   # (E_pack Wh, nominal V) read at connection (preflight)
        self.preflight_blocked: str | None = None
        # the vehicle link: lock, heartbeats, commands (the signing key is read here: a bad one is a
        # configuration error before anything starts)
        self.vlink = VehicleLink(cfg.link, send=lambda msg: self._send(msg), check=lambda: self._check(),
                                 log_write=lambda rec: self.log.write(rec), counters=self.counters)
        # the run's shared wait state (tick, stop, reboot) and the Telemetry capability (telemetry.py): the
        # vehicle's frames in, its state out
        self.run_state = RunState()
        tel = self.telemetry = VehicleTelemetry(
            cfg.link, cfg.streams, self.run_state, self.log,
            estimator or WindEstimator(estimator_params(params, cfg.link.vehicle_sysid)), self.counters,
            send=lambda msg: self._send(msg), check=lambda: self._check(),
            failsafe_active=lambda: self._failsafe_active,
            airspeed_m_s=lambda: getattr(self.sortie_ctl, "model_airspeed_m_s",
                                         self.sortie_ctl.params.uav.airspeed_m_s))
        # the mission frame (frame.py): the origin latched once at the depot, positions and nodes in it
        frame = self.frame = MissionGeometry(tel, self.graph.ne_m, self.log, check=lambda: self._check(),
                                             known=initial_origin(cfg.scenario.depot_lat_lon_deg,
                                                                  flight_log or cfg.flight_log, int(sc.depot)))
        # the Commands port over the vehicle link (commands.py)
        self.commands = VehicleCommands(self.vlink, tel, self.log, frame, autopilot=tel.autopilot_name,
                                        gate=lambda cmd, params, name: self.pilot_ctl.gate(cmd, params, name),
                                        cruise_alt_m=cfg.flight.cruise_alt_m,
                                        reposition_speed_m_s=lambda: self.reposition_speed_m_s(),
                                        on_goto=self._goto_latency)
        # the capabilities, each given only the ports it uses (agent.runtime.ports)
        cmd = self.commands
        run = self.run_state
        self.watchdog_ctl = StreamWatchdog(cfg.streams, tel, cmd, self.log, self.counters,
                                           paused=lambda: run.reboot_pending is not None or run.resyncing,
                                           watch=tel.watch)
        self.pilot_ctl = PilotControl(cfg.pilot, tel.autopilot_name, tel, self.log,
                                      failsafe_active=lambda: self._failsafe_active)
        self.failsafe_ctl = Failsafe(cfg, tel, cmd, self.log, self.pilot_ctl.modes, frame, self, self.counters)
        self.takeover_ctl = Takeover(cfg, tel, cmd, self.log, self.pilot_ctl.modes, self.failsafe_ctl, self)
        self.launch_ctl = Launch(cfg, tel, cmd, self.log, self.failsafe_ctl, frame, tel, self)
        self.sortie_ctl = SortieEffects(cfg, params, tel, cmd, self.log, frame, self.failsafe_ctl, self,
                                        graph=self.graph, windows=self.windows, scenario=sc, uav_id=self.uav_id,
                                        planner=self.planner, counters=self.counters)
        self.sync_ctl = VehicleSync(cfg.link, tel, cmd, self.log, self.watchdog_ctl.streams, tel.watch)
        self.pilot_flow = PilotFlow(cfg, tel, self.log, self.failsafe_ctl, self.pilot_ctl, self.sortie_ctl, self,
                                    self.counters, stop_reason=lambda: self.stop_reason,
                                    set_left_unsafe=lambda why: setattr(self, "left_unsafe", why))
        self.wind_sources: list[str] = []              # named by the preflight (wind_source_check)
        # what the other capabilities take of the vehicle's frames (after the telemetry has taken its part)
        tel.on_reboot.append(self.watchdog_ctl.forget)
        tel.subscribe("HEARTBEAT", lambda m: self.pilot_ctl.on_heartbeat(tel.view.custom_mode, tel.view.armed))
        tel.subscribe("HOME_POSITION", lambda m: self.frame.latch("HOME_POSITION"))
        tel.subscribe("COMMAND_ACK", lambda m: self.vlink.on_command_ack(m))     # the agent's own ACKs only
        # an RC override it did not command: a pilot takeover (pilot.py)
        tel.subscribe("RC_CHANNELS", lambda m: self.pilot_ctl.on_rc_channels(m))
        for t in ("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"):
            tel.subscribe(t, self._mission_in)

    # ------------------------------------------------------------------ the mission frame (frame)
    origin = _frame_attr("origin")
    origin_from = _frame_attr("origin_from")
    alt_ref_msl_m = _frame_attr("alt_ref_msl_m")
    nearest_node = _frame_attr("nearest_node")
    ne_of = _frame_attr("ne_of")
    node_ne_m = _frame_attr("node_ne_m")
    latlon_of = _frame_attr("latlon_of")

    # ------------------------------------------------------------------ the telemetry (telemetry)
    view = _telemetry_attr("view")
    estimator = _telemetry_attr("estimator")   # fed by the telemetry; a fresh one after a reboot
    on_message = _telemetry_attr("on_message")
    _autopilot_said = _telemetry_attr("autopilot_said")
    reasons_since = _telemetry_attr("reasons_since")
    autopilot_name = _telemetry_attr("autopilot_name")
    read_params = _telemetry_attr("read_params")
    stream_fresh = _telemetry_attr("stream_fresh")
    link_alive = _telemetry_attr("link_alive")
    wake = _telemetry_attr("wake")
    wait_tick = _telemetry_attr("wait_tick")
    wait_for = _telemetry_attr("wait_for")
    wait_flight = _telemetry_attr("wait_flight")
    hold_while_lost = _telemetry_attr("hold_while_lost")
    # the run's wait state (RunState), shared by the telemetry's waits and the Agent's check
    _tick = _run_attr("tick")
    stop_reason = _run_attr("stop_reason")
    _stop_count = _run_attr("stop_count")
    _reboot_pending = _run_attr("reboot_pending")
    _resyncing = _run_attr("resyncing")

    def _mission_in(self, m) -> None:
        """MISSION_REQUEST(_INT) / MISSION_ACK for the route upload (bounded: a flood is dropped)."""
        try:
            self._mission_q.put_nowait(m)
        except asyncio.QueueFull:
            pass

    # ------------------------------------------------------------------ the sortie's effects (sortie_ctl)
    params = _sortie_attr("params")   # the planning model: the cruise speed and the speed as flown replace it
    _sortie = _sortie_attr("_sortie")
    _goto_node = _sortie_attr("_goto_node")
    _track = _sortie_attr("_track")
    _last_decision = _sortie_attr("_last_decision")
    _edge_watch = _sortie_attr("_edge_watch")
    _prev_mean = _sortie_attr("_prev_mean")
    _decision_pos_wall = _sortie_attr("_decision_pos_wall")
    _resume_airborne = _sortie_attr("_resume_airborne")
    _diverting = _sortie_attr("_diverting")
    _divert_why = _sortie_attr("_divert_why")
    _refusal = _sortie_attr("_refusal")
    _sensed = _sortie_attr("_sensed")
    model_airspeed_m_s = _sortie_attr("model_airspeed_m_s")
    energy_now = _sortie_attr("energy_now")
    observe = _sortie_attr("observe")
    _publish_status = _sortie_attr("_publish_status")
    status_task = _sortie_attr("status_task")
    _report = _sortie_attr("_report")
    sortie_policy = _sortie_attr("sortie_policy")
    fly_sortie = _sortie_attr("fly_sortie")
    _dist_to = _sortie_attr("_dist_to")
    _perform = _sortie_attr("_perform")
    hold_over = _sortie_attr("hold_over")
    _truck_windows = _sortie_attr("_truck_windows")
    cruise_speed_setup = _sortie_attr("cruise_speed_setup")
    set_cruise_speed = _sortie_attr("set_cruise_speed")
    reposition_speed_m_s = _sortie_attr("reposition_speed_m_s")
    headway_m_s = _sortie_attr("headway_m_s")
    divert_plan = _sortie_attr("divert_plan")
    divert = _sortie_attr("divert")
    _on_event = _sortie_attr("_on_event")
    _watch_progress = _sortie_attr("_watch_progress")
    _book_landing = _sortie_attr("_book_landing")
    _result = _sortie_attr("_result")
    rtl_node = _sortie_attr("rtl_node")

    # SortieServices (what the sortie's effects use of the rest of the agent)
    def pos_wall(self) -> float:
        return self.telemetry.pos_wall

    def failsafe_active(self) -> bool:
        return self._failsafe_active

    async def speed_limit(self) -> dict:
        return await preflight_speed_limit(self)

    # ------------------------------------------------------------------ the capabilities' state, as before
    @property
    def streams(self) -> dict[int, str]:
        """Message id -> 'ok' | 'refused' | 'missing' | 'stale' | 'slowed' (the watchdog's)."""
        return self.watchdog_ctl.streams

    @property
    def watch(self):
        """Per-stream freshness (:class:`agent.runtime.watchdog.StreamWatch`)."""
        return self.watchdog_ctl.watch

    @property
    def unobserved(self) -> str | None:
        """Why the vehicle is unobserved (a needed stream stale too long), else None."""
        return self.watchdog_ctl.unobserved

    @unobserved.setter
    def unobserved(self, why: str | None) -> None:
        self.watchdog_ctl.unobserved = why

    @property
    def evidence(self):
        """Touchdown evidence over time (:class:`agent.runtime.failsafe.GroundEvidence`)."""
        return self.failsafe_ctl.evidence

    @property
    def failsafe_reasons(self) -> list[str]:
        return self.failsafe_ctl.reasons

    @failsafe_reasons.setter
    def failsafe_reasons(self, reasons: list[str]) -> None:
        self.failsafe_ctl.reasons = reasons

    @property
    def left_unsafe(self) -> str | None:
        """Why the vehicle may not be on the ground and disarmed (exit 6), else None."""
        return self.failsafe_ctl.left_unsafe

    @left_unsafe.setter
    def left_unsafe(self, why: str | None) -> None:
        self.failsafe_ctl.left_unsafe = why

    @property
    def _failsafe_active(self) -> bool:
        return self.failsafe_ctl.active

    @_failsafe_active.setter
    def _failsafe_active(self, on: bool) -> None:
        self.failsafe_ctl.active = on

    async def failsafe(self, reason: str, *, land: bool = False, label: str = "failsafe") -> str:
        """The one failsafe (:meth:`agent.runtime.failsafe.Failsafe.run`)."""
        return await self.failsafe_ctl.run(reason, land=land, label=label)

    async def disarm_on_ground(self) -> bool:
        return await self.failsafe_ctl.disarm_on_ground()

    def ground_evidence(self) -> str:
        return self.failsafe_ctl.ground_evidence()

    def _on_ground(self) -> bool:
        return self.failsafe_ctl.on_ground()

    def touched_down(self, kind: str = "ground") -> bool:
        return self.failsafe_ctl.touched_down(kind)

    def _evidence_record(self) -> dict:
        return self.failsafe_ctl.evidence_record()

    async def wait_touchdown(self, timeout_s: float, what: str) -> None:
        await self.failsafe_ctl.wait_touchdown(timeout_s, what)

    async def settle_on_ground(self) -> bool:
        return await self.failsafe_ctl.settle_on_ground()

    def landed_node(self) -> int | None:
        return self.failsafe_ctl.landed_node()

    async def set_return_point(self, node: int, label: str) -> int | None:
        return await self.failsafe_ctl.set_return_point(node, label)

    def failsafe_started(self, reason: str) -> None:
        """SortieHooks: the sortie in flight, if any, is reported failed."""
        if self._sortie is not None and not self._sortie.done:
            self._report(self._sortie, "failed", reason)

    def book_landing(self, how: str) -> None:
        """SortieHooks, ReturnFlight: where the vehicle landed, booked and logged."""
        self._book_landing(how)

    # LaunchHooks (set_cruise_speed is the sortie's effects')
    def launched(self) -> None:
        """The sortie's first takeoff was accepted: the fleet's ledger shows it in flight."""
        self._report(self._sortie, "in_flight")

    async def launch(self, alt_m: float) -> None:
        """GUIDED, arm, takeoff to ``alt_m``, with the retries (:meth:`agent.runtime.launch.Launch.launch`)."""
        await self.launch_ctl.launch(alt_m)

    def ready_missing(self) -> list[str]:
        return self.launch_ctl.ready_missing()

    async def wait_ready(self) -> None:
        await self.launch_ctl.wait_ready()

    # ReturnFlight (the take-over's view of the sortie flow)
    def depot_node(self) -> int:
        return int(self.scenario.depot)

    def prev_mean(self):
        return self._prev_mean

    def return_windows(self, t_s: float):
        """The windows a return target is open in at ``t_s``: the coordinator's truck windows, else the plan's."""
        win = self._truck_windows(t_s) if self.fleet is not None else None
        return win if win is not None else self.windows

    def dist_to(self, node: int) -> float:
        return self._dist_to(node)

    def set_sortie(self, sortie):
        self._sortie = sortie
        return sortie

    def result(self, sortie, customer: int, **extra) -> dict:
        return self._result(sortie, customer, **extra)

    @property
    def pilot(self):
        """Mode awareness (:class:`agent.runtime.pilot.ModeWatch`): ``pilot.active`` while a pilot has control."""
        return self.pilot_ctl.modes

    def pilot_status(self) -> str | None:
        return self.pilot_ctl.status()

    async def wait_fresh(self, msg_ids=(33,), what: str = "a fresh position") -> None:
        await self.watchdog_ctl.wait_fresh(msg_ids, what)

    async def watchdog_task(self) -> None:
        await self.watchdog_ctl.run()

    # ------------------------------------------------------------------ control
    def request_stop(self, reason: str = "stop requested") -> None:
        """SIGTERM / SIGINT: the run ends in the failsafe; a second request hands the vehicle over."""
        self._stop_count += 1
        if self.stop_reason is None:
            self.stop_reason = reason
        self.log.write({"event": "stop_requested", "reason": reason, "count": self._stop_count,
                        "t_s": _finite(self.view.t_s, -1.0)})
        self.run_state.wake()

    @property
    def exit_code(self) -> int:
        """What a supervisor needs to tell apart (2, configuration, is the CLI's):
        0 delivered: at least one delivery, nothing failed, the vehicle on the ground and disarmed;
        1 a return failure; 3 ended in the failsafe (or by a pilot: a landing, or a hand-back that returned
        without the delivery; or a vehicle found in the air at start and brought home), on the ground and disarmed;
        4 a preflight blocker (never armed); 5 refused everything: nothing delivered, nothing failed, the
        vehicle on the ground and disarmed; 6 failed unsafe: the agent could not leave the vehicle on the
        ground and disarmed (a refused disarm, lost, handed over, a pilot keeping control): a human must look."""
        if self.left_unsafe is not None:
            return 6
        if self.failsafe_reasons or any(r.get("taken_over") for r in self.results):
            return 3
        if self.preflight_blocked:
            return 4
        if any(r["outcome"] == Outcome.RETURN_FAILURE.value for r in self.results):
            return 1
        if any(r.get("ended_by_pilot") or (r.get("pilot") and not r.get("delivered")) for r in self.results):
            return 3                # a pilot ended a sortie: landed it, or handed it back and it returned undelivered
        if any(r.get("delivered") for r in self.results):
            return 0
        return 5

    def check(self) -> None:
        """The Telemetry port's check: :meth:`_check`."""
        self._check()

    def _check(self) -> None:
        """Raised out of every wait: a stop request, or a detected reboot (not during the failsafe/resync)."""
        if self._failsafe_active:
            if self._stop_count >= 2:
                raise HandedOver(f"second stop request ({self.stop_reason})")
            return
        if self.stop_reason is not None:
            raise StopRequested(self.stop_reason)
        if self._reboot_pending is not None and not self._resyncing:
            raise VehicleRebooted(self._reboot_pending)
        self.pilot_ctl.check()
        if self.unobserved is not None and not self.pilot_ctl.phase:
            raise VehicleUnobserved(f"vehicle unobserved: {self.unobserved}")

    # ------------------------------------------------------------------ commands out
    def _send(self, msg) -> bool:
        return self.link is not None and self.link.send(msg)

    # the Commands port (commands.py): the Agent's names for it, read and written on ``self.commands``
    command = _commands_attr("command")
    set_mode = _commands_attr("set_mode")
    goto = _commands_attr("goto")
    safe = _commands_attr("safe")

    def _goto_latency(self) -> None:
        """Before a DO_REPOSITION: the latency from the position the latest decision sensed to its command."""
        if math.isfinite(self._decision_pos_wall):
            self.latencies_ms.append((time.perf_counter() - self._decision_pos_wall) * 1e3)
            self._decision_pos_wall = math.nan

    async def upload_route(self, path: list[int]) -> bool:
        """Upload the planned route as a mission so a ground station shows it (best effort, bounded)."""
        lp = self.cfg.link
        items = []
        for seq, v in enumerate(path):
            lat, lon = self.latlon_of(*self.graph.ne_m[v])
            items.append(mav.MAVLink_mission_item_int_message(
                lp.vehicle_sysid, lp.vehicle_compid, seq, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                mav.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, self.cfg.flight.acceptance_radius_m, 0, math.nan,
                int(round(lat * 1e7)), int(round(lon * 1e7)), self.cfg.flight.cruise_alt_m, 0))
        while not self._mission_q.empty():
            self._mission_q.get_nowait()
        for _ in range(lp.mission_retries + 1):
            if not self.link_alive():
                return False  # never talk to a vehicle we cannot hear
            self._send(mav.MAVLink_mission_count_message(lp.vehicle_sysid, lp.vehicle_compid, len(items), 0))
            try:
                while True:
                    m = await asyncio.wait_for(self._mission_q.get(), lp.mission_timeout_s)
                    if m.get_type() == "MISSION_ACK":
                        return m.type == mav.MAV_MISSION_ACCEPTED
                    if 0 <= m.seq < len(items):
                        self._send(items[m.seq])
            except asyncio.TimeoutError:
                continue
        return False

    # ------------------------------------------------------------------ supervised tasks
    async def heartbeat_task(self) -> None:
        await self.vlink.heartbeat_task()

    # ------------------------------------------------------------------ connection and streams
    async def warm_up(self) -> float:
        """Compile (or load from numba's on-disk cache) the planning kernels in a worker thread, so that
        no JIT compilation ever runs on the event loop; returns the wall seconds it took."""
        from agent.runtime.warmup import warm_planner

        t0 = time.perf_counter()
        await asyncio.to_thread(warm_planner, self.graph, self.windows, self.params, self.scenario, self.cfg)
        gc.freeze()   # what the warm-up left behind is never walked by a collection in flight
        dt = time.perf_counter() - t0
        self.log.write({"event": "warm_up", "wall_s": round(dt, 3)})
        return dt

    async def sync_vehicle(self, timeout_s: float) -> None:
        """Identify the vehicle, request its streams, wait for home and position (:class:`VehicleSync`)."""
        await self.sync_ctl.sync_vehicle(timeout_s)

    # ------------------------------------------------------------------ the mission
    async def run(self, connect_timeout_s: float = 30.0) -> list[dict]:
        """Fly every assigned sortie; every failure ends in :meth:`failsafe` (see :attr:`exit_code`)."""
        from agent.runtime.loop_monitor import LoopStallMonitor

        lp = self.cfg.link
        self.stall = LoopStallMonitor().start()
        self._tick = asyncio.Event()
        sp = self.cfg.scenario
        self.log.write({"event": "start", "uav": self.uav_id, "scenario": {"customers": sp.customers, "uavs": sp.uavs,
                                                                          "seed": sp.seed}, "fleet": self.fleet is not None,
                        "mavlink": self.mavlink_spec, "signing": bool(lp.signing_key_file),
                        "require_signing": lp.require_signing})
        hb = status = wd = None
        try:
            await self.warm_up()   # before the link: the first heartbeat is not needed yet
            self.stall.new_phase("flight")   # stalls from here on are the ones the link can feel
            self.link = await self.vlink.open(self.mavlink_spec, self.on_message)
            hb = asyncio.create_task(self.heartbeat_task())
            wd = asyncio.create_task(self.watchdog_task())
            await self.sync_vehicle(connect_timeout_s)
            if await self.takeover_ctl.airborne_at_start():   # restarted mid-flight: never launch it, never refuse it
                await self.cruise_speed_setup()
                await self._recover_airborne()
                return self.results
            await launch_checks(self)     # the pack against the model's E_max: a blocker never arms
            await self.wait_ready()       # position, home, estimator health, pre-arm: bounded, with progress
            await self.cruise_speed_setup()   # V_A of the certificate: min(model V_A, the autopilot's limit)
            if self.fleet is not None:
                try:
                    await self.fleet.wait_assignment(self.cfg.fleet.assignment_timeout_s)
                    bad = scenario_mismatch(self, self.fleet)
                    if bad:
                        raise PreflightBlocked(bad)
                    self.customers = list(self.fleet.customers)
                    if self.cfg.scenario.max_sorties:
                        self.customers = self.customers[: self.cfg.scenario.max_sorties]
                except asyncio.TimeoutError:
                    self.log.write({"event": "no_assignment", "using": "scenario"})
            status = asyncio.create_task(self.status_task()) if self.fleet is not None else None
            await self._fly_all(connect_timeout_s)
        except PreflightBlocked as exc:
            self.preflight_blocked = str(exc)
            self.log.write({"event": "preflight_blocked", "reason": str(exc)})
            if self.view.armed and not self._on_ground():   # taken over in the air: never left without RTL
                await self.failsafe(f"preflight blocked: {exc}", label="preflight")
        except (StopRequested, CommandError, TimeoutError, VehicleRebooted, OSError) as exc:
            # before or between sorties: the failsafe still runs (it does nothing to a disarmed vehicle)
            await self.failsafe(f"{type(exc).__name__}: {exc}", label=_label(exc))
        finally:
            if status is not None:
                status.cancel()
            if hb is not None:
                hb.cancel()
            if wd is not None:
                wd.cancel()
            self._final_check()
            self.stall.stop()
            self.log.write({"event": "end", "results": self.results, "counters": self.counters,
                            "failsafes": self.failsafe_reasons, "exit_code": self.exit_code,
                            "left_unsafe": self.left_unsafe, "pilot_takeovers": self.pilot.takeovers,
                            "streams": {str(k): v for k, v in self.streams.items()},
                            "autopilot": self.autopilot_name(), "loop": self.stall.report(),
                            "link_rejected": dict(self.link.stats.rejected) if self.link else {},
                            "vehicle_moves": self.vlink.moves, "vehicle_lock": self.vlink.report(),
                            "link_socket": self.vlink.socket_report(),
                            "estimator_rejected": dict(getattr(self.estimator, "rejected", {}) or {})})
            self.log.close()
            if self.link is not None:
                self.link.close()
        return self.results

    async def _fly_all(self, connect_timeout_s: float) -> None:
        """Fly the mission queue, the campaign's (:class:`agent.core.recourse.MissionQueue`): the assigned customers
        in order; standalone, a refused one goes to the end and at its turn is retried by ``[recourse]`` (its
        estimate moved enough, or it launches from another node, from a launch covered through its decision), else
        stays undelivered. With a coordinator a refusal is reported to it (``aborted``, by the sortie) and it hands it
        on; deliveries it hands to this UAV are taken between sorties and flown, and at the end every handed one this
        UAV did not fly (a sortie limit, a stop, a hand-back that raced its last sortie) is handed back (``aborted``,
        "handed back: ..."), so none is left ``assigned`` to a UAV that is done (its own tour's rows stay its own,
        as before: a later run flies them)."""
        from agent.core.pipeline import estimate_record
        from agent.core.recourse import DELIVERED, FIRST, FLY, HAND_BACK, HANDED, RETRY, MissionQueue, window_end_s
        from agent.core.sortie import launch_decision_covered

        node = start_node(self)        # the depot or the truck stop it stands on, in the latched frame
        fleet = self.fleet if self.fleet is not None and self.fleet.assignment else None
        # standalone nobody takes a hand-back: a refusal the rule does not retry stays undelivered ("keep")
        policy = self.cfg.recourse if fleet is not None else dataclasses.replace(self.cfg.recourse, hand_back=False)
        q = MissionQueue.of(self.customers, policy, defer=fleet is None)
        tour = {d.delivery_id for d in fleet.assignment} if fleet is not None else set()   # its own, at start
        seen = set(tour)
        started: set[int] = set()        # customers a sortie was started for
        released: set[str] = set()       # delivery ids handed back at the end
        limit, flown = self.cfg.scenario.max_sorties, 0
        retried: set[int] = set()

        def take_handed() -> None:       # deliveries the coordinator handed to this UAV since
            for d in fleet.assignment:
                if d.delivery_id not in seen and d.state == "assigned":
                    seen.add(d.delivery_id)
                    if q.hand_to(d.customer_node):
                        self.log.write({"event": "recourse", "customer": d.customer_node, "kind": HANDED,
                                        "action": "queued", "delivery_id": d.delivery_id})

        def echo_current() -> bool:   # the assignment's ledger echo shows every event of ours acknowledged
            have = {d.delivery_id: d.last_event_seq for d in fleet.assignment}
            return all(have.get(did, 0) >= ack.last_event_seq for (did, _), ack in list(fleet.acks.items()))

        async def fresh_assignment() -> None:
            """Wait (bounded) for an assignment published after the ledger applied this UAV's last event: any
            hand-back to it before that is in it (the coordinator hands nothing to a UAV that holds no open row)."""
            wait_s = 2.0 * fleet.cfg.rates.resync_period_s + 1.0
            await fleet.wait_acked(wait_s)
            t_end = time.monotonic() + wait_s
            while not echo_current() and time.monotonic() < t_end:
                await asyncio.sleep(0.05)

        def hand_back_rest(why: str) -> int:    # what it was handed and will not fly goes back to the coordinator
            n = 0
            for d in fleet.assignment:
                if (d.state == "assigned" and d.delivery_id not in tour and d.customer_node not in started
                        and d.delivery_id not in released):
                    released.add(d.delivery_id)
                    fleet.report_delivery(d.delivery_id, "aborted", t_s=_finite(self.view.t_s, 0.0),
                                          reason=f"handed back: not flown by uav {self.uav_id} ({why})")
                    self.log.write({"event": "recourse", "customer": d.customer_node, "action": HAND_BACK,
                                    "delivery_id": d.delivery_id, "why": why})
                    n += 1
            return n

        why_end = "run ended"
        redo: tuple[int, str] | None = None      # a sortie an autopilot reboot interrupted: flown again first
        try:
            while True:
                if redo is not None:
                    (c, kind), redo = redo, None
                    t, covered, act = _finite(self.view.t_s, 0.0), True, FLY
                else:
                    if fleet is not None:
                        take_handed()
                        if not q:
                            await fresh_assignment()
                            take_handed()
                    if not q:
                        why_end = f"sortie limit {limit}" if limit else "queue done"
                        break
                    if limit and flown >= limit:
                        why_end = f"sortie limit {limit}"
                        break
                    c, kind = q.pop()
                    t = _finite(self.view.t_s, 0.0)
                    covered = kind == FIRST or launch_decision_covered(window_end_s(
                        self.graph.targets, (self._truck_windows(t) or self.windows).open_until_s, node, t),
                        t, self.sortie_policy())
                    act = q.at_turn(c, kind, node, covered)
                    flown += act in (FLY, RETRY)
                if kind != FIRST:
                    self.log.write({"event": "recourse", "customer": c, "kind": kind, "action": act, "node": int(node),
                                    "covered": bool(covered), "t_s": t})
                if act == HAND_BACK and fleet is not None:   # a handed delivery whose launch closes too early
                    did = fleet.delivery_id_for(c)
                    if did is not None:
                        released.add(did)
                        fleet.report_delivery(did, "aborted", t_s=t, reason=f"handed back: launch at node {node} "
                                              "closes before the launch decision")
                if act not in (FLY, RETRY):
                    continue
                started.add(c)
                try:
                    try:
                        r = await self.fly_sortie(c, node)
                    except PilotTakeover as exc:
                        self.log.write({"event": "pilot_control", "why": str(exc),
                                        "t_s": _finite(self.view.t_s, -1.0)})
                        r, go_on = await self._fly_under_pilot(c)
                        if not go_on:
                            self.results.append(r)
                            return
                except VehicleRebooted as exc:
                    r = await self._after_reboot(c, node, str(exc), connect_timeout_s)
                    if r is None:
                        return
                    if not r["delivered"] and c not in retried:  # re-plan: fly the interrupted sortie again
                        retried.add(c)
                        redo = (c, kind)
                except (StopRequested, CommandError, TimeoutError, FlightAnomaly, Exception) as exc:
                    if isinstance(exc, TimeoutError):
                        self.counters["flight_timeouts"] += 1
                        self.log.write({"event": "flight_timeout", "what": str(exc),
                                        "t_s": _finite(self.view.t_s, -1.0)})
                    if not isinstance(exc, (StopRequested, CommandError, TimeoutError, FlightAnomaly)):
                        import traceback   # one line on stderr; the traceback goes to the flight log

                        log.error("agent error in flight: %s: %s (traceback in the flight log)", type(exc).__name__,
                                  exc)
                        self.log.write({"event": "exception", "error": f"{type(exc).__name__}: {exc}",
                                        "traceback": traceback.format_exc()})
                    s = self._sortie
                    outcome = await self.failsafe(f"{type(exc).__name__}: {exc}", land=getattr(exc, "land", False),
                                                  label=_label(exc))
                    if s is not None:
                        s = on_energy_exhausted(s) if self.view.battery_pct <= 0.0 else s
                        self.results.append(self._result(s, c, failsafe=str(exc), failsafe_outcome=outcome,
                                                         landed_node=self.landed_node()))
                    why_end = f"failsafe: {_label(exc)}"
                    return
                self.results.append(r)
                lost = r["outcome"] == Outcome.RETURN_FAILURE.value
                if redo is None:
                    sensed = getattr(self, "_sensed", None)   # the estimate the sortie last decided or re-checked on
                    after = q.after_sortie(c, kind, delivered=bool(r["delivered"]),
                                           refusal=getattr(self, "_refusal", None),
                                           last_estimate=estimate_record(sensed[0], t) if sensed else None, lost=lost)
                    if after != DELIVERED:
                        self.log.write({"event": "recourse", "customer": c, "kind": kind, "action": after,
                                        "t_s": _finite(self.view.t_s, -1.0)})
                if lost:
                    why_end = "return failure"
                    return
                node = r["landed_node"]
        finally:
            self.log.write({"event": "queue", "counts": dict(q.counts), "refusal_checks": dict(q.refusal_checks),
                            "left": [list(i) for i in q.items], "end": why_end})
            if fleet is not None:
                for _ in range(int(self.scenario.n_uavs) + 1):   # a delivery is handed to each UAV at most once
                    if not hand_back_rest(why_end):
                        break
                    await fresh_assignment()     # a hand-back that raced the ones above is handed back too

    async def _recover_airborne(self) -> None:
        """The vehicle was in the air at start: :meth:`Takeover.fly_home` brings it to a certified
        target; any failure there (nothing certified included) ends in the one failsafe (RTL to the depot, or
        LAND)."""
        try:
            self.results.append(await self.takeover_ctl.fly_home())
        except Exception as exc:     # noqa: BLE001 - every failure of the take-over ends in the failsafe
            if not isinstance(exc, (StopRequested, CommandError, TimeoutError, FlightAnomaly, PilotTakeover,
                                    VehicleRebooted)):
                import traceback

                log.error("agent error taking over the vehicle: %s: %s", type(exc).__name__, exc)
                self.log.write({"event": "exception", "error": f"{type(exc).__name__}: {exc}",
                                "traceback": traceback.format_exc()})
            outcome = await self.failsafe(f"{type(exc).__name__}: {exc}", land=getattr(exc, "land", False),
                                          label="taken over")
            s = self._sortie or start_sortie(self.uav_id, -1, int(self.scenario.depot), self.params.uav.payload_kg)
            self.results.append(self._result(s, -1, taken_over="airborne at start", failsafe=str(exc),
                                             failsafe_outcome=outcome, landed_node=self.landed_node()))

    async def _fly_under_pilot(self, customer: int) -> tuple[dict, bool]:
        """A pilot took over mid-sortie (:meth:`PilotFlow.pilot_phase`): (the sortie's result, whether the run
        goes on). A hand-back that lands at a certified target goes on; a pilot's landing, a stop or a pilot
        keeping control ends the run. Raises what the resumed flight raises (the failsafe handles it)."""
        while True:
            try:
                r = await self.pilot_flow.pilot_phase(customer)
                return r, "resumed_at_node" in r      # a resumed delivery goes on with the next sortie
            except PilotTakeover:
                continue             # taken over again while flying the re-planned return
            except Diverted as dv:
                if self.view.armed:
                    await self.disarm_on_ground()
                return self._result(self._sortie, customer, diverted=dv.node, landed_node=dv.node,
                                    pilot="handed back"), True

    def _final_check(self) -> None:
        """At the end of the run: a vehicle still armed (its link up) is not left safe (exit 6)."""
        if self.left_unsafe is None and self.link is not None and self.link_alive() and self.view.armed:
            self.left_unsafe = "armed at the end of the run"
            self.log.write({"event": "left_armed", "evidence": self._evidence_record()})

    async def _after_reboot(self, customer: int, node: int, why: str, timeout_s: float) -> dict | None:
        """Re-sync after an autopilot reboot; the interrupted sortie's result, or None (the run ends)."""
        s = self._sortie
        self._resyncing = True
        try:
            self.log.write({"event": "resync", "why": why})
            await self.hold_while_lost()
            await self.sync_vehicle(timeout_s)
        finally:
            self._resyncing = False
            self._reboot_pending = None
        self.log.write({"event": "resynced", "t_s": self.view.t_s, "armed": self.view.armed,
                        "rel_alt_m": self.view.rel_alt_m})
        if self.view.armed and not self._on_ground():   # still flying on a fresh autopilot: land it
            await self.failsafe(f"vehicle rebooted in flight ({why})", land=True, label="reboot")
            return None
        here = self.ne_of(self.view.lat_deg, self.view.lon_deg)
        near = [int(n) for n in (node, self.scenario.depot)
                if math.dist(here, self.graph.ne_m[n]) <= self.cfg.flight.acceptance_radius_m]
        s = s or start_sortie(self.uav_id, customer, node, self.params.uav.payload_kg)
        if not near:
            await self.failsafe(f"vehicle rebooted away from a return target ({why})", label="reboot")
            self.results.append(self._result(s, customer, failsafe="reboot", landed_node=None))
            return None
        if not s.done:
            s = dataclasses.replace(s, node=near[0], outcome=Outcome.SAFE_ABORT)
            self._report(s, "aborted", "vehicle rebooted")
        self._sortie = s
        return self._result(s, customer, rebooted=True, landed_node=near[0])


def _label(exc: BaseException) -> str:
    """The failsafe command's name suffix for a failure (as the flight log and tests read it)."""
    if isinstance(exc, LinkLost):
        return "link lost"
    if isinstance(exc, TimeoutError):
        return "flight timeout"
    if isinstance(exc, StopRequested):
        return "stop requested"
    if isinstance(exc, CommandError):
        return "command failed"
    if isinstance(exc, FlightAnomaly):
        return "flight anomaly"
    return "failsafe"


def _read_key(path: str) -> bytes | None:
    return load_signing_key(path, "[link] signing_key_file") if path else None
