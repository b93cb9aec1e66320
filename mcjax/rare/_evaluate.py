"""The batch-evaluation callback contract shared by the adaptation, the estimation and subset
simulation.

``evaluate(z: f[n, d]) -> scores f[n] or f[n, K]`` is a plain Python callable (it may run a
process pool of closed-loop episodes; it is never traced by JAX). Column k is failure mode
k's continuous score; **failure of mode k is score_k >= threshold_k** (a limit-state g <= 0
is passed as score = -g, threshold 0). The episode fails if any mode fails.

A callback with the attribute ``takes_log_weight = True`` is called as
``evaluate(z, log_w)`` with the log-weights f[n] of the draws under the proposal they came
from (so that it can record them, e.g. beside each closed-loop episode's row); ``log_w`` is
None where the draws carry no weight (subset simulation).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

__all__ = ["Evaluate", "call", "thresholds"]

Evaluate = Callable[[np.ndarray], np.ndarray]


def call(evaluate: Evaluate, z: np.ndarray, log_w: np.ndarray | None = None) -> np.ndarray:
    """Scores f[n, K] of z f[n, d] (a 1-D result is one mode); refuses a wrong shape or NaN."""
    z = np.ascontiguousarray(z, np.float64)
    if getattr(evaluate, "takes_log_weight", False):
        lw = None if log_w is None else np.asarray(log_w, np.float64).reshape(-1)
        s = np.asarray(evaluate(z, lw), np.float64)
    else:
        s = np.asarray(evaluate(z), np.float64)
    if s.ndim == 1:
        s = s[:, None]
    if s.ndim != 2 or s.shape[0] != z.shape[0]:
        raise ValueError(f"evaluate returned scores of shape {s.shape} for z of shape {z.shape}"
                         " (expected [n] or [n, K])")
    bad = int(np.sum(~np.isfinite(s).all(axis=1)))
    if bad:
        raise ValueError(f"evaluate returned non-finite scores for {bad} of {len(s)} episodes")
    return s


def thresholds(threshold: float | Sequence[float], k: int) -> np.ndarray:
    """Per-mode thresholds f[K] from a scalar (shared) or a sequence of K."""
    t = np.asarray(threshold, np.float64).reshape(-1)
    if t.size == 1:
        t = np.full(k, t[0])
    if t.size != k or not np.all(np.isfinite(t)):
        raise ValueError(f"threshold must be finite, one value or one per mode ({k}), got "
                         f"{np.asarray(threshold).tolist()}")
    return t
