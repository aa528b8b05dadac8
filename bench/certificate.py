"""``ewr bench certificate``: how tight the return certificate is, per flown sortie and per wind regime.

Each sortie of seeded small worlds flown by EWR on the campaign's truth physics (``run_mission(trace=True)``)
per wind log of ``../shared/data/wind`` (steady: CVG 5-minute; light: VOHY; storm: CLE, GRB, MSP). Per sortie
that delivered and came back:

- need = the launch decision's certified need, E_rem - margin = E(e) + dE_W(e) + E_ret(u) + E_safe (+ the drop
  hover) of the core's decision rule (``StepContext.margin_terms``, as logged in the trace);
- actual = the truth battery's energy from the launch decision (after the take-off and launch hover, which
  E_rem at the decision already reflects) to the landing;
- ratio = need / actual (1 is a certificate with nothing to spare; the floor E_res is never meant to be used);
- the gap need - actual split exactly into: dE_W summed over the flown edges (wind worst case), the floor
  (E_res + the reading's resolution), the margin's other terms (alpha_w sigma_E, dE_soc, rho_phase, the drop
  hover, and the planned return's difference from the flown one) = need - sum E - sum dE_W - floor, the
  model's bias on the edges (sum E - sum actual), and the flight off the edges after the launch decision
  (hovers, waits, landing: its actual energy, negative: the certificate prices it only through the margin). The dominant term is the largest.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from bench.energy import SHARED, mission_edge_rows

REGIMES = (
    ("steady", "iem_hfmetar5min_CVG_2024-03-01_tab.txt"),
    ("light", "iem_asos_VOHY_2014-03_tab.txt"),
    ("storm", "iem_asos_CLE_2010-10-23_28_storm.csv"),
    ("storm", "iem_asos_GRB_2010-10-23_28_storm.csv"),
    ("storm", "iem_asos_MSP_2010-10-23_28_storm.csv"),
)
TERMS = ("wind worst case dE_W", "reserve floor", "other margin terms", "model bias on edges", "off-edge flight")


def sortie_rows(result, graph, params) -> list[dict]:
    """Per delivered sortie of a traced mission: need, actual, ratio and the split of need - actual."""
    edges = mission_edge_rows(result, graph, params)
    launch = {}
    for d in result.trace or []:
        if d["edge"] is not None and (d["uav"], d["sortie"]) not in launch and d["margin_wh"] is not None \
                and math.isfinite(d["margin_wh"]):
            launch[(d["uav"], d["sortie"])] = d
    out = []
    for s in result.sortie_energy or []:
        key = (s["uav"], s["sortie"])
        if not s["delivered"] or s["outcome"] != "success" or key not in launch:
            continue
        es = [x for x in edges if (x["uav"], x["sortie"]) == key]
        d = launch[key]
        need = d["e_rem_wh"] - d["margin_wh"]
        actual = s["energy_wh"] - d["energy_used_wh"]          # from the launch decision to the landing
        e_sum = sum(x["e_wh"] for x in es)
        dew = sum(x["de_w_wh"] for x in es)
        act_edges = sum(x["actual_wh"] for x in es)
        floor = params.floor_wh
        terms = {"wind worst case dE_W": dew, "reserve floor": floor,
                 "other margin terms": need - e_sum - dew - floor, "model bias on edges": e_sum - act_edges,
                 "off-edge flight": -(actual - act_edges)}
        dom = max(terms, key=lambda k: terms[k])
        out.append({"uav": s["uav"], "sortie": s["sortie"], "need_wh": need, "actual_wh": actual,
                    "ratio": need / actual, "before_launch_wh": d["energy_used_wh"], "edges": len(es), "terms_wh": terms, "dominant": dom})
    return out


def run(worlds: int, wind_dir: Path, customers: int = 6, seed0: int = 100) -> list[dict]:
    from agent.adapters.toml_config import load_model_params
    from agent.core.estimation.params import EstimatorParams
    from agent.core.scenario import generate_scenario
    from agent.core.step import graph_and_windows
    from sim_bridge.experiments import fast_mission as fm
    from sim_bridge.params import load_sim_config
    from sim_bridge.wind.logs import read_wind_log

    params, sim = load_model_params(None), load_sim_config(None)
    rows = []
    for regime, name in REGIMES:
        path = wind_dir / name
        if not path.is_file():
            print(f"  {name}: not found in {wind_dir}")
            continue
        series = read_wind_log(path, max_gap_s=36000.0)   # the campaign's [wind] max_gap_s (VOHY has 10 h gaps)
        span = float(series.t_s[-1] - series.t_s[0])
        rng = np.random.default_rng([seed0, len(rows)])
        for w in range(worlds):
            sc = generate_scenario(customers, 1, seed=int(seed0 + w))
            off = float(rng.uniform(0.0, max(span - 6 * 3600.0, 1.0)))
            setup = fm.MissionSetup(sc, series, off, 1.0, int(seed0 + 17 * w), "ardupilot", 100.0)
            r = fm.run_mission(setup, "EWR", params, sim, EstimatorParams(), fm.FidelityParams(), trace=True)
            g, _ = graph_and_windows(sc)
            for x in sortie_rows(r, g, params):
                rows.append({"regime": regime, "log": name, "world": w, **x})
    return rows


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="ewr bench certificate", description=__doc__.split("\n")[0])
    ap.add_argument("--worlds", type=int, default=2, help="seeded worlds per wind log (6 customers, 1 UAV)")
    ap.add_argument("--wind-dir", type=Path, default=SHARED / "wind")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    rows = run(args.worlds, args.wind_dir)
    print("| regime | sorties | need / actual median | min | max | dominant term (sorties) | mean split of need - actual (Wh) |")
    print("|---|---|---|---|---|---|---|")
    for regime in dict.fromkeys(r for r, _ in REGIMES):
        rs = [x for x in rows if x["regime"] == regime]
        if not rs:
            print(f"| {regime} | 0 | - | - | - | - | - |")
            continue
        q = np.array([x["ratio"] for x in rs])
        dom = {}
        for x in rs:
            dom[x["dominant"]] = dom.get(x["dominant"], 0) + 1
        split = ", ".join(f"{t} {np.mean([x['terms_wh'][t] for x in rs]):+.1f}" for t in TERMS)
        print(f"| {regime} | {len(rs)} | {np.median(q):.2f} | {q.min():.2f} | {q.max():.2f} | "
              + ", ".join(f"{k} ({v})" for k, v in sorted(dom.items(), key=lambda kv: -kv[1])) + f" | {split} |")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1, default=float))
        print(f"written: {args.json}")
    return 0
