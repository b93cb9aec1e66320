"""Failure probability from a fresh batch of a frozen proposal, with its interval and the
diagnostics that say when the interval cannot be trusted.

With z_i ~ q i.i.d. and y_i = w(z_i) 1_F(z_i) (failure: any mode's score >= its threshold):

    p_hat = (1/n) sum_i y_i,      s^2 = (1/(n-1)) sum_i (y_i - p_hat)^2                 (E1)

is unbiased, and E_q[w] = 1 (the mean of *all* weights, a check on the weights themselves).
The 95 % interval corrects the normal one for the skewness of y (IS terms are right-skewed:
most are small, a few large; a batch that drew few of the large ones has an estimate and an
s.d. that are both too small, so the normal interval lies wholly below p too often). Hall's (1992,
Ann. Statist. 20(2)) monotone cubic transformation of the studentised mean, with
gamma = sample skewness of y and T = (p_hat - p) / s,

    g(T) = T + gamma T^2 / 3 + gamma^2 T^3 / 27 + gamma / (6 n)
         = ((1 + gamma T / 3)^3 - 1) / gamma + gamma / (6 n),   sqrt(n) g(T) ~ N(0, 1),  (E2)

is inverted in closed form: [p_hat - s g^-1(z / sqrt(n)), p_hat - s g^-1(-z / sqrt(n))]. It
reduces to the normal interval for gamma -> 0. Measured, not assumed (1000 whole pipelines
per p, CE adaptation + a fresh batch of 2000, linear limit state, the 15-dim reduction of the
d = 255 time-block case; coverage, then the share of intervals wholly below / above p):

    p      Hall (E2)              normal                 log-scale (delta method)
    1e-3   0.944 (2.4 / 3.2 %)    0.941 (3.2 / 2.7 %)    0.945 (2.4 / 3.1 %)
    1e-5   0.946 (2.7 / 2.7 %)    0.934 (4.0 / 2.6 %)    0.944 (2.9 / 2.7 %)
    1e-7   0.941 (2.6 / 3.3 %)    0.948 (3.2 / 2.0 %)    0.944 (2.7 / 2.9 %)

Hall's balances the two sides; the log-scale one does about as well here, the normal one
lies below p in 4.0 % of the runs at 1e-5 (and fails the suite's 500-run check there).

A probability's interval is clipped to [0, 1], and a batch without an event has no s.d. to
build one from: every term lies in [0, 1/alpha], so an event has probability at least
alpha p per draw, and its interval is [0, (1 - 0.025^(1/n)) / alpha] (E4, Clopper-Pearson's
at 0 events scaled by the weights' bound, :func:`zero_event_bound`), never [0, 0].

Diagnostics (Vehtari et al. 2024 for k-hat; Owen 2013, Ch. 9 for ESS): failures seen
(>= 50), ESS of the failure weights (sum y)^2 / sum y^2, the largest failure weight's share
of sum y, k-hat of the failure weights' tail (< 0.7), every weight below the proposal's
bound 1/alpha, the mean of all weights within 4 standard errors of 1 (the standard error
bounded by sqrt((1/alpha - 1) / n), since Var_q(w) = E_p[w] - 1 <= 1/alpha - 1), and per
mode the ESS of its failure weights (a mode with few is not estimated: the proposal may miss
it). The gain over plain MC at equal n is p_hat (1 - p_hat) / s^2.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from functools import partial
from statistics import NormalDist
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mcjax.rare import proposal as _prop
from mcjax.rare._evaluate import Evaluate, call, thresholds
from mcjax.rare._json import plain
from mcjax.rare._x64 import x64
from mcjax.rare.pareto import pareto_khat
from mcjax.rare.proposal import MixtureProposal

__all__ = ["Limits", "Estimate", "summarise", "estimate", "estimate_repeats", "run_until",
           "common_random_numbers", "CRNResult", "interval", "probability_interval",
           "zero_event_bound", "OfflineGain", "offline_gain"]


@dataclass(frozen=True, kw_only=True)
class Limits:
    """When a diagnostic makes an interval untrustworthy (each yields one warning line).

    min_failures: failures seen; min_ess: ESS of the failure weights; max_share: the largest
    failure weight's share of their sum; max_khat: Pareto k-hat of their tail; mean_weight_z:
    |mean weight - 1| in standard errors; min_mode_ess: per mode (with K > 1 modes), the ESS
    of that mode's failure weights (<= its failures seen).
    """

    min_failures: int = 50
    min_ess: float = 25.0
    max_share: float = 0.1
    max_khat: float = 0.7
    mean_weight_z: float = 4.0
    min_mode_ess: float = 10.0


@dataclass(frozen=True)
class Estimate:
    """A failure-probability estimate (E1) with its 95 % interval (E2) and diagnostics.

    p, lo, hi: estimate and interval; rel_half_width: (hi - lo) / (2 p); sd: per-episode
    standard deviation s of y = w 1_F; skewness: of y; n: episodes; failures: episodes that
    failed; failures_by_mode, ess_by_mode: per mode; ess: of the failure weights;
    max_share: the largest failure weight / their sum; k_hat: Pareto k-hat of the failure
    weights' tail;
    mean_weight: mean of all weights (E_q[w] = 1); gain: p(1-p)/s^2, the factor by which plain
    MC would need more episodes; warnings: one line per failed diagnostic; n_spent: episodes
    evaluated for this estimate, n plus any pilot not pooled into it (:func:`run_until`).
    """

    p: float
    lo: float
    hi: float
    rel_half_width: float
    sd: float
    skewness: float
    n: int
    failures: int
    failures_by_mode: tuple[int, ...]
    ess_by_mode: tuple[float, ...]
    ess: float
    max_share: float
    k_hat: float
    mean_weight: float
    mean_weight_se: float
    gain: float
    warnings: tuple[str, ...]
    n_spent: int = 0

    def __post_init__(self):
        if self.n_spent < self.n:
            object.__setattr__(self, "n_spent", self.n)

    @property
    def trusted(self) -> bool:
        return not self.warnings

    def to_dict(self) -> dict[str, Any]:
        return plain({k: getattr(self, k) for k in self.__dataclass_fields__})


# --------------------------------------------------------------------------- core statistics


def _cubic_inverse(y, gamma):
    """g^-1 of (E2) without the gamma/(6n) shift: solves ((1 + gamma x/3)^3 - 1)/gamma = y."""
    if abs(gamma) < 1e-8:
        return y
    return 3.0 / gamma * (np.cbrt(1.0 + gamma * y) - 1.0)


def interval(p: float, sd: float, skew: float, n: int, level: float = 0.95,
             kind: str = "hall") -> tuple[float, float]:
    """The interval of a mean p with per-sample sd and skewness from n samples.

    kind: "hall" (E2, the default everywhere), "normal" (p +- z sd/sqrt(n)) or "log"
    (p exp(+- z cv) with cv = sd / (p sqrt(n)), the delta method on log p).
    """
    z = NormalDist().inv_cdf(0.5 + level / 2)
    if n < 2 or not math.isfinite(sd):
        return math.nan, math.nan
    se = sd / math.sqrt(n)
    if sd == 0:
        return p, p
    if kind == "normal":
        return p - z * se, p + z * se
    if kind == "log":
        if p <= 0:
            return 0.0, math.inf
        cv = se / p
        return p * math.exp(-z * cv), p * math.exp(z * cv)
    if kind != "hall":
        raise ValueError(f"interval: kind must be 'hall', 'normal' or 'log', got {kind!r}")
    g = skew if math.isfinite(skew) else 0.0
    shift = g / (6.0 * n)
    t_hi = _cubic_inverse(z / math.sqrt(n) - shift, g)
    t_lo = _cubic_inverse(-z / math.sqrt(n) - shift, g)
    return p - sd * t_hi, p - sd * t_lo


def zero_event_bound(n: int, max_weight: float | None, level: float = 0.95) -> float:
    """The upper end of a probability's interval when none of n draws was an event (E4).

    Every term y = w 1_F lies in [0, M] with M the bound on the weights (1/alpha; 1 for
    plain MC), so p = E_q[w 1_F] <= M P_q(F): a draw is an event with probability at least
    p / M, and n draws without one have probability (1 - P_q(F))^n <= (1 - p / M)^n. For
    every p above M (1 - a^(1/n)), a = (1 - level) / 2, that is below a: the interval
    [0, M (1 - a^(1/n))] misses p with probability at most a, as Clopper and Pearson's
    two-sided interval does at 0 events of n (which it is for M = 1). Capped at 1; without
    a bound on the weights (``max_weight`` None) only 1 holds."""
    if max_weight is None or not math.isfinite(max_weight) or n < 1:
        return 1.0
    a = (1.0 - level) / 2.0
    return min(1.0, max_weight * -math.expm1(math.log(a) / n))


def clopper_pearson(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Clopper and Pearson's two-sided interval for k events of n Bernoulli draws: the
    beta(k, n - k + 1) and beta(k + 1, n - k) quantiles of (1 -+ level) / 2."""
    from scipy.stats import beta

    a = (1.0 - level) / 2.0
    lo = float(beta.ppf(a, k, n - k + 1)) if k > 0 else 0.0
    hi = float(beta.ppf(1.0 - a, k + 1, n - k)) if k < n else 1.0
    return lo, hi


def probability_interval(p: float, sd: float, skew: float, n: int, events: int,
                         max_weight: float | None, level: float = 0.95) -> tuple[float, float]:
    """The interval of a probability estimated from n terms y = w 1_F with ``events``
    non-zero ones: Hall's (E2) clipped to [0, 1] (a probability's interval never leaves
    it); with no event the zero-event bound (E4) instead of the degenerate [0, 0], and with
    every draw an event of equal weights (sd = 0) its mirror image for 1 - p. Plain draws
    (``max_weight`` <= 1: every weight is 1) get Clopper and Pearson's exact interval for
    ``events`` of n, which covers at any count (E2 needs many events)."""
    if max_weight is not None and max_weight <= 1.0 and n >= 1:
        return clopper_pearson(events, n, level)
    if events == 0:
        return 0.0, zero_event_bound(n, max_weight, level)
    if sd == 0 and events == n:
        return 1.0 - zero_event_bound(n, max_weight, level), 1.0
    lo, hi = interval(p, sd, skew, n, level)
    return min(max(lo, 0.0), 1.0), max(min(hi, 1.0), 0.0)


def _scaled(y, xp=np):
    """y / max |y| (y itself when all zero): the scale-free copy shape statistics use."""
    top = xp.max(xp.abs(y))
    return y / xp.where(top > 0, top, 1.0)


def _skewness(y, xp=np):
    """The skewness of y's entries, 0 when they are all equal; pass :func:`_scaled` values
    (the third moment over the second's 1.5 power underflows for tiny y)."""
    dev = y - xp.mean(y)
    m2 = xp.mean(dev * dev)
    return xp.where(m2 > 0, xp.mean(dev ** 3) / xp.where(m2 > 0, m2, 1.0) ** 1.5, 0.0)


def _moments(log_w, fail, xp=np):
    """Sums for (E1) of one batch: log_w f[n], fail bool[n]. ``xp``: numpy for one batch
    (no recompilation as a sequential run grows), jax.numpy under vmap for lockstep repeats.
    """
    n = log_w.shape[0]
    w = xp.exp(log_w)
    y = xp.where(fail, w, 0.0)
    p = xp.mean(y)
    dev = y - p
    var = xp.sum(dev * dev) / (n - 1)
    # the shape statistics are scale-free: computed on y / max(y), so they stay exact when
    # every weight is tiny (y^2 and m2^1.5 would underflow long before y does)
    r = _scaled(y, xp)
    skew = _skewness(r, xp)
    rsum = xp.sum(r)
    ess = xp.where(rsum > 0, rsum * rsum / xp.where(rsum > 0, xp.sum(r * r), 1.0), 0.0)
    share = xp.where(rsum > 0, 1.0 / xp.where(rsum > 0, rsum, 1.0), xp.nan)
    return dict(p=p, var=var, skew=skew, ess=ess, share=share, wm=xp.mean(w),
                wse=xp.std(w) / xp.sqrt(n), failures=xp.sum(fail))


_moments_many = jax.jit(jax.vmap(partial(_moments, xp=jnp)))


def _finish(mo: Mapping[str, Any], log_w: np.ndarray, fail: np.ndarray,
            fail_modes: np.ndarray, limits: Limits, level: float,
            max_weight: float | None) -> Estimate:
    n = int(log_w.shape[0])
    p, var, skew = float(mo["p"]), float(mo["var"]), float(mo["skew"])
    sd = math.sqrt(max(var, 0.0))
    nf = int(mo["failures"])
    lo, hi = probability_interval(p, sd, skew, n, nf, max_weight, level)
    rel = (hi - lo) / (2 * p) if p > 0 else math.inf
    k_hat = pareto_khat(log_w[fail]) if fail.any() else math.nan
    gain = p * (1 - p) / var if var > 0 else math.nan
    by_mode = tuple(int(v) for v in fail_modes.sum(axis=0))
    w = np.exp(log_w - np.max(log_w))
    ess_mode = []
    for k in range(fail_modes.shape[1]):
        wk = w[fail_modes[:, k]]
        ess_mode.append(float(wk.sum() ** 2 / np.sum(wk * wk)) if wk.size else 0.0)
    wm, wse = float(mo["wm"]), float(mo["wse"])
    ess, share = float(mo["ess"]), float(mo["share"])
    warns = []
    # every weight 1 (the nominal law): the interval is Clopper and Pearson's, exact at any
    # count, and the weights' diagnostics have nothing to say; a weight that is not 1 (a
    # defect) is still flagged below
    plain = max_weight is not None and max_weight <= 1.0
    if nf < limits.min_failures and not plain:
        warns.append(f"failures seen: {nf} < {limits.min_failures}: too few for the interval; "
                     "raise --budget, or try another --method (subset needs no weights)")
    if nf and ess < limits.min_ess and not plain:
        warns.append(f"ESS of the failure weights: {ess:.1f} < {limits.min_ess:g}: a few "
                     "weights carry the estimate; try another --method, or a larger --budget")
    if nf and share > limits.max_share and not plain:
        warns.append(f"largest failure weight's share: {share:.3f} > {limits.max_share:g}: one "
                     "episode dominates (a missed failure mode?); try --method subset, or "
                     "--method axes for a union of modes")
    if math.isfinite(k_hat) and k_hat > limits.max_khat and not plain:
        warns.append(f"Pareto k-hat of the failure weights: {k_hat:.2f} > {limits.max_khat:g}: "
                     "heavy weight tail, the interval is unreliable; try another --method or "
                     "a larger --alpha")
    if max_weight is not None:
        top = float(np.exp(np.max(log_w)))
        if top > max_weight * (1 + 1e-9):
            warns.append(f"largest weight: {top:.4g} > the proposal's bound 1/alpha = "
                         f"{max_weight:.4g}: the weights are not this proposal's (a defect: "
                         "do not use the estimate, report it with the manifest)")
        # correct weights have Var_q(w) = E_p[w] - 1 <= 1/alpha - 1: a bound on the standard
        # error that wrong, heavy-tailed weights cannot inflate
        wse = math.sqrt(max(max_weight - 1.0, 0.0) / n)
    if wse > 0 and abs(wm - 1.0) > limits.mean_weight_z * wse:
        warns.append(f"mean weight: {wm:.4g}, {abs(wm - 1) / wse:.1f} standard errors from 1: "
                     "the weights are wrong (a defect, or far too few episodes: do not use "
                     "the estimate; check with --method subset)")
    if len(by_mode) > 1:
        for k, (c, e) in enumerate(zip(by_mode, ess_mode, strict=True)):
            if e < limits.min_mode_ess:
                warns.append(f"mode {k}: ESS {e:.1f} < {limits.min_mode_ess:g} ({c} failures "
                             "seen): its probability is not estimated (the proposal may miss "
                             "this mode); try --method axes or subset")
    return Estimate(p=p, lo=lo, hi=hi, rel_half_width=rel, sd=sd, skewness=skew, n=n,
                    failures=nf, failures_by_mode=by_mode, ess_by_mode=tuple(ess_mode),
                    ess=ess, max_share=share,
                    k_hat=k_hat, mean_weight=wm, mean_weight_se=wse, gain=gain,
                    warnings=tuple(warns))


def _fail_modes(scores, threshold) -> np.ndarray:
    s = np.asarray(scores, np.float64)
    s = s[:, None] if s.ndim == 1 else s
    return s >= thresholds(threshold, s.shape[1])[None, :]


def summarise(log_w, scores, threshold: float | Sequence[float], *,
              max_weight: float | None = None, limits: Limits | None = None,
              level: float = 0.95) -> Estimate:
    """The estimate (E1), interval (E2) and diagnostics of one batch.

    log_w: f[n] (from the frozen proposal); scores: f[n] or f[n, K]; failure of mode k is
    ``scores[:, k] >= threshold[k]``, of the episode: any mode. max_weight: the proposal's
    bound 1/alpha (checked; it also bounds the mean weight's standard error).
    """
    log_w = np.asarray(log_w, np.float64).reshape(-1)
    fm = _fail_modes(scores, threshold)
    if fm.shape[0] != log_w.shape[0]:
        raise ValueError(f"summarise: scores have {fm.shape[0]} rows, log_w {log_w.shape[0]}")
    if log_w.shape[0] < 2:
        raise ValueError(f"summarise: need n >= 2 episodes, got {log_w.shape[0]}")
    fail = fm.any(axis=1)
    mo = _moments(log_w, fail)
    return _finish(mo, log_w, fail, fm, limits or Limits(), level, max_weight)


def estimate(key, proposal: MixtureProposal, evaluate: Evaluate, n: int,
             threshold: float | Sequence[float], *, limits: Limits | None = None) -> Estimate:
    """Draw a fresh batch of n from the frozen ``proposal``, evaluate, summarise."""
    z, lw = proposal.sample(key, n)
    return summarise(lw, call(evaluate, z, lw), threshold, max_weight=proposal.max_weight,
                     limits=limits)


@partial(jax.jit, static_argnums=1)
def _sample_stack(keys, n, means, log_mix, alpha):
    """n draws of each of R proposals (lax.map: see mcjax.rare.ce._sample_many)."""
    return jax.lax.map(lambda a: _prop.sample(a[0], n, a[1], a[2], alpha),
                       (keys, means, log_mix))


def estimate_repeats(keys, proposals: Sequence[MixtureProposal], evaluate: Evaluate, n: int,
                     threshold: float | Sequence[float], *,
                     limits: Limits | None = None) -> list[Estimate]:
    """One fresh-batch estimate per (key, proposal) pair in lockstep (validation studies):
    one ``evaluate`` call on the stacked z f[R * n, d]. Proposals must share basis, alpha and
    component count (as the repeats of one CE configuration do)."""
    if len(proposals) != len(keys):
        raise ValueError(f"estimate_repeats: {len(keys)} keys for {len(proposals)} proposals")
    p0 = proposals[0]
    with x64():
        means = jnp.asarray(np.stack([p.means() for p in proposals]))
        log_mix = jnp.asarray(np.log(np.stack([np.array(p.mix) for p in proposals])))
        z, _, lw = _sample_stack(jnp.asarray(keys), n, means, log_mix,
                                 jnp.asarray(p0.alpha, jnp.float64))
        R, d = len(proposals), p0.d
        s = call(evaluate, np.asarray(z).reshape(R * n, d))
        s = s.reshape(R, n, -1)
        lw_np = np.asarray(lw)
        fm = np.stack([_fail_modes(s[r], threshold) for r in range(R)])
        mo = _moments_many(lw, jnp.asarray(fm.any(axis=2)))
        mo = {k: np.asarray(v) for k, v in mo.items()}
    lim = limits or Limits()
    return [_finish({k: v[r] for k, v in mo.items()}, lw_np[r], fm[r].any(axis=1), fm[r], lim,
                    0.95, proposals[r].max_weight) for r in range(R)]


def run_until(key, proposal: MixtureProposal, evaluate: Evaluate,
              threshold: float | Sequence[float], *, rel_error: float = 0.1,
              budget: int = 100_000, batch: int = 1000,
              limits: Limits | None = None) -> Estimate:
    """Fresh episodes until the relative half-width is <= ``rel_error`` with at least
    ``limits.min_failures`` failures seen, or ``budget`` episodes are spent.

    Two stages (Stein's idea): a pilot (batches until ``min_failures`` failures) measures the
    relative variance and is then set aside; a fresh stage of the projected size
    n = 1.2 n_pilot (rel_pilot / rel_error)^2 (at least one batch) gives the estimate, whose
    size thus does not depend on its own data (it is extended, and looked at again, only if
    it falls short).
    Looking after every batch stops on lucky runs (no large weight drawn yet: p and its s.d.
    both low) and undercovers: 0.88 over 50 runs at p = 1e-5, and pooling the pilot into the
    estimate still gave 0.92 over 300. ``n_spent`` counts the pilot too. Batch b (``batch``
    episodes, one ``evaluate`` call) uses ``fold_in(key, b)``.
    """
    if not 0 < rel_error < 1:
        raise ValueError(f"run_until: rel_error must be in (0, 1), got {rel_error!r}")
    if not isinstance(batch, int) or batch < 2 or budget < batch:
        raise ValueError(f"run_until: need an int batch >= 2 and budget >= batch, got "
                         f"batch={batch!r}, budget={budget!r}")
    lim = limits or Limits()
    lws: list[np.ndarray] = []
    scs: list[np.ndarray] = []
    max_n = budget // batch * batch

    def draw(upto: int, start: int) -> Estimate:
        while len(lws) * batch < upto:
            z, lw = proposal.sample(jax.random.fold_in(key, len(lws)), batch)
            lws.append(lw)
            scs.append(call(evaluate, z, lw))
        i = start // batch
        return summarise(np.concatenate(lws[i:]), np.concatenate(scs[i:]), threshold,
                         max_weight=proposal.max_weight, limits=lim)

    def done(e: Estimate) -> bool:
        return e.rel_half_width <= rel_error and e.failures >= lim.min_failures

    def spent(e: Estimate, start: int) -> Estimate:
        return replace(e, n_spent=start + e.n)

    pilot = draw(batch, 0)                                   # stage 1
    while pilot.failures < lim.min_failures and pilot.n < max_n:
        pilot = draw(pilot.n + batch, 0)
    if pilot.n >= max_n:                                      # the budget went on the pilot
        return pilot
    start = pilot.n                                           # stage 2: fresh episodes
    rel = pilot.rel_half_width if math.isfinite(pilot.rel_half_width) else 2.0
    want = math.ceil(1.2 * pilot.n * (rel / rel_error) ** 2 / batch) * batch
    est = draw(min(max_n, start + max(want, batch)), start)
    while not done(est) and start + est.n < max_n:
        rel = est.rel_half_width if math.isfinite(est.rel_half_width) else 2.0
        want = math.ceil(est.n * (rel / rel_error) ** 2 / batch) * batch
        est = draw(min(max_n, start + max(want, est.n + batch)), start)
    return spent(est, start)


@dataclass(frozen=True)
class CRNResult:
    """Per-planner estimates on common random numbers, and each planner's difference to the
    first one (p_name - p_first: Estimate fields p, lo, hi of the paired terms
    w (1_F,name - 1_F,first); its diagnostics are not meaningful for a signed quantity)."""

    estimates: Mapping[str, Estimate]
    differences: Mapping[str, tuple[float, float, float]]


def common_random_numbers(key, proposal: MixtureProposal,
                          evaluators: Mapping[str, Callable[[np.ndarray], np.ndarray]], n: int,
                          threshold: float | Sequence[float], *,
                          limits: Limits | None = None) -> CRNResult:
    """The same z and log-weights for several planners (``evaluators``: name -> callback).

    Differences between planners are estimated from paired terms, whose variance is far
    below the sum of the two estimates' variances when the planners fail on similar inputs.
    """
    if not evaluators:
        raise ValueError("common_random_numbers: evaluators must not be empty")
    z, lw = proposal.sample(key, n)
    w = np.exp(lw)
    ests, fails = {}, {}
    for name, ev in evaluators.items():
        s = call(ev, z, lw)
        ests[name] = summarise(lw, s, threshold, max_weight=proposal.max_weight,
                               limits=limits)
        fails[name] = _fail_modes(s, threshold).any(axis=1)
    first = next(iter(evaluators))
    diffs = {}
    for name in evaluators:
        if name == first:
            continue
        y = w * (fails[name].astype(float) - fails[first].astype(float))
        m, sd = float(np.mean(y)), float(np.std(y, ddof=1))
        lo, hi = interval(m, sd, float(_skewness(_scaled(y))), n)
        diffs[name] = (m, lo, hi)
    return CRNResult(estimates=ests, differences=diffs)


@dataclass(frozen=True)
class OfflineGain:
    """What importance sampling from a proposal would achieve, read off plain-MC samples:
    p and the second moment E_q[y^2] = E_p[w 1_F] of one proposal draw's term, their
    standard errors, and the gain over plain MC at equal episodes, p (1 - p) / Var_q(y)
    (NaN without a failure in the sample)."""

    p: float
    second_moment: float
    second_moment_se: float
    gain: float
    failures: int
    n: int

    def to_dict(self) -> dict[str, Any]:
        return plain(self.__dict__)


def offline_gain(proposal: MixtureProposal, z, failed) -> OfflineGain:
    """The variance a proposal's estimate would have, from n plain-MC episodes (inputs z
    f[n, d] drawn from p, ``failed`` bool[n]), without drawing from the proposal:

        E_q[(w 1_F)^2] = E_p[w 1_F],   Var_q(w 1_F) = E_p[w 1_F] - p^2                  (E3)

    so the plain failures alone say how well any candidate would do (a proposal fitted on
    some of them must be judged on the others: in-sample, it looks better than it is). The
    estimate needs many plain failures: E_p[w 1_F] is a mean over them, and a failure mode
    the sample lacks is missing from it too.
    """
    z = np.asarray(z, np.float64)
    f = np.asarray(failed)
    if f.dtype != bool:
        raise ValueError(f"offline_gain: failed must be booleans (one per episode), got dtype "
                         f"{f.dtype}")
    if z.ndim != 2 or f.shape != z.shape[:1]:
        raise ValueError(f"offline_gain: z must be [n, {proposal.d}] and failed [n], got "
                         f"{z.shape} and {f.shape}")
    n = len(f)
    y = np.where(f, np.exp(proposal.log_weight(z)), 0.0)
    p = float(f.mean())
    m2 = float(y.mean())
    se = float(y.std(ddof=1) / math.sqrt(n)) if n > 1 else math.inf
    var = m2 - p * p
    # no failure in the sample: nothing is known about the proposal's variance
    gain = math.nan if not f.any() else p * (1 - p) / var if var > 0 else math.inf
    return OfflineGain(p=p, second_moment=m2, second_moment_se=se, gain=gain,
                       failures=int(f.sum()), n=n)
