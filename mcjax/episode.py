"""One closed-loop episode -> metrics (+ optional per-step trace), and replay files.

The loop (spec §1.3): at each step k = 0..K-1 the planner sees the SV states at k and its
occupancies, plans, and the EV advances by f(x_k, u_0) (``nmpc.advance = "integrate"``) or to
column 1 of the NMPC prediction (``"prediction"``, the authors' choice). SVs follow their
recorded/sampled trajectories (they do not react to the EV).

Metrics (paper §V-A, made precise in spec §1.5): ``success`` (in lane 2 at the end, no
collision), ``approach`` (ahead / between / after / none, at the first in-lane-2 step),
``min_d_sv{s}`` (minimum box-to-box distance while the EV is in lane 2; NaN if never),
``max_abs_acc``, ``collision``, ``merge_time_s``, ``qp_infeasible``, ``nmpc_failures``,
``fallbacks`` and wall times. "In lane 2" is |y - y_lane2| <= ``metrics.lane2_tol_m``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from mcjax.config import Config, ConfigError
from mcjax.dynamics import ev_step
from mcjax.planners import build_planner, get_spec

__all__ = ["EpisodeResult", "run_episode", "box_distance", "read_replay", "ReplayError",
           "METRIC_COLUMNS"]

METRIC_COLUMNS = [
    "success", "approach", "collision", "collision_sv", "collision_road", "merge_time_s",
    "max_abs_acc", "qp_infeasible", "nmpc_failures", "fallbacks", "relaxed_steps",
    "nmpc_iter_mean",
    "decision_ms_mean", "decision_ms_max", "nmpc_ms_mean", "nmpc_ms_max", "step_ms_mean",
    "step_ms_max", "steps",
]


class ReplayError(ConfigError):
    """A replay file that cannot be used."""


@dataclass
class EpisodeResult:
    metrics: dict
    trace: pd.DataFrame | None = None


def box_distance(dx, dy, length: float, width: float):
    """Distance between two axis-aligned length x width boxes whose centres differ by
    (dx, dy): sqrt(max(|dx| - l, 0)^2 + max(|dy| - w, 0)^2); 0 when they overlap."""
    ex = np.maximum(np.abs(dx) - length, 0.0)
    ey = np.maximum(np.abs(dy) - width, 0.0)
    return np.hypot(ex, ey)


def _rotated_overlap(x, y, phi, sx, sy, length, width) -> bool:
    """Separating-axis test: EV box rotated by phi vs an axis-aligned SV box."""
    c, s = math.cos(phi), math.sin(phi)
    hl, hw = length / 2, width / 2
    corners = np.array([[x + c * a - s * b, y + s * a + c * b]
                        for a in (-hl, hl) for b in (-hw, hw)])
    sv = np.array([[sx + a, sy + b] for a in (-hl, hl) for b in (-hw, hw)])
    for ax in (np.array([1.0, 0.0]), np.array([0.0, 1.0]), np.array([c, s]), np.array([-s, c])):
        p1, p2 = corners @ ax, sv @ ax
        if p1.max() <= p2.min() or p2.max() <= p1.min():
            return False
    return True


def compute_metrics(cfg: Config, ev: np.ndarray, sv_x: np.ndarray) -> dict:
    """Outcome metrics from the EV states f[K+1, 5] and SV positions f[K+1, S]."""
    veh, sc = cfg.vehicle, cfg.scenario
    sv_y = sc.lane_center_m(1)
    x, y = ev[:, 0], ev[:, 1]
    in2 = np.abs(y - sv_y) <= cfg.metrics.lane2_tol_m
    d = box_distance(x[:, None] - sv_x, y[:, None] - sv_y, veh.length_m, veh.width_m)
    if cfg.metrics.rotated_ev_box:
        hit = np.array([[_rotated_overlap(x[k], y[k], ev[k, 2], sv_x[k, s], sv_y,
                                          veh.length_m, veh.width_m)
                         for s in range(sv_x.shape[1])] for k in range(len(x))])
    else:
        hit = (np.abs(x[:, None] - sv_x) < veh.length_m) & (np.abs(y[:, None] - sv_y) < veh.width_m)
    road = (x + 0.5 * veh.length_m > sc.x_ter_m) & (y < sc.lane_width_m)
    m: dict = {}
    first = int(np.argmax(in2)) if in2.any() else -1
    if first >= 0:
        xe, xs = x[first], sv_x[first]
        m["approach"] = ("ahead" if xe > xs.max() else "after" if xe < xs.min() else "between")
        m["merge_time_s"] = first * sc.dt_s
    else:
        m["approach"], m["merge_time_s"] = "none", math.nan
    for s in range(sv_x.shape[1]):
        m[f"min_d_sv{s}"] = float(d[in2, s].min()) if in2.any() else math.nan
    m["collision_sv"] = bool(hit.any())
    m["collision_road"] = bool(road.any())
    m["collision"] = m["collision_sv"] or m["collision_road"]
    m["success"] = bool(in2[-1] and not m["collision"])
    m["max_abs_acc"] = float(np.max(np.abs(ev[:, 4])))
    return m


def run_episode(cfg: Config, planner: str, traffic, planner_obj=None,
                trace: bool = False) -> EpisodeResult:
    """Run one closed-loop episode against one episode's traffic (numpy
    :class:`mcjax.montecarlo.EpisodeTraffic` without the batch axis).

    ``planner_obj`` is a planner built once per worker (:func:`mcjax.planners.build_planner`);
    built here when not given.
    """
    spec = get_spec(planner)
    sv_x, sv_v = np.asarray(traffic.sv_x), np.asarray(traffic.sv_v)
    k_steps = sv_x.shape[0] - 1
    n_svs = sv_x.shape[1]
    obj = planner_obj or build_planner(cfg, planner, n_svs)
    obj.reset()
    occ = traffic.occupancy[spec.policy] if spec.policy else None
    veh, dt = cfg.vehicle, cfg.scenario.dt_s
    ev = np.zeros((k_steps + 1, 5))
    ev[0] = cfg.scenario.ev_init
    rows: list[dict] = []
    t_dec, t_mpc, iters = np.zeros(k_steps), np.zeros(k_steps), np.zeros(k_steps)
    failures = fallbacks = relaxed = infeasible = 0
    for k in range(k_steps):
        t0 = time.perf_counter()
        plan = obj.plan(ev[k], sv_x[k], sv_v[k], occ[k] if occ is not None else None)
        res = plan.nmpc
        if cfg.nmpc.advance == "prediction":
            ev[k + 1] = plan.x_pred[:, 1]
        else:
            ev[k + 1] = ev_step(ev[k], plan.u0, dt, veh.lf_m, veh.lr_m)
        step_s = time.perf_counter() - t0
        t_dec[k], t_mpc[k], iters[k] = plan.decision_s, res.wall_s, res.iterations
        failures += not res.success
        # "relaxed": a soft-constrained solve (IA-BMPC) that had to violate a constraint
        relaxed += res.fallback == "relaxed"
        fallbacks += bool(res.fallback) and res.fallback != "relaxed"
        infeasible += int(plan.info.get("qp_infeasible", 0))
        if trace:
            rows.append(_trace_row(k, dt, ev[k], plan, traffic, step_s))
    m = compute_metrics(cfg, ev, sv_x)
    m.update({
        "qp_infeasible": infeasible, "nmpc_failures": failures, "fallbacks": fallbacks,
        "relaxed_steps": relaxed,
        "nmpc_iter_mean": float(iters.mean()),
        "decision_ms_mean": 1e3 * float(t_dec.mean()), "decision_ms_max": 1e3 * float(t_dec.max()),
        "nmpc_ms_mean": 1e3 * float(t_mpc.mean()), "nmpc_ms_max": 1e3 * float(t_mpc.max()),
        "step_ms_mean": 1e3 * float((t_dec + t_mpc).mean()),
        "step_ms_max": 1e3 * float((t_dec + t_mpc).max()),
        "decision_ms_std": 1e3 * float(t_dec.std()), "nmpc_ms_std": 1e3 * float(t_mpc.std()),
        "step_ms_std": 1e3 * float((t_dec + t_mpc).std()),
        "steps": k_steps,
    })
    df = None
    if trace:
        rows.append(_trace_row(k_steps, dt, ev[k_steps], None, traffic, 0.0))
        df = pd.DataFrame(rows)
        sv_y = cfg.scenario.lane_center_m(1)
        df["in_lane2"] = np.abs(df["ev_y"] - sv_y) <= cfg.metrics.lane2_tol_m
        for s in range(n_svs):
            df[f"d_sv{s}"] = box_distance(df["ev_x"] - df[f"sv{s}_x"], df["ev_y"] - sv_y,
                                          veh.length_m, veh.width_m)
    return EpisodeResult(m, df)


def _trace_row(k, dt, x, plan, traffic, step_s) -> dict:
    row = {"k": k, "t": k * dt, "ev_x": x[0], "ev_y": x[1], "ev_phi": x[2], "ev_v": x[3],
           "ev_a": x[4]}
    n_sv = traffic.sv_x.shape[1]
    last = k >= traffic.sv_a.shape[0]
    for s in range(n_sv):
        row[f"sv{s}_x"] = float(traffic.sv_x[k, s])
        row[f"sv{s}_v"] = float(traffic.sv_v[k, s])
        row[f"sv{s}_a"] = math.nan if last else float(traffic.sv_a[k, s])
        row[f"sv{s}_acc_lo"] = math.nan if last else float(traffic.acc_bounds[k, s, 0])
        row[f"sv{s}_acc_hi"] = math.nan if last else float(traffic.acc_bounds[k, s, 1])
    if plan is None:
        row.update({"delta": math.nan, "eta": math.nan})
        return row
    res = plan.nmpc
    row.update({"delta": plan.u0[0], "eta": plan.u0[1]})
    row.update(plan.info)
    row.update({"nmpc_success": res.success, "nmpc_status": res.status,
                "nmpc_iter": res.iterations, "fallback": res.fallback,
                "t_decision_ms": 1e3 * plan.decision_s, "t_nmpc_ms": 1e3 * res.wall_s,
                "t_step_ms": 1e3 * step_s})
    return row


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
