"""Cross-entropy adaptation of the defensive mean-shift mixture (:mod:`mcjax.rare.proposal`).

Failure of mode k is ``score_k >= threshold_k`` (see :mod:`mcjax.rare._evaluate`). For each
mode, a multilevel CE run (Rubinstein & Kroese 2004; Papaioannou et al. 2019, Sec. 3):

    level t: draw n from q_t = alpha p + (1 - alpha) N(B theta_t, I), evaluate (the callback),
             gamma_t = min(threshold, (1 - rho)-quantile of the scores),               (CE1)
             W_i = w(z_i) 1{s_i >= gamma_t},   w = p / q_t                             (CE2)
             theta_{t+1} = B^T (sum_i W_i z_i / sum_i W_i)                             (CE3)
    stop when gamma_t = threshold (theta_{t+1} is then fitted to the failure domain
    itself) or after ``max_levels``.

(CE3) is the closed-form minimiser of the cross entropy between the (level-t) optimal
density p 1{s >= gamma_t} / P and the mean-shift family restricted to span(B), B orthonormal.
The likelihood ratio W keeps every level's target the *nominal* conditional law, so noise in
a level's shift is not carried into the next one (an unweighted elite mean random-walks).

``method="ice"``: improved CE (Papaioannou, Geyer & Straub 2019, Eqs. 17-21): the indicator
is smoothed as Phi(-g / sigma) with g = threshold - score, and sigma_t in (0, sigma_{t-1}) is
chosen so that the c.o.v. of the weights W_i = Phi(-g_i / sigma_t) w_i equals
``cov_target`` (1.5); all n samples enter the update, not only the elite; stop when the
c.o.v. of 1{g <= 0} / Phi(-g / sigma_t) is <= ``cov_target``. Robust where plain CE stalls
(few distinct score values), at the price of more levels.

Several failure modes: one CE run per mode (column of the scores), all sharing the level-0
batch drawn from p. The runs' shifts become the components of one mixture with
pi_k proportional to the mode's probability estimated at its last level: for disjoint modes
the zero-variance density p 1_F / P(F) is exactly sum_k (P_k / P) p 1_{F_k} / P_k (CE4); a
floor ``min_mix / K`` keeps a mode that looked negligible in the mixture.

Every evaluation is counted (``n_evaluated``): the "episodes used" include the adaptation.
Sampling, weights and updates are JAX (float64, vmapped over independent repeats, see
:func:`cross_entropy_repeats`); only ``evaluate`` runs outside JAX.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import log_ndtr

from mcjax.rare import proposal as _prop
from mcjax.rare._evaluate import Evaluate, call, thresholds
from mcjax.rare._json import plain
from mcjax.rare._x64 import x64
from mcjax.rare.proposal import Basis, MixtureProposal

__all__ = ["CEConfig", "CELevel", "CEResult", "cross_entropy", "cross_entropy_repeats"]

_METHODS = ("ce", "ice")
_QUANTILES = (0.5, 0.9, 0.99)


@dataclass(frozen=True, kw_only=True)
class CEConfig:
    """Settings of the CE adaptation.

    n_per_level: episodes per level (rho * n is the elite size; keep rho * n >> m).
    rho: elite fraction (0.1 is the usual choice: ~log(1/p)/log(10) levels).
    max_levels: levels per mode before giving up (a warning says so).
    alpha: defensive weight of p in every level's and in the final mixture (weights <= 1/alpha).
    method: "ice" (improved CE, the default) or "ce" (plain multilevel). Measured on the
        linear limit state in the 15-dim span of a time-block basis at n = 500 (1000 runs
        each): iCE's fresh-batch relative variances n Var(p_hat) / p^2 were 4.9 / 7.3 / 9.2 at
        p = 1e-3 / 1e-5 / 1e-7 (optimal shift: 3.5 / 4.8 / 5.9), plain CE's 5.6 / 10 / 37
        (its elite weights degenerate at the later levels).
    cov_target: iCE's target c.o.v. of the weights (1.5 in Papaioannou et al. 2019).
    min_mix: a mode's mixture share is at least min_mix / K.
    """

    n_per_level: int = 500
    rho: float = 0.1
    max_levels: int = 15
    alpha: float = 0.1
    method: str = "ice"
    cov_target: float = 1.5
    min_mix: float = 0.05

    def __post_init__(self):
        if not isinstance(self.n_per_level, int) or self.n_per_level < 20:
            raise ValueError(f"CEConfig.n_per_level must be an int >= 20, got "
                             f"{self.n_per_level!r}")
        if not 0.0 < self.rho < 0.5:
            raise ValueError(f"CEConfig.rho must be in (0, 0.5), got {self.rho!r}")
        if self.rho * self.n_per_level < 5:
            raise ValueError(f"CEConfig.rho * n_per_level must be >= 5 elite samples, got "
                             f"{self.rho * self.n_per_level}")
        if not isinstance(self.max_levels, int) or self.max_levels < 1:
            raise ValueError(f"CEConfig.max_levels must be a positive int, got "
                             f"{self.max_levels!r}")
        if not 0.0 < self.alpha < 1.0:
            raise ValueError(f"CEConfig.alpha must be in (0, 1), got {self.alpha!r}")
        if self.method not in _METHODS:
            raise ValueError(f"CEConfig.method must be one of {_METHODS}, got {self.method!r}")
        if not self.cov_target > 0:
            raise ValueError(f"CEConfig.cov_target must be > 0, got {self.cov_target!r}")
        if not 0.0 <= self.min_mix < 1.0:
            raise ValueError(f"CEConfig.min_mix must be in [0, 1), got {self.min_mix!r}")


class CELevel(NamedTuple):
    """One level of one mode's run, for the manifest and the figures.

    gamma: the intermediate level (CE1) (NaN for iCE); smoothing: iCE's sigma_t (NaN for CE);
    quantiles: the scores' (0.5, 0.9, 0.99) quantiles and max; theta: the shift fitted at this
    level (CE3), used by the next; n_evaluated: episodes of this level; elite: samples with
    nonzero update weight; ess: effective sample size of the update weights; p_level: the
    IS estimate of P(score >= threshold) from this level's batch.
    """

    mode: int
    level: int
    gamma: float
    smoothing: float
    quantiles: tuple[float, ...]
    theta: tuple[float, ...]
    n_evaluated: int
    elite: int
    ess: float
    p_level: float

    def to_dict(self) -> dict[str, Any]:
        return plain(self._asdict())


@dataclass(frozen=True)
class CEResult:
    """The frozen proposal and how it was found.

    proposal: the mixture, one component per mode (labels ``"mode{k}"``); history: every
    level of every mode; n_evaluated: all episodes spent; reached: per mode, whether gamma
    reached the threshold; p_modes: per mode, the last level's IS estimate (used for pi_k, not
    for reporting: estimate from a fresh batch); warnings: one line each.
    """

    proposal: MixtureProposal
    history: tuple[CELevel, ...]
    n_evaluated: int
    reached: tuple[bool, ...]
    p_modes: tuple[float, ...]
    warnings: tuple[str, ...]

    def to_dict(self) -> dict[str, Any]:
        return plain({"proposal": self.proposal.to_dict(),
                      "history": [h.to_dict() for h in self.history],
                      "n_evaluated": self.n_evaluated, "reached": self.reached,
                      "p_modes": self.p_modes, "warnings": self.warnings})


# --------------------------------------------------------------------------- level updates


class _Step(NamedTuple):
    theta: jax.Array      # f[m]
    gamma: jax.Array      # scalar
    smoothing: jax.Array  # scalar
    ess: jax.Array
    elite: jax.Array
    p_level: jax.Array
    done: jax.Array       # bool
    quantiles: jax.Array  # f[4]


def _fit(log_W, z, b):
    """Self-normalised weighted mean of z projected on the basis (CE3): f[m]."""
    W = jax.nn.softmax(log_W)
    return (W @ z) @ b, 1.0 / jnp.sum(W * W), jnp.sum(jnp.isfinite(log_W))


def _quantiles(s):
    return jnp.concatenate([jnp.quantile(s, jnp.array(_QUANTILES)), jnp.max(s)[None]])


def _ce_step(z, s, log_w, threshold, b, rho, sigma_prev, cov_target):
    """Plain multilevel CE (CE1-CE3) on one run: z f[n, d], s f[n], log_w f[n]."""
    del sigma_prev, cov_target
    gamma = jnp.minimum(threshold, jnp.quantile(s, 1.0 - rho))
    elite = s >= gamma
    theta, ess, n_el = _fit(jnp.where(elite, log_w, -jnp.inf), z, b)
    p_level = jnp.mean(jnp.where(s >= threshold, jnp.exp(log_w), 0.0))
    return _Step(theta, gamma, jnp.nan, ess, n_el, p_level, gamma >= threshold, _quantiles(s))


def _cov(log_W):
    """c.o.v. of exp(log_W) (log-space, overflow-free)."""
    W = jnp.exp(log_W - jnp.max(log_W))
    return jnp.std(W) / jnp.mean(W)


def _ice_step(z, s, log_w, threshold, b, rho, sigma_prev, cov_target):
    """Improved CE (Papaioannou et al. 2019, Eqs. 17-21) on one run."""
    del rho
    g = threshold - s
    fail = g <= 0
    # convergence (their Eq. 21): c.o.v. of 1{g<=0} / Phi(-g/sigma_prev) over the samples
    ratio = jnp.where(fail, -log_ndtr(-g / sigma_prev), -jnp.inf)
    done = jnp.any(fail) & (_cov(ratio) <= cov_target)
    # sigma_t in (0, sigma_prev]: c.o.v. of Phi(-g/sigma) w decreases in sigma; bisect log sigma
    scale = jnp.std(g) + jnp.mean(jnp.abs(g)) + 1e-12
    lo = jnp.log(scale * 1e-8)
    hi = jnp.log(jnp.minimum(sigma_prev, scale * 1e8))

    def excess(log_sig):
        # Phi(-g/sigma) = erfc(g / (sigma sqrt 2)) / 2; c.o.v. is scale-free, so the 1/2 and
        # w's common factor drop out (erfc is ~20x cheaper than log_ndtr on CPU)
        W = jax.lax.erfc(g / (jnp.exp(log_sig) * jnp.sqrt(2.0))) * jnp.exp(log_w - jnp.max(log_w))
        W = W / jnp.max(W)   # tiny W (1e-296) would underflow in the variance
        val = jnp.std(W) / jnp.mean(W) - cov_target
        return jnp.where(jnp.isfinite(val), val, jnp.inf)   # all underflowed: sigma too small

    def body(_, bounds):
        a, c = bounds
        mid = 0.5 * (a + c)
        big = excess(mid) > 0   # too little smoothing: raise sigma
        return jnp.where(big, mid, a), jnp.where(big, c, mid)

    a, c = jax.lax.fori_loop(0, 40, body, (lo, hi))   # 37 nats of range to ~1e-10
    log_sig = jnp.where(excess(hi) > 0, hi, c)
    sigma = jnp.exp(log_sig)
    log_W = jnp.where(done, jnp.where(fail, log_w, -jnp.inf), log_ndtr(-g / sigma) + log_w)
    theta, ess, n_el = _fit(log_W, z, b)
    p_level = jnp.mean(jnp.where(fail, jnp.exp(log_w), 0.0))
    return _Step(theta, jnp.nan, sigma, ess, n_el, p_level, done, _quantiles(s))


@partial(jax.jit, static_argnames=("method",))
def _steps(z, s, log_w, threshold, b, rho, sigma_prev, cov_target, method):
    """One level of R runs in lockstep: z f[R, n, d], s f[R, n], log_w f[R, n]."""
    step = _ice_step if method == "ice" else _ce_step
    return jax.vmap(step, in_axes=(0, 0, 0, None, None, None, 0, None))(
        z, s, log_w, threshold, b, rho, sigma_prev, cov_target)


@partial(jax.jit, static_argnums=1)
def _sample_many(keys, n, means, alpha):
    """n draws for each of R runs, one component each: means f[R, d] -> z f[R, n, d].

    ``lax.map`` over the runs, not ``vmap``: XLA-CPU compiles a vmapped threefry ~5x slower
    (20 s for R = 250) for the same run time.
    """
    one = jnp.zeros((1,), means.dtype)
    return jax.lax.map(lambda a: _prop.sample(a[0], n, a[1][None], one, alpha), (keys, means))


@jax.jit
def _fold_keys(keys, i, j):
    """fold_in(fold_in(key, i), j) for every key of keys f[R]."""
    return jax.vmap(lambda k: jax.random.fold_in(jax.random.fold_in(k, i), j))(keys)


# --------------------------------------------------------------------------- drivers


def _key_data(keys):
    keys = jnp.asarray(keys)
    if jnp.issubdtype(keys.dtype, jax.dtypes.prng_key):
        return keys
    return keys.astype(jnp.uint32)


def cross_entropy(key, evaluate: Evaluate, basis: Basis | int,
                  threshold: float | list[float], config: CEConfig | None = None) -> CEResult:
    """Adapt a proposal by CE, one run per failure mode (see the module docstring).

    key: a jax PRNG key; evaluate: ``z f[n, d] -> scores f[n] or f[n, K]`` (failure:
    score >= threshold); basis: the shift basis (an int d means the identity basis of R^d);
    threshold: one per mode or shared. Returns the frozen proposal and the per-level history.
    """
    with x64():
        keys = jnp.stack([_key_data(key)])
    return cross_entropy_repeats(keys, evaluate, basis, threshold, config)[0]


def cross_entropy_repeats(keys, evaluate: Evaluate, basis: Basis | int,
                          threshold: float | list[float],
                          config: CEConfig | None = None) -> list[CEResult]:
    """R independent CE adaptations in lockstep (for validation studies): keys f[R] (or
    u32[R, 2]). Each level calls ``evaluate`` once on the stacked z f[R_active * n, d] of the
    runs still adapting, so a vectorised callback serves all repeats at once. Returns one
    :class:`CEResult` per key; run r equals :func:`cross_entropy` with ``keys[r]``.
    """
    cfg = config or CEConfig()
    basis = _prop.identity_basis(basis) if isinstance(basis, int) else basis
    n, d, m = cfg.n_per_level, basis.d, basis.m
    with x64():
        keys = _key_data(keys)
        R = keys.shape[0]
        b = jnp.asarray(basis.matrix())
        alpha = jnp.asarray(cfg.alpha, jnp.float64)
        # level 0: p itself (theta = 0), shared by every mode's run
        k0 = _fold_keys(keys, 0, 0)
        z0, _, lw0 = _sample_many(k0, n, jnp.zeros((R, d)), alpha)
        s0 = call(evaluate, np.asarray(z0).reshape(R * n, d), np.asarray(lw0).reshape(-1))
        K = s0.shape[1]
        s0 = s0.reshape(R, n, K)
        thr = thresholds(threshold, K)
        used = np.full(R, n)
        hist: list[list[CELevel]] = [[] for _ in range(R)]
        thetas = np.zeros((R, K, m))
        reached = np.zeros((R, K), bool)
        p_modes = np.zeros((R, K))
        warns: list[list[str]] = [[] for _ in range(R)]
        for k in range(K):
            theta = np.zeros((R, m))
            sigma = np.full(R, np.inf)
            active = np.ones(R, bool)
            z, s, lw = z0, jnp.asarray(s0[:, :, k]), lw0
            for t in range(cfg.max_levels):
                st = _steps(z, s, lw, thr[k], b, cfg.rho, jnp.asarray(sigma), cfg.cov_target,
                            cfg.method)
                st = jax.tree_util.tree_map(np.asarray, st)
                q = np.asarray(st.quantiles)
                for r in np.flatnonzero(active):
                    hist[r].append(CELevel(
                        mode=k, level=t, gamma=float(st.gamma[r]),
                        smoothing=float(st.smoothing[r]), quantiles=tuple(map(float, q[r])),
                        theta=tuple(map(float, st.theta[r])), n_evaluated=n,
                        elite=int(st.elite[r]), ess=float(st.ess[r]),
                        p_level=float(st.p_level[r])))
                    if st.ess[r] < m:
                        warns[r].append(
                            f"mode {k} level {t}: update ESS {st.ess[r]:.1f} < m = {m} shift "
                            "parameters: the shift is noise-dominated (use a lower-dimensional "
                            "basis or more episodes per level)")
                theta = np.where(active[:, None], st.theta, theta)
                sigma = np.where(active, st.smoothing, sigma)
                p_modes[:, k] = np.where(active, st.p_level, p_modes[:, k])
                newly = active & st.done
                reached[newly, k] = True
                active = active & ~st.done
                if not active.any() or t == cfg.max_levels - 1:
                    break
                # next level: every run is sampled (fixed shapes: one compilation), only the
                # runs still adapting are evaluated and counted
                idx = np.flatnonzero(active)
                kk = _fold_keys(keys, 1 + k, 1 + t)
                z, _, lw = _sample_many(kk, n, jnp.asarray(theta @ basis.matrix().T), alpha)
                sa = call(evaluate, np.asarray(z)[idx].reshape(len(idx) * n, d),
                          np.asarray(lw)[idx].reshape(-1))
                if sa.shape[1] != K:
                    raise ValueError(f"evaluate returned {sa.shape[1]} score columns, the "
                                     f"first batch had {K}")
                used[idx] += n
                sf = np.zeros((R, n))
                sf[idx] = sa[:, k].reshape(len(idx), n)
                s = jnp.asarray(sf)
            thetas[:, k] = theta
            for r in np.flatnonzero(~reached[:, k]):
                last = hist[r][-1]
                warns[r].append(f"mode {k}: CE stopped after {cfg.max_levels} levels below the "
                                f"threshold (score 0.9-quantile {last.quantiles[1]:.4g} < "
                                f"{thr[k]:.4g}); the proposal may not cover this mode (raise "
                                "estimate.max_levels or --budget, or try --method subset)")
    out = []
    for r in range(R):
        share = p_modes[r] / p_modes[r].sum() if p_modes[r].sum() > 0 else np.full(K, 1.0 / K)
        share = np.maximum(share, cfg.min_mix / K)
        comps = tuple(tuple(map(float, thetas[r, k])) for k in range(K))
        prop = MixtureProposal(basis=basis, thetas=comps, mix=tuple(share / share.sum()),
                               alpha=cfg.alpha, labels=tuple(f"mode{k}" for k in range(K)))
        out.append(CEResult(proposal=prop, history=tuple(hist[r]), n_evaluated=int(used[r]),
                            reached=tuple(bool(v) for v in reached[r]),
                            p_modes=tuple(float(v) for v in p_modes[r]),
                            warnings=tuple(dict.fromkeys(warns[r]))))
    return out
