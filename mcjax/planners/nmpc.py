"""Motion-planning NMPC (paper Eq. 11, docs/design.md §2.5), built once per process with CasADi.

Decision vector (multiple shooting): U = (delta; eta) f[2, Np], X_1..X_Np f[5, Np] and the
dual multipliers lambda^s_k f[4] per SV and step. Parameters: the current state x_0, the
references (y_ref, v_ref) and the longitudinal occupancy box [x_lo, x_hi] of every SV at
fine steps 1..Np (their lateral extent is fixed by the config). The lane rule (the lower
y bound) and all other bounds are plain variable bounds, passed per call.

Collision avoidance (Eq. 11e-g) is the exact dual of dist(p, box) >= d_min for an
axis-aligned box {H p <= h}, H = [I; -I]:
    (H p - h)^T lambda >= d_min,  ||H^T lambda||^2 <= 1,  lambda >= 0.

Warm start (``nmpc.warm_start = "shift"``): the previous primal solution and multipliers
shifted by one step. ``"none"`` starts from zeros every call, as the authors' code does.

Solvers: IPOPT, or fatrop (``nmpc.solver``), which exploits the stage structure: the decision
vector is laid out stage by stage [x_0, u_0, x_1, ..., x_Np] with the multipliers as stage
controls, and each stage's constraints are its dynamics gap followed by its path constraints
(the collision constraint of x_{k+1} written through the RK4 map, so it depends on stage-k
variables only).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from mcjax.config import Config
from mcjax.dynamics import ev_step, ev_step_casadi

__all__ = ["NMPCResult", "NMPC", "SolveCycle", "VariableLayout", "make_nmpc", "lane_low",
           "dual_collision", "emergency_input"]


@dataclass
class NMPCResult:
    u0: np.ndarray  # f[2] first input (delta, eta)
    x_pred: np.ndarray  # f[5, Np+1] predicted states, column 0 = x_0
    u_pred: np.ndarray  # f[2, Np]
    success: bool
    status: str
    iterations: int
    wall_s: float
    fallback: str = ""  # "" | "shift_previous" | "emergency_brake"
    finite: bool = True  # the solver's iterate was finite
    branches: Any = None  # a branch planner's every branch (mcjax.planners.branch)


def dual_collision(ca, px, py, lam, x_lo, x_hi, y_lo, y_hi, d_min):
    """Constraints (g >= 0 form) of Eq. 11e-f for a point and an axis-aligned box.

    Returns [(H p - h)^T lam - d_min, 1 - ||H^T lam||^2].
    """
    dist = lam[0] * (px - x_hi) + lam[1] * (x_lo - px) + lam[2] * (py - y_hi) + lam[3] * (y_lo - py)
    norm2 = (lam[0] - lam[1]) ** 2 + (lam[2] - lam[3]) ** 2
    return [dist - d_min, 1 - norm2]


def dual_guess(px: float, py: float, x_lo: float, x_hi: float, y_lo: float, y_hi: float
               ) -> np.ndarray:
    """Multipliers lambda f[4] of :func:`dual_collision` that are optimal for a point outside
    the box: the outward unit normal at the nearest box point, split into the rows
    (x - x_hi, x_lo - x, y - y_hi, y_lo - y). A good initial guess for the NLP."""
    dx = max(px - x_hi, 0.0) - max(x_lo - px, 0.0)
    dy = max(py - y_hi, 0.0) - max(y_lo - py, 0.0)
    norm = float(np.hypot(dx, dy))
    if norm == 0.0:  # inside: push out through the nearest face
        gaps = [x_hi - px, px - x_lo, y_hi - py, py - y_lo]
        lam = np.zeros(4)
        lam[int(np.argmin(gaps))] = 1.0
        return lam
    return np.array([max(dx, 0.0), max(-dx, 0.0), max(dy, 0.0), max(-dy, 0.0)]) / norm


def emergency_input(x0: np.ndarray, cfg: Config) -> np.ndarray:
    """Documented last resort when no plan exists: straight wheels and the jerk that brings
    the acceleration to the NMPC's lower bound within one step, limited so that the speed
    does not go below 0 at the next step (v + T a + T^2/2 eta >= 0): the EV stops, it does
    not reverse."""
    dt = cfg.scenario.dt_s
    a_min = cfg.nmpc.a_bounds_mps2[0]
    v, a = float(x0[3]), float(x0[4])
    brake = (a_min - a) / dt
    no_reverse = -2.0 * (v + dt * a) / (dt * dt)
    return np.array([0.0, max(brake, no_reverse)])


def ipopt_options(cfg: Config, warm: bool, max_iter: int | None = None) -> dict:
    """nlpsol options with IPOPT for the NMPC and the branch MPC alike (``warm`` adds the
    warm-start ones: a small initial barrier and bound pushes). One solve never runs longer
    than the episode's time limit (``max_wall_time``)."""
    c = cfg.nmpc
    opts: dict = {"print_time": False, "error_on_fail": False}
    ip = {"print_level": 0, "linear_solver": c.linear_solver,
          "max_iter": max_iter or c.max_iter, "tol": c.tol, "sb": "yes"}
    if cfg.run.episode_timeout_s > 0:
        ip["max_wall_time"] = cfg.run.episode_timeout_s
    if warm:
        ip.update({"warm_start_init_point": "yes", "mu_init": 1e-4,
                   "warm_start_bound_push": 1e-6, "warm_start_mult_bound_push": 1e-6,
                   "mu_strategy": "adaptive"})
    opts["ipopt"] = ip
    return opts


def rollout_inputs(cfg: Config, x0: np.ndarray, u: np.ndarray) -> np.ndarray:
    """States x_0..x_n under inputs u f[2, n] by the plant's RK4 map. Returns f[5, n+1]."""
    veh, dt = cfg.vehicle, cfg.scenario.dt_s
    xs, x = [np.asarray(x0, float)], np.asarray(x0, float)
    for k in range(u.shape[1]):
        x = ev_step(x, u[:, k], dt, veh.lf_m, veh.lr_m)
        xs.append(x)
    return np.array(xs).T


def brake_plan(cfg: Config, x0: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The emergency brake, :func:`emergency_input` at every
    predicted state (the EV stops, it does not reverse). Returns u f[2, n], x f[5, n+1]."""
    veh, dt = cfg.vehicle, cfg.scenario.dt_s
    xs, us, x = [np.asarray(x0, float)], [], np.asarray(x0, float)
    for _ in range(n):
        u = emergency_input(x, cfg)
        x = ev_step(x, u, dt, veh.lf_m, veh.lr_m)
        us.append(u)
        xs.append(x)
    return np.array(us).T, np.array(xs).T


def call_solver(solver, args: dict):
    """One nlpsol call -> (solution | None, stats, wall s); an exception inside CasADi is a
    failed solve, not a crash."""
    t0 = time.perf_counter()
    try:
        sol = solver(**args)
        st = solver.stats()
    except Exception as e:  # noqa: BLE001 - recorded as this step's failure
        sol, st = None, {"success": False, "return_status": f"exception: {e}"[:200],
                         "iter_count": 0}
    return sol, st, time.perf_counter() - t0


def lane_low(cfg: Config, y: float) -> float:
    """Lower y bound of the NMPC: lane 2's lower edge + margin once the EV is near lane 2's
    centre, else lane 1's (docs/design.md §2.5: after that the EV cannot return to lane 1)."""
    c, w = cfg.nmpc, cfg.scenario.lane_width_m
    near = abs(y - cfg.scenario.lane_center_m(1)) <= c.lane2_lock_m
    return (w if near else 0.0) + c.lane_margin_m


def make_nmpc(cfg: Config, n_svs: int):
    """The NMPC of ``nmpc.layout``: mcjax's stage-wise NLP (:class:`NMPC`) or the authors'
    exact one (:class:`mcjax.reference.OptiNMPC`)."""
    if cfg.nmpc.layout == "opti":
        from mcjax.planners.reference import OptiNMPC

        return OptiNMPC(cfg, n_svs)
    return NMPC(cfg, n_svs)


# iterations of the retry from the braking plan: in 100 episodes per planner of the code
# and paper variants (205 failed steps) no retry succeeded at any count up to 200, so the
# retry is kept cheap (the fallback then takes over, as before)
RETRY_MAX_ITER = 30


class VariableLayout:
    """Where each named group of variables (or constraint rows) sits in a flat vector.

    ``add(name, n)`` appends n entries to the group ``name``; ``share(name, idx)`` makes an
    existing block a member of another group too (a variable shared by several branches).
    After :meth:`freeze`, ``layout[name]`` is the index array f[count, n] of the group, in
    the order added, so no module indexes a decision vector by hand.
    """

    def __init__(self) -> None:
        self.size = 0
        self._parts: dict = {}
        self._index: dict = {}

    def add(self, name, n: int) -> np.ndarray:
        idx = np.arange(self.size, self.size + n)
        self.size += n
        self._parts.setdefault(name, []).append(idx)
        return idx

    def share(self, name, idx: np.ndarray) -> None:
        self._parts.setdefault(name, []).append(np.asarray(idx))

    def freeze(self) -> VariableLayout:
        self._index = {k: np.stack(v) for k, v in self._parts.items()}
        return self

    def __getitem__(self, name) -> np.ndarray:
        return self._index[name]

    def __contains__(self, name) -> bool:
        return name in self._index

    def shift(self, v: np.ndarray, names) -> np.ndarray:
        """``v`` with each group of ``names`` moved one block earlier, the last block kept
        (a solution shifted by one step for the next warm start)."""
        out = v.copy()
        for name in names:
            idx = self[name]
            out[idx[:-1]] = v[idx[1:]]
        return out


class SolveCycle:
    """The solve / retry / fallback cycle shared by every NMPC-based planner.

    1. Solve from the warm start (the previous solution shifted), or the cold guess.
    2. If that fails and ``nmpc.on_failure = "shift_previous"``: once more from a braking
       plan, with cold options and a bounded effort (:data:`RETRY_MAX_ITER`).
    3. A success (or, with ``"use_iterate"``, any finite iterate) is the plan; it is
       remembered, shifted by one step, for the next warm start and the next fallback.
    4. Otherwise the fallback: the remembered plan shifted once more (consecutive failures
       walk along it), else the emergency brake (the EV stops, it does not reverse).

    A subclass builds ``self._nlp`` and implements the problem-specific hooks: ``_args``
    (parameters and bounds of this step at a relaxation level), ``_guess`` (the cold first
    guess), ``_braking`` (the braking-plan guess, built once per failed step),
    ``_decode`` (a solution of a level -> a result with ``success`` and ``finite``),
    ``_shifted`` (a solution shifted by one step) and ``_fall_back``.
    """

    cfg: Config
    _nlp: dict
    _prev: dict | None = None
    _cold_solver = None

    def _make_solver(self, warm: bool, max_iter: int | None = None):
        from mcjax.planners.codegen import compiled_nlpsol

        return compiled_nlpsol(self.name, "ipopt", self._nlp,
                               ipopt_options(self.cfg, warm, max_iter or self.cfg.nmpc.max_iter),
                               {}, self.cfg.nmpc.codegen)

    def reset(self) -> None:
        """Forget the warm start and the fallback plan (a new episode)."""
        self._prev = None

    def _cold(self):
        if self._cold_solver is None:  # built on the first retry
            self._cold_solver = self._make_solver(
                warm=False, max_iter=min(self.cfg.nmpc.max_iter, RETRY_MAX_ITER))
        return self._cold_solver

    def _levels(self, prob) -> int:
        """How many relaxation levels the problem has (``_args(x0, prob, level)``)."""
        return 1

    def _cycle(self, x0: np.ndarray, prob):
        c = self.cfg.nmpc
        if c.warm_start == "none":
            guess = {"x0": np.zeros(self._nw)}
        elif self._prev is not None:
            guess = {"x0": self._prev["x"], "lam_x0": self._prev["lam_x"],
                     "lam_g0": self._prev["lam_g"]}
        else:
            guess = {"x0": self._guess(x0, prob)}
        res, braking = None, None
        for level in range(self._levels(prob)):  # relax, in order, only while infeasible
            args = self._args(x0, prob, level)
            sol, st, wall = call_solver(self.solver, {**args, **guess})
            new = self._decode(x0, prob, sol, st, wall, level)
            if res is not None:
                new.wall_s += res.wall_s
                new.iterations += max(res.iterations, 0)
            res = new
            if res.success:
                break
            if braking is None:  # the next level, and the retry, start from it
                braking = self._braking(x0, prob)
            guess = {"x0": braking}
        retry = c.on_failure == "shift_previous"
        if not res.success and retry:
            sol2, st2, wall2 = call_solver(self._cold(), {**args, "x0": braking})
            res2 = self._decode(x0, prob, sol2, st2, wall2, level)
            res2.wall_s += res.wall_s
            res2.iterations += max(res.iterations, 0)
            if res2.success:
                res2.status += " (retry from the braking plan)"
            res, sol = res2, sol2
        if res.success or (res.finite and sol is not None and not retry):
            if c.warm_start == "shift":
                self._prev = self._shifted(x0, prob, {
                    "x": np.asarray(sol["x"]).ravel(), "lam_x": np.asarray(sol["lam_x"]).ravel(),
                    "lam_g": np.asarray(sol["lam_g"]).ravel()})
            return res
        prev = self._prev
        if prev is not None:  # walk along the old plan once more next time
            self._prev = self._shifted(x0, prob, prev)
        return self._fall_back(x0, prob, res, prev)


class NMPC(SolveCycle):
    """Eq. 11 as a CasADi NLP, solved with IPOPT (or fatrop); build once, call per step."""

    name = "nmpc"

    def __init__(self, cfg: Config, n_svs: int):
        import casadi as ca

        self.cfg = cfg
        c = cfg.nmpc
        self.np_ = c.horizon
        self.n_svs = n_svs
        n, s = c.horizon, n_svs
        dt, veh = cfg.scenario.dt_s, cfg.vehicle
        f = ev_step_casadi(dt, veh.lf_m, veh.lr_m)
        y_lo, y_hi = cfg.reachability.occupancy_y_m

        # Stage-wise layout (what fatrop needs; IPOPT does not mind): w = [x_0, u_0, x_1, u_1,
        # ..., x_Np] with u_k = [delta_k, eta_k, lambda^0_k, ..., lambda^{S-1}_k]; constraints
        # per stage: the dynamics gap x_{k+1} - F(x_k, u_k), then stage k's path constraints
        # (collision of x_{k+1}, written through the RK4 map for fatrop so that it depends on
        # stage-k variables only). x_0 is pinned to the parameter by its bounds.
        lay, rows = VariableLayout(), VariableLayout()
        for _ in range(n):
            lay.add("x", 5)
            lay.add("u", 2)
            lay.add("lam", 4 * s)
        lay.add("x", 5)
        lay.freeze()
        w = ca.SX.sym("w", lay.size)
        xs = [w[i] for i in lay["x"]]
        us = [w[i] for i in lay["u"]]
        lams = [w[i] for i in lay["lam"]]
        ref = ca.SX.sym("ref", 2)  # (y_ref, v_ref)
        box = ca.SX.sym("box", 2, n * s)  # [x_lo; x_hi] per (s, k), column s*n + k
        q1, q2, q3, q4 = c.q
        cost = sum(q1 * u[0] ** 2 + q2 * u[1] ** 2 for u in us)
        cost += q3 * (xs[n][1] - ref[0]) ** 2 + q4 * (xs[n][3] - ref[1]) ** 2
        via_map = c.solver == "fatrop"
        g, lbg, ubg, eq = [], [], [], []
        for k in range(n):
            nxt = f(xs[k], us[k])
            g.append(xs[k + 1] - nxt)
            lbg += [0.0] * 5
            ubg += [0.0] * 5
            eq += [True] * 5
            pk = nxt if via_map else xs[k + 1]
            for j in range(s):
                col = j * n + k
                g += dual_collision(ca, pk[0], pk[1], lams[k][4 * j: 4 * j + 4], box[0, col],
                                    box[1, col], y_lo, y_hi, c.d_min_m)
                lbg += [0.0, 0.0]
                ubg += [ca.inf, ca.inf]
                eq += [False, False]
            rows.add("stage", 5 + 2 * s)
        rows.freeze()
        self._nlp = {"x": w, "p": ca.vertcat(ref, ca.vec(box)), "f": cost, "g": ca.vertcat(*g)}
        self._fatrop = {"N": n, "nx": [5] * (n + 1), "nu": [2 + 4 * s] * n + [0],
                        "ng": [2 * s] * n + [0], "equality": eq}
        self.layout, self._rows, self._nw = lay, rows, lay.size
        self.solver = self._make_solver(warm=c.warm_start == "shift")
        self.lbg, self.ubg = np.array(lbg), np.array(ubg)
        lbx, ubx = np.full(lay.size, -np.inf), np.full(lay.size, np.inf)
        lbx[lay["u"][:, 0]], ubx[lay["u"][:, 0]] = -c.delta_max_rad, c.delta_max_rad
        xi = lay["x"][1:]
        lbx[xi[:, 3]], ubx[xi[:, 3]] = c.v_bounds_mps
        lbx[xi[:, 4]], ubx[xi[:, 4]] = c.a_bounds_mps2
        ubx[xi[:, 1]] = c.y_max_m
        lbx[lay["lam"]] = 0.0
        self.lbx, self.ubx = lbx, ubx

    def _make_solver(self, warm: bool, max_iter: int | None = None):
        """The nlpsol object; ``warm`` adds the warm-start options (small initial barrier)."""
        from mcjax.planners.codegen import compiled_nlpsol

        c = self.cfg.nmpc
        if c.solver == "ipopt":
            return super()._make_solver(warm, max_iter)
        structure = {"structure_detection": "manual", **self._fatrop}
        opts = {"print_time": False, "error_on_fail": False, **structure,
                "fatrop": {"print_level": 0, "max_iter": max_iter or c.max_iter, "tol": c.tol,
                           **({"mu_init": 1e-4, "bound_push": 1e-6} if warm else {})}}
        return compiled_nlpsol(self.name, "fatrop", self._nlp, opts, structure, c.codegen)

    def lane_low(self, y: float) -> float:
        return lane_low(self.cfg, y)

    # -- the cycle's hooks -----------------------------------------------------------

    def _args(self, x0, prob, level: int = 0) -> dict:
        y_ref, v_ref, boxes = prob
        p = np.concatenate([[y_ref, v_ref], np.asarray(boxes, float).reshape(-1, 2).ravel()])
        lbx, ubx = self.lbx.copy(), self.ubx.copy()
        lbx[self.layout["x"][0]] = ubx[self.layout["x"][0]] = x0
        lbx[self.layout["x"][1:, 1]] = self.lane_low(float(x0[1]))
        return {"p": p, "lbx": lbx, "ubx": ubx, "lbg": self.lbg, "ubg": self.ubg}

    def _guess(self, x0, prob) -> np.ndarray:
        """An episode's first guess: the state rolled forward with zero input."""
        w = np.zeros(self._nw)
        w[self.layout["x"]] = rollout_inputs(self.cfg, x0, np.zeros((2, self.np_))).T
        return w

    def _braking(self, x0, prob) -> np.ndarray:
        """The emergency-brake rollout, with the multipliers that are optimal for its
        positions (:func:`dual_guess`)."""
        boxes = np.asarray(prob[2], float)
        u_plan, x_plan = brake_plan(self.cfg, x0, self.np_)
        w = np.zeros(self._nw)
        w[self.layout["x"]] = x_plan.T
        w[self.layout["u"]] = u_plan.T
        y_lo, y_hi = self.cfg.reachability.occupancy_y_m
        w[self.layout["lam"]] = np.array([np.concatenate([
            dual_guess(x_plan[0, k + 1], x_plan[1, k + 1], *boxes[j, k], y_lo, y_hi)
            for j in range(self.n_svs)]) for k in range(self.np_)])
        return w

    def _decode(self, x0, prob, sol, st: dict, wall: float, level: int = 0) -> NMPCResult:
        w = np.asarray(sol["x"]).ravel() if sol is not None else np.full(self._nw, np.nan)
        u = w[self.layout["u"]].T
        xs = w[self.layout["x"][1:]].T
        finite = bool(np.all(np.isfinite(w)))
        status = str(st.get("return_status", "")) if finite or sol is None else "nan_iterate"
        ok = bool(st.get("success", False)) and finite
        if ok and status == "0":  # fatrop reports its return code
            status = "Solve_Succeeded"
        res = NMPCResult(u[:, 0].copy(), np.concatenate([x0[:, None], xs], axis=1), u, ok,
                         status, int(st.get("iter_count", -1)), wall)
        res.finite = finite
        return res

    def _shifted(self, x0, prob, sol: dict) -> dict:
        names = ("x", "u", "lam")
        return {"x": self.layout.shift(sol["x"], names),
                "lam_x": self.layout.shift(sol["lam_x"], names),
                "lam_g": self._rows.shift(sol["lam_g"], ("stage",))}

    def _fall_back(self, x0, prob, res: NMPCResult, prev: dict | None) -> NMPCResult:
        if prev is not None:
            u = prev["x"][self.layout["u"]].T  # already shifted when stored
            res.u0, res.u_pred, res.fallback = u[:, 0].copy(), u, "shift_previous"
            res.x_pred = rollout_inputs(self.cfg, x0, u)
        else:
            res.u_pred, res.x_pred = brake_plan(self.cfg, x0, self.np_)
            res.u0, res.fallback = res.u_pred[:, 0].copy(), "emergency_brake"
        return res

    def solve(self, x0: np.ndarray, y_ref: float, v_ref: float, boxes: np.ndarray) -> NMPCResult:
        """boxes: f[S, Np, 2] longitudinal occupancy boxes at fine steps 1..Np. One
        :class:`SolveCycle` (warm start, retry from the braking plan, fallback)."""
        return self._cycle(np.asarray(x0, float), (y_ref, v_ref, boxes))
