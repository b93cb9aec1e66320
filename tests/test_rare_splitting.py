"""Splitting along time (mcjax.rare.splitting): the known answer of a random walk's running
maximum (its exact p by the absorbed recursion of analysis/splitting_ladder.py, itself checked
against a closed form and brute force), and the algorithm's steps checked from what the
scores callback was given: the level, the tie rule and kill count, the clone's branch step
and inputs, the estimator from the genealogy, the replicates' interval against scipy."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from conftest import load_analysis
from scipy import stats

from mcjax.rare.splitting import (
    MIN_REPLICATES,
    SplittingOptions,
    combine_replicates,
    splitting,
)

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def lad():
    """analysis/splitting_ladder.py as a module."""
    return load_analysis("splitting_ladder")


class Recorder:
    """A scores callback that keeps every episode's inputs and scores by (replicate,
    episode), told the numbers by ``on_batch``."""

    def __init__(self, scores):
        self.scores, self.info = scores, None
        self.z: dict[tuple[int, int], np.ndarray] = {}
        self.s: dict[tuple[int, int], np.ndarray] = {}
        self.meta: dict[tuple[int, int], dict] = {}

    def on_batch(self, info):
        self.info = info

    def __call__(self, z):
        s = np.asarray(self.scores(z), np.float64)
        for j in range(len(z)):
            key = (int(self.info["replicate"][j]), int(self.info["episode"][j]))
            assert key not in self.z, "an episode number was given twice"
            self.z[key], self.s[key] = z[j].copy(), s[j].copy()
            self.meta[key] = {f: int(v[j]) for f, v in self.info.items()}
        return s


def run_recorded(scores, shape, thr, opts):
    rec = Recorder(scores)
    res = splitting(rec, shape, thr, opts, on_batch=rec.on_batch)
    return rec, res


# ---- the exact p of the known-answer case -------------------------------------------------

def test_recursion_matches_independent_steps_closed_form(lad):
    # a = 0: independent N(0, 1) steps, P(max >= b) = 1 - Phi(b)^T
    for b, steps in ((2.5, 20), (4.0, 7), (1.0, 1)):
        want = 1.0 - stats.norm.cdf(b) ** steps
        got = lad.exact_p(b, a=0.0, c=1.0, c0=1.0, steps=steps)
        assert got == pytest.approx(want, rel=1e-8)


def test_recursion_matches_brute_force_walk(lad):
    b = 2.3
    p = lad.exact_p(b)
    assert 5e-3 < p < 5e-2
    rng = np.random.default_rng(7)
    hits, n = 0, 0
    for _ in range(4):
        z = rng.standard_normal((250_000, lad.STEPS, 1))
        hits += int(np.sum(lad.walk(z).max(axis=1) >= b))
        n += len(z)
    se = math.sqrt(p * (1 - p) / n)
    assert abs(hits / n - p) < 4 * se


def test_recursion_converged_in_grid_spacing(lad):
    b = lad.threshold_for(1e-7)
    p1, p2 = lad.exact_p(b, h=0.01), lad.exact_p(b, h=0.005)
    assert p2 == pytest.approx(1e-7, rel=1e-5)
    assert abs(p1 - p2) < 1e-6 * p2


# ---- unbiased against the exact p --------------------------------------------------------

@pytest.mark.parametrize("target", [1e-3, 1e-5])
def test_mean_of_replicates_matches_exact_p(lad, target):
    b = lad.threshold_for(target)
    p = lad.exact_p(b)
    res = splitting(lad.committor_score(b), (lad.STEPS, 1), 0.0,
                    SplittingOptions(n=50, k=0.1, replicates=160, budget=10 ** 7, seed=3))
    ps = np.array([r.p for r in res.replicates])
    assert all(r.reached for r in res.replicates)
    se = ps.std(ddof=1) / math.sqrt(len(ps))
    assert abs(ps.mean() - p) < 3.5 * se
    assert res.p == pytest.approx(ps.mean(), rel=1e-12)


def test_level_score_is_unbiased_too(lad):
    # x_t ignores the time left: a poorer score, more variance, the same mean
    b = lad.threshold_for(1e-3)
    p = lad.exact_p(b)
    res = splitting(lad.level_score, (lad.STEPS, 1), b,
                    SplittingOptions(n=40, k=0.1, replicates=150, budget=10 ** 7, seed=4))
    ps = np.array([r.p for r in res.replicates])
    assert abs(ps.mean() - p) < 3.5 * ps.std(ddof=1) / math.sqrt(len(ps))


def test_the_time_scale_by_hand():
    """q_t = sd (ddof 1) over the episodes of max_{u >= t} s_u - s_t where s_t is finite,
    plus 1e-9 of the largest; NaN never counts."""
    from mcjax.rare.splitting import time_scale

    s = np.array([[0.0, 1.0, 0.5], [2.0, 2.0, 3.0], [np.nan, 0.0, 1.0]])
    rise = [[1.0, 1.0],            # t = 0: episodes 0 and 1 (episode 2 undefined there)
            [0.0, 1.0, 1.0],       # t = 1
            [0.0, 0.0, 0.0]]       # t = 2: nothing more can happen
    want = np.array([np.std(r, ddof=1) for r in rise])
    assert time_scale(s) == pytest.approx(want + 1e-9 * want.max(), rel=1e-12)
    assert (time_scale(np.zeros((4, 3))) > 0).all()


def test_time_scaled_levels_are_unbiased_and_the_scale_is_the_walks_spread(lad):
    """The level x_t scaled by a pilot: on the walk, what x still rises from step t on has
    a spread proportional to sqrt(T - t) for t well before the end (checked against 20,000
    walks); the scaled estimate's replicates average to the exact p."""
    from mcjax.rare.splitting import time_scale

    rng = np.random.default_rng(8)
    q = time_scale(lad.walk(rng.standard_normal((20_000, lad.STEPS, 1))))
    t = np.arange(lad.STEPS - 4)
    ratio = q[t] / np.sqrt(lad.STEPS - t)
    assert ratio.std() / ratio.mean() < 0.06
    b = lad.threshold_for(1e-3)
    p = lad.exact_p(b)
    res = splitting(lad.level_score, (lad.STEPS, 1), b,
                    SplittingOptions(n=40, k=0.1, replicates=150, budget=10 ** 7, seed=4,
                                     time_scaled=True))
    ps = np.array([r.p for r in res.replicates])
    assert abs(ps.mean() - p) < 3.5 * ps.std(ddof=1) / math.sqrt(len(ps))
    assert res.diagnostics["pilot"] == 40 and len(res.diagnostics["time_scale"]) == lad.STEPS
    assert res.episodes == sum(r.episodes for r in res.replicates) + 40


def test_tied_scores_killed_together_stay_unbiased(lad):
    # integer scores floor(4 x_t): the event max >= 12 is max x_t >= 3 exactly; levels tie
    # many episodes, and killing exactly k of them (not all) is biased
    p = lad.exact_p(3.0)

    def scores(z):
        return np.floor(4.0 * lad.walk(z))

    rec, res = run_recorded(scores, (lad.STEPS, 1), 12.0,
                            SplittingOptions(n=40, k=4, replicates=300, budget=10 ** 7, seed=5))
    ps = np.array([r.p for r in res.replicates])
    assert abs(ps.mean() - p) < 3.5 * ps.std(ddof=1) / math.sqrt(len(ps))
    assert max(max(r.killed) for r in res.replicates) > 4 * 2   # ties did happen


# ---- the steps of the algorithm, from what the callback saw ------------------------------

def _population_walk(rec, res, r, n, k):
    """Replay replicate r's iterations from the recorded episodes: yields (iteration,
    population's episode numbers, their max scores, the level, the clones made)."""
    rep = res.replicates[r]
    pop = list(range(n))
    by_it: dict[int, list[int]] = {}
    for (rr, e), meta in rec.meta.items():
        if rr == r and meta["iteration"] > 0:
            by_it.setdefault(meta["iteration"], []).append(e)
    for i, (lv, kk) in enumerate(zip(rep.levels, rep.killed, strict=True), start=1):
        mx = np.array([rec.s[(r, e)].max() for e in pop])
        yield i, pop, mx, lv, kk, sorted(by_it.get(i, []))
        dead = {e for e, v in zip(pop, mx, strict=True) if v <= lv}
        pop = [e for e in pop if e not in dead] + sorted(by_it.get(i, []))
    assert sorted(pop) == sorted(int(e) for e in rep.final)


def test_level_kill_count_and_parents_by_hand(lad):
    n, k = 30, 3

    def scores(z):      # coarse: many ties
        return np.floor(2.0 * lad.walk(z))

    rec, res = run_recorded(scores, (lad.STEPS, 2), 5.0,
                            SplittingOptions(n=n, k=k, replicates=2, budget=10 ** 6, seed=11))
    tied = 0
    for r in range(2):
        rep = res.replicates[r]
        assert rep.iterations > 3
        for _i, pop, mx, lv, kk, clones in _population_walk(rec, res, r, n, k):
            assert lv == np.sort(mx)[k - 1]                       # (A1)
            assert lv < 5.0
            assert kk == int(np.sum(mx <= lv))                    # (A2): every tie
            tied += kk > k
            assert len(clones) == kk
            alive = {e for e, v in zip(pop, mx, strict=True) if v > lv}
            for c in clones:
                meta = rec.meta[(r, c)]
                assert meta["parent"] in alive
                assert meta["root"] == rec.meta[(r, meta["parent"])]["root"]
        assert rep.episodes == n + sum(rep.killed)
        assert rep.events == sum(1 for (rr, e), s in rec.s.items() if rr == r
                                 and s.max() >= 5.0)
    assert tied > 0


def test_clone_branch_step_and_inputs(lad):
    # the scores are a deterministic function of the prefix, so a clone must reproduce its
    # parent's scores up to its branch step exactly and draw new inputs at every later step
    n, steps, d = 25, 12, 2
    rec, res = run_recorded(lad.level_score, (steps, d), 1.8,
                            SplittingOptions(n=n, k=2, replicates=2, budget=10 ** 6, seed=13))
    clones = 0
    for (r, e), meta in rec.meta.items():
        if meta["iteration"] == 0:
            assert meta["parent"] == -1 and meta["branch"] == -1 and meta["root"] == e
            continue
        clones += 1
        par = (r, meta["parent"])
        lv = res.replicates[r].levels[meta["iteration"] - 1]
        t_star = int(np.flatnonzero(rec.s[par] > lv)[0])
        assert meta["branch"] == t_star
        zc, zp = rec.z[(r, e)], rec.z[par]
        np.testing.assert_array_equal(zc[:t_star + 1], zp[:t_star + 1])
        assert np.all(zc[t_star + 1:] != zp[t_star + 1:])
        np.testing.assert_array_equal(rec.s[(r, e)][:t_star + 1], rec.s[par][:t_star + 1])
        assert rec.s[(r, e)].max() > lv
    assert clones > 50
    for r in range(2):
        rep = res.replicates[r]
        g = {int(e): (int(pa), int(br), int(it), int(ro)) for e, pa, br, it, ro in
             zip(range(rep.episodes), rep.parent, rep.branch, rep.iteration, rep.root,
                 strict=True)}
        for e, (pa, br, it, ro) in g.items():
            m = rec.meta[(r, e)]
            assert (pa, br, it, ro) == (m["parent"], m["branch"], m["iteration"], m["root"])


def test_estimator_from_the_genealogy(lad):
    n = 40
    rec, res = run_recorded(lad.level_score, (lad.STEPS, 1), 2.5,
                            SplittingOptions(n=n, k=0.1, replicates=3, budget=10 ** 6, seed=17))
    for r, rep in enumerate(res.replicates):
        assert rep.reached
        final = [int(e) for e in rep.final]
        share = np.mean([rec.s[(r, e)].max() >= 2.5 for e in final])
        killed = [kk for _i, _pop, _mx, _lv, kk, _c in _population_walk(rec, res, r, n, 4)]
        want = np.prod([1 - kk / n for kk in killed]) * share
        assert rep.p == pytest.approx(want, rel=1e-12)
        assert rep.roots == len({rec.meta[(r, e)]["root"] for e in final})
        # stopped at the first level at or past the threshold
        mx = np.array([rec.s[(r, e)].max() for e in final])
        assert np.sort(mx)[3] >= 2.5


def test_replicate_does_not_depend_on_how_many_run(lad):
    b = 2.5
    a = splitting(lad.level_score, (lad.STEPS, 1), b,
                  SplittingOptions(n=20, replicates=2, budget=10 ** 5, seed=2))
    c = splitting(lad.level_score, (lad.STEPS, 1), b,
                  SplittingOptions(n=20, replicates=5, budget=10 ** 5 // 2 * 5, seed=2))
    for x, y in zip(a.replicates, c.replicates[:2], strict=True):
        assert x.p == y.p and x.levels == y.levels


# ---- the interval and the corners --------------------------------------------------------

def test_interval_is_coxs_on_the_logs_of_positive_replicates():
    """Cox's interval for a log-normal mean, by hand: exp(m + s^2/2 -+ t sqrt(s^2/R +
    s^4/(2(R-1)))), m and s^2 of log p_r; the point estimate stays the plain mean."""
    ps = np.array([1.2e-5, 0.7e-5, 2.1e-5, 1.0e-5, 1.5e-5])
    p, lo, hi, ok = combine_replicates(ps)
    lg = np.log(ps)
    m, s2, r = lg.mean(), lg.var(ddof=1), len(ps)
    half = stats.t.ppf(0.975, r - 1) * math.sqrt(s2 / r + s2 ** 2 / (2 * (r - 1)))
    assert (p, lo, hi) == pytest.approx((ps.mean(), math.exp(m + s2 / 2 - half),
                                         math.exp(m + s2 / 2 + half)), rel=1e-12)
    assert ok


def test_interval_is_student_t_when_a_replicate_is_zero():
    ps = np.array([1.2e-5, 0.0, 2.1e-5, 1.0e-5, 1.5e-5])
    p, lo, hi, ok = combine_replicates(ps)
    want = stats.t.interval(0.95, len(ps) - 1, loc=ps.mean(), scale=stats.sem(ps))
    assert (p, lo, hi) == pytest.approx((ps.mean(), max(0.0, want[0]), want[1]), rel=1e-12)
    assert ok
    assert not combine_replicates(ps[:MIN_REPLICATES - 1])[3]
    assert combine_replicates(ps[:MIN_REPLICATES])[3]
    # clipped to [0, 1]
    lo, hi = combine_replicates([1.0, 1.0, 1.0, 0.0])[1:3]
    assert 0.75 + stats.t.ppf(0.975, 3) * 0.25 > 1.0 and hi == 1.0
    assert 0.75 - stats.t.ppf(0.975, 3) * 0.25 < 0.0 and lo == 0.0
    assert combine_replicates([0.0, 0.0, 0.0, 0.04])[1] == 0.0
    assert combine_replicates([0.9, 0.95, 0.99, 0.2])[2] == 1.0


def test_fewer_replicates_than_validated_are_marked(lad):
    res = splitting(lad.level_score, (lad.STEPS, 1), 2.0,
                    SplittingOptions(n=20, replicates=3, budget=10 ** 5))
    assert not res.validated
    assert any("not the validated rule" in w for w in res.warnings)


def test_extinction_and_undefined_scores():
    # every max score tied: the first level kills all N, p = 0
    flat = splitting(lambda z: np.zeros(z.shape[:2]), (5, 1), 1.0,
                     SplittingOptions(n=10, replicates=4, budget=1000))
    assert flat.p == 0.0 and flat.diagnostics["extinctions"] == 4
    assert all(r.extinct and r.killed == (10,) for r in flat.replicates)
    assert not flat.validated and flat.hi == 1.0
    assert any("extinct" in w for w in flat.warnings)
    nan = splitting(lambda z: np.full(z.shape[:2], np.nan), (5, 1), 1.0,
                    SplittingOptions(n=10, replicates=4, budget=1000))
    assert nan.p == 0.0 and not nan.reached
    assert any("undefined" in w for w in nan.warnings)


def test_budget_ends_a_replicate(lad):
    res = splitting(lad.level_score, (lad.STEPS, 1), 4.5,
                    SplittingOptions(n=20, k=2, replicates=4, budget=4 * 60))
    assert all(r.budget_ended and not r.reached for r in res.replicates)
    assert all(r.episodes <= 60 for r in res.replicates)
    assert res.episodes <= 240
    assert not res.validated and not res.reached
    assert any("budget ended" in w for w in res.warnings)


@pytest.mark.parametrize("field, kw", [
    ("n", {"n": 1}), ("k", {"k": 0}), ("k", {"k": 1.5}), ("k", {"n": 10, "k": 10}),
    ("replicates", {"replicates": 0}), ("budget", {"budget": 10}), ("seed", {"seed": -1}),
])
def test_options_refuse_bad_values(field, kw):
    with pytest.raises(ValueError, match=f"SplittingOptions.{field} "):
        SplittingOptions(**kw)


def test_scores_of_the_wrong_shape_are_refused():
    with pytest.raises(ValueError, match=r"shape \(n, T\)"):
        splitting(lambda z: np.zeros(len(z)), (5, 1), 1.0,
                  SplittingOptions(n=10, replicates=1, budget=100))


@pytest.mark.slow
def test_shipped_rule_covers_on_the_ladder(lad):
    # 300 estimates by the defaults at p = 1e-3: the coverage's binomial s.e. is 1.26 %, so
    # the tolerance is 3 s.e. around 95 %; the bias within 3 s.e. of the mean
    (row,) = lad.ladder(300, "committor", targets=(1e-3,), seed=9)
    se = math.sqrt(0.95 * 0.05 / row["repeats"])
    assert abs(row["coverage"] - 0.95) < 3 * se
    assert abs(row["bias_se"]) < 3
    assert row["reached"] == 1.0


def _replicate(p, roots, extinct=False):
    from mcjax.rare.splitting import Replicate

    e = np.zeros(0, np.int64)
    return Replicate(p=p, reached=not extinct, extinct=extinct, budget_ended=False,
                     levels=(1.0,), killed=(10,), episodes=110, events=3, roots=roots,
                     parent=e, branch=e, iteration=e, root=e, final=e)


def test_final_populations_from_too_few_first_draws_are_not_validated():
    """The roots rule: 4 replicates whose final populations descend from 2 first draws on
    average (below MIN_ROOTS = 3) are marked not validated with a line saying what to do;
    from 3 on they are validated; an extinct replicate is never."""
    from mcjax.rare.splitting import MIN_ROOTS, result_of

    assert MIN_ROOTS == 3.0
    ps = [1.0e-4, 2.0e-4, 1.5e-4, 1.2e-4]
    few = result_of([_replicate(p, r) for p, r in zip(ps, (1, 2, 2, 3), strict=True)], 0.0)
    assert not few.validated and any("2.0 first draws on average" in w for w in few.warnings)
    ok = result_of([_replicate(p, r) for p, r in zip(ps, (3, 3, 2, 4), strict=True)], 0.0)
    assert ok.validated and not ok.warnings
    gone = result_of([_replicate(p, 5) for p in ps[:3]] + [_replicate(0.0, 5, True)], 0.0)
    assert not gone.validated


@pytest.mark.parametrize("time_scaled", [False, True])
def test_plain_draws_are_the_first_draws_and_the_pilot_with_their_events(lad, time_scaled):
    """diagnostics plain_draws / plain_events (what --method auto falls back on): the episodes
    the scores callback got as first draws (iteration 0, no parent) and as the time-scaling
    pilot (replicate -1), and the events among them counted from their own scores."""
    b = lad.threshold_for(0.1)
    opts = SplittingOptions(n=30, k=0.1, replicates=3, budget=10 ** 5, seed=5,
                            time_scaled=time_scaled)
    rec, res = run_recorded(lad.level_score, (lad.STEPS, 1), b, opts)
    first = [key for key, m in rec.meta.items() if m["parent"] == -1]
    assert len(first) == 3 * 30 + 30 * time_scaled
    events = sum(int(lad.level_score(rec.z[key][None])[0].max() >= b) for key in first)
    assert res.diagnostics["plain_draws"] == len(first)
    assert res.diagnostics["plain_events"] == events > 0


def test_abort_invalid_stops_where_the_interval_can_no_longer_be_validated(lad):
    """The level score at 1e-5 with N = 20: the populations collapse onto fewer than
    MIN_ROOTS first draws. With abort_invalid every replicate stops there: the run is a prefix
    of the one without it (the same levels and kill counts, the stopping draws no random
    numbers), each replicate marked aborted, the mean roots below MIN_ROOTS, never validated;
    without it, the run goes on and its final roots are fewer still (they never rise)."""
    from mcjax.rare.splitting import MIN_ROOTS

    b = lad.threshold_for(1e-5)
    base = dict(n=20, k=0.1, replicates=4, budget=10 ** 6, seed=11)
    full = splitting(lad.level_score, (lad.STEPS, 1), b, SplittingOptions(**base))
    cut = splitting(lad.level_score, (lad.STEPS, 1), b,
                    SplittingOptions(**base, abort_invalid=True))
    assert all(x.aborted for x in cut.replicates) and not cut.validated
    assert np.mean([x.roots for x in cut.replicates]) < MIN_ROOTS
    assert any("stopped early" in w for w in cut.warnings)
    assert cut.episodes < full.episodes
    for a, f in zip(cut.replicates, full.replicates, strict=True):
        m = len(a.levels)
        assert a.levels == f.levels[:m] and a.killed == f.killed[:m] and m < len(f.levels)
    assert np.mean([x.roots for x in full.replicates]) <= np.mean(
        [x.roots for x in cut.replicates])


def test_short_of_budget_projects_the_mean_rise_of_the_levels():
    """The projection against numbers worked by hand: ten levels 0..9 (a rise of 1 an
    iteration) and 10 killed each, threshold 20: 11 more iterations of 10 clones, 110
    episodes; fewer than ten finite levels say nothing; levels that have not risen need
    every episode there is."""
    from mcjax.rare.splitting import PROJECT_AFTER, short_of_budget

    assert PROJECT_AFTER == 10
    lv, kl = list(range(10)), [10] * 10
    assert short_of_budget(lv, kl, 20.0, 100) == 10
    assert short_of_budget(lv, kl, 20.0, 109) == 1
    assert short_of_budget(lv, kl, 20.0, 110) == 0
    assert short_of_budget(lv[:9], kl[:9], 20.0, 0) == 0
    assert short_of_budget([-math.inf] + lv, [10] + kl, 20.0, 100) == 10
    # the mean rise since the first level, not the last step's: 0, 5, 5.5, ..., 9 rise 1
    assert short_of_budget([0, 5, 5.5, 6, 6.5, 7, 7.5, 8, 8.5, 9], kl, 20.0, 100) == 10
    assert short_of_budget([3.0] * 10, kl, 20.0, 10 ** 9) == math.inf
    # 12 and 8 killed: the mean count, 10
    assert short_of_budget(lv, [12, 8] * 5, 20.0, 100) == 10


def test_abort_short_stops_where_a_replicate_is_projected_short_of_its_budget(lad):
    """The committor score at 1e-5 with a budget that ends every replicate below the
    threshold.
    With abort_short the run is a prefix of the one without it (the same levels and kill
    counts), and it stops at the first iteration where, recomputed here from the full run's
    levels, some replicate's mean rise since its first level cannot bring it to the
    threshold within the episodes its share has left; every replicate is marked aborted and
    the warning says why. With a budget that reaches the threshold it never stops early."""
    sc, b = lad.committor_score(lad.threshold_for(1e-5)), 0.0
    n, reps, budget = 100, 4, 4 * 900
    base = dict(n=n, k=0.1, replicates=reps, budget=budget, seed=3)
    full = splitting(sc, (lad.STEPS, 1), b, SplittingOptions(**base))
    assert all(x.budget_ended for x in full.replicates)
    cut = splitting(sc, (lad.STEPS, 1), b,
                    SplittingOptions(**base, abort_short=True))
    share = budget // reps

    def short(levels, killed):
        if len(levels) < 10:
            return False
        rise = (levels[-1] - levels[0]) / (len(levels) - 1)
        need = math.ceil((b - levels[-1]) / rise) * np.mean(killed)
        return need > share - (n + sum(killed))

    stop = next(i for i in range(1, 10 ** 4)
                if any(short(f.levels[:i], f.killed[:i]) for f in full.replicates))
    assert stop < min(len(f.levels) for f in full.replicates)
    for a, f in zip(cut.replicates, full.replicates, strict=True):
        assert a.aborted and not a.budget_ended and a.iterations == stop
        assert a.levels == f.levels[:stop] and a.killed == f.killed[:stop]
        assert a.episodes == n + sum(f.killed[:stop])
    assert not cut.validated and cut.episodes < full.episodes
    assert any("stopped early" in w and "would need about" in w for w in cut.warnings)
    # an ample budget: the same run with or without abort_short
    roomy = dict(base, budget=10 ** 6)
    a = splitting(sc, (lad.STEPS, 1), b, SplittingOptions(**roomy))
    c = splitting(sc, (lad.STEPS, 1), b,
                  SplittingOptions(**roomy, abort_short=True))
    assert a.reached and c.reached and a.p == c.p and a.episodes == c.episodes
