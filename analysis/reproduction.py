"""docs/reproduction.md: the paper's Table III beside mcjax's three variants, from real runs.

`python analysis/reproduction.py --code DIR --reference DIR --paper DIR [--out FILE]`, where
each DIR is an `mcjax run sweeps/table3.toml --set variant=...` output; `make reproduction`
runs the three studies and this script. Every number on the page is read from those
outputs or from analysis/paper_table3.csv (the paper's published values); the sentences are
generated from the same numbers.
"""

import argparse
import io
import json
import math
from pathlib import Path

import numpy as np
import pandas as pd

import mcjax
from mcjax.io import atomic_write
from mcjax.stats import FAILURE_CAUSES, bootstrap_mean_ci, table3, wilson

HERE = Path(__file__).resolve().parent
PLANNERS = ("proposed", "dmpc", "rmpc")
VARIANTS = ("code", "reference", "paper")
GAPS = ("min_d_sv0", "min_d_sv1")


def _read(d: str) -> tuple[pd.DataFrame, dict]:
    root = Path(d)
    manifest = json.loads((root / "manifest.json").read_text())
    if manifest.get("status") != "complete":
        raise SystemExit(f"{d}: the run is not complete (status {manifest.get('status')!r})")
    return mcjax.load(root), manifest


def _f(v, nd=2):
    return "–" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{nd}f}"


def _mean_sd_ci(x: pd.Series, nd=2) -> str:
    x = x.to_numpy(float)
    x = x[np.isfinite(x)]
    if not x.size:
        return "–"
    lo, hi = bootstrap_mean_ci(x)
    sd = x.std(ddof=1) if x.size > 1 else math.nan
    return f"{x.mean():.{nd}f} ± {_f(sd, nd)} [{lo:.{nd}f}, {hi:.{nd}f}]"


def _resolution(text) -> float:
    """Half a unit of the last digit a published value is quoted to (4.82 -> 0.005)."""
    s = str(text)
    return 0.5 * 10.0 ** -(len(s.split(".", 1)[1]) if "." in s else 0)


def _row_sentence(planner: str, variant: str, g: pd.DataFrame, paper: pd.Series,
                  quoted: pd.Series) -> str:
    """What agrees with the paper and what does not, from the numbers: a mean agrees when it
    differs from the published one by at most one episode-to-episode std or the published
    value's rounding, is close within three std, and does not agree beyond."""
    n, k = len(g), int(g["success"].sum())
    lo, hi = wilson(k, n)
    out = []
    ps = paper.get("success_rate")
    if isinstance(ps, float) and math.isfinite(ps):
        inside = lo - 1e-9 <= ps <= hi + 1e-9  # Wilson's 1.0 is 1 - 1e-16 in floats
        out.append(f"success {100 * k / n:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}] "
                   f"{'agrees with' if inside else 'differs from'} the paper's {100 * ps:.0f} %")
    ok = g[g["success"]]
    if len(ok):
        top = ok["approach"].value_counts()
        share = top.iloc[0] / len(ok)
        agree = top.index[0] == paper.get("approach")
        out.append(f"{100 * share:.0f} % of the successes merge {top.index[0]}"
                   f"{'' if agree else ' (the paper: ' + str(paper.get('approach')) + ')'}")
    for m in (*GAPS, "max_abs_acc"):
        want = paper.get(f"{m}_mean")
        if not (isinstance(want, float) and math.isfinite(want)):
            continue
        x = g[m].to_numpy(float)
        x = x[np.isfinite(x)]
        if not x.size:
            continue
        sd = x.std(ddof=1) if x.size > 1 else 0.0
        d = x.mean() - want
        res = _resolution(quoted[f"{m}_mean"])
        z = abs(d) / sd if sd > 0 else math.inf
        name = m.replace("min_d_", "min d_").replace("max_abs_acc", "max |a|")
        unit = "" if m == "max_abs_acc" else " m"
        if abs(d) <= res:
            out.append(f"{name} {x.mean():.3f} vs {want:g}: agrees to the published digits")
            continue
        verdict = "agrees" if z <= 1 else "is close" if z <= 3 else "does not agree"
        out.append(f"{name} {x.mean():.2f} vs {want:g}: {verdict} ({d:+.2f}{unit}, "
                   f"{z:.1f} std of the episode spread)")
    bad = g[~g["success"]]
    if len(bad):
        out.append("failures: " + ", ".join(
            f"{int((bad['failure_cause'] == c).sum())} {c}" for c in FAILURE_CAUSES
            if (bad["failure_cause"] == c).any()))
    return f"**{planner}, {variant}**: " + "; ".join(out) + "."


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    for v in VARIANTS:
        ap.add_argument(f"--{v}", required=True, help=f"output directory of variant={v}")
    ap.add_argument("--out", default=str(HERE.parent / "docs" / "reproduction.md"))
    a = ap.parse_args()
    paper = pd.read_csv(HERE / "paper_table3.csv", comment="#").set_index("planner")
    quoted = pd.read_csv(HERE / "paper_table3.csv", comment="#", dtype=str).set_index("planner")
    runs = {v: _read(getattr(a, v)) for v in VARIANTS}
    for v, (_, man) in runs.items():
        if man["points"][0]["config"]["variant"] != v:
            raise SystemExit(f"--{v}: that directory ran variant "
                             f"{man['points'][0]['config']['variant']!r}")
    buf = io.StringIO()
    w = buf.write
    man0 = runs["code"][1]
    eps = {v: int(df.groupby("planner").size().min()) for v, (df, _) in runs.items()}
    w("# Reproduction of Table III\n\n")
    w("Generated by `make reproduction` (`analysis/reproduction.py`) from three runs of "
      "`sweeps/table3.toml`, one per variant; do not edit by hand.\n\n")
    w(f"- episodes per planner: {', '.join(f'{v} {n}' for v, n in eps.items())}; "
      f"master seed {man0['master_seed']}; mcjax {man0.get('mcjax')} "
      f"(commit {str(man0.get('git_commit'))[:10]}), {man0.get('platform')}.\n")
    w("- variants (spec §9): `code` is the default (the authors' modelling choices on mcjax's "
      "fast solvers), `reference` adds the authors' exact solver calls (spec §5.1: Opti "
      "layout, IPOPT cold, the returned iterate applied on failure), `paper` is the paper's "
      "text as written.\n")
    w("- min d_sv{s}: the bumper gap over the steps at which EV and SV overlap laterally "
      "(spec §1.5, revised); mean ± std over the successful and unsuccessful episodes where "
      "it is defined, with a 95 % bootstrap interval of the mean. Success: Wilson 95 % "
      "interval.\n\n")
    w("## Table III\n\n")
    head = ["planner", "source", "success [95 % CI]", "ahead / between / after",
            "failures (SV / lane end / not in lane 2)", "min d_sv0 [m]", "min d_sv1 [m]",
            "max |a| [m/s²]"]
    w("| " + " | ".join(head) + " |\n|" + "---|" * len(head) + "\n")
    sentences = []
    for p in PLANNERS:
        pr = paper.loc[p]
        w(f"| {p} | paper | {_f(100 * pr['success_rate'], 0)} % | {pr['approach']} | | "
          f"{_f(pr['min_d_sv0_mean'])} | {_f(pr['min_d_sv1_mean'])} | "
          f"{_f(pr['max_abs_acc_mean'])} |\n")
        for v in VARIANTS:
            df = runs[v][0]
            g = df[df["planner"] == p]
            t = table3(g).iloc[0]
            w(f"| {p} | mcjax `{v}` | {100 * t['success_rate']:.1f} % "
              f"[{100 * t['success_ci_lo']:.1f}, {100 * t['success_ci_hi']:.1f}] | "
              f"{t['ahead']} / {t['between']} / {t['after']} | "
              + " / ".join(str(int(t[f'fail_{c}'])) for c in FAILURE_CAUSES) + " | "
              + " | ".join(_mean_sd_ci(g[m]) for m in (*GAPS, "max_abs_acc")) + " |\n")
            sentences.append(_row_sentence(p, v, g, pr, quoted.loc[p]))
    w("\n## Row by row\n\n")
    for s in sentences:
        w(f"- {s}\n")
    w("\n## RMPC's gaps under every definition\n\n")
    pr = paper.loc["rmpc"]
    defs = [("lateral overlap (default)", "min_d"), ("EV in lane 2", "min_d_lane2"),
            ("box distance, all steps", "min_box"), ("centre distance, all steps",
                                                      "min_center")]
    w(f"The paper reports {_f(pr['min_d_sv0_mean'])} / {_f(pr['min_d_sv1_mean'])} m to SV0 / "
      "SV1. Means over all episodes of each run [m]:\n\n")
    w("| definition | " + " | ".join(f"`{v}` SV0 / SV1" for v in VARIANTS) + " |\n|"
      + "---|" * (len(VARIANTS) + 1) + "\n")
    closest = (math.inf, "", "")
    for label, m in defs:
        cells = []
        for v in VARIANTS:
            g = runs[v][0][runs[v][0]["planner"] == "rmpc"]
            means = [float(np.nanmean(g[f"{m}_sv{s}"])) for s in (0, 1)]
            miss = max(abs(means[0] - pr["min_d_sv0_mean"]), abs(means[1] - pr["min_d_sv1_mean"]))
            closest = min(closest, (miss, label, v))
            cells.append(" / ".join(_f(x) for x in means))
        w(f"| {label} | " + " | ".join(cells) + " |\n")
    w(f"\nThe closest any definition and variant comes is {closest[1]!r} in `{closest[2]}`, "
      f"which misses the paper's pair by up to {closest[0]:.1f} m: the paper's RMPC gaps are "
      f"{'not ' if closest[0] > 1.0 else ''}reproduced by the public code's behaviour.\n\n")
    w("## DMPC's failures\n\n")
    for v in VARIANTS:
        g = runs[v][0][runs[v][0]["planner"] == "dmpc"]
        bad = g[~g["success"]]
        via = int(((bad["failure_cause"] == "lane_end") & (bad["nmpc_failures"] > 0)).sum())
        w(f"- `{v}`: {len(bad)} of {len(g)} episodes fail ({100 * len(bad) / len(g):.1f} %): "
          + ", ".join(f"{int((bad['failure_cause'] == c).sum())} {c}" for c in FAILURE_CAUSES)
          + f"; {via} of them cross the lane end after a step whose NMPC failed.\n")
    w("\nThe authors' implementation fails in 4 of 40 seeds (spec §5.1), the paper reports "
      f"{100 * (1 - paper.loc['dmpc', 'success_rate']):.0f} %.\n")
    text = buf.getvalue()
    out = Path(a.out)
    atomic_write(out, lambda t: Path(t).write_text(text))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
