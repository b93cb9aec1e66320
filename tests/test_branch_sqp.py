"""IA-BMPC with ``branch.solver = "sqp"`` (mcjax.planners.sqp; docs/design.md §3.6): the
Gauss-Newton SQP against closed forms and against IPOPT's optimum of the same branch NLP,
the hand-over to IPOPT, and the switch's validation."""

import math

import numpy as np
import pytest

import mcjax.planners.nmpc as nmpc_mod
from mcjax.config import Config, ConfigError
from mcjax.dynamics import ev_step
from mcjax.planners import Observation
from mcjax.planners.branch import BranchPlanner
from mcjax.planners.sqp import FirstSuccess, GaussNewtonSQP
from mcjax.traffic.phase import episode_slice, traffic_batch

VB_X0 = [815.0, 772.5]  # Section V-B: SV0 starts at 815 m


def _obs(x, sv_x, sv_v, k=0):
    """What the episode loop hands a planner at step k (SVs at the lane-2 centre)."""
    sv_x = np.asarray(sv_x, float)
    return Observation(k, np.asarray(x, float), sv_x, np.asarray(sv_v, float),
                       np.full(sv_x.shape, 6.0), None)


def _disc_nlp():
    """min (x - 2)^2 + (y - 1)^2 s.t. 1 - x^2 - y^2 >= 0 (row 0, concave) and x - y <= 5
    (row 1, linear): the minimiser is (2, 1)/sqrt(5), the projection onto the disc."""
    import casadi as ca

    w = ca.SX.sym("w", 2)
    p = ca.SX.sym("p", 0)
    return {"x": w, "p": p, "f": (w[0] - 2) ** 2 + (w[1] - 1) ** 2,
            "g": ca.vertcat(1 - w[0] ** 2 - w[1] ** 2, w[0] - w[1])}


def _disc_args(x0):
    return {"x0": np.asarray(x0, float), "p": np.zeros(0), "lbx": np.full(2, -10.0),
            "ubx": np.full(2, 10.0), "lbg": np.array([0.0, -np.inf]),
            "ubg": np.array([np.inf, 5.0])}


def test_sqp_reaches_the_projection_onto_the_disc():
    """With the disc row's curvature (its multiplier <= 0 makes it convex in the QP) the SQP
    is Newton's method on the KKT conditions: from outside the disc it reaches the
    closed-form minimiser to its tolerance, with the multiplier of the closed form,
    lambda = -(|c| - 1) / 1 for c = (2, 1) (CasADi's sign: negative at a lower bound)."""
    s = GaussNewtonSQP(_disc_nlp(), max_iter=30, tol=1e-10, reg=0.0, concave_rows=[0])
    sol = s(**_disc_args([0.5, -0.5]))
    st = s.stats()
    assert st["success"] and st["return_status"] == "Solve_Succeeded"
    assert st["constraint_violation"] <= 1e-10
    np.testing.assert_allclose(sol["x"], np.array([2.0, 1.0]) / math.sqrt(5), atol=1e-6)
    # stationarity 2 (w - c) - 2 lambda w = 0 at w = c/|c|: lambda = 1 - |c|
    np.testing.assert_allclose(sol["lam_g"][0], 1 - math.sqrt(5), atol=1e-5)
    assert sol["f"] == pytest.approx((math.sqrt(5) - 1) ** 2, abs=1e-8)


def test_sqp_needs_the_concave_rows_curvature_for_a_linear_objective():
    """min -x - 2y on the unit disc: the objective has no curvature, so the QPs' only
    curvature is the disc row's, mu Hess g with mu <= 0. With it the SQP is Newton's method
    and reaches (1, 2)/sqrt(5) with mu = -sqrt(5)/2 (from -1 - 2 mu x = 0); without it
    (no concave rows) the QPs are LPs that jump to the bounds and it never converges."""
    import casadi as ca

    w = ca.SX.sym("w", 2)
    nlp = {"x": w, "p": ca.SX.sym("p", 0), "f": -w[0] - 2 * w[1],
           "g": 1 - w[0] ** 2 - w[1] ** 2}
    args = {"x0": np.array([0.9, 0.1]), "p": np.zeros(0), "lbx": np.full(2, -2.0),
            "ubx": np.full(2, 2.0), "lbg": np.zeros(1), "ubg": np.full(1, np.inf)}
    s = GaussNewtonSQP(nlp, max_iter=30, tol=1e-10, reg=1e-3, concave_rows=[0])
    sol = s(**args)
    assert s.stats()["success"] and s.stats()["iter_count"] <= 10
    np.testing.assert_allclose(sol["x"], np.array([1.0, 2.0]) / math.sqrt(5), atol=1e-6)
    np.testing.assert_allclose(sol["lam_g"][0], -math.sqrt(5) / 2, atol=1e-5)
    flat = GaussNewtonSQP(nlp, max_iter=30, tol=1e-10, reg=1e-3, concave_rows=[])
    flat(**args)
    assert not flat.stats()["success"]


def test_sqp_fails_when_its_cap_leaves_the_iterate_infeasible():
    """One QP from far outside does not make the disc row hold: a failed call (the solve
    cycle then tries the next solver or level), with the violation reported."""
    s = GaussNewtonSQP(_disc_nlp(), max_iter=1, tol=1e-6, reg=0.0, concave_rows=[0])
    s(**_disc_args([3.0, 3.0]))
    st = s.stats()
    assert not st["success"] and st["return_status"] == "Iteration_Cap_Reached"
    assert st["iter_count"] == 1 and st["constraint_violation"] > 1e-6


def test_sqp_reports_an_infeasible_qp_as_a_failure():
    """x - y <= -5 with x, y in [-1, 1]: a linear row and bounds that never meet, so the
    first QP is infeasible and the call fails."""
    s = GaussNewtonSQP(_disc_nlp(), max_iter=5, tol=1e-6, reg=1e-6, concave_rows=[0])
    args = {**_disc_args([0.5, 0.5]), "lbx": np.full(2, -1.0), "ubx": np.full(2, 1.0)}
    args["ubg"] = np.array([np.inf, -5.0])
    s(**args)
    st = s.stats()
    assert not st["success"] and st["return_status"].startswith("QP_Failed")


class _Fake:
    def __init__(self, ok, it, x):
        self.ok, self.it, self.x, self.calls = ok, it, x, []

    def __call__(self, **args):
        self.calls.append(args)
        return {"x": self.x, "lam_x": -self.x, "lam_g": 2 * self.x}

    def stats(self):
        return {"success": self.ok, "return_status": "ok" if self.ok else "no",
                "iter_count": self.it}


def test_first_success_hands_the_same_start_to_the_next_solver():
    a, b = _Fake(False, 3, 1.0), _Fake(True, 7, 2.0)
    ladder = FirstSuccess([a, b], ["sqp", "ipopt"])
    sol = ladder(x0=np.ones(2), p=0)
    st = ladder.stats()
    assert sol["x"] == 2.0 and st["success"] and st["solver"] == "ipopt"
    assert st["iter_count"] == 10 and st["iter_sqp"] == 3 and st["iter_ipopt"] == 7
    assert st["status_sqp"] == "no" and st["status_ipopt"] == "ok"
    assert a.calls[0].keys() == b.calls[0].keys()
    assert all(np.array_equal(a.calls[0][k], b.calls[0][k]) for k in a.calls[0])
    first = _Fake(True, 2, 5.0)
    second = _Fake(True, 9, 6.0)
    ladder = FirstSuccess([first, second], ["sqp", "ipopt"])
    assert ladder(x0=0)["x"] == 5.0 and not second.calls
    assert ladder.stats()["solver"] == "sqp" and ladder.stats()["iter_count"] == 2


def test_first_success_from_last_starts_the_next_solver_where_the_failed_one_stopped():
    a, b = _Fake(False, 3, np.array([1.0, 2.0])), _Fake(True, 7, np.zeros(2))
    ladder = FirstSuccess([a, b], ["sqp", "ipopt"], from_last=True)
    ladder(x0=np.ones(2), p=4.0, lam_x0=np.zeros(2), lam_g0=np.zeros(2))
    np.testing.assert_array_equal(a.calls[0]["x0"], np.ones(2))
    np.testing.assert_array_equal(b.calls[0]["x0"], [1.0, 2.0])
    np.testing.assert_array_equal(b.calls[0]["lam_x0"], [-1.0, -2.0])
    np.testing.assert_array_equal(b.calls[0]["lam_g0"], [2.0, 4.0])
    assert b.calls[0]["p"] == 4.0
    # a non-finite point is not handed over
    c, d = _Fake(False, 1, np.array([np.nan, 0.0])), _Fake(True, 1, np.zeros(2))
    FirstSuccess([c, d], ["sqp", "ipopt"], from_last=True)(x0=np.ones(2))
    np.testing.assert_array_equal(d.calls[0]["x0"], np.ones(2))


@pytest.mark.parametrize("key, value", [("branch.solver", "snopt"), ("branch.sqp_iter", 0),
                                        ("branch.sqp_tol", 0.0), ("branch.sqp_tol", -1e-3),
                                        ("branch.sqp_lam_reg", 0.0),
                                        ("branch.sqp_handover", "cold")])
def test_sqp_switches_reject_bad_values(key, value):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        Config().replace(**{key: value})


def test_solver_switches_build_their_solver():
    """branch.solver = "ipopt": IPOPT's nlpsol alone; "sqp": the SQP, then IPOPT, which
    starts where the SQP stopped with branch.sqp_handover = "last_iterate" and at the SQP's
    start with "warm_start"; the SQP takes branch.sqp_iter and branch.sqp_tol."""
    from mcjax.planners.branch import BranchNMPC

    cfg = Config().replace(**{"scenario.sv_x0_m": VB_X0})
    assert not isinstance(BranchNMPC(cfg.replace(**{"branch.solver": "ipopt"}), 2).solver,
                          FirstSuccess)
    for handover, from_last in (("last_iterate", True), ("warm_start", False)):
        c = cfg.replace(**{"branch.solver": "sqp", "branch.sqp_handover": handover,
                           "branch.sqp_iter": 3, "branch.sqp_tol": 2e-3})
        ladder = BranchNMPC(c, 2).solver
        assert isinstance(ladder, FirstSuccess) and ladder.from_last is from_last
        assert isinstance(ladder.solvers[0], GaussNewtonSQP)
        assert ladder.solvers[0].max_iter == 3 and ladder.solvers[0].tol == 2e-3


def _recorded_steps(cfg, steps):
    """The first ``steps`` steps of episode 0 with IPOPT: each level-0 call's arguments
    (the warm start included), IPOPT's solution and the NLP it was solved on."""
    tr = episode_slice(traffic_batch(cfg, [0]), 0)
    pl = BranchPlanner(cfg, 2)
    pl.reset()
    owner, rec = {}, []
    orig = nmpc_mod.call_solver

    def call(solver, args):
        sol, st, wall = orig(solver, args)
        if st.get("success") and sol is not None:
            rec.append((args, float(sol["f"]), np.asarray(sol["x"]).ravel(), solver))
        return sol, st, wall

    nmpc_mod.call_solver = call
    try:
        x = np.array(cfg.scenario.ev_init, float)
        for k in range(steps):
            plan = pl.plan(_obs(x, tr.sv_x[k], tr.sv_v[k], k=k))
            x = ev_step(x, plan.u0, cfg.scenario.dt_s, cfg.vehicle.lf_m, cfg.vehicle.lr_m)
    finally:
        nmpc_mod.call_solver = orig
    for nlp in [pl.nmpc, *pl.nmpc._variants.values()]:
        owner[id(nlp.solver)] = nlp
    return [(a, f, w, owner[id(s)]) for a, f, w, s in rec if id(s) in owner]


@pytest.mark.parametrize("scenario", ["V-B", "default"])
def test_sqp_reaches_ipopts_plan_on_recorded_steps(scenario):
    """On IPOPT's calls in the first 12 steps of a closed loop (from the same warm starts),
    the SQP that the switch builds, run to a feasibility of 1e-6, applies IPOPT's plan: the
    shared inputs (the ones driven) agree to 1e-4 (measured: 6e-5 at worst). It stops at
    the first iterate that feasible, not at a KKT point, so its objective is IPOPT's
    optimum or above it: at most 5 % above, and within 2e-3 at the median call (measured:
    3.5 % at worst, 2e-4 (V-B) and 1e-3 (default) at the median). (Later in the default
    episode a QP this tight is degenerate enough that PIQP gives up on it; the closed loop
    then hands the step to IPOPT.)"""
    cfg = Config().replace(**({"scenario.sv_x0_m": VB_X0} if scenario == "V-B" else {}),
                           **{"branch.solver": "ipopt"})
    recorded = _recorded_steps(cfg, 12)
    assert len(recorded) >= 12
    sqp_cfg = cfg.replace(**{"branch.solver": "sqp"})
    built: dict = {}
    excess = []
    for args, f_ipopt, w_ipopt, nlp in recorded:
        key = (nlp.n_branches, nlp.with_fallback)
        if key not in built:
            built[key] = type(nlp)(sqp_cfg, 2, *key)
            ladder = built[key].solver
            assert isinstance(ladder, FirstSuccess) and ladder.names == ["sqp", "ipopt"]
        # tight, with PIQP's default iterations: near the optimum the QPs are degenerate
        sqp = built[key].sqp_solver(max_iter=50, tol=1e-6, qp_max_iter=250)
        sol = sqp(**args)
        assert sqp.stats()["success"], sqp.stats()
        u = built[key].layout["u_shared"]
        np.testing.assert_allclose(sol["x"][u], w_ipopt[u], atol=1e-4)
        excess.append((sol["f"] - f_ipopt) / max(abs(f_ipopt), 1e-6))
    assert min(excess) >= -1e-6 and max(excess) <= 0.05
    assert np.median(excess) <= 2e-3


def test_sqp_planner_steps_keep_the_nlp_constraints_to_its_tolerance(monkeypatch):
    """A closed loop with the switch on: every call the SQP answers satisfies the NLP's
    constraint rows to branch.sqp_tol and its variable bounds (both recomputed here from
    the NLP's own expressions at the returned point), within branch.sqp_iter QPs; every
    call it fails is answered by IPOPT; every step succeeds."""
    import casadi as ca

    cfg = Config().replace(**{"scenario.sv_x0_m": VB_X0, "branch.solver": "sqp"})
    tr = episode_slice(traffic_batch(cfg, [0]), 0)
    pl = BranchPlanner(cfg, 2)
    pl.reset()
    seen = []
    orig = nmpc_mod.call_solver

    def call(solver, args):
        sol, st, wall = orig(solver, args)
        seen.append((solver, st, args, sol))
        return sol, st, wall

    monkeypatch.setattr(nmpc_mod, "call_solver", call)
    x = np.array(cfg.scenario.ev_init, float)
    for k in range(20):
        plan = pl.plan(_obs(x, tr.sv_x[k], tr.sv_v[k], k=k))
        assert plan.nmpc.success
        x = ev_step(x, plan.u0, cfg.scenario.dt_s, cfg.vehicle.lf_m, cfg.vehicle.lr_m)
    rows = {}
    for nlp in [pl.nmpc, *pl.nmpc._variants.values()]:
        rows[id(nlp.solver)] = ca.Function("g", [nlp._nlp["x"], nlp._nlp["p"]],
                                           [nlp._nlp["g"]])
    by = {"sqp": 0, "ipopt": 0}
    for solver, st, args, sol in seen:
        by[st["solver"]] += 1
        if st["solver"] == "sqp":
            w = np.asarray(sol["x"]).ravel()
            g = np.asarray(rows[id(solver)](w, args["p"])).ravel()
            viol = max(np.max(args["lbg"] - g), np.max(g - args["ubg"]), 0.0)
            assert viol <= cfg.branch.sqp_tol
            assert np.all(w >= args["lbx"] - 1e-6) and np.all(w <= args["ubx"] + 1e-6)
            assert st["iter_count"] <= cfg.branch.sqp_iter
        else:
            assert st["status_sqp"] != "Solve_Succeeded" and st["iter_sqp"] >= 1
    assert by["sqp"] >= 10
