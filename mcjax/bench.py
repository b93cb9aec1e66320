"""Benchmarks (``mcjax bench ...``): figures measured side by side in one run, never asserted."""

from __future__ import annotations

import time

import numpy as np

from mcjax.config import Config
from mcjax.distribution import Distribution, inverse_cdf, load_distribution

__all__ = ["bench_traffic", "numpy_traffic_episode"]


def _np_reach(p0, v0, a_lo, a_hi, dt, n, v_max, clip_from):
    """Reachable position interval (Eq. 8) by the speed-profile recursion, for Û straddling
    0: the greatest profile f_j = min(f_{j-1} + T a_hi, v_max), the least
    max(f_{j-1} + T a_lo, 0) (clipped from step ``clip_from`` on), positions by the
    trapezoid of the speeds."""
    lo, hi, fl, fh = [p0], [p0], v0, v0
    for j in range(1, n + 1):
        nh, nl = fh + dt * a_hi, fl + dt * a_lo
        if j >= clip_from:
            nh, nl = min(nh, v_max), max(nl, 0.0)
        hi.append(hi[-1] + 0.5 * dt * (fh + nh))
        lo.append(lo[-1] + 0.5 * dt * (fl + nl))
        fh, fl = nh, nl
    return np.array(lo), np.array(hi)


def _np_occupancy(cfg: Config, p0, v0, a_lo, a_hi, policy: str) -> np.ndarray:
    """Occupancy box f[N+1, 2] of one SV: fine grid (exact) or the authors' coarse grid with
    a quadratic spline (docs/design.md §2.3.2-2.3.3); ``zero`` (DMPC) is always the fine grid."""
    from mcjax.traffic.reachability import spline_matrix

    sc, r = cfg.scenario, cfg.reachability
    n, dt, v_max, ell = sc.horizon, sc.dt_s, cfg.traffic.v_adm_mps, cfg.vehicle.length_m
    if policy == "zero" or r.method == "exact":
        lo, hi = _np_reach(p0, v0, a_lo, a_hi, dt, n, v_max, 1)
    else:
        nc = r.coarse_steps
        lo_c, hi_c = _np_reach(p0, v0, a_lo, a_hi, dt * n / nc, nc, v_max, 2)
        sm = spline_matrix(n, nc)
        lo, hi = sm @ lo_c, sm @ hi_c
        m = 0.5 * (lo + hi)
        lo, hi = np.where(lo > hi, m, lo), np.where(lo > hi, m, hi)
    return np.stack([lo - ell, hi + ell], axis=-1)


def _np_accel(name: str, cfg: Config, dist: Distribution, x, v, s: int, sample: float) -> float:
    """SV s's acceleration under the built-in model ``name`` (mcjax.traffic.models)."""
    t = cfg.traffic
    ahead = s > 0
    if name == "highd_leader":
        return sample if x[s] >= t.lead_trigger_x_m and v[s] < t.speed_cap_mps else 0.0
    if name == "highd_follower":
        short = False
        if ahead:
            gap = x[s - 1] - x[s]
            tg = gap / v[s] if v[s] != 0 else (-np.inf if gap < 0 else np.inf if gap > 0
                                               else np.nan)
            short = bool(tg <= t.follower_time_gap_s)
        return -abs(sample) if v[s] >= t.speed_cap_mps or short else sample
    if name == "idm":
        i = cfg.traffic.idm
        mean = float(np.sum(dist.pmf() * dist.xi))
        free = 1.0 - (max(v[s], 0.0) / i.v0_mps) ** i.delta
        inter = 0.0
        if ahead:
            s_star = i.s0_m + max(0.0, v[s] * i.time_headway_s + v[s] * (v[s] - v[s - 1])
                                  / (2.0 * np.sqrt(i.a_max_mps2 * i.b_mps2)))
            gap = x[s - 1] - x[s] - cfg.vehicle.length_m
            inter = (s_star / max(gap, 1e-3)) ** 2
        a = i.a_max_mps2 * (free - inter) + i.noise_scale * (sample - mean)
        return max(a, -max(v[s], 0.0) / cfg.scenario.dt_s)
    raise NotImplementedError(f"the numpy baseline has no model {name!r}")


def numpy_traffic_episode(cfg: Config, dist: Distribution, u: np.ndarray) -> dict:
    """One episode's traffic phase as a plain per-episode Python/numpy loop, the baseline of
    ``mcjax bench traffic`` and an independent implementation of the same models: sampling
    (from the uniforms ``u`` f[K, S]), Eq. 2, bounds (Eq. 7) and the three policies'
    occupancies. Returns sv_x, sv_v f[K+1, S], sv_a f[K, S], acc_bounds f[K, S, 2] and
    occupancy {policy: f[K, S, N+1, 2]}."""
    from mcjax.traffic.models import model_names, sv_model

    s = cfg.scenario
    n_sv, k_steps, n, dt = s.n_svs, s.steps, s.horizon, s.dt_s
    names = model_names(cfg)
    windows = [sv_model(m).window(cfg, dist) for m in names]
    x, v = np.array(s.sv_x0_m, float), np.array(s.sv_v0_mps, float)
    b_lo = np.full(n_sv, min(cfg.estimation.initial_values))
    b_hi = np.full(n_sv, max(cfg.estimation.initial_values))
    w = cfg.reachability.worst_case_acc_mps2
    xs, vs, acc, bounds = [x], [v], [], []
    occ = {p: np.zeros((k_steps, n_sv, n + 1, 2)) for p in ("estimated", "zero", "worst_case")}
    for k in range(k_steps):
        bounds.append(np.stack([b_lo, b_hi], axis=-1))
        for sv in range(n_sv):
            for pol, (a0, a1) in (("estimated", (b_lo[sv], b_hi[sv])), ("zero", (0.0, 0.0)),
                                  ("worst_case", (-w, w))):
                occ[pol][k, sv] = _np_occupancy(cfg, x[sv], v[sv], a0, a1, pol)
        a = np.empty(n_sv)
        for sv in range(n_sv):
            lo_w, hi_w = windows[sv]
            sample = float(inverse_cdf(dist.xi, dist.cdf, lo_w + (hi_w - lo_w) * u[k, sv]))
            a[sv] = _np_accel(names[sv], cfg, dist, x, v, sv, sample)
        b_lo, b_hi = np.minimum(b_lo, a), np.maximum(b_hi, a)
        x, v = x + dt * v + 0.5 * dt * dt * a, v + dt * a
        xs.append(x)
        vs.append(v)
        acc.append(a)
    return {"sv_x": np.array(xs), "sv_v": np.array(vs), "sv_a": np.array(acc),
            "acc_bounds": np.array(bounds), "occupancy": occ}


def _time_batches(cfg, idx, policies, dist, lean, repeats) -> tuple[float, float]:
    """(first call incl. compilation, best of ``repeats``) wall time of one batch [s]."""
    from mcjax.traffic.phase import traffic_batch

    t0 = time.perf_counter()
    traffic_batch(cfg, idx, policies, dist, lean)
    first = time.perf_counter() - t0
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        traffic_batch(cfg, idx, policies, dist, lean)
        runs.append(time.perf_counter() - t0)
    return first, min(runs)


def bench_traffic(cfg: Config, episodes: int = 10_000, loop_episodes: int = 20,
                  repeats: int = 3, closed_loop: int = 0) -> dict:
    """Batched JAX traffic phase vs. the per-episode numpy loop, measured in the same run:
    all three policies with every output (the API's default), all three as a study stores
    them (lean), the one policy a planner needs (lean), and that in float32. With
    ``closed_loop`` > 0: the largest metric difference float32 storage causes over that many
    episodes per occupancy planner."""
    import jax

    from mcjax.traffic.phase import POLICIES, traffic_batch

    dist = load_distribution(cfg.distribution)
    idx = np.arange(episodes)
    steps = cfg.scenario.steps
    traffic_batch(cfg, idx[: min(episodes, 8)], POLICIES, dist)  # other shape: warm caches
    f32 = cfg.replace(**{"run.occupancy_dtype": "float32"})
    setups = {"all_policies_full": (cfg, POLICIES, False),
              "all_policies_lean": (cfg, POLICIES, True),
              "one_policy_lean": (cfg, ("estimated",), True),
              "one_policy_lean_float32": (f32, ("estimated",), True)}
    rates, compile_s = {}, {}
    for label, (c, pols, lean) in setups.items():
        first, best = _time_batches(c, idx, pols, dist, lean, repeats)
        rates[label] = round(episodes * steps / best)
        compile_s[label] = round(max(first - best, 0.0), 3)
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    for _ in range(loop_episodes):
        numpy_traffic_episode(cfg, dist, rng.random((steps, cfg.scenario.n_svs)))
    t_loop = (time.perf_counter() - t0) / loop_episodes
    looped = steps / t_loop
    out = {
        "episodes": episodes, "steps": steps, "svs": cfg.scenario.n_svs,
        "horizon": cfg.scenario.horizon, "policies": len(POLICIES),
        "devices": jax.local_device_count(), "compile_s": compile_s,
        "episode_steps_per_s": rates,
        "batched_episode_steps_per_s": rates["all_policies_full"],
        "loop_episodes": loop_episodes, "looped_episode_steps_per_s": round(looped),
        "speedup": round(rates["all_policies_full"] / looped, 1),
    }
    if closed_loop:
        out["float32_max_metric_diff"] = _float32_effect(cfg, f32, closed_loop, dist)
    return out


def _float32_effect(cfg: Config, f32: Config, episodes: int, dist) -> dict:
    """Per occupancy planner: the largest |metric(float32) - metric(float64)| over
    ``episodes`` episodes (gaps, max |a|, merge time)."""
    from mcjax.episode import run_episode
    from mcjax.planners import build_planner, get_spec
    from mcjax.traffic.phase import episode_slice, traffic_batch

    out = {}
    for p in ("proposed", "dmpc", "rmpc"):
        pol = (get_spec(p).occupancy,)
        b64 = traffic_batch(cfg, np.arange(episodes), pol, dist, lean=True)
        b32 = traffic_batch(f32, np.arange(episodes), pol, dist, lean=True)
        obj = build_planner(cfg, p, cfg.scenario.n_svs)
        worst = 0.0
        for i in range(episodes):
            m64 = run_episode(cfg, p, episode_slice(b64, i), obj).metrics
            m32 = run_episode(cfg, p, episode_slice(b32, i), obj).metrics
            for k in ("min_d_sv0", "min_d_sv1", "max_abs_acc", "final_speed"):
                d = abs(m64[k] - m32[k])
                worst = max(worst, d) if np.isfinite(d) else worst
        out[p] = float(worst)
    return out


def bench_step(cfg: Config, planners=("proposed", "dmpc", "rmpc", "ia-bmpc"),
               episodes: int = 2, interpreted: bool = True,
               compare: dict | None = None) -> dict:
    """Per-step wall time of the decision layer, the NMPC and their sum, with IPOPT
    iterations, per planner, with compiled NLP functions and (``interpreted``) with the
    interpreted ones side by side; plus the proposed planner's NMPC with each solver
    (fatrop, IPOPT), warm-started and cold; plus, for each ``compare`` override (dotted key
    -> value), every planner but the proposed one with it (row ``"<planner> [key=value]"``),
    so that two settings are measured in one run. The same episodes for every row."""
    from mcjax.episode import run_episode
    from mcjax.planners import planner_names
    from mcjax.traffic.phase import episode_slice, traffic_batch

    batch = traffic_batch(cfg, np.arange(episodes))
    comp = cfg.replace(**{"nmpc.codegen": True})
    runs = []
    for p in planners:
        if p not in planner_names():
            continue
        runs.append((p, comp, p))
        if p != "proposed":
            for k, v in (compare or {}).items():
                runs.append((f"{p} [{k}={v}]", comp.replace(**{k: v}), p))
        if interpreted:
            runs.append((f"{p} (interpreted)", cfg.replace(**{"nmpc.codegen": False}), p))
    if "proposed" in planners:
        for solver in ("fatrop", "ipopt"):
            for warm in ("shift", "none"):
                c = comp.replace(**{"nmpc.solver": solver, "nmpc.warm_start": warm})
                if c != comp:
                    runs.append((f"proposed {solver} {'warm' if warm == 'shift' else 'cold'}",
                                 c, "proposed"))
    out = {}
    for label, c, p in runs:
        dec, mpc, it = [], [], []
        try:
            with _SolverCalls() as calls:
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
            "total_ms": {"median": float(np.median(t)), "p95": float(np.percentile(t, 95)),
                         "mean": float(np.mean(t)), "std": float(np.std(t))},
            "iterations": {"median": float(np.median(it)), "mean": float(np.mean(it))},
            "steps": int(len(t)),
            "solver": calls.summary(len(t)),
        }
    for p in planners:  # compiled vs interpreted, median step
        a, b = out.get(p, {}), out.get(f"{p} (interpreted)", {})
        if "total_ms" in a and "total_ms" in b:
            out[p]["interpreted_vs_compiled"] = b["total_ms"]["median"] / a["total_ms"]["median"]
    ref = out.get("proposed", {}).get("total_ms")
    if ref:  # each planner's step against the proposed planner's, measured in this run
        for label, v in out.items():
            if "total_ms" in v and label != "proposed":
                v["vs_proposed"] = {k: v["total_ms"][k] / ref[k] for k in ("mean", "p95")}
    return out


_FUNCTION_STATS = ("t_wall_nlp_f", "t_wall_nlp_g", "t_wall_nlp_grad_f", "t_wall_nlp_jac_g",
                   "t_wall_nlp_hess_l", "t_wall_nlp_grad", "t_wall_nlp_jac_f",
                   "t_wall_linearise")


class _SolverCalls:
    """Every nlpsol call of the NMPC-based planners while in the ``with`` block
    (:func:`mcjax.planners.nmpc.call_solver` wrapped, as ``analysis/ia_bmpc_trace.py``
    does): where a step's time goes, i.e. the solver calls per step (relaxation levels and
    retries), the time in the NLP's function evaluations, the rest of the call (IPOPT's or
    fatrop's own work, its linear solver), the iterations per call and the share of time in
    calls that failed."""

    def __init__(self):
        self.calls: list[tuple[float, float, int, bool]] = []  # wall s, functions s, it, ok

    def __enter__(self):
        import mcjax.planners.nmpc as nmpc_mod

        self._mod, self._orig = nmpc_mod, nmpc_mod.call_solver

        def call(solver, args):
            sol, st, wall = self._orig(solver, args)
            fn = sum(float(st.get(k, 0.0) or 0.0) for k in _FUNCTION_STATS)
            self.calls.append((wall, fn, int(st.get("iter_count", 0) or 0),
                               bool(st.get("success", False))))
            return sol, st, wall

        nmpc_mod.call_solver = call
        return self

    def __exit__(self, *exc):
        self._mod.call_solver = self._orig

    def summary(self, steps: int) -> dict:
        if not self.calls or steps == 0:
            return {}
        wall, fn, it, ok = (np.array(x) for x in zip(*self.calls, strict=True))
        return {"calls_per_step": len(wall) / steps,
                "functions_ms_per_step": 1e3 * fn.sum() / steps,
                "solver_ms_per_step": 1e3 * (wall - fn).sum() / steps,
                "iterations_per_call": float(it.mean()),
                "ms_per_iteration": 1e3 * wall.sum() / max(int(it.sum()), 1),
                "failed_calls_time_share": float(wall[~ok].sum() / wall.sum())
                if wall.sum() > 0 else 0.0}


def _first_episode_s(steps: int | None) -> float:
    """Wall time of a whole ``mcjax run`` of one episode in a new process, warm caches: the
    start-up a user waits for (imports, the traffic phase's compilation or its cache, worker
    start, solver construction, one episode)."""
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as tmp:
        sweep = Path(tmp) / "one.toml"
        sweep.write_text('planners = ["proposed"]\nepisodes = 1\n'
                         + (f"[base]\nscenario.steps = {steps}\n" if steps else ""))
        best = float("inf")
        for i in range(3):  # the first run warms the caches
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "mcjax.cli", "run", str(sweep), "--out",
                            f"{tmp}/o{i}", "--quiet", "--workers", "1"], check=True,
                           capture_output=True)
            if i:
                best = min(best, time.perf_counter() - t0)
    return round(best, 2)


def bench_sweep(episodes: int = 24, dask: bool = True, steps: int | None = None) -> dict:
    """The same small sweep serially, with 1 and 2 process workers and on a Dask
    LocalCluster with 2 (batches of 4 episodes per Dask task, the default, and one), side by
    side; wall times include starting the executor, not the JAX compilation or dask's
    imports; and the time to a first episode from a new process with warm caches."""
    import tempfile

    from mcjax.study import run_study
    from mcjax.sweep import from_data

    base = {"scenario": {"steps": steps}} if steps else {}
    sw = from_data({"name": "bench", "planners": ["proposed", "dmpc", "rmpc"],
                    "episodes": episodes, "seed": 11, "base": base})
    n = len(sw.planners) * episodes
    from mcjax.traffic.phase import POLICIES, traffic_for_episodes

    for _ in traffic_for_episodes(sw.points()[0].config, range(episodes), POLICIES, lean=True):
        pass  # compile the traffic phase once, outside the timings
    res: dict = {}
    if dask:
        from mcjax.executors import DaskExecutor

        DaskExecutor(local_workers=2).close()  # dask's imports, outside the timings
        t0 = time.perf_counter()  # the cluster's own start and stop, measured alone
        DaskExecutor(local_workers=2).close()
        res["dask_cluster_start_stop_s"] = round(time.perf_counter() - t0, 2)
    with tempfile.TemporaryDirectory() as tmp:
        setups = [("serial", "serial", None, None, 1), ("process_1", "process", 1, None, 1),
                  ("process_2", "process", 2, None, 1)]
        if dask:
            setups += [("dask_2", "dask", None, 2, 4), ("dask_2_batch_1", "dask", None, 2, 1)]
        for label, ex, w, dl, batch in setups:
            t0 = time.perf_counter()
            run_study(sw, f"{tmp}/{label}", executor=ex, workers=w, dask_local=dl, quiet=True,
                      dask_batch=batch)
            dt = time.perf_counter() - t0
            res[label] = {"episodes": n, "wall_s": round(dt, 2),
                          "episodes_per_s": round(n / dt, 2)}
    base = res["process_1"]["episodes_per_s"]
    res["speedup_2_workers"] = round(res["process_2"]["episodes_per_s"] / base, 2)
    if dask:
        for label in ("dask_2", "dask_2_batch_1"):
            res[f"{label}_vs_process_2"] = round(res[label]["episodes_per_s"]
                                                 / res["process_2"]["episodes_per_s"], 2)
        res["dask_vs_process_2"] = res["dask_2_vs_process_2"]
    res["first_episode_s"] = _first_episode_s(steps)
    return res
