"""``ewr bench sim [--json PATH] [--repeats N]``: simulated vehicle steps per second.

One vehicle flies a 30-minute mission (takeoff, a loop of waypoints across the delivery area) at 10 Hz
physics under the true wind replayed from the CLE storm log (a synthetic series if the log reader is not
available): every step samples the wind (mean + Dryden turbulence + gusts), steps the truth physics and
battery, and synthesizes telemetry at the configured rates. Figures are medians over several repeats
(``time.perf_counter``), each with the same seeds. References measured in the same run:

- ``physics_only``: the same mission with a constant wind and no telemetry (the physics alone);
- ``numpy_turbulence``: the Dryden forming-filter update written the obvious way, with numpy 2x2
  matrices per step, against the scalar ``math`` hot path of :class:`~sim_bridge.wind.field.TurbulenceState`;
- ``components``: wind sampling, vehicle step and telemetry each timed alone along a recorded mission
  (their sum is below the full loop: interleaved, the three compete for the CPU caches).

The battery is enlarged (``capacity_wh = 200``) so that the mission is never cut short by a landing or
a crash, which would make later steps cheaper.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from agent.adapters.toml_config import REPO_ROOT

CLE_LOG = Path(os.environ.get("EWR_SHARED_DATA", REPO_ROOT.parent / "shared" / "data")) / "wind" / "iem_asos_CLE_2010-10-23_28_storm.csv"  # read in place
DT_S = 0.1
MISSION_S = 1800.0
TARGET_STEPS_PER_S = 50_000.0


def _series():
    try:
        from sim_bridge.wind.logs import read_wind_log

        if CLE_LOG.exists():
            return read_wind_log(CLE_LOG), str(CLE_LOG)
    except ImportError:
        pass
    from sim_bridge.wind.series import WindSeries

    t = np.arange(0.0, 6 * 24 * 3600.0, 3600.0) + 1.2878e9
    k = np.arange(len(t))
    speed = 6.0 + 4.0 * np.sin(k / 12.0) ** 2
    return (WindSeries("SYN", "synthetic", t, speed, (200.0 + 2.0 * k) % 360.0, np.full(len(t), np.nan),
                       np.zeros(len(t), bool)), "synthetic")


def _config():
    from sim_bridge.params import SimConfig, load_sim_config

    try:
        cfg = load_sim_config()
    except Exception:  # noqa: BLE001 - a bench falls back to the defaults
        cfg = SimConfig()
    return dataclasses.replace(cfg, battery=dataclasses.replace(cfg.battery, capacity_wh=200.0),
                               replay=dataclasses.replace(cfg.replay, start_offset_s=36 * 3600.0, speedup=20.0))


WAYPOINTS = ((2000.0, 0.0), (2000.0, 2500.0), (-1500.0, 2500.0), (-1500.0, -2000.0), (0.0, 0.0))


def run_mission(cfg, series, *, turbulence: bool = True, telemetry: bool = True, seed: int = 7) -> dict:
    """Fly the benchmark mission once; returns timing and outcome."""
    from sim_bridge.vehicle.telemetry import TelemetrySynth
    from sim_bridge.vehicle.physics import Command, vehicle_from_config
    from sim_bridge.wind.field import TrueWindField

    ss = np.random.SeedSequence(seed).spawn(4)
    field = TrueWindField(series, cfg.wind_field, rng=np.random.default_rng(ss[0]))
    turb = field.turbulence(np.random.default_rng(ss[1]))
    veh = vehicle_from_config(cfg, np.random.default_rng(ss[2]))
    tel = TelemetrySynth(cfg.telemetry, np.random.default_rng(ss[3]), cells=cfg.battery.cells)
    cmds = [Command(target_ne_m=w, target_alt_m=40.0) for w in WAYPOINTS]
    steps = int(round(MISSION_S / DT_S))
    wind0 = field.mean_at(0.0, 0.0, 40.0, 0.0)
    s = veh.state
    k = 0
    cmd = cmds[0]
    n_rec = 0
    sample = turb.sample_neu
    step = veh.step
    tstep = tel.step
    t0 = time.perf_counter()
    for _ in range(steps):
        if turbulence:
            w = sample(s.n_m, s.e_m, s.alt_m, s.t_s + DT_S, s.airspeed_m_s, DT_S)
        else:
            w = wind0
        s = step(cmd, w, DT_S)
        if telemetry:
            n_rec += len(tstep(s))
        if s.arrived:
            k = (k + 1) % len(cmds)
            cmd = cmds[k]
    el = time.perf_counter() - t0
    return {"seconds": el, "steps": steps, "steps_per_s": steps / el, "records": n_rec,
            "crashed": s.crashed, "energy_used_wh": s.energy_used_wh, "final_soc": s.soc}


def component_us(cfg, series, seed: int = 7) -> dict:
    """Per-step cost (us) of each component alone, replayed along one recorded mission."""
    from sim_bridge.vehicle.telemetry import TelemetrySynth
    from sim_bridge.vehicle.physics import Command, vehicle_from_config
    from sim_bridge.wind.field import TrueWindField

    ss = np.random.SeedSequence(seed).spawn(4)
    field = TrueWindField(series, cfg.wind_field, rng=np.random.default_rng(ss[0]))
    turb = field.turbulence(np.random.default_rng(ss[1]))
    veh = vehicle_from_config(cfg, np.random.default_rng(ss[2]))
    cmds = [Command(target_ne_m=w, target_alt_m=40.0) for w in WAYPOINTS]
    s, k, states, winds = veh.state, 0, [], []
    for _ in range(int(round(MISSION_S / DT_S))):
        w = turb.sample_neu(s.n_m, s.e_m, s.alt_m, s.t_s + DT_S, s.airspeed_m_s, DT_S)
        s = veh.step(cmds[k], w, DT_S)
        states.append(s)
        winds.append(w)
        if s.arrived:
            k = (k + 1) % len(cmds)
    n = len(states)
    turb2 = field.turbulence(np.random.default_rng(ss[1]))
    prev = veh.state
    t0 = time.perf_counter()
    for s in states:
        turb2.sample_neu(s.n_m, s.e_m, s.alt_m, s.t_s, s.airspeed_m_s, DT_S)
    wind_us = (time.perf_counter() - t0) / n * 1e6
    tel = TelemetrySynth(cfg.telemetry, np.random.default_rng(ss[3]), cells=cfg.battery.cells)
    t0 = time.perf_counter()
    for s in states:
        tel.step(s)
    tel_us = (time.perf_counter() - t0) / n * 1e6
    veh2 = vehicle_from_config(cfg, np.random.default_rng(ss[2]))
    k = 0
    t0 = time.perf_counter()
    for w in winds:
        prev = veh2.step(cmds[k], w, DT_S)
        if prev.arrived:
            k = (k + 1) % len(cmds)
    veh_us = (time.perf_counter() - t0) / n * 1e6
    return {"wind_us": wind_us, "vehicle_us": veh_us, "telemetry_us": tel_us}


def numpy_turbulence_reference(n_steps: int, seed: int = 3) -> float:
    """Steps/s of the Dryden update done per step with numpy matrices (the reference for the scalar path)."""
    from sim_bridge.wind.field import lateral_discretization

    rng = np.random.default_rng(seed)
    x_u = np.zeros(1)
    x_v = np.zeros(2)
    x_w = np.zeros(2)
    c = np.array([math.sqrt(3.0), 1.0 - math.sqrt(3.0)]) / math.sqrt(2.0)
    lu, lw, v = 150.0, 12.0, 12.0
    t0 = time.perf_counter()
    for k in range(n_steps):
        vk = v + 0.5 * math.sin(0.01 * k)
        a = vk * DT_S / lu
        phi_u = np.exp(-a)
        x_u = phi_u * x_u + np.sqrt(1.0 - phi_u ** 2) * rng.standard_normal(1)
        for (x, aa) in ((x_v, a), (x_w, vk * DT_S / lw)):
            e1, l11, l21, l22 = lateral_discretization(aa)
            phi = e1 * np.array([[1.0, 0.0], [aa, 1.0]])
            chol = np.array([[l11, 0.0], [l21, l22]])
            x[:] = phi @ x + chol @ rng.standard_normal(2)
        out = np.array([x_u[0], c @ x_v, c @ x_w]) * np.array([1.5, 1.5, 1.0])
        _ = out
    return n_steps / (time.perf_counter() - t0)


def scalar_turbulence(n_steps: int, series, cfg, seed: int = 3) -> float:
    from sim_bridge.wind.field import TrueWindField

    field = TrueWindField(series, cfg.wind_field, rng=np.random.default_rng(seed))
    turb = field.turbulence(np.random.default_rng(seed + 1))
    t0 = time.perf_counter()
    for k in range(n_steps):
        turb.sample_neu(0.0, 0.0, 40.0, k * DT_S, 12.0 + 0.5 * math.sin(0.01 * k), DT_S)
    return n_steps / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ewr bench sim", description=__doc__.split("\n")[0])
    ap.add_argument("--json", metavar="PATH", help="also write the figures as JSON")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    series, source = _series()
    cfg = _config()
    full, phys, np_ref, sc_ref, comp = [], [], [], [], []
    last = None
    run_mission(cfg, series)  # warm-up (imports, caches)
    for _ in range(max(args.repeats, 1)):
        last = run_mission(cfg, series)
        full.append(last["steps_per_s"])
        phys.append(run_mission(cfg, series, turbulence=False, telemetry=False)["steps_per_s"])
        np_ref.append(numpy_turbulence_reference(5000))
        sc_ref.append(scalar_turbulence(5000, series, cfg))
        comp.append(component_us(cfg, series))
    med = statistics.median
    res = {
        "wind_log": source,
        "mission_s": MISSION_S, "dt_s": DT_S, "steps": last["steps"], "repeats": len(full),
        "steps_per_s": med(full),
        "mission_seconds": last["steps"] / med(full),
        "target_steps_per_s": TARGET_STEPS_PER_S,
        "meets_target": med(full) >= TARGET_STEPS_PER_S,
        "physics_only_steps_per_s": med(phys),
        "full_over_physics_only": med(full) / med(phys),
        "turbulence_scalar_steps_per_s": med(sc_ref),
        "turbulence_numpy_per_step_steps_per_s": med(np_ref),
        "scalar_over_numpy_turbulence": med(sc_ref) / med(np_ref),
        "component_us_per_step": {key: med([c[key] for c in comp]) for key in comp[0]},
        "records_per_mission": last["records"],
        "crashed": last["crashed"], "energy_used_wh": last["energy_used_wh"],
    }
    print(f"ewr bench sim: one vehicle, {MISSION_S / 60:.0f}-min mission at {1 / DT_S:.0f} Hz "
          f"({res['steps']} steps), wind {source}, median of {res['repeats']}")
    print(f"  full (wind mean+turbulence, physics, telemetry): {res['steps_per_s']:>10,.0f} steps/s "
          f"({res['mission_seconds']:.3f} s per mission; target {TARGET_STEPS_PER_S:,.0f}: "
          f"{'met' if res['meets_target'] else 'NOT met'})")
    print(f"  reference, physics alone:                        {res['physics_only_steps_per_s']:>10,.0f} steps/s "
          f"(full / physics = {res['full_over_physics_only']:.2f})")
    print(f"  turbulence, scalar math:                         {res['turbulence_scalar_steps_per_s']:>10,.0f} steps/s")
    print(f"  reference, turbulence numpy per step:            "
          f"{res['turbulence_numpy_per_step_steps_per_s']:>10,.0f} steps/s "
          f"(scalar / numpy = {res['scalar_over_numpy_turbulence']:.1f}x)")
    c = res["component_us_per_step"]
    print(f"  components alone, us per step: wind {c['wind_us']:.1f}, vehicle {c['vehicle_us']:.1f}, "
          f"telemetry {c['telemetry_us']:.1f} (sum {sum(c.values()):.1f}; full loop "
          f"{1e6 / res['steps_per_s']:.1f})")
    print(f"  telemetry records per mission: {res['records_per_mission']}, energy used "
          f"{res['energy_used_wh']:.1f} Wh, crashed: {res['crashed']}")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
