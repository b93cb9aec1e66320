"""A Gauss-Newton SQP with a sparse QP solver, called like a CasADi nlpsol object, and the
ladder that hands a step it cannot solve to IPOPT (docs/design.md §3.6,
``branch.solver = "sqp"``).

For the NLP min f(w; p) s.t. lbg <= g(w; p) <= ubg, lbx <= w <= ubx, each iteration solves the
QP in the step d

    min 1/2 d^T (H_f + H_c + diag(eps)) d + grad f^T d
    s.t. lbg - g <= J_g d <= ubg - g,   lbx - w <= d <= ubx - w,

with H_f the Hessian of the objective, H_c the curvature of the rows the caller names as
concave (g_i >= lb_i with g_i concave, their multipliers mu_i <= 0, so mu_i Hess g_i is
positive semidefinite) and every other constraint's curvature left out (Gauss-Newton): the
QP is convex whatever the multipliers and needs no inertia correction. The full step is
taken, with no line search: the solver starts from the previous plan shifted, where the
step is small. It stops as soon as the NLP's constraints hold to ``tol`` at the new
iterate (the plan is feasible; its optimality is what the QP steps reached: after a QP
step the stationarity error is of the order of the step times the multipliers, so it is
small where the constraints' linearisation was already nearly exact), after at most
``max_iter`` QPs. A call succeeds only then: a QP that is infeasible or that the QP solver
gives up on, or an iterate still violating the constraints after ``max_iter`` QPs, is a
failed call.
"""

from __future__ import annotations

import time

import numpy as np

__all__ = ["GaussNewtonSQP", "FirstSuccess"]


class GaussNewtonSQP:
    """``solver(x0=, p=, lbx=, ubx=, lbg=, ubg=, lam_x0=, lam_g0=)`` -> {"x", "f", "g",
    "lam_x", "lam_g"} and ``solver.stats()`` -> {"success", "return_status",
    "iter_count", "t_wall_linearise", "constraint_violation"}, as an nlpsol object.

    nlp: {"x": w SX[n], "p": SX, "f": SX, "g": SX[m]}; qpsol: a CasADi conic plugin for
    sparse convex QPs (piqp); reg: eps f[n] (or one for all), added to the diagonal;
    concave_rows: the rows whose curvature the QP keeps."""

    def __init__(self, nlp: dict, qpsol: str = "piqp", max_iter: int = 1, tol: float = 1e-6,
                 reg=1e-6, concave_rows=(), qp_options: dict | None = None):
        import casadi as ca

        w, p, f, g = nlp["x"], nlp["p"], nlp["f"], nlp["g"]
        self.nw, self.ng = int(w.numel()), int(g.numel())
        self._concave = np.asarray(concave_rows, int)
        mu = ca.SX.sym("mu", len(self._concave))
        # the curvature of the concave rows g_i >= lb_i, with multipliers mu_i <= 0: PSD
        curv = ca.dot(mu, g[self._concave.tolist()]) if len(self._concave) else 0
        reg = np.broadcast_to(np.asarray(reg, float), (self.nw,))
        hess = ca.hessian(f + curv, w)[0] + ca.diag(ca.DM(reg))
        jac = ca.jacobian(g, w)
        self._lin = ca.Function("linearise", [w, p, mu], [f, ca.gradient(f, w), g, jac, hess])
        self._fg = ca.Function("fg", [w, p], [f, g])
        self._qp = ca.conic("sqp_qp", qpsol, {"h": hess.sparsity(), "a": jac.sparsity()},
                            {"error_on_fail": False, **(qp_options or {})})
        self.max_iter, self.tol = int(max_iter), float(tol)
        self._stats: dict = {}

    def stats(self) -> dict:
        return self._stats

    def __call__(self, *, x0, p, lbx, ubx, lbg, ubg, lam_x0=None, lam_g0=None) -> dict:
        lbx, ubx = np.asarray(lbx, float).ravel(), np.asarray(ubx, float).ravel()
        lbg, ubg = np.asarray(lbg, float).ravel(), np.asarray(ubg, float).ravel()
        w = np.clip(np.asarray(x0, float).ravel(), lbx, ubx)
        lam_x = np.zeros(self.nw) if lam_x0 is None else np.asarray(lam_x0, float).ravel()
        lam_g = np.zeros(self.ng) if lam_g0 is None else np.asarray(lam_g0, float).ravel()
        ok, status, it, t_lin, viol = False, "Iteration_Cap_Reached", 0, 0.0, np.inf
        f_new, g_new = None, None
        while it < self.max_iter:
            it += 1
            t0 = time.perf_counter()
            _, grad, g, jac, hess = self._lin(w, p, np.minimum(lam_g[self._concave], 0.0))
            t_lin += time.perf_counter() - t0
            g = np.asarray(g).ravel()
            r = self._qp(h=hess, g=grad, a=jac, lbx=lbx - w, ubx=ubx - w, lba=lbg - g,
                         uba=ubg - g, x0=np.zeros(self.nw), lam_x0=lam_x, lam_a0=lam_g)
            st = self._qp.stats()
            d = np.asarray(r["x"]).ravel()
            if not st.get("success", False) or not np.all(np.isfinite(d)):
                status = f"QP_Failed: {st.get('return_status', '')}"
                break
            w = w + d
            lam_x, lam_g = np.asarray(r["lam_x"]).ravel(), np.asarray(r["lam_a"]).ravel()
            t0 = time.perf_counter()
            f_new, g_new = self._fg(w, p)
            t_lin += time.perf_counter() - t0
            g_new = np.asarray(g_new).ravel()
            viol = float(max(np.max(lbg - g_new, initial=0.0), np.max(g_new - ubg, initial=0.0)))
            if viol <= self.tol:
                ok, status = True, "Solve_Succeeded"
                break
        if f_new is None:  # no step taken
            f_new, g_new = self._fg(w, p)
        self._stats = {"success": ok, "return_status": status, "iter_count": it,
                       "t_wall_linearise": t_lin, "constraint_violation": viol}
        return {"x": w, "f": float(f_new), "g": np.asarray(g_new).ravel(), "lam_x": lam_x,
                "lam_g": lam_g}


class FirstSuccess:
    """Solvers tried in order, the first success answering: ``solvers`` nlpsol-like
    objects (``names`` label them). Each starts from the arguments' start or, with
    ``from_last``, from the point and multipliers the previous one stopped at (when
    finite). ``stats()`` is the answering solver's, with ``solver`` its name, the
    iterations of every call made (``iter_count``, and per solver ``iter_<name>``), each
    call's time and status (``t_wall_<name>``, ``status_<name>``)."""

    def __init__(self, solvers: list, names: list[str], from_last: bool = False):
        self.solvers, self.names, self.from_last = solvers, names, from_last
        self._stats: dict = {}

    def stats(self) -> dict:
        return self._stats

    def __call__(self, **args) -> dict:
        total, extra = 0, {}
        for solver, name in zip(self.solvers, self.names, strict=True):
            t0 = time.perf_counter()
            sol = solver(**args)
            st = dict(solver.stats())
            it = int(st.get("iter_count", 0) or 0)
            total += it
            extra[f"iter_{name}"], extra[f"t_wall_{name}"] = it, time.perf_counter() - t0
            extra[f"status_{name}"] = st.get("return_status", "")
            if st.get("success", False):
                break
            if self.from_last and all(np.all(np.isfinite(np.asarray(sol[k])))
                                      for k in ("x", "lam_x", "lam_g")):
                args = {**args, "x0": sol["x"], "lam_x0": sol["lam_x"], "lam_g0": sol["lam_g"]}
        self._stats = {**st, **extra, "iter_count": total, "solver": name}
        return sol
