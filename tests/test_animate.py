"""Animations of an episode (``mcjax episode --animate``) and the replay of an episode of a
finished run (``--from DIR``): frames and pixel size read back with Pillow (and ffmpeg),
the replay against the row the run recorded, and the one-line errors."""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from PIL import Image

from mcjax.config import ConfigError, load_config

STEPS = 4  # a 4-step episode: rows k = 0..4, one frame each


def _mcjax(*args, pre: str = "", env: dict | None = None):
    """The command line in a fresh process; ``pre`` runs first (e.g. to hide a module)."""
    code = f"{pre}\nimport sys\nfrom mcjax.cli import main\nsys.argv[0] = 'mcjax'\nmain()"
    return subprocess.run([sys.executable, "-c", code, *map(str, args)], capture_output=True,
                          text=True, env={**os.environ, "MCJAX_CODEGEN": "0", **(env or {})})


@pytest.fixture(scope="module")
def episode():
    """A 4-step proposed episode with its occupancies and the planner's predictions."""
    from mcjax.animate import run_with_plans
    from mcjax.traffic.phase import episode_slice, traffic_batch

    cfg = load_config(None, {"scenario.steps": STEPS})
    traffic = episode_slice(traffic_batch(cfg, [0]), 0)
    res, plans = run_with_plans(cfg, "proposed", traffic)
    return cfg, res, plans, traffic.occupancy["estimated"]


def _own_leftovers(d: Path) -> list[str]:
    return sorted(p.name for p in d.iterdir() if p.name.startswith("."))


def test_gif_of_a_4_step_episode_has_one_frame_per_step_and_the_frame_size(episode, tmp_path):
    from mcjax.animate import animate_episode

    cfg, res, plans, occ = episode
    out = tmp_path / "ep.gif"
    n = animate_episode(res.trace, cfg, out, occupancy=occ, plans=plans, dpi=30,
                        progress=False)
    with Image.open(out) as im:
        # K + 1 = 5 frames (the last: the final state); a frame is 10 x 3 inches at 30 dpi
        assert (n, im.n_frames, im.size) == (5, 5, (300, 90))
        # real time: one step of dt = 0.25 s per frame
        assert im.info["duration"] == 250
        frames = []
        for k in range(im.n_frames):
            im.seek(k)
            frames.append(np.asarray(im.convert("RGB"), dtype=np.int16))
    # the frames differ (the vehicles move, the readout changes)
    assert all(np.abs(a - b).sum() > 0 for a, b in zip(frames, frames[1:], strict=False))
    assert _own_leftovers(tmp_path) == []
    # --fps sets the frame duration: 5 frames/s = 200 ms
    out2 = tmp_path / "fast.gif"
    animate_episode(res.trace, cfg, out2, fps=5.0, dpi=20, progress=False)
    with Image.open(out2) as im:
        assert (im.n_frames, im.size, im.info["duration"]) == (5, (200, 60), 200)


def test_mp4_has_one_frame_per_step(episode, tmp_path):
    pytest.importorskip("imageio_ffmpeg", reason="imageio-ffmpeg not installed")
    from mcjax.animate import animate_episode

    cfg, res, plans, occ = episode
    out = tmp_path / "ep.mp4"
    animate_episode(res.trace, cfg, out, occupancy=occ, plans=plans, dpi=30, progress=False)
    # read back by ffmpeg in a process without JAX (imageio-ffmpeg's reader forks)
    code = ("import imageio_ffmpeg as f, json, sys\nn, _ = f.count_frames_and_secs(sys.argv[1])"
            "\nr = f.read_frames(sys.argv[1])\nm = next(r)\nr.close()\n"
            "print(json.dumps([n, m['size'], m['fps']]))")
    r = subprocess.run([sys.executable, "-c", code, str(out)], capture_output=True, text=True)
    n, size, fps = json.loads(r.stdout)
    # 300 x 90 pixels padded to H.264's 16-pixel blocks: 304 x 96; real time: 1 / 0.25 s
    assert (n, tuple(size), fps) == (5, (304, 96), 4.0)
    assert _own_leftovers(tmp_path) == []


def test_an_animation_never_replaces_a_file_and_leaves_nothing_when_drawing_fails(
        episode, tmp_path, monkeypatch):
    import mcjax.animate as an

    cfg, res, plans, occ = episode
    mine = tmp_path / "mine.gif"
    mine.write_bytes(b"the user's file")
    with pytest.raises(ConfigError, match="exists"):
        an.animate_episode(res.trace, cfg, mine, dpi=20, progress=False)
    assert mine.read_bytes() == b"the user's file"
    link = tmp_path / "dangling.gif"
    link.symlink_to(tmp_path / "nowhere.gif")
    with pytest.raises(ConfigError, match="exists"):
        an.animate_episode(res.trace, cfg, link, dpi=20, progress=False)
    assert not (tmp_path / "nowhere.gif").exists()
    calls = []

    def broken(*a, **k):
        calls.append(1)
        if len(calls) == 3:
            raise RuntimeError("drawing failed")

    monkeypatch.setattr(an, "draw_scene", broken)
    with pytest.raises(RuntimeError, match="drawing failed"):
        an.animate_episode(res.trace, cfg, tmp_path / "half.gif", dpi=20, progress=False)
    assert not (tmp_path / "half.gif").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dangling.gif", "mine.gif"]


@pytest.mark.parametrize("suffix", [".gif", ".mp4"])
def test_a_stop_request_while_drawing_leaves_nothing(episode, tmp_path, monkeypatch, suffix):
    import signal

    import mcjax.animate as an
    from mcjax import stop

    if suffix == ".mp4":
        pytest.importorskip("imageio_ffmpeg", reason="imageio-ffmpeg not installed")
    cfg, res, _, _ = episode
    real, calls = an.draw_scene, []

    def ctrl_c_after_two(*a, **k):  # as the command line's handler records a Ctrl-C
        calls.append(1)
        if len(calls) == 2:
            monkeypatch.setitem(stop._STOP, "signal", signal.SIGINT)
        return real(*a, **k)

    monkeypatch.setattr(an, "draw_scene", ctrl_c_after_two)
    with pytest.raises(KeyboardInterrupt):
        an.animate_episode(res.trace, cfg, tmp_path / f"ep{suffix}", dpi=20, progress=False)
    assert len(calls) == 2 and list(tmp_path.iterdir()) == []


def _processes_naming(text: str) -> list[str]:
    out = []
    for d in Path("/proc").iterdir():
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if text in cmd and "pytest" not in cmd:
            out.append(cmd)
    return out


@pytest.mark.slow
def test_ctrl_c_while_drawing_an_mp4_exits_130_and_leaves_no_file_and_no_encoder(tmp_path):
    import signal
    import time

    pytest.importorskip("imageio_ffmpeg", reason="imageio-ffmpeg not installed")
    code = "import sys\nfrom mcjax.cli import main\nsys.argv[0] = 'mcjax'\nmain()"
    p = subprocess.Popen([sys.executable, "-c", code, "episode", "--set", "scenario.steps=30",
                          "--animate", str(tmp_path / "ep.mp4"), "--dpi", "30"],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                         env={**os.environ, "MCJAX_CODEGEN": "0"}, process_group=0)
    seen, deadline = b"", time.monotonic() + 300
    while b"frame" not in seen and time.monotonic() < deadline:  # the progress bar is up
        chunk = os.read(p.stderr.fileno(), 256)
        if not chunk:
            break
        seen += chunk
    assert b"frame" in seen, seen.decode(errors="replace")
    os.killpg(p.pid, signal.SIGINT)  # as a terminal's Ctrl-C: to the whole process group
    err = p.communicate(timeout=120)[1].decode(errors="replace")
    assert p.returncode == 130, err[-500:]
    assert list(tmp_path.iterdir()) == []
    assert _processes_naming(str(tmp_path)) == []


def test_no_hard_links_falls_back_to_a_rename_and_a_full_disk_is_one_error(
        episode, tmp_path, monkeypatch):
    import errno

    import mcjax.animate as an
    from mcjax.io import OutputError

    cfg, res, _, _ = episode

    def no_links(src, dst):
        raise PermissionError(errno.EPERM, "Operation not permitted")

    monkeypatch.setattr(an.os, "link", no_links)
    an.animate_episode(res.trace, cfg, tmp_path / "a.gif", dpi=20, progress=False)
    with Image.open(tmp_path / "a.gif") as im:
        assert im.n_frames == STEPS + 1
    real = an._gif_sink

    def full_disk(*a):
        grab, _, abort = real(*a)

        def finish():
            raise OSError(errno.ENOSPC, "No space left on device")

        return grab, finish, abort

    monkeypatch.setattr(an, "_gif_sink", full_disk)
    with pytest.raises(OutputError, match="No space left on device while writing; nothing"):
        an.animate_episode(res.trace, cfg, tmp_path / "b.gif", dpi=20, progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.gif"]


def test_still_figure_and_frames_are_drawn_by_one_function(episode, monkeypatch):
    import mcjax.plots as plots

    cfg, res, plans, occ = episode
    seen = []
    real = plots.draw_scene

    def spy(ax, trace, cfg_, steps, **kw):
        seen.append((list(steps), kw.get("plan_step")))
        return real(ax, trace, cfg_, steps, **kw)

    import mcjax.animate as an

    assert an.draw_scene is plots.draw_scene  # the frames: the same function
    monkeypatch.setattr(plots, "draw_scene", spy)
    plots.plot_episode(res.trace, cfg, "t", occ, plans=plans, n_snapshots=3)
    assert seen == [([0, 2, 4], 2)]


def test_ia_bmpc_frames_draw_each_branch_weighted_by_its_mode_probability(tmp_path):
    from mcjax.animate import run_with_plans
    from mcjax.planners.branch import MODES
    from mcjax.plots import draw_scene, new_figure
    from mcjax.traffic.phase import episode_slice, traffic_batch

    cfg = load_config(None, {"scenario.steps": 2})
    res, plans = run_with_plans(cfg, "ia-bmpc", episode_slice(traffic_batch(cfg, [0]), 0))
    tr = res.trace
    n_b = 3 * 2  # three modes per SV, two SVs
    assert plans.branch_x.shape[:2] == (2, n_b) and plans.branch_boxes.shape[:2] == (2, n_b)
    # the recorded probability of branch b = 3 s + m is the trace's P_{s,m} of that step
    want = np.array([[tr[f"sv{s}_P_{m}"].iloc[k] for s in range(2) for m in MODES]
                     for k in range(2)])
    np.testing.assert_allclose(plans.branch_p, want, rtol=0, atol=1e-12)
    fig = new_figure(figsize=(10, 3))
    ax = fig.add_subplot()
    draw_scene(ax, tr, cfg, [1], plan_step=1, plans=plans, window_m=150.0, readout=True)
    # one line per branch after the EV's prediction, drawn wider and darker as P rises
    lines = ax.get_lines()
    pred = [i for i, ln in enumerate(lines) if ln.get_label() == "EV prediction"]
    branches = lines[pred[0] + 1:]
    assert len(branches) == n_b
    p = plans.branch_p[1]
    for ln, pb, xb in zip(branches, p, plans.branch_x[1], strict=True):
        assert math.isclose(ln.get_alpha(), 0.2 + 0.8 * pb)
        np.testing.assert_array_equal(ln.get_xdata(), xb[0])
    # the readout: time and speed of step 1, the decision's lane 2 and v_ref
    text = " ".join(t.get_text() for t in ax.texts)
    assert f"t =  {tr['t'].iloc[1]:.2f} s" in text and f"v = {tr['ev_v'].iloc[1]:5.2f}" in text
    assert f"lane 2, v_ref {tr['v_ref'].iloc[1]:.1f} m/s" in text


def test_check_fps_and_target_refuse_bad_values(tmp_path):
    from mcjax.animate import check_animation_target, check_fps

    assert check_fps(None) is None and check_fps(12) == 12.0
    for bad in (0, -1.0, math.inf, math.nan, 61.0):
        with pytest.raises(ConfigError, match="--fps"):
            check_fps(bad)
    with pytest.raises(ConfigError, match="must end in .gif or .mp4"):
        check_animation_target(tmp_path / "ep.png")


def test_cli_mp4_without_imageio_ffmpeg_and_bad_fps_fail_in_one_line(tmp_path):
    hide = "import sys\nsys.modules['imageio_ffmpeg'] = None"
    out = tmp_path / "ep.mp4"
    r = _mcjax("episode", "--set", f"scenario.steps={STEPS}", "--animate", str(out), pre=hide)
    assert r.returncode == 2, r.stderr
    assert r.stderr.count("\n") == 1 and "pip install imageio-ffmpeg" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and r.stdout == ""
    r = _mcjax("episode", "--set", f"scenario.steps={STEPS}", "--animate",
               str(tmp_path / "ep.gif"), "--fps", "0")
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert r.stderr.startswith("mcjax: error: --fps 0.0: must be a number in (0, 60]"), r.stderr
    assert list(tmp_path.iterdir()) == []


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A finished run: proposed and DMPC, 2 episodes of 4 steps whose SV speeds are drawn
    (so the episodes differ), seed 7 (not the default)."""
    from mcjax.study import run_study
    from mcjax.sweep import load_sweep

    d = tmp_path_factory.mktemp("run")
    sweep = d / "tiny.toml"
    sweep.write_text('name = "tiny"\nplanners = ["proposed", "dmpc"]\nepisodes = 2\nseed = 7\n'
                     f'[base]\nscenario.steps = {STEPS}\n'
                     'scenario.random.sv_v_mps = {dist = "uniform", lo = -3.0, hi = 3.0}\n')
    run_study(load_sweep(sweep), d / "out", executor="serial", quiet=True)
    return d / "out"


def test_replay_of_a_run_episode_matches_its_recorded_row(tiny_run, tmp_path):
    import mcjax

    rows = mcjax.load(tiny_run)
    gif = tmp_path / "ep1.gif"
    r = _mcjax("episode", "--from", str(tiny_run), "--planner", "dmpc", "--episode", "1",
               "--json", "--animate", str(gif), "--dpi", "20")
    assert r.returncode == 0, r.stderr
    assert "replay matches the recorded row" in r.stdout
    got = json.loads(r.stdout.strip().splitlines()[-1])
    row = rows[(rows["planner"] == "dmpc") & (rows["episode"] == 1)].iloc[0]
    other = rows[(rows["planner"] == "dmpc") & (rows["episode"] == 0)].iloc[0]
    # the episodes differ, so matching the row says the replay ran episode 1 of seed 7
    assert other["init_v_mps_sv0"] != row["init_v_mps_sv0"]
    for k in ("min_box_sv0", "min_center_sv1", "init_v_mps_sv0", "max_abs_acc",
              "final_speed"):
        assert got[k] == row[k], k
    assert got["success"] == bool(row["success"])
    with Image.open(gif) as im:
        assert (im.n_frames, im.size) == (STEPS + 1, (200, 60))


def test_replay_refuses_what_the_run_does_not_hold_in_one_line(tiny_run, tmp_path):
    from mcjax.animate import recorded_episode

    for args, what in ((("--planner", "rmpc", "--episode", "0"), "--planner 'rmpc': not a "
                        "planner of the run"),
                       (("--planner", "dmpc", "--episode", "0", "--seed", "3"), "--seed cannot "
                        "be combined")):
        r = _mcjax("episode", "--from", str(tiny_run), *args)
        assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
        assert what in r.stderr, r.stderr
    # a row the replay does not reproduce (here: edited on its way in) stops the command
    # before anything is written
    edit = ("import dataclasses\nimport mcjax.animate as an\norig = an.recorded_episode\n"
            "def edited(*a):\n    r = orig(*a)\n    return dataclasses.replace(r, row={**r.row, "
            "'min_box_sv0': r.row['min_box_sv0'] + 0.5})\nan.recorded_episode = edited")
    gif = tmp_path / "ep.gif"
    r = _mcjax("episode", "--from", str(tiny_run), "--planner", "dmpc", "--episode", "1",
               "--animate", str(gif), pre=edit)
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert "differs from the recorded row: min_box_sv0 = " in r.stderr, r.stderr
    assert r.stdout == "" and list(tmp_path.iterdir()) == []
    with pytest.raises(ConfigError, match="--episode 2: the run .* has episodes 0..1"):
        recorded_episode(tiny_run, 0, "dmpc", 2)
    with pytest.raises(ConfigError, match="--point 1: not a point"):
        recorded_episode(tiny_run, 1, "dmpc", 0)
    with pytest.raises(ConfigError, match="no manifest.json"):
        recorded_episode(tmp_path, 0, "dmpc", 0)


@pytest.mark.slow
def test_replay_of_a_plugin_planners_episode_imports_the_runs_modules(tmp_path):
    # a planner, an SV model and a parameter table from a module beside the sweep: the
    # replay imports the run's modules before it looks the planner up
    d = tmp_path / "study"
    d.mkdir()
    shutil.copy(Path(__file__).parent / "data" / "plugins" / "ext_plugins.py", d)
    sweep = d / "s.toml"
    sweep.write_text('modules = ["ext_plugins"]\nplanners = ["slow_merge"]\nepisodes = 2\n'
                     'seed = 1\n[base]\nscenario.steps = 4\n'
                     'traffic.models = ["cruise", "cruise"]\nslow_merge.margin = 2.5\n')
    out = tmp_path / "o"
    r = _mcjax("run", sweep, "--out", out, "--executor", "serial", "--quiet")
    assert r.returncode == 0, r.stderr
    r = _mcjax("episode", "--from", out, "--planner", "slow_merge", "--episode", "1",
               "--json", env={"PYTHONPATH": str(d)})
    assert r.returncode == 0, r.stderr
    assert "replay matches the recorded row" in r.stdout
    import mcjax

    row = mcjax.load(out).query("episode == 1").iloc[0]
    assert json.loads(r.stdout.strip().splitlines()[-1])["final_speed"] == row["final_speed"]


def test_replay_mismatches_names_a_changed_metric_and_ignores_wall_times():
    from mcjax.animate import replay_mismatches

    m = {"min_box_sv0": 6.0, "success": True, "approach": "ahead", "merge_time_s": math.nan,
         "step_ms_mean": 3.0, "merge_slot": 1}
    row = {"min_box_sv0": 6.0, "success": np.True_, "approach": "ahead",
           "merge_time_s": np.nan, "step_ms_mean": 9.0, "merge_slot": np.int64(1)}
    assert replay_mismatches(m, row) == []
    assert replay_mismatches({**m, "min_box_sv0": 6.0 + 1e-6}, row) == [
        "min_box_sv0 = 6.000001 (recorded 6.0)"]
    assert len(replay_mismatches({**m, "approach": "between", "merge_time_s": 1.0}, row)) == 2
    assert pd.isna(row["merge_time_s"])
