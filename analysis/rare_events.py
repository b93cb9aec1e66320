"""docs/rare_events.md: the validation of mcjax's rare-event estimation, from runs.

`python analysis/rare_events.py --plain DIR --collision DIR --rare DIR [--out FILE]`:

- known answers in the traffic's own dimension: a linear limit state in the standard space
  of the default scenario's inputs (d = K S), exact p = 1e-3, 1e-5, 1e-7, the whole
  pipeline (iCE adaptation in the time-block basis, fresh-batch estimate) repeated;
- traffic only, brute force: an event of the SVs alone at p ~ 1e-5, counted in >= 1e7
  plain episodes of the vmapped traffic phase (keys, not z) against the estimate (z path),
  and subset simulation (no weights) on the same event;
- planners in the loop, from `mcjax` outputs: `--plain`, a plain `mcjax run` of DMPC
  (10,000 episodes), against `--collision`, `mcjax estimate` of the same event from <= 1,000
  episodes; `--rare`, `mcjax estimate` of a rarer DMPC event.

`make rare-events` runs the three mcjax commands and this script. Every number on the page
is computed here or read from those outputs.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from common import read_complete

from mcjax.config import Config
from mcjax.distribution import load_distribution
from mcjax.estimation import (
    SUBSET_MIN_FAILURES,
    SUBSET_MIN_REPLICATES,
    combine_subset,
    plain_mc_episodes,
    replay_subset,
)
from mcjax.io import atomic_write
from mcjax.rare import (
    CEConfig,
    SubsetConfig,
    cross_entropy,
    cross_entropy_repeats,
    estimate_repeats,
    run_until,
    subset_simulation,
    time_block_basis,
)
from mcjax.rare.axes import axis_mixture
from mcjax.rare.proposal import identity_basis
from mcjax.rare.subset import subset_proposal
from mcjax.stats import wilson
from mcjax.traffic._jax import x64
from mcjax.traffic.models import SVState, rollout, rollout_from_uniforms
from mcjax.traffic.phase import TrafficSpec, input_layout, phase_params

Z95 = 1.959963984540054


def _pct(x: float) -> str:
    return f"{100 * x:.0f} %" if math.isfinite(x) else "unbounded (no events)"


def _nan(d: dict) -> dict:
    """A stored estimate with its nulls (NaN in JSON) as NaN."""
    return {k: (math.nan if v is None else v) for k, v in d.items()}


def _g(x: float) -> str:
    return f"{x:.3g}"


# ----------------------------------------------------------------- known answers


def _subset_repeats(keys, evaluate, d: int, beta: float, basis, kind: str):
    """One pipeline per key. ``subset-is``: subset simulation's levels (500 a level), then a
    fresh importance-sampling batch of 2,000 from the mean of the last level's failures;
    ``subset``: 4 independent replicates of 250 a level, combined as `mcjax estimate` does
    (interval from their spread); ``subset-1``: one run of 500 a level with Au & Beck's
    interval (what an estimate with fewer than 4 replicates reports)."""
    out = []
    for i, k in enumerate(keys):
        if kind == "subset-is":
            ad = subset_proposal(k, evaluate, basis, beta, CEConfig(n_per_level=500))
            e = estimate_repeats(keys[i:i + 1], [ad.proposal], evaluate, 2000, beta)[0]
            out.append({"p": e.p, "lo": e.lo, "hi": e.hi, "rel": e.rel_half_width,
                        "used": ad.n_evaluated + e.n, "warned": bool(e.warnings)})
            continue
        reps, n = (4, 250) if kind == "subset" else (1, 500)
        runs = [{**subset_simulation(jax.random.fold_in(k, j), evaluate, d, beta,
                                     SubsetConfig(n_per_level=n)).to_dict(), "n_per_level": n}
                for j in range(reps)]
        used = sum(int(r["n_evaluated"]) for r in runs)
        e = combine_subset(runs, SUBSET_MIN_FAILURES, used)
        # warned: any warning beyond the one a run of fewer than 4 replicates always carries
        few = int(reps < SUBSET_MIN_REPLICATES)
        out.append({"p": e["p"], "lo": e["lo"], "hi": e["hi"], "rel": e["rel_half_width"],
                    "used": used, "warned": len(e["warnings"]) > few})
    return out


def _fresh_batches(adapted, keys, evaluate, beta: float) -> list[dict]:
    """One fresh batch of 2,000 from each adapted proposal (``CEResult`` each), as the
    pipeline rows of :func:`known_answers`."""
    ests = estimate_repeats(keys, [r.proposal for r in adapted], evaluate, 2000, beta)
    return [{"p": e.p, "lo": e.lo, "hi": e.hi, "rel": e.rel_half_width,
             "used": r.n_evaluated + e.n, "warned": bool(e.warnings)}
            for r, e in zip(adapted, ests, strict=True)]


def known_answers(repeats: int, seed: int = 0,
                  methods=("ice", "ce", "subset-is", "subset", "subset-1", "subset:one input",
                           "axes:union")) -> list[dict]:
    """The linear limit state a^T z >= beta, ||a|| = 1, a in the span of the default
    scenario's time-block basis, P = Phi(-beta) exactly; each repeat is a full pipeline.
    ``subset:one input``: subset simulation (as ``subset``) on a = e_0, where one input
    decides. ``axes:union``: the axis mixture (identity basis) on the union of
    {z_j >= beta} over SV 0's inputs at 5 steps, P = 1 - Phi(beta)^5."""
    from scipy.stats import norm

    cfg = Config()
    lay = input_layout(TrafficSpec.from_config(cfg))
    basis = time_block_basis(lay.sv_index(), 10, lay.d)
    rng = np.random.default_rng(seed)
    c = rng.standard_normal(basis.m)
    a = basis.matrix() @ (c / np.linalg.norm(c))
    out = []
    for j, (method, p) in enumerate((m, p) for m in methods for p in (1e-3, 1e-5, 1e-7)):
        beta = float(norm.isf(p))
        if method.endswith(":union"):
            beta = float(norm.isf(1 - (1 - p) ** (1 / len(UNION_STEPS))))
        t0 = time.perf_counter()
        keys = jax.random.split(jax.random.PRNGKey(seed * 100 + j), 2 * repeats)

        direction = a
        if method.endswith(":one input"):
            direction = np.zeros(lay.d)
            direction[0] = 1.0

        def evaluate(z, direction=direction):
            return z @ direction

        if method.endswith(":union"):
            cols = lay.sv_index()[list(UNION_STEPS), 0]

            def evaluate(z, cols=cols):
                return z[:, cols].max(axis=1)

        if method == "axes:union":
            runs = _fresh_batches([axis_mixture(k, evaluate, identity_basis(lay.d), beta,
                                                CEConfig()) for k in keys[:repeats]],
                                  keys[repeats:], evaluate, beta)
        elif method.startswith("subset"):
            runs = _subset_repeats(keys[:repeats], evaluate, lay.d, beta, basis,
                                   method.split(":")[0])
        else:
            runs = _fresh_batches(cross_entropy_repeats(keys[:repeats], evaluate, basis, beta,
                                                        CEConfig(method=method)),
                                  keys[repeats:], evaluate, beta)
        ph = np.array([x["p"] for x in runs])
        cover = np.array([x["lo"] <= p <= x["hi"] for x in runs])
        k = int(cover.sum())
        lo, hi = wilson(k, repeats)
        rel = np.array([x["rel"] for x in runs])
        used = np.array([x["used"] for x in runs])
        mc = plain_mc_episodes(p, float(np.median(rel)))
        out.append({"method": method, "p": p, "d": lay.d, "m": basis.m, "repeats": repeats,
                    "mean_ratio": float(ph.mean() / p),
                    "mean_se": float(ph.std(ddof=1) / math.sqrt(repeats) / p),
                    "coverage": k / repeats, "cov_lo": lo, "cov_hi": hi,
                    "rel_median": float(np.median(rel)), "episodes": float(used.mean()),
                    "mc_episodes": mc, "ratio": mc / float(used.mean()),
                    "warned": int(sum(x["warned"] for x in runs)),
                    "wall_s": time.perf_counter() - t0})
    return out


UNION_STEPS = (30, 33, 37, 40, 43)  # five steps in the range of the near misses' extreme input

# ----------------------------------------------------------------- traffic only


def _traffic_fns(cfg: Config):
    """(score of plain episodes by key, score of episodes by z): SV 0's speed at the end of
    the episode."""
    dist = load_distribution(cfg.distribution)
    spec = TrafficSpec.from_config(cfg)
    with x64():
        params = phase_params(cfg, dist)
        init = SVState(jnp.asarray(cfg.scenario.sv_x0_m, jnp.float64),
                       jnp.asarray(cfg.scenario.sv_v0_mps, jnp.float64))
    k, s = spec.steps, spec.n_svs

    def score(states):
        return states.v[-1, 0]

    @jax.jit
    def by_key(seed, idx):
        master = jax.random.PRNGKey(seed)

        def one(i):
            key = jax.random.fold_in(jax.random.fold_in(master, i), 0)
            st, _ = rollout(init, key, params.traffic, k, spec.models, spec.sampling)
            return score(st)

        return jax.vmap(one)(idx)

    @jax.jit
    def by_z(z):
        u = jnp.clip(jax.scipy.special.ndtr(z), 0.0, 1.0 - 2.0 ** -53)

        def one(ui):
            st, _ = rollout_from_uniforms(init, ui[:k * s].reshape(k, s), params.traffic,
                                          spec.models, spec.sampling)
            return score(st)

        return jax.vmap(one)(u)

    return by_key, by_z, input_layout(spec)


TRAFFIC_CASE = {"traffic.lead_acc_window_mps2": (-3.43, 2.27)}


def traffic_only(n_brute: int, chunk: int = 200_000, is_budget: int = 200_000,
                 per_level: int = 2000) -> dict:
    """The traffic-only event against brute force: a threshold from one brute-force run of
    ``n_brute``, the count in a second; CE importance sampling (to +-10 %, at most
    ``is_budget`` episodes) and one subset simulation (``per_level`` a level) of it."""
    cfg = Config().replace(**TRAFFIC_CASE)
    by_key, by_z, lay = _traffic_fns(cfg)
    with x64():
        t0 = time.perf_counter()
        # the threshold: the 1e-5 upper quantile of a first brute-force run (seed 1) ...
        first = np.concatenate([np.asarray(by_key(1, jnp.arange(i, min(i + chunk, n_brute))))
                                for i in range(0, n_brute, chunk)])
        thr = float(np.sort(first)[-int(round(1e-5 * n_brute))])
        # ... and the probability counted in a second, independent one (seed 2)
        count = 0
        for i in range(0, n_brute, chunk):
            count += int(np.sum(np.asarray(by_key(2, jnp.arange(i, min(i + chunk, n_brute))))
                                >= thr))
        brute_s = time.perf_counter() - t0
    lo, hi = wilson(count, n_brute)

    def evaluate(z):
        with x64():
            return np.asarray(by_z(jnp.asarray(z)))

    basis = time_block_basis(lay.sv_index(), 10, lay.d)
    t0 = time.perf_counter()
    ce = cross_entropy(jax.random.PRNGKey(11), evaluate, basis, thr, CEConfig(method="ce"))
    est = run_until(jax.random.PRNGKey(12), ce.proposal, evaluate, thr, rel_error=0.1,
                    budget=is_budget, batch=1000)
    is_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    ss = subset_simulation(jax.random.PRNGKey(13), evaluate, lay.d, thr,
                           SubsetConfig(n_per_level=per_level))
    ss_s = time.perf_counter() - t0
    used = ce.n_evaluated + est.n_spent
    return {"n_brute": n_brute, "threshold": thr, "count": count, "p_brute": count / n_brute,
            "brute_lo": lo, "brute_hi": hi, "brute_s": brute_s, "d": lay.d, "m": basis.m,
            "is": est.to_dict(), "is_episodes": used, "ce_levels": len(ce.history),
            "is_s": is_s, "ce_warnings": list(ce.warnings),
            "mc_episodes": plain_mc_episodes(est.p, est.rel_half_width),
            "ss": {"p": ss.p, "lo": ss.lo, "hi": ss.hi, "cov": ss.cov,
                   "episodes": ss.n_evaluated, "levels": len(ss.levels)}, "ss_s": ss_s}


# ----------------------------------------------------------------- planners in the loop


def anatomy(d: str, outputs: dict) -> dict | None:
    """What a subset-simulation estimate's failures look like, from its rows: the replay
    recovers every row's standard inputs; per replicate its p, the lineages of each level
    (distinct level-0 draws the population descends from) and of the failures; over all
    failures, SV 0's largest input and the step where it sits."""
    from mcjax.config import from_dict
    from mcjax.rare.event import parse_event

    df, man = outputs[d]
    res = man["estimate"]["results"]
    if man["estimate"]["options"]["method"] != "subset" or len(res) != 1:
        return None
    r = res[0]
    _, rows, z, runs = replay_subset(man, df, r)
    ev = np.asarray(parse_event(man["estimate"]["options"]["event"], rows.columns)
                    .evaluate(rows), bool)
    cfg = from_dict(man["points"][0]["config"])
    lay = input_layout(TrafficSpec.from_config(cfg))
    sv0 = lay.sv_index()[:, 0]
    big = z[ev][:, sv0]
    step = big.argmax(axis=1)
    top = np.abs(z[ev][:, :lay.steps * lay.n_svs]).argmax(axis=1)
    steps, counts = np.unique(step, return_counts=True)
    return {"dir": d, "event": man["estimate"]["options"]["event"], "failures": int(ev.sum()),
            "replicates": [{"p": x["p"], "lineages": [lv["lineages"] for lv in x["levels"]],
                            "failure_lineages": x["failure_lineages"],
                            "budget_cut": x["budget_cut"]} for x in runs],
            "max_lo": float(big.max(axis=1).min()) if len(big) else math.nan,
            "max_hi": float(big.max(axis=1).max()) if len(big) else math.nan,
            "step_lo": int(step.min()) if len(step) else -1,
            "step_hi": int(step.max()) if len(step) else -1,
            "steps": {int(k): int(v) for k, v in zip(steps, counts, strict=True)},
            "sv0_largest": float(np.isin(top, sv0).mean()) if len(top) else math.nan}


def _estimate(d: str, outputs: dict) -> tuple[dict, dict]:
    df, man = outputs[d]
    res = man["estimate"]["results"]
    assert len(res) == 1, f"{d}: one (point, planner) expected"
    return res[0], man


def _runs_of(mask: np.ndarray) -> str:
    """Steps where mask holds, as runs ("6-16 (low), 18-21 (high)")."""
    out, k = [], 0
    idx = np.flatnonzero(mask != 0)
    while k < len(idx):
        j = k
        while j + 1 < len(idx) and idx[j + 1] == idx[j] + 1 and mask[idx[j + 1]] == mask[idx[k]]:
            j += 1
        out.append(f"{'low' if mask[idx[k]] < 0 else 'high'} over steps {idx[k]}-{idx[j]}"
                   if j > k else f"{'low' if mask[idx[k]] < 0 else 'high'} at step {idx[k]}")
        k = j + 1
    return ", ".join(out) if out else "nowhere far from 0"


def collision_shape(plain, man: dict) -> dict:
    """The collisions' mean standard inputs per SV and step (from the plain run's episode
    numbers: their inputs are a function of seed and index), and the R^2 of a linear fit of
    the score on all inputs."""
    from mcjax.config import from_dict
    from mcjax.rare.event import parse_score
    from mcjax.traffic.phase import standard_inputs

    cfg = from_dict(man["points"][0]["config"])
    plain = plain.sort_values("episode")
    z = standard_inputs(cfg, plain["episode"].to_numpy())
    k, s_n = cfg.scenario.steps, cfg.scenario.n_svs
    fail = (plain["failure_cause"] == "collision_sv").to_numpy()
    zs = z[:, :k * s_n].reshape(len(z), k, s_n)
    if fail.sum() >= 2:
        mean = zs[fail].mean(axis=0)
        se = zs[fail].std(axis=0, ddof=1) / math.sqrt(int(fail.sum()))
        sig = np.where(np.abs(mean) > 3 * se, np.sign(mean), 0.0)
    else:
        sig = np.zeros((k, s_n))
    sc = man["sweep"].get("estimate", {}).get("score", "min(min_d_sv0, min_d_sv1)")
    y = parse_score(sc, plain.columns, 0.0, "below").raw(plain)
    ok = np.isfinite(y)
    x = np.c_[np.ones(int(ok.sum())), z[ok]]
    coef, *_ = np.linalg.lstsq(x, y[ok], rcond=None)
    r2 = 1.0 - float(np.var(y[ok] - x @ coef) / np.var(y[ok]))
    return {"runs": _runs_of(sig[:, 0]), "runs_sv1": _runs_of(sig[:, 1]) if s_n > 1 else "-",
            "r2": r2, "d": z.shape[1], "score": sc,
            "ceiling": shift_ceiling(z, fail, cfg, man["sweep"].get("estimate", {}))}


def shift_ceiling(z: np.ndarray, fail: np.ndarray, cfg, est: dict,
                  blocks=(1, 2, 3, 5, 10, 17)) -> list[dict]:
    """What the cross-entropy-optimal mean shift of each time-block basis would gain over
    plain MC, read off the plain run (mcjax.rare.estimate.offline_gain, E3): the shift is the
    mean of one half's collisions projected on the basis (the shift CE aims for in the
    family, from far more failures than an adaptation of <= 1,000 episodes sees; no strict
    bound, CE minimises a divergence), judged on the other half, both ways round (random
    halves, seed 0)."""
    from mcjax.rare import MixtureProposal
    from mcjax.rare.estimate import offline_gain

    lay = input_layout(TrafficSpec.from_config(cfg))
    alpha = float(est.get("alpha", 0.1))
    half = np.random.default_rng(0).random(len(z)) < 0.5
    rows = []
    for bs in blocks:
        basis = time_block_basis(lay.sv_index(), bs, lay.d)
        gains = []
        for fit, judge in ((half, ~half), (~half, half)):
            if (fit & fail).sum() < 2 or (judge & fail).sum() < 2:
                continue
            theta = basis.project(z[fit & fail].mean(axis=0))
            prop = MixtureProposal(basis=basis, thetas=(tuple(theta),), alpha=alpha)
            gains.append(offline_gain(prop, z[judge], fail[judge]).gain)
        rows.append({"block_steps": bs, "m": basis.m, "gains": gains})
    return rows


def _warnings(r: dict) -> list[str]:
    """An estimate's warnings, its adaptation's included: any one says not to trust it."""
    return list(r["estimate"]["warnings"]) + list(r["ce_warnings"])


def agreement_line(event: str, sweep: str, g: list[tuple[dict, dict]]) -> str:
    """Whether the estimates (result, manifest) of one event agree (every pair of 95 %
    intervals overlaps), naming those whose diagnostics warned."""
    es = [_nan(r["estimate"]) for r, _ in g]
    agree = all(a["lo"] <= b["hi"] and b["lo"] <= a["hi"] for a in es for b in es)
    warned = [f"`{m['estimate']['options']['method']}`" for r, m in g if _warnings(r)]
    return (f"\n`{event}` ({sweep}): the {len(g)} methods "
            f"{'agree' if agree else 'do NOT agree'} within their intervals"
            + (f"; the diagnostics of {', '.join(warned)} say not to trust "
               f"{'it' if len(warned) == 1 else 'them'}" if warned else "") + ".\n")


def _wall(m: dict) -> str:
    """An output's wall time and workers, as its manifest records them."""
    t = m.get("wall_s")
    return (f"{t / 60:.1f} min" if isinstance(t, int | float) else "? min") + \
        f" on {m.get('workers', '?')} workers"


def bound_line(r: dict, m: dict, d: str) -> str | None:
    """What a trusted estimate says about the event's rarity: the smallest power of ten
    strictly above its 95 % interval; None for an untrusted one (any warning) or one without
    a finite, positive upper end."""
    e = _nan(r["estimate"])
    if _warnings(r) or not 0 < e["hi"] < math.inf:
        return None
    bound = 10.0 ** (math.floor(math.log10(e["hi"])) + 1)
    return (f"- `{d}`: the 95 % interval's upper end, {_g(e['hi'])}, is below {bound:.0e}: "
            f"the event is rarer than {bound:.0e} per episode at 95 % confidence, from "
            f"{r['episodes']:,} closed-loop episodes ({_wall(m)}).\n")


def _table(runs, plain_p=None) -> str:
    """One row per estimate: method, episodes, p_hat and interval, diagnostics, time."""
    out = io.StringIO()
    w = out.write
    w("| run | event | method | episodes | p_hat [95 %] | ± | events seen | ESS | max share "
      "| k-hat | plain MC for that ± | ratio | wall | trusted |\n" + "|---" * 14 + "|\n")
    for r, m, d in runs:
        e = _nan(r["estimate"])
        method = m["estimate"]["options"]["method"]
        mc = math.inf if r["plain_mc_episodes"] is None else r["plain_mc_episodes"]
        warns = _warnings(r)
        ms = "-" if r["estimate"].get("max_share") is None else f"{e['max_share']:.3f}"
        kh = "-" if r["estimate"].get("k_hat") is None else f"{e['k_hat']:.2f}"
        trusted = "yes" if not warns else "no: " + "; ".join(warns)
        if plain_p is not None:
            p0, lo, hi = plain_p
            trusted += "; overlaps plain MC" if e["lo"] <= hi and lo <= e["hi"] else \
                "; does NOT overlap plain MC"
        w(f"| `{d}` | `{m['estimate']['options']['event']}` | `{method}` | "
          f"{r['episodes']:,} ({r['adaptation_episodes']:,} adapting) | "
          f"{_g(e['p'])} [{_g(e['lo'])}, {_g(e['hi'])}] | {_pct(e['rel_half_width'])} | "
          f"{e['failures']} | {e['ess']:.0f} | {ms} | {kh} | {mc:.3g} | "
          f"{mc / r['episodes']:,.1f}x | {_wall(m)} | {trusted} |\n")
    return out.getvalue()


def page(ka: list[dict], tr: dict, outputs: dict, plain_dir: str, coll_dirs: list[str],
         rare_dirs: list[str]) -> str:
    """The page; ``outputs``: (rows, manifest) of every named mcjax output, read once."""
    out = io.StringIO()
    w = out.write
    w("# Rare events: validation\n\n")
    w("Generated by `make rare-events` (`analysis/rare_events.py`) from the runs it names; "
      "do not edit by hand. The method is in [`design.md`](design.md) §6. Splitting along "
      "the episode's time (`--method splitting`, and `--method auto`'s choice for rare "
      "events) has its own known-answer ladder, [`splitting_ladder.md`](splitting_ladder.md), "
      "and its planner-in-the-loop runs, [`splitting_runs.md`](splitting_runs.md).\n\n")
    w("## 1 Known answers in the traffic's own dimension\n\n")
    k0 = ka[0]
    w(f"A linear limit state a^T z >= beta in the standard space of the default scenario's "
      f"inputs (d = {k0['d']}: K = 51 steps x S = 2 SVs), with a in the span of the "
      f"time-block basis the estimator uses (m = {k0['m']} shifts, blocks of 10 steps), "
      f"so P = Phi(-beta) exactly. Each repeat is the whole pipeline: cross-entropy from the "
      f"nominal law (improved CE, `ice`, or plain multilevel CE, `ce`; 500 episodes a level), "
      f"then a fresh batch of 2,000 from the frozen proposal; `subset-is`: subset "
      f"simulation's levels (500 a level), then a fresh batch of 2,000 from the mean of the "
      f"last level's failures; `subset`: subset simulation alone as `mcjax estimate` runs "
      f"it, 4 independent replicates of 250 a level, the interval from their spread "
      f"(Student's t); `subset-1`: one run of 500 a level with Au & Beck's interval (chains "
      f"and levels taken as independent: what an estimate of fewer than 4 replicates "
      f"reports); `subset:one input`: `subset` on a = e_0, where a single input decides (a "
      f"stress test of the MCMC); `axes:union`: the axis mixture (`--method axes`, one "
      f"component per input and sign, 500 episodes a level), then a fresh batch of 2,000, "
      f"on a union instead: any of SV 0's inputs at steps "
      f"{', '.join(map(str, UNION_STEPS))} above beta, P = 1 - Phi(beta)^5, the shape of "
      f"DMPC's near misses (§3), where no single mean shift covers the failures. Coverage: "
      f"the share of repeats "
      f"whose 95 % interval holds the exact p (with its Wilson interval over the repeats)."
      f"\n\n")
    w("| method | exact p | repeats | mean p_hat / p | 95 % coverage | median ± rel | episodes "
      "(mean) | plain MC for that ± | ratio | repeats warned |\n" + "|---" * 10 + "|\n")
    for r in ka:
        w(f"| `{r['method']}` | {r['p']:.0e} | {r['repeats']} | "
          f"{r['mean_ratio']:.3f} ± {r['mean_se']:.3f} | "
          f"{100 * r['coverage']:.1f} % [{100 * r['cov_lo']:.1f}, {100 * r['cov_hi']:.1f}] | "
          f"{100 * r['rel_median']:.1f} % | {r['episodes']:,.0f} | {r['mc_episodes']:.3g} | "
          f"{r['ratio']:,.0f}x | {r['warned']} |\n")
    w("\n## 2 Traffic only, against brute force\n\n")
    e = _nan(tr["is"])
    w(f"The event: SV 0's speed at the end of an episode is at least {tr['threshold']:.3f} "
      f"m/s (no planner), with SV 0 sampling the full acceleration distribution at every step "
      f"(`traffic.lead_acc_window_mps2 = [-3.43, 2.27]`, as in `sweeps/rare_near_miss.toml`). "
      f"The threshold is the "
      f"1e-5 upper quantile of the score in a first brute-force run of {tr['n_brute']:,} plain "
      f"episodes (seed 1, the traffic phase's own keys); the probability is counted in a "
      f"second, independent one of {tr['n_brute']:,} (seed 2): **{tr['count']} events, p = "
      f"{_g(tr['p_brute'])} [{_g(tr['brute_lo'])}, {_g(tr['brute_hi'])}]** (Wilson, 95 %; "
      f"{tr['brute_s']:.0f} s for both runs).\n\n")
    w("| method | p_hat | 95 % interval | episodes | diagnostics |\n|---|---|---|---|---|\n")
    inside = tr["brute_lo"] <= e["p"] <= tr["brute_hi"] or e["lo"] <= tr["p_brute"] <= e["hi"]
    w(f"| importance sampling (CE, d = {tr['d']}, m = {tr['m']}) | {_g(e['p'])} | "
      f"[{_g(e['lo'])}, {_g(e['hi'])}] | {tr['is_episodes']:,} ({tr['ce_levels']} levels + "
      f"{e['n_spent']:,}) | ESS {e['ess']:.0f}, max share {e['max_share']:.3f}, k-hat "
      f"{e['k_hat']:.2f}{'; ' + '; '.join(e['warnings']) if e['warnings'] else ''} |\n")
    ss = tr["ss"]
    w(f"| subset simulation (no weights; one run, Au & Beck's c.o.v.) | {_g(ss['p'])} | "
      f"[{_g(ss['lo'])}, {_g(ss['hi'])}] | "
      f"{ss['episodes']:,} ({ss['levels']} levels) | c.o.v. {ss['cov']:.2f} |\n\n")
    ss_agree = ss["lo"] <= e["hi"] and e["lo"] <= ss["hi"]
    w(f"The estimate {'agrees' if inside else 'does NOT agree'} with the brute-force count "
      f"within the intervals; subset simulation {'agrees' if ss_agree else 'does NOT agree'} "
      f"with it. Plain MC would need {tr['mc_episodes']:.3g} episodes for the estimate's "
      f"± {100 * e['rel_half_width']:.1f} %: **{tr['mc_episodes'] / tr['is_episodes']:,.0f}x "
      f"more** than the {tr['is_episodes']:,} used.\n\n")
    w("## 3 Planners in the loop\n\n")
    plain, pman = outputs[plain_dir]
    n = len(plain)
    k = int((plain["failure_cause"] == "collision_sv").sum())
    lo, hi = wilson(k, n)
    w(f"**DMPC's collisions** in the `code` variant, default scenario. Plain Monte Carlo "
      f"(`{plain_dir}`), {n:,} episodes: {k} collisions, **p = {_g(k / n)} [{_g(lo)}, "
      f"{_g(hi)}]** (Wilson), ± {_pct((hi - lo) / (2 * k / n) if k else math.inf)}.\n\n")
    sh = collision_shape(plain, pman)
    w(f"Why a mean shift struggles here: over the {k} collisions, the mean of SV 0's standard "
      f"inputs is {sh['runs']} (steps where it is more than 3 standard errors from 0; SV 1: "
      f"{sh['runs_sv1']}); a least-squares fit of the score `{sh['score']}` on all "
      f"{sh['d']} inputs explains R^2 = {sh['r2']:.2f} of it. The failures are a conjunction "
      f"over time (SV 0 lags, then catches up), not a shifted half-space.\n\n")
    w("What the cross-entropy-optimal mean shift of each time-block basis would gain here, "
      "read off the plain run (the shift: the mean of a random half's collisions projected "
      "on the basis, the shift a CE adaptation of that family aims for; judged on the other "
      "half by E_q[(w 1_F)^2] = E_p[w 1_F], `mcjax.rare.estimate.offline_gain`; both ways "
      "round; CE minimises a divergence, not the variance, so this is no strict bound):\n\n"
      "| steps per block | shift dimensions | gain over plain MC (each half) |\n"
      "|---|---|---|\n")
    for c in sh["ceiling"]:
        w(f"| {c['block_steps']} | {c['m']} | "
          f"{' / '.join(f'{g:.2f}' for g in c['gains']) or 'too few collisions'} |\n")
    w("\n")
    best = max((c for c in sh["ceiling"] if c["gains"]), default=None,
               key=lambda c: float(np.mean(c["gains"])))
    if best is not None:
        w(f"A gain of 1 is plain MC's variance. The best block size here, "
          f"{best['block_steps']} steps, gains {np.mean(best['gains']):.2f}x on average, "
          "and an adaptation has to find its shift from far fewer failures than the "
          f"{k // 2} or so each half holds.\n\n")
    runs = [_estimate(d, outputs) + (d,) for d in coll_dirs]
    w(_table(runs, plain_p=(k / n, lo, hi)))
    w("\n**Rarer planner events.**\n\n")
    rare = [_estimate(d, outputs) + (d,) for d in rare_dirs]
    w(_table(rare))
    w("\n")
    for r, m, d in rare:
        line = bound_line(r, m, d)
        if line:
            w(line)
    groups: dict[tuple[str, str], list] = {}
    for r, m, _ in rare:
        groups.setdefault((m["estimate"]["options"]["event"], m["sweep"]["name"]),
                          []).append((r, m))
    for (event, sweep), g in groups.items():
        if len(g) > 1:
            w(agreement_line(event, sweep, g))
    for d in rare_dirs:
        a = anatomy(d, outputs)
        if a is None or not a["failures"]:
            continue
        w(f"\n**What the failures of `{d}` look like** (`{a['event']}`; the replay of its "
          f"rows recovers every episode's standard inputs). Over its {a['failures']} failure "
          f"episodes, SV 0's largest input lies between z = {a['max_lo']:.1f} and "
          f"{a['max_hi']:.1f}, at steps {a['step_lo']}-{a['step_hi']} (step: failures "
          f"{', '.join(f'{k}: {v}' for k, v in a['steps'].items())}), and it is the largest "
          f"|z| of all the SVs' inputs in {100 * a['sv0_largest']:.0f} % of them")
        # the reading holds only if every failure has one clearly extreme input of SV 0
        if a["sv0_largest"] >= 0.9 and a["max_lo"] >= 2.5:
            w(": one hard acceleration sample at any of several steps, a union of modes, "
              "which is what `--method axes` is built for")
        fl = [x["failure_lineages"] for x in a["replicates"]]
        w(f". The lineages of each level (the distinct level-0 draws its population descends "
          f"from); the failures of a replicate descend from {min(fl)}-{max(fl)}:\n\n"
          "| replicate | p | lineages per level | lineages of the failures |\n|---|---|---|---|\n")
        for i, x in enumerate(a["replicates"]):
            w(f"| {i} | {_g(x['p'])}{' (ended by the budget)' if x['budget_cut'] else ''} | "
              f"{' → '.join(map(str, x['lineages']))} | "
              f"{x['failure_lineages']} |\n")
        if len(a["replicates"]) >= SUBSET_MIN_REPLICATES:
            w("\nA replicate's estimate rests on that many independent draws; the replicates' "
              "spread (the interval above) accounts for it, one replicate's own c.o.v. would "
              "not.\n")
        else:
            w(f"\nWith fewer than {SUBSET_MIN_REPLICATES} replicates the interval above is "
              "Au & Beck's, which does not account for it.\n")
    w("\n")
    w("## Provenance\n\n")
    for d, m in [(plain_dir, pman)] + [(d, m) for _, m, d in runs + rare]:
        w(f"- `{d}`: {m['sweep']['name']}, mcjax commit `{(m.get('git_commit') or '?')[:7]}`, "
          f"{m['counts']['rows']} rows, wall {m.get('wall_s', '?')} s\n")
    spent = sum(r["wall_s"] for r in ka) + tr["brute_s"] + tr["is_s"] + tr["ss_s"]
    w(f"- sections 1-2: computed by this script in {spent:.0f} s\n")
    return out.getvalue()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plain", required=True)
    ap.add_argument("--collision", required=True, nargs="+",
                    help="mcjax estimate outputs of the plain run's event")
    ap.add_argument("--rare", required=True, nargs="+",
                    help="mcjax estimate outputs of rarer planner events")
    ap.add_argument("--repeats", type=int, default=300)
    ap.add_argument("--brute", type=int, default=10_000_000)
    ap.add_argument("--traffic-budget", type=int, default=200_000,
                    help="the traffic-only importance sampling's largest budget")
    ap.add_argument("--traffic-per-level", type=int, default=2000,
                    help="the traffic-only subset simulation's episodes a level")
    ap.add_argument("--out", default="docs/rare_events.md")
    ap.add_argument("--json", default=None, help="Also write the computed figures as JSON.")
    a = ap.parse_args()
    # every output read (and verified) once, and an unfinished one refused before any work
    outputs = {d: read_complete(d) for d in (a.plain, *a.collision, *a.rare)}
    ka = known_answers(a.repeats)
    tr = traffic_only(a.brute, is_budget=a.traffic_budget, per_level=a.traffic_per_level)
    text = page(ka, tr, outputs, a.plain, a.collision, a.rare)
    atomic_write(Path(a.out), lambda t: Path(t).write_text(text))
    if a.json:
        atomic_write(Path(a.json), lambda t: Path(t).write_text(json.dumps(
            {"known_answers": ka, "traffic_only": tr}, indent=1, default=float)))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
