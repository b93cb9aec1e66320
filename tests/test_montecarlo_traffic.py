"""The batched traffic phase (mcjax.traffic.phase): keys, batching, chunking, jit, replay."""

import functools

import numpy as np
import pytest

from mcjax.config import Config
from mcjax.distribution import builtin_distribution
from mcjax.traffic._jax import jax, jnp
from mcjax.traffic.phase import (
    POLICIES,
    EpisodeTraffic,
    TrafficSpec,
    _batch,  # the jitted batch, to inspect its first pass
    episode_traffic,
    phase_params,
    traffic_batch,
    traffic_for_episodes,
    traffic_from_record,
)
from mcjax.traffic.reachability import occupancy

DIST = builtin_distribution()
K = 20  # scenario.steps, shortened for speed
# the follower starts at a time gap of exactly 1.2 s, so both follower rules occur
# the paper variant: exact fine-grid reachability (Eq. 8) and the worst case mu g
CFG = Config(variant="paper").replace(**{"scenario.steps": K, "scenario.sv_x0_m": (812.5, 776.5)})
ARRAYS = ("ev_init", "init_draws", "init_ok", "sv_x", "sv_v", "sv_a", "acc_bounds",
          "needs_full")
ONE = ("estimated",)  # fewer policies compile faster where one suffices

EPISODE = jax.jit(episode_traffic, static_argnames=("spec", "full"))


def key_of(cfg, i):
    return jax.random.fold_in(jax.random.PRNGKey(cfg.run.seed), i)


def single(cfg, i, policies=POLICIES, full=False):
    """Episode i alone: the unbatched single-episode function, jitted, as numpy."""
    spec = TrafficSpec.from_config(cfg, policies)
    out = EPISODE(key_of(cfg, i), phase_params(cfg, DIST), spec, full)
    return jax.tree_util.tree_map(np.asarray, out)


def row(batch, i):
    return jax.tree_util.tree_map(lambda a: a[i], batch)


def assert_same(a: EpisodeTraffic, b: EpisodeTraffic, exact=True):
    """Equal episodes; ``b`` may hold more policies than ``a``."""
    for name in ARRAYS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.occupancy.keys() == a.occupancy_empty.keys() <= b.occupancy.keys()
    for p in a.occupancy:
        if exact:
            np.testing.assert_array_equal(a.occupancy[p], b.occupancy[p], err_msg=p)
        else:
            np.testing.assert_allclose(a.occupancy[p], b.occupancy[p], rtol=1e-15, atol=1e-12,
                                       err_msg=p)
        np.testing.assert_array_equal(a.occupancy_empty[p], b.occupancy_empty[p], err_msg=p)


@pytest.fixture(scope="module")
def batch7():
    return traffic_batch(CFG, np.arange(7), dist=DIST)


@pytest.fixture(scope="module")
def batch1000():
    return traffic_batch(CFG, np.arange(1000), ONE, dist=DIST)


# ----------------------------------------------------------------------------- batching


def test_shapes_and_dtypes(batch7):
    e, s, n = 7, 2, CFG.scenario.horizon
    assert batch7.sv_x.shape == batch7.sv_v.shape == (e, K + 1, s)
    assert batch7.sv_a.shape == (e, K, s)
    assert batch7.acc_bounds.shape == (e, K, s, 2)
    assert batch7.needs_full.shape == (e,) and batch7.needs_full.dtype == bool
    assert set(batch7.occupancy) == set(batch7.occupancy_empty) == set(POLICIES)
    for p in POLICIES:
        assert batch7.occupancy[p].shape == (e, K, s, n + 1, 2)
        assert batch7.occupancy[p].dtype == np.float64
        assert batch7.occupancy_empty[p].shape == (e, K, s, n + 1)
        assert batch7.occupancy_empty[p].dtype == bool
    for name in ("sv_x", "sv_v", "sv_a", "acc_bounds"):
        assert getattr(batch7, name).dtype == np.float64
        assert isinstance(getattr(batch7, name), np.ndarray)


def test_batch_rows_equal_the_per_episode_loop(batch7):
    for i in (0, 3, 6):
        assert_same(single(CFG, i), row(batch7, i))
    assert not np.array_equal(batch7.sv_a[0], batch7.sv_a[1])  # episodes differ


def test_episode_does_not_depend_on_batch_size_or_company(batch7, batch1000):
    assert_same(row(traffic_batch(CFG, [5], ONE, dist=DIST), 0), row(batch7, 5))
    for i in range(7):
        assert_same(row(batch1000, i), row(batch7, i))
    # index order and neighbours do not matter either (the same shape as batch7)
    b = traffic_batch(CFG, [999, 2, 500, 6, 4, 3, 1], dist=DIST)
    for j, i in enumerate([999, 2, 500, 6, 4, 3, 1]):
        assert_same(row(batch1000, i), row(b, j))


@pytest.mark.parametrize("chunk,count", [(3, 7), (64, 70)])
def test_chunking_does_not_change_episodes(batch1000, chunk, count):
    seen = []
    for idx, out in traffic_for_episodes(CFG, range(count), ONE, chunk_size=chunk, dist=DIST):
        assert len(idx) <= chunk and out.sv_x.shape[0] == len(idx)
        for j, i in enumerate(idx):
            assert_same(row(out, j), row(batch1000, i))
        seen.extend(idx.tolist())
    assert seen == list(range(count))


def test_seed_changes_the_traffic(batch7):
    other = traffic_batch(CFG.replace(**{"run.seed": 1}), np.arange(7), dist=DIST)
    assert not np.array_equal(other.sv_a, batch7.sv_a)


def test_jit_equals_eager_for_one_episode():
    cfg = Config().replace(**{"scenario.steps": 2, "scenario.horizon": 4, "nmpc.horizon": 4})
    pol = ("estimated",)
    spec = TrafficSpec.from_config(cfg, pol)
    params = phase_params(cfg, DIST)
    jitted = single(cfg, 3, pol)
    with jax.disable_jit():
        eager = jax.tree_util.tree_map(np.asarray, episode_traffic(key_of(cfg, 3), params, spec))
    # XLA:CPU contracts a * b + c into FMAs in jitted code (e.g. v0 + m c in the O(N)
    # reachability path), so positions agree to the last bit or two, not bit for bit
    assert_same(jitted, eager, exact=False)


# ----------------------------------------------------------------------------- contents


def test_trajectories_follow_the_sv_rules_and_eq2(batch1000):
    dt, b = 0.25, batch1000
    np.testing.assert_array_equal(b.sv_x[:, 0], np.broadcast_to([812.5, 776.5], (1000, 2)))
    np.testing.assert_array_equal(b.sv_v[:, 0], 30.0)
    np.testing.assert_allclose(b.sv_x[:, 1:], b.sv_x[:, :-1] + dt * b.sv_v[:, :-1]
                               + 0.5 * dt * dt * b.sv_a, rtol=1e-15, atol=1e-12)
    np.testing.assert_allclose(b.sv_v[:, 1:], b.sv_v[:, :-1] + dt * b.sv_a, rtol=0,
                               atol=1e-12)
    lead_x, lead_a = b.sv_x[:, :-1, 0], b.sv_a[:, :, 0]
    assert np.all(lead_a[lead_x < 851.0] == 0.0)
    past = lead_a[lead_x >= 851.0]
    assert past.size and np.all((past >= 0.9006) & (past <= 1.0490))
    gap = (b.sv_x[:, :-1, 0] - b.sv_x[:, :-1, 1]) / b.sv_v[:, :-1, 1]
    short = (gap <= 1.2) | (b.sv_v[:, :-1, 1] >= 40.0)
    assert short.any() and (~short).any()
    assert np.all(b.sv_a[:, :, 1][short] <= 0)
    assert (b.sv_a[:, :, 1][~short] > 0).any()


def test_acc_bounds_are_the_running_extrema(batch7):
    for e in range(7):
        for t in range(K):
            info = np.concatenate([np.broadcast_to([[-0.01, 0.01]], (2, 2)),
                                   batch7.sv_a[e, :t].T], axis=1)  # f[S, 2 + t]
            np.testing.assert_array_equal(batch7.acc_bounds[e, t, :, 0], info.min(axis=1))
            np.testing.assert_array_equal(batch7.acc_bounds[e, t, :, 1], info.max(axis=1))


def test_policies_use_their_acceleration_sets(batch7):
    b, l_veh, n = batch7, 4.3, CFG.scenario.horizon
    i = np.arange(n + 1)
    zero = b.occupancy["zero"]
    want = b.sv_x[:, :-1, :, None] + b.sv_v[:, :-1, :, None] * i * 0.25
    np.testing.assert_allclose(zero[..., 0], want - l_veh, rtol=0, atol=1e-9)
    np.testing.assert_allclose(zero[..., 1], want + l_veh, rtol=0, atol=1e-9)
    fn = functools.partial(occupancy, dt=0.25, n=n, v_max=50.0, half_extent=l_veh)
    for e, k, s in [(0, 0, 0), (2, 7, 1), (6, K - 1, 0), (4, 12, 1)]:
        x, v = jnp.asarray(b.sv_x[e, k, s]), jnp.asarray(b.sv_v[e, k, s])
        lo, hi = b.acc_bounds[e, k, s]
        est = np.asarray(fn(x, v, jnp.asarray(lo), jnp.asarray(hi))[0])
        np.testing.assert_allclose(b.occupancy["estimated"][e, k, s], est, rtol=0, atol=1e-9)
        w = jnp.asarray(6.958)
        wc = np.asarray(fn(x, v, -w, w)[0])
        np.testing.assert_allclose(b.occupancy["worst_case"][e, k, s], wc, rtol=0, atol=1e-9)
    assert not any(b.occupancy_empty[p].any() for p in POLICIES)
    # the default I_0 = {±0.01} makes the step-0 estimated box a thin one
    width = b.occupancy["estimated"][:, 0, :, -1, 1] - b.occupancy["estimated"][:, 0, :, -1, 0]
    np.testing.assert_allclose(width, 2 * l_veh + 0.01 * 25.0, atol=1e-9)


def test_unknown_policy():
    with pytest.raises(ValueError, match="policy 'nope'"):
        TrafficSpec.from_config(CFG, ("nope",))


def test_three_svs():
    cfg = CFG.replace(**{"scenario.sv_x0_m": (812.5, 772.5, 732.5),
                         "scenario.sv_v0_mps": (30.0, 30.0, 30.0), "scenario.horizon": 5,
                         "nmpc.horizon": 5})
    out = traffic_batch(cfg, np.arange(2), policies=ONE, dist=DIST)
    assert set(out.occupancy) == set(out.occupancy_empty) == {"estimated"}
    assert out.sv_x.shape == (2, K + 1, 3)
    assert out.occupancy["estimated"].shape == (2, K, 3, 6, 2)
    assert np.all(out.sv_a[:, :6, 0] == 0.0)
    assert (out.sv_a[:, :, 2] != 0).all()  # the third SV is a sampling follower


# ----------------------------------------------------------------------------- replay


def test_replay_from_record_reproduces_the_episode(batch7):
    ep = row(batch7, 4)
    rec = traffic_from_record(CFG, ep.sv_x, ep.sv_v, ep.sv_a, dist=DIST)
    np.testing.assert_array_equal(rec.acc_bounds, ep.acc_bounds)
    # replay runs eagerly (no FMA contraction): occupancies agree to the last bit or two
    assert_same(rec, ep, exact=False)


SAMPLED = CFG.replace(**{"estimation.initial": "sampled", "estimation.initial_size": 16384})


def test_sampled_initial_set(batch7):
    out = traffic_batch(SAMPLED, np.arange(4), policies=ONE, dist=DIST)
    b0 = out.acc_bounds[:, 0]  # f[E, S, 2]
    assert not np.allclose(b0, np.broadcast_to([-0.01, 0.01], b0.shape))
    assert np.all((b0[:, 0] >= 0.9006) & (b0[:, 0] <= 1.0490))  # leader's window sampler
    assert np.all(b0[:, 1, 0] < DIST.quantile(0.001)) and np.all(b0[:, 1, 1] > 1.38)
    assert np.unique(b0[:, 1, 0]).size == 4  # each episode has its own I_0
    # the SV trajectories do not depend on I_0 (separate keys)
    np.testing.assert_array_equal(out.sv_a, batch7.sv_a[:4])
    # replaying episode 0 (the key traffic_from_record uses) reproduces its I_0 and boxes
    rec = traffic_from_record(SAMPLED, out.sv_x[0], out.sv_v[0], out.sv_a[0],
                              policies=ONE, dist=DIST)
    np.testing.assert_array_equal(rec.acc_bounds, out.acc_bounds[0])
    np.testing.assert_allclose(rec.occupancy["estimated"], out.occupancy["estimated"][0],
                               rtol=1e-15, atol=1e-12)


# ----------------------------------------------------------------------------- needs_full

# The follower starts at 49.5 m/s with |I_0| = 2 draws: where both are > 0 and one is large
# enough to reach v_adm within the horizon, its step-0 box needs the O(N^2) sweep. A short
# horizon keeps the compilation of that sweep cheap.
H = 8
MIXED = Config().replace(**{
    "scenario.steps": 3, "scenario.horizon": H, "nmpc.horizon": min(H, 10),
    "scenario.sv_v0_mps": (30.0, 49.5),
    "estimation.initial": "sampled", "estimation.initial_size": 2})


def test_needs_full_episodes_are_recomputed():
    pol, idx = ONE, np.arange(24)
    out = traffic_batch(MIXED, idx, policies=pol, dist=DIST)
    # the first, O(N) pass of the batch (the same compiled call traffic_batch made)
    spec = TrafficSpec.from_config(MIXED, pol)
    first = _batch(MIXED.run.seed, jnp.asarray(idx), phase_params(MIXED, DIST), spec)
    fast = [row(jax.tree_util.tree_map(np.asarray, first), i) for i in idx]
    flagged = np.array([bool(f.needs_full) for f in fast])
    assert 0 < flagged.sum() < len(idx)  # a mixed batch
    changed = 0
    for i in idx:
        if flagged[i]:
            full = single(MIXED, i, pol, full=True)
            assert bool(row(out, i).needs_full)  # it needed, and got, the full sweep
            assert_same(row(out, i), full._replace(needs_full=np.asarray(True)))
            changed += np.abs(fast[i].occupancy["estimated"]
                              - full.occupancy["estimated"]).max() > 1e-3
        else:
            assert_same(row(out, i), fast[i])
    assert changed > 0  # the recomputation matters
    # the flagged ones are exactly the one-sided step-0 bounds of the follower that saturate
    b0 = out.acc_bounds[:, 0, 1]
    np.testing.assert_array_equal(flagged, (b0[:, 0] > 0) & (49.5 + 0.25 * b0[:, 1] * H > 50.0))
