"""Pareto k-hat of a weight tail (PSIS diagnostic, Vehtari et al. 2024, JMLR 25(72)).

The generalized Pareto distribution GPD(k, sigma), F(x) = 1 - (1 + k x / sigma)^(-1/k), is
fitted to the exceedances of the M = min(n/5, 3 sqrt(n)) largest weights over the next one
(Vehtari et al., Sec. 3). The fit is the profile-posterior estimator of Zhang & Stephens
(2009, Technometrics 51(3)): with b = -k / sigma, the profile MLE of the shape given b is

    k(b) = mean_i log(1 - b x_i)                                                     (ZS1)

and the profile log-likelihood l(b) = M (log(-b / k(b)) - k(b) - 1)                     (ZS2)

is integrated over a grid of G = 30 + floor(sqrt(M)) values

    b_j = 1/x_(M) + (1 - sqrt(G / (j - 1/2))) / (3 x_(floor(M/4 + 1/2))),  j = 1..G    (ZS3)

with posterior weights softmax(l(b_j)); b_hat = sum_j w_j b_j, k_hat = k(b_hat),
sigma_hat = -k_hat / b_hat. Vehtari et al. then shrink k_hat towards 0.5 with a weakly
informative prior worth 10 observations: k <- (M k + 10 * 0.5) / (M + 10).

k_hat < 0.5: finite variance, the CLT holds; 0.5-0.7: finite variance but slow convergence;
> 0.7: the estimate and its interval cannot be trusted. Numpy (a per-estimate diagnostic on a
data-dependent tail size; nothing here is worth tracing).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["gpd_fit", "pareto_khat", "tail_size"]


def gpd_fit(x) -> tuple[float, float]:
    """Zhang-Stephens estimate (ZS1-ZS3) of GPD(k, sigma) from exceedances x >= 0, f[M]
    (no prior adjustment). Returns (k, sigma)."""
    x = np.sort(np.asarray(x, np.float64).ravel())
    n = x.size
    if n < 5 or not np.all(np.isfinite(x)) or x[0] < 0:
        raise ValueError(f"gpd_fit: x must hold >= 5 finite values >= 0, got {n} values, "
                         f"min {x.min() if n else None}")
    scale = x[-1]
    if scale <= 0:
        return math.nan, math.nan
    xs = x / scale  # shape is scale-free; keeps log1p well conditioned
    g = 30 + int(math.sqrt(n))
    j = np.arange(1, g + 1, dtype=np.float64)
    quart = xs[max(int(math.floor(n / 4 + 0.5)) - 1, 0)]
    if quart <= 0:
        quart = xs[xs > 0][0]
    b = 1.0 / xs[-1] + (1.0 - np.sqrt(g / (j - 0.5))) / (3.0 * quart)
    k = np.mean(np.log1p(-b[:, None] * xs[None, :]), axis=1)                  # (ZS1)
    with np.errstate(divide="ignore", invalid="ignore"):
        ll = n * (np.log(-b / k) - k - 1.0)                                      # (ZS2)
    ll = np.where(np.isfinite(ll), ll, -np.inf)
    w = np.exp(ll - ll.max())
    w /= w.sum()
    b_hat = float(np.sum(w * b))
    k_hat = float(np.mean(np.log1p(-b_hat * xs)))
    sigma = -k_hat / b_hat * scale if b_hat != 0 else float(np.mean(x))
    return k_hat, sigma


def tail_size(n: int) -> int:
    """M = min(n/5, 3 sqrt(n)) (Vehtari et al., Sec. 3), floored."""
    return int(math.floor(min(0.2 * n, 3.0 * math.sqrt(n))))


def pareto_khat(log_w, prior: bool = True) -> float:
    """k-hat of the right tail of the weights exp(log_w) f[n] (NaN when n gives M < 5).

    Fits the M largest weights' exceedances over the (M+1)-th largest, then applies Vehtari
    et al.'s prior adjustment (``prior=False`` skips it).
    """
    lw = np.sort(np.asarray(log_w, np.float64).ravel())
    lw = lw[np.isfinite(lw)]
    n = lw.size
    M = tail_size(n)
    if M < 5:
        return math.nan
    w = np.exp(lw - lw[-1])
    x = w[-M:] - w[-M - 1]
    k, _ = gpd_fit(x)
    if prior and math.isfinite(k):
        k = (M * k + 10 * 0.5) / (M + 10)
    return float(k)
