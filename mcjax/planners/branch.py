"""IA-BMPC baseline: interaction-aware branch MPC (paper §V-B, docs/design.md §2.7).

Per step, for every SV s (state (p, v) at y = lane-2 centre):

1. the EV's constant-velocity prediction p^e_i = x + i T v cos(phi), i = 1..N
   (docs/design.md §2.7.1);
2. three modes m in (opt, keep, slow) with speeds v_opt (safety-aware: the closed-form
   deterministic equivalent of the SV's 1-D QP, clipped to [0, v_r_max]), v_keep = v and
   v_slow = min(v_opt, v_keep)/2, each rolled out by the SV tracking model
   a = -K_SV (v_i - v_r) (docs/design.md §2.7.2);
3. mode probabilities P_m ∝ (D_m + Risk_m^2 + 0.001)^{-1/2} from the speed change D_m and
   the collision risk Risk_m of the mode's trajectory against p^e (docs/design.md §2.7.3);
4. an SV weight w_s ∝ 1/D_s, D_s the EV-SV centre distance (docs/design.md §2.7.4; for two
   SVs exactly w_0 = D_1/(D_0 + D_1)).

Then one NLP (docs/design.md §2.7.5) with B = 3 S branches, each with its own states, inputs
and dual multipliers, all started at the current EV state. Branch (s, m) avoids SV s in mode m
through the exact dual of dist(p, box) >= d_min (:func:`mcjax.planners.nmpc.dual_collision`).
Total cost sum_s w_s sum_m P_{s,m} [q_d sum delta^2 + q_e sum eta^2 + q_v (v_Np - v_nom)^2
+ q_y (y_Np - y_lane2)^2], v_nom = SV 0's current speed.

The formulation as the authors wrote it down collides and crosses the lane-1 end in the
Section V-B scenario (docs/design.md §3.6): its super-ellipse lets the EV pass x = 1000 m at
y = 4, only u_0 is shared so the unlikely branches postpone their escape, nothing keeps a
way out reachable, and its relaxed (exact-penalty) version trades collisions for
feasibility. What mcjax builds instead (the reasons in docs/design.md §3.6, the outcomes on
docs/studies.md, from sweeps/ia_bmpc.toml and sweeps/section5b.toml):

- **the road every metric applies**: y >= :func:`lane_end_floor` (x), a smooth inner corner
  of "x <= x_ter while y < w_lane", on every state of every branch; the super-ellipse is
  ``branch.road = "super_ellipse"``;
- **a branching time**: the first ``branch.shared_steps`` inputs are one plan for every
  branch (not only u_0);
- **a safe fallback kept reachable**: while the EV is in lane 1 (y <= the commit height) and
  can still stop before the lane end, a braking branch shares the first inputs and must
  stay in lane 1 and be able to stop before x_ter: the EV never commits to a lane change it
  could not abort until it does so on purpose;
- **a terminal set invariant beyond the horizon**: past the lane line and ahead of an SV,
  every branch ends at least as fast as the front of that SV's mode box (the mode speed plus
  the margin's rate, ``branch.order_margin``; :func:`order_speed`), so that it is still ahead
  of the next step's box (braking in front of a faster SV is what a 2.5 s horizon cannot
  see); with ``branch.order_reachable``, only the branches whose mode box the EV can stay
  ahead of at full acceleration (:func:`terminal_order`);
- **acceleration margins**: every mode's box grows by ``accel_margin_mps2`` t^2/2 for at
  most ``accel_margin_cap_s``, then at the speed offset reached (:func:`accel_margin`). The
  modes are speed targets; the SVs of this scenario accelerate (SV 0 within
  ``traffic.lead_acc_window_mps2``) and never yield;
- **an explicit relaxation order**, one level per solve of the same NLP, taken only while
  the previous level is infeasible: (0) every keep-out and terminal order hard, the comfort
  bound a >= a_min relaxable down to ``accel_emergency_mps2`` at a small penalty; (1) the
  keep-outs and terminal orders of each SV's less likely modes relaxed with the
  mode-probability-weighted exact penalty ``soft_penalty`` w_s P_sm. Never relaxed while
  anything else is feasible: each SV's most likely mode; never at all: the road, the lane
  end. (2) The rescue, when even level 1 has no solution (the SVs' boxes, grown by the
  margins, leave no gap): the most likely modes' keep-outs at ``rescue_penalty`` per metre,
  the braking branch dropped, so the plan violates the predicted boxes least (without it
  the cycle would walk along the last plan, checked against nothing). If the rescue fails
  too, the shared :class:`mcjax.planners.nmpc.SolveCycle` retries from the
  braking plan and falls back;
- 1^T lambda >= 1 in each dual constraint (the feasible positions are unchanged; it removes
  the degenerate lambda = 0 and makes a slack the penetration depth), the EV's x relative to
  x_0 (variables of O(10 m), not O(1000 m)), and a bounded IPOPT effort per level
  (``branch.max_iter``).

The trace says what was relaxed at every step (``relax_comfort_mps2``,
``relax_keepout_m``, ``relax_branch``, ``relax_weight``, ``relax_level``,
``fallback_branch``; ``fallback`` = "relaxed" / "rescued"). The solver is a Gauss-Newton
SQP with sparse QPs (``branch.solver = "sqp"``, :mod:`mcjax.planners.sqp`), with IPOPT for
the steps it cannot solve (or IPOPT alone): the tree of branches is not the chain fatrop
needs.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from mcjax.config import Config
from mcjax.dynamics import ev_step_casadi
from mcjax.planners.base import Observation, StepPlan
from mcjax.planners.nmpc import (
    NMPCResult,
    SolveCycle,
    VariableLayout,
    brake_plan,
    dual_collision,
    ipopt_options,
    rollout_inputs,
)

__all__ = [
    "MODES",
    "ModePrediction",
    "BranchSolution",
    "BranchNMPC",
    "BranchPlanner",
    "ev_constant_velocity",
    "sv_tracking_affine",
    "safety_speed",
    "mode_probabilities",
    "sv_weights",
    "predict_modes",
    "branch_names",
    "front_max_accel",
    "accel_margin",
    "order_speed",
    "terminal_order",
    "brake_plan",
    "signed_distance_dual",
    "mode_groups",
    "rollout_inputs",
]

MODES = ("opt", "keep", "slow")


# ----------------------------------------------------------------------------- prediction


def ev_constant_velocity(x_ev: np.ndarray, dt: float, n: int) -> np.ndarray:
    """p^e_i = x + i T v cos(phi), i = 1..N (docs/design.md §2.7.1). Returns f[N]."""
    x, phi, v = float(x_ev[0]), float(x_ev[2]), float(x_ev[3])
    return x + dt * np.arange(1, n + 1) * v * np.cos(phi)


def sv_tracking_affine(p: float, v: float, k_sv: float, dt: float,
                       n: int) -> tuple[np.ndarray, np.ndarray]:
    """SV positions of the tracking model a_i = -K_SV (v_i - v_r) (docs/design.md §2.7.2),
    propagated with p+ = p + T v + T^2/2 a, v+ = v + T a, as an affine map of v_r:
    p_i = c_i + b_i v_r, i = 1..N. Returns (c, b), f[N] each; b_i > 0."""
    a = np.array([[1.0, dt - 0.5 * dt * dt * k_sv], [0.0, 1.0 - dt * k_sv]])
    e = np.array([0.5 * dt * dt * k_sv, dt * k_sv])
    s_c, s_b = np.array([p, v], float), np.zeros(2)
    c, b = np.empty(n), np.empty(n)
    for i in range(n):
        s_c, s_b = a @ s_c, a @ s_b + e
        c[i], b[i] = s_c[0], s_b[0]
    return c, b


def safety_speed(c: np.ndarray, b: np.ndarray, p_e: np.ndarray, v: float, length: float,
                 v_max: float) -> float:
    """Closed form of the safety-aware mode's QP (docs/design.md §2.7.2):

        min (v - v_r)^2  s.t.  (p^e_i - p^s_i(v_r))^2 >= l^2, i = 1..N,   p^s_i = c_i + b_i v_r.

    v itself if feasible; otherwise the largest v_r keeping the SV >= l behind the EV at
    every step (the component the reference's IPOPT reaches from v_r = 0), i.e.
    min_i (p^e_i - l - c_i)/b_i. Clipped to [0, v_max]."""
    if np.all((p_e - (c + b * v)) ** 2 >= length * length):
        return float(np.clip(v, 0.0, v_max))
    return float(np.clip(np.min((p_e - length - c) / b), 0.0, v_max))


def mode_probabilities(pos: np.ndarray, p_e: np.ndarray, v_modes: np.ndarray, v: float,
                       length: float, tol: float, v_scale: float, prob_eps: float = 1e-3
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Mode probabilities of one SV (docs/design.md §2.7.3).

    pos: f[M, N] mode trajectories, p_e: f[N], v_modes: f[M]. Risk_m = #{i: |p^s_i - p^e_i|
    < l + tol}/N, D_m = (v_m - v)^2/v_scale^2, l_m = (D_m + Risk_m^2 + eps)^{-1/2},
    P = l/sum(l). Returns (P f[M], Risk f[M])."""
    risk = np.mean(np.abs(pos - p_e[None, :]) < length + tol, axis=1)
    d = (np.asarray(v_modes, float) - v) ** 2 / v_scale ** 2
    lik = (d + risk ** 2 + prob_eps) ** -0.5
    return lik / lik.sum(), risk


def sv_weights(x: float, y: float, sv_x: np.ndarray, sv_y: float) -> np.ndarray:
    """SV weights, the nearer SV weighing more (docs/design.md §2.7.4): w_s ∝ 1/D_s with D_s
    the distance of (x, y) to (p_s, sv_y); for two SVs w_0 = D_1/(D_0 + D_1). An SV at
    distance 0 takes all the weight. Returns f[S], summing to 1."""
    d = np.hypot(x - np.asarray(sv_x, float), y - sv_y)
    if np.any(d <= 0.0):
        w = (d <= 0.0).astype(float)
    else:
        w = 1.0 / d
    return w / w.sum()


class ModePrediction(NamedTuple):
    """docs/design.md §2.7.1-2.7.4 for one step; S SVs, M = 3 modes, N = scenario.horizon."""

    p_ev: np.ndarray  # f[N] EV constant-velocity positions
    v_modes: np.ndarray  # f[S, M] (v_opt, v_keep, v_slow)
    pos: np.ndarray  # f[S, M, N] mode trajectories p^{s,m}_i, i = 1..N
    prob: np.ndarray  # f[S, M]
    risk: np.ndarray  # f[S, M]
    weight: np.ndarray  # f[S]


def predict_modes(cfg: Config, x_ev: np.ndarray, sv_x: np.ndarray,
                  sv_v: np.ndarray) -> ModePrediction:
    """Mode speeds, trajectories, probabilities and SV weights (docs/design.md §2.7.1-2.7.4)."""
    br, sc = cfg.branch, cfg.scenario
    n, dt, length = sc.horizon, sc.dt_s, cfg.vehicle.length_m
    p_e = ev_constant_velocity(x_ev, dt, n)
    s_n = len(sv_x)
    v_modes, pos = np.empty((s_n, 3)), np.empty((s_n, 3, n))
    prob, risk = np.empty((s_n, 3)), np.empty((s_n, 3))
    for s in range(s_n):
        p, v = float(sv_x[s]), float(sv_v[s])
        c, b = sv_tracking_affine(p, v, br.k_sv, dt, n)
        if x_ev[0] <= p:  # EV behind or level: every mode keeps the current speed
            vm = np.array([v, v, v])
        else:
            v_opt = safety_speed(c, b, p_e, v, length, br.v_r_max_mps)
            vm = np.array([v_opt, v, min(0.5 * v_opt, 0.5 * v)])
        v_modes[s] = vm
        pos[s] = c[None, :] + b[None, :] * vm[:, None]
        prob[s], risk[s] = mode_probabilities(pos[s], p_e, vm, v, length, br.risk_tol_m,
                                              br.v_r_max_mps, br.prob_eps)
    w = sv_weights(float(x_ev[0]), float(x_ev[1]), sv_x, sc.lane_center_m(1))
    return ModePrediction(p_e, v_modes, pos, prob, risk, w)


def branch_names(n_svs: int) -> list[str]:
    """Branch b = 3 s + m is named ``sv{s}_{mode}``."""
    return [f"sv{s}_{m}" for s in range(n_svs) for m in MODES]


# ----------------------------------------------------------------------------- branch NMPC


@dataclass
class BranchSolution:
    """Every branch's plan of one solve (or of its fallback). B = 3 S mode branches; the
    lane-1 braking branch (if any) is not among them."""

    x: np.ndarray  # f[B, 5, Np+1] predicted states, column 0 = x_0
    u: np.ndarray  # f[B, 2, Np]; u[:, :, :shared] equal across branches
    boxes: np.ndarray  # f[B, Np, 2] SV-mode boxes [x_lo, x_hi] at steps 1..Np
    cost_weight: np.ndarray  # f[B] w_s P_{s,m}
    report: int  # the branch with the largest w_s P_{s,m}
    hard: np.ndarray  # bool[B]: keep-out never relaxed (each SV's most likely mode)
    slack: np.ndarray  # f[B, Np] keep-out relaxation [m] (0: satisfied)
    accel_slack: np.ndarray  # f[B, Np] comfort relaxation of a >= a_min [m/s^2]
    fallback_x: np.ndarray | None = None  # f[5, Np+1] the lane-1 braking branch, if active
    level: int = 0  # the relaxation level solved (0 all hard, 1 less likely, 2 rescue)
    order: np.ndarray | None = None  # f[B] 1 where the terminal speed order holds
    v_end: np.ndarray | None = None  # f[B] the speed it holds the EV's last state above
    # bool[B]: left out of this step's NLP (``branch.prune_prob``); such a branch shows its
    # SV's most likely mode's plan, with zero slacks
    pruned: np.ndarray | None = None


RELAX_TOL = 1e-6  # a slack above this is a relaxed constraint
# PIQP's iterations per QP of the SQP (``branch.solver = "sqp"``): its QPs take 10-20; one it
# cannot solve in this many goes to IPOPT rather than costing the step hundreds more
SQP_QP_MAX_ITER = 50


def signed_distance_dual(px: np.ndarray, py: np.ndarray, x_lo: np.ndarray, x_hi: np.ndarray,
                         y_lo: float, y_hi: float) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised :func:`mcjax.planners.nmpc.dual_guess` plus the signed distance: the optimal
    multipliers of dist(p, box) (the outward unit normal at the nearest box point, split
    over the rows [x_hi, x_lo, y_hi, y_lo]; inside, the face of least penetration), an
    initial guess for the lambda of :func:`mcjax.planners.nmpc.dual_collision`, and the
    distance (negative penetration depth inside) that sets the slacks' guess.
    Returns (lambda f[..., 4], signed distance f[...])."""
    px, py = np.broadcast_arrays(np.asarray(px, float), np.asarray(py, float))
    dx = np.maximum(px - x_hi, 0.0) - np.maximum(x_lo - px, 0.0)
    dy = np.maximum(py - y_hi, 0.0) - np.maximum(y_lo - py, 0.0)
    dist = np.hypot(dx, dy)
    out = dist > 0
    lam = np.zeros(px.shape + (4,))
    nx, ny = np.where(out, dx / np.where(out, dist, 1.0), 0.0), np.where(
        out, dy / np.where(out, dist, 1.0), 0.0)
    lam[..., 0], lam[..., 1] = np.maximum(nx, 0), np.maximum(-nx, 0)
    lam[..., 2], lam[..., 3] = np.maximum(ny, 0), np.maximum(-ny, 0)
    depth = np.stack([x_hi - px, px - x_lo, y_hi - py, py - y_lo], axis=-1)
    face = np.argmin(depth, axis=-1)
    inside = np.eye(4)[face]
    lam = np.where(out[..., None], lam, inside)
    dist = np.where(out, dist, -np.min(depth, axis=-1))
    return lam, dist


def lane_end_floor(x, cfg: Config, sigmoid=None):
    """The lowest y allowed at x by the end of lane 1 (``branch.road = "lane_end"``): a
    smooth inner corner of {y >= w_lane for x >= x_ter}, from the road's lower edge up to
    w_lane + ``lane_end_clear_m`` (half way ``lane_end_lead_m`` before x_ter). It lies above
    w_lane from x_ter on, and the chord between steps of up to 12 m that cross x_ter stays
    above w_lane there too (the metric's interpolated crossing). numpy or CasADi."""
    br, sc = cfg.branch, cfg.scenario
    lo, top = br.road_y_m[0], sc.lane_width_m + br.lane_end_clear_m
    z = (x - (sc.x_ter_m - br.lane_end_lead_m)) / br.lane_end_scale_m
    sig = sigmoid(z) if sigmoid is not None else 1.0 / (1.0 + np.exp(-z))
    return lo + (top - lo) * sig


def _copy_fallback(dst, src, prev: dict, x: np.ndarray, lx: np.ndarray,
                   lg: np.ndarray) -> None:
    """The braking branch's variables, their multipliers and its rows' multipliers of a
    solution ``prev`` in ``src``'s layout, written into ``dst``'s (x, lx, lg): the part of a
    warm start that merging an SV's modes leaves as it is, whichever way it goes."""
    for n in ("u", "x", "sa"):
        x[dst.layout[(n, "fb")]] = prev["x"][src.layout[(n, "fb")]]
        lx[dst.layout[(n, "fb")]] = prev["lam_x"][src.layout[(n, "fb")]]
    for n in (("rows", "fb"), "fb_stop"):
        lg[dst._rows[n]] = prev["lam_g"][src._rows[n]]


class BranchNMPC(SolveCycle):
    """The branch NMPC (docs/design.md §2.7.5, with the changes of the module docstring) as
    one CasADi NLP (SX, IPOPT), built once per worker and called per step through the shared
    :class:`mcjax.planners.nmpc.SolveCycle`.

    Per mode branch b and step k: the input u_k (one variable for every branch for
    k < ``shared_steps``), X_{k+1} (x relative to the current x_0), the dual multipliers
    lambda_k of its SV-mode box, the keep-out slack sigma_k and the comfort slack of
    a >= a_min. The lane-1 braking branch: inputs after the shared ones, states, comfort
    slacks. :class:`mcjax.planners.nmpc.VariableLayout` names every block.

    Parameters: x_0 f[5], v_nom, the cost weights w_s P_sm f[B], the keep-out penalties f[B],
    the SV-mode boxes f[B, Np, 2] (absolute x) and the fallback switch.
    """

    name = "ia_bmpc"

    def _make_solver(self, warm: bool, max_iter: int | None = None):
        br = self.cfg.branch
        if br.solver == "sqp":  # the SQP first, IPOPT when it fails
            from mcjax.planners.sqp import FirstSuccess

            return FirstSuccess([self.sqp_solver(), self._ipopt(warm, max_iter)],
                                ["sqp", "ipopt"], br.sqp_handover == "last_iterate")
        return self._ipopt(warm, max_iter)

    def sqp_solver(self, max_iter: int | None = None, tol: float | None = None,
                   qp_max_iter: int = SQP_QP_MAX_ITER):
        """The Gauss-Newton SQP of this NLP (:class:`mcjax.planners.sqp.GaussNewtonSQP`):
        ``branch.sqp_iter`` QPs and ``branch.sqp_tol`` unless given; the curvature of the
        rows 1 - ||H^T lambda||^2 >= 0 kept (convex in lambda), a proximal weight
        ``branch.sqp_lam_reg`` on each lambda's step and 1e-6 on every other variable's."""
        from mcjax.planners.sqp import GaussNewtonSQP

        br = self.cfg.branch
        reg = np.full(self._nw, 1e-6)
        for b in range(self.n_branches):
            reg[self.layout[("lam", b)]] = br.sqp_lam_reg
        norm_rows = self._rows_of("keepout")[1::3]  # [distance, norm, sum] per step
        return GaussNewtonSQP(self._nlp, "piqp", max_iter or br.sqp_iter, tol or br.sqp_tol,
                              reg, norm_rows, {"piqp": {"max_iter": qp_max_iter}})

    def _ipopt(self, warm: bool, max_iter: int | None = None):
        from mcjax.planners.codegen import compiled_nlpsol

        br = self.cfg.branch
        cap = min(self.cfg.nmpc.max_iter, br.max_iter)
        opts = ipopt_options(self.cfg, warm, min(max_iter or cap, cap))
        opts["ipopt"]["tol"] = br.tol
        if br.acceptable_tol > 0:
            opts["ipopt"].update({"acceptable_tol": br.acceptable_tol, "acceptable_iter": 1})
        return compiled_nlpsol(self.name, "ipopt", self._nlp, opts, {}, self.cfg.nmpc.codegen)

    def __init__(self, cfg: Config, n_svs: int, n_branches: int | None = None,
                 with_fallback: bool = True):
        """``n_branches`` (default 3 S) and ``with_fallback`` size the NLP: the smaller
        problems that :meth:`solve` hands a step whose modes coincide, or whose braking
        branch is off (``branch.merge_modes``)."""
        import casadi as ca

        self.cfg = cfg
        c, br, sc = cfg.nmpc, cfg.branch, cfg.scenario
        n = self.np_ = c.horizon
        self.n_svs = n_svs
        nb = self.n_branches = 3 * n_svs if n_branches is None else n_branches
        self.with_fallback = with_fallback
        self._fb_keys = ["fb"] if with_fallback else []
        self._variants: dict = {}  # (branches, with_fallback) -> a smaller BranchNMPC
        ks = self.shared = br.shared_steps
        f = ev_step_casadi(sc.dt_s, cfg.vehicle.lf_m, cfg.vehicle.lr_m)
        y_lo, y_hi = cfg.reachability.occupancy_y_m
        self._y_box = (y_lo, y_hi)
        q_d, q_e, q_v, q_y = br.weights
        self.y_target = sc.lane_center_m(1)
        a_min = c.a_bounds_mps2[0]

        lay = VariableLayout()
        shared_u = [lay.add("u_shared", 2) for _ in range(ks)]
        for b in range(nb):
            for k in range(n):
                if k < ks:
                    lay.share(("u", b), shared_u[k])
                else:
                    lay.add(("u", b), 2)
                lay.add(("x", b), 5)
                lay.add(("lam", b), 4)
                lay.add(("sig", b), 1)
                lay.add(("sa", b), 1)
            lay.add(("sigT", b), 1)  # terminal speed-order slack
        for k in range(n if with_fallback else 0):  # the lane-1 braking branch
            if k < ks:
                lay.share(("u", "fb"), shared_u[k])
            else:
                lay.add(("u", "fb"), 2)
            lay.add(("x", "fb"), 5)
            lay.add(("sa", "fb"), 1)
        lay.freeze()
        w = ca.SX.sym("w", lay.size)
        x0 = ca.SX.sym("x0", 5)
        v_nom = ca.SX.sym("v_nom")
        cw = ca.SX.sym("cw", nb)
        pen = ca.SX.sym("pen", nb)
        box = ca.SX.sym("box", 2, nb * n)  # column b*n + k: [x_lo; x_hi] at step k+1
        order = ca.SX.sym("order", nb)  # 1: the EV is in lane 2 ahead of the mode's SV
        v_sv_end = ca.SX.sym("v_sv_end", nb)  # the mode SV's speed at step Np
        fb_on = ca.SX.sym("fb_on")
        x0_rel = ca.vertcat(0, x0[1:])  # the dynamics are invariant to a shift in x

        rows = VariableLayout()
        g, lbg, ubg = [], [], []
        # each row's constraint family (dynamics, keepout, comfort, lane_end, order,
        # fallback_lane1, fallback_stop) and branch: what a trace groups violations by
        self.row_family: list[tuple[str, int | str]] = []

        def row(name, expr, lo, hi, family):
            g.append(expr)
            lbg.append(lo)
            ubg.append(hi)
            rows.add(name, 1)
            self.row_family.append((family, name[1] if isinstance(name, tuple) else name))

        def state_rows(name, xk, sa):
            """Dynamics are added by the caller; here: comfort and the lane end."""
            row(name, xk[4] + sa - a_min, 0.0, ca.inf, "comfort")  # a >= a_min - slack
            if br.road == "lane_end":
                floor = lane_end_floor(xk[0] + x0[0], cfg, lambda z: 1 / (1 + ca.exp(-z)))
                row(name, xk[1] - floor, 0.0, ca.inf, "lane_end")
            else:  # the spec's super-ellipse, its residual scaled to about metres
                xc, yc, rx, ry, pe, level = br.ellipse
                ell = ((xk[0] + x0[0] - xc) / rx) ** int(pe) + ((xk[1] - yc) / ry) ** int(pe)
                row(name, (rx / pe) * (ell - level), 0.0, ca.inf, "lane_end")

        cost = 0
        for b in range(nb):
            us, xs = lay[("u", b)], lay[("x", b)]
            lam, sig, sa = lay[("lam", b)], lay[("sig", b)], lay[("sa", b)]
            prev, jb = x0_rel, 0
            for k in range(n):
                uk, xk = w[us[k]], w[xs[k]]
                for e in ca.vertsplit(xk - f(prev, uk)):
                    row(("rows", b), e, 0.0, 0.0, "dynamics")
                col = b * n + k
                lk = w[lam[k]]
                gd = dual_collision(ca, xk[0], xk[1], lk, box[0, col] - x0[0],
                                    box[1, col] - x0[0], y_lo, y_hi, c.d_min_m)
                row(("rows", b), gd[0] + w[sig[k][0]], 0.0, ca.inf, "keepout")
                row(("rows", b), gd[1], 0.0, ca.inf, "keepout")
                # sum(lambda) >= 1: no degenerate lambda = 0, and the maximum of the dual
                # distance is the signed distance (a slack measures penetration)
                row(("rows", b), ca.sum1(lk) - 1, 0.0, ca.inf, "keepout")
                state_rows(("rows", b), xk, w[sa[k][0]])
                jb += q_d * uk[0] ** 2 + q_e * uk[1] ** 2
                cost += pen[b] * w[sig[k][0]] + br.comfort_penalty * w[sa[k][0]]
                prev = xk
            jb += q_v * (prev[3] - v_nom) ** 2 + q_y * (prev[1] - self.y_target) ** 2
            cost += cw[b] * jb
            # a terminal set invariant beyond the horizon: in lane 2 ahead of the mode's SV
            # (``order[b]`` = 1), the EV ends at least as fast as its box's front
            # (:func:`order_speed`), so that it stays ahead of the next step's box (braking
            # in front of an SV is what the horizon cannot see)
            sig_t = w[lay[("sigT", b)][0][0]]
            row(("term", b), order[b] * (v_sv_end[b] - prev[3]) - sig_t, -ca.inf, 0.0,
                "order")
            cost += pen[b] * sig_t
        if with_fallback:
            us, xs, sa = lay[("u", "fb")], lay[("x", "fb")], lay[("sa", "fb")]
            prev = x0_rel
            y_fb = y_lo - c.d_min_m  # in lane 1, clear of every lane-2 box
            for k in range(n):
                uk, xk = w[us[k]], w[xs[k]]
                for e in ca.vertsplit(xk - f(prev, uk)):
                    row(("rows", "fb"), e, 0.0, 0.0, "dynamics")
                state_rows(("rows", "fb"), xk, w[sa[k][0]])
                row(("rows", "fb"), fb_on * (xk[1] - y_fb), -ca.inf, 0.0,  # stays in lane 1
                    "fallback_lane1")
                cost += 1e-3 * (uk[0] ** 2 + uk[1] ** 2) + br.comfort_penalty * w[sa[k][0]]
                prev = xk
            stop = prev[0] + x0[0] + prev[3] ** 2 / (2 * br.fallback_brake_mps2)
            row("fb_stop", fb_on * (stop - sc.x_ter_m), -ca.inf, 0.0,  # can stop before the end
                "fallback_stop")
        else:
            # what the switched-off braking branch adds on the shared steps (its states there
            # are every branch's, its comfort slack branch 0's), so that only its input cost
            # after them, free of every constraint but the road, is missing
            for k in range(ks):
                uk = w[lay[("u", 0)][k]]
                cost += (1e-3 * (uk[0] ** 2 + uk[1] ** 2)
                         + br.comfort_penalty * w[lay[("sa", 0)][k][0]])
        rows.freeze()
        self._nlp = {"x": w, "p": ca.vertcat(x0, v_nom, cw, pen, ca.vec(box), order, v_sv_end,
                                             fb_on),
                     "f": cost, "g": ca.vertcat(*g)}
        self.layout, self._rows, self._nw = lay, rows, lay.size
        self.lbg, self.ubg = np.array(lbg), np.array(ubg)
        self.solver = self._make_solver(warm=c.warm_start == "shift")
        lbx, ubx = np.full(lay.size, -np.inf), np.full(lay.size, np.inf)
        u_all = lay["u_shared"]
        for key in [("u", b) for b in [*range(nb), *self._fb_keys]]:
            u_all = np.concatenate([u_all, lay[key]])
        lbx[u_all[:, 0]], ubx[u_all[:, 0]] = -c.delta_max_rad, c.delta_max_rad
        x_all = np.concatenate([lay[("x", b)] for b in [*range(nb), *self._fb_keys]])
        lbx[x_all[:, 1]], ubx[x_all[:, 1]] = br.road_y_m
        lbx[x_all[:, 3]], ubx[x_all[:, 3]] = c.v_bounds_mps
        ubx[x_all[:, 4]] = c.a_bounds_mps2[1]
        lbx[x_all[:, 4]] = br.accel_emergency_mps2
        for b in range(nb):
            lbx[lay[("lam", b)]] = 0.0
            lbx[lay[("sig", b)]] = 0.0
            lbx[lay[("sigT", b)]] = 0.0
        sa_all = np.concatenate([lay[("sa", b)] for b in [*range(nb), *self._fb_keys]])
        lbx[sa_all], ubx[sa_all] = 0.0, a_min - br.accel_emergency_mps2
        self.lbx, self.ubx = lbx, ubx
        self._x_rows = x_all[:, 0]

    def _rows_of(self, family: str) -> np.ndarray:
        """The constraint rows of one family (``row_family``), in order."""
        return np.array([i for i, (fam, _) in enumerate(self.row_family) if fam == family])

    # -- the cycle's hooks -----------------------------------------------------------

    def _args(self, x0, prob, level: int = 0) -> dict:
        """Level 0: every keep-out and terminal order hard; level 1: those of each SV's
        less likely modes relaxed (the most likely mode's stay hard); level 2, the rescue
        when even that has no solution: the most likely modes' too, at
        ``branch.rescue_penalty`` per metre (the plan that violates them least, rather than
        a stale plan checked against nothing), the lane-1 braking branch dropped. The road
        and the lane end stay hard at every level."""
        v_nom, boxes, cw, pen, hard, fb_on, order, v_end = prob[:8]
        if level == 2:
            # the most likely modes at rescue_penalty; a merged branch (``_merged_cycle``)
            # brings its members' sum as a ninth entry
            pen = prob[8] if len(prob) > 8 else np.where(hard, self.cfg.branch.rescue_penalty,
                                                         pen)
            fb_on = False
        p = np.concatenate([x0, [v_nom], cw, pen, boxes.reshape(-1), order, v_end,
                            [float(fb_on)]])
        lbx, ubx = self.lbx.copy(), self.ubx.copy()
        rx = self.cfg.branch.road_x_m
        lbx[self._x_rows], ubx[self._x_rows] = rx[0] - x0[0], rx[1] - x0[0]
        for b in range(self.n_branches):
            if level == 0 or (level == 1 and hard[b]):
                ubx[self.layout[("sig", b)]] = 0.0
                ubx[self.layout[("sigT", b)]] = 0.0
        return {"p": p, "lbx": lbx, "ubx": ubx, "lbg": self.lbg, "ubg": self.ubg}

    def _fill(self, x0, u_all: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        """A guess: every branch (and the braking branch) rolled out from x_0 under its
        inputs u_all f[B+1, 2, Np], with the multipliers and slacks that fit its states."""
        w = np.zeros(self._nw)
        y_lo, y_hi = self._y_box
        a_min = self.cfg.nmpc.a_bounds_mps2[0]
        for b, key in enumerate([*range(self.n_branches), *self._fb_keys]):
            xs = rollout_inputs(self.cfg, x0, u_all[b])[:, 1:]
            w[self.layout[("u", key)]] = u_all[b].T
            w[self.layout[("sa", key)]] = np.maximum(a_min - xs[4], 0.0)[:, None]
            if key != "fb":
                lam, dist = signed_distance_dual(xs[0], xs[1], boxes[b, :, 0],
                                                 boxes[b, :, 1], y_lo, y_hi)
                w[self.layout[("lam", key)]] = lam
                w[self.layout[("sig", key)]] = np.maximum(self.cfg.nmpc.d_min_m - dist,
                                                          0.0)[:, None]
            xs[0] -= float(x0[0])
            w[self.layout[("x", key)]] = xs.T
        # the shared inputs were written by every branch in turn: re-roll the others'
        # prefixes from the last writer is unnecessary, they are the same variables
        return w

    def _guess(self, x0, prob) -> np.ndarray:
        u = np.zeros((self.n_branches + 1, 2, self.np_))
        return self._fill(x0, u, prob[1])

    def _braking(self, x0, prob) -> np.ndarray:
        u = np.broadcast_to(brake_plan(self.cfg, x0, self.np_)[0],
                            (self.n_branches + 1, 2, self.np_))
        return self._fill(x0, np.array(u), prob[1])

    def _unpack(self, w: np.ndarray, x0: np.ndarray, x_ref: float):
        """Per-branch absolute states f[B, 5, Np+1], inputs f[B, 2, Np], keep-out and
        comfort slacks f[B, Np], and the braking branch's states f[5, Np+1] (None without
        it)."""
        nb, lay = self.n_branches, self.layout
        u = np.stack([w[lay[("u", b)]].T for b in range(nb)])
        xs = np.stack([w[lay[("x", b)]].T for b in range(nb)])
        xs[:, 0, :] += x_ref
        x0a = np.broadcast_to(np.asarray(x0, float)[None, :, None], (nb, 5, 1))
        sig = np.stack([w[lay[("sig", b)]][:, 0] for b in range(nb)])
        sa = np.stack([w[lay[("sa", b)]][:, 0] for b in range(nb)])
        fb = None
        if self.with_fallback:
            fb = w[lay[("x", "fb")]].T.copy()
            fb[0] += x_ref
            fb = np.concatenate([np.asarray(x0, float)[:, None], fb], axis=1)
        return np.concatenate([x0a, xs], axis=2), u, sig, sa, fb

    def _levels(self, prob) -> int:
        br = self.cfg.branch
        if br.soft_penalty == 0:
            return 1
        return 3 if br.rescue_penalty > 0 else 2

    def _decode(self, x0, prob, sol, st: dict, wall: float, level: int = 0) -> NMPCResult:
        v_nom, boxes, cw, pen, hard, fb_on, order, v_end = prob[:8]
        w = np.asarray(sol["x"]).ravel() if sol is not None else np.full(self._nw, np.nan)
        xb, ub, sig, sa, fb = self._unpack(w, x0, float(x0[0]))
        finite = bool(np.all(np.isfinite(w)))
        ok = sol is not None and bool(st.get("success", False)) and finite
        status = str(st.get("return_status", "")) if finite or sol is None else "nan_iterate"
        report = int(np.argmax(cw))
        res = NMPCResult(ub[report, :, 0].copy(), xb[report], ub[report], ok, status,
                         int(st.get("iter_count", -1)), wall)
        res.finite = finite
        hard = np.asarray(hard, bool) if level < 2 else np.zeros(len(hard), bool)
        res.branches = BranchSolution(xb, ub, boxes, cw, report, hard, sig, sa,
                                      fb if fb_on and level < 2 and fb is not None else None,
                                      level,
                                      np.asarray(order, float), np.asarray(v_end, float))
        if ok and (sig.max() > RELAX_TOL or sa.max() > RELAX_TOL):
            # the problem with every constraint had no solution; "rescued": not even with
            # the less likely modes relaxed
            res.fallback = "rescued" if level == 2 else "relaxed"
        return res

    def _shifted(self, x0, prob, sol: dict) -> dict:
        """A solution shifted by one step (each branch's last step repeated), its x kept
        relative to the x_0 it was computed from (``x_ref``)."""
        fbk = self._fb_keys
        keys = [("u", b) for b in [*range(self.n_branches), *fbk]]
        names = keys + [(n, b) for n in ("x", "lam", "sig", "sa")
                        for b in range(self.n_branches)] + [(n, b) for n in ("x", "sa")
                                                            for b in fbk]
        report = int(np.argmax(prob[2]))
        out = {}
        for k in ("x", "lam_x"):
            v = self.layout.shift(sol[k], names)
            # the shared inputs take the reported branch's (the last write wins)
            idx = self.layout[("u", report)]
            v[idx[:-1]] = sol[k][idx[1:]]
            out[k] = v
        row_names = [("rows", b) for b in [*range(self.n_branches), *fbk]]
        out["lam_g"] = sol["lam_g"].copy()
        for name in row_names:
            blocks = self._rows[name].reshape(self.np_, -1)
            out["lam_g"][blocks[:-1]] = sol["lam_g"][blocks[1:]]
        out["x_ref"] = sol.get("x_ref", float(x0[0]))
        return out

    def _cycle(self, x0, prob):
        """As :meth:`SolveCycle._cycle`, with the stored x re-expressed in this step's
        relative frame before it is used as the warm start."""
        if self._prev is not None:
            prev = self._prev
            w = prev["x"].copy()
            w[self._x_rows] += prev["x_ref"] - float(x0[0])
            self._prev = {**prev, "x": w, "x_ref": float(x0[0])}
        return super()._cycle(x0, prob)

    def _fall_back(self, x0, prob, res: NMPCResult, prev: dict | None) -> NMPCResult:
        nb, bs = self.n_branches, res.branches
        if prev is not None:
            _, u, _, _, _ = self._unpack(prev["x"], x0, prev["x_ref"])  # shifted when stored
            res.fallback = "shift_previous"
            xb = np.array([rollout_inputs(self.cfg, x0, u[b]) for b in range(nb)])
        else:
            ub, xs = brake_plan(self.cfg, x0, self.np_)
            u, xb = np.repeat(ub[None], nb, axis=0), np.repeat(xs[None], nb, axis=0)
            res.fallback = "emergency_brake"
        r = bs.report
        res.u0, res.u_pred, res.x_pred = u[r, :, 0].copy(), u[r], xb[r]
        nan = np.full_like(bs.slack, np.nan)
        res.branches = BranchSolution(xb, u, bs.boxes, bs.cost_weight, r, bs.hard, nan, nan)
        return res

    def solve(self, x0: np.ndarray, v_nom: float, boxes: np.ndarray, prob: np.ndarray,
              weight: np.ndarray, fallback: bool = False, order: np.ndarray | None = None,
              v_end: np.ndarray | None = None) -> tuple[NMPCResult, BranchSolution]:
        """boxes: f[B, Np, 2] SV-mode boxes at steps 1..Np; prob: f[B] P_{s,m} (branch
        b = 3 s + m); weight: f[S] w_s; fallback: keep the lane-1 braking branch; order:
        f[B] 1 where the EV, in lane 2 ahead of the mode's SV, must end at least as fast as
        that SV's speed at step Np, v_end f[B] (default: nowhere)."""
        n, nb = self.np_, self.n_branches
        x0 = np.asarray(x0, float)
        boxes = np.asarray(boxes, float).reshape(nb, n, 2)
        prob = np.asarray(prob, float).reshape(self.n_svs, 3)
        weight = np.asarray(weight, float).reshape(self.n_svs)
        cw = (prob * weight[:, None]).reshape(-1)
        hard = np.zeros((self.n_svs, 3), bool)
        hard[np.arange(self.n_svs), np.argmax(prob, axis=1)] = True  # most likely mode
        most_likely = hard.reshape(-1).copy()
        if self.cfg.branch.keep_hard:
            hard[:, MODES.index("keep")] = True
        br = self.cfg.branch
        if br.soft_penalty == 0:
            hard[:] = True
        pen = br.soft_penalty * cw
        order = np.zeros(nb) if order is None else np.asarray(order, float)
        v_end = np.zeros(nb) if v_end is None else np.asarray(v_end, float)
        hard = hard.reshape(-1)
        full = (float(v_nom), boxes, cw, pen, hard, fallback, order, v_end,
                np.where(hard, br.rescue_penalty, pen))
        pruned = (prob.reshape(-1) < br.prune_prob) & ~most_likely
        group = None
        if br.merge_modes or pruned.any():
            group = mode_groups(boxes, order, v_end, self.n_svs, pruned, br.merge_modes)
        if group is None or (group.max() + 1 == nb and fallback):
            res = self._cycle(x0, full)
        else:
            # a pruned branch shows (and hands the next warm start) its SV's most likely plan
            show = np.where(pruned, group[3 * (np.arange(nb) // 3)
                                          + np.repeat(np.argmax(prob, axis=1), 3)], group)
            res = self._merged_cycle(x0, full, group, show)
        return res, res.branches

    # -- one smaller NLP for the step's distinct branches ------------------------------

    def reset(self) -> None:
        super().reset()
        for v in self._variants.values():
            v.reset()

    def _variant(self, n_branches: int, with_fallback: bool) -> BranchNMPC:
        key = (n_branches, with_fallback)
        if key not in self._variants:  # built once, on the first step that needs it
            self._variants[key] = BranchNMPC(self.cfg, self.n_svs, n_branches, with_fallback)
        return self._variants[key]

    def _merged_cycle(self, x0, prob, group: np.ndarray, show: np.ndarray) -> NMPCResult:
        """The step solved on the NLP of its distinct branches (``branch.merge_modes``):
        the modes of one SV whose boxes, terminal order and its speed coincide are one
        branch with the sum of their cost weights and penalties (hard if any is), and the
        braking branch is left out while it is off. The warm start is carried over in the
        full layout, so the next step may use another NLP; the result is every branch's.
        ``group`` int[B]: each branch's branch in the smaller NLP, -1 if pruned
        (``branch.prune_prob``); ``show``: the one whose plan it shows."""
        v_nom, boxes, cw, pen, hard, fb_on, order, v_end, pen_rescue = prob
        ng = int(group.max()) + 1
        rep = np.array([int(np.flatnonzero(group == j)[0]) for j in range(ng)])
        sub = self._variant(ng, bool(fb_on))
        kept = group >= 0

        def total(v):
            return np.bincount(group[kept], weights=np.asarray(v, float)[kept], minlength=ng)

        sub_prob = (v_nom, boxes[rep], total(cw), total(pen), total(hard) > 0, fb_on,
                    order[rep], v_end[rep], total(pen_rescue))
        sub._prev = None if self._prev is None else self._contract(self._prev, sub, group,
                                                                    rep)
        res = sub._cycle(x0, sub_prob)
        sub_cw, size = total(cw), np.bincount(group[kept], minlength=ng)
        share = np.where(sub_cw[show] > 0, cw / np.where(sub_cw[show] > 0, sub_cw[show], 1),
                         1.0 / size[show]) * kept
        self._prev = None if sub._prev is None else self._expand(sub._prev, sub, show, share)
        bs = res.branches
        r = int(np.argmax(cw))
        zero = np.where(kept[:, None], 1.0, 0.0)
        res.branches = BranchSolution(
            bs.x[show], bs.u[show], boxes, cw, r,
            np.asarray(hard, bool) & bs.hard[show] & kept, bs.slack[show] * zero,
            bs.accel_slack[show] * zero, bs.fallback_x, bs.level,
            None if bs.order is None else np.asarray(order, float),
            None if bs.v_end is None else np.asarray(v_end, float), ~kept)
        res.u0, res.u_pred, res.x_pred = bs.u[show[r], :, 0].copy(), bs.u[show[r]], bs.x[
            show[r]]
        return res

    _BRANCH_VARS = ("u", "x", "lam", "sig", "sa", "sigT")
    _BRANCH_ROWS = ("rows", "term")

    def _contract(self, prev: dict, sub: BranchNMPC, group: np.ndarray,
                  rep: np.ndarray) -> dict:
        """A warm start of this NLP's layout in ``sub``'s: each merged branch the states of
        its first member and the sum of its members' multipliers; the braking branch's as
        it is, if ``sub`` has one."""
        x, lx, lg = np.zeros(sub._nw), np.zeros(sub._nw), np.zeros(len(sub.lbg))
        for j, b in enumerate(rep):
            members = np.flatnonzero(group == j)
            for n in self._BRANCH_VARS:
                x[sub.layout[(n, j)]] = prev["x"][self.layout[(n, b)]]
                lx[sub.layout[(n, j)]] = sum(prev["lam_x"][self.layout[(n, m)]]
                                             for m in members)
            for n in self._BRANCH_ROWS:
                lg[sub._rows[(n, j)]] = sum(prev["lam_g"][self._rows[(n, m)]] for m in members)
        lx[sub.layout["u_shared"]] = prev["lam_x"][self.layout["u_shared"]]
        if sub.with_fallback:
            _copy_fallback(sub, self, prev, x, lx, lg)
        x[sub.layout["u_shared"]] = prev["x"][self.layout["u_shared"]]
        return {"x": x, "lam_x": lx, "lam_g": lg, "x_ref": prev["x_ref"]}

    def _expand(self, prev: dict, sub: BranchNMPC, group: np.ndarray,
                share: np.ndarray) -> dict:
        """``sub``'s warm start in this NLP's layout: every member of a merged branch its
        states and its share (by cost weight) of its multipliers; without a braking branch
        in ``sub``, branch 0's plan in its place, with zero multipliers."""
        x, lx, lg = np.zeros(self._nw), np.zeros(self._nw), np.zeros(len(self.lbg))
        for b, j in enumerate(group):
            for n in self._BRANCH_VARS:
                x[self.layout[(n, b)]] = prev["x"][sub.layout[(n, j)]]
                lx[self.layout[(n, b)]] = share[b] * prev["lam_x"][sub.layout[(n, j)]]
            for n in self._BRANCH_ROWS:
                lg[self._rows[(n, b)]] = share[b] * prev["lam_g"][sub._rows[(n, j)]]
        lx[self.layout["u_shared"]] = prev["lam_x"][sub.layout["u_shared"]]
        if sub.with_fallback:
            _copy_fallback(self, sub, prev, x, lx, lg)
        else:
            for n in ("u", "x", "sa"):
                x[self.layout[(n, "fb")]] = x[self.layout[(n, 0)]]
        x[self.layout["u_shared"]] = prev["x"][sub.layout["u_shared"]]
        return {"x": x, "lam_x": lx, "lam_g": lg, "x_ref": prev["x_ref"]}


def mode_groups(boxes: np.ndarray, order: np.ndarray, v_end: np.ndarray, n_svs: int,
                pruned: np.ndarray | None = None, merge: bool = True) -> np.ndarray:
    """Which branches are one (``branch.merge_modes``): the modes of an SV whose boxes
    f[B, Np, 2], terminal order f[B] and its speed f[B] are equal (an SV the EV is not
    ahead of has three equal modes; the safety-aware mode is the keep mode whenever that is
    already safe). Returns int[B], each branch's group, numbered in order of first
    member; -1 where ``pruned`` (bool[B], ``branch.prune_prob``)."""
    group = np.full(3 * n_svs, -1)
    reps: list[int] = []
    for b in range(3 * n_svs):
        if pruned is not None and pruned[b]:
            continue
        for j, r in enumerate(reps):
            if (merge and r // 3 == b // 3 and order[r] == order[b] and v_end[r] == v_end[b]
                    and np.array_equal(boxes[r], boxes[b])):
                group[b] = j
                break
        else:
            group[b] = len(reps)
            reps.append(b)
    return group


# ----------------------------------------------------------------------------- planner


def accel_margin(cfg: Config, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """How far each mode's box grows beyond the mode's prediction at times t [s]
    (docs/design.md §3.6): the SV out-accelerating its mode by a_m = ``accel_margin_mps2``
    for at most t_c = ``accel_margin_cap_s`` (0: for ever), then holding the speed offset
    a_m t_c:

        m(t) = a_m t^2 / 2 for t <= t_c,   a_m t_c (t - t_c / 2) after,

    and its rate dm/dt = a_m min(t, t_c), the front's speed beyond the mode's.
    Returns (m f[...], dm/dt f[...])."""
    a, tc = cfg.branch.accel_margin_mps2, cfg.branch.accel_margin_cap_s
    t = np.asarray(t, float)
    tt = np.minimum(t, tc) if tc > 0 else t
    return a * tt * (t - 0.5 * tt), a * tt


def order_speed(cfg: Config, sv_v: np.ndarray, v_modes: np.ndarray, n: int) -> np.ndarray:
    """The terminal order's speed per SV and mode (docs/design.md §3.6): the mode SV's
    speed at step n under the tracking model, v_m + (v - v_m)(1 - K_SV T)^n, plus, with
    ``branch.order_margin``, the rate of its box's margin at t = n T (:func:`accel_margin`):
    the speed of the box's front, so that an EV ending at least that fast ahead of it is
    still ahead of the next step's box. sv_v: f[S], v_modes: f[S, M]. Returns f[S, M]."""
    br, dt = cfg.branch, cfg.scenario.dt_s
    v_modes = np.asarray(v_modes, float)
    k_t = (1.0 - br.k_sv * dt) ** n
    v_end = v_modes + (np.asarray(sv_v, float)[:, None] - v_modes) * k_t
    if br.order_margin:
        v_end = v_end + accel_margin(cfg, np.array([n * dt]))[1][0]
    return v_end


def front_max_accel(cfg: Config, x_ev: np.ndarray, n: int) -> np.ndarray:
    """The largest x the EV's centre can reach at steps 1..n of the branch NLP: its
    acceleration ramps from a_0 to a_max over the first step (the jerk is held within a
    step) and stays there, the bound a <= a_max holding at every state. p_x' = v in the
    model (Eq. 1), so the heading does not enter; the speed bound is not applied (an upper
    bound then). Returns f[n]."""
    dt, a_max = cfg.scenario.dt_s, cfg.nmpc.a_bounds_mps2[1]
    v0, a0 = float(x_ev[3]), float(x_ev[4])
    s1 = v0 * dt + a0 * dt * dt / 2 + (a_max - a0) * dt * dt / 6
    v1 = v0 + (a0 + a_max) * dt / 2
    t = dt * np.arange(n)  # time since the end of the first step
    return float(x_ev[0]) + s1 + v1 * t + a_max * t * t / 2


def terminal_order(cfg: Config, x_ev: np.ndarray, sv_x: np.ndarray,
                   boxes: np.ndarray) -> np.ndarray:
    """Where the terminal speed order holds (docs/design.md §3.6): branch (s, m) when the EV
    is past the lane line (y > ``fallback_commit_y_m``) and a length ahead of SV s. With
    ``branch.order_reachable``, only in the branches whose mode box the EV can stay ahead
    of: at every step its farthest reach (:func:`front_max_accel`) is at least d_min past
    the box's front. A mode the EV cannot outrun (the yielding mode keeps the SV exactly a
    length behind the EV's constant-speed prediction, and its box grows by the margins) is
    one it must let pass in lane 1, where ending faster than it runs into the lane end.
    boxes: f[B, N, 2] [x_lo, x_hi]. Returns f[B] (1: the order holds)."""
    br = cfg.branch
    in2 = x_ev[1] > br.fallback_commit_y_m
    ahead = x_ev[0] > np.asarray(sv_x, float) + cfg.vehicle.length_m
    order = np.repeat(ahead & in2, 3)
    if br.order_reachable:
        front = front_max_accel(cfg, x_ev, boxes.shape[1])
        order &= np.all(front[None, :] >= boxes[:, :, 1] + cfg.nmpc.d_min_m, axis=1)
    return order.astype(float)


class BranchPlanner:
    """IA-BMPC (docs/design.md §2.7): mode prediction + the branch NMPC; the target lane is
    always 2."""

    def __init__(self, cfg: Config, n_svs: int):
        self.cfg, self.n_svs = cfg, n_svs
        self.nmpc = BranchNMPC(cfg, n_svs)
        self.names = branch_names(n_svs)
        self.last: BranchSolution | None = None  # every branch of the last step (tests, plots)
        self.last_modes: ModePrediction | None = None

    def reset(self) -> None:
        self.nmpc.reset()
        self.last, self.last_modes = None, None

    def fallback_available(self, x_ev: np.ndarray) -> bool:
        """The lane-1 braking branch is kept while the EV is in lane 1 (below
        ``branch.fallback_commit_y_m``) and could still stop before the lane end after the
        shared steps (at the branch's deceleration)."""
        br, sc = self.cfg.branch, self.cfg.scenario
        if not br.fallback or x_ev[1] > br.fallback_commit_y_m:
            return False
        t = br.shared_steps * sc.dt_s
        v = max(float(x_ev[3]), 0.0)
        stop = x_ev[0] + v * t + v * v / (2 * br.fallback_brake_mps2)
        return bool(stop <= sc.x_ter_m - 1.0)

    def plan(self, obs: Observation) -> StepPlan:
        """The branch planner predicts the SVs itself (no occupancy)."""
        t0 = time.perf_counter()
        x_ev = np.asarray(obs.ev, float)
        sv_x, sv_v = np.asarray(obs.sv_x, float), np.asarray(obs.sv_v, float)
        md = predict_modes(self.cfg, x_ev, sv_x, sv_v)
        n, half = self.nmpc.np_, self.cfg.vehicle.length_m
        centre = md.pos[:, :, :n].reshape(-1, n)  # f[B, Np]
        t = self.cfg.scenario.dt_s * np.arange(1, n + 1)
        margin, _ = accel_margin(self.cfg, t)
        grow = half + margin  # f[Np]
        boxes = np.stack([centre - grow, centre + grow], axis=-1)
        v_nom = float(sv_v[0])
        fb = self.fallback_available(x_ev)
        # the speed the EV must not end below where, past the lane line and ahead of an SV,
        # the terminal order holds
        v_end = order_speed(self.cfg, sv_v, md.v_modes, n)  # f[S, M]
        order = terminal_order(self.cfg, x_ev, sv_x, boxes)
        t_dec = time.perf_counter() - t0
        res, bsol = self.nmpc.solve(x_ev, v_nom, boxes, md.prob.reshape(-1), md.weight, fb,
                                    order, v_end.reshape(-1))
        self.last, self.last_modes = bsol, md
        info: dict = {"maneuver": 1, "v_ref": v_nom, "y_ref": self.nmpc.y_target,
                      "branch": self.names[bsol.report], "fallback_branch": fb}
        info.update(relaxation_info(bsol, self.names))
        for s in range(self.n_svs):
            for j, m in enumerate(MODES):
                info[f"sv{s}_P_{m}"] = float(md.prob[s, j])
            for j, m in enumerate(MODES):
                info[f"sv{s}_v_{m}"] = float(md.v_modes[s, j])
            info[f"sv{s}_w"] = float(md.weight[s])
        return StepPlan(res.u0, res.x_pred, res, t_dec, info)


def relaxation_info(bsol: BranchSolution, names: list[str]) -> dict:
    """The per-step trace columns of what was relaxed and by how much: the comfort bound
    (``relax_comfort_mps2``, the largest slack of a >= a_min over all branches) and the
    keep-outs (``relax_keepout_m``, the largest penetration allowed, ``relax_branch`` the
    branch it belongs to, ``relax_weight`` its w_s P_sm) and the level solved
    (``relax_level``: 0 every constraint, 1 the less likely modes relaxed, 2 the rescue);
    NaN after a fallback."""
    sig, sa = bsol.slack, bsol.accel_slack
    if not np.all(np.isfinite(sig)):
        return {"relax_comfort_mps2": np.nan, "relax_keepout_m": np.nan, "relax_branch": "",
                "relax_weight": np.nan, "relax_level": np.nan}
    b = int(np.argmax(sig.max(axis=1)))
    keep = float(sig[b].max())
    return {"relax_comfort_mps2": float(sa.max()), "relax_keepout_m": keep,
            "relax_branch": names[b] if keep > RELAX_TOL else "",
            "relax_weight": float(bsol.cost_weight[b]) if keep > RELAX_TOL else 0.0,
            "relax_level": float(bsol.level)}
