"""The compiled-solver cache (mcjax.planners.codegen) verifies each library before loading it:
a truncated, corrupted or unverifiable (older-format) ``.so`` is named in a warning, removed
and rebuilt, never loaded; files mcjax did not write are never touched. A tiny two-variable
NLP with a closed-form optimum stands in for the planners' problems. Loading a damaged
library can kill the loading process (a bus error), so every run that loads a library the
test damaged runs in a subprocess: a crash shows as a negative return code."""

import hashlib
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from mcjax.planners import codegen
from mcjax.planners.codegen import compiler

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
    lib.with_name(lib.name + ".sha256").unlink(missing_ok=True)
    ino = lib.stat().st_ino
    r = _run(cache)
    _solves(r)
    _warned(r, lib, "no checksum file")
    assert lib.stat().st_ino != ino  # a new file, renamed in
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
