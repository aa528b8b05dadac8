"""The project's own wind: a documented, seeded generator of a surface-wind log (the demo's default wind).

It writes the ``plain_csv`` format of :mod:`sim_bridge.wind.logs` (``time_utc,speed_m_s,dir_from_deg,
gust_m_s``; ``# station:`` and ``# height_m: 10`` header lines), so every reader and the true wind field
replay it like a real log. Model (:class:`SynthWindParams` holds every parameter and its default):

1. **Mean speed** at the anemometer (10 m): an Ornstein-Uhlenbeck process, mean-reverting to
   ``mean_speed_m_s`` with stationary standard deviation ``speed_sd_m_s`` and correlation time
   ``speed_tau_s``, discretized exactly on the report grid (dt = ``report_interval_s``):
   ``U_k+1 = mu + (U_k - mu) r + sd sqrt(1 - r^2) n_k``, r = exp(-dt / tau), n_k ~ N(0, 1); U_0 is drawn
   from the stationary law. Lag-k autocorrelation r^k.
2. **Mean direction** (FROM, degrees true): the same OU process on the unwrapped angle around
   ``mean_dir_from_deg`` (``dir_sd_deg``, ``dir_tau_s``), reported modulo 360.
3. **Gust fronts**: a Poisson process of rate ``front_rate_per_h``; a front at t0 adds to the mean speed
   ``A f(t - t0)`` and to the direction ``V f(t - t0)`` (a veer, clockwise), with ``f`` rising linearly
   from 0 to 1 over ``front_rise_s`` and then decaying as ``exp(-(t - t0 - rise) / front_decay_s)``;
   A = ``front_speed_jump_m_s``, V = ``front_veer_deg``. Fronts overlap additively.
4. The reported speed is ``max(U + fronts, 0)``; a speed of 0 is a calm (direction 0).
5. **Turbulence and the gust column**: the along-wind Dryden turbulence of :mod:`sim_bridge.wind.field`
   (MIL-F-8785C low altitude, :func:`~sim_bridge.wind.field.dryden_low_altitude` at the 10 m anemometer,
   W20 from the power-law profile), the Gauss-Markov process ``x' = e^-a x + sqrt(1 - e^-2a) n`` with
   a = U dt / L_u, swept at the mean speed (frozen turbulence past a fixed mast, floored at 1 m/s),
   sampled every ``turbulence_step_s`` with sigma_u of the interpolated mean. The gust column is the
   peak of ``mean speed + turbulence`` over each report interval (the interval ending at the report;
   none for the first). ``turbulence = false`` leaves the gust column empty.

The field adds its own turbulence and discrete gusts on replay (configs/sim.toml), as for a real log;
the gust column raises its turbulence floor as a real gust report does. Deterministic for a seed: the OU
noises, the fronts and the turbulence each take their own stream of ``numpy.random.SeedSequence(seed)``.
``ewr wind synth --out PATH [--hours H] [--seed S]`` writes one; ``ewr demo`` writes one at start.
"""

from __future__ import annotations

import calendar
import dataclasses
import math
from pathlib import Path

import numpy as np

from agent.core._validate import check, check_finite_range
from sim_bridge.params import WindProfileParams
from sim_bridge.wind.field import H20_M, dryden_low_altitude, profile_factor
from sim_bridge.wind.series import WindSeries

DEFAULT_START_UTC = "2024-06-01 00:00"


@dataclasses.dataclass(frozen=True)
class SynthWindParams:
    """The generator's parameters (module docstring); the defaults are the demo's wind: a light breeze
    (3.5 m/s at 10 m, about 7 kt, like the first day of the Cleveland storm log the demo flew before) from
    the west-southwest, one gust front (+2.5 m/s, veering 40 deg) every 6 h on average."""

    station: str = "SYNTH"
    height_m: float = 10.0               # anemometer height the log states
    duration_h: float = 12.0
    report_interval_s: float = 600.0     # one report every 10 minutes
    mean_speed_m_s: float = 3.5          # OU mean of the 10 m speed
    speed_sd_m_s: float = 1.0            # OU stationary standard deviation
    speed_tau_s: float = 3.0 * 3600.0    # OU correlation time
    mean_dir_from_deg: float = 250.0
    dir_sd_deg: float = 25.0
    dir_tau_s: float = 6.0 * 3600.0
    front_rate_per_h: float = 1.0 / 6.0  # gust fronts per hour (Poisson)
    front_speed_jump_m_s: float = 2.5
    front_veer_deg: float = 40.0
    front_rise_s: float = 300.0
    front_decay_s: float = 2400.0
    turbulence: bool = True
    turbulence_step_s: float = 1.0

    def __post_init__(self) -> None:
        check(isinstance(self.station, str) and self.station.strip() and "," not in self.station, "station",
              f"{self.station!r} must be a non-empty name without commas")
        check_finite_range("height_m", self.height_m, 0.0, 1000.0, lo_open=True)
        check_finite_range("duration_h", self.duration_h, 0.0, 24.0 * 3660, lo_open=True)
        check_finite_range("report_interval_s", self.report_interval_s, 1.0, 86_400.0)
        check_finite_range("mean_speed_m_s", self.mean_speed_m_s, 0.0, 50.0)
        check_finite_range("speed_sd_m_s", self.speed_sd_m_s, 0.0, 50.0)
        check_finite_range("speed_tau_s", self.speed_tau_s, 0.0, 1e8, lo_open=True)
        check_finite_range("mean_dir_from_deg", self.mean_dir_from_deg, 0.0, 360.0)
        check_finite_range("dir_sd_deg", self.dir_sd_deg, 0.0, 180.0)
        check_finite_range("dir_tau_s", self.dir_tau_s, 0.0, 1e8, lo_open=True)
        check_finite_range("front_rate_per_h", self.front_rate_per_h, 0.0, 60.0)
        check_finite_range("front_speed_jump_m_s", self.front_speed_jump_m_s, -50.0, 50.0)
        check_finite_range("front_veer_deg", self.front_veer_deg, -180.0, 180.0)
        check_finite_range("front_rise_s", self.front_rise_s, 0.0, 1e6, lo_open=True)
        check_finite_range("front_decay_s", self.front_decay_s, 0.0, 1e7, lo_open=True)
        check_finite_range("turbulence_step_s", self.turbulence_step_s, 0.01, 60.0)


def _ou(n: int, mu: float, sd: float, tau_s: float, dt_s: float, rng: np.random.Generator) -> np.ndarray:
    """n samples of the stationary OU process on a grid of dt (exact discretization)."""
    r = math.exp(-dt_s / tau_s)
    q = sd * math.sqrt(1.0 - r * r)
    z = rng.standard_normal(n)
    x = np.empty(n)
    x[0] = mu + sd * z[0]
    for k in range(1, n):
        x[k] = mu + (x[k - 1] - mu) * r + q * z[k]
    return x


def front_times_s(p: SynthWindParams, rng: np.random.Generator, span_s: float) -> np.ndarray:
    """Arrival times (s after the start) of the gust fronts in [0, span_s]: a Poisson process."""
    rate = p.front_rate_per_h / 3600.0
    out: list[float] = []
    t = 0.0
    while rate > 0.0:
        t += rng.exponential(1.0 / rate)
        if t > span_s:
            break
        out.append(t)
    return np.array(out)


def front_shape(p: SynthWindParams, dt_s) -> np.ndarray:
    """f(t - t0): 0 before the front, a linear rise to 1 over front_rise_s, then an exponential decay."""
    x = np.asarray(dt_s, dtype=float)
    rise = np.clip(x / p.front_rise_s, 0.0, 1.0)
    decay = np.exp(-np.maximum(x - p.front_rise_s, 0.0) / p.front_decay_s)
    return np.where(x < 0.0, 0.0, np.where(x < p.front_rise_s, rise, decay))


def along_wind_turbulence(p: SynthWindParams, mean_speed_m_s: np.ndarray, rng: np.random.Generator):
    """Along-wind Dryden turbulence at the anemometer for a mean speed sampled every turbulence_step_s:
    ``(u_m_s, sigma_u_m_s)`` arrays of the same length (module docstring, item 5)."""
    u10 = np.maximum(np.asarray(mean_speed_m_s, dtype=float), 0.0)
    p20 = profile_factor(H20_M, p.height_m, WindProfileParams())
    su, _, _, lu, _, _ = dryden_low_altitude(p.height_m, 1.0)          # sigma_u per m/s of W20, L_u
    sigma = su * p20 * u10
    a = np.maximum(u10, 1.0) * p.turbulence_step_s / lu
    phi = np.exp(-a)
    q = np.sqrt(1.0 - phi * phi)
    z = rng.standard_normal(len(u10))
    x = np.empty(len(u10))
    xk = z[0]
    for k in range(len(u10)):
        if k:
            xk = phi[k] * xk + q[k] * z[k]
        x[k] = xk
    return sigma * x, sigma


def _parse_start(start_utc: str) -> float:
    import datetime as dt

    d = dt.datetime.strptime(start_utc, "%Y-%m-%d %H:%M")
    return float(calendar.timegm(d.timetuple()))


def generate(p: SynthWindParams | None = None, seed: int = 0, start_utc: str = DEFAULT_START_UTC) -> WindSeries:
    """The synthetic log as a :class:`WindSeries` (module docstring)."""
    p = p or SynthWindParams()
    ss = np.random.SeedSequence([int(seed), 0x5E1D])
    r_speed, r_dir, r_front, r_turb = (np.random.default_rng(s) for s in ss.spawn(4))
    dt = p.report_interval_s
    n = int(math.floor(p.duration_h * 3600.0 / dt)) + 1
    t_rel = np.arange(n) * dt
    speed = _ou(n, p.mean_speed_m_s, p.speed_sd_m_s, p.speed_tau_s, dt, r_speed)
    ang = _ou(n, p.mean_dir_from_deg, p.dir_sd_deg, p.dir_tau_s, dt, r_dir)
    fronts = front_times_s(p, r_front, t_rel[-1])

    def front_sum(t):
        f = np.zeros_like(t, dtype=float)
        for t0 in fronts:
            f += front_shape(p, t - t0)
        return f

    fr = front_sum(t_rel)
    speed = np.maximum(speed + p.front_speed_jump_m_s * fr, 0.0)
    ang = np.mod(ang + p.front_veer_deg * fr, 360.0)
    calm = speed == 0.0
    ang = np.where(calm, 0.0, ang)
    gust = np.full(n, np.nan)
    if p.turbulence and n > 1:
        tt = np.arange(0.0, t_rel[-1] + 1e-9, p.turbulence_step_s)
        u_mean = np.interp(tt, t_rel, speed)
        u, _ = along_wind_turbulence(p, u_mean, r_turb)
        inst = u_mean + u
        k = np.minimum(np.searchsorted(t_rel, tt, side="left"), n - 1)   # sample in (t_{k-1}, t_k] -> report k
        peak = np.full(n, -np.inf)
        np.maximum.at(peak, k, inst)
        gust[1:] = np.maximum(peak[1:], speed[1:])
    t0 = _parse_start(start_utc)
    return WindSeries(station=p.station, source=f"<synthetic seed {seed}>", t_s=t0 + t_rel, speed_m_s=speed,
                      dir_from_deg=ang, gust_m_s=gust, variable=np.zeros(n, dtype=bool), height_m=p.height_m)


def _iso(t_s: float) -> str:
    import datetime as dt

    return dt.datetime.fromtimestamp(float(t_s), tz=dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def write_log(series: WindSeries, path: str | Path, comment: str = "") -> Path:
    """Write a series as a ``plain_csv`` wind log (readable by :func:`sim_bridge.wind.logs.read_wind_log`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [f"# {c}" for c in comment.splitlines() if c.strip()]
    lines += [f"# station: {series.station}", f"# height_m: {series.height_m:g}",
              "time_utc,speed_m_s,dir_from_deg,gust_m_s"]
    for t, s, d, g in zip(series.t_s, series.speed_m_s, series.dir_from_deg, series.gust_m_s):
        lines.append(f"{_iso(t)},{s:.3f},{d:.1f},{'' if not math.isfinite(g) else f'{g:.3f}'}")
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(path)
    return path


def synth_log(path: str | Path, p: SynthWindParams | None = None, seed: int = 0,
              start_utc: str = DEFAULT_START_UTC) -> Path:
    """Generate and write a synthetic log; returns its path."""
    p = p or SynthWindParams()
    s = generate(p, seed, start_utc)
    note = (f"synthetic wind of sim_bridge/wind/synth.py (seed {seed}): OU mean speed {p.mean_speed_m_s:g} "
            f"+- {p.speed_sd_m_s:g} m/s (tau {p.speed_tau_s:g} s), direction {p.mean_dir_from_deg:g} +- "
            f"{p.dir_sd_deg:g} deg, gust fronts {p.front_rate_per_h:g}/h, Dryden gust column")
    return write_log(s, path, note)


def demo_wind_log(out_dir: str | Path, seed: int = 0) -> Path:
    """The demo's default wind: the default generator at ``seed``, written into the report folder."""
    return synth_log(Path(out_dir) / f"wind_synth_seed{seed}.csv", SynthWindParams(), seed)
