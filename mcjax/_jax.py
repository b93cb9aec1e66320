"""Import JAX with float64 enabled.

mcjax's traffic side works on positions near 10^3 m and compares vmapped against looped
results exactly, so it runs in double precision. Import ``jax`` through this module.
"""

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402

__all__ = ["jax", "jnp"]
