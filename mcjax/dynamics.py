"""Vehicle models: the EV single-track model with RK4 (Eq. 1-2) and the point-mass
velocity-tracking prediction model of Algorithm 1 (Eq. 10d).

The single-track model is written once, over a "backend" that packs a list of components
into a vector: numpy for simulation and tests, CasADi for the NMPC. So the plant and the
NMPC's prediction are the same function.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "ev_rhs",
    "rk4",
    "ev_step",
    "ev_step_casadi",
    "TrackingModel",
    "tracking_model",
]


def ev_rhs(x, u, lf: float, lr: float, pack: Callable[[Sequence], object] = np.array):
    """Kinematic single-track model (Eq. 1), linear in phi and delta.

    x = [p_x, p_y, phi, v, a] (vehicle-frame speed and acceleration), u = [delta, eta]:
    p_x' = v, p_y' = v (phi + lr/(lf+lr) delta), phi' = v delta/(lf+lr), v' = a, a' = eta.
    """
    v, phi, a = x[3], x[2], x[4]
    delta, eta = u[0], u[1]
    return pack([v, v * (phi + lr / (lf + lr) * delta), v * delta / (lf + lr), a, eta])


def rk4(f: Callable, x, u, dt: float):
    """One classical RK4 step of x' = f(x, u) with the input held (Eq. 2)."""
    k1 = f(x, u)
    k2 = f(x + 0.5 * dt * k1, u)
    k3 = f(x + 0.5 * dt * k2, u)
    k4 = f(x + dt * k3, u)
    return x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def ev_step(x: np.ndarray, u: np.ndarray, dt: float, lf: float, lr: float) -> np.ndarray:
    """x_{t+1} = f(x_t, u_t), numpy."""
    return rk4(lambda x_, u_: ev_rhs(x_, u_, lf, lr), np.asarray(x, float), np.asarray(u, float),
               dt)


def ev_step_casadi(dt: float, lf: float, lr: float):
    """The same RK4 map as a CasADi ``Function('f', [x(5), u(2)], [x+])`` (SX)."""
    import casadi as ca

    x = ca.SX.sym("x", 5)
    u = ca.SX.sym("u", 2)
    xn = rk4(lambda x_, u_: ev_rhs(x_, u_, lf, lr, pack=lambda c: ca.vertcat(*c)), x, u, dt)
    return ca.Function("f", [x, u], [xn])


@dataclass(frozen=True, eq=False)
class TrackingModel:
    """Closed-loop point-mass model z+ = Phi z + E(v_ref, y_ref) of Algorithm 1 (Eq. 10d).

    z = (p_x, v_x, a_x, p_y, v_y, a_y); Phi = A - B K block-diagonal; the jerk inputs are
    u_x = -k1 (v_x - v_ref) - k2 a_x (K_lon = [0, k1, k2]: the position gain is 0 in Table I)
    and u_y = -k1 (p_y - y_ref) - k2 v_y - k3 a_y. The position row of B_x is 0, as in the paper.

    For the reference-speed QP the horizon positions and speeds are affine in v_ref:
    p_i = alpha_i v_ref + beta_i(s0), v_i = gamma_i v_ref + delta_i(s0), i = 1..N, with
    ``pos_rows @ s0`` = beta and ``vel_rows @ s0`` = delta (s0 = (p, v_x, a_x)).
    Note alpha_1 = 0: the first step's position does not depend on v_ref.
    """

    phi: np.ndarray  # f[6, 6]
    e_v: np.ndarray  # f[6]: response to v_ref
    e_y: np.ndarray  # f[6]: response to y_ref
    alpha: np.ndarray  # f[N]
    gamma: np.ndarray  # f[N]
    pos_rows: np.ndarray  # f[N, 3]
    vel_rows: np.ndarray  # f[N, 3]
    acc_x_rows: np.ndarray  # f[N+1, 3]: a_x,i = acc_x_rows @ s0 + acc_x_ref * v_ref
    acc_x_ref: np.ndarray  # f[N+1]
    acc_y_rows: np.ndarray  # f[N+1, 3]: a_y,i from (p_y, v_y, a_y) and y_ref
    acc_y_ref: np.ndarray  # f[N+1]

    def rollout(self, z0: np.ndarray, v_ref: float, y_ref: float, n: int) -> np.ndarray:
        """z_0..z_n, f[n+1, 6]."""
        out = [np.asarray(z0, float)]
        e = self.e_v * v_ref + self.e_y * y_ref
        for _ in range(n):
            out.append(self.phi @ out[-1] + e)
        return np.array(out)


def tracking_model(dt: float, k_lon: Sequence[float], k_lat: Sequence[float],
                   n: int) -> TrackingModel:
    """Build :class:`TrackingModel` for horizon ``n``."""
    a3 = np.array([[1.0, dt, dt * dt / 2], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    bx = np.array([0.0, dt * dt / 2, dt])
    by = np.array([dt ** 3 / 6, dt * dt / 2, dt])
    kx = np.asarray(k_lon, float)
    ky = np.asarray(k_lat, float)
    mx = a3 - np.outer(bx, kx)
    my = a3 - np.outer(by, ky)
    phi = np.zeros((6, 6))
    phi[:3, :3], phi[3:, 3:] = mx, my
    # the reference enters through u = -K (z - z_r): z_r = (0, v_ref, 0) and (y_ref, 0, 0)
    ex = bx * kx[1]
    ey = by * ky[0]
    e_v = np.concatenate([ex, np.zeros(3)])
    e_y = np.concatenate([np.zeros(3), ey])
    # powers of the longitudinal block: s_i = M^i s0 + sum_{j<i} M^j m v_ref
    pows = [np.eye(3)]
    for _ in range(n):
        pows.append(mx @ pows[-1])
    resp = np.zeros((n + 1, 3))  # response of s_i to v_ref = 1
    for i in range(1, n + 1):
        resp[i] = mx @ resp[i - 1] + ex
    rows = np.array(pows)  # [n+1, 3, 3]
    powy = [np.eye(3)]
    for _ in range(n):
        powy.append(my @ powy[-1])
    respy = np.zeros((n + 1, 3))
    for i in range(1, n + 1):
        respy[i] = my @ respy[i - 1] + ey
    return TrackingModel(
        phi=phi, e_v=e_v, e_y=e_y,
        alpha=resp[1:, 0].copy(), gamma=resp[1:, 1].copy(),
        pos_rows=rows[1:, 0, :].copy(), vel_rows=rows[1:, 1, :].copy(),
        acc_x_rows=rows[:, 2, :].copy(), acc_x_ref=resp[:, 2].copy(),
        acc_y_rows=np.array(powy)[:, 2, :].copy(), acc_y_ref=respy[:, 2].copy(),
    )
