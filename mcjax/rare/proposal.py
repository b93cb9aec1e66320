"""Importance-sampling proposals in the standard Gaussian space of an episode's inputs.

An episode's random inputs are z ~ p = N(0, I_d) (the traffic's uniforms are u = Phi(z)). The
proposal is a *defensive mixture of mean shifts*

    q(z) = alpha * p(z) + (1 - alpha) * sum_j pi_j * N(z; mu_j, I),   mu_j = B theta_j,

with a mean-shift basis B (d x m) of orthonormal columns. Why this family:

- Only means are adapted, never variances: sigma = 1.1 on each of 255 coordinates multiplies
  E_q[w^2] by ~300, while a shift mu costs exactly exp(||mu||^2) (E_q[w^2] of N(mu, I)).
- The shift lives in a low-dimensional span (m << d, e.g. time blocks per SV): estimating
  d parameters from N_elite samples inflates the weight variance by ~exp(d / N_elite).
- The defensive term bounds every weight: p/q <= 1/alpha, so Var_q(w * 1_F) <= p_F / alpha is
  finite whatever the shifts, and the CLT behind the intervals holds.

The likelihood ratio (the -logsumexp form keeps it exact in float64 far in the tails):

    log w(z) = log p(z) - log q(z)
             = -logsumexp([log alpha, log(1-alpha) + log pi_j + mu_j^T z - ||mu_j||^2 / 2]_j)  (W1)

The array functions (:func:`log_weight`, :func:`sample`) are pure JAX and vmappable; the
frozen :class:`MixtureProposal` wraps them, is JSON-serialisable (``to_dict`` / ``from_dict``)
so that each level's proposal can be recorded in a manifest.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mcjax.rare._x64 import x64

__all__ = ["Basis", "identity_basis", "time_block_basis", "MixtureProposal", "log_weight",
           "sample"]


# --------------------------------------------------------------------------- basis


@dataclass(frozen=True)
class Basis:
    """A mean-shift basis B f[d, m] whose column j is the normalised indicator of a group of
    coordinates: ``B[i, j] = 1/sqrt(|groups[j]|)`` for i in ``groups[j]``, else 0.

    Groups are disjoint, so B has orthonormal columns: ||B theta|| = ||theta|| (the cost
    exp(||mu||^2) reads directly off theta) and the least-squares projection of a mean
    vector on the span is simply B^T mu. Coordinates in no group are never shifted.
    ``names`` label the columns (e.g. ``"sv1:k10-19"``) for manifests and figures.
    """

    d: int
    groups: tuple[tuple[int, ...], ...]
    names: tuple[str, ...] = ()

    def __post_init__(self):
        if not isinstance(self.d, int) or self.d < 1:
            raise ValueError(f"Basis.d must be a positive int, got {self.d!r}")
        groups = tuple(tuple(int(i) for i in g) for g in self.groups)
        object.__setattr__(self, "groups", groups)
        object.__setattr__(self, "names", tuple(str(s) for s in self.names))
        if not groups:
            raise ValueError("Basis.groups must hold at least one group, got none")
        seen: set[int] = set()
        for j, g in enumerate(groups):
            if not g:
                raise ValueError(f"Basis.groups[{j}] is empty")
            bad = [i for i in g if not 0 <= i < self.d]
            if bad:
                raise ValueError(f"Basis.groups[{j}] has index {bad[0]} outside [0, {self.d})")
            if seen.intersection(g) or len(set(g)) != len(g):
                raise ValueError(f"Basis.groups[{j}] overlaps another group (groups must be "
                                 "disjoint)")
            seen.update(g)
        if self.names and len(self.names) != len(groups):
            raise ValueError(f"Basis.names has {len(self.names)} entries for {len(groups)} "
                             "groups")

    @property
    def m(self) -> int:
        """Number of columns (shift parameters per component)."""
        return len(self.groups)

    def is_identity(self) -> bool:
        return self.m == self.d and all(g == (i,) for i, g in enumerate(self.groups))

    def matrix(self) -> np.ndarray:
        """B as a dense float64 array f[d, m]."""
        b = np.zeros((self.d, self.m))
        for j, g in enumerate(self.groups):
            b[list(g), j] = 1.0 / math.sqrt(len(g))
        return b

    def lift(self, theta) -> np.ndarray:
        """mu = B theta: f[..., m] -> f[..., d]."""
        return np.asarray(theta, np.float64) @ self.matrix().T

    def project(self, mu) -> np.ndarray:
        """theta = B^T mu (least squares, B orthonormal): f[..., d] -> f[..., m]."""
        return np.asarray(mu, np.float64) @ self.matrix()

    def to_dict(self) -> dict[str, Any]:
        if self.is_identity() and not self.names:
            return {"kind": "identity", "d": self.d}
        return {"kind": "groups", "d": self.d, "groups": [list(g) for g in self.groups],
                "names": list(self.names)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Basis:
        kind = data.get("kind")
        if kind == "identity":
            return identity_basis(int(data["d"]))
        if kind == "groups":
            return cls(d=int(data["d"]), groups=tuple(tuple(g) for g in data["groups"]),
                       names=tuple(data.get("names", ())))
        raise ValueError(f"Basis.kind must be 'identity' or 'groups', got {kind!r}")


def identity_basis(d: int) -> Basis:
    """B = I_d: every coordinate shifted on its own (only sensible when d << N_elite)."""
    return Basis(d=d, groups=tuple((i,) for i in range(d)))


def time_block_basis(layout, block_steps: int, d: int | None = None) -> Basis:
    """Time blocks per SV: one column per (SV, block of ``block_steps`` consecutive steps).

    ``layout``: i[steps, svs], the index in z of SV s's input at step k (-1: no input).
    ``d``: the dimension of z (default: ``layout.max() + 1``; z may hold further inputs,
    e.g. initial conditions, which are then not shifted). Column names ``"sv{s}:k{a}-{b}"``.
    A shift theta_j moves the mean of every input in its block by theta_j/sqrt(|block|):
    a sustained deviation of that SV over that time window (e.g. a hard braking phase).
    """
    lay = np.asarray(layout)
    if lay.ndim != 2 or not np.issubdtype(lay.dtype, np.integer):
        raise ValueError(f"time_block_basis: layout must be an int array [steps, svs], got "
                         f"dtype {lay.dtype} shape {lay.shape}")
    if not isinstance(block_steps, int) or block_steps < 1:
        raise ValueError(f"time_block_basis: block_steps must be a positive int, got "
                         f"{block_steps!r}")
    d = int(lay.max()) + 1 if d is None else d
    groups, names = [], []
    steps, svs = lay.shape
    for s in range(svs):
        for k0 in range(0, steps, block_steps):
            k1 = min(steps, k0 + block_steps)
            g = [int(i) for i in lay[k0:k1, s] if i >= 0]
            if g:
                groups.append(tuple(g))
                names.append(f"sv{s}:k{k0}-{k1 - 1}")
    return Basis(d=d, groups=tuple(groups), names=tuple(names))


# --------------------------------------------------------------------------- array functions


def log_weight(z, means, log_mix, alpha):
    """log w(z) of Eq. (W1), float64 (call inside :func:`mcjax.rare._x64.x64`).

    z: f[n, d]; means: f[J, d] (mu_j); log_mix: f[J] (log pi_j); alpha: scalar in (0, 1].
    Returns f[n], every entry <= -log(alpha).
    """
    lead = jnp.full(z.shape[:-1] + (1,), jnp.log(alpha))
    terms = (z @ means.T - 0.5 * jnp.sum(means * means, axis=-1) + log_mix
             + jnp.log1p(-alpha))
    return -jax.nn.logsumexp(jnp.concatenate([lead, terms], axis=-1), axis=-1)


@partial(jax.jit, static_argnums=1)
def sample(key, n: int, means, log_mix, alpha):
    """n i.i.d. draws of q: ``(z f[n, d], component i[n], log_w f[n])``.

    Component 0 is the nominal p, component j+1 is N(mu_j, I). Components are drawn at random
    (not in fixed counts), so the n terms w * 1_F are i.i.d. and the plain variance
    estimate of their mean is the right one.
    """
    kc, kz = jax.random.split(key)
    logits = jnp.concatenate([jnp.log(alpha)[None], jnp.log1p(-alpha) + log_mix])
    comp = jax.random.categorical(kc, logits, shape=(n,))
    shifts = jnp.concatenate([jnp.zeros((1, means.shape[1]), means.dtype), means])
    z = jax.random.normal(kz, (n, means.shape[1]), dtype=means.dtype) + shifts[comp]
    return z, comp, log_weight(z, means, log_mix, alpha)


# --------------------------------------------------------------------------- proposal


def _floats(x, name: str) -> tuple[float, ...]:
    out = tuple(float(v) for v in np.asarray(x, np.float64).ravel())
    if not all(math.isfinite(v) for v in out):
        raise ValueError(f"MixtureProposal.{name} must be finite, got {out}")
    return out


@dataclass(frozen=True)
class MixtureProposal:
    """q = alpha N(0, I) + (1 - alpha) sum_j pi_j N(B theta_j, I) (Eq. W1), frozen.

    ``thetas``: J tuples of m floats (theta_j, in the basis' coordinates); ``mix``: pi_j
    (normalised on construction); ``alpha``: the defensive weight in (0, 1] (alpha = 1 with
    no components is the nominal p itself); ``labels``: one per component (e.g. the failure
    mode it was fitted to). Every weight is <= 1/alpha.
    """

    basis: Basis
    thetas: tuple[tuple[float, ...], ...] = ()
    mix: tuple[float, ...] = ()
    alpha: float = 1.0
    labels: tuple[str, ...] = ()

    def __post_init__(self):
        if not isinstance(self.basis, Basis):
            raise TypeError(f"MixtureProposal.basis must be a Basis, got "
                            f"{type(self.basis).__name__}")
        thetas = tuple(_floats(t, "thetas") for t in self.thetas)
        for j, t in enumerate(thetas):
            if len(t) != self.basis.m:
                raise ValueError(f"MixtureProposal.thetas[{j}] has {len(t)} entries, the basis "
                                 f"has m = {self.basis.m}")
        alpha = float(self.alpha)
        if not 0.0 < alpha <= 1.0:
            raise ValueError(f"MixtureProposal.alpha must be in (0, 1], got {self.alpha!r}")
        if thetas and alpha >= 1.0:
            raise ValueError(f"MixtureProposal.alpha must be < 1 with components, got {alpha}")
        if not thetas and alpha != 1.0:
            raise ValueError(f"MixtureProposal.alpha must be 1 without components, got {alpha}")
        mix = _floats(self.mix, "mix") if self.mix else (1.0 / max(len(thetas), 1),) * len(thetas)
        if len(mix) != len(thetas) or any(v <= 0 for v in mix):
            raise ValueError(f"MixtureProposal.mix must hold {len(thetas)} positive weights, "
                             f"got {mix}")
        total = sum(mix)
        labels = tuple(str(s) for s in self.labels) or tuple(f"c{j}" for j in range(len(thetas)))
        if len(labels) != len(thetas):
            raise ValueError(f"MixtureProposal.labels has {len(labels)} entries for "
                             f"{len(thetas)} components")
        object.__setattr__(self, "thetas", thetas)
        object.__setattr__(self, "mix", tuple(v / total for v in mix))
        object.__setattr__(self, "alpha", alpha)
        object.__setattr__(self, "labels", labels)

    # ---- constructors
    @classmethod
    def nominal(cls, basis: Basis | int) -> MixtureProposal:
        """q = p (every weight 1): plain Monte Carlo."""
        return cls(basis=identity_basis(basis) if isinstance(basis, int) else basis)

    @property
    def d(self) -> int:
        return self.basis.d

    @property
    def max_weight(self) -> float:
        """The bound 1/alpha on every weight (1 for the nominal law: every weight is 1)."""
        return 1.0 / self.alpha if self.thetas else 1.0

    def means(self) -> np.ndarray:
        """mu_j = B theta_j, f[J, d]."""
        if not self.thetas:
            return np.zeros((0, self.d))
        return self.basis.lift(np.array(self.thetas))

    def arrays(self):
        """(means f[J, d], log_mix f[J], alpha) as float64 jax arrays (inside x64)."""
        return (jnp.asarray(self.means(), jnp.float64),
                jnp.asarray(np.log(np.array(self.mix, np.float64)).reshape(-1), jnp.float64),
                jnp.asarray(self.alpha, jnp.float64))

    def log_weight(self, z) -> np.ndarray:
        """log w(z) (Eq. W1) for z f[n, d] -> f[n], float64 numpy."""
        z = np.asarray(z, np.float64)
        if z.ndim != 2 or z.shape[1] != self.d:
            raise ValueError(f"MixtureProposal.log_weight: z must be [n, {self.d}], got "
                             f"{z.shape}")
        with x64():
            return np.asarray(log_weight(jnp.asarray(z), *self.arrays()))

    def sample(self, key, n: int) -> tuple[np.ndarray, np.ndarray]:
        """n i.i.d. draws: ``(z f[n, d], log_w f[n])`` as float64 numpy."""
        if not isinstance(n, int) or n < 1:
            raise ValueError(f"MixtureProposal.sample: n must be a positive int, got {n!r}")
        with x64():
            z, _, lw = sample(key, n, *self.arrays())
            return np.asarray(z), np.asarray(lw)

    # ---- manifest
    def to_dict(self) -> dict[str, Any]:
        return {"family": "defensive_gaussian_mean_shift", "basis": self.basis.to_dict(),
                "thetas": [list(t) for t in self.thetas], "mix": list(self.mix),
                "alpha": self.alpha, "labels": list(self.labels)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> MixtureProposal:
        fam = data.get("family")
        if fam != "defensive_gaussian_mean_shift":
            raise ValueError(f"MixtureProposal.family must be 'defensive_gaussian_mean_shift', "
                             f"got {fam!r}")
        return cls(basis=Basis.from_dict(data["basis"]),
                   thetas=tuple(tuple(t) for t in data["thetas"]), mix=tuple(data["mix"]),
                   alpha=data["alpha"], labels=tuple(data.get("labels", ())))


def combine(proposals: Sequence[MixtureProposal], mix: Sequence[float],
            alpha: float) -> MixtureProposal:
    """One mixture from several (e.g. one per failure mode): component lists concatenated,
    each proposal's components weighted by ``mix[i]`` times its own pi_j."""
    if not proposals:
        raise ValueError("combine: proposals must not be empty")
    basis = proposals[0].basis
    thetas, pis, labels = [], [], []
    for prop, w in zip(proposals, mix, strict=True):
        if prop.basis != basis:
            raise ValueError("combine: proposals must share one basis")
        thetas += list(prop.thetas)
        pis += [w * v for v in prop.mix]
        labels += list(prop.labels)
    return MixtureProposal(basis=basis, thetas=tuple(thetas), mix=tuple(pis), alpha=alpha,
                           labels=tuple(labels))
