"""Decision layer (Algorithm 1, Eq. 9 of the paper, docs/design.md §2.4): the 1-D
reference-speed QP against brute force and generic QP solvers, and the rules of
``decide``."""

from functools import partial

import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from mcjax.config import Config
from mcjax.planners import build_planner
from mcjax.planners.decision import (
    AHEAD,
    BEHIND,
    BETWEEN,
    VT1,
    VT2,
    DecisionLayer,
    solve_interval_qp,
)

N = 20
INF = np.full(N, np.inf)


# ----------------------------------------------------------------------------- the 1-D QP


def _random_alpha(rng):
    return np.concatenate([[0.0], np.cumsum(rng.uniform(1e-3, 0.4, N - 1))])


def _random_feasible(rng):
    """A random instance with a known feasible point v_true; ~30% of bounds are +-inf."""
    alpha = _random_alpha(rng)
    beta = rng.uniform(-100, 100, N)
    v_true = rng.uniform(-20, 60)
    p = alpha * v_true + beta
    scale = rng.choice([0.05, 1.0, 20.0])
    lo = p - rng.exponential(scale, N)
    up = p + rng.exponential(scale, N)
    lo[rng.random(N) < 0.3] = -np.inf
    up[rng.random(N) < 0.3] = np.inf
    v_star = v_true + rng.choice([1.0, 10.0, 50.0]) * rng.standard_normal()
    return alpha, beta, lo, up, v_star, v_true


def _feasible(v, alpha, beta, lo, up):
    """Feasibility of speeds v f[M] for instances f[M, N] (v-dependent rows, alpha > 0)."""
    p = alpha * v[:, None] + beta
    return np.all((p >= lo) & (p <= up) | (alpha == 0), axis=-1)


def _brute_force(alpha, beta, lo, up, v_star, v_true):
    """argmin (v - v*)^2 over the feasible set of M instances (arrays f[M, N], f[M]).

    The nearest feasible point of a coarse grid (or v_true, known feasible), then bisection
    towards v* by the feasibility test alone (the feasible set is an interval)."""
    grid = np.linspace(-300, 400, 701)
    inside = v_true.copy()
    for g in grid:  # nearest feasible grid point to v*
        ok = _feasible(np.full_like(v_star, g), alpha, beta, lo, up)
        closer = ok & (np.abs(g - v_star) < np.abs(inside - v_star))
        inside = np.where(closer, g, inside)
    outside = v_star.copy()
    done = _feasible(v_star, alpha, beta, lo, up)
    inside = np.where(done, v_star, inside)
    for _ in range(200):
        mid = 0.5 * (inside + outside)
        ok = _feasible(mid, alpha, beta, lo, up)
        inside, outside = np.where(ok, mid, inside), np.where(ok, outside, mid)
    return inside


def test_interval_qp_matches_brute_force_on_feasible_instances():
    rng = np.random.default_rng(10)
    inst = [_random_feasible(rng) for _ in range(3000)]
    alpha, beta, lo, up, v_star, v_true = (np.array(c) for c in zip(*inst, strict=True))
    want = _brute_force(alpha, beta, lo, up, v_star, v_true)
    got = np.array([solve_interval_qp(*i[:5]) for i in inst])
    assert not np.any(got[:, 1])
    np.testing.assert_allclose(got[:, 0], want, rtol=0, atol=1e-7)
    n_active = int(np.sum(got[:, 0] != v_star))
    assert min(n_active, len(inst) - n_active) > 150  # interior and active solutions


def _violation(v, alpha, beta, lo, up):
    p = alpha * v + beta
    return float(np.sum(np.maximum(lo - p, 0) ** 2) + np.sum(np.maximum(p - up, 0) ** 2))


def test_infeasible_interval_is_flagged_and_minimises_the_squared_violation():
    rng = np.random.default_rng(11)
    for _ in range(1000):
        alpha, beta, lo, up, v_star, v_true = _random_feasible(rng)
        # make L > U: a lower bound asks for v_true + g, an upper bound allows at most v_true
        i, j = rng.choice(np.arange(1, N), 2, replace=False)
        lo[i] = alpha[i] * (v_true + rng.uniform(0.01, 30)) + beta[i]
        up[j] = alpha[j] * v_true + beta[j]
        v, bad = solve_interval_qp(alpha, beta, lo, up, v_star)
        assert bad
        dep = alpha > 0
        f = partial(_violation, alpha=alpha[dep], beta=beta[dep], lo=lo[dep], up=up[dep])
        ref = minimize_scalar(f, bracket=(v_true - 50, v_true + 50), method="brent",
                              options={"xtol": 1e-14})
        assert v == pytest.approx(ref.x, abs=1e-6)
        assert f(v) <= f(ref.x) * (1 + 1e-9) + 1e-12


@pytest.mark.parametrize("side", ["lo", "up"])
def test_first_step_check_is_v_independent_and_flags_infeasibility(side):
    rng = np.random.default_rng(12)
    for _ in range(200):
        alpha, beta, lo, up, v_star, _ = _random_feasible(rng)
        free_lo, free_up = lo.copy(), up.copy()
        free_lo[0], free_up[0] = -np.inf, np.inf
        want, bad0 = solve_interval_qp(alpha, beta, free_lo, free_up, v_star)
        assert not bad0
        # exactly on the bound is feasible
        lo[0], up[0] = (beta[0], np.inf) if side == "lo" else (-np.inf, beta[0])
        assert solve_interval_qp(alpha, beta, lo, up, v_star) == (want, False)
        # violated at step 1: flagged, whatever v; the v-dependent answer is unchanged
        if side == "lo":
            lo[0] = beta[0] + 0.1
        else:
            up[0] = beta[0] - 0.1
        v, bad = solve_interval_qp(alpha, beta, lo, up, v_star)
        assert bad and v == want


# ----------------------------------------------------------------------------- DecisionLayer


T = 0.25 * np.arange(N + 1)
L_VEH = 4.3


def _box(p, v, a_lo=0.0, a_hi=0.0, t=T):
    """Occupancy-like box [lo, hi] f[len(t), 2] of an SV at p with speed v, accel. bounds."""
    return np.stack([p + v * t + 0.5 * a_lo * t * t - L_VEH,
                     p + v * t + 0.5 * a_hi * t * t + L_VEH], axis=-1)


def _realistic(rng):
    """s0 and (lo, up) f[N] of one maneuver as Algorithm 1 would build them."""
    s0 = np.array([rng.uniform(800, 1000), rng.uniform(10, 40), rng.uniform(-2, 2)])

    def sv_box():
        a = np.sort(rng.uniform(-1.5, 1.5, 2))
        return _box(s0[0] + rng.uniform(-60, 60), rng.uniform(15, 40), *a)[1:]

    case = rng.integers(4)
    if case == 0:  # VT1
        return s0, -INF, np.full(N, rng.choice([977.0, 995.7]))
    if case == 1:  # VT2, ahead of SV0
        return s0, sv_box()[:, 1], INF
    if case == 2:  # VT2, behind SV1
        return s0, -INF, sv_box()[:, 0]
    while True:  # VT2 between; decide() solves only when the gap check passes
        b0, b1 = sv_box(), sv_box()
        lead, foll = (b0, b1) if b0[0, 0] > b1[0, 1] else (b1, b0)
        lo, up = foll[:, 1], lead[:, 0]
        if np.min(up - lo) > 1.0:
            return s0, lo, up


@pytest.mark.filterwarnings("ignore::DeprecationWarning", "ignore::PendingDeprecationWarning")
@pytest.mark.parametrize("objective", ["current", "horizon"])
def test_qp_solvers_agree_with_the_closed_form(objective):
    cfg = Config().replace(**{"decision.qp_objective": objective})
    layers = {s: DecisionLayer(cfg.replace(**{"decision.qp_solver": s}))
              for s in ("closed_form", "daqp", "osqp")}
    rng = np.random.default_rng(13)
    n_feasible = n_infeasible = osqp_flag_mismatch = n_active = 0
    while n_feasible < 1000:
        s0, lo, up = _realistic(rng)
        beta = layers["closed_form"].model.pos_rows @ s0
        if beta[0] < lo[0] + 0.5 or beta[0] > up[0] - 0.5:
            continue  # first-step failure: see test_solver_fallback_on_first_step_failure
        v, bad = layers["closed_form"].solve_ref(s0, lo, up)[:2]
        v_daqp, bad_daqp = layers["daqp"].solve_ref(s0, lo, up)[:2]
        v_osqp, bad_osqp = layers["osqp"].solve_ref(s0, lo, up)[:2]
        assert v_daqp == pytest.approx(v, abs=1e-7)
        assert v_osqp == pytest.approx(v, abs=1e-5)
        if bad:  # L > U: every solver falls back to the same minimal-violation speed
            n_infeasible += 1
            assert bad_daqp and bad_osqp
            continue
        n_feasible += 1
        n_active += abs(v - layers["closed_form"]._v_star(s0)) > 1e-9
        assert not bad_daqp
        osqp_flag_mismatch += bad_osqp  # OSQP may stop short of eps and be counted infeasible
    assert n_active > 200 and n_infeasible > 0
    assert osqp_flag_mismatch <= 5


@pytest.mark.parametrize("solver", ["daqp", "osqp"])
def test_solver_fallback_on_first_step_failure(solver):
    cfg = Config().replace(**{"decision.qp_objective": "current"})
    s0 = np.array([900.0, 30.0, 0.0])  # p_1 = 907.5
    lo = np.full(N, 900.0)
    lo[0] = 907.6  # step 1 needs p_1 >= 908.1: impossible whatever v
    want = DecisionLayer(cfg).solve_ref(s0, lo, INF)[:2]
    assert want == (30.0, True)
    got = DecisionLayer(cfg.replace(**{"decision.qp_solver": solver})).solve_ref(s0, lo, INF)[:2]
    assert got == pytest.approx(want)


def test_osqp_does_not_return_a_stale_solution():
    cfg = Config().replace(**{"decision.qp_objective": "current"})
    layer = DecisionLayer(cfg.replace(**{"decision.qp_solver": "osqp"}))
    layer.solve_ref(np.array([900.0, 30.0, 0.0]), -INF, np.full(N, 995.7))  # sets OSQP up
    up = 920.0 + 30.0 * T[1:]
    lo = up - 6.0
    lo[9] = up[9] - 0.8  # 0.8 m < 2 d_min at step 10: infeasible
    s0 = np.array([905.0, 30.0, 0.0])
    want = DecisionLayer(cfg).solve_ref(s0, lo, up)[:2]
    assert want[1]
    assert layer.solve_ref(s0, lo, up)[:2] == pytest.approx(want)


def _horizon_objective(layer, s0, v):
    """Sum_{i=1..N} (v_x,i - v)^2 with v_x,i from an explicit rollout of the tracking model."""
    z0 = np.concatenate([s0, np.zeros(3)])
    return float(np.sum((layer.model.rollout(z0, v, 2.0, N)[1:, 1] - v) ** 2))


def test_horizon_objective_minimises_the_predicted_speed_error():
    layer = DecisionLayer(Config().replace(**{"decision.qp_objective": "horizon"}))
    rng = np.random.default_rng(14)
    for _ in range(100):
        s0 = np.array([rng.uniform(800, 1000), rng.uniform(10, 40), rng.uniform(-2, 2)])
        obj = partial(_horizon_objective, layer, s0)
        ref = minimize_scalar(obj, bracket=(0, 60), method="brent", options={"xtol": 1e-14})
        # the objective is quadratic in v: its exact minimiser from three rollouts
        c2, c1, _ = np.polyfit([0.0, 20.0, 40.0], [obj(0.0), obj(20.0), obj(40.0)], 2)
        v_min = -c1 / (2 * c2)
        assert ref.x == pytest.approx(v_min, abs=1e-5)  # Brent resolves x to ~sqrt(eps)
        v, bad = layer.solve_ref(s0, -INF, INF)[:2]
        assert not bad and v == pytest.approx(v_min, abs=1e-7)
        # with a_x = 0 it is the current speed (docs/design.md §3.1 row 3: the objectives agree)
        flat = np.array([s0[0], s0[1], 0.0])
        assert layer.solve_ref(flat, -INF, INF)[0] == pytest.approx(s0[1], abs=1e-9)
        # with a bound: the projection of that minimiser onto [L, U]
        cap = s0[0] + rng.uniform(5, 150)
        v_c, _ = layer.solve_ref(s0, -INF, np.full(N, cap))[:2]
        z0 = np.concatenate([s0, np.zeros(3)])
        p0, p1 = (layer.model.rollout(z0, u, 2.0, N)[1:, 0] for u in (0.0, 1.0))
        big_u = np.min((cap - 0.5 - p0)[1:] / (p1 - p0)[1:])
        assert v_c == pytest.approx(min(v_min, big_u), abs=1e-7)


def test_current_objective_tracks_the_current_speed():
    layer = DecisionLayer(Config().replace(**{"decision.qp_objective": "current"}))
    s0 = np.array([900.0, 27.3, 1.5])
    assert layer.solve_ref(s0, -INF, INF)[:2] == (27.3, False)


# ----------------------------------------------------------------------------- decide()


@pytest.fixture(scope="module")
def rules():
    cfg = Config()
    return {p: build_planner(cfg, p, 2).rules for p in ("proposed", "dmpc", "rmpc")}


def test_planner_rules_follow_spec_table_6(rules):
    assert (rules["proposed"].gap_fail_speed, rules["proposed"].clamp_negative) == (0.0, True)
    for p in ("dmpc", "rmpc"):
        assert (rules[p].gap_fail_speed, rules[p].clamp_negative) == (-10.0, False)


class _Spy:
    """Records the (lo, up) that decide() hands to solve_ref."""

    def __init__(self, layer):
        self.calls = []
        self._orig = layer.solve_ref
        layer.solve_ref = self

    def __call__(self, s0, lo, up):
        self.calls.append((np.array(lo), np.array(up)))
        return self._orig(s0, lo, up)


def _occ(x0, x1, v0=30.0, v1=30.0):
    return np.stack([_box(x0, v0, -0.5, 1.0), _box(x1, v1, -0.5, 1.0)])


def _ev(x, y=2.0, v=30.0, a=0.0):
    return np.array([x, y, 0.0, v, a])


@pytest.mark.parametrize("x_ev,case", [
    (905.0, AHEAD), (890.0, AHEAD),  # x_0 <= x: ahead (a tie counts as ahead)
    (840.0, BEHIND), (850.0, BEHIND),  # x <= x_1: behind (a tie counts as behind, §9 #11)
    (870.0, BETWEEN),
])
def test_vt2_case_is_chosen_by_positions_and_sets_the_bounds(rules, x_ev, case):
    layer = DecisionLayer(Config())
    spy = _Spy(layer)
    sv_x = np.array([890.0, 850.0])
    occ = _occ(*sv_x)
    d = layer.decide(_ev(x_ev), sv_x, occ, rules["dmpc"])
    assert d.gap_case == case
    (lo1, up1), (lo2, up2) = spy.calls  # VT1 first, then VT2
    assert np.all(lo1 == -np.inf) and np.all(up1 == layer.up_vt1)
    assert layer.up_vt1 == 1000.0 - 23.0  # code: x_ter - 23 (then - d_min in the QP)
    paper = DecisionLayer(Config(variant="paper"))
    assert paper.up_vt1 == 1000.0 - 4.3  # paper: x_ter - l_veh
    if case == AHEAD:
        np.testing.assert_array_equal(lo2, occ[0, 1:, 1])
        assert np.all(up2 == np.inf)
    elif case == BEHIND:
        assert np.all(lo2 == -np.inf)
        np.testing.assert_array_equal(up2, occ[1, 1:, 0])
    else:
        np.testing.assert_array_equal(lo2, occ[1, 1:, 1])
        np.testing.assert_array_equal(up2, occ[0, 1:, 0])


def _between_occ(min_gap):
    """Leader box lower edge and follower box upper edge with gaps of 6 m, min_gap at i=7."""
    up = 930.0 + 7.5 * np.arange(N + 1)
    gap = np.full(N + 1, 6.0)
    gap[7] = min_gap
    occ = np.zeros((2, N + 1, 2))
    occ[0, :, 0], occ[0, :, 1] = up, up + 8.6
    occ[1, :, 1] = up - gap
    occ[1, :, 0] = occ[1, :, 1] - 8.6
    return occ


@pytest.mark.parametrize("min_gap,fails", [(1.0, True), (0.25, True), (1.25, False)])
def test_between_gap_check(rules, min_gap, fails):
    sv_x = np.array([934.3, 915.0])
    occ = _between_occ(min_gap)
    assert np.min(occ[0, 1:, 0] - occ[1, 1:, 1]) == min_gap
    for name, sentinel in (("proposed", 0.0), ("dmpc", -10.0), ("rmpc", -10.0)):
        layer = DecisionLayer(Config())
        spy = _Spy(layer)
        d = layer.decide(_ev(925.0), sv_x, occ, rules[name])
        assert d.gap_case == BETWEEN
        if fails:
            assert d.ref[VT2] == sentinel and len(spy.calls) == 1  # VT2's QP is not solved
        else:
            assert len(spy.calls) == 2 and d.ref[VT2] != sentinel


def test_literal_clearance_uses_half_a_vehicle_more(rules):
    box = DecisionLayer(Config())
    lit = DecisionLayer(Config().replace(**{"decision.clearance": "literal"}))
    assert box.margin == 0.5
    assert lit.margin == pytest.approx(0.5 + 4.3 / 2)
    s0 = np.array([905.0, 30.0, 0.0])
    lo = _box(890.0, 30.0, -0.5, 1.0)[1:, 1]
    v_box, _ = box.solve_ref(s0, lo, INF)[:2]
    v_lit, _ = lit.solve_ref(s0, lo, INF)[:2]
    beta = box.model.pos_rows @ s0
    a = box.model.alpha
    assert v_lit == pytest.approx(np.max((lo + 0.5 + 2.15 - beta)[1:] / a[1:]), abs=1e-9)
    assert v_box == pytest.approx(np.max((lo + 0.5 - beta)[1:] / a[1:]), abs=1e-9)
    assert v_lit > v_box
    # the gap check scales with the same margin: 2 (d_min + l/2) = 5.3 m
    sv_x = np.array([934.3, 915.0])
    occ = _between_occ(5.0)
    assert box.decide(_ev(925.0), sv_x, occ, rules["dmpc"]).ref[VT2] != -10.0
    assert lit.decide(_ev(925.0), sv_x, occ, rules["dmpc"]).ref[VT2] == -10.0


def test_vt1_unavailable_once_the_front_reaches_the_lane_end(rules):
    cfg = Config().replace(**{"vehicle.length_m": 4.0})  # x + l/2 = 1000 exactly at x = 998
    layer = DecisionLayer(cfg)
    sv_x = np.array([960.0, 930.0])
    occ = _occ(*sv_x)
    before = layer.decide(_ev(997.75, v=5.0), sv_x, occ, rules["dmpc"])
    assert np.all(np.isfinite(before.cost)) and before.mu[VT1] > 0
    for x in (998.0, 1010.0):
        d = layer.decide(_ev(x, v=5.0), sv_x, occ, rules["dmpc"])
        assert d.ref[VT1] == -10.0
        assert np.all(np.isnan(d.cost))
        np.testing.assert_array_equal(d.mu, [0.0, 1.0])
        assert d.maneuver == VT2 and d.y_ref == 6.0 and d.v_ref == d.ref[VT2]


def test_behind_sv1_forces_vt2(rules):
    layer = DecisionLayer(Config())
    sv_x = np.array([890.0, 850.0])
    occ = _occ(*sv_x)
    d = layer.decide(_ev(849.0), sv_x, occ, rules["proposed"])
    np.testing.assert_array_equal(d.mu, [0.0, 1.0])
    assert d.maneuver == VT2 and d.v_ref == d.ref[VT2] and d.y_ref == 6.0
    assert np.all(np.isfinite(d.cost)) and d.cost[VT1] < d.cost[VT2]  # VT1 would have won
    # at x = x_1 exactly: the BEHIND bounds, but no override
    d = layer.decide(_ev(850.0), sv_x, occ, rules["proposed"])
    assert d.gap_case == BEHIND and d.maneuver == VT1 and d.mu[VT1] > 0.5


def test_proposed_clamps_negative_speeds_dmpc_keeps_them(rules):
    layer = DecisionLayer(Config())
    # VT2 behind a stopped SV1 just ahead, VT1 with the lane end 10 m ahead at 30 m/s
    sv_x = np.array([1030.0, 997.0])
    occ = np.stack([_box(1030.0, 0.0), _box(997.0, 0.0)])
    x_ev = _ev(985.0, v=30.0)
    raw = layer.decide(x_ev, sv_x, occ, rules["dmpc"])
    assert raw.ref[VT1] < 0 and raw.ref[VT2] < 0
    clamped = layer.decide(x_ev, sv_x, occ, rules["proposed"])
    np.testing.assert_array_equal(clamped.ref, [0.0, 0.0])


def test_mu_is_a_distribution_and_the_maneuver_its_argmax(rules):
    layer = DecisionLayer(Config())
    rng = np.random.default_rng(15)
    for _ in range(300):
        x = rng.uniform(820, 1005)
        sv_x = np.sort(rng.uniform(780, 1000, 2))[::-1]
        occ = np.stack([_box(sv_x[0], rng.uniform(20, 40), -0.5, 1.0),
                        _box(sv_x[1], rng.uniform(20, 40), -0.5, 1.0)])
        x_ev = _ev(x, y=rng.uniform(2, 6), v=rng.uniform(10, 40), a=rng.uniform(-2, 2))
        for r in rules.values():
            d = layer.decide(x_ev, sv_x, occ, r)
            assert d.mu.sum() == pytest.approx(1.0, abs=1e-12)
            assert np.all((d.mu >= 0) & (d.mu <= 1))
            assert d.maneuver == (VT2 if x < sv_x[1] else int(np.argmax(d.mu)))
            assert d.v_ref == d.ref[d.maneuver] and d.y_ref == (2.0, 6.0)[d.maneuver]
            if np.all(np.isfinite(d.cost)):
                assert d.mu[VT1] / d.mu[VT2] == pytest.approx(
                    np.sqrt(d.cost[VT2] / d.cost[VT1]), rel=1e-9) or x < sv_x[1]


def test_probability_tie_goes_to_vt1(rules, monkeypatch):
    layer = DecisionLayer(Config())
    monkeypatch.setattr(layer, "cost", lambda *a: 1.0)
    sv_x = np.array([890.0, 850.0])
    d = layer.decide(_ev(870.0), sv_x, _occ(*sv_x), rules["dmpc"])
    np.testing.assert_array_equal(d.mu, [0.5, 0.5])
    assert d.maneuver == VT1


@pytest.mark.parametrize("integral", ["sum", "trapezoid"])
def test_maneuver_cost_formula(integral):
    cfg = Config().replace(**{"decision.cost_integral": integral})
    layer = DecisionLayer(cfg)
    s0, lat0 = np.array([900.0, 28.0, 0.7]), np.array([2.3, 0.4, -0.2])
    v_ref, y_ref = 31.0, 6.0
    z = layer.model.rollout(np.concatenate([s0, lat0]), v_ref, y_ref, N)
    w = np.full(N + 1, 0.25)
    if integral == "sum":
        w = np.ones(N + 1)
        w[0] = 0.0  # paper: i = 1..N
    else:
        w[[0, -1]] = 0.125  # trapezoid over t = 0..5 s
    want = (0.1 * w @ z[:, 2] ** 2 + 0.1 * w @ z[:, 5] ** 2 + 0.7 * (v_ref - 28.0) ** 2
            + 0.1 * (y_ref - 2.3) ** 2 + 1e-4)
    assert layer.cost(s0, lat0, v_ref, y_ref, 28.0, 2.3) == pytest.approx(want, rel=1e-12)


def test_the_authors_qp_layout_agrees_with_the_closed_form_where_feasible():
    """qp_solver = "opti" (IPOPT on the authors' NLP, docs/design.md §3.3) on feasible
    instances: its point is feasible to IPOPT's default constr_viol_tol (1e-4), never better
    than the closed form's optimum, and within 1 cm of it in position units (IPOPT's interior
    point stops short of active bounds; with the authors' 1e6 placeholders measured up to
    4.6 mm over 400 instances, 2e-8 m at the median).
    Infeasible instances are flagged by both (their points then differ by design:
    tests/test_reference.py)."""
    cfg = Config()
    exact, opti = DecisionLayer(cfg), DecisionLayer(cfg.replace(**{"decision.qp_solver": "opti"}))
    alpha = exact.model.alpha
    rng = np.random.default_rng(21)
    n_feasible = n_infeasible = 0
    while n_feasible < 60 or n_infeasible < 5:
        s0, lo, up = _realistic(rng)
        v, bad, status = exact.solve_ref(s0, lo, up)
        v_o, bad_o, status_o = opti.solve_ref(s0, lo, up)
        assert bad_o == bad, (status, status_o)
        if bad:
            n_infeasible += 1
            assert status_o == "Infeasible_Problem_Detected"
            continue
        n_feasible += 1
        assert status == "solved" and status_o == "Solve_Succeeded"
        pos = alpha * v_o + exact.model.pos_rows @ s0
        assert np.all(pos >= lo + 0.5 - 1e-4) and np.all(pos <= up - 0.5 + 1e-4)
        if np.all(pos >= lo + 0.5) and np.all(pos <= up - 0.5):  # strictly feasible
            assert (s0[1] - v_o) ** 2 >= (s0[1] - v) ** 2 - 1e-9
        assert np.max(alpha * abs(v_o - v)) <= 0.01
