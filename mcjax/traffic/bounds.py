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

__all__ = ["uniform_extremes", "extreme_uniforms", "extremes_from_uniforms", "initial_bounds",
           "running_bounds"]


def uniform_extremes(key: jax.Array, n: int, shape: tuple[int, ...]) -> tuple[jax.Array, jax.Array]:
    """(min, max) of ``n`` i.i.d. U(0, 1) draws, each f[shape], from their exact joint law."""
    w, v = extreme_uniforms(key, shape)
    return extremes_from_uniforms(w, v, n)


def extreme_uniforms(key: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    """The two uniforms f[2, *shape] (W, V) :func:`uniform_extremes` maps to (min, max)."""
    kw, kv = jax.random.split(key)
    return jnp.stack([jax.random.uniform(kw, shape, dtype=jnp.float64),
                      jax.random.uniform(kv, shape, dtype=jnp.float64)])


def extremes_from_uniforms(w, v, n: int) -> tuple[jax.Array, jax.Array]:
    """(min, max) of n i.i.d. U(0, 1) draws from two independent uniforms W, V."""
    u_max = w ** (1.0 / n)
    if n == 1:
        return u_max, u_max
    return u_max * (1.0 - v ** (1.0 / (n - 1))), u_max


def initial_bounds(key: jax.Array, windows: jax.Array, xi: jax.Array, cdf: jax.Array,
                   initial: str, initial_values, initial_size: int,
                   method: str = "nearest", uniforms=None) -> jax.Array:
    """Bounds of I_0 per SV, f[S, 2] = (min, max).

    windows: f[S, 2] CDF window of each SV's sampler; initial_values: f[V] the values of
    the ``default`` I_0 (numbers, traced in the traffic phase: only their min and max
    matter); ``initial`` and ``initial_size`` select code and shapes (static);
    ``uniforms``: the (W, V) f[2, S] of a sampled I_0 given instead of drawn from ``key``.
    """
    n_svs = windows.shape[0]
    if initial == "default":
        vals = jnp.asarray(initial_values, jnp.float64)
        return jnp.broadcast_to(jnp.stack([vals.min(), vals.max()]), (n_svs, 2))
    wv = extreme_uniforms(key, (n_svs,)) if uniforms is None else uniforms
    u_lo, u_hi = extremes_from_uniforms(wv[0], wv[1], initial_size)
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
