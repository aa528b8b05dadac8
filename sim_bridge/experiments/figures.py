"""PNG figures of a campaign (matplotlib, Agg backend: no display needed).

- ``success_rate.png``: mission success rate per method at each battery budget (paper Fig. mission_success a);
- ``return_safety.png``: (a) return-failure rate and (b) mean M_min per method and budget with error bars
  (binomial standard error; standard deviation over trials) (paper Fig. return_safety);
- ``lambda_sensitivity.png``: EWR's R_succ, R_fail and M_min against lambda at each budget (Fig. mission_success b);
- ``scalability.png``: planning ms per step and R_succ against graph size, with the paper's values;
- ``sweep_<axis>.png``: one per sweep axis: R_succ, R_fail and M_min at each value (± s.e. / sd), and the
  paired difference from the axis's reference value with its paired-bootstrap CI;
- ``frontier.png``: the operators' frontier: R_succ against R_fail, one point per family member (each baseline
  with its fixed reserves and launch wind limits, one colour per baseline), EWR's claim levels marked (red
  stars), the baselines' Pareto frontier as a step line and the R_fail limit as a dashed line; a panel per budget;
- ``routing_snapshots.png``: four moments of one traced mission: the true mean wind field at flight
  altitude (speed and arrows), the truck route and the truck, the UAV paths flown so far and each UAV's
  current return link (the robust return path of its latest decision) (paper Fig. visual).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from agent.adapters.extras import require_extra

matplotlib = require_extra("matplotlib", "campaign", "figures (campaign, demo)")
matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

COLORS = ("#d62728", "#1f77b4", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#17becf", "#e377c2", "#7f7f7f",
          "#bcbd22", "#aec7e8", "#98df8a")


def _v(x, default=math.nan):
    return default if x is None else float(x)


def _grouped_bars(ax, methods, budgets, values, errors=None, ylabel="", title=""):
    w = 0.8 / max(len(budgets), 1)
    x = np.arange(len(methods))
    for j, b in enumerate(budgets):
        vals = [_v(values[b].get(m)) for m in methods]
        err = [_v(errors[b].get(m), 0.0) for m in methods] if errors else None
        ax.bar(x + (j - (len(budgets) - 1) / 2) * w, vals, w, yerr=err, capsize=3, label=b,
               color=COLORS[j % len(COLORS)], alpha=0.85)
    ax.set_xticks(x)
    ax.set_xticklabels(methods, rotation=25, ha="right", fontsize=8)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8)


def _pick(summary, field):
    return {b: {m: a.get(field) for m, a in ms.items()} for b, ms in summary["main"].items()}


def fig_success(out: Path, summary: dict) -> str:
    budgets = list(summary["main"])
    methods = list(next(iter(summary["main"].values())))
    fig, ax = plt.subplots(figsize=(7.5, 4))
    _grouped_bars(ax, methods, budgets, _pick(summary, "R_succ"), _pick(summary, "R_succ_se"), "R_succ (%)",
                  "Mission success rate under two battery budgets (± s.e.)")
    ax.set_ylim(0, 105)
    fig.tight_layout()
    p = out / "success_rate.png"
    fig.savefig(p, dpi=120)
    plt.close(fig)
    return p.name


def fig_return_safety(out: Path, summary: dict) -> str:
    budgets = list(summary["main"])
    methods = list(next(iter(summary["main"].values())))
    fig, axs = plt.subplots(1, 2, figsize=(12, 4.2))
    _grouped_bars(axs[0], methods, budgets, _pick(summary, "R_fail"), _pick(summary, "R_fail_se"), "R_fail (%)",
                  "(a) Return failure rate (± s.e.)")
    axs[0].set_ylim(bottom=0)
    _grouped_bars(axs[1], methods, budgets, _pick(summary, "M_min_mean"), _pick(summary, "M_min_std"), "M_min (Wh)",
                  "(b) Minimum energy margin M_min (mean ± sd, clipped at -E_max)")
    axs[1].axhline(0.0, color="k", lw=0.8)
    fig.tight_layout()
    p = out / "return_safety.png"
    fig.savefig(p, dpi=120)
    plt.close(fig)
    return p.name


def fig_lambda(out: Path, summary: dict) -> str | None:
    lam = {b: vs for b, vs in summary.get("lambda", {}).items() if vs}
    if not lam:
        return None
    fig, axs = plt.subplots(1, 3, figsize=(13, 3.8))
    for j, (b, vs) in enumerate(lam.items()):
        xs = [float(k) for k in vs]
        panels = ((axs[0], "R_succ", "R_succ_se", "R_succ (%)"), (axs[1], "R_fail", "R_fail_se", "R_fail (%)"),
                  (axs[2], "M_min_mean", "M_min_std", "M_min (Wh)"))
        for ax, f, fe, lab in panels:
            ys = [_v(vs[k].get(f)) for k in vs]
            es = [_v(vs[k].get(fe), 0.0) for k in vs]
            ax.errorbar(xs, ys, yerr=es, marker="o", capsize=3, label=b, color=COLORS[j % len(COLORS)])
            ax.set_xlabel("lambda")
            ax.set_ylabel(lab)
            ax.grid(alpha=0.3)
    axs[1].set_ylim(bottom=0.0, top=max(5.0, axs[1].get_ylim()[1]))
    axs[0].set_ylim(bottom=0.0)
    axs[0].set_title("EWR sensitivity to lambda", fontsize=10)
    axs[0].legend(fontsize=8)
    fig.tight_layout()
    p = out / "lambda_sensitivity.png"
    fig.savefig(p, dpi=120)
    plt.close(fig)
    return p.name


def fig_scalability(out: Path, summary: dict) -> str | None:
    sc = summary.get("scalability") or []
    if not sc:
        return None
    paper = summary.get("paper", {}).get("scalability", {})
    fig, axs = plt.subplots(1, 2, figsize=(10, 3.8))
    n = [r["nodes"] for r in sc]
    axs[0].errorbar(n, [_v(r["planning_ms_mean"]) for r in sc], yerr=[_v(r["planning_ms_std"], 0) for r in sc],
                    marker="o", capsize=3, label="this campaign")
    axs[1].errorbar(n, [_v(r["R_succ"]) for r in sc], yerr=[_v(r["R_succ_se"], 0) for r in sc], marker="o",
                    capsize=3, label="this campaign")
    pk = [paper.get(r["customers"]) or paper.get(str(r["customers"])) for r in sc]
    if all(pk):
        axs[0].plot([p[1] for p in pk], [p[3] for p in pk], "s--", label="paper")
        axs[1].plot([p[1] for p in pk], [p[5] for p in pk], "s--", label="paper")
    axs[0].set_xlabel("nodes")
    axs[0].set_ylabel("planning ms per step")
    axs[1].set_xlabel("nodes")
    axs[1].set_ylabel("R_succ (%)")
    for ax in axs:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    p = out / "scalability.png"
    fig.savefig(p, dpi=120)
    plt.close(fig)
    return p.name


def truck_position(sc, t_s: float) -> tuple[float, float]:
    """(north, east) of the truck at ``t_s`` on its schedule (depot -> stops -> depot, dwelling at stops)."""
    pts = [np.zeros(2)] + [sc.ne_m[s] for s in sc.truck_stops] + [np.zeros(2)]
    arr = [0.0] + [float(x) for x in sc.truck_arrive_s] + [float(sc.truck_return_s)]
    dep = [0.0] + [float(x) for x in sc.truck_depart_s] + [math.inf]
    for k in range(len(pts) - 1):
        if t_s <= arr[k]:
            return tuple(pts[k])
        if t_s <= dep[k]:
            return tuple(pts[k])
        if t_s <= arr[k + 1]:
            f = (t_s - dep[k]) / max(arr[k + 1] - dep[k], 1e-9)
            p = pts[k] + f * (pts[k + 1] - pts[k])
            return tuple(p)
    return tuple(pts[-1])


def fig_snapshots(out: Path, snap: dict) -> str | None:
    r = snap["result"]
    if not r.track:
        return None
    setup, field = snap["setup"], snap["field"]
    sc = setup.scenario
    ne = sc.ne_m
    track = np.array([(u, t, n, e) for u, t, n, e, _ in r.track])
    t_end = float(track[:, 1].max())
    fracs = snap.get("fractions") or (0.1, 0.35, 0.6, 0.85)
    half = 0.5 * sc.area_m
    gx = np.linspace(-half, half, 41)
    G_e, G_n = np.meshgrid(gx, gx)
    grid = np.stack([G_n.ravel(), G_e.ravel()], axis=1)
    fig, axs = plt.subplots(2, 2, figsize=(12, 11), constrained_layout=True)
    route = np.vstack([np.zeros((1, 2)), ne[sc.truck_stops], np.zeros((1, 2))])
    vmax = 0.0
    winds = []
    for f in fracs:
        w = field.mean_ne_m_s(grid, f * t_end, snap.get("alt_m", 30.0))   # the agents' cruise altitude
        winds.append(w)
        vmax = max(vmax, float(np.hypot(w[:, 0], w[:, 1]).max()))
    im = None
    for ax, f, w in zip(axs.ravel(), fracs, winds):
        t = f * t_end
        spd = np.hypot(w[:, 0], w[:, 1]).reshape(G_n.shape)
        im = ax.pcolormesh(G_e, G_n, spd, cmap="YlOrRd", vmin=0.0, vmax=max(vmax, 1e-3), shading="auto", alpha=0.8)
        k = slice(None, None, 4)
        ax.quiver(G_e[k, k], G_n[k, k], w[:, 1].reshape(G_n.shape)[k, k], w[:, 0].reshape(G_n.shape)[k, k],
                  color="0.25", angles="xy", scale_units="xy", scale=(vmax / (0.07 * sc.area_m)) if vmax > 0 else 1,
                  width=0.003)
        for a, b in zip(sc.edge_src, sc.edge_dst):
            if a < b:
                ax.plot(ne[[a, b], 1], ne[[a, b], 0], color="0.6", lw=0.4, zorder=1)
        ax.plot(route[:, 1], route[:, 0], "k--", lw=1.2, label="truck route", zorder=2)
        ax.scatter(ne[sc.truck_stops, 1], ne[sc.truck_stops, 0], marker="s", s=18, c="k", zorder=3)
        tp = truck_position(sc, t)
        ax.scatter([tp[1]], [tp[0]], marker="P", s=160, c="k", edgecolors="w", zorder=6, label="truck")
        ax.scatter([0], [0], marker="*", s=220, c="gold", edgecolors="k", zorder=6, label="depot")
        ax.scatter(ne[sc.uav_customers, 1], ne[sc.uav_customers, 0], marker="o", s=40, facecolors="none",
                   edgecolors="b", zorder=4, label="UAV customers")
        for u in sorted(set(track[:, 0].astype(int))):
            c = COLORS[u % len(COLORS)]
            tr = track[(track[:, 0] == u) & (track[:, 1] <= t)]
            if tr.size:
                # one line per sortie (a gap in time = on the truck / at the depot between sorties)
                cuts = np.flatnonzero(np.diff(tr[:, 1]) > 10.0) + 1
                for seg in np.split(tr, cuts):
                    ax.plot(seg[:, 3], seg[:, 2], color=c, lw=1.6, zorder=5)
                ax.plot([], [], color=c, lw=1.6, label=f"UAV {u} path")
                ax.scatter([tr[-1, 3]], [tr[-1, 2]], marker="^", s=80, c=c, edgecolors="k", zorder=8)
            decs = [d for d in (r.trace or []) if d["uav"] == u and d["t_s"] <= t]
            airborne = tr.size and t - tr[-1, 1] <= 10.0
            if decs and airborne and len(decs[-1].get("ret_path", [])) > 1:
                rp = decs[-1]["ret_path"]
                xs = np.concatenate([[tr[-1, 3]], ne[rp, 1]])
                ys = np.concatenate([[tr[-1, 2]], ne[rp, 0]])
                ax.plot(xs, ys, color="w", lw=3.6, zorder=6)
                ax.plot(xs, ys, color=c, lw=2.0, ls=(0, (1.5, 1.5)), zorder=7)
                ax.scatter([ne[rp[-1], 1]], [ne[rp[-1], 0]], marker="o", s=90, facecolors="none", edgecolors=c,
                           linewidths=2, zorder=7)
                ax.plot([], [], color=c, lw=2.0, ls=(0, (1.5, 1.5)), label=f"UAV {u} return link")
        ax.set_title(f"t = {t / 60:.1f} min (log {snap.get('log', '')}, {snap['spec'].method}, "
                     f"B = {snap['spec'].budget_pct:g})", fontsize=10)
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
        ax.set_aspect("equal")
        ax.set_xlim(-half, half)
        ax.set_ylim(-half, half)
    h, lab = axs[0, 0].get_legend_handles_labels()
    uniq = dict(zip(lab, h))
    axs[0, 0].legend(uniq.values(), uniq.keys(), fontsize=7, loc="lower left")
    fig.colorbar(im, ax=axs, shrink=0.6, label="true mean wind speed at 30 m (m/s), arrows: direction")
    p = out / "routing_snapshots.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p.name


def fig_sweep_axis(out: Path, axis: str, a: dict, confidence: float) -> str:
    """One sweep axis: the three metrics per value (top) and their paired differences from the reference
    value with CIs (bottom)."""
    vals = a["values"]
    labels = [str(e["value"]) for e in vals]
    x = np.arange(len(vals))
    ls = "-" if all(isinstance(e["value"], (int, float)) for e in vals) else "none"   # join ordered values only
    fig, axs = plt.subplots(2, 3, figsize=(13, 6.5), sharex=True)
    panels = (("R_succ", "R_succ_se", "R_succ (%)", "d_R_succ_pts", "d R_succ (pts)"),
              ("R_fail", "R_fail_se", "R_fail (%)", "d_R_fail_pts", "d R_fail (pts)"),
              ("M_min_mean", "M_min_std", "M_min (Wh)", "d_M_min_wh", "d M_min (Wh)"))
    for k, (f, fe, lab, df, dlab) in enumerate(panels):
        ys = [_v(e.get(f)) for e in vals]
        es = [_v(e.get(fe), 0.0) for e in vals]
        axs[0, k].errorbar(x, ys, yerr=es, marker="o", capsize=3, color=COLORS[k], ls=ls)
        axs[0, k].set_ylabel(lab)
        axs[0, k].grid(alpha=0.3)
        d = [e.get(df) or {} for e in vals]
        m = [0.0 if j == 0 else _v(di.get("mean")) for j, di in enumerate(d)]
        lo = [0.0 if j == 0 or di.get("mean") is None else m[j] - di["ci"][0] for j, di in enumerate(d)]
        hi = [0.0 if j == 0 or di.get("mean") is None else di["ci"][1] - m[j] for j, di in enumerate(d)]
        axs[1, k].errorbar(x, m, yerr=[lo, hi], marker="s", capsize=3, color=COLORS[k], ls="none")
        axs[1, k].axhline(0.0, color="k", lw=0.8)
        axs[1, k].set_ylabel(dlab)
        axs[1, k].grid(alpha=0.3)
        axs[1, k].set_xticks(x)
        axs[1, k].set_xticklabels(labels, rotation=25, ha="right", fontsize=8)
    axs[0, 0].set_title(f"Sweep axis {axis}: value (± s.e. / sd)", fontsize=10)
    axs[1, 0].set_title(f"paired difference from {a['reference']} ({100 * confidence:g} % CI)", fontsize=10)
    fig.tight_layout()
    p = out / f"sweep_{axis}.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p.name


def fig_frontier(out: Path, f: dict) -> str | None:
    """The operators' frontier (module docstring)."""
    budgets = list((f or {}).get("budgets", {}))
    if not budgets:
        return None
    fig, axes = plt.subplots(1, len(budgets), figsize=(6.5 * len(budgets), 5.5), constrained_layout=True,
                             squeeze=False)
    for ax, bk in zip(axes[0], budgets):
        d = f["budgets"][bk]
        fams = []
        for x in d["members"]:
            if not x["is_ewr"] and x["family"] not in fams:
                fams.append(x["family"])
        for k, fam in enumerate(fams):
            xs = [x for x in d["members"] if x["family"] == fam]
            mk = ["o" if " R" in x["method"] else "^" for x in xs]
            for x, m in zip(xs, mk):
                ax.scatter(x["R_fail"], x["R_succ"], marker=m, s=40, color=COLORS[(k + 1) % len(COLORS)],
                           alpha=0.85, label=fam if x is xs[0] else None)
                ax.annotate(x["method"].split()[-1], (x["R_fail"], x["R_succ"]), fontsize=6,
                            xytext=(3, 2), textcoords="offset points")
        front = sorted((x for x in d["members"] if x["method"] in set(d["baseline_frontier"])),
                       key=lambda x: x["R_fail"])
        if front:
            ax.step([x["R_fail"] for x in front], [x["R_succ"] for x in front], where="post", color="0.3", lw=1,
                    label="baselines' frontier")
        ew = [x for x in d["members"] if x["is_ewr"]]
        ax.scatter([x["R_fail"] for x in ew], [x["R_succ"] for x in ew], marker="*", s=220, color=COLORS[0],
                   edgecolor="k", zorder=5, label="EWR (claim levels)")
        for x in ew:
            ax.annotate(x["method"].split()[-1], (x["R_fail"], x["R_succ"]), fontsize=7, color=COLORS[0],
                        xytext=(4, -9), textcoords="offset points")
        ax.axvline(f["r_fail_limit_pct"], color="k", ls="--", lw=0.8)
        ax.set_xlabel("R_fail, return failures (% of trials)")
        ax.set_ylabel("R_succ, mission success (% of trials)")
        ax.set_title(f"{bk}: EWR {'on or above' if d['ewr_on_or_above_frontier'] else 'below'} the frontier "
                     f"at R_fail <= {f['r_fail_limit_pct']:g} %", fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    fig.suptitle("The operators' frontier: fixed reserve (o, R %) and launch wind limit (^, W x V_A) per baseline")
    p = Path(out) / "frontier.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p.name


def write_all(out: Path, cfg, summary: dict, rows: list[dict], snap: dict | None) -> list[str]:
    out = Path(out)
    names = []
    n = fig_frontier(out, summary.get("frontier"))
    if n:
        names.append(n)
    if summary.get("main"):
        names += [fig_success(out, summary), fig_return_safety(out, summary)]
    for fn in (fig_lambda, fig_scalability):
        n = fn(out, summary)
        if n:
            names.append(n)
    sw = summary.get("sweep") or {}
    for axis, a in sw.get("axes", {}).items():
        names.append(fig_sweep_axis(out, axis, a, sw["confidence"]))
    if snap is not None:
        snap = dict(snap, fractions=cfg.snapshots.fractions)
        n = fig_snapshots(out, snap)
        if n:
            names.append(n)
    return names
