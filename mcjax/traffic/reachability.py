"""Forward reachable sets and occupancies of the SVs (paper Eq. 8-9, docs/design.md §2.3).

Exact projected reachable interval of the double integrator
-----------------------------------------------------------
SV model (Eq. 2): p_{j+1} = p_j + T v_j + T^2/2 a_j, v_{j+1} = v_j + T a_j, a_j in [a_lo, a_hi],
and the recursion R_j = (A R_{j-1} ⊕ B Û) ∩ X (Eq. 8b) with R_0 = {(p_0, v_0)} and
X = {p >= 0, 0 <= v <= v_adm}. R_i is the set of states reachable by input sequences whose
states 1..i all lie in X. Eliminating a_j = (v_{j+1} - v_j)/T,

    p_i = p_0 + T/2 * sum_{j<i} (v_j + v_{j+1})            (trapezoid of the speeds)

is increasing in every speed, and the admissible speed profiles (v_1..v_i) are those with
v_{j+1} - v_j in [T a_lo, T a_hi] and 0 <= v_j <= v_adm: a system of *difference
constraints*. Its solution set is a lattice (closed under componentwise max/min), so it has
a greatest element g (and a least element l) whose trapezoid gives p_max(i) (p_min(i)). g is
the shortest-path solution of the constraint graph, computed by two sweeps:

    forward  f_0 = v_0,  f_j = min(f_{j-1} + T a_hi, v_adm)
    backward g_i = f_i,  g_j = min(f_j, g_{j+1} - T a_lo)        (depends on i)

and the set is empty iff g violates a dropped constraint (g_j < 0 for a constrained j, or
g_0 < v_0). The least element is the mirror image (max, a_lo <-> a_hi, 0 <-> v_adm).

Cases (all handled by the sweeps; tests check each against brute-force sampling):
- Û straddles 0 (every practical case, the default I_0 = {±0.01} guarantees it): the
  backward sweep changes nothing, g = f, and p_max(i) is O(N) for all i at once. Saturation
  at v_adm or 0 just flattens f (resp. l).
- Û entirely positive (negative) with the speed saturating at v_adm (0) within the horizon:
  a profile may not climb so fast that it later cannot stay below v_adm, since it must keep
  accelerating by at least a_lo; the backward sweep lowers g before the saturation step.
  This costs O(N^2) and is computed only for batches that need it (``needs_full``).
- Empty intersection (e.g. Û > 0 pushes every profile above v_adm): the SV's observed motion
  contradicts the model (its accelerations or speed left the assumed sets). Returning an
  empty occupancy would let the planner ignore a vehicle, so mcjax returns the reachable
  interval of the model *without* the state constraint from that step on, a superset of
  where an SV with accelerations in Û can be, and flags the step in ``empty``.
- The position constraint p >= 0 is inactive whenever p_0 >= 0 (speeds are >= 0, so
  positions never decrease); for p_0 < 0 the interval is clipped at 0 (a superset).

``clip_from`` is the first step where X is enforced: 1 for the paper's recursion, 2 for the
authors' coarse grid, which does not clip its first step (docs/design.md §2.3.2).

The authors' approximation (``coarse_spline``, docs/design.md §2.3.2): the same exact routine
on a coarse grid of N_c steps of T N / N_c, clipping from step 2, then a quadratic interpolating
spline through the N_c + 1 values onto the fine grid. The spline is linear in the values,
so it is one fixed (N+1) x (N_c+1) matrix (:func:`spline_matrix`).
"""

from __future__ import annotations

import functools

import numpy as np

from mcjax.traffic._jax import jnp

__all__ = [
    "reach_interval",
    "spline_matrix",
    "occupancy_box",
    "occupancy",
]


def _forward(v0, a_up, dt, n, cap, clip_from, upper):
    """Forward sweep f_j = min(f_{j-1} + dt a_up, cap) for j >= clip_from (max for the least
    profile), in closed form: f[n+1] = v0 + j c, capped from clip_from on and, once capped,
    continued by c if c moves away from the cap: min(v0 + j c, cap + (j - clip_from) min(c, 0)).
    """
    j = jnp.arange(n + 1, dtype=jnp.float64)
    c = dt * a_up
    free = v0 + j * c
    if upper:
        capped = jnp.minimum(free, cap + (j - clip_from) * jnp.minimum(c, 0.0))
    else:
        capped = jnp.maximum(free, cap + (j - clip_from) * jnp.maximum(c, 0.0))
    return jnp.where(j >= clip_from, capped, free)


def _extreme_fast(p0, v0, a_up, a_dn, dt, n, cap, clip_from, upper):
    """O(N) closed form of the extreme profile when no backward constraint binds.

    With v0 inside the box the greatest profile is v_j = min(v0 + j c, cap), c = dt a_hi
    (the least: max(v0 + j c, 0), c = dt a_lo): free until the last unsaturated step m, flat
    after it. The trapezoid positions are then the free quadratic p0 + v0 j dt + c j^2 dt/2
    up to m and a straight line at the cap speed after it. ``needs_full`` flags every case
    outside these assumptions (v0 outside the box, saturation with Û not straddling 0, or
    saturation before clipping starts); the O(N^2) sweep handles those.
    """
    j = jnp.arange(n + 1, dtype=jnp.float64)
    c = dt * a_up
    towards = c > 0 if upper else c < 0
    c_safe = jnp.where(c == 0, 1.0, c)
    m = jnp.where(towards, jnp.clip(jnp.floor((cap - v0) / c_safe), 0, n), n)
    free = p0 + v0 * j * dt + 0.5 * c * j * j * dt
    f_m = v0 + m * c
    p_m = p0 + v0 * m * dt + 0.5 * c * m * m * dt
    sat = p_m + 0.5 * dt * (f_m + cap) + (j - m - 1) * dt * cap
    pos = jnp.where(j <= m, free, sat)
    v0 = jnp.asarray(v0, jnp.float64)  # also for plain Python numbers (~ on a bool is -2)
    inside = (v0 >= 0) & (v0 <= cap) if upper else v0 >= cap
    bad_dn = a_dn > 0 if upper else a_dn < 0  # Û on one side of 0: backward sweep needed
    needs = ~inside | ((m < n) & bad_dn) | (m < clip_from - 1)
    return pos, jnp.zeros(n + 1, bool), needs


def _extreme(p0, v0, a_up, a_dn, dt, n, cap, floor, clip_from, full, upper):
    """Extreme position per step and flags, for the greatest (upper) or least profile.

    Returns (pos f[n+1], empty bool[n+1], needs_full bool[]).
    """
    # Rounding-level violations are not violations: g is computed with float sums, so a
    # single-profile set (a_lo == a_hi) would otherwise look empty by one last digit.
    tol = 1e-9 * (1.0 + jnp.abs(v0) + jnp.abs(cap) + jnp.abs(floor))
    lt = (lambda a, b: a < b - tol) if upper else (lambda a, b: a > b + tol)
    op = jnp.minimum if upper else jnp.maximum
    j = jnp.arange(n + 1)
    if not full:
        return _extreme_fast(p0, v0, a_up, a_dn, dt, n, cap, clip_from, upper)
    f = _forward(v0, a_up, dt, n, cap, clip_from, upper)
    # Backward sweep for every horizon i at once: G[i, j] = g_j for horizon i (j <= i).
    i = j[:, None]
    cur = f
    cols = [None] * (n + 1)
    cols[n] = f
    for jj in range(n - 1, -1, -1):
        cur = jnp.where(j > jj, op(f[jj], cur - dt * a_dn), cur)
        cols[jj] = cur
    g = jnp.stack(cols, axis=1)  # [i, j]
    valid = j[None, :] <= i
    empty = lt(g[:, 0], v0) | jnp.any(lt(g, floor) & valid & (j[None, :] >= clip_from), axis=1)
    g = g.at[:, 0].set(v0)
    w = jnp.where((j[None, :] == 0) | (j[None, :] == i), 0.5, 1.0) * dt * valid
    w = jnp.where(i == 0, 0.0, w)
    pos = p0 + jnp.sum(w * g, axis=1)
    return pos, empty.at[0].set(False), jnp.asarray(False)


def reach_interval(p0, v0, a_lo, a_hi, dt: float, n: int, v_max, clip_from: int = 1,
                   full: bool = False):
    """Exact projected reachable position interval of one SV over n steps (module docstring).

    p0, v0, a_lo, a_hi, v_max: scalars. Returns ``(interval f[n+1, 2], empty bool[n+1],
    needs_full bool[])``; row 0 is [p0, p0]. With ``full=False`` the O(N) sweep is used and
    ``needs_full`` tells whether the O(N^2) backward sweep was required (then the result must
    be recomputed with ``full=True``; :func:`mcjax.traffic.phase.traffic_batch` does so per batch).
    """
    hi, e_hi, n_hi = _extreme(p0, v0, a_hi, a_lo, dt, n, v_max, 0.0, clip_from, full, True)
    lo, e_lo, n_lo = _extreme(p0, v0, a_lo, a_hi, dt, n, 0.0, v_max, clip_from, full, False)
    empty = e_hi | e_lo
    if full:  # the O(N) path is never empty (it flags such cases as needs_full)
        # Empty set: fall back to the unconstrained model (a documented superset), see above.
        t = dt * jnp.arange(n + 1)
        lo = jnp.where(empty, p0 + v0 * t + 0.5 * a_lo * t * t, lo)
        hi = jnp.where(empty, p0 + v0 * t + 0.5 * a_hi * t * t, hi)
    lo = jnp.where(p0 >= 0, lo, jnp.maximum(lo, 0.0))
    return jnp.stack([lo, hi], axis=-1), empty, n_hi | n_lo


@functools.cache
def spline_matrix(n_fine: int, n_coarse: int) -> np.ndarray:
    """S f[n_fine+1, n_coarse+1]: quadratic interpolating spline from the coarse grid
    t_c = 0..n_coarse (in units of the coarse step) to the fine grid, S @ values.

    The spline is SciPy's ``make_interp_spline(k=2)`` (as ``interp1d(kind='quadratic')``),
    evaluated on unit vectors; it reproduces quadratics exactly.
    """
    from scipy.interpolate import make_interp_spline

    xc = np.linspace(0.0, 1.0, n_coarse + 1)
    xf = np.linspace(0.0, 1.0, n_fine + 1)
    return make_interp_spline(xc, np.eye(n_coarse + 1), k=2)(xf)


def occupancy_box(interval, half_extent: float, midpoint_on_inversion: bool = False):
    """Longitudinal occupancy box [p_min - l, p_max + l] from a reachable interval f[..., 2].

    ``half_extent`` = l_veh: the SV's half-length plus the EV's half-length (the EV is a point
    in the NMPC, Eq. 12). With ``midpoint_on_inversion`` an interpolation artefact
    p_min > p_max is replaced by [m - l, m + l] at the midpoint m (docs/design.md §2.3.3).
    """
    lo, hi = interval[..., 0], interval[..., 1]
    if midpoint_on_inversion:
        m = 0.5 * (lo + hi)
        inv = lo > hi
        lo, hi = jnp.where(inv, m, lo), jnp.where(inv, m, hi)
    return jnp.stack([lo - half_extent, hi + half_extent], axis=-1)


def occupancy(p0, v0, a_lo, a_hi, *, dt, n: int, v_max, half_extent,
              method: str = "exact", coarse_steps: int = 4, full: bool = False):
    """Occupancy box of one SV over the horizon, f[n+1, 2], with (empty, needs_full).

    ``exact``: Eq. 8 on the fine grid. ``coarse_spline``: the authors' coarse grid + spline.
    Numbers (p0, v0, a_lo, a_hi, dt, v_max, half_extent) may be traced scalars, as the
    traffic phase passes them; ``n``, ``method``, ``coarse_steps`` and ``full`` shape arrays
    or select code and must be static.
    """
    if method == "exact":
        iv, empty, needs = reach_interval(p0, v0, a_lo, a_hi, dt, n, v_max, 1, full)
        return occupancy_box(iv, half_extent), empty, needs
    if method != "coarse_spline":
        raise ValueError(f"reachability.method = {method!r}: unknown")
    dtc = dt * n / coarse_steps
    iv, empty_c, needs = reach_interval(p0, v0, a_lo, a_hi, dtc, coarse_steps, v_max, 2, full)
    s = jnp.asarray(spline_matrix(n, coarse_steps))
    fine = jnp.stack([s @ iv[:, 0], s @ iv[:, 1]], axis=-1)
    # a fine step is flagged empty when the coarse step at or after it is
    idx = np.minimum(np.ceil(np.arange(n + 1) * coarse_steps / n).astype(int), coarse_steps)
    return occupancy_box(fine, half_extent, midpoint_on_inversion=True), empty_c[idx], needs
