"""Sampling on the JAX side: the SVs' inverse-CDF sampler (docs/design.md §1.4) and the per-episode
random initial states of ``scenario.random``.

Random initial states: each of ev_x, ev_v, sv_x[s], sv_v[s] gets an offset from its
:class:`mcjax.config.Draw`; a candidate is physically possible when consecutive SVs keep a
vehicle length plus ``min_gap_m`` (SV 0 ahead), the SV speeds lie in [0, v_adm], the EV's
speed in the NMPC's speed bounds, the EV front is before the lane end, and the EV does not
overlap an SV. ``max_draws`` candidates are drawn at once, candidate j with
``fold_in(key, j)``, and the first possible one is taken: deterministic, pure, vmappable.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from mcjax.config import Config, Draw
from mcjax.distribution import inverse_cdf, read_values
from mcjax.traffic._jax import jax, jnp, x64

__all__ = ["inverse_cdf", "InitParams", "InitSpec", "init_spec", "init_params", "initial_states",
           "state_inputs", "state_uniforms", "initial_states_from_uniforms"]

_KINDS = ("fixed", "uniform", "normal", "empirical")


class InitSpec(NamedTuple):
    """Static part: the draw kind of ev_x, ev_v, sv_x, sv_v and the number of candidates."""

    kinds: tuple[str, str, str, str]
    max_draws: int


class InitParams(NamedTuple):
    """Arrays (a pytree). ``draw``: f[4, 4] (lo, hi, mean, std) per quantity; ``values``:
    f[4, V] empirical values (padded by repetition) with ``n_values`` i[4]."""

    ev0: jax.Array  # f[5] scenario.ev_init
    sv_x0: jax.Array  # f[S]
    sv_v0: jax.Array  # f[S]
    draw: jax.Array
    values: jax.Array
    n_values: jax.Array
    min_spacing: jax.Array  # length + min_gap [m]
    v_adm: jax.Array
    ev_v_bounds: jax.Array  # f[2]
    ev_front_max: jax.Array  # x_ter - length/2
    length: jax.Array
    width: jax.Array
    sv_y: jax.Array


def _draws(cfg: Config) -> tuple[Draw, Draw, Draw, Draw]:
    r = cfg.scenario.random
    return r.ev_x_m, r.ev_v_mps, r.sv_x_m, r.sv_v_mps


def init_spec(cfg: Config) -> InitSpec:
    """The static part: the draw kinds and ``scenario.random.max_draws`` (a shape)."""
    return InitSpec(tuple(d.dist for d in _draws(cfg)), cfg.scenario.random.max_draws)


def init_params(cfg: Config) -> tuple[InitSpec, InitParams]:
    """(static spec, numbers): the numbers float64 whatever the caller's
    ``jax_enable_x64``."""
    with x64():
        return init_spec(cfg), _init_numbers(cfg)


def _init_numbers(cfg: Config) -> InitParams:
    sc, veh, r = cfg.scenario, cfg.vehicle, cfg.scenario.random
    names = ("ev_x_m", "ev_v_mps", "sv_x_m", "sv_v_mps")
    draws = _draws(cfg)
    emp = [read_values(d.path, f"scenario.random.{n}") if d.dist == "empirical"
           else np.zeros(1) for n, d in zip(names, draws, strict=True)]
    width = max(len(v) for v in emp)
    values = np.stack([np.resize(v, width) for v in emp])
    f = jnp.float64
    return InitParams(
        ev0=jnp.asarray(sc.ev_init, f), sv_x0=jnp.asarray(sc.sv_x0_m, f),
        sv_v0=jnp.asarray(sc.sv_v0_mps, f),
        draw=jnp.asarray([[d.lo, d.hi, d.mean, d.std] for d in draws], f),
        values=jnp.asarray(values, f), n_values=jnp.asarray([len(v) for v in emp]),
        min_spacing=jnp.asarray(veh.length_m + r.min_gap_m, f),
        v_adm=jnp.asarray(cfg.traffic.v_adm_mps, f),
        ev_v_bounds=jnp.asarray(cfg.nmpc.v_bounds_mps, f),
        ev_front_max=jnp.asarray(sc.x_ter_m - 0.5 * veh.length_m, f),
        length=jnp.asarray(veh.length_m, f), width=jnp.asarray(veh.width_m, f),
        sv_y=jnp.asarray(sc.lane_center_m(1), f))


def _offset(kind: str, key, row, values, n_values, shape):
    """Offsets of one quantity, f[shape]."""
    if kind == "fixed":
        return jnp.zeros(shape)
    lo, hi, mean, std = row[0], row[1], row[2], row[3]
    if kind == "uniform":
        return lo + (hi - lo) * jax.random.uniform(key, shape, dtype=jnp.float64)
    if kind == "normal":
        a, b = (lo - mean) / std, (hi - mean) / std
        return mean + std * jax.random.truncated_normal(key, a, b, shape, dtype=jnp.float64)
    idx = jax.random.randint(key, shape, 0, n_values)
    return values[idx]


def initial_states(key, spec: InitSpec, p: InitParams):
    """One episode's initial states: (ev0 f[5], sv_x0 f[S], sv_v0 f[S], draws i[], ok b[]).
    ``draws`` = 1 + the number of rejected candidates; ``ok`` False if all were rejected
    (the first candidate is returned then)."""
    n_sv = p.sv_x0.shape[0]
    if all(k == "fixed" for k in spec.kinds):
        return p.ev0, p.sv_x0, p.sv_v0, jnp.asarray(1), jnp.asarray(True)
    m = spec.max_draws
    keys = jax.vmap(lambda j: jax.random.fold_in(key, j))(jnp.arange(m))

    def one(k):
        ks = jax.random.split(k, 4)
        o = [_offset(kind, ks[i], p.draw[i], p.values[i], p.n_values[i], shape)
             for i, (kind, shape) in enumerate(zip(spec.kinds, [(), (), (n_sv,), (n_sv,)],
                                                   strict=True))]
        ev = p.ev0.at[0].add(o[0]).at[3].add(o[1])
        return ev, p.sv_x0 + o[2], p.sv_v0 + o[3]

    return _first_possible(*jax.vmap(one)(keys), p)


def _first_possible(ev, sx, sv, p: InitParams):
    """The first physically possible of m candidates ev f[m, 5], sx, sv f[m, S]."""
    m, n_sv = sx.shape
    spacing_ok = jnp.all(sx[:, :-1] - sx[:, 1:] >= p.min_spacing, axis=1) if n_sv > 1 else \
        jnp.ones(m, bool)
    speed_ok = jnp.all((sv >= 0) & (sv <= p.v_adm), axis=1)
    ev_ok = (ev[:, 3] >= p.ev_v_bounds[0]) & (ev[:, 3] <= p.ev_v_bounds[1]) & (
        ev[:, 0] < p.ev_front_max)
    lat = jnp.abs(ev[:, 1:2] - p.sv_y) < p.width
    apart = jnp.all(~lat | (jnp.abs(ev[:, 0:1] - sx) >= p.length), axis=1)
    ok = spacing_ok & speed_ok & ev_ok & apart
    first = jnp.argmax(ok)
    return ev[first], sx[first], sv[first], first + 1, ok[first]


# -------------------------------------------------------- the random inputs as uniforms
# (docs/design.md §6): candidate j of the initial states takes 2 + 2S uniforms, in the order
# ev_x, ev_v, sv_x[0..S-1], sv_v[0..S-1]


def state_inputs(spec: InitSpec, n_sv: int) -> int:
    """Uniforms of the initial states: max_draws x (2 + 2S), or none when every kind is
    fixed."""
    return 0 if all(k == "fixed" for k in spec.kinds) else spec.max_draws * (2 + 2 * n_sv)


def _ndtr(x):
    return jax.scipy.special.ndtr(x)


def _offset_from_uniform(kind: str, u, row, values, n_values):
    """The offset whose uniform is ``u`` (the inverse of :func:`_uniform_of`)."""
    if kind == "fixed":
        return jnp.zeros_like(u)
    lo, hi, mean, std = row[0], row[1], row[2], row[3]
    if kind == "uniform":
        return lo + (hi - lo) * u
    if kind == "normal":
        ca, cb = _ndtr((lo - mean) / std), _ndtr((hi - mean) / std)
        x = jax.scipy.special.ndtri(jnp.clip(ca + u * (cb - ca), 1e-300, 1.0 - 1e-16))
        return jnp.clip(mean + std * x, lo, hi)
    idx = jnp.minimum(jnp.floor(u * n_values).astype(jnp.int32), n_values - 1)
    return values[idx]


def _uniform_of(kind: str, key, row, values, n_values, shape):
    """The uniform of the offset :func:`_offset` draws from ``key``: the same draw, written
    as a U(0, 1) (an empirical index i becomes (i + U) / n with a further uniform)."""
    if kind in ("fixed", "uniform"):
        return jax.random.uniform(key, shape, dtype=jnp.float64)
    lo, hi, mean, std = row[0], row[1], row[2], row[3]
    if kind == "normal":
        a, b = (lo - mean) / std, (hi - mean) / std
        x = jax.random.truncated_normal(key, a, b, shape, dtype=jnp.float64)
        ca, cb = _ndtr(a), _ndtr(b)
        return jnp.clip((_ndtr(x) - ca) / (cb - ca), 0.0, 1.0 - 1e-16)
    idx = jax.random.randint(key, shape, 0, n_values)
    jitter = jax.random.uniform(jax.random.fold_in(key, 1), shape, dtype=jnp.float64)
    return (idx + jitter) / n_values


def state_uniforms(key, spec: InitSpec, p: InitParams):
    """The uniforms f[max_draws, 2 + 2S] of the initial states :func:`initial_states` draws
    from ``key`` (f[0, 2 + 2S] when every kind is fixed)."""
    n_sv = p.sv_x0.shape[0]
    if all(k == "fixed" for k in spec.kinds):
        return jnp.zeros((0, 2 + 2 * n_sv))
    keys = jax.vmap(lambda j: jax.random.fold_in(key, j))(jnp.arange(spec.max_draws))

    def one(k):
        ks = jax.random.split(k, 4)
        parts = [_uniform_of(kind, ks[i], p.draw[i], p.values[i], p.n_values[i], shape
                             ).reshape(-1)
                 for i, (kind, shape) in enumerate(zip(spec.kinds, [(), (), (n_sv,), (n_sv,)],
                                                       strict=True))]
        return jnp.concatenate(parts)

    return jax.vmap(one)(keys)


def initial_states_from_uniforms(u, spec: InitSpec, p: InitParams):
    """:func:`initial_states` with its uniforms ``u`` f[max_draws, 2 + 2S] given."""
    n_sv = p.sv_x0.shape[0]
    if all(k == "fixed" for k in spec.kinds):
        return p.ev0, p.sv_x0, p.sv_v0, jnp.asarray(1), jnp.asarray(True)
    cuts = [0, 1, 2, 2 + n_sv, 2 + 2 * n_sv]

    def one(row):
        o = [_offset_from_uniform(kind, row[cuts[i]:cuts[i + 1]], p.draw[i], p.values[i],
                                  p.n_values[i]) for i, kind in enumerate(spec.kinds)]
        ev = p.ev0.at[0].add(o[0][0]).at[3].add(o[1][0])
        return ev, p.sv_x0 + o[2], p.sv_v0 + o[3]

    return _first_possible(*jax.vmap(one)(u), p)
