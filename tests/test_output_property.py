"""A stateful property test of one output folder (docs/design.md §4.4): hypothesis draws
random sequences of what users and accidents do to a folder (run, estimate, resume,
overwrite, report; kill the command line with SIGKILL, SIGTERM or SIGINT at a random point;
flip a byte of or truncate a file mcjax wrote; hard-link, symlink or copy a user's file into
the folder under one of mcjax's names; chmod a folder; put a part of another run in place)
and checks after every step that

- every user file is byte-identical, and every link or file the user put into the folder is
  still where the user put it;
- every row mcjax loads is a row of this folder's output: for a run, its key is one of the
  sweep's and its values are the ones recomputed from the sweep's inputs
  (:func:`mcjax.episode.run_episode` on the traffic of the episode's index, independently of
  the output machinery); for an estimate, a row of the same estimate run once without
  interruption; no key twice, and a command that succeeds leaves every key;
- a report without a note is the report of an undamaged copy; no report accepts a file the
  test damaged or a part of another output;
- every command ends in success or in exactly one line on stderr with a non-zero exit, never
  a traceback; a folder keeps its output kind unless ``--overwrite`` replaces it.

Commands run in this process (``mcjax.cli.main``, SystemExit and the streams captured);
only the ones to be killed run as subprocesses. The fast profile runs in ``make test``, the
long one (``-m slow``) in ``make test-all``; both are deterministic (derandomized).

What the fast profile catches when one fix of mcjax/io.py is reverted (by hand, never
committed; wall times of the whole test on a machine with a load of about 7 on 2 cores):

- the machine as first written (12 examples of 5 steps, a hard link to the user's letter
  under the lock's name, no resealed rows, no edited manifest): (b) the part-identity check
  reverted: caught (a part of seed 4 copied in, its rows loaded; 27 s). Not caught: (a) the
  lock's single-name / regular-file check (the letter's text is refused by the lock-text
  check alone: nothing was lost), (c) the row count against the manifest, (d) the manifest
  digest. Unreverted: passes, 44 s.
- with the user's copy of an old lock and an empty file as hard-link targets, resealed
  parts and hand-edited manifests, still 12 of 5: (a) caught (lock-copy.txt truncated, 33 s);
  (b) caught (a manifest edited to format 2 without digest accepted: the same check,
  Expect.check, 32 s); (d) caught (an edited status accepted by report, 31 s); (c) not
  caught (the one resealed deletion removed a row that had been duplicated before).
  Unreverted: passes, 46 s.
- 20 examples of 6 steps, the deleted row drawn, the hard-linked lock also among the planted
  entries: with (a) reverted it failed on a defect of its own, a user's file put in place of
  the run's summary.png, which --resume drew over (fixed since; a named test in
  tests/test_reliability.py). With that fixed: (b) caught (a part of seed 4 copied in,
  accepted by report; 35 s), also with only the comparison with the manifest reverted (33 s);
  (c) caught (a resealed deletion, a report of a complete run with a row missing; 22 s); (d)
  caught (an edited status accepted by report; 14 s); (a) not caught (102 s). Unreverted:
  passes (141 s; 12 min while other test suites held both cores).
- as now (the same, and a third of the examples start with the user's copy of an old lock
  hard-linked under the lock's name): (a) caught (a hard link to lock-copy.txt, truncated by
  run --overwrite; 30 s); (b) caught (an estimate's part copied into the run, its rows
  loaded after a resume; 22 s); (c) caught (a resealed deletion; 47 s); (d) caught (an edited
  status accepted by report; 23 s). Unreverted: passes, 82 s.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, Phase, settings
from hypothesis import strategies as st
from hypothesis.stateful import (
    RuleBasedStateMachine,
    initialize,
    invariant,
    precondition,
    rule,
    run_state_machine_as_test,
)

import mcjax
from mcjax import cli
from mcjax.io import _PART, OutputError

# the fast profile: make test (about a minute of one core, the outputs it starts from
# included); the long one for make test-all. No shrinking in the fast one: a failure's steps
# are printed as found, and shrinking would rerun real commands for minutes.
settings.register_profile(
    "output-fast", max_examples=12, stateful_step_count=6, deadline=None, derandomize=True,
    database=None, phases=(Phase.explicit, Phase.generate), print_blob=False,
    suppress_health_check=list(HealthCheck))
settings.register_profile(
    "output-long", max_examples=40, stateful_step_count=10, deadline=None, derandomize=True,
    database=None, suppress_health_check=list(HealthCheck))

KEY = ["point", "planner", "episode"]
PLANNERS = ("dmpc", "proposed")
EPISODES = 3
BASE = ('[base]\nscenario.steps = 5\n'
        'scenario.random.ev_v_mps = {dist = "uniform", lo = -2.0, hi = 2.0}\n'
        'scenario.random.sv_x_m = {dist = "uniform", lo = -3.0, hi = 3.0}\n')
# the smallest estimate the options allow: one adaptation level and one batch of 50
ESTIMATE = ('[estimate]\nevent = "min_box_sv0 < 5.0"\nmethod = "design"\nper_level = 50\n'
            'batch = 50\nbudget = 100\nmax_levels = 1\nrel_error = 0.5\n')
TIMING = ("_ms_",)  # wall-time columns: not a function of the inputs
LOCK_TEXT = b"pid 4242 on host laptop, since 2026-12-01T10:00:00+00:00\n"


def _sweep(folder: Path, name: str, seed: int, planners=PLANNERS, extra: str = "") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    p = folder / f"{name}.toml"
    p.write_text(f'name = "{name}"\nplanners = {json.dumps(list(planners))}\n'
                 f"episodes = {EPISODES}\nseed = {seed}\n{BASE}{extra}")
    return p


def _cli(*args) -> tuple[int, str, str]:
    """``mcjax ARGS`` in this process: (exit code, stdout, stderr). An exception that escapes
    the command line is written to stderr as its traceback, as the interpreter would."""
    out, err = io.StringIO(), io.StringIO()
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    path = list(sys.path)
    code = 0
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                cli.main([str(a) for a in args], prog_name="mcjax")
            except SystemExit as e:
                code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
            except BaseException:  # noqa: BLE001 - an escaped exception is what is checked
                traceback.print_exc(file=err)
                code = 1
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)
        sys.path[:] = path
    return code, out.getvalue(), err.getvalue()


def _ends_well(code, stdout: str, stderr: str, what: str) -> None:
    """Success, or exactly one ``mcjax: ...`` line on stderr and a non-zero exit; never a
    traceback."""
    assert "Traceback (most recent call last)" not in stderr + stdout, (
        f"{what}: a traceback\n{stderr[-3000:]}")
    if code == 0:
        return
    lines = stderr.strip().splitlines()
    if code in (130, 143):  # a stop: the notes of the work done before it may precede it
        assert lines and lines[-1].startswith(("mcjax: interrupted", "mcjax: terminated")), (
            f"{what}: exit {code} without its line on stderr:\n{stderr[-3000:]}")
        return
    assert len(lines) == 1 and lines[0].startswith("mcjax: "), (
        f"{what}: exit {code} without exactly one mcjax line on stderr:\n{stderr[-3000:]}")


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def _comparable(df: pd.DataFrame) -> pd.DataFrame:
    cols = [c for c in df.columns if not any(t in c for t in TIMING)]
    return df[cols].set_index(KEY).sort_index()


def _same_values(got: pd.DataFrame, want: pd.DataFrame, what: str) -> None:
    """Every row of ``got`` (indexed by KEY) has ``want``'s values in ``want``'s columns."""
    missing = set(want.columns) - set(got.columns)
    assert not missing, f"{what}: columns missing: {sorted(missing)}"
    w = want.loc[got.index, :]
    for c in want.columns:
        a, b = got[c].to_numpy(), w[c].to_numpy()
        if np.issubdtype(b.dtype, np.number) and not np.issubdtype(b.dtype, np.bool_):
            ok = np.isclose(a.astype(float), b.astype(float), rtol=1e-9, atol=1e-12,
                            equal_nan=True)
        else:
            ok = a.astype(str) == b.astype(str)
        bad = np.flatnonzero(~ok)
        assert not bad.size, (f"{what}: column {c!r} of row {got.index[bad[0]]} is "
                              f"{a[bad[0]]!r}, the reference's {b[bad[0]]!r}")


@dataclass
class World:
    """Built once: the sweeps, finished outputs to start from and copy parts out of, and the
    reference rows and reports every step is checked against."""
    root: Path
    run_sweep: Path
    est_sweep: Path
    run_out: Path  # a finished run of run_sweep (seed 3)
    foreign_out: Path  # the same sweep with seed 4: its parts are another run's
    est_out: Path  # a finished estimate of est_sweep
    ref: dict[str, pd.DataFrame] = field(default_factory=dict)  # kind -> comparable rows
    report: dict[str, str] = field(default_factory=dict)  # kind -> report of a clean copy


def _recompute(sweep: Path) -> pd.DataFrame:
    """Every (point, planner, episode) row of a plain run, computed from the sweep's inputs
    alone: episode i's traffic is traffic_batch(cfg, [i]) (docs/design.md §4.6), its metrics
    run_episode's."""
    from mcjax.episode import run_episode
    from mcjax.traffic.phase import episode_slice, traffic_batch

    sw = mcjax.load_sweep(sweep)
    rows = []
    for pt in sw.points():
        tb = traffic_batch(pt.config, list(range(sw.episodes)))
        for i in range(sw.episodes):
            for pl in sw.planners:
                m = run_episode(pt.config, pl, episode_slice(tb, i)).metrics
                rows.append({"point": pt.index, "planner": pl, "episode": i, **m})
    return _comparable(pd.DataFrame(rows))


@pytest.fixture(scope="module")
def world():
    root = Path(tempfile.mkdtemp(prefix="mcjax-prop-"))
    try:
        w = World(root, _sweep(root / "sweeps", "run", 3),
                  _sweep(root / "sweeps", "est", 3, ("dmpc",), ESTIMATE),
                  root / "run", root / "foreign", root / "est")
        foreign = _sweep(root / "other", "run", 4)
        for args in (("run", w.run_sweep, "--out", w.run_out),
                     ("run", foreign, "--out", w.foreign_out),
                     ("estimate", w.est_sweep, "--out", w.est_out)):
            code, _, err = _cli(*args, "--executor", "serial", "--quiet")
            assert code == 0, err[-3000:]
        w.ref["run"] = _recompute(w.run_sweep)
        # the reference is the recomputation; the finished run must agree with it (and the
        # other seed must not, or a foreign part would go unnoticed)
        _same_values(_comparable(mcjax.load(w.run_out)), w.ref["run"], "the finished run")
        with pytest.raises(AssertionError):
            _same_values(_comparable(mcjax.load(w.foreign_out)), w.ref["run"], "seed 4")
        # an estimate's rows are draws of its adaptation; the uninterrupted estimate is the
        # reference (a resumed one gives exactly its rows, tests/test_rare_estimate.py)
        w.ref["estimate"] = _comparable(mcjax.load(w.est_out))
        for kind, out in (("run", w.run_out), ("estimate", w.est_out)):
            code, stdout, err = _cli("report", out)
            assert code == 0, err
            w.report[kind] = stdout
        yield w
    finally:
        _chmod_back(root)
        shutil.rmtree(root, ignore_errors=True)


def _chmod_back(root: Path) -> None:
    for d, dirs, _ in os.walk(root):
        for n in dirs:
            p = Path(d) / n
            if not p.is_symlink():
                with contextlib.suppress(OSError):
                    p.chmod(0o755)


# --------------------------------------------------------------------------- the machine

# where a user's entry is put into the folder, and how (a hard link, a symbolic link, a copy:
# the user's own file under that name), or a folder whose mode the user changes
PLANTS = [
    ("summary.png", "copy"),
    ("estimate.png", "copy"), ("episodes/planner=dmpc/part-0000000009.parquet", "hardlink"),
    ("episodes/planner=dmpc/part-0000000009.parquet", "symlink"), (".mcjax.lock", "symlink"),
    (".mcjax.lock", "hardlink"),
    ("episodes/planner=dmpc", "symlink-folder"), ("episodes/README.txt", "copy"),
    ("quarantine/mine.txt", "copy"), ("notes.txt", "symlink"),
    (".", "chmod 555"), ("episodes", "chmod 000"), ("episodes/planner=dmpc", "chmod 000"),
]
# files a reader verifies: damage to one of them must never be reported as a result
READ = ("manifest.json", ".parquet", ".sha256")
# the commands a step runs: in this process, or as a process killed part-way ("kill ..."); or
# the user takes their entries back out ("tidy")
ACTS = ["tidy", "report", "run --resume", "run --overwrite", "run", "estimate --resume",
        "estimate --overwrite", "estimate", "kill run --resume", "kill run --overwrite",
        "kill run", "kill estimate --resume"]
# the command after a meddling step: in this process, each a reader or writer of the folder
THEN = ["report", "run --resume", "run --overwrite", "estimate --resume", "run"]
SIGNALS = [signal.SIGKILL, signal.SIGTERM, signal.SIGINT]
WHEN = ["lock", "part 1", "part 2"]


class OutputFolder(RuleBasedStateMachine):
    world: World  # set by the test

    def __init__(self):
        super().__init__()
        self.base = Path(tempfile.mkdtemp(prefix="ex-", dir=self.world.root))
        self.out = self.base / "out"
        self.user = self.base / "user"
        (self.user / "folder").mkdir(parents=True)
        rng = np.random.default_rng(len(os.listdir(self.world.root)))
        self.sources: dict[Path, str] = {}  # user file -> sha256 at creation
        for name in ("letter.txt", "picture.png", "folder/part-0000000000.parquet",
                     "folder/notes.txt"):
            p = self.user / name
            p.write_bytes(rng.bytes(64) + b"the user's own bytes\n")
            self.sources[p] = _sha(p)
        # files a hard link under the lock's name may point to: text that only the lock's
        # single-name check tells from a lock of mcjax's (a user's copy of an old lock), and
        # an empty placeholder
        for name, data in (("lock-copy.txt", LOCK_TEXT), ("empty.txt", b"")):
            p = self.user / name
            p.write_bytes(data)
            self.sources[p] = _sha(p)
        self.planted: dict[Path, tuple[str, object]] = {}  # path in out -> (how, identity)
        self.damaged: dict[Path, str] = {}  # file of out -> sha256 after the damage
        self.sealed: set[str] = set()  # sha256 of manifests as mcjax wrote them
        self.chmodded: list[Path] = []
        self.kind: str | None = None  # the output kind the folder holds

    def teardown(self):
        _chmod_back(self.base)
        shutil.rmtree(self.base, ignore_errors=True)

    # ----------------------------------------------------------------------- helpers

    def _args(self, cmd: str, flag: str) -> list:
        sweep = self.world.run_sweep if cmd == "run" else self.world.est_sweep
        return [cmd, sweep, "--out", self.out, "--executor", "serial", "--quiet",
                *([f"--{flag}"] if flag != "fresh" else [])]

    def _manifest(self) -> dict | None:
        try:
            m = json.loads((self.out / "manifest.json").read_text())
        except (OSError, ValueError):
            return None
        return m if isinstance(m, dict) else None

    def _own_files(self) -> list[Path]:
        """mcjax's files in the folder (not the user's entries, not through a link)."""
        if not self.out.is_dir() or self.out.is_symlink():
            return []
        planted = set(self.planted)
        out = []
        for d, dirs, files in os.walk(self.out):
            dirs[:] = [n for n in dirs if Path(d, n) not in planted]
            for n in files:
                p = Path(d, n)
                if p not in planted and not p.is_symlink():
                    out.append(p)
        return sorted(out)

    def _active_damage(self) -> list[Path]:
        return [p for p, h in self.damaged.items()
                if p.is_file() and not p.is_symlink() and _sha(p) == h]

    def _after_command(self, cmd: str, flag: str, code: int, stdout: str) -> None:
        """What a finished command must have left: its kind kept unless it succeeded or
        overwrote; a complete output of its kind when it succeeded."""
        before = self.kind
        man = self._manifest()
        now = (man.get("kind") or "run") if man else None
        if code == 0 and cmd in ("run", "estimate"):
            assert man is not None and now == cmd, f"{cmd} succeeded without its manifest"
            assert man.get("status") == "complete", f"{cmd} succeeded, status {man['status']}"
            assert before in (None, cmd) or flag == "overwrite", (
                f"{cmd} --{flag} succeeded on a folder holding an {before}")
            self.kind = cmd
            rows = _comparable(mcjax.load(self.out))
            assert set(rows.index) == set(self.world.ref[cmd].index), (
                f"{cmd} succeeded with {len(rows)} of {len(self.world.ref[cmd])} rows")
            self.damaged.clear()  # what it read back it verified; the rows are checked above
        elif cmd in ("run", "estimate"):
            if before is None:
                self.kind = now
            else:
                assert now in (None, before), (
                    f"a failed {cmd} --{flag} turned a folder holding an {before} into {now}")
        if cmd == "report" and code == 0:
            bad = [str(p.relative_to(self.out)) for p in self._active_damage()
                   if p.name.endswith(READ) and "quarantine" not in p.relative_to(self.out).parts]
            assert not bad, f"report accepted a damaged file: {bad}\n{stdout}"
            lines = [ln for ln in stdout.splitlines() if not _leftover_note(ln)]
            if self.kind in self.world.report and not any(ln.startswith("note:")
                                                          for ln in lines):
                assert lines == self.world.report[self.kind].splitlines(), (
                    f"report of a complete {self.kind} differs from its rows' report:\n"
                    f"{stdout}\nwanted:\n{self.world.report[self.kind]}")

    # ----------------------------------------------------------------------- rules

    @initialize(start=st.sampled_from(["run", "run", "run", "estimate", "empty"]),
                linked=st.sampled_from([False, False, True]))
    def start(self, start, linked):
        """A copy of a finished output (or nothing); in some, the user's copy of an old lock
        hard-linked under the lock's name from the start."""
        if start != "empty":
            src = self.world.run_out if start == "run" else self.world.est_out
            shutil.copytree(src, self.out, symlinks=True)
            self.kind = start
            if linked:
                self._plant(self.out / ".mcjax.lock", "hardlink", self.user / "lock-copy.txt")

    # a command alone (every meddling rule below ends with a command of its own too)
    @rule(action=st.sampled_from(ACTS), sig=st.sampled_from(SIGNALS), when=st.sampled_from(WHEN))
    def act(self, action, sig, when):
        self._act(action, sig, when)

    def _act(self, action: str, sig: int = signal.SIGTERM, when: str = "lock") -> None:
        words = action.split()
        if words[0] == "tidy":
            self._tidy()
            return
        if words[0] == "report":
            code, stdout, stderr = _cli("report", self.out)
            _ends_well(code, stdout, stderr, "report")
            self._after_command("report", "", code, stdout)
            return
        kill = words[0] == "kill"
        cmd = words[1] if kill else words[0]
        flag = words[-1][2:] if words[-1].startswith("--") else "fresh"
        if kill:
            self._kill(cmd, flag, sig, when)
            return
        code, stdout, stderr = _cli(*self._args(cmd, flag))
        _ends_well(code, stdout, stderr, action)
        self._after_command(cmd, flag, code, stdout)

    def _kill(self, cmd: str, flag: str, sig: int, when: str) -> None:
        """The command line as a process, signalled once it holds the lock or has written
        its first or second part (waited for with a deadline; no signal if it ends first)."""
        seen = {p: _ino(p) for p in self.base.rglob("part-*.parquet")
                if not p.is_relative_to(self.user)}
        p = subprocess.Popen([sys.executable, "-m", "mcjax.cli",
                              *map(str, self._args(cmd, flag))],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        lock = self.out / ".mcjax.lock"

        def reached() -> bool:
            if when == "lock":
                with contextlib.suppress(OSError, UnicodeDecodeError):
                    if not lock.is_symlink() and f"pid {p.pid} " in lock.read_text():
                        return True
                return False
            new = [q for q in self.base.rglob("part-*.parquet")
                   if not q.is_relative_to(self.user) and seen.get(q) != _ino(q)]
            return len(new) >= int(when.split()[1])

        deadline = time.monotonic() + 300
        try:
            while p.poll() is None and not reached():
                assert time.monotonic() < deadline, f"{cmd} --{flag} did not get to {when}"
                time.sleep(0.02)
            if p.poll() is None:
                p.send_signal(sig)
            stdout, stderr = p.communicate(timeout=300)
        finally:
            if p.poll() is None:
                p.kill()
                p.wait()
        code = p.returncode
        what = f"{cmd} --{flag} after signal {int(sig)} at {when}"
        if code == -signal.SIGKILL:
            assert sig == signal.SIGKILL, f"{what}: died of SIGKILL"
        else:
            if code not in (0, 2, 3):
                assert code == {signal.SIGTERM: 143, signal.SIGINT: 130}.get(sig), (
                    f"{what}: exit {code}\n{stderr[-3000:]}")
            _ends_well(code, stdout, stderr, what)
        if code == 0:
            self._after_command(cmd, flag, 0, stdout)
        else:  # stopped part-way: an overwrite may have swapped or not
            man = self._manifest()
            now = (man.get("kind") or "run") if man else None
            assert now in (None, self.kind, cmd), f"a killed {cmd} left a {now}"
            self.kind = now or self.kind

    @precondition(lambda self: bool(self._own_files()))
    @rule(pick=st.integers(0, 10_000), how=st.sampled_from(["flip", "truncate"]),
          at=st.floats(0, 1, exclude_max=True), then=st.sampled_from(THEN))
    def damage(self, pick, how, at, then):
        """A byte of one of mcjax's files flipped, or the file cut short; then a command."""
        self._damage(pick, how, at)
        self._act(then)

    def _damage(self, pick: int, how: str, at: float) -> None:
        files = [f for f in self._own_files() if f.stat().st_size > 0]
        if not files:
            return
        f = files[pick % len(files)]
        data = bytearray(f.read_bytes())
        i = int(at * len(data))
        if how == "flip":
            data[i] ^= 0x04
        else:
            del data[i:]
        f.write_bytes(bytes(data))
        self.damaged[f] = _sha(f)

    @precondition(lambda self: self._manifest() is not None)
    @rule(spots=st.lists(st.sampled_from(PLANTS), min_size=1, max_size=3, unique=True),
          then=st.sampled_from(THEN))
    def plant(self, spots, then):
        """The user puts their own entries under mcjax's names (removing mcjax's entry of
        that name first, as a user would); then a command."""
        for rel, how in spots:
            self._plant(self.out / rel, how)
        self._act(then)

    @precondition(lambda self: self._manifest() is not None)
    @rule(flag=st.sampled_from(["--resume", "--overwrite"]),
          source=st.sampled_from(["lock-copy.txt", "lock-copy.txt", "empty.txt", "letter.txt"]))
    def link_lock(self, flag, source):
        """A hard link to the user's file under the lock's name, the one name mcjax opens
        again (a symbolic link there is one of ``plant``'s); then the folder's own command,
        which takes the lock. Mostly the user's copy of an old lock: only the lock's
        single-name check tells it from mcjax's own."""
        self._plant(self.out / ".mcjax.lock", "hardlink", self.user / source)
        self._act(f"{self.kind or 'run'} {flag}".strip())

    def _plant(self, dest: Path, how: str, src: Path | None = None) -> None:
        if how.startswith("chmod"):
            self._chmod(dest, int(how.split()[1], 8))
            return
        if any(dest.is_relative_to(q) or q.is_relative_to(dest) for q in self.planted):
            return
        if any(p.is_relative_to(self.out) and not p.is_dir() for p in dest.parents):
            return  # a damaged folder name may be a file now
        dest.parent.mkdir(parents=True, exist_ok=True)
        if dest.is_symlink() or dest.is_file():
            dest.unlink()
        elif dest.is_dir():
            _chmod_back(dest.parent)
            shutil.rmtree(dest)
        src = src or self.user / ("folder" if how == "symlink-folder" else
                                  "picture.png" if dest.suffix == ".png" else
                                  "lock-copy.txt" if dest.name == ".mcjax.lock" else
                                  "letter.txt")
        if how == "hardlink":
            os.link(src, dest)
            ident: object = os.stat(src).st_ino
        elif how.startswith("symlink"):
            dest.symlink_to(src, target_is_directory=src.is_dir())
            ident = str(src)
        else:
            shutil.copyfile(src, dest)
            ident = _sha(dest)
        self.planted[dest] = (how, ident)

    def _chmod(self, d: Path, mode: int) -> None:
        """A folder's mode changed: no write (0o555) or no access at all (0o000)."""
        if d.is_dir() and not d.is_symlink() and d not in self.chmodded:
            d.chmod(mode)
            self.chmodded.append(d)

    def _tidy(self) -> None:
        """The user tidies up: their entries taken back out, the folders' modes restored."""
        for d in self.chmodded:
            with contextlib.suppress(OSError):
                d.chmod(0o755)
        self.chmodded.clear()
        for p in self.planted:
            if p.is_symlink() or p.is_file():
                p.unlink()
        self.planted.clear()

    @precondition(lambda self: self.kind is not None)
    @rule(source=st.sampled_from(["another seed", "another seed", "the other kind"]),
          planner=st.sampled_from(PLANNERS), then=st.sampled_from(THEN))
    def foreign_part(self, source, planner, then):
        """A part of another output (the same sweep with seed 4, or the other output kind)
        with its own checksum file, copied over one of this folder's parts (beside them if
        there is none); then a command."""
        self._foreign_part(source, planner)
        self._act(then)

    def _foreign_part(self, source: str, planner: str) -> None:
        w = self.world
        src_out = (w.foreign_out if source == "another seed" and self.kind == "run" else
                   w.est_out if self.kind == "run" else w.run_out)
        src_dir = src_out / "episodes" / f"planner={planner}"
        if not src_dir.is_dir():
            src_dir = src_out / "episodes" / "planner=dmpc"
        part = sorted(src_dir.glob("part-*.parquet"))[0]
        dest_dir = self.out / "episodes" / f"planner={planner}"
        if any(dest_dir.is_relative_to(q) for q in self.planted) or dest_dir.is_symlink():
            return
        if any(p.is_relative_to(self.out) and not p.is_dir() for p in dest_dir.parents):
            return
        dest_dir.mkdir(parents=True, exist_ok=True)
        mine = sorted(dest_dir.glob("part-*.parquet"))
        dest = mine[0] if mine else dest_dir / "part-0000000005.parquet"
        if dest.is_symlink() or dest in self.planted:
            return
        for a, b in ((part, dest), (_side(part), _side(dest))):
            if b.exists() or b.is_symlink():
                b.unlink()
            shutil.copyfile(a, b)
        self.damaged[dest] = _sha(dest)

    def _parts(self) -> list[Path]:
        """mcjax's episode parts in the folder (not in quarantine, not the user's)."""
        return [p for p in self._own_files() if _PART.fullmatch(p.name)
                and p.relative_to(self.out).parts[0] == "episodes"]

    @precondition(lambda self: bool(self._parts()))
    @rule(pick=st.integers(0, 10_000), how=st.sampled_from(["delete", "duplicate"]),
          then=st.sampled_from(THEN))
    def reseal(self, pick, how, then):
        """A row deleted from one of the parts, or one written twice, and its checksum file
        recomputed by hand (the part's own metadata, its identity, kept): only the rows
        counted against the manifest notice it; then a report and a command."""
        self._reseal(pick, how)
        self._act("report")
        self._act(then)

    def _reseal(self, pick: int, how: str) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        parts = self._parts()
        part = parts[pick % len(parts)]
        try:
            t = pq.read_table(part)
        except Exception:  # noqa: BLE001 - a part damaged before, or unreadable: left alone
            return
        if not t.num_rows:
            return
        i = pick % t.num_rows  # the row deleted, or written twice
        t = (pa.concat_tables([t.slice(0, i), t.slice(i + 1)]) if how == "delete" else
             pa.concat_tables([t, t.slice(i, 1)]))
        try:
            pq.write_table(t, part)
            data = part.read_bytes()
            _side(part).write_text(f"{hashlib.sha256(data).hexdigest()} {len(data)}\n")
        except OSError:
            return

    @precondition(lambda self: self._manifest() is not None)
    @rule(edit=st.sampled_from(["status", "version dropped", "format 2", "rows"]),
          then=st.sampled_from(THEN))
    def edit_manifest(self, edit, then):
        """The manifest edited by hand, as valid JSON: its status (an unfinished output called
        complete, or the other way round), a version field dropped, the format downgraded
        with the digest dropped, or the row count; then a report and a command."""
        self._edit_manifest(edit)
        self._act("report")
        self._act(then)

    def _edit_manifest(self, edit: str) -> None:
        path = self.out / "manifest.json"
        m = self._manifest()
        if m is None or path.is_symlink():
            return
        if path not in self._active_damage():  # as mcjax wrote it
            self.sealed.add(_sha(path))
        if edit == "status":
            m["status"] = "interrupted" if m.get("status") == "complete" else "complete"
        elif edit == "version dropped":
            m.pop("jax", None)
        elif edit == "format 2":
            m["format"] = 2
            m.pop("digest", None)
        else:
            counts = m.get("counts") if isinstance(m.get("counts"), dict) else {}
            m["counts"] = {**counts, "rows": int(counts.get("rows") or 0) + 1}
        try:
            path.write_text(json.dumps(m, indent=2))
        except OSError:
            return
        if _sha(path) in self.sealed:  # an edit undone by the next: mcjax's bytes again
            self.damaged.pop(path, None)
        else:
            self.damaged[path] = _sha(path)

    # ----------------------------------------------------------------------- invariants

    @invariant()
    def user_files_are_intact(self):
        for p, h in self.sources.items():
            assert p.is_file() and not p.is_symlink(), f"the user's {p.name} is gone"
            assert _sha(p) == h, f"the user's {p.name} was changed"
        for p, (how, ident) in self.planted.items():
            rel = p.relative_to(self.base)
            if how == "hardlink":  # the user's bytes are in the other name, checked above
                continue
            if how.startswith("symlink"):
                assert p.is_symlink() and os.readlink(p) == ident, (
                    f"the user's link {rel} was moved or replaced")
            else:
                assert p.is_file() and not p.is_symlink() and _sha(p) == ident, (
                    f"the user's file {rel} was moved or replaced")

    @invariant()
    def loaded_rows_are_this_runs(self):
        man = self._manifest()
        if man is None:
            return
        kind = man.get("kind") or "run"
        ref = self.world.ref.get(kind)
        assert ref is not None, f"a manifest of kind {kind!r}"
        try:
            df = mcjax.load(self.out)
        except (OutputError, OSError, ValueError):
            return  # refused: nothing was reported
        rows = _comparable(df)
        dup = rows.index[rows.index.duplicated()]
        assert not len(dup), f"load gives row {dup[0]} twice"
        extra = rows.index.difference(ref.index)
        assert not len(extra), f"load gives rows outside this {kind}: {list(extra[:3])}"
        _same_values(rows, ref, f"load of a {kind}")


def _leftover_note(line: str) -> bool:
    """A note on a staging folder an interrupted --overwrite left beside the output."""
    return line.startswith("note: ") and ("--overwrite" in line or "swap into" in line)


def _ino(p: Path) -> int | None:
    try:
        return p.stat().st_ino
    except OSError:
        return None


def _side(part: Path) -> Path:
    return part.with_name(f".{part.name}.sha256")


def _machine(world: World, profile: str) -> None:
    OutputFolder.world = world
    run_state_machine_as_test(OutputFolder, settings=settings.get_profile(profile))


def test_the_output_folder_survives_random_steps(world):
    _machine(world, "output-fast")


@pytest.mark.slow
def test_the_output_folder_survives_many_random_steps(world):
    _machine(world, "output-long")
