"""Adaptive multilevel splitting along an episode's time (AMS; Cérou & Guyader 2007, Stoch.
Anal. Appl. 25(2); the tie rule of Bréhier, Gazeau, Goudenège, Lelièvre & Rousset 2016, Ann.
Appl. Probab. 26(6)). docs/design.md §6.7 says why and how it is validated.

An episode's inputs are z f[T, d] ~ N(0, I), one row per step; its running score
s f[T] (``scores(z f[n, T, d]) -> s f[n, T]``, a plain callable, never traced) has s_t a
function of z[0..t] only (the episode so far), higher = closer to failure. The event is
max_t s_t >= threshold. NaN scores count as -inf (never past any level).

One replicate, population N, kill count k (an int, or a fraction of N):

    L_i = the k-th smallest of the N max scores                                   (A1)
    if L_i >= threshold: stop (reached)
    kill every episode with max score <= L_i (ties killed together): K_i >= k       (A2)
    if K_i == N: stop (extinct, p = 0)
    each killed one is replaced by a clone of a survivor chosen uniformly; with
    t* = min{t : s_t > L_i} of that parent, the clone keeps z[0..t*] and draws fresh
    N(0, 1) inputs at t > t*                                                       (A3)

    p_hat = prod_i (1 - K_i / N) * (share of the final N in the event)             (A4)

(A4) is unbiased for any N >= 2 and k once ties are killed together (Bréhier et al. 2016,
Thm. 4.1); killing exactly k among ties is biased. t* is a stopping time of the inputs'
filtration, so keeping z[0..t*] and redrawing the rest samples the law given the episode up
to t*, and every clone's max score exceeds L_i (its s_{t*} is its parent's).

Time scaling (``time_scaled``; ``mcjax estimate``'s default): before the replicates, a
pilot of N episodes of a stream of its own gives, for each step t, q_t = the standard
deviation of max_{u >= t} s_u - s_t over its episodes, how much the score still rises from
t on (P1);
the replicates then run on the scaled score (s_t - threshold) / q_t with threshold 0 (P2),
the same event (q_t > 0), and a level passed late, when little can still happen, counts
less. q is fixed before any replicate, so it is a score like any other for them: (A4)
stays unbiased. On a random walk it turns the level itself into the distance to b in
units of the rest of the walk's spread, the score that knows the time left.

Interval: R independent replicates (each its own random stream, seeded by (seed, r), so a
replicate's outcome does not depend on how many run), p = their mean and the 95 % interval
Cox's for a log-normal mean when every p_r > 0 (:func:`combine_replicates`), else
mean +- t_{R-1, 0.975} sd(p_r) / sqrt(R) (ddof 1), clipped to [0, 1]. Only R >= 4 is the
rule the known-answer ladder validates (``analysis/splitting_ladder.py``); with fewer the
result says ``validated = False`` and a warning says why. The budget is split evenly
between the replicates; a replicate whose share ends before the threshold keeps (A4) at
that point and marks the result not validated.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["SplittingOptions", "Replicate", "SplittingResult", "splitting",
           "combine_replicates", "result_of", "short_of_budget", "MIN_REPLICATES",
           "MIN_ROOTS", "PROJECT_AFTER"]

# the fewest replicates whose Student-t interval the ladder validates
MIN_REPLICATES = 4
# the fewest distinct first draws, on average over the replicates, that their final
# populations descend from for the interval to be the validated rule: on the ladder the
# score that knows the time left gives 5-7 of 100 and covers; the one that ignores it
# gives about 2 (fewer than 3 in 98 % of its estimates) and covers 83-90 % at 1e-5
MIN_ROOTS = 3.0
# a replicate's levels are projected only after this many finite ones (abort_short)
PROJECT_AFTER = 10

Scores = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True, kw_only=True)
class SplittingOptions:
    """n: population N of a replicate; k: kill at least k a iteration, an int count or a
    fraction of n in (0, 1) (rounded, at least 1); replicates: independent replicates R;
    budget: episodes in all, split evenly between the replicates; seed: the random streams;
    time_scaled: the score is first scaled by how much it still rises from each step on, as
    a pilot of n episodes of its own stream shows (:func:`time_scale`); abort_invalid: stop
    every replicate as soon as the interval can no longer be the validated rule (a replicate
    extinct, or the populations descending from fewer than MIN_ROOTS first draws on average,
    which only falls), so that a caller can spend the rest of its budget otherwise;
    abort_short: stop every replicate too as soon as one of them, at the mean rate its levels
    have risen so far, would need more episodes to reach the threshold than its share has
    left (:func:`short_of_budget`), a replicate the budget would end below the threshold.
    """

    n: int = 100
    k: int | float = 0.1
    replicates: int = 8
    budget: int = 1_000_000
    seed: int = 0
    time_scaled: bool = False
    abort_invalid: bool = False
    abort_short: bool = False

    def __post_init__(self):
        if not isinstance(self.n, int) or isinstance(self.n, bool) or self.n < 2:
            raise ValueError(f"SplittingOptions.n must be an int >= 2, got {self.n!r}")
        k = self.k
        if isinstance(k, bool) or not isinstance(k, (int, float)):
            raise ValueError(f"SplittingOptions.k must be an int or a fraction, got {k!r}")
        if isinstance(k, float) and not 0.0 < k < 1.0:
            raise ValueError(f"SplittingOptions.k as a fraction must be in (0, 1), got {k!r}")
        if not 1 <= self.kill <= self.n - 1:
            raise ValueError(f"SplittingOptions.k must kill between 1 and n - 1 = "
                             f"{self.n - 1} episodes, got {k!r}")
        if not isinstance(self.replicates, int) or isinstance(self.replicates, bool) \
                or self.replicates < 1:
            raise ValueError(f"SplittingOptions.replicates must be a positive int, got "
                             f"{self.replicates!r}")
        if not isinstance(self.budget, int) or isinstance(self.budget, bool) \
                or self.budget < self.n * self.replicates:
            raise ValueError(f"SplittingOptions.budget must be an int >= n * replicates = "
                             f"{self.n * self.replicates}, got {self.budget!r}")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or self.seed < 0:
            raise ValueError(f"SplittingOptions.seed must be a non-negative int, got "
                             f"{self.seed!r}")

    @property
    def kill(self) -> int:
        """k as a count: the level is the kill-th smallest max score (A1)."""
        if isinstance(self.k, float):
            return max(1, round(self.k * self.n))
        return int(self.k)


@dataclass(frozen=True)
class Replicate:
    """One replicate: its p (A4), how it ended (``reached``, ``extinct`` or
    ``budget_ended``), the iterations' levels L_i and kill counts K_i, its episodes and the
    events among them, the distinct roots of its final population, and the genealogy of its
    episodes, numbered in the order they were evaluated (0..N-1 the first draws):
    parent int[E] (-1 for a first draw), branch int[E] (t* of (A3), -1 for a first draw),
    iteration int[E] (0 for a first draw, i for a clone made at iteration i >= 1), root
    int[E] (the first draw it descends from)."""

    p: float
    reached: bool
    extinct: bool
    budget_ended: bool
    levels: tuple[float, ...]
    killed: tuple[int, ...]
    episodes: int
    events: int
    roots: int
    parent: np.ndarray = field(repr=False)
    branch: np.ndarray = field(repr=False)
    iteration: np.ndarray = field(repr=False)
    root: np.ndarray = field(repr=False)
    final: np.ndarray = field(repr=False)  # episode numbers of the final population
    aborted: bool = False
    abort_cause: str = ""   # why abort_invalid or abort_short stopped it

    @property
    def iterations(self) -> int:
        return len(self.killed)

    def to_dict(self) -> dict[str, Any]:
        return {"p": self.p, "reached": self.reached, "extinct": self.extinct,
                "budget_ended": self.budget_ended, "aborted": self.aborted,
                "abort_cause": self.abort_cause,
                "levels": list(self.levels),
                "killed": list(self.killed), "episodes": self.episodes,
                "events": self.events, "roots": self.roots}


@dataclass(frozen=True)
class SplittingResult:
    """p, its 95 % interval and relative half-width, whether that interval is the validated
    rule, the episodes used and the events seen among them, the method, whether every
    replicate reached the threshold, one-line warnings, the diagnostics and the
    replicates."""

    p: float
    lo: float
    hi: float
    rel_half_width: float
    validated: bool
    episodes: int
    events: int
    reached: bool
    warnings: tuple[str, ...]
    diagnostics: dict[str, Any]
    replicates: tuple[Replicate, ...] = field(repr=False)
    method: str = "splitting"

    def to_dict(self) -> dict[str, Any]:
        return {"method": self.method, "p": self.p, "lo": self.lo, "hi": self.hi,
                "rel_half_width": self.rel_half_width, "validated": self.validated,
                "episodes": self.episodes, "events": self.events, "reached": self.reached,
                "warnings": list(self.warnings), "diagnostics": self.diagnostics,
                "replicates": [r.to_dict() for r in self.replicates]}


def combine_replicates(ps) -> tuple[float, float, float, bool]:
    """(p, lo, hi, validated) of independent replicates' estimates ps f[R]: p their mean
    (unbiased); the interval Cox's for the mean of a log-normal sample when every p_r > 0,
    exp(m + s^2 / 2 -+ t_{R-1, 0.975} sqrt(s^2 / R + s^4 / (2 (R - 1)))) with m, s^2 the mean
    and variance (ddof 1) of log p_r (a replicate's p is a product of many factors, skewed
    to the right: the plain Student-t interval covers too rarely there, e.g. 87.5 % at 1e-5
    on the ladder's time-scaled level), widened to hold p; otherwise mean +- t_{R-1, 0.975}
    sd / sqrt(R) (ddof 1); clipped to [0, 1]. validated iff R >= MIN_REPLICATES. R = 1 has
    no spread: (p, 0, 1, False)."""
    from scipy.stats import t as student

    ps = np.asarray(ps, np.float64)
    r = len(ps)
    if r == 0:
        raise ValueError("combine_replicates: no replicate")
    p = float(ps.mean())
    if r == 1:
        return p, 0.0, 1.0, False
    tq = float(student.ppf(0.975, r - 1))
    if (ps > 0).all():
        lg = np.log(ps)
        m, s2 = float(lg.mean()), float(lg.var(ddof=1))
        se = math.sqrt(s2 / r + s2 * s2 / (2 * (r - 1)))
        lo, hi = math.exp(m + s2 / 2 - tq * se), math.exp(m + s2 / 2 + tq * se)
        return p, max(0.0, min(lo, p)), min(1.0, max(hi, p)), r >= MIN_REPLICATES
    half = tq * float(ps.std(ddof=1)) / math.sqrt(r)
    return p, max(0.0, p - half), min(1.0, p + half), r >= MIN_REPLICATES


def _call(scores: Scores, z: np.ndarray) -> np.ndarray:
    s = np.asarray(scores(z), np.float64)
    if s.shape != z.shape[:2]:
        raise ValueError(f"splitting: scores(z) must have shape (n, T) = {z.shape[:2]}, got "
                         f"{s.shape}")
    return np.where(np.isnan(s), -np.inf, s)


class _Lane:
    """One replicate's bookkeeping: its random stream, its slots' episode numbers and the
    genealogy lists."""

    def __init__(self, seed: int, r: int, n: int, share: int):
        self.rng = np.random.default_rng(np.random.SeedSequence([seed, r]))
        self.slot = np.arange(n)              # episode number of each slot
        self.parent = [np.full(n, -1)]
        self.branch = [np.full(n, -1)]
        self.iteration = [np.zeros(n, np.int64)]
        self.root = [np.arange(n)]
        self.roots = np.arange(n)             # root of each slot
        self.next = n
        self.share = share
        self.log_c = 0.0
        self.levels: list[float] = []
        self.killed: list[int] = []
        self.events = 0
        self.end: str | None = None
        self.cause: str | None = None   # why abort_invalid or abort_short stopped it


def splitting(scores: Scores, shape: tuple[int, int], threshold: float,
              options: SplittingOptions | None = None, *, on_batch=None) -> SplittingResult:
    """Estimate P(max_t s_t >= threshold) for z f[T, d] ~ N(0, I) by AMS (A1-A4) in
    ``options.replicates`` independent replicates run in lockstep: every ``scores`` call
    gets one batch, the first draws of every replicate (R N episodes), then every clone of
    one iteration of all replicates still running.

    shape: (T, d), an episode's steps and inputs per step. on_batch: optional
    ``(info: dict[str, np.ndarray]) -> None`` called before each ``scores`` call with, for
    each episode of the batch, its ``replicate``, ``episode`` (number within the
    replicate), ``parent``, ``branch``, ``iteration`` and ``root``.

    The result's diagnostics hold ``plain_draws`` and ``plain_events``: the first draws of
    every replicate and the time-scaling pilot, which are plain draws of the inputs' law, and
    the events among them (plain MC from them, a caller's fallback).
    """
    opts = options or SplittingOptions()
    t_steps, d = shape
    if not all(isinstance(v, int) and v >= 1 for v in (t_steps, d)):
        raise ValueError(f"splitting: shape must be two positive ints (T, d), got {shape!r}")
    thr = float(threshold)
    if math.isnan(thr):
        raise ValueError("splitting: threshold must be a number, got nan")
    n, k, reps = opts.n, opts.kill, opts.replicates
    pilot = 0
    scale = None
    if opts.time_scaled:
        # a pilot of its own stream, drawn before any replicate: the scale is fixed before
        # the replicates run, so it is a score like any other for them (P1-P2)
        zp = np.random.default_rng(np.random.SeedSequence([opts.seed, 2**31])).standard_normal(
            (n, t_steps, d))
        if on_batch is not None:
            on_batch({"replicate": np.full(n, -1), "episode": np.arange(n),
                      "parent": np.full(n, -1), "branch": np.full(n, -1),
                      "iteration": np.zeros(n, np.int64), "root": np.arange(n)})
        sp = _call(scores, zp)
        scale = time_scale(sp)
        pilot = n
        raw, thr0 = scores, thr

        def scores(z, raw=raw, thr0=thr0, scale=scale):  # noqa: F811
            return (np.asarray(raw(z), np.float64) - thr0) / scale

        thr = 0.0
    share = (opts.budget - pilot) // reps
    lanes = [_Lane(opts.seed, r, n, share) for r in range(reps)]
    z = np.stack([ln.rng.standard_normal((n, t_steps, d)) for ln in lanes])  # f[R, N, T, d]
    if on_batch is not None:
        on_batch({"replicate": np.repeat(np.arange(reps), n),
                  "episode": np.tile(np.arange(n), reps),
                  "parent": np.full(reps * n, -1), "branch": np.full(reps * n, -1),
                  "iteration": np.zeros(reps * n, np.int64),
                  "root": np.tile(np.arange(n), reps)})
    s = _call(scores, z.reshape(reps * n, t_steps, d)).reshape(reps, n, t_steps)
    m = s.max(axis=2)                                                         # f[R, N]
    for r, ln in enumerate(lanes):
        ln.events = int(np.sum(m[r] >= thr))
    # the first draws (and the pilot) are plain draws of the inputs' law: plain MC from them
    # is what a caller can fall back on (diagnostics "plain_draws", "plain_events")
    plain_n = reps * n + pilot
    plain_k = sum(ln.events for ln in lanes) + (int(np.sum(sp.max(axis=1) >= thr0))
                                                if pilot else 0)
    steps = np.arange(t_steps)
    it = 0
    while True:
        live = [r for r, ln in enumerate(lanes) if ln.end is None]
        if not live:
            break
        if opts.abort_invalid or opts.abort_short:
            cause = None
            if opts.abort_invalid and any(ln.end == "extinct" for ln in lanes):
                cause = "a replicate went extinct"
            elif opts.abort_invalid and (roots := np.mean([len(np.unique(ln.roots))
                                                           for ln in lanes])) < MIN_ROOTS:
                cause = (f"the populations descend from {roots:.1f} first draws on average, "
                         f"< {MIN_ROOTS:g}")
            elif opts.abort_short:
                short = [(r, need) for r in live
                         if (need := short_of_budget(lanes[r].levels, lanes[r].killed, thr,
                                                     lanes[r].share - lanes[r].next))]
                if short:
                    r0, extra = short[0]
                    left = lanes[r0].share - lanes[r0].next
                    cause = (f"replicate {r0}'s levels have not risen in "
                             f"{len(lanes[r0].levels)} iterations" if math.isinf(extra) else
                             f"at the rate its levels rose, replicate {r0} would need about "
                             f"{int(extra):,} episodes more than the {left:,} its share has "
                             "left to reach the threshold")
            if cause is not None:
                for r in live:   # the interval can no longer be the validated rule
                    lanes[r].end = "aborted"
                    lanes[r].cause = cause
                break
        it += 1
        level = np.partition(m[live], k - 1, axis=1)[:, k - 1]
        jobs = []   # (r, killed slots, parents' slots, level)
        for j, r in enumerate(live):
            ln, lv = lanes[r], float(level[j])
            if lv >= thr:
                ln.end = "reached"
                continue
            dead = np.flatnonzero(m[r] <= lv)                                     # (A2)
            kk = len(dead)
            if kk < k:   # (A1) makes K_i >= k; fewer would loop without progress
                raise RuntimeError(f"splitting: level {lv!r} killed {kk} < k = {k}")
            if kk == n:
                ln.end = "extinct"
                ln.levels.append(lv)
                ln.killed.append(kk)
                ln.log_c = -math.inf
                continue
            if ln.next + kk > ln.share:
                ln.end = "budget"
                continue
            alive = np.flatnonzero(m[r] > lv)
            par = alive[ln.rng.integers(len(alive), size=kk)]
            jobs.append((r, dead, par, lv, ln.rng.standard_normal((kk, t_steps, d))))
            ln.levels.append(lv)
            ln.killed.append(kk)
            ln.log_c += math.log1p(-kk / n)
        if not jobs:
            continue
        batch, info = [], {key: [] for key in ("replicate", "episode", "parent", "branch",
                                                 "iteration", "root")}
        for r, dead, par, lv, fresh in jobs:
            ln = lanes[r]
            t_star = np.argmax(s[r, par] > lv, axis=1)                            # (A3)
            keep = steps[None, :] <= t_star[:, None]
            batch.append(np.where(keep[:, :, None], z[r, par], fresh))
            kk = len(dead)
            ids = np.arange(ln.next, ln.next + kk)
            info["replicate"].append(np.full(kk, r))
            info["episode"].append(ids)
            info["parent"].append(ln.slot[par])
            info["branch"].append(t_star)
            info["iteration"].append(np.full(kk, it))
            info["root"].append(ln.roots[par])
        info = {key: np.concatenate(v) for key, v in info.items()}
        if on_batch is not None:
            on_batch(info)
        zc = np.concatenate(batch)
        sc = _call(scores, zc)
        at = 0
        for r, dead, _par, _lv, _fresh in jobs:
            ln, kk = lanes[r], len(dead)
            sl = slice(at, at + kk)
            z[r, dead] = zc[sl]
            s[r, dead] = sc[sl]
            m[r, dead] = sc[sl].max(axis=1)
            ln.events += int(np.sum(m[r, dead] >= thr))
            ln.slot[dead] = info["episode"][sl]
            ln.roots[dead] = info["root"][sl]
            for key, dst in (("parent", ln.parent), ("branch", ln.branch),
                             ("iteration", ln.iteration), ("root", ln.root)):
                dst.append(info[key][sl])
            ln.next += kk
            at += kk
    out = []
    for r, ln in enumerate(lanes):
        share_ev = float(np.mean(m[r] >= thr))  # thr: 0 on the scaled score
        p = math.exp(ln.log_c) * share_ev if ln.end != "extinct" else 0.0
        out.append(Replicate(p=p, reached=ln.end == "reached", extinct=ln.end == "extinct",
                             budget_ended=ln.end == "budget", aborted=ln.end == "aborted",
                             abort_cause=ln.cause or "",
                             levels=tuple(ln.levels),
                             killed=tuple(ln.killed), episodes=ln.next, events=ln.events,
                             roots=len(np.unique(ln.roots)),
                             parent=np.concatenate(ln.parent),
                             branch=np.concatenate(ln.branch),
                             iteration=np.concatenate(ln.iteration),
                             root=np.concatenate(ln.root), final=ln.slot.copy()))
    res = result_of(out, float(threshold))
    res = SplittingResult(**{**{f: getattr(res, f) for f in res.__dataclass_fields__},
                             "diagnostics": {**res.diagnostics, "plain_draws": plain_n,
                                             "plain_events": plain_k}})
    if scale is None:
        return res
    # the ladder's time-scaled intervals cover too rarely at small p: never validated
    return SplittingResult(**{**{f: getattr(res, f) for f in res.__dataclass_fields__},
                              "episodes": res.episodes + pilot, "validated": False,
                              "warnings": (*res.warnings, TIME_SCALED_WARNING),
                              "diagnostics": {**res.diagnostics, "pilot": pilot,
                                              "time_scale": [float(x) for x in scale]}})


TIME_SCALED_WARNING = ("coverage not validated: the score was time-scaled, and on the "
                       "known-answer ladder such intervals cover too rarely at small p "
                       "(docs/splitting_ladder.md); run without time scaling for a validated "
                       "interval, or compare with another method")


def short_of_budget(levels, killed, threshold: float, left: int) -> float:
    """The episodes beyond ``left`` that a replicate would still need (inf if its levels
    have not risen), 0 if none or too early to say: with L_1..L_i its finite levels
    (i >= PROJECT_AFTER) and r = (L_i - L_1) / (i - 1) their mean rise per iteration, it
    needs ceil((threshold - L_i) / r) more iterations of its mean kill count. The mean rate
    since the first level is the optimistic one, for levels rise ever more slowly in a
    tail: a replicate is called short only when even that rate cannot bring it to the
    threshold."""
    lv = [float(x) for x in levels if math.isfinite(x)]
    if len(lv) < PROJECT_AFTER or left < 0:
        return 0
    rate = (lv[-1] - lv[0]) / (len(lv) - 1)
    per = float(np.mean(killed))
    if rate <= 0.0:
        return math.inf
    need = math.ceil(math.ceil((threshold - lv[-1]) / rate) * per)
    return need - left if need > left else 0


def time_scale(s: np.ndarray) -> np.ndarray:
    """f[T]: how much a running score s f[n, T] still rises from each step on, the standard
    deviation over the episodes of max_{u >= t} s_u - s_t (where s_t is finite), plus 1e-9 of
    the largest (so that no step divides by 0). Dividing (s_t - threshold) by it scores a
    step by the distance to the threshold in units of what is still to come: a level
    passed late, when little can still happen, counts less (P1)."""
    s = np.where(np.isnan(s), -np.inf, np.asarray(s, np.float64))
    fut = np.maximum.accumulate(s[:, ::-1], axis=1)[:, ::-1]
    with np.errstate(invalid="ignore"):
        rise = fut - s
    ok = np.isfinite(s) & np.isfinite(rise)
    cnt = ok.sum(axis=0)
    mean = np.where(ok, rise, 0.0).sum(axis=0) / np.maximum(cnt, 1)
    var = np.where(ok, (rise - mean) ** 2, 0.0).sum(axis=0) / np.maximum(cnt - 1, 1)
    q = np.sqrt(var)
    top = float(q.max()) if q.size and np.isfinite(q).all() else 0.0
    return q + (1e-9 * top if top > 0 else 1e-12)


def result_of(reps: list[Replicate], thr: float) -> SplittingResult:
    """The result of independent replicates (their p, interval, validity, warnings and
    diagnostics): what :func:`splitting` returns, for any group of its replicates."""
    p, lo, hi, validated = combine_replicates([x.p for x in reps])
    warns: list[str] = []
    if len(reps) < MIN_REPLICATES:
        warns.append(f"{len(reps)} replicate{'s' if len(reps) > 1 else ''} (< "
                     f"{MIN_REPLICATES}): the interval is not the validated rule; run at "
                     f"least {MIN_REPLICATES} replicates")
    ext = [i for i, x in enumerate(reps) if x.extinct]
    for i in ext:
        x = reps[i]
        if x.levels and x.levels[0] == -math.inf:
            warns.append(f"replicate {i}: the score is undefined (NaN or -inf) in every "
                         "first draw: p = 0 says nothing; give the event a score defined "
                         "in every episode")
        else:
            warns.append(f"replicate {i}: extinct at level {x.levels[-1]:.4g} (all N max "
                         "scores tied): its p is 0; a finer score or a larger N avoids it")
    stopped = [i for i, x in enumerate(reps) if x.aborted]
    if stopped:
        validated = False
        cause = next(x.abort_cause for x in reps if x.aborted)
        warns.append(f"stopped early, replicate{'s' if len(stopped) > 1 else ''} "
                     f"{', '.join(map(str, stopped))} below the threshold: the interval could no "
                     f"longer be the validated rule ({cause})")
    ended = [i for i, x in enumerate(reps) if x.budget_ended]
    if ended:
        validated = False
        warns.append(f"the budget ended replicate{'s' if len(ended) > 1 else ''} "
                     f"{', '.join(map(str, ended))} below the threshold: the interval is not "
                     "validated; raise the budget")
    if ext and validated:
        validated = False
        warns.append(f"{len(ext)} of {len(reps)} replicates went extinct: the interval is not "
                     "validated; use a finer score or a larger population")
    roots = float(np.mean([x.roots for x in reps]))
    if roots < MIN_ROOTS and p > 0:
        validated = False
        warns.append(f"the final populations descend from {roots:.1f} first draws on average "
                     f"(< {MIN_ROOTS:g}): the score passes its levels too late for the clones to "
                     "vary, and the interval is not validated; use a score that anticipates "
                     "the event (e.g. min_dpred_sv0 for a gap), or a larger population")
    if p == 0.0:
        validated, hi = False, 1.0
        warns.append("no replicate has an event: p = 0 and the interval's upper end is 1; "
                     "raise n or the budget")
    rel = (hi - lo) / (2 * p) if p > 0 else math.inf
    diag = {"iterations": [x.iterations for x in reps], "extinctions": len(ext),
            "budget_ended": ended, "aborted": stopped, "roots": [x.roots for x in reps],
            "replicate_p": [x.p for x in reps], "threshold": thr}
    return SplittingResult(p=p, lo=lo, hi=hi, rel_half_width=rel, validated=validated,
                           episodes=sum(x.episodes for x in reps),
                           events=sum(x.events for x in reps),
                           reached=all(x.reached for x in reps), warnings=tuple(warns),
                           diagnostics=diag, replicates=tuple(reps))
