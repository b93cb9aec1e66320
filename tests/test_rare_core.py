"""Validation of mcjax.rare on cases with known answers (closed forms, scipy, brute force).

The linear limit state score = a^T z (||a|| = 1) with threshold beta = Phi^-1(1 - p) has
P(fail) = Phi(-beta) exactly. In d = 255 with a time-block basis B (3 SVs x 85 steps, blocks
of 17 steps: m = 15) and a in span(B), scores and log-weights depend on z only through
B^T z, which is N(theta_c, I_15) under every mixture component: the whole pipeline (CE
levels, fresh batch, intervals) has exactly the same law as in d = 15 with the identity
basis. The coverage tests use that reduction (1000 repeats per p in seconds); the d = 255
pipeline itself is checked on fewer repeats here and on 1000 repeats under -m slow.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import jax
import numpy as np
import pytest
from scipy import integrate, stats

from mcjax.rare import (
    Basis,
    CEConfig,
    MixtureProposal,
    common_random_numbers,
    cross_entropy,
    cross_entropy_repeats,
    estimate,
    estimate_repeats,
    identity_basis,
    pareto_khat,
    run_until,
    subset_simulation,
    summarise,
    time_block_basis,
)
from mcjax.rare.estimate import interval
from mcjax.rare.pareto import gpd_fit

PS = (1e-3, 1e-5, 1e-7)


def _unit(rng, d):
    a = rng.standard_normal(d)
    return a / np.linalg.norm(a)


def _block_case(seed=1):
    """d = 255 (85 steps x 3 SVs), 17-step blocks (m = 15), a unit a in span(B)."""
    basis = time_block_basis(np.arange(255).reshape(85, 3), 17)
    a = basis.matrix() @ _unit(np.random.default_rng(seed), basis.m)
    return basis, a


def _ref_log_weight(z, means, mix, alpha):
    """log p - log q by scipy's multivariate normal densities (independent of the code)."""
    d = z.shape[1]
    lp = stats.multivariate_normal(np.zeros(d)).logpdf(z)
    terms = [np.log(alpha) + lp]
    terms += [np.log((1 - alpha) * pi) + stats.multivariate_normal(mu).logpdf(z)
              for mu, pi in zip(means, mix, strict=True)]
    return lp - np.logaddexp.reduce(np.stack(terms), axis=0)


# --------------------------------------------------------------------------- proposal


def test_log_weight_matches_scipy_densities_and_is_bounded():
    basis = identity_basis(3)
    prop = MixtureProposal(basis=basis, thetas=((3.0, 0.5, 0.0), (-1.0, 2.0, 4.0)),
                           mix=(0.3, 0.7), alpha=0.05)
    z = np.random.default_rng(0).standard_normal((500, 3)) * 4
    lw = prop.log_weight(z)
    ref = _ref_log_weight(z, prop.means(), prop.mix, prop.alpha)
    np.testing.assert_allclose(lw, ref, rtol=1e-12, atol=1e-10)
    assert lw.dtype == np.float64
    assert np.max(lw) <= -math.log(0.05) + 1e-12
    # near the origin, far from every shift, the weight approaches its bound 1/alpha
    far = prop.log_weight(np.array([[-30.0, -30.0, -30.0]]))
    assert far[0] == pytest.approx(-math.log(0.05), abs=1e-9)


@pytest.mark.parametrize("d", [1, 2])
def test_mean_weight_is_one_by_quadrature(d):
    """E_q[w] = int q w dz = 1 by Gauss-Legendre quadrature (scipy.integrate.fixed_quad,
    nested in d = 2) on [-12, 12]^d, with q from scipy's normal densities."""
    basis = identity_basis(d)
    thetas = ((2.5,), (-1.5,)) if d == 1 else ((2.5, 1.0), (-1.0, 3.0))
    prop = MixtureProposal(basis=basis, thetas=thetas, mix=(0.4, 0.6), alpha=0.1)

    def q(pts):
        dens = prop.alpha * stats.norm.pdf(pts).prod(axis=-1)
        for mu, pi in zip(prop.means(), prop.mix, strict=True):
            dens += (1 - prop.alpha) * pi * stats.norm.pdf(pts - mu).prod(axis=-1)
        return dens

    def moment(pts, k):                       # q w^k at pts f[N, d]
        return q(pts) * np.exp(k * prop.log_weight(pts))

    if d == 1:
        val, _ = integrate.fixed_quad(lambda x: moment(x[:, None], 1), -12, 12, n=300)
        second, _ = integrate.fixed_quad(lambda x: moment(x[:, None], 2), -12, 12, n=300)
        assert 1.0 <= second <= 1 / prop.alpha          # E_q[w^2] = E_p[w] <= 1/alpha
    else:
        def outer(xs):
            def inner(ys):
                pts = np.stack(np.broadcast_arrays(xs[:, None], ys[None, :]), axis=-1)
                return moment(pts.reshape(-1, 2), 1).reshape(len(xs), len(ys))
            nodes, wts = np.polynomial.legendre.leggauss(200)
            return inner(12 * nodes) @ (12 * wts)
        val, _ = integrate.fixed_quad(outer, -12, 12, n=200)
    assert val == pytest.approx(1.0, abs=1e-9)


def test_mean_weight_is_one_by_monte_carlo_in_high_d():
    basis, a = _block_case()
    rng = np.random.default_rng(3)
    prop = MixtureProposal(basis=basis, thetas=(4.0 * _unit(rng, 15), 3.0 * _unit(rng, 15)),
                           mix=(0.5, 0.5), alpha=0.1)
    z, lw = prop.sample(jax.random.PRNGKey(0), 20000)
    w = np.exp(lw)
    assert z.shape == (20000, 255) and np.all(w <= 10.0 + 1e-12)
    assert abs(w.mean() - 1.0) <= 4 * w.std() / math.sqrt(w.size)
    np.testing.assert_allclose(lw[:200], prop.log_weight(z[:200]), rtol=1e-12)


def test_sampling_law_of_a_projection():
    """The law of u^T z under q is the 1-D Gaussian mixture alpha N(0,1) + ... (KS test)."""
    rng = np.random.default_rng(4)
    prop = MixtureProposal(basis=identity_basis(5), thetas=(3 * _unit(rng, 5), 2 * _unit(rng, 5)),
                           mix=(0.25, 0.75), alpha=0.2)
    u = _unit(rng, 5)
    z, _ = prop.sample(jax.random.PRNGKey(1), 20000)
    shifts = prop.means() @ u

    def cdf(x):
        out = prop.alpha * stats.norm.cdf(x)
        for s, pi in zip(shifts, prop.mix, strict=True):
            out = out + (1 - prop.alpha) * pi * stats.norm.cdf(x - s)
        return out

    assert stats.kstest(z @ u, cdf).pvalue > 0.01


def test_proposal_round_trips_through_json_and_refuses_bad_values():
    basis = time_block_basis(np.arange(30).reshape(10, 3), 4)
    prop = MixtureProposal(basis=basis, thetas=(tuple(np.linspace(-1, 1, basis.m) / 3),),
                           alpha=0.1, labels=("mode0",))
    back = MixtureProposal.from_dict(json.loads(json.dumps(prop.to_dict())))
    assert back == prop
    z = np.random.default_rng(0).standard_normal((10, 30))
    np.testing.assert_array_equal(back.log_weight(z), prop.log_weight(z))
    ident = MixtureProposal(basis=identity_basis(4), thetas=((1, 2, 3, 4),), alpha=0.5)
    assert ident.to_dict()["basis"] == {"kind": "identity", "d": 4}
    assert MixtureProposal.from_dict(json.loads(json.dumps(ident.to_dict()))) == ident
    with pytest.raises(ValueError, match="alpha"):
        MixtureProposal(basis=identity_basis(2), thetas=((1.0, 0.0),), alpha=0.0)
    with pytest.raises(ValueError, match=r"thetas\[0\]"):
        MixtureProposal(basis=identity_basis(2), thetas=((1.0,),), alpha=0.1)
    with pytest.raises(ValueError, match=r"groups\[1\]"):
        Basis(d=4, groups=((0, 1), (1, 2)))
    with pytest.raises(ValueError, match="n_per_level"):
        CEConfig(n_per_level=5)


def test_time_block_basis_columns():
    layout = np.arange(20).reshape(10, 2)       # z index of (step k, SV s) = 2k + s
    b = time_block_basis(layout, 4, d=25)
    assert b.m == 6 and b.d == 25
    assert b.names[:3] == ("sv0:k0-3", "sv0:k4-7", "sv0:k8-9")
    assert b.groups[0] == (0, 2, 4, 6) and b.groups[5] == (17, 19)
    mat = b.matrix()
    np.testing.assert_allclose(mat.T @ mat, np.eye(6), atol=1e-15)
    assert np.all(mat[20:] == 0)                 # inputs outside the layout are never shifted
    theta = np.arange(6.0)
    np.testing.assert_allclose(b.project(b.lift(theta)), theta)


def test_float64_is_scoped_not_process_wide():
    """The library computes in float64 inside its own calls, whatever the caller's setting,
    and leaves that setting as it was."""
    prop = MixtureProposal(basis=identity_basis(2), thetas=((5.0, 0.0),), alpha=0.1)
    with jax.enable_x64(False):
        z, lw = prop.sample(jax.random.PRNGKey(0), 3)
        assert lw.dtype == np.float64 and z.dtype == np.float64
        zz = np.array([[2.3, 0.1]])
        ref = -np.logaddexp(np.log(0.1), np.log(0.9) + 5 * 2.3 - 12.5)
        assert prop.log_weight(zz)[0] == pytest.approx(ref, rel=1e-14)   # float32: ~1e-7
        assert not jax.config.jax_enable_x64
        assert jax.numpy.zeros(1).dtype == jax.numpy.float32


@pytest.mark.slow
def test_import_sets_no_jax_flag():
    code = "import sys, mcjax.rare; sys.exit(__import__('jax').config.jax_enable_x64)"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=300)


# --------------------------------------------------------------------------- Pareto k-hat


@pytest.mark.parametrize("k", [0.2, 0.5, 0.8])
def test_gpd_fit_agrees_with_scipy(k):
    x = stats.genpareto.rvs(k, scale=2.0, size=3000, random_state=np.random.default_rng(5))
    k_zs, sigma = gpd_fit(x)
    k_ml, _, s_ml = stats.genpareto.fit(x, floc=0)
    assert abs(k_zs - k_ml) < 0.03
    assert abs(k_zs - k) < 0.08
    assert sigma == pytest.approx(s_ml, rel=0.05)


@pytest.mark.parametrize("k", [0.3, 0.9])
def test_pareto_khat_of_weights_with_known_tail(k):
    # GPD weights have a GPD tail of the same shape above every threshold
    w = stats.genpareto.rvs(k, size=40000, random_state=np.random.default_rng(6))
    assert abs(pareto_khat(np.log(w)) - k) < 0.12
    # bounded weights: a light tail
    assert pareto_khat(np.log(np.random.default_rng(7).uniform(0, 1, 4000))) < 0.2


# --------------------------------------------------------------------------- CE


def test_cross_entropy_counts_every_evaluation_and_records_levels():
    basis, a = _block_case()
    beta = stats.norm.isf(1e-5)
    seen = []

    def evaluate(z):
        seen.append(len(z))
        return z @ a

    for method in ("ce", "ice"):
        seen.clear()
        res = cross_entropy(jax.random.PRNGKey(2), evaluate, basis, beta,
                            CEConfig(n_per_level=500, method=method))
        assert res.n_evaluated == sum(seen) == sum(h.n_evaluated for h in res.history)
        assert res.reached == (True,) and not res.warnings
        json.dumps(res.to_dict(), allow_nan=False)      # strict JSON for the manifest
        if method == "ce":
            gam = [h.gamma for h in res.history]
            assert all(np.diff(gam) > 0) and gam[-1] == beta
        # the shift points along a with a length near the conditional mean E[a^T z | F]
        mu = res.proposal.means()[0]
        assert mu @ a / np.linalg.norm(mu) > 0.95
        assert 3.8 < mu @ a < 5.5


def test_repeats_equal_single_runs():
    basis = identity_basis(15)
    a = _unit(np.random.default_rng(1), 15)
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    many = cross_entropy_repeats(keys, lambda z: z @ a, basis, 3.5)
    for r in range(2):
        one = cross_entropy(keys[r], lambda z: z @ a, basis, 3.5)
        assert one.n_evaluated == many[r].n_evaluated
        np.testing.assert_allclose(one.proposal.thetas, many[r].proposal.thetas, rtol=1e-9)


# --------------------------------------------------------------------------- coverage


def _pipeline(p, repeats, basis, a, seed, n_est=2000, cfg=None, chunk=250):
    """CE + fresh batch per repeat, repeats in lockstep: (estimates, episodes used)."""
    beta = stats.norm.isf(p)
    ests, used = [], []
    for c0 in range(0, repeats, chunk):
        r = min(chunk, repeats - c0)
        keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), c0), 2 * r)
        res = cross_entropy_repeats(keys[:r], lambda z: z @ a, basis, beta, cfg or CEConfig())
        ests += estimate_repeats(keys[r:], [x.proposal for x in res], lambda z: z @ a,
                                 n_est, beta)
        used += [x.n_evaluated + n_est for x in res]
    return ests, np.array(used)


_COVERAGE: dict[tuple[float, int], tuple] = {}


def _coverage_run(p, repeats):
    if (p, repeats) not in _COVERAGE:
        basis = identity_basis(15)    # the exact law of the d = 255, m = 15 block case
        a = _unit(np.random.default_rng(1), 15)
        _COVERAGE[p, repeats] = _pipeline(p, repeats, basis, a, seed=11, chunk=500)
    return _COVERAGE[p, repeats]


def _check_coverage(ests, used, p):
    ps = np.array([e.p for e in ests])
    inside = np.array([e.lo <= p <= e.hi for e in ests])
    assert 0.93 <= inside.mean() <= 0.97, inside.mean()
    # neither tail is missed much more often than the other (the point of the skew correction)
    below = np.mean([e.hi < p for e in ests])
    above = np.mean([e.lo > p for e in ests])
    assert max(below, above) < 0.04, (below, above)
    # unbiased: the mean of the estimates is within 3 of its standard errors of p
    assert abs(ps.mean() - p) <= 3 * ps.std() / math.sqrt(len(ps))
    assert np.median(used) <= 5500
    # few false alarms from the diagnostics on a good proposal
    assert np.mean([bool(e.warnings) for e in ests]) < 0.05
    return inside


@pytest.mark.parametrize("p", PS)
def test_interval_coverage_over_500_pipelines(p):
    _check_coverage(*_coverage_run(p, 500), p)


def test_pooled_coverage_over_1500_pipelines():
    inside = np.concatenate([[e.lo <= p <= e.hi for e in _coverage_run(p, 500)[0]] for p in PS])
    assert 0.935 <= inside.mean() <= 0.965, inside.mean()


@pytest.mark.slow
@pytest.mark.parametrize("p", PS)
def test_interval_coverage_over_1000_pipelines(p):
    _check_coverage(*_coverage_run(p, 1000), p)


@pytest.mark.slow
@pytest.mark.parametrize("p", PS)
def test_full_dimension_coverage_over_1000_pipelines(p):
    """d = 255 itself (the fast tests use its exact 15-dimensional reduction)."""
    basis, a = _block_case()
    ests, used = _pipeline(p, 1000, basis, a, seed=13, chunk=100)
    _check_coverage(ests, used, p)


def test_nonlinear_parabolic_limit_state():
    """Failure z_1 >= beta + kappa/2 z_2^2 in d = 30: P = E[Phi(-beta - kappa z_2^2 / 2)] by
    quadrature."""
    beta, kappa, d = 4.0, 0.4, 30
    exact, _ = integrate.quad(lambda x: stats.norm.pdf(x) * stats.norm.sf(beta + kappa * x * x
                                                                          / 2), -12, 12)

    def evaluate(z):
        return z[:, 0] - kappa / 2 * z[:, 1] ** 2

    res = cross_entropy(jax.random.PRNGKey(4), evaluate, identity_basis(d), beta)
    assert not res.warnings or all("ESS" in w for w in res.warnings)
    est = estimate(jax.random.PRNGKey(5), res.proposal, evaluate, 4000, beta)
    assert est.lo <= exact <= est.hi, (est.p, exact)
    assert not est.warnings


def _two_modes(d=30, rho=0.0):
    """Modes a_k^T z >= beta_k, a_1^T a_2 = rho; P(union) by scipy's bivariate normal."""
    a1 = np.zeros(d)
    a1[0] = 1
    a2 = np.zeros(d)
    a2[:2] = rho, math.sqrt(1 - rho * rho)
    betas = np.array([stats.norm.isf(2e-5), stats.norm.isf(5e-5)])
    both = stats.multivariate_normal([0, 0], [[1, rho], [rho, 1]]).cdf(-betas)
    exact = stats.norm.sf(betas).sum() - both
    return (lambda z: np.stack([z @ a1, z @ a2], axis=1)), betas, exact


def test_two_failure_modes_union():
    evaluate, betas, exact = _two_modes(rho=0.3)
    res = cross_entropy(jax.random.PRNGKey(6), evaluate, identity_basis(30), betas)
    assert len(res.proposal.thetas) == 2 and res.reached == (True, True)
    assert res.proposal.mix[1] > res.proposal.mix[0]   # pi_k ~ P_k (CE4)
    est = estimate(jax.random.PRNGKey(7), res.proposal, evaluate, 4000, betas)
    assert est.lo <= exact <= est.hi, (est.p, exact)
    assert min(est.failures_by_mode) > 500 and not est.warnings


# --------------------------------------------------------------------------- sequential, CRN


def test_run_until_reaches_the_target_half_width():
    basis, a = _block_case()
    p = 1e-5
    beta = stats.norm.isf(p)
    res = cross_entropy(jax.random.PRNGKey(8), lambda z: z @ a, basis, beta)
    est = run_until(jax.random.PRNGKey(9), res.proposal, lambda z: z @ a, beta,
                    rel_error=0.1, budget=20000, batch=500)
    assert est.rel_half_width <= 0.1 and est.n < est.n_spent <= 20000   # the pilot set aside
    assert est.lo <= p <= est.hi
    small = run_until(jax.random.PRNGKey(9), res.proposal, lambda z: z @ a, beta,
                      rel_error=0.01, budget=1000, batch=500)
    assert small.n_spent == 1000 and small.rel_half_width > 0.01


@pytest.mark.slow
def test_run_until_coverage_over_200_runs():
    """The two-stage sequential stop keeps the coverage (looking after every batch did not:
    0.88 over 50 runs at p = 1e-5; 0.96 measured here)."""
    a = _unit(np.random.default_rng(1), 15)
    p = 1e-5
    beta = stats.norm.isf(p)
    inside = []
    for r in range(200):
        k = jax.random.fold_in(jax.random.PRNGKey(41), r)
        res = cross_entropy(jax.random.fold_in(k, 0), lambda z: z @ a, identity_basis(15), beta)
        est = run_until(jax.random.fold_in(k, 1), res.proposal, lambda z: z @ a, beta,
                        rel_error=0.1, budget=200_000, batch=250)
        assert est.rel_half_width <= 0.1
        inside.append(est.lo <= p <= est.hi)
    assert 0.92 <= np.mean(inside) <= 0.98


def test_common_random_numbers_pairs_the_planners():
    basis, a = _block_case()
    beta = stats.norm.isf(1e-5)
    res = cross_entropy(jax.random.PRNGKey(10), lambda z: z @ a, basis, beta)
    out = common_random_numbers(jax.random.PRNGKey(11), res.proposal,
                                {"A": lambda z: z @ a, "B": lambda z: z @ a + 0.1}, 4000, beta)
    exact = stats.norm.sf(beta - 0.1) - stats.norm.sf(beta)
    diff, lo, hi = out.differences["B"]
    assert lo <= exact <= hi
    ea, eb = out.estimates["A"], out.estimates["B"]
    unpaired = 1.96 * math.hypot(ea.sd, eb.sd) / math.sqrt(4000)
    assert (hi - lo) / 2 < 0.8 * unpaired


# --------------------------------------------------------------------------- subset simulation


def test_subset_simulation_agrees_with_is_and_the_exact_answer():
    basis, a = _block_case()
    p = 1e-5
    beta = stats.norm.isf(p)
    sus = subset_simulation(jax.random.PRNGKey(12), lambda z: z @ a, 255, beta)
    assert sus.reached and not sus.warnings
    assert sus.lo <= p <= sus.hi
    assert sus.n_evaluated == 1000 + 900 * (len(sus.levels) - 1)
    assert 0.15 < sus.cov < 0.6
    res = cross_entropy(jax.random.PRNGKey(13), lambda z: z @ a, basis, beta)
    est = estimate(jax.random.PRNGKey(14), res.proposal, lambda z: z @ a, 4000, beta)
    assert est.lo <= p <= est.hi
    assert est.lo <= sus.hi and sus.lo <= est.hi
    json.dumps(sus.to_dict(), allow_nan=False)
    json.dumps(est.to_dict(), allow_nan=False)


def test_subset_proposal_shifts_to_the_mean_of_the_failures():
    """On a linear limit state a^T z >= beta (a in the basis' span), the failures' mean is
    a E[y | y >= beta] = a phi(beta) / Phi(-beta) (the CE-optimal shift, closed form): the
    subset levels' last failures give it without weights, and the fresh IS batch from that
    proposal holds the exact p. At p = 3e-5 the last level holds about 30 % failures, so the
    whole population's mean would fall short by about 0.25."""
    from mcjax.rare.ce import CEConfig
    from mcjax.rare.subset import subset_proposal

    basis, a = _block_case()
    p = 3e-5
    beta = stats.norm.isf(p)
    res = subset_proposal(jax.random.PRNGKey(31), lambda z: z @ a, basis, beta,
                          CEConfig(n_per_level=500))
    assert res.reached == (True,) and not res.warnings
    assert res.n_evaluated == 500 + 450 * (len(res.history) - 1)
    mu = res.proposal.means()[0]
    along = float(mu @ a)
    assert along == pytest.approx(stats.norm.pdf(beta) / p, abs=0.15)
    # the 14 other shifts are sampling noise only: about sqrt(14 / N) for N effectively
    # independent failures (the last level's ~50 failures sit on ~10-20 chains)
    assert np.linalg.norm(mu - along * a) < math.sqrt(14 / 6)
    est = estimate(jax.random.PRNGKey(32), res.proposal, lambda z: z @ a, 2000, beta)
    assert est.lo <= p <= est.hi and not est.warnings


def test_subset_simulation_is_unbiased_when_one_input_decides():
    """z_0 >= beta, every other input irrelevant (P = Phi(-beta)): the MCMC must move the one
    input that matters. Over 60 runs (250 a level) the mean of p_hat is p within 3 standard
    errors, and those are small enough to see a bias of half of p (a coordinate-wise step
    scaled by the seeds' spread froze z_0: its p_hat was biased low and spread too wide for
    this bound)."""
    d, p = 102, 1e-5
    beta = stats.norm.isf(p)
    a = np.zeros(d)
    a[0] = 1.0
    from mcjax.rare.subset import SubsetConfig

    config = SubsetConfig(n_per_level=250)
    ps = np.array([subset_simulation(jax.random.PRNGKey(400 + r), lambda z: z @ a, d, beta,
                                     config).p for r in range(60)])
    se = ps.std(ddof=1) / math.sqrt(len(ps))
    assert abs(ps.mean() - p) < 3 * se
    assert se < 0.16 * p  # the test has the power to see a bias of half of p


def test_subset_simulation_chain_factor_is_au_beck():
    from mcjax.rare.subset import _chain_factor
    # independent chains of i.i.d. indicators: no correlation; constant chains: maximal
    rng = np.random.default_rng(0)
    ind = rng.random((10, 5000)) < 0.1
    assert abs(_chain_factor(ind, ind.mean())) < 0.05
    const = np.repeat(rng.random((1, 5000)) < 0.1, 10, axis=0)
    assert _chain_factor(const, const.mean()) == pytest.approx(2 * sum(1 - k / 10
                                                                       for k in range(1, 10)))


# --------------------------------------------------------------------------- broken on purpose


def _fresh_batch(p=1e-5, n=4000):
    basis, a = _block_case()
    beta = stats.norm.isf(p)
    res = cross_entropy(jax.random.PRNGKey(15), lambda z: z @ a, basis, beta)
    z, lw = res.proposal.sample(jax.random.PRNGKey(16), n)
    return res.proposal, z, lw, z @ a, beta


def test_wrong_sign_of_the_log_weight_is_flagged():
    _, _, lw, s, beta = _fresh_batch()
    p = stats.norm.sf(beta)
    good = summarise(lw, s, beta, max_weight=10.0)
    assert good.lo <= p <= good.hi and not good.warnings
    bad = summarise(-lw, s, beta, max_weight=10.0)   # log q - log p instead of log p - log q
    assert any(w.startswith("mean weight") for w in bad.warnings)
    assert any(w.startswith("largest weight") for w in bad.warnings)
    assert not bad.lo <= p <= bad.hi


def test_missing_defensive_term_is_flagged():
    """log w without the alpha p term, on the mixture's own draws: the nominal draws get
    weights ~exp(||mu||^2 / 2), far above the bound 1/alpha; the mean weight says so."""
    prop, z, lw, s, beta = _fresh_batch()
    mu = prop.means()[0]
    lw_broken = -(np.log1p(-prop.alpha) + z @ mu - mu @ mu / 2)
    assert np.max(lw) <= math.log(1 / prop.alpha) + 1e-12
    assert np.max(lw_broken) > math.log(1 / prop.alpha) + 5
    est = summarise(lw_broken, s, beta, max_weight=prop.max_weight)
    assert any(w.startswith("mean weight") for w in est.warnings)
    assert any(w.startswith("largest weight") for w in est.warnings)


def test_missing_failure_mode_is_flagged():
    """CE on mode 1 only, estimated on both modes: the estimate misses half the probability;
    the per-mode diagnostic says so, and subset simulation (weight-free) disagrees."""
    evaluate, betas, exact = _two_modes()
    res = cross_entropy(jax.random.PRNGKey(20), lambda z: evaluate(z)[:, 0], identity_basis(30),
                        betas[0])
    est = estimate(jax.random.PRNGKey(21), res.proposal, evaluate, 4000, betas)
    assert est.hi < exact                                    # the interval visibly misses
    assert any(w.startswith("mode 1") for w in est.warnings)
    sus = subset_simulation(jax.random.PRNGKey(22), evaluate, 30, list(betas))
    assert sus.lo <= exact <= sus.hi
    assert sus.lo > est.hi                                   # the cross-check disagrees


def test_full_dimensional_shift_in_high_d_is_flagged():
    """255 shift parameters from 50 elite samples (identity basis, d = 255): the weights
    degenerate (ESS ~ 1, the estimate is off by decades); the CE run and the estimate say so."""
    a = _unit(np.random.default_rng(1), 255)
    beta = stats.norm.isf(1e-5)
    res = cross_entropy(jax.random.PRNGKey(3), lambda z: z @ a, identity_basis(255), beta,
                        CEConfig(method="ce"))
    assert any("noise-dominated" in w for w in res.warnings)
    est = estimate(jax.random.PRNGKey(4), res.proposal, lambda z: z @ a, 4000, beta)
    assert any(w.startswith("ESS") for w in est.warnings)
    assert any(w.startswith("largest failure weight") for w in est.warnings)


def test_interval_kinds():
    # a symmetric case reduces to the normal interval; skewness widens the upper side
    lo, hi = interval(1.0, 2.0, 0.0, 100)
    assert (lo, hi) == pytest.approx((1 - 0.392, 1 + 0.392), abs=1e-3)
    lo, hi = interval(1.0, 2.0, 5.0, 100)
    assert hi - 1.0 > 1.0 - lo


# --------------------------------------------------------------------------- design points


def test_design_point_finds_the_linear_design_point_in_one_step():
    """On a linear score the fitted design point (D2) is beta a exactly, so the iteration
    settles after its first shifted level (beta = 3.09 < the step cap of 4)."""
    from scipy.stats import norm

    from mcjax.rare.design import design_point

    basis, a = _block_case(3)
    beta = float(norm.isf(1e-3))
    r = design_point(jax.random.PRNGKey(0), lambda z: z @ a, basis, beta, CEConfig())
    assert r.reached == (True,) and len(r.history) == 2 and r.n_evaluated == 1000
    theta = np.array(r.proposal.thetas[0])
    np.testing.assert_allclose(basis.lift(theta[None])[0], beta * a, atol=1e-8)


def test_design_point_shrinks_the_shift_by_the_unexplained_variance():
    """score = rho a^T z + sqrt(1 - rho^2) e: the optimal mean shift of a^T z for the event
    score >= t is rho t (the design point of the linear state in (z, e)); without the
    residual term (D2) would overshoot to t / rho."""
    from mcjax.rare.design import design_point

    basis, a = _block_case(4)
    rho, t = 0.5, 3.5
    other = basis.matrix()[:, 0] - (basis.matrix()[:, 0] @ a) * a  # in span(B), orthogonal to a
    other /= np.linalg.norm(other)
    rng = np.random.default_rng(0)

    def evaluate(z):  # the noise is an input the basis does not span
        e = z[:, -1] if z.shape[1] > 255 else rng.standard_normal(len(z))
        return rho * (z @ a) + np.sqrt(1 - rho ** 2) * e

    r = design_point(jax.random.PRNGKey(1), evaluate, basis, t,
                     CEConfig(n_per_level=4000, max_levels=6))
    shift = basis.lift(np.array(r.proposal.thetas)[:1])[0]
    assert shift @ a == pytest.approx(rho * t, abs=0.15)
    assert abs(shift @ other) < 0.15


@pytest.mark.parametrize("p", [pytest.param(1e-3, marks=pytest.mark.slow), 1e-5,
                               pytest.param(1e-7, marks=pytest.mark.slow)])
def test_design_point_estimates_cover_the_exact_answer(p):
    """The whole design-point pipeline (adaptation, fresh two-stage estimate at +-10 %) on
    the linear limit state of d = 255: 95 % coverage over 200 repeats within the binomial
    range of 0.95 (0.91-0.98 holds 99.6 % of the binomial law)."""
    from scipy.stats import norm

    from mcjax.rare.design import design_point

    basis, a = _block_case(5)
    beta = float(norm.isf(p))
    hits, ratio = 0, []
    for r in range(200):
        ce = design_point(jax.random.PRNGKey(r), lambda z: z @ a, basis, beta, CEConfig())
        est = run_until(jax.random.PRNGKey(10_000 + r), ce.proposal, lambda z: z @ a, beta,
                        rel_error=0.1, budget=40_000, batch=500)
        hits += est.lo <= p <= est.hi
        ratio.append(est.p / p)
    assert 0.91 <= hits / 200 <= 0.98
    assert abs(np.mean(ratio) - 1) < 3 * np.std(ratio) / np.sqrt(200)


def test_weight_shape_statistics_do_not_underflow_for_tiny_weights():
    """ESS, the largest share and the skewness depend on the weights' shape, not their
    scale: multiplying every weight by 1e-160 (a failure at p ~ 1e-160) keeps them, where
    sum(w)^2 / sum(w^2) in plain float64 underflows to nonsense."""
    from mcjax.rare.estimate import _moments

    rng = np.random.default_rng(3)
    log_w = rng.normal(size=400)
    fail = rng.random(400) < 0.2
    a, b = _moments(log_w, fail), _moments(log_w + math.log(1e-160), fail)
    w = np.exp(log_w)[fail]
    assert float(a["ess"]) == pytest.approx(w.sum() ** 2 / (w ** 2).sum(), rel=1e-12)
    for k in ("ess", "share", "skew"):
        assert float(b[k]) == pytest.approx(float(a[k]), rel=1e-9)
    assert float(b["p"]) == pytest.approx(1e-160 * float(a["p"]), rel=1e-12)


@pytest.mark.parametrize("alpha", [0.1, 0.5])
def test_offline_gain_is_the_proposal_variance_in_closed_form(alpha):
    """offline_gain reads E_q[(w 1_F)^2] = E_p[w 1_F] off plain draws; the reference is the
    1-D integral over t = a^T z ~ N(0, 1) for q = alpha p + (1 - alpha) N(c a, I):
    E_p[w 1_F] = int_beta^inf phi(t) / (alpha + (1 - alpha) exp(c t - c^2 / 2)) dt."""
    from mcjax.rare.estimate import offline_gain

    d, beta, c, n = 12, 2.0, 2.4, 400_000
    rng = np.random.default_rng(5)
    a = _unit(rng, d)
    prop = MixtureProposal(basis=identity_basis(d), thetas=(tuple(c * a),), alpha=alpha)
    z = rng.standard_normal((n, d))
    g = offline_gain(prop, z, z @ a >= beta)
    m2, _ = integrate.quad(lambda t: stats.norm.pdf(t) / (alpha + (1 - alpha)
                                                          * math.exp(c * t - c * c / 2)),
                           beta, beta + 30.0)  # phi is 0 in float64 beyond
    p = stats.norm.sf(beta)
    assert g.n == n and g.failures == int(np.sum(z @ a >= beta))
    assert abs(g.second_moment - m2) < 4 * g.second_moment_se
    # the gain follows from the two moments (exact: 16.2 at alpha 0.1, 8.5 at 0.5); with the
    # sample's own p it matches to the moments' error (0.2 % here, about 1 % at n = 4e5)
    exact = p * (1 - p) / (m2 - p * p)
    assert g.gain == pytest.approx(exact, rel=0.02)


# ----------------------------------------------------------------- the axis mixture

UNION_COLS = np.array([30, 40, 50, 60, 70])


def _union(p: float, k: int = 5):
    """F = union of {z_j >= beta} over k coordinates of d = 102: P = 1 - Phi(beta)^k exactly,
    and no single mean shift covers it (the mean of its failures lies between the modes)."""
    beta = float(stats.norm.isf(1 - (1 - p) ** (1 / k)))
    return beta, (lambda z: z[:, UNION_COLS[:k]].max(axis=1))


def test_axis_mixture_puts_one_component_on_each_mode_of_a_union():
    """The CE optimum of the family for 5 symmetric, nearly disjoint half-spaces: a share 1/5
    on each mode's + component, shifted by E[z_j | z_j >= beta] = phi(beta) / Phi(-beta);
    the other 199 components keep only what the floor and the halving of the prior's
    share at every level leave (under 0.15 in all)."""
    from mcjax.rare.axes import axis_mixture

    beta, ev = _union(1e-5)
    c_exact = stats.norm.pdf(beta) / stats.norm.sf(beta)
    cfg = CEConfig(n_per_level=500)
    ad = axis_mixture(jax.random.PRNGKey(0), ev, identity_basis(102), beta, cfg)
    assert ad.reached == (True,) and not ad.warnings
    prop = ad.proposal
    mix, th = np.array(prop.mix), np.array(prop.thetas)
    on = np.array([label in {f"{j}+" for j in UNION_COLS} for label in prop.labels])
    assert on.sum() == 5
    for k in np.flatnonzero(on):
        assert 0.1 < mix[k] < 0.3, (prop.labels[k], mix[k])
        assert th[k].sum() == pytest.approx(c_exact, abs=0.1)   # 4.81
    assert mix[~on].sum() < 0.15


def test_axis_mixture_estimates_cover_a_union():
    """40 whole pipelines (adaptation, fresh batch of 2,000) at p = 1e-5: mean p_hat / p
    within 4 standard errors of 1, at least 34 of the 95 % intervals covering p (fewer has
    probability 0.3 % for a true 95 % interval), and a relative variance n Var(p_hat) / p^2
    below 20 (these 40 give about 5; plain MC's is 1e5). 300 pipelines per p are on the
    page."""
    from mcjax.rare.axes import axis_mixture

    p = 1e-5
    beta, ev = _union(p)
    keys = jax.random.split(jax.random.PRNGKey(7), 80)
    ratio, cover = [], 0
    for i in range(40):
        ad = axis_mixture(keys[2 * i], ev, identity_basis(102), beta, CEConfig(n_per_level=500))
        e = estimate_repeats(keys[2 * i + 1:2 * i + 2], [ad.proposal], ev, 2000, beta)[0]
        ratio.append(e.p / p)
        cover += e.lo <= p <= e.hi
    r = np.array(ratio)
    assert abs(r.mean() - 1) < 4 * r.std(ddof=1) / math.sqrt(len(r))
    assert cover >= 34
    assert 2000 * r.var(ddof=1) < 20


def test_no_mode_of_a_union_is_lost_by_the_axis_mixture():
    """80 adaptations on the 5-mode union at p = 1e-5: every mode keeps a share >= 0.05 in
    every run. Without the smoothing of the shares (A2), a mode that drew few elite samples
    at one level was drawn less at the next and vanished (3 of these 80 runs, which then
    estimated p 17-28 % low)."""
    from mcjax.rare.axes import axis_mixture

    beta, ev = _union(1e-5)
    keys = jax.random.split(jax.random.PRNGKey(3), 160)
    worst = 1.0
    for i in range(80):
        prop = axis_mixture(keys[2 * i], ev, identity_basis(102), beta,
                            CEConfig(n_per_level=500)).proposal
        mix = dict(zip(prop.labels, prop.mix, strict=True))
        worst = min(worst, *(mix[f"{j}+"] for j in UNION_COLS))
    assert worst >= 0.05
