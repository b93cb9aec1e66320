"""docs/studies.md: the IA-BMPC study (Section V-B and the default scenario, `proposed` vs
`ia-bmpc`) and the dense 5-SV study, from real runs.

`python analysis/studies.py --section5b DIR --default DIR --dense DIR [--out FILE]
[--ahead-csv FILE]`, where the DIRs are `mcjax run sweeps/{section5b,ia_bmpc,dense}.toml
--traces` outputs; `make studies` runs the three studies and this script. Every number on the
page is read from those outputs; the figures are drawn from their traces into docs/figures/.
Where IA-BMPC does not always merge ahead in Section V-B, the page asks, step by step in its
median episode, whether a plan ahead of SV0 existed and what forbade it (computed here by
re-running that episode, or read from `--ahead-csv`, a table `analysis/ia_bmpc_trace.py
--ahead` wrote for it, checked against the run's trace).
"""

import argparse
import io
import math
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
from common import read_complete

import mcjax
from mcjax.config import from_dict
from mcjax.io import atomic_write
from mcjax.plots import plot_episode, save_figure
from mcjax.stats import render, table3, table4, wilson

HERE = Path(__file__).resolve().parent


def _ms(x: pd.Series, nd: int = 2) -> str:
    x = x.to_numpy(float)
    x = x[np.isfinite(x)]
    if not x.size:
        return "–"
    return f"{x.mean():.{nd}f} ± {x.std(ddof=1) if x.size > 1 else math.nan:.{nd}f}"


def _provenance(name: str, m: dict) -> str:
    return (f"`{name}`: {m['sweep']['name']}, {m['counts']['rows']} rows, mcjax commit "
            f"`{(m.get('git_commit') or 'unknown')[:7]}`, host {m.get('host', '?')}, wall "
            f"{m.get('wall_s', '?')} s")


def _comparison(df: pd.DataFrame) -> str:
    """proposed vs ia-bmpc: outcomes, gaps (default and same-lane), relaxation and solver
    counts, and the per-step time with its ratio to proposed."""
    t4 = table4(df).set_index("planner")
    rows = []
    for planner, g in df.groupby("planner", sort=False):
        ok = g[~g["failed"].astype(bool)]
        n, k = len(g), int(ok["success"].sum())
        lo, hi = wilson(k, n)
        appr = ok.loc[ok["success"].astype(bool), "approach"].value_counts()
        causes = ok["failure_cause"].replace("", np.nan).dropna().value_counts()
        steps = int(ok["steps"].sum())
        r = t4.loc[planner]
        rows.append([
            planner, f"{100 * k / n:.1f}% [{100 * lo:.1f}, {100 * hi:.1f}]",
            " / ".join(str(int(appr.get(a, 0))) for a in ("ahead", "between", "after")),
            ", ".join(f"{c} {v}" for c, v in causes.items()) or "none",
            _ms(ok["min_d_sv0"]), _ms(ok["min_d_lane2_sv0"]), _ms(ok["min_d_sv1"]),
            _ms(ok["min_d_lane2_sv1"]), _ms(ok["max_abs_acc"]),
            f"{int(ok['relaxed_steps'].sum())} ({int((ok['relaxed_steps'] > 0).sum())} eps)"
            if "relaxed_steps" in ok else "–",
            f"{int(ok['rescued_steps'].sum())} ({int((ok['rescued_steps'] > 0).sum())} eps)"
            if "rescued_steps" in ok else "–",
            f"{int(ok['nmpc_failures'].sum())} / {steps}",
            f"{int(ok['fallbacks'].sum())}",
            f"{r['step_ms_mean']:.2f} ± {r['step_ms_std']:.2f}",
            f"{r['ratio_to_proposed']:.1f}",
        ])
    head = ["planner", "success (95% CI)", "ahead / between / after", "failures",
            "min d_sv0", "min d_sv0 (same lane)", "min d_sv1", "min d_sv1 (same lane)",
            "max|a|", "relaxed steps", "rescued steps", "NMPC failures / steps", "fallbacks",
            "step [ms] mean ± std", "× proposed"]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out)


def _claims(df: pd.DataFrame) -> str:
    """The paper's V-B claims about IA-BMPC, as measured: it merges ahead of SV0, with a
    smaller minimum distance to SV0 than the proposed planner."""
    ia = df[df["planner"] == "ia-bmpc"]
    pr = df[df["planner"] == "proposed"].set_index("episode")
    ahead = int((ia["approach"] == "ahead").sum())
    both = ia.set_index("episode")[["min_d_sv0"]].join(
        pr[["min_d_sv0"]].rename(columns={"min_d_sv0": "min_d_sv0_p"})).dropna()
    closer = int((both["min_d_sv0"] < both["min_d_sv0_p"]).sum())
    return (f"IA-BMPC was ahead of SV0 when it first reached lane 2 in {ahead} of {len(ia)} "
            "episodes, the unsuccessful ones included (the table counts the successful ones; "
            "the paper: ahead); "
            f"its minimum distance to SV0 was smaller than `proposed`'s in {closer} of "
            f"{len(both)} paired episodes (mean {both['min_d_sv0'].mean():.2f} m vs "
            f"{both['min_d_sv0_p'].mean():.2f} m).")


def _fewer(df: pd.DataFrame, m: dict) -> str:
    """A note when a run has fewer episodes than its sweep file in sweeps/ asks for (a
    shorter run than `make studies`'s), else ''."""
    path = HERE.parent / "sweeps" / f"{m['sweep']['name']}.toml"
    if not path.is_file():
        return ""
    want = int(tomllib.loads(path.read_text()).get("episodes", 0))
    have = int(df["episode"].nunique())
    return (f"**{have} episodes, fewer than the {want} of `sweeps/{path.name}`** (run with "
            f"`--episodes {have}`).\n\n" if have < want else "")


def _ahead(root: str, manifest: dict, episode: int, csv: str | None = None) -> str:
    """Why IA-BMPC does not merge ahead of SV 0: per step of one episode before the merge,
    the cost of the plan taken and whether the same step's level 0 had a plan ending ahead
    of SV 0 in every mode, its cost, and (at the first step without one) which single
    constraint family's removal gives one (``ia_bmpc_trace.trace_ahead``)."""
    from ia_bmpc_trace import trace_ahead

    if csv is None:
        cfg = from_dict(manifest["points"][0]["config"])
        t = trace_ahead(cfg, episode, removals="first")
    else:  # written by `ia_bmpc_trace.py --ahead --csv` for this episode: checked against it
        t = pd.read_csv(csv, keep_default_na=False, na_values=[""])
        t["forbidden_by"] = t["forbidden_by"].fillna("")
        run = mcjax.load_traces(root, planner="ia-bmpc", episodes=[episode], points=[0])
        run = run.set_index("k")
        ks = t["k"].astype(int).to_numpy()
        if t.empty or not set(ks) <= set(run.index) or not np.allclose(
                t["ev_x"].to_numpy(float), run.loc[ks, "ev_x"].to_numpy(float), atol=1e-6):
            raise SystemExit(f"--ahead-csv {csv}: not the trace of ia-bmpc episode {episode} "
                             f"of {root} (its EV positions differ)")
    if t.empty:
        return f"Episode {episode} has no step with the EV ahead of SV0 before it merges.\n"
    ok = t["ahead"].isin(["ok", "ok*"])
    ratio = (t.loc[ok, "ahead_cost"] / t.loc[ok, "cost"]).replace([np.inf, -np.inf], np.nan)
    lines = [f"Episode {episode}, every step before the merge with the EV ahead of SV0: "
             f"a plan in which every SV0 branch ends past its mode's box (the EV ahead of SV0 "
             f"whichever mode SV0 drives in, every other constraint of level 0 kept) existed "
             f"in {int(ok.sum())} of {len(t)} steps"]
    if ok.any() and ratio.notna().any():
        lines.append(f", at {ratio.min():.0f} to {ratio.max():.0f} times the cost of the plan "
                     f"taken")
    bad = t[~ok]
    if len(bad):
        first = bad.iloc[0]
        by = first["forbidden_by"] or "(not searched)"
        lines.append(f"; from step {int(first['k'])} on (gap {first['gap_sv0_m']:.2f} m, "
                     f"{first['ev_v']:.2f} m/s against SV0's {first['sv0_v']:.2f} m/s) it "
                     f"had none, and the single constraint families whose removal gives one "
                     f"there: {by}")
    out = ["".join(lines) + ".\n",
           "| k | EV x [m] | EV y [m] | EV v [m/s] | gap to SV0 [m] | SV0 v [m/s] | "
           "cost taken | ahead in every mode | its cost | removal that allows it |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    for _, r in t.iterrows():
        out.append(f"| {int(r['k'])} | {r['ev_x']:.1f} | {r['ev_y']:.2f} | {r['ev_v']:.2f} | "
                   f"{r['gap_sv0_m']:.2f} | {r['sv0_v']:.2f} | {r['cost']:.3g} | "
                   f"{r['ahead']} | {r['ahead_cost']:.3g} | {r['forbidden_by']} |")
    return "\n".join(out) + "\n"


def _kept_dense(page: Path) -> tuple[str, str]:
    """(the dense run's provenance line, its section to the page's end) of an existing page,
    to carry over verbatim; exits naming the page when it has none."""
    text = page.read_text() if page.is_file() else ""
    line = next((ln for ln in text.splitlines() if ln.startswith("- `dense`:")), None)
    at = text.find("## Dense lane 2")
    if line is None or at < 0:
        raise SystemExit(f"--dense not given and {page} has no dense section to carry over")
    return line, text[at:].rstrip("\n") + "\n"


def _figure(root: str, manifest: dict, planner: str, episode: int, out: Path) -> str:
    cfg = from_dict(manifest["points"][0]["config"])
    tr = mcjax.load_traces(root, planner=planner, episodes=[episode], points=[0])
    if tr.empty:
        raise SystemExit(f"{root}: no trace of {planner} episode {episode} (run with --traces)")
    tr = tr.drop(columns=["point", "planner", "episode"]).reset_index(drop=True)
    save_figure(plot_episode(tr, cfg, f"{planner}, episode {episode}"), out)
    return out.name


def _median_episode(df: pd.DataFrame, planner: str, col: str) -> int:
    """The episode whose ``col`` is closest to the planner's median (a typical one; the
    first episode if ``col`` is never finite)."""
    g = df[df["planner"] == planner]
    f = g.dropna(subset=[col])
    if f.empty:
        return int(g["episode"].min())
    return int(f.iloc[int(np.argmin(np.abs(f[col] - f[col].median()).to_numpy()))]["episode"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--section5b", required=True)
    ap.add_argument("--default", required=True)
    ap.add_argument("--dense", default=None,
                    help="the dense study's run; without it, the dense section and its "
                         "provenance line are carried over unchanged from the page at --out "
                         "(the dense study runs no IA-BMPC)")
    ap.add_argument("--out", default=str(HERE.parent / "docs" / "studies.md"))
    ap.add_argument("--ahead-csv", default=None,
                    help="the V-B merge-ahead table already written by `ia_bmpc_trace.py "
                         "--scenario vb --episode E --ahead --csv FILE` for the median "
                         "episode E (checked against the run), instead of recomputing it")
    a = ap.parse_args()
    out = Path(a.out)
    figs = out.parent / "figures"
    figs.mkdir(parents=True, exist_ok=True)
    keys = ("section5b", "default") + (("dense",) if a.dense else ())
    runs = {k: read_complete(getattr(a, k)) for k in keys}
    kept = None if a.dense else _kept_dense(out)
    buf = io.StringIO()
    w = buf.write
    w("# Studies: IA-BMPC next to the proposed planner, and a dense 5-SV lane\n\n")
    w("Generated by `make studies` (`analysis/studies.py`) from these runs; nothing on this "
      "page is typed by hand.\n\n")
    for k, (_, m) in runs.items():
        w(f"- {_provenance(k, m)}\n")
    if kept:
        w(kept[0] + "\n")
    w("\nGaps are bumper-to-bumper distances along x while the boxes overlap laterally "
      "(`min_d_sv*`) and while both vehicles are in lane 2 (\"same lane\"), in metres, "
      "mean ± std over the episodes. Step time: the planner's wall time per closed-loop step "
      "(decision + NMPC), pooled over all steps.\n")
    for key, title in (("section5b", "Section V-B (SV0 starts at 815 m)"),
                       ("default", "The default scenario (Section V-A initial states)")):
        df, m = runs[key]
        w(f"\n## {title}: `proposed` vs `ia-bmpc`, {df['episode'].nunique()} episodes\n\n")
        w(_fewer(df, m))
        w(_comparison(df) + "\n\n")
        w(_claims(df) + "\n\n")
        ep = _median_episode(df, "ia-bmpc", "min_d_sv0")
        ia = df[df["planner"] == "ia-bmpc"]
        if key == "section5b" and not (ia["approach"] == "ahead").all():
            w("### Why IA-BMPC does not merge ahead of SV0 here\n\n")
            w(_ahead(getattr(a, key), m, ep, a.ahead_csv) + "\n")
        names = [_figure(getattr(a, key), m, p, ep, figs / f"{key}_{p}_{ep}.png")
                 for p in ("ia-bmpc", "proposed")]
        w(f"Episode {ep} (IA-BMPC's median minimum distance to SV0):\n\n")
        for p, nm in zip(("ia-bmpc", "proposed"), names, strict=True):
            w(f"![{p}, episode {ep}](figures/{nm})\n")
    if kept:
        w("\n" + kept[1].replace("\n\n", "\n\n(Carried over unchanged from this page's "
                                  "previous generation, with its provenance line above: "
                                  "the dense study runs no IA-BMPC; `make studies` reruns "
                                  "it.)\n\n", 1))
        atomic_write(out, lambda t: Path(t).write_text(buf.getvalue()))
        print(f"wrote {out} (the dense section carried over)")
        return
    df, m = runs["dense"]
    w(f"\n## Dense lane 2: 5 IDM SVs, randomised gaps and speeds, "
      f"{df['episode'].nunique()} episodes\n\n")
    w(_fewer(df, m))
    w(m["sweep"].get("description", "") + "\n\n")
    w(render(table3(df), "markdown", "3") + "\n\n")
    ep = _median_episode(df, "proposed", "merge_time_s")
    for p in sorted(set(df["planner"])):
        nm = _figure(a.dense, m, p, ep, figs / f"dense_{p}_{ep}.png")
        w(f"![{p}, episode {ep}](figures/{nm})\n")
    atomic_write(out, lambda t: Path(t).write_text(buf.getvalue()))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
