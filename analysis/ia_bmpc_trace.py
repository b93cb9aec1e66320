"""Why IA-BMPC's relaxation levels are infeasible, step by step (docs/design.md §2.7, §3.6):
`python analysis/ia_bmpc_trace.py [--scenario vb|default] [--episode I] [--set KEY=VALUE ...]
[--steps failed|all] [--csv FILE] [--ahead]`.

Runs one closed-loop episode of IA-BMPC and records every solver call of every step. At each
step whose level 0 (every keep-out and terminal order hard) had no solution, it re-solves
level 0 and level 1 (the less likely modes relaxed) of that step's NLP, from the start the
cycle used, once with one constraint family removed at a time:

- ``keepout:sv{s}_{mode}``: the dual keep-out rows of one mode branch; ``keepout``: all;
- ``order``: the terminal speed order of every branch;
- ``margins``: the SV-mode boxes without the acceleration margins (``branch.accel_margin_mps2``);
- ``fallback``: the lane-1 braking branch (its lane-1 rows and its stop before the lane end);
  ``fallback_stop``: only its stop;
- ``lane_end``: the lane-end corner of every branch;
- ``comfort``: the bound a >= a_min and its emergency floor.

A family whose removal gives a solution is one that made the level infeasible. It also
reads IPOPT's constraint violations at the point the failed level 0 returned, grouped by
family, and prints one table row per step and level. A removal that fails from the cycle's
start is tried once more from the braking plan's guess; "ok*" marks one that needed it.

``--ahead`` asks instead, at every step before the merge while the EV is ahead of SV 0,
whether that step's level 0 has a plan in which every SV-0 branch ends past its mode's box
(:func:`trace_ahead`), what it costs next to the plan taken, and, where there is none,
which single family's removal gives one: what forbids merging ahead.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

import mcjax.planners.nmpc as nmpc_mod
from mcjax.config import Config, ConfigError, config_keys, parse_override
from mcjax.episode import run_episode
from mcjax.planners.branch import MODES, BranchPlanner, branch_names
from mcjax.traffic.phase import episode_slice, traffic_batch

VB_X0 = (815.0, 772.5)  # Section V-B / Table II row 2


@dataclass
class Call:
    level: int
    args: dict
    success: bool
    status: str
    iterations: int
    wall_s: float
    sol: dict | None


@dataclass
class Step:
    k: int
    x0: np.ndarray
    prob: tuple | None = None
    calls: list[Call] = field(default_factory=list)


class Recorder:
    """Every nlpsol call of the branch NMPC, grouped by planner step: ``call_solver`` of
    :mod:`mcjax.planners.nmpc` wrapped while the episode runs."""

    def __init__(self, planner: BranchPlanner):
        self.planner, self.steps = planner, []
        self._call = nmpc_mod.call_solver
        inner_plan = planner.plan
        self._level = 0

        def plan(obs):
            self.steps.append(Step(int(obs.k), np.asarray(obs.ev, float).copy()))
            self._level = 0
            return inner_plan(obs)

        def cycle(x0, prob):
            self.steps[-1].prob = prob
            return type(planner.nmpc)._cycle(planner.nmpc, x0, prob)

        planner.plan = plan
        planner.nmpc._cycle = cycle

    def call_solver(self, solver, args):
        sol, st, wall = self._call(solver, args)
        if solver is self.planner.nmpc.solver and self.steps:
            keep = None if sol is None else {k: np.asarray(v).ravel() for k, v in sol.items()}
            self.steps[-1].calls.append(Call(
                self._level, dict(args), bool(st.get("success", False)),
                str(st.get("return_status", "")), int(st.get("iter_count", -1)), wall, keep))
            self._level += 1
        return sol, st, wall

    def __enter__(self):
        nmpc_mod.call_solver = self.call_solver
        return self

    def __exit__(self, *exc):
        nmpc_mod.call_solver = self._call


def families(nm) -> dict[str, np.ndarray]:
    """Row indices of every removable family (bool masks over the NLP's rows)."""
    fam = np.array([f for f, _ in nm.row_family])
    br = np.array([str(b) for _, b in nm.row_family])
    names = branch_names(nm.n_svs)
    out = {f"keepout:{names[b]}": (fam == "keepout") & (br == str(b))
           for b in range(nm.n_branches)}
    out["keepout"] = fam == "keepout"
    out["order"] = fam == "order"
    out["fallback"] = np.isin(fam, ["fallback_lane1", "fallback_stop"])
    out["fallback_stop"] = fam == "fallback_stop"
    out["lane_end"] = fam == "lane_end"
    out["comfort"] = fam == "comfort"
    return out


def without(nm, args: dict, prob, family: str, rows: dict[str, np.ndarray]) -> dict:
    """The solver arguments of one level with ``family`` removed."""
    a = {k: (np.array(v, float).copy() if k in ("p", "lbx", "ubx", "lbg", "ubg") else v)
         for k, v in args.items()}
    if family == "margins":
        n, nb = nm.np_, nm.n_branches
        boxes = np.asarray(prob[1], float).reshape(nb, n, 2)
        centre = boxes.mean(axis=-1, keepdims=True)
        length = nm.cfg.vehicle.length_m
        plain = np.concatenate([centre - length, centre + length], axis=-1)
        off = 6 + 2 * nb
        a["p"][off:off + 2 * nb * n] = plain.reshape(-1)
        return a
    mask = rows[family]
    a["lbg"][mask], a["ubg"][mask] = -np.inf, np.inf
    if family == "comfort":
        x_all = np.concatenate([nm.layout[("x", b)] for b in [*range(nm.n_branches), "fb"]])
        a["lbx"][x_all[:, 4]] = -np.inf
        sa = np.concatenate([nm.layout[("sa", b)] for b in [*range(nm.n_branches), "fb"]])
        a["ubx"][sa] = np.inf
    return a


def violations(nm, call: Call, top: int = 3) -> str:
    """The largest constraint violations at the point a failed solve returned, by family
    and branch (bounds of the variables included as ``bounds``)."""
    if call.sol is None:
        return "no point"
    g, x = call.sol["g"], call.sol["x"]
    a = call.args
    vg = np.maximum(np.maximum(a["lbg"] - g, g - a["ubg"]), 0.0)
    vx = np.maximum(np.maximum(a["lbx"] - x, x - a["ubx"]), 0.0)
    names = branch_names(nm.n_svs)
    agg: dict[str, float] = {}
    for (f, b), v in zip(nm.row_family, vg, strict=True):
        key = f"{f}:{names[b]}" if isinstance(b, (int, np.integer)) else f"{f}:{b}"
        agg[key] = max(agg.get(key, 0.0), float(v))
    if vx.size:
        agg["bounds"] = float(vx.max())
    worst = sorted(((v, k) for k, v in agg.items() if v > 1e-6), reverse=True)[:top]
    return ", ".join(f"{k}={v:.3g}" for v, k in worst) or "none > 1e-6"


def feasible(nm, args: dict, prob) -> str:
    """'ok' if the level solves from the cycle's start, 'ok*' from the braking guess only,
    else IPOPT's status."""
    sol, st, _ = nmpc_mod.call_solver(nm.solver, args)
    if st.get("success", False):
        return "ok"
    guess = {k: v for k, v in args.items() if k not in ("x0", "lam_x0", "lam_g0")}
    sol, st2, _ = nmpc_mod.call_solver(nm.solver, {**guess, "x0": nm._braking(args["p"][:5],
                                                                              prob)})
    if st2.get("success", False):
        return "ok*"
    return str(st.get("return_status", "?"))


def short(status: str) -> str:
    return {"Infeasible_Problem_Detected": "infeas",
            "Maximum_Iterations_Exceeded": "max_iter",
            "Restoration_Failed": "resto_fail"}.get(status, status[:12])


FAMILY_ORDER = ("keepout", "order", "margins", "fallback", "fallback_stop", "lane_end",
                "comfort")


def _whole_tree(cfg: Config) -> Config:
    """The recorder and the re-solves read the whole tree's NLP (its solver, its layout):
    every step solved on it, not on the smaller NLP of its distinct branches
    (``branch.merge_modes``, the same plans)."""
    return cfg.replace(**{"branch.merge_modes": False})


def trace_episode(cfg: Config, episode: int, which: str = "failed") -> tuple[pd.DataFrame,
                                                                          pd.DataFrame]:
    """(table of removals per step and level, the episode's trace)."""
    tr = episode_slice(traffic_batch(cfg, [episode]), 0)
    planner = BranchPlanner(_whole_tree(cfg), cfg.scenario.n_svs)
    with Recorder(planner) as rec:
        res = run_episode(cfg, "ia-bmpc", tr, planner, trace=True)
    nm = planner.nmpc
    rows = families(nm)
    fams = [*FAMILY_ORDER[:1], *[f"keepout:{n}" for n in branch_names(nm.n_svs)],
            *FAMILY_ORDER[1:]]
    trace = res.trace
    out = []
    for st in rec.steps:
        main = st.calls
        if not main or st.prob is None:
            continue
        failed0 = not main[0].success
        if which == "failed" and not failed0:
            continue
        t = trace.iloc[st.k]
        hard = np.asarray(st.prob[4], bool)
        likely = ",".join(n for n, h in zip(branch_names(nm.n_svs), hard, strict=True) if h)
        for call in main[:2]:
            rec_row = {"k": st.k, "level": call.level, "ev_x": st.x0[0], "ev_y": st.x0[1],
                       "ev_v": st.x0[3], "gap_sv0_m": st.x0[0] - float(t["sv0_x"]),
                       "fb": bool(st.prob[5]),
                       "order": ",".join(n for n, o in zip(branch_names(nm.n_svs),
                                                           st.prob[6], strict=True) if o),
                       "hard": likely, "status": short(call.status),
                       "iter": call.iterations, "wall_ms": 1e3 * call.wall_s,
                       "solved_level": t["relax_level"]}
            if not call.success:
                rec_row["violated"] = violations(nm, call)
                for f in fams:
                    rec_row[f] = short(feasible(nm, without(nm, call.args, st.prob, f, rows),
                                                st.prob))
            out.append(rec_row)
    return pd.DataFrame(out), trace


def ahead_args(nm, args: dict, prob, sv: int = 0) -> dict:
    """The solver arguments of a level with every branch of SV ``sv`` made to end ahead of
    its mode's box: the last predicted x of branch (sv, m) at least d_min past the box's
    front at step Np (a bound on that variable), the terminal speed order on in those
    branches. Every other constraint as in ``args``: a plan that merges ahead of SV ``sv``
    whichever mode it drives in."""
    a = {k: (np.array(v, float).copy() if k in ("p", "lbx", "ubx", "lbg", "ubg") else v)
         for k, v in args.items()}
    n, nb = nm.np_, nm.n_branches
    x0 = float(a["p"][0])
    boxes = np.asarray(prob[1], float).reshape(nb, n, 2)
    order_at = 6 + 2 * nb + 2 * nb * n  # p = [x0(5), v_nom, cw, pen, boxes, order, ...]
    for m in range(3):
        b = 3 * sv + m
        a["lbx"][nm.layout[("x", b)][n - 1][0]] = boxes[b, -1, 1] + nm.cfg.nmpc.d_min_m - x0
        a["p"][order_at + b] = 1.0
    return a


def solve_ahead(nm, args: dict, prob) -> tuple[str, float]:
    """(status, cost) of :func:`ahead_args`, from the cycle's start and then the braking
    guess ('ok' / 'ok*' as :func:`feasible`); cost NaN when it has no solution."""
    for mark, a in (("ok", args), ("ok*", {**{k: v for k, v in args.items()
                                             if k not in ("x0", "lam_x0", "lam_g0")},
                                          "x0": nm._braking(args["p"][:5], prob)})):
        sol, st, _ = nmpc_mod.call_solver(nm.solver, a)
        if st.get("success", False):
            return mark, float(np.asarray(sol["f"]).ravel()[0])
    return short(str(st.get("return_status", "?"))), float("nan")


def trace_ahead(cfg: Config, episode: int, removals: bool | str = True) -> pd.DataFrame:
    """Per step of one IA-BMPC episode while the EV is ahead of SV 0 and before it merges
    (y below the commit height + 1 m): the level solved, the cost of the plan taken (level
    0 only), and whether the same step's level 0 has a plan that ends ahead of SV 0 in
    every mode (:func:`ahead_args`) and at what cost. Where it has none, ``removals``
    re-solves it with one constraint family removed at a time: a family whose removal
    makes merging ahead feasible is one that forbids it (``"first"``: at the first such
    step only)."""
    tr = episode_slice(traffic_batch(cfg, [episode]), 0)
    planner = BranchPlanner(_whole_tree(cfg), cfg.scenario.n_svs)
    with Recorder(planner) as rec:
        res = run_episode(cfg, "ia-bmpc", tr, planner, trace=True)
    nm, trace = planner.nmpc, res.trace
    rows = families(nm)
    fams = ["keepout", *[f"keepout:{n}" for n in branch_names(nm.n_svs)],
            *FAMILY_ORDER[1:]]
    out = []
    for st in rec.steps:
        if not st.calls or st.prob is None:
            continue
        t = trace.iloc[st.k]
        gap = float(st.x0[0] - t["sv0_x"])
        if gap <= 0 or st.x0[1] > cfg.branch.fallback_commit_y_m + 1.0:
            continue
        first = st.calls[0]
        chosen = (float(np.asarray(first.sol["f"]).ravel()[0])
                  if first.success and first.sol is not None else float("nan"))
        a = ahead_args(nm, first.args, st.prob)
        status, cost = solve_ahead(nm, a, st.prob)
        row = {"k": st.k, "ev_x": st.x0[0], "ev_y": st.x0[1], "ev_v": st.x0[3],
               "gap_sv0_m": gap, "sv0_v": float(t["sv0_v"]),
               "level": t["relax_level"], "cost": chosen, "ahead": status,
               "ahead_cost": cost, "forbidden_by": ""}
        searched = any(r["forbidden_by"] for r in out)
        if removals and np.isnan(cost) and not (removals == "first" and searched):
            ok = [f for f in fams
                  if solve_ahead(nm, without(nm, a, st.prob, f, rows), st.prob)[0]
                  in ("ok", "ok*")]
            row["forbidden_by"] = ",".join(ok) if ok else "(no single family)"
        out.append(row)
    return pd.DataFrame(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", choices=["vb", "default"], default="vb")
    ap.add_argument("--episode", type=int, default=0)
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--steps", choices=["failed", "all"], default="failed")
    ap.add_argument("--csv", default=None, help="also write the table here")
    ap.add_argument("--ahead", action="store_true",
                    help="instead: per step before the merge, could the EV merge ahead of "
                         "SV 0 in every mode, at what cost, and what forbids it")
    a = ap.parse_args(argv)
    try:
        over = dict(parse_override(s) for s in a.sets)
        for key in over:
            if key not in config_keys():
                raise ConfigError(f"--set {key}: not a configuration key")
        if a.scenario == "vb":
            over.setdefault("scenario.sv_x0_m", list(VB_X0))
        cfg = Config().replace(**over)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if a.episode < 0:
        print(f"error: --episode {a.episode}: must be >= 0", file=sys.stderr)
        return 2
    if a.ahead:
        table = trace_ahead(cfg, a.episode, removals="first")
        pd.set_option("display.width", 250)
        print(f"episode {a.episode} ({a.scenario}): merging ahead of SV 0 in every mode")
        print(table.to_string(index=False, float_format=lambda v: f"{v:.2f}"))
        if a.csv:
            table.to_csv(a.csv, index=False)
            print(f"wrote {a.csv}")
        return 0
    table, trace = trace_episode(cfg, a.episode, a.steps)
    pd.set_option("display.width", 250)
    pd.set_option("display.max_columns", 60)
    pd.set_option("display.max_colwidth", 80)
    m = trace.iloc[:-1]
    print(f"episode {a.episode} ({a.scenario}): levels solved per step "
          f"{m['relax_level'].fillna(-1).astype(int).tolist()}")
    if table.empty:
        print("no step needed more than level 0")
    else:
        fam = [c for c in table.columns if c.startswith(FAMILY_ORDER)]
        base = [c for c in table.columns if c not in fam and c != "violated"]
        print(table[base].to_string(index=False, float_format=lambda v: f"{v:.2f}"))
        print("\nre-solved with one family removed (ok: that level is then feasible):")
        print(table[["k", "level", *fam]].dropna(subset=[fam[0]]).to_string(index=False))
        print("\nlargest violations at the point the failed solve returned:")
        for _, r in table.dropna(subset=["violated"]).iterrows():
            print(f"  k={r['k']} level {r['level']}: {r['violated']}")
        if a.csv:
            table.to_csv(a.csv, index=False)
            print(f"wrote {a.csv}")
    print(f"modes: {', '.join(MODES)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
