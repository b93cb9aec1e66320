"""The command line as users and scripts call it: exit codes, one-line errors, JSON lines."""

import json
import subprocess
import sys
import tomllib


def _mcjax(*args):
    return subprocess.run([sys.executable, "-m", "mcjax.cli", *args], capture_output=True,
                          text=True)


def test_config_prints_resolved_toml_for_a_sweep_file():
    r = _mcjax("config", "sweeps/section5b.toml", "--set", "variant=code")
    assert r.returncode == 0, r.stderr
    cfg = tomllib.loads(r.stdout)
    assert cfg["scenario"]["sv_x0_m"] == [815.0, 772.5]
    assert cfg["variant"] == "code" and cfg["reachability"]["method"] == "coarse_spline"


def test_bad_override_is_one_line_exit_2():
    r = _mcjax("config", "--set", "nmpc.solver=cplex")
    assert r.returncode == 2
    assert r.stderr.strip().startswith("mcjax: error: nmpc.solver = 'cplex'")
    assert len(r.stderr.strip().splitlines()) == 1


def test_episode_json_line_and_unknown_planner(tmp_path):
    r = _mcjax("episode", "--planner", "dmpc", "--set", "scenario.steps=6", "--json",
               "--trace-out", str(tmp_path / "t.csv"))
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout.strip().splitlines()[-1])
    assert m["steps"] == 6 and "min_d_sv0" in m
    assert (tmp_path / "t.csv").read_text().count("\n") == 1 + 7  # header + K+1 rows
    r = _mcjax("episode", "--planner", "teleport")
    assert r.returncode == 2 and "teleport" in r.stderr


def test_bench_traffic_json_line():
    r = _mcjax("bench", "traffic", "--episodes", "64", "--loop-episodes", "1", "--json",
               "--set", "scenario.steps=5")
    assert r.returncode == 0, r.stderr
    fig = json.loads(r.stdout.strip().splitlines()[-1])
    assert fig["episodes"] == 64 and fig["speedup"] > 0
    assert {"compile_s", "batched_episode_steps_per_s", "looped_episode_steps_per_s"} <= set(fig)
