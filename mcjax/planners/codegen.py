"""Compiled NLP functions: CasADi generates C code for the functions a solver evaluates
(objective, constraints, their derivatives, the Lagrangian Hessian), the system C compiler
builds a shared library, and the solver loads it instead of interpreting the expression
graphs. The library is cached on disk (:func:`mcjax.cache.cache_dir`) under a hash of the
problem, the solver plugin and its structure options, CasADi's version and the compiler
flags, so each problem is compiled once per machine. Without a compiler (or with
``nmpc.codegen = false``, ``MCJAX_CODEGEN=0`` or ``MCJAX_CACHE_DIR=off``) the interpreted
functions are used: the same results to rounding.

Every cached library is verified before it is loaded: next to ``<entry>.so`` its builder
writes ``<entry>.so.sha256`` (the library's sha256 and size), and a library whose size or
sha256 does not match, or that has no readable sidecar (a truncated or corrupted file, or an
entry of an older mcjax that wrote none), is never loaded: a warning names the file and the
reason, that entry (the ``.so`` and its sidecar, nothing else in the folder) is removed, and
it is rebuilt. Concurrent processes each build in a temporary folder and rename the sidecar,
then the library, into place (atomic renames: a process sees a whole file or none, and a
library is never in place before its checksum). A bad entry is first renamed aside under a
unique name and deleted only if it is still the file that failed, so a good entry another
process just renamed in is put back, not deleted.

Libraries are never modified in place, only replaced by a rename: the dynamic loader maps a
loaded library's file, and changing that file under a process that has it loaded can crash
the process (a bus error); a replaced file stays intact for the processes that mapped it.
The C file is generated into the build folder by a ``casadi.CodeGenerator`` given that folder
as its prefix (the same file as ``Function.generate_dependencies``, which writes into the
working directory): the process's working directory is never changed.
"""

from __future__ import annotations

import functools
import hashlib
import logging
import os
import re
import secrets
import shutil
import subprocess
import tempfile
from pathlib import Path

from mcjax.cache import cache_dir

__all__ = ["compiled_nlpsol", "compiler"]

log = logging.getLogger("mcjax")

FLAGS = ("-O2", "-fPIC", "-shared")

_SIDECAR = re.compile(rb"([0-9a-f]{64}) ([0-9]+)\n")


@functools.cache
def compiler() -> str | None:
    """The C compiler: ``$CC``, else cc / gcc / clang on the PATH, else None."""
    for c in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if c and shutil.which(c):
            return c
    return None


def _key(name: str, plugin: str, nlp: dict, structure: dict) -> str:
    import casadi as ca

    fn = ca.Function("nlp", [nlp["x"], nlp["p"]], [nlp["f"], nlp["g"]])
    h = hashlib.sha256()
    for part in (ca.__version__, plugin, name, repr(sorted(structure.items())), " ".join(FLAGS),
                 fn.serialize()):
        h.update(str(part).encode())
    return h.hexdigest()[:24]


def _sidecar(lib: Path) -> Path:
    """The file holding ``lib``'s sha256 and size: ``<lib>.sha256``."""
    return lib.with_name(lib.name + ".sha256")


def compiled_nlpsol(name: str, plugin: str, nlp: dict, opts: dict, structure: dict,
                    enabled: bool = True):
    """``casadi.nlpsol(name, plugin, nlp, opts)`` with compiled functions when possible.

    ``structure``: the options that shape the generated functions (fatrop's stage
    structure); they are part of the cache key and of ``opts``.
    """
    import casadi as ca

    enabled = enabled and os.environ.get("MCJAX_CODEGEN", "1") != "0"
    d = cache_dir("casadi") if enabled else None
    cc = compiler() if d is not None else None
    if d is None or cc is None:
        return ca.nlpsol(name, plugin, nlp, opts)
    lib = d / f"{name}-{plugin}-{_key(name, plugin, nlp, structure)}.so"
    entry = _verified(lib)
    if entry is None:
        try:
            entry = _build(name, plugin, nlp, opts, lib, cc)
        except (OSError, subprocess.SubprocessError, RuntimeError) as e:
            log.warning("%s: compiling the NLP functions failed (%s); interpreting them",
                        name, str(e).splitlines()[0][:200] if str(e) else type(e).__name__)
            return ca.nlpsol(name, plugin, nlp, opts)
    # Loaded by path: what is there now is the verified file, or a whole library another
    # process built and renamed in since (never a partial one).
    try:
        return ca.nlpsol(name, plugin, str(lib), opts)
    except RuntimeError as e:  # a stale or foreign library: rebuild next time
        log.warning("%s: cannot load %s (%s); interpreting", name, lib, str(e)[:200])
        for path, st in entry:
            _discard(path, st)
        return ca.nlpsol(name, plugin, nlp, opts)


def _verified(lib: Path) -> list[tuple[Path, os.stat_result]] | None:
    """The files of ``lib``'s cache entry (path and stat) when the library matches the size
    and sha256 of its sidecar; None when it is missing or fails (then it is logged and
    removed)."""
    try:
        f = open(lib, "rb")
    except FileNotFoundError:
        return None
    except OSError as e:
        log.warning("%s: cached library cannot be read (%s); rebuilding", lib, e.strerror)
        return None
    # The files stay open until they are discarded: their inodes cannot be reused meanwhile.
    with f:
        held = [(lib, os.fstat(f.fileno()))]
        s = None
        try:
            s = open(_sidecar(lib), "rb")
        except FileNotFoundError:
            reason = "has no checksum file (written by an older mcjax?)"
        except OSError as e:
            reason = f"has an unreadable checksum file ({e.strerror})"
        try:
            if s is not None:
                held.append((_sidecar(lib), os.fstat(s.fileno())))
                m = _SIDECAR.fullmatch(s.read(256))
                size = held[0][1].st_size
                if m is None:
                    reason = "has a garbled checksum file"
                elif int(m[2]) != size:
                    reason = f"is {size} bytes, its checksum file says {int(m[2])}"
                elif hashlib.file_digest(f, "sha256").hexdigest() != m[1].decode():
                    reason = "fails its checksum"
                else:
                    return held
            log.warning("%s: cached library %s; rebuilding", lib, reason)
            for path, st in held:
                _discard(path, st)
            return None
        finally:
            if s is not None:
                s.close()


def _discard(path: Path, st: os.stat_result) -> None:
    """Remove ``path`` if it is still the file ``st`` describes: renamed aside under a unique
    name first, and put back if it turns out to be a file another process renamed in since."""
    aside = path.with_name(f".discard-{os.getpid()}-{secrets.token_hex(4)}-{path.name}")
    try:
        os.rename(path, aside)
    except OSError:  # gone already, or not ours to move: nothing is deleted
        return
    try:
        now = os.stat(aside)
        if (now.st_dev, now.st_ino) != (st.st_dev, st.st_ino):
            try:  # a link does not replace a file: a newer entry renamed in stays
                os.link(aside, path)
            except OSError:
                pass
    finally:
        try:
            os.unlink(aside)
        except OSError:
            pass


def _generate(solver, name: str, folder: Path) -> Path:
    """``solver.generate_dependencies(f"{name}.c", {"with_header": False})`` (the oracle and
    the functions the solver evaluates), written into ``folder`` instead of the working
    directory; the C file."""
    import casadi as ca

    gen = ca.CodeGenerator(f"{name}.c", {"with_header": False})
    gen.add(solver.oracle())
    for f in solver.get_function():
        gen.add(solver.get_function(f))
    return Path(gen.generate(str(folder) + os.sep))


def _build(name: str, plugin: str, nlp: dict, opts: dict, lib: Path,
           cc: str) -> list[tuple[Path, os.stat_result]]:
    """Generate, compile and cache ``lib`` with its sidecar; their paths and stats."""
    import casadi as ca

    solver = ca.nlpsol(name, plugin, nlp, opts)
    with tempfile.TemporaryDirectory(dir=lib.parent, prefix=".build-") as tmp:
        _generate(solver, name, Path(tmp))
        r = subprocess.run([cc, *FLAGS, f"{name}.c", "-o", f"{name}.so"], cwd=tmp,
                           capture_output=True, text=True, timeout=300)
        if r.returncode != 0:
            raise RuntimeError(f"{cc} exited {r.returncode}: {r.stderr.strip()[:300]}")
        out, side = Path(tmp) / f"{name}.so", Path(tmp) / f"{name}.so.sha256"
        with open(out, "rb") as f:
            digest = hashlib.file_digest(f, "sha256").hexdigest()
            size = os.fstat(f.fileno()).st_size
            os.fsync(f.fileno())
        with open(side, "wb") as f:
            f.write(f"{digest} {size}\n".encode())
            f.flush()
            os.fsync(f.fileno())
        entry = [(lib, os.stat(out)), (_sidecar(lib), os.stat(side))]
        # atomic, the sidecar first: a library is never in place without its checksum
        os.replace(side, _sidecar(lib))
        os.replace(out, lib)
    return entry
