"""Episode metrics: named functions of one episode's log (plus the config), in a registry.

A metric is ``fn(log: EpisodeLog, cfg: Config)`` returning a scalar (one column named after
the metric), an array f[S] over the SVs (columns ``{name}_sv{s}``) or a dict of columns. The
built-ins below register themselves the same way a user's metric does::

    from mcjax.metrics import register_metric

    @register_metric("max_abs_steer")
    def max_abs_steer(log, cfg):
        return float(abs(log.step["delta"]).max())

A sweep file names extra metrics by ``module:function`` (``metrics = ["mypkg.m:fn"]``); they
are imported in every worker and appear as columns. A user metric's columns are its own: a
name or a returned column that is already a row's column (:func:`column_clash`: the key
``point, planner, episode``, the bookkeeping ``failed, error, init_draws``, a config key,
i.e. a swept parameter, a built-in metric's, or one an estimate adds, ``log_weight, stage,
level, z_sha``) is refused, at load by the sweep (its name, and the columns it returns for a
synthetic episode, :func:`probe_columns`) and at run time by :func:`compute_metrics`
(:class:`MetricError`). A metric's value is a number, a boolean or a string, one kind per
column over the run. A metric that raises (anything: SystemExit and KeyboardInterrupt too,
but not the user's own Ctrl-C) is not its episode's planner failure: the run stops in one
line naming the metric, the rows written so far kept (docs/design.md §4.4). The same code
computes the metrics of a running episode and of a saved trace
(:meth:`EpisodeLog.from_trace`), so any metric can be recomputed from a trace.

Outcome definitions (docs/design.md §3.5), with y_2 the lane-2 centre, l/w the vehicle length
and width and x_ter the end of lane 1:

- ``success``: (a) the final state is in lane 2, |y - y_2| <= ``metrics.lane2_tol_m``;
  (b) at no step k = 0..K do the EV and an SV box overlap (|dx| < l and |dy| < w, or the EV
  box rotated by phi with ``metrics.rotated_ev_box``); (c) the EV never passes x_ter in
  lane 1: no step has x >= x_ter and y < w_lane, and where x crosses x_ter between two steps
  the linearly interpolated y is >= w_lane. (c) also catches an EV that merged and steered
  back below y = w_lane beyond the lane end. ``failure_cause`` is the first failed condition
  in the order ``collision_sv``, ``lane_end``, ``not_in_lane2`` ("" on success).
- ``min_d_sv{s}``: the minimum bumper gap |x_EV - x_SV| - l over the steps at which the two
  boxes overlap laterally (|y_EV - y_SV| < w), NaN if they never do; with ``metrics.gap =
  "lane2"`` over the steps with the EV in lane 2 instead. Negative in a collision.
- ``min_d_lane2_sv{s}``: the same over the in-lane-2 steps, whatever ``metrics.gap`` says;
  ``min_box_sv{s}``, ``min_center_sv{s}``: minimum box-to-box and centre distance, all steps.
- ``merge_time_s``: the first step time with the EV centre at or above the lane border
  y = w_lane; ``lane2_time_s``: the first in lane 2; ``approach`` at that step: ``ahead`` of
  every SV, ``after`` every SV or ``between`` (``merge_slot`` = number of SVs ahead).
- ``max_abs_acc``, ``max_abs_jerk`` (from the states: (a_{k+1} - a_k)/T), ``min_speed``,
  ``final_speed``; solver counts and per-step wall times.
"""

from __future__ import annotations

import functools
import importlib
import math
import re
import sys
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mcjax.config import Config, ConfigError
from mcjax.stop import users_interrupt

__all__ = [
    "EpisodeLog",
    "MetricError",
    "register_metric",
    "metric_params",
    "registered_metrics",
    "resolve_metric",
    "compute_metrics",
    "add_import_paths",
    "builtin_columns",
    "column_clash",
    "KEY_COLUMNS",
    "BOOKKEEPING_COLUMNS",
    "WEIGHT_COLUMNS",
    "value_kind",
    "column_owner",
    "step_geometry",
    "box_distance",
    "FAILURE_CAUSES",
]

FAILURE_CAUSES = ("collision_sv", "lane_end", "not_in_lane2")

# the columns of every row besides its metrics (mcjax.executors.run_task / failure_row):
# the key of a row (mcjax.io.KEY) and its bookkeeping
KEY_COLUMNS = ("point", "planner", "episode")
BOOKKEEPING_COLUMNS = ("failed", "error", "init_draws")
# the columns an estimate adds to each row (mcjax.estimation: its stage and level, the
# importance weight and the digest of the episode's inputs); reserved in a plain run too,
# where a column of that name would make the rows look weighted
# and splitting's genealogy: an episode's replicate, its number there, its parent's, the
# step it branched off after, the first draw it descends from, its running score f[K]
WEIGHT_COLUMNS = ("log_weight", "stage", "level", "z_sha", "split_replicate",
                  "split_episode", "split_parent", "split_branch_step", "split_root",
                  "split_score")

MetricFn = Callable[["EpisodeLog", Config], Any]
_REGISTRY: dict[str, MetricFn] = {}
BUILTIN: tuple[str, ...] = ()  # the built-in metrics' names, set below them


class MetricError(ValueError):
    """A metric broke the row contract (a column already taken, a wrong shape); the
    message names the metric and the column."""


_PARAMS: dict[str, Mapping[str, Any]] = {}  # declared parameter tables, by metric name


def register_metric(name: str, fn: MetricFn | None = None,
                    params: Mapping[str, Any] | None = None):
    """Register ``fn`` under ``name`` (usable as a decorator). Re-registering a name
    replaces it (a module reloaded in a worker), except a built-in's: that is refused.

    ``params`` (or a ``params`` attribute of ``fn``) declares the metric's parameter table,
    name -> default or :class:`mcjax.plugins.Param`; its values come from the config's
    top-level table named after the metric (``[max_abs_steer] scale = 2``) and are read by
    :func:`metric_params`."""

    def deco(f: MetricFn) -> MetricFn:
        if name in BUILTIN and _REGISTRY[name] is not f:
            raise ValueError(f"register_metric: {name!r} is a built-in metric (choose another "
                             "name)")
        _REGISTRY[name] = f
        decl = params if params is not None else getattr(f, "params", None)
        if decl:
            _PARAMS[name] = dict(decl)
        else:
            _PARAMS.pop(name, None)
        return f

    return deco(fn) if fn is not None else deco


def metric_params(cfg: Config, name: str) -> dict[str, Any]:
    """A metric's parameters: its table in ``cfg`` over its declared defaults."""
    from mcjax.plugins import table_defaults

    return {**table_defaults(_PARAMS.get(name, {})), **cfg.plugins.get(name, {})}


def declared_params(name: str) -> dict[str, Any]:
    return dict(_PARAMS.get(name, {}))


def registered_metrics() -> list[str]:
    return list(_REGISTRY)


def resolve_metric(spec: str) -> str:
    """Import a user metric ``module:function`` (registering it under ``function``'s name
    unless the module registered it itself) and return its registry name."""
    if ":" not in spec:
        if spec in _REGISTRY:
            return spec
        raise ConfigError(f"metrics = {spec!r}: expected 'module:function'")
    mod, _, attr = spec.partition(":")
    try:
        fn = getattr(importlib.import_module(mod), attr)
    except BaseException as e:  # noqa: BLE001 - the user's module may raise anything on import
        if users_interrupt(e):  # the user's Ctrl-C goes on; SystemExit etc. are its own
            raise
        msg = " ".join(str(e).split())[:300]
        raise ConfigError(f"metrics = {spec!r}: cannot import ({type(e).__name__}: {msg})"
                          ) from None
    if not callable(fn):
        raise ConfigError(f"metrics = {spec!r}: not a function")
    for name, f in _REGISTRY.items():
        if f is fn:
            return name
    if attr in BUILTIN:  # registering would replace the built-in in this process
        raise ConfigError(f"metrics = {spec!r}: {attr!r} is a built-in metric's name "
                          "(rename the function)")
    register_metric(attr, fn)
    return attr


def add_import_paths(paths: Iterable[str]) -> None:
    """Put folders (a sweep file's, :attr:`mcjax.sweep.Sweep.import_paths`) on ``sys.path``,
    at the end: a user's module there is found without PYTHONPATH but cannot shadow mcjax,
    the standard library or an installed package."""
    for p in paths:
        if p not in sys.path:
            sys.path.append(p)


@dataclass(frozen=True, eq=False)
class EpisodeLog:
    """One episode as metrics see it. K = planner steps, S = SVs.

    ev: f[K+1, 5] EV states [x, y, phi, v, a] at k = 0..K; sv_x, sv_v: f[K+1, S]; sv_y:
    f[K+1, S] SV lateral positions; step: per planner call k = 0..K-1 arrays f[K] (``delta``,
    ``eta``, ``t_decision_ms``, ``t_nmpc_ms``, ``t_step_ms``, ``nmpc_iter``, ``nmpc_success``,
    ``fallback``, ``qp_infeasible``, ...; a trace's columns).
    """

    dt: float
    ev: np.ndarray
    sv_x: np.ndarray
    sv_v: np.ndarray
    sv_y: np.ndarray
    step: Mapping[str, np.ndarray] = field(default_factory=dict)
    _geometry: dict = field(default_factory=dict, repr=False)

    @property
    def n_svs(self) -> int:
        return self.sv_x.shape[1]

    def geometry(self, cfg: Config) -> dict[str, np.ndarray]:
        """:func:`step_geometry`, computed once per log and geometry settings."""
        key = (cfg.vehicle, cfg.metrics, cfg.scenario)
        if key not in self._geometry:
            self._geometry[key] = step_geometry(self, cfg)
        return self._geometry[key]

    @classmethod
    def from_trace(cls, trace, cfg: Config) -> EpisodeLog:
        """The log of a saved per-step trace (``mcjax episode --trace-out``, ``--traces``):
        rows k = 0..K, the last row the final state."""
        n_sv = 0
        while f"sv{n_sv}_x" in trace.columns:
            n_sv += 1
        ev = trace[["ev_x", "ev_y", "ev_phi", "ev_v", "ev_a"]].to_numpy(float)
        sv_x = np.stack([trace[f"sv{s}_x"].to_numpy(float) for s in range(n_sv)], axis=1)
        sv_v = np.stack([trace[f"sv{s}_v"].to_numpy(float) for s in range(n_sv)], axis=1)
        y2 = cfg.scenario.lane_center_m(1)
        sv_y = np.stack([trace[f"sv{s}_y"].to_numpy(float) if f"sv{s}_y" in trace
                         else np.full(len(trace), y2) for s in range(n_sv)], axis=1)
        body = trace.iloc[:-1]
        step = {c: body[c].to_numpy() for c in body.columns}
        return cls(cfg.scenario.dt_s, ev, sv_x, sv_v, sv_y, step)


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


def step_geometry(log: EpisodeLog, cfg: Config) -> dict[str, np.ndarray]:
    """Per-step EV-SV geometry, the trace columns behind the gap and collision metrics.

    Returns f[K+1, S] arrays ``gap`` (bumper gap |dx| - l), ``lat_overlap`` (|dy| < w),
    ``box`` (box-to-box distance), ``center`` (centre distance), ``overlap`` (box overlap),
    and f[K+1] ``in_lane2``.
    """
    veh = cfg.vehicle
    x, y = log.ev[:, 0], log.ev[:, 1]
    dx, dy = x[:, None] - log.sv_x, y[:, None] - log.sv_y
    lat = np.abs(dy) < veh.width_m
    if cfg.metrics.rotated_ev_box:
        phi = log.ev[:, 2]
        overlap = np.array([[_rotated_overlap(x[k], y[k], phi[k], log.sv_x[k, s],
                                              log.sv_y[k, s], veh.length_m, veh.width_m)
                             for s in range(log.n_svs)] for k in range(len(x))],
                           dtype=bool).reshape(dx.shape)
    else:
        overlap = (np.abs(dx) < veh.length_m) & lat
    return {
        "gap": np.abs(dx) - veh.length_m,
        "lat_overlap": lat,
        "box": box_distance(dx, dy, veh.length_m, veh.width_m),
        "center": np.hypot(dx, dy),
        "overlap": overlap,
        "in_lane2": np.abs(y - cfg.scenario.lane_center_m(1)) <= cfg.metrics.lane2_tol_m,
    }


def lane_end_violation(x: np.ndarray, y: np.ndarray, x_ter: float, y_border: float) -> bool:
    """docs/design.md §3.5 (c): a step with x >= x_ter and y < y_border, or a crossing of
    x_ter between two steps where the linearly interpolated y is below y_border."""
    if np.any((x >= x_ter) & (y < y_border)):
        return True
    cross = np.flatnonzero(np.sign(x[:-1] - x_ter) != np.sign(x[1:] - x_ter))
    for k in cross:
        f = (x_ter - x[k]) / (x[k + 1] - x[k])
        if y[k] + f * (y[k + 1] - y[k]) < y_border:
            return True
    return False


def _first(mask: np.ndarray) -> int:
    return int(np.argmax(mask)) if mask.any() else -1


@register_metric("outcome")
def outcome(log: EpisodeLog, cfg: Config) -> dict[str, Any]:
    """success, failure_cause, collision_sv, lane_end, collision (docs/design.md §3.5 (a)-(c))."""
    g = log.geometry(cfg)
    sc = cfg.scenario
    hit = bool(g["overlap"].any())
    end = lane_end_violation(log.ev[:, 0], log.ev[:, 1], sc.x_ter_m, sc.lane_width_m)
    in2 = bool(g["in_lane2"][-1])
    cause = ("collision_sv" if hit else "lane_end" if end else "" if in2 else "not_in_lane2")
    return {"success": cause == "", "failure_cause": cause, "collision_sv": hit,
            "lane_end": end, "collision": hit or end}


@register_metric("approach")
def approach(log: EpisodeLog, cfg: Config) -> dict[str, Any]:
    """approach / merge_slot at the first step in lane 2; merge and lane-2 arrival times."""
    g = log.geometry(cfg)
    first = _first(g["in_lane2"])
    cross = _first(log.ev[:, 1] >= cfg.scenario.lane_width_m)
    out: dict[str, Any] = {
        "merge_time_s": cross * log.dt if cross >= 0 else math.nan,
        "lane2_time_s": first * log.dt if first >= 0 else math.nan,
    }
    if first < 0:
        out.update(approach="none", merge_slot=-1)
        return out
    xe, xs = log.ev[first, 0], log.sv_x[first]
    ahead = int(np.sum(xs > xe))  # SVs ahead of the EV when it arrives in lane 2
    out["merge_slot"] = ahead
    out["approach"] = ("ahead" if ahead == 0 else "after" if xe < xs.min() else "between")
    return out


def _masked_min(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Column-wise minimum of f[K+1, S] ``values`` over ``mask``; NaN where empty."""
    v = np.where(mask, values, np.inf).min(axis=0)
    return np.where(mask.any(axis=0), v, np.nan)


@register_metric("min_d")
def min_d(log: EpisodeLog, cfg: Config) -> np.ndarray:
    """Minimum bumper gap per SV over the laterally overlapping steps (or the in-lane-2
    steps with ``metrics.gap = "lane2"``), f[S]."""
    g = log.geometry(cfg)
    if cfg.metrics.gap == "lane2":
        return min_d_lane2(log, cfg)
    return _masked_min(g["gap"], g["lat_overlap"])


@register_metric("min_d_lane2")
def min_d_lane2(log: EpisodeLog, cfg: Config) -> np.ndarray:
    """The first reading of §1.5 whatever ``metrics.gap`` says: the minimum bumper gap over
    the steps with the EV in lane 2, f[S] (NaN if it never is)."""
    g = log.geometry(cfg)
    return _masked_min(g["gap"], np.broadcast_to(g["in_lane2"][:, None], g["gap"].shape))


@register_metric("min_dpred")
def min_dpred(log: EpisodeLog, cfg: Config) -> np.ndarray:
    """The anticipated bumper gap per SV, f[S]: over the steps ``min_d`` counts, the minimum
    of gap - tau max(0, closing speed), tau = ``metrics.anticipation_s`` and the closing
    speed -d|dx|/dt = -sign(dx) (v_EV cos(phi) - v_SV); never above ``min_d``. A gap that is
    about to shrink counts before it has: the running score that lets splitting branch off
    before the closest approach (docs/design.md §6.7)."""
    g = log.geometry(cfg)
    dx = log.ev[:, 0][:, None] - log.sv_x
    closing = -np.sign(dx) * ((log.ev[:, 3] * np.cos(log.ev[:, 2]))[:, None] - log.sv_v)
    pred = g["gap"] - cfg.metrics.anticipation_s * np.maximum(closing, 0.0)
    if cfg.metrics.gap == "lane2":
        mask = np.broadcast_to(g["in_lane2"][:, None], g["gap"].shape)
    else:
        mask = g["lat_overlap"]
    return _masked_min(pred, mask)


@register_metric("min_box")
def min_box(log: EpisodeLog, cfg: Config) -> np.ndarray:
    return log.geometry(cfg)["box"].min(axis=0)


@register_metric("min_center")
def min_center(log: EpisodeLog, cfg: Config) -> np.ndarray:
    return log.geometry(cfg)["center"].min(axis=0)


@register_metric("init_ev")
def init_ev(log: EpisodeLog, cfg: Config) -> dict[str, float]:
    """The EV's initial position and speed (a random initial state is recorded this way)."""
    return {"init_ev_x_m": float(log.ev[0, 0]), "init_ev_v_mps": float(log.ev[0, 3])}


@register_metric("init_x_m")
def init_x_m(log: EpisodeLog, cfg: Config) -> np.ndarray:
    return log.sv_x[0].astype(float)


@register_metric("init_v_mps")
def init_v_mps(log: EpisodeLog, cfg: Config) -> np.ndarray:
    return log.sv_v[0].astype(float)


@register_metric("motion")
def motion(log: EpisodeLog, cfg: Config) -> dict[str, float]:
    v, a = log.ev[:, 3], log.ev[:, 4]
    jerk = np.diff(a) / log.dt
    return {"max_abs_acc": float(np.max(np.abs(a))),
            "max_abs_jerk": float(np.max(np.abs(jerk))) if jerk.size else 0.0,
            "min_speed": float(v.min()), "final_speed": float(v[-1])}


def _col(log: EpisodeLog, name: str, default: float = 0.0) -> np.ndarray:
    k = log.ev.shape[0] - 1
    v = log.step.get(name)
    return np.full(k, default) if v is None else np.asarray(v)


@register_metric("solver")
def solver(log: EpisodeLog, cfg: Config) -> dict[str, Any]:
    """Solver outcomes over the planner calls."""
    ok = _col(log, "nmpc_success", True).astype(bool)
    fb = np.asarray([str(f) if f is not None else "" for f in _col(log, "fallback", "")])
    fb = np.where(fb == "nan", "", fb)
    it = _col(log, "nmpc_iter", 0).astype(float)
    return {"qp_infeasible": int(_col(log, "qp_infeasible", 0).astype(float).sum()),
            "nmpc_failures": int((~ok).sum()),
            "fallbacks": int(((fb != "") & (fb != "relaxed") & (fb != "rescued")).sum()),
            "relaxed_steps": int((fb == "relaxed").sum()),
            "rescued_steps": int((fb == "rescued").sum()),
            "nmpc_iter_mean": float(it.mean()) if it.size else math.nan,
            "steps": int(log.ev.shape[0] - 1)}


@register_metric("timing")
def timing(log: EpisodeLog, cfg: Config) -> dict[str, float]:
    """Per-step wall times [ms]: decision layer, NMPC and their sum (Table IV)."""
    dec, mpc = _col(log, "t_decision_ms").astype(float), _col(log, "t_nmpc_ms").astype(float)
    out = {}
    for part, v in (("decision", dec), ("nmpc", mpc), ("step", dec + mpc)):
        out[f"{part}_ms_mean"] = float(v.mean()) if v.size else math.nan
        out[f"{part}_ms_max"] = float(v.max()) if v.size else math.nan
        out[f"{part}_ms_std"] = float(v.std()) if v.size else math.nan
    return out


BUILTIN = tuple(_REGISTRY)


@functools.cache
def _builtin_shapes() -> tuple[dict[str, str], dict[str, str]]:
    """The built-in metrics' columns, from the built-ins themselves run on a tiny synthetic
    episode (1 SV, 1 step), so that the list cannot drift from the code: {column: metric}
    for the fixed columns and {stem: metric} for the per-SV ones (``{stem}_sv{s}``)."""
    cfg = Config()
    sc = cfg.scenario
    ev = np.tile(np.asarray(sc.ev_init, float), (2, 1))
    sv_x = np.full((2, 1), sc.sv_x0_m[0])
    log = EpisodeLog(sc.dt_s, ev, sv_x, np.full((2, 1), sc.sv_v0_mps[0]),
                     np.full((2, 1), sc.lane_center_m(1)))
    fixed: dict[str, str] = {}
    per_sv: dict[str, str] = {}
    for name in BUILTIN:
        value = _REGISTRY[name](log, cfg)
        if isinstance(value, Mapping):
            fixed.update(dict.fromkeys(value, name))
        elif np.ndim(value) == 1:
            per_sv[name] = name
        else:
            fixed[name] = name
    return fixed, per_sv


def builtin_columns(n_svs: int) -> tuple[str, ...]:
    """The columns the built-in metrics give an episode with ``n_svs`` SVs."""
    fixed, per_sv = _builtin_shapes()
    return (*fixed, *(f"{stem}_sv{s}" for stem in per_sv for s in range(n_svs)))


def _config_columns() -> frozenset[str]:
    """Every config key by its dotted name: a swept parameter's column (mcjax.sweep)."""
    from mcjax.config import config_keys

    return config_keys()


_PER_SV = re.compile(r"(.+)_sv\d+")


def column_clash(col: str) -> str | None:
    """Why ``col`` cannot be a user metric's name or column (it is already a row's), or
    None if it can."""
    if col in KEY_COLUMNS:
        return f"is a key column ({', '.join(KEY_COLUMNS)})"
    if col in BOOKKEEPING_COLUMNS:
        return f"is a bookkeeping column of every row ({', '.join(BOOKKEEPING_COLUMNS)})"
    if col in WEIGHT_COLUMNS:
        return f"is a column of an estimate's rows ({', '.join(WEIGHT_COLUMNS)})"
    if col in BUILTIN:
        return "is a built-in metric's name"
    fixed, per_sv = _builtin_shapes()
    m = _PER_SV.fullmatch(col)
    owner = fixed.get(col) or (per_sv.get(m.group(1)) if m else None)
    if owner:
        return f"is a column of the built-in metric {owner!r}"
    if col in _config_columns():
        return "is a config key (the column of a swept parameter)"
    return None


def value_kind(v: Any) -> str | None:
    """The kind of one metric value as a column stores it: ``"bool"``, ``"number"`` or
    ``"str"``; None for a missing value (None or NaN), which any column may hold. Anything
    else (a list, an object) has no column type: ValueError."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return None
    if isinstance(v, (bool, np.bool_)):
        return "bool"
    if isinstance(v, (int, float, np.integer, np.floating)):
        return "number"
    if isinstance(v, str):
        return "str"
    raise ValueError(type(v).__name__)


def column_owner(col: str, names: Iterable[str]) -> str | None:
    """The metric among ``names`` whose scalar or per-SV column ``col`` is, if any."""
    names = set(names)
    m = _PER_SV.fullmatch(col)
    return col if col in names else m.group(1) if m and m.group(1) in names else None


# per process: the kind of each user metric column seen so far, so that a column that is a
# number in one episode and a string in the next is refused naming its metric, before the
# rows reach a parquet part (which cannot hold both)
_KINDS: dict[str, tuple[str, str]] = {}


def _checked(name: str, cols: dict[str, Any]) -> dict[str, Any]:
    """A user metric's columns, each one plain value of a fixed kind (:func:`value_kind`);
    numpy scalars as Python values."""
    out = {}
    for col, v in cols.items():
        try:
            kind = value_kind(v)
        except ValueError:
            raise MetricError(f"metric {name!r}: column {col[:80]!r} holds a value of type "
                              f"{type(v).__name__} ({repr(v)[:60]}); a metric's value is a "
                              "number, a boolean or a string") from None
        if kind is not None:
            was = _KINDS.setdefault(col, (kind, name))
            if was[0] != kind:
                raise MetricError(f"metric {name!r}: column {col[:80]!r} is a {kind} here but "
                                  f"was a {was[0]} in an earlier episode (one kind per column)")
        out[col] = v.item() if isinstance(v, np.generic) else v
    return out


def probe_columns(name: str, cfg: Config) -> list[str] | None:
    """The columns metric ``name`` gives a synthetic two-step episode of ``cfg``'s scenario
    (the EV and the SVs at their initial states, every per-step column zero), so that a
    sweep refuses a returned column that is already taken when it loads, before any episode
    runs. None when the metric cannot be probed this way (it raises on the synthetic episode,
    or returns something that is not a column): the check at run time remains."""
    from mcjax.episode import STEP_COLUMNS

    sc = cfg.scenario
    k, n = 2, sc.n_svs
    ev = np.tile(np.asarray(sc.ev_init, float), (k + 1, 1))
    sv_x = np.tile(np.asarray(sc.sv_x0_m, float)[:n], (k + 1, 1))
    sv_v = np.tile(np.asarray(sc.sv_v0_mps, float)[:n], (k + 1, 1))
    log = EpisodeLog(sc.dt_s, ev, sv_x, sv_v, np.full_like(sv_x, sc.lane_center_m(1)),
                     {c: np.zeros(k) for c in STEP_COLUMNS})
    try:
        return [c for c in _columns(name, _REGISTRY[name](log, cfg), n) if isinstance(c, str)]
    except BaseException as e:  # noqa: BLE001 - user code on an episode it was not written for
        if users_interrupt(e):
            raise
        return None


def _columns(name: str, value: Any, n_svs: int) -> dict[str, Any]:
    if isinstance(value, Mapping):
        return dict(value)
    arr = np.asarray(value)
    if arr.ndim == 1 and arr.shape[0] == n_svs and not isinstance(value, (str, bytes)):
        return {f"{name}_sv{s}": float(arr[s]) if arr.dtype.kind == "f" else arr[s].item()
                for s in range(n_svs)}
    if arr.ndim == 0:
        return {name: value.item() if hasattr(value, "item") else value}
    raise MetricError(f"metric {name!r}: returned shape {arr.shape}; expected a scalar, f[S] "
                      f"with S = {n_svs} or a dict")


def compute_metrics(log: EpisodeLog, cfg: Config, names: tuple[str, ...] | None = None
                    ) -> dict[str, Any]:
    """Every registered metric (or ``names``) of one episode, as flat columns. A user
    metric's column that is already taken (:func:`column_clash`, or an earlier metric's) is
    a :class:`MetricError`: it would replace a key, a swept parameter or a built-in."""
    out: dict[str, Any] = {}
    owner: dict[str, str] = {}
    for name in names if names is not None else tuple(_REGISTRY):
        if name not in _REGISTRY:
            raise MetricError(f"metric {name!r}: not registered in this process (a metric "
                              "registered only in a notebook or script does not reach the "
                              "workers: name it as 'module:function' in the sweep's metrics)")
        try:
            value = _REGISTRY[name](log, cfg)
        except BaseException as e:  # noqa: BLE001 - user code may raise anything
            if users_interrupt(e):
                raise
            msg = " ".join(str(e).split())[:300]
            raise MetricError(f"metric {name!r}: raised {type(e).__name__}"
                              f"{': ' + msg if msg else ''} (a metric's failure is not the "
                              "planner's; the run stops)") from None
        cols = _columns(name, value, log.n_svs)
        for col in cols:
            if not isinstance(col, str):
                raise MetricError(f"metric {name!r}: column {col!r} is not a string")
            if col in owner:
                raise MetricError(f"metric {name!r}: column {col[:80]!r} is also the column of "
                                  f"metric {owner[col]!r} (one column, one metric)")
            why = None if name in BUILTIN else column_clash(col)
            if why:
                raise MetricError(f"metric {name!r}: column {col[:80]!r} {why}")
            owner[col] = name
        out.update(cols if name in BUILTIN else _checked(name, cols))
    return out


def prefix_log(log: EpisodeLog, j: int) -> EpisodeLog:
    """The log of the episode's first j steps: states 0..j, planner calls 0..j-1."""
    return EpisodeLog(log.dt, log.ev[:j + 1], log.sv_x[:j + 1], log.sv_v[:j + 1],
                      log.sv_y[:j + 1], {c: v[:j] for c, v in log.step.items()})


def prefix_metrics(log: EpisodeLog, cfg: Config, names: tuple[str, ...] | None = None
                   ) -> list[dict[str, Any]]:
    """:func:`compute_metrics` of every prefix of the episode, k = 0..K-1 the log up to state
    k + 1 (the state the inputs of steps 0..k have reached): the running score of splitting
    along time (docs/design.md §6.7); the last is the whole episode's."""
    k_steps = len(log.ev) - 1
    return [compute_metrics(prefix_log(log, k + 1), cfg, names) for k in range(k_steps)]


def metrics_of_columns(columns, names: tuple[str, ...]) -> tuple[str, ...]:
    """The metrics among ``names`` that give ``columns`` (the others are not metrics'
    columns: keys, bookkeeping, swept parameters), in ``names``' order; every one of
    ``names`` when a column may be a user metric's named column, whose owner only its
    episode shows."""
    fixed, per_sv = _builtin_shapes()
    users = [n for n in names if n not in BUILTIN]
    need = set()
    for col in columns:
        m = _PER_SV.fullmatch(col)
        owner = fixed.get(col) or (per_sv.get(m.group(1)) if m else None) \
            or column_owner(col, users)
        if owner is not None:
            need.add(owner)
        elif users and column_clash(col) is None:
            return tuple(names)  # perhaps a column of a user metric's mapping
    return tuple(n for n in names if n in need)

