"""The traffic phase as a library: numbers traced (a grid over scenario numbers compiles once
per shape), SV models and occupancy policies passed as objects, no process-wide setting
changed behind a program's back, and results checked against the independent numpy loop
(mcjax.bench.numpy_traffic_episode) and closed forms."""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from mcjax.bench import numpy_traffic_episode
from mcjax.config import Config
from mcjax.distribution import builtin_distribution
from mcjax.traffic import policies
from mcjax.traffic._jax import jax, jnp
from mcjax.traffic.models import sv_model, sv_models
from mcjax.traffic.phase import TrafficSpec, phase_params, traffic_batch

DIST = builtin_distribution()
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _uniforms(cfg: Config, episode: int) -> np.ndarray:
    """The uniforms f[K, S] of episode ``episode``'s SV rollout (design §4.6: fold_in 0)."""
    key = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(cfg.run.seed), episode), 0)
    keys = jax.random.split(key, cfg.scenario.steps)
    n = cfg.scenario.n_svs
    return np.asarray(jax.vmap(lambda k: jax.random.uniform(k, (n,), dtype=jnp.float64))(keys))


def _against_oracle(cfg: Config, batch, j: int, e: int, start=None) -> None:
    """Row j (episode e) of a batch equals the numpy loop; ``start``: (sv_x0, sv_v0) drawn
    for the episode (the loop starts from the config's initial states)."""
    c = cfg
    if start is not None:
        c = cfg.replace(**{"scenario.sv_x0_m": tuple(start[0]),
                           "scenario.sv_v0_mps": tuple(start[1])})
    ref = numpy_traffic_episode(c, DIST, _uniforms(cfg, e))
    for k in ("sv_x", "sv_v", "sv_a", "acc_bounds"):
        np.testing.assert_allclose(getattr(batch, k)[j], ref[k], rtol=0, atol=1e-9, err_msg=k)
    for pol, occ in ref["occupancy"].items():
        np.testing.assert_allclose(batch.occupancy[pol][j], occ, rtol=0, atol=1e-8, err_msg=pol)


# ----------------------------------------------------------------------------- results

RANDOM = {"scenario.random.sv_x_m.dist": "uniform", "scenario.random.sv_x_m.lo": -8.0,
          "scenario.random.sv_x_m.hi": 8.0, "scenario.random.sv_v_mps.dist": "normal",
          "scenario.random.sv_v_mps.lo": -3.0, "scenario.random.sv_v_mps.hi": 3.0,
          "scenario.random.sv_v_mps.std": 1.5, "scenario.random.min_gap_m": 28.0}


def test_randomised_initial_states_against_the_numpy_loop():
    cfg = Config().replace(**{"scenario.steps": 8, "scenario.horizon": 8, "nmpc.horizon": 8,
                              **RANDOM})
    b = traffic_batch(cfg, np.arange(6), dist=DIST)
    x0, v0 = b.sv_x[:, 0], b.sv_v[:, 0]
    assert np.all(np.abs(x0 - [812.5, 772.5]) <= 8.0) and np.all(np.abs(v0 - 30.0) <= 3.0)
    assert np.all(x0[:, 0] - x0[:, 1] >= 4.3 + 28.0) and b.init_ok.all()
    assert (b.init_draws > 1).any()  # some candidates were rejected
    assert np.unique(x0[:, 0]).size == 6
    for j in (0, 3, 5):
        _against_oracle(cfg, b, j, j, (x0[j], v0[j]))


def test_coarse_reachability_and_other_numbers_against_the_numpy_loop():
    """Numbers that were static before (w, l, v_adm, T, the values of I_0) are now traced:
    the results still follow them, on a coarse grid of 5 steps (T N / N_c = 1.0 s)."""
    cfg = Config().replace(**{"scenario.steps": 12, "reachability.coarse_steps": 5,
                              "reachability.worst_case_acc_mps2": 6.5,
                              "estimation.initial_values": (-0.05, 0.0, 0.02),
                              "traffic.v_adm_mps": 45.0, "vehicle.length_m": 4.6,
                              "scenario.dt_s": 0.2})
    b = traffic_batch(cfg, [0, 7], dist=DIST)
    np.testing.assert_array_equal(b.acc_bounds[:, 0], np.broadcast_to([-0.05, 0.02], (2, 2, 2)))
    for j, e in enumerate((0, 7)):
        _against_oracle(cfg, b, j, e)
    # zero (DMPC) is the fine grid's constant velocity, box +- l (closed form)
    t = 0.2 * np.arange(21)
    mid = b.sv_x[:, :-1, :, None] + b.sv_v[:, :-1, :, None] * t
    np.testing.assert_allclose(b.occupancy["zero"][..., 0], mid - 4.6, rtol=0, atol=1e-9)
    np.testing.assert_allclose(b.occupancy["zero"][..., 1], mid + 4.6, rtol=0, atol=1e-9)


# ----------------------------------------------------------------------------- objects


def test_policies_are_objects_in_one_list():
    from mcjax.planners.base import OCCUPANCY_POLICIES
    from mcjax.traffic.phase import POLICIES

    assert POLICIES == OCCUPANCY_POLICIES == tuple(p.name for p in policies.BUILTIN)
    assert POLICIES == ("estimated", "zero", "worst_case")  # the order a study's tasks follow
    zero = policies.get_policy("zero")
    assert zero.reach_method("coarse_spline") == "exact"
    assert policies.get_policy("estimated").reach_method("coarse_spline") == "coarse_spline"
    spec = TrafficSpec.from_config(Config(), ["worst_case", zero, "worst_case"])
    assert spec.policies == (policies.get_policy("worst_case"), zero)  # resolved, each once
    hash(spec)  # a static jit argument
    with pytest.raises(ValueError, match="policy 'nope': unknown"):
        policies.get_policy("nope")


def test_a_policy_object_not_in_the_list_runs_through_the_phase():
    """The phase dispatches through the object: a new policy needs no edit of the phase."""
    half = policies.OccupancyPolicy(
        "half_worst", lambda ab, p: (-0.5 * p.worst_case + 0 * ab[..., 0],
                                     0.5 * p.worst_case + 0 * ab[..., 1]))
    cfg = Config().replace(**{"scenario.steps": 3, "scenario.horizon": 6, "nmpc.horizon": 6,
                              "reachability.worst_case_acc_mps2": 8.0})
    b = traffic_batch(cfg, [0], [half, "worst_case"], dist=DIST)
    ref = traffic_batch(cfg.replace(**{"reachability.worst_case_acc_mps2": 4.0}), [0],
                        ["worst_case"], dist=DIST)
    np.testing.assert_allclose(b.occupancy["half_worst"], ref.occupancy["worst_case"], rtol=0,
                               atol=1e-12)
    assert not np.array_equal(b.occupancy["worst_case"], ref.occupancy["worst_case"])


def test_sv_models_are_objects_resolved_outside_tracing():
    from mcjax.traffic.models import SVState, rollout

    cfg = Config().replace(**{"traffic.models": ("idm", "highd_follower")})
    models = sv_models(cfg)
    assert models == (sv_model("idm"), sv_model("highd_follower"))
    spec = TrafficSpec.from_config(cfg)
    assert spec.models == models and hash(spec) == hash(TrafficSpec.from_config(cfg))
    p = phase_params(cfg, DIST).traffic
    init = SVState(jnp.asarray([812.5, 772.5]), jnp.asarray([30.0, 30.0]))
    with pytest.raises(TypeError, match="an SVModel is required"):
        rollout(init, jax.random.PRNGKey(0), p, 2, ("idm", "highd_follower"))


# ----------------------------------------------------------------------------- the library
# A fresh interpreter (the settings a program starts with; no test fixture's setup()), the
# persistent compilation cache off: the phase's compilations counted by jax.monitoring's
# backend-compile events (every executable built; cross-checked by the jitted function's
# own cache size), the process-wide settings read before and after.

SCRIPT = textwrap.dedent('''
    import collections, json, sys
    import jax
    from jax import monitoring

    def settings():
        c = jax.config
        return [c.jax_enable_x64, c.jax_compilation_cache_dir,
                c.jax_persistent_cache_min_compile_time_secs,
                c.jax_persistent_cache_min_entry_size_bytes]

    out = {"start": settings()}
    import numpy as np
    import mcjax, mcjax.traffic, mcjax.planners, mcjax.plots
    from mcjax.bench import numpy_traffic_episode
    from mcjax.config import Config
    from mcjax.distribution import builtin_distribution
    from mcjax.traffic import phase
    out["imported"] = settings()

    compiles = collections.Counter()

    def listener(event, duration, **kw):
        if event == "/jax/core/compile/backend_compile_duration":
            compiles[kw.get("fun_name")] += 1

    monitoring.register_event_duration_secs_listener(listener)
    dist = builtin_distribution()
    base = Config().replace(**{"scenario.steps": 4, "scenario.horizon": 5,
                               "nmpc.horizon": 5})
    grids = {
        "sv_x0_m": [{"scenario.sv_x0_m": (812.5 + d, 772.5 - 2 * d)} for d in range(4)],
        "sv_v0_mps": [{"scenario.sv_v0_mps": (30.0 + d, 29.0 - d)} for d in range(4)],
        "lead_acc_window_mps2": [{"traffic.lead_acc_window_mps2": (0.9 - 0.2 * d, 1.05)}
                                 for d in range(4)],
        "worst_case_acc_mps2": [{"reachability.worst_case_acc_mps2": 7.0 - d}
                                for d in range(4)],
        "other_numbers": [{"traffic.v_adm_mps": 45.0}, {"vehicle.length_m": 4.8},
                          {"scenario.dt_s": 0.2}, {"estimation.initial_values": (-0.1, 0.0, 0.3)},
                          {"scenario.ev_init": (820.0, 2.0, 0.0, 28.0, 0.0)},
                          {"traffic.lead_trigger_x_m": 830.0, "run.seed": 5}],
        "three_svs": [{"scenario.sv_x0_m": (812.5, 772.5, 730.0),
                       "scenario.sv_v0_mps": (30.0, 30.0, 30.0)}],
    }
    counts, errors, sizes = {}, [], {}
    for name, points in grids.items():
        before = compiles.copy()
        for p in points:
            cfg = base.replace(**p)
            b = phase.traffic_batch(cfg, [0, 1], dist=dist)
            assert not b.needs_full.any()
            with jax.enable_x64(True):  # the oracle's uniforms, as the rollout draws them
                for e in (0, 1):
                    key = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(
                        cfg.run.seed), e), 0)
                    n = cfg.scenario.n_svs
                    u = np.asarray(jax.vmap(lambda k: jax.random.uniform(
                        k, (n,), dtype="float64"))(jax.random.split(key, cfg.scenario.steps)))
                    ref = numpy_traffic_episode(cfg, dist, u)
                    err = max(float(np.max(np.abs(getattr(b, k)[e] - ref[k])))
                              for k in ("sv_x", "sv_v", "sv_a", "acc_bounds"))
                    err = max([err] + [float(np.max(np.abs(b.occupancy[q][e] - o)))
                                       for q, o in ref["occupancy"].items()])
                    errors.append([name, p, e, err])
        counts[name] = {k: v for k, v in (compiles - before).items()}
        sizes[name] = phase._batch._cache_size()
    out.update(counts=counts, errors=errors, sizes=sizes, after=settings(),
               dtypes=sorted({str(a.dtype) for a in (b.sv_x, b.sv_v, b.sv_a, b.acc_bounds,
                                                    *b.occupancy.values())}),
               user_dtype=str(jax.numpy.asarray(1.0).dtype))
    print(json.dumps(out))
''')


def _clean_env(tmp_path, **extra) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "XLA_"))}
    env.update(MCJAX_CACHE_DIR=str(tmp_path / "cache"), MCJAX_CODEGEN="0",
               PYTHONPATH=os.pathsep.join([ROOT, env.get("PYTHONPATH", "")]), **extra)
    return env


@pytest.fixture(scope="module")
def library_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("library")
    r = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True,
                       env=_clean_env(tmp), cwd=tmp, timeout=900)
    assert r.returncode == 0, r.stderr[-4000:]
    return json.loads(r.stdout.strip().splitlines()[-1]), tmp


def test_a_grid_over_scenario_numbers_compiles_the_batch_once_per_shape(library_run):
    out, _ = library_run
    batch = {g: c.get("jit(_batch)", 0) for g, c in out["counts"].items()}
    # before: 4, 3, 0 and 3 compilations of the batch for the first four grids
    assert batch == {"sv_x0_m": 1, "sv_v0_mps": 0, "lead_acc_window_mps2": 0,
                     "worst_case_acc_mps2": 0, "other_numbers": 0, "three_svs": 1}, out
    assert out["sizes"]["other_numbers"] == 1 and out["sizes"]["three_svs"] == 2
    # nothing else recompiles per point either: every other compilation is the first
    # point's (array conversions of new shapes)
    assert all(not c for g, c in out["counts"].items() if g not in ("sv_x0_m", "three_svs"))


def test_every_grid_point_computes_with_its_own_numbers(library_run):
    """Traced numbers, not a stale compiled constant: each point against the numpy loop."""
    out, _ = library_run
    assert len(out["errors"]) == 2 * 23
    worst = max(e[-1] for e in out["errors"])
    assert worst < 1e-8, [e for e in out["errors"] if e[-1] >= 1e-8]


def test_the_phase_leaves_the_programs_jax_settings_alone(library_run):
    out, tmp = library_run
    start = [False, None, 1.0, 0]  # JAX's defaults
    assert out["start"] == start
    assert out["imported"] == out["after"] == start
    assert out["dtypes"] == ["float64"]
    assert out["user_dtype"] == "float32"  # the program's own JAX code: its own setting
    assert not (tmp / "cache" / "jax").exists()  # no persistent cache written


def test_the_command_line_opts_in_to_the_compilation_cache(tmp_path):
    env = _clean_env(tmp_path)
    r = subprocess.run([sys.executable, "-m", "mcjax.cli", "traffic", "--episodes", "2",
                        "--set", "scenario.steps=2", "--set", "scenario.horizon=4",
                        "--set", "nmpc.horizon=4"], capture_output=True, text=True, env=env,
                       cwd=tmp_path, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert any((tmp_path / "cache" / "jax").iterdir())


def test_the_command_line_process_is_recognised():
    from mcjax.cache import is_cli_process

    assert not is_cli_process()  # pytest is a program importing mcjax


# ----------------------------------------------------------------------------- matplotlib

PLOT = textwrap.dedent('''
    import sys
    import matplotlib
    matplotlib.use("pdf")  # the program's own choice
    import numpy as np, pandas as pd
    from mcjax.config import Config
    from mcjax.plots import plot_episode, save_figure
    from mcjax.plots import summary_figure

    n = 12
    t = 0.25 * np.arange(n)
    tr = pd.DataFrame({"t": t, "ev_x": 822.5 + 30 * t, "ev_y": 2.0 + 0 * t, "ev_v": 30 + 0 * t,
                       "ev_a": 0 * t, "delta": 0 * t, "v_ref": 30 + 0 * t,
                       "sv0_x": 812.5 + 30 * t, "sv0_v": 30 + 0 * t,
                       "sv1_x": 772.5 + 30 * t, "sv1_v": 30 + 0 * t})
    occ = np.zeros((n, 2, 6, 2)) + [800.0, 810.0]
    save_figure(plot_episode(tr, Config(), "t", occ), sys.argv[1] + "/ep.png")
    df = pd.DataFrame({"planner": ["a", "a", "b"], "success": [True, False, True],
                       "min_d_sv0": [3.0, 1.0, 2.0], "min_d_sv1": [5.0, 4.0, 6.0],
                       "max_abs_acc": [1.0, 2.0, 1.5]})
    summary_figure(df, sys.argv[1] + "/s.svg")
    print(matplotlib.get_backend(), "matplotlib.pyplot" in sys.modules)
''')


def test_plotting_leaves_the_matplotlib_backend_alone(tmp_path):
    r = subprocess.run([sys.executable, "-c", PLOT, str(tmp_path)], capture_output=True,
                       text=True, env=_clean_env(tmp_path), timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.split() == ["pdf", "False"]  # unchanged, and no pyplot state at all
    assert (tmp_path / "ep.png").stat().st_size > 1000
    assert "success rate" in (tmp_path / "s.svg").read_text()
