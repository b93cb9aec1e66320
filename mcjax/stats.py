"""Summaries with confidence intervals: Wilson intervals for rates, percentile bootstrap for
means (fixed seed, so reports are reproducible), paired comparisons on common random numbers.

Table III layout (paper §V-A) per sweep point and planner: success rate, the merging approach
counted among successful episodes, the failure causes, and mean/std of min d_sv{s} (every SV
in the data) and max |a| over the episodes where they are defined. Table IV: per-step
decision / NMPC / total time, mean ± std pooled over all steps of all episodes.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from mcjax.metrics import FAILURE_CAUSES  # one definition, with the metric that sets them

__all__ = ["wilson", "bootstrap_mean_ci", "table3", "table4", "paired", "render"]


def sv_columns(df: pd.DataFrame, prefix: str = "min_d") -> list[str]:
    """The per-SV columns ``{prefix}_sv0``, ``{prefix}_sv1``, ... present in ``df``, in order."""
    out, s = [], 0
    while f"{prefix}_sv{s}" in df.columns:
        out.append(f"{prefix}_sv{s}")
        s += 1
    return out


def metrics3(df: pd.DataFrame) -> list[str]:
    """The Table III metric columns of ``df``: min d_sv{s} of every SV, then max |a|."""
    return [*sv_columns(df), "max_abs_acc"]


def wilson(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion k/n."""
    if n == 0:
        return math.nan, math.nan
    p = k / n
    den = 1 + z * z / n
    c = (p + z * z / (2 * n)) / den
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, c - h), min(1.0, c + h)


def bootstrap_mean_ci(x, n_boot: int = 2000, level: float = 0.95, seed: int = 0):
    """Percentile bootstrap interval of the mean (NaNs dropped)."""
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return math.nan, math.nan
    if x.size == 1:
        return float(x[0]), float(x[0])
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, x.size, (n_boot, x.size))].mean(axis=1)
    a = (1 - level) / 2
    return float(np.quantile(means, a)), float(np.quantile(means, 1 - a))


def _group_cols(df: pd.DataFrame) -> list[str]:
    known = {"point", "planner", "episode", "failed", "error", "success", "approach"}
    params = [c for c in df.columns if "." in c and c not in known]
    return ["point", *params, "planner"]


def _groups(df: pd.DataFrame):
    """(row dict of the group's point, sweep parameters and planner; group) per group."""
    cols = _group_cols(df)
    for keys, g in df.groupby(cols, sort=True, dropna=False):
        yield dict(zip(cols, keys if isinstance(keys, tuple) else (keys,), strict=True)), g


def refuse_weighted(df: pd.DataFrame) -> None:
    """Plain-run tables count every row once: rows of ``mcjax estimate`` (drawn from a
    proposal, each with its ``log_weight``) would bias them, so they are refused."""
    if "log_weight" in df.columns:
        from mcjax.config import ConfigError

        raise ConfigError("these rows are importance-weighted (an mcjax estimate output, column "
                          "log_weight): plain-run tables would count them unweighted; use "
                          "`mcjax report` on the estimate's folder")


def with_outcome_columns(df: pd.DataFrame) -> pd.DataFrame:
    """``df`` with the outcome columns present even if no episode produced them (every row
    a failed run): an episode that did not run did not succeed."""
    add = {c: v for c, v in (("failed", False), ("success", False), ("approach", "none"),
                             ("failure_cause", "")) if c not in df.columns}
    df = df.assign(**add) if add else df
    return df.assign(success=df["success"].fillna(False).astype(bool))


def table3(df: pd.DataFrame) -> pd.DataFrame:
    refuse_weighted(df)
    rows = []
    df = with_outcome_columns(df)
    for r, g in _groups(df):
        ok = g[~g["failed"].astype(bool)]
        n = len(g)
        succ = ok["success"]
        k = int(succ.sum())
        lo, hi = wilson(k, n)
        r.update({"episodes": n, "failed_runs": int(n - len(ok)), "success_rate": k / n if n
                  else math.nan, "success_ci_lo": lo, "success_ci_hi": hi})
        s_ok = ok[succ.to_numpy()] if len(ok) else ok
        for a in ("ahead", "between", "after"):
            r[a] = int((s_ok["approach"] == a).sum()) if len(s_ok) else 0
        causes = ok["failure_cause"] if "failure_cause" in ok else pd.Series(dtype=str)
        for c in FAILURE_CAUSES:
            r[f"fail_{c}"] = int((causes == c).sum())
        for m in metrics3(df):
            if m not in ok:
                continue
            x = ok[m].to_numpy(float)
            x = x[np.isfinite(x)]
            r[f"{m}_mean"] = float(x.mean()) if x.size else math.nan
            r[f"{m}_std"] = float(x.std(ddof=1)) if x.size > 1 else math.nan
            r[f"{m}_ci_lo"], r[f"{m}_ci_hi"] = bootstrap_mean_ci(x)
        rows.append(r)
    return pd.DataFrame(rows)


def _pooled(mean: np.ndarray, std: np.ndarray, n: np.ndarray) -> tuple[float, float]:
    ok = np.isfinite(mean) & np.isfinite(std) & (n > 0)
    mean, std, n = mean[ok], std[ok], n[ok]
    if n.sum() == 0:
        return math.nan, math.nan
    mu = float((mean * n).sum() / n.sum())
    var = float((n * (std ** 2 + mean ** 2)).sum() / n.sum() - mu * mu)
    return mu, math.sqrt(max(var, 0.0))


def table4(df: pd.DataFrame) -> pd.DataFrame:
    refuse_weighted(df)
    rows = []
    for r, g in _groups(df):
        g = g[~g["failed"].astype(bool)] if "failed" in g else g
        n = g["steps"].to_numpy(float) if "steps" in g else np.ones(len(g))
        for part in ("decision", "nmpc", "step"):
            if f"{part}_ms_mean" not in g:
                continue
            mu, sd = _pooled(g[f"{part}_ms_mean"].to_numpy(float),
                             g.get(f"{part}_ms_std", pd.Series(np.zeros(len(g)))).to_numpy(float),
                             n)
            r[f"{part}_ms_mean"], r[f"{part}_ms_std"] = mu, sd
        if "nmpc_iter_mean" in g:
            r["nmpc_iter_mean"] = float(g["nmpc_iter_mean"].mean())
        r["nmpc_failure_rate"] = float(g["nmpc_failures"].sum() / n.sum()) if len(g) else math.nan
        r["episodes"] = len(g)
        rows.append(r)
    out = pd.DataFrame(rows)
    if len(out) and "proposed" in set(out["planner"]):
        for _pt, g in out.groupby("point"):
            ref = g.loc[g["planner"] == "proposed", "step_ms_mean"]
            if len(ref):
                out.loc[g.index, "ratio_to_proposed"] = g["step_ms_mean"] / float(ref.iloc[0])
    return out


def paired(df: pd.DataFrame, a: str, b: str) -> pd.DataFrame:
    """Per-metric paired differences a - b on the same episodes (common random numbers):
    the episodes that both planners ran without a crash (``excluded``: the others)."""
    refuse_weighted(df)
    rows = []
    df = with_outcome_columns(df)
    for pt, g in df.groupby("point", sort=True):
        ga = g[g["planner"] == a].set_index("episode")
        gb = g[g["planner"] == b].set_index("episode")
        both = ga.index.intersection(gb.index)
        common = both[~(ga.loc[both, "failed"].astype(bool).to_numpy()
                        | gb.loc[both, "failed"].astype(bool).to_numpy())]
        ga, gb = ga.loc[common], gb.loc[common]
        sa, sb = ga["success"], gb["success"]
        r = {"point": pt, "pair": f"{a} - {b}", "episodes": len(common),
             "excluded": int(len(both) - len(common)),
             f"{a}_only_success": int((sa & ~sb).sum()), f"{b}_only_success": int((~sa & sb).sum())}
        for m in metrics3(df) + ["step_ms_mean"]:
            if m not in ga:
                continue
            d = (ga[m] - gb[m]).to_numpy(float)
            d = d[np.isfinite(d)]
            r[f"{m}_diff_mean"] = float(d.mean()) if d.size else math.nan
            r[f"{m}_diff_ci_lo"], r[f"{m}_diff_ci_hi"] = bootstrap_mean_ci(d)
            r[f"{m}_n"] = int(d.size)
        rows.append(r)
    return pd.DataFrame(rows)


def _fmt(v, nd=3):
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.{nd}f}"
    return str(v)


def render(t: pd.DataFrame, fmt: str = "markdown", kind: str = "3") -> str:
    """Format a table3/table4/paired frame as markdown, LaTeX or CSV."""
    if fmt == "csv":
        return t.to_csv(index=False)
    params = [c for c in t.columns if "." in c]
    if params and kind in ("3", "4"):  # show the sweep parameters beside the point
        t = t.assign(point=[f"{p} ({', '.join(f'{k.split(chr(46))[-1]}={r[k]}' for k in params)})"
                            for p, (_, r) in zip(t["point"], t.iterrows(), strict=True)])
    if kind == "3":
        ms = [c[: -len("_mean")] for c in t.columns if c.endswith("_mean")]
        head = ["point", "planner", "success (95% CI)", "ahead", "between", "after",
                "failures (SV / lane end / not in lane 2)",
                *(f"{m.replace('min_d_', 'min d_').replace('max_abs_acc', 'max|a|')} mean±std"
                  for m in ms)]
        body = []
        for _, r in t.iterrows():
            body.append([
                str(r["point"]), r["planner"],
                f"{100 * r['success_rate']:.1f}% [{100 * r['success_ci_lo']:.1f}, "
                f"{100 * r['success_ci_hi']:.1f}]",
                str(r["ahead"]), str(r["between"]), str(r["after"]),
                " / ".join(str(int(r.get(f"fail_{c}", 0))) for c in FAILURE_CAUSES),
                *(f"{_fmt(r.get(m + '_mean'))} ± {_fmt(r.get(m + '_std'))}" for m in ms),
            ])
    elif kind == "4":
        head = ["point", "planner", "decision ms", "NMPC ms", "total ms", "ratio", "NMPC iter",
                "NMPC fail"]
        body = [[str(r["point"]), r["planner"],
                 f"{_fmt(r['decision_ms_mean'])} ± {_fmt(r['decision_ms_std'])}",
                 f"{_fmt(r['nmpc_ms_mean'], 2)} ± {_fmt(r['nmpc_ms_std'], 2)}",
                 f"{_fmt(r['step_ms_mean'], 2)} ± {_fmt(r['step_ms_std'], 2)}",
                 _fmt(r.get("ratio_to_proposed", math.nan), 2),
                 _fmt(r.get("nmpc_iter_mean", math.nan), 1),
                 f"{100 * r['nmpc_failure_rate']:.1f}%"] for _, r in t.iterrows()]
    else:
        head = list(t.columns)
        body = [[_fmt(v) for v in r] for _, r in t.iterrows()]
    if fmt == "latex":
        lines = ["\\begin{tabular}{" + "l" * len(head) + "}", "\\toprule",
                 " & ".join(head) + " \\\\", "\\midrule"]
        lines += [" & ".join(c.replace("%", "\\%").replace("±", "$\\pm$") for c in b) + " \\\\"
                  for b in body]
        lines += ["\\bottomrule", "\\end{tabular}"]
        return "\n".join(lines)
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(b) + " |" for b in body]
    return "\n".join(lines)
