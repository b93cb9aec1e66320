"""The planner-in-the-loop table of docs/splitting.md: finished `mcjax estimate` outputs, one
row per (output, planner), read back and verified (mcjax.load), each answer recomputed from
its rows as `mcjax report` does (a splitting estimate: its replicates replayed from the
stored running margins), next to plain Monte Carlo's count where a plain reference run is
given.

`python analysis/splitting_runs.py OUT [OUT ...] [--plain PLAIN_OUT] [--out FILE]`
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def _p(x) -> str:
    return "-" if x is None or not math.isfinite(float(x)) else f"{float(x):.3g}"


def rows_of(out: Path) -> list[dict]:
    """One record per result of an estimate output, recomputed from its rows."""
    from mcjax.estimation import (
        _Pt,
        fallback_from_rows,
        opts_of,
        plain_mc_episodes,
        prefix_check,
        replay_splitting,
        splitting_record,
        warnings_of,
    )
    from mcjax.io import load, read_manifest

    man = read_manifest(out)
    if man is None or man.get("kind") != "estimate" or man.get("status") != "complete":
        raise SystemExit(f"{out}: not a complete estimate output")
    df = load(out)
    est = man["estimate"]
    recs = []
    for r in est["results"]:
        rec = {"run": str(out), "event": r["event"], "planner": r["planner"],
               "score": (r.get("score") or {}).get("score"), "method": r.get("method"),
               "reason": r.get("auto_reason"), "wall_s": man.get("wall_s"),
               "workers": man.get("workers")}
        if r.get("method") == "splitting":
            x = replay_splitting(man, df, r)
            chk = prefix_check(df, r)
            full = splitting_record(x, _Pt(r), r["planner"], opts_of(man), None, chk,
                                    r.get("ce_warnings", []))
            rec.update(p=x.p, lo=x.lo, hi=x.hi, rel=x.rel_half_width, episodes=r["episodes"],
                       events=x.events, validated=full["estimate"]["validated"],
                       warnings=warnings_of(full, full["estimate"]["warnings"]),
                       roots=sum(y.roots for y in x.replicates) / len(x.replicates),
                       extinct=sum(y.extinct for y in x.replicates),
                       replicates=len(x.replicates), checked=chk, plain_n=None)
            if abs(x.p - r["estimate"]["p"]) > 1e-12 * max(1.0, x.p):
                raise SystemExit(f"{out}: the rows give p = {x.p}, the manifest "
                                 f"{r['estimate']['p']}")
        else:
            e = r["estimate"]
            if r.get("fallback") == "splitting":  # auto's plain MC: recomputed from the rows
                s = fallback_from_rows(man, df, r)
                if abs(s.p - e["p"]) > 1e-12 or abs(s.hi - e["hi"]) > 1e-12:
                    raise SystemExit(f"{out}: the rows give p = {s.p} [.., {s.hi}], the "
                                     f"manifest {e['p']} [.., {e['hi']}]")
            rec.update(p=e["p"], lo=e["lo"], hi=e["hi"], rel=e["rel_half_width"],
                       episodes=r["episodes"], events=e["failures"],
                       validated=not e["warnings"], warnings=warnings_of(r, e["warnings"]),
                       roots=None, extinct=None, replicates=None, checked=None,
                       plain_n=int(e["n"]))
        rec["plain_mc"] = plain_mc_episodes(rec["p"], rec["rel"]) if rec["p"] else math.inf
        recs.append(rec)
    return recs


def plain_reference(out: Path, event: str) -> dict:
    """Plain MC's count of ``event`` over a plain run's verified rows, with Wilson's 95 %
    interval."""
    from mcjax.io import load
    from mcjax.rare.event import parse_event

    df = load(out)
    k = int(parse_event(event, df.columns).evaluate(df).sum())
    n = len(df)
    z = 1.959963984540054
    c = (k + z * z / 2) / (n + z * z)
    h = z * math.sqrt(k * (n - k) / n + z * z / 4) / (n + z * z)
    return {"n": n, "k": k, "p": k / n, "lo": c - h, "hi": c + h}


def table(recs: list[dict], plain: dict | None = None) -> str:
    lines = ["| run | planner | event | score | method | episodes | p_hat [95 %] | ± | "
             "events seen | replicates (extinct) | roots a replicate | clones whose past "
             "differs | plain MC for that ± | ratio | wall | validated |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in recs:
        ratio = (r["plain_mc"] / r["episodes"]) if math.isfinite(r["plain_mc"]) else None
        rep = "-" if r["replicates"] is None else f"{r['replicates']} ({r['extinct']})"
        roots = "-" if r["roots"] is None else f"{r['roots']:.1f}"
        chk = "-" if r["checked"] is None else f"{r['checked'][1]} of {r['checked'][0]}"
        wall = "-" if r["wall_s"] is None else (f"{r['wall_s'] / 60:.1f} min on "
                                                f"{r['workers']} workers")
        why = "yes" if r["validated"] and not r["warnings"] else \
            "no: " + (r["warnings"][0] if r["warnings"] else "not validated")
        method = r["method"] + (" (auto)" if r["reason"] else "")
        lines.append(
            f"| `{Path(r['run']).name}` | {r['planner']} | `{r['event']}` | "
            f"`{r['score']}` | {method} | {r['episodes']:,} | {_p(r['p'])} [{_p(r['lo'])}, "
            f"{_p(r['hi'])}] | "
            + (f"{100 * r['rel']:.0f} %" if math.isfinite(r["rel"]) else "-")
            + f" | {r['events']} | {rep} | {roots} | {chk} | {_p(r['plain_mc'])} | "
            + (f"{ratio:.1f}x" if ratio else "-") + f" | {wall} | {why} |")
    if plain:
        lines += ["", f"Plain Monte Carlo reference (`{plain['run']}`): {plain['k']} events in "
                  f"{plain['n']:,} episodes, p = {plain['p']:.3g} [{plain['lo']:.3g}, "
                  f"{plain['hi']:.3g}] (Wilson)."]
    return "\n".join(lines) + "\n"


def answer(rec: dict) -> str:
    """What a user may say of one result: the interval when it is trusted, else the upper
    end plain MC's bound gives when no event was seen, else that it is not trusted."""
    if rec["p"] == 0 and rec["method"] == "plain" and rec["hi"] < 1:
        return (f"rarer than {_p(rec['hi'])} at 95 % (no event in {rec['plain_n']:,} plain "
                "episodes)")
    if rec["validated"] and not rec["warnings"]:
        return f"p = {_p(rec['p'])} [{_p(rec['lo'])}, {_p(rec['hi'])}]"
    return "not trusted: " + (rec["warnings"][0] if rec["warnings"] else "not validated")


def paired(out: Path) -> dict | None:
    """The pilot's common random numbers: the plain episodes every planner ran on the same
    inputs (the same digest), and in how many the event happened to both, to one only, to
    none. None when the output has fewer than two planners."""
    from mcjax.io import load, read_manifest
    from mcjax.rare.event import parse_event

    man = read_manifest(out)
    df = load(out)
    g = df[df["stage"] == "estimate"] if "stage" in df else df.iloc[0:0]
    names = list(dict.fromkeys(g["planner"])) if len(g) else []
    if len(names) != 2:
        return None
    ev = parse_event(man["estimate"]["options"]["event"], g.columns)
    a, b = (g[g["planner"] == n].set_index("z_sha") for n in names)
    common = a.index.intersection(b.index)
    ea = np.asarray(ev.evaluate(a.loc[common]), bool)
    eb = np.asarray(ev.evaluate(b.loc[common]), bool)
    return {"planners": names, "n": len(common), "both": int(np.sum(ea & eb)),
            "first": int(np.sum(ea & ~eb)), "second": int(np.sum(~ea & eb)),
            "none": int(np.sum(~ea & ~eb))}


def planners_section(outs: list[Path]) -> str:
    """The planner section: every planner of each output side by side, the answer a user may
    quote, and the pilot's paired outcomes on common random numbers."""
    lines = ["## The planners side by side", "",
             "Each output runs every planner on the same random inputs (common random "
             "numbers: the same pilot, the same first draws). The answer is the interval "
             "where it is trusted; where no event was seen in plain episodes, the bound "
             "Clopper-Pearson's interval gives.", "",
             "| run | event | planner | method | episodes | events seen | p_hat [95 %] | "
             "answer |", "|---|---|---|---|---|---|---|---|"]
    pairs = []
    for out in outs:
        for r in rows_of(out):
            lines.append(f"| `{Path(r['run']).name}` | `{r['event']}` | {r['planner']} | "
                         f"{r['method']} | {r['episodes']:,} | {r['events']} | "
                         f"{_p(r['p'])} [{_p(r['lo'])}, {_p(r['hi'])}] | {answer(r)} |")
        pr = paired(out)
        if pr:
            pairs.append((out, pr))
    if pairs:
        lines += ["", "The pilots' paired outcomes (the same inputs for both planners):", "",
                  "| run | paired episodes | event for both | only the first | only the "
                  "second | for neither |", "|---|---|---|---|---|---|"]
        for out, pr in pairs:
            a, b = pr["planners"]
            lines.append(f"| `{out.name}` ({a}, {b}) | {pr['n']:,} | {pr['both']} | "
                         f"{pr['first']} ({a}) | {pr['second']} ({b}) | {pr['none']:,} |")
    return "\n".join(lines) + "\n"


def header(outs: list[Path]) -> str:
    """The page's title, what made it, and each output's provenance."""
    from mcjax.io import read_manifest

    lines = ["# Splitting with the planner in the loop", "",
             "Generated by `make splitting-runs` (`analysis/splitting_runs.py`) from these "
             "`mcjax estimate` outputs, each read back and verified, every answer recomputed "
             "from its rows; nothing on this page is typed by hand.", ""]
    for out in outs:
        man = read_manifest(out)
        commit = str(man.get("git_commit") or "?")[:7]
        lines.append(f"- `{out.name}`: {man['sweep']['name']}, "
                     f"{man['counts']['rows']:,} rows, mcjax commit `{commit}`")
    return "\n".join(lines) + "\n\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("outs", nargs="+", type=Path)
    ap.add_argument("--plain", type=Path, default=None, help="a plain run of the same sweep")
    ap.add_argument("--planners", type=Path, nargs="*", default=[],
                    help="outputs with several planners, for the planner section")
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)
    recs = [x for o in a.outs for x in rows_of(o)]
    plain = None
    if a.plain is not None:
        plain = {"run": a.plain.name, **plain_reference(a.plain, recs[0]["event"])}
    text = header([*a.outs, *a.planners]) + table(recs, plain)
    if a.planners:
        text += "\n" + planners_section(a.planners)
    print(text, end="")
    if a.out is not None:
        a.out.write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
