"""Compiled NLP functions (mcjax.planners.codegen): the same closed loop as the interpreted
ones, compiled once and cached on disk, and a clean fallback when compiling fails."""

import numpy as np
import pytest

from mcjax.config import Config
from mcjax.episode import run_episode
from mcjax.planners import build_planner
from mcjax.planners.codegen import compiler
from mcjax.traffic.phase import episode_slice, traffic_batch

CFG = Config().replace(**{"scenario.steps": 16, "scenario.sv_x0_m": [812.5],
                          "scenario.sv_v0_mps": [30.0]})


@pytest.fixture
def codegen_on(tmp_path, monkeypatch):
    if compiler() is None:
        pytest.skip("no C compiler on this machine")
    monkeypatch.setenv("MCJAX_CODEGEN", "1")
    monkeypatch.setenv("MCJAX_CACHE_DIR", str(tmp_path / "cache"))
    return tmp_path / "cache" / "casadi"


def _solver_kind(planner) -> str:
    return planner.nmpc.solver.name()


@pytest.mark.parametrize("solver", ["fatrop", "ipopt"])
def test_compiled_functions_give_the_interpreted_closed_loop(codegen_on, monkeypatch, solver):
    cfg = CFG.replace(**{"nmpc.solver": solver})
    tr = episode_slice(traffic_batch(cfg, [2]), 0)
    compiled = build_planner(cfg, "proposed", 1)
    libs = list(codegen_on.glob("*.so"))
    assert len(libs) == 1 and solver in libs[0].name
    monkeypatch.setenv("MCJAX_CODEGEN", "0")
    interpreted = build_planner(cfg, "proposed", 1)
    a = run_episode(cfg, "proposed", tr, compiled, trace=True)
    b = run_episode(cfg, "proposed", tr, interpreted, trace=True)
    cols = ["ev_x", "ev_y", "ev_phi", "ev_v", "ev_a"]
    np.testing.assert_allclose(a.trace[cols], b.trace[cols], rtol=0, atol=1e-9)
    assert list(a.trace["nmpc_iter"][:-1]) == list(b.trace["nmpc_iter"][:-1])


def test_the_library_is_compiled_once_and_reused(codegen_on):
    import time

    build_planner(CFG, "dmpc", 1)
    lib = next(codegen_on.glob("*.so"))
    mtime = lib.stat().st_mtime_ns
    t0 = time.perf_counter()
    build_planner(CFG, "dmpc", 1)
    assert time.perf_counter() - t0 < 2.0  # loaded, not compiled again
    assert lib.stat().st_mtime_ns == mtime and len(list(codegen_on.glob("*.so"))) == 1
    other = CFG.replace(**{"nmpc.d_min_m": 0.2})  # another problem, another library
    build_planner(other, "dmpc", 1)
    assert len(list(codegen_on.glob("*.so"))) == 2


def test_a_failing_compiler_falls_back_to_the_interpreted_functions(codegen_on, monkeypatch,
                                                                    caplog):
    from mcjax.planners import codegen

    monkeypatch.setattr(codegen, "compiler", lambda: "false")  # a compiler that fails
    pl = build_planner(CFG, "proposed", 1)
    assert "interpreting" in caplog.text
    assert not list(codegen_on.glob("*.so"))
    tr = episode_slice(traffic_batch(CFG, [2]), 0)
    r = run_episode(CFG, "proposed", tr, pl)
    assert r.metrics["nmpc_failures"] == 0
