"""Motion-planning NMPC (Eq. 11, docs/design.md §2.5, §3.4): solutions checked independently
of CasADi on real closed-loop steps, warm vs cold start, IPOPT vs fatrop, and the failure
paths."""

import functools

import numpy as np
import pytest

from mcjax.config import Config
from mcjax.dynamics import ev_step
from mcjax.episode import run_episode
from mcjax.planners import Observation, build_planner, get_spec
from mcjax.planners.nmpc import NMPC, brake_plan, dual_collision, emergency_input
from mcjax.traffic.phase import episode_slice, traffic_batch


def _obs(x, sv_x, sv_v, occ=None, k=0):
    """What the episode loop hands a planner at step k (SVs at the lane-2 centre)."""
    sv_x = np.asarray(sv_x, float)
    return Observation(k, np.asarray(x, float), sv_x, np.asarray(sv_v, float),
                       np.full(sv_x.shape, 6.0), occ)


CFG = Config()
DT, LF, LR = CFG.scenario.dt_s, CFG.vehicle.lf_m, CFG.vehicle.lr_m
NP = CFG.nmpc.horizon
PLANNERS = ("proposed", "dmpc", "rmpc")


SOLVERS = ("ipopt", "fatrop")


@pytest.fixture(autouse=True)
def _solver_available(request):
    """A solver this CasADi build lacks is a visible skip, never a shorter parameter list."""
    params = request.node.callspec.params if hasattr(request.node, "callspec") else {}
    solver = params.get("solver") or params.get("closed_loops")
    if solver:
        try:
            NMPC(CFG.replace(**{"nmpc.solver": solver}), 1)
        except (NotImplementedError, RuntimeError) as e:
            pytest.skip(f"nmpc.solver = {solver!r} unavailable in this CasADi build: {e}")


def _cfg(solver, **kw):
    return CFG.replace(**{"nmpc.solver": solver, **{f"nmpc.{k}": v for k, v in kw.items()}})


@functools.cache
def _traffic():
    return episode_slice(traffic_batch(CFG, [0]), 0)


@pytest.fixture(scope="module")
def traffic():
    return _traffic()


@pytest.fixture(scope="module", params=SOLVERS)
def closed_loops(request):
    """Per planner, the 51 steps of episode 0: (x_ev, occupancy f[S, N+1, 2], StepPlan),
    with the default (warm-started) NMPC and the given solver."""
    return _closed_loops(request.param)


@functools.cache
def _closed_loops(solver):
    """:func:`closed_loops`, computed once per solver (the solver comparison reads both)."""
    traffic = _traffic()
    cfg = _cfg(solver)
    out = {"solver": solver}
    for name in PLANNERS:
        planner = build_planner(cfg, name, 2)
        planner.reset()
        occ_all = traffic.occupancy[get_spec(name).occupancy]
        x = np.array(CFG.scenario.ev_init, float)
        steps = []
        for k in range(CFG.scenario.steps):
            plan = planner.plan(_obs(x, traffic.sv_x[k], traffic.sv_v[k], occ_all[k]))
            steps.append((x, occ_all[k], plan))
            x = ev_step(x, plan.u0, DT, LF, LR)
        out[name] = steps
    return out


# mcjax/config.py, NMPCConfig.solver: fatrop gives "the same solutions as IPOPT
# (trajectories within 1e-4 m over 30 episodes)". The tolerance is that claim. Measured on
# episode 0 (51 steps): proposed 3.5e-6 m, rmpc 2.2e-5 m, dmpc 1.8e-4 m (see below).
FATROP_IPOPT_TOL_M = 1e-4
DMPC_SOLVERS_DIFFER = (
    "measured: dmpc's IPOPT and fatrop closed loops of episode 0 agree to 6.5e-6 m up to "
    "k = 40, then part (1.8e-4 m in x at k = 50, 2.1e-4 m at the final state), wider than "
    "the 1e-4 m that mcjax/config.py claims: at k = 37-43, steps at the 2.5 m/s^2 bound "
    "leave ~1e-4 m/s^2 differences in a, and at k = 42 the reference-speed QP answers "
    "38.7676 vs 38.7743 m/s")


@pytest.mark.parametrize("name", [
    "proposed", "rmpc",
    pytest.param("dmpc", marks=pytest.mark.xfail(reason=DMPC_SOLVERS_DIFFER, strict=True,
                                                 raises=AssertionError))])
def test_ipopt_and_fatrop_closed_loops_agree_as_claimed(name):
    """The same planner on the same traffic with either solver: every EV position within
    the claim of mcjax/config.py (1e-4 m), the same maneuvers, no failures."""
    for solver in SOLVERS:  # a solver this CasADi build lacks is a visible skip
        try:
            NMPC(CFG.replace(**{"nmpc.solver": solver}), 1)
        except (NotImplementedError, RuntimeError) as e:
            pytest.skip(f"nmpc.solver = {solver!r} unavailable: {e}")
    ipopt, fatrop = (_closed_loops(s)[name] for s in SOLVERS)
    xi = np.array([x for x, _, _ in ipopt])
    xf = np.array([x for x, _, _ in fatrop])
    assert [p.info["maneuver"] for _, _, p in ipopt] == [p.info["maneuver"] for _, _, p in fatrop]
    assert all(p.nmpc.success for _, _, p in ipopt + fatrop)
    err = np.abs(xi[:, :2] - xf[:, :2]).max(axis=0)
    assert np.all(err <= FATROP_IPOPT_TOL_M), err


def _point_box_distance(px, py, x_lo, x_hi, y_lo, y_hi):
    ex = np.maximum.reduce([x_lo - px, np.zeros_like(px), px - x_hi])
    ey = np.maximum.reduce([y_lo - py, np.zeros_like(py), py - y_hi])
    return np.hypot(ex, ey)


def _check_solution(cfg, x0, res, boxes):
    """Every constraint of Eq. 11, evaluated with numpy only. boxes: f[S, Np, 2]."""
    c = cfg.nmpc
    X, U = res.x_pred, res.u_pred
    assert X.shape == (5, NP + 1) and U.shape == (2, NP)
    np.testing.assert_array_equal(X[:, 0], x0)
    np.testing.assert_array_equal(res.u0, U[:, 0])
    for k in range(NP):  # Eq. 11b: one RK4 step with the input held
        np.testing.assert_allclose(X[:, k + 1], ev_step(X[:, k], U[:, k], DT, LF, LR),
                                   rtol=0, atol=1e-6)
    tol = 1e-6
    assert np.all(np.abs(U[0]) <= c.delta_max_rad + tol)
    y, v, a = X[1, 1:], X[3, 1:], X[4, 1:]
    assert np.all((v >= c.v_bounds_mps[0] - tol) & (v <= c.v_bounds_mps[1] + tol))
    assert np.all((a >= c.a_bounds_mps2[0] - tol) & (a <= c.a_bounds_mps2[1] + tol))
    lane_low = 5.0 if abs(x0[1] - 6.0) <= 0.75 else 1.0
    assert np.all((y <= c.y_max_m + tol) & (y >= lane_low - tol))
    y_lo, y_hi = cfg.reachability.occupancy_y_m
    dist = np.array([_point_box_distance(X[0, 1:], y, b[:, 0], b[:, 1], y_lo, y_hi)
                     for b in boxes])
    assert np.all(dist >= c.d_min_m - 1e-6)
    return dist


@pytest.mark.parametrize("name", PLANNERS)
def test_solutions_satisfy_every_constraint(closed_loops, name):
    solved = 0
    for x0, occ, plan in closed_loops[name]:
        res = plan.nmpc
        if not res.success:
            assert res.fallback in ("shift_previous", "emergency_brake")
            continue
        solved += 1
        _check_solution(CFG, x0, res, occ[:, 1:NP + 1])
    assert solved >= 45


def _follow_boxes(gap, v_sv):
    """One SV in lane 2, ``gap`` m ahead of an EV at x = 900, driving at ``v_sv``."""
    t = DT * np.arange(1, NP + 1)
    return np.stack([900.0 + gap + v_sv * t - 4.3, 900.0 + gap + v_sv * t + 4.3], axis=-1)[None]


X_LANE2 = np.array([900.0, 6.0, 0.0, 30.0, 0.0])


@pytest.mark.parametrize("solver", SOLVERS)
def test_active_collision_constraint(solver):
    """EV in lane 2 at 30 m/s behind an SV at 20 m/s whose box covers the lane: it must
    brake and the point-to-box distance becomes active at d_min."""
    nmpc = NMPC(_cfg(solver, warm_start="none"), 1)
    boxes = _follow_boxes(26.0, 20.0)
    res = nmpc.solve(X_LANE2, 6.0, 30.0, boxes)
    assert res.success
    dist = _check_solution(CFG, X_LANE2, res, boxes)
    assert dist.min() == pytest.approx(CFG.nmpc.d_min_m, abs=1e-4)
    assert np.all(res.x_pred[1, 1:] >= 5.0 - 1e-6)  # near lane 2's centre: no return
    assert res.x_pred[4, 1:].min() < 0  # it brakes


@pytest.mark.parametrize("warm_start", ["none", "shift"])
@pytest.mark.parametrize("solver", SOLVERS)
def test_feasible_braking_problem_is_solved(solver, warm_start):
    boxes = _follow_boxes(18.0, 20.0)
    x, brake = X_LANE2.copy(), []
    for k in range(NP):  # a feasible plan: full braking
        x = ev_step(x, np.array([0.0, -20.0 if k == 0 else 0.0]), DT, LF, LR)
        brake.append(x[0])
    assert np.min(boxes[0, :, 0] - np.array(brake)) > 2.0
    res = NMPC(_cfg(solver, warm_start=warm_start), 1).solve(X_LANE2, 6.0, 30.0, boxes)
    assert res.success, res.status


def test_dual_constraint_is_the_exact_point_to_box_distance():
    rng = np.random.default_rng(20)
    box = (900.0, 908.6, 4.2, 7.8)
    for _ in range(200):
        px, py = rng.uniform(880, 930), rng.uniform(0, 12)
        d = _point_box_distance(px, py, *box)
        if d == 0:
            continue
        # the optimal multiplier is the outward unit direction split over the faces
        ex = max(box[0] - px, 0, px - box[1])
        ey = max(box[2] - py, 0, py - box[3])
        lam = np.array([ex * (px > box[1]), ex * (px < box[0]),
                        ey * (py > box[3]), ey * (py < box[2])]) / d
        g_dist, g_norm = dual_collision(np, px, py, lam, *box, 0.0)
        assert g_dist == pytest.approx(d, abs=1e-12) and g_norm == pytest.approx(0, abs=1e-12)
        # and no feasible multiplier certifies more than the distance
        for _ in range(20):
            other = rng.exponential(1.0, 4)
            other /= max(1.0, np.hypot(other[0] - other[1], other[2] - other[3]))
            assert dual_collision(np, px, py, other, *box, 0.0)[0] <= d + 1e-12


@pytest.mark.parametrize("k", [5, 15, 30])
def test_warm_and_cold_start_reach_the_same_solution(closed_loops, k):
    x0, occ, plan = closed_loops["proposed"][k]
    warm = plan.nmpc
    assert warm.success
    cold = NMPC(_cfg(closed_loops["solver"], warm_start="none"), 2)
    cold = cold.solve(x0, plan.info["y_ref"], plan.info["v_ref"], occ[:, 1:NP + 1])
    assert cold.success
    np.testing.assert_allclose(warm.x_pred, cold.x_pred, rtol=0, atol=1e-4)
    np.testing.assert_allclose(warm.u_pred, cold.u_pred, rtol=0, atol=1e-4)
    assert warm.iterations < cold.iterations


def _boxes():
    t = DT * np.arange(1, NP + 1)
    return np.stack([np.stack([812.5 + 30 * t - 4.3, 812.5 + 30 * t + 4.3], -1),
                     np.stack([772.5 + 30 * t - 4.3, 772.5 + 30 * t + 4.3], -1)])


X0 = np.array(CFG.scenario.ev_init, float)


@pytest.mark.parametrize("solver", SOLVERS)
def test_max_iter_failure_is_recorded_with_an_emergency_brake(solver):
    res = NMPC(_cfg(solver, max_iter=1), 2).solve(X0, 6.0, 30.0, _boxes())
    assert not res.success and res.status not in ("", "Solve_Succeeded", "0")
    assert res.fallback == "emergency_brake"
    np.testing.assert_allclose(res.u0, emergency_input(X0, CFG))
    for k in range(NP):  # the predicted states are the brake plan, step by step
        np.testing.assert_allclose(res.u_pred[:, k], emergency_input(res.x_pred[:, k], CFG))
        np.testing.assert_allclose(res.x_pred[:, k + 1],
                                   ev_step(res.x_pred[:, k], res.u_pred[:, k], DT, LF, LR),
                                   atol=1e-12)
    assert res.x_pred[4, 1] == pytest.approx(CFG.nmpc.a_bounds_mps2[0], abs=1e-12)
    assert np.all(res.x_pred[3] >= -1e-9)  # the brake stops the EV, never reverses it


def test_emergency_plan_is_consistent():
    res = NMPC(CFG.replace(**{"nmpc.max_iter": 1}), 2).solve(X0, 6.0, 30.0, _boxes())
    assert res.fallback == "emergency_brake"
    np.testing.assert_allclose(res.u_pred[:, 0], res.u0)
    for k in range(NP):  # x_pred is the rollout of u_pred
        np.testing.assert_allclose(res.x_pred[:, k + 1],
                                   ev_step(res.x_pred[:, k], res.u_pred[:, k], DT, LF, LR),
                                   atol=1e-12)


@pytest.mark.parametrize("solver", SOLVERS)
def test_use_iterate_keeps_the_failed_iterate(solver):
    cfg = _cfg(solver, max_iter=1, on_failure="use_iterate")
    res = NMPC(cfg, 2).solve(X0, 6.0, 30.0, _boxes())
    assert not res.success and res.fallback == ""
    assert np.all(np.isfinite(res.x_pred))


class _NaNSolver:
    """Wraps the CasADi solver and returns a NaN primal solution."""

    def __init__(self, real):
        self.real = real

    def __call__(self, **kw):
        sol = dict(self.real(**kw))
        sol["x"] = sol["x"] * np.nan
        return sol

    def stats(self):
        return self.real.stats()


@pytest.mark.parametrize("solver", SOLVERS)
def test_nan_solution_falls_back_to_the_shifted_previous_plan(solver):
    nmpc = NMPC(_cfg(solver), 2)
    first = nmpc.solve(X0, 6.0, 30.0, _boxes())
    assert first.success and first.fallback == ""
    nmpc.solver = _NaNSolver(nmpc.solver)
    nmpc._cold_solver = _NaNSolver(nmpc._make_solver(warm=False))  # the retry fails too
    x1 = ev_step(X0, first.u0, DT, LF, LR)
    for shift in (1, 2):  # consecutive failures keep walking along the old plan
        res = nmpc.solve(x1, 6.0, 30.0, _boxes())
        assert not res.success and res.fallback == "shift_previous"
        np.testing.assert_allclose(res.u0, first.u_pred[:, shift])
        np.testing.assert_allclose(res.u_pred[:, :NP - shift], first.u_pred[:, shift:])
        assert np.all(np.isfinite(res.x_pred))
        for k in range(NP):
            np.testing.assert_allclose(res.x_pred[:, k + 1],
                                       ev_step(res.x_pred[:, k], res.u_pred[:, k], DT, LF, LR),
                                       atol=1e-12)
        x1 = ev_step(x1, res.u0, DT, LF, LR)


class _FailingSolver:
    """Stands in for an nlpsol object: records the arguments of every call and reports an
    unconverged solve whose iterate is its initial guess (finite, so only ``success``
    decides)."""

    def __init__(self):
        self.calls: list[dict] = []

    def __call__(self, **kw):
        self.calls.append({k: np.array(v, float) for k, v in kw.items()})
        n_g = len(kw["lbg"])
        return {"x": np.array(kw["x0"], float), "lam_x": np.zeros(len(kw["x0"])),
                "lam_g": np.zeros(n_g)}

    def stats(self):
        return {"success": False, "return_status": "Maximum_Iterations_Exceeded",
                "iter_count": 7}


@pytest.mark.parametrize("warm", [False, True], ids=["first_step", "warm_started"])
def test_retry_starts_from_the_braking_plan(warm):
    """docs/design.md §3.4, step 2: after a failed solve the retry runs on the cold solver
    from the braking plan (the emergency brake rolled out), not from the guess that just
    failed: at an episode's first step that is the zero-input rollout, on later steps the
    shifted previous solution. Both solvers are fakes that record what they are handed."""
    nmpc = NMPC(CFG, 2)
    x0 = X0
    if warm:  # a real solve first, so the next guess is its shifted solution
        first = nmpc.solve(X0, 6.0, 30.0, _boxes())
        assert first.success
        x0 = ev_step(X0, first.u0, DT, LF, LR)
    nmpc.solver, nmpc._cold_solver = _FailingSolver(), _FailingSolver()
    res = nmpc.solve(x0, 6.0, 30.0, _boxes())
    assert not res.success and res.fallback == ("shift_previous" if warm else "emergency_brake")
    assert len(nmpc.solver.calls) == 1 and len(nmpc._cold_solver.calls) == 1
    failed, retry = nmpc.solver.calls[0]["x0"], nmpc._cold_solver.calls[0]["x0"]
    lay = nmpc.layout
    u_brake, x_brake = brake_plan(CFG, x0, NP)  # independently of the cycle's hook
    np.testing.assert_array_equal(retry[lay["x"]], x_brake.T)
    np.testing.assert_array_equal(retry[lay["u"]], u_brake.T)
    np.testing.assert_array_equal(retry, nmpc._braking(x0, (6.0, 30.0, _boxes())))
    assert np.abs(failed[lay["x"]] - x_brake.T).max() > 1.0  # the guesses differ visibly
    # the rest of the retry's arguments are the failed solve's (same problem)
    for key in ("p", "lbx", "ubx", "lbg", "ubg"):
        np.testing.assert_array_equal(nmpc._cold_solver.calls[0][key],
                                      nmpc.solver.calls[0][key])
    assert res.iterations == 14  # both attempts counted


class _RaisingSolver:
    def __call__(self, **kw):
        raise RuntimeError("Error in Function::call for 'nmpc' [IpoptInterface]")

    def stats(self):
        return {}


def test_raising_solver_is_recorded_as_a_failure():
    nmpc = NMPC(CFG, 2)
    nmpc.solver = nmpc._cold_solver = _RaisingSolver()  # the retry raises too
    res = nmpc.solve(X0, 6.0, 30.0, _boxes())
    assert res.status.startswith("exception")
    assert not res.success and res.fallback == "emergency_brake"


def test_failures_in_an_episode_are_counted_and_do_not_raise(traffic):
    cfg = CFG.replace(**{"nmpc.max_iter": 1})
    r = run_episode(cfg, "proposed", traffic, trace=True)
    steps = cfg.scenario.steps
    assert r.metrics["nmpc_failures"] == steps and r.metrics["fallbacks"] == steps
    tr = r.trace.iloc[:steps]
    assert not tr["nmpc_success"].any()
    assert set(tr["fallback"]) == {"emergency_brake"}
    assert tr["nmpc_status"].nunique() == 1 and tr["nmpc_status"].iloc[0] != ""


def test_emergency_brake_stops_the_ev(traffic):
    r = run_episode(CFG.replace(**{"nmpc.max_iter": 1}), "proposed", traffic, trace=True)
    assert r.trace["ev_v"].min() >= 0.0


@pytest.mark.parametrize("a0", [-5.0, -1.0, 0.0, 2.5])
def test_emergency_input_reaches_a_min_after_one_step(a0):
    x0 = np.array([900.0, 3.0, 0.02, 25.0, a0])
    u = emergency_input(x0, CFG)
    assert u[0] == 0.0
    x1 = ev_step(x0, u, DT, LF, LR)
    assert x1[4] == pytest.approx(CFG.nmpc.a_bounds_mps2[0], abs=1e-12)


def test_lane_low_rule():
    nmpc = NMPC(CFG, 2)
    assert nmpc.lane_low(2.0) == 1.0 and nmpc.lane_low(5.24) == 1.0
    assert nmpc.lane_low(5.25) == 5.0 and nmpc.lane_low(6.0) == 5.0
    assert nmpc.lane_low(6.75) == 5.0 and nmpc.lane_low(6.76) == 1.0
