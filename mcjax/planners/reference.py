"""The authors' solver calls, step for step (``variant = "reference"``, docs/design.md §3.3).

On a feasible step every correct formulation of the NMPC (Eq. 11) and of the reference-speed
QP (Eq. 10) has the same optimum, and mcjax's own solvers find it. On an *infeasible* step
IPOPT stops at a point that depends on the exact NLP: the order of variables and constraints,
which rows are simple bounds and which general constraints, the initial point. The authors'
loop applies that point, and that is how their DMPC fails in some seeds. These classes build
the two problems exactly as the authors' implementation does, with ``casadi.Opti`` and
``to_function``: the same declaration order, every bound a general constraint row (Opti's
default), the occupancy boxes as H-representations with the rows in Qhull's order (spec
§3.3), IPOPT with its default options (MUMPS), zeros as the initial guess at every call, and
the last iterate returned when IPOPT fails (its status is recorded).

tests/test_reference.py holds the replays of the authors' recorded seed-2 runs to the same
status and iteration count at every step, and to the recorded EV states within its stated
tolerance.
"""

from __future__ import annotations

import time

import numpy as np

from mcjax.config import Config
from mcjax.dynamics import ev_rhs, rk4
from mcjax.planners.nmpc import NMPCResult, brake_plan, lane_low

__all__ = ["OptiQP", "OptiNMPC", "PLACEHOLDER", "box_hrep"]

PLACEHOLDER = 1e6  # the authors' stand-in for an inactive (infinite) QP bound


def _ipopt(opti, cfg: Config) -> None:
    """IPOPT as the authors call it: print level 0, every other option at its default
    (``max_iter``/``tol`` are the defaults unless the config says otherwise); failures are
    returned, not raised. ``max_wall_time`` (the episode's limit) changes no iterate."""
    c = cfg.nmpc
    ip = {"print_level": 0, "sb": "yes", "linear_solver": c.linear_solver}
    if c.max_iter != 3000:
        ip["max_iter"] = c.max_iter
    if c.tol != 1e-8:
        ip["tol"] = c.tol
    if cfg.run.episode_timeout_s > 0:
        ip["max_wall_time"] = cfg.run.episode_timeout_s
    opti.solver("ipopt", {"print_time": False, "error_on_fail": False}, ip)


class OptiQP:
    """The reference-speed QP of one maneuver (docs/design.md §2.4.2, §3.3 item 5): one variable v,
    minimise (v_x - v)^2 subject to ``lo + c <= alpha v + beta`` (N rows), then
    ``alpha v + beta <= up - c`` (N rows), c the clearance; inactive sides as +-1e6."""

    def __init__(self, cfg: Config, clearance: float):
        import casadi as ca

        n = cfg.scenario.horizon
        opti = ca.Opti()
        v = opti.variable()
        alpha, beta = opti.parameter(n), opti.parameter(n)
        lo, up, v_x = opti.parameter(n), opti.parameter(n), opti.parameter()
        opti.minimize((v_x - v) ** 2)
        opti.subject_to(lo + clearance <= alpha * v + beta)
        opti.subject_to(alpha * v + beta <= up - clearance)
        _ipopt(opti, cfg)
        self._fn = opti.to_function("ref_speed_qp", [alpha, beta, lo, up, v_x], [v])

    def solve(self, alpha, beta, lo, up, v_x: float) -> tuple[float, bool, str]:
        """lo/up f[N] position bounds (box edges, +-inf inactive). Returns (v_ref,
        infeasible, IPOPT status); on failure v_ref is IPOPT's last iterate."""
        lo = np.where(np.isfinite(lo), lo, -PLACEHOLDER)
        up = np.where(np.isfinite(up), up, PLACEHOLDER)
        v = float(self._fn(alpha, beta, lo, up, v_x))
        st = self._fn.stats()
        return v, not bool(st.get("success", False)), str(st.get("return_status", ""))


def box_hrep(x_lo, x_hi, y_lo: float, y_hi: float) -> tuple[np.ndarray, np.ndarray]:
    """H-representations {p: H p <= h} of axis-aligned boxes, rows in Qhull's order
    (-1, 0), (0, 1), (0, -1), (1, 0) (docs/design.md §2.3.3), as the authors pass them:
    H f[4, 2 n] (H_i in columns 2i, 2i+1) and h f[4, n] = (-x_lo, y_hi, -y_lo, x_hi)."""
    x_lo, x_hi = np.asarray(x_lo, float), np.asarray(x_hi, float)
    n = x_lo.size
    rows = np.array([[-1.0, 0.0], [0.0, 1.0], [0.0, -1.0], [1.0, 0.0]])
    big_h = np.tile(rows, (1, n))
    h = np.stack([-x_lo, np.full(n, y_hi), np.full(n, -y_lo), x_hi])
    return big_h, h


class OptiNMPC:
    """Eq. 11 as the authors build it (docs/design.md §2.5, §3.3): variables X f[5, Np+1],
    U f[2, Np], then lambda^s f[4, Np] per SV; constraints X_0 = x, the RK4 steps, for each k
    and SV the dual distance (H p - h)^T lambda >= d_min, ||H^T lambda||^2 <= 1 and
    lambda >= 0, then the bounded rows of y (lane_low..y_max), v, a on X_1..X_Np and of delta on U.

    The same interface as :class:`mcjax.nmpc.NMPC`. Cold start from zeros at every call (no
    warm start, no retry); the returned iterate is the plan whatever the status, unless it
    is not finite, when the emergency brake of :func:`mcjax.nmpc.brake_plan` applies.
    """

    def __init__(self, cfg: Config, n_svs: int):
        import casadi as ca

        self.cfg, self.n_svs = cfg, n_svs
        c, veh, dt = cfg.nmpc, cfg.vehicle, cfg.scenario.dt_s
        n = self.np_ = c.horizon
        opti = ca.Opti()
        big_x = opti.variable(5, n + 1)
        big_u = opti.variable(2, n)
        lam = [opti.variable(4, n) for _ in range(n_svs)]
        hs = [(opti.parameter(4, 2 * n), opti.parameter(4, n)) for _ in range(n_svs)]
        x_init, v_ref, y_ref, low = (opti.parameter(5), opti.parameter(), opti.parameter(),
                                     opti.parameter())
        xs, us = ca.MX.sym("x", 5), ca.MX.sym("u", 2)
        step = ca.Function("F", [xs, us], [rk4(lambda a, b: ev_rhs(
            a, b, veh.lf_m, veh.lr_m, pack=lambda comp: ca.vertcat(*comp)), xs, us, dt)])
        opti.subject_to(big_x[:, 0] == x_init)
        for k in range(n):
            opti.subject_to(big_x[:, k + 1] == step(big_x[:, k], big_u[:, k]))
        for k in range(n):
            p = big_x[0:2, k + 1]
            for (big_h, h), lm in zip(hs, lam, strict=True):
                hk = big_h[:, 2 * k:2 * k + 2]
                opti.subject_to(ca.mtimes((ca.mtimes(hk, p) - h[:, k]).T, lm[:, k])
                                >= c.d_min_m)
                t = ca.mtimes(hk.T, lm[:, k])
                opti.subject_to(ca.mtimes(t.T, t) <= 1)
                opti.subject_to(lm[:, k] >= 0)
        opti.subject_to(opti.bounded(low, big_x[1, 1:], c.y_max_m))
        opti.subject_to(opti.bounded(c.v_bounds_mps[0], big_x[3, 1:], c.v_bounds_mps[1]))
        opti.subject_to(opti.bounded(c.a_bounds_mps2[0], big_x[4, 1:], c.a_bounds_mps2[1]))
        opti.subject_to(opti.bounded(-c.delta_max_rad, big_u[0, :], c.delta_max_rad))
        q1, q2, q3, q4 = c.q
        d, e = big_u[0, :], big_u[1, :]
        opti.minimize(ca.mtimes(d * q1, d.T) + ca.mtimes(e * q2, e.T)
                      + q3 * (big_x[1, n] - y_ref) ** 2 + q4 * (big_x[3, n] - v_ref) ** 2)
        _ipopt(opti, cfg)
        params = [p for pair in hs for p in pair] + [x_init, v_ref, y_ref, low]
        self._fn = opti.to_function("nmpc_reference", params, [big_x, big_u])
        self._y_box = cfg.reachability.occupancy_y_m

    def reset(self) -> None:
        """Nothing to forget: every call starts from zeros."""

    def solve(self, x0, y_ref: float, v_ref: float, boxes):
        """boxes: f[S, Np, 2] longitudinal occupancy boxes at fine steps 1..Np."""
        x0 = np.asarray(x0, float)
        boxes = np.asarray(boxes, float)
        args = []
        for s in range(self.n_svs):
            args += list(box_hrep(boxes[s, :, 0], boxes[s, :, 1], *self._y_box))
        args += [x0, v_ref, y_ref, lane_low(self.cfg, float(x0[1]))]
        t0 = time.perf_counter()
        try:
            big_x, big_u = self._fn(*args)
            st = self._fn.stats()
            x_pred, u_pred = np.asarray(big_x), np.asarray(big_u)
        except Exception as e:  # noqa: BLE001 - recorded as this step's failure
            st = {"success": False, "return_status": f"exception: {e}"[:200], "iter_count": 0}
            x_pred = u_pred = None
        wall = time.perf_counter() - t0
        status = str(st.get("return_status", ""))
        finite = x_pred is not None and bool(np.all(np.isfinite(x_pred))
                                             and np.all(np.isfinite(u_pred)))
        res = NMPCResult(np.zeros(2), np.zeros((5, self.np_ + 1)), np.zeros((2, self.np_)),
                         bool(st.get("success", False)) and finite,
                         status if finite or x_pred is None else "nan_iterate",
                         int(st.get("iter_count", -1)), wall)
        if finite:
            res.x_pred, res.u_pred, res.u0 = x_pred, u_pred, u_pred[:, 0].copy()
        else:
            res.u_pred, res.x_pred = brake_plan(self.cfg, x0, self.np_)
            res.u0, res.fallback = res.u_pred[:, 0].copy(), "emergency_brake"
        return res
