"""Adaptation by design points of a local linear fit (``method = "design"``).

Cross-entropy moves the shift by the elite's mean each level, so its progress per level
scales with rho^2, the squared correlation between the score and the shift basis: with a
score that depends weakly on each of many inputs (a closed-loop gap that every SV sample
moves a little), rho ~ 0.2-0.4 and CE needs tens of levels. The design-point iteration uses
the same batches differently: at level t it draws n from q_t = alpha p + (1 - alpha)
N(B theta_t, I), fits the score by least squares on y = B^T z,

    score ~ c + g^T y + r,  r ~ N(0, s_r^2) the part the basis does not explain      (D1)

and moves to the most likely failure point of that model: in the space of (y, r / s_r) the
failure set is the half-space c + g^T y + s_r e >= threshold, whose point closest to the
origin has the y-part (FORM's design point, the residual counted as one more standard
input, so a score the basis explains poorly is not pushed past its failures)

    theta_{t+1} = g (threshold - c) / (|g|^2 + s_r^2),  |theta_{t+1} - theta_t| <= 4  (D2)

It stops when at least ``rho`` of a level's episodes fail (the proposal covers the failure
domain) and the last two shifts agree to ``tol``, or after ``max_levels``. A linear score
converges in one or two levels; for a noisy or curved one (D1) averages the noise over the
batch, and the frozen proposal is only a proposal: the estimate stays unbiased (defensive
mixture) and its diagnostics say whether it can be trusted.
"""

from __future__ import annotations

import math

import jax
import numpy as np

from mcjax.rare._evaluate import Evaluate, call, thresholds
from mcjax.rare._x64 import x64
from mcjax.rare.ce import CEConfig, CELevel, CEResult
from mcjax.rare.proposal import Basis, MixtureProposal, identity_basis

__all__ = ["design_point"]

MAX_STEP = 4.0
TOL = 0.25


def design_point(key, evaluate: Evaluate, basis: Basis | int, threshold: float,
                 config: CEConfig | None = None) -> CEResult:
    """Adapt a one-component defensive mixture by (D1)-(D2) (one failure mode)."""
    cfg = config or CEConfig()
    basis = identity_basis(basis) if isinstance(basis, int) else basis
    n, m = cfg.n_per_level, basis.m
    b = basis.matrix()
    theta = np.zeros(m)
    hist: list[CELevel] = []
    warns: list[str] = []
    used = 0
    reached = False
    thr = None
    for t in range(cfg.max_levels):
        prop = (MixtureProposal.nominal(basis) if not theta.any() else
                MixtureProposal(basis=basis, thetas=(tuple(theta),), alpha=cfg.alpha))
        with x64():
            z, lw = prop.sample(jax.random.fold_in(key, t), n)
        s = call(evaluate, z, lw)
        if s.shape[1] != 1:
            raise ValueError("design_point: one failure mode (one score column) only")
        s = s[:, 0]
        thr = float(thresholds(threshold, 1)[0]) if thr is None else thr
        used += n
        y = z @ b
        fail = s >= thr
        w = np.exp(lw)
        x = np.c_[np.ones(n), y]
        coef, *_ = np.linalg.lstsq(x, s, rcond=None)
        c, g = float(coef[0]), coef[1:]
        resid = s - x @ coef
        g2 = float(g @ g) + float(resid.var())
        new = theta if g2 == 0 else g * (thr - c) / g2
        step = new - theta
        norm = float(np.linalg.norm(step))
        if norm > MAX_STEP:
            new = theta + step * (MAX_STEP / norm)
        r2 = 1.0 - float(resid.var() / s.var()) if s.var() > 0 else 0.0
        hist.append(CELevel(mode=0, level=t, gamma=math.nan, smoothing=r2,
                            quantiles=tuple(float(v) for v in
                                            (*np.quantile(s, (0.5, 0.9, 0.99)), s.max())),
                            theta=tuple(float(v) for v in new), n_evaluated=n,
                            elite=int(fail.sum()), ess=math.nan,
                            p_level=float(np.mean(np.where(fail, w, 0.0)))))
        done = fail.mean() >= cfg.rho and np.linalg.norm(new - theta) <= TOL
        if done:
            reached = True
            break
        theta = new
    if not reached:
        warns.append(f"mode 0: the design-point iteration did not settle in {cfg.max_levels} "
                     f"levels ({hist[-1].elite} of {n} failures at the last); the proposal "
                     "may not cover the failure domain (raise estimate.max_levels or --budget, "
                     "or try --method subset)")
    if hist and hist[-1].smoothing < 0.1:
        warns.append(f"mode 0: the linear fit explains R^2 = {hist[-1].smoothing:.2f} of the "
                     "score at the last level: the design point is a rough guide (a score "
                     "closer to the event, or --method subset, may do better)")
    prop = (MixtureProposal.nominal(basis) if not theta.any() else
            MixtureProposal(basis=basis, thetas=(tuple(theta),), alpha=cfg.alpha,
                            labels=("mode0",)))
    return CEResult(proposal=prop, history=tuple(hist), n_evaluated=used, reached=(reached,),
                    p_modes=(hist[-1].p_level,), warnings=tuple(warns))
