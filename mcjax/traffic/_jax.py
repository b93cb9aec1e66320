"""JAX for the traffic side, and the two process-wide JAX settings, neither set on import.

- **float64** is scoped: the traffic side needs it (positions near 10^3 m, vmapped results
  compared exactly with looped ones), and every public entry point of :mod:`mcjax.traffic`
  (``traffic_batch``, ``traffic_for_episodes``, ``traffic_from_record``, ``phase_params``,
  ``make_params``, ``init_params``) runs its JAX work inside :func:`x64`
  (``jax.enable_x64(True)``, a context manager; jit caches are keyed on it, so what is
  traced inside stays float64) and leaves the caller's ``jax_enable_x64`` as it was. A
  caller of the lower-level traced functions (``rollout``, ``occupancy``, ...) wraps its
  calls in ``with x64():`` itself.
- **JAX's persistent compilation cache** cannot be scoped: JAX initialises it once per
  process and then serves every later compilation from it. It is therefore opt-in at the
  entry points: :func:`mcjax.cache.enable_jax_cache`. The mcjax command line's own process
  opts in (:func:`mcjax.cache.use_jax_cache_if_cli`, called by the traffic entry points);
  a program that imports mcjax gets it only by calling ``enable_jax_cache()``.

:func:`setup` sets both process-wide, for entry points that want them for all their JAX
code (the test fixtures).
"""

import jax
import jax.numpy as jnp

__all__ = ["jax", "jnp", "x64", "setup"]


def x64():
    """Context manager: JAX float64 inside, the caller's setting restored on exit."""
    return jax.enable_x64(True)


def setup() -> None:
    """Process-wide float64 and compilation cache (idempotent), for entry points only:
    it changes the settings of every JAX computation of the process."""
    jax.config.update("jax_enable_x64", True)
    from mcjax.cache import enable_jax_cache

    enable_jax_cache()
