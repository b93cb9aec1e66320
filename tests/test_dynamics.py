"""EV single-track model + RK4 (Eq. 1-2) and the point-mass tracking model of Algorithm 1
(Eq. 10d), checked against independent integrations and explicit rollouts."""

import numpy as np
import pytest
from numpy.polynomial import Polynomial as Poly
from scipy.integrate import solve_ivp

from mcjax.config import Config, from_dict
from mcjax.dynamics import ev_rhs, ev_step, ev_step_casadi, tracking_model

LF = LR = 1.65
DT = 0.25


def _random_states(rng, n):
    """States [x, y, phi, v, a] and inputs [delta, eta] over the NMPC's admissible ranges."""
    x = np.column_stack([
        rng.uniform(750, 1300, n), rng.uniform(0, 8, n), rng.uniform(-0.1, 0.1, n),
        rng.uniform(0, 50, n), rng.uniform(-5, 2.5, n),
    ])
    u = np.column_stack([rng.uniform(-0.1, 0.1, n), rng.uniform(-10, 10, n)])
    return x, u


def _ivp(x0, u, t):
    sol = solve_ivp(lambda _t, x: ev_rhs(x, u, LF, LR), (0.0, t), x0, method="DOP853",
                    rtol=1e-10, atol=1e-12)
    assert sol.success
    return sol.y[:, -1]


def test_rk4_step_matches_solve_ivp_with_held_input():
    rng = np.random.default_rng(1)
    xs, us = _random_states(rng, 40)
    for x0, u in zip(xs, us, strict=True):
        err = np.abs(ev_step(x0, u, DT, LF, LR) - _ivp(x0, u, DT))
        # local error of classical RK4 is O(dt^5) ~ 1e-3 here; the observed constant is < 0.1
        assert err.max() < 0.1 * DT ** 5
        # x, v, a are polynomials of degree <= 3 in t under a held input: RK4 is exact
        assert err[[0, 3, 4]].max() < 1e-9


def _exact(x0, u, t):
    """Closed-form solution under a held input: v, phi, x, y are polynomials in t."""
    px, py, phi0, v0, a0 = x0
    delta, eta = u
    v = Poly([v0, a0, eta / 2])
    phi = phi0 + delta / (LF + LR) * v.integ()
    y = py + (v * (phi + LR / (LF + LR) * delta)).integ()
    return np.array([px + v.integ()(t), y(t), phi(t), v(t), a0 + eta * t])


def test_exact_reference_agrees_with_solve_ivp():
    rng = np.random.default_rng(5)
    xs, us = _random_states(rng, 10)
    for x0, u in zip(xs, us, strict=True):
        np.testing.assert_allclose(_exact(x0, u, DT), _ivp(x0, u, DT), rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("x0,u,order", [
    ([900.0, 4.0, 0.05, 20.0, -2.0], [-0.1, 5.0], 5),
    ([1000.0, 5.5, -0.02, 40.0, 2.5], [0.1, -8.0], 5),
    ([760.0, 1.0, 0.1, 5.0, 1.0], [0.03, 3.0], 5),
    # from rest in phi and a the dt^5 term of y vanishes: one order more
    ([822.5, 2.0, 0.0, 30.0, 0.0], [0.05, 1.0], 6),
])
def test_rk4_local_error_is_fifth_order(x0, u, order):
    x0, u = np.array(x0), np.array(u)
    hs = DT / 2.0 ** np.arange(4)
    errs = np.array([np.abs(ev_step(x0, u, h, LF, LR) - _exact(x0, u, h)).max() for h in hs])
    orders = np.log2(errs[:-1] / errs[1:])
    np.testing.assert_allclose(orders, order, atol=0.3, err_msg=str(errs))


def test_casadi_step_equals_numpy_step():
    f = ev_step_casadi(DT, LF, LR)
    rng = np.random.default_rng(3)
    xs, us = _random_states(rng, 50)
    for x0, u in zip(xs, us, strict=True):
        got = np.asarray(f(x0, u)).ravel()
        np.testing.assert_allclose(got, ev_step(x0, u, DT, LF, LR), rtol=0, atol=1e-11)


def test_rhs_is_the_single_track_model():
    x = np.array([900.0, 3.0, 0.02, 25.0, 1.0])
    u = np.array([0.05, -2.0])
    want = [25.0, 25.0 * (0.02 + 0.5 * 0.05), 25.0 * 0.05 / 3.3, 1.0, -2.0]
    np.testing.assert_allclose(ev_rhs(x, u, LF, LR), want, rtol=1e-15)


GAINS = {"paper": from_dict({"variant": "paper"}).decision, "code": Config().decision}


@pytest.fixture(params=sorted(GAINS))
def model(request):
    d = GAINS[request.param]
    return tracking_model(DT, d.k_lon, d.k_lat, 20), d


def test_code_variant_really_uses_the_code_gain():
    assert GAINS["code"].k_lon[1] == 0.3487 and GAINS["paper"].k_lon[1] == 0.3847


def test_alpha_first_step_is_exactly_zero_then_positive(model):
    m, _ = model
    assert m.alpha.shape == (20,)
    assert m.alpha[0] == 0.0
    assert np.all(m.alpha[1:] > 0)
    assert np.all(np.diff(m.alpha) > 0)  # the reference pushes every later position forward


def _explicit_rollout(s0, lat0, v_ref, y_ref, k_lon, k_lat, n):
    """docs/design.md §2.4.1 written out: s+ = A s + B u, u = -k1 (v - v_ref) - k2 a (no jerk in the
    position row); lateral u = -k1 (y - y_ref) - k2 v_y - k3 a_y with B_y = (T^3/6, T^2/2, T)."""
    a3 = np.array([[1, DT, DT * DT / 2], [0, 1, DT], [0, 0, 1]])
    bx = np.array([0.0, DT * DT / 2, DT])
    by = np.array([DT ** 3 / 6, DT * DT / 2, DT])
    s, q = np.array(s0, float), np.array(lat0, float)
    out = [np.concatenate([s, q])]
    for _ in range(n):
        ux = -k_lon[0] * s[0] - k_lon[1] * (s[1] - v_ref) - k_lon[2] * s[2]
        uy = -k_lat[0] * (q[0] - y_ref) - k_lat[1] * q[1] - k_lat[2] * q[2]
        s, q = a3 @ s + bx * ux, a3 @ q + by * uy
        out.append(np.concatenate([s, q]))
    return np.array(out)


def test_affine_rows_equal_the_rollout(model):
    m, d = model
    rng = np.random.default_rng(4)
    for _ in range(50):
        s0 = np.array([rng.uniform(800, 1000), rng.uniform(10, 40), rng.uniform(-2, 2)])
        lat0 = np.array([rng.uniform(1, 7), rng.uniform(-2, 2), rng.uniform(-1, 1)])
        v_ref, y_ref = rng.uniform(-10, 60), rng.choice([2.0, 6.0])
        z = m.rollout(np.concatenate([s0, lat0]), v_ref, y_ref, 20)
        assert z.shape == (21, 6)
        np.testing.assert_allclose(
            z, _explicit_rollout(s0, lat0, v_ref, y_ref, d.k_lon, d.k_lat, 20),
            rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(m.pos_rows @ s0 + m.alpha * v_ref, z[1:, 0], atol=1e-9)
        np.testing.assert_allclose(m.vel_rows @ s0 + m.gamma * v_ref, z[1:, 1], atol=1e-10)
        np.testing.assert_allclose(m.acc_x_rows @ s0 + m.acc_x_ref * v_ref, z[:, 2], atol=1e-10)
        np.testing.assert_allclose(m.acc_y_rows @ lat0 + m.acc_y_ref * y_ref, z[:, 5],
                                   atol=1e-10)


def test_first_position_does_not_depend_on_the_reference(model):
    m, _ = model
    z0 = np.array([900.0, 30.0, 1.0, 2.0, 0.0, 0.0])
    p1 = [m.rollout(z0, v, 2.0, 1)[1, 0] for v in (-10.0, 0.0, 50.0)]
    assert p1[0] == p1[1] == p1[2] == 900.0 + DT * 30.0 + DT * DT / 2


def test_closed_loop_is_stable(model):
    m, _ = model
    # The longitudinal position gain is 0 (Table I), so p is a pure integrator: eigenvalue 1.
    # What must be stable is the speed/acceleration loop and the lateral loop.
    eig_p = np.linalg.eigvals(m.phi[:3, :3])
    assert np.isclose(np.max(np.abs(eig_p)), 1.0)
    assert np.max(np.abs(np.linalg.eigvals(m.phi[1:3, 1:3]))) < 1.0
    assert np.max(np.abs(np.linalg.eigvals(m.phi[3:, 3:]))) < 1.0
    # hence a constant reference is tracked: v -> v_ref, a -> 0, y -> y_ref
    z = m.rollout(np.array([0.0, 10.0, 0.0, 2.0, 0.0, 0.0]), 30.0, 6.0, 400)
    np.testing.assert_allclose(z[-1, [1, 2, 3, 4, 5]], [30.0, 0.0, 6.0, 0.0, 0.0], atol=1e-6)
    # and the steady-state gain of v_ref on v is 1 (as used by the "horizon" objective)
    assert m.gamma[-1] == pytest.approx(1.0, abs=0.1)
