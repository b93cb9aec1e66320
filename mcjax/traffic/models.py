"""Surrounding-vehicle behaviour models: pure, vmappable JAX step functions (Eq. 2).

An SV model is a value, :class:`SVModel`: a function building its parameter pytree from the
config and the acceleration distribution, and a pure acceleration function
``accel(params, ctx) -> f[S]`` evaluated for every SV at once (``ctx``: the SVs' states, the
state of the SV ahead of each, and one sample of the model's own sampler per SV). Which
model drives which SV is data in the config (``traffic.models``, one name per SV). SV 0
leads; SV s >= 1 follows SV s-1. The models do not react to the EV, so a whole episode's
traffic is sampled before the EV plans (common random numbers for every planner).

Built in:

- ``highd_leader``, the paper's SV 0 ("sudden acceleration", docs/design.md §1.4): zero until
  x >= ``traffic.lead_trigger_x_m``, then a sample of the CDF window of
  ``traffic.lead_acc_window_mps2``; zero once v >= ``traffic.speed_cap_mps``;
- ``highd_follower``, the paper's SV 1 (docs/design.md §1.4): a sample of the full distribution,
  replaced by -|a| (brake or hold) at v >= the speed cap or when the time gap
  (x_ahead - x)/v <= ``traffic.follower_time_gap_s``;
- ``idm``, the Intelligent Driver Model (Treiber, Hennecke, Helbing 2000) plus a stochastic
  term drawn from the same distribution:
  a = a_max [1 - (v/v_0)^delta - (s*/s)^2] + sigma (xi - E xi),
  s* = s_0 + max(0, v T + v (v - v_ahead)/(2 sqrt(a_max b))), s = x_ahead - x - l (no SV
  ahead: the free-road term only); the speed is kept >= 0 (a >= -v/T), so a platoon of
  IDM SVs follows one another without reversing.

Each step applies one sample per SV (the authors draw a 20-step horizon and apply its first
element only). State update (Eq. 2): x+ = x + T v + T^2/2 a, v+ = v + T a.

The stepping functions (:func:`sv_accelerations`, :func:`sv_step`, :func:`rollout`) take the
SVs' :class:`SVModel` objects (static: a model selects code), resolved from the config's
names once by :func:`sv_models`, outside traced code; their numbers travel in
:class:`TrafficParams` (traced: a new value does not recompile).

A third-party model registers itself with :func:`register_sv_model` (or through the
``mcjax.sv_models`` entry-point group) and reads its own parameters from
``traffic.model_params``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from mcjax.config import Config
from mcjax.distribution import Distribution, cdf_window
from mcjax.plugins import BUILTIN_SV_MODELS, load_entry_points, note_sv_model
from mcjax.traffic._jax import jax, jnp, x64
from mcjax.traffic.sampling import inverse_cdf

__all__ = ["SVModel", "SVState", "StepContext", "TrafficParams", "register_sv_model",
           "sv_model", "model_names", "model_params", "make_params", "sv_accelerations",
           "sv_step", "rollout", "sampler_window", "sv_models", "accelerations_from_uniforms",
           "rollout_uniforms", "rollout_from_uniforms"]


class SVState(NamedTuple):
    x: jax.Array  # f[S] positions [m]
    v: jax.Array  # f[S] speeds [m/s]


class StepContext(NamedTuple):
    """What a model sees at one step (every array f[S])."""

    x: jax.Array
    v: jax.Array
    x_ahead: jax.Array  # position of the SV ahead (SV s-1); +inf for SV 0
    v_ahead: jax.Array  # its speed; v for SV 0
    has_ahead: jax.Array  # bool
    sample: jax.Array  # one draw of the model's sampler per SV [m/s^2]
    dt: jax.Array  # T [s]


@dataclass(frozen=True, eq=False)
class SVModel:
    """An SV behaviour model: ``params(cfg, dist) -> pytree``, the CDF window of its sampler
    ``window(cfg, dist) -> (p_lo, p_hi)``, and the pure ``accel(params, ctx) -> f[S]``.

    Compared and hashed by identity (``eq=False``): a model is the value it was registered
    as, a static argument of the jitted traffic phase whatever its fields hold."""

    name: str
    params: Callable[[Config, Distribution], Any]
    accel: Callable[[Any, StepContext], jax.Array]
    window: Callable[[Config, Distribution], tuple[float, float]] = lambda cfg, d: (0.0, 1.0)
    description: str = ""
    # the model's parameter table, name -> default or mcjax.plugins.Param, set as
    # traffic.model_params.NAME.KEY (sweepable), validated when the sweep loads, read by
    # :func:`model_params` in ``params``
    table: Mapping[str, Any] = field(default_factory=dict)


_MODELS: dict[str, SVModel] = {}


def register_sv_model(model: SVModel) -> SVModel:
    """Add (or replace) an SV model; ``traffic.models`` may then name it."""
    _MODELS[model.name] = model
    note_sv_model(model.name)
    return model


def sv_model(name: str) -> SVModel:
    if name not in _MODELS:
        load_entry_points("mcjax.sv_models")
    try:
        return _MODELS[name]
    except KeyError:
        raise KeyError(f"traffic.models: {name!r} unknown (known: {', '.join(_MODELS)})"
                       ) from None


def model_params(cfg: Config, name: str) -> dict[str, Any]:
    """An SV model's parameters: ``traffic.model_params.NAME`` over its declared defaults."""
    from mcjax.plugins import table_defaults

    return {**table_defaults(sv_model(name).table), **cfg.traffic.model_params.get(name, {})}


def model_names(cfg: Config) -> tuple[str, ...]:
    """The model of each SV: ``traffic.models``, or the paper's (a leader, then followers)."""
    n = cfg.scenario.n_svs
    return cfg.traffic.models or ("highd_leader",) + ("highd_follower",) * (n - 1)


def sv_models(cfg: Config) -> tuple[SVModel, ...]:
    """The :class:`SVModel` of each SV (:func:`model_names` resolved in the registry)."""
    return tuple(sv_model(n) for n in model_names(cfg))


# ----------------------------------------------------------------------------- built-ins

def _f(x) -> jax.Array:
    return jnp.asarray(x, jnp.float64)


class HighDParams(NamedTuple):
    speed_cap: jax.Array  # [m/s]
    lead_trigger_x: jax.Array  # [m]
    time_gap: jax.Array  # [s]


def _highd_params(cfg: Config, dist: Distribution) -> HighDParams:
    t = cfg.traffic
    return HighDParams(_f(t.speed_cap_mps), _f(t.lead_trigger_x_m), _f(t.follower_time_gap_s))


def _leader_accel(p: HighDParams, c: StepContext) -> jax.Array:
    on = (c.x >= p.lead_trigger_x) & (c.v < p.speed_cap)
    return jnp.where(on, c.sample, 0.0)


def _follower_accel(p: HighDParams, c: StepContext) -> jax.Array:
    # (x_ahead - x)/v <= gap, evaluated literally (also for v < 0); with v = 0 it is
    # +inf / -inf / NaN for a gap > 0 / < 0 / = 0 (docs/design.md §1.4): it holds only for -inf
    gap = c.x_ahead - c.x
    moving = c.v != 0
    v_safe = jnp.where(moving, c.v, 1.0)
    short = c.has_ahead & jnp.where(moving, gap / v_safe <= p.time_gap, gap < 0)
    brake = (c.v >= p.speed_cap) | short
    return jnp.where(brake, -jnp.abs(c.sample), c.sample)


class IDMParams(NamedTuple):
    v0: jax.Array  # desired speed [m/s]
    time_headway: jax.Array  # T [s]
    s0: jax.Array  # jam distance [m]
    a_max: jax.Array  # [m/s^2]
    b: jax.Array  # comfortable deceleration [m/s^2]
    delta: jax.Array
    length: jax.Array  # vehicle length [m]
    noise: jax.Array  # sigma, scale of the stochastic term
    mean: jax.Array  # E xi of the sampler (the term is zero-mean)


def _idm_params(cfg: Config, dist: Distribution) -> IDMParams:
    i = cfg.traffic.idm
    mean = float(np.sum(dist.pmf() * dist.xi))
    return IDMParams(_f(i.v0_mps), _f(i.time_headway_s), _f(i.s0_m), _f(i.a_max_mps2),
                     _f(i.b_mps2), _f(i.delta), _f(cfg.vehicle.length_m), _f(i.noise_scale),
                     _f(mean))


def _idm_accel(p: IDMParams, c: StepContext) -> jax.Array:
    dv = c.v - c.v_ahead
    s_star = p.s0 + jnp.maximum(0.0, c.v * p.time_headway
                                + c.v * dv / (2.0 * jnp.sqrt(p.a_max * p.b)))
    gap = jnp.where(c.has_ahead, c.x_ahead - c.x - p.length, jnp.inf)
    interaction = jnp.where(c.has_ahead, (s_star / jnp.maximum(gap, 1e-3)) ** 2, 0.0)
    free = 1.0 - (jnp.maximum(c.v, 0.0) / p.v0) ** p.delta
    a = p.a_max * (free - interaction) + p.noise * (c.sample - p.mean)
    return jnp.maximum(a, -jnp.maximum(c.v, 0.0) / c.dt)  # never reverse


def _lead_window(cfg: Config, dist: Distribution) -> tuple[float, float]:
    return cdf_window(dist, *cfg.traffic.lead_acc_window_mps2)


for _m in (SVModel("highd_leader", _highd_params, _leader_accel, _lead_window,
                   "the paper's SV 0: sudden acceleration near the lane end (docs/design.md §1.4)"),
           SVModel("highd_follower", _highd_params, _follower_accel,
                   description="the paper's SV 1: keeps a time gap, brakes or holds "
                               "(docs/design.md §1.4)"),
           SVModel("idm", _idm_params, _idm_accel,
                   description="Intelligent Driver Model + a sampled stochastic term")):
    register_sv_model(_m)
assert set(BUILTIN_SV_MODELS) == set(_MODELS)


# ----------------------------------------------------------------------------- stepping


class TrafficParams(NamedTuple):
    """Arrays of an episode's traffic (a pytree; shared by every episode of a batch)."""

    xi: jax.Array  # f[G] acceleration grid
    cdf: jax.Array  # f[G]
    dt: jax.Array  # T [s]
    windows: jax.Array  # f[S, 2] CDF window of each SV's sampler
    # per distinct model (in order of first appearance in ``sv_models(cfg)``): its params
    models: tuple


def _distinct(models: tuple[SVModel, ...]) -> tuple[SVModel, ...]:
    return tuple(dict.fromkeys(models))


def make_params(cfg: Config, dist: Distribution) -> TrafficParams:
    """The SV side's numbers (float64 whatever the caller's ``jax_enable_x64``)."""
    models = sv_models(cfg)
    windows = np.array([m.window(cfg, dist) for m in models], float)
    with x64():
        return TrafficParams(
            xi=_f(dist.xi), cdf=_f(dist.cdf), dt=_f(cfg.scenario.dt_s), windows=_f(windows),
            models=tuple(m.params(cfg, dist) for m in _distinct(models)),
        )


def _check_models(models) -> None:
    for m in models:
        if not isinstance(m, SVModel):
            raise TypeError(f"SV model {m!r}: an SVModel is required (resolve names with "
                            "sv_models(cfg) or sv_model(name), outside traced code)")


def sampler_window(params: TrafficParams, n_svs: int) -> jax.Array:
    """Per-SV CDF window f[S, 2] of the SVs' samplers."""
    return params.windows[:n_svs]


def sv_accelerations(state: SVState, key: jax.Array, params: TrafficParams,
                     models: tuple[SVModel, ...], method: str = "nearest") -> jax.Array:
    """The accelerations f[S] the SVs apply at this step; ``models``: each SV's model."""
    u = jax.random.uniform(key, state.x.shape, dtype=jnp.float64)
    return accelerations_from_uniforms(state, u, params, models, method)


def accelerations_from_uniforms(state: SVState, u: jax.Array, params: TrafficParams,
                                models: tuple[SVModel, ...], method: str = "nearest"
                                ) -> jax.Array:
    """:func:`sv_accelerations` with the step's uniforms ``u`` f[S] in [0, 1) given (one per
    SV, mapped into each SV's CDF window): the traffic as a function of its random inputs."""
    _check_models(models)
    n = state.x.shape[0]
    win = params.windows
    sample = inverse_cdf(params.xi, params.cdf, win[:, 0] + (win[:, 1] - win[:, 0]) * u, method)
    first = jnp.arange(n) == 0
    ctx = StepContext(
        x=state.x, v=state.v,
        x_ahead=jnp.where(first, jnp.inf, jnp.roll(state.x, 1)),
        v_ahead=jnp.where(first, state.v, jnp.roll(state.v, 1)),
        has_ahead=~first, sample=sample, dt=params.dt)
    a = jnp.zeros(n)
    for m, p in zip(_distinct(models), params.models, strict=True):
        mask = np.array([mm is m for mm in models])
        a = jnp.where(mask, m.accel(p, ctx), a)
    return a


def sv_step(state: SVState, key: jax.Array, params: TrafficParams,
            models: tuple[SVModel, ...], method: str = "nearest") -> tuple[SVState, jax.Array]:
    """One step of every SV: ``(state, key) -> (state, applied_acc f[S])`` (Eq. 2)."""
    a = sv_accelerations(state, key, params, models, method)
    dt = params.dt
    nxt = SVState(x=state.x + dt * state.v + 0.5 * dt * dt * a, v=state.v + dt * a)
    return nxt, a


def rollout_uniforms(key: jax.Array, steps: int, n_svs: int) -> jax.Array:
    """The uniforms f[steps, S] that :func:`rollout` draws from ``key`` (row k: step k)."""
    keys = jax.random.split(key, steps)
    return jax.vmap(lambda k: jax.random.uniform(k, (n_svs,), dtype=jnp.float64))(keys)


def rollout(init: SVState, key: jax.Array, params: TrafficParams, steps: int,
            models: tuple[SVModel, ...], method: str = "nearest") -> tuple[SVState, jax.Array]:
    """``steps`` SV steps with ``lax.scan``.

    Returns states (x, v each f[steps+1, S], row k = state at step k) and the applied
    accelerations f[steps, S] (row k applied from k to k+1).
    """
    u = rollout_uniforms(key, steps, init.x.shape[0])
    return rollout_from_uniforms(init, u, params, models, method)


def rollout_from_uniforms(init: SVState, u: jax.Array, params: TrafficParams,
                          models: tuple[SVModel, ...], method: str = "nearest"
                          ) -> tuple[SVState, jax.Array]:
    """:func:`rollout` with its uniforms ``u`` f[steps, S] given (docs/design.md §6)."""

    def body(s, uk):
        a = accelerations_from_uniforms(s, uk, params, models, method)
        dt = params.dt
        nxt = SVState(x=s.x + dt * s.v + 0.5 * dt * dt * a, v=s.v + dt * a)
        return nxt, (nxt, a)

    _, (states, acc) = jax.lax.scan(body, init, u)
    xs = jnp.concatenate([init.x[None], states.x], axis=0)
    vs = jnp.concatenate([init.v[None], states.v], axis=0)
    return SVState(xs, vs), acc
