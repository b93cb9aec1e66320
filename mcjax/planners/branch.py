"""IA-BMPC baseline: interaction-aware branch MPC (paper §V-B, spec §7).

Per step, for every SV s (state (p, v) at y = lane-2 centre):

1. the EV's constant-velocity prediction p^e_i = x + i T v cos(phi), i = 1..N (spec §7.1);
2. three modes m in (opt, keep, slow) with speeds v_opt (safety-aware: the closed-form
   deterministic equivalent of the SV's 1-D QP, clipped to [0, v_r_max]), v_keep = v and
   v_slow = min(v_opt, v_keep)/2, each rolled out by the SV tracking model
   a = -K_SV (v_i - v_r) (spec §7.2);
3. mode probabilities P_m ∝ (D_m + Risk_m^2 + 0.001)^{-1/2} from the speed change D_m and
   the collision risk Risk_m of the mode's trajectory against p^e (spec §7.3);
4. an SV weight w_s ∝ 1/D_s, D_s the EV-SV centre distance (spec §7.4; for two SVs exactly
   w_0 = D_1/(D_0 + D_1)).

Then one NLP (spec §7.5) with B = 3 S branches, each its own X, U, lambda, all started at
the current EV state, with the first input shared (non-anticipativity: one variable u_0).
Branch (s, m) avoids only SV s in mode m, through the exact dual of
dist(p, box) >= d_min (:func:`mcjax.planners.nmpc.dual_collision`); all branches keep to the road
box and outside the super-ellipse that closes lane 1. Total cost
sum_s w_s sum_m P_{s,m} [q_d sum delta^2 + q_e sum eta^2 + q_v (v_Np - v_nom)^2
+ q_y (y_Np - y_lane2)^2], v_nom = SV 0's current speed.

Reliability (measured; numbers in the commit messages). With the spec's hard constraints
and warm starts the NLP fails on a quarter of all steps of the default scenario (two fifths
after 5 s), as the authors reported; NMPC's retry from the braking plan brings that to a
sixth (a quarter after 5 s). Re-solving every failed step from 12 initial guesses found a
feasible point for only 4 of 52: the cause is the formulation, not the solver. Only u_0 is
shared, so the unlikely branches (SV 0 keeping its speed) keep deferring their escape to
later steps while the dominant branch (SV 0 yields) sets u_0. SV 0 in fact accelerates, and
within a few seconds the keep branch's first steps are unavoidable (the EV's position one
step ahead is fixed by its state). The shift-previous fallback then walks along a stale
plan and makes later steps infeasible too (EV driven off the road box). So, by default:

- collision and keep-out constraints are *soft with an exact penalty* (slacks sigma >= 0,
  cost rho sum sigma, rho = ``branch.soft_penalty``). The solution equals the hard problem's
  whenever that is feasible and is the least-violating plan when it is not. Such steps
  report ``fallback = "relaxed"`` and ``slack_max`` > 0; rho = 0 restores the hard spec
  formulation;
- 1^T lambda >= 1 is added to each dual collision constraint. It leaves the feasible set
  of positions unchanged (the optimal multiplier, the unit normal, has 1^T lambda >= 1).
  It removes the degenerate lambda = 0, and it makes max (Hp - h)^T lambda the *signed*
  distance, so that a slack measures penetration (without it any slack >= d_min switches
  the constraint off);
- the EV's x enters relative to the current x_0 (the road x-bounds become per-call
  bounds). The variables are then O(10-100) m instead of O(1000) m, and ``"none"`` cold
  starts from zeros *in this frame* (the EV at x_0);
- the first solve of an episode starts from a zero-input rollout with the multipliers and
  slacks that fit it (:func:`signed_distance_dual`), not from lambda = 0;
- as in NMPC, a failed solve is retried once from the braking plan (cold options) before
  the fallback, and an exception inside CasADi counts as a failed solve;
- the super-ellipse residual is scaled by r_x/p, to about metres near the boundary.

Warm start (``nmpc.warm_start = "shift"``), the iterate/fallback policy
(``nmpc.on_failure``) and the emergency brake are those of :class:`mcjax.planners.nmpc.NMPC`; the
solver is always IPOPT (``nmpc.linear_solver``). The tree of branches is not the chain that
fatrop needs.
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
    RETRY_MAX_ITER,
    NMPCResult,
    brake_plan,
    call_solver,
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
    "ipopt_options",
    "brake_plan",
    "signed_distance_dual",
    "rollout_inputs",
]

MODES = ("opt", "keep", "slow")


# ----------------------------------------------------------------------------- prediction


def ev_constant_velocity(x_ev: np.ndarray, dt: float, n: int) -> np.ndarray:
    """p^e_i = x + i T v cos(phi), i = 1..N (spec §7.1). Returns f[N]."""
    x, phi, v = float(x_ev[0]), float(x_ev[2]), float(x_ev[3])
    return x + dt * np.arange(1, n + 1) * v * np.cos(phi)


def sv_tracking_affine(p: float, v: float, k_sv: float, dt: float,
                       n: int) -> tuple[np.ndarray, np.ndarray]:
    """SV positions of the tracking model a_i = -K_SV (v_i - v_r) (spec §7.2), propagated with
    p+ = p + T v + T^2/2 a, v+ = v + T a, as an affine map of v_r: p_i = c_i + b_i v_r,
    i = 1..N. Returns (c, b), f[N] each; b_i > 0."""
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
    """Closed form of the safety-aware mode's QP (spec §7.2):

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
    """Mode probabilities of one SV (spec §7.3).

    pos: f[M, N] mode trajectories, p_e: f[N], v_modes: f[M]. Risk_m = #{i: |p^s_i - p^e_i|
    < l + tol}/N, D_m = (v_m - v)^2/v_scale^2, l_m = (D_m + Risk_m^2 + eps)^{-1/2},
    P = l/sum(l). Returns (P f[M], Risk f[M])."""
    risk = np.mean(np.abs(pos - p_e[None, :]) < length + tol, axis=1)
    d = (np.asarray(v_modes, float) - v) ** 2 / v_scale ** 2
    lik = (d + risk ** 2 + prob_eps) ** -0.5
    return lik / lik.sum(), risk


def sv_weights(x: float, y: float, sv_x: np.ndarray, sv_y: float) -> np.ndarray:
    """SV weights, the nearer SV weighing more (spec §7.4): w_s ∝ 1/D_s with D_s the distance
    of (x, y) to (p_s, sv_y); for two SVs w_0 = D_1/(D_0 + D_1). An SV at distance 0 takes
    all the weight. Returns f[S], summing to 1."""
    d = np.hypot(x - np.asarray(sv_x, float), y - sv_y)
    if np.any(d <= 0.0):
        w = (d <= 0.0).astype(float)
    else:
        w = 1.0 / d
    return w / w.sum()


class ModePrediction(NamedTuple):
    """Spec §7.1-7.4 for one step; S SVs, M = 3 modes, N = scenario.horizon."""

    p_ev: np.ndarray  # f[N] EV constant-velocity positions
    v_modes: np.ndarray  # f[S, M] (v_opt, v_keep, v_slow)
    pos: np.ndarray  # f[S, M, N] mode trajectories p^{s,m}_i, i = 1..N
    prob: np.ndarray  # f[S, M]
    risk: np.ndarray  # f[S, M]
    weight: np.ndarray  # f[S]


def predict_modes(cfg: Config, x_ev: np.ndarray, sv_x: np.ndarray,
                  sv_v: np.ndarray) -> ModePrediction:
    """Mode speeds, trajectories, probabilities and SV weights (spec §7.1-7.4)."""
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
    """Every branch's plan of one solve (or of its fallback). B = 3 S branches."""

    x: np.ndarray  # f[B, 5, Np+1] predicted states, column 0 = x_0
    u: np.ndarray  # f[B, 2, Np]; u[:, :, 0] equal across branches
    boxes: np.ndarray  # f[B, Np, 2] SV-mode boxes [x_lo, x_hi] at steps 1..Np
    cost_weight: np.ndarray  # f[B] w_s P_{s,m}
    report: int  # the branch with the largest w_s P_{s,m}
    slack: np.ndarray  # f[B, Np, 2] (collision [m], keep-out) slacks; 0 when hard


_NG = 9  # per branch and step: dynamics (5), dual collision (3), super-ellipse (1)
# The default exact-penalty weight [cost units per m] of the collision/keep-out slacks is
# ``branch.soft_penalty`` (0 = hard constraints, the spec's formulation).
RELAX_TOL = 1e-6  # slack above which a step counts as relaxed (hard problem infeasible)


def signed_distance_dual(px: np.ndarray, py: np.ndarray, x_lo: np.ndarray, x_hi: np.ndarray,
                         y_lo: float, y_hi: float) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised :func:`mcjax.planners.nmpc.dual_guess` plus the signed distance: the optimal
    multipliers of dist(p, box) (the outward unit normal at the nearest box point, split
    over the rows [x_hi, x_lo, y_hi, y_lo]; inside, the face of least penetration), an
    initial guess for the lambda of :func:`mcjax.planners.nmpc.dual_collision`, and the distance
    (negative penetration depth inside) that sets the slacks' guess.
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


class BranchNMPC:
    """The branch NMPC of spec §7.5 as one CasADi NLP (SX, IPOPT); build once, call per step.

    Parameters: x_0 f[5], v_nom, P f[B], w f[S] and the SV-mode boxes f[B, Np, 2].
    Decision vector: the shared u_0 f[2], then per branch b and step k the block
    (u_k for k >= 1, X_{k+1} with x relative to x_0, lambda_k[, sigma_k]); ``_w_idx``
    f[B, Np, nv] maps every (branch, step, slot) to its entry (all branches' u_0 slots to
    the shared one).

    ``soft_penalty`` rho > 0 adds slacks sigma >= 0 to the dual-collision distance and to
    the super-ellipse (scaled to about metres by r_x/p) with cost rho sum sigma: an exact
    penalty, so the solution is the hard problem's whenever that is feasible (rho above its
    multipliers) and the least-violating plan when it is not (the module docstring says why
    the hard problem becomes infeasible). rho = 0 is the spec's hard formulation.
    """

    def __init__(self, cfg: Config, n_svs: int, soft_penalty: float | None = None):
        import casadi as ca

        self.cfg = cfg
        c, br = cfg.nmpc, cfg.branch
        n = self.np_ = c.horizon
        self.n_svs = n_svs
        nb = self.n_branches = 3 * n_svs
        if soft_penalty is None:
            soft_penalty = br.soft_penalty
        self.soft_penalty = soft_penalty
        soft = soft_penalty > 0
        nv = self._nv = 13 if soft else 11
        dt, veh = cfg.scenario.dt_s, cfg.vehicle
        f = ev_step_casadi(dt, veh.lf_m, veh.lr_m)
        y_lo, y_hi = cfg.reachability.occupancy_y_m
        self._y_box = (y_lo, y_hi)
        xc, yc, rx, ry, pe, level = br.ellipse
        self._ell_scale = rx / pe  # keep-out residual in about metres near the boundary
        q_d, q_e, q_v, q_y = br.weights
        self.y_target = cfg.scenario.lane_center_m(1)

        x0 = ca.SX.sym("x0", 5)
        v_nom = ca.SX.sym("v_nom")
        prob = ca.SX.sym("P", nb)
        wsv = ca.SX.sym("w", n_svs)
        box = ca.SX.sym("box", 2, nb * n)  # column b*n + k: [x_lo; x_hi] at step k+1
        u0 = ca.SX.sym("u0", 2)
        # relative frame: X[0] = x - x0[0]; the dynamics are invariant to an x shift
        x0_rel = ca.vertcat(0, x0[1:])
        even = float(pe).is_integer() and int(pe) % 2 == 0

        def epow(z):  # |z|^p, a polynomial for even integer p
            return z ** int(pe) if even else ca.fabs(z) ** pe

        w_parts, g, cost = [u0], [], 0
        lbx, ubx = [-c.delta_max_rad, -np.inf], [c.delta_max_rad, np.inf]
        lbg, ubg = [], []
        w_idx = np.zeros((nb, n, nv), dtype=np.int64)
        w_idx[:, 0, 0:2] = [0, 1]
        nw = 2
        x_lo_b = [-np.inf, br.road_y_m[0], -np.inf, c.v_bounds_mps[0], c.a_bounds_mps2[0]]
        x_hi_b = [np.inf, br.road_y_m[1], np.inf, c.v_bounds_mps[1], c.a_bounds_mps2[1]]
        x_rows = []  # indices of X[0] (relative x), for the per-call road x-bounds
        for b in range(nb):
            s = b // 3
            prev = x0_rel
            j_b = 0
            for k in range(n):
                if k == 0:
                    uk = u0
                else:
                    uk = ca.SX.sym(f"u{b}_{k}", 2)
                    w_parts.append(uk)
                    w_idx[b, k, 0:2] = [nw, nw + 1]
                    nw += 2
                    lbx += [-c.delta_max_rad, -np.inf]
                    ubx += [c.delta_max_rad, np.inf]
                xk = ca.SX.sym(f"x{b}_{k}", 5)
                lk = ca.SX.sym(f"l{b}_{k}", 4)
                w_parts += [xk, lk]
                lbx += x_lo_b + [0.0] * 4
                ubx += x_hi_b + [np.inf] * 4
                if soft:
                    sk = ca.SX.sym(f"s{b}_{k}", 2)  # (collision, keep-out) slacks
                    w_parts.append(sk)
                    lbx += [0.0, 0.0]
                    ubx += [np.inf, np.inf]
                    cost += soft_penalty * (sk[0] + sk[1])
                    sig_c, sig_e = sk[0], sk[1]
                else:
                    sig_c = sig_e = 0
                w_idx[b, k, 2:nv] = np.arange(nw, nw + nv - 2)
                x_rows.append(nw)
                nw += nv - 2
                g.append(xk - f(prev, uk))  # Eq. 2 (RK4), per branch
                lbg += [0.0] * 5
                ubg += [0.0] * 5
                col = b * n + k
                gd = dual_collision(ca, xk[0], xk[1], lk, box[0, col] - x0[0],
                                    box[1, col] - x0[0], y_lo, y_hi, c.d_min_m)
                # sum(lambda) >= 1 excludes the degenerate lambda = 0 and makes the maximum
                # of the dual distance the signed distance (module docstring)
                g += [gd[0] + sig_c, gd[1], ca.sum1(lk) - 1]
                lbg += [0.0, 0.0, 0.0]
                ubg += [ca.inf, ca.inf, ca.inf]
                # super-ellipse keep-out closing lane 1 (spec §7.5)
                ell = epow((xk[0] + x0[0] - xc) / rx) + epow((xk[1] - yc) / ry) - level
                g.append(self._ell_scale * ell + sig_e)
                lbg.append(0.0)
                ubg.append(ca.inf)
                j_b += q_d * uk[0] ** 2 + q_e * uk[1] ** 2
                prev = xk
            j_b += q_v * (prev[3] - v_nom) ** 2 + q_y * (prev[1] - self.y_target) ** 2
            cost += wsv[s] * prob[b] * j_b
        w = ca.vertcat(*w_parts)
        p = ca.vertcat(x0, v_nom, prob, wsv, ca.vec(box))
        nlp = {"x": w, "p": p, "f": cost, "g": ca.vertcat(*g)}
        # always IPOPT: the branches share u_0, so the NLP is a tree, not fatrop's chain
        self._nlp = nlp
        self.solver = ca.nlpsol("ia_bmpc", "ipopt", nlp,
                                ipopt_options(cfg, c.warm_start == "shift"))
        self._cold_solver = None  # built on the first retry (cold options, bounded effort)
        self.nw = nw
        self._w_idx = w_idx
        self._x_rows = np.array(x_rows)
        self.lbx, self.ubx = np.array(lbx), np.array(ubx)
        self.lbg, self.ubg = np.array(lbg), np.array(ubg)
        self._prev: dict | None = None  # shifted previous solution (warm start, fallback)

    def reset(self) -> None:
        """Forget the previous solution (a new episode)."""
        self._prev = None

    # -- layout helpers ----------------------------------------------------------------

    def _expand(self, w: np.ndarray) -> np.ndarray:
        """Decision vector -> f[B, Np, nv] blocks (u_k, X_{k+1}, lambda_k[, sigma_k])."""
        return w[self._w_idx]

    def _contract(self, e: np.ndarray, report: int) -> np.ndarray:
        """Blocks f[B, Np, nv] -> decision vector; the shared u_0 is taken from ``report``."""
        w = np.empty(self.nw)
        w[self._w_idx.reshape(-1)] = e.reshape(-1)
        w[self._w_idx[report, 0, 0:2]] = e[report, 0, 0:2]
        return w

    def _shift(self, prev: dict) -> dict:
        """Shift a stored solution by one step (last step repeated); x stays relative to
        the x_0 it was computed from, ``x_ref`` records it."""

        def sh(a):
            return np.concatenate([a[:, 1:], a[:, -1:]], axis=1)

        r = prev["report"]
        return {"w": self._contract(sh(self._expand(prev["w"])), r),
                "lam_x": self._contract(sh(self._expand(prev["lam_x"])), r),
                "lam_g": sh(prev["lam_g"].reshape(self.n_branches, self.np_, _NG)).ravel(),
                "x_ref": prev["x_ref"], "report": r}

    def _unpack(self, w: np.ndarray, x0: np.ndarray, x_ref: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per-branch absolute states f[B, 5, Np+1], inputs f[B, 2, Np] and slacks
        f[B, Np, 2] (zeros for the hard formulation)."""
        e = self._expand(w)
        u = np.transpose(e[:, :, 0:2], (0, 2, 1))
        xs = np.transpose(e[:, :, 2:7], (0, 2, 1)).copy()
        xs[:, 0, :] += x_ref
        x0a = np.broadcast_to(np.asarray(x0, float)[None, :, None], (self.n_branches, 5, 1))
        sig = e[:, :, 11:13] if self._nv == 13 else np.zeros(e.shape[:2] + (2,))
        return np.concatenate([x0a, xs], axis=2), u, sig

    def _guess_blocks(self, x0: np.ndarray, u: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        """Blocks of the initial guess ``u`` f[B, 2, Np] rolled out from x_0, with the dual
        multipliers and slacks that fit those states and this step's boxes."""
        nb, n = self.n_branches, self.np_
        e = np.zeros((nb, n, self._nv))
        y_lo, y_hi = self._y_box
        for b in range(nb):
            xs = rollout_inputs(self.cfg, x0, u[b])[:, 1:]
            lam, dist = signed_distance_dual(xs[0], xs[1], boxes[b, :, 0], boxes[b, :, 1],
                                             y_lo, y_hi)
            xs[0] -= float(x0[0])
            e[b, :, 0:2], e[b, :, 2:7], e[b, :, 7:11] = u[b].T, xs.T, lam
            if self._nv == 13:
                e[b, :, 11] = np.maximum(self.cfg.nmpc.d_min_m - dist, 0.0)
        return e

    def _initial_guess(self, x0: np.ndarray, boxes: np.ndarray):
        """(w, lam_x, lam_g) as :class:`mcjax.planners.nmpc.NMPC`: zeros (``"none"``), else the
        shifted previous solution, else a zero-input rollout in every branch (with the
        multipliers of its distances to the boxes, where NMPC uses zeros)."""
        c = self.cfg.nmpc
        if c.warm_start == "none":
            return np.zeros(self.nw), None, None
        if self._prev is None:
            u = np.zeros((self.n_branches, 2, self.np_))
            return self._contract(self._guess_blocks(x0, u, boxes), 0), None, None
        prev = self._prev
        w = prev["w"].copy()
        # re-express the shifted x in this step's relative frame
        w[self._x_rows] += prev["x_ref"] - float(x0[0])
        return w, prev["lam_x"], prev["lam_g"]

    # -- solve -------------------------------------------------------------------------

    def solve(self, x0: np.ndarray, v_nom: float, boxes: np.ndarray, prob: np.ndarray,
              weight: np.ndarray) -> tuple[NMPCResult, BranchSolution]:
        """boxes: f[B, Np, 2] SV-mode boxes at steps 1..Np; prob: f[B] P_{s,m} (branch
        b = 3 s + m); weight: f[S] w_s."""
        n, nb = self.np_, self.n_branches
        x0 = np.asarray(x0, float)
        boxes = np.asarray(boxes, float).reshape(nb, n, 2)
        prob = np.asarray(prob, float).reshape(nb)
        weight = np.asarray(weight, float).reshape(self.n_svs)
        cw = prob * np.repeat(weight, 3)
        report = int(np.argmax(cw))
        p = np.concatenate([x0, [v_nom], prob, weight, boxes.reshape(-1)])
        lbx, ubx = self.lbx.copy(), self.ubx.copy()
        rx = self.cfg.branch.road_x_m
        lbx[self._x_rows], ubx[self._x_rows] = rx[0] - x0[0], rx[1] - x0[0]
        w0, lam_x0, lam_g0 = self._initial_guess(x0, boxes)
        args = {"x0": w0, "p": p, "lbx": lbx, "ubx": ubx, "lbg": self.lbg, "ubg": self.ubg}
        if lam_x0 is not None:
            args["lam_x0"], args["lam_g0"] = lam_x0, lam_g0
        sol, st, wall = self._call(args, self.solver)
        retry = self.cfg.nmpc.on_failure == "shift_previous"
        if not self._ok(sol, st) and retry:
            # as NMPC: once more from the braking plan, cold options, bounded effort
            u_brake = np.broadcast_to(brake_plan(self.cfg, x0, n)[0], (nb, 2, n))
            args = {k: v for k, v in args.items() if not k.startswith("lam")}
            args["x0"] = self._contract(self._guess_blocks(x0, u_brake, boxes), 0)
            if self._cold_solver is None:
                import casadi as ca

                self._cold_solver = ca.nlpsol("ia_bmpc_cold", "ipopt", self._nlp, ipopt_options(
                    self.cfg, False, min(self.cfg.nmpc.max_iter, RETRY_MAX_ITER)))
            sol2, st2, wall2 = self._call(args, self._cold_solver)
            st2 = {**st2, "iter_count": max(int(st.get("iter_count", 0)), 0)
                   + int(st2.get("iter_count", 0))}
            if self._ok(sol2, st2):
                st2["return_status"] = f"{st2.get('return_status', '')} (retry from the " \
                                       "braking plan)"
            sol, st, wall = sol2, st2, wall + wall2
        w = np.asarray(sol["x"]).ravel() if sol is not None else np.full(self.nw, np.nan)
        xb, ub, sig = self._unpack(w, x0, float(x0[0]))
        finite = bool(np.all(np.isfinite(w)))
        ok = self._ok(sol, st)
        status = str(st.get("return_status", "")) if finite or sol is None else "nan_iterate"
        res = NMPCResult(ub[report, :, 0].copy(), xb[report], ub[report], ok, status,
                         int(st.get("iter_count", -1)), wall)
        bsol = BranchSolution(xb, ub, boxes, cw, report, sig)
        if ok and float(np.max(sig)) > RELAX_TOL:
            res.fallback = "relaxed"  # the hard problem had no solution
        if ok or (finite and not retry):  # "use_iterate": the last iterate when finite
            self._prev = self._shift({"w": w, "lam_x": np.asarray(sol["lam_x"]).ravel(),
                                      "lam_g": np.asarray(sol["lam_g"]).ravel(),
                                      "x_ref": float(x0[0]), "report": report})
            return res, bsol
        return self._fallback(res, bsol, x0)

    @staticmethod
    def _call(args: dict, solver):
        return call_solver(solver, args)

    @staticmethod
    def _ok(sol, st: dict) -> bool:
        return (sol is not None and bool(st.get("success", False))
                and bool(np.all(np.isfinite(np.asarray(sol["x"])))))

    def _fallback(self, res: NMPCResult, bsol: BranchSolution, x0: np.ndarray
                  ) -> tuple[NMPCResult, BranchSolution]:
        """A failed solve (as :meth:`mcjax.planners.nmpc.NMPC._fallback`): every branch's previous
        plan shifted by one step and re-integrated from x_0, else the emergency brake (the
        EV stops, it does not reverse)."""
        nb = self.n_branches
        prev = self._prev
        if prev is not None:
            _, u, _ = self._unpack(prev["w"], x0, prev["x_ref"])  # shifted when stored
            res.fallback = "shift_previous"
            self._prev = self._shift(prev)  # consecutive failures walk along the old plan
            xb = np.array([rollout_inputs(self.cfg, x0, u[b]) for b in range(nb)])
        else:
            ub, xs = brake_plan(self.cfg, x0, self.np_)
            u, xb = np.repeat(ub[None], nb, axis=0), np.repeat(xs[None], nb, axis=0)
            res.fallback = "emergency_brake"
        r = bsol.report
        res.u0, res.u_pred, res.x_pred = u[r, :, 0].copy(), u[r], xb[r]
        return res, BranchSolution(xb, u, bsol.boxes, bsol.cost_weight, r,
                                   np.full_like(bsol.slack, np.nan))


# ----------------------------------------------------------------------------- planner


class BranchPlanner:
    """IA-BMPC (spec §7): mode prediction + the branch NMPC; the target lane is always 2."""

    def __init__(self, cfg: Config, n_svs: int):
        self.cfg, self.n_svs = cfg, n_svs
        self.nmpc = BranchNMPC(cfg, n_svs)
        self.names = branch_names(n_svs)
        self.last: BranchSolution | None = None  # every branch of the last step (tests, plots)
        self.last_modes: ModePrediction | None = None

    def reset(self) -> None:
        self.nmpc.reset()
        self.last, self.last_modes = None, None

    def plan(self, obs: Observation) -> StepPlan:
        """The branch planner predicts the SVs itself (no occupancy)."""
        t0 = time.perf_counter()
        x_ev = np.asarray(obs.ev, float)
        sv_x, sv_v = np.asarray(obs.sv_x, float), np.asarray(obs.sv_v, float)
        md = predict_modes(self.cfg, x_ev, sv_x, sv_v)
        n, half = self.nmpc.np_, self.cfg.vehicle.length_m
        centre = md.pos[:, :, :n].reshape(-1, n)  # f[B, Np]
        boxes = np.stack([centre - half, centre + half], axis=-1)
        v_nom = float(sv_v[0])
        t_dec = time.perf_counter() - t0
        res, bsol = self.nmpc.solve(x_ev, v_nom, boxes, md.prob.reshape(-1), md.weight)
        self.last, self.last_modes = bsol, md
        info: dict = {"maneuver": 1, "v_ref": v_nom, "y_ref": self.nmpc.y_target,
                      "branch": self.names[bsol.report],
                      "slack_max": float(np.max(bsol.slack))}
        for s in range(self.n_svs):
            for j, m in enumerate(MODES):
                info[f"sv{s}_P_{m}"] = float(md.prob[s, j])
            for j, m in enumerate(MODES):
                info[f"sv{s}_v_{m}"] = float(md.v_modes[s, j])
            info[f"sv{s}_w"] = float(md.weight[s])
        return StepPlan(res.u0, res.x_pred, res, t_dec, info)
