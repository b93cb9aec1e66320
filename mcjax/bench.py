"""Benchmarks (``mcjax bench ...``): figures measured side by side in one run, never asserted."""

from __future__ import annotations

import time

import numpy as np

from mcjax.config import Config
from mcjax.distribution import Distribution, cdf_window, inverse_cdf, load_distribution

__all__ = ["bench_traffic", "numpy_traffic_episode"]


def _np_interval(p0, v0, a_lo, a_hi, dt, n, v_max):
    """Reachable position interval by the O(N) speed-profile recursion (straddling Û)."""
    hi = [p0]
    lo = [p0]
    fh = fl = v0
    for _ in range(n):
        nh = min(fh + dt * a_hi, v_max)
        nl = max(fl + dt * a_lo, 0.0)
        hi.append(hi[-1] + 0.5 * dt * (fh + nh))
        lo.append(lo[-1] + 0.5 * dt * (fl + nl))
        fh, fl = nh, nl
    return np.array(lo), np.array(hi)


def numpy_traffic_episode(cfg: Config, dist: Distribution, rng: np.random.Generator) -> dict:
    """One episode's traffic phase as a plain per-episode Python/numpy loop (the baseline of
    ``mcjax bench traffic``): sampling, bounds and the three policies' occupancies."""
    s, t = cfg.scenario, cfg.traffic
    n_sv, k_steps, n, dt = s.n_svs, s.steps, s.horizon, s.dt_s
    lo_w, hi_w = cdf_window(dist, *t.lead_acc_window_mps2)
    x = np.array(s.sv_x0_m, float)
    v = np.array(s.sv_v0_mps, float)
    b_lo = np.full(n_sv, min(cfg.estimation.initial_values))
    b_hi = np.full(n_sv, max(cfg.estimation.initial_values))
    w = cfg.reachability.worst_case_acc_mps2
    ell = cfg.vehicle.length_m
    occ = np.zeros((3, k_steps, n_sv, n + 1, 2))
    for k in range(k_steps):
        for sv in range(n_sv):
            for pi, (a0, a1) in enumerate(((b_lo[sv], b_hi[sv]), (0.0, 0.0), (-w, w))):
                lo, hi = _np_interval(x[sv], v[sv], a0, a1, dt, n, t.v_adm_mps)
                occ[pi, k, sv, :, 0] = lo - ell
                occ[pi, k, sv, :, 1] = hi + ell
        a = np.empty(n_sv)
        for sv in range(n_sv):
            if sv == 0:
                u = lo_w + (hi_w - lo_w) * rng.random()
                a[0] = inverse_cdf(dist.xi, dist.cdf, u) if x[0] >= t.lead_trigger_x_m else 0.0
                if v[0] >= t.speed_cap_mps:
                    a[0] = 0.0
            else:
                ai = float(inverse_cdf(dist.xi, dist.cdf, rng.random()))
                dx = x[sv - 1] - x[sv]
                gap = dx / v[sv] if v[sv] != 0 else (-np.inf if dx < 0 else np.inf)
                brake = v[sv] >= t.speed_cap_mps or gap <= t.follower_time_gap_s
                a[sv] = -abs(ai) if brake else ai
        b_lo, b_hi = np.minimum(b_lo, a), np.maximum(b_hi, a)
        x, v = x + dt * v + 0.5 * dt * dt * a, v + dt * a
    return {"occupancy": occ}


def bench_traffic(cfg: Config, episodes: int = 10_000, loop_episodes: int = 20,
                  repeats: int = 3) -> dict:
    """Batched JAX traffic phase vs. the per-episode numpy loop, measured in the same run."""
    import jax

    from mcjax.traffic.phase import POLICIES, traffic_batch

    dist = load_distribution(cfg.distribution)
    idx = np.arange(episodes)
    steps = cfg.scenario.steps
    t0 = time.perf_counter()
    traffic_batch(cfg, idx[: min(episodes, 8)], POLICIES, dist)  # other shape: warm caches
    t_small = time.perf_counter() - t0
    t0 = time.perf_counter()
    traffic_batch(cfg, idx, POLICIES, dist)
    t_first = time.perf_counter() - t0
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        traffic_batch(cfg, idx, POLICIES, dist)
        runs.append(time.perf_counter() - t0)
    t_batch = min(runs)
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    for _ in range(loop_episodes):
        numpy_traffic_episode(cfg, dist, rng)
    t_loop = (time.perf_counter() - t0) / loop_episodes
    batched = episodes * steps / t_batch
    looped = steps / t_loop
    return {
        "episodes": episodes,
        "steps": steps,
        "svs": cfg.scenario.n_svs,
        "horizon": cfg.scenario.horizon,
        "policies": len(POLICIES),
        "devices": jax.local_device_count(),
        "compile_s": round(max(t_first - t_batch, 0.0) + t_small, 3),
        "batch_s": round(t_batch, 4),
        "batched_episode_steps_per_s": round(batched),
        "loop_episodes": loop_episodes,
        "looped_episode_steps_per_s": round(looped),
        "speedup": round(batched / looped, 1),
    }


def bench_step(cfg: Config, planners=("proposed", "dmpc", "rmpc", "ia-bmpc"),
               episodes: int = 2) -> dict:
    """Per-step wall time of the decision layer, the NMPC and their sum, with IPOPT
    iterations, per planner; plus the proposed planner with a cold-started NMPC."""
    from mcjax.episode import run_episode
    from mcjax.planners import planner_names
    from mcjax.traffic.phase import episode_slice, traffic_batch

    batch = traffic_batch(cfg, np.arange(episodes))
    runs = [(p, cfg, p) for p in planners if p in planner_names()]
    cold = cfg.replace(**{"nmpc.warm_start": "none"})
    runs.append(("proposed (cold NMPC)", cold, "proposed"))
    out = {}
    for label, c, p in runs:
        dec, mpc, it = [], [], []
        try:
            for i in range(episodes):
                r = run_episode(c, p, episode_slice(batch, i), trace=True)
                dec += list(r.trace["t_decision_ms"].dropna())
                mpc += list(r.trace["t_nmpc_ms"].dropna())
                it += list(r.trace["nmpc_iter"].dropna())
        except (ImportError, NotImplementedError) as e:
            out[label] = {"error": str(e)}
            continue
        d, m = np.array(dec), np.array(mpc)
        t = d + m
        out[label] = {
            "decision_ms": {"median": float(np.median(d)), "p95": float(np.percentile(d, 95))},
            "nmpc_ms": {"median": float(np.median(m)), "p95": float(np.percentile(m, 95))},
            "total_ms": {"median": float(np.median(t)), "p95": float(np.percentile(t, 95))},
            "iterations": {"median": float(np.median(it)), "mean": float(np.mean(it))},
            "steps": int(len(t)),
        }
    return out


def bench_sweep(episodes: int = 24, dask: bool = True, steps: int | None = None) -> dict:
    """The same small sweep with 1 and 2 process workers (and Dask LocalCluster with 2).
    Wall times include starting the executor (pool or cluster), not the JAX compilation."""
    import tempfile

    from mcjax.study import run_study
    from mcjax.sweep import from_data

    base = {"scenario": {"steps": steps}} if steps else {}
    sw = from_data({"name": "bench", "planners": ["proposed", "dmpc", "rmpc"],
                    "episodes": episodes, "seed": 11, "base": base})
    n = len(sw.planners) * episodes
    from mcjax.traffic.phase import POLICIES, traffic_for_episodes

    for _ in traffic_for_episodes(sw.points()[0].config, range(episodes), POLICIES):
        pass  # compile the traffic phase once, outside the timings
    res = {}
    with tempfile.TemporaryDirectory() as tmp:
        setups = [("process_1", "process", 1, None), ("process_2", "process", 2, None)]
        if dask:
            setups.append(("dask_2", "dask", None, 2))
        for label, ex, w, dl in setups:
            t0 = time.perf_counter()
            run_study(sw, f"{tmp}/{label}", executor=ex, workers=w, dask_local=dl, quiet=True)
            dt = time.perf_counter() - t0
            res[label] = {"episodes": n, "wall_s": round(dt, 2),
                          "episodes_per_s": round(n / dt, 2)}
    if dask:  # the cluster's own start and stop, measured alone
        from mcjax.executors import DaskExecutor

        t0 = time.perf_counter()
        DaskExecutor(local_workers=2).close()
        res["dask_cluster_start_stop_s"] = round(time.perf_counter() - t0, 2)
        net = res["dask_2"]["wall_s"] - res["dask_cluster_start_stop_s"]
        res["dask_2"]["episodes_per_s_excluding_cluster_start"] = round(n / max(net, 1e-9), 2)
    base = res["process_1"]["episodes_per_s"]
    res["speedup_2_workers"] = round(res["process_2"]["episodes_per_s"] / base, 2)
    if "dask_2" in res:
        res["dask_vs_process_2"] = round(res["dask_2"]["episodes_per_s"]
                                         / res["process_2"]["episodes_per_s"], 2)
        res["dask_vs_process_2_excluding_cluster_start"] = round(
            res["dask_2"]["episodes_per_s_excluding_cluster_start"]
            / res["process_2"]["episodes_per_s"], 2)
    return res
