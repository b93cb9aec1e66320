"""One closed-loop episode -> metrics (+ optional per-step trace), and replay files.

The loop (docs/design.md §1.7): at each step k = 0..K-1 the planner sees the SV states at k and its
occupancies, plans, and the EV advances by f(x_k, u_0) (``nmpc.advance = "integrate"``) or to
column 1 of the NMPC prediction (``"prediction"``, the authors' choice). SVs follow their
recorded/sampled trajectories (they do not react to the EV).

Metrics come from :mod:`mcjax.metrics` (the registry; docs/design.md §3.5): ``success`` and
``failure_cause``, ``approach``, ``merge_time_s``, ``min_d_sv{s}`` and the other gaps,
``max_abs_acc``, solver counts and wall times. The trace has one row per step k = 0..K (the
last row is the final state) with the EV and SV states, the planner's per-step outputs and
the per-step geometry behind the metrics (``gap_sv{s}``, ``lat_overlap_sv{s}``,
``box_sv{s}``, ``center_sv{s}``, ``in_lane2``), so every metric can be recomputed from it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from mcjax.config import Config, ConfigError
from mcjax.dynamics import ev_step
from mcjax.metrics import EpisodeLog, compute_metrics
from mcjax.planners import Observation, build_planner, get_spec
from mcjax.stop import check_stop

__all__ = ["EpisodeResult", "run_episode", "read_replay", "ReplayError", "EpisodeTimeout",
           "episode_log", "STEP_COLUMNS"]

# per planner call, in every trace and behind the solver/timing metrics
STEP_COLUMNS = ("delta", "eta", "nmpc_success", "nmpc_status", "nmpc_iter", "fallback",
                "t_decision_ms", "t_nmpc_ms", "t_step_ms")


class ReplayError(ConfigError):
    """A replay file that cannot be used."""


class EpisodeTimeout(RuntimeError):
    """The episode ran past ``run.episode_timeout_s``."""


# physically meaningful values of a recorded SV (positions along a road of <= 100 km)
REPLAY_RANGES = {"t": (0.0, 1e5), "x": (-1e5, 1e5), "v": (-100.0, 150.0), "a": (-30.0, 30.0)}


@dataclass(frozen=True)
class EpisodeResult:
    """One closed-loop episode's outcome: its metric columns, and its per-step trace and
    log when asked for."""

    metrics: dict
    trace: pd.DataFrame | None = None
    log: EpisodeLog | None = None


@dataclass(frozen=True)
class _NoSolver:
    """The solver statistics of a step whose planner reports none (``StepPlan.nmpc`` None)."""

    success: bool = True
    status: str = "none"
    iterations: int = 0
    fallback: bool = False
    wall_s: float = 0.0


_NO_SOLVER = _NoSolver()


def run_episode(cfg: Config, planner: str, traffic, planner_obj=None,
                trace: bool = False, metrics: tuple[str, ...] | None = None) -> EpisodeResult:
    """Run one closed-loop episode against one episode's traffic (numpy
    :class:`mcjax.traffic.EpisodeTraffic` without the batch axis).

    ``planner_obj`` is a planner built once per worker (:func:`mcjax.planners.build_planner`);
    built here when not given. ``metrics``: registry names to compute (default: all). The EV
    starts at ``traffic.ev_init`` (a random initial state) or ``scenario.ev_init``.
    """
    spec = get_spec(planner)
    sv_x, sv_v = np.asarray(traffic.sv_x), np.asarray(traffic.sv_v)
    k_steps = sv_x.shape[0] - 1
    n_svs = sv_x.shape[1]
    obj = planner_obj or build_planner(cfg, planner, n_svs)
    obj.reset()
    occ = traffic.occupancy[spec.occupancy] if spec.occupancy else None
    bounds = getattr(traffic, "acc_bounds", None)
    veh, dt = cfg.vehicle, cfg.scenario.dt_s
    sv_y = np.full_like(sv_x, cfg.scenario.lane_center_m(1))
    ev = np.zeros((k_steps + 1, 5))
    ev[0] = getattr(traffic, "ev_init", cfg.scenario.ev_init)
    cols: dict[str, list] = {c: [] for c in STEP_COLUMNS}
    infos: list[dict] = []
    limit = cfg.run.episode_timeout_s
    start = time.perf_counter()
    for k in range(k_steps):
        check_stop()  # a Ctrl-C of the command line, acted upon between steps
        t0 = time.perf_counter()
        if limit > 0 and t0 - start > limit:
            raise EpisodeTimeout(f"{t0 - start:.1f} s > run.episode_timeout_s = {limit:g} s "
                                 f"before step {k} of {k_steps}")
        plan = obj.plan(Observation(k, ev[k], sv_x[k], sv_v[k], sv_y[k],
                                    occ[k] if occ is not None else None,
                                    bounds[k] if bounds is not None else None))
        res = plan.nmpc if plan.nmpc is not None else _NO_SOLVER
        if cfg.nmpc.advance == "prediction":
            ev[k + 1] = plan.x_pred[:, 1]
        else:
            ev[k + 1] = ev_step(ev[k], plan.u0, dt, veh.lf_m, veh.lr_m)
        step_s = time.perf_counter() - t0
        for c, v in zip(STEP_COLUMNS, (plan.u0[0], plan.u0[1], res.success, res.status,
                                       res.iterations, res.fallback, 1e3 * plan.decision_s,
                                       1e3 * res.wall_s, 1e3 * step_s), strict=True):
            cols[c].append(v)
        infos.append(plan.info)
    step = {c: np.asarray(v) for c, v in cols.items()}
    if infos and "qp_infeasible" in infos[0]:
        step["qp_infeasible"] = np.array([i["qp_infeasible"] for i in infos])
    log = EpisodeLog(dt, ev, sv_x, sv_v, sv_y, step)
    m = compute_metrics(log, cfg, metrics)
    df = _trace(log, cfg, traffic, infos) if trace else None
    return EpisodeResult(m, df, log)


def episode_log(cfg: Config, trace: pd.DataFrame) -> EpisodeLog:
    """The metrics' view of a saved trace (:meth:`mcjax.metrics.EpisodeLog.from_trace`)."""
    return EpisodeLog.from_trace(trace, cfg)


def _trace(log: EpisodeLog, cfg: Config, traffic, infos: list[dict]) -> pd.DataFrame:
    """The per-step trace: rows k = 0..K (the last: the final state, NaN controls)."""
    k_steps, n_sv = log.ev.shape[0] - 1, log.n_svs
    nan = np.full(1, np.nan)
    data: dict[str, np.ndarray] = {"k": np.arange(k_steps + 1), "t": log.dt * np.arange(
        k_steps + 1)}
    for j, c in enumerate(("ev_x", "ev_y", "ev_phi", "ev_v", "ev_a")):
        data[c] = log.ev[:, j]
    for s in range(n_sv):
        data[f"sv{s}_x"], data[f"sv{s}_v"] = log.sv_x[:, s], log.sv_v[:, s]
        data[f"sv{s}_y"] = log.sv_y[:, s]
        data[f"sv{s}_a"] = np.concatenate([np.asarray(traffic.sv_a)[:, s], nan])
        data[f"sv{s}_acc_lo"] = np.concatenate([np.asarray(traffic.acc_bounds)[:, s, 0], nan])
        data[f"sv{s}_acc_hi"] = np.concatenate([np.asarray(traffic.acc_bounds)[:, s, 1], nan])
    df = pd.DataFrame(data)
    steps = pd.DataFrame(infos) if infos else pd.DataFrame()
    for c in STEP_COLUMNS:
        steps[c] = log.step[c]
    df = pd.concat([df, steps.reindex(range(k_steps + 1))], axis=1)
    g = log.geometry(cfg)
    df["in_lane2"] = g["in_lane2"]
    for s in range(n_sv):
        for name in ("gap", "lat_overlap", "box", "center"):
            df[f"{name}_sv{s}"] = g[name][:, s]
    return df


# ----------------------------------------------------------------------------- replay


def read_replay(path: str | Path, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read recorded SV trajectories: CSV or parquet with columns ``t, sv, x, v[, a]``, one
    row per SV per step. Returns sv_x, sv_v f[K+1, S] and sv_a f[K, S]; a missing ``a`` is
    derived as (v_{k+1} - v_k)/T. ``a`` may be empty on the last row of each SV (never
    applied). Raises :class:`ReplayError` naming the problem."""
    p = Path(path)
    if not p.is_file():
        raise ReplayError(f"replay file {str(p)!r}: not found")
    try:
        df = pd.read_parquet(p) if p.suffix in (".parquet", ".pq") else pd.read_csv(p)
    except Exception as e:  # noqa: BLE001 - any reader failure is a bad file
        raise ReplayError(f"replay file {str(p)!r}: unreadable ({type(e).__name__}: {e})") from None
    missing = [c for c in ("t", "sv", "x", "v") if c not in df.columns]
    if missing:
        raise ReplayError(f"replay file {str(p)!r}: missing column(s) {missing}")
    for c in ("t", "x", "v"):
        bad = df[c].isna() | ~np.isfinite(pd.to_numeric(df[c], errors="coerce"))
        if bad.any():
            i = int(np.flatnonzero(bad.to_numpy())[0])
            raise ReplayError(f"replay file {str(p)!r}: {c} at row {i + 2} = {df[c].iloc[i]!r}: "
                              "must be a finite number")
    sv = pd.to_numeric(df["sv"], errors="coerce")
    bad = sv.isna() | (sv != np.round(sv))
    if bad.any():
        i = int(np.flatnonzero(bad.to_numpy())[0])
        raise ReplayError(f"replay file {str(p)!r}: sv at row {i + 2} = {df['sv'].iloc[i]!r}: "
                          "must be an integer SV index")
    df = df.assign(sv=sv.astype(int))
    for c, (lo, hi) in REPLAY_RANGES.items():
        if c not in df.columns:
            continue
        vals = pd.to_numeric(df[c], errors="coerce")
        out = (vals < lo) | (vals > hi)
        if out.any():
            i = int(np.flatnonzero(out.to_numpy())[0])
            raise ReplayError(f"replay file {str(p)!r}: {c} at row {i + 2} = {vals.iloc[i]!r}: "
                              f"must lie within [{lo:g}, {hi:g}] (physically meaningful)")
    svs = sorted(int(v) for v in df["sv"].unique())
    if svs != list(range(len(svs))):
        raise ReplayError(f"replay file {str(p)!r}: sv = {svs}: must be 0..S-1")
    groups = [df[df["sv"] == s].sort_values("t") for s in svs]
    t = groups[0]["t"].to_numpy(float)
    if len(t) < 2:
        raise ReplayError(f"replay file {str(p)!r}: needs at least 2 time steps")
    for s, g in zip(svs, groups, strict=True):
        if not np.array_equal(g["t"].to_numpy(float), t):
            raise ReplayError(f"replay file {str(p)!r}: sv {s} has other times than sv 0")
    steps = np.diff(t)
    if not np.allclose(steps, dt, rtol=0, atol=1e-9 + 1e-9 * abs(dt)):
        i = int(np.flatnonzero(~np.isclose(steps, dt, rtol=0, atol=1e-9))[0])
        raise ReplayError(f"replay file {str(p)!r}: time step {steps[i]!r} at t = {t[i]!r}: "
                          f"must be uniform and equal to scenario.dt_s = {dt}")
    sv_x = np.stack([g["x"].to_numpy(float) for g in groups], axis=1)
    sv_v = np.stack([g["v"].to_numpy(float) for g in groups], axis=1)
    if "a" in df.columns:
        a = np.stack([pd.to_numeric(g["a"], errors="coerce").to_numpy(float) for g in groups],
                     axis=1)[:-1]
        if not np.all(np.isfinite(a)):
            k, s = np.argwhere(~np.isfinite(a))[0]
            raise ReplayError(f"replay file {str(p)!r}: a of sv {s} at t = {t[k]!r}: must be "
                              "a finite number (only the last step may be empty)")
    else:
        a = np.diff(sv_v, axis=0) / dt
    return sv_x, sv_v, a
