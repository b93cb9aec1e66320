"""Data safety by principle, rules 4 and 5: user code cannot corrupt the dataset (a user
metric cannot replace a key, bookkeeping, swept-parameter or built-in column, at load or at
run time; a planner name is a safe path component), and every sweep-loading failure is one
line that says what to do (an empty file, a repeated grid value or zip combination), while a
metric module beside the sweep file is found without PYTHONPATH.

Self-contained (its own helpers, copied from tests/test_reliability.py) so that it can be
merged there."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import mcjax
from mcjax.config import Config, ConfigError


def _mcjax(*args, env=None, timeout=300):
    return subprocess.run([sys.executable, "-m", "mcjax.cli", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, **(env or {})})


def _sweep(tmp_path: Path, episodes=2, name="s", extra="", planners='["dmpc"]', steps=4,
           base="") -> Path:
    p = tmp_path / f"{name}.toml"
    p.write_text(f'name = "{name}"\nplanners = {planners}\nepisodes = {episodes}\nseed = 3\n'
                 f"{extra}\n[base]\nscenario.steps = {steps}\n{base}")
    return p


def _one_line_error(r, needle):
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mcjax: error: "), r.stderr[-2000:]
    assert needle in lines[0], lines[0]


def _module(folder: Path, name: str, body: str) -> Path:
    p = folder / f"{name}.py"
    p.write_text(textwrap.dedent(body))
    return p


@pytest.fixture
def isolated():
    """Undo what loading a sweep does to this process: user metrics registered, their
    modules imported, the sweep's folder appended to sys.path."""
    from mcjax import metrics

    reg, path, mods = dict(metrics._REGISTRY), list(sys.path), set(sys.modules)
    yield
    metrics._REGISTRY.clear()
    metrics._REGISTRY.update(reg)
    sys.path[:] = path
    for m in set(sys.modules) - mods:
        if m.startswith("sl_"):
            del sys.modules[m]


# A.1 a user metric's name is refused at load when it is a column already ---------------


@pytest.mark.parametrize("name", ["episode", "success", "planner"])
def test_a_user_metric_named_like_a_key_or_built_in_column_is_refused_at_load(tmp_path, name):
    _module(tmp_path, "sl_named", f"""
        def {name}(log, cfg):
            return 1.0
    """)
    sweep = _sweep(tmp_path, 1, extra=f'metrics = ["sl_named:{name}"]')
    r = _mcjax("run", sweep, "--out", tmp_path / "o", "--executor", "serial", "--quiet",
               env={"PYTHONPATH": str(tmp_path)})
    _one_line_error(r, f"metrics = 'sl_named:{name}'")
    assert repr(name) in r.stderr
    assert not (tmp_path / "o").exists()


def test_user_metric_names_refused_at_load_bookkeeping_swept_built_in_and_twice(
        tmp_path, isolated):
    from mcjax import metrics
    from mcjax.sweep import load_sweep

    _module(tmp_path, "sl_load", """
        from mcjax.metrics import register_metric

        def failed(log, cfg):
            return 1.0

        def init_draws(log, cfg):
            return 1.0

        def outcome(log, cfg):          # a built-in metric's registry name
            return {"mine": 1.0}

        def f(log, cfg):
            return 1.0

        @register_metric("decision.d_min_m")  # a swept parameter's column
        def d_min(log, cfg):
            return 1.0
    """)
    _module(tmp_path, "sl_other", """
        def f(log, cfg):
            return 2.0
    """)
    _module(tmp_path, "sl_registers_builtin", """
        from mcjax.metrics import register_metric

        @register_metric("motion")
        def motion(log, cfg):
            return 0.0
    """)
    sys.path.insert(0, str(tmp_path))  # (as PYTHONPATH would: independent of import_paths)
    builtin = {n: metrics._REGISTRY[n] for n in ("outcome", "motion")}
    grid = '[grid]\n"decision.d_min_m" = [0.5, 1.0]\n'
    cases = {
        '["sl_load:failed"]': "'failed'",
        '["sl_load:init_draws"]': "'init_draws'",
        '["sl_load:outcome"]': "'outcome'",
        '["sl_load:d_min"]': "'decision.d_min_m'",
        '["sl_load:f", "sl_other:f"]': "'sl_other:f'",
        '["sl_load:f", "sl_load:f"]': "listed twice",
        '["sl_registers_builtin:motion"]': "'motion'",
    }
    for i, (spec, needle) in enumerate(cases.items()):
        sweep = _sweep(tmp_path, 1, name=f"s{i}", extra=f"metrics = {spec}", base=grid)
        with pytest.raises(ConfigError) as e:
            load_sweep(sweep)
        msg = str(e.value)
        assert msg.startswith("metrics = ") and "\n" not in msg and needle in msg, (spec, msg)
    # refusing did not replace the built-ins in this process's registry
    assert {n: metrics._REGISTRY[n] for n in builtin} == builtin


# A.2 columns returned at run time --------------------------------------------------------


def _log(n_svs=2, k=4):
    cfg = Config()
    ev = np.tile(np.asarray(cfg.scenario.ev_init, float), (k + 1, 1))
    ev[:, 0] += 30.0 * 0.25 * np.arange(k + 1)
    sv_x = 700.0 + 40.0 * np.arange(n_svs)[None, :] + 7.5 * np.arange(k + 1)[:, None]
    return cfg, mcjax.metrics.EpisodeLog(0.25, ev, sv_x, np.full_like(sv_x, 30.0),
                                         np.full_like(sv_x, 6.0), {})


def test_a_returned_column_that_is_taken_raises_a_metric_error(isolated):
    from mcjax.metrics import MetricError, compute_metrics, register_metric

    cfg, log = _log()
    cases = {
        "sl_success": ({"success": True}, "'success'"),
        "sl_planner": ({"planner": "rmpc"}, "'planner'"),
        "sl_bookkeeping": ({"init_draws": 9}, "'init_draws'"),
        "sl_per_sv": ({"min_d_sv7": 0.0}, "'min_d_sv7'"),  # a built-in's, with 8 SVs
        "sl_swept": ({"decision.d_min_m": 1.0}, "'decision.d_min_m'"),
        "sl_not_a_name": ({3: 1.0}, "3"),
    }
    for name, (value, needle) in cases.items():
        register_metric(name, lambda log, cfg, v=value: v)
        for names in (None, (name,)):  # every metric, or this one alone
            with pytest.raises(MetricError) as e:
                compute_metrics(log, cfg, names)
            assert f"metric {name!r}" in str(e.value) and needle in str(e.value), str(e.value)
        mcjax.metrics._REGISTRY.pop(name)
    register_metric("sl_first", lambda log, cfg: {"sl_col": 1.0})
    register_metric("sl_second", lambda log, cfg: {"sl_col": 2.0})
    with pytest.raises(MetricError, match="'sl_second'.*'sl_col'.*'sl_first'"):
        compute_metrics(log, cfg, ("sl_first", "sl_second"))
    assert issubclass(MetricError, ValueError)


def test_built_in_columns_are_derived_from_the_built_ins_and_match_compute_metrics():
    from mcjax import io
    from mcjax.executors import failure_row
    from mcjax.metrics import (
        BOOKKEEPING_COLUMNS,
        BUILTIN,
        KEY_COLUMNS,
        builtin_columns,
        column_clash,
        compute_metrics,
    )

    for n_svs in (1, 3):
        cfg, log = _log(n_svs)
        got = compute_metrics(log, cfg, BUILTIN)
        assert set(got) == set(builtin_columns(n_svs))
        assert all(column_clash(c) for c in got)
    assert list(KEY_COLUMNS) == io.KEY
    from types import SimpleNamespace

    row = failure_row(SimpleNamespace(point=0, planner="dmpc", episode=0), "x")
    assert set(row) <= set(KEY_COLUMNS) | set(BOOKKEEPING_COLUMNS)
    assert column_clash("my_own_column") is None


def test_a_run_time_collision_is_a_failure_row_whose_error_starts_with_metric(tmp_path,
                                                                              isolated):
    """run_task catches every exception (one episode's crash is its failure row); a metric
    error is recognisable there by the prefix ``metric: `` (the main process may abort)."""
    from mcjax.config import config_hash, to_dict
    from mcjax.executors import run_task

    _module(tmp_path, "sl_collide", """
        def planner_dict(log, cfg):
            return {"planner": "rmpc"}
    """)
    cfg = Config().replace(**{"scenario.steps": 3})
    k, s, n = 3, 2, cfg.scenario.horizon
    x = np.array([[812.5, 772.5]] * (k + 1)) + 7.5 * np.arange(k + 1)[:, None]
    occ = np.zeros((k, s, n + 1, 2))
    occ[..., 0] = x[:-1, :, None] + 7.5 * np.arange(n + 1) - 4.3
    occ[..., 1] = occ[..., 0] + 8.6
    from mcjax.contracts import EpisodeTraffic, Task

    traffic = EpisodeTraffic(sv_x=x, sv_v=np.full((k + 1, s), 30.0), sv_a=np.zeros((k, s)),
                             acc_bounds=np.zeros((k, s, 2)),
                             ev_init=np.array(cfg.scenario.ev_init), init_draws=1,
                             init_ok=True, occupancy={"zero": occ})
    task = Task(point=0, planner="dmpc", episode=0, cfg_key=config_hash(cfg), cfg=to_dict(cfg),
                user_metrics=("sl_collide:planner_dict",),
                import_paths=(str(tmp_path),),  # the sweep file's folder, as study.py sends it
                traffic=traffic)
    res = run_task(task)
    # no row: a broken row contract stops the run (fatal), it is never a planner failure
    assert res.row is None and res.planner == "dmpc", res
    assert res.fatal.startswith("metric: "), res.fatal
    assert "'planner_dict'" in res.fatal and "'planner'" in res.fatal, res.fatal
    assert "\n" not in res.fatal


@pytest.mark.parametrize("value", ["rmpc", "a/../../../escaped"])
def test_a_metric_returning_a_planner_column_files_nothing_elsewhere(tmp_path, value):
    _module(tmp_path, "sl_partition", f"""
        def where(log, cfg):
            return {{"planner": {value!r}}}
    """)
    sweep = _sweep(tmp_path, 2, extra='metrics = ["sl_partition:where"]')
    before = {p.name for p in tmp_path.iterdir()}
    r = _mcjax("run", sweep, "--out", tmp_path / "o", "--executor", "serial", "--quiet",
               env={"PYTHONPATH": str(tmp_path)})
    assert {p.name for p in tmp_path.iterdir()} - before <= {"o", "__pycache__"}, r.stderr
    episodes = tmp_path / "o" / "episodes"
    if episodes.exists():  # rows, if any were written, are dmpc's own failure rows
        assert {p.name for p in episodes.iterdir()} <= {"planner=dmpc"}
        df = mcjax.load(tmp_path / "o")
        assert set(df["planner"]) <= {"dmpc"}
        assert df["failed"].all() and df["error"].str.startswith("metric: ").all()


# A.3 planner names are safe path components ----------------------------------------------


def test_a_planner_name_that_is_not_a_safe_path_component_is_refused():
    from mcjax.planners import PlannerSpec, planner_names, register_planner

    def build(cfg, n_svs):
        raise AssertionError("never built")

    for bad in ["../evil", "a/b", ".hidden", "..", "", "-x", "a b", "x" * 65, "a\\b", "é"]:
        with pytest.raises(ValueError) as e:
            register_planner(PlannerSpec(name=bad, build=build))
        assert repr(bad) in str(e.value) and "\n" not in str(e.value)
        assert bad not in planner_names()
    for name in ("proposed", "dmpc", "rmpc", "ia-bmpc"):
        assert name in planner_names()
    PlannerSpec(name="my_planner-2.v1", build=build)  # a safe name is accepted
    PlannerSpec(name="x" * 64, build=build)


# B.4 an empty sweep file -----------------------------------------------------------------


@pytest.mark.parametrize("text", ["", "# only comments\n\n   \n# and blanks\n"])
def test_an_empty_sweep_file_is_refused(tmp_path, text):
    sweep = tmp_path / "empty.toml"
    sweep.write_text(text)
    r = _mcjax("run", sweep, "--out", tmp_path / "o", "--executor", "serial", "--quiet",
               "--episodes", "1", "--set", "scenario.steps=2")
    _one_line_error(r, "empty")
    assert "planners" in r.stderr and "episodes" in r.stderr
    assert not (tmp_path / "o").exists()


def test_a_non_empty_sweep_file_without_planners_keeps_the_default(tmp_path, isolated):
    from mcjax.sweep import load_sweep

    p = tmp_path / "noplanners.toml"
    p.write_text("episodes = 1\n")
    assert load_sweep(p).planners == ("proposed", "dmpc", "rmpc")
    with pytest.raises(ConfigError, match="empty"):  # but an empty one is refused
        (tmp_path / "e.toml").write_text("\n")
        load_sweep(tmp_path / "e.toml")


# B.5 repeated grid values, repeated zip combinations -------------------------------------


def test_a_repeated_grid_value_is_refused_on_the_command_line(tmp_path):
    sweep = _sweep(tmp_path, 1, base='[grid]\n"decision.d_min_m" = [0.5, 0.5]\n')
    r = _mcjax("run", sweep, "--out", tmp_path / "o", "--executor", "serial", "--quiet")
    _one_line_error(r, "grid.decision.d_min_m = [0.5, 0.5]")
    assert "0.5 is listed twice" in r.stderr
    assert not (tmp_path / "o").exists()


def test_repeated_grid_values_and_zip_combinations_are_refused(isolated):
    from mcjax.sweep import from_data

    base = {"planners": ["dmpc"], "episodes": 1}
    win = "traffic.lead_acc_window_mps2"
    with pytest.raises(ConfigError, match=r"^grid\.traffic\.lead_acc_window_mps2 = .*"
                                          r"\[0\.9, 1\.05\] is listed twice"):
        from_data({**base, "grid": {win: [[0.9, 1.05], [0.4, 0.6], [0.9, 1.05]]}})
    with pytest.raises(ConfigError, match=r"^zip = .*listed twice.*positions 0 and 1"):
        from_data({**base, "zip": {"decision.d_min_m": [0.5, 0.5],
                                   win: [[0.9, 1.05], [0.9, 1.05]]}})
    # a value repeated within one zip list is a different combination: allowed
    sw = from_data({**base, "zip": {"decision.d_min_m": [0.5, 0.5],
                                    win: [[0.9, 1.05], [0.4, 0.6]]}})
    assert len(sw.points()) == 2


# B.6 a metric module beside the sweep file -----------------------------------------------


@pytest.mark.parametrize("executor", [("--executor", "serial"), ("--workers", "1")])
def test_a_metric_module_beside_the_sweep_file_needs_no_pythonpath(tmp_path, executor):
    study = tmp_path / "study"
    study.mkdir()
    _module(study, "sl_beside", """
        def final_y(log, cfg):
            return float(log.ev[-1, 1])
    """)
    sweep = _sweep(study, 1, extra='metrics = ["sl_beside:final_y"]')
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    r = subprocess.run([sys.executable, "-m", "mcjax.cli", "run", str(sweep), "--out",
                        str(tmp_path / "o"), "--quiet", *executor],
                       capture_output=True, text=True, timeout=300, env=env, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    df = mcjax.load(tmp_path / "o")
    assert len(df) == 1 and not df["failed"].any(), df.get("error")
    assert np.isfinite(df["final_y"]).all()
    from mcjax.metrics import BOOKKEEPING_COLUMNS, KEY_COLUMNS, builtin_columns

    # a row is exactly the declared keys and bookkeeping, the built-ins and the user's metric
    assert set(df.columns) == {*KEY_COLUMNS, *BOOKKEEPING_COLUMNS, *builtin_columns(2),
                               "final_y"}


def test_a_sweep_records_its_folder_as_an_import_path_outside_to_dict(tmp_path, isolated):
    from mcjax.sweep import from_data, load_sweep

    _module(tmp_path, "sl_path", """
        def sl_path_metric(log, cfg):
            return 0.0
    """)
    sweep = _sweep(tmp_path, 1, extra='metrics = ["sl_path:sl_path_metric"]')
    sw = load_sweep(sweep)
    folder = str(tmp_path.resolve())
    assert sw.import_paths == (folder,)
    assert sys.path[-1] == folder  # appended: a module there cannot shadow mcjax or stdlib
    assert "import_paths" not in sw.to_dict()
    assert from_data({"planners": ["dmpc"], "episodes": 1}).import_paths == ()
    n = sys.path.count(folder)
    load_sweep(sweep)
    assert sys.path.count(folder) == n  # added once
    assert sw.to_dict()["metrics"] == ["sl_path:sl_path_metric"]
