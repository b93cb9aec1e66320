"""Configuration: frozen, nested dataclasses, loaded from TOML and validated.

One source of truth per parameter. Defaults are the paper's Table I/II values except where
docs/design.md §3.1 says the authors' implementation differs: the defaults are the
``code`` variant (the authors' modelling choices, which produced the paper's tables, solved
by mcjax's own fast solvers). The ``variant`` preset switches every row at once (see
:data:`VARIANT_PRESETS`): ``code`` (default), ``reference`` (``code`` plus the authors' exact
solver calls, docs/design.md §3.3) and ``paper`` (the paper's text as written).

Every validation error is a :class:`ConfigError` whose message names the dotted key and the
offending value, e.g. ``decision.d_min_m = -1.0: must be >= 0``.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import tomllib
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args, get_origin

__all__ = [
    "ConfigError",
    "Config",
    "Tables",
    "ScenarioConfig",
    "RandomInitConfig",
    "Draw",
    "IDMConfig",
    "VehicleConfig",
    "TrafficConfig",
    "DistributionConfig",
    "EstimationConfig",
    "ReachabilityConfig",
    "DecisionConfig",
    "NMPCConfig",
    "BranchConfig",
    "MetricsConfig",
    "RunConfig",
    "VARIANT_PRESETS",
    "from_dict",
    "load_config",
    "apply_overrides",
    "parse_override",
    "to_dict",
    "to_toml",
    "config_hash",
]


class ConfigError(ValueError):
    """Invalid configuration; the message names the dotted key and the value."""


def _fail(key: str, value: Any, why: str) -> typing.NoReturn:
    raise ConfigError(f"{key} = {value!r}: {why}")


_SCALARS = (bool, int, float, str)


class Tables(Mapping):
    """Immutable, hashable parameter tables of plugins: name -> {parameter: value}, values
    TOML scalars or lists of them (lists kept as tuples). What each plugin declares (names,
    types, defaults) is checked when a sweep or command line resolves the config
    (:func:`mcjax.plugins.resolve_plugins`); here only the shape, so that a worker rebuilds a
    config without any registry."""

    __slots__ = ("_items",)

    def __init__(self, data: Mapping | None = None, key: str = "plugin tables"):
        items = []
        for name, table in sorted((data or {}).items()):
            _check(isinstance(name, str) and name, key, name, "must be a name")
            _check(isinstance(table, Mapping), f"{key}.{name}", table,
                   "must be a table of parameter = value")
            row = []
            for k, v in sorted(table.items()):
                where = f"{key}.{name}.{k}" if key != "plugin tables" else f"{name}.{k}"
                row.append((k, _table_value(where, v)))
            items.append((name, tuple(row)))
        self._items = tuple(items)

    def __getitem__(self, name: str) -> Mapping[str, Any]:
        for n, row in self._items:
            if n == name:
                return dict(row)
        raise KeyError(name)

    def __iter__(self):
        return (n for n, _ in self._items)

    def __len__(self) -> int:
        return len(self._items)

    def __hash__(self) -> int:
        return hash(self._items)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Tables) and self._items == other._items

    def __repr__(self) -> str:
        return f"Tables({self.to_data()!r})"

    def to_data(self) -> dict[str, dict[str, Any]]:
        return {n: {k: list(v) if isinstance(v, tuple) else v for k, v in row}
                for n, row in self._items}


def _table_value(key: str, v: Any) -> Any:
    if isinstance(v, (list, tuple)):
        return tuple(_table_value(key, x) for x in v)
    _check(isinstance(v, _SCALARS), key, v, "must be a number, a boolean, a string or a list")
    _check(not isinstance(v, float) or math.isfinite(v), key, v, "must be finite")
    return v


def _check(cond: bool, key: str, value: Any, why: str) -> None:
    if not cond:
        _fail(key, value, why)


def _finite(key: str, value: float) -> None:
    _check(math.isfinite(value), key, value, "must be finite")


def _positive(key: str, value: float) -> None:
    _finite(key, value)
    _check(value > 0, key, value, "must be > 0")


def _nonneg(key: str, value: float) -> None:
    _finite(key, value)
    _check(value >= 0, key, value, "must be >= 0")


@dataclass(frozen=True)
class Draw:
    """A random offset drawn per episode (spec: randomised scenarios): ``fixed`` (0),
    ``uniform`` on [lo, hi], ``normal`` (mean, std) truncated to [lo, hi], or ``empirical``
    (one of the values of the first column of the CSV file ``path``, uniformly)."""

    dist: Literal["fixed", "uniform", "normal", "empirical"] = "fixed"
    lo: float = 0.0
    hi: float = 0.0
    mean: float = 0.0
    std: float = 0.0
    path: str = ""

    def check(self, key: str) -> None:
        if self.dist == "uniform":
            _check(self.lo <= self.hi, f"{key}.hi", self.hi, f"must be >= {key}.lo = {self.lo}")
        if self.dist == "normal":
            _check(self.std > 0, f"{key}.std", self.std, "must be > 0")
            _check(self.lo < self.hi, f"{key}.hi", self.hi,
                   f"must be > {key}.lo = {self.lo} (the truncation interval)")
            _check(self.lo <= self.mean <= self.hi, f"{key}.mean", self.mean,
                   f"must lie in the truncation interval [{self.lo}, {self.hi}]")
        if self.dist == "empirical":
            _check(bool(self.path), f"{key}.path", self.path, "an empirical draw needs a CSV file")


@dataclass(frozen=True)
class RandomInitConfig:
    """Per-episode random initial states, drawn on the JAX side with the episode's key:
    offsets added to scenario.ev_init's x and v and to each SV's sv_x0_m / sv_v0_mps (one
    independent draw per SV). A draw with overlapping vehicles (consecutive SVs closer than
    a length + ``min_gap_m``), a speed outside the admissible range, or the EV past the lane
    end is rejected and redrawn (deterministically, up to ``max_draws``), and counted."""

    ev_x_m: Draw = field(default_factory=Draw)
    ev_v_mps: Draw = field(default_factory=Draw)
    sv_x_m: Draw = field(default_factory=Draw)
    sv_v_mps: Draw = field(default_factory=Draw)
    min_gap_m: float = 0.0
    max_draws: int = 64

    def __post_init__(self) -> None:
        for name in ("ev_x_m", "ev_v_mps", "sv_x_m", "sv_v_mps"):
            getattr(self, name).check(f"scenario.random.{name}")
        _nonneg("scenario.random.min_gap_m", self.min_gap_m)
        _check(1 <= self.max_draws <= 4096, "scenario.random.max_draws", self.max_draws,
               "must be in 1..4096")

    @property
    def active(self) -> bool:
        return any(getattr(self, n).dist != "fixed"
                   for n in ("ev_x_m", "ev_v_mps", "sv_x_m", "sv_v_mps"))


@dataclass(frozen=True)
class ScenarioConfig:
    """Road, horizon and initial states (paper Table I/II, docs/design.md §1.6)."""

    dt_s: float = 0.25  # sampling time T of every model
    steps: int = 51  # planner calls per episode, k = 0..steps-1 (docs/design.md §1.7: 51)
    horizon: int = 20  # N: decision / occupancy horizon
    x_ter_m: float = 1000.0  # end of lane 1 (p_x,ter)
    lane_width_m: float = 4.0
    # EV vehicle-frame state [x, y, phi, v, a]
    ev_init: tuple[float, ...] = (822.5, 2.0, 0.0, 30.0, 0.0)
    # One entry per surrounding vehicle; SV 0 leads, SV s follows SV s-1. Its length is
    # the number of SVs.
    sv_x0_m: tuple[float, ...] = (812.5, 772.5)
    sv_v0_mps: tuple[float, ...] = (30.0, 30.0)
    random: RandomInitConfig = field(default_factory=RandomInitConfig)

    def __post_init__(self) -> None:
        _positive("scenario.dt_s", self.dt_s)
        _check(self.steps >= 1, "scenario.steps", self.steps, "must be >= 1")
        _check(self.horizon >= 1, "scenario.horizon", self.horizon, "must be >= 1")
        _positive("scenario.lane_width_m", self.lane_width_m)
        _finite("scenario.x_ter_m", self.x_ter_m)
        _check(len(self.ev_init) == 5, "scenario.ev_init", self.ev_init,
               "must have 5 entries [x, y, phi, v, a]")
        for v in self.ev_init:
            _finite("scenario.ev_init", v)
        _check(len(self.sv_x0_m) >= 1, "scenario.sv_x0_m", self.sv_x0_m, "needs >= 1 SV")
        _check(len(self.sv_v0_mps) == len(self.sv_x0_m), "scenario.sv_v0_mps",
               self.sv_v0_mps, f"must have {len(self.sv_x0_m)} entries like scenario.sv_x0_m")
        for v in self.sv_x0_m:
            _finite("scenario.sv_x0_m", v)
        for v in self.sv_v0_mps:
            _nonneg("scenario.sv_v0_mps", v)

    @property
    def n_svs(self) -> int:
        return len(self.sv_x0_m)

    def lane_center_m(self, lane: int) -> float:
        """Centre of lane 0 (lane 1 of the paper, y_ref of VT1) or lane 1 (VT2)."""
        return (lane + 0.5) * self.lane_width_m


@dataclass(frozen=True)
class VehicleConfig:
    """Vehicle geometry, the same for the EV and the SVs (Table I)."""

    length_m: float = 4.3
    width_m: float = 1.8
    lf_m: float = 1.65
    lr_m: float = 1.65

    def __post_init__(self) -> None:
        for name in ("length_m", "width_m", "lf_m", "lr_m"):
            _positive(f"vehicle.{name}", getattr(self, name))


@dataclass(frozen=True)
class IDMConfig:
    """The Intelligent Driver Model of ``traffic.models = ["idm", ...]`` (Treiber et al. 2000),
    with a stochastic term sigma (xi - E xi), xi drawn from the acceleration distribution."""

    v0_mps: float = 33.0  # desired speed
    time_headway_s: float = 1.5  # T
    s0_m: float = 2.0  # jam distance
    a_max_mps2: float = 1.0
    b_mps2: float = 1.5  # comfortable deceleration
    delta: float = 4.0
    noise_scale: float = 1.0  # sigma

    def __post_init__(self) -> None:
        for n in ("v0_mps", "time_headway_s", "a_max_mps2", "b_mps2", "delta"):
            _positive(f"traffic.idm.{n}", getattr(self, n))
        _nonneg("traffic.idm.s0_m", self.s0_m)
        _nonneg("traffic.idm.noise_scale", self.noise_scale)


@dataclass(frozen=True)
class TrafficConfig:
    """SV behaviour models (docs/design.md §1.4): a leader that suddenly accelerates,
    followers that keep a time gap."""

    v_adm_mps: float = 50.0  # admissible SV speed (state set X^s)
    speed_cap_mps: float = 40.0  # v_adm - 10: at or above it an SV stops accelerating
    lead_trigger_x_m: float = 851.0  # the leader samples its window once x >= this
    # Acceleration window of the leader's sudden acceleration; mapped to the CDF window of
    # the grid points nearest to these accelerations (docs/design.md §1.4).
    lead_acc_window_mps2: tuple[float, float] = (0.9, 1.05)
    follower_time_gap_s: float = 1.2  # at or below it a follower brakes or holds
    # the behaviour model of each SV (mcjax.traffic.models): highd_leader, highd_follower,
    # idm or a registered one; empty = the paper's (SV 0 highd_leader, the rest followers)
    models: tuple[str, ...] = ()
    idm: IDMConfig = field(default_factory=lambda: IDMConfig())
    # the parameter tables of SV models, model name -> {parameter: value}, e.g.
    # traffic.model_params.cruise.a = 0.3 (each model declares its own, with defaults; the
    # names in ``models`` are checked when the config is resolved, never here: a worker
    # rebuilds a config without the registry)
    model_params: Tables = field(default_factory=Tables)

    def __post_init__(self) -> None:
        if not isinstance(self.model_params, Tables):
            object.__setattr__(self, "model_params",
                               Tables(self.model_params, "traffic.model_params"))
        _positive("traffic.v_adm_mps", self.v_adm_mps)
        _positive("traffic.speed_cap_mps", self.speed_cap_mps)
        _finite("traffic.lead_trigger_x_m", self.lead_trigger_x_m)
        w = self.lead_acc_window_mps2
        _check(len(w) == 2 and all(math.isfinite(x) for x in w) and w[0] <= w[1],
               "traffic.lead_acc_window_mps2", w, "must be [lo, hi] with lo <= hi")
        _nonneg("traffic.follower_time_gap_s", self.follower_time_gap_s)


@dataclass(frozen=True)
class DistributionConfig:
    """The SVs' empirical acceleration distribution (docs/design.md §1.5)."""

    path: str = ""  # "" = the built-in highD-derived table shipped with mcjax
    format: Literal["cdf", "samples"] = "cdf"  # CSV of xi,cdf or of raw samples
    sampling: Literal["nearest", "interp"] = "nearest"


@dataclass(frozen=True)
class EstimationConfig:
    """Initial information set I_0 (Eq. 6-7)."""

    initial: Literal["default", "sampled"] = "default"
    initial_values: tuple[float, ...] = (-0.01, 0.01)  # the "minor, yet non-empty" set
    initial_size: int = 16  # |I_0| when sampled from each SV's own sampler

    def __post_init__(self) -> None:
        _check(len(self.initial_values) >= 1, "estimation.initial_values",
               self.initial_values, "must be non-empty")
        for v in self.initial_values:
            _finite("estimation.initial_values", v)
        _check(self.initial_size >= 1, "estimation.initial_size", self.initial_size,
               "must be >= 1")


@dataclass(frozen=True)
class ReachabilityConfig:
    """Forward reachable sets and occupancies (Eq. 8-9, docs/design.md §2.3)."""

    # exact: Eq. 8 on the fine grid (paper); coarse_spline: the authors' 4 coarse steps of
    # 1.25 s and a quadratic spline (code, docs/design.md §2.3.2)
    method: Literal["exact", "coarse_spline"] = "coarse_spline"
    coarse_steps: int = 4  # coarse_spline: N_coarse steps of dt*N/N_coarse
    # RMPC's U: the authors' ±7 (paper: ±mu g = ±6.958, mu = 0.71, g = 9.8)
    worst_case_acc_mps2: float = 7.0
    # lateral extent of an SV occupancy: [lane-2 centre - w_veh, road edge] (code; the paper:
    # lane-2 centre ± w_veh = [4.2, 7.8]; no effect on the NMPC, which keeps y <= 7)
    occupancy_y_m: tuple[float, float] = (4.2, 8.0)

    def __post_init__(self) -> None:
        _check(self.coarse_steps >= 2, "reachability.coarse_steps", self.coarse_steps,
               "must be >= 2")
        _positive("reachability.worst_case_acc_mps2", self.worst_case_acc_mps2)
        y = self.occupancy_y_m
        _check(len(y) == 2 and y[0] < y[1], "reachability.occupancy_y_m", y,
               "must be [lo, hi] with lo < hi")


@dataclass(frozen=True)
class DecisionConfig:
    """Algorithm 1, the reference-speed QP (Eq. 10) and the maneuver selection."""

    d_min_m: float = 0.5  # d_min of the QP
    weights: tuple[float, float, float, float] = (0.1, 0.1, 0.7, 0.1)  # W_x, W_y, W_v, W_l
    # K_lon on (p - p_ref, v - v_ref, a): the authors' 0.3487 (Table I: [0, 0.3847, 0.8663],
    # the digits swapped; variant = "paper")
    k_lon: tuple[float, float, float] = (0.0, 0.3487, 0.8663)
    k_lat: tuple[float, float, float] = (0.5681, 1.4003, 1.7260)
    # QP objective: (v_x,now - v_ref)^2 (code) or the sum over the horizon of
    # (v_x,i - v_ref)^2 (paper)
    qp_objective: Literal["horizon", "current"] = "current"
    # Margin measured from the occupancy box [reach - l, reach + l]: "box" adds d_min (the
    # code's and the consistent reading of d_min^qp = d_min + l); "literal" adds d_min + l/2.
    clearance: Literal["box", "literal"] = "box"
    terminal_margin_m: float = 23.0  # VT1: p <= x_ter - margin - d_min (code 23; paper l_veh)
    # acceleration terms of J_m: trapezoid over i = 0..N (code) or sum over i = 1..N (paper)
    cost_integral: Literal["sum", "trapezoid"] = "trapezoid"
    cost_eps: float = 1e-4  # keeps 1/sqrt(J) finite
    # "closed_form" (the exact 1-D solution), "opti" (CasADi Opti + IPOPT in the authors'
    # layout, docs/design.md §3.3: the last iterate on infeasible steps) or any qpsolvers
    # solver name
    qp_solver: str = "closed_form"
    unavailable_speed_mps: float = -10.0  # sentinel reference speed of an unavailable maneuver

    def __post_init__(self) -> None:
        _nonneg("decision.d_min_m", self.d_min_m)
        for w in self.weights:
            _nonneg("decision.weights", w)
        for k in (*self.k_lon, *self.k_lat):
            _finite("decision.k_lon/k_lat", k)
        _check(self.k_lon[1] > 0, "decision.k_lon", self.k_lon, "speed gain must be > 0")
        _nonneg("decision.terminal_margin_m", self.terminal_margin_m)
        _positive("decision.cost_eps", self.cost_eps)
        _finite("decision.unavailable_speed_mps", self.unavailable_speed_mps)
        if self.qp_solver == "opti":
            _check(self.qp_objective == "current", "decision.qp_objective", self.qp_objective,
                   "decision.qp_solver = 'opti' solves the authors' objective: use 'current'")
        if self.qp_solver not in ("closed_form", "opti"):
            import qpsolvers

            _check(self.qp_solver in qpsolvers.available_solvers, "decision.qp_solver",
                   self.qp_solver,
                   "unknown; choose closed_form, opti or one of "
                   f"{sorted(qpsolvers.available_solvers)}")


@dataclass(frozen=True)
class NMPCConfig:
    """Motion-planning NMPC (Eq. 11, docs/design.md §2.5)."""

    horizon: int = 10  # N_p
    q: tuple[float, float, float, float] = (100.0, 0.001, 1.0, 1.0)  # Q1 d^2, Q2 eta^2, Q3 y, v
    v_bounds_mps: tuple[float, float] = (0.0, 50.0)
    a_bounds_mps2: tuple[float, float] = (-5.0, 2.5)
    delta_max_rad: float = 0.1
    y_max_m: float = 7.0  # 2 w_lane - 1
    lane_margin_m: float = 1.0  # lower y bound = lane edge + margin
    lane2_lock_m: float = 0.75  # |y - 6| <= this: the EV may no longer return to lane 1
    d_min_m: float = 0.1  # clearance of the dual collision constraints
    # fatrop (shipped with casadi): the same solutions as IPOPT to 1e-4 m for the proposed
    # planner and RMPC (tests/test_solvers.py, tests/test_nmpc.py; DMPC's closed loops part
    # after an acceleration-bound step, see the strict xfail there) in about half the time
    # (`mcjax bench step`); IPOPT for variant = "reference".
    solver: Literal["ipopt", "fatrop"] = "fatrop"
    # "stagewise": mcjax's layout [x_0, u_0, x_1, ...], bounds as variable bounds (fatrop's
    # structure); "opti": the authors' exact NLP (docs/design.md §3.3: casadi.Opti, every bound a
    # constraint row), which decides where IPOPT stops on an infeasible step
    layout: Literal["stagewise", "opti"] = "stagewise"
    # compile the NLP's functions with the system C compiler (cached on disk; the same
    # solutions to rounding, see mcjax.planners.codegen); false: interpret them
    codegen: bool = True
    linear_solver: str = "mumps"
    warm_start: Literal["none", "shift"] = "shift"
    max_iter: int = 3000
    tol: float = 1e-8
    on_failure: Literal["use_iterate", "shift_previous"] = "shift_previous"
    advance: Literal["integrate", "prediction"] = "integrate"  # EV plant: f(x, u_0) or X[:, 1]

    def __post_init__(self) -> None:
        _check(self.horizon >= 1, "nmpc.horizon", self.horizon, "must be >= 1")
        for v in self.q:
            _nonneg("nmpc.q", v)
        for name in ("v_bounds_mps", "a_bounds_mps2"):
            b = getattr(self, name)
            _check(len(b) == 2 and b[0] < b[1], f"nmpc.{name}", b, "must be [lo, hi], lo < hi")
        _positive("nmpc.delta_max_rad", self.delta_max_rad)
        _nonneg("nmpc.d_min_m", self.d_min_m)
        _check(self.max_iter >= 1, "nmpc.max_iter", self.max_iter, "must be >= 1")
        _positive("nmpc.tol", self.tol)
        if self.layout == "opti":  # the authors' NLP: IPOPT, cold from zeros, iterate used
            _check(self.solver == "ipopt", "nmpc.solver", self.solver,
                   "nmpc.layout = 'opti' (the authors' NLP) is solved with ipopt")
            _check(self.warm_start == "none", "nmpc.warm_start", self.warm_start,
                   "nmpc.layout = 'opti' starts from zeros at every call (use 'none')")
            _check(self.on_failure == "use_iterate", "nmpc.on_failure", self.on_failure,
                   "nmpc.layout = 'opti' applies IPOPT's returned iterate (use 'use_iterate')")


@dataclass(frozen=True)
class BranchConfig:
    """IA-BMPC baseline (docs/design.md §2.7)."""

    k_sv: float = 1.0  # SV tracking gain: a = -K_SV (v - v_r)
    v_r_max_mps: float = 55.0
    weights: tuple[float, float, float, float] = (10.0, 10.0, 0.5, 0.1)  # d^2, eta^2, v, y
    road_x_m: tuple[float, float] = (750.0, 1500.0)
    road_y_m: tuple[float, float] = (1.0, 7.0)
    # super-ellipse keep-out ((x - xc)/rx)^p + ((y - yc)/ry)^p >= level (end of lane 1)
    ellipse: tuple[float, float, float, float, float, float] = (1490.0, -4.0, 550.0, 9.0,
                                                                  4.0, 1.1)
    risk_tol_m: float = 1e-6
    prob_eps: float = 1e-3  # the 0.001 in l_m = (D_m + Risk_m^2 + 0.001)^(-1/2)
    # The end of lane 1: "lane_end", the boundary every metric applies (x <= x_ter for
    # y < w_lane; a smooth inner corner, see mcjax.planners.branch), or the spec's
    # "super_ellipse" (which allows x up to ~1033 m at y = 4)
    road: Literal["lane_end", "super_ellipse"] = "lane_end"
    lane_end_lead_m: float = 12.0  # the corner reaches half height this far before x_ter
    lane_end_scale_m: float = 1.5  # and its full height within a few of these
    lane_end_clear_m: float = 0.2  # beyond x_ter: y >= w_lane + this
    # non-anticipativity: the first shared_steps inputs are one plan for every branch
    shared_steps: int = 2
    # a braking branch that stays in lane 1 and stops before the lane end, kept reachable
    # while the EV is in lane 1 (y <= fallback_commit_y_m) and can still stop there
    fallback: bool = True
    fallback_commit_y_m: float = 3.9
    fallback_brake_mps2: float = 4.5  # the deceleration its stopping distance assumes
    # Relaxation, in this order when nothing is feasible: the comfort bound a >= a_min down
    # to accel_emergency_mps2 (penalty comfort_penalty per m/s^2), then the keep-outs of
    # modes other than each SV's most likely one (soft_penalty x w_s P_sm per m); never the
    # most likely mode's keep-out, the road or the lane end. soft_penalty = 0: every
    # keep-out hard
    # the SV-mode boxes grow by accel_margin_mps2 t^2 / 2 over the prediction: the modes
    # predict speed targets, not the SV's own acceleration (a highD driver's 99th
    # percentile is 0.97 m/s^2); 0 = the spec's boxes
    accel_margin_mps2: float = 1.5
    # ... for at most this long, then at the speed offset reached (a_m t_cap): an SV that
    # out-accelerates its mode by a_m for the whole horizon would need the EV ahead of it to
    # out-accelerate it for ever (0: no cap, the margins grow as a_m t^2 / 2 over the horizon)
    accel_margin_cap_s: float = 1.5
    # the terminal speed order against the box front's speed at the horizon's end (the mode
    # speed plus the margin's rate), not the mode speed alone: an EV that ends as fast as
    # the front stays ahead of the next step's box too (false: the mode speed)
    order_margin: bool = True
    # the terminal speed order only in the branches whose mode box the EV can stay ahead of
    # at its largest acceleration (false: in every branch of an SV the EV is ahead of)
    order_reachable: bool = True
    # the keep mode (the SV does not react) is never relaxed either
    keep_hard: bool = False
    accel_emergency_mps2: float = -8.0
    comfort_penalty: float = 1e2
    soft_penalty: float = 1e4
    # the last level, when even the less likely modes relaxed leave nothing feasible: the
    # most likely modes' keep-outs at this penalty per metre (0: none; the remembered plan
    # shifted, then the emergency brake, as after any failed solve)
    rescue_penalty: float = 1e6
    max_iter: int = 200  # IPOPT iterations per relaxation level (a bounded effort)
    # solve each step on the NLP of its distinct branches: an SV's modes with the same box,
    # terminal order and order speed as one branch (their weights summed), the braking
    # branch left out while it is off; the same optimum, a smaller KKT system per IPOPT
    # iteration (false: every step on the whole tree)
    merge_modes: bool = True
    # leave out of a step's NLP every mode whose probability P_sm is below this (never an
    # SV's most likely mode); 0: every mode
    prune_prob: float = 0.0
    # IPOPT's tolerance on the branch NLP (nmpc.tol is the motion NMPC's), and the
    # acceptable level at which it may stop after one such iteration (0: IPOPT's default)
    tol: float = 1e-8
    acceptable_tol: float = 0.0
    # the branch NLP's solver: "ipopt" (solved to branch.tol), or "sqp": first a
    # Gauss-Newton SQP whose convex QPs a sparse QP solver (PIQP) solves
    # (mcjax.planners.sqp), from the same warm start, accepted once the NLP's constraints
    # hold to sqp_tol at its iterate, within sqp_iter QPs; else IPOPT (from sqp_handover),
    # as with "ipopt". The relaxation / retry / fallback cycle is the same
    solver: Literal["ipopt", "sqp"] = "sqp"
    sqp_iter: int = 4
    sqp_tol: float = 1e-3
    # the SQP's proximal weight on each step of the dual multipliers lambda (they have no
    # cost of their own, and the keep-out rows are bilinear in them)
    sqp_lam_reg: float = 1e-3
    # where IPOPT starts when the SQP fails: at the SQP's last iterate and multipliers, or
    # at the warm start the SQP had
    sqp_handover: Literal["last_iterate", "warm_start"] = "last_iterate"

    def __post_init__(self) -> None:
        _positive("branch.k_sv", self.k_sv)
        _positive("branch.prob_eps", self.prob_eps)
        _nonneg("branch.soft_penalty", self.soft_penalty)
        _nonneg("branch.comfort_penalty", self.comfort_penalty)
        _nonneg("branch.rescue_penalty", self.rescue_penalty)
        _positive("branch.v_r_max_mps", self.v_r_max_mps)
        _positive("branch.lane_end_scale_m", self.lane_end_scale_m)
        _positive("branch.fallback_brake_mps2", self.fallback_brake_mps2)
        _nonneg("branch.accel_margin_mps2", self.accel_margin_mps2)
        _nonneg("branch.accel_margin_cap_s", self.accel_margin_cap_s)
        _check(self.shared_steps >= 1, "branch.shared_steps", self.shared_steps, "must be >= 1")
        _check(self.max_iter >= 1, "branch.max_iter", self.max_iter, "must be >= 1")
        _check(0.0 <= self.prune_prob < 1.0, "branch.prune_prob", self.prune_prob,
               "must be in [0, 1)")
        _positive("branch.tol", self.tol)
        _nonneg("branch.acceptable_tol", self.acceptable_tol)
        _check(self.sqp_iter >= 1, "branch.sqp_iter", self.sqp_iter, "must be >= 1")
        _positive("branch.sqp_tol", self.sqp_tol)
        _positive("branch.sqp_lam_reg", self.sqp_lam_reg)


@dataclass(frozen=True)
class MetricsConfig:
    """Outcome definitions (docs/design.md §3.5)."""

    lane2_tol_m: float = 0.75  # "in lane 2": |y - centre of lane 2| <= this
    rotated_ev_box: bool = False  # collision test with the EV box rotated by phi
    # min_d_sv{s}: the bumper gap over the steps where EV and SV overlap laterally
    # (|dy| < w_veh, docs/design.md §3.5) or only once the EV is in lane 2 (the first reading)
    gap: Literal["overlap", "lane2"] = "overlap"
    # min_dpred_sv{s}: the bumper gap less what this many seconds at the current closing
    # speed would take off it (an anticipating score for splitting, docs/design.md §6.7)
    anticipation_s: float = 1.0

    def __post_init__(self) -> None:
        _positive("metrics.lane2_tol_m", self.lane2_tol_m)
        _check(self.anticipation_s >= 0.0, "metrics.anticipation_s", self.anticipation_s,
               "must be >= 0")


@dataclass(frozen=True)
class RunConfig:
    seed: int = 0  # master seed: episode i's key is fold_in(PRNGKey(seed), i)
    chunk_size: int = 1024  # episodes per vmapped traffic call
    # wall-clock limit of one episode [s]; past it the episode is recorded as failed
    # (cause episode_timeout). 0 = no limit
    episode_timeout_s: float = 600.0
    # how a study stores the occupancies it hands its workers: float64 (the closed loops of
    # the planners exactly) or float32 (half the memory traffic; positions near 1000 m then
    # carry ~6e-5 m of rounding into the QP bounds, see mcjax bench traffic)
    occupancy_dtype: Literal["float64", "float32"] = "float64"

    def __post_init__(self) -> None:
        _check(0 <= self.seed <= MAX_SEED, "run.seed", self.seed, f"must be in 0..{MAX_SEED}")
        _check(self.chunk_size >= 1, "run.chunk_size", self.chunk_size, "must be >= 1")
        _nonneg("run.episode_timeout_s", self.episode_timeout_s)


@dataclass(frozen=True)
class Config:
    """The fully resolved configuration of one study point.

    ``Config(variant="paper")`` applies the preset to every preset key left at its default
    (``from_dict`` and TOML files apply it themselves, explicit keys winning).
    """

    variant: Literal["code", "reference", "paper"] = "code"
    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    traffic: TrafficConfig = field(default_factory=TrafficConfig)
    distribution: DistributionConfig = field(default_factory=DistributionConfig)
    estimation: EstimationConfig = field(default_factory=EstimationConfig)
    reachability: ReachabilityConfig = field(default_factory=ReachabilityConfig)
    decision: DecisionConfig = field(default_factory=DecisionConfig)
    nmpc: NMPCConfig = field(default_factory=NMPCConfig)
    branch: BranchConfig = field(default_factory=BranchConfig)
    metrics: MetricsConfig = field(default_factory=MetricsConfig)
    run: RunConfig = field(default_factory=RunConfig)
    # the parameter tables of planners and metrics, each a top-level table named after its
    # plugin (``[slow_merge] margin = 2``, ``--set slow_merge.margin=2``)
    plugins: Tables = field(default_factory=Tables)
    apply_preset: dataclasses.InitVar[bool] = True

    def __post_init__(self, apply_preset: bool) -> None:
        if not isinstance(self.plugins, Tables):
            object.__setattr__(self, "plugins", Tables(self.plugins))
        _check(self.variant in VARIANT_PRESETS, "variant", self.variant,
               f"must be one of {list(VARIANT_PRESETS)}")
        if apply_preset and VARIANT_PRESETS[self.variant]:
            default = _flatten(to_dict(Config()))
            mine = _flatten(to_dict(self))
            todo = {k: v for k, v in VARIANT_PRESETS[self.variant].items()
                    if mine[k] == default[k]}
            if todo:
                fixed = from_dict(apply_overrides(to_dict(self), todo))
                for f in dataclasses.fields(self):
                    object.__setattr__(self, f.name, getattr(fixed, f.name))
        _cross_check(self)

    def replace(self, **dotted: Any) -> Config:
        """A copy with dotted keys replaced, e.g. ``cfg.replace(**{"decision.d_min_m": 1})``.
        Keys that differ from the variant's preset are kept across a variant switch."""
        return from_dict(apply_overrides(explicit_dict(self), dotted))


# JAX's PRNGKey takes a signed 64-bit seed; fold_in takes the episode index as uint32
MAX_SEED = 2**63 - 1
MAX_EPISODES = 2**32
# IPOPT's linear solvers (MUMPS ships with CasADi; the HSL ones need libhsl)
LINEAR_SOLVERS = ("mumps", "ma27", "ma57", "ma77", "ma86", "ma97", "pardiso", "pardisomkl",
                  "spral")


def _cross_check(cfg: Config) -> None:
    """Every number finite, and the relations between fields, checked before any work."""
    for key, v in _flatten(to_dict(cfg)).items():
        for x in v if isinstance(v, list) else [v]:
            if isinstance(x, float) and not math.isfinite(x):
                _fail(key, v, "must be finite")
    sc, nm, veh = cfg.scenario, cfg.nmpc, cfg.vehicle
    _check(nm.horizon <= sc.horizon, "nmpc.horizon", nm.horizon,
           f"must be <= scenario.horizon = {sc.horizon} (the occupancies it avoids)")
    _check(cfg.branch.shared_steps <= nm.horizon, "branch.shared_steps",
           cfg.branch.shared_steps, f"must be <= nmpc.horizon = {nm.horizon}")
    _check(cfg.branch.accel_emergency_mps2 <= nm.a_bounds_mps2[0],
           "branch.accel_emergency_mps2", cfg.branch.accel_emergency_mps2,
           f"must be <= nmpc.a_bounds_mps2[0] = {nm.a_bounds_mps2[0]}")
    _check(nm.linear_solver in LINEAR_SOLVERS, "nmpc.linear_solver", nm.linear_solver,
           f"unknown; IPOPT's are {list(LINEAR_SOLVERS)}")
    w = sc.lane_width_m
    _check(w < nm.y_max_m <= 2 * w, "nmpc.y_max_m", nm.y_max_m,
           f"must lie in lane 2, ({w}, {2 * w}]")
    _check(0 <= nm.lane_margin_m < w, "nmpc.lane_margin_m", nm.lane_margin_m,
           f"must be in [0, lane width {w})")
    _check(nm.lane2_lock_m >= 0, "nmpc.lane2_lock_m", nm.lane2_lock_m, "must be >= 0")
    xs = sc.sv_x0_m
    for s in range(1, len(xs)):
        _check(xs[s] <= xs[s - 1] - veh.length_m, "scenario.sv_x0_m", list(xs),
               f"SV {s} must be at least a vehicle length ({veh.length_m} m) behind SV {s - 1} "
               "(SV 0 leads, each SV follows the one before it)")
    _check(sc.ev_init[3] >= 0, "scenario.ev_init", list(sc.ev_init), "speed must be >= 0")
    models = cfg.traffic.models
    _check(not models or len(models) == sc.n_svs, "traffic.models", list(models),
           f"needs one model per SV ({sc.n_svs}, like scenario.sv_x0_m)")
    if cfg.reachability.method == "coarse_spline":
        _check(cfg.reachability.coarse_steps <= sc.horizon, "reachability.coarse_steps",
               cfg.reachability.coarse_steps, f"must be <= scenario.horizon = {sc.horizon}")


# docs/design.md §3.1: what each variant sets on top of the dataclass defaults,
# which are the ``code`` variant (the authors' modelling choices on mcjax's solvers).
VARIANT_PRESETS: dict[str, dict[str, Any]] = {
    "code": {},
    # ``code`` plus the authors' solver calls step for step (docs/design.md §3.3): the Opti
    # layout of the NMPC and of the reference-speed QP, IPOPT cold from zeros, the returned iterate
    # applied on failure (status recorded), the next state = column 1 of the prediction
    "reference": {
        "nmpc.layout": "opti",
        "nmpc.solver": "ipopt",
        "nmpc.warm_start": "none",
        "nmpc.on_failure": "use_iterate",
        "nmpc.advance": "prediction",
        "decision.qp_solver": "opti",
    },
    # the paper's text as written (the Paper column where the spec says to follow it)
    "paper": {
        "decision.k_lon": (0.0, 0.3847, 0.8663),  # row 1
        "reachability.worst_case_acc_mps2": 6.958,  # row 2: mu g
        "decision.qp_objective": "horizon",  # row 3
        "decision.terminal_margin_m": 4.3,  # row 6: p <= x_ter - l_veh - d_min
        "decision.cost_integral": "sum",  # row 7
        "reachability.method": "exact",  # row 9
        "reachability.occupancy_y_m": (4.2, 7.8),  # row 10
    },
}


# ----------------------------------------------------------------------------- conversion


def _is_dataclass_type(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _coerce(key: str, tp: Any, value: Any) -> Any:
    """Check ``value`` against type hint ``tp`` and convert lists to tuples."""
    origin = get_origin(tp)
    if origin is Literal:
        choices = get_args(tp)
        _check(value in choices, key, value, f"must be one of {list(choices)}")
        return value
    if origin in (typing.Union, types.UnionType):
        for arg in get_args(tp):
            try:
                return _coerce(key, arg, value)
            except ConfigError:
                continue
        _fail(key, value, f"has the wrong type (expected {tp})")
    if tp is Tables:
        _check(isinstance(value, Mapping), key, value, "must be a table of tables")
        return Tables(value, key)
    if origin is tuple:
        _check(isinstance(value, (list, tuple)), key, value, "must be a list")
        args = get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(key, args[0], v) for v in value)
        _check(len(value) == len(args), key, value, f"must have {len(args)} entries")
        return tuple(_coerce(key, a, v) for a, v in zip(args, value, strict=True))
    if tp is float:
        _check(isinstance(value, (int, float)) and not isinstance(value, bool), key, value,
               "must be a number")
        return float(value)
    if tp is int:
        _check(isinstance(value, int) and not isinstance(value, bool), key, value,
               "must be an integer")
        return value
    if tp is bool:
        _check(isinstance(value, bool), key, value, "must be true or false")
        return value
    if tp is str:
        _check(isinstance(value, str), key, value, "must be a string")
        return value
    raise TypeError(f"unsupported config type {tp} at {key}")  # programming error


def _build(cls: type, data: Any, prefix: str, **extra: Any) -> Any:
    if not isinstance(data, dict):
        _fail(prefix or "config", data, "must be a table")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    for k in data:
        if k not in names:
            _fail(f"{prefix}{k}", data[k], f"unknown key (known: {', '.join(sorted(names))})")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        key = f"{prefix}{f.name}"
        tp = hints[f.name]
        if _is_dataclass_type(tp):
            kwargs[f.name] = _build(tp, data[f.name], key + ".")
        else:
            kwargs[f.name] = _coerce(key, tp, data[f.name])
    return cls(**kwargs, **extra)


def _set_dotted(data: dict, key: str, value: Any) -> None:
    parts = key.split(".")
    node = data
    for p in parts[:-1]:
        nxt = node.setdefault(p, {})
        if not isinstance(nxt, dict):
            _fail(key, value, f"'{p}' is not a table")
        node = nxt
    node[parts[-1]] = value


def _flatten(data: dict, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in data.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def from_dict(data: dict[str, Any]) -> Config:
    """Build and validate a :class:`Config` from nested plain data.

    The variant preset is applied first; explicitly given keys win over it.
    """
    if not isinstance(data, dict):
        _fail("config", data, "must be a table")
    variant = data.get("variant", "code")
    _check(isinstance(variant, str) and variant in VARIANT_PRESETS, "variant", variant,
           f"must be one of {list(VARIANT_PRESETS)}")
    merged: dict[str, Any] = {}
    for k, v in VARIANT_PRESETS[variant].items():
        _set_dotted(merged, k, list(v) if isinstance(v, tuple) else v)
    for k, v in _flatten(data).items():
        _set_dotted(merged, k, v)
    # a top-level table that is no config section is a plugin's parameter table
    sections = {f.name for f in dataclasses.fields(Config)} - {"plugins"}
    plugins = {k: merged.pop(k) for k in list(merged)
               if k not in sections and isinstance(merged[k], dict)}
    _check("plugins" not in merged, "plugins", merged.get("plugins"),
           "unknown key (a plugin's parameters are a table named after it)")
    return _build(Config, merged, "", apply_preset=False, plugins=Tables(plugins))


def parse_override(text: str) -> tuple[str, Any]:
    """Parse ``dotted.key=value``; the value is read as a TOML value, else as a string."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected dotted.key=value")
    key, raw = text.split("=", 1)
    key, raw = key.strip(), raw.strip()
    if not key:
        raise ConfigError(f"--set {text!r}: empty key")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key, value


def apply_overrides(data: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """Return a deep copy of nested ``data`` with dotted-key overrides applied."""
    out = json.loads(json.dumps(data))
    for k, v in overrides.items():
        _set_dotted(out, k, v)
    return out


def explicit_dict(cfg: Config) -> dict[str, Any]:
    """The keys of ``cfg`` that differ from its variant's preset, as nested data."""
    ref = _flatten(to_dict(from_dict({"variant": cfg.variant})))
    out: dict[str, Any] = {"variant": cfg.variant}
    for k, v in _flatten(to_dict(cfg)).items():
        if ref.get(k) != v:
            _set_dotted(out, k, v)
    return out


def to_dict(cfg: Any) -> dict[str, Any]:
    """Plain nested data (tuples as lists), JSON- and TOML-serialisable."""

    def conv(x: Any) -> Any:
        if dataclasses.is_dataclass(x):
            return {f.name: conv(getattr(x, f.name)) for f in dataclasses.fields(x)}
        if isinstance(x, Tables):
            return x.to_data()
        if isinstance(x, tuple):
            return [conv(v) for v in x]
        return x

    out = conv(cfg)
    if isinstance(cfg, Config):  # plugin tables are top-level tables named after the plugin
        out.update(out.pop("plugins"))
    return out


def to_toml(cfg: Config) -> str:
    import tomli_w

    return tomli_w.dumps(to_dict(cfg))


@functools.cache
def config_keys() -> frozenset[str]:
    """Every field of the default config by its dotted key (the keys a sweep may vary)."""
    return frozenset(_flatten(to_dict(Config())))


def config_hash(cfg: Config) -> str:
    """A stable short hash of the resolved configuration (for provenance)."""
    blob = json.dumps(to_dict(cfg), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def read_toml(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"config file {str(p)!r}: not found")
    try:
        with p.open("rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"config file {str(p)!r}: malformed TOML: {e}") from None
    except UnicodeDecodeError as e:
        raise ConfigError(f"config file {str(p)!r}: not a UTF-8 text file (byte "
                          f"{e.start}: {e.reason})") from None
    except OSError as e:
        raise ConfigError(f"config file {str(p)!r}: unreadable ({e.strerror})") from None


def load_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> Config:
    """Load a config (or the ``base`` table of a sweep file) and apply dotted overrides."""
    data: dict[str, Any] = {}
    if path is not None:
        raw = read_toml(path)
        # A sweep file keeps its config under [base]; a plain config file is the config.
        data = raw.get("base", {}) if _is_sweep(raw) else raw
    return from_dict(apply_overrides(data, overrides or {}))


def _is_sweep(raw: dict[str, Any]) -> bool:
    return "base" in raw or "planners" in raw or "grid" in raw or "zip" in raw
