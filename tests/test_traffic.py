"""SV behaviour models (docs/design.md §1.4, Eq. 2) and online acceleration bounds (Eq. 6-7)."""

import functools

import numpy as np
import pytest
from scipy import stats

from mcjax.config import Config
from mcjax.distribution import builtin_distribution
from mcjax.traffic._jax import jax, jnp
from mcjax.traffic.bounds import initial_bounds, running_bounds, uniform_extremes
from mcjax.traffic.models import (
    SVState,
    make_params,
    model_names,
    rollout,
    sampler_window,
    sv_accelerations,
    sv_models,
    sv_step,
)

DIST = builtin_distribution()


def _cfg(n):
    return Config().replace(**{"scenario.sv_x0_m": [812.5 - 40.0 * s for s in range(n)],
                               "scenario.sv_v0_mps": [30.0] * n})


PARAMS3 = make_params(_cfg(3), DIST)
PARAMS = {n: make_params(_cfg(n), DIST) for n in (2, 3)}  # the paper's models, 2 or 3 SVs
NAMES = {n: model_names(_cfg(n)) for n in (2, 3)}
MODELS = {n: sv_models(_cfg(n)) for n in (2, 3)}  # the objects the stepping functions take
LEAD_RANGE = (0.9006, 1.0490)  # the leader's window in m/s^2 (docs/design.md §1.4)
KEYS = jax.vmap(jax.random.PRNGKey)(jnp.arange(64))


def state(x, v):
    return SVState(jnp.asarray(x, jnp.float64), jnp.asarray(v, jnp.float64))


@functools.partial(jax.jit, static_argnames=("models", "method"))
def _accs(s, keys, params, models, method):
    return jax.vmap(lambda k: sv_accelerations(s, k, params, models, method))(keys)


def accs(x, v, method="nearest"):
    """Accelerations f[keys, S] of the same state under every key of KEYS."""
    n = len(x)
    return np.asarray(_accs(state(x, v), KEYS, PARAMS[n], MODELS[n], method))


# A reference follower state far behind its leader, below the cap: the rule is false, so its
# acceleration is the raw sample. The samples depend on the key only, never on the state
# (common random numbers), so rules are checked draw by draw against it.
FREE = accs([1000.0, 0.0], [30.0, 30.0])[:, 1]


def test_params_from_config():
    p = PARAMS3
    assert NAMES[3] == ("highd_leader", "highd_follower", "highd_follower")
    assert p.windows.shape == (3, 2)
    np.testing.assert_allclose(np.asarray(p.windows[0]), [0.985100, 0.993712], atol=1e-6)
    highd = p.models[0]  # shared by leader and followers
    assert float(p.dt) == 0.25 and float(highd.speed_cap) == 40.0
    assert float(highd.lead_trigger_x) == 851.0 and float(highd.time_gap) == 1.2
    assert p.xi.dtype == jnp.float64 and p.xi.shape == (1000,)
    win = np.asarray(sampler_window(p, 3))
    np.testing.assert_array_equal(win[1:], [[0.0, 1.0], [0.0, 1.0]])


def test_free_follower_samples_the_full_distribution():
    assert np.all(np.isin(FREE, DIST.xi))
    assert (FREE > 0).any() and (FREE < 0).any()  # with a large gap it can accelerate
    # different keys give different draws
    assert np.unique(FREE).size > 40


# ----------------------------------------------------------------------------- leader


@pytest.mark.parametrize("x", [812.5, 850.0, np.nextafter(851.0, 0.0)])
def test_leader_holds_below_the_trigger(x):
    a = accs([x, x - 40.0], [30.0, 30.0])[:, 0]
    np.testing.assert_array_equal(a, 0.0)


@pytest.mark.parametrize("x", [851.0, 857.5, 990.0])
@pytest.mark.parametrize("method", ["nearest", "interp"])
def test_leader_samples_its_window_past_the_trigger(x, method):
    a = accs([x, x - 40.0], [30.0, 30.0], method)[:, 0]
    assert a.min() >= LEAD_RANGE[0] and a.max() <= LEAD_RANGE[1]
    assert np.unique(a).size > 10  # a sample, not a constant
    if method == "nearest":
        assert np.all(np.isin(a, DIST.xi))


@pytest.mark.parametrize("v", [40.0, 40.5, 55.0])
def test_leader_stops_accelerating_at_the_speed_cap(v):
    a = accs([900.0, 700.0], [v, 30.0])[:, 0]
    np.testing.assert_array_equal(a, 0.0)
    a_below = accs([900.0, 700.0], [np.nextafter(40.0, 0.0), 30.0])[:, 0]
    assert np.all(a_below > 0)


# ----------------------------------------------------------------------------- follower


@pytest.mark.parametrize("gap,v", [
    (36.0, 30.0),  # exactly 1.2 s: the rule is "<="
    (10.0, 30.0),
    (0.0, 30.0),
    (-5.0, 30.0),  # leader behind: negative time gap
    (0.5, 1.0),
])
def test_follower_with_a_short_time_gap_brakes_or_holds(gap, v):
    a = accs([900.0, 900.0 - gap], [30.0, v])[:, 1]
    assert np.all(a <= 0)
    np.testing.assert_array_equal(a, -np.abs(FREE))


@pytest.mark.parametrize("gap,v", [(36.0 + 1e-9, 30.0), (100.0, 30.0), (48.1, 40.0 - 1e-9)])
def test_follower_with_a_long_time_gap_applies_its_sample(gap, v):
    a = accs([900.0, 900.0 - gap], [30.0, v])[:, 1]
    np.testing.assert_array_equal(a, FREE)
    assert (a > 0).any()


@pytest.mark.parametrize("v", [40.0, 45.0])
def test_follower_at_the_speed_cap_brakes_or_holds_even_with_a_long_gap(v):
    a = accs([2000.0, 0.0], [30.0, v])[:, 1]
    assert np.all(a <= 0)
    np.testing.assert_array_equal(a, -np.abs(FREE))


def test_standing_follower_time_gap_rule():
    # v = 0: (x_lead - x)/0 is +inf (lead ahead: rule false), -inf (lead behind: rule true),
    # NaN (same position: rule false), docs/design.md §1.4.
    ahead = accs([900.0, 800.0], [30.0, 0.0])[:, 1]
    np.testing.assert_array_equal(ahead, FREE)
    behind = accs([800.0, 900.0], [30.0, 0.0])[:, 1]
    np.testing.assert_array_equal(behind, -np.abs(FREE))
    level = accs([850.0, 850.0], [30.0, 0.0])[:, 1]
    np.testing.assert_array_equal(level, FREE)


def test_three_svs_each_follower_watches_the_sv_ahead_of_it():
    # SV 2 is 10 m behind SV 1 (short gap) but 510 m behind SV 0; SV 1 is 500 m behind SV 0.
    a = accs([1000.0, 500.0, 490.0], [30.0, 30.0, 30.0])
    free3 = accs([1000.0, 500.0, 0.0], [30.0, 30.0, 30.0])
    np.testing.assert_array_equal(a[:, 1], free3[:, 1])
    assert (a[:, 1] > 0).any()
    np.testing.assert_array_equal(a[:, 2], -np.abs(free3[:, 2]))
    # SV 1 too close to SV 0, SV 2 far behind SV 1
    b = accs([1000.0, 990.0, 0.0], [30.0, 30.0, 30.0])
    np.testing.assert_array_equal(b[:, 1], -np.abs(free3[:, 1]))
    np.testing.assert_array_equal(b[:, 2], free3[:, 2])
    # the leader rules hold for SV 0 only: past the trigger it samples the window
    assert np.all((a[:, 0] >= LEAD_RANGE[0]) & (a[:, 0] <= LEAD_RANGE[1]))
    assert (np.abs(a[:, 2] - LEAD_RANGE[0]) > 0.2).any()


# ----------------------------------------------------------------------------- Eq. 2


# Jitted entry points. T = 0.25 makes every product in Eq. 2 exact, so the update matches
# numpy bit for bit even where XLA fuses a multiply-add into an FMA.
STEP = jax.jit(jax.vmap(lambda s, k, p: sv_step(s, k, p, MODELS[3]), in_axes=(0, 0, None)))
ACC = jax.jit(jax.vmap(lambda s, k, p: sv_accelerations(s, k, p, MODELS[3]),
                       in_axes=(0, 0, None)))
ROLLOUT = jax.jit(rollout, static_argnames=("steps", "models", "method"))


def test_step_is_eq2_exactly_and_speeds_are_not_clipped():
    rng = np.random.default_rng(3)
    x = np.sort(rng.uniform(700.0, 1000.0, (64, 3)), axis=1)[:, ::-1].copy()
    v = rng.uniform(0.0, 45.0, (64, 3))
    x[:32] = [2000.0, 1000.0, 0.0]  # followers far behind: free samples
    v[:32, 1:] = 0.0  # standing followers with a negative sample reverse
    nxt, a = STEP(state(x, v), KEYS, PARAMS3)
    a = np.asarray(a)
    np.testing.assert_array_equal(a, np.asarray(ACC(state(x, v), KEYS, PARAMS3)))
    assert (a != 0).any(axis=0).all()
    dt = 0.25
    np.testing.assert_array_equal(np.asarray(nxt.x), x + dt * v + 0.5 * dt * dt * a)
    np.testing.assert_array_equal(np.asarray(nxt.v), v + dt * a)
    assert (np.asarray(nxt.v)[:32, 1:] < 0).any()  # not clipped: standing followers reverse


def test_rollout_shapes_and_consistency():
    n_svs, steps = 3, 30
    x0 = 812.5 - 40.0 * np.arange(n_svs)
    init = state(x0, np.full(n_svs, 30.0))
    states, acc = ROLLOUT(init, jax.random.PRNGKey(7), PARAMS3, steps, MODELS[3])
    xs, vs, acc = np.asarray(states.x), np.asarray(states.v), np.asarray(acc)
    assert xs.shape == vs.shape == (steps + 1, n_svs) and acc.shape == (steps, n_svs)
    assert xs.dtype == np.float64
    np.testing.assert_array_equal(xs[0], x0)
    np.testing.assert_array_equal(vs[0], 30.0)
    dt = 0.25
    np.testing.assert_allclose(xs[1:], xs[:-1] + dt * vs[:-1] + 0.5 * dt * dt * acc,
                               rtol=1e-14, atol=1e-12)
    np.testing.assert_allclose(vs[1:], vs[:-1] + dt * acc, rtol=1e-14, atol=1e-12)
    # every applied acceleration is what the model gives for the state of that row
    keys = jax.random.split(jax.random.PRNGKey(7), steps)
    want = ACC(state(xs[:-1], vs[:-1]), keys, PARAMS3)
    np.testing.assert_array_equal(acc, np.asarray(want))


def test_rollout_nominal_schedule_leader_first_samples_at_step_6():
    states, acc = ROLLOUT(state([812.5, 772.5], [30.0, 30.0]), jax.random.PRNGKey(0), PARAMS[2],
                          20, MODELS[2])
    acc = np.asarray(acc)
    np.testing.assert_array_equal(acc[:6, 0], 0.0)  # x_k = 812.5 + 7.5 k < 851 for k < 6
    assert np.all(acc[6:, 0] >= LEAD_RANGE[0])
    assert float(states.x[6, 0]) == 857.5


# ----------------------------------------------------------------------------- bounds


def test_running_bounds_against_brute_force():
    rng = np.random.default_rng(0)
    for k_steps, n_svs in [(17, 3)]:
        init = np.sort(rng.normal(size=(n_svs, 2)), axis=1)
        acc = rng.normal(size=(k_steps, n_svs))
        got = np.asarray(running_bounds(jnp.asarray(init), jnp.asarray(acc)))
        assert got.shape == (k_steps, n_svs, 2)
        for t in range(k_steps):
            for s in range(n_svs):
                info = np.concatenate([init[s], acc[:t, s]])  # I_0 and a_0..a_{t-1}
                assert got[t, s, 0] == info.min() and got[t, s, 1] == info.max()


def _min_cdf(n):
    return lambda x: -np.expm1(n * np.log1p(-np.clip(x, 0.0, 1.0)))


@pytest.mark.parametrize("n", [4, 16384])
def test_uniform_extremes_have_the_order_statistics_law(n):
    u_min, u_max = uniform_extremes(jax.random.PRNGKey(n), n, (4000,))
    u_min, u_max = np.asarray(u_min), np.asarray(u_max)
    assert u_min.shape == u_max.shape == (4000,)
    assert np.all((0 <= u_min) & (u_min <= u_max) & (u_max <= 1))
    assert stats.kstest(u_max, lambda x: np.clip(x, 0, 1) ** n).pvalue > 0.01
    assert stats.kstest(u_min, _min_cdf(n)).pvalue > 0.01
    # the joint law: the range of n uniforms is Beta(n - 1, 2)
    assert stats.kstest(u_max - u_min, stats.beta(n - 1, 2).cdf).pvalue > 0.01
    # power check: these are not the extremes of n / 2 draws
    assert stats.kstest(u_max, lambda x: np.clip(x, 0, 1) ** (n // 2)).pvalue < 1e-6


def test_uniform_extremes_of_one_draw():
    lo, hi = uniform_extremes(jax.random.PRNGKey(1), 1, (3000,))
    np.testing.assert_array_equal(np.asarray(lo), np.asarray(hi))
    assert stats.kstest(np.asarray(hi), "uniform").pvalue > 0.01


def test_uniform_extremes_brute_force_comparison():
    # same law as min/max of explicit draws (two-sample KS)
    n = 16
    lo, hi = uniform_extremes(jax.random.PRNGKey(2), n, (3000,))
    u = np.random.default_rng(3).random((3000, n))
    assert stats.ks_2samp(np.asarray(lo), u.min(1)).pvalue > 0.01
    assert stats.ks_2samp(np.asarray(hi), u.max(1)).pvalue > 0.01


def test_initial_bounds_default():
    win = sampler_window(PARAMS3, 3)
    b = np.asarray(initial_bounds(jax.random.PRNGKey(0), win, PARAMS3.xi, PARAMS3.cdf,
                                  "default", (-0.01, 0.01), 16))
    np.testing.assert_array_equal(b, [[-0.01, 0.01]] * 3)
    b = np.asarray(initial_bounds(jax.random.PRNGKey(0), win, PARAMS3.xi, PARAMS3.cdf,
                                  "default", (0.3, -0.2, 0.1), 16))
    np.testing.assert_array_equal(b, [[-0.2, 0.3]] * 3)


@pytest.mark.parametrize("size", [1, 16, 16384])
@pytest.mark.parametrize("method", ["nearest", "interp"])
def test_initial_bounds_sampled_lie_in_each_svs_sampler_range(size, method):
    win = sampler_window(PARAMS3, 3)
    out = np.stack([
        np.asarray(initial_bounds(k, win, PARAMS3.xi, PARAMS3.cdf, "sampled", (-0.01, 0.01),
                                  size, method))
        for k in KEYS[:16]
    ])  # f[keys, S, 2]
    assert out.shape == (16, 3, 2)
    assert np.all(out[..., 0] <= out[..., 1])
    lead, follow = out[:, 0], out[:, 1:]
    assert lead.min() >= LEAD_RANGE[0] and lead.max() <= LEAD_RANGE[1]
    assert follow.min() >= DIST.xi[0] and follow.max() <= DIST.xi[-1]
    if method == "nearest":
        assert np.all(np.isin(out, DIST.xi))
    if size == 1:
        np.testing.assert_array_equal(out[..., 0], out[..., 1])
    if size == 16384:
        # 16384 draws reach far into both tails (P(miss the 0.1 % tail) ~ 1e-7)
        assert follow[..., 0].max() < DIST.quantile(0.001)
        assert follow[..., 1].min() > DIST.quantile(0.999)
        assert np.all(lead[:, 1] - lead[:, 0] > 0.1)
    assert np.unique(out[:, 1, 0]).size > 1  # keys give different sets
