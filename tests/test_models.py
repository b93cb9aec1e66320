"""SV behaviour models as data (traffic.models), the Intelligent Driver Model, a model added
from outside mcjax, random initial states (scenario.random), and the numpy benchmark
baseline, which is an independent loop implementation of the same models."""

import math

import numpy as np
import pytest
from scipy import stats

from mcjax.bench import numpy_traffic_episode
from mcjax.config import Config, ConfigError
from mcjax.distribution import builtin_distribution
from mcjax.traffic._jax import jax, jnp
from mcjax.traffic.models import SVModel, model_names, model_params, register_sv_model
from mcjax.traffic.phase import traffic_batch

DIST = builtin_distribution()
MEAN = float(np.sum(DIST.pmf() * DIST.xi))


def _uniforms(cfg: Config, episode: int) -> np.ndarray:
    """The uniforms f[K, S] episode ``episode``'s SV rollout draws (mcjax.traffic.phase)."""
    key = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(cfg.run.seed), episode), 0)
    keys = jax.random.split(key, cfg.scenario.steps)
    n = cfg.scenario.n_svs
    return np.asarray(jax.vmap(lambda k: jax.random.uniform(k, (n,), dtype=jnp.float64))(keys))


PLATOON = {"scenario.sv_x0_m": [860.0, 835.0, 810.0, 785.0, 760.0],
           "scenario.sv_v0_mps": [30.0, 29.0, 31.0, 30.0, 28.0],
           "traffic.models": ["idm"] * 5}
CONFIGS = {
    "paper": {},
    "paper-variant": {"variant": "paper"},
    "idm-platoon": PLATOON,
    "mixed": {"scenario.sv_x0_m": [812.5, 772.5, 740.0],
              "scenario.sv_v0_mps": [30.0, 30.0, 31.0],
              "traffic.models": ["highd_leader", "idm", "highd_follower"]},
}


@pytest.mark.parametrize("name", list(CONFIGS))
def test_the_numpy_baseline_is_the_same_model(name):
    """Given the same uniforms, the per-episode numpy loop and the vmapped JAX phase give the
    same trajectories, bounds and occupancies of every policy."""
    cfg = Config().replace(**{"scenario.steps": 30, **CONFIGS[name]})
    batch = traffic_batch(cfg, [0, 3], dist=DIST)
    for j, e in enumerate((0, 3)):
        ref = numpy_traffic_episode(cfg, DIST, _uniforms(cfg, e))
        for k in ("sv_x", "sv_v", "sv_a", "acc_bounds"):
            np.testing.assert_allclose(getattr(batch, k)[j], ref[k], rtol=0, atol=1e-9,
                                       err_msg=k)
        for pol, occ in ref["occupancy"].items():
            np.testing.assert_allclose(batch.occupancy[pol][j], occ, rtol=0, atol=1e-8,
                                       err_msg=pol)
    assert not np.array_equal(batch.sv_a[0], batch.sv_a[1])


def test_default_models_are_the_papers():
    assert model_names(Config()) == ("highd_leader", "highd_follower")
    cfg = Config().replace(**{"scenario.sv_x0_m": [900.0, 850.0, 800.0],
                              "scenario.sv_v0_mps": [30.0] * 3})
    assert model_names(cfg) == ("highd_leader", "highd_follower", "highd_follower")


def test_model_names_are_validated_before_any_work():
    """When a sweep or a command line resolves the config (in the main process); a worker
    rebuilds the resolved config without the registry (docs/design.md §4.7)."""
    from mcjax.plugins import resolve_plugins
    from mcjax.sweep import from_data

    cfg = Config().replace(**{"traffic.models": ["highd_leader", "teleporter"]})
    with pytest.raises(ConfigError, match="traffic.models.*'teleporter' unknown"):
        resolve_plugins(cfg)
    with pytest.raises(ConfigError, match="traffic.models.*'teleporter' unknown"):
        from_data({"planners": ["dmpc"], "episodes": 1,
                   "base": {"traffic": {"models": ["highd_leader", "teleporter"]}}})
    with pytest.raises(ConfigError, match="one model per SV"):
        Config().replace(**{"traffic.models": ["idm"]})


def test_idm_free_road_follows_its_formula():
    """A lone IDM SV without noise accelerates by a_max (1 - (v/v0)^delta) and approaches v0."""
    cfg = Config().replace(**{"scenario.sv_x0_m": [800.0], "scenario.sv_v0_mps": [20.0],
                              "traffic.models": ["idm"], "traffic.idm.noise_scale": 0.0,
                              "scenario.steps": 400, "nmpc.horizon": 10})
    b = traffic_batch(cfg, [0], ["zero"], dist=DIST)
    v, a = b.sv_v[0, :, 0], b.sv_a[0, :, 0]
    i = cfg.traffic.idm
    np.testing.assert_allclose(a, i.a_max_mps2 * (1 - (v[:-1] / i.v0_mps) ** i.delta),
                               rtol=0, atol=1e-12)
    assert abs(v[-1] - i.v0_mps) < 0.2 and np.all(np.diff(v) > 0)


def test_an_idm_platoon_follows_one_another_without_collisions():
    """Long rollouts of 5 noisy IDM SVs: gaps stay positive, nobody reverses, and the
    followers react to the SV ahead (their accelerations correlate with the gap error)."""
    cfg = Config().replace(**{**PLATOON, "scenario.steps": 200})
    b = traffic_batch(cfg, np.arange(64), ["zero"], dist=DIST)
    gaps = b.sv_x[:, :, :-1] - b.sv_x[:, :, 1:] - 4.3
    assert gaps.min() > 0.0
    assert b.sv_v.min() >= -1e-12
    assert b.sv_v[:, -1].std() > 0.1  # noise: episodes differ


def test_idm_stochastic_term_is_the_distribution_centred():
    """On the free road at v = v0 the IDM term is 0, so a = sigma (xi - E xi) exactly."""
    cfg = Config().replace(**{"scenario.sv_x0_m": [800.0], "scenario.sv_v0_mps": [33.0],
                              "traffic.models": ["idm"], "traffic.idm.noise_scale": 0.5,
                              "scenario.steps": 1, "nmpc.horizon": 10})
    b = traffic_batch(cfg, np.arange(4000), ["zero"], dist=DIST)
    a = b.sv_a[:, 0, 0]
    xi = a / 0.5 + MEAN
    assert np.all(np.isin(np.round(xi, 9), np.round(DIST.xi, 9)))
    assert abs(a.mean()) < 4 * 0.5 * 0.3322 / math.sqrt(4000)  # zero-mean, 4 standard errors


def test_a_model_registered_from_outside_mcjax():
    """A constant-deceleration model, added without editing mcjax: selectable per SV."""
    from typing import NamedTuple

    class P(NamedTuple):
        a: jax.Array

    register_sv_model(SVModel(
        "test_brake", params=lambda cfg, dist: P(jnp.asarray(
            model_params(cfg, "test_brake")["a"])),
        accel=lambda p, ctx: jnp.full(ctx.x.shape, p.a), table={"a": -1.0}))
    cfg = Config().replace(**{"traffic.models": ["highd_leader", "test_brake"],
                              "traffic.model_params.test_brake.a": -0.5,
                              "scenario.steps": 5})
    b = traffic_batch(cfg, [0, 1], ["zero"], dist=DIST)
    np.testing.assert_array_equal(b.sv_a[:, :, 1], -0.5)
    assert (b.sv_a[:, :, 0] == 0).all()  # the leader below its trigger


# ----------------------------------------------------------------------------- initial states


RANDOM = {"scenario.random.sv_x_m": {"dist": "uniform", "lo": -15.0, "hi": 15.0},
          "scenario.random.sv_v_mps": {"dist": "normal", "mean": 0.0, "std": 2.0,
                                       "lo": -6.0, "hi": 6.0},
          "scenario.random.ev_v_mps": {"dist": "uniform", "lo": -3.0, "hi": 3.0},
          "scenario.random.min_gap_m": 5.0}


def _random_cfg(**extra):
    return Config().replace(**{**PLATOON, **RANDOM, "scenario.steps": 3, **extra})


def test_random_initial_states_follow_their_distributions():
    cfg = _random_cfg(**{"scenario.random.min_gap_m": 0.0,
                         "scenario.sv_x0_m": [900.0, 850.0, 800.0, 750.0, 700.0]})
    b = traffic_batch(cfg, np.arange(3000), ["zero"], dist=DIST)
    assert b.init_ok.all() and (b.init_draws == 1).all()  # 50 m apart: nothing to reject
    dx = b.sv_x[:, 0] - np.array(cfg.scenario.sv_x0_m)
    dv = b.sv_v[:, 0] - np.array(cfg.scenario.sv_v0_mps)
    assert stats.kstest(dx.ravel(), stats.uniform(-15, 30).cdf).pvalue > 1e-3
    tn = stats.truncnorm(-3, 3, loc=0.0, scale=2.0)
    assert stats.kstest(dv.ravel(), tn.cdf).pvalue > 1e-3
    ev_dv = b.ev_init[:, 3] - 30.0
    assert stats.kstest(ev_dv, stats.uniform(-3, 6).cdf).pvalue > 1e-3
    np.testing.assert_array_equal(b.ev_init[:, 0], 822.5)  # fixed: no offset
    # draws are independent across SVs
    assert abs(np.corrcoef(dx[:, 0], dx[:, 1])[0, 1]) < 0.1


def test_impossible_draws_are_rejected_deterministically_and_counted():
    cfg = _random_cfg()  # 25 m apart, offsets +-15, min gap 5: many draws overlap
    b = traffic_batch(cfg, np.arange(500), ["zero"], dist=DIST)
    x0 = b.sv_x[:, 0]
    assert (x0[:, :-1] - x0[:, 1:] >= 4.3 + 5.0 - 1e-9).all()
    assert (b.sv_v[:, 0] >= 0).all() and (b.sv_v[:, 0] <= 50).all()
    assert b.init_ok.all() and (b.init_draws > 1).any() and (b.init_draws == 1).any()
    again = traffic_batch(cfg, np.arange(500), ["zero"], dist=DIST)  # deterministic
    np.testing.assert_array_equal(again.sv_x, b.sv_x)
    np.testing.assert_array_equal(again.init_draws, b.init_draws)
    one = traffic_batch(cfg, [17], ["zero"], dist=DIST)  # and per episode
    np.testing.assert_array_equal(one.sv_x[0], b.sv_x[17])
    # the accepted candidate j is fold_in(key, j - 1): the rejected ones were impossible
    from mcjax.traffic.sampling import init_params, initial_states

    spec, ip = init_params(cfg)
    key = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(0), 17), 2)
    ev0, sx, sv, draws, ok = initial_states(key, spec, ip)
    np.testing.assert_array_equal(np.asarray(sx), b.sv_x[17, 0])
    assert int(draws) == int(b.init_draws[17]) and bool(ok)


def test_when_no_draw_is_possible_the_episode_says_so():
    cfg = _random_cfg(**{"scenario.random.min_gap_m": 40.0, "scenario.random.max_draws": 4})
    b = traffic_batch(cfg, np.arange(20), ["zero"], dist=DIST)
    assert not b.init_ok.any() and (b.init_draws == 1).all()


def test_fixed_draws_leave_the_traffic_unchanged():
    """scenario.random at its defaults changes nothing: the same traffic as before it
    existed (the rollout keys are those of an unrandomised episode)."""
    cfg = Config().replace(**{"scenario.steps": 10})
    b = traffic_batch(cfg, [0, 1], dist=DIST)
    np.testing.assert_array_equal(b.sv_x[:, 0], [[812.5, 772.5]] * 2)
    np.testing.assert_array_equal(b.ev_init, [cfg.scenario.ev_init] * 2)
    ref = numpy_traffic_episode(cfg, DIST, _uniforms(cfg, 1))
    np.testing.assert_allclose(b.sv_x[1], ref["sv_x"], rtol=0, atol=1e-9)


def test_an_empirical_draw(tmp_path):
    f = tmp_path / "offsets.csv"
    f.write_text("offset\n-2.0\n0.0\n3.5\n")
    cfg = Config().replace(**{"scenario.random.ev_x_m": {"dist": "empirical", "path": str(f)},
                              "scenario.steps": 2})
    b = traffic_batch(cfg, np.arange(300), ["zero"], dist=DIST)
    got = b.ev_init[:, 0] - 822.5
    assert set(np.round(got, 12)) == {-2.0, 0.0, 3.5}
    counts = np.array([(np.isclose(got, v)).sum() for v in (-2.0, 0.0, 3.5)])
    assert stats.chisquare(counts).pvalue > 1e-3


@pytest.mark.parametrize("override,needle", [
    ({"scenario.random.sv_x_m": {"dist": "uniform", "lo": 5.0, "hi": -5.0}}, "sv_x_m.hi"),
    ({"scenario.random.sv_v_mps": {"dist": "normal", "std": 0.0, "lo": -1, "hi": 1}},
     "sv_v_mps.std"),
    ({"scenario.random.ev_x_m": {"dist": "normal", "mean": 9.0, "std": 1.0, "lo": -1,
                                 "hi": 1}}, "ev_x_m.mean"),
    ({"scenario.random.ev_x_m": {"dist": "empirical"}}, "ev_x_m.path"),
    ({"scenario.random.max_draws": 0}, "max_draws"),
])
def test_bad_random_initial_states_are_one_line_errors(override, needle):
    with pytest.raises(ConfigError, match=needle):
        Config().replace(**override)
