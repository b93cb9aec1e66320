"""Outputs of a study: Hive-partitioned parquet datasets of episode rows and (optionally)
per-step traces, and a manifest with full provenance. Every file is written to a temp file
and renamed; nothing partial is ever left under its final name.

Layout of ``DIR``::

    manifest.json                          resolved sweep, inputs by content hash, versions,
                                           git commit, host, counts, status
    episodes/planner=NAME/part-*.parquet   one row per (point, planner, episode)
    steps/planner=NAME/part-*.parquet      with --traces: one row per step, with point and
                                           episode columns
    episodes.csv                           with --format csv
    .mcjax.lock                            held (flock) by the run writing DIR

Safety rules (each a precondition checked before anything is touched):

- a directory mcjax did not write (no manifest.json) is never resumed, overwritten or
  written into; a non-empty one is refused;
- one run per directory at a time: an exclusive lock on ``DIR/.mcjax.lock`` for the whole
  run, naming the holder's pid and host; a stale lock left by a dead run is taken over
  and reported;
- ``--overwrite`` builds the new output beside the old one (``.DIR.mcjax-new``) and swaps
  them only when the run completes (an atomic exchange where the OS has one); an
  interrupted or failed overwrite leaves the old output as it was. Files in DIR that mcjax
  did not write are carried over into the new output;
- ``--resume`` continues only the same sweep with the same inputs (every input file by
  content hash, and mcjax's own code), and recomputes the rows of an unreadable part file,
  which it sets aside as ``*.corrupt``.

Resume: completed (point, planner, episode) keys are read back from the parts; when a run
completes, each planner's episode parts are compacted into one file sorted by (point,
episode), so an interrupted-then-resumed run ends with the same dataset as an uninterrupted
one; trace parts are merged into one file per planner.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import functools
import hashlib
import json
import logging
import os
import platform
import shutil
import socket
import subprocess
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pandas as pd

__all__ = ["OutputDir", "OutputError", "load", "load_traces", "provenance", "atomic_write",
           "file_sha256", "code_fingerprint", "read_manifest", "MANIFEST"]

log = logging.getLogger("mcjax")

KEY = ["point", "planner", "episode"]
MANIFEST = "manifest.json"
LOCK = ".mcjax.lock"
COMPACT_PART = "part-0000000000.parquet"  # sorts first: its rows win over duplicates
# what a run writes into DIR; anything else there is the user's and is never removed
OWN_ENTRIES = {MANIFEST, "episodes", "steps", "episodes.csv", "summary.png", LOCK}


class OutputError(RuntimeError):
    """A problem with the output directory (exists, unwritable, not a study, in use)."""


def _umask() -> int:
    m = os.umask(0)
    os.umask(m)
    return m


_UMASK = _umask()


def atomic_write(path: Path, write) -> None:
    """Call ``write(tmp_path)`` then rename onto ``path``; nothing partial is left behind."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp creates 0600; give the usual permissions
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def check_writable(path: Path, what: str) -> None:
    """Fail now, before any work, if a file cannot be created at ``path`` (its directory
    missing, not a directory, read-only; as root too)."""
    parent = Path(path).parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=parent, prefix=".mcjax-probe.", suffix=".tmp")
        os.close(fd)
        os.unlink(tmp)
    except OSError as e:
        raise OutputError(f"{what} {str(path)!r}: not writable ({e.strerror})") from None


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@functools.cache
def code_fingerprint() -> str:
    """sha256 of mcjax's own source and data files: results depend on the code too, so a
    resume never mixes rows computed by different code."""
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file() and p.suffix in (".py", ".csv") and "__pycache__" not in p.parts:
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def _git_commit() -> str | None:
    try:
        here = Path(__file__).resolve().parent
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True,
                             text=True, timeout=5)
        return out.stdout.strip() or None if out.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        return None


def provenance() -> dict[str, Any]:
    """Versions and host facts (no JAX import here: workers never need it)."""
    import importlib.metadata as md

    def ver(pkg):
        try:
            return md.version(pkg)
        except md.PackageNotFoundError:
            return None

    return {
        "mcjax": ver("mcjax"), "git_commit": _git_commit(), "code_sha256": code_fingerprint(),
        "python": platform.python_version(), "jax": ver("jax"), "casadi": ver("casadi"),
        "numpy": ver("numpy"), "pandas": ver("pandas"), "pyarrow": ver("pyarrow"),
        "host": socket.gethostname(), "platform": platform.platform(),
    }


def read_manifest(root: str | Path) -> dict[str, Any] | None:
    """The manifest of an output directory, None if it has none."""
    p = Path(root) / MANIFEST
    if not p.is_file():
        return None
    try:
        data = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise OutputError(f"{str(p)!r}: unreadable manifest ({e})") from None
    if not isinstance(data, dict) or "sweep" not in data:
        raise OutputError(f"{str(p)!r}: not an mcjax manifest")
    return data


# ----------------------------------------------------------------------------- locking


class DirLock:
    """An exclusive ``flock`` on ``DIR/.mcjax.lock`` holding the holder's pid, host and start
    time. The OS releases it when the holder dies; the text it leaves behind then marks the
    lock as stale. The file is never unlinked (that would race with a waiting run)."""

    def __init__(self, root: Path):
        self.path = Path(root) / LOCK
        self.fd: int | None = None
        self.stale: str | None = None

    def acquire(self, what: str) -> None:
        import fcntl

        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666 & ~_UMASK)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            holder = os.pread(fd, 4096, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            if e.errno in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                raise OutputError(f"{what}: in use by another mcjax run ({holder}); one run "
                                  "per output directory at a time") from None
            raise OutputError(f"{what}: cannot lock ({e.strerror})") from None
        old = os.pread(fd, 4096, 0).decode(errors="replace").strip()
        self.stale = old or None
        text = (f"pid {os.getpid()} on host {socket.gethostname()}, since "
                f"{datetime.now(UTC).isoformat(timespec='seconds')}\n").encode()
        os.ftruncate(fd, 0)
        os.pwrite(fd, text, 0)
        self.fd = fd

    def release(self) -> None:
        if self.fd is None:
            return
        import fcntl

        with contextlib.suppress(OSError):
            os.ftruncate(self.fd, 0)  # an empty lock file: released cleanly
        fcntl.flock(self.fd, fcntl.LOCK_UN)
        os.close(self.fd)
        self.fd = None


def _exchange(a: Path, b: Path) -> None:
    """Swap two directories: atomically with renameat2(RENAME_EXCHANGE) on Linux, else by
    two renames (a crash between them leaves both under their temporary names)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        fn = None
    if fn is not None:
        at_fdcwd, rename_exchange = -100, 2
        if fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
            return
    tmp = a.with_name(a.name + ".mcjax-swap")
    os.rename(a, tmp)
    os.rename(b, a)
    os.rename(tmp, b)


# ----------------------------------------------------------------------------- output dir


class OutputDir:
    """The output directory of one study run.

    Construction touches nothing. :meth:`check` verifies every precondition; :meth:`open`
    takes the lock and creates what the run writes into (``self.work``: DIR itself, or the
    staging directory of an overwrite); :meth:`finish` completes it; :meth:`abort` undoes a
    run that must not leave anything behind; :meth:`close` releases the locks.
    """

    def __init__(self, root: str | Path, resume: bool = False, overwrite: bool = False):
        self.root = Path(root)
        self.resume, self.overwrite = resume, overwrite
        self.work = self.root
        self._locks: list[DirLock] = []
        self._created = False
        self._fresh = True  # DIR empty or absent before this run
        self._part = int(time.time() * 1e3) % 10**10
        self._trace_parts = 0

    @property
    def episodes_dir(self) -> Path:
        return self.work / "episodes"

    @property
    def steps_dir(self) -> Path:
        return self.work / "steps"

    @property
    def staging(self) -> Path:
        return self.root.parent / f".{self.root.name}.mcjax-new"

    # ------------------------------------------------------------------ preconditions
    def check(self) -> dict[str, Any] | None:
        """Every precondition of this run; returns the existing manifest (resume) or None."""
        r = self.root
        if self.resume and self.overwrite:
            raise OutputError("--resume and --overwrite: choose one")
        if r.exists() and not r.is_dir():
            raise OutputError(f"--out {str(r)!r}: exists and is not a directory")
        entries = [p.name for p in r.iterdir()] if r.is_dir() else []
        self._fresh = not [e for e in entries if e != LOCK]
        manifest = None
        if not self._fresh:
            manifest = read_manifest(r)
            if manifest is None:
                raise OutputError(
                    f"--out {str(r)!r}: exists, is not empty and is not an mcjax output "
                    f"(no {MANIFEST}); mcjax never writes into it (choose another --out)")
            if not (self.resume or self.overwrite):
                raise OutputError(f"--out {str(r)!r}: exists and is not empty (use --resume "
                                  "to continue it or --overwrite to replace it)")
        check_writable(r / ".probe" if r.is_dir() else r, "--out")
        if self.overwrite and not self._fresh:
            check_writable(self.staging, "--out (the new output is built beside the old one)")
            if self.staging.exists() and read_manifest(self.staging) is None and any(
                    p.name != LOCK for p in self.staging.iterdir()):
                raise OutputError(f"{str(self.staging)!r}: exists and is not mcjax's staging "
                                  "directory (remove it yourself)")
        return manifest if self.resume else None

    # ------------------------------------------------------------------ life cycle
    def open(self) -> None:
        """Lock DIR, prepare the directory the rows go to."""
        self._created = not self.root.exists()
        self.root.mkdir(parents=True, exist_ok=True)
        self._lock(self.root, f"--out {str(self.root)!r}")
        if self.overwrite and not self._fresh:
            st = self.staging
            if st.exists():  # left by an interrupted overwrite: mcjax's own, unlocked
                self._lock(st, f"{str(st)!r}")
                shutil.rmtree(st)
            st.mkdir()
            self._lock(st, f"{str(st)!r}")
            self.work = st
        for stale in self.work.rglob(".*.tmp"):  # a write interrupted by a kill
            stale.unlink()

    def _lock(self, d: Path, what: str) -> None:
        lock = DirLock(d)
        lock.acquire(what)
        if lock.stale:
            log.warning("%s: took over a stale lock (%s; that run ended without releasing "
                        "it)", what, lock.stale)
        self._locks.append(lock)

    def finish(self) -> None:
        """The run completed: an overwrite swaps the new output in, carrying over any file
        mcjax did not write, and removes the old one."""
        if self.work != self.root:
            for p in self.root.iterdir():
                if p.name not in OWN_ENTRIES and not (self.work / p.name).exists():
                    os.rename(p, self.work / p.name)
            _exchange(self.root, self.work)
            shutil.rmtree(self.work)  # the old output, now under the staging name
            self.work = self.root

    def abort(self, wrote_rows: bool) -> None:
        """A run that failed or was interrupted: an overwrite's staging directory is removed
        (DIR stays as it was); a fresh DIR without rows is removed again."""
        if self.work != self.root:
            shutil.rmtree(self.work, ignore_errors=True)
            self.work = self.root
        elif self._fresh and not wrote_rows:
            for name in (MANIFEST, "episodes", "steps"):
                p = self.root / name
                if p.is_dir():
                    shutil.rmtree(p, ignore_errors=True)
                elif p.exists():
                    p.unlink()
            if self._created:
                self.close()
                with contextlib.suppress(OSError):
                    (self.root / LOCK).unlink()
                    self.root.rmdir()

    def close(self) -> None:
        for lock in reversed(self._locks):
            lock.release()
        self._locks.clear()

    # ------------------------------------------------------------------ manifest
    def read_manifest(self) -> dict[str, Any] | None:
        return read_manifest(self.work)

    def write_manifest(self, manifest: dict[str, Any]) -> None:
        text = json.dumps(manifest, indent=2, default=str)
        atomic_write(self.work / MANIFEST, lambda t: Path(t).write_text(text))

    # ------------------------------------------------------------------ episodes
    def done_keys(self) -> set[tuple[int, str, int]]:
        """Keys of the rows already written; an unreadable part is set aside (renamed to
        ``*.corrupt``) and its rows are recomputed."""
        df = _read_parts(self.episodes_dir, on_bad="quarantine")
        if df.empty:
            return set()
        return set(zip(df["point"].astype(int), df["planner"].astype(str),
                       df["episode"].astype(int), strict=True))

    def write_rows(self, rows: list[dict[str, Any]], metadata: dict[str, str],
                   traces: list[pd.DataFrame] | None = None) -> None:
        """Append episode rows as new part files (one per planner), atomically; their traces
        first, so that an episode counted done always has its trace."""
        if traces:
            self._write_traces(traces, metadata)
        if not rows:
            return
        df = pd.DataFrame(rows)
        for planner, part in df.groupby("planner", sort=True):
            self._part += 1
            path = self.episodes_dir / f"planner={planner}" / f"part-{self._part:010d}.parquet"
            _write_parquet(part.drop(columns=["planner"]), path, metadata)

    def _write_traces(self, traces: list[pd.DataFrame], metadata: dict[str, str]) -> None:
        df = pd.concat(traces, ignore_index=True)
        for planner, part in df.groupby("planner", sort=True):
            self._part += 1
            path = self.steps_dir / f"planner={planner}" / f"part-{self._part:010d}.parquet"
            _write_parquet(part.drop(columns=["planner"]), path, metadata)

    def read_episodes(self) -> pd.DataFrame:
        return _read_parts(self.episodes_dir)

    def compact(self, metadata: dict[str, str]) -> pd.DataFrame:
        """One sorted file per planner (the reader has dropped duplicate keys already), and
        the trace parts merged into one file per planner."""
        df = self.read_episodes()
        if df.empty:
            return df
        df = df.sort_values(KEY, kind="stable").reset_index(drop=True)
        for planner, part in df.groupby("planner", sort=True):
            d = self.episodes_dir / f"planner={planner}"
            target = d / COMPACT_PART
            # the compacted file replaces any earlier one atomically *before* the parts it
            # contains are removed: a kill in between leaves duplicates, which readers drop,
            # never a loss
            _write_parquet(part.drop(columns=["planner"]).reset_index(drop=True), target,
                           metadata)
            for p in d.glob("part-*.parquet"):
                if p != target:
                    p.unlink()
        for d in sorted(self.steps_dir.glob("planner=*")):
            _merge_trace_parts(d, metadata)
        return load(self.work)

    def write_csv(self, df: pd.DataFrame) -> None:
        atomic_write(self.work / "episodes.csv", lambda t: df.to_csv(t, index=False))


def _write_parquet(df: pd.DataFrame, path: Path, metadata: dict[str, str]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pandas(df, preserve_index=False)
    meta = dict(table.schema.metadata or {})
    meta.update({k.encode(): v.encode() for k, v in metadata.items()})
    table = table.replace_schema_metadata(meta)
    atomic_write(path, lambda t: pq.write_table(table, t))


def _merge_trace_parts(d: Path, metadata: dict[str, str]) -> None:
    """Stream a planner's trace parts into one file (one part in memory at a time), keeping
    the first copy of an episode written twice (a resume after a kill between a trace part
    and its episode rows)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    parts = sorted(d.glob("part-*.parquet"))
    if len(parts) <= 1:
        return
    target = d / COMPACT_PART
    seen: set[tuple[int, int]] = set()
    # one schema for all parts: a column that was all-null in one part has another type in
    # the next (permissive promotion: null -> bool, int -> float, ...)
    schemas = [pq.read_schema(p).remove_metadata() for p in parts]
    schema = pa.unify_schemas(schemas, promote_options="permissive")
    names = schema.names
    meta = {k.encode(): v.encode() for k, v in metadata.items()}
    schema = schema.with_metadata(meta)

    def write(tmp):
        with pq.ParquetWriter(tmp, schema) as writer:
            for p in parts:
                t = pq.read_table(p)
                keys = list(zip(t["point"].to_pylist(), t["episode"].to_pylist(), strict=True))
                new = {k for k in set(keys) if k not in seen}
                keep = pa.array([k in new for k in keys])
                seen.update(new)
                t = t.filter(keep)
                for name in names:  # a column missing from this part: all null
                    if name not in t.column_names:
                        t = t.append_column(name, pa.nulls(len(t), schema.field(name).type))
                t = t.select(names)
                writer.write_table(t.cast(schema.remove_metadata()).replace_schema_metadata(meta))

    atomic_write(target, write)
    for p in parts:
        if p != target:
            p.unlink()


def _read_parts(episodes_dir: Path, on_bad: str = "raise") -> pd.DataFrame:
    """All part files of the Hive-partitioned dataset, with the ``planner`` column back.

    An unreadable part (a truncated file) raises :class:`OutputError` naming it, or with
    ``on_bad = "quarantine"`` is renamed to ``*.corrupt`` so that its rows are recomputed.
    """
    frames = []
    for p in sorted(episodes_dir.glob("planner=*/part-*.parquet")):
        try:
            df = pd.read_parquet(p)
        except Exception as e:  # noqa: BLE001 - pyarrow raises several kinds
            if on_bad == "quarantine":
                p.rename(p.with_name(p.name + ".corrupt"))
                log.warning("%s: unreadable (%s); set aside as %s.corrupt, its rows are "
                            "recomputed", p, type(e).__name__, p.name)
                continue
            raise OutputError(f"{str(p)!r}: unreadable part file ({type(e).__name__}); "
                              "`mcjax run ... --resume` sets it aside and recomputes its "
                              "rows") from None
        df["planner"] = p.parent.name.split("=", 1)[1]
        frames.append(df)
    if not frames:
        return pd.DataFrame()
    return pd.concat(frames, ignore_index=True).drop_duplicates(KEY, keep="first")


def load(root: str | Path) -> pd.DataFrame:
    """A study's episode rows as one DataFrame (``mcjax.load``), sorted by point, planner,
    episode, with those three columns first."""
    root = Path(root)
    if not (root / "episodes").is_dir():
        raise OutputError(f"{str(root)!r}: no episodes/ dataset (not an mcjax output directory)")
    out = _read_parts(root / "episodes")
    if out.empty:
        return out
    cols = KEY + [c for c in out.columns if c not in KEY]
    return out[cols].sort_values(KEY, kind="stable").reset_index(drop=True)


def load_traces(root: str | Path, planner: str | list[str] | None = None,
                episodes: list[int] | range | int | None = None,
                points: list[int] | int | None = None,
                columns: list[str] | None = None) -> pd.DataFrame:
    """Per-step traces of a study run with ``--traces`` (``mcjax.load_traces``), one row
    per (point, planner, episode, k), filtered by planner / episodes / points with the
    filters pushed down to pyarrow (only the matching row groups are read)."""
    import pyarrow.dataset as ds

    d = Path(root) / "steps"
    if not d.is_dir():
        raise OutputError(f"{str(root)!r}: no steps/ dataset (run the study with --traces)")
    import pyarrow as pa

    dataset = ds.dataset(d, format="parquet", partitioning="hive",
                         exclude_invalid_files=True)
    # the planners' files may differ in a column's type (all-null in one, bool in another):
    # read them with one permissively unified schema
    parts = [f.physical_schema.remove_metadata() for f in dataset.get_fragments()]
    if parts:
        unified = pa.unify_schemas([*parts, pa.schema([("planner", pa.string())])],
                                   promote_options="permissive")
        dataset = ds.dataset(d, format="parquet", schema=unified,
                             partitioning=ds.partitioning(pa.schema([("planner",
                                                                      pa.string())]),
                                                          flavor="hive"),
                             exclude_invalid_files=True)
    flt = None

    def both(a, b):
        return b if a is None else a & b

    for name, val in (("planner", planner), ("episode", episodes), ("point", points)):
        if val is None:
            continue
        vals = [val] if isinstance(val, (int, str)) else list(val)
        flt = both(flt, ds.field(name).isin(vals))
    cols = None if columns is None else list(dict.fromkeys([*KEY, "k", *columns]))
    df = dataset.to_table(filter=flt, columns=cols).to_pandas()
    if df.empty:
        return df
    df["planner"] = df["planner"].astype(str)
    df = df.drop_duplicates([*KEY, "k"], keep="first")
    order = [*KEY, "k"] + [c for c in df.columns if c not in (*KEY, "k")]
    return df[order].sort_values([*KEY, "k"], kind="stable").reset_index(drop=True)
