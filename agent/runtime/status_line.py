"""The live status line of ``ewr agent`` on stderr: phase, E_rem, last margin, next waypoint, wind +- eps, and
after a refusal or an abort of the sortie the check that decided it (``refused: lookahead: need 81.2 Wh >
E_rem 70.4 Wh``; :func:`agent.core.explain.check_summary` of the driver's :class:`agent.core.sortie.Refusal`),
and while diverting the watch that decided it (no headway, an energy burn beyond the certificate).

The phase shows who has the vehicle: FAILSAFE, or PILOT (its mode and for how long) after a takeover, and
UNOBSERVED while a needed telemetry stream is stale past its bound (:mod:`agent.runtime.watchdog`).

On a TTY one line is redrawn in place every ``[status] tty_period_s`` of wall time; otherwise (a
journal, a file) a plain line is written every ``[status] period_s``. ``--quiet`` turns it off. It
only reads the agent's state (never awaits the link), so it cannot delay a command.
"""

from __future__ import annotations

import asyncio
import math
import sys

from agent.core.explain import check_summary


def status_text(agent) -> str:
    """One line from the agent's latest state (every unknown shown as '-')."""
    v = agent.view
    s = agent._sortie
    if agent.link is None:
        phase = "starting"
    elif not math.isfinite(v.t_s):
        phase = "connecting"
    elif getattr(agent, "_failsafe_active", False):
        phase = "FAILSAFE"
    elif getattr(agent, "pilot", None) is not None and agent.pilot.active:
        phase = agent.pilot_status()
    elif s is not None and not s.done:
        phase = s.phase
    else:
        phase = "on ground" if agent._on_ground() else "airborne"
    if getattr(agent, "_failsafe_active", False) and getattr(agent, "pilot", None) is not None and agent.pilot.active:
        phase += f" ({agent.pilot_status()})"       # a pilot holds the vehicle during the failsafe: not fought
    parts = [f"uav {agent.uav_id}", phase]
    if getattr(agent, "unobserved", None):
        parts.append("UNOBSERVED")
    if math.isfinite(v.t_s):
        parts.append(f"t {v.t_s:7.1f} s")
    try:
        en = agent.energy_now()
        parts.append(f"E_rem {en.e_rem_wh:5.1f} Wh ({en.source})" if en.source != "none" else "E_rem -")
    except Exception:   # noqa: BLE001 - the status line never breaks the flight
        parts.append("E_rem -")
    last = getattr(agent, "_last_decision", None)
    margin = last[2] if last is not None else math.nan
    parts.append(f"margin {margin:5.1f} Wh" if math.isfinite(margin) else "margin -")
    nxt = "-"
    if last is not None:
        d = last[1]
        if d.edge is not None:
            nxt = str(int(agent.graph.dst[d.edge]))
        elif d.target is not None:
            nxt = f"{d.target} (target)"
    parts.append(f"next {nxt}")
    ref = getattr(agent, "_refusal", None)       # this sortie's refusal (the driver's decision event)
    if ref is not None:
        parts.append(f"refused: {check_summary(ref.terms) or ref.check}")
    if getattr(agent, "_diverting", False):      # the progress / burn watch that decided the divert
        parts.append(f"divert: {getattr(agent, '_divert_why', '') or '-'}")
    if math.isfinite(v.t_s):
        try:
            est = agent.estimator.estimate(v.t_s)
            speed = math.hypot(est.north_m_s, est.east_m_s)
            frm = math.degrees(math.atan2(-est.east_m_s, -est.north_m_s)) % 360.0
            parts.append(f"wind {speed:4.1f} m/s from {frm:3.0f} deg +- {est.eps_m_s:.1f}"
                         + ("" if est.converged else " (converging)"))
        except Exception:   # noqa: BLE001
            parts.append("wind -")
    return " | ".join(parts)


class StatusLine:
    """The periodic writer (an asyncio task: :meth:`run`; :meth:`close` ends a TTY line)."""

    def __init__(self, agent, *, stream=None, tty: bool | None = None, tty_period_s: float = 1.0,
                 period_s: float = 10.0):
        self.agent = agent
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(self.stream.isatty()) if tty is None else tty
        self.period_s = tty_period_s if self.tty else period_s
        self.lines = 0
        self._open = False

    def write_once(self) -> str:
        text = status_text(self.agent)
        if self.tty:
            self.stream.write("\r\x1b[2K" + text)
            self._open = True
        else:
            self.stream.write(text + "\n")
        self.stream.flush()
        self.lines += 1
        return text

    async def run(self) -> None:
        while True:
            await asyncio.sleep(self.period_s)
            try:
                self.write_once()
            except Exception:   # noqa: BLE001 - a closed stderr must not stop the flight
                return

    def close(self) -> None:
        if self._open:
            try:
                self.stream.write("\n")
                self.stream.flush()
            except Exception:   # noqa: BLE001
                pass
            self._open = False
