"""The SVs' empirical acceleration distribution and inverse-CDF sampling (docs/design.md
§1.4, §1.5).

A distribution is a grid ``xi`` of accelerations [m/s^2] with the CDF at each point. The
built-in one is the highD-derived table shipped in ``mcjax/data``. Sampling maps a uniform
``u`` to an acceleration, by one of two methods:

- ``nearest``: the grid value whose CDF is nearest to ``u`` (first index on ties), as the
  authors' implementation does; samples are always grid values;
- ``interp``: the continuous inverse ``jnp.interp(u, cdf, xi)``.

Both accept a CDF window: ``u ~ U(p_lo, p_hi)`` restricts samples to a quantile range.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from mcjax.config import ConfigError, DistributionConfig

__all__ = [
    "Distribution",
    "DistributionError",
    "load_distribution",
    "builtin_distribution",
    "nearest_index",
    "cdf_window",
    "read_values",
]

BUILTIN_FILE = "highd_acceleration_cdf.csv"
# Physically meaningful accelerations: tyres give about 1 g; 3 g bounds any road vehicle.
MAX_ABS_ACC = 30.0  # [m/s^2]
# A CDF table must cover the distribution: its last value >= 1 - CDF_COVER (the highD table
# ends at 0.9999968).
CDF_COVER = 1e-3


class DistributionError(ConfigError):
    """A distribution file that cannot be used; the message names the file and the value."""


@dataclass(frozen=True, eq=False)
class Distribution:
    """An empirical acceleration distribution.

    xi: f[G] strictly increasing grid [m/s^2]; cdf: f[G] non-decreasing, within [0, 1].
    """

    xi: np.ndarray
    cdf: np.ndarray
    source: str = "builtin"

    @property
    def support(self) -> tuple[float, float]:
        return float(self.xi[0]), float(self.xi[-1])

    def pmf(self) -> np.ndarray:
        """Probability of each grid value under the ``nearest`` sampler with u ~ U(0, 1)."""
        mid = 0.5 * (self.cdf[1:] + self.cdf[:-1])
        edges = np.concatenate([[0.0], mid, [1.0]])
        return np.diff(np.clip(edges, 0.0, 1.0))

    def quantile(self, p: np.ndarray | float) -> np.ndarray:
        """Continuous quantile ``np.interp(p, cdf, xi)`` (the spec's quantile table)."""
        return np.interp(p, self.cdf, self.xi)


def _validate(xi: np.ndarray, cdf: np.ndarray, source: str) -> Distribution:
    if xi.shape != cdf.shape or xi.ndim != 1:
        raise DistributionError(f"distribution {source}: xi and cdf must be equal-length columns")
    if xi.size < 2:
        raise DistributionError(f"distribution {source}: needs at least 2 points, got {xi.size}")
    for name, arr in (("xi", xi), ("cdf", cdf)):
        bad = np.flatnonzero(~np.isfinite(arr))
        if bad.size:
            raise DistributionError(
                f"distribution {source}: {name}[{bad[0]}] = {float(arr[bad[0]])!r}: must be finite")
    d = np.diff(xi)
    if np.any(d <= 0):
        i = int(np.flatnonzero(d <= 0)[0]) + 1
        raise DistributionError(
            f"distribution {source}: xi[{i}] = {float(xi[i])!r}: xi must be strictly increasing")
    d = np.diff(cdf)
    if np.any(d < 0):
        i = int(np.flatnonzero(d < 0)[0]) + 1
        raise DistributionError(
            f"distribution {source}: cdf[{i}] = {float(cdf[i])!r}: cdf must be non-decreasing")
    if cdf[0] < 0 or cdf[-1] > 1:
        i = 0 if cdf[0] < 0 else cdf.size - 1
        raise DistributionError(
            f"distribution {source}: cdf[{i}] = {float(cdf[i])!r}: cdf must lie within [0, 1]")
    if cdf[-1] < 1 - CDF_COVER:  # the grid must cover the distribution
        raise DistributionError(
            f"distribution {source}: cdf[{cdf.size - 1}] = {float(cdf[-1])!r}: the CDF must "
            f"reach 1 (within {CDF_COVER})")
    big = np.flatnonzero(np.abs(xi) > MAX_ABS_ACC)
    if big.size:
        raise DistributionError(
            f"distribution {source}: xi[{big[0]}] = {float(xi[big[0]])!r}: accelerations must "
            f"lie within ±{MAX_ABS_ACC} m/s² (physically meaningful)")
    return Distribution(xi=xi.astype(np.float64), cdf=cdf.astype(np.float64), source=source)


def _read_columns(path: Path) -> tuple[list[str], list[list[str]]]:
    if not path.is_file():
        raise DistributionError(f"distribution.path = {str(path)!r}: file not found")
    try:
        with path.open(newline="") as fh:
            rows = [r for r in csv.reader(fh) if r and any(c.strip() for c in r)]
    except (OSError, UnicodeDecodeError) as e:
        raise DistributionError(f"distribution.path = {str(path)!r}: unreadable ({e})") from None
    if not rows:
        raise DistributionError(f"distribution.path = {str(path)!r}: empty file")
    return [c.strip().lower() for c in rows[0]], rows[1:]


def _to_float(text: str, source: str, col: str, row: int) -> float:
    try:
        return float(text)
    except ValueError:
        raise DistributionError(
            f"distribution {source}: {col} at row {row} = {text!r}: not a number") from None


def load_cdf_csv(path: str | Path) -> Distribution:
    """Read a CSV with columns ``xi`` (or ``xi_mps2``) and ``cdf``."""
    p = Path(path)
    header, rows = _read_columns(p)
    src = str(p)
    try:
        ix = next(i for i, h in enumerate(header) if h in ("xi", "xi_mps2", "a", "acc"))
        ic = header.index("cdf")
    except (StopIteration, ValueError):
        raise DistributionError(
            f"distribution {src}: header {header!r}: needs columns 'xi' and 'cdf'") from None
    for n, r in enumerate(rows):
        if len(r) != len(header):
            raise DistributionError(f"distribution {src}: row {n + 2} = {','.join(r)!r}: has "
                                    f"{len(r)} cells, the header {len(header)}")
    xi = np.array([_to_float(r[ix], src, "xi", n + 2) for n, r in enumerate(rows)])
    cdf = np.array([_to_float(r[ic], src, "cdf", n + 2) for n, r in enumerate(rows)])
    return _validate(xi, cdf, src)


def load_samples_csv(path: str | Path) -> Distribution:
    """Read raw acceleration samples (first column, header optional) into an empirical CDF.

    The grid is the distinct sample values; cdf_j = #{samples <= xi_j} / n.
    """
    p = Path(path)
    header, rows = _read_columns(p)
    src = str(p)
    first = header[0]
    values = [] if not _isnum(first) else [float(first)]
    for n, r in enumerate(rows):
        if len(r) != len(header):
            raise DistributionError(f"distribution {src}: row {n + 2} = {','.join(r)!r}: has "
                                    f"{len(r)} cells, the first row {len(header)}")
    values += [_to_float(r[0], src, "sample", n + 2) for n, r in enumerate(rows)]
    a = np.asarray(values, dtype=np.float64)
    if a.size and not np.all(np.isfinite(a)):
        i = int(np.flatnonzero(~np.isfinite(a))[0])
        raise DistributionError(f"distribution {src}: sample {i} = {float(a[i])!r}: must be finite")
    xi, counts = np.unique(a, return_counts=True)
    cdf = np.cumsum(counts) / max(a.size, 1)
    return _validate(xi, cdf, src)


def _isnum(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def builtin_distribution() -> Distribution:
    """The highD-derived default distribution shipped with mcjax."""
    ref = resources.files("mcjax").joinpath("data", BUILTIN_FILE)
    with resources.as_file(ref) as p:
        d = load_cdf_csv(p)
    return Distribution(d.xi, d.cdf, source="builtin")


def load_distribution(cfg: DistributionConfig) -> Distribution:
    if not cfg.path:
        return builtin_distribution()
    if cfg.format == "samples":
        return load_samples_csv(cfg.path)
    return load_cdf_csv(cfg.path)


def nearest_index(cdf, u):
    """Index j = argmin_j |cdf_j - u|, the first index on ties (docs/design.md §1.4), in O(log G).

    Works on numpy and JAX arrays alike (``cdf`` f[G], ``u`` any shape).
    """
    xp = _namespace(cdf, u)
    g = cdf.shape[0]
    hi = xp.clip(xp.searchsorted(cdf, u, side="left"), 0, g - 1)  # first cdf >= u
    below = xp.clip(hi - 1, 0, g - 1)
    # first index of the run of equal values at ``below`` (a flat CDF stretch)
    below = xp.searchsorted(cdf, cdf[below], side="left")
    d_hi = xp.abs(cdf[hi] - u)
    d_lo = xp.abs(cdf[below] - u)
    return xp.where(d_lo <= d_hi, below, hi)


def _namespace(*arrays):
    if any(type(a).__module__.startswith("jax") for a in arrays):
        import jax.numpy as jnp

        return jnp
    return np


def cdf_window(dist: Distribution, acc_lo: float, acc_hi: float) -> tuple[float, float]:
    """The CDF window [p_lo, p_hi] of the grid points nearest to two accelerations.

    This is how the leader's sudden-acceleration window is specified (docs/design.md §1.4): with the
    built-in table, (0.9, 1.05) m/s^2 -> (0.985100, 0.993712).
    """
    if not (math.isfinite(acc_lo) and math.isfinite(acc_hi)) or acc_lo > acc_hi:
        raise ConfigError(f"traffic.lead_acc_window_mps2 = {[acc_lo, acc_hi]!r}: invalid window")
    i_lo = int(np.argmin(np.abs(dist.xi - acc_lo)))
    i_hi = int(np.argmin(np.abs(dist.xi - acc_hi)))
    return float(dist.cdf[i_lo]), float(dist.cdf[i_hi])


def inverse_cdf(xi, cdf, u, method: str = "nearest"):
    """Map uniforms ``u`` (any shape) to accelerations [m/s^2] (JAX or numpy arrays).

    ``nearest`` returns grid values (docs/design.md §1.4); ``interp`` the continuous inverse.
    Both are non-decreasing in ``u``, which :func:`mcjax.traffic.bounds.initial_bounds` relies on.
    """
    if method == "nearest":
        return xi[nearest_index(cdf, u)]
    if method == "interp":
        xp = _namespace(xi, cdf, u)
        return xp.interp(u, cdf, xi)
    raise ConfigError(f"distribution.sampling = {method!r}: must be 'nearest' or 'interp'")


def read_values(path: str, key: str) -> np.ndarray:
    """The first column of a CSV file of values (a header line is skipped): the sample of an
    empirical draw (``scenario.random.*.path``). Errors name ``key`` and the file."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{key}.path = {path!r}: file not found")
    vals = []
    try:
        with p.open(newline="") as fh:
            rows = list(csv.reader(fh))
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{key}.path = {path!r}: unreadable ({e})") from None
    for n, row in enumerate(rows):
        if not row or not row[0].strip():
            continue
        try:
            vals.append(float(row[0]))
        except ValueError:
            if n == 0:
                continue  # a header
            raise ConfigError(f"{key}.path = {path!r}: row {n + 1} = {row[0]!r}: not a "
                              "number") from None
    a = np.asarray(vals, float)
    if not a.size or not np.all(np.isfinite(a)):
        raise ConfigError(f"{key}.path = {path!r}: needs finite values in its first column")
    return a
