"""Episode pictures in the style of the paper's Fig. 3-6 (and Fig. 7-8 for IA-BMPC), drawn
from a per-step trace DataFrame only.

Figures are :class:`matplotlib.figure.Figure` objects on an Agg canvas, made without pyplot:
no backend is switched and no global figure state is touched, so importing or calling this
module leaves the program's matplotlib setup (``matplotlib.get_backend()``) as it was. A
returned figure is not registered with pyplot (nothing to close; it is freed with its last
reference) and displays in Jupyter as any figure does."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from mcjax.config import Config

__all__ = ["plot_episode", "draw_scene", "EpisodePlans", "vehicle_colors", "n_svs_of",
           "save_figure", "new_figure", "summary_figure", "estimate_figure"]


def new_figure(**kwargs):
    """A :class:`matplotlib.figure.Figure` with its own Agg canvas (no pyplot, no backend
    switch); ``kwargs`` go to ``Figure`` (e.g. ``figsize``)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(**kwargs)
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig, path: str | Path) -> None:
    """Write a figure atomically (temp file + rename): a crash leaves no partial image."""
    import matplotlib

    from mcjax.io import atomic_write

    p = Path(path)
    # SVG keeps its text as text (searchable, and checked by the tests)
    with matplotlib.rc_context({"svg.fonttype": "none"}):
        atomic_write(p, lambda t: fig.savefig(t, dpi=130, bbox_inches="tight",
                                              format=p.suffix[1:]))


@dataclass(frozen=True)
class EpisodePlans:
    """What the planner predicted at each step k = 0..K-1 of an episode (not in its trace):
    the EV's predicted states, and for a branch planner (IA-BMPC, docs/design.md §2.7.5)
    every branch's with its mode probability P_{s,m} (branch b = 3 s + m) and the SV-mode
    boxes it kept out of.

    x_pred: f[K, 5, Np+1] (column 0 = now); branch_x: f[K, B, 5, Np+1] or None;
    branch_p: f[K, B] or None; branch_boxes: f[K, B, Np, 2] [x_lo, x_hi] at steps 1..Np, or
    None."""

    x_pred: np.ndarray
    branch_x: np.ndarray | None = None
    branch_p: np.ndarray | None = None
    branch_boxes: np.ndarray | None = None


def n_svs_of(trace: pd.DataFrame) -> int:
    """The number of SVs of a trace (columns sv0_x, sv1_x, ...)."""
    n = 0
    while f"sv{n}_x" in trace.columns:
        n += 1
    return n


def vehicle_colors(n_sv: int) -> dict:
    """The EV red, SV 0 and 1 as in the paper's figures, further SVs from a qualitative map;
    keys ``"ev"`` and 0..n_sv-1."""
    palette = ["tab:blue", "tab:green", "tab:purple", "tab:orange", "tab:brown", "tab:pink",
               "tab:olive", "tab:cyan"]
    return {"ev": "tab:red", **{s: palette[s % len(palette)] for s in range(n_sv)}}


def _sv_y(trace: pd.DataFrame, cfg: Config, s: int) -> np.ndarray:
    if f"sv{s}_y" in trace.columns:
        return trace[f"sv{s}_y"].to_numpy(float)
    return np.full(len(trace), cfg.scenario.lane_center_m(1))


def _num(v) -> float | None:
    """A finite number, or None (NaN, missing, not a number)."""
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if np.isfinite(f) else None


def _decision_text(r, lane_width_m: float) -> str:
    """A step's decision: the target lane (Algorithm 1's maneuver, 0 = lane 1; else from
    y_ref), the reference speed, and IA-BMPC's reported branch."""
    parts = []
    man, y_ref, v_ref = _num(r.get("maneuver")), _num(r.get("y_ref")), _num(r.get("v_ref"))
    if man is not None:
        parts.append(f"lane {int(man) + 1}")
    elif y_ref is not None:
        parts.append(f"lane {1 if y_ref < lane_width_m else 2}")
    if v_ref is not None:
        parts.append(f"v_ref {v_ref:.1f} m/s" if v_ref >= 0 else "v_ref unavailable")
    if isinstance(r.get("branch"), str) and r.get("branch"):
        parts.append(f"branch {r['branch']}")
    return ", ".join(parts)


def _keep_outs(ax, cfg: Config, boxes: np.ndarray, colors: list, weight: np.ndarray) -> None:
    """Keep-out boxes f[R, n, 2] ([x_lo, x_hi] at prediction steps 1..n) over the occupancy
    band of lane 2, each row in its colour, fainter further ahead and by its ``weight``."""
    from matplotlib.patches import Rectangle

    y0, y1 = cfg.reachability.occupancy_y_m
    n = boxes.shape[1]
    for r in range(boxes.shape[0]):
        for i in range(n):
            bl, bh = boxes[r, i]
            if not (np.isfinite(bl) and np.isfinite(bh)):
                continue
            fade = 1.0 - i / n
            ax.add_patch(Rectangle((bl, y0), bh - bl, y1 - y0, fc=colors[r], ec="none",
                                   alpha=(0.02 + 0.1 * fade) * float(weight[r]), zorder=0.5))


def draw_scene(ax, trace: pd.DataFrame, cfg: Config, steps, *, occupancy=None,
               plan_step: int | None = None, plans: EpisodePlans | None = None,
               window_m: float | None = None, readout: bool = False,
               label_times: bool = False) -> None:
    """The road at the given steps: both lanes and the lane end (docs/design.md §1.1), the
    EV and every SV as boxes at each step of ``steps`` (earlier ones fainter), their paths up
    to the last of them; at ``plan_step``, the occupancies the planner used (``occupancy``
    f[K, S, N+1, 2], prediction steps 1..N, fainter further ahead; docs/design.md §2.3.3),
    the EV's predicted path and, for IA-BMPC, each branch's path and SV-mode boxes weighted
    by its mode probability (``plans``). ``window_m``: an x range that long following the EV
    at the last step (a quarter of it behind; default: the whole episode). ``readout``:
    time, speed and the step's decision as text above the axes. The still figure
    (:func:`plot_episode`) and every animation frame (:mod:`mcjax.animate`) are drawn by
    this function."""
    import matplotlib
    from matplotlib.patches import Rectangle

    sc, veh = cfg.scenario, cfg.vehicle
    w = sc.lane_width_m
    n_sv = n_svs_of(trace)
    colors = vehicle_colors(n_sv)
    steps = [int(k) for k in steps]
    last = max(steps)
    ev_x, ev_y = trace["ev_x"].to_numpy(float), trace["ev_y"].to_numpy(float)
    sv_x = [trace[f"sv{s}_x"].to_numpy(float) for s in range(n_sv)]
    sv_y = [_sv_y(trace, cfg, s) for s in range(n_sv)]
    if window_m is None:
        x_all = np.concatenate([ev_x, *sv_x])
        lo, hi = np.nanmin(x_all) - 10, np.nanmax(x_all) + 10
    else:
        lo = ev_x[last] - 0.25 * window_m
        hi = lo + window_m
    ax.axhline(0, color="k", lw=1.5)
    ax.axhline(2 * w, color="k", lw=1.5)
    ax.plot([min(lo, sc.x_ter_m), sc.x_ter_m], [w, w], "k--", lw=1)
    ax.plot([sc.x_ter_m, sc.x_ter_m], [0, w], "k", lw=2.5)
    ax.fill_between([sc.x_ter_m, max(hi, sc.x_ter_m + 5)], 0, w, color="0.85")
    upto = slice(0, last + 1)
    ax.plot(ev_x[upto], ev_y[upto], color=colors["ev"], lw=1, label="EV path")
    for s in range(n_sv):
        ax.plot(sv_x[s][upto], sv_y[s][upto], color=colors[s], lw=0.8, alpha=0.6)
    planned = plans is not None and plan_step is not None and plan_step < plans.x_pred.shape[0]
    branches = planned and plans.branch_x is not None
    if plan_step is not None and occupancy is not None and plan_step < occupancy.shape[0]:
        occ = occupancy[plan_step, :, 1:]
        _keep_outs(ax, cfg, occ, [colors[s] for s in range(occ.shape[0])], np.ones(len(occ)))
    if branches and plans.branch_boxes is not None:
        p = plans.branch_p[plan_step]
        _keep_outs(ax, cfg, plans.branch_boxes[plan_step],
                   [colors.get(b // 3, "0.4") for b in range(len(p))], p)
    if planned:
        xp = plans.x_pred[plan_step]
        ax.plot(xp[0], xp[1], color=colors["ev"], lw=1.2, marker=".", ms=3,
                label="EV prediction")
    if branches:  # over the prediction: the reported branch is one of them
        for b, (xb, p) in enumerate(zip(plans.branch_x[plan_step], plans.branch_p[plan_step],
                                        strict=True)):
            s, m = divmod(b, 3)
            ax.plot(xb[0], xb[1], color=colors.get(s, "0.4"), lw=0.6 + 1.6 * p,
                    alpha=0.2 + 0.8 * p, ls=("-", "--", ":")[m])
    alphas = [1.0] if len(steps) == 1 else [0.25 + 0.75 * j / (len(steps) - 1)
                                            for j in range(len(steps))]
    cmap = matplotlib.colormaps["viridis"]
    for j, (k, a) in enumerate(zip(steps, alphas, strict=True)):
        ax.add_patch(Rectangle((ev_x[k] - veh.length_m / 2, ev_y[k] - veh.width_m / 2),
                               veh.length_m, veh.width_m, color=colors["ev"], alpha=a))
        for s in range(n_sv):
            ax.add_patch(Rectangle((sv_x[s][k] - veh.length_m / 2, sv_y[s][k] - veh.width_m / 2),
                                   veh.length_m, veh.width_m, color=colors[s], alpha=a))
        if label_times:
            ax.text(ev_x[k], ev_y[k] - 1.6, f"{trace['t'].iloc[k]:.1f}s", fontsize=7,
                    ha="center", color=cmap(j / max(len(steps) - 1, 1)))
    if readout:  # above the axes, clear of the road
        r = trace.iloc[last]
        dec = _decision_text(trace.iloc[last if plan_step is None else plan_step], w)
        ax.text(0.0, 1.02, f"t = {r['t']:5.2f} s   v = {r['ev_v']:5.2f} m/s"
                + (f"\nplan: {dec}" if dec else ""), transform=ax.transAxes, fontsize=8,
                va="bottom", ha="left", family="monospace")
    ax.set_xlim(lo, hi)
    ax.set_ylim(-0.5, 2 * w + 0.5)
    ax.set_ylabel("y [m]")


def plot_episode(trace: pd.DataFrame, cfg: Config, title: str = "", occupancy=None,
                 snapshot_k: int | None = None, n_snapshots: int = 6,
                 plans: EpisodePlans | None = None):
    """Road with EV/SV boxes at snapshot times and their paths, one step's occupancies (and
    predicted paths, given ``plans``), and below it EV speed, acceleration (with bounds),
    lateral position and steering over time.

    occupancy: optional f[K, S, N+1, 2] occupancy boxes of the planner's policy.
    Returns the matplotlib figure.
    """
    sc = cfg.scenario
    n_sv = n_svs_of(trace)
    colors = vehicle_colors(n_sv)
    branch = "sv0_P_opt" in trace.columns
    nrows = 7 if branch else 5
    fig = new_figure(figsize=(11, 2.0 * nrows + 1))
    gs = fig.add_gridspec(nrows, 1, height_ratios=[2.2] + [1] * (nrows - 1))
    ax = fig.add_subplot(gs[0])
    snaps = np.linspace(0, len(trace) - 1, n_snapshots).round().astype(int)
    k0 = None
    if occupancy is not None or plans is not None:
        k0 = snapshot_k if snapshot_k is not None else int(snaps[len(snaps) // 2])
        k0 = min(k0, (occupancy if occupancy is not None else plans.x_pred).shape[0] - 1)
    draw_scene(ax, trace, cfg, snaps, occupancy=occupancy, plan_step=k0, plans=plans,
               label_times=True)
    if k0 is not None:
        what = "occupancies" if occupancy is not None else "prediction"
        ax.set_title(f"{title}  ({what} at t = {k0 * sc.dt_s:.2f} s)", fontsize=10)
    else:
        ax.set_title(title, fontsize=10)
    t = trace["t"]
    panels = [("ev_v", "v [m/s]"), ("ev_a", "a [m/s²]"), ("ev_y", "y [m]"), ("delta", "δ [rad]")]
    for r, (col, label) in enumerate(panels, start=1):
        a = fig.add_subplot(gs[r])
        a.plot(t, trace[col], color=colors["ev"], lw=1.2)
        if col == "ev_a":
            lo_a, hi_a = cfg.nmpc.a_bounds_mps2
            a.axhline(lo_a, color="k", ls=":", lw=0.8)
            a.axhline(hi_a, color="k", ls=":", lw=0.8)
        if col == "ev_v":
            for s in range(n_sv):
                a.plot(t, trace[f"sv{s}_v"], color=colors.get(s, "0.4"), lw=0.8, ls="--",
                       label=f"SV{s}")
            if "v_ref" in trace:
                a.plot(t, trace["v_ref"].clip(lower=-1), color="0.5", lw=0.8, label="v_ref")
            a.legend(fontsize=7, loc="best")
        if col == "delta":
            m = cfg.nmpc.delta_max_rad
            a.axhline(m, color="k", ls=":", lw=0.8)
            a.axhline(-m, color="k", ls=":", lw=0.8)
        a.set_ylabel(label)
        a.grid(alpha=0.3)
    if branch:
        a = fig.add_subplot(gs[5])
        for s in range(n_sv):
            for mode, ls in (("opt", "-"), ("keep", "--"), ("slow", ":")):
                c = f"sv{s}_P_{mode}"
                if c in trace:
                    a.plot(t, trace[c], ls=ls, color=colors.get(s, "0.4"), label=f"SV{s} {mode}")
        a.set_ylabel("P(mode)")
        a.legend(fontsize=6, ncol=3)
        a.grid(alpha=0.3)
        a = fig.add_subplot(gs[6])  # the paper's Fig. 8: SV0's predicted vs true speed
        a.plot(t, trace["sv0_v"], color=colors[0], lw=1.2, label="SV0 true speed")
        for mode, ls in (("opt", "-"), ("keep", "--"), ("slow", ":")):
            if f"sv0_v_{mode}" in trace:
                a.plot(t, trace[f"sv0_v_{mode}"], color="0.3", ls=ls, lw=0.9,
                       label=f"SV0 predicted v_{mode}")
        a.set_ylabel("v [m/s]")
        a.legend(fontsize=6, ncol=2)
        a.grid(alpha=0.3)
    fig.axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    return fig


def summary_figure(df: pd.DataFrame, path: str | Path) -> None:
    """Distributions of min d_sv{s} (every SV) and max |a| per planner, success rates in the
    title."""
    # a pyplot-free figure on its own Agg canvas: the program's backend is left alone
    from mcjax.stats import metrics3, with_outcome_columns

    df = with_outcome_columns(df)
    planners = list(dict.fromkeys(df["planner"]))
    metrics = [(m, f"min d(EV, SV{m.rsplit('sv', 1)[1]}) [m]" if m.startswith("min_d_sv")
                else "max |a| [m/s²]") for m in metrics3(df)]
    fig = new_figure(figsize=(4 * len(metrics), 3.6))
    axes = fig.subplots(1, len(metrics), squeeze=False)
    axes = axes[0]
    for ax, (m, label) in zip(axes, metrics, strict=True):
        data = []
        for p in planners:
            x = df.loc[df["planner"] == p, m].to_numpy(float) if m in df else np.array([])
            data.append(x[np.isfinite(x)])
        ax.boxplot([d if d.size else [np.nan] for d in data], tick_labels=planners)
        ax.set_title(label, fontsize=10)
        ax.grid(alpha=0.3)
    rates = ", ".join(f"{p}: {100 * df.loc[df['planner'] == p, 'success'].astype(bool).mean():.0f}%"
                      for p in planners)
    fig.suptitle(f"success rate — {rates}  ({len(df)} episodes)", fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)


def _subset_figure(manifest: dict, df: pd.DataFrame, path: str | Path) -> None:
    """A subset-simulation estimate's picture: each level's threshold on the score, the mean
    of each SV's inputs over time in every level's population (how the conditional law
    moves towards the failures), and every episode's score by level, the event's marked."""
    from mcjax.rare.event import parse_event, parse_score

    est = manifest.get("estimate") or {}
    score = est.get("score") or {}
    sign = 1.0 if score.get("direction") == "above" else -1.0
    thr = float(score.get("threshold", 0.0))
    points = {p["point"]: p for p in manifest.get("points", [])}
    fig = new_figure(figsize=(15, 4.2))
    ax1, ax2, ax3 = fig.subplots(1, 3)
    for r in est.get("results", []):
        sc = points.get(r["point"], {}).get("config", {}).get("scenario", {})
        k, n_sv = int(sc.get("steps", 0)), len(sc.get("sv_x0_m", []))
        for i, x in enumerate(r.get("subset") or []):
            g = [thr + sign * lv["gamma"] for lv in x["levels"]]
            ax1.plot(np.arange(len(g)), g, marker="o",
                     label=f"point {r['point']} {r['planner']} replicate {i}")
            if i == 0:
                for lev, mu in enumerate(x.get("level_means") or []):
                    m = np.asarray(mu)[:k * n_sv].reshape(k, n_sv)
                    for sv in range(n_sv):
                        ax2.plot(np.arange(k), m[:, sv], color=f"C{sv}",
                                 alpha=0.25 + 0.75 * lev / max(1, len(x["levels"]) - 1),
                                 label=f"SV{sv}" if lev == len(x["levels"]) - 1 else None)
    ax1.axhline(thr, color="k", lw=1, ls="--", label="threshold")
    ax1.set(xlabel="level", ylabel=f"{score.get('score', 'score')}: level threshold",
            title="subset simulation: levels")
    ax1.legend(fontsize=7)
    ax2.axhline(0.0, color="k", lw=0.8)
    ax2.set(xlabel="step k", ylabel="mean of z in the level (nominal 0)",
            title="inputs of each level's population (darker: later)")
    ax2.legend(fontsize=7)
    rows = df[df["stage"] == "subset"] if "stage" in df else df.iloc[0:0]
    if len(rows) and est.get("options", {}).get("event") and score:
        ev = parse_event(est["options"]["event"], rows.columns).evaluate(rows)
        v = parse_score(score["score"], rows.columns, thr, score["direction"]).raw(rows)
        lv = rows["level"].to_numpy(float)
        jit = (np.arange(len(rows)) % 7 - 3) * 0.04
        ax3.scatter(lv[~ev] + jit[~ev], v[~ev], s=5, color="0.6", label="no event")
        ax3.scatter(lv[ev] + jit[ev], v[ev], s=9, color="C3", label=f"event ({int(ev.sum())})")
        ax3.axhline(thr, color="k", lw=1, ls="--")
        ax3.legend(fontsize=7)
    ax3.set(xlabel="level", ylabel=score.get("score", "score"), title="episodes")
    fig.tight_layout()
    save_figure(fig, path)


def _splitting_figure(manifest: dict, df: pd.DataFrame, path: str | Path) -> None:
    """A splitting estimate's picture: every replicate's levels by iteration against the
    threshold (the score's units), where the clones branched off their parents (the
    critical moments), and the running score of the episodes that ended in the event."""
    est = manifest.get("estimate") or {}
    score = est.get("score") or {}
    sign = 1.0 if score.get("direction") == "above" else -1.0
    thr = float(score.get("threshold", 0.0))
    fig = new_figure(figsize=(15, 4.2))
    ax1, ax2, ax3 = fig.subplots(1, 3)
    for r in est.get("results", []):
        for i, x in enumerate((r.get("splitting") or {}).get("replicates", [])):
            lv = [sign * v for v in x["levels"] if v is not None and np.isfinite(v)]
            ax1.plot(np.arange(1, len(lv) + 1), lv, lw=1, color=f"C{i % 10}",
                     label=f"point {r['point']} {r['planner']}" if i == 0 else None)
    ax1.axhline(thr, color="k", lw=1, ls="--", label="threshold")
    ax1.set(xlabel="iteration", ylabel=f"{score.get('score', 'score')}: level",
            title="splitting: each replicate's levels")
    ax1.legend(fontsize=7)
    rows = df[df["stage"] == "splitting"] if "stage" in df else df.iloc[0:0]
    if len(rows) and "split_branch_step" in rows:
        b = rows["split_branch_step"].to_numpy(int)
        b = b[b >= 0]
        if len(b):
            ax2.hist(b, bins=np.arange(b.max() + 2) - 0.5, color="C0")
    ax2.set(xlabel="branch step k (a clone keeps the inputs of steps 0..k)",
            ylabel="clones", title="where the clones branched off")
    if len(rows) and "split_score" in rows:
        s = np.stack([np.asarray(v, float) for v in rows["split_score"]])
        hit = s[:, -1] >= sign * thr  # the oriented threshold
        for j in np.flatnonzero(hit)[:200]:
            ax3.plot(np.arange(s.shape[1] - 1), sign * s[j, :-1], lw=0.6, color="C3",
                     alpha=0.3)
        ax3.axhline(thr, color="k", lw=1, ls="--")
        ax3.set_title(f"running score of the event's episodes ({int(hit.sum())})")
    ax3.set(xlabel="step k", ylabel=f"{score.get('score', 'score')} up to step k")
    fig.tight_layout()
    save_figure(fig, path)


def estimate_figure(manifest: dict, df: pd.DataFrame, path: str | Path) -> None:
    """An estimate's picture: the adaptation levels (the score's quantiles per level against
    its threshold), the final proposal's mean shift of each SV's inputs over time, and the
    estimation episodes (score against weight, the event's episodes marked)."""
    from mcjax.estimation import estimate_rows
    from mcjax.rare.event import parse_event
    from mcjax.rare.proposal import MixtureProposal

    est = manifest.get("estimate") or {}
    if any(r.get("method") == "subset" for r in est.get("results", [])):
        _subset_figure(manifest, df, path)
        return
    if any("splitting" in (r.get("method"), r.get("fallback")) for r in est.get("results", [])):
        _splitting_figure(manifest, df, path)
        return
    score = est.get("score") or {}
    sign = -1.0 if score.get("direction") == "below" else 1.0
    fig = new_figure(figsize=(15, 4.2))
    ax1, ax2, ax3 = fig.subplots(1, 3)
    for a in est.get("adaptation", []):
        hist = a.get("history", [])
        if not hist:
            continue
        lv = np.arange(len(hist))
        q = np.array([h["quantiles"] for h in hist]) * sign
        label = f"point {a['point']} {a['planner']}"
        line, = ax1.plot(lv, q[:, 1], marker="o", label=f"{label}: 0.9-quantile")
        ax1.plot(lv, q[:, 3], ls=":", color=line.get_color())
    if score:
        ax1.axhline(score["threshold"], color="k", lw=1, ls="--", label="threshold")
    ax1.set(xlabel="adaptation level", ylabel=f"{score.get('score', 'score')} "
            "(dotted: most critical episode)", title="adaptation")
    ax1.legend(fontsize=7)
    points = {p["point"]: p for p in manifest.get("points", [])}
    seen = set()
    for r in est.get("results", []):
        key = r["point"]
        if key in seen:
            continue
        seen.add(key)
        sc = points.get(key, {}).get("config", {}).get("scenario", {})
        k, s = int(sc.get("steps", 0)), len(sc.get("sv_x0_m", []))
        prop = MixtureProposal.from_dict(r["proposal"])
        means, labels = prop.means(), list(prop.labels)
        if len(means) > 4:  # e.g. the axis mixture: its mean shift, not one line a component
            means = np.asarray(prop.mix) @ np.asarray(means)
            means, labels = means[None, :], [f"mean of {len(labels)} components"]
        for j, mu in enumerate(means):
            shift = mu[:k * s].reshape(k, s)
            for sv in range(s):
                ax2.plot(np.arange(k), shift[:, sv], label=f"point {key} {labels[j]} SV{sv}")
    ax2.axhline(0.0, color="k", lw=0.8)
    ax2.set(xlabel="step k", ylabel="mean of z (nominal 0)", title="proposal: input shifts")
    if ax2.get_legend_handles_labels()[0]:  # plain MC (--method auto) has no shift
        ax2.legend(fontsize=7)
    rows = estimate_rows(df)
    if len(rows) and est.get("options", {}).get("event") and score:
        from mcjax.rare.event import parse_score

        ev = parse_event(est["options"]["event"], rows.columns).evaluate(rows)
        w = np.exp(rows["log_weight"].to_numpy(float))
        v = parse_score(score["score"], rows.columns, score["threshold"],
                        score["direction"]).raw(rows)
        ok = np.isfinite(v) & np.isfinite(w) & (w > 0)  # a NaN or infinite score: no dot
        ax3.scatter(v[~ev & ok], w[~ev & ok], s=6, color="0.6", label="no event")
        ax3.scatter(v[ev & ok], w[ev & ok], s=10, color="C3", label=f"event ({int(ev.sum())})")
        ax3.axvline(score["threshold"], color="k", lw=1, ls="--")
        if ok.any():  # a log axis needs a positive value to scale
            ax3.set_yscale("log")
        ax3.legend(fontsize=7)
    ax3.set(xlabel=score.get("score", "score"), ylabel="weight p/q",
            title="estimation episodes")
    fig.tight_layout()
    save_figure(fig, path)
