"""IA-BMPC baseline (mcjax.planners.branch; docs/design.md §2.7, §3.6)."""

import math

import numpy as np
import pandas as pd
import pytest

import mcjax.planners.nmpc as nmpc_mod
from mcjax.config import Config, ConfigError
from mcjax.dynamics import ev_step
from mcjax.episode import run_episode
from mcjax.planners import Observation, build_planner, get_spec
from mcjax.planners.branch import (
    MODES,
    BranchNMPC,
    BranchPlanner,
    accel_margin,
    ev_constant_velocity,
    front_max_accel,
    mode_groups,
    mode_probabilities,
    order_speed,
    predict_modes,
    safety_speed,
    sv_tracking_affine,
    sv_weights,
    terminal_order,
)
from mcjax.traffic.phase import episode_slice, traffic_batch


def _obs(x, sv_x, sv_v, occ=None, k=0):
    """What the episode loop hands a planner at step k (SVs at the lane-2 centre)."""
    sv_x = np.asarray(sv_x, float)
    return Observation(k, np.asarray(x, float), sv_x, np.asarray(sv_v, float),
                       np.full(sv_x.shape, 6.0), occ)


SPEC = get_spec("ia-bmpc")
VB_X0 = [815.0, 772.5]  # Section V-B / Table II row 2: SV0 starts at 815 m


# The NLP's formulation is checked on IPOPT's solutions, which meet every constraint to
# 1e-6 (the default branch.solver = "sqp" accepts plans feasible to branch.sqp_tol;
# tests/test_branch_sqp.py checks it against these)
IPOPT = {"branch.solver": "ipopt"}


@pytest.fixture(scope="module")
def vb_cfg():
    return Config().replace(**{"scenario.sv_x0_m": VB_X0, **IPOPT})


@pytest.fixture(scope="module")
def vb_traffic(vb_cfg):
    return episode_slice(traffic_batch(vb_cfg, [0]), 0)


@pytest.fixture(scope="module")
def vb_planner(vb_cfg):
    return BranchPlanner(vb_cfg, vb_cfg.scenario.n_svs)


@pytest.fixture(scope="module")
def vb_episode(vb_cfg, vb_traffic, vb_planner):
    return run_episode(vb_cfg, "ia-bmpc", vb_traffic, vb_planner, trace=True)


# ----------------------------------------------------------------------------- prediction


def _sv_rollout(p, v, v_r, k_sv, dt, n):
    """Independent loop of the SV tracking model a = -K (v - v_r) (docs/design.md §2.7.2)."""
    out = []
    for _ in range(n):
        a = -k_sv * (v - v_r)
        p, v = p + dt * v + 0.5 * dt * dt * a, v + dt * a
        out.append(p)
    return np.array(out)


def _sv_speed_rollout(v, v_r, k_sv, dt, n):
    """The same loop's speed after n steps."""
    for _ in range(n):
        v = v + dt * (-k_sv * (v - v_r))
    return v


def _margin_rollout(a_m, cap_s, dt, n):
    """The box margin as the double integrator of Eq. 3 (p+ = p + T v + T^2/2 a,
    v+ = v + T a) driven by a_m for the first cap_s / T steps (every step: cap_s = 0), 0
    after: (offset positions f[n], offset speeds f[n]) at steps 1..n."""
    steps = n if cap_s == 0 else round(cap_s / dt)
    p, v, ps, vs = 0.0, 0.0, [], []
    for k in range(n):
        a = a_m if k < steps else 0.0
        p, v = p + dt * v + 0.5 * dt * dt * a, v + dt * a
        ps.append(p)
        vs.append(v)
    return np.array(ps), np.array(vs)


def _brute_v_opt(p, v, p_e, length, k_sv, dt, v_max, step=1e-3):
    """argmin (v - v_r)^2 over v_r in [0, v_max] with (p^e_i - p^s_i)^2 >= l^2 for all i, by
    a grid search (None when no grid point is feasible)."""
    grid = np.arange(0.0, v_max + step / 2, step)
    c = _sv_rollout(p, v, 0.0, k_sv, dt, len(p_e))
    b = _sv_rollout(p, v, 1.0, k_sv, dt, len(p_e)) - c  # affine in v_r (checked below)
    ps = c[None, :] + grid[:, None] * b[None, :]
    ok = np.all((p_e[None, :] - ps) ** 2 >= length ** 2, axis=1)
    if np.all((p_e - _sv_rollout(p, v, v, k_sv, dt, len(p_e))) ** 2 >= length ** 2):
        return float(np.clip(v, 0.0, v_max))
    if not ok.any():
        return None
    return float(grid[ok][np.argmin((grid[ok] - v) ** 2)])


def test_sv_tracking_model_is_the_affine_map():
    c, b = sv_tracking_affine(800.0, 31.0, 1.0, 0.25, 20)
    for v_r in (0.0, 17.0, 40.0):
        np.testing.assert_allclose(c + b * v_r, _sv_rollout(800.0, 31.0, v_r, 1.0, 0.25, 20),
                                   rtol=0, atol=1e-9)
    assert np.all(b > 0)


@pytest.mark.parametrize("gap,v_ev,v_sv", [
    (10.0, 30.0, 30.0),  # constraint inactive: v_opt = v
    (6.0, 25.0, 30.0),  # SV catches up: yield below v
    (7.0, 28.0, 33.0),
    (5.0, 30.0, 32.0),
    (12.0, 20.0, 35.0),
    (6.0, 25.0, 36.0),  # hard yield, near the v_r = 0 bound
])
def test_v_opt_closed_form_matches_brute_force(gap, v_ev, v_sv):
    cfg = Config()
    n, dt, length = cfg.scenario.horizon, cfg.scenario.dt_s, cfg.vehicle.length_m
    k_sv, v_max = cfg.branch.k_sv, cfg.branch.v_r_max_mps
    p = 800.0
    x_ev = np.array([p + gap, 2.0, 0.0, v_ev, 0.0])
    p_e = ev_constant_velocity(x_ev, dt, n)
    np.testing.assert_allclose(p_e, p + gap + dt * np.arange(1, n + 1) * v_ev)
    c, b = sv_tracking_affine(p, v_sv, k_sv, dt, n)
    got = safety_speed(c, b, p_e, v_sv, length, v_max)
    want = _brute_v_opt(p, v_sv, p_e, length, k_sv, dt, v_max)
    assert want is not None
    assert got == pytest.approx(want, abs=1.5e-3)
    # the closed form is feasible (up to rounding) and, when below v, active
    ps = c + b * got
    assert np.all(p_e - ps >= length - 1e-9)
    if got < v_sv:
        assert np.min(p_e - ps) == pytest.approx(length, abs=1e-9)


def test_v_opt_infeasible_is_clipped_to_zero():
    cfg = Config()
    n, dt = cfg.scenario.horizon, cfg.scenario.dt_s
    x_ev = np.array([802.0, 2.0, 0.0, 30.0, 0.0])  # 2 m ahead: step 1 is unavoidable
    p_e = ev_constant_velocity(x_ev, dt, n)
    c, b = sv_tracking_affine(800.0, 30.0, 1.0, dt, n)
    assert _brute_v_opt(800.0, 30.0, p_e, 4.3, 1.0, dt, 55.0) is None
    assert safety_speed(c, b, p_e, 30.0, 4.3, 55.0) == 0.0


def test_modes_when_ev_behind_are_equal_thirds():
    cfg = Config()
    x_ev = np.array([800.0, 2.0, 0.0, 30.0, 0.0])
    md = predict_modes(cfg, x_ev, np.array([812.0, 780.0]), np.array([31.0, 29.0]))
    np.testing.assert_allclose(md.v_modes[0], [31.0, 31.0, 31.0])
    np.testing.assert_allclose(md.prob[0], [1 / 3] * 3)
    np.testing.assert_allclose(md.pos[0, 0], _sv_rollout(812.0, 31.0, 31.0, 1.0, 0.25, 20))
    # SV 1 is behind the EV: v_slow = min(v_opt, v_keep)/2
    assert md.v_modes[1, 2] == pytest.approx(0.5 * min(md.v_modes[1, 0], md.v_modes[1, 1]))


def test_mode_probabilities_formula():
    p_e = np.full(4, 0.0)
    pos = np.array([[10.0, 10, 10, 10], [1.0, 1, 10, 10], [10.0, 10, 10, 10]])
    prob, risk = mode_probabilities(pos, p_e, np.array([20.0, 30.0, 10.0]), 30.0, 4.3, 1e-6,
                                    55.0)
    np.testing.assert_allclose(risk, [0.0, 0.5, 0.0])
    d = (np.array([20.0, 30.0, 10.0]) - 30.0) ** 2 / 55.0 ** 2
    lik = (d + risk ** 2 + 1e-3) ** -0.5
    np.testing.assert_allclose(prob, lik / lik.sum())
    # the boundary counts as risk (the reference's IPOPT lands a hair inside)
    _, r2 = mode_probabilities(np.array([[4.3, 9.0]]), np.zeros(2), np.array([1.0]), 1.0, 4.3,
                               1e-6, 55.0)
    assert r2[0] == 0.5


def test_sv_weights_two_svs_and_generalisation():
    w = sv_weights(0.0, 6.0, np.array([3.0, -12.0]), 6.0)
    np.testing.assert_allclose(w, [12 / 15, 3 / 15])  # w_0 = D_1/(D_0 + D_1)
    w3 = sv_weights(0.0, 6.0, np.array([2.0, -4.0, 8.0]), 6.0)
    np.testing.assert_allclose(w3, np.array([1 / 2, 1 / 4, 1 / 8]) / (7 / 8))
    np.testing.assert_allclose(sv_weights(1.0, 6.0, np.array([1.0, 5.0]), 6.0), [1.0, 0.0])


# ----------------------------------------------------------------------------- branch NMPC


def _point_box_distance(px, py, x_lo, x_hi, y_lo, y_hi):
    dx = max(x_lo - px, 0.0, px - x_hi)
    dy = max(y_lo - py, 0.0, py - y_hi)
    return math.hypot(dx, dy)


def _lane_end_floor(x, cfg):
    """The lane-end corner written out: from the road's lower edge to w_lane + clear,
    a logistic in x centred lead metres before x_ter with the configured scale."""
    br, sc = cfg.branch, cfg.scenario
    z = (x - (sc.x_ter_m - br.lane_end_lead_m)) / br.lane_end_scale_m
    return br.road_y_m[0] + (sc.lane_width_m + br.lane_end_clear_m - br.road_y_m[0]) / (
        1 + math.exp(-z))


def _check_branch_constraints(cfg, x0, sv_x, sv_v, sol, info):
    """Every branch's plan against its own SV-mode boxes, the road, the lane end and the
    bounds, recomputed independently of the NLP; what may be violated, and by how much, is
    exactly what the trace says was relaxed."""
    c, br = cfg.nmpc, cfg.branch
    n, dt, length = c.horizon, cfg.scenario.dt_s, cfg.vehicle.length_m
    y_lo, y_hi = cfg.reachability.occupancy_y_m
    md = predict_modes(cfg, x0, sv_x, sv_v)
    nb, ks = 3 * len(sv_x), br.shared_steps
    assert sol.x.shape == (nb, 5, n + 1) and sol.u.shape == (nb, 2, n)
    np.testing.assert_array_equal(sol.u[:, :, :ks], np.broadcast_to(sol.u[:1, :, :ks],
                                                                     (nb, 2, ks)))
    # the hard set: each SV's most likely mode; none on a rescued step (level 2)
    hard = np.zeros((len(sv_x), 3), bool)
    if info["relax_level"] < 2:
        hard[np.arange(len(sv_x)), np.argmax(md.prob, axis=1)] = True
    np.testing.assert_array_equal(sol.hard, hard.reshape(-1))
    assert info["relax_level"] == sol.level
    worst_pen, worst_acc, orders = 0.0, 0.0, 0
    for b in range(nb):
        s, m = divmod(b, 3)
        centre = _sv_rollout(sv_x[s], sv_v[s], md.v_modes[s, m], br.k_sv, dt, n)
        grow = length + _margin_rollout(br.accel_margin_mps2, br.accel_margin_cap_s, dt, n)[0]
        np.testing.assert_allclose(sol.boxes[b, :, 0], centre - grow, atol=1e-9)
        np.testing.assert_allclose(sol.boxes[b, :, 1], centre + grow, atol=1e-9)
        xs, us = sol.x[b], sol.u[b]
        np.testing.assert_allclose(xs[:, 0], x0)
        # the terminal order: the SV's speed at step Np in its mode plus the margin's rate
        v_ref = _sv_speed_rollout(sv_v[s], md.v_modes[s, m], br.k_sv, dt, n)
        if br.order_margin:
            v_ref += _margin_rollout(br.accel_margin_mps2, br.accel_margin_cap_s, dt, n)[1][-1]
        assert sol.v_end[b] == pytest.approx(v_ref, abs=1e-9)
        if sol.order[b] and (sol.level == 0 or (sol.level == 1 and sol.hard[b])):
            assert xs[3, -1] >= v_ref - 1e-6, (b, xs[3, -1], v_ref)
            orders += 1
        for k in range(n):
            np.testing.assert_allclose(xs[:, k + 1], ev_step(xs[:, k], us[:, k], dt,
                                                             cfg.vehicle.lf_m,
                                                             cfg.vehicle.lr_m), atol=1e-6)
            px, py = xs[0, k + 1], xs[1, k + 1]
            d = _point_box_distance(px, py, *sol.boxes[b, k], y_lo, y_hi)
            pen = max(c.d_min_m - d, 0.0)
            if sol.hard[b]:
                assert pen <= 1e-6, (b, k, d)  # never relaxed
            worst_pen = max(worst_pen, pen)
            assert pen <= sol.slack[b, k] + 1e-6, (b, k, pen, sol.slack[b, k])
            assert br.road_y_m[0] - 1e-6 <= py <= br.road_y_m[1] + 1e-6
            assert py >= _lane_end_floor(px, cfg) - 1e-6, (b, k, px, py)
            if px >= cfg.scenario.x_ter_m:
                assert py >= cfg.scenario.lane_width_m  # the metric's lane-end rule
            assert c.v_bounds_mps[0] - 1e-6 <= xs[3, k + 1] <= c.v_bounds_mps[1] + 1e-6
            a = xs[4, k + 1]
            assert br.accel_emergency_mps2 - 1e-6 <= a <= c.a_bounds_mps2[1] + 1e-6
            worst_acc = max(worst_acc, c.a_bounds_mps2[0] - a)
            assert c.a_bounds_mps2[0] - a <= sol.accel_slack[b, k] + 1e-6
            assert abs(us[0, k]) <= c.delta_max_rad + 1e-9
    # the trace reports the relaxations (as large as the violations they permit)
    assert info["relax_keepout_m"] >= worst_pen - 1e-6
    assert info["relax_comfort_mps2"] >= worst_acc - 1e-6
    relaxed = info["relax_keepout_m"] > 1e-6
    assert (info["relax_branch"] != "") == relaxed
    if relaxed:
        b = [f"sv{s}_{m}" for s in range(len(sv_x)) for m in MODES].index(info["relax_branch"])
        assert not sol.hard[b]
        assert sol.level >= 1
    if info["relax_level"] == 0:  # level 0: no keep-out relaxed
        assert worst_pen <= 1e-6
    if sol.fallback_x is not None:  # the lane-1 braking branch, while kept
        fx = sol.fallback_x
        assert np.all(fx[1, 1:] <= y_lo - c.d_min_m + 1e-6)
        v_end, x_end = fx[3, -1], fx[0, -1]
        assert x_end + v_end ** 2 / (2 * br.fallback_brake_mps2) <= cfg.scenario.x_ter_m + 1e-4
    return orders


@pytest.mark.parametrize("scenario", ["V-B", "default"])
def test_every_step_satisfies_every_branch_constraints(scenario, vb_cfg):
    """A whole episode, relaxed steps included: the applied plan is the reported branch's,
    and every branch meets its constraints up to exactly the trace's relaxations."""
    cfg = vb_cfg if scenario == "V-B" else Config().replace(**IPOPT)
    tr = episode_slice(traffic_batch(cfg, [0]), 0)
    pl = build_planner(cfg, "ia-bmpc", 2)
    pl.reset()
    x = np.array(cfg.scenario.ev_init, float)
    checked, orders = 0, 0
    for k in range(30):
        plan = pl.plan(_obs(x, tr.sv_x[k], tr.sv_v[k]))
        if plan.nmpc.success:
            orders += _check_branch_constraints(cfg, x, tr.sv_x[k], tr.sv_v[k], pl.last,
                                                plan.info)
            r = pl.last.report
            assert plan.info["branch"] == pl.names[r]
            assert r == int(np.argmax(pl.last.cost_weight))
            np.testing.assert_allclose(plan.x_pred, pl.last.x[r])
            checked += 1
        else:
            assert plan.nmpc.fallback in ("shift_previous", "emergency_brake")
        x = ev_step(x, plan.u0, cfg.scenario.dt_s, cfg.vehicle.lf_m, cfg.vehicle.lr_m)
    assert checked >= 20
    if scenario == "default":  # ahead of SV 0 in lane 2: the terminal order was checked
        assert orders > 0


def test_relaxation_follows_its_order(vb_cfg):
    """With every keep-out hard (soft_penalty = 0) a step has one level; by default a
    second level relaxes only the less likely modes, never the most likely ones."""
    hard = BranchNMPC(vb_cfg.replace(**{"branch.soft_penalty": 0.0}), 2)
    soft = BranchNMPC(vb_cfg, 2)
    assert hard._levels(None) == 1 and soft._levels(None) == 3
    no_rescue = BranchNMPC(vb_cfg.replace(**{"branch.rescue_penalty": 0.0}), 2)
    assert no_rescue._levels(None) == 2
    x = np.array(vb_cfg.scenario.ev_init, float)
    md = predict_modes(vb_cfg, x, np.array(VB_X0), np.array([30.0, 30.0]))
    cen = md.pos[:, :, :vb_cfg.nmpc.horizon].reshape(6, -1)
    boxes = np.stack([cen - 4.3, cen + 4.3], -1)
    most_likely = np.array([1, 0, 0, 1, 0, 0], bool)
    prob = (30.0, boxes, np.ones(6) / 6, np.ones(6), most_likely, False, np.zeros(6),
            np.zeros(6))
    lvl0, lvl1 = soft._args(x, prob, 0), soft._args(x, prob, 1)
    for b in range(6):
        sig = soft.layout[("sig", b)]
        assert np.all(lvl0["ubx"][sig] == 0.0)  # level 0: every keep-out hard
        assert np.all(lvl1["ubx"][sig] == (0.0 if prob[4][b] else np.inf))
    # level 2 (the rescue): every keep-out soft, the most likely modes at rescue_penalty,
    # the others at their own penalty, the braking branch off; the road as at level 0
    prob_fb = prob[:5] + (True,) + prob[6:]
    lvl2 = soft._args(x, prob_fb, 2)
    for b in range(6):
        assert np.all(lvl2["ubx"][soft.layout[("sig", b)]] == np.inf)
    nx = 5 + 1 + 6
    pen2 = lvl2["p"][nx:nx + 6]
    np.testing.assert_array_equal(pen2, np.where(most_likely, vb_cfg.branch.rescue_penalty,
                                                 1.0))
    assert lvl2["p"][-1] == 0.0 and soft._args(x, prob_fb, 0)["p"][-1] == 1.0
    for k in (soft.layout[("x", 0)],):
        np.testing.assert_array_equal(lvl2["lbx"][k], lvl0["lbx"][k])
        np.testing.assert_array_equal(lvl2["ubx"][k], lvl0["ubx"][k])


@pytest.mark.parametrize("a0", [-3.0, 0.0, 2.5])
def test_front_max_accel_is_the_plant_at_full_acceleration(a0):
    """Against the plant: RK4 with the jerk that reaches a_max within the first step, then
    none, from a turning state (p_x' = v, so the heading does not change p_x)."""
    cfg = Config()
    x = np.array([900.0, 3.0, 0.05, 28.0, a0])
    dt, a_max = cfg.scenario.dt_s, cfg.nmpc.a_bounds_mps2[1]
    xs = []
    for k in range(10):
        eta = (a_max - x[4]) / dt if k == 0 else 0.0
        x = ev_step(x, np.array([0.02, eta]), dt, cfg.vehicle.lf_m, cfg.vehicle.lr_m)
        xs.append(x[0])
    np.testing.assert_allclose(front_max_accel(cfg, np.array([900.0, 3.0, 0.05, 28.0, a0]),
                                               10), xs, rtol=0, atol=1e-9)


@pytest.mark.parametrize("cap_s", [0.0, 1.5, 0.75])
def test_accel_margin_is_the_double_integrator_out_accelerating_its_mode(cap_s):
    """The margin and its rate against Eq. 3's double integrator driven by a_m for cap_s,
    then coasting; cap 0: a_m t^2 / 2 and a_m t over the whole horizon."""
    cfg = Config().replace(**{"branch.accel_margin_cap_s": cap_s,
                              "branch.accel_margin_mps2": 1.2})
    dt, n = cfg.scenario.dt_s, 12
    m, r = accel_margin(cfg, dt * np.arange(1, n + 1))
    pm, vm = _margin_rollout(1.2, cap_s, dt, n)
    np.testing.assert_allclose(m, pm, rtol=0, atol=1e-12)
    np.testing.assert_allclose(r, vm, rtol=0, atol=1e-12)
    if cap_s == 0:
        t = dt * n
        assert m[-1] == pytest.approx(0.6 * t * t) and r[-1] == pytest.approx(1.2 * t)


@pytest.mark.parametrize("order_margin,cap_s", [(True, 0.0), (True, 1.0), (False, 0.0)])
def test_order_speed_is_the_mode_speed_at_the_horizon_plus_the_margin_rate(order_margin,
                                                                           cap_s):
    """Against the SV tracking loop run for Np steps, plus (order_margin) the box front's
    extra speed from the double integrator; false: the mode speed alone."""
    cfg = Config().replace(**{"branch.order_margin": order_margin,
                              "branch.accel_margin_cap_s": cap_s})
    br, dt, n = cfg.branch, cfg.scenario.dt_s, 10
    sv_v = np.array([31.0, 27.5])
    v_modes = np.array([[29.0, 31.0, 14.5], [27.5, 27.5, 27.5]])
    got = order_speed(cfg, sv_v, v_modes, n)
    extra = _margin_rollout(br.accel_margin_mps2, cap_s, dt, n)[1][-1] if order_margin else 0.0
    for s in range(2):
        for j in range(3):
            ref = _sv_speed_rollout(sv_v[s], v_modes[s, j], br.k_sv, dt, n) + extra
            assert got[s, j] == pytest.approx(ref, abs=1e-12)
    if order_margin:  # a_m t_c, or a_m N T without a cap
        assert extra == pytest.approx(br.accel_margin_mps2 * (cap_s or n * dt))


def test_terminal_order_only_where_the_ev_can_stay_ahead():
    """By hand: the EV in lane 2, 6 m ahead of SV 0 and 40 m ahead of SV 1. SV 0's keep box
    front ends exactly d_min behind the EV's farthest reach at its last step (reachable);
    its opt box 1 mm further at one step (not); its slow box far behind; SV 1 ahead of the
    EV (no order at all). order_reachable = false: every branch of SV 0."""
    cfg = Config()
    x = np.array([930.0, 4.5, 0.0, 30.0, 0.0])
    n, d_min = 10, cfg.nmpc.d_min_m
    dt, a_max = cfg.scenario.dt_s, cfg.nmpc.a_bounds_mps2[1]
    # the farthest reach by hand: a ramps 0 -> a_max over the first step, then stays
    t = dt * np.arange(1, n + 1)
    s1, v1 = 30 * dt + a_max * dt ** 2 / 6, 30 + a_max * dt / 2
    reach = 930 + s1 + v1 * (t - dt) + a_max * (t - dt) ** 2 / 2
    hi = np.empty((6, n))
    hi[0] = reach - d_min - 0.5  # opt: half a metre behind the reach ...
    hi[0, 4] = reach[4] - d_min + 1e-3  # ... but 1 mm too far at step 5
    hi[1] = np.minimum(reach - d_min - 1.0, 924.0 + 4.3 + 30 * t)
    hi[1, -1] = reach[-1] - d_min - 1e-9  # keep: just reachable at the last step
    hi[2] = 900.0 + 15 * t
    hi[3:] = 975.0 + 30 * t[None, :]
    boxes = np.stack([hi - 8.6, hi], axis=-1)
    sv_x = np.array([924.0, 970.0])
    np.testing.assert_array_equal(terminal_order(cfg, x, sv_x, boxes), [0, 1, 1, 0, 0, 0])
    old = cfg.replace(**{"branch.order_reachable": False})
    np.testing.assert_array_equal(terminal_order(old, x, sv_x, boxes), [1, 1, 1, 0, 0, 0])
    # in lane 1 (below the commit height) no order either way
    low = np.array([930.0, 3.5, 0.0, 30.0, 0.0])
    assert not terminal_order(cfg, low, sv_x, boxes).any()
    assert not terminal_order(old, low, sv_x, boxes).any()


def test_every_constraint_row_has_its_family(vb_planner):
    """Counted by hand from docs/design.md §2.7.5 and §3.6: per mode branch and step 5
    dynamics rows, 3 keep-out rows (the dual pair and 1'lambda >= 1), the comfort bound and
    the lane end; per mode branch one terminal order; the braking branch per step 5
    dynamics rows, comfort, lane end and lane 1, and one stop row."""
    nm = vb_planner.nmpc
    n, nb = nm.np_, nm.n_branches
    assert len(nm.row_family) == len(nm.lbg)
    count: dict = {}
    for fam, b in nm.row_family:
        count[fam, b] = count.get((fam, b), 0) + 1
    want = {}
    for b in range(nb):
        want.update({("dynamics", b): 5 * n, ("keepout", b): 3 * n, ("comfort", b): n,
                     ("lane_end", b): n, ("order", b): 1})
    want.update({("dynamics", "fb"): 5 * n, ("comfort", "fb"): n, ("lane_end", "fb"): n,
                 ("fallback_lane1", "fb"): n, ("fallback_stop", "fb_stop"): 1})
    assert count == want
    # the order rows are the terminal rows, the stop row the fallback's
    assert [i for i, (f, _) in enumerate(nm.row_family) if f == "order"] == [
        int(nm._rows[("term", b)][0, 0]) for b in range(nb)]
    assert [i for i, (f, _) in enumerate(nm.row_family) if f == "fallback_stop"] == [
        int(nm._rows["fb_stop"][0, 0])]


def _stop_x(cfg, x, v):
    """Where the EV at x, v stops: constant speed over the shared steps, then braking at
    ``branch.fallback_brake_mps2`` (docs/design.md §3.6, "a way out kept reachable")."""
    br = cfg.branch
    return x + v * br.shared_steps * cfg.scenario.dt_s + v * v / (2 * br.fallback_brake_mps2)


@pytest.mark.parametrize("v", [20.0, 30.0, 38.0])
def test_braking_branch_is_kept_exactly_while_the_ev_can_stop_before_the_lane_end(vb_planner,
                                                                                  v):
    """The lane-1 braking branch is offered while the EV, below the commit height, can still
    stop before the lane end (the rule keeps a 1 m margin): offered at a stop 1.5 m short of
    x_ter, withdrawn at a stop 0.5 m past it, and never above the commit height. Moving the
    margin by more than ~1 m either way flips one of the two."""
    cfg, x_ter = vb_planner.cfg, vb_planner.cfg.scenario.x_ter_m
    commit = cfg.branch.fallback_commit_y_m
    d = _stop_x(cfg, 0.0, v)
    for stop, kept in ((x_ter - 1.5, True), (x_ter + 0.5, False), (x_ter - 60.0, True),
                       (x_ter + 30.0, False)):
        x = np.array([stop - d, 2.0, 0.0, v, 0.0])
        assert _stop_x(cfg, x[0], v) == pytest.approx(stop, abs=1e-9)
        assert vb_planner.fallback_available(x) is kept, (v, stop - x_ter)
        x[1] = commit - 1e-6
        assert vb_planner.fallback_available(x) is kept
        x[1] = commit + 1e-6  # committed to the lane change: no way back
        assert vb_planner.fallback_available(x) is False


@pytest.mark.parametrize("v", [20.0, 30.0, 38.0])
def test_braking_branch_offered_at_its_limit_is_feasible(vb_cfg, vb_planner, v):
    """At the last state where the rule still offers it (the EV stops 1.5 m short of the
    lane end at ``branch.fallback_brake_mps2``, within the comfort bound), the braking branch
    is part of a level-0 solution with no comfort relaxation: the branch in lane 1 clear of
    the lane-2 boxes and able to stop before x_ter (docs/design.md §3.6). An NLP that lets
    the branch stop past x_ter fails the stop check; one that demands stopping earlier than
    the rule assumes needs harder than comfortable braking (below ``nmpc.a_bounds_mps2[0]``,
    down to ``branch.accel_emergency_mps2``)."""
    pl = vb_planner
    pl.reset()
    x_ter = vb_cfg.scenario.x_ter_m
    assert vb_cfg.branch.fallback_brake_mps2 <= -vb_cfg.nmpc.a_bounds_mps2[0]  # the premise
    x = np.array([x_ter - 1.5 - _stop_x(vb_cfg, 0.0, v), 2.0, 0.0, v, 0.0])
    assert pl.fallback_available(x)
    sv_x = np.array([x[0] - 10.0, x[0] - 50.0])  # lane 2 behind the EV: the SVs allow both
    plan = pl.plan(_obs(x, sv_x, np.array([30.0, 30.0])))
    assert plan.nmpc.success and plan.info["fallback_branch"]
    sol = pl.last
    assert sol.level == 0 and sol.fallback_x is not None
    assert plan.info["relax_comfort_mps2"] <= 1e-6 and plan.nmpc.fallback == ""
    fx = sol.fallback_x
    # comfortable braking suffices (relax_comfort_mps2 covers the mode branches only)
    assert fx[4, 1:].min() >= vb_cfg.nmpc.a_bounds_mps2[0] - 1e-6
    assert np.all(fx[1, 1:] <= vb_cfg.reachability.occupancy_y_m[0] - vb_cfg.nmpc.d_min_m + 1e-6)
    stop = fx[0, -1] + fx[3, -1] ** 2 / (2 * vb_cfg.branch.fallback_brake_mps2)
    assert stop <= x_ter + 1e-4
    _check_branch_constraints(vb_cfg, x, sv_x, np.array([30.0, 30.0]), sol, plan.info)


def test_failed_solve_never_raises_and_falls_back(vb_cfg, vb_traffic):
    # every solve stops unconverged; the solvers are swapped below, so every step is solved
    # on the whole tree's NLP (not on the smaller one of its distinct branches)
    whole = vb_cfg.replace(**{"branch.merge_modes": False})
    cfg = whole.replace(**{"nmpc.max_iter": 1})
    pl = build_planner(cfg, "ia-bmpc", 2)
    pl.reset()
    x = np.array(cfg.scenario.ev_init, float)
    p0 = pl.plan(_obs(x, vb_traffic.sv_x[0], vb_traffic.sv_v[0]))
    assert not p0.nmpc.success and p0.nmpc.fallback == "emergency_brake"
    np.testing.assert_allclose(p0.u0, [0.0, (cfg.nmpc.a_bounds_mps2[0] - x[4]) / 0.25])
    # with a previous plan, the fallback walks along it
    ok = build_planner(whole, "ia-bmpc", 2)
    ok.reset()
    first = ok.plan(_obs(x, vb_traffic.sv_x[0], vb_traffic.sv_v[0]))
    assert first.nmpc.success
    # the same NLP, stopped after one iteration (also its retry from the braking plan)
    ok.nmpc.solver, ok.nmpc._cold_solver = pl.nmpc.solver, pl.nmpc._cold_solver
    x1 = ev_step(x, first.u0, 0.25, 1.65, 1.65)
    p1 = ok.plan(_obs(x1, vb_traffic.sv_x[1], vb_traffic.sv_v[1]))
    assert not p1.nmpc.success and p1.nmpc.fallback == "shift_previous"
    r = ok.nmpc.np_
    np.testing.assert_allclose(p1.u0, first.nmpc.u_pred[:, 1])
    assert p1.x_pred.shape == (5, r + 1)
    np.testing.assert_allclose(p1.x_pred[:, 1], ev_step(x1, p1.u0, 0.25, 1.65, 1.65))


def test_solver_exception_is_a_failure(vb_cfg, vb_traffic):
    pl = build_planner(vb_cfg.replace(**{"branch.merge_modes": False}), "ia-bmpc", 2)
    pl.reset()

    def boom(**kw):
        raise RuntimeError("casadi exploded")

    pl.nmpc.solver = pl.nmpc._cold_solver = boom
    x = np.array(vb_cfg.scenario.ev_init, float)
    plan = pl.plan(_obs(x, vb_traffic.sv_x[0], vb_traffic.sv_v[0]))
    assert not plan.nmpc.success and plan.nmpc.status.startswith("exception")
    assert plan.nmpc.fallback == "emergency_brake"
    assert np.all(plan.x_pred[3] >= 0) and np.all(np.isfinite(plan.x_pred))


def test_mode_groups_merge_only_equal_modes_of_one_sv():
    n = 4
    box = np.stack([np.arange(n) + 10.0, np.arange(n) + 18.0], -1)
    boxes = np.stack([box, box, box - 3, box, box, box])  # SV 1's three modes equal SV 0's
    order, v_end = np.zeros(6), np.full(6, 30.0)
    np.testing.assert_array_equal(mode_groups(boxes, order, v_end, 2), [0, 0, 1, 2, 2, 2])
    order[4] = 1.0  # the terminal order holds in one mode only: it is a branch of its own
    np.testing.assert_array_equal(mode_groups(boxes, order, v_end, 2), [0, 0, 1, 2, 3, 2])
    v_end[1] = 29.0  # the same box, another order speed
    np.testing.assert_array_equal(mode_groups(boxes, order, v_end, 2), [0, 1, 2, 3, 4, 3])


@pytest.mark.parametrize("key, value", [("branch.merge_modes", "maybe"),
                                        ("branch.prune_prob", 1.0), ("branch.prune_prob", -0.1),
                                        ("branch.tol", 0.0), ("branch.acceptable_tol", -1e-4)])
def test_speed_switches_reject_bad_values(key, value):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        Config().replace(**{key: value})


def _closed_loop(cfg, traffic, steps):
    """The first ``steps`` IA-BMPC steps of one episode (the plant: the EV model under u_0):
    every step's plan and the planner."""
    pl = BranchPlanner(cfg, 2)
    pl.reset()
    x, out = np.array(cfg.scenario.ev_init, float), []
    for k in range(steps):
        plan = pl.plan(_obs(x, traffic.sv_x[k], traffic.sv_v[k], k=k))
        out.append((x, plan, pl.last))
        x = ev_step(x, plan.u0, cfg.scenario.dt_s, cfg.vehicle.lf_m, cfg.vehicle.lr_m)
    return out, pl


def test_merged_modes_reach_the_whole_trees_optimum(vb_cfg, vb_traffic):
    """branch.merge_modes solves a step on the NLP of its distinct branches (and without
    the braking branch once it is off); every branch's plan is the whole tree's, from the
    first step (cold) through the warm-started steps after the braking branch is off,
    within the solver's tolerance."""
    steps = 14
    whole, _ = _closed_loop(vb_cfg.replace(**{"branch.merge_modes": False}), vb_traffic, steps)
    merged, pl = _closed_loop(vb_cfg, vb_traffic, steps)
    assert any(p.info["fallback_branch"] for _, p, _ in whole)
    assert not all(p.info["fallback_branch"] for _, p, _ in whole)
    for (xw, pw, bw), (xm, pm, bm) in zip(whole, merged, strict=True):
        np.testing.assert_allclose(xm, xw, atol=1e-3)
        assert pw.nmpc.success and pm.nmpc.success
        # IPOPT's tolerance is on the KKT error; the cost is flat enough near the optimum
        # (weights w_s P_sm q of order 1) that plans agree to about 1e-3 there
        np.testing.assert_allclose(bm.u, bw.u, atol=1e-3)
        np.testing.assert_allclose(bm.x, bw.x, atol=1e-2)
        np.testing.assert_allclose(bm.slack, bw.slack, atol=1e-5)
        assert bm.report == bw.report and bm.level == bw.level
        np.testing.assert_array_equal(bm.hard, bw.hard)
        assert (bm.fallback_x is None) == (bw.fallback_x is None)
        if bm.fallback_x is not None:
            # its cost (1e-3 per unit^2 of input) leaves its optimum flat: the same
            # constraints met, not the same path to 1e-4
            fx = bm.fallback_x
            assert fx[1].max() <= vb_cfg.reachability.occupancy_y_m[0] - vb_cfg.nmpc.d_min_m + 1e-6
            stop = fx[0, -1] + fx[3, -1] ** 2 / (2 * vb_cfg.branch.fallback_brake_mps2)
            assert stop <= vb_cfg.scenario.x_ter_m + 1e-4
        assert pm.info == pytest.approx(pw.info, abs=1e-3)
    # smaller NLPs did the work: opt = keep for both SVs while that is safe, the braking
    # branch off after the commit height
    assert pl.nmpc._variants and all(v.n_branches < 6 or not v.with_fallback
                                     for v in pl.nmpc._variants.values())
    assert any(not v.with_fallback for v in pl.nmpc._variants.values())


def test_pruned_modes_are_absent_from_the_nlp(vb_cfg, vb_traffic):
    """branch.prune_prob: a mode below the threshold (never an SV's most likely) has no
    branch in the step's NLP, whose optimum is the whole tree's with that mode's box
    dropped (the same NLP built with the box moved far away, its weight zero)."""
    cfg = vb_cfg.replace(**{"branch.prune_prob": 0.1})
    x = np.array(cfg.scenario.ev_init, float)
    pl = BranchPlanner(cfg, 2)
    pl.reset()
    plan = pl.plan(_obs(x, vb_traffic.sv_x[0], vb_traffic.sv_v[0]))
    p = np.array([[plan.info[f"sv{s}_P_{m}"] for m in MODES] for s in range(2)]).reshape(-1)
    pruned = pl.last.pruned
    np.testing.assert_array_equal(pruned, p < 0.1)
    assert pruned.any() and plan.nmpc.success
    (sub,) = pl.nmpc._variants.values()
    # the NLP solved has one branch per distinct kept mode, and none of a pruned mode's box
    kept = mode_groups(pl.last.boxes, pl.last.order, pl.last.v_end, 2, pruned)
    assert sub.n_branches == kept.max() + 1 < 6
    seen = {}
    orig = nmpc_mod.call_solver

    def call(solver, args):
        seen["p"] = np.array(args["p"], float)
        return orig(solver, args)

    nmpc_mod.call_solver = call
    try:
        pl.reset()
        pl.plan(_obs(x, vb_traffic.sv_x[0], vb_traffic.sv_v[0]))
    finally:
        nmpc_mod.call_solver = orig
    n = cfg.nmpc.horizon
    nb = sub.n_branches
    box_p = seen["p"][6 + 2 * nb: 6 + 2 * nb + 2 * nb * n]
    for b in np.flatnonzero(pruned):
        assert not np.isin(pl.last.boxes[b].ravel(), box_p).all()
    # a pruned branch shows its SV's most likely plan, relaxed nowhere
    for b in np.flatnonzero(pruned):
        ml = 3 * (b // 3) + int(np.argmax(p[3 * (b // 3): 3 * (b // 3) + 3]))
        np.testing.assert_array_equal(pl.last.u[b], pl.last.u[ml])
        assert np.all(pl.last.slack[b] == 0) and not pl.last.hard[b]
    # the reference: the whole tree with each pruned mode's box far behind and weight zero
    ref = BranchNMPC(vb_cfg.replace(**{"branch.merge_modes": False}), 2)
    md = pl.last_modes
    boxes = pl.last.boxes.copy()
    boxes[pruned] -= 500.0
    prob = md.prob.reshape(-1) * np.where(pruned, 0.0, 1.0)
    fb = pl.fallback_available(x)
    res, bs = ref.solve(x, float(vb_traffic.sv_v[0][0]), boxes, prob, md.weight, fb,
                        pl.last.order, pl.last.v_end)
    assert res.success
    keep = ~pruned
    np.testing.assert_allclose(pl.last.u[keep], bs.u[keep], atol=1e-3)
    np.testing.assert_allclose(pl.last.x[keep], bs.x[keep], atol=1e-2)


def test_branch_tol_reaches_the_tight_optimum(vb_cfg, vb_traffic):
    """branch.tol: IPOPT's tolerance on the branch NLP; a looser one stops earlier at a
    plan within about its size of the tight one's."""
    out = {}
    for tol in (1e-8, 1e-6):
        cfg = vb_cfg.replace(**{"branch.tol": tol})
        pl = BranchPlanner(cfg, 2)
        assert pl.nmpc.solver is not None
        pl.reset()
        x = np.array(cfg.scenario.ev_init, float)
        plan = pl.plan(_obs(x, vb_traffic.sv_x[0], vb_traffic.sv_v[0]))
        assert plan.nmpc.success
        out[tol] = (plan.nmpc.iterations, pl.last)
    assert out[1e-6][0] < out[1e-8][0]
    np.testing.assert_allclose(out[1e-6][1].u, out[1e-8][1].u, atol=1e-3)


def test_nmpc_horizon_longer_than_prediction_is_rejected():
    with pytest.raises(ConfigError, match="nmpc.horizon"):  # by the config, before any work
        Config().replace(**{"nmpc.horizon": 21})


@pytest.mark.parametrize("n_svs", [1, 3])
def test_number_of_svs_generalises(n_svs):
    x0 = [812.5, 772.5, 740.0][:n_svs]
    cfg = Config().replace(**{"scenario.sv_x0_m": x0, "scenario.sv_v0_mps": [30.0] * n_svs})
    pl = build_planner(cfg, "ia-bmpc", n_svs)
    assert pl.nmpc.n_branches == 3 * n_svs
    pl.reset()
    x = np.array(cfg.scenario.ev_init, float)
    plan = pl.plan(_obs(x, np.array(x0), np.full(n_svs, 30.0)))
    assert plan.nmpc.success
    assert {f"sv{n_svs - 1}_P_{m}" for m in MODES} <= set(plan.info)
    assert sum(plan.info[f"sv{s}_w"] for s in range(n_svs)) == pytest.approx(1.0)


# ----------------------------------------------------------------------------- episodes


def test_vb_episode_runs_with_well_formed_trace(vb_cfg, vb_episode):
    m, tr = vb_episode.metrics, vb_episode.trace
    steps = vb_cfg.scenario.steps
    assert m["steps"] == steps and len(tr) == steps + 1
    assert not m["collision_sv"] and not m["lane_end"]
    df = tr.iloc[:-1]
    assert (df["maneuver"] == 1).all()
    np.testing.assert_allclose(df["v_ref"], df["sv0_v"])
    np.testing.assert_allclose(df["y_ref"], vb_cfg.scenario.lane_center_m(1))
    names = {f"sv{s}_{m}" for s in range(2) for m in MODES}
    assert set(df["branch"]) <= names
    for s in range(2):
        p = df[[f"sv{s}_P_{mo}" for mo in MODES]].to_numpy()
        assert np.all(p >= 0) and np.allclose(p.sum(axis=1), 1.0, atol=1e-12)
        v = df[[f"sv{s}_v_{mo}" for mo in MODES]].to_numpy()
        assert np.all(v >= 0) and np.all(v[:, 0] <= vb_cfg.branch.v_r_max_mps)
        np.testing.assert_allclose(v[:, 1], df[f"sv{s}_v"])
        assert np.all(v[:, 2] <= v[:, :2].min(axis=1) + 1e-12)
    w = df[["sv0_w", "sv1_w"]].to_numpy()
    assert np.all(w > 0) and np.allclose(w.sum(axis=1), 1.0)
    assert m["approach"] in ("ahead", "between")  # it merges in front of SV1
    for c in ("relax_comfort_mps2", "relax_keepout_m", "relax_branch", "relax_weight",
              "relax_level", "fallback_branch"):
        assert c in df.columns


@pytest.fixture(scope="module", params=["V-B", "default"])
def study100(request, tmp_path_factory):
    """proposed and ia-bmpc on 100 episodes of a scenario (2 workers)."""
    from mcjax.study import run_study
    from mcjax.sweep import from_data

    base = {"scenario": {"sv_x0_m": VB_X0}} if request.param == "V-B" else {}
    sw = from_data({"name": request.param, "planners": ["proposed", "ia-bmpc"],
                    "episodes": 100, "seed": 0, "base": base})
    df = run_study(sw, tmp_path_factory.mktemp("s") / "o", workers=2, quiet=True)
    return request.param, df


FAST_EPISODES = (0, 1)


@pytest.fixture(scope="module", params=["V-B", "default"])
def ia_bmpc_fast(request, vb_cfg):
    """ia-bmpc alone on the first episodes of study100's traffic (the same per-episode keys),
    run in this process: the fast suite's share of the slow study (the default solver)."""
    cfg = Config().replace(**({"scenario.sv_x0_m": VB_X0} if request.param == "V-B" else {}))
    batch = traffic_batch(cfg, FAST_EPISODES)
    pl = build_planner(cfg, "ia-bmpc", cfg.scenario.n_svs)
    rows = [run_episode(cfg, "ia-bmpc", episode_slice(batch, i), planner_obj=pl).metrics
            for i in range(len(FAST_EPISODES))]
    return request.param, pd.DataFrame(rows)


def test_ia_bmpc_never_collides_nor_crosses_the_lane_end_fast(ia_bmpc_fast):
    """The fast version of test_ia_bmpc_never_collides_nor_crosses_the_lane_end: the same
    claims (docs/design.md §3.6) on 2 full-length episodes per scenario (measured: about
    10 s of CPU for V-B, 17 s for the default scenario; the merge, the rescues and the lane
    end all fall in k = 9-30, and the late failure the rescue level fixed was in lane 2, so
    the episodes keep their 51 steps). It can fail
    (measured on these episodes): with the authors' lane end (``branch.road =
    "super_ellipse"``) both default episodes cross it, and with every change of §3.6
    switched back (``road``, ``shared_steps = 1``, ``fallback = false``,
    ``accel_margin_mps2 = 0``, ``rescue_penalty = 0``) both V-B episodes do."""
    _, b = ia_bmpc_fast
    assert len(b) == len(FAST_EPISODES)
    assert not b["collision_sv"].any() and not b["lane_end"].any()
    assert b["success"].all()


@pytest.mark.slow
def test_ia_bmpc_never_collides_nor_crosses_the_lane_end(study100):
    _, df = study100
    b = df[df["planner"] == "ia-bmpc"]
    assert len(b) == 100 and not b["failed"].any()
    assert not b["collision_sv"].any() and not b["lane_end"].any()
    assert b["success"].all()


# The paper (Section V-B) shows IA-BMPC merging ahead of SV0 with a smaller minimum
# distance to SV0 than the proposed method. Measured (tests above, 100 episodes; 200 on
# docs/studies.md): a collision-free IA-BMPC merges between SV0 and SV1 in the V-B scenario.
# A plan ahead of SV0 in every mode exists in the first steps but costs many times the plan
# taken (the cost tracks SV0's current speed while SV0 accelerates), and once SV0 has
# passed none exists (analysis/ia_bmpc_trace.py --ahead), so the claim does not hold; the
# test asserts it and is expected to fail.
PAPER_VB = ("paper §V-B: IA-BMPC merges ahead of SV0 closer than the proposed planner; "
            "measured: it merges between SV0 and SV1 (see tests/test_branch.py)")


@pytest.mark.slow
@pytest.mark.xfail(reason=PAPER_VB, strict=True)
def test_vb_paper_claim_ahead_of_sv0_and_closer_than_proposed(study100):
    scenario, df = study100
    if scenario != "V-B":
        pytest.skip("the claim is about Section V-B")
    b = df[df["planner"] == "ia-bmpc"].set_index("episode")
    p = df[df["planner"] == "proposed"].set_index("episode")
    assert (b["approach"] == "ahead").all()
    assert (b["min_d_sv0"] < p.loc[b.index, "min_d_sv0"]).all()
