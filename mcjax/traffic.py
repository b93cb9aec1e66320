"""Surrounding-vehicle behaviour as pure single-episode JAX functions (spec §2, Eq. 2).

SV 0 leads; SV s >= 1 follows SV s-1. The models do not react to the EV, so a whole
episode's traffic is sampled before the EV plans (common random numbers for all planners).

- Leader ("sudden acceleration"): zero acceleration until x >= ``lead_trigger_x_m``, then a
  sample from the CDF window of ``lead_acc_window_mps2``; zero once v >= ``speed_cap_mps``.
- Follower: a sample of the full distribution; if v >= ``speed_cap_mps`` or the time gap
  (x_lead - x)/v <= ``follower_time_gap_s`` it is replaced by -|a| (brake or hold).

Each planner step applies one sample (the authors draw a 20-step horizon and apply its first
element only; the other 19 draws never matter, so one draw per step is used here).
State update (Eq. 2): x+ = x + T v + T^2/2 a, v+ = v + T a; speeds are not clipped.
"""

from __future__ import annotations

from typing import NamedTuple

from mcjax._jax import jax, jnp
from mcjax.config import Config
from mcjax.distribution import Distribution, cdf_window, inverse_cdf

__all__ = ["TrafficParams", "SVState", "make_params", "sv_step", "rollout"]


class TrafficParams(NamedTuple):
    """Arrays of the SV models (a pytree); ``method`` is resolved at trace time."""

    xi: jax.Array  # f[G] acceleration grid
    cdf: jax.Array  # f[G]
    dt: jax.Array  # T [s]
    speed_cap: jax.Array  # [m/s]
    lead_trigger_x: jax.Array  # [m]
    lead_window: jax.Array  # f[2] CDF window of the leader
    time_gap: jax.Array  # [s]


class SVState(NamedTuple):
    x: jax.Array  # f[S] positions [m]
    v: jax.Array  # f[S] speeds [m/s]


def make_params(cfg: Config, dist: Distribution) -> TrafficParams:
    t = cfg.traffic
    lo, hi = cdf_window(dist, *t.lead_acc_window_mps2)
    f = jnp.float64
    return TrafficParams(
        xi=jnp.asarray(dist.xi, f),
        cdf=jnp.asarray(dist.cdf, f),
        dt=jnp.asarray(cfg.scenario.dt_s, f),
        speed_cap=jnp.asarray(t.speed_cap_mps, f),
        lead_trigger_x=jnp.asarray(t.lead_trigger_x_m, f),
        lead_window=jnp.asarray([lo, hi], f),
        time_gap=jnp.asarray(t.follower_time_gap_s, f),
    )


def sampler_window(params: TrafficParams, n_svs: int) -> jax.Array:
    """Per-SV CDF window f[S, 2]: the leader's window, [0, 1] for followers."""
    full = jnp.broadcast_to(jnp.asarray([0.0, 1.0]), (n_svs, 2))
    return full.at[0].set(params.lead_window)


def sv_accelerations(state: SVState, key: jax.Array, params: TrafficParams,
                     method: str = "nearest") -> jax.Array:
    """The accelerations f[S] the SVs apply at this step (spec §2)."""
    n = state.x.shape[0]
    win = sampler_window(params, n)
    u = jax.random.uniform(key, (n,), dtype=jnp.float64)
    a = inverse_cdf(params.xi, params.cdf, win[:, 0] + (win[:, 1] - win[:, 0]) * u, method)
    capped = state.v >= params.speed_cap
    # leader: sample only past the trigger position, never at or above the speed cap
    a_lead = jnp.where((state.x >= params.lead_trigger_x) & ~capped, a, 0.0)
    # followers: brake-or-hold at the speed cap or when the time gap to the SV ahead is short.
    # The rule is (x_lead - x)/v <= gap, evaluated literally (also for v < 0); with v = 0 it
    # is +inf / -inf / NaN for a gap > 0 / < 0 / = 0 (spec §2): it holds only for -inf.
    x_lead = jnp.roll(state.x, 1)
    gap = x_lead - state.x
    moving = state.v != 0
    v_safe = jnp.where(moving, state.v, 1.0)
    short = jnp.where(moving, gap / v_safe <= params.time_gap, gap < 0)
    a_follow = jnp.where(capped | short, -jnp.abs(a), a)
    return jnp.where(jnp.arange(n) == 0, a_lead, a_follow)


def sv_step(state: SVState, key: jax.Array, params: TrafficParams,
            method: str = "nearest") -> tuple[SVState, jax.Array]:
    """One step of every SV: ``(state, key, params) -> (state, applied_acc f[S])`` (Eq. 2)."""
    a = sv_accelerations(state, key, params, method)
    dt = params.dt
    nxt = SVState(x=state.x + dt * state.v + 0.5 * dt * dt * a, v=state.v + dt * a)
    return nxt, a


def rollout(init: SVState, key: jax.Array, params: TrafficParams, steps: int,
            method: str = "nearest") -> tuple[SVState, jax.Array]:
    """``steps`` SV steps with ``lax.scan``.

    Returns states (x, v each f[steps+1, S], row k = state at step k) and the applied
    accelerations f[steps, S] (row k applied from k to k+1).
    """
    keys = jax.random.split(key, steps)

    def body(s, k):
        nxt, a = sv_step(s, k, params, method)
        return nxt, (nxt, a)

    _, (states, acc) = jax.lax.scan(body, init, keys)
    xs = jnp.concatenate([init.x[None], states.x], axis=0)
    vs = jnp.concatenate([init.v[None], states.v], axis=0)
    return SVState(xs, vs), acc
