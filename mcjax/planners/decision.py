"""Decision layer: Algorithm 1 (reference speeds), the QP of Eq. 10, maneuver cost and
selection (paper §IV-A, docs/design.md §2.4).

Each maneuver's QP has one variable v_ref with affine constraints: by
:class:`mcjax.dynamics.TrackingModel`, p_i = alpha_i v_ref + beta_i, so

    lo_i + c <= alpha_i v + beta_i <= up_i - c,  i = 1..N   (c: clearance, Eq. 10c)

is an interval [L, U] of v (alpha_1 = 0: the first step is a v-independent check), and the
objective is a 1-D convex quadratic with minimiser v*: the solution is clip(v*, L, U). This
closed form is the default solver and the test oracle; any ``qpsolvers`` solver, or OSQP set
up once and updated, can be selected by ``decision.qp_solver``. An infeasible QP (L > U, or
the first-step check fails) is counted and answered with the v minimising the summed squared
constraint violation. ``qp_solver = "opti"`` solves the authors' own NLP of the QP with IPOPT
instead (:class:`mcjax.reference.OptiQP`, ``variant = "reference"``) and keeps IPOPT's last
iterate on an infeasible step, as their implementation does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mcjax.config import Config
from mcjax.dynamics import tracking_model

__all__ = ["Decision", "DecisionRules", "DecisionLayer", "solve_interval_qp"]

VT1, VT2 = 0, 1
AHEAD, BEHIND, BETWEEN = 0, 1, 2  # VT2 branch (``vt2_gap_case`` of the reference runs)


@dataclass(frozen=True)
class DecisionRules:
    """The planner-specific rules of docs/design.md §2.6."""

    gap_fail_speed: float  # VT2 reference when the gap between two SVs is too small
    clamp_negative: bool  # clamp a negative QP speed to 0 (proposed planner only)


@dataclass
class Decision:
    maneuver: int  # 0 = VT1 (lane 1), 1 = VT2 (lane 2)
    v_ref: float
    y_ref: float
    ref: np.ndarray  # f[2] both maneuvers' reference speeds, sentinels included
    cost: np.ndarray  # f[2] J_m (NaN when not evaluated)
    mu: np.ndarray  # f[2] maneuver probabilities
    gap_case: int  # AHEAD / BEHIND / BETWEEN
    qp_infeasible: int  # infeasible QPs at this step
    qp_status: tuple[str, str] = ("", "")  # per maneuver: solver status, "" if not solved


def _min_violation(alpha: np.ndarray, lo: np.ndarray, up: np.ndarray) -> float:
    """argmin_v sum_i max(0, lo_i - a_i v)^2 + max(0, a_i v - up_i)^2 (alpha > 0), exactly:
    the gradient is piecewise linear and increasing, so find its zero between breakpoints."""
    bp = np.concatenate([lo / alpha, up / alpha])
    bp = np.unique(bp[np.isfinite(bp)])

    def grad_hess(v):
        rl = lo - alpha * v
        ru = alpha * v - up
        ml, mu = rl > 0, ru > 0
        g = np.sum(-2 * alpha[ml] * rl[ml]) + np.sum(2 * alpha[mu] * ru[mu])
        h = np.sum(2 * alpha[ml] ** 2) + np.sum(2 * alpha[mu] ** 2)
        return g, h

    if bp.size == 0:
        return 0.0
    grads = np.array([grad_hess(b)[0] for b in bp])
    k = int(np.searchsorted(grads, 0.0))
    if k < bp.size and grads[k] == 0.0:
        return float(bp[k])
    left = bp[k - 1] if k > 0 else bp[0] - 1.0
    right = bp[k] if k < bp.size else bp[-1] + 1.0
    mid = 0.5 * (left + right)
    g, h = grad_hess(mid)
    return float(np.clip(mid - g / h, left, right)) if h > 0 else float(mid)


def solve_interval_qp(alpha, beta, lo, up, v_star) -> tuple[float, bool]:
    """Closed form of the 1-D QP: clip(v*, L, U) and whether it was infeasible.

    alpha, beta, lo, up: f[N]; lo/up may be -inf/+inf (inactive). ``lo``/``up`` already
    include the clearance.
    """
    dep = alpha > 1e-12
    const = ~dep
    infeasible = bool(np.any(beta[const] < lo[const]) or np.any(beta[const] > up[const]))
    a = alpha[dep]
    lo_v = (lo[dep] - beta[dep]) / a
    up_v = (up[dep] - beta[dep]) / a
    big_l = float(np.max(lo_v)) if lo_v.size else -np.inf
    big_u = float(np.min(up_v)) if up_v.size else np.inf
    if big_l > big_u:
        return _min_violation(a, lo[dep] - beta[dep], up[dep] - beta[dep]), True
    return float(np.clip(v_star, big_l, big_u)), infeasible


class DecisionLayer:
    """Algorithm 1 + Eq. 10 + maneuver cost + selection, built once per config."""

    def __init__(self, cfg: Config):
        s, d = cfg.scenario, cfg.decision
        self.cfg = cfg
        self.n = s.horizon
        self.dt = s.dt_s
        self.model = tracking_model(s.dt_s, d.k_lon, d.k_lat, s.horizon)
        self.length = cfg.vehicle.length_m
        self.x_ter = s.x_ter_m
        self.lane_y = (s.lane_center_m(0), s.lane_center_m(1))
        self.margin = d.d_min_m + (0.5 * self.length if d.clearance == "literal" else 0.0)
        self.up_vt1 = s.x_ter_m - d.terminal_margin_m
        self.w = np.asarray(d.weights, float)
        self.objective = d.qp_objective
        self.solver = d.qp_solver
        self.sentinel = d.unavailable_speed_mps
        g1 = self.model.gamma - 1.0
        self._g1 = g1
        self._g1_sq = float(g1 @ g1)
        if d.cost_integral == "sum":
            self._cw = np.ones(self.n + 1)
            self._cw[0] = 0.0  # paper: sum over i = 1..N
        else:
            self._cw = np.full(self.n + 1, self.dt)  # trapezoid over i = 0..N
            self._cw[[0, -1]] = 0.5 * self.dt
        self._osqp = None
        self._opti = None
        if self.solver == "opti":
            from mcjax.planners.reference import OptiQP

            self._opti = OptiQP(cfg, self.margin)

    # ------------------------------------------------------------------ reference-speed QP
    def _v_star(self, s0: np.ndarray) -> float:
        if self.objective == "current":
            return float(s0[1])
        delta = self.model.vel_rows @ s0  # v_i = gamma_i v_ref + delta_i
        return float(-(self._g1 @ delta) / self._g1_sq)

    def solve_ref(self, s0: np.ndarray, lo: np.ndarray, up: np.ndarray
                  ) -> tuple[float, bool, str]:
        """The QP of Eq. 10 for one maneuver; ``lo``/``up`` f[N] position bounds (box edges).

        Returns (v_ref, infeasible, status). Every solver but ``opti`` treats infeasibility
        the same way: the v-independent first step is a check (flagged, not solved), and an
        empty interval of v gets the minimal-violation speed.
        """
        beta = self.model.pos_rows @ s0
        if self._opti is not None:
            return self._opti.solve(self.model.alpha, beta, lo, up, float(s0[1]))
        v, bad = self._solve_ref(s0, beta, lo + self.margin, up - self.margin)
        return v, bad, "infeasible" if bad else "solved"

    def _solve_ref(self, s0, beta, lo_c, up_c) -> tuple[float, bool]:
        v_star = self._v_star(s0)
        if self.solver == "closed_form":
            return solve_interval_qp(self.model.alpha, beta, lo_c, up_c, v_star)
        dep = self.model.alpha > 1e-12
        const_bad = bool(np.any(beta[~dep] < lo_c[~dep]) or np.any(beta[~dep] > up_c[~dep]))
        a, lo_v, up_v = self.model.alpha[dep], lo_c[dep] - beta[dep], up_c[dep] - beta[dep]
        if np.any(lo_v > up_v):  # a row alone is empty: no solver call needed
            return _min_violation(a, lo_v, up_v), True
        if self.solver == "osqp":
            v = self._solve_osqp(a, lo_v, up_v, s0)
        else:
            v = self._solve_qpsolvers(a, lo_v, up_v, s0)
        if v is None:
            return _min_violation(a, lo_v, up_v), True
        return v, const_bad

    def _qp_cost(self, s0):
        """P, q of the QP objective (1/2 P v^2 + q v)."""
        if self.objective == "current":
            return 2.0, -2.0 * float(s0[1])
        delta = self.model.vel_rows @ s0
        return 2.0 * self._g1_sq, 2.0 * float(self._g1 @ delta)

    def _solve_qpsolvers(self, a, lo_v, up_v, s0) -> float | None:
        """lo_v <= a v <= up_v (rows with alpha > 0) with any qpsolvers solver."""
        import qpsolvers

        p, q = self._qp_cost(s0)
        fin_u, fin_l = np.isfinite(up_v), np.isfinite(lo_v)
        g = np.concatenate([a[fin_u], -a[fin_l]]).reshape(-1, 1)
        h = np.concatenate([up_v[fin_u], -lo_v[fin_l]])
        x = qpsolvers.solve_qp(np.array([[p]]), np.array([q]), g if h.size else None,
                               h if h.size else None, solver=self.solver)
        return None if x is None else float(x[0])

    def _solve_osqp(self, a, lo_v, up_v, s0) -> float | None:
        """The same QP with OSQP, set up once per worker and then only updated."""
        import osqp
        import scipy.sparse as sp

        p, q = self._qp_cost(s0)
        if self._osqp is None:  # set up once, then only updated (and warm-started)
            self._osqp = osqp.OSQP()
            self._osqp.setup(sp.csc_matrix([[p]]), np.array([q]),
                             sp.csc_matrix(a.reshape(-1, 1)), lo_v, up_v,
                             verbose=False, eps_abs=1e-10, eps_rel=1e-10, polish=False,
                             max_iter=20000)
        else:
            self._osqp.update(q=np.array([q]), l=lo_v, u=up_v)
        res = self._osqp.solve()
        if res.info.status_val not in (1, 2):  # solved / solved inaccurate
            return None
        return float(res.x[0])

    # ------------------------------------------------------------------ Algorithm 1
    def decide(self, x_ev: np.ndarray, sv_x: np.ndarray, occ: np.ndarray,
               rules: DecisionRules) -> Decision:
        """One decision. x_ev: [x, y, phi, v, a]; sv_x: f[S] SV centres; occ: f[S, N+1, 2]
        occupancy boxes [lo, hi] (row 0 = now)."""
        x, y, phi, v, a = (float(c) for c in x_ev)
        c, s = np.cos(phi), np.sin(phi)
        s0 = np.array([x, v * c, a * c])
        lat0 = np.array([y, v * s, a * s])
        n = self.n
        inf = np.full(n, np.inf)
        ref = np.array([self.sentinel, self.sentinel])
        status = ["", ""]
        infeasible = 0
        before_ter = x + 0.5 * self.length < self.x_ter
        # VT1: stay in lane 1 before the end of the lane (line 1)
        if before_ter:
            ref[VT1], bad, status[VT1] = self.solve_ref(s0, -inf, np.full(n, self.up_vt1))
            infeasible += bad
        # VT2: the gap in lane 2 (lines 4-15), generalised to S SVs sorted by position
        order = np.argsort(-sv_x, kind="stable")
        front, last = order[0], order[-1]
        gap_solve = True
        if sv_x[front] <= x:
            case, lo, up = AHEAD, occ[front, 1:, 1], inf
        elif x <= sv_x[last]:
            case, lo, up = BEHIND, -inf, occ[last, 1:, 0]
        else:
            case = BETWEEN
            k = int(np.flatnonzero(sv_x[order] > x)[-1])  # leader order[k], follower order[k+1]
            lead, foll = order[k], order[k + 1]
            up, lo = occ[lead, 1:, 0], occ[foll, 1:, 1]
            if np.min(up - lo) <= 2.0 * self.margin:
                ref[VT2] = rules.gap_fail_speed
                gap_solve = False
        if gap_solve:
            ref[VT2], bad, status[VT2] = self.solve_ref(s0, lo, up)
            infeasible += bad
            if rules.clamp_negative and ref[VT2] < 0:
                ref[VT2] = 0.0
        if rules.clamp_negative and ref[VT1] < 0 and before_ter:
            ref[VT1] = 0.0
        # Step 3: maneuver cost and selection
        cost = np.full(2, np.nan)
        if before_ter:
            for m in (VT1, VT2):
                cost[m] = self.cost(s0, lat0, ref[m], self.lane_y[m], v * c, y)
            ell = cost ** -0.5
        else:
            ell = np.array([0.0, 1.0])
        mu = ell / ell.sum()
        m_star = int(np.argmax(mu))  # a tie goes to VT1
        if x < sv_x[last]:  # behind every SV: merge behind them (docs/design.md §2.4.4 override)
            m_star, mu = VT2, np.array([0.0, 1.0])
        return Decision(m_star, float(ref[m_star]), self.lane_y[m_star], ref, cost, mu, case,
                        infeasible, (status[VT1], status[VT2]))

    def cost(self, s0, lat0, v_ref, y_ref, v_x, y) -> float:
        """J_m (paper §IV-A step 3): acceleration terms over the horizon + speed/lane terms."""
        ax = self.model.acc_x_rows @ s0 + self.model.acc_x_ref * v_ref
        ay = self.model.acc_y_rows @ lat0 + self.model.acc_y_ref * y_ref
        wx, wy, wv, wl = self.w
        return float(wx * (self._cw @ ax ** 2) + wy * (self._cw @ ay ** 2)
                     + wv * (v_ref - v_x) ** 2 + wl * (y_ref - y) ** 2
                     + self.cfg.decision.cost_eps)

