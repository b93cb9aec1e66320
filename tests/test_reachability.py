"""Exact projected reachable intervals and occupancies (Eq. 8-9, docs/design.md §2.3), in float64.

References used here are independent of mcjax: a numpy simulation of Eq. 2 for random
admissible input sequences (enclosure), and a greedy dynamic-programming construction of the
extremal input sequences (tightness).
"""

import functools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.interpolate import interp1d

from mcjax.traffic._jax import jax, jnp
from mcjax.traffic.reachability import occupancy, occupancy_box, reach_interval, spline_matrix

V_ADM = 50.0
TOL = 1e-9
HYP = settings(max_examples=80, deadline=None, derandomize=True, database=None)


def f64(x):
    return jnp.asarray(x, jnp.float64)


@functools.cache
def _jitted(dt, n, clip_from, full):
    def fn(p0, v0, a_lo, a_hi):
        return reach_interval(p0, v0, a_lo, a_hi, dt, n, V_ADM, clip_from, full)

    return jax.jit(fn)


def reach(p0, v0, a_lo, a_hi, dt, n, clip_from=1, full=False, jit=True):
    """reach_interval as numpy: (interval f[n+1, 2], empty bool[n+1], needs_full bool)."""
    args = [f64(a) for a in (p0, v0, a_lo, a_hi)]
    if jit:
        iv, empty, needs = _jitted(dt, n, clip_from, full)(*args)
    else:
        iv, empty, needs = reach_interval(*args, dt, n, V_ADM, clip_from, full)
    return np.asarray(iv), np.asarray(empty), bool(needs)


def reach_auto(p0, v0, a_lo, a_hi, dt, n, clip_from=1):
    """The fast path, recomputed with the full sweep when it says so (as
    mcjax.traffic.phase does)."""
    iv, empty, needs = reach(p0, v0, a_lo, a_hi, dt, n, clip_from)
    if needs:
        iv, empty, _ = reach(p0, v0, a_lo, a_hi, dt, n, clip_from, full=True)
    return iv, empty


# ----------------------------------------------------------------------------- references


def simulate(p0, v0, acc, dt):
    """Eq. 2 for input sequences acc f[M, n] -> positions, speeds f[M, n+1]."""
    m, n = acc.shape
    p = np.empty((m, n + 1))
    v = np.empty((m, n + 1))
    p[:, 0], v[:, 0] = p0, v0
    for j in range(n):
        p[:, j + 1] = p[:, j] + dt * v[:, j] + 0.5 * dt * dt * acc[:, j]
        v[:, j + 1] = v[:, j] + dt * acc[:, j]
    return p, v


def random_inputs(rng, m, n, a_lo, a_hi):
    """Admissible sequences f[m, n], biased to the extremes: i.i.d. mixtures of the end points
    and uniform values, plus bang-bang sequences with one switch."""
    u = rng.uniform(a_lo, a_hi, (m, n))
    r = rng.random((m, n))
    u = np.where(r < 0.3, a_lo, np.where(r > 0.7, a_hi, u))
    switch = rng.integers(0, n + 1, m)
    first_hi = rng.random(m) < 0.5
    bang = np.where((np.arange(n)[None] < switch[:, None]) == first_hi[:, None], a_hi, a_lo)
    return np.where((rng.random(m) < 0.4)[:, None], bang, u)


def alive(v, clip_from, tol=0.0):
    """bool f[M, n+1]: the sequence's states at steps clip_from..j all lie in X."""
    steps = np.arange(v.shape[1])
    out = ((v < -tol) | (v > V_ADM + tol)) & (steps[None] >= clip_from)
    return np.cumsum(out, axis=1) == 0


def greedy_extreme(v0, a_lo, a_hi, dt, i, clip_from, upper):
    """Extreme admissible input sequence f[i] for horizon i, or None if there is none.

    Backward: the speeds at step k from which the remaining steps can stay in X form an
    interval [L_k, U_k]. Forward (greedy): take the largest (smallest) input that lands in it.
    """
    lo_x = np.where(np.arange(i + 1) >= clip_from, 0.0, -np.inf)
    hi_x = np.where(np.arange(i + 1) >= clip_from, V_ADM, np.inf)
    lo_k, hi_k = np.empty(i + 1), np.empty(i + 1)
    lo_k[i], hi_k[i] = lo_x[i], hi_x[i]
    for k in range(i - 1, -1, -1):
        lo_k[k] = max(lo_k[k + 1] - dt * a_hi, lo_x[k])
        hi_k[k] = min(hi_k[k + 1] - dt * a_lo, hi_x[k])
        if lo_k[k] > hi_k[k]:
            return None
    if not lo_k[0] <= v0 <= hi_k[0]:
        return None
    acc, v = np.empty(i), v0
    for k in range(i):
        a = a_hi if upper else a_lo
        nxt = v + dt * a
        if upper and nxt > hi_k[k + 1]:
            a = (hi_k[k + 1] - v) / dt
        if not upper and nxt < lo_k[k + 1]:
            a = (lo_k[k + 1] - v) / dt
        acc[k] = a
        v = v + dt * a
    return acc


# ----------------------------------------------------------------------------- enclosure


def random_case(rng):
    p0 = rng.uniform(0.0, 1000.0)
    v0 = rng.choice([0.0, V_ADM]) if rng.random() < 0.1 else rng.uniform(0.0, V_ADM)
    a_lo, a_hi = np.sort(rng.uniform(-8.0, 8.0, 2))
    if rng.random() < 0.3:  # one-sided inputs, where saturation needs the backward sweep
        a_lo, a_hi = (abs(a_lo), abs(a_hi)) if rng.random() < 0.5 else (-abs(a_hi), -abs(a_lo))
        a_lo, a_hi = min(a_lo, a_hi), max(a_lo, a_hi)
    if rng.random() < 0.1:
        a_hi = a_lo
    return p0, v0, a_lo, a_hi


CASES = 40


@pytest.mark.parametrize("dt", [0.25, 1.25])
@pytest.mark.parametrize("clip_from", [1, 2])
def test_enclosure_of_simulated_admissible_sequences(dt, clip_from):
    rng = np.random.default_rng(int(dt * 100) + clip_from)
    survivors = live_cases = fast_checked = 0
    for _ in range(CASES):
        p0, v0, a_lo, a_hi = random_case(rng)
        n = int(rng.integers(1, 21))
        # rows i <= n do not depend on the horizon (test_rows_do_not_depend_on_the_horizon),
        # so one compiled horizon of 20 serves every n
        full_iv, _, _ = reach(p0, v0, a_lo, a_hi, dt, 20, clip_from, full=True)
        fast_iv, _, needs = reach(p0, v0, a_lo, a_hi, dt, 20, clip_from)
        p, v = simulate(p0, v0, random_inputs(rng, 3000, n, a_lo, a_hi), dt)
        ok = alive(v, clip_from)
        survivors += ok[:, -1].sum()
        live_cases += ok[:, -1].any()
        checks = [full_iv[: n + 1]] + ([] if needs else [fast_iv[: n + 1]])
        fast_checked += not needs
        for iv in checks:
            below = np.where(ok, iv[None, :, 0] - p, -np.inf).max()
            above = np.where(ok, p - iv[None, :, 1], -np.inf).max()
            assert below <= TOL and above <= TOL, (p0, v0, a_lo, a_hi, dt, n, clip_from)
    # the check is not vacuous
    assert survivors > CASES * 3000 * 0.1 and live_cases >= CASES * 0.4 and fast_checked >= 8


def test_rows_do_not_depend_on_the_horizon():
    rng = np.random.default_rng(11)
    for _ in range(3):
        p0, v0, a_lo, a_hi = random_case(rng)
        for clip_from, horizons in ((1, (1, 7)), (2, (7,))):
            ref = reach(p0, v0, a_lo, a_hi, 0.25, 20, clip_from, full=True)
            ref_fast = reach(p0, v0, a_lo, a_hi, 0.25, 20, clip_from)
            for n in horizons:
                iv, empty, _ = reach(p0, v0, a_lo, a_hi, 0.25, n, clip_from, True)
                np.testing.assert_allclose(iv, ref[0][: n + 1], rtol=0, atol=TOL)
                np.testing.assert_array_equal(empty, ref[1][: n + 1])
                iv, _, needs = reach(p0, v0, a_lo, a_hi, 0.25, n, clip_from)
                if not ref_fast[2]:
                    assert not needs
                    np.testing.assert_allclose(iv, ref_fast[0][: n + 1], rtol=0, atol=TOL)


# ----------------------------------------------------------------------------- tightness

# (p0, v0, a_lo, a_hi, dt, n, clip_from, needs_full)
STRADDLING = [
    (800.0, 30.0, -0.5, 0.5, 0.25, 20, 1),  # no saturation
    (800.0, 45.0, -1.0, 3.0, 0.25, 20, 1),  # saturates at v_adm
    (800.0, 3.0, -4.0, 1.0, 0.25, 20, 1),  # saturates at 0
    (800.0, 30.0, -6.958, 6.958, 0.25, 20, 1),  # both (RMPC bounds)
    (800.0, 30.0, -7.0, 7.0, 1.25, 4, 2),  # the authors' coarse grid, clips at steps 3-4
    (0.0, 50.0, -2.0, 2.0, 0.25, 20, 1),  # starts on the upper boundary
    (10.0, 0.0, -2.0, 2.0, 0.25, 20, 1),  # starts on the lower boundary
    (800.0, 30.0, 0.0, 3.0, 0.25, 20, 1),  # a_lo = 0 still straddles
]
ONE_SIDED = [
    (800.0, 45.0, 0.5, 2.0, 0.25, 20, 1),  # a_lo > 0, saturating at v_adm
    (800.0, 5.0, -3.0, -0.5, 0.25, 20, 1),  # a_hi < 0, saturating at 0
    (800.0, 40.0, 1.0, 3.0, 1.25, 4, 2),  # coarse grid
    (800.0, 45.0, -7.0, 7.0, 1.25, 4, 2),  # straddling, but saturating on the unclipped step 1
]


def _check_tight(case, full):
    p0, v0, a_lo, a_hi, dt, n, clip_from = case
    iv, empty, _ = reach(p0, v0, a_lo, a_hi, dt, n, clip_from, full=full)
    assert not empty.any()
    assert iv[0, 0] == iv[0, 1] == p0
    for i in range(1, n + 1):
        for upper, col in ((True, 1), (False, 0)):
            acc = greedy_extreme(v0, a_lo, a_hi, dt, i, clip_from, upper)
            assert acc is not None
            assert np.all(acc >= a_lo - 1e-12) and np.all(acc <= a_hi + 1e-12)
            p, v = simulate(p0, v0, acc[None], dt)
            assert alive(v, clip_from, tol=1e-12).all()
            assert abs(p[0, -1] - iv[i, col]) <= TOL, (case, i, upper)


@pytest.mark.parametrize("case", STRADDLING)
def test_straddling_intervals_are_attained(case):
    _check_tight(case, full=True)
    _check_tight(case, full=False)


@pytest.mark.parametrize("case", ONE_SIDED)
def test_one_sided_saturating_intervals_are_attained_with_the_full_sweep(case):
    _check_tight(case, full=True)
    # and the O(N) path alone would be wrong there: needs_full is not merely conservative
    full_iv = reach(*case[:6], case[6], full=True)[0]
    fast_iv = reach(*case[:6], case[6])[0]
    assert np.abs(fast_iv - full_iv).max() > 1e-3


def test_one_sided_profile_leaves_room_to_keep_accelerating():
    # Û = [2, 3] from 45 m/s: every profile gains >= 0.5 m/s per step, so the set is empty
    # from step 11 on; for horizon i <= 10 the greatest profile is
    # g_j = min(45 + 0.75 j, 50 - 0.5 (i - j)), below the O(N) profile min(45 + 0.75 j, 50).
    iv, empty, _ = reach(812.5, 45.0, 2.0, 3.0, 0.25, 20, full=True)
    np.testing.assert_array_equal(empty, np.arange(21) >= 11)
    for i in range(1, 11):
        j = np.arange(i + 1)
        g = np.minimum(45.0 + 0.75 * j, 50.0 - 0.5 * (i - j))
        assert iv[i, 1] == pytest.approx(812.5 + 0.25 * (g.sum() - 0.5 * (g[0] + g[-1])),
                                         abs=TOL)
    naive = np.minimum(45.0 + 0.75 * np.arange(11), 50.0)
    assert iv[10, 1] < 812.5 + 0.25 * (naive.sum() - 0.5 * (naive[0] + naive[-1])) - 1.0


@pytest.mark.parametrize("case,needs", [(c, False) for c in STRADDLING[:4]] + [
    (STRADDLING[5], False), (STRADDLING[6], False), (STRADDLING[7], False),
    (STRADDLING[4], False),
    *[(c, True) for c in ONE_SIDED],
    ((800.0, 30.0, 0.1, 0.2, 0.25, 20, 1), False),  # one-sided, no saturation in the horizon
    ((800.0, 30.0, -0.2, -0.1, 0.25, 20, 1), False),
    ((800.0, 55.0, -1.0, 1.0, 0.25, 20, 1), True),  # v0 outside the state box
])
def test_needs_full_flag(case, needs):
    assert reach(*case[:6], case[6])[2] is needs


@HYP
@given(p0=st.floats(0.0, 1000.0), v0=st.floats(0.0, V_ADM), a1=st.floats(-8.0, 8.0),
       a2=st.floats(-8.0, 8.0), dt=st.sampled_from([0.25, 1.25]),
       clip_from=st.sampled_from([1, 2]))
def test_fast_path_equals_full_path_unless_flagged(p0, v0, a1, a2, dt, clip_from):
    a_lo, a_hi = min(a1, a2), max(a1, a2)
    fast, e_fast, needs = reach(p0, v0, a_lo, a_hi, dt, 20, clip_from)
    full, e_full, _ = reach(p0, v0, a_lo, a_hi, dt, 20, clip_from, full=True)
    if not needs:
        np.testing.assert_allclose(fast, full, rtol=0, atol=TOL)
        if a_hi - a_lo > 1e-9:  # see test_degenerate_input_set_is_not_empty
            np.testing.assert_array_equal(e_fast, e_full)


# ----------------------------------------------------------------------------- empty sets


def _free(p0, v0, a, dt, n):
    t = dt * np.arange(n + 1)
    return p0 + v0 * t + 0.5 * a * t * t


@pytest.mark.parametrize("v0,a_lo,a_hi,first_empty", [
    (49.0, 5.0, 5.0, 1),  # every profile exceeds v_adm at step 1
    (45.0, 5.0, 5.0, 5),  # v_4 = 50 exactly, v_5 > 50
    (45.0, 4.0, 6.0, 6),  # the slowest profile v_k = 45 + k leaves X at k = 6
    (5.0, -6.0, -4.0, 6),  # the fastest profile v_k = 5 - k leaves X at k = 6
])
def test_empty_set_flags_and_falls_back_to_the_unconstrained_interval(v0, a_lo, a_hi,
                                                                      first_empty):
    p0, dt, n = 700.0, 0.25, 20
    iv, empty, needs = reach(p0, v0, a_lo, a_hi, dt, n)
    assert needs  # the O(N) path cannot see emptiness
    iv, empty, _ = reach(p0, v0, a_lo, a_hi, dt, n, full=True)
    np.testing.assert_array_equal(empty, np.arange(n + 1) >= first_empty)
    k = first_empty
    np.testing.assert_allclose(iv[k:, 0], _free(p0, v0, a_lo, dt, n)[k:], rtol=0, atol=TOL)
    np.testing.assert_allclose(iv[k:, 1], _free(p0, v0, a_hi, dt, n)[k:], rtol=0, atol=TOL)
    # before that the set is non-empty and the interval exact (attained by greedy sequences)
    for i in range(1, k):
        for upper, col in ((True, 1), (False, 0)):
            acc = greedy_extreme(v0, a_lo, a_hi, dt, i, 1, upper)
            assert acc is not None
            assert abs(simulate(p0, v0, acc[None], dt)[0][0, -1] - iv[i, col]) <= TOL
    assert greedy_extreme(v0, a_lo, a_hi, dt, k, 1, True) is None


def test_brute_force_agrees_that_the_empty_case_is_empty():
    rng = np.random.default_rng(5)
    _, v = simulate(700.0, 45.0, random_inputs(rng, 5000, 20, 4.0, 6.0), 0.25)
    ok = alive(v, 1)
    assert ok[:, 5].any() and not ok[:, 6].any()


def test_degenerate_input_set_is_not_empty():
    # v_k = 30 - 0.075 k stays far inside [0, 50]; the set is a single feasible profile
    _, empty, _ = reach(800.0, 30.0, -0.3, -0.3, 0.25, 20, full=True)
    assert not empty.any()


def test_needs_full_with_python_scalars():
    needs = reach_interval(800.0, 30.0, -0.5, 0.5, 0.25, 20, V_ADM)[2]
    assert needs.dtype == bool and not bool(needs)


# ----------------------------------------------------------------------------- monotonicity


@HYP
@given(p0=st.floats(0.0, 1000.0), v0=st.floats(0.0, V_ADM), a1=st.floats(-8.0, 8.0),
       a2=st.floats(-8.0, 8.0), d_lo=st.floats(0.0, 8.0), d_hi=st.floats(0.0, 8.0),
       dt=st.sampled_from([0.25, 1.25]), clip_from=st.sampled_from([1, 2]))
def test_larger_input_interval_gives_a_superset(p0, v0, a1, a2, d_lo, d_hi, dt, clip_from):
    a_lo, a_hi = min(a1, a2), max(a1, a2)
    small, e_small = reach_auto(p0, v0, a_lo, a_hi, dt, 20, clip_from)
    big, e_big = reach_auto(p0, v0, a_lo - d_lo, a_hi + d_hi, dt, 20, clip_from)
    # Where the smaller set is empty its interval is the unconstrained fallback, which need
    # not be inside the constrained interval of a larger set; compare the non-empty steps.
    ok = ~e_small
    assert not (e_big & ok).any()  # more inputs cannot make a non-empty set empty
    assert np.all(big[ok, 0] <= small[ok, 0] + TOL)
    assert np.all(big[ok, 1] >= small[ok, 1] - TOL)
    assert np.all(small[:, 0] <= small[:, 1] + TOL)


# ----------------------------------------------------------------------------- coarse spline


def test_spline_matrix_partition_of_unity_and_quadratics():
    s = spline_matrix(20, 4)
    assert s.shape == (21, 5)
    np.testing.assert_allclose(s.sum(axis=1), 1.0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(s[::5], np.eye(5), rtol=0, atol=1e-12)  # interpolating
    tc, tf = np.linspace(0, 5, 5), np.linspace(0, 5, 21)
    rng = np.random.default_rng(0)
    for a, b, c in rng.normal(size=(5, 3)) * [800, 30, 3]:
        np.testing.assert_allclose(s @ (a + b * tc + c * tc**2), a + b * tf + c * tf**2,
                                   rtol=0, atol=1e-9)
    # not a trivial reproduction: a cubic is not reproduced
    assert np.abs(s @ tc**3 - tf**3).max() > 1e-3


def test_spline_matrix_equals_scipy_quadratic_interp1d():
    tc, tf = 1.25 * np.arange(5), 0.25 * np.arange(21)  # docs/design.md §2.3.2 grids
    s = spline_matrix(20, 4)
    rng = np.random.default_rng(1)
    for y in rng.normal(size=(10, 5)) * 100:
        np.testing.assert_allclose(s @ y, interp1d(tc, y, kind="quadratic")(tf),
                                   rtol=0, atol=1e-9)
    s2 = spline_matrix(12, 3)
    y = rng.normal(size=4)
    np.testing.assert_allclose(s2 @ y, interp1d(np.arange(4), y, kind="quadratic")(
        np.linspace(0, 3, 13)), rtol=0, atol=1e-12)


OCC = dict(dt=0.25, n=20, v_max=V_ADM, half_extent=4.3)


@functools.cache
def _occ_jitted(method, full):
    return jax.jit(functools.partial(occupancy, method=method, full=full, **OCC))


def occ(p0, v0, a_lo, a_hi, method, full=False):
    box, empty, needs = _occ_jitted(method, full)(*(f64(a) for a in (p0, v0, a_lo, a_hi)))
    return np.asarray(box), np.asarray(empty), bool(needs)


def test_coarse_spline_equals_exact_without_clipping():
    for p0, v0, a in [(800.0, 30.0, 0.5), (812.5, 30.0, 0.01), (772.5, 25.0, 1.0)]:
        exact, e1, n1 = occ(p0, v0, -a, a, "exact")
        coarse, e2, n2 = occ(p0, v0, -a, a, "coarse_spline")
        assert not (n1 or n2 or e1.any() or e2.any())
        np.testing.assert_allclose(coarse, exact, rtol=0, atol=TOL)
        np.testing.assert_allclose(exact[:, 1], _free(p0, v0, a, 0.25, 20) + 4.3, atol=TOL)


def test_coarse_spline_differs_from_exact_when_rmpc_bounds_clip():
    p0, v0, w = 800.0, 30.0, 6.958
    exact, _, _ = occ(p0, v0, -w, w, "exact")
    coarse, _, needs = occ(p0, v0, -w, w, "coarse_spline")
    assert not needs
    assert np.abs(coarse - exact).max() > 1.0
    # the coarse boxes are the spline through the coarse exact intervals (clipped from step 2)
    civ, _, _ = reach(p0, v0, -w, w, 1.25, 4, clip_from=2, full=True)
    np.testing.assert_allclose(coarse[::5, 0], civ[:, 0] - 4.3, rtol=0, atol=TOL)
    np.testing.assert_allclose(coarse[::5, 1], civ[:, 1] + 4.3, rtol=0, atol=TOL)
    s = spline_matrix(20, 4)
    np.testing.assert_allclose(coarse[:, 1], s @ civ[:, 1] + 4.3, rtol=0, atol=TOL)
    # the exact box is physically sensible: speeds stay in [0, v_adm]
    t = 0.25 * np.arange(21)
    assert np.all(exact[:, 0] >= p0 - 4.3 - TOL)
    assert np.all(exact[:, 1] <= p0 + V_ADM * t + 4.3 + TOL)
    assert np.all(np.diff(exact[:, 0]) >= -TOL) and np.all(np.diff(exact[:, 1]) >= -TOL)
    assert exact[-1, 1] < _free(p0, v0, w, 0.25, 20)[-1] + 4.3 - 10  # clipping matters


def test_coarse_spline_flags_fine_steps_of_empty_coarse_steps():
    # coarse step 1 (t = 1.25 s) is not clipped; v = 45 + 5 * 2.5 > 50 at coarse step 2
    _, empty, _ = occ(700.0, 45.0, 5.0, 5.0, "coarse_spline", full=True)
    np.testing.assert_array_equal(empty, np.arange(21) >= 6)


def test_occupancy_box():
    iv = jnp.asarray([[1.0, 2.0], [5.0, 3.0]])
    np.testing.assert_allclose(np.asarray(occupancy_box(iv, 4.3)), [[-3.3, 6.3], [0.7, 7.3]])
    np.testing.assert_allclose(np.asarray(occupancy_box(iv, 4.3, midpoint_on_inversion=True)),
                               [[-3.3, 6.3], [4.0 - 4.3, 4.0 + 4.3]])
    batch = jnp.zeros((3, 2, 21, 2))
    assert occupancy_box(batch, 1.0).shape == (3, 2, 21, 2)


def test_occupancy_unknown_method():
    with pytest.raises(ValueError, match="reachability.method"):
        occupancy(f64(0.0), f64(1.0), f64(0.0), f64(0.0), method="polytope", **OCC)


@pytest.mark.parametrize("p0,v0", [(812.5, 30.0), (772.5, 0.0), (0.0, 50.0), (999.1, 33.3)])
def test_zero_policy_is_constant_velocity(p0, v0):
    box, empty, needs = occ(p0, v0, 0.0, 0.0, "exact")
    assert not needs and not empty.any()
    i = np.arange(21.0)
    np.testing.assert_array_equal(box[:, 0], p0 + v0 * i * 0.25 - 4.3)
    np.testing.assert_array_equal(box[:, 1], p0 + v0 * i * 0.25 + 4.3)
