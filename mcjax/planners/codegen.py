"""Compiled NLP functions: CasADi generates C code for the functions a solver evaluates
(objective, constraints, their derivatives, the Lagrangian Hessian), the system C compiler
builds a shared library, and the solver loads it instead of interpreting the expression
graphs. The library is cached on disk (:func:`mcjax.cache.cache_dir`) under a hash of the
problem, the solver plugin and its structure options, CasADi's version and the compiler
flags, so each problem is compiled once per machine; concurrent processes each compile to a
temporary name and rename atomically. Without a compiler (or with ``nmpc.codegen = false``,
``MCJAX_CODEGEN=0`` or ``MCJAX_CACHE_DIR=off``) the interpreted functions are used: the same
results to rounding.
"""

from __future__ import annotations

import functools
import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

from mcjax.cache import cache_dir

__all__ = ["compiled_nlpsol", "compiler"]

log = logging.getLogger("mcjax")

FLAGS = ("-O2", "-fPIC", "-shared")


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
    if not lib.is_file():
        try:
            _build(name, plugin, nlp, opts, lib, cc)
        except (OSError, subprocess.SubprocessError, RuntimeError) as e:
            log.warning("%s: compiling the NLP functions failed (%s); interpreting them",
                        name, str(e).splitlines()[0][:200] if str(e) else type(e).__name__)
            return ca.nlpsol(name, plugin, nlp, opts)
    try:
        return ca.nlpsol(name, plugin, str(lib), opts)
    except RuntimeError as e:  # a stale or foreign library: rebuild next time
        log.warning("%s: cannot load %s (%s); interpreting", name, lib, str(e)[:200])
        lib.unlink(missing_ok=True)
        return ca.nlpsol(name, plugin, nlp, opts)


def _build(name: str, plugin: str, nlp: dict, opts: dict, lib: Path, cc: str) -> None:
    import casadi as ca

    solver = ca.nlpsol(name, plugin, nlp, opts)
    with tempfile.TemporaryDirectory(dir=lib.parent, prefix=".build-") as tmp:
        cwd = os.getcwd()
        try:  # CasADi writes the file into the working directory
            os.chdir(tmp)
            solver.generate_dependencies(f"{name}.c", {"with_header": False})
        finally:
            os.chdir(cwd)
        out = Path(tmp) / f"{name}.so"
        r = subprocess.run([cc, *FLAGS, str(Path(tmp) / f"{name}.c"), "-o", str(out)],
                           capture_output=True, text=True, timeout=300)
        if r.returncode != 0:
            raise RuntimeError(f"{cc} exited {r.returncode}: {r.stderr.strip()[:300]}")
        os.replace(out, lib)  # atomic: a concurrent process sees all of it or nothing
