"""The empirical acceleration distribution and its samplers (docs/design.md §1.4, §1.5)."""

import numpy as np
import pytest
from scipy import stats

from mcjax.config import ConfigError, DistributionConfig
from mcjax.distribution import (
    DistributionError,
    builtin_distribution,
    cdf_window,
    inverse_cdf,
    load_distribution,
    nearest_index,
)
from mcjax.traffic._jax import jax, jnp

DIST = builtin_distribution()

# docs/design.md §1.5 quantile table, np.interp(p, cdf, xi)
QUANTILES = {
    0.001: -1.9031, 0.005: -1.1473, 0.01: -0.8354, 0.025: -0.4869, 0.05: -0.3188,
    0.10: -0.1836, 0.15: -0.0933, 0.20: -0.0250, 0.25: 0.0259, 0.30: 0.0671,
    0.35: 0.1032, 0.40: 0.1356, 0.45: 0.1656, 0.50: 0.1949, 0.55: 0.2239,
    0.60: 0.2537, 0.65: 0.2855, 0.70: 0.3212, 0.75: 0.3637, 0.80: 0.4152,
    0.85: 0.4783, 0.90: 0.5628, 0.95: 0.6938, 0.975: 0.8142, 0.99: 0.9655,
    0.995: 1.0893, 0.999: 1.3842,
}


def brute_nearest(cdf, u):
    """argmin_j |cdf_j - u| per u; np.argmin returns the first index on ties."""
    cdf, u = np.asarray(cdf), np.asarray(u)
    return np.argmin(np.abs(cdf[None, :] - u.reshape(-1, 1)), axis=1).reshape(u.shape)


# ----------------------------------------------------------------------------- shipped table


def test_builtin_grid_support_and_cdf_ends():
    assert DIST.xi.shape == (1000,) and DIST.cdf.shape == (1000,)
    assert DIST.support == pytest.approx((-3.43, 2.27), abs=1e-12)
    np.testing.assert_allclose(DIST.xi, np.linspace(-3.43, 2.27, 1000), atol=1e-8)
    assert np.all(np.diff(DIST.cdf) > 0)  # strictly increasing (docs/design.md §1.5)
    assert DIST.cdf[0] == pytest.approx(1.630e-6, rel=1e-3)
    assert DIST.cdf[-1] == pytest.approx(0.99999678, abs=1e-8)


def test_mean_and_std_from_the_nearest_sampler_pmf():
    pmf = DIST.pmf()
    assert pmf.shape == DIST.xi.shape and np.all(pmf >= 0)
    assert pmf.sum() == pytest.approx(1.0, abs=1e-12)
    mean = float(pmf @ DIST.xi)
    std = float(np.sqrt(pmf @ (DIST.xi - mean) ** 2))
    assert round(mean, 3) == 0.186 and abs(mean - 0.1856) < 1e-4
    assert round(std, 3) == 0.332 and abs(std - 0.3322) < 1e-4


@pytest.mark.parametrize("p", sorted(QUANTILES))
def test_quantile_table(p):
    assert float(DIST.quantile(p)) == pytest.approx(QUANTILES[p], abs=1e-4)


def test_quantile_is_vectorised():
    ps = np.array(sorted(QUANTILES))
    np.testing.assert_allclose(DIST.quantile(ps), [QUANTILES[p] for p in ps], atol=1e-4)


# ----------------------------------------------------------------------------- nearest index


def _test_us(cdf, rng, n=4000):
    """Random u plus the CDF values themselves, midpoints and points outside [0, 1]."""
    cdf = np.asarray(cdf)
    mids = 0.5 * (cdf[1:] + cdf[:-1])
    return np.concatenate([rng.uniform(-0.05, 1.05, n), cdf, mids, [-1.0, 0.0, 1.0, 2.0]])


def test_nearest_index_matches_brute_force_on_the_builtin_cdf():
    rng = np.random.default_rng(0)
    u = _test_us(DIST.cdf, rng)
    want = brute_nearest(DIST.cdf, u)
    np.testing.assert_array_equal(nearest_index(DIST.cdf, u), want)
    got_jax = nearest_index(jnp.asarray(DIST.cdf), jnp.asarray(u))
    assert isinstance(got_jax, jax.Array)
    np.testing.assert_array_equal(np.asarray(got_jax), want)


# Dyadic values make the distances exact, so u halfway between two CDF values is a true tie.
FLAT_CDF = np.array([0.0, 0.125, 0.25, 0.25, 0.25, 0.5, 0.625, 0.625, 0.875, 1.0, 1.0])


@pytest.mark.parametrize("u,want", [
    (0.0625, 0),  # tie between cdf 0 and 0.125 -> first
    (0.1875, 1),  # tie between 0.125 and the flat run of 0.25 -> 1
    (0.25, 2),  # exactly on a flat run -> its first index
    (0.375, 2),  # tie between the run 0.25 (first index 2) and 0.5
    (0.5625, 5),  # tie between 0.5 and the run of 0.625
    (0.625, 6),
    (0.75, 6),  # tie between the run of 0.625 and 0.875
    (0.9375, 8),  # tie between 0.875 and the final run of 1.0
    (1.0, 9),
    (1.5, 9),  # beyond the end: first index of the last run
    (-0.5, 0),
])
def test_nearest_index_exact_ties_and_flat_stretches(u, want):
    assert brute_nearest(FLAT_CDF, np.array([u]))[0] == want  # the test's own reference
    assert int(nearest_index(FLAT_CDF, np.array([u]))[0]) == want
    assert int(nearest_index(jnp.asarray(FLAT_CDF), jnp.asarray([u]))[0]) == want
    assert int(nearest_index(FLAT_CDF, np.float64(u))) == want  # scalar u


@pytest.mark.parametrize("backend", ["numpy", "jax"])
def test_nearest_index_random_cdfs_with_flat_stretches(backend):
    rng = np.random.default_rng(1)
    for _ in range(30):
        g = 24  # fixed shapes: one compilation of the JAX path
        steps = rng.choice([0.0, 0.0, 0.25, 0.5, 1.0], size=g) * rng.integers(1, 4, size=g)
        cdf = np.cumsum(steps)
        cdf = cdf / max(cdf[-1], 1.0) if rng.random() < 0.8 else cdf / 64.0  # also not in [0,1]
        u = np.concatenate([_test_us(cdf, rng, 300), rng.choice(cdf, 50)])
        want = brute_nearest(cdf, u)
        if backend == "jax":
            got = np.asarray(nearest_index(jnp.asarray(cdf), jnp.asarray(u)))
        else:
            got = nearest_index(cdf, u)
        np.testing.assert_array_equal(got, want)


def test_nearest_index_keeps_the_shape_of_u():
    u = np.random.default_rng(2).random((3, 5, 2))
    got = nearest_index(DIST.cdf, u)
    assert got.shape == u.shape
    np.testing.assert_array_equal(got, brute_nearest(DIST.cdf, u))


# ----------------------------------------------------------------------------- sampling laws


def _dist_cdf(x):
    return np.interp(x, DIST.xi, DIST.cdf)


def test_interp_sampler_follows_the_cdf_ks():
    u = jax.random.uniform(jax.random.PRNGKey(0), (20000,), dtype=jnp.float64)
    a = np.asarray(inverse_cdf(jnp.asarray(DIST.xi), jnp.asarray(DIST.cdf), u, "interp"))
    assert a.min() >= DIST.xi[0] and a.max() <= DIST.xi[-1]
    assert stats.kstest(a, _dist_cdf).pvalue > 0.01
    # power check: the same samples are clearly not from a distribution shifted by 0.02
    assert stats.kstest(a, lambda x: _dist_cdf(x - 0.02)).pvalue < 1e-6


def test_nearest_sampler_follows_the_pmf_chi_square():
    rng = np.random.default_rng(3)
    a = inverse_cdf(DIST.xi, DIST.cdf, rng.random(20000), "nearest")
    idx = np.searchsorted(DIST.xi, a)
    np.testing.assert_array_equal(DIST.xi[idx], a)  # samples are grid values
    # group neighbouring grid points into 25 bins of about equal pmf mass
    pmf = DIST.pmf()
    group = np.minimum((np.cumsum(pmf) - 0.5 * pmf) * 25, 24).astype(int)
    expected = np.bincount(group, weights=pmf, minlength=25) * a.size
    observed = np.bincount(group[idx], minlength=25)
    assert expected.min() > 5
    assert stats.chisquare(observed, expected).pvalue > 0.01
    # and the pmf is that of the u ~ U(0, 1) nearest-index rule
    u = (np.arange(200000) + 0.5) / 200000
    freq = np.bincount(nearest_index(DIST.cdf, u), minlength=DIST.xi.size) / u.size
    np.testing.assert_allclose(freq, pmf, atol=2e-5)


def test_leader_window_from_acceleration_range():
    lo, hi = cdf_window(DIST, 0.9, 1.05)
    assert lo == pytest.approx(0.985100, abs=1e-6)
    assert hi == pytest.approx(0.993712, abs=1e-6)
    u = np.concatenate([[lo, hi], np.random.default_rng(4).uniform(lo, hi, 5000)])
    for method in ("nearest", "interp"):
        a = np.asarray(inverse_cdf(DIST.xi, DIST.cdf, u, method))
        assert a.min() >= 0.9006 and a.max() <= 1.0490, method
        a_j = np.asarray(inverse_cdf(jnp.asarray(DIST.xi), jnp.asarray(DIST.cdf),
                                     jnp.asarray(u), method))
        np.testing.assert_allclose(a_j, a, rtol=0, atol=1e-15)  # jnp.interp: last-bit rounding
    dense = np.linspace(lo, hi, 100001)
    assert np.unique(inverse_cdf(DIST.xi, DIST.cdf, dense)).size == 27  # docs/design.md §1.4
    mean = float(np.mean(inverse_cdf(DIST.xi, DIST.cdf, dense)))
    assert mean == pytest.approx(0.962, abs=1e-3)


def test_cdf_window_rejects_bad_windows_and_inverse_cdf_bad_method():
    with pytest.raises(ConfigError, match="lead_acc_window"):
        cdf_window(DIST, 1.0, 0.5)
    with pytest.raises(ConfigError, match="lead_acc_window"):
        cdf_window(DIST, float("nan"), 0.5)
    with pytest.raises(ConfigError, match="distribution.sampling"):
        inverse_cdf(DIST.xi, DIST.cdf, np.array([0.5]), "linear")


def test_samplers_are_non_decreasing_in_u():
    u = np.sort(np.random.default_rng(5).random(5000))
    for method in ("nearest", "interp"):
        assert np.all(np.diff(inverse_cdf(DIST.xi, DIST.cdf, u, method)) >= 0)


# ----------------------------------------------------------------------------- files

def V(value_re):
    """A value in a message: ``0.2`` or its numpy-2 repr ``np.float64(0.2)``."""
    return rf"(?:np\.float64\()?{value_re}\)?"


GOOD = "xi,cdf\n-1.0,0.1\n0.0,0.5\n1.0,1.0\n"


def _load(tmp_path, text, fmt="cdf", name="d.csv"):
    p = tmp_path / name
    p.write_text(text)
    return load_distribution(DistributionConfig(path=str(p), format=fmt))


def test_a_good_cdf_file_loads(tmp_path):
    d = _load(tmp_path, GOOD)
    np.testing.assert_array_equal(d.xi, [-1.0, 0.0, 1.0])
    np.testing.assert_array_equal(d.cdf, [0.1, 0.5, 1.0])
    assert d.source.endswith("d.csv")
    d2 = _load(tmp_path, GOOD.replace("xi,cdf", " XI_MPS2 , CDF "))  # header is normalised
    np.testing.assert_array_equal(d2.cdf, d.cdf)


def test_missing_file(tmp_path):
    missing = tmp_path / "nope.csv"
    with pytest.raises(DistributionError, match="not found") as e:
        load_distribution(DistributionConfig(path=str(missing)))
    assert "nope.csv" in str(e.value)


@pytest.mark.parametrize("text,needle", [
    ("xi,cdf\n-1.0,0.1\nnan,0.5\n1.0,1.0\n", r"xi\[1\] = " + V("nan") + ": must be finite"),
    ("xi,cdf\n-1.0,0.1\n0.5,0.5\n0.2,1.0\n",
     r"xi\[2\] = " + V(r"0\.2") + ": xi must be strictly increasing"),
    ("xi,cdf\n-1.0,0.1\n0.0,0.1\n0.0,1.0\n",
     r"xi\[2\] = " + V(r"0\.0") + ": xi must be strictly increasing"),
    ("xi,cdf\n-1.0,0.5\n0.0,0.4\n1.0,1.0\n",
     r"cdf\[1\] = " + V(r"0\.4") + ": cdf must be non-decreasing"),
    ("xi,cdf\n-1.0,0.1\n0.0,0.5\n1.0,1.2\n",
     r"cdf\[2\] = " + V(r"1\.2") + r": cdf must lie within \[0, 1\]"),
    ("xi,cdf\n-1.0,-0.1\n0.0,0.5\n1.0,1.0\n", r"cdf\[0\] = " + V(r"-0\.1") + ": cdf must lie"),
    ("xi,cdf\n0.0,0.5\n", "needs at least 2 points, got 1"),
    ("acc_x,prob\n-1.0,0.1\n0.0,0.5\n", "needs columns 'xi' and 'cdf'"),
    ("xi,cdf\n-1.0,0.1\n0.0,abc\n1.0,1.0\n", "cdf at row 3 = 'abc': not a number"),
    ("xi,cdf\n-1.0,0.1\n,0.5\n1.0,1.0\n", "xi at row 3 = '': not a number"),
    ("", "empty file"),
])
def test_bad_cdf_files_raise_distribution_errors(tmp_path, text, needle):
    with pytest.raises(DistributionError, match=needle) as e:
        _load(tmp_path, text)
    assert isinstance(e.value, ConfigError)
    assert "d.csv" in str(e.value)  # the message names the file


def test_distribution_error_is_a_config_error():
    assert issubclass(DistributionError, ConfigError)


def test_ragged_row_raises_distribution_error(tmp_path):
    with pytest.raises(DistributionError):
        _load(tmp_path, "xi,cdf\n-1.0,0.1\n0.5\n1.0,1.0\n")


@pytest.mark.parametrize("header", ["", "a\n"])
def test_raw_samples_build_an_empirical_cdf(tmp_path, header):
    samples = [0.3, -0.2, 0.3, 1.5, -0.2, -0.2, 0.0, 0.7]
    d = _load(tmp_path, header + "\n".join(map(str, samples)) + "\n", fmt="samples")
    np.testing.assert_array_equal(d.xi, np.unique(samples))
    want = [np.mean(np.asarray(samples) <= x) for x in d.xi]
    np.testing.assert_allclose(d.cdf, want, rtol=0, atol=1e-15)
    assert d.cdf[-1] == 1.0
    # the loaded table is usable by the samplers
    a = inverse_cdf(d.xi, d.cdf, np.random.default_rng(6).random(100))
    assert set(np.unique(a)) <= set(d.xi)


def test_raw_samples_errors(tmp_path):
    with pytest.raises(DistributionError, match="sample 1 = " + V("inf") + ": must be finite"):
        _load(tmp_path, "a\n0.1\ninf\n0.3\n", fmt="samples")
    with pytest.raises(DistributionError, match="at least 2 points"):
        _load(tmp_path, "0.5\n0.5\n0.5\n", fmt="samples")
    with pytest.raises(DistributionError, match="not a number"):
        _load(tmp_path, "a\n0.1\nfast\n", fmt="samples")


def test_builtin_is_used_for_an_empty_path():
    d = load_distribution(DistributionConfig())
    assert d.source == "builtin"
    np.testing.assert_array_equal(d.cdf, DIST.cdf)
