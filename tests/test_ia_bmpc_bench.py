"""`mcjax bench step`'s side-by-side figures for IA-BMPC (mcjax.bench.bench_step)."""

import numpy as np
import pytest

from mcjax.bench import bench_step
from mcjax.config import Config
from mcjax.episode import run_episode
from mcjax.traffic.phase import episode_slice, traffic_batch


@pytest.fixture(scope="module")
def bench():
    cfg = Config().replace(**{"scenario.steps": 3})
    return cfg, bench_step(cfg, ("proposed", "ia-bmpc"), episodes=1, interpreted=False)


def test_step_bench_reports_the_ratio_to_proposed_mean_and_p95(bench):
    _, r = bench
    ia, pr = r["ia-bmpc"]["total_ms"], r["proposed"]["total_ms"]
    assert "vs_proposed" not in r["proposed"]
    for k in ("mean", "p95"):
        assert r["ia-bmpc"]["vs_proposed"][k] == pytest.approx(ia[k] / pr[k])
    assert ia["mean"] > 0 and ia["std"] >= 0


def test_step_bench_counts_the_solver_calls_and_iterations(bench):
    """Against the same episode's own trace: one call per step where every step solved at
    level 0 (no further level, no retry), and the trace's iteration count per call."""
    cfg, r = bench
    tr = run_episode(cfg.replace(**{"nmpc.codegen": True}), "ia-bmpc",
                     episode_slice(traffic_batch(cfg, [0]), 0), trace=True).trace
    tr = tr[tr["nmpc_iter"].notna()]
    s = r["ia-bmpc"]["solver"]
    assert (tr["relax_level"] == 0).all() and tr["nmpc_success"].all()
    assert s["calls_per_step"] == 1.0
    assert s["iterations_per_call"] == pytest.approx(np.mean(tr["nmpc_iter"]))
    assert s["failed_calls_time_share"] == 0.0
    assert s["functions_ms_per_step"] >= 0 and s["solver_ms_per_step"] > 0
