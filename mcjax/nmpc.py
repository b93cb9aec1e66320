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
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from mcjax.config import Config
from mcjax.dynamics import ev_step, ev_step_casadi

__all__ = ["NMPCResult", "NMPC", "dual_collision", "emergency_input"]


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


def emergency_input(x0: np.ndarray, cfg: Config) -> np.ndarray:
    """Documented last resort when no plan exists: straight wheels and the jerk that brings
    the acceleration to the NMPC's lower bound within one step."""
    a_min = cfg.nmpc.a_bounds_mps2[0]
    return np.array([0.0, (a_min - float(x0[4])) / cfg.scenario.dt_s])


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

        U = ca.SX.sym("U", 2, n)
        X = ca.SX.sym("X", 5, n)
        L = ca.SX.sym("L", 4, n * s)
        x0 = ca.SX.sym("x0", 5)
        ref = ca.SX.sym("ref", 2)  # (y_ref, v_ref)
        box = ca.SX.sym("box", 2, n * s)  # [x_lo; x_hi] per (s, k), column s*n + k
        q1, q2, q3, q4 = c.q
        cost = q1 * ca.sumsqr(U[0, :]) + q2 * ca.sumsqr(U[1, :])
        cost += q3 * (X[1, n - 1] - ref[0]) ** 2 + q4 * (X[3, n - 1] - ref[1]) ** 2
        g, lbg, ubg = [], [], []
        prev = x0
        for k in range(n):
            g.append(X[:, k] - f(prev, U[:, k]))
            lbg += [0.0] * 5
            ubg += [0.0] * 5
            for j in range(s):
                col = j * n + k
                g += dual_collision(ca, X[0, k], X[1, k], L[:, col], box[0, col], box[1, col],
                                    y_lo, y_hi, c.d_min_m)
                lbg += [0.0, 0.0]
                ubg += [ca.inf, ca.inf]
            prev = X[:, k]
        w = ca.vertcat(ca.vec(U), ca.vec(X), ca.vec(L))
        p = ca.vertcat(x0, ref, ca.vec(box))
        nlp = {"x": w, "p": p, "f": cost, "g": ca.vertcat(*g)}
        opts = {"print_time": False, "error_on_fail": False}
        if c.solver == "ipopt":
            opts["ipopt"] = {"print_level": 0, "linear_solver": c.linear_solver,
                             "max_iter": c.max_iter, "tol": c.tol, "sb": "yes"}
            if c.warm_start == "shift":
                opts["ipopt"].update({"warm_start_init_point": "yes", "mu_init": 1e-4,
                                      "warm_start_bound_push": 1e-6,
                                      "warm_start_mult_bound_push": 1e-6,
                                      "mu_strategy": "adaptive"})
            self.solver = ca.nlpsol("nmpc", "ipopt", nlp, opts)
        else:
            raise NotImplementedError("nmpc.solver = 'fatrop' is not available yet")
        self.lbg, self.ubg = np.array(lbg), np.array(ubg)
        self.nw = w.shape[0]
        self._iu = slice(0, 2 * n)
        self._ix = slice(2 * n, 7 * n)
        self._il = slice(7 * n, self.nw)
        # variable bounds; the y lower bound (lane rule) is set per call
        lbx = np.full(self.nw, -np.inf)
        ubx = np.full(self.nw, np.inf)
        lbu = np.tile([-c.delta_max_rad, -np.inf], n)
        ubu = np.tile([c.delta_max_rad, np.inf], n)
        lbx[self._iu], ubx[self._iu] = lbu, ubu
        lx = np.tile([-np.inf, -np.inf, -np.inf, c.v_bounds_mps[0], c.a_bounds_mps2[0]], n)
        ux = np.tile([np.inf, c.y_max_m, np.inf, c.v_bounds_mps[1], c.a_bounds_mps2[1]], n)
        lbx[self._ix], ubx[self._ix] = lx, ux
        lbx[self._il] = 0.0
        self.lbx, self.ubx = lbx, ubx
        self._y_idx = np.arange(2 * n + 1, 7 * n, 5)
        self.lane2_y = cfg.scenario.lane_center_m(1)
        self._prev: dict | None = None

    def reset(self) -> None:
        """Forget the warm start (a new episode)."""
        self._prev = None

    def lane_low(self, y: float) -> float:
        """Lower y bound: lane 2's lower edge + margin once near lane 2's centre, else lane 1's
        (spec §5: after that the EV cannot return to lane 1)."""
        c, w = self.cfg.nmpc, self.cfg.scenario.lane_width_m
        near = abs(y - self.lane2_y) <= c.lane2_lock_m
        return (w if near else 0.0) + c.lane_margin_m

    def _initial_guess(self, x0: np.ndarray):
        if self.cfg.nmpc.warm_start == "none" or self._prev is None:
            if self.cfg.nmpc.warm_start == "none":
                return np.zeros(self.nw), None, None
            # first call of an episode: roll the current state forward with zero input
            xs, x = [], np.asarray(x0, float)
            veh = self.cfg.vehicle
            for _ in range(self.np_):
                x = ev_step(x, np.zeros(2), self.cfg.scenario.dt_s, veh.lf_m, veh.lr_m)
                xs.append(x)
            w0 = np.zeros(self.nw)
            w0[self._ix] = np.array(xs).ravel()
            return w0, None, None
        prev = self._prev
        return prev["w"], prev["lam_x"], prev["lam_g"]

    def _shift(self, w, lam_x, lam_g):
        """Shift a solution by one step (the last step repeated)."""
        n, s = self.np_, self.n_svs

        def sh(v, rows):
            m = v.reshape(n, rows) if rows else v
            return np.concatenate([m[1:], m[-1:]], axis=0).ravel()

        def shift_vec(v):
            out = v.copy()
            out[self._iu] = sh(v[self._iu], 2)
            out[self._ix] = sh(v[self._ix], 5)
            lam = v[self._il].reshape(s, n, 4)  # column s*n + k, 4 rows each
            out[self._il] = np.concatenate([lam[:, 1:], lam[:, -1:]], axis=1).ravel()
            return out

        per = 5 + 2 * s
        g = lam_g.reshape(n, per)
        g = np.concatenate([g[1:], g[-1:]], axis=0).ravel()
        return shift_vec(w), shift_vec(lam_x), g

    def solve(self, x0: np.ndarray, y_ref: float, v_ref: float, boxes: np.ndarray) -> NMPCResult:
        """boxes: f[S, Np, 2] longitudinal occupancy boxes at fine steps 1..Np."""
        n = self.np_
        p = np.concatenate([np.asarray(x0, float), [y_ref, v_ref],
                            np.asarray(boxes, float).reshape(-1, 2).ravel()])
        lbx = self.lbx.copy()
        lbx[self._y_idx] = self.lane_low(float(x0[1]))
        w0, lam_x0, lam_g0 = self._initial_guess(x0)
        args = {"x0": w0, "p": p, "lbx": lbx, "ubx": self.ubx, "lbg": self.lbg, "ubg": self.ubg}
        if lam_x0 is not None:
            args["lam_x0"], args["lam_g0"] = lam_x0, lam_g0
        t0 = time.perf_counter()
        sol = self.solver(**args)
        wall = time.perf_counter() - t0
        st = self.solver.stats()
        w = np.asarray(sol["x"]).ravel()
        u = w[self._iu].reshape(n, 2).T
        xs = w[self._ix].reshape(n, 5).T
        x_pred = np.concatenate([np.asarray(x0, float)[:, None], xs], axis=1)
        ok = bool(st.get("success", False)) and bool(np.all(np.isfinite(w)))
        res = NMPCResult(u[:, 0].copy(), x_pred, u, ok, str(st.get("return_status", "")),
                         int(st.get("iter_count", -1)), wall)
        if ok or self.cfg.nmpc.on_failure == "use_iterate":
            if np.all(np.isfinite(w)) and self.cfg.nmpc.warm_start == "shift":
                self._prev = dict(zip(("w", "lam_x", "lam_g"), self._shift(
                    w, np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_g"]).ravel()),
                    strict=True))
            if np.all(np.isfinite(w)):
                return res
        return self._fallback(res, x0)

    def _fallback(self, res: NMPCResult, x0: np.ndarray) -> NMPCResult:
        """A failed solve: the previous plan shifted by one step, else an emergency brake."""
        prev = self._prev
        if prev is not None:
            w = prev["w"]  # already shifted when stored
            n = self.np_
            u = w[self._iu].reshape(n, 2).T
            res.u0, res.u_pred, res.fallback = u[:, 0].copy(), u, "shift_previous"
            # shift once more so consecutive failures keep walking along the old plan
            self._prev = dict(zip(("w", "lam_x", "lam_g"),
                                  self._shift(w, prev["lam_x"], prev["lam_g"]), strict=True))
        else:
            res.u0, res.fallback = emergency_input(x0, self.cfg), "emergency_brake"
        veh = self.cfg.vehicle
        xs, x = [np.asarray(x0, float)], np.asarray(x0, float)
        u_plan = res.u_pred if res.fallback == "shift_previous" else np.tile(res.u0[:, None],
                                                                             (1, self.np_))
        for k in range(self.np_):
            x = ev_step(x, u_plan[:, k], self.cfg.scenario.dt_s, veh.lf_m, veh.lr_m)
            xs.append(x)
        res.x_pred = np.array(xs).T
        return res
