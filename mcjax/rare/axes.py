"""Cross-entropy adaptation of a mixture of one-direction shifts (``method = "axes"``).

The family: one component per basis column b_j and sign, each shifting only along its own
column,

    q = alpha p + (1 - alpha) sum_k pi_k N(c_k s_k b_{j(k)}, I),   c_k >= 0, s_k = +-1,  (A1)

k = (j, sign), 2 m components. Why: a failure domain that is a *union* over time steps of
"one input is extreme" (an SV's single hard acceleration at any of several steps) has no
good single mean shift: the mean of its failures lies between the modes, where few of them
are. A component here costs exp(c_k^2) alone (its shift has norm c_k), and the mixture keeps
every mode it has seen at its share pi_k.

Multilevel CE with one expectation-maximisation step a level (the mixture form of CE3):

    level t: draw n from q_t (level 0: from p), scores s, w = p / q_t,
             gamma_t = min(threshold, (1 - rho)-quantile of s),  W_i = w_i 1{s_i >= gamma_t}
             r_ik = pi_k N(z_i; mu_k, I) / sum_l pi_l N(z_i; mu_l, I)   (the current
                    components; at level 0 a prior with every c_k = Phi^-1(1 - rho))
             pi_k ∝ sum_i W_i r_ik,  c_k = max(0, sum_i W_i r_ik x_ik / sum_i W_i r_ik),
             x_ik = s_k b_j^T z_i                                                     (A2)

then the shares are smoothed, pi <- (pi_fit + pi_prev) / 2, floored at ``min_mix / (2 m)``
and renormalised. Without the smoothing a mode that drew few elite samples at one level is
drawn less at the next, and can vanish for good, and a run that has lost a mode
underestimates p (tests/test_rare_core.py keeps 80 adaptations on the union of
docs/rare_events.md §1 where that happened). The floor keeps a little mass on every
component. Stop when gamma_t reaches the threshold (that level's update is
fitted to the failure domain itself) or after ``max_levels``. The weights W keep the target
the nominal conditional law at every level, as in plain CE.
"""

from __future__ import annotations

import math

import jax
import numpy as np
from scipy.special import logsumexp
from scipy.stats import norm

from mcjax.rare._evaluate import Evaluate, call, thresholds
from mcjax.rare.ce import _QUANTILES, CEConfig, CELevel, CEResult
from mcjax.rare.proposal import Basis, MixtureProposal, identity_basis

__all__ = ["axis_mixture"]

_SMOOTHING = 0.5   # the previous level's share in pi (A2)


def _log_components(x: np.ndarray, c: np.ndarray, sign: np.ndarray, col: np.ndarray):
    """log N(z; mu_k, I) - log N(z; 0, I) = c_k x_k - c_k^2 / 2 for every sample and
    component: x f[n, m] (the basis coordinates B^T z) -> f[n, 2m]."""
    xs = x[:, col] * sign[None, :]
    return c[None, :] * xs - 0.5 * c[None, :] ** 2, xs


def _proposal(basis: Basis, c, sign, col, pi, alpha) -> MixtureProposal:
    thetas = []
    for ck, sk, j in zip(c, sign, col, strict=True):
        t = np.zeros(basis.m)
        t[j] = sk * ck
        thetas.append(tuple(float(v) for v in t))
    labels = tuple(f"{basis.names[j] if basis.names else j}{'+' if sk > 0 else '-'}"
                   for sk, j in zip(sign, col, strict=True))
    return MixtureProposal(basis=basis, thetas=tuple(thetas), mix=tuple(float(v) for v in pi),
                           alpha=alpha, labels=labels)


def axis_mixture(key, evaluate: Evaluate, basis: Basis | int, threshold: float, config=None):
    """Adapt the mixture (A1) by (A2) for one failure mode ``score >= threshold``.

    evaluate: ``z f[n, d] -> scores f[n]`` (or ``(z, log_w)``-aware, as everywhere in
    :mod:`mcjax.rare`), called once per level on ``config.n_per_level`` episodes.
    Returns a :class:`mcjax.rare.ce.CEResult`; each level's ``theta`` is the mixture's mean
    shift sum_k pi_k c_k s_k e_j (for the figures), ``elite`` its events-or-elite count.
    """
    cfg = config or CEConfig()
    basis = identity_basis(basis) if isinstance(basis, int) else basis
    b = basis.matrix()
    thr = float(thresholds(threshold, 1)[0])
    m = basis.m
    col = np.tile(np.arange(m), 2)
    sign = np.repeat([1.0, -1.0], m)
    nk = 2 * m
    c = np.full(nk, float(norm.ppf(1.0 - cfg.rho)))
    pi = np.full(nk, 1.0 / nk)
    prop = MixtureProposal.nominal(basis)
    hist: list = []
    warns: list[str] = []
    used = 0
    reached = False
    p_level = math.nan
    floor = cfg.min_mix / nk
    for lev in range(cfg.max_levels):
        z, log_w = prop.sample(jax.random.fold_in(key, lev), cfg.n_per_level)
        s2 = call(evaluate, z, log_w)
        if s2.shape[1] != 1:
            raise ValueError(f"axis_mixture: one failure mode, got scores of shape {s2.shape}")
        s = s2[:, 0]
        used += len(s)
        gamma = min(thr, float(np.quantile(s, 1.0 - cfg.rho)))
        elite = s >= gamma
        p_level = float(np.mean(np.where(s >= thr, np.exp(log_w), 0.0)))
        x = z @ b
        lc, xs = _log_components(x, c, sign, col)
        lr = lc + np.log(pi)[None, :]
        lr -= logsumexp(lr, axis=1, keepdims=True)
        # the elite is never empty (gamma <= a quantile of s), so some W_i = 1 after scaling
        lW = np.where(elite, log_w, -np.inf)
        a = np.exp(lW - np.max(lW))[:, None] * np.exp(lr)    # W_i r_ik, f[n, 2m]
        mass = a.sum(axis=0)
        has = mass > 0   # a component no elite sample is responsible for keeps its shift
        c = np.where(has, np.maximum(0.0, (a * xs).sum(axis=0) / np.where(has, mass, 1.0)), c)
        pi = (1.0 - _SMOOTHING) * mass / mass.sum() + _SMOOTHING * pi
        pi = np.maximum(pi, floor)
        pi /= pi.sum()
        prop = _proposal(basis, c, sign, col, pi, cfg.alpha)
        mean = np.zeros(m)
        np.add.at(mean, col, pi * c * sign)
        qs = np.quantile(s, _QUANTILES)
        hist.append(CELevel(mode=0, level=lev, gamma=gamma, smoothing=math.nan,
                            quantiles=(*(float(v) for v in qs), float(s.max())),
                            theta=tuple(float(v) for v in mean), n_evaluated=len(s),
                            elite=int(elite.sum()), ess=math.nan, p_level=p_level))
        if gamma >= thr:
            reached = True
            break
    if not reached:
        warns.append(f"the axis mixture did not reach the threshold in {cfg.max_levels} "
                     f"levels (last level {hist[-1].gamma:.4g} < {thr:.4g}); raise "
                     "estimate.max_levels or --budget, or try --method subset")
    return CEResult(proposal=prop, history=tuple(hist), n_evaluated=used, reached=(reached,),
                    p_modes=(p_level,), warnings=tuple(warns))
