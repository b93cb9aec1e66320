"""Scoped float64 for the rare-event side.

Log-weights of order -20 (p = 1e-7 is e^-16) and sums of 10^4 of them need float64, but
importing mcjax must not flip JAX's process-wide flag: every public function of
:mod:`mcjax.rare` enters :func:`x64` around its JAX work (``jax.enable_x64`` is a context
manager; jit caches are keyed on it, so a function traced inside it stays float64).
"""

from __future__ import annotations

import jax

__all__ = ["x64", "F64"]

F64 = "float64"


def x64():
    """Context manager: JAX float64 inside, the caller's setting restored on exit."""
    return jax.enable_x64(True)
