"""``ewr bench energy``: measured energy against the certified energy, per edge, and the model's form on a real airframe.

Per edge, ratio = actual / certified, certified = E + dE_W of the core (:func:`agent.core.energy.edge_energy`,
the planner's own power terms for the payload carried) under the claim the edge was decided with:

- **campaign truth** (``--worlds N``): ``run_mission(trace=True)`` of the campaign's main experiment (EWR,
  configs/paper.toml unless ``--config``), actual = the truth battery's terminal energy over the edge (from the
  Goto to the arrival), claim = the per-edge wind and eps_W of the decision. ``inside``: the truth's mean
  wind on the edge stayed in the claimed disk (:func:`edge_truth_inside`); an inside edge above its
  certified energy is a hole in the certificate and must not exist.
- **agent flight log** (``--flight-log JSONL``, ``ewr agent`` on sim_bridge): each decision record rebuilt
  with the core (as ``ewr replay``), actual = E_rem at the decision minus E_rem at the decision at the
  edge's end node (BATTERY_STATUS energy, as the agent read it).
- **recorded autopilot sessions** (``../shared/data/ardupilot-sitl``, ``px4-sitl``): the legs of level flight
  between the companion's commands (:func:`agent.cli.calibrate_power.tlog_legs`), actual = BATTERY_STATUS
  energy_consumed over the leg, certified = E of the measured ground track (straight start -> end, its
  direction) in the true wind the README states (eps 0: the claim is the truth), at the V_A the agent
  plans with there (min of WPNAV_SPEED 10 m/s and the model's 12 m/s), with the configured model and with
  the model calibrated on the OTHER sessions (leave one session out: not a training error).
- **DJI Matrice 100** (``../shared/data/energy-m100/flights_full.csv``, 181 real flights, Rodrigues et al.
  2021, CC BY 4.0): one row per flight, so the family is fitted per flight: E = hover/induced power over the
  cruise time (R1 is one route: time ~ 1 / speed, induced ~ (m / m0)^1.5) + profile (~ v^2 x time = v) +
  parasite (~ v^3 x time = v^2) + climb (altitude x m) + hover over the climb (altitude x (m / m0)^1.5) + a
  take-off/landing constant (x (m / m0)^1.5); least squares on the relative error on 70 % of the flights
  (seeded), scored on the other 30 %; and the same with the log duration x (m / m0)^1.5 as one more term.

Every figure is computed in this run from the data named.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
from pathlib import Path

import numpy as np

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
M100_BODY_KG = 3.4      # Matrice 100 with one TB48D pack and the delivery rig (assumed; the table has no mass)
# recorded sessions: (autopilot, file, wind FROM deg, speed m/s) as their READMEs state
SESSIONS = (
    ("ardupilot", "companion-delivery-wind5.tlog", 90.0, 5.0),
    ("ardupilot", "companion-flight-wind5.tlog", 90.0, 5.0),
    ("ardupilot", "companion-turbulent-wind8.tlog", 45.0, 8.0),
    ("ardupilot", "companion-strongwind12.tlog", 90.0, 12.0),
    ("ardupilot", "companion-reboot-midflight.tlog", 270.0, 5.0),
    ("ardupilot", "companion-request-data-stream.tlog", 0.0, 0.0),
    ("ardupilot", "companion-refusals.tlog", 0.0, 0.0),
    ("ardupilot", "mavproxy-gcs-session.tlog", 0.0, 0.0),
    ("px4", "companion-drag-wind.tlog", 0.0, 0.0),
    ("px4", "companion-reposition-land.tlog", 0.0, 0.0),
    ("px4", "companion-rtl.tlog", 0.0, 0.0),
)
ARDUPILOT_WPNAV_SPEED_M_S = 10.0


def certified_wh(params, length_m: float, unit_ne, claim_ne, eps_m_s: float, payload_kg: float) -> tuple[float, float]:
    """(E, dE_W) of one edge with the core's functions under the claim (claim_ne, eps)."""
    from agent.core.energy import edge_energy, power_terms

    ee = edge_energy(np.array([length_m]), np.asarray(unit_ne, float).reshape(1, 2),
                     np.asarray(claim_ne, float).reshape(1, 2), np.array([eps_m_s]), power_terms(params, payload_kg),
                     params.uav.airspeed_m_s, params.planner.min_ground_speed_m_s)
    return float(ee.energy_wh[0]), float(ee.de_w_wh[0])


def summary(rows: list[dict]) -> dict:
    """Median and worst actual/certified, and the edges whose wind stayed inside the claim but exceeded it."""
    r = np.array([x["ratio"] for x in rows if math.isfinite(x["ratio"])])
    re_ = np.array([x["actual_wh"] / x["e_wh"] for x in rows if x.get("e_wh", 0) > 0 and math.isfinite(x["ratio"])])
    return {"edges": len(rows), "median_ratio": float(np.median(r)) if r.size else math.nan,
            "median_ratio_to_e": float(np.median(re_)) if re_.size else math.nan,
            "worst_ratio": float(np.max(r)) if r.size else math.nan,
            "inside_exceeded": sum(1 for x in rows if x["inside"] and x["ratio"] > 1.0),
            "outside": sum(1 for x in rows if not x["inside"])}


# ------------------------------------------------------------------------------------- campaign truth
def mission_edge_rows(result, graph, params) -> list[dict]:
    """Per edge flown to its end in a traced ``run_mission`` result: actual (the truth battery) / certified."""
    rows = []
    for x in result.edge_energy or []:
        if not x["arrived"]:
            continue
        e = x["edge"]
        e_wh, de_wh = certified_wh(params, float(graph.length_m[e]), graph.unit_ne[e], x["claim_ne"], x["eps_m_s"],
                                   x["payload_kg"])
        rows.append({"uav": x["uav"], "sortie": x["sortie"], "edge": e, "actual_wh": x["energy_wh"], "e_wh": e_wh,
                     "de_w_wh": de_wh, "certified_wh": e_wh + de_wh, "ratio": x["energy_wh"] / (e_wh + de_wh),
                     "inside": x["inside"], "eps_m_s": x["eps_m_s"], "payload_kg": x["payload_kg"]})
    return rows


def campaign_edges(worlds: int, config: str | None, budget_pct: float | None = None) -> list[dict]:
    from sim_bridge.experiments import fast_mission as fm
    from sim_bridge.experiments.campaign import trial as T
    from sim_bridge.experiments.campaign.config import TrialSpec, load_campaign_config
    from sim_bridge.experiments.campaign.trial import _params_for, _setup

    cfg = load_campaign_config(config)
    ctx = T.WorkerContext.load(cfg)
    T.init_context(ctx, single_thread=True)
    budget = budget_pct if budget_pct is not None else cfg.campaign.budgets_pct[0]
    rows = []
    for trial in range(worlds):
        spec = TrialSpec("main", "EWR", budget, math.nan, cfg.campaign.customers, cfg.uavs, trial)
        setup, ws, _ = _setup(cfg, spec, ctx)
        params = _params_for(cfg, spec)
        r = fm.run_mission(setup, "EWR", params, cfg.sim, cfg.estimator, cfg.fidelity, agent=cfg.agent, trace=True)
        g, _ = fm.graph_and_windows(setup.scenario)
        rows += [{"world": trial, "log": ws["log_file"], **x} for x in mission_edge_rows(r, g, params)]
    return rows


# ------------------------------------------------------------------------------------- agent flight log
def flight_log_edges(path: Path, agent_config=None, model_config=None) -> list[dict]:
    """Decisions of an ``ewr agent`` flight log rebuilt with the core; actual from E_rem between decisions."""
    from agent.adapters.toml_config import load_model_params
    from agent.core.scenario import generate_scenario
    from agent.core.step import UavObservation, graph_and_windows
    from agent.core.pipeline import decision_inputs
    from agent.config import load_agent_config

    cfg = load_agent_config(agent_config)
    params = load_model_params(model_config)
    recs = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    sp = next((r.get("scenario") for r in recs if r.get("event") == "start" and r.get("scenario")),
              {"customers": cfg.scenario.customers, "uavs": cfg.scenario.uavs, "seed": cfg.scenario.seed})
    g, _ = graph_and_windows(generate_scenario(int(sp["customers"]), int(sp["uavs"]), seed=int(sp["seed"])))
    decs = [r for r in recs if r.get("event") == "decision"]
    rows = []
    for a, b in zip(decs[:-1], decs[1:]):
        e = a["decision"]["edge"]
        if e is None or b["obs"]["node"] != int(g.dst[e]):
            continue
        obs = UavObservation(**a["obs"])
        p = params
        if a.get("airspeed_m_s") is not None and a["airspeed_m_s"] != params.uav.airspeed_m_s:
            p = dataclasses.replace(params, uav=dataclasses.replace(params.uav, airspeed_m_s=float(a["airspeed_m_s"])))
        wind = decision_inputs(g, p, a["estimate"], a["uav_ne_m"], cfg.wind_map, a.get("prev_mean"),
                               fleet_obs=a.get("fleet_obs"))
        e_wh, de_wh = certified_wh(p, float(g.length_m[e]), g.unit_ne[e], wind.mean_ne_m_s[e], float(wind.eps_m_s[e]),
                                   obs.payload_kg)
        actual = a["obs"]["energy_rem_wh"] - b["obs"]["energy_rem_wh"]
        rows.append({"edge": e, "t_s": a["t_s"], "actual_wh": actual, "e_wh": e_wh, "de_w_wh": de_wh,
                     "certified_wh": e_wh + de_wh, "ratio": actual / (e_wh + de_wh), "inside": True,
                     "eps_m_s": float(wind.eps_m_s[e])})
    return rows


# ------------------------------------------------------------------------------------- recorded sessions
def session_legs(shared: Path, params, sessions=SESSIONS) -> tuple[list[dict], list[str]]:
    """Every leg of level flight of the recorded sessions with its measured energy, or a note per session."""
    from agent.cli.calibrate_power import tlog_legs
    from agent.core.errors import InputError

    out, notes = [], []
    for ap, name, frm, spd in sessions:
        path = shared / f"{ap}-sitl" / name
        if not path.is_file():
            notes.append(f"{ap}/{name}: not found")
            continue
        th = math.radians(frm)
        wind = (-spd * math.cos(th), -spd * math.sin(th))
        try:
            legs, note = tlog_legs(path, wind, mass_kg=params.uav.body_mass_kg)
        except InputError as exc:
            notes.append(f"{ap}/{name}: {exc}")
            continue
        if note or not legs:
            notes.append(f"{ap}/{name}: {note or 'no leg of level flight'}")
        for lg in legs:
            out.append({"autopilot": ap, "session": name, "wind_ne": wind, "leg": lg})
    return out, notes


def session_rows(legs: list[dict], params) -> list[dict]:
    """Per leg: actual / E(ground track, true wind) with the configured model and the leave-one-session-out
    calibrated one; the ratio of time (actual duration / the model's l / V_G) and of power."""
    from agent.core.energy import liu_power_w
    from agent.core.estimation.power_fit import fit_power_legs

    pv = dataclasses.replace(params, uav=dataclasses.replace(
        params.uav, airspeed_m_s=min(params.uav.airspeed_m_s, ARDUPILOT_WPNAV_SPEED_M_S)))
    m0 = params.uav.body_mass_kg
    rows = []
    for x in legs:
        lg = x["leg"]
        others = [y["leg"].leg for y in legs if y["session"] != x["session"] and y["autopilot"] == x["autopilot"]]
        cal = None
        if len(others) >= 3:
            f = fit_power_legs(others, params)
            cal = dataclasses.replace(pv, uav=dataclasses.replace(pv.uav, cruise_power_w=f.cruise_power_w *
                                      liu_power_w(pv.uav.airspeed_m_s, m0, params.power) /
                                      liu_power_w(params.uav.airspeed_m_s, m0, params.power),
                                      hover_power_w=f.hover_power_w))
        if lg.ground_m < 50.0:       # a hover: the model's hover power over the leg's time
            from agent.core.energy import hover_coefficients, hover_power_wind_w

            w = math.hypot(*x["wind_ne"])
            e = float(hover_power_wind_w(hover_coefficients(pv, 0.0), w)) * lg.leg.duration_s / 3600.0
            e_cal = (float(hover_power_wind_w(hover_coefficients(cal, 0.0), w)) * lg.leg.duration_s / 3600.0
                     if cal else math.nan)
            t_model = lg.leg.duration_s
            e_cap = e_cal
        else:
            e, _ = certified_wh(pv, lg.ground_m, lg.track_ne, x["wind_ne"], 0.0, 0.0)
            e_cal = certified_wh(cal, lg.ground_m, lg.track_ne, x["wind_ne"], 0.0, 0.0)[0] if cal else math.nan
            from agent.core.wind import decompose, ground_speed_m_s

            wp, wq = decompose(np.asarray(x["wind_ne"], float).reshape(1, 2), np.asarray(lg.track_ne).reshape(1, 2))
            vg = float(ground_speed_m_s(wp, wq, pv.uav.airspeed_m_s)[0])
            t_model = lg.ground_m / vg
            # the same calibrated model with the autopilot's ground-speed limit (ArduCopter holds WPNAV_SPEED
            # over ground): V_G = min(V_G, WPNAV_SPEED), the energy scales with the time
            e_cap = e_cal * vg / min(vg, ARDUPILOT_WPNAV_SPEED_M_S) if cal else math.nan
        rows.append({"autopilot": x["autopilot"], "session": x["session"], "leg": lg.leg.label,
                     "ground_m": lg.ground_m, "duration_s": lg.leg.duration_s, "actual_wh": lg.leg.energy_wh,
                     "e_wh": e, "certified_wh": e, "ratio": lg.leg.energy_wh / e, "time_ratio": lg.leg.duration_s / t_model,
                     "calibrated_wh": e_cal, "ratio_calibrated": lg.leg.energy_wh / e_cal if cal else math.nan,
                     "ratio_calibrated_capped": lg.leg.energy_wh / e_cap if cal else math.nan,
                     "inside": True, "mean_ground_speed_m_s": lg.mean_ground_speed_m_s})
    return rows


# ------------------------------------------------------------------------------------- DJI Matrice 100
def m100_fit(csv_path: Path, seed: int, body_kg: float = M100_BODY_KG) -> dict:
    from agent.core.estimation.power_fit import fit_linear_family

    with csv_path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        raise ValueError(f"{csv_path}: no flights")
    v = np.array([float(r["speed"]) for r in rows])
    m = body_kg + np.array([float(r["payload"]) for r in rows]) / 1000.0
    h = np.array([float(r["altitude"]) for r in rows])
    dur = np.array([float(r["duration_s"]) for r in rows])
    e = np.array([float(r["energy_wh"]) for r in rows])
    k = (m / body_kg) ** 1.5
    base = [k / v, v, v * v, h * m / body_kg, h * k, k]
    names = ["induced x cruise time", "profile", "parasite", "climb", "hover in climb", "take-off/landing"]
    out = {"flights": len(rows), "body_kg_assumed": body_kg, "seed": seed}
    for label, cols, nm in (("route family", base, names), ("route family + log duration", base + [dur * k],
                                                            names + ["hover x log duration"])):
        f = fit_linear_family(np.column_stack(cols), e, nm, seed=seed)
        out[label] = dataclasses.asdict(f)
    return out


def _fmt(s: dict) -> str:
    return (f"{s['edges']} edges, actual / certified median {s['median_ratio']:.3f}, worst {s['worst_ratio']:.3f} "
            f"(actual / E alone: median {s['median_ratio_to_e']:.3f}); inside-claim edges "
            f"above certified: {s['inside_exceeded']}, outside the claim: {s['outside']}")


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="ewr bench energy", description=__doc__.split("\n")[0])
    ap.add_argument("--worlds", type=int, default=3, help="campaign worlds (main experiment, EWR); 0 skips")
    ap.add_argument("--config", help="campaign config (default configs/paper.toml as the campaign loads it)")
    ap.add_argument("--flight-log", type=Path, help="an `ewr agent` JSONL flight log to measure")
    ap.add_argument("--fly-wind", type=float, metavar="M_S",
                    help="fly one sortie of `ewr agent` on sim_bridge (ardupilot profile, steady wind at 30 m, as "
                         "`ewr bench winds`) and measure its flight log")
    ap.add_argument("--shared", type=Path, default=SHARED, help="the shared data folder (default ../shared/data)")
    ap.add_argument("--seed", type=int, default=20, help="seed of the Matrice 100 train/test split")
    ap.add_argument("--json", type=Path, help="write every row and summary here")
    args = ap.parse_args(argv)
    from agent.adapters.toml_config import load_model_params

    params = load_model_params()
    report: dict = {}
    if args.worlds > 0:
        rows = campaign_edges(args.worlds, args.config)
        report["campaign"] = {"summary": summary(rows), "rows": rows}
        print(f"campaign truth ({args.worlds} worlds, EWR): {_fmt(report['campaign']['summary'])}")
    logs = [args.flight_log] if args.flight_log else []
    tmp = None
    if args.fly_wind is not None:
        import tempfile

        from bench.winds import KT_PER_M_S, PROFILE_30M, fly_wind_case

        tmp = tempfile.TemporaryDirectory()
        out = Path(tmp.name)
        fly_wind_case(out, 2.0, args.fly_wind / PROFILE_30M * KT_PER_M_S, ramp_min=0, airspeed_m_s=12.0)
        logs.append(out / "flight.jsonl")
    for lp in logs:
        rows = flight_log_edges(lp)
        report.setdefault("flight_logs", []).append({"log": str(lp), "summary": summary(rows), "rows": rows})
        print(f"agent flight log {lp.name} (sim_bridge): {_fmt(summary(rows))}")
        for r in rows:
            print(f"    edge {r['edge']} at {r['t_s']:.0f} s: actual {r['actual_wh']:.2f} Wh, E {r['e_wh']:.2f} + dE_W "
                  f"{r['de_w_wh']:.2f} Wh (eps {r['eps_m_s']:.2f} m/s): {r['ratio']:.3f}")
    if tmp is not None:
        tmp.cleanup()
    legs, notes = session_legs(args.shared, params)
    rows = session_rows(legs, params)
    report["sessions"] = {"rows": rows, "notes": notes}
    for ap_name in ("ardupilot", "px4"):
        rs = [r for r in rows if r["autopilot"] == ap_name]
        if rs:
            s = summary(rs)
            rc = np.array([r["ratio_calibrated"] for r in rs if math.isfinite(r["ratio_calibrated"])])
            report["sessions"][ap_name] = {**s, "calibrated_median": float(np.median(rc)) if rc.size else math.nan,
                                           "calibrated_worst": float(np.max(rc)) if rc.size else math.nan}
            print(f"{ap_name} SITL legs (configured model, true wind, eps 0): {_fmt(s)}")
            rk = np.array([r["ratio_calibrated_capped"] for r in rs if math.isfinite(r["ratio_calibrated_capped"])])
            report["sessions"][ap_name].update(capped_median=float(np.median(rk)) if rk.size else math.nan,
                                               capped_worst=float(np.max(rk)) if rk.size else math.nan)
            if rc.size:
                print(f"    calibrated on the other sessions: median {np.median(rc):.3f}, worst {np.max(rc):.3f}, "
                      f"best {np.min(rc):.3f}; with V_G capped at WPNAV_SPEED {ARDUPILOT_WPNAV_SPEED_M_S:g} m/s: "
                      f"median {np.median(rk):.3f}, worst {np.max(rk):.3f}, best {np.min(rk):.3f}")
            for r in rs:
                print(f"    {r['leg']}: {r['ground_m']:.0f} m in {r['duration_s']:.0f} s, actual {r['actual_wh']:.2f} Wh, "
                      f"model {r['certified_wh']:.2f} Wh ({r['ratio']:.2f}x: time {r['time_ratio']:.2f}x, power "
                      f"{r['ratio'] / r['time_ratio']:.2f}x), calibrated {r['ratio_calibrated']:.3f}x, capped "
                      f"{r['ratio_calibrated_capped']:.3f}x")
        else:
            print(f"{ap_name} SITL: no leg with measured energy")
    for n in notes:
        print(f"    {n}")
    csv_path = args.shared / "energy-m100" / "flights_full.csv"
    if csv_path.is_file():
        f = m100_fit(csv_path, args.seed)
        report["m100"] = f
        for label in ("route family", "route family + log duration"):
            x = f[label]
            print(f"DJI Matrice 100, {label}: fit on {x['train']} flights, held out {x['test']}: per-flight error "
                  f"median {100 * x['test_median_rel']:.1f} %, worst {100 * x['test_worst_rel']:.1f} % (training "
                  f"median {100 * x['train_median_rel']:.1f} %; no model, the mean: {100 * x['baseline_median_rel']:.1f} %)")
    else:
        print(f"DJI Matrice 100: {csv_path} not found")
    if args.json:
        args.json.write_text(json.dumps(report, indent=1, default=float))
        print(f"written: {args.json}")
    return 0
