"""Plugins as first-class citizens (docs/design.md §4.7): a planner, an SV model and a metric
defined beside a sweep file, each with its own parameter table, validated, swept, resumed
and recorded, on the process pool and on Dask, from the command line and from a Python
session; registries resolved once in the main process; typed hand-overs."""

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import mcjax

HERE = Path(__file__).resolve().parent
PLUGINS = HERE / "data" / "plugins" / "ext_plugins.py"


def _mcjax(*args, env=None, timeout=600, cwd=None):
    # no PYTHONPATH: the sweep's folder must be found by mcjax itself
    e = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    return subprocess.run([sys.executable, "-m", "mcjax.cli", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout, cwd=cwd,
                          env={**e, **(env or {})})


def _one_line_error(r, needle):
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mcjax: error: "), r.stderr[-2000:]
    assert needle in lines[0], lines[0]


def _sweep(d: Path, planners='["slow_merge"]', episodes=2, extra="", base="") -> Path:
    d.mkdir(parents=True, exist_ok=True)
    shutil.copy(PLUGINS, d / "ext_plugins.py")
    p = d / "s.toml"
    p.write_text(f'modules = ["ext_plugins"]\nplanners = {planners}\nepisodes = {episodes}\n'
                 f'metrics = ["final_speed_scaled"]\nseed = 1\n{extra}\n'
                 '[base]\nscenario.steps = 4\ntraffic.models = ["cruise", "cruise"]\n'
                 f'final_speed_scaled.scale = 2.0\n{base}')
    return p


GRID = ('[grid]\n"slow_merge.margin" = [1.0, 2.5]\n'
        '"traffic.model_params.cruise.a" = [0.0, 0.3]\n')


def test_a_planner_model_and_metric_with_parameters_are_swept_on_the_pool(tmp_path):
    sweep = _sweep(tmp_path / "study", extra=GRID)
    out = tmp_path / "o"
    r = _mcjax("run", sweep, "--out", out, "--workers", "2", "--quiet", "--traces",
               cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    df = mcjax.load(out)
    assert len(df) == 8 and not df["failed"].any(), df["error"].tolist()
    np.testing.assert_allclose(df["final_speed_scaled"], 2.0 * df["final_speed"], rtol=1e-12)
    assert sorted(set(df["slow_merge.margin"])) == [1.0, 2.5]
    tr = mcjax.load_traces(out)
    rows = df.set_index(["point", "episode"])
    for (pt, ep), part in tr.groupby(["point", "episode"]):
        assert set(part["margin"].dropna()) == {rows.loc[(pt, ep), "slow_merge.margin"]}
        a = rows.loc[(pt, ep), "traffic.model_params.cruise.a"]
        np.testing.assert_array_equal(part[["sv0_a", "sv1_a"]].dropna().to_numpy(), a)
    m = json.loads((out / "manifest.json").read_text())
    labels = " | ".join(m["inputs"])
    for what in ("planner slow_merge", "SV model cruise", "metric final_speed_scaled",
                 "module ext_plugins"):
        assert what in labels, labels
    # the resolved tables, defaults filled in, are part of each point's config
    assert m["points"][0]["config"]["slow_merge"] == {"margin": 1.0}
    assert m["points"][0]["config"]["final_speed_scaled"] == {"scale": 2.0}
    # the plugin's code changes: a resume refuses to mix two versions
    (tmp_path / "study" / "ext_plugins.py").write_text(
        (tmp_path / "study" / "ext_plugins.py").read_text() + "\n# edited\n")
    r = _mcjax("run", sweep, "--out", out, "--resume", "--workers", "2", cwd=tmp_path)
    _one_line_error(r, "changed since the run started")
    assert "ext_plugins" in r.stderr


def test_plugin_parameters_are_validated_in_one_line(tmp_path):
    sweep = _sweep(tmp_path / "study")
    cases = [("slow_merge.margin=-1", "slow_merge.margin = -1.0: must be >= 0.0"),
             ('slow_merge.margin="wide"', "slow_merge.margin = 'wide'"),
             ("slow_merge.nope=1", "slow_merge.nope = 1: unknown parameter of planner"),
             ("traffic.model_params.cruise.b=1", "traffic.model_params.cruise.b = 1"),
             ("final_speed_scaled.scale=true", "final_speed_scaled.scale = True"),
             ("slow_merj.margin=1", "slow_merj.margin = 1: unknown config key")]
    for s, needle in cases:
        r = _mcjax("run", sweep, "--out", tmp_path / "o", "--set", s, cwd=tmp_path)
        _one_line_error(r, needle)
        assert not (tmp_path / "o").exists()
    # and swept values too, before any work
    bad = _sweep(tmp_path / "bad", extra='[grid]\n"slow_merge.margin" = [1.0, -2.0]\n')
    _one_line_error(_mcjax("run", bad, "--out", tmp_path / "o"), "slow_merge.margin = -2.0")


@pytest.mark.parametrize("executor", [["--executor", "serial"], ["--workers", "2"],
                                      ["--dask-local", "1"]])
def test_a_failing_constructor_stops_the_run_in_one_line_on_every_executor(tmp_path,
                                                                          executor):
    if "--dask-local" in executor:
        pytest.importorskip("distributed")
    sweep = _sweep(tmp_path / "study", planners='["broken"]')
    out = tmp_path / "o"
    r = _mcjax("run", sweep, "--out", out, "--quiet", *executor, cwd=tmp_path)
    _one_line_error(r, "planner 'broken': its constructor raised RuntimeError: this "
                       "constructor always fails")
    assert "Traceback" not in r.stderr
    assert not out.exists()  # nothing was computed, nothing is left


def test_the_same_sweep_on_dask(tmp_path):
    pytest.importorskip("distributed")
    sweep = _sweep(tmp_path / "study", episodes=1,
                   extra='[grid]\n"slow_merge.margin" = [1.0, 2.5]\n')
    out = tmp_path / "o"
    r = _mcjax("run", sweep, "--out", out, "--dask-local", "1", "--quiet", cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    df = mcjax.load(out)
    assert sorted(df["slow_merge.margin"]) == [1.0, 2.5] and not df["failed"].any()


NOTEBOOK = """
import json, sys
import jax.numpy as jnp
import mcjax
from mcjax.traffic.models import SVModel, model_params, register_sv_model

# an SV model defined in the session itself (a notebook cell): never in a file
register_sv_model(SVModel("brake_here", params=lambda cfg, d: jnp.asarray(
    model_params(cfg, "brake_here")["a"]), accel=lambda p, ctx: jnp.full(ctx.x.shape, p),
    table={"a": -0.5}))
base = {"scenario": {"steps": 4}, "traffic": {"models": ["brake_here", "brake_here"]}}
first = {"modules": ["ext_plugins"], "planners": ["slow_merge"], "episodes": 2,
         "metrics": ["final_speed_scaled"], "base": base,
         "grid": {"traffic.model_params.brake_here.a": [-0.5, -1.0]}}
a = mcjax.run(first, sys.argv[1] + "/a", workers=2, traces=True)
tr = mcjax.load_traces(sys.argv[1] + "/a", columns=["sv0_a"])
second = {"modules": ["ext_plugins"], "planners": ["slow_merge"], "episodes": 1,
          "base": {"scenario": {"steps": 4}}}
b = mcjax.run(second, sys.argv[1] + "/b", executor="serial")
print(json.dumps({"a_rows": len(a), "a_failed": int(a["failed"].sum()),
                  "a_cols": "final_speed_scaled" in a.columns,
                  "b_cols": "final_speed_scaled" in b.columns,
                  "acc": sorted(set(tr["sv0_a"].dropna().round(12))),
                  "status": mcjax.manifest(sys.argv[1] + "/a")["status"]}))
"""


def test_a_notebook_session_registers_a_model_and_runs_two_studies(tmp_path):
    """A Python session (as in a notebook): an SV model registered in the session reaches
    the process pool's run (workers never consult the registry), and a second study in the
    same process does not inherit the first one's metric."""
    d = tmp_path / "session"
    d.mkdir()
    shutil.copy(PLUGINS, d / "ext_plugins.py")
    e = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    # code typed into an interpreter, as a notebook runs it: no main file, no main guard
    r = subprocess.run([sys.executable, "-c", textwrap.dedent(NOTEBOOK), str(tmp_path)],
                       capture_output=True, text=True, timeout=600, cwd=d, env=e)
    assert r.returncode == 0, r.stderr[-3000:]
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert got == {"a_rows": 4, "a_failed": 0, "a_cols": True, "b_cols": False,
                   "acc": [-1.0, -0.5], "status": "complete"}, got


def test_the_python_api_example_runs(tmp_path):
    """examples/api.py, the README's Python API, as a user runs it."""
    r = subprocess.run([sys.executable, str(HERE.parent / "examples" / "api.py"),
                        str(tmp_path / "out")], capture_output=True, text=True, timeout=600,
                       cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "rows: 4" in r.stdout and "status: complete" in r.stdout, r.stdout
