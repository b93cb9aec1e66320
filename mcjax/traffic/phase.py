"""The traffic phase of a study: the only place that vmaps and jits over episodes.

Episode i's key is ``fold_in(PRNGKey(seed), i)``, so its traffic is the same whatever the
batch size, chunking, worker or machine; every planner and sweep point sees the same SVs
(common random numbers). Within an episode, ``fold_in(key, 0)`` drives the SV rollout,
``fold_in(key, 1)`` the sampled initial information set and ``fold_in(key, 2)`` the random
initial states (``scenario.random``).

Output of one episode (:class:`EpisodeTraffic`, shapes without the leading episode axis E
that batches add; K = scenario.steps, S = SVs, N = scenario.horizon):

- ``ev_init``: f[5] the EV's initial state; ``init_draws``: i[] candidates drawn for the
  initial states (1 = the first was possible), ``init_ok``: b[] a possible one was found;
- ``sv_x``, ``sv_v``: f[K+1, S] SV states at steps 0..K;
- ``sv_a``: f[K, S] applied accelerations (row k from k to k+1);
- ``acc_bounds``: f[K, S, 2] estimated bounds Û_k = [min I_k, max I_k];
- ``occupancy[policy]``: f[K, S, N+1, 2] longitudinal occupancy box [lo, hi] of each SV over
  the horizon at each planner step (row 0: the current box); its lateral extent is
  ``reachability.occupancy_y_m``;
- ``occupancy_empty[policy]``: bool[K, S, N+1] where the exact reachable set was empty.

Policies (:data:`POLICIES`, the names of :data:`mcjax.traffic.policies.BUILTIN`):
``estimated`` (Û_k, proposed planner), ``zero`` ({0}, DMPC: constant velocity on the fine
grid whatever the reachability method, docs/design.md §2.6) and ``worst_case`` ([-w, w] with
w = ``reachability.worst_case_acc_mps2``, RMPC). Each is an
:class:`~mcjax.traffic.policies.OccupancyPolicy` object; names are resolved to objects once,
in :meth:`TrafficSpec.from_config`.

Static and traced: the jitted batch takes :class:`TrafficSpec` as a static argument, which
holds only what shapes arrays or selects code (numbers of SVs, steps and horizon, method
names, the SV model and policy objects, |I_0|, the draw kinds, dtype, lean), and every
number as the parameter pytree :class:`PhaseParams` (traced). A grid over scenario numbers
(initial states, bounds, windows, w, ...) therefore compiles once per distinct shape.

Float64 is scoped to these entry points (``jax.enable_x64`` around their JAX work; see
:mod:`mcjax.traffic._jax`): the caller's ``jax_enable_x64`` is left as it was.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from mcjax.cache import use_jax_cache_if_cli
from mcjax.config import MAX_EPISODES, Config, ConfigError
from mcjax.distribution import Distribution, load_distribution
from mcjax.traffic._jax import jax, jnp, x64
from mcjax.traffic.bounds import extreme_uniforms, initial_bounds, running_bounds
from mcjax.traffic.models import (
    SVModel,
    SVState,
    TrafficParams,
    make_params,
    rollout,
    rollout_from_uniforms,
    rollout_uniforms,
    sampler_window,
    sv_models,
)
from mcjax.traffic.policies import BUILTIN, POLICIES, OccupancyPolicy, resolve_policies
from mcjax.traffic.reachability import occupancy
from mcjax.traffic.sampling import (
    InitParams,
    InitSpec,
    init_params,
    init_spec,
    initial_states,
    initial_states_from_uniforms,
    state_inputs,
    state_uniforms,
)

__all__ = [
    "POLICIES",
    "TrafficSpec",
    "ScenarioParams",
    "PhaseParams",
    "phase_params",
    "EpisodeTraffic",
    "episode_traffic",
    "derive_traffic",
    "traffic_batch",
    "traffic_for_episodes",
    "traffic_from_record",
    "InputLayout",
    "input_layout",
    "episode_uniforms",
    "episode_traffic_from_uniforms",
    "standard_inputs",
    "traffic_batch_z",
    "traffic_for_inputs",
]


@dataclasses.dataclass(frozen=True)
class TrafficSpec:
    """Static (hashable) part of the traffic phase, from the config: what shapes arrays or
    selects code. Every number is in :class:`PhaseParams`."""

    n_svs: int
    steps: int
    horizon: int
    sampling: str
    reach_method: str
    coarse_steps: int
    initial: str
    initial_size: int
    models: tuple[SVModel, ...]  # each SV's model
    init: InitSpec
    policies: tuple[OccupancyPolicy, ...] = BUILTIN
    # a study's tasks: no empty-set flags, occupancies stored as ``run.occupancy_dtype``
    lean: bool = False
    occupancy_dtype: str = "float64"

    @classmethod
    def from_config(cls, cfg: Config, policies: Sequence[str | OccupancyPolicy] = POLICIES,
                    lean: bool = False) -> TrafficSpec:
        """The spec of ``cfg``; policy and SV model names resolved to their objects here."""
        s = cfg.scenario
        return cls(
            n_svs=s.n_svs, steps=s.steps, horizon=s.horizon,
            sampling=cfg.distribution.sampling, reach_method=cfg.reachability.method,
            coarse_steps=cfg.reachability.coarse_steps,
            initial=cfg.estimation.initial, initial_size=cfg.estimation.initial_size,
            models=sv_models(cfg), init=init_spec(cfg), policies=resolve_policies(policies),
            lean=lean, occupancy_dtype=cfg.run.occupancy_dtype,
        )


class ScenarioParams(NamedTuple):
    """The numbers of the bounds and occupancies (f64 arrays, traced)."""

    initial_set: jax.Array  # f[2] min, max of estimation.initial_values (the default I_0)
    v_adm: jax.Array  # traffic.v_adm_mps: the speed bound of X (Eq. 8b) [m/s]
    half_extent: jax.Array  # vehicle.length_m: l_veh of the occupancy box (Eq. 9) [m]
    worst_case: jax.Array  # reachability.worst_case_acc_mps2: RMPC's w [m/s^2]


class PhaseParams(NamedTuple):
    """Every number of the traffic phase, a pytree of arrays (traced: a new value never
    recompiles): the SV models' and sampler's (``traffic``, with T), the initial states'
    (``init``) and the bounds' and occupancies' (``scenario``)."""

    traffic: TrafficParams
    init: InitParams
    scenario: ScenarioParams


def phase_params(cfg: Config, dist: Distribution) -> PhaseParams:
    """The numbers of ``cfg`` (float64 whatever the caller's ``jax_enable_x64``)."""
    vals = cfg.estimation.initial_values
    with x64():
        f = functools.partial(jnp.asarray, dtype=jnp.float64)
        sp = ScenarioParams(initial_set=f([min(vals), max(vals)]),
                            v_adm=f(cfg.traffic.v_adm_mps), half_extent=f(cfg.vehicle.length_m),
                            worst_case=f(cfg.reachability.worst_case_acc_mps2))
        return PhaseParams(make_params(cfg, dist), init_params(cfg)[1], sp)


class EpisodeTraffic(NamedTuple):
    ev_init: jax.Array
    init_draws: jax.Array
    init_ok: jax.Array
    sv_x: jax.Array
    sv_v: jax.Array
    sv_a: jax.Array
    acc_bounds: jax.Array
    occupancy: dict[str, jax.Array]
    occupancy_empty: dict[str, jax.Array]
    needs_full: jax.Array  # bool[]: the O(N^2) reachability sweep was required


def derive_traffic(sv_x, sv_v, sv_a, init_bounds, params: PhaseParams, spec: TrafficSpec,
                   full: bool = False, ev_init=None, init_draws=1, init_ok=True
                   ) -> EpisodeTraffic:
    """Bounds and occupancies of one episode from its SV trajectories.

    sv_x, sv_v: f[K+1, S]; sv_a: f[K, S]; init_bounds: f[S, 2] (bounds of I_0).
    """
    acc_bounds = running_bounds(init_bounds, sv_a)
    px, vx = sv_x[:-1], sv_v[:-1]  # the states the planner sees at k = 0..K-1
    sp = params.scenario
    occ, empty, needs = {}, {}, jnp.asarray(False)
    for policy in spec.policies:
        lo, hi = policy.acc_set(acc_bounds, sp)
        fn = functools.partial(occupancy, dt=params.traffic.dt, n=spec.horizon, v_max=sp.v_adm,
                               half_extent=sp.half_extent,
                               method=policy.reach_method(spec.reach_method),
                               coarse_steps=spec.coarse_steps, full=full)
        box, e, nf = jax.vmap(jax.vmap(fn))(px, vx, lo, hi)  # over steps, then SVs
        if spec.lean:  # what the workers read, no more (the output is memory bound)
            occ[policy.name] = box.astype(spec.occupancy_dtype)
        else:
            occ[policy.name], empty[policy.name] = box, e
        needs = needs | jnp.any(nf)
    ev0 = jnp.asarray(ev_init, jnp.float64) if ev_init is not None else jnp.zeros(5)
    return EpisodeTraffic(ev0, jnp.asarray(init_draws), jnp.asarray(init_ok), sv_x, sv_v, sv_a,
                          acc_bounds, occ, empty, needs)


def _initial_bounds(key, params: PhaseParams, spec: TrafficSpec, uniforms=None):
    p = params.traffic
    return initial_bounds(key, sampler_window(p, spec.n_svs), p.xi, p.cdf, spec.initial,
                          params.scenario.initial_set, spec.initial_size, spec.sampling,
                          uniforms)


def episode_traffic(key, params: PhaseParams, spec: TrafficSpec,
                    full: bool = False) -> EpisodeTraffic:
    """Sample one episode's initial states and SV traffic, and derive its bounds and
    occupancies."""
    ev0, x0, v0, draws, ok = initial_states(jax.random.fold_in(key, 2), spec.init, params.init)
    states, acc = rollout(SVState(x0, v0), jax.random.fold_in(key, 0), params.traffic,
                          spec.steps, spec.models, spec.sampling)
    b0 = _initial_bounds(jax.random.fold_in(key, 1), params, spec)
    return derive_traffic(states.x, states.v, acc, b0, params, spec, full, ev0, draws, ok)


# ------------------------------------------------------------ the random inputs as data
# Every random number of an episode is a function of d uniforms (docs/design.md §6), laid
# out as [SV samples f[K, S] row by row | (W, V) f[2, S] of a sampled I_0 | the initial
# states' f[max_draws, 2 + 2S]]. From a key they are the very draws of
# :func:`episode_traffic` (bit for bit for the SV samples and I_0; the initial states' to
# rounding); from a standard normal z they are u = Phi(z), which a proposal may shift.


class InputLayout(NamedTuple):
    """Where an episode's inputs sit in its vector (static: sizes only)."""

    steps: int
    n_svs: int
    init_set: int  # 2 S for a sampled I_0, else 0
    states: int  # max_draws (2 + 2S) for random initial states, else 0

    @property
    def d(self) -> int:
        return self.steps * self.n_svs + self.init_set + self.states

    def sv_index(self) -> np.ndarray:
        """i[K, S]: the position of SV s's sample at step k."""
        return np.arange(self.steps * self.n_svs).reshape(self.steps, self.n_svs)


def input_layout(spec: TrafficSpec) -> InputLayout:
    return InputLayout(spec.steps, spec.n_svs, 2 * spec.n_svs if spec.initial == "sampled" else 0,
                       state_inputs(spec.init, spec.n_svs))


def episode_uniforms(key, params: PhaseParams, spec: TrafficSpec) -> jax.Array:
    """The inputs f[d] in [0, 1) that :func:`episode_traffic` draws from ``key``."""
    lay = input_layout(spec)
    parts = [rollout_uniforms(jax.random.fold_in(key, 0), spec.steps, spec.n_svs).reshape(-1)]
    if lay.init_set:
        parts.append(extreme_uniforms(jax.random.fold_in(key, 1), (spec.n_svs,)).reshape(-1))
    if lay.states:
        parts.append(state_uniforms(jax.random.fold_in(key, 2), spec.init, params.init
                                    ).reshape(-1))
    return jnp.concatenate(parts)


def episode_traffic_from_uniforms(u, params: PhaseParams, spec: TrafficSpec,
                                  full: bool = False) -> EpisodeTraffic:
    """One episode's traffic from its inputs u f[d] (see :func:`episode_uniforms`)."""
    lay = input_layout(spec)
    k_s = spec.steps * spec.n_svs
    u_sv = u[:k_s].reshape(spec.steps, spec.n_svs)
    u_set = u[k_s:k_s + lay.init_set].reshape(2, spec.n_svs) if lay.init_set else None
    u_st = u[k_s + lay.init_set:].reshape(spec.init.max_draws, -1) if lay.states else None
    ev0, x0, v0, draws, ok = initial_states_from_uniforms(u_st, spec.init, params.init) \
        if lay.states else initial_states(None, spec.init, params.init)
    states, acc = rollout_from_uniforms(SVState(x0, v0), u_sv, params.traffic, spec.models,
                                        spec.sampling)
    b0 = _initial_bounds(None, params, spec, u_set)
    return derive_traffic(states.x, states.v, acc, b0, params, spec, full, ev0, draws, ok)


_U_MAX = 1.0 - 2.0 ** -53


@functools.partial(jax.jit, static_argnames=("spec", "full"))
def _batch_z(z, params: PhaseParams, spec: TrafficSpec, full: bool = False) -> EpisodeTraffic:
    u = jnp.clip(jax.scipy.special.ndtr(z), 0.0, _U_MAX)
    return jax.vmap(lambda ui: episode_traffic_from_uniforms(ui, params, spec, full))(u)


@functools.partial(jax.jit, static_argnames=("spec",))
def _uniforms_batch(seed, indices, params: PhaseParams, spec: TrafficSpec):
    master = jax.random.PRNGKey(seed)
    keys = jax.vmap(lambda i: jax.random.fold_in(master, i))(indices)
    return jax.vmap(lambda k: episode_uniforms(k, params, spec))(keys)


def standard_inputs(cfg: Config, indices: Sequence[int] | np.ndarray,
                    dist: Distribution | None = None) -> np.ndarray:
    """z f[E, d] = Phi^-1(u) of plain episodes ``indices``: :func:`traffic_batch_z` of it is
    their traffic (to rounding). u = 0 maps to a finite z of -38.5."""
    dist = dist or load_distribution(cfg.distribution)
    spec = TrafficSpec.from_config(cfg)
    idx = check_indices(indices)
    with x64():
        u = _uniforms_batch(cfg.run.seed, jnp.asarray(idx), phase_params(cfg, dist), spec)
        return np.asarray(jax.scipy.special.ndtri(jnp.clip(u, 1e-300, _U_MAX)))


@functools.partial(jax.jit, static_argnames=("spec", "full"))
def _batch(seed, indices, params: PhaseParams, spec: TrafficSpec,
           full: bool = False) -> EpisodeTraffic:
    master = jax.random.PRNGKey(seed)
    keys = jax.vmap(lambda i: jax.random.fold_in(master, i))(indices)
    return jax.vmap(lambda k: episode_traffic(k, params, spec, full))(keys)


def _to_numpy(a) -> np.ndarray:
    """Device array -> numpy; a batch split over devices is joined shard by shard (jax's own
    conversion of a sharded array is several times slower)."""
    shards = getattr(a, "addressable_shards", None)
    if shards is None or len(shards) == 1 or a.ndim == 0:
        return np.asarray(a)
    parts = sorted(shards, key=lambda sh: sh.index[0].start or 0)
    return np.concatenate([np.asarray(sh.data) for sh in parts], axis=0)


def _sharded(idx: np.ndarray):
    """Episode indices as a device array, split over the host devices when there are several
    (``XLA_FLAGS=--xla_force_host_platform_device_count=N``; ``mcjax bench traffic
    --devices N``). The batch is padded with copies of its last index to a multiple of the
    device count; padding rows are dropped by the caller. Per-episode keys make the result
    independent of the split."""
    n_dev = jax.local_device_count()
    if n_dev == 1 or idx.size < n_dev:
        return jnp.asarray(idx)
    pad = (-idx.size) % n_dev
    full = np.concatenate([idx, np.full(pad, idx[-1])]) if pad else idx
    mesh = jax.sharding.Mesh(np.array(jax.local_devices()), ("episodes",))
    spec = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("episodes"))
    return jax.device_put(jnp.asarray(full), spec)


def check_indices(indices) -> np.ndarray:
    """Episode indices as int64, each in 0..2^32-1: the key of episode i is
    fold_in(PRNGKey(seed), i) with a uint32 i, so larger indices would wrap onto others."""
    if isinstance(indices, np.ndarray) and indices.dtype.kind in "iu":
        idx = indices.astype(np.int64)
        bad = idx[(idx < 0) | (idx >= MAX_EPISODES)]
        first = int(bad[0]) if bad.size else None
    else:
        vals = [int(i) for i in indices]
        first = next((i for i in vals if not 0 <= i < MAX_EPISODES), None)
        idx = np.asarray(vals if first is None else [], np.int64)
    if first is not None:
        raise ConfigError(f"episode index = {first}: must be in 0..{MAX_EPISODES - 1}")
    return idx


def traffic_batch(cfg: Config, indices: Sequence[int] | np.ndarray,
                  policies: Sequence[str | OccupancyPolicy] = POLICIES,
                  dist: Distribution | None = None, lean: bool = False) -> EpisodeTraffic:
    """Traffic of the given episode indices in one vmapped, jitted call (leading axis E),
    as numpy arrays. ``lean``: only what a study's workers read (no empty-set flags,
    occupancies in ``run.occupancy_dtype``).

    Episodes that need the O(N^2) reachability sweep (``needs_full``, see
    :mod:`mcjax.traffic.reachability`) are recomputed with it, in a second call on those alone.
    """
    idx = check_indices(indices)
    seed = cfg.run.seed
    return _run_batch(cfg, policies, dist, lean, idx.size,
                      lambda p, sp, full: _batch(seed, _sharded(idx), p, sp, full),
                      lambda p, sp, rows: _batch(seed, jnp.asarray(idx[rows]), p, sp, True))


def traffic_batch_z(cfg: Config, z: np.ndarray,
                    policies: Sequence[str | OccupancyPolicy] = POLICIES,
                    dist: Distribution | None = None, lean: bool = False) -> EpisodeTraffic:
    """:func:`traffic_batch` of episodes given by their standard inputs z f[E, d]
    (u = Phi(z), :func:`input_layout` of the config): the traffic of a proposal's draws."""
    spec = TrafficSpec.from_config(cfg, policies, lean)
    z = np.asarray(z, np.float64)
    d = input_layout(spec).d
    if z.ndim != 2 or z.shape[1] != d:
        raise ConfigError(f"z: shape {z.shape}, expected [episodes, {d}] for this config")
    return _run_batch(cfg, policies, dist, lean, z.shape[0],
                      lambda p, sp, full: _batch_z(jnp.asarray(z), p, sp, full),
                      lambda p, sp, rows: _batch_z(jnp.asarray(z[rows]), p, sp, True))


def _run_batch(cfg, policies, dist, lean, n, first, redo_rows) -> EpisodeTraffic:
    dist = dist or load_distribution(cfg.distribution)
    spec = TrafficSpec.from_config(cfg, policies, lean)
    use_jax_cache_if_cli()
    with x64():
        params = phase_params(cfg, dist)
        out = jax.tree_util.tree_map(_to_numpy, first(params, spec, False))
        if out.sv_x.shape[0] != n:  # padded for the devices
            out = jax.tree_util.tree_map(lambda a: a[:n], out)
        redo = np.flatnonzero(out.needs_full)
        if redo.size:
            out = jax.tree_util.tree_map(np.array, out)  # writable copies
            fix = jax.tree_util.tree_map(_to_numpy, redo_rows(params, spec, redo))

            def put(a, b):
                a[redo] = b
                return a

            out = jax.tree_util.tree_map(put, out, fix)
            out.needs_full[redo] = True  # recomputed with the full sweep, which they needed
    return out


def traffic_for_inputs(cfg: Config, z: np.ndarray,
                       policies: Sequence[str | OccupancyPolicy] = POLICIES,
                       chunk_size: int | None = None, dist: Distribution | None = None,
                       lean: bool = False):
    """Yield ``(rows, EpisodeTraffic)`` chunk by chunk for z f[E, d] (equal-size chunks, the
    last padded: one compilation)."""
    dist = dist or load_distribution(cfg.distribution)
    z = np.asarray(z, np.float64)
    size = max(1, min(chunk_size or cfg.run.chunk_size, len(z))) if len(z) else 1
    for start in range(0, len(z), size):
        chunk = z[start:start + size]
        pad = np.concatenate([chunk, np.repeat(chunk[-1:], size - len(chunk), 0)])
        out = traffic_batch_z(cfg, pad, policies, dist, lean)
        n = len(chunk)
        yield np.arange(start, start + n), jax.tree_util.tree_map(lambda a: a[:n], out)  # noqa: B023


def traffic_for_episodes(cfg: Config, indices: Sequence[int],
                         policies: Sequence[str | OccupancyPolicy] = POLICIES,
                         chunk_size: int | None = None, dist: Distribution | None = None,
                         lean: bool = False):
    """Yield ``(chunk_indices, EpisodeTraffic)`` chunk by chunk, memory bounded by the chunk.

    Every chunk but possibly the last has the same size, so one compilation serves them; the
    last chunk is padded to that size and trimmed. (No JAX setting is held between chunks:
    each chunk is one :func:`traffic_batch`.)
    """
    dist = dist or load_distribution(cfg.distribution)
    size = chunk_size or cfg.run.chunk_size
    idx = check_indices(list(indices))
    size = max(1, min(size, len(idx))) if len(idx) else 1
    for start in range(0, len(idx), size):
        chunk = idx[start:start + size]
        padded = np.concatenate([chunk, np.full(size - len(chunk), chunk[-1])])
        out = traffic_batch(cfg, padded, policies, dist, lean)
        n = len(chunk)
        yield chunk, jax.tree_util.tree_map(lambda a: a[:n], out)  # noqa: B023


def episode_slice(batch: EpisodeTraffic, i: int) -> EpisodeTraffic:
    """Episode ``i`` of a numpy batch."""
    return jax.tree_util.tree_map(lambda a: a[i], batch)


def traffic_from_record(cfg: Config, sv_x, sv_v, sv_a,
                        policies: Sequence[str | OccupancyPolicy] = POLICIES,
                        dist: Distribution | None = None) -> EpisodeTraffic:
    """Traffic of one recorded episode (replay): bounds and occupancies from given SV
    trajectories f[K+1, S] and accelerations f[K, S]. A sampled I_0 uses episode
    ``run.seed``'s key, like episode 0 of a study with that seed."""
    dist = dist or load_distribution(cfg.distribution)
    spec = TrafficSpec.from_config(cfg, policies)
    use_jax_cache_if_cli()
    with x64():
        params = phase_params(cfg, dist)
        key = jax.random.fold_in(jax.random.PRNGKey(cfg.run.seed), 0)
        b0 = _initial_bounds(jax.random.fold_in(key, 1), params, spec)
        args = [jnp.asarray(np.asarray(a, np.float64)) for a in (sv_x, sv_v, sv_a)]
        ev0 = cfg.scenario.ev_init
        out = derive_traffic(*args, b0, params, spec, False, ev0)
        if bool(out.needs_full):
            out = derive_traffic(*args, b0, params, spec, True, ev0)
        return jax.tree_util.tree_map(np.asarray, out)
