"""Online acceleration-bound estimation (paper Eq. 6-7).

The information set I_t^s holds the observed accelerations of SV s. The planner only ever
uses its extrema, Û_t = [min I_t, max I_t], so they are kept as running extrema: no set grows.

Initial set I_0 (choice of mcjax for the convergence study, paper §V-C):
- ``default``: the fixed values ``estimation.initial_values`` (the spec's {-0.01, +0.01},
  the paper's "minor, yet non-empty" set);
- ``sampled``: |I_0| = ``estimation.initial_size`` i.i.d. draws from each SV's own sampler
  (the leader's CDF window for SV 0, the full distribution for followers). Both samplers are
  non-decreasing maps of a uniform, so min/max of the draws are the sampler applied to the
  min/max of |I_0| uniforms, which are drawn exactly from their joint order-statistics law
  in O(1): u_max = W^(1/n), u_min = u_max (1 - V^(1/(n-1))). This costs the same at
  |I_0| = 16384 as at 4.
"""

from __future__ import annotations

from mcjax.distribution import inverse_cdf
from mcjax.traffic._jax import jax, jnp

__all__ = ["uniform_extremes", "initial_bounds", "running_bounds"]


def uniform_extremes(key: jax.Array, n: int, shape: tuple[int, ...]) -> tuple[jax.Array, jax.Array]:
    """(min, max) of ``n`` i.i.d. U(0, 1) draws, each f[shape], from their exact joint law."""
    kw, kv = jax.random.split(key)
    w = jax.random.uniform(kw, shape, dtype=jnp.float64)
    u_max = w ** (1.0 / n)
    if n == 1:
        return u_max, u_max
    v = jax.random.uniform(kv, shape, dtype=jnp.float64)
    return u_max * (1.0 - v ** (1.0 / (n - 1))), u_max


def initial_bounds(key: jax.Array, windows: jax.Array, xi: jax.Array, cdf: jax.Array,
                   initial: str, initial_values, initial_size: int,
                   method: str = "nearest") -> jax.Array:
    """Bounds of I_0 per SV, f[S, 2] = (min, max).

    windows: f[S, 2] CDF window of each SV's sampler; initial_values: f[V] the values of
    the ``default`` I_0 (numbers, traced in the traffic phase: only their min and max
    matter); ``initial`` and ``initial_size`` select code and shapes (static).
    """
    n_svs = windows.shape[0]
    if initial == "default":
        vals = jnp.asarray(initial_values, jnp.float64)
        return jnp.broadcast_to(jnp.stack([vals.min(), vals.max()]), (n_svs, 2))
    u_lo, u_hi = uniform_extremes(key, initial_size, (n_svs,))
    width = windows[:, 1] - windows[:, 0]
    lo = inverse_cdf(xi, cdf, windows[:, 0] + width * u_lo, method)
    hi = inverse_cdf(xi, cdf, windows[:, 0] + width * u_hi, method)
    return jnp.stack([lo, hi], axis=-1)


def running_bounds(init: jax.Array, acc: jax.Array) -> jax.Array:
    """Û_t for t = 0..K-1 (Eq. 7): f[K, S, 2].

    init: f[S, 2] bounds of I_0; acc: f[K, S] observed accelerations, row k applied from k to
    k+1 and added to the information set after step k. Row t of the result uses a_0..a_{t-1}.
    """
    lo = jnp.minimum(init[None, :, 0], jax.lax.cummin(acc, axis=0))
    hi = jnp.maximum(init[None, :, 1], jax.lax.cummax(acc, axis=0))
    lo = jnp.concatenate([init[None, :, 0], lo[:-1]], axis=0)
    hi = jnp.concatenate([init[None, :, 1], hi[:-1]], axis=0)
    return jnp.stack([lo, hi], axis=-1)
