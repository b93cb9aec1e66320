"""Nothing lost, nothing mixed, nothing mislabelled: mcjax's data-safety guarantees, run
through the command line as users run it. The rules of docs/design.md §4.4; the sections
below follow them in order:

1. mcjax deletes, moves or truncates only entries it created, named by itself: overwrite,
   staging, locks, ``--out .``, ``X/sub/..``, symlinks, interrupted swaps, temp files, lock
   files that are links, folders or garbage, leftover staging folders; the compiled-solver
   cache removes only its own entries.
2. Every byte read back is verified: a truncated part, a bit flipped at every offset, resume
   after it, truncated traces, rows outside the sweep; truncated, flipped or unverified
   libraries of the compiled-solver cache are rebuilt, never loaded.
3. A run is complete only when every expected row is there and was computed by the recorded
   inputs: inputs, seeds, output options, dependency versions, dying workers, a worker
   running other code.
4. User code cannot corrupt the dataset: metric names and returned columns that collide with
   keys or built-ins, partition values, planner names.
5. Every failure is one line that says what to do: bad values, files and sweeps, unwritable
   targets, unfinished runs, a full disk, a manifest of the wrong types, report before the
   first row, resume of a missing folder, a killed Dask scheduler, empty sweeps, duplicate
   grid values, a metric module beside the sweep.
6. The tests pass on a busy machine: the signal tests wait for mcjax's signal handlers and
   for process deaths with deadlines, never a fixed delay.

Round 3 (``test_r3_<rule><case>_*``, after them) follows docs/design.md §4.4's mechanisms: 1
names mcjax did not create (hard-linked lock, a user's figure, a user's file or a link inside
its folders, staging names too long); 2 identity and verified manifest (foreign parts, rows
deleted or duplicated behind a checksum, edited manifests, an unknown format); 3 one output
kind; 4 unreadable is an error; 5 user code is contained; 6 resources and threads (ulimit -v,
a memory failure while a part is decoded, ulimit -f while the figure is written, two threads).
The random sequences of tests/test_output_property.py check the same rules together.
"""

import dataclasses
import hashlib
import json
import os
import random
import re
import shutil
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import mcjax
import mcjax.io
from mcjax.config import Config, ConfigError
from mcjax.io import OutputError
from mcjax.planners import codegen
from mcjax.planners.codegen import compiler
from mcjax.traffic.phase import traffic_batch

SV_COLUMNS = ["sv0_x", "sv1_x", "sv0_v", "sv1_v"]
KEY = ["point", "planner", "episode"]


def _mcjax(*args, env=None, timeout=300, cwd=None):
    return subprocess.run([sys.executable, "-m", "mcjax.cli", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout, cwd=cwd,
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


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, symlinks=True)
    return dst


def _keys(df: pd.DataFrame) -> set[tuple[int, str, int]]:
    return set(zip(df["point"].astype(int), df["planner"].astype(str), df["episode"].astype(int),
                   strict=True))


def _expected(points, planners, episodes) -> set[tuple[int, str, int]]:
    return {(p, pl, e) for p in range(points) for pl in planners for e in range(episodes)}


def _manifest(out: Path) -> dict:
    return json.loads((out / "manifest.json").read_text())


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


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def complete_run(tmp_path_factory):
    """A finished 4-row run (1 point x 2 planners x 2 episodes) to overwrite and resume."""
    d = tmp_path_factory.mktemp("complete")
    sweep = _sweep(d, 2, planners='["dmpc", "proposed"]')
    r = _mcjax("run", sweep, "--out", d / "out", "--executor", "serial", "--quiet")
    assert r.returncode == 0, r.stderr
    return sweep, d / "out"


# user modules (metrics) written for a test ------------------------------------------------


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


# the compiled-solver cache (mcjax.planners.codegen) ---------------------------------------
# A tiny two-variable NLP with a closed-form optimum stands in for the planners' problems.
# Loading a damaged library can kill the loading process (a bus error), so every run that
# loads a library the test damaged runs in a subprocess: a crash shows as a negative return
# code.

# min (x0 - a)^2 + (x1 - 1)^2  s.t.  x0 + x1 <= 1: for a > 0 the optimum is
# x = (a/2, 1 - a/2), f = a^2/2
SCRIPT = r"""
import json, logging, sys
import casadi as ca
from mcjax.planners.codegen import compiled_nlpsol

logging.basicConfig(stream=sys.stderr, level=logging.WARNING, format="%(levelname)s %(message)s")
name = sys.argv[1]
x, p = ca.SX.sym("x", 2), ca.SX.sym("p", 1)
nlp = {"x": x, "p": p, "f": (x[0] - p) ** 2 + (x[1] - 1) ** 2, "g": x[0] + x[1]}
opts = {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes"}
s = compiled_nlpsol(name, "ipopt", nlp, opts, {})
out = []
for a in (2.0, 3.0):
    r = s(x0=[0, 0], p=a, lbg=-ca.inf, ubg=1)
    out.append({"a": a, "x": r["x"].full().ravel().tolist(), "f": float(r["f"])})
print(json.dumps(out))
"""


@pytest.fixture
def cache(tmp_path):
    """The casadi cache folder of a temporary MCJAX_CACHE_DIR."""
    if compiler() is None:
        pytest.skip("no C compiler on this machine")
    return tmp_path / "cache" / "casadi"


def _run(cache: Path, name: str = "tiny") -> subprocess.CompletedProcess:
    env = {**os.environ, "MCJAX_CACHE_DIR": str(cache.parent), "MCJAX_CODEGEN": "1"}
    return subprocess.run([sys.executable, "-c", SCRIPT, name], env=env, capture_output=True,
                          text=True, timeout=120)


def _solves(r: subprocess.CompletedProcess) -> None:
    """The run exited normally and found the closed-form optima."""
    assert r.returncode == 0, f"exit {r.returncode} (a signal if negative):\n{r.stderr}"
    for sol in json.loads(r.stdout.splitlines()[-1]):
        a = sol["a"]
        assert sol["x"] == pytest.approx([a / 2, 1 - a / 2], abs=1e-6)
        assert sol["f"] == pytest.approx(a * a / 2, abs=1e-6)


def _built(cache: Path, name: str = "tiny") -> Path:
    """Build the tiny problem's cache entry in a subprocess; the library's path."""
    r = _run(cache, name)
    _solves(r)
    assert "WARNING" not in r.stderr, r.stderr
    (lib,) = cache.glob(f"{name}-*.so")
    return lib


def _verifies(lib: Path) -> None:
    """``lib`` matches the sha256 and size in its sidecar."""
    side = lib.with_name(lib.name + ".sha256")
    assert side.is_file(), f"no sidecar {side.name}"
    data = lib.read_bytes()
    assert side.read_text() == f"{hashlib.sha256(data).hexdigest()} {len(data)}\n"


def _warned(r: subprocess.CompletedProcess, lib: Path, reason: str) -> None:
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("WARNING")]
    assert len(lines) == 1, r.stderr
    assert str(lib) in lines[0] and "rebuilding" in lines[0] and re.search(reason, lines[0]), \
        lines[0]


# ===== Rule 1: mcjax deletes, moves or truncates only entries it created, named by itself


# overwrite --------------------------------------------------------------------------------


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


# the new output is built beside the old one -----------------------------------------------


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


# locks ------------------------------------------------------------------------------------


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


# where an overwrite builds and swaps, temp files, lock files, leftover staging folders ----


@pytest.fixture(scope="module")
def new_run(tmp_path_factory):
    """Another finished run, of another sweep (its own base config: 3 dmpc episodes of 5
    steps): the new output of an overwrite."""
    d = tmp_path_factory.mktemp("new")
    sweep = _sweep(d, 3, name="new", steps=5)
    r = _mcjax("run", sweep, "--out", d / "out", "--executor", "serial", "--quiet")
    assert r.returncode == 0, r.stderr
    return sweep, d / "out"


NEW_KEYS = _expected(1, ["dmpc"], 3)
OLD_KEYS = _expected(1, ["dmpc", "proposed"], 2)


def _staging_folders(root: Path) -> list[str]:
    """Every staging folder (``.NAME.mcjax-new``, ``..mcjax-new``) under ``root``."""
    return sorted(str(p) for p in root.rglob("*mcjax-new*"))


def _user_files(d: Path) -> dict[str, bytes]:
    """A user's file and a user's subfolder with files (and a subfolder of its own) in
    ``d``; returns them by relative path."""
    (d / "thesis" / "figures").mkdir(parents=True)
    files = {"my_notes.txt": b"keep me\n", "thesis/draft.tex": b"\\documentclass{article}\n",
             "thesis/figures/plot.bin": bytes(range(256)) * 3}
    for rel, data in files.items():
        (d / rel).write_bytes(data)
    return files


def _assert_user_files(d: Path, files: dict[str, bytes]) -> None:
    """Every user file byte-identical and in place, and nothing added to the user's folder."""
    assert {rel: (d / rel).read_bytes() if (d / rel).is_file() else None for rel in files} \
        == files
    assert _tree(d / "thesis") == {rel.removeprefix("thesis/"): data
                                   for rel, data in files.items() if rel.startswith("thesis/")}


def test_rule_1a_overwrite_of_the_current_directory_from_inside_it(tmp_path, complete_run,
                                                                   new_run):
    _, src = complete_run
    new_sweep, _ = new_run
    out = _copy(src, tmp_path / "out")
    mine = _user_files(out)
    r = _mcjax("run", new_sweep, "--out", ".", "--overwrite", "--executor", "serial", "--quiet",
               cwd=out)
    assert r.returncode == 0, r.stderr[-2000:]
    assert _keys(mcjax.load(out)) == NEW_KEYS
    assert _manifest(out)["sweep"]["name"] == "new"
    _assert_user_files(out, mine)
    assert _staging_folders(tmp_path) == []  # neither inside (..mcjax-new) nor beside


def test_rule_1b_an_out_with_dot_dot_resolves_before_anything_is_named(tmp_path, complete_run,
                                                                       new_run):
    _, src = complete_run
    new_sweep, _ = new_run
    out = _copy(src, tmp_path / "out")
    mine = _user_files(out)
    r = _mcjax("run", new_sweep, "--out", f"{out}/thesis/..", "--overwrite", "--executor",
               "serial", "--quiet")
    assert r.returncode == 0, r.stderr[-2000:]
    assert _keys(mcjax.load(out)) == NEW_KEYS  # the output is out itself
    assert _manifest(out)["sweep"]["name"] == "new"
    _assert_user_files(out, mine)  # nothing built in, moved into or out of thesis/
    assert _staging_folders(tmp_path) == []


def _interrupted_swap(tmp_path: Path, complete_run, new_run, phase: str):
    """The state a kill leaves during an overwrite's swap (OutputDir.finish, _complete_swap):
    R is the old output with a user's file; .R.mcjax-new holds the complete new output (with
    the stale lock of the killed run) and the journal. Phase 3: R's own entries are in
    .R.mcjax-new/.mcjax-old/ already (the manifest first) and some new entries in R."""
    _, src = complete_run
    _, new_out = new_run
    R = _copy(src, tmp_path / "R")
    (R / "my_notes.txt").write_bytes(b"keep me\n")
    st = _copy(new_out, tmp_path / ".R.mcjax-new")
    (st / ".mcjax.lock").write_text("pid 999999 on host elsewhere, since 2026-01-01\n")
    (st / ".mcjax-swap").write_text(f"{phase}\n")
    if phase == "3":
        old = st / ".mcjax-old"
        old.mkdir()
        for name in ("manifest.json", "episodes", "summary.png"):
            os.rename(R / name, old / name)
        os.rename(st / "episodes", R / "episodes")  # the manifest moves last: still in st
    return R, st


@pytest.mark.parametrize("phase", ["2", "3"])
def test_rule_1c_an_interrupted_swap_is_noted_and_finished_by_the_next_run(tmp_path, complete_run,
                                                                           new_run, phase):
    new_sweep, new_out = new_run
    want = mcjax.load(new_out)
    R, st = _interrupted_swap(tmp_path, complete_run, new_run, phase)
    r = _mcjax("report", R, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert any(ln.startswith("note: ") and repr(str(st)) in ln and "interrupted" in ln
               for ln in r.stdout.splitlines()), r.stdout[-2000:]
    r = _mcjax("run", new_sweep, "--out", R, "--resume", "--executor", "serial", "--quiet")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "finished the swap" in r.stderr, r.stderr[-2000:]
    pd.testing.assert_frame_equal(mcjax.load(R), want)  # the new output's rows, as they were
    m = _manifest(R)
    assert m["sweep"]["name"] == "new" and m["status"] == "complete"
    assert (R / "my_notes.txt").read_bytes() == b"keep me\n"
    assert not st.exists() and _staging_folders(tmp_path) == []
    assert not list(R.rglob(".mcjax-*")), "the swap's bookkeeping left in R"


def test_rule_1c_a_pending_swap_is_never_resumed_with_the_old_sweep(tmp_path, complete_run,
                                                                    new_run):
    """Journal "2": the new output is complete and the swap committed, though R still holds
    the old manifest. Resuming the old sweep must not keep the new output's rows (computed
    with another base config) under the old sweep's manifest."""
    old_sweep, _ = complete_run
    _, new_out = new_run
    want = mcjax.load(new_out)
    R, st = _interrupted_swap(tmp_path, complete_run, new_run, "2")
    r = _mcjax("run", old_sweep, "--out", R, "--resume", "--executor", "serial", "--quiet")
    _one_line_error(r, "sweep differs")
    # the new output's rows are not lost: in R (swap finished) or still beside it
    got = mcjax.load(R) if _manifest(R)["sweep"]["name"] == "new" else mcjax.load(st)
    pd.testing.assert_frame_equal(got, want)


def test_rule_1d_overwrite_through_a_symlinked_out(tmp_path, complete_run, new_run):
    _, src = complete_run
    new_sweep, _ = new_run
    real = _copy(src, tmp_path / "real")
    mine = _user_files(real)
    link = tmp_path / "link"
    link.symlink_to(real)
    r = _mcjax("run", new_sweep, "--out", link, "--overwrite", "--executor", "serial",
               "--quiet")
    assert r.returncode == 0, r.stderr[-2000:]  # the link's target is the output
    assert link.is_symlink() and os.readlink(link) == str(real)
    assert _keys(mcjax.load(real)) == NEW_KEYS
    _assert_user_files(real, mine)
    assert _staging_folders(tmp_path) == []


def test_rule_1e_resume_removes_only_mcjaxs_own_temp_files(tmp_path, complete_run):
    sweep, src = complete_run
    out = _copy(src, tmp_path / "out")
    (out / "notes").mkdir()
    # (a user's file inside mcjax's own folders is refused before anything moves:
    # test_r3_1c)
    theirs = {"notes/.draft.tmp": b"draft", ".mine.tmp": b"mine",
              "notes/.part-1.parquet.tmp": b"not mcjax's pattern"}
    own = ["episodes/planner=dmpc/.part-1.parquet.mcjax-abc.tmp",
           ".manifest.json.mcjax-k2j4x9.tmp"]
    for rel, data in theirs.items():
        (out / rel).write_bytes(data)
    for rel in own:
        (out / rel).write_bytes(b"half a file")
    r = _mcjax("run", sweep, "--out", out, "--resume", "--executor", "serial", "--quiet")
    assert r.returncode == 0, r.stderr[-2000:]
    assert {rel: (out / rel).read_bytes() if (out / rel).exists() else None
            for rel in theirs} == theirs
    assert [rel for rel in own if (out / rel).exists()] == []  # a killed write's leftovers
    assert _keys(mcjax.load(out)) == OLD_KEYS


@pytest.mark.parametrize("kind", ["symlink", "directory", "garbage"])
def test_rule_1f_a_lock_file_mcjax_did_not_write(tmp_path, complete_run, kind):
    sweep, src = complete_run
    out = _copy(src, tmp_path / "out")
    lock = out / ".mcjax.lock"
    lock.unlink()
    target = tmp_path / "precious.txt"
    secret = b"SECRET-CONTENT-of-the-user 1234\n"
    if kind == "symlink":
        target.write_bytes(secret)
        lock.symlink_to(target)
    elif kind == "directory":
        lock.mkdir()
        (lock / "inside.txt").write_bytes(secret)
    else:
        lock.write_bytes(random.Random(7).randbytes(4096))
    before = _tree(out)
    # a relative --out: the lines' length is mcjax's, not that of pytest's tmp_path
    r = _mcjax("run", sweep, "--out", "out", "--resume", "--executor", "serial", "--quiet",
               cwd=tmp_path)
    _one_line_error(r, ".mcjax.lock")
    assert "Traceback" not in r.stderr
    assert secret.decode().strip() not in r.stdout + r.stderr
    assert _tree(out) == before
    if kind == "symlink":
        assert lock.is_symlink() and os.readlink(lock) == str(target)
        assert target.read_bytes() == secret
    elif kind == "directory":
        assert lock.is_dir() and (lock / "inside.txt").read_bytes() == secret
    else:  # not an mcjax lock's text: refused, never taken over (docs/design.md §4.4)
        assert "did not write" in r.stderr
        assert all(c.isprintable() for c in r.stderr.strip()), r.stderr


def _leftover_staging(R: Path, new_out: Path) -> Path:
    """What an overwrite killed while building leaves beside R: its manifest and rows."""
    st = R.parent / f".{R.name}.mcjax-new"
    st.mkdir()
    shutil.copy2(new_out / "manifest.json", st / "manifest.json")
    shutil.copytree(new_out / "episodes", st / "episodes")
    return st


def test_rule_1g_a_leftover_staging_folder_with_a_users_file_is_refused(tmp_path, complete_run,
                                                                        new_run):
    _, src = complete_run
    new_sweep, new_out = new_run
    R = _copy(src, tmp_path / "R")
    st = _leftover_staging(R, new_out)
    (st / "keep.txt").write_bytes(b"the user's\n")
    before_r, before_st = _tree(R), _tree(st)
    r = _mcjax("run", new_sweep, "--out", R, "--overwrite", "--executor", "serial", "--quiet")
    _one_line_error(r, repr(str(st)))
    assert "keep.txt" in r.stderr
    assert _tree(R) == before_r and _tree(st) == before_st


def test_rule_1g_a_leftover_staging_folder_of_mcjax_own_files_is_noted_then_removed(
        tmp_path, complete_run, new_run):
    _, src = complete_run
    new_sweep, new_out = new_run
    R = _copy(src, tmp_path / "R")
    st = _leftover_staging(R, new_out)
    r = _mcjax("report", R, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert any(ln.startswith("note: ") and repr(str(st)) in ln
               for ln in r.stdout.splitlines()), r.stdout[-2000:]
    r = _mcjax("run", new_sweep, "--out", R, "--overwrite", "--executor", "serial", "--quiet")
    assert r.returncode == 0, r.stderr[-2000:]
    assert any("removed" in ln and repr(str(st)) in ln for ln in r.stderr.splitlines()), \
        r.stderr[-2000:]
    assert _keys(mcjax.load(R)) == NEW_KEYS
    assert not st.exists() and _staging_folders(tmp_path) == []


# the compiled-solver cache removes only its own entries -----------------------------------


def test_only_the_bad_entry_is_removed(cache):
    """Rebuilding a bad entry touches its two files only: files mcjax did not write, a
    foreign library and another problem's entry stay as they are, and nothing is left over
    (no temporary build folder or discarded file)."""
    other = _built(cache, "other")
    lib = _built(cache)
    cache.joinpath("notes.txt").write_text("mine\n")
    cache.joinpath("foreign.so").write_bytes(b"\x7fELF not mcjax's")
    cache.joinpath("foreign.so.sha256").write_text("also not mcjax's\n")
    kept = {p.name: (p.stat().st_ino, p.read_bytes()) for p in cache.iterdir()
            if not p.name.startswith("tiny-")}
    lib.write_bytes(lib.read_bytes()[:100])
    r = _run(cache)
    _solves(r)
    _warned(r, lib, "checksum file says")
    assert {p.name: (p.stat().st_ino, p.read_bytes()) for p in cache.iterdir()
            if not p.name.startswith("tiny-")} == kept
    assert sorted(p.name for p in cache.iterdir()) == sorted(
        [*kept, lib.name, lib.name + ".sha256"])
    _verifies(lib)
    _verifies(other)


def test_discarding_keeps_a_good_entry_renamed_in_meanwhile(tmp_path):
    """Between a process finding an entry bad and removing it, another process may rename a
    good build over it: that one stays."""
    path = tmp_path / "x.so"
    path.write_bytes(b"bad")
    bad = path.stat()
    fresh = tmp_path / ".build-x.so"
    fresh.write_bytes(b"good")
    os.replace(fresh, path)  # the other process's rename
    codegen._discard(path, bad)
    assert path.read_bytes() == b"good"
    assert [p.name for p in tmp_path.iterdir()] == ["x.so"]
    codegen._discard(path, path.stat())  # still the file that failed: removed
    assert not list(tmp_path.iterdir())
    codegen._discard(path, bad)  # already gone: nothing happens


# ===== Rule 2: Every byte read back is verified


# episode rows and traces ------------------------------------------------------------------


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


def _part(out: Path, planner="dmpc", dataset="episodes") -> Path:
    parts = sorted((out / dataset / f"planner={planner}").glob("part-*.parquet"))
    assert len(parts) == 1, parts
    return parts[0]


def _no_timing(df: pd.DataFrame) -> pd.DataFrame:
    """Without the wall-time columns (rows: ``*_ms_*``; traces: ``t_*_ms``), the only ones a
    recomputation changes."""
    return df[[c for c in df.columns if "_ms_" not in c and not c.endswith("_ms")]]


def test_rule_2a_a_flipped_bit_at_any_offset_of_a_part_is_detected(tmp_path, complete_run):
    _, src = complete_run
    out = _copy(src, tmp_path / "out")
    want = mcjax.load(out)
    part = _part(out)
    data = part.read_bytes()
    silent, wrong = [], []
    fd = os.open(part, os.O_RDWR)
    try:
        for off in range(len(data)):
            os.pwrite(fd, bytes([data[off] ^ (1 << off % 8)]), off)
            try:
                mcjax.load(out)
                silent.append(off)
            except Exception as e:  # noqa: BLE001 - which one is checked below
                cls = getattr(mcjax.io, "CorruptFile", None)
                if cls is None or not isinstance(e, cls) or str(part) not in str(e):
                    wrong.append((off, f"{type(e).__name__}: {e}"[:200]))
            finally:
                os.pwrite(fd, data[off:off + 1], off)
    finally:
        os.close(fd)
    assert not silent, f"{len(silent)} of {len(data)} offsets read silently (e.g. {silent[:5]})"
    assert not wrong, f"{len(wrong)} of {len(data)} offsets: {wrong[:3]}"
    pd.testing.assert_frame_equal(mcjax.load(out), want)  # restored


def _silent_flip(part: Path) -> tuple[int, bytes]:
    """An offset and flipped bytes that a reader without checksums reads as other values in
    a column other than the keys and the wall times (found with pyarrow, not mcjax)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    data = part.read_bytes()
    want = pq.read_table(pa.BufferReader(data)).to_pandas()
    cols = [c for c in want.columns if "_ms_" not in c and c not in KEY]
    for off in range(4, len(data) - 8):
        flipped = bytearray(data)
        flipped[off] ^= 0x01
        try:
            got = pq.read_table(pa.BufferReader(bytes(flipped))).to_pandas()
        except Exception:  # noqa: BLE001 - a reader would notice this one
            continue
        same_keys = got[["point", "episode"]].equals(want[["point", "episode"]])
        if list(got.columns) == list(want.columns) and same_keys and not got[cols].equals(
                want[cols]):
            return off, bytes(flipped)
    pytest.fail(f"no silently readable flip in {part}")


def test_rule_2b_resume_after_a_flipped_bit_keeps_no_invented_row(tmp_path, complete_run):
    sweep, src = complete_run
    out = _copy(src, tmp_path / "out")
    want = mcjax.load(out)
    part = _part(out)
    off, flipped = _silent_flip(part)
    part.write_bytes(flipped)
    r = _mcjax("run", sweep, "--out", out, "--resume", "--executor", "serial", "--quiet")
    assert r.returncode == 0, r.stderr[-2000:]
    set_aside = out / "quarantine" / "episodes" / "planner=dmpc" / part.name
    assert set_aside.is_file() and set_aside.read_bytes() == flipped, f"offset {off}"
    got = mcjax.load(out)
    assert len(got) == 1 * 2 * 2  # points x planners x episodes
    pd.testing.assert_frame_equal(_no_timing(got), _no_timing(want))


def test_rule_2c_a_truncated_trace_part_is_named_then_recomputed(tmp_path):
    sweep = _sweep(tmp_path, 2, planners='["dmpc", "proposed"]')
    out = tmp_path / "out"
    r = _mcjax("run", sweep, "--out", out, "--traces", "--executor", "serial", "--quiet")
    assert r.returncode == 0, r.stderr[-2000:]
    want = mcjax.load_traces(out)
    part = _part(out, "dmpc", "steps")
    data = part.read_bytes()
    part.write_bytes(data[: len(data) // 2])
    with pytest.raises(OutputError) as e:
        mcjax.load_traces(out)
    assert str(part) in str(e.value)
    r = _mcjax("run", sweep, "--out", out, "--resume", "--traces", "--executor", "serial",
               "--quiet")
    assert r.returncode == 0, r.stderr[-2000:]
    got = mcjax.load_traces(out)
    assert _keys(got) == _expected(1, ["dmpc", "proposed"], 2)
    pd.testing.assert_frame_equal(_no_timing(got), _no_timing(want))


def test_rule_2d_rows_outside_the_sweep_are_set_aside_not_kept(tmp_path, complete_run):
    sweep, src = complete_run
    out = _copy(src, tmp_path / "out")
    want = mcjax.load(out)
    extra = want[want["planner"] == "dmpc"].assign(point=7).drop(columns=["planner"])
    extra = extra.reset_index(drop=True)
    mcjax.io._write_parquet(extra, out / "episodes" / "planner=dmpc" / "part-0000000099.parquet",
                            {})
    r = _mcjax("run", sweep, "--out", out, "--resume", "--executor", "serial", "--quiet")
    assert r.returncode == 0, r.stderr[-2000:]
    got = mcjax.load(out)
    pd.testing.assert_frame_equal(got, want)  # only the sweep's rows, as they were
    q = sorted((out / "quarantine").rglob("*.parquet"))
    assert q, "the rows outside the sweep were dropped, not set aside"
    kept = pd.concat([pd.read_parquet(p) for p in q], ignore_index=True)
    kept = kept[kept["point"] == 7].sort_values("episode").reset_index(drop=True)
    pd.testing.assert_frame_equal(kept[list(extra.columns)], extra)


# the compiled-solver cache verifies each library before loading it: a truncated, corrupted
# or unverifiable (older-format) ``.so`` is named in a warning, removed and rebuilt, never
# loaded -----------------------------------------------------------------------------------


def test_a_truncated_library_is_rebuilt_not_loaded(cache):
    lib = _built(cache)
    data = lib.read_bytes()
    lib.write_bytes(data[: len(data) // 2])  # in place: this process never loaded it
    r = _run(cache)
    _solves(r)  # no bus error: the truncated file was never loaded
    _warned(r, lib, r"is \d+ bytes, its checksum file says \d+")
    assert lib.stat().st_size == len(data)
    _verifies(lib)


def test_a_flipped_byte_is_rebuilt(cache):
    lib = _built(cache)
    data = bytearray(lib.read_bytes())
    data[len(data) // 2] ^= 0xFF
    lib.write_bytes(data)
    r = _run(cache)
    _solves(r)
    _warned(r, lib, "fails its checksum")
    _verifies(lib)


def test_a_library_without_sidecar_is_rebuilt(cache):
    """An entry of the older format (a .so with no sidecar) is unverified: rebuilt."""
    lib = _built(cache)
    data = lib.read_bytes()
    lib.write_bytes(data + b"\0" * 16)  # still loads (trailing bytes), but is not mcjax's
    lib.with_name(lib.name + ".sha256").unlink(missing_ok=True)
    r = _run(cache)
    _solves(r)
    _warned(r, lib, "no checksum file")
    # rebuilt, not adopted: the trailing bytes are gone (an inode number can be reused, so
    # comparing inodes proves nothing)
    assert lib.stat().st_size == len(data)
    _verifies(lib)


def test_a_garbled_sidecar_is_rebuilt(cache):
    lib = _built(cache)
    lib.with_name(lib.name + ".sha256").write_text("not a checksum\n")
    r = _run(cache)
    _solves(r)
    _warned(r, lib, "garbled checksum file")
    _verifies(lib)


def test_a_good_entry_is_loaded_as_it_is(cache):
    lib = _built(cache)
    _verifies(lib)
    before = {p.name: p.stat().st_mtime_ns for p in cache.iterdir()}
    r = _run(cache)
    _solves(r)
    assert "WARNING" not in r.stderr, r.stderr
    assert {p.name: p.stat().st_mtime_ns for p in cache.iterdir()} == before


def _tiny(name: str = "tiny"):
    import casadi as ca

    x, p = ca.SX.sym("x", 2), ca.SX.sym("p", 1)
    nlp = {"x": x, "p": p, "f": (x[0] - p) ** 2 + (x[1] - 1) ** 2, "g": x[0] + x[1]}
    return nlp, {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes"}


def test_the_sidecar_is_in_place_before_the_library_and_cwd_is_untouched(cache, monkeypatch,
                                                                        caplog):
    """A build renames its sidecar into place first (a library is never there without its
    checksum), and never changes the process's working directory."""
    monkeypatch.setenv("MCJAX_CACHE_DIR", str(cache.parent))
    monkeypatch.setenv("MCJAX_CODEGEN", "1")

    def no_chdir(path):
        raise AssertionError(f"os.chdir({path!r})")

    renamed = []
    replace = os.replace

    def spy(src, dst):
        renamed.append(Path(dst).name)
        replace(src, dst)

    monkeypatch.setattr(os, "chdir", no_chdir)
    monkeypatch.setattr(os, "replace", spy)
    nlp, opts = _tiny()
    s = codegen.compiled_nlpsol("tiny", "ipopt", nlp, opts, {})
    assert "interpreting" not in caplog.text
    (lib,) = cache.glob("tiny-*.so")
    assert renamed == [lib.name + ".sha256", lib.name]
    _verifies(lib)
    r = s(x0=[0, 0], p=2.0, lbg=-float("inf"), ubg=1)
    assert r["x"].full().ravel() == pytest.approx([1.0, 0.0], abs=1e-6)


def test_the_generated_c_file_is_generate_dependencies_one(tmp_path, monkeypatch):
    """The C file generated without changing directory is the one CasADi's
    generate_dependencies writes into the working directory."""
    import casadi as ca

    nlp, opts = _tiny()
    solver = ca.nlpsol("tiny", "ipopt", nlp, opts)
    (tmp_path / "build").mkdir()
    c = codegen._generate(solver, "tiny", tmp_path / "build")
    assert c == tmp_path / "build" / "tiny.c"
    monkeypatch.chdir(tmp_path)
    solver.generate_dependencies("tiny.c", {"with_header": False})
    assert c.read_bytes() == (tmp_path / "tiny.c").read_bytes()


# ===== Rule 3: A run is complete only when every expected row is there and was computed
# by the recorded inputs


# inputs -----------------------------------------------------------------------------------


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


# seeds ------------------------------------------------------------------------------------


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


# output options, dependency versions ------------------------------------------------------


def test_rule_3a_resume_with_traces_after_a_run_without(tmp_path, complete_run):
    sweep, src = complete_run
    out = _copy(src, tmp_path / "out")
    before = _tree(out)
    r = _mcjax("run", sweep, "--out", out, "--resume", "--traces", "--executor", "serial",
               "--quiet")
    _one_line_error(r, "--traces")
    assert _tree(out) == before


def test_rule_3b_resume_with_another_dependency_version(tmp_path, complete_run):
    sweep, src = complete_run
    out = _copy(src, tmp_path / "out")
    m = _manifest(out)
    assert m["numpy"]
    m["numpy"] = "0.0.1.other"  # as an older mcjax of these versions wrote it (sealed)
    (out / "manifest.json").write_text(json.dumps(mcjax.io.sealed(m), indent=2))
    before = _tree(out)
    r = _mcjax("run", sweep, "--out", out, "--resume", "--executor", "serial", "--quiet")
    _one_line_error(r, "numpy")
    assert _tree(out) == before  # the manifest too


# dying workers, a worker running other code -----------------------------------------------


def _dying(monkeypatch, which):
    """Make the worker of every task ``which(task)`` selects SIGKILL itself."""
    import mcjax.study

    orig = mcjax.study._tasks

    def tasks(*args, **kwargs):
        for t in orig(*args, **kwargs):
            yield dataclasses.replace(t, die=True) if which(t) else t

    monkeypatch.setattr(mcjax.study, "_tasks", tasks)


def _incomplete(run) -> str:
    """``run()`` must raise mcjax.study.IncompleteRun (looked up after the run: an older
    mcjax without it fails here, not at collection); its message."""
    import mcjax.study

    try:
        run()
    except Exception as e:  # noqa: BLE001 - its class is checked
        cls = getattr(mcjax.study, "IncompleteRun", None)
        assert cls is not None and isinstance(e, cls), f"{type(e).__name__}: {e}"
        assert isinstance(e, OutputError)
        return str(e)
    pytest.fail("the run ended as if complete")


def test_rule_3c_all_workers_dying_is_no_complete_run(tmp_path, monkeypatch):
    from mcjax.study import run_study
    from mcjax.sweep import load_sweep

    _dying(monkeypatch, lambda t: True)
    out = tmp_path / "out"
    sweep = load_sweep(_sweep(tmp_path, 1))
    _incomplete(lambda: run_study(sweep, out, executor="process", workers=1, quiet=True))
    if (out / "manifest.json").exists():
        assert _manifest(out)["status"] != "complete"
    assert not list(out.glob("episodes/*/part-*.parquet"))  # no row at all


def test_rule_3c_one_worker_death_is_an_incomplete_run_that_resume_completes(tmp_path,
                                                                            monkeypatch):
    from mcjax.study import run_study
    from mcjax.sweep import load_sweep

    _dying(monkeypatch, lambda t: t.episode == 1)
    out = tmp_path / "out"
    path = _sweep(tmp_path, 3)
    msg = _incomplete(lambda: run_study(load_sweep(path), out, executor="process", workers=1,
                                        quiet=True))
    assert "1 of 3" in msg, msg
    m = _manifest(out)
    assert m["status"] == "incomplete"
    infra = m["infrastructure_failures"]
    assert len(infra) == 1 and "episode 1" in infra[0] and "died" in infra[0], infra
    df = mcjax.load(out)
    assert _keys(df) == {(0, "dmpc", 0), (0, "dmpc", 2)}  # no row for the lost episode
    assert not df["failed"].any(), df[["episode", "error"]]  # no planner failure either
    r = _mcjax("report", out, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    note = r.stdout.splitlines()[0]
    assert note.startswith("note: ") and "infrastructure" in note and "episode 1" in note, note
    monkeypatch.undo()
    df = run_study(load_sweep(path), out, executor="serial", resume=True, quiet=True)
    assert _keys(df) == _expected(1, ["dmpc"], 3) and _keys(mcjax.load(out)) == _keys(df)
    assert _manifest(out)["status"] == "complete"


def test_rule_3c_a_worker_death_noticed_while_a_result_is_handled(tmp_path):
    """The pool learns of the death between two results (the main process busy with the
    first one, e.g. writing a part): the next submission meets a broken pool. The outcome
    must be the same as for a death noticed while waiting: the others' rows, and the lost
    episode an infrastructure failure."""
    import multiprocessing

    from mcjax.config import Config, config_hash, to_dict
    from mcjax.executors import ProcessExecutor
    from mcjax.traffic.phase import episode_slice, traffic_batch

    cfg = Config().replace(**{"scenario.steps": 4})
    from mcjax.contracts import Task

    tr = episode_slice(traffic_batch(cfg, [0], ["zero"]), 0)
    tasks = [Task(planner="dmpc", cfg_key=config_hash(cfg), cfg=to_dict(cfg), traffic=tr,
                  point=0, episode=i, die=(i == 1)) for i in range(3)]
    got = []
    ex = ProcessExecutor(1)

    def on_result(res):
        got.append(res)
        if len(got) == 1:  # episode 1's worker dies meanwhile: wait until the pool knows
            _wait_until(lambda: not multiprocessing.active_children()
                        and getattr(ex._pool, "_broken", True), 120,
                        "the pool to notice its dead worker")

    try:
        ex.run(tasks, on_result)
    finally:
        ex.close(kill=True)
    rows = sorted(r.episode for r in got if r.row is not None)
    lost = [r for r in got if r.infra is not None]
    assert rows == [0, 2] and not any(r.row["failed"] for r in got if r.row), got
    assert len(lost) == 1 and lost[0].episode == 1 and "died" in lost[0].infra


def test_rule_3d_a_worker_running_other_code_contributes_no_row(tmp_path):
    pytest.importorskip("distributed")
    from dask.distributed import Client, LocalCluster

    from mcjax.study import run_study
    from mcjax.sweep import load_sweep

    out = tmp_path / "out"
    sweep = load_sweep(_sweep(tmp_path, 2))
    cluster = LocalCluster(n_workers=1, processes=True, threads_per_worker=1,
                           dashboard_address=None)
    try:
        with Client(cluster) as client:
            client.run(lambda: setattr(__import__("mcjax.executors").executors,
                                       "worker_fingerprint", lambda: "other"))
            fps = client.run(lambda: __import__("mcjax.executors").executors
                             .worker_fingerprint())
            assert list(fps.values()) == ["other"], fps
        _incomplete(lambda: run_study(sweep, out, executor="dask",
                                      scheduler=cluster.scheduler_address, quiet=True))
    finally:
        cluster.close()
    if (out / "manifest.json").exists():
        assert _manifest(out)["status"] != "complete"
    assert not list(out.glob("episodes/*/part-*.parquet"))  # none of its rows


# ===== Rule 4: User code cannot corrupt the dataset


# a user metric's name is refused at load when it is a column already ----------------------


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


# columns returned at run time -------------------------------------------------------------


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


# planner names are safe path components ---------------------------------------------------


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


# ===== Rule 5: Every failure is one line that says what to do


# episode indices --------------------------------------------------------------------------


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


# absurd values, time limits ---------------------------------------------------------------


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


# bad fields, distribution files and sweeps ------------------------------------------------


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


# bad files, unwritable targets, an unreachable scheduler ----------------------------------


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


# reports of unfinished runs ---------------------------------------------------------------


def test_11_report_says_when_a_run_is_unfinished(tmp_path, complete_run):
    _, src = complete_run
    out = _copy(src, tmp_path / "out")
    m = json.loads((out / "manifest.json").read_text())
    m["status"] = "interrupted"  # as mcjax writes it (sealed: an edit by hand is refused)
    (out / "manifest.json").write_text(json.dumps(mcjax.io.sealed(m)))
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


# a full disk, a manifest of the wrong types, report before the first row, resume of nothing,
# a killed Dask scheduler ------------------------------------------------------------------


def _mcjax_with_limit(limit: str, n: int, *args, env=None, timeout=300):
    """The command line with the resource limit ``limit`` (``RLIMIT_FSIZE``: ulimit -f,
    ``RLIMIT_AS``: ulimit -v) at ``n`` bytes, and SIGXFSZ ignored (a write past the file-size
    limit fails with EFBIG, as on a full disk). Set by a small launcher that then execs the
    command line, rather than by preexec_fn: this test process runs JAX's threads, and
    preexec_fn forks it (CPython warns of a likely deadlock); both settings survive exec."""
    launcher = ("import os, resource, signal, sys; "
                "signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
                f"resource.setrlimit(resource.{limit}, ({n}, {n})); "
                "os.execv(sys.executable, [sys.executable, '-m', 'mcjax.cli', *sys.argv[1:]])")
    return subprocess.run([sys.executable, "-c", launcher, *map(str, args)],
                          capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, **(env or {})})


def _mcjax_with_file_size_limit(n: int, *args, env=None):
    return _mcjax_with_limit("RLIMIT_FSIZE", n, *args, env=env)


# no compiled-solver cache, no byte code: the run writes into --out only
ONLY_OUT = {"MCJAX_CACHE_DIR": "off", "MCJAX_CODEGEN": "0", "PYTHONDONTWRITEBYTECODE": "1"}


@pytest.mark.parametrize("what", ["manifest", "part"])
def test_rule_5a_a_full_disk_is_one_line(tmp_path, complete_run, what):
    """A file-size limit between the sizes of the files the run writes: below the manifest's
    (nothing can be written), or between the manifest's and the first part's."""
    sweep, src = complete_run
    manifest = (src / "manifest.json").stat().st_size
    part = min(p.stat().st_size for p in src.glob("episodes/*/part-*.parquet"))
    assert 2 * manifest < part
    n = manifest // 2 if what == "manifest" else (manifest + part) // 2
    out = tmp_path / "out"
    r = _mcjax_with_file_size_limit(n, "run", sweep, "--out", out, "--executor", "serial",
                                    "--quiet", env={"MCJAX_CACHE_DIR": "off",
                                                    "MCJAX_CODEGEN": "0",
                                                    "PYTHONDONTWRITEBYTECODE": "1"})
    _one_line_error(r, "--out")
    assert "Traceback" not in r.stderr
    if (out / "manifest.json").exists():
        assert _manifest(out)["status"] != "running"


@pytest.mark.parametrize("field,value", [("counts", "x"), ("sweep", 3)])
def test_rule_5b_a_manifest_with_wrong_types_is_one_line(tmp_path, complete_run, field, value):
    sweep, src = complete_run
    out = _copy(src, tmp_path / "out")
    m = _manifest(out)
    m[field] = value
    (out / "manifest.json").write_text(json.dumps(m, indent=2))
    before = _tree(out)
    for args in (("report", out), ("run", sweep, "--out", out, "--resume", "--executor",
                                   "serial", "--quiet")):
        r = _mcjax(*args, timeout=120)
        _one_line_error(r, f"{field} = ")
        assert "restore manifest.json" in r.stderr or "another --out" in r.stderr, r.stderr
    assert _tree(out) == before


def test_rule_5c_report_before_the_first_row(tmp_path, complete_run):
    _, src = complete_run
    out = tmp_path / "out"
    out.mkdir()
    m = _manifest(src)
    m.update(status="running", counts={"total": 4, "done_before": 0})
    (out / "manifest.json").write_text(json.dumps(mcjax.io.sealed(m), indent=2))
    r = _mcjax("report", out, timeout=120)
    _one_line_error(r, "no episode rows yet")
    assert "--resume" in r.stderr


@pytest.mark.parametrize("kind", ["missing", "empty"])
def test_rule_5d_resume_of_nothing(tmp_path, kind):
    out = tmp_path / "out"
    if kind == "empty":
        out.mkdir()
    r = _mcjax("run", _sweep(tmp_path, 1), "--out", out, "--resume", "--executor", "serial",
               "--quiet")
    _one_line_error(r, "nothing to resume")
    if kind == "missing":
        assert not out.exists()
    else:
        assert list(out.iterdir()) == []


def _stop(p: subprocess.Popen) -> None:
    if p.poll() is None:
        p.terminate()
        try:
            p.wait(timeout=30)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def test_rule_5e_a_killed_dask_scheduler_is_one_line(tmp_path):
    pytest.importorskip("distributed")
    dask = Path(sys.executable).with_name("dask")
    if not dask.exists():
        pytest.skip("no dask command line")
    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
    sched = subprocess.Popen([str(dask), "scheduler", "--host", "127.0.0.1", "--port",
                              str(port), "--no-dashboard"], **quiet)
    worker = None
    run = None
    try:
        worker = subprocess.Popen([str(dask), "worker", addr, "--nworkers", "1", "--nthreads",
                                   "1", "--no-dashboard", "--death-timeout", "60"], **quiet)
        out = tmp_path / "out"
        run = _popen("run", _sweep(tmp_path, 2000), "--out", out, "--scheduler", addr,
                     "--quiet")
        _wait_until(lambda: run.poll() is not None
                    or list(out.glob("episodes/planner=*/part-*.parquet")), 240,
                    "a first part file")
        assert run.poll() is None, run.communicate()[1][-2000:]
        sched.kill()
        sched.wait()
        _, err = run.communicate(timeout=120)
        assert run.returncode != 0
        lines = err.strip().splitlines()
        assert "Traceback" not in err, err[-3000:]
        assert len(lines) == 1 and lines[0].startswith("mcjax: error: "), err[-3000:]
        assert "--resume" in lines[0]
        assert _manifest(out)["status"] == "interrupted" and len(mcjax.load(out)) > 0
    finally:
        for p in (run, worker, sched):
            if p is not None:
                _stop(p)


# an empty sweep file ----------------------------------------------------------------------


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


# repeated grid values, repeated zip combinations ------------------------------------------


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


# a metric module beside the sweep file ----------------------------------------------------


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


# ===== Rule 6: The tests pass on a busy machine
# Signals reach mcjax and its workers; the tests wait for mcjax's signal handlers and for
# process deaths with deadlines, never a fixed delay.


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


# the resume after the signal is the same code either way: checked once, after SIGTERM
@pytest.mark.parametrize("sig,rc,resume", [(signal.SIGTERM, 143, True),
                                           (signal.SIGINT, 130, False)])
def test_7_a_signal_to_the_main_process_stops_its_workers(tmp_path, sig, rc, resume):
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
    if not resume:
        return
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


# ===== Round 3: the same rules through every door. The sections follow docs/design.md §4.4's
# mechanisms; each case is one a hostile user found on an earlier main.


# ===== Round 3, rule 1: never write through a name mcjax did not create


def _refused_untouched(r, out: Path, before: dict[str, bytes], needle: str) -> None:
    """One line naming ``needle``, no traceback, and ``out`` byte for byte as it was."""
    _one_line_error(r, needle)
    assert "Traceback" not in r.stderr
    assert _tree(out) == before


@pytest.mark.parametrize("how", ["run", "resume", "overwrite"])
def test_r3_1a_a_hard_linked_lock_file_is_never_written(tmp_path, complete_run, new_run, how):
    """A user's file hard-linked into the output as its lock: a second name of the user's
    file, not a link to follow; opening it for writing truncated the user's bytes."""
    sweep, src = complete_run
    theirs = tmp_path / "thesis.tex"
    data = b"\\documentclass{article} % months of work\n" * 50
    theirs.write_bytes(data)
    if how == "run":
        out = tmp_path / "out"
        out.mkdir()
    else:
        out = _copy(src, tmp_path / "out")
        (out / ".mcjax.lock").unlink()
    os.link(theirs, out / ".mcjax.lock")
    before = _tree(out)
    flags = {"run": [], "resume": ["--resume"], "overwrite": ["--overwrite"]}[how]
    r = _mcjax("run", new_run[0] if how == "overwrite" else sweep, "--out", out, *flags,
               "--executor", "serial", "--quiet")
    _refused_untouched(r, out, before, "hard link")
    assert ".mcjax.lock" in r.stderr
    assert theirs.read_bytes() == data and os.stat(theirs).st_nlink == 2


def _estimate_args(sweep: Path, out: Path, *flags) -> list:
    return ["estimate", sweep, "--out", out, *flags, "--executor", "serial", "--quiet"]


ESTIMATE_TABLE = ('[estimate]\nevent = "min_box_sv0 < 5.0"\nmethod = "design"\nper_level = 50\n'
                  'batch = 50\nbudget = 100\nmax_levels = 1\nrel_error = 0.5\n')


@pytest.fixture(scope="module")
def complete_estimate(tmp_path_factory):
    """A finished tiny estimate (100 episodes of dmpc, 4 steps), with its figure."""
    d = tmp_path_factory.mktemp("estimate")
    sweep = _sweep(d, 2, name="e", extra=ESTIMATE_TABLE)
    r = _mcjax(*_estimate_args(sweep, d / "out"))
    assert r.returncode == 0, r.stderr[-2000:]
    assert (d / "out" / "estimate.png").is_file()
    return sweep, d / "out"


@pytest.mark.parametrize("figure", ["estimate.png", "summary.png"])
def test_r3_1b_a_users_figure_in_an_output_is_never_written_over(tmp_path, complete_run,
                                                                 complete_estimate, figure):
    """A name in mcjax's list that the folder's manifest does not record is the user's:
    their estimate.png in a plain run's folder (mcjax estimate --overwrite), their
    summary.png in an estimate's folder (mcjax run --overwrite)."""
    if figure == "estimate.png":
        sweep, src = complete_estimate[0], complete_run[1]
        args = _estimate_args
    else:
        sweep, src = complete_run[0], complete_estimate[1]
        args = lambda s, o, *f: ["run", s, "--out", o, *f, "--executor", "serial",  # noqa: E731
                                 "--quiet"]
    out = _copy(src, tmp_path / "out")
    (out / figure).write_bytes(b"\x89PNG my own figure")
    before = _tree(out)
    r = _mcjax(*args(sweep, out, "--overwrite"))
    _refused_untouched(r, out, before, repr(figure))
    assert _staging_folders(tmp_path) == []


def test_r3_1b_a_users_figure_not_written_by_the_run_stays_where_it_is(tmp_path,
                                                                       complete_run, new_run):
    """A user's estimate.png in a plain run's folder is no name the run writes: an
    overwrite by another run keeps it, byte for byte."""
    _, src = complete_run
    out = _copy(src, tmp_path / "out")
    (out / "estimate.png").write_bytes(b"\x89PNG my own figure")
    r = _mcjax("run", new_run[0], "--out", out, "--overwrite", "--executor", "serial",
               "--quiet")
    assert r.returncode == 0, r.stderr[-2000:]
    assert (out / "estimate.png").read_bytes() == b"\x89PNG my own figure"
    assert _keys(mcjax.load(out)) == NEW_KEYS and (out / "summary.png").is_file()


@pytest.mark.parametrize("how", ["resume", "overwrite"])
def test_r3_1b_a_users_file_in_place_of_the_runs_own_figure_is_never_written_over(
        tmp_path, complete_run, new_run, how):
    """Found by tests/test_output_property.py: the user put their own summary.png in place
    of the run's (a name its manifest records); --resume drew the figure over it and
    --overwrite removed it. A figure is mcjax's only if it is the file the manifest records
    (its digest)."""
    sweep = complete_run[0] if how == "resume" else new_run[0]
    out = _copy(complete_run[1], tmp_path / "out")
    (out / "summary.png").write_bytes(b"\x89PNG my own figure")
    before = _tree(out)
    r = _mcjax("run", sweep, "--out", out, f"--{how}", "--executor", "serial", "--quiet")
    _refused_untouched(r, out, before, "'summary.png' is not the figure mcjax wrote")
    assert _staging_folders(tmp_path) == []


def test_r3_1b_a_users_file_in_place_of_the_estimates_own_figure_is_never_written_over(
        tmp_path, complete_estimate):
    """The same for an estimate: its figure is drawn into the output before the manifest
    completes (it was drawn by the command afterwards, so its digest was never recorded and
    --overwrite removed a user's file put in its place)."""
    sweep, done = complete_estimate
    from mcjax.io import read_manifest

    assert set(read_manifest(done)["figures"]) == {"estimate.png"}
    out = _copy(done, tmp_path / "out")
    (out / "estimate.png").write_bytes(b"\x89PNG my own figure")
    before = _tree(out)
    r = _mcjax(*_estimate_args(sweep, out, "--overwrite"))
    _refused_untouched(r, out, before, "'estimate.png' is not the figure mcjax wrote")
    assert _staging_folders(tmp_path) == []


@pytest.mark.parametrize("how, where", [("overwrite", "episodes/README.txt"),
                                        ("resume", "episodes/planner=dmpc/notes.txt"),
                                        ("overwrite", "quarantine/notes.txt")])
def test_r3_1c_a_users_file_inside_an_mcjax_folder_is_refused_before_anything_moves(
        tmp_path, complete_run, new_run, where, how):
    sweep = complete_run[0] if how == "resume" else new_run[0]
    out = _copy(complete_run[1], tmp_path / "out")
    (out / where).parent.mkdir(exist_ok=True)
    (out / where).write_bytes(b"the user's own notes\n")
    before = _tree(out)
    r = _mcjax("run", sweep, "--out", out, f"--{how}", "--executor", "serial", "--quiet")
    _refused_untouched(r, out, before, where.rsplit("/", 1)[-1])
    assert "not written by mcjax" in r.stderr
    assert _staging_folders(tmp_path) == []


def test_r3_1c_a_nested_output_under_an_unrecorded_name_is_never_moved(tmp_path, complete_run,
                                                                       new_run):
    """OUT/steps/ holding another output, in a run without traces (which records no
    steps/): the user's. An overwrite without traces leaves it alone; one with traces
    would write it: refused before anything moves."""
    _, src = complete_run
    out = _copy(src, tmp_path / "out")
    _copy(new_run[1], out / "steps")
    before = _tree(out)
    r = _mcjax("run", new_run[0], "--out", out, "--overwrite", "--traces", "--executor",
               "serial", "--quiet")
    _refused_untouched(r, out, before, "'steps'")
    nested = _tree(out / "steps")
    r = _mcjax("run", new_run[0], "--out", out, "--overwrite", "--executor", "serial",
               "--quiet")
    assert r.returncode == 0, r.stderr[-2000:]
    assert _tree(out / "steps") == nested and _keys(mcjax.load(out)) == NEW_KEYS


@pytest.mark.parametrize("how, link", [("overwrite", "episodes"),
                                       ("resume", "episodes/planner=dmpc"),
                                       ("overwrite", "episodes/planner=dmpc"),
                                       ("resume", "episodes/planner=dmpc/part")])
def test_r3_1d_a_link_in_an_output_is_refused_before_anything_moves(tmp_path, complete_run,
                                                                    new_run, link, how):
    """A link where mcjax keeps its data (the dataset, a planner folder, a part) points at a
    user's folder or file: a resume moved the user's file into quarantine, an overwrite
    deleted it, or stopped with the old manifest and figure gone."""
    sweep = complete_run[0] if how == "resume" else new_run[0]
    out = _copy(complete_run[1], tmp_path / "out")
    user = tmp_path / "user"
    if link == "episodes/planner=dmpc/part":
        part = _part(out)
        user.mkdir()
        shutil.move(part, user / part.name)
        (out / link).parent.joinpath(part.name).symlink_to(user / part.name)
        (user / "notes.txt").write_bytes(b"mine\n")
    else:
        shutil.move(out / link, user)
        (user / "part-0000000001.parquet").write_bytes(b"the user's, by that name\n")
        (out / link).symlink_to(user)
    before, theirs = _tree(out), _tree(user)
    r = _mcjax("run", sweep, "--out", out, f"--{how}", "--executor", "serial", "--quiet")
    _refused_untouched(r, out, before, "symbolic link")
    assert _tree(user) == theirs
    assert _staging_folders(tmp_path) == []


def test_r3_1e_an_out_whose_staging_name_would_be_too_long(tmp_path, complete_run, new_run):
    """An --out name of 250 bytes: ``.NAME.mcjax-new`` would not fit in a file name; the
    staging folder takes a fixed-length name instead."""
    out = _copy(complete_run[1], tmp_path / ("o" * 250))
    r = _mcjax("run", new_run[0], "--out", out, "--overwrite", "--executor", "serial",
               "--quiet")
    assert r.returncode == 0, r.stderr[-2000:]
    assert _keys(mcjax.load(out)) == NEW_KEYS
    assert sorted(p.name for p in tmp_path.iterdir()) == [out.name]


def test_r3_1e_an_out_name_too_long_itself_is_one_line(tmp_path):
    out = tmp_path / ("o" * 300)
    r = _mcjax("run", _sweep(tmp_path, 1), "--out", out, "--executor", "serial", "--quiet")
    _one_line_error(r, "longer than the file system allows")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.toml"]


# ===== Round 3, rule 2: every part carries its run's identity, and the manifest is verified


def _reseal_part(part: Path, df: pd.DataFrame) -> None:
    """Write ``df`` as ``part`` with the part's own parquet metadata, and a checksum file
    recomputed by hand (sha256 and size): a change a checksum alone cannot notice."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    meta = pq.read_schema(part).metadata
    table = pa.Table.from_pandas(df, preserve_index=False).replace_schema_metadata(meta)
    pq.write_table(table, part)
    data = part.read_bytes()
    part.with_name(f".{part.name}.sha256").write_text(
        f"{hashlib.sha256(data).hexdigest()} {len(data)}\n")


@pytest.fixture(scope="module")
def other_seed_run(tmp_path_factory):
    """complete_run's sweep with seed 4: parts with valid checksums, of another run."""
    d = tmp_path_factory.mktemp("seed4")
    sweep = _sweep(d, 2, planners='["dmpc", "proposed"]')
    sweep.write_text(sweep.read_text().replace("seed = 3", "seed = 4"))
    r = _mcjax("run", sweep, "--out", d / "out", "--executor", "serial", "--quiet")
    assert r.returncode == 0, r.stderr[-2000:]
    return d / "out"


def test_r3_2a_a_part_of_another_run_is_refused_by_report_and_recomputed_by_resume(
        tmp_path, complete_run, other_seed_run):
    sweep, src = complete_run
    out = _copy(src, tmp_path / "out")
    want = mcjax.load(out)
    part = _part(out)
    theirs = _part(other_seed_run)
    shutil.copy2(theirs, part)  # the part and its own, valid checksum file
    shutil.copy2(theirs.with_name(f".{theirs.name}.sha256"), part.with_name(f".{part.name}.sha256"))
    r = _mcjax("report", out, timeout=120)
    _one_line_error(r, part.name)
    assert "another output" in r.stderr and r.stdout == ""
    with pytest.raises(OutputError, match="another output"):
        mcjax.load(out)
    r = _mcjax("run", sweep, "--out", out, "--resume", "--executor", "serial", "--quiet")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "another output" in r.stderr and "recomputed" in r.stderr
    got = mcjax.load(out)
    pd.testing.assert_frame_equal(_no_timing(got), _no_timing(want))  # seed 3's rows
    assert (out / "quarantine" / "episodes" / "planner=dmpc" / part.name).read_bytes() == \
        theirs.read_bytes()


@pytest.mark.parametrize("change", ["delete", "duplicate"])
def test_r3_2b_rows_deleted_or_duplicated_behind_the_checksum_are_refused(
        tmp_path, complete_run, change):
    _, src = complete_run
    out = _copy(src, tmp_path / "out")
    part = _part(out)
    df = pd.read_parquet(part)
    df = df.iloc[:1] if change == "delete" else pd.concat([df, df.iloc[:1]], ignore_index=True)
    _reseal_part(part, df)
    r = _mcjax("report", out, timeout=120)
    _one_line_error(r, "have no row" if change == "delete" else "appear twice")
    assert r.stdout == ""


def _edit_manifest(out: Path, change: str) -> None:
    """Edit a finished run's manifest as a user would, by hand."""
    m = _manifest(out)
    if change == "status":  # an interrupted run (written by mcjax), then called complete
        m["status"] = "interrupted"
        (out / "manifest.json").write_text(json.dumps(mcjax.io.sealed(m), indent=2))
        shutil.rmtree(out / "episodes" / "planner=proposed")
        m = _manifest(out)
        m["status"] = "complete"
    elif change == "version dropped":
        del m["jax"]
    else:  # the format downgraded, its digest dropped
        m["format"] = int(change[-1])
        m.pop("digest", None)
    (out / "manifest.json").write_text(json.dumps(m, indent=2))


def test_r3_2d_an_unknown_output_format_is_refused_before_anything_is_recorded(tmp_path):
    with pytest.raises(ConfigError, match="fmt = 'xlsx'"):
        mcjax.run({"planners": ["dmpc"], "episodes": 1}, tmp_path / "out", fmt="xlsx",
                  executor="serial")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("change", ["status", "version dropped", "format 2", "format 1"])
def test_r3_2c_an_edited_manifest_is_noticed_by_report_and_resume(tmp_path, complete_run,
                                                                  change):
    """Changing the format skipped the checksums (a resume re-certified a tampered part); a
    dropped version field skipped the version check; an edited status gave a partial table
    with no note."""
    sweep, src = complete_run
    out = _copy(src, tmp_path / "out")
    _edit_manifest(out, change)
    part = _part(out)
    part.write_bytes(part.read_bytes()[:-9] + b"tampered!")
    before = _tree(out)
    for args in (("report", out), ("run", sweep, "--out", out, "--resume", "--executor",
                                   "serial", "--quiet")):
        r = _mcjax(*args, timeout=120)
        _one_line_error(r, "manifest.json")
        assert "edited" in r.stderr or "changed after mcjax wrote it" in r.stderr, r.stderr
        assert r.stdout == ""
    assert _tree(out) == before


# ===== Round 3, rule 3: one output kind


def test_r3_3a_run_resume_into_an_estimate_is_refused_before_anything_moves(
        tmp_path, complete_run, complete_estimate):
    """It was taken as a resume: the estimate's rows set aside "outside the sweep", a plain
    run's rows and manifest in their place, and only then an error."""
    out = _copy(complete_estimate[1], tmp_path / "out")
    before = _tree(out)
    r = _mcjax("run", complete_estimate[0], "--out", out, "--resume", "--executor", "serial",
               "--quiet")
    _refused_untouched(r, out, before, "holds an estimate")
    run = _copy(complete_run[1], tmp_path / "run")
    before = _tree(run)
    r = _mcjax(*_estimate_args(complete_estimate[0], run, "--resume"))
    _refused_untouched(r, run, before, "holds a plain run")


def test_r3_3b_run_overwrite_of_an_estimate_removes_its_figure(tmp_path, complete_estimate,
                                                               new_run):
    out = _copy(complete_estimate[1], tmp_path / "out")
    (out / "notes.txt").write_bytes(b"mine\n")
    r = _mcjax("run", new_run[0], "--out", out, "--overwrite", "--executor", "serial",
               "--quiet")
    assert r.returncode == 0, r.stderr[-2000:]
    assert sorted(p.name for p in out.iterdir()) == [
        ".mcjax.lock", "episodes", "manifest.json", "notes.txt", "summary.png"]
    assert _manifest(out)["kind"] == "run" and _keys(mcjax.load(out)) == NEW_KEYS
    assert _staging_folders(tmp_path) == []


# ===== Round 3, rule 4: unreadable is an error


@pytest.fixture
def unprivileged(tmp_path):
    """A folder, a way to give it (and all in it) to a user without root's override of
    permissions, and a way to run the command line as that user: when the tests run as
    root (whom no permission stops), the user nobody (setpriv); otherwise the tests' own
    user. Returns (folder, give, run)."""
    if os.geteuid() != 0:
        d, env = tmp_path, {}
    elif shutil.which("setpriv") is None:
        pytest.skip("running as root without setpriv: no way to meet a permission error")
    elif subprocess.run(["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups",
                         sys.executable, "-c", "import mcjax"], capture_output=True,
                        cwd="/", timeout=120).returncode != 0:
        pytest.skip("the user nobody cannot run this checkout's interpreter and mcjax (a "
                    "clone inside a folder only root may enter): no way to meet a "
                    "permission error")
    else:
        import tempfile

        d = Path(tempfile.mkdtemp(prefix="mcjax-unprivileged-"))
        os.chmod(d, 0o755)
        env = {"HOME": str(d), "MCJAX_CACHE_DIR": "off"}

    def give():
        for p in [d, *d.rglob("*")] if os.geteuid() == 0 else []:
            os.chown(p, 65534, 65534, follow_symlinks=False)

    def run(*args, timeout=300):
        who = (["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups"]
               if os.geteuid() == 0 else [])
        return subprocess.run([*who, sys.executable, "-m", "mcjax.cli", *map(str, args)],
                              capture_output=True, text=True, timeout=timeout, cwd=d,
                              env={**os.environ, **env})
    yield d, give, run
    for p in [d, *d.rglob("*")]:
        if not p.is_symlink():
            os.chmod(p, 0o755 if p.is_dir() else 0o644)
    if d != tmp_path:
        shutil.rmtree(d)


def _times(out: Path) -> dict[Path, tuple[int, int]]:
    """Every entry's change time and size, the lock's left out (a run takes it)."""
    return {p: (os.lstat(p).st_mtime_ns, os.lstat(p).st_size) for p in out.rglob("*")
            if p.name != ".mcjax.lock"}


@pytest.mark.parametrize("what", ["planner folder", "part"])
def test_r3_4a_an_unreadable_planner_folder_or_part_is_one_line_never_a_partial_table(
        complete_run, unprivileged, what):
    """A planner folder that could not be read gave a Table III without that planner and no
    note; an unreadable part, a traceback."""
    d, give, run = unprivileged
    out = _copy(complete_run[1], d / "out")
    target = out / "episodes" / "planner=proposed"
    if what == "part":
        target = _part(out, "proposed")
    give()
    os.chmod(target, 0)
    r = run("report", out, timeout=120)
    _one_line_error(r, repr(str(target)))
    assert "cannot be read" in r.stderr and r.stdout == ""


def test_r3_4b_resume_with_an_unreadable_part_is_one_line_and_changes_nothing(complete_run,
                                                                              unprivileged):
    d, give, run = unprivileged
    sweep = shutil.copy(complete_run[0], d / "s.toml")
    give()
    # the user's own run (on the user's interpreter: a resume compares the versions first)
    r = run("run", sweep, "--out", d / "out", "--executor", "serial", "--quiet")
    assert r.returncode == 0, r.stderr[-2000:]
    out = d / "out"
    part = _part(out, "proposed")
    os.chmod(part, 0)
    before = _times(out)
    r = run("run", sweep, "--out", out, "--resume", "--executor", "serial", "--quiet")
    _one_line_error(r, repr(str(part)))
    assert _times(out) == before


def test_r3_4c_an_overwrite_that_could_not_finish_its_swap_does_not_start(complete_run, new_run,
                                                                          unprivileged):
    """A folder of the old output the swap cannot change: found half-way, it said "the old
    output is left as it was" while the folder held the new output; now before any work."""
    d, give, run = unprivileged
    sweep = shutil.copy(new_run[0], d / "new.toml")
    out = _copy(complete_run[1], d / "out")
    give()
    os.chmod(out / "episodes" / "planner=dmpc", 0o555)
    before = _times(out)
    r = run("run", sweep, "--out", out, "--overwrite", "--executor", "serial", "--quiet")
    _one_line_error(r, "planner=dmpc")
    assert "nothing was changed" in r.stderr
    assert _times(out) == before and _staging_folders(d) == []


def test_r3_4d_a_planner_entry_that_is_no_folder_is_one_line(tmp_path, complete_run):
    out = _copy(complete_run[1], tmp_path / "out")
    shutil.rmtree(out / "episodes" / "planner=proposed")
    (out / "episodes" / "planner=proposed").write_bytes(b"not a folder")
    r = _mcjax("report", out, timeout=120)
    _one_line_error(r, "planner=proposed")
    assert r.stdout == ""


# ===== Round 3, rule 5: user code is contained


# user code that exits, interrupts or fails --------------------------------------------------
# A planner without a solver (fast episodes) and user metrics that break the contract, in a
# module beside the sweep (named in its ``modules``, so that every worker imports it).

USER_CODE = """
    import itertools

    import numpy as np

    from mcjax.planners import PlannerSpec, StepPlan, register_planner


    class Coast:
        def __init__(self, cfg, n_svs):
            self.n = cfg.nmpc.horizon

        def reset(self):
            pass

        def plan(self, obs):
            x = np.tile(np.asarray(obs.ev, float)[:, None], (1, self.n + 1))
            return StepPlan(np.zeros(2), x, None)


    class ExitsInPlan(Coast):
        def plan(self, obs):
            raise SystemExit(0)


    class ExitsWhenBuilt:
        def __init__(self, cfg, n_svs):
            raise SystemExit(0)


    for name, cls in (("sl_coast", Coast), ("sl_exits_in_plan", ExitsInPlan),
                      ("sl_exits_when_built", ExitsWhenBuilt)):
        register_planner(PlannerSpec(name=name, build=cls, occupancy="estimated"))


    def exits(log, cfg):
        raise SystemExit(0)


    def interrupts(log, cfg):
        raise KeyboardInterrupt


    def fails(log, cfg):
        raise ValueError("no such lane")


    def an_object(log, cfg):
        return {"sl_obj": object()}


    def a_list(log, cfg):
        return {"sl_list": [1, "a"]}


    _calls = itertools.count()


    def str_or_number(log, cfg):  # a string in one call, a number in the next
        return "wide" if next(_calls) % 2 else 1.0


    def dict_str_or_number(log, cfg):
        return {"sl_kind": "wide" if next(_calls) % 2 else 1.0}


    def weighted(log, cfg):
        return {"log_weight": 0.0}


    def staged(log, cfg):
        return {"sl_fine": 1.0, "stage": "estimate"}


    def keyed(log, cfg):
        return {"point": 7}


    def fine(log, cfg):
        return {"sl_fine": 2.0}
"""


def _user_sweep(tmp_path: Path, metrics="", planners='["sl_coast"]', episodes=2,
                name="u") -> Path:
    if not (tmp_path / "sl_user.py").exists():
        _module(tmp_path, "sl_user", USER_CODE)
    extra = 'modules = ["sl_user"]\n' + (f'metrics = {metrics}\n' if metrics else "")
    return _sweep(tmp_path, episodes, name=name, extra=extra, planners=planners)


def _one_line(r, needle):
    """One line naming the plugin, a non-zero exit, no traceback."""
    assert r.returncode not in (0, 1), (r.returncode, r.stderr[-2000:])
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mcjax: error: "), r.stderr[-2000:]
    assert needle in lines[0], lines[0]


@pytest.mark.parametrize("executor,metric,raised", [
    (("--executor", "serial"), "interrupts", "KeyboardInterrupt"),
    (("--workers", "1"), "exits", "SystemExit"),
    pytest.param(("--dask-local", "1"), "exits", "SystemExit", marks=pytest.mark.slow),
])
def test_r3_5a_a_metric_that_exits_or_interrupts_stops_the_overwrite_in_one_line_old_output_kept(
        tmp_path, complete_run, executor, metric, raised):
    """Before: SystemExit(0) from a metric ended `mcjax run` with exit 0 and nothing
    written (on every executor), and the staging folder was left as the old output's
    replacement; KeyboardInterrupt was taken for the user's Ctrl-C."""
    if "--dask-local" in executor:
        pytest.importorskip("distributed")
    out = _copy(complete_run[1], tmp_path / "out")
    before = _tree(out)
    sweep = _user_sweep(tmp_path, f'["sl_user:{metric}"]')
    r = _mcjax("run", sweep, "--out", out, "--overwrite", "--quiet", *executor,
               env={"PYTHONPATH": str(tmp_path)})
    _one_line(r, f"metric '{metric}': raised {raised}")
    assert _tree(out) == before
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []


def test_r3_5a_a_metric_that_exits_stops_an_estimate_in_one_line(tmp_path):
    """Before: `mcjax estimate` exited 0 with no output at all."""
    _module(tmp_path, "sl_user", USER_CODE)
    sweep = tmp_path / "e.toml"
    sweep.write_text('planners = ["sl_coast"]\nepisodes = 1\nseed = 3\nmodules = ["sl_user"]\n'
                     'metrics = ["sl_user:exits"]\n[base]\nscenario.steps = 4\n[estimate]\n'
                     'event = "min_d_sv0 < 4.0"\nper_level = 50\nbatch = 50\nbudget = 150\n'
                     'max_levels = 2\n')
    r = _mcjax("estimate", sweep, "--out", tmp_path / "o", "--executor", "serial", "--quiet",
               env={"PYTHONPATH": str(tmp_path)})
    _one_line(r, "metric 'exits': raised SystemExit")
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("planner,needle", [
    ("sl_exits_in_plan", "planner 'sl_exits_in_plan': raised SystemExit"),
    ("sl_exits_when_built", "planner 'sl_exits_when_built': its constructor raised SystemExit"),
])
def test_r3_5a_a_planner_that_exits_stops_the_run_naming_it(tmp_path, isolated, planner, needle):
    """Before: SystemExit from a planner's constructor or step ended the run (and a script
    calling mcjax.run) as if it had finished."""
    from mcjax.study import UserCodeError

    sweep = _user_sweep(tmp_path, planners=f'["{planner}"]')
    with pytest.raises(UserCodeError) as e:
        mcjax.run(sweep, tmp_path / "o", executor="serial")
    assert needle in str(e.value) and "\n" not in str(e.value), str(e.value)
    assert not (tmp_path / "o").exists()


def test_r3_5b_a_metric_failing_in_every_episode_stops_the_run_instead_of_failing_the_planner(
        tmp_path, isolated):
    """Before: the run was "complete", every row a planner failure without the built-in
    columns. A metric's failure is not the planner's: the run stops naming the metric."""
    from mcjax.study import UserCodeError

    sweep = _user_sweep(tmp_path, '["sl_user:fails"]')
    with pytest.raises(UserCodeError) as e:
        mcjax.run(sweep, tmp_path / "o", executor="serial")
    msg = str(e.value)
    assert "metric 'fails': raised ValueError: no such lane" in msg and "\n" not in msg, msg
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("metric,column", [("weighted", "log_weight"), ("staged", "stage"),
                                           ("keyed", "point")])
def test_r3_5c_a_reserved_column_returned_by_a_metric_is_refused_when_the_sweep_loads(
        tmp_path, isolated, metric, column):
    """Before: a metric returning log_weight (or stage, level, z_sha) ran every episode;
    only `mcjax report` then refused the rows as weighted."""
    from mcjax.sweep import load_sweep

    sweep = _user_sweep(tmp_path, f'["sl_user:{metric}"]')
    with pytest.raises(ConfigError) as e:
        load_sweep(sweep)
    msg = str(e.value)
    assert msg.startswith(f"metrics = 'sl_user:{metric}': ") and "\n" not in msg, msg
    assert repr(column) in msg, msg
    from mcjax.metrics import WEIGHT_COLUMNS, column_clash

    # every column an estimate adds to its rows is reserved (checked on a real estimate's
    # rows in tests/test_rare_estimate.py: stage, level, log_weight, z_sha; and splitting's
    # genealogy in tests/test_rare_split_estimate.py)
    assert set(WEIGHT_COLUMNS) == {"stage", "level", "log_weight", "z_sha", "split_replicate",
                                   "split_episode", "split_parent", "split_branch_step",
                                   "split_root", "split_score"}
    assert all(column_clash(c) for c in WEIGHT_COLUMNS)


def test_r3_5c_a_reserved_column_is_refused_by_the_command_line_before_any_episode(tmp_path):
    sweep = _user_sweep(tmp_path, '["sl_user:weighted"]')
    r = _mcjax("run", sweep, "--out", tmp_path / "o", "--executor", "serial", "--quiet",
               env={"PYTHONPATH": str(tmp_path)})
    _one_line_error(r, "metrics = 'sl_user:weighted': returns a column 'log_weight'")
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("metric,column", [("an_object", "sl_obj"), ("a_list", "sl_list"),
                                           ("str_or_number", "str_or_number"),
                                           ("dict_str_or_number", "sl_kind")])
def test_r3_5d_a_metric_returning_values_a_column_cannot_hold_stops_naming_it(tmp_path, isolated,
                                                                        metric, column):
    """Before: pyarrow's traceback when the rows were written (an object, a list, or a
    column that is a string in one episode and a number in another)."""
    from mcjax.study import UserCodeError

    sweep = _user_sweep(tmp_path, f'["sl_user:{metric}"]', episodes=3)
    with pytest.raises(UserCodeError) as e:
        mcjax.run(sweep, tmp_path / "o", executor="serial")
    msg = str(e.value)
    assert f"metric {metric!r}: column {column!r}" in msg and "\n" not in msg, msg


def test_r3_5d_a_column_of_two_kinds_across_workers_is_refused_by_the_collector():
    """Each worker checks its own episodes; the main process checks across them."""
    from types import SimpleNamespace

    from mcjax.study import UserCodeError, _Collector

    col = _Collector.__new__(_Collector)
    col.kinds = {}
    col.plan = SimpleNamespace(sweep=SimpleNamespace(metric_names=("gap", "other")))
    base = {"point": 0, "planner": "dmpc", "episode": 0, "failed": False, "error": "",
            "success": True, "approach": "ahead"}
    col._check_kinds({**base, "gap_sv1": 1.5, "free": None})
    col._check_kinds({**base, "gap_sv1": float("nan"), "free": "x", "error": 3})
    with pytest.raises(UserCodeError, match=r"metric 'gap': column 'gap_sv1' is a str"):
        col._check_kinds({**base, "gap_sv1": "far"})
    with pytest.raises(UserCodeError, match=r"one of 'gap', 'other'\): column 'free' is a bool"):
        col._check_kinds({**base, "free": True})


@pytest.fixture
def python_sigint():
    """Python's own Ctrl-C handler for the test: a process started in the background by a
    shell without job control inherits SIGINT ignored, and Python then installs none."""
    old = signal.getsignal(signal.SIGINT)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, old)


def test_r3_5a_a_users_ctrl_c_is_told_from_a_keyboard_interrupt_raised_by_plugin_code(
        python_sigint):
    import threading

    from mcjax import stop

    assert not stop.users_interrupt(SystemExit(0))
    # outside a run, on the main thread with Python's own handler: the user's
    assert stop.users_interrupt(KeyboardInterrupt())
    with stop.noting_sigint():  # in a serial run: only a SIGINT that arrived
        assert not stop.users_interrupt(KeyboardInterrupt())
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
            _wait_until(lambda: False, 10, "the SIGINT raised KeyboardInterrupt")
        assert stop.users_interrupt(KeyboardInterrupt())
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    seen = []
    t = threading.Thread(target=lambda: seen.append(stop.users_interrupt(KeyboardInterrupt())))
    t.start()
    t.join()
    assert seen == [False]  # no signal interrupts another thread: plugin code's


# ===== Round 3, rule 6: resources and threads


# two runs at once in one process ---------------------------------------------------------

THREADS = """
import json, sys, threading
import mcjax

out = {}


def go(i):
    try:
        df = mcjax.run({"planners": ["dmpc"], "episodes": 2, "seed": 3,
                        "base": {"scenario": {"steps": 4}}}, f"{sys.argv[1]}/o{i}",
                       executor="serial")
        timing = [c for c in df.columns if "_ms_" in c]  # wall times differ between runs
        out[i] = df.drop(columns=["error", *timing]).sort_values("episode").to_json()
    except Exception as e:  # noqa: BLE001
        out[i] = f"{type(e).__name__}: {e}"


threads = [threading.Thread(target=go, args=(i,)) for i in range(2)]
for t in threads:
    t.start()
for t in threads:
    t.join()
print(json.dumps(out))
"""


def test_r3_6d_two_threads_calling_mcjax_run_at_once_both_work(tmp_path):
    """Before: the process died of a segmentation fault in CasADi (or one run raised)."""
    r = subprocess.run([sys.executable, "-c", THREADS, str(tmp_path)], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, f"exit {r.returncode} (a signal if negative): {r.stderr[-2000:]}"
    out = json.loads(r.stdout.splitlines()[-1])
    from io import StringIO

    a, b = (pd.read_json(StringIO(out[k])) for k in ("0", "1"))
    assert len(a) == 2 and not a["failed"].any(), out
    pd.testing.assert_frame_equal(a, b)  # the same sweep and seed: the same rows
    for i in range(2):
        assert _manifest(tmp_path / f"o{i}")["status"] == "complete"


# resource limits --------------------------------------------------------------------------


@pytest.mark.parametrize("command,gib", [("run", 1.5), ("estimate", 1.5), ("run", 1.8)])
def test_r3_6a_an_address_space_limit_too_small_for_jax_is_one_line(tmp_path, command, gib):
    """Before: under ulimit -v 1.5 GB a run spun, ignored SIGTERM and SIGINT and printed
    nothing (a library call waiting for a thread it could not start), until the deadline
    here; a little higher JAX died while it loaded. Now one line naming the limit, before
    JAX loads, and nothing written."""
    sweep = _sweep(tmp_path, 2, extra=ESTIMATE_TABLE if command == "estimate" else "")
    out = tmp_path / "out"
    r = _mcjax_with_limit("RLIMIT_AS", int(gib * 2**30), command, sweep, "--out", out,
                          "--executor", "serial", "--quiet", env=ONLY_OUT, timeout=120)
    _one_line_error(r, f"the address-space limit (ulimit -v) is {gib:.2f} GiB")
    assert f"mcjax {command} needs at least" in r.stderr
    assert not out.exists()


# what pyarrow's allocator raises when malloc fails (seen under ulimit -v: "malloc of size
# 104857600 failed"), raised where a part's bytes are decoded; the launcher puts it in place
# in the command line's own process
NO_MEMORY = """
import sys

import pyarrow as pa
import pyarrow.parquet as pq


def read_table(*args, **kwargs):
    raise pa.ArrowMemoryError("malloc of size 104857600 failed")


pq.read_table = read_table
from mcjax.cli import main

main(sys.argv[1:], prog_name="mcjax")
"""


@pytest.mark.parametrize("how", ["report", "resume"])
def test_r3_6b_a_memory_failure_reading_an_intact_part_is_out_of_memory(tmp_path, complete_run,
                                                                       how):
    """Before: at ulimit -v 3 GB a memory failure while a part was decoded was "unreadable
    part file" (the part intact), and a resume set the intact part aside. Now one line
    saying out of memory, and nothing changed."""
    sweep, src = complete_run
    out = _copy(src, tmp_path / "out")
    before = _tree(out)
    args = ["report", out] if how == "report" else [
        "run", sweep, "--out", out, "--resume", "--executor", "serial", "--quiet"]
    r = subprocess.run([sys.executable, "-c", NO_MEMORY, *map(str, args)], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 3, (r.returncode, r.stderr[-2000:])
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mcjax: error: out of memory"), r.stderr
    assert "ulimit -v" in lines[0] and "unreadable" not in lines[0] and r.stdout == ""
    assert _tree(out) == before and not (out / "quarantine").exists()


def test_r3_6c_a_file_size_limit_while_the_figure_is_written_is_one_line_naming_it(
        tmp_path, complete_run):
    """ulimit -f between the sizes of the largest data file and of the figure: the rows and
    the manifest are written, the figure is not. Before: a traceback; then a line naming
    neither the figure nor the limit. Now one line naming both; the output is not complete,
    no partial figure is left, and a resume under no limit completes it."""
    sweep, src = complete_run
    figure = (src / "summary.png").stat().st_size
    data = max(p.stat().st_size for p in src.rglob("*")
               if p.is_file() and p.name != "summary.png")
    assert data < figure
    out = tmp_path / "out"
    r = _mcjax_with_limit("RLIMIT_FSIZE", (data + figure) // 2, "run", sweep, "--out", out,
                          "--executor", "serial", "--quiet", env=ONLY_OUT)
    _one_line_error(r, "summary.png")
    assert "the file-size limit (ulimit -f)" in r.stderr and "Traceback" not in r.stderr
    assert _manifest(out)["status"] == "interrupted"
    assert sorted(p.name for p in out.iterdir()) == [".mcjax.lock", "episodes",
                                                     "manifest.json"]
    r = _mcjax("run", sweep, "--out", out, "--resume", "--executor", "serial", "--quiet")
    assert r.returncode == 0, r.stderr[-2000:]
    assert (out / "summary.png").stat().st_size > 0 and _manifest(out)["status"] == "complete"


def test_r3_6e_a_command_run_in_process_leaves_no_signal_handler_or_watcher_behind(
        python_sigint):
    """mcjax.cli.main called from Python (a notebook, a test runner's worker): afterwards the
    process's own SIGINT handler is back and the stop watcher has ended, so a later Ctrl-C is
    Python's KeyboardInterrupt, not an exit 60 s on (a test worker died so)."""
    import threading

    from mcjax import cli

    before = signal.getsignal(signal.SIGINT)
    try:
        cli.main.main(["config"], prog_name="mcjax")
    except SystemExit as e:
        assert e.code in (0, None)
    assert signal.getsignal(signal.SIGINT) is before
    deadline = time.monotonic() + 10
    while any(t.name == "mcjax-stop-watcher" for t in threading.enumerate()):
        assert time.monotonic() < deadline, "the stop watcher is still running"
        time.sleep(0.01)
    with pytest.raises(KeyboardInterrupt):
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(5)  # the handler runs at the next bytecode; never reached
