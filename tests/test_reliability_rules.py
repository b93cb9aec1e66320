"""Data safety by principle, rules 1, 2, 3 and 5 (mcjax/io.py's module docstring): mcjax
deletes, moves or truncates only what it created; every byte read back is verified; a run
is complete only when every expected row is there and was computed by the recorded inputs;
every failure is one line that says what to do.

Self-contained (its own helpers, copied from tests/test_reliability.py) so that it can be
merged there."""

import dataclasses
import json
import os
import random
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

import mcjax
import mcjax.io
from mcjax.io import OutputError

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
    saying what did not happen. No fixed delays: a loaded machine only makes it slower."""
    deadline = time.monotonic() + timeout
    while not (value := cond()):
        if time.monotonic() > deadline:
            pytest.fail(f"not within {timeout:g} s: {what() if callable(what) else what}")
        time.sleep(0.02)
    return value


def _no_timing(df: pd.DataFrame) -> pd.DataFrame:
    """Without the wall-time columns (rows: ``*_ms_*``; traces: ``t_*_ms``), the only ones a
    recomputation changes."""
    return df[[c for c in df.columns if "_ms_" not in c and not c.endswith("_ms")]]


def _staging_folders(root: Path) -> list[str]:
    """Every staging folder (``.NAME.mcjax-new``, ``..mcjax-new``) under ``root``."""
    return sorted(str(p) for p in root.rglob("*mcjax-new*"))


@pytest.fixture(scope="module")
def complete_run(tmp_path_factory):
    """A finished 4-row run (1 point x 2 planners x 2 episodes) to overwrite and resume."""
    d = tmp_path_factory.mktemp("complete")
    sweep = _sweep(d, 2, planners='["dmpc", "proposed"]')
    r = _mcjax("run", sweep, "--out", d / "out", "--executor", "serial", "--quiet")
    assert r.returncode == 0, r.stderr
    return sweep, d / "out"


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


# rule 1: mcjax deletes, moves or truncates only entries it created, named by itself -------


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
    theirs = {"notes/.draft.tmp": b"draft", ".mine.tmp": b"mine",
              "episodes/planner=dmpc/.x.tmp": b"x",
              "episodes/planner=dmpc/.part-1.parquet.tmp": b"not mcjax's pattern"}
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
    if kind == "garbage":
        assert r.returncode == 0, r.stderr[-2000:]  # a stale lock, taken over
        assert "stale lock" in r.stderr
        lines = r.stderr.splitlines()
        assert max(map(len, lines)) <= 300, max(lines, key=len)
        assert all(c.isprintable() for ln in lines for c in ln), r.stderr
        assert lock.is_file() and not lock.is_symlink()
        return
    _one_line_error(r, ".mcjax.lock")
    assert "Traceback" not in r.stderr
    assert secret.decode().strip() not in r.stdout + r.stderr
    assert _tree(out) == before
    if kind == "symlink":
        assert lock.is_symlink() and os.readlink(lock) == str(target)
        assert target.read_bytes() == secret
    else:
        assert lock.is_dir() and (lock / "inside.txt").read_bytes() == secret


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


# rule 2: every byte read back is verified --------------------------------------------------


def _part(out: Path, planner="dmpc", dataset="episodes") -> Path:
    parts = sorted((out / dataset / f"planner={planner}").glob("part-*.parquet"))
    assert len(parts) == 1, parts
    return parts[0]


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


# rule 3: a run is complete only when every expected row is there and was computed by the
# recorded inputs ----------------------------------------------------------------------------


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
    m["numpy"] = "0.0.1.other"
    (out / "manifest.json").write_text(json.dumps(m, indent=2))
    before = _tree(out)
    r = _mcjax("run", sweep, "--out", out, "--resume", "--executor", "serial", "--quiet")
    _one_line_error(r, "numpy")
    assert _tree(out) == before  # the manifest too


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


# rule 5: every failure is one line that says what to do -------------------------------------


def _mcjax_with_file_size_limit(n: int, *args, env=None):
    """The command line with RLIMIT_FSIZE = ``n`` and SIGXFSZ ignored (a write past the limit
    fails with EFBIG, as on a full disk). Set by a small launcher that then execs the
    command line, rather than by preexec_fn: this test process runs JAX's threads, and
    preexec_fn forks it (CPython warns of a likely deadlock); both settings survive exec."""
    launcher = ("import os, resource, signal, sys; "
                "signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
                f"resource.setrlimit(resource.RLIMIT_FSIZE, ({n}, {n})); "
                "os.execv(sys.executable, [sys.executable, '-m', 'mcjax.cli', *sys.argv[1:]])")
    return subprocess.run([sys.executable, "-c", launcher, *map(str, args)],
                          capture_output=True, text=True, timeout=300,
                          env={**os.environ, **(env or {})})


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
    (out / "manifest.json").write_text(json.dumps(m, indent=2))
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


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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
