"""mcjax as a toolkit: a planner installed from outside mcjax (examples/plugin_planner), a
user metric named in a sweep file, any number of SVs end to end, randomised scenarios in a
sweep, and workers that never import JAX."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import mcjax

ROOT = Path(__file__).resolve().parent.parent


def _mcjax(*args, env=None, timeout=600):
    return subprocess.run([sys.executable, "-m", "mcjax.cli", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout, cwd=ROOT,
                          env={**os.environ, **(env or {})})


@pytest.fixture(scope="module")
def plugin_path(tmp_path_factory):
    """examples/plugin_planner installed into a directory of its own (the test environment
    gains it through PYTHONPATH; mcjax/ is not touched)."""
    target = tmp_path_factory.mktemp("site")
    r = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps",
                        "--no-build-isolation", "--target", str(target),
                        str(ROOT / "examples" / "plugin_planner")],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert list(target.glob("mcjax_constant_speed-*.dist-info"))
    return target


def test_a_planner_installed_from_outside_runs_next_to_proposed(tmp_path, plugin_path):
    src = (ROOT / "examples" / "plugin_planner" / "mcjax_constant_speed" / "__init__.py")
    assert len(src.read_text().splitlines()) + len(
        (src.parent.parent / "pyproject.toml").read_text().splitlines()) <= 60
    sweep = tmp_path / "s.toml"
    sweep.write_text('planners = ["proposed", "constant-speed"]\nepisodes = 2\nseed = 1\n'
                     "[base]\nscenario.steps = 12\n")
    env = {"PYTHONPATH": str(plugin_path)}
    r = _mcjax("run", sweep, "--out", tmp_path / "o", "--workers", "2", "--quiet", env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    df = mcjax.load(tmp_path / "o")
    assert sorted(set(df["planner"])) == ["constant-speed", "proposed"]
    assert not df["failed"].any()
    r = _mcjax("report", tmp_path / "o", env=env)
    assert r.returncode == 0 and "| constant-speed |" in r.stdout
    # without the plugin on the path the name is unknown: a one-line error
    r = _mcjax("run", sweep, "--out", tmp_path / "o2")
    assert r.returncode == 2 and "'constant-speed'" in r.stderr
    r = _mcjax("episode", "--planner", "constant-speed", "--set", "scenario.steps=4", "--json",
               env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads(r.stdout.strip().splitlines()[-1])["steps"] == 4


def test_a_user_metric_in_a_sweep_file_becomes_a_column(tmp_path):
    mod = tmp_path / "my_metrics.py"
    mod.write_text(textwrap.dedent("""
        import numpy as np

        def max_abs_steer(log, cfg):
            return float(np.max(np.abs(log.step["delta"])))

        def speed_gain_per_sv(log, cfg):
            return log.sv_v[-1] - log.sv_v[0]
    """))
    sweep = tmp_path / "s.toml"
    sweep.write_text('planners = ["dmpc"]\nepisodes = 2\nseed = 0\n'
                     'metrics = ["my_metrics:max_abs_steer", "my_metrics:speed_gain_per_sv"]\n'
                     "[base]\nscenario.steps = 6\n")
    r = _mcjax("run", sweep, "--out", tmp_path / "o", "--workers", "2", "--quiet", "--traces",
               env={"PYTHONPATH": str(tmp_path)})
    assert r.returncode == 0, r.stderr[-3000:]
    df, tr = mcjax.load(tmp_path / "o"), mcjax.load_traces(tmp_path / "o")
    for e, g in tr.groupby("episode"):
        row = df[df["episode"] == e].iloc[0]
        assert row["max_abs_steer"] == pytest.approx(np.abs(g["delta"].dropna()).max())
        for s in (0, 1):
            v = g[f"sv{s}_v"].to_numpy()
            assert row[f"speed_gain_per_sv_sv{s}"] == pytest.approx(v[-1] - v[0])
    m = json.loads((tmp_path / "o" / "manifest.json").read_text())
    # by content hash, named with its module
    assert "metric max_abs_steer (module my_metrics)" in m["inputs"], m["inputs"]
    bad = tmp_path / "bad.toml"
    bad.write_text('planners = ["dmpc"]\nmetrics = ["no_such_mod:f"]\n')
    r = _mcjax("run", bad, "--out", tmp_path / "o3")
    assert r.returncode == 2 and "no_such_mod" in r.stderr and not (tmp_path / "o3").exists()


def test_workers_never_import_jax():
    code = textwrap.dedent("""
        import sys
        from mcjax.config import Config, config_hash, to_dict
        from mcjax.executors import run_task
        import numpy as np
        cfg = Config().replace(**{"scenario.steps": 3})
        k, s, n = 3, 2, cfg.scenario.horizon
        x = np.array([[812.5, 772.5]] * (k + 1)) + 7.5 * np.arange(k + 1)[:, None]
        occ = np.zeros((k, s, n + 1, 2))
        occ[..., 0] = x[:-1, :, None] - 4.3 + 7.5 * 0.25 * np.arange(n + 1) / 0.25 * 0
        occ[..., 0] = x[:-1, :, None] + 7.5 * np.arange(n + 1) - 4.3
        occ[..., 1] = occ[..., 0] + 8.6
        from mcjax.contracts import EpisodeTraffic, Task
        traffic = EpisodeTraffic(
            sv_x=x, sv_v=np.full((k + 1, s), 30.0), sv_a=np.zeros((k, s)),
            acc_bounds=np.zeros((k, s, 2)), ev_init=np.array(cfg.scenario.ev_init),
            init_draws=1, init_ok=True, occupancy={"zero": occ})
        task = Task(point=0, planner="dmpc", episode=0, cfg_key=config_hash(cfg),
                    cfg=to_dict(cfg), traffic=traffic)
        res = run_task(task)
        assert not res.row["failed"], res.row
        print("jax" in sys.modules, "jaxlib" in sys.modules)
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip() == "False False"


FIVE = ('planners = ["proposed", "dmpc", "rmpc", "ia-bmpc"]\nepisodes = 2\nseed = 2\n'
        "[base]\nscenario.steps = 10\n"
        "scenario.sv_x0_m = [870.0, 840.0, 812.5, 790.0, 765.0]\n"
        "scenario.sv_v0_mps = [30.0, 29.0, 30.0, 31.0, 30.0]\n")


def test_five_svs_through_run_report_and_plots(tmp_path):
    sweep = tmp_path / "five.toml"
    sweep.write_text(FIVE)
    out = tmp_path / "o"
    r = _mcjax("run", sweep, "--out", out, "--workers", "2", "--quiet", "--traces")
    assert r.returncode == 0, r.stderr[-3000:]
    df = mcjax.load(out)
    assert len(df) == 8 and not df["failed"].any(), df.get("error")
    for s in range(5):
        for c in ("min_d", "min_box", "min_center", "init_x_m"):
            assert f"{c}_sv{s}" in df.columns
    assert "min_d_sv5" not in df.columns
    assert set(df["merge_slot"]) <= set(range(-1, 6))
    head = r.stdout.splitlines()[0]
    assert all(f"min d_sv{s} mean±std" in head for s in range(5))
    rep = _mcjax("report", out)
    assert rep.returncode == 0 and "min d_sv4 mean±std" in rep.stdout.splitlines()[0]
    tr = mcjax.load_traces(out, planner="ia-bmpc")
    assert {"sv4_x", "gap_sv4", "sv4_P_opt", "sv4_w"} <= set(tr.columns)
    assert (out / "summary.png").stat().st_size > 0
    for planner in ("proposed", "ia-bmpc"):
        p = subprocess.run([sys.executable, "analysis/episodes.py", str(out), "--episode", "1",
                            "--planner", planner, "--out", str(tmp_path / f"{planner}.svg")],
                           capture_output=True, text=True, cwd=ROOT, timeout=120)
        assert p.returncode == 0, p.stderr[-2000:]
        svg = (tmp_path / f"{planner}.svg").read_text()
        assert "SV4" in svg  # every SV in the legend
    conv = subprocess.run([sys.executable, "analysis/table3.py", str(out), "--format", "csv"],
                          capture_output=True, text=True, cwd=ROOT, timeout=120)
    t = pd.read_csv(pd.io.common.StringIO(conv.stdout))
    assert "min_d_sv4_mean" in t.columns and len(t) == 4


def test_randomised_initial_states_are_recorded_and_sweepable(tmp_path):
    sweep = tmp_path / "r.toml"
    sweep.write_text(textwrap.dedent("""
        planners = ["dmpc"]
        episodes = 6
        seed = 0
        [base]
        scenario.steps = 4
        scenario.random.sv_x_m = {dist = "uniform", lo = -8.0, hi = 8.0}
        scenario.random.sv_v_mps = {dist = "normal", mean = 0.0, std = 1.0, lo = -3.0, hi = 3.0}
        [grid]
        "scenario.random.sv_v_mps.std" = [0.5, 2.0]
    """))
    out = tmp_path / "o"
    r = _mcjax("run", sweep, "--out", out, "--executor", "serial", "--quiet", "--traces")
    assert r.returncode == 0, r.stderr[-3000:]
    df, tr = mcjax.load(out), mcjax.load_traces(out)
    assert set(df["scenario.random.sv_v_mps.std"]) == {0.5, 2.0}
    for _, row in df.iterrows():
        g = tr[(tr["point"] == row["point"]) & (tr["episode"] == row["episode"])]
        first = g[g["k"] == 0].iloc[0]
        for s in (0, 1):
            assert row[f"init_x_m_sv{s}"] == first[f"sv{s}_x"]
            assert row[f"init_v_mps_sv{s}"] == first[f"sv{s}_v"]
        assert abs(row["init_x_m_sv0"] - 812.5) <= 8.0
    assert (df["init_draws"] >= 1).all()
    # the two points share their x offsets (same keys) but not their speed spreads
    a = df[df["point"] == 0].set_index("episode")
    b = df[df["point"] == 1].set_index("episode")
    np.testing.assert_array_equal(a["init_x_m_sv1"], b["init_x_m_sv1"])
    dv = lambda d: (d["init_v_mps_sv1"] - 30.0).abs().mean()  # noqa: E731
    assert dv(a) < dv(b)
