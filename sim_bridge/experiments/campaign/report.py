"""Campaign report: the sorted per-trial CSV, the fidelity sentence, the Markdown tables beside the paper's
numbers, and the traced mission behind the routing-snapshot figure."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Iterable

from agent.core.planners import PLANNERS
from sim_bridge.experiments.campaign.config import (EXPERIMENTS, PAPER_REAL_LOG_B100, PAPER_SCALABILITY,
                                                    CampaignConfig, TrialSpec)
from sim_bridge.experiments.campaign.stats import issue_target_lines
from sim_bridge.experiments.campaign.trial import CSV_COLUMNS, WorkerContext, _load_series, _setup
from sim_bridge.experiments.fast_mission import run_mission

def write_csv(path: Path, rows: Iterable[dict]) -> None:
    import csv

    order = {e: i for i, e in enumerate(EXPERIMENTS)}
    morder = {m: i for i, m in enumerate(PLANNERS)}
    rs = sorted(rows, key=lambda r: (order.get(r["experiment"], 9), r["customers"], -r["budget_pct"],
                                     r["lambda_risk"], morder.get(r["method"], 99), r["trial"]))
    tmp = path.with_suffix(".csv.tmp")
    with tmp.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(CSV_COLUMNS), extrasaction="ignore")
        w.writeheader()
        for r in rs:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in CSV_COLUMNS})
    tmp.replace(path)


def fidelity_text(cfg: CampaignConfig) -> str:
    f = cfg.fidelity
    return (f"truth physics + Dryden turbulence at {f.physics_hz:g} Hz; telemetry to the estimator: "
            f"GLOBAL_POSITION_INT {f.position_rate_hz:g} Hz, ATTITUDE {f.attitude_rate_hz:g} Hz, autopilot wind "
            f"report ({f.autopilot}: WIND/WIND_COV) {f.wind_report_rate_hz:g} Hz, BATTERY_STATUS "
            f"{f.battery_rate_hz:g} Hz; decisions at every waypoint "
            f"({cfg.agent.flight.acceptance_radius_m if cfg.agent else 12.0:g} m acceptance, the agent's); "
            f"log mean replayed at {cfg.wind.speedup:g}x"
            + (" (physical time)" if cfg.wind.speedup == 1.0 else " (TIME-COMPRESSION STRESS, not physical time)")
            + "; UAVs of a fleet simulated in turn (decoupled routing)")


def snapshot_trace(cfg: CampaignConfig) -> dict:
    """Re-fly one trial with the decision trace on (for the routing-snapshot figure)."""
    sp = cfg.snapshots
    spec = TrialSpec("main", sp.method, sp.budget_pct, math.nan, cfg.campaign.customers, cfg.uavs, sp.trial)
    series = tuple(_load_series(p, cfg.wind.max_gap_s) for p in cfg.log_paths)
    setup, ws, s = _setup(cfg, spec, WorkerContext(cfg, series, {}, None, ""))
    from sim_bridge.experiments.fast_mission import make_field

    field = make_field(setup, cfg.sim)
    r = run_mission(setup, sp.method, cfg.params, cfg.sim, cfg.estimator, cfg.fidelity, agent=cfg.agent,
                    field=field, trace=True)
    return {"setup": setup, "field": field, "result": r, "log": s.station, "spec": spec,
            "alt_m": cfg.agent.flight.cruise_alt_m if cfg.agent else 30.0}


def _f(x, nd: int = 1, pm=None) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    s = f"{x:.{nd}f}"
    if pm is not None and isinstance(pm, (int, float)) and math.isfinite(pm):
        s += f" ± {pm:.{nd}f}"
    return s


def markdown_tables(cfg: CampaignConfig, s: dict) -> str:
    L: list[str] = ["# EWR campaign results", ""]
    run = s.get("run", {})
    L += [f"Config `{cfg.path}`, fingerprint `{cfg.fingerprint()}`. Fidelity: {fidelity_text(cfg)}.", "",
          "Rates are % of trials ± binomial standard error; M_min is mean ± standard deviation over trials "
          "(Wh, clipped at -E_max, over the `M_min n` trials; a sortie refused at launch counts with its best launch margin; `neg` = share of "
          "those with M_min < 0, `clip` = share at the clip); "
          "planning ms is the mean per decision step (estimate -> per-edge wind -> step context -> decide).", ""]
    if run:
        L += [f"Wall time {run.get('wall_s')} s (engine start-up {run.get('startup_s')} s) for "
              f"{run.get('trials_run_now')} trials ({run.get('trials_per_s')} trials/s after start-up, "
              f"{run.get('engine')}, {run.get('workers')} workers; "
              f"{run.get('trials_resumed')} resumed).", ""]
    for bk, ms in s["main"].items():
        L += [f"## Main comparison, {bk} (paper, text: {s['paper']['main_text'].get(bk, '-')})", "",
              "| method | trials | R_succ % | R_fail % | safe abort % | M_min Wh | M_min median | M_min n | neg | clip "
              "| deliveries | energy Wh | planning ms |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for m, a in ms.items():
            L.append(f"| {m} | {a['trials']} | {_f(a['R_succ'], 1, a['R_succ_se'])} | "
                     f"{_f(a['R_fail'], 1, a['R_fail_se'])}"
                     f" | {_f(a['safe_abort'], 1, a['safe_abort_se'])} | {_f(a['M_min_mean'], 2, a['M_min_std'])}"
                     f" | {_f(a['M_min_median'], 2)} | {a['M_min_n']} | {_f(a['M_min_neg_frac'], 2)}"
                     f" | {_f(a['M_min_clipped_frac'], 2)}"
                     f" | {_f(a['deliveries_mean'], 2)}/{_f(a['assigned_mean'], 0)} | {_f(a['energy_used_wh_mean'], 0)}"
                     f" | {_f(a['planning_ms_mean'], 2, a['planning_ms_std'])} |")
        L.append("")
    L += recourse_tables(s)
    rl = s.get("real_log", {})
    if rl.get("all_logs"):
        L += [f"## Validation under real-world wind-log replay, B = {cfg.real_log.budget_pct:g} (paper's table format)",
              "", "Every trial replays a real log (rotated over the shipped logs); paper values beside.", "",
              "| Method | R_succ (%) | R_fail (%) | M_min (Wh) | paper R_succ | paper R_fail | paper M_min |",
              "|---|---|---|---|---|---|---|"]
        for m, a in rl["all_logs"].items():
            p = PAPER_REAL_LOG_B100.get(m)
            pp = (f"{p[0]} ± {p[1]} | {p[2]} ± {p[3]} | {p[4]} ± {p[5]}" if p else "- | - | -")
            L.append(f"| {m} | {_f(a['R_succ'], 1, a['R_succ_se'])} | {_f(a['R_fail'], 1, a['R_fail_se'])} | "
                     f"{_f(a['M_min_mean'], 2, a['M_min_std'])} | {pp} |")
        L += ["", "Per log (R_succ / R_fail / mean M_min):", "",
              "| log | " + " | ".join(cfg.real_log.methods) + " |", "|---" * (len(cfg.real_log.methods) + 1) + "|"]
        for lg, ms in rl.get("per_log", {}).items():
            cells = []
            for m in cfg.real_log.methods:
                a = ms.get(m)
                cells.append(f"{_f(a['R_succ'], 0)} / {_f(a['R_fail'], 0)} / {_f(a['M_min_mean'], 1)} (n={a['trials']})"
                             if a else "-")
            L.append(f"| {lg} | " + " | ".join(cells) + " |")
        L.append("")
        acc = rl.get("acceptance")
        if acc:
            L += [f"**Acceptance line ({acc['label']}: {acc['log']})**", "",
                  "| Method | R_succ (%) | R_fail (%) | M_min (Wh) | trials |", "|---|---|---|---|---|"]
            for m, a in acc["methods"].items():
                L.append(f"| {m} | {_f(a['R_succ'], 1, a['R_succ_se'])} | {_f(a['R_fail'], 1, a['R_fail_se'])} | "
                         f"{_f(a['M_min_mean'], 2, a['M_min_std'])} | {a['trials']} |")
            L.append("")
    if s.get("scalability"):
        L += [f"## Scalability ({cfg.scalability.method}, B = {cfg.scalability.budget_pct:g}; paper values beside)", "",
              "| Customers | UAVs | Nodes | Edges | Planning ms/step | R_succ (%) | trials "
              "| paper: UAVs, nodes, edges, "
              "ms, R_succ |", "|---|---|---|---|---|---|---|---|"]
        for r in s["scalability"]:
            p = PAPER_SCALABILITY.get(r["customers"])
            pp = f"{p[0]}, {p[1]}, {p[2]}, {p[3]} ± {p[4]}, {p[5]} ± {p[6]}" if p else "-"
            L.append(f"| {r['customers']} | {r['uavs']} | {r['nodes']} | {r['edges']} | "
                     f"{_f(r['planning_ms_mean'], 2, r['planning_ms_std'])} | {_f(r['R_succ'], 1, r['R_succ_se'])} | "
                     f"{r['trials']} | {pp} |")
        L.append("")
    if any(s.get("lambda", {}).values()):
        L += [f"## Lambda sensitivity ({cfg.lambda_.method})", "",
              "| budget | lambda | trials | R_succ % | R_fail % | M_min Wh | deliveries |",
              "|---|---|---|---|---|---|---|"]
        for bk, vs in s["lambda"].items():
            for v, a in vs.items():
                L.append(f"| {bk} | {v} | {a['trials']} | {_f(a['R_succ'], 1, a['R_succ_se'])} | "
                         f"{_f(a['R_fail'], 1, a['R_fail_se'])} | {_f(a['M_min_mean'], 2, a['M_min_std'])} | "
                         f"{_f(a['deliveries_mean'], 2)} |")
        L.append("")
    t = s.get("targets") or {}
    if t.get("budgets"):
        L += [f"## Targets ({t['method']}, alpha = {t['alpha']:g}): {'PASS' if t['all_pass'] else 'NOT MET'}", "",
              t["tests"] + ".", ""]
        for bk, res in t["budgets"].items():
            ps = res["pass"]
            L += [f"### {bk}: lowest R_fail {'PASS' if ps['lowest_R_fail'] else 'FAIL'}, highest M_min "
                  f"{'PASS' if ps['highest_M_min'] else 'FAIL'}, R_succ within {res['R_succ']['tolerance_pts']:g} pts "
                  f"{'PASS' if ps['R_succ_within_tolerance'] else 'FAIL'} "
                  f"(EWR {_f(res['R_succ']['ewr'])} %, best other "
                  f"{res['R_succ']['best_other']} {_f(res['R_succ']['best_other_value'])} %)", "",
                  "| vs | R_fail EWR / other | discordant (EWR only / other only) | McNemar p | M_min EWR / other "
                  "| mean diff (lower bound) | Wilcoxon p | pass R_fail / M_min |", "|---|---|---|---|---|---|---|---|"]
            for m, rf in res["R_fail"].items():
                mm = res["M_min"][m]
                L.append(f"| {m} | {_f(rf['ewr'])} / {_f(rf['other'])} | {rf['a_only']} / {rf['b_only']} | "
                         f"{rf['p']:.2g} | {_f(mm['ewr_mean'], 2)} / {_f(mm['other_mean'], 2)} | "
                         f"{_f(mm['mean_diff'], 2)} ({_f(mm['ci'][0], 2)}) | {mm['p']:.2g} | "
                         f"{'yes' if rf['pass'] else 'no'} / {'yes' if mm['pass'] else 'no'} |")
            L.append("")
            for note in res.get("notes", []):
                L.append(f"- not met: {note}")
            L.append("")
        L += [t.get("M_min_pairs", "") + ".", ""]
    L += issue_target_lines(t.get("issue11") or {})
    L += climate_tables(s)
    L += frontier_tables(s.get("frontier"))
    L += sweep_tables(s.get("sweep"))
    return "\n".join(L) + "\n"


def recourse_tables(s: dict) -> list[str]:
    """Per budget and method: the refusals by the check that decided them (agent.core.explain: the
    reachability filter, the per-edge margin, EWR's lookahead, other) and what recourse made of them
    (agent.core.sortie.RecoursePolicy): retried, retried and delivered, handed back to another UAV (and
    delivered by it), left to the truck. Totals over the trials."""
    L: list[str] = []
    for bk, ms in s.get("main", {}).items():
        if not ms:
            continue
        L += [f"## Refusals by deciding check and recourse, {bk}", "",
              "| method | trials | refusals | filter | margin | lookahead | other | retried | retried, delivered "
              "| handed back | handed, delivered | to truck |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for m, a in ms.items():
            L.append(f"| {m} | {a['trials']} | {a.get('refusals', 0)} | {a.get('refused_filter', 0)} | "
                     f"{a.get('refused_margin', 0)} | {a.get('refused_lookahead', 0)} | {a.get('refused_other', 0)} | "
                     f"{a.get('retried', 0)} | {a.get('retried_delivered', 0)} | {a.get('handed_back', 0)} | "
                     f"{a.get('handed_delivered', 0)} | {a.get('handed_to_truck', 0)} |")
        L.append("")
    return L


def _rate_table(title: str, groups: dict, methods) -> list[str]:
    """One table: a row per (group, method) with the main tables' rate statistics."""
    L = [title, "", "| group | method | trials | R_succ % | R_fail % | safe abort % | M_min Wh | deliveries |",
         "|---|---|---|---|---|---|---|---|"]
    for g, ms in groups.items():
        for m in methods:
            a = ms.get(m)
            if not a or not a["trials"]:
                continue
            L.append(f"| {g} | {m} | {a['trials']} | {_f(a['R_succ'], 1, a['R_succ_se'])} | "
                     f"{_f(a['R_fail'], 1, a['R_fail_se'])} | {_f(a['safe_abort'], 1, a['safe_abort_se'])} | "
                     f"{_f(a['M_min_mean'], 2, a['M_min_std'])} | {_f(a['deliveries_mean'], 2)} |")
    return L + [""]


def climate_tables(s: dict) -> list[str]:
    """The operations climate per station and per season, the storm stress line, issue 21's targets."""
    L: list[str] = []
    c = s.get("climate")
    if c:
        r = c["rules"]
        L += [f"## Operations climate ({c['label']}; daylight = {r['daylight']}, no start on or flight through a gap "
              f"over {r['max_gap_s']:g} s)", ""]
        for bk, d in c["budgets"].items():
            methods = list(d["all"])
            L += _rate_table(f"### {bk}: over all", {"all": d["all"]}, methods)
            L += _rate_table(f"### {bk}: per station", d["per_station"], methods)
            L += _rate_table(f"### {bk}: per season (meteorological, at the start)", d["per_season"], methods)
    st = s.get("stress")
    if st:
        L += [f"## Stress line: {st['label']} ({', '.join(st['logs'])})", ""]
        for bk, ms in st["budgets"].items():
            L += _rate_table(f"### {bk}", {"storm": ms}, list(ms))
    t = (s.get("targets") or {}).get("issue21")
    if t and t.get("budgets"):
        yn = {True: "met", False: "NOT met", None: "n/a (no frontier run)"}
        L += [f"## Issue 21 targets ({t['method']}): {'ALL MET' if t['all_met'] else 'NOT ALL MET'}", ""]
        for bk, r in t["budgets"].items():
            bb = r["best_baseline"] or {}
            size = "" if r["trials"] >= t["trials_stated"] else f" (fewer than the stated {t['trials_stated']})"
            L += [f"### {bk}: {r['trials']} paired trials{size}", "",
                  f"- EWR R_fail {_f(r['ewr']['R_fail'])} % <= 1 %: {yn[r['r_fail_at_most_1']]}; the lowest of all "
                  f"methods: {yn[r['r_fail_lowest']]}",
                  f"- EWR R_succ {_f(r['ewr']['R_succ'])} % within 3 pts of the best baseline ({bb.get('method', '-')} "
                  f"{_f(bb.get('R_succ'))} %): {yn[r['r_succ_within_3_of_best']]}",
                  f"- within 5 pts of the clairvoyant row ({_f(r['clairvoyant_R_succ'])} %): "
                  f"{yn[r['r_succ_within_5_of_clairvoyant']]}",
                  f"- on or above the operators' frontier at R_fail <= 1 %: {yn[r['on_or_above_frontier']]}", ""]
    return L


def frontier_tables(f: dict | None) -> list[str]:
    """The operators' frontier: every member's R_succ / R_fail, the baselines' Pareto frontier, the verdict."""
    if not f:
        return []
    L = ["## The operators' frontier (fixed reserves, launch wind limits, EWR claim levels; same paired worlds)", ""]
    for bk, d in f["budgets"].items():
        front = set(d["baseline_frontier"])
        L += [f"### {bk}: EWR {'ON OR ABOVE' if d['ewr_on_or_above_frontier'] else 'BELOW'} the frontier at "
              f"R_fail <= {f['r_fail_limit_pct']:g} % ({d['verdict']})", "",
              "| family | member | trials | R_succ % | R_fail % | safe abort % | on the baselines' frontier |",
              "|---|---|---|---|---|---|---|"]
        for x in d["members"]:
            on = "EWR" if x["is_ewr"] else ("yes" if x["method"] in front else "")
            L.append(f"| {x['family']} | {x['method']} | {x['trials']} | {_f(x['R_succ'], 1, x['R_succ_se'])} | "
                     f"{_f(x['R_fail'], 1, x['R_fail_se'])} | {_f(x['safe_abort'], 1)} | {on} |")
        L.append("")
    return L


def _ci(d: dict | None, nd: int = 1) -> str:
    if not d or d.get("mean") is None:
        return "-"
    return f"{d['mean']:+.{nd}f} [{d['ci'][0]:+.{nd}f}, {d['ci'][1]:+.{nd}f}]"


def _n_if_fewer(e: dict) -> str:
    d = e.get("d_M_min_wh")
    return f" (n={d['n']})" if d and d.get("n") != e.get("paired_n") else ""


def sweep_tables(sw: dict | None) -> list[str]:
    """One Markdown table per sweep axis: each value's rates and M_min, and its paired difference from the
    axis's reference value with a two-sided paired-bootstrap CI."""
    if not sw:
        return []
    pct = f"{100 * sw['confidence']:g} %"
    fixed = ", ".join(f"{k} = {v}" for k, v in sw["fixed"].items()) or "none"
    L = [f"## Sweep: {sw['cells']} cells x {sw['trials_per_cell']} paired trials", "",
         f"Reference: {sw['reference']}; {sw['pairing']}. Differences are value minus reference, mean "
         f"[{pct} paired-bootstrap CI]; d M_min pairs only trials with M_min defined in both (n shown when "
         f"fewer). Fixed axes: {fixed}.", ""]
    for ax, a in sw["axes"].items():
        L += [f"### Sweep axis `{ax}` (reference {a['reference']})", "",
              f"| {ax} | trials | R_succ % | R_fail % | M_min Wh | pairs | d R_succ pts | d R_fail pts | d M_min Wh |",
              "|---|---|---|---|---|---|---|---|---|"]
        for e in a["values"]:
            L.append(f"| {e['value']} | {e['trials']} | {_f(e['R_succ'], 1, e['R_succ_se'])} | "
                     f"{_f(e['R_fail'], 1, e['R_fail_se'])} | {_f(e['M_min_mean'], 2, e['M_min_std'])} | "
                     f"{e.get('paired_n', '-')} | {_ci(e.get('d_R_succ_pts'))} | {_ci(e.get('d_R_fail_pts'))} | "
                     f"{_ci(e.get('d_M_min_wh'), 2)}{_n_if_fewer(e)} |")
        L.append("")
    return L
