"""The known-answer ladder of splitting along time (mcjax.rare.splitting, docs/design.md §6.7).

`python analysis/splitting_ladder.py [--repeats 200] [--scores committor level] [--targets P ...]
[--seed 1] [--out FILE]`

The case: a Gaussian random walk driven by an episode's inputs z f[T, d],

    x_t = sum_{u <= t} zeta_u / sqrt(T),  zeta_u = sum_j z_uj / sqrt(d)  (x_{T-1} ~ N(0, 1)),

event max_{t < T} x_t >= b. Its exact p comes from the transition density propagated on a
grid below b with the mass that crosses b absorbed (Simpson's rule, converged in the grid
spacing; the tests check the recursion against 1 - Phi(b)^T for independent steps and
against brute force at p ~ 1e-2). b is solved for p = 1e-3, 1e-5, 1e-7. Two running scores
of the same event: ``committor``, the distance to b in units of the rest of the walk's
spread (a proxy of the probability to cross from there), and ``level``, x_t itself, which
ignores the time left (an episode high at the last step has no future to split). Each
estimate is the shipped rule (SplittingOptions' defaults: N, k, replicates), repeated; the
script prints and writes the bias in standard errors of the repeats' mean, the 95 %
intervals' coverage, the c.o.v. of one estimate, its episodes and the gain over plain MC.
"""

from __future__ import annotations

import argparse
import functools
import math
import sys
import time
from pathlib import Path

import numpy as np
from scipy.optimize import brentq
from scipy.stats import norm

STEPS = 20                      # T
DIM = 1                         # d
STEP_SD = 1.0 / math.sqrt(STEPS)  # the walk's step: x_{T-1} ~ N(0, 1)
TARGETS = (1e-3, 1e-5, 1e-7)


def walk(z: np.ndarray) -> np.ndarray:
    """The random walk x f[n, T] of inputs z f[n, T, d]: x_t = STEP_SD sum_{u <= t} zeta_u,
    zeta_u = sum_j z_uj / sqrt(d)."""
    return np.cumsum(z.sum(axis=2), axis=1) * (STEP_SD / math.sqrt(z.shape[2]))


def level_score(z: np.ndarray) -> np.ndarray:
    """s_t = x_t: the running level itself (threshold b)."""
    return walk(z)


def committor_score(b: float):
    """s_t = (x_t - b) / (STEP_SD sqrt(T - t)) (threshold 0): the distance to b in units
    of the spread of the walk's rest, a monotone proxy of the committor; s_t >= 0 iff
    x_t >= b, so the event is the same."""
    def scores(z: np.ndarray) -> np.ndarray:
        t = np.arange(z.shape[1])
        return (walk(z) - b) / (STEP_SD * np.sqrt(z.shape[1] - t))
    return scores


SCORES = {"committor": (committor_score, 0.0), "level": (lambda b: level_score, None),
          "level-scaled": (lambda b: level_score, None)}
# the scores run with the time scaling of mcjax.rare.splitting (mcjax estimate's default)
SCALED = {"level-scaled"}


def exact_p(b: float, a: float = 1.0, c: float = STEP_SD, c0: float | None = None,
            steps: int = STEPS, h: float = 0.005, low: float = -9.0) -> float:
    """P(max_{t < steps} x_t >= b) for x_0 = c0 zeta_0, x_t = a x_{t-1} + c zeta_t (c0 = c
    unless given; a = 1 the walk above, a < 1 with c0 = 1 and c = sqrt(1 - a^2) a
    stationary AR(1)), by the absorbed recursion on a grid of spacing about h on [low, b]
    (Simpson weights): f_0 the N(0, c0^2) density, f_t(y) = int_{x < b} f_{t-1}(x) phi((y -
    a x) / c) / c dx, and the mass that crosses at step t, int f_{t-1}(x) Phi_bar((b - a x)
    / c) dx."""
    c0 = c if c0 is None else c0
    m = int(math.ceil((b - low) / h / 2)) * 2 + 1           # odd: Simpson
    x = np.linspace(low, b, m)
    dx = x[1] - x[0]
    w = np.full(m, 2.0)
    w[1::2] = 4.0
    w[0] = w[-1] = 1.0
    w *= dx / 3.0
    f = norm.pdf(x / c0) / c0
    p = float(norm.sf(b / c0))
    if steps > 1:
        kern = norm.pdf((x[:, None] - a * x[None, :]) / c) / c * w[None, :]   # [y, x]
        cross = norm.sf((b - a * x) / c) * w
        for _ in range(1, steps):
            p += float(cross @ f)
            f = kern @ f
    return p


@functools.cache
def threshold_for(p: float, steps: int = STEPS) -> float:
    """The walk's b with exact_p(b) = p."""
    return brentq(lambda b: math.log(exact_p(b, steps=steps, h=0.01)) - math.log(p), 0.5,
                  7.0, xtol=1e-9)


def ladder(repeats: int, score: str = "committor", targets=TARGETS, chunk: int = 100,
           seed: int = 1, say=None, base=None) -> list[dict]:
    """Each target p: `repeats` estimates by the shipped rule (SplittingOptions' defaults),
    each from its own replicates (the estimates run in lockstep, `chunk` at a time, each
    replicate with its own stream), and against the exact p: the mean's bias in standard
    errors, the 95 % intervals' coverage, the c.o.v. of one estimate, the episodes of one
    estimate and the gain over plain MC at equal variance, (1 - p) / (p cov^2 episodes)."""
    from mcjax.rare.splitting import SplittingOptions, result_of, splitting

    base = base or SplittingOptions()
    make, thr = SCORES[score]
    rows = []
    for ti, p in enumerate(targets):
        b = threshold_for(p)
        t0 = time.monotonic()
        est, cover, episodes, reached, prefix = [], 0, [], 0, []
        valid, cover_valid = 0, 0
        step = 1 if score in SCALED else chunk  # a scaled estimate has its own pilot
        for c0 in range(0, repeats, step):
            nc = min(step, repeats - c0)
            r = base.replicates
            opts = SplittingOptions(n=base.n, k=base.k, replicates=r * nc,
                                    budget=base.budget // r * r * nc + base.n,
                                    seed=seed * 1_000_003 + ti * 10_007 + c0,
                                    time_scaled=score in SCALED)
            res = splitting(make(b), (STEPS, DIM), b if thr is None else thr, opts)
            reps = res.replicates
            for j in range(nc):
                group = reps[j * r:(j + 1) * r]
                # the shipped rule: splitting's own result for a scaled estimate (its
                # pilot's), the replicates' combined otherwise
                one = res if nc == 1 and score in SCALED else result_of(
                    list(group), b if thr is None else thr)
                q, lo, hi = one.p, one.lo, one.hi
                est.append(q)
                cover += lo <= p <= hi
                valid += one.validated
                cover_valid += one.validated and lo <= p <= hi
                episodes.append(sum(g.episodes for g in group)
                                + (res.diagnostics.get("pilot", 0) if nc == 1 else 0))
                for g in group:
                    prefix.append(g.branch[g.iteration > 0] + 1)
                reached += all(g.reached for g in group)
        est = np.asarray(est)
        se = est.std(ddof=1) / math.sqrt(len(est))
        n_ep = float(np.mean(episodes))
        cov = float(est.std(ddof=1) / p)
        rows.append({"score": score, "p": p, "b": b, "repeats": len(est),
                     "mean_ratio": float(est.mean() / p),
                     "bias_se": float((est.mean() - p) / se), "coverage": cover / len(est),
                     "cov": cov, "episodes": n_ep,
                     "gain": (1 - p) / (p * cov ** 2 * n_ep) if cov > 0 else math.inf,
                     "reached": reached / len(est),
                     "validated": valid / len(est),
                     "coverage_validated": cover_valid / valid if valid else math.nan,
                     "replayed": float(np.concatenate(prefix).mean() / STEPS),
                     "seconds": time.monotonic() - t0})
        if say is not None:
            say(rows[-1])
    return rows


def fragment(rows: list[dict], seed: int = 1) -> str:
    """The markdown table of ladder rows."""
    from mcjax.rare.splitting import SplittingOptions

    o = SplittingOptions()
    lines = [f"Gaussian random walk, T = {STEPS} steps, d = {DIM}, x_(T-1) ~ N(0, 1); "
             f"N = {o.n}, k = {o.k}, {o.replicates} replicates an estimate (the defaults); seed "
             f"{seed}; `python analysis/splitting_ladder.py --repeats {rows[0]['repeats']}`.",
             "", "| score | p | b | repeats | mean p_hat / p | bias (s.e.) | 95 % coverage | "
             "marked validated | their coverage | c.o.v. of p_hat | episodes | "
             "gain vs plain MC | prefix share | s |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['score']} | {r['p']:.0e} | {r['b']:.4f} | {r['repeats']} | "
                     f"{r['mean_ratio']:.3f} | {r['bias_se']:+.2f} | "
                     f"{100 * r['coverage']:.1f} % | {100 * r['validated']:.0f} % | "
                     + (f"{100 * r['coverage_validated']:.1f} %" if r['validated'] else "-")
                     + f" | {r['cov']:.3f} | "
                     f"{r['episodes']:.0f} | {r['gain']:.0f} | {r['replayed']:.2f} | "
                     f"{r['seconds']:.0f} |")
    lines += ["", "bias: (mean - p) / s.e. of the mean of the repeats; coverage: the share of "
              "the repeats' 95 % intervals that hold p; marked validated: the share of estimates "
              "the shipped rule does not mark 'not validated' (mcjax.rare.splitting.result_of: "
              "at least 4 replicates, none extinct or ended by the budget, final populations "
              "from at least MIN_ROOTS first draws on average), and the coverage among them; "
              "gain: (1 - p) / (p c.o.v.^2 "
              "episodes), plain MC's episodes for the same variance over the episodes used; "
              "prefix share: a clone's steps up to its branch step, which a replay of the "
              "prefix runs again, over T (mean over clones)."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=200)
    ap.add_argument("--scores", nargs="+", choices=sorted(SCORES),
                    default=["committor", "level", "level-scaled"])
    ap.add_argument("--targets", nargs="+", type=float, default=list(TARGETS))
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", type=Path, default=None,
                    help="write the markdown fragment here (and a .csv beside it)")
    a = ap.parse_args(argv)
    if a.repeats < 2:
        print(f"--repeats must be at least 2, got {a.repeats}", file=sys.stderr)
        return 2
    bad = [t for t in a.targets if not 1e-12 < t < 0.5]
    if bad:
        print(f"--targets must be probabilities in (1e-12, 0.5), got {bad[0]}", file=sys.stderr)
        return 2
    rows = []
    for score in a.scores:
        rows += ladder(a.repeats, score, targets=a.targets, seed=a.seed,
                       say=lambda r: print(r, file=sys.stderr, flush=True))
    text = fragment(rows, a.seed)
    print(text, end="")
    if a.out is not None:
        a.out.write_text(text)
        keys = list(rows[0])
        csv = [",".join(keys)] + [",".join(v if isinstance(v, str) else f"{v:.6g}"
                                           for v in (r[k] for k in keys)) for r in rows]
        a.out.with_suffix(".csv").write_text("\n".join(csv) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
