"""Campaign statistics: rates with binomial standard errors, exact McNemar and Wilcoxon signed-rank paired
tests with a paired bootstrap, EWR's stated targets, and the whole-campaign summary."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from sim_bridge.experiments.fast_mission import CLAIRVOYANT, REFERENCES

from sim_bridge.experiments.campaign.trial import RECOURSE_COLUMNS
from sim_bridge.experiments.campaign.config import (PAPER_MAIN_TEXT, PAPER_REAL_LOG_B100, PAPER_SCALABILITY,
                                                    CampaignConfig)

def _rate(x: list[int]) -> tuple[float, float]:
    n = len(x)
    if n == 0:
        return math.nan, math.nan
    p = sum(x) / n
    return 100.0 * p, 100.0 * math.sqrt(p * (1.0 - p) / n)


def aggregate(rows: list[dict]) -> dict:
    """R_succ, R_fail, safe-abort rate (with binomial standard errors), M_min, planning ms, ... of some rows."""
    n = len(rows)
    s, s_se = _rate([r["success"] for r in rows])
    f, f_se = _rate([r["return_failure"] for r in rows])
    a, a_se = _rate([r["safe_abort"] for r in rows])
    mm = np.array([r["m_min_wh"] for r in rows if r["m_min_wh"] is not None], dtype=float)
    pm = np.array([r["planning_ms_mean"] for r in rows if r.get("planning_ms_mean") is not None], dtype=float)

    def stat(x: np.ndarray, fn):
        return float(fn(x)) if x.size else None

    return {
        "trials": n, "R_succ": s, "R_succ_se": s_se, "R_fail": f, "R_fail_se": f_se,
        "safe_abort": a, "safe_abort_se": a_se,
        "M_min_mean": stat(mm, np.mean), "M_min_std": stat(mm, lambda v: np.std(v, ddof=1) if v.size > 1 else 0.0),
        "M_min_median": stat(mm, np.median), "M_min_n": int(mm.size),
        "M_min_neg_frac": stat(mm, lambda v: np.mean(v < 0.0)),
        "M_min_clipped_frac": stat(mm, lambda v: np.mean(v <= -99.999)),
        "planning_ms_mean": stat(pm, np.mean),
        "planning_ms_std": stat(pm, lambda v: np.std(v, ddof=1) if v.size > 1 else 0.0),
        "deliveries_mean": float(np.mean([r["deliveries"] for r in rows])) if n else None,
        "assigned_mean": float(np.mean([r["assigned"] for r in rows])) if n else None,
        "energy_used_wh_mean": float(np.mean([r["energy_used_wh"] or 0.0 for r in rows])) if n else None,
        "est_err_m_s_mean": stat(np.array([r["est_err_m_s"] for r in rows if r["est_err_m_s"] is not None]), np.mean),
        # totals over the rows: recourse and the refusals by deciding check (rows of older stores: 0)
        **{k: int(sum(r.get(k) or 0 for r in rows)) for k in RECOURSE_COLUMNS},
    }


def mcnemar_less(a: list[int], b: list[int]) -> dict:
    """Exact one-sided McNemar test that method A fails less often than B on paired binary outcomes."""
    from scipy.stats import binomtest

    n01 = sum(1 for x, y in zip(a, b) if x and not y)     # A failed, B did not
    n10 = sum(1 for x, y in zip(a, b) if y and not x)     # B failed, A did not
    p = binomtest(n01, n01 + n10, 0.5, alternative="less").pvalue if n01 + n10 else 1.0
    return {"a_only": n01, "b_only": n10, "p": float(p)}


def paired_greater(a: np.ndarray, b: np.ndarray, n_boot: int, alpha: float, seed: int = 0) -> dict:
    """One-sided Wilcoxon signed-rank test that A > B, plus a paired-bootstrap CI of mean(A - B)."""
    from scipy.stats import wilcoxon

    d = a - b
    if d.size == 0:
        return {"n": 0, "mean_diff": None, "p": 1.0, "ci": [None, None]}
    if np.all(d == 0):
        p = 1.0
    else:
        p = float(wilcoxon(d, alternative="greater", zero_method="wilcox").pvalue)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, d.size, size=(n_boot, d.size))
    means = d[idx].mean(axis=1)
    lo, hi = np.quantile(means, [alpha, 1.0])        # one-sided (1 - alpha) lower bound
    return {"n": int(d.size), "mean_diff": float(d.mean()), "p": p, "ci": [float(lo), float(hi)],
            "boot_p": float(np.mean(means <= 0.0))}


def targets(cfg: CampaignConfig, main_rows: list[dict]) -> dict:
    tp = cfg.targets
    me = tp.method
    out: dict = {"method": me, "alpha": tp.alpha, "tests": "R_fail: exact one-sided McNemar (binomial on discordant "
                 "pairs); M_min: one-sided Wilcoxon signed-rank on paired trials with both M_min defined, plus a "
                 "paired-bootstrap one-sided CI of the mean difference; R_succ: within succ_tolerance_pts of the "
                 "best method or above", "budgets": {}}
    all_pass = True
    for b in cfg.campaign.budgets_pct:
        rows_b = [r for r in main_rows if r["budget_pct"] == b]
        by = {}
        for r in rows_b:
            by.setdefault(r["method"], {})[r["trial"]] = r
        if me not in by:
            continue
        # the clairvoyant row is a reference (headroom), not a baseline EWR must beat
        others = [m for m in cfg.campaign.methods if m != me and m not in REFERENCES and m in by]
        agg = {m: aggregate(list(by[m].values())) for m in by}
        res = {"R_fail": {}, "M_min": {}, "R_succ": {}}
        ok_fail = ok_mmin = True
        for m in others:
            trials = sorted(set(by[me]) & set(by[m]))
            a = [by[me][t]["return_failure"] for t in trials]
            o = [by[m][t]["return_failure"] for t in trials]
            mc = mcnemar_less(a, o)
            passed = agg[me]["R_fail"] < agg[m]["R_fail"] and mc["p"] < tp.alpha
            res["R_fail"][m] = {"ewr": agg[me]["R_fail"], "other": agg[m]["R_fail"], **mc, "pass": passed}
            ok_fail &= passed
            pairs = [(by[me][t]["m_min_wh"], by[m][t]["m_min_wh"]) for t in trials
                     if by[me][t]["m_min_wh"] is not None and by[m][t]["m_min_wh"] is not None]
            ea = np.array([p[0] for p in pairs], dtype=float)
            oa = np.array([p[1] for p in pairs], dtype=float)
            pg = paired_greater(ea, oa, tp.bootstrap_samples, tp.alpha, seed=int(b))
            passed = pg["n"] > 0 and pg["mean_diff"] > 0 and pg["p"] < tp.alpha
            res["M_min"][m] = {"ewr_mean": float(ea.mean()) if ea.size else None,
                               "other_mean": float(oa.mean()) if oa.size else None, **pg, "pass": passed}
            ok_mmin &= passed
        best = max(others, key=lambda m: agg[m]["R_succ"]) if others else None
        best_v = agg[best]["R_succ"] if best else -math.inf
        ok_succ = agg[me]["R_succ"] >= best_v - tp.succ_tolerance_pts
        res["R_succ"] = {"ewr": agg[me]["R_succ"], "best_other": best, "best_other_value": best_v,
                         "tolerance_pts": tp.succ_tolerance_pts, "pass": ok_succ}
        res["pass"] = {"lowest_R_fail": ok_fail, "highest_M_min": ok_mmin, "R_succ_within_tolerance": ok_succ,
                       "all": ok_fail and ok_mmin and ok_succ}
        if CLAIRVOYANT in by:      # headroom: how far below the planner that knew the wind (reported, not gated)
            cv = agg[CLAIRVOYANT]["R_succ"]
            res["clairvoyant"] = {"R_succ": cv, "ewr_minus_clairvoyant_pts": agg[me]["R_succ"] - cv,
                                  "within_8_pts": agg[me]["R_succ"] >= cv - 8.0}
        all_pass &= ok_fail and ok_mmin and ok_succ
        notes = []
        for m, v in res["R_fail"].items():
            if not v["pass"]:
                notes.append(f"R_fail: {me} {v['ewr']:.1f} % vs {m} {v['other']:.1f} % (McNemar p = {v['p']:.3g})")
        for m, v in res["M_min"].items():
            if not v["pass"]:
                notes.append(f"M_min: {me} vs {m}: mean difference {v['mean_diff']} Wh over {v['n']} paired trials "
                             f"(Wilcoxon p = {v['p']:.3g})")
        if not ok_succ:
            notes.append(f"R_succ: {me} {agg[me]['R_succ']:.1f} % vs best {best} {best_v:.1f} % "
                         f"(more than {tp.succ_tolerance_pts:g} points below)")
        res["notes"] = notes
        out["budgets"][f"B={b:g}"] = res
    out["all_pass"] = all_pass
    out["M_min_pairs"] = ("M_min counts every trial: a sortie refused at launch contributes its launch decision's "
                          "best margin (the margin of the most admissible first edge, negative when it refused)")
    return out


# Issue 11 item 7's targets, stated as the issue states them (fixed numbers, not [targets] knobs).
ISSUE_ALPHA = 0.01                 # EWR's R_fail lower than each baseline's, exact McNemar p < 0.01
ISSUE_SUCC_TOL_PTS = 3.0           # EWR's R_succ at or above the best baseline's, or within 3 points
ISSUE_CLAIRVOYANT_GAP_PTS = 8.0    # ... and at least the clairvoyant row's R_succ minus 8 points at B = 100
ISSUE_CLAIRVOYANT_BUDGET = 100.0
ISSUE_TRIALS = 100                 # the issue's size: 100 paired trials per budget


def issue_targets(cfg: CampaignConfig, main_rows: list[dict]) -> dict:
    """Issue 11's targets per main budget, each with whether it is met, computed from the paired trials.

    Baselines: every method of the main comparison except EWR and the Clairvoyant-EWR reference row.
    ``ewr_return_failures_truth_inside``: EWR's return failures among its trials whose true mean wind stayed
    inside the claimed disk on every flown edge (the trial's ``truth_inside``; None when the rows predate it).
    """
    me = cfg.targets.method
    out: dict = {"method": me, "baselines_exclude": [m for m in REFERENCES if m in cfg.campaign.methods], "test": (
        "R_fail: exact one-sided McNemar (binomial sign test on the discordant paired trials), EWR fails less"),
        "alpha": ISSUE_ALPHA, "succ_tolerance_pts": ISSUE_SUCC_TOL_PTS,
        "clairvoyant_gap_pts": ISSUE_CLAIRVOYANT_GAP_PTS, "trials_stated": ISSUE_TRIALS, "budgets": {}}
    all_met = True
    for b in cfg.campaign.budgets_pct:
        by: dict = {}
        for r in main_rows:
            if r["budget_pct"] == b:
                by.setdefault(r["method"], {})[r["trial"]] = r
        if me not in by:
            continue
        base = [m for m in cfg.campaign.methods if m != me and m not in REFERENCES and m in by]
        agg = {m: aggregate(list(by[m].values())) for m in by}
        ewr_rows = list(by[me].values())
        p, low = {}, {}
        for m in base:
            trials = sorted(set(by[me]) & set(by[m]))
            mc = mcnemar_less([by[me][t]["return_failure"] for t in trials],
                              [by[m][t]["return_failure"] for t in trials])
            p[m] = mc["p"]
            low[m] = bool(agg[me]["R_fail"] < agg[m]["R_fail"] and mc["p"] < ISSUE_ALPHA)
        best = max(base, key=lambda m: (agg[m]["R_succ"], -agg[m]["R_fail"])) if base else None
        safest = min(base, key=lambda m: (agg[m]["R_fail"], -agg[m]["R_succ"])) if base else None
        within = bool(best is not None and agg[me]["R_succ"] >= agg[best]["R_succ"] - ISSUE_SUCC_TOL_PTS)
        clair = None
        if b == ISSUE_CLAIRVOYANT_BUDGET and CLAIRVOYANT in by:
            clair = bool(agg[me]["R_succ"] >= agg[CLAIRVOYANT]["R_succ"] - ISSUE_CLAIRVOYANT_GAP_PTS)
        known = [r for r in ewr_rows if r.get("truth_inside") is not None]
        inside = [r for r in known if int(r["truth_inside"]) == 1]
        fails_in = sum(int(r["return_failure"]) for r in inside) if len(known) == len(ewr_rows) else None
        res = {
            "trials": len(ewr_rows), "trials_at_stated_size": len(ewr_rows) >= ISSUE_TRIALS,
            "ewr": {"R_fail": agg[me]["R_fail"], "R_succ": agg[me]["R_succ"]},
            "best_baseline": None if best is None else {"method": best, "R_succ": agg[best]["R_succ"],
                                                        "R_fail": agg[best]["R_fail"]},
            "lowest_R_fail_baseline": None if safest is None else {"method": safest, "R_fail": agg[safest]["R_fail"],
                                                                   "R_succ": agg[safest]["R_succ"]},
            "baselines": {m: {"R_fail": agg[m]["R_fail"], "R_succ": agg[m]["R_succ"]} for m in base},
            "r_fail_p": p,
            "r_fail_lowest_p_lt_0_01": low,
            "r_succ_within_3_of_best": within,
            "clairvoyant_R_succ": agg[CLAIRVOYANT]["R_succ"] if CLAIRVOYANT in by else None,
            "r_succ_ge_clairvoyant_minus_8": clair,      # stated at B = 100 only (None elsewhere / no reference row)
            "ewr_trials_truth_inside": len(inside) if fails_in is not None else None,
            "ewr_return_failures_truth_inside": fails_in,
        }
        checks = [all(low.values()) and bool(low), within, fails_in == 0]
        if b == ISSUE_CLAIRVOYANT_BUDGET:
            checks.append(clair is True)
        res["all_met"] = all(checks)
        all_met &= res["all_met"]
        out["budgets"][f"B={b:g}"] = res
    out["all_met"] = bool(out["budgets"]) and all_met
    return out


def issue_target_lines(t: dict) -> list[str]:
    """The issue's targets as Markdown lines (tables.md), from :func:`issue_targets`' block."""
    if not t or not t.get("budgets"):
        return []
    yn = {True: "met", False: "NOT met", None: "n/a"}
    L = [f"## Issue 11 targets ({t['method']}; baselines exclude {', '.join(t['baselines_exclude'])}): "
         f"{'ALL MET' if t['all_met'] else 'NOT ALL MET'}", "", t["test"] + ".", ""]
    for bk, r in t["budgets"].items():
        bb = r["best_baseline"] or {}
        size = "" if r["trials_at_stated_size"] else f" (fewer than the stated {t['trials_stated']})"
        L += [f"### {bk}: {r['trials']} paired trials{size}", "",
              f"- EWR R_fail {_pct(r['ewr']['R_fail'])}, R_succ {_pct(r['ewr']['R_succ'])}; best baseline "
              f"{bb.get('method', '-')} R_succ {_pct(bb.get('R_succ'))}, R_fail {_pct(bb.get('R_fail'))}"]
        for m, ok in r["r_fail_lowest_p_lt_0_01"].items():
            L.append(f"- lowest R_fail vs {m} ({_pct(r['baselines'][m]['R_fail'])}), McNemar p = "
                     f"{r['r_fail_p'][m]:.3g} < {t['alpha']:g}: {yn[ok]}")
        L.append(f"- R_succ at or within {t['succ_tolerance_pts']:g} pts of the best baseline: "
                 f"{yn[r['r_succ_within_3_of_best']]}")
        if r["r_succ_ge_clairvoyant_minus_8"] is not None:
            L.append(f"- R_succ >= clairvoyant's ({_pct(r['clairvoyant_R_succ'])}) - {t['clairvoyant_gap_pts']:g} "
                     f"pts: {yn[r['r_succ_ge_clairvoyant_minus_8']]}")
        n_in = r["ewr_trials_truth_inside"]
        L.append(f"- EWR return failures where the truth stayed inside the claimed set: "
                 f"{'-' if n_in is None else r['ewr_return_failures_truth_inside']} of {'-' if n_in is None else n_in}"
                 f" such trials: {yn[None if n_in is None else r['ewr_return_failures_truth_inside'] == 0]}")
        L.append("")
    return L


def _pct(x) -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.1f} %"


def summarize(cfg: CampaignConfig, rows: list[dict]) -> dict:
    main = [r for r in rows if r["experiment"] == "main"]
    s: dict = {"main": {}, "lambda": {}, "scalability": [], "real_log": {}, "paper": {
        "real_log_B100": PAPER_REAL_LOG_B100, "scalability": PAPER_SCALABILITY,
        "main_text": {f"B={k:g}": v for k, v in PAPER_MAIN_TEXT.items()}}}
    for b in (cfg.campaign.budgets_pct if main else ()):
        s["main"][f"B={b:g}"] = {m: aggregate([r for r in main if r["budget_pct"] == b and r["method"] == m])
                                 for m in cfg.campaign.methods}
    lam = [r for r in rows if r["experiment"] == "lambda"]
    for b in cfg.lambda_.budgets_pct:
        s["lambda"][f"B={b:g}"] = {f"{v:g}": aggregate([r for r in lam if r["budget_pct"] == b
                                                        and r["lambda_risk"] == float(v)])
                                   for v in cfg.lambda_.values} if lam else {}
    sc = [r for r in rows if r["experiment"] == "scalability"]
    for n in (cfg.scalability.sizes if sc else ()):
        rs = [r for r in sc if r["customers"] == n]
        if rs:
            a = aggregate(rs)
            s["scalability"].append({"customers": n, "uavs": rs[0]["uavs"], "nodes": rs[0]["nodes"],
                                     "edges": rs[0]["edges"], **a})
    rl = cfg.real_log
    b = rl.budget_pct
    per_log: dict = {}
    for m in rl.methods:
        rs = [r for r in main if r["budget_pct"] == b and r["method"] == m]
        if rs:
            s["real_log"].setdefault("all_logs", {})[m] = aggregate(rs)
            for lg in sorted({r["log"] for r in rs}):
                per_log.setdefault(lg, {})[m] = aggregate([r for r in rs if r["log"] == lg])
    s["real_log"]["per_log"] = per_log
    acc = [r for r in rows if r["experiment"] == "acceptance"]
    if acc:
        s["real_log"]["acceptance"] = {
            "label": "held-out log, acceptance only (never used for tuning)", "log": acc[0]["log"],
            "methods": {m: aggregate([r for r in acc if r["method"] == m]) for m in rl.methods}}
    s["targets"] = targets(cfg, main) if main else {}
    if main:
        s["targets"]["issue11"] = issue_targets(cfg, main)
    sw = [r for r in rows if r["experiment"] == "sweep"]
    if sw:
        s["sweep"] = sweep_summary(cfg, sw)
    td = [r for r in rows if r["experiment"] == "truck_delay"]
    if td:
        s["truck_delay"] = truck_delay_summary(cfg, td)
    if cfg.climate.enabled and main:
        s["climate"] = climate_summary(cfg, main)
    st = [r for r in rows if r["experiment"] == "stress"]
    if st:
        s["stress"] = {"label": "storm logs: a stress line, reported separately (not the headline)",
                       "logs": sorted({r["log_file"] for r in st}),
                       "budgets": {f"B={b:g}": {m: aggregate([r for r in st if r["budget_pct"] == b
                                                              and r["method"] == m]) for m in cfg.campaign.methods}
                                   for b in cfg.campaign.budgets_pct}}
    fr = [r for r in rows if r["experiment"] == "frontier"]
    if fr:
        s["frontier"] = frontier_summary(cfg, fr)
    if cfg.climate.enabled and main:
        s["targets"]["issue21"] = issue21_targets(cfg, main, s.get("frontier"))
    return s


ISSUE21_R_FAIL_PCT = 1.0          # EWR's R_fail at most 1 % and the lowest of all methods
ISSUE21_SUCC_TOL_PTS = 3.0        # EWR's R_succ within 3 points of the best baseline
ISSUE21_CLAIRVOYANT_PTS = 5.0     # ... and within 5 of the clairvoyant row


def issue21_targets(cfg: CampaignConfig, main_rows: list[dict], frontier: dict | None) -> dict:
    """Issue 21's targets per main budget of a climate campaign, each with whether it is met (measured)."""
    me = cfg.targets.method
    out: dict = {"method": me, "trials_stated": ISSUE_TRIALS, "budgets": {}}
    all_met = True
    for b in cfg.campaign.budgets_pct:
        rb = [r for r in main_rows if r["budget_pct"] == b]
        agg = {m: aggregate([r for r in rb if r["method"] == m]) for m in cfg.campaign.methods}
        if me not in agg or not agg[me]["trials"]:
            continue
        base = [m for m in cfg.campaign.methods if m != me and m not in REFERENCES]
        best = max(base, key=lambda m: (agg[m]["R_succ"], -agg[m]["R_fail"])) if base else None
        others = [m for m in cfg.campaign.methods if m != me]
        e = agg[me]
        res = {"trials": e["trials"], "ewr": {"R_succ": e["R_succ"], "R_fail": e["R_fail"]},
               "r_fail_at_most_1": e["R_fail"] <= ISSUE21_R_FAIL_PCT,
               "r_fail_lowest": all(e["R_fail"] <= agg[m]["R_fail"] for m in others),
               "best_baseline": None if best is None else {"method": best, "R_succ": agg[best]["R_succ"],
                                                           "R_fail": agg[best]["R_fail"]},
               "r_succ_within_3_of_best": best is None or e["R_succ"] >= agg[best]["R_succ"] - ISSUE21_SUCC_TOL_PTS,
               "clairvoyant_R_succ": agg[CLAIRVOYANT]["R_succ"] if CLAIRVOYANT in agg else None,
               "r_succ_within_5_of_clairvoyant": (None if CLAIRVOYANT not in agg else
                                                  e["R_succ"] >= agg[CLAIRVOYANT]["R_succ"] - ISSUE21_CLAIRVOYANT_PTS)}
        fb = ((frontier or {}).get("budgets") or {}).get(f"B={b:g}")
        res["on_or_above_frontier"] = None if fb is None else fb["ewr_on_or_above_frontier"]
        checks = [res["r_fail_at_most_1"], res["r_fail_lowest"], res["r_succ_within_3_of_best"],
                  res["r_succ_within_5_of_clairvoyant"] is not False, res["on_or_above_frontier"] is not False]
        res["all_met"] = bool(all(checks))
        all_met &= res["all_met"]
        out["budgets"][f"B={b:g}"] = res
    out["all_met"] = bool(out["budgets"]) and all_met
    return out


def climate_summary(cfg: CampaignConfig, main_rows: list[dict]) -> dict:
    """The main comparison of an operations-climate campaign per budget: over all, per station, per season
    (the start's meteorological season), each with :func:`aggregate`'s statistics per method."""
    c = cfg.climate
    out: dict = {"label": "operations climate: daylight starts across whole years of hourly ASOS",
                 "rules": {"daylight": c.daylight, "max_gap_s": c.max_gap_s,
                           "fixed_hours_utc": list(c.fixed_hours_utc) if c.daylight == "fixed" else None},
                 "budgets": {}}
    for b in cfg.campaign.budgets_pct:
        rb = [r for r in main_rows if r["budget_pct"] == b]

        def by(rs):
            return {m: aggregate([r for r in rs if r["method"] == m]) for m in cfg.campaign.methods}

        out["budgets"][f"B={b:g}"] = {
            "all": by(rb),
            "per_station": {st: by([r for r in rb if r["log"] == st]) for st in sorted({r["log"] for r in rb})},
            "per_season": {se: by([r for r in rb if r.get("season") == se])
                           for se in ("DJF", "MAM", "JJA", "SON") if any(r.get("season") == se for r in rb)},
        }
    return out


def _dominates(a: dict, b: dict) -> bool:
    return (a["R_succ"] >= b["R_succ"] and a["R_fail"] <= b["R_fail"]
            and (a["R_succ"] > b["R_succ"] or a["R_fail"] < b["R_fail"]))


def frontier_summary(cfg: CampaignConfig, rows: list[dict]) -> dict:
    """The operators' frontier per budget: every member's R_succ and R_fail on the same paired worlds, the
    baselines' Pareto frontier (no other baseline member has at least its R_succ at most its R_fail, one of
    them strictly), and whether EWR's best member at R_fail <= the limit reaches the best baseline member's
    R_succ there (on or above the frontier)."""
    fp = cfg.frontier
    lim = fp.r_fail_limit_pct
    fam = dict((m, f) for f, m in fp.members())
    out: dict = {"r_fail_limit_pct": lim, "budgets": {}}
    for b in fp.budgets_pct:
        rb = [r for r in rows if r["budget_pct"] == b]
        mem = []
        for _f, m in fp.members():
            rs = [r for r in rb if r["method"] == m]
            if rs:
                a = aggregate(rs)
                mem.append({"family": fam[m], "method": m, "is_ewr": fam[m] == "EWR", "trials": a["trials"],
                            "R_succ": a["R_succ"], "R_fail": a["R_fail"], "safe_abort": a["safe_abort"],
                            "R_succ_se": a["R_succ_se"], "R_fail_se": a["R_fail_se"]})
        base = [x for x in mem if not x["is_ewr"]]
        front = [x["method"] for x in base if not any(_dominates(y, x) for y in base)]
        ok_b = [x for x in base if x["R_fail"] <= lim]
        ok_e = [x for x in mem if x["is_ewr"] and x["R_fail"] <= lim]
        best_b = max(ok_b, key=lambda x: (x["R_succ"], -x["R_fail"])) if ok_b else None
        best_e = max(ok_e, key=lambda x: (x["R_succ"], -x["R_fail"])) if ok_e else None
        if best_e is None:
            on, why = False, f"no EWR claim level has R_fail <= {lim:g} %"
        elif best_b is None:
            on, why = True, f"no baseline member has R_fail <= {lim:g} %"
        else:
            on = best_e["R_succ"] >= best_b["R_succ"]
            why = (f"EWR ({best_e['method']}) {best_e['R_succ']:.1f} % vs the best baseline member "
                   f"({best_b['method']}) {best_b['R_succ']:.1f} % at R_fail <= {lim:g} %")
        out["budgets"][f"B={b:g}"] = {
            "members": mem, "baseline_frontier": front,
            "best_baseline_at_limit": best_b, "best_ewr_at_limit": best_e,
            "ewr_on_or_above_frontier": bool(on), "verdict": why}
    return out


def truck_delay_summary(cfg: CampaignConfig, rows: list[dict]) -> dict:
    """The late-truck stress experiment per method: of the sorties airborne when the truck became late,
    the fractions that waited and landed on the truck, diverted, or landed without a wait; hold decisions
    whose hover ran past their budget; landings on a stop without the truck; return failures."""
    out = {"label": "stress: the truck becomes late mid-mission (not a headline table)",
           "delay_s": cfg.truck_delay.delay_s, "at_s_range": [cfg.truck_delay.at_min_s, cfg.truck_delay.at_max_s]}
    for m in sorted({r["method"] for r in rows}):
        rs = [r for r in rows if r["method"] == m]
        n = sum(r["truck_affected"] or 0 for r in rs)
        tot = {k: sum(r[f"truck_{k}"] or 0 for r in rs) for k in ("waited", "diverted", "landed", "over_budget",
                                                                  "landed_without_truck", "return_failures")}
        out[m] = {"trials": len(rs), "affected_sorties": n, **tot,
                  **{f"{k}_frac": (tot[k] / n if n else None) for k in ("waited", "diverted", "landed")},
                  "trial_return_failures": sum(r["return_failure"] for r in rs)}
    return out


# ---- sweeps -----------------------------------------------------------------------------------------
SWEEP_AXES = (("log", "log_file"), ("method", "method"), ("budget_pct", "budget_pct"),
              ("lambda", "lambda_risk"), ("customers", "customers"))   # (axis name, row column)


def paired_ci(d: np.ndarray, confidence: float, n_boot: int, seed: int = 0) -> dict:
    """Mean of paired differences with a two-sided percentile paired-bootstrap CI (chunked: bounded memory)."""
    d = np.asarray(d, dtype=float)
    if d.size == 0:
        return {"n": 0, "mean": None, "ci": [None, None]}
    rng = np.random.default_rng(seed)
    means = np.empty(n_boot)
    chunk = max(1, 2_000_000 // d.size)
    for a in range(0, n_boot, chunk):
        b = min(n_boot, a + chunk)
        means[a:b] = d[rng.integers(0, d.size, size=(b - a, d.size))].mean(axis=1)
    q = (1.0 - confidence) / 2.0
    lo, hi = np.quantile(means, [q, 1.0 - q])
    return {"n": int(d.size), "mean": float(d.mean()), "ci": [float(lo), float(hi)]}


def sweep_summary(cfg: CampaignConfig, rows: list[dict]) -> dict:
    """One entry per sweep axis with two or more values: each value's aggregate, and its paired difference
    from the axis's first (reference) value over trials matched on every other axis and the trial index."""
    sp = cfg.sweep
    order = {"log": [Path(p).name for p in cfg.sweep_log_paths], "method": list(sp.methods),
             "budget_pct": [float(b) for b in sp.budgets_pct], "customers": list(sp.sizes),
             "lambda": [float(v) for v in sp.lambda_values] or sorted({r["lambda_risk"] for r in rows})}
    out: dict = {"confidence": sp.confidence, "trials_per_cell": sp.trials, "cells": 0, "axes": {}, "fixed": {},
                 "reference": "the first listed value of each axis", "pairing": (
                     "trial i of every cell shares one world draw (scenario seed, turbulence seed, log offset "
                     "fraction, autopilot); differences are paired on every other axis and the trial index")}
    cells = {tuple(r[c] for _, c in SWEEP_AXES) for r in rows}
    out["cells"] = len(cells)
    for ax, col in SWEEP_AXES:
        vals = [v for v in order[ax] if any(r[col] == v for r in rows)]
        if len(vals) < 2:
            if vals:
                out["fixed"][ax] = vals[0]
            continue
        others = [c for a, c in SWEEP_AXES if a != ax] + ["trial"]
        by_val = {v: {tuple(r[c] for c in others): r for r in rows if r[col] == v} for v in vals}
        ref = by_val[vals[0]]
        entries = []
        for j, v in enumerate(vals):
            e = {"value": v, **aggregate(list(by_val[v].values()))}
            if j > 0:
                common = sorted(set(ref) & set(by_val[v]))
                a = [by_val[v][k] for k in common]
                b = [ref[k] for k in common]
                seed = hash_seed(ax, j)
                e["paired_n"] = len(common)
                e["d_R_succ_pts"] = paired_ci(100.0 * np.array([x["success"] - y["success"] for x, y in zip(a, b)]),
                                              sp.confidence, sp.bootstrap_samples, seed)
                e["d_R_fail_pts"] = paired_ci(
                    100.0 * np.array([x["return_failure"] - y["return_failure"] for x, y in zip(a, b)]),
                    sp.confidence, sp.bootstrap_samples, seed + 1)
                e["d_M_min_wh"] = paired_ci(np.array([x["m_min_wh"] - y["m_min_wh"] for x, y in zip(a, b)
                                                      if x["m_min_wh"] is not None and y["m_min_wh"] is not None]),
                                            sp.confidence, sp.bootstrap_samples, seed + 2)
            entries.append(e)
        out["axes"][ax] = {"column": col, "reference": vals[0], "values": entries}
    return out


def hash_seed(axis: str, j: int) -> int:
    """A fixed bootstrap seed per (axis, value index): the report is reproducible."""
    return (sum(ord(c) for c in axis) * 1009 + 7 * j) % (2 ** 31)


def _clean(o):
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {str(k): _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    if isinstance(o, (np.floating,)):
        return _clean(float(o))
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.bool_,)):
        return bool(o)
    return o
