"""A fixed mixture of one-input tails on a planner's near miss: how much a defensive mixture
of single-input shifts gains over plain Monte Carlo, measured before it becomes a method.

`python analysis/one_input_tails.py [--sweep sweeps/rare_near_miss.toml] [--threshold 0.25]
[--shift 4.0] [--steps 20 48] [--episodes 3000] [--alpha 0.1] [--seed 7] [--workers 2]`

docs/rare_events.md §3 shows what DMPC's near misses with a naturalistic leader look like:
one hard acceleration sample of SV 0 (its standard input between z = 2.9 and 5.1) at one of
steps 21-47, the rest of the episode nominal. That suggests the proposal

    q = alpha p + (1 - alpha) / J sum_{t in steps} N(c e_(SV 0, t), I),

one component per step of the window, each shifting SV 0's input of that step alone by c:
a failure with one input at z >> 0 has weight about J / exp(c z - c^2 / 2), and every weight
is at most 1 / alpha. This script draws ``--episodes`` from q (the traffic phase, then each
episode's closed loop on a process pool), and prints the events, p_hat = mean(w 1_F) with its
normal 95 % half-width, the events' ESS and largest share, and the plain-MC episodes for the
same half-width (1.96^2 (1 - p) / (p r^2)) over the episodes used. The window and the shift
come from the page's anatomy, not from an adaptation: a measurement of the family, not yet
an estimator anyone should quote (the interval is not the validated rule).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from multiprocessing import get_context

import numpy as np

_CFG = None
_PLANNER = None


def _init(cfg, planner: str, n_svs: int) -> None:
    global _CFG, _PLANNER
    from mcjax.planners import build_planner

    _CFG, _PLANNER = cfg, (planner, build_planner(cfg, planner, n_svs))


def _gap(traffic) -> float:
    from mcjax.episode import run_episode

    return float(run_episode(_CFG, _PLANNER[0], traffic, _PLANNER[1]).metrics["min_d_sv0"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sweep", default="sweeps/rare_near_miss.toml")
    ap.add_argument("--threshold", type=float, default=0.25, help="the event min_d_sv0 < it")
    ap.add_argument("--shift", type=float, default=4.0)
    ap.add_argument("--steps", type=int, nargs=2, default=(20, 48), metavar=("FROM", "TO"))
    ap.add_argument("--episodes", type=int, default=3000)
    ap.add_argument("--alpha", type=float, default=0.1)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args(argv)

    import jax

    from mcjax.planners import get_spec
    from mcjax.rare.proposal import MixtureProposal, identity_basis
    from mcjax.study import task_traffic
    from mcjax.sweep import load_sweep
    from mcjax.traffic.phase import TrafficSpec, input_layout, traffic_for_inputs

    sw = load_sweep(a.sweep)
    cfg, planner = sw.points()[0].config, sw.planners[0]
    lay = input_layout(TrafficSpec.from_config(cfg))
    lo, hi = a.steps
    if not 0 <= lo < hi <= lay.steps:
        raise SystemExit(f"--steps: need 0 <= FROM < TO <= {lay.steps}, got {lo} {hi}")
    cols = lay.sv_index()[lo:hi, 0]
    thetas = []
    for c in cols:
        t = np.zeros(lay.d)
        t[c] = a.shift
        thetas.append(tuple(t))
    prop = MixtureProposal(basis=identity_basis(lay.d), thetas=tuple(thetas),
                           mix=tuple([1.0] * len(thetas)), alpha=a.alpha)
    z, lw = prop.sample(jax.random.PRNGKey(a.seed), a.episodes)
    policy = get_spec(planner).occupancy
    traffic = [task_traffic(b, j, policy) for rows, b in
               traffic_for_inputs(cfg, z, [policy], lean=True) for j in range(len(rows))]
    t0 = time.perf_counter()
    with get_context("spawn").Pool(a.workers, initializer=_init,
                                   initargs=(cfg, planner, lay.n_svs)) as pool:
        gap = np.array(pool.map(_gap, traffic, chunksize=20))
    wall = time.perf_counter() - t0
    w, fail = np.exp(lw), gap < a.threshold
    y = w * fail
    n = len(y)
    p = float(y.mean())
    half = 1.96 * float(y.std(ddof=1)) / math.sqrt(n)
    print(f"{a.sweep}: {planner}, min_d_sv0 < {a.threshold}; {len(cols)} components (SV 0, "
          f"steps {lo}-{hi - 1}), shift {a.shift}, alpha {a.alpha}; {n:,} episodes, "
          f"{wall / 60:.1f} min on {a.workers} workers")
    if not fail.any():
        print("no event")
        return 0
    ess = float(w[fail].sum() ** 2 / (w[fail] ** 2).sum())
    rel = half / p
    mc = 1.96 ** 2 * (1 - p) / (p * rel ** 2)
    print(f"events {int(fail.sum())}, p_hat {p:.3g} +- {half:.2g} (+- {100 * rel:.0f} %), "
          f"ESS {ess:.1f}, largest share {float(y.max() / y.sum()):.3f}; plain MC for that "
          f"+-: {mc:.3g} episodes, {mc / n:.0f}x")
    top = z[fail][:, cols]
    steps, counts = np.unique(top.argmax(axis=1) + lo, return_counts=True)
    print("events' largest SV 0 input: z from "
          f"{top.max(axis=1).min():.2f} to {top.max(axis=1).max():.2f}, at steps "
          + ", ".join(f"{s}: {c}" for s, c in zip(steps, counts, strict=True)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
