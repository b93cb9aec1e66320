"""Nothing lost, nothing mixed, nothing mislabelled: mcjax's data-safety guarantees, run
through the command line as users run it. This file is the index; the rules of
docs/design.md §4.4 and where each is tested:

1. mcjax deletes, moves or truncates only entries it created, named by itself:
   tests 1-3 here (overwrite, staging, locks); tests/test_reliability_rules.py
   ``test_rule_1*`` (``--out .``, ``X/sub/..``, symlinks, interrupted swaps, temp files, lock
   files that are links, folders or garbage, leftover staging folders); the compiled-solver
   cache: tests/test_reliability_cache.py (only its own entries are removed).
2. Every byte read back is verified: test 10 here (a truncated part);
   ``test_rule_2*`` (a bit flipped at every offset, resume after it, truncated traces, rows
   outside the sweep); tests/test_reliability_cache.py (truncated, flipped or unverified
   libraries are rebuilt, never loaded).
3. A run is complete only when every expected row is there and was computed by the recorded
   inputs: tests 4-5 here (inputs, seeds); ``test_rule_3*`` (output options, dependency
   versions, dying workers, a worker running other code); tests/test_study.py (a dead worker
   is an infrastructure failure).
4. User code cannot corrupt the dataset: tests/test_reliability_sweep_load.py (metric names
   and returned columns that collide with keys or built-ins, partition values, planner
   names).
5. Every failure is one line that says what to do: tests 6 and 8-11 here; ``test_rule_5*``
   (a full disk, a manifest of the wrong types, report before the first row, resume of a
   missing folder, a killed Dask scheduler); tests/test_reliability_sweep_load.py (empty
   sweeps, duplicate grid values, a metric module beside the sweep).
6. The tests pass on a busy machine: test 7 here waits for mcjax's signal handlers and for
   process deaths with deadlines, never a fixed delay.
"""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import mcjax
from mcjax.config import Config
from mcjax.traffic.phase import traffic_batch

SV_COLUMNS = ["sv0_x", "sv1_x", "sv0_v", "sv1_v"]


def _mcjax(*args, env=None, timeout=300):
    return subprocess.run([sys.executable, "-m", "mcjax.cli", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, **(env or {})})


def _popen(*args):
    return subprocess.Popen([sys.executable, "-m", "mcjax.cli", *map(str, args)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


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


def _tree(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def complete_run(tmp_path_factory):
    """A finished 4-row run to overwrite and resume."""
    d = tmp_path_factory.mktemp("complete")
    sweep = _sweep(d, 2, planners='["dmpc", "proposed"]')
    r = _mcjax("run", sweep, "--out", d / "out", "--executor", "serial", "--quiet")
    assert r.returncode == 0, r.stderr
    return sweep, d / "out"


def _copy(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


# 1 ------------------------------------------------------------------------------------


def test_1_overwrite_refuses_a_directory_mcjax_did_not_write(tmp_path):
    scratch = tmp_path / "scratch"
    (scratch / "projects").mkdir(parents=True)
    (scratch / "notes.txt").write_text("mine")
    (scratch / "projects" / "thesis.tex").write_text("\\documentclass{article}")
    before = _tree(scratch)
    for flag in ("--overwrite", "--resume"):
        r = _mcjax("run", _sweep(tmp_path), "--out", scratch, flag, "--executor", "serial")
        _one_line_error(r, "is not an mcjax output")
        assert _tree(scratch) == before  # nothing deleted, nothing written (no lock file)


def test_1_overwrite_replaces_an_mcjax_output_and_keeps_the_users_files(tmp_path, complete_run):
    sweep, src = complete_run
    out = _copy(src, tmp_path / "out")
    (out / "my_notes.txt").write_text("keep me")
    old = mcjax.load(out)
    r = _mcjax("run", _sweep(tmp_path, 3, name="new"), "--out", out, "--overwrite",
               "--executor", "serial", "--quiet")
    assert r.returncode == 0, r.stderr
    new = mcjax.load(out)
    assert len(old) == 4 and len(new) == 3 and set(new["planner"]) == {"dmpc"}
    assert json.loads((out / "manifest.json").read_text())["sweep"]["name"] == "new"
    assert (out / "my_notes.txt").read_text() == "keep me"
    assert not list(tmp_path.glob(".out.mcjax-*"))  # no staging directory left behind


# 2 ------------------------------------------------------------------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_2_a_failed_overwrite_leaves_the_old_output_as_it_was(tmp_path, complete_run):
    """An unreachable scheduler: the error comes within a few seconds, the old rows stay."""
    pytest.importorskip("distributed")
    sweep, src = complete_run
    out = _copy(src, tmp_path / "out")
    before = _tree(out)
    t0 = time.monotonic()
    r = _mcjax("run", sweep, "--out", out, "--overwrite", "--scheduler",
               f"tcp://127.0.0.1:{_free_port()}")
    _one_line_error(r, "no Dask scheduler answered")
    assert time.monotonic() - t0 < 60  # includes the interpreter start-up
    after = _tree(out)
    after.pop(".mcjax.lock", None), before.pop(".mcjax.lock", None)  # its text only
    assert after == before and len(mcjax.load(out)) == 4
    assert not list(tmp_path.glob(".out.mcjax-*"))


def test_2_an_interrupted_overwrite_leaves_the_old_output_as_it_was(tmp_path, complete_run):
    sweep, src = complete_run
    out = _copy(src, tmp_path / "out")
    p = _popen("run", _sweep(tmp_path, 60, name="big"), "--out", out, "--overwrite",
               "--executor", "serial", "--quiet")
    staging = tmp_path / ".out.mcjax-new"
    deadline = time.time() + 120
    while time.time() < deadline and not (staging / "manifest.json").exists():
        time.sleep(0.1)
    assert (staging / "manifest.json").exists(), "the new output is built beside the old one"
    p.send_signal(signal.SIGINT)
    p.communicate(timeout=120)
    assert p.returncode == 130
    assert len(mcjax.load(out)) == 4
    assert json.loads((out / "manifest.json").read_text())["status"] == "complete"
    assert not staging.exists()


# 3 ------------------------------------------------------------------------------------


def test_3_a_second_run_into_the_same_directory_is_refused(tmp_path):
    out = tmp_path / "out"
    first = _popen("run", _sweep(tmp_path, 20000, name="first"), "--out", out, "--executor",
                   "serial", "--quiet")
    lock = out / ".mcjax.lock"
    deadline = time.time() + 120
    while time.time() < deadline and not (lock.exists() and lock.read_text()):
        time.sleep(0.05)
    holder = lock.read_text()
    assert f"pid {first.pid}" in holder and socket.gethostname() in holder
    same = tmp_path / "first.toml"
    for flags, sweep, needle in (([], same, "exists"), (["--resume"], same, "in use"),
                                 (["--overwrite"], _sweep(tmp_path, 2, name="second"), "in use")):
        r = _mcjax("run", sweep, "--out", out, *flags, "--executor", "serial")
        _one_line_error(r, needle)
        if needle == "in use":
            assert f"pid {first.pid}" in r.stderr
    first.send_signal(signal.SIGTERM)
    first.communicate(timeout=120)
    m = json.loads((out / "manifest.json").read_text()) if (out / "manifest.json").exists() \
        else None
    assert m is None or m["sweep"]["name"] == "first"


def test_3_runs_started_together_one_wins(tmp_path):
    out = tmp_path / "out"
    procs = [_popen("run", _sweep(tmp_path, 2, name=f"r{i}"), "--out", out, "--executor",
                    "serial", "--quiet") for i in range(2)]
    res = [(p.wait(timeout=300), p.stderr.read()) for p in procs]
    codes = sorted(rc for rc, _ in res)
    assert codes == [0, 2], res
    winner = [i for i, (rc, _) in enumerate(res) if rc == 0][0]
    m = json.loads((out / "manifest.json").read_text())
    assert m["sweep"]["name"] == f"r{winner}" and len(mcjax.load(out)) == 2


def test_3_a_stale_lock_of_a_dead_run_is_taken_over_and_reported(tmp_path, complete_run):
    sweep, src = complete_run
    out = _copy(src, tmp_path / "out")
    (out / ".mcjax.lock").write_text("pid 999999 on host elsewhere, since 2026-01-01\n")
    r = _mcjax("run", sweep, "--out", out, "--resume", "--executor", "serial", "--quiet")
    assert r.returncode == 0, r.stderr
    assert "stale lock" in r.stderr and "pid 999999" in r.stderr
    assert (out / ".mcjax.lock").read_text() == ""  # released cleanly


# 4 ------------------------------------------------------------------------------------


def test_4_resume_refuses_a_changed_input_file(tmp_path):
    from mcjax.distribution import builtin_distribution

    d = builtin_distribution()
    csv = tmp_path / "dist.csv"
    pd.DataFrame({"xi": d.xi, "cdf": d.cdf}).to_csv(csv, index=False)
    sweep = _sweep(tmp_path, 2, base=f'distribution.path = "{csv}"\n')
    out = tmp_path / "out"
    r = _mcjax("run", sweep, "--out", out, "--executor", "serial", "--quiet")
    assert r.returncode == 0, r.stderr
    m = json.loads((out / "manifest.json").read_text())
    assert any(k.startswith("distribution") for k in m["inputs"])
    before = _tree(out / "episodes")
    pd.DataFrame({"xi": d.xi + 0.1, "cdf": d.cdf}).to_csv(csv, index=False)  # same path
    r = _mcjax("run", sweep, "--out", out, "--resume", "--executor", "serial")
    _one_line_error(r, "changed since the run started")
    assert str(csv) in r.stderr
    assert _tree(out / "episodes") == before


# 5 ------------------------------------------------------------------------------------


def _traffic_of(out: Path) -> pd.DataFrame:
    return mcjax.load_traces(out, columns=SV_COLUMNS)


def _sv_states(seed: int, episode: int, steps: int) -> np.ndarray:
    cfg = Config().replace(**{"run.seed": seed, "scenario.steps": steps})
    b = traffic_batch(cfg, [episode], ["zero"])
    return np.column_stack([b.sv_x[0], b.sv_v[0]])


def test_5_a_grid_over_the_seed_gives_each_point_its_seed(tmp_path):
    sweep = _sweep(tmp_path, 2, extra="", base="")
    text = sweep.read_text() + '[grid]\n"run.seed" = [0, 1, 2]\n'
    sweep.write_text(text.replace("seed = 3\n", ""))
    out = tmp_path / "out"
    r = _mcjax("run", sweep, "--out", out, "--executor", "serial", "--quiet", "--traces")
    assert r.returncode == 0, r.stderr
    df, tr = mcjax.load(out), _traffic_of(out)
    for pt, seed in enumerate((0, 1, 2)):
        assert set(df.loc[df["point"] == pt, "run.seed"]) == {seed}
        for e in (0, 1):
            got = tr[(tr["point"] == pt) & (tr["episode"] == e)]
            want = _sv_states(seed, e, 4)
            np.testing.assert_array_equal(got[["sv0_x", "sv1_x"]].to_numpy(), want[:, :2])
    a = tr[tr["point"] == 0]["sv1_x"].to_numpy()
    assert not np.array_equal(a, tr[tr["point"] == 1]["sv1_x"].to_numpy())


@pytest.mark.parametrize("how", ["set", "base"])
def test_5_the_base_seed_and_set_seed_are_used_and_recorded(tmp_path, how):
    if how == "set":
        sweep, flags = _sweep(tmp_path, 1), ["--set", "run.seed=9"]
    else:
        sweep = _sweep(tmp_path, 1, base="run.seed = 9\n")
        sweep.write_text(sweep.read_text().replace("seed = 3\n", ""))
        flags = []
    out = tmp_path / "out"
    r = _mcjax("run", sweep, "--out", out, "--executor", "serial", "--quiet", "--traces", *flags)
    assert r.returncode == 0, r.stderr
    m = json.loads((out / "manifest.json").read_text())
    assert m["master_seed"] == 9 and m["points"][0]["config"]["run"]["seed"] == 9
    got = _traffic_of(out)[["sv0_x", "sv1_x"]].to_numpy()
    np.testing.assert_array_equal(got, _sv_states(9, 0, 4)[:, :2])


def test_5_contradicting_seeds_are_an_error(tmp_path):
    sweep = _sweep(tmp_path, 1, base="run.seed = 9\n")
    r = _mcjax("run", sweep, "--out", tmp_path / "out")
    _one_line_error(r, "contradicts base run.seed")


# 6 ------------------------------------------------------------------------------------


def test_6_episode_indices_beyond_uint32_are_rejected(tmp_path):
    r = _mcjax("episode", "--index", 2**40, "--set", "scenario.steps=2")
    _one_line_error(r, "--index")
    from mcjax.config import ConfigError

    with pytest.raises(ConfigError, match="episode index = 1099511627776"):
        traffic_batch(Config().replace(**{"scenario.steps": 2}), [2**40])
    with pytest.raises(ConfigError, match="episode index"):
        traffic_batch(Config().replace(**{"scenario.steps": 2}), np.array([-1]))
    # the largest index is its own episode, not a wrapped copy of another
    cfg = Config().replace(**{"scenario.steps": 3})
    top, zero = traffic_batch(cfg, [2**32 - 1], ["zero"]), traffic_batch(cfg, [0], ["zero"])
    assert not np.array_equal(top.sv_a, zero.sv_a)


# 7 ------------------------------------------------------------------------------------


def _wait_until(cond, timeout: float, what):
    """Poll ``cond()`` until it returns something true (returned); at the deadline, fail
    saying what did not happen (``what``: a text, or a function giving it then). No fixed
    delays: a loaded machine only makes it slower."""
    deadline = time.monotonic() + timeout
    while not (value := cond()):
        if time.monotonic() > deadline:
            pytest.fail(f"not within {timeout:g} s: {what() if callable(what) else what}")
        time.sleep(0.02)
    return value


def _catches(pid: int, sig: int) -> bool:
    """Process ``pid`` has a handler of its own for ``sig`` (/proc/PID/status, SigCgt)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    mask = next((ln.split()[1] for ln in status.splitlines() if ln.startswith("SigCgt:")), "0")
    return bool(int(mask, 16) >> (sig - 1) & 1)


def _wait_for_handlers(p: subprocess.Popen) -> None:
    """Wait until ``p`` (the console script or ``python -m mcjax.cli``) has mcjax's signal
    handlers in place. Python catches SIGINT from its start-up on (a Ctrl-C then is a
    KeyboardInterrupt, or 'Fatal Python error: init_import_site' while site imports) but
    never SIGTERM; mcjax.entry and mcjax.cli install SIGINT's handler, then SIGTERM's: a
    caught SIGTERM is the sign that a SIGINT now reaches mcjax."""
    try:
        _wait_until(lambda: p.poll() is not None or _catches(p.pid, signal.SIGTERM), 120,
                    f"pid {p.pid} to install mcjax's signal handlers")
    except BaseException:  # pytest's failure too: no process left behind
        p.kill()
        p.wait()
        raise
    assert p.poll() is None, (p.returncode, p.stderr.read()[-1500:])


def _workers_of(pid: int) -> list[int]:
    """The pool workers among the children of ``pid`` (spawn's bootstrap on their command
    line; not the resource tracker)."""
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True)
    workers = []
    for w in map(int, out.stdout.split()):
        try:
            if "spawn_main" in Path(f"/proc/{w}/cmdline").read_text(errors="ignore"):
                workers.append(w)
        except OSError:  # it ended since ps listed it
            pass
    return workers


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = Path(f"/proc/{pid}/stat")
    try:
        return stat.read_text().split()[2] != "Z"
    except OSError:  # gone since os.kill
        return False


def _wait_gone(pids: list[int], what: str) -> None:
    """Process deaths take a deadline, not a delay: they are prompt (the main process kills
    its pool; a worker's parent-death signal), but a loaded machine schedules them late."""
    _wait_until(lambda: not [w for w in pids if _alive(w)], 60,
                lambda: f"{what}: {[w for w in pids if _alive(w)]} still alive")


@pytest.mark.parametrize("sig,rc", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_7_a_signal_to_the_main_process_stops_its_workers(tmp_path, sig, rc):
    out = tmp_path / "out"
    p = _popen("run", _sweep(tmp_path, 200, planners='["dmpc", "proposed"]', steps=8),
               "--out", out, "--workers", "2", "--quiet")
    workers = _wait_until(
        lambda: (len(w := _workers_of(p.pid)) >= 2
                 and list(out.glob("episodes/planner=*/part-*.parquet")) and w), 180,
        "two pool workers and a part file")
    assert len(workers) >= 2
    p.send_signal(sig)
    p.communicate(timeout=60)
    assert p.returncode == rc
    _wait_gone(workers, "orphaned pool workers")
    m = json.loads((out / "manifest.json").read_text())
    assert m["status"] == "interrupted" and len(mcjax.load(out)) > 0
    r = _mcjax("run", _sweep(tmp_path, 200, planners='["dmpc", "proposed"]', steps=8), "--out",
               out, "--resume", "--workers", "2", "--quiet")
    assert r.returncode == 0, r.stderr
    df = mcjax.load(out)
    assert len(df) == 400 and not df.duplicated(["point", "planner", "episode"]).any()


@pytest.mark.parametrize("when", ["spawned", "running"])
def test_7_sigkill_of_the_main_process_takes_its_workers_along(tmp_path, when):
    """``spawned``: killed as soon as both workers exist, typically while they are still in
    spawn's start-up (before their parent-death signal is armed: they must notice the
    orphaning themselves); ``running``: once rows are on disk (the signal is armed)."""
    out = tmp_path / "out"
    p = _popen("run", _sweep(tmp_path, 200, steps=8), "--out", out, "--workers", "2",
               "--quiet")
    workers = _wait_until(
        lambda: (len(w := _workers_of(p.pid)) >= 2
                 and (when == "spawned" or list(out.glob("episodes/planner=*/part-*.parquet")))
                 and w), 180, f"two pool workers ({when})")
    p.kill()
    p.wait()
    assert workers
    _wait_gone(workers, "pool workers outliving the SIGKILLed main process")


@pytest.mark.parametrize("delay", [0.2, 0.6, 1.0, 1.4, 2.0, 3.0])
def test_7_ctrl_c_during_start_up_is_a_clean_exit(tmp_path, delay):
    """``delay`` counts from the moment mcjax's handlers are in place (before: Python's own
    start-up, whose Ctrl-C is not mcjax's to handle)."""
    out = tmp_path / "out"
    p = _popen("run", _sweep(tmp_path, 30, steps=8), "--out", out, "--workers", "2", "--quiet")
    _wait_for_handlers(p)
    time.sleep(delay)  # a point in mcjax's start-up, not a wait for anything
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=120)
    assert p.returncode in (130, 0), (p.returncode, err[-1500:])  # 0: it had finished
    assert "Traceback" not in err and "Segmentation" not in err
    if p.returncode == 130 and not list(out.glob("episodes/planner=*/*.parquet")):
        assert not out.exists()  # no rows yet: nothing left behind, no "running" manifest


@pytest.mark.parametrize("delay", [0.05, 0.1, 0.15, 0.25])
def test_7_ctrl_c_while_the_console_script_imports_is_one_line(tmp_path, delay):
    """The installed `mcjax` script: a Ctrl-C before the command line's handlers are in
    place (mcjax.entry's early handler) is exit code 130 and one line, never a traceback.
    ``delay`` counts from mcjax.entry's handlers being in place (see _wait_for_handlers)."""
    script = Path(sys.executable).with_name("mcjax")
    out = tmp_path / "out"
    p = subprocess.Popen([str(script), "run", str(_sweep(tmp_path, 30, steps=8)), "--out",
                          str(out), "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    _wait_for_handlers(p)
    time.sleep(delay)  # a point in the imports after mcjax.entry's handler, not a wait
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=120)
    assert p.returncode in (130, 0), (p.returncode, err[-1500:])
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err[-1500:]
    if p.returncode == 130:
        assert len(err.strip().splitlines()) == 1 and err.startswith("mcjax: interrupted")


def test_7_ctrl_c_while_the_console_script_is_stuck_in_an_import_is_one_line(tmp_path):
    """The same without chance: the delays above land before or after the command line's
    handlers as the machine allows; here the import that follows mcjax.entry's handler
    (click's, by a stand-in that never finishes) is where the Ctrl-C lands, always."""
    stub = tmp_path / "stub" / "click"
    stub.mkdir(parents=True)
    (stub / "__init__.py").write_text("import time\n\ntime.sleep(600)\n")
    path = [str(stub.parent), *filter(None, [os.environ.get("PYTHONPATH")])]
    p = subprocess.Popen([str(Path(sys.executable).with_name("mcjax")), "run",
                          str(_sweep(tmp_path, 30, steps=8)), "--out", str(tmp_path / "out")],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env={**os.environ, "PYTHONPATH": os.pathsep.join(path)})
    try:
        _wait_for_handlers(p)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=120)
    finally:  # the stand-in would keep it for 10 minutes
        p.kill()
        p.wait()
    assert p.returncode == 130, (p.returncode, err[-1500:])
    assert err == "mcjax: interrupted during start-up; nothing was written\n", err[-1500:]
    assert not (tmp_path / "out").exists()


# 8 ------------------------------------------------------------------------------------


def test_8_absurd_accelerations_in_a_distribution_are_rejected(tmp_path):
    csv = tmp_path / "huge.csv"
    csv.write_text("xi,cdf\n-1e308,0.1\n0,0.5\n1e308,1.0\n")
    r = _mcjax("run", _sweep(tmp_path, base=f'distribution.path = "{csv}"\n'), "--out",
               tmp_path / "o", timeout=60)
    _one_line_error(r, "physically meaningful")
    assert not (tmp_path / "o").exists()


def test_8_absurd_positions_in_a_replay_are_rejected(tmp_path):
    f = tmp_path / "rec.csv"
    pd.DataFrame([{"t": 0.25 * k, "sv": s, "x": 1e300 if k == 2 else 800.0 + 7.5 * k - 40 * s,
                   "v": 30.0} for k in range(4) for s in (0, 1)]).to_csv(f, index=False)
    r = _mcjax("episode", "--replay", f, timeout=60)
    _one_line_error(r, "x at row")


def test_8_an_episode_past_its_time_limit_is_recorded_as_failed(tmp_path):
    out = tmp_path / "out"
    r = _mcjax("run", _sweep(tmp_path, 2, base="run.episode_timeout_s = 1e-6\n"), "--out", out,
               "--executor", "serial", "--quiet")
    assert r.returncode == 0, r.stderr
    df = mcjax.load(out)
    assert df["failed"].all() and df["error"].str.startswith("episode_timeout").all()


def test_8_a_solver_call_that_never_returns_ends_its_worker_not_the_sweep():
    from mcjax.config import config_hash, to_dict
    from mcjax.executors import ProcessExecutor
    from mcjax.traffic.phase import episode_slice

    cfg = Config().replace(**{"scenario.steps": 4, "run.episode_timeout_s": 1.0})
    from mcjax.contracts import Task

    tr = episode_slice(traffic_batch(cfg, [0], ["zero"]), 0)
    tasks = [Task(planner="dmpc", cfg_key=config_hash(cfg), cfg=to_dict(cfg), traffic=tr,
                  point=0, episode=i, hang_s=(600 if i == 1 else 0)) for i in range(4)]
    got = []
    os.environ["MCJAX_TIMEOUT_GRACE_S"] = "1"
    try:
        ex = ProcessExecutor(2)
        t0 = time.monotonic()
        try:
            ex.run(tasks, lambda r: got.append(r.row))
        finally:
            ex.close()
    finally:
        del os.environ["MCJAX_TIMEOUT_GRACE_S"]
    assert time.monotonic() - t0 < 120
    rows = {r["episode"]: r for r in got}
    assert sorted(rows) == [0, 1, 2, 3]
    assert rows[1]["failed"] and rows[1]["error"].startswith("episode_timeout")
    assert not any(rows[e]["failed"] for e in (0, 2, 3))


# 9 ------------------------------------------------------------------------------------


@pytest.mark.parametrize("key,value,needle", [
    ("nmpc.y_max_m", "nan", "nmpc.y_max_m = nan: must be finite"),
    ("nmpc.lane_margin_m", "nan", "nmpc.lane_margin_m = nan"),
    ("nmpc.v_bounds_mps", "[0, inf]", "nmpc.v_bounds_mps"),
    ("nmpc.a_bounds_mps2", "[-inf, 2.5]", "nmpc.a_bounds_mps2"),
    ("nmpc.linear_solver", "spooky", "nmpc.linear_solver = 'spooky'"),
    ("nmpc.horizon", "21", "nmpc.horizon = 21: must be <= scenario.horizon"),
    ("decision.d_min_m", "inf", "decision.d_min_m"),
    ("scenario.sv_x0_m", "[800.0, 799.0]", "scenario.sv_x0_m"),
])
def test_9_bad_fields_are_one_line_errors(key, value, needle):
    r = _mcjax("config", "--set", f"{key}={value}", timeout=60)
    _one_line_error(r, needle)


@pytest.mark.parametrize("rows,needle", [
    ("xi,cdf\n-1,0.1\n0,0.3\n1,0.5\n", "must reach 1"),
    ("xi,cdf\n-1,0.1,7\n0,0.5\n1,1.0\n", "has 3 cells"),
])
def test_9_bad_distribution_files_are_one_line_errors(tmp_path, rows, needle):
    csv = tmp_path / "d.csv"
    csv.write_text(rows)
    r = _mcjax("run", _sweep(tmp_path, base=f'distribution.path = "{csv}"\n'), "--out",
               tmp_path / "o", timeout=60)
    _one_line_error(r, needle)
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("extra,needle", [
    ('planners = ["dmpc", "dmpc"]', "listed twice"),
    ('[grid]\n"decision.d_min_m" = [0.5]\n[zip]\n"decision.d_min_m" = [1.0]',
     "swept in both grid and zip"),
])
def test_9_bad_sweeps_are_one_line_errors(tmp_path, extra, needle):
    p = tmp_path / "s.toml"
    text = f"episodes = 1\n{extra}\n" if extra.startswith("planners") else \
        f'planners = ["dmpc"]\nepisodes = 1\n{extra}\n'
    p.write_text(text)
    r = _mcjax("run", p, "--out", tmp_path / "o", timeout=60)
    _one_line_error(r, needle)


# 10 -----------------------------------------------------------------------------------


def test_10_binary_toml_and_huge_seeds_are_one_line_errors(tmp_path):
    p = tmp_path / "bin.toml"
    p.write_bytes(bytes(range(256)) * 4)
    _one_line_error(_mcjax("run", p, "--out", tmp_path / "o", timeout=60), "not a UTF-8")
    _one_line_error(_mcjax("config", "--set", f"run.seed={2**64}", timeout=60), "run.seed")
    _one_line_error(_mcjax("episode", "--seed", 2**64, timeout=60), "--seed")


@pytest.mark.parametrize("sv,needle", [(float("nan"), "sv at row"), ("left", "sv at row")])
def test_10_bad_replay_sv_column(tmp_path, sv, needle):
    f = tmp_path / "rec.csv"
    rows = [{"t": 0.25 * k, "sv": s, "x": 800.0 + 7.5 * k - 40 * s, "v": 30.0}
            for k in range(4) for s in (0, 1)]
    rows[3]["sv"] = sv
    pd.DataFrame(rows).to_csv(f, index=False)
    _one_line_error(_mcjax("episode", "--replay", f, timeout=60), needle)


def test_10_a_truncated_part_file_is_named_and_recomputed_by_resume(tmp_path, complete_run):
    sweep, src = complete_run
    out = _copy(src, tmp_path / "out")
    want = mcjax.load(out)
    part = next((out / "episodes" / "planner=dmpc").glob("part-*.parquet"))
    data = part.read_bytes()
    part.write_bytes(data[: len(data) // 2])
    r = _mcjax("report", out, timeout=60)
    _one_line_error(r, part.name)
    assert "--resume" in r.stderr
    r = _mcjax("run", sweep, "--out", out, "--resume", "--executor", "serial", "--quiet")
    assert r.returncode == 0, r.stderr
    assert "fails its checksum" in r.stderr and "recomputed" in r.stderr
    got = mcjax.load(out)
    cols = [c for c in want.columns if "_ms_" not in c]
    pd.testing.assert_frame_equal(got[cols], want[cols])
    assert list((out / "quarantine" / "episodes" / "planner=dmpc").glob("part-*"))  # not lost


@pytest.mark.parametrize("opt", ["--trace-out", "--plot"])
def test_10_an_unwritable_target_fails_before_computing(tmp_path, opt):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    target = blocker / ("t.csv" if opt == "--trace-out" else "p.png")  # a file is no dir
    t0 = time.monotonic()
    r = _mcjax("episode", opt, target, "--set", "scenario.steps=30", timeout=60)
    _one_line_error(r, "not writable")
    r2 = _mcjax("episode", opt, Path("/proc/mcjax-no") / target.name, timeout=60)
    _one_line_error(r2, "not writable")  # read-only even for root
    assert time.monotonic() - t0 < 60


def test_10_an_unwritable_overwrite_target_fails_before_computing(tmp_path):
    r = _mcjax("run", _sweep(tmp_path), "--out", "/proc/mcjax-no/out", "--overwrite",
               timeout=60)
    _one_line_error(r, "not writable")


def test_10_an_unreachable_scheduler_leaves_no_manifest(tmp_path):
    pytest.importorskip("distributed")
    out = tmp_path / "out"
    t0 = time.monotonic()
    r = _mcjax("run", _sweep(tmp_path), "--out", out, "--scheduler",
               f"tcp://127.0.0.1:{_free_port()}", timeout=120)
    _one_line_error(r, "no Dask scheduler answered")
    assert time.monotonic() - t0 < 60
    assert not out.exists()


# 11 -----------------------------------------------------------------------------------


def test_11_report_says_when_a_run_is_unfinished(tmp_path, complete_run):
    _, src = complete_run
    out = _copy(src, tmp_path / "out")
    m = json.loads((out / "manifest.json").read_text())
    m["status"] = "interrupted"
    (out / "manifest.json").write_text(json.dumps(m))
    r = _mcjax("report", out, timeout=60)
    assert r.returncode == 0
    first = r.stdout.splitlines()[0]
    assert first.startswith("note: this run is not complete") and "4 of 4" in first


def test_11_compare_with_an_unknown_planner_is_an_error(complete_run):
    _, out = complete_run
    _one_line_error(_mcjax("report", out, "--compare", "proposed", "teleport", timeout=60),
                    "--compare 'teleport'")
    r = _mcjax("report", out, "--compare", "proposed", "dmpc", timeout=60)
    assert r.returncode == 0 and "proposed - dmpc" in r.stdout
