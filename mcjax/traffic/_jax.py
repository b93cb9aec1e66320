"""JAX for the traffic side. Importing this sets nothing: :func:`setup` (called by every
public entry point of :mod:`mcjax.traffic`, the CLI and the test fixtures) enables float64,
which the traffic side needs (positions near 10^3 m, vmapped results compared exactly with
looped ones), and JAX's persistent compilation cache (:mod:`mcjax.cache`)."""

import jax
import jax.numpy as jnp

__all__ = ["jax", "jnp", "setup"]

_DONE = False


def setup() -> None:
    """Enable float64 and the compilation cache, once per process (idempotent)."""
    global _DONE
    if _DONE:
        return
    jax.config.update("jax_enable_x64", True)
    from mcjax.cache import enable_jax_cache

    enable_jax_cache()
    _DONE = True
