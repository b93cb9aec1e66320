"""Motion-planning NMPC (paper Eq. 11, spec §5), built once per process with CasADi.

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

import numpy as np

from mcjax.config import Config
from mcjax.dynamics import ev_step, ev_step_casadi

__all__ = ["NMPCResult", "NMPC", "make_nmpc", "lane_low", "dual_collision", "emergency_input"]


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
    centre, else lane 1's (spec §5: after that the EV cannot return to lane 1)."""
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


RETRY_MAX_ITER = 200  # iterations of the retry from the braking plan


class NMPC:
    """Eq. 11 as a CasADi NLP, solved with IPOPT (or fatrop); build once, call per step."""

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
        nu = 2 + 4 * s
        xs = [ca.SX.sym(f"x{k}", 5) for k in range(n + 1)]
        us = [ca.SX.sym(f"u{k}", nu) for k in range(n)]
        ref = ca.SX.sym("ref", 2)  # (y_ref, v_ref)
        box = ca.SX.sym("box", 2, n * s)  # [x_lo; x_hi] per (s, k), column s*n + k
        q1, q2, q3, q4 = c.q
        cost = sum(q1 * u[0] ** 2 + q2 * u[1] ** 2 for u in us)
        cost += q3 * (xs[n][1] - ref[0]) ** 2 + q4 * (xs[n][3] - ref[1]) ** 2
        via_map = c.solver == "fatrop"
        g, lbg, ubg, eq, blocks = [], [], [], [], []
        for k in range(n):
            start = len(lbg)
            nxt = f(xs[k], us[k][:2])
            g.append(xs[k + 1] - nxt)
            lbg += [0.0] * 5
            ubg += [0.0] * 5
            eq += [True] * 5
            pk = nxt if via_map else xs[k + 1]
            for j in range(s):
                col = j * n + k
                g += dual_collision(ca, pk[0], pk[1], us[k][2 + 4 * j: 6 + 4 * j], box[0, col],
                                    box[1, col], y_lo, y_hi, c.d_min_m)
                lbg += [0.0, 0.0]
                ubg += [ca.inf, ca.inf]
                eq += [False, False]
            blocks.append(slice(start, len(lbg)))
        parts = []
        for k in range(n):
            parts += [xs[k], us[k]]
        w = ca.vertcat(*parts, xs[n])
        p = ca.vertcat(ref, ca.vec(box))
        nlp = {"x": w, "p": p, "f": cost, "g": ca.vertcat(*g)}
        self._nlp = nlp
        self._layout = {"N": n, "nx": [5] * (n + 1), "nu": [nu] * n + [0],
                        "ng": [2 * s] * n + [0], "equality": eq}
        self.solver = self._make_solver(warm=c.warm_start == "shift")
        self._cold_solver = None  # built on the first retry (cold options)
        self.lbg, self.ubg = np.array(lbg), np.array(ubg)
        self._blocks = blocks
        self.nw = w.shape[0]
        stage = 5 + nu
        self._stage = stage
        base = np.arange(n) * stage
        # index arrays into w
        self._ix0 = np.arange(5)
        self._iu = (base[:, None] + 5 + np.arange(2)).ravel()  # delta, eta per step
        self._ix = ((base + stage)[:, None] + np.arange(5)).ravel()  # x_1..x_Np
        self._il = (base[:, None] + 7 + np.arange(4 * s)).ravel()
        lbx = np.full(self.nw, -np.inf)
        ubx = np.full(self.nw, np.inf)
        lbx[self._iu[0::2]], ubx[self._iu[0::2]] = -c.delta_max_rad, c.delta_max_rad
        lx = np.tile([-np.inf, -np.inf, -np.inf, c.v_bounds_mps[0], c.a_bounds_mps2[0]], n)
        ux = np.tile([np.inf, c.y_max_m, np.inf, c.v_bounds_mps[1], c.a_bounds_mps2[1]], n)
        lbx[self._ix], ubx[self._ix] = lx, ux
        lbx[self._il] = 0.0
        self.lbx, self.ubx = lbx, ubx
        self._y_idx = self._ix[1::5]
        self._prev: dict | None = None

    def _make_solver(self, warm: bool, max_iter: int | None = None):
        """The nlpsol object; ``warm`` adds the warm-start options (small initial barrier)."""
        import casadi as ca

        c = self.cfg.nmpc
        max_iter = max_iter or c.max_iter
        opts: dict = {"print_time": False, "error_on_fail": False}
        if c.solver == "ipopt":
            return ca.nlpsol("nmpc", "ipopt", self._nlp, ipopt_options(self.cfg, warm, max_iter))
        opts.update({"structure_detection": "manual", **self._layout,
                     "fatrop": {"print_level": 0, "max_iter": max_iter, "tol": c.tol,
                                **({"mu_init": 1e-4, "bound_push": 1e-6} if warm else {})}})
        return ca.nlpsol("nmpc", "fatrop", self._nlp, opts)

    def reset(self) -> None:
        """Forget the warm start (a new episode)."""
        self._prev = None

    def lane_low(self, y: float) -> float:
        return lane_low(self.cfg, y)

    def _initial_guess(self, x0: np.ndarray):
        """(w0, lam_x0, lam_g0): zeros (``warm_start = "none"``, as the authors), the shifted
        previous solution, or on an episode's first call the state rolled forward with zero
        input."""
        if self.cfg.nmpc.warm_start == "none":
            return np.zeros(self.nw), None, None
        if self._prev is not None:
            prev = self._prev
            return prev["w"], prev["lam_x"], prev["lam_g"]
        xs, x = [], np.asarray(x0, float)
        veh = self.cfg.vehicle
        for _ in range(self.np_):
            x = ev_step(x, np.zeros(2), self.cfg.scenario.dt_s, veh.lf_m, veh.lr_m)
            xs.append(x)
        w0 = np.zeros(self.nw)
        w0[self._ix0] = x0
        w0[self._ix] = np.array(xs).ravel()
        return w0, None, None

    def _shift(self, w, lam_x, lam_g):
        """Shift a solution by one stage (the last stage's controls repeated)."""
        n, st = self.np_, self._stage

        def shift_w(v):
            out = v.copy()
            stages = v[: n * st].reshape(n, st)
            moved = np.concatenate([stages[1:], stages[-1:]], axis=0)
            moved[-1, :5] = v[n * st:]  # x_{Np-1} <- x_Np
            out[: n * st] = moved.ravel()
            return out

        blocks = [lam_g[b] for b in self._blocks]
        g = np.concatenate(blocks[1:] + blocks[-1:])
        return shift_w(w), shift_w(lam_x), g

    def _call(self, args: dict, solver=None):
        return call_solver(solver or self.solver, args)

    def _result(self, x0: np.ndarray, sol, st: dict, wall: float) -> NMPCResult:
        n = self.np_
        w = np.asarray(sol["x"]).ravel() if sol is not None else np.full(self.nw, np.nan)
        u = w[self._iu].reshape(n, 2).T
        xs = w[self._ix].reshape(n, 5).T
        finite = bool(np.all(np.isfinite(w)))
        status = str(st.get("return_status", "")) if finite or sol is None else "nan_iterate"
        ok = bool(st.get("success", False)) and finite
        if ok and status == "0":  # fatrop reports its return code
            status = "Solve_Succeeded"
        return NMPCResult(u[:, 0].copy(), np.concatenate([x0[:, None], xs], axis=1), u, ok,
                          status, int(st.get("iter_count", -1)), wall)

    def _braking_guess(self, x0: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        """An initial guess from the emergency-brake rollout, with the multipliers that are
        optimal for its positions (:func:`dual_guess`)."""
        w0 = np.zeros(self.nw)
        w0[self._ix0] = x0
        u_plan, x_plan = self._brake_plan(x0)
        w0[self._iu] = u_plan.T.ravel()
        w0[self._ix] = x_plan[:, 1:].T.ravel()
        y_lo, y_hi = self.cfg.reachability.occupancy_y_m
        lam = np.array([[dual_guess(x_plan[0, k + 1], x_plan[1, k + 1], *boxes[j, k], y_lo, y_hi)
                         for j in range(self.n_svs)] for k in range(self.np_)])  # [k, s, 4]
        w0[self._il] = lam.ravel()
        return w0

    def _brake_plan(self, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return brake_plan(self.cfg, x0, self.np_)

    def solve(self, x0: np.ndarray, y_ref: float, v_ref: float, boxes: np.ndarray) -> NMPCResult:
        """boxes: f[S, Np, 2] longitudinal occupancy boxes at fine steps 1..Np.

        A failed solve (``on_failure = "shift_previous"``) is retried once from the braking
        plan, which is often feasible when the default guesses lead IPOPT/fatrop to a point
        of local infeasibility; then the fallback of :meth:`_fallback` applies.
        """
        x0 = np.asarray(x0, float)
        p = np.concatenate([[y_ref, v_ref], np.asarray(boxes, float).reshape(-1, 2).ravel()])
        lbx, ubx = self.lbx.copy(), self.ubx.copy()
        lbx[self._ix0] = ubx[self._ix0] = x0
        lbx[self._y_idx] = self.lane_low(float(x0[1]))
        w0, lam_x0, lam_g0 = self._initial_guess(x0)
        w0 = w0.copy()
        w0[self._ix0] = x0
        args = {"x0": w0, "p": p, "lbx": lbx, "ubx": ubx, "lbg": self.lbg, "ubg": self.ubg}
        if lam_x0 is not None:
            args["lam_x0"], args["lam_g0"] = lam_x0, lam_g0
        sol, st, wall = self._call(args)
        res = self._result(x0, sol, st, wall)
        retry = self.cfg.nmpc.on_failure == "shift_previous"
        if not res.success and retry:
            args = {**{k: v for k, v in args.items() if not k.startswith("lam")},
                    "x0": self._braking_guess(x0, np.asarray(boxes, float))}
            if self._cold_solver is None:  # cold options; a bounded effort (RETRY_MAX_ITER)
                self._cold_solver = self._make_solver(
                    warm=False, max_iter=min(self.cfg.nmpc.max_iter, RETRY_MAX_ITER))
            sol2, st2, wall2 = self._call(args, self._cold_solver)
            res2 = self._result(x0, sol2, st2, wall2)
            res2.wall_s += res.wall_s
            res2.iterations += max(res.iterations, 0)
            if res2.success:
                res2.status += " (retry from the braking plan)"
            res, sol = res2, sol2
        finite = bool(np.all(np.isfinite(res.x_pred)))
        if res.success or (finite and sol is not None and not retry):
            if self.cfg.nmpc.warm_start == "shift":
                self._prev = dict(zip(("w", "lam_x", "lam_g"), self._shift(
                    np.asarray(sol["x"]).ravel(), np.asarray(sol["lam_x"]).ravel(),
                    np.asarray(sol["lam_g"]).ravel()), strict=True))
            return res
        return self._fallback(res, x0)

    def _fallback(self, res: NMPCResult, x0: np.ndarray) -> NMPCResult:
        """A failed solve: the previous plan shifted by one step, else an emergency brake
        (:func:`emergency_input` at every predicted state, so the EV stops, not reverses)."""
        prev = self._prev
        if prev is not None:
            w = prev["w"]  # already shifted when stored
            u = w[self._iu].reshape(self.np_, 2).T
            res.u0, res.u_pred, res.fallback = u[:, 0].copy(), u, "shift_previous"
            # shift once more so consecutive failures keep walking along the old plan
            self._prev = dict(zip(("w", "lam_x", "lam_g"),
                                  self._shift(w, prev["lam_x"], prev["lam_g"]), strict=True))
            res.x_pred = rollout_inputs(self.cfg, x0, u)
        else:
            res.u_pred, res.x_pred = self._brake_plan(x0)
            res.u0, res.fallback = res.u_pred[:, 0].copy(), "emergency_brake"
        return res
