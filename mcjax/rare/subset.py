"""Subset simulation (Au & Beck 2001, Prob. Eng. Mech. 16(4)): the weight-free second method.

Failure is ``margin(z) >= 0`` with margin = max_k (score_k - threshold_k) (any mode). With
F_0 = R^d and F_i = {margin >= gamma_i}, gamma_1 < gamma_2 < ... < 0,

    P(F) = P(F_1) prod_{i>=1} P(F_{i+1} | F_i)                                        (S1)

Level 0 is plain MC from p; each gamma_i is the (1 - p0) sample quantile of the level's
population (the midpoint of the n p0-th and n p0 + 1-th largest margins, so every P_i = p0
except the last, which is the observed fraction N_F / n). The n p0 samples above gamma_i seed
n p0 Markov chains of length 1/p0 with stationary law p( . | F_i), by the conditional-normal
proposal of Papaioannou et al. (2015, Prob. Eng. Mech. 41):

    v = rho z + sigma xi,  xi ~ N(0, I),  sigma = min(1, lambda),  rho = sqrt(1 - sigma^2)
                                                                                        (S2)
(reversible for N(0, I), so the move is accepted iff margin(v) >= gamma_i), with lambda
adapted after every step of all chains, lambda <- lambda exp((a_hat - a*) / sqrt(t)),
towards the acceptance a* = 0.44. Every coordinate moves with the same sigma: their
adaptive variant scales coordinate j by the seeds' s.d. sd_j, which is smallest for the
input the failure depends on most, so with one dominant input its chains barely move and
the estimate is biased (the known-answer ladder of docs/rare_events.md has such a case).
All chains step together: each step is one ``evaluate`` call on n p0 candidates.

The c.o.v. (Au & Beck 2001, Eqs. 27-29), with I_{jl} = 1{margin of chain j's l-th state >=
gamma_{i+1}}, N_s = 1/p0 states per chain:

    delta_0^2 = (1 - P_0) / (n P_0)
    delta_i^2 = (1 - P_i) / (n P_i) (1 + g_i),  g_i = 2 sum_{k=1}^{N_s-1} (1 - k/N_s) rho_i(k),
    rho_i(k) = R_i(k) / R_i(0),  R_i(k) = mean_{j,l} I_{jl} I_{j,l+k} - P_i^2           (S3)
    delta^2 ~ sum_i delta_i^2   (levels taken as uncorrelated, as Au & Beck do)

The 95 % interval is log-normal: p_hat exp(+- 1.96 sqrt(log(1 + delta^2))) (the product
(S1) of level estimates is closer to log-normal than normal, and stays positive).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mcjax.rare._evaluate import Evaluate, call, thresholds
from mcjax.rare._json import plain
from mcjax.rare._x64 import x64

# the start of the warning of a run that ended below the threshold
STOPPED_BELOW = "subset simulation stopped after"

__all__ = ["SubsetConfig", "SubsetLevel", "SubsetResult", "subset_simulation",
           "subset_proposal"]


@dataclass(frozen=True, kw_only=True)
class SubsetConfig:
    """n_per_level: population per level (n p0 chains of 1/p0 states); p0: level probability;
    max_levels: MCMC levels before giving up; target_accept, lambda0: the adaptation of (S2).
    """

    n_per_level: int = 1000
    p0: float = 0.1
    max_levels: int = 20
    target_accept: float = 0.44
    lambda0: float = 0.6

    def __post_init__(self):
        if not 0.0 < self.p0 < 0.5:
            raise ValueError(f"SubsetConfig.p0 must be in (0, 0.5), got {self.p0!r}")
        inv = 1.0 / self.p0
        if abs(inv - round(inv)) > 1e-9:
            raise ValueError(f"SubsetConfig.p0 must be 1/integer (chain length 1/p0), got "
                             f"{self.p0!r}")
        if not isinstance(self.n_per_level, int) or self.n_per_level % round(inv) \
                or self.n_per_level * self.p0 < 2:
            raise ValueError(f"SubsetConfig.n_per_level must be a multiple of 1/p0 = "
                             f"{round(inv)} with n p0 >= 2 chains, got {self.n_per_level!r}")
        if not isinstance(self.max_levels, int) or self.max_levels < 1:
            raise ValueError(f"SubsetConfig.max_levels must be a positive int, got "
                             f"{self.max_levels!r}")
        if not 0.0 < self.target_accept < 1.0:
            raise ValueError(f"SubsetConfig.target_accept must be in (0, 1), got "
                             f"{self.target_accept!r}")
        if not 0.0 < self.lambda0 <= 1.0:
            raise ValueError(f"SubsetConfig.lambda0 must be in (0, 1], got {self.lambda0!r}")


class SubsetLevel(NamedTuple):
    """One level: its threshold gamma (in margin units; 0 is failure), the conditional
    probability P_i, its c.o.v. delta_i, the chain correlation factor g_i (S3), the MCMC
    acceptance rate and final lambda of the chains that *produced* this level's population
    (NaN at level 0), the episodes evaluated for it, and its lineages: how many distinct
    level-0 draws its population descends from (every chain descends from its seed, so
    after a few levels the whole population can share a handful of ancestors)."""

    level: int
    gamma: float
    p_level: float
    cov: float
    chain_factor: float
    accept: float
    scale: float
    n_evaluated: int
    lineages: int = 0

    def to_dict(self) -> dict[str, Any]:
        return plain(self._asdict())


@dataclass(frozen=True)
class SubsetResult:
    """p (S1), its c.o.v. (S3) and log-normal 95 % interval, all episodes used, the levels,
    whether the failure level was reached, one-line warnings, and the lineages (distinct
    level-0 ancestors) of the last level's failures."""

    p: float
    cov: float
    lo: float
    hi: float
    n_evaluated: int
    levels: tuple[SubsetLevel, ...]
    reached: bool
    warnings: tuple[str, ...]
    failure_lineages: int = 0

    def to_dict(self) -> dict[str, Any]:
        return plain({"p": self.p, "cov": self.cov, "lo": self.lo, "hi": self.hi,
                      "n_evaluated": self.n_evaluated,
                      "levels": [lv.to_dict() for lv in self.levels],
                      "reached": self.reached, "warnings": self.warnings,
                      "failure_lineages": self.failure_lineages})


@partial(jax.jit, static_argnums=(1, 2))
def _normal(key, n, d):
    return jax.random.normal(key, (n, d), dtype=jnp.float64)


@jax.jit
def _candidates(key, cur, sigma):
    """(S2): cur f[c, d], sigma f[d] -> candidates f[c, d]."""
    xi = jax.random.normal(key, cur.shape, dtype=jnp.float64)
    return jnp.sqrt(1.0 - sigma * sigma) * cur + sigma * xi


def _chain_factor(ind: np.ndarray, p: float) -> float:
    """g_i of (S3) from the indicators ind bool[N_s, N_c] (states along axis 0)."""
    ns, nc = ind.shape
    if p <= 0 or p >= 1 or ns < 2:
        return 0.0
    x = ind.astype(np.float64)
    r0 = p * (1 - p)
    g = 0.0
    for k in range(1, ns):
        rk = np.sum(x[:-k] * x[k:]) / ((ns - k) * nc) - p * p
        g += 2.0 * (1.0 - k / ns) * rk / r0
    return float(g)


def subset_simulation(key, evaluate: Evaluate, d: int, threshold: float | list[float],
                      config: SubsetConfig | None = None, on_level=None) -> SubsetResult:
    """Estimate P(any score_k >= threshold_k) for z ~ N(0, I_d) by subset simulation.

    evaluate: ``z f[n, d] -> scores f[n] or f[n, K]``, called on n (level 0) then n p0
    (every MCMC step) episodes at a time. Episodes used: n + (levels) n (1 - p0).
    on_level: optional ``(level, z f[n, d], margins f[n]) -> None``, told every level's
    population (level 0: the plain draws) before its threshold is set.
    """
    cfg = config or SubsetConfig()
    if not isinstance(d, int) or d < 1:
        raise ValueError(f"subset_simulation: d must be a positive int, got {d!r}")
    n, p0 = cfg.n_per_level, cfg.p0
    nc = round(n * p0)
    ns = n // nc
    thr: np.ndarray | None = None

    def margin(z):
        nonlocal thr
        s = call(evaluate, z)
        if thr is None:
            thr = thresholds(threshold, s.shape[1])
        return np.max(s - thr[None, :], axis=1)

    levels: list[SubsetLevel] = []
    warns: list[str] = []
    with x64():
        z = np.asarray(_normal(jax.random.fold_in(key, 0), n, d))
        s = margin(z)
        root = np.arange(n)                  # each state's level-0 ancestor
        fail_roots = 0
        used = n
        chains: np.ndarray | None = None   # margins f[N_s, N_c] of the current population
        acc_rate, lam_end = math.nan, math.nan
        log_p, var, reached = 0.0, 0.0, False
        prev_gamma = -math.inf
        level_used = n
        for lev in range(cfg.max_levels + 1):
            if on_level is not None:
                on_level(lev, z, s)
            order = np.argsort(-s, kind="stable")
            gamma = 0.5 * (s[order[nc - 1]] + s[order[nc]])
            final = gamma >= 0 or lev == cfg.max_levels
            cut = 0.0 if final else gamma
            p_i = float(np.mean(s >= cut)) if final else p0
            g_i = 0.0 if chains is None else _chain_factor(chains >= cut, p_i)
            d2 = (1 - p_i) / (n * p_i) * (1 + g_i) if p_i > 0 else math.inf
            levels.append(SubsetLevel(level=lev, gamma=float(cut), p_level=p_i,
                                      cov=math.sqrt(d2), chain_factor=g_i, accept=acc_rate,
                                      scale=lam_end, n_evaluated=level_used,
                                      lineages=len(np.unique(root))))
            log_p += math.log(p_i) if p_i > 0 else -math.inf
            var += d2
            if final:
                reached = gamma >= 0
                fail_roots = len(np.unique(root[s >= 0]))
                break
            if gamma <= prev_gamma:
                warns.append(f"level {lev}: gamma {gamma:.4g} did not rise above "
                             f"{prev_gamma:.4g} (flat scores?): give a --score that varies "
                             "with the inputs")
            prev_gamma = gamma
            # conditional sampling (S2) from the n p0 seeds above gamma
            seeds = z[order[:nc]]
            root = np.tile(root[order[:nc]], ns)   # state t * nc + c is chain c's
            cur, cur_s = seeds.copy(), s[order[:nc]].copy()
            lam = cfg.lambda0
            states, margins = [cur], [cur_s]
            accepted = 0
            for t in range(1, ns):
                sig = jnp.full(d, min(1.0, lam))
                cand = np.asarray(_candidates(jax.random.fold_in(
                    jax.random.fold_in(key, 1 + lev), t), jnp.asarray(cur), sig))
                cs = margin(cand)
                ok = cs >= gamma
                cur = np.where(ok[:, None], cand, cur)
                cur_s = np.where(ok, cs, cur_s)
                states.append(cur)
                margins.append(cur_s)
                a_hat = float(np.mean(ok))
                accepted += int(ok.sum())
                lam = min(1.0, lam * math.exp((a_hat - cfg.target_accept) / math.sqrt(t)))
            used += (ns - 1) * nc
            level_used = (ns - 1) * nc
            acc_rate = accepted / ((ns - 1) * nc) if ns > 1 else math.nan
            lam_end = lam
            chains = np.stack(margins)           # f[N_s, N_c]
            z = np.stack(states).reshape(ns * nc, d)
            s = chains.reshape(ns * nc)
    p = math.exp(log_p) if math.isfinite(log_p) else 0.0
    if not reached:
        warns.append(f"{STOPPED_BELOW} {cfg.max_levels} levels below the "
                     f"threshold (the last level's margin quantile {gamma:.4g} < 0); raise "
                     "estimate.max_levels or --budget")
    cov = math.sqrt(var) if math.isfinite(var) else math.inf
    if p > 0 and math.isfinite(cov):
        sl = math.sqrt(math.log1p(cov * cov))
        lo = min(p * math.exp(-1.959963984540054 * sl), 1.0)
        hi = min(p * math.exp(1.959963984540054 * sl), 1.0)
    else:  # a probability's interval never leaves [0, 1]
        lo, hi = 0.0, 1.0
        warns.append("no failure seen at the last level: the estimate is 0 and the interval "
                     "[0, 1]; raise --budget or estimate.max_levels")
    return SubsetResult(p=p, cov=cov, lo=lo, hi=hi, n_evaluated=used, levels=tuple(levels),
                        reached=reached, warnings=tuple(warns), failure_lineages=fail_roots)


def subset_proposal(key, evaluate: Evaluate, basis, threshold: float, config=None):
    """Adapt a one-component defensive mean-shift mixture by subset simulation's levels
    (``method = "subset-is"`` of ``mcjax estimate``, one failure mode).

    The levels run as in :func:`subset_simulation` (n = ``config.n_per_level``, p0 =
    ``config.rho``, at most ``config.max_levels`` MCMC levels) until one reaches the
    threshold. Their populations are samples of p( . | F_i), so the failures of the last
    level are draws of p( . | F), whose mean is the cross-entropy optimal shift (CE3) without
    any weights; the shift is that mean projected on ``basis`` (mu = B B^T mean). Without a
    failure at the last level, the mean of its n p0 most critical states stands in (a warning
    says so). The MCMC finds failure domains a mean-shift iteration cannot walk to (a
    conjunction of an SV's braking and a later acceleration, say); the proposal is then
    only a proposal: the fresh-batch estimate stays unbiased and its diagnostics judge it.
    Returns a :class:`mcjax.rare.ce.CEResult` (one level record per subset level).
    """
    from mcjax.rare.ce import _QUANTILES, CEConfig, CELevel, CEResult
    from mcjax.rare.proposal import MixtureProposal, identity_basis

    cfg = config or CEConfig()
    basis = identity_basis(basis) if isinstance(basis, int) else basis
    b = basis.matrix()
    thr = float(thresholds(threshold, 1)[0])
    pops: list[tuple[np.ndarray, np.ndarray]] = []

    def on_level(lev, z, m):
        pops.append((np.array(z), np.array(m)))

    res = subset_simulation(key, evaluate, basis.d, thr,
                            SubsetConfig(n_per_level=cfg.n_per_level, p0=cfg.rho,
                                         max_levels=cfg.max_levels), on_level=on_level)
    hist = []
    log_p = 0.0
    for (z, m), lv in zip(pops, res.levels, strict=True):
        fail = m >= 0
        s = m + thr
        theta = b.T @ z.mean(axis=0)
        hist.append(CELevel(mode=0, level=lv.level, gamma=lv.gamma + thr, smoothing=math.nan,
                            quantiles=tuple(float(v) for v in
                                            (*np.quantile(s, _QUANTILES), s.max())),
                            theta=tuple(float(v) for v in theta), n_evaluated=lv.n_evaluated,
                            elite=int(fail.sum()), ess=math.nan,
                            p_level=math.exp(log_p) * float(fail.mean())))
        log_p += math.log(lv.p_level) if lv.p_level > 0 else -math.inf
    warns = list(res.warnings)
    z, m = pops[-1]
    fail = m >= 0
    if fail.any():
        target = z[fail].mean(axis=0)
    else:
        nc = max(2, round(len(m) * cfg.rho))
        target = z[np.argsort(-m, kind="stable")[:nc]].mean(axis=0)
        warns.append(f"no failure at subset level {res.levels[-1].level}: the shift is the mean "
                     "of its most critical states")
    theta = b.T @ target
    prop = (MixtureProposal.nominal(basis) if not theta.any() else
            MixtureProposal(basis=basis, thetas=(tuple(float(v) for v in theta),),
                            alpha=cfg.alpha, labels=("mode0",)))
    return CEResult(proposal=prop, history=tuple(hist), n_evaluated=res.n_evaluated,
                    reached=(res.reached,), p_modes=(res.p,), warnings=tuple(warns))
