"""Outputs of a study: Hive-partitioned parquet datasets of episode rows and (optionally)
per-step traces, and a manifest with full provenance (docs/design.md §4.4).

Layout of ``DIR``::

    manifest.json                          kind, run id, resolved sweep, inputs by content
                                           hash, versions, git commit, host, counts, status,
                                           output options, the names it wrote, its digest
    episodes/planner=NAME/part-*.parquet   one row per (point, planner, episode)
    episodes/planner=NAME/.part-*.sha256   the checksum of each part (sha256 and size)
    steps/planner=NAME/part-*.parquet      with --traces: one row per step, with point and
                                           episode columns (and their checksums)
    episodes.csv                           with --format csv
    summary.png / estimate.png             the figure of a run / of an estimate
    quarantine/                            parts that failed their checksum or belong to
                                           another output, and rows outside the sweep, set
                                           aside (never read, never deleted)
    .mcjax.lock                            held (flock) by the run writing DIR

The rules (docs/design.md §4.4; each a precondition checked before anything is touched):

- nothing is written through a name mcjax did not create: every file is created new and
  renamed into place; the lock is created exclusively or reopened without following a link,
  and only if it is a regular file with one name holding an mcjax lock's text; a name of
  mcjax's list that the manifest does not record (``entries``) is the user's, never written
  or moved; inside the recorded entries a link or a user's entry is refused before anything
  moves. ``--out`` is resolved (symbolic links, ``..``) before anything is named; a
  directory mcjax did not write (no manifest) is never resumed, overwritten or written into.
- one run per directory at a time: an exclusive lock on ``DIR/.mcjax.lock`` naming the
  holder's pid and host; a stale lock left by a dead run is taken over and reported.
- ``--overwrite`` builds the new output beside the old one (``.DIR.mcjax-new``, or a
  fixed-length name when that would be too long; never inside it) and, once complete, swaps
  the old output's recorded entries only: they move into the staging folder (the manifest
  first, so DIR is never a mix of two runs), the new ones into DIR (the manifest last). A
  journal in the staging folder, naming what moves, lets the next run finish a swap that a
  kill interrupted; a staging folder left by a killed build is reported and removed by the
  next ``--overwrite`` only when it holds nothing but mcjax's own files.
- every byte read back is verified: each parquet file has a checksum recorded when it was
  written (before it got its final name) and checked when it is read, and carries its
  output's identity (run id, kind, seed, configs, planner), compared with the manifest's; the
  manifest carries its own digest; the rows are counted against the manifest's episodes. A
  part that fails is named in one line, and ``--resume`` sets it aside in ``quarantine/``
  and recomputes its rows.
- one output kind per directory (``run``, ``estimate``), named by the manifest and checked
  by every command first.
- an OSError while reading an output is one line naming the path, never a partial answer.
- temp files are named ``.NAME.mcjax-*.tmp``; only those are cleaned up.

Resume: completed (point, planner, episode) keys are read back from the verified parts;
when a run completes, each planner's episode parts are compacted into one file sorted by
(point, episode), so an interrupted-then-resumed run ends with the same dataset as an
uninterrupted one; trace parts are merged into one file per planner.
"""

from __future__ import annotations

import contextlib
import errno
import functools
import hashlib
import json
import logging
import os
import platform
import re
import socket
import stat
import subprocess
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pandas as pd

__all__ = ["OutputDir", "OutputError", "CorruptFile", "load", "load_traces", "provenance",
           "atomic_write", "file_sha256", "code_fingerprint", "read_manifest", "leftovers",
           "resource_named", "MANIFEST", "FORMAT", "DEPENDENCIES"]

log = logging.getLogger("mcjax")

KEY = ["point", "planner", "episode"]
MANIFEST = "manifest.json"
LOCK = ".mcjax.lock"
QUARANTINE = "quarantine"
# 3: the manifest carries its digest and every part its output's identity; 2: every parquet
# file has a checksum; 1 (no "format" key): none
FORMAT = 3
IDENTITY = "mcjax.identity"  # the parquet metadata key of a part's identity
COMPACT_PART = "part-0000000000.parquet"  # sorts first: its rows win over duplicates
TMP_TAG = ".mcjax-"  # atomic_write's temp files are named .NAME.mcjax-XXXXXXXX.tmp
SWAP_JOURNAL = ".mcjax-swap"  # in a staging folder: the swap into DIR is under way
OLD = ".mcjax-old"  # in a staging folder: the old output's entries, removed after the swap
# every name an output of mcjax may hold in DIR; which of them an output holds is recorded
# in its manifest ("entries"): a name it does not record is the user's and is never touched
FIGURES = {"run": "summary.png", "estimate": "estimate.png"}
# the figures drawn into an output before its manifest completes (mcjax run's and mcjax
# estimate's), whose digests the manifest records ("figures")
DIGESTED_FIGURES = {"summary.png", "estimate.png"}
OWN_ENTRIES = {MANIFEST, "episodes", "steps", "episodes.csv", QUARANTINE, LOCK,
               *FIGURES.values()}
KINDS = ("run", "estimate")
DATASETS = ("episodes", "steps")
# the packages whose versions shape the results: a resume refuses to mix them
DEPENDENCIES = ("mcjax", "python", "jax", "jaxlib", "casadi", "numpy", "scipy", "pandas",
                "pyarrow", "osqp", "qpsolvers", "daqp")


# errno -> the resource of the system an OSError names (docs/design.md §4.4: a limit ends in
# one line that names it)
RESOURCES = {errno.EFBIG: "the file-size limit (ulimit -f)",
             errno.ENOSPC: "no space left on the device",
             errno.EDQUOT: "the disk quota",
             errno.ENOMEM: "out of memory (ulimit -v or the machine's memory)",
             errno.EMFILE: "the open-files limit (ulimit -n)",
             errno.EAGAIN: "the process or thread limit (ulimit -u) or memory"}


def resource_named(e: BaseException) -> str | None:
    """The resource of the system that the OSError ``e`` names (None: none of them)."""
    return RESOURCES.get(getattr(e, "errno", None))


class OutputError(RuntimeError):
    """A problem with the output directory (exists, unwritable, not a study, in use)."""


class CorruptFile(OutputError):
    """A file mcjax wrote that fails its checksum or cannot be parsed."""

    def __init__(self, path: Path, reason: str):
        self.path, self.reason = Path(path), reason
        super().__init__(f"{str(path)!r}: {reason}; `mcjax run ... --resume` (or `mcjax "
                         "estimate ... --resume`) sets it aside and recomputes its rows")


def _umask() -> int:
    """The process umask, read without changing it (another thread may create files)."""
    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    return 0o022


_UMASK = _umask()


def atomic_write(path: Path, write, before_rename=None) -> None:
    """Call ``write(tmp_path)``, then ``before_rename(tmp_path)`` if given, then rename onto
    ``path``; nothing partial is left behind under ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}{TMP_TAG}", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp creates 0600; give the usual permissions
        if before_rename is not None:
            before_rename(tmp)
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


@functools.cache
def versions() -> dict[str, str | None]:
    """The versions of :data:`DEPENDENCIES` in this process (no import of any of them)."""
    import importlib.metadata as md

    def ver(pkg):
        if pkg == "python":
            return platform.python_version()
        try:
            return md.version(pkg)
        except md.PackageNotFoundError:
            return None

    return {p: ver(p) for p in DEPENDENCIES}


@functools.cache
def worker_fingerprint() -> str:
    """What a worker computes with: mcjax's code and the dependency versions, hashed. Every
    result carries it, so that rows of a worker running other code are never mixed in."""
    h = hashlib.sha256(code_fingerprint().encode())
    h.update(json.dumps(versions(), sort_keys=True).encode())
    return h.hexdigest()


def provenance() -> dict[str, Any]:
    """Versions and host facts (no JAX import here: workers never need it)."""
    return {**versions(), "git_commit": _git_commit(), "code_sha256": code_fingerprint(),
            "host": socket.gethostname(), "platform": platform.platform()}


# the manifest's fields that mcjax reads back, with their types
_MANIFEST_TYPES = {"sweep": dict, "points": list, "status": str, "counts": dict,
                   "inputs": dict, "format": int, "options": dict, "entries": list,
                   "kind": str, "figures": dict}


def output_entries(kind: str, options: dict, figures=()) -> list[str]:
    """The names an output of ``kind`` with ``options`` (traces, format) writes into DIR,
    its ``figures`` included."""
    names = {MANIFEST, "episodes", QUARANTINE, LOCK, *figures}
    if options.get("traces"):
        names.add("steps")
    if options.get("format") == "csv":
        names.add("episodes.csv")
    return sorted(names)


def recorded_entries(manifest: dict) -> set[str]:
    """The names of DIR that ``manifest``'s output wrote (an older manifest records none:
    those its kind and options write)."""
    rec = manifest.get("entries")
    if isinstance(rec, list):
        return {n for n in rec if n in OWN_ENTRIES}
    kind = manifest.get("kind", "run")
    return set(output_entries(kind, manifest.get("options") or {},
                              [FIGURES[kind]] if kind in FIGURES else []))


def manifest_digest(data: dict) -> str:
    """sha256 of a manifest's content (its ``digest`` field left out), keys sorted."""
    body = {k: v for k, v in data.items() if k != "digest"}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":"),
                                     default=str).encode()).hexdigest()


def sealed(manifest: dict) -> dict:
    """``manifest`` as mcjax writes it: plain JSON values and its digest, which a reader
    checks (an edited status, format, version or a dropped field is noticed)."""
    data = json.loads(json.dumps({k: v for k, v in manifest.items() if k != "digest"},
                                 default=str))
    data["digest"] = manifest_digest(data)
    return data


def identity(manifest: dict) -> dict[str, Any]:
    """What every part of an output carries (its parquet metadata, with its planner) and
    every reader compares with the manifest: the run id, the output kind, the seed and the
    hash of the points' configs (docs/design.md §4.4)."""
    configs = [str(p.get("config_hash")) for p in manifest.get("points") or []
               if isinstance(p, dict)]
    return {"run_id": manifest.get("run_id"), "kind": manifest.get("kind", "run"),
            "seed": manifest.get("master_seed"),
            "config": hashlib.sha256("\n".join(configs).encode()).hexdigest()}


def read_manifest(root: str | Path) -> dict[str, Any] | None:
    """The manifest of an output directory, None if it has none; an unreadable or invalid
    one is an :class:`OutputError` that says what to do."""
    p = Path(root) / MANIFEST
    try:
        if not p.is_file():
            return None
    except OSError as e:
        raise unreadable(p, e) from None
    way = ("if this is an mcjax output, restore manifest.json from a copy; otherwise choose "
           "another --out")
    try:
        data = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise OutputError(f"{str(p)!r}: unreadable manifest ({type(e).__name__}); {way}"
                          ) from None
    if not isinstance(data, dict) or "sweep" not in data:
        raise OutputError(f"{str(p)!r}: not an mcjax manifest; {way}")
    for k, t in _MANIFEST_TYPES.items():
        if k in data and not isinstance(data[k], t) or (t is int and isinstance(data.get(k),
                                                                                bool)):
            raise OutputError(f"{str(p)!r}: invalid manifest ({k} = "
                              f"{str(data[k])[:40]!r} is not a {t.__name__}); {way}")
    fmt = data.get("format", 1)
    if fmt > FORMAT:
        raise OutputError(f"{str(p)!r}: written by a newer mcjax (format {fmt}; this one "
                          f"reads {FORMAT} and older)")
    if "digest" in data:
        if data["digest"] != manifest_digest(data):
            raise OutputError(f"{str(p)!r}: changed after mcjax wrote it (its digest does not "
                              f"match its content: an edited field); {way}")
    elif fmt >= 3:
        raise OutputError(f"{str(p)!r}: its digest is missing (format {fmt} records one); "
                          f"{way}")
    return data


def read_run_manifest(root: str | Path, where: str, reader: str) -> dict[str, Any]:
    """The manifest of the `mcjax run` output ``root`` that a command reads (``mcjax episode
    --from``, ``mcjax export``), or one :class:`mcjax.config.ConfigError` line: not a folder,
    no manifest, or an output of another kind. ``where`` names the folder in the message,
    ``reader`` says what reads it."""
    from mcjax.config import ConfigError

    if not Path(root).is_dir():
        raise ConfigError(f"{where}: not a folder")
    manifest = read_manifest(root)
    if manifest is None:
        raise ConfigError(f"{where}: no manifest.json (not an mcjax run)")
    if manifest.get("kind", "run") != "run":
        raise ConfigError(f"{where}: an output of `mcjax {manifest['kind']}`; {reader} "
                          "`mcjax run` outputs")
    return manifest


# ----------------------------------------------------------------------------- checksums


def _sidecar(path: Path) -> Path:
    return path.with_name(f".{path.name}.sha256")


def _digest_bytes(data: bytes) -> str:
    return f"{hashlib.sha256(data).hexdigest()} {len(data)}"


def _digest_file(path: str | Path) -> str:
    return f"{file_sha256(path)} {os.path.getsize(path)}"


_DIGEST = re.compile(r"[0-9a-f]{64} [0-9]+")


def _accepted(path: Path) -> set[str] | None:
    """The digests a file may have (None: no checksum file)."""
    side = _sidecar(path)
    try:
        text = side.read_text()
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError):
        return set()
    return {ln for ln in text.splitlines() if _DIGEST.fullmatch(ln)}


def _write_checked(path: Path, write) -> None:
    """Write ``path`` atomically with its checksum. The checksum file names both the old and
    the new digest while the file is renamed into place, then the new one only: a kill at
    any point leaves a file that matches its checksum file."""
    def record(tmp):
        new = _digest_file(tmp)
        old = _accepted(path) if path.exists() else None
        keep = sorted((old or set()) | {new})
        atomic_write(_sidecar(path), lambda t: Path(t).write_text("\n".join(keep) + "\n"))
        record.new = new

    atomic_write(path, write, before_rename=record)
    atomic_write(_sidecar(path), lambda t: Path(t).write_text(record.new + "\n"))


def _verify_bytes(path: Path, data: bytes) -> None:
    ok = _accepted(path)
    if ok is None:
        raise CorruptFile(path, "no checksum recorded (not written completely by mcjax)")
    if _digest_bytes(data) not in ok:
        raise CorruptFile(path, "fails its checksum (the file changed after mcjax wrote it)")


def verify_file(path: Path) -> None:
    """Check a file against its checksum without reading it into memory."""
    ok = _accepted(path)
    if ok is None:
        raise CorruptFile(path, "no checksum recorded (not written completely by mcjax)")
    try:
        digest = _digest_file(path)
    except OSError as e:
        raise unreadable(path, e) from None
    if digest not in ok:
        raise CorruptFile(path, "fails its checksum (the file changed after mcjax wrote it)")


def unreadable(path: Path, e: OSError) -> OutputError:
    """An OSError while reading an output, as one line naming the path (docs/design.md
    §4.4: unreadable is an error, never a part left out)."""
    return OutputError(f"{str(getattr(e, 'filename', None) or path)!r}: cannot be read "
                       f"({e.strerror or type(e).__name__}); nothing was read from the output "
                       "(fix its permissions, or restore it from a copy)")


class Expect:
    """What a reader checks each part of an output against: whether the parts carry
    checksums (``verify``), the identity the manifest gives them (None: an older output,
    whose parts carry none; then a part that carries one means its manifest was edited)."""

    def __init__(self, verify: bool, ident: dict | None, manifest_path: Path | None = None):
        self.verify, self.ident, self.manifest_path = verify, ident, manifest_path

    def check(self, path: Path, meta: dict | None) -> None:
        raw = (meta or {}).get(IDENTITY.encode())
        planner = path.parent.name.split("=", 1)[1] if "=" in path.parent.name else None
        if self.ident is None:
            if raw is not None and self.manifest_path is not None:
                raise OutputError(f"{str(self.manifest_path)!r}: records no digest (an older "
                                  "format) but its parts were written by this format: its "
                                  "format or digest was edited; restore manifest.json from a "
                                  "copy")
            return
        try:
            got = json.loads(raw) if raw is not None else None
        except (UnicodeDecodeError, json.JSONDecodeError):
            got = None
        if not isinstance(got, dict):
            raise CorruptFile(path, "carries no identity of this output (not written by its "
                              "run)")
        want = {**self.ident, "planner": planner}
        for k in ("run_id", "kind", "seed", "config", "planner"):
            if got.get(k) != want[k]:
                raise CorruptFile(path, f"belongs to another output ({k} "
                                  f"{str(got.get(k))[:16]!r}, this one's "
                                  f"{str(want[k])[:16]!r})")


def _read_table(path: Path, expect: Expect | bool, columns: list[str] | None = None):
    """A parquet file as a pyarrow Table, verified first (its checksum, then its identity);
    ``expect``: an :class:`Expect`, or whether to verify the checksum only."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    if not isinstance(expect, Expect):
        expect = Expect(bool(expect), None)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise unreadable(path, e) from None
    if expect.verify:
        _verify_bytes(path, data)
    try:
        table = pq.read_table(pa.BufferReader(data), columns=columns)
    except MemoryError:  # pyarrow's ArrowMemoryError too: out of memory, the part intact
        raise
    except Exception as e:  # noqa: BLE001 - pyarrow raises several kinds
        raise CorruptFile(path, f"unreadable part file ({type(e).__name__})") from None
    expect.check(path, table.schema.metadata)
    return table


def _legacy_note(root: Path) -> None:
    log.warning("%s: written by an older mcjax without checksums; read unverified", root)


def _verifies(root: Path, manifest: dict | None) -> bool:
    """Whether the parquet files under ``root`` carry checksums (format 2 and later); a
    manifest that says they do not while they do was edited (a downgrade skips no check)."""
    sums = any(root.glob("*/planner=*/.part-*.sha256"))
    if manifest is None:
        return sums
    if int(manifest.get("format", 1)) < 2 and sums:
        raise OutputError(f"{str(root / MANIFEST)!r}: says its parts carry no checksums "
                          f"(format {manifest.get('format', 1)}) but they do: its format was "
                          "edited; restore manifest.json from a copy")
    return int(manifest.get("format", 1)) >= 2


def expect_of(root: Path, manifest: dict | None) -> Expect:
    """How the parts under ``root`` are checked, from its verified manifest."""
    verify = _verifies(root, manifest)
    if manifest is None or "digest" not in manifest:
        # an older manifest (no digest): its parts carry no identity either, or it was edited
        # (checked before any part is read, so that a resume sets nothing aside)
        if manifest is not None:
            import pyarrow.parquet as pq

            for p in [*part_files(root / "episodes"), *part_files(root / "steps")]:
                try:
                    meta = pq.read_schema(p).metadata or {}
                except MemoryError:
                    raise
                except Exception:  # noqa: BLE001, S112 - a bad part is named when read
                    continue
                Expect(verify, None, root / MANIFEST).check(p, meta)
        return Expect(verify, None, root / MANIFEST if manifest is not None else None)
    return Expect(verify, identity(manifest))


# ----------------------------------------------------------------------------- locking


def _printable(raw: bytes, limit: int = 160) -> str:
    text = raw[:limit].decode(errors="replace")
    text = "".join(c if c.isprintable() else "?" for c in text.strip())
    return (text + ("…" if len(raw) > limit else "")) or "unknown"


_LOCK_TEXT = re.compile(r"pid [0-9]+ on host [^\n]{0,255}, since [0-9T:+\-]+\n?")


def _lock_problem(st: os.stat_result, text: bytes | None) -> str | None:
    """Why a lock file is not one mcjax may reopen and write (None: it is): it must be a
    regular file with a single name (a hard link is another name of a user's file) holding
    nothing or the text of an mcjax lock (docs/design.md §4.4)."""
    if stat.S_ISLNK(st.st_mode):
        return "is a symbolic link"
    if stat.S_ISDIR(st.st_mode):
        return "is a directory"
    if not stat.S_ISREG(st.st_mode):
        return "is not a regular file"
    if st.st_nlink != 1:
        return f"has {st.st_nlink} names (a hard link to another file)"
    if text is not None and text and (len(text) > 4096 or not _LOCK_TEXT.fullmatch(
            text.decode(errors="replace"))):
        return "holds text mcjax did not write"
    return None


def _lock_refusal(what: str, path: Path, problem: str) -> OutputError:
    return OutputError(f"{what}: its lock file {str(path)!r} {problem}; mcjax never writes "
                       "through or replaces it (remove it yourself if no mcjax run uses the "
                       "directory)")


def check_lock_file(path: Path, what: str) -> None:
    """Refuse now, before anything moves, a lock file mcjax would not reopen."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return
    except OSError as e:
        raise _lock_refusal(what, path, f"cannot be examined ({e.strerror})") from None
    text = None
    if stat.S_ISREG(st.st_mode) and st.st_nlink == 1:
        try:
            fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
        except OSError as e:
            raise _lock_refusal(what, path, f"cannot be opened ({e.strerror})") from None
        try:
            text = os.pread(fd, 4097, 0)
        finally:
            os.close(fd)
    problem = _lock_problem(st, text)
    if problem:
        raise _lock_refusal(what, path, problem)


class DirLock:
    """An exclusive ``flock`` on ``DIR/.mcjax.lock`` holding the holder's pid, host and start
    time. The OS releases it when the holder dies; the text it leaves behind then marks the
    lock as stale. The file is created new (exclusively, no link followed); an existing one
    is reopened without following a link and used only if it is a regular file with a
    single name holding an mcjax lock's text (or nothing); it is never unlinked while a run
    may wait on it."""

    def __init__(self, root: Path):
        self.path = Path(root) / LOCK
        self.fd: int | None = None
        self.stale: str | None = None

    def acquire(self, what: str) -> None:
        import fcntl

        base = os.O_RDWR | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC
        try:
            try:
                fd = os.open(self.path, base | os.O_CREAT | os.O_EXCL, 0o666 & ~_UMASK)
            except FileExistsError:
                fd = os.open(self.path, base)
        except OSError as e:
            kind = {errno.ELOOP: "is a symbolic link", errno.EISDIR: "is a directory"}.get(
                e.errno, f"cannot be opened ({e.strerror})")
            raise _lock_refusal(what, self.path, kind) from None
        problem = _lock_problem(os.fstat(fd), None)
        if problem:
            os.close(fd)
            raise _lock_refusal(what, self.path, problem)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            holder = _printable(os.pread(fd, 4096, 0))
            os.close(fd)
            if e.errno in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                raise OutputError(f"{what}: in use by another mcjax run ({holder}); one run "
                                  "per output directory at a time") from None
            raise OutputError(f"{what}: cannot lock ({e.strerror})") from None
        old = os.pread(fd, 4097, 0)
        # checked again under the lock: the file is this one, and holds only a lock's text
        problem = _lock_problem(os.fstat(fd), old)
        if problem:
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)
            raise _lock_refusal(what, self.path, problem)
        self.stale = _printable(old) if old.strip() else None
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


# ----------------------------------------------------------------------------- own entries

_PART = re.compile(r"part-[0-9]+\.parquet")
_OWN_TMP = re.compile(r"\..+" + re.escape(TMP_TAG) + r".+\.tmp")
_QUARANTINED = re.compile(r"\.?(part|outside-sweep)-[0-9]+\.parquet(~[0-9]+)?(\.sha256)?")
_LEGACY_TMP = re.compile(r"\.part-[0-9]+\.parquet\..+\.tmp|part-[0-9]+\.parquet\.corrupt")


def _own_file_in_dataset(name: str) -> bool:
    """A file mcjax writes into ``episodes/planner=X/`` or ``steps/planner=X/``."""
    return bool(_PART.fullmatch(name) or (name.startswith(".") and name.endswith(".sha256")
                                          and _PART.fullmatch(name[1:-7]))
                or _OWN_TMP.fullmatch(name) or _LEGACY_TMP.fullmatch(name))


def _walk_own(root: Path, top_level: bool = True):
    """Split what is under an output (or staging) folder ``root`` into mcjax's own files and
    directories (deepest first) and entries mcjax did not write."""
    own, dirs, foreign = [], [], []

    def dataset(d: Path) -> None:
        for sub in sorted(d.iterdir()):
            if sub.is_dir() and not sub.is_symlink() and sub.name.startswith("planner="):
                for f in sorted(sub.iterdir()):
                    (own if f.is_file() and not f.is_symlink() and _own_file_in_dataset(f.name)
                     else foreign).append(f)
                dirs.append(sub)
            else:
                foreign.append(sub)
        dirs.append(d)

    for e in sorted(root.iterdir()):
        name = e.name
        if e.is_symlink():
            foreign.append(e)
        elif e.is_dir() and name in DATASETS:
            dataset(e)
        elif e.is_dir() and name == QUARANTINE:
            for sub in sorted(e.rglob("*"), reverse=True):
                if sub.is_dir() and not sub.is_symlink():
                    dirs.append(sub)
                else:
                    (own if sub.is_file() and not sub.is_symlink()
                     and (_QUARANTINED.fullmatch(sub.name) or _OWN_TMP.fullmatch(sub.name))
                     else foreign).append(sub)
            dirs.append(e)
        elif e.is_dir() and name == OLD and top_level:
            o, d, f = _walk_own(e, top_level=False)
            own += o
            dirs += d + [e]
            foreign += f
        elif e.is_file() and (name in OWN_ENTRIES or name == SWAP_JOURNAL
                              or _OWN_TMP.fullmatch(name)):
            own.append(e)
        else:
            foreign.append(e)
    return own, dirs, foreign


def _remove_own(root: Path) -> list[Path]:
    """Remove mcjax's own files under ``root`` and the folders left empty, ``root`` too;
    entries mcjax did not write stay where they are and are returned."""
    own, dirs, foreign = _walk_own(root)
    for f in own:
        f.unlink(missing_ok=True)
    for d in [*dirs, root]:
        with contextlib.suppress(OSError):
            d.rmdir()  # only empty ones: a foreign entry keeps its folder
    return foreign


def _name_max(d: Path) -> int:
    """The longest file name (bytes) the file system of ``d`` (or its nearest existing
    ancestor) allows."""
    try:
        while not d.exists() and d.parent != d:
            d = d.parent
        return int(os.pathconf(d, "PC_NAME_MAX"))
    except (OSError, ValueError):
        return 255


def staging_of(root: Path) -> Path:
    """Where an ``--overwrite`` of ``root`` builds its new output: ``.NAME.mcjax-new`` beside
    it, or, when that name is longer than the file system allows, a fixed-length name made
    of the output's name's hash (the staging name never needs more room than the output's)."""
    name = f".{root.name}.mcjax-new"
    if len(name.encode()) > _name_max(root.parent):
        digest = hashlib.sha256(root.name.encode()).hexdigest()[:16]
        name = f".mcjax-new-{digest}"
    return root.parent / name


def leftovers(root: str | Path) -> list[str]:
    """One line per leftover of an interrupted ``--overwrite`` beside ``root``."""
    r = Path(os.path.realpath(root))
    st = staging_of(r)
    if not st.is_dir() or st.is_symlink():
        return []
    foreign = _walk_own(st)[2]
    if (st / SWAP_JOURNAL).exists():
        return [f"note: {str(st)!r} holds a complete new output whose swap into {str(r)!r} "
                "was interrupted; the next `mcjax run` on this directory finishes it"]
    if foreign:
        return [f"note: {str(st)!r} is left from an interrupted --overwrite and holds entries "
                f"mcjax did not write (e.g. {foreign[0].name!r}); remove it yourself"]
    return [f"note: {str(st)!r} is left from an interrupted --overwrite (mcjax's own files "
            f"only); the next `mcjax run --overwrite` of {str(r)!r} removes it, or remove it "
            "yourself"]


def _resolve_out(given: str | Path) -> Path:
    """``--out`` with symbolic links and ``..`` resolved, before anything is named; a name
    longer than the file system allows is refused here, in one line."""
    p = Path(given).expanduser()
    longest = _name_max(p.parent)
    for part in p.parts:
        if len(part.encode()) > longest:
            raise OutputError(f"--out: the name {part[:40]!r}… is {len(part.encode())} "
                              f"bytes, longer than the file system allows ({longest})")
    try:
        if p.is_symlink() and not p.exists():
            raise OutputError(f"--out {str(given)!r}: a symbolic link to a missing directory "
                              f"({os.readlink(p)!r}); mcjax does not create the target of a "
                              "link")
        r = Path(os.path.realpath(p))
    except OSError as e:
        raise OutputError(f"--out {str(given)[:200]!r}: {e.strerror}") from None
    if r.parent == r:
        raise OutputError(f"--out {str(given)!r}: the file system root cannot be an output")
    return r


# ----------------------------------------------------------------------------- output dir


_A_KIND = {"run": "a plain run", "estimate": "an estimate"}


class OutputDir:
    """The output directory of one study run.

    Construction touches nothing. :meth:`check` verifies every precondition; :meth:`open`
    takes the lock and creates what the run writes into (``self.work``: DIR itself, or the
    staging directory of an overwrite); :meth:`finish` completes it; :meth:`abort` undoes a
    run that must not leave anything behind; :meth:`close` releases the locks.
    """

    def __init__(self, root: str | Path, resume: bool = False, overwrite: bool = False,
                 kind: str = "run", entries: list[str] | None = None):
        self.given = str(root)
        self.root = _resolve_out(root)
        self.resume, self.overwrite = resume, overwrite
        if kind not in KINDS:
            raise OutputError(f"kind {kind!r}: not an output kind of mcjax ({', '.join(KINDS)})")
        # what this output is and which names of DIR it writes (docs/design.md §4.4)
        self.kind = kind
        self.entries = sorted(entries if entries is not None else output_entries(
            kind, {}, [FIGURES[kind]] if kind == "estimate" else []))
        self._old_entries: set[str] = set()
        self.work = self.root
        self._locks: list[DirLock] = []
        self._created = False
        self._fresh = True  # DIR empty or absent before this run
        self._pending_swap = False  # an earlier overwrite's complete output waits beside DIR
        self.expect = Expect(True, None)  # how parts read back are checked (check, manifest)
        self._part = int(time.time() * 1e3) % 10**10
        self._trace_parts = 0

    @property
    def label(self) -> str:
        """``--out`` as given, and where it resolves to when that differs."""
        same = os.path.abspath(self.given) == str(self.root)
        return repr(self.given) if same else f"{self.given!r} (= {str(self.root)!r})"

    @property
    def episodes_dir(self) -> Path:
        return self.work / "episodes"

    @property
    def steps_dir(self) -> Path:
        return self.work / "steps"

    @property
    def staging(self) -> Path:
        return staging_of(self.root)

    # ------------------------------------------------------------------ preconditions
    def check(self) -> dict[str, Any] | None:
        """Every precondition of this run; returns the existing manifest (resume) or None."""
        r, st = self.root, self.staging
        if self.resume and self.overwrite:
            raise OutputError("--resume and --overwrite: choose one")
        if r.exists() and not r.is_dir():
            raise OutputError(f"--out {self.label}: exists and is not a directory")
        self._pending_swap = (st.is_dir() and not st.is_symlink()
                              and (st / SWAP_JOURNAL).is_file())
        entries = [p.name for p in r.iterdir()] if r.is_dir() else []
        self._fresh = not [e for e in entries if e != LOCK] and not self._pending_swap
        if self.resume and self._fresh:
            raise OutputError(f"--resume {self.label}: "
                              f"{'is empty' if r.is_dir() else 'does not exist'}; there is "
                              "nothing to resume (run without --resume)")
        manifest = None
        if not self._fresh:
            # a pending swap's complete new output becomes DIR's: it is what a resume
            # continues (its manifest moves last, so it is in the staging folder until then)
            pending = self._pending_swap and (st / MANIFEST).is_file()
            manifest = read_manifest(st) if pending else read_manifest(r)
            if manifest is None:
                raise OutputError(
                    f"--out {self.label}: exists, is not empty and is not an mcjax output "
                    f"(no {MANIFEST}); mcjax never writes into it (choose another --out)")
            if not (self.resume or self.overwrite):
                raise OutputError(f"--out {self.label}: exists and is not empty (use --resume "
                                  "to continue it or --overwrite to replace it)")
            was = manifest.get("kind", "run")
            if was not in KINDS:
                raise OutputError(f"--out {self.label}: its manifest names the kind {was!r}, "
                                  "which this mcjax does not know; mcjax never writes into it")
            if self.resume and was != self.kind:
                raise OutputError(
                    f"--resume {self.label}: holds {_A_KIND[was]} (mcjax {was}), not "
                    f"{_A_KIND[self.kind]}; rows of two kinds never mix (use `mcjax {was} ... "
                    "--resume`, --overwrite to replace it, or another --out)")
            if self.resume:
                self.expect = expect_of(r, manifest)
            if not self._pending_swap:
                self._old_entries = recorded_entries(manifest)
                self._check_own_tree()
                self._check_figures(manifest)
        check_lock_file(r / LOCK, f"--out {self.label}")
        if st.is_dir() and not st.is_symlink():
            check_lock_file(st / LOCK, repr(str(st)))
        check_writable(r / ".probe" if r.is_dir() else r, "--out")
        if self.overwrite and not self._fresh:
            self._check_movable()
        if st.exists() and (st.is_symlink() or not st.is_dir()):
            raise OutputError(f"{str(st)!r}: exists and is not mcjax's staging directory "
                              "(remove it yourself)")
        if self.overwrite and not self._fresh:
            check_writable(st / ".probe" if st.is_dir() else st,
                           "--out (the new output is built beside the old one)")
            if st.is_dir() and not self._pending_swap:
                foreign = _walk_own(st)[2]
                if foreign:
                    raise OutputError(
                        f"{str(st)!r}: left from an interrupted --overwrite, it holds entries "
                        f"mcjax did not write (e.g. {foreign[0].name!r}); move them or remove "
                        "it yourself")
        elif st.is_dir() and not self._pending_swap:
            for line in leftovers(r):
                log.warning(line.removeprefix("note: "))
        return manifest if self.resume else None

    def _check_own_tree(self) -> None:
        """Before anything moves: mcjax's names in DIR that its manifest does not record are
        the user's (refused if this run would write them, untouched otherwise); inside the
        recorded ones, a link or an entry mcjax did not write is refused (docs/design.md
        §4.4: nothing is written, moved or deleted through a name mcjax did not create)."""
        r = self.root
        for name in sorted(OWN_ENTRIES - self._old_entries):
            if name in self.entries and name != LOCK and os.path.lexists(r / name):
                raise OutputError(
                    f"--out {self.label}: {name!r} is not recorded as written by mcjax (its "
                    f"manifest does not name it), so it is yours; mcjax never writes over it "
                    "(move it away, or choose another --out)")
        try:
            foreign = [f for f in _walk_own(r)[2]
                       if f.relative_to(r).parts[0] in self._old_entries]
        except OSError as e:
            raise OutputError(f"--out {self.label}: {e.filename!r} cannot be read "
                              f"({e.strerror})") from None
        if foreign:
            f = foreign[0]
            what = ("a symbolic link" if f.is_symlink() else "not written by mcjax")
            raise OutputError(
                f"--out {self.label}: {str(f)!r} is {what}; mcjax never moves, writes or "
                "deletes through it or beside it in its own folders (move it out of "
                f"{str(f.relative_to(r).parts[0])!r} yourself); nothing was changed")

    def _check_figures(self, manifest: dict) -> None:
        """A figure under a name the manifest records is mcjax's only if it is the file the
        manifest records (its digest): a user's file put in its place is never written over
        or removed. A run draws its figure before its manifest records it, so a run's figure
        the manifest does not record is not mcjax's either (an older manifest records
        none)."""
        recorded = manifest.get("figures")
        if not isinstance(recorded, dict):
            return
        for name in sorted(DIGESTED_FIGURES & self._old_entries):
            p = self.root / name
            if not os.path.lexists(p):
                continue
            try:
                ok = name in recorded and p.is_file() and _digest_file(p) == recorded[name]
            except OSError as e:
                raise unreadable(p, e) from None
            if not ok:
                raise OutputError(
                    f"--out {self.label}: {name!r} is not the figure mcjax wrote (its manifest "
                    f"{'records another' if name in recorded else 'records none'}), so it is "
                    "yours; mcjax never writes over or removes it (move it away, or choose "
                    "another --out); nothing was changed")

    def _check_movable(self) -> None:
        """Before any work: every folder of the old output that the swap moves or empties
        can be changed (a permission found half-way would leave two outputs in one)."""
        for name in sorted(self._old_entries - {LOCK}):
            top = self.root / name
            if not top.is_dir() or top.is_symlink():
                continue
            try:
                folders = [top, *(p for p in top.rglob("*") if p.is_dir())]
            except OSError as e:
                raise unreadable(top, e) from None
            for d in map(str, folders):
                if not os.access(d, os.W_OK | os.X_OK):
                    raise OutputError(f"--out {self.label}: {d!r} cannot be changed (no write "
                                      "permission); --overwrite would stop half-way, so it "
                                      "does not start: fix its permissions; nothing was "
                                      "changed")

    # ------------------------------------------------------------------ life cycle
    def open(self) -> None:
        """Lock DIR, finish an interrupted swap, prepare the directory the rows go to."""
        self._created = not self.root.exists()
        self.root.mkdir(parents=True, exist_ok=True)
        self._lock(self.root, f"--out {self.label}")
        st = self.staging
        if self._pending_swap:
            lock = self._lock(st, repr(str(st)))
            _complete_swap(self.root, st)
            log.warning("--out %s: finished the swap of an --overwrite that was interrupted "
                        "(its new output was complete)", self.label)
            lock.release()
            self._locks.remove(lock)
        if self.overwrite and not self._fresh:
            if st.exists():  # left by an interrupted overwrite: mcjax's own files only
                lock = self._lock(st, repr(str(st)))
                foreign = _remove_own(st)
                lock.release()
                self._locks.remove(lock)
                if foreign:
                    raise OutputError(f"{str(st)!r}: holds entries mcjax did not write (e.g. "
                                      f"{foreign[0].name!r}); move them or remove it yourself")
                log.warning("removed %r, left from an interrupted --overwrite (mcjax's own "
                            "files only)", str(st))
            st.mkdir()
            self._lock(st, repr(str(st)))
            self.work = st
        self._remove_stale_tmp()

    def _remove_stale_tmp(self) -> None:
        """Temp files of a write that a kill interrupted: mcjax's own names, in its own
        folders only."""
        folders = [self.work] + [d for ds in DATASETS for d in (self.work / ds).glob("planner=*")
                                 if d.is_dir() and not d.is_symlink()]
        for d in folders:
            for f in d.iterdir():
                if f.is_file() and not f.is_symlink() and _OWN_TMP.fullmatch(f.name):
                    f.unlink()

    def _lock(self, d: Path, what: str) -> DirLock:
        lock = DirLock(d)
        lock.acquire(what)
        if lock.stale:
            log.warning("%s: took over a stale lock (%s; that run ended without releasing "
                        "it)", what, lock.stale)
        self._locks.append(lock)
        return lock

    @property
    def swapping(self) -> bool:
        """An overwrite's swap is under way (its journal written): only the next run may
        finish it; nothing is removed."""
        return self.work != self.root and (self.work / SWAP_JOURNAL).exists()

    def finish(self) -> None:
        """The run completed: an overwrite swaps its new output in (the entries the old
        manifest records, no other) and removes the old one."""
        if self.work != self.root:
            names = sorted(n for n in self._old_entries - {LOCK}
                           if os.path.lexists(self.root / n))
            text = "\n".join(["2", *names]) + "\n"
            atomic_write(self.work / SWAP_JOURNAL, lambda t: Path(t).write_text(text))
            _complete_swap(self.root, self.work)
            self.work = self.root

    def abort(self, wrote_rows: bool) -> None:
        """A run that failed or was interrupted: an overwrite's staging directory is removed
        (DIR stays as it was); a fresh DIR without rows is removed again."""
        if self.swapping:  # the next run finishes the swap; removing anything could lose both
            return
        if self.work != self.root:
            for f in _remove_own(self.work):
                log.warning("kept %s: not written by mcjax", f)
            self.work = self.root
        elif self._fresh and not wrote_rows:  # everything of mcjax's in DIR is this run's
            own, dirs, _ = _walk_own(self.root)
            for f in own:
                if f.name != LOCK or f.parent != self.root:
                    f.unlink(missing_ok=True)
            for d in dirs:
                with contextlib.suppress(OSError):
                    d.rmdir()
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
        """Write ``manifest`` (updated in place: the names this output writes, its kind)."""
        if manifest.setdefault("kind", self.kind) != self.kind:
            raise OutputError(f"--out {self.label}: a manifest of kind {manifest['kind']!r} "
                              f"for an output of kind {self.kind!r}")
        manifest["entries"] = list(self.entries)
        # the figures in the output now, mcjax's (checked before the run, or drawn by it)
        figures = {}
        for name in sorted(DIGESTED_FIGURES & set(self.entries)):
            p = self.work / name
            if p.is_file() and not p.is_symlink():
                figures[name] = _digest_file(p)
        manifest["figures"] = figures
        text = json.dumps(sealed(manifest), indent=2)
        self.expect = Expect(True, identity(manifest))
        atomic_write(self.work / MANIFEST, lambda t: Path(t).write_text(text))

    # ------------------------------------------------------------------ episodes
    def done_keys(self, expected: set[tuple[int, str, int]] | None = None,
                  traces: bool = False) -> set[tuple[int, str, int]]:
        """Keys of the rows already written and verified (within ``expected``; with
        ``traces`` only those whose trace is there too). A part that fails its checksum or
        cannot be read is set aside in ``quarantine/`` and its rows are recomputed."""
        df = self._read(self.episodes_dir, quarantine=True)
        if df.empty:
            return set()
        keys = row_keys(df)
        if expected is not None:
            outside = keys - expected
            if outside:
                log.warning("--out %s: %d rows lie outside the sweep (e.g. %s); they are set "
                            "aside when the run completes", self.label, len(outside),
                            sorted(outside)[0])
            keys &= expected
        if traces:  # an episode whose trace is lost is recomputed; a failed one has none
            failed = row_keys(df[df["failed"].astype(bool)]) if "failed" in df else set()
            keys &= self._trace_keys() | failed
        return keys

    def _trace_keys(self) -> set[tuple[int, str, int]]:
        out: set[tuple[int, str, int]] = set()
        for p in part_files(self.steps_dir):
            try:
                t = _read_table(p, self.expect, columns=["point", "episode"])
            except CorruptFile as e:
                self._quarantine(p, e.reason)
                continue
            planner = p.parent.name.split("=", 1)[1]
            out.update((int(a), planner, int(b)) for a, b in
                       zip(t["point"].to_pylist(), t["episode"].to_pylist(), strict=True))
        return out

    def _quarantine(self, p: Path, reason: str) -> None:
        rel = p.relative_to(self.work)
        dest = self.work / QUARANTINE / rel
        dest.parent.mkdir(parents=True, exist_ok=True)
        n = 1
        while dest.exists():
            dest = dest.with_name(f"{rel.name}~{n}")
            n += 1
        os.rename(p, dest)
        side = _sidecar(p)
        if side.exists():
            os.rename(side, dest.with_name(f".{dest.name}.sha256"))
        log.warning("%s: %s; set aside in %s, its rows are recomputed", p, reason,
                    dest.relative_to(self.work))

    def _read(self, d: Path, quarantine: bool = False) -> pd.DataFrame:
        if quarantine:
            return _read_parts(d, self.expect, on_bad=self._quarantine)
        return _read_parts(d, self.expect)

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
            _write_parquet(part.drop(columns=["planner"]), path, _of_planner(metadata, planner))

    def _write_traces(self, traces: list[pd.DataFrame], metadata: dict[str, str]) -> None:
        df = pd.concat(traces, ignore_index=True)
        for planner, part in df.groupby("planner", sort=True):
            self._part += 1
            path = self.steps_dir / f"planner={planner}" / f"part-{self._part:010d}.parquet"
            _write_parquet(part.drop(columns=["planner"]), path, _of_planner(metadata, planner))

    def read_episodes(self, quarantine: bool = False) -> pd.DataFrame:
        """The verified rows; with ``quarantine`` (a resume), a part that fails its checksum
        or cannot be read is set aside in ``quarantine/`` instead of stopping the read, and
        its rows are missing (to be recomputed)."""
        return self._read(self.episodes_dir, quarantine=quarantine)

    def compact(self, metadata: dict[str, str],
                expected: set[tuple[int, str, int]] | None = None) -> pd.DataFrame:
        """One sorted file per planner (the reader has dropped duplicate keys already), and
        the trace parts merged into one file per planner. Rows outside ``expected`` are set
        aside in ``quarantine/``."""
        df = self.read_episodes()
        if df.empty:
            return df
        if expected is not None:
            inside = pd.Series([k in expected for k in _key_list(df)], index=df.index)
            if not inside.all():
                bad = df[~inside]
                self._part += 1
                path = self.work / QUARANTINE / f"outside-sweep-{self._part:010d}.parquet"
                _write_parquet(bad, path, metadata)
                log.warning("--out %s: %d rows outside the sweep set aside in %s", self.label,
                            len(bad), path.relative_to(self.work))
                df = df[inside]
        df = df.sort_values(KEY, kind="stable").reset_index(drop=True)
        for planner, part in df.groupby("planner", sort=True):
            d = self.episodes_dir / f"planner={planner}"
            target = d / COMPACT_PART
            # the compacted file replaces any earlier one atomically *before* the parts it
            # contains are removed: a kill in between leaves duplicates, which readers drop,
            # never a loss
            _write_parquet(part.drop(columns=["planner"]).reset_index(drop=True), target,
                           _of_planner(metadata, str(planner)))
            for p in d.glob("part-*.parquet"):
                if p != target:
                    p.unlink()
                    _sidecar(p).unlink(missing_ok=True)
        for d in sorted(self.steps_dir.glob("planner=*")):
            _merge_trace_parts(d, metadata, self.expect)
        return load(self.work)

    def write_csv(self, df: pd.DataFrame) -> None:
        atomic_write(self.work / "episodes.csv", lambda t: df.to_csv(t, index=False))


def _key_list(df: pd.DataFrame) -> list[tuple[int, str, int]]:
    return list(zip(df["point"].astype(int), df["planner"].astype(str),
                    df["episode"].astype(int), strict=True))


def row_keys(df: pd.DataFrame) -> set[tuple[int, str, int]]:
    """The (point, planner, episode) keys of episode rows."""
    return set(_key_list(df))


def _complete_swap(root: Path, staging: Path) -> None:
    """Swap a complete new output (in ``staging``) into ``root``, mcjax's entries only, in
    two journalled phases so that a kill at any point can be finished by the next run:
    2: the old entries move into ``staging/.mcjax-old`` (the manifest first: from then on
    ``root`` is no readable output, never a mix of two runs); 3: the new entries move into
    ``root`` (the manifest last). Then the staging folder (mcjax's files only) is removed."""
    journal = staging / SWAP_JOURNAL
    old = staging / OLD
    lines = journal.read_text().split()
    if lines and lines[0] == "2":
        old.mkdir(exist_ok=True)
        # the journal names the old output's recorded entries (an older one: none, then
        # mcjax's names)
        listed = set(lines[1:]) & OWN_ENTRIES if len(lines) > 1 else OWN_ENTRIES
        names = sorted((n for n in listed - {LOCK} if (root / n).exists()
                        and not (root / n).is_symlink()), key=lambda n: n != MANIFEST)
        for n in names:
            os.rename(root / n, old / n)
        atomic_write(journal, lambda t: Path(t).write_text("3\n"))
    new = sorted((n for n in OWN_ENTRIES - {LOCK} if (staging / n).exists()),
                 key=lambda n: n == MANIFEST)
    for n in new:
        os.rename(staging / n, root / n)
    for f in _remove_own(staging):
        log.warning("kept %s: not written by mcjax", f)


def _of_planner(metadata: dict[str, str], planner: str) -> dict[str, str]:
    """A part's metadata: the run's, its identity completed with the part's planner."""
    if IDENTITY not in metadata:
        return metadata
    return {**metadata, IDENTITY: json.dumps({**json.loads(metadata[IDENTITY]),
                                              "planner": planner}, sort_keys=True)}


def _write_parquet(df: pd.DataFrame, path: Path, metadata: dict[str, str]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pandas(df, preserve_index=False)
    meta = dict(table.schema.metadata or {})
    meta.update({k.encode(): v.encode() for k, v in metadata.items()})
    table = table.replace_schema_metadata(meta)
    _write_checked(path, lambda t: pq.write_table(table, t, write_page_checksum=True))


def _merge_trace_parts(d: Path, metadata: dict[str, str], expect: Expect | bool = True
                       ) -> None:
    """Stream a planner's trace parts into one file (one part in memory at a time), keeping
    the first copy of an episode written twice (a resume after a kill between a trace part
    and its episode rows)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    if not isinstance(expect, Expect):
        expect = Expect(bool(expect), None)
    parts = sorted(d.glob("part-*.parquet"))
    if len(parts) <= 1:
        return
    target = d / COMPACT_PART
    metadata = _of_planner(metadata, d.name.split("=", 1)[1])
    seen: set[tuple[int, int]] = set()
    # one schema for all parts: a column that was all-null in one part has another type in
    # the next (permissive promotion: null -> bool, int -> float, ...)
    schemas = []
    for p in parts:
        if expect.verify:
            verify_file(p)
        try:
            schema = pq.read_schema(p)
        except MemoryError:  # pyarrow's ArrowMemoryError too: out of memory, the part intact
            raise
        except Exception as e:  # noqa: BLE001 - pyarrow raises several kinds
            raise CorruptFile(p, f"unreadable part file ({type(e).__name__})") from None
        expect.check(p, schema.metadata)
        schemas.append(schema.remove_metadata())
    schema = pa.unify_schemas(schemas, promote_options="permissive")
    names = schema.names
    meta = {k.encode(): v.encode() for k, v in metadata.items()}
    schema = schema.with_metadata(meta)

    def write(tmp):
        with pq.ParquetWriter(tmp, schema, write_page_checksum=True) as writer:
            for p in parts:
                t = _read_table(p, expect)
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

    _write_checked(target, write)
    for p in parts:
        if p != target:
            p.unlink()
            _sidecar(p).unlink(missing_ok=True)


def part_files(dataset: Path) -> list[Path]:
    """Every part file of a dataset (``episodes/`` or ``steps/``), planner by planner. A
    folder that cannot be listed is an error naming it, never a planner left out."""
    try:
        if not dataset.is_dir():
            return []
        subs = sorted(p for p in dataset.iterdir() if p.name.startswith("planner="))
        out = []
        for sub in subs:
            try:
                out += sorted(p for p in sub.iterdir() if _PART.fullmatch(p.name))
            except OSError as e:
                raise unreadable(sub, e) from None
        return out
    except OSError as e:
        raise unreadable(dataset, e) from None


def _read_parts(episodes_dir: Path, expect: Expect | bool = True, on_bad=None,
                duplicates: list | None = None) -> pd.DataFrame:
    """All part files of the Hive-partitioned dataset, verified, with the ``planner`` column
    back; a key written twice (a kill between a compaction and the removal of its parts)
    keeps its first row, and the number of rows dropped is appended to ``duplicates``.

    A part that fails its checksum, cannot be parsed or belongs to another output raises
    :class:`CorruptFile` naming it, or, with ``on_bad(path, reason)`` given, is handed to
    it (set aside) and skipped.
    """
    frames = []
    for p in part_files(episodes_dir):
        try:
            df = _read_table(p, expect).to_pandas()
        except CorruptFile as e:
            if on_bad is None:
                raise
            on_bad(p, e.reason)
            continue
        df["planner"] = p.parent.name.split("=", 1)[1]
        frames.append(df)
    if not frames:
        return pd.DataFrame()
    df = pd.concat(frames, ignore_index=True)
    out = df.drop_duplicates(KEY, keep="first")
    if duplicates is not None:
        duplicates.append(len(df) - len(out))
    return out


def expected_keys(manifest: dict) -> set[tuple[int, str, int]] | None:
    """The (point, planner, episode) keys a plain run's manifest expects (None: another
    kind, whose episodes its adaptation decides)."""
    if manifest.get("kind", "run") != "run":
        return None
    sweep = manifest.get("sweep") or {}
    try:
        return {(int(p["point"]), str(pl), e) for p in manifest.get("points") or []
                for pl in sweep.get("planners") or [] for e in range(int(sweep["episodes"]))}
    except (KeyError, TypeError, ValueError):
        return None


def _check_rows(root: Path, manifest: dict, df: pd.DataFrame, dropped: int) -> None:
    """The rows of a verified output against its manifest: none outside the expected
    episodes; a complete output has every one, once, and as many rows as it counted."""
    where = f"{str(root)!r}"
    then = "(`mcjax run ... --resume` recomputes them; or restore the output from a copy)"
    keys = row_keys(df) if len(df) else set()
    expected = expected_keys(manifest)
    if expected is not None:
        outside = keys - expected
        if outside:
            raise OutputError(f"{where}: {len(outside)} rows lie outside the episodes its "
                              f"manifest expects (e.g. {sorted(outside)[0]}); no rows of this "
                              f"run {then}")
    if manifest.get("status") != "complete":
        return
    missing = expected - keys if expected is not None else set()
    counted = (manifest.get("counts") or {}).get("rows")
    if missing or dropped or (isinstance(counted, int) and counted != len(df)):
        what = (f"{len(missing)} of its {len(expected)} episodes have no row (e.g. "
                f"{sorted(missing)[0]})" if missing else f"{dropped} rows appear twice"
                if dropped else f"it holds {len(df)} rows, its manifest counted {counted}")
        raise OutputError(f"{where}: complete by its manifest, but {what}: the parts were "
                          f"changed after the run {then}")


def load(root: str | Path) -> pd.DataFrame:
    """A study's episode rows as one DataFrame (``mcjax.load``), sorted by point, planner,
    episode, with those three columns first; every part verified against its checksum and
    its identity, and the rows against the manifest's episodes."""
    root = Path(root)
    manifest = read_manifest(root)
    try:
        has_rows = (root / "episodes").is_dir()
    except OSError as e:
        raise unreadable(root / "episodes", e) from None
    if not has_rows:
        if manifest is not None:  # a run stopped before its first row
            _check_rows(root, manifest, pd.DataFrame(columns=KEY), 0)
            return pd.DataFrame(columns=KEY)
        raise OutputError(f"{str(root)!r}: no episodes/ dataset and no {MANIFEST} (not an "
                          "mcjax output directory)")
    expect = expect_of(root, manifest)
    if not expect.verify:
        _legacy_note(root)
    dropped: list[int] = []
    out = _read_parts(root / "episodes", expect, duplicates=dropped)
    if manifest is not None and expect.ident is not None:
        _check_rows(root, manifest, out, sum(dropped))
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
    filters pushed down to pyarrow (only the matching row groups are read). Every file is
    verified against its checksum first; a part that fails is named, never skipped."""
    import pyarrow as pa
    import pyarrow.dataset as ds

    root = Path(root)
    d = root / "steps"
    if not d.is_dir():
        raise OutputError(f"{str(root)!r}: no steps/ dataset (run the study with --traces)")
    expect = expect_of(root, read_manifest(root))
    if not expect.verify:
        _legacy_note(root)
    files = part_files(d)
    wanted = None if planner is None else {planner} if isinstance(planner, str) else set(planner)
    if wanted is not None:
        files = [f for f in files if f.parent.name.split("=", 1)[1] in wanted]
    schemas = []
    for f in files:
        if expect.verify:
            verify_file(f)
        try:
            schema = ds.dataset(str(f), format="parquet").schema
        except MemoryError:
            raise
        except Exception as e:  # noqa: BLE001 - pyarrow raises several kinds
            raise CorruptFile(f, f"unreadable part file ({type(e).__name__})") from None
        expect.check(f, schema.metadata)
        schemas.append(schema.remove_metadata())
    if not files:
        return pd.DataFrame()
    # the planners' files may differ in a column's type (all-null in one, bool in another):
    # read them with one permissively unified schema
    unified = pa.unify_schemas([*schemas, pa.schema([("planner", pa.string())])],
                               promote_options="permissive")
    dataset = ds.dataset([str(f) for f in files], format="parquet", schema=unified,
                         partitioning=ds.partitioning(pa.schema([("planner", pa.string())]),
                                                      flavor="hive"),
                         partition_base_dir=str(d))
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
